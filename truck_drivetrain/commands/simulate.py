"""`truck-drivetrain simulate`: an offline run, as fast as it goes, recorded to MCAP.

Also the run options other subcommands share: the manoeuvre (``--profile``
paper|CSV or ``--manoeuvre NAME KEY=VALUE ...``) and the parsing of a
:class:`~truck_drivetrain.run.Run` from the command line, whose errors name
the flags (``--rate``, ``--step``, ...).
"""
from __future__ import annotations

from pathlib import Path

from ..cli import InputError
from ..integrators import METHODS
from ..manoeuvres import DEFAULTS, MANOEUVRES, build, from_csv, profile_inputs
from ..run import PAPER_DURATION, Run
from .common import add_model_options

#: How the command line spells the Run's fields.
CLI_NAMES = {'model': '--model', 'integrator': '--integrator', 'step': '--step', 'rate': '--rate',
             'duration': '--duration', 'manoeuvre': '--manoeuvre', 'initial_speed': '--initial-speed',
             'start_at_rest': '--start-at-rest', 'adaptive': '--adaptive', 'rtol': '--rtol'}


def number(option: str, text: str) -> float:
    """``text`` of ``option`` as a float; what values are allowed is the Run's to say."""
    try:
        return float(text)
    except ValueError:
        raise InputError(f'{option} = {text!r} is not a number') from None


def add_manoeuvre_options(p, profile_flag: str = '--profile'):
    """The torque input: ``profile_flag`` paper|FILE.csv, or ``--manoeuvre NAME [KEY=VALUE ...]``."""
    p.add_argument(profile_flag, default=None, metavar='paper|FILE.csv', dest='profile',
                   help="engine torque: 'paper' (M_emin -> M_emax at 5 s, back at 8 s; 150 -> 825 N·m with "
                        'Table 1) or a CSV file with columns time_s,torque_nm (default paper)')
    p.add_argument('--manoeuvre', nargs='+', metavar=('NAME', 'KEY=VALUE'),
                   help=f"a named manoeuvre instead: {', '.join(MANOEUVRES)}, with settings "
                        f"{', '.join(DEFAULTS)} (SI; e.g. --manoeuvre chirp f0=0.2 f1=20 amplitude=50 "
                        f"sweep_time=60); the same manoeuvres the torque_profile node publishes")
    p.set_defaults(profile_flag=profile_flag)


def manoeuvre_from_args(args):
    """The Manoeuvre the options ``args`` ask for, or None: the paper pulse at the truck's M_emin, M_emax."""
    if args.manoeuvre and args.profile is not None:
        raise InputError(f'give either {args.profile_flag} or --manoeuvre, not both')
    if args.manoeuvre:
        name, *pairs = args.manoeuvre
        settings = {}
        for pair in pairs:
            key, eq, text = pair.partition('=')
            if not eq or key not in DEFAULTS:
                raise InputError(f"--manoeuvre {name}: setting {pair!r}; expected KEY=VALUE with KEY one of "
                                 f"{', '.join(DEFAULTS)}")
            kind = type(DEFAULTS[key][0])
            if kind is str:
                settings[key] = text
            else:
                v = number(f'--manoeuvre {key}', text)
                settings[key] = int(v) if kind is int and v == int(v) else v
        return build(name, **settings)
    if args.profile in (None, 'paper'):
        return None
    return from_csv(args.profile)


def run_from_args(args, **fields) -> Run:
    """The Run of the parsed options ``args`` and any other ``fields`` (checked; errors name the flags)."""
    given = {'model': args.model, 'manoeuvre': manoeuvre_from_args(args)}
    if args.profile not in (None, 'paper') and not args.manoeuvre:
        inputs = profile_inputs(args.profile)   # the CSV's clutch, gear, brake and grade columns, if any
        if inputs:
            given['inputs'] = inputs
    for f in ('step', 'rate', 'duration'):
        given[f] = number(CLI_NAMES[f], getattr(args, f))
    given.update(fields)
    return Run.named(CLI_NAMES, **given).offline(CLI_NAMES)


def add_run_options(p):
    add_model_options(p)
    p.add_argument('--integrator', choices=METHODS, default='exact',
                   help='exact (matrix exponential, default), rk4, kutta-merson')
    p.add_argument('--step', default='0.001', help='integrator step, s (default 0.001)')
    p.add_argument('--rate', default='100', help='record rate, Hz; a whole number of steps per record '
                                                 '(default 100)')
    add_manoeuvre_options(p)
    p.add_argument('--duration', default=str(PAPER_DURATION),
                   help=f'simulated time, s (default {PAPER_DURATION}: the paper\'s 4096 points at 0.01 s)')
    p.add_argument('--start-at-rest', action='store_true',
                   help="start from rest instead of the static equilibrium (the paper's start-up transient)")
    p.add_argument('--initial-speed', default='0', metavar='V',
                   help="vehicle speed at t = 0, m/s ('series' only; default 0, at rest). A rolling "
                        'start (e.g. 1) has the rolling resistance already acting: no start-up shuffle')
    p.add_argument('--adaptive', action='store_true',
                   help='kutta-merson with step-size control (--step is the initial step)')
    p.add_argument('--rtol', type=float, default=1e-8, help='adaptive tolerance, relative (default 1e-8)')


def register(sub):
    p = sub.add_parser('simulate', help='an offline run recorded to MCAP (no DDS)',
                       description='Simulate a scenario offline, as fast as it goes, and write the '
                                   'MCAP recording the simulator node writes (same topics and stamps, '
                                   'simulation time).')
    add_run_options(p)
    p.add_argument('--out', required=True, metavar='RUN.mcap', help='the recording to write')
    p.set_defaults(func=run)


def run(args) -> int:
    from .common import params_from_args
    from ..simulation import record

    params = params_from_args(args)
    spec = run_from_args(args, integrator=args.integrator, start_at_rest=args.start_at_rest,
                         initial_speed=number('--initial-speed', args.initial_speed),
                         adaptive=args.adaptive, rtol=args.rtol)
    out = Path(args.out)
    if out.is_dir():
        raise InputError(f'--out {out} is a directory; expected a file name like RUN.mcap')
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = record(spec, out, params=params)
    print(f"recorded {summary['records']} samples ({summary['simulated_s']:g} s simulated, "
          f"model {spec.model}, {spec.integrator} at {spec.step * 1e3:g} ms, {spec.rate:g} Hz) in "
          f"{summary['wall_s']:.2f} s wall ({summary['real_time_factor']:,.0f}x real time)")
    print(f'recording: {out}')
    return 0
