"""Where every field of a serialised ROS 2 message sits: a CDR layout walker.

ROS 2 over Fast DDS serialises messages as plain little-endian CDR (XCDR1,
encapsulation ``00 01 00 00``): each primitive aligned to its size, counted
from the end of the 4-byte encapsulation header; a string as a uint32
length (terminating NUL included) then its bytes; a sequence as a uint32
element count then its elements (an empty sequence adds no alignment); a
fixed array inline.  Walking a message's bytes along its type (the rosidl
introspection of the rclpy class, no rclpy import here) gives each numeric
field's byte offset, the bytes that fix the layout (lengths and strings),
and which bytes are content at all: rclpy's buffers carry alignment padding
and a tail of uninitialised memory, which :func:`wire_bytes` drops or zeroes
to give the bytes a publisher sends.

With the offsets, messages of one layout are encoded and decoded in bulk by
numpy (truck_drivetrain.recording), not one Python object per message.
"""
from __future__ import annotations

import functools
import importlib
import struct
from dataclasses import dataclass, field

import numpy as np

from .errors import TruckDrivetrainError

__all__ = ['CdrError', 'Leaf', 'Layout', 'walk', 'wire_bytes', 'ENCAPSULATION_CDR_LE']

#: the encapsulation header rmw_fastrtps writes (CDR, little endian, no options)
ENCAPSULATION_CDR_LE = b'\x00\x01\x00\x00'
_ORIGIN = 4  # alignment counts from the end of the encapsulation header

_BASIC = {
    'boolean': '<u1', 'octet': '<u1', 'char': '<u1', 'uint8': '<u1', 'int8': '<i1',
    'int16': '<i2', 'short': '<i2', 'uint16': '<u2', 'unsigned short': '<u2',
    'int32': '<i4', 'long': '<i4', 'uint32': '<u4', 'unsigned long': '<u4',
    'int64': '<i8', 'long long': '<i8', 'uint64': '<u8', 'unsigned long long': '<u8',
    'float': '<f4', 'double': '<f8',
}
_U32 = struct.Struct('<I')


class CdrError(TruckDrivetrainError, ValueError):
    """Bytes that do not follow the message type's CDR layout, or a type it cannot walk."""


@dataclass(frozen=True)
class Leaf:
    """One numeric field (scalar, array or sequence of a primitive) in a serialised message.

    Attributes
    ----------
    path : str
        Dotted path from the message root, e.g. ``header.stamp.sec``,
        ``accel.linear.x``, ``position``.
    offset : int
        Byte offset of the first element in the serialised buffer
        (encapsulation header included).
    dtype : numpy.dtype
        Little-endian dtype of one element.
    count : int
        Number of elements (1 for a scalar).
    indexed : bool
        True for arrays and sequences (elements are ``path[i]``).
    """

    path: str
    offset: int
    dtype: np.dtype
    count: int
    indexed: bool


@dataclass
class Layout:
    """The layout of one serialised message (see :func:`walk`).

    Attributes
    ----------
    type_name : str
        ``pkg/msg/Type``.
    leaves : dict[str, Leaf]
        Numeric fields by path, in serialisation order.
    strings : dict[str, list[str] | str]
        String fields and sequences of strings by path (e.g. JointState ``name``).
    structure : list[tuple[int, int]]
        ``(offset, nbytes)`` of every length prefix and string: two messages whose
        bytes agree here (and in total length) have all their numeric fields at
        the same offsets.
    content : numpy.ndarray of bool
        True for the bytes that carry a value; False for alignment padding and
        the trailing bytes of the buffer.
    end : int
        Offset just past the last content byte.
    """

    type_name: str
    leaves: dict = field(default_factory=dict)
    strings: dict = field(default_factory=dict)
    structure: list = field(default_factory=list)
    content: np.ndarray | None = None
    end: int = 0

    def numeric_fields(self) -> list[str]:
        """Field names a user may ask for, e.g. ``accel.linear.x``, ``position[0..5]``."""
        out = []
        for leaf in self.leaves.values():
            if not leaf.indexed:
                out.append(leaf.path)
            elif leaf.count:
                out.append(f'{leaf.path}[0..{leaf.count - 1}]')
        return out


@functools.lru_cache(maxsize=None)
def _class_of(namespaces: tuple, name: str):
    return getattr(importlib.import_module('.'.join(namespaces)), name)


def _members(cls):
    """(field name, rosidl type) pairs of an rclpy message class, in definition order."""
    names = list(cls.get_fields_and_field_types().keys())
    return list(zip(names, cls.SLOT_TYPES))


class _Walker:
    def __init__(self, buf, type_name):
        self.buf = memoryview(buf).cast('B')
        self.n = len(self.buf)
        self.mask = bytearray(self.n)
        self.layout = Layout(type_name)

    def _align(self, pos, size):
        rel = pos - _ORIGIN
        return pos + (-rel) % size

    def _need(self, pos, nbytes, what):
        if pos + nbytes > self.n:
            raise CdrError(f'{self.layout.type_name}: {what} at byte {pos} needs {nbytes} bytes, '
                           f'buffer has {self.n}')

    def _u32(self, pos, what):
        pos = self._align(pos, 4)
        self._need(pos, 4, what)
        self.mask[pos:pos + 4] = b'\x01' * 4
        self.layout.structure.append((pos, 4))
        return _U32.unpack_from(self.buf, pos)[0], pos + 4

    def _string(self, pos, path):
        length, pos = self._u32(pos, f'length of {path}')
        if length == 0:
            # Not what rmw_fastrtps writes (it counts the NUL), but legal CDR.
            return '', pos
        self._need(pos, length, path)
        self.mask[pos:pos + length] = b'\x01' * length
        self.layout.structure.append((pos, length))
        raw = bytes(self.buf[pos:pos + length - 1])
        return raw.decode('utf-8', errors='replace'), pos + length

    def _basic(self, pos, typename, path, count, indexed):
        try:
            dt = np.dtype(_BASIC[typename])
        except KeyError:
            raise CdrError(f'{self.layout.type_name}.{path}: CDR type {typename!r} is not supported') \
                from None
        size = dt.itemsize
        if count:
            pos = self._align(pos, size)
        nbytes = size * count
        self._need(pos, nbytes, path)
        self.mask[pos:pos + nbytes] = b'\x01' * nbytes
        self.layout.leaves[path] = Leaf(path, pos, dt, count, indexed)
        return pos + nbytes

    def _value(self, pos, t, path):
        kind = type(t).__name__
        if kind == 'BasicType':
            return self._basic(pos, t.typename, path, 1, False)
        if kind in ('UnboundedString', 'BoundedString'):
            s, pos = self._string(pos, path)
            self.layout.strings[path] = s
            return pos
        if kind == 'NamespacedType':
            return self._struct(pos, _class_of(tuple(t.namespaces), t.name), path)
        if kind in ('Array', 'UnboundedSequence', 'BoundedSequence'):
            if kind == 'Array':
                count = t.size
            else:
                count, pos = self._u32(pos, f'length of {path}')
            vt = t.value_type
            vkind = type(vt).__name__
            if vkind == 'BasicType':
                return self._basic(pos, vt.typename, path, count, True)
            if vkind in ('UnboundedString', 'BoundedString'):
                items = []
                for i in range(count):
                    s, pos = self._string(pos, f'{path}[{i}]')
                    items.append(s)
                self.layout.strings[path] = items
                return pos
            for i in range(count):
                pos = self._value(pos, vt, f'{path}[{i}]')
            return pos
        raise CdrError(f'{self.layout.type_name}.{path}: CDR type {kind} is not supported')

    def _struct(self, pos, cls, prefix):
        for name, t in _members(cls):
            pos = self._value(pos, t, f'{prefix}.{name}' if prefix else name)
        return pos


def walk(cls, data) -> Layout:
    """Walk the serialised bytes of one message of rclpy class `cls`.

    Parameters
    ----------
    cls : type
        The rclpy message class (e.g. ``sensor_msgs.msg.JointState``).
    data : bytes-like
        The message as rclpy.serialization.serialize_message gives it (or as a
        publisher sent it): encapsulation header, then the CDR body.

    Returns
    -------
    Layout

    Raises
    ------
    CdrError
        If the encapsulation is not little-endian plain CDR, a length runs past
        the buffer, or the type has a field kind this walker does not handle
        (wstring, long double).
    """
    parts = cls.__module__.split('.')
    w = _Walker(data, f'{parts[0]}/msg/{cls.__name__}')
    if w.n < 4 or bytes(w.buf[:2]) != ENCAPSULATION_CDR_LE[:2]:
        head = bytes(w.buf[:4]).hex(' ')
        raise CdrError(f'{w.layout.type_name}: encapsulation header {head!r} is not plain '
                       'little-endian CDR (expected 00 01 00 00)')
    w.mask[:4] = b'\x01\x01\x01\x01'
    end = w._struct(_ORIGIN, cls, '')
    w.layout.end = end
    w.layout.content = np.frombuffer(bytes(w.mask), dtype=bool)
    return w.layout


def wire_bytes(cls, data) -> bytes:
    """The message as a Fast DDS publisher puts it on the wire: content only, padding zero.

    rclpy.serialization.serialize_message returns a buffer as long as rmw's size
    *estimate* (which reserves alignment for empty sequences of 8-byte
    elements: 4 to 12 bytes more for a JointState without efforts) and copies
    uninitialised memory into alignment gaps and that tail.  A publisher sends
    only the bytes up to the last field (``Layout.end``); that is also what
    ``ros2 bag record`` stores and what strict readers (rosbags) accept.  With
    the padding zeroed the bytes are a pure function of the message, so
    identical runs record identical files.

    Parameters
    ----------
    cls : type
        The rclpy message class.
    data : bytes-like
        rclpy's serialisation of one message of that class.

    Returns
    -------
    bytes
        ``data[:end]`` with every non-content byte set to zero.
    """
    layout = walk(cls, data)
    arr = np.frombuffer(bytes(data), dtype=np.uint8)[:layout.end].copy()
    arr[~layout.content[:layout.end]] = 0
    return arr.tobytes()
