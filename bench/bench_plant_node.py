"""The simulator node with the HIL plant on: p99 step lateness beside the plant off, in one run.

    python bench/bench_plant_node.py [--seconds 30] [--rounds 2]

Each run is its own process over real DDS (localhost): the simulator in
realtime, `series` rolling at 1 m/s, 1 ms step, 100 Hz publish, recording
to MCAP, a 1 kHz engine/torque command stream (bench_realtime's); plant off,
then plant on (backlash 0.01 rad, engine_lag 0.1 s, engine_delay 0.02 s, a
60-tooth wheel sensor with noise, sensors published and recorded), in
alternation ``--rounds`` times. Prints p50/p99/max lateness and CPU of each
and the ratio of the p99s (target: <= 1.2). The machine is shared: the load
average is printed too.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_realtime as rt  # noqa: E402  (its helpers: SimulatorProcess, RosHarness, CommandStream)

PLANT = {'backlash': 0.01, 'engine_lag': 0.1, 'engine_delay': 0.02, 'wheel_speed_teeth': 60,
         'sensor_noise_rad_s': 0.05, 'sensors': True}


def run(seconds: float, plant: bool) -> dict:
    from diagnostic_msgs.msg import DiagnosticArray
    tmp = Path(tempfile.mkdtemp(prefix='bench_plant_'))
    params = {'model': 'series', 'initial_speed': 1.0, 'publish_rate': 100.0, 'record_path': str(tmp / 'run.mcap')}
    if plant:
        params.update(PLANT)
    sim = rt.SimulatorProcess(params=params).start()
    try:
        with rt.RosHarness('bench_plant_probe') as ros:
            def ours(m):
                for s in m.status:
                    if s.name.endswith('simulator'):
                        return {kv.key: kv.value for kv in s.values}
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=ours)
            sim.wait_ready(ros)
            stream = rt.CommandStream(ros)
            ros.wait_for_subscribers(stream.pub)
            stream.__enter__()
            time.sleep(2.0)
            cpu = rt.cpu_percent(rt.psutil.Process(sim.pid), seconds)
            stream.__exit__()
            n = len(diag)
            diag.wait_for(n + 1, timeout=3)
            d = diag.last()
    finally:
        sim.stop()
    return {'p50': float(d['late_step_p50_total_ms']), 'p99': float(d['late_step_p99_total_ms']),
            'max': float(d['late_step_max_total_ms']), 'cpu': cpu, 'overruns': int(d['step_overruns'])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=30.0)
    ap.add_argument('--rounds', type=int, default=2)
    args = ap.parse_args(argv)
    res = {False: [], True: []}
    for _ in range(args.rounds):
        for plant in (False, True):
            r = run(args.seconds, plant)
            res[plant].append(r)
            print(f"plant {'on ' if plant else 'off'}: lateness p50 {r['p50']:.4f} ms, p99 {r['p99']:.4f} ms, "
                  f"max {r['max']:.3f} ms, {r['overruns']} overruns, CPU {r['cpu']:.1f} %  "
                  f'(load {os.getloadavg()[0]:.1f})')
    p99 = {k: sorted(x['p99'] for x in v)[len(v) // 2] for k, v in res.items()}
    ratio = p99[True] / p99[False] if p99[False] > 0 else float('inf')
    print(f'median p99: plant on {p99[True]:.4f} ms, off {p99[False]:.4f} ms: ratio {ratio:.2f} '
          f"(target <= 1.2: {'met' if ratio <= 1.2 else 'NOT met'})")
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
