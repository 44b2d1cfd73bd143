"""What the benches share: the best of several rounds of runs timed side by side."""
from __future__ import annotations

import math
import time
from typing import Callable, Mapping


def best_times(runs: Mapping[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Each run's shortest wall time (s) over ``rounds`` rounds, name -> s.

    Every run is called once first (its kernels loaded from numba's cache,
    its mode combinations met once), then the rounds interleave the runs, so
    that a load on the machine falls on all of them alike and the ratio to
    the baseline, measured in the same rounds, stays fair.
    """
    for go in runs.values():
        go()
    best = {name: math.inf for name in runs}
    for _ in range(rounds):
        for name, go in runs.items():
            t0 = time.perf_counter()
            go()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best
