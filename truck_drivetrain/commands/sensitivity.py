"""`truck-drivetrain sensitivity`: ∂a/∂p over a range of p (the paper's Table 2, Figs 13-14)."""
from __future__ import annotations

import json
import math
import sys

from ..cli import InputError
from .common import add_model_options, params_from_args
from .simulate import add_manoeuvre_options, run_from_args


def _number(option: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f'{option} = {text!r} is not a number') from None
    if not math.isfinite(v):
        raise InputError(f'{option} = {text}; expected a finite number')
    return v


def _count(option: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f'{option} = {text!r}; expected a whole number') from None


def add_scenario_options(p):
    """--scenario (or --manoeuvre), --duration, --step, --rate (shared with `sweep`)."""
    add_manoeuvre_options(p, '--scenario')
    p.add_argument('--duration', default='40.96', help='simulated time, s (default 40.96)')
    p.add_argument('--step', default='0.001', help='integrator step, s, exact zero-order hold (default 0.001)')
    p.add_argument('--rate', default='100', help='output rate, Hz (default 100)')


def scenario_from_args(args):
    """The Run these options (and ``--model``) describe, from ``args``."""
    return run_from_args(args)


def register(sub):
    p = sub.add_parser(
        'sensitivity', help="sensitivity of the acceleration to a parameter (the paper's Table 2)",
        description='Forward sensitivity S_p(t) = ∂a/∂p of the vehicle acceleration to a parameter p, '
                    'computed exactly along a scenario, for each value of p in a range; prints max_t |S_p| '
                    'per value, then the largest and the value of p where it occurs. SI units.')
    p.add_argument('--param', metavar='NAME', help='the parameter (any name of config/truck.yaml, or c_u)')
    p.add_argument('--min', dest='vmin', metavar='A',
                   help="lowest value of p (default: Table 2's range, or 0.7x the configured value)")
    p.add_argument('--max', dest='vmax', metavar='B',
                   help="highest value of p (default: Table 2's range, or 1.4x the configured value)")
    p.add_argument('--points', default='21', metavar='N', help='values of p, evenly spaced (default 21)')
    add_scenario_options(p)
    add_model_options(p)
    p.add_argument('--gear', metavar='N', default=None,
                   help='in gear N of the gearbox tables (gearbox_i1..3 of --config), the clutch locked: '
                        'a run that slips or shifts is refused')
    p.add_argument('--json', action='store_true', help='print one JSON object (SI) instead of text')
    p.add_argument('--plot', metavar='OUT.png', help='draw S_p(t) (like Figs 13-14) to this PNG')
    p.add_argument('--table', action='store_true',
                   help="all thirteen rows of Table 2 with the paper's ranges, written as CSV and Markdown")
    p.add_argument('--out', default='table2', metavar='STEM',
                   help='with --table: write STEM.csv and STEM.md (default table2)')
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import sensitivity as sens

    if args.table and args.param:
        raise InputError('--table runs all thirteen rows of Table 2; drop --param, or drop --table')
    if not args.table and not args.param:
        raise InputError('say which parameter: --param NAME (or --table for all of Table 2)')
    if args.table and args.plot:
        raise InputError('--plot draws one parameter; use it with --param NAME')
    if args.table and (args.vmin is not None or args.vmax is not None):
        raise InputError("--table uses Table 2's printed ranges; --min/--max go with --param")
    params = params_from_args(args)
    if args.gear is not None:
        gear = _count('--gear', args.gear)
        if not params.gearbox_i1:
            raise InputError(f'--gear {gear}: the parameters have no gearbox tables (gearbox_i1, gearbox_i2, '
                             'gearbox_i3); give a --config with them, e.g. config/amt12.yaml')
        params = params.replace(gear=gear)   # refuses a gear out of range
    scenario = scenario_from_args(args)
    points = _count('--points', args.points)
    if args.table:
        return _run_table(args, sens, params, scenario, points)

    name = args.param
    lo, hi = None, None
    if args.vmin is None or args.vmax is None:
        lo, hi = sens.default_range(name, params) if name in sens.known_parameters() else (None, None)
    vmin = _number('--min', args.vmin) if args.vmin is not None else lo
    vmax = _number('--max', args.vmax) if args.vmax is not None else hi
    if vmin is None or vmax is None:
        sens.check_value(name, 1.0)  # unknown name: the error lists the known ones
    values = sens.parameter_grid(name, vmin, vmax, points)
    result = sens.sensitivity(name, values, params=params, run=scenario)
    if args.plot:
        sens.plot_sensitivity(result, args.plot)
    if args.json:
        out = result.as_dict()
        if args.plot:
            out['plot'] = args.plot
        json.dump(out, sys.stdout, allow_nan=False)
        sys.stdout.write('\n')
        return 0
    _print_text(result, scenario)
    if args.plot:
        print(f'plot: {args.plot}')
    return 0


def _print_text(result, scenario):
    name, unit, sunit = result.parameter, result.unit, result.sensitivity_unit
    print(f'Sensitivity of the vehicle acceleration to {name} ({result.variant} model, scenario '
          f'{scenario.name}, {scenario.duration:g} s, step {scenario.step * 1e3:g} ms, output '
          f'{scenario.rate:g} Hz)')
    head = (f'{name + " [" + unit + "]":>22}  {"max|S| [" + sunit + "]":>26}  '
            f'{"max|(p/max|a|)S| [-]":>22}  {"max|a| [m/s²]":>14}')
    print(head)
    for v, s, n, a in zip(result.values, result.max_abs_sensitivity, result.max_abs_normalised,
                          result.max_abs_acceleration):
        print(f'{v:>22.8g}  {s:>26.6e}  {n:>22.6g}  {a:>14.6g}')
    if result.max == 0.0:
        print(f'{name} has no path to the acceleration in the {result.variant} model along this scenario: '
              'S is exactly 0')
    print(f'largest max|S_{name}|: {result.max:.6e} {sunit}')
    print(f'at {name} = {result.at_value:.8g} {unit}')


def _run_table(args, sens, params, scenario, points):
    rows = sens.table2(points, params=params, run=scenario)
    note = (f'Computed with the {args.model} model along scenario {scenario.name} '
            f'({scenario.duration:g} s, step {scenario.step * 1e3:g} ms, output {scenario.rate:g} Hz), '
            f'{points} values per row.')
    csv_path, md_path = sens.write_table2(rows, args.out, note=note)
    if args.json:
        json.dump({'rows': rows, 'csv': str(csv_path), 'markdown': str(md_path)}, sys.stdout, allow_nan=False)
        sys.stdout.write('\n')
        return 0
    sys.stdout.write(sens.table2_markdown(rows))
    print(f'written: {csv_path}, {md_path}')
    return 0
