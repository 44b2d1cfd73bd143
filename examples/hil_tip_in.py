"""A worked HIL loop: simulator + torque_profile (tip-in/tip-out) + comfort_controller, with and without.

Runs two experiments over real DDS on this machine, each with the
simulator in lockstep (the ``series`` model, 100 Hz), recorded to MCAP:

open loop     torque_profile --engine/torque--> simulator
closed loop   torque_profile --driver/torque--> comfort_controller --engine/torque--> simulator
                                  drivetrain/joint_states <----------------------'

The driver tips in from 150 to 825 N·m at 5 s and out at 8 s. Each bag is
analysed (ISO 2631-1 Wd comfort metrics, speed gain, response time); the
comparison is one figure (``comparison.png``) and one table
(``comparison.md``, also printed) in ``--out``.

    python examples/hil_tip_in.py [--out examples/output] [--k-d 100] [--rate-limit 1000]

Uses the ROS_DOMAIN_ID of the environment (set one of your own if others
share the network). ``--offline`` does the same two runs without ROS
(:func:`truck_drivetrain.controllers.simulate_loop`, the same numbers to
the bit) for a machine without DDS.

``--plant`` runs both on the HIL plant of issue 10 (docs/plant.md): backlash
0.01 rad, engine_lag 0.1 s, engine_delay 0.02 s and a 60-tooth wheel-speed
sensor, and the controller then sees only what an ECU has: its input
``drivetrain/joint_states`` is remapped to ``sensors/speeds`` (joints
``wheel`` and ``flywheel``, toothed-wheel speeds). The figure gains θ, the
half-shaft twist, against the play.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from truck_drivetrain import comfort
from truck_drivetrain.controllers import ComfortControlLaw, simulate_loop
from truck_drivetrain.manoeuvres import build
from truck_drivetrain.model import DrivetrainModel

DURATION = 14.0          # s of simulated time
WINDOW = (4.0, 14.0)     # s: the evaluation window, tip-in to settled
RATE = 100.0             # Hz: simulator publish rate = controller rate
#: The HIL plant of issue 10's closed-loop target (docs/plant.md).
PLANT = {'backlash': 0.01, 'engine_lag': 0.1, 'engine_delay': 0.02, 'wheel_speed_teeth': 60, 'sensors': True}


def _node(name, params, remaps=None, log=None):
    args = [sys.executable, '-m', f'truck_drivetrain.nodes.{name}', '--ros-args']
    for k, v in params.items():
        text = ('true' if v else 'false') if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)
        args += ['-p', f'{k}:={text}']
    for a, b in (remaps or {}).items():
        args += ['-r', f'{a}:={b}']
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)


def run_dds(bag: Path, controller: dict | None, logdir: Path, plant: bool = False) -> None:
    """One lockstep experiment over DDS, recorded to ``bag``."""
    if bag.exists():
        bag.unlink()
    logs = []
    procs = []
    try:
        def start(name, params, remaps=None):
            log = open(logdir / f'{bag.stem}-{name}.log', 'w')
            logs.append(log)
            procs.append(_node(name, params, remaps, log))
        start('simulator', {'model': 'series', 'clock_mode': 'lockstep', 'publish_rate': RATE,
                            'duration': DURATION, 'record_path': str(bag), **(PLANT if plant else {})})
        if controller is not None:
            # with the plant the controller reads the sensors, not the true state
            start('comfort_controller', {**controller, 'pair_driver': True},
                  {'drivetrain/joint_states': 'sensors/speeds'} if plant else None)
        start('torque_profile', {'manoeuvre': 'tip_in_out', 't_on': 5.0, 't_off': 8.0,
                                 'rate': RATE, 'use_sim_time': True},
              {'engine/torque': 'driver/torque'} if controller is not None else None)
        rc = procs[0].wait(timeout=120)
        if rc != 0:
            raise RuntimeError(f'simulator exited {rc}; see {logdir}')
    finally:
        for p in procs[:0:-1] + procs[:1]:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        for log in logs:
            log.close()


def from_bag(bag: Path) -> dict:
    from truck_drivetrain.recording import read_signal
    a = read_signal(bag, '/vehicle/acceleration')
    w11 = read_signal(bag, '/drivetrain/joint_states:velocity[wheel]')
    tq = read_signal(bag, '/engine/torque_applied')
    r_d = DrivetrainModel(variant='series').params.r_d
    out = {'t': a.t, 'acceleration': a.values, 'speed': r_d * w11.values, 'torque': tq.values}
    try:
        out['theta'] = read_signal(bag, '/drivetrain/backlash:position[half_shafts]').values
    except Exception:   # no backlash in this run
        pass
    return out


def evaluate(run: dict) -> dict:
    """The comparison's numbers for one run (SI)."""
    t, a, v = run['t'], run['acceleration'], run['speed']
    m = comfort.metrics(t, a, window=WINDOW)
    aw = comfort.ComfortMeter(RATE).update(a)
    sel = (t >= WINDOW[0]) & (t < WINDOW[1])
    seg = aw[sel] - aw[sel].mean()
    before = a[(t >= 4.0) & (t < 5.0)].mean()
    level = a[(t >= 7.0) & (t < 8.0)].mean()
    rise = t[(t >= 5.0) & (a >= before + 0.9 * (level - before))]
    return {'a_w': float(np.sqrt(np.mean(seg ** 2))), 'mtvv': m['mtvv'], 'vdv': m['vdv'],
            'peak_jerk': m['peak_jerk'], 'rms_jerk': m['rms_jerk'],
            'speed_gain': float(v[sel][-1] - v[sel][0]),
            't90': float(rise[0] - 5.0) if rise.size else float('nan')}


def table(ol: dict, cl: dict, label: str) -> str:
    rows = [('Wd-weighted r.m.s. a_w, 4-14 s, mean removed', 'a_w', 'm/s²', '{:.4f}'),
            ('MTVV (1 s running r.m.s.)', 'mtvv', 'm/s²', '{:.4f}'),
            ('VDV', 'vdv', 'm/s^1.75', '{:.4f}'),
            ('peak jerk (unweighted)', 'peak_jerk', 'm/s³', '{:.2f}'),
            ('r.m.s. jerk', 'rms_jerk', 'm/s³', '{:.3f}'),
            ('speed gain over 4-14 s', 'speed_gain', 'm/s', '{:.4f}'),
            ('time to 90 % of the tip-in acceleration', 't90', 's', '{:.2f}')]
    out = [f'| {label} | unit | open loop | comfort_controller | change |', '|---|---|---|---|---|']
    for text, key, unit, fmt in rows:
        change = (cl[key] / ol[key] - 1) * 100 if ol[key] else float('nan')
        out.append(f'| {text} | {unit} | {fmt.format(ol[key])} | {fmt.format(cl[key])} | {change:+.1f} % |')
    return '\n'.join(out)


def figure(ol: dict, cl: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    driver = build('tip_in_out')
    rows = 5 if 'theta' in ol else 4
    fig, ax = plt.subplots(rows, 1, figsize=(9, 2.5 * rows), sharex=True)
    for run, label, style in ((ol, 'open loop', '-'), (cl, 'comfort_controller', '-')):
        t = run['t']
        ax[0].plot(t, run['torque'], style, label=f'M_e applied, {label}')
        ax[1].plot(t, run['acceleration'], style, label=label)
        ax[2].plot(t, comfort.ComfortMeter(RATE).update(run['acceleration']), style, label=label)
        ax[3].plot(t, run['speed'] - run['speed'][0], style, label=label)
        if rows == 5:
            ax[4].plot(t, 1e3 * run['theta'], style, label=label)
    if rows == 5:
        half = 1e3 * PLANT['backlash'] / 2
        ax[4].axhspan(-half, half, color='tab:red', alpha=0.15, label='the play')
        ax[4].set_ylabel('half-shaft twist θ, mrad')
    ax[0].plot(ol['t'], driver(ol['t'] + 1e-9), 'k:', lw=1, label='driver request')
    ax[0].set_ylabel('engine torque, N·m')
    ax[1].set_ylabel('vehicle acceleration, m/s²')
    ax[2].set_ylabel('Wd-weighted\nacceleration, m/s²')
    ax[3].set_ylabel('speed gain, m/s')
    ax[-1].set_xlabel('time, s')
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc='upper right', fontsize=8)
        a.axvspan(*WINDOW, color='0.9', zorder=-1)
    fig.suptitle('Tip-in 150 → 825 N·m at 5 s, tip-out at 8 s (series model, lockstep, 100 Hz)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--out', type=Path, default=Path(__file__).resolve().parent / 'output')
    ap.add_argument('--k-d', type=float, default=100.0, help='damping gain, N·m·s/rad')
    ap.add_argument('--rate-limit', type=float, default=1000.0, help='request rate limit, N·m/s')
    ap.add_argument('--offline', action='store_true', help='no ROS: simulate_loop, same numbers')
    ap.add_argument('--plant', action='store_true',
                    help='the HIL plant (play 0.01 rad, lag 0.1 s, delay 0.02 s, 60-tooth wheel sensor); '
                         'the controller reads sensors/speeds')
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.offline and args.plant:
        ap.error('--plant runs over DDS only (see examples/hil_plant_study.py for the offline study)')
    if args.offline:
        model = DrivetrainModel(variant='series')
        runs = [simulate_loop(model, law, build('tip_in_out'), DURATION, rate=RATE)
                for law in (None, ComfortControlLaw(k_d=args.k_d, rate_limit=args.rate_limit))]
        label = 'offline (simulate_loop)'
    else:
        t0 = time.monotonic()
        ctl = {'k_d': args.k_d, 'rate_limit': args.rate_limit}
        bags = [args.out / 'open_loop.mcap', args.out / 'closed_loop.mcap']
        for bag, c in zip(bags, (None, ctl)):
            run_dds(bag, c, args.out, plant=args.plant)
            print(f'recorded {bag}')
        runs = [from_bag(b) for b in bags]
        label = f'over DDS, lockstep ({time.monotonic() - t0:.0f} s wall)'
        print(f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}; "
              f'`truck-drivetrain comfort {bags[1]} --window 4,14` prints MTVV, VDV and jerk as here')
    ol, cl = (evaluate(r) for r in runs)
    text = table(ol, cl, label)
    (args.out / 'comparison.md').write_text(text + '\n')
    figure(runs[0], runs[1], args.out / 'comparison.png')
    print(text)
    print(f"\na_w reduced by {100 * (1 - cl['a_w'] / ol['a_w']):.1f} %, speed gain "
          f"{100 * cl['speed_gain'] / ol['speed_gain']:.1f} % of open loop; "
          f"wrote {args.out / 'comparison.png'} and {args.out / 'comparison.md'}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
