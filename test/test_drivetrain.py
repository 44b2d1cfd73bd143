"""The clutch and the gearbox of the `series` model (shared/MODEL.md "The clutch and the gearbox").

Against constructions of this test's own: the modes of every gear of
config/amt12.yaml against the series model assembled here from MODEL.md's
description (clutch locked); a launch from rest (the clutch slips, then
locks; energy closes including the clutch heat and the dampers, which the
engine books exactly per held step); judder with a falling μ; shifts 1 → 2 →
3 and 6 → 7 through profile CSVs with clutch and gear columns; and one shift
against scipy's solve_ivp with located events and a state machine written
here.

Tolerances: frequencies to 1e-6 relative (two eigen-decompositions of the
same matrices); a stage's release and engagement are checked at the end of
each step (the engine's rule, shared/MODEL.md "to the step's resolution"),
so the independent solution applies the same rule on the same 1 ms grid.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import truck_drivetrain as td
from truck_drivetrain.hybrid import HybridError
from truck_drivetrain.manoeuvres import ManoeuvreError, from_csv, from_knots, profile_inputs
from truck_drivetrain.model import ModelError
from truck_drivetrain.model.system import modes_of
from truck_drivetrain.run import RunError

ROOT = Path(__file__).resolve().parent.parent
AMT12 = ROOT / 'config' / 'amt12.yaml'
H = 1e-3


@pytest.fixture(scope='module')
def amt12():
    return td.load_params(AMT12)


def _cli(*args):
    return subprocess.run([sys.executable, '-m', 'truck_drivetrain', *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=900)


def _simulated_bag(bag, config, csv, duration: str, *topics):
    """`simulate` of the series truck of ``config`` on the profile ``csv`` from 2 m/s, recorded to ``bag``:
    the messages of each of ``topics``."""
    from truck_drivetrain.recording.reader import BagReader
    out = _cli('simulate', '--model', 'series', '--config', str(config), '--profile', str(csv), '--duration', duration,
               '--initial-speed', '2', '--out', str(bag))
    assert out.returncode == 0, out.stderr
    with BagReader(bag) as r:
        return [[m for _, _, m in r.messages(topic)] for topic in topics]


# -- an independent assembly of the series model (MODEL.md), clutch locked ----------------------

def _series_matrices(p: td.Params, ratios, clutch_locked=True):
    """M, K, C of the series driveline in one gear (i1, i2, i3 = ``ratios``), built here from MODEL.md.

    Coordinates: flywheel (+ the disc when locked), [disc], gear3 ... gear9, the two gears 10, wheel.
    """
    i1, i2, i3 = ratios
    disc = () if clutch_locked else (p.clutch_disc_inertia,)
    J = np.array([p.I_z + (p.clutch_disc_inertia if clutch_locked else 0.0), *disc, p.I3, p.I4, p.I5, p.I6,
                  p.I7, p.I8, p.I9, 2 * p.I10, 4 * p.I_t + p.m * p.r_d ** 2 / p.eta_u])
    n = len(J)
    o = 0 if clutch_locked else 1            # index shift after the disc
    g3, g4, g5, g6, g7, g8, g9, g10, w = (k + o for k in range(1, 10))
    K, C = np.zeros((n, n)), np.zeros((n, n))

    def add(coeffs, k, b):
        a = np.zeros(n)
        for j, c in coeffs:
            a[j] += c
        K[...] += k * np.outer(a, a)
        C[...] += b * np.outer(a, a)

    c_u = 1.0 / (1.0 / p.c_o + 1.0 / p.c_t)
    add(((o, -1.0), (g3, 1.0)), p.c_s, p.k_s)
    add(((g4, -1.0), (g5, 1.0)), p.c1, p.k1)
    add(((g6, -1.0), (g7, 1.0)), p.c2, p.k2)
    add(((g8, -1.0), (g9, 1.0)), p.c3, p.k3)
    add(((g10, -1.0), (w, 1.0)), 2 * c_u, 2 * p.k_u)
    for pin, drv, i, r in ((g3, g4, i1, p.r4), (g5, g6, i2, p.r6), (g7, g8, i3, p.r8), (g9, g10, p.i4, p.r10)):
        if i is None:
            continue
        rp = r / i
        m_eq = 1.0 / (rp ** 2 / J[pin] + r ** 2 / J[drv])
        add(((pin, rp), (drv, r)), p.k_mesh, 2 * p.zeta_mesh * np.sqrt(p.k_mesh * m_eq))
    return np.diag(J), K, C


def _frequencies(M, K, C):
    n = M.shape[0]
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -np.linalg.solve(M, K)
    A[n:, n:] = -np.linalg.solve(M, C)
    lam = np.linalg.eigvals(A)
    scale = np.max(np.abs(lam))
    osc = lam[(lam.imag > 1e-9 * scale) & (np.abs(lam) > 1e-6 * scale)]
    return np.sort(np.abs(osc) / (2 * np.pi))


def _rows(p):
    return list(zip(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3))


def test_amt12_is_the_12_speed_set_of_the_model_doc(amt12):
    typical = [14.94, 11.73, 9.04, 7.09, 5.54, 4.35, 3.44, 2.70, 2.08, 1.63, 1.27, 1.00]
    totals = [a * b * c for a, b, c in _rows(amt12)]
    assert np.max(np.abs(np.array(totals) / typical - 1)) < 0.005
    assert set(amt12.gearbox_i1) == {1.27, 1.0} and set(amt12.gearbox_i2) == {2.70, 1.63, 1.0}
    assert set(amt12.gearbox_i3) == {4.35, 1.0} and amt12.gear == 1 and amt12.clutch_torque_nm == 1300.0


@pytest.mark.parametrize('gear', range(0, 13))
def test_modes_per_gear_match_an_independent_construction(amt12, gear):
    out = _cli('modes', '--model', 'series', '--config', str(AMT12), '--gear', str(gear), '--json')
    assert out.returncode == 0, out.stderr
    import json
    modes = json.loads(out.stdout)
    got = np.sort([m['frequency_hz'] for m in modes if m['kind'] == 'oscillatory'])
    row = (1.27, None, 4.35) if gear == 0 else _rows(amt12)[gear - 1]
    want = _frequencies(*_series_matrices(amt12, row))
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert 'clutch' in modes[0]['contact_state'] and f'gear {gear}' in modes[0]['contact_state']


def test_the_shuffle_frequencies_are_the_model_docs_without_damping(amt12):
    # MODEL.md: about 8.0 Hz in a 1.00 gear, 3.9 Hz at 3.44 and 1.6 Hz at 14.94 (the paper's other values)
    undamped = amt12.replace(k_u=0.0)
    for gear, f in ((12, 8.0), (7, 3.9), (1, 1.6)):
        first = td.DrivetrainModel(undamped.replace(gear=gear), 'series').modes()
        shuffle = [m for m in first if m.kind == 'oscillatory'][0].frequency_hz
        print(f'gear {gear}: shuffle {shuffle:.3f} Hz (MODEL.md about {f})')
        assert abs(shuffle / f - 1) < 0.02


def test_amt12_shaft_damping_gives_the_shuffle_its_stated_ratio(amt12):
    zeta = []
    for gear in range(1, 13):
        md = [m for m in td.DrivetrainModel(amt12.replace(gear=gear), 'series').modes() if m.kind == 'oscillatory']
        zeta.append(md[0].damping_ratio)
    print('shuffle damping ratio per gear:', np.round(zeta, 3))
    assert 0.04 <= min(zeta) and max(zeta) <= 0.13
    assert abs(zeta[0] - 0.043) < 0.002 and abs(zeta[6] - 0.087) < 0.003 and abs(zeta[11] - 0.092) < 0.003


def test_no_clutch_and_no_tables_is_todays_model_to_the_bit():
    p0 = td.Params()
    m0, m1 = td.DrivetrainModel(p0, 'series'), td.DrivetrainModel(p0.replace(clutch_lag=0.1, sync_torque_nm=300.0),
                                                                  'series')
    assert m0.joints == m1.joints and np.array_equal(m0.A, m1.A) and np.array_equal(m0.B, m1.B)
    assert not m0.clutches and m0.gearbox is None
    a = td.simulate(model='series', duration=2.0)
    b = td.simulate(model='series', duration=2.0, params=p0.replace(clutch_lag=0.1))
    assert np.array_equal(a.states, b.states) and a.engine is None


# -- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize('changes, match', [
    (dict(gearbox_i1=(1.27, 1.0), gearbox_i2=(2.7,), gearbox_i3=(4.35, 4.35)), 'unequal length'),
    (dict(gearbox_i1=(1.27, 0.0), gearbox_i2=(2.7, 2.7), gearbox_i3=(4.35, 4.35)),
     r'gear 2 has ratio 0; expected every ratio > 0'),
    (dict(gearbox_i1=(1.27, 1.0), gearbox_i2=(2.7, 2.7), gearbox_i3=(4.35, 4.35), gear=3), 'gear = 3 is out of range'),
    (dict(gear=2), 'without gearbox tables'),
    (dict(clutch_peak=0.9), 'clutch_peak = 0.9'),
])
def test_bad_tables_and_gears_are_refused_naming_them(changes, match):
    with pytest.raises(td.ParameterError, match=match):
        td.Params(**changes)


def test_paper_refuses_the_clutch_and_the_gearbox_in_one_line(amt12):
    with pytest.raises(ModelError, match=r"clutch_torque_nm = 1300.0: the 'paper' model has no friction clutch"):
        td.DrivetrainModel(amt12, 'paper')
    out = _cli('simulate', '--config', str(AMT12), '--duration', '1', '--out', '/tmp/never.mcap')
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_bad_gear_and_clutch_columns_are_refused(tmp_path, amt12):
    bad = tmp_path / 'g.csv'
    bad.write_text('time_s,torque_nm,gear\n0,0,1\n1,0,2.5\n')
    with pytest.raises(ManoeuvreError, match=r'gear = 2.5 at 1 s; expected a whole number'):
        profile_inputs(bad)
    bad.write_text('time_s,torque_nm,clutch\n0,0,1\n1,0,1.5\n')
    with pytest.raises(ManoeuvreError, match=r'clutch = 1.5 at 1 s'):
        profile_inputs(bad)
    bad.write_text('time_s,torque_nm,retarder\n0,0,1\n')   # (brake and grade are columns now)
    with pytest.raises(ManoeuvreError, match=r"column\(s\) 'retarder'"):
        profile_inputs(bad)
    bad.write_text('time_s,torque_nm,clutch\n0,0,1\n1,0,nan\n')
    with pytest.raises(ManoeuvreError, match=r"line 3: clutch = 'nan'; expected a finite number"):
        profile_inputs(bad)
    # a clutch command to a model without the clutch, a gear to one without tables: refused in one line
    bad.write_text('time_s,torque_nm,clutch,gear\n0,0,1,1\n')
    with pytest.raises(RunError, match=r"names 'clutch', 'gear', which no element of the model reads"):
        td.simulate(td.Run(model='series', duration=1.0, manoeuvre=from_csv(bad), inputs=profile_inputs(bad)))
    bad.write_text('time_s,torque_nm,gear\n0,0,1\n1,0,13\n')
    run = td.Run(model='series', duration=2.0, manoeuvre=from_csv(bad), inputs=profile_inputs(bad),
                 initial_speed=2.0)
    with pytest.raises(HybridError, match=r'gear input 13 at t = 1 s; expected a whole number 0 \(neutral\) ... 12'):
        td.simulate(run, params=amt12)


# -- the launch --------------------------------------------------------------------------------

def _launch(p, duration=8.0, dissipation=False):
    """From rest, the engine at 1000 rpm: the clutch closes to 0.5 over 1 s and the engine torque follows
    at 97 % of what the clutch passes (the engine speed nearly held, as a launch controller holds it)."""
    m = td.DrivetrainModel(p, 'series')
    x0 = np.zeros(2 * m.n)
    x0[m.n + m.flywheel] = 1000 * np.pi / 30
    u = from_knots([0, 0.2, 1.2, duration], [0, 0, 0.5, 0.5])
    torque = from_knots([0, 0.2, 1.2, duration], [0, 0, 0.97 * 0.5 * p.clutch_torque_nm,
                                                   0.97 * 0.5 * p.clutch_torque_nm])
    run = td.Run(model='series', step=H, rate=1000.0, duration=duration, manoeuvre=torque,
                 inputs={'clutch': u}, initial_state=tuple(x0))
    return td.simulate(run, params=p, dissipation=dissipation)


def _launch_at_constant_torque(p, duration):
    """From rest, the engine at 1000 rpm and 600 N·m throughout, the clutch closing to 0.6 over 3 s."""
    m = td.DrivetrainModel(p, 'series')
    x0 = np.zeros(2 * m.n)
    x0[m.n + m.flywheel] = 1000 * np.pi / 30
    run = td.Run(model='series', step=H, rate=1000.0, duration=duration,
                 manoeuvre=from_knots([0, duration], [600, 600]),
                 inputs={'clutch': from_knots([0, 0.1, 3.0, duration], [0, 0.35, 0.6, 0.6])},
                 initial_state=tuple(x0))
    return td.simulate(run, params=p)


@pytest.fixture(scope='module')
def launch(amt12):
    return _launch(amt12, dissipation=True)


def test_launch_slips_then_locks_and_the_engine_turns_with_the_wheels(launch):
    res, n = launch, launch.model.n
    fly, disc = res.model.flywheel, res.model.joints.index('clutch_disc')
    locks = [e for e in res.engine.events if e.element == 'clutch_friction' and e.new == 0]
    assert res.clutch_modes[0, 0] != 0 and len(locks) == 1, res.engine.events
    t_lock = locks[0].time
    slip = res.states[:, n + fly] - res.states[:, n + disc]
    assert np.all(slip[res.t < t_lock - 0.01] > 0) and np.all(np.abs(slip[res.t > t_lock + 0.01]) < 1e-6)
    ratio = res.model.speed_ratio
    worst = 0.0
    for t0 in np.arange(np.ceil(t_lock * 10) / 10, res.t[-1] - 2.0, 0.1):
        k0, k1 = int(round(t0 * 1000)), int(round((t0 + 2.0) * 1000))
        engine = res.states[k1, fly] - res.states[k0, fly]
        wheel = res.states[k1, res.model.wheel] - res.states[k0, res.model.wheel]
        worst = max(worst, abs(engine - ratio * wheel) / abs(engine))
    print(f'lock at {t_lock:.4f} s; engine angle over 2 s against wheel angle x {ratio:.4f}: worst {worst:.2e}')
    assert worst < 1e-3
    # the instantaneous speeds oscillate (the shuffle), their ratio is not exact
    v = res.states[res.t > t_lock + 0.1]
    assert np.max(np.abs(v[:, n + fly] / v[:, n + res.model.wheel] / ratio - 1)) > 1e-3


def test_launch_energy_closes_with_the_clutch_heat(launch):
    e, res = launch.engine, launch
    E0 = (e.kinetic_energy(res.states[:1]) + e.potential_energy(res.states[:1], res.stage_mesh[:1],
                                                                 res.stage_offset[:1]))[0]
    E1 = e.stored_energy()
    W = e.engine_work
    parts = {'stored': E1 - E0, 'clutch heat': e.clutch_heat.sum(), 'dampers': e.damping_dissipation,
             'resistance': -e.resistance_work, 'released springs': e.release_energy}
    residual = W - sum(parts.values())
    print(f'work in {W:.1f} J; ' + ', '.join(f'{k} {v:.1f} J' for k, v in parts.items())
          + f'; residual {residual:.3g} J ({residual / W:.2e} of the work)')
    assert e.clutch_heat[0] > 0.1 * W and parts['dampers'] > 0
    assert abs(residual) < 1e-6 * W


def test_a_falling_mu_makes_the_launch_judder(amt12):
    from scipy.signal import butter, sosfiltfilt
    env = {}
    for slope in (0.0, -0.001):
        res = _launch_at_constant_torque(amt12.replace(clutch_mu_slope=slope), duration=4.0)
        assert any(e.element == 'clutch_friction' and e.new == 0 for e in res.engine.events), slope
        n = res.model.n
        slip = res.states[:, n] - res.states[:, n + 1]
        locks = [e.time for e in res.engine.events if e.element == 'clutch_friction' and e.new == 0]
        t_end = locks[0] - 0.25
        # the disc's mode on its damper spring (the driven side's that a falling μ undamps)
        osc = sosfiltfilt(butter(2, [40.0, 80.0], btype='band', fs=1000.0, output='sos'), slip)
        env[slope] = [np.sqrt(np.mean(osc[(res.t >= a) & (res.t < a + 0.25)] ** 2))
                      for a in np.arange(0.25, t_end - 0.25, 0.25)]
        sel = (res.t > 0.5) & (res.t < t_end)
        spec = np.abs(np.fft.rfft((slip[sel] - np.polyval(np.polyfit(res.t[sel], slip[sel], 3), res.t[sel]))
                                  * np.hanning(sel.sum())))
        f = np.fft.rfftfreq(sel.sum(), 1e-3)
        band = f > 5
        print(f'slope {slope}: slip oscillation (40-80 Hz) by 0.25 s: {np.round(env[slope], 4)}; '
              f'spectral peak above 5 Hz at {f[band][np.argmax(spec[band])]:.1f} Hz')
    assert env[0.0][-1] < env[0.0][0] / 3                 # rings down without judder
    assert env[-0.001][-1] > 10 * env[-0.001][0]         # grows with a falling μ


def test_the_driven_sides_modes_with_the_clutch_slipping(amt12):
    # slipping, the clutch passes a torque that does not depend on the twist: the driven side alone
    m = td.DrivetrainModel(amt12, 'series')
    osc = [md for md in modes_of(m.A, m.n) if md.kind == 'oscillatory']
    M, K, C = _series_matrices(amt12, _rows(amt12)[0], clutch_locked=False)
    np.testing.assert_allclose([md.frequency_hz for md in osc], _frequencies(M, K, C), rtol=1e-6)
    print('driven side slipping, gear 1:', [(round(md.frequency_hz, 2), round(md.damping_ratio, 4)) for md in osc[:3]])


# -- shifts ----------------------------------------------------------------------------------

# The AMT's sequence, by hand: torque down, clutch open, the gear asked for and given time (each
# changing stage synchronises in turn from the output side, ~1 s each for the main and range stages
# at the default 400 N·m), clutch closed, torque up. An empty gear cell holds the gear.
SHIFT_123 = """time_s,torque_nm,clutch,gear
0,600,1,1
1.0,600,1,
1.2,0,1,
1.3,0,0,
1.35,0,0,2
2.35,0,0,
2.55,0,1,
2.75,600,1,
5.5,600,1,
5.7,0,1,
5.8,0,0,
5.85,0,0,3
8.85,0,0,
9.05,0,1,
9.25,600,1,
12.5,600,1,
"""
SHIFT_67 = """time_s,torque_nm,clutch,gear
0,600,1,6
1.0,600,1,
1.2,0,1,
1.3,0,0,
1.35,0,0,7
4.6,0,0,
4.8,0,1,
5.0,600,1,
8.0,600,1,
"""


def _shift(tmp_path, amt12, text, name, gear0, v0, duration):
    csv = tmp_path / f'{name}.csv'
    csv.write_text(text)
    run = td.Run(model='series', step=H, rate=1000.0, duration=duration, manoeuvre=from_csv(csv),
                 inputs=profile_inputs(csv), initial_speed=v0)
    return csv, td.simulate(run, params=amt12.replace(gear=gear0), dissipation=True)


@pytest.fixture(scope='module')
def shifts(tmp_path_factory, amt12):
    d = tmp_path_factory.mktemp('shifts')
    return {'123': _shift(d, amt12, SHIFT_123, 's123', 1, 2.0, 12.5),
            '67': _shift(d, amt12, SHIFT_67, 's67', 6, 8.0, 8.0)}


def _check_shift(res, t_request, old, new, settle_from):
    e = res.engine
    gb = res.model.gearbox
    stages = [si for si in range(3) if gb.ratio(si, old) != gb.ratio(si, new)]
    after = [ev for ev in e.events if t_request - 1e-9 <= ev.time < settle_from]
    for si in stages:
        name = gb.stages[si].name
        out = [ev for ev in after if ev.element == name and ev.new == 0][0]
        inn = [ev for ev in after if ev.element == name and ev.new == 1][0]
        sync = f'sync_{name}_{gb.ratio(si, new):g}'
        slid = [ev for ev in after if ev.element == sync and ev.old == 2 and ev.new in (-1, 1)]
        freed = [ev for ev in after if ev.element == sync and ev.new == 2]
        assert out.time <= slid[0].time <= freed[0].time == inn.time, (name, after)
        k = int(round(inn.time / H))
        ms = e.meshes[res.stage_mesh[k, si]]
        assert res.stage_engaged[k - 1, si] == 0 and res.stage_torque[k - 1, si] == 0.0
        jump = abs(res.stage_torque[k, si])
        # no preload: the spring starts at its zero, only the damper sees the slip left (< tolerance)
        bound = ms.b * ms.r_pinion ** 2 * gb.sync_tolerance
        preload = ms.k * ms.r_pinion * abs(res.states[k, :res.model.n] @ ms.a)
        print(f'{name}: out {out.time:.3f} s, synchronised {inn.time - out.time:.3f} s, engaged at {inn.time:.3f} s, '
              f'torque jump {jump:.3g} N·m (<= {bound:.3g}; without the offset {preload:.3g})')
        assert jump <= bound and preload > 1e3 * bound
    engaged = [ev for ev in after if ev.element == 'gear' and ev.new == new]
    assert engaged and engaged[0].time == max(ev.time for ev in after if ev.element in
                                               [gb.stages[si].name for si in stages] and ev.new == 1)
    # settled in the new gear: every stage engaged, its slip nil, the engine at the new total ratio
    k0, k1 = int(round(settle_from / H)), int(round((settle_from + 2.0) / H))
    assert np.all(res.gear[k0:k1 + 1] == new) and np.all(res.stage_engaged[k0:k1 + 1] == 1)
    slip = np.max(np.abs(res.stage_slip[k0:k1 + 1]))
    ratio = np.prod([gb.ratio(si, new) for si in range(3)]) * res.model.params.i4
    fly, wheel = res.model.flywheel, res.model.wheel
    engine = res.states[k1, fly] - res.states[k0, fly]
    err = abs(engine - ratio * (res.states[k1, wheel] - res.states[k0, wheel])) / abs(engine)
    print(f'gear {new}: stage slip after <= {slip:.2e} rad/s; engine angle over 2 s vs wheel x {ratio:.4f}: {err:.2e}')
    assert slip < 0.1 * gb.sync_tolerance and err < 1e-3   # the mesh compliance rings a little


def test_shifts_1_2_3_synchronise_engage_and_settle(shifts):
    _, res = shifts['123']
    _check_shift(res, 1.35, 1, 2, 2.9)
    _check_shift(res, 5.85, 2, 3, 9.8)


def test_shift_6_7_changes_every_stage_and_settles(shifts):
    _, res = shifts['67']
    _check_shift(res, 1.35, 6, 7, 5.5)


@pytest.mark.parametrize('which', ['123', '67'])
def test_energy_closes_through_the_shifts(shifts, which):
    # the synchronisers' heat, the released meshes' springs and the engaged ones' offsets all booked
    _, res = shifts[which]
    e = res.engine
    E0 = (e.kinetic_energy(res.states[:1]) + e.potential_energy(res.states[:1], res.stage_mesh[:1],
                                                                 res.stage_offset[:1]))[0]
    W = e.engine_work
    parts = [e.stored_energy() - E0, e.clutch_heat.sum(), e.damping_dissipation, -e.resistance_work,
             e.release_energy]
    residual = W - sum(parts)
    print(f'{which}: work {W:.1f} J, synchronisers\' heat {e.clutch_heat[1:].sum():.1f} J, released springs '
          f'{e.release_energy:.2e} J; residual {residual:.3g} J ({residual / W:.1e})')
    assert e.clutch_heat[1:].sum() > 0 and abs(residual) < 1e-6 * W


def test_a_shift_under_load_waits_and_says_so(tmp_path, amt12):
    csv = tmp_path / 'load.csv'
    csv.write_text('time_s,torque_nm,gear\n0,600,1\n0.5,600,2\n1.0,600,\n1.2,0,\n2.0,0,\n')
    run = td.Run(model='series', duration=2.0, rate=1000.0, manoeuvre=from_csv(csv), inputs=profile_inputs(csv),
                 initial_speed=2.0)
    res = td.simulate(run, params=amt12)
    out = [ev for ev in res.engine.events if ev.element == 'splitter' and ev.new == 0]
    assert any('gear 2 requested' in s and 'waits' in s for s in res.engine.log), res.engine.log
    assert out and out[0].time > 1.0                       # not before the torque came down
    k = int(round(out[0].time * 1000))
    # the torque at the step's end that let it go (the record there is after the release), and before it
    ms = res.engine.meshes[res.stage_mesh[k - 1, 0]]
    x = res.states[k]
    n = res.model.n
    at_release = ms.sense * ms.r_pinion * (ms.k * (x[:n] @ ms.a - res.stage_offset[k - 1, 0]) + ms.b * (x[n:] @ ms.a))
    assert abs(at_release) < 50.0 <= np.min(np.abs(res.stage_torque[500:1000, 0]))


def test_simulate_records_a_shift_from_the_csv(tmp_path, shifts):
    csv, res = shifts['123']
    gb, cl = _simulated_bag(tmp_path / 's.mcap', AMT12, csv, '12.5', 'drivetrain/gearbox', 'drivetrain/clutch')
    assert len(gb) == len(cl) == 1250
    assert list(gb[0].name) == ['gear', 'requested', 'splitter', 'main', 'range']
    assert list(cl[0].name) == ['clutch', 'mode']
    # the same steps as the 1 kHz record of the same profile, every 10th record
    pos = np.array([m.position for m in gb])
    np.testing.assert_array_equal(pos[:, 0], res.gear[::10])
    np.testing.assert_array_equal(pos[:, 1], res.gear_requested[::10])
    np.testing.assert_array_equal(pos[:, 2:], res.stage_engaged[::10])
    np.testing.assert_array_equal(np.array([m.velocity for m in gb])[:, 2:], res.stage_slip[::10])
    c = np.array([[m.position[0], m.velocity[0], m.effort[0], m.position[1]] for m in cl])
    np.testing.assert_array_equal(c[:, 0], res.clutch_input[::10, 0])
    np.testing.assert_array_equal(c[:, 2], res.clutch_torque[::10, 0])
    np.testing.assert_array_equal(c[:, 3], res.clutch_modes[::10, 0])
    n = res.model.n
    np.testing.assert_array_equal(c[:, 1], res.states[::10, n] - res.states[::10, n + 1])
    assert set(np.unique(pos[:, 0])) == {0.0, 1.0, 2.0, 3.0}


# -- one shift against solve_ivp with events ---------------------------------------------------------

def test_a_splitter_shift_matches_solve_ivp_with_located_events(amt12):
    """Coasting in gear 1, clutch open, gear 2 asked for at 0.1 s: release, synchronise, engage, ring."""
    from scipy.integrate import solve_ivp
    p = amt12
    T_END, T_REQ = 0.6, 0.1
    run = td.Run(model='series', step=H, rate=1000.0, duration=T_END, manoeuvre=from_knots([0], [0.0]),
                 inputs={'clutch': from_knots([0], [0.0]), 'gear': from_knots([0, T_REQ, T_REQ], [1, 1, 2])},
                 initial_speed=2.0)
    res = td.simulate(run, params=p)
    m = res.model
    n = m.n
    # this test's own model: the disc free of the flywheel, gear 1's meshes, MODEL.md's resistance
    M, K1, C1 = _series_matrices(p, _rows(p)[0], clutch_locked=False)
    g3, g4 = 2, 3
    r4 = p.r4
    a_old = np.zeros(n)
    a_old[g3], a_old[g4] = r4 / 1.27, r4
    a_new = np.zeros(n)
    a_new[g3], a_new[g4] = r4 / 1.0, r4
    J = np.diag(M)

    def mesh_b(rp):
        return 2 * p.zeta_mesh * np.sqrt(p.k_mesh / (rp ** 2 / J[g3] + r4 ** 2 / J[g4]))
    b_old, b_new = mesh_b(r4 / 1.27), mesh_b(r4)
    K0 = K1 - p.k_mesh * np.outer(a_old, a_old)
    C0 = C1 - b_old * np.outer(a_old, a_old)
    s_new = np.zeros(n)
    s_new[g3], s_new[g4] = 1.0, 1.0         # slip at the splitter input across ratio 1.0
    Minv = 1.0 / J

    def resistance(v):
        return -(p.r_d / p.eta_u) * (p.f * p.m * p.g * np.cos(p.alpha) * np.tanh(v / p.v_eps) + p.m * p.g *
                                     np.sin(p.alpha) + p.KA * v * abs(v))

    def rhs(phase, off=0.0):
        def f(t, x):
            q, v = x[:n], x[n:]
            if phase == 'old':
                K, C, extra = K1, C1, np.zeros(n)
            elif phase == 'sync':
                K, C = K0, C0
                extra = -400.0 * np.sign(s_new @ v) * s_new
            else:
                K, C = K0 + p.k_mesh * np.outer(a_new, a_new), C0 + b_new * np.outer(a_new, a_new)
                extra = p.k_mesh * a_new * off
            load = -K @ q - C @ v + extra
            load[-1] += resistance(p.r_d * v[-1])
            return np.concatenate([v, Minv * load])
        return f

    x0 = res.states[0].copy()
    opts = dict(method='DOP853', rtol=1e-11, atol=1e-12, max_step=2e-5)
    s1 = solve_ivp(rhs('old'), (0, T_REQ), x0, **opts)
    x = s1.y[:, -1]
    torque = (r4 / 1.27) * (p.k_mesh * (a_old @ x[:n]) + b_old * (a_old @ x[n:]))
    assert abs(torque) < p.shift_release_torque        # coasting, clutch open: it lets go at once

    def within(t, x):
        return abs(s_new @ x[n:]) - p.sync_tolerance
    within.terminal, within.direction = True, -1
    s2 = solve_ivp(rhs('sync'), (T_REQ, T_END), x, events=within, **opts)
    t_cross = s2.t_events[0][0]
    # the engine checks at each step's end: engagement at the first step boundary after the crossing
    t_eng = np.ceil(t_cross / H - 1e-9) * H
    s2b = solve_ivp(rhs('sync'), (t_cross, t_eng), s2.y_events[0][0], **opts)
    x = s2b.y[:, -1]
    off = a_new @ x[:n]
    s3 = solve_ivp(rhs('new', off), (t_eng, T_END), x, dense_output=True, **opts)
    inn = [ev for ev in res.engine.events if ev.element == 'splitter' and ev.new == 1][0]
    out = [ev for ev in res.engine.events if ev.element == 'splitter' and ev.new == 0][0]
    assert out.time == pytest.approx(T_REQ, abs=1e-12) and inn.time == pytest.approx(t_eng, abs=1e-9)
    t_cmp = np.arange(round(t_eng / H) + 1, round(T_END / H)) * H
    ref = s3.sol(t_cmp).T
    got = res.states[np.round(t_cmp / H).astype(int)]
    err_w = np.max(np.abs(got[:, n:] - ref[:, n:]))
    err_q = np.max(np.abs(got[:, :n] - ref[:, :n]))
    print(f'crossing {t_cross:.6f} s, engaged {t_eng:.3f} s; after it, largest speed error {err_w:.2e} rad/s, '
          f'angle error {err_q:.2e} rad')
    # the engine holds the resistance over each step (its one approximation here)
    assert err_w < 1e-4 and err_q < 1e-6


def test_a_run_cut_into_ticks_is_the_run_in_one_call_to_the_bit(tmp_path, amt12):
    """What a node stepping 10 steps a tick computes: the same states, modes and gearbox events."""
    from truck_drivetrain.hybrid import HybridEngine
    csv = tmp_path / 'tick.csv'
    csv.write_text(SHIFT_123)
    run = td.Run(model='series', step=H, rate=100.0, duration=3.0, manoeuvre=from_csv(csv),
                 inputs=profile_inputs(csv), initial_speed=2.0)
    m = td.DrivetrainModel(amt12, 'series')
    cmd = run.manoeuvre.per_step(H, run.n_steps)
    z0 = m.equilibrium(float(cmd[0]), 2.0)
    blocks = []
    for chunk in (run.n_steps, 10):
        eng = HybridEngine(m, H)
        ins = run.element_inputs(eng.inputs, defaults=eng.input_defaults)
        eng.reset(z0, float(cmd[0]), ins[:, 0])
        parts = [eng.run(cmd[k:k + chunk], 10, ins[:, k:k + chunk]) for k in range(0, run.n_steps, chunk)]
        blocks.append(({f: np.concatenate([getattr(b, f) for b in parts]) for f in
                        ('states', 'clutch_input', 'clutch_modes', 'gear', 'stage_engaged', 'stage_slip')},
                       eng.events))
    (whole, ev_whole), (ticks, ev_ticks) = blocks
    for f in whole:
        np.testing.assert_array_equal(whole[f], ticks[f], err_msg=f)
    assert ev_whole == ev_ticks and any(e.element == 'gear' and e.new == 2 for e in ev_whole)


# -- the service brake and the road grade as inputs (issue 18: the built-in drive's stop and hill) ------

BRAKE_NM = 20000.0   # 40 kN at the tyres × r_d = 0.5 m: 2 m/s² on the 18.9 t truck


@pytest.fixture(scope='module')
def hill_and_brake(amt12):
    """A launch up a 1 % hill (the grade ramped in over 1-2 s), then the clutch open and full brake to a stop.

    In gear 1 the gearbox's inertias (Table 1's, times the ratio squared) are 70 % of the truck's at the
    wheel: full brake decelerates about 0.9 m/s², not 2.
    """
    p = amt12.replace(brake_torque_nm=BRAKE_NM)
    m = td.DrivetrainModel(p, 'series')
    x0 = np.zeros(2 * m.n)
    x0[m.n + m.flywheel] = 1000 * np.pi / 30
    T = 9.0
    run = td.Run(model='series', step=H, rate=1000.0, duration=T,
                 manoeuvre=from_knots([0, 4.0, 4.2, T], [600, 600, 0, 0]),
                 inputs={'clutch': from_knots([0, 0.1, 3.0, 4.2, 4.3, T], [0, 0.35, 0.6, 0.6, 0, 0]),
                         'brake': from_knots([0, 4.3, 4.6, T], [0, 0, 1.0, 1.0]),
                         'grade': from_knots([0, 1.0, 2.0, T], [0, 0, 0.01, 0.01])},
                 initial_state=tuple(x0))
    return td.simulate(run, params=p, dissipation=True)


def test_the_brake_is_off_by_default_and_an_input_when_on(amt12):
    assert 'brake' not in td.HybridEngine(td.DrivetrainModel(amt12, 'series'), H).inputs
    e = td.HybridEngine(td.DrivetrainModel(amt12.replace(brake_torque_nm=BRAKE_NM), 'series'), H)
    assert e.inputs == ('clutch', 'brake', 'gear') and e.input_defaults == (1.0, 0.0, 1.0)
    with pytest.raises(ModelError, match='brake_torque_nm'):
        td.DrivetrainModel(td.Params(brake_torque_nm=1.0), 'paper')
    e.reset(np.zeros(e.nz))
    with pytest.raises(HybridError, match='non-finite'):
        e.run(np.zeros(10), 10, np.array([[1.0] * 10, [np.nan] * 10, [1.0] * 10]))
    with pytest.raises(HybridError, match='grade input'):
        e.run(np.zeros(10), 10, grade=np.full(10, np.nan))
    with pytest.raises(HybridError, match='grade input'):
        e.run(np.zeros(10), 10, grade=1.0)


def test_the_brake_stops_the_truck_on_the_hill_and_holds_it(hill_and_brake):
    res = hill_and_brake
    n, w = res.model.n, res.model.wheel
    ib = res.engine.elements.index('brake') - res.engine.D
    v = res.states[:, n + w] * res.model.params.r_d
    k_stop = int(np.flatnonzero(res.clutch_modes[:, ib] == 0)[0])
    t_stop = res.t[k_stop]
    a = np.diff(v[int(4.7 / H):k_stop]) / H
    hold = res.clutch_torque[k_stop + 100:, ib]
    # the grade's torque at the wheel the brake holds: m·g·sin(0.01)·r_d/η_u
    p = res.model.params
    grade_nm = p.m * p.g * np.sin(0.01) * p.r_d / p.eta_u
    print(f'speed at 4.3 s {v[int(4.3 / H)] * 3.6:.2f} km/h; braking {a.mean():.2f} m/s²; stopped and stuck at '
          f'{t_stop:.3f} s; held to {res.t[-1]:g} s at {np.max(np.abs(res.states[k_stop:, n + w])):.1e} rad/s '
          f'with |torque| <= {np.max(np.abs(hold)):.0f} N·m (grade {grade_nm:.0f} N·m, limit {BRAKE_NM:.0f})')
    assert v[int(4.3 / H)] > 1.0 and -2.5 < a.mean() < -0.5
    assert np.all(res.clutch_modes[k_stop:, ib] == 0) and t_stop < res.t[-1] - 1.0
    assert np.all(res.states[k_stop:, n + w] == res.states[k_stop, n + w])   # stuck: the wheel held at rest
    # the gear train winds the half-shafts up against the held wheel and rings (the torque swings about
    # the grade's); the brake holds through it, below its capacity
    assert np.all(np.abs(hold) <= BRAKE_NM) and np.max(np.abs(hold)) > grade_nm


def test_energy_closes_with_the_hill_and_the_brake(hill_and_brake):
    res = hill_and_brake
    e = res.engine
    ib = e.elements.index('brake') - e.D
    E0 = (e.kinetic_energy(res.states[:1]) + e.potential_energy(res.states[:1], res.stage_mesh[:1],
                                                                 res.stage_offset[:1]))[0]
    W = e.engine_work
    parts = {'stored': e.stored_energy() - E0, 'clutch heat': e.clutch_heat[0], 'brake heat': e.clutch_heat[ib],
             'synchronisers': e.clutch_heat.sum() - e.clutch_heat[0] - e.clutch_heat[ib],
             'dampers': e.damping_dissipation, 'resistance and the hill': -e.resistance_work,
             'released springs': e.release_energy}
    residual = W - sum(parts.values())
    print(f'work in {W:.1f} J; ' + ', '.join(f'{k} {v:.1f} J' for k, v in parts.items())
          + f'; residual {residual:.3g} J ({residual / W:.2e} of the work)')
    assert parts['brake heat'] > 0.05 * W and abs(residual) < 1e-6 * W


def test_a_grade_input_equal_to_alpha_is_alpha(amt12):
    # the grade input replaces alpha for the run: given as alpha's value, the same run to rounding
    x0 = np.zeros(2 * td.DrivetrainModel(amt12, 'series').n)
    base = dict(model='series', step=H, rate=100.0, duration=1.0, manoeuvre=from_knots([0, 1], [300, 300]),
                initial_state=tuple(x0))
    p = amt12.replace(alpha=0.02)
    a = td.simulate(td.Run(**base), params=p)
    b = td.simulate(td.Run(**base, inputs={'grade': from_knots([0, 1], [0.02, 0.02])}), params=amt12)
    c = td.simulate(td.Run(**base, inputs={'grade': from_knots([0, 1], [0.0, 0.0])}), params=p)
    d = td.simulate(td.Run(**base), params=amt12)
    scale = np.max(np.abs(a.states))
    assert np.max(np.abs(a.states - b.states)) < 1e-12 * scale
    assert np.max(np.abs(c.states - d.states)) < 1e-12 * scale and np.max(np.abs(a.states - d.states)) > 1e-3


def test_simulate_takes_brake_and_grade_columns_from_the_csv(tmp_path, amt12):
    cfg = tmp_path / 'amt12_brake.yaml'
    text = AMT12.read_text()
    assert '    brake_torque_nm: 0.0 ' in text
    cfg.write_text(text.replace('    brake_torque_nm: 0.0 ', f'    brake_torque_nm: {BRAKE_NM} ', 1))
    csv = tmp_path / 'hill_stop.csv'
    csv.write_text('time_s,torque_nm,clutch,brake,grade\n0,600,0.6,0,0\n1,600,,,0.01\n3,600,,0,\n3.2,0,,,\n'
                   '3.3,0,0,,\n3.4,0,,1,\n8,0,,1,\n')
    js, = _simulated_bag(tmp_path / 'h.mcap', cfg, csv, '8', 'drivetrain/joint_states')
    wheel = np.array([m.velocity[list(m.name).index('wheel')] for m in js])
    p = amt12.replace(brake_torque_nm=BRAKE_NM)
    res = td.simulate(td.Run(model='series', duration=8.0, manoeuvre=from_csv(csv), inputs=profile_inputs(csv),
                             initial_speed=2.0), params=p)
    np.testing.assert_array_equal(wheel, res.states[:, res.model.n + res.model.wheel])
    print(f'wheel speed at 3.3 s {wheel[330]:.3f} rad/s, at 8 s {wheel[-1]!r}')
    assert wheel[330] > 1.0 and wheel[-1] == 0.0   # braked to rest on the hill and held
    csv.write_text('time_s,torque_nm,grade\n0,0,0.9\n')
    out = _cli('simulate', '--model', 'series', '--config', str(cfg), '--profile', str(csv), '--duration', '1',
               '--out', str(tmp_path / 'never.mcap'))
    assert out.returncode != 0 and 'grade = 0.9 rad at 0 s' in out.stderr.strip().splitlines()[-1]
