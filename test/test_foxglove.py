"""The Foxglove WebSocket server inside the simulator and the bag player, with a real client.

The client here speaks the Foxglove WebSocket protocol itself (``websockets``,
subprotocol ``foxglove.sdk.v1``): it reads ``serverInfo`` and ``advertise``,
subscribes to /vehicle/acceleration, and decodes the binary message-data
frames (opcode 1, subscription id u32, log time u64, payload) and their CDR
payload with rclpy.serialization.deserialize_message. The values must be the
ones the node published over DDS and recorded.
"""
import asyncio
import json
import socket
import struct
import threading
import time

import pytest
from geometry_msgs.msg import AccelStamped
from mcap.reader import make_reader
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64

from nodetools import NodeProcess, RosHarness, SimulatorProcess, stamp_ns
from truck_drivetrain.msgdefs import full_definition
from truck_drivetrain.recording import BagReader

websockets = pytest.importorskip('websockets')

SUBPROTOCOL = 'foxglove.sdk.v1'
_DATA = struct.Struct('<BIQ')   # opcode, subscription id, log time (ns)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class FoxgloveClient:
    """A minimal Foxglove WebSocket client in a background thread (its own asyncio loop).

    ``channels`` holds the advertised channels by topic; ``messages[topic]`` the
    (log time ns, payload bytes) received on each subscribed topic.
    """

    def __init__(self, url: str, topics, timeout: float = 20.0):
        self.url, self.topics, self.timeout = url, list(topics), timeout
        self.channels: dict[str, dict] = {}
        self.server_info: dict = {}
        self.messages: dict[str, list] = {t: [] for t in self.topics}
        self.subscribed = threading.Event()
        self.error: BaseException | None = None
        self.closed_by_server = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        if not self.subscribed.wait(self.timeout):
            raise TimeoutError(f'no subscription to {self.topics} at {self.url} within {self.timeout:g} s; '
                               f'advertised: {list(self.channels)}; error: {self.error!r}')
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)

    def _run(self):
        try:
            asyncio.run(self._session())
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    async def _connect(self):
        deadline = time.monotonic() + self.timeout
        while True:   # the node may still be starting
            try:
                return await websockets.connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None)
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)

    async def _session(self):
        ws = await self._connect()
        try:
            assert ws.subprotocol == SUBPROTOCOL
            sub_of = {}
            while not self._stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    self.closed_by_server = True   # the node exited: the end of the session
                    return
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg['op'] == 'serverInfo':
                        self.server_info = msg
                    elif msg['op'] == 'advertise':
                        for ch in msg['channels']:
                            self.channels[ch['topic']] = ch
                        wanted = [t for t in self.topics if t in self.channels and t not in sub_of.values()]
                        if wanted:
                            subs = [{'id': len(sub_of) + i + 1, 'channelId': self.channels[t]['id']}
                                    for i, t in enumerate(wanted)]
                            for s, t in zip(subs, wanted):
                                sub_of[s['id']] = t
                            await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))
                        if all(t in sub_of.values() for t in self.topics):
                            self.subscribed.set()
                    continue
                op, sub, log_time = _DATA.unpack_from(frame)
                if op == 1 and sub in sub_of:
                    self.messages[sub_of[sub]].append((log_time, bytes(frame[_DATA.size:])))
        finally:
            await ws.close()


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
