"""Every manoeuvre runs in the node as offline: torque_profile -> simulator (lockstep) over real DDS
records what ``simulate`` records for the same Run, message for message."""
import numpy as np
import pytest
from mcap.reader import make_reader

from nodetools import NodeProcess, SimulatorProcess
from truck_drivetrain.manoeuvres import build
from truck_drivetrain.run import Run
from truck_drivetrain.simulation import record, simulate

DURATION = 8.0   # s: 800 lockstep periods
STATE_TOPICS = ('/drivetrain/joint_states', '/vehicle/acceleration', '/engine/torque_applied')
CASES = {
    'chirp': ('series', {'f0': 0.5, 'f1': 15.0, 'amplitude': 50.0, 'offset': 400.0, 't_on': 0.0,
                         'sweep_time': DURATION}),
    'random': ('paper', {'f0': 0.5, 'f1': 15.0, 'amplitude': 50.0, 'offset': 400.0, 't_on': 0.0,
                         'sweep_time': DURATION, 'seed': 7}),
}


def state_messages(path):
    """Per state topic: every message's (log time, publish time, CDR bytes), in file order."""
    out = {t: [] for t in STATE_TOPICS}
    with open(path, 'rb') as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.topic in out:
                out[ch.topic].append((m.log_time, m.publish_time, m.data))
    return out


@pytest.mark.parametrize('name', sorted(CASES))
def test_chirp_and_random_in_lockstep_record_what_the_offline_run_records(name, tmp_path):
    model, settings = CASES[name]
    m = build(name, **settings)
    node_bag, offline_bag = tmp_path / 'node.mcap', tmp_path / 'offline.mcap'
    # The simulator starts in the equilibrium under the manoeuvre's first value, as offline.
    sim = SimulatorProcess(params={'model': model, 'clock_mode': 'lockstep', 'duration': DURATION,
                                   'initial_torque': float(m(0.0)), 'record_path': str(node_bag)})
    prof = NodeProcess('torque_profile', params={'manoeuvre': name, **settings, 'rate': 100.0,
                                                 'use_sim_time': True})
    sim.start()
    try:
        prof.start()
        rc = sim.wait_exit(timeout=120)
    finally:
        prof.stop()
        sim.stop()
    assert rc == 0, sim.output[-2000:] + prof.output[-2000:]
    # The node holds each command for one publish period: offline, that is the held manoeuvre.
    run = Run(model=model, duration=DURATION, manoeuvre=m.held(100.0))
    record(run, offline_bag, progress=False)
    got, want = state_messages(node_bag), state_messages(offline_bag)
    for topic in STATE_TOPICS:
        assert len(got[topic]) == len(want[topic]) == int(DURATION * 100), topic
        assert [g[0] for g in got[topic]] == [w[0] for w in want[topic]], topic
    # states and applied torque: the same messages, byte for byte
    for topic in ('/drivetrain/joint_states', '/engine/torque_applied'):
        assert [g[2] for g in got[topic]] == [w[2] for w in want[topic]], topic
    applied = np.array([np.frombuffer(d[4:12], '<f8')[0] for _, _, d in got['/engine/torque_applied']])
    np.testing.assert_array_equal(applied, m(np.arange(len(applied)) / 100.0))
    assert np.ptp(applied) > 50.0     # the torque really was the manoeuvre
    # linear.x (the last 48 bytes are linear, angular): a_k = C_a·x_k + D_a·u_k of those states: the node's per tick is the model's
    # per tick to the bit; the offline record computes all ticks in one matrix product, whose BLAS
    # summation order may differ in the last bits for the 12-state paper model
    off = simulate(run)
    per_tick = np.array([float(off.model.acceleration(x, M)) for x, M in zip(off.states, off.torque)])
    a_node = np.array([np.frombuffer(d, '<f8', offset=len(d) - 48)[0]
                       for _, _, d in got['/vehicle/acceleration']])
    a_off = np.array([np.frombuffer(d, '<f8', offset=len(d) - 48)[0]
                      for _, _, d in want['/vehicle/acceleration']])
    np.testing.assert_array_equal(a_off, off.acceleration)
    np.testing.assert_array_equal(a_node, per_tick)
    scale = np.abs(off.states * off.model.C_a).sum(axis=1).max()
    np.testing.assert_allclose(a_node, a_off, rtol=0, atol=1e-13 * scale)
    if model == 'series':
        assert [g[2] for g in got['/vehicle/acceleration']] == [w[2] for w in want['/vehicle/acceleration']]
