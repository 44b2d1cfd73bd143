"""simulator_managed over real DDS: a full lifecycle transition run with lifecycle_msgs services.

unconfigured -> (configure) inactive -> (activate) active -> (deactivate)
inactive -> (cleanup) unconfigured -> (shutdown) finalized, checking what
the recording does at each step: opened at configure, growing while active,
still while inactive, a valid closed MCAP after cleanup.
"""
import time

import numpy as np
from geometry_msgs.msg import AccelStamped
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from mcap.reader import make_reader

from nodetools import NodeProcess, RosHarness, stamp_ns
from truck_drivetrain.recording import BagReader

NODE = '/truck_drivetrain_sim'
PERIOD_NS = 10_000_000


def _state(ros) -> int:
    return ros.call(GetState, f'{NODE}/get_state').current_state.id


def _change(ros, transition_id: int) -> bool:
    req = ChangeState.Request()
    req.transition.id = transition_id
    return ros.call(ChangeState, f'{NODE}/change_state', req, timeout=15).success


def _size_settled(path, wait=1.6):
    """File size after the writer's chunk interval (1 s) has passed."""
    time.sleep(wait)
    return path.stat().st_size


def test_full_lifecycle_transition_run(tmp_path):
    path = tmp_path / 'managed.mcap'
    with NodeProcess('simulator_managed', params={'clock_mode': 'realtime', 'record_path': str(path)}) as sim, \
            RosHarness('lifecycle_manager') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns, qos=1000)
        client = ros.node.create_client(GetState, f'{NODE}/get_state')
        assert client.wait_for_service(timeout_sec=20), sim.output
        ros.node.destroy_client(client)
        assert _state(ros) == State.PRIMARY_STATE_UNCONFIGURED
        assert not path.exists()          # nothing is built before configure

        assert _change(ros, Transition.TRANSITION_CONFIGURE), sim.output
        assert _state(ros) == State.PRIMARY_STATE_INACTIVE
        assert path.exists()              # the recording is opened at configure
        ros.wait_for_publishers('/vehicle/acceleration')
        time.sleep(1.0)
        assert len(acc) == 0              # inactive: no step yet
        size_configured = path.stat().st_size

        assert _change(ros, Transition.TRANSITION_ACTIVATE), sim.output
        assert _state(ros) == State.PRIMARY_STATE_ACTIVE
        assert acc.wait_for(100, timeout=10), sim.output
        size_active = _size_settled(path)
        assert size_active > size_configured   # grows while active

        assert _change(ros, Transition.TRANSITION_DEACTIVATE), sim.output
        assert _state(ros) == State.PRIMARY_STATE_INACTIVE
        size_paused = _size_settled(path)
        received = len(acc)
        size_later = _size_settled(path, 2.0)
        assert size_later == size_paused        # still while inactive
        assert len(acc) == received             # and nothing published

        # active again: resumes where it stopped, the stamps run on without a gap
        assert _change(ros, Transition.TRANSITION_ACTIVATE), sim.output
        assert acc.wait_for(50, timeout=10, start=received), sim.output
        assert _change(ros, Transition.TRANSITION_DEACTIVATE), sim.output

        assert _change(ros, Transition.TRANSITION_CLEANUP), sim.output
        assert _state(ros) == State.PRIMARY_STATE_UNCONFIGURED
        assert ros.wait_until(lambda: ros.node.count_publishers('/vehicle/acceleration') == 0, 10)
        # a valid, closed MCAP (footer and summary written) after cleanup
        with open(path, 'rb') as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        with BagReader(path) as bag:
            assert not bag.truncated
            a = bag.read_signal('/vehicle/acceleration')
        assert a.t_ns[0] == 0 and np.all(np.diff(a.t_ns) == PERIOD_NS)
        assert set(acc.snapshot()) <= set(a.t_ns.tolist())

        assert _change(ros, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN), sim.output
        assert sim.wait_exit(15) == 0, sim.output
    assert 'shut down: finalized' in sim.output


def test_configure_with_bad_parameters_fails_and_stays_unconfigured(tmp_path):
    existing = tmp_path / 'exists.mcap'
    existing.write_bytes(b'')
    with NodeProcess('simulator_managed', params={'record_path': str(existing)}) as sim, \
            RosHarness('lifecycle_manager_bad') as ros:
        client = ros.node.create_client(GetState, f'{NODE}/get_state')
        assert client.wait_for_service(timeout_sec=20), sim.output
        ros.node.destroy_client(client)
        assert not _change(ros, Transition.TRANSITION_CONFIGURE)
        assert _state(ros) == State.PRIMARY_STATE_UNCONFIGURED
        assert _change(ros, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert sim.wait_exit(15) == 0, sim.output
    assert 'configure failed' in sim.output and 'already exists' in sim.output


def test_configure_again_after_cleanup_records_a_new_file(tmp_path):
    runs = tmp_path / 'runs'
    runs.mkdir()
    params = {'clock_mode': 'fast', 'record_path': str(runs) + '/', 'duration': 0.5}
    with NodeProcess('simulator_managed', params=params) as sim, RosHarness('lifecycle_again') as ros:
        client = ros.node.create_client(GetState, f'{NODE}/get_state')
        assert client.wait_for_service(timeout_sec=20), sim.output
        ros.node.destroy_client(client)
        for n in (1, 2):
            assert _change(ros, Transition.TRANSITION_CONFIGURE), sim.output
            assert len(list(runs.glob('*.mcap'))) == n
            assert _change(ros, Transition.TRANSITION_ACTIVATE), sim.output
            assert ros.wait_until(lambda: 'loop stopped at t = 0.500 s: duration 0.5 s reached'
                                  in sim.output.split('configured:')[-1], 20), sim.output
            assert _change(ros, Transition.TRANSITION_DEACTIVATE), sim.output
            assert _change(ros, Transition.TRANSITION_CLEANUP), sim.output
            time.sleep(1.1)   # the files are named to the second
        assert _change(ros, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert sim.wait_exit(15) == 0, sim.output
    files = sorted(runs.glob('*.mcap'))
    assert len(files) == 2
    for f in files:
        with BagReader(f) as bag:
            assert not bag.truncated
            a = bag.read_signal('/vehicle/acceleration')
        assert len(a.t_ns) == 50 and a.t_ns[0] == 0   # each configure starts a run from t = 0
