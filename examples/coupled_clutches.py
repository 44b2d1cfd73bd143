"""Modelica's CoupledClutches example, built as a variant of your own and run by ``td.simulate``.

Four unit inertias J1 … J4 in a row, joined by three friction clutches
(Modelica.Mechanics.Rotational.Examples.CoupledClutches): J1 starts at
10 rad/s and is driven by 10·sin(2π·5·t) N·m; each clutch has μ = 0.5,
c_geo = 1, fn_max = 20 N (a capacity T_c = μ·c_geo·fn_max = 10 N·m) and
peak 1.1; the normal forces are fn_max·sin(2π·0.2·t + 1.57) on clutch 1
(free once it turns negative), a step to fn_max at 0.4 s on clutch 2 and
one at 0.9 s on clutch 3. The phase is the example's 1.57 of the Modelica
Standard Library before version 4, the model the FMI cross-check reference
result was computed from (its first phase fits 1.57 to 2e-8 rad/s and π/2,
cos(0.4πt), only to 8e-4); MSL 4 writes π/2 (:data:`PHASE_MSL4`). Nothing here integrates: the package's hybrid engine locates
every stick, slip and release, and resolves the three coupled clutches as
one set.

Usage::

    python examples/coupled_clutches.py [--step H] --out FILE.csv

The CSV (shared/INTERFACE.md): one row every 1 ms from 0 to 1.5 s,
``time,J1_w,J2_w,J3_w,J4_w`` (rad/s) and ``clutch1_mode,clutch2_mode,
clutch3_mode`` in Modelica's codes: −1/+1 the sign of w(J_k+1) − w(J_k)
while sliding, 0 stuck, 2 free.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

import truck_drivetrain as td

JOINTS = ('J1', 'J2', 'J3', 'J4')
MU, CGEO, FN_MAX, PEAK = 0.5, 1.0, 20.0, 1.1
DURATION = 1.5
PHASE = 1.57                 #: clutch 1's normal-force phase, rad (MSL 3.x, the reference result's model)
PHASE_MSL4 = math.pi / 2


def _layout(values):
    clutches = [td.friction_clutch(f'clutch{k}', {f'J{k}': -1.0, f'J{k + 1}': 1.0},
                                   capacity=MU * CGEO * FN_MAX, peak=PEAK) for k in (1, 2, 3)]
    # no springs and no driving resistance; the four turn as one body when every clutch sticks
    return td.Layout([1.0] * 4, clutches, td.Resistance(0.0, 0.0, 0.0, 1.0, 1.0, 1.0), [1.0] * 4, 1.0)


#: The model: J1 takes the drive torque (the 'engine' joint), J4 is the last one (the 'wheel').
COUPLED_CLUTCHES = td.Variant('coupled_clutches', JOINTS, _layout, rolls=True, engine='J1', wheel='J4',
                              description="Modelica's CoupledClutches: four inertias, three clutches")


def run(step: float = 0.001, phase: float = PHASE) -> td.Run:
    """The example as a :class:`truck_drivetrain.Run` at the fixed step ``step`` (s), recorded every 1 ms.

    ``phase``: of clutch 1's normal force sin(2π·0.2·t + phase), rad.
    """
    drive = td.Manoeuvre('10 sin(2π·5 t)', lambda t: 10.0 * np.sin(2 * np.pi * 5.0 * t), DURATION, 5.0)
    inputs = {
        'clutch1': td.Manoeuvre(f'sin(0.4π t + {phase:g})', lambda t: np.sin(0.4 * np.pi * t + phase), DURATION, 0.2),
        'clutch2': td.manoeuvres.step(0.4, 0.0, 1.0, 'step at 0.4 s'),
        'clutch3': td.manoeuvres.step(0.9, 0.0, 1.0, 'step at 0.9 s'),
    }
    # the record at 1 ms includes t = 1.5 s: one more record period than 1.5 s
    return td.Run(model=COUPLED_CLUTCHES, step=step, rate=1000.0, duration=DURATION + 0.001,
                  manoeuvre=drive, inputs=inputs, initial_state=(0.0,) * 4 + (10.0, 0.0, 0.0, 0.0))


def table(step: float = 0.001) -> np.ndarray:
    """(1501, 8): time, the four speeds (rad/s) and the three clutch modes, as the CSV has them."""
    res = td.simulate(run(step))
    return np.column_stack([res.t, res.velocities, res.clutch_modes])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--step', type=float, default=0.001, help='fixed step H, s (default 0.001; 1 ms divisible by it)')
    ap.add_argument('--out', required=True, help='CSV file to write')
    a = ap.parse_args(argv)
    if not (math.isfinite(a.step) and a.step > 0 and abs(0.001 / a.step - round(0.001 / a.step)) < 1e-9):
        print(f'coupled_clutches: --step {a.step!r}; expected a positive step that divides 1 ms', file=sys.stderr)
        return 2
    try:
        rows = table(a.step)
    except td.TruckDrivetrainError as exc:
        print(f'coupled_clutches: {exc}', file=sys.stderr)
        return 2
    header = 'time,J1_w,J2_w,J3_w,J4_w,clutch1_mode,clutch2_mode,clutch3_mode'
    with open(a.out, 'w') as f:
        f.write(header + '\n')
        for r in rows:
            f.write(f'{r[0]:.3f},' + ','.join(f'{v:.17g}' for v in r[1:5]) + ','
                    + ','.join(str(int(m)) for m in r[5:]) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
