"""The paper's Figures 7-12, drawn from a record and its spectral estimate.

Fig 7 the two time histories, Fig 8 the ordinary coherence, Figs 9 and 10 the
input and output auto-spectral densities, Fig 11 the cross-spectral density,
Fig 12 the transfer function with the model's analytic FRF and modes. Each
function returns a :class:`matplotlib.figure.Figure` built without pyplot (no
global state, safe in a node's thread); :func:`save` writes PNG and, on
request, SVG.

Spectra are densities (unit²/Hz), shown on log-log axes from the first bin
above 0 Hz to the Nyquist frequency, with the ±1 σ normalised random error as a
shaded band where it is below 100 %.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator

from .spectra import SpectralEstimate

__all__ = ['Channel', 'FIGURES', 'time_histories', 'coherence', 'input_spectrum',
           'output_spectrum', 'cross_spectrum', 'transfer_function', 'paper_figures', 'save',
           'envelope', 'shift_figure']

#: Figure number -> file stem, in the paper's order.
FIGURES = {7: 'fig07_time_histories', 8: 'fig08_coherence', 9: 'fig09_input_spectrum',
           10: 'fig10_output_spectrum', 11: 'fig11_cross_spectrum', 12: 'fig12_transfer_function'}

_C_IN, _C_OUT, _C_X, _C_H, _C_MODEL = '#1f5fa8', '#c2410c', '#6d28d9', '#0f766e', '#111111'
_SIZE = (9.0, 5.2)


@dataclass(frozen=True)
class Channel:
    """What a signal is, for axis labels: a name, its unit and where it came from."""

    name: str         #: e.g. 'engine torque M_e'
    unit: str         #: e.g. 'N·m'
    source: str = ''  #: e.g. '/engine/torque_applied:data'


def envelope(t, y, bins: int = 4000):
    """Min/max envelope of a long record for drawing: every extreme survives decimation.

    Returns (t, y) of at most 2·bins points (the input itself when it is shorter).
    """
    t, y = np.asarray(t), np.asarray(y)
    if y.size <= 2 * bins:
        return t, y
    n = (y.size // bins) * bins
    yb = y[:n].reshape(bins, -1)
    tb = t[:n].reshape(bins, -1)
    lo, hi = yb.argmin(axis=1), yb.argmax(axis=1)
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    rows = np.arange(bins)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    return np.concatenate([tt, t[n:]]), np.concatenate([yy, y[n:]])


def _figure(title: str, rows: int = 1, sharex: bool = True, heights=None, hspace: float | None = None,
            right: float = 0.985):
    height = _SIZE[1] * (1.0, 1.25, 1.6)[min(rows, 3) - 1]
    fig = Figure(figsize=(_SIZE[0], height))
    # Fixed margins, not constrained layout: it measures every tick label twice per figure and
    # was half the time of a report. The margins leave room for labels like 1e-15 and a subtitle.
    kw = {'height_ratios': heights} if heights else {}
    kw.update(left=0.105, right=right, bottom=0.6 / height, top=1 - 0.62 / height,
              hspace=hspace if hspace is not None else (0.08 if rows > 1 else 0.0))
    axes = fig.subplots(rows, 1, sharex=sharex, squeeze=False, gridspec_kw=kw)[:, 0]
    fig.suptitle(title, fontsize=12.5, fontweight='bold', y=1 - 0.12 / height, va='top')
    for ax in axes:
        ax.grid(True, which='major', color='#d4d4d4', linewidth=0.7)
        ax.grid(True, which='minor', color='#ececec', linewidth=0.5)
        ax.spines[['top', 'right']].set_visible(False)
        ax.tick_params(labelsize=9)
    return fig, axes


def _fmt_hz(f: float) -> str:
    if f >= 10:
        return f'{f:.1f}'
    if f >= 1:
        return f'{f:.2f}'
    return f'{f:.3g}'


def _log_frequency_axis(ax, est: SpectralEstimate):
    f = est.frequency_hz
    ax.set_xscale('log')
    # A little room left of the first bin, so a peak there is not cut in half.
    ax.set_xlim(f[1] / 1.12, f[-1])
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f'{v:g}'))
    ax.set_xlabel('frequency, Hz')


def _settings_note(est: SpectralEstimate) -> str:
    window = est.window if isinstance(est.window, str) else '/'.join(map(str, est.window))
    return (f'Welch: {est.segment}-point {window} segments, {est.overlap:.0%} overlap, '
            f'{est.averages} average{"s" if est.averages != 1 else ""} (n_d = {est.effective_averages:.3g}), '
            f'Δf = {est.resolution_hz:.3g} Hz, fs = {est.fs:g} Hz, {est.duration_s:.4g} s')


def _note(ax, text: str):
    ax.set_title(text, fontsize=7.5, loc='left', color='#555555')


def _band(ax, f, value, rel_err, color):
    """Shade value·(1 ± ε) where ε < 1 (beyond that the band would reach zero)."""
    rel_err = np.broadcast_to(np.asarray(rel_err, dtype=float), value.shape)
    ok = np.isfinite(rel_err) & (rel_err < 1.0)
    if not ok.any():
        return False
    lo = np.where(ok, value * (1 - np.where(ok, rel_err, 0)), np.nan)
    hi = np.where(ok, value * (1 + np.where(ok, rel_err, 0)), np.nan)
    ax.fill_between(f, lo, hi, color=color, alpha=0.18, linewidth=0, label='±1σ random error')
    return True


def _mark_peaks(ax, peaks, color, n: int = 5):
    """Number the strongest peaks on the curve and list them, strongest first, in a corner box."""
    peaks = list(peaks)[:n]
    if not peaks:
        return
    lines = []
    for k, p in enumerate(peaks, start=1):
        ax.plot([p.frequency_hz], [p.value], 'v', color=color, markersize=5.5, zorder=5)
        ax.annotate(str(k), (p.frequency_hz, p.value), xytext=(0, 6), textcoords='offset points',
                    ha='center', fontsize=8, color=color, fontweight='bold' if k == 1 else 'normal')
        lines.append(f'{k}: {_fmt_hz(p.frequency_hz)} Hz')
    ax.text(0.995, 0.98, 'peaks\n' + '\n'.join(lines), transform=ax.transAxes, ha='right', va='top',
            fontsize=8, color='#333333', family='monospace',
            bbox=dict(boxstyle='round,pad=0.35', facecolor='white', edgecolor='#cccccc', alpha=0.9))


def _paren(unit: str) -> str:
    """A unit ready to be multiplied or divided: (m/s²), (N·m); plain when it is one symbol."""
    return f'({unit})' if any(c in unit for c in '/·* ') else unit


def _positive(v):
    v = np.asarray(v, dtype=float)
    return np.where(v > 0, v, np.nan)


def time_histories(t, x, y, inp: Channel, out: Channel, title: str | None = None,
                   zoom_s: float = 2.0) -> Figure:
    """Fig 7: the output (top) and the input (middle) against time, s, and a zoom (bottom).

    The zoom shows ``zoom_s`` seconds around the largest |output|, with the
    input on a second axis, so that the oscillation hidden in the full-length
    trace (the 9.85 Hz clutch mode, 400 cycles in the paper's 41 s) can be seen.

    Parameters
    ----------
    t : array_like
        Sample times, s.
    x, y : array_like
        Input and output at those times (their units).
    inp : Channel
        What the input is: name, unit, source (axis labels).
    out : Channel
        What the output is.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.
    zoom_s : float
        Length of the zoomed window, s.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, (ax1, ax2, ax3) = _figure(title or f'Fig. 7 — {out.name} and {inp.name} against time', rows=3,
                                   sharex=False, heights=(1.5, 1.0, 1.1), hspace=0.42,
                                   right=0.93)
    t = np.asarray(t, dtype=float)
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    for ax, sig, ch, color in ((ax1, y, out, _C_OUT), (ax2, x, inp, _C_IN)):
        tt, ss = envelope(t, sig)
        ax.plot(tt, ss, color=color, linewidth=0.8)
        ax.set_ylabel(f'{ch.name},\n{ch.unit}', fontsize=9)
        ax.set_xlim(t[0], t[-1])
        # Short tick labels (-1.5 with ×1e-3 above) keep the two-line axis label inside the figure.
        ax.ticklabel_format(axis='y', style='sci', scilimits=(-2, 4), useMathText=True)
        if ch.source:
            ax.set_title(ch.source, fontsize=8, loc='right', color='#555555')
    ax1.tick_params(labelbottom=False)
    ax2.set_xlabel('time, s', fontsize=9)
    k = int(np.argmax(np.abs(y - np.median(y))))
    lo = max(t[0], t[k] - zoom_s / 2)
    hi = min(t[-1], lo + zoom_s)
    sel = (t >= lo) & (t <= hi)
    ax3.plot(t[sel], y[sel], color=_C_OUT, linewidth=1.0)
    ax3.set_xlim(lo, hi)
    ax3.ticklabel_format(axis='y', style='sci', scilimits=(-2, 4), useMathText=True)
    ax3.set_ylabel(f'{out.unit}', fontsize=9, color=_C_OUT)
    ax3.set_xlabel('time, s', fontsize=9)
    ax3.set_title(f'zoom: {hi - lo:.3g} s around the largest {out.name}', fontsize=8, loc='left',
                  color='#555555')
    ax3b = ax3.twinx()
    ax3b.step(t[sel], x[sel], where='post', color=_C_IN, linewidth=0.9, alpha=0.8)
    ax3b.set_ylabel(f'{inp.unit}', fontsize=9, color=_C_IN)
    ax3.spines[['right']].set_visible(True)
    ax3b.spines[['top']].set_visible(False)
    ax3b.tick_params(labelsize=8.5)
    return fig


def coherence(est: SpectralEstimate, split_hz: float = 5.0, title: str | None = None) -> Figure:
    """Fig 8: the ordinary coherence γ² with its random error, the means either side of ``split_hz``.

    Parameters
    ----------
    est : SpectralEstimate
        The Welch estimate (:func:`truck_drivetrain.spectra.welch_estimate`).
    split_hz : float
        Where the band is split for the two means, Hz.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, (ax,) = _figure(title or 'Fig. 8 — ordinary coherence γ² of input and output')
    f, g2 = est.frequency_hz, est.coherence
    err = est.errors()['coherence']
    ax.plot(f[1:], g2[1:], color=_C_X, linewidth=1.2, label='γ²')
    _band(ax, f[1:], g2[1:], err[1:], _C_X)
    _log_frequency_axis(ax, est)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel('coherence γ², –')
    if f[1] < split_hz < f[-1]:
        ax.axvline(split_hz, color='#888888', linestyle='--', linewidth=0.8)
        lo = g2[(f > 0) & (f < split_hz)].mean()
        hi = g2[f >= split_hz].mean()
        ax.text(split_hz * 0.93, 0.06, f'mean {lo:.2f}', ha='right', fontsize=9, color='#444444')
        ax.text(split_hz * 1.07, 0.06, f'mean {hi:.2f}', ha='left', fontsize=9, color='#444444')
    if est.averages == 1:
        ax.text(0.5, 0.5, 'one average: γ² = 1 by construction, it carries no information',
                transform=ax.transAxes, ha='center', fontsize=10, color='#b91c1c')
    ax.legend(loc='lower left', fontsize=8.5, frameon=False)
    _note(ax, _settings_note(est))
    return fig


def _auto(est: SpectralEstimate, G, ch: Channel, color, peaks, number: int, title):
    fig, (ax,) = _figure(title or f'Fig. {number} — auto-spectral density of {ch.name}')
    f = est.frequency_hz
    ax.plot(f[1:], _positive(G[1:]), color=color, linewidth=1.1, label=f'G ({ch.source or ch.name})')
    _band(ax, f[1:], G[1:], 1.0 / math.sqrt(est.effective_averages), color)
    _log_frequency_axis(ax, est)
    ax.set_yscale('log')
    ax.set_ylabel(f'{ch.name} PSD, ({ch.unit})²/Hz')
    if peaks:
        _mark_peaks(ax, peaks, color)
    ax.legend(loc='lower left', fontsize=8.5, frameon=False)
    _note(ax, _settings_note(est) + f'; random error ε = {1 / math.sqrt(est.effective_averages):.2g}')
    return fig


def input_spectrum(est: SpectralEstimate, inp: Channel, peaks=(), title=None) -> Figure:
    """Fig 9: the input's one-sided auto-spectral density G_xx, (unit)²/Hz, with its random error.

    Parameters
    ----------
    est : SpectralEstimate
        The Welch estimate (:func:`truck_drivetrain.spectra.welch_estimate`).
    inp : Channel
        What the input is: name, unit, source (axis labels).
    peaks : sequence of Peak
        Strongest first (:func:`truck_drivetrain.spectra.find_peaks`); the first five are numbered.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    return _auto(est, est.Gxx, inp, _C_IN, peaks, 9, title)


def output_spectrum(est: SpectralEstimate, out: Channel, peaks=(), title=None) -> Figure:
    """Fig 10: the output's one-sided auto-spectral density G_yy, (unit)²/Hz, with its random error.

    Parameters
    ----------
    est : SpectralEstimate
        The Welch estimate (:func:`truck_drivetrain.spectra.welch_estimate`).
    out : Channel
        What the output is.
    peaks : sequence of Peak
        Strongest first (:func:`truck_drivetrain.spectra.find_peaks`); the first five are numbered.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    return _auto(est, est.Gyy, out, _C_OUT, peaks, 10, title)


def cross_spectrum(est: SpectralEstimate, inp: Channel, out: Channel, peaks=(), title=None) -> Figure:
    """Fig 11: |G_xy| ((unit_x)(unit_y)/Hz) with its random error, and its phase, deg.

    Parameters
    ----------
    est : SpectralEstimate
        The Welch estimate (:func:`truck_drivetrain.spectra.welch_estimate`).
    inp : Channel
        What the input is: name, unit, source (axis labels).
    out : Channel
        What the output is.
    peaks : sequence of Peak
        Strongest first (:func:`truck_drivetrain.spectra.find_peaks`); the first five are numbered.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, (ax, axp) = _figure(title or f'Fig. 11 — cross-spectral density of {inp.name} and {out.name}',
                             rows=2, heights=(2.2, 1))
    f = est.frequency_hz
    G = np.abs(est.Gxy)
    ax.plot(f[1:], _positive(G[1:]), color=_C_X, linewidth=1.1, label='|G_xy|')
    _band(ax, f[1:], G[1:], est.errors()['cross_spectrum'][1:], _C_X)
    ax.set_yscale('log')
    ax.set_ylabel(f'|G_xy|, {_paren(inp.unit)}·{_paren(out.unit)}/Hz')
    if peaks:
        _mark_peaks(ax, peaks, _C_X)
    ax.legend(loc='lower left', fontsize=8.5, frameon=False)
    axp.plot(f[1:], np.degrees(np.angle(est.Gxy[1:])), color=_C_X, linewidth=0.8)
    axp.set_ylim(-190, 190)
    axp.set_yticks([-180, -90, 0, 90, 180])
    axp.set_ylabel('phase, deg')
    _log_frequency_axis(axp, est)
    ax.tick_params(labelbottom=False)
    ax.set_xlabel('')
    _note(ax, _settings_note(est))
    return fig


def transfer_function(est: SpectralEstimate, inp: Channel, out: Channel, peaks=(), H_model=None,
                      modes=(), min_coherence: float = 0.5, model_label: str = 'model FRF',
                      H_reference=None, reference_label: str = 'model FRF, continuous time',
                      title=None) -> Figure:
    """Fig 12: |H1| and its phase, H2, the analytic FRF and the model's modes.

    H1 is drawn solid where γ² >= ``min_coherence`` (where it can be trusted)
    and faint elsewhere; H2 thin and dashed; the model's FRF ``H_model`` black,
    an optional second one ``H_reference`` (e.g. the continuous-time FRF next to
    the sampled, held-input one) grey and dashed; each mode of ``modes`` (dicts
    of :func:`~truck_drivetrain.spectra.mode_marks`) a dotted line labelled
    with its frequency and damping ratio.

    Parameters
    ----------
    est : SpectralEstimate
        The Welch estimate (:func:`truck_drivetrain.spectra.welch_estimate`).
    inp : Channel
        What the input is: name, unit, source (axis labels).
    out : Channel
        What the output is.
    peaks : sequence of Peak
        Strongest first (:func:`truck_drivetrain.spectra.find_peaks`); the first five are numbered.
    H_model : array_like of complex, optional
        The model FRF at ``est.frequency_hz``, (unit_y)/(unit_x).
    modes : sequence of dict
        Model modes to mark (frequency_hz, damping_ratio).
    min_coherence : float
        H1 is drawn solid where γ² reaches it.
    model_label : str
        Legend text of ``H_model``.
    H_reference : array_like of complex, optional
        A second model FRF, drawn dashed.
    reference_label : str
        Legend text of ``H_reference``.
    title : str, optional
        Replaces the default 'Fig. N — ...' title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, (ax, axp) = _figure(title or f'Fig. 12 — transfer function from {inp.name} to {out.name}',
                             rows=2, heights=(2.2, 1))
    f = est.frequency_hz[1:]
    H1, H2, g2 = est.H1[1:], est.H2[1:], est.coherence[1:]
    good = g2 >= min_coherence
    mag = _positive(np.abs(H1))
    ax.plot(f, mag, color=_C_H, linewidth=0.8, alpha=0.3)
    ax.plot(f, np.where(good, mag, np.nan), color=_C_H, linewidth=1.4,
            label=f'H1 = G_xy/G_xx (solid where γ² ≥ {min_coherence:g})')
    ax.plot(f, _positive(np.abs(H2)), color=_C_H, linewidth=0.7, linestyle='--', alpha=0.6,
            label='H2 = G_yy/G_yx')
    phase = np.degrees(np.angle(H1))
    axp.plot(f, phase, color=_C_H, linewidth=0.6, alpha=0.3)
    axp.plot(f, np.where(good, phase, np.nan), color=_C_H, linewidth=1.1)
    if H_reference is not None:
        Hr = np.asarray(H_reference)[1:]
        ax.plot(f, _positive(np.abs(Hr)), color='#8a8a8a', linewidth=0.9, linestyle=(0, (4, 2)),
                label=reference_label)
        axp.plot(f, np.degrees(np.angle(Hr)), color='#8a8a8a', linewidth=0.8, linestyle=(0, (4, 2)))
    if H_model is not None:
        Hm = np.asarray(H_model)[1:]
        ax.plot(f, _positive(np.abs(Hm)), color=_C_MODEL, linewidth=0.9, label=model_label)
        axp.plot(f, np.degrees(np.angle(Hm)), color=_C_MODEL, linewidth=0.8)
    ax.set_yscale('log')
    ax.set_ylabel(f'|H|, {_paren(out.unit)}/{_paren(inp.unit)}')
    for md in modes:
        fm = md['frequency_hz']
        if not f[0] <= fm <= f[-1]:
            continue
        for a in (ax, axp):
            a.axvline(fm, color='#7c7c7c', linestyle=':', linewidth=1.0, zorder=0)
        ax.text(fm, 0.015, f' {_fmt_hz(fm)} Hz, ζ = {md["damping_ratio"]:.2g}',
                transform=ax.get_xaxis_transform(), fontsize=7.5, va='bottom', ha='left',
                rotation=90, color='#4b4b4b')
    if peaks:
        _mark_peaks(ax, peaks, _C_H)
    ax.legend(loc='upper left', fontsize=8, frameon=True, framealpha=0.9, edgecolor='#cccccc')
    axp.set_ylim(-190, 190)
    axp.set_yticks([-180, -90, 0, 90, 180])
    axp.set_ylabel('phase, deg')
    _log_frequency_axis(axp, est)
    ax.tick_params(labelbottom=False)
    note = _settings_note(est)
    if modes:
        note += '; dotted: model modes'
    _note(ax, note)
    return fig


def paper_figures(t, x, y, est: SpectralEstimate, inp: Channel, out: Channel, peaks: dict | None = None,
                  H_model=None, modes=(), model_label: str = 'model FRF', H_reference=None,
                  reference_label: str = 'model FRF, continuous time') -> dict[int, Figure]:
    """All six figures (7-12) of a record, keyed by the paper's figure number.

    Parameters
    ----------
    t, x, y : array_like
        Sample times (s), input and output, for Fig 7.
    est : SpectralEstimate
        The Welch estimate of x -> y.
    inp, out : Channel
        What the input and the output are.
    peaks : dict, optional
        'input_autospectrum', 'output_autospectrum', 'cross_spectrum' and
        'transfer_function' mapped to lists of :class:`~truck_drivetrain.spectra.Peak`.
    H_model, H_reference : array_like of complex, optional
        Model FRFs for Fig 12 (see :func:`transfer_function`).
    modes : sequence of dict
        Model modes to mark in Fig 12.
    model_label, reference_label : str
        Their legend texts.

    Returns
    -------
    dict of int to Figure
    """
    peaks = peaks or {}
    return {
        7: time_histories(t, x, y, inp, out),
        8: coherence(est),
        9: input_spectrum(est, inp, peaks.get('input_autospectrum', ())),
        10: output_spectrum(est, out, peaks.get('output_autospectrum', ())),
        11: cross_spectrum(est, inp, out, peaks.get('cross_spectrum', ())),
        12: transfer_function(est, inp, out, peaks.get('transfer_function', ()), H_model, modes,
                              model_label=model_label, H_reference=H_reference,
                              reference_label=reference_label),
    }


def save(figures: dict[int, Figure], out_dir, formats=('png',), dpi: int = 130) -> dict[int, list[str]]:
    """Write each figure as ``out_dir/figNN_<what>.<format>``.

    Parameters
    ----------
    figures : dict of int to Figure
        By figure number (7-12).
    out_dir : str or Path
        Created if needed.
    formats : sequence of str
        'png', 'svg', 'pdf', ...
    dpi : int
        Resolution of raster formats, dots per inch.

    Returns
    -------
    dict of int to list of str
        The paths written, per figure.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[int, list[str]] = {}
    for number, fig in figures.items():
        stem = FIGURES.get(number, f'fig{number:02d}')
        paths[number] = []
        for fmt in formats:
            path = out_dir / f'{stem}.{fmt}'
            fig.savefig(path, dpi=dpi, format=fmt)
            paths[number].append(str(path))
    return paths


def shift_figure(t, gear, engine_speed, acceleration, *, clutch_slip=None, requested=None, events=(),
                 title: str = 'Gear shifts and launches') -> Figure:
    """Gear, engine speed, clutch slip, acceleration and jerk against time, each event shaded.

    Parameters
    ----------
    t : array_like
        Time, s.
    gear : array_like
        Gear engaged (0 in neutral or while changing).
    engine_speed : array_like
        rad/s (drawn in rpm).
    acceleration : array_like
        m/s²; the jerk is its backward difference, m/s³ (as :mod:`truck_drivetrain.comfort`).
    clutch_slip : array_like, optional
        rad/s; without it that axis says so.
    requested : array_like, optional
        The gear requested, drawn dashed over the gear engaged.
    events : sequence of dict
        Rows of :func:`truck_drivetrain.comfort.shift_metrics`: each span from ``t_start`` to
        ``t_end`` is shaded (upshifts blue, downshifts orange, launches green).
    title : str
        The figure's title.
    """
    t = np.asarray(t, dtype=float)
    a = np.asarray(acceleration, dtype=float)
    jerk = np.concatenate([[0.0], np.diff(a) / np.diff(t)]) if t.size > 1 else np.zeros_like(a)
    fig, axes = _figure(title, rows=5, heights=[1.0, 1.2, 1.0, 1.2, 1.0])
    fig.set_figheight(10.0)
    ax_g, ax_n, ax_s, ax_a, ax_j = axes
    ax_g.step(t, np.asarray(gear), where='post', color=_C_IN, linewidth=1.3, label='engaged')
    if requested is not None:
        ax_g.step(t, np.asarray(requested), where='post', color=_C_OUT, linewidth=1.0, linestyle='--',
                  label='requested')
        ax_g.legend(loc='upper left', fontsize=8, frameon=False)
    ax_g.set_ylabel('gear')
    ax_n.plot(*envelope(t, np.asarray(engine_speed, dtype=float) * 60.0 / (2 * math.pi)), color=_C_X,
              linewidth=1.0)
    ax_n.set_ylabel('engine speed (rpm)')
    if clutch_slip is not None:
        ax_s.plot(*envelope(t, np.asarray(clutch_slip, dtype=float)), color=_C_H, linewidth=1.0)
    else:
        _note(ax_s, 'no clutch slip recorded')
    ax_s.set_ylabel('clutch slip (rad/s)')
    ax_a.plot(*envelope(t, a), color=_C_OUT, linewidth=1.0)
    ax_a.set_ylabel('acceleration (m/s²)')
    ax_j.plot(*envelope(t, jerk), color=_C_MODEL, linewidth=0.8)
    ax_j.set_ylabel('jerk (m/s³)')
    ax_j.set_xlabel('time (s)')
    colours = {'upshift': '#93c5fd', 'downshift': '#fdba74', 'launch': '#86efac'}
    for ev in events:
        t0, t1 = ev.get('t_start'), ev.get('t_end')
        if t0 is None or t1 is None or not (math.isfinite(t0) and math.isfinite(t1)):
            continue
        for i, ax in enumerate(axes):
            ax.axvspan(t0, t1, color=colours.get(ev.get('kind'), '#d4d4d4'), alpha=0.35, linewidth=0,
                       label=None)
    return fig
