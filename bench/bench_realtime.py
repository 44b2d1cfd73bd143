"""Benchmark of issue 3: the simulator's real-time loop (lateness, missed steps, CPU).

    python bench/bench_realtime.py [--seconds 60] [--baseline-seconds 20] [--no-commands]
    python bench/bench_realtime.py --foxglove [--seconds 30] [--rounds 2]

Runs, one after the other, each in its own process over real DDS (localhost):

1. baseline: an empty rclpy node with a 100 Hz timer (SingleThreadedExecutor),
   its CPU % of one core;
2. the simulator node, 1 ms step, 1 kHz publish, recording to MCAP, for
   ``--seconds``: step lateness p50/p99/max and overruns (from its own
   /diagnostics), CPU % (psutil, user + system, after a 2 s warm-up);
3. the same at 100 Hz publish;
4. for comparison, ``--baseline-seconds`` each: the same node at 1 kHz with
   its loop thread on normal scheduling (TRUCK_DRIVETRAIN_RT_PRIORITY=0),
   and the arrangement the node does *not* use: the same work (stepper +
   three publishes per tick) in an rclpy timer callback under a
   MultiThreadedExecutor, its lateness against the same absolute deadlines.

In 2-4 a second process publishes engine/torque at 1 kHz (a controller),
so the loop competes with subscription callbacks (``--no-commands`` to
switch that off). Targets (issue 3): p99 lateness <= 0.2 ms, no missed
steps, CPU <= 25 % at 100 Hz publish. The machine is shared: the load
average is printed with the numbers.

``--foxglove`` (issue 12) runs instead the 1 kHz case with the node's
Foxglove server off and on (one WebSocket client in this process subscribed
to every channel), interleaved ``--rounds`` times, and prints p99 lateness
and CPU of each with their ratio (target: on <= 1.2x off), then the cost of
one hand-over (LiveChannel.log) with no client, a reading client and a
client that stopped reading.
"""
from __future__ import annotations

import argparse
import json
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

import psutil  # noqa: E402

from nodetools import PYTHON, RosHarness, SimulatorProcess  # noqa: E402

_EMPTY_TIMER_NODE = """
import rclpy, sys
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
rclpy.init()
n = Node('empty_timer_baseline')
n.create_timer(0.01, lambda: None)
try:
    rclpy.spin(n)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""

_TIMER_ARRANGEMENT = """
import json, sys, time, rclpy, numpy as np
from rclpy.node import Node
from rclpy.executors import MultiThreadedExecutor
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from std_msgs.msg import Float64
from geometry_msgs.msg import AccelStamped
from sensor_msgs.msg import JointState
from truck_drivetrain.params import Params
from truck_drivetrain.run import Run
from truck_drivetrain.stepper import Stepper
from truck_drivetrain.realtime import LatenessHistogram, stamp_ns
rate, seconds = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = Node('timer_arrangement')
st = Stepper(Params(), Run(rate=rate, duration=0.0))
pj = node.create_publisher(JointState, 'drivetrain/joint_states', 10)
pa = node.create_publisher(AccelStamped, 'vehicle/acceleration', 10)
pt = node.create_publisher(Float64, 'engine/torque_applied', 10)
cmd = [150.0]
node.create_subscription(Float64, 'engine/torque', lambda m: cmd.__setitem__(0, m.data), 100,
                         callback_group=MutuallyExclusiveCallbackGroup())
hist, overruns = LatenessHistogram(), [0]
js = JointState(name=list(st.joints))
t0 = [None]
def tick():
    now = time.monotonic_ns()
    if t0[0] is None:
        t0[0] = now
    late = now - (t0[0] + stamp_ns(st.k, rate))
    hist.add(late)
    if late > 1e9 / rate:
        overruns[0] += 1
    M_e = cmd[0]
    a = st.acceleration(M_e)
    js.position = st.x[:st.n].tolist(); js.velocity = st.x[st.n:].tolist(); pj.publish(js)
    m = AccelStamped(); m.accel.linear.x = a; pa.publish(m)
    pt.publish(Float64(data=M_e))
    st.advance(M_e)
node.create_timer(1.0 / rate, tick, callback_group=MutuallyExclusiveCallbackGroup())
ex = MultiThreadedExecutor(num_threads=2)
ex.add_node(node)
import threading, os
threading.Thread(target=ex.spin, daemon=True).start()
time.sleep(seconds)
print(json.dumps({'p50_ms': hist.percentile(50) / 1e6, 'p99_ms': hist.percentile(99) / 1e6,
                  'max_ms': hist.max_ns / 1e6, 'ticks': hist.count, 'overruns': overruns[0],
                  'due': int(seconds * rate)}), flush=True)
os._exit(0)
"""


def cpu_percent(proc: psutil.Process, seconds: float) -> float:
    """CPU % of one core used by ``proc`` (and its threads) over the next ``seconds``."""
    c0, t0 = proc.cpu_times(), time.monotonic()
    time.sleep(seconds)
    c1, t1 = proc.cpu_times(), time.monotonic()
    return 100.0 * ((c1.user - c0.user) + (c1.system - c0.system)) / (t1 - t0)


def baseline_cpu(seconds: float) -> float:
    p = subprocess.Popen([PYTHON, '-c', _EMPTY_TIMER_NODE])
    try:
        time.sleep(2.0)
        return cpu_percent(psutil.Process(p.pid), seconds)
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(10)


class CommandStream:
    """engine/torque at ``rate`` Hz from this process (a controller's load on the node)."""

    def __init__(self, ros: RosHarness, rate: float = 1000.0):
        from std_msgs.msg import Float64
        self.pub = ros.publisher('/engine/torque', Float64, 100)
        self.msg_type, self.rate = Float64, rate
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        t0 = time.monotonic()
        k = 0
        while not self.stop.is_set():
            k += 1
            self.pub.publish(self.msg_type(data=150.0 + (k % 100)))
            self.sent += 1
            delay = t0 + k / self.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2)


def run_node(rate: float, seconds: float, commands: bool, rt_priority: int | None = None,
             foxglove: bool = False) -> dict:
    """The simulator at ``rate`` Hz publish; ``rt_priority`` None: the node's default (FIFO 50).

    ``foxglove``: with its Foxglove server on and one client (this process)
    subscribed to every channel it serves.
    """
    from contextlib import nullcontext

    from diagnostic_msgs.msg import DiagnosticArray
    tmp = Path(tempfile.mkdtemp(prefix='bench_rt_'))
    env = {'TRUCK_DRIVETRAIN_RT_PRIORITY': str(rt_priority)} if rt_priority is not None else None
    params = {'publish_rate': rate, 'record_path': str(tmp / 'run.mcap')}
    if foxglove:
        from foxglove_client import FoxgloveClient, free_port
        params['foxglove_port'] = port = free_port()
    sim = SimulatorProcess(params=params, env=env).start()
    fox = None
    try:
        with RosHarness('bench_rt_probe') as ros, \
                (FoxgloveClient(f'ws://127.0.0.1:{port}', keep=False) if foxglove else nullcontext()) as fox:
            def ours(m):
                for s in m.status:
                    if s.name.endswith('simulator'):
                        return {kv.key: kv.value for kv in s.values}
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=ours)
            sim.wait_ready(ros)
            stream = CommandStream(ros) if commands else None
            if stream:
                ros.wait_for_subscribers(stream.pub)
                stream.__enter__()
            time.sleep(2.0)                          # warm-up before measuring CPU
            cpu = cpu_percent(psutil.Process(sim.pid), seconds)
            if stream:
                stream.__exit__()
            n = len(diag)
            diag.wait_for(n + 1, timeout=3)
            d = diag.last()
        rc = sim.stop()
    finally:
        sim.stop()
    return {'rate_hz': rate, 'cpu_percent': cpu, 'p50_ms': float(d['late_step_p50_total_ms']),
            'p99_ms': float(d['late_step_p99_total_ms']), 'max_ms': float(d['late_step_max_total_ms']),
            'overruns': int(d['step_overruns']), 'ticks': int(d['publish_ticks']),
            'commands_received': int(d['commands_received']), 'scheduling': d['loop_scheduling'],
            'exit_code': rc, 'foxglove_received': fox.received if fox is not None else 0,
            'foxglove_channels': len(fox.topics) if fox is not None else 0}


def handover_cost(n: int = 20000) -> dict:
    """Wall time of one LiveChannel.log call (an AccelStamped's CDR), in µs: p50, p99, max.

    With a client subscribed that reads, and with one that has stopped
    reading (its socket full): the loop's side must cost the same in both.
    """
    import asyncio

    import numpy as np
    import websockets
    from geometry_msgs.msg import AccelStamped
    from rclpy.serialization import serialize_message

    from foxglove_client import FoxgloveClient
    from truck_drivetrain.nodes.foxglove_live import LiveServer

    data = serialize_message(AccelStamped())

    def measure(ch):
        out = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter_ns()
            ch.log(data, k)
            out[k] = time.perf_counter_ns() - t0
            if k % 10 == 0:
                time.sleep(1e-4)   # about the pace of a 1 kHz loop with 3 topics, compressed
        return {'p50_us': np.percentile(out, 50) / 1e3, 'p99_us': np.percentile(out, 99) / 1e3,
                'max_us': out.max() / 1e3}

    srv = LiveServer('127.0.0.1', 0)
    ch = srv.channel('/vehicle/acceleration', 'geometry_msgs/msg/AccelStamped')
    try:
        res = {'none': measure(ch)}
        with FoxgloveClient(srv.url, ['/vehicle/acceleration'], keep=False) as fox:
            time.sleep(0.3)
            res['reading'] = measure(ch)
        res['reading']['received'] = fox.received

        async def stalled():
            # subscribes, then never reads again: the server's queue for it fills
            ws = await websockets.connect(srv.url, subprotocols=['foxglove.sdk.v1'], max_size=None)
            cid = None
            while cid is None:
                m = json.loads(await ws.recv())
                if m['op'] == 'advertise':
                    cid = m['channels'][0]['id']
            await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [{'id': 1, 'channelId': cid}]}))
            await asyncio.sleep(0.3)
            res['stalled'] = await asyncio.get_running_loop().run_in_executor(None, measure, ch)
            ws.transport.abort()
        asyncio.run(stalled())
    finally:
        srv.close()
    return res


def foxglove_comparison(seconds: float, rounds: int, commands: bool) -> int:
    """1 kHz real-time run, server off against on with one client subscribed, interleaved."""
    runs = {False: [], True: []}
    for _ in range(rounds):
        for on in (False, True):
            r = run_node(1000.0, seconds, commands, foxglove=on)
            runs[on].append(r)
            print(f'  1 kHz, Foxglove server {"on, 1 client on every channel" if on else "off"}, '
                  f'{seconds:g} s: lateness p50 {r["p50_ms"]:.4f} ms, p99 {r["p99_ms"]:.4f} ms, '
                  f'max {r["max_ms"]:.3f} ms; overruns {r["overruns"]} of {r["ticks"]}; CPU '
                  f'{r["cpu_percent"]:.1f} %' + (f'; client received {r["foxglove_received"]} messages '
                                                 f'on {r["foxglove_channels"]} channels' if on else ''),
                  flush=True)
    import statistics
    med = lambda on, key: statistics.median(r[key] for r in runs[on])  # noqa: E731
    p99_off, p99_on = med(False, 'p99_ms'), med(True, 'p99_ms')
    cpu_off, cpu_on = med(False, 'cpu_percent'), med(True, 'cpu_percent')
    r_p99, r_cpu = p99_on / max(p99_off, 1e-6), cpu_on / max(cpu_off, 1e-6)
    print(f'foxglove, median of {rounds}: p99 lateness off {p99_off:.4f} ms, on {p99_on:.4f} ms '
          f'({r_p99:.2f}x); CPU off {cpu_off:.1f} %, on {cpu_on:.1f} % ({r_cpu:.2f}x)')
    h = handover_cost()
    for case, v in h.items():
        print(f'  LiveChannel.log hand-over, client {case}: p50 {v["p50_us"]:.2f} µs, p99 '
              f'{v["p99_us"]:.2f} µs, max {v["max_us"]:.1f} µs per message')
    print(f'target: no worse than 1.2x with the server on: p99 {r_p99:.2f}x {verdict(r_p99 <= 1.2)}, '
          f'CPU {r_cpu:.2f}x {verdict(r_cpu <= 1.2)}')
    return 0


def run_timer_arrangement(rate: float, seconds: float, commands: bool) -> dict:
    p = subprocess.Popen([PYTHON, '-c', _TIMER_ARRANGEMENT, str(rate), str(seconds)],
                         stdout=subprocess.PIPE, text=True)
    with RosHarness('bench_timer_probe') as ros:
        stream = CommandStream(ros) if commands else None
        if stream:
            try:
                ros.wait_for_subscribers(stream.pub, timeout=10)
                stream.__enter__()
            except TimeoutError:
                stream = None
        out, _ = p.communicate(timeout=seconds + 60)
        if stream:
            stream.__exit__()
    return {'rate_hz': rate, **json.loads(out.strip().splitlines()[-1])}


def verdict(ok: bool) -> str:
    return 'MET' if ok else 'NOT MET'


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0, help='per simulator run (issue: 60)')
    ap.add_argument('--baseline-seconds', type=float, default=20.0)
    ap.add_argument('--no-commands', action='store_true', help='no 1 kHz command stream')
    ap.add_argument('--foxglove', action='store_true',
                    help='only the Foxglove comparison: 1 kHz with the server off and on (one client '
                         'subscribed to every channel), --seconds each, --rounds times interleaved')
    ap.add_argument('--rounds', type=int, default=2, help='--foxglove: off/on pairs (median taken)')
    args = ap.parse_args(argv)
    commands = not args.no_commands
    load0 = os.getloadavg()
    print(f'machine: {os.cpu_count()} cores, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}'
          f' at start; command stream: {"1 kHz engine/torque" if commands else "none"}')
    if args.foxglove:
        code = foxglove_comparison(args.seconds, args.rounds, commands)
        load1 = os.getloadavg()
        print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
        return code

    base = baseline_cpu(args.baseline_seconds)
    print(f'baseline: empty rclpy 100 Hz timer node: CPU {base:.2f} % of one core '
          f'({args.baseline_seconds:g} s)')
    results = {}
    for rate in (1000.0, 100.0):
        r = run_node(rate, args.seconds, commands)
        results[rate] = r
        print(f'simulator, 1 ms step, {rate:g} Hz publish, recording, {args.seconds:g} s, loop thread '
              f'{r["scheduling"]}: lateness p50 {r["p50_ms"]:.4f} ms, p99 {r["p99_ms"]:.4f} ms, '
              f'max {r["max_ms"]:.3f} ms; overruns (missed deadlines) {r["overruns"]} of {r["ticks"]} '
              f'ticks; CPU {r["cpu_percent"]:.1f} % ({r["cpu_percent"] / base:.1f}x the empty timer node); '
              f'{r["commands_received"]} commands received; exit {r["exit_code"]}')
    plain = run_node(1000.0, args.baseline_seconds, commands, rt_priority=0)
    print(f'comparison, the same loop thread without SCHED_FIFO, 1 kHz, {args.baseline_seconds:g} s: '
          f'lateness p50 {plain["p50_ms"]:.4f} ms, p99 {plain["p99_ms"]:.4f} ms, max {plain["max_ms"]:.3f} ms; '
          f'overruns {plain["overruns"]} of {plain["ticks"]}; CPU {plain["cpu_percent"]:.1f} %')
    alt = run_timer_arrangement(1000.0, args.baseline_seconds, commands)
    print(f'comparison, rclpy timer in a MultiThreadedExecutor, same work at 1 kHz, '
          f'{args.baseline_seconds:g} s: lateness p50 {alt["p50_ms"]:.4f} ms, p99 {alt["p99_ms"]:.4f} ms, '
          f'max {alt["max_ms"]:.3f} ms, overruns {alt["overruns"]}; {alt["ticks"]} ticks ran of '
          f'{alt["due"]} due')
    r1, r100 = results[1000.0], results[100.0]
    print(f'ratios at 1 kHz, p99 lateness against the loop thread as the node runs it: '
          f'without SCHED_FIFO {plain["p99_ms"] / max(r1["p99_ms"], 1e-6):.1f}x, '
          f'rclpy timer {alt["p99_ms"] / max(r1["p99_ms"], 1e-6):.1f}x')
    load1 = os.getloadavg()
    print(f'load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}')
    print('targets:')
    for rate, r in results.items():
        print(f'  {rate:g} Hz: p99 lateness <= 0.2 ms: {r["p99_ms"]:.4f} ms {verdict(r["p99_ms"] <= 0.2)}; '
              f'no missed steps: {r["overruns"]} {verdict(r["overruns"] == 0)}')
    print(f'  CPU <= 25 % at 100 Hz publish: {r100["cpu_percent"]:.1f} % {verdict(r100["cpu_percent"] <= 25)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
