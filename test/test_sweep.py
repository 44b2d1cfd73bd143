"""Parameter sweeps (issue 5): batched runs equal one-by-one runs, Dask equals in-process, the CLI."""
import csv
import json
import math

from pathlib import Path

import numpy as np
import pytest

from truck_drivetrain import comfort, sweep
from truck_drivetrain import sensitivity as sens
from truck_drivetrain.cli import main as cli_main
from truck_drivetrain.model import DrivetrainModel, System
from truck_drivetrain.params import ParameterError, Params
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import simulate

P = Params()
SHORT = Run(duration=10.24)


# -- the design ---------------------------------------------------------------------------------------

def test_grid_forms():
    assert sweep.parse_grid('c_s=10000:20000:3')[1].tolist() == [10000.0, 15000.0, 20000.0]
    assert sweep.parse_grid('k34=4000,5000')[1].tolist() == [4000.0, 5000.0]
    assert sweep.parse_grid('m=20000')[1].tolist() == [20000.0]


@pytest.mark.parametrize('spec,fragment', [
    ('cs=1:2:3', "unknown parameter 'cs'; known parameters: c_s"),
    ('c_s=1:2', "expected NAME=MIN:MAX:N"),
    ('c_s=2:1:3', 'MIN 2 >= MAX 1'),
    ('c_s=1:2:1', 'N = 1'),
    ('c_s=-5:5:3', "'c_s' = -5.0; a stiffness must be > 0"),
    ('c_s', 'expected NAME=MIN:MAX:N'),
    ('c_s=a:b:3', "'a' is not a number"),
])
def test_bad_grid_is_refused(spec, fragment):
    with pytest.raises(ParameterError, match=None) as exc:
        sweep.parse_grid(spec)
    assert fragment in str(exc.value)


def test_bad_range_is_refused():
    with pytest.raises(ParameterError, match='must be >= 0'):
        sweep.parse_range('k34=-1:5')
    with pytest.raises(ParameterError, match='finite MIN < MAX'):
        sweep.parse_range('k34=5:1')
    with pytest.raises(ParameterError, match=r'must lie in \(0, 1\]'):
        sweep.parse_range('eta_u=0.5:1.5')


def test_design_crosses_grid_with_one_random_sample_reproducibly():
    grid = [sweep.parse_grid('c_s=10000:20000:3'), sweep.parse_grid('k34=4000,8000')]
    ranges = [sweep.parse_range('c2=4e5:9e5')]
    a = sweep.design(grid, ranges, 4, seed=7)
    b = sweep.design(grid, ranges, 4, seed=7)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert len(a['c_s']) == 3 * 2 * 4
    assert a['c_s'][:8].tolist() == [10000.0] * 8 and a['k34'][:4].tolist() == [4000.0] * 4
    assert np.array_equal(a['c2'][:4], a['c2'][4:8])              # the same sample at every grid point
    assert np.all((a['c2'] >= 4e5) & (a['c2'] <= 9e5))


def test_latin_hypercube_puts_one_sample_in_every_stratum():
    cols = sweep.design(ranges=[('c_s', 0.0 + 1e4, 2e4), ('k34', 1e3, 2e3)], n_random=50, seed=3, sampling='lhs')
    for name, (lo, hi) in (('c_s', (1e4, 2e4)), ('k34', (1e3, 2e3))):
        strata = np.floor((cols[name] - lo) / (hi - lo) * 50).astype(int)
        assert sorted(strata.tolist()) == list(range(50))


def test_design_refuses_inconsistent_requests():
    with pytest.raises(ParameterError, match='needs --random'):
        sweep.design(ranges=[('c_s', 1e4, 2e4)])
    with pytest.raises(ParameterError, match='more than once'):
        sweep.design([sweep.parse_grid('c_s=1e4,2e4')], [('c_s', 1e4, 2e4)], 3, seed=1)
    with pytest.raises(ParameterError, match='M_emin = 900 is above M_emax = 825'):
        sweep.design([sweep.parse_grid('M_emin=100,900')])
    with pytest.raises(ParameterError, match='nothing to sweep'):
        sweep.design()


# -- batched runs equal the simulator's one-by-one runs -------------------------------------------------

def test_batched_modal_runs_equal_the_simulator_one_by_one():
    values = [2000.0, 9000.0, 14300.0, 25000.0, 60000.0]
    res = sweep.simulate_batch([sens.variant_values(P, {'c_s': c}) for c in values])
    assert res['modal'].all()
    for c, a in zip(values, res['a']):
        ref = simulate(Run(), params=P.replace(c_s=c)).acceleration
        assert np.max(np.abs(a - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_the_rolling_series_truck_runs_the_dense_map_and_equals_the_simulator():
    values = [10000.0, 20000.0]
    res = sweep.simulate_batch([sens.variant_values(P, {'c_s': c}) for c in values], SHORT.replace(model='series'))
    assert not res['modal'].any()
    for c, a in zip(values, res['a']):
        ref = simulate(Run(model='series', duration=10.24), params=P.replace(c_s=c)).acceleration
        assert np.max(np.abs(a - ref)) <= 1e-8 * np.max(np.abs(ref))


def test_modal_form_is_exact_for_the_paper_truck_and_refused_for_the_rolling_one():
    import scipy.linalg
    for variant, expect in (('paper', True), ('series', False)):
        m = DrivetrainModel(P, variant)
        n2 = 2 * m.n
        e = scipy.linalg.expm(np.block([[m.A, m.B], [np.zeros((2, n2 + 2))]]) * 1e-3)
        f = sweep.modal_form(m.A, e[:n2, :n2], e[:n2, n2:])
        assert (f is not None) == expect
        if f is not None:
            rebuilt = np.zeros((n2, n2))
            for p, b in enumerate(f['blocks']):
                rebuilt[2 * p:2 * p + 2, 2 * p:2 * p + 2] = b.reshape(2, 2)
            assert np.allclose(f['T'] @ rebuilt @ f['Ti'], e[:n2, :n2], rtol=0, atol=1e-12)


def random_values(rng, n, variant='paper'):
    """n parameter sets around Table 1 (+-30 % on stiffnesses, dampings, inertias and ratios), as columns."""
    names = ['c_s', 'c1', 'c2', 'c3', 'c34', 'c910', 'k34', 'k78', 'k_s', 'k1', 'c_o', 'I_z', 'I3', 'I10', 'i1',
             'i4', 'r4', 'r_d', 'm', 'KA', 'alpha', 'M_emin']
    if variant == 'series':
        names += ['k_mesh', 'zeta_mesh']
    values = P.as_dict()
    for k in names:
        values[k] = values[k] * rng.uniform(0.7, 1.3, n) if values[k] else rng.uniform(0.0, 0.05, n)
    values['eta_u'] = rng.uniform(0.8, 1.0, n)
    return values


def one(values, i):
    return {k: (float(v[i]) if np.ndim(v) else v) for k, v in values.items()}


@pytest.mark.parametrize('variant', ['paper', 'series'])
def test_a_batched_system_equals_each_one_set_system_bit_for_bit(variant):
    # the sweep runs on the one model, batched: each batch member is exactly its own one-set model
    rng = np.random.default_rng(1)
    values = random_values(rng, 7, variant)
    values['c_d'] = np.array([np.inf, 3e4, np.inf, 5e4, 8e4, np.inf, 2e4])   # rigid and sprung clutch dampers
    direct_c_u = dict(values, c_u=rng.uniform(1e5, 3e5, 7))                  # c_u set directly (eq 9 bypassed)
    for vals in (values, direct_c_u):
        batch = System(variant, vals)
        for i in range(7):
            one_set = System(variant, one(vals, i))
            for f in ('M', 'C', 'K', 'F', 'A', 'B', 'C_a', 'D_a', 'rc', 'S'):
                assert np.array_equal(getattr(batch, f)[i], getattr(one_set, f)[0]), f


def test_modal_batch_equals_the_one_variant_modal_form_and_refuses_what_it_refuses():
    import scipy.linalg
    values = P.as_dict()
    # default truck, complex poles only; heavy tooth damping: a pair of real poles;
    # very heavy tyre damping: a slow real pole counted as rigid (refused, as modal_form refuses it)
    values['k34'] = np.array([6e3, 6e5, 6e3])
    values['k_u'] = np.array([0.0, 0.0, 1e6])
    ss = System('paper', values)
    h = 1e-3
    mb = sweep.modal_batch(ss.A, ss.B, h)
    n2 = ss.A.shape[1]
    for i in range(3):
        e = scipy.linalg.expm(np.block([[ss.A[i], ss.B[i]], [np.zeros((2, n2 + 2))]]) * h)
        f = sweep.modal_form(ss.A[i], e[:n2, :n2], e[:n2, n2:])
        assert bool(mb['ok'][i]) == (f is not None)
        if f is None:
            continue
        assert np.array_equal(mb['T'][i], f['T'])
        assert np.max(np.abs(mb['blocks'][i] - f['blocks'])) <= 1e-13
        assert np.max(np.abs(mb['Bz'][i] - f['Bz'])) <= 1e-12 * np.max(np.abs(f['Bz']))
    real = np.abs(mb['lam'].imag) <= 1e-9 * np.max(np.abs(mb['lam']), axis=1, keepdims=True)
    assert real.sum(axis=1).tolist()[:2] == [0, 2] and mb['ok'].tolist() == [True, True, False]
    # the basis the sweep runs in: the wheel-speed row zero in each block's second column, and
    # still the exact discretisation (T·blocks·Ti = e^{Ah}, T·Bz = B_d)
    iw = n2 // 2 + ss.wheel
    mz = sweep.modal_batch(ss.A, ss.B, h, zero_row=iw)
    assert mz['ok'].tolist() == mb['ok'].tolist()
    for i in range(2):
        e = scipy.linalg.expm(np.block([[ss.A[i], ss.B[i]], [np.zeros((2, n2 + 2))]]) * h)
        assert np.all(mz['T'][i, iw, 1::2] == 0.0) and np.all(mz['T'][i, iw, 0::2] != 0.0)
        rebuilt = np.zeros((n2, n2))
        for p, blk in enumerate(mz['blocks'][i]):
            rebuilt[2 * p:2 * p + 2, 2 * p:2 * p + 2] = blk.reshape(2, 2)
        assert np.max(np.abs(mz['T'][i] @ rebuilt @ mz['Ti'][i] - e[:n2, :n2])) <= 1e-12 * np.max(np.abs(e[:n2, :n2]))
        assert np.max(np.abs(mz['T'][i] @ mz['Bz'][i] - e[:n2, n2:])) <= 1e-12 * np.max(np.abs(e[:n2, n2:]))
        assert mz['cond'][i] <= 3 * mb['cond'][i]
    assert mz['blocks'][1][-1, 2] == 0.0          # the pair of real poles (last): a triangular block
    series = System('series', P.as_dict())
    assert not sweep.modal_batch(series.A, series.B, h)['ok'].any()     # the rolling truck: a zero pole


def test_modal_and_dense_maps_agree_on_random_trucks_and_a_mixed_batch_keeps_each_in_its_map():
    rng = np.random.default_rng(2)
    values = random_values(rng, 12)
    values['k_u'] = np.where(np.arange(12) == 5, 1e6, 0.0)      # variant 5 needs the dense map
    fast = sweep.simulate_batch(values, run=SHORT)
    ref = sweep.simulate_batch(values, run=SHORT, modal=False)
    assert fast['modal'].tolist() == [i != 5 for i in range(12)] and not ref['modal'].any()
    for a, b in zip(fast['a'], ref['a']):
        assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b))
    assert np.array_equal(fast['a'][5], ref['a'][5])
    # the summaries of a mixed batch go to the right rows
    out = sweep.run_batch({k: v for k, v in values.items() if np.ndim(v)}, run=SHORT)
    assert out['modal'].tolist() == fast['modal'].tolist()
    assert np.array_equal(out['peak_abs_a_mps2'], np.max(np.abs(fast['a']), axis=1))


def test_a_torque_that_changes_every_step_from_t0_runs_exactly():
    # a ramp from t = 0: the first step's torque is not M_e(0), and M_e changes every step
    from truck_drivetrain.manoeuvres import from_knots
    prof = from_knots([0.0, 2.0, 3.0, 6.0, 10.24], [200.0, 700.0, 700.0, 250.0, 300.0])
    scen = Run(manoeuvre=prof, duration=10.24)
    res = sweep.simulate_batch([sens.variant_values(P, {'k34': k}) for k in (3000.0, 9000.0)], run=scen)
    assert res['modal'].all()
    for k, a in zip((3000.0, 9000.0), res['a']):
        ref = simulate(Run(manoeuvre=prof, duration=10.24), params=P.replace(k34=k)).acceleration
        assert np.max(np.abs(a - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_a_variant_gives_the_same_bits_in_any_lane_of_any_chunk():
    rng = np.random.default_rng(3)
    values = random_values(rng, 3)
    alone = sweep.simulate_batch(values, run=SHORT)['a']
    for shift in (1, 61, 64, 100):
        filler = random_values(rng, shift)
        mixed = {k: np.concatenate([np.broadcast_to(filler[k], (shift,)), np.broadcast_to(values[k], (3,))])
                 for k in values}
        assert np.array_equal(sweep.simulate_batch(mixed, run=SHORT)['a'][shift:], alone), shift


def test_comfort_hook_equals_the_comfort_module_record_by_record():
    rng = np.random.default_rng(4)
    t = np.arange(4096) / 100.0
    A = np.array([np.sin(2 * np.pi * 3.0 * t) * np.exp(-t / 8), 0.02 * rng.standard_normal(4096),
                  np.where(t > 20.0, 0.3, 0.0), np.zeros(4096)])
    m = sweep.comfort_hook(100.0)(A)
    for i, a in enumerate(A):
        ref = comfort.metrics(t, a)
        for key in ('a_w', 'vdv', 'mtvv'):
            assert m[key][i] == pytest.approx(ref[key], rel=1e-9, abs=1e-300), (i, key)


@pytest.mark.parametrize('columns,fragment', [
    ({'c_s': [1e4, 2e4, -3.0, 4e4]}, "variant 2: parameter 'c_s' = -3.0; a stiffness must be > 0"),
    ({'k34': [1.0, float('nan')]}, "variant 1: parameter 'k34' = nan"),
    ({'c_s': [1e4, 2e4], 'k34': [1.0]}, "'k34' has 1 values, the others 2"),
    ({'cs': [1e4]}, "unknown parameter 'cs'; known parameters: c_s"),
    ({'M_emin': [100.0, 900.0]}, 'variant 1: M_emin = 900 is above M_emax = 825'),
    ({'c_u': [0.0]}, "variant 0: parameter 'c_u' = 0.0"),
])
def test_bad_columns_name_the_variant_and_the_value(columns, fragment):
    with pytest.raises(ParameterError) as exc:
        sweep.run_batch({k: np.array(v) for k, v in columns.items()}, run=SHORT)
    assert fragment in str(exc.value)


def test_summary_modes_are_the_models_modes():
    cols = {'c_s': np.array([10000.0, 14300.0]), 'I_z': np.array([3.73, 5.0])}
    out = sweep.run_batch(cols, run=SHORT)
    for i in range(2):
        m = DrivetrainModel(P.replace(c_s=cols['c_s'][i], I_z=cols['I_z'][i]))
        modes = [md for md in m.modes() if md.kind == 'oscillatory']
        assert out['lowest_mode_hz'][i] == pytest.approx(modes[0].frequency_hz, rel=1e-12)
        assert out['lowest_mode_damping'][i] == pytest.approx(modes[0].damping_ratio, rel=1e-9)
        # the clutch mode: the flywheel on the clutch spring, sqrt(c_s / I_z) / 2 pi
        f_clutch = math.sqrt(cols['c_s'][i] / cols['I_z'][i]) / (2 * math.pi)
        assert out['clutch_mode_hz'][i] == pytest.approx(f_clutch, rel=2e-3)
        assert min(abs(out['clutch_mode_hz'][i] / md.frequency_hz - 1) for md in modes) < 1e-12


def test_summary_signals_equal_their_definitions_and_the_comfort_module():
    cols = {'k34': np.array([3000.0, 9000.0])}
    out = sweep.run_batch(cols, run=SHORT, sensitivity=['c_s', 'c_u'])
    for i, k in enumerate(cols['k34']):
        a = simulate(Run(duration=10.24), params=P.replace(k34=k)).acceleration
        assert out['peak_abs_a_mps2'][i] == pytest.approx(np.max(np.abs(a)), rel=1e-9)
        assert out['rms_a_mps2'][i] == pytest.approx(np.sqrt(np.mean(a * a)), rel=1e-9)
        m = comfort.metrics(np.arange(len(a)) / 100.0, a)
        for col, key in (('a_w_mps2', 'a_w'), ('vdv_mps175', 'vdv'), ('mtvv_mps2', 'mtvv')):
            assert out[col][i] == pytest.approx(m[key], rel=1e-9)
        for p in ('c_s', 'c_u'):
            r = sens.sensitivity(p, [P.c_u if p == 'c_u' else P.c_s], params=P.replace(k34=k), run=SHORT)
            assert out[f'max_abs_S_{p}'][i] == pytest.approx(r.max_abs_sensitivity[0], rel=1e-12)
            assert out[f'max_abs_S_{p}_normalised'][i] == pytest.approx(r.max_abs_normalised[0], rel=1e-12)


def test_results_do_not_depend_on_the_batch_size():
    cols = sweep.design(ranges=[('c_s', 1e4, 2e4), ('c2', 4e5, 9e5)], n_random=40, seed=11)
    a = sweep.run_sweep(cols, run=SHORT, batch_size=40)
    b = sweep.run_sweep(cols, run=SHORT, batch_size=7)
    assert list(a) == list(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_results_do_not_depend_on_the_number_of_threads():
    cols = sweep.design(ranges=[('c_s', 1e4, 2e4), ('k_u', 0.0, 1e6)], n_random=60, seed=12)  # modal and dense
    a = sweep.run_sweep(cols, run=SHORT, batch_size=60)
    b = sweep.run_sweep(cols, run=SHORT, batch_size=9, threads=2)
    assert 0 < a['modal'].sum() < 60
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    with pytest.raises(ParameterError, match='threads = 0'):
        sweep.run_sweep(cols, threads=0)


def test_a_thousand_variants_on_a_two_worker_local_cluster_equal_the_in_process_run():
    from distributed import Client
    cols = sweep.design(ranges=[('c_s', 1e4, 2e4), ('k34', 4e3, 8e3), ('c2', 4e5, 9e5)], n_random=1000, seed=5)
    local = sweep.run_sweep(cols, batch_size=250)
    with sweep.local_cluster(2) as cluster, Client(cluster) as client:
        assert len(client.scheduler_info()['workers']) == 2
        remote = sweep.run_sweep(cols, batch_size=250, client=client)
    assert list(local) == list(remote)
    assert len(local['variant']) == 1000
    for k in local:
        assert np.array_equal(local[k], remote[k]), k


# -- output files --------------------------------------------------------------------------------------

def test_csv_and_parquet_hold_the_table_and_its_units(tmp_path):
    cols = {'c_s': np.array([12000.0, 16000.0])}
    table = sweep.run_sweep(cols, run=SHORT, sensitivity=['k34'])
    sweep.write_results(table, tmp_path / 'r.csv')
    with (tmp_path / 'r.csv').open() as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r['c_s']) for r in rows] == [12000.0, 16000.0]
    assert float(rows[1]['peak_abs_a_mps2']) == table['peak_abs_a_mps2'][1]   # full precision
    pq = pytest.importorskip('pyarrow.parquet')
    sweep.write_results(table, tmp_path / 'r.parquet', metadata={'seed': '1'})
    t = pq.read_table(tmp_path / 'r.parquet')
    assert t.column('clutch_mode_hz').to_pylist() == table['clutch_mode_hz'].tolist()
    meta = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    assert meta['unit:c_s'] == 'N·m/rad' and meta['unit:max_abs_S_k34'] == 'rad/(N·s³)'
    assert meta['unit:a_w_mps2'] == 'm/s²' and meta['seed'] == '1'


# -- the command line -----------------------------------------------------------------------------------

def test_cli_sweep_writes_the_table(capsys, tmp_path):
    out = tmp_path / 'g.csv'
    code = cli_main(['sweep', '--grid', 'c_s=10000:20000:3', 'k34=4000,8000', '--duration', '5.12',
                     '--out', str(out), '--json'])
    o, e = capsys.readouterr()
    assert code == 0
    summary = json.loads(o)
    assert summary['variants'] == 6 and summary['where'] == 'in-process'
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and rows[0]['modal'] == '1'
    assert '100 %' in e          # the progress report (not a terminal: one line per 10 %)


@pytest.mark.parametrize('argv,fragment', [
    (['--grid', 'c_z=1:2:3'], "unknown parameter 'c_z'"),
    (['--range', 'c_s=1e4:2e4'], '--range needs --random'),
    (['--random', '5'], 'needs at least one --range'),
    (['--grid', 'c_s=1e4,2e4', '--out', 'x.txt'], 'expected a .csv or .parquet'),
    (['--grid', 'c_s=1e4,2e4', '--out', '/no/such/dir/x.csv'], 'does not exist'),
    (['--grid', 'c_s=1e4,2e4', '--scheduler', 'tcp://127.0.0.1:1', '--local-cluster', '2'], 'not both'),
    (['--grid', 'c_s=1e4,2e4', '--sensitivity', 'qq'], "--sensitivity qq: unknown parameter"),
    (['--grid', 'c_s=1e4,2e4', '--batch-size', '0'], '--batch-size 0'),
    (['--grid', 'k910=-3,3'], "'k910' = -3.0; must be >= 0"),
])
def test_cli_sweep_bad_input_is_one_line_and_exit_2(capsys, tmp_path, argv, fragment):
    if '--out' not in argv:
        argv = argv + ['--out', str(tmp_path / 'x.csv')]
    code = cli_main(['sweep', *argv])
    o, e = capsys.readouterr()
    assert code == 2
    assert e.count('\n') == 1 and fragment in e
    assert not (tmp_path / 'x.csv').exists()


def _maybe_clutch_variant():
    # a variant of the user's own with a friction clutch only when clutch_torque_nm > 0 (a spring
    # otherwise): Table 1's defaults build it linear, so only the parameters given make the clutch
    from truck_drivetrain.model import Layout, Resistance, Variant
    from truck_drivetrain.model.elements import friction_clutch, spring

    def build(v):
        cap = v.get('clutch_torque_nm', 0.0)
        link = (friction_clutch('c', {'a': -1.0, 'c': 1.0}, capacity=cap) if cap > 0
                else spring('link', {'a': -1.0, 'c': 1.0}, 50.0))
        return Layout([1.0, 2.0, 0.5], [spring('shaft', {'a': -1.0, 'b': 1.0}, v['c_s']), link],
                      Resistance(0.0, 0.0, 0.0, 1.0, 1.0, 1.0), [1.0, 1.0, 1.0], 1.0)
    return Variant('maybe_clutch', ('a', 'b', 'c'), build, rolls=True, engine='a', wheel='b')


def test_a_sweep_of_a_variant_with_a_slipping_friction_clutch_is_refused_in_one_line_before_any_batch():
    # a 5 N·m clutch under the pulse's 150 N·m slips at once: the row is refused, naming it, the count of
    # mode changes and the first, before any batch has run (the progress bar never moved)
    import io
    run = Run(model=_maybe_clutch_variant(), duration=0.5)
    cols = {'c_s': np.array([90.0, 110.0])}
    linear = sweep.run_sweep(cols, run=run, progress=False)      # without the clutch: the linear sweep
    assert np.all(np.isfinite(linear['rms_a_mps2']))
    stream = io.StringIO()
    bar = sweep.TextProgress(2, stream=stream, enabled=True)
    for call in (lambda: sweep.run_sweep(cols, params=Params(clutch_torque_nm=5.0), run=run, progress=bar,
                                         batch_size=1),
                 lambda: sweep.run_batch(cols, base=Params(clutch_torque_nm=5.0).as_dict(), run=run)):
        with pytest.raises(ParameterError) as exc:
            call()
        msg = str(exc.value)
        assert msg.startswith('a sweep across mode changes is not implemented') and '\n' not in msg
        assert 'row 0 (c_s = 90) changes mode 1 time(s), first at t = 0.0000 s (c 0 -> -1)' in msg
    assert stream.getvalue() == ''


AMT12 = Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml'


def _amt12(**changes):
    from truck_drivetrain.params import load_params
    return load_params(AMT12).replace(**changes)


def test_a_sweep_with_gear_and_clutch_columns_runs_each_row_as_the_series_model_in_that_gear():
    # amt12, clutch locked (the paper pulse stays under 1300 x 1.25 N·m): every row is the plain series
    # model with that gear's ratios and the disc on the flywheel, built here, to the bit
    p = _amt12()
    run = Run(model='series', duration=10.0)
    cols = {'gear': np.array([1.0, 7.0, 12.0, 7.0]), 'clutch_disc_inertia': np.array([0.1, 0.1, 0.1, 0.2]),
            'c_s': np.array([1.43e4, 1.2e4, 1.43e4, 1.43e4])}
    tab = sweep.run_sweep(cols, params=p, run=run, batch_size=3)
    for i, (g, J, cs) in enumerate(zip(*cols.values())):
        g = int(g)
        plain = p.replace(gearbox_i1=(), gearbox_i2=(), gearbox_i3=(), gear=1, clutch_torque_nm=0.0,
                          i1=p.gearbox_i1[g - 1], i2=p.gearbox_i2[g - 1], i3=p.gearbox_i3[g - 1], I_z=p.I_z + J)
        one = sweep.run_sweep({'c_s': np.array([cs])}, params=plain, run=run)
        for k in sweep.OUTPUT_COLUMNS:
            assert np.array_equal(one[k], tab[k][i:i + 1], equal_nan=True), (i, k)
    assert len(set(np.round(tab['lowest_mode_hz'], 6))) == 4   # the shuffle moves with the gear (and the disc)
    # a row that slips (300 N·m under 825 from t = 5 s) is refused, before any batch
    with pytest.raises(ParameterError) as exc:
        sweep.run_sweep({'clutch_torque_nm': np.array([1300.0, 300.0])}, params=p.replace(gear=3), run=run)
    msg = str(exc.value)
    assert '\n' not in msg and 'row 1 (clutch_torque_nm = 300) changes mode 1 time(s), first at t = 5.0' in msg


@pytest.mark.parametrize('cols, fragment', [
    ({'gear': np.array([3.0, 13.0])}, 'variant 1: gear = 13 is out of range'),
    ({'gear': np.array([3.0, 0.0])}, 'gear = 0 (neutral)'),
    ({'gear': np.array([2.5])}, "'gear' = 2.5; expected a whole number"),
    ({'clutch_peak': np.array([1.25, 0.9])}, 'variant 1: clutch_peak = 0.9'),
])
def test_bad_gear_and_clutch_columns_are_refused_in_one_line(cols, fragment):
    with pytest.raises(ParameterError) as exc:
        sweep.run_sweep(cols, params=_amt12(), run=Run(model='series', duration=1.0))
    assert fragment in str(exc.value) and '\n' not in str(exc.value)


def test_a_sweep_of_the_series_truck_with_its_clutch_locked_runs():
    # 1500 N·m of clutch under the pulse's first 0.5 s (150 N·m): stuck throughout, the locked model
    run = Run(model='series', duration=0.5)
    tab = sweep.run_sweep({'c_s': np.array([1.2e4, 1.6e4])}, params=Params(clutch_torque_nm=1500.0), run=run,
                          progress=False)
    assert np.all(np.isfinite(tab['rms_a_mps2'])) and tab['rms_a_mps2'][0] != tab['rms_a_mps2'][1]


def test_cli_sweep_over_the_gears(capsys, tmp_path):
    out = tmp_path / 'gears.csv'
    code = cli_main(['sweep', '--grid', 'gear=1:3:3', '--model', 'series', '--config', str(AMT12), '--duration', '2',
                     '--out', str(out), '--no-progress'])
    assert code == 0, capsys.readouterr().err
    rows = list(csv.DictReader(out.open()))
    assert [float(r['gear']) for r in rows] == [1.0, 2.0, 3.0] and all(float(r['rms_a_mps2']) > 0 for r in rows)
    for grid, fragment in (('gear=0:2:3', 'gear = 0 (neutral)'), ('gear=1:13:2', 'variant 1: gear = 13 is out of range')):
        code = cli_main(['sweep', '--grid', grid, '--model', 'series', '--config', str(AMT12), '--duration', '2',
                         '--out', str(tmp_path / 'x.csv'), '--no-progress'])
        err = capsys.readouterr().err
        assert code == 2 and err.count('\n') == 1 and fragment in err
    assert not (tmp_path / 'x.csv').exists()


def test_a_sweep_with_a_shift_in_its_profile_is_refused_naming_the_row_and_the_first_change():
    from truck_drivetrain.manoeuvres import held_knots
    run = Run(model='series', duration=4.0, inputs={'gear': held_knots([0.0, 2.0], [7.0, 8.0])})
    with pytest.raises(ParameterError) as exc:
        sweep.run_sweep({'c_s': np.array([1.43e4])}, params=_amt12(gear=7), run=run)
    msg = str(exc.value)
    assert '\n' not in msg and 'row 0 (c_s = 14300) changes mode' in msg and 'first at t = 2.0000 s (gear_requested 7 -> 8)' in msg
    held = run.replace(inputs={'gear': held_knots([0.0], [7.0])})   # the gear held: the locked rows, as without
    a = sweep.run_sweep({'c_s': np.array([1.43e4])}, params=_amt12(gear=7), run=held)
    b = sweep.run_sweep({'c_s': np.array([1.43e4])}, params=_amt12(gear=7), run=run.replace(inputs=None))
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in sweep.OUTPUT_COLUMNS)
