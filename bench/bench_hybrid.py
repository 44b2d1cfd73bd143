"""The hybrid engine's speed: switching elements stepped, beside the linear model's loop.

In this process, interleaved rounds (this machine is shared: each figure is
the best of its rounds):

- baseline: the linear `series` model on `Integrator` ('exact', 1 ms), the
  loop every clutch-less run has used;
- Modelica's CoupledClutches (examples/coupled_clutches.py) at 1 ms: four
  inertias, three coupled clutches, nine mode changes in 1.5 s (target: >=
  1,000x real time);
- the HIL plant (`series` with backlash 0.01 rad, engine lag and delay) on the
  same engine, through tip-ins and tip-outs that cross the play (the old
  separate plant kernel ran at 0.36x the linear loop, issue 17).

Each is the stepping alone (no recording), over ``--seconds`` of simulated
time, and printed as a real-time factor and as a ratio to the baseline.

    python bench/bench_hybrid.py [--seconds 60] [--rounds 5]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import truck_drivetrain as td
from truck_drivetrain.hybrid import HybridEngine
from truck_drivetrain.integrators import Integrator
from truck_drivetrain.plant import Plant
from _common import best_times  # bench/, the folder this script runs from

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'examples'))
import coupled_clutches as cc  # noqa: E402

H = 1e-3
TARGET = 1000.0


def _linear(seconds):
    m = td.DrivetrainModel(td.Params(), 'series')
    integ = Integrator(m, 'exact', H)
    x0 = m.equilibrium(150.0)
    cmd = _tips(seconds)

    def go():
        for _ in integ.run(x0, cmd, 10, block_records=len(cmd) // 10):
            pass
    return go


def _tips(seconds):
    n = int(round(seconds / H))
    rng = np.random.default_rng(1)
    return np.repeat(rng.uniform(-250.0, 825.0, n // 3000 + 1), 3000)[:n]


def _clutches(seconds):
    base = cc.run()
    m = td.DrivetrainModel(td.Params(), cc.COUPLED_CLUTCHES)
    eng = HybridEngine(m, H)
    reps = int(np.ceil(seconds / 1.5))
    steps = base.n_steps - 1   # 1.5 s
    cmd = np.tile(base.manoeuvre.per_step(H, steps), reps)
    inputs = np.tile(base.element_inputs(eng.inputs, steps), (1, reps))
    z0 = np.array(base.initial_state)
    state = {}

    def go():
        eng.reset(z0, 0.0, inputs[:, 0])
        eng.run(cmd, 1, inputs)
        state['events'] = len(eng.events)
    return go, state


def _plant(seconds):
    m = td.DrivetrainModel(td.Params(backlash=0.01, engine_lag=0.1, engine_delay=0.02), 'series')
    plant = Plant(m, H)
    z0 = plant.equilibrium(150.0)
    cmd = _tips(seconds)
    state = {}

    def go():
        plant.reset(z0, 150.0)
        plant.run(cmd, 10)
        state['events'] = plant.contact_changes
    return go, state


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0, help='simulated seconds per run')
    ap.add_argument('--rounds', type=int, default=5)
    a = ap.parse_args()
    cl, cl_state = _clutches(a.seconds)
    pl, pl_state = _plant(a.seconds)
    runs = {'linear series (baseline)': _linear(a.seconds), 'coupled clutches': cl, 'HIL plant': pl}
    best = best_times(runs, a.rounds)
    base = best['linear series (baseline)']
    secs = {'linear series (baseline)': a.seconds, 'coupled clutches': np.ceil(a.seconds / 1.5) * 1.5,
            'HIL plant': a.seconds}
    for name, wall in best.items():
        rtf = secs[name] / wall
        print(f'{name:>26}: {secs[name]:7.1f} s simulated in {wall * 1e3:8.2f} ms = {rtf:10,.0f}x real time, '
              f'{(secs[name] / wall) / (secs["linear series (baseline)"] / base):5.2f}x the baseline\'s rate')
    print(f"mode changes located: coupled clutches {cl_state['events']}, HIL plant {pl_state['events']}")
    for name in ('coupled clutches', 'HIL plant'):
        rtf = secs[name] / best[name]
        print(f"target >= {TARGET:,.0f}x real time, {name}: {'met' if rtf >= TARGET else 'NOT met'}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
