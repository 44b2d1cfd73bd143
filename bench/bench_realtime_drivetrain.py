"""Benchmark of issue 18 "Speed": the node at 100 Hz real time on the amt12 plant, beside the linear model.

    python bench/bench_realtime_drivetrain.py [--seconds 120] [--shift-every 4] [--khz-seconds 0]

Each run is the simulator in realtime mode in its own process over real DDS
(localhost), 1 ms step, recording to MCAP, with an engine/torque stream
from this process (``--command-rate``, 100 Hz by default: a controller at the
publish rate) and, every ``--shift-every`` s, a shift: clutch/command 0
(open), 0.6 s later gearbox/command the next gear (1 -> 2 -> 3 -> 2 -> 1 ...),
0.6 s later clutch/command 1 (closed). Measured from the node's own
/diagnostics (lateness of every tick against its absolute deadline; missed
deadline = a tick more than one period late) after a 2 s warm-up.

Runs, in this order, the same seconds each:

``linear``  the linear series model (model 'series', the built-in parameters: no clutch, no
            gearbox), the same command and shift streams (nobody takes the shifts);
``amt12``   model 'series' with config/amt12.yaml: the 1300 N·m friction clutch and the 12-speed
            gearbox, every tick through the hybrid engine, drivetrain/clutch and
            drivetrain/gearbox published and recorded;
``amt12-1khz`` with ``--khz-seconds S`` > 0: amt12 at 1 kHz publish (S seconds).

Beside every run, for the same seconds: bench/floor.c (bench_realtime.FloorBeside), the
cyclictest-like C loop at 1 kHz: what the machine gives any loop in those minutes. A
100 Hz loop misses a deadline when it wakes more than 10 ms late; the floor's count of
ticks more than 10 ms late is printed beside it, and every max lateness as a ratio of
the floor's. A second floor runs in 10 s windows beside it: a missed deadline of the node in a
window where that floor was late by a period too is counted as the machine's, the rest as the
node's. The load average is printed beside every figure (the machine is shared).

Target (issue 18): amt12 at 100 Hz, no missed deadline.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / 'test'))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import psutil  # noqa: E402

# bench_realtime leases a ROS domain of its own on import (another run's simulator on the same
# domain would answer this probe: its gearbox, its diagnostics)
import bench_realtime as br  # noqa: E402
from nodetools import RosHarness, SimulatorProcess  # noqa: E402

ROOT = HERE.parent
GEARS = (1, 2, 3, 2)   # the cycle of shifts (a gear a shift)


class ShiftStream(br._Background):
    """Every ``every`` s: clutch open, the next gear 0.6 s later, clutch closed 0.6 s after that."""

    def __init__(self, ros: RosHarness, every: float):
        from std_msgs.msg import Float64, Int32
        self.clutch = ros.publisher('/clutch/command', Float64, 10)
        self.gear = ros.publisher('/gearbox/command', Int32, 10)
        self.Float64, self.Int32 = Float64, Int32
        self.every = every
        self.shifts = 0
        self._make_thread()

    def _run(self):
        k = 0
        while not self.stop.wait(self.every - 1.2):
            self.clutch.publish(self.Float64(data=0.0))
            if self.stop.wait(0.6):
                break
            k += 1
            self.gear.publish(self.Int32(data=GEARS[k % len(GEARS)]))
            self.shifts += 1
            if self.stop.wait(0.6):
                break
            self.clutch.publish(self.Float64(data=1.0))


WINDOW_S = 10.0   # the span within which a miss of the node and a late tick of the floor count as one time


def _windows(diag, seconds: float, period_ms: float) -> list:
    """Per WINDOW_S of the run: (the node's missed deadlines, the floor's ticks more than a period late).

    A second floor (bench/floor.c) run window after window beside the one
    over the whole run; the node's count from /diagnostics when each window
    ends (to within the diagnostics' period). A window where both are late is
    the machine's.
    """
    key = 'over_10ms' if period_ms >= 10 else 'over_1ms'
    out = []
    start = int(diag.last()['step_overruns'])
    left = seconds
    while left > 0.5:
        w = min(WINDOW_S, left)
        f = br.FloorBeside(w, br._loop_priority(None)).result() or {}
        diag.wait_for(len(diag) + 1, timeout=5)
        end = int(diag.last()['step_overruns'])
        out.append((end - start, int(f.get(key, -1)), float(f.get('max_ms', math.nan))))
        start, left = end, left - w
    return out


def attribution(r: dict) -> str:
    """Which of the node's missed deadlines fell in a window where the floor was late too (the machine's)."""
    ws = r['windows']
    machine = sum(m for m, fl, _ in ws if m and fl > 0)
    own = sum(m for m, fl, _ in ws if m and fl <= 0)
    late = [f'{i * WINDOW_S:g}-{(i + 1) * WINDOW_S:g} s: {m} missed, floor {fl} late (max {mx:.1f} ms)'
            for i, (m, fl, mx) in enumerate(ws) if m or fl > 0]
    return (f'by {WINDOW_S:g} s window: {machine} missed in windows where the floor was late too (the '
            f'machine\'s at most: no finer timing), {own} where it was not (the node\'s)'
            + (f'; {"; ".join(late)}' if late else ''))


def run(name: str, rate: float, seconds: float, params_file: str | None, command_rate: float,
        shift_every: float) -> dict:
    """One realtime run of the simulator; the node's lateness counters and the floor's beside them."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    tmp = Path(tempfile.mkdtemp(prefix='bench_rt_dt_'))
    params = {'model': 'series', 'clock_mode': 'realtime', 'publish_rate': rate,
              'record_path': str(tmp / 'run.mcap')}
    sim = SimulatorProcess(params=params, params_file=params_file, cwd=str(ROOT)).start()
    gears_seen = []
    try:
        with RosHarness('bench_rt_dt_probe') as ros:
            def ours(m):
                for s in m.status:
                    if s.name.endswith('simulator'):
                        return {kv.key: kv.value for kv in s.values}
            diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=ours)

            def engaged(m):   # the gear engaged, each change (proof the shifts happen)
                g = m.position[0]
                if not gears_seen or gears_seen[-1] != g:
                    gears_seen.append(g)
            # best effort: a reliable reader in this (Python, busy) process that falls behind at 1 kHz
            # holds the loop's reliable writer up (measured: 2242 missed of 40 945 ticks, max 57 ms,
            # against 228, max 5.8 ms, with this); the gear changes last many ticks, a sample lost is none
            ros.node.create_subscription(JointState, '/drivetrain/gearbox', engaged, qos_profile_sensor_data)
            sim.wait_ready(ros, timeout=180)
            stream = br.CommandStream(ros, command_rate)
            # the loop's process subscribes once it has discretised every mode combination (a few
            # seconds; a minute when the shared machine's load is 20)
            ros.wait_for_subscribers(stream.pub, timeout=180)
            shifts = ShiftStream(ros, shift_every)
            if params_file:
                ros.wait_for_subscribers(shifts.clutch, timeout=30)
                ros.wait_for_subscribers(shifts.gear, timeout=30)
            with stream, shifts:
                time.sleep(2.0)   # warm-up
                diag.wait_for(len(diag) + 1, timeout=5)
                first = diag.last()
                load0 = os.getloadavg()[0]
                beside = br.FloorBeside(seconds, br._loop_priority(None))
                steal0 = br.steal_ticks()
                cpu = []
                meter = threading.Thread(target=lambda: cpu.append(br.cpu_percent(psutil.Process(sim.pid), seconds)))
                meter.start()
                windows = _windows(diag, seconds, 1000.0 / rate)
                meter.join()
                cpu = cpu[0]
                steal = br.steal_text(steal0, br.steal_ticks(), seconds)
                floor = beside.result()
                load1 = os.getloadavg()[0]
            diag.wait_for(len(diag) + 1, timeout=5)
            d = diag.last()
        rc = sim.stop()
    finally:
        sim.stop()
    # what the loop's warm-up did (the mode combinations it discretised, in how long)
    warm = next((line.split('real-time loop: ', 1)[1] for line in sim.output.splitlines()
                 if 'reachable mode combinations' in line), 'no mode cache to warm')
    f = lambda key: float(d.get(key, 'nan'))  # noqa: E731
    return {'name': name, 'rate_hz': rate, 'seconds': seconds, 'cpu_percent': cpu,
            'p50_ms': f('late_step_p50_total_ms'), 'p99_ms': f('late_step_p99_total_ms'),
            'p999_ms': f('late_step_p999_total_ms'), 'max_ms': f('late_step_max_total_ms'),
            'missed': int(d['step_overruns']) - int(first['step_overruns']),
            'ticks': int(d['publish_ticks']) - int(first['publish_ticks']),
            'commands': int(d['commands_received']) - int(first['commands_received']),
            'shifts_sent': shifts.shifts, 'gears_seen': gears_seen, 'stall': d.get('longest_stall_coincided_with'),
            'scheduling': d.get('loop_scheduling', '?'), 'load': (load0 + load1) / 2, 'exit_code': rc,
            'floor': floor, 'steal': steal, 'warm': warm, 'windows': windows}


def show(r: dict) -> str:
    fl = r['floor'] or {}
    late_floor = fl.get('over_10ms' if r['rate_hz'] <= 100 else 'over_1ms')
    period = 1000.0 / r['rate_hz']
    g = [str(int(v)) for v in r['gears_seen']]   # 0 while a shift is under way
    seen = '' if not g else f'; gear engaged {len(g) - 1} changes: {"-".join(g[:13])}{"-..." if len(g) > 13 else ""}'
    text = (f'{r["name"]:11s} {r["rate_hz"]:6g} Hz, {r["seconds"]:g} s: missed {r["missed"]} of {r["ticks"]} '
            f'ticks; lateness p50 {r["p50_ms"]:.4f} ms, p99 {r["p99_ms"]:.4f} ms, p99.9 {r["p999_ms"]:.4f} ms, '
            f'max {r["max_ms"]:.3f} ms; CPU {r["cpu_percent"]:.1f} %; {r["commands"]} torque commands, '
            f'{r["shifts_sent"]} shifts sent{seen}; load {r["load"]:.2f}; exit {r["exit_code"]}\n'
            f'| loop: {r["scheduling"]}\n| warm-up: {r["warm"]}\n| {attribution(r)}\n'
            f'| longest stall with: {r["stall"]}\n| {br.floor_text(r["floor"])}; {r["steal"]}')
    if fl:
        text += (f'\n| vs the floor: max {r["max_ms"] / max(fl["max_ms"], 1e-6):.2f}x its '
                 f'{fl["max_ms"]:.3f} ms; missed {r["missed"]} beside its {late_floor} ticks > {period:g} ms late')
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=120.0, help='per 100 Hz run')
    ap.add_argument('--shift-every', type=float, default=4.0, help='s between shifts')
    ap.add_argument('--command-rate', type=float, default=100.0, help='engine/torque stream, Hz')
    ap.add_argument('--khz-seconds', type=float, default=0.0, help='amt12 at 1 kHz for this long (0: not)')
    args = ap.parse_args(argv)
    if args.shift_every < 2.0:
        ap.error('--shift-every: at least 2 s (a shift takes 1.2 s)')
    print(f'machine: {os.cpu_count()} cores, {br.load()} at start; ROS domain {br.LEASE.domain} (leased)', flush=True)
    amt = str(ROOT / 'config' / 'amt12.yaml')
    results = []
    for name, rate, seconds, pf in (('linear', 100.0, args.seconds, None), ('amt12', 100.0, args.seconds, amt),
                                    ('amt12-1khz', 1000.0, args.khz_seconds, amt)):
        if seconds <= 0:
            continue
        r = run(name, rate, seconds, pf, args.command_rate, args.shift_every)
        results.append(r)
        print(show(r), flush=True)
    lin, amt12 = results[0], results[1]
    ratio = lambda key: amt12[key] / max(lin[key], 1e-6)  # noqa: E731
    print(f'ratio amt12 / linear at 100 Hz: max lateness {ratio("max_ms"):.2f}x, p99 {ratio("p99_ms"):.2f}x, '
          f'CPU {ratio("cpu_percent"):.2f}x; missed {amt12["missed"]} against {lin["missed"]}')
    print(f'{br.load()} at end')
    ok = amt12['missed'] == 0
    print(f'target (issue 18): amt12 at 100 Hz with no missed deadline: {amt12["missed"]} of {amt12["ticks"]} '
          f'{br.verdict(ok)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
