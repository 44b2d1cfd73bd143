"""Starting and stopping the simulator: the three ways in, bad parameters, signals, SIGKILL."""
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped
from mcap.reader import make_reader
from std_msgs.msg import Float64

from nodetools import (DELIVERY_TIMEOUT_S, PYTHON, Collector, RosHarness, SimulatorProcess, ros_args, stamp_ns,
                       wait_for_match)
from truck_drivetrain.recording import BagReader

BIN = Path(PYTHON).parent


def complete_mcap(path) -> bool:
    """True if the file ends with a summary and footer (what a clean close writes)."""
    with open(path, 'rb') as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:   # noqa: BLE001 - mcap raises several kinds on a cut-off file
            return False
    return summary is not None and summary.statistics is not None


def running_sim(tmp_path, **params):
    """A realtime simulator, recording, that has published for a while."""
    path = tmp_path / 'run.mcap'
    sim = SimulatorProcess(params={'record_path': str(path), **params}).start()
    with RosHarness('watcher') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped)
        sim.wait_ready(ros)
        assert acc.wait_for(30, timeout=DELIVERY_TIMEOUT_S), sim.output
    return sim, path


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_it_with_exit_0_and_a_complete_file(tmp_path, sig):
    # how fast it exits is bench/bench_realtime.py's to say; here: it does, by itself, cleanly
    # (stop() kills it after 60 s, a hang guard, and a killed node does not exit 0)
    sim, path = running_sim(tmp_path)
    rc = sim.stop(sig, timeout=60)
    assert rc == 0, sim.output
    assert complete_mcap(path)
    with BagReader(path) as bag:
        assert not bag.truncated
        a = bag.read_signal('/vehicle/acceleration')
        tq = bag.read_signal('/engine/torque_applied')
    assert len(a) >= 30 and np.all(np.diff(a.t_ns) == 10_000_000) and np.array_equal(a.t_ns, tq.t_ns)
    assert f'stopped: signal {signal.Signals(sig).name}' in sim.output


def test_sigint_stops_lockstep_waiting_for_a_command(tmp_path):
    """The lockstep loop waits on the command subscriptions (and a guard condition): a signal
    ends that wait at once, the ticks taken so far are in a complete file."""
    path = tmp_path / 'lockstep.mcap'
    sim = SimulatorProcess(params={'clock_mode': 'lockstep', 'record_path': str(path)}).start()
    with RosHarness('lockstep_driver') as ros:
        sim.wait_ready(ros)
        acc = Collector(stamp_ns)
        wait_for_match(ros.node.create_subscription(AccelStamped, '/vehicle/acceleration', acc, 100))
        torque = ros.publisher('/engine/torque', Float64, 10)
        wait_for_match(torque)
        for k in range(5):
            torque.publish(Float64(data=150.0 + k))
        # five ticks taken (the state of t_5 published), then nothing: the loop waits
        assert ros.wait_until(lambda: 50_000_000 in acc.snapshot(), timeout=20), sim.output
    rc = sim.stop(signal.SIGINT, timeout=60)
    assert rc == 0, sim.output
    assert complete_mcap(path)
    with BagReader(path) as bag:
        assert list(bag.read_signal('/engine/torque').values) == [150.0, 151.0, 152.0, 153.0, 154.0]
        assert list(bag.read_signal('/engine/torque_applied').values) == [150.0, 151.0, 152.0, 153.0, 154.0]


def test_sigkill_after_5_s_leaves_at_least_4_s_readable(tmp_path):
    path = tmp_path / 'killed.mcap'
    sim = SimulatorProcess(params={'record_path': str(path)}).start()
    with RosHarness('killer') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns)
        sim.wait_ready(ros)
        # 5 s simulated (what the recording then holds depends on the simulation, not the load)
        assert ros.wait_until(lambda: any(t >= 5_000_000_000 for t in acc.snapshot()), timeout=120), sim.output
    assert sim.kill() == -signal.SIGKILL
    assert not complete_mcap(path)
    with BagReader(path) as bag:
        assert bag.truncated
        a = bag.read_signal('/vehicle/acceleration')
        js = bag.read_signal('/drivetrain/joint_states:position[wheel]')
    assert a.t[-1] - a.t[0] >= 4.0, bag.loss
    assert a.t_ns[0] == 0 and np.all(np.diff(a.t_ns) == 10_000_000)
    assert len(js) >= 400


def test_duration_stops_the_node_by_itself(tmp_path):
    path = tmp_path / 'one_second.mcap'
    sim = SimulatorProcess(params={'duration': 1.0, 'record_path': str(path)}).start()
    assert sim.wait_exit(timeout=30) == 0, sim.output
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    assert len(a) == 100 and a.t_ns[-1] == 990_000_000
    assert 'stopped: duration 1 s reached' in sim.output


@pytest.mark.parametrize('params, message', [
    ({'publish_rate': 300.0}, 'publish_rate = 300 Hz is not a whole number of 1 ms steps'),
    ({'model': 'series', 'integrator': 'rk4', 'step': 0.001},
     "integrator 'rk4' with step 0.001 s is unstable for the 'series' model"),
    ({'clock_mode': 'turbo'}, "clock_mode = 'turbo'; expected one of realtime, fast, lockstep"),
    ({'c_s': -1.0}, "'c_s' = -1.0; a stiffness must be > 0"),
    ({'duration': 0.015}, 'duration = 0.015 s is not a whole number of publish periods'),
    ({'model': 3}, "parameter 'model'"),
])
def test_bad_parameters_exit_2_with_one_line_naming_the_problem(params, message):
    proc = subprocess.run([str(BIN / 'simulator'), *ros_args(params)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('truck_drivetrain_sim: error: '), proc.stderr
    assert message in lines[0]
    assert 'Traceback' not in proc.stdout + proc.stderr


def test_an_existing_record_path_is_never_overwritten(tmp_path):
    path = tmp_path / 'precious.mcap'
    path.write_bytes(b'an earlier run')
    proc = subprocess.run([PYTHON, '-m', 'truck_drivetrain.nodes.simulator',
                           *ros_args({'record_path': str(path)})], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and 'already exists' in proc.stderr
    assert path.read_bytes() == b'an earlier run'


def test_truck_drivetrain_run_simulator_takes_the_params_file(tmp_path):
    path = tmp_path / 'via_cli.mcap'
    proc = subprocess.run([str(BIN / 'truck-drivetrain'), 'run', 'simulator',
                           *ros_args({'duration': 0.5, 'clock_mode': 'fast', 'record_path': str(path),
                                      'c_ss': 5.0},     # a typo: said, not silently ignored
                                     params_file='config/truck.yaml')],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert 'ignoring parameter(s) this node does not have: c_ss' in proc.stdout + proc.stderr
    with BagReader(path) as bag:
        assert len(bag.read_signal('/vehicle/acceleration')) == 50


def test_help_lists_the_parameters_with_units():
    proc = subprocess.run([str(BIN / 'simulator'), '--help'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    assert 'publish_rate' in proc.stdout and 'c_s' in proc.stdout and 'N·m/rad' in proc.stdout


def test_a_namespace_moves_topics_services_and_the_recording(tmp_path):
    path = tmp_path / 'ns.mcap'
    sim = SimulatorProcess(namespace='/truck1', params={'clock_mode': 'lockstep',
                                                        'record_path': str(path)}).start()
    try:
        with RosHarness('ns_probe') as ros:
            from rclpy.qos import DurabilityPolicy, QoSProfile
            from std_srvs.srv import Trigger
            latest = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            acc = ros.subscribe('/truck1/vehicle/acceleration', AccelStamped, latest)
            sim.wait_ready(ros)                       # /truck1/truck_drivetrain_sim/step
            assert sim.node_name == '/truck1/truck_drivetrain_sim'
            for _ in range(3):
                assert ros.call(Trigger, f'{sim.node_name}/step').success
            assert acc.wait_for(1, timeout=DELIVERY_TIMEOUT_S)
        assert sim.stop() == 0
    finally:
        sim.stop()
    with BagReader(path) as bag:
        assert {'/truck1/drivetrain/joint_states', '/truck1/vehicle/acceleration',
                '/truck1/engine/torque_applied'} <= set(bag.topics)
        assert len(bag.read_signal('/truck1/vehicle/acceleration')) == 3
