"""The bag_player node over real DDS: pace, rate, loop, /clock, bad input, and a replayed drive.

The pace is checked on a /clock this test drives, not on the wall clock: every
command must have been published once the player's clock had reached its
time and never before, whatever the machine's load. "Before" is exact: the
DDS source timestamp of each command (the player's system clock at publish)
is compared with the system time at which this test sent each /clock value.
How closely the wall-clock pace is kept is bench/bench_latency.py's to say.
"""
import bisect
import time

import numpy as np
from geometry_msgs.msg import AccelStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from nodetools import Collector, NodeProcess, RosHarness, SimulatorProcess
from truck_drivetrain.manoeuvres import paper
from truck_drivetrain.recording import BagReader, Recorder

PERIOD_NS = 10_000_000
T0_NS = 10_000_000_000       # the first /clock: playback starts there
DISCOVERY_S = 20.0
STARTUP_S = 180.0   # a node's process starting on a loaded machine (a changed source recompiles its loops)


def command_bag(path, n=200, period_ns=PERIOD_NS, first=150.0):
    """A bag of n torque commands first, first+1, ... period_ns apart (and no throttle)."""
    with Recorder(path, ['flywheel', 'wheel']) as rec:
        for k in range(n):
            rec.write_command('engine/torque', k * period_ns, first + k)
    return path


def player(bag, **params):
    return NodeProcess('bag_player', params={'bag_path': str(bag), 'subscriber_timeout': DISCOVERY_S,
                                             **params})


def started(pl: NodeProcess) -> NodeProcess:
    """The player once it has built its node (its publishers and /clock subscription): its
    'replaying' line. Discovery is waited for after that, 20 s."""
    RosHarness.wait_until(lambda: 'replaying ' in pl.output or not pl.alive(), STARTUP_S, 0.05)
    assert 'replaying ' in pl.output, pl.output[-3000:]
    return pl


def subscribe_commands(ros) -> Collector:
    """/engine/torque as (value, DDS source timestamp in system-clock ns)."""
    got = Collector()
    ros.node.create_subscription(Float64, '/engine/torque',
                                 lambda m, info: got((m.data, int(info['source_timestamp']))), 1000)
    return got


class ClockDriver:
    """The /clock the player follows, each value remembered with the system time it was sent at.

    rclpy's /clock subscription is best effort (depth 1): a value can be
    lost, so :meth:`wait_for` sends the current one again while it waits
    (the same time again changes nothing).
    """

    def __init__(self, ros):
        self.pub = ros.publisher('/clock', Clock, QoSProfile(depth=10))
        self.sent_wall, self.sent_ns = [], []
        self._msg = None

    def set(self, t_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
        self._msg = msg
        # noted before it goes out: whatever the player does on it comes after this instant
        self.sent_wall.append(time.time_ns())
        self.sent_ns.append(int(t_ns))
        self.pub.publish(msg)

    def wait_for(self, got: Collector, count: int, timeout: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout
        while not got.wait_for(count, timeout=0.05):
            if time.monotonic() > deadline:
                return False
            self.pub.publish(self._msg)
        return True

    def time_at(self, wall_ns: int) -> int:
        """The latest /clock value sent before system time ``wall_ns`` (0: none yet)."""
        i = bisect.bisect_left(self.sent_wall, wall_ns)
        return self.sent_ns[i - 1] if i else 0


def assert_never_early(got: Collector, clock: ClockDriver, due_ns) -> None:
    """Command k was published when /clock had reached due_ns[k] (not before)."""
    early = [(k, due, clock.time_at(src)) for k, ((_, src), due) in enumerate(zip(got.snapshot(), due_ns))
             if clock.time_at(src) < due]
    assert not early, f'published before their time (k, due ns, /clock then): {early[:5]}'


def test_replays_every_command_in_order_at_the_recorded_pace_times_rate(tmp_path):
    bag = command_bag(tmp_path / 'cmds.mcap')
    rate = 2.0
    # 10 ms recorded, played twice as fast: command k is due 5 ms x k after the start
    due = [T0_NS + int(k * PERIOD_NS / rate) for k in range(200)]
    with RosHarness('probe_pace') as ros:
        got = subscribe_commands(ros)
        clock = ClockDriver(ros)
        with player(bag, rate=rate, use_sim_time=True) as pl:
            started(pl)
            ros.wait_for_subscribers(clock.pub, timeout=DISCOVERY_S)
            clock.set(T0_NS)
            assert clock.wait_for(got, 1), f'nothing at the first /clock; {pl.output[-2000:]}'
            # each /clock half-way between two commands releases exactly the next one
            for k in range(200):
                clock.set(due[k] + int(PERIOD_NS / rate / 2))
                assert clock.wait_for(got, k + 1), f'{len(got)} of {k + 1} commands; {pl.output[-2000:]}'
            assert pl.wait_exit(30) == 0, pl.output
    assert [v for v, _ in got.snapshot()] == [150.0 + k for k in range(200)]
    assert_never_early(got, clock, due)


def test_on_the_wall_clock_it_plays_everything_in_order_and_nothing_ahead_of_its_time(tmp_path):
    bag = command_bag(tmp_path / 'cmds.mcap')
    with RosHarness('probe_wall') as ros:
        got = subscribe_commands(ros)
        t_start = time.time_ns()   # before the player's process: its playback starts later
        with player(bag, rate=2.0) as pl:
            assert pl.wait_exit(STARTUP_S + DISCOVERY_S + 10) == 0, pl.output
        assert got.wait_for(200, timeout=DISCOVERY_S), f'{len(got)} of 200; {pl.output[-2000:]}'
    values, src = zip(*got.snapshot())
    assert list(values) == [150.0 + k for k in range(200)]
    # command k is due 5 ms x k after a start later than t_start: a loaded machine can only delay it
    src = np.array(src, dtype=np.int64)
    assert np.all(src - t_start >= np.arange(200) * PERIOD_NS // 2)
    assert np.all(np.diff(src) >= 0)


def test_loop_starts_over_with_the_recorded_interval(tmp_path):
    bag = command_bag(tmp_path / 'short.mcap', n=20)
    # the loop continues after the last command (190 ms) with the recorded interval: command k of
    # the stream (k % 20 of the bag) is due at k x 10 ms, across the restarts too
    n = 60
    due = [T0_NS + k * PERIOD_NS for k in range(n)]
    with RosHarness('probe_loop') as ros:
        got = subscribe_commands(ros)
        clock = ClockDriver(ros)
        with player(bag, loop=True, use_sim_time=True) as pl:
            started(pl)
            ros.wait_for_subscribers(clock.pub, timeout=DISCOVERY_S)
            clock.set(T0_NS)
            assert clock.wait_for(got, 1), f'nothing at the first /clock; {pl.output[-2000:]}'
            for k in range(n):
                clock.set(due[k] + PERIOD_NS // 2)
                assert clock.wait_for(got, k + 1), f'{len(got)} of {k + 1} commands; {pl.output[-2000:]}'
            assert pl.alive()
            assert pl.stop() == 0, pl.output
    assert [v for v, _ in got.snapshot()[:n]] == [150.0 + (k % 20) for k in range(n)]
    assert_never_early(got, clock, due)


def test_with_use_sim_time_it_follows_clock_and_waits_while_clock_stands_still(tmp_path):
    bag = command_bag(tmp_path / 'clocked.mcap')          # commands at 0.00 .. 1.99 s
    due = [T0_NS + k * PERIOD_NS for k in range(200)]
    with RosHarness('probe_clock') as ros:
        got = subscribe_commands(ros)
        clock = ClockDriver(ros)
        with player(bag, use_sim_time=True) as pl:
            started(pl)
            ros.wait_for_subscribers(clock.pub, timeout=DISCOVERY_S)
            # Before any /clock nothing is played. (Waits for what must not happen: a correct
            # player cannot fail them, however loaded the machine; a wrong one has the time to.)
            assert not got.wait_for(1, timeout=0.5), 'played before the first /clock'
            # Playback starts at the first /clock (t = 10 s): the first command is due at once.
            clock.set(T0_NS)
            assert clock.wait_for(got, 1), pl.output[-2000:]
            assert not got.wait_for(2, timeout=0.5), 'the clock stands still, so must the replay'
            clock.set(T0_NS + 500_000_000)                 # commands recorded at 0.00 .. 0.50 s
            assert clock.wait_for(got, 51), f'{len(got)}; {pl.output[-2000:]}'
            assert not got.wait_for(52, timeout=0.3), 'played ahead of /clock'
            clock.set(100 * 1_000_000_000)
            assert clock.wait_for(got, 200), f'{len(got)}; {pl.output[-3000:]}'
            assert pl.wait_exit(30) == 0, pl.output
    assert [v for v, _ in got.snapshot()] == [150.0 + k for k in range(200)]
    assert_never_early(got, clock, due)


def test_a_missing_bag_or_topic_is_one_line_and_exit_code_2(tmp_path):
    with player(tmp_path / 'nope.mcap') as pl:
        assert pl.wait_exit(STARTUP_S) == 2
    assert 'not found' in pl.output and 'Traceback' not in pl.output
    bag = command_bag(tmp_path / 'cmds.mcap', n=5)
    with player(bag, topics=['/vehicle/acceleration']) as pl:
        assert pl.wait_exit(STARTUP_S) == 2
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
        assert acc.wait_for(1, timeout=DISCOVERY_S, where=lambda s, k=k: s == k * PERIOD_NS), \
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
            sim.wait_ready(ros, timeout=STARTUP_S)
            ros.wait_for_subscribers(pub, timeout=DISCOVERY_S)
            _drive_lockstep(ros, sim, pub, values)
            assert sim.wait_exit(30) == 0, sim.output[-2000:]
        # the simulator first: the player starts on its command subscription (20 s for discovery)
        with SimulatorProcess(params={**sim_params, 'record_path': str(second)}) as sim:
            sim.wait_ready(ros, timeout=STARTUP_S)
            with player(first, rate=4.0) as pl:
                assert pl.wait_exit(STARTUP_S + 60) == 0, pl.output[-2000:]
            assert sim.wait_exit(30) == 0, sim.output[-2000:]
    with BagReader(first) as a, BagReader(second) as b:
        acc_a, acc_b = a.read_signal('/vehicle/acceleration'), b.read_signal('/vehicle/acceleration')
        tq_a, tq_b = a.read_signal('/engine/torque_applied'), b.read_signal('/engine/torque_applied')
    assert len(acc_a) == len(acc_b) == n
    np.testing.assert_array_equal(tq_b.values, tq_a.values)
    np.testing.assert_array_equal(acc_b.t_ns, acc_a.t_ns)
    np.testing.assert_array_equal(acc_b.values, acc_a.values)
    assert np.ptp(acc_a.values) > 1e-4, 'the drive must excite the drivetrain'
