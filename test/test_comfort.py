"""ISO 2631-1 Wd weighting and comfort metrics (truck_drivetrain.comfort), and the `comfort` command."""
import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
import scipy.signal

from truck_drivetrain import comfort
from truck_drivetrain.comfort import ComfortError, ComfortMeter, metrics, wd_response, wd_sos

# One-third-octave centre frequencies 0.5-80 Hz (ISO 2631-1:1997 Table 3 rows).
THIRD_OCTAVES = np.array([0.5, 0.63, 0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.15, 4.0, 5.0, 6.3, 8.0,
                          10.0, 12.5, 16.0, 20.0, 25.0, 31.5, 40.0, 50.0, 63.0, 80.0])

# Source: ISO 2631-1:1997 Table 3, column Wd (weighting factor x 1000, divided here by 1000).
# Transcribed from the standard's table; each value is checked below against an
# evaluation of the Annex A definition (test_table3_agrees_with_annex_a) so a
# transcription slip cannot pass silently.
ISO_TABLE3_WD = np.array([0.853, 0.944, 0.992, 1.011, 1.008, 0.968, 0.890, 0.776, 0.642, 0.512,
                          0.409, 0.323, 0.253, 0.202, 0.161, 0.125, 0.100, 0.0800, 0.0632, 0.0494,
                          0.0388, 0.0295, 0.0211])


def annex_a_wd(f):
    """|Wd(j2πf)| from ISO 2631-1:1997 Annex A (A.2), written out here independently of the code.

    Source of the parameters: ISO 2631-1:1997 Table A.1 (= ISO 8041:2005 Table),
    Wd: f1 = 0.4 Hz, f2 = 100 Hz, Q1 = Q2 = 1/sqrt(2), f3 = f4 = 2 Hz, Q4 = 0.63,
    f5 = f6 = infinity, K = 1. Each stage's magnitude from its real/imaginary parts.
    """
    f = np.asarray(f, dtype=float)
    w = 2 * np.pi * f
    w1, w2, w3, w4 = 2 * np.pi * 0.4, 2 * np.pi * 100.0, 2 * np.pi * 2.0, 2 * np.pi * 2.0
    q = 1 / math.sqrt(2)
    # high-pass s²/(s² + ω1 s/Q + ω1²) at s = jω: ω² / |ω1² − ω² + jω ω1/Q|
    hp = w ** 2 / np.hypot(w1 ** 2 - w ** 2, w * w1 / q)
    # low-pass ω2²/(s² + ω2 s/Q + ω2²)
    lp = w2 ** 2 / np.hypot(w2 ** 2 - w ** 2, w * w2 / q)
    # a-v transition (1 + s/ω3) / (1 + s/(Q4 ω4) + s²/ω4²)
    av = np.hypot(1.0, w / w3) / np.hypot(1.0 - (w / w4) ** 2, w / (0.63 * w4))
    return hp * lp * av


def db(x):
    return 20 * np.log10(x)


def test_table3_agrees_with_annex_a():
    # The two references agree to rounding (three significant figures, < 0.05 dB).
    assert np.max(np.abs(db(ISO_TABLE3_WD / annex_a_wd(THIRD_OCTAVES)))) < 0.05


def test_analog_wd_is_the_annex_a_definition():
    f = np.geomspace(0.01, 400, 300)
    np.testing.assert_allclose(np.abs(wd_response(f)), annex_a_wd(f), rtol=1e-12)


@pytest.mark.parametrize('fs', [1000.0, 2000.0])
def test_digital_wd_within_half_a_db_of_table3_at_every_third_octave(fs):
    _, h = scipy.signal.sosfreqz(wd_sos(fs), worN=THIRD_OCTAVES, fs=fs)
    err_table = db(np.abs(h) / ISO_TABLE3_WD)
    err_annex = db(np.abs(h) / annex_a_wd(THIRD_OCTAVES))
    worst = int(np.argmax(np.abs(err_table)))
    assert np.all(np.abs(err_table) <= 0.5), \
        f'{THIRD_OCTAVES[worst]} Hz: {err_table[worst]:+.3f} dB from ISO 2631-1 Table 3'
    assert np.all(np.abs(err_annex) <= 0.5)


@pytest.mark.parametrize('fs', [10.0, 50.0, 100.0, 200.0, 250.0, 500.0, 999.0])
def test_digital_wd_below_1khz_stays_within_0p3_db_up_to_045_fs(fs):
    # The low-rate design (exact poles, fitted numerator): where the bilinear
    # transform would lose 7.7 dB at 40 Hz for the simulator's 100 Hz.
    f = np.geomspace(0.1, min(0.45 * fs, 100.0), 200)
    _, h = scipy.signal.sosfreqz(wd_sos(fs), worN=f, fs=fs)
    err = db(np.abs(h) / annex_a_wd(f))
    assert np.max(np.abs(err)) < 0.3, f'{f[np.argmax(np.abs(err))]:.2f} Hz: {err.max():+.3f} dB'
    # and it blocks DC exactly (the double zero at z = 1)
    assert abs(scipy.signal.sosfreqz(wd_sos(fs), worN=[0.0])[1][0]) < 1e-12


@pytest.mark.parametrize('fs', [100.0, 1000.0])
@pytest.mark.parametrize('f', [1.0, 2.0, 4.0, 8.0])
def test_aw_and_vdv_of_a_sine_are_amplitude_times_weight(fs, f):
    A = 0.7                                    # m/s²
    t = np.arange(0, 60.0, 1 / fs)
    m = metrics(t, A * np.sin(2 * np.pi * f * t), window=(20.0, 60.0))   # 40 s, whole periods
    W = annex_a_wd(f)
    T = 40.0
    assert m['a_w'] == pytest.approx(A * W / math.sqrt(2), rel=0.01)
    # ∫ (A W sin)^4 dt over whole periods = (A W)^4 · 3T/8
    assert m['vdv'] == pytest.approx(A * W * (3 * T / 8) ** 0.25, rel=0.01)
    assert m['mtvv'] == pytest.approx(A * W / math.sqrt(2), rel=0.01)
    assert m['crest_factor'] == pytest.approx(math.sqrt(2), rel=0.01)
    assert m['duration_s'] == pytest.approx(T)


def test_jerk_is_the_backward_difference_of_the_unweighted_acceleration():
    fs, f, A = 1000.0, 3.0, 0.4
    t = np.arange(0, 10.0, 1 / fs)
    m = metrics(t, A * np.sin(2 * np.pi * f * t))
    # slope of the chord over one sample: amplitude 2A sin(πf/fs)·fs
    amp = 2 * A * math.sin(math.pi * f / fs) * fs
    assert m['peak_jerk'] == pytest.approx(amp, rel=1e-4)
    assert m['rms_jerk'] == pytest.approx(amp / math.sqrt(2), rel=1e-3)
    assert amp == pytest.approx(A * 2 * math.pi * f, rel=1e-4)   # ≈ the derivative at 1 kHz


def test_streaming_blocks_equal_whole_array_sosfilt():
    rng = np.random.default_rng(7)
    fs = 1000.0
    a = rng.standard_normal(20000) * 0.3 + 0.1
    meter = ComfortMeter(fs)
    cuts = np.sort(rng.choice(np.arange(1, len(a)), 60, replace=False))
    out = np.concatenate([meter.update(b) for b in np.split(a, cuts)])
    sos = wd_sos(fs)
    ref = scipy.signal.sosfilt(sos, a, zi=scipy.signal.sosfilt_zi(sos) * a[0])[0]
    assert np.max(np.abs(out - ref)) <= 1e-12
    whole = ComfortMeter(fs)
    whole.update(a)
    for k, v in whole.metrics().items():
        assert meter.metrics()[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k


def test_running_rms_is_the_one_second_linear_average():
    fs = 100.0
    meter = ComfortMeter(fs, tau=1.0)
    rng = np.random.default_rng(3)
    aw = meter.update(rng.standard_normal(500))
    sq = np.concatenate([np.zeros(100), aw ** 2])
    assert meter.running_rms == pytest.approx(math.sqrt(sq[-100:].mean()), rel=1e-12)
    mtvv = max(math.sqrt(sq[k - 100:k].mean()) for k in range(101, len(sq) + 1))
    assert meter.metrics()['mtvv'] == pytest.approx(mtvv, rel=1e-12)


def test_a_steadily_accelerating_truck_is_comfortable():
    # The filter starts in steady state: a constant 0.5 m/s² has no weighted content.
    t = np.arange(0, 20, 0.01)
    m = metrics(t, np.full_like(t, 0.5))
    assert m['a_w'] < 1e-12 and m['vdv'] < 1e-12 and m['peak_jerk'] == 0.0


def test_uneven_stamps_are_interpolated_onto_a_grid():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 30, 3000))
    t_u, a_u, fs = comfort.resample_uniform(t, np.sin(t))
    assert np.allclose(np.diff(t_u), 1 / fs) and fs == pytest.approx(1 / np.median(np.diff(t)))
    assert np.max(np.abs(a_u - np.sin(t_u))) < 1e-3
    # uniform stamps are used as they are
    t2 = np.arange(100) / 100.0
    assert comfort.resample_uniform(t2, t2)[0] is not None
    np.testing.assert_array_equal(comfort.resample_uniform(t2, t2)[1], t2)
    # a repeated stamp keeps its last sample
    _, a3, _ = comfort.resample_uniform([0.0, 0.01, 0.01, 0.02], [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(a3, [1.0, 3.0, 4.0])


@pytest.mark.parametrize('t, a, fs, expect', [
    ([0.0, 0.02, 0.01], [0, 0, 0], None, 'decrease at sample 2'),
    ([0.0, 0.01], [0.0, float('nan')], None, 'not finite'),
    ([0.0], [0.0], None, 'at least 2'),
    (np.arange(50) / 5.0, np.zeros(50), None, 'too low'),
    ([0, 1, 2], [0, 1], None, 'one stamp per sample'),
])
def test_bad_signals_are_refused_with_a_reason(t, a, fs, expect):
    with pytest.raises(ComfortError, match=expect):
        metrics(t, a, fs=fs)


def test_window_must_hold_samples():
    t = np.arange(1000) / 100.0
    with pytest.raises(ComfortError, match='empty'):
        metrics(t, np.zeros(1000), window=(5.0, 5.0))
    with pytest.raises(ComfortError, match='holds no sample'):
        metrics(t, np.zeros(1000), window=(50.0, 60.0))


@pytest.fixture(scope='module')
def series_run(tmp_path_factory):
    path = tmp_path_factory.mktemp('comfort') / 'series.mcap'
    subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'simulate', '--model', 'series',
                    '--duration', '14', '--out', str(path)], check=True, capture_output=True)
    return path


def _cli(*args):
    return subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'comfort', *map(str, args)],
                          capture_output=True, text=True)


def test_comfort_command_json_equals_metrics_of_the_recorded_signal(series_run):
    from truck_drivetrain.recording import read_signal
    r = _cli(series_run, '--json', '--window', '4,14')
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    sig = read_signal(series_run, '/vehicle/acceleration')
    ref = metrics(sig.t, sig.values, window=(4.0, 14.0))
    for key in comfort.METRIC_KEYS:
        assert rep[key] == pytest.approx(ref[key], rel=1e-12), key
    assert rep['sample_rate_hz'] == 100.0 and rep['resampled'] is False
    assert rep['topic'] == '/vehicle/acceleration' and rep['field'] == 'accel.linear.x'
    # the tip-in/tip-out of the series model shakes: a_w well above zero, and MTVV above a_w
    assert 0.05 < rep['a_w'] < rep['mtvv']
    text = _cli(series_run)
    assert text.returncode == 0 and 'a_w' in text.stdout and 'm/s^1.75' in text.stdout


@pytest.mark.parametrize('args, expect', [
    (('--topic', '/nope'), 'not in'),
    (('--rate', '5'), 'too low'),
    (('--window', '30,40'), 'holds no sample'),
])
def test_comfort_command_bad_input_is_one_line_and_exit_2(series_run, args, expect):
    r = _cli(series_run, *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and 'Traceback' not in r.stderr


def test_comfort_command_missing_file(tmp_path):
    r = _cli(tmp_path / 'none.mcap')
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- shift comfort
# One hand-made 2 -> 3 upshift at 100 Hz whose every metric is known by construction:
#   request at 2.0 s; gear 2 out at 2.3 s, neutral, gear 3 in at 2.8 s; clutch slipping 30 rad/s
#   with 200 N·m from 2.8 to 3.0 s, locked after (energy 30·200·0.2 = 1200 J);
#   drive torque 500 N·m, linear to 0 over 2.0-2.2 s, 0 to 3.0 s, linear to 500 over 3.0-3.4 s
#   (below 250 N·m from 2.1 to 3.2 s: 1.1 s, depth 1);
#   wheels at 10 rad/s, ratios 10 and 8: engine 100 rad/s, up to 110 at 2.5 s (a flare of 10),
#   down to 80 at 2.8 s;
#   acceleration 0.5, linear to 0 over 2.0-2.2 s (jerk 2.5), 0, linear to 0.5 over 3.0-3.1 s (jerk 5);
#   the play open 2.2-2.6 s, closing at 0.8 rad/s; another closing at 8 s, outside the shift.
def _hand_shift():
    t = np.round(np.arange(0, 1000) * 0.01, 10)
    ramp = lambda t0, t1: np.clip((t - t0) / (t1 - t0), 0.0, 1.0)  # noqa: E731
    req = np.where(t < 2.0, 2, 3)
    gear = np.where(t < 2.3, 2, np.where(t < 2.8, 0, 3))
    slip = np.where((t >= 2.8) & (t < 3.0), 30.0, 0.0)
    tc = np.where((t >= 2.8) & (t < 3.0), 200.0, 0.0)
    torque = 500.0 * (1 - ramp(2.0, 2.2)) + 500.0 * ramp(3.0, 3.4) * (t >= 3.0)
    w_w = np.full(t.size, 10.0)
    w_e = np.interp(t, [0, 2.3, 2.5, 2.8, 10], [100, 100, 110, 80, 80])
    a = 0.5 * (1 - ramp(2.0, 2.2)) + 0.5 * ramp(3.0, 3.1) * (t >= 3.0)
    popen = np.where(((t >= 2.2) & (t < 2.6)) | ((t >= 7.5) & (t < 8.0)), 1.0, 0.0)
    pspeed = np.where(np.isclose(t, 2.6), 0.8, np.where(np.isclose(t, 8.0), 3.0, 0.1))
    return dict(t=t, gear=gear, engine_speed=w_e, wheel_speed=w_w, acceleration=a, requested=req,
                clutch_slip=slip, clutch_torque=tc, drive_torque=torque, play_open=popen, play_speed=pspeed)


def test_a_hand_made_shift_has_its_known_metrics():
    rows = comfort.shift_metrics(**_hand_shift(), ratios={2: 10.0, 3: 8.0}, post_s=1.0)
    assert len(rows) == 1
    r = rows[0]
    assert set(r) == set(comfort.SHIFT_KEYS)
    assert (r['kind'], r['from_gear'], r['to_gear'], r['complete']) == ('upshift', 2, 3, True)
    assert r['t_start'] == pytest.approx(2.0) and r['t_engaged'] == pytest.approx(2.8)
    assert r['t_end'] == pytest.approx(3.0) and r['shift_time_s'] == pytest.approx(1.0)
    assert r['torque_before_nm'] == pytest.approx(500.0) and r['torque_min_nm'] == 0.0
    assert r['interruption_s'] == pytest.approx(1.1, abs=1e-9)
    assert r['interruption_depth'] == pytest.approx(1.0)
    assert r['peak_jerk'] == pytest.approx(5.0)
    assert r['engine_flare_rad_s'] == pytest.approx(10.0)
    assert r['clunk_count'] == 1 and r['clunk_speed_rad_s'] == pytest.approx(0.8)
    assert r['clutch_energy_j'] == pytest.approx(1200.0)


def test_a_dip_after_engagement_is_the_shuffle_not_the_interruption():
    sig = _hand_shift()
    t = sig['t']
    dip = (t >= 3.6) & (t < 3.7)
    sig['drive_torque'] = np.where(dip, -200.0, sig['drive_torque'])    # reversed in the shuffle
    r = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0}, post_s=1.0)[0]
    assert r['interruption_s'] == pytest.approx(1.1, abs=1e-9)
    assert r['interruption_depth'] == pytest.approx(1.4)                # 1 - (-200)/500


def test_the_ratios_estimated_from_the_record_give_the_same_flare():
    rows = comfort.shift_metrics(**_hand_shift(), post_s=1.0)
    assert rows[0]['engine_flare_rad_s'] == pytest.approx(10.0)


def test_without_requests_a_shift_starts_where_the_gear_goes_out():
    sig = _hand_shift()
    del sig['requested']
    r = comfort.shift_metrics(**sig, post_s=1.0)[0]
    assert r['t_start'] == pytest.approx(2.3) and r['shift_time_s'] == pytest.approx(0.7)
    assert (r['kind'], r['from_gear'], r['to_gear']) == ('upshift', 2, 3)


def test_the_shift_vdv_is_that_of_the_weighted_acceleration_over_the_shift():
    # A 4 Hz sine through the shift: VDV = A·|Wd(4 Hz)|·(3T/8)^¼ over T s of whole cycles
    sig = _hand_shift()
    t = sig['t']
    sig['acceleration'] = 0.3 * np.sin(2 * np.pi * 4.0 * t)
    r = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0}, post_s=1.0)[0]
    T = 2.0 + 0.01        # 2.0 s to 4.0 s, both ends in
    expected = 0.3 * abs(wd_response(4.0)) * (3 * T / 8) ** 0.25
    assert r['vdv'] == pytest.approx(expected, rel=0.03)
    assert r['peak_jerk'] == pytest.approx(0.3 * 2 * np.pi * 4.0, rel=0.02)


def test_a_coasting_shift_has_no_interruption_depth():
    sig = _hand_shift()
    sig['drive_torque'] = np.full(sig['t'].size, -50.0)
    r = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0})[0]
    assert math.isnan(r['interruption_depth']) and math.isnan(r['interruption_s'])
    assert r['torque_before_nm'] == -50.0
    # a few N·m before it (coasting on the clutch's drag) is not a torque to interrupt either
    sig['drive_torque'] = np.full(sig['t'].size, 5.0)
    r = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0})[0]
    assert math.isnan(r['interruption_depth'])
    r = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0}, min_torque=1.0)[0]
    assert r['interruption_depth'] == pytest.approx(0.0)


def test_a_hand_made_launch_has_its_known_metrics():
    # at rest in gear 1; the clutch takes 400 N·m at 1.0 s with the engine at 100 rad/s, the slip
    # falls linearly from 100 to 0 rad/s over 1.0-3.0 s (energy 400·100·2/2 = 40 kJ, held samples)
    t = np.round(np.arange(0, 600) * 0.01, 10)
    gear = np.ones(t.size, int)
    slip = np.where(t < 1.0, 100.0, np.clip(100.0 * (3.0 - t) / 2.0, 0.0, None))
    tc = np.where((t >= 1.0) & (t < 3.0), 400.0, 50.0 * (t >= 3.0))
    w_e = np.where(t < 2.0, 100.0, np.interp(t, [2.0, 2.5, 3.0, 6.0], [100.0, 104.0, 100.0, 120.0]))
    w_w = (w_e - slip) / 30.0
    a = np.gradient(w_w, t) * 0.5
    r = comfort.shift_metrics(t, gear, w_e, w_w, a, clutch_slip=slip, clutch_torque=tc)
    assert len(r) == 1
    r = r[0]
    assert (r['kind'], r['from_gear'], r['to_gear'], r['complete']) == ('launch', 0, 1, True)
    assert r['t_start'] == pytest.approx(1.0) and r['t_end'] == pytest.approx(2.99)
    held = np.sum(400.0 * np.abs(slip[100:299]) * 0.01)
    assert r['clutch_energy_j'] == pytest.approx(held) and r['clutch_energy_j'] == pytest.approx(40000, rel=0.01)
    assert r['engine_flare_rad_s'] == pytest.approx(104.0 - w_e[299])
    assert math.isnan(r['interruption_s']) and math.isnan(r['clunk_speed_rad_s'])


def test_a_shift_the_record_ends_in_is_reported_incomplete():
    sig = {k: v[:260] for k, v in _hand_shift().items()}
    r = comfort.shift_metrics(**sig)[0]
    assert r['complete'] is False and math.isnan(r['t_end']) and math.isnan(r['shift_time_s'])


@pytest.mark.parametrize('change, words', [
    (dict(gear=np.zeros(5)), 'gear has 5 samples for 1000 time stamps'),
    (dict(acceleration=np.full(1000, np.nan)), 'acceleration: sample 0 is nan'),
    (dict(play_speed=None), 'play_open and play_speed come together'),
    (dict(interruption_level=1.5), 'interruption_level = 1.5'),
    (dict(t=np.zeros(1000)), 't does not increase at sample 1'),
])
def test_bad_shift_records_are_refused(change, words):
    sig = _hand_shift()
    sig.update(change)
    with pytest.raises(ComfortError, match=re.escape(words)):
        comfort.shift_metrics(**sig)


def test_the_shift_table_prints_and_writes(tmp_path):
    rows = comfort.shift_metrics(**_hand_shift(), ratios={2: 10.0, 3: 8.0})
    text = comfort.shift_table_text(rows)
    assert 'upshift' in text and 'clutch J' in text and '1200' in text
    comfort.write_shift_table(tmp_path / 's.csv', rows)
    lines = (tmp_path / 's.csv').read_text().splitlines()
    assert lines[0].split(',') == list(comfort.SHIFT_KEYS) and len(lines) == 2


def test_the_shift_figure_has_gear_speed_slip_acceleration_and_jerk(tmp_path):
    from truck_drivetrain import plots
    sig = _hand_shift()
    rows = comfort.shift_metrics(**sig, ratios={2: 10.0, 3: 8.0})
    fig = plots.shift_figure(sig['t'], sig['gear'], sig['engine_speed'], sig['acceleration'],
                             clutch_slip=sig['clutch_slip'], requested=sig['requested'], events=rows)
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ['gear', 'engine speed (rpm)', 'clutch slip (rad/s)', 'acceleration (m/s²)',
                      'jerk (m/s³)']
    fig.savefig(tmp_path / 'shifts.png')
    assert (tmp_path / 'shifts.png').stat().st_size > 0
    spans = [p for p in fig.axes[0].patches]
    assert len(spans) == len(rows)              # each shift shaded


def test_comfort_monitor_reports_the_shift_table_of_what_it_received():
    """Over DDS: the hand-made shift on the plant's topics; the monitor's table is shift_metrics of it."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import AccelStamped
    from sensor_msgs.msg import JointState

    from nodetools import DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, NodeProcess, RosHarness

    sig = _hand_shift()
    n = sig['t'].size
    stamps = [divmod(k * 10_000_000, 1_000_000_000) for k in range(n)]
    t_node = np.array([sec * 1_000_000_000 + ns for sec, ns in stamps]) * 1e-9
    expected = comfort.shift_metrics(**{**sig, 't': t_node, 'drive_torque': None})
    assert len(expected) == 1 and expected[0]['complete']

    def stamped(msg, k):
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamps[k]
        return msg

    node = NodeProcess('comfort_monitor', params={'period': 0.2, 'sample_rate': 100.0}).start()
    try:
        with RosHarness('shift_probe') as ros:
            def shifts_status(arr):
                st = [s for s in arr.status if s.name == 'comfort: shifts']
                return {kv.key: kv.value for kv in st[0].values} if st else None

            def samples(arr):   # the ISO status: samples weighted so far
                return int({kv.key: kv.value for kv in arr.status[0].values}.get('samples', 0))
            reports = ros.subscribe('/comfort', DiagnosticArray, 100, keep=shifts_status)
            weighted = ros.subscribe('/comfort', DiagnosticArray, 100, keep=samples)
            pubs = {name: ros.publisher(name, typ, 2000) for name, typ in (
                ('/vehicle/acceleration', AccelStamped), ('/drivetrain/gearbox', JointState),
                ('/drivetrain/joint_states', JointState), ('/drivetrain/clutch', JointState),
                ('/drivetrain/backlash', JointState))}
            for p in pubs.values():
                ros.wait_for_subscribers(p, timeout=STARTUP_TIMEOUT_S)
            for k in range(n):
                if k and k % 100 == 0:   # in chunks the node's queues hold, each taken before the next
                    assert weighted.wait_for(1, timeout=DISCOVERY_TIMEOUT_S, where=lambda m: m >= k), \
                        node.output[-2000:]
                a = AccelStamped()
                a.accel.linear.x = float(sig['acceleration'][k])
                pubs['/vehicle/acceleration'].publish(stamped(a, k))
                pubs['/drivetrain/gearbox'].publish(stamped(JointState(
                    name=['gear', 'requested'], position=[float(sig['gear'][k]), float(sig['requested'][k])]), k))
                pubs['/drivetrain/joint_states'].publish(stamped(JointState(
                    name=['flywheel', 'wheel'], velocity=[float(sig['engine_speed'][k]),
                                                          float(sig['wheel_speed'][k])]), k))
                pubs['/drivetrain/clutch'].publish(stamped(JointState(
                    name=['clutch'], position=[1.0], velocity=[float(sig['clutch_slip'][k])],
                    effort=[float(sig['clutch_torque'][k])]), k))
                pubs['/drivetrain/backlash'].publish(stamped(JointState(
                    name=['half_shafts', 'play_open'], position=[0.0, float(sig['play_open'][k])],
                    velocity=[float(sig['play_speed'][k]), 0.0]), k))
            assert reports.wait_for(1, timeout=DISCOVERY_TIMEOUT_S + 30,
                                    where=lambda v: v is not None and v['samples'] == str(n)), node.output[-2000:]
            got = next(v for v in reports.snapshot() if v is not None and v['samples'] == str(n))
    finally:
        assert node.stop() == 0, node.output[-2000:]
    assert got['shifts'] == '1' and got['launches'] == '0'
    for key in comfort.SHIFT_KEYS:
        want, have = expected[0][key], got[f'event_0_{key}']
        if isinstance(want, str) or isinstance(want, (bool, int)):
            assert have == str(want), key
        elif math.isnan(want):
            assert have == 'nan', key
        else:
            assert float(have) == pytest.approx(want, rel=1e-8), key
    assert float(got['clutch_energy_total_j']) == pytest.approx(1200.0)


def test_comfort_monitor_keeps_no_growing_record_without_a_gearbox():
    """A plant without a gearbox: the shift table's store stays at its short tail; with one it grows."""
    import rclpy
    from geometry_msgs.msg import AccelStamped
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    from truck_drivetrain.nodes.comfort_monitor import _PRE_GEARBOX, ComfortMonitorNode

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = ComfortMonitorNode(context=ctx)
        try:
            def feed(k0, k1):
                for k in range(k0, k1):
                    a = AccelStamped()
                    a.header.stamp.sec, a.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
                    node._on_accel(a)
                    js = JointState(name=['flywheel', 'wheel'], velocity=[100.0, 1.0])
                    js.header.stamp = a.header.stamp
                    node._on_states(js)
            feed(0, 3 * _PRE_GEARBOX)
            assert len(node._rec['acc']) == len(node._rec['speeds']) == _PRE_GEARBOX
            assert node.shift_status() is None
            g = JointState(name=['gear', 'requested'], position=[1.0, 1.0])
            g.header.stamp.sec, g.header.stamp.nanosec = divmod(3 * _PRE_GEARBOX * 10_000_000, 1_000_000_000)
            node._on_gearbox(g)
            feed(3 * _PRE_GEARBOX, 4 * _PRE_GEARBOX)
            assert len(node._rec['acc']) == 2 * _PRE_GEARBOX
            st = node.shift_status()
            assert st is not None and st.message == '0 shifts, 0 launches'
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
