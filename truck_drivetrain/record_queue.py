"""Recording off the real-time path: rows queued by the loop, written by a writer thread.

The simulator's loop must not wait for the disk nor for a chunk to be
compressed. It hands each publish tick's row (stamp, angles, speeds,
acceleration, applied torque) and each received command to a
:class:`RecordQueue`; a writer thread drains the queue every ``batch_s``
(default 50 ms) and writes consecutive state rows with one
``Recorder.write_states`` call (bulk encoding), commands and other messages
in their place in between, so the file keeps the order things happened in.

Nothing is dropped: in ``realtime`` mode the queue grows if the disk is
slow (and says so in its backlog); in ``fast`` and ``lockstep`` mode the
loop waits for room (:meth:`RecordQueue.wait_for_room`), so the simulation
cannot outrun its recording. If the recorder fails, :attr:`error` holds the
exception and the node stops with it rather than run on unrecorded.

The recorder is any object with ``write_states``, ``write_command``,
``write_message``, ``flush`` and ``close`` (truck_drivetrain.recording.Recorder);
no rclpy here.
"""
from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

__all__ = ['RecordQueue']

_STATE, _COMMAND, _MESSAGE, _RAW, _BLOCK = 0, 1, 2, 3, 4
_BULK_KINDS = (_STATE, _COMMAND, _BLOCK)   # written together, in one block, where they come mixed


class RecordQueue:
    """A writer thread in front of a recorder.

    Parameters
    ----------
    recorder : Recorder
        Where rows go (its methods run on the writer thread only).
    n : int
        Joints per row (positions and velocities each have n values).
    batch_s : float
        How often the writer drains the queue, s of wall time.
    max_rows : int
        :meth:`wait_for_room` blocks while more rows than this are queued.
    """

    def __init__(self, recorder, n: int, batch_s: float = 0.05, max_rows: int = 20000,
                 on_start=None):
        self.recorder, self.n = recorder, int(n)
        self._on_start = on_start
        self.batch_s, self.max_rows = float(batch_s), int(max_rows)
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closing = False
        self.error: BaseException | None = None
        self.rows_written = 0
        self.commands_written = 0
        self.messages_written = 0   #: every message in the file (3 per row + commands + others)
        #: ``on_write(start_ns, end_ns, what)`` after each batch written or flushed (monotonic ns),
        #: from the writer thread: what the node's stall report compares against.
        self.on_write = None
        self._thread = threading.Thread(target=self._run, name='record-writer', daemon=True)
        self._thread.start()

    # -- producer side (the loop thread, subscription callbacks) ---------------
    def put_state(self, stamp_ns: int, x: np.ndarray, acceleration: float, torque: float) -> None:
        """Queue one row: state x = [angles (n), speeds (n)] at ``stamp_ns``, a (m/s²), M_e (N·m)."""
        self._put((_STATE, int(stamp_ns), np.array(x, dtype=float), float(acceleration), float(torque)))

    def put_state_block(self, stamps_ns, q, qd, acceleration, torque) -> None:
        """Queue consecutive rows at once: stamps (m,) ns, angles and speeds (m, n), a and M_e (m,)."""
        self._put((_BLOCK, np.array(stamps_ns, dtype=np.int64), np.array(q, dtype=float),
                   np.array(qd, dtype=float), np.array(acceleration, dtype=float),
                   np.array(torque, dtype=float)))

    def put_command(self, topic: str, stamp_ns: int, value: float) -> None:
        """Queue a command as received ('engine/torque' or 'engine/throttle'; NaN too)."""
        self._put((_COMMAND, topic, int(stamp_ns), float(value)))

    def put_message(self, topic: str, msg, stamp_ns: int) -> None:
        """Queue any other message (e.g. a parameter event) for ``Recorder.write_message``."""
        self._put((_MESSAGE, topic, msg, int(stamp_ns)))

    def put_serialized(self, topic: str, type_name: str, stamp_ns: int, data: bytes) -> None:
        """Queue a message already serialised (CDR, as published) for ``Recorder.write_serialized``."""
        self._put((_RAW, topic, type_name, int(stamp_ns), data))

    def _put(self, item) -> None:
        with self._cond:
            if self._closing:
                raise RuntimeError('the recording is closed')
            self._items.append(item)

    @property
    def backlog(self) -> int:
        """Items queued and not yet written."""
        return len(self._items)

    def wait_for_room(self, timeout: float | None = None) -> bool:
        """Block while more than ``max_rows`` items are queued; False on timeout or error."""
        if len(self._items) <= self.max_rows:
            return True
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._cond.notify_all()
            while len(self._items) > self.max_rows // 2 and self.error is None and not self._closing:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(0.05 if left is None else min(left, 0.05))
        return self.error is None

    def drain(self, timeout: float = 10.0) -> bool:
        """Wait until everything queued so far is written; False on timeout or error."""
        deadline = time.monotonic() + timeout
        with self._cond:
            self._cond.notify_all()
            while (self._items or self._busy) and self.error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return self.error is None

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued, close the recorder (footer, summary) and stop the thread.

        Raises the recorder's error, if it had one.
        """
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f'the recording writer did not finish within {timeout:g} s '
                               f'({len(self._items)} items still queued)')
        if self.error is not None:
            raise self.error

    # -- the writer thread ------------------------------------------------------
    _busy = False

    def _run(self) -> None:
        if self._on_start is not None:
            self._on_start()   # e.g. the node's real-time priority for this thread
        rec = self.recorder
        dirty = False
        try:
            while True:
                with self._cond:
                    if not self._items and not self._closing:
                        self._cond.wait(self.batch_s)
                    items = list(self._items)
                    self._items.clear()
                    closing = self._closing
                    self._busy = bool(items)
                t0 = time.monotonic_ns()
                self._write(items)
                if items and self.on_write is not None:
                    self.on_write(t0, time.monotonic_ns(), f'recording write ({len(items)} items)')
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
                if closing and not self._items:
                    break
                if items:
                    dirty = True
                elif dirty:
                    t0 = time.monotonic_ns()
                    rec.flush()  # idle (paused, lockstep waiting): close the open chunk now
                    if self.on_write is not None:
                        self.on_write(t0, time.monotonic_ns(), 'recording flush')
                    dirty = False
            rec.close()
        except BaseException as exc:  # noqa: BLE001 - handed to the node, which stops with it
            self.error = exc
            with self._cond:
                self._busy = False
                self._cond.notify_all()
            try:
                rec.close()
            except BaseException:  # noqa: BLE001 - the first error is the one to report
                pass

    def _write_interleaved(self, items) -> None:
        """State rows and commands as they came, in one block (Recorder.write_interleaved)."""
        n = self.n
        order, stamps, xs, acc, tq = [], [], [], [], []
        topics: dict[str, int] = {}
        c_stamps, c_values = [], []
        for it in items:
            kind = it[0]
            if kind == _STATE:
                order.append(-1)
                stamps.append(it[1])
                xs.append(it[2])
                acc.append(it[3])
                tq.append(it[4])
            elif kind == _BLOCK:
                _, st, q, qd, a, m = it
                order.extend([-1] * len(st))
                stamps.extend(st.tolist())
                xs.extend(np.concatenate([q, qd], axis=1))
                acc.extend(a.tolist())
                tq.extend(m.tolist())
            else:
                _, topic, stamp, value = it
                order.append(topics.setdefault(topic, len(topics)))
                c_stamps.append(stamp)
                c_values.append(value)
        x = np.stack(xs)
        self.recorder.write_interleaved(order, np.array(stamps, dtype=np.int64), x[:, :n], x[:, n:],
                                        np.array(acc), np.array(tq), list(topics),
                                        np.array(c_stamps, dtype=np.int64), np.array(c_values))
        rows = len(stamps)
        self.rows_written += rows
        self.commands_written += len(c_stamps)
        self.messages_written += 3 * rows + len(c_stamps)

    def _write(self, items) -> None:
        rec, n = self.recorder, self.n
        i, count = 0, len(items)
        while i < count:
            kind = items[i][0]
            if kind in _BULK_KINDS:
                j = i
                while j < count and items[j][0] in _BULK_KINDS:
                    j += 1
                if any(it[0] == _COMMAND for it in items[i:j]) and any(it[0] != _COMMAND for it in items[i:j]):
                    self._write_interleaved(items[i:j])
                    i = j
                    continue
            if kind == _STATE:
                j = i
                while j < count and items[j][0] == _STATE:
                    j += 1
                rows = items[i:j]
                stamps = np.fromiter((r[1] for r in rows), dtype=np.int64, count=len(rows))
                x = np.stack([r[2] for r in rows])
                acc = np.fromiter((r[3] for r in rows), dtype=float, count=len(rows))
                tq = np.fromiter((r[4] for r in rows), dtype=float, count=len(rows))
                rec.write_states(stamps, x[:, :n], x[:, n:], acc, tq)
                self.rows_written += len(rows)
                self.messages_written += 3 * len(rows)
                i = j
            elif kind == _BLOCK:
                _, stamps, q, qd, acc, tq = items[i]
                rec.write_states(stamps, q, qd, acc, tq)
                self.rows_written += len(stamps)
                self.messages_written += 3 * len(stamps)
                i += 1
            elif kind == _COMMAND:
                _, topic, stamp, value = items[i]
                rec.write_command(topic, stamp, value)
                self.commands_written += 1
                self.messages_written += 1
                i += 1
            elif kind == _RAW:
                _, topic, type_name, stamp, data = items[i]
                rec.write_serialized(topic, type_name, stamp, data)
                self.messages_written += 1
                i += 1
            else:
                _, topic, msg, stamp = items[i]
                rec.write_message(topic, msg, stamp)
                self.messages_written += 1
                i += 1
