"""Benchmark of issues 3 and 11: command-to-effect latency of the simulator over DDS.

    python bench/bench_latency.py [--trials 200] [--rates 100 1000] [--old-tree DIR]

For each publish rate, ``--trials`` times: ``~/reset`` (the truck at rest in
its equilibrium at 150 N·m, the acceleration constant to the bit), wait a
random 20-60 ms (so the command lands at a random phase of the publish
period), note the wall time, publish engine/torque = 825 N·m, and wait for

* **applied**: the first published tick that applies it (its
  engine/torque_applied is 825; that tick's vehicle/acceleration, computed
  with the new torque, goes out 5 µs before it);
* **acceleration moves**: the first vehicle/acceleration that differs from
  the resting value. The engine torque reaches the wheel through five
  inertias and springs, so the acceleration moves one tick (100 Hz) or two
  (1 kHz) after the tick that applied the torque: physics, not latency.

Latency is measured on CLOCK_MONOTONIC, shared by the processes; the probe
and the echo node run SCHED_FIFO 40 where allowed (``--no-rt``: not), so
that the instrument's own scheduling on a busy machine is not what is
measured. Targets: issue 3, p99 of *applied* <= 1.5 ms + one publish
period; issue 11, at 1 kHz, p99 of *applied* <= 1.5 ms. Baseline in the
same run: the round trip through a minimal rclpy echo node (subscribe,
publish back), the floor any node's reaction over DDS stands on.
``--old-tree DIR`` also measures the simulator of another source tree (e.g.
/work/main before issue 11) at 1 kHz, in the same run.
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / 'test'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))

from nodetools import PYTHON, RosHarness, SimulatorProcess, stamp_ns  # noqa: E402

_ECHO_NODE = """
import os, sys
if sys.argv[1:] == ['rt']:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
    except OSError:
        pass
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64
rclpy.init()
n = Node('echo_baseline')
pub = n.create_publisher(Float64, 'echo_out', 10)
n.create_subscription(Float64, 'echo_in', pub.publish, 10)
try:
    rclpy.spin(n)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def pct(values, q):
    return float(np.percentile(np.asarray(values), q))


def echo_baseline(trials: int, rt: bool) -> list[float]:
    """Round-trip times (ms) through a minimal rclpy echo node."""
    from std_msgs.msg import Float64
    p = subprocess.Popen([PYTHON, '-c', _ECHO_NODE, *(['rt'] if rt else [])])
    try:
        with RosHarness('echo_probe') as ros:
            back = ros.subscribe('/echo_out', Float64, keep=lambda m: m.data)
            pub = ros.publisher('/echo_in', Float64, 10)
            ros.wait_for_subscribers(pub, timeout=20)
            ros.wait_until(lambda: ros.node.count_publishers('/echo_out') > 0, 20)
            time.sleep(0.5)
            out = []
            for k in range(trials):
                n = len(back)
                t0 = time.monotonic_ns()
                pub.publish(Float64(data=float(k)))
                if back.wait_for(n + 1, timeout=2):
                    out.append((back.times()[n] - t0) / 1e6)
                time.sleep(random.uniform(0.005, 0.02))
            return out
    finally:
        p.send_signal(2)
        p.wait(10)


def sim_latency(rate: float, trials: int, tree: str | None = None) -> dict:
    import tempfile
    from geometry_msgs.msg import AccelStamped
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger
    env, cwd = ({'PYTHONPATH': tree}, tempfile.mkdtemp(prefix='bench_lat_')) if tree else (None, None)
    sim = SimulatorProcess(params={'publish_rate': rate}, env=env, cwd=cwd).start()
    try:
        with RosHarness('latency_probe') as ros:
            applied = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped,
                                keep=lambda m: (stamp_ns(m), m.accel.linear.x))
            pub = ros.publisher('/engine/torque', Float64, 10)
            sim.wait_ready(ros, timeout=60)
            ros.wait_for_subscribers(pub, timeout=30)
            assert acc.wait_for(10, timeout=10)
            reset = ros.node.create_client(Trigger, f'{sim.node_name}/reset')
            reset.wait_for_service(timeout_sec=10)
            t_applied, t_moved, ticks_after = [], [], []
            for _ in range(trials):
                reset.call_async(Trigger.Request())
                time.sleep(0.05)                       # reset acts at the next tick; settle
                resting = acc.last()[1]
                n_tq, n_acc = len(applied), len(acc)
                time.sleep(random.uniform(0.0, 1.0 / rate) + 0.01)
                t0 = time.monotonic_ns()
                pub.publish(Float64(data=825.0))
                ok1 = applied.wait_for(timeout=2, where=lambda v: v == 825.0, start=n_tq)
                ok2 = acc.wait_for(timeout=2, where=lambda m: m[1] != resting, start=n_acc)
                if not (ok1 and ok2):
                    continue
                tq_times, tq_vals = applied.times()[n_tq:], applied.snapshot()[n_tq:]
                k = next(i for i, v in enumerate(tq_vals) if v == 825.0)
                t_applied.append((tq_times[k] - t0) / 1e6)
                acc_all = acc.snapshot()[n_acc:]
                acc_t = acc.times()[n_acc:]
                j = next(i for i, m in enumerate(acc_all) if m[1] != resting)
                t_moved.append((acc_t[j] - t0) / 1e6)
                ticks_after.append(j - k)
                pub.publish(Float64(data=150.0))
        sim.stop()
    finally:
        sim.stop()
    return {'applied': t_applied, 'moved': t_moved, 'ticks_after': ticks_after}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--trials', type=int, default=200)
    ap.add_argument('--rates', type=float, nargs='+', default=[100.0, 1000.0])
    ap.add_argument('--old-tree', default=None, help='also measure the simulator of this source tree')
    ap.add_argument('--no-rt', action='store_true',
                    help='run the probe and the echo node on normal scheduling')
    args = ap.parse_args(argv)
    probe = 'normal scheduling'
    if not args.no_rt:
        # The instrument should not be what is late: the probe (and the threads rclpy
        # and DDS start in it, which inherit the policy) and the echo node run
        # SCHED_FIFO 40, below the simulator's loop (50).
        from truck_drivetrain.realtime import try_realtime_priority
        ok, probe = try_realtime_priority(40)
        args.no_rt = not ok
    load0 = os.getloadavg()
    print(f'machine: {os.cpu_count()} cores, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; '
          f'probe and echo node: {probe}')
    echo = echo_baseline(args.trials, rt=not args.no_rt)
    print(f'baseline: round trip through an rclpy echo node: p50 {pct(echo, 50):.3f} ms, '
          f'p99 {pct(echo, 99):.3f} ms ({len(echo)} trials)')
    verdicts = []
    runs = [(rate, None) for rate in args.rates] + ([(1000.0, args.old_tree)] if args.old_tree else [])
    for rate, tree in runs:
        r = sim_latency(rate, args.trials, tree)
        if tree:
            a = r['applied']
            print(f'the simulator of {tree} at {rate:g} Hz ({len(a)} trials): command -> tick applying it: '
                  f'p50 {pct(a, 50):.3f} ms, p99 {pct(a, 99):.3f} ms, max {max(a):.3f} ms; '
                  f'load {os.getloadavg()[0]:.2f}')
            continue
        period = 1e3 / rate
        a, m = r['applied'], r['moved']
        target = 1.5 + period
        print(f'simulator at {rate:g} Hz publish ({len(a)} trials): command -> tick applying it: '
              f'p50 {pct(a, 50):.3f} ms, p99 {pct(a, 99):.3f} ms, max {max(a):.3f} ms '
              f'(waiting for the next tick alone: uniform 0-{period:g} ms); '
              f'-> first acceleration that moves: p50 {pct(m, 50):.3f} ms, p99 {pct(m, 99):.3f} ms '
              f'({int(np.median(r["ticks_after"]))} tick(s) after the applying one)')
        print(f'  ratio: p99 (applied) / echo round-trip p99 = {pct(a, 99) / pct(echo, 99):.2f}; '
              f'load {os.getloadavg()[0]:.2f}')
        verdicts.append(f'  {rate:g} Hz: p99 {pct(a, 99):.3f} ms <= {target:.1f} ms (issue 3): '
                        f'{"MET" if pct(a, 99) <= target else "NOT MET"}')
        if rate == 1000.0:
            verdicts.append(f'  1 kHz: p99 {pct(a, 99):.3f} ms <= 1.5 ms (issue 11): '
                            f'{"MET" if pct(a, 99) <= 1.5 else "NOT MET"}')
    print('targets (p99 command-to-effect):')
    print('\n'.join(verdicts))
    load1 = os.getloadavg()
    print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
