"""Benchmarks of issue 5: Table 2 and parameter sweeps, batched against one-by-one.

    python bench/bench_sweep.py [--variants 2000] [--one-by-one 40] [--dense 128] [--batch-size 256]
                                [--workers 2] [--skip-dask] [--skip-table2]

1. Table 2 (13 parameters x 21 values, plus each starting value: 286 exact
   sensitivity runs of the paper scenario, 40.96 s at 1 ms). Batched
   (sensitivity.table2) against the same runs one lane at a time
   (simulate_sensitivity per value). Target: the whole table <= 10 s.
2. A sweep of paper-scenario variants with all summary outputs (modes, peak
   and r.m.s. a, ISO 2631 a_w, VDV, MTVV). Batched in-process (sweep.run_sweep)
   with one and with --workers threads, and on a dask LocalCluster of
   --workers processes, against two baselines: one-by-one runs the way
   one would write them without this module (simulation.simulate +
   model.modes() + comfort.metrics per variant), measured on a subset; and
   the same batches on the dense ZOH map (simulate_batch(modal=False), the
   12x12 matrix-vector step of the simulator, batched), also on a subset.
   Target: aggregate >= 1e5 x real time (variants x 40.96 s / wall), 1 ms
   step, 100 Hz output.

Timings on a shared machine are noisy; every ratio is against a baseline
measured in the same run.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def bench_table2():
    from truck_drivetrain import sensitivity as sens
    from truck_drivetrain.params import Params
    from truck_drivetrain.run import Run

    sens.table2(points=2, run=Run(duration=0.1))   # load the compiled loops
    t0 = time.perf_counter()
    rows = sens.table2()
    t_batched = time.perf_counter() - t0
    lanes = []
    P = Params()
    for row in sens.TABLE2:
        grid = sens.table2_grid(row)
        lanes += [(sens.variant_values(P, {row.name: float(v)}), row.name) for v in grid]
        lanes.append((sens.variant_values(P, {row.name: float(row.starting)}), row.name))
    t0 = time.perf_counter()
    for lane in lanes:
        sens.simulate_sensitivity([lane])
    t_single = time.perf_counter() - t0
    # the classical way: central differences, two runs of the simulator per value (not exact:
    # the step trades truncation against rounding; see test_sensitivity), on every 7th lane
    from truck_drivetrain.simulation import simulate
    sub = lanes[::7]
    t0 = time.perf_counter()
    for values, name in sub:
        if name == 'c_u':
            continue
        h = 1e-4 * values[name]
        for sign in (1, -1):
            simulate(Run(), params=P.replace(**{name: values[name] + sign * h}))
    t_fd = (time.perf_counter() - t0) / sum(1 for _, n in sub if n != 'c_u') * len(lanes)
    n = len(lanes)
    return {
        'runs': n, 'rows': len(rows),
        'batched_s': t_batched, 'one_by_one_s': t_single, 'fd_with_simulator_s_estimated': t_fd,
        'batched_runs_per_s': n / t_batched, 'one_by_one_runs_per_s': n / t_single,
        'ratio_batched_vs_one_by_one': t_single / t_batched,
        'ratio_batched_vs_fd_with_simulator': t_fd / t_batched,
        'real_time_factor_batched': n * 40.96 / t_batched,
        'target_s': 10.0, 'target_met': t_batched <= 10.0,
    }


def one_by_one(columns, k):
    """Variant k the plain way: a full simulation, the model's modes, the comfort metrics."""
    from truck_drivetrain import comfort
    from truck_drivetrain.params import Params
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import simulate

    p = Params().replace(**{name: float(col[k]) for name, col in columns.items()})
    run = simulate(Run(), params=p)
    a = run.acceleration
    modes = [m for m in run.model.modes() if m.kind == 'oscillatory']
    m = comfort.metrics(run.t, a)
    return modes[0].frequency_hz, float(np.max(np.abs(a))), float(np.sqrt(np.mean(a * a))), m['a_w']


def bench_sweep(n_variants: int, n_single: int, n_dense: int, workers: int, dask: bool, batch_size: int):
    from truck_drivetrain import sweep

    cols = sweep.design(ranges=[('c_s', 1.0e4, 2.0e4), ('k34', 4e3, 8e3), ('c2', 4e5, 9e5), ('c_o', 1.8e5, 3.5e5)],
                        n_random=n_variants, seed=2024)
    sweep.run_sweep({k: v[:8] for k, v in cols.items()})        # load the compiled loops
    one_by_one({k: v[:1] for k, v in cols.items()}, 0)

    t0 = time.perf_counter()
    for k in range(n_single):
        one_by_one(cols, k)
    t_single = (time.perf_counter() - t0) / n_single            # s per variant

    from truck_drivetrain.params import Params
    sub = {k: v[:n_dense] for k, v in cols.items()}
    values = dict(Params().as_dict(), **sub)
    sweep.simulate_batch({k: v[:2] if np.ndim(v) else v for k, v in values.items()}, modal=False)
    t0 = time.perf_counter()
    dense = sweep.simulate_batch(values, modal=False)
    t_dense = (time.perf_counter() - t0) / n_dense              # s per variant, simulation only

    t0 = time.perf_counter()
    table = sweep.run_sweep(cols, batch_size=batch_size)
    t_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    modal = sweep.simulate_batch(values)
    t_modal_sim = (time.perf_counter() - t0) / n_dense
    dense_agrees = float(np.max(np.abs(modal['a'] - dense['a'])) / np.max(np.abs(dense['a'])))
    # the one-by-one subset agrees with the batched table
    ref = one_by_one(cols, 0)
    agree = abs(table['peak_abs_a_mps2'][0] / ref[1] - 1) < 1e-9 and abs(table['a_w_mps2'][0] / ref[3] - 1) < 1e-9

    out = {
        'variants': n_variants, 'one_by_one_subset': n_single,
        'one_by_one_variants_per_s': 1.0 / t_single,
        'one_by_one_real_time_factor': 40.96 / t_single,
        'batched_in_process_s': t_batched,
        'batched_in_process_variants_per_s': n_variants / t_batched,
        'batched_in_process_real_time_factor': n_variants * 40.96 / t_batched,
        'ratio_batched_vs_one_by_one': (n_variants / t_batched) * t_single,
        'one_by_one_agrees_with_batched': bool(agree),
        'dense_subset': n_dense,
        'dense_map_simulation_variants_per_s': 1.0 / t_dense,
        'modal_simulation_variants_per_s': 1.0 / t_modal_sim,
        'ratio_modal_vs_dense_simulation': t_dense / t_modal_sim,
        'modal_vs_dense_max_rel_difference': dense_agrees,
        'batch_size': batch_size,
    }
    best = out['batched_in_process_real_time_factor']
    if workers > 1:
        t0 = time.perf_counter()
        threaded = sweep.run_sweep(cols, batch_size=batch_size, threads=workers)
        t_thr = time.perf_counter() - t0
        out['threads'] = workers
        out['threads_s'] = t_thr
        out['threads_variants_per_s'] = n_variants / t_thr
        out['threads_real_time_factor'] = n_variants * 40.96 / t_thr
        out['ratio_threads_vs_one_by_one'] = (n_variants / t_thr) * t_single
        out['threads_equal_single_thread'] = all(np.array_equal(table[k], threaded[k]) for k in table)
        best = max(best, out['threads_real_time_factor'])
    if dask:
        from distributed import Client
        with sweep.local_cluster(workers) as cluster, Client(cluster) as client:
            # every worker loads the compiled loops before the clock starts
            client.run(sweep.run_batch, {k: v[:8] for k, v in cols.items()})
            t0 = time.perf_counter()
            remote = sweep.run_sweep(cols, client=client, batch_size=batch_size)
            t_dask = time.perf_counter() - t0
        out['dask_workers'] = workers
        out['dask_s'] = t_dask
        out['dask_variants_per_s'] = n_variants / t_dask
        out['dask_real_time_factor'] = n_variants * 40.96 / t_dask
        out['ratio_dask_vs_one_by_one'] = (n_variants / t_dask) * t_single
        out['dask_equals_in_process'] = all(np.array_equal(table[k], remote[k]) for k in table)
        best = max(best, out['dask_real_time_factor'])
    out['aggregate_real_time_factor'] = best
    out['target_real_time_factor'] = 1e5
    out['target_met'] = best >= 1e5
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--variants', type=int, default=2000)
    ap.add_argument('--one-by-one', type=int, default=40, help='variants run one by one for the baseline')
    ap.add_argument('--dense', type=int, default=128, help='variants run on the dense map for the second baseline')
    ap.add_argument('--batch-size', type=int, default=256, help='variants per batch (per Dask task)')
    ap.add_argument('--skip-table2', action='store_true')
    ap.add_argument('--workers', type=int, default=2, help='Dask workers and in-process threads')
    ap.add_argument('--skip-dask', action='store_true')
    args = ap.parse_args(argv)

    if not args.skip_table2:
        report_table2(bench_table2())
    sw = bench_sweep(args.variants, args.one_by_one, args.dense, args.workers, not args.skip_dask, args.batch_size)
    report_sweep(sw)


def report_table2(t2):
    print('Table 2: %d exact sensitivity runs (13 rows x 21 values + starting values)' % t2['runs'])
    print('  batched     %.2f s  (%.0f runs/s, %.0fx real time)' % (
        t2['batched_s'], t2['batched_runs_per_s'], t2['real_time_factor_batched']))
    print('  one by one  %.2f s  (%.0f runs/s)  [baseline]' % (t2['one_by_one_s'], t2['one_by_one_runs_per_s']))
    print('  central differences with the simulator (2 runs a value, timed on every 7th, scaled) '
          '%.2f s  [baseline 2]' % t2['fd_with_simulator_s_estimated'])
    print('  ratio batched / one-by-one: %.1fx; batched / finite differences: %.1fx' % (
        t2['ratio_batched_vs_one_by_one'], t2['ratio_batched_vs_fd_with_simulator']))
    print('  target: Table 2 in <= 10 s: %s' % ('met' if t2['target_met'] else 'NOT met'))
    print(json.dumps({'table2': t2}))


def report_sweep(sw):
    print('Sweep: %d paper-scenario variants (40.96 s each), all summaries' % sw['variants'])
    print('  one by one (simulate + modes + comfort.metrics, %d variants)  %.1f variants/s  %.0fx real time'
          '  [baseline]' % (sw['one_by_one_subset'], sw['one_by_one_variants_per_s'],
                            sw['one_by_one_real_time_factor']))
    print('  dense ZOH map, batched (simulation only, %d variants)  %.0f variants/s  [baseline 2]; modal form on '
          'the same: %.0f variants/s, ratio %.1fx, largest difference %.1e of max|a|' % (
              sw['dense_subset'], sw['dense_map_simulation_variants_per_s'], sw['modal_simulation_variants_per_s'],
              sw['ratio_modal_vs_dense_simulation'], sw['modal_vs_dense_max_rel_difference']))
    print('  batched in-process (batches of %d)  %.2f s  %.0f variants/s  %.0fx real time  ratio %.1fx' % (
        sw['batch_size'], sw['batched_in_process_s'], sw['batched_in_process_variants_per_s'],
        sw['batched_in_process_real_time_factor'], sw['ratio_batched_vs_one_by_one']))
    if 'threads_s' in sw:
        print('  in-process, %d threads  %.2f s  %.0f variants/s  %.0fx real time  ratio %.1fx  same table: %s' % (
            sw['threads'], sw['threads_s'], sw['threads_variants_per_s'], sw['threads_real_time_factor'],
            sw['ratio_threads_vs_one_by_one'], sw['threads_equal_single_thread']))
    if 'dask_s' in sw:
        print('  dask LocalCluster (%d workers)  %.2f s  %.0f variants/s  %.0fx real time  ratio %.1fx  '
              'same table: %s' % (sw['dask_workers'], sw['dask_s'], sw['dask_variants_per_s'],
                                  sw['dask_real_time_factor'], sw['ratio_dask_vs_one_by_one'],
                                  sw['dask_equals_in_process']))
    print('  target: aggregate >= 1e5x real time: %s (best %.0fx)' % (
        'met' if sw['target_met'] else 'NOT met', sw['aggregate_real_time_factor']))
    print(json.dumps({'sweep': sw}))


if __name__ == '__main__':
    main()
