"""Named torque manoeuvres (truck_drivetrain.manoeuvres) and the anti-jerk law (truck_drivetrain.controllers)."""

import numpy as np
import pytest

from truck_drivetrain import manoeuvres, spectra
from truck_drivetrain.comfort import ComfortMeter
from truck_drivetrain.controllers import (ComfortControlLaw, ControllerError, loop_spectral_radius,
                                          shuffle_mode, simulate_loop, speed_ratio)
from truck_drivetrain.manoeuvres import ManoeuvreError, build
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import simulate

T = np.arange(0, 50, 0.001)


def test_paper_manoeuvre_is_the_papers_pulse():
    np.testing.assert_array_equal(build('paper')(T), manoeuvres.from_knots([0, 5, 5, 8, 8], [150, 150, 825, 825, 150])(T))
    assert build('paper').breakpoints == (5.0, 8.0)


def test_tips_and_ramp_hold_their_levels_and_slope():
    m = build('tip_in', t_on=2.0, low=100.0, high=700.0)
    assert m(1.999) == 100.0 and m(2.0) == 700.0 and m(40.0) == 700.0
    m = build('tip_out', t_on=3.0, low=150.0, high=825.0)
    assert m(2.999) == 825.0 and m(3.0) == 150.0
    m = build('tip_in_out', t_on=1.0, t_off=4.0)
    assert (m(0.5), m(1.0), m(3.99), m(4.0)) == (150.0, 825.0, 825.0, 150.0)
    m = build('ramp', t_on=1.0, low=150.0, high=825.0, ramp_rate=500.0)
    assert m(1.0) == 150.0 and m(2.0) == pytest.approx(650.0) and m(1.0 + 675 / 500) == 825.0
    assert m.end_time == pytest.approx(1.0 + 675 / 500)


def test_chirp_sweeps_from_f0_to_f1_with_its_amplitude():
    m = build('chirp', f0=0.5, f1=10.0, amplitude=80.0, offset=300.0, t_on=2.0, sweep_time=20.0)
    t = np.arange(0, 25, 1e-4)
    v = m(t)
    assert np.ptp(v[t < 2.0]) == 0.0 and np.ptp(v[t >= 22.0]) == 0.0 and v[0] == 300.0
    inside = (t >= 2.0) & (t < 22.0)
    assert v[inside].max() == pytest.approx(380.0, abs=0.01) and v[inside].min() == pytest.approx(220.0, abs=0.01)
    # instantaneous frequency from upward zero crossings follows f0 + (f1 - f0) τ / T
    x = v[inside] - 300.0
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    tc = t[inside][up]
    f_inst = 1 / np.diff(tc)
    f_expect = 0.5 + 9.5 * ((tc[:-1] + tc[1:]) / 2 - 2.0) / 20.0
    np.testing.assert_allclose(f_inst, f_expect, rtol=0.01)
    assert m.max_frequency_hz == 10.0


def test_random_torque_is_band_limited_seeded_and_has_its_rms():
    kw = dict(f0=1.0, f1=8.0, amplitude=60.0, offset=400.0, t_on=0.0, sweep_time=40.0)
    a, b, c = build('random', seed=1, **kw), build('random', seed=1, **kw), build('random', seed=2, **kw)
    grid = np.arange(0, 40, 1 / 200.0)   # the generation grid
    x = a(grid) - 400.0
    assert np.sqrt(np.mean(x ** 2)) == pytest.approx(60.0, rel=1e-9)
    np.testing.assert_array_equal(a(grid), b(grid))
    assert np.max(np.abs(a(grid) - c(grid))) > 10.0
    spec = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(len(x), 1 / 200.0)
    outside = (f < 1.0) | (f > 8.0)
    assert spec[outside].sum() < 1e-20 * spec.sum()


def test_a_chirp_at_or_above_nyquist_is_refused():
    m = build('chirp', f1=50.0)
    with pytest.raises(ManoeuvreError, match='Nyquist frequency 50 Hz of the 100 Hz'):
        m.check_rate(100.0)
    m.check_rate(101.0)
    with pytest.raises(ManoeuvreError, match='Nyquist'):
        build('random', f1=30.0).check_rate(50.0)
    build('paper').check_rate(1.0)   # steps are not band-limited content


def test_unknown_manoeuvre_and_setting_are_refused():
    with pytest.raises(ManoeuvreError, match="unknown manoeuvre 'sine'; expected one of paper"):
        build('sine')
    with pytest.raises(ManoeuvreError, match='unknown manoeuvre setting'):
        build('chirp', frequency=3.0)
    with pytest.raises(ManoeuvreError, match='t_off = 5.0 s must come after'):
        build('paper', t_on=5.0, t_off=5.0)
    with pytest.raises(ManoeuvreError, match='ramp_rate'):
        build('ramp', ramp_rate=0.0)
    with pytest.raises(ManoeuvreError, match='needs csv_path'):
        build('csv')


def test_csv_with_decreasing_time_is_refused(tmp_path):
    p = tmp_path / 'm.csv'
    p.write_text('time_s,torque_nm\n0,150\n2,300\n1,200\n')
    with pytest.raises(ManoeuvreError, match='line 4: time 1.0 s is before the previous 2.0 s'):
        build('csv', csv_path=str(p))
    p.write_text('time_s,torque_nm\n0,150\n1,150\n1,825\n3,825\n')
    m = build('csv', csv_path=str(p))
    assert (m(0.5), m(1.0), m(10.0)) == (150.0, 825.0, 825.0) and m.breakpoints == (1.0,)


def test_profile_columns_clutch_piecewise_linear_gear_held_from_its_row(tmp_path):
    p = tmp_path / 'm.csv'
    p.write_text('time_s,torque_nm,clutch,gear\n0,150,1,1\n1,150,0,\n2,0,0,2\n3,0,0.5,\n')
    ins = manoeuvres.profile_inputs(p)
    assert set(ins) == {'clutch', 'gear'}
    assert (ins['clutch'](0.5), ins['clutch'](2.5), ins['clutch'](9.0)) == (0.5, 0.25, 0.5)
    # an empty cell keeps the column's value; the gear holds until the next row that gives one
    assert (ins['gear'](0.0), ins['gear'](1.99), ins['gear'](2.0), ins['gear'](9.0)) == (1.0, 1.0, 2.0, 2.0)
    assert ins['gear'].breakpoints == (2.0,)
    assert manoeuvres.from_csv(p)(0.5) == 150.0          # the torque as before
    p.write_text('time_s,torque_nm\n0,150\n')
    assert manoeuvres.profile_inputs(p) == {}


def test_profile_columns_brake_and_grade_piecewise_linear(tmp_path):
    p = tmp_path / 'm.csv'
    p.write_text('time_s,torque_nm,grade,brake\n0,150,0,0\n10,150,0.01,\n20,0,,1\n')
    ins = manoeuvres.profile_inputs(p)
    assert set(ins) == {'brake', 'grade'}
    assert (ins['grade'](5.0), ins['grade'](15.0), ins['grade'](30.0)) == (0.005, 0.01, 0.01)
    assert (ins['brake'](5.0), ins['brake'](15.0), ins['brake'](20.0)) == (0.0, 0.5, 1.0)


@pytest.mark.parametrize('text, match', [
    ('time_s,torque_nm,gear\n0,0,\n', r'no gear value in the first row'),
    ('time_s,torque_nm,gear\n0,0,x\n', r"gear = 'x' is not a number"),
    ('time_s,torque_nm,gear,gear\n0,0,1,1\n', r"column\(s\) 'gear, gear'.*each once"),
    ('time_s,torque_nm,clutch\n0,0,-0.1\n', r'clutch = -0.1 at 0 s; expected 0 \(open\) ... 1'),
    ('time_s,torque_nm,brake\n0,0,0\n1,0,1.5\n', r'brake = 1.5 at 1 s; expected 0 \(released\) ... 1'),
    ('time_s,torque_nm,brake\n0,0,nan\n', r"brake = 'nan'; expected a finite number"),
    ('time_s,torque_nm,grade\n0,0,1\n', r'grade = 1 rad at 0 s; expected a road inclination in rad'),
    ('time_s,torque_nm,grade\n0,0,1 %\n', r"grade = '1 %' is not a number; expected a road grade in rad"),
])
def test_bad_profile_columns_are_refused_naming_the_cell(tmp_path, text, match):
    p = tmp_path / 'm.csv'
    p.write_text(text)
    with pytest.raises(ManoeuvreError, match=match):
        manoeuvres.profile_inputs(p)


def test_looped_manoeuvre_repeats_with_its_length():
    m = build('tip_in_out', t_on=1.0, t_off=2.0).looped()
    t = np.arange(0, 3, 0.01)
    np.testing.assert_array_equal(m(t), m(t + 2.0))
    assert build('tip_in_out', t_on=1.0, t_off=2.0)(3.5) == 150.0 and m(3.5) == 825.0


def test_chirp_run_transfer_function_matches_the_model_where_coherent():
    """Offline: a chirp through the series model; H1 (Welch) against the analytic FRF."""
    ch = manoeuvres.chirp(0.2, 20.0, 50.0, 400.0, t_on=0.0, sweep_time=60.0)
    res = simulate(Run(model='series', duration=60.0, manoeuvre=ch, initial_torque=400.0))
    est = spectra.welch_estimate(res.torque, res.acceleration, 100.0, segment=1024, overlap=0.5)
    H = res.model.frf(est.frequency_hz)
    sel = (est.coherence > 0.9) & (est.frequency_hz > 0)
    in_band = (est.frequency_hz >= 0.2) & (est.frequency_hz <= 20.0)
    assert sel.sum() > 0.85 * in_band.sum()        # the chirp makes most of its band coherent
    gain = np.abs(np.abs(est.H1[sel]) / np.abs(H[sel]) - 1)
    phase = np.abs(np.angle(est.H1[sel] / H[sel]))
    assert np.median(gain) < 0.01 and np.mean(gain < 0.05) >= 0.9
    assert np.mean(phase < 0.1) >= 0.9


# -- the anti-jerk law -------------------------------------------------------------------

SERIES = DrivetrainModel(variant='series')


def test_law_passes_a_steady_request_and_rate_limits_a_step():
    law = ComfortControlLaw(k_d=100.0, rate_limit=1000.0)
    w1 = 100.0
    assert law.update(0.0, 150.0, w1, w1 / 121.5) == 150.0
    assert law.update(0.01, 825.0, w1, w1 / 121.5) == pytest.approx(160.0)
    assert law.update(0.02, 825.0, w1 + 0.1, w1 / 121.5) == pytest.approx(170.0 - 10.0)
    assert law.update(0.02, 0.0, 0.0, 0.0) == pytest.approx(160.0)   # same time: same command
    law.reset()
    assert law.update(0.0, 2000.0, 0.0, 0.0) == 825.0                # clamped to torque_max


def test_law_refuses_bad_settings_and_inputs():
    with pytest.raises(ControllerError, match='k_d = -1'):
        ComfortControlLaw(k_d=-1.0)
    with pytest.raises(ControllerError, match='torque limits'):
        ComfortControlLaw(torque_min=900.0)
    law = ComfortControlLaw()
    law.update(1.0, 150.0, 0.0, 0.0)
    with pytest.raises(ControllerError, match='time went back'):
        law.update(0.5, 150.0, 0.0, 0.0)
    with pytest.raises(ControllerError, match='omega_1 = nan'):
        law.update(2.0, 150.0, float('nan'), 0.0)


def test_speed_ratio_and_shuffle_mode_of_the_series_model():
    assert speed_ratio(SERIES) == pytest.approx(121.5)
    f, zeta = shuffle_mode(SERIES)
    assert f == pytest.approx(1.33, abs=0.01) and zeta < 1e-4
    f, zeta = shuffle_mode(SERIES, 100.0)
    assert zeta > 0.8                      # the damper nearly kills the shuffle mode


def test_sampled_loop_stability_at_100_hz():
    assert loop_spectral_radius(SERIES, 0.0, 100.0) == pytest.approx(1.0, abs=1e-5)   # undamped modes
    assert loop_spectral_radius(SERIES, 100.0, 100.0, delay=0) < 1.0
    assert loop_spectral_radius(SERIES, 100.0, 100.0, delay=1) < 1.0    # the default tolerates a sample
    assert loop_spectral_radius(SERIES, 200.0, 100.0, delay=1) > 1.0
    assert loop_spectral_radius(SERIES, 800.0, 100.0, delay=0) > 1.0


def _closed_loop(law, delay=0, duration=14.0, rate=100.0):
    """The lockstep loop offline: the command from the state it is applied at, held 1/rate s."""
    r = simulate_loop(SERIES, law, manoeuvres.tip_in_out(5.0, 8.0, 150.0, 825.0), duration,
                      rate=rate, delay=delay)
    return r['t'], r['acceleration'], r['speed']


def tip_in_score(t, acc, v):
    """Wd-weighted r.m.s. over 4-14 s (mean removed) and the speed gain over it (m/s)."""
    w = ComfortMeter(1 / (t[1] - t[0])).update(acc)
    sel = (t >= 4.0) & (t < 14.0)
    seg = w[sel] - w[sel].mean()
    return float(np.sqrt(np.mean(seg ** 2))), float(v[sel][-1] - v[sel][0])


@pytest.fixture(scope='module')
def open_loop():
    return tip_in_score(*_closed_loop(None))


def test_plain_damping_gives_the_issues_reference_numbers(open_loop):
    # shared issue 6: gain 50 N·m·s/rad, clamp [0, M_emax]: 54 % reduction, 98.5 % of the speed gain
    aw, dv = tip_in_score(*_closed_loop(ComfortControlLaw(k_d=50.0, rate_limit=0.0)))
    assert 1 - aw / open_loop[0] == pytest.approx(0.54, abs=0.02)
    assert dv / open_loop[1] == pytest.approx(0.985, abs=0.005)


@pytest.mark.parametrize('delay', [0, 1])
def test_default_law_beats_plain_damping_clearly_and_keeps_the_speed(open_loop, delay):
    aw, dv = tip_in_score(*_closed_loop(ComfortControlLaw(), delay=delay))
    assert 1 - aw / open_loop[0] > 0.70
    assert abs(dv / open_loop[1] - 1) < 0.01
