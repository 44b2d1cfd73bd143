"""The simulator node's ROS-free parts: deadlines, lateness, commands, logging, recording queue,
the stepper and the pre-serialised packets."""
import math
import threading
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from truck_drivetrain import cdr
from truck_drivetrain import realtime as rt
from truck_drivetrain.command_input import THROTTLE, TORQUE, CommandGate
from truck_drivetrain.integrators import Integrator, UnstableStepError
from truck_drivetrain.packets import Packet, joint_state_packet
from truck_drivetrain.params import ParameterError, Params
from truck_drivetrain.ratelimit import RateLimitedLog
from truck_drivetrain.realtime import DeadlineSchedule, LatenessHistogram, sleep_until, stamp_ns
from truck_drivetrain.record_queue import RecordQueue
from truck_drivetrain.recording import BagReader, Recorder
from truck_drivetrain.run import Run, steps_per_record
from truck_drivetrain.simulation import simulate
from truck_drivetrain.stepper import NodeConfig, Stepper


class FakeClock:
    def __init__(self, t=0):
        self.t = t

    def __call__(self):
        return self.t


# -- realtime ------------------------------------------------------------------------------

def test_stamps_are_the_offline_runs_stamps():
    run = simulate(Run(duration=3.0, rate=300.0, step=1 / 3000))
    assert [stamp_ns(k, 300.0) for k in range(len(run.stamps_ns))] == run.stamps_ns.tolist()


def test_deadlines_are_absolute_so_late_ticks_do_not_drift():
    clock = FakeClock(1_000_000)
    s = DeadlineSchedule(100.0, clock)
    s.start()
    # every tick wakes 3 ms late: the deadlines stay on the 10 ms grid
    for k in range(100):
        assert s.mark(k, s.deadline(k) + 3_000_000) == 3_000_000
    assert s.deadline(100) == 1_000_000 + 1_000_000_000
    assert s.overruns == 0


def test_a_tick_more_than_a_period_late_is_an_overrun_and_the_loop_catches_up():
    clock = FakeClock(0)
    s = DeadlineSchedule(1000.0, clock)
    s.start(0)
    s.mark(0, 0)
    clock.t = 5_500_000                 # a 5.5 ms stall before tick 1
    assert s.behind(1) == 5             # ticks 1..5 are all due: run them back to back
    for k in range(1, 6):
        s.mark(k, clock.t)
    assert s.overruns == 4              # ticks 1-4 were more than one period late; 5 was not
    assert s.behind(6) == 0
    w, over = s.take_window()
    assert over == 4 and w.count == 6 and s.take_window()[1] == 0


def test_resuming_puts_the_next_tick_at_now():
    clock = FakeClock(0)
    s = DeadlineSchedule(100.0, clock)
    s.start(0)
    s.start(7_000_000_000 - stamp_ns(42, 100.0))   # resume at 7 s wall with tick 42 next
    assert s.deadline(42) == 7_000_000_000


def test_lateness_percentiles_agree_with_numpy_to_the_bin_width():
    rng = np.random.default_rng(3)
    late = rng.lognormal(mean=np.log(20_000), sigma=1.0, size=20_000).astype(int)
    h = LatenessHistogram()
    for v in late:
        h.add(v)
    for q in (50, 90, 99):
        assert h.percentile(q) == pytest.approx(np.percentile(late, q), rel=0.03)
    assert h.max_ns == late.max() and h.count == late.size
    assert math.isnan(LatenessHistogram().percentile(50))


def test_sleep_until_wakes_at_the_deadline_not_before():
    for _ in range(20):
        deadline = time.monotonic_ns() + 2_000_000
        assert sleep_until(deadline, spin_ns=300_000) >= deadline
    # How late it wakes on this machine is bench/bench_realtime.py's floor (the same wait, beside
    # a C loop); here, on a clock this test drives, how it waits.


class SteppedClock:
    """A monotonic clock for sleep_until: each reading costs 1 µs; ``sleep`` (in place of
    time.sleep) moves it on by what was asked, plus ``oversleep_ns`` (a late kernel wake-up)."""

    def __init__(self, oversleep_ns=0):
        self.now, self.oversleep_ns = 1_000_000_000, oversleep_ns
        self.readings, self.sleeps = [], []   # sleeps: (clock before, ns asked)

    def __call__(self):
        self.now += 1_000
        self.readings.append(self.now)
        return self.now

    def sleep(self, seconds):
        self.sleeps.append((self.now, round(seconds * 1e9)))
        self.now += round(seconds * 1e9) + self.oversleep_ns


@pytest.mark.parametrize('oversleep_ns', [0, 60_000, 5_000_000])
def test_sleep_until_sleeps_to_spin_ns_before_the_deadline_then_spins_to_it(monkeypatch, oversleep_ns):
    clock = SteppedClock(oversleep_ns)
    monkeypatch.setattr(rt.time, 'sleep', clock.sleep)
    spin = 300_000
    deadline = clock.now + 120_000_000
    woke = sleep_until(deadline, spin_ns=spin, clock=clock)
    # never asks to sleep past spin_ns before the deadline, nor more than 50 ms at a time (stop)
    assert clock.sleeps and all(0 < ns <= 50_000_000 and t + ns <= deadline - spin for t, ns in clock.sleeps)
    # the last sleep is asked to end spin_ns before the deadline exactly: the rest is a spin
    assert deadline - sum(clock.sleeps[-1]) == spin
    # wakes at the first reading at or after the deadline (not before, not a reading later);
    # woken past it by a late kernel, at the one reading after that wake-up
    past = [r for r in clock.readings if r >= deadline]
    assert woke == past[-1] == clock.readings[-1]
    assert len(past) == (1 if oversleep_ns < spin else 2)


def test_sleep_until_returns_early_when_stopped(monkeypatch):
    clock = SteppedClock()
    stop = threading.Event()

    def sleep(seconds):
        clock.sleep(seconds)
        stop.set()                 # the stop comes while it sleeps
    monkeypatch.setattr(rt.time, 'sleep', sleep)
    deadline = clock.now + 10_000_000_000
    woke = sleep_until(deadline, clock=clock, stop=stop)
    assert len(clock.sleeps) == 1 and woke < deadline


# -- commands --------------------------------------------------------------------------------

def gate(**kw):
    return CommandGate(150.0, 825.0, (0.0, 825.0), **kw)


def test_nan_and_inf_are_rejected_and_the_previous_command_stays():
    g = gate()
    g.offer(TORQUE, 400.0, 0)
    for bad in (math.nan, math.inf, -math.inf, 'not a number'):
        v = g.offer(TORQUE, bad, 10)
        assert v.outcome == 'rejected' and 'not a finite number' in v.reason
    assert g.current(20) == (400.0, False)
    c = g.snapshot()
    assert (c.received, c.accepted, c.rejected, c.clamped) == (5, 1, 4, 0)


def test_torque_is_clamped_to_the_limits_and_throttle_to_0_1():
    g = gate()
    assert g.offer(TORQUE, 1e12, 0).torque == 825.0
    assert g.offer(TORQUE, -50.0, 0).torque == 0.0
    assert g.offer(THROTTLE, 0.5, 0).torque == 487.5
    v = g.offer(THROTTLE, 1.7, 0)
    assert v.outcome == 'clamped' and v.torque == 825.0 and 'outside [0, 1]' in v.reason
    assert g.offer(THROTTLE, 0.0, 0).torque == 150.0
    assert g.snapshot().clamped == 3
    g.configure(torque_limits=(200.0, 600.0))
    assert g.offer(THROTTLE, 0.0, 0).torque == 200.0      # throttle 0 = 150 N·m, below the limits
    with pytest.raises(ValueError, match='low <= high'):
        g.configure(torque_limits=(600.0, 200.0))


def test_a_command_timeout_returns_to_M_emin_once_and_a_new_command_ends_it():
    g = gate(command_timeout=0.5, initial=300.0)
    g.offer(TORQUE, 700.0, 1_000_000_000)
    assert g.current(1_400_000_000) == (700.0, False)
    assert g.current(1_600_000_000) == (150.0, True)      # said once
    assert g.current(1_700_000_000) == (150.0, False)
    assert g.timed_out and g.snapshot().timeouts == 1
    g.offer(TORQUE, 500.0, 1_800_000_000)
    assert g.current(1_900_000_000) == (500.0, False) and not g.timed_out
    assert g.age_s(1_900_000_000) == pytest.approx(0.1)


def test_a_controller_that_never_starts_also_times_out():
    g = gate(command_timeout=1.0, initial=400.0)
    assert g.current(900_000_000) == (400.0, False)
    assert g.current(1_100_000_000) == (150.0, True)
    assert g.age_s(1_100_000_000) == math.inf


# -- rate-limited log ------------------------------------------------------------------------

def test_a_burst_logs_one_line_then_one_summary():
    clock = FakeClock(0.0)
    lines = []
    log = RateLimitedLog(lambda level, text: lines.append((level, text)), 1.0, clock)
    for k in range(10_000):
        clock.t = k * 1e-4                     # 10,000 events in one second
        log.log('rejected', 'warn', f'command {k} rejected')
    assert lines == [('warn', 'command 0 rejected')]
    clock.t = 1.5
    log.flush()
    assert len(lines) == 2 and lines[1][1].startswith('9,999 more like this in the last 1.5 s')
    assert 'command 9999 rejected' in lines[1][1]
    log.flush()
    assert len(lines) == 2


# -- recording queue -------------------------------------------------------------------------

def test_the_queue_writes_rows_and_commands_in_order_and_closes_the_file(tmp_path):
    joints = ('flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel')
    path = tmp_path / 'q.mcap'
    q = RecordQueue(Recorder(path, joints), 6, batch_s=0.01)
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(500, 12))
    for k in range(500):
        q.put_state(k * 10_000_000, xs[k], float(k), 150.0 + k)
        if k % 50 == 0:
            q.put_command('engine/torque', k * 10_000_000, math.nan if k == 100 else float(k))
    q.close()
    assert q.rows_written == 500 and q.commands_written == 10 and q.messages_written == 1510
    with BagReader(path) as bag:
        assert not bag.truncated
        wheel = bag.read_signal('/drivetrain/joint_states:velocity[wheel]')
        a = bag.read_signal('/vehicle/acceleration')
        cmd = bag.read_signal('/engine/torque')
    np.testing.assert_array_equal(wheel.values, xs[:, 11])
    np.testing.assert_array_equal(a.values, np.arange(500.0))
    assert np.isnan(cmd.values[2]) and cmd.values[3] == 150.0
    with pytest.raises(RuntimeError, match='closed'):
        q.put_state(0, xs[0], 0.0, 0.0)


def test_a_recorder_failure_is_kept_for_the_node_to_stop_on(tmp_path):
    rec = Recorder(tmp_path / 'bad.mcap', ('a', 'b'))
    q = RecordQueue(rec, 2, batch_s=0.01)
    q.put_state(0, np.zeros(4), 0.0, 0.0)
    q.put_state(1, np.zeros(3), 0.0, 0.0)        # wrong shape: the recorder refuses it
    assert not q.drain(timeout=5)
    assert 'shape' in str(q.error)
    with pytest.raises(Exception, match='shape'):
        q.close()


# -- stepper ---------------------------------------------------------------------------------

def test_publish_rate_must_be_a_whole_number_of_steps():
    assert steps_per_record(0.001, 100.0) == 10 and steps_per_record(0.0005, 1000.0) == 2
    with pytest.raises(ParameterError, match=r'publish_rate = 300 Hz is not a whole number of 1 ms steps'):
        steps_per_record(0.001, 300.0, {'rate': 'publish_rate'})
    with pytest.raises(ParameterError, match=r'publish_rate = 300 Hz is not a whole number of 1 ms steps'):
        NodeConfig.from_parameters({'publish_rate': 300.0})
    with pytest.raises(ParameterError, match='expected a rate that divides'):
        NodeConfig(Run(rate=3000.0, duration=0.0))
    with pytest.raises(ParameterError, match="clock_mode = 'warp'"):
        NodeConfig(clock_mode='warp')


def test_the_stepper_gives_the_offline_run_to_the_bit():
    spec = Run(duration=12.0)
    offline = simulate(spec)
    st = Stepper(Params(), NodeConfig())
    states = []
    for k, M_e in enumerate(offline.torque):
        assert st.stamp_ns == offline.stamps_ns[k]
        states.append(st.x.copy())
        st.advance(M_e)
    np.testing.assert_array_equal(np.array(states), offline.states)


def test_a_parameter_change_is_validated_built_and_swapped_between_ticks():
    st = Stepper(Params(), Run(model='series', integrator='rk4', step=0.0005))
    x_before = st.x.copy()
    with pytest.raises(UnstableStepError, match=r"k_mesh = 1600000000.0 refused: .*largest stable step"):
        st.candidate({'k_mesh': 1.6e9})
    with pytest.raises(ParameterError, match="'c_s' = -1.0"):
        st.candidate({'c_s': -1.0})
    with pytest.raises(ParameterError, match="'gearbox' is not a model parameter"):
        st.candidate({'gearbox': 1.0})
    cand = st.candidate({'c_s': 20000.0})
    assert st.params.c_s == 14300.0                      # nothing changes until applied
    st.apply(cand)
    assert st.params.c_s == 20000.0 and np.array_equal(st.x, x_before)
    assert st.model.K[0, 0] == pytest.approx(20000.0)


def test_reset_returns_to_the_equilibrium_and_the_clock_runs_on():
    st = Stepper(Params(), Run(initial_torque=300.0))
    x0 = st.x.copy()
    for _ in range(50):
        st.advance(825.0)
    assert not np.array_equal(st.x, x0)
    st.reset()
    assert np.array_equal(st.x, x0) and st.k == 50
    assert np.array_equal(Stepper(Params(), Run(start_at_rest=True)).x, np.zeros(12))


def test_an_unstable_configuration_is_refused_at_start():
    with pytest.raises(UnstableStepError, match="'rk4' with step 0.001 s is unstable for the 'series'"):
        Stepper(Params(), Run(model='series', integrator='rk4', step=0.001))


# -- packets -------------------------------------------------------------------------------

def test_packets_are_the_bytes_rclpy_would_send():
    from geometry_msgs.msg import AccelStamped
    from sensor_msgs.msg import JointState
    joints = ('flywheel', 'gear3', 'gear4', 'gear5', 'gear6', 'gear7', 'gear8', 'gear9', 'gear10', 'wheel')
    pk, off_q, off_qd = joint_state_packet(JointState, serialize_message, joints, 'base_link')
    rng = np.random.default_rng(1)
    for t_ns in (0, 999_999_999, 1_234_567_890_123):
        x = rng.normal(size=20)
        pk.stamp(t_ns)
        pk.put_doubles(off_q, x[:10])
        pk.put_doubles(off_qd, x[10:])
        msg = JointState(name=list(joints), position=x[:10].tolist(), velocity=x[10:].tolist())
        msg.header.frame_id = 'base_link'
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        assert pk.bytes() == cdr.wire_bytes(JointState, serialize_message(msg))
        back = deserialize_message(pk.bytes(), JointState)
        assert list(back.position) == x[:10].tolist() and back.header.stamp.sec == t_ns // 10 ** 9
    acc = Packet(AccelStamped, serialize_message(AccelStamped()), 'header.stamp')
    acc.stamp(5).put_double(acc.offset('accel.linear.x'), -1.25)
    assert deserialize_message(acc.bytes(), AccelStamped).accel.linear.x == -1.25
    with pytest.raises(KeyError, match="no numeric field 'accel.linear.q'"):
        acc.offset('accel.linear.q')
    with pytest.raises(ValueError, match='holds 10 values in the template, not 6'):
        pk.offset('position', 6)


def test_integrator_step_and_the_compiled_loop_agree():
    # The node advances with Integrator.run (the compiled loop the offline run uses);
    # the per-step Python path gives the same to rounding.
    st = Stepper(Params(), Run())
    integ = Integrator(st.model, 'exact', 0.001)
    x = st.x.copy()
    for _ in range(10):
        x = integ.step(x, 825.0)
    st.advance(825.0)
    np.testing.assert_allclose(st.x, x, rtol=0, atol=1e-12 * np.abs(x).max())


def test_record_path_is_never_overwritten_and_a_directory_gets_a_timestamped_file(tmp_path):
    from truck_drivetrain.nodes.simulator import _resolve_record_path
    assert _resolve_record_path('') is None
    p = _resolve_record_path(str(tmp_path))
    assert p.parent == tmp_path and p.name.startswith('truck_drivetrain_sim_') and p.suffix == '.mcap'
    (tmp_path / 'old.mcap').write_bytes(b'x')
    with pytest.raises(ParameterError, match='already exists'):
        _resolve_record_path(str(tmp_path / 'old.mcap'))
    with pytest.raises(ParameterError, match='does not exist'):
        _resolve_record_path(str(tmp_path / 'no' / 'such' / 'run.mcap'))


@pytest.mark.parametrize('variant', ['paper', 'series'])
def test_the_acceleration_has_no_direct_feedthrough_of_the_engine_torque(variant):
    # Lockstep publishes x_k and a_k before the controller's command M_e_k arrives;
    # that is exact only because a_k does not depend on M_e_k (the engine drives
    # the flywheel, the acceleration is the wheel's).
    st = Stepper(Params(), Run(model=variant))
    assert st.model.D_a[0] == 0.0
    assert st.acceleration(150.0) == st.acceleration(825.0) == st.acceleration(-1e6)


# -- the node's engine (node_engine, transport) ------------------------------------------------

def _engine(mode, outputs=None, n_ticks=None):
    """An Engine on the paper model whose sinks are lists: (key, stamp, bytes) in the order written."""
    from truck_drivetrain.node_engine import OUTPUTS, Engine, OutputSet
    written, rows = [], []
    st = Stepper(Params(), Run(duration=0.0))
    sinks = lambda o: [lambda data, stamp, key=o.key: written.append((key, stamp, data))]  # noqa: E731
    out = OutputSet(st, mode, serialize_message, 'base_link', sinks, outputs or OUTPUTS)
    gate = CommandGate(st.params.M_emin, st.params.M_emax, (0.0, st.params.M_emax), 0.0, st.initial_torque)
    eng = Engine(st, gate, out, mode, n_ticks, RateLimitedLog(lambda level, text: None), None)
    eng.record_row = lambda t, x, a, M: rows.append((t, np.array(x), a, M))
    return eng, written, rows


def test_a_tick_writes_the_state_then_clock_and_plant_then_the_torque_and_records_the_row():
    from std_msgs.msg import Float64
    eng, written, rows = _engine('fast')
    eng.offer(TORQUE, 825.0, 0)
    x0 = eng.st.x.copy()
    eng.tick()
    assert [w[0] for w in written] == ['joint_states', 'acceleration', 'clock', 'torque_applied']
    assert all(stamp == 0 for _, stamp, _ in written) and eng.st.k == 1
    assert deserialize_message(written[-1][2], Float64).data == 825.0 == eng.applied
    (t, x, a, M), = rows
    assert t == 0 and np.array_equal(x, x0) and M == 825.0 and a == eng.st.acceleration(825.0, x0)
    assert eng.out.published == 3


def test_a_lockstep_tick_publishes_the_next_state_first_and_the_run_ends_on_its_ticks():
    from truck_drivetrain import transport as tp
    eng, written, rows = _engine('lockstep', n_ticks=2)
    eng.observe()
    eng.handle(tp.Command(TORQUE, 500.0, 0))            # a trigger: tick 0 under 500 N·m
    assert [(w[0], w[1]) for w in written] == [
        ('joint_states', 0), ('acceleration', 0), ('clock', 0),
        ('joint_states', 10 ** 7), ('acceleration', 10 ** 7), ('clock', 10 ** 7), ('torque_applied', 0)]
    stepped = []
    eng.on_stepped = lambda rid, stamp: stepped.append((rid, stamp))
    eng.handle(tp.Step(7))                               # the last tick: no state after it
    eng.handle(tp.Step(8))                               # past the end: answered, no tick
    assert stepped == [(7, 2 * 10 ** 7), (8, 2 * 10 ** 7)] and [r[0] for r in rows] == [0, 10 ** 7]
    assert [w[0] for w in written[7:]] == ['torque_applied']


def test_an_output_is_one_entry_of_the_table():
    # a topic of its own (the doc's example in docs/architecture.md): written with the others, in its place
    from geometry_msgs.msg import Vector3Stamped
    from truck_drivetrain.node_engine import AFTER, OUTPUTS, Output, _stamped

    def twist(cls, serialize, st, frame_id):
        pk = _stamped(cls, serialize, cls(), frame_id)
        off = pk.offset('vector.x')

        def write(r):
            pk.stamp(r.t).put_double(off, float(r.x[1] - r.x[2]))
            return ((r.t, pk.bytes()),)
        return write
    extra = Output('twist', 'drivetrain/twist', 'geometry_msgs/msg/Vector3Stamped', AFTER, twist)
    eng, written, _ = _engine('fast', OUTPUTS + (extra,))
    x0 = eng.st.x.copy()
    eng.tick()
    assert [w[0] for w in written] == ['joint_states', 'acceleration', 'clock', 'twist', 'torque_applied']
    msg = deserialize_message(written[3][2], Vector3Stamped)
    assert msg.vector.x == x0[1] - x0[2] and msg.header.frame_id == 'base_link'


def test_requests_reset_pause_gate_and_a_model_by_its_key():
    from truck_drivetrain import transport as tp
    eng, written, _ = _engine('fast')
    st, resumed, applied = eng.st, [], []
    eng.on_resume = lambda: resumed.append(st.k)
    eng.on_model = lambda req, stamp, t0, dur: applied.append((req.rid, stamp))
    x0 = st.x.copy()
    for _ in range(3):
        eng.tick()
    eng.handle(tp.Reset())
    assert np.array_equal(st.x, x0) and st.k == 3
    eng.handle(tp.Pause(True))
    eng.handle(tp.Pause(True))
    eng.handle(tp.Pause(False))
    assert resumed == [3] and not eng.paused
    eng.handle(tp.GateSettings({'torque_limits': (0.0, 400.0)}))
    eng.offer(TORQUE, 900.0, st.stamp_ns)
    assert eng.gate.torque == 400.0
    a = st.candidate({'c_s': 20000.0})
    b = st.candidate({'c_s': 14300.0})
    assert st.candidate({'c_s': 20000.0}).integrator is a.integrator   # built once, taken from the cache
    eng.handle(tp.NewModel(1, a.key, a))
    eng.handle(tp.NewModel(2, b.key, b))
    eng.handle(tp.NewModel(3, a.key))                   # the loop has it: the key alone
    assert st.params.c_s == 20000.0 and st.integrator is a.integrator
    assert applied == [(1, 3 * 10 ** 7), (2, 3 * 10 ** 7), (3, 3 * 10 ** 7)]
    with pytest.raises(KeyError, match='no model for parameter set'):
        eng.handle(tp.NewModel(4, ('unknown',)))
    eng.handle(tp.Stop('done'))
    assert eng.stopping and eng.stop_reason == 'done'
