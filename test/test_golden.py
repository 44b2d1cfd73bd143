"""The defaults stay the golden runs': their values on any machine, their bytes on the platform that wrote them.

Each golden run is simulated once and checked three ways (golden.py says what is recorded, why
bytes depend on the platform, and how each run's tolerance RTOL was measured):

- exactly, anywhere: schema and channel records, counts, every log time, publish time,
  sequence, integer and string field;
- within RTOL[run] of each float signal's largest |value|, anywhere;
- bytes (sha256 per message), where golden.platform() equals the one that wrote a digest.
"""
import re

import numpy as np
import pytest

from golden import (HERE, RTOL, RUNS, compare_bytes, compare_structure, compare_values, decode, digest, load,
                    platform_of_runs, same_platform, simulate)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """name -> that golden run's recording here, simulated on first use."""
    root, paths = tmp_path_factory.mktemp('golden'), {}

    def get(name):
        if name not in paths:
            simulate(name, root / f'{name}.mcap')
            paths[name] = root / f'{name}.mcap'
        return paths[name]
    return get


@pytest.fixture(scope='module')
def here():
    return platform_of_runs()


@pytest.mark.parametrize('name', sorted(RUNS))
def test_recording_matches_golden_values(name, recorded):
    golden, path = load(name), recorded(name)
    assert golden.values is not None, f'{name}: no golden values; python test/golden.py --add-platform'
    assert compare_structure(golden.meta, digest(path)) == []
    assert compare_values(golden.values, decode(path), RTOL[name]) == []


@pytest.mark.parametrize('name', sorted(RUNS))
def test_recording_matches_golden_bytes_on_the_platform_that_wrote_them(name, recorded, here):
    entry = load(name).digest_for(here)
    if entry is None:
        pytest.skip(f'no golden digest of {name} was written on this platform ({here["cpu"]}, '
                    f'{", ".join(here["blas"])}, numpy SIMD {here["numpy_simd"] or "baseline"}); its values are '
                    'compared by test_recording_matches_golden_values')
    assert compare_bytes(entry, digest(recorded(name))) == []


def test_a_default_changed_by_one_part_in_a_billion_is_caught_by_the_values(tmp_path):
    from truck_drivetrain.params import Params
    c_s = Params().c_s * (1 + 1e-9)
    text, n = re.subn(r'^(\s*c_s:\s*)[-+.\deE]+', lambda m: f'{m.group(1)}{c_s!r}',
                      (HERE.parent / 'config' / 'truck.yaml').read_text(), flags=re.M)
    assert n == 1, 'config/truck.yaml has no single c_s line to change'
    config = tmp_path / 'truck.yaml'
    config.write_text(text)
    path = tmp_path / 'paper.mcap'
    simulate('paper', path, '--config', str(config))
    golden = load('paper')
    assert compare_structure(golden.meta, digest(path)) == []   # the same messages, stamps and schemas
    problems = compare_values(golden.values, decode(path), RTOL['paper'])
    assert any(p.startswith('/drivetrain/joint_states|position[') for p in problems), problems
    assert any(p.startswith('/vehicle/acceleration|accel.linear.x:') for p in problems), problems
    assert not any('|@' in p or 'stamp' in p for p in problems), problems


def test_the_tolerance_is_relative_to_each_signal_and_integers_are_exact():
    golden = load('paper').values
    key, col = '/drivetrain/joint_states|velocity', 1
    joint = golden['/drivetrain/joint_states|name'][0, col]
    scale = np.max(np.abs(golden[key][:, col]))
    for factor, caught in ((0.5, False), (2.0, True)):
        moved = golden[key].copy()
        moved[100, col] += factor * RTOL['paper'] * scale
        problems = compare_values(golden, {**golden, key: moved}, RTOL['paper'])
        expected = (f'{key}[{joint}]: 1 of 4096 values off by up to {factor * RTOL["paper"]:.2e} of the signal\'s '
                    f'largest |value| {scale:.6g} (tolerance {RTOL["paper"]:g}); first at message 100: '
                    f'{float(moved[100, col])!r} != golden {float(golden[key][100, col])!r}')
        assert problems == ([expected] if caught else [])
    stamps = golden['/vehicle/acceleration|@log_time'].copy()
    stamps[7] += 1
    assert compare_values(golden, {**golden, '/vehicle/acceleration|@log_time': stamps}, RTOL['paper']) == [
        f'/vehicle/acceleration|@log_time: message 7: {int(stamps[7])} != golden {int(stamps[7]) - 1}']
    zero = golden['/vehicle/acceleration|accel.linear.y'].copy()
    assert not zero.any()
    zero[0] = 1e-300   # a signal that is zero in the golden stays exactly zero
    assert compare_values(golden, {**golden, '/vehicle/acceleration|accel.linear.y': zero}, RTOL['paper'])


def test_bytes_are_compared_only_on_the_platform_that_wrote_them(here):
    assert same_platform(here, dict(here))
    assert not same_platform(here, {**here, 'blas': [b.replace('threads=', 'threads=9') for b in here['blas']]})
    assert not same_platform(here, {**here, 'numpy_simd': 'other'})
    first = load('paper').meta['digests'][0]['platform']   # the first digests' platform was not recorded
    assert 'cpu' not in first and not same_platform(first, here)
