"""A driver that follows a speed profile: PI on the wheel-speed sensor, pedal and brake out. No ROS.

The profile is speed against time (m/s), piecewise linear between rows,
held beyond the last; a CSV with the columns ``time_s,speed_mps`` and,
optionally, ``grade_rad`` (the road's inclination, uphill positive, the
model's ``alpha``) loads with :func:`load_profile`. One drive is built in
(:data:`BUILTIN_DRIVE`, ``builtin_drive()``): 5 s at rest, 0 → 80 km/h in
112 s (0.35 m/s² to 40 km/h, 0.17 to 65, 0.10 to 80), 80 km/h over a 1 %
hill (the grade ramps up over 10 s, holds 20 s, ramps down over 10 s),
0.5 m/s² down to a stop and 8.6 s at rest: 230 s.

The law, each sample (time t, measured wheel speed ω_w rad/s):

    v     = low-pass(ω_w·r_d, speed_filter_s)                 m/s
    v_ref = profile(t + preview_s),  a_ref = its slope        m/s, m/s²
    e     = v_ref − v
    u     = kp·e + ki·∫e dt + kff·a_ref                        in [−1, 1]
    pedal = max(u, 0), brake = max(−u, 0)        u rate-limited by pedal_rate (one foot)

Anti-windup: the integral does not grow while u is saturated in the
direction e pushes it (conditional integration), and it is held while the
gearbox is changing (``shifting``: the torque is interrupted whatever the
pedal, so the error then says nothing about the pedal). At rest (v_ref = 0
and v < ``stop_speed``) the pedal is 0, the brake ``hold_brake`` and the
integral is cleared: the next launch starts from nothing.

How braking is done: the pedal reaches zero first (the AMT then asks the
engine for its coast torque: its drag with an engine map), then the brake
command rises. The brake is a command 0..1 for a wheel-brake torque
``brake``·B_max; the plant has no brake yet (the proposal: a friction
element on the wheels, docs/drivetrain_control.md). Likewise the hill: the
grade is part of the profile and the driver node publishes it, but the
plant's ``alpha`` is a fixed parameter today; until it takes the grade as
an input the hill is not in the physics.

Plain float arithmetic: the same samples give the same commands, to the bit.
Units: s, m/s, m/s², rad, rad/s.
"""
from __future__ import annotations

import csv
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import TruckDrivetrainError

__all__ = ['DriverError', 'SpeedProfile', 'load_profile', 'builtin_drive', 'write_profile',
           'BUILTIN_DRIVE', 'DriverSettings', 'DriverCommands', 'Driver', 'KMH', 'SETTING_UNITS']

#: m/s per km/h
KMH = 1.0 / 3.6


class DriverError(TruckDrivetrainError, ValueError):
    """A profile or a setting the driver cannot use; the message names it and what is expected."""


#: The built-in drive: (time s, speed m/s, grade rad) breakpoints, piecewise linear. The
#: accelerations fall with speed as the truck's reserve does (825 N·m, 18.9 t: about 0.2 m/s² at
#: full pedal at 60 km/h), so the driver can follow it with pedal to spare.
BUILTIN_DRIVE = (
    (0.0, 0.0, 0.0),
    (5.0, 0.0, 0.0),
    (37.0, 40.0 * KMH, 0.0),      # 0.35 m/s²
    (77.0, 65.0 * KMH, 0.0),      # 0.17 m/s²
    (117.0, 80.0 * KMH, 0.0),     # 0.10 m/s²
    (127.0, 80.0 * KMH, 0.0),
    (137.0, 80.0 * KMH, 0.01),    # the hill: 1 %
    (157.0, 80.0 * KMH, 0.01),
    (167.0, 80.0 * KMH, 0.0),
    (177.0, 80.0 * KMH, 0.0),
    (177.0 + 80.0 * KMH / 0.5, 0.0, 0.0),   # 0.5 m/s² to rest
    (230.0, 0.0, 0.0),
)


@dataclass(frozen=True)
class SpeedProfile:
    """Speed (m/s) and road grade (rad) against time (s), piecewise linear, held beyond the ends."""

    time_s: np.ndarray
    speed_mps: np.ndarray
    grade_rad: np.ndarray
    source: str = ''

    def __post_init__(self):
        t = np.asarray(self.time_s, dtype=float)
        v = np.asarray(self.speed_mps, dtype=float)
        g = np.zeros_like(t) if self.grade_rad is None else np.asarray(self.grade_rad, dtype=float)
        where = f' in {self.source}' if self.source else ''
        if not (t.ndim == v.ndim == g.ndim == 1) or not (t.size == v.size == g.size):
            raise DriverError(f'speed profile{where}: {t.size} times, {v.size} speeds, {g.size} grades; '
                              'expected columns of one length')
        if t.size < 2:
            raise DriverError(f'speed profile{where} has {t.size} row(s); expected at least 2')
        for name, x in (('time_s', t), ('speed_mps', v), ('grade_rad', g)):
            bad = np.flatnonzero(~np.isfinite(x))
            if bad.size:
                raise DriverError(f'speed profile{where}: {name} of row {int(bad[0]) + 1} is {x[bad[0]]}; '
                                  'expected a finite number')
        dec = np.flatnonzero(np.diff(t) < 0)
        if dec.size:
            k = int(dec[0])
            raise DriverError(f'speed profile{where}: time_s goes back from {t[k]:g} s (row {k + 1}) to '
                              f'{t[k + 1]:g} s; expected non-decreasing times')
        neg = np.flatnonzero(v < 0)
        if neg.size:
            raise DriverError(f'speed profile{where}: speed_mps of row {int(neg[0]) + 1} is {v[neg[0]]:g}; '
                              'expected >= 0 (the driver drives forward)')
        steep = np.flatnonzero(np.abs(g) >= math.pi / 4)
        if steep.size:
            raise DriverError(f'speed profile{where}: grade_rad of row {int(steep[0]) + 1} is '
                              f'{g[steep[0]]:g} rad; expected a road grade below pi/4 in magnitude')
        object.__setattr__(self, 'time_s', t)
        object.__setattr__(self, 'speed_mps', v)
        object.__setattr__(self, 'grade_rad', g)

    @property
    def duration(self) -> float:
        """Time of the last row, s."""
        return float(self.time_s[-1])

    def _segment(self, t: float) -> int:
        # the segment that holds t; a repeated time is a step, the later row wins
        return int(np.clip(np.searchsorted(self.time_s, t, side='right') - 1, 0, self.time_s.size - 2))

    def speed(self, t: float) -> float:
        """The profile's speed at ``t`` (s), m/s."""
        return float(np.interp(t, self.time_s, self.speed_mps))

    def grade(self, t: float) -> float:
        """The road grade at ``t`` (s), rad (uphill positive)."""
        return float(np.interp(t, self.time_s, self.grade_rad))

    def acceleration(self, t: float) -> float:
        """The slope of the speed at ``t`` (s), m/s²; 0 outside the profile and on a step."""
        if t < self.time_s[0] or t >= self.time_s[-1]:
            return 0.0
        k = self._segment(t)
        dt = self.time_s[k + 1] - self.time_s[k]
        return 0.0 if dt <= 0 else float((self.speed_mps[k + 1] - self.speed_mps[k]) / dt)


def builtin_drive() -> SpeedProfile:
    """The built-in drive (:data:`BUILTIN_DRIVE`): 0 → 80 km/h, a 1 % hill, a stop; 230 s."""
    rows = np.array(BUILTIN_DRIVE, dtype=float)
    return SpeedProfile(rows[:, 0], rows[:, 1], rows[:, 2], source='the built-in drive')


def load_profile(path) -> SpeedProfile:
    """Read a speed profile CSV: a header with ``time_s,speed_mps`` (and optionally ``grade_rad``).

    Parameters
    ----------
    path : str or Path
        The file. Columns in any order; other columns are ignored; ``#`` lines are comments.

    Raises
    ------
    DriverError
        A missing column, a cell that is not a number, times that go back,
        a negative speed, fewer than 2 rows; OSError if the file cannot be read.
    """
    path = Path(path)
    with open(path, newline='') as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith('#')]
    if not lines:
        raise DriverError(f'{path}: empty; expected a header time_s,speed_mps and rows')
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    missing = [c for c in ('time_s', 'speed_mps') if c not in header]
    if missing:
        raise DriverError(f'{path}: no column {", ".join(missing)} in the header ({",".join(header)}); '
                          'expected time_s,speed_mps[,grade_rad]')
    cols = {c: header.index(c) for c in ('time_s', 'speed_mps', 'grade_rad') if c in header}
    data = {c: [] for c in cols}
    for n, row in enumerate(reader, start=2):
        for c, i in cols.items():
            try:
                data[c].append(float(row[i]))
            except (IndexError, ValueError):
                cell = row[i] if i < len(row) else '(missing)'
                raise DriverError(f'{path}: line {n}, column {c} is {cell!r}; expected a number') from None
    return SpeedProfile(np.array(data['time_s']), np.array(data['speed_mps']),
                        np.array(data['grade_rad']) if 'grade_rad' in data else None, source=str(path))


def write_profile(path, profile: SpeedProfile) -> None:
    """Write ``profile`` as a CSV that :func:`load_profile` reads back (``time_s,speed_mps,grade_rad``).

    Parameters
    ----------
    path : str or Path
        The file to write.
    profile : SpeedProfile
        What to write.
    """
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(['time_s', 'speed_mps', 'grade_rad'])
        for row in zip(profile.time_s, profile.speed_mps, profile.grade_rad):
            w.writerow([repr(float(x)) for x in row])


#: Each setting's unit and description (the node's parameter descriptors).
SETTING_UNITS = {
    'r_d': ('m', 'dynamic wheel radius: v = ω_w·r_d'),
    'kp': ('1/(m/s)', 'proportional gain: pedal per speed error'),
    'ki': ('1/m', 'integral gain: pedal per integrated speed error'),
    'kff': ('1/(m/s²)', 'feedforward: pedal per reference acceleration'),
    'preview_s': ('s', 'how far ahead the driver reads the profile'),
    'pedal_rate': ('1/s', 'fastest change of the pedal and the brake; 0: none'),
    'speed_filter_s': ('s', 'time constant of the low-pass on the measured speed'),
    'stop_speed': ('m/s', 'speed below which the truck is at rest'),
    'hold_brake': ('-', 'brake held at rest'),
}


@dataclass(frozen=True)
class DriverSettings:
    """The driver's gains and times, with their units (:data:`SETTING_UNITS`); checked on construction."""

    r_d: float = 0.5
    kp: float = 0.5
    ki: float = 0.1
    kff: float = 0.5
    preview_s: float = 0.5
    pedal_rate: float = 2.0
    speed_filter_s: float = 0.1
    stop_speed: float = 0.1
    hold_brake: float = 0.2

    def __post_init__(self):
        for name in SETTING_UNITS:
            v = getattr(self, name)
            unit = SETTING_UNITS[name][0]
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v < 0:
                raise DriverError(f'driver setting {name} = {v!r} [{unit}]; expected a finite number >= 0')
        if self.r_d <= 0:
            raise DriverError(f'driver setting r_d = {self.r_d!r} [m]; expected > 0')
        if self.hold_brake > 1:
            raise DriverError(f'driver setting hold_brake = {self.hold_brake!r}; expected within [0, 1]')


@dataclass(frozen=True)
class DriverCommands:
    """One sample's output: pedal and brake 0..1, and what they came from (m/s, rad)."""

    pedal: float
    brake: float
    speed_ref: float
    speed: float
    grade: float


class Driver:
    """Follows ``profile`` with the PI law of the module docstring.

    Parameters
    ----------
    profile : SpeedProfile
        The speed to follow (and the road's grade, passed on).
    settings : DriverSettings, optional
        Gains and times.
    """

    def __init__(self, profile: SpeedProfile, settings: DriverSettings | None = None):
        if not isinstance(profile, SpeedProfile):
            raise DriverError(f'profile {profile!r}; expected a SpeedProfile')
        self.profile = profile
        self.settings = DriverSettings() if settings is None else settings
        self.reset()

    def reset(self) -> None:
        """Back to the start: no sample seen, the integral cleared."""
        self.t = None
        self._v = None
        self._i = 0.0
        self._u = 0.0       # pedal − brake, rate-limited

    def step(self, t: float, wheel_speed: float, shifting: bool = False) -> DriverCommands:
        """The pedal and brake for the wheel speed measured at ``t``.

        Parameters
        ----------
        t : float
            Time, s (the profile's time); must not decrease.
        wheel_speed : float
            The wheel-speed sensor, rad/s.
        shifting : bool
            True while the gearbox changes gear: the integral is held.
        """
        s = self.settings
        if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t):
            raise DriverError(f'time {t!r}; expected a finite number of seconds')
        if isinstance(wheel_speed, bool) or not isinstance(wheel_speed, numbers.Real) \
                or not math.isfinite(wheel_speed):
            raise DriverError(f'wheel speed {wheel_speed!r}; expected a finite number of rad/s')
        if self.t is not None and t < self.t:
            raise DriverError(f'time went back from {self.t!r} s to {t!r} s; expected non-decreasing '
                              'time (reset() starts a new run)')
        t = float(t)
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        v_meas = float(wheel_speed) * s.r_d
        if self._v is None:
            self._v = v_meas
        elif dt > 0:
            self._v += dt / (s.speed_filter_s + dt) * (v_meas - self._v)
        v = self._v
        tp = t + s.preview_s
        v_ref, a_ref = self.profile.speed(tp), self.profile.acceleration(tp)
        if v_ref <= 0.0 and v < s.stop_speed:
            self._i = 0.0
            u = -s.hold_brake
        else:
            e = v_ref - v
            u = s.kp * e + s.ki * self._i + s.kff * a_ref
            saturated = (u >= 1.0 and e > 0) or (u <= -1.0 and e < 0)
            if not shifting and not saturated:
                self._i += e * dt
            u = min(max(u, -1.0), 1.0)
        if s.pedal_rate > 0 and dt > 0:
            # one foot: it leaves the pedal before it reaches the brake
            step = s.pedal_rate * dt
            u = min(max(u, self._u - step), self._u + step)
        self._u = u
        pedal, brake = max(u, 0.0), max(-u, 0.0)
        return DriverCommands(pedal=pedal, brake=brake, speed_ref=self.profile.speed(t), speed=v,
                              grade=self.profile.grade(t))
