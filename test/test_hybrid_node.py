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
from mcap.reader import make_reader

import truck_drivetrain as td
from nodetools import RosHarness, SimulatorProcess, stamp_ns, wait_for_match

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parent / 'examples'
sys.path.insert(0, str(EXAMPLES))
import coupled_clutches as cc  # noqa: E402

RATE = 1000.0


def answer_each_state(ros, msg_type, topic, answer):
    """``answer`` called on each state the node publishes on ``topic``, from the first: matched on return.

    The subscription keeps the latest state for a late joiner (depth 1,
    reliable, transient local), as a lockstep simulator offers it.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    wait_for_match(ros.node.create_subscription(msg_type, topic, answer, latest))


def _messages(path, topic):
    with open(path, 'rb') as f:
        return [(m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages(topics=[topic])]




def test_coupled_clutches_in_lockstep_record_what_simulate_records(tmp_path):
    from geometry_msgs.msg import AccelStamped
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

            answer_each_state(ros, AccelStamped, '/vehicle/acceleration', answer)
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


AMT12 = HERE.parent / 'config' / 'amt12.yaml'


def _joint(msg, name, field='position'):
    return getattr(msg, field)[list(msg.name).index(name)]


def test_amt12_in_lockstep_ticks_on_complete_sets_refuses_a_bad_gear_and_says_a_shift_waits(tmp_path):
    """The clutch and gearbox commands over DDS, the torque sent first of the three each tick.

    With ``pair_inputs`` the node ticks only once the tick's gear and clutch
    are there too, so a gear sent with the answer to state k is requested
    from tick k, every time. A gear out of range is refused and logged
    (never clamped), a NaN clutch command rejected; a shift asked for under
    load waits and the node says so; the inputs start from the engine's
    defaults (the start gear, the clutch closed); drivetrain/clutch and
    drivetrain/gearbox are published each period and recorded.
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Int32
    bag = tmp_path / 'amt12.mcap'
    ticks = 120
    sim = SimulatorProcess(params={'model': 'series', 'clock_mode': 'lockstep', 'publish_rate': 100.0,
                                   'duration': ticks / 100.0, 'record_path': str(bag),
                                   'pair_inputs': 'clutch,gear'}, params_file=AMT12).start()
    sent = {}   # tick -> (torque, clutch, gear)

    def plan(k):
        gear = 13 if k == 10 else (2 if k >= 30 else 1)
        clutch = float('nan') if k == 20 else 1.0
        torque = 600.0 if k < 60 else 0.0   # under load at first: the shift waits for the torque to fall
        return torque, clutch, gear
    try:
        with RosHarness('amt12_controller') as ros:
            sim.wait_ready(ros, timeout=180.0)
            torque = ros.publisher('/engine/torque', Float64, 10)
            clutch = ros.publisher('/clutch/command', Float64, 10)
            gear = ros.publisher('/gearbox/command', Int32, 10)
            for pub in (torque, clutch, gear):
                wait_for_match(pub)

            def answer(msg):
                k = round(stamp_ns(msg) / 1e7)
                if k in sent:
                    return
                sent[k] = plan(k)
                m, u, g = sent[k]
                # the torque first: without pairing the tick could run before its gear and clutch arrive
                torque.publish(Float64(data=m))
                clutch.publish(Float64(data=u))
                gear.publish(Int32(data=g))

            answer_each_state(ros, JointState, '/drivetrain/gearbox', answer)
            assert sim.wait_exit(timeout=300) == 0, sim.output
    finally:
        sim.stop()
    out = sim.output
    assert 'gear 13 refused' in out and 'rejected' in out, out[-3000:]
    assert 'waits to disengage' in out, out[-3000:]
    from mcap_ros2.reader import read_ros2_messages
    with open(bag, 'rb') as f:
        msgs = {}
        for m in read_ros2_messages(f):
            msgs.setdefault(m.channel.topic, []).append(m.ros_msg)
    gb, cl = msgs['/drivetrain/gearbox'], msgs['/drivetrain/clutch']
    assert len(gb) == len(cl) == ticks
    assert [stamp_ns(m) for m in gb] == [round(k * 1e7) for k in range(ticks)]
    requested = [int(_joint(m, 'requested')) for m in gb]
    # the start: the engine's defaults (gear 1, the clutch closed); then the gear of each tick's set
    assert requested[0] == 1 and _joint(cl[0], 'clutch') == 1.0
    assert requested[:31] == [1] * 31 and requested[31:] == [2] * (ticks - 31)
    assert 13 not in requested
    # the shift waited under load (the gear reads 0 from the request on, the splitter held engaged)
    # and went through once the torque fell
    gears = [int(_joint(m, 'gear')) for m in gb]
    splitter = [_joint(m, 'splitter') for m in gb]
    assert gears[30] == 1 and gears[31] == 0 and all(s == 1.0 for s in splitter[31:61])
    assert 0.0 in splitter[61:] and gears[-1] == 2 and splitter[-1] == 1.0
    # the NaN command changed nothing: the clutch stays closed
    assert all(_joint(m, 'clutch') == 1.0 for m in cl)
    # every command as received, one of each per tick (the gear as the Int32 it came as)
    for topic in ('/engine/torque', '/clutch/command', '/gearbox/command'):
        assert len(msgs[topic]) == ticks, topic
    assert [m.data for m in msgs['/gearbox/command']] == [plan(k)[2] for k in range(ticks)]


def test_pair_inputs_outside_lockstep_is_refused_in_one_line():
    sim = SimulatorProcess(params={'model': 'series', 'clock_mode': 'fast', 'pair_inputs': 'clutch'},
                           params_file=AMT12).start()
    try:
        assert sim.wait_exit(timeout=180) == 2
    finally:
        sim.stop()
    lines = [ln for ln in sim.output.splitlines() if 'pair_inputs' in ln]
    assert len(lines) == 1 and "clock_mode is 'fast'" in lines[0], sim.output[-2000:]
