"""A remapped simulator records its topics under the names it really publishes and listens on."""
from std_msgs.msg import Float64

from nodetools import RosHarness, SimulatorProcess, wait_for_match
from truck_drivetrain.recording import BagReader


def test_remapped_topics_are_recorded_where_they_are_published(tmp_path):
    path = tmp_path / 'remapped.mcap'
    remaps = {'vehicle/acceleration': '/truck/accel', 'engine/torque': '/ecu/torque_cmd'}
    with RosHarness('remap_probe') as ros:
        pub = ros.publisher('/ecu/torque_cmd', Float64, 10)
        applied = ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
        # open-ended: it runs until the command is seen applied (events, not a 3 s window that a
        # slow start and discovery can use up), then a signal ends it with a complete file
        with SimulatorProcess(params={'clock_mode': 'realtime', 'record_path': str(path)},
                              remaps=remaps) as sim:
            sim.wait_ready(ros, timeout=180)
            wait_for_match(pub)
            pub.publish(Float64(data=825.0))
            assert ros.wait_until(lambda: 825.0 in applied.snapshot(), timeout=20), sim.output[-3000:]
            assert sim.stop() == 0, sim.output[-3000:]
    with BagReader(path) as bag:
        topics = set(bag.topics)
        assert {'/truck/accel', '/ecu/torque_cmd', '/drivetrain/joint_states',
                '/engine/torque_applied'} <= topics, topics
        assert '/vehicle/acceleration' not in topics and '/engine/torque' not in topics
        assert bag.read_signal('/ecu/torque_cmd').values.tolist() == [825.0]
        assert bag.read_signal('/engine/torque_applied').values.max() == 825.0
