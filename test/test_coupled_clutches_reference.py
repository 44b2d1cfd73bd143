"""The CoupledClutches reference (coupled_clutches_reference.py) against Modelica's own result.

The Modelica result is the FMI Cross-Check's SystemModeler 5.0 run,
test/data/coupled_clutches/CoupledClutches_ref.csv. Its README says where it comes from and
what its duplicated rows mean. The reference here is written independently (solve_ivp
between located events, PartialFriction's state machine). These tests check it against
the data, its own physics and its bookkeeping, so that it can serve as the yardstick for
the package's friction-clutch engine.
"""
import csv
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from coupled_clutches_reference import (BACKWARD, CGEO, FORWARD, FREE, MU, PEAK,
                                        PHASE_MSL3, PHASE_MSL4, STUCK, J, W0, drive_torque,
                                        dynamics, normal_forces, solve)

DATA = Path(__file__).resolve().parent / 'data' / 'coupled_clutches' / 'CoupledClutches_ref.csv'
T_END = 1.5
GRID = 1e-3

#: What happens, as Modelica's speeds show it: (clutch, old mode, new mode), in order.
EXPECTED_CHANGES = [
    (2, FREE, BACKWARD),     # 0.4 s: clutch 2's step, J3 at rest below J2
    (2, BACKWARD, STUCK),    # J3 catches up with J2
    (1, BACKWARD, STUCK),    # J1 comes down to J2 = J3: all three locked
    (1, STUCK, BACKWARD),    # the drive tears J1 away again (holding torque at -peak·μ·fn)
    (3, FREE, BACKWARD),     # 0.9 s: clutch 3's step, J4 at rest
    (1, BACKWARD, STUCK),
    (1, STUCK, BACKWARD),
    (3, BACKWARD, STUCK),    # J4 catches up: J2, J3, J4 locked for good
    (1, BACKWARD, FREE),     # fn_1 = 20·sin(0.4πt + 1.57) reaches 0 at 1.250634 s
]


@pytest.fixture(scope='module')
def csv_rows():
    with open(DATA, newline='') as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], float)


@pytest.fixture(scope='module')
def ref(csv_rows):
    return csv_rows[1]


@pytest.fixture(scope='module')
def ours():
    return solve()


def grid_rows(ref):
    """One row per 1 ms grid time (the first, where an event repeats it)."""
    k = np.round(ref[:, 0] / GRID)
    on_grid = np.abs(ref[:, 0] - k * GRID) < 1e-12
    _, first = np.unique(k[on_grid], return_index=True)
    return ref[on_grid][first]


def event_times(ref):
    """The instants Modelica wrote twice: its events."""
    t = ref[:, 0]
    return np.unique(t[1:][np.diff(t) == 0])


# ----------------------------------------------------------------------------- the data
def test_the_modelica_csv_parses_with_its_header_rows_and_event_pairs(csv_rows):
    header, ref = csv_rows
    assert header == ['Time', 'J1_w', 'J2_w', 'J3_w', 'J4_w']
    assert ref.shape == (1614, 5) and np.all(np.isfinite(ref))
    g = np.genfromtxt(DATA, delimiter=',', names=True)
    assert g.dtype.names == ('Time', 'J1_w', 'J2_w', 'J3_w', 'J4_w') and g.shape == (1614,)
    assert np.array_equal(np.column_stack([g[n] for n in g.dtype.names]), ref)
    t = ref[:, 0]
    assert t[0] == 0.0 and t[-1] == T_END and np.all(np.diff(t) >= 0)
    assert len(grid_rows(ref)) == 1501
    repeated = np.flatnonzero(np.diff(t) == 0)
    assert len(repeated) == 59 and len(event_times(ref)) == 57
    # an event's two rows (before and after) agree: the speeds are continuous
    assert all(np.array_equal(ref[i], ref[i + 1]) for i in repeated)


def test_the_data_are_of_the_msl3_model_phase_157_not_pi_over_2(ref):
    # Until 0.4 s only clutch 1 acts on J2 (sliding, J1 faster): J2' = μ·fn_1 = 10·f_1(t).
    first = ref[ref[:, 0] <= 0.4]
    t, w2 = first[:, 0], first[:, 2]

    def exact(phase):
        return 10 / (0.4 * np.pi) * (np.cos(phase) - np.cos(0.4 * np.pi * t + phase))

    dev_157 = np.max(np.abs(w2 - exact(PHASE_MSL3)))
    dev_half_pi = np.max(np.abs(w2 - exact(PHASE_MSL4)))   # = 10·sin(0.4πt)/(0.4π)
    print(f'J2 first phase: max deviation {dev_157:.2e} rad/s from phase 1.57, '
          f'{dev_half_pi:.2e} from pi/2 (10 sin(0.4 pi t)/(0.4 pi))')
    assert dev_157 < 1e-7
    assert dev_half_pi > 5e-4


# ------------------------------------------------------------------- the reference itself
def test_holding_torques_equal_the_coupled_kkt_solution_in_every_mode_combination():
    # The closed form of dynamics() against numpy's solve of J·a = f + B·λ, Bᵀ·a = 0, where B
    # has one column (e_k − e_k+1) per stuck clutch, for every combination of the 4^3 modes.
    rng = np.random.default_rng(7)
    for modes in itertools.product((FREE, STUCK, FORWARD, BACKWARD), repeat=3):
        t = float(rng.uniform(0.9, 1.2))          # every fn > 0
        w = rng.normal(size=4)
        fn = normal_forces(t, PHASE_MSL3)
        f = np.zeros(4)
        f[0] = drive_torque(t)
        for k, m in enumerate(modes):
            if m in (FORWARD, BACKWARD):
                f[k] += m * MU * CGEO * fn[k]
                f[k + 1] -= m * MU * CGEO * fn[k]
        stuck = [k for k, m in enumerate(modes) if m == STUCK]
        B = np.zeros((4, len(stuck)))
        for j, k in enumerate(stuck):
            B[k, j], B[k + 1, j] = 1.0, -1.0
        kkt = np.block([[np.diag(J), -B], [B.T, np.zeros((len(stuck), len(stuck)))]])
        x = np.linalg.solve(kkt, np.concatenate([f, np.zeros(len(stuck))]))
        a, T = dynamics(t, w, modes, PHASE_MSL3)
        np.testing.assert_allclose(a, x[:4], rtol=0, atol=1e-12, err_msg=str(modes))
        np.testing.assert_allclose(T[stuck], x[4:], rtol=0, atol=1e-12, err_msg=str(modes))
        for k, m in enumerate(modes):
            if m == FREE:
                assert T[k] == 0.0


def test_a_clutch_reaching_zero_sticks_where_sliding_on_would_be_consistent_too():
    # With peak > 1 a clutch can reach w_rel = 0 with a holding torque |λ| between the
    # kinetic τ0 and peak·τ0. Sliding on and sticking are then both consistent, and
    # PartialFriction sticks. This run never reaches that band, so it is set up here:
    # clutch 1 comes down to zero while J2 = J3 = J4 are locked. Stuck, all four move as one,
    # and λ1 = J1·τ/4 − τ.
    from coupled_clutches_reference import _resolve
    t = 1.2 - 0.003
    tau = drive_torque(t)
    tau0 = MU * CGEO * normal_forces(t, PHASE_MSL3)[0]
    assert tau0 < abs(-0.75 * tau) <= PEAK * tau0          # the set-up is in the band
    w = np.array([2.0, 2.0, 2.0, 2.0])
    modes = [BACKWARD, STUCK, STUCK]
    # sliding on (forward) from zero would accelerate apart: consistent as well
    a, _ = dynamics(t, w, [FORWARD, STUCK, STUCK], PHASE_MSL3)
    assert a[1] - a[0] > 0
    assert _resolve(t, w, modes, {0: (STUCK, FORWARD)}, PHASE_MSL3) == [STUCK, STUCK, STUCK]
    # past peak·τ0 it slides on
    t_out = 1.2 - 0.0035
    assert abs(0.75 * drive_torque(t_out)) > PEAK * MU * CGEO * normal_forces(t_out, PHASE_MSL3)[0]
    assert _resolve(t_out, w, modes, {0: (STUCK, FORWARD)}, PHASE_MSL3) == [FORWARD, STUCK, STUCK]


def test_a_clutch_engaging_at_zero_slip_is_decided_by_its_holding_torque():
    # If J3 had J2's speed when clutch 2's step comes at 0.4 s, the clutch engages at
    # w_rel = 0 exactly. It holds with λ2 = −μ·fn_1/2 (J2 and J3 share clutch 1's drag),
    # which is well inside peak·μ·fn_2 = 11 N·m: stuck.
    from coupled_clutches_reference import _resolve
    w = np.array([6.0, 3.8, 3.8, 0.0])
    modes = _resolve(0.4, w, [BACKWARD, FREE, FREE], {}, PHASE_MSL3)
    assert modes == [BACKWARD, STUCK, FREE]
    _, T = dynamics(0.4, w, modes, PHASE_MSL3)
    assert T[1] == pytest.approx(-0.5 * MU * CGEO * normal_forces(0.4, PHASE_MSL3)[0], rel=1e-12)
    # with any slip it slides, the way w_rel says
    assert _resolve(0.4, w + [0, 0, 1e-6, 0], [BACKWARD, FREE, FREE], {}, PHASE_MSL3)[1] == FORWARD


def test_the_mode_changes_are_the_examples_story(ours):
    print('mode changes:')
    for e in ours.events:
        print(f'  t = {e.time:.12f} s  clutch {e.clutch}: {e.old:+d} -> {e.new:+d}')
    assert [(e.clutch, e.old, e.new) for e in ours.events] == EXPECTED_CHANGES
    assert [e.time for e in ours.events] == sorted(e.time for e in ours.events)
    assert ours.events[0].time == 0.4 and ours.events[4].time == 0.9
    # the release is where fn_1 = 0: 0.4π·t + 1.57 = π
    assert ours.events[-1].time == pytest.approx((math.pi - PHASE_MSL3) / (0.4 * math.pi), abs=1e-12)


def test_modes_on_the_grid_agree_with_the_speeds_and_normal_forces(ours):
    assert ours.t.shape == (1501,) and ours.t[0] == 0.0 and ours.t[-1] == T_END
    np.testing.assert_allclose(np.diff(ours.t), GRID, rtol=0, atol=1e-12)
    assert tuple(ours.modes[0]) == (BACKWARD, FREE, FREE)
    w_rel = ours.w[:, 1:] - ours.w[:, :-1]
    fn = np.array([normal_forces(t, ours.phase) for t in ours.t])
    for k in range(3):
        m = ours.modes[:, k]
        assert np.all(w_rel[m == STUCK, k] == 0.0)
        sliding = (m == FORWARD) | (m == BACKWARD)
        assert np.all(np.sign(w_rel[sliding, k]) == m[sliding])
        assert np.all((fn[:, k] <= 0) == (m == FREE))


def test_the_solution_converges_and_does_not_depend_on_the_method(ours):
    tight = solve(rtol=1e-12, atol=1e-14)
    multistep = solve(method='LSODA')    # Adams/BDF instead of a Runge-Kutta pair
    for other in (tight, multistep):
        assert [(e.clutch, e.old, e.new) for e in other.events] == EXPECTED_CHANGES
        dw = np.max(np.abs(other.w - ours.w))
        dt = max(abs(a.time - b.time) for a, b in zip(other.events, ours.events))
        print(f'against {other.n_rhs} calls: speeds {dw:.1e} rad/s, events {dt:.1e} s')
        assert dw < 1e-8 and dt < 1e-9


def test_bad_input_gets_a_clear_error():
    for kwargs in ({'t_end': 0.0}, {'t_end': -1.0}, {'rtol': 0.0}, {'atol': float('nan')},
                   {'dt': 0.0}, {'t_end': 'long'}):
        name = next(iter(kwargs))
        with pytest.raises(ValueError, match=name):
            solve(**kwargs)
    with pytest.raises(ValueError, match='phase'):
        solve(phase=float('inf'))


# ------------------------------------------------------------------ against Modelica's result
def test_speeds_match_modelica_on_its_1ms_grid(ours, ref):
    rows = grid_rows(ref)
    w = ours.speeds(rows[:, 0])
    err = np.abs(w - rows[:, 1:])
    i, j = np.unravel_index(np.argmax(err), err.shape)
    print(f'largest error against Modelica: {err.max():.2e} rad/s (J{j + 1} at t = {rows[i, 0]} s); '
          f'per inertia {", ".join(f"{e:.1e}" for e in err.max(axis=0))}')
    assert err.max() < 1e-3


def test_every_mode_change_is_a_modelica_event_and_every_modelica_event_is_explained(ours, ref):
    """Each mode change has a Modelica event within 1e-4 s. Each Modelica event is one of
    ours, the start or end of the run, or a zero crossing of PartialFriction's conditions.

    Those conditions are sa > tau0_max, sa > tau0, sa < -tau0 and sa < -tau0_max, and
    Modelica monitors them in every mode. Its path parameter sa is the holding torque when
    stuck and a_rel when free. When sliding it is a_rel + tau0_max (forward) or
    a_rel - tau0_max (backward).
    """
    csv_events = event_times(ref)
    ours_t = np.array([e.time for e in ours.events])
    worst = 0.0
    for e in ours.events:
        d = np.min(np.abs(csv_events - e.time))
        worst = max(worst, d)
        assert d < 1e-4, f'no Modelica event within 1e-4 s of {e}'
    print(f'mode changes: largest distance to the Modelica event {worst:.1e} s')

    def sa_minus_thresholds(t):
        a, T = ours.dynamics_at(t)
        modes = ours.modes_at(t)
        tau0 = MU * CGEO * normal_forces(t, ours.phase)
        tau0_max = PEAK * tau0
        out = {}
        for k, m in enumerate(modes):
            a_rel = a[k + 1] - a[k]
            sa = {STUCK: T[k], FREE: a_rel, FORWARD: a_rel + tau0_max[k],
                  BACKWARD: a_rel - tau0_max[k]}[m]
            for name, c in (('tau0_max', tau0_max[k]), ('tau0', tau0[k]),
                            ('-tau0', -tau0[k]), ('-tau0_max', -tau0_max[k])):
                out[(k + 1, name)] = sa - c
        return out

    kinds = {'mode change': [], 'start or end': [], 'sa crossing': []}
    for te in csv_events:
        if np.min(np.abs(ours_t - te)) < 1e-4:
            kinds['mode change'].append(te)
        elif te < 1e-9 or te == T_END:
            kinds['start or end'].append(te)
        else:
            before, after = sa_minus_thresholds(te - 1e-5), sa_minus_thresholds(te + 1e-5)
            crossed = [key for key in before if before[key] * after[key] < 0]
            assert crossed, f'the Modelica event at {te!r} s is not explained'
            kinds['sa crossing'].append(te)
    for kind, times in kinds.items():
        print(f'{kind}: {len(times)}: {", ".join(f"{t:.6f}" for t in times)}')
    # our 9 changes, three of them (0.4 s and both break-aways) with a second event iteration
    # of the tool's 1e-11..4e-10 s later; the start's is at 1e-11 s
    assert len(kinds['mode change']) == 12
    assert len(kinds['start or end']) == 2
    assert len(kinds['sa crossing']) == 43


def test_j2_j3_j4_end_locked_together_as_in_modelica(ours, ref):
    end = ours.w[-1]
    assert np.ptp(end[1:]) <= 1e-9
    assert tuple(ours.modes[-1]) == (FREE, STUCK, STUCK)
    np.testing.assert_allclose(end, ref[-1, 1:], rtol=0, atol=1e-3)
    assert np.ptp(ref[-1, 2:]) <= 1e-9


# ----------------------------------------------------------------------------- energy
def test_the_energy_balance_closes_with_every_dissipation_non_negative(ours):
    ke = ours.kinetic_energy
    assert ke[0] == 0.5 * np.sum(J * W0 ** 2)
    residual = ours.input_work - (ke - ke[0]) - ours.dissipated.sum(axis=1) - ours.projection_loss
    scale = np.max(np.abs(ours.input_work))
    print(f'input work {ours.input_work[-1]:.9f} J, ΔKE {ke[-1] - ke[0]:.9f} J, dissipated '
          f'{", ".join(f"{d:.9f}" for d in ours.dissipated[-1])} J, projection loss '
          f'{ours.projection_loss:.1e} J; largest residual {np.max(np.abs(residual)):.1e} J '
          f'of max |input work| {scale:.3f} J')
    assert np.max(np.abs(residual)) <= 1e-8 * scale
    assert 0.0 <= ours.projection_loss < 1e-15
    assert np.all(ours.dissipated[-1] > 0)
    assert np.all(np.diff(ours.dissipated, axis=0) >= -1e-15)   # ∫T·w_rel dt never decreases
    # each clutch dissipates only while it slides, and its engagement starts it
    assert np.all(ours.dissipated[ours.t <= 0.4, 1:] == 0.0)
    assert np.all(ours.dissipated[ours.t <= 0.9, 2] == 0.0)
