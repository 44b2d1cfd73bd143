"""The simulator node in realtime mode over real DDS: commands in, states out, recorded.

One node (module fixture) serves the tests here; each test looks only at
what changed during it (counter deltas, messages after its own commands).

Nothing here bounds a rate or a latency on the wall clock (a loaded machine
breaks any such bound): the tests check order and consistency, each tick
published once with the stamp one period after the last, every command
counted, no state published before its deadline, the node's counters agreeing
with each other and with what arrived. How fast and how late is
bench/bench_realtime.py's to say.
"""
import math
import re
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger

from nodetools import RosHarness, SimulatorProcess, stamp_ns
from truck_drivetrain.integrators import Integrator
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.params import Params
from truck_drivetrain.recording import BagReader

NODE = '/truck_drivetrain_sim'
RATE = 100.0
PERIOD_NS = 10_000_000
DISCOVERY_S = 20.0
STARTUP_S = 180.0   # the node's process starting on a loaded machine (a changed source recompiles its loops)
WAIT_S = 20.0   # for anything the node is to do: generous, a loaded machine may be slow


def diag_values(msg: DiagnosticArray) -> dict:
    """The simulator's KeyValues from a /diagnostics message ({} if it is not ours)."""
    for st in msg.status:
        if st.name.endswith('truck_drivetrain_sim: simulator'):
            return {kv.key: kv.value for kv in st.values}
    return {}


class Sim:
    """The running node and the probe's view of it."""

    def __init__(self, tmp):
        self.path = tmp / 'realtime.mcap'
        self.proc = SimulatorProcess(params={'record_path': str(self.path), 'publish_rate': RATE},
                                     params_file='config/truck.yaml').start()
        self.ros = RosHarness('probe_realtime')
        keep_js = lambda m: (stamp_ns(m), list(m.name), np.array(m.position), np.array(m.velocity))  # noqa: E731
        self.acc = self.ros.subscribe('/vehicle/acceleration', AccelStamped,
                                      keep=lambda m: (stamp_ns(m), m.accel.linear.x, m.header.frame_id))
        self.js = self.ros.subscribe('/drivetrain/joint_states', JointState, keep=keep_js)
        self.tq = self.ros.subscribe('/engine/torque_applied', Float64, keep=lambda m: m.data)
        self.diag = self.ros.subscribe('/diagnostics', DiagnosticArray, keep=diag_values)
        self.torque = self.ros.publisher('/engine/torque', Float64, 1000)
        self.throttle = self.ros.publisher('/engine/throttle', Float64, 1000)
        self.proc.wait_ready(self.ros, timeout=STARTUP_S)
        self.ros.wait_for_subscribers(self.torque, timeout=DISCOVERY_S)
        self.ros.wait_for_subscribers(self.throttle, timeout=DISCOVERY_S)
        assert self.acc.wait_for(5, timeout=DISCOVERY_S), self.proc.output
        self._clients = {}
        # ~/step is not to be repeated: its client has its first answer now (refused, running)
        assert not self.call(Trigger, f'{NODE}/step').success

    def call(self, srv_type, name, request=None, once=False):
        """Call a service through one client per service for the module.

        Fast DDS sends a service's answer only once the server has matched the client's
        reader for it, waiting 100 ms for that: a new client's first answer can be lost on a
        loaded machine, later ones cannot. So a request is sent again until answered (every
        request here is harmless to repeat but ~/step while paused: ``once``).
        """
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.ros.node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=DISCOVERY_S), f'{name} not available'
        deadline = time.monotonic() + WAIT_S
        while True:
            future = client.call_async(request if request is not None else srv_type.Request())
            left = deadline - time.monotonic()
            if self.ros.wait_until(future.done, left if once else min(3.0, left), 0.005):
                return future.result()
            client.remove_pending_request(future)
            assert not once and time.monotonic() < deadline, f'{name}: no answer within {WAIT_S:g} s'

    def set_parameters(self, values: dict) -> list:
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self.call(SetParameters, f'{NODE}/set_parameters', req).results

    def get_parameters(self, names) -> dict:
        res = self.call(GetParameters, f'{NODE}/get_parameters', GetParameters.Request(names=list(names)))
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def describe_parameters(self, names) -> dict:
        res = self.call(DescribeParameters, f'{NODE}/describe_parameters',
                        DescribeParameters.Request(names=list(names)))
        return dict(zip(names, res.descriptors))

    def send(self, value, topic='torque'):
        (self.torque if topic == 'torque' else self.throttle).publish(Float64(data=float(value)))

    def applied(self, value, start, timeout=WAIT_S) -> int:
        """Index in ``tq`` of the first torque_applied == value from ``start`` on (waits for it)."""
        assert self.tq.wait_for(where=lambda v: v == value, start=start, timeout=timeout), \
            f'{value} N·m never applied; last {self.tq.last()}; {self.proc.output[-2000:]}'
        return next(i for i, v in enumerate(self.tq.snapshot()[start:], start) if v == value)

    def stood_still(self) -> dict:
        """Diagnostics once the loop stands still: two in a row with the same publish_ticks and a
        real-time factor of 0 over the second one's window (the loop alive, sending its counters,
        and not stepping; a starved loop sends none, which reads as nan)."""
        prev = self.fresh_diagnostics()
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            d = self.fresh_diagnostics()
            if d['publish_ticks'] == prev['publish_ticks'] and d['real_time_factor'] == '0':
                return d
            prev = d
        raise AssertionError(f'the loop did not stand still within {WAIT_S:g} s: {prev}')

    def recording(self, up_to_ns: int, joints: bool = False) -> dict:
        """The recording (being written) once it holds every tick up to ``up_to_ns``, cut there:
        ``t`` (stamps, ns), ``acc``, ``torque`` (applied) and with ``joints`` ``states`` (n, 12)."""
        def ready():
            if self.path.stat().st_size < 64:   # not even the header out of the writer's buffer yet
                return False
            with BagReader(self.path) as bag:
                a = bag.read_signal('/vehicle/acceleration')
            return len(a.t_ns) > 0 and a.t_ns[-1] >= up_to_ns
        assert self.ros.wait_until(ready, WAIT_S, 0.2), f'the recording did not reach t = {up_to_ns} ns'
        names = ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']
        specs = {'acc': '/vehicle/acceleration', 'torque': '/engine/torque_applied'}
        if joints:
            specs.update({(f, j): f'/drivetrain/joint_states:{f}[{j}]'
                          for f in ('position', 'velocity') for j in names})
        with BagReader(self.path) as bag:
            sigs = {key: bag.read_signal(spec) for key, spec in specs.items()}
        t = sigs['acc'].t_ns[:int(np.searchsorted(sigs['acc'].t_ns, up_to_ns, side='right'))]
        for key, sig in sigs.items():   # one row of each topic per tick
            assert np.array_equal(sig.t_ns[:len(t)], t), key
        out = {'t': t, 'acc': sigs['acc'].values[:len(t)], 'torque': sigs['torque'].values[:len(t)]}
        if joints:
            out['states'] = np.column_stack([sigs[f, j].values[:len(t)]
                                             for f in ('position', 'velocity') for j in names])
        return out

    def fresh_diagnostics(self, timeout=WAIT_S, where=lambda d: True) -> dict:
        """The first simulator diagnostics that arrive from now on and satisfy ``where``."""
        n0 = len(self.diag)
        found = []

        def check():
            found[:] = [d for d in self.diag.snapshot()[n0:] if d and where(d)][:1]
            return bool(found)
        assert self.ros.wait_until(check, timeout, 0.02), f'no fresh diagnostics within {timeout} s'
        return found[0]

    def close(self):
        self.ros.close()
        return self.proc.stop()


@pytest.fixture(scope='module')
def sim(tmp_path_factory):
    s = Sim(tmp_path_factory.mktemp('rt'))
    yield s
    s.close()


def test_pulse_150_825_150_at_the_rate_with_increasing_stamps_and_the_offline_acceleration(sim):
    n0, j0 = len(sim.acc), len(sim.js)
    for value in (150.0, 825.0, 150.0):
        start = len(sim.tq)
        sim.send(value)
        k = sim.applied(value, start=start)
        # held for 100 publish periods (1 s of simulated time), nothing else applied meanwhile
        assert sim.tq.wait_for(100, start=k, timeout=WAIT_S), sim.proc.output[-2000:]
        assert set(sim.tq.snapshot()[k:k + 100]) == {value}
    acc = sim.acc.snapshot()[n0:]
    recv = np.array(sim.acc.times()[n0:], dtype=np.int64)
    js = sim.js.snapshot()[j0:]
    stamps = np.array([a[0] for a in acc], dtype=np.int64)
    # over DDS: in order, each once, on the publish grid (the node's writers keep the last 10
    # and never wait for a reader: a reader starved long enough misses states, by design)
    assert len(acc) > 0 and np.all(np.diff(stamps) > 0) and np.all(stamps % PERIOD_NS == 0)
    assert all(a[2] == 'base_link' for a in acc)
    js_stamps = np.array([j[0] for j in js], dtype=np.int64)
    assert len(js) > 0 and np.all(np.diff(js_stamps) > 0) and np.all(js_stamps % PERIOD_NS == 0)
    assert js[-1][1] == ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']
    assert set(sim.tq.snapshot()) >= {150.0, 825.0}
    # realtime: no state arrives before its deadline, tick 0's wall time plus its stamp (the
    # node's wall_time_at_t0 on this process's monotonic clock, to a few µs; 5 ms allowed for a
    # clock adjustment in between). A loaded machine can only make them later.
    d = sim.fresh_diagnostics()
    t0_mono = float(d['wall_time_at_t0']) * 1e9 - (time.time_ns() - time.monotonic_ns())
    ahead = (t0_mono + stamps) - recv
    assert ahead.max() < 5e6, f'a state arrived {ahead.max() / 1e6:.1f} ms before its deadline'

    # The recording holds every tick, from 0, one period apart: nothing lost, nothing repeated.
    rec = sim.recording(max(stamps[-1], js_stamps[-1]), joints=True)
    t = rec['t']
    assert t[0] == 0 and np.all(np.diff(t) == PERIOD_NS)
    # what came over DDS is what was recorded
    recorded_a = dict(zip(t.tolist(), rec['acc'].tolist()))
    assert all(recorded_a[s] == a for s, a, _ in acc)
    # the node's acceleration is the model's, run offline on the applied torque it recorded
    model = DrivetrainModel(Params())
    integ = Integrator(model, 'exact', 0.001)
    states = np.concatenate([s for s, _ in integ.run(model.equilibrium(150.0),
                                                     np.repeat(rec['torque'], 10), 10)])
    want = model.acceleration(states, rec['torque'])
    window = t >= stamps[0]
    assert window.sum() >= 300
    assert np.abs(want[window]).max() > 5e-4   # the tip-in did shake the truck (~1e-3 m/s² here)
    # a = C_a·x + D_a·u sums terms far larger than a: agreement to rounding of those terms
    scale = np.abs(states * model.C_a).sum(axis=1).max()
    np.testing.assert_allclose(rec['acc'], want, rtol=0, atol=1e-13 * scale)
    # the states are the same computation (the compiled integrator loop): equal to the bit,
    # recorded and received
    np.testing.assert_array_equal(rec['states'], states)
    offline_x = dict(zip(t.tolist(), states))
    for stamp, _, q, qd in js:
        np.testing.assert_array_equal(np.concatenate([q, qd]), offline_x[stamp])


def test_throttle_half_gives_the_middle_of_the_torque_range(sim):
    n0 = len(sim.tq)
    sim.send(0.5, 'throttle')
    k = sim.applied(150.0 + 0.5 * (825.0 - 150.0), start=n0)
    assert set(sim.tq.snapshot()[k:]) == {487.5}   # and held


def test_nan_inf_and_1e12_are_rejected_or_clamped_and_counted(sim):
    before = sim.fresh_diagnostics()
    received = lambda d: int(d['commands_received']) - int(before['commands_received'])  # noqa: E731
    n = len(sim.tq)
    sim.send(300.0)
    k = sim.applied(300.0, start=n)
    for bad in (math.nan, math.inf, -math.inf):
        sim.send(bad)
    # once the loop has taken them (its counters say so), and at a tick after that,
    # the previous command stays applied
    taken = sim.fresh_diagnostics(where=lambda d: received(d) >= 4)
    later = sim.fresh_diagnostics(where=lambda d: int(d['publish_ticks']) > int(taken['publish_ticks']))
    assert float(later['torque_applied_nm']) == 300.0
    assert set(sim.tq.snapshot()[k:]) == {300.0}
    sim.send(1e12)
    sim.applied(825.0, start=len(sim.tq))           # clamped to torque_limits
    after = sim.fresh_diagnostics(where=lambda d: int(d['commands_received'])
                                  >= int(before['commands_received']) + 5)
    assert int(after['commands_rejected']) - int(before['commands_rejected']) == 3
    assert int(after['commands_clamped']) - int(before['commands_clamped']) == 1
    assert all(math.isfinite(a[1]) for a in sim.acc.snapshot()[-50:])
    assert re.search(r'command rejected: engine/torque = nan is not a finite number', sim.proc.output)


_REJECTED = re.compile(r'(?:([\d,]+) more like this in the last [\d.]+ s; latest: )?command rejected: '
                       r'[^\n]*?(?: \(and ([\d,]+) more in the last [\d.]+ s\))?$', re.M)


def rejections_logged(text: str) -> tuple[int, int]:
    """(lines, rejections they account for) in a log: a line is one rejection, plus the
    "(and N more ...)" it carries; a summary line "N more like this ..." is N."""
    lines = total = 0
    for m in _REJECTED.finditer(text):
        lines += 1
        summary, more = m.group(1), m.group(2)
        total += int(summary.replace(',', '')) if summary else 1 + int((more or '0').replace(',', ''))
    return lines, total


def test_a_burst_of_10000_commands_is_counted_and_does_not_stop_the_states(sim):
    before = sim.fresh_diagnostics()
    n_acc, log0 = len(sim.acc), len(sim.proc.output)
    # KEEP_ALL, as the node's command subscription: a keep-last publisher would drop a command
    # not yet received rather than wait, however fast or slow the two sides are
    pub = sim.ros.publisher('/engine/torque', Float64,
                            QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    sim.ros.wait_for_subscribers(pub, timeout=DISCOVERY_S)
    t0 = time.monotonic()
    for i in range(10_000):
        # every 10th NaN, every 10th (offset 5) above M_emax
        pub.publish(Float64(data=math.nan if i % 10 == 0 else (2000.0 if i % 10 == 5 else 150.0 + i % 500)))
    after = sim.fresh_diagnostics(where=lambda d: int(d['commands_received'])
                                  >= int(before['commands_received']) + 10_000)
    assert int(after['commands_received']) - int(before['commands_received']) == 10_000
    assert int(after['commands_rejected']) - int(before['commands_rejected']) == 1000
    assert int(after['commands_clamped']) - int(before['commands_clamped']) == 1000
    # the states kept coming: still coming after it, finite, and every tick once across it
    # (recorded; over DDS in order)
    assert sim.acc.wait_for(20, start=len(sim.acc), timeout=WAIT_S), sim.proc.output[-2000:]
    acc = sim.acc.snapshot()[n_acc - 1:]
    assert np.all(np.diff([a[0] for a in acc]) > 0)
    assert all(math.isfinite(a[1]) for a in acc)
    rec = sim.recording(acc[-1][0])
    assert np.all(np.diff(rec['t']) == PERIOD_NS) and np.all(np.isfinite(rec['acc']))
    # the log says so, every rejection accounted for (once the last summary is out, a second
    # after the burst), and rate-limited: lines of one kind at least 1 s apart, not 1000 lines
    total = int(after['commands_rejected'])
    assert sim.ros.wait_until(lambda: rejections_logged(sim.proc.output)[1] >= total, WAIT_S, 0.1), \
        (rejections_logged(sim.proc.output), total)
    span_s = time.monotonic() - t0
    assert rejections_logged(sim.proc.output)[1] == total
    lines = rejections_logged(sim.proc.output[log0:])[0]
    # + 1: an earlier test's summary may come out in this window
    assert 1 <= lines <= 2 + span_s, (lines, span_s)


def test_pause_step_and_resume_keep_the_stamps_contiguous(sim):
    assert sim.call(SetBool, f'{NODE}/pause', SetBool.Request(data=True)).success
    d = sim.stood_still()
    k = int(d['publish_ticks'])                     # ticks 0 .. k-1 published, then the pause
    assert d['paused'] == 'true' and d['sim_time_s'] == f'{k * PERIOD_NS / 1e9:.6f}'
    assert sim.acc.wait_for(where=lambda a: a[0] == (k - 1) * PERIOD_NS, timeout=WAIT_S)
    n_paused = len(sim.acc)
    assert sim.acc.last()[0] == (k - 1) * PERIOD_NS  # paused: nothing after it
    res = sim.call(Trigger, f'{NODE}/step', once=True)
    assert res.success and res.message == f'advanced to t = {(k + 1) * PERIOD_NS / 1e9:.6f} s', res.message
    assert sim.acc.wait_for(where=lambda a: a[0] == k * PERIOD_NS, timeout=WAIT_S)
    # exactly one period: the loop stands still again one tick on, and nothing else came
    assert int(sim.stood_still()['publish_ticks']) == k + 1
    assert len(sim.acc) == n_paused + 1 and sim.acc.last()[0] == k * PERIOD_NS
    assert sim.call(SetBool, f'{NODE}/pause', SetBool.Request(data=False)).success
    assert sim.acc.wait_for(20, start=n_paused + 1, timeout=WAIT_S)
    stamps = [a[0] for a in sim.acc.snapshot()[n_paused - 5:]]
    assert np.all(np.diff(stamps) > 0) and stamps[6] > k * PERIOD_NS
    # no jump over the pause: the recorded ticks run on one period apart
    assert np.all(np.diff(sim.recording(stamps[-1])['t']) == PERIOD_NS)
    # ~/step is refused while running in realtime
    res = sim.call(Trigger, f'{NODE}/step')
    assert not res.success and 'lockstep' in res.message


def test_reset_returns_to_the_initial_equilibrium(sim):
    x0 = DrivetrainModel(Params()).equilibrium(150.0)
    at_rest = lambda j: np.array_equal(j[2], x0[:6])  # noqa: E731
    n = len(sim.tq)
    sim.send(825.0)
    sim.applied(825.0, start=n)
    # away from the equilibrium first, so that coming back to it is the reset's doing
    assert sim.js.wait_for(where=lambda j: not at_rest(j), start=len(sim.js), timeout=WAIT_S)
    n0 = len(sim.js)
    assert sim.call(Trigger, f'{NODE}/reset').success   # twice, were an answer lost: the same
    assert sim.js.wait_for(where=at_rest, start=n0, timeout=WAIT_S), sim.proc.output[-2000:]
    after = sim.js.snapshot()[n0:]
    first = next(k for k, j in enumerate(after) if at_rest(j))
    assert np.array_equal(after[first][3], x0[6:])
    # the clock ran on: the stamps go on increasing, the recorded ticks one period apart
    stamps = [j[0] for j in sim.js.snapshot()[n0 - 3:]]
    assert np.all(np.diff(stamps) > 0)
    assert np.all(np.diff(sim.recording(stamps[-1])['t']) == PERIOD_NS)


def test_parameters_are_described_and_validated(sim):
    desc = sim.describe_parameters(['c_s', 'step', 'I_z', 'publish_rate', 'eta_u'])
    assert '[N·m/rad]' in desc['c_s'].description and not desc['c_s'].read_only
    assert desc['c_s'].floating_point_range[0].from_value == 0.0
    assert desc['step'].read_only and '[s]' in desc['step'].description
    assert desc['I_z'].read_only
    assert desc['eta_u'].floating_point_range[0].to_value == 1.0
    # read-only at run time
    r = sim.set_parameters({'step': 0.002})[0]
    assert not r.successful and 'read-only' in r.reason
    # invalid values refused with the reason; the old value stays
    r = sim.set_parameters({'c_s': -5.0})[0]
    assert not r.successful and 'c_s' in r.reason
    r = sim.set_parameters({'c_s': 0.0})[0]
    assert not r.successful and "'c_s' = 0.0" in r.reason and '> 0' in r.reason
    r = sim.set_parameters({'torque_limits': [900.0, 100.0]})[0]
    assert not r.successful and 'low <= high' in r.reason
    # an integer is taken as the number it is
    r = sim.set_parameters({'c_s': 14300})[0]
    assert r.successful, r.reason
    assert sim.get_parameters(['c_s', 'c_d'])['c_s'] == 14300.0
    assert math.isinf(sim.get_parameters(['c_d'])['c_d'])   # .inf from config/truck.yaml


def test_diagnostics_report_real_time_and_lateness(sim):
    # one whose window had ticks in it (not one from a pause)
    d = sim.fresh_diagnostics(where=lambda d: d['late_step_max_ms'] != 'nan')
    for key in ('late_step_p50_ms', 'late_step_p99_ms', 'late_step_max_ms', 'step_overruns',
                'commands_rejected', 'commands_clamped', 'command_age_s', 'messages_recorded'):
        assert key in d
    # consistent, not fast: how fast and how late is bench/bench_realtime.py's to say
    for suffix in ('', '_total'):
        p50, p99, p999, mx = (float(d[f'late_step_{q}{suffix}_ms']) for q in ('p50', 'p99', 'p999', 'max'))
        assert 0.0 <= p50 <= p99 <= p999 <= mx and math.isfinite(mx)
    assert float(d['late_step_max_ms']) <= float(d['late_step_max_total_ms'])
    assert 0 <= int(d['step_overruns_last_period']) <= int(d['step_overruns'])
    # the counters agree: k ticks are k periods of simulated time, k x 10 model steps, 3 messages each
    k = int(d['publish_ticks'])
    assert d['sim_time_s'] == f'{k * PERIOD_NS / 1e9:.6f}'
    assert int(d['model_steps']) == 10 * k and int(d['messages_published']) == 3 * k
    # and realtime never runs ahead of the wall clock: simulated time <= wall time since the
    # start (+ one period, + one for the ~/step taken while paused; 4 digits of rounding)
    sim_s, rtf_total = k * PERIOD_NS / 1e9, float(d['real_time_factor_total'])
    assert 0 < rtf_total and sim_s <= (sim_s / rtf_total) * (1 + 1e-4) + 2 * PERIOD_NS / 1e9
    assert float(d['real_time_factor']) >= 0
    assert int(d['messages_recorded']) > 0
