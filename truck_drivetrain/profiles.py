"""Engine torque manoeuvres M_e(t), N·m, for offline runs and the torque_profile node.

A :class:`Profile` is piecewise linear with jumps: knots ``(t_k, M_k)``; two
knots at the same time make a step. Before the first knot it holds the first
value, after the last the last value. The paper's pulse (Fig 6) is two steps.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import TruckDrivetrainError

__all__ = ['Profile', 'ProfileError', 'paper_pulse', 'step', 'ramp', 'from_csv', 'from_knots']


class ProfileError(TruckDrivetrainError, ValueError):
    """A torque profile that cannot be used; the message says why."""


@dataclass(frozen=True)
class Profile:
    """Engine torque M_e(t) in N·m, t in s (vectorised ``__call__``)."""

    times: np.ndarray     #: knot times, s, non-decreasing
    torques: np.ndarray   #: knot torques, N·m
    name: str = 'profile'

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        tk, mk = self.times, self.torques
        # Index of the last knot at or before t: a step (repeated time) takes its later value.
        i = np.searchsorted(tk, t, side='right') - 1
        i_lo = np.clip(i, 0, len(tk) - 1)
        i_hi = np.clip(i + 1, 0, len(tk) - 1)
        t0, t1 = tk[i_lo], tk[i_hi]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        w = np.where((i >= 0) & (i + 1 < len(tk)) & (t1 > t0), (t - t0) / span, 0.0)
        out = mk[i_lo] + w * (mk[i_hi] - mk[i_lo])
        out = np.where(i < 0, mk[0], out)
        return out if out.ndim else float(out)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """Times where M_e jumps (an adaptive integrator must not step across them)."""
        tk = self.times
        return tuple(float(t) for t in tk[1:][np.diff(tk) == 0])

    @property
    def end_time(self) -> float:
        """Time of the last knot, s."""
        return float(self.times[-1])

    def per_step(self, dt: float, n_steps: int) -> np.ndarray:
        """M_e at t = k·dt for k < n_steps: the value held over each integrator step.

        Times are rounded to a millionth of a step so that a jump at 5 s takes
        effect in the step that starts at 5 s despite binary fractions.
        """
        t = np.arange(n_steps) * dt
        return self(t + dt * 1e-6)


def from_knots(times, torques, name: str = 'profile') -> Profile:
    """A profile through knots ``times`` (s) and ``torques`` (N·m), called ``name`` in errors.

    Checked: finite, same length, time non-decreasing (a repeated time is a step).
    """
    t = np.asarray(times, dtype=float).ravel()
    m = np.asarray(torques, dtype=float).ravel()
    if t.size == 0 or t.size != m.size:
        raise ProfileError(f'{name}: need the same number (>= 1) of times and torques, '
                           f'got {t.size} and {m.size}')
    bad = np.flatnonzero(~np.isfinite(t) | ~np.isfinite(m))
    if bad.size:
        k = int(bad[0])
        raise ProfileError(f'{name}: row {k + 1} has a non-finite value (time {t[k]}, torque {m[k]}); '
                           'expected finite numbers')
    dec = np.flatnonzero(np.diff(t) < 0)
    if dec.size:
        k = int(dec[0])
        raise ProfileError(f'{name}: time decreases at row {k + 2} ({t[k]} s then {t[k + 1]} s); '
                           'expected non-decreasing times (repeat a time for a step)')
    return Profile(t, m, name)


def paper_pulse(M_emin: float = 150.0, M_emax: float = 825.0, t_on: float = 5.0,
                t_off: float = 8.0) -> Profile:
    """The paper's Fig 6: M_emin, stepped to M_emax at t_on and back at t_off (N·m, s)."""
    if not t_off > t_on:
        raise ProfileError(f'pulse: t_off = {t_off} s must come after t_on = {t_on} s')
    return from_knots([0.0, t_on, t_on, t_off, t_off], [M_emin, M_emin, M_emax, M_emax, M_emin],
                      'paper pulse')


def step(t0: float, before: float, after: float) -> Profile:
    """A torque step at t0 (s) from ``before`` to ``after`` (N·m): tip-in or tip-out."""
    return from_knots([0.0, t0, t0], [before, before, after], 'step')


def ramp(t0: float, before: float, after: float, rate: float) -> Profile:
    """From ``before`` to ``after`` (N·m) starting at t0 (s) at ``rate`` N·m/s (> 0)."""
    if not (math.isfinite(rate) and rate > 0):
        raise ProfileError(f'ramp: rate = {rate} N·m/s; expected a positive number')
    t1 = t0 + abs(after - before) / rate
    return from_knots([0.0, t0, t1], [before, before, after], 'ramp')


def from_csv(path: str | Path) -> Profile:
    """The ``time_s,torque_nm`` CSV at ``path`` (header line required), checked row by row."""
    path = Path(path)
    try:
        fh = path.open(newline='')
    except FileNotFoundError:
        raise ProfileError(f'torque profile {path} not found') from None
    except OSError as exc:
        raise ProfileError(f'cannot read torque profile {path}: {exc.strerror}') from None
    times, torques = [], []
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ProfileError(f'{path}: empty file; expected a header "time_s,torque_nm" and rows')
        cols = [h.strip() for h in header]
        if cols[:2] != ['time_s', 'torque_nm']:
            raise ProfileError(f'{path}: header is {",".join(cols)!r}; expected "time_s,torque_nm"')
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < 2:
                raise ProfileError(f'{path}, line {lineno}: expected 2 columns, got {len(row)}')
            try:
                t, m = float(row[0]), float(row[1])
            except ValueError:
                raise ProfileError(f'{path}, line {lineno}: {",".join(row)!r} is not two numbers') from None
            if not (math.isfinite(t) and math.isfinite(m)):
                raise ProfileError(f'{path}, line {lineno}: non-finite value {",".join(row)!r}')
            if times and t < times[-1]:
                raise ProfileError(f'{path}, line {lineno}: time {t} s is before the previous '
                                   f'{times[-1]} s; expected non-decreasing times')
            times.append(t)
            torques.append(m)
    if not times:
        raise ProfileError(f'{path}: no data rows; expected "time_s,torque_nm" rows')
    return from_knots(times, torques, str(path))
