"""Spectral estimates between an input x(t) and an output y(t), with their errors.

Welch's method (scipy.signal underneath, so the numbers are scipy's): the
one-sided auto-spectral densities G_xx, G_yy, the cross-spectral density
G_xy = E[X* Y], the ordinary coherence γ² = |G_xy|² / (G_xx G_yy), and the
frequency response estimates H1 = G_xy / G_xx and H2 = G_yy / G_yx (Bendat &
Piersol, *Random Data*, ch. 9). Densities are in (unit of x)²/Hz when the
sample rate is in Hz; a cross-density in (unit of x)(unit of y)/Hz; H in
(unit of y)/(unit of x).

Errors (Bendat & Piersol, Table 9.1; valid while they are small, < 0.2):

=====================  =============================================
auto-spectrum G_xx     1/sqrt(n_d)
cross-spectrum |G_xy|  1/(|γ| sqrt(n_d))
coherence γ²           sqrt(2) (1 - γ²) / (|γ| sqrt(n_d))
gain |H|               sqrt(1 - γ²) / (|γ| sqrt(2 n_d))
phase of H, rad        sqrt(1 - γ²) / (|γ| sqrt(2 n_d))  (a standard deviation)
=====================  =============================================

n_d is the number of *independent* averages. Overlapped segments are not
independent; we use Welch's (1967) equivalent number for a Gaussian white
signal, ``n_d = K / (1 + 2 Σ_{j=1}^{K-1} (1 - j/K) ρ(j)²)`` with K segments and
ρ(j) the window's correlation at a shift of j segment steps (for Hann at 50 %
overlap ρ(1) = 1/6, so n_d ≈ K / 1.056). With one segment n_d = 1 and the
coherence is 1 by construction: it then says nothing.

The bias error is governed by the resolution Δf = fs / segment (the bin
spacing, "bias resolution"); a resonance whose half-power bandwidth 2ζf_n is
narrower than Δf is smeared and its peak under-estimated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.signal

from .errors import TruckDrivetrainError

__all__ = ['SpectrumError', 'SpectralEstimate', 'Peak', 'PAPER_SEGMENT', 'PAPER_OVERLAP',
           'DETRENDS', 'segment_count', 'effective_averages', 'welch_estimate', 'random_errors',
           'find_peaks', 'analytic_frf', 'mode_marks', 'frf_agreement']

#: The paper's analysis: its 4096 points at 0.01 s as one segment (0.0244 Hz bins).
PAPER_SEGMENT = 4096
PAPER_OVERLAP = 0.0
#: Detrending applied to each segment before its FFT (scipy.signal's names; 'none' = off).
DETRENDS = ('constant', 'linear', 'none')


class SpectrumError(TruckDrivetrainError, ValueError):
    """Settings or data a spectral estimate cannot use; the message says why."""


def _check_settings(n: int, fs: float, segment: int, overlap: float, window, detrend: str):
    if not (isinstance(fs, (int, float, np.floating)) and math.isfinite(fs) and fs > 0):
        raise SpectrumError(f'sample rate = {fs!r} Hz; expected a positive number')
    if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or segment < 8:
        raise SpectrumError(f'segment = {segment!r} samples; expected an integer >= 8')
    if not (isinstance(overlap, (int, float, np.floating)) and 0.0 <= overlap < 1.0):
        raise SpectrumError(f'overlap = {overlap!r}; expected a fraction in [0, 1)')
    if detrend not in DETRENDS:
        raise SpectrumError(f"detrend = {detrend!r}; expected one of {', '.join(DETRENDS)}")
    if n < segment:
        raise SpectrumError(
            f'the record has {n} samples ({n / fs:.4g} s at {fs:g} Hz), shorter than one segment '
            f'of {segment} samples ({segment / fs:.4g} s); record longer or use a segment <= {n}')
    try:
        w = scipy.signal.get_window(window, segment)
    except (ValueError, TypeError) as exc:
        raise SpectrumError(f'window = {window!r} is not a scipy.signal window ({exc})') from None
    if not np.all(np.isfinite(w)) or not np.any(w):
        raise SpectrumError(f'window = {window!r} gives no usable weights for {segment} samples')
    return w


def _noverlap(segment: int, overlap: float) -> int:
    # The segment step must stay >= 1 sample whatever fraction is asked for.
    return min(int(round(overlap * segment)), segment - 1)


def segment_count(n: int, segment: int, overlap: float) -> int:
    """Number K of Welch segments in n samples (scipy.signal's count: a trailing partial one is dropped).

    Parameters
    ----------
    n : int
        Samples in the record.
    segment : int
        Samples per segment.
    overlap : float
        Fraction of a segment shared with the next, in [0, 1).

    Returns
    -------
    int
    """
    nov = _noverlap(segment, overlap)
    if n < segment:
        return 0
    return (n - nov) // (segment - nov)


def effective_averages(n_segments: int, window, segment: int, overlap: float) -> float:
    """Welch's equivalent number of independent averages n_d for overlapped segments.

    Parameters
    ----------
    n_segments : int
        K, the number of segments averaged.
    window : str, tuple or array_like
        The window (a scipy.signal name, or its weights).
    segment : int
        Samples per segment.
    overlap : float
        Fraction of a segment shared with the next, in [0, 1).

    Returns
    -------
    float
        n_d (<= K); equal to K without overlap.

    Examples
    --------
    >>> round(effective_averages(100, 'hann', 1024, 0.5), 1)
    94.8
    """
    w = np.asarray(scipy.signal.get_window(window, segment) if not isinstance(window, np.ndarray)
                   else window, dtype=float)
    K = int(n_segments)
    if K <= 1:
        return float(max(K, 0))
    step = segment - _noverlap(segment, overlap)
    w2 = float(w @ w)
    total = 1.0
    for j in range(1, K):
        shift = j * step
        if shift >= segment:
            break
        rho = float(w[shift:] @ w[:segment - shift]) / w2
        total += 2.0 * (1.0 - j / K) * rho * rho
    return K / total


@dataclass(frozen=True)
class SpectralEstimate:
    """Welch estimates of an input/output pair, one value per frequency bin.

    Units follow the signals': with x in U_x, y in U_y and fs in Hz, ``Gxx`` is
    U_x²/Hz, ``Gyy`` U_y²/Hz, ``Gxy`` U_x·U_y/Hz, ``H1`` and ``H2`` U_y/U_x.
    """

    frequency_hz: np.ndarray   #: bin centres 0 .. fs/2, Hz
    Gxx: np.ndarray            #: one-sided input auto-spectral density
    Gyy: np.ndarray            #: one-sided output auto-spectral density
    Gxy: np.ndarray            #: one-sided cross-spectral density, complex, conj(X)·Y
    fs: float                  #: sample rate, Hz
    segment: int               #: samples per segment
    overlap: float             #: fraction of overlap between segments
    window: Any                #: the window (scipy.signal name or tuple)
    detrend: str               #: per-segment detrending
    n_samples: int             #: samples in the record
    averages: int              #: K, segments averaged
    effective_averages: float  #: n_d, independent averages (Welch's correction for overlap)
    noise_bandwidth_hz: float  #: the window's equivalent noise bandwidth, Hz

    @property
    def coherence(self) -> np.ndarray:
        """Ordinary coherence γ² = |G_xy|² / (G_xx G_yy), 0..1 (0 where a density is 0)."""
        den = self.Gxx * self.Gyy
        with np.errstate(divide='ignore', invalid='ignore'):
            g = np.abs(self.Gxy) ** 2 / den
        return np.where(den > 0, g, 0.0)

    @property
    def H1(self) -> np.ndarray:
        """H1 = G_xy / G_xx (unbiased by output noise), complex, U_y/U_x."""
        with np.errstate(divide='ignore', invalid='ignore'):
            return np.where(self.Gxx > 0, self.Gxy / np.where(self.Gxx > 0, self.Gxx, 1.0), np.nan)

    @property
    def H2(self) -> np.ndarray:
        """H2 = G_yy / G_yx = G_yy / conj(G_xy) (unbiased by input noise), complex, U_y/U_x."""
        gyx = np.conj(self.Gxy)
        with np.errstate(divide='ignore', invalid='ignore'):
            return np.where(gyx != 0, self.Gyy / np.where(gyx != 0, gyx, 1.0), np.nan)

    @property
    def resolution_hz(self) -> float:
        """Bias resolution Δf = fs / segment, Hz (the bin spacing)."""
        return self.fs / self.segment

    @property
    def duration_s(self) -> float:
        """Length of the record, s."""
        return self.n_samples / self.fs

    def errors(self) -> dict[str, np.ndarray]:
        """Normalised random errors per bin: see :func:`random_errors`."""
        return random_errors(self.coherence, self.effective_averages)


def welch_estimate(x, y, fs: float, segment: int = 1024, overlap: float = 0.5,
                   window='hann', detrend: str = 'constant') -> SpectralEstimate:
    """Auto-, cross-spectra, coherence and H1/H2 of input ``x`` and output ``y``.

    Parameters
    ----------
    x, y : array_like, 1-D, same length
        Input and output, sampled together at ``fs`` (units U_x, U_y).
    fs : float
        Sample rate, Hz.
    segment : int
        Samples per Welch segment; the bins are fs/segment apart.
    overlap : float
        Fraction of a segment shared with the next, in [0, 1).
    window : str or tuple
        A scipy.signal window ('hann', 'hamming', 'boxcar', ('tukey', 0.25), ...).
    detrend : {'constant', 'linear', 'none'}
        Removed from each segment before its FFT.

    Returns
    -------
    SpectralEstimate
        G_xx (U_x²/Hz) and G_yy (U_y²/Hz) exactly as ``scipy.signal.welch`` gives
        them, G_xy (U_x·U_y/Hz) exactly as ``scipy.signal.csd(x, y)``.

    Raises
    ------
    SpectrumError
        Bad settings, non-finite samples, or a record shorter than one segment.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.standard_normal(8192)
    >>> est = welch_estimate(x, 2.0 * x, fs=100.0, segment=512)
    >>> float(np.median(np.abs(est.H1)))
    2.0
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or y.ndim != 1 or x.shape != y.shape:
        raise SpectrumError(f'input and output must be 1-D arrays of the same length, got shapes '
                            f'{x.shape} and {y.shape}')
    for name, arr in (('input', x), ('output', y)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise SpectrumError(f'the {name} has {bad.size} non-finite samples (first at index '
                                f'{int(bad[0])}); expected finite numbers')
    w = _check_settings(x.size, fs, segment, overlap, window, detrend)
    kw = dict(fs=float(fs), window=window, nperseg=int(segment),
              noverlap=_noverlap(segment, overlap), detrend=False if detrend == 'none' else detrend,
              return_onesided=True, scaling='density')
    f, Gxx = scipy.signal.welch(x, **kw)
    _, Gyy = scipy.signal.welch(y, **kw)
    _, Gxy = scipy.signal.csd(x, y, **kw)
    K = segment_count(x.size, segment, overlap)
    enbw = float(fs) * float(w @ w) / float(w.sum()) ** 2
    return SpectralEstimate(f, Gxx, Gyy, Gxy, float(fs), int(segment), float(overlap), window,
                            detrend, int(x.size), K, effective_averages(K, w, segment, overlap), enbw)


def random_errors(coherence, n_d: float) -> dict[str, np.ndarray]:
    """Bendat & Piersol's normalised random errors from γ² and n_d averages.

    Parameters
    ----------
    coherence : array_like
        Ordinary coherence γ² per bin, 0..1.
    n_d : float
        Independent averages (:func:`effective_averages`).

    Returns
    -------
    dict of ndarray
        ``autospectrum`` (1/sqrt(n_d), the same in every bin), ``cross_spectrum``
        (of |G_xy|), ``coherence`` (of γ²), ``gain`` (of |H|), each a fraction of
        the estimate; ``phase_rad``, the standard deviation of the phase of H or
        G_xy in rad. Where γ² = 0 the coherence-dependent ones are inf.
    """
    g2 = np.clip(np.asarray(coherence, dtype=float), 0.0, 1.0)
    g = np.sqrt(g2)
    n_d = float(n_d)
    if not n_d > 0:
        raise SpectrumError(f'number of averages n_d = {n_d!r}; expected > 0')
    with np.errstate(divide='ignore', invalid='ignore'):
        cross = np.where(g > 0, 1.0 / (g * math.sqrt(n_d)), np.inf)
        coh = np.where(g > 0, math.sqrt(2.0) * (1.0 - g2) / (g * math.sqrt(n_d)), np.inf)
        gain = np.where(g > 0, np.sqrt(1.0 - g2) / (g * math.sqrt(2.0 * n_d)), np.inf)
    return {'autospectrum': np.full_like(g2, 1.0 / math.sqrt(n_d)), 'cross_spectrum': cross,
            'coherence': coh, 'gain': gain, 'phase_rad': gain.copy()}


@dataclass(frozen=True)
class Peak:
    """A local maximum of a spectrum."""

    frequency_hz: float   #: bin frequency, Hz
    value: float          #: the spectrum's value there (its own units)
    prominence_db: float  #: how far it stands above its surroundings, dB
    index: int            #: bin index


def find_peaks(frequency_hz, values, *, count: int | None = 5, min_prominence_db: float = 3.0,
               power: bool = True, fmin: float = 0.0, fmax: float = math.inf) -> list[Peak]:
    """The strongest local maxima of a spectrum, strongest first, never the 0 Hz bin.

    Prominence is measured on a decibel scale (10·log10 for a power quantity
    such as a density, 20·log10 for an amplitude such as |H|), since spectra
    span decades: ``min_prominence_db`` = 3 keeps a peak that stands a factor
    of 2 in power above the higher of its two bases.

    Parameters
    ----------
    frequency_hz : array_like
        Bin frequencies, Hz, increasing.
    values : array_like
        Non-negative spectrum values (magnitudes) at those bins.
    count : int or None
        How many peaks to return at most (None: all).
    min_prominence_db : float
        Smallest prominence kept, dB.
    power : bool
        True for power quantities (10·log10), False for amplitudes (20·log10).
    fmin, fmax : float
        Only peaks with fmin <= f <= fmax, Hz.

    Returns
    -------
    list of Peak
        Sorted by value, largest first. The 0 Hz bin is a neighbour, never a peak.
    """
    f = np.asarray(frequency_hz, dtype=float)
    v = np.abs(np.asarray(values, dtype=float))
    if f.shape != v.shape or f.ndim != 1:
        raise SpectrumError(f'frequencies and values must be 1-D of one length, got {f.shape} and {v.shape}')
    finite = np.isfinite(v)
    if not finite.any():
        return []
    top = np.max(v[finite])
    if top <= 0:
        return []
    # Zeros and non-finite bins become a floor far below the data, not -inf.
    floor = top * 1e-30
    v_db = (10.0 if power else 20.0) * np.log10(np.where(finite & (v > floor), v, floor))
    idx, props = scipy.signal.find_peaks(v_db, prominence=min_prominence_db)
    keep = (f[idx] > 0) & (f[idx] >= fmin) & (f[idx] <= fmax)
    idx, prom = idx[keep], props['prominences'][keep]
    order = np.argsort(-v[idx], kind='stable')
    if count is not None:
        order = order[:count]
    return [Peak(float(f[i]), float(v[i]), float(p), int(i)) for i, p in zip(idx[order], prom[order])]


def analytic_frf(model, frequency_hz, hold_period: float | None = None) -> np.ndarray:
    """The model's frequency response from M_e to the vehicle acceleration, (m/s²)/(N·m), complex.

    Parameters
    ----------
    model : DrivetrainModel
        Its linearisation is used (:meth:`~truck_drivetrain.model.DrivetrainModel.frf`).
    frequency_hz : array_like
        Frequencies, Hz.
    hold_period : float, optional
        None: the continuous-time FRF, the one to compare with H1 when the
        torque record is a smooth signal. T (s): the FRF of the sampled system
        when the torque is held constant over each record period T and the
        acceleration sampled at its start (zero-order hold, as the simulator
        applies a command until the next). It differs from the continuous one
        by about half a period of delay (36° at 20 Hz for T = 10 ms) and by
        aliasing near fs/2: compare H1 of a held torque with this one.

    Returns
    -------
    ndarray of complex
        H(f), (m/s²)/(N·m).
    """
    f = np.asarray(frequency_hz, dtype=float)
    if hold_period is None:
        return np.asarray(model.frf(f))
    T = float(hold_period)
    if not (math.isfinite(T) and T > 0):
        raise SpectrumError(f'hold period = {hold_period!r} s; expected a positive number')
    from .discretize import zoh
    Ad, bd = zoh(model.A, model.B[:, 0], T)   # the exact ZOH discretisation
    lam, V = np.linalg.eig(Ad)
    # Diagonalised once, each frequency is then a cheap division: C V (z - Λ)^-1 V^-1 b.
    left = model.C_a @ V
    right = np.linalg.solve(V, bd)
    z = np.exp(2j * np.pi * f * T)
    return (left * right / (z[..., None] - lam)).sum(axis=-1) + model.D_a[0]


def mode_marks(model, fmax: float = math.inf, resolution_hz: float | None = None) -> list[dict]:
    """The model's oscillatory modes up to ``fmax`` (Hz), for marking on a plot or a report.

    Each mode: ``frequency_hz``, ``damping_ratio``, ``half_power_bandwidth_hz``
    (2ζf_n, Hz) and, when ``resolution_hz`` is given, ``resolved``: whether the
    bins are fine enough (Δf below the half-power bandwidth) for the estimate to
    reach the resonance's true height.
    """
    out = []
    for md in model.modes():
        if md.kind != 'oscillatory' or md.frequency_hz > fmax:
            continue
        bw = 2.0 * md.damping_ratio * md.frequency_hz
        item = {'frequency_hz': md.frequency_hz, 'damping_ratio': md.damping_ratio,
                'half_power_bandwidth_hz': bw}
        if resolution_hz is not None:
            item['resolved'] = bool(resolution_hz <= bw)
        out.append(item)
    return out


def frf_agreement(estimate: SpectralEstimate, H_model, *, min_coherence: float = 0.9,
                  k: float = 3.0, fmin: float = 0.0) -> dict:
    """How well H1 of ``estimate`` agrees with a model FRF ``H_model``, judged by H1's random error.

    In each bin with γ² > ``min_coherence`` (and f > fmin, f > 0) the gain error
    ||H1| - |H_model|| / |H_model| and the phase error |∠H1 - ∠H_model| (rad,
    wrapped) are compared with ``k`` times the gain / phase random error. With
    a single average there is no random error to judge by (γ² = 1 by
    construction): only the median errors are given.

    Returns
    -------
    dict
        ``bins`` (how many were compared), ``median_gain_error`` (fraction),
        ``median_phase_error_rad``; ``within`` (how many agree in gain and phase
        within k σ), ``fraction``, ``worst_frequency_hz`` and ``worst_ratio``
        (the largest error in units of σ), None with one average.
    """
    f = estimate.frequency_hz
    H1 = estimate.H1
    Hm = np.asarray(H_model, dtype=complex)
    g2 = estimate.coherence
    err = random_errors(g2, estimate.effective_averages)
    sel = (f > max(fmin, 0.0)) & (g2 > min_coherence) & np.isfinite(H1) & (np.abs(Hm) > 0)
    out = {'bins': int(sel.sum()), 'min_coherence': min_coherence, 'k': k,
           'median_gain_error': None, 'median_phase_error_rad': None, 'within': None,
           'fraction': None, 'worst_frequency_hz': None, 'worst_ratio': None}
    if not sel.any():
        return out
    gain_err = np.abs(np.abs(H1[sel]) - np.abs(Hm[sel])) / np.abs(Hm[sel])
    phase_err = np.abs(np.angle(H1[sel] / Hm[sel]))
    out['median_gain_error'] = float(np.median(gain_err))
    out['median_phase_error_rad'] = float(np.median(phase_err))
    if estimate.averages < 2:
        return out
    # A floor of one part in 1e9 keeps a noise-free estimate (error 0) from dividing by zero.
    sigma = np.maximum(err['gain'][sel], 1e-9)
    ratio = np.maximum(gain_err, phase_err) / sigma
    w = int(np.argmax(ratio))
    within = int(np.count_nonzero(ratio <= k))
    out.update({'within': within, 'fraction': within / int(sel.sum()),
                'worst_frequency_hz': float(f[sel][w]), 'worst_ratio': float(ratio[w])})
    return out
