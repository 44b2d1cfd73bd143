"""HIL use over real DDS: torque_profile, comfort_controller and comfort_monitor with the simulator."""
import json
import re
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from nodetools import (DELIVERY_TIMEOUT_S, DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, Collector, NodeProcess, RosHarness,
                       SimulatorProcess, stamp_ns, wait_for_match)
from truck_drivetrain import comfort
from truck_drivetrain.analysis import run_report
from truck_drivetrain.controllers import ComfortControlLaw, simulate_loop
from truck_drivetrain.manoeuvres import build
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.recording import read_signal
from truck_drivetrain.spectra import analytic_frf

DURATION = 14.0   # s: the 5 s tip-in, the 8 s tip-out and 6 s of settling


def _run_lockstep(path, *, controller: bool, monitor: bool = False, duration=DURATION,
                  profile=None, model='series', timeout=STARTUP_TIMEOUT_S + 60, before_run=None,
                  before_stop=None):
    """Simulator (lockstep) + torque_profile (+ comfort_controller, + comfort_monitor); returns outputs.

    ``before_run()`` runs once the nodes are up, just before the run starts; ``before_stop()``
    once the simulator has finished, before the other nodes are stopped (a lockstep run of
    10 s takes about 1 s of wall time: what listens to them must be ready first).
    """
    profile = profile or {'manoeuvre': 'tip_in_out', 't_on': 5.0, 't_off': 8.0}
    nodes = []
    # With the monitor: the first step waits until its reader is matched (the only subscriber of
    # the acceleration), so its metrics cover the run, a second of wall time, from t = 0.
    sim = SimulatorProcess(params={'model': model, 'clock_mode': 'lockstep', 'duration': duration,
                                   'record_path': str(path), 'wait_for_subscribers': 1 if monitor else 0})
    nodes.append(sim)
    prof = NodeProcess('torque_profile', params={**profile, 'rate': 100.0, 'use_sim_time': True},
                       remaps={'engine/torque': 'driver/torque'} if controller else None)
    nodes.append(prof)
    if controller:
        nodes.append(NodeProcess('comfort_controller', params={'pair_driver': True}))
    if monitor:
        nodes.append(NodeProcess('comfort_monitor', params={'period': 0.25}))
    for n in nodes:
        if n is not prof:
            n.start()
    try:
        if before_run is not None:
            before_run()
        prof.start()
        try:
            rc = sim.wait_exit(timeout=timeout)
        except TimeoutError:
            rc = None
        if rc == 0 and before_stop is not None:
            before_stop()
    finally:
        codes = {n.executable: n.stop() for n in nodes[1:]}
        codes['simulator'] = sim.stop()
    assert rc == 0, '\n'.join(f'--- {n.executable} (exit {n.returncode}):\n{n.output[-2000:]}'
                               for n in nodes)
    return nodes, codes


def _score(path):
    """Wd-weighted r.m.s. over 4-14 s (mean removed) and the speed gain over it, from the bag."""
    a = read_signal(path, '/vehicle/acceleration')
    w11 = read_signal(path, '/drivetrain/joint_states:velocity[wheel]')
    r_d = DrivetrainModel(variant='series').params.r_d
    aw = comfort.ComfortMeter(100.0).update(a.values)
    sel = (a.t >= 4.0) & (a.t < 14.0)
    seg = aw[sel] - aw[sel].mean()
    v = r_d * w11.values
    sv = (w11.t >= 4.0) & (w11.t < 14.0)
    return float(np.sqrt(np.mean(seg ** 2))), float(v[sv][-1] - v[sv][0]), a


def test_comfort_controller_halves_the_tip_in_shuffle_in_lockstep_and_keeps_the_speed(tmp_path):
    ol, cl = tmp_path / 'open.mcap', tmp_path / 'closed.mcap'
    _run_lockstep(ol, controller=False)
    nodes, codes = _run_lockstep(cl, controller=True)
    assert all(c == 0 for c in codes.values()), [n.output[-500:] for n in nodes]
    aw_ol, dv_ol, a_ol = _score(ol)
    aw_cl, dv_cl, a_cl = _score(cl)
    assert len(a_ol) == len(a_cl) == int(DURATION * 100)
    reduction = 1 - aw_cl / aw_ol
    assert reduction >= 0.5, f'a_w {aw_ol:.4f} -> {aw_cl:.4f} m/s²: {100 * reduction:.1f} % reduction'
    assert abs(dv_cl / dv_ol - 1) <= 0.05, f'speed gain {dv_ol:.4f} -> {dv_cl:.4f} m/s'
    # Over DDS the loop is the offline design's, to the bit (the request paired with its
    # state, the command applied from the state it was computed from) ...
    series = DrivetrainModel(variant='series')
    offline = simulate_loop(series, ComfortControlLaw(), build('tip_in_out'), DURATION)
    np.testing.assert_array_equal(a_cl.values, offline['acceleration'])
    open_offline = simulate_loop(series, None, build('tip_in_out'), DURATION)
    np.testing.assert_array_equal(a_ol.values, open_offline['acceleration'])
    # ... which does clearly better than the plain damping (54 %).
    assert reduction > 0.70
    # The open loop is the applied manoeuvre, sample for sample.
    tq = read_signal(ol, '/engine/torque_applied')
    np.testing.assert_array_equal(tq.values, build('tip_in_out')(tq.t + 1e-9))
    # The controller's command stays inside [0, M_emax] and ramps at <= 1000 N·m/s + damping.
    cmd = read_signal(cl, '/engine/torque_applied').values
    assert cmd.min() >= 0.0 and cmd.max() <= 825.0


def test_comfort_monitor_publishes_the_metrics_of_what_the_simulator_published(tmp_path):
    path = tmp_path / 'monitored.mcap'
    with RosHarness('comfort_probe') as ros:
        got = ros.subscribe('comfort', DiagnosticArray)

        def samples():
            kv = {k.key: k.value for k in got.last().status[0].values} if len(got) else {}
            return int(kv.get('samples', -1))
        def matched():
            # The monitor publishes every 0.25 s from the start: one received, and we are matched
            # (its process was only just started: its start-up, then discovery)
            assert got.wait_for(1, timeout=STARTUP_TIMEOUT_S), 'no comfort report'

        def covered():
            # its reports caught up with the run: all 1000 samples (10 s at 100 Hz) weighted
            assert ros.wait_until(lambda: samples() >= 1000, DISCOVERY_TIMEOUT_S), samples()
        nodes, codes = _run_lockstep(path, controller=False, monitor=True, duration=10.0,
                                     before_run=matched, before_stop=covered)
        assert len(got) > 0, nodes[-1].output
        last = got.last()
    assert codes['comfort_monitor'] == 0, nodes[-1].output    # stopped cleanly on SIGINT
    st = last.status[0]
    assert st.name == 'comfort: ISO 2631-1 Wd (x, seated)'
    kv = {k.key: k.value for k in st.values}
    n = int(kv['samples'])
    assert int(kv['gaps_filled']) == 0 and int(kv['restarts']) == 0
    assert float(kv['sample_rate_hz']) == pytest.approx(100.0)
    a = read_signal(path, '/vehicle/acceleration')
    assert n == len(a) == 1000        # matched before the first step: every sample, from t = 0
    # The monitor's stream metrics = the offline metrics of the same samples (to the 9 digits sent).
    ref = comfort.metrics(a.t[:n], a.values[:n])
    for key in comfort.METRIC_KEYS:
        assert float(kv[key]) == pytest.approx(ref[key], rel=1e-8, abs=1e-12), key
    assert stamp_ns(last) == a.t_ns[n - 1]
    assert st.message in ('not uncomfortable', 'a little uncomfortable')


def test_comfort_monitor_says_its_last_metrics_when_stopped():
    """A run shorter than the monitor's period still gets its metrics: one last report on SIGINT,
    with every sample received, and exit 0."""
    from geometry_msgs.msg import AccelStamped
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    mon = NodeProcess('comfort_monitor', params={'period': 3600.0, 'sample_rate': 100.0}).start()
    try:
        with RosHarness('comfort_last') as ros:
            got = Collector()
            reader = ros.node.create_subscription(DiagnosticArray, 'comfort', got, 10)
            wait_for_match(reader, 1, timeout=STARTUP_TIMEOUT_S)       # the monitor is up; its writer known here
            # ... and this reader known there: a service it answers was announced after the
            # reader, on the same in-order discovery stream, so the monitor has paired both
            ros.get_parameters('/comfort_monitor', ['period'], timeout=DISCOVERY_TIMEOUT_S)
            pub = ros.publisher('/vehicle/acceleration', AccelStamped,
                                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
            ros.wait_for_subscribers(pub, timeout=DISCOVERY_TIMEOUT_S)
            for k in range(50):
                m = AccelStamped()
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
                m.accel.linear.x = 0.1 * np.sin(k / 5.0)
                pub.publish(m)
            # every sample in the monitor's reader (what it has not taken yet, it takes on stop)
            assert pub.wait_for_all_acked(Duration(seconds=DISCOVERY_TIMEOUT_S))
            assert len(got) == 0      # nothing yet: the period is an hour
            assert mon.stop() == 0, mon.output
            assert got.wait_for(1, timeout=DELIVERY_TIMEOUT_S), mon.output
            kv = {k.key: k.value for k in got.last().status[0].values}
    finally:
        mon.stop()
    assert int(kv['samples']) == 50 and float(kv['a_w']) > 0.0


def test_chirp_through_dds_gives_the_model_frf_where_coherent(tmp_path):
    """torque_profile chirp -> simulator (lockstep, paper model) -> bag -> the analyser's H1."""
    path, out = tmp_path / 'chirp.mcap', tmp_path / 'report'
    chirp = {'manoeuvre': 'chirp', 'f0': 0.2, 'f1': 20.0, 'amplitude': 50.0, 'offset': 400.0,
             't_on': 0.0, 'sweep_time': 40.96}
    _run_lockstep(path, controller=False, duration=40.96, profile=chirp, model='paper')
    run_report(path, out, plots=False, model='none')
    report = json.loads((out / 'report.json').read_text())
    assert report['n_samples'] == 4096 and 'comfort' in report
    data = np.genfromtxt(out / 'spectra.csv', delimiter=',', names=True)
    f = data['frequency_hz']
    H1 = data['h1_abs'] * np.exp(1j * data['h1_phase_rad'])
    # The simulator holds each command for one 10 ms publish period: the sampled model's FRF.
    H = analytic_frf(DrivetrainModel(variant='paper'), f, hold_period=0.01)
    sel = (data['coherence'] > 0.9) & (f > 0)
    assert sel.sum() > 150
    gain = np.abs(np.abs(H1[sel]) / np.abs(H[sel]) - 1)
    phase = np.abs(np.angle(H1[sel] / H[sel]))
    assert np.median(gain) < 0.01 and np.mean(gain < 0.05) >= 0.9, np.percentile(gain, [50, 90])
    assert np.median(phase) < 0.02 and np.mean(phase < 0.1) >= 0.9, np.percentile(phase, [50, 90])


@pytest.mark.parametrize('params, expect', [
    ({'manoeuvre': 'sine'}, "unknown manoeuvre; expected one of paper"),
    ({'manoeuvre': 'chirp', 'f1': 60.0, 'rate': 100.0}, 'at or above the Nyquist frequency 50 Hz'),
    ({'manoeuvre': 'csv', 'csv_path': 'DECREASING'}, 'is before the previous 2.0 s'),
    ({'manoeuvre': 'paper', 'output': 'throttle', 'high': 900.0}, 'outside the throttle range'),
])
def test_torque_profile_bad_input_is_one_line_and_exit_2(tmp_path, params, expect):
    if params.get('csv_path') == 'DECREASING':
        p = tmp_path / 'bad.csv'
        p.write_text('time_s,torque_nm\n0,150\n2,300\n1,200\n')
        params = {**params, 'csv_path': str(p)}
    node = NodeProcess('torque_profile', params=params).start()
    assert node.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2, node.output
    lines = node.output.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and lines[0].startswith('torque_profile: error:')


RAMP = {'manoeuvre': 'ramp', 't_on': 0.2, 'low': 150.0, 'high': 825.0, 'ramp_rate': 1350.0,
        'output': 'throttle', 'rate': 50.0, 'duration': 1.0, 'start_delay': 0.5}


def _ramp_throttle(tau: float) -> float:
    """What torque_profile publishes for RAMP at manoeuvre time tau: the throttle of the torque."""
    M = float(build('ramp', t_on=0.2, low=150.0, high=825.0, ramp_rate=1350.0)(tau))
    return min(max((M - 150.0) / 675.0, 0.0), 1.0)


def test_torque_profile_waits_for_the_time_then_publishes_one_value_per_period_and_stops():
    """On a clock the test drives (use_sim_time): after the start delay, a subscriber and the first
    /clock, τ = 0 at the time that /clock gave, then exactly one message per 1/rate of it, the
    manoeuvre's value at each τ, and the node ends by itself after its duration."""
    from rosgraph_msgs.msg import Clock
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    t0, period = 2_000_000_000, 20_000_000    # the clock stands at 2 s, not at a fresh clock's 0
    with RosHarness('profile_clock') as ros:
        got = ros.subscribe('/engine/throttle', Float64, keep=lambda m: (time.monotonic(), m.data))
        clock = ros.publisher('/clock', Clock, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        node = NodeProcess('torque_profile', params={**RAMP, 'use_sim_time': True}).start()
        t_launch = time.monotonic()

        def say_time(t_ns, until):
            # /clock as a lockstep simulator says it: again every 0.1 s until the answer comes
            # (one sent before DDS has paired both ends is lost; the same time again fires nothing)
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(t_ns, 1_000_000_000)
            deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
            while not until():
                assert time.monotonic() < deadline and node.alive(), node.output
                clock.publish(msg)
        try:
            wait_for_match(clock, 1, timeout=STARTUP_TIMEOUT_S)      # the node is up, its /clock reader matched
            for k in range(51):                         # τ = 0, 0.02, ... 1.0 s
                say_time(t0 + k * period, lambda k=k: got.wait_for(k + 1, timeout=0.1))
            # one period more: τ = 1.02 s is past the duration (and half a period): done
            say_time(t0 + 51 * period, lambda: got.wait_for(52, timeout=0.1) or not node.alive())
            assert node.wait_exit(timeout=60) == 0, node.output
        finally:
            node.stop()
        msgs = got.snapshot()
    assert len(msgs) == 51 and '51 messages over 1 s: done' in node.output, node.output
    assert f'first message at t = {t0 / 1e9:.6f} s' in node.output, node.output
    assert msgs[0][0] - t_launch >= 0.5                   # the start delay, in wall time
    assert [v for _, v in msgs] == [_ramp_throttle(k * period / 1e9) for k in range(51)]
    assert msgs[10][1] == 0.0 and msgs[35][1] == 1.0      # from 0 at τ = 0.2 s to 1 at 0.7 s


def test_torque_profile_on_the_wall_clock_waits_then_publishes_the_manoeuvre_and_stops():
    """The wall-clock path: how regular its rate is under load is bench/bench_torque_profile.py's to
    say; here what holds on any machine: the start delay, τ = 0 first, the ramp in order, the end."""
    with RosHarness('profile_probe') as ros:
        got = ros.subscribe('/engine/throttle', Float64, keep=lambda m: (time.monotonic(), m.data))
        node = NodeProcess('torque_profile', params=RAMP).start()
        t_launch = time.monotonic()
        assert node.wait_exit(timeout=STARTUP_TIMEOUT_S) == 0, node.output
        sent = re.search(r'(\d+) messages over 1 s: done', node.output)
        assert sent, node.output
        sent = int(sent.group(1))
        assert got.wait_for(1, timeout=DISCOVERY_TIMEOUT_S), node.output
        msgs = got.snapshot()
    # τ = 0, then one per timer period (a late timer skips periods, it never bunches them)
    assert 1 <= len(msgs) <= sent <= 51, (len(msgs), sent)
    assert msgs[0][0] - t_launch >= 0.5                   # the start delay
    vals = np.array([m[1] for m in msgs])
    assert vals[0] == 0.0 and np.all(np.diff(vals) >= 0) and np.all((vals >= 0) & (vals <= 1))


def test_comfort_controller_parameters(tmp_path):
    bad = NodeProcess('comfort_controller', params={'k_d': -1.0}).start()
    assert bad.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    assert bad.output.strip().splitlines()[-1].startswith('comfort_controller: error: parameter')
    with NodeProcess('comfort_controller') as node, RosHarness('ctl_probe') as ros:
        assert ros.wait_until(lambda: 'comfort_controller' in ros.node.get_node_names(), STARTUP_TIMEOUT_S)
        res = ros.set_parameters('/comfort_controller', {'k_d': -5.0}, timeout=DISCOVERY_TIMEOUT_S)
        assert not res[0].successful and 'k_d' in res[0].reason   # refused by its range
        res = ros.set_parameters('/comfort_controller', {'k_d': 150.0, 'rate_limit': 500.0})
        assert all(r.successful for r in res)
        assert ros.get_parameters('/comfort_controller', ['k_d'])['k_d'] == 150.0
        d = ros.describe_parameters('/comfort_controller', ['k_d', 'ratio'])
        assert 'N·m·s/rad' in d['k_d'].description and d['ratio'].read_only
    assert node.returncode == 0, node.output
