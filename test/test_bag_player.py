"""The bag_player node over real DDS: pace, rate, loop, /clock, bad input, and a replayed drive."""
import time

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from nodetools import NodeProcess, RosHarness, SimulatorProcess
from truck_drivetrain.manoeuvres import paper
from truck_drivetrain.recording import BagReader, Recorder

PERIOD_NS = 10_000_000


def command_bag(path, n=200, period_ns=PERIOD_NS, first=150.0):
    """A bag of n torque commands first, first+1, ... period_ns apart (and no throttle)."""
    with Recorder(path, ['flywheel', 'wheel']) as rec:
        for k in range(n):
            rec.write_command('engine/torque', k * period_ns, first + k)
    return path


def player(bag, **params):
    return NodeProcess('bag_player', params={'bag_path': str(bag), **params})


def test_replays_every_command_in_order_at_the_recorded_pace_times_rate(tmp_path):
    bag = command_bag(tmp_path / 'cmds.mcap')
    with RosHarness('probe_pace') as ros:
        got = ros.subscribe('/engine/torque', Float64, 1000, keep=lambda m: m.data)
        with player(bag, rate=2.0) as pl:
            assert pl.wait_exit(30) == 0, pl.output
        assert got.wait_for(200, timeout=5), f'{len(got)} of 200 messages; {pl.output[-2000:]}'
        values, times = got.snapshot(), np.array(got.times())
    assert values == [150.0 + k for k in range(200)]
    dt_ms = np.diff(times) / 1e6
    # 10 ms recorded, played twice as fast: 5 ms apart, 199 intervals ≈ 0.995 s.
    assert np.median(dt_ms) == pytest.approx(5.0, abs=0.5)
    assert (times[-1] - times[0]) / 1e9 == pytest.approx(0.995, abs=0.15)


def test_loop_starts_over_with_the_recorded_interval(tmp_path):
    bag = command_bag(tmp_path / 'short.mcap', n=20)
    with RosHarness('probe_loop') as ros:
        got = ros.subscribe('/engine/torque', Float64, 1000, keep=lambda m: m.data)
        with player(bag, loop=True, rate=1.0) as pl:
            assert got.wait_for(55, timeout=20), pl.output[-2000:]
            assert pl.alive()
            assert pl.stop() == 0, pl.output
        values, times = got.snapshot(), np.array(got.times())
    assert values[:55] == [150.0 + (k % 20) for k in range(55)]
    # The jump from the last command back to the first is one recorded interval, like the others.
    boundary = (times[20] - times[19]) / 1e6
    assert boundary == pytest.approx(10.0, abs=4.0)


def test_with_use_sim_time_it_follows_clock_and_waits_while_clock_stands_still(tmp_path):
    bag = command_bag(tmp_path / 'clocked.mcap')          # commands at 0.00 .. 1.99 s
    qos_clock = QoSProfile(depth=10)
    with RosHarness('probe_clock') as ros:
        got = ros.subscribe('/engine/torque', Float64, 1000, keep=lambda m: m.data)
        clock = ros.publisher('/clock', Clock, qos_clock)

        def tick(seconds):
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = int(seconds), int(round((seconds % 1) * 1e9))
            clock.publish(msg)

        with player(bag, use_sim_time=True) as pl:
            ros.wait_for_subscribers(clock)
            ros.wait_until(lambda: pl.alive() and ros.node.count_subscribers('/engine/torque') >= 1, 10)
            # Before any /clock nothing is played.
            time.sleep(1.0)
            assert len(got) == 0
            # Playback starts at the first /clock (t = 10 s): the first command is due at once.
            for _ in range(3):
                tick(10.0)
                time.sleep(0.1)
            assert got.wait_for(1, timeout=5), pl.output[-2000:]
            time.sleep(0.5)
            assert len(got) == 1, 'the clock stands still, so must the replay'
            tick(10.5)                                     # commands recorded at 0.00 .. 0.50 s
            assert got.wait_for(51, timeout=5), f'{len(got)}; {pl.output[-2000:]}'
            time.sleep(0.3)
            assert len(got) == 51
            tick(100.0)
            assert got.wait_for(200, timeout=5), f"{len(got)}; {pl.output[-3000:]}"
            assert pl.wait_exit(10) == 0, pl.output
    assert got.snapshot() == [150.0 + k for k in range(200)]


def test_a_missing_bag_or_topic_is_one_line_and_exit_code_2(tmp_path):
    with player(tmp_path / 'nope.mcap') as pl:
        assert pl.wait_exit(20) == 2
    assert 'not found' in pl.output and 'Traceback' not in pl.output
    bag = command_bag(tmp_path / 'cmds.mcap', n=5)
    with player(bag, topics=['/vehicle/acceleration']) as pl:
        assert pl.wait_exit(20) == 2
    out = pl.output
    assert 'Traceback' not in out
    assert '/vehicle/acceleration' in out and '/engine/torque (std_msgs/msg/Float64, 5)' in out


def _drive_lockstep(ros, sim, torque_pub, values):
    """Drive a lockstep simulator like a controller: wait for state k, send command k."""
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    acc = ros.subscribe(sim.topic('vehicle/acceleration'), AccelStamped, qos,
                        keep=lambda m: m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec)
    for k, v in enumerate(values):
        assert acc.wait_for(1, timeout=10, where=lambda s, k=k: s == k * PERIOD_NS), \
            f'no state for step {k}; {sim.output[-2000:]}'
        torque_pub.publish(Float64(data=float(v)))


def test_bag_player_into_a_running_simulator_reproduces_a_recorded_runs_acceleration(tmp_path):
    """Record a lockstep drive (the paper pulse, compressed), replay its commands into a fresh
    simulator, and get the same acceleration to the last bit."""
    n = 800
    values = paper(t_on=2.0, t_off=5.0)(np.arange(n) * 0.01 + 1e-9)
    first, second = tmp_path / 'drive.mcap', tmp_path / 'replayed.mcap'
    sim_params = {'clock_mode': 'lockstep', 'duration': n * 0.01}
    with RosHarness('probe_replay') as ros:
        pub = ros.publisher('/engine/torque', Float64, 1000)
        with SimulatorProcess(params={**sim_params, 'record_path': str(first)}) as sim:
            sim.wait_ready(ros)
            ros.wait_for_subscribers(pub)
            _drive_lockstep(ros, sim, pub, values)
            assert sim.wait_exit(30) == 0, sim.output[-2000:]
    with SimulatorProcess(params={**sim_params, 'record_path': str(second)}) as sim, \
            player(first, rate=4.0) as pl:
        assert pl.wait_exit(60) == 0, pl.output[-2000:]
        assert sim.wait_exit(30) == 0, sim.output[-2000:]
    with BagReader(first) as a, BagReader(second) as b:
        acc_a, acc_b = a.read_signal('/vehicle/acceleration'), b.read_signal('/vehicle/acceleration')
        tq_a, tq_b = a.read_signal('/engine/torque_applied'), b.read_signal('/engine/torque_applied')
    assert len(acc_a) == len(acc_b) == n
    np.testing.assert_array_equal(tq_b.values, tq_a.values)
    np.testing.assert_array_equal(acc_b.t_ns, acc_a.t_ns)
    np.testing.assert_array_equal(acc_b.values, acc_a.values)
    assert np.ptp(acc_a.values) > 1e-4, 'the drive must excite the drivetrain'
