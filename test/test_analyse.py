"""`truck-drivetrain analyse` and the analyser node on real recordings: report, spectra, figures, bad input."""
import csv
import json
import math
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from truck_drivetrain import analysis, cli, spectra
from truck_drivetrain.commands import analyse as analyse_cmd
from truck_drivetrain.manoeuvres import paper
from truck_drivetrain.recording import BagReader, Recorder
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import record, simulate

CLI = [sys.executable, '-m', 'truck_drivetrain']
INTERFACE_KEYS = {'input', 'output', 'sample_rate_hz', 'n_samples', 'segment', 'overlap', 'window',
                  'averages', 'peaks_hz', 'coherence', 'random_error'}
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def paper_bag(tmp_path_factory):
    """What `truck-drivetrain simulate` writes for the paper scenario."""
    path = tmp_path_factory.mktemp('paper') / 'run.mcap'
    record(Run(), path, progress=False)
    return path


def analyse(capsys, *args):
    """Run the subcommand in this process; (exit code, stdout, stderr)."""
    code = cli.main(['analyse', *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope='module')
def paper_report(paper_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp('report')
    assert cli.main(['analyse', str(paper_bag), '--out', str(out)]) == 0
    return out, json.loads((out / 'report.json').read_text())


def test_report_json_and_spectra_csv_are_as_the_interface_says(paper_report):
    out, rep = paper_report
    assert INTERFACE_KEYS <= set(rep)
    assert rep['input']['topic'] == '/engine/torque_applied' and rep['input']['field'] == 'data'
    assert rep['output']['topic'] == '/vehicle/acceleration' and rep['output']['field'] == 'accel.linear.x'
    assert rep['sample_rate_hz'] == 100.0 and rep['n_samples'] == 4096
    assert (rep['segment'], rep['overlap'], rep['window'], rep['averages']) == (1024, 0.5, 'hann', 7)
    assert set(rep['peaks_hz']) == set(analysis.PEAK_KEYS)
    assert all(isinstance(v, list) and all(isinstance(f, float) for f in v) for v in rep['peaks_hz'].values())
    assert set(rep['coherence']) >= {'mean_below_5_hz', 'mean_above_5_hz'}
    assert set(rep['random_error']) >= {'autospectrum', 'cross_spectrum_at_peak', 'coherence_at_peak'}
    assert rep['random_error']['autospectrum'] == pytest.approx(1 / math.sqrt(rep['effective_averages']))
    assert rep['bias_resolution_hz'] == pytest.approx(100 / 1024)
    with open(out / 'spectra.csv', newline='') as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ['frequency_hz', 'input_psd', 'output_psd', 'cross_psd_abs', 'cross_psd_phase_rad',
                       'coherence', 'h1_abs', 'h1_phase_rad']
    assert len(rows) == 1 + 513
    for number, stem in ((7, 'time_histories'), (8, 'coherence'), (9, 'input_spectrum'),
                         (10, 'output_spectrum'), (11, 'cross_spectrum'), (12, 'transfer_function')):
        png = out / f'fig{number:02d}_{stem}.png'
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000
        assert rep['files'][f'fig{number:02d}'] == str(png)


def test_spectra_csv_equals_scipy_signal_on_the_recorded_arrays(paper_bag, paper_report):
    out, _ = paper_report
    with BagReader(paper_bag) as r:
        x = r.read_signal('/engine/torque_applied').values
        y = r.read_signal('/vehicle/acceleration').values
    kw = dict(fs=100.0, nperseg=1024, noverlap=512, window='hann')
    _, pxx = scipy.signal.welch(x, **kw)
    _, pyy = scipy.signal.welch(y, **kw)
    f, pxy = scipy.signal.csd(x, y, **kw)
    data = np.genfromtxt(out / 'spectra.csv', delimiter=',', names=True)
    for col, ref in (('frequency_hz', f), ('input_psd', pxx), ('output_psd', pyy),
                     ('cross_psd_abs', np.abs(pxy)), ('coherence', np.abs(pxy) ** 2 / (pxx * pyy)),
                     ('h1_abs', np.abs(pxy / pxx))):
        assert np.max(np.abs(data[col] - ref)) <= 1e-12 * np.max(np.abs(ref)), col
    np.testing.assert_allclose(data['h1_phase_rad'][1:], np.angle(pxy / pxx)[1:], rtol=0, atol=1e-12)


def test_paper_scenario_peaks_9_86_hz_and_with_paper_settings_0_0977_hz(paper_bag, paper_report, capsys,
                                                                          tmp_path):
    _, rep = paper_report
    assert abs(rep['peaks_hz']['output_autospectrum'][0] - 9.86) <= rep['bias_resolution_hz']
    assert any(abs(f - 9.86) <= rep['bias_resolution_hz'] for f in rep['peaks_hz']['cross_spectrum'][:2])
    assert rep['model']['variant'] == 'paper' and rep['model']['frf'] == 'held'
    code, out, _ = analyse(capsys, paper_bag, '--paper-settings', '--no-plots', '--out', tmp_path)
    assert code == 0
    paper = json.loads((tmp_path / 'report.json').read_text())
    assert (paper['segment'], paper['overlap'], paper['averages']) == (4096, 0.0, 1)
    assert any(abs(f - 0.0977) <= paper['bias_resolution_hz'] / 2
               for f in paper['peaks_hz']['transfer_function'])
    assert any('coherence is 1 by construction' in w for w in paper['warnings'])
    assert 'transfer function peaks' in out and str(tmp_path / 'report.json') in out


def test_comfort_metrics_of_the_acceleration_are_in_the_report(paper_report):
    _, rep = paper_report
    assert rep['comfort']['a_w'] > 0 and rep['comfort']['vdv'] > 0


def _jittered_bag(path, drop_every=97, seed=4):
    """The paper scenario sampled as a loaded real-time recorder would: each 100 Hz sample taken up
    to ±3 ms off its instant (stamps say when), one in ``drop_every`` lost."""
    res = simulate(rate=1000.0)                      # 1 ms records to pick the instants from
    rng = np.random.default_rng(seed)
    k = np.arange(0, res.t.size - 3, 10)[1:] + rng.integers(-3, 4, size=res.t.size // 10 - 1)
    k = k[np.arange(k.size) % drop_every != 5]
    n = res.model.n
    with Recorder(path, res.model.joints) as rec:
        rec.write_states(res.stamps_ns[k], res.states[k, :n], res.states[k, n:], res.acceleration[k],
                         res.torque[k])
    return path


def test_a_jittered_recording_with_lost_samples_analyses_to_the_same_peaks(tmp_path, paper_report, capsys):
    _, offline = paper_report
    bag = _jittered_bag(tmp_path / 'jitter.mcap')
    code, _, err = analyse(capsys, bag, '--no-plots', '--out', tmp_path / 'rep')
    assert code == 0, err
    rep = json.loads((tmp_path / 'rep' / 'report.json').read_text())
    res = rep['output']['resampling']
    assert res['method'] == 'linear' and rep['sample_rate_hz'] == 100.0
    assert res['interval_jitter_s'] > 1e-3 and res['largest_gap_s'] >= 0.014
    df = rep['bias_resolution_hz']
    for key in ('output_autospectrum', 'cross_spectrum', 'transfer_function'):
        assert abs(rep['peaks_hz'][key][0] - offline['peaks_hz'][key][0]) <= df, key
    assert abs(rep['peaks_hz']['output_autospectrum'][0] - 9.86) <= df


def test_signals_at_different_rates_share_one_grid_and_commands_are_held(tmp_path, capsys):
    res = simulate()
    n = res.model.n
    bag = tmp_path / 'rates.mcap'
    with Recorder(bag, res.model.joints) as rec:
        rec.write_states(res.stamps_ns, res.states[:, :n], res.states[:, n:], res.acceleration, res.torque)
        for k in range(0, res.t.size, 5):            # the commands at 20 Hz
            rec.write_command('engine/torque', int(res.stamps_ns[k]), float(res.torque[k]))
    code, _, err = analyse(capsys, bag, '--input', '/engine/torque', '--no-plots', '--out', tmp_path / 'r')
    assert code == 0, err
    rep = json.loads((tmp_path / 'r' / 'report.json').read_text())
    assert rep['sample_rate_hz'] == 100.0
    assert rep['input']['resampling']['method'] == 'hold' and rep['input']['resampling']['rate_hz'] == 20.0
    assert rep['output']['resampling']['method'] == 'exact'
    # Held at 20 Hz, the pulse edges (on multiples of 50 ms) are where they were: same spectra.
    assert abs(rep['peaks_hz']['output_autospectrum'][0] - 9.86) <= rep['bias_resolution_hz']
    assert rep['n_samples'] == 4096


def test_a_joint_by_name_is_a_signal_with_its_unit(paper_bag, tmp_path, capsys):
    code, _, err = analyse(capsys, paper_bag, '--output', '/drivetrain/joint_states:velocity[wheel]',
                           '--no-plots', '--out', tmp_path)
    assert code == 0, err
    rep = json.loads((tmp_path / 'report.json').read_text())
    assert rep['output']['unit'] == 'rad/s' and rep['output']['field'] == 'velocity[wheel]'
    assert 'model' not in rep and 'comfort' not in rep   # not torque -> acceleration


def test_resampling_onto_a_grid_of_the_same_stamps_is_exact():
    t = np.arange(1000) / 100.0
    x, y = np.sin(t), np.cos(t)
    rs = analysis.resample_pair(t, x, t, y)
    assert rs.info['input']['method'] == rs.info['output']['method'] == 'exact'
    np.testing.assert_array_equal(rs.x, x)
    np.testing.assert_array_equal(rs.y, y)
    # Linear interpolation of a linear signal is exact; a hold keeps the previous sample.
    rs2 = analysis.resample_pair(t[::3] + 0.004, 2 * t[::3] + 0.008, t, y, method='linear')
    np.testing.assert_allclose(rs2.x, 2 * (rs2.t + rs2.t0), rtol=0, atol=1e-12)
    rs3 = analysis.resample_pair(t[::10], t[::10], t, y, method='hold')
    np.testing.assert_array_equal(rs3.x, np.floor(np.round((rs3.t + rs3.t0) * 10, 9)) / 10)


def test_the_command_line_constants_agree_with_the_modules():
    assert analyse_cmd.DEFAULT_INPUT == analysis.DEFAULT_INPUT
    assert analyse_cmd.DEFAULT_OUTPUT == analysis.DEFAULT_OUTPUT
    assert analyse_cmd.RESAMPLE_METHODS == analysis.RESAMPLE_METHODS
    assert analyse_cmd.DETRENDS == spectra.DETRENDS


# -- bad input ------------------------------------------------------------------------------------

def _short_bag(path, n=500):
    res = simulate(duration=n / 100.0)
    m = res.model.n
    with Recorder(path, res.model.joints) as rec:
        rec.write_states(res.stamps_ns, res.states[:, :m], res.states[:, m:], res.acceleration, res.torque)
    return path


@pytest.mark.parametrize('case, expected', [
    ('missing', 'not found'),
    ('not_mcap', 'is not an MCAP file'),
    ('no_topic', 'topic /vehicle/accel not in run.mcap; topics: /drivetrain/joint_states'),
    ('no_field', "accel.linear.q"),
    ('no_joint', 'wheel2'),
    ('short', 'shorter than one segment of 1024 samples'),
    ('bad_window', 'window'),
    ('bad_overlap', 'overlap'),
])
def test_bad_input_is_one_line_and_exit_code_2(case, expected, paper_bag, tmp_path, capsys):
    bag, extra = paper_bag, []
    if case == 'missing':
        bag = tmp_path / 'nope.mcap'
    elif case == 'not_mcap':
        bag = tmp_path / 'notes.mcap'
        bag.write_text('time_s,torque_nm\n0,150\n')
    elif case == 'no_topic':
        extra = ['--output', '/vehicle/accel']
    elif case == 'no_field':
        extra = ['--output', '/vehicle/acceleration:accel.linear.q']
    elif case == 'no_joint':
        extra = ['--output', '/drivetrain/joint_states:position[wheel2]']
    elif case == 'short':
        bag = _short_bag(tmp_path / 'short.mcap')
    elif case == 'bad_window':
        extra = ['--window', 'nonesuch']
    elif case == 'bad_overlap':
        extra = ['--overlap', '1.5']
    code, out, err = analyse(capsys, bag, *extra, '--no-plots', '--out', tmp_path / 'out')
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('truck-drivetrain analyse: error: '), err
    assert expected in lines[0]
    if case == 'no_field':
        assert 'accel.linear.x' in lines[0], 'the fields that exist are listed'


def _truncated_copy(src: Path, dst: Path, fraction: float) -> int:
    data = src.read_bytes()
    cut = int(len(data) * fraction)
    dst.write_bytes(data[:cut])
    return cut


@pytest.fixture(scope='module')
def chunked_bag(tmp_path_factory):
    """The paper run written in small chunks (as the node's once-a-second flushes leave it)."""
    path = tmp_path_factory.mktemp('chunked') / 'run.mcap'
    res = simulate()
    n = res.model.n
    with Recorder(path, res.model.joints, chunk_size=64 * 1024) as rec:
        for s in range(0, res.t.size, 256):
            sl = slice(s, s + 256)
            rec.write_states(res.stamps_ns[sl], res.states[sl, :n], res.states[sl, n:],
                             res.acceleration[sl], res.torque[sl])
    return path


def test_a_bag_truncated_mid_chunk_is_analysed_as_far_as_it_is_complete(chunked_bag, tmp_path):
    """In a child process, as a user runs it: exit 0, a warning with what was lost, no traceback."""
    bag = tmp_path / 'cut.mcap'
    _truncated_copy(chunked_bag, bag, 0.7)
    proc = subprocess.run([*CLI, 'analyse', str(bag), '--no-plots', '--out', str(tmp_path / 'r')],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith('truck-drivetrain analyse: warning:')]
    assert warnings and 'truncated' in warnings[0].lower(), proc.stderr
    rep = json.loads((tmp_path / 'r' / 'report.json').read_text())
    assert rep['truncated'] is True and rep['loss'] in rep['warnings'][0]
    assert 1024 < rep['n_samples'] < 4096
    # What was kept is the beginning of the run, sample for sample.
    with BagReader(chunked_bag) as whole, BagReader(bag) as cut:
        a_all = whole.read_signal('/vehicle/acceleration').values
        a_cut = cut.read_signal('/vehicle/acceleration').values
    np.testing.assert_array_equal(a_cut, a_all[:a_cut.size])


def test_a_missing_file_in_a_child_process_is_one_line_without_traceback(tmp_path):
    proc = subprocess.run([*CLI, 'analyse', str(tmp_path / 'nope.mcap'), '--out', str(tmp_path / 'r')],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count('\n') == 1 and 'Traceback' not in proc.stderr
    assert 'not found' in proc.stderr


def test_help_documents_the_exit_codes():
    proc = subprocess.run([*CLI, 'analyse', '--help'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    text = proc.stdout
    assert 'exit codes' in text and 'truncated' in text and '--paper-settings' in text
    for opt in ('--input', '--output', '--segment', '--overlap', '--window', '--out'):
        assert opt in text


# -- the analyser node -----------------------------------------------------------------------------

def _summary_qos():
    from truck_drivetrain.nodes.analyser import SUMMARY_QOS
    return SUMMARY_QOS


def test_analyser_node_writes_the_report_and_latches_a_summary_for_a_late_subscriber(paper_bag, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from nodetools import DISCOVERY_TIMEOUT_S, NodeProcess, RosHarness
    out = tmp_path / 'node_report'
    # The node lingers far longer than the test needs: the test stops it once the summary is
    # received, so a slow discovery cannot outlast the linger.
    with NodeProcess('analyser', params={'bag_path': str(paper_bag), 'out_dir': str(out),
                                         'linger': 600.0}) as node:
        deadline = time.monotonic() + 120
        while not (out / 'report.json').exists() and time.monotonic() < deadline and node.alive():
            time.sleep(0.1)
        assert (out / 'report.json').exists(), node.output[-3000:]
        # Subscribing only now, after the node has published: transient-local delivers it.
        with RosHarness('probe_analyser') as ros:
            got = ros.subscribe('/analysis/summary', DiagnosticArray, _summary_qos())
            assert got.wait_for(1, timeout=DISCOVERY_TIMEOUT_S), node.output[-3000:]
            st = got.last().status[0]
        assert node.alive(), 'the node lingers until stopped'
        assert node.stop(signal.SIGINT, timeout=30) == 0, node.output[-3000:]
    kv = {v.key: v.value for v in st.values}
    rep = json.loads((out / 'report.json').read_text())
    assert st.level == DiagnosticStatus.OK
    assert float(kv['peaks_output_autospectrum_hz'].split(',')[0]) == pytest.approx(
        rep['peaks_hz']['output_autospectrum'][0], rel=1e-3)
    assert float(kv['coherence_mean_below_5_hz']) == pytest.approx(rep['coherence']['mean_below_5_hz'],
                                                                   rel=1e-3)
    assert kv['file_report'] == str(out / 'report.json')
    assert (out / 'fig12_transfer_function.png').exists()


def test_analyser_node_with_a_missing_bag_publishes_an_error_and_exits_2(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from nodetools import DISCOVERY_TIMEOUT_S, NodeProcess, RosHarness
    with RosHarness('probe_analyser_bad') as ros:
        got = ros.subscribe('/analysis/summary', DiagnosticArray, _summary_qos())
        with NodeProcess('analyser', params={'bag_path': str(tmp_path / 'nope.mcap'), 'linger': 600.0}) as node:
            assert got.wait_for(1, timeout=DISCOVERY_TIMEOUT_S + 30), node.output[-3000:]
            # the verdict stands when the linger is cut short
            assert node.stop(signal.SIGINT, timeout=30) == 2, node.output[-3000:]
    st = got.last().status[0]
    assert st.level == DiagnosticStatus.ERROR and 'not found' in st.message
    assert 'Traceback' not in node.output


# -- a bag recorded by the node in real time ---------------------------------------------------------

def test_a_bag_recorded_by_the_node_in_real_time_analyses_to_the_offline_peaks(tmp_path, capsys):
    """The simulator in real time, driven by a pulse of torque commands published on the wall clock
    (they arrive with DDS and scheduling jitter), against the same pulse run offline."""
    from std_msgs.msg import Float64

    from nodetools import RosHarness, SimulatorProcess
    bag, duration = tmp_path / 'realtime.mcap', 15.0
    jitter = random.Random(7)
    with RosHarness('probe_rt_analyse') as ros:
        pub = ros.publisher('/engine/torque', Float64, 1000)
        with SimulatorProcess(params={'record_path': str(bag), 'duration': duration}) as sim:
            sim.wait_ready(ros)
            ros.wait_for_subscribers(pub)
            t0 = time.monotonic()
            while sim.alive() and time.monotonic() - t0 < duration + 10:
                t = time.monotonic() - t0
                pub.publish(Float64(data=825.0 if 3.0 <= t < 6.0 else 150.0))
                # a quiet machine delivers almost on time: add jitter a busy one would have
                time.sleep(0.02 + jitter.uniform(0.0, 0.004))
            assert sim.wait_exit(60) == 0, sim.output[-3000:]
    with BagReader(bag) as r:
        applied = r.read_signal('/engine/torque_applied')
        commands = r.read_signal('/engine/torque')
    assert commands.values.size > 500 and np.std(np.diff(commands.t)) > 1e-4, 'received with jitter'
    # The offline run of the pulse the node actually applied.
    high = applied.t[applied.values > 500]
    spec = Run(duration=round(applied.t[-1] + 0.01, 2),
               manoeuvre=paper(t_on=float(high[0]), t_off=float(high[-1]) + 0.01))
    offline_bag = tmp_path / 'offline.mcap'
    record(spec, offline_bag, progress=False)
    reports = {}
    for name, b, inp in (('node', bag, '/engine/torque_applied'), ('offline', offline_bag, '/engine/torque_applied'),
                         ('node_commands', bag, '/engine/torque')):
        code, _, err = analyse(capsys, b, '--input', inp, '--segment', '512', '--no-plots',
                               '--out', tmp_path / name)
        assert code == 0, err
        reports[name] = json.loads((tmp_path / name / 'report.json').read_text())
    off = reports['offline']
    df = off['bias_resolution_hz']
    for name in ('node', 'node_commands'):
        rep = reports[name]
        for key in ('output_autospectrum', 'transfer_function'):
            assert abs(rep['peaks_hz'][key][0] - off['peaks_hz'][key][0]) <= df, (name, key)
        assert abs(rep['peaks_hz']['output_autospectrum'][0] - 9.86) <= df
    assert reports['node_commands']['input']['resampling']['method'] == 'hold'


def test_svg_on_request_and_the_model_variant_from_the_bag(tmp_path, capsys):
    bag = tmp_path / 'series.mcap'
    record(Run(model='series', duration=20.48), bag, progress=False)
    code, _, err = analyse(capsys, bag, '--svg', '--out', tmp_path / 'r')
    assert code == 0, err
    rep = json.loads((tmp_path / 'r' / 'report.json').read_text())
    assert rep['model']['variant'] == 'series'
    # The series driveline's shuffle mode (MODEL.md: 1.33 Hz) is marked, and H1 sees it.
    shuffle = [m for m in rep['model']['modes'] if 1.0 < m['frequency_hz'] < 2.0]
    assert shuffle and abs(rep['peaks_hz']['transfer_function'][0] - shuffle[0]['frequency_hz']) \
        <= rep['bias_resolution_hz']
    svg = Path(rep['files']['fig12_svg'])
    assert svg.suffix == '.svg' and svg.read_text()[:200].lstrip().startswith('<?xml')


# -- a record that spans shifts ----------------------------------------------------------------

SHIFT_12 = """time_s,torque_nm,clutch,gear
0,600,1,1
1.0,600,1,
1.2,0,1,
1.3,0,0,
1.35,0,0,2
2.35,0,0,
2.55,0,1,
2.75,600,1,
6.0,600,1,
"""


def test_analyse_warns_when_the_record_spans_a_shift_and_clutch_mode_changes(tmp_path, paper_bag, capsys):
    # a 1 -> 2 shift on amt12 recorded by simulate (drivetrain/gearbox and drivetrain/clutch in the bag)
    from truck_drivetrain.manoeuvres import from_csv, profile_inputs
    from truck_drivetrain.params import load_params
    csv_path = tmp_path / 'shift.csv'
    csv_path.write_text(SHIFT_12)
    params = load_params(Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml')
    run = Run(model='series', duration=6.0, manoeuvre=from_csv(csv_path), inputs=profile_inputs(csv_path),
              initial_speed=2.0)
    bag = tmp_path / 'shift.mcap'
    record(run, bag, params=params, progress=False)
    with BagReader(bag) as reader:
        gear = reader.read_signal(analysis.GEAR_ENGAGED)
        mode = reader.read_signal(analysis.CLUTCH_MODE)
    # the record's own story: gear 1, 0 while changing, then 2; the clutch stuck, free, and back
    assert set(np.unique(gear.values)) == {0.0, 1.0, 2.0}
    g_left = float(gear.t[np.flatnonzero(np.asarray(gear.values) != 1.0)[0]])
    modes = np.asarray(mode.values)
    m_changes = int(np.count_nonzero(np.diff(modes)))
    assert m_changes >= 2 and 2.0 in modes
    code, _, err = analyse(capsys, bag, '--out', tmp_path / 'rep', '--no-plots', '--segment', '256')
    assert code == 0, err
    warn = [ln for ln in err.splitlines() if '1 shift(s)' in ln]
    assert len(warn) == 1, err
    assert f'(gears 1 -> 2; at t = {g_left:.3f} s)' in warn[0]
    assert f'{m_changes} clutch mode change(s)' in warn[0] and 'mix two linear systems' in warn[0]
    rep = json.loads((tmp_path / 'rep' / 'report.json').read_text())
    assert rep['switching']['shifts'] == 1 and rep['switching']['gears'] == [1, 2]
    assert rep['switching']['shift_times_s'] == [pytest.approx(g_left)]
    assert rep['switching']['clutch_mode_changes'] == m_changes
    # a record without gearbox or clutch: no such section, no such warning
    plain = analysis.run_report(paper_bag, tmp_path / 'plain', plots=False)
    assert 'switching' not in plain and not any('shift' in w for w in plain['warnings'])


def test_switching_summary_counts_a_shift_through_neutral_once():
    t = np.arange(10.0)
    s = analysis.switching_summary((t, [1, 1, 0, 0, 2, 2, 0, 3, 3, 3]), (t, [0, 0, 2, 2, 1, 0, 0, 0, 0, 0]))
    assert s == {'shifts': 2, 'shift_times_s': [2.0, 6.0], 'gears': [1, 2, 3], 'clutch_mode_changes': 3,
                 'clutch_change_times_s': [2.0, 4.0, 5.0]}
    assert analysis.switching_summary((t, [1, 1, 0, 0, 2, 2, 0, 3, 3, 3]), window=(0.0, 3.0))['shifts'] == 0
