"""`truck-drivetrain fmu`: build an FMI 2.0 co-simulation FMU of the drivetrain (pythonfmu)."""
from __future__ import annotations

import math
from pathlib import Path

from ..cli import InputError
from ..integrators import METHODS
from .common import add_model_options, params_from_args


def register(sub):
    p = sub.add_parser('fmu', help='build an FMI 2.0 co-simulation FMU (Simulink, Modelica, dSPACE)',
                       description='Build an FMI 2.0 co-simulation FMU of the drivetrain with pythonfmu. '
                                   'Inputs M_e (N·m) and throttle (0..1, used when the parameter '
                                   'use_throttle is true); outputs a (m/s²), wheel_angle (rad), '
                                   'wheel_speed and engine_speed (rad/s); every truck parameter '
                                   'tunable. The FMU runs the truck_drivetrain installed in the '
                                   "importing side's Python (docs/fmu.md).")
    add_model_options(p)
    p.add_argument('--integrator', choices=METHODS, default='exact',
                   help='exact (matrix exponential, default), rk4, kutta-merson')
    p.add_argument('--step', default='0.001',
                   help='internal fixed step, s (default 0.001); every communication step must be a '
                        'whole number of them')
    p.add_argument('--use-throttle', action='store_true',
                   help='default of the use_throttle parameter: the throttle input drives the engine')
    p.add_argument('--initial-speed', default='0', metavar='V',
                   help="vehicle speed at t = 0, m/s ('series' only; default 0)")
    p.add_argument('--out', required=True, metavar='TRUCK.fmu', help='the FMU to write')
    p.set_defaults(func=run)


def _number(option, text, positive=False):
    try:
        v = float(text)
    except ValueError:
        raise InputError(f'{option} = {text!r} is not a number') from None
    if not math.isfinite(v) or (positive and not v > 0):
        raise InputError(f"{option} = {text}; expected a {'positive' if positive else 'finite'} number")
    return v


def run(args) -> int:
    step = _number('--step', args.step, positive=True)
    initial_speed = _number('--initial-speed', args.initial_speed)
    params = params_from_args(args)
    try:
        from ..fmu import FmuError, build_fmu, interface
    except ModuleNotFoundError as exc:
        if exc.name == 'pythonfmu':
            raise InputError('building an FMU needs pythonfmu, which this Python cannot import: '
                             'pip install pythonfmu') from None
        raise
    out = Path(args.out)
    try:
        path = build_fmu(out, params, args.model, args.integrator, step,
                         use_throttle=args.use_throttle, initial_speed=initial_speed)
    except FmuError as exc:
        raise InputError(str(exc)) from None
    inputs, outputs = interface(path)   # what this FMU has (a clutch's, a gearbox's beside M_e and throttle)
    print(f"built {path} (FMI 2.0 co-simulation, model {args.model}, {args.integrator} at "
          f"{step * 1e3:g} ms; inputs {', '.join(inputs)}; outputs {', '.join(outputs)})")
    print('the importing side needs a Python 3.10+ with truck_drivetrain installed: see docs/fmu.md')
    return 0
