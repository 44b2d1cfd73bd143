"""The engine torque command as the simulator takes it: checked, clamped, held, timed out.

shared/INTERFACE.md, "Simulator node": a torque command (N·m) or a throttle
(0..1, mapped to M_e = M_emin + throttle·(M_emax − M_emin)) holds until the
next one. NaN or ±inf is rejected (counted; the previous command stays).
A torque outside ``torque_limits`` or a throttle outside [0, 1] is clamped
(counted). With ``command_timeout`` > 0 s, no command for that long returns
the torque to M_emin, reported once per timeout.

Times are simulation time in ns: in ``realtime`` mode that runs with the
wall clock, in ``lockstep`` it makes the timeout deterministic.

Thread-safe: subscription callbacks :meth:`CommandGate.offer` while the loop
thread reads :meth:`CommandGate.current`. No rclpy here.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from .params import ParameterError

__all__ = ['CommandGate', 'Verdict', 'CommandCounters', 'validate_torque_limits', 'TORQUE', 'THROTTLE']

TORQUE = 'engine/torque'
THROTTLE = 'engine/throttle'


@dataclass(frozen=True)
class Verdict:
    """What happened to one command."""

    topic: str            #: TORQUE or THROTTLE
    received: float       #: the value as received (N·m or 0..1)
    outcome: str          #: 'accepted', 'clamped' or 'rejected'
    torque: float         #: the torque command in force afterwards, N·m
    reason: str = ''      #: for 'clamped' and 'rejected', in words


@dataclass
class CommandCounters:
    """Counts since start (the node shows them in /diagnostics)."""

    received: int = 0
    accepted: int = 0
    clamped: int = 0
    rejected: int = 0
    timeouts: int = 0


def validate_torque_limits(limits, M_emax: float | None = None) -> tuple[float, float]:
    """``torque_limits`` as (low, high) N·m; raises ValueError naming the problem."""
    try:
        values = [float(v) for v in limits]
    except (TypeError, ValueError):
        raise ParameterError(f'torque_limits = {limits!r}; expected two numbers [low, high] in N·m') from None
    if len(values) != 2:
        raise ParameterError(f'torque_limits = {values!r} has {len(values)} values; expected [low, high] in N·m')
    lo, hi = values
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ParameterError(f'torque_limits = {values!r}; expected finite numbers in N·m')
    if lo > hi:
        raise ParameterError(f'torque_limits = {values!r}; expected low <= high')
    return lo, hi


class CommandGate:
    """The torque command in force, from torque and throttle commands.

    Parameters
    ----------
    M_emin, M_emax : float
        Engine torque range, N·m (throttle 0 and 1; M_emin after a timeout).
    torque_limits : (float, float)
        Clamp range for torque commands, N·m.
    command_timeout : float
        s of simulation time without a command before falling back to M_emin; 0 disables.
    initial : float
        The torque in force before the first command, N·m (``initial_torque``).
    """

    def __init__(self, M_emin: float, M_emax: float, torque_limits=(0.0, None),
                 command_timeout: float = 0.0, initial: float | None = None):
        self._lock = threading.Lock()
        self.M_emin, self.M_emax = float(M_emin), float(M_emax)
        lo, hi = torque_limits
        self.torque_limits = validate_torque_limits((lo, self.M_emax if hi is None else hi))
        self.command_timeout = self._check_timeout(command_timeout)
        self.counters = CommandCounters()
        self.initial = self.M_emin if initial is None else float(initial)
        self._torque = self.initial
        self._throttle = None
        self._last_ns: int | None = None      # sim time of the latest valid command
        self._ref_ns = 0                      # the timeout counts from here (start, reset, command)
        self._timed_out = False
        self._last_received: tuple[str, float] | None = None

    @staticmethod
    def _check_timeout(value) -> float:
        v = float(value)
        if not (math.isfinite(v) and v >= 0):
            raise ParameterError(f'command_timeout = {value!r} s; expected a number >= 0 (0 disables)')
        return v

    # -- configuration (run-time parameter changes) -------------------------
    def configure(self, torque_limits=None, command_timeout=None) -> None:
        """Change the clamp range (N·m) and/or the timeout (s); takes effect for the next command."""
        with self._lock:
            if torque_limits is not None:
                self.torque_limits = validate_torque_limits(torque_limits)
            if command_timeout is not None:
                self.command_timeout = self._check_timeout(command_timeout)

    def reset(self, initial: float | None = None, now_ns: int = 0) -> None:
        """Back to the initial torque (N·m) as if no command had come; counters stay.

        A timeout then counts from ``now_ns`` (simulation time).
        """
        with self._lock:
            if initial is not None:
                self.initial = float(initial)
            self._torque = self.initial
            self._throttle = None
            self._last_ns = None
            self._ref_ns = int(now_ns)
            self._timed_out = False

    # -- input ---------------------------------------------------------------
    def offer(self, topic: str, value, now_ns: int) -> Verdict:
        """Take one command received at simulation time ``now_ns``; returns what became of it."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        with self._lock:
            c = self.counters
            c.received += 1
            self._last_received = (topic, v)
            if not math.isfinite(v):
                c.rejected += 1
                return Verdict(topic, v, 'rejected', self._torque,
                               f'{topic} = {v} is not a finite number; the previous command '
                               f'({self._torque:g} N·m) stays')
            reason = ''
            if topic == THROTTLE:
                th = min(max(v, 0.0), 1.0)
                if th != v:
                    reason = f'{topic} = {v:g} outside [0, 1]; clamped to {th:g}'
                torque = self.M_emin + th * (self.M_emax - self.M_emin)
            elif topic == TORQUE:
                torque = v
            else:
                raise ParameterError(f"unknown command topic '{topic}'; expected '{TORQUE}' or '{THROTTLE}'")
            lo, hi = self.torque_limits
            limited = min(max(torque, lo), hi)
            if limited != torque:
                part = f'torque {torque:g} N·m outside torque_limits [{lo:g}, {hi:g}]; clamped to {limited:g}'
                reason = f'{reason}; {part}' if reason else f'{topic} = {v:g}: {part}'
            self._torque = limited
            # the throttle in force, for an engine map that reads it itself (the HIL plant)
            self._throttle = th if topic == THROTTLE else None
            self._last_ns = self._ref_ns = int(now_ns)
            self._timed_out = False
            if reason:
                c.clamped += 1
                return Verdict(topic, v, 'clamped', limited, reason)
            c.accepted += 1
            return Verdict(topic, v, 'accepted', limited)

    # -- output --------------------------------------------------------------
    def current(self, now_ns: int) -> tuple[float, bool]:
        """The torque in force at simulation time ``now_ns`` (N·m), and whether it just timed out.

        The second value is True once per timeout: at the first call that
        finds the latest command (or the start, if none came) older than
        ``command_timeout``, so a controller that never starts also times out.
        """
        with self._lock:
            just = False
            if (self.command_timeout > 0 and not self._timed_out
                    and now_ns - self._ref_ns > self.command_timeout * 1e9):
                self._timed_out = True
                self._torque = self.M_emin
                self._throttle = None
                self.counters.timeouts += 1
                just = True
            return self._torque, just

    @property
    def throttle(self) -> float | None:
        """The throttle (0..1) in force when the latest command was a throttle, else None."""
        return getattr(self, '_throttle', None)

    @property
    def torque(self) -> float:
        """The torque command in force now, N·m, without checking the timeout (no side effect)."""
        return self._torque

    def age_s(self, now_ns: int) -> float:
        """Seconds of simulation time since the latest valid command (inf if none yet)."""
        with self._lock:
            if self._last_ns is None:
                return math.inf
            return max(0, now_ns - self._last_ns) / 1e9

    @property
    def timed_out(self) -> bool:
        """True while the torque is at M_emin because commands stopped."""
        return self._timed_out

    def snapshot(self) -> CommandCounters:
        """A copy of the counters."""
        with self._lock:
            return CommandCounters(**vars(self.counters))
