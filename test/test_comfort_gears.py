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
