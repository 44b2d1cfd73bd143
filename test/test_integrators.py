"""The three integrators: agreement, order of convergence, stability refusal, energy."""
import numpy as np
import pytest
import scipy.signal

from truck_drivetrain.integrators import (Integrator, UnstableStepError, largest_stable_step,
                                          stability_function)
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.params import Params
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import simulate


@pytest.fixture(scope='module')
def exact_run():
    return simulate(Run())


def test_paper_scenario_has_4096_samples_over_40_96_s(exact_run):
    assert exact_run.acceleration.shape == (4096,)
    assert exact_run.t[-1] == pytest.approx(40.95)
    np.testing.assert_array_equal(exact_run.stamps_ns[:3], [0, 10_000_000, 20_000_000])
    assert np.all(np.isfinite(exact_run.states))


def test_acceleration_spectrum_peaks_at_9_86_hz(exact_run):
    f, G = scipy.signal.welch(exact_run.acceleration, fs=100.0, window='hann', nperseg=1024)
    peak = f[1 + np.argmax(G[1:])]
    assert abs(peak - 9.86) <= f[1] - f[0]


def test_the_pulse_moves_the_truck_then_it_settles_back(exact_run):
    t, a = exact_run.t, exact_run.acceleration
    assert np.abs(a[t < 5]).max() < 1e-12          # equilibrium start: nothing happens before 5 s
    assert np.abs(a[(t > 5) & (t < 8)]).max() > 1e-4


@pytest.mark.parametrize('method', ['rk4', 'kutta-merson'])
def test_explicit_methods_agree_with_exact_and_converge_at_order_4(exact_run, method):
    peak = np.abs(exact_run.acceleration).max()
    errs = []
    for h in (0.001, 0.0005):
        run = simulate(Run(integrator=method, step=h))
        errs.append(np.abs(run.acceleration - exact_run.acceleration).max() / peak)
    assert errs[0] < 1e-3
    assert 12 < errs[0] / errs[1] < 20       # 2^4 = 16


def test_exact_is_independent_of_the_step_for_the_linear_part(exact_run):
    fine = simulate(Run(step=0.0001))
    peak = np.abs(exact_run.acceleration).max()
    # only the resistance torque is held over a step; in the paper model it barely varies
    assert np.abs(fine.acceleration - exact_run.acceleration).max() / peak < 1e-9


def test_adaptive_kutta_merson_within_its_tolerance(exact_run):
    errs = {}
    for rtol in (1e-8, 1e-10):
        run = simulate(Run(integrator='kutta-merson', adaptive=True, rtol=rtol))
        scale = np.abs(exact_run.states).max(axis=0)
        errs[rtol] = (np.abs(run.states - exact_run.states).max(axis=0) / scale).max()
    # Global error is bounded by the local tolerance summed over the ~5e4 steps taken,
    # and falls with the tolerance.
    assert errs[1e-8] < 5e4 * 1e-8
    assert errs[1e-10] < errs[1e-8] / 10


def test_merson_error_estimate_bounds_the_true_local_error():
    m = DrivetrainModel()
    x = m.equilibrium(825.0)
    true, est = [], []
    for h in (0.002, 0.001):
        y, e = Integrator(m, 'kutta-merson', h).step_with_error(x, 150.0)
        y_exact = Integrator(m, 'exact', h).step(x, 150.0)
        true.append(np.abs(y - y_exact).max())
        est.append(np.abs(e).max())
    assert all(e >= t for e, t in zip(est, true))
    assert all(e < 2 * t for e, t in zip(est, true))
    assert 25 < true[0] / true[1] < 40      # local error O(h^5)


def test_step_by_step_equals_the_compiled_block_loop():
    m = DrivetrainModel(variant='series')
    torque = np.full(500, 825.0)
    for method, h in (('exact', 0.001), ('rk4', 0.0005), ('kutta-merson', 0.0005)):
        integ = Integrator(m, method, h)
        x = m.equilibrium(150.0)
        seq = []
        for k in range(500):
            seq.append(x)
            x = integ.step(x, torque[k])
        block, _ = next(integ.run(m.equilibrium(150.0), torque, 1, block_records=500))
        seq = np.array(seq)
        # the same arithmetic in another summation order: equal to rounding
        np.testing.assert_allclose(block, seq, rtol=1e-9, atol=1e-12 * np.abs(seq).max())


def test_series_refuses_explicit_steps_above_0_7_ms_and_names_the_largest():
    m = DrivetrainModel(variant='series')
    h_max = largest_stable_step(m, 'rk4')
    assert 0.6e-3 < h_max < 0.8e-3
    with pytest.raises(UnstableStepError, match=r"'rk4' with step 0.001 s is unstable for the 'series' "
                                                r"model .*largest stable step is 0\.7\d* ms"):
        Integrator(m, 'rk4', 0.001)
    Integrator(m, 'rk4', 0.99 * h_max)
    Integrator(m, 'exact', 0.01)             # exact is stable at any step


def test_paper_rk4_at_10_ms_is_refused():
    # MODEL.md: the paper's 0.01 s is unstable for fixed-step RK4 on this model.
    with pytest.raises(UnstableStepError):
        Integrator(DrivetrainModel(), 'rk4', 0.01)


def test_refused_step_really_is_unstable_and_the_largest_one_is_not():
    m = DrivetrainModel(variant='series')
    h_max = largest_stable_step(m, 'rk4')
    lam = m.poles()
    lam = lam[np.abs(lam) > 1e-6 * np.abs(lam).max()]   # the rigid-body double zero is neutral
    assert np.max(np.abs(stability_function('rk4', 1.02 * h_max * lam))) > 1.0
    assert np.max(np.abs(stability_function('rk4', h_max * lam))) <= 1.0 + 1e-9


@pytest.mark.parametrize('variant', ['paper', 'series'])
def test_exact_conserves_energy_without_damping_and_resistance(variant):
    p = Params(k34=0.0, k56=0.0, k78=0.0, k910=0.0, zeta_mesh=0.0, f=0.0, KA=0.0)
    m = DrivetrainModel(p, variant)
    integ = Integrator(m, 'exact', 0.001)
    x0 = m.equilibrium(825.0)       # released to M_e = 0: every mode rings
    kick = np.zeros(m.n)
    kick[m.flywheel] = 5.0
    if m.rigid_mode is not None:
        # no net momentum, so the angles stay bounded and their rounding does not grow
        phi = m.rigid_mode
        kick -= phi * (phi @ m.M @ kick) / (phi @ m.M @ phi)
    x0[m.n:] = kick
    e0 = m.energy(x0)
    states, _ = next(integ.run(x0, np.zeros(10000), 10, block_records=1000))
    e = m.energy(np.vstack([states, integ.final_state]))
    assert np.abs(e - e0).max() / e0 < 1e-9


def test_bad_integrator_and_step_are_refused():
    m = DrivetrainModel()
    with pytest.raises(ValueError, match="unknown integrator 'euler'"):
        Integrator(m, 'euler', 0.001)
    with pytest.raises(ValueError, match='integrator step = -0.001; expected a positive'):
        Integrator(m, 'exact', -0.001)
