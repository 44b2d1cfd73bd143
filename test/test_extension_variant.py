"""A new variant defined here only, through the public API, runs in every runner unchanged.

TWO_INERTIA: the engine's flywheel and the truck (wheels and vehicle mass at
the wheel angle), joined by the clutch spring c_s (damper k_s) through the
whole gear train as one ratio i = i1·i2·i3·i4, and the resistance opposing
the motion. No module of the package knows it: `simulate`, `modes`,
`sensitivity` (against finite differences), `sweep` and the simulator node in
lockstep (which finds it by its import path) all run it.
"""
import math
import os
from pathlib import Path

import numpy as np
import pytest

import truck_drivetrain as td
from truck_drivetrain import sensitivity as sens
from truck_drivetrain import sweep
from truck_drivetrain.model import Layout, Resistance, Variant, spring


def _two_inertia(v):
    i = v['i1'] * v['i2'] * v['i3'] * v['i4']
    J_wheel = 4.0 * v['I_t'] + v['m'] * v['r_d'] ** 2 / v['eta_u']
    # the clutch twist seen at the engine: δ = i·q_wheel − q_flywheel (the wheel turns 1/i as fast)
    clutch = spring('clutch', {'flywheel': -1.0, 'wheel': i}, v['c_s'], v['k_s'], output=True)
    return Layout([v['I_z'], J_wheel], [clutch], Resistance.from_values(v, 'opposing'), [1.0, 1.0 / i])


TWO_INERTIA = Variant('two_inertia', ('flywheel', 'wheel'), _two_inertia, rolls=True,
                      description='flywheel and truck on the clutch spring')
#: How a node started from the command line finds it.
IMPORT_PATH = f'{__name__}:TWO_INERTIA'
P = td.Params(k_s=2.0)
SHORT = dict(model=TWO_INERTIA, duration=10.0)


def test_simulate_runs_it_and_the_truck_accelerates_as_a_hand_calculation_says():
    res = td.simulate(td.Run(**SHORT), params=P)
    assert res.model.joints == ('flywheel', 'wheel')
    i = P.total_ratio
    J = P.I_z * i * i + 4 * P.I_t + P.m * P.r_d ** 2 / P.eta_u     # reflected to the wheel
    late = res.t > 6.5            # after the 825 N·m step at 5 s, away from the ringing start
    a_mean = np.mean(res.acceleration[(res.t > 5.5) & (res.t < 8.0)])
    rolling = P.f * P.m * P.g * P.r_d / P.eta_u
    assert a_mean == pytest.approx(P.r_d * (825.0 * i - rolling) / J, rel=5e-3)
    assert np.all(np.isfinite(res.acceleration[late]))


def test_modes_has_the_rigid_body_pair_and_the_clutch_mode():
    m = td.DrivetrainModel(P, TWO_INERTIA)
    modes = m.modes()
    assert [md.kind for md in modes][:2] == ['rigid-body', 'rigid-body']
    i = P.total_ratio
    J_w = 4 * P.I_t + P.m * P.r_d ** 2 / P.eta_u
    # two inertias on one spring: ω² = c (1/I_z + i²/J_w)
    f = math.sqrt(P.c_s * (1 / P.I_z + i * i / J_w)) / (2 * math.pi)
    osc = [md for md in modes if md.kind == 'oscillatory']
    assert len(osc) == 1 and osc[0].frequency_hz == pytest.approx(f, rel=1e-9)
    assert m.speed_ratio == pytest.approx(i, rel=1e-12)


@pytest.mark.parametrize('name,rel', [('c_s', 1e-4), ('k_s', 1e-2), ('m', 1e-3)])
def test_sensitivity_equals_central_differences(name, rel):
    run = td.Run(**SHORT)
    p0 = getattr(P, name)
    res = sens.sensitivity(name, [p0], params=P, run=run)
    h = rel * p0

    def a(k):
        return td.simulate(run, params=P.replace(**{name: p0 + k * h})).acceleration
    fd = (8 * (a(1) - a(-1)) - (a(2) - a(-2))) / (12 * h)     # five-point central difference
    assert np.max(np.abs(res.sensitivity[0] - fd)) <= 2e-4 * np.max(np.abs(fd))


def test_sweep_equals_the_one_variant_runs():
    run = td.Run(**SHORT)
    columns = {'c_s': np.array([1.0e4, 1.43e4, 2.0e4])}
    table = sweep.run_sweep(columns, params=P, run=run, progress=False)
    for k, c_s in enumerate(columns['c_s']):
        a = td.simulate(run, params=P.replace(c_s=float(c_s))).acceleration
        assert table['peak_abs_a_mps2'][k] == pytest.approx(np.max(np.abs(a)), rel=1e-9)
        assert table['rms_a_mps2'][k] == pytest.approx(np.sqrt(np.mean(a * a)), rel=1e-9)


def test_the_node_in_lockstep_runs_it_and_records_what_simulate_records(tmp_path):
    from golden import digest
    from nodetools import SimulatorProcess
    here = str(Path(__file__).resolve().parent)
    env = {'PYTHONPATH': os.pathsep.join([here, os.environ.get('PYTHONPATH', '')]).rstrip(os.pathsep)}
    node_bag = tmp_path / 'node.mcap'
    # no controller: the ~/step-free lockstep run with a duration and the paper's pulse is the
    # torque_profile's job; here the node holds its initial torque, as the offline run does
    sim = SimulatorProcess(params={'model': IMPORT_PATH, 'clock_mode': 'fast', 'duration': 3.0,
                                   'initial_torque': 400.0, 'record_path': str(node_bag)}, env=env).start()
    try:
        assert sim.wait_exit(timeout=120) == 0, sim.output
    finally:
        sim.stop()
    offline = tmp_path / 'offline.mcap'
    td.record(td.Run(model=TWO_INERTIA, duration=3.0, manoeuvre=td.manoeuvres.step(0.0, 400.0, 400.0)),
              offline, params=P.replace(k_s=0.0), progress=False)
    ours, theirs = digest(node_bag)['topics'], digest(offline)['topics']
    for topic in ('/drivetrain/joint_states', '/engine/torque_applied'):
        assert ours[topic]['sha256'] == theirs[topic]['sha256'], topic
    assert ours['/vehicle/acceleration']['count'] == theirs['/vehicle/acceleration']['count'] == 300
