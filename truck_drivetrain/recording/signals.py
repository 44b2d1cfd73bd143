"""Signals: one numeric field of one topic over time, decoded in bulk from the CDR bytes.

A signal spec is ``TOPIC`` or ``TOPIC:FIELD`` (shared/INTERFACE.md ``analyse``).
Messages of one fixed layout (the same length, and the same bytes wherever a
length or a string sits: :class:`truck_drivetrain.cdr.Layout`) hold the field
at one byte offset, so numpy gathers it from every message of a chunk at
once; the others are decoded one by one (rclpy, or mcap_ros2 from the bag's
own schema).  This is about 20x faster than decoding message objects.
"""
from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import cdr
from .schemas import BagError

__all__ = ['Signal', 'parse_signal_spec', 'decode_signal']

_NS = 1_000_000_000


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


def _resolve(msg, tokens, fld, topic, type_name) -> float:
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


def _default_field(topic, type_name, sample) -> str:
    if type_name in _DEFAULT_FIELD:
        return _DEFAULT_FIELD[type_name]
    outside = [f for f in _numeric_fields(sample) if not f.startswith('header.')]
    if len(outside) == 1 and '[' not in outside[0]:
        return outside[0]
    raise BagError(f'topic {topic} ({type_name}) has no single obvious numeric field; '
                   f'give TOPIC:FIELD, one of: {", ".join(outside) or "none"}')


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
    if leaf is None or leaf.indexed != (index is not None):
        return None
    offset = leaf.offset
    if index is not None:
        if isinstance(index, str):
            names = layout.strings.get(_NAME_KEYED.get(path, ''), None) if len(tokens) == 1 else None
            if not isinstance(names, list) or index not in names:
                return None
            index = names.index(index)
        if index < 0:
            index += leaf.count
        if not 0 <= index < leaf.count:
            return None
        offset += index * leaf.dtype.itemsize
    if has_header and 'header.stamp.sec' not in layout.leaves:
        return None
    positions = np.array(sorted({p for off, n in layout.structure for p in range(off, off + n)}),
                         dtype=np.int64)
    plan = {'offset': offset, 'dtype': leaf.dtype, 'length': len(layout.content),
            'positions': positions, 'expected': np.frombuffer(first, dtype=np.uint8)[positions].copy()}
    if has_header:
        plan['sec'] = layout.leaves['header.stamp.sec'].offset
        plan['nsec'] = layout.leaves['header.stamp.nanosec'].offset
    return plan


@njit(cache=True)
def take(buf, at, nbytes):
    """buf[at[i]:at[i] + nbytes] for every i, as an (n, nbytes) uint8 array (view it as a dtype)."""
    out = np.empty((at.size, nbytes), np.uint8)
    for i in range(at.size):
        for k in range(nbytes):
            out[i, k] = buf[at[i] + k]
    return out


def _gather(buf, starts, offset, dtype) -> np.ndarray:
    """The value of `dtype` at starts[i] + offset of every message."""
    dtype = np.dtype(dtype)
    return take(buf, starts + offset, dtype.itemsize).view(dtype)[:, 0]


@njit(cache=True)
def _same_bytes(buf, starts, lens, length, positions, expected):
    ok = np.empty(starts.size, np.bool_)
    for i in range(starts.size):
        good = lens[i] == length
        if good:
            for k in range(positions.size):
                if buf[starts[i] + positions[k]] != expected[k]:
                    good = False
                    break
        ok[i] = good
    return ok


def _same_layout(buf, starts, lens, plan) -> np.ndarray:
    """For each message: the template's length and its bytes wherever a length or string sits."""
    return _same_bytes(buf, starts, lens, plan['length'], plan['positions'], plan['expected'])


def decode_signal(name, type_name, fld, segments, cls, decode) -> Signal:
    """The signal of field `fld` (None: the obvious one) of topic `name` from its messages.

    Parameters
    ----------
    name, type_name : str
        Topic and ``pkg/msg/Type``.
    fld : str or None
        Field path (``position[wheel]``).
    segments : iterable of (buffer, starts, lengths, log times, publish times)
        The messages: data at ``buffer[starts[i]:starts[i] + lengths[i]]`` (uint8
        numpy buffers, int64 arrays), e.g. one segment per chunk; at least one.
    cls : type or None
        The rclpy class where the type is installed (enables the bulk path).
    decode : callable
        bytes -> message object (rclpy or mcap_ros2).
    """
    segments = iter(segments)
    head = next(segments)
    segments = itertools.chain([head], segments)   # read one chunk at a time: bounded memory
    first_buf, first_start, first_len = head[0], int(head[1][0]), int(head[2][0])
    first = bytes(first_buf[first_start:first_start + first_len])
    layout = None
    if cls is not None:
        try:
            layout = cdr.walk(cls, first)
        except cdr.CdrError:
            layout = None
    sample = decode(first)
    fld = fld or _default_field(name, type_name, sample)
    tokens = _parse_field(fld)
    has_header = _has_header(sample)
    # the path must exist in the first message: a typo gets the list of fields
    v_first = _resolve(sample, tokens, fld, name, type_name)
    plan = _bulk_plan(layout, first, tokens, has_header) if layout is not None else None
    if plan is not None:
        # trust the offsets only if they give what rclpy gives for the first message
        one = np.array([first_start], dtype=np.int64)
        v0 = float(_gather(first_buf, one, plan['offset'], plan['dtype'])[0])
        t_ok = not has_header or (int(_gather(first_buf, one, plan['sec'], '<i4')[0]) * _NS
                                  + int(_gather(first_buf, one, plan['nsec'], '<u4')[0]) == _stamp_ns(sample))
        if not (t_ok and (v0 == v_first or (math.isnan(v0) and math.isnan(v_first)))):
            plan = None
    ts, vs = [], []
    for buf, starts, lens, log, _ in segments:
        ok = _same_layout(buf, starts, lens, plan) if plan is not None else np.zeros(len(starts), bool)
        if ok.any():
            s_ok = starts[ok]
            vs.append(_gather(buf, s_ok, plan['offset'], plan['dtype']).astype(np.float64))
            if has_header:
                ts.append(_gather(buf, s_ok, plan['sec'], '<i4').astype(np.int64) * _NS
                          + _gather(buf, s_ok, plan['nsec'], '<u4'))
            else:
                ts.append(log[ok])
        if not ok.all():
            t_bad, v_bad = [], []
            for i in np.flatnonzero(~ok).tolist():
                m = decode(bytes(buf[starts[i]:starts[i] + lens[i]]))
                try:
                    val = _resolve(m, tokens, fld, name, type_name)
                except BagError:
                    continue  # this message lacks the joint or index: no sample
                t_bad.append(_stamp_ns(m) if has_header else int(log[i]))
                v_bad.append(val)
            ts.append(np.array(t_bad, dtype=np.int64))
            vs.append(np.array(v_bad, dtype=np.float64))
    t_ns = np.concatenate(ts).astype(np.int64) if ts else np.empty(0, np.int64)
    values = np.concatenate(vs) if vs else np.empty(0)
    if values.size == 0:
        raise BagError(f"no message of {name} has field {fld!r}")
    order = np.argsort(t_ns, kind='stable')
    t_ns, values = t_ns[order], values[order]
    return Signal(topic=name, field=fld, t=t_ns.astype(np.float64) / _NS, values=values,
                  time_base='header.stamp' if has_header else 'log_time', type=type_name, t_ns=t_ns)
