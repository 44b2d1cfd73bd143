"""The comfort controller's damping at the ratio of the gear engaged, on the amt12 plant offline.

The law (truck_drivetrain.controllers.ComfortControlLaw) closed on the
hybrid engine of config/amt12.yaml, 10 ms at a time (the node's period in
lockstep), the speeds the true flywheel and wheel speeds, the gear the
engine's ``engaged_gear``. A tip-in in gears 1, 6 and 12 (shuffle about
1.6 ... 8 Hz): the damper cuts the shuffle in each and leaves the steady
torque alone; one fixed ratio cannot (it commands nonsense in any other gear).
Through a 1 -> 2 shift the damping term is held while the gear reads 0.
"""
from pathlib import Path

import numpy as np
import pytest

import truck_drivetrain as td
from truck_drivetrain.controllers import ComfortControlLaw, ControllerError, gear_ratios

AMT12 = Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml'
TICK = 10   # steps of 1 ms per controller sample (100 Hz)


@pytest.fixture(scope='module')
def amt12():
    return td.load_params(AMT12)


def _closed(p, law, request, duration, v0, gear_in=None, clutch_in=None):
    """(t, a, command, gear) of the loop on amt12 from the rolling equilibrium at v0 m/s under request(0)."""
    model = td.DrivetrainModel(p, 'series')
    eng = td.HybridEngine(model, 1e-3)
    n = model.n
    z = np.zeros(eng.nz)
    z[:2 * n] = model.equilibrium(request(0.0), v0)
    eng.reset(z, request(0.0))
    rows = []
    for k in range(int(round(duration * 100))):
        t = k * 0.01
        g = int(eng.engaged_gear)
        w1, w11 = float(eng.z[n + model.flywheel]), float(eng.z[n + model.wheel])
        M = request(t) if law is None else law.update(t, request(t), w1, w11, g if law.ratios else None)
        u = np.array([[float(clutch_in(t)) if clutch_in else 1.0] * TICK,
                      [float(gear_in(t) if gear_in else p.gear)] * TICK])
        b = eng.run(np.full(TICK, M), TICK, u)
        rows.append((t, float(b.acceleration[0]), M, g))
    return tuple(np.array(c) for c in zip(*rows))


def _shuffle(t, a, t0):
    # the oscillation left after the tip-in: a minus its straight-line trend, r.m.s.
    sel = t >= t0
    fit = np.polyval(np.polyfit(t[sel], a[sel], 1), t[sel])
    return float(np.sqrt(np.mean((a[sel] - fit) ** 2)))


def test_gear_ratios_from_the_stage_tables(amt12):
    r = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    assert len(r) == 12 and r[-1] == 2.0
    for g in (1, 6, 12):
        assert r[g - 1] == pytest.approx(td.DrivetrainModel(amt12.replace(gear=g), 'series').speed_ratio, rel=1e-15)
    with pytest.raises(ControllerError, match='tables of 2, 1, 1 gears'):
        gear_ratios((1, 1), (1,), (1,), 2.0)
    with pytest.raises(ControllerError, match='gearbox_i2 = 0'):
        gear_ratios((1,), (0,), (1,), 2.0)
    law = ComfortControlLaw(ratios=r)
    with pytest.raises(ControllerError, match='gear = 13'):
        law.update(0.0, 100.0, 10.0, 1.0, 13)
    with pytest.raises(ControllerError, match='expected positive speed ratios'):
        ComfortControlLaw(ratios=(1.0, -2.0))


@pytest.mark.parametrize('gear, v0', [(1, 1.5), (6, 6.0), (12, 20.0)])
def test_the_damper_at_the_gears_ratio_cuts_the_shuffle_in_every_gear(amt12, gear, v0):
    p = amt12.replace(gear=gear)
    ratios = gear_ratios(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4)
    tip = td.manoeuvres.from_knots([0, 0.5, 0.5, 4.0], [150, 150, 600, 600])
    t, a0, m0, _ = _closed(p, None, tip, 4.0, v0)
    law = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0)
    t, a1, m1, g = _closed(p, law, tip, 4.0, v0)
    s0, s1 = _shuffle(t, a0, 0.6), _shuffle(t, a1, 0.6)
    steady = abs(np.mean(m1[-50:]) - 600.0)
    print(f'gear {gear} (ratio {ratios[gear - 1]:.3g}): shuffle r.m.s. {s0:.4f} -> {s1:.4f} m/s² '
          f'({s1 / s0:.2f}); command at the end {np.mean(m1[-50:]):.2f} N·m')
    assert np.all(g == gear) and s1 < 0.5 * s0 and steady < 0.01 * 600.0
    # one fixed ratio (the paper's 121.5) is wrong in this gear: its "twist rate" is mostly the speed,
    # and the command sits at a clamp (825 N·m below 121.5, 0 above)
    fixed = ComfortControlLaw(k_d=100.0, rate_limit=0.0)
    _, _, m2, _ = _closed(p, fixed, tip, 1.0, v0)
    assert m2[-1] in (0.0, 825.0) and fixed.saturated


def test_the_damping_is_held_while_the_gear_changes(amt12):
    # a 1 -> 2 as the AMT's: torque ramped out, the clutch opened, gear 2 asked for, the clutch closed, torque
    # back; the gear reads 0 in between and the law holds its term
    p = amt12.replace(gear=1)
    ratios = gear_ratios(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4)
    req = td.manoeuvres.from_knots([0, 0.5, 0.7, 3.0, 3.3, 5.0], [300, 300, 0, 0, 300, 300])
    law = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0, torque_min=-100.0)
    terms = []
    orig = law.update

    def update(t, M_d, w1, w11, gear=None):
        out = orig(t, M_d, w1, w11, gear)
        terms.append((gear, law.damping, out, M_d))
        return out
    law.update = update
    clutch = td.manoeuvres.from_knots([0, 0.7, 0.75, 2.5, 2.8, 5.0], [1, 1, 0, 0, 1, 1])
    t, a, m, g = _closed(p, law, req, 5.0, 2.0, gear_in=lambda t: 1 if t < 0.9 else 2, clutch_in=clutch)
    print('gear 0 from', t[g == 0][0], 'to', t[g == 0][-1], 's')
    changing = [i for i, r in enumerate(terms) if r[0] == 0]
    assert changing and g[-1] == 2 and g[0] == 1
    held = terms[changing[0] - 1][1]
    assert all(terms[i][1] == held for i in changing)
    assert all(terms[i][2] == min(max(terms[i][3] - held, -100.0), 825.0) for i in changing)
    # in gear 2 the term is live again at gear 2's ratio
    after = [r for r in terms[changing[-1] + 1:]]
    assert after and after[0][0] == 2 and len({r[1] for r in after}) > 1


# -- the node over DDS: the gear report paired with each state, as the offline law -------------------------

def _stamped(msg, k):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
    return msg


def test_the_node_damps_at_the_reported_gears_ratio_as_the_offline_law_to_the_bit(amt12):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from nodetools import DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, NodeProcess, RosHarness

    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    rows = []   # (k, ω1, ω11, request, gear): a twist ringing in gear 2, a change (0), then gear 3
    for k in range(200):
        gear = 2 if k < 80 else (0 if k < 110 else 3)
        w11 = 5.0 + 0.01 * k
        w1 = w11 * ratios[(gear or 2) - 1] + 3.0 * np.sin(0.7 * k)
        rows.append((k, float(w1), w11, 300.0 + (200.0 if k >= 90 else 0.0), gear))
    offline = ComfortControlLaw(ratios=ratios)
    stamp = lambda k: (lambda sn: sn[0] + sn[1] * 1e-9)(divmod(k * 10_000_000, 1_000_000_000))  # noqa: E731
    expected = [offline.update(stamp(k), M, w1, w11, g) for k, w1, w11, M, g in rows]
    assert len(set(expected[80:110])) > 1 and len(set(expected)) > 100   # the request moves through the change
    params = {'pair_driver': True, 'gearbox_state': True, 'gearbox_i1': list(amt12.gearbox_i1),
              'gearbox_i2': list(amt12.gearbox_i2), 'gearbox_i3': list(amt12.gearbox_i3), 'i4': amt12.i4}
    node = NodeProcess('comfort_controller', params=params).start()
    try:
        with RosHarness('comfort_gears_probe') as ros:
            torque = ros.subscribe('/engine/torque', Float64, 1000, keep=lambda m: m.data)
            p_state = ros.publisher('/drivetrain/joint_states', JointState, 1000)
            p_driver = ros.publisher('/driver/torque', Float64, 1000)
            p_gear = ros.publisher('/drivetrain/gearbox', JointState, 1000)
            for p in (p_state, p_driver, p_gear):
                ros.wait_for_subscribers(p, timeout=STARTUP_TIMEOUT_S)
            for k, w1, w11, M, g in rows:
                # one sample per answer, as a lockstep simulator does
                assert torque.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(torque), node.output[-2000:])
                p_gear.publish(_stamped(JointState(name=['gear', 'requested'], position=[float(g), 3.0]), k))
                p_driver.publish(Float64(data=M))
                p_state.publish(_stamped(JointState(name=['flywheel', 'wheel'], velocity=[w1, w11]), k))
            assert torque.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S), (len(torque), node.output[-2000:])
            assert torque.snapshot() == expected
    finally:
        assert node.stop() == 0, node.output[-2000:]
    assert 'ratio of the gear engaged (12 gears' in node.output


def test_the_node_refuses_gearbox_state_without_tables():
    from nodetools import STARTUP_TIMEOUT_S, NodeProcess

    bad = NodeProcess('comfort_controller', params={'gearbox_state': True}).start()
    assert bad.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    assert bad.output.strip().splitlines()[-1] == (
        'comfort_controller: error: gearbox tables of 0, 0, 0 gears; expected three tables of one length >= 1 '
        '(gearbox_i1, gearbox_i2, gearbox_i3)')


# -- through launch and shifts: the clutch's slip is not a twist ---------------------------------------------

SLIP = dict(slip_threshold=15.0, lock_threshold=1.0, fade_time=0.3)


def test_a_launch_passes_the_request_while_the_clutch_slips_and_damps_after_lock(amt12):
    # engine at 100 rad/s, truck at rest, the clutch slipping down to lock over 2 s; then a ringing twist
    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    law = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0, **SLIP)
    old = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0)    # without: the slip damped
    rows = []
    for k in range(400):
        t = 0.01 * k
        w11 = 0.05 * t
        slip = max(100.0 - 50.0 * t, 0.0) + (0.5 * np.sin(7.0 * t) if t >= 2.0 else 0.0)
        w1 = ratios[0] * w11 + slip
        rows.append((t, law.update(t, 400.0, w1, w11, 1), law.slipping, law.damping, law.weight,
                     old.update(t, 400.0, w1, w11, 1)))
    t, cmd, slipping, damp, weight, cmd_old = (np.array(c) for c in zip(*rows))
    assert np.all(cmd_old[:150] == 0.0)              # the old law held the engine at its clamp: no start
    assert slipping[0] and np.all(cmd[slipping] == 400.0) and np.all(damp[slipping] == 0.0)
    lock = int(np.flatnonzero(~slipping)[0])
    assert np.all(~slipping[lock:]) and 1.9 < t[lock] < 2.1
    # the weight rises 0 -> 1 over fade_time after lock, the term live and small at first: no step
    assert weight[lock] == pytest.approx(0.01 / 0.3) and weight[lock + 30] == 1.0
    assert np.all(np.diff(weight[lock:]) >= 0.0)
    assert abs(damp[lock]) <= weight[lock] * 100.0 * 1.0
    assert np.max(np.abs(np.diff(cmd[lock - 1:]))) < 0.05 * 400.0
    assert np.ptp(damp[lock + 30:]) > 50.0          # the damper works on the twist after the fade


def test_through_a_shift_the_damping_fades_out_on_the_slip_and_back_in_without_a_step(amt12):
    # the 1 -> 2 of the test above, the law told the clutch's slip from |ω1 − i·ω11|
    p = amt12.replace(gear=1)
    ratios = gear_ratios(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4)
    req = td.manoeuvres.from_knots([0, 0.5, 0.7, 3.0, 3.3, 5.0], [300, 300, 0, 0, 300, 300])
    law = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0, torque_min=-100.0,
                            recovery_time=1.0, recovery_rate=400.0, **SLIP)
    terms = []
    orig = law.update

    def update(t, M_d, w1, w11, gear=None):
        out = orig(t, M_d, w1, w11, gear)
        terms.append((t, gear, law.slipping, law.damping, law.weight, law.reference, out, M_d))
        return out
    law.update = update
    clutch = td.manoeuvres.from_knots([0, 0.7, 0.75, 2.5, 2.8, 5.0], [1, 1, 0, 0, 1, 1])
    _closed(p, law, req, 5.0, 2.0, gear_in=lambda t: 1 if t < 0.9 else 2, clutch_in=clutch)
    t, gear, slipping, damp, weight, ref, cmd, M_d = (np.array(c, float) for c in zip(*terms))
    slipping = slipping.astype(bool)
    s0 = int(np.flatnonzero(slipping)[0])
    lock = s0 + int(np.flatnonzero(~slipping[s0:])[0])
    print(f'slipping from {t[s0]:.2f} s, locked at {t[lock]:.2f} s (gear {gear[lock]:.0f})')
    assert np.all(slipping[s0:lock]) and np.all(~slipping[lock:]) and gear[lock] == 2
    assert np.all(gear[slipping] != 1) or t[s0] < 0.95      # the slip begins at the clutch's opening
    # faded out from its last value, monotone, to zero; the request passes while slipping
    out = damp[s0 - 1:lock]
    assert np.all(np.diff(np.abs(out)) <= 0.0) and out[-1] == 0.0
    assert np.all(ref[s0:lock] == np.clip(M_d[s0:lock], -100.0, 825.0))
    # back in after lock: the weight from 0, no step in the term
    assert np.all(np.diff(weight[lock:]) >= 0.0) and weight[-1] == 1.0
    # (the term at lock is at most weight·k_d·lock_threshold; what follows is the damper on the twist)
    assert damp[lock - 1] == 0.0 and abs(damp[lock]) <= weight[lock] * 100.0 * 1.0 + 1e-12
    assert weight[lock] == pytest.approx(0.01 / 0.3) and np.ptp(damp[lock:]) > 10.0
    # the recovery: the request's rise limited for recovery_time after lock, free after it
    rec = (t[lock:] - t[lock]) < 1.0
    assert np.all(np.diff(ref[lock:][rec]) <= 400.0 * 0.01 + 1e-9)
    assert ref[-1] == 300.0


def test_the_measured_clutch_slip_tells_a_launch_the_twist_estimate_cannot(amt12):
    # the drive's start: engine and truck at rest, the clutch locked, then opened while the engine runs up
    # to idle. On |ω1 − i·ω11| the damper holds the engine below slip_threshold (its term grows with the
    # slip: M_ref/k_d = 4 rad/s here), so the slip never reads as one; the measured slip does.
    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    twist = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0, slip_threshold=15.0, lock_threshold=1.0)
    measured = ComfortControlLaw(ratios=ratios, k_d=100.0, rate_limit=0.0, slip_threshold=0.5, lock_threshold=0.05)
    w = {id(twist): 0.0, id(measured): 0.0}
    for k in range(100):
        t = 0.01 * k
        for law in (twist, measured):
            w1 = w[id(law)]
            m = law.update(t, 400.0, w1, 0.0, 1, clutch_slip=w1 if law is measured and t > 0 else (
                0.0 if law is measured else None))
            w[id(law)] = w1 + 0.01 * m / 4.0        # a free engine, 4 kg·m² (the clutch open)
    assert not twist.slipping and twist.command < 1.0 and w[id(twist)] < 4.1
    assert measured.slipping and measured.command == 400.0 and w[id(measured)] > 90.0
    with pytest.raises(ControllerError, match='clutch_slip'):
        measured.update(2.0, 400.0, 1.0, 0.0, 1, clutch_slip=float('nan'))
    with pytest.raises(ControllerError, match='lock_threshold'):
        ComfortControlLaw(slip_threshold=1.0, lock_threshold=1.0)


# -- the engagement after a gear change matched: the clutch capped, the engine torque brought to the clutch's ---

MATCH = dict(slip_threshold=0.5, lock_threshold=0.05, fade_time=0.3, recovery_time=1.0, recovery_rate=500.0,
             match_gain=10.0, engine_inertia=3.73, clutch_capacity=1300.0)


def _engagement_rows(ratios):
    # in gear 2 at 400 N·m, the gear changing (0), gear 3 engaged with the clutch closing on a slip that
    # decays to lock as the clutch torque rises, then locked: (k, ω1, ω11, request, gear, slip, torque, u)
    rows = []
    for k in range(160):
        w11 = 5.0 + 0.002 * k
        if k < 20:
            gear, slip, torque, u, req = 2, 0.0, 400.0, 1.0, 400.0
        elif k < 60:
            gear, slip, torque, u, req = 0, 0.0, 0.0, 0.0, 0.0
        elif k < 110:
            x = (k - 60) / 50.0
            gear, slip, torque, u, req = 3, 30.0 * (1.0 - x) ** 2, min(1300.0 * x, 400.0), min(2.0 * x, 1.0), 0.0
        else:
            gear, slip, torque, u, req = 3, 0.0, 400.0, 1.0, min(400.0, 20.0 * (k - 110))
        w1 = w11 * ratios[(gear or 3) - 1] + slip
        rows.append((k, float(w1), w11, req, gear, slip, torque, u))
    return rows


def test_a_matched_engagement_caps_the_clutch_and_meets_its_torque_at_lock(amt12):
    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    law = ComfortControlLaw(ratios=ratios, **MATCH)
    out = []
    for k, w1, w11, M, g, slip, torque, u in _engagement_rows(ratios):
        m = law.update(0.01 * k, M, w1, w11, g, clutch_slip=slip, clutch_torque=torque, clutch_request=u)
        out.append((m, law.clutch_command, law.matching, u, torque, slip))
    m, c, matching, u, torque, slip = (np.array(x, float) for x in zip(*out))
    matching = matching.astype(bool)
    assert matching.any() and not matching[:60].any() and not matching[110:].any()
    # the clutch capped at the torque before the change (400 N·m of 1300), the request passed elsewhere
    assert np.all(c[matching] <= 400.0 / 1300.0 + 1e-15) and np.all(c[~matching] == u[~matching])
    # the engine torque is the clutch's less J·k·slip, clamped: it meets the clutch's as the slip decays
    expect = np.clip(torque - 3.73 * 10.0 * slip, 0.0, 825.0)
    assert np.all(m[matching] == expect[matching])
    last = int(np.flatnonzero(matching)[-1])
    assert abs(m[last] - torque[last]) < 0.05 * 400.0
    # after the lock the torque goes to the request at recovery_rate at most either way: no step down to the
    # AMT's ramp, which restarts from zero
    assert abs(m[last + 1] - m[last]) < 0.05 * 400.0
    assert np.all(np.abs(np.diff(m[last + 1:])) <= 500.0 * 0.01 + 1e-9) and m[last + 5] > 300.0
    # without match_gain the law is as before: the engagement not matched, the clutch request passed
    old = ComfortControlLaw(ratios=ratios, **{**MATCH, 'match_gain': 0.0})
    for k, w1, w11, M, g, slip, torque, u in _engagement_rows(ratios):
        old.update(0.01 * k, M, w1, w11, g, clutch_slip=slip, clutch_torque=torque, clutch_request=u)
        assert not old.matching and old.clutch_command == u
    with pytest.raises(ControllerError, match='clutch_torque'):
        law.update(2.0, 0.0, 1.0, 0.0, 3, clutch_slip=0.0, clutch_torque=float('nan'), clutch_request=1.0)
    with pytest.raises(ControllerError, match='match_gain'):
        ComfortControlLaw(match_gain=10.0)


def test_the_node_passes_the_matched_clutch_and_torque_as_the_offline_law_to_the_bit(amt12):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from nodetools import DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, NodeProcess, RosHarness

    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    rows = _engagement_rows(ratios)
    offline = ComfortControlLaw(ratios=ratios, **MATCH)
    stamp = lambda k: (lambda sn: sn[0] + sn[1] * 1e-9)(divmod(k * 10_000_000, 1_000_000_000))  # noqa: E731
    expected, clutch_expected = [], []
    for k, w1, w11, M, g, slip, torque, u in rows:
        expected.append(offline.update(stamp(k), M, w1, w11, g, slip, torque, u))
        clutch_expected.append(offline.clutch_command)
    assert any(c != r[7] for c, r in zip(clutch_expected, rows))    # the clutch was capped somewhere
    params = {'pair_driver': True, 'gearbox_state': True, 'clutch_state': True, 'clutch_command': True,
              'gearbox_i1': list(amt12.gearbox_i1), 'gearbox_i2': list(amt12.gearbox_i2),
              'gearbox_i3': list(amt12.gearbox_i3), 'i4': amt12.i4, **MATCH}
    node = NodeProcess('comfort_controller', params=params).start()
    try:
        with RosHarness('comfort_match_probe') as ros:
            torque_sub = ros.subscribe('/engine/torque', Float64, 1000, keep=lambda m: m.data)
            clutch_sub = ros.subscribe('/clutch/command', Float64, 1000, keep=lambda m: m.data)
            pubs = {name: ros.publisher(topic, kind, 1000) for name, topic, kind in (
                ('state', '/drivetrain/joint_states', JointState), ('driver', '/driver/torque', Float64),
                ('gear', '/drivetrain/gearbox', JointState), ('clutch', '/drivetrain/clutch', JointState),
                ('request', '/driver/clutch', Float64))}
            for p in pubs.values():
                ros.wait_for_subscribers(p, timeout=STARTUP_TIMEOUT_S)
            for k, w1, w11, M, g, slip, torque, u in rows:
                # one sample per answer, as the lockstep simulator (the clutch is depth 1: each one taken first)
                assert torque_sub.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(torque_sub), node.output[-2000:])
                assert clutch_sub.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(clutch_sub), node.output[-2000:])
                pubs['gear'].publish(_stamped(JointState(name=['gear', 'requested'], position=[float(g), 3.0]), k))
                pubs['clutch'].publish(_stamped(JointState(name=['clutch', 'mode'], position=[u, 0.0],
                                                           velocity=[slip, 0.0], effort=[torque, 0.0]), k))
                pubs['request'].publish(Float64(data=u))
                pubs['driver'].publish(Float64(data=M))
                pubs['state'].publish(_stamped(JointState(name=['flywheel', 'wheel'], velocity=[w1, w11]), k))
            assert torque_sub.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S), (len(torque_sub), node.output[-2000:])
            assert clutch_sub.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S), (len(clutch_sub), node.output[-2000:])
            assert torque_sub.snapshot() == expected
            assert clutch_sub.snapshot() == clutch_expected
    finally:
        assert node.stop() == 0, node.output[-2000:]


def test_the_node_refuses_match_gain_without_the_clutch_and_gear_states():
    from nodetools import STARTUP_TIMEOUT_S, NodeProcess

    bad = NodeProcess('comfort_controller', params={'slip_threshold': 0.5, 'lock_threshold': 0.05,
                                                    'match_gain': 10.0}).start()
    assert bad.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    assert bad.output.strip().splitlines()[-1].startswith(
        'comfort_controller: error: match_gain > 0 needs clutch_state, clutch_command and gearbox_state true')


def _upshifts_on_amt12(law, T=14.0):
    """A launch at 80 % pedal and upshifts 1 -> 4 on amt12's hybrid engine with the AMT and ``law`` in the loop
    (the clutch's slip and torque as drivetrain/clutch publishes them with each state); per sample
    (t, gear, slip, clutch torque, engine torque, acceleration) and the AMT's events."""
    from truck_drivetrain.amt import Amt, AmtSensors, AmtSettings
    from truck_drivetrain.run import Run
    from truck_drivetrain.stepper import Stepper

    p = td.load_params(AMT12)
    st = Stepper(p, Run(model='series', duration=T, start_at_rest=True))
    eng, n, spr = st.engine, st.n, st.spr
    amt = Amt(AmtSettings.from_stages(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4))
    slip, torque, rows = 0.0, 0.0, []
    for k in range(int(round(T * 100))):
        t = k * 0.01
        x = eng.z[:2 * n]
        w_e, w_w, ge = float(x[n]), float(x[2 * n - 1]), int(eng.engaged_gear)
        cmd = amt.step(t, AmtSensors(w_e, w_w, 0.0 if t < 1.0 else 0.8, ge))
        m_e = law.update(t, cmd.engine_torque, w_e, w_w, ge, clutch_slip=slip, clutch_torque=torque,
                         clutch_request=cmd.clutch)
        u = np.array([[law.clutch_command if name == 'clutch' else cmd.gear] * spr for name in eng.inputs], float)
        b = eng.run(np.full(spr, m_e), spr, u)
        rows.append((t, ge, slip, torque, m_e, float(b.acceleration[0])))
        slip, torque = float(eng.z[n] - eng.z[n + 1]), float(b.clutch_torque[0, 0])
    return [e for e in amt.events if e.kind == 'upshift' and e.t_end is not None], \
        {c: np.array(v) for c, v in zip(('t', 'gear', 'slip', 'torque', 'M_e', 'a'), zip(*rows))}


def test_on_amt12_the_matched_engagement_locks_without_the_torque_step(amt12):
    # the clutch's lock after each upshift: the torque the clutch carries just before it against the engine's.
    # Without the matching the AMT holds the engine at zero while the clutch closes, so the lock drops the
    # clutch's whole torque (the peak jerk that was left); with it the engine meets the clutch
    ratios = gear_ratios(amt12.gearbox_i1, amt12.gearbox_i2, amt12.gearbox_i3, amt12.i4)
    settings = dict(ratios=ratios, **{k: v for k, v in MATCH.items() if k != 'match_gain'})
    steps, jerk = {}, {}
    for name, gain in (('off', 0.0), ('matched', 10.0)):
        ups, r = _upshifts_on_amt12(ComfortControlLaw(**settings, match_gain=gain))
        assert [e.to_gear for e in ups][:3] == [2, 3, 4]
        steps[name], jerk[name] = [], []
        for e in ups[:3]:
            after = np.flatnonzero((r['t'] >= e.phases['close']) & (r['gear'] == e.to_gear))
            # the lock: the first report of a slip below the law's lock threshold once the new gear is in
            lock = int(after[np.flatnonzero(np.abs(r['slip'][after]) < MATCH['lock_threshold'])[0]])
            before = lock - 1
            steps[name].append((r['torque'][before], r['torque'][before] - r['M_e'][before]))
            sel = (r['t'] >= r['t'][lock] - 0.5) & (r['t'] <= r['t'][lock] + 1.0)
            jerk[name].append(float(np.max(np.abs(np.diff(r['a'][sel]))) / 0.01))
    # (the peak jerk about the lock is printed, not asserted: at this pedal in gears 1-4 what is left of it
    # is the torque cut's and the clutch's torque rise, docs/comfort.md)
    print('clutch torque and its excess over the engine torque before lock (N·m):', steps,
          'peak jerk about the lock (m/s³):', jerk)
    for (m_c, excess) in steps['off']:
        assert m_c > 200.0 and excess > 0.8 * m_c          # the lock takes the whole clutch torque away
    for (m_c, excess) in steps['matched']:
        assert m_c > 200.0 and abs(excess) < 0.25 * m_c    # the engine torque met the clutch's
