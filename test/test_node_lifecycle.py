"""simulator_managed over real DDS: a full lifecycle transition run with lifecycle_msgs services.

unconfigured -> (configure) inactive -> (activate) active -> (deactivate)
inactive -> (cleanup) unconfigured -> (shutdown) finalized, checking what
the recording does at each step: opened at configure, growing while active,
still while inactive, a valid closed MCAP after cleanup. Everything waits on
events (a service answer, a message, the node's diagnostics, the file's
contents), never on how long writing takes.
"""
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from mcap.reader import make_reader

from nodetools import NodeProcess, RosHarness, stamp_ns
from truck_drivetrain.recording import BagReader

NODE = '/truck_drivetrain_sim'
PERIOD_NS = 10_000_000
DISCOVERY_S = 20.0
STARTUP_S = 180.0   # the node's process starting on a loaded machine (a changed source recompiles its loops)
WAIT_S = 20.0


#: Where each transition ends (shutdown: the process exits).
_GOAL = {Transition.TRANSITION_CONFIGURE: State.PRIMARY_STATE_INACTIVE,
         Transition.TRANSITION_ACTIVATE: State.PRIMARY_STATE_ACTIVE,
         Transition.TRANSITION_DEACTIVATE: State.PRIMARY_STATE_INACTIVE,
         Transition.TRANSITION_CLEANUP: State.PRIMARY_STATE_UNCONFIGURED,
         Transition.TRANSITION_UNCONFIGURED_SHUTDOWN: State.PRIMARY_STATE_FINALIZED,
         Transition.TRANSITION_INACTIVE_SHUTDOWN: State.PRIMARY_STATE_FINALIZED}


class Lifecycle:
    """The node's ~/get_state and ~/change_state, one client each for the whole test.

    Fast DDS sends a service's answer only once the server has matched the client's reader
    for it, waiting 100 ms for that, so on a loaded machine a new client's first answer can
    be lost (a client per call, as RosHarness.call makes, risks it every time); once a client
    has had an answer its reader is matched for good. So get_state (harmless to repeat) is
    asked again until answered, and a change_state left unanswered is settled by the state
    the node reaches. A transition is never asked for twice: rclpy's lifecycle node answers a
    transition that is not valid in its state with an exception in its executor, not a reply.
    """

    def __init__(self, ros, sim):
        self.ros, self.sim = ros, sim
        self.get = ros.node.create_client(GetState, f'{NODE}/get_state')
        self.set = ros.node.create_client(ChangeState, f'{NODE}/change_state')
        assert self.get.wait_for_service(timeout_sec=STARTUP_S), sim.output
        assert self.set.wait_for_service(timeout_sec=DISCOVERY_S), sim.output

    def _ask(self, client, request, timeout: float):
        future = client.call_async(request)
        if self.ros.wait_until(future.done, timeout, 0.005):
            return future.result()
        client.remove_pending_request(future)
        return None

    def state(self) -> int:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if not self.sim.alive():
                return State.PRIMARY_STATE_FINALIZED
            res = self._ask(self.get, GetState.Request(), 2.0)
            if res is not None:
                return res.current_state.id
        raise TimeoutError(f'{NODE}/get_state: no answer within {WAIT_S:g} s; {self.sim.output[-2000:]}')

    def change(self, transition_id: int) -> bool:
        """True if the transition was made, False if the node refused it (its answer, or, that
        lost, its state unchanged WAIT_S later)."""
        start, goal = self.state(), _GOAL[transition_id]
        req = ChangeState.Request()
        req.transition.id = transition_id
        res = self._ask(self.set, req, 3.0)
        if res is not None:
            return res.success
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if self.state() == goal:
                return True
            self.ros.wait_until(lambda: False, 0.1)
        if self.state() == start:
            return False
        raise TimeoutError(f'{NODE}/change_state {transition_id}: no answer, state {self.state()}; '
                           f'{self.sim.output[-2000:]}')


def _sim_values(msg: DiagnosticArray) -> dict:
    """The simulator's KeyValues from a /diagnostics message ({} if it is not ours)."""
    for st in msg.status:
        if st.name.endswith('truck_drivetrain_sim: simulator'):
            return {kv.key: kv.value for kv in st.values}
    return {}


def _next_diagnostics(ros, diag, where=lambda d: True) -> dict:
    """The first simulator diagnostics from now on that satisfy ``where``."""
    n0 = len(diag)
    found = []

    def check():
        found[:] = [d for d in diag.snapshot()[n0:] if d and where(d)][:1]
        return bool(found)
    assert ros.wait_until(check, WAIT_S, 0.02), f'no such diagnostics within {WAIT_S:g} s'
    return found[0]


def _stood_still(ros, diag) -> dict:
    """Diagnostics once the loop stands still: two in a row with the same publish_ticks and a
    real-time factor of 0 over the second one's window (the loop alive and not stepping)."""
    prev = _next_diagnostics(ros, diag)
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        d = _next_diagnostics(ros, diag)
        if d['publish_ticks'] == prev['publish_ticks'] and d['real_time_factor'] == '0':
            return d
        prev = d
    raise AssertionError(f'the loop did not stand still within {WAIT_S:g} s: {prev}')


def _recorded_ticks(path) -> np.ndarray:
    """Stamps of the acceleration in the recording as it is on disk now (open or closed)."""
    if path.stat().st_size < 64:   # not even the header out of the writer's buffer yet
        return np.zeros(0, dtype=np.int64)
    with BagReader(path) as bag:
        if '/vehicle/acceleration' not in bag.topics or not bag.topics['/vehicle/acceleration'].count:
            return np.zeros(0, dtype=np.int64)
        return bag.read_signal('/vehicle/acceleration').t_ns


def test_full_lifecycle_transition_run(tmp_path):
    path = tmp_path / 'managed.mcap'
    with NodeProcess('simulator_managed', params={'clock_mode': 'realtime', 'record_path': str(path)}) as sim, \
            RosHarness('lifecycle_manager') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns, qos=1000)
        diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=_sim_values)
        lc = Lifecycle(ros, sim)
        assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert not path.exists()          # nothing is built before configure

        assert lc.change(Transition.TRANSITION_CONFIGURE), sim.output
        assert lc.state() == State.PRIMARY_STATE_INACTIVE
        assert path.exists()              # the recording is opened at configure
        size_configured = path.stat().st_size
        ros.wait_for_publishers('/vehicle/acceleration', timeout=DISCOVERY_S)
        # inactive: no step yet (waits for what must not happen; a correct node cannot fail it)
        assert not acc.wait_for(1, timeout=1.0)

        assert lc.change(Transition.TRANSITION_ACTIVATE), sim.output
        assert lc.state() == State.PRIMARY_STATE_ACTIVE
        assert acc.wait_for(100, timeout=WAIT_S), sim.output
        # grows while active: chunks reach the file as it runs (one a second of writing)
        assert ros.wait_until(lambda: len(_recorded_ticks(path)) > 0, WAIT_S, 0.2), sim.output[-2000:]
        assert path.stat().st_size > size_configured

        assert lc.change(Transition.TRANSITION_DEACTIVATE), sim.output
        assert lc.state() == State.PRIMARY_STATE_INACTIVE
        d = _stood_still(ros, diag)
        k = int(d['publish_ticks'])       # ticks 0 .. k-1, then the pause
        # every tick written (3 messages each, no command sent), then the idle writer closes the
        # chunk: on disk, readable while the file is still open, up to the last tick
        _next_diagnostics(ros, diag, lambda d: d['state_messages_recorded'] == str(3 * k)
                          and d['record_backlog'] == '0')
        assert ros.wait_until(lambda: len(_recorded_ticks(path)) == k, WAIT_S, 0.1), \
            (len(_recorded_ticks(path)), k)
        size_paused = path.stat().st_size
        np.testing.assert_array_equal(_recorded_ticks(path), np.arange(k) * PERIOD_NS)
        # still while inactive: a diagnostics period later nothing stepped, published or written
        later = _next_diagnostics(ros, diag)
        assert (later['publish_ticks'], later['messages_recorded']) == (str(k), d['messages_recorded'])
        assert path.stat().st_size == size_paused
        assert acc.wait_for(where=lambda s: s == (k - 1) * PERIOD_NS, timeout=WAIT_S)
        received = len(acc)
        assert max(acc.snapshot()) == (k - 1) * PERIOD_NS

        # active again: resumes where it stopped, the stamps run on without a gap
        assert lc.change(Transition.TRANSITION_ACTIVATE), sim.output
        assert acc.wait_for(50, timeout=WAIT_S, start=received), sim.output
        assert min(acc.snapshot()[received:]) >= k * PERIOD_NS
        assert lc.change(Transition.TRANSITION_DEACTIVATE), sim.output

        assert lc.change(Transition.TRANSITION_CLEANUP), sim.output
        assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert ros.wait_until(lambda: ros.node.count_publishers('/vehicle/acceleration') == 0, DISCOVERY_S)
        # a valid, closed MCAP (footer and summary written) after cleanup
        with open(path, 'rb') as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        with BagReader(path) as bag:
            assert not bag.truncated
            a = bag.read_signal('/vehicle/acceleration')
        assert a.t_ns[0] == 0 and np.all(np.diff(a.t_ns) == PERIOD_NS) and len(a.t_ns) >= k + 50
        assert set(acc.snapshot()) <= set(a.t_ns.tolist())

        assert lc.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN), sim.output
        assert sim.wait_exit(60) == 0, sim.output
    assert 'shut down: finalized' in sim.output


def test_configure_with_bad_parameters_fails_and_stays_unconfigured(tmp_path):
    existing = tmp_path / 'exists.mcap'
    existing.write_bytes(b'')
    with NodeProcess('simulator_managed', params={'record_path': str(existing)}) as sim, \
            RosHarness('lifecycle_manager_bad') as ros:
        lc = Lifecycle(ros, sim)
        assert not lc.change(Transition.TRANSITION_CONFIGURE)
        assert lc.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert lc.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert sim.wait_exit(60) == 0, sim.output
    assert 'configure failed' in sim.output and 'already exists' in sim.output


def test_configure_again_after_cleanup_records_a_new_file(tmp_path):
    runs = tmp_path / 'runs'
    runs.mkdir()
    params = {'clock_mode': 'fast', 'record_path': str(runs) + '/', 'duration': 0.5}
    with NodeProcess('simulator_managed', params=params) as sim, RosHarness('lifecycle_again') as ros:
        lc = Lifecycle(ros, sim)
        named_at = None
        for n in (1, 2):
            if named_at is not None:   # the files are named to the second: the next one
                assert ros.wait_until(lambda: int(time.time()) > named_at, 5)
            assert lc.change(Transition.TRANSITION_CONFIGURE), sim.output
            named_at = int(time.time())
            assert len(list(runs.glob('*.mcap'))) == n
            assert lc.change(Transition.TRANSITION_ACTIVATE), sim.output
            assert ros.wait_until(lambda: 'loop stopped at t = 0.500 s: duration 0.5 s reached'
                                  in sim.output.split('configured:')[-1], 20), sim.output
            assert lc.change(Transition.TRANSITION_DEACTIVATE), sim.output
            assert lc.change(Transition.TRANSITION_CLEANUP), sim.output
        assert lc.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert sim.wait_exit(60) == 0, sim.output
    files = sorted(runs.glob('*.mcap'))
    assert len(files) == 2
    for f in files:
        with BagReader(f) as bag:
            assert not bag.truncated
            a = bag.read_signal('/vehicle/acceleration')
        assert len(a.t_ns) == 50 and a.t_ns[0] == 0   # each configure starts a run from t = 0
