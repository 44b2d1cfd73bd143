"""One hour at 1 kHz to a full report (report.json, spectra.csv, Figs 7-12), against baselines.

The file: the paper model driven for an hour by random tip-ins and tip-outs
(a new torque in [150, 825] N·m every 2-8 s), simulated with the exact
integrator at 1 ms and recorded at 1 kHz: 3.6 M messages on each of
/drivetrain/joint_states, /vehicle/acceleration and /engine/torque_applied.

Measured:
1. ``truck-drivetrain analyse RUN.mcap --out DIR`` as a user runs it (a child
   process, imports included). Target: <= 30 s.
2. The same report in this process, stage by stage (read, resample, estimate,
   model overlay, figures, files).
3. Baselines in the same run: (a) reading the two signals with
   mcap-ros2-support's per-message decoder instead of the bulk CDR decode
   (measured on the first --baseline-fraction of the messages and scaled up,
   printed as such), i.e. the same report built the obvious way; (b) the
   floor: scipy.signal.welch/csd alone on the arrays in memory.

    python bench/bench_analyse.py [--hours 1.0] [--rate 1000] [--baseline-fraction 0.05] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.signal

from truck_drivetrain import analysis
from truck_drivetrain.manoeuvres import from_knots
from truck_drivetrain.recording import BagReader
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import record

TARGET_S = 30.0


def drive(hours: float, seed: int = 3):
    """Random tip-ins/outs: a new torque every 2-8 s, N·m."""
    rng = np.random.default_rng(seed)
    end = 3600.0 * hours
    t, times, torques = 0.0, [0.0], [150.0]
    while t < end:
        t += rng.uniform(2.0, 8.0)
        level = float(rng.uniform(150.0, 825.0))
        times += [t, t]
        torques += [torques[-1], level]
    return from_knots(times, torques, 'random tip-ins')


def per_message_read(path, topic, getter, limit):
    from mcap_ros2.reader import read_ros2_messages
    t0 = time.perf_counter()
    n = 0
    for m in read_ros2_messages(str(path), topics=[topic]):
        getter(m.ros_msg)
        n += 1
        if n >= limit:
            break
    return time.perf_counter() - t0, n


def verdict(ok: bool) -> str:
    return 'MET' if ok else 'NOT MET'


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--hours', type=float, default=1.0)
    ap.add_argument('--rate', type=float, default=1000.0, help='record rate, Hz')
    ap.add_argument('--baseline-fraction', type=float, default=0.05)
    ap.add_argument('--keep', help='directory to keep the files in (default: a temporary one)')
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.keep) as tmp:
        tmp = Path(tmp)
        bag = tmp / 'hour.mcap'
        spec = Run(rate=args.rate, duration=3600.0 * args.hours, manoeuvre=drive(args.hours))
        t0 = time.perf_counter()
        summary = record(spec, bag, progress=False)
        n = summary['records']
        print(f"file: {n:,} records x 3 topics ({args.hours:g} h at {args.rate:g} Hz), "
              f"{os.path.getsize(bag) / 1e9:.2f} GB, simulated and written in {time.perf_counter() - t0:.1f} s")

        # -- 1. the command, as a user runs it
        out_cli = tmp / 'report_cli'
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'analyse', str(bag), '--out',
                               str(out_cli)], capture_output=True, text=True)
        t_cli = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stdout, proc.stderr)
            return 1
        rep = json.loads((out_cli / 'report.json').read_text())
        print(f'truck-drivetrain analyse (child process, imports included): {t_cli:.2f} s '
              f'for {rep["n_samples"]:,} samples, {rep["averages"]:,} averages of {rep["segment"]}; '
              f'target <= {TARGET_S:g} s: {verdict(t_cli <= TARGET_S)}')
        print(f'  output spectrum peaks {", ".join(f"{f:.4g}" for f in rep["peaks_hz"]["output_autospectrum"])} Hz; '
              f'transfer function {", ".join(f"{f:.4g}" for f in rep["peaks_hz"]["transfer_function"])} Hz')

        # -- 2. stages in this process
        stages = {}
        t0 = time.perf_counter()
        with BagReader(bag) as r:
            sx = r.read_signal(analysis.DEFAULT_INPUT)
            sy = r.read_signal(analysis.DEFAULT_OUTPUT)
        stages['read (bulk CDR decode)'] = time.perf_counter() - t0
        t0 = time.perf_counter()
        a = analysis.analyse_signals(sx.t, sx.values, sy.t, sy.values, comfort=False)
        stages['resample + estimate + peaks + model'] = time.perf_counter() - t0
        t0 = time.perf_counter()
        from truck_drivetrain import comfort
        comfort.metrics(a.resampled.t, a.resampled.y)
        stages['ISO 2631 comfort metrics'] = time.perf_counter() - t0
        t0 = time.perf_counter()
        analysis.run_report(bag, tmp / 'report_inproc')
        t_inproc = time.perf_counter() - t0
        stages['whole run_report (incl. figures, files)'] = t_inproc
        print('in this process (warm imports):')
        for k, v in stages.items():
            print(f'  {k:<42}{v:8.2f} s')

        # -- 3. baselines
        t0 = time.perf_counter()
        kw = dict(fs=args.rate, nperseg=1024, noverlap=512, window='hann')
        scipy.signal.welch(a.resampled.x, **kw)
        scipy.signal.welch(a.resampled.y, **kw)
        scipy.signal.csd(a.resampled.x, a.resampled.y, **kw)
        t_floor = time.perf_counter() - t0
        limit = max(1000, int(n * args.baseline_fraction))
        t_pm = 0.0
        for topic, getter in ((analysis.DEFAULT_INPUT, lambda m: m.data),
                              (analysis.DEFAULT_OUTPUT, lambda m: m.accel.linear.x)):
            dt, got = per_message_read(bag, topic, getter, limit)
            t_pm += dt * n / got
        t_obvious = t_inproc - stages['read (bulk CDR decode)'] + t_pm
        print(f'baseline (a): the same report reading with mcap_ros2 per message: {t_obvious:.1f} s '
              f'(decode measured on {limit:,} messages per topic, scaled to {n:,}); '
              f'ratio {t_obvious / t_inproc:.1f}x slower than run_report')
        print(f'baseline (b): scipy.signal welch x2 + csd alone on the arrays: {t_floor:.2f} s; '
              f'run_report takes {t_inproc / t_floor:.1f}x that floor')
        print(f'real-time factor of the analysis: {3600.0 * args.hours / t_cli:,.0f}x')
    return 0


if __name__ == '__main__':
    sys.exit(main())
