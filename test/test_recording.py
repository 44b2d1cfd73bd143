"""The MCAP recording: rosbag2's layout, rclpy's bytes, tolerant and bulk reading."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message

from truck_drivetrain import recording as rec
from truck_drivetrain.recording import BagError, BagReader, Recorder, RecordingError, parse_signal_spec

from geometry_msgs.msg import AccelStamped, PoseStamped  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

JOINTS = ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']
SHARE = Path(sys.prefix) / 'share'
QOS_KEYS = {'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
            'liveliness_lease_duration', 'avoid_ros_namespace_conventions'}


def _states(n, seed=0, t0_ns=0, dt_ns=10_000_000):
    rng = np.random.default_rng(seed)
    stamps = t0_ns + np.arange(n, dtype=np.int64) * dt_ns
    # a mix of magnitudes, negative zero and subnormals: every bit pattern must survive
    pos = rng.normal(size=(n, len(JOINTS))) * 10.0 ** rng.integers(-300, 300, size=(n, len(JOINTS)))
    vel = rng.normal(size=(n, len(JOINTS)))
    acc = rng.normal(size=n)
    tq = rng.uniform(0, 2000, size=n)
    pos[0, 0], vel[0, 1] = -0.0, 5e-324
    return stamps, pos, vel, acc, tq


def _write(path, n=500, blocks=(200, 1, 1, 298), **kw):
    stamps, pos, vel, acc, tq = _states(n)
    assert sum(blocks) == n
    with Recorder(path, JOINTS, **kw) as r:
        i = 0
        for b in blocks:
            if b == 1:  # the node's per-step call: plain scalars and 1-D vectors
                r.write_states(int(stamps[i]), pos[i], vel[i], float(acc[i]), float(tq[i]))
            else:
                r.write_states(stamps[i:i + b], pos[i:i + b], vel[i:i + b], acc[i:i + b], tq[i:i + b])
            i += b
    return stamps, pos, vel, acc, tq


def _raw_messages(path):
    """(topic, log_time, publish_time, data) of every message, by mcap's own reader."""
    with open(path, 'rb') as f:
        return [(ch.topic, m.log_time, m.publish_time, bytes(m.data))
                for _, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)]


def _assert_rclpy_bytes(ours: bytes, msg):
    """Ours are rclpy's serialisation of `msg` at every byte that carries content.

    rclpy's buffer is as long as rmw's size estimate and holds uninitialised
    memory in alignment gaps and in that tail; ours stop where the content
    ends (as a publisher's do). A byte where ours differ, and every byte of
    rclpy's tail, must be one that does not matter: changing it in rclpy's
    buffer must not change the message it decodes to. Ours are zero there.
    """
    theirs = serialize_message(msg)
    cls = type(msg)
    assert len(ours) <= len(theirs)
    assert deserialize_message(ours, cls) == msg
    a, b = np.frombuffer(ours, np.uint8), np.frombuffer(theirs, np.uint8)[:len(ours)]
    loose = np.flatnonzero(a != b).tolist() + list(range(len(ours), len(theirs)))
    for p in loose:
        assert p >= len(ours) or a[p] == 0, f'byte {p} differs from rclpy and is not zero'
        probe = bytearray(theirs)
        probe[p] ^= 0xFF
        assert deserialize_message(bytes(probe), cls) == msg, f'byte {p} carries content'
    # the probe is not vacuous: a content byte does change the message
    probe = bytearray(theirs)
    probe[4] ^= 0x10
    assert deserialize_message(bytes(probe), cls) != msg


def _joint_state(stamp, pos, vel, frame='base_link', names=JOINTS):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 10 ** 9)
    m.header.frame_id = frame
    m.name = list(names)
    m.position = [float(x) for x in pos]
    m.velocity = [float(x) for x in vel]
    return m


def _accel(stamp, a, frame='base_link'):
    m = AccelStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp), 10 ** 9)
    m.header.frame_id = frame
    m.accel.linear.x = float(a)
    return m


# --------------------------------------------------------------------------- bytes


def test_every_recorded_message_is_rclpys_bytes_bulk_and_single_row(tmp_path):
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path, blocks=(200, 1, 1, 298))
    raw = _raw_messages(path)
    by_topic = {}
    for topic, log, pub, data in raw:
        by_topic.setdefault(topic, []).append((log, pub, data))
    assert {k: len(v) for k, v in by_topic.items()} == {
        '/drivetrain/joint_states': 500, '/vehicle/acceleration': 500, '/engine/torque_applied': 500}
    # rows 0 (bulk, -0.0 and a subnormal), 200 and 201 (single-row path), 499 (bulk, last)
    for i in (0, 1, 200, 201, 350, 499):
        _assert_rclpy_bytes(by_topic['/drivetrain/joint_states'][i][2],
                            _joint_state(stamps[i], pos[i], vel[i]))
        _assert_rclpy_bytes(by_topic['/vehicle/acceleration'][i][2], _accel(stamps[i], acc[i]))
        _assert_rclpy_bytes(by_topic['/engine/torque_applied'][i][2], Float64(data=float(tq[i])))
    # and every message decodes (rclpy) to exactly the values written, bit for bit
    js = [deserialize_message(d, JointState) for _, _, d in by_topic['/drivetrain/joint_states']]
    assert np.array_equal(np.array([m.position for m in js]).view(np.uint64), pos.view(np.uint64))
    assert np.array_equal(np.array([m.velocity for m in js]), vel)
    assert all(m.name == JOINTS and m.header.frame_id == 'base_link' and len(m.effort) == 0 for m in js)
    a = [deserialize_message(d, AccelStamped) for _, _, d in by_topic['/vehicle/acceleration']]
    assert np.array_equal([m.accel.linear.x for m in a], acc)
    assert all(m.accel.linear.y == 0 and m.accel.angular.z == 0 for m in a)


def test_recorded_bytes_are_what_a_subscriber_receives_over_dds(tmp_path, ros_domain_id):
    """Publish the recorded messages over Fast DDS; a raw subscriber gets the same bytes
    (same length: rclpy's size-estimate tail is not sent, nor recorded)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from truck_drivetrain import cdr
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path, n=20, blocks=(10, 1, 9))
    recorded = {}
    for topic, _, _, data in _raw_messages(path):
        recorded.setdefault(topic, []).append(data)
    sent = {'/drivetrain/joint_states': [_joint_state(stamps[i], pos[i], vel[i]) for i in range(20)],
            '/vehicle/acceleration': [_accel(stamps[i], acc[i]) for i in range(20)],
            '/engine/torque_applied': [Float64(data=float(x)) for x in tq]}
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = rclpy.create_node('recording_test', context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        got = {t: [] for t in sent}
        pubs = {}
        for topic, msgs in sent.items():
            node.create_subscription(type(msgs[0]), topic, got[topic].append, qos, raw=True)
            pubs[topic] = node.create_publisher(type(msgs[0]), topic, qos)
        deadline = time.monotonic() + 20   # DDS discovery may take that long here
        while any(p.get_subscription_count() == 0 for p in pubs.values()) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert all(p.get_subscription_count() for p in pubs.values()), 'not matched within 20 s'
        deadline = time.monotonic() + 20
        for topic, msgs in sent.items():
            for m in msgs:
                pubs[topic].publish(m)
        while any(len(got[t]) < 20 for t in sent) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    for topic, msgs in sent.items():
        assert len(got[topic]) == 20, topic
        for ours, wire, m in zip(recorded[topic], got[topic], msgs):
            content = cdr.walk(type(m), wire).content
            assert len(ours) == len(wire) and len(content) == len(wire)
            a, b = np.frombuffer(ours, np.uint8), np.frombuffer(wire, np.uint8)
            assert np.array_equal(a[content], b[content]), topic
            assert not a[~content].any()          # our padding is zero


def test_padding_is_zero_so_identical_runs_give_identical_files(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    files = []
    for k in range(2):
        p = tmp_path / f'run{k}.mcap'
        with Recorder(p, JOINTS, chunk_interval=None) as r:
            stamps, pos, vel, acc, tq = _states(50)
            r.write_states(stamps, pos, vel, acc, tq)
            d = DiagnosticArray()
            d.status = [DiagnosticStatus(name='rtf', level=b'\x01', message='x',
                                         values=[KeyValue(key='a', value='bc')])]
            r.write_message('/diagnostics_copy', d, 5)
            r.write_command('engine/torque', 7, 825.0)
        files.append(p.read_bytes())
    assert files[0] == files[1]
    data = [d for t, _, _, d in _raw_messages(tmp_path / 'run0.mcap') if t == '/diagnostics_copy'][0]
    _assert_rclpy_bytes(data, d)


# --------------------------------------------------------------------------- rosbag2 layout


def test_file_has_rosbag2s_schemas_channels_and_statistics(tmp_path):
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path)
    with open(path, 'rb') as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {'sensor_msgs/msg/JointState', 'geometry_msgs/msg/AccelStamped',
                                'std_msgs/msg/Float64'}
        sep = '\n' + '=' * 80 + '\n'
        text = (SHARE / 'sensor_msgs/msg/JointState.msg').read_text()
        expected = (text + sep + 'MSG: std_msgs/Header\n' + (SHARE / 'std_msgs/msg/Header.msg').read_text()
                    + sep + 'MSG: builtin_interfaces/Time\n'
                    + (SHARE / 'builtin_interfaces/msg/Time.msg').read_text())
        js = schemas['sensor_msgs/msg/JointState']
        assert js.encoding == 'ros2msg' and js.data.decode() == expected
        acc_text = schemas['geometry_msgs/msg/AccelStamped'].data.decode()
        assert acc_text.startswith((SHARE / 'geometry_msgs/msg/AccelStamped.msg').read_text())
        assert [ln for ln in acc_text.splitlines() if ln.startswith('MSG:')] == [
            'MSG: geometry_msgs/Accel', 'MSG: geometry_msgs/Vector3', 'MSG: std_msgs/Header',
            'MSG: builtin_interfaces/Time']
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            profiles = yaml.safe_load(ch.metadata['offered_qos_profiles'])
            assert isinstance(profiles, list) and len(profiles) == 1
            p = profiles[0]
            assert set(p) == QOS_KEYS
            assert (p['history'], p['reliability'], p['durability'], p['liveliness']) == (
                'keep_last', 'reliable', 'volatile', 'automatic')
            assert p['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
            assert p['avoid_ros_namespace_conventions'] is False and p['depth'] == 10
            type_name = summary.schemas[ch.schema_id].name
            pkg, _, name = type_name.split('/')
            hashes = yaml.safe_load((SHARE / pkg / 'msg' / f'{name}.json').read_text())['type_hashes']
            assert ch.metadata['topic_type_hash'] == hashes[0]['hash_string']
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
        st = summary.statistics
        assert st.message_count == 1500 and st.channel_count == 3 and st.schema_count == 3
        assert st.message_start_time == 0 and st.message_end_time == int(stamps[-1])
        assert sorted(st.channel_message_counts.values()) == [500, 500, 500]
        assert summary.chunk_indexes and all(ci.message_index_offsets for ci in summary.chunk_indexes)
        assert not any(m.name == 'rosbag2' for m in reader.iter_metadata())
        # decoded by mcap_ros2 from the schema text alone, stamps as written
        n = 0
        for _, ch, m, dec in reader.iter_decoded_messages(topics=['/vehicle/acceleration']):
            assert m.log_time == m.publish_time == int(stamps[n])
            assert dec.header.stamp.sec * 10 ** 9 + dec.header.stamp.nanosec == int(stamps[n])
            assert dec.accel.linear.x == acc[n]
            n += 1
        assert n == 500


@pytest.mark.parametrize('compression', ['none', 'zstd'])
def test_an_independent_rosbag2_reader_opens_the_file(tmp_path, compression):
    """rosbags (a pure-Python rosbag2 implementation, strict about CDR lengths and QoS)
    reads the single .mcap without metadata.yaml, as ros2 bag does: every message of every topic,
    decoded from the schema text in the file, holds what was written."""
    # rosbags is in the `test` extra: without it the install is incomplete, which fails, not skips
    from rosbags.highlevel import AnyReader
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path, chunk_size=16 * 1024, compression=compression)
    with AnyReader([path]) as bag:
        conns = {c.topic: c for c in bag.connections}
        assert {t: (c.msgtype, c.msgcount) for t, c in conns.items()} == {
            '/drivetrain/joint_states': ('sensor_msgs/msg/JointState', 500),
            '/vehicle/acceleration': ('geometry_msgs/msg/AccelStamped', 500),
            '/engine/torque_applied': ('std_msgs/msg/Float64', 500)}
        for c in conns.values():
            (q,) = c.ext.offered_qos_profiles
            assert q.depth == 10 and q.reliability.name == 'RELIABLE', c.topic
        got = {t: [] for t in conns}
        for c, t, raw in bag.messages():
            got[c.topic].append((t, bag.deserialize(raw, c.msgtype)))
    for topic, msgs in got.items():
        assert [t for t, _ in msgs] == stamps.tolist(), topic
        if topic != '/engine/torque_applied':
            assert [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, m in msgs] == stamps.tolist()
    js = [m for _, m in got['/drivetrain/joint_states']]
    assert all(list(m.name) == JOINTS and len(m.effort) == 0 for m in js)
    # bit patterns (negative zero, subnormals) survive: compare the bytes, not the values
    assert np.array([m.position for m in js]).tobytes() == pos.tobytes()
    assert np.array([m.velocity for m in js]).tobytes() == vel.tobytes()
    assert np.array([m.accel.linear.x for _, m in got['/vehicle/acceleration']]).tobytes() == acc.tobytes()
    assert np.array([m.data for _, m in got['/engine/torque_applied']]).tobytes() == tq.tobytes()


def _all_records(path):
    """Every record but chunks and indexes, by mcap's reader: what a bulk path must not change."""
    with open(path, 'rb') as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = [(ch.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                    for _, ch, m in reader.iter_messages(log_time_order=False)]
        metadata = [(m.name, m.metadata) for m in reader.iter_metadata()]
        header = reader.get_header()
    return (header, summary.schemas, summary.channels, summary.statistics, metadata,
            messages)


def _same_calls(r, stamps, pos, vel, acc, tq):
    """Blocks, single rows, commands, another message and a flush: what a node's queue does."""
    r.write_states(stamps[:100], pos[:100], vel[:100], acc[:100], tq[:100])
    r.write_command('engine/torque', 5, 150.0)
    r.flush()
    r.write_states(int(stamps[100]), pos[100], vel[100], float(acc[100]), float(tq[100]))
    r.write_message('/vicon/pose', PoseStamped(), 7)
    r.write_states(stamps[101:], pos[101:], vel[101:], acc[101:], tq[101:])
    r.write_command('engine/torque', 9, float('nan'))


@pytest.mark.parametrize('compression', ['none', 'zstd'])
def test_the_bulk_path_writes_the_records_writer_add_message_writes(tmp_path, compression):
    """Recorder's one bulk path (numpy rows into mcap.Writer's open chunk) against the library
    alone (Writer.add_message per message): the same header, schemas, channels, statistics,
    metadata and messages; with one chunk per flush, the same bytes."""
    stamps, pos, vel, acc, tq = _states(3000)
    files = {}
    for chunk_size in (16 * 1024, 1 << 30):
        for bulk in (True, False):
            path = tmp_path / f'{bulk}_{chunk_size}.mcap'
            with Recorder(path, JOINTS, chunk_interval=None, chunk_size=chunk_size,
                          compression=compression, metadata={'model': 'paper'}, bulk=bulk) as r:
                assert r.bulk == bulk   # the adapter found mcap.Writer's internals as expected
                _same_calls(r, stamps, pos, vel, acc, tq)
            files[bulk, chunk_size] = path
        assert _all_records(files[True, chunk_size]) == _all_records(files[False, chunk_size])
    with open(files[True, 16 * 1024], 'rb') as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) > 10 and summary.statistics.chunk_count == len(summary.chunk_indexes)
    assert {ci.compression for ci in summary.chunk_indexes} == {'' if compression == 'none' else compression}
    assert files[True, 1 << 30].read_bytes() == files[False, 1 << 30].read_bytes()
    with BagReader(files[True, 16 * 1024]) as bag:   # and it reads back, every value
        assert not bag.truncated and bag.loss == ''
        assert np.array_equal(bag.read_signal('/drivetrain/joint_states:velocity[gear5]').values, vel[:, 2])
        assert list(bag.read_signal('/engine/torque').t_ns) == [5, 9]


@pytest.mark.parametrize('chunk_size', [4 * 1024, 1 << 30])
def test_a_node_queue_of_mixed_rows_and_commands_writes_what_add_message_writes(tmp_path, chunk_size):
    """A node's queue holds a command before nearly every row (lockstep, a 1 kHz controller).
    Written as one block (Recorder.write_interleaved), against the library's add_message per
    message: the same records in the same file order, chunks closed at the same items."""
    from truck_drivetrain.record_queue import RecordQueue
    stamps, pos, vel, acc, tq = _states(600)
    rng = np.random.default_rng(3)
    files = {}
    for bulk in (True, False):
        path = tmp_path / f'{bulk}.mcap'
        r = Recorder(path, JOINTS, chunk_interval=None, chunk_size=chunk_size, bulk=bulk)
        if chunk_size == 1 << 30:
            # channels known before the block (a block registers its topics first, add_message
            # at first use: the same records, a channel record elsewhere in the chunk)
            r.write_command('engine/torque', 0, 0.0)
            r.write_command('engine/throttle', 0, 0.0)
        q = RecordQueue(r, len(JOINTS), batch_s=3600.0)   # drained by close() only: one batch
        rng = np.random.default_rng(3)
        for k in range(600):
            for _ in range(int(rng.integers(0, 3))):   # none, one or two commands before the row
                topic = 'engine/torque' if rng.random() < 0.8 else 'engine/throttle'
                q.put_command(topic, int(stamps[k]), float(rng.normal(150.0, 50.0)))
            if k == 300:
                q.put_command('engine/torque', int(stamps[k]), float('nan'))
                q.put_state_block(stamps[k:k + 1], pos[k:k + 1], vel[k:k + 1], acc[k:k + 1], tq[k:k + 1])
                q.put_message('/vicon/pose', PoseStamped(), int(stamps[k]))
                continue
            q.put_state(int(stamps[k]), np.concatenate([pos[k], vel[k]]), float(acc[k]), float(tq[k]))
        q.close()
        assert q.rows_written == 600 and q.error is None
        files[bulk] = path
    assert _all_records(files[True]) == _all_records(files[False])
    if chunk_size == 1 << 30:
        assert files[True].read_bytes() == files[False].read_bytes()
    with BagReader(files[True]) as bag:
        assert not bag.truncated
        assert np.array_equal(bag.read_signal('/drivetrain/joint_states:position[wheel]').values, pos[:, 5])
        assert np.isnan(bag.read_signal('/engine/torque').values).sum() == 1


def test_topics_are_namespaced_and_commands_recorded_as_received(tmp_path):
    path = tmp_path / 'ns.mcap'
    with Recorder(path, JOINTS, namespace='truck1') as r:
        r.write_command('engine/torque', 1_000, float('nan'))
        r.write_command('engine/torque', 2_000, float('inf'))
        r.write_command('engine/throttle', 3_000, -0.5)
        r.write_states(5_000, np.zeros(6), np.zeros(6), 0.0, 150.0)
        assert r.messages_written['/truck1/engine/torque'] == 2
    with BagReader(path) as bag:
        assert set(bag.topics) == {'/truck1/drivetrain/joint_states', '/truck1/vehicle/acceleration',
                                   '/truck1/engine/torque_applied', '/truck1/engine/torque',
                                   '/truck1/engine/throttle'}
        sig = bag.read_signal('/truck1/engine/torque')
        assert math.isnan(sig.values[0]) and sig.values[1] == math.inf
        assert sig.time_base == 'log_time' and list(sig.t_ns) == [1_000, 2_000]
        log, pub, m = next(bag.messages('truck1/engine/throttle'))
        assert (log, pub, m.data) == (3_000, 3_000, -0.5)


# --------------------------------------------------------------------------- reading


def test_bulk_decode_equals_generic_decode_and_joint_by_name(tmp_path):
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path)
    with BagReader(path) as bag:
        assert not bag.truncated and bag.loss == ''
        assert {t.name: t.count for t in bag.topics.values()} == {
            '/drivetrain/joint_states': 500, '/vehicle/acceleration': 500, '/engine/torque_applied': 500}
        for spec, field, generic, expected in (
                ('/vehicle/acceleration', 'accel.linear.x', lambda m: m.accel.linear.x, acc),
                ('engine/torque_applied', 'data', lambda m: m.data, tq),
                ('/drivetrain/joint_states:position[wheel]', 'position[wheel]',
                 lambda m: m.position[5], pos[:, 5]),
                ('/drivetrain/joint_states:velocity[flywheel]', 'velocity[flywheel]',
                 lambda m: m.velocity[0], vel[:, 0]),
                ('/drivetrain/joint_states:position[2]', 'position[2]', lambda m: m.position[2],
                 pos[:, 2])):
            sig = bag.read_signal(spec)
            topic = parse_signal_spec(spec)[0]
            gen = [(lt, generic(m)) for lt, _, m in bag.messages(topic)]
            assert sig.field == field
            assert sig.time_base == ('log_time' if field == 'data' else 'header.stamp')
            assert np.array_equal(sig.values, [v for _, v in gen])
            assert np.array_equal(sig.values.view(np.uint64), expected.view(np.uint64))
            assert np.array_equal(sig.t_ns, stamps) and np.array_equal(sig.t, stamps / 1e9)


def test_mixed_layouts_fall_back_per_message_and_sort_by_time(tmp_path):
    """Messages whose layout differs from the first (other joints, other frame) are decoded
    one by one; a message without the joint gives no sample; output is sorted by stamp."""
    path = tmp_path / 'mixed.mcap'
    with Recorder(path, JOINTS) as r:
        for k, (names, frame) in enumerate([(JOINTS, 'base_link'), (['wheel', 'flywheel'], 'odom'),
                                            (['gear3'], 'base_link'), (JOINTS, 'base_link')]):
            for i in range(3):
                stamp = (40 - 10 * k - i) * 10 ** 6  # descending in time across groups
                vals = [100 * k + 10 * i + j for j in range(len(names))]
                r.write_message('/js', _joint_state(stamp, vals, vals, frame, names), stamp)
        for i in range(4):
            p = PoseStamped()
            p.header.stamp.sec = 100 + i
            p.pose.position.z = 0.5 * i
            r.write_message('/vicon/pose', p, 7 + i)
    with BagReader(path) as bag:
        sig = bag.read_signal('/js:position[wheel]')
        expected = {}
        for k, names in enumerate([JOINTS, ['wheel', 'flywheel'], ['gear3'], JOINTS]):
            if 'wheel' in names:
                for i in range(3):
                    expected[(40 - 10 * k - i) * 10 ** 6] = 100 * k + 10 * i + names.index('wheel')
        ts = sorted(expected)
        assert list(sig.t_ns) == ts and list(sig.values) == [expected[t] for t in ts]
        z = bag.read_signal('vicon/pose:pose.position.z')
        assert list(z.values) == [0.0, 0.5, 1.0, 1.5] and list(z.t) == [100.0, 101.0, 102.0, 103.0]
        with pytest.raises(BagError, match=r"position\.x.*position\.y.*position\.z"):
            bag.read_signal('/vicon/pose')   # no single obvious field: candidates listed


def test_reads_other_writers_compressed_and_unchunked(tmp_path):
    from mcap.writer import CompressionType, Writer
    from mcap_ros2.writer import Writer as Ros2Writer
    from truck_drivetrain.msgdefs import full_definition
    definition = full_definition('std_msgs/msg/Float64')
    for compression in (CompressionType.ZSTD, CompressionType.LZ4, None):
        path = tmp_path / f'{compression}.mcap'
        with open(path, 'wb') as f:
            if compression is not None:   # mcap_ros2's own encoder, small chunks
                w = Ros2Writer(f, compression=compression, chunk_size=2048)
                schema = w.register_msgdef('std_msgs/msg/Float64', definition)
                for i in range(1000):
                    w.write_message('/x', schema, {'data': i * 0.5}, log_time=i * 1000, publish_time=i)
            else:                          # no chunks at all: messages at the top level
                w = Writer(f, use_chunking=False)
                w.start('ros2', 'test')
                sid = w.register_schema('std_msgs/msg/Float64', 'ros2msg', definition.encode())
                cid = w.register_channel('/x', 'cdr', sid)
                for i in range(1000):
                    w.add_message(cid, i * 1000, serialize_message(Float64(data=i * 0.5)), i)
            w.finish()
        with BagReader(path) as bag:
            assert not bag.truncated and bag.topics['/x'].count == 1000
            sig = bag.read_signal('/x')
            assert np.array_equal(sig.values, np.arange(1000) * 0.5)
            assert np.array_equal(sig.t_ns, np.arange(1000) * 1000)
            assert [m.data for _, _, m in bag.messages('/x')][:3] == [0.0, 0.5, 1.0]


def test_a_type_that_is_not_installed_is_decoded_from_the_bags_own_schema(tmp_path):
    from mcap_ros2.writer import Writer as Ros2Writer
    from truck_drivetrain.msgdefs import full_definition
    sep = '=' * 80
    definition = ('std_msgs/Header header\nfloat64 level\nint32[] counts\nmy_msgs/Pair[] pairs\n'
                  f'{sep}\nMSG: my_msgs/Pair\nfloat32 a\nfloat32 b\n'
                  f'{sep}\nMSG: std_msgs/Header\n' + full_definition('std_msgs/msg/Header'))
    path = tmp_path / 'custom.mcap'
    with open(path, 'wb') as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef('my_msgs/msg/Gauge', definition)
        for i in range(5):
            header = {'stamp': {'sec': 10 - i, 'nanosec': 5}, 'frame_id': 'x'}
            w.write_message('/g', schema, {'header': header, 'level': i * 2.0, 'counts': [1, i],
                                           'pairs': [{'a': 1.0, 'b': i}]}, log_time=i, publish_time=i)
        w.finish()
    with BagReader(path) as bag:
        level = bag.read_signal('/g:level')
        assert level.time_base == 'header.stamp'
        assert list(level.t_ns) == [(6 + i) * 10 ** 9 + 5 for i in range(5)]   # sorted by stamp
        assert list(level.values) == [8.0, 6.0, 4.0, 2.0, 0.0]
        assert list(bag.read_signal('/g:pairs[0].b').values) == [4.0, 3.0, 2.0, 1.0, 0.0]
        assert list(bag.read_signal('/g:counts[1]').values) == [4.0, 3.0, 2.0, 1.0, 0.0]
        with pytest.raises(BagError, match=r'level, counts\[0\.\.1\], pairs\[0\]\.a, pairs\[0\]\.b'):
            bag.read_signal('/g')


def _chunk_spans(path):
    with open(path, 'rb') as f:
        s = make_reader(f).get_summary()
    return [(ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length,
             ci.chunk_start_offset + ci.chunk_length + ci.message_index_length, ci.message_end_time)
            for ci in s.chunk_indexes]


def test_truncated_file_keeps_every_complete_chunk_and_says_what_it_lost(tmp_path):
    full = tmp_path / 'full.mcap'
    stamps, pos, vel, acc, tq = _write(full, n=2000, blocks=(2000,), chunk_size=16 * 1024)
    data = full.read_bytes()
    spans = _chunk_spans(full)
    assert len(spans) > 5
    k = len(spans) // 2
    cuts = {
        'mid-chunk': (spans[k][0] + spans[k][1]) // 2,
        'mid-chunk-header': spans[k][0] + 20,
        'mid-record-header': spans[k][0] + 4,
        'after-chunk-in-index': spans[k][1] + 7,
        'in-summary': len(data) - 200,
        'no-footer': len(data) - 20,
    }
    for what, cut in cuts.items():
        path = tmp_path / f'{what}.mcap'
        path.write_bytes(data[:cut])
        kept = [s for s in spans if s[1] <= cut]
        n = int(np.searchsorted(stamps, kept[-1][3], side='right'))
        with BagReader(path) as bag:
            assert bag.truncated, what
            assert bag.loss, what
            assert bag.topics['/vehicle/acceleration'].count == n, what
            sig = bag.read_signal('/drivetrain/joint_states:position[wheel]')
            assert np.array_equal(sig.values, pos[:n, 5]), what
            assert np.array_equal(bag.read_signal('/vehicle/acceleration').values, acc[:n]), what
            if cut < spans[k][1]:       # inside chunk k: that chunk is lost, and said so
                assert f'lost a partial chunk at byte {spans[k][0]} ({cut - spans[k][0]} bytes' \
                    in bag.loss, (what, bag.loss)
                if what == 'mid-chunk':    # its header survived: the lost time span is exact
                    assert f'messages from {stamps[n] / 1e9:.3f} s to {spans[k][3] / 1e9:.3f} s' \
                        in bag.loss, bag.loss
            else:                         # only index, summary or footer missing
                assert 'no message in the file is lost' in bag.loss, (what, bag.loss)
        # mcap's own stream reader agrees on what the complete chunks hold
        got = 0
        try:
            for r in StreamReader(open(path, 'rb')).records:
                got += type(r).__name__ == 'Message' and r.channel_id == 2
        except Exception:
            pass
        assert got == n, what


def test_a_damaged_chunk_is_skipped_and_the_rest_kept(tmp_path):
    full = tmp_path / 'full.mcap'
    stamps, pos, vel, acc, tq = _write(full, n=2000, blocks=(2000,), chunk_size=16 * 1024)
    spans = _chunk_spans(full)
    data = bytearray(full.read_bytes())
    k = 3
    data[(spans[k][0] + spans[k][1]) // 2] ^= 0x01   # one flipped bit: the chunk CRC catches it
    bad = tmp_path / 'bitflip.mcap'
    bad.write_bytes(bytes(data))
    lo = int(np.searchsorted(stamps, spans[k - 1][3], side='right'))
    hi = int(np.searchsorted(stamps, spans[k][3], side='right'))
    with BagReader(bad) as bag:
        assert not bag.truncated
        assert f'skipped a damaged chunk at byte {spans[k][0]}' in bag.loss and 'CRC' in bag.loss
        sig = bag.read_signal('/vehicle/acceleration')
        assert np.array_equal(sig.values, np.concatenate([acc[:lo], acc[hi:]]))


def test_sigkill_loses_at_most_the_chunk_interval(tmp_path):
    """A write chunk_interval s (the writer's monotonic clock) after the open chunk's first closes
    it; a SIGKILL loses at most that open chunk. The child's writer reads a clock the child moves
    on by 2**-10 s a write, so the chunk boundaries are known exactly, whatever the machine's load:
    0.25 s = 256 steps, a chunk holds rows 257 j + 1 .. 257 (j + 1). It is killed mid-stream."""
    path = tmp_path / 'killed.mcap'
    interval, per_chunk = 0.25, 257
    child = textwrap.dedent(f'''
        import numpy as np
        from truck_drivetrain.recording import writer
        i = 0
        class Clock:   # the writer's time module: 2**-10 s per write
            @staticmethod
            def monotonic():
                return i / 1024
        writer.time = Clock
        r = writer.Recorder({str(path)!r}, {JOINTS!r}, chunk_interval={interval}, chunk_size=1 << 30)
        z = np.zeros(6)
        while True:
            i += 1
            r.write_states(i * 1_000_000, z, z, 0.0, float(i))
            print(i, flush=True)
    ''')
    p = subprocess.Popen([sys.executable, '-c', child], stdout=subprocess.PIPE, text=True)
    try:
        for line in p.stdout:            # well into the fourth chunk, then at whatever row it is
            if int(line) >= 3 * per_chunk + 100:
                break
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        printed = [int(x) for x in p.stdout.read().split()]
    finally:
        p.kill()
        p.stdout.close()
    last = printed[-1] if printed else int(line)   # written for sure; the next one may be too
    with BagReader(path) as bag:
        assert bag.truncated and bag.loss
        rows = bag.read_signal('/engine/torque_applied').values
    kept = len(rows)
    np.testing.assert_array_equal(rows, np.arange(1, kept + 1))   # every row up to the last kept
    # the file ends at the last chunk closed before the kill: rows up to it are all there, and
    # what was lost is the open chunk only (less than the interval of the child's clock)
    assert kept % per_chunk == 0 and kept // per_chunk in (last // per_chunk, (last + 1) // per_chunk), \
        (kept, last)
    assert (last - kept) / 1024 < interval


def test_chunks_close_by_wall_time_so_an_open_file_is_readable(tmp_path):
    path = tmp_path / 'open.mcap'
    r = Recorder(path, JOINTS, chunk_interval=0.05)
    stamps, pos, vel, acc, tq = _states(20)
    r.write_states(stamps[:10], pos[:10], vel[:10], acc[:10], tq[:10])
    time.sleep(0.06)   # at least the interval (a loaded machine only makes it longer)
    r.write_states(stamps[10:11], pos[10:11], vel[10:11], acc[10:11], tq[10:11])
    with BagReader(path) as bag:      # the writer is still open: no footer yet
        assert bag.truncated
        assert np.array_equal(bag.read_signal('/vehicle/acceleration').values, acc[:11])
    r.write_states(stamps[11:], pos[11:], vel[11:], acc[11:], tq[11:])
    r.close()
    r.close()  # idempotent
    with BagReader(path) as bag:
        assert not bag.truncated and bag.topics['/vehicle/acceleration'].count == 20
    with pytest.raises(RecordingError, match='closed'):
        r.write_command('engine/torque', 1, 1.0)


# --------------------------------------------------------------------------- bad input


def test_bag_errors_name_the_problem(tmp_path):
    path = tmp_path / 'run.mcap'
    _write(path, n=3, blocks=(3,))
    with pytest.raises(BagError, match='not found.*nope.mcap'):
        BagReader(tmp_path / 'nope.mcap')
    text = tmp_path / 'notes.mcap'
    text.write_text('time_s,torque_nm\n0,150\n')
    with pytest.raises(BagError, match='not an MCAP file'):
        BagReader(text)
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='not an MCAP file'):
        BagReader(tmp_path / 'empty.mcap')
    with BagReader(path) as bag:
        with pytest.raises(BagError, match=r'topic /vehicle/accel not in run.mcap; topics: '
                                           r'/drivetrain/joint_states .*/vehicle/acceleration'):
            bag.read_signal('/vehicle/accel')
        with pytest.raises(BagError, match=r"'accel.linear.q'.*accel\.linear\.x.*accel\.angular\.z"):
            bag.read_signal('/vehicle/acceleration:accel.linear.q')
        with pytest.raises(BagError, match=r"joint 'wheeel'.*flywheel, gear3, gear5, gear7, gear9, wheel"):
            bag.read_signal('/drivetrain/joint_states:position[wheeel]')
        with pytest.raises(BagError, match=r'index 6 out of range.*6 position'):
            bag.read_signal('/drivetrain/joint_states:position[6]')
        with pytest.raises(BagError, match='no single obvious numeric field.*position'):
            bag.read_signal('/drivetrain/joint_states')
        with pytest.raises(BagError, match='not a number'):
            bag.read_signal('/vehicle/acceleration:header.frame_id')
    for bad in ('', ':data', '/x:', '/x:a..b', '/x:a[1'):
        with pytest.raises(BagError):
            parse_signal_spec(bad)
    assert parse_signal_spec('vehicle/acceleration') == ('/vehicle/acceleration', None)
    assert parse_signal_spec(' /js : position[wheel] ') == ('/js', 'position[wheel]')


def test_recorder_refuses_bad_input_with_the_expected_shape(tmp_path):
    with pytest.raises(RecordingError, match='distinct'):
        Recorder(tmp_path / 'a.mcap', ['q', 'q'])
    with pytest.raises(RecordingError, match="unknown QoS key 'reliable'"):
        Recorder(tmp_path / 'a.mcap', JOINTS, qos={'reliable': True})
    with pytest.raises(RecordingError, match='best_effort'):
        Recorder(tmp_path / 'a.mcap', JOINTS, qos={'reliability': 'sometimes'})
    with pytest.raises(FileNotFoundError):
        Recorder(tmp_path / 'no' / 'dir' / 'a.mcap', JOINTS)
    with Recorder(tmp_path / 'b.mcap', JOINTS, qos={'reliability': 'best_effort', 'depth': 1}) as r:
        z = np.zeros((4, 6))
        with pytest.raises(RecordingError, match=r'positions has shape \(4, 5\); expected \(4, 6\)'):
            r.write_states(np.arange(4), z[:, :5], z, np.zeros(4), np.zeros(4))
        with pytest.raises(RecordingError, match=r'acceleration has shape \(3,\); expected \(4,\)'):
            r.write_states(np.arange(4), z, z, np.zeros(3), np.zeros(4))
        with pytest.raises(RecordingError, match='out of range'):
            r.write_states(-5, z[0], z[0], 0.0, 0.0)
        with pytest.raises(RecordingError, match='not a valid ROS 2 name'):
            r.write_command('engine//torque', 1, 1.0)
        with pytest.raises(RecordingError, match='recorded as std_msgs/msg/Float64'):
            r.write_message('engine/torque_applied', AccelStamped(), 1)
        r.write_states(np.arange(4), z, z, np.zeros(4), np.zeros(4))
    with BagReader(tmp_path / 'b.mcap') as bag:
        q = yaml.safe_load(bag.topics['/vehicle/acceleration'].offered_qos_profiles)[0]
        assert q['reliability'] == 'best_effort' and q['depth'] == 1
        assert bag.topics['/vehicle/acceleration'].count == 4   # the refused calls wrote nothing


def test_bag_directory_with_one_file_is_read(tmp_path):
    d = tmp_path / 'bag'
    d.mkdir()
    _write(d / 'bag_0.mcap', n=3, blocks=(3,))
    (d / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    with BagReader(d) as bag:
        assert bag.topics['/engine/torque_applied'].count == 3
    (d / 'bag_1.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='2 .mcap files'):
        BagReader(d)


def test_read_signal_function_and_signal_fields(tmp_path):
    path = tmp_path / 'run.mcap'
    stamps, pos, vel, acc, tq = _write(path, n=3, blocks=(3,))
    sig = rec.read_signal(path, '/engine/torque_applied')
    assert (sig.topic, sig.field, sig.type) == ('/engine/torque_applied', 'data', 'std_msgs/msg/Float64')
    assert sig.time_base == 'log_time' and sig.t.dtype == np.float64 and len(sig) == 3
    assert np.array_equal(sig.values, tq)
