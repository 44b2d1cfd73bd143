"""`truck-drivetrain modes`: natural frequencies, damping ratios and mode shapes."""
from __future__ import annotations

import json

from ..model import DrivetrainModel
from .common import add_model_options, params_from_args


def contact_state(model: DrivetrainModel) -> str:
    """What state the modes of ``model`` are of, with backlash or friction clutches ('' without)."""
    said = []
    for el, _ in model.dead_zones:
        said.append(f"contact state: play closed (backlash {el.play:g} rad at '{el.name}'; inside the play "
                    'it carries no torque and these modes do not apply)')
    if model.clutches:
        names = ', '.join(f"'{el.name}'" for el, _ in model.clutches)
        said.append(f'clutch state: every friction clutch locked ({names}); while one slips the '
                    'driveline splits there and these modes do not apply')
    return '; '.join(said)


def register(sub):
    p = sub.add_parser('modes', help="the linearised model's modes, lowest first",
                       description="Natural frequencies (Hz), damping ratios and mode shapes of the "
                                   "linearised model, lowest first. Shapes are angle amplitudes per "
                                   "joint, the largest 1.")
    add_model_options(p)
    p.add_argument('--json', action='store_true',
                   help='print a JSON list of {frequency_hz, damping_ratio, shape, joints, kind}')
    p.set_defaults(func=run)


def run(args) -> int:
    model = DrivetrainModel(params_from_args(args), args.model)
    modes = model.modes()
    # with backlash the modes are those of one contact state: the play closed (inside it the half
    # shafts carry nothing and the driveline splits in two); an engine lag adds its real pole
    state = contact_state(model)
    if args.json:
        out = [dict(m.as_dict(model.joints), **({'contact_state': state} if state else {})) for m in modes]
        print(json.dumps(out, indent=2))
        return 0
    print(f"modes of the '{args.model}' model ({len(model.joints)} inertias: {', '.join(model.joints)})")
    if state:
        print(f'  {state}')
    print(f"{'frequency Hz':>13} {'damping ratio':>14}  {'kind':<12} largest amplitudes")
    for m in modes:
        order = sorted(range(len(m.shape)), key=lambda k: -abs(m.shape[k]))[:3]
        big = ', '.join(f'{model.joints[k]} {m.shape[k]:+.2f}' for k in order)
        print(f'{m.frequency_hz:13.4f} {m.damping_ratio:14.5f}  {m.kind:<12} {big}')
    return 0
