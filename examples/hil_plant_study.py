"""What the comfort law achieves on the HIL plant, offline, with only what an ECU sees (measured).

The plant of issue 10's closed-loop target: `series`, backlash 0.01 rad,
engine_lag 0.1 s, engine_delay 0.02 s, a 60-tooth wheel-speed sensor (the
flywheel speed exact: engine_speed_teeth 0), 100 Hz. The controller gets
only sensors/speeds (truck_drivetrain.sensors.Sensors, as the node
publishes them) and its own commands. The driver: 150 N·m rolling at
1 m/s, a tip-in to 825 N·m at 2 s, a tip-out to engine braking (-150 N·m)
at 6 s, which crosses the play, and back to 150 N·m at 9 s.

Runs, each on the node's Stepper (the same physics bit for bit):
- open loop: the request as the command;
- rate limit only (the law with k_d = 0): a slow traversal of the play and of the torque change;
- the full law (truck_drivetrain.controllers.ComfortControlLaw): rate limit + damper on
  Δω = ω1 − i·ω11 from the measured speeds;
- the full law on the true speeds (what the sensor costs).

Prints, per run: ISO 2631-1 Wd-weighted a_w over 1-14 s, its reduction
against open loop, the speed gain against open loop's, the peak jerk
(|da/dt|, 100 Hz differences) in the 0.5 s after each play crossing, and
the contact changes.

    python examples/hil_plant_study.py [--k-d 100] [--rate-limit 1000]
"""
from __future__ import annotations

import argparse

import numpy as np

from truck_drivetrain import comfort
from truck_drivetrain.controllers import ComfortControlLaw, speed_ratio
from truck_drivetrain.params import Params
from truck_drivetrain.run import Run
from truck_drivetrain.stepper import Stepper

PLANT = dict(backlash=0.01, engine_lag=0.1, engine_delay=0.02, wheel_speed_teeth=60, sensors=True)
RATE, DURATION, WINDOW = 100.0, 14.0, (1.0, 14.0)


def driver(t: float) -> float:
    return 825.0 if 2.0 <= t < 6.0 else (-150.0 if 6.0 <= t < 9.0 else 150.0)


def run(law: ComfortControlLaw | None, true_speeds: bool = False) -> dict:
    st = Stepper(Params(**PLANT), Run(model='series', initial_speed=1.0, initial_torque=150.0, duration=0.0))
    m = st.model
    n, w, f = m.n, m.wheel, m.flywheel
    N = int(DURATION * RATE)
    out = {k: np.empty(N) for k in ('a', 'v', 'theta', 'cmd')}
    for k in range(N):
        t = k / RATE
        x = st.x
        a = st.acceleration(0.0)
        meas = st.sensors.measure([st.stamp_ns], [x[w]], [x[f]], [x[n + w]], [x[n + f]], [a])
        w1, w11 = (x[n + f], x[n + w]) if true_speeds else (meas.engine_speed[0], meas.wheel_speed[0])
        u = driver(t) if law is None else law.update(t, driver(t), w1, w11)
        out['a'][k], out['v'][k], out['theta'][k], out['cmd'][k] = a, m.speed(x), m.twist(x), u
        st.advance(u)
    out['t'] = np.arange(N) / RATE
    out['contacts'] = st.plant.contact_changes
    return out


def summary(r: dict, ref: dict | None) -> str:
    aw = comfort.metrics(r['t'], r['a'], window=WINDOW)['a_w']
    gain = r['v'][-1] - r['v'][0]
    alpha = PLANT['backlash'] / 2
    closed = np.abs(r['theta']) > alpha
    crossings = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1     # the play closing: the clunk
    jerk = np.abs(np.diff(r['a'])) * RATE
    peak = max((jerk[c:c + 50].max() for c in crossings), default=0.0)
    text = f'a_w {aw:.4f} m/s²'
    if ref is not None:
        aw0 = comfort.metrics(ref['t'], ref['a'], window=WINDOW)['a_w']
        text += f' ({100 * (1 - aw / aw0):+.1f} % reduction), speed gain {100 * gain / (ref["v"][-1] - ref["v"][0]):.1f} %'
    return text + f' of open loop; peak jerk at the clunks {peak:.2f} m/s³; {r["contacts"]} contact changes'


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--k-d', type=float, default=100.0)
    ap.add_argument('--rate-limit', type=float, default=1000.0)
    ap.add_argument('--play-band', type=float, default=40.0,
                    help='N·m either side of --play-torque crossed at --play-rate (default 40)')
    ap.add_argument('--play-rate', type=float, default=150.0, help='N·m/s inside the band (default 150)')
    ap.add_argument('--play-torque', type=float, default=10.0,
                    help='N·m at which the driveline carries no load (default 10: the rolling resistance)')
    args = ap.parse_args(argv)
    from truck_drivetrain.model import DrivetrainModel
    i = speed_ratio(DrivetrainModel(Params(), 'series'))
    def law(k_d, band=0.0):
        return ComfortControlLaw(i, k_d=k_d, rate_limit=args.rate_limit, torque_min=-300.0, torque_max=900.0,
                                 play_band=band, play_rate=args.play_rate, play_torque=args.play_torque)
    ref = run(None)
    print(f'{"open loop":>28}: {summary(ref, None)}')
    for name, r in ((f'rate limit {args.rate_limit:g} N·m/s', run(law(0.0))),
                    (f'+ play band ±{args.play_band:g} N·m', run(law(0.0, args.play_band))),
                    (f'+ damper k_d {args.k_d:g} (sensors)', run(law(args.k_d))),
                    (f'+ damper k_d {args.k_d:g} (true)', run(law(args.k_d), true_speeds=True))):
        print(f'{name:>28}: {summary(r, ref)}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
