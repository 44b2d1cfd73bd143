"""QoS overrides on the simulator node (qos_overrides.<topic>.<publisher|subscription>.<policy>).

Over real DDS: a best-effort command publisher does not match the default
(reliable) command subscription, so its commands are ignored; with the
override ``qos_overrides./engine/torque.subscription.reliability:=best_effort``
it matches and its commands take effect. A publisher override changes what
the state topic offers, what the graph reports and what the recording says.
"""
import time

import yaml
from geometry_msgs.msg import AccelStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from nodetools import DELIVERY_TIMEOUT_S, RosHarness, SimulatorProcess
from truck_drivetrain.recording import BagReader

BEST_EFFORT = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
TORQUE = 825.0   # N·m, inside the default limits, far from M_emin


def _drive_best_effort(ros, sim, applied, seconds):
    """Publish TORQUE best effort on /engine/torque every 20 ms for ``seconds`` (or until applied)."""
    pub = ros.publisher('/engine/torque', Float64, qos=BEST_EFFORT)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        pub.publish(Float64(data=TORQUE))
        if applied.wait_for(1, timeout=0.02, where=lambda v: v == TORQUE):
            break
    return pub


def test_best_effort_command_is_ignored_without_the_override():
    with SimulatorProcess(params={'clock_mode': 'realtime'}) as sim, RosHarness('qos_none') as ros:
        applied = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
        sim.wait_ready(ros)
        assert applied.wait_for(5, timeout=DELIVERY_TIMEOUT_S), sim.output
        pub = _drive_best_effort(ros, sim, applied, 3.0)
        # A reliable subscription never matches a best-effort writer: nothing reached the node.
        assert pub.get_subscription_count() == 0
        assert TORQUE not in applied.snapshot()
        info = ros.node.get_subscriptions_info_by_topic('/engine/torque')
        assert [i.qos_profile.reliability for i in info] == [ReliabilityPolicy.RELIABLE]
        assert sim.stop() == 0, sim.output


def test_best_effort_command_takes_effect_with_the_override():
    params = {'clock_mode': 'realtime',
              'qos_overrides./engine/torque.subscription.reliability': 'best_effort'}
    with SimulatorProcess(params=params) as sim, RosHarness('qos_be') as ros:
        applied = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
        sim.wait_ready(ros)
        pub = ros.publisher('/engine/torque', Float64, qos=BEST_EFFORT)
        ros.wait_for_subscribers(pub)
        _drive_best_effort(ros, sim, applied, 10.0)
        assert TORQUE in applied.snapshot(), sim.output
        # the override is a read-only parameter of the node, as in rclcpp
        got = ros.get_parameters(sim.node_name, ['qos_overrides./engine/torque.subscription.reliability',
                                                 'qos_overrides./engine/throttle.subscription.reliability'])
        assert got == {'qos_overrides./engine/torque.subscription.reliability': 'best_effort',
                       'qos_overrides./engine/throttle.subscription.reliability': 'reliable'}
        info = ros.node.get_subscriptions_info_by_topic('/engine/torque')
        assert [i.qos_profile.reliability for i in info] == [ReliabilityPolicy.BEST_EFFORT]
        assert sim.stop() == 0, sim.output


def test_publisher_override_is_offered_and_recorded(tmp_path):
    path = tmp_path / 'qos.mcap'
    params = {'clock_mode': 'realtime', 'record_path': str(path),
              'qos_overrides./vehicle/acceleration.publisher.reliability': 'best_effort',
              'qos_overrides./vehicle/acceleration.publisher.depth': 3,
              'qos_overrides./drivetrain/joint_states.publisher.reliability': 'best_effort',
              'qos_overrides./drivetrain/joint_states.publisher.depth': 3,
              'qos_overrides./engine/torque_applied.publisher.reliability': 'best_effort',
              'qos_overrides./engine/torque_applied.publisher.depth': 3}
    with SimulatorProcess(params=params) as sim, RosHarness('qos_pub') as ros:
        reliable = ros.subscribe('/vehicle/acceleration', AccelStamped, qos=QoSProfile(depth=10))
        best_effort = ros.subscribe('/vehicle/acceleration', AccelStamped, qos=BEST_EFFORT)
        sim.wait_ready(ros)
        assert best_effort.wait_for(20, timeout=DELIVERY_TIMEOUT_S), sim.output
        time.sleep(0.5)
        assert len(reliable) == 0   # a reliable reader does not match a best-effort writer
        info = ros.node.get_publishers_info_by_topic('/vehicle/acceleration')
        # (discovery carries the reliability, not the writer's history depth)
        assert [i.qos_profile.reliability for i in info] == [ReliabilityPolicy.BEST_EFFORT]
        assert sim.stop() == 0, sim.output
    with BagReader(path) as bag:
        for topic in ('/vehicle/acceleration', '/drivetrain/joint_states', '/engine/torque_applied'):
            (profile,) = yaml.safe_load(bag.topics[topic].offered_qos_profiles)
            assert (profile['reliability'], profile['depth'], profile['history'], profile['durability']) \
                == ('best_effort', 3, 'keep_last', 'volatile'), topic
