"""Golden recordings: a digest of every message of a few reference runs.

Saved before the architecture change (issue 9) so that every later change
can prove the defaults are bit-identical, message by message: topic, log
time, publish time and the CDR bytes, plus every schema and channel record.

``python test/golden.py`` rewrites test/data/golden/*.json from the runs in
:data:`RUNS`; only do that on purpose, when a change of results is intended
and explained.
"""
from __future__ import annotations

import hashlib
import json
import struct
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader

HERE = Path(__file__).resolve().parent
GOLDEN_DIR = HERE / 'data' / 'golden'
BLOCK = 512  # messages per block digest: a mismatch is located to within a block

#: name -> arguments of `truck-drivetrain simulate` (besides --out)
RUNS = {
    'paper': [],
    'paper_kutta_merson': ['--integrator', 'kutta-merson'],
    'series': ['--model', 'series', '--duration', '20'],
    'series_rk4_rolling': ['--model', 'series', '--integrator', 'rk4', '--step', '0.0005',
                           '--initial-speed', '1', '--duration', '12'],
}


def digest(path: str | Path) -> dict:
    """Per-topic message digests and the schema/channel records of an MCAP file."""
    topics: dict[str, dict] = {}
    records = hashlib.sha256()
    with open(path, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for sid in sorted(summary.schemas):
            s = summary.schemas[sid]
            records.update(repr((s.id, s.name, s.encoding)).encode() + s.data)
        for cid in sorted(summary.channels):
            c = summary.channels[cid]
            records.update(repr((c.id, c.topic, c.schema_id, c.message_encoding,
                                 sorted(c.metadata.items()))).encode())
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            t = topics.setdefault(channel.topic, {'count': 0, 'first_log_time': msg.log_time,
                                                  'blocks': [], '_h': hashlib.sha256(),
                                                  '_b': hashlib.sha256()})
            head = struct.pack('<qqI', msg.log_time, msg.publish_time, msg.sequence)
            t['_h'].update(head + msg.data)
            t['_b'].update(head + msg.data)
            t['count'] += 1
            t['last_log_time'] = msg.log_time
            if t['count'] % BLOCK == 0:
                t['blocks'].append(t['_b'].hexdigest()[:16])
                t['_b'] = hashlib.sha256()
    out = {'records': records.hexdigest(), 'topics': {}}
    for name, t in sorted(topics.items()):
        if t['count'] % BLOCK:
            t['blocks'].append(t['_b'].hexdigest()[:16])
        out['topics'][name] = {'count': t['count'], 'first_log_time': t['first_log_time'],
                               'last_log_time': t['last_log_time'], 'sha256': t['_h'].hexdigest(),
                               'blocks': t['blocks']}
    return out


def simulate(name: str, out: Path) -> None:
    subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', *RUNS[name], '--out', str(out)],
                   check=True, stdout=subprocess.DEVNULL)


def compare(expected: dict, actual: dict) -> list[str]:
    """Human-readable differences between two digests (empty when identical)."""
    problems = []
    if expected['records'] != actual['records']:
        problems.append('schema or channel records differ')
    for topic in sorted(set(expected['topics']) | set(actual['topics'])):
        e, a = expected['topics'].get(topic), actual['topics'].get(topic)
        if e is None or a is None:
            problems.append(f'{topic}: only in {"actual" if e is None else "golden"}')
            continue
        for key in ('count', 'first_log_time', 'last_log_time'):
            if e[key] != a[key]:
                problems.append(f'{topic}: {key} {a[key]} != golden {e[key]}')
        if e['sha256'] != a['sha256']:
            bad = next((k for k, (x, y) in enumerate(zip(e['blocks'], a['blocks'])) if x != y), None)
            where = f'first differing block: messages {bad * BLOCK}..{(bad + 1) * BLOCK - 1}' \
                if bad is not None else 'blocks equal, lengths differ'
            problems.append(f'{topic}: message bytes differ ({where})')
    return problems


if __name__ == '__main__':  # regenerate on purpose only
    import tempfile
    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for run_name in RUNS:
            path = Path(tmp) / f'{run_name}.mcap'
            simulate(run_name, path)
            (GOLDEN_DIR / f'{run_name}.json').write_text(json.dumps(digest(path), indent=1) + '\n')
            print('wrote', GOLDEN_DIR / f'{run_name}.json')
