"""The start state of a driveline with a friction clutch: the closed clutch carries the engine torque.

A clutch has no stiffness, so the plain least-squares equilibrium left the
flywheel and the disc apart and the clutch spring nearly unloaded (in 7th on
amt12, -0.0028 rad of twist instead of -0.0102): a run "from equilibrium"
started with a transient of 25 % of its acceleration. Checked here against
the physics (the spring carries the engine torque less what accelerates
the flywheel and the disc) and against a run of the locked linear model.
"""
import numpy as np
import pytest

import truck_drivetrain as td
from truck_drivetrain.manoeuvres import from_knots
from truck_drivetrain.model import locked
from truck_drivetrain.model.variants import get
from pathlib import Path

AMT12 = Path(__file__).resolve().parent.parent / 'config' / 'amt12.yaml'
M_E = 825.0


@pytest.fixture(scope='module')
def amt12():
    return td.load_params(AMT12)


@pytest.mark.parametrize('gear', [1, 7, 12])
def test_the_clutch_spring_carries_the_engine_torque_less_the_engine_sides_acceleration(amt12, gear):
    p = amt12.replace(gear=gear)
    m = td.DrivetrainModel(p, 'series')
    x0 = m.equilibrium(M_E)
    s = m.system
    n, j = m.n, {name: k for k, name in enumerate(s.joints)}
    phi = np.real(s.rigid_mode[0])
    load = np.real(s.F[0]) @ np.array([M_E, s.resistance.torque(np.array([0.0]))[0]])
    alpha = phi @ load / (phi @ np.real(s.M[0]) @ phi)          # the rigid acceleration, along phi
    fly = alpha * phi[j['flywheel']]                              # rad/s² of the flywheel and the disc
    assert x0[j['flywheel']] == pytest.approx(x0[j['clutch_disc']], abs=1e-15)   # stuck at zero twist
    through_spring = p.c_s * (x0[j['gear3']] - x0[j['clutch_disc']])
    expected = -(M_E - (p.I_z + p.clutch_disc_inertia) * fly)    # drive torque winds the spring negative
    assert through_spring == pytest.approx(expected, rel=1e-9)
    assert np.all(x0[n:] == 0.0)


@pytest.mark.parametrize('gear', [1, 7])
def test_a_run_from_the_equilibrium_is_the_locked_models_without_a_transient(amt12, gear):
    # rolling at 10 m/s (>> v_eps): at rest the rolling resistance would ring the shuffle as it sets in
    def run(model):
        return td.simulate(td.Run(model=model, step=1e-3, rate=100.0, duration=2.0, initial_speed=10.0,
                                  manoeuvre=from_knots([0.0, 2.0], [M_E, M_E])), params=p)
    p = amt12.replace(gear=gear)
    full, lk = run('series'), run(locked.locked_variant('series'))
    layout = get('series').build(locked.in_gear(p.as_dict()))
    merge = locked.merged_joints(get('series'), layout)
    x0 = locked.expand_state(lk.states[0], lk.model.system.joints, full.model.system.joints, merge)
    assert np.max(np.abs(full.states[0] - x0)) <= 1e-12 * np.max(np.abs(x0))
    # the clutch holds throughout, and the acceleration is the locked linear model's: to 1e-6 of
    # max |a| (the hybrid hold carries the meshes' offset columns, ~5e7 per unit, beside B: its
    # rounding drifts to 1.1e-7 over 2 s in 1st), against the 25 % transient of the old start
    # (the main clutch stuck, the synchronisers free)
    assert np.all(full.clutch_modes[:, 0] == 0) and np.all(full.clutch_modes[:, 1:] == 2)
    assert not full.engine.events, full.engine.events[:3]
    a, al = full.acceleration, lk.acceleration
    assert np.max(np.abs(a - al)) <= 1e-6 * np.max(np.abs(al)), np.max(np.abs(a - al))
