"""Start gating over real DDS: ``wait_for_subscribers`` and ``start_paused``.

A ``fast`` run of 2 s of simulation is over in a fraction of a second; a
``use_sim_time`` node that starts after it would miss all of it. With
``wait_for_subscribers:=1`` the simulator holds its first step until that
node's subscription matches, so the node's first /clock is t = 0.
"""
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool

from nodetools import (DELIVERY_TIMEOUT_S, DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S as STARTUP_S, RosHarness,
                       SimulatorProcess, stamp_ns)
from truck_drivetrain.recording import BagReader

PERIOD_NS = 10_000_000


def _diag(msg) -> dict:
    return {kv.key: kv.value for st in msg.status for kv in st.values}


def test_late_use_sim_time_node_gets_clock_from_zero(tmp_path):
    path = tmp_path / 'gated.mcap'
    sim = SimulatorProcess(params={'clock_mode': 'fast', 'duration': 2.0, 'wait_for_subscribers': 1,
                                   'record_path': str(path)}).start()
    try:
        # The node says it holds; a run it did not hold would be over in a fraction of the
        # time the log line and the next diagnostics take.
        with RosHarness('gate_probe') as probe:
            diag = probe.subscribe('/diagnostics', DiagnosticArray, keep=_diag)
            assert RosHarness.wait_until(lambda: 'waiting for 1 subscriber(s)' in sim.output, timeout=STARTUP_S), \
                sim.output
            assert diag.wait_for(2, timeout=DISCOVERY_TIMEOUT_S), sim.output
            assert diag.last()['sim_time_s'] == '0.000000' and diag.last()['publish_ticks'] == '0', diag.last()
        assert sim.alive(), sim.output
        with RosHarness('late_follower', use_sim_time=True) as ros:
            clock = ros.subscribe('/clock', Clock, keep=lambda m: stamp_ns(m.clock), qos=QoSProfile(depth=1000))
            acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns,
                                qos=QoSProfile(depth=1000))
            assert sim.wait_exit(30) == 0, sim.output
            # (a Python reader takes fewer than the 200: the writer keeps the last 10, and
            # fast mode outruns the reader; the first ones are never the ones lost)
            assert acc.wait_for(10, timeout=DELIVERY_TIMEOUT_S), (len(acc), sim.output)
            ticks = clock.snapshot()
            stamps = acc.snapshot()
    finally:
        sim.stop()
    assert ticks and ticks[0] == 0, ticks[:5]
    assert stamps[0] == 0 and np.all(np.diff(stamps) > 0) and np.all(np.array(stamps) % PERIOD_NS == 0)
    assert 'waiting for 1 subscriber(s) of /vehicle/acceleration' in sim.output
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    assert a.t_ns[0] == 0 and len(a.t_ns) == 200


def test_start_paused_takes_no_step_until_resumed(tmp_path):
    path = tmp_path / 'paused.mcap'
    params = {'clock_mode': 'fast', 'start_paused': True, 'record_path': str(path), 'duration': 1.0}
    with SimulatorProcess(params=params) as sim, RosHarness('pause_probe') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns, qos=QoSProfile(depth=1000))
        diag = ros.subscribe('/diagnostics', DiagnosticArray, keep=_diag)
        sim.wait_ready(ros)
        # /diagnostics comes once a second while paused: two of them, both at t = 0
        assert diag.wait_for(2, timeout=DELIVERY_TIMEOUT_S), sim.output
        time.sleep(1.0)
        assert len(acc) == 0 and sim.alive()
        last = diag.last()
        assert last['paused'] == 'true' and last['sim_time_s'] == '0.000000'
        assert last['publish_ticks'] == '0' and last['messages_recorded'] == '0'
        res = ros.call(SetBool, f'{sim.node_name}/pause', SetBool.Request(data=False))
        assert res.success
        assert sim.wait_exit(30) == 0, sim.output
        assert acc.wait_for(10, timeout=DELIVERY_TIMEOUT_S), len(acc)
        stamps = acc.snapshot()
    assert stamps[0] == 0 and np.all(np.diff(stamps) > 0)
    assert 'start_paused: waiting at t = 0 s' in sim.output
    with BagReader(path) as bag:
        a = bag.read_signal('/vehicle/acceleration')
    assert a.t_ns[0] == 0 and np.all(np.diff(a.t_ns) == PERIOD_NS) and len(a.t_ns) == 100


def test_start_paused_in_realtime_starts_the_clock_at_the_resume(tmp_path):
    # Resumed after 2 s paused, the loop runs from t = 0 at the wall clock's pace:
    # it does not owe (and catch up) the 2 s it waited.
    # (what the probe receives first may miss the writer's first samples, matched on its side a
    # little later: the record says where the loop started, the probe when it ran)
    path = tmp_path / 'paused_rt.mcap'
    with SimulatorProcess(params={'clock_mode': 'realtime', 'start_paused': True,
                                  'record_path': str(path)}) as sim, \
            RosHarness('pause_probe_rt') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped, keep=stamp_ns, qos=QoSProfile(depth=1000))
        sim.wait_ready(ros)
        ros.wait_for_publishers('/vehicle/acceleration')
        time.sleep(2.0)
        assert len(acc) == 0
        resumed = time.monotonic_ns()
        assert ros.call(SetBool, f'{sim.node_name}/pause', SetBool.Request(data=False)).success
        assert acc.wait_for(150, timeout=DELIVERY_TIMEOUT_S), sim.output
        assert sim.stop() == 0, sim.output
        stamps = np.array(acc.snapshot())
        times = np.array(acc.times())
    assert np.all(np.diff(stamps) == PERIOD_NS)
    with BagReader(path) as bag:
        recorded = bag.read_signal('/vehicle/acceleration').t_ns
    assert recorded[0] == 0 and np.all(np.diff(recorded) == PERIOD_NS)
    # 1 s after the resume the loop stands near t = 1 s, not near 3 s
    ahead = stamps[times - resumed <= 1_000_000_000]
    assert ahead[-1] <= 1_300_000_000, ahead[-1]
