"""Shift comfort with and without the comfort controller, offline on the amt12 plant: a ratio per shift.

The drive of ``truck-drivetrain drive`` without DDS: the plant's hybrid
engine (config/amt12.yaml, ``series``) stepped 10 ms at a time with the
driver (``Driver``), the AMT (``Amt``) and, for the run "with", the comfort
law (``ComfortControlLaw`` set as ``drive --comfort`` sets the node:
COMFORT_THROUGH_SHIFTS and COMFORT_ENGAGEMENT) in the loop. Sensors are the
true flywheel and wheel speeds, the gear is the engine's ``engaged_gear``,
the clutch's slip and torque those of the state just published (what
``drivetrain/clutch`` carries). Both runs are scored by
``comfort.shift_metrics``; the baseline is the run without the controller,
in this same process.

Printed: per shift the peak jerk and shift time without -> with and their
ratio; over the upshifts and downshifts the peak jerk's mean and max and the
shift time's mean, with their ratios; the same without the range changes
(6 <-> 7: the plant synchronises the range stage first; before the AMT
shifted the range via neutral, the range stage released first under the
controller's smooth ramp-down and its synchroniser's torque held the main
stage in, 6.4 s, docs/comfort.md); and the largest jerk before the new gear
engages (the torque cut, the stages' release, the synchronisers: what no
torque after the engagement can change). Target of issue 18: peak jerk
-40 % or better, shift time +20 % at most.

    python bench/bench_shift_comfort.py [--profile SPEED.csv | --seconds 45] [--no-match]
    python bench/bench_shift_comfort.py --profile builtin --seconds 230   # with its braking downshifts

Without --profile: 0,0 / 2,0 / 32,12 / 45,12 m/s (a launch and upshifts 1 -> 8)
over --seconds. A drive of 45 s takes about 10 s per run here.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from truck_drivetrain import comfort
from truck_drivetrain.amt import Amt, AmtSensors, AmtSettings
from truck_drivetrain.commands.drive import (BRAKE_TORQUE_NM, COMFORT_ENGAGEMENT, COMFORT_THROUGH_SHIFTS,
                                             truck_parameters)
from truck_drivetrain.controllers import ComfortControlLaw, gear_ratios
from truck_drivetrain.driver import Driver, builtin_drive, load_profile
from truck_drivetrain.params import load_params
from truck_drivetrain.run import Run
from truck_drivetrain.stepper import Stepper

AMT12 = Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml'
RANGE = {(6, 7), (7, 6)}


def law_settings(params_file, match: bool = True) -> dict:
    """The ComfortControlLaw keywords of comfort_controller as ``drive --comfort`` sets it."""
    p = load_params(params_file)
    know = truck_parameters(str(params_file))
    kw = {k: v for k, v in COMFORT_THROUGH_SHIFTS.items() if k != 'clutch_state'}
    if match:
        kw.update({k: v for k, v in COMFORT_ENGAGEMENT.items() if k != 'clutch_command'},
                  engine_inertia=know['I_z'], clutch_capacity=know['clutch_torque_nm'])
    return dict(kw, torque_max=float(p.M_emax),
                ratios=gear_ratios(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4))


def drive(profile, duration: float, law: ComfortControlLaw | None, params_file=AMT12, via: bool = True):
    """The loop of the module docstring; (signals, shift_metrics rows).

    ``via``: the main stage's report given to the AMT (a range change via neutral); False: not
    (the range shifted directly, as before the AMT took it).
    """
    # the drive's simulator has the service brake (amt12.yaml does not): without it the built-in
    # drive's stop does not brake, and none of its downshifts happens
    p = load_params(params_file).replace(brake_torque_nm=BRAKE_TORQUE_NM)
    st = Stepper(p, Run(model='series', duration=duration, start_at_rest=True))
    eng, n, spr = st.engine, st.n, st.spr
    amt = Amt(AmtSettings.from_stages(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4))
    drv = Driver(profile)
    x = eng.z[:2 * n].copy()
    slip, torque = 0.0, 0.0      # what drivetrain/clutch published with the state
    cols = {c: [] for c in ('t', 'gear', 'requested', 'w_e', 'w_w', 'slip', 'a', 'clutch_torque')}
    for k in range(int(round(duration * 100))):
        t = k * 0.01
        w_e, w_d, w_w = float(x[n]), float(x[n + 1]), float(x[2 * n - 1])
        ge = int(eng.engaged_gear)
        # what drivetrain/gearbox reports with the state: the gear asked for, the main stage engaged
        _, req, engaged, _ = st.gearbox_state()
        dc = drv.step(t, w_w, ge == 0 and int(req) != 0)
        cmd = amt.step(t, AmtSensors(w_e, w_w, dc.pedal, ge, main_engaged=bool(engaged[1]) if via else None))
        m_e, clutch = cmd.engine_torque, cmd.clutch
        if law is not None:
            m_e = law.update(t, m_e, w_e, w_w, ge, clutch_slip=slip, clutch_torque=torque,
                             clutch_request=clutch)
            clutch = law.clutch_command
        values = {'clutch': clutch, 'gear': cmd.gear, 'brake': dc.brake}
        u = np.array([[values[name]] * spr for name in eng.inputs], float)
        b = eng.run(np.full(spr, m_e), spr, u)
        x = eng.z[:2 * n].copy()
        slip, torque = float(x[n] - x[n + 1]), float(b.clutch_torque[0, 0])
        for c, v in zip(cols, (t, ge, cmd.gear, w_e, w_w, w_e - w_d,
                               float(b.acceleration[0]), torque)):
            cols[c].append(v)
    r = {c: np.array(v) for c, v in cols.items()}
    rows = comfort.shift_metrics(r['t'], r['gear'], r['w_e'], r['w_w'], r['a'], requested=r['requested'],
                                 clutch_slip=r['slip'], clutch_torque=r['clutch_torque'])
    return r, rows


def before_engagement(r, row) -> float:
    """The largest |jerk| from the shift's start to the new gear's engagement, m/s³."""
    t = r['t']
    sel = (t >= row['t_start']) & (t < row['t_engaged'])
    j = np.abs(np.diff(r['a'], prepend=r['a'][0])) / 0.01
    return float(j[sel].max()) if sel.any() else float('nan')


def summary(rows, keep=lambda row: True):
    sh = [x for x in rows if x['kind'] != 'launch' and x['complete'] and keep(x)]
    pj = np.array([x['peak_jerk'] for x in sh])
    st = np.array([x['shift_time_s'] for x in sh])
    return len(sh), float(pj.mean()), float(pj.max()), float(st.mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--profile', help="speed CSV time_s,speed_mps (or 'builtin')")
    ap.add_argument('--seconds', type=float, default=45.0)
    ap.add_argument('--no-match', action='store_true', help='the comfort controller without the matched '
                    'engagement (COMFORT_THROUGH_SHIFTS only)')
    args = ap.parse_args(argv)
    if args.profile == 'builtin':
        prof = builtin_drive()
    elif args.profile:
        prof = load_profile(args.profile)
    else:
        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / 'p.csv'
            f.write_text('time_s,speed_mps\n0,0\n2,0\n32,12\n45,12\n')
            prof = load_profile(str(f))
    ra, a = drive(prof, args.seconds, None)
    rb, b = drive(prof, args.seconds, ComfortControlLaw(**law_settings(AMT12, not args.no_match)))
    print(f'{"event":>10} | peak jerk without -> with, m/s³ | ratio | shift time, s | ratio | '
          'before engagement without -> with')
    for x, y in zip(a, b):
        name = 'launch' if x['kind'] == 'launch' else f"{x['from_gear']}->{x['to_gear']}"
        same = (x['kind'], x['from_gear'], x['to_gear']) == (y['kind'], y['from_gear'], y['to_gear'])
        print(f"{name:>10} | {x['peak_jerk']:6.2f} -> {y['peak_jerk']:6.2f} | {y['peak_jerk'] / x['peak_jerk']:5.2f} | "
              f"{x['shift_time_s']:5.2f} -> {y['shift_time_s']:5.2f} | {y['shift_time_s'] / x['shift_time_s']:5.2f} | "
              f"{before_engagement(ra, x):6.2f} -> {before_engagement(rb, y):6.2f}"
              + ('' if same else '  (not the same event)'))
    for title, keep in (('all shifts', lambda x: True),
                        ('without the range changes', lambda x: (x['from_gear'], x['to_gear']) not in RANGE)):
        na, pma, pxa, sa = summary(a, keep)
        nb, pmb, pxb, sb = summary(b, keep)
        print(f'{title} ({na} -> {nb}): peak jerk mean {pma:.2f} -> {pmb:.2f} (ratio {pmb / pma:.2f}), '
              f'max {pxa:.2f} -> {pxb:.2f} (ratio {pxb / pxa:.2f}); shift time mean {sa:.2f} -> {sb:.2f} s '
              f'(ratio {sb / sa:.2f}); target: ratio <= 0.60 in peak jerk, <= 1.20 in shift time')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
