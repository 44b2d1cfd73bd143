"""`truck-drivetrain sweep`: many truck variants along a scenario, batched, optionally on Dask."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from ..cli import InputError
from .common import add_model_options, params_from_args
from .sensitivity import _count, add_scenario_options, scenario_from_args


def register(sub):
    p = sub.add_parser(
        'sweep', help='simulate a grid or random sample of truck variants; a table of modes, peaks, comfort',
        description='Run many variants of the truck along a scenario (default the paper pulse) and write '
                    'one row per variant: the lowest and the clutch mode (Hz, damping), peak and r.m.s. '
                    'acceleration, ISO 2631-1 a_w, VDV and MTVV, and optionally max |∂a/∂p|. Variants '
                    'run batched in-process, or on a dask.distributed cluster. Values in SI units.',
        epilog='examples:\n'
               '  truck-drivetrain sweep --grid c_s=10000:20000:5 k34=4000:8000:3 --out grid.csv\n'
               '  truck-drivetrain sweep --random 1000 --range c_s=10000:20000 --range c2=4e5:9e5 '
               '--seed 1 --local-cluster 2 --out sample.parquet',
        formatter_class=__import__('argparse').RawDescriptionHelpFormatter)
    p.add_argument('--grid', nargs='+', action='extend', default=[], metavar='NAME=MIN:MAX:N',
                   help='a grid axis: N values evenly from MIN to MAX, or NAME=V1,V2,..., or NAME=V; '
                        'several axes make their Cartesian product')
    p.add_argument('--random', default='0', metavar='N', help='N random variants over the --range boxes')
    p.add_argument('--range', nargs='+', action='extend', default=[], metavar='NAME=MIN:MAX',
                   help='a parameter range to sample (uniform, or --lhs); crossed with any --grid')
    p.add_argument('--seed', default=None, help='random seed (default: fresh entropy, printed)')
    p.add_argument('--lhs', action='store_true', help='Latin hypercube instead of uniform sampling')
    p.add_argument('--sensitivity', nargs='+', action='extend', default=[], metavar='NAME',
                   help='also max_t |∂a/∂p| (raw and normalised) for these parameters')
    add_scenario_options(p)
    add_model_options(p)
    p.add_argument('--scheduler', metavar='ADDRESS', help='dask.distributed scheduler, e.g. tcp://host:8786')
    p.add_argument('--local-cluster', metavar='N', help='start a dask LocalCluster of N worker processes')
    p.add_argument('--threads', default='1', metavar='N',
                   help='in-process batches on N threads (default 1); the table is the same for any N')
    p.add_argument('--batch-size', default='256', metavar='N', help='variants per batch / Dask task (default 256)')
    p.add_argument('--out', required=True, metavar='FILE', help='results table: .csv or .parquet')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--json', action='store_true', help='print a JSON summary instead of text')
    p.set_defaults(func=run)


def _check_out(path: Path) -> None:
    if path.suffix.lower() not in ('.csv', '.parquet'):
        raise InputError(f'--out {path}: expected a .csv or .parquet file name')
    parent = path.parent if str(path.parent) else Path('.')
    if not parent.is_dir():
        raise InputError(f'--out {path}: directory {parent} does not exist')
    if path.suffix.lower() == '.parquet':
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise InputError(f'--out {path}: writing Parquet needs pyarrow (pip install pyarrow); '
                             'or write .csv') from None


def run(args) -> int:
    from .. import sweep
    from ..sensitivity import known_parameters

    out = Path(args.out)
    _check_out(out)
    if args.scheduler and args.local_cluster:
        raise InputError('give either --scheduler ADDRESS or --local-cluster N, not both')
    n_random = _count('--random', args.random)
    if n_random < 0:
        raise InputError(f'--random {n_random}; expected a whole number >= 0')
    batch = _count('--batch-size', args.batch_size)
    if batch < 1:
        raise InputError(f'--batch-size {batch}; expected a whole number >= 1')
    seed = _count('--seed', args.seed) if args.seed is not None else None
    if n_random and seed is None:
        import secrets
        seed = secrets.randbits(32)
    for name in args.sensitivity:
        if name not in known_parameters():
            raise InputError(f"--sensitivity {name}: unknown parameter; known parameters: "
                             f"{', '.join(known_parameters())}")
    params = params_from_args(args)
    scenario = scenario_from_args(args)
    grid = [sweep.parse_grid(g) for g in args.grid]
    ranges = [sweep.parse_range(r) for r in args.range]
    columns = sweep.design(grid, ranges, n_random, seed, 'lhs' if args.lhs else 'uniform', params)
    P = len(next(iter(columns.values())))

    client = cluster = None
    if args.local_cluster is not None:
        n = _count('--local-cluster', args.local_cluster)
        if n < 1:
            raise InputError(f'--local-cluster {n}; expected a whole number of workers >= 1')
        from distributed import Client
        cluster = sweep.local_cluster(n)
        client = Client(cluster)
    elif args.scheduler:
        from distributed import Client
        try:
            client = Client(args.scheduler, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise InputError(f'cannot reach the Dask scheduler at {args.scheduler}: {exc}') from None
    try:
        threads = int(args.threads)
    except ValueError:
        raise InputError(f'--threads {args.threads!r}; expected a whole number >= 1') from None
    if threads < 1:
        raise InputError(f'--threads {threads}; expected a whole number >= 1')
    try:
        t0 = time.perf_counter()
        table = sweep.run_sweep(columns, params=params, run=scenario,
                                sensitivity=args.sensitivity, batch_size=batch, client=client,
                                progress=not args.no_progress, threads=threads)
        wall = time.perf_counter() - t0
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    meta = {'model': args.model, 'scenario': scenario.name, 'duration_s': repr(scenario.duration),
            'step_s': repr(scenario.step), 'rate_hz': repr(scenario.rate),
            'seed': '' if seed is None else str(seed), 'source': 'truck-drivetrain sweep'}
    sweep.write_results(table, out, metadata=meta)
    summary = {'variants': P, 'wall_s': wall, 'real_time_factor': P * scenario.duration / wall if wall > 0
               else math.inf, 'out': str(out), 'seed': seed,
               'where': (f'dask scheduler {args.scheduler}' if args.scheduler else
                         f'dask LocalCluster of {args.local_cluster}' if args.local_cluster else 'in-process'),
               'columns': list(table)}
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write('\n')
        return 0
    units = sweep.column_units(table)
    print(f'{P} variants of the {args.model} model along scenario {scenario.name} ({scenario.duration:g} s), '
          f'{summary["where"]}: {wall:.2f} s wall, {summary["real_time_factor"]:,.0f}x real time'
          + (f', seed {seed}' if seed is not None else ''))
    print(f'{"column":>32}  {"min":>13}  {"max":>13}  unit')
    import numpy as np
    for k, v in table.items():
        if k == 'variant':
            continue
        v = np.asarray(v, float)
        print(f'{k:>32}  {np.nanmin(v):>13.6g}  {np.nanmax(v):>13.6g}  {units[k]}')
    print(f'written: {out}')
    return 0
