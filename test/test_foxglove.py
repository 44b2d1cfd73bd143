"""The Foxglove WebSocket server inside the simulator and the bag player, with a real client.

The client here speaks the Foxglove WebSocket protocol itself (``websockets``,
subprotocol ``foxglove.sdk.v1``): it reads ``serverInfo`` and ``advertise``,
subscribes to /vehicle/acceleration, and decodes the binary message-data
frames (opcode 1, subscription id u32, log time u64, payload) and their CDR
payload with rclpy.serialization.deserialize_message. The values must be the
ones the node published over DDS and recorded.
"""
import struct

import pytest
from geometry_msgs.msg import AccelStamped
from mcap.reader import make_reader
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64

# The client is written on websockets (the [test] extra); foxglove-sdk, the server, is a
# dependency of the package itself, so its absence is a failure, not a skip.
pytest.importorskip('websockets', reason='the Foxglove protocol client needs websockets (pip install .[test])')
from foxglove_client import FoxgloveClient, free_port  # noqa: E402
from nodetools import NodeProcess, RosHarness, SimulatorProcess, stamp_ns  # noqa: E402
from truck_drivetrain.msgdefs import full_definition  # noqa: E402
from truck_drivetrain.recording import BagReader, Recorder  # noqa: E402

DISCOVERY_S = 20.0
STARTUP_S = 180.0   # a node's process starting on a loaded machine (a changed source recompiles its loops)


def started(node: NodeProcess, line: str) -> NodeProcess:
    """The node once its log has ``line`` (it is built, its Foxglove server listening)."""
    RosHarness.wait_until(lambda: line in node.output or not node.alive(), STARTUP_S, 0.05)
    assert line in node.output, node.output[-3000:]
    return node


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
        sim.wait_ready(ros, timeout=STARTUP_S)
        with FoxgloveClient(f'ws://127.0.0.1:{port}', ['/vehicle/acceleration', '/engine/torque_applied']) as fox:
            ros.wait_for_subscribers(torque, timeout=DISCOVERY_S)
            torque.publish(Float64(data=600.0))   # a tip-in: the acceleration moves
            # until the tip-in has been served and the acceleration seen moving, 100 messages on
            applied = lambda m: deserialize_message(m[1], Float64).data == 600.0  # noqa: E731
            assert fox.wait_for('/engine/torque_applied', where=applied), (fox.error, sim.output[-2000:])
            n_tip = len(fox.messages['/vehicle/acceleration'])
            assert fox.wait_for('/vehicle/acceleration', n_tip + 100), (fox.error, sim.output[-2000:])
            # and 100 of the same messages over DDS (the probe's match may come later or sooner)
            def seen_both():
                served = {_decode_accel(p)[0] for _, p in list(fox.messages['/vehicle/acceleration'])}
                return len(served & {s for s, _ in dds.snapshot()}) >= 100
            assert ros.wait_until(seen_both, DISCOVERY_S, 0.05), (len(dds), sim.output[-2000:])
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
    stamps = [s for (s, _), _ in live]
    assert stamps == sorted(set(stamps))                             # in order, each once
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
    assert sim.wait_exit(STARTUP_S + 60) == 0, sim.output
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    recorded = list(zip(a.t_ns.tolist(), a.values.tolist()))

    port = free_port()
    params = {'bag_path': str(path), 'topics': ['/vehicle/acceleration'], 'rate': 5.0,
              'foxglove_port': port, 'wait_for_subscribers': True, 'subscriber_timeout': 30.0}
    with NodeProcess('bag_player', params=params) as player:
        started(player, 'Foxglove WebSocket server at')
        with FoxgloveClient(f'ws://127.0.0.1:{port}', ['/vehicle/acceleration']) as fox:
            with RosHarness('fox_replay') as ros:
                # the DDS subscriber starts the playback (wait_for_subscribers); the Foxglove
                # client's subscription is in effect by then (FoxgloveClient waits for that)
                ros.subscribe('/vehicle/acceleration', AccelStamped, qos=QoSProfile(depth=1000))
                assert player.wait_exit(60) == 0, player.output
    assert fox.error is None, fox.error
    assert fox.closed_by_server   # the player stopped its server on exit
    assert fox.channels['/vehicle/acceleration']['schema'] == full_definition('geometry_msgs/msg/AccelStamped')
    live = [_decode_accel(p) for _, p in fox.messages['/vehicle/acceleration']]
    assert live == recorded
    # the log time of each message is the recorded one (the stamp, in the simulator's recordings)
    assert [t for t, _ in fox.messages['/vehicle/acceleration']] == [s for s, _ in recorded]


def test_bag_player_loop_serves_the_recorded_intervals_across_the_restarts(tmp_path):
    """Looped, the log times go on from the last recorded one by the recorded interval:
    message k of the stream at k x 10 ms exactly, whatever the pace on the wall clock."""
    path = tmp_path / 'short.mcap'
    with Recorder(path, ['flywheel', 'wheel']) as rec:
        for k in range(20):
            rec.write_command('engine/torque', k * 10_000_000, 150.0 + k)
    port = free_port()
    params = {'bag_path': str(path), 'loop': True, 'rate': 4.0, 'foxglove_port': port,
              'subscriber_timeout': DISCOVERY_S}
    n = 45
    with NodeProcess('bag_player', params=params) as player:
        started(player, 'Foxglove WebSocket server at')
        with FoxgloveClient(f'ws://127.0.0.1:{port}', ['/engine/torque']) as fox:
            with RosHarness('fox_loop') as ros:
                ros.subscribe('/engine/torque', Float64, qos=QoSProfile(depth=1000))   # starts it
                assert fox.wait_for('/engine/torque', n), (fox.error, player.output[-2000:])
            assert player.stop() == 0, player.output
    assert fox.error is None, fox.error
    got = list(fox.messages['/engine/torque'])[:n]
    assert [t for t, _ in got] == [k * 10_000_000 for k in range(n)]
    assert [struct.unpack_from('<d', p, 4)[0] for _, p in got] == [150.0 + k % 20 for k in range(n)]
