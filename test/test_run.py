"""The one run description (truck_drivetrain.run): its checks, its spellings, and every manoeuvre
through every offline runner (simulate, sensitivity, sweep)."""
import subprocess
import sys

import numpy as np
import pytest

from truck_drivetrain import sensitivity as sens
from truck_drivetrain import sweep
from truck_drivetrain.manoeuvres import ManoeuvreError, build, from_knots
from truck_drivetrain.params import ParameterError, Params
from truck_drivetrain.recording import read_signal
from truck_drivetrain.run import Run, RunError
from truck_drivetrain.simulation import simulate
from truck_drivetrain.stepper import NodeConfig, Stepper

P = Params()
CHIRP = dict(f0=0.5, f1=15.0, amplitude=50.0, offset=400.0, t_on=0.0, sweep_time=10.0)
RANDOM = dict(f0=0.5, f1=15.0, amplitude=50.0, offset=400.0, t_on=0.0, sweep_time=10.0, seed=3)


@pytest.mark.parametrize('fields, message', [
    ({'step': -0.001}, 'step = -0.001 s; expected a positive number of seconds'),
    ({'step': float('nan')}, 'step = nan s; expected a positive number'),
    ({'step': 0}, 'step = 0 s; expected a positive number'),
    ({'rate': 0.0}, 'rate = 0.0 Hz; expected a positive number'),
    ({'rate': 300.0}, 'rate = 300 Hz is not a whole number of 1 ms steps (3.333 steps per publish period); '
                      'expected a rate that divides 1/step = 1000 Hz, e.g. 1000, 500 or 100'),
    ({'rate': 2000.0}, 'rate = 2000 Hz is not a whole number of 1 ms steps'),
    ({'duration': -1.0}, 'duration = -1.0 s; expected a number of seconds >= 0 (0: open-ended'),
    ({'duration': float('inf')}, 'duration = inf s; expected a number of seconds >= 0'),
    ({'duration': 1.005}, 'duration = 1.005 s is not a whole number of publish periods at 100 Hz; '
                          'expected a multiple of 0.01 s'),
    ({'model': 'toy'}, "model = 'toy'; expected one of paper, series"),
    ({'integrator': 'euler'}, "integrator = 'euler'; expected one of exact, rk4, kutta-merson"),
    ({'manoeuvre': 'paper'}, "manoeuvre = 'paper'; expected a Manoeuvre"),
    ({'initial_torque': float('inf')}, 'initial_torque = inf N·m; expected a finite number'),
    ({'adaptive': True}, "adaptive stepping needs integrator 'kutta-merson', not 'exact'"),
    ({'integrator': 'kutta-merson', 'adaptive': True, 'rtol': 0.0}, 'rtol = 0.0; expected a relative tolerance'),
])
def test_the_run_refuses_bad_values_naming_the_value_and_what_is_allowed(fields, message):
    with pytest.raises(RunError) as info:
        Run(**fields)
    assert message in str(info.value)
    assert isinstance(info.value, ParameterError) and info.value.field in message


def test_errors_spell_the_field_as_the_caller_names_it():
    with pytest.raises(RunError, match=r'^publish_rate = 300 Hz is not a whole number of 1 ms steps'):
        NodeConfig.from_parameters({'publish_rate': 300.0})
    with pytest.raises(RunError, match=r'^--rate = 300 Hz is not a whole number'):
        Run.named({'rate': '--rate'}, rate=300.0)
    with pytest.raises(RunError, match=r'^duration = 0.015 s is not a whole number of publish periods'):
        NodeConfig.from_parameters({'duration': 0.015})
    # the node may run open-ended; an offline runner refuses it, naming the flag
    assert NodeConfig.from_parameters({'duration': 0.0}).n_ticks is None
    with pytest.raises(RunError, match=r'^--duration = 0 s: an offline run needs a duration > 0 s'):
        Run(duration=0.0).offline({'duration': '--duration'})
    with pytest.raises(RunError, match='an offline run needs a duration'):
        simulate(duration=0.0)


def test_the_node_config_holds_a_run_and_the_stepper_takes_either():
    cfg = NodeConfig.from_parameters({'model': 'series', 'integrator': 'rk4', 'step': 0.0005,
                                      'publish_rate': 200.0, 'duration': 2.0, 'clock_mode': 'fast',
                                      'torque_limits': [0.0, 800.0], 'initial_speed': 1.0})
    assert cfg.run == Run(model='series', integrator='rk4', step=0.0005, rate=200.0, duration=2.0,
                          initial_speed=1.0)
    assert cfg.n_ticks == 400 and cfg.torque_limits == (0.0, 800.0) and cfg.clock_mode == 'fast'
    a, b = Stepper(P, cfg), Stepper(P, cfg.run)
    assert a.spr == b.spr == 10 and np.array_equal(a.x, b.x)
    with pytest.raises(ParameterError, match="clock_mode = 'warp'"):
        NodeConfig.from_parameters({'clock_mode': 'warp'})


@pytest.mark.parametrize('by', ['sensitivity', 'sweep'])
@pytest.mark.parametrize('fields, message', [
    ({'integrator': 'rk4'}, "integrator = 'rk4' is not supported"),
    ({'start_at_rest': True}, 'start_at_rest is not supported'),
    ({'initial_torque': 300.0}, 'initial_torque = 300.0 N·m is not supported'),
    ({'model': 'series', 'initial_speed': 1.0}, 'initial_speed = 1.0 m/s is not supported'),
    ({'duration': 0.0}, 'an offline run needs a duration > 0 s'),
])
def test_sensitivity_and_sweep_refuse_what_they_would_otherwise_ignore(by, fields, message):
    run = Run(**fields)
    with pytest.raises(RunError, match=message):
        if by == 'sensitivity':
            sens.sensitivity('c_s', [P.c_s], run=run)
        else:
            sweep.run_sweep({'c_s': np.array([P.c_s])}, run=run)


def test_held_manoeuvre_is_the_value_at_each_publish_instant():
    m = build('chirp', **CHIRP)
    h = m.held(100.0)
    k = np.floor(np.arange(1000) / 10)       # its publish period
    np.testing.assert_array_equal(h.per_step(0.001, 1000), m(k / 100.0))
    assert h.breakpoints[:3] == (0.01, 0.02, 0.03) and len(h.breakpoints) == 1000
    assert h(1.499) == m(1.49) and h(1.5) == m(1.5) and h(12.0) == m(10.0)
    with pytest.raises(ManoeuvreError, match='hold the manoeuvre before looping it'):
        m.looped().held(100.0)


def test_a_looped_manoeuvre_lists_its_jumps_over_the_whole_run():
    m = build('tip_in_out', t_on=1.0, t_off=2.0).looped()
    assert m.jumps(7.0) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    # adaptive Kutta-Merson stops at each: the looped pulse equals the same pulses written out
    knots_t = [0.0] + [x for r in range(3) for x in (2 * r + 1, 2 * r + 1, 2 * r + 2, 2 * r + 2)]
    knots_m = [150.0] + [v for _ in range(3) for v in (150.0, 825.0, 825.0, 150.0)]
    flat = from_knots(knots_t, knots_m)
    kw = dict(integrator='kutta-merson', adaptive=True, duration=6.0)
    np.testing.assert_allclose(simulate(Run(manoeuvre=m, **kw)).acceleration,
                               simulate(Run(manoeuvre=flat, **kw)).acceleration, rtol=0, atol=1e-9)


@pytest.mark.parametrize('name, settings', [('chirp', CHIRP), ('random', RANDOM)])
def test_chirp_and_random_run_through_sweep_and_sensitivity_as_through_simulate(name, settings):
    m = build(name, **settings)
    run = Run(manoeuvre=m, duration=10.0)
    ref = simulate(run)
    assert np.ptp(ref.torque) > 50.0
    np.testing.assert_array_equal(ref.torque, m.per_step(0.001, 10000)[::10])
    # sweep = the one-variant path, to the bit (the exact ZOH; dense and modal forms alike)
    for modal in (True, False):
        batch = sweep.simulate_batch([P.as_dict()], run, modal=modal)
        np.testing.assert_allclose(batch['a'][0], ref.acceleration, rtol=0,
                                   atol=1e-9 * np.abs(ref.acceleration).max())
    # sensitivity: its acceleration is the run's; its S the central difference of simulate
    r = sens.sensitivity('c_s', [P.c_s], run=run)
    np.testing.assert_allclose(r.acceleration[0], ref.acceleration, rtol=0,
                               atol=1e-9 * np.abs(ref.acceleration).max())
    np.testing.assert_array_equal(r.torque[0], ref.torque)
    h = 3e-4 * P.c_s
    fd = (simulate(run, params=P.replace(c_s=P.c_s + h)).acceleration
          - simulate(run, params=P.replace(c_s=P.c_s - h)).acceleration) / (2 * h)
    scale = np.abs(r.sensitivity[0]).max()
    assert scale > 0 and np.abs(r.sensitivity[0] - fd).max() < 1e-3 * scale


def test_simulate_cli_runs_a_named_manoeuvre(tmp_path):
    out = tmp_path / 'chirp.mcap'
    args = ['chirp'] + [f'{k}={v}' for k, v in CHIRP.items()]
    res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', '--model', 'series',
                          '--duration', '10', '--manoeuvre', *args, '--out', str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    ref = simulate(Run(model='series', duration=10.0, manoeuvre=build('chirp', **CHIRP)))
    np.testing.assert_array_equal(read_signal(out, '/vehicle/acceleration').values, ref.acceleration)
    np.testing.assert_array_equal(read_signal(out, '/engine/torque_applied').values, ref.torque)


@pytest.mark.parametrize('args, fragment', [
    (['--manoeuvre', 'chirp', 'f1=60', '--profile', 'paper'], 'give either --profile or --manoeuvre, not both'),
    (['--manoeuvre', 'sine'], "unknown manoeuvre 'sine'"),
    (['--manoeuvre', 'chirp', 'pitch=3'], "setting 'pitch=3'; expected KEY=VALUE with KEY one of low"),
    (['--manoeuvre', 'chirp', 'f1=abc'], "--manoeuvre f1 = 'abc' is not a number"),
    (['--rate', '300'], '--rate = 300 Hz is not a whole number of 1 ms steps'),
    (['--adaptive'], "--adaptive stepping needs --integrator 'kutta-merson'"),
])
def test_simulate_cli_refuses_bad_run_options_in_one_line(tmp_path, args, fragment):
    res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', *args, '--out', 'x.mcap'],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], res.stderr
    assert not (tmp_path / 'x.mcap').exists()


def test_docstring_examples_run():
    import doctest

    from truck_drivetrain import manoeuvres, run, simulation
    for mod in (run, manoeuvres, simulation):
        result = doctest.testmod(mod)
        assert result.failed == 0 and result.attempted > 0, mod.__name__
