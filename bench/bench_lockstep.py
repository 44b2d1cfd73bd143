"""Benchmark of issue 11: lockstep throughput with a Python controller, against a plain rclpy echo.

    python bench/bench_lockstep.py [--rounds 7] [--seconds 3] [--old-tree DIR]

1. baseline: a minimal rclpy echo node (subscribe, publish back) in its own
   process; this process, a Python "controller" on rclpy, publishes the next
   number as soon as the echo of the last one arrives: round trips per second.
2. the simulator in ``lockstep`` (100 Hz publish, recording): the same
   controller publishes engine/torque as soon as each vehicle/acceleration
   arrives, so the node advances one period per command: closed-loop periods
   per second.

Both loops are the same code on this side (one subscription callback that
publishes, on one executor), so the ratio is the node's cost over a bare
rclpy node. Both run all along and take turns, round after round: on a
shared machine the echo alone varied 1,900-3,200 round trips/s from one
10 s run to the next, so only rounds side by side compare. Target (issue 11):
periods/s >= 70 % of the echo round trips/s (median of the rounds' ratios).
The load average is printed beside the numbers.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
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
    """The controller's loop: publish on ``out`` each time ``back`` delivers, while active.

    Several share one executor (the harness's), so that each sees the same
    executor cost; only the active one answers.
    """

    def __init__(self, ros, out, back_topic, back_type, qos, make_reply, kick):
        self.times: list[float] = []
        self.pub = out
        self.make_reply = make_reply
        self.kick = kick              # the message that starts a round
        self.active = False
        ros.node.create_subscription(back_type, back_topic, self._on, qos)

    def _on(self, msg):
        if self.active:
            self.times.append(time.monotonic())
            self.pub.publish(self.make_reply(msg))

    def round(self, seconds: float, skip_s: float = 0.3) -> float:
        """Run the loop for ``seconds``; closed-loop periods per second after ``skip_s``."""
        self.times = []
        self.active = True
        self.pub.publish(self.kick)
        time.sleep(seconds)
        self.active = False
        time.sleep(0.05)              # what is in flight arrives and is not answered
        t = [x for x in self.times if x >= self.times[0] + skip_s] if self.times else []
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else float('nan')


def echo_loop(ros):
    """The baseline: a plain rclpy echo node in its own process, and this side's loop on it."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    proc = subprocess.Popen([PYTHON, '-c', _ECHO_NODE])
    q = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = ros.publisher('/echo_in', Float64, 10)
    pp = PingPong(ros, pub, '/echo_out', Float64, q, lambda m: Float64(data=m.data + 1.0),
                  Float64(data=0.0))
    ros.wait_for_subscribers(pub, timeout=30)
    ros.wait_until(lambda: ros.node.count_publishers('/echo_out') > 0, 30)
    return proc, pp


def lockstep_loop(ros, tree: str | None, tag: str):
    """The simulator in lockstep (100 Hz publish, recording) under namespace ``tag``, and the loop on it."""
    from geometry_msgs.msg import AccelStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    tmp = Path(tempfile.mkdtemp(prefix='bench_lockstep_'))
    env, cwd = ({'PYTHONPATH': tree}, str(tmp)) if tree else (None, None)
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'record_path': str(tmp / 'run.mcap')},
                           env=env, cwd=cwd, namespace=f'/{tag}').start()
    latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = ros.publisher(f'/{tag}/engine/torque', Float64, 10)
    pp = PingPong(ros, pub, f'/{tag}/vehicle/acceleration', AccelStamped, latest,
                  lambda m: Float64(data=150.0 - 4.0e4 * m.accel.linear.x), Float64(data=150.0))
    sim.wait_ready(ros, timeout=60)
    ros.wait_for_subscribers(pub, timeout=30)
    return sim, pp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=3.0, help='per round and loop')
    ap.add_argument('--rounds', type=int, default=7, help='echo/lockstep rounds, interleaved')
    ap.add_argument('--old-tree', default=None, help='also run the simulator of this source tree')
    args = ap.parse_args(argv)
    print(f'machine: {os.cpu_count()} cores, {load()} at start')
    loops, procs = {}, []
    try:
        with RosHarness('lockstep_controller') as ros:
            echo_proc, loops['echo'] = echo_loop(ros)
            procs.append(echo_proc)
            sim, loops['this'] = lockstep_loop(ros, None, 'this')
            procs.append(sim)
            if args.old_tree:
                old, loops['old'] = lockstep_loop(ros, args.old_tree, 'old')
                procs.append(old)
            time.sleep(1.0)
            rates = {k: [] for k in loops}
            for r in range(args.rounds):
                for name, pp in loops.items():
                    rates[name].append(pp.round(args.seconds))
                print(f'round {r + 1}: ' + ', '.join(f'{k} {v[-1]:.0f}/s' for k, v in rates.items())
                      + f' ({load()})', flush=True)
    finally:
        for p in procs:
            if isinstance(p, subprocess.Popen):
                p.send_signal(signal.SIGINT)
                p.wait(10)
            else:
                p.stop()
    med = {k: statistics.median(v) for k, v in rates.items()}
    ratios = [t / e for t, e in zip(rates['this'], rates['echo'])]
    print(f'baseline: rclpy echo round trips, median {med["echo"]:.0f} /s '
          f'({args.rounds} rounds of {args.seconds:g} s, interleaved)')
    print(f'simulator lockstep, Python controller: median {med["this"]:.0f} closed-loop periods/s')
    if 'old' in med:
        print(f'the simulator of {args.old_tree}: median {med["old"]:.0f} periods/s; '
              f'this / that = {med["this"] / med["old"]:.2f}')
    ratio = statistics.median(ratios)
    print(f'ratio periods/s / echo round trips/s, median of the rounds = {ratio:.2f} '
          f'(range {min(ratios):.2f}-{max(ratios):.2f}); target >= 0.70: '
          f'{"MET" if ratio >= 0.70 else "NOT MET"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
