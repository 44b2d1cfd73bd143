"""Reading rosbag2 MCAP files with mcap's readers, tolerant of a writer that never finished.

An intact file (footer, summary, chunk indexes) is read through
``mcap.reader.make_reader``: schemas and channels from its summary, each
chunk record where its chunk index says.  A file without footer (a killed
recorder, a copy cut short) or without chunk indexes is read in order by
``mcap.stream_reader.StreamReader``, which stops at the first damaged or
partial record: every complete chunk before it is kept, and :attr:`BagReader.loss`
says what was lost.  Chunks are decompressed and CRC-checked by mcap
(``get_chunk_data_stream``); a chunk that fails is skipped and reported.

Inside a chunk, the message records are located once, when the file is
opened, by one compiled walk over the chunk's bytes (:func:`_scan_records`),
so a signal is decoded in bulk (:mod:`.signals`) without a Python object per
message.
"""
from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from numba import njit

from .. import msgdefs
from .schemas import BagError
from .signals import Signal, decode_signal, parse_signal_spec, take

__all__ = ['BagReader', 'TopicInfo', 'read_signal']

_MAGIC = b'\x89MCAP0\r\n'
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 3, 4, 5, 6
_NS = 1_000_000_000


@njit(cache=True)
def _scan_records(buf, start, end):
    """Records in buf[start:end]: opcodes, body offsets, body lengths, and where it stopped
    (at the first incomplete or impossible record: opcode 0, a length past the end)."""
    n = 0
    pos = start
    for sweep in range(2):
        if sweep == 1:
            ops = np.empty(n, np.uint8)
            offs = np.empty(n, np.int64)
            lens = np.empty(n, np.int64)
            n, pos = 0, start
        while pos + 9 <= end:
            op = buf[pos]
            length = np.int64(0)
            for k in range(8):
                length |= np.int64(buf[pos + 1 + k]) << np.int64(8 * k)
            if op == 0 or length < 0 or length > end - pos - 9:
                break
            if sweep == 1:
                ops[n], offs[n], lens[n] = op, pos + 9, length
            n += 1
            pos += 9 + length
    return ops, offs, lens, pos


def _u64(buf, at):
    """Little-endian uint64 at each offset of `at`, as int64."""
    return take(buf, at, 8).view('<i8')[:, 0]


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
class _Chunk:
    offset: int          # file offset of the chunk record
    length: int          # bytes of the record, opcode and length included
    messages: dict       # channel id -> int64 offsets of its message bodies in the chunk's records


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
        What a truncated or damaged file lost, in a sentence ('' when intact).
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
            self._f = open(p, 'rb')
        except OSError as exc:
            raise BagError(f'cannot open bag {p}: {exc.strerror}') from None
        self.size = os.fstat(self._f.fileno()).st_size
        head = self._f.read(8)
        if head != _MAGIC:
            self._f.close()
            raise BagError(f'{p} is not an MCAP file (it starts with {head[:8]!r}; '
                           f'MCAP files start with {_MAGIC!r})')
        self._schemas, self._channels = {}, {}
        self._chunks: list[_Chunk] = []
        self._damaged: list[tuple[int, int, str]] = []   # (offset, length, why) of skipped chunks
        self._top: dict[int, list] = {}                 # channel id -> unchunked Message records
        self._counts: dict[int, int] = {}
        self._times: list[tuple[int, int]] = []
        summary = self._summary()
        if summary is not None and summary.chunk_indexes:
            self._read_indexed(summary)
            self.truncated, stop = False, self.size
        else:
            self.truncated, stop = self._read_stream()
        self.start_ns = min((t[0] for t in self._times), default=0)
        self.end_ns = max((t[1] for t in self._times), default=0)
        self.topics = {}
        for cid, c in sorted(self._channels.items()):
            sc = self._schemas.get(c.schema_id)
            self.topics[c.topic] = TopicInfo(
                name=c.topic, type=sc.name if sc else '', count=self._counts.get(cid, 0),
                message_encoding=c.message_encoding, schema_encoding=sc.encoding if sc else '',
                offered_qos_profiles=c.metadata.get('offered_qos_profiles', ''),
                type_hash=c.metadata.get('topic_type_hash', ''))
        self._channel_by_topic = {c.topic: cid for cid, c in self._channels.items()}
        self.loss = self._describe_loss(stop)

    # -- structure ---------------------------------------------------------------------------
    def _summary(self):
        """mcap's summary of an intact file; None without a footer or summary."""
        from mcap.reader import make_reader
        self._f.seek(-8, io.SEEK_END)
        if self.size < 16 or self._f.read(8) != _MAGIC:
            return None
        self._f.seek(0)
        try:
            return make_reader(self._f).get_summary()
        except Exception:  # noqa: BLE001 - mcap raises several kinds on a damaged end of file
            return None

    def _read_indexed(self, summary):
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk
        self._schemas.update(summary.schemas)
        self._channels.update(summary.channels)
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            self._f.seek(ci.chunk_start_offset + 9)
            try:
                chunk = Chunk.read(ReadDataStream(self._f))
            except Exception as exc:  # noqa: BLE001 - a chunk index pointing at garbage
                self._damaged.append((ci.chunk_start_offset, ci.chunk_length,
                                      f'chunk at byte {ci.chunk_start_offset} cannot be read ({exc})'))
                continue
            self._add_chunk(ci.chunk_start_offset, ci.chunk_length, chunk)

    def _read_stream(self) -> tuple[bool, int]:
        """Every record in order, up to the first damaged or partial one: (truncated, where it stopped)."""
        from mcap.records import Channel, Chunk, Footer, Message, Schema
        from mcap.stream_reader import StreamReader
        self._f.seek(0)
        stop, footer = 8, False
        try:
            for r in StreamReader(self._f, emit_chunks=True).records:
                end = self._f.tell()   # StreamReader reads each record exactly: this is its end
                if isinstance(r, Chunk):
                    self._add_chunk(stop, end - stop, r)
                elif isinstance(r, Schema):
                    self._schemas.setdefault(r.id, r)
                elif isinstance(r, Channel):
                    self._channels.setdefault(r.id, r)
                elif isinstance(r, Message):   # an unchunked file
                    self._top.setdefault(r.channel_id, []).append(r)
                    self._counts[r.channel_id] = self._counts.get(r.channel_id, 0) + 1
                    self._times.append((r.log_time, r.log_time))
                elif isinstance(r, Footer):
                    footer = True
                stop = end
            stop = self._f.tell()   # past the closing magic
        except Exception:  # noqa: BLE001 - the damage: EndOfFile, struct.error, bad lengths, magic
            pass
        return not (footer and stop == self.size), stop

    def _chunk_records(self, chunk, check=True) -> np.ndarray | str:
        """The chunk's records, decompressed and CRC-checked by mcap; a string saying why not.

        `check` False: neither checked again nor copied (a chunk that passed when the file was opened).
        """
        from mcap.stream_reader import get_chunk_data_stream
        if not check and chunk.compression == '':
            return np.frombuffer(chunk.data, dtype=np.uint8)
        try:
            stream, n = get_chunk_data_stream(chunk, validate_crc=check)
            data = stream.read(n)
        except Exception as exc:  # noqa: BLE001 - CRC, or a codec's own error type
            return 'fails its CRC check' if 'crc' in str(exc).lower() else \
                f'does not decompress ({type(exc).__name__}: {exc})'
        if len(data) != chunk.uncompressed_size:
            return f'holds {len(data)} bytes of records, its header says {chunk.uncompressed_size}'
        return np.frombuffer(data, dtype=np.uint8)

    def _add_chunk(self, offset, length, chunk):
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema
        data = self._chunk_records(chunk)
        if isinstance(data, str):
            self._damaged.append((offset, length, f'chunk at byte {offset} {data}'))
            return
        ops, offs, lens, stop = _scan_records(data, 0, len(data))
        if stop != len(data):
            self._damaged.append((offset, length, f'chunk at byte {offset} has a damaged record '
                                                  f'at byte {stop} of its contents'))
            return
        for kind, cls, into in ((_OP_SCHEMA, Schema, self._schemas), (_OP_CHANNEL, Channel, self._channels)):
            for o, n in zip(offs[ops == kind].tolist(), lens[ops == kind].tolist()):
                r = cls.read(ReadDataStream(io.BytesIO(data[o:o + n].tobytes())))
                into.setdefault(r.id, r)
        moffs = offs[ops == _OP_MESSAGE]
        messages = {}
        if len(moffs):
            ch = data[moffs].astype(np.uint16) | (data[moffs + 1].astype(np.uint16) << 8)
            log = _u64(data, moffs + 6)
            self._times.append((int(log.min()), int(log.max())))
            for cid in np.unique(ch).tolist():
                messages[cid] = moffs[ch == cid]
                self._counts[cid] = self._counts.get(cid, 0) + len(messages[cid])
        self._chunks.append(_Chunk(offset, length, messages))

    def _describe_loss(self, stop: int) -> str:
        """One sentence on what is missing: '' for an intact, undamaged file."""
        parts = []
        n_msgs = sum(self._counts.values())
        rate = n_msgs / max(1, sum(c.length for c in self._chunks))  # messages per byte
        kept = (f'{len(self._chunks)} complete chunks ({n_msgs} messages, '
                f'{self.start_ns / _NS:.3f} s to {self.end_ns / _NS:.3f} s)')
        if self.truncated:
            tail = self.size - stop
            self._f.seek(stop)
            after = self._f.read(9 + 24)
            op = after[0] if after else None
            if op in (_OP_CHUNK, _OP_MESSAGE):
                what, times, declared = 'a partial chunk', None, None
                if op == _OP_CHUNK and len(after) == 9 + 24:
                    t0, t1, declared = struct.unpack_from('<QQQ', after, 9)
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
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk
        for c in self._chunks:
            offs = c.messages.get(cid)
            if offs is None:
                continue
            self._f.seek(c.offset + 9)
            data = self._chunk_records(Chunk.read(ReadDataStream(self._f)), check=False)
            offs = offs.astype(np.int64)
            yield data, offs + 22, _u64(data, offs - 8) - 22, _u64(data, offs + 6), _u64(data, offs + 14)
        top = self._top.get(cid)
        if top:
            lens = np.array([len(m.data) for m in top], dtype=np.int64)
            starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
            yield (np.frombuffer(b''.join(m.data for m in top), dtype=np.uint8), starts, lens,
                   np.array([m.log_time for m in top], np.int64),
                   np.array([m.publish_time for m in top], np.int64))

    def _decoder(self, name):
        """A per-message decoder: rclpy for installed types, else mcap_ros2 from the schema text."""
        cls = self._class(name)
        if cls is not None:
            from rclpy.serialization import deserialize_message
            return lambda b: deserialize_message(b, cls)
        info = self.topics[name]
        schema = self._schemas.get(self._channels[self._channel_by_topic[name]].schema_id)
        if schema is None or info.schema_encoding not in ('ros2msg', 'ros2idl'):
            raise BagError(f'topic {name} ({info.type}) cannot be decoded: the type is not installed '
                           'and the bag has no ros2msg schema for it')
        from mcap_ros2.decoder import DecoderFactory
        dec = DecoderFactory().decoder_for(info.message_encoding, schema)
        if dec is None:
            raise BagError(f'topic {name}: no decoder for encoding {info.message_encoding!r}')
        return dec

    def _class(self, name):
        try:
            return msgdefs.message_class(self.topics[name].type)
        except msgdefs.MessageDefinitionError:
            return None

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
        if not (self.truncated or self._damaged or self._top):
            # an intact file: mcap's indexed reader merges the chunks in log-time order
            from mcap.reader import make_reader
            self._f.seek(0)
            for _, _, m in make_reader(self._f).iter_messages(topics=[name], log_time_order=True):
                yield m.log_time, m.publish_time, decode(m.data)
            return
        rows = [(lt, pt, buf, s, n) for buf, starts, lens, log, pub in self._segments(cid)
                for s, n, lt, pt in zip(starts.tolist(), lens.tolist(), log.tolist(), pub.tolist())]
        rows.sort(key=lambda r: r[0])   # chunks may overlap in time (commands arrive late): stable
        for lt, pt, buf, s, n in rows:
            yield lt, pt, decode(bytes(buf[s:s + n]))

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
        one by one; a message without the asked joint or index gives no sample.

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
        return decode_signal(name, info.type, fld, self._segments(cid), self._class(name),
                             self._decoder(name))

    def close(self):
        """Close the file."""
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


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
        return bag.read_signal(spec)
