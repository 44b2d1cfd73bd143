"""rosbag2-layout MCAP recordings: a fast writer and a tolerant, fast reader.

Writing (:class:`Recorder`) produces what rosbag2's MCAP storage in Jazzy
writes, so ``ros2 bag info/play``, Foxglove and PlotJuggler open the file:
profile ``ros2``; one schema per type (``pkg/msg/Type``, ``ros2msg``, the full
definition text, :mod:`truck_drivetrain.msgdefs`); channels with message
encoding ``cdr`` and the metadata ``offered_qos_profiles`` (rosbag2's
version-9 YAML) and ``topic_type_hash``; message sequence 0; chunks
uncompressed (rosbag2's default) with message indexes, chunk indexes,
statistics and summary as the ``mcap`` writer lays them out.

The state topics are encoded in bulk: a template message serialised once by
rclpy fixes the layout (joint names, frame id), :mod:`truck_drivetrain.cdr`
finds the numeric fields' offsets, and numpy patches the values of N rows at
once into N whole MCAP message records.  The bytes are those a Fast DDS
publisher sends (and ``ros2 bag record`` stores): rclpy's serialisation at
every content byte, without the tail of rclpy's size estimate, padding zero
(:func:`truck_drivetrain.cdr.wire_bytes`), so identical runs give identical
files.  Records other than messages and
message indexes are built by ``mcap.records``.  A chunk is closed and handed to
the OS at least every `chunk_interval` seconds of wall time, so a process
killed with SIGKILL loses at most that much.

Reading (:class:`BagReader`) takes any rosbag2 MCAP file.  It walks the
records itself (numba) over a memory map, so a file without footer (a
killed recorder) yields every complete chunk and says what it lost.  Signals
of fixed-layout messages are decoded straight from the CDR bytes with numpy;
messages whose layout differs fall back to rclpy deserialisation.
"""
from __future__ import annotations

import math
import mmap
import os
import re
import struct
import threading
import time
import weakref
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np
import yaml
from numba import njit

from . import cdr, msgdefs

__all__ = ['Recorder', 'RecordingError', 'BagError', 'BagReader', 'TopicInfo', 'Signal',
           'read_signal', 'parse_signal_spec', 'DEFAULT_QOS', 'qos_profiles_yaml',
           'JOINT_STATES', 'ACCELERATION', 'TORQUE_APPLIED']

#: relative topic names of the recorded state (shared/INTERFACE.md)
JOINT_STATES = 'drivetrain/joint_states'
ACCELERATION = 'vehicle/acceleration'
TORQUE_APPLIED = 'engine/torque_applied'

_MAGIC = b'\x89MCAP0\r\n'
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_DATA_END = 7, 15
_MSG_HEAD = struct.Struct('<BQHIQQ')  # opcode, length, channel, sequence, log_time, publish_time
_MSG_HEAD_LEN = _MSG_HEAD.size        # 31 bytes before a message's data
_INDEX_HEAD = struct.Struct('<BQHI')
_NS = 1_000_000_000

# rmw's infinite duration, as rosbag2 records what a Fast DDS publisher offers
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
#: the QoS profile recorded for every topic unless told otherwise: what an rclpy
#: publisher with depth 10 offers (rosbag2 version-9 form)
DEFAULT_QOS = {
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': dict(_INFINITE), 'lifespan': dict(_INFINITE), 'liveliness': 'automatic',
    'liveliness_lease_duration': dict(_INFINITE), 'avoid_ros_namespace_conventions': False,
}
_QOS_CHOICES = {
    'history': ('keep_last', 'keep_all', 'system_default', 'unknown'),
    'reliability': ('reliable', 'best_effort', 'system_default', 'best_available', 'unknown'),
    'durability': ('volatile', 'transient_local', 'system_default', 'best_available', 'unknown'),
    'liveliness': ('automatic', 'manual_by_topic', 'system_default', 'best_available', 'unknown'),
}
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


class RecordingError(ValueError):
    """Bad input to the :class:`Recorder` (shapes, stamps, names); the message says which."""


class BagError(Exception):
    """A bag that cannot be read as asked: missing, not MCAP, no such topic or field."""


# --------------------------------------------------------------------------------------------
# QoS and names
# --------------------------------------------------------------------------------------------

def _duration(name, value):
    if isinstance(value, Mapping):
        try:
            sec, nsec = int(value['sec']), int(value['nsec'])
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"QoS {name} = {value!r}: expected {{sec: int, nsec: int}}") from None
    elif isinstance(value, str) and value == 'infinite':
        return dict(_INFINITE)
    elif isinstance(value, (int, float)) and math.isfinite(value) and value >= 0:
        sec, nsec = int(value), int(round((value - int(value)) * _NS))
    else:
        raise RecordingError(f"QoS {name} = {value!r}: expected {{sec, nsec}}, seconds >= 0 or 'infinite'")
    if sec < 0 or not 0 <= nsec < _NS:
        raise RecordingError(f'QoS {name} = {value!r}: sec must be >= 0 and nsec in [0, 1e9)')
    return {'sec': sec, 'nsec': nsec}


def _qos_profile(qos) -> dict:
    """DEFAULT_QOS updated by `qos` (a mapping of rosbag2 QoS keys), validated."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT_QOS.items()}
    if qos is None:
        return out
    if not isinstance(qos, Mapping):
        raise RecordingError(f'qos must be a mapping of QoS keys, got {type(qos).__name__}')
    for key, value in qos.items():
        if key not in out:
            raise RecordingError(f"unknown QoS key {key!r}; expected one of {', '.join(DEFAULT_QOS)}")
        if key in _QOS_CHOICES:
            if value not in _QOS_CHOICES[key]:
                raise RecordingError(f"QoS {key} = {value!r}; expected one of {', '.join(_QOS_CHOICES[key])}")
            out[key] = value
        elif key in _QOS_DURATIONS:
            out[key] = _duration(key, value)
        elif key == 'depth':
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise RecordingError(f'QoS depth = {value!r}; expected an integer >= 0')
            out[key] = value
        else:
            if not isinstance(value, bool):
                raise RecordingError(f'QoS {key} = {value!r}; expected true or false')
            out[key] = value
    return out


def qos_profiles_yaml(profiles: Sequence[Mapping]) -> str:
    """The ``offered_qos_profiles`` channel metadata: a YAML sequence as rosbag2 (v9) dumps it.

    Parameters
    ----------
    profiles : sequence of mapping
        QoS profiles with the keys of :data:`DEFAULT_QOS` (enums as strings,
        durations as ``{sec, nsec}``).
    """
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False,
                          default_flow_style=False).rstrip('\n')


_NAME_TOKEN = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')


def _absolute(namespace: str, name: str) -> str:
    """`name` resolved in `namespace` (absolute names stay), checked as a ROS 2 topic name."""
    if not isinstance(name, str) or not name.strip('/'):
        raise RecordingError(f'topic name {name!r} is empty')
    full = name if name.startswith('/') else namespace.rstrip('/') + '/' + name
    tokens = full[1:].split('/')
    if full.endswith('/') or any(not _NAME_TOKEN.match(t) for t in tokens):
        raise RecordingError(f"topic name {full!r} is not a valid ROS 2 name (tokens of letters, digits "
                             "and '_', not starting with a digit, separated by single '/')")
    return full


def _namespace(ns: str) -> str:
    if not isinstance(ns, str):
        raise RecordingError(f'namespace must be a string, got {ns!r}')
    ns = '/' + ns.strip('/')
    if ns != '/':
        _absolute('/', ns)
    return ns if ns.endswith('/') else ns + '/'


# --------------------------------------------------------------------------------------------
# The MCAP file: mcap.records for the structure, numpy for message and index records
# --------------------------------------------------------------------------------------------

class _McapFile:
    """A chunked MCAP writer laid out exactly as ``mcap.writer.Writer`` does.

    Schemas and channels go into the open chunk, as mcap's writer puts them;
    a chunk is followed by one message index per channel; the summary repeats
    schemas and channels, then statistics, chunk indexes, (empty) attachment
    and metadata indexes and the summary offsets.  Unlike mcap's writer it
    accepts whole blocks of message records built by numpy, which is what
    makes bulk recording cheap.
    """

    def __init__(self, path, *, chunk_size: int, compression: str, library: str):
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header
        self._RecordBuilder = RecordBuilder
        self.path = str(path)
        self._f = open(path, 'wb')
        self.lock = threading.Lock()
        self.closed = False
        self._chunk_size = int(chunk_size)
        self._compression = compression
        if compression == 'zstd':
            import zstandard
            self._compress = zstandard.ZstdCompressor().compress
        elif compression == 'lz4':
            import lz4.frame
            self._compress = lz4.frame.compress
        elif compression in ('', 'none'):
            self._compression, self._compress = '', None
        else:
            raise RecordingError(f"compression {compression!r}; expected 'none', 'lz4' or 'zstd'")
        self._pos = 0
        self._schemas = {}       # id -> mcap Schema
        self._channels = {}      # id -> mcap Channel
        self._chunk_indexes = []
        self._metadata_indexes = []
        self._stats_counts = {}  # channel id -> messages, in order of first message
        self._n_messages = 0
        self._t_start = 0
        self._t_end = 0
        self._n_chunks = 0
        self._reset_chunk()
        self._write(_MAGIC)
        b = RecordBuilder()
        Header(profile='ros2', library=library).write(b)
        self._write(b.end())

    # -- plumbing -----------------------------------------------------------------------------
    def _write(self, data):
        self._f.write(data)
        self._pos += len(data)

    def _reset_chunk(self):
        self._parts = []
        self._chunk_len = 0
        self._chunk_msgs = 0
        self._chunk_tmin = 0
        self._chunk_tmax = 0
        self._chunk_index = {}   # channel id -> list of (log_times, offsets) arrays
        self.chunk_opened = None  # monotonic time of the chunk's first message

    def _append(self, data, nbytes):
        self._parts.append(data)
        self._chunk_len += nbytes

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema
        sid = len(self._schemas) + 1
        s = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._schemas[sid] = s
        b = self._RecordBuilder()
        s.write(b)
        raw = b.end()
        self._append(raw, len(raw))
        return sid

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict) -> int:
        from mcap.records import Channel
        cid = len(self._channels) + 1
        c = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                    metadata=dict(metadata))
        self._channels[cid] = c
        b = self._RecordBuilder()
        c.write(b)
        raw = b.end()
        self._append(raw, len(raw))
        return cid

    def add_metadata(self, name: str, data: Mapping[str, str]):
        from mcap.records import Metadata, MetadataIndex
        self.finalize_chunk()
        b = self._RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(b)
        raw = b.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(raw), name=name))
        self._write(raw)

    def _account(self, channel_id, n, tmin, tmax):
        if self._chunk_msgs == 0:
            self._chunk_tmin, self._chunk_tmax = tmin, tmax
            self.chunk_opened = time.monotonic()
        else:
            self._chunk_tmin = min(self._chunk_tmin, tmin)
            self._chunk_tmax = max(self._chunk_tmax, tmax)
        if self._n_messages == 0:
            self._t_start, self._t_end = tmin, tmax
        else:
            self._t_start = min(self._t_start, tmin)
            self._t_end = max(self._t_end, tmax)
        self._chunk_msgs += n
        self._n_messages += n
        self._stats_counts[channel_id] = self._stats_counts.get(channel_id, 0) + n

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes):
        """One message record (the per-message path: commands, other topics)."""
        offset = self._chunk_len
        head = _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), channel_id, 0, log_time, publish_time)
        self._append(head, _MSG_HEAD_LEN)
        self._append(data, len(data))
        idx = self._chunk_index.setdefault(channel_id, [])
        idx.append((log_time, offset))
        self._account(channel_id, 1, log_time, log_time)
        if self._chunk_len > self._chunk_size:
            self.finalize_chunk()

    def add_row(self, row: bytes, layout: Sequence[tuple[int, int]], log_time: int):
        """One row of records (see :meth:`add_rows`) from plain bytes."""
        base = self._chunk_len
        self._parts.append(row)
        self._chunk_len += len(row)
        index = self._chunk_index
        counts = self._stats_counts
        for cid, off in layout:
            entry = (log_time, base + off)
            try:
                index[cid].append(entry)
            except KeyError:
                index[cid] = [entry]
            counts[cid] = counts.get(cid, 0) + 1
        n = len(layout)
        if self._chunk_msgs == 0:
            self._chunk_tmin = self._chunk_tmax = log_time
            self.chunk_opened = time.monotonic()
        elif log_time < self._chunk_tmin:
            self._chunk_tmin = log_time
        elif log_time > self._chunk_tmax:
            self._chunk_tmax = log_time
        if self._n_messages == 0:
            self._t_start = self._t_end = log_time
        elif log_time < self._t_start:
            self._t_start = log_time
        elif log_time > self._t_end:
            self._t_end = log_time
        self._chunk_msgs += n
        self._n_messages += n
        if self._chunk_len > self._chunk_size:
            self.finalize_chunk()

    def add_rows(self, rows: np.ndarray, layout: Sequence[tuple[int, int]], log_times: np.ndarray):
        """A block of message records: `rows` (N, R) uint8, each row R bytes holding one
        record per (channel id, offset in row) of `layout`, all with log time `log_times`."""
        n, width = rows.shape
        start = 0
        while start < n:
            room = max(1, (self._chunk_size - self._chunk_len) // width + 1)
            stop = min(n, start + room)
            block = rows[start:stop]
            t = log_times[start:stop]
            base = self._chunk_len
            self._append(block, block.nbytes)
            rel = np.arange(stop - start, dtype=np.uint64) * np.uint64(width)
            tmin, tmax = int(t.min()), int(t.max())
            for cid, off in layout:
                self._chunk_index.setdefault(cid, []).append((t, rel + np.uint64(base + off)))
                self._account(cid, stop - start, tmin, tmax)
            if self._chunk_len > self._chunk_size:
                self.finalize_chunk()
            start = stop

    def _message_indexes(self, base_offset):
        parts, offsets = [], {}
        pos = base_offset
        for cid, entries in self._chunk_index.items():
            logs, offs, run = [], [], []
            for lg, of in entries:
                if isinstance(lg, np.ndarray):
                    if run:
                        logs.append(np.array([r[0] for r in run], dtype=np.uint64))
                        offs.append(np.array([r[1] for r in run], dtype=np.uint64))
                        run = []
                    logs.append(lg)
                    offs.append(of)
                else:
                    run.append((lg, of))
            if run:
                logs.append(np.array([r[0] for r in run], dtype=np.uint64))
                offs.append(np.array([r[1] for r in run], dtype=np.uint64))
            pairs = np.empty((sum(len(x) for x in logs), 2), dtype='<u8')
            pairs[:, 0] = np.concatenate(logs)
            pairs[:, 1] = np.concatenate(offs)
            head = _INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + pairs.nbytes, cid, pairs.nbytes)
            offsets[cid] = pos
            parts.append(head)
            parts.append(pairs.tobytes())
            pos += len(head) + pairs.nbytes
        return b''.join(parts), offsets

    def finalize_chunk(self):
        """Write the open chunk (if it holds a message) and its message indexes."""
        from mcap.records import ChunkIndex
        if self._chunk_msgs == 0:
            return
        data = b''.join(self._parts)
        crc = zlib.crc32(data)
        payload = self._compress(data) if self._compress else data
        head = struct.pack('<BQQQQI', _OP_CHUNK, 8 + 8 + 8 + 4 + 4 + len(self._compression) + 8
                           + len(payload), self._chunk_tmin, self._chunk_tmax, len(data), crc)
        comp = self._compression.encode()
        chunk_start = self._pos
        self._write(head + struct.pack('<I', len(comp)) + comp + struct.pack('<Q', len(payload)))
        self._write(payload)
        chunk_length = self._pos - chunk_start
        index_bytes, index_offsets = self._message_indexes(self._pos)
        self._write(index_bytes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_tmin, message_end_time=self._chunk_tmax,
            chunk_start_offset=chunk_start, chunk_length=chunk_length,
            message_index_offsets=index_offsets, message_index_length=len(index_bytes),
            compression=self._compression, compressed_size=len(payload),
            uncompressed_size=len(data)))
        self._n_chunks += 1
        self._reset_chunk()

    def flush(self):
        """Close the open chunk and hand everything to the OS (survives SIGKILL, not power loss)."""
        self.finalize_chunk()
        self._f.flush()

    def finish(self):
        """Summary and footer (the ``mcap`` writer's layout), then close the file."""
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset
        if self.closed:
            return
        self.closed = True
        try:
            self.finalize_chunk()
            b = self._RecordBuilder()
            DataEnd(data_section_crc=0).write(b)
            self._write(b.end())
            summary_start = self._pos
            s = self._RecordBuilder()
            offsets = []

            def group(opcode, records):
                start = s.count
                for r in records:
                    r.write(s)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                             group_length=s.count - start))

            group(Opcode.SCHEMA, self._schemas.values())
            group(Opcode.CHANNEL, self._channels.values())
            group(Opcode.STATISTICS, [Statistics(
                message_count=self._n_messages, schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=0,
                metadata_count=len(self._metadata_indexes), chunk_count=self._n_chunks,
                message_start_time=self._t_start, message_end_time=self._t_end,
                channel_message_counts=dict(self._stats_counts))])
            group(Opcode.CHUNK_INDEX, self._chunk_indexes)
            group(Opcode.ATTACHMENT_INDEX, [])
            group(Opcode.METADATA_INDEX, self._metadata_indexes)
            summary_offset_start = summary_start + s.count
            for o in offsets:
                o.write(s)
            summary = s.end()
            crc = zlib.crc32(summary)
            crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, summary_start, summary_offset_start),
                             crc)
            self._write(summary)
            b = self._RecordBuilder()
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                   summary_crc=crc).write(b)
            self._write(b.end())
            self._write(_MAGIC)
        finally:
            self._f.close()

    @staticmethod
    def close_quietly(f):
        """Finalizer: finish a writer its owner forgot to close (interpreter exit, GC)."""
        with f.lock:
            if not f.closed:
                f.finish()


# --------------------------------------------------------------------------------------------
# Recorder
# --------------------------------------------------------------------------------------------

@dataclass
class _Template:
    """A message's serialised bytes with padding zeroed, and its numeric fields' offsets."""
    type_name: str
    data: bytes
    layout: cdr.Layout


def _template(msg) -> _Template:
    from rclpy.serialization import serialize_message
    cls = type(msg)
    zeroed = cdr.wire_bytes(cls, serialize_message(msg))
    return _Template(msgdefs.type_name_of(cls), zeroed, cdr.walk(cls, zeroed))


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
        rosbag2 QoS keys overriding :data:`DEFAULT_QOS` in every channel's
        ``offered_qos_profiles``.
    chunk_interval : float or None
        Wall-clock seconds after which a write closes the open chunk and
        flushes the file; None: only by size and :meth:`flush`.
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

    Attributes
    ----------
    topics : dict
        Absolute topic names of ``joint_states``, ``acceleration``, ``torque_applied``.
    messages_written : dict[str, int]
        Messages written so far, per absolute topic.
    """

    def __init__(self, path, joints: Sequence[str], *, namespace: str = '/',
                 frame_id: str = 'base_link', qos: dict | None = None,
                 chunk_interval: float | None = 1.0, metadata: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20, compression: str = 'none',
                 topics: Mapping[str, str] | None = None):
        from geometry_msgs.msg import AccelStamped
        from mcap import __version__ as mcap_version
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
        if metadata is not None and (not isinstance(metadata, Mapping) or any(
                not isinstance(k, str) or not isinstance(v, str) for k, v in metadata.items())):
            raise RecordingError('metadata must map str to str')
        self.joints = tuple(joints)
        self.namespace = _namespace(namespace)
        self.frame_id = frame_id
        self.chunk_interval = chunk_interval
        self._qos_yaml = qos_profiles_yaml([_qos_profile(qos)])
        self.topics = {
            'joint_states': _absolute(self.namespace, JOINT_STATES),
            'acceleration': _absolute(self.namespace, ACCELERATION),
            'torque_applied': _absolute(self.namespace, TORQUE_APPLIED),
        }
        # A node whose topics are remapped passes the names it really publishes on.
        for key, name in (topics or {}).items():
            if key not in self.topics:
                raise RecordingError(f"topics: unknown key '{key}'; expected some of {', '.join(self.topics)}")
            if not isinstance(name, str) or not name.strip('/'):
                raise RecordingError(f'topics[{key!r}] = {name!r}; expected a topic name')
            self.topics[key] = _absolute(self.namespace, name)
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
        self._templates = [_template(js), _template(acc), _template(Float64())]
        self._float64 = self._templates[2]

        self.path = Path(path)
        self._f = _McapFile(self.path, chunk_size=chunk_size, compression=compression,
                            library=f'truck_drivetrain recording (mcap-python {mcap_version})')
        self._finalizer = weakref.finalize(self, _McapFile.close_quietly, self._f)
        if metadata:
            self._f.add_metadata('truck_drivetrain', metadata)
        ids = [self._channel(self.topics[k], t.type_name)
               for k, t in zip(('joint_states', 'acceleration', 'torque_applied'), self._templates)]
        self._build_rows(ids)

    # -- set-up -------------------------------------------------------------------------------
    def _channel(self, topic: str, type_name: str, qos_yaml: str | None = None) -> int:
        known = self._channel_of.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise RecordingError(f'topic {topic} is recorded as {known[1]}, not {type_name}')
            return known[0]
        sid = self._schema_of.get(type_name)
        if sid is None:
            sid = self._f.add_schema(type_name, 'ros2msg', msgdefs.full_definition(type_name).encode())
            self._schema_of[type_name] = sid
        cid = self._f.add_channel(topic, 'cdr', sid, {
            'offered_qos_profiles': qos_yaml or self._qos_yaml,
            'topic_type_hash': msgdefs.type_hash(type_name)})
        self._channel_of[topic] = (cid, type_name)
        self.messages_written.setdefault(topic, 0)
        return cid

    def _build_rows(self, channel_ids):
        """The record layout of one row (joint_states, acceleration, torque_applied) as a
        structured dtype over a byte template, so N rows are filled by a few numpy assignments."""
        names, formats, offsets = [], [], []
        template = bytearray()
        self._row_layout = []
        j = len(self.joints)
        for k, (cid, t) in enumerate(zip(channel_ids, self._templates)):
            rec = len(template)
            template += _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(t.data), cid, 0, 0, 0)
            data = len(template)
            template += t.data
            self._row_layout.append((cid, rec))
            names.append(f'time{k}')
            formats.append(('<u8', (2,)))          # log_time, publish_time
            offsets.append(rec + 15)
            if 'header.stamp.sec' in t.layout.leaves:
                names += [f'sec{k}', f'nsec{k}']
                formats += ['<i4', '<u4']
                offsets += [data + t.layout.leaves['header.stamp.sec'].offset,
                            data + t.layout.leaves['header.stamp.nanosec'].offset]
        lv = self._templates[0].layout.leaves
        lv1 = self._templates[1].layout.leaves
        lv2 = self._templates[2].layout.leaves
        d0, d1, d2 = (self._row_layout[k][1] + _MSG_HEAD_LEN for k in range(3))
        names += ['position', 'velocity', 'a', 'torque']
        formats += [('<f8', (j,)), ('<f8', (j,)), '<f8', '<f8']
        offsets += [d0 + lv['position'].offset, d0 + lv['velocity'].offset,
                    d1 + lv1['accel.linear.x'].offset, d2 + lv2['data'].offset]
        self._row_dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                                    'itemsize': len(template)})
        self._row_template = np.frombuffer(bytes(template), dtype=np.uint8)
        # The N=1 path packs a whole row in one struct call: the constant bytes between
        # the variable fields ride along as 's' items.
        expected = ['time0', 'sec0', 'nsec0', 'position', 'velocity', 'time1', 'sec1', 'nsec1', 'a',
                    'time2', 'torque']
        by_offset = sorted(names, key=lambda nm: self._row_dtype.fields[nm][1])
        assert by_offset == expected, by_offset
        fmt, consts, pos = '<', [], 0
        for name in by_offset:
            dt, off = self._row_dtype.fields[name][0], self._row_dtype.fields[name][1]
            code = {'u8': 'Q', 'i4': 'i', 'u4': 'I', 'f8': 'd'}[dt.base.str[1:]]
            count = int(np.prod(dt.shape)) if dt.shape else 1
            if name.startswith('nsec'):
                assert off == pos  # nanosec follows sec directly: no constant between
            else:
                consts.append(bytes(template[pos:off]))
                fmt += f'{off - pos}s'
            fmt += code * count
            pos = off + dt.itemsize
        consts.append(bytes(template[pos:]))
        fmt += f'{len(template) - pos}s'
        self._row_struct, self._row_consts = struct.Struct(fmt), tuple(consts)
        assert self._row_struct.size == len(template) and len(consts) == 10

    # -- writing ------------------------------------------------------------------------------
    def _resolve_topic(self, topic: str) -> str:
        full = self._names.get(topic)
        if full is None:
            full = self._names[topic] = _absolute(self.namespace, topic)
        return full

    def _check_open(self):
        if self._f.closed:
            raise RecordingError(f'recorder for {self.path} is closed')

    def _maybe_flush(self):
        opened = self._f.chunk_opened
        if (self.chunk_interval is not None and opened is not None
                and time.monotonic() - opened >= self.chunk_interval):
            self._f.flush()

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
        """One stamp, ns, checked (the common case, a Python int, without numpy)."""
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
            Joint angles, rad, and speeds, rad/s.
        acceleration : array_like, shape (N,)
            Vehicle acceleration a = r_d·q11'', m/s².
        torque_applied : array_like, shape (N,)
            Engine torque applied in that step, N·m.
        """
        try:
            single = len(stamps_ns) == 1
        except TypeError:   # a scalar stamp: one row
            single = True
        if single:
            self._write_one(stamps_ns, positions, velocities, acceleration, torque_applied)
            return
        stamps = self._stamps(stamps_ns)
        n = len(stamps)
        pos = np.asarray(positions, dtype=np.float64)
        vel = np.asarray(velocities, dtype=np.float64)
        acc = np.asarray(acceleration, dtype=np.float64).reshape(-1)
        tq = np.asarray(torque_applied, dtype=np.float64).reshape(-1)
        self._check_shapes(n, pos, vel, acc, tq)
        sec = stamps // _NS
        nsec = stamps - sec * _NS
        rows = np.empty(n, dtype=self._row_dtype)
        raw = rows.view(np.uint8).reshape(n, -1)
        raw[:] = self._row_template
        t = stamps.astype(np.uint64)
        for k in range(3):
            rows[f'time{k}'] = t[:, None]
        for k in (0, 1):
            rows[f'sec{k}'] = sec
            rows[f'nsec{k}'] = nsec
        rows['position'] = pos
        rows['velocity'] = vel
        rows['a'] = acc
        rows['torque'] = tq
        with self._f.lock:
            self._check_open()
            self._f.add_rows(raw, self._row_layout, t)
            for topic in self.topics.values():
                self.messages_written[topic] += n
            self._maybe_flush()

    def _check_shapes(self, n, pos, vel, acc, tq):
        j = len(self.joints)
        for name, arr, shape in (('positions', pos, (n, j)), ('velocities', vel, (n, j)),
                                 ('acceleration', acc, (n,)), ('torque_applied', tq, (n,))):
            if arr.shape != shape:
                raise RecordingError(f'{name} has shape {arr.shape}; expected {shape} '
                                     f'(N={n} stamps, {j} joints: {", ".join(self.joints)})')

    @staticmethod
    def _scalar(x, name) -> float:
        if type(x) is float:
            return x
        arr = np.asarray(x, dtype=np.float64).reshape(-1)
        if arr.shape != (1,):
            raise RecordingError(f'{name} has shape {np.shape(x)}; expected (1,) for one row')
        return float(arr[0])

    def _vector(self, x, name) -> list:
        if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (len(self.joints),):
            return x.tolist()
        arr = np.asarray(x, dtype=np.float64)
        if arr.size != len(self.joints) or arr.ndim > 2:
            raise RecordingError(f'{name} has shape {arr.shape}; expected (1, {len(self.joints)}) '
                                 f'for one row ({", ".join(self.joints)})')
        return arr.reshape(-1).tolist()

    def _write_one(self, stamps_ns, positions, velocities, acceleration, torque_applied):
        """One row without numpy's per-call overhead: a node at 1 kHz calls this."""
        stamp = self._stamp(stamps_ns)
        pos = self._vector(positions, 'positions')
        vel = self._vector(velocities, 'velocities')
        acc = self._scalar(acceleration, 'acceleration')
        tq = self._scalar(torque_applied, 'torque_applied')
        sec, nsec = divmod(stamp, _NS)
        k = self._row_consts
        row = self._row_struct.pack(k[0], stamp, stamp, k[1], sec, nsec, k[2], *pos, k[3], *vel,
                                    k[4], stamp, stamp, k[5], sec, nsec, k[6], acc,
                                    k[7], stamp, stamp, k[8], tq, k[9])
        with self._f.lock:
            self._check_open()
            self._f.add_row(row, self._row_layout, stamp)
            for topic in self.topics.values():
                self.messages_written[topic] += 1
            self._maybe_flush()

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
        data = bytearray(self._float64.data)
        struct.pack_into('<d', data, self._float64.layout.leaves['data'].offset, float(value))
        with self._f.lock:
            self._check_open()
            cid = self._channel(full, self._float64.type_name)
            self._f.add_message(cid, stamp, stamp, bytes(data))
            self.messages_written[full] += 1
            self._maybe_flush()

    def write_rows(self, topic: str, template_msg, stamps_ns, values: Mapping[str, Any]) -> None:
        """Record N messages of one fixed-size type in bulk (the HIL plant's topics).

        ``template_msg`` (an rclpy message; its sequences fix the size) is
        copied N times with, per row, header.stamp (if the type has one), log
        and publish time from ``stamps_ns`` (N,) and each leaf of ``values``
        (field path -> array (N,) or (N, k) of float64, e.g. 'position',
        'accel.linear.x') set.
        """
        stamps = self._stamps(stamps_ns)
        n = len(stamps)
        full = self._resolve_topic(topic)
        key = (full, tuple(values))
        cached = getattr(self, '_bulk', {}).get(key)
        if cached is None:
            t = _template(template_msg)
            with self._f.lock:
                cid = self._channel(full, t.type_name)
            head = _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(t.data), cid, 0, 0, 0)
            lv = t.layout.leaves
            names, formats, offsets = ['time'], [('<u8', (2,))], [15]   # log_time, publish_time
            if 'header.stamp.sec' in lv:
                names += ['sec', 'nsec']
                formats += ['<i4', '<u4']
                offsets += [_MSG_HEAD_LEN + lv['header.stamp.sec'].offset,
                            _MSG_HEAD_LEN + lv['header.stamp.nanosec'].offset]
            for name, v in values.items():
                if name not in lv:
                    raise RecordingError(f"{t.type_name} has no field '{name}'")
                shape = np.shape(v)[1:]
                names.append(name)
                formats.append(('<f8', shape) if shape else '<f8')
                offsets.append(_MSG_HEAD_LEN + lv[name].offset)
            dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                              'itemsize': len(head) + len(t.data)})
            cached = (cid, dtype, np.frombuffer(head + t.data, np.uint8))
            if not hasattr(self, '_bulk'):
                self._bulk = {}
            self._bulk[key] = cached
        cid, dtype, template = cached
        rows = np.empty(n, dtype=dtype)
        raw = rows.view(np.uint8).reshape(n, -1)
        raw[:] = template
        t = stamps.astype(np.uint64)
        rows['time'] = t[:, None]
        if 'sec' in dtype.names:
            rows['sec'] = stamps // _NS
            rows['nsec'] = stamps % _NS
        for name, v in values.items():
            rows[name] = np.asarray(v, np.float64)
        with self._f.lock:
            self._check_open()
            self._f.add_rows(raw, [(cid, 0)], t)
            self.messages_written[full] += n
            self._maybe_flush()

    def write_serialized(self, topic: str, type_name: str, stamp_ns: int, data: bytes) -> None:
        """Record one message already serialised as a publisher sends it (CDR; e.g. a Packet's bytes).

        ``type_name`` is its ROS type ('sensor_msgs/msg/JointState'); log_time
        = publish_time = ``stamp_ns``.
        """
        stamp = self._stamp(stamp_ns)
        full = self._resolve_topic(topic)
        with self._f.lock:
            self._check_open()
            cid = self._channel(full, type_name)
            self._f.add_message(cid, stamp, stamp, bytes(data))
            self.messages_written[full] += 1
            self._maybe_flush()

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
        qos_yaml = qos_profiles_yaml([_qos_profile(qos)]) if qos is not None else None
        with self._f.lock:
            self._check_open()
            cid = self._channel(full, type_name, qos_yaml)
            self._f.add_message(cid, stamp, stamp, data)
            self.messages_written[full] += 1
            self._maybe_flush()

    def flush(self) -> None:
        """Close the open chunk and write it to the OS: a SIGKILL after this loses nothing."""
        with self._f.lock:
            if not self._f.closed:
                self._f.flush()

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        self._finalizer()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._f.closed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# --------------------------------------------------------------------------------------------
# Reading: record scanning (numba), topics, signals
# --------------------------------------------------------------------------------------------

@njit(cache=True)
def _le64(buf, p):
    """Little-endian u64 at p as int64; negative if the top bit is set (never a sane length)."""
    v = np.int64(0)
    for k in range(8):
        v |= np.int64(buf[p + k]) << np.int64(8 * k)
    return v


@njit(cache=True)
def _scan_records(buf, start, end):
    """Records in buf[start:end]: opcodes, body offsets, body lengths, and where it stopped.

    Stops at the first record that is incomplete or impossible (opcode 0, a
    length past the end) and after a footer; the stop position tells the caller
    whether the walk reached `end` cleanly.
    """
    n = 0
    pos = start
    while pos + 9 <= end:
        op = buf[pos]
        length = _le64(buf, pos + 1)
        if op == 0 or length < 0 or length > end - pos - 9:
            break
        n += 1
        pos += 9 + length
        if op == 2:
            break
    ops = np.empty(n, np.uint8)
    offs = np.empty(n, np.int64)
    lens = np.empty(n, np.int64)
    pos = start
    for i in range(n):
        ops[i] = buf[pos]
        length = _le64(buf, pos + 1)
        offs[i] = pos + 9
        lens[i] = length
        pos += 9 + length
    return ops, offs, lens, pos


@njit(cache=True)
def _message_fields(buf, offs):
    """Channel id, log time and publish time of message records whose bodies start at offs."""
    n = offs.size
    ch = np.empty(n, np.uint16)
    log = np.empty(n, np.int64)
    pub = np.empty(n, np.int64)
    for i in range(n):
        p = offs[i]
        ch[i] = np.uint16(buf[p]) | (np.uint16(buf[p + 1]) << np.uint16(8))
        log[i] = _le64(buf, p + 6)
        pub[i] = _le64(buf, p + 14)
    return ch, log, pub


@njit(cache=True)
def _same_layout(buf, starts, lens, length, positions, expected):
    """For each message (data at starts, lens bytes): same length and the same bytes at
    the layout-fixing positions as the template."""
    n = starts.size
    ok = np.empty(n, np.bool_)
    for i in range(n):
        good = lens[i] == length
        if good:
            s = starts[i]
            for k in range(positions.size):
                if buf[s + positions[k]] != expected[k]:
                    good = False
                    break
        ok[i] = good
    return ok


@njit(cache=True)
def _gather(buf, starts, offset, nbytes):
    """nbytes at starts[i] + offset of every message, as an (n, nbytes) uint8 array."""
    n = starts.size
    out = np.empty((n, nbytes), np.uint8)
    for i in range(n):
        p = starts[i] + offset
        for k in range(nbytes):
            out[i, k] = buf[p + k]
    return out


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag.

    Attributes
    ----------
    name : str
        Absolute topic name.
    type : str
        Message type, ``pkg/msg/Type`` (the schema name).
    count : int
        Messages readable in the file (complete chunks only for a truncated file).
    message_encoding : str
        Channel message encoding (``cdr`` for ROS 2).
    schema_encoding : str
        ``ros2msg``, ``ros2idl`` or '' (no schema).
    offered_qos_profiles : str
        The channel's QoS YAML, as recorded.
    type_hash : str
        The channel's ``topic_type_hash`` (RIHS01_...), '' if none.
    """

    name: str
    type: str
    count: int
    message_encoding: str = 'cdr'
    schema_encoding: str = ''
    offered_qos_profiles: str = ''
    type_hash: str = ''


@dataclass
class Signal:
    """One numeric field of one topic over time.

    Attributes
    ----------
    topic, field : str
        Where it came from (``/vehicle/acceleration``, ``accel.linear.x``).
    t : numpy.ndarray of float64
        Time of each sample, s (from `time_base`), ascending.
    values : numpy.ndarray of float64
        The field's values, in the field's unit (SI for this package's topics).
    time_base : str
        ``header.stamp`` where the message has a header, else ``log_time``.
    type : str
        Message type, ``pkg/msg/Type``.
    t_ns : numpy.ndarray of int64
        The same times in integer ns, exact.
    """

    topic: str
    field: str
    t: np.ndarray
    values: np.ndarray
    time_base: str
    type: str
    t_ns: np.ndarray | None = None

    def __len__(self):
        return len(self.values)


_SPEC_PART = re.compile(r'^([A-Za-z_][A-Za-z0-9_]*)((?:\[[^\[\]]+\])*)$')


def _parse_field(fieldspec: str) -> list[tuple[str, list]]:
    """'position[wheel]' -> [('position', ['wheel'])]; 'a.b[2].c' -> [('a', []), ('b', [2]), ('c', [])]."""
    out = []
    for part in fieldspec.split('.'):
        m = _SPEC_PART.match(part.strip())
        if not m:
            raise BagError(f"field {fieldspec!r}: {part!r} is not a field name with optional [index]")
        idx = []
        for raw in re.findall(r'\[([^\[\]]+)\]', m.group(2)):
            raw = raw.strip()
            idx.append(int(raw) if re.fullmatch(r'-?\d+', raw) else raw)
        out.append((m.group(1), idx))
    return out


def parse_signal_spec(spec: str) -> tuple[str, str | None]:
    """Split a signal spec ``TOPIC`` or ``TOPIC:FIELD`` (shared/INTERFACE.md ``analyse``).

    Parameters
    ----------
    spec : str
        E.g. ``/vehicle/acceleration`` or ``drivetrain/joint_states:velocity[wheel]``.

    Returns
    -------
    (topic, field)
        The topic with a leading '/', and the field path or None.

    Raises
    ------
    BagError
        If the topic is empty or the field is not a dotted path with indices.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise BagError(f'signal {spec!r}: expected TOPIC or TOPIC:FIELD')
    topic, sep, fld = spec.strip().partition(':')
    topic = topic.strip()
    if not topic.strip('/'):
        raise BagError(f'signal {spec!r}: the topic is empty')
    topic = '/' + topic.lstrip('/')
    if sep:
        fld = fld.strip()
        if not fld:
            raise BagError(f'signal {spec!r}: the field after ":" is empty')
        _parse_field(fld)
        return topic, fld
    return topic, None


_DEFAULT_FIELD = {'std_msgs/msg/Float64': 'data', 'geometry_msgs/msg/AccelStamped': 'accel.linear.x'}
_NAME_KEYED = {'position': 'name', 'velocity': 'name', 'effort': 'name'}  # JointState
_HEADER_TYPES = ('std_msgs/msg/Header',)


@dataclass
class _Chunk:
    offset: int          # file offset of the chunk record
    end: int             # file offset just past it
    payload: tuple       # (start, length) of the (compressed) records in the file
    compression: str
    uncompressed_size: int
    crc: int
    t_start: int
    t_end: int
    # channel id -> body offsets (in the chunk's records) of its messages: found once
    # when the file is opened, so reading a topic never walks the records again
    messages: dict = None


class BagReader:
    """Read a rosbag2 MCAP file: ours, or one ``ros2 bag record -s mcap`` wrote.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.mcap`` file, or a rosbag2 directory holding exactly one.

    Attributes
    ----------
    path : pathlib.Path
    topics : dict[str, TopicInfo]
        Every channel, by absolute topic name.
    truncated : bool
        The file has no valid footer (the writer did not finish: killed,
        disk full, copy cut short). Every complete chunk is read; reading
        stops at the first damaged or partial record.
    loss : str
        What a truncated file lost, in a sentence ('' when intact).
    start_ns, end_ns : int
        First and last log time of the readable messages (0 if none).

    Raises
    ------
    BagError
        If the file is missing, empty, not MCAP, or damaged before its first chunk.
    """

    def __init__(self, path):
        p = Path(path)
        if p.is_dir():
            files = sorted(p.glob('*.mcap'))
            if len(files) != 1:
                raise BagError(f'bag directory {p} holds {len(files)} .mcap files; expected exactly one'
                               + (f' ({", ".join(f.name for f in files)})' if files else ''))
            p = files[0]
        if not p.exists():
            raise BagError(f'bag file not found: {p}')
        self.path = p
        try:
            self._fh = open(p, 'rb')
        except OSError as exc:
            raise BagError(f'cannot open bag {p}: {exc.strerror}') from None
        size = os.fstat(self._fh.fileno()).st_size
        head = self._fh.read(8)
        if size < 8 or head != _MAGIC:
            self._fh.close()
            raise BagError(f'{p} is not an MCAP file (it starts with {head[:8]!r}; '
                           f'MCAP files start with {_MAGIC!r})')
        self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
        self._buf = np.frombuffer(self._mm, dtype=np.uint8)
        self.size = size
        self._scan()

    # -- structure ---------------------------------------------------------------------------
    def _scan(self):
        """Walk the top-level records once: schemas, channels, chunks, counts, damage."""
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema
        buf = self._buf
        ops, offs, lens, stop = _scan_records(buf, 8, self.size)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunks: list[_Chunk] = []
        self._damaged: list[tuple[int, int, str]] = []   # (offset, length, why) of skipped chunks
        counts: dict[int, int] = {}
        times = []

        def records(data, rops, roffs, rlens, kind, cls, into):
            sel = rops == kind
            for o, n in zip(roffs[sel].tolist(), rlens[sel].tolist()):
                r = cls.read(ReadDataStream(BytesIO(bytes(data[o:o + n]))))
                into.setdefault(r.id, r)

        def count(data, moffs) -> dict:
            by_channel = {}
            if len(moffs):
                ch, log, _ = _message_fields(data, moffs)
                small = moffs.astype(np.int32) if len(data) < 2 ** 31 else moffs
                for cid in np.unique(ch).tolist():
                    sel = small[ch == cid]
                    by_channel[cid] = sel
                    counts[cid] = counts.get(cid, 0) + len(sel)
                times.append((int(log.min()), int(log.max())))
            return by_channel

        footer = False
        for op, o, n in zip(ops.tolist(), offs.tolist(), lens.tolist()):
            if op == _OP_CHUNK:
                chunk = self._parse_chunk(o - 9, o, n)
                if isinstance(chunk, str):
                    # a complete record whose contents are bad (CRC, codec): skip it, keep the rest
                    self._damaged.append((o - 9, n + 9, chunk))
                    continue
                data = self._chunk_data(chunk)
                iops, ioffs, ilens, istop = _scan_records(data, 0, len(data))
                if istop != len(data):
                    self._damaged.append((o - 9, n + 9, f'chunk at byte {o - 9} has a damaged record '
                                                        f'at byte {istop} of its contents'))
                    continue
                records(data, iops, ioffs, ilens, _OP_SCHEMA, Schema, self._schemas)
                records(data, iops, ioffs, ilens, _OP_CHANNEL, Channel, self._channels)
                chunk.messages = count(data, ioffs[iops == _OP_MESSAGE])
                self._chunks.append(chunk)
            elif op == _OP_FOOTER:
                footer = True
        records(buf, ops, offs, lens, _OP_SCHEMA, Schema, self._schemas)
        records(buf, ops, offs, lens, _OP_CHANNEL, Channel, self._channels)
        # unchunked files keep their messages at the top level
        self._top_messages = count(buf, offs[ops == _OP_MESSAGE])
        intact = footer and stop + 8 == self.size and bytes(buf[self.size - 8:]) == _MAGIC
        self.truncated = not intact
        self.start_ns = min((t[0] for t in times), default=0)
        self.end_ns = max((t[1] for t in times), default=0)
        self.topics = {}
        for cid, c in sorted(self._channels.items()):
            sc = self._schemas.get(c.schema_id)
            self.topics[c.topic] = TopicInfo(
                name=c.topic, type=sc.name if sc else '', count=counts.get(cid, 0),
                message_encoding=c.message_encoding, schema_encoding=sc.encoding if sc else '',
                offered_qos_profiles=c.metadata.get('offered_qos_profiles', ''),
                type_hash=c.metadata.get('topic_type_hash', ''))
        self._channel_by_topic = {c.topic: cid for cid, c in self._channels.items()}
        self.loss = self._describe_loss(stop, sum(counts.values()))

    def _parse_chunk(self, rec, o, n):
        """A chunk record's header; a string saying what is wrong if it is unusable."""
        buf = self._buf
        if n < 8 + 8 + 8 + 4 + 4 + 8:
            return f'chunk at byte {rec} is too short ({n} bytes)'
        t0, t1, usize, crc, clen = struct.unpack_from('<QQQII', self._mm, o)
        comp = bytes(buf[o + 32:o + 32 + clen]).decode('ascii', errors='replace')
        p = o + 32 + clen
        if p + 8 > o + n:
            return f'chunk at byte {rec} has a bad compression field'
        (plen,) = struct.unpack_from('<Q', self._mm, p)
        p += 8
        if p + plen != o + n:
            return f'chunk at byte {rec}: records length {plen} does not fit the record ({n} bytes)'
        if comp not in ('', 'zstd', 'lz4'):
            return f'chunk at byte {rec} uses compression {comp!r} (supported: none, zstd, lz4)'
        if comp == '' and plen != usize:
            return f'chunk at byte {rec}: uncompressed size {usize} != records length {plen}'
        chunk = _Chunk(offset=rec, end=o + n, payload=(p, plen), compression=comp,
                       uncompressed_size=usize, crc=crc, t_start=t0, t_end=t1)
        try:
            data = self._chunk_data(chunk)
        except Exception as exc:  # a damaged compressed stream: every codec has its own error type
            return f'chunk at byte {rec} does not decompress ({type(exc).__name__}: {exc})'
        if len(data) != usize:
            return f'chunk at byte {rec} decompresses to {len(data)} bytes, its header says {usize}'
        if crc and zlib.crc32(data) != crc:
            return f'chunk at byte {rec} fails its CRC check'
        return chunk

    def _chunk_data(self, chunk: _Chunk) -> np.ndarray:
        start, length = chunk.payload
        if chunk.compression == '':
            return self._buf[start:start + length]
        raw = self._mm[start:start + length]
        if chunk.compression == 'zstd':
            import zstandard
            out = zstandard.ZstdDecompressor().decompress(raw, max_output_size=chunk.uncompressed_size)
        else:
            import lz4.frame
            out = lz4.frame.decompress(raw)
        return np.frombuffer(out, dtype=np.uint8)

    def _describe_loss(self, stop: int, n_msgs: int) -> str:
        """One sentence on what is missing: '' for an intact, undamaged file."""
        parts = []
        rate = n_msgs / max(1, sum(c.end - c.offset for c in self._chunks))  # messages per byte
        kept = (f'{len(self._chunks)} complete chunks ({n_msgs} messages, '
                f'{self.start_ns / _NS:.3f} s to {self.end_ns / _NS:.3f} s)')
        if self.truncated:
            tail = self.size - stop
            op = int(self._buf[stop]) if stop < self.size else None
            if op in (_OP_CHUNK, _OP_MESSAGE):
                what, times, declared = 'a partial chunk', None, None
                if op == _OP_CHUNK and stop + 9 + 24 <= self.size:
                    t0, t1, declared = struct.unpack_from('<QQQ', self._mm, stop + 9)
                    if t0 <= t1 and declared < (1 << 40):
                        times = (t0, t1)
                    else:
                        declared = None
                elif op == _OP_MESSAGE:
                    what = 'a partial message'
                # without the chunk's own header, a typical chunk's worth
                est = declared * rate if declared else n_msgs / max(1, len(self._chunks))
                span = (f', messages from {times[0] / _NS:.3f} s to {times[1] / _NS:.3f} s'
                        if times else '')
                parts.append(f'{self.path.name} is truncated at byte {self.size}: kept {kept}; lost '
                             f'{what} at byte {stop} ({tail} bytes in the file, ~{est:.0f} messages'
                             f'{span})')
            else:
                where = ('ends after a complete record' if tail == 0 else
                         f'ends inside a record at byte {stop}' if op else
                         f'has zero bytes from byte {stop} on')
                parts.append(f'{self.path.name} is truncated: it {where}, without its summary and '
                             f'footer (the writer did not finish); all {kept} are readable, no '
                             'message in the file is lost, only what the writer had not yet '
                             'flushed when it stopped')
        for off, length, why in self._damaged:
            parts.append(f'skipped a damaged chunk at byte {off} ({length} bytes, '
                         f'~{length * rate:.0f} messages): {why}')
        return '; '.join(parts)

    # -- messages ----------------------------------------------------------------------------
    def _topic(self, topic: str):
        name = '/' + topic.lstrip('/')
        if name not in self._channel_by_topic:
            listing = ', '.join(f'{t.name} ({t.type}, {t.count})' for t in self.topics.values())
            raise BagError(f"topic {name} not in {self.path.name}; topics: {listing or 'none'}")
        return name, self._channel_by_topic[name]

    def _segments(self, cid):
        """(buffer, data starts, data lengths, log times, publish times) per chunk, for one channel."""
        for chunk in self._chunks:
            offs = chunk.messages.get(cid)
            if offs is not None:
                data = self._chunk_data(chunk)
                yield (data, *_messages_at(data, offs))
        offs = self._top_messages.get(cid)
        if offs is not None:
            yield (self._buf, *_messages_at(self._buf, offs))

    def _class(self, name):
        info = self.topics[name]
        try:
            return msgdefs.message_class(info.type)
        except msgdefs.MessageDefinitionError:
            return None

    def _decoder(self, name):
        """A per-message decoder: rclpy for installed types, else mcap_ros2 from the schema text."""
        cls = self._class(name)
        if cls is not None:
            from rclpy.serialization import deserialize_message
            return lambda b: deserialize_message(b, cls)
        info = self.topics[name]
        cid = self._channel_by_topic[name]
        schema = self._schemas.get(self._channels[cid].schema_id)
        if schema is None or info.schema_encoding not in ('ros2msg', 'ros2idl'):
            raise BagError(f'topic {name} ({info.type}) cannot be decoded: the type is not installed '
                           'and the bag has no ros2msg schema for it')
        from mcap_ros2.decoder import DecoderFactory
        dec = DecoderFactory().decoder_for(info.message_encoding, schema)
        if dec is None:
            raise BagError(f'topic {name}: no decoder for encoding {info.message_encoding!r}')
        return dec

    def messages(self, topic: str) -> Iterator[tuple[int, int, object]]:
        """Every message of a topic in log-time order: (log_time ns, publish_time ns, message).

        Messages are rclpy objects where the type is installed, else decoded
        from the bag's own schema by mcap_ros2.

        Parameters
        ----------
        topic : str
            Topic name, with or without the leading '/'.

        Raises
        ------
        BagError
            If the bag has no such topic (the existing ones are listed).
        """
        name, cid = self._topic(topic)
        decode = self._decoder(name)
        for buf, starts, lens, log, pub in self._sorted_segments(cid):
            for s, n, lt, pt in zip(starts.tolist(), lens.tolist(), log.tolist(), pub.tolist()):
                yield lt, pt, decode(bytes(buf[s:s + n]))

    def _sorted_segments(self, cid):
        segs = list(self._segments(cid))
        # chunks may overlap in time (commands arrive out of order): sort across them
        if len(segs) > 1 and any(a[3][-1] > b[3][0] for a, b in zip(segs, segs[1:])) or \
                any(np.any(np.diff(s[3]) < 0) for s in segs):
            flat = [(s[0], st, ln, lg, pb) for s in segs for st, ln, lg, pb in
                    zip(s[1].tolist(), s[2].tolist(), s[3].tolist(), s[4].tolist())]
            flat.sort(key=lambda r: r[3])
            for b, st, ln, lg, pb in flat:
                yield b, np.array([st]), np.array([ln]), np.array([lg]), np.array([pb])
            return
        yield from segs

    # -- signals -----------------------------------------------------------------------------
    def read_signal(self, spec: str) -> Signal:
        """One numeric field of a topic over time (``TOPIC`` or ``TOPIC:FIELD``).

        ``TOPIC`` alone takes the type's one obvious field (``data`` of
        std_msgs/Float64, ``accel.linear.x`` of AccelStamped, or the only numeric
        field outside the header). ``FIELD`` is a dotted path with list items by
        index (``position[3]``) or, for a JointState, by joint name
        (``position[wheel]``). Times are header.stamp where the type has a
        header, else the log time. Samples are sorted by time (stable).

        Fixed-layout messages (same length and same lengths, strings and joint
        names as the first) are decoded in bulk from the CDR bytes; the others
        one by one with rclpy; a message without the asked joint or index gives
        no sample.

        Parameters
        ----------
        spec : str
            ``TOPIC`` or ``TOPIC:FIELD``, e.g. ``/drivetrain/joint_states:position[wheel]``.

        Returns
        -------
        Signal

        Raises
        ------
        BagError
            For a missing topic (the existing ones listed), a field or joint the
            messages do not have (the existing ones listed), an empty topic.
        """
        topic, fld = parse_signal_spec(spec)
        name, cid = self._topic(topic)
        info = self.topics[name]
        if info.count == 0:
            raise BagError(f'topic {name} has no messages in {self.path.name}'
                           + (' (truncated file: its messages were in the lost part)'
                              if self.truncated else ''))
        cls = self._class(name)
        segs = list(self._segments(cid))
        first_buf, first_starts, first_lens = segs[0][0], segs[0][1], segs[0][2]
        first = bytes(first_buf[first_starts[0]:first_starts[0] + first_lens[0]])
        layout = None
        if cls is not None:
            try:
                layout = cdr.walk(cls, first)
            except cdr.CdrError:
                layout = None
        decode = self._decoder(name)
        sample = decode(first)
        fld = fld or self._default_field(info, sample, layout)
        tokens = _parse_field(fld)
        has_header = _has_header(sample)
        time_base = 'header.stamp' if has_header else 'log_time'
        # the path must exist in the first message: a typo gets the list of fields
        v_first = _resolve(sample, tokens, fld, name, info.type, layout)
        plan = _bulk_plan(layout, first, tokens, has_header) if layout is not None else None
        if plan is not None:
            # trust the offsets only if they give what rclpy gives for the first message
            one = np.array([first_starts[0]], dtype=np.int64)
            v0 = float(_gather(first_buf, one, plan['offset'], plan['dtype'].itemsize)
                       .view(plan['dtype'])[0, 0])
            t_ok = not has_header or (
                int(_gather(first_buf, one, plan['sec'], 4).view('<i4')[0, 0]) * _NS
                + int(_gather(first_buf, one, plan['nsec'], 4).view('<u4')[0, 0]) == _stamp_ns(sample))
            if not (t_ok and (v0 == v_first or (math.isnan(v0) and math.isnan(v_first)))):
                plan = None
        ts, vs = [], []
        for buf, starts, lens, log, pub in segs:
            if plan is not None:
                ok = _same_layout(buf, starts, lens, plan['length'], plan['positions'], plan['expected'])
            else:
                ok = np.zeros(len(starts), dtype=bool)
            if ok.any():
                s_ok = starts[ok]
                v = _gather(buf, s_ok, plan['offset'], plan['dtype'].itemsize).view(plan['dtype'])[:, 0]
                if has_header:
                    sec = _gather(buf, s_ok, plan['sec'], 4).view('<i4')[:, 0].astype(np.int64)
                    nsec = _gather(buf, s_ok, plan['nsec'], 4).view('<u4')[:, 0].astype(np.int64)
                    t = sec * _NS + nsec
                else:
                    t = log[ok]
                ts.append(t)
                vs.append(v.astype(np.float64))
            if not ok.all():
                bad = np.flatnonzero(~ok)
                t_bad, v_bad = [], []
                for i in bad.tolist():
                    m = decode(bytes(buf[starts[i]:starts[i] + lens[i]]))
                    try:
                        val = _resolve(m, tokens, fld, name, info.type, None)
                    except BagError:
                        continue  # this message lacks the joint or index: no sample
                    t_bad.append(_stamp_ns(m) if has_header else int(log[i]))
                    v_bad.append(val)
                ts.append(np.array(t_bad, dtype=np.int64))
                vs.append(np.array(v_bad, dtype=np.float64))
        t_ns = np.concatenate(ts) if ts else np.empty(0, np.int64)
        values = np.concatenate(vs) if vs else np.empty(0)
        if values.size == 0:
            raise BagError(f"no message of {name} has field {fld!r}")
        order = np.argsort(t_ns, kind='stable')
        t_ns, values = t_ns[order], values[order]
        return Signal(topic=name, field=fld, t=t_ns.astype(np.float64) / _NS, values=values,
                      time_base=time_base, type=info.type, t_ns=t_ns)

    def _default_field(self, info, sample, layout) -> str:
        if info.type in _DEFAULT_FIELD:
            return _DEFAULT_FIELD[info.type]
        fields = _numeric_fields(sample)
        outside = [f for f in fields if not f.startswith('header.')]
        if len(outside) == 1 and '[' not in outside[0]:
            return outside[0]
        raise BagError(f'topic {info.name} ({info.type}) has no single obvious numeric field; '
                       f'give TOPIC:FIELD, one of: {", ".join(outside) or "none"}')

    def close(self):
        """Release the memory map and the file."""
        if getattr(self, '_mm', None) is not None:
            self._buf = None
            try:
                self._mm.close()
            except BufferError:
                pass  # a Signal array still views the map; it closes with the last reference
            self._mm = None
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


@njit(cache=True)
def _messages_at(buf, offs):
    """Data start, data length, log and publish time of the message records whose bodies
    start at offs (independent reads: no walking from record to record)."""
    n = offs.size
    starts = np.empty(n, np.int64)
    lens = np.empty(n, np.int64)
    log = np.empty(n, np.int64)
    pub = np.empty(n, np.int64)
    for i in range(n):
        p = np.int64(offs[i])
        starts[i] = p + 22
        lens[i] = _le64(buf, p - 8) - 22
        log[i] = _le64(buf, p + 6)
        pub[i] = _le64(buf, p + 14)
    return starts, lens, log, pub


def _has_header(msg) -> bool:
    h = getattr(msg, 'header', None)
    return h is not None and hasattr(h, 'stamp') and hasattr(h, 'frame_id')


def _stamp_ns(msg) -> int:
    st = msg.header.stamp
    return int(st.sec) * _NS + int(st.nanosec)


def _numeric_fields(msg, prefix='') -> list[str]:
    """Numeric field paths of a decoded message (rclpy or mcap_ros2 object)."""
    out = []
    names = msg.get_fields_and_field_types().keys() if hasattr(msg, 'get_fields_and_field_types') \
        else [k for k in getattr(msg, '__slots__', ()) if not k.startswith('_')] or \
        [k for k in vars(msg) if not k.startswith('_')]
    for n in names:
        v = getattr(msg, n, None)
        path = f'{prefix}{n}'
        if isinstance(v, (bool, int, float, np.number)):
            out.append(path)
        elif isinstance(v, (bytes, str)):
            continue
        elif hasattr(v, '__len__') and not isinstance(v, (dict,)):
            if len(v) and isinstance(v[0], (bool, int, float, np.number)):
                out.append(f'{path}[0..{len(v) - 1}]')
            elif len(v) and not isinstance(v[0], (str, bytes)):
                out.extend(_numeric_fields(v[0], f'{path}[0].'))
        elif v is not None and not callable(v):
            out.extend(_numeric_fields(v, f'{path}.'))
    return out


def _resolve(msg, tokens, fld, topic, type_name, layout) -> float:
    """The value at a parsed field path of a decoded message; BagError naming what exists."""
    obj = msg
    for depth, (name, idx) in enumerate(tokens):
        parent = obj
        if not hasattr(obj, name) or name.startswith('_'):
            raise BagError(f"field {fld!r} not in {type_name} on {topic}: no {name!r}; numeric fields: "
                           f"{', '.join(_numeric_fields(msg)) or 'none'}")
        obj = getattr(obj, name)
        for i in idx:
            if isinstance(i, str):
                key = _NAME_KEYED.get(name) if depth == 0 else None
                names = list(getattr(parent, key, None) or []) if key else None
                if names is None or not hasattr(parent, 'name'):
                    raise BagError(f"field {fld!r}: {name}[{i}] needs an integer index "
                                   f"({type_name} has no names for {name!r})")
                if i not in names:
                    raise BagError(f"joint {i!r} not in {topic} (joints: {', '.join(names) or 'none'})")
                i = names.index(i)
            try:
                n = len(obj)
            except TypeError:
                raise BagError(f"field {fld!r}: {name} is not a list in {type_name}") from None
            if not -n <= i < n:
                raise BagError(f"field {fld!r}: index {i} out of range, {topic} has {n} {name}")
            obj = obj[i]
    if isinstance(obj, bytes) and len(obj) == 1:
        return float(obj[0])
    if isinstance(obj, (bool, int, float, np.number)):
        return float(obj)
    raise BagError(f"field {fld!r} of {type_name} on {topic} is not a number; numeric fields: "
                   f"{', '.join(_numeric_fields(msg)) or 'none'}")


def _bulk_plan(layout: cdr.Layout, first: bytes, tokens, has_header):
    """Offsets for decoding one field from raw bytes of messages laid out like `layout`,
    or None where the path goes through something the plan does not cover."""
    path_parts = []
    index = None
    for depth, (name, idx) in enumerate(tokens):
        if idx and depth != len(tokens) - 1:
            return None  # through a sequence of structs: per-element layout, generic path
        path_parts.append(name)
        if idx:
            if len(idx) != 1:
                return None
            index = idx[0]
    path = '.'.join(path_parts)
    leaf = layout.leaves.get(path)
    if leaf is None:
        return None
    if index is None:
        if leaf.indexed:
            return None
        offset = leaf.offset
    else:
        if not leaf.indexed:
            return None
        if isinstance(index, str):
            names = layout.strings.get(_NAME_KEYED.get(path, ''), None) if len(tokens) == 1 else None
            if not isinstance(names, list) or index not in names:
                return None
            index = names.index(index)
        if index < 0:
            index += leaf.count
        if not 0 <= index < leaf.count:
            return None
        offset = leaf.offset + index * leaf.dtype.itemsize
    if has_header and 'header.stamp.sec' not in layout.leaves:
        return None
    positions = np.array(sorted({p for off, n in layout.structure for p in range(off, off + n)}),
                         dtype=np.int64)
    plan = {'offset': offset, 'dtype': leaf.dtype, 'length': len(layout.content),
            'positions': positions,
            'expected': np.frombuffer(first, dtype=np.uint8)[positions].copy()}
    if has_header:
        plan['sec'] = layout.leaves['header.stamp.sec'].offset
        plan['nsec'] = layout.leaves['header.stamp.nanosec'].offset
    return plan


def read_signal(path, spec: str) -> Signal:
    """:meth:`BagReader.read_signal` on the bag at `path`.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` file (or a rosbag2 directory holding one).
    spec : str
        ``TOPIC`` or ``TOPIC:FIELD``.
    """
    with BagReader(path) as bag:
        sig = bag.read_signal(spec)
    return sig
