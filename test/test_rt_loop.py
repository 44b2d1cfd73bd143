"""The real-time loop's parts (ring, histogram, rclpy adapter) and the node run each way it can.

Over real DDS: the loop in its own process (the default), in a thread of the
node's process, and on rclpy's public API only (TRUCK_DRIVETRAIN_RCLPY_PUBLIC_ONLY=1,
the adapter's fallback), each taking commands, publishing, recording them.
"""
import math
import signal
import time

import numpy as np
import psutil
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from nodetools import STARTUP_TIMEOUT_S, RosHarness, SimulatorProcess, lockstep_controller, stamp_ns
from truck_drivetrain.nodes import rclpy_adapter
from truck_drivetrain.transport import COMMAND, STATE, Ring
from truck_drivetrain.realtime import LatenessHistogram
from truck_drivetrain.recording import BagReader


# -- ring ---------------------------------------------------------------------------------------
def test_the_ring_hands_over_every_row_in_order_across_wrap_around_and_a_full_ring():
    cap, width = 8, 4
    ring = Ring(bytearray(Ring.nbytes(cap, width)), cap, width)
    got = []
    k = 0
    for burst in (3, 8, 13, 1, 20):           # 13 and 20 overfill it: kept locally, never dropped
        for _ in range(burst):
            ring.put(STATE if k % 3 else COMMAND, k, -k, 2 * k, np.arange(2.0) + k, (k + 0.5, k + 0.25))
            k += 1
        while True:
            t = ring.take()
            if t is None:
                if not ring.pending:
                    break
                ring.flush()
                continue
            got.extend(zip(t[0].tolist(), t[1].tolist()))
    assert [g[0][1] for g in got] == list(range(k))
    for ints, floats in got:
        j = ints[1]
        assert ints == [STATE if j % 3 else COMMAND, j, -j, 2 * j, 0, 0]
        assert floats == [j, j + 1.0, j + 0.5, j + 0.25]
    assert ring.backlog == 0 and ring.pending == 0


def test_the_histogram_counts_many_at_once_as_one_by_one():
    rng = np.random.default_rng(1)
    late = np.concatenate([rng.integers(-1000, 50, 100), rng.lognormal(10, 2, 5000).astype(np.int64)])
    one, many = LatenessHistogram(), LatenessHistogram()
    for v in late:
        one.add(int(v))
    many.add_many(late)
    assert many.count == one.count and many.max_ns == one.max_ns and many.total_ns == one.total_ns
    for q in (50, 99, 99.9, 100):
        assert many.percentile(q) == one.percentile(q)


# -- the adapter ----------------------------------------------------------------------------------
def test_the_adapter_uses_the_internals_only_on_a_tested_rclpy_and_can_be_told_not_to(monkeypatch):
    ok, why = rclpy_adapter.internals_available()
    major = int(rclpy_adapter.rclpy_version().split('.')[0])
    assert ok == (major in rclpy_adapter.TESTED_RCLPY_MAJOR), why
    monkeypatch.setenv(rclpy_adapter.PUBLIC_ONLY_ENV, '1')
    ok, why = rclpy_adapter.internals_available()
    assert not ok and rclpy_adapter.PUBLIC_ONLY_ENV in why and rclpy_adapter.public_only()


def test_a_qos_profile_survives_the_trip_to_the_loop_process():
    from rclpy.duration import Duration
    q = QoSProfile(depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL, deadline=Duration(nanoseconds=12345))
    back = rclpy_adapter.qos_from_dict(rclpy_adapter.qos_to_dict(q))
    assert back == q


# -- the node, each arrangement ----------------------------------------------------------------------
def _diag(msg):
    for st in msg.status:
        if st.name.endswith('truck_drivetrain_sim: simulator'):
            return {kv.key: kv.value for kv in st.values}
    return {}


PERIOD_NS = 1_000_000   # publish_rate 1000 Hz: one tick per ms
ARRANGEMENTS = {
    'process': {},
    'thread': {'TRUCK_DRIVETRAIN_RT_LOOP': 'thread'},
    'process-public-api': {rclpy_adapter.PUBLIC_ONLY_ENV: '1'},
    'thread-public-api': {'TRUCK_DRIVETRAIN_RT_LOOP': 'thread', rclpy_adapter.PUBLIC_ONLY_ENV: '1'},
}


@pytest.mark.parametrize('name', list(ARRANGEMENTS))
def test_each_arrangement_takes_commands_publishes_and_records_them(tmp_path, name):
    path = tmp_path / 'run.mcap'
    sim = SimulatorProcess(params={'record_path': str(path), 'publish_rate': 1000.0},
                           env=ARRANGEMENTS[name]).start()
    try:
        with RosHarness('arrangement_probe') as ros:
            tq = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns)
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=_diag)
            pub = ros.publisher('/engine/torque', Float64, 100)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            ros.wait_for_subscribers(pub, timeout=30)
            assert acc.wait_for(100, timeout=20), sim.output
            for v in (300.0, 400.0, 500.0):
                pub.publish(Float64(data=v))
                assert tq.wait_for(where=lambda x, v=v: x == v, timeout=5), sim.output[-2000:]
            # a parameter change takes effect and is recorded where it did
            res = ros.set_parameters(sim.node_name, {'c_s': 15000.0})[0]
            assert res.successful, res.reason
            d = {}
            assert ros.wait_until(lambda: (d.update(diag.last() or {}) or True)
                                  and int(d.get('commands_received', 0)) >= 3, 10)
            assert diag.wait_for(len(diag) + 1, timeout=5)
            d = diag.last()
            for key in ('late_step_p50_ms', 'late_step_p99_ms', 'late_step_p999_ms', 'late_step_max_ms',
                        'missed_deadlines', 'longest_stall_ms', 'longest_stall_coincided_with'):
                assert key in d, key
            assert d['loop_arrangement'] == name.split('-')[0]
            public = 'public-api' in name
            assert ('executor (public API)' in d['loop_scheduling']) == public, d['loop_scheduling']
            stamps = np.array(acc.snapshot())
            # (a reliable probe may still lose to the writer's depth-10 history when the
            # thread arrangement falls behind; the recording below has every tick)
            assert np.all(np.diff(stamps) > 0) and np.all(stamps % 1_000_000 == 0)
        assert sim.stop() == 0, sim.output[-3000:]
    finally:
        sim.stop()
    with BagReader(path) as bag:
        cmd = bag.read_signal('/engine/torque')
        applied = bag.read_signal('/engine/torque_applied')
        events = list(bag.messages('/parameter_events'))
        a = bag.read_signal('/vehicle/acceleration')
    assert cmd.values.tolist() == [300.0, 400.0, 500.0]          # no command lost, none twice
    assert np.all(np.diff(a.t_ns) == PERIOD_NS) and a.t_ns[0] == 0   # each tick once, in order
    assert np.array_equal(applied.t_ns, a.t_ns)
    # Each command is recorded at the simulation time it arrived and applied from the first
    # tick at or after that time (the tick being published then, or the next if it came late),
    # never on a state stamped before it; it holds until the next command.
    firsts = []
    for t, v in zip(cmd.t_ns, cmd.values):
        assert v in applied.values, (t, v)
        firsts.append(int(applied.t_ns[np.argmax(applied.values == v)]))
        assert 0 <= firsts[-1] - t <= PERIOD_NS, (t, firsts[-1])
    assert firsts == sorted(firsts) and np.all(applied.values[:np.searchsorted(applied.t_ns, firsts[0])] == 150.0)
    for (v, start), end in zip(zip(cmd.values, firsts), firsts[1:] + [int(applied.t_ns[-1]) + 1]):
        held = applied.values[(applied.t_ns >= start) & (applied.t_ns < end)]
        assert held.size and np.all(held == v), (v, np.unique(held))
    assert len(events) == 1


def test_the_loop_process_ends_with_the_node_even_on_sigkill(tmp_path):
    sim = SimulatorProcess(params={'record_path': str(tmp_path / 'k.mcap')}).start()
    try:
        with RosHarness('kill_probe') as ros:
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            assert acc.wait_for(10, timeout=20)
        children = psutil.Process(sim.pid).children(recursive=True)
        assert children, 'the loop runs in a process of its own'
        assert sim.kill() == -signal.SIGKILL
        gone, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f'left behind: {alive}'
    finally:
        sim.stop()


def test_a_stall_is_reported_with_what_it_coincided_with(tmp_path):
    # Parameter changes at 20 Hz: the loop loads each new model between two ticks; the
    # longest stall is reported with a cause or with 'nothing the node saw', never empty.
    sim = SimulatorProcess(params={'publish_rate': 1000.0}).start()
    try:
        with RosHarness('stall_probe') as ros:
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=_diag)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            for k in range(20):
                assert ros.set_parameters(sim.node_name, {'c_s': 14000.0 + 100 * k})[0].successful
                time.sleep(0.05)
            assert diag.wait_for(len(diag) + 2, timeout=5)
            d = diag.last()
        assert sim.stop() == 0
    finally:
        sim.stop()
    assert float(d['longest_stall_ms']) >= 0 and math.isfinite(float(d['late_step_p999_total_ms']))
    assert d['longest_stall_coincided_with'] and d['longest_stall_coincided_with'] != 'nothing yet'
    assert int(d['missed_deadlines']) == int(d['step_overruns'])


def test_lockstep_on_the_public_api_only_closes_the_loop(tmp_path):
    path = tmp_path / 'lockstep.mcap'
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'duration': 0.5, 'record_path': str(path)},
                           env={rclpy_adapter.PUBLIC_ONLY_ENV: '1'}).start()
    try:
        with RosHarness('public_controller') as ctl:
            lockstep_controller(ctl, lambda m: 150.0 + stamp_ns(m) / 1e7, sim=sim)
            assert sim.wait_exit(timeout=60) == 0, sim.output[-3000:]
    finally:
        sim.stop()
    with BagReader(path) as bag:
        cmd = bag.read_signal('/engine/torque')
        applied = bag.read_signal('/engine/torque_applied')
    assert len(applied) == 50 and len(cmd) >= 50
    # tick k applies the command answering state k
    np.testing.assert_array_equal(applied.values, 150.0 + np.arange(50))


def test_the_loop_process_says_whether_its_memory_is_locked(monkeypatch):
    from truck_drivetrain.realtime import MLOCK_ENV, lock_memory
    monkeypatch.setenv(MLOCK_ENV, '0')
    assert lock_memory() == (False, f'memory not locked ({MLOCK_ENV}=0)')
    monkeypatch.delenv(MLOCK_ENV)
    # In a child, so that this test process's memory stays as it was.
    import subprocess
    import sys
    out = subprocess.run([sys.executable, '-c', 'from truck_drivetrain.realtime import lock_memory; '
                          'print(lock_memory())'], capture_output=True, text=True, timeout=60)
    import ast
    ok, text = ast.literal_eval(out.stdout.strip())
    assert (ok and text == 'memory locked') or (not ok and text.startswith('memory not locked (mlockall: '))


_KEEP_OFF = """
import os, threading, json
from truck_drivetrain.realtime import keep_process_off
stop = threading.Event()
t = threading.Thread(target=stop.wait)
t.start()
said = keep_process_off({0})
late = threading.Thread(target=stop.wait)   # made after: inherits it
late.start()
print(json.dumps({'said': said, 'cpus': {tid: sorted(os.sched_getaffinity(int(tid)))
                                         for tid in os.listdir('/proc/self/task')}}))
stop.set()
"""


def test_a_pinned_loop_keeps_the_node_process_off_its_cpu():
    import json
    import os
    import subprocess
    import sys
    # In a child, so that this test process keeps every CPU.
    out = subprocess.run([sys.executable, '-c', _KEEP_OFF], capture_output=True, text=True, timeout=60)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    rest = sorted(set(os.sched_getaffinity(0)) - {0})
    if not rest:   # CPU 0 alone: nowhere else to go, and it says so
        assert got['said'] == "the node process shares the loop's CPU (no other CPU allowed)"
        return
    assert got['said'].startswith('the node process (') and got['said'].endswith(f'on CPU {",".join(map(str, rest))}')
    assert len(got['cpus']) >= 3 and all(cpus == rest for cpus in got['cpus'].values()), got
