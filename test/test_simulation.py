"""Offline runs: the series truck drives, manoeuvres from knots and CSV files, the Run's checks."""
import numpy as np
import pytest

from truck_drivetrain.params import Params
from truck_drivetrain.manoeuvres import ManoeuvreError, from_csv, from_knots, paper, ramp, step
from truck_drivetrain.run import Run, steps_per_record
from truck_drivetrain.simulation import iter_simulation, simulate

P = Params()


def hand_reflected_inertia(p):
    """All inertias reflected to the wheel through the series gear train (kg·m²)."""
    # speed of each inertia per unit wheel speed: the product of the ratios between them
    r_all = p.i1 * p.i2 * p.i3 * p.i4
    return (4 * p.I_t + p.m * p.r_d ** 2 / p.eta_u
            + (p.I_z + p.I3) * r_all ** 2
            + (p.I4 + p.I5) * (p.i2 * p.i3 * p.i4) ** 2
            + (p.I6 + p.I7) * (p.i3 * p.i4) ** 2
            + (p.I8 + p.I9) * p.i4 ** 2
            + 2 * p.I10)


def test_series_truck_accelerates_as_a_hand_calculation_says():
    p = Params(KA=0.0)
    run = simulate(Run(model='series', duration=20.0, manoeuvre=from_knots([0.0], [825.0])), params=p)
    v = P.r_d * run.velocities[:, run.model.wheel]
    assert v[-1] > 5.0 and np.all(np.diff(v[run.t > 1]) > 0)   # it drives forward
    wheel_torque = 825.0 * p.total_ratio - p.r_d / p.eta_u * p.f * p.m * p.g
    a_hand = p.r_d * wheel_torque / hand_reflected_inertia(p)
    a_mean = run.acceleration[run.t >= 2.0].mean()
    assert a_mean == pytest.approx(a_hand, rel=2e-3)
    assert a_hand == pytest.approx(0.48, abs=0.01)     # MODEL.md: about 0.48 m/s²


def test_series_at_150_nm_is_about_0_08():
    run = simulate(Run(model='series', duration=10.0, manoeuvre=from_knots([0.0], [150.0])))
    assert run.acceleration[run.t > 2].mean() == pytest.approx(0.08, abs=0.01)


def test_start_at_rest_gives_the_start_up_transient():
    calm = simulate(Run(duration=4.0))
    rest = simulate(Run(duration=4.0, start_at_rest=True))
    assert np.abs(calm.acceleration).max() < 1e-12
    assert np.abs(rest.acceleration).max() > 1e-4
    assert np.all(rest.states[0] == 0)


def test_streaming_blocks_equal_one_run():
    whole = simulate(Run(duration=10.0))
    parts = list(iter_simulation(Run(duration=10.0), block_records=7))
    np.testing.assert_array_equal(np.concatenate([b.acceleration for b in parts]), whole.acceleration)
    np.testing.assert_array_equal(np.concatenate([b.stamps_ns for b in parts]), whole.stamps_ns)


def test_applied_torque_follows_the_pulse_at_the_record_instants():
    run = simulate(Run())
    expected = np.where((run.t >= 5.0 - 1e-9) & (run.t < 8.0 - 1e-9), 825.0, 150.0)
    np.testing.assert_array_equal(run.torque, expected)


def test_rate_must_divide_the_step():
    assert steps_per_record(0.001, 100.0) == 10
    assert steps_per_record(0.001, 1000.0) == 1
    with pytest.raises(ValueError, match=r'rate = 300 Hz is not a whole number of 1 ms steps'):
        steps_per_record(0.001, 300.0)
    with pytest.raises(ValueError, match=r'step = -0.001 s; expected a positive'):
        Run(step=-0.001)
    with pytest.raises(ValueError, match=r"model = 'toy'"):
        Run(model='toy')


# -- manoeuvres from knots and files ----------------------------------------------------------------

def test_paper_pulse_is_fig_6():
    p = paper()
    np.testing.assert_array_equal(p([0.0, 4.999, 5.0, 7.999, 8.0, 40.0]), [150, 150, 825, 825, 150, 150])
    assert p.breakpoints == (5.0, 8.0)


def test_step_and_ramp():
    assert step(2.0, 150.0, 825.0)([1.9, 2.0]).tolist() == [150.0, 825.0]
    r = ramp(1.0, 100.0, 300.0, ramp_rate=100.0)
    np.testing.assert_allclose(r([0.5, 1.0, 2.0, 3.0, 9.0]), [100, 100, 200, 300, 300])
    with pytest.raises(ManoeuvreError, match='rate = -5.0'):
        ramp(1.0, 100.0, 300.0, ramp_rate=-5.0)


def test_csv_profile_reads_and_interpolates(tmp_path):
    f = tmp_path / 'tq.csv'
    f.write_text('time_s,torque_nm\n0,150\n5,150\n5,825\n8,825\n8,150\n')
    p = from_csv(f)
    np.testing.assert_array_equal(p([0, 5, 6, 8, 9]), [150, 825, 825, 150, 150])


@pytest.mark.parametrize('text,message', [
    ('time_s,torque_nm\n0,150\n2,300\n1,100\n', r'line 4: time 1.0 s is before the previous 2.0 s'),
    ('time_s,torque_nm\n0,150\n1,nan\n', r'line 3: non-finite value'),
    ('time_s,torque_nm\n0,abc\n', r"line 2: '0,abc' is not two numbers"),
    ('t,M\n0,1\n', r'header is .*expected "time_s,torque_nm"'),
    ('', r'empty file'),
    ('time_s,torque_nm\n', r'no data rows'),
])
def test_bad_csv_profiles_say_what_is_wrong(tmp_path, text, message):
    f = tmp_path / 'bad.csv'
    f.write_text(text)
    with pytest.raises(ManoeuvreError, match=message):
        from_csv(f)


def test_missing_csv_is_named(tmp_path):
    with pytest.raises(ManoeuvreError, match='nothere.csv not found'):
        from_csv(tmp_path / 'nothere.csv')


def test_series_rolling_start_has_no_shuffle_transient():
    # At rest tanh(v/v_eps) = 0: the rolling resistance appears as the truck starts and rings the
    # undamped shuffle mode. Rolling at 1 m/s it already acts, and the start is clean.
    hold = from_knots([0.0], [825.0])
    at_rest = simulate(Run(model='series', duration=6.0, manoeuvre=hold))
    rolling = simulate(Run(model='series', duration=6.0, manoeuvre=hold, initial_speed=1.0))
    assert np.ptp(at_rest.acceleration) > 0.1
    assert np.ptp(rolling.acceleration) < 1e-4
    assert rolling.acceleration.mean() == pytest.approx(at_rest.acceleration.mean(), rel=2e-3)
    v0 = P.r_d * rolling.velocities[0, rolling.model.wheel]
    assert v0 == pytest.approx(1.0)
    # every inertia turns with the gear train
    np.testing.assert_allclose(rolling.velocities[0], rolling.model.rigid_mode * P.total_ratio * 2.0)


def test_initial_speed_is_refused_for_the_grounded_paper_model():
    with pytest.raises(ValueError, match="'paper' model is tied to ground and cannot roll"):
        Run(initial_speed=1.0)
    with pytest.raises(ValueError, match='contradict'):
        Run(model='series', initial_speed=1.0, start_at_rest=True)
