"""Benchmarks of issue 2: offline simulation speed, recording throughput, memory.

    python bench/bench_simulate.py [--hours 1.0] [--library-fraction 0.1] [--skip-memory]

1. The paper scenario with `exact` at 1 ms against scipy.integrate.solve_ivp
   (RK45, rtol 1e-8, atol 1e-10, the same model function), both measured
   against a fine reference: wall-time ratio at their accuracies (target >= 50x).
2. One hour of simulated time at 1 ms recorded at 100 Hz: real-time factor
   with recording (target >= 3000), and the same run without recording, so the
   split between stepping and writing is visible.  Then the same recording with
   mcap's Writer.add_message for every message (Recorder(bulk=False)), on
   --library-fraction of the hour: the ratio is what justifies the recorder's
   one bulk path.
3. Peak resident memory of 6 min and 60 min recorded runs (separate processes):
   flat, not growing with duration.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def paper_vs_solve_ivp():
    from scipy.integrate import solve_ivp

    from truck_drivetrain.integrators import _q11, resistance_coefficients
    from truck_drivetrain.model import DrivetrainModel
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import simulate

    simulate(Run(duration=1.0))  # compile/load the loops before timing
    t0 = time.perf_counter()
    ours = simulate(Run())
    t_ours = time.perf_counter() - t0
    ref = simulate(Run(step=0.0001))  # exact is step-independent but for the held drag

    model = DrivetrainModel()
    rc = resistance_coefficients(model)
    A, B = model.A, model.B
    t_rec = np.arange(4096) * 0.01

    def f(t, x, M_e):
        return A @ x + B[:, 0] * M_e + B[:, 1] * _q11(x, rc)

    t0 = time.perf_counter()
    x = model.equilibrium(150.0)
    pieces = []
    # integrate piecewise so RK45 never steps across the torque jumps (fair to it)
    for (a, b, M_e) in ((0.0, 5.0, 150.0), (5.0, 8.0, 825.0), (8.0, 40.96, 150.0)):
        sel = (t_rec >= a - 1e-9) & (t_rec < b - 1e-9)
        sol = solve_ivp(f, (a, b), x, method='RK45', rtol=1e-8, atol=1e-10,
                        t_eval=np.append(t_rec[sel], b), args=(M_e,))
        pieces.append(sol.y[:, :-1].T)
        x = sol.y[:, -1]
    t_ivp = time.perf_counter() - t0
    X = np.vstack(pieces)
    a_ivp = model.acceleration(X, ours.torque)
    peak = np.abs(ref.acceleration).max()
    err_ours = np.abs(ours.acceleration - ref.acceleration).max() / peak
    err_ivp = np.abs(a_ivp - ref.acceleration).max() / peak
    ratio = t_ivp / t_ours
    print('1. paper scenario, 40.96 s')
    print(f'   exact @ 1 ms          : {t_ours * 1e3:8.1f} ms wall, error {err_ours:.1e} of peak a')
    print(f'   solve_ivp RK45 (baseline, rtol 1e-8, atol 1e-10): {t_ivp * 1e3:8.1f} ms wall, '
          f'error {err_ivp:.1e} of peak a')
    print(f'   ratio baseline/exact  : {ratio:.0f}x (target >= 50x) -> {"MET" if ratio >= 50 else "NOT MET"}'
          f'{"" if err_ours <= err_ivp else " (exact less accurate!)"}')
    return ratio


def hour_run(hours: float, library_fraction: float):
    from truck_drivetrain.model import DrivetrainModel
    from truck_drivetrain.recording import Recorder
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import iter_simulation, record

    duration = 3600.0 * hours
    spec = Run(duration=duration, rate=100.0, step=0.001)
    list(iter_simulation(Run(duration=1.0)))  # warm-up
    t0 = time.perf_counter()
    n = sum(len(b.t) for b in iter_simulation(spec))
    t_sim = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, 'hour.mcap')
        summary = record(spec, path, progress=False)
        size = os.path.getsize(path)
        # the library alone: the same rows through Writer.add_message, message by message
        lib_spec = Run(duration=duration * library_fraction, rate=100.0, step=0.001)
        model = DrivetrainModel(None, lib_spec.model)
        t0 = time.perf_counter()
        with Recorder(os.path.join(tmp, 'library.mcap'), model.joints, bulk=False) as rec:
            for b in iter_simulation(lib_spec, model=model):
                rec.write_states(b.stamps_ns, b.states[:, :model.n], b.states[:, model.n:],
                                 b.acceleration, b.torque)
        t_lib = time.perf_counter() - t0
    rtf_rec, rtf_sim, rtf_lib = summary['real_time_factor'], duration / t_sim, lib_spec.duration / t_lib
    print(f'2. {duration:.0f} s simulated at 1 ms, recorded at 100 Hz ({n} records x 3 topics)')
    print(f'   stepping only (baseline): {t_sim:6.2f} s wall, real-time factor {rtf_sim:,.0f}')
    print(f"   with recording          : {summary['wall_s']:6.2f} s wall, real-time factor {rtf_rec:,.0f} "
          f'({size / 1e6:.0f} MB file)')
    print(f'   recording share of wall : {100 * (1 - t_sim / summary["wall_s"]):.0f} %; ratio '
          f'with/without recording {summary["wall_s"] / t_sim:.2f}')
    print(f'   mcap Writer.add_message per message (Recorder(bulk=False), {lib_spec.duration:.0f} s run): '
          f'real-time factor {rtf_lib:,.0f}')
    print(f'   ratio bulk path / library alone: {rtf_rec / rtf_lib:.1f}x in real-time factor; '
          f'the library alone {"meets" if rtf_lib >= 3000 else "misses"} the target')
    print(f'   target real-time factor >= 3000 -> {"MET" if rtf_rec >= 3000 else "NOT MET"}')
    return rtf_rec, rtf_lib


_CHILD = r'''
import resource, sys, tempfile, os
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import record
with tempfile.TemporaryDirectory() as tmp:
    record(Run(duration=float(sys.argv[1])), os.path.join(tmp, 'r.mcap'), progress=False)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
'''


def memory():
    rss = {}
    for duration in (360.0, 3600.0):
        out = subprocess.run([sys.executable, '-c', _CHILD, str(duration)], capture_output=True,
                             text=True, check=True)
        rss[duration] = int(out.stdout.split()[-1]) / 1024
    growth = rss[3600.0] - rss[360.0]
    print('3. peak resident memory of a recorded run (separate processes)')
    print(f'   6 min (baseline): {rss[360.0]:.0f} MB; 60 min: {rss[3600.0]:.0f} MB; '
          f'growth {growth:+.0f} MB for 10x the duration ({rss[3600.0] / rss[360.0]:.2f}x)')
    print(f'   target flat (growth < 20 MB) -> {"MET" if growth < 20 else "NOT MET"}')
    return growth


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--hours', type=float, default=1.0)
    ap.add_argument('--library-fraction', type=float, default=0.1,
                    help='share of the hour recorded through Writer.add_message alone (default 0.1)')
    ap.add_argument('--skip-memory', action='store_true')
    args = ap.parse_args()
    results = {'speedup_vs_solve_ivp': paper_vs_solve_ivp()}
    results['rtf_recorded'], results['rtf_recorded_library_only'] = hour_run(args.hours, args.library_fraction)
    if not args.skip_memory:
        results['rss_growth_mb'] = memory()
    print(json.dumps(results))


if __name__ == '__main__':
    main()
