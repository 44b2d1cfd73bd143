"""`truck-drivetrain paper`: the paper's scenario end to end.

Simulate the 150 -> 825 -> 150 N·m pulse (40.96 s at 1 ms, recorded at 100 Hz),
record it, list the modes, analyse the recording (spectra, coherence, transfer
function, Figs 7-12), and print where everything is.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..model import DrivetrainModel
from ..run import Run
from ..simulation import record
from .common import add_model_options, params_from_args


def register(sub):
    p = sub.add_parser('paper', help="the paper's scenario: simulate, record, modes, analyse, report",
                       description="Run the paper's scenario end to end and write the recording, the "
                                   'modes, report.json, spectra.csv and the plots of Figs 7-12.')
    add_model_options(p)
    p.add_argument('--out', default='results/paper', metavar='DIR',
                   help='output directory (default results/paper)')
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    params = params_from_args(args)
    run = Run(model=args.model)
    bag = out / 'paper.mcap'
    summary = record(run, bag, params=params)
    print(f"simulated the paper scenario: {summary['records']} samples at {run.rate:g} Hz over "
          f"{summary['simulated_s']:g} s ({run.model} model, {run.integrator} at {run.step * 1e3:g} ms) "
          f"in {summary['wall_s']:.2f} s")
    print(f'recording:  {bag}')

    model = DrivetrainModel(params, args.model)
    modes = model.modes()
    modes_path = out / 'modes.json'
    modes_path.write_text(json.dumps([m.as_dict(model.joints) for m in modes], indent=2) + '\n')
    shown = ', '.join(f'{m.frequency_hz:.4g} Hz (ζ {m.damping_ratio:.3g})' for m in modes[:6])
    print(f'modes:      {modes_path}  [{shown}]')

    try:
        from ..analysis import run_report
    except ImportError:
        print('analysis:   not available in this build')
        return 0
    report = run_report(bag, out)
    for name, path in report.get('files', {}).items():
        print(f'{name + ":":<11} {path}')
    peaks = report.get('peaks_hz', {})
    if peaks:
        print('peaks (Hz): ' + '; '.join(f'{k} {", ".join(f"{f:.4g}" for f in v[:3])}'
                                         for k, v in peaks.items()))
    return 0
