"""The hybrid engine: switching elements of any number, from outside references.

Modelica's CoupledClutches (examples/coupled_clutches.py, built through the
public API only) against the Modelica reference result of the FMI
cross-check repository (test/data/coupled_clutches, SystemModeler 5.0; its
own error is about 1e-5 rad/s against the closed forms of its first and last
phases; its clutch 1 is driven at phase 1.57 rad, as the example is) and against an independent solution with located events
(test/coupled_clutches_reference.py, solve_ivp and a PartialFriction-like
state machine). The dead zone as one kind of element among others: the HIL
plant's backlash is stepped by the same engine, and two dead zones are both
honoured.

Tolerances: speeds are compared as rad/s; the engine holds its inputs over
each step (a zero-order hold, as every runner of the package), which costs
about 10 N·m·h/2 of J1's speed at the 5 Hz drive: 6e-4 at 1 ms, 6e-5 at
0.1 ms. Mode changes of a clutch whose holding torque depends only on held
inputs are found at a step's start, so within one step.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import truck_drivetrain as td
from truck_drivetrain.hybrid import FREE, STUCK, HybridEngine, HybridError
from truck_drivetrain.model import Layout, ModelError, Resistance, Variant
from truck_drivetrain.plant import Plant

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / 'examples'))
import coupled_clutches as cc  # noqa: E402  (the example, as a user would import it)

REF_CSV = HERE / 'data' / 'coupled_clutches' / 'CoupledClutches_ref.csv'


def _modelica_grid():
    """The reference rows on the 1 ms grid (the first of a repeated event row), (1501, 5)."""
    ref = np.genfromtxt(REF_CSV, delimiter=',', names=True)
    t = ref['Time']
    on_grid = np.abs(t * 1000 - np.round(t * 1000)) < 1e-6
    ms = np.round(t[on_grid] * 1000).astype(int)
    _, first = np.unique(ms, return_index=True)
    rows = np.flatnonzero(on_grid)[first]
    out = np.column_stack([t[rows]] + [ref[f'J{k}_w'][rows] for k in (1, 2, 3, 4)])
    assert out.shape == (1501, 5)
    return out


@pytest.fixture(scope='module')
def runs():
    return {h: td.simulate(cc.run(h)) for h in (1e-3, 1e-4)}


@pytest.fixture(scope='module')
def reference():
    import coupled_clutches_reference as ref
    return ref.solve()


def _mode_changes(engine):
    return [(e.time, e.element, e.old, e.new) for e in engine.events]


@pytest.mark.parametrize('h,tol', [(1e-3, 0.02), (1e-4, 0.003)])
def test_coupled_clutches_speeds_match_the_modelica_reference(runs, h, tol):
    res = runs[h]
    ref = _modelica_grid()
    assert np.allclose(res.t, ref[:, 0], atol=1e-12)
    err = np.abs(res.velocities - ref[:, 1:])
    print(f'h = {h:g} s: max |w - w_Modelica| = {err.max():.2e} rad/s per inertia {err.max(axis=0)}')
    assert err.max() <= tol


def test_coupled_clutches_speeds_converge_to_the_located_event_solution_at_first_order(runs, reference):
    # first order: the drive and the normal forces are held over each step (zero-order hold)
    err = {h: np.abs(runs[h].velocities - reference.w).max() for h in runs}
    print(f'max |w - w_ref| = {err} rad/s')
    assert err[1e-3] <= 1e-2 and err[1e-4] <= 1e-3
    assert err[1e-3] / err[1e-4] >= 8


@pytest.mark.parametrize('h,tol', [(1e-3, 3e-3), (1e-4, 1.5e-3)])
def test_every_mode_change_is_where_the_located_event_solution_has_it(runs, reference, h, tol):
    res = runs[h]
    names = ('clutch1', 'clutch2', 'clutch3')
    mine = [(t, names.index(el), old, new) for t, el, old, new in _mode_changes(res.engine)]
    theirs = [(e.time, e.clutch - 1, e.old, e.new) for e in reference.events]
    assert [(c, o, n) for _, c, o, n in mine] == [(c, o, n) for _, c, o, n in theirs]
    worst = max(abs(a[0] - b[0]) for a, b in zip(mine, theirs))
    print(f'h = {h:g} s: {len(mine)} mode changes, worst time difference {worst * 1e3:.3f} ms')
    assert worst <= tol
    # the recorded mode columns agree with the reference's at every record instant but those
    # within the location tolerance of a change
    near = np.zeros(len(res.t), bool)
    for t, *_ in theirs:
        near |= np.abs(res.t - t) <= tol + 1e-3
    assert np.array_equal(res.clutch_modes[~near], reference.modes[~near])


def test_j2_j3_j4_end_locked_together_and_j1_free(runs):
    for res in runs.values():
        w = res.velocities[-1]
        assert abs(w[1] - w[2]) <= 1e-6 and abs(w[2] - w[3]) <= 1e-6
        assert list(res.clutch_modes[-1]) == [FREE, STUCK, STUCK]


def test_energy_balance_closes_and_every_clutch_only_dissipates(runs):
    for h, res in runs.items():
        eng = res.engine
        x0, x1 = np.array(res.run.initial_state), eng.z
        change = eng.kinetic_energy(x1) - eng.kinetic_energy(x0)
        heat = eng.clutch_heat
        assert np.all(heat > 0)
        work = eng.engine_work
        residual = work - change - heat.sum()
        print(f'h = {h:g}: work in {work:.6f} J, kinetic change {change:.6f} J, heat {heat} J, '
              f'residual {residual:.1e} J')
        assert abs(residual) <= 1e-6 * max(abs(work), heat.sum())


def test_matrices_of_every_mode_combination_are_taken_once_before_the_run(runs):
    eng = runs[1e-3].engine
    assert eng.exponentials == 2 ** 3     # 27 mode states, 8 distinct matrices (stuck or not)
    before = eng.exponentials
    eng.reset(np.array(cc.run().initial_state), 0.0, np.ones(3))
    eng.run(np.zeros(100), 1, np.ones((3, 100)))
    assert eng.exponentials == before


def test_the_example_writes_the_csv_of_the_contract(tmp_path):
    out = tmp_path / 'cc.csv'
    subprocess.run([sys.executable, str(ROOT / 'examples' / 'coupled_clutches.py'), '--out', str(out)], check=True)
    lines = out.read_text().splitlines()
    assert lines[0] == 'time,J1_w,J2_w,J3_w,J4_w,clutch1_mode,clutch2_mode,clutch3_mode'
    rows = np.array([[float(v) for v in line.split(',')] for line in lines[1:]])
    assert rows.shape == (1501, 8)
    assert np.allclose(rows[:, 0], np.arange(1501) * 1e-3, atol=1e-12)
    assert set(np.unique(rows[:, 5:])) <= {-1.0, 0.0, 1.0, 2.0}
    bad = subprocess.run([sys.executable, str(ROOT / 'examples' / 'coupled_clutches.py'), '--step', '0.0003',
                          '--out', str(out)], capture_output=True, text=True)
    assert bad.returncode == 2 and 'divides 1 ms' in bad.stderr


# -- the dead zone is one kind among others ------------------------------------------------

def test_the_hil_plants_backlash_steps_on_the_same_engine_bit_for_bit():
    m = td.DrivetrainModel(td.Params(backlash=0.05, engine_lag=0.02), 'series')
    t = np.arange(20000) * 1e-3
    cmd = np.where((t > 5) & (t < 8), 825.0, np.where(t > 12, -200.0, 150.0))
    plant = Plant(m, 1e-3)
    z0 = plant.equilibrium(150.0)
    plant.reset(z0, 150.0)
    a = plant.run(cmd, 10)
    eng = HybridEngine(m, 1e-3)
    eng.reset(z0, 150.0)
    b = eng.run(cmd, 10)
    assert plant.contact_changes == len(eng.events) >= 4
    assert np.array_equal(a.states, b.states)     # one machine, the same kernel: to the bit


def _two_plays(v):
    k = 2.0e4
    els = [td.DeadZone('play_a', (('a', -1.0), ('b', 1.0)), k, 0.0, play=0.02),
           td.DeadZone('play_b', (('b', -1.0), ('c', 1.0)), k, 0.0, play=0.04)]
    return Layout([0.5, 0.2, 1.0], els, Resistance(0.0, 0.0, 0.0, 1.0, 1.0, 1.0), [1.0, 1.0, 1.0], 1.0)


TWO_PLAYS = Variant('two_plays', ('a', 'b', 'c'), _two_plays, rolls=True, engine='a', wheel='c')


def test_two_dead_zones_are_both_honoured_and_the_energy_is_conserved_through_every_contact():
    # no damping, no torque: the energy (½q'ᵀMq' + the springs with their plays cut out) is constant,
    # but for the overshoot of each located contact change, ½k·(v·h/2^L)² (~1e-7 J here at L = 10)
    run = td.Run(model=TWO_PLAYS, step=1e-3, rate=1000.0, duration=5.0, manoeuvre=td.manoeuvres.step(0.0, 0.0, 0.0),
                 initial_state=(0.0, 0.0, 0.0, 3.0, 0.0, 0.0))
    res = td.simulate(run)
    assert {e.element for e in res.engine.events} == {'play_a', 'play_b'} and len(res.engine.events) >= 20
    drift = {}
    for levels in (10, 14):
        eng = HybridEngine(res.model, 1e-3, levels=levels)
        eng.reset(np.array(run.initial_state), 0.0)
        b = eng.run(np.zeros(5000), 1)
        e = eng.kinetic_energy(b.states) + eng.potential_energy(b.states)
        drift[levels] = np.ptp(e) / e[0]
    print(f'relative energy drift over {len(res.engine.events)} contact changes: {drift}')
    assert drift[10] <= 1e-5 and drift[14] <= drift[10] / 50     # the location's overshoot, squared


# -- bad input --------------------------------------------------------------------------------

def test_a_clutch_of_bad_values_is_refused_naming_it():
    with pytest.raises(ModelError, match="'c1': capacity = -1"):
        td.friction_clutch('c1', {'a': -1.0, 'b': 1.0}, capacity=-1.0)
    with pytest.raises(ModelError, match='peak = 0.9'):
        td.friction_clutch('c1', {'a': -1.0, 'b': 1.0}, capacity=1.0, peak=0.9)
    with pytest.raises(ModelError, match='equal'):
        td.FrictionClutch('c1', (('a', -1.0),), 1.0, 1.0, (0.0, 1.0), (1.0,))
    with pytest.raises(ModelError, match='strictly increasing'):
        td.friction_clutch('c1', {'a': -1.0}, 1.0, table=((0.0, 2.0, 1.0), (1.0, 0.9, 0.8)))


def test_bad_runs_of_a_clutch_model_are_refused_in_one_line():
    with pytest.raises(td.ParameterError, match="'clutch9', which no element of the model reads"):
        td.simulate(cc.run().replace(inputs={'clutch9': td.manoeuvres.step(0.0, 1.0, 1.0)}))
    with pytest.raises(td.ParameterError, match="initial_state has 3 values; expected 8"):
        td.simulate(cc.run().replace(initial_state=(0.0, 0.0, 1.0)))
    with pytest.raises(td.ParameterError, match="integrator = 'rk4'.*run 'exact'"):
        td.simulate(cc.run().replace(integrator='rk4'))
    eng = HybridEngine(td.DrivetrainModel(td.Params(), cc.COUPLED_CLUTCHES), 1e-3)
    eng.reset(np.array(cc.run().initial_state), 0.0)
    with pytest.raises(HybridError, match='non-finite'):
        eng.run(np.zeros(10), 1, np.full((3, 10), np.nan))


def test_linear_runners_refuse_a_clutch_in_one_line():
    from truck_drivetrain import sensitivity as sens
    run = td.Run(model=cc.COUPLED_CLUTCHES, duration=1.0)
    with pytest.raises(td.TruckDrivetrainError) as exc:
        sens.sensitivity('c_s', [1.43e4], run=run)
    assert 'friction clutches (clutch1, clutch2, clutch3)' in str(exc.value) and '\n' not in str(exc.value)
    with pytest.raises(td.TruckDrivetrainError, match='a sweep of the .coupled_clutches. model is not implemented'):
        td.run_sweep({'c_s': np.array([1.0e4, 2.0e4])}, run=run, progress=False)
    with pytest.raises(td.TruckDrivetrainError) as exc:
        td.Integrator(td.DrivetrainModel(td.Params(), cc.COUPLED_CLUTCHES), 'exact', 1e-3)
    assert 'clutch' in str(exc.value)


def test_modes_are_those_with_every_clutch_locked_and_say_so():
    # a flywheel and a wheel on a spring, a clutch between the flywheel and a third inertia: locked,
    # the clutch adds that inertia to the flywheel (a two-mass oscillator with J1 + J3)
    def build(v):
        return Layout([1.0, 2.0, 0.5], [td.spring('shaft', {'a': -1.0, 'b': 1.0}, 100.0),
                                         td.friction_clutch('c', {'a': -1.0, 'c': 1.0}, capacity=5.0)],
                      Resistance(0.0, 0.0, 0.0, 1.0, 1.0, 1.0), [1.0, 1.0, 1.0], 1.0)
    var = Variant('locked', ('a', 'b', 'c'), build, rolls=True, engine='a', wheel='b')
    m = td.DrivetrainModel(td.Params(), var)
    osc = [md for md in m.modes() if md.kind == 'oscillatory']
    J1, J2 = 1.0 + 0.5, 2.0
    assert len(osc) == 1
    assert osc[0].frequency_hz == pytest.approx(np.sqrt(100.0 * (1 / J1 + 1 / J2)) / (2 * np.pi), rel=1e-9)
    assert osc[0].shape[0] == pytest.approx(osc[0].shape[2], abs=1e-12)   # the locked pair turns as one
    from truck_drivetrain.commands.modes import contact_state
    assert "every friction clutch locked ('c')" in contact_state(m)


# -- every mode combination a shift can reach, discretised before the run ---------------------

AMT12 = ROOT / 'config' / 'amt12.yaml'


SHIFTS = ([(g, 0.0) for g in range(2, 13)] + [(g, 0.0) for g in range(11, 0, -1)]
          + [(g, 1.0) for g in range(2, 13)] + [(g, 1.0) for g in range(11, 0, -1)]
          + [(0, 0.0), (5, 0.0), (0, 0.0), (12, 0.0), (0, 0.0), (1, 0.0), (7, 0.0), (2, 0.0), (9, 0.0)])


def _every_shift(eng, z0, grade):
    """Drive ``eng`` through every shift the AMT can ask; returns the gears engaged in turn.

    SHIFTS: up 1 -> 12 and down 12 -> 1 with the clutch open, again with it
    closed (at zero torque), 1 -> neutral -> 5 -> neutral -> 12 -> neutral -> 1,
    skips; then a request changed while the shift it started is under way.
    Each shift: torque off (the clutch opened or not), the gear requested
    and awaited (0.1 s at a time, 10 s at most), the clutch closed, +300 then
    -300 N·m (the clutch stuck under load).
    """
    eng.reset(z0, 0.0, [1.0, 1.0])
    engaged = []

    def hold(seconds, torque, clutch, gear):
        n = int(round(seconds / eng.h))
        eng.run(np.full(n, torque), 10, np.array([[clutch], [float(gear)]]), grade=grade)

    def shift(g, clutch):
        hold(0.3, 0.0, clutch, eng.requested)
        for _ in range(100):
            hold(0.1, 0.0, clutch, g)
            if eng.engaged_gear == g or (g == 0 and eng.st_mesh[1] < 0):
                break
        engaged.append(eng.engaged_gear)
        hold(0.3, 0.0, clutch if g == 0 else 1.0, g)
    for g, clutch in SHIFTS:
        shift(g, clutch)
        if g:
            hold(0.5, 300.0, 1.0, g)
            hold(0.5, -300.0, 1.0, g)
    hold(0.3, 0.0, 0.0, 9)
    hold(0.05, 0.0, 0.0, 4)          # 4 asked, 6 asked 50 ms later
    shift(6, 0.0)
    return engaged


def test_prebuild_holds_every_mode_combination_so_every_shift_takes_no_matrix_exponential():
    p = td.load_params(AMT12)
    m = td.DrivetrainModel(p, 'series')
    grade = -np.arctan(p.f)              # downhill as much as rolls: the truck coasts at its speed
    z0 = m.equilibrium(0.0, 6.0)
    asked = [g for g, _ in SHIFTS] + [6]

    cold = HybridEngine(m, 1e-3)
    assert cold.exponentials == 1                   # the start's combination
    assert _every_shift(cold, z0, grade) == asked   # every shift asked is made
    met = set(cold._lru)
    assert cold.exponentials == len(met) > 40       # each combination met discretised in the step that met it

    eng = HybridEngine(m, 1e-3)
    keys = eng.reachable_keys()
    # 3 x 4 x 3 stage states (each engaged in one of its ratios or free) x the clutch stuck or not x
    # no synchroniser stuck or one of the 7
    assert len(keys) == len(set(keys)) == 36 * 2 * 8
    assert met <= set(keys)
    done = eng.prebuild(grow=True)
    assert (done.reachable, done.held, done.built, eng.slots) == (576, 576, 575, 576)   # key 0 came with the engine
    assert eng.exponentials == 576 and '576 of the 576' in str(done)
    assert _every_shift(eng, z0, grade) == asked
    assert eng.exponentials == 576       # the whole drive met only combinations built before it
    assert eng.prebuild(grow=True).built == 0 and eng.exponentials == 576


def test_prebuild_without_growing_fills_the_cache_and_says_what_is_left():
    m = td.DrivetrainModel(td.load_params(AMT12), 'series')
    eng = HybridEngine(m, 1e-3, cache_slots=100)
    done = eng.prebuild()
    assert (done.held, done.slots, eng.slots, eng.exponentials) == (100, 100, 100, 100)
    assert '476 left to their first use' in str(done)
    held = [k for k in eng.reachable_keys() if eng.slot_of[k] >= 0]
    assert held == eng.reachable_keys()[:100]    # the likeliest first: no synchroniser stuck
    eng.grow_cache(200)                          # a cache grown keeps what it holds, where it holds it
    assert eng.slots == 200 and [k for k in eng.reachable_keys() if eng.slot_of[k] >= 0] == held
    small = HybridEngine(td.DrivetrainModel(td.Params(backlash=0.05), 'series'), 1e-3)
    assert small.reachable_keys() == [0, 1] and small.prebuild(grow=True).built == 0   # all built at construction
