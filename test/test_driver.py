"""The driver (truck_drivetrain.driver): speed profiles, their CSV, the PI law with anti-windup."""
import math
import re

import numpy as np
import pytest

from truck_drivetrain.driver import (KMH, Driver, DriverError, DriverSettings, SpeedProfile, builtin_drive,
                                     load_profile, write_profile)

DT = 0.01


def _csv(tmp_path, text, name='p.csv'):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------------------- profiles
def test_a_csv_profile_loads_in_any_column_order_with_comments(tmp_path):
    p = load_profile(_csv(tmp_path, '# a drive\nspeed_mps,x,time_s\n0,9,0\n10,9,20\n10,9,30\n'))
    assert p.speed(10.0) == pytest.approx(5.0) and p.acceleration(10.0) == pytest.approx(0.5)
    assert p.speed(99.0) == 10.0 and p.acceleration(25.0) == 0.0 and p.grade(5.0) == 0.0
    assert p.duration == 30.0


@pytest.mark.parametrize('text, words', [
    ('', 'empty'),
    ('time,speed\n0,0\n', 'no column time_s, speed_mps'),
    ('time_s,speed_mps\n0,0\n1,fast\n', "line 3, column speed_mps is 'fast'"),
    ('time_s,speed_mps\n0,0\n1\n', 'line 3, column speed_mps is \'(missing)\''),
    ('time_s,speed_mps\n0,0\n', 'has 1 row(s); expected at least 2'),
    ('time_s,speed_mps\n0,0\n2,1\n1,1\n', 'time_s goes back from 2 s (row 2) to 1 s'),
    ('time_s,speed_mps\n0,0\n1,-1\n', 'speed_mps of row 2 is -1'),
    ('time_s,speed_mps\n0,0\n1,nan\n', 'speed_mps of row 2 is nan'),
    ('time_s,speed_mps,grade_rad\n0,0,0\n1,1,1.0\n', 'grade_rad of row 2 is 1 rad'),
])
def test_a_bad_profile_file_is_refused_with_its_reason(tmp_path, text, words):
    with pytest.raises(DriverError, match=re.escape(words)) as e:
        load_profile(_csv(tmp_path, text))
    assert 'p.csv' in str(e.value)


def test_a_missing_file_is_an_oserror(tmp_path):
    with pytest.raises(OSError):
        load_profile(tmp_path / 'none.csv')


def test_the_builtin_drive_goes_to_80_kmh_over_a_hill_and_stops():
    p = builtin_drive()
    assert p.speed(0.0) == 0.0 and p.speed(4.9) == 0.0
    assert max(p.speed_mps) == pytest.approx(80 * KMH)
    assert p.speed(p.duration) == 0.0 and p.duration == 230.0
    assert max(p.grade_rad) == pytest.approx(0.01) and p.grade(147.0) == pytest.approx(0.01)
    assert p.speed(147.0) == pytest.approx(80 * KMH)
    assert p.grade(0.0) == 0.0 and p.grade(p.duration) == 0.0
    acc = [p.acceleration(t) for t in np.arange(0, 230, 0.5)]
    assert min(acc) == pytest.approx(-0.5) and max(acc) == pytest.approx(40 * KMH / 32)


def test_a_written_profile_reads_back_the_same(tmp_path):
    p = builtin_drive()
    write_profile(tmp_path / 'b.csv', p)
    q = load_profile(tmp_path / 'b.csv')
    assert np.array_equal(p.time_s, q.time_s) and np.array_equal(p.speed_mps, q.speed_mps)
    assert np.array_equal(p.grade_rad, q.grade_rad)


# ---------------------------------------------------------------------------- settings, input
@pytest.mark.parametrize('kw, words', [({'kp': -1.0}, 'kp = -1.0 [1/(m/s)]'),
                                       ({'r_d': 0.0}, 'r_d = 0.0 [m]; expected > 0'),
                                       ({'hold_brake': 2.0}, 'hold_brake = 2.0'),
                                       ({'preview_s': math.inf}, 'preview_s = inf [s]')])
def test_a_bad_setting_is_refused(kw, words):
    with pytest.raises(DriverError, match=re.escape(words)):
        DriverSettings(**kw)


def test_bad_samples_are_refused():
    d = Driver(builtin_drive())
    with pytest.raises(DriverError, match='wheel speed nan'):
        d.step(0.0, math.nan)
    d.step(1.0, 0.0)
    with pytest.raises(DriverError, match='time went back from 1.0 s to 0.5 s'):
        d.step(0.5, 0.0)
    with pytest.raises(DriverError, match='expected a SpeedProfile'):
        Driver([(0, 0)])


# ---------------------------------------------------------------------------- the law
class PointMass:
    """The truck as a point mass: pedal·F_max forward, brake·B_max back, rolling + air drag."""

    def __init__(self, F_max=12000.0, B_max=40000.0, m=18895.0):
        self.v, self.F, self.B, self.m = 0.0, F_max, B_max, m

    def step(self, pedal, brake, grade=0.0, dt=DT):
        res = (0.01 * self.m * 9.81 + 0.75 * self.v ** 2) if self.v > 0 else 0.0
        F = pedal * self.F - brake * self.B - res - self.m * 9.81 * math.sin(grade)
        if self.v <= 0 and F < 0:
            F = 0.0   # brakes and resistance hold a truck at rest
        self.v = max(0.0, self.v + dt * F / self.m)


def _follow(profile, truck=None, settings=None, shifting=lambda t: False, grade=True):
    d, truck = Driver(profile, settings), truck or PointMass()
    rows = []
    for k in range(int(profile.duration / DT)):
        t = k * DT
        c = d.step(t, truck.v / d.settings.r_d, shifting(t))
        rows.append((t, c.pedal, c.brake, c.speed_ref, truck.v))
        truck.step(c.pedal, c.brake, c.grade if grade else 0.0)
    return d, np.array(rows)


def test_the_builtin_drive_is_followed_within_1_kmh_rms_on_a_point_mass():
    d, r = _follow(builtin_drive())
    err_kmh = (r[:, 3] - r[:, 4]) / KMH
    assert math.sqrt(np.mean(err_kmh ** 2)) < 1.0
    assert np.all((0 <= r[:, 1]) & (r[:, 1] <= 1)) and np.all((0 <= r[:, 2]) & (r[:, 2] <= 1))
    assert not np.any((r[:, 1] > 0) & (r[:, 2] > 0))          # never pedal and brake together
    assert r[-1, 4] == 0.0 and r[-1, 2] == d.settings.hold_brake   # at rest, held by the brake


def test_the_hill_needs_more_pedal_than_the_flat():
    _, r = _follow(builtin_drive())
    on_hill = r[(r[:, 0] > 140) & (r[:, 0] < 157), 1].mean()
    flat = r[(r[:, 0] > 170) & (r[:, 0] < 177), 1].mean()
    assert on_hill > flat + 0.1


def test_anti_windup_the_integral_does_not_grow_while_the_pedal_is_saturated():
    # a demand the truck meets only after a minute at full pedal: with the integral wound up over
    # that minute (about 500 m of error) the speed would overshoot by metres per second
    p = SpeedProfile(np.array([0.0, 1.0, 150.0]), np.array([0.0, 15.0, 15.0]), None)
    d, r = _follow(p, truck=PointMass(F_max=6000.0))
    assert np.all(r[(r[:, 0] > 2) & (r[:, 0] < 50), 1] == 1.0)
    assert 15.0 < r[:, 4].max() < 15.6
    assert 0 < d._i < 10.0     # what holds the resistance in the end, not the minute's error


def test_the_integral_is_held_while_the_gearbox_changes():
    p = SpeedProfile(np.array([0.0, 10.0]), np.array([1.0, 1.0]), None)
    d = Driver(p, DriverSettings(speed_filter_s=0.0))
    d.step(0.0, 0.0)
    d.step(0.5, 0.0, shifting=True)
    assert d._i == 0.0
    d.step(1.0, 0.0)
    assert d._i == pytest.approx(0.5)      # 1 m/s of error over the 0.5 s that was not a shift


def test_the_pedal_moves_no_faster_than_pedal_rate():
    _, r = _follow(builtin_drive(), settings=DriverSettings(pedal_rate=1.5))
    assert np.max(np.abs(np.diff(r[:, 1]))) <= 1.5 * DT + 1e-12
    assert np.max(np.abs(np.diff(r[:, 2]))) <= 1.5 * DT + 1e-12


def test_the_commands_are_the_same_twice_to_the_bit():
    a, b = _follow(builtin_drive())[1], _follow(builtin_drive())[1]
    assert np.array_equal(a, b)


# ---------------------------------------------------------------------------- the node, over DDS
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from nodetools import DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, NodeProcess, RosHarness, probe_node  # noqa: E402


def _stamped(msg, k):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
    return msg


def _t(k):
    sec, nsec = divmod(k * 10_000_000, 1_000_000_000)
    return sec + nsec * 1e-9


def test_driver_node_answers_each_sample_as_the_offline_driver_does_to_the_bit():
    # 8 s of the built-in drive's launch, the wheel lagging the profile; a gear change 6.0-6.5 s
    n = 800
    prof = builtin_drive()
    w = [max(0.0, prof.speed(_t(k)) - 0.3) / 0.5 for k in range(n)]
    gears = [(0, 2) if 600 <= k < 650 else (1 if k < 600 else 2, 1 if k < 600 else 2) for k in range(n)]
    offline = Driver(prof)
    expected = [offline.step(_t(k), w[k], gears[k][0] == 0 and gears[k][1] != 0) for k in range(n)]
    assert len({c.pedal for c in expected}) > 100
    node = NodeProcess('driver', params={'pair_inputs': True}).start()
    try:
        with RosHarness('driver_probe') as ros:
            got, pubs = probe_node(ros, {'/driver/pedal': Float64, '/brake/command': Float64,
                                         '/driver/speed_reference': Float64},
                                   {'/sensors/speeds': JointState, '/drivetrain/gearbox': JointState})
            pedal, brake, ref = got.values()
            p_speeds, p_gear = pubs.values()
            for k in range(n):
                # one sample per answer, as a lockstep simulator does (no burst for the queues)
                assert pedal.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(pedal), node.output[-2000:])
                p_gear.publish(_stamped(JointState(name=['gear', 'requested'],
                                                   position=[float(gears[k][0]), float(gears[k][1])]), k))
                p_speeds.publish(_stamped(JointState(name=['flywheel', 'wheel'], velocity=[0.0, w[k]]), k))
            assert pedal.wait_for(n, timeout=DISCOVERY_TIMEOUT_S), (len(pedal), node.output[-2000:])
            assert brake.wait_for(n, timeout=DISCOVERY_TIMEOUT_S) and ref.wait_for(n, timeout=DISCOVERY_TIMEOUT_S)
            assert pedal.snapshot() == [c.pedal for c in expected]
            assert brake.snapshot() == [c.brake for c in expected]
            assert ref.snapshot() == [c.speed_ref for c in expected]
    finally:
        assert node.stop() == 0, node.output[-2000:]


@pytest.mark.parametrize('params, words', [
    ({'profile': '/nonexistent/drive.csv'}, 'driver: error: [Errno 2] No such file or directory'),
    ({'kp': -1.0}, "driver: error: parameter 'kp': Invalid parameter value (-1.0)"),
    ('bad_csv', "driver: error: "),
])
def test_driver_bad_input_exits_2_in_one_line(tmp_path, params, words):
    if params == 'bad_csv':
        bad = _csv(tmp_path, 'time_s,speed_mps\n0,0\n1,-3\n')
        params, words = {'profile': str(bad)}, f'driver: error: speed profile in {bad}: speed_mps of row 2 is -3'
    node = NodeProcess('driver', params=params).start()
    assert node.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    assert node.output.strip().splitlines()[-1].startswith(words), node.output
