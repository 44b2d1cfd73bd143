"""Benchmark of issue 11: lockstep throughput with a Python controller, against a plain rclpy echo.

    python bench/bench_lockstep.py [--seconds 20]

1. baseline: a minimal rclpy echo node (subscribe, publish back) in its own
   process; this process, a Python "controller" on rclpy, publishes the next
   number as soon as the echo of the last one arrives: round trips per second.
2. the simulator in ``lockstep`` (100 Hz publish, recording): the same
   controller publishes engine/torque as soon as each vehicle/acceleration
   arrives, so the node advances one period per command: closed-loop periods
   per second.

Both loops are the same code on this side (one subscription callback that
publishes), so the ratio is the node's cost over a bare rclpy node. Target
(issue 11): periods/s >= 70 % of the echo round trips/s. The load average is
printed beside the numbers.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / 'test'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))

from nodetools import PYTHON, RosHarness, SimulatorProcess  # noqa: E402

_ECHO_NODE = """
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64
rclpy.init()
n = Node('echo_baseline')
q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pub = n.create_publisher(Float64, 'echo_out', q)
n.create_subscription(Float64, 'echo_in', pub.publish, q)
try:
    rclpy.spin(n)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def load() -> str:
    a = os.getloadavg()
    return f'load {a[0]:.2f}/{a[1]:.2f}/{a[2]:.2f}'


class PingPong:
    """Publish on ``out`` each time ``back`` delivers (the controller's loop); counts per second."""

    def __init__(self, ros, out, back_topic, back_type, qos, make_reply):
        self.count = 0
        self.times = []
        self.pub = out
        self.make_reply = make_reply
        self.done = threading.Event()
        ros.node.create_subscription(back_type, back_topic, self._on, qos)

    def _on(self, msg):
        self.count += 1
        self.times.append(time.monotonic())
        if not self.done.is_set():
            self.pub.publish(self.make_reply(msg))

    def rate(self, skip_s: float = 1.0) -> float:
        t = [x for x in self.times if x >= self.times[0] + skip_s]
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else float('nan')


def echo_rate(seconds: float) -> float:
    from std_msgs.msg import Float64
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    p = subprocess.Popen([PYTHON, '-c', _ECHO_NODE])
    try:
        with RosHarness('echo_controller') as ros:
            q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
            pub = ros.publisher('/echo_in', Float64, 10)
            pp = PingPong(ros, pub, '/echo_out', Float64, q, lambda m: Float64(data=m.data + 1.0))
            ros.wait_for_subscribers(pub, timeout=30)
            ros.wait_until(lambda: ros.node.count_publishers('/echo_out') > 0, 30)
            time.sleep(0.5)
            pub.publish(Float64(data=0.0))
            time.sleep(seconds)
            pp.done.set()
            return pp.rate()
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(10)


def lockstep_rate(seconds: float, tree: str | None = None) -> tuple[float, str]:
    from geometry_msgs.msg import AccelStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    tmp = Path(tempfile.mkdtemp(prefix='bench_lockstep_'))
    env, cwd = ({'PYTHONPATH': tree}, str(tmp)) if tree else (None, None)
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'record_path': str(tmp / 'run.mcap')},
                           env=env, cwd=cwd).start()
    try:
        with RosHarness('lockstep_controller') as ros:
            latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
            pub = ros.publisher('/engine/torque', Float64, 10)
            pp = PingPong(ros, pub, '/vehicle/acceleration', AccelStamped, latest,
                          lambda m: Float64(data=150.0 - 4.0e4 * m.accel.linear.x))
            sim.wait_ready(ros, timeout=60)
            ros.wait_for_subscribers(pub, timeout=30)
            # the first state arrived before we could answer it (TRANSIENT_LOCAL): start the loop
            ros.wait_until(lambda: pp.count > 0, 20)
            pub.publish(Float64(data=150.0))
            time.sleep(seconds)
            pp.done.set()
            rate = pp.rate()
        rc = sim.stop()
    finally:
        sim.stop()
    return rate, f'exit {rc}'


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--old-tree', default=None, help='also run the simulator of this source tree')
    args = ap.parse_args(argv)
    print(f'machine: {os.cpu_count()} cores, {load()} at start')
    echo = echo_rate(args.seconds)
    print(f'baseline: rclpy echo round trips: {echo:.0f} /s ({args.seconds:g} s; {load()})', flush=True)
    lock, how = lockstep_rate(args.seconds)
    print(f'simulator lockstep, Python controller: {lock:.0f} closed-loop periods/s ({args.seconds:g} s; '
          f'{load()}; {how})')
    if args.old_tree:
        old, how = lockstep_rate(args.seconds, args.old_tree)
        print(f'the simulator of {args.old_tree}, the same: {old:.0f} periods/s ({load()}; {how}); '
              f'this tree / that one = {lock / old:.2f}')
    ratio = lock / echo
    print(f'ratio periods/s / echo round trips/s = {ratio:.2f}; target >= 0.70: '
          f'{"MET" if ratio >= 0.70 else "NOT MET"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
