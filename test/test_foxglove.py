"""The Foxglove WebSocket server inside the simulator and the bag player, with a real client.

The client here speaks the Foxglove WebSocket protocol itself (``websockets``,
subprotocol ``foxglove.sdk.v1``): it reads ``serverInfo`` and ``advertise``,
subscribes to /vehicle/acceleration, and decodes the binary message-data
frames (opcode 1, subscription id u32, log time u64, payload) and their CDR
payload with rclpy.serialization.deserialize_message. The values must be the
ones the node published over DDS and recorded.
"""
import time

import pytest
from geometry_msgs.msg import AccelStamped
from mcap.reader import make_reader
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64

from foxglove_client import FoxgloveClient, free_port
from nodetools import NodeProcess, RosHarness, SimulatorProcess, stamp_ns
from truck_drivetrain.msgdefs import full_definition
from truck_drivetrain.recording import BagReader

pytest.importorskip('websockets')

def _decode_accel(payload: bytes) -> tuple[int, float]:
    msg = deserialize_message(payload, AccelStamped)
    return stamp_ns(msg), msg.accel.linear.x


def test_simulator_serves_the_published_acceleration_live(tmp_path):
    port = free_port()
    path = tmp_path / 'live.mcap'
    params = {'clock_mode': 'realtime', 'foxglove_port': port, 'record_path': str(path)}
    with SimulatorProcess(params=params) as sim, RosHarness('fox_probe') as ros:
        dds = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=lambda m: (stamp_ns(m), m.accel.linear.x),
                            qos=QoSProfile(depth=1000))
        torque = ros.publisher('/engine/torque', Float64)
        sim.wait_ready(ros)
        with FoxgloveClient(f'ws://127.0.0.1:{port}', ['/vehicle/acceleration', '/engine/torque_applied']) as fox:
            ros.wait_for_subscribers(torque)
            torque.publish(Float64(data=600.0))   # a tip-in: the acceleration moves
            time.sleep(2.0)
        assert sim.stop() == 0, sim.output
        assert f'Foxglove WebSocket server at ws://127.0.0.1:{port}' in sim.output
    assert fox.error is None, fox.error
    # the advertised channels: cdr with the recording's ros2msg schemas, for every state topic
    ch = fox.channels['/vehicle/acceleration']
    assert (ch['encoding'], ch['schemaEncoding'], ch['schemaName']) == \
        ('cdr', 'ros2msg', 'geometry_msgs/msg/AccelStamped')
    assert {'/drivetrain/joint_states', '/engine/torque_applied', '/diagnostics'} <= set(fox.channels)
    with open(path, 'rb') as f:
        schemas = {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}
    assert ch['schema'] == schemas['geometry_msgs/msg/AccelStamped'] == \
        full_definition('geometry_msgs/msg/AccelStamped')
    # the frames decode to the values published over DDS (the same CDR bytes) and recorded
    live = [(_decode_accel(p), t) for t, p in fox.messages['/vehicle/acceleration']]
    assert len(live) >= 100
    assert all(stamp == log_time for (stamp, _), log_time in live)   # log time = the stamp
    over_dds = dict(dds.snapshot())
    both = [(s, v) for (s, v), _ in live if s in over_dds]
    assert len(both) >= 100 and all(over_dds[s] == v for s, v in both)
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    recorded = dict(zip(a.t_ns.tolist(), a.values.tolist()))
    assert all(recorded[s] == v for (s, v), _ in live)
    assert len({v for (_, v), _ in live}) > 50   # the tip-in was seen moving, not only the rest state
    applied = [deserialize_message(p, Float64).data for _, p in fox.messages['/engine/torque_applied']]
    assert 600.0 in applied


def test_bag_player_serves_a_recording_being_replayed(tmp_path):
    # a short recording to replay
    path = tmp_path / 'replay.mcap'
    sim = SimulatorProcess(params={'clock_mode': 'fast', 'duration': 1.0, 'record_path': str(path)}).start()
    assert sim.wait_exit(60) == 0, sim.output
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    recorded = list(zip(a.t_ns.tolist(), a.values.tolist()))

    port = free_port()
    params = {'bag_path': str(path), 'topics': ['/vehicle/acceleration'], 'rate': 5.0,
              'foxglove_port': port, 'wait_for_subscribers': True, 'subscriber_timeout': 30.0}
    with NodeProcess('bag_player', params=params) as player:
        with FoxgloveClient(f'ws://127.0.0.1:{port}', ['/vehicle/acceleration']) as fox:
            with RosHarness('fox_replay') as ros:
                # the DDS subscriber starts the playback (wait_for_subscribers)
                ros.subscribe('/vehicle/acceleration', AccelStamped, qos=QoSProfile(depth=1000))
                assert player.wait_exit(60) == 0, player.output
    assert fox.error is None, fox.error
    assert fox.closed_by_server   # the player stopped its server on exit
    assert fox.channels['/vehicle/acceleration']['schema'] == full_definition('geometry_msgs/msg/AccelStamped')
    live = [_decode_accel(p) for _, p in fox.messages['/vehicle/acceleration']]
    assert live == recorded
