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

from nodetools import (DELIVERY_TIMEOUT_S, DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, Collector, RosHarness,
                       SimulatorProcess, lockstep_controller, stamp_ns)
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
            # the loop's own process (arrangement 'process') holds the command reader: it is up once
            # its first state comes (seconds after the node's services, under load), then discovery
            assert acc.wait_for(1, timeout=STARTUP_TIMEOUT_S), sim.output
            ros.wait_for_subscribers(pub, timeout=DISCOVERY_TIMEOUT_S)
            assert acc.wait_for(100, timeout=DELIVERY_TIMEOUT_S), sim.output
            for v in (300.0, 400.0, 500.0):
                pub.publish(Float64(data=v))
                assert tq.wait_for(where=lambda x, v=v: x == v, timeout=DELIVERY_TIMEOUT_S), sim.output[-2000:]
            # a parameter change takes effect and is recorded where it did
            res = ros.set_parameters(sim.node_name, {'c_s': 15000.0})[0]
            assert res.successful, res.reason
            d = {}
            assert ros.wait_until(lambda: (d.update(diag.last() or {}) or True)
                                  and int(d.get('commands_received', 0)) >= 3, 10)
            assert diag.wait_for(len(diag) + 1, timeout=DELIVERY_TIMEOUT_S)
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
            assert acc.wait_for(10, timeout=DELIVERY_TIMEOUT_S)
        children = psutil.Process(sim.pid).children(recursive=True)
        assert children, 'the loop runs in a process of its own'
        assert sim.kill() == -signal.SIGKILL
        gone, alive = psutil.wait_procs(children, timeout=DELIVERY_TIMEOUT_S)   # a hang bound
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
            assert diag.wait_for(len(diag) + 2, timeout=DELIVERY_TIMEOUT_S)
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


# -- a clutch and a gearbox in realtime --------------------------------------------------------------
def test_a_message_goes_through_the_ring_as_its_very_bytes_and_one_too_long_is_refused():
    from truck_drivetrain.transport import BYTES
    ring = Ring(bytearray(Ring.nbytes(4, 3)), 4, 3)
    # a signalling NaN's bits, a length not a multiple of 8, and the empty message
    msgs = [bytes.fromhex('000100000000f47f'), bytes(range(1, 24)), b'']
    for k, data in enumerate(msgs):
        ring.put_bytes(10 * k, 7 + k, data)
    ints, floats = ring.take()
    assert ints[:, 0].tolist() == [BYTES] * 3 and ints[:, 1].tolist() == [0, 10, 20] and ints[:, 2].tolist() == [7, 8, 9]
    assert [Ring.row_bytes(i, f) for i, f in zip(ints, floats)] == msgs
    with pytest.raises(ValueError, match='25 bytes does not fit a ring row of 24'):
        ring.put_bytes(0, 0, bytes(25))


AMT12 = {'model': 'series', 'clock_mode': 'realtime', 'publish_rate': 100.0}


def _bag_messages(path, topic):
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return [(m.log_time, m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


# (on rclpy's public API only the node cannot read amt12.yaml yet: rclpy applies its empty lists as unset)
@pytest.mark.parametrize('name', ['process'])
def test_realtime_on_amt12_opens_the_clutch_shifts_1_to_2_and_records_what_it_published(tmp_path, name):
    """clutch/command and gearbox/command taken by the loop's process, drivetrain/clutch and
    drivetrain/gearbox published by it and recorded byte for byte; refused inputs recorded as received."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Int32
    path = tmp_path / 'amt12.mcap'
    sim = SimulatorProcess(params={**AMT12, 'record_path': str(path)}, params_file='config/amt12.yaml',
                           env=ARRANGEMENTS[name]).start()
    period = 10_000_000
    try:
        with RosHarness('amt12_probe') as ros:
            reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
            got = {}
            for key in ('clutch', 'gearbox'):
                got[key] = col = Collector(keep=bytes)
                ros.node.create_subscription(JointState, f'/drivetrain/{key}', col, reliable, raw=True)
            mode = lambda data: deserialize_message(data, JointState).position[1]  # noqa: E731 - clutch: u, mode
            gear = lambda data: deserialize_message(data, JointState).position[0]  # noqa: E731 - gearbox: engaged
            clutch = ros.publisher('/clutch/command', Float64, 10)
            shift = ros.publisher('/gearbox/command', Int32, 10)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            # the start, in first: the loop's process subscribes once it has built its engine and
            # discretised the drive's modes (seconds, more under load), so this is the startup's wait
            assert got['gearbox'].wait_for(where=lambda d: gear(d) == 1.0, timeout=STARTUP_TIMEOUT_S), \
                sim.output[-3000:]
            ros.wait_for_subscribers(clutch, timeout=30)
            ros.wait_for_subscribers(shift, timeout=30)
            assert got['clutch'].wait_for(where=lambda d: mode(d) == 0.0, timeout=20), sim.output[-3000:]
            # refused, said, recorded as received, and nothing changes
            shift.publish(Int32(data=13))
            clutch.publish(Float64(data=math.nan))
            assert ros.wait_until(lambda: '/gearbox/command rejected' in sim.output
                                  and '/clutch/command rejected' in sim.output, 20), sim.output[-3000:]
            n = len(got['clutch'])
            clutch.publish(Float64(data=0.0))   # open: through its lag the clutch slips, then is free (2)
            assert got['clutch'].wait_for(where=lambda d: mode(d) == 2.0, start=n, timeout=20), sim.output[-3000:]
            n = len(got['gearbox'])
            shift.publish(Int32(data=2))
            assert got['gearbox'].wait_for(where=lambda d: gear(d) == 2.0, start=n, timeout=20), sim.output[-3000:]
            n = len(got['clutch'])
            clutch.publish(Float64(data=1.0))   # closed again: it sticks in second
            assert got['clutch'].wait_for(where=lambda d: mode(d) == 0.0, start=n, timeout=20), sim.output[-3000:]
            assert sim.stop() == 0, sim.output[-3000:]
            # the loop's warm-up discretised every combination the gearbox and the clutch can reach
            assert 'real-time loop: 576 of the 576 reachable mode combinations held' in sim.output, \
                sim.output[-3000:]
            received = {key: col.snapshot() for key, col in got.items()}
    finally:
        sim.stop()
    states = [t for t, _ in _bag_messages(path, '/drivetrain/joint_states')]
    assert states and np.all(np.diff(states) == period) and states[0] == 0   # each tick once, in order
    rec = {key: _bag_messages(path, f'/drivetrain/{key}') for key in ('clutch', 'gearbox')}
    for key, msgs in rec.items():
        # one message a tick, stamped as its state, and every one the probe got is one recorded, in order
        assert [t for t, _ in msgs] == states, key
        assert all(stamp_ns(deserialize_message(d, JointState)) == t for t, d in msgs), key
        recorded = [d for _, d in msgs]
        at = [recorded.index(d) for d in received[key]]
        assert at == sorted(set(at)) and len(at) > 3, key
    # every command as received, in order (the refused ones too)
    cmds = [(t, deserialize_message(d, Float64).data) for t, d in _bag_messages(path, '/clutch/command')]
    gears = [(t, deserialize_message(d, Int32).data) for t, d in _bag_messages(path, '/gearbox/command')]
    assert [v for _, v in gears] == [13, 2]
    assert math.isnan(cmds[0][1]) and [v for _, v in cmds[1:]] == [0.0, 1.0]
    # the record: stuck until the opening command, free (2) before the closing one (it may slip and
    # stick on the way: the lag), stuck (0) again after it, to the end; first gear until the shift is
    # asked, then second; the gear asked for never 13
    modes = [(t, deserialize_message(d, JointState).position[1]) for t, d in rec['clutch']]
    box = [(t, deserialize_message(d, JointState).position) for t, d in rec['gearbox']]
    t_open, t_shift, t_close = cmds[1][0], gears[1][0], cmds[2][0]
    assert all(m == 0.0 for t, m in modes if t <= t_open)
    t_free = next(t for t, m in modes if m == 2.0)
    t_stuck = next(t for t, m in modes if t > t_free and m == 0.0)
    assert t_open < t_free < t_close < t_stuck and modes[-1][1] == 0.0
    assert all(m in (-1.0, 0.0, 1.0, 2.0) for _, m in modes)
    assert all(p[0] == 1.0 and p[1] == 1.0 for t, p in box if t <= t_shift)
    t_second = next(t for t, p in box if p[0] == 2.0)
    assert t_shift < t_second and all(p[0] in (0.0, 2.0) and p[1] == 2.0 for t, p in box if t > t_second - period)
    assert all(p[1] in (1.0, 2.0) for _, p in box)


def test_after_the_loops_warm_up_no_tick_of_any_shift_takes_a_matrix_exponential():
    """The loop process's warm-up (rt_loop._warm_modes) on amt12 at 100 Hz, then tick by tick what
    the node does (the state's readers, the clutch's and the gearbox's, the step) through the gears up
    and down and neutral, the clutch open for each shift, then closed: no exponential in any tick."""
    from truck_drivetrain import load_params
    from truck_drivetrain.nodes.rt_loop import _warm_modes
    from truck_drivetrain.run import Run
    from truck_drivetrain.stepper import Stepper
    st = Stepper(load_params('config/amt12.yaml'),
                 Run(model='series', step=1e-3, rate=100.0, duration=0.0, initial_speed=6.0))
    eng = st.engine
    said = _warm_modes(st)
    assert said.startswith('576 of the 576 reachable mode combinations held'), said
    warmed = eng.exponentials
    seen = []

    def ticks(n, torque):
        for _ in range(n):
            st.acceleration(torque)
            st.clutch_state()
            st.gearbox_state()
            st.advance(torque)
            if not seen or seen[-1] != eng.engaged_gear:
                seen.append(eng.engaged_gear)
    gears = list(range(2, 13)) + list(range(11, 0, -1)) + [0, 3, 0, 1]
    for g in gears:
        st.set_input('clutch', 0.0)
        ticks(30, 0.0)
        st.set_input('gear', g)
        for _ in range(100):   # the shift awaited, 10 s at most
            ticks(10, 0.0)
            if eng.engaged_gear == g or (g == 0 and eng.st_mesh[1] < 0):
                break
        st.set_input('clutch', 1.0)
        ticks(50, 250.0 if g else 0.0)
    assert [g for g in seen if g] == [1] + [g for g in gears if g]   # every shift made
    assert eng.exponentials == warmed


def test_realtime_with_the_loop_in_a_thread_refuses_a_clutch_model_in_one_line(tmp_path):
    sim = SimulatorProcess(params=AMT12, params_file='config/amt12.yaml',
                           env={'TRUCK_DRIVETRAIN_RT_LOOP': 'thread'}).start()
    try:
        code = sim.wait_exit(timeout=STARTUP_TIMEOUT_S)
    finally:
        sim.stop()
    assert code == 2, sim.output[-3000:]
    assert "takes the inputs of the model's switching elements (clutch, gear" in sim.output
    assert "TRUCK_DRIVETRAIN_RT_LOOP = 'thread' does not" in sim.output
