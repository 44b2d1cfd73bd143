"""`truck-drivetrain modes`: natural frequencies, damping ratios and mode shapes."""
from __future__ import annotations

import json

import numpy as np

from ..errors import InputError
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
    p.add_argument('--gear', type=int, default=None, metavar='N',
                   help="the modes in gear N of the gearbox tables (gearbox_i1..3 of --config), the clutch "
                        'locked; 0: neutral')
    p.add_argument('--json', action='store_true',
                   help='print a JSON list of {frequency_hz, damping_ratio, shape, joints, kind}')
    p.set_defaults(func=run)


def run(args) -> int:
    params = params_from_args(args)
    if args.gear is not None:
        if not params.gearbox_i1:
            raise InputError(f'--gear {args.gear}: the parameters have no gearbox tables (gearbox_i1, '
                             'gearbox_i2, gearbox_i3); give a --config with them, e.g. config/amt12.yaml')
        params = params.replace(gear=args.gear)   # refuses a gear out of range
    model = DrivetrainModel(params, args.model)
    modes = model.modes()
    # with backlash the modes are those of one contact state: the play closed (inside it the half
    # shafts carry nothing and the driveline splits in two); an engine lag adds its real pole
    state = contact_state(model)
    gb = model.gearbox
    if gb is not None:
        g = gb.gear
        if g:
            row = [gb.ratio(s, g) for s in range(len(gb.stages))]
            said = (f'gear {g}: ' + ' x '.join(f'{st.name} {r:g}' for st, r in zip(gb.stages, row))
                    + f' = {np.prod(row):.4g} (total with i4: {model.speed_ratio:.4g})')
        else:
            said = 'gear 0 (neutral): the main stage carries nothing, the driveline splits there'
        state = f'{said}; {state}' if state else said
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
