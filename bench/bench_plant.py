"""The HIL plant offline: one hour of `series` with the whole plant on, recorded, beside the linear run.

Both runs in this process, same length, same drive (random tip-ins and
tip-outs to engine braking, a new torque in [-250, 825] N·m every 2-8 s, so
the backlash is crossed both ways hundreds of times), exact at 1 ms,
recorded at 100 Hz with ``truck_drivetrain.simulation.record``:

- linear: `series` with every plant parameter off (joint states, acceleration, torque applied);
- plant: backlash 0.01 rad, engine_lag 0.1 s, engine_delay 0.02 s, an
  engine map, 60-tooth wheel and 8-tooth flywheel sensors with noise and a
  20 ms sensor delay; it also records engine/torque, drivetrain/backlash,
  sensors/speeds and sensors/acceleration.

Prints the real-time factor of each (target for the plant: >= 1,000) and
their ratio, and the contact changes the plant located.

    python bench/bench_plant.py [--hours 1.0]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from truck_drivetrain.params import Params
from truck_drivetrain.manoeuvres import from_knots
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import iter_simulation, record

TARGET = 1000.0
PLANT = dict(backlash=0.01, engine_lag=0.1, engine_delay=0.02,
             engine_speed_rpm=[500.0, 1000.0, 1500.0, 2000.0, 2500.0],
             engine_full_load_nm=[1200.0, 2400.0, 2600.0, 2300.0, 1500.0],
             engine_drag_nm=[-120.0, -180.0, -240.0, -300.0, -360.0],
             wheel_speed_teeth=60, engine_speed_teeth=8, sensor_noise_rad_s=0.02, accel_noise=0.01,
             sensor_delay=0.02, sensors=True, seed=1)


def drive(hours: float, seed: int = 5):
    rng = np.random.default_rng(seed)
    end = 3600.0 * hours
    t, times, torques = 0.0, [0.0], [300.0]
    while t < end:
        t += rng.uniform(2.0, 8.0)
        level = float(rng.choice([rng.uniform(-250.0, 0.0), rng.uniform(150.0, 825.0)]))
        times += [t, t]
        torques += [torques[-1], level]
    return from_knots(times, torques, name='random tip-ins and tip-outs')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--hours', type=float, default=1.0)
    args = ap.parse_args(argv)
    duration = round(3600.0 * args.hours, 2)
    profile = drive(args.hours)
    runs = {'linear series': Params(), 'series + HIL plant': Params(**PLANT)}
    # warm the compiled loops and the writer (numba cache loads) outside the timing
    for p in runs.values():
        for _ in iter_simulation(Run(model='series', duration=1.0, initial_speed=5.0, manoeuvre=profile),
                                 params=p):
            pass
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, p in runs.items():
            run = Run(model='series', duration=duration, initial_speed=5.0, manoeuvre=profile)
            t0 = time.perf_counter()
            s = record(run, Path(tmp) / 'run.mcap', params=p, progress=False)
            wall = time.perf_counter() - t0
            size = (Path(tmp) / 'run.mcap').stat().st_size
            out[name] = duration / wall
            print(f'{name:>20}: {duration:,.0f} s simulated in {wall:6.2f} s wall = {duration / wall:8,.0f}x '
                  f'real time ({s["records"]:,} records, {size / 1e6:.0f} MB)')
    # the contacts located (a run without recording)
    changes = sum(int(b.contact_changes.sum()) for b in iter_simulation(
        Run(model='series', duration=min(duration, 600.0), initial_speed=5.0, manoeuvre=profile),
        params=Params(**PLANT)))
    ratio = out['series + HIL plant'] / out['linear series']
    print(f'plant / linear real-time factor: {ratio:.2f}; {changes} contact changes in the first '
          f'{min(duration, 600.0):g} s')
    ok = out['series + HIL plant'] >= TARGET
    print(f"target >= {TARGET:,.0f}x real time with the plant: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
