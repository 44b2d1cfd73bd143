"""Recording cost and bulk decode speed, each against a baseline measured in the same run.

1. Writer, one hour at 100 Hz (360,000 rows x 3 topics): Recorder.write_states in
   blocks (the bulk path) vs. the same Recorder with bulk=False (mcap's
   Writer.add_message for every message: the ratio that justifies the bulk path)
   and vs. the obvious way (rclpy message objects + serialize_message +
   Writer.add_message). Target: recording well under 2-3 s for the hour,
   i.e. it alone allows a real-time factor far above 3000.
2. Writer, one row per call (what a node at 1 kHz does): µs per call.
3. Decode, one hour at 1 kHz (3.6 M rows per topic): BagReader.read_signal of
   /vehicle/acceleration and /drivetrain/joint_states:position[wheel] vs.
   mcap-ros2-support's per-message decoder (read_ros2_messages) on the same
   file. Target: >= 10x.

The per-message baselines are linear in the message count; by default they run
on the first --baseline-fraction of the messages and are scaled up (printed as
such). --full-baseline runs them over the whole file (about 4 minutes here).

    python bench/bench_decode.py [--hours 1.0] [--baseline-fraction 0.1] [--full-baseline]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from truck_drivetrain.recording import BagReader, Recorder

JOINTS = ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']


def states(n, dt_ns, seed=1):
    rng = np.random.default_rng(seed)
    stamps = np.arange(n, dtype=np.int64) * dt_ns
    return (stamps, rng.normal(size=(n, 6)), rng.normal(size=(n, 6)), rng.normal(size=n),
            rng.uniform(150, 825, size=n))


def write_bulk(path, data, block, **options):
    stamps, pos, vel, acc, tq = data
    t0 = time.perf_counter()
    with Recorder(path, JOINTS, **options) as r:
        for i in range(0, len(stamps), block):
            s = slice(i, i + block)
            r.write_states(stamps[s], pos[s], vel[s], acc[s], tq[s])
    return time.perf_counter() - t0


def write_naive(path, data, rows):
    """rclpy objects + serialize_message + mcap Writer.add_message, per message."""
    from geometry_msgs.msg import AccelStamped
    from mcap.writer import CompressionType, Writer
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    stamps, pos, vel, acc, tq = data
    t0 = time.perf_counter()
    with open(path, 'wb') as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start('ros2', 'bench')
        ids = [w.register_channel(t, 'cdr', w.register_schema(n, 'ros2msg', b''))
               for t, n in (('/drivetrain/joint_states', 'sensor_msgs/msg/JointState'),
                            ('/vehicle/acceleration', 'geometry_msgs/msg/AccelStamped'),
                            ('/engine/torque_applied', 'std_msgs/msg/Float64'))]
        for i in range(rows):
            t = int(stamps[i])
            js = JointState()
            js.header.stamp.sec, js.header.stamp.nanosec = divmod(t, 10 ** 9)
            js.header.frame_id = 'base_link'
            js.name = JOINTS
            js.position = pos[i].tolist()
            js.velocity = vel[i].tolist()
            a = AccelStamped()
            a.header = js.header
            a.accel.linear.x = float(acc[i])
            for cid, m in zip(ids, (js, a, Float64(data=float(tq[i])))):
                w.add_message(cid, t, serialize_message(m), t)
        w.finish()
    return time.perf_counter() - t0


def per_message_baseline(path, topic, getter, limit):
    from mcap_ros2.reader import read_ros2_messages
    t0 = time.perf_counter()
    out = []
    for m in read_ros2_messages(str(path), topics=[topic]):
        out.append(getter(m.ros_msg))
        if len(out) >= limit:
            break
    return time.perf_counter() - t0, np.array(out)


def verdict(ok):
    return 'MET' if ok else 'NOT MET'


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--hours', type=float, default=1.0)
    ap.add_argument('--baseline-fraction', type=float, default=0.1)
    ap.add_argument('--full-baseline', action='store_true')
    ap.add_argument('--keep', help='directory to keep the files in (default: a temporary one)')
    args = ap.parse_args()
    frac = 1.0 if args.full_baseline else args.baseline_fraction
    hour_s = 3600.0 * args.hours

    with tempfile.TemporaryDirectory(dir=args.keep) as tmp:
        tmp = Path(tmp)
        # -- 1. writer, 100 Hz hour
        t0 = time.perf_counter()   # one-time: imports of rclpy's message types, templates
        Recorder(tmp / 'setup.mcap', JOINTS).close()
        print(f'first Recorder in a process (imports, templates): {time.perf_counter() - t0:.3f} s')
        n100 = int(round(hour_s * 100))
        d100 = states(n100, 10_000_000)
        t_bulk = write_bulk(tmp / 'w100.mcap', d100, block=4096)
        rows_lib = max(1000, int(n100 * frac))
        d_lib = tuple(x[:rows_lib] for x in d100)
        t_lib = write_bulk(tmp / 'lib.mcap', d_lib, block=4096, bulk=False) * n100 / rows_lib
        rows_naive = max(1000, int(n100 * frac))
        t_naive = write_naive(tmp / 'naive.mcap', d100, rows_naive) * n100 / rows_naive
        size = os.path.getsize(tmp / 'w100.mcap') / 1e6
        print(f'writer, {n100} rows x 3 topics ({args.hours:g} h at 100 Hz), blocks of 4096 rows:')
        print(f'  Recorder.write_states          {t_bulk:8.3f} s  '
              f'({t_bulk / (3 * n100) * 1e9:.0f} ns/message, {size:.0f} MB)')
        print(f'  Recorder(bulk=False)           {t_lib:8.3f} s  (mcap Writer.add_message per message, '
              f'measured on {rows_lib} rows{", scaled" if rows_lib < n100 else ""}); '
              f'ratio to the bulk path {t_lib / t_bulk:.1f}x')
        print(f'  baseline rclpy+mcap.Writer     {t_naive:8.3f} s  '
              f'(measured on {rows_naive} rows{", scaled" if rows_naive < n100 else ""})')
        print(f'  ratio {t_naive / t_bulk:.1f}x; recording alone allows RTF {hour_s / t_bulk:.0f}; '
              f'target < 2.5 s for the hour: {verdict(t_bulk < 2.5 * args.hours)}')

        # -- 1b. the writer's options on the same hour (rosbag2's default: no compression)
        for options in ({'chunk_size': 256 << 10}, {'chunk_size': 4 << 20}, {'compression': 'lz4'},
                        {'compression': 'zstd'}):
            t = write_bulk(tmp / 'opt.mcap', d100, block=4096, **options)
            print(f'  option {options}: {t:.3f} s, {os.path.getsize(tmp / "opt.mcap") / 1e6:.0f} MB '
                  f'(ratio to the default {t / t_bulk:.2f})')

        # -- 2. writer, one row per call
        stamps, pos, vel, acc, tq = d100
        m = 20000
        with Recorder(tmp / 'one.mcap', JOINTS) as r:
            t0 = time.perf_counter()
            for i in range(m):
                r.write_states(int(stamps[i]), pos[i], vel[i], float(acc[i]), float(tq[i]))
            t_one = (time.perf_counter() - t0) / m
        print(f'writer, one row per call: {t_one * 1e6:.1f} µs/call = {t_one * 1e3 * 100:.1f} % of one '
              f'core at 1 kHz; baseline (bulk, per row) {t_bulk / n100 * 1e6:.2f} µs, ratio '
              f'{t_one / (t_bulk / n100):.0f}x; target < 50 µs/call: {verdict(t_one < 50e-6)}')

        # -- 3. decode, 1 kHz hour
        n1k = int(round(hour_s * 1000))
        path = tmp / 'w1k.mcap'
        d1k = states(n1k, 1_000_000, seed=2)
        t_w1k = write_bulk(path, d1k, block=36000)
        print(f'file: {n1k} rows x 3 topics ({args.hours:g} h at 1 kHz), '
              f'{os.path.getsize(path) / 1e9:.2f} GB, written in {t_w1k:.2f} s')
        t0 = time.perf_counter()   # first use in a process loads the numba-compiled scanners
        with BagReader(tmp / 'one.mcap') as small:
            small.read_signal('/vehicle/acceleration')
        print(f'first BagReader use in a process (numba cache load): {time.perf_counter() - t0:.2f} s')
        t0 = time.perf_counter()
        bag = BagReader(path)
        t_open = time.perf_counter() - t0
        limit = max(1000, int(n1k * frac))
        for spec, topic, getter, expected in (
                ('/vehicle/acceleration', '/vehicle/acceleration', lambda x: x.accel.linear.x, d1k[3]),
                ('/drivetrain/joint_states:position[wheel]', '/drivetrain/joint_states',
                 lambda x: x.position[5], d1k[1][:, 5])):
            t0 = time.perf_counter()
            sig = bag.read_signal(spec)
            t_bulk_dec = time.perf_counter() - t0
            assert np.array_equal(sig.values, expected), spec
            t_base, vals = per_message_baseline(path, topic, getter, limit)
            assert np.array_equal(vals, expected[:len(vals)]), spec
            t_base_full = t_base * n1k / len(vals)
            ratio = t_base_full / t_bulk_dec
            print(f'decode {spec}: {n1k} messages')
            print(f'  BagReader.read_signal          {t_bulk_dec:8.3f} s  '
                  f'({t_bulk_dec / n1k * 1e9:.0f} ns/message; opening the file, once: {t_open:.3f} s)')
            print(f'  baseline mcap_ros2 per message {t_base_full:8.3f} s  (measured on {len(vals)} messages'
                  f'{", scaled" if len(vals) < n1k else ""}: {t_base / len(vals) * 1e6:.1f} µs/message)')
            print(f'  ratio {ratio:.0f}x (with the open: {t_base_full / (t_bulk_dec + t_open):.0f}x); '
                  f'target >= 10x: {verdict(ratio >= 10)}')
        bag.close()


if __name__ == '__main__':
    main()
