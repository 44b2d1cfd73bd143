"""Benchmark of issues 3 and 11: command-to-effect latency of the simulator over DDS.

    python bench/bench_latency.py [--trials 200] [--rates 100 1000] [--old-tree DIR]
    python bench/bench_latency.py --player SECONDS

For each publish rate, ``--trials`` times: ``~/reset`` (the truck at rest in
its equilibrium at 150 N·m, the acceleration constant to the bit), wait a
random 20-60 ms (so the command lands at a random phase of the publish
period), note the time, publish engine/torque = 825 N·m, and find

* **the tick**: the first published tick that applies it (its
  engine/torque_applied is 825), at the time the simulator wrote that
  message (DDS source timestamp): command to effect in the plant;
* **seen here**: the same message's arrival in this process (DDS reception
  timestamp, before this process's executor runs): what a controller could
  sense at the earliest;
* **acceleration moves**: the first vehicle/acceleration that differs from
  the resting value, seen here. The engine torque reaches the wheel through
  five inertias and springs, so the acceleration moves one tick (100 Hz) or
  two (1 kHz) after the tick that applied the torque: physics, not latency.

Times are the middleware's, on the system clock the processes share, so
the probe's own executor (0.1-0.3 ms of Python per wake-up) is in neither
the simulator's figures nor the baseline's. The probe and the echo node run
SCHED_FIFO 40 where allowed (``--no-rt``: not). Baseline in the same run: a
minimal rclpy echo node (subscribe, publish back): its round trip (seen here)
and the time to its publish (source timestamp), the floor any node's
reaction over DDS stands on. Targets: issue 3, p99 seen here <= 1.5 ms + one
publish period; issue 11, at 1 kHz, p99 of the tick <= 1.5 ms.
``--old-tree DIR`` also measures the simulator of another source tree at
1 kHz, in the same run.

``--player SECONDS`` measures instead the bag_player's pace on the wall clock
(what test/test_bag_player.py checks on a /clock of its own, exactly, and on
the wall clock only as "never early"): a bag of 100 Hz commands replayed at
rate 1, the gaps between the commands' DDS source timestamps against the
recorded 10 ms, and, looped, the gap from the last command back to the first
(the recorded interval by design). Baseline in the same run: a minimal rclpy
node publishing on a 10 ms timer, measured the same way.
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

from nodetools import PYTHON, Collector, NodeProcess, RosHarness, SimulatorProcess, stamp_ns  # noqa: E402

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


_TIMER_NODE = """
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64
rclpy.init(args=sys.argv)
n = Node('timer_baseline')
pub = n.create_publisher(Float64, 'timer_out', 100)
k = [0.0]
def tick():
    k[0] += 1.0
    pub.publish(Float64(data=k[0]))
n.create_timer(0.01, tick)
try:
    rclpy.spin(n)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


def pct(values, q):
    return float(np.percentile(np.asarray(values), q))


def seen(node, topic, msg_type, keep, qos=100) -> Collector:
    """Every message on a topic as (kept value, received ns, source ns), the middleware's times
    (system clock): ``received``, its arrival in this process (DDS reception, before any
    executor); ``source``, when its publisher wrote it. So the probe's own executor is not
    part of what is measured."""
    col = Collector()
    node.create_subscription(msg_type, topic, lambda m, info: col(
        (keep(m), int(info['received_timestamp']), int(info['source_timestamp']))), qos)
    return col


def first(col: Collector, start: int, where, timeout: float):
    """The first item from index ``start`` whose kept value satisfies ``where`` (None after timeout)."""
    if not col.wait_for(timeout=timeout, where=lambda item: where(item[0]), start=start):
        return None
    return next(item for item in col.snapshot()[start:] if where(item[0]))


def echo_baseline(trials: int, rt: bool) -> dict:
    """Through a minimal rclpy echo node, ms: the round trip, and to the echo's publish."""
    from std_msgs.msg import Float64
    p = subprocess.Popen([PYTHON, '-c', _ECHO_NODE, *(['rt'] if rt else [])])
    try:
        with RosHarness('echo_probe') as ros:
            back = seen(ros.node, '/echo_out', Float64, lambda m: m.data)
            pub = ros.publisher('/echo_in', Float64, 10)
            ros.wait_for_subscribers(pub, timeout=20)
            ros.wait_until(lambda: ros.node.count_publishers('/echo_out') > 0, 20)
            time.sleep(0.5)
            out = {'round_trip': [], 'to_publish': []}
            for k in range(trials):
                n = len(back)
                t0 = time.time_ns()
                pub.publish(Float64(data=float(k)))
                got = first(back, n, lambda v, k=k: v == float(k), timeout=2)
                if got:
                    out['round_trip'].append((got[1] - t0) / 1e6)
                    out['to_publish'].append((got[2] - t0) / 1e6)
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
    out = {'tick': [], 'seen': [], 'moved': [], 'ticks_after': []}
    try:
        with RosHarness('latency_probe') as ros:
            applied = seen(ros.node, '/engine/torque_applied', Float64, lambda m: m.data)
            acc = seen(ros.node, '/vehicle/acceleration', AccelStamped,
                       lambda m: (stamp_ns(m), m.accel.linear.x))
            pub = ros.publisher('/engine/torque', Float64, 10)
            sim.wait_ready(ros, timeout=60)
            ros.wait_for_subscribers(pub, timeout=30)
            assert first(acc, 9, lambda v: True, timeout=10)
            reset = ros.node.create_client(Trigger, f'{sim.node_name}/reset')
            reset.wait_for_service(timeout_sec=10)
            for _ in range(trials):
                reset.call_async(Trigger.Request())
                time.sleep(0.05)                       # reset acts at the next tick; settle
                resting = acc.last()[0][1]
                n_tq, n_acc = len(applied), len(acc)
                time.sleep(random.uniform(0.0, 1.0 / rate) + 0.01)
                t0 = time.time_ns()
                pub.publish(Float64(data=825.0))
                tick = first(applied, n_tq, lambda v: v == 825.0, timeout=2)
                moved = first(acc, n_acc, lambda m: m[1] != resting, timeout=2)
                if tick and moved:
                    out['tick'].append((tick[2] - t0) / 1e6)
                    out['seen'].append((tick[1] - t0) / 1e6)
                    out['moved'].append((moved[1] - t0) / 1e6)
                    stamps = [m[0] for m, _, _ in acc.snapshot()[n_acc:]]
                    out['ticks_after'].append(stamps.index(moved[0][0]) - _index_of_tick(acc, n_acc, tick))
                pub.publish(Float64(data=150.0))
        sim.stop()
    finally:
        sim.stop()
    return out


def _index_of_tick(acc: Collector, start: int, tick) -> int:
    """Index (from ``start``) of the acceleration published with the torque ``tick`` (same source time, +-0.2 ms)."""
    src = tick[2]
    diffs = [abs(s - src) for _, _, s in acc.snapshot()[start:]]
    return int(np.argmin(diffs))


def gap_errors(col: Collector) -> np.ndarray:
    """|gap - 10 ms| between consecutive messages' source timestamps, ms."""
    src = np.array([s for _, _, s in col.snapshot()], dtype=np.int64)
    return np.abs(np.diff(src) / 1e6 - 10.0)


def player_pace(seconds: float) -> int:
    """The bag player's wall-clock pace (straight and looped) against a 10 ms rclpy timer."""
    import tempfile
    from std_msgs.msg import Float64
    from truck_drivetrain.recording import Recorder
    tmp = Path(tempfile.mkdtemp(prefix='bench_pace_'))
    n = int(seconds * 100)
    for name, count in (('long', n), ('short', 20)):
        with Recorder(tmp / f'{name}.mcap', ['flywheel', 'wheel']) as rec:
            for k in range(count):
                rec.write_command('engine/torque', k * 10_000_000, float(k))
    ns = f'/pace{os.getpid()}'   # topics of this run only (a domain is shared by any bench here)
    with RosHarness('pace_probe') as ros:
        straight = seen(ros.node, f'{ns}/engine/torque', Float64, lambda m: m.data, qos=1000)
        with NodeProcess('bag_player', namespace=ns, params={'bag_path': str(tmp / 'long.mcap'),
                                                             'subscriber_timeout': 20.0}) as pl:
            pl.wait_exit(seconds + 60)
        straight.wait_for(n, timeout=20)
        assert [v for v, _, _ in straight.snapshot()] == list(range(n)), 'lost or foreign commands'
        player = gap_errors(straight)
        looped = seen(ros.node, f'{ns}/loop/engine/torque', Float64, lambda m: m.data, qos=1000)
        with NodeProcess('bag_player', namespace=f'{ns}/loop',
                         params={'bag_path': str(tmp / 'short.mcap'), 'loop': True,
                                 'subscriber_timeout': 20.0}):
            looped.wait_for(n, timeout=seconds + 60)
        values = np.array([v for v, _, _ in looped.snapshot()])
        assert np.array_equal(values, np.arange(len(values)) % 20), 'lost or foreign commands'
        errors = gap_errors(looped)
        restart = errors[values[1:] == 0.0]          # the gaps back to the first command
        timed = seen(ros.node, f'{ns}/timer_out', Float64, lambda m: m.data, qos=1000)
        p = subprocess.Popen([PYTHON, '-c', _TIMER_NODE, '--ros-args', '-r', f'__ns:={ns}'])
        try:
            timed.wait_for(n + 1, timeout=seconds + 60)
        finally:
            p.send_signal(2)
            p.wait(10)
        timer = gap_errors(timed)[:n]
    show = lambda e: f'p50 {pct(e, 50):.3f} ms, p99 {pct(e, 99):.3f} ms, max {e.max():.3f} ms'  # noqa: E731
    print(f'baseline: rclpy node on a 10 ms timer, {len(timer)} gaps: |gap - 10 ms| {show(timer)}')
    print(f'bag_player, rate 1, {len(player)} gaps: |gap - 10 ms| {show(player)}; '
          f'p99 {pct(player, 99) / max(pct(timer, 99), 1e-6):.2f}x the timer\'s')
    print(f'bag_player looped (20 commands), {len(restart)} restarts: |gap - 10 ms| back to the first '
          f'{show(restart)}; all gaps {show(errors)}; p99 {pct(errors, 99) / max(pct(timer, 99), 1e-6):.2f}x '
          f'the timer\'s')
    load1 = os.getloadavg()
    print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--trials', type=int, default=200)
    ap.add_argument('--rates', type=float, nargs='+', default=[100.0, 1000.0])
    ap.add_argument('--old-tree', default=None, help='also measure the simulator of this source tree')
    ap.add_argument('--no-rt', action='store_true',
                    help='run the probe and the echo node on normal scheduling')
    ap.add_argument('--player', type=float, default=0.0, metavar='SECONDS',
                    help="only the bag player's wall-clock pace, SECONDS of 100 Hz commands")
    args = ap.parse_args(argv)
    if args.player > 0:
        return player_pace(args.player)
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
    e = echo_baseline(args.trials, rt=not args.no_rt)
    echo = e['round_trip']
    print(f'baseline: rclpy echo node, {len(echo)} trials: round trip p50 {pct(echo, 50):.3f} ms, '
          f'p99 {pct(echo, 99):.3f} ms; to its publish p50 {pct(e["to_publish"], 50):.3f} ms, '
          f'p99 {pct(e["to_publish"], 99):.3f} ms')
    verdicts = []
    runs = [(rate, None) for rate in args.rates] + ([(1000.0, args.old_tree)] if args.old_tree else [])
    for rate, tree in runs:
        r = sim_latency(rate, args.trials, tree)
        a, seen, m = r['tick'], r['seen'], r['moved']
        who = f'the simulator of {tree}' if tree else 'simulator'
        period = 1e3 / rate
        print(f'{who} at {rate:g} Hz publish ({len(a)} trials): command -> the tick applying it '
              f'(its publish): p50 {pct(a, 50):.3f} ms, p99 {pct(a, 99):.3f} ms, max {max(a):.3f} ms '
              f'(waiting for the next tick alone: uniform 0-{period:g} ms); seen here: p50 '
              f'{pct(seen, 50):.3f} ms, p99 {pct(seen, 99):.3f} ms; first acceleration that moves, seen '
              f'here: p50 {pct(m, 50):.3f} ms, p99 {pct(m, 99):.3f} ms '
              f'({int(np.median(r["ticks_after"]))} tick(s) after the applying one)')
        print(f'  ratios: p99 (tick) / echo to-publish p99 = {pct(a, 99) / pct(e["to_publish"], 99):.2f}; '
              f'p99 (seen) / echo round-trip p99 = {pct(seen, 99) / pct(echo, 99):.2f}; '
              f'load {os.getloadavg()[0]:.2f}')
        if tree:
            continue
        target = 1.5 + period
        verdicts.append(f'  {rate:g} Hz: p99 {pct(seen, 99):.3f} ms (seen here) <= {target:.1f} ms (issue 3): '
                        f'{"MET" if pct(seen, 99) <= target else "NOT MET"}')
        if rate == 1000.0:
            verdicts.append(f'  1 kHz: p99 {pct(a, 99):.3f} ms (the tick) <= 1.5 ms (issue 11): '
                            f'{"MET" if pct(a, 99) <= 1.5 else "NOT MET"}; seen here '
                            f'{pct(seen, 99):.3f} ms')
    print('targets (p99 command-to-effect):')
    print('\n'.join(verdicts))
    load1 = os.getloadavg()
    print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
