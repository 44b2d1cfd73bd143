"""The command line, as a user meets it: modes, simulate, and one-line errors for bad input."""
import json
import subprocess
import sys

import pytest


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, '-m', 'truck_drivetrain', *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def assert_one_line_error(res, *fragments):
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert 'Traceback' not in res.stderr
    for frag in fragments:
        assert frag in lines[0], lines[0]


def test_modes_json_lists_the_clutch_and_wind_up_modes():
    res = cli('modes', '--json')
    assert res.returncode == 0, res.stderr
    modes = json.loads(res.stdout)
    assert {'frequency_hz', 'damping_ratio', 'shape'} <= set(modes[0])
    f = [m['frequency_hz'] for m in modes]
    assert f == sorted(f)
    assert 0.08 < f[0] < 0.11
    assert any(abs(x - 9.85) < 0.03 for x in f)
    assert len(modes[0]['shape']) == 6


def test_modes_table_for_series():
    res = cli('modes', '--model', 'series')
    assert res.returncode == 0, res.stderr
    assert 'rigid-body' in res.stdout and '1.33' in res.stdout


@pytest.mark.parametrize('args,fragments', [
    (['modes', '--config', 'missing.yaml'], ['missing.yaml not found']),
    (['simulate', '--config', 'missing.yaml', '--out', 'x.mcap'], ['missing.yaml not found']),
    (['simulate', '--step', '-0.001', '--out', 'x.mcap'], ['--step = -0.001', 'positive']),
    (['simulate', '--step', 'abc', '--out', 'x.mcap'], ["--step = 'abc' is not a number"]),
    (['simulate', '--rate', '300', '--out', 'x.mcap'], ['rate = 300 Hz is not a whole number of 1 ms steps']),
    (['simulate', '--profile', 'nothere.csv', '--out', 'x.mcap'], ['nothere.csv not found']),
    (['simulate', '--model', 'series', '--integrator', 'rk4', '--out', 'x.mcap'],
     ['unstable', 'largest stable step is 0.7']),
    (['simulate', '--duration', '0', '--out', 'x.mcap'], ['--duration = 0']),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, fragments):
    assert_one_line_error(cli(*args, cwd=tmp_path), *fragments)


def test_bad_yaml_is_one_line(tmp_path):
    (tmp_path / 'bad.yaml').write_text('/**:\n  ros__parameters:\n    c_s: [1\n')
    assert_one_line_error(cli('simulate', '--config', 'bad.yaml', '--out', 'x.mcap', cwd=tmp_path),
                          'bad.yaml: not valid YAML at line')


def test_bad_value_in_yaml_is_one_line(tmp_path):
    text = open('config/truck.yaml').read().replace('I_z: 3.73', 'I_z: -3.73')
    (tmp_path / 'neg.yaml').write_text(text)
    assert_one_line_error(cli('modes', '--config', 'neg.yaml', cwd=tmp_path),
                          "parameter 'I_z' = -3.73", 'must be > 0')


def test_bad_csv_is_one_line(tmp_path):
    (tmp_path / 'tq.csv').write_text('time_s,torque_nm\n0,150\n2,825\n1,150\n')
    assert_one_line_error(cli('simulate', '--profile', 'tq.csv', '--out', 'x.mcap', cwd=tmp_path),
                          'tq.csv, line 4: time 1.0 s is before the previous 2.0 s')


def test_out_is_required():
    res = cli('simulate')
    assert res.returncode == 2 and '--out' in res.stderr
