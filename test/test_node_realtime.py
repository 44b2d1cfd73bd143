"""The simulator node in realtime mode over real DDS: commands in, states out, recorded.

One node (module fixture) serves the tests here; each test looks only at
what changed during it (counter deltas, messages after its own commands).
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
from std_srvs.srv import SetBool, Trigger

from nodetools import RosHarness, SimulatorProcess, stamp_ns
from truck_drivetrain.integrators import Integrator
from truck_drivetrain.model import DrivetrainModel
from truck_drivetrain.params import Params
from truck_drivetrain.recording import BagReader

RATE = 100.0
PERIOD_NS = 10_000_000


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
        self.proc.wait_ready(self.ros)
        self.ros.wait_for_subscribers(self.torque)
        self.ros.wait_for_subscribers(self.throttle)
        assert self.acc.wait_for(5, timeout=10), self.proc.output

    def send(self, value, topic='torque'):
        (self.torque if topic == 'torque' else self.throttle).publish(Float64(data=float(value)))

    def fresh_diagnostics(self, timeout=5.0, where=lambda d: True) -> dict:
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
    n0 = len(sim.acc)
    t_wall0 = time.monotonic()
    for value in (150.0, 825.0, 150.0):
        sim.send(value)
        time.sleep(1.0)
    acc = sim.acc.snapshot()[n0:]
    recv = np.array(sim.acc.times()[n0:]) / 1e9
    js = sim.js.snapshot()
    # the rate: 100 Hz on the wall clock, each message one period after the last. Measured from
    # 0.5 s into the window: a stall as the loop process takes over the commands at start
    # (0.3-2 s after it starts) is caught up in a burst, by design, and would read as a high rate.
    settled = recv >= recv[0] + 0.5
    wall_rate = (settled.sum() - 1) / (recv[settled][-1] - recv[settled][0])
    assert wall_rate == pytest.approx(RATE, rel=0.03)
    assert len(acc) >= 0.95 * RATE * (time.monotonic() - t_wall0 - 0.1)
    stamps = np.array([a[0] for a in acc])
    assert np.all(np.diff(stamps) == PERIOD_NS)
    assert all(a[2] == 'base_link' for a in acc)
    assert np.all(np.diff([j[0] for j in js]) == PERIOD_NS)
    assert js[-1][1] == ['flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel']
    assert set(sim.tq.snapshot()) >= {150.0, 825.0}

    # the node's acceleration is the model's, run offline on the applied torque it recorded
    time.sleep(1.2)  # the chunk holding these messages reaches the file within a second
    with BagReader(sim.path) as bag:
        torque = bag.read_signal('/engine/torque_applied')
    assert torque.t_ns[0] == 0 and np.all(np.diff(torque.t_ns) == PERIOD_NS)
    model = DrivetrainModel(Params())
    integ = Integrator(model, 'exact', 0.001)
    states = np.concatenate([s for s, _ in integ.run(model.equilibrium(150.0),
                                                     np.repeat(torque.values, 10), 10)])
    offline_a = dict(zip(torque.t_ns.tolist(), model.acceleration(states, torque.values)))
    offline_x = dict(zip(torque.t_ns.tolist(), states))
    got = np.array([a[1] for a in acc if a[0] in offline_a])
    want = np.array([offline_a[a[0]] for a in acc if a[0] in offline_a])
    assert len(got) > 250
    assert np.abs(want).max() > 5e-4       # the tip-in did shake the truck (~1e-3 m/s² in this model)
    # a = C_a·x + D_a·u sums terms far larger than a: agreement to rounding of those terms
    scale = np.abs(states * model.C_a).sum(axis=1).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * scale)
    # the states are the same computation (the compiled integrator loop): equal to the bit
    received = [j for j in js if j[0] in offline_x]
    assert len(received) > 250
    for stamp, _, q, qd in received:
        np.testing.assert_array_equal(np.concatenate([q, qd]), offline_x[stamp])


def test_throttle_half_gives_the_middle_of_the_torque_range(sim):
    n0 = len(sim.tq)
    sim.send(0.5, 'throttle')
    assert sim.tq.wait_for(where=lambda v: v == 150.0 + 0.5 * (825.0 - 150.0), timeout=2)
    assert sim.tq.snapshot()[-1] == 487.5
    assert len(sim.tq) > n0


def test_nan_inf_and_1e12_are_rejected_or_clamped_and_counted(sim):
    before = sim.fresh_diagnostics()
    sim.send(300.0)
    for bad in (math.nan, math.inf, -math.inf):
        sim.send(bad)
    time.sleep(0.1)
    assert sim.tq.snapshot()[-1] == 300.0          # the previous command stays
    sim.send(1e12)
    assert sim.tq.wait_for(where=lambda v: v == 825.0, timeout=2)   # clamped to torque_limits
    after = sim.fresh_diagnostics(where=lambda d: int(d['commands_received'])
                                  >= int(before['commands_received']) + 5)
    assert int(after['commands_rejected']) - int(before['commands_rejected']) == 3
    assert int(after['commands_clamped']) - int(before['commands_clamped']) == 1
    assert all(math.isfinite(a[1]) for a in sim.acc.snapshot()[-50:])
    assert re.search(r'command rejected: engine/torque = nan is not a finite number', sim.proc.output)


def test_a_burst_of_10000_commands_in_a_second_is_counted_and_does_not_stop_the_states(sim):
    before = sim.fresh_diagnostics()
    n_acc = len(sim.acc)
    t0 = time.monotonic()
    for i in range(10_000):
        # every 10th NaN, every 10th (offset 5) above M_emax
        v = math.nan if i % 10 == 0 else (2000.0 if i % 10 == 5 else 150.0 + i % 500)
        sim.send(v)
        if i % 100 == 99:   # pace it over one second
            time.sleep(max(0.0, t0 + (i + 1) / 10_000 - time.monotonic()))
    burst_s = time.monotonic() - t0
    assert burst_s < 1.5
    after = sim.fresh_diagnostics(timeout=6, where=lambda d: int(d['commands_received'])
                                  >= int(before['commands_received']) + 10_000)
    assert int(after['commands_rejected']) - int(before['commands_rejected']) == 1000
    assert int(after['commands_clamped']) - int(before['commands_clamped']) == 1000
    # the states kept coming, on time, finite
    acc = sim.acc.snapshot()[n_acc:]
    assert len(acc) >= 0.9 * RATE * burst_s
    assert np.all(np.diff([a[0] for a in acc]) == PERIOD_NS)
    assert all(math.isfinite(a[1]) for a in acc)
    # the log says so, rate-limited: a few lines a second, not 1000
    rejected_lines = sim.proc.output.count('command rejected')
    assert 1 <= rejected_lines <= 20


def test_pause_step_and_resume_keep_the_stamps_contiguous(sim):
    assert sim.ros.call(SetBool, '/truck_drivetrain_sim/pause', SetBool.Request(data=True)).success
    time.sleep(0.2)
    n_paused = len(sim.acc)
    time.sleep(0.3)
    assert len(sim.acc) == n_paused                 # paused: nothing published
    res = sim.ros.call(Trigger, '/truck_drivetrain_sim/step')
    assert res.success and 'advanced to t =' in res.message
    assert sim.acc.wait_for(n_paused + 1, timeout=2)
    time.sleep(0.2)
    assert len(sim.acc) == n_paused + 1             # exactly one period
    assert sim.ros.call(SetBool, '/truck_drivetrain_sim/pause', SetBool.Request(data=False)).success
    assert sim.acc.wait_for(n_paused + 20, timeout=3)
    stamps = [a[0] for a in sim.acc.snapshot()[n_paused - 5:n_paused + 20]]
    assert np.all(np.diff(stamps) == PERIOD_NS)     # no jump over the pause
    # ~/step is refused while running in realtime
    res = sim.ros.call(Trigger, '/truck_drivetrain_sim/step')
    assert not res.success and 'lockstep' in res.message


def test_reset_returns_to_the_initial_equilibrium(sim):
    sim.send(825.0)
    time.sleep(0.3)
    n0 = len(sim.js)
    assert sim.ros.call(Trigger, '/truck_drivetrain_sim/reset').success
    assert sim.js.wait_for(n0 + 10, timeout=2)
    x0 = DrivetrainModel(Params()).equilibrium(150.0)
    after = sim.js.snapshot()[n0:]
    first = next(k for k, j in enumerate(after) if np.array_equal(j[2], x0[:6]))
    assert np.array_equal(after[first][3], x0[6:])
    assert np.all(np.diff([j[0] for j in sim.js.snapshot()[n0 - 3:]]) == PERIOD_NS)  # the clock ran on


def test_parameters_are_described_and_validated(sim):
    node = '/truck_drivetrain_sim'
    desc = sim.ros.describe_parameters(node, ['c_s', 'step', 'I_z', 'publish_rate', 'eta_u'])
    assert '[N·m/rad]' in desc['c_s'].description and not desc['c_s'].read_only
    assert desc['c_s'].floating_point_range[0].from_value == 0.0
    assert desc['step'].read_only and '[s]' in desc['step'].description
    assert desc['I_z'].read_only
    assert desc['eta_u'].floating_point_range[0].to_value == 1.0
    # read-only at run time
    r = sim.ros.set_parameters(node, {'step': 0.002})[0]
    assert not r.successful and 'read-only' in r.reason
    # invalid values refused with the reason; the old value stays
    r = sim.ros.set_parameters(node, {'c_s': -5.0})[0]
    assert not r.successful and 'c_s' in r.reason
    r = sim.ros.set_parameters(node, {'c_s': 0.0})[0]
    assert not r.successful and "'c_s' = 0.0" in r.reason and '> 0' in r.reason
    r = sim.ros.set_parameters(node, {'torque_limits': [900.0, 100.0]})[0]
    assert not r.successful and 'low <= high' in r.reason
    # an integer is taken as the number it is
    r = sim.ros.set_parameters(node, {'c_s': 14300})[0]
    assert r.successful, r.reason
    assert sim.ros.get_parameters(node, ['c_s', 'c_d'])['c_s'] == 14300.0
    assert math.isinf(sim.ros.get_parameters(node, ['c_d'])['c_d'])   # .inf from config/truck.yaml


def test_diagnostics_report_real_time_and_lateness(sim):
    d = sim.fresh_diagnostics()
    assert float(d['real_time_factor']) == pytest.approx(1.0, abs=0.05)
    for key in ('late_step_p50_ms', 'late_step_p99_ms', 'late_step_max_ms', 'step_overruns',
                'commands_rejected', 'commands_clamped', 'command_age_s', 'messages_recorded'):
        assert key in d
    # consistent, not fast: how late is bench/bench_realtime.py's to say
    p50, p99, mx = (float(d[k]) for k in ('late_step_p50_ms', 'late_step_p99_ms', 'late_step_max_ms'))
    assert 0.0 <= p50 <= p99 <= mx and math.isfinite(mx)
    assert int(d['messages_recorded']) > 0
