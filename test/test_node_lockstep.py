"""Lockstep mode: a controller closes the loop one publish period at a time, reproducibly."""
import numpy as np
from geometry_msgs.msg import AccelStamped
from mcap.reader import make_reader
from rosgraph_msgs.msg import Clock
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from nodetools import (DELIVERY_TIMEOUT_S, DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, RosHarness, SimulatorProcess,
                       lockstep_controller, stamp_ns, wait_for_match)

PERIOD_NS = 10_000_000
#: What a lockstep controller subscribes with: the node keeps the latest state
#: for late joiners (TRANSIENT_LOCAL, depth 1), so starting after the node is fine.
LATEST_STATE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)


def anti_jerk_torque(t_ns: int, a: float) -> float:
    """The test controller: the paper's pulse, minus a feedback on the acceleration (N·m)."""
    demand = 825.0 if 5e9 <= t_ns < 8e9 else 150.0
    return demand - 4.0e4 * a


def run_closed_loop(path, duration=10.0):
    """Start the node in lockstep, then a controller reacting to every acceleration it sees."""
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'duration': duration,
                                   'record_path': str(path)}).start()
    try:
        with RosHarness('anti_jerk_controller') as ctl:
            seen = lockstep_controller(
                ctl, lambda msg: anti_jerk_torque(stamp_ns(msg), msg.accel.linear.x), sim=sim)
            rc = sim.wait_exit(timeout=120)
            assert rc == 0, sim.output
            stamps = seen.snapshot()
    finally:
        sim.stop()
    return stamps, sim.output


def mcap_messages(path):
    """Every message of a recording in file order: (topic, log_time, publish_time, bytes)."""
    with open(path, 'rb') as f:
        return [(ch.topic, m.log_time, m.publish_time, m.data)
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def test_two_identical_closed_loop_runs_record_bit_identical_messages(tmp_path):
    runs = [run_closed_loop(tmp_path / f'run{k}.mcap') for k in (1, 2)]
    stamps, _ = runs[0]
    # the controller saw every state exactly once, t = 0 .. 9.99 s
    assert stamps == [k * PERIOD_NS for k in range(1000)]
    first, second = (mcap_messages(tmp_path / f'run{k}.mcap') for k in (1, 2))
    topics = {t for t, *_ in first}
    assert topics == {'/drivetrain/joint_states', '/vehicle/acceleration', '/engine/torque_applied',
                      '/engine/torque'}
    assert sum(t == '/engine/torque' for t, *_ in first) == 1000     # one command per period
    assert sum(t == '/vehicle/acceleration' for t, *_ in first) == 1000
    assert first == second
    # and the loop really was closed: the feedback shows in the applied torque
    applied = np.array([np.frombuffer(d[4:12], '<f8')[0] for t, _, _, d in first
                        if t == '/engine/torque_applied'])
    assert np.ptp(applied[500:800]) > 1.0 and np.all(np.abs(applied[500:800] - 825.0) < 100)


def test_step_service_advances_one_period_and_the_command_timeout_falls_back_to_M_emin(tmp_path):
    # no controller: the initial torque holds until command_timeout (simulation time) runs out
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'initial_torque': 400.0,
                                   'command_timeout': 0.05}).start()
    try:
        with RosHarness('stepper') as ros:
            # torque_applied first: DDS announces a participant's readers in order, on one
            # reliable stream, so the state at t = 0 arriving on the second proves the node
            # knows the first too (its volatile reader gets every tick from the first step on).
            tq = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, LATEST_STATE, keep=stamp_ns)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            assert acc.wait_for(1, timeout=DISCOVERY_TIMEOUT_S) and acc.snapshot() == [0]
            for k in range(1, 9):
                res = ros.call(Trigger, f'{sim.node_name}/step')
                assert res.success and res.message == f'advanced to t = {k * 0.01:.6f} s'
            assert acc.wait_for(9, timeout=DELIVERY_TIMEOUT_S)
            assert acc.snapshot() == [k * PERIOD_NS for k in range(9)]
            assert tq.wait_for(8, timeout=DELIVERY_TIMEOUT_S)
            # ticks at 0..50 ms keep 400 N·m; at 60 ms the 50 ms without a command have passed
            assert tq.snapshot() == [400.0] * 6 + [150.0] * 2
        assert sim.stop() == 0
    finally:
        sim.stop()
    assert sim.output.count('no command for 0.05 s (simulation time)') == 1


def test_a_use_sim_time_node_that_joins_between_two_ticks_still_learns_the_time():
    """rclpy's /clock reader is volatile: a node matched just after the last /clock went out
    would sit at t = 0 and never answer (a closed loop deadlocked, seen in test_hil). Waiting
    for a command, the simulator says the time again every 0.1 s."""
    sim = SimulatorProcess(params={'clock_mode': 'lockstep'}).start()
    try:
        with RosHarness('stepper') as ros:
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, LATEST_STATE, keep=stamp_ns)
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            # matched (the state at t = 0 came) before the steps: each of their states then comes too
            assert acc.wait_for(1, timeout=DISCOVERY_TIMEOUT_S) and acc.snapshot() == [0]
            for _ in range(3):
                assert ros.call(Trigger, f'{sim.node_name}/step').success
            assert acc.wait_for(4, timeout=DELIVERY_TIMEOUT_S) and acc.last() == 3 * PERIOD_NS
            with RosHarness('late_sim_time_node', use_sim_time=True) as late:
                # The events in turn, each given what discovery may take: rclpy's /clock
                # reader matched with the simulator's writer, then the time received.
                reader = [sub for sub in late.node.subscriptions if sub.msg_type is Clock]
                assert len(reader) == 1, 'use_sim_time: rclpy subscribes to /clock'
                wait_for_match(reader[0], 1)
                clock = late.node.get_clock()
                assert late.wait_until(lambda: clock.now().nanoseconds == 3 * PERIOD_NS, DISCOVERY_TIMEOUT_S), \
                    clock.now().nanoseconds
        assert sim.stop() == 0
    finally:
        sim.stop()
