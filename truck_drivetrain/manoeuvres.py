"""Engine-torque manoeuvres M_e(t) (N·m, t in s): the one torque input of every run.

The same :class:`Manoeuvre` drives an offline run (:func:`truck_drivetrain.simulation.simulate`,
``truck-drivetrain simulate --profile/--manoeuvre``), a sensitivity study, a sweep and the
``torque_profile`` node:

==============  ==============================================================
``paper``       the paper's Fig 6 pulse: low, high at t_on, low again at t_off
``tip_in``      a step from low to high at t_on
``tip_out``     a step from high to low at t_on
``tip_in_out``  tip-in at t_on, tip-out at t_off (the paper pulse, any levels)
``ramp``        from low to high starting at t_on at ``ramp_rate`` N·m/s
``chirp``       offset + amplitude·sin(φ(t)), a linear sweep f0 → f1 over
                ``sweep_time`` s from t_on (offset before and after)
``random``      offset + Gaussian noise band-limited to [f0, f1] with r.m.s.
                ``amplitude``, seeded, for identification (from t_on, for
                ``sweep_time`` s)
``csv``         a ``time_s,torque_nm`` file (:func:`from_csv`; its optional ``clutch`` and
                ``gear`` columns are run inputs, :func:`profile_inputs`)
==============  ==============================================================

Steps, ramps and CSV files are piecewise linear through knots ``(t_k, M_k)``
(:func:`from_knots`): two knots at the same time make a step; before the
first knot the first value holds, after the last the last value.

A :class:`Manoeuvre` is vectorised (``m(t)``), knows when it ends, the
highest frequency it is made of (for a chirp or random signal) and its jump
times (:attr:`Manoeuvre.breakpoints`, which adaptive Kutta-Merson must not
step across); :meth:`Manoeuvre.check_rate` refuses a publish rate whose
Nyquist frequency lies below that content. ``loop=True`` repeats it with
period ``end_time``. :meth:`Manoeuvre.held` is what a node run applies: the
value at each publish instant, held for one period.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import TruckDrivetrainError

__all__ = ['MANOEUVRES', 'Manoeuvre', 'ManoeuvreError', 'build', 'from_knots', 'step', 'paper',
           'tip_in', 'tip_out', 'tip_in_out', 'ramp', 'chirp', 'band_limited_random', 'from_csv',
           'profile_inputs', 'held_knots', 'PROFILE_INPUTS',
           'DEFAULTS']

MANOEUVRES = ('paper', 'tip_in', 'tip_out', 'tip_in_out', 'ramp', 'chirp', 'random', 'csv')

#: The settings :func:`build` takes, their defaults and units (the node's parameters).
DEFAULTS = {
    'low': (150.0, 'N·m', 'low torque level (paper M_emin)'),
    'high': (825.0, 'N·m', 'high torque level (paper M_emax)'),
    't_on': (5.0, 's', 'time of the tip-in / start of the ramp, chirp or random signal'),
    't_off': (8.0, 's', 'time of the tip-out (paper, tip_in_out)'),
    'ramp_rate': (1000.0, 'N·m/s', 'ramp slope (ramp)'),
    'f0': (0.1, 'Hz', 'chirp start frequency / random band low edge'),
    'f1': (20.0, 'Hz', 'chirp end frequency / random band high edge'),
    'amplitude': (100.0, 'N·m', 'chirp sine amplitude / random r.m.s.'),
    'offset': (400.0, 'N·m', 'chirp and random mean torque'),
    'sweep_time': (40.0, 's', 'duration of the chirp or random signal'),
    'seed': (0, '-', 'random generator seed (random)'),
    'csv_path': ('', '-', 'time_s,torque_nm file (csv)'),
}


class ManoeuvreError(TruckDrivetrainError, ValueError):
    """A manoeuvre that cannot be built, run or published; the message says why."""


@dataclass(frozen=True)
class Manoeuvre:
    """Engine torque M_e(t), N·m (vectorised ``__call__``, t in s).

    Attributes
    ----------
    name : str
        What it is called in errors and run descriptions (a CSV: its path).
    signal : callable
        M_e of an array of times (s) over one period, N·m.
    end_time : float
        Time after which the value no longer changes (the loop period), s.
    max_frequency_hz : float
        The highest frequency the signal is made of (0 for steps, ramps and
        CSV files, which are not band-limited by construction), Hz.
    breakpoints : tuple of float
        Times of jumps within one period, s (an adaptive integrator must not
        step across them; :meth:`jumps` lists them over a whole run).
    loop : bool
        Repeat with period ``end_time``.
    """

    name: str
    signal: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    end_time: float
    max_frequency_hz: float = 0.0
    breakpoints: tuple[float, ...] = ()
    loop: bool = False

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        if self.loop and self.end_time > 0:
            t = np.mod(t, self.end_time)
        out = np.asarray(self.signal(t), dtype=float)
        return out if out.ndim else float(out)

    def looped(self, loop: bool = True) -> 'Manoeuvre':
        """The same manoeuvre, repeated (``loop`` True) or not with period ``end_time``."""
        if loop and not self.end_time > 0:
            raise ManoeuvreError(f'{self.name}: cannot loop a manoeuvre of length {self.end_time} s')
        return Manoeuvre(self.name, self.signal, self.end_time, self.max_frequency_hz,
                         self.breakpoints, loop)

    def jumps(self, until: float) -> tuple[float, ...]:
        """Every jump time t < ``until`` (s) of the run, loop repeats and loop seams included."""
        if not self.loop:
            return tuple(b for b in self.breakpoints if b < until)
        T = self.end_time
        seam = () if float(self.signal(np.asarray(T))) == float(self.signal(np.asarray(0.0))) else (0.0,)
        out = []
        for r in range(int(math.ceil(until / T)) + 1):
            out += [r * T + b for b in self.breakpoints + (seam if r else ())]
        return tuple(sorted(b for b in set(out) if 0 < b < until))

    def check_rate(self, rate: float) -> None:
        """Refuse a publish ``rate`` (Hz) whose Nyquist frequency is not above the content."""
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ManoeuvreError(f'publish rate = {rate!r} Hz; expected a positive number')
        if self.max_frequency_hz >= 0.5 * rate:
            raise ManoeuvreError(
                f'{self.name}: content up to {self.max_frequency_hz:g} Hz is at or above the Nyquist '
                f'frequency {0.5 * rate:g} Hz of the {rate:g} Hz publish rate; expected f1 < '
                f'{0.5 * rate:g} Hz or a rate above {2 * self.max_frequency_hz:g} Hz')

    def held(self, rate: float) -> 'Manoeuvre':
        """What a node run applies: M_e(t_k) at each publish instant t_k, held for 1/``rate`` s.

        t_k is the node's stamp of tick k (integer ns, ``round(k·10⁹/rate)``)
        in seconds, the time the ``torque_profile`` node evaluates the
        manoeuvre at in lockstep; so an offline run on ``m.held(rate)`` is
        the node run on ``m`` to the bit. The holds jump at every t_k
        (breakpoints) up to the end of the manoeuvre.
        """
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ManoeuvreError(f'hold rate = {rate!r} Hz; expected a positive number')
        if self.loop:
            raise ManoeuvreError(f'{self.name}: hold the manoeuvre before looping it, not after')
        inner, period_ns = self, 1e9 / rate

        def signal(t):
            # a time within a millionth of a period of an instant belongs to it (binary fractions)
            k = np.floor(np.asarray(t, dtype=float) * rate + 1e-6)
            return inner(np.round(np.maximum(k, 0.0) * period_ns) / 1e9)

        n = int(math.ceil(self.end_time * rate - 1e-6))
        ends = [int(round(k * period_ns)) / 1e9 for k in range(1, n + 1)]
        return Manoeuvre(f'{self.name} held at {rate:g} Hz', signal, ends[-1] if ends else 0.0,
                         self.max_frequency_hz, tuple(ends))

    def per_step(self, dt: float, n_steps: int) -> np.ndarray:
        """M_e at k·dt for k < ``n_steps``, N·m, ``dt`` in s (a jump at t acts from the step at t).

        Times are nudged by a millionth of a step so that a jump at 5 s takes
        effect in the step that starts at 5 s despite binary fractions.
        """
        return self(np.arange(n_steps) * dt + dt * 1e-6)


def _finite(name: str, value, unit: str, *, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value):
        raise ManoeuvreError(f'{name} = {value!r}; expected a finite number in {unit}')
    if positive and not value > 0:
        raise ManoeuvreError(f'{name} = {value!r}; expected a number > 0 {unit}')
    if nonneg and value < 0:
        raise ManoeuvreError(f'{name} = {value!r}; expected a number >= 0 {unit}')
    return float(value)


class _Knots:
    """Piecewise-linear M_e through knots (times s, torques N·m); a repeated time is a step."""

    def __init__(self, times: np.ndarray, torques: np.ndarray):
        self.times, self.torques = times, torques

    def __call__(self, t):
        tk, mk = self.times, self.torques
        # Index of the last knot at or before t: a step (repeated time) takes its later value.
        i = np.searchsorted(tk, t, side='right') - 1
        i_lo = np.clip(i, 0, len(tk) - 1)
        i_hi = np.clip(i + 1, 0, len(tk) - 1)
        t0, t1 = tk[i_lo], tk[i_hi]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        w = np.where((i >= 0) & (i + 1 < len(tk)) & (t1 > t0), (t - t0) / span, 0.0)
        out = mk[i_lo] + w * (mk[i_hi] - mk[i_lo])
        return np.where(i < 0, mk[0], out)


def from_knots(times, torques, name: str = 'profile') -> Manoeuvre:
    """A piecewise-linear manoeuvre through knots ``times`` (s) and ``torques`` (N·m).

    ``name`` labels it in errors. Checked: finite, same length, time
    non-decreasing (a repeated time is a step, listed in ``breakpoints``).
    """
    t = np.asarray(times, dtype=float).ravel()
    m = np.asarray(torques, dtype=float).ravel()
    if t.size == 0 or t.size != m.size:
        raise ManoeuvreError(f'{name}: need the same number (>= 1) of times and torques, '
                             f'got {t.size} and {m.size}')
    bad = np.flatnonzero(~np.isfinite(t) | ~np.isfinite(m))
    if bad.size:
        k = int(bad[0])
        raise ManoeuvreError(f'{name}: row {k + 1} has a non-finite value (time {t[k]}, torque {m[k]}); '
                             'expected finite numbers')
    dec = np.flatnonzero(np.diff(t) < 0)
    if dec.size:
        k = int(dec[0])
        raise ManoeuvreError(f'{name}: time decreases at row {k + 2} ({t[k]} s then {t[k + 1]} s); '
                             'expected non-decreasing times (repeat a time for a step)')
    jumps = tuple(float(x) for x in t[1:][np.diff(t) == 0])
    return Manoeuvre(name, _Knots(t, m), float(t[-1]), 0.0, jumps)


def step(t0: float, before: float, after: float, name: str = 'step') -> Manoeuvre:
    """A torque step at ``t0`` (s) from ``before`` to ``after`` (N·m), called ``name``."""
    t0 = _finite('t_on' if name != 'step' else 't0', t0, 's', nonneg=True)
    before, after = _finite('before', before, 'N·m'), _finite('after', after, 'N·m')
    return from_knots([0.0, t0, t0], [before, before, after], name)


def paper(low: float = 150.0, high: float = 825.0, t_on: float = 5.0, t_off: float = 8.0) -> Manoeuvre:
    """The paper's Fig 6 pulse: low (N·m), high from t_on to t_off (s), then low."""
    return tip_in_out(t_on, t_off, low, high, name='paper')


def tip_in_out(t_on: float = 5.0, t_off: float = 8.0, low: float = 150.0, high: float = 825.0,
               name: str = 'tip_in_out') -> Manoeuvre:
    """Tip-in from ``low`` to ``high`` (N·m) at ``t_on`` and tip-out at ``t_off`` (s).

    ``name`` labels the manoeuvre (and its errors).
    """
    t_on, t_off = _finite('t_on', t_on, 's', nonneg=True), _finite('t_off', t_off, 's')
    low, high = _finite('low', low, 'N·m'), _finite('high', high, 'N·m')
    if not t_off > t_on:
        raise ManoeuvreError(f'{name}: t_off = {t_off} s must come after t_on = {t_on} s')
    return from_knots([0.0, t_on, t_on, t_off, t_off], [low, low, high, high, low], name)


def tip_in(t_on: float = 5.0, low: float = 150.0, high: float = 825.0) -> Manoeuvre:
    """A step from ``low`` to ``high`` (N·m) at t_on (s)."""
    return step(t_on, _finite('low', low, 'N·m'), _finite('high', high, 'N·m'), 'tip_in')


def tip_out(t_on: float = 5.0, high: float = 825.0, low: float = 150.0) -> Manoeuvre:
    """A step from ``high`` down to ``low`` (N·m) at t_on (s)."""
    return step(t_on, _finite('high', high, 'N·m'), _finite('low', low, 'N·m'), 'tip_out')


def ramp(t_on: float = 5.0, low: float = 150.0, high: float = 825.0,
         ramp_rate: float = 1000.0) -> Manoeuvre:
    """From ``low`` to ``high`` (N·m) starting at t_on (s) at ``ramp_rate`` N·m/s."""
    t_on = _finite('t_on', t_on, 's', nonneg=True)
    rate = _finite('ramp_rate', ramp_rate, 'N·m/s', positive=True)
    low, high = _finite('low', low, 'N·m'), _finite('high', high, 'N·m')
    return from_knots([0.0, t_on, t_on + abs(high - low) / rate], [low, low, high], 'ramp')


def chirp(f0: float = 0.1, f1: float = 20.0, amplitude: float = 100.0, offset: float = 400.0,
          t_on: float = 0.0, sweep_time: float = 40.0) -> Manoeuvre:
    """A linear sine sweep, N·m: offset + amplitude·sin(2π(f0·τ + (f1 − f0)·τ²/(2T))).

    τ = t − t_on over 0 <= τ < T = ``sweep_time`` s; ``offset`` before and
    after. The instantaneous frequency runs from f0 to f1 (Hz, either way).
    """
    f0 = _finite('f0', f0, 'Hz', positive=True)
    f1 = _finite('f1', f1, 'Hz', positive=True)
    amplitude = _finite('amplitude', amplitude, 'N·m', nonneg=True)
    offset = _finite('offset', offset, 'N·m')
    t_on = _finite('t_on', t_on, 's', nonneg=True)
    T = _finite('sweep_time', sweep_time, 's', positive=True)
    k = (f1 - f0) / T

    def signal(t):
        tau = t - t_on
        inside = (tau >= 0) & (tau < T)
        tau = np.where(inside, tau, 0.0)
        return offset + np.where(inside, amplitude * np.sin(2 * np.pi * (f0 * tau + 0.5 * k * tau * tau)),
                                 0.0)

    return Manoeuvre('chirp', signal, t_on + T, max(f0, f1))


def band_limited_random(f0: float = 0.1, f1: float = 20.0, amplitude: float = 100.0,
                        offset: float = 400.0, t_on: float = 0.0, sweep_time: float = 40.0,
                        seed: int = 0, grid_rate: float | None = None) -> Manoeuvre:
    """Gaussian noise band-limited to [f0, f1] Hz, r.m.s. ``amplitude`` N·m about ``offset``.

    It starts at ``t_on`` (s; ``offset`` before) and lasts ``sweep_time`` s.

    Made in the frequency domain on a grid at ``grid_rate`` Hz (default
    the larger of 200 Hz and 8·f1): independent complex Gaussian
    coefficients inside the band, zero outside, so the signal is exactly
    band-limited and periodic over ``sweep_time``; scaled to the r.m.s.
    asked for. Between grid points it is linearly interpolated. The same
    seed gives the same signal.
    """
    f0 = _finite('f0', f0, 'Hz', nonneg=True)
    f1 = _finite('f1', f1, 'Hz', positive=True)
    if not f1 > f0:
        raise ManoeuvreError(f'random: band [{f0}, {f1}] Hz is empty; expected f0 < f1')
    amplitude = _finite('amplitude', amplitude, 'N·m', nonneg=True)
    offset = _finite('offset', offset, 'N·m')
    t_on = _finite('t_on', t_on, 's', nonneg=True)
    T = _finite('sweep_time', sweep_time, 's', positive=True)
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ManoeuvreError(f'seed = {seed!r}; expected a whole number >= 0')
    grid = float(grid_rate) if grid_rate is not None else max(200.0, 8.0 * f1)
    n = int(round(T * grid))
    freqs = np.fft.rfftfreq(n, 1.0 / grid)
    band = (freqs >= f0) & (freqs <= f1) & (freqs > 0)
    if not band.any():
        raise ManoeuvreError(f'random: no frequency line of a {T:g} s record (resolution '
                             f'{1 / T:.3g} Hz) lies in [{f0}, {f1}] Hz; widen the band or lengthen it')
    rng = np.random.default_rng(int(seed))
    spec = np.zeros(freqs.size, dtype=complex)
    spec[band] = rng.standard_normal(band.sum()) + 1j * rng.standard_normal(band.sum())
    x = np.fft.irfft(spec, n)
    x *= amplitude / np.sqrt(np.mean(x * x))
    tg = np.arange(n + 1) / grid
    xg = np.concatenate([x, x[:1]])  # periodic: close the last interval on the first sample

    def signal(t):
        tau = t - t_on
        inside = (tau >= 0) & (tau < T)
        return offset + np.where(inside, np.interp(np.where(inside, tau, 0.0), tg, xg), 0.0)

    return Manoeuvre('random', signal, t_on + T, f1)


def from_csv(path: str | Path) -> Manoeuvre:
    """The ``time_s,torque_nm`` CSV at ``path`` (header line required), checked row by row.

    Piecewise linear through its rows (a repeated time is a step); named by its path.
    Optional columns after the two (``clutch``, ``gear``) are read by :func:`profile_inputs`.
    """
    times, cols = _read_profile(path)
    return from_knots(times, cols['torque_nm'], str(path))


#: The optional columns of a profile CSV: name -> (what it is, held from its row on).
PROFILE_INPUTS = {'clutch': ('clutch engagement 0 (open) ... 1 (closed)', False),
                  'gear': ('requested gear, a whole number (0 neutral)', True),
                  'brake': ('service brake 0 (released) ... 1 (full)', False),
                  'grade': ('road grade in rad (the inclination, uphill positive, |grade| < pi/4)', False)}


def profile_inputs(path: str | Path) -> dict:
    """The run inputs of the profile CSV at ``path``'s optional columns: name -> Manoeuvre (empty: none).

    ``clutch`` (0..1), ``brake`` (0..1) and ``grade`` (rad, in place of the
    parameter ``alpha``) are piecewise linear like the torque; ``gear`` (a
    whole number) holds each row's value from its time on. An empty cell
    keeps the column's previous value.
    """
    times, cols = _read_profile(path)
    out = {}
    for name, (what, hold) in PROFILE_INPUTS.items():
        if name not in cols:
            continue
        values = np.asarray(cols[name], float)
        if name == 'clutch' and np.any((values < 0) | (values > 1)):
            k = int(np.flatnonzero((values < 0) | (values > 1))[0])
            raise ManoeuvreError(f'{path}: clutch = {values[k]:g} at {times[k]:g} s; expected 0 (open) ... 1 (closed)')
        if name == 'brake' and np.any((values < 0) | (values > 1)):
            k = int(np.flatnonzero((values < 0) | (values > 1))[0])
            raise ManoeuvreError(f'{path}: brake = {values[k]:g} at {times[k]:g} s; expected 0 (released) ... 1 '
                                 '(full)')
        if name == 'grade' and np.any(np.abs(values) >= math.pi / 4):
            k = int(np.flatnonzero(np.abs(values) >= math.pi / 4)[0])
            raise ManoeuvreError(f'{path}: grade = {values[k]:g} rad at {times[k]:g} s; expected a road '
                                 'inclination in rad, |grade| < pi/4 (0.01 is a 1 % hill)')
        if name == 'gear' and np.any(values != np.round(values)):
            k = int(np.flatnonzero(values != np.round(values))[0])
            raise ManoeuvreError(f'{path}: gear = {values[k]:g} at {times[k]:g} s; expected a whole number '
                                 '(0 neutral)')
        out[name] = held_knots(times, values, f'{path}:{name}') if hold else from_knots(times, values,
                                                                                       f'{path}:{name}')
    return out


class _Held:
    """Piecewise-constant values: each knot's from its time on (the first before it)."""

    def __init__(self, times: np.ndarray, values: np.ndarray):
        self.times, self.values = times, values

    def __call__(self, t):
        i = np.searchsorted(self.times, t, side='right') - 1
        return self.values[np.clip(i, 0, len(self.times) - 1)]


def held_knots(times, values, name: str = 'held') -> Manoeuvre:
    """``values`` held from each of ``times`` (s) on (a command such as a gear), checked as :func:`from_knots`.

    ``name`` labels it in errors; before the first time the first value holds.
    """
    ref = from_knots(times, values, name)   # the same checks
    t, v = np.asarray(times, float).ravel(), np.asarray(values, float).ravel()
    jumps = tuple(float(t[k]) for k in range(1, t.size) if v[k] != v[k - 1])
    return Manoeuvre(name, _Held(t, v), ref.end_time, 0.0, jumps)


def _read_profile(path):
    # (times, {column: values}) of a profile CSV; the optional columns named in its header
    path = Path(path)
    try:
        fh = path.open(newline='')
    except FileNotFoundError:
        raise ManoeuvreError(f'torque profile {path} not found') from None
    except OSError as exc:
        raise ManoeuvreError(f'cannot read torque profile {path}: {exc.strerror}') from None
    times = []
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ManoeuvreError(f'{path}: empty file; expected a header "time_s,torque_nm" and rows')
        names = [h.strip() for h in header]
        if names[:2] != ['time_s', 'torque_nm']:
            raise ManoeuvreError(f'{path}: header is {",".join(names)!r}; expected "time_s,torque_nm"')
        extra = [c for c in names[2:] if c]
        unknown = [c for c in extra if c not in PROFILE_INPUTS]
        if unknown or len(set(extra)) != len(extra):
            raise ManoeuvreError(f'{path}: column(s) {", ".join(unknown or extra)!r} after time_s,torque_nm; '
                                 f'expected some of {", ".join(PROFILE_INPUTS)}, each once')
        cols = {c: [] for c in ['torque_nm'] + extra}
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < 2:
                raise ManoeuvreError(f'{path}, line {lineno}: expected 2 columns, got {len(row)}')
            try:
                t, m = float(row[0]), float(row[1])
            except ValueError:
                raise ManoeuvreError(f'{path}, line {lineno}: {",".join(row)!r} is not two numbers') from None
            if not (math.isfinite(t) and math.isfinite(m)):
                raise ManoeuvreError(f'{path}, line {lineno}: non-finite value {",".join(row)!r}')
            if times and t < times[-1]:
                raise ManoeuvreError(f'{path}, line {lineno}: time {t} s is before the previous '
                                     f'{times[-1]} s; expected non-decreasing times')
            times.append(t)
            cols['torque_nm'].append(m)
            for j, c in enumerate(extra, start=2):
                cell = row[j].strip() if j < len(row) else ''
                if not cell:
                    if not cols[c]:
                        raise ManoeuvreError(f'{path}, line {lineno}: no {c} value in the first row; expected '
                                             f'a {PROFILE_INPUTS[c][0]}')
                    cols[c].append(cols[c][-1])
                    continue
                try:
                    v = float(cell)
                except ValueError:
                    raise ManoeuvreError(f'{path}, line {lineno}: {c} = {cell!r} is not a number; expected '
                                         f'a {PROFILE_INPUTS[c][0]}') from None
                if not math.isfinite(v):
                    raise ManoeuvreError(f'{path}, line {lineno}: {c} = {cell!r}; expected a finite number')
                cols[c].append(v)
    if not times:
        raise ManoeuvreError(f'{path}: no data rows; expected "time_s,torque_nm" rows')
    return times, cols


def build(name: str, **settings) -> Manoeuvre:
    """The manoeuvre ``name`` (one of :data:`MANOEUVRES`) from the settings it uses.

    Settings not used by that manoeuvre are ignored; missing ones take
    :data:`DEFAULTS`. Raises :class:`ManoeuvreError` naming the problem.

    Examples
    --------
    >>> m = build('tip_in', t_on=1.0, low=150.0, high=825.0)
    >>> float(m(0.5)), float(m(1.0))
    (150.0, 825.0)
    """
    if name not in MANOEUVRES:
        raise ManoeuvreError(f"unknown manoeuvre '{name}'; expected one of {', '.join(MANOEUVRES)}")
    unknown = set(settings) - set(DEFAULTS)
    if unknown:
        raise ManoeuvreError(f"unknown manoeuvre setting(s) {', '.join(sorted(unknown))}; "
                             f"expected some of {', '.join(DEFAULTS)}")
    s = {k: v[0] for k, v in DEFAULTS.items()}
    s.update(settings)
    if name == 'paper':
        return paper(s['low'], s['high'], s['t_on'], s['t_off'])
    if name == 'tip_in':
        return tip_in(s['t_on'], s['low'], s['high'])
    if name == 'tip_out':
        return tip_out(s['t_on'], s['high'], s['low'])
    if name == 'tip_in_out':
        return tip_in_out(s['t_on'], s['t_off'], s['low'], s['high'])
    if name == 'ramp':
        return ramp(s['t_on'], s['low'], s['high'], s['ramp_rate'])
    if name == 'chirp':
        return chirp(s['f0'], s['f1'], s['amplitude'], s['offset'], s['t_on'], s['sweep_time'])
    if name == 'random':
        return band_limited_random(s['f0'], s['f1'], s['amplitude'], s['offset'], s['t_on'],
                                   s['sweep_time'], s['seed'])
    if not s['csv_path']:
        raise ManoeuvreError("manoeuvre 'csv' needs csv_path, a time_s,torque_nm file")
    return from_csv(s['csv_path'])
