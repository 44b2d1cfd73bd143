"""The simulator node runs a model of switching elements too: Modelica's CoupledClutches in lockstep.

A controller answers each state with the three clutches' inputs (on
``clutchK/command``) and then the drive torque, all evaluated at the state's
stamp. The node takes the inputs that arrived before the tick's torque
command just before it ticks; one writer process's samples reach one reader
process in the order they were written (Fast DDS delivers a participant's
data through one receive port per host, synchronously published), so the
inputs apply from that tick. The node's recording
then holds, byte for byte, what ``td.record`` writes offline for the same
run with its manoeuvres held at the tick instants (one machine, one engine).
"""
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import truck_drivetrain as td
from nodetools import RosHarness, SimulatorProcess, stamp_ns, wait_for_match

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parent / 'examples'
sys.path.insert(0, str(EXAMPLES))
import coupled_clutches as cc  # noqa: E402

RATE = 1000.0


def _messages(path, topic):
    with open(path, 'rb') as f:
        return [(m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages(topics=[topic])]




def test_coupled_clutches_in_lockstep_record_what_simulate_records(tmp_path):
    from geometry_msgs.msg import AccelStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    bag = tmp_path / 'node.mcap'
    env = {'PYTHONPATH': os.pathsep.join([str(EXAMPLES), os.environ.get('PYTHONPATH', '')]).rstrip(os.pathsep)}
    base = cc.run()
    sim = SimulatorProcess(params={'model': 'coupled_clutches:COUPLED_CLUTCHES', 'clock_mode': 'lockstep',
                                   'publish_rate': RATE, 'step': 0.001, 'duration': base.duration,
                                   'initial_state': list(base.initial_state), 'initial_torque': 0.0,
                                   'torque_limits': [-20.0, 20.0],   # the drive swings both ways
                                   'record_path': str(bag)}, env=env).start()
    try:
        with RosHarness('clutch_controller') as ros:
            sim.wait_ready(ros, timeout=180.0)
            torque = ros.publisher('/engine/torque', Float64, 10)
            inputs = {name: ros.publisher(f'/{name}/command', Float64, 10) for name in ('clutch1', 'clutch2', 'clutch3')}
            for pub in (torque, *inputs.values()):
                wait_for_match(pub)

            def answer(msg):
                # the run's own manoeuvres at the state's stamp: the same numbers the offline run holds
                t = stamp_ns(msg) / 1e9
                for name, m in base.inputs:
                    inputs[name].publish(Float64(data=float(m(t))))
                torque.publish(Float64(data=float(base.manoeuvre(t))))

            latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
            sub = ros.node.create_subscription(AccelStamped, '/vehicle/acceleration', answer, latest)
            wait_for_match(sub)
            assert sim.wait_exit(timeout=600) == 0, sim.output
    finally:
        sim.stop()
    held = {name: m.held(RATE) for name, m in dict(base.inputs).items()}
    offline = tmp_path / 'offline.mcap'
    td.record(base.replace(manoeuvre=base.manoeuvre.held(RATE), inputs=held), offline, progress=False)
    for topic in ('/drivetrain/joint_states', '/vehicle/acceleration', '/engine/torque_applied'):
        ours, theirs = _messages(bag, topic), _messages(offline, topic)
        assert len(ours) == len(theirs) == 1501, topic
        assert ours == theirs, topic
    # every input command as received is in the node's bag, one per tick
    for name in ('clutch1', 'clutch2', 'clutch3'):
        assert len(_messages(bag, f'/{name}/command')) == 1501
    # and the run is the example's: J2..J4 locked at the end, the speeds near the Modelica result's
    res = td.simulate(cc.run())
    with open(bag, 'rb') as f:
        from mcap_ros2.reader import read_ros2_messages
        last = [m.ros_msg for m in read_ros2_messages(f, topics=['/drivetrain/joint_states'])][-1]
    assert np.allclose(last.velocity, res.velocities[-1], atol=0.02)
