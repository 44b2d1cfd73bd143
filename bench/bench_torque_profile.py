"""torque_profile on the wall clock: how regularly it publishes, against a bare rclpy timer node.

    python bench/bench_torque_profile.py [--rate 100] [--seconds 10] [--rounds 3]

What test_hil no longer asserts (a loaded machine breaks any wall-clock
bound): a profile at ``--rate`` Hz for ``--seconds`` s of manoeuvre time,
the intervals between its messages as the middleware stamped them when
they were written (DDS source timestamps, so the probe's own executor is in
no figure), their error against 1/rate (p50, p99, max), the periods its
timer skipped (an interval of 1.5 periods or more) and the messages it sent
against seconds·rate + 1. Baseline in the same run, in alternation: a
minimal rclpy node that waits for the same subscriber, then publishes
Float64 from a wall timer at the same rate with the same QoS for the same
time (the floor of any rclpy timer publisher on this machine). Printed: each run, then the
ratio of the p99 errors (profile / baseline; 1 means the manoeuvre costs the
timer nothing). The machine is shared: the load average is printed too.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / 'test'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))

from nodetools import PYTHON, Collector, NodeProcess, RosHarness  # noqa: E402

_TIMER_NODE = """
import sys
import time
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64
rate, seconds = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = Node('timer_baseline')
pub = node.create_publisher(Float64, 'engine/torque', QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
t_first = []
def tick():
    # as torque_profile: a message per timer call until `seconds` (and half a period) have passed
    now = time.monotonic()
    if now - t_first[0] > seconds + 0.5 / rate:
        raise SystemExit
    pub.publish(Float64(data=now - t_first[0]))
def start():
    if pub.get_subscription_count() and not t_first:   # as torque_profile: once matched
        starter.cancel()
        t_first.append(time.monotonic())
        tick()
        node.create_timer(1.0 / rate, tick)
starter = node.create_timer(0.02, start)
try:
    rclpy.spin(node)
except SystemExit:
    pass
"""


def measure(ros: RosHarness, start, rate: float, count: int) -> dict:
    """Start one publisher of engine/torque (``start()`` returns its process), collect its run."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    col = Collector()
    qos = QoSProfile(depth=count + 10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    sub = ros.node.create_subscription(Float64, '/engine/torque',
                                       lambda m, info: col(int(info['source_timestamp'])), qos)
    proc = start()
    try:
        proc.wait(timeout=120)
        col.wait_for(count, timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
        ros.node.destroy_subscription(sub)
    src = np.array(col.snapshot(), dtype=np.int64)
    err_ms = (np.diff(src) - 1e9 / rate) / 1e6
    return {'n': len(src), 'p50': float(np.percentile(np.abs(err_ms), 50)),
            'p99': float(np.percentile(np.abs(err_ms), 99)), 'max': float(np.max(np.abs(err_ms))),
            'skipped': int(np.sum(np.diff(src) >= 1.5e9 / rate))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rate', type=float, default=100.0, help='Hz')
    ap.add_argument('--seconds', type=float, default=10.0, help='manoeuvre time per run, s')
    ap.add_argument('--rounds', type=int, default=3)
    args = ap.parse_args(argv)
    count = int(round(args.seconds * args.rate)) + 1     # τ = 0 .. seconds, both ends
    load = os.getloadavg()
    print(f'machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; '
          f'{args.rate:g} Hz for {args.seconds:g} s ({count} messages a run), {args.rounds} rounds')

    def profile():
        node = NodeProcess('torque_profile', params={
            'manoeuvre': 'chirp', 'f0': 0.2, 'f1': min(20.0, 0.4 * args.rate), 't_on': 0.0,
            'sweep_time': args.seconds, 'rate': args.rate, 'duration': args.seconds}).start()
        return node.proc

    def baseline():
        return subprocess.Popen([PYTHON, '-c', _TIMER_NODE, str(args.rate), str(args.seconds)])
    runs = {'baseline (bare rclpy timer node)': [], 'torque_profile': []}
    with RosHarness('profile_bench_probe') as ros:
        for k in range(args.rounds):
            for (name, out), start in zip(runs.items(), (baseline, profile)):
                r = measure(ros, start, args.rate, count)
                out.append(r)
                print(f'round {k + 1} {name}: {r["n"]}/{count} messages, |interval - 1/rate| p50 '
                      f'{r["p50"]:.3f} ms, p99 {r["p99"]:.3f} ms, max {r["max"]:.3f} ms, '
                      f'{r["skipped"]} period(s) skipped; load {os.getloadavg()[0]:.2f}')
    (bname, base), (pname, prof) = runs.items()
    b99 = float(np.median([r['p99'] for r in base]))
    p99 = float(np.median([r['p99'] for r in prof]))
    print(f'median over rounds: p99 |interval error| {pname} {p99:.3f} ms, {bname} {b99:.3f} ms: '
          f'ratio {p99 / b99 if b99 > 0 else float("inf"):.2f}; messages {sum(r["n"] for r in prof)} vs '
          f'{sum(r["n"] for r in base)} of {args.rounds * count} each; skipped periods '
          f'{sum(r["skipped"] for r in prof)} vs {sum(r["skipped"] for r in base)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
