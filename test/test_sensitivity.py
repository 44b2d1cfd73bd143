"""Forward sensitivities (issue 5): exact against finite differences, zeros, Table 2, the CLI."""
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from truck_drivetrain import sensitivity as sens
from truck_drivetrain.cli import main as cli_main
from truck_drivetrain.model import DrivetrainModel, System
from truck_drivetrain.params import ParameterError, Params
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import simulate

P = Params()
DATA = Path(__file__).parent / 'data'


def nominal(name):
    return P.c_u if name == 'c_u' else getattr(P, name)


def fd_stencil_lanes(name, rel, params=P):
    """Lanes for the five-point central difference of a in p (4th order): p ± h, p ± 2h."""
    p0 = nominal(name) if params is P else getattr(params, name)
    h = rel * abs(p0) if p0 else rel
    return h, [(sens.variant_values(params, {name: p0 + k * h}), None) for k in (1, -1, 2, -2)]


def fd_derivative(a4, h):
    ap, am, ap2, am2 = a4
    return (8 * (ap - am) - (ap2 - am2)) / (12 * h)


# -- the model pieces against the model's own -----------------------------------------------------

@pytest.mark.parametrize('variant', ['paper', 'series'])
def test_complex_system_real_part_is_exactly_drivetrain_models(variant):
    # the sensitivity runs on the one model, with a complex step in one parameter
    m = DrivetrainModel(P, variant)
    cv = dict(P.as_dict(), c_s=P.c_s + 1j * sens.COMPLEX_STEP)
    cs = System(variant, cv)
    for ours, theirs in ((cs.A, m.A), (cs.B, m.B), (cs.C_a, m.C_a), (cs.D_a, m.D_a)):
        assert np.array_equal(ours[0].real, theirs)


@pytest.mark.parametrize('variant', ['paper', 'series'])
def test_complex_equilibrium_is_drivetrain_models(variant):
    cv = dict(P.as_dict(), c2=P.c2 + 1j * sens.COMPLEX_STEP)
    x0 = System(variant, cv).equilibrium(150.0)[0]
    ref = DrivetrainModel(P, variant).equilibrium(150.0)
    assert np.max(np.abs(x0.real - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_equilibrium_derivative_is_k_inverse_of_load_change_minus_stiffness_change():
    # K q0 = F u0  =>  dq0/dp = K^-1 (dF/dp u0 + F du0/dp - dK/dp q0); by complex step, then FD.
    for name in ('c34', 'c_s', 'i2', 'r_d', 'M_emin'):
        v = P.as_dict()
        cv = dict(v)
        cv[name] = v[name] + 1j * sens.COMPLEX_STEP
        ss, css = System('paper', v), System('paper', cv)
        dK = css.K[0].imag / sens.COMPLEX_STEP
        dF = css.F[0].imag / sens.COMPLEX_STEP
        rc, crc = ss.rc[0], css.rc[0]
        q11 = lambda rc_: -(rc_[3] / rc_[4]) * (rc_[0] + rc_[1])  # noqa: E731
        u0 = np.array([v['M_emin'], q11(rc)])
        du0 = np.array([1.0 if name == 'M_emin' else 0.0, (q11(crc).imag / sens.COMPLEX_STEP)])
        q0 = ss.equilibrium(v['M_emin'])[0, :6]
        formula = np.linalg.solve(ss.K[0], dF @ u0 + ss.F[0] @ du0 - dK @ q0)
        cs = css.equilibrium(cv['M_emin'])[0].imag[:6] / sens.COMPLEX_STEP
        assert np.max(np.abs(cs - formula)) <= 1e-10 * np.max(np.abs(formula))
        h = 1e-5 * abs(v[name])
        up, dn = dict(v), dict(v)
        up[name] += h
        dn[name] -= h
        fd = (System('paper', up).equilibrium(up['M_emin'])
              - System('paper', dn).equilibrium(dn['M_emin']))[0, :6] / (2 * h)
        assert np.max(np.abs(fd - formula)) <= 1e-6 * np.max(np.abs(formula))


def test_nominal_acceleration_is_the_simulators():
    a, S = sens.simulate_sensitivity([(P.as_dict(), 'c_s')])
    ref = simulate(Run()).acceleration
    assert np.max(np.abs(a[0] - ref)) <= 1e-9 * np.max(np.abs(ref))


# -- exact against finite differences ----------------------------------------------------------------

# Relative steps of the five-point stencil. c_s is special: the clutch mode (9.85 Hz) is undamped,
# so dS/dp grows with t (the mode's phase drifts) and the higher derivatives are large: a small
# step. The others sit where truncation (h^4) meets rounding (a = C_a x cancels ~1e-11 of |a|).
FD_STEPS = {'c_s': 1e-5, 'c2': 1e-2, 'k34': 1e-2, 'c_u': 1e-2, 'M_emax': 1e-2, 'r_d': 3e-3, 'i2': 3e-3,
            'I10': 1e-2}


def test_forward_sensitivity_equals_central_differences_on_the_paper_scenario():
    lanes, steps = [], {}
    for name, rel in FD_STEPS.items():
        lanes.append((sens.variant_values(P, {name: nominal(name)}), name))
        steps[name], fd_lanes = fd_stencil_lanes(name, rel)
        lanes += fd_lanes
    a, S = sens.simulate_sensitivity(lanes)
    for k, name in enumerate(FD_STEPS):
        S_p = S[5 * k]
        fd = fd_derivative(a[5 * k + 1:5 * k + 5], steps[name])
        err = np.max(np.abs(fd - S_p)) / np.max(np.abs(S_p))
        assert np.max(np.abs(S_p)) > 0
        assert err < 1e-5, f'{name}: forward sensitivity differs from finite differences by {err:.2e} of max|S|'


def test_forward_sensitivity_equals_central_differences_in_the_series_model():
    # the rolling truck: tanh rolling resistance (v_eps, f), the constrained equilibrium (c_s, r_d)
    scenario = Run(model='series', duration=10.24)
    steps = {'c_s': 3e-4, 'r_d': 3e-4, 'f': 1e-2, 'v_eps': 1e-2}
    lanes, hs = [], {}
    for name, rel in steps.items():
        lanes.append((sens.variant_values(P, {name: nominal(name)}), name))
        hs[name], fd_lanes = fd_stencil_lanes(name, rel)
        lanes += fd_lanes
    a, S = sens.simulate_sensitivity(lanes, scenario)
    for k, name in enumerate(steps):
        S_p = S[5 * k]
        err = np.max(np.abs(fd_derivative(a[5 * k + 1:5 * k + 5], hs[name]) - S_p)) / np.max(np.abs(S_p))
        assert err < 1e-5, f'{name}: {err:.2e}'


def test_c_u_sensitivity_is_the_chain_rule_through_c_o_and_c_t():
    # dc_u/dc_o = (c_u/c_o)^2 (eq 9): S_c_o = S_c_u (c_u/c_o)^2
    r_u = sens.sensitivity('c_u', [P.c_u], run=Run(duration=10.24))
    r_o = sens.sensitivity('c_o', [P.c_o], run=Run(duration=10.24))
    chain = r_u.sensitivity[0] * (P.c_u / P.c_o) ** 2
    assert np.max(np.abs(r_o.sensitivity[0] - chain)) <= 1e-9 * np.max(np.abs(chain))


@pytest.mark.parametrize('variant,names', [
    ('paper', ['k_mesh', 'zeta_mesh', 'v_eps']),                     # series-only parameters
    ('series', ['c34', 'c56', 'c78', 'c910', 'k34', 'k56', 'k78', 'k910']),  # paper-only tooth terms
])
def test_parameter_without_a_path_to_the_acceleration_has_exactly_zero_sensitivity(variant, names):
    scenario = Run(model=variant, duration=10.24)
    lanes = [(P.as_dict(), name) for name in names] + [(P.as_dict(), 'c_s')]
    a, S = sens.simulate_sensitivity(lanes, scenario)
    assert np.all(S[:-1] == 0.0)
    assert np.max(np.abs(S[-1])) > 0   # while one with a path has some


def test_units_of_the_sensitivity_are_what_table_2s_note_prints():
    assert sens.sensitivity_unit('c_s') == 'rad/(N·s²)'      # (m/s²)/(N·m/rad)
    assert sens.sensitivity_unit('c_u') == 'rad/(N·s²)'
    assert sens.sensitivity_unit('k34') == 'rad/(N·s³)'      # (m/s²)/(N·m·s/rad)
    assert sens.sensitivity_unit('I_z') == '1/(kg·m·s²)'
    assert sens.sensitivity_unit('i1') == 'm/s²'
    for name in sens.known_parameters():
        assert sens.sensitivity_unit(name)


def test_normalised_form_is_p_over_max_a_times_s():
    r = sens.sensitivity('k34', [5000.0, 7000.0], run=Run(duration=10.24))
    amax = np.max(np.abs(r.acceleration), axis=1)
    assert np.allclose(r.normalised, r.values[:, None] / amax[:, None] * r.sensitivity, rtol=1e-15, atol=0)
    d = r.as_dict()
    assert d['max'] == max(d['max_abs_sensitivity'])
    assert d['at_value'] == d['values'][int(np.argmax(d['max_abs_sensitivity']))]


def test_lane_results_do_not_depend_on_the_batch():
    scenario = Run(duration=5.12)
    lanes = [(sens.variant_values(P, {'c2': v}), 'c2') for v in np.linspace(5e5, 9e5, 11)]
    a_all, s_all = sens.simulate_sensitivity(lanes, run=scenario)
    a_one, s_one = sens.simulate_sensitivity(lanes[3:4], run=scenario)
    assert np.array_equal(a_all[3], a_one[0]) and np.array_equal(s_all[3], s_one[0])


# -- Table 2 ----------------------------------------------------------------------------------------

def test_table2_constants_are_the_papers_rows():
    names = [r.name for r in sens.TABLE2]
    assert names == ['c1', 'c2', 'c3', 'c34', 'c56', 'c78', 'c910', 'c_s', 'c_u', 'k34', 'k56', 'k78', 'k910']
    for r in sens.TABLE2:
        # every printed range is 0.7x .. 1.4x the start (truncated to an integer)
        assert math.floor(0.7 * r.starting + 1e-6) <= r.minimum <= 0.7 * r.starting + 1e-6
        assert math.floor(1.4 * r.starting + 1e-6) <= r.maximum <= 1.4 * r.starting + 1e-6
        assert 40.33 < r.paper_max < 40.334
        if r.name == 'c_u':
            assert not r.minimum <= r.paper_at_value <= r.maximum      # 28798: a digit lost in print
            assert abs(10 * r.paper_at_value / r.starting - 1.2419) < 1e-3
        else:
            assert abs(r.paper_at_value / r.starting - (0.7 + 0.7 * 24 / 31)) < 1e-3


def read_golden():
    with (DATA / 'table2_golden.csv').open() as fh:
        return list(csv.DictReader(fh))


def test_table2_recomputed_equals_the_golden_file():
    rows = sens.table2()
    golden = read_golden()
    assert len(rows) == len(golden) == 13
    for ours, gold in zip(rows, golden):
        assert ours['parameter'] == gold['parameter']
        for col in sens.TABLE2_COLUMNS:
            if col in ('parameter', 'unit', 'sensitivity_unit'):
                assert str(ours[col]) == gold[col]
                continue
            g = float(gold[col])
            assert ours[col] == pytest.approx(g, rel=1e-9, abs=0), f'{ours["parameter"]}.{col}'
        # the range as the paper printed it, the grid inside it
        row = next(r for r in sens.TABLE2 if r.name == ours['parameter'])
        assert (ours['minimum'], ours['starting'], ours['maximum']) == (row.minimum, row.starting, row.maximum)
        assert row.minimum <= ours['at_value'] <= row.maximum
        assert ours['points'] == 21


# -- the command line -------------------------------------------------------------------------------

def run_cli(capsys, *argv):
    code = cli_main(['sensitivity', *argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize('argv,fragment', [
    (['--param', 'c_x'], "unknown parameter 'c_x'; known parameters: c_s, c_d"),
    (['--param', 'c_s', '--min', '20000', '--max', '10000'], 'minimum 20000 >= maximum 10000'),
    (['--param', 'c_s', '--min', '10000', '--max', '10000'], 'expected minimum < maximum'),
    (['--param', 'c_s', '--points', '1'], 'points = 1'),
    (['--param', 'c_s', '--points', 'many'], "--points = 'many'"),
    (['--param', 'c2', '--min=-1e5', '--max', '1e5', '--points', '3'], "'c2' = -100000.0; a stiffness must be > 0"),
    (['--param', 'k34', '--min', '-10', '--max', '10'], "'k34' = -10.0; must be >= 0"),
    (['--param', 'c_u', '--min', '0', '--max', '1e5'], "'c_u' = 0.0"),
    (['--param', 'c_d'], 'c_d = inf has no default range'),
    (['--param', 'c_s', '--scenario', 'nowhere.csv'], 'nowhere.csv not found'),
    (['--param', 'c_s', '--rate', '300'], 'not a whole number of 1 ms steps'),
    ([], 'say which parameter'),
])
def test_bad_input_is_one_line_and_exit_2(capsys, argv, fragment):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2
    assert err.count('\n') == 1 and 'Traceback' not in err
    assert fragment in err


def test_cli_json_object_has_the_issues_keys(capsys):
    code, out, err = run_cli(capsys, '--param', 'k34', '--points', '3', '--duration', '10.24', '--json')
    assert code == 0
    d = json.loads(out)
    for key in ('parameter', 'values', 'max_abs_sensitivity', 'max', 'at_value'):
        assert key in d
    assert d['parameter'] == 'k34' and d['values'] == [4200.0, 6300.0, 8400.0]   # Table 2's range
    assert len(d['max_abs_sensitivity']) == 3
    direct = sens.sensitivity('k34', [4200.0, 6300.0, 8400.0], run=Run(duration=10.24))
    assert d['max_abs_sensitivity'] == list(direct.max_abs_sensitivity)
    assert d['max'] == direct.max and d['at_value'] == direct.at_value


def test_cli_text_ends_with_the_largest_and_where(capsys, tmp_path):
    png = tmp_path / 's.png'
    code, out, err = run_cli(capsys, '--param', 'c_s', '--min', '12000', '--max', '16000', '--points', '3',
                             '--duration', '10.24', '--plot', str(png))
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[-3].startswith('largest max|S_c_s|:') and 'rad/(N·s²)' in lines[-3]
    assert lines[-2].startswith('at c_s = ') and lines[-2].endswith('N·m/rad')
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 20000


def test_cli_table_writes_thirteen_rows_as_csv_and_markdown(capsys, tmp_path):
    stem = tmp_path / 't2'
    code, out, err = run_cli(capsys, '--table', '--points', '2', '--duration', '5.12', '--out', str(stem))
    assert code == 0
    with (tmp_path / 't2.csv').open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r['parameter'] for r in rows] == [r.name for r in sens.TABLE2]
    assert rows[8]['paper_at_value'] == '28798.0'
    md = (tmp_path / 't2.md').read_text()
    assert md.count('\n| c') == 9 and md.count('\n| k') == 4 and '40.33' in md


def test_cli_prints_no_traceback_in_a_real_process():
    proc = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'sensitivity', '--param', 'nope'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.startswith('truck-drivetrain sensitivity: error: unknown parameter')
    assert 'Traceback' not in proc.stderr


def test_api_rejects_bad_input():
    with pytest.raises(ParameterError, match='unknown parameter'):
        sens.sensitivity('zz', [1.0])
    with pytest.raises(ParameterError, match='a stiffness must be > 0'):
        sens.parameter_grid('c1', -1.0, 1.0, 3)
    with pytest.raises(ParameterError, match='M_emin = 900 is above M_emax = 825'):
        sens.variant_values(P, {'M_emin': 900.0})


def test_docstring_examples_run():
    import doctest
    from truck_drivetrain import sweep
    for mod in (sens, sweep):
        result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0 and result.attempted > 0


def test_a_sensitivity_through_a_slipping_friction_clutch_is_refused_in_one_line():
    # the clutch comes of the parameters given (a variant of the user's own), not of Table 1's; a 5 N·m
    # clutch under the pulse's 150 N·m slips at once: refused, naming how many mode changes and the first
    from test_sweep import _maybe_clutch_variant
    run = Run(model=_maybe_clutch_variant(), duration=0.5)
    linear = sens.sensitivity('c_s', [100.0], run=run)
    assert np.all(np.isfinite(linear.sensitivity))
    with pytest.raises(ParameterError) as exc:
        sens.sensitivity('c_s', [100.0], params=Params(clutch_torque_nm=5.0), run=run)
    msg = str(exc.value)
    assert msg.startswith('a sensitivity across mode changes is not implemented') and '\n' not in msg
    assert 'changes mode 1 time(s), first at t = 0.0000 s (c 0 -> -1)' in msg


AMT12 = Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml'


def _amt12(**changes):
    from truck_drivetrain.params import load_params
    return load_params(AMT12).replace(**changes)


def test_a_sensitivity_of_the_series_truck_refused_across_a_slip_naming_the_count_and_the_first_time():
    # 300 N·m of clutch (x1.25 static) under the pulse's 825 N·m from t = 5 s: it slips there
    with pytest.raises(ParameterError) as exc:
        sens.sensitivity('c_s', [1.43e4], params=_amt12(gear=3, clutch_torque_nm=300.0),
                         run=Run(model='series', duration=6.0))
    msg = str(exc.value)
    assert msg.startswith('a sensitivity across mode changes is not implemented') and '\n' not in msg
    assert 'first at t = 5.0' in msg and "(clutch_friction 0 -> -1)" in msg


def _locked_pair(params, run):
    # the hybrid engine's run and the locked linear model's, from the locked model's equilibrium
    from truck_drivetrain.hybrid import HybridEngine
    from truck_drivetrain.integrators import Integrator
    from truck_drivetrain.model.locked import expand_state, locked_variant, merged_joints
    full, lm = DrivetrainModel(params, 'series'), DrivetrainModel(params, locked_variant('series'))
    m0 = run.start_torque(params)
    x0 = lm.equilibrium(m0)
    merge = merged_joints(full.definition, full.system.layout)
    eng = HybridEngine(full, run.step)
    eng.reset(expand_state(x0, lm.joints, full.joints, merge), m0)
    cmd = run.torque_input(params)(np.arange(run.n_steps) * run.step + run.step * 1e-6)
    hyb = eng.run(cmd, run.steps_per_record)
    states, torque = next(Integrator(lm, 'exact', run.step).run(x0, cmd, run.steps_per_record,
                                                                   block_records=run.n_records))
    return eng, full, lm, hyb, expand_state(states, lm.joints, full.joints, merge), lm.acceleration(states, torque), cmd


@pytest.mark.parametrize('gear', [1, 7, 12])
def test_the_locked_model_is_the_hybrid_run_where_no_mode_changes(gear):
    # amt12 in gear N, clutch stuck throughout (the paper pulse over 10 s): the hybrid engine's run and
    # the locked linear model's (series in that gear, the disc merged into the flywheel) are one run
    run = Run(model='series', duration=10.0)
    eng, full, lm, hyb, x_lock, a_lock, _ = _locked_pair(_amt12(gear=gear), run)
    assert eng.events == []
    assert full.n == lm.n + 1 and 'clutch_disc' in full.joints and 'clutch_disc' not in lm.joints
    d = np.abs(hyb.states[:, :2 * full.n] - x_lock)
    rel = d.max() / np.abs(x_lock).max()
    da = np.abs(hyb.acceleration - a_lock).max() / np.abs(a_lock).max()
    print(f'gear {gear}: max |x_hybrid - x_locked| = {d.max():.3g} ({rel:.2g} of max|x|), '
          f'a: {da:.2g} of max|a|')
    assert rel < 1e-7 and da < 1e-6


def test_the_locked_model_matches_the_hybrid_step_to_round_off():
    # One step from the hybrid's own states. The clutch alone (no gearbox): the projected (stuck) and the
    # merged model agree to round-off. With the gearbox, the hybrid's hold carries its meshes' offset
    # inputs (k·a, ~5e7 per unit) beside B: the same inert columns beside the locked model's B move its
    # hold by as much, so the whole difference is that exponential's rounding.
    from truck_drivetrain.discretize import zoh
    from truck_drivetrain.model.elements import q11
    for params, bound in ((_amt12(gearbox_i1=(), gearbox_i2=(), gearbox_i3=()), None), (_amt12(gear=7), 'pad')):
        run = Run(model='series', duration=1.0, rate=1000.0)
        eng, full, lm, hyb, _, _, cmd = _locked_pair(params, run)
        n = full.n
        keep = [full.joints.index(j) for j in lm.joints]
        rows = keep + [n + k for k in keep]
        X = hyb.states[:, rows]
        Ad, Bd = zoh(lm.A, lm.B, run.step)
        U = np.stack([cmd[:-1], [q11(x, lm.rc) for x in X[:-1]]], axis=1)
        pred = X[:-1] @ Ad.T + U @ Bd.T
        one = (np.abs(pred - X[1:]).max(axis=1) / np.abs(X[1:]).max(axis=1)).max()
        if bound is None:
            print(f'clutch only: one step, hybrid vs locked: {one:.2g} of max|x|')
            assert one < 1e-12   # a few ulps of |Ad| (entries up to 2e3) times the state
            continue
        key = sum(1 << (eng.D + eng.C + m) for m in np.flatnonzero(eng.ms_on0)) | (1 << eng.D)
        extra = eng.mode_matrices(key)[1][:, 2:][rows]
        Ad2, Bd2 = zoh(lm.A, np.concatenate([lm.B, extra], axis=1), run.step)
        pad = (np.abs(X[:-1] @ (Ad2 - Ad).T + U @ (Bd2[:, :2] - Bd).T).max(axis=1)
               / np.abs(X[1:]).max(axis=1)).max()
        print(f'gear 7: one step, hybrid vs locked: {one:.2g} of max|x|; the inert columns alone: {pad:.2g}')
        assert one < 1e-8 and one < 30 * pad


def test_a_sensitivity_per_gear_with_the_clutch_locked_is_the_series_model_in_that_gear():
    # against an independent construction: the plain series model with gear 7's ratios, no clutch,
    # the disc's inertia on the flywheel
    p = _amt12(gear=7)
    row = (p.gearbox_i1[6], p.gearbox_i2[6], p.gearbox_i3[6])
    plain = p.replace(gearbox_i1=(), gearbox_i2=(), gearbox_i3=(), gear=1, clutch_torque_nm=0.0,
                      i1=row[0], i2=row[1], i3=row[2], I_z=p.I_z + p.clutch_disc_inertia)
    run = Run(model='series', duration=10.0)
    for name in ('c_s', 'I_z', 'M_emax'):
        # (I_z: the plain model carries the disc in I_z, so its I_z is stepped at I_z + the disc)
        got = sens.sensitivity(name, [getattr(p, name)], params=p, run=run)
        want = sens.sensitivity(name, [getattr(plain, name)], params=plain, run=run)
        assert np.max(np.abs(got.acceleration - want.acceleration)) <= 1e-12 * np.max(np.abs(want.acceleration))
        assert np.max(np.abs(got.sensitivity - want.sensitivity)) <= 1e-12 * np.max(np.abs(want.sensitivity))
        assert np.max(np.abs(got.sensitivity)) > 0


def test_neutral_has_no_locked_model():
    with pytest.raises(ParameterError, match=r'gear = 0 \(neutral\)'):
        sens.sensitivity('c_s', [1.43e4], params=_amt12(gear=0), run=Run(model='series', duration=1.0))


def test_cli_sensitivity_in_a_gear(capsys):
    code = cli_main(['sensitivity', '--param', 'c_s', '--min', '12000', '--max', '16000', '--points', '2',
                     '--model', 'series', '--config', str(AMT12), '--gear', '12', '--duration', '10', '--json'])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and len(out['max_abs_sensitivity']) == 2 and min(out['max_abs_sensitivity']) > 0
    code = cli_main(['sensitivity', '--param', 'c_s', '--gear', '3', '--duration', '1'])
    err = capsys.readouterr().err
    assert code == 2 and err.count('\n') == 1 and 'no gearbox tables' in err


def test_a_sensitivity_honours_clutch_and_gear_inputs_where_no_mode_changes():
    # a clutch held at 0.95 (1235 N·m x 1.25: the pulse's 825 N·m does not break it) and the gear held: exact,
    # and the same as without the profile; a gear asked for at 2 s is refused, naming it and the count
    from truck_drivetrain.manoeuvres import held_knots
    p = _amt12(gear=7)
    base = Run(model='series', duration=10.0)
    held = base.replace(inputs={'clutch': held_knots([0.0], [0.95]), 'gear': held_knots([0.0], [7.0])})
    a = sens.sensitivity('c_s', [1.43e4], params=p, run=base)
    b = sens.sensitivity('c_s', [1.43e4], params=p, run=held)
    assert np.array_equal(a.sensitivity, b.sensitivity) and np.array_equal(a.acceleration, b.acceleration)
    shift = base.replace(inputs={'gear': held_knots([0.0, 2.0], [7.0, 8.0])})
    with pytest.raises(ParameterError) as exc:
        sens.sensitivity('c_s', [1.43e4], params=p, run=shift)
    msg = str(exc.value)
    assert msg.startswith('a sensitivity across mode changes is not implemented') and '\n' not in msg
    assert 'first at t = 2.0000 s (gear_requested 7 -> 8)' in msg
    with pytest.raises(ParameterError, match="names 'clutch', which no element of the model reads"):
        sens.sensitivity('c_s', [1.43e4], params=Params(), run=Run(model='series', duration=1.0, inputs={
            'clutch': held_knots([0.0], [1.0])}))


def test_the_locked_sensitivity_is_the_derivative_of_the_hybrid_runs():
    # 4th-order central differences of the hybrid engine's own runs (simulate, clutch stuck, from each
    # set's locked equilibrium) against the exact S on the locked model: amt12 in 12th, c_s
    import truck_drivetrain as td
    from truck_drivetrain.model.locked import expand_state, locked_variant, merged_joints
    p0 = _amt12(gear=12)
    run = Run(model='series', duration=10.0)
    S = sens.sensitivity('c_s', [p0.c_s], params=p0, run=run).sensitivity[0]

    def hybrid(cs):
        p = p0.replace(c_s=cs)
        full, lm = DrivetrainModel(p, 'series'), DrivetrainModel(p, locked_variant('series'))
        z0 = expand_state(lm.equilibrium(run.start_torque(p)), lm.joints, full.joints,
                          merged_joints(full.definition, full.system.layout))
        res = td.simulate(run.replace(initial_state=tuple(z0)), params=p)
        assert res.engine.events == []
        return res.acceleration
    h = 1e-3 * p0.c_s
    fd = fd_derivative([hybrid(p0.c_s + k * h) for k in (1, -1, 2, -2)], h)
    err = np.max(np.abs(fd - S)) / np.max(np.abs(S))
    print(f'exact S vs differences of the hybrid runs: {err:.2g} of max|S|')
    assert err < 1e-6


def test_backlash_or_the_plant_beside_the_clutch_is_refused_in_one_line():
    run = Run(model='series', duration=1.0)
    for changes, fragment in ((dict(backlash=0.01), "backlash at 'half_shafts' beside the clutch or gearbox"),
                              (dict(engine_lag=0.05), "and the HIL plant's engine_lag is not implemented")):
        with pytest.raises(ParameterError) as exc:
            sens.sensitivity('c_s', [1.43e4], params=_amt12(gear=7, **changes), run=run)
        assert fragment in str(exc.value) and '\n' not in str(exc.value)
