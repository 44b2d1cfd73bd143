"""Benchmark of issue 3: soak, one hour of simulated time in fast mode, recording, watched.

    python bench/bench_soak.py [--sim-seconds 3600]

The simulator runs ``--sim-seconds`` in ``fast`` mode (1 ms step, 100 Hz
publish) recording to MCAP, while this process subscribes to its
acceleration (reliable, depth 1000) and /diagnostics. Every 0.25 s of wall
time the simulator's resident memory (psutil) is sampled with the
simulated time it had reached.

Reported:
* RSS growth after the first minute of simulated time: the largest RSS
  after t = 60 s minus the RSS at t = 60 s (target <= 5 MB);
* messages lost between publishing and recording (target 0): the node's
  own count of published state messages (final /diagnostics) against the
  messages in the file; the file's ticks contiguous from 0; every
  acceleration the subscriber received equal, bit for bit, to the recorded
  one with the same stamp;
* real-time factor, against the baseline measured in the same run: the
  offline ``truck-drivetrain simulate`` recording of the same hour
  (truck_drivetrain.simulation.record), which has no DDS in its way.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / 'test'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))

import psutil  # noqa: E402

from nodetools import RosHarness, SimulatorProcess, stamp_ns  # noqa: E402

MB = 1024 * 1024


def offline_baseline(sim_seconds: float, tmp: Path) -> float:
    """Real-time factor of the offline recording of the same run."""
    from truck_drivetrain.manoeuvres import from_knots
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import record
    spec = Run(duration=sim_seconds, manoeuvre=from_knots([0.0], [150.0]))
    out = record(spec, tmp / 'offline.mcap', progress=False)
    return out['real_time_factor']


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sim-seconds', type=float, default=3600.0)
    args = ap.parse_args(argv)
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import AccelStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from truck_drivetrain.recording import BagReader

    tmp = Path(tempfile.mkdtemp(prefix='bench_soak_'))
    path = tmp / 'soak.mcap'
    load0 = os.getloadavg()
    print(f'machine: {os.cpu_count()} cores, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}')
    samples = []   # (wall s, sim s, rss bytes)
    with RosHarness('soak_probe') as ros:
        def ours(m):
            for s in m.status:
                if s.name.endswith('simulator'):
                    return {'message': s.message, **{kv.key: kv.value for kv in s.values}}
        diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=ours)
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped,
                            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
                            keep=lambda m: (stamp_ns(m), m.accel.linear.x))
        sim = SimulatorProcess(params={'clock_mode': 'fast', 'duration': args.sim_seconds,
                                       'record_path': str(path)}).start()
        proc = psutil.Process(sim.pid)
        t0 = time.monotonic()
        stop = threading.Event()

        def sample():
            while not stop.is_set() and sim.alive():
                try:
                    rss = proc.memory_info().rss
                except psutil.NoSuchProcess:
                    break
                last = acc.last()
                samples.append((time.monotonic() - t0, (last[0] / 1e9) if last else 0.0, rss))
                stop.wait(0.25)
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        rc = sim.wait_exit(timeout=args.sim_seconds)      # at >= 1x; fails loudly if slower
        stop.set()
        sampler.join(2)
        time.sleep(0.5)
        wall = time.monotonic() - t0
        finals = [d for d in diag.snapshot() if d and d['message'].startswith('stopped')]
        received = acc.snapshot()
    print(f'simulator: exit {rc}; {args.sim_seconds:g} s simulated in {wall:.1f} s of wall time '
          f'(including start-up)')

    sims = np.array([s[1] for s in samples])
    rss = np.array([s[2] for s in samples]) / MB
    after = sims >= 60.0
    if after.any():
        base = rss[np.argmax(after)]
        growth = rss[after].max() - base
        print(f'RSS at t = 60 s {base:.1f} MB; largest after {rss[after].max():.1f} MB; at the end '
              f'{rss[after][-1]:.1f} MB; growth {growth:+.2f} MB over {sims[after][-1] - 60:.0f} s '
              f'simulated ({after.sum()} samples); target <= 5 MB: {"MET" if growth <= 5 else "NOT MET"}')
    else:
        growth = float('nan')
        print('RSS: the subscriber saw no state past t = 60 s; no growth measured')

    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
        n_js = len(bag.read_signal('/drivetrain/joint_states:position[wheel]'))
        n_tq = len(bag.read_signal('/engine/torque_applied'))
        intact = not bag.truncated
    ticks = int(round(args.sim_seconds * 100))
    contiguous = len(a) == ticks and a.t_ns[0] == 0 and bool(np.all(np.diff(a.t_ns) == 10_000_000))
    recorded = len(a) + n_js + n_tq
    rec = dict(zip(a.t_ns.tolist(), a.values.tolist()))
    mismatched = sum(1 for st, v in received if rec.get(st) != v)
    if finals:
        published = int(finals[-1]['messages_published'])
        print(f'published state messages (node count) {published}, recorded {recorded}: lost '
              f'{published - recorded}')
    else:
        published = None
        print(f'recorded {recorded} state messages (the final /diagnostics did not arrive)')
    print(f'recording: footer {"present" if intact else "MISSING"}, {len(a)} ticks of {ticks}, '
          f'contiguous from 0: {contiguous}; the subscriber received {len(received)} accelerations, '
          f'{mismatched} differ from the recording')
    lost_ok = contiguous and intact and mismatched == 0 and (published is None or published == recorded)
    print(f'target no message lost between published and recorded: {"MET" if lost_ok else "NOT MET"}')

    node_rtf = args.sim_seconds / samples[-1][0] if samples else float('nan')
    off = offline_baseline(args.sim_seconds, tmp)
    print(f'real-time factor: node {node_rtf:.0f}x (wall from start to the last sample); baseline, '
          f'offline simulate+record of the same run {off:.0f}x; ratio node/offline {node_rtf / off:.3f}')
    load1 = os.getloadavg()
    print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
    return 0 if rc == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
