"""`truck-drivetrain simulate` writes the recording INTERFACE.md describes; read back with mcap and rclpy."""
import subprocess
import sys

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message
from geometry_msgs.msg import AccelStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from truck_drivetrain.run import Run
from truck_drivetrain.simulation import simulate

TYPES = {'/drivetrain/joint_states': ('sensor_msgs/msg/JointState', JointState),
         '/vehicle/acceleration': ('geometry_msgs/msg/AccelStamped', AccelStamped),
         '/engine/torque_applied': ('std_msgs/msg/Float64', Float64)}


@pytest.fixture(scope='module')
def paper_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('sim') / 'paper.mcap'
    res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', '--out', str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert str(out) in res.stdout
    return out


def read_all(path):
    with open(path, 'rb') as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        summary = reader.get_summary()
        msgs = {}
        for schema, channel, message in reader.iter_messages():
            msgs.setdefault(channel.topic, []).append((schema, channel, message))
    return header, summary, msgs


def test_header_schemas_and_channels_are_rosbag2s(paper_bag):
    header, summary, msgs = read_all(paper_bag)
    assert header.profile == 'ros2'
    assert set(msgs) == set(TYPES)
    for topic, (type_name, _) in TYPES.items():
        schema, channel, _ = msgs[topic][0]
        assert schema.name == type_name and schema.encoding == 'ros2msg'
        assert channel.message_encoding == 'cdr'
        qos = yaml.safe_load(channel.metadata['offered_qos_profiles'])
        assert isinstance(qos, list) and {'history', 'depth', 'reliability', 'durability', 'deadline',
                                          'lifespan', 'liveliness', 'liveliness_lease_duration',
                                          'avoid_ros_namespace_conventions'} <= set(qos[0])
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
    js_schema = msgs['/drivetrain/joint_states'][0][0].data.decode()
    assert js_schema.startswith('# This is a message that holds data') or 'Header header' in js_schema
    assert '\n' + '=' * 80 + '\nMSG: std_msgs/Header\n' in js_schema
    assert 'MSG: builtin_interfaces/Time' in js_schema
    assert summary.statistics.message_count == 3 * 4096


def test_counts_stamps_and_values_match_the_offline_model(paper_bag):
    _, _, msgs = read_all(paper_bag)
    ref = simulate(Run())
    stamps = ref.stamps_ns
    for topic, (_, cls) in TYPES.items():
        rows = msgs[topic]
        assert len(rows) == 4096
        log = np.array([m.log_time for _, _, m in rows])
        pub = np.array([m.publish_time for _, _, m in rows])
        np.testing.assert_array_equal(log, stamps)
        np.testing.assert_array_equal(pub, stamps)
    acc = [deserialize_message(m.data, AccelStamped) for _, _, m in msgs['/vehicle/acceleration']]
    np.testing.assert_array_equal([a.accel.linear.x for a in acc], ref.acceleration)
    assert {a.header.frame_id for a in acc} == {'base_link'}
    np.testing.assert_array_equal([a.header.stamp.sec * 10**9 + a.header.stamp.nanosec for a in acc], stamps)
    js = [deserialize_message(m.data, JointState) for _, _, m in msgs['/drivetrain/joint_states']]
    assert list(js[0].name) == ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']
    np.testing.assert_array_equal([j.position[5] for j in js], ref.wheel_angle)
    np.testing.assert_array_equal([list(j.velocity) for j in js], ref.velocities)
    tq = [deserialize_message(m.data, Float64).data for _, _, m in msgs['/engine/torque_applied']]
    np.testing.assert_array_equal(tq, ref.torque)


def test_series_recording_has_the_ten_joints(tmp_path):
    out = tmp_path / 'series.mcap'
    res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', '--model', 'series',
                          '--duration', '2', '--out', str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    _, _, msgs = read_all(out)
    js = deserialize_message(msgs['/drivetrain/joint_states'][0][2].data, JointState)
    assert list(js.name) == ['flywheel', 'gear3', 'gear4', 'gear5', 'gear6', 'gear7', 'gear8', 'gear9',
                             'gear10', 'wheel']
    assert len(msgs['/vehicle/acceleration']) == 200
