"""Ride comfort of the longitudinal (x) acceleration of a seated person, ISO 2631-1:1997.

The frequency weighting is Wd (x and y axes, seated), built from the
standard's Annex A definition (the same parameters ISO 8041 tabulates):

* band limiting: 2nd-order Butterworth high-pass at f1 = 0.4 Hz and
  low-pass at f2 = 100 Hz (Q1 = Q2 = 1/√2);
* acceleration-velocity transition: (1 + s/ω3) / (1 + s/(Q4·ω4) + s²/ω4²)
  with f3 = f4 = 2 Hz, Q4 = 0.63;
* no upward step (f5 = f6 = ∞), gain K = 1.

:func:`wd_response` evaluates that analog definition. :func:`wd_sos` turns it
into a causal digital filter (second-order sections) for a sample rate fs:

* fs >= 1 kHz: bilinear transform of each stage, prewarped at the stage's
  own corner (f1, f2, f3). Accurate there (< 0.3 dB up to 100 Hz at 1 kHz).
* fs < 1 kHz: the bilinear transform puts one zero at Nyquist per excess
  pole (three for Wd), which costs -1.2 dB at 20 Hz and -7.7 dB at 40 Hz
  when fs = 100 Hz, the simulator's default rate, right where the clutch
  mode lives. So the poles are mapped exactly (z = e^{pT}, the low-pass
  only when f2 < fs/2), the double zero at DC is kept exactly at z = 1, and
  the rest of the numerator is the minimum-phase factor of a least-squares
  fit to the analog |Wd|². Magnitude within 0.3 dB of the definition from
  0.1 Hz to 0.45·fs for 10 Hz <= fs < 1 kHz; phase within a sample's delay.

Metrics (all from the weighted acceleration a_w(t) unless stated; SI units):

``a_w``          weighted r.m.s., m/s² (ISO 2631-1 eq. 1)
``mtvv``         maximum transient vibration value: the largest running r.m.s.
                 with linear (rectangular) integration over τ = 1 s (eq. 2-3), m/s²
``vdv``          vibration dose value (∫ a_w⁴ dt)^¼, m/s^1.75 (eq. 5)
``crest_factor`` max |a_w| / a_w (section 6.2.1), dimensionless
``peak_jerk``    max |da/dt| of the *unweighted* acceleration, m/s³
``rms_jerk``     r.m.s. of da/dt, m/s³

The jerk is the backward difference (a_k − a_{k−1})·fs: the exact slope of
the linear interpolation between samples, causal, so streaming and offline
agree; it is a sample-rate-dependent quantity for broadband signals (a
difference amplifies as 2·sin(πf/fs)·fs), so compare jerk at one rate.

The running r.m.s. before τ has elapsed counts the time before the record as
zero acceleration (an instrument switched on at t = 0). The filter starts in
steady state for the first sample (as if the acceleration had held that
value forever), so a truck already accelerating when the record starts does
not ring the 0.4 Hz high-pass.

Shift comfort (:func:`shift_metrics`): per gear shift and per launch of a
recorded drive, the shift time, the torque interruption (time and depth),
peak jerk, VDV over the shift, engine flare, the driveline clunk and the
clutch energy dissipated; see that function for the definitions.

:class:`ComfortMeter` does all of this block by block, carrying the filter
state, the last τ of squared values and the last sample between blocks:
its results equal those of whole-array processing (``scipy.signal.sosfilt``)
to rounding. :func:`metrics` is the offline entry point for sampled
(possibly non-uniformly stamped) records.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from .errors import TruckDrivetrainError

__all__ = ['WD', 'Weighting', 'ComfortError', 'wd_response', 'wd_sos', 'ComfortMeter',
           'metrics', 'resample_uniform', 'METRIC_KEYS', 'BILINEAR_MIN_RATE', 'MIN_RATE',
           'SHIFT_KEYS', 'shift_metrics', 'shift_table_text', 'write_shift_table']

#: Keys of the dict :func:`metrics` and :meth:`ComfortMeter.metrics` return (SI values).
METRIC_KEYS = ('a_w', 'vdv', 'mtvv', 'crest_factor', 'peak_jerk', 'rms_jerk')
#: From this sample rate (Hz) up, the filter is the prewarped bilinear transform.
BILINEAR_MIN_RATE = 1000.0
#: Lowest sample rate (Hz) the weighting is designed for (Nyquist above the 2 Hz transition).
MIN_RATE = 10.0


class ComfortError(TruckDrivetrainError, ValueError):
    """A signal or setting the comfort metrics cannot use; the message says why."""


@dataclass(frozen=True)
class Weighting:
    """One frequency weighting of ISO 2631-1 Annex A / ISO 8041 (frequencies in Hz).

    ``math.inf`` for f3..f6 switches that stage off.
    """

    name: str
    f1: float                 #: high-pass corner, Hz
    f2: float                 #: low-pass corner, Hz
    f3: float                 #: a-v transition zero, Hz
    f4: float                 #: a-v transition pole, Hz
    Q4: float                 #: a-v transition quality factor
    f5: float = math.inf      #: upward step zero, Hz
    Q5: float = 1.0
    f6: float = math.inf      #: upward step pole, Hz
    Q6: float = 1.0
    K: float = 1.0            #: gain
    Q1: float = 1.0 / math.sqrt(2.0)
    Q2: float = 1.0 / math.sqrt(2.0)

    def stages(self):
        """The analog stages as (numerator, denominator, corner Hz) in descending powers of s."""
        w1, w2 = 2 * math.pi * self.f1, 2 * math.pi * self.f2
        out = [([1.0, 0.0, 0.0], [1.0, w1 / self.Q1, w1 * w1], self.f1),
               ([w2 * w2], [1.0, w2 / self.Q2, w2 * w2], self.f2)]
        if math.isfinite(self.f4):
            w4 = 2 * math.pi * self.f4
            num = [1.0 / (2 * math.pi * self.f3), 1.0] if math.isfinite(self.f3) else [1.0]
            out.append((num, [1.0 / w4 ** 2, 1.0 / (self.Q4 * w4), 1.0], self.f4))
        if math.isfinite(self.f6):
            w5, w6 = 2 * math.pi * self.f5, 2 * math.pi * self.f6
            num = [1.0 / w5 ** 2, 1.0 / (self.Q5 * w5), 1.0]
            out.append(([c * (w5 / w6) ** 2 for c in num], [1.0 / w6 ** 2, 1.0 / (self.Q6 * w6), 1.0],
                        self.f6))
        return out


#: Wd: ISO 2631-1:1997 Annex A (Table A.1), x/y axes seated; the same values in ISO 8041:2005.
WD = Weighting('Wd', f1=0.4, f2=100.0, f3=2.0, f4=2.0, Q4=0.63)


def wd_response(f, weighting: Weighting = WD) -> np.ndarray:
    """The analog weighting H(j2πf), complex, dimensionless (f in Hz, array-like)."""
    s = 2j * np.pi * np.asarray(f, dtype=float)
    h = np.full(s.shape, weighting.K, dtype=complex)
    for num, den, _ in weighting.stages():
        h = h * np.polyval(num, s) / np.polyval(den, s)
    return h


def _check_rate(fs: float) -> float:
    if isinstance(fs, bool) or not isinstance(fs, (int, float, np.floating, np.integer)) \
            or not math.isfinite(fs) or fs < MIN_RATE:
        raise ComfortError(f'sample rate {fs!r} Hz is too low for the Wd weighting; expected a '
                           f'finite rate >= {MIN_RATE:g} Hz (Nyquist above the 2 Hz transition)')
    return float(fs)


def _bilinear_sos(weighting: Weighting, fs: float) -> np.ndarray:
    sections = []
    for num, den, corner in weighting.stages():
        if corner >= 0.5 * fs:
            continue  # a stage above Nyquist cannot be sampled; it is ~1 below it (low-pass)
        wc = 2 * math.pi * corner
        # Prewarp: s = K (z-1)/(z+1) with K chosen so the stage is exact at its corner.
        k = wc / math.tan(wc / (2 * fs))
        b, a = scipy.signal.bilinear(num, den, fs=k / 2)
        sections.append(scipy.signal.tf2sos(b, a))
    sos = np.vstack(sections)
    sos[0, :3] *= weighting.K
    return sos


def _fitted_sos(weighting: Weighting, fs: float) -> np.ndarray:
    T = 1.0 / fs
    stages = [st for st in weighting.stages() if st[2] < 0.5 * fs]
    poles = np.concatenate([np.roots(den) for _, den, _ in stages])
    a = np.real(np.poly(np.exp(poles * T)))
    extra = 2  # two more zeros than poles (poles at z = 0): freedom for the fit near Nyquist
    n_c = len(a) - 1 - 2 + extra
    a = np.concatenate([a, np.zeros(extra)])
    f = np.geomspace(weighting.f1 / 40.0, 0.5 * fs, 2000)
    w = 2 * np.pi * f * T
    zinv = np.exp(-1j * w)
    # Target for |C(e^jw)|² once the exact double zero at DC is divided out.
    target = (np.abs(wd_response(f, weighting)) ** 2 * np.abs(np.polyval(a[::-1], zinv)) ** 2
              / np.abs(1.0 - zinv) ** 4)
    basis = np.stack([np.ones_like(w)] + [2 * np.cos(k * w) for k in range(1, n_c + 1)], axis=1)
    # Relative least squares: every decade counts as much as the next.
    c, *_ = np.linalg.lstsq(basis / target[:, None], np.ones_like(w), rcond=None)
    dense = np.linspace(0.0, np.pi, 4001)
    r_dense = np.stack([np.ones_like(dense)] + [2 * np.cos(k * dense) for k in range(1, n_c + 1)],
                       axis=1) @ c
    if not np.all(r_dense > 0):  # pragma: no cover - holds for every rate in [MIN_RATE, 1 kHz)
        raise ComfortError(f'the Wd design at {fs:g} Hz failed (fitted |H|² not positive); '
                           f'use a rate of at least {BILINEAR_MIN_RATE:g} Hz')
    # Spectral factorisation: the zeros of the symmetric polynomial inside the unit circle.
    roots = np.roots(np.concatenate([c[:0:-1], c]))
    C = np.real(np.poly(roots[np.abs(roots) < 1.0]))
    w_ref = np.pi / 3
    gain = math.sqrt(float(np.array([1.0] + [2 * math.cos(k * w_ref) for k in range(1, n_c + 1)]) @ c)
                     / abs(np.polyval(C[::-1], np.exp(-1j * w_ref))) ** 2)
    # Built from zeros and poles, so the double zero at DC stays exactly at z = 1.
    zeros = np.concatenate([[1.0, 1.0], roots[np.abs(roots) < 1.0]])
    poles_z = np.concatenate([np.exp(poles * T), np.zeros(extra)])
    return scipy.signal.zpk2sos(zeros, poles_z, gain)


def wd_sos(fs: float, weighting: Weighting = WD) -> np.ndarray:
    """The weighting as a causal digital filter at ``fs`` Hz, second-order sections.

    See the module docstring for the two designs (prewarped bilinear from
    1 kHz up, exact poles with a fitted minimum-phase numerator below).

    Returns
    -------
    sos : ndarray (n_sections, 6)
        For ``scipy.signal.sosfilt``; input and output in the same unit (m/s²).
    """
    fs = _check_rate(fs)
    if fs >= BILINEAR_MIN_RATE:
        return _bilinear_sos(weighting, fs)
    return _fitted_sos(weighting, fs)


class ComfortMeter:
    """Streaming ISO 2631-1 metrics of a uniformly sampled acceleration, block by block.

    Parameters
    ----------
    fs : float
        Sample rate, Hz (>= 10).
    tau : float
        Running r.m.s. integration time for the MTVV, s (ISO 2631-1 recommends 1 s).
    weighting : Weighting
        Wd by default.

    Examples
    --------
    >>> import numpy as np
    >>> m = ComfortMeter(100.0)
    >>> t = np.arange(2000) / 100.0
    >>> for block in np.split(0.1 * np.sin(2 * np.pi * 1.0 * t), 20):
    ...     _ = m.update(block)
    >>> round(m.metrics()['a_w'], 3)   # 0.1 · Wd(1 Hz) / √2 = 0.0715, less the start-up
    0.071
    """

    def __init__(self, fs: float, tau: float = 1.0, weighting: Weighting = WD):
        self.fs = _check_rate(fs)
        if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
            raise ComfortError(f'running r.m.s. time tau = {tau!r} s; expected a positive number')
        self.tau = float(tau)
        self.weighting = weighting
        self.sos = wd_sos(self.fs, weighting)
        self._zi_unit = scipy.signal.sosfilt_zi(self.sos)
        self.n_window = max(1, int(round(self.tau * self.fs)))
        self.reset()

    def reset(self):
        """Forget everything: the next sample starts a new record."""
        self._zi = None
        self._tail = np.zeros(self.n_window)   # last n_window values of a_w², oldest first
        self._last = None                      # last unweighted sample (for the jerk)
        self.reset_metrics()

    def reset_metrics(self):
        """Start accumulating afresh, keeping the filter and running-r.m.s. history."""
        self.n = 0
        self.n_jerk = 0
        self._sum2 = 0.0
        self._sum4 = 0.0
        self._peak = 0.0
        self._mtvv = 0.0
        self._jerk_sum2 = 0.0
        self._jerk_peak = 0.0
        self.running_rms = 0.0

    def update(self, a, accumulate: bool = True) -> np.ndarray:
        """Feed the next samples of the unweighted acceleration (m/s²); returns a_w for them.

        With ``accumulate=False`` the samples advance the filter, the running
        r.m.s. window and the jerk's previous sample but do not count in the
        metrics (a settling time, or samples outside an evaluation window).
        """
        a = np.asarray(a, dtype=float).ravel()
        if a.size == 0:
            return a
        if not np.all(np.isfinite(a)):
            k = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ComfortError(f'acceleration sample {k} of this block is {a[k]}; expected finite m/s²')
        if self._zi is None:
            self._zi = self._zi_unit * a[0]
        aw, self._zi = scipy.signal.sosfilt(self.sos, a, zi=self._zi)
        sq = aw * aw
        # Running r.m.s. over the last n_window samples, via cumulative sums local to
        # this block (so rounding does not grow with the length of the record).
        nw = self.n_window
        buf = np.concatenate([self._tail, sq])
        csum = np.concatenate([[0.0], np.cumsum(buf)])
        window_sums = csum[nw + 1:] - csum[1:len(sq) + 1]
        self._tail = buf[-nw:]
        running = np.sqrt(np.maximum(window_sums, 0.0) / nw)
        prev = a[0] if self._last is None else self._last
        jerk = np.diff(np.concatenate([[prev], a])) * self.fs
        has_prev = self._last is not None
        self._last = float(a[-1])
        self.running_rms = float(running[-1])
        if accumulate:
            self.n += len(a)
            self._sum2 += float(np.sum(sq))
            self._sum4 += float(np.sum(sq * sq))
            self._peak = max(self._peak, float(np.max(np.abs(aw))))
            self._mtvv = max(self._mtvv, float(np.max(running)))
            j = jerk if has_prev else jerk[1:]
            if j.size:
                self.n_jerk += len(j)
                self._jerk_sum2 += float(np.sum(j * j))
                self._jerk_peak = max(self._jerk_peak, float(np.max(np.abs(j))))
        return aw

    def metrics(self) -> dict:
        """The metrics of the samples accumulated so far (keys: :data:`METRIC_KEYS`, SI).

        Also ``duration_s`` (accumulated time, s) and ``sample_rate_hz``.
        Zero before any sample; crest factor 0 while a_w is 0.
        """
        dt = 1.0 / self.fs
        a_w = math.sqrt(self._sum2 / self.n) if self.n else 0.0
        return {
            'a_w': a_w,
            'vdv': (self._sum4 * dt) ** 0.25,
            'mtvv': self._mtvv,
            'crest_factor': self._peak / a_w if a_w > 0 else 0.0,
            'peak_jerk': self._jerk_peak,
            'rms_jerk': math.sqrt(self._jerk_sum2 / self.n_jerk) if self.n_jerk else 0.0,
            'duration_s': self.n * dt,
            'sample_rate_hz': self.fs,
        }


def resample_uniform(t, a, fs: float | None = None):
    """Put a stamped signal on a uniform grid (for the IIR weighting).

    Stamps must not decrease; repeated stamps keep the last sample (the
    latest message for that instant). Without ``fs`` the rate is 1/median
    interval (to 9 significant figures). If every interval is within 1e-6 of 1/fs the samples are used
    as they are; otherwise they are linearly interpolated onto
    ``t[0] + k/fs``, which fills gaps with straight lines and attenuates
    content near Nyquist by up to sinc²(f/fs) (-0.9 dB at fs/4): record at a
    steady rate where it matters.

    Returns
    -------
    t_u : ndarray, s
    a_u : ndarray, the signal's unit
    fs : float, Hz
    """
    t = np.asarray(t, dtype=float).ravel()
    a = np.asarray(a, dtype=float).ravel()
    if t.size != a.size:
        raise ComfortError(f'{t.size} time stamps for {a.size} samples; expected one stamp per sample')
    if t.size < 2:
        raise ComfortError(f'{t.size} sample(s); expected at least 2 to find a sample rate')
    bad = np.flatnonzero(~np.isfinite(t) | ~np.isfinite(a))
    if bad.size:
        k = int(bad[0])
        raise ComfortError(f'sample {k} is not finite (t = {t[k]} s, a = {a[k]}); expected finite values')
    dt = np.diff(t)
    dec = np.flatnonzero(dt < 0)
    if dec.size:
        k = int(dec[0])
        raise ComfortError(f'time stamps decrease at sample {k + 1} ({t[k]!r} s then {t[k + 1]!r} s); '
                           'expected non-decreasing stamps')
    keep = np.concatenate([dt > 0, [True]])  # of repeated stamps, the last
    t, a = t[keep], a[keep]
    if t.size < 2:
        raise ComfortError('all samples share one time stamp; expected a record that spans time')
    dt = np.diff(t)
    if fs is None:
        fs = 1.0 / float(np.median(dt))
        # Stamps in float seconds make 100 Hz come out as 100.000000000002: keep 9 digits.
        fs = float(f'{fs:.9g}')
    elif not (math.isfinite(fs) and fs > 0):
        raise ComfortError(f'sample rate {fs!r} Hz; expected a positive number')
    if np.all(np.abs(dt * fs - 1.0) < 1e-6):
        return t, a, float(fs)
    n = int(math.floor((t[-1] - t[0]) * fs + 1e-9)) + 1
    t_u = t[0] + np.arange(n) / fs
    return t_u, np.interp(t_u, t, a), float(fs)


def metrics(t, a, *, window: tuple[float, float] | None = None, fs: float | None = None,
            tau: float = 1.0, weighting: Weighting = WD) -> dict:
    """ISO 2631-1 comfort metrics of a longitudinal acceleration record.

    Parameters
    ----------
    t : array_like
        Time stamps, s (non-decreasing; non-uniform stamps are resampled, see
        :func:`resample_uniform`).
    a : array_like
        Unweighted acceleration, m/s².
    window : (float, float), optional
        Evaluate over ``start <= t < stop`` (s) only. The filter still runs
        from the first sample, so the window sees the settled weighting.
    fs : float, optional
        Resample to this rate, Hz (default: the record's own rate).
    tau : float
        Running r.m.s. time for the MTVV, s.
    weighting : Weighting
        Wd by default.

    Returns
    -------
    dict
        ``a_w`` m/s², ``vdv`` m/s^1.75, ``mtvv`` m/s², ``crest_factor`` (-),
        ``peak_jerk`` m/s³, ``rms_jerk`` m/s³, ``duration_s`` s,
        ``sample_rate_hz`` Hz.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(0, 60, 1e-3)
    >>> m = metrics(t, np.sin(2 * np.pi * 4 * t), window=(20, 60))
    >>> round(float(m['a_w'] / (abs(wd_response(4.0)) / np.sqrt(2))), 3)
    1.0
    """
    t_u, a_u, rate = resample_uniform(t, a, fs)
    meter = ComfortMeter(rate, tau=tau, weighting=weighting)
    if window is None:
        meter.update(a_u)
        return meter.metrics()
    start, stop = (float(w) for w in window)
    if not stop > start:
        raise ComfortError(f'window ({start}, {stop}) s is empty; expected start < stop')
    i0 = int(np.searchsorted(t_u, start - 0.5 / rate))
    i1 = int(np.searchsorted(t_u, stop - 0.5 / rate))
    if i1 <= i0:
        raise ComfortError(f'window ({start}, {stop}) s holds no sample of the record '
                           f'({t_u[0]:.6g} to {t_u[-1]:.6g} s)')
    if i0:
        meter.update(a_u[:i0], accumulate=False)
    meter.update(a_u[i0:i1])
    return meter.metrics()


# ---------------------------------------------------------------------------- shift comfort
#: Keys of each row :func:`shift_metrics` returns (SI; NaN where a metric does not apply).
SHIFT_KEYS = ('kind', 'from_gear', 'to_gear', 't_start', 't_engaged', 't_end', 'complete',
              'shift_time_s', 'torque_before_nm', 'torque_min_nm', 'interruption_s', 'interruption_depth',
              'peak_jerk', 'vdv', 'engine_flare_rad_s', 'clunk_count', 'clunk_speed_rad_s',
              'clutch_energy_j')


def _column(name, x, n, allow_none=True):
    if x is None:
        if allow_none:
            return None
        raise ComfortError(f'{name} is missing; expected an array of {n} samples')
    a = np.asarray(x, dtype=float).ravel()
    if a.size != n:
        raise ComfortError(f'{name} has {a.size} samples for {n} time stamps; expected one per stamp')
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ComfortError(f'{name}: sample {int(bad[0])} is {a[bad[0]]}; expected finite values')
    return a


def _held_integral(t, p, i0, i1):
    """∫ p dt over samples i0 … i1−1, each held until the next stamp (the plant's zero-order hold)."""
    if i1 <= i0:
        return 0.0
    dt = np.diff(t[i0:i1 + 1]) if i1 < t.size else np.diff(np.append(t[i0:i1], t[i1 - 1]))
    return float(np.sum(p[i0:i0 + dt.size] * dt))


def _crossings(t, y, thr, i0, i1, i_rise):
    """Interpolated time of the first fall below ``thr`` in samples i0 … i1−1 and of the first
    rise back to it from sample ``i_rise`` on (the new gear in: later dips are the shuffle's).
    None without a fall; the rise NaN if the torque is not back by i1."""
    below = np.flatnonzero(y[i0:i1] < thr)
    if below.size == 0:
        return None
    a = i0 + int(below[0])

    def cross(j, k):   # between samples j and k, y crosses thr
        if y[k] == y[j]:
            return t[k]
        return t[j] + (thr - y[j]) / (y[k] - y[j]) * (t[k] - t[j])
    t_down = cross(a - 1, a) if a > i0 else t[a]
    start = max(a, i_rise)
    back = np.flatnonzero(y[start:i1] >= thr)
    if back.size == 0:
        return t_down, math.nan
    b = start + int(back[0])
    return t_down, (cross(b - 1, b) if b > a else t[b])


def _estimated_ratios(gear, w_e, w_w, slip, min_speed):
    out = {}
    locked = np.ones(gear.size, bool) if slip is None else np.abs(slip) < 0.5
    for g in np.unique(gear[gear > 0]):
        m = (gear == g) & locked & (np.abs(w_w) > min_speed)
        if m.any():
            out[int(g)] = float(np.median(w_e[m] / w_w[m]))
    return out


def shift_metrics(t, gear, engine_speed, wheel_speed, acceleration, *, requested=None, clutch_slip=None,
                  clutch_torque=None, drive_torque=None, play_open=None, play_speed=None, ratios=None,
                  pre_s: float = 0.5, post_s: float = 2.0, slip_tol: float = 0.5,
                  interruption_level: float = 0.5, rest_speed: float = 0.1,
                  min_torque: float = 10.0) -> list[dict]:
    """Per-shift and per-launch comfort of a recorded drive: one dict per event (keys :data:`SHIFT_KEYS`).

    Parameters
    ----------
    t : array_like
        Time stamps, s, strictly increasing and uniform enough for the Wd filter (VDV).
    gear : array_like
        The gear engaged (``drivetrain/gearbox`` joint ``gear``; 0 while in neutral or changing).
    engine_speed, wheel_speed : array_like
        rad/s.
    acceleration : array_like
        The vehicle's longitudinal acceleration, m/s².
    requested : array_like, optional
        The gear requested (joint ``requested``); a shift starts where it changes (g -> 0 -> g',
        an AMT's range change via neutral, is one shift g -> g' from the request of 0). Without
        it a shift starts where the engaged gear drops to 0.
    clutch_slip : array_like, optional
        Clutch slip q1' − q2', rad/s (``drivetrain/clutch`` velocity). Needed for launches (a
        launch is found from the slip) and for a shift's end (the clutch locked again).
    clutch_torque : array_like, optional
        Torque the clutch transmits, N·m (its effort): the clutch energy is ∫|T·slip| dt; it is
        also the torque whose interruption is measured unless ``drive_torque`` is given.
    drive_torque : array_like, optional
        The torque whose interruption is measured (e.g. ``engine/torque_applied``), N·m.
    play_open : array_like, optional
        1 while the driveline's play is open (``drivetrain/backlash`` joint ``play_open``).
    play_speed : array_like, optional
        The play's twist rate θ', rad/s (``drivetrain/backlash`` joint ``half_shafts`` velocity):
        the clunk is |θ'| at the sample where the play closes.
    ratios : dict or sequence, optional
        ω_e/ω_w of each gear (gear → ratio, or gear 1's first); default: estimated from the
        record, the median of ω_e/ω_w while that gear is engaged with the clutch locked.
    pre_s : float
        Time before a shift's start that gives the torque before it, s.
    post_s : float
        Time after a shift's end that its jerk, VDV and clunk still count (the shuffle), s.
    slip_tol : float
        |slip| below which the clutch counts as locked, rad/s.
    interruption_level : float
        The interruption lasts while the torque is below this fraction of the torque before.
    rest_speed : float
        Wheel speed below which the truck is at rest, rad/s (the start of a launch).
    min_torque : float
        Torque before a shift below which it is a coasting shift (no interruption measured), N·m.

    Returns
    -------
    list of dict
        In time order. ``kind`` 'upshift', 'downshift' or 'launch'; ``from_gear`` (0 for a
        launch), ``to_gear``; ``t_start`` (the request, or the launch's first clutch torque), ``t_engaged``
        (the new gear in), ``t_end`` (engaged and the clutch locked), s; ``complete`` False if
        the record ends first (then the end metrics are NaN);
        ``shift_time_s`` = t_end − t_start;
        ``torque_before_nm`` the mean torque over ``pre_s`` before the start, ``torque_min_nm`` its
        least value from the start to ``post_s`` after the end; ``interruption_s`` the time from
        its interpolated fall below ``interruption_level``·torque_before to its first rise back
        once the new gear is in (later dips are the shuffle's; for linear ramps at 0.5: half of
        each ramp plus the gap; NaN if it is not back within ``post_s`` of the end),
        ``interruption_depth`` = 1 − torque_min/torque_before (1: no torque left, above 1: the
        torque reversed; NaN when the torque before is below ``min_torque``, a coasting shift, and
        for launches);
        ``peak_jerk`` max |Δa/Δt| (backward difference, m/s³) and ``vdv`` the Wd-weighted VDV
        (m/s^1.75, the filter run from the record's start) from the start to ``post_s`` after the
        end; ``engine_flare_rad_s`` the most the engine runs above both gears' synchronous speeds
        ω_w·ratio (a launch: above its speed at lock); ``clunk_count`` and ``clunk_speed_rad_s``
        the play closings in that span and the largest |θ'| at one (NaN without the backlash
        arrays); ``clutch_energy_j`` ∫|T·slip| dt from the start to the end (each sample held
        to the next stamp), J (NaN without clutch arrays).

    Raises
    ------
    ComfortError
        Arrays of unequal length, non-finite samples, time that does not increase.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(0, 6, 0.01)
    >>> gear = np.where(t < 2.3, 2, np.where(t < 2.8, 0, 3))
    >>> req = np.where(t < 2.0, 2, 3)
    >>> w_w = np.full(t.size, 10.0)
    >>> rows = shift_metrics(t, gear, w_w * np.where(t < 2.8, 10.0, 8.0), w_w, np.zeros(t.size),
    ...                      requested=req)
    >>> rows[0]['kind'], rows[0]['from_gear'], rows[0]['to_gear'], round(rows[0]['shift_time_s'], 2)
    ('upshift', 2, 3, 0.8)
    """
    t = np.asarray(t, dtype=float).ravel()
    n = t.size
    if n < 2:
        raise ComfortError(f'{n} sample(s); expected at least 2 for shift metrics')
    t = _column('t', t, n, False)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ComfortError(f't does not increase at sample {k + 1} ({t[k]!r} s then {t[k + 1]!r} s); '
                           'expected strictly increasing time stamps')
    gear = np.rint(_column('gear', gear, n, False)).astype(int)
    w_e = _column('engine_speed', engine_speed, n, False)
    w_w = _column('wheel_speed', wheel_speed, n, False)
    a = _column('acceleration', acceleration, n, False)
    req = None if requested is None else np.rint(_column('requested', requested, n)).astype(int)
    slip = _column('clutch_slip', clutch_slip, n)
    tc = _column('clutch_torque', clutch_torque, n)
    torque = _column('drive_torque', drive_torque, n)
    if torque is None:
        torque = tc
    popen = _column('play_open', play_open, n)
    pspeed = _column('play_speed', play_speed, n)
    if (popen is None) != (pspeed is None):
        raise ComfortError('play_open and play_speed come together (the backlash topic); expected both '
                           'or neither')
    for name, v in (('pre_s', pre_s), ('post_s', post_s), ('slip_tol', slip_tol),
                    ('rest_speed', rest_speed), ('min_torque', min_torque)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ComfortError(f'{name} = {v!r}; expected a finite number >= 0')
    if not (isinstance(interruption_level, (int, float)) and 0 < interruption_level < 1):
        raise ComfortError(f'interruption_level = {interruption_level!r}; expected within (0, 1)')
    if ratios is None:
        ratio = _estimated_ratios(gear, w_e, w_w, slip, 1.0)
    elif isinstance(ratios, dict):
        ratio = {int(k): float(v) for k, v in ratios.items()}
    else:
        ratio = {g: float(r) for g, r in enumerate(ratios, 1)}
    locked = None if slip is None else np.abs(slip) < slip_tol

    events = []   # (kind, from, to, i_start, i_engaged or None)
    # Shifts: the request changes from one forward gear to another (or, without requests, the gear
    # engaged goes g -> 0 -> g').
    if req is not None:
        ch = np.flatnonzero(np.diff(req) != 0) + 1
        for c, i in enumerate(ch):
            g0, g1 = int(req[i - 1]), int(req[i])
            if g0 > 0 and g1 == 0 and c + 1 < len(ch) and req[ch[c + 1]] > 0:
                g1 = int(req[ch[c + 1]])   # via neutral (an AMT's range change): g0 -> 0 -> g1, one shift
            if g0 > 0 and g1 > 0 and gear[i - 1] == g0:
                later = np.flatnonzero(gear[i:] == g1)
                events.append(('upshift' if g1 > g0 else 'downshift', g0, g1, int(i),
                               int(i + later[0]) if later.size else None))
    else:
        k = 1
        while k < n:
            if gear[k] == 0 and gear[k - 1] > 0:
                back = np.flatnonzero(gear[k:] > 0)
                j = int(k + back[0]) if back.size else None
                g0, g1 = int(gear[k - 1]), (int(gear[j]) if j is not None else 0)
                if j is None or g1 != g0:
                    events.append(('upshift' if g1 > g0 or j is None else 'downshift', g0, g1, k, j))
                k = n if j is None else j
            k += 1
    # Launches: from rest, the clutch slipping with a gear in, until it locks. The start: the
    # first clutch torque at rest (with clutch_torque), else the wheels' first turn while it slips.
    if slip is not None:
        k = 1
        while k < n:
            if tc is not None:
                starts = abs(w_w[k]) < rest_speed and abs(tc[k]) > 1.0 and abs(tc[k - 1]) <= 1.0
            else:
                starts = abs(w_w[k - 1]) < rest_speed <= abs(w_w[k])
            if starts and gear[k] > 0 and not locked[k]:
                lock = np.flatnonzero(locked[k:] & (np.abs(w_w[k:]) >= rest_speed))
                j = int(k + lock[0]) if lock.size else None
                events.append(('launch', 0, int(gear[k]), k, j))
                k = n if j is None else j
            k += 1
    events.sort(key=lambda e: e[3])

    rows = []
    dtj = np.diff(a) / np.diff(t)
    for kind, g0, g1, i0, ie in events:
        if ie is None:
            i_end = None
        elif locked is None or kind == 'launch':
            i_end = ie
        else:
            after = np.flatnonzero(locked[ie:])
            i_end = int(ie + after[0]) if after.size else None
        complete = i_end is not None
        row = dict.fromkeys(SHIFT_KEYS, math.nan)
        row.update(kind=kind, from_gear=g0, to_gear=g1, t_start=float(t[i0]),
                   t_engaged=float(t[ie]) if ie is not None else math.nan, complete=complete,
                   clunk_count=0 if popen is not None else math.nan)
        if not complete:
            row['t_end'] = math.nan
            rows.append(row)
            continue
        row['t_end'] = float(t[i_end])
        row['shift_time_s'] = float(t[i_end] - t[i0])
        j_post = int(np.searchsorted(t, t[i_end] + post_s, side='right'))
        j_pre = int(np.searchsorted(t, t[i0] - pre_s, side='left'))
        # jerk: the backward differences of samples i0+1 … j_post−1
        if j_post - 1 > i0:
            row['peak_jerk'] = float(np.max(np.abs(dtj[i0:j_post - 1])))
        try:
            row['vdv'] = metrics(t, a, window=(float(t[i0]), float(t[j_post - 1]) + 1e-9))['vdv']
        except ComfortError:
            row['vdv'] = math.nan   # a record too coarse or too short for Wd
        if kind == 'launch':
            row['engine_flare_rad_s'] = float(max(0.0, np.max(w_e[i0:i_end + 1]) - w_e[i_end]))
        elif g0 in ratio and g1 in ratio:
            sync = np.maximum(w_w * ratio[g0], w_w * ratio[g1])
            row['engine_flare_rad_s'] = float(max(0.0, np.max(w_e[i0:i_end + 1] - sync[i0:i_end + 1])))
        if torque is not None and kind != 'launch':
            before = float(np.mean(torque[j_pre:i0])) if i0 > j_pre else float(torque[i0])
            row['torque_before_nm'] = before
            row['torque_min_nm'] = float(np.min(torque[i0:j_post]))
            if before > min_torque:
                row['interruption_depth'] = 1.0 - row['torque_min_nm'] / before
                cr = _crossings(t, torque, interruption_level * before, i0, j_post, ie)
                row['interruption_s'] = 0.0 if cr is None else float(cr[1] - cr[0])
        if popen is not None:
            closes = np.flatnonzero((popen[i0:j_post - 1] > 0.5) & (popen[i0 + 1:j_post] <= 0.5)) + i0 + 1
            row['clunk_count'] = int(closes.size)
            row['clunk_speed_rad_s'] = float(np.max(np.abs(pspeed[closes]))) if closes.size else 0.0
        if tc is not None and slip is not None:
            row['clutch_energy_j'] = _held_integral(t, np.abs(tc * slip), i0, i_end)
        rows.append(row)
    return rows


def shift_table_text(rows) -> str:
    """A fixed-width text table of :func:`shift_metrics` rows (times s, torque N·m, J), for a report.

    Parameters
    ----------
    rows : list of dict
        What :func:`shift_metrics` returned.
    """
    cols = [('kind', 'kind', '{}'), ('from_gear', 'from', '{}'), ('to_gear', 'to', '{}'),
            ('t_start', 't s', '{:.2f}'), ('shift_time_s', 'shift s', '{:.3f}'),
            ('interruption_s', 'gap s', '{:.3f}'), ('interruption_depth', 'depth', '{:.2f}'),
            ('peak_jerk', 'jerk m/s³', '{:.2f}'), ('vdv', 'VDV', '{:.4f}'),
            ('engine_flare_rad_s', 'flare rad/s', '{:.1f}'), ('clunk_count', 'clunks', '{}'),
            ('clutch_energy_j', 'clutch J', '{:.0f}')]

    def cell(v, fmt):
        if isinstance(v, float) and math.isnan(v):
            return '-'
        return fmt.format(v)
    table = [[h for _, h, _ in cols]] + [[cell(r[k], f) for k, _, f in cols] for r in rows]
    widths = [max(len(line[c]) for line in table) for c in range(len(cols))]
    return '\n'.join('  '.join(x.rjust(w) for x, w in zip(line, widths)) for line in table)


def write_shift_table(path, rows) -> None:
    """Write :func:`shift_metrics` rows as CSV (columns :data:`SHIFT_KEYS`, NaN as empty cells).

    Parameters
    ----------
    path : str or Path
        The file.
    rows : list of dict
        What :func:`shift_metrics` returned.
    """
    import csv
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(SHIFT_KEYS)
        for r in rows:
            w.writerow(['' if isinstance(r[k], float) and math.isnan(r[k]) else r[k] for k in SHIFT_KEYS])
