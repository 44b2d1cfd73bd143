"""Benchmark of issue 11: the simulator's real-time loop at 1 kHz (lateness, missed deadlines, CPU).

    python bench/bench_realtime.py [--seconds 60] [--short 20] [--only NAME ...] [--old-tree /work/main]
    python bench/bench_realtime.py --foxglove [--seconds 30] [--rounds 2]

Each run is the simulator in its own process over real DDS (localhost),
1 ms step, recording to MCAP, a 1 kHz engine/torque stream from this
process (a controller), measured from the node's own /diagnostics
(lateness of every tick against its absolute deadline: p50, p99, p99.9,
max; missed deadlines = ticks more than one period late) and CPU (psutil,
user + system of the node's process and its children, after a 2 s warm-up).

Runs (``--only`` picks some):

``timer``     baseline: an empty rclpy node with a 1 kHz timer, its CPU % of one core;
``process``   the node as it runs by default: the loop in a process of its own, SCHED_FIFO 50,
              its middleware threads SCHED_FIFO 45, 1 kHz publish (``--seconds``);
``process-100hz``  the same at 100 Hz publish (``--seconds``);
``process-burst``  100 Hz publish under a 10 kHz engine/torque stream (``--short``; the unit test's
              burst of 10,000 commands, sustained), against ``process-100hz``;
``process-load``   1 kHz, plus a parameter change every 100 ms through the parameter service
              (from this process) and a 1 kHz subscriber on every published topic (another
              process) (``--seconds``);
``process-normal`` the loop's process on normal scheduling (TRUCK_DRIVETRAIN_RT_PRIORITY=0);
``process-pinned`` SCHED_FIFO and pinned to CPU 1 (TRUCK_DRIVETRAIN_RT_CPUS=1);
``process-prio80`` SCHED_FIFO 80 instead of 50 (above the kernel's interrupt threads, 50);
``process-ddsnormal`` the loop process's middleware threads on normal scheduling
              (TRUCK_DRIVETRAIN_RT_DDS_PRIORITY=0) instead of SCHED_FIFO 45 (the default);
``process-load-pinned`` the loaded run with the loop pinned to CPU 1 (TRUCK_DRIVETRAIN_RT_CPUS=1), the
              node's process (recording writer, executor, middleware) then kept off it (``--seconds``);
``process-load-udp`` the loaded run with the simulator's processes on Fast DDS's UDPv4 transport
              only (FASTDDS_BUILTIN_TRANSPORTS=UDPv4), not shared memory, whose ports have locks
              shared with the subscribers' processes;
``thread``    the same loop in a thread of the node's process (TRUCK_DRIVETRAIN_RT_LOOP=thread),
              the recording writer and the executor beside it;
``old``       with ``--old-tree DIR``: the simulator of that source tree (e.g. /work/main, the
              arrangement before issue 11: loop thread, command thread, executor, writer).

Also measured first, as the floor any loop stands on here: a bare 1 kHz
loop (no ROS, no work) waiting the same way at the same priority. And beside
every measured run, for the same seconds: bench/floor.c, a cyclictest-like
C loop (absolute clock_nanosleep, SCHED_FIFO one above the loop, memory
locked), built with the system's C compiler where there is one. What makes
it late is the machine (hypervisor, kernel): its counts of ticks later than
1, 2 and 10 ms are printed beside the loop's missed deadlines, with the
host's steal time over the run (/proc/stat: time the hypervisor gave each
of this guest's CPUs to someone else while it wanted to run).

Every run also prints its publish rate on the wall clock (ticks over the span of the node's
/diagnostics stamps) as a ratio to the nominal rate: test/test_node_realtime.py checks only
that no tick comes before its deadline, this says how closely the rate is kept.

The comparison runs take ``--short`` s each. Targets (issue 11, 10-minute runs):
1 kHz p99 <= 0.2 ms, max <= 2 ms, missed <= 1 in 100,000; 100 Hz no missed
deadline and CPU <= 25 % of a core; the loaded run within the same bounds.
The machine is shared: the load average is printed beside every figure.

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

import psutil  # noqa: E402

from conftest import DomainLease  # noqa: E402

# A domain of its own, leased as the tests lease theirs (held until the process exits): on a shared
# machine another run's simulator on the same domain would answer this one's probes. The benches
# that import this module (bench_realtime_drivetrain, bench_plant_node) run on it too.
LEASE = DomainLease.any()
os.environ['ROS_DOMAIN_ID'] = str(LEASE.domain)

from nodetools import PYTHON, RosHarness, SimulatorProcess  # noqa: E402

_EMPTY_TIMER_NODE = """
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
rclpy.init()
n = Node('empty_timer_baseline')
n.create_timer(0.001, lambda: None)
try:
    rclpy.spin(n)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""

# The machine's floor: a bare 1 kHz loop (no ROS, no work), the node loop's way of waiting
# (sleep to 0.2 ms before an absolute deadline, then spin), at the same priority.
_FLOOR_LOOP = """
import json, os, sys, time
from truck_drivetrain.realtime import (DEFAULT_SPIN_NS, LatenessHistogram, set_timer_slack, sleep_until,
                                       try_realtime_priority)
prio, seconds = int(sys.argv[1]), float(sys.argv[2])
ok, how = try_realtime_priority(prio)
set_timer_slack(1000)
h, missed = LatenessHistogram(), 0
t0 = time.monotonic_ns() + 10_000_000
for k in range(int(seconds * 1000)):
    d = t0 + k * 1_000_000
    late = sleep_until(d, DEFAULT_SPIN_NS) - d
    h.add(late)
    missed += late > 1_000_000
print(json.dumps({'p50_ms': h.percentile(50) / 1e6, 'p99_ms': h.percentile(99) / 1e6,
                  'p999_ms': h.percentile(99.9) / 1e6, 'max_ms': h.max_ns / 1e6, 'missed': missed,
                  'ticks': h.count, 'scheduling': how}))
"""

# A subscriber on every topic the simulator publishes (raw, on rclpy's C++ events
# executor so that this process costs the machine little); prints its counts at exit.
_SUBSCRIBERS = """
import signal, sys, rclpy
from rclpy.node import Node
from rclpy.experimental import EventsExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import AccelStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
rclpy.init()
n = Node('bench_subscribers')
counts = {}
q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
for topic, cls in (('/drivetrain/joint_states', JointState), ('/vehicle/acceleration', AccelStamped),
                   ('/engine/torque_applied', Float64)):
    counts[topic] = 0
    n.create_subscription(cls, topic, lambda m, t=topic: counts.__setitem__(t, counts[t] + 1), q, raw=True)
ex = EventsExecutor()
ex.add_node(n)
stop = [False]
signal.signal(signal.SIGINT, lambda *a: stop.__setitem__(0, True))
while not stop[0]:
    ex.spin_once(timeout_sec=0.1)
print(' '.join(f'{t}={c}' for t, c in counts.items()), flush=True)
"""


def load() -> str:
    a = os.getloadavg()
    return f'load {a[0]:.2f}/{a[1]:.2f}/{a[2]:.2f}'


def cpu_percent(proc: psutil.Process, seconds: float, stop: threading.Event | None = None) -> float:
    """CPU % of one core used by ``proc`` and its children over the next ``seconds``."""
    def times():
        ps = [proc] + proc.children(recursive=True)
        total = 0.0
        for p in ps:
            try:
                c = p.cpu_times()
                total += c.user + c.system
            except psutil.Error:
                pass
        return total
    c0, t0 = times(), time.monotonic()
    if stop is None:
        time.sleep(seconds)
    else:
        stop.wait(seconds)
    c1, t1 = times(), time.monotonic()
    return 100.0 * (c1 - c0) / (t1 - t0)


def baseline_cpu(seconds: float) -> float:
    p = subprocess.Popen([PYTHON, '-c', _EMPTY_TIMER_NODE])
    try:
        time.sleep(2.0)
        return cpu_percent(psutil.Process(p.pid), seconds)
    finally:
        p.send_signal(signal.SIGINT)
        p.wait(10)


class _Background:
    """A daemon thread running ``self._run`` for the ``with`` block; ``stop`` ends it."""

    join_s = 2.0

    def _make_thread(self):
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(self.join_s)


class CommandStream(_Background):
    """engine/torque at ``rate`` Hz from this process (a controller's load on the node)."""

    def __init__(self, ros: RosHarness, rate: float = 1000.0):
        from std_msgs.msg import Float64
        self.pub = ros.publisher('/engine/torque', Float64, 100)
        self.msg_type, self.rate = Float64, rate
        self.sent = 0
        self._make_thread()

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


class ParameterChanger(_Background):
    join_s = 3.0   # a set_parameters call may take up to 2 s

    """c_s set through the parameter service every ``period`` s, alternating two values."""

    def __init__(self, ros: RosHarness, node_name: str, period: float = 0.1):
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        self.client = ros.node.create_client(SetParameters, f'{node_name}/set_parameters')
        self.Parameter, self.SetParameters = Parameter, SetParameters
        self.period = period
        self.sent = self.accepted = 0
        self._make_thread()

    def _run(self):
        self.client.wait_for_service(timeout_sec=10)
        t0 = time.monotonic()
        k = 0
        while not self.stop.is_set():
            k += 1
            req = self.SetParameters.Request()
            value = 14300.0 if k % 2 else 15300.0
            req.parameters = [self.Parameter('c_s', self.Parameter.Type.DOUBLE, value).to_parameter_msg()]
            fut = self.client.call_async(req)
            self.sent += 1
            end = time.monotonic() + 2.0
            while not fut.done() and time.monotonic() < end:
                time.sleep(0.002)
            if fut.done() and fut.result().results[0].successful:
                self.accepted += 1
            delay = t0 + k * self.period - time.monotonic()
            if delay > 0:
                time.sleep(delay)


class FloorBeside:
    """bench/floor.c (a cyclictest-like 1 kHz C loop) running beside a measured run, same seconds.

    The machine's own stalls in the same minutes: a C loop with no Python
    and no ROS in it, one above the loop's priority so that the loop's spin
    before each deadline cannot be what delays it (it takes ~2 µs a tick
    from the loop at most). Compiled with the system's C compiler; without one, None.
    """

    _exe: str | None = None

    @classmethod
    def build(cls) -> str | None:
        if cls._exe is None:
            import shutil
            cc = shutil.which('cc') or shutil.which('gcc')
            if cc is None:
                cls._exe = ''
            else:
                exe = str(Path(tempfile.mkdtemp(prefix='bench_floor_')) / 'floor')
                ok = subprocess.run([cc, '-O2', '-o', exe, str(HERE / 'floor.c')],
                                    capture_output=True).returncode == 0
                cls._exe = exe if ok else ''
        return cls._exe or None

    def __init__(self, seconds: float, priority: int):
        exe = self.build()
        self.proc = (subprocess.Popen([exe, str(seconds), str(priority + 1 if priority > 0 else 0)], stdout=subprocess.PIPE,
                                      text=True) if exe else None)

    def result(self) -> dict | None:
        if self.proc is None:
            return None
        out, _ = self.proc.communicate(timeout=120)
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return None


def steal_ticks() -> list[int]:
    """Per CPU, the time the hypervisor ran something else while this guest's CPU wanted to run
    (/proc/stat 'steal', clock ticks); [] where unknown."""
    try:
        with open('/proc/stat') as fh:
            return [int(line.split()[8]) for line in fh
                    if line.startswith('cpu') and line[3:4].isdigit() and len(line.split()) > 8]
    except (OSError, ValueError, IndexError):
        return []


def steal_text(before: list[int], after: list[int], seconds: float) -> str:
    if not before or len(before) != len(after):
        return 'host steal unknown'
    hz = os.sysconf('SC_CLK_TCK')
    return 'host steal ' + ', '.join(f'CPU {k} {100 * (b - a) / (hz * seconds):.1f} %'
                                     for k, (a, b) in enumerate(zip(before, after)))


def floor_text(f: dict | None) -> str:
    if not f:
        return 'no C compiler: no floor beside it'
    return (f'C floor beside it ({f["scheduling"]}): p99 {f["p99_ms"]:.4f} ms, p99.9 {f["p999_ms"]:.3f} ms, '
            f'max {f["max_ms"]:.3f} ms; {f["over_1ms"]} of {f["ticks"]} ticks > 1 ms late, '
            f'{f["over_2ms"]} > 2 ms, {f["over_10ms"]} > 10 ms')


def floor_loop(seconds: float, priority: int) -> dict:
    out = subprocess.run([PYTHON, '-c', _FLOOR_LOOP, str(priority), str(seconds)], capture_output=True,
                         text=True, timeout=seconds + 60, cwd=str(HERE.parent))
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r['load'] = os.getloadavg()[0]
    return r


def run_node(rate: float, seconds: float, env=None, params_every=None, subscribers=False,
             tree: str | None = None, foxglove: bool = False, command_rate: float = 1000.0) -> dict:
    """The simulator at ``rate`` Hz publish with a ``command_rate`` command stream, recording, for ``seconds``.

    ``foxglove``: with its Foxglove server on and one client (this process)
    subscribed to every channel it serves.
    """
    from contextlib import nullcontext

    from diagnostic_msgs.msg import DiagnosticArray
    tmp = Path(tempfile.mkdtemp(prefix='bench_rt_'))
    env = dict(env or {})
    cwd = None
    if tree:
        env['PYTHONPATH'] = tree
        cwd = str(tmp)    # so that `python -m` does not find this tree's package first
    params = {'publish_rate': rate, 'record_path': str(tmp / 'run.mcap')}
    if foxglove:
        from foxglove_client import FoxgloveClient, free_port
        params['foxglove_port'] = port = free_port()
    sim = SimulatorProcess(params=params, env=env, cwd=cwd).start()
    fox = None
    subs = None
    sub_out = ''
    changer = None
    try:
        with RosHarness('bench_rt_probe') as ros, \
                (FoxgloveClient(f'ws://127.0.0.1:{port}', keep=False) if foxglove else nullcontext()) as fox:
            def ours(m):
                for s in m.status:
                    if s.name.endswith('simulator'):
                        # with the message's stamp (the node's clock when it was sent)
                        return {kv.key: kv.value for kv in s.values} | {
                            '_stamp_ns': m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec}
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=ours)
            sim.wait_ready(ros, timeout=60)
            if subscribers:
                subs = subprocess.Popen([PYTHON, '-c', _SUBSCRIBERS], stdout=subprocess.PIPE, text=True)
            stream = CommandStream(ros, command_rate)
            ros.wait_for_subscribers(stream.pub, timeout=30)
            stream.__enter__()
            changer = ParameterChanger(ros, sim.node_name, params_every) if params_every else None
            if changer:
                changer.__enter__()
            time.sleep(2.0)                          # warm-up before measuring CPU
            n0 = len(diag)
            diag.wait_for(n0 + 1, timeout=5)
            first = diag.last()
            load0 = os.getloadavg()[0]
            beside = FloorBeside(seconds, _loop_priority(env))
            steal0 = steal_ticks()
            cpu = cpu_percent(psutil.Process(sim.pid), seconds)
            steal = steal_text(steal0, steal_ticks(), seconds)
            floor = beside.result()
            load1 = os.getloadavg()[0]
            if changer:
                changer.__exit__()
            stream.__exit__()
            n = len(diag)
            diag.wait_for(n + 1, timeout=5)
            d = diag.last()
        rc = sim.stop()
    finally:
        sim.stop()
        if subs is not None:
            subs.send_signal(signal.SIGINT)
            try:
                sub_out, _ = subs.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                subs.kill()
    # The counters since the warm-up: lateness percentiles over the whole run (the node's
    # totals; the warm-up ticks are 2 % of a 60 s run), missed deadlines as a difference.
    f = lambda key: float(d.get(key, 'nan')) if d.get(key, 'n/a') not in ('n/a', '') else float('nan')  # noqa: E731
    ticks = int(d['publish_ticks']) - int(first['publish_ticks'])
    missed = int(d['step_overruns']) - int(first['step_overruns'])
    # the counters are the loop's as of its last status (every 0.1 s), the stamps when the
    # diagnostics were sent: +-0.1 s over the span
    span_s = (d['_stamp_ns'] - first['_stamp_ns']) / 1e9
    wall_rate = ticks / span_s if span_s > 0 else float('nan')
    out = {'rate_hz': rate, 'cpu_percent': cpu, 'p50_ms': f('late_step_p50_total_ms'),
           'p99_ms': f('late_step_p99_total_ms'), 'p999_ms': f('late_step_p999_total_ms'),
           'max_ms': f('late_step_max_total_ms'), 'missed': missed, 'ticks': ticks,
           'missed_total': int(d['step_overruns']), 'ticks_total': int(d['publish_ticks']),
           'commands_received': int(d['commands_received']), 'wall_rate_hz': wall_rate,
           'commands_per_s': (int(d['commands_received']) - int(first['commands_received'])) / span_s
           if span_s > 0 else float('nan'),
           'scheduling': d.get('loop_scheduling', '?'),
           'stall': d.get('longest_stall_coincided_with', 'n/a'),
           'load': (load0 + load1) / 2, 'exit_code': rc, 'floor': floor, 'steal': steal,
           'foxglove_received': fox.received if fox is not None else 0,
           'foxglove_channels': len(fox.topics) if fox is not None else 0}
    if changer:
        out['param_changes'] = f'{changer.accepted} of {changer.sent} parameter changes accepted'
    if subs is not None:
        out['subscribers'] = sub_out.strip()
    return out


def _loop_priority(env: dict | None) -> int:
    text = (env or {}).get('TRUCK_DRIVETRAIN_RT_PRIORITY', os.environ.get('TRUCK_DRIVETRAIN_RT_PRIORITY', '50'))
    try:
        return int(text or 0)
    except ValueError:
        return 50


def show(name: str, r: dict, base: float) -> str:
    extra = ''
    if 'param_changes' in r:
        extra += f'; {r["param_changes"]}'
    if 'subscribers' in r:
        extra += f'; subscriber counts {r["subscribers"]}'
    return (f'{name:15s} {r["rate_hz"]:6g} Hz: lateness p50 {r["p50_ms"]:.4f} ms, p99 {r["p99_ms"]:.4f} ms, '
            f'p99.9 {r["p999_ms"]:.4f} ms, max {r["max_ms"]:.3f} ms; missed {r["missed"]} of {r["ticks"]} '
            f'ticks; CPU {r["cpu_percent"]:.1f} % ({r["cpu_percent"] / base:.2f}x the empty 1 kHz timer '
            f'node); {r["commands_received"]} commands ({r["commands_per_s"]:.0f}/s); wall rate '
            f'{r["wall_rate_hz"]:.2f} Hz ({r["wall_rate_hz"] / r["rate_hz"]:.4f}x nominal); '
            f'load {r["load"]:.2f}; longest stall with: '
            f'{r["stall"]}; loop: {r["scheduling"]}; exit {r["exit_code"]}{extra}\n'
            f'                {floor_text(r.get("floor"))}; {r.get("steal", "")}')


def verdict(ok: bool) -> str:
    return 'MET' if ok else 'NOT MET'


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


def foxglove_comparison(seconds: float, rounds: int) -> int:
    """1 kHz real-time run, server off against on with one client subscribed, interleaved."""
    runs = {False: [], True: []}
    for _ in range(rounds):
        for on in (False, True):
            r = run_node(1000.0, seconds, foxglove=on)
            runs[on].append(r)
            print(f'  1 kHz, Foxglove server {"on, 1 client on every channel" if on else "off"}, '
                  f'{seconds:g} s: lateness p50 {r["p50_ms"]:.4f} ms, p99 {r["p99_ms"]:.4f} ms, '
                  f'max {r["max_ms"]:.3f} ms; missed {r["missed"]} of {r["ticks"]}; CPU '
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0, help='per main run (issue: 600)')
    ap.add_argument('--short', type=float, default=20.0, help='per comparison run')
    ap.add_argument('--baseline-seconds', type=float, default=10.0)
    ap.add_argument('--only', nargs='+', default=None,
                    choices=['process', 'process-100hz', 'process-burst', 'process-load', 'process-normal',
                             'process-pinned', 'process-prio80', 'process-ddsnormal', 'process-load-udp',
                             'process-load-pinned',
                             'thread', 'old'])
    ap.add_argument('--old-tree', default=None, help='a source tree whose simulator to compare with')
    ap.add_argument('--foxglove', action='store_true',
                    help='only the Foxglove comparison: 1 kHz with the server off and on (one client '
                         'subscribed to every channel), --seconds each, --rounds times interleaved')
    ap.add_argument('--rounds', type=int, default=2, help='--foxglove: off/on pairs (median taken)')
    args = ap.parse_args(argv)
    if args.foxglove:
        code = foxglove_comparison(args.seconds, args.rounds)
        print(f'{load()} at end')
        return code
    print(f'machine: {os.cpu_count()} cores, {load()} at start; ROS domain {LEASE.domain} (leased)')
    base = baseline_cpu(args.baseline_seconds)
    print(f'baseline: empty rclpy 1 kHz timer node: CPU {base:.2f} % of one core '
          f'({args.baseline_seconds:g} s; {load()})', flush=True)
    prio = _loop_priority(None)
    fl = floor_loop(args.short, prio)
    print(f'floor: a bare 1 kHz loop, no ROS, same wait, {fl["scheduling"]}: lateness p50 '
          f'{fl["p50_ms"]:.4f} ms, p99 {fl["p99_ms"]:.4f} ms, p99.9 {fl["p999_ms"]:.4f} ms, max '
          f'{fl["max_ms"]:.3f} ms; missed {fl["missed"]} of {fl["ticks"]} ({args.short:g} s; load '
          f'{fl["load"]:.2f}): what this machine gives any loop now', flush=True)
    runs = {
        'process': (1000.0, args.seconds, {}, {}),
        'process-100hz': (100.0, args.seconds, {}, {}),
        'process-burst': (100.0, args.short, {}, {'command_rate': 10000.0}),
        'process-load': (1000.0, args.seconds, {}, {'params_every': 0.1, 'subscribers': True}),
        'process-normal': (1000.0, args.short, {'TRUCK_DRIVETRAIN_RT_PRIORITY': '0'}, {}),
        'process-pinned': (1000.0, args.short, {'TRUCK_DRIVETRAIN_RT_CPUS': '1'}, {}),
        'process-prio80': (1000.0, args.short, {'TRUCK_DRIVETRAIN_RT_PRIORITY': '80'}, {}),
        'process-ddsnormal': (1000.0, args.short, {'TRUCK_DRIVETRAIN_RT_DDS_PRIORITY': '0'}, {}),
        'process-load-udp': (1000.0, args.short, {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'},
                             {'params_every': 0.1, 'subscribers': True}),
        'process-load-pinned': (1000.0, args.seconds, {'TRUCK_DRIVETRAIN_RT_CPUS': '1'},
                                {'params_every': 0.1, 'subscribers': True}),
        'thread': (1000.0, args.short, {'TRUCK_DRIVETRAIN_RT_LOOP': 'thread'}, {}),
    }
    if args.old_tree:
        runs['old'] = (1000.0, args.short, {}, {'tree': args.old_tree})
    chosen = args.only or list(runs)
    results = {}
    for name in chosen:
        if name not in runs:
            print(f'{name}: skipped (needs --old-tree)')
            continue
        rate, seconds, env, kw = runs[name]
        r = run_node(rate, seconds, env=env, **kw)
        results[name] = r
        print(show(name, r, base) + f' ({seconds:g} s); p99 {r["p99_ms"] / max(fl["p99_ms"], 1e-4):.1f}x '
              f'the floor\'s', flush=True)
    if 'process' in results:
        ref = results['process']
        for name, r in results.items():
            if name != 'process' and r['rate_hz'] == 1000.0:
                print(f'ratio {name} / process at 1 kHz: p99 {r["p99_ms"] / max(ref["p99_ms"], 1e-6):.2f}x, '
                      f'max {r["max_ms"] / max(ref["max_ms"], 1e-6):.2f}x, '
                      f'CPU {r["cpu_percent"] / max(ref["cpu_percent"], 1e-6):.2f}x')
    if 'process-100hz' in results:
        ref = results['process-100hz']
        for name, r in results.items():
            if name != 'process-100hz' and r['rate_hz'] == 100.0:
                print(f'ratio {name} / process-100hz at 100 Hz: p99 {r["p99_ms"] / max(ref["p99_ms"], 1e-6):.2f}x, '
                      f'max {r["max_ms"] / max(ref["max_ms"], 1e-6):.2f}x, '
                      f'CPU {r["cpu_percent"] / max(ref["cpu_percent"], 1e-6):.2f}x, commands '
                      f'{r["commands_per_s"]:.0f}/s against {ref["commands_per_s"]:.0f}/s')
    print(f'{load()} at end')
    print('targets (issue 11):')
    for name in ('process', 'process-load', 'process-load-pinned'):
        r = results.get(name)
        if r:
            f = r.get('floor') or {}
            print(f'  {name} 1 kHz: p99 <= 0.2 ms: {r["p99_ms"]:.4f} {verdict(r["p99_ms"] <= 0.2)}; '
                  f'max <= 2 ms: {r["max_ms"]:.3f} {verdict(r["max_ms"] <= 2.0)}; missed <= 1e-5: '
                  f'{r["missed"]} of {r["ticks"]} {verdict(r["missed"] <= max(r["ticks"], 1) * 1e-5)}'
                  + (f'  [the C floor beside it: p99 {f["p99_ms"]:.4f}, max {f["max_ms"]:.3f} ms, '
                     f'{f["over_1ms"]} of {f["ticks"]} > 1 ms]' if f else ''))
    print('targets (issue 17, against the C floor beside the run):')
    for name in ('process-load', 'process-load-pinned'):
        r, f = results.get(name), (results.get(name) or {}).get('floor')
        if r and f:
            max_ok = r['max_ms'] <= max(1.5 * f['max_ms'], 2.0)
            missed_ok = r['missed'] <= 1.5 * f['over_1ms']
            print(f'  {name}: max lateness {r["max_ms"]:.3f} ms, {r["max_ms"] / max(f["max_ms"], 1e-6):.2f}x the '
                  f'floor\'s {f["max_ms"]:.3f} ms (<= 1.5x or 2 ms) {verdict(max_ok)}; missed {r["missed"]}, '
                  f'{r["missed"] / max(f["over_1ms"], 1):.2f}x the floor\'s {f["over_1ms"]} ticks > 1 ms late '
                  f'(<= 1.5x) {verdict(missed_ok)}')
    r = results.get('process-100hz')
    if r:
        f = r.get('floor') or {}
        print(f'  100 Hz: no missed deadline: {r["missed"]} {verdict(r["missed"] == 0)}; CPU <= 25 %: '
              f'{r["cpu_percent"]:.1f} % {verdict(r["cpu_percent"] <= 25)}'
              + (f'  [the C floor beside it: {f["over_10ms"]} of {f["ticks"]} ticks > 10 ms late, '
                 f'max {f["max_ms"]:.3f} ms]' if f else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
