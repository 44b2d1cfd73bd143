"""Golden recordings of a few reference runs: their values on any machine, their bytes on their own.

Saved before the architecture change (issue 9) so that every later change
can prove the defaults unchanged, message by message. Each run NAME of
:data:`RUNS` has two files in test/data/golden/:

``NAME.json``
    ``records``: a digest of every schema and channel record; ``topics``:
    each topic's message count, first and last log time; ``values``: the
    platform that wrote NAME.npz; ``digests``: per platform that recorded
    one, the sha256 of every message (log time, publish time, sequence and
    the CDR bytes), whole and per block of :data:`BLOCK` messages.
``NAME.npz``
    The decoded messages: one array per topic and field
    (``/vehicle/acceleration|accel.linear.x``, a row per message), and each
    message's ``TOPIC|@log_time``, ``|@publish_time`` and ``|@sequence``.

Any machine checks exactly: the records, the counts, every log time,
publish time and sequence, every integer and string field; and every float
field within :data:`RTOL`. Bytes are checked only where :func:`platform`
equals, field for field, the platform that wrote a digest.

Why bytes only there (issue 16). The last bits of the numbers depend on the
CPU and on the math kernels it is given. Measured on an AMD EPYC (OpenBLAS
picks its 'Haswell' kernels), forcing others with OPENBLAS_CORETYPE
(Prescott, Nehalem, Sandybridge) or numpy's SIMD off with
NPY_DISABLE_CPU_FEATURES=X86_V3:

- scipy.linalg.expm (BLAS gemm, LAPACK solve) gives the exact runs' Ad, Bd:
  they move by up to 6e-16 of their largest entry (and by 1e-22 with
  OPENBLAS_NUM_THREADS=1);
- numpy.linalg.lstsq (LAPACK gelsd) gives the rolling model's equilibrium:
  up to 1.6e-15;
- numpy.tanh runs the CPU's SIMD variant: 24 of the series run's
  accelerations move by an ulp.

The step loops (numba, fastmath off: scalar, fixed order, no FMA in their
machine code), the assembly of A and B (elementwise), the paper model's
equilibrium (np.linalg.solve) and the acceleration's dot products did not
move: the kutta-merson paper run's bytes equal the digest of the machine
that wrote the first goldens, whose other three runs differ here.

Tolerance. A signal is one column of a float field (a joint's position,
the acceleration's x); it may be off by RTOL[run] times its largest
|value| in the golden (a signal that is zero there must stay zero). The
runs amplify those ulps along the way, and by different amounts (a run
of the series model by ten times the paper's), so RTOL is per run.
Measured spread, as a fraction of each
signal's largest |value|: across OpenBLAS kernels (Prescott, Nehalem,
Sandybridge vs Haswell; numpy without X86_V3; one BLAS thread), and with
every entry of Ad, Bd and x0 moved by random k ulps (|k| <= 1, 4, 16;
the worst of 10 to 40 tries); and what a change of c_s by one part in 1e9
does:

==================  =======  =======  =======  =======  ==========  ====
run                 kernels  1 ulp    4 ulps   16 ulps  c_s + 1e-9  RTOL
==================  =======  =======  =======  =======  ==========  ====
paper               4.7e-11  1.7e-10  3.0e-10  9.3e-10  9.4e-7      1e-8
paper_kutta_merson  0        8.2e-11  8.2e-11  8.2e-11  9.4e-7      1e-8
series              2.3e-9   2.3e-9   5.8e-9   1.4e-8   6.4e-9      1e-7
series_rk4_rolling  5.6e-10  5.2e-10  5.1e-10  4.2e-10  2.6e-9      1e-7
==================  =======  =======  =======  =======  ==========  ====

RTOL is 40x or more the spread across kernels, 17x or more that of 4 ulps,
and 7x or more that of 16 ulps. A one-in-1e9 change of a default (c_s) is
caught by the paper runs (94x their RTOL), whatever the machine; the series
runs feel it less than their own rounding.

``python test/golden.py`` rewrites every file from this machine's runs (its
values and its digests; other platforms' digests are dropped): only on
purpose, when a change of results is intended and explained.
``python test/golden.py --add-platform`` adds this machine's digests beside
the others', after checking its runs against the golden structure and values
(and writes the values if a run has none yet). ``--platform`` prints
:func:`platform`.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform as _platform
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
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
#: name -> tolerance of its float signals, a fraction of each signal's largest |value| (see above)
RTOL = {'paper': 1e-8, 'paper_kutta_merson': 1e-8, 'series': 1e-7, 'series_rk4_rolling': 1e-7}

# CPU flags that choose numpy's, OpenBLAS's and LLVM's kernels
_SIMD_FLAGS = ('sse2', 'ssse3', 'sse4_1', 'sse4_2', 'avx', 'avx2', 'fma', 'f16c', 'avx512f', 'avx512dq',
               'avx512cd', 'avx512bw', 'avx512vl', 'avx512_vnni', 'avx512_bf16', 'avx512_fp16', 'amx_tile',
               'asimd', 'sve', 'sve2')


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


def _leaves(obj, prefix: str, out: dict) -> None:
    # a decoded message's fields as dotted paths; a list of messages as path[i]
    slots = getattr(type(obj), '__slots__', None)
    if slots is not None and not isinstance(obj, (str, bytes)):
        for field in slots:
            _leaves(getattr(obj, field), f'{prefix}.{field}' if prefix else field, out)
    elif isinstance(obj, (list, tuple)) and obj and getattr(type(obj[0]), '__slots__', None) is not None:
        for i, item in enumerate(obj):
            _leaves(item, f'{prefix}[{i}]', out)
    else:
        out[prefix] = list(obj) if isinstance(obj, (bytes, bytearray)) else obj


def _column(rows: list) -> dict[str, np.ndarray]:
    # one field over the messages: (N,) or (N, k); a ragged list field as its concatenation + lengths
    if rows and isinstance(rows[0], (list, tuple)) and len({len(r) for r in rows}) > 1:
        return {'': np.array([v for r in rows for v in r]), '#len': np.array([len(r) for r in rows])}
    return {'': np.array(rows)}


def decode(path: str | Path) -> dict[str, np.ndarray]:
    """Every message of an MCAP file decoded: 'TOPIC|field.path' -> array, a row per message.

    Besides the fields, 'TOPIC|@log_time', '|@publish_time' and '|@sequence'.
    """
    from mcap_ros2.decoder import DecoderFactory
    rows: dict[str, list] = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, msg, decoded in reader.iter_decoded_messages(log_time_order=False):
            leaves = {'@log_time': msg.log_time, '@publish_time': msg.publish_time, '@sequence': msg.sequence}
            _leaves(decoded, '', leaves)
            for field, value in leaves.items():
                rows.setdefault(f'{channel.topic}|{field}', []).append(value)
    return {key + suffix: arr for key, r in rows.items() for suffix, arr in _column(r).items()}


def compare_values(expected: dict, actual: dict, rtol: float) -> list[str]:
    """Differences between two :func:`decode` results (empty when they agree).

    Integers and strings must be equal; each float signal (a column) within
    rtol times its largest |value| in ``expected``.
    """
    problems = []
    for key in sorted(set(expected) | set(actual)):
        if key not in actual or key not in expected:
            problems.append(f'{key}: only in {"the golden" if key in expected else "the recording"}')
            continue
        e, a = np.asarray(expected[key]), np.asarray(actual[key])
        if e.shape != a.shape or (e.dtype.kind == 'f') != (a.dtype.kind == 'f'):
            problems.append(f'{key}: {a.dtype} {a.shape} != golden {e.dtype} {e.shape}')
            continue
        if e.dtype.kind != 'f':
            if not np.array_equal(e, a):
                i = int(np.flatnonzero((e != a).reshape(len(e), -1).any(axis=1))[0])
                problems.append(f'{key}: message {i}: {a[i].tolist()!r} != golden {e[i].tolist()!r}')
            continue
        e2, a2 = e.reshape(len(e), -1), a.reshape(len(a), -1)
        scale = np.nanmax(np.abs(e2), axis=0, initial=0.0)
        err = np.abs(a2 - e2)
        ok = (err <= rtol * scale) | (np.isnan(a2) & np.isnan(e2))
        names = expected.get(key.rpartition('|')[0] + '|name')   # a JointState's columns are its joints
        for col in np.flatnonzero(~ok.all(axis=0)):
            bad = np.flatnonzero(~ok[:, col])
            i, worst = int(bad[0]), float(np.max(err[bad, col]))
            rel = f'{worst / scale[col]:.2e} of' if scale[col] else f'{worst:.2e}, golden all zero:'
            label = '' if e.ndim == 1 else f'[{col}]'
            if e.ndim == 2 and names is not None and names.shape == e.shape:
                label = f'[{names[i, col]}]'
            problems.append(f'{key}{label}: {len(bad)} of {len(e2)} values off by up '
                            f'to {rel} the signal\'s largest |value| {scale[col]:.6g} (tolerance {rtol:g}); '
                            f'first at message {i}: {float(a2[i, col])!r} != golden {float(e2[i, col])!r}')
    return problems


def compare_structure(golden: dict, actual: dict) -> list[str]:
    """Differences in records, topics, counts and first/last log times (golden json vs :func:`digest`)."""
    problems = []
    if golden['records'] != actual['records']:
        problems.append('schema or channel records differ')
    for topic in sorted(set(golden['topics']) | set(actual['topics'])):
        e, a = golden['topics'].get(topic), actual['topics'].get(topic)
        if e is None or a is None:
            problems.append(f'{topic}: only in {"the recording" if e is None else "the golden"}')
            continue
        for key in ('count', 'first_log_time', 'last_log_time'):
            if e[key] != a[key]:
                problems.append(f'{topic}: {key} {a[key]} != golden {e[key]}')
    return problems


def compare_bytes(entry: dict, actual: dict) -> list[str]:
    """Topics whose message bytes differ between a golden digest entry and a :func:`digest`."""
    problems = []
    for topic in sorted(set(entry['topics']) | set(actual['topics'])):
        e, a = entry['topics'].get(topic), actual['topics'].get(topic)
        if e is None or a is None:
            problems.append(f'{topic}: only in {"the recording" if e is None else "the golden"}')
        elif e['sha256'] != a['sha256']:
            bad = next((k for k, (x, y) in enumerate(zip(e['blocks'], a['blocks'])) if x != y), None)
            where = f'first differing block: messages {bad * BLOCK}..{(bad + 1) * BLOCK - 1}' \
                if bad is not None else 'blocks equal, lengths differ'
            problems.append(f'{topic}: message bytes differ ({where})')
    return problems


def platform() -> dict:
    """What decides the last bits of a run here: CPU, its SIMD, libraries and their kernels.

    Call it in a process that runs with the simulation's environment (see
    :func:`platform_of_runs`): OPENBLAS_CORETYPE, OPENBLAS_NUM_THREADS,
    NPY_DISABLE_CPU_FEATURES and NUMBA_CPU_NAME all show in it.
    """
    import llvmlite
    import llvmlite.binding
    import numba
    import scipy
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS, for threadpool_info)
    from threadpoolctl import threadpool_info
    cpu: dict[str, str] = {}
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if not line.strip():
                    break  # the first processor is enough
                key, _, value = line.partition(':')
                cpu[key.strip()] = value.strip()
    except OSError:
        pass
    flags = set((cpu.get('flags') or cpu.get('Features') or '').split())
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
        numpy_simd = ' '.join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))
    except ImportError:  # pragma: no cover - another numpy layout: never the same platform by accident
        numpy_simd = 'unknown'
    blas = sorted(f"{lib.get('internal_api')} {lib.get('version')} {lib.get('architecture', '?')} "
                  f"threads={lib.get('num_threads')} ({os.path.basename(lib.get('filepath', '')).split('-')[0]})"
                  for lib in threadpool_info() if lib.get('user_api') == 'blas')
    return {
        'cpu': cpu.get('model name') or _platform.processor() or 'unknown',
        'cpu_id': ' '.join(f"{k} {cpu[k]}" for k in ('vendor_id', 'cpu family', 'model', 'stepping') if k in cpu),
        'simd': ' '.join(f for f in _SIMD_FLAGS if f in flags),
        'machine': _platform.machine(),
        'system': _platform.system(),
        'libc': ' '.join(_platform.libc_ver()),
        'python': _platform.python_version(),
        'numpy': np.__version__,
        'numpy_simd': numpy_simd,
        'scipy': scipy.__version__,
        'blas': blas,
        'numba': numba.__version__,
        'llvmlite': llvmlite.__version__,
        'numba_cpu': numba.config.CPU_NAME or llvmlite.binding.get_host_cpu_name(),
    }


def platform_of_runs() -> dict:
    """:func:`platform` as seen by a child with this environment, as :func:`simulate` runs."""
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), '--platform'], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def same_platform(a: dict, b: dict) -> bool:
    """Whether bytes recorded on platform a may be compared on b: every field of :func:`platform` equal.

    A record without them (the first digests, written before platforms were recorded) matches none.
    """
    return 'cpu' in a and set(a) == set(b) and all(a[k] == b[k] for k in a)


def simulate(name: str, out: Path, *extra: str) -> None:
    """Run golden run ``name`` (plus ``extra`` arguments) with `truck-drivetrain simulate` into ``out``."""
    subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', *RUNS[name], *extra, '--out', str(out)],
                   check=True, stdout=subprocess.DEVNULL)


@dataclass
class Golden:
    """One run's golden files: the json (``meta``) and the decoded values (None if not recorded)."""

    name: str
    meta: dict
    values: dict | None

    def digest_for(self, plat: dict) -> dict | None:
        """The digest entry recorded on ``plat``, if any."""
        return next((e for e in self.meta.get('digests', []) if same_platform(e['platform'], plat)), None)


def load(name: str) -> Golden:
    """The golden files of run ``name``."""
    meta = json.loads((GOLDEN_DIR / f'{name}.json').read_text())
    values = None
    if 'values' in meta:
        with np.load(GOLDEN_DIR / meta['values']['file'], allow_pickle=False) as z:
            values = {k: z[k] for k in z.files}
    return Golden(name, meta, values)


def _entry(plat: dict, d: dict) -> dict:
    return {'platform': plat, 'topics': {t: {'sha256': v['sha256'], 'blocks': v['blocks']}
                                         for t, v in d['topics'].items()}}


def _write(name: str, meta: dict, values: dict | None) -> None:
    if values is not None:
        np.savez_compressed(GOLDEN_DIR / meta['values']['file'], **values)
    (GOLDEN_DIR / f'{name}.json').write_text(json.dumps(meta, indent=1) + '\n')
    print('wrote', GOLDEN_DIR / f'{name}.json', *(['and', meta['values']['file']] if values is not None else []))


def regenerate(add_platform: bool) -> None:
    """Write the golden files from this machine's runs (see the module docstring)."""
    import tempfile
    GOLDEN_DIR.mkdir(parents=True, exist_ok=True)
    plat = platform_of_runs()
    with tempfile.TemporaryDirectory() as tmp:
        for name in RUNS:
            path = Path(tmp) / f'{name}.mcap'
            simulate(name, path)
            d, values = digest(path), decode(path)
            if not add_platform:
                meta = {'records': d['records'],
                        'topics': {t: {k: v[k] for k in ('count', 'first_log_time', 'last_log_time')}
                                   for t, v in d['topics'].items()},
                        'values': {'file': f'{name}.npz', 'platform': plat},
                        'digests': [_entry(plat, d)]}
                _write(name, meta, values)
                continue
            golden = load(name)
            problems = compare_structure(golden.meta, d)
            if golden.values is not None:
                problems += compare_values(golden.values, values, RTOL[name])
            if problems:
                raise SystemExit(f'{name}: this machine does not reproduce the golden run; not adding it:\n  '
                                 + '\n  '.join(problems))
            meta = golden.meta
            meta['digests'] = [e for e in meta['digests'] if not same_platform(e['platform'], plat)]
            meta['digests'].append(_entry(plat, d))
            new_values = None
            if golden.values is None:
                meta['values'] = {'file': f'{name}.npz', 'platform': plat}
                new_values = values
            _write(name, meta, new_values)


if __name__ == '__main__':  # regenerate on purpose only
    if sys.argv[1:] == ['--platform']:
        print(json.dumps(platform()))
    elif sys.argv[1:] in ([], ['--add-platform']):
        regenerate(add_platform=bool(sys.argv[1:]))
    else:
        raise SystemExit('usage: python test/golden.py [--add-platform | --platform]')
