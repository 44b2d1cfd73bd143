"""`truck-drivetrain analyse RUN.mcap --out DIR`: spectra, coherence, transfer function, Figs 7-12."""
from __future__ import annotations

import argparse
import math
import sys

# Kept here rather than imported: every `truck-drivetrain` call builds all parsers, and
# truck_drivetrain.analysis pulls in scipy.signal (about a second). test_analyse checks they agree.
DEFAULT_INPUT = '/engine/torque_applied'
DEFAULT_OUTPUT = '/vehicle/acceleration'
RESAMPLE_METHODS = ('auto', 'linear', 'hold')
DETRENDS = ('constant', 'linear', 'none')

EPILOG = """\
signals: TOPIC (its one obvious numeric field: data of a Float64, accel.linear.x
of an AccelStamped) or TOPIC:FIELD, a dotted path with list items by index or,
for a JointState, by joint name: /drivetrain/joint_states:velocity[wheel].
Two signals at different rates are put on one uniform grid (the faster one's).

writes DIR/report.json, DIR/spectra.csv and DIR/fig07..fig12_*.png, and prints
their paths.

exit codes:
  0  report written; also for a bag truncated mid-chunk (a crashed recorder):
     what is complete is analysed and a warning on stderr says how much was lost
  2  bad input, one line on stderr: a missing or non-MCAP file, a missing topic
     or field (the ones that exist are listed), a record shorter than one
     segment, bad settings
  1  an unexpected failure (a traceback: please report it)
"""


def _window(text: str):
    """'hann' or 'tukey,0.25' (a scipy.signal window with its parameters)."""
    name, *args = [p.strip() for p in text.split(',')]
    if not args:
        return name
    try:
        return (name, *(float(a) for a in args))
    except ValueError:
        raise argparse.ArgumentTypeError(f"window '{text}': parameters after the name must be "
                                         "numbers, e.g. tukey,0.25") from None


def _model_choice(text: str) -> str:
    # auto, none, or any variant the package can find (built in, registered, by import path)
    if text in ('auto', 'none'):
        return text
    from .common import _variant   # the model only when a variant is named: parsers stay light
    return _variant(text)


def _int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    return v


def register(sub):
    p = sub.add_parser(
        'analyse', help='spectra, coherence, transfer function and Figs 7-12 of a recording',
        description='Analyse an input -> output pair of an MCAP recording (any rosbag2 MCAP): '
                    'auto- and cross-spectral densities, coherence, H1/H2 with random errors, '
                    "peaks, the model's FRF and modes, and the paper's Figs 7-12.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', metavar='RUN.mcap', help='the recording')
    p.add_argument('--input', default=DEFAULT_INPUT, metavar='TOPIC[:FIELD]',
                   help=f'input signal x (default {DEFAULT_INPUT})')
    p.add_argument('--output', default=DEFAULT_OUTPUT, metavar='TOPIC[:FIELD]',
                   help=f'output signal y (default {DEFAULT_OUTPUT})')
    p.add_argument('--segment', type=_int, default=1024, metavar='N',
                   help='samples per Welch segment (default 1024; bins fs/N apart)')
    p.add_argument('--overlap', type=float, default=0.5, metavar='FRACTION',
                   help='overlap of consecutive segments, 0 <= f < 1 (default 0.5)')
    p.add_argument('--window', type=_window, default='hann',
                   help="scipy.signal window: hann (default), hamming, boxcar, 'tukey,0.25', ...")
    p.add_argument('--detrend', choices=DETRENDS, default='constant',
                   help='removed from each segment before its FFT (default constant: the mean)')
    p.add_argument('--paper-settings', action='store_true',
                   help="the paper's analysis: 4096-point segments without overlap (its 4096 points "
                        'at 0.01 s as one segment, 0.0244 Hz bins); overrides --segment/--overlap')
    p.add_argument('--rate', type=float, default=None, metavar='HZ',
                   help="resampling grid rate (default: the faster signal's own rate)")
    p.add_argument('--resample', choices=RESAMPLE_METHODS, default='auto',
                   help='how off-grid samples are put on the grid: linear, hold (zero-order), or '
                        'auto (hold for engine/torque and engine/throttle commands, else linear)')
    p.add_argument('--model', type=_model_choice, default='auto', metavar='auto|none|paper|series|MODULE:NAME',
                   help="model whose FRF and modes are overlaid on H1: auto (the bag's own variant, "
                        "for engine torque -> vehicle acceleration), none, paper, series, or a variant of "
                        "your own as 'package.module:NAME'")
    p.add_argument('--config', metavar='YAML', default=None,
                   help='truck parameters for the model (ROS 2 params format; default Table 1)')
    p.add_argument('--frf', choices=('auto', 'held', 'continuous'), default='auto',
                   help='model FRF: held (torque held over each sample, as the simulator applies '
                        'it), continuous, or auto (held for the torque topics)')
    p.add_argument('--peaks', type=_int, default=5, metavar='N',
                   help='peaks listed per spectrum (default 5)')
    p.add_argument('--svg', action='store_true', help='also write each figure as SVG')
    p.add_argument('--no-plots', action='store_true', help='skip the figures')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory (created)')
    p.set_defaults(func=run)


def run(args) -> int:
    from ..analysis import AnalysisError, run_report
    from ..cli import InputError
    from ..spectra import SpectrumError

    params = None
    if args.config:
        from ..params import load_params
        params = load_params(args.config)
    if args.peaks < 1:
        raise InputError(f'--peaks {args.peaks}; expected a whole number >= 1')
    try:
        report = run_report(
            args.bag, args.out, args.input, args.output, args.segment, args.overlap, args.window,
            detrend=args.detrend, paper_settings=args.paper_settings, rate=args.rate,
            resample=args.resample, model=args.model, params=params, frf=args.frf,
            plots=not args.no_plots, formats=('png', 'svg') if args.svg else ('png',),
            n_peaks=args.peaks)
    except (AnalysisError, SpectrumError) as exc:
        raise InputError(str(exc)) from None
    for w in report.get('warnings', []):
        print(f'truck-drivetrain analyse: warning: {w}', file=sys.stderr)
    print(_summary(report))
    return 0


def _summary(report: dict) -> str:
    inp, out = report['input'], report['output']
    lines = [
        f"{inp['topic']}:{inp['field']} -> {out['topic']}:{out['field']}: {report['n_samples']} samples "
        f"at {report['sample_rate_hz']:g} Hz ({report['duration_s']:.4g} s), {report['segment']}-point "
        f"{report['window'] if isinstance(report['window'], str) else report['window'][0]} segments, "
        f"{report['averages']} averages, bins {report['bias_resolution_hz']:.4g} Hz, "
        f"auto-spectrum random error {report['random_error']['autospectrum']:.2g}",
    ]
    names = {'input_autospectrum': 'input spectrum', 'output_autospectrum': 'output spectrum',
             'cross_spectrum': 'cross-spectrum', 'transfer_function': 'transfer function'}
    for key, label in names.items():
        fs = report['peaks_hz'].get(key) or []
        lines.append(f"  {label + ' peaks:':<26}{', '.join(f'{f:.4g}' for f in fs) or '-'} Hz")
    coh = report['coherence']
    fmt = (lambda v: '-' if v is None else f'{v:.3f}')
    lines.append(f"  {'mean coherence:':<26}{fmt(coh['mean_below_5_hz'])} below 5 Hz, "
                 f"{fmt(coh['mean_above_5_hz'])} above")
    model = report.get('model')
    if model:
        ag = model['agreement']
        if ag['bins']:
            label = f"  {'model (' + model['variant'] + ', ' + model['frf'] + ' FRF):':<26}"
            text = (f"H1 off by {100 * ag['median_gain_error']:.2g} % in gain, "
                    f"{math.degrees(ag['median_phase_error_rad']):.2g}° in phase (medians)")
            if ag['within'] is not None:
                text += f", within {ag['k']:g}σ in {ag['within']}/{ag['bins']} bins"
            lines.append(label + text + f" where γ² > {ag['min_coherence']:g}")
    for name, path in report['files'].items():
        lines.append(f"{name + ':':<10}{path}")
    return '\n'.join(lines)
