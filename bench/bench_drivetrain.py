"""The amt12 plant's speed offline: clutch and shifts stepped, beside the linear model's loop.

In this process, interleaved rounds (the machine is shared: each figure is
the best of its rounds), the stepping alone (no recording, the engine's
mode matrices met once before the rounds, as a loop's warm-up takes them):

- baseline: the linear `series` model (Table 1) on `Integrator` ('exact',
  1 ms) under the same torque commands;
- amt12: config/amt12.yaml on the hybrid engine at 1 ms, a drive that shifts
  up 1 → 6 and back down every 8 s (torque ramped out, clutch opened, the gear
  asked for, clutch closed, torque back), with its friction clutch, synchronisers
  and meshes (target: >= 1,000x real time, issue 18).

    python bench/bench_drivetrain.py [--rounds 5]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import truck_drivetrain as td
from truck_drivetrain.hybrid import HybridEngine
from truck_drivetrain.integrators import Integrator
from truck_drivetrain.manoeuvres import from_knots, held_knots
from _common import best_times  # bench/, the folder this script runs from

H = 1e-3
TARGET = 1000.0
AMT12 = Path(__file__).resolve().parent.parent / 'config' / 'amt12.yaml'


def drive():
    """(torque, clutch, gear) Manoeuvres and the duration of the up-and-down drive, s."""
    T, M, U, GT, G = [0.0], [500.0], [1.0], [0.0], [1]
    seq = [2, 3, 4, 5, 6, 5, 4, 3, 2, 1]
    t = 0.0
    for g in seq:
        up = g > G[-1]
        m = 500.0 if up else -250.0
        for dt, mm, u in ((4.0, m, 1), (4.2, 0, 1), (4.3, 0, 0), (7.8, 0, 0), (7.9, 0, 1),
                          (8.0, 500.0 if (g < 6 and up) else -250.0, 1)):
            T.append(t + dt)
            M.append(mm)
            U.append(u)
        GT.append(t + 4.35)
        G.append(g)
        t += 8.0
    T.append(t + 4.0)
    M.append(M[-1])
    U.append(1.0)
    return from_knots(T, M), from_knots(T, U), held_knots(GT, G), t + 4.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=5)
    a = ap.parse_args()
    torque, clutch, gear, duration = drive()
    n = int(round(duration / H))
    cmd = torque.per_step(H, n)
    p = td.load_params(AMT12)
    m = td.DrivetrainModel(p, 'series')
    eng = HybridEngine(m, H)
    run = td.Run(model='series', step=H, duration=duration, manoeuvre=torque, initial_speed=2.0,
                 inputs={'clutch': clutch, 'gear': gear})
    inputs = run.element_inputs(eng.inputs, defaults=eng.input_defaults)
    z0 = m.equilibrium(float(cmd[0]), 2.0)
    lin = td.DrivetrainModel(td.Params(), 'series')
    integ = Integrator(lin, 'exact', H)
    x0 = lin.equilibrium(float(cmd[0]), 2.0)
    state = {}

    def amt():
        eng.reset(z0, float(cmd[0]), inputs[:, 0])
        eng.run(cmd, 10, inputs)
        state['engaged'] = [e.new for e in eng.events if e.element == 'gear' and e.new > 0]
        state['events'] = len(eng.events)

    def linear():
        for _ in integ.run(x0, cmd, 10, block_records=n // 10):
            pass
    runs = {'linear series (baseline)': linear, 'amt12 clutch + gearbox': amt}
    best = best_times(runs, a.rounds)
    base = best['linear series (baseline)']
    for name, wall in best.items():
        print(f'{name:>26}: {duration:7.1f} s simulated in {wall * 1e3:8.2f} ms = {duration / wall:10,.0f}x real '
              f'time, {base / wall:5.2f}x the baseline\'s rate')
    print(f"amt12: gears engaged in turn {state['engaged']}, {state['events']} mode changes and gearbox events, "
          f'{eng.exponentials} mode combinations')
    rtf = duration / best['amt12 clutch + gearbox']
    print(f"target >= {TARGET:,.0f}x real time: {'met' if rtf >= TARGET else 'NOT met'}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
