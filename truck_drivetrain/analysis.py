"""The report pipeline: two signals of a bag -> one grid -> spectra -> report.json, spectra.csv, Figs 7-12.

Steps, each reported so that a reader can check them:

1. read the input x and the output y (``TOPIC`` or ``TOPIC:FIELD``) with
   :mod:`truck_drivetrain.recording` (header stamps where the message has
   one, log time otherwise); a truncated bag gives what is complete and says
   how much was lost;
2. put both on one uniform grid over their common time span. A signal already
   uniform on that grid is taken as it is (``exact``); otherwise it is
   interpolated, linearly or, for a command that holds until the next
   (``engine/torque``, ``engine/throttle``: shared/INTERFACE.md), by a
   zero-order hold. The grid runs at the faster signal's rate. The method, the
   median interval, its jitter and the largest gap are reported;
3. Welch estimates (:mod:`truck_drivetrain.spectra`), their random errors,
   the strongest peaks of each spectrum;
4. when the pair is engine torque -> vehicle acceleration, the model's FRF and
   modes for comparison (the sampled, held-torque FRF when the torque is a
   held command, else the continuous one), and the ISO 2631 comfort metrics
   of an acceleration output (:mod:`truck_drivetrain.comfort`);
5. report.json, spectra.csv and the figures.

No ROS here: the ``analyse`` command and the ``analyser`` node both call
:func:`run_report`.
"""
from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import spectra
from .spectra import SpectralEstimate, SpectrumError
from .errors import TruckDrivetrainError

__all__ = ['AnalysisError', 'Resampled', 'nominal_rate',
           'resample_pair', 'channel_of', 'Analysis', 'analyse_signals', 'write_spectra_csv',
           'SPECTRA_COLUMNS', 'PEAK_KEYS', 'run_report', 'DEFAULT_INPUT', 'DEFAULT_OUTPUT', 'switching_summary']

DEFAULT_INPUT = '/engine/torque_applied'
DEFAULT_OUTPUT = '/vehicle/acceleration'
#: spectra.csv columns (shared/INTERFACE.md).
SPECTRA_COLUMNS = ('frequency_hz', 'input_psd', 'output_psd', 'cross_psd_abs', 'cross_psd_phase_rad',
                   'coherence', 'h1_abs', 'h1_phase_rad')
#: report.json peaks_hz keys (shared/INTERFACE.md).
PEAK_KEYS = ('input_autospectrum', 'output_autospectrum', 'cross_spectrum', 'transfer_function')
RESAMPLE_METHODS = ('auto', 'linear', 'hold')
#: Where the coherence means of the report split the band (the paper: "high below about 5 Hz").
COHERENCE_SPLIT_HZ = 5.0

_HOLD_TOPICS = re.compile(r'(^|/)engine/(torque|throttle)$')
_TORQUE_TOPICS = re.compile(r'(^|/)engine/torque(_applied)?$')
_ACCEL_TOPIC = re.compile(r'(^|/)vehicle/acceleration$')


class AnalysisError(TruckDrivetrainError, ValueError):
    """Data or settings the analysis cannot use; the message names the thing and what was expected."""


# -- signals ---------------------------------------------------------------------------------

def channel_of(topic: str, field: str, role: str = 'input'):
    """A :class:`~truck_drivetrain.plots.Channel` (name, unit, source) for labels and the report.

    The package's own topics get their physical names and SI units; anything
    else is named by its topic and field with a neutral unit, U_x for the
    'input' ``role``, U_y for the 'output'.
    """
    from .plots import Channel
    source = f'{topic}:{field}'
    f = field or ''
    if re.search(r'(^|/)engine/torque_applied$', topic):
        return Channel('applied engine torque M_e', 'N·m', source)
    if re.search(r'(^|/)engine/torque$', topic):
        return Channel('engine torque command M_e', 'N·m', source)
    if re.search(r'(^|/)engine/throttle$', topic):
        return Channel('throttle', '–', source)
    if _ACCEL_TOPIC.search(topic) and f.startswith('accel.linear'):
        return Channel('vehicle acceleration a', 'm/s²', source)
    joint = re.match(r'(position|velocity|effort)\[(.+)\]$', f)
    if joint:
        what, name = joint.groups()
        unit = {'position': 'rad', 'velocity': 'rad/s', 'effort': 'N·m'}[what]
        label = {'position': 'angle', 'velocity': 'speed', 'effort': 'torque'}[what]
        return Channel(f'{name} {label}', unit, source)
    for pattern, unit in ((r'accel\.linear', 'm/s²'), (r'accel\.angular', 'rad/s²'),
                          (r'twist\.linear|linear_velocity', 'm/s'), (r'angular_velocity|twist\.angular', 'rad/s'),
                          (r'position\.[xyz]$', 'm'), (r'linear_acceleration', 'm/s²')):
        if re.search(pattern, f):
            return Channel(source, unit, source)
    return Channel(source, 'U_x' if role == 'input' else 'U_y', source)


def _clean(t, v, name: str) -> tuple[np.ndarray, np.ndarray, dict]:
    t = np.asarray(t, dtype=float).ravel()
    v = np.asarray(v, dtype=float).ravel()
    if t.shape != v.shape:
        raise AnalysisError(f'{name}: {t.size} stamps but {v.size} values')
    ok = np.isfinite(t) & np.isfinite(v)
    dropped = int(t.size - ok.sum())
    t, v = t[ok], v[ok]
    reordered = 0
    if t.size > 1 and np.any(np.diff(t) < 0):
        order = np.argsort(t, kind='stable')
        reordered = int(np.count_nonzero(order != np.arange(t.size)))
        t, v = t[order], v[order]
    duplicates = 0
    if t.size > 1:
        same = np.diff(t) == 0
        duplicates = int(same.sum())
        if duplicates:
            # The later of two messages with one stamp is the newer value.
            keep = np.append(~same, True)
            t, v = t[keep], v[keep]
    if t.size < 2:
        raise AnalysisError(f'{name}: {t.size} usable sample{"s" if t.size != 1 else ""} '
                            f'(of {ok.size}); expected a record to analyse')
    return t, v, {'non_finite_dropped': dropped, 'reordered': reordered, 'duplicate_stamps': duplicates}


def nominal_rate(t) -> float:
    """Sample rate (Hz) of stamps t (s) from their median interval, snapped to a whole Hz within 0.1 %."""
    dt = float(np.median(np.diff(np.asarray(t, dtype=float))))
    if not dt > 0:
        raise AnalysisError('stamps do not advance (median interval 0 s)')
    fs = 1.0 / dt
    if fs >= 1.0 and abs(fs - round(fs)) <= 1e-3 * fs:
        fs = float(round(fs))
    return fs


def _is_uniform(t: np.ndarray, fs: float) -> bool:
    d = np.diff(t)
    # Stamps in whole nanoseconds cannot hit 1/fs exactly (e.g. 3 Hz): allow 1 ns and 1 ppm.
    return bool(np.max(np.abs(d - 1.0 / fs)) <= 1e-9 + 1e-6 / fs)


@dataclass(frozen=True)
class Resampled:
    """Two signals on one uniform grid: ``t`` (s, from ``t0``), ``x``, ``y`` at ``fs`` (Hz)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    fs: float
    t0: float                     #: absolute time of the first grid point, s (the bag's clock)
    info: dict = field(default_factory=dict)  #: per signal: method, rate, intervals, largest gap


def _describe(t: np.ndarray, fs_own: float, extra: dict) -> dict:
    d = np.diff(t)
    k = int(np.argmax(d))
    return {'samples': int(t.size), 'rate_hz': fs_own, 'median_interval_s': float(np.median(d)),
            'interval_jitter_s': float(np.std(d)), 'largest_gap_s': float(d[k]),
            'largest_gap_at_s': float(t[k]), **extra}


def resample_pair(tx, x, ty, y, *, rate: float | None = None, method: str = 'auto',
                  input_topic: str = '', output_topic: str = '') -> Resampled:
    """Put input (tx, x) and output (ty, y) on one uniform grid over their common span.

    Parameters
    ----------
    tx, x, ty, y : array_like
        Stamps (s) and values of the input and the output.
    rate : float, optional
        Grid rate, Hz. Default: the faster signal's own (nominal) rate.
    method : {'auto', 'linear', 'hold'}
        How a signal that is not already on the grid is brought onto it;
        'auto' holds command topics (``engine/torque``, ``engine/throttle``)
        and interpolates everything else linearly.
    input_topic, output_topic : str
        Topic names, for 'auto' and for messages.

    Returns
    -------
    Resampled
        ``info['input']`` and ``info['output']`` say what was done to each.
    """
    if method not in RESAMPLE_METHODS:
        raise AnalysisError(f"resample method '{method}'; expected one of {', '.join(RESAMPLE_METHODS)}")
    tx, x, cx = _clean(tx, x, f'input {input_topic}'.strip())
    ty, y, cy = _clean(ty, y, f'output {output_topic}'.strip())
    fx, fy = nominal_rate(tx), nominal_rate(ty)
    start, end = max(tx[0], ty[0]), min(tx[-1], ty[-1])
    if not end > start:
        raise AnalysisError(f'input {input_topic} covers {tx[0]:.6g}..{tx[-1]:.6g} s and output '
                            f'{output_topic} {ty[0]:.6g}..{ty[-1]:.6g} s: no common time span')
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise AnalysisError(f'resample rate = {rate!r} Hz; expected a positive number')
    # The grid follows the faster signal (the output on a tie), on its own stamps when they are uniform.
    ref_t, ref_f = (tx, fx) if fx > fy else (ty, fy)
    fs = float(rate) if rate is not None else ref_f
    if rate is None and _is_uniform(ref_t, ref_f):
        grid = ref_t[(ref_t >= start - 1e-12) & (ref_t <= end + 1e-12)]
    else:
        grid = start + np.arange(int(math.floor((end - start) * fs + 1e-9)) + 1) / fs
    if grid.size < 2:
        raise AnalysisError(f'the common span {start:.6g}..{end:.6g} s holds {grid.size} sample(s) at '
                            f'{fs:g} Hz; expected a record to analyse')

    def onto(t, v, own_rate, topic, extra):
        if t.size == grid.size and own_rate == fs and _is_uniform(t, fs) and \
                np.max(np.abs(t - grid)) <= 1e-9 + 1e-6 / fs:
            how, out = 'exact', v
        elif (t.size >= grid.size and own_rate == fs and _is_uniform(t, fs)):
            i0 = int(np.searchsorted(t, grid[0] - 0.5 / fs))
            seg = t[i0:i0 + grid.size]
            if seg.size == grid.size and np.max(np.abs(seg - grid)) <= 1e-9 + 1e-6 / fs:
                how, out = 'exact', v[i0:i0 + grid.size]
            else:
                how, out = _interp(t, v, topic)
        else:
            how, out = _interp(t, v, topic)
        return out, {**_describe(t, own_rate, extra), 'method': how}

    def _interp(t, v, topic):
        how = method
        if how == 'auto':
            how = 'hold' if _HOLD_TOPICS.search(topic or '') else 'linear'
        if how == 'hold':
            i = np.searchsorted(t, grid + 1e-9 / fs, side='right') - 1
            return 'hold', v[np.clip(i, 0, t.size - 1)]
        return 'linear', np.interp(grid, t, v)

    xs, ix = onto(tx, x, fx, input_topic, cx)
    ys, iy = onto(ty, y, fy, output_topic, cy)
    t0 = float(grid[0])
    return Resampled(grid - t0, np.asarray(xs, float), np.asarray(ys, float), fs, t0,
                     {'input': ix, 'output': iy, 'grid_rate_hz': fs,
                      'common_span_s': [float(start), float(end)]})


# -- the analysis ------------------------------------------------------------------------------

@dataclass
class Analysis:
    """Everything a report is made of (arrays for the figures, the dict for report.json)."""

    resampled: Resampled
    estimate: SpectralEstimate
    peaks: dict
    report: dict
    input_channel: Any
    output_channel: Any
    H_model: np.ndarray | None = None
    H_reference: np.ndarray | None = None
    model_label: str = 'model FRF'
    modes: list = field(default_factory=list)


def _peak_list(peaks) -> list[dict]:
    return [{'frequency_hz': p.frequency_hz, 'value': p.value, 'prominence_db': p.prominence_db}
            for p in peaks]


def _choose_model(model, params, variant_hint: str | None):
    """A DrivetrainModel, or None when no model comparison is wanted."""
    from .model import VARIANTS, DrivetrainModel
    if model is None or model == 'none':
        return None
    if not isinstance(model, str):
        return model  # already a DrivetrainModel
    variant = model
    if model == 'auto':
        variant = variant_hint if variant_hint in VARIANTS else 'paper'
    if variant not in VARIANTS:
        raise AnalysisError(f"model '{model}'; expected auto, none or one of {', '.join(VARIANTS)}")
    return DrivetrainModel(params, variant) if params is not None else DrivetrainModel(variant=variant)


def analyse_signals(tx, x, ty, y, *, input_topic: str = DEFAULT_INPUT, input_field: str = 'data',
                    output_topic: str = DEFAULT_OUTPUT, output_field: str = 'accel.linear.x',
                    segment: int = 1024, overlap: float = 0.5, window='hann',
                    detrend: str = 'constant', rate: float | None = None, resample: str = 'auto',
                    model='auto', params=None, model_variant_hint: str | None = None,
                    frf: str = 'auto', n_peaks: int = 5, min_prominence_db: float = 3.0,
                    comfort: bool = True) -> Analysis:
    """Resample, estimate, find peaks, compare with the model: the report without files.

    Parameters
    ----------
    tx, x, ty, y : array_like
        Input and output stamps (s) and values (their own units).
    input_topic, input_field, output_topic, output_field : str
        What the signals are (labels, units, the 'auto' choices).
    segment, overlap, window, detrend
        Welch settings (:func:`truck_drivetrain.spectra.welch_estimate`).
    rate : float, optional
        Grid rate, Hz (default: the faster signal's).
    resample : {'auto', 'linear', 'hold'}
        See :func:`resample_pair`.
    model : 'auto', 'none', 'paper', 'series' or a DrivetrainModel
        The model whose FRF and modes are overlaid; 'auto' uses
        ``model_variant_hint`` (the bag's metadata) and only for engine
        torque -> vehicle acceleration.
    params : Params, optional
        The truck for the model (default Table 1).
    frf : {'auto', 'held', 'continuous'}
        Which model FRF to compare H1 with: 'held' is the sampled system with
        the torque held over each grid period (right for the simulator's
        torque), 'continuous' the continuous-time FRF; 'auto' holds a command
        topic's torque.
    n_peaks : int
        Peaks listed per spectrum.
    min_prominence_db : float
        Smallest prominence of a listed peak, dB.
    comfort : bool
        Add ISO 2631 metrics of an acceleration output when
        :mod:`truck_drivetrain.comfort` is available.

    Returns
    -------
    Analysis
    """
    if frf not in ('auto', 'held', 'continuous'):
        raise AnalysisError(f"frf = '{frf}'; expected auto, held or continuous")
    rs = resample_pair(tx, x, ty, y, rate=rate, method=resample, input_topic=input_topic,
                       output_topic=output_topic)
    try:
        est = spectra.welch_estimate(rs.x, rs.y, rs.fs, segment, overlap, window, detrend)
    except SpectrumError as exc:
        raise AnalysisError(str(exc)) from None
    inp = channel_of(input_topic, input_field, 'input')
    out = channel_of(output_topic, output_field, 'output')
    f = est.frequency_hz
    kw = dict(count=n_peaks, min_prominence_db=min_prominence_db)
    peaks = {
        'input_autospectrum': spectra.find_peaks(f, est.Gxx, **kw),
        'output_autospectrum': spectra.find_peaks(f, est.Gyy, **kw),
        'cross_spectrum': spectra.find_peaks(f, np.abs(est.Gxy), **kw),
        'transfer_function': spectra.find_peaks(f, np.abs(est.H1), power=False, **kw),
    }
    g2 = est.coherence
    err = est.errors()
    warnings: list[str] = []
    below = (f > 0) & (f < COHERENCE_SPLIT_HZ)
    above = f >= COHERENCE_SPLIT_HZ
    if est.averages == 1:
        warnings.append('one segment: the coherence is 1 by construction and the random errors are '
                        '100 % (the paper setting); use shorter segments for statistics')
    # The error "at the peak" is taken at the cross-spectrum's strongest peak (the paper's 9.86 Hz
    # or 0.146 Hz), the frequency where input and output are most strongly related.
    if peaks['cross_spectrum']:
        k = peaks['cross_spectrum'][0].index
    else:
        k = 1 + int(np.argmax(np.abs(est.Gxy[1:])))
    kh = peaks['transfer_function'][0].index if peaks['transfer_function'] else k

    def finite(v):
        v = float(v)
        return v if math.isfinite(v) else None

    report: dict[str, Any] = {
        'input': {'topic': input_topic, 'field': input_field, 'name': inp.name, 'unit': inp.unit,
                  'resampling': rs.info['input']},
        'output': {'topic': output_topic, 'field': output_field, 'name': out.name, 'unit': out.unit,
                   'resampling': rs.info['output']},
        'sample_rate_hz': rs.fs,
        'n_samples': int(rs.x.size),
        'start_time_s': rs.t0,
        'duration_s': rs.x.size / rs.fs,
        'segment': est.segment,
        'overlap': est.overlap,
        'window': est.window if isinstance(est.window, str) else list(est.window),
        'detrend': est.detrend,
        'averages': est.averages,
        'effective_averages': est.effective_averages,
        'bias_resolution_hz': est.resolution_hz,
        'noise_bandwidth_hz': est.noise_bandwidth_hz,
        'peaks_hz': {key: [p.frequency_hz for p in v] for key, v in peaks.items()},
        'peaks': {key: _peak_list(v) for key, v in peaks.items()},
        'coherence': {'mean_below_5_hz': float(g2[below].mean()) if below.any() else None,
                      'mean_above_5_hz': float(g2[above].mean()) if above.any() else None,
                      'split_hz': COHERENCE_SPLIT_HZ, 'excludes_0_hz': True},
        'random_error': {
            'autospectrum': 1.0 / math.sqrt(est.effective_averages),
            'cross_spectrum_at_peak': finite(err['cross_spectrum'][k]),
            'coherence_at_peak': finite(err['coherence'][k]),
            'peak_frequency_hz': float(f[k]),
            'coherence_there': float(g2[k]),
            'gain_at_transfer_function_peak': finite(err['gain'][kh]),
            'phase_rad_at_transfer_function_peak': finite(err['phase_rad'][kh]),
            'transfer_function_peak_hz': float(f[kh]),
            'n_d': est.effective_averages,
            'method': ("Bendat & Piersol's normalised random errors (1/sqrt(n_d) auto-spectra; "
                       '1/(|γ| sqrt(n_d)) |G_xy|; sqrt(2)(1-γ²)/(|γ| sqrt(n_d)) γ²; '
                       'sqrt(1-γ²)/(|γ| sqrt(2 n_d)) |H| and phase), n_d = Welch\'s equivalent '
                       'number of independent averages for the overlapped segments'),
        },
        'warnings': warnings,
    }
    for role, info in (('input', rs.info['input']), ('output', rs.info['output'])):
        if info['method'] != 'exact' and info['largest_gap_s'] > 2.0 / rs.fs:
            warnings.append(f"{role} has a gap of {info['largest_gap_s']:.4g} s at "
                            f"{info['largest_gap_at_s']:.6g} s, bridged by {info['method']} resampling")
        if info['non_finite_dropped']:
            warnings.append(f"{role}: {info['non_finite_dropped']} non-finite samples dropped")

    analysis = Analysis(rs, est, peaks, report, inp, out)
    is_pair = bool(_TORQUE_TOPICS.search(input_topic)) and input_field == 'data' and \
        bool(_ACCEL_TOPIC.search(output_topic)) and output_field == 'accel.linear.x'
    mdl = _choose_model(model if (model != 'auto' or is_pair) else None, params, model_variant_hint)
    if mdl is not None:
        held = frf == 'held' or (frf == 'auto' and bool(_HOLD_TOPICS.search(input_topic) or
                                                         input_topic.endswith('torque_applied')))
        Hc = spectra.analytic_frf(mdl, f)
        if held:
            Hm = spectra.analytic_frf(mdl, f, 1.0 / rs.fs)
            analysis.H_model, analysis.H_reference = Hm, Hc
            analysis.model_label = f'model FRF, torque held {1e3 / rs.fs:.3g} ms (sampled)'
        else:
            Hm = Hc
            analysis.H_model = Hm
            analysis.model_label = 'model FRF (continuous time)'
        analysis.modes = spectra.mode_marks(mdl, fmax=rs.fs / 2, resolution_hz=est.resolution_hz)
        report['model'] = {
            'variant': mdl.variant,
            'frf': 'held' if held else 'continuous',
            'modes': analysis.modes,
            'agreement': spectra.frf_agreement(est, Hm, min_coherence=0.9),
        }
        unresolved = [m for m in analysis.modes if not m['resolved']]
        if unresolved:
            warnings.append(
                'the model mode(s) at {} Hz are narrower (half-power bandwidth 2ζf) than the {:.3g} Hz '
                'bins: their peaks are smeared and under-estimated (bias error); longer segments '
                'resolve them better'.format(', '.join(f"{m['frequency_hz']:.4g}" for m in unresolved),
                                             est.resolution_hz))
    if comfort and out.unit == 'm/s²':
        try:
            from . import comfort as comfort_mod
        except ImportError:
            comfort_mod = None
        if comfort_mod is not None:
            try:
                report['comfort'] = comfort_mod.metrics(rs.t, rs.y)
            except ValueError as exc:
                warnings.append(f'comfort metrics not computed: {exc}')
    return analysis


def write_spectra_csv(path, est: SpectralEstimate) -> str:
    """Write ``est`` to ``path`` as spectra.csv: one row per bin, the columns of shared/INTERFACE.md.

    Densities in the signals' units squared per Hz, phases in rad, full
    double precision (repr), 'nan' where a value is undefined (H1 where
    G_xx = 0). Returns the path as a string.
    """
    H1 = est.H1
    cols = np.column_stack([est.frequency_hz, est.Gxx, est.Gyy, np.abs(est.Gxy), np.angle(est.Gxy),
                            est.coherence, np.abs(H1), np.angle(H1)])
    path = Path(path)
    with path.open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(SPECTRA_COLUMNS)
        for row in cols:
            w.writerow([repr(float(v)) if math.isfinite(v) else 'nan' for v in row])
    return str(path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f'{type(o).__name__} is not JSON serialisable')


def _clean_json(o):
    """NaN and inf are not JSON: they become null."""
    if isinstance(o, dict):
        return {k: _clean_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean_json(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


#: The HIL plant's backlash topic and its play-open flag (truck_drivetrain.simulation.PlantTopics).
PLAY_OPEN = '/drivetrain/backlash:position[play_open]'


def _play_signal(reader):
    # the play-open flag of a recording with backlash, or None
    from .recording import BagError
    try:
        return reader.read_signal(PLAY_OPEN)
    except (BagError, KeyError, ValueError):
        return None


def _contact_report(report: dict, play, sig_x, sig_y) -> None:
    # H1 of a driveline with backlash is the FRF of one contact state only while the play stays closed
    t0 = max(float(sig_x.t[0]), float(sig_y.t[0]))
    t1 = min(float(sig_x.t[-1]), float(sig_y.t[-1]))
    t = np.asarray(play.t, float)
    opened = np.asarray(play.values, float) > 0.5
    inside = (t >= t0) & (t <= t1)
    frac = float(np.mean(opened[inside])) if inside.any() else 0.0
    first = float(t[inside & opened][0]) if (inside & opened).any() else None
    report['contact'] = {'model_contact_state': 'play closed', 'play_open_fraction': frac,
                         'first_open_s': first}
    if first is not None:
        report['warnings'].append(
            f'the backlash play opened during the analysed window ({100 * frac:.1f} % of the time, first at '
            f't = {first:.3f} s): H1 mixes contact states, while the model FRF is the play-closed one')


#: The recorded gear engaged (0 in neutral or while changing) and the clutch's mode code (INTERFACE.md).
GEAR_ENGAGED = '/drivetrain/gearbox:position[gear]'
CLUTCH_MODE = '/drivetrain/clutch:position[mode]'


def _switching_signals(reader):
    # the gear and the clutch mode of a recording with a gearbox or a clutch ({} without)
    from .recording import BagError
    out = {}
    for key, spec in (('gear', GEAR_ENGAGED), ('clutch', CLUTCH_MODE)):
        try:
            out[key] = reader.read_signal(spec)
        except (BagError, KeyError, ValueError):
            pass
    return out


def switching_summary(gear=None, clutch_mode=None, window=None) -> dict:
    """Shifts and clutch mode changes within ``window`` = (t0, t1) s of recorded signals.

    ``gear``: the gear engaged per sample (0 while changing); a shift is the
    engaged gear leaving one forward gear and arriving at another (1 → 0 → 2
    is one shift, at the time it left 1). ``clutch_mode``: the mode code per
    sample; every change counts. Each is a (times s, values) pair.
    Returns counts and times (s).
    """
    out = {}
    for key, sig in (('gear', gear), ('clutch', clutch_mode)):
        if sig is None:
            continue
        ts, v = (np.asarray(x, float) for x in sig)
        if window is not None:
            keep = (ts >= window[0]) & (ts <= window[1])
            ts, v = ts[keep], v[keep]
        if key == 'clutch':
            idx = np.flatnonzero(np.diff(v) != 0) + 1
            out['clutch_mode_changes'] = int(idx.size)
            out['clutch_change_times_s'] = [float(x) for x in ts[idx]]
            continue
        times, gears, last, left = [], [], None, None
        for ti, g in zip(ts, v):
            if g == 0:
                if last is not None and left is None:
                    left = ti
                continue
            if last is not None and g != last:
                times.append(float(left if left is not None else ti))
            if last is None or g != last:
                gears.append(int(g))
            last, left = g, None
        out['shifts'] = len(times)
        out['shift_times_s'] = times
        out['gears'] = gears
    return out


def _switching_report(report: dict, signals: dict, sig_x, sig_y) -> None:
    # spectra across a change of gear or of the clutch's mode mix two linear systems: say how many and when
    t0 = max(float(sig_x.t[0]), float(sig_y.t[0]))
    t1 = min(float(sig_x.t[-1]), float(sig_y.t[-1]))
    pairs = {k: (np.asarray(sig.t, float), np.asarray(sig.values, float)) for k, sig in signals.items()}
    summary = switching_summary(pairs.get('gear'), pairs.get('clutch'), (t0, t1))
    report['switching'] = summary
    said = []
    if summary.get('shifts'):
        said.append(f"{summary['shifts']} shift(s) (gears {' -> '.join(map(str, summary['gears']))}; at t = "
                    + ', '.join(f'{x:.3f}' for x in summary['shift_times_s'][:5])
                    + (' ...' if summary['shifts'] > 5 else '') + ' s)')
    if summary.get('clutch_mode_changes'):
        ct = summary['clutch_change_times_s']
        said.append(f"{summary['clutch_mode_changes']} clutch mode change(s) (first at t = {ct[0]:.3f} s, last at "
                    f't = {ct[-1]:.3f} s)')
    if said:
        report['warnings'].append(
            f"the analysed window spans {' and '.join(said)}: spectra across a change of gear or of the clutch's "
            'mode mix two linear systems (the shuffle frequency moves with the gear), while the model FRF is one '
            "gear's with the clutch locked; analyse a stretch between them")


def run_report(bag, out_dir, input_spec: str = DEFAULT_INPUT, output_spec: str = DEFAULT_OUTPUT,
               segment: int = 1024, overlap: float = 0.5, window='hann', *,
               detrend: str = 'constant', paper_settings: bool = False, rate: float | None = None,
               resample: str = 'auto', model='auto', params=None, frf: str = 'auto',
               plots: bool = True, formats: Sequence[str] = ('png',), n_peaks: int = 5,
               comfort: bool = True) -> dict:
    """Analyse ``input_spec`` -> ``output_spec`` of an MCAP bag and write the report to ``out_dir``.

    Parameters
    ----------
    bag : str or Path
        The MCAP file (any rosbag2 MCAP; a truncated one is read up to the damage).
    out_dir : str or Path
        Created if needed; gets report.json, spectra.csv and figNN_*.png (7-12).
    input_spec, output_spec : str
        ``TOPIC`` or ``TOPIC:FIELD`` (shared/INTERFACE.md).
    segment, overlap, window
        Welch settings: samples per segment, overlap fraction, scipy window.
    detrend : {'constant', 'linear', 'none'}
        Per-segment detrending.
    paper_settings : bool
        The paper's analysis: one 4096-point segment, no overlap (overrides
        ``segment`` and ``overlap``).
    rate : float, optional
        Grid rate, Hz (default the faster signal's).
    resample : {'auto', 'linear', 'hold'}
        How off-grid samples are brought onto the grid.
    model : 'auto', 'none', 'paper', 'series' or DrivetrainModel
        Model overlay (see :func:`analyse_signals`); 'auto' takes the variant
        from the bag's metadata.
    params : Params, optional
        Truck parameters for the model.
    frf : {'auto', 'held', 'continuous'}
        Which model FRF to overlay.
    plots : bool
        Draw Figs 7-12.
    formats : sequence of str
        Image formats, e.g. ('png',) or ('png', 'svg').
    n_peaks : int
        Peaks listed per spectrum.
    comfort : bool
        Add ISO 2631 comfort metrics of an acceleration output.

    Returns
    -------
    dict
        The report as written to report.json; ``files`` maps 'report',
        'spectra' and 'fig07'...'fig12' to paths; ``loss`` is '' or the sentence
        saying what a truncated bag lost.

    Raises
    ------
    AnalysisError, BagError, FileNotFoundError
        Bad input, with a one-line reason.
    """
    from .recording import BagReader  # the reader pulls in the CDR decoders

    if paper_settings:
        segment, overlap = spectra.PAPER_SEGMENT, spectra.PAPER_OVERLAP
    out_dir = Path(out_dir)
    bag = Path(bag)
    with BagReader(bag) as reader:
        sig_x = reader.read_signal(input_spec)
        sig_y = reader.read_signal(output_spec)
        play = _play_signal(reader)
        switching = _switching_signals(reader)
        truncated, loss = bool(reader.truncated), reader.loss or ''
        path = reader.path
    meta = _bag_metadata(path) if not truncated else {}
    analysis = analyse_signals(
        sig_x.t, sig_x.values, sig_y.t, sig_y.values, input_topic=sig_x.topic, input_field=sig_x.field,
        output_topic=sig_y.topic, output_field=sig_y.field, segment=segment, overlap=overlap,
        window=window, detrend=detrend, rate=rate, resample=resample, model=model, params=params,
        model_variant_hint=meta.get('model'), frf=frf, n_peaks=n_peaks, comfort=comfort)
    report = analysis.report
    report['bag'] = str(bag)
    report['input']['time_base'] = getattr(sig_x, 'time_base', None)
    report['output']['time_base'] = getattr(sig_y, 'time_base', None)
    if report['input']['time_base'] != report['output']['time_base'] and \
            abs(float(sig_x.t[0]) - float(sig_y.t[0])) > 1.0:
        # Header stamps and log times usually share a clock; a second apart at the start they may not.
        report['warnings'].append(
            f"input times are its {report['input']['time_base']}, output times its "
            f"{report['output']['time_base']}, and they start {abs(sig_x.t[0] - sig_y.t[0]):.3g} s apart: "
            'check that they share a clock')
    if play is not None:
        _contact_report(report, play, sig_x, sig_y)
    if switching:
        _switching_report(report, switching, sig_x, sig_y)
    report['truncated'] = truncated
    report['loss'] = loss
    if report['loss']:
        report['warnings'].insert(0, report['loss'])
    report['paper_settings'] = bool(paper_settings)
    report['bag_metadata'] = meta

    out_dir.mkdir(parents=True, exist_ok=True)
    files = {'report': str(out_dir / 'report.json'),
             'spectra': write_spectra_csv(out_dir / 'spectra.csv', analysis.estimate)}
    if plots:
        from . import plots as plots_mod
        figs = plots_mod.paper_figures(analysis.resampled.t, analysis.resampled.x, analysis.resampled.y,
                                       analysis.estimate, analysis.input_channel,
                                       analysis.output_channel, analysis.peaks, analysis.H_model,
                                       analysis.modes, analysis.model_label, analysis.H_reference)
        saved = plots_mod.save(figs, out_dir, formats=tuple(formats))
        for number, paths in saved.items():
            for p in paths:
                key = f'fig{number:02d}' + ('' if p.endswith('.png') else '_' + p.rsplit('.', 1)[-1])
                files[key] = p
    report['files'] = files
    Path(files['report']).write_text(json.dumps(_clean_json(report), indent=2, default=_json_default) + '\n')
    return report


def _bag_metadata(path) -> dict:
    """The ``truck_drivetrain`` metadata record of an intact bag (model, integrator, ...); {} if none."""
    try:
        from mcap.reader import make_reader
        with open(path, 'rb') as fh:
            out: dict = {}
            for rec in make_reader(fh).iter_metadata():
                if rec.name == 'truck_drivetrain':
                    out.update({str(k): str(v) for k, v in rec.metadata.items()})
            return out
    except Exception:  # metadata is a hint for the model overlay only; never fail the analysis on it
        return {}
