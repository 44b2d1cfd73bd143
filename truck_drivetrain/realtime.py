"""Keeping a fixed-step loop on the wall clock: absolute deadlines, lateness, overruns.

The simulator node's real-time loop wakes once per publish period T (a whole
number of model steps). Deadlines are absolute, ``t0 + stamp_k`` on the
monotonic clock with ``stamp_k = round(k·10⁹/rate)`` ns (the record stamps of
the offline run), so rounding and late wake-ups never accumulate into drift.

Lateness of tick k is ``wake_k - deadline_k`` (ns, >= 0). A tick that wakes
more than one period late has *overrun*: its successor's deadline has
passed too. Nothing is skipped: the loop runs every tick, back to back,
until it has caught up, and counts each overrun.

Waiting: :func:`sleep_until` sleeps (GIL released) until ``spin_ns`` before
the deadline, then spins on the clock. On Linux the thread's timer slack is
set to 1 µs (:func:`set_timer_slack`) so the kernel does not add its default
50 µs to every sleep.

Priority: in ``realtime`` mode the node's loop thread asks for SCHED_FIFO
(:func:`try_realtime_priority`, priority 50 as ros2_control's
controller_manager does), so that a busy machine delays its wake-ups by
µs, not ms, and its other Python threads just below it (they share the
GIL: one preempted while holding it would stall the loop). It keeps normal
scheduling where that is not permitted, and the loop drops back to it if
it cannot keep up (a FIFO thread that never sleeps would starve its core).

No rclpy here: the node uses these, the tests drive them with a fake clock.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import threading
import time
from typing import Callable

import numpy as np

__all__ = ['LatenessHistogram', 'DeadlineSchedule', 'sleep_until', 'set_timer_slack',
           'try_realtime_priority', 'normal_priority', 'stamp_ns', 'DEFAULT_SPIN_NS',
           'DEFAULT_RT_PRIORITY', 'keep_process_off']

#: Spin this long before a deadline (ns): the rest of the wait is a sleep.
DEFAULT_SPIN_NS = 200_000
#: SCHED_FIFO priority of the real-time loop thread where allowed (ros2_control's default, 50).
DEFAULT_RT_PRIORITY = 50

_PR_SET_TIMERSLACK = 29


def stamp_ns(k: int, rate: float) -> int:
    """Simulation time of record (publish) k at ``rate`` Hz, integer ns.

    The same rounding as the offline run (``round(k·(10⁹/rate))``), so the
    node's stamps and ``truck-drivetrain simulate``'s agree to the nanosecond.
    """
    return int(round(k * (1e9 / rate)))


class LatenessHistogram:
    """Streaming percentiles of lateness (ns) in log-spaced bins, constant memory.

    Bins are 2 % wide from 100 ns to 100 s (plus an underflow bin for
    anything earlier), so a percentile is exact to about 1 % of its value;
    the maximum is kept exactly.
    """

    _LO = 100.0          # ns
    _HI = 1e11           # ns
    _GROWTH = 1.02

    def __init__(self):
        n = int(math.ceil(math.log(self._HI / self._LO) / math.log(self._GROWTH))) + 1
        self._log_lo = math.log(self._LO)
        self._log_g = math.log(self._GROWTH)
        self._counts = np.zeros(n + 1, dtype=np.int64)  # bin 0: below _LO
        self.count = 0
        self.max_ns = 0
        self.total_ns = 0

    def add(self, lateness_ns: int) -> None:
        """Count one tick that woke ``lateness_ns`` after its deadline (negative counts as 0)."""
        v = max(int(lateness_ns), 0)
        if v < self._LO:
            b = 0
        else:
            b = min(1 + int((math.log(v) - self._log_lo) / self._log_g), len(self._counts) - 1)
        self._counts[b] += 1
        self.count += 1
        self.total_ns += v
        if v > self.max_ns:
            self.max_ns = v

    def add_many(self, lateness_ns) -> None:
        """Count many ticks at once (an array of lateness, ns; negative counts as 0)."""
        v = np.maximum(np.asarray(lateness_ns, dtype=np.int64), 0)
        if v.size == 0:
            return
        b = np.zeros(v.shape, dtype=np.int64)
        hi = v >= self._LO
        if hi.any():
            b[hi] = np.minimum(1 + ((np.log(v[hi].astype(float)) - self._log_lo) / self._log_g).astype(np.int64),
                               len(self._counts) - 1)
        np.add.at(self._counts, b, 1)
        self.count += int(v.size)
        self.total_ns += int(v.sum())
        self.max_ns = max(self.max_ns, int(v.max()))

    def percentile(self, q: float) -> float:
        """The q-th percentile (0..100) of lateness, ns (upper edge of its bin; nan if empty)."""
        if self.count == 0:
            return math.nan
        rank = max(1, int(math.ceil(q / 100.0 * self.count)))
        b = int(np.searchsorted(np.cumsum(self._counts), rank))
        if b == 0:
            return min(self._LO, float(self.max_ns))
        upper = self._LO * self._GROWTH ** b
        return min(upper, float(self.max_ns))

    def merge(self, other: 'LatenessHistogram') -> None:
        """Add another histogram's counts into this one."""
        self._counts += other._counts
        self.count += other.count
        self.total_ns += other.total_ns
        self.max_ns = max(self.max_ns, other.max_ns)

    def summary_ms(self) -> dict[str, float]:
        """p50, p99 and max lateness in ms, and the tick count."""
        return {'p50_ms': self.percentile(50) / 1e6, 'p99_ms': self.percentile(99) / 1e6,
                'max_ms': (self.max_ns / 1e6) if self.count else math.nan, 'count': self.count}


class DeadlineSchedule:
    """Absolute deadlines of a periodic loop, with lateness and overrun bookkeeping.

    Parameters
    ----------
    rate : float
        Ticks per second, Hz; deadline k is ``anchor + stamp_ns(k, rate)``.
    clock : callable, optional
        Monotonic clock in ns (``time.monotonic_ns``).

    The schedule is driven tick by tick: :meth:`start` anchors tick 0 at a
    wall time, :meth:`deadline` gives tick k's deadline, :meth:`mark` records
    the actual wake time of tick k. :meth:`pause` / :meth:`resume` shift the
    anchor so that a pause is not caught up afterwards.
    """

    def __init__(self, rate: float, clock: Callable[[], int] = time.monotonic_ns):
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f'rate = {rate!r} Hz; expected a positive number')
        self.rate = float(rate)
        self.period_ns = 1e9 / self.rate
        self.clock = clock
        self.anchor_ns: int | None = None
        self.histogram = LatenessHistogram()   #: since start
        self.window = LatenessHistogram()      #: since the last :meth:`take_window`
        self.overruns = 0
        self.window_overruns = 0
        self.paused_at: int | None = None
        self.paused_total_ns = 0

    def start(self, anchor_ns: int | None = None) -> None:
        """Anchor tick 0 at ``anchor_ns`` (default: now)."""
        self.anchor_ns = self.clock() if anchor_ns is None else int(anchor_ns)

    def deadline(self, k: int) -> int:
        """Monotonic time (ns) at which tick k is due."""
        return self.anchor_ns + stamp_ns(k, self.rate)

    def mark(self, k: int, woke_ns: int) -> int:
        """Record that tick k started at ``woke_ns``; returns its lateness (ns).

        A tick more than one period late is an overrun (counted, not skipped).
        """
        late = int(woke_ns) - self.deadline(k)
        self.histogram.add(late)
        self.window.add(late)
        if late > self.period_ns:
            self.overruns += 1
            self.window_overruns += 1
        return late

    def behind(self, k: int, now_ns: int | None = None) -> int:
        """How many ticks from k on are already due at ``now_ns`` (0 when on time)."""
        now = self.clock() if now_ns is None else now_ns
        if now < self.deadline(k):
            return 0
        return int((now - self.anchor_ns) * self.rate // 1e9) - k + 1

    def sim_time_ns(self, now_ns: int | None = None) -> int:
        """The simulation time (ns since tick 0) that the wall clock stands at now."""
        now = self.clock() if now_ns is None else now_ns
        if self.paused_at is not None:
            now = self.paused_at
        return int(now - self.anchor_ns)

    def pause(self, now_ns: int | None = None) -> None:
        """Stop the clock: time until :meth:`resume` is not owed to the loop."""
        if self.paused_at is None:
            self.paused_at = self.clock() if now_ns is None else now_ns

    def resume(self, now_ns: int | None = None) -> None:
        """Restart the clock where it stopped (the anchor moves by the paused time)."""
        if self.paused_at is None:
            return
        now = self.clock() if now_ns is None else now_ns
        gap = now - self.paused_at
        self.anchor_ns += gap
        self.paused_total_ns += gap
        self.paused_at = None

    def take_window(self) -> tuple[LatenessHistogram, int]:
        """The lateness histogram and overrun count since the last call, and start a new window."""
        w, o = self.window, self.window_overruns
        self.window, self.window_overruns = LatenessHistogram(), 0
        return w, o


def sleep_until(deadline_ns: int, spin_ns: int = DEFAULT_SPIN_NS,
                clock: Callable[[], int] = time.monotonic_ns,
                stop: threading.Event | None = None) -> int:
    """Wait until ``clock() >= deadline_ns``; returns the wake time (ns).

    Sleeps (releasing the GIL) until ``spin_ns`` before the deadline, then
    spins: the kernel wakes a sleeper tens of µs late, a spin costs only CPU.
    Sleeps in slices of at most 50 ms so that ``stop`` (if given) is noticed.
    """
    while True:
        now = clock()
        remaining = deadline_ns - now
        if remaining <= spin_ns:
            break
        if stop is not None and stop.is_set():
            return now
        time.sleep(min(remaining - spin_ns, 50_000_000) / 1e9)
    while True:
        now = clock()
        if now >= deadline_ns:
            return now


def _libc():
    name = ctypes.util.find_library('c')
    return ctypes.CDLL(name, use_errno=True) if name else None


def set_timer_slack(slack_ns: int = 1000) -> bool:
    """Set the calling thread's timer slack (Linux prctl), ns; False where unsupported."""
    if not os.uname().sysname == 'Linux':
        return False
    try:
        libc = _libc()
        return bool(libc) and libc.prctl(_PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


#: Set to 0 to leave the real-time loop's memory unlocked.
MLOCK_ENV = 'TRUCK_DRIVETRAIN_RT_MLOCK'
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4


def lock_memory() -> tuple[bool, str]:
    """Keep the calling process's pages in RAM: mlockall, current and future, as they are touched.

    A page the kernel has dropped (a cold page of a library, reclaimed, e.g.
    by DAMON's proactive pageout, which this machine runs) costs a major
    fault, a disk read, on the tick that next touches it. ``MCL_ONFAULT``
    locks pages when first touched, so thread stacks and reserved arenas
    are not committed whole. Returns (locked, what happened in words); where
    not allowed (no CAP_IPC_LOCK, RLIMIT_MEMLOCK) the memory stays unlocked:
    a worse tail, not an error. ``TRUCK_DRIVETRAIN_RT_MLOCK=0`` skips it.
    """
    if os.environ.get(MLOCK_ENV, '').strip() == '0':
        return False, f'memory not locked ({MLOCK_ENV}=0)'
    if os.uname().sysname != 'Linux':
        return False, 'memory not locked (not Linux)'
    try:
        libc = _libc()
        if libc is None:
            return False, 'memory not locked (no libc)'
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
            err = ctypes.get_errno()
            return False, f'memory not locked (mlockall: {os.strerror(err)})'
    except (OSError, AttributeError) as exc:
        return False, f'memory not locked ({exc})'
    return True, 'memory locked'


def try_realtime_priority(priority: int) -> tuple[bool, str]:
    """Ask for SCHED_FIFO at ``priority`` (1-99) for the calling thread.

    Returns (granted, what happened in words). Where the process may not
    (no CAP_SYS_NICE, no RLIMIT_RTPRIO, not Linux) the thread keeps normal
    scheduling: that is a worse jitter tail, not an error.
    """
    if priority <= 0:
        return False, 'normal scheduling (real-time priority disabled)'
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (AttributeError, OSError) as exc:
        return False, f'normal scheduling (SCHED_FIFO {priority} refused: {exc})'
    return True, f'SCHED_FIFO priority {priority}'


def normal_priority() -> None:
    """Back to SCHED_OTHER for the calling thread (after :func:`try_realtime_priority`)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def keep_process_off(cpus) -> str:
    """Move every thread of this process (the middleware's too) off ``cpus``; new threads inherit it.

    The simulator node does this when its real-time loop is pinned
    (TRUCK_DRIVETRAIN_RT_CPUS): the recording's write and flush, the
    executor and the node's middleware threads then never run on the loop's
    CPU. Says what it did (nothing where no other CPU is allowed).
    """
    try:
        allowed = set(os.sched_getaffinity(0))
    except (AttributeError, OSError) as exc:
        return f'the node process not moved ({exc})'
    rest = allowed - set(cpus)
    if not rest:
        return 'the node process shares the loop\'s CPU (no other CPU allowed)'
    moved = 0
    for tid in os.listdir('/proc/self/task'):
        try:
            os.sched_setaffinity(int(tid), rest)
            moved += 1
        except OSError:   # a thread that ended meanwhile
            pass
    return f'the node process ({moved} threads) on CPU {",".join(map(str, sorted(rest)))}'
