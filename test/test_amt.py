"""The AMT controller (truck_drivetrain.amt): settings, launch, the shift sequence, the strategy.

The plant here is a test's own lumped one (engine inertia, a Coulomb clutch,
the vehicle as one inertia at the wheel, a gearbox that releases below a
torque and engages after a synchronising time): enough to close the loop
on the sequence's events; the real plant's tests are the plant's.
"""
import math
import re
from pathlib import Path

import numpy as np
import pytest

from truck_drivetrain import amt, comfort
from truck_drivetrain.amt import RPM, Amt, AmtError, AmtSensors, AmtSettings

DT = 0.01   # the simulator's default publish period, s


class LumpedTruck:
    """Engine J_e, clutch (capacity C·u, kinetic = static), vehicle J_v at the wheel, gearbox.

    The gearbox releases a gear once |torque through it| < release, then
    reports 0 for ``sync_s`` and engages the requested gear with the input
    shaft at synchronous speed (the synchroniser's work is not modelled).
    """

    def __init__(self, settings, gear=1, v=0.0, engine_rpm=0.0, resistance_nm=600.0, release=50.0,
                 sync_s=0.25, lag=0.05, engage=True, clutch_closed=None):
        self.s = settings
        self.J_e, self.J_v, self.C = 3.73, 18895.0 * 0.5 ** 2, 1300.0
        self.w_w, self.w_e = v / 0.5, engine_rpm * RPM
        self.engaged, self.requested = gear, gear
        self.u = (1.0 if v > 0 else 0.0) if clutch_closed is None else float(clutch_closed)
        self.res, self.release, self.sync_s, self.lag = resistance_nm, release, sync_s, lag
        self.engage = engage
        self._sync_left = 0.0
        self.slip = 0.0
        self.clutch_energy = 0.0

    def step(self, cmd, dt=DT, sub=10):
        if cmd.gear != self.requested:
            self.requested = cmd.gear
        h = dt / sub
        for _ in range(sub):
            self.u += h / self.lag * (cmd.clutch - self.u)
            cap = self.u * self.C
            M = cmd.engine_torque
            res = math.copysign(self.res, self.w_w) if abs(self.w_w) > 1e-3 else min(self.res, 0.0)
            if self.engaged:
                R = self.s.total_ratio(self.engaged)
                w_in = self.w_w * R
                slip = self.w_e - w_in
                J = self.J_e + self.J_v / R ** 2
                # locked if the torque that holds it is within the capacity
                a_lock = (M - res / R) / J
                t_hold = M - self.J_e * a_lock
                if abs(slip) < 1e-2 and abs(t_hold) <= cap:
                    self.w_e += h * a_lock
                    self.w_w = self.w_e / R
                    t_gb = t_hold
                    self.slip = 0.0
                else:
                    tc = cap * (1 if slip > 0 else -1) if abs(slip) >= 1e-2 else t_hold
                    tc = max(-cap, min(cap, tc))
                    self.w_e += h * (M - tc) / self.J_e
                    self.w_w += h * (tc * R - (res if self.w_w > 1e-3 or tc * R > res else 0.0)) / self.J_v
                    self.w_w = max(self.w_w, 0.0)
                    self.clutch_energy += abs(tc * slip) * h
                    t_gb = tc
                    self.slip = slip
                if self.requested != self.engaged and abs(t_gb) < self.release:
                    self.engaged = 0
                    self._sync_left = self.sync_s
            else:
                self.w_e += h * M / self.J_e          # the clutch drives nothing in neutral
                self.w_w += h * (-res) / self.J_v if self.w_w > 1e-3 else 0.0
                self._sync_left -= h
                if self.requested and self._sync_left <= 0 and self.engage:
                    self.engaged = self.requested
            self.w_e = max(self.w_e, 0.0)

    def sensors(self, pedal):
        return AmtSensors(self.w_e, self.w_w, pedal, self.engaged)


def drive(pedal_of_t, T, settings=None, **truck):
    s = settings or AmtSettings()
    c, p = Amt(s), LumpedTruck(s, **truck)
    log = []
    for k in range(int(round(T / DT))):
        t = k * DT
        pedal = pedal_of_t(t, p)
        cmd = c.step(t, p.sensors(pedal))
        log.append((t, cmd, p.w_e, p.w_w, p.engaged, p.slip))
        p.step(cmd)
    return c, p, log


# ---------------------------------------------------------------------------- settings
@pytest.mark.parametrize('kw, words', [
    ({'ratios': ()}, 'ratios is empty'),
    ({'ratios': (3.0, 0.0)}, 'gear 2 has ratio 0.0'),
    ({'ratios': (3.0, 3.5)}, 'not below gear 1'),
    ({'start_gear': 13}, 'start_gear = 13'),
    ({'ramp_down_s': -0.1}, 'ramp_down_s = -0.1 [s]'),
    ({'clutch_open_s': math.nan}, 'clutch_open_s = nan [s]'),
    ({'shift_timeout_s': 0.0}, 'shift_timeout_s = 0.0 [s]; expected > 0'),
    ({'upshift_rpm': 1100.0}, 'band between the shift points'),
    ({'hysteresis_rpm': 260.0}, 'the step from gear 2 to 3'),
    ({'launch_pedal': 1.5}, 'launch_pedal = 1.5'),
    ({'stop_rpm': 950.0}, 'stop_rpm'),
    ({'torque_zero_nm': 900.0}, 'torque_zero_nm'),
    ({'clutchless': 1}, 'clutchless = 1'),
    ({'final_drive': 0.0}, 'final_drive = 0.0'),
    ({'range_ratios': (4.35, 1.0)}, 'range_ratios has 2 entries for 12 gears'),
    ({'range_ratios': (4.35,) * 11 + (0.0,)}, 'range_ratios: gear 12 has ratio 0.0'),
    ({'range_via_neutral': 1}, 'range_via_neutral = 1'),
])
def test_a_bad_setting_is_refused_naming_it(kw, words):
    with pytest.raises(AmtError, match=re.escape(words)):
        AmtSettings(**kw)


def test_every_setting_has_a_unit_and_a_description():
    assert set(amt.settings_fields()) == set(amt.SETTING_UNITS)
    assert all(unit and text for unit, text in amt.SETTING_UNITS.values())


def test_settings_from_the_plants_stage_tables():
    s = AmtSettings.from_stages([1.27, 1.0], [2.7, 2.7], [4.35, 4.35], 2.0, upshift_rpm=1600.0)
    assert s.ratios == pytest.approx((1.27 * 2.7 * 4.35, 2.7 * 4.35))
    assert s.total_ratio(2) == pytest.approx(2.7 * 4.35 * 2.0)
    # the range table says which shifts change the range; without it none does
    assert s.range_ratios == (4.35, 4.35) and s.range_via_neutral and not s.range_change(1, 2)
    assert not AmtSettings().range_ratios and not AmtSettings().range_change(6, 7)
    with pytest.raises(AmtError, match='lengths 2, 1, 2'):
        AmtSettings.from_stages([1.27, 1.0], [2.7], [4.35, 4.35], 2.0)


def test_the_amt12_stage_tables_make_a_valid_12_speed_set():
    # shared/MODEL.md: splitter {1.27, 1.0} x main {2.70, 1.63, 1.0} x range {4.35, 1.0}, gear 1 first
    split = [1.27, 1.0] * 6
    main = [2.7, 2.7, 1.63, 1.63, 1.0, 1.0] * 2
    rng = [4.35] * 6 + [1.0] * 6
    s = AmtSettings.from_stages(split, main, rng, 2.0)
    totals = (14.94, 11.73, 9.04, 7.09, 5.54, 4.35, 3.44, 2.70, 2.08, 1.63, 1.27, 1.00)
    assert s.gears == 12
    assert all(abs(r / t - 1) < 0.005 for r, t in zip(s.ratios, totals))
    for g in range(1, 12):   # every upshift lands inside the band the hysteresis leaves
        assert s.upshift_rpm * s.ratios[g] / s.ratios[g - 1] >= s.downshift_rpm + s.hysteresis_rpm


# ---------------------------------------------------------------------------- bad input
def test_bad_sensor_values_and_time_going_back_are_refused():
    c = Amt()
    with pytest.raises(AmtError, match='pedal = nan'):
        c.step(0.0, AmtSensors(60.0, 0.0, math.nan, 1))
    c.step(0.0, AmtSensors(60.0, 0.0, 0.0, 1))
    with pytest.raises(AmtError, match='time went back from 0.0 s to -0.01 s'):
        c.step(-0.01, AmtSensors(60.0, 0.0, 0.0, 1))
    with pytest.raises(AmtError, match='gear engaged 13'):
        c.step(0.01, AmtSensors(60.0, 0.0, 0.0, 13))
    with pytest.raises(AmtError, match='engine_speed = inf'):
        c.step(0.01, AmtSensors(math.inf, 0.0, 0.0, 1))
    c.reset()
    assert c.step(-1.0, AmtSensors(60.0, 0.0, 0.0, 1)).phase == 'idle'


def test_numpy_numbers_are_numbers():
    c = Amt()
    s = c.settings
    w_w = np.float64(1200 * RPM / s.total_ratio(8))
    cmd = c.step(np.float64(0.0), AmtSensors(w_w * s.total_ratio(8), w_w, np.float64(0.5), np.int64(8)))
    assert cmd.phase == 'drive' and cmd.gear == 8 and type(cmd.gear) is int


def test_the_pedal_is_clamped_to_0_1():
    c = Amt()
    s = c.settings
    w_w = 1200 * RPM / s.total_ratio(8)
    cmd = c.step(0.0, AmtSensors(w_w * s.total_ratio(8), w_w, 1.7, 8))   # moving: drive
    assert cmd.phase == 'drive' and cmd.engine_torque == 825.0


# ---------------------------------------------------------------------------- launch
def test_launch_slips_the_clutch_at_the_held_engine_speed_until_it_locks():
    s = AmtSettings()
    c, p, log = drive(lambda t, p: 0.0 if t < 1.0 else 0.6, 12.0, s, engine_rpm=600.0)
    phases = [cmd.phase for _, cmd, *_ in log]
    first = {ph: phases.index(ph) for ph in ('idle', 'launch', 'lock', 'drive')}
    assert first['idle'] < first['launch'] < first['lock'] < first['drive']
    # idle: the clutch open, the governor at idle speed
    i_l = first['launch']
    assert all(cmd.clutch == 0.0 for _, cmd, *_ in log[:i_l])
    assert log[i_l - 1][2] / RPM == pytest.approx(600.0, abs=20.0)
    # slipping, the engine held at launch_rpm once the law has settled (after 1 s)
    slipping = [(t, we, slip) for t, cmd, we, ww, ge, slip in log[i_l:first['lock']] if t > log[i_l][0] + 1.0]
    assert slipping and all(sl > 0 for _, _, sl in slipping)
    assert all(abs(we / RPM - 1000.0) < 60.0 for _, we, _ in slipping)
    # then locked: slip zero, the engine turns with the wheels at gear 1's ratio, until the first upshift
    driving = [row for row in log[first['drive']:] if row[1].phase == 'drive' and row[4] == 1]
    assert len(driving) > 10
    for t, cmd, we, ww, ge, slip in driving[1:]:
        assert cmd.clutch == 1.0 and slip == 0.0
        assert we == pytest.approx(ww * s.total_ratio(1), rel=1e-9)
    ev = c.events[0]
    assert ev.kind == 'launch' and ev.t_end is not None and 'lock' in ev.phases
    assert p.clutch_energy > 0


def test_at_rest_with_the_clutch_closed_the_governor_waits_for_it_to_open():
    # the plant starts with the clutch closed and the engine stopped: no torque into the wheels
    s = AmtSettings()
    c, p, log = drive(lambda t, p: 0.0, 2.0, s, engine_rpm=0.0, clutch_closed=True, resistance_nm=0.0)
    early = [cmd for t, cmd, *_ in log if t < s.clutch_open_s - 1e-9]
    assert early and all(cmd.engine_torque == s.torque_zero_nm and cmd.clutch == 0.0 for cmd in early)
    # the truck hardly moves: 0.02 rad/s, what the clutch's last 5 % passes (0.3 rad/s without the wait)
    assert p.w_w < 0.03
    assert log[-1][2] / RPM == pytest.approx(s.idle_rpm, abs=10)  # the engine is at idle


def test_a_launch_abandoned_returns_to_idle_and_says_so():
    c, p, log = drive(lambda t, p: 0.5 if 1.0 <= t < 1.5 else 0.0, 3.0, engine_rpm=600.0)
    assert log[-1][1].phase == 'idle' and log[-1][1].clutch == 0.0
    assert any('launch abandoned' in f for f in c.faults)


# ---------------------------------------------------------------------------- shifts
def _shifts(c):
    return [e for e in c.events if e.kind in ('upshift', 'downshift')]


def test_full_pedal_upshifts_through_the_sequence_with_at_least_the_interval_between():
    s = AmtSettings()
    c, p, log = drive(lambda t, p: 1.0, 60.0, s, engine_rpm=600.0, resistance_nm=300.0)
    ups = _shifts(c)
    assert len(ups) >= 4 and all(e.kind == 'upshift' for e in ups)
    assert [e.to_gear for e in ups] == list(range(2, 2 + len(ups)))
    for e in ups:
        assert list(e.phases) == ['ramp_down', 'open', 'select', 'close', 'ramp_up']
        assert e.t_end is not None and not e.faults
    for a, b in zip(ups, ups[1:]):
        assert b.t_start - a.t_end >= s.min_shift_interval_s - 1e-9
    # within a shift: torque at zero while the clutch is open, gear requested only after the ramp
    for t, cmd, *_ in log:
        if cmd.phase in ('open', 'close'):
            assert cmd.engine_torque == s.torque_zero_nm
        if cmd.phase == 'open':
            assert cmd.clutch == 0.0
    for e in ups:
        at_ramp = [cmd for t, cmd, *_ in log if t == e.t_start][0]
        assert at_ramp.gear == e.to_gear      # requested at the decision (the plant waits for the torque)
        # the shift points: the decision above upshift_rpm on the (filtered) wheel speed
        w_w = [ww for t, cmd, we, ww, *_ in log if t == e.t_start][0]
        assert w_w * s.total_ratio(e.from_gear) / RPM > s.upshift_rpm - 30.0


def test_the_torque_interruption_is_ramp_down_open_select_close_ramp_up():
    s = AmtSettings(ramp_down_s=0.2, clutch_open_s=0.1, clutch_close_s=0.3, ramp_up_s=0.4)
    c, p, log = drive(lambda t, p: 1.0, 30.0, s, engine_rpm=600.0, resistance_nm=300.0)
    e = _shifts(c)[0]
    ph = e.phases
    assert ph['open'] - ph['ramp_down'] == pytest.approx(0.2, abs=DT + 1e-9)
    assert ph['select'] - ph['open'] == pytest.approx(0.1, abs=DT + 1e-9)
    assert ph['ramp_up'] - ph['close'] == pytest.approx(0.3, abs=DT + 1e-9)
    assert e.t_end - ph['ramp_up'] == pytest.approx(0.4, abs=DT + 1e-9)
    # the ramps are linear from the driver's torque to zero and back
    ramp = [(t, cmd.engine_torque) for t, cmd, *_ in log if cmd.phase == 'ramp_down' and e.t_start <= t]
    t0 = ramp[0][0]
    assert all(M == pytest.approx(825.0 * (1 - (t - t0) / 0.2)) for t, M in ramp[:5])


def test_a_clutchless_shift_keeps_the_clutch_closed_at_zero_torque():
    s = AmtSettings(clutchless=True)
    c, p, log = drive(lambda t, p: 1.0, 40.0, s, engine_rpm=600.0, resistance_nm=300.0)
    ups = _shifts(c)
    assert len(ups) >= 3
    for e in ups:
        assert list(e.phases) == ['ramp_down', 'select', 'ramp_up']
    t0 = ups[0].t_start
    assert all(cmd.clutch == 1.0 for t, cmd, *_ in log if t >= t0)
    # no torque while the gear changes: it would pass the old gear and hold it in
    assert all(cmd.engine_torque == s.torque_zero_nm for t, cmd, *_ in log if cmd.phase == 'select')


def test_a_shift_under_load_waits_and_says_so_once():
    s = AmtSettings(shift_timeout_s=1.0)
    # a gearbox that never engages the new gear: the AMT waits, reports once, holds the clutch open
    c, p, log = drive(lambda t, p: 1.0, 30.0, s, engine_rpm=600.0, resistance_nm=300.0, engage=False)
    ups = _shifts(c)
    assert len(ups) == 1 and ups[0].t_end is None
    assert len(c.faults) == 1 and 'not engaged 1 s after' in c.faults[0] and 'still waiting' in c.faults[0]
    assert log[-1][1].phase == 'select' and log[-1][1].clutch == 0.0


def test_without_gear_feedback_it_never_shifts():
    s = AmtSettings()
    c = Amt(s)
    for k in range(2000):
        cmd = c.step(k * DT, AmtSensors(2000 * RPM, 2000 * RPM / s.total_ratio(1), 1.0, None))
    assert cmd.gear == 1 and cmd.phase == 'drive' and not _shifts(c)


AMT12_STAGES = ([1.27, 1.0] * 6, [2.7, 2.7, 1.63, 1.63, 1.0, 1.0] * 2, [4.35] * 6 + [1.0] * 6)


def _range_change_inputs(n=400, free_at=140):
    """Open-loop samples through the upshift point of gear 6 on amt12's tables: speeds, pedal, the
    gear engaged and the main stage's flag (free from sample ``free_at``, engaged again with gear 7)."""
    s = AmtSettings.from_stages(*AMT12_STAGES, 2.0)
    rows = []
    for k in range(n):
        rpm6 = 1300.0 + 2.0 * k                     # crosses 1500 rpm at k = 100
        w_w = rpm6 * RPM / s.total_ratio(6)
        engaged = 6 if k < 105 else (0 if k < 250 else 7)
        main = not (free_at <= k < 240)
        w_e = w_w * s.total_ratio(engaged or 6)
        rows.append((k, w_e, w_w, 0.4 + 0.001 * k, engaged, main))
    return s, rows


def test_a_range_upshift_requests_neutral_and_the_new_gear_once_the_main_stage_is_free():
    s, rows = _range_change_inputs()
    c = Amt(s)
    gears = [c.step(k * DT, AmtSensors(w_e, w_w, p, g, m)).gear for k, w_e, w_w, p, g, m in rows]
    e = _shifts(c)[0]
    k0 = int(round(e.t_start / DT))
    assert (e.from_gear, e.to_gear) == (6, 7) and gears[k0 - 1] == 6
    assert set(gears[k0:140]) == {0}                 # neutral asked for from the shift's start ...
    assert set(gears[140:]) == {7}                   # ... the new gear from the first free report on
    assert e.t_neutral == pytest.approx(140 * DT) and e.t_end is not None
    # without the stage report (None) or with range_via_neutral off: straight to the new gear
    for settings, flag in ((s, None), (AmtSettings.from_stages(*AMT12_STAGES, 2.0, range_via_neutral=False), 1)):
        c = Amt(settings)
        direct = [c.step(k * DT, AmtSensors(w_e, w_w, p, g, m if flag else None)).gear
                  for k, w_e, w_w, p, g, m in rows]
        assert 0 not in direct and direct[k0:] == [7] * (len(rows) - k0)
        assert _shifts(c)[0].t_neutral is None
    # a downshift across the range (7 -> 6, braking at the coast torque) goes straight too: every
    # stage releases at once there, while neutral would keep the splitter, and the engine, on the main
    down = []
    c = Amt(s)
    for k in range(300):
        w_w = (1000.0 - 1.0 * k) * RPM / s.total_ratio(7)     # crosses 900 rpm in 7th at k = 100
        engaged = 7 if k < 105 else (0 if k < 200 else 6)
        down.append(c.step(k * DT, AmtSensors(w_w * s.total_ratio(engaged or 7), w_w, 0.0, engaged,
                                              not 110 <= k < 190)).gear)
    e = _shifts(c)[0]
    assert (e.kind, e.from_gear, e.to_gear) == ('downshift', 7, 6) and s.range_change(7, 6)
    assert e.t_end is not None and e.t_neutral is None
    assert 0 not in down and set(down[int(round(e.t_start / DT)):]) == {6}
    with pytest.raises(AmtError, match='main stage engaged nan'):
        Amt(s).step(0.0, AmtSensors(100.0, 5.0, 0.5, 6, math.nan))


def _hover(centre_rpm, gear, T=30.0, amp=15.0, period=0.7, s=None):
    """Wheel speed hovering ±amp rpm (engine, in ``gear``) about a shift point; an ideal gearbox."""
    s = s or AmtSettings()
    c = Amt(s)
    engaged, req, t_req = gear, gear, 0.0
    gears = []
    for k in range(int(T / DT)):
        t = k * DT
        n = centre_rpm + amp * math.sin(2 * math.pi * t / period)
        w_w = n * RPM / s.total_ratio(gear)
        ratio = s.total_ratio(engaged) if engaged else s.total_ratio(req)
        cmd = c.step(t, AmtSensors(w_w * ratio, w_w, 0.5, engaged))
        if cmd.gear != req:
            req, t_req, engaged = cmd.gear, t, 0
        if engaged == 0 and t - t_req > 0.3:
            engaged = req
        gears.append(engaged)
    return c, gears


@pytest.mark.parametrize('point', ['upshift', 'downshift'])
def test_a_speed_hovering_at_a_shift_point_shifts_once_and_does_not_hunt(point):
    s = AmtSettings()
    if point == 'upshift':
        c, gears = _hover(s.upshift_rpm, 6, s=s)
        expected = 7
    else:
        c, gears = _hover(s.downshift_rpm, 6, s=s)
        expected = 5
    shifts = _shifts(c)
    assert len(shifts) == 1 and shifts[0].to_gear == expected and gears[-1] == expected


def test_hunting_is_what_the_hysteresis_prevents():
    # The same hover with a ratio step that lands the new gear inside the opposite band is refused
    with pytest.raises(AmtError, match='the step from gear'):
        AmtSettings(ratios=(2.0, 1.2), upshift_rpm=1500.0, downshift_rpm=1000.0, hysteresis_rpm=100.0,
                    launch_rpm=1000.0)


def test_slowing_down_shifts_down_then_opens_the_clutch_and_selects_the_start_gear():
    s = AmtSettings()
    # cruising in gear 8 at 1200 rpm, pedal off, a strong resistance (a brake)
    w_w = 1200 * RPM / s.total_ratio(8)
    c, p, log = drive(lambda t, p: 0.0, 40.0, s, gear=8, v=w_w * 0.5, engine_rpm=1200.0,
                      resistance_nm=6000.0)
    downs = _shifts(c)
    assert downs and all(e.kind == 'downshift' for e in downs)
    assert [e.to_gear for e in downs] == list(range(7, 7 - len(downs), -1))
    last = log[-1][1]
    assert last.phase == 'idle' and last.clutch == 0.0 and last.gear == s.start_gear
    assert p.w_w == pytest.approx(0.0, abs=1e-9)


def test_the_commands_are_the_same_twice_to_the_bit():
    runs = [drive(lambda t, p: min(1.0, 0.1 * t), 25.0, engine_rpm=600.0)[2] for _ in range(2)]
    a = [(cmd.engine_torque, cmd.clutch, cmd.gear, cmd.phase) for _, cmd, *_ in runs[0]]
    b = [(cmd.engine_torque, cmd.clutch, cmd.gear, cmd.phase) for _, cmd, *_ in runs[1]]
    assert a == b


# ---------------------------------------------------------------------------- the node, over DDS
# What waits for the plant: the same loop with the simulator's drivetrain/gearbox and clutch
# topics (a launch that locks, shifts through the gears) is the drive's end-to-end test, written
# once the simulator publishes them (docs/drivetrain_control.md).
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Int32  # noqa: E402

from nodetools import (DISCOVERY_TIMEOUT_S, STARTUP_TIMEOUT_S, NodeProcess, RosHarness,  # noqa: E402
                       SimulatorProcess, probe_node)


def _speeds(k, w_e, w_w):
    m = JointState(name=['wheel', 'flywheel'], velocity=[w_w, w_e])
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
    return m


def _gear_report(k, engaged, requested):
    m = JointState(name=['gear', 'requested'], position=[float(engaged), float(requested)])
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
    return m


def _scripted_inputs(n=400):
    """Open-loop inputs through an upshift point of gear 6: speeds, pedal and gear reports."""
    s = AmtSettings()
    rows = []
    for k in range(n):
        rpm6 = 1300.0 + 2.0 * k                     # crosses 1500 rpm at k = 100
        w_w = rpm6 * RPM / s.total_ratio(6)
        engaged = 6 if k < 150 else (0 if k < 200 else 7)
        w_e = w_w * s.total_ratio(engaged or 6)
        rows.append((k, w_e, w_w, 0.4 + 0.001 * k, engaged, 6 if k < 120 else 7))
    return rows


def _stamp_s(k: int) -> float:
    """The node's time of sample k at 100 Hz: the stamp's sec + nanosec·1e-9, the same float here."""
    sec, nanosec = divmod(k * 10_000_000, 1_000_000_000)
    return sec + nanosec * 1e-9


def _probe_amt(ros):
    """amt_controller's outputs (torque, clutch, gear) collected, and publishers of its inputs
    (speeds, pedal, gear report), all matched with the node."""
    got, pubs = probe_node(ros, {'/engine/torque': Float64, '/clutch/command': Float64,
                                 '/gearbox/command': Int32},
                           {'/sensors/speeds': JointState, '/driver/pedal': Float64,
                            '/drivetrain/gearbox': JointState})
    return tuple(got.values()), tuple(pubs.values())


def test_amt_controller_answers_each_sample_as_the_offline_amt_does_to_the_bit():
    rows = _scripted_inputs()
    offline = Amt(AmtSettings())
    expected = [offline.step(_stamp_s(k), AmtSensors(w_e, w_w, p, g)) for k, w_e, w_w, p, g, _ in rows]
    assert {'ramp_down', 'open', 'select', 'close'} <= {c.phase for c in expected}   # a shift in it
    node = NodeProcess('amt_controller', params={'pair_inputs': True, 'gearbox_state': True}).start()
    try:
        with RosHarness('amt_probe') as ros:
            (torque, clutch, gear), (p_speeds, p_pedal, p_gear) = _probe_amt(ros)
            for k, w_e, w_w, pedal, engaged, requested in rows:
                # one sample per answer, as a lockstep simulator does (no burst for the queues)
                assert torque.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(torque), node.output[-2000:])
                p_gear.publish(_gear_report(k, engaged, requested))
                p_pedal.publish(Float64(data=pedal))
                p_speeds.publish(_speeds(k, w_e, w_w))
            assert torque.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S), (len(torque), node.output[-2000:])
            assert clutch.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S)
            assert gear.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S)
            assert torque.snapshot() == [c.engine_torque for c in expected]
            assert clutch.snapshot() == [c.clutch for c in expected]
            assert gear.snapshot() == [c.gear for c in expected]
    finally:
        assert node.stop() == 0, node.output[-2000:]
    assert 'select' in node.output and 'ramp_down' in node.output   # phase changes are logged


def test_amt_controller_takes_the_main_stage_flag_for_a_range_change_via_neutral():
    s, rows = _range_change_inputs()
    offline = Amt(s)
    expected = [offline.step(_stamp_s(k), AmtSensors(w_e, w_w, p, g, m)).gear for k, w_e, w_w, p, g, m in rows]
    assert 0 in expected and expected[-1] == 7       # the neutral request is in it
    i1, i2, i3 = AMT12_STAGES
    node = NodeProcess('amt_controller', params={'pair_inputs': True, 'gearbox_state': True, 'gearbox_i1': i1,
                                                 'gearbox_i2': i2, 'gearbox_i3': i3, 'i4': 2.0}).start()
    try:
        with RosHarness('amt_probe_range') as ros:
            (torque, _, gear), (p_speeds, p_pedal, p_gear) = _probe_amt(ros)
            for k, w_e, w_w, pedal, engaged, main in rows:
                assert torque.wait_for(k, timeout=DISCOVERY_TIMEOUT_S), (k, len(torque), node.output[-2000:])
                m = JointState(name=['gear', 'requested', 'splitter', 'main', 'range'],
                               position=[float(engaged), 0.0, 1.0, float(main), 1.0])
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 10_000_000, 1_000_000_000)
                p_gear.publish(m)
                p_pedal.publish(Float64(data=pedal))
                p_speeds.publish(_speeds(k, w_e, w_w))
            assert gear.wait_for(len(rows), timeout=DISCOVERY_TIMEOUT_S), (len(gear), node.output[-2000:])
            assert gear.snapshot() == expected
    finally:
        assert node.stop() == 0, node.output[-2000:]
    assert 'range changes via neutral' in node.output


@pytest.mark.parametrize('params, words', [
    ({'upshift_rpm': 1100.0}, 'amt_controller: error: AMT settings downshift_rpm + hysteresis_rpm'),
    ({'ramp_up_s': -1.0}, "amt_controller: error: AMT setting ramp_up_s = -1.0 [s]"),
    ({'gearbox_i1': [1.27, 1.0], 'gearbox_i2': [2.7], 'gearbox_i3': [4.35, 4.35]},
     'amt_controller: error: gearbox tables of lengths 2, 1, 2'),
    ({'ratios': [3.0, 4.0]}, 'amt_controller: error: AMT setting ratios: gear 2 (4.0) is not below gear 1'),
])
def test_amt_controller_bad_parameters_exit_2_in_one_line(params, words):
    node = NodeProcess('amt_controller', params=params).start()
    assert node.wait_exit(timeout=STARTUP_TIMEOUT_S) == 2
    assert node.output.strip().splitlines()[-1].startswith(words), node.output


def _lockstep_loop(path):
    """Today's simulator (no clutch, no gearbox) in lockstep with the driver and the AMT."""
    remap = {'sensors/speeds': 'drivetrain/joint_states'}
    sim = SimulatorProcess(params={'model': 'series', 'clock_mode': 'lockstep', 'duration': 3.0,
                                   'record_path': str(path)})
    nodes = [NodeProcess('driver', params={'pair_inputs': True, 'gearbox_state': False}, remaps=remap),
             NodeProcess('amt_controller', params={'pair_inputs': True, 'gearbox_state': False},
                         remaps=remap)]
    for n in (*nodes, sim):
        n.start()
    try:
        rc = sim.wait_exit(timeout=STARTUP_TIMEOUT_S + 120)
    finally:
        codes = [n.stop() for n in nodes] + [sim.stop()]
    assert rc == 0 and codes == [0, 0, 0], '\n'.join(n.output[-1500:] for n in (*nodes, sim))
    from truck_drivetrain.recording import read_signal
    return read_signal(path, '/engine/torque'), read_signal(path, '/drivetrain/joint_states:velocity[flywheel]')


def test_the_lockstep_loop_with_the_simulator_answers_every_tick_the_same_twice(tmp_path):
    (cmd1, w1), (cmd2, w2) = _lockstep_loop(tmp_path / 'a.mcap'), _lockstep_loop(tmp_path / 'b.mcap')
    assert len(cmd1.values) == 300                    # one command per tick, none lost
    assert np.array_equal(cmd1.values, cmd2.values) and np.array_equal(w1.values, w2.values)
    # idle at rest: the governor's torque, within the AMT's limits
    assert np.all((cmd1.values >= 0.0) & (cmd1.values <= 825.0))


def test_the_drive_launch_file_starts_nodes_that_declare_what_it_sets():
    """launch/drive.launch.py read with test_launch's ast reader (launch_ros is not on PyPI) and
    checked against the running nodes' parameters (ListParameters over DDS)."""
    import importlib
    from pathlib import Path

    from rcl_interfaces.srv import ListParameters
    from test_launch import launch_file_facts

    from truck_drivetrain.nodes.registry import EXECUTABLES

    facts = launch_file_facts(Path(__file__).resolve().parents[1] / 'launch' / 'drive.launch.py')
    assert facts['configurations'] == set(facts['arguments']) == {
        'profile', 'comfort', 'clock_mode', 'record_path', 'params_file', 'duration'}
    nodes = facts['nodes']
    assert sorted({n['executable'] for n in nodes}) == sorted(
        ['simulator', 'comfort_monitor', 'driver', 'comfort_controller', 'amt_controller'])
    assert all(n['package'] == 'truck_drivetrain' and n['executable'] in EXECUTABLES for n in nodes)
    amt_remaps = [n['remaps'] for n in nodes if n['executable'] == 'amt_controller']
    assert {} in amt_remaps and {'engine/torque': 'driver/torque', 'clutch/command': 'driver/clutch'} in amt_remaps
    procs = []
    try:
        for executable in sorted({n['executable'] for n in nodes}):
            module = importlib.import_module(f'truck_drivetrain.nodes.{executable}')
            params = {'clock_mode': 'lockstep'} if executable == 'simulator' else None
            procs.append((module.NODE_NAME, executable, NodeProcess(executable, params=params).start()))
        for n in nodes:   # each node keeps its own name
            assert n['name'] == next(name for name, ex, _ in procs if ex == n['executable'])
        with RosHarness('drive_launch_params') as ros:
            for node_name, executable, proc in procs:
                reply = ros.call(ListParameters, f'/{node_name}/list_parameters', timeout=STARTUP_TIMEOUT_S)
                declared = set(reply.result.names)
                for n in nodes:
                    if n['executable'] == executable:
                        missing = n['parameters'] - declared
                        assert not missing, f'drive.launch.py sets {sorted(missing)} on {executable}'
    finally:
        for _, _, proc in procs:
            proc.stop()


# ---------------------------------------------------------------------------- on the amt12 plant, offline
# The AMT (and the driver) closed on the plant's hybrid engine, 10 ms at a time, without DDS: the
# sensors are the true flywheel and wheel speeds, the gear is the engine's engaged_gear.
CONFIG_AMT12 = Path(__file__).resolve().parents[1] / 'config' / 'amt12.yaml'


def _on_amt12(T, pedal_of, settings_kw=None, driver=None, stage_report=False):
    from truck_drivetrain.params import load_params
    from truck_drivetrain.run import Run
    from truck_drivetrain.stepper import Stepper

    p = load_params(CONFIG_AMT12)
    st = Stepper(p, Run(model='series', duration=T, start_at_rest=True))
    eng, n, spr = st.engine, st.n, st.spr
    assert set(eng.inputs) == {'clutch', 'gear'}
    amt = Amt(AmtSettings.from_stages(p.gearbox_i1, p.gearbox_i2, p.gearbox_i3, p.i4, **(settings_kw or {})))
    x = eng.z[:2 * n].copy()
    rows = []
    for k in range(int(round(T * 100))):
        t = k * 0.01
        w_e, w_d, w_w = float(x[n]), float(x[n + 1]), float(x[2 * n - 1])
        ge = int(eng.engaged_gear)
        pedal = driver.step(t, w_w, ge == 0 and amt.target != 0).pedal if driver else pedal_of(t)
        # the main stage's flag of drivetrain/gearbox with this state (stage_report), else none
        main = bool(st.gearbox_state()[2][1]) if stage_report else None
        cmd = amt.step(t, AmtSensors(w_e, w_w, pedal, ge, main))
        u = np.array([[cmd.clutch if name == 'clutch' else cmd.gear] * spr for name in eng.inputs], float)
        b = eng.run(np.full(spr, cmd.engine_torque), spr, u)
        rows.append((t, ge, cmd.gear, w_e, w_w, w_e - w_d, float(b.acceleration[0]),
                     float(b.clutch_torque[0, 0]), cmd.engine_torque, cmd.clutch, cmd.phase, pedal, main))
        x = eng.z[:2 * n].copy()
    cols = ('t', 'gear', 'requested', 'w_e', 'w_w', 'slip', 'a', 'clutch_torque', 'M_e', 'u', 'phase', 'pedal',
            'main')
    return amt, {c: np.array([r[i] for r in rows]) for i, c in enumerate(cols)}


@pytest.fixture(scope='module')
def amt12_launch():
    return _on_amt12(14.0, lambda t: 0.0 if t < 1.0 else 0.8)


def test_on_amt12_a_launch_from_rest_slips_the_clutch_then_locks(amt12_launch):
    amt, r = amt12_launch
    s = amt.settings
    launch = amt.events[0]
    assert launch.kind == 'launch' and launch.t_end is not None and not launch.faults
    t_lock = launch.phases['lock']
    slipping = (r['t'] > launch.t_start + 0.5) & (r['t'] < t_lock)
    assert np.all(r['slip'][slipping] > 0)                                   # it slips ...
    assert np.all(np.abs(r['w_e'][slipping] / RPM - s.launch_rpm) < 60.0)    # ... at the held engine speed
    locked = (r['t'] > launch.t_end) & (r['t'] < amt.events[1].t_start)
    assert locked.sum() > 20 and np.all(np.abs(r['slip'][locked]) < 1e-6)    # then it locks
    # and the engine turns with the wheels at gear 1's ratio (the shuffle's twist aside)
    ratio = r['w_e'][locked].mean() / r['w_w'][locked].mean()
    assert ratio == pytest.approx(s.total_ratio(1), rel=0.01)


def test_on_amt12_the_upshifts_go_through_the_sequence_and_engage(amt12_launch):
    amt, r = amt12_launch
    ups = [e for e in amt.events if e.kind == 'upshift' and e.t_end is not None]
    assert [e.to_gear for e in ups][:3] == [2, 3, 4] and not any(e.faults for e in ups)
    for e in ups:
        assert list(e.phases) == ['ramp_down', 'open', 'select', 'close', 'ramp_up']
        after = (r['t'] > e.t_end) & (r['t'] < e.t_end + 0.5)
        assert np.all(r['gear'][after] == e.to_gear) and np.all(np.abs(r['slip'][after]) < 1e-6)
    for a, b in zip(ups, ups[1:]):
        assert b.t_start - a.t_end >= amt.settings.min_shift_interval_s - 1e-9
    rows = comfort.shift_metrics(r['t'], r['gear'], r['w_e'], r['w_w'], r['a'], requested=r['requested'],
                                 clutch_slip=r['slip'], clutch_torque=r['clutch_torque'])
    assert [x['kind'] for x in rows[:4]] == ['launch', 'upshift', 'upshift', 'upshift']
    assert all(x['complete'] and x['clutch_energy_j'] > 0 and x['peak_jerk'] > 0 for x in rows[:4])


def test_on_amt12_a_clutchless_upshift_keeps_the_clutch_closed():
    amt, r = _on_amt12(8.0, lambda t: 0.0 if t < 1.0 else 0.8, {'clutchless': True})
    up = next(e for e in amt.events if e.kind == 'upshift')
    assert up.t_end is not None and list(up.phases) == ['ramp_down', 'select', 'ramp_up']
    during = (r['t'] >= up.t_start) & (r['t'] <= up.t_end)
    assert np.all(r['u'][during] == 1.0) and r['gear'][r['t'] > up.t_end][0] == 2


def test_on_amt12_the_driver_follows_the_builtin_drive_within_1_kmh_rms_outside_the_shifts():
    from truck_drivetrain.driver import Driver, builtin_drive
    prof = builtin_drive()
    amt, r = _on_amt12(120.0, None, driver=Driver(prof))
    ref = np.array([prof.speed(t) for t in r['t']])
    outside = r['gear'] != 0
    from truck_drivetrain.params import load_params
    err_kmh = (ref - r['w_w'] * load_params(CONFIG_AMT12).r_d)[outside] * 3.6
    assert math.sqrt(np.mean(err_kmh ** 2)) < 1.0
    assert r['gear'][-1] >= 9 and [e.kind for e in amt.events][0] == 'launch'


def test_on_amt12_a_range_change_goes_via_neutral_and_a_splitter_shift_does_not():
    amt, r = _on_amt12(27.5, lambda t: 0.0 if t < 1.0 else 0.8, stage_report=True)
    ups = [e for e in amt.events if e.kind == 'upshift']
    assert [(e.from_gear, e.to_gear) for e in ups] == [(g, g + 1) for g in range(1, 7)]
    assert all(e.t_end is not None for e in ups)
    for e in ups:
        during = (r['t'] >= e.t_start) & (r['t'] <= e.t_end)
        if amt.settings.range_change(e.from_gear, e.to_gear):   # 6 -> 7
            k0 = int(np.flatnonzero(during)[0])
            k7 = int(np.flatnonzero(during & (r['requested'] == e.to_gear))[0])
            # gear 0 asked for from the start; the main stage reported engaged till the new gear is
            assert np.all(r['requested'][k0:k7] == 0) and np.all(r['main'][k0:k7])
            assert not r['main'][k7] and e.t_neutral == r['t'][k7]   # asked for on the first free report
            assert np.all(r['requested'][k7:][r['t'][k7:] <= e.t_end] == e.to_gear)
        else:     # the splitter or the main box only: straight to the new gear, never neutral
            assert np.all(r['requested'][during] == e.to_gear) and e.t_neutral is None
        after = (r['t'] > e.t_end) & (r['t'] < e.t_end + 0.5)
        assert np.all(r['gear'][after] == e.to_gear) and np.all(np.abs(r['slip'][after]) < 1e-6)
    rows = comfort.shift_metrics(r['t'], r['gear'], r['w_e'], r['w_w'], r['a'], requested=r['requested'],
                                 clutch_slip=r['slip'], clutch_torque=r['clutch_torque'])
    # the shift 6 -> 0 -> 7 is one upshift 6 -> 7 from the request of neutral
    six = [x for x in rows if x['from_gear'] == 6]
    assert len(six) == 1 and six[0]['to_gear'] == 7 and six[0]['complete']
    assert six[0]['t_start'] == pytest.approx(ups[-1].t_start)
