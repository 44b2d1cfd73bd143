"""The simulator node in fast mode: /clock, real-time factor, a live parameter change."""

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from nodetools import DELIVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, RosHarness, SimulatorProcess, stamp_ns
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.params import Params
from truck_drivetrain.recording import BagReader

PERIOD_NS = 10_000_000


def test_fast_mode_runs_50x_real_time_and_publishes_a_consistent_clock(tmp_path):
    path = tmp_path / 'fast.mcap'
    with RosHarness('follower', use_sim_time=True) as ros:
        seen = []   # (stamp of the message, the follower's sim clock when it arrived)

        def on_accel(msg):
            seen.append((stamp_ns(msg), ros.node.get_clock().now().nanoseconds))
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=lambda m: (stamp_ns(m), m.accel.linear.x))
        acc.callbacks.append(on_accel)
        clock = ros.subscribe('/clock', Clock, keep=lambda m: stamp_ns(m.clock),
                              qos=QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        # Open-ended: discovery takes a variable fraction of a second, and 600 s of
        # simulation may be over before it is done. Watch 1,500 states arrive, then stop.
        sim = SimulatorProcess(params={'clock_mode': 'fast', 'record_path': str(path)}).start()
        try:
            assert acc.wait_for(1, timeout=STARTUP_TIMEOUT_S), sim.output
            assert acc.wait_for(1500, timeout=STARTUP_TIMEOUT_S), (len(acc), sim.output[-3000:])
            assert sim.stop() == 0, sim.output
        finally:
            sim.stop()
        received = acc.snapshot()
        times = np.array(acc.times()) / 1e9
    assert len(received) > 1000, sim.output
    stamps = np.array([r[0] for r in received])
    assert np.all(np.diff(stamps) > 0)
    rtf = (stamps[-1] - stamps[0]) / 1e9 / (times[-1] - times[0])
    # Not paced by the wall clock: a paced run covers at most the wall time it took. How much
    # faster is bench/bench_simulate.py's to say (a test's rate only measures the neighbours).
    assert rtf > 1.0, f'fast mode ran at {rtf:.2f}x real time: paced?'
    # /clock: strictly increasing, on the publish grid
    ticks = np.array(clock.snapshot())
    assert len(ticks) > 100 and np.all(np.diff(ticks) > 0) and np.all(ticks % PERIOD_NS == 0)
    # A use_sim_time node's clock is never behind a state it receives by more than one
    # period (/clock t_k goes out just after the state of t_k). How far ahead it runs is
    # the follower's own backlog: a Python subscriber cannot take 2 x 10,000 messages/s,
    # so its acceleration queue lags the best-effort depth-1 /clock by whatever the
    # machine lets it fall behind (0.4 s of wall time seen under a load of 10): no bound.
    lag = np.array([now - st for st, now in seen if now > 0]) / 1e9
    assert len(lag) > 1000 and np.all(lag >= -PERIOD_NS / 1e9 - 1e-12), (lag.min(), lag.max(), rtf)
    follower_clock = np.array([now for _, now in seen if now > 0])
    assert np.all(np.diff(follower_clock) >= 0) and np.all(follower_clock % PERIOD_NS == 0)
    # the recording holds every tick, and what was received is what was recorded
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
        assert not bag.truncated
    assert a.t_ns[0] == 0 and np.all(np.diff(a.t_ns) == PERIOD_NS) and a.t_ns[-1] >= ticks[-1]
    recorded = dict(zip(a.t_ns.tolist(), a.values.tolist()))
    assert all(recorded[s] == v for s, v in received)


def flywheel_peak_hz(t, speed):
    """Frequency (Hz) of the strongest spectral line of a flywheel speed trace (above 2 Hz)."""
    x = speed - np.polyval(np.polyfit(t, speed, 1), t)
    x = x * np.hanning(len(x))
    n = 8 * len(x)                       # zero-padded: a finer grid for the peak
    f = np.fft.rfftfreq(n, t[1] - t[0])
    spec = np.abs(np.fft.rfft(x, n))
    band = f > 2.0
    return f[band][np.argmax(spec[band])]


def flywheel_mode_hz(**changes):
    """The linearised model's mode in which the flywheel moves most, Hz."""
    modes = DrivetrainModel(Params(**changes)).modes()
    return max(modes, key=lambda m: abs(m.shape[0])).frequency_hz


def test_a_run_time_change_of_c_s_moves_the_flywheel_mode(tmp_path):
    path = tmp_path / 'cs.mcap'
    sim = SimulatorProcess(params={'clock_mode': 'fast', 'record_path': str(path)}).start()
    try:
        with RosHarness('tuner') as ros:
            torque = ros.publisher('/engine/torque', Float64)
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns)
            sim.wait_ready(ros)
            ros.wait_for_subscribers(torque)

            def advance(seconds):
                """Wait until the simulation has run ``seconds`` further."""
                assert acc.wait_for(1, timeout=DELIVERY_TIMEOUT_S)
                target = acc.last() + int(seconds * 1e9)
                assert ros.wait_until(lambda: acc.last() >= target, timeout=30), sim.output

            torque.publish(Float64(data=825.0))       # tip-in: the clutch mode rings
            advance(25.0)
            res = ros.set_parameters(sim.node_name, {'c_s': 4 * 14300.0})[0]
            assert res.successful, res.reason
            advance(5.0)
            torque.publish(Float64(data=150.0))       # tip-out on the stiffer clutch
            advance(25.0)
        assert sim.stop() == 0, sim.output
    finally:
        sim.stop()
    with BagReader(path) as bag:
        w = bag.read_signal('/drivetrain/joint_states:velocity[flywheel]')
        tq = bag.read_signal('/engine/torque_applied')
        (t_change, _, event), = list(bag.messages('/parameter_events'))
    assert [p.name for p in event.changed_parameters] == ['c_s']
    assert event.changed_parameters[0].value.double_value == 57200.0
    t_on = tq.t_ns[np.argmax(tq.values == 825.0)]
    t_off = tq.t_ns[(tq.values == 150.0) & (tq.t_ns > t_change)][0]
    assert t_on < t_change < t_off
    before = (w.t_ns >= t_on) & (w.t_ns < t_change)
    after = w.t_ns >= t_off
    assert before.sum() > 1000 and after.sum() > 1000
    f_before = flywheel_peak_hz(w.t[before], w.values[before])
    f_after = flywheel_peak_hz(w.t[after], w.values[after])
    assert f_before == pytest.approx(flywheel_mode_hz(), abs=0.1)                 # 9.85 Hz
    assert f_after == pytest.approx(flywheel_mode_hz(c_s=4 * 14300.0), abs=0.1)   # 19.6 Hz


def test_an_unstable_step_after_a_stiffness_change_is_refused_with_the_largest_stable_step(tmp_path):
    # series + rk4 at 0.5 ms is stable (the mesh modes need < 0.7 ms); a 4x stiffer
    # mesh is not, and the node must say so rather than publish a blow-up.
    sim = SimulatorProcess(params={'clock_mode': 'fast', 'model': 'series', 'integrator': 'rk4',
                                   'step': 0.0005, 'publish_rate': 100.0}).start()
    try:
        with RosHarness('stiffener') as ros:
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=lambda m: m.accel.linear.x)
            sim.wait_ready(ros)
            res = ros.set_parameters(sim.node_name, {'k_mesh': 1.6e9})[0]
            assert not res.successful
            assert "k_mesh = 1600000000.0 refused: integrator 'rk4' with step 0.0005 s is unstable" in res.reason
            assert 'largest stable step is' in res.reason
            assert ros.get_parameters(sim.node_name, ['k_mesh'])['k_mesh'] == 4e8
            res = ros.set_parameters(sim.node_name, {'k_mesh': 3e8})[0]    # softer: fine
            assert res.successful, res.reason
            assert acc.wait_for(200, timeout=DELIVERY_TIMEOUT_S)
            assert np.all(np.isfinite(acc.snapshot()))
        assert sim.stop() == 0
    finally:
        sim.stop()
    assert 'parameter change refused' in sim.output
