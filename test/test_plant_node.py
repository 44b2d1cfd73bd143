"""The HIL plant in the simulator node: lockstep over DDS, recorded, validated at start and at run time."""
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from sensor_msgs.msg import JointState

from nodetools import (DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, RosHarness, SimulatorProcess, lockstep_controller,
                       stamp_ns)
from truck_drivetrain.nodes.rclpy_adapter import PUBLIC_ONLY_ENV
from truck_drivetrain.sensors import edge_count_speed

AMT12 = Path(__file__).resolve().parent.parent / 'config' / 'amt12.yaml'
PLANT = {'model': 'series', 'initial_speed': 1.0, 'backlash': 0.01, 'engine_lag': 0.1, 'engine_delay': 0.02,
         'wheel_speed_teeth': 60, 'sensors': True, 'sensor_noise_rad_s': 0.05, 'accel_noise': 0.01, 'seed': 7}


def run_closed_loop(path, duration=4.0):
    """Lockstep with a controller that sees only sensors/acceleration and answers each tick."""
    sim = SimulatorProcess(params={**PLANT, 'clock_mode': 'lockstep', 'duration': duration,
                                   'initial_torque': 150.0, 'record_path': str(path)}).start()
    try:
        with RosHarness('plant_controller') as ctl:
            def answer(msg):
                t = stamp_ns(msg)
                demand = -200.0 if 1e9 <= t < 2.5e9 else 600.0
                return demand - 2.0e3 * msg.accel.linear.x
            # the sensor is as old as the state (no sensor_delay): one message per tick
            seen = lockstep_controller(ctl, answer, sim=sim, state_topic='/sensors/acceleration')
            rc = sim.wait_exit(timeout=180)
            assert rc == 0, sim.output
            stamps = seen.snapshot()
    finally:
        sim.stop()
    return stamps


def raw_messages(path):
    """Per topic, every message of a recording as written: (log time, publish time, CDR bytes)."""
    out = {}
    with open(path, 'rb') as f:
        for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((m.log_time, m.publish_time, m.data))
    return out


def messages(path):
    out = {}
    for m in read_ros2_messages(str(path)):
        out.setdefault(m.channel.topic, []).append((m.log_time_ns, m.ros_msg))
    return out


def test_lockstep_with_the_plant_and_noisy_sensors_is_bit_identical_and_recorded(tmp_path):
    stamps = [run_closed_loop(tmp_path / f'run{k}.mcap') for k in (1, 2)][0]
    assert stamps == [k * 10_000_000 for k in range(400)]
    raw = [raw_messages(tmp_path / f'run{k}.mcap') for k in (1, 2)]
    assert set(raw[0]) == set(raw[1])
    for topic in ('/drivetrain/joint_states', '/sensors/speeds', '/sensors/acceleration', '/drivetrain/backlash',
                  '/engine/torque', '/engine/torque_applied'):
        assert topic in raw[0] and len(raw[0][topic]) >= 400, topic
        # the same CDR bytes at the same log times, message for message
        assert raw[0][topic] == raw[1][topic], topic
    msgs = [messages(tmp_path / f'run{k}.mcap') for k in (1, 2)]
    js = msgs[0]['/drivetrain/joint_states']
    q_wheel = np.array([m.position[-1] for _, m in js])
    speeds = msgs[0]['/sensors/speeds']
    assert [t for t, _ in speeds] == [t for t, _ in js]   # stamped with the measurement time
    # the wheel speed is the edge count on the recorded true angles, plus the seeded noise
    measured = np.array([m.velocity[0] for _, m in speeds])
    counted = edge_count_speed(q_wheel[1:], q_wheel[:-1], 60, 0.01)
    noise = measured[1:] - counted
    assert 0.02 < np.std(noise) < 0.08
    # the play opened and closed again: the clunks the controller has to handle
    bl = msgs[0]['/drivetrain/backlash']
    opened = np.array([m.position[1] for _, m in bl])
    assert opened.max() == 1.0 and opened[-1] == 0.0
    # the delivered torque lags the commands
    cmd = np.array([m.data for _, m in msgs[0]['/engine/torque']])
    applied = np.array([m.data for _, m in msgs[0]['/engine/torque_applied']])
    assert not np.allclose(applied[1:len(cmd)], cmd[:len(applied) - 1])


def test_bad_plant_parameters_are_refused_at_start_and_at_run_time():
    sim = SimulatorProcess(params={'model': 'series', 'engine_delay': 0.0105}).start()
    try:
        assert sim.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    finally:
        sim.stop()
    assert 'engine_delay = 0.0105 s is not a whole number of 1 ms steps; the nearest allowed values are ' \
           '0.01 s and 0.011 s' in sim.output, sim.output
    sim = SimulatorProcess(params={'model': 'paper', 'backlash': 0.01}).start()
    try:
        assert sim.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    finally:
        sim.stop()
    assert "backlash = 0.01: the 'paper' model has no HIL plant" in sim.output, sim.output
    sim = SimulatorProcess(params={'model': 'series', 'clock_mode': 'fast', 'initial_speed': 1.0}).start()
    try:
        with RosHarness('plant_params') as ros:
            sim.wait_ready(ros, timeout=STARTUP_TIMEOUT_S)
            res = ros.set_parameters(sim.node_name, {'backlash': -0.01})
            assert not res[0].successful and "'backlash' = -0.01; must be >= 0 (rad)" in res[0].reason
            res = ros.set_parameters(sim.node_name, {'engine_speed_rpm': [1000.0, 900.0],
                                                     'engine_full_load_nm': [1000.0, 1000.0],
                                                     'engine_drag_nm': [0.0, 0.0]})
            assert not all(r.successful for r in res)
            backlash = ros.subscribe('/drivetrain/backlash', JointState, keep=lambda m: list(m.name))
            res = ros.set_parameters(sim.node_name, {'backlash': 0.01})
            assert res[0].successful, res[0].reason
            # accepted at run time: the play is simulated, and its topic published, from then on
            assert backlash.wait_for(1, timeout=DISCOVERY_TIMEOUT_S), sim.output[-2000:]
            assert backlash.last() == ['half_shafts', 'play_open']
    finally:
        sim.stop()


def test_realtime_publishes_and_records_the_plant_topics_from_the_loop_rows(tmp_path):
    # the realtime loop runs in a process of its own; the node makes the plant's topics from
    # the rows it hands back: one of each per tick, stamped like the state, the edge count exact
    path = tmp_path / 'rt_plant.mcap'
    params = {k: v for k, v in PLANT.items() if k not in ('sensor_noise_rad_s', 'accel_noise')}
    sim = SimulatorProcess(params={**params, 'clock_mode': 'realtime', 'duration': 2.0,
                                   'initial_torque': 150.0, 'record_path': str(path)}).start()
    try:
        with RosHarness('plant_rt_listener') as ros:
            speeds = ros.subscribe('/sensors/speeds', JointState, 10, keep=stamp_ns)
            assert sim.wait_exit(timeout=STARTUP_TIMEOUT_S + 60) == 0, sim.output
            live = speeds.snapshot()
    finally:
        sim.stop()
    assert live, 'no sensors/speeds over DDS in realtime'
    got = messages(path)
    joints = got['/drivetrain/joint_states']
    for topic in ('/sensors/speeds', '/sensors/acceleration', '/drivetrain/backlash'):
        assert [t for t, _ in got[topic]] == [t for t, _ in joints], topic
    wheel = [m.name.index('wheel') for _, m in joints[:1]][0]
    q = np.array([m.position[wheel] for _, m in joints])
    measured = np.array([m.velocity[0] for _, m in got['/sensors/speeds']])
    assert np.array_equal(measured[1:], edge_count_speed(q[1:], q[:-1], 60, 0.01))


def test_the_amt12_params_file_loads_on_rclpys_public_api_only(tmp_path):
    # config/amt12.yaml has empty engine map lists: on the public API rclpy applies the file's
    # overrides itself, and rcl reads `[]` as "not set" (a None value the node must take as [])
    path = tmp_path / 'amt12_public.mcap'
    sim = SimulatorProcess(params_file=AMT12, env={PUBLIC_ONLY_ENV: '1'},
                           params={'model': 'series', 'clock_mode': 'fast', 'duration': 0.1,
                                   'record_path': str(path)}).start()
    try:
        assert sim.wait_exit(timeout=STARTUP_TIMEOUT_S) == 0, sim.output[-3000:]
    finally:
        sim.stop()
    got = raw_messages(path)
    # the file's gearbox and clutch ran: their state topics recorded, one per tick
    for topic in ('/drivetrain/gearbox', '/drivetrain/clutch'):
        assert len(got.get(topic, ())) == 10, (topic, sorted(got))
