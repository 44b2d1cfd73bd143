"""What goes between the simulator node and its loop: typed requests, replies and rows.

The node (services, parameters, lifecycle) and the loop (truck_drivetrain.node_engine.Engine)
talk through the requests below, whether the loop is a thread of the node's process
(``fast``, ``lockstep``, a ``thread`` realtime loop: a queue) or a process of its own
(the realtime loop: pickled over a socket pair, polled between ticks). The loop hands
back what it did as rows of a :class:`Ring` (shared memory, no lock) and the
:data:`REPLIES` over the socket. No rclpy here.
"""
from __future__ import annotations

import math
import struct
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ['Reset', 'Pause', 'Step', 'InitialTorque', 'GateSettings', 'NewModel', 'Command', 'Commands',
           'Stop', 'Status', 'Ready', 'Stepped', 'Finished', 'REQUESTS', 'REPLIES', 'Waiters', 'Ring', 'float64_of',
           'int32_of', 'value_of', 'STATE', 'COMMAND', 'PARAMS', 'GC', 'BYTES']


# ------------------------------------------------------------------------------------ requests
@dataclass(frozen=True)
class Reset:
    """Back to the starting equilibrium (``~/reset``); the clock runs on."""


@dataclass(frozen=True)
class Pause:
    """Pause (True) or resume (False) the loop (``~/pause``, lifecycle deactivate/activate)."""
    paused: bool


@dataclass(frozen=True)
class Step:
    """One tick now (``~/step``: lockstep, or while paused); answered with :class:`Stepped` ``rid``."""
    rid: int


@dataclass(frozen=True)
class InitialTorque:
    """The torque of the next ``~/reset`` (N·m); the running simulation is not disturbed."""
    value: float


@dataclass(frozen=True)
class GateSettings:
    """New ``torque_limits`` and/or ``command_timeout`` of the command gate."""
    settings: dict


@dataclass(frozen=True)
class NewModel:
    """A validated parameter set, built in the node's process, to swap in between two ticks.

    ``key`` names the parameter set: a loop that has that model already (it keeps the last
    few, :data:`truck_drivetrain.stepper.MODEL_CACHE`) is sent the key alone
    (``candidate`` None) and builds nothing, unpickles nothing. ``changes``: what was
    set (name -> value), for the /parameter_events record.
    """
    rid: int
    key: tuple
    candidate: Any = None
    changes: dict | None = None


@dataclass(frozen=True)
class Command:
    """A command as received (``engine/torque`` or ``engine/throttle``) at simulation time ``stamp`` ns.

    In lockstep each one is a trigger: the loop ticks on it.
    """
    topic: str
    value: float
    stamp: int


@dataclass(frozen=True)
class Commands:
    """Raw commands the node took before the loop ran: (topic index, CDR bytes, received ns, identity)."""
    items: tuple


@dataclass(frozen=True)
class Stop:
    """End the loop after the tick at hand."""
    reason: str


REQUESTS = (Reset, Pause, Step, InitialTorque, GateSettings, NewModel, Command, Commands, Stop)


# ------------------------------------------------------------------------------------ replies
@dataclass(frozen=True)
class Status:
    """The loop's counters, every 0.1 s (what /diagnostics shows of it)."""
    values: dict


@dataclass(frozen=True)
class Ready:
    """The loop runs; how it is scheduled."""
    scheduling: str


@dataclass(frozen=True)
class Stepped:
    """Request ``rid`` (:class:`Step`) done: the loop stands at ``stamp`` ns."""
    rid: int
    stamp: int


@dataclass(frozen=True)
class Finished:
    """The loop ended: why, its exit code, state messages published, ticks."""
    reason: str
    code: int
    published: int = 0
    k: int = 0


REPLIES = (Status, Ready, Stepped, Finished)
_LE_DOUBLE, _BE_DOUBLE = struct.Struct('<d'), struct.Struct('>d')


def float64_of(data: bytes) -> float:
    """std_msgs/Float64.data from ``data``, its CDR bytes (4-byte encapsulation, then the double); NaN if malformed."""
    if len(data) < 12:
        return math.nan   # counted as a rejected (non-finite) command
    # Encapsulation byte 1: 0x01 (or 0x03) little-endian CDR, 0x00 (or 0x02) big-endian.
    return (_LE_DOUBLE if data[1] & 1 else _BE_DOUBLE).unpack_from(data, 4)[0]


def int32_of(data: bytes) -> float:
    """std_msgs/Int32.data from its CDR bytes (4-byte encapsulation, then the int32), as a float; NaN if malformed."""
    if len(data) < 8:
        return math.nan
    return float(int.from_bytes(data[4:8], 'little' if data[1] & 1 else 'big', signed=True))


def value_of(type_name: str, data: bytes) -> float:
    """The ``data`` field of a std_msgs message of ``type_name`` (Float64 or Int32) from its CDR bytes (NaN if malformed)."""
    return int32_of(data) if type_name == 'std_msgs/msg/Int32' else float64_of(data)


class Waiters:
    """Callers waiting for a :class:`Stepped` reply, by request id (any thread)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._next = 0
        self._waiting: dict = {}

    def new(self) -> int:
        with self._lock:
            self._next += 1
            self._waiting[self._next] = [threading.Event(), None]
            return self._next

    def done(self, rid: int, stamp) -> None:
        entry = self._waiting.get(rid)
        if entry is not None:
            entry[1] = stamp
            entry[0].set()

    def wait(self, rid: int, timeout: float):
        """The stamp request ``rid`` got to, or None if it was not done within ``timeout`` s."""
        entry = self._waiting[rid]
        ok = entry[0].wait(timeout)
        with self._lock:
            self._waiting.pop(rid, None)
        return entry[1] if ok else None


# ------------------------------------------------------------------------------------ rows
# Row kinds. Integer columns: kind, stamp_ns, a, b, c, d; float columns: values.
STATE = 0     # a = lateness ns, b = wake time (monotonic ns), c = the previous tick's work ns,
#               d = involuntary context switches of the loop since the previous tick;
#               values = x (2n), acceleration, torque
COMMAND = 1   # a = topic index (0 torque, 1 throttle), b = reception (monotonic ns); values[0] = value
PARAMS = 2    # a = request id, b = start of the change (monotonic ns); values[0] = its duration ns
GC = 3        # a = generation, b = start (monotonic ns); values[0] = duration ns
BYTES = 4     # a = channel (the loop's spec['channels']), b = length; the floats hold a message's CDR
#               bytes as they are (an output only the loop can write, an integer input as received)


class Ring:
    """Single-producer single-consumer ring of fixed-width rows on a shared buffer.

    Layout: 8 int64 header words (``[0]`` rows written, ``[1]`` rows read),
    then ``capacity`` rows of 6 int64 and ``width`` float64. The producer
    writes a row, then advances the write count; the consumer copies rows
    up to the write count, then advances the read count. Each side writes
    only its own count, so no lock is needed; on x86-64 stores become
    visible in program order (total store order), which is why
    :func:`truck_drivetrain.nodes.rt_loop.process_possible` asks for it.
    """

    def __init__(self, buf, capacity: int, width: int):
        self.capacity, self.width = int(capacity), int(width)
        self.header = np.ndarray((8,), np.int64, buf, 0)
        off = 64
        self.ints = np.ndarray((self.capacity, 6), np.int64, buf, off)
        off += self.capacity * 48
        self.floats = np.ndarray((self.capacity, self.width), np.float64, buf, off)
        self._written = int(self.header[0])
        self._pending: deque = deque()   # rows that found the ring full, in order

    @staticmethod
    def nbytes(capacity: int, width: int) -> int:
        return 64 + int(capacity) * (48 + 8 * int(width))

    # producer
    def put(self, kind: int, stamp: int, a: int, b: int, values=None, extra=(), c: int = 0,
            d: int = 0) -> None:
        """Append one row (``values`` array, then the ``extra`` floats); never blocks, never drops.

        A full ring (the host stalled) keeps rows in a local queue, written
        first once there is room again.
        """
        if (self._pending and not self._flush_pending()) or not self._write(kind, stamp, a, b, values, extra, c, d):
            self._pending.append((kind, stamp, a, b, None if values is None else np.array(values), extra, c, d))

    def put_bytes(self, stamp: int, channel: int, data: bytes) -> None:
        """Append a :data:`BYTES` row: ``data`` (at most 8·width bytes) on ``channel``."""
        n = len(data)
        if n > 8 * self.width:
            raise ValueError(f'a message of {n} bytes does not fit a ring row of {8 * self.width}')
        buf = bytearray(8 * ((n + 7) // 8))
        buf[:n] = data
        # float64 copies move the bits as they are: the bytes come back unchanged (row_bytes)
        self.put(BYTES, stamp, channel, n, np.frombuffer(bytes(buf), np.float64))

    @staticmethod
    def row_bytes(ints_row, floats_row) -> bytes:
        """The message of a :data:`BYTES` row (of :meth:`take`'s copies)."""
        return np.ascontiguousarray(floats_row).view(np.uint8)[:int(ints_row[3])].tobytes()

    def _write(self, kind, stamp, a, b, values, extra, c=0, d=0) -> bool:
        w = self._written
        if w - int(self.header[1]) >= self.capacity:
            return False
        i = w % self.capacity
        self.ints[i] = (kind, stamp, a, b, c, d)
        j = 0
        if values is not None:
            j = len(values)
            self.floats[i, :j] = values
        for v in extra:
            self.floats[i, j] = v
            j += 1
        self._written = w + 1
        self.header[0] = w + 1     # after the row: the consumer never sees half a row
        return True

    def _flush_pending(self) -> bool:
        while self._pending:
            if not self._write(*self._pending[0]):
                return False
            self._pending.popleft()
        return True

    def flush(self) -> bool:
        """Try to write the locally queued rows; True if none is left."""
        return self._flush_pending()

    @property
    def pending(self) -> int:
        return len(self._pending)

    # consumer
    def take(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Copies of every row written and not yet taken (ints, floats), or None."""
        w, r = int(self.header[0]), int(self.header[1])
        if w == r:
            return None
        idx = np.arange(r, w) % self.capacity
        ints, floats = self.ints[idx], self.floats[idx]   # fancy indexing copies
        self.header[1] = w
        return ints, floats

    @property
    def backlog(self) -> int:
        return int(self.header[0]) - int(self.header[1])

