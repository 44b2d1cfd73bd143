"""Writing a run as a rosbag2-layout MCAP file with ``mcap.writer.Writer``.

The ``mcap`` library writes everything: header, chunks, message indexes,
chunk indexes, statistics, summary, CRCs, footer.  The recorder adds what
rosbag2 adds (profile ``ros2``, schemas and channel metadata from
:mod:`.schemas`) and closes the open chunk about once a second of wall time
(``Writer.flush``), so a process killed with SIGKILL loses at most that.

One bulk path stays beside the library, because the library alone cannot
record an offline hour at a real-time factor of 3,000 (``Writer.add_message``
costs about 5 µs a message: 1.08 million messages for an hour at 100 Hz;
bench/bench_simulate.py measured a real-time factor of 671 with it alone,
5,167 with the bulk path, 7.7x).  :class:`_BulkRows` puts
a block of N state rows, their message records built by numpy, into the
writer's open chunk at once, with the same statistics and message-index
entries ``add_message`` would have made; the library still closes,
compresses, indexes and summarises the chunk.  It needs two private
attributes of ``mcap.writer.Writer``; where they are missing (another mcap
version) the recorder falls back to ``add_message`` per message, and
test_recording asserts the two give the same records.

The message bytes are those a Fast DDS publisher sends: rclpy's
serialisation of a template message (:func:`truck_drivetrain.cdr.wire_bytes`,
padding zeroed) with the numbers patched in, so identical runs give identical
messages.
"""
from __future__ import annotations

import math
import struct
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .. import cdr, msgdefs
from ..packets import Packet
from .schemas import (RecordingError, absolute_name, channel_metadata, namespace_prefix, qos_profile,
                      qos_profiles_yaml, schema_record)

__all__ = ['Recorder', 'JOINT_STATES', 'ACCELERATION', 'TORQUE_APPLIED']

#: relative topic names of the recorded state (shared/INTERFACE.md)
JOINT_STATES = 'drivetrain/joint_states'
ACCELERATION = 'vehicle/acceleration'
TORQUE_APPLIED = 'engine/torque_applied'

_NS = 1_000_000_000
# an MCAP message record: opcode, length, channel id, sequence, log time, publish time, data
_MSG_HEAD = struct.Struct('<BQHIQQ')
_OP_MESSAGE, _OP_MESSAGE_INDEX = 5, 7


def _template(msg) -> tuple[str, bytes, cdr.Layout]:
    """A message's type name, its serialised bytes (padding zeroed) and their layout."""
    from rclpy.serialization import serialize_message
    cls = type(msg)
    data = cdr.wire_bytes(cls, serialize_message(msg))
    return msgdefs.type_name_of(cls), data, cdr.walk(cls, data)


class _StateRows:
    """N rows of (joint_states, acceleration, torque_applied) message records, built by numpy.

    A row is the three MCAP message records back to back; a structured dtype
    over a byte template puts stamps and values at their offsets, so N rows
    take a few numpy assignments.
    """

    def __init__(self, templates, channel_ids, n_joints):
        names, formats, offsets = [], [], []
        row = bytearray()
        self.messages = []   # (channel id, offset of the record in the row, data length)
        for k, ((_, data, layout), cid) in enumerate(zip(templates, channel_ids)):
            rec = len(row)
            row += _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, 0, 0, 0) + data
            self.messages.append((cid, rec, len(data)))
            names.append(f'time{k}')              # log_time, publish_time
            formats.append(('<u8', (2,)))
            offsets.append(rec + 15)
            body = rec + _MSG_HEAD.size
            fields = {'header.stamp.sec': ('sec', '<i4'), 'header.stamp.nanosec': ('nsec', '<u4'),
                      'position': ('position', ('<f8', (n_joints,))),
                      'velocity': ('velocity', ('<f8', (n_joints,))),
                      'accel.linear.x': ('a', '<f8'), 'data': ('torque', '<f8')}
            for path, (name, fmt) in fields.items():
                if path in layout.leaves:
                    names.append(f'{name}{k}' if name in ('sec', 'nsec') else name)
                    formats.append(fmt)
                    offsets.append(body + layout.leaves[path].offset)
        self.dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                               'itemsize': len(row)})
        self.template = np.frombuffer(bytes(row), dtype=np.uint8)

    def encode(self, stamps, pos, vel, acc, tq) -> np.ndarray:
        """(N, row bytes) uint8: the records of N rows, stamps in ns."""
        n = len(stamps)
        rows = np.empty(n, dtype=self.dtype)
        raw = rows.view(np.uint8).reshape(n, -1)
        raw[:] = self.template
        sec = stamps // _NS
        t = stamps.astype(np.uint64)[:, None]
        for k in range(3):
            rows[f'time{k}'] = t
        for k in (0, 1):
            rows[f'sec{k}'] = sec
            rows[f'nsec{k}'] = stamps - sec * _NS
        rows['position'], rows['velocity'], rows['a'], rows['torque'] = pos, vel, acc, tq
        return raw


class _BlockIndex:
    """A chunk's message index for one channel whose entries arrive as numpy blocks too.

    Stands in for ``mcap.records.MessageIndex`` in the writer's chunk builder:
    ``records`` takes the (log time, offset) pairs ``add_message`` appends,
    ``blocks`` the (n, 2) arrays of :class:`_BulkRows`; :meth:`write` writes
    them in offset order, as one MessageIndex record.
    """

    def __init__(self, channel_id):
        self.channel_id, self.records, self.blocks = channel_id, [], []

    def write(self, stream):
        parts = self.blocks + ([np.array(self.records, dtype='<u8').reshape(-1, 2)] if self.records else [])
        pairs = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if len(parts) > 1:
            pairs = pairs[np.argsort(pairs[:, 1], kind='stable')]
        stream.start_record(_OP_MESSAGE_INDEX)
        stream.write(struct.pack('<HI', self.channel_id, pairs.nbytes))
        stream.write(np.ascontiguousarray(pairs, dtype='<u8').tobytes())
        stream.finish_record()


class _BulkRows:
    """Blocks of state rows into ``mcap.writer.Writer``'s open chunk (the one bulk path).

    It updates what ``Writer.add_message`` updates for each message (the
    statistics, the chunk builder's times, count and message index) and
    appends the records' bytes; ``Writer.flush`` then closes the chunk as
    usual.  :meth:`attach` returns None where the writer's internals are not
    as expected.
    """

    def __init__(self, writer, chunk, stats):
        self.writer, self.chunk, self.stats = writer, chunk, stats

    @classmethod
    def attach(cls, writer):
        from mcap.records import Statistics
        try:
            from mcap._chunk_builder import ChunkBuilder
        except ImportError:
            return None
        chunk = getattr(writer, '_Writer__chunk_builder', None)
        stats = getattr(writer, '_Writer__statistics', None)
        if not (isinstance(chunk, ChunkBuilder) and isinstance(stats, Statistics)
                and all(hasattr(chunk, a) for a in ('record_writer', 'message_indices', 'num_messages',
                                                    'message_start_time', 'message_end_time'))):
            return None
        return cls(writer, chunk, stats)

    def add(self, rows: np.ndarray, messages, stamps: np.ndarray, chunk_size: int):
        """Append (N, R) rows of records laid out as `messages` with log times `stamps`."""
        n, width = rows.shape
        t = stamps.astype(np.uint64)
        start = 0
        while start < n:
            # as add_message does: close the chunk once it holds more than chunk_size bytes
            room = max(1, (chunk_size - self.chunk.count) // width + 1)
            stop = min(n, start + room)
            self._add(rows[start:stop], messages, t[start:stop], width)
            if self.chunk.count > chunk_size:
                self.writer.flush()
            start = stop

    def _add(self, rows, messages, t, width):
        n = len(rows)
        rel = np.arange(n, dtype=np.uint64) * np.uint64(width)
        self._append(rows, [(cid, t, rel + np.uint64(rec)) for cid, rec, _ in messages], n * len(messages))

    def add_mixed(self, buf: np.ndarray, blocks, chunk_size: int):
        """Append records of several channels and sizes, in the order they are in ``buf`` (uint8).

        ``blocks``: per kind of record, (channel id, its byte offsets in
        ``buf`` (increasing), log times (uint64)). A chunk is closed where
        ``Writer.add_message`` would close it: after the record that takes it
        over ``chunk_size`` bytes.
        """
        starts = np.sort(np.concatenate([off for _, off, _ in blocks]))
        m, total = len(starts), len(buf)
        i0 = 0
        while i0 < m:
            room = int(np.searchsorted(starts[i0:] - starts[i0], chunk_size - self.chunk.count, side='right'))
            i1 = min(m, i0 + max(1, room))
            b0, b1 = int(starts[i0]), (int(starts[i1]) if i1 < m else total)
            parts, count = [], 0
            for cid, off, t in blocks:
                lo, hi = np.searchsorted(off, (b0, b1))
                if hi > lo:
                    parts.append((cid, t[lo:hi], (off[lo:hi] - b0).astype(np.uint64)))
                    count += int(hi - lo)
            self._append(buf[b0:b1], parts, count)
            if self.chunk.count > chunk_size:
                self.writer.flush()
            i0 = i1

    def _append(self, data, blocks, n_messages: int):
        """``data``'s bytes into the open chunk; ``blocks``: (channel id, log times, offsets in data)."""
        ch, st = self.chunk, self.stats
        base = np.uint64(ch.count)
        tmin = min(int(t.min()) for _, t, _ in blocks)
        tmax = max(int(t.max()) for _, t, _ in blocks)
        for cid, t, rel in blocks:
            index = ch.message_indices.get(cid)
            if not isinstance(index, _BlockIndex):
                old, index = index, _BlockIndex(cid)
                if old is not None:
                    index.records = list(old.records)
                ch.message_indices[cid] = index
            index.blocks.append(np.stack([t, rel + base], axis=1))
            st.channel_message_counts[cid] += len(t)
        ch.message_start_time = tmin if ch.num_messages == 0 else min(ch.message_start_time, tmin)
        ch.message_end_time = max(ch.message_end_time, tmax)
        ch.num_messages += n_messages
        st.message_start_time = tmin if st.message_count == 0 else min(st.message_start_time, tmin)
        st.message_end_time = max(st.message_end_time, tmax)
        st.message_count += n_messages
        ch.record_writer.write(data)   # a C-contiguous block: its buffer, without a copy


class Recorder:
    """Write one run as a rosbag2-compatible MCAP file (shared/INTERFACE.md "Recording").

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` file to write (replaced if it exists).
    joints : sequence of str
        Joint names of ``drivetrain/joint_states``, one per inertial coordinate.
    namespace : str
        ROS namespace prefixed to every relative topic ('/' for none).
    frame_id : str
        ``header.frame_id`` of the state messages.
    qos : mapping, optional
        rosbag2 QoS keys overriding :data:`~.schemas.DEFAULT_QOS` in every
        channel's ``offered_qos_profiles``.
    chunk_interval : float or None
        Wall-clock seconds after which a write closes the open chunk and
        flushes the file (``Writer.flush``); None: only by size and :meth:`flush`.
    metadata : mapping of str to str, optional
        Written as an MCAP metadata record named ``truck_drivetrain`` (not
        ``rosbag2``, which ros2 bag would parse as BagMetadata).
    chunk_size : int
        Bytes of records after which a chunk is closed (default 1 MiB, the
        mcap writer's).
    compression : {'none', 'lz4', 'zstd'}
        Chunk compression; 'none' is rosbag2's default and the fastest.
    topics : mapping, optional
        Topic names for ``joint_states``, ``acceleration`` and ``torque_applied``
        where they are not the defaults (a remapped node passes the names it
        publishes on); relative names are namespaced.
    bulk : bool
        Write blocks of state rows with the bulk path (default); False: every
        message through ``Writer.add_message`` (same records, about 10x slower).

    Attributes
    ----------
    topics : dict
        Absolute topic names of ``joint_states``, ``acceleration``, ``torque_applied``.
    messages_written : dict[str, int]
        Messages written so far, per absolute topic.
    bulk : bool
        True if the bulk path is in use.
    """

    def __init__(self, path, joints: Sequence[str], *, namespace: str = '/',
                 frame_id: str = 'base_link', qos: dict | None = None,
                 chunk_interval: float | None = 1.0, metadata: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20, compression: str = 'none',
                 topics: Mapping[str, str] | None = None, bulk: bool = True):
        from geometry_msgs.msg import AccelStamped
        from mcap import __version__ as mcap_version
        from mcap.writer import CompressionType, Writer
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64

        joints = list(joints) if not isinstance(joints, str) else [joints]
        if not joints or any(not isinstance(j, str) or not j for j in joints) \
                or len(set(joints)) != len(joints):
            raise RecordingError(f'joints {joints!r}: expected distinct non-empty names')
        if not isinstance(frame_id, str):
            raise RecordingError(f'frame_id must be a string, got {frame_id!r}')
        if chunk_interval is not None and not (isinstance(chunk_interval, (int, float))
                                               and math.isfinite(chunk_interval) and chunk_interval > 0):
            raise RecordingError(f'chunk_interval = {chunk_interval!r} s; expected > 0 or None')
        if not isinstance(chunk_size, int) or chunk_size < 1024:
            raise RecordingError(f'chunk_size = {chunk_size!r} bytes; expected an integer >= 1024')
        codecs = {'none': CompressionType.NONE, '': CompressionType.NONE, 'lz4': CompressionType.LZ4,
                  'zstd': CompressionType.ZSTD}
        if compression not in codecs:
            raise RecordingError(f"compression {compression!r}; expected 'none', 'lz4' or 'zstd'")
        if metadata is not None and (not isinstance(metadata, Mapping) or any(
                not isinstance(k, str) or not isinstance(v, str) for k, v in metadata.items())):
            raise RecordingError('metadata must map str to str')
        self.joints = tuple(joints)
        self.namespace = namespace_prefix(namespace)
        self.frame_id = frame_id
        self.chunk_interval = chunk_interval
        self.chunk_size = chunk_size
        self._qos_yaml = qos_profiles_yaml([qos_profile(qos)])
        self.topics = {key: absolute_name(self.namespace, name) for key, name in (
            ('joint_states', JOINT_STATES), ('acceleration', ACCELERATION),
            ('torque_applied', TORQUE_APPLIED))}
        # A node whose topics are remapped passes the names it really publishes on.
        for key, name in (topics or {}).items():
            if key not in self.topics:
                raise RecordingError(f"topics: unknown key '{key}'; expected some of {', '.join(self.topics)}")
            if not isinstance(name, str) or not name.strip('/'):
                raise RecordingError(f'topics[{key!r}] = {name!r}; expected a topic name')
            self.topics[key] = absolute_name(self.namespace, name)
        self.messages_written: dict[str, int] = {}
        self._channel_of = {}   # absolute topic -> (channel id, type name)
        self._names = {}        # topic as given -> absolute name (checked once)
        self._schema_of = {}    # type name -> schema id

        js = JointState()
        js.header.frame_id = frame_id
        js.name = list(joints)
        js.position = [0.0] * len(joints)
        js.velocity = [0.0] * len(joints)
        acc = AccelStamped()
        acc.header.frame_id = frame_id
        templates = [_template(js), _template(acc), _template(Float64())]
        self._float64 = templates[2]

        self.path = Path(path)
        self._lock = threading.Lock()
        self._fh = open(self.path, 'wb')
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=codecs[compression])
        self._w.start(profile='ros2', library=f'truck_drivetrain recording (mcap-python {mcap_version})')
        self._done = [False]   # shared with the finalizer, which must not hold self
        self._finalizer = weakref.finalize(self, Recorder._finish, self._w, self._fh, self._lock,
                                           self._done)
        if metadata:
            self._w.add_metadata('truck_drivetrain', dict(metadata))
        ids = [self._channel(self.topics[k], t[0])
               for k, t in zip(('joint_states', 'acceleration', 'torque_applied'), templates)]
        self._rows = _StateRows(templates, ids, len(self.joints))
        from rclpy.serialization import serialize_message
        self._packets = [Packet(type(m), serialize_message(m), stamp)
                         for m, stamp in ((js, 'header.stamp'), (acc, 'header.stamp'), (Float64(), None))]
        self._packet_offsets = (self._packets[0].offset('position', len(joints)),
                                self._packets[0].offset('velocity', len(joints)),
                                self._packets[1].offset('accel.linear.x'), self._packets[2].offset('data'))
        self._bulk = _BulkRows.attach(self._w) if bulk else None
        self.bulk = self._bulk is not None
        self._encoders = {}   # (topic, field paths) -> a fixed-size message type's row encoder
        self._unflushed_since = None   # monotonic time of the first write after the last flush

    # -- set-up -------------------------------------------------------------------------------
    def _channel(self, topic: str, type_name: str, qos_yaml: str | None = None) -> int:
        known = self._channel_of.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise RecordingError(f'topic {topic} is recorded as {known[1]}, not {type_name}')
            return known[0]
        sid = self._schema_of.get(type_name)
        if sid is None:
            sid = self._schema_of[type_name] = self._w.register_schema(*schema_record(type_name))
        cid = self._w.register_channel(topic, 'cdr', sid,
                                       channel_metadata(type_name, qos_yaml or self._qos_yaml))
        self._channel_of[topic] = (cid, type_name)
        self.messages_written.setdefault(topic, 0)
        return cid

    # -- writing ------------------------------------------------------------------------------
    def _check_open(self):
        if self._done[0]:
            raise RecordingError(f'recorder for {self.path} is closed')

    def _wrote(self):
        """After a write: close the chunk once it has been open `chunk_interval` s of wall time."""
        now = time.monotonic()
        if self._unflushed_since is None:
            self._unflushed_since = now
        elif self.chunk_interval is not None and now - self._unflushed_since >= self.chunk_interval:
            self._w.flush()
            self._unflushed_since = None

    @staticmethod
    def _stamps(stamps_ns) -> np.ndarray:
        s = np.atleast_1d(np.asarray(stamps_ns))
        if s.ndim != 1 or s.size == 0:
            raise RecordingError(f'stamps_ns has shape {s.shape}; expected (N,) with N >= 1')
        if s.dtype.kind == 'f':
            if not np.all(np.isfinite(s)):
                raise RecordingError('stamps_ns holds NaN or inf; expected int64 nanoseconds')
            s = np.rint(s)
        elif s.dtype.kind not in 'iu':
            raise RecordingError(f'stamps_ns has dtype {s.dtype}; expected int64 nanoseconds')
        s = s.astype(np.int64)
        if s.min() < 0 or s.max() >= (2 ** 31) * _NS:
            raise RecordingError(f'stamps_ns out of range [{s.min()}, {s.max()}] ns; expected '
                                 '0 <= stamp < 2**31 s (header.stamp.sec is int32)')
        return s

    def _stamp(self, stamp_ns) -> int:
        """One stamp, ns, checked."""
        if type(stamp_ns) is int and 0 <= stamp_ns < (2 ** 31) * _NS:
            return stamp_ns
        s = self._stamps(stamp_ns)
        if len(s) != 1:
            raise RecordingError(f'stamp_ns has {len(s)} values; expected one')
        return int(s[0])

    def write_states(self, stamps_ns, positions, velocities, acceleration, torque_applied) -> None:
        """Record N simulation states: one message per state topic per row.

        Parameters
        ----------
        stamps_ns : array_like of int, shape (N,)
            Simulation time of each row, ns (>= 0). It becomes header.stamp,
            log_time and publish_time.
        positions, velocities : array_like, shape (N, len(joints))
            Joint angles, rad, and speeds, rad/s. With a scalar stamp: one row,
            shape (len(joints),), written through ``Writer.add_message``.
        acceleration : array_like, shape (N,)
            Vehicle acceleration a = r_d·q11'', m/s².
        torque_applied : array_like, shape (N,)
            Engine torque applied in that step, N·m.
        """
        if np.ndim(stamps_ns) == 0:
            self._write_one(self._stamp(stamps_ns), positions, velocities, acceleration, torque_applied)
            return
        stamps = self._stamps(stamps_ns)
        n, j = len(stamps), len(self.joints)
        arrays = {'positions': (positions, (n, j)), 'velocities': (velocities, (n, j)),
                  'acceleration': (acceleration, (n,)), 'torque_applied': (torque_applied, (n,))}
        checked = []
        for name, (value, shape) in arrays.items():
            arr = np.asarray(value, dtype=np.float64)
            if n == 1 and arr.size == int(np.prod(shape)) and arr.ndim <= 2:
                arr = arr.reshape(shape)   # one row: plain scalars and 1-D vectors
            elif len(shape) == 1 and arr.ndim == 2 and arr.shape[1] == 1:
                arr = arr.reshape(-1)
            if arr.shape != shape:
                raise RecordingError(f'{name} has shape {arr.shape}; expected {shape} '
                                     f'(N={n} stamps, {j} joints: {", ".join(self.joints)})')
            checked.append(arr)
        rows = self._rows.encode(stamps, *checked)
        with self._lock:
            self._check_open()
            if self._bulk is not None:
                self._bulk.add(rows, self._rows.messages, stamps, self.chunk_size)
            else:
                self._add_rows_one_by_one(rows, stamps)
            for topic in self.topics.values():
                self.messages_written[topic] += n
            self._wrote()

    def _write_one(self, stamp, positions, velocities, acceleration, torque_applied):
        """One row (a scalar stamp) through ``Writer.add_message``: the packets of
        :mod:`truck_drivetrain.packets` give its three messages without numpy's per-call cost."""
        j = len(self.joints)
        pos, vel = (np.asarray(x, dtype=np.float64).reshape(-1) for x in (positions, velocities))
        acc, tq = (np.asarray(x, dtype=np.float64).reshape(-1) for x in (acceleration, torque_applied))
        for name, arr, size in (('positions', pos, j), ('velocities', vel, j), ('acceleration', acc, 1),
                                ('torque_applied', tq, 1)):
            if arr.size != size:
                raise RecordingError(f'{name} has {arr.size} values; expected {size} for one row'
                                     + (f' ({", ".join(self.joints)})' if size == j else ''))
        p_js, p_acc, p_tq = self._packets
        o_pos, o_vel, o_acc, o_tq = self._packet_offsets
        with self._lock:   # the packets are shared buffers
            self._check_open()
            p_js.stamp(stamp).put_doubles(o_pos, pos)
            p_js.put_doubles(o_vel, vel)
            p_acc.stamp(stamp).put_double(o_acc, float(acc[0]))
            p_tq.put_double(o_tq, float(tq[0]))
            for (cid, _, _), p in zip(self._rows.messages, self._packets):
                self._w.add_message(cid, stamp, p.bytes(), stamp)
            for topic in self.topics.values():
                self.messages_written[topic] += 1
            self._wrote()

    def _add_rows_one_by_one(self, rows, stamps):
        """The library's own way: ``Writer.add_message`` for every message of every row."""
        add = self._w.add_message
        head = _MSG_HEAD.size
        for row, t in zip(rows, stamps.tolist()):
            for cid, rec, length in self._rows.messages:
                add(cid, t, row[rec + head:rec + head + length].tobytes(), t)

    def write_command(self, topic: str, stamp_ns: int, value: float) -> None:
        """Record a command as received (std_msgs/msg/Float64), NaN and inf included.

        Parameters
        ----------
        topic : str
            'engine/torque' or 'engine/throttle' (relative names are namespaced).
        stamp_ns : int
            Receive time on the simulation clock, ns: log_time = publish_time.
        value : float
            The command's data, N·m or 0..1, exactly as received.
        """
        stamp = self._stamp(stamp_ns)
        full = self._resolve_topic(topic)
        type_name, template, layout = self._float64
        data = bytearray(template)
        struct.pack_into('<d', data, layout.leaves['data'].offset, float(value))
        self._add(full, type_name, stamp, bytes(data), None)

    def write_rows(self, topic: str, template_msg, stamps_ns, values: Mapping[str, Any]) -> None:
        """Record N messages of one fixed-size type in bulk (the HIL plant's topics).

        ``template_msg`` (an rclpy message; its sequences fix the size) is
        copied N times with, per row, header.stamp (if the type has one), log
        and publish time from ``stamps_ns`` (N,) and each leaf of ``values``
        (field path -> array (N,) or (N, k) of float64, e.g. 'position',
        'accel.linear.x') set. Through the state rows' bulk path where it is available.
        """
        stamps = self._stamps(stamps_ns)
        n = len(stamps)
        full = self._resolve_topic(topic)
        key = (full, tuple(values))
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoder(key, *_template(template_msg), {k: np.shape(v)[1:] for k, v in values.items()})
        cid, _, _, length = enc
        raw = self._encode(enc, stamps, values)
        with self._lock:
            self._check_open()
            if self._bulk is not None:
                self._bulk.add(raw, [(cid, 0, length)], stamps, self.chunk_size)
            else:
                head = _MSG_HEAD.size
                for row, t in zip(raw, stamps.tolist()):
                    self._w.add_message(cid, t, row[head:head + length].tobytes(), t)
            self.messages_written[full] += n
            self._wrote()

    def _encoder(self, key, type_name, data, layout, shapes):
        """Rows of one fixed-size message type on one topic: (channel id, dtype, record template, data length).

        ``shapes``: field path -> shape of one row's value (() for a scalar).
        """
        full = key[0]
        with self._lock:
            cid = self._channel(full, type_name)
        head = _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, 0, 0, 0)
        lv = layout.leaves
        body = _MSG_HEAD.size
        names, formats, offsets = ['time'], [('<u8', (2,))], [15]   # log_time, publish_time
        if 'header.stamp.sec' in lv:
            names += ['sec', 'nsec']
            formats += ['<i4', '<u4']
            offsets += [body + lv['header.stamp.sec'].offset, body + lv['header.stamp.nanosec'].offset]
        for name, shape in shapes.items():
            if name not in lv:
                raise RecordingError(f"{type_name} has no field '{name}'")
            names.append(name)
            formats.append(('<f8', shape) if shape else '<f8')
            offsets.append(body + lv[name].offset)
        dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                          'itemsize': len(head) + len(data)})
        enc = self._encoders[key] = (cid, dtype, np.frombuffer(head + data, np.uint8), len(data))
        return enc

    @staticmethod
    def _encode(enc, stamps, values) -> np.ndarray:
        """(N, record bytes) uint8 of N messages from an :meth:`_encoder`."""
        _, dtype, template, _ = enc
        n = len(stamps)
        rows = np.empty(n, dtype=dtype)
        raw = rows.view(np.uint8).reshape(n, -1)
        raw[:] = template
        rows['time'] = stamps.astype(np.uint64)[:, None]
        if 'sec' in dtype.names:
            rows['sec'] = stamps // _NS
            rows['nsec'] = stamps % _NS
        for name, v in values.items():
            rows[name] = np.asarray(v, np.float64)
        return raw

    def write_interleaved(self, order, stamps_ns, positions, velocities, acceleration, torque_applied,
                          command_topics, command_stamps_ns, command_values) -> None:
        """State rows and commands in the order they happened, in one block (a node's recording).

        The same records, in the same order, as :meth:`write_states` for each
        row and :meth:`write_command` for each command, at the state rows'
        bulk cost: a node records a command per tick, and record by record
        that cost 100 µs a tick of the writer thread's GIL.

        Parameters
        ----------
        order : array_like of int, shape (M,)
            -1 for the next state row, j >= 0 for the next command, on ``command_topics[j]``.
        stamps_ns, positions, velocities, acceleration, torque_applied
            The state rows, as :meth:`write_states` takes them (N = count of -1 in ``order``).
        command_topics : sequence of str
        command_stamps_ns, command_values : array_like, shape (number of commands,)
            The commands in the order they are in ``order``: stamp (ns), value (N·m or 0..1).
        """
        order = np.asarray(order, dtype=np.int64)
        is_state = order < 0
        n_states, n_cmds = int(is_state.sum()), int((~is_state).sum())
        cmd_stamps = self._stamps(command_stamps_ns) if n_cmds else np.zeros(0, np.int64)
        cmd_values = np.asarray(command_values, dtype=np.float64).reshape(-1)
        if len(cmd_stamps) != n_cmds or len(cmd_values) != n_cmds:
            raise RecordingError(f'{n_cmds} commands in order; {len(cmd_stamps)} stamps and '
                                 f'{len(cmd_values)} values given')
        if n_states == 0 or n_cmds == 0 or self._bulk is None:
            self._interleaved_one_by_one(order, stamps_ns, positions, velocities, acceleration,
                                         torque_applied, command_topics, cmd_stamps, cmd_values)
            return
        stamps = self._stamps(stamps_ns)
        j = len(self.joints)
        pos = np.asarray(positions, dtype=np.float64).reshape(n_states, j)
        vel = np.asarray(velocities, dtype=np.float64).reshape(n_states, j)
        acc = np.asarray(acceleration, dtype=np.float64).reshape(n_states)
        tq = np.asarray(torque_applied, dtype=np.float64).reshape(n_states)
        if len(stamps) != n_states:
            raise RecordingError(f'{n_states} state rows in order; {len(stamps)} stamps given')
        state_raw = self._rows.encode(stamps, pos, vel, acc, tq)
        width = state_raw.shape[1]
        cmd_order = order[~is_state]
        encoded = []   # (topic, item numbers, raw records)
        for k, topic in enumerate(command_topics):
            pick = np.flatnonzero(cmd_order == k)
            if len(pick) == 0:
                continue
            full = self._resolve_topic(topic)
            key = (full, ('data',))
            enc = self._encoders.get(key) or self._encoder(key, *self._float64, {'data': ()})
            encoded.append((full, enc, pick, self._encode(enc, cmd_stamps[pick], {'data': cmd_values[pick]})))
        sizes = np.full(len(order), width, dtype=np.int64)
        item_of_cmd = np.flatnonzero(~is_state)
        for _, enc, pick, raw in encoded:
            sizes[item_of_cmd[pick]] = raw.shape[1]
        starts = np.zeros(len(order), dtype=np.int64)
        np.cumsum(sizes[:-1], out=starts[1:])
        buf = np.empty(int(sizes.sum()), dtype=np.uint8)
        state_at = starts[is_state]
        buf[state_at[:, None] + np.arange(width)] = state_raw
        t_states = stamps.astype(np.uint64)
        blocks = [(cid, state_at + rec, t_states) for cid, rec, _ in self._rows.messages]
        for full, enc, pick, raw in encoded:
            at = starts[item_of_cmd[pick]]
            buf[at[:, None] + np.arange(raw.shape[1])] = raw
            blocks.append((enc[0], at, cmd_stamps[pick].astype(np.uint64)))
        with self._lock:
            self._check_open()
            self._bulk.add_mixed(buf, blocks, self.chunk_size)
            for topic in self.topics.values():
                self.messages_written[topic] += n_states
            for full, _, pick, _ in encoded:
                self.messages_written[full] += len(pick)
            self._wrote()

    def _interleaved_one_by_one(self, order, stamps_ns, positions, velocities, acceleration,
                                torque_applied, command_topics, cmd_stamps, cmd_values) -> None:
        stamps = np.atleast_1d(np.asarray(stamps_ns))
        j = len(self.joints)
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, j)
        vel = np.asarray(velocities, dtype=np.float64).reshape(-1, j)
        acc = np.asarray(acceleration, dtype=np.float64).reshape(-1)
        tq = np.asarray(torque_applied, dtype=np.float64).reshape(-1)
        r = c = 0
        run = []   # consecutive state rows go together
        for kind in order.tolist() + [None]:
            if kind is not None and kind < 0:
                run.append(r)
                r += 1
                continue
            if run:
                sl = slice(run[0], run[-1] + 1)
                self.write_states(stamps[sl], pos[sl], vel[sl], acc[sl], tq[sl])
                run = []
            if kind is not None:
                self.write_command(command_topics[kind], int(cmd_stamps[c]), float(cmd_values[c]))
                c += 1

    def write_serialized(self, topic: str, type_name: str, stamp_ns: int, data: bytes) -> None:
        """Record one message already serialised as a publisher sends it (CDR; e.g. a Packet's bytes).

        ``type_name`` is its ROS type ('sensor_msgs/msg/JointState'); log_time
        = publish_time = ``stamp_ns``.
        """
        self._add(self._resolve_topic(topic), type_name, self._stamp(stamp_ns), bytes(data), None)

    def write_message(self, topic: str, msg, stamp_ns: int, *, qos: dict | None = None) -> None:
        """Record any rclpy message (e.g. a comfort or diagnostics topic).

        The schema and channel are registered on the topic's first message.
        Serialised by rclpy, then cut to the bytes a publisher sends, padding zeroed
        (:func:`truck_drivetrain.cdr.wire_bytes`; deterministic).

        Parameters
        ----------
        topic : str
            Topic name (relative names are namespaced).
        msg : rclpy message instance
        stamp_ns : int
            log_time = publish_time, ns.
        qos : mapping, optional
            QoS keys for this channel's ``offered_qos_profiles`` (first use only).
        """
        from rclpy.serialization import serialize_message
        stamp = self._stamp(stamp_ns)
        full = self._resolve_topic(topic)
        try:
            type_name = msgdefs.type_name_of(msg)
        except msgdefs.MessageDefinitionError as exc:
            raise RecordingError(str(exc)) from None
        data = serialize_message(msg)
        try:
            data = cdr.wire_bytes(type(msg), data)
        except cdr.CdrError:
            pass  # a type the walker cannot follow (wstring): rclpy's bytes as they are
        self._add(full, type_name, stamp, data, qos_profiles_yaml([qos_profile(qos)]) if qos else None)

    def _resolve_topic(self, topic: str) -> str:
        full = self._names.get(topic)
        if full is None:
            full = self._names[topic] = absolute_name(self.namespace, topic)
        return full

    def _add(self, topic, type_name, stamp, data, qos_yaml):
        with self._lock:
            self._check_open()
            cid = self._channel(topic, type_name, qos_yaml)
            self._w.add_message(cid, stamp, data, stamp)
            self.messages_written[topic] += 1
            self._wrote()

    def flush(self) -> None:
        """Close the open chunk and write it to the OS: a SIGKILL after this loses nothing."""
        with self._lock:
            if not self._done[0]:
                self._w.flush()
                self._unflushed_since = None

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        self._finalizer()

    @staticmethod
    def _finish(writer, fh, lock, done):
        """Finish the file (also at interpreter exit, or when a forgotten recorder is collected)."""
        with lock:
            if done[0]:
                return
            done[0] = True
            try:
                writer.finish()
            finally:
                fh.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._done[0]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
