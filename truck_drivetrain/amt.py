"""An automated manual transmission's controller (AMT): shift sequence, shift strategy, launch. No ROS.

What a truck's transmission control unit does with what it has: the engine
speed ω_e and the wheel speed ω_w (toothed-wheel sensors, rad/s), the gear
the gearbox reports engaged (0 while it changes), and the driver's pedal
(0..1, read as a torque request). Each call of :meth:`Amt.step` takes
those at time t and returns the three commands of the plant (shared/MODEL.md,
"The clutch and the gearbox"): the engine torque (N·m), the clutch
engagement (0 open … 1 closed) and the requested gear. Plain float
arithmetic on the inputs only: the same inputs give the same commands, to
the bit.

Phases (``AmtCommands.phase``)::

    idle ──pedal──▶ launch ──slip < lock──▶ lock ──▶ drive
                                                   │   ▲
          ┌─────────────── shift point ────────────┘   │
          ▼                                            │
    ramp_down ─▶ open ─▶ select ─(gear engaged)─▶ close ─▶ ramp_up
       (clutchless: ramp_down ─▶ select ─▶ ramp_up, the clutch held closed)

* **ramp_down**: the torque falls linearly from the driver's to
  ``torque_zero_nm`` (the level at which the gearbox may release, below the
  plant's ``shift_release_torque``) in ``ramp_down_s``;
* **open**: the clutch command goes to 0 and is held ``clutch_open_s``
  (the actuator's lag; the torque stays at zero);
* **select**: the new gear is requested and awaited; meanwhile an engine
  speed governor (PI, clamped to [``torque_min_nm``, ``torque_max_nm``])
  brings the engine towards the new gear's synchronous speed
  ω_w·i_g'·i4, so the clutch closes with little slip (clutchless: the
  torque is held at zero, since the engine is on the gearbox input and any
  torque would hold the old gear in; the synchroniser brings the engine to
  the new speed). ``shift_timeout_s`` without the gear
  is reported as a fault (once) and the wait goes on: the plant waits for
  the torque to fall below its release torque, so a shift is never forced;
* **close**: the clutch command rises linearly from 0 to 1 in
  ``clutch_close_s``, the torque at zero;
* **ramp_up**: the torque rises linearly from zero to the driver's request
  in ``ramp_up_s``; the shift ends.

An upshift that changes the range (the range stage's ratio differs between
the two gears, ``range_ratios``) goes via neutral with
``range_via_neutral``: gear 0 is
requested at the shift's start (the plant frees the main stage once the
torque through it is below its release torque, and stops there), and the
new gear only once the gearbox reports the main stage free
(``AmtSensors.main_engaged`` False). The range stage then changes with the
main box empty: it carries no more than the main box's output shaft, its
synchroniser has only that to turn, and the main stage cannot be held in
by it (a plant that frees the range stage first would otherwise drive the
still meshed main stage through it). Without the stage report
(``main_engaged`` None) the new gear is requested at once, and so it is in
a downshift: braking at the coast torque every stage releases at once
(the splitter first, which frees the engine side), while neutral alone
keeps the splitter in and the engine's deceleration on the main stage
(7 → 6 on the built-in drive: 2.22 s via neutral against 1.75 s).

Strategy (on the wheel speed, low-passed with ``speed_filter_s``, which in
the engaged gear g gives the engine speed n_g = ω_w·i_g·i4 without the
shuffle's ripple): upshift when n_g > ``upshift_rpm`` and the next gear's
n_{g+1} ≥ ``downshift_rpm`` + ``hysteresis_rpm``; downshift when n_g <
``downshift_rpm`` and n_{g−1} ≤ ``upshift_rpm`` − ``hysteresis_rpm``; never
within ``min_shift_interval_s`` of the end of the last shift (VECTO's 2 s).
Each shift lands at least the hysteresis away from the opposite shift
point, so a speed that hovers at a shift point shifts once, not back and
forth (test/test_amt.py). :class:`AmtSettings` refuses shift points that a
ratio step would make unreachable.

Launch: from rest (the clutch open in ``idle``, the engine at ``idle_rpm``
by the governor, which waits ``clutch_open_s`` on entering ``idle`` for the
clutch to open: the plant's starts closed), a pedal of at least ``launch_pedal`` starts the launch:
the engine torque is the driver's and the clutch engagement is a PI law on
the engine speed (engaging more when the engine runs above ``launch_rpm``,
less below), with the feedforward u = M_e / ``clutch_torque_nm`` (the
engagement whose friction torque balances the engine's). The clutch slips
at a held engine speed until the slip estimated from the sensors,
ω_e − ω_w·i_g·i4, is below ``lock_slip_rpm``; then it closes in
``clutch_close_s`` (phase ``lock``) and the truck drives. Coming to a stop,
the clutch opens when the engine speed in gear would fall below
``stop_rpm``, and the AMT selects ``start_gear`` for the next launch.

Without gear feedback (``AmtSensors.gear_engaged`` None: a plant with a
fixed ratio) the AMT never shifts; it launches and drives in its gear.

Units: s, N·m, rad/s, rpm (shift points, as truck people give them).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

from .errors import TruckDrivetrainError

__all__ = ['AmtError', 'AmtSettings', 'AmtSensors', 'AmtCommands', 'ShiftEvent', 'Amt',
           'PHASES', 'RPM', 'SETTING_UNITS', 'settings_fields']

#: rad/s per rpm
RPM = 2.0 * math.pi / 60.0
#: Every phase :meth:`Amt.step` reports, in the order a launch and a shift pass them.
PHASES = ('idle', 'launch', 'lock', 'drive', 'ramp_down', 'open', 'select', 'close', 'ramp_up')


class AmtError(TruckDrivetrainError, ValueError):
    """A setting or an input the AMT cannot use; the message names it, its value and what is expected."""


#: Each setting's unit and description (the node's parameter descriptors come from here).
SETTING_UNITS = {
    'ratios': ('-', 'gearbox ratio i1·i2·i3 of each forward gear, gear 1 first'),
    'final_drive': ('-', 'final drive ratio i4'),
    'start_gear': ('-', 'gear engaged for a launch from rest'),
    'torque_max_nm': ('N·m', 'engine torque at full pedal'),
    'torque_coast_nm': ('N·m', 'engine torque at zero pedal'),
    'torque_min_nm': ('N·m', 'lowest torque the governor commands (the engine drag, if the plant has one)'),
    'torque_zero_nm': ('N·m', 'torque held while the gearbox changes (below its release torque)'),
    'ramp_down_s': ('s', 'torque ramp-down time before a shift'),
    'ramp_up_s': ('s', 'torque ramp-up time after a shift'),
    'clutch_open_s': ('s', 'time the clutch command is held open before the gear is requested'),
    'clutch_close_s': ('s', 'clutch closing time after a shift and at the end of a launch'),
    'clutchless': ('-', 'shift at zero torque with the clutch closed'),
    'shift_timeout_s': ('s', 'time without the new gear after which a fault is reported (the wait goes on)'),
    'min_shift_interval_s': ('s', 'least time from the end of a shift to the start of the next'),
    'upshift_rpm': ('rpm', 'engine speed above which the AMT shifts up'),
    'downshift_rpm': ('rpm', 'engine speed below which the AMT shifts down'),
    'hysteresis_rpm': ('rpm', 'least distance of a new gear\'s engine speed from the opposite shift point'),
    'speed_filter_s': ('s', 'time constant of the low-pass on the wheel speed for the strategy'),
    'idle_rpm': ('rpm', 'engine speed the governor holds at rest with the clutch open'),
    'stop_rpm': ('rpm', 'engine speed in gear below which the clutch opens (coming to a stop)'),
    'launch_rpm': ('rpm', 'engine speed held while the clutch slips in a launch'),
    'launch_pedal': ('-', 'pedal from which a launch starts'),
    'lock_slip_rpm': ('rpm', 'clutch slip below which a launch closes the clutch'),
    'clutch_torque_nm': ('N·m', 'clutch capacity at full engagement (the launch feedforward)'),
    'launch_kp': ('1/(rad/s)', 'proportional gain of the launch clutch law on the engine speed'),
    'launch_ki': ('1/rad', 'integral gain of the launch clutch law on the engine speed'),
    'governor_kp': ('N·m·s/rad', 'proportional gain of the engine speed governor'),
    'governor_ki': ('N·m/rad', 'integral gain of the engine speed governor'),
    'range_ratios': ('-', 'range stage ratio (i3) of each forward gear, gear 1 first (the plant\'s '
                     'gearbox_i3; empty: not known, no shift via neutral)'),
    'range_via_neutral': ('-', 'an upshift that changes the range ratio requests gear 0 first and the '
                          'new gear once the gearbox reports its main stage free (needs range_ratios and '
                          'the stage report)'),
}


def _number(name, value, *, low=None, low_open=False, high=None):
    unit = SETTING_UNITS[name][0]
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise AmtError(f'AMT setting {name} = {value!r} [{unit}]; expected a finite number')
    if low is not None and (value <= low if low_open else value < low):
        raise AmtError(f'AMT setting {name} = {value!r} [{unit}]; expected {">" if low_open else ">="} '
                       f'{low:g}')
    if high is not None and value > high:
        raise AmtError(f'AMT setting {name} = {value!r} [{unit}]; expected <= {high:g}')
    return float(value)


@dataclass(frozen=True)
class AmtSettings:
    """Every duration, threshold and gain of the AMT, with its unit (:data:`SETTING_UNITS`).

    The defaults are a 12-speed truck's on this package's model (the ratios
    of shared/MODEL.md's set; shift points for an engine of 600-1900 rpm);
    ``ratios`` and ``final_drive`` should be the plant's (``gearbox_i1·i2·i3``
    per gear and ``i4``). Checked on construction: a bad value raises
    :class:`AmtError` naming it.
    """

    ratios: tuple = (14.94, 11.73, 9.04, 7.09, 5.54, 4.35, 3.44, 2.70, 2.08, 1.63, 1.27, 1.00)
    final_drive: float = 2.0
    start_gear: int = 1
    torque_max_nm: float = 825.0
    torque_coast_nm: float = 0.0
    torque_min_nm: float = 0.0
    torque_zero_nm: float = 0.0
    ramp_down_s: float = 0.2
    ramp_up_s: float = 0.3
    clutch_open_s: float = 0.15
    clutch_close_s: float = 0.3
    clutchless: bool = False
    shift_timeout_s: float = 2.0
    min_shift_interval_s: float = 2.0
    upshift_rpm: float = 1500.0
    downshift_rpm: float = 900.0
    hysteresis_rpm: float = 100.0
    speed_filter_s: float = 0.1
    idle_rpm: float = 600.0
    stop_rpm: float = 650.0
    launch_rpm: float = 1000.0
    launch_pedal: float = 0.05
    lock_slip_rpm: float = 30.0
    clutch_torque_nm: float = 1300.0
    launch_kp: float = 0.03
    launch_ki: float = 0.1
    governor_kp: float = 50.0
    governor_ki: float = 10.0
    range_ratios: tuple = ()
    range_via_neutral: bool = True

    def __post_init__(self):
        try:
            ratios = tuple(self.ratios)
        except TypeError:
            raise AmtError(f'AMT setting ratios = {self.ratios!r}; expected a list of gear ratios') from None
        if not ratios:
            raise AmtError('AMT setting ratios is empty; expected the ratio of each forward gear, gear 1 first')
        for g, r in enumerate(ratios, 1):
            if isinstance(r, bool) or not isinstance(r, numbers.Real) or not math.isfinite(r) or r <= 0:
                raise AmtError(f'AMT setting ratios: gear {g} has ratio {r!r}; expected a finite number > 0')
        for g in range(1, len(ratios)):
            if not ratios[g] < ratios[g - 1]:
                raise AmtError(f'AMT setting ratios: gear {g + 1} ({ratios[g]!r}) is not below gear {g} '
                               f'({ratios[g - 1]!r}); expected ratios falling from gear 1')
        object.__setattr__(self, 'ratios', tuple(float(r) for r in ratios))
        if isinstance(self.start_gear, bool) or not isinstance(self.start_gear, numbers.Integral) \
                or not 1 <= self.start_gear <= len(ratios):
            raise AmtError(f'AMT setting start_gear = {self.start_gear!r}; expected an integer in '
                           f'1 … {len(ratios)}')
        object.__setattr__(self, 'start_gear', int(self.start_gear))
        for name in ('clutchless', 'range_via_neutral'):
            if not isinstance(getattr(self, name), bool):
                raise AmtError(f'AMT setting {name} = {getattr(self, name)!r}; expected true or false')
        try:
            rng = tuple(self.range_ratios)
        except TypeError:
            raise AmtError(f'AMT setting range_ratios = {self.range_ratios!r}; expected a list of range '
                           'stage ratios') from None
        if rng and len(rng) != len(ratios):
            raise AmtError(f'AMT setting range_ratios has {len(rng)} entries for {len(ratios)} gears; '
                           'expected one range ratio per gear (or none)')
        for g, r in enumerate(rng, 1):
            if isinstance(r, bool) or not isinstance(r, numbers.Real) or not math.isfinite(r) or r <= 0:
                raise AmtError(f'AMT setting range_ratios: gear {g} has ratio {r!r}; expected a finite '
                               'number > 0')
        object.__setattr__(self, 'range_ratios', tuple(float(r) for r in rng))
        _number('final_drive', self.final_drive, low=0.0, low_open=True)
        for name in ('torque_max_nm', 'torque_coast_nm', 'torque_min_nm', 'torque_zero_nm'):
            _number(name, getattr(self, name))
        if not self.torque_min_nm <= self.torque_zero_nm <= self.torque_max_nm:
            raise AmtError(f'AMT settings torque_min_nm = {self.torque_min_nm!r}, torque_zero_nm = '
                           f'{self.torque_zero_nm!r}, torque_max_nm = {self.torque_max_nm!r} N·m; expected '
                           'torque_min_nm <= torque_zero_nm <= torque_max_nm')
        if not self.torque_min_nm <= self.torque_coast_nm < self.torque_max_nm:
            raise AmtError(f'AMT setting torque_coast_nm = {self.torque_coast_nm!r} N·m; expected within '
                           f'[torque_min_nm, torque_max_nm) = [{self.torque_min_nm:g}, {self.torque_max_nm:g})')
        for name in ('ramp_down_s', 'ramp_up_s', 'clutch_open_s', 'clutch_close_s', 'speed_filter_s',
                     'min_shift_interval_s'):
            _number(name, getattr(self, name), low=0.0)
        _number('shift_timeout_s', self.shift_timeout_s, low=0.0, low_open=True)
        for name in ('upshift_rpm', 'downshift_rpm', 'idle_rpm', 'stop_rpm', 'launch_rpm', 'lock_slip_rpm',
                     'clutch_torque_nm'):
            _number(name, getattr(self, name), low=0.0, low_open=True)
        _number('hysteresis_rpm', self.hysteresis_rpm, low=0.0)
        _number('launch_pedal', self.launch_pedal, low=0.0, low_open=True, high=1.0)
        for name in ('launch_kp', 'launch_ki', 'governor_kp', 'governor_ki'):
            _number(name, getattr(self, name), low=0.0)
        if not self.stop_rpm < self.launch_rpm <= self.downshift_rpm + self.hysteresis_rpm:
            raise AmtError(f'AMT settings stop_rpm = {self.stop_rpm:g}, launch_rpm = {self.launch_rpm:g}, '
                           f'downshift_rpm + hysteresis_rpm = {self.downshift_rpm + self.hysteresis_rpm:g} '
                           'rpm; expected stop_rpm < launch_rpm <= downshift_rpm + hysteresis_rpm (a launch '
                           'locks where the truck may drive on)')
        if not self.stop_rpm < self.downshift_rpm:
            raise AmtError(f'AMT settings stop_rpm = {self.stop_rpm:g} rpm is not below downshift_rpm = '
                           f'{self.downshift_rpm:g} rpm; expected the clutch to open below the lowest '
                           'shift point')
        low, high = self.downshift_rpm + self.hysteresis_rpm, self.upshift_rpm - self.hysteresis_rpm
        if not low < high:
            raise AmtError(f'AMT settings downshift_rpm + hysteresis_rpm = {low:g} rpm is not below '
                           f'upshift_rpm - hysteresis_rpm = {high:g} rpm; expected a band between the shift '
                           'points')
        for g in range(1, len(ratios)):
            step = ratios[g - 1] / ratios[g]
            # At the upshift point of gear g the engine lands at upshift/step in g+1; the
            # hysteresis rule must let it, else gear g is never left (and likewise down).
            if self.upshift_rpm / step < low or self.downshift_rpm * step > high:
                raise AmtError(f'AMT settings: the step from gear {g} to {g + 1} (ratio {step:.3f}) lands an '
                               f'upshift at {self.upshift_rpm / step:.0f} rpm and a downshift at '
                               f'{self.downshift_rpm * step:.0f} rpm; expected them within [{low:g}, {high:g}] '
                               'rpm (downshift_rpm + hysteresis_rpm, upshift_rpm - hysteresis_rpm): widen '
                               'the shift points or lower hysteresis_rpm')

    @property
    def gears(self) -> int:
        """Number of forward gears."""
        return len(self.ratios)

    def range_change(self, gear_from: int, gear_to: int) -> bool:
        """Whether the range stage's ratio differs between ``gear_from`` and ``gear_to`` (1 … n).

        False when ``range_ratios`` is empty (not known).
        """
        r = self.range_ratios
        return bool(r) and r[gear_from - 1] != r[gear_to - 1]

    def total_ratio(self, gear: int) -> float:
        """ω_e/ω_w in ``gear`` (1 … n): i_g·i4."""
        return self.ratios[gear - 1] * self.final_drive

    @classmethod
    def from_stages(cls, i1, i2, i3, final_drive, **kwargs) -> 'AmtSettings':
        """Settings from the plant's stage tables ``gearbox_i1``, ``gearbox_i2``, ``gearbox_i3``.

        Parameters
        ----------
        i1, i2, i3 : sequence of float
            The stage ratios of gears 1 … n (equal lengths); i3 also gives
            ``range_ratios`` (which shifts change the range).
        final_drive : float
            i4.
        kwargs
            Any other setting.
        """
        lists = [list(i1), list(i2), list(i3)]
        if len({len(x) for x in lists}) != 1:
            raise AmtError(f'gearbox tables of lengths {", ".join(str(len(x)) for x in lists)} (i1, i2, i3); '
                           'expected one ratio per gear in each')
        kwargs.setdefault('range_ratios', tuple(lists[2]))
        return cls(ratios=tuple(a * b * c for a, b, c in zip(*lists)), final_drive=final_drive, **kwargs)


@dataclass(frozen=True)
class AmtSensors:
    """What the AMT reads at one instant.

    ``engine_speed`` and ``wheel_speed`` in rad/s; ``pedal`` 0..1 (values
    outside are clamped, NaN refused); ``gear_engaged`` the gear the
    gearbox reports (0 while in neutral or changing), None without gear
    feedback (the AMT then never shifts); ``main_engaged`` whether the
    gearbox reports its main stage engaged (drivetrain/gearbox joint
    ``main``), None without that report (a range change then goes
    straight to the new gear).
    """

    engine_speed: float
    wheel_speed: float
    pedal: float
    gear_engaged: int | None = None
    main_engaged: bool | None = None


@dataclass(frozen=True)
class AmtCommands:
    """What :meth:`Amt.step` commands: engine torque N·m, clutch 0..1, gear; and the phase it is in."""

    engine_torque: float
    clutch: float
    gear: int
    phase: str


@dataclass
class ShiftEvent:
    """One shift or launch as the controller saw it (times in s of the step's clock).

    ``kind`` is ``'upshift'``, ``'downshift'`` or ``'launch'``; ``t_end`` is
    None while it runs; ``phases`` maps each phase to the time it began;
    ``faults`` the faults reported during it; ``t_neutral`` the time the
    main stage was reported free in a range change via neutral (None
    otherwise), from which the new gear is requested.
    """

    kind: str
    from_gear: int
    to_gear: int
    t_start: float
    t_end: float | None = None
    phases: dict = field(default_factory=dict)
    faults: list = field(default_factory=list)
    t_neutral: float | None = None


class Amt:
    """The AMT controller: call :meth:`step` once per sensor sample (see the module docstring).

    Parameters
    ----------
    settings : AmtSettings
        Every duration and threshold.
    """

    def __init__(self, settings: AmtSettings | None = None):
        self.settings = AmtSettings() if settings is None else settings
        if not isinstance(self.settings, AmtSettings):
            raise AmtError(f'settings {self.settings!r}; expected an AmtSettings')
        self.reset()

    def reset(self) -> None:
        """Back to the start: no time seen, the phase chosen by the first sample."""
        s = self.settings
        self.phase = None
        self.t = None
        self.gear = s.start_gear          # the gear driven in (or being left)
        self.target = s.start_gear        # the gear being shifted to (or driven in)
        self.requested = s.start_gear     # the gear commanded: 0 while a range change waits for neutral
        self._via_neutral = False         # a range change whose main stage is not yet reported free
        self.events: list[ShiftEvent] = []
        self.faults: list[str] = []
        self._w_f = None                  # filtered wheel speed, rad/s
        self._phase_t = 0.0
        self._t_last_shift = -math.inf
        self._torque = s.torque_coast_nm
        self._torque_from = s.torque_coast_nm
        self._clutch = 1.0
        self._clutch_from = 0.0
        self._i_gov = 0.0
        self._i_launch = 0.0
        self._event: ShiftEvent | None = None
        self._timed_out = False

    # ------------------------------------------------------------------ helpers
    def _enter(self, phase: str, t: float) -> None:
        self.phase = phase
        self._phase_t = t
        self._i_gov = 0.0
        if self._event is not None:
            self._event.phases.setdefault(phase, t)

    def _elapsed(self, t: float) -> float:
        return t - self._phase_t

    def _governor(self, target: float, omega_e: float, dt: float) -> float:
        """PI engine-speed governor (rad/s in, N·m out), clamped, integrating only when not clamped."""
        s = self.settings
        e = target - omega_e
        u = s.torque_zero_nm + s.governor_kp * e + s.governor_ki * self._i_gov
        if s.torque_min_nm < u < s.torque_max_nm or (u >= s.torque_max_nm and e < 0) \
                or (u <= s.torque_min_nm and e > 0):
            self._i_gov += e * dt
        return min(max(u, s.torque_min_nm), s.torque_max_nm)

    def _driver_torque(self, pedal: float) -> float:
        s = self.settings
        return s.torque_coast_nm + pedal * (s.torque_max_nm - s.torque_coast_nm)

    def _start(self, kind: str, to_gear: int, t: float) -> None:
        self._event = ShiftEvent(kind, self.gear, to_gear, t)
        self.events.append(self._event)
        self._timed_out = False

    def _finish(self, t: float) -> None:
        if self._event is not None:
            self._event.t_end = t
            if self._event.kind != 'launch':   # the interval is between shifts: 1 → 2 may follow a launch
                self._t_last_shift = t
            self._event = None

    def _fault(self, text: str) -> None:
        self.faults.append(text)
        if self._event is not None:
            self._event.faults.append(text)

    def _decide(self, t: float, pedal: float) -> int:
        """The gear the strategy wants from gear ``self.gear`` (the same one: no shift)."""
        s = self.settings
        g = self.gear
        if t - self._t_last_shift < s.min_shift_interval_s:
            return g
        n = self._w_f / RPM
        if g < s.gears and n * s.total_ratio(g) > s.upshift_rpm \
                and n * s.total_ratio(g + 1) >= s.downshift_rpm + s.hysteresis_rpm:
            return g + 1
        if g > 1 and n * s.total_ratio(g) < s.downshift_rpm \
                and n * s.total_ratio(g - 1) <= s.upshift_rpm - s.hysteresis_rpm:
            return g - 1
        return g

    # ------------------------------------------------------------------ the step
    def step(self, t: float, sensors: AmtSensors) -> AmtCommands:
        """The commands for the sensor sample taken at time ``t`` (s).

        Parameters
        ----------
        t : float
            Time of the sample, s; must not decrease from one call to the next
            (call :meth:`reset` for a new run).
        sensors : AmtSensors
            Engine and wheel speed (rad/s), pedal (0..1), gear engaged.

        Returns
        -------
        AmtCommands
        """
        s = self.settings
        if not isinstance(t, numbers.Real) or isinstance(t, bool) or not math.isfinite(t):
            raise AmtError(f'time {t!r}; expected a finite number of seconds')
        if self.t is not None and t < self.t:
            raise AmtError(f'time went back from {self.t!r} s to {t!r} s; expected non-decreasing '
                           'time (reset() starts a new run)')
        for name in ('engine_speed', 'wheel_speed', 'pedal'):
            v = getattr(sensors, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise AmtError(f'sensor {name} = {v!r}; expected a finite number')
        ge = sensors.gear_engaged
        if ge is not None and (isinstance(ge, bool) or not isinstance(ge, numbers.Integral)
                               or not 0 <= ge <= s.gears):
            raise AmtError(f'gear engaged {ge!r}; expected an integer in 0 … {s.gears} (0: neutral or '
                           'changing)')
        if ge is not None:
            ge = int(ge)
        me = sensors.main_engaged
        if me is not None and (isinstance(me, str) or me not in (0, 1)):
            raise AmtError(f'main stage engaged {me!r}; expected true (1), false (0) or None (no stage '
                           'report)')
        if self._via_neutral and me is not None and not me:
            self._via_neutral = False      # neutral reached: now the new gear
            if self._event is not None:
                self._event.t_neutral = float(t)
        t = float(t)
        dt = 0.0 if self.t is None else t - self.t
        self.t = t
        pedal = min(max(float(sensors.pedal), 0.0), 1.0)
        w_e, w_w = float(sensors.engine_speed), float(sensors.wheel_speed)
        if self._w_f is None:
            self._w_f = w_w
        else:
            self._w_f += dt / (s.speed_filter_s + dt) * (w_w - self._w_f) if dt > 0 else 0.0
        if self.phase is None:
            if ge:   # the plant's gear at the start (a run may start in any gear)
                self.gear = self.target = ge
            moving = w_w * s.total_ratio(self.gear) > s.stop_rpm * RPM
            self._enter('drive' if moving else 'idle', t)
            self._clutch = 1.0 if moving else 0.0
        drv = self._driver_torque(pedal)
        ph = self.phase
        if ph == 'idle':
            self._clutch = 0.0
            self.target = s.start_gear
            if self._elapsed(t) < s.clutch_open_s:
                # the clutch may still be closed (the plant's starts so): no governor torque into it
                self._torque = s.torque_zero_nm
            else:
                self._torque = self._governor(s.idle_rpm * RPM, w_e, dt)
            self.gear = s.start_gear
            if pedal >= s.launch_pedal and (ge is None or ge == s.start_gear):
                self._start('launch', s.start_gear, t)
                self._event.from_gear = 0
                self._enter('launch', t)
                self._i_launch = 0.0
                ph = 'launch'
        if ph == 'launch':
            if pedal < 0.5 * s.launch_pedal:     # the driver gave up: back to rest
                self._fault(f'launch abandoned at t = {t:.3f} s (pedal {pedal:g})')
                self._finish(t)
                self._enter('idle', t)
                self._clutch = 0.0
                self._torque = self._governor(s.idle_rpm * RPM, w_e, dt)
            else:
                self._torque = drv
                e = w_e - s.launch_rpm * RPM
                u_ff = drv / s.clutch_torque_nm
                u = u_ff + s.launch_kp * e + s.launch_ki * self._i_launch
                if 0.0 < u < 1.0 or (u >= 1.0 and e < 0) or (u <= 0.0 and e > 0):
                    self._i_launch += e * dt   # anti-windup: no integration into a saturated clutch
                self._clutch = min(max(u, 0.0), 1.0)
                slip = w_e - w_w * s.total_ratio(self.gear)
                if abs(slip) < s.lock_slip_rpm * RPM and w_w > 0:
                    self._clutch_from = self._clutch
                    self._enter('lock', t)
                    ph = 'lock'
        if ph == 'lock':
            self._torque = drv
            frac = 1.0 if s.clutch_close_s == 0 else min(1.0, self._elapsed(t) / s.clutch_close_s)
            self._clutch = self._clutch_from + (1.0 - self._clutch_from) * frac
            if frac >= 1.0:
                self._finish(t)
                self._enter('drive', t)
                ph = 'drive'
            else:
                return self._out()
        if ph == 'drive':
            self._clutch = 1.0
            self._torque = drv
            self.target = self.gear
            if w_e < s.stop_rpm * RPM and w_w * s.total_ratio(self.gear) < s.stop_rpm * RPM:
                self._enter('idle', t)       # stopping: the clutch opens before the engine stalls
                self._clutch = 0.0
                self._torque = self._governor(s.idle_rpm * RPM, w_e, dt)
                return self._out()
            if ge is not None:
                want = self._decide(t, pedal)
                if want != self.gear:
                    self._start('upshift' if want > self.gear else 'downshift', want, t)
                    self.target = want
                    # an upshift's range change with the main box in neutral (the module docstring)
                    self._via_neutral = s.range_via_neutral and sensors.main_engaged is not None \
                        and want > self.gear and s.range_change(self.gear, want)
                    self._torque_from = self._torque
                    self._enter('ramp_down', t)
                    ph = 'ramp_down'
        if ph == 'ramp_down':
            frac = 1.0 if s.ramp_down_s == 0 else min(1.0, self._elapsed(t) / s.ramp_down_s)
            self._torque = self._torque_from + (s.torque_zero_nm - self._torque_from) * frac
            if frac >= 1.0:
                self._enter('select' if s.clutchless else 'open', t)
                ph = self.phase
                if ph == 'open':
                    self._clutch = 0.0
                    if s.clutch_open_s > 0:
                        return self._out()
            else:
                return self._out()
        if ph == 'open':
            self._clutch = 0.0
            self._torque = s.torque_zero_nm
            if self._elapsed(t) >= s.clutch_open_s:
                self._enter('select', t)
                ph = 'select'
        if ph == 'select':
            if s.clutchless:
                # The engine is on the gearbox input: any torque would pass the old gear (which
                # the plant reports 0 from the request on, released or not) and hold it in.
                self._torque = s.torque_zero_nm
            else:
                self._torque = self._governor(w_w * s.total_ratio(self.target), w_e, dt)
            if ge is None or ge == self.target:
                self.gear = self.target
                if s.clutchless:
                    self._torque_from = self._torque
                    self._enter('ramp_up', t)
                    ph = 'ramp_up'
                else:
                    self._torque = s.torque_zero_nm
                    self._clutch_from = 0.0
                    self._enter('close', t)
                    ph = 'close'
            elif self._elapsed(t) > s.shift_timeout_s and not self._timed_out:
                self._timed_out = True
                self._fault(f'gear {self.target} not engaged {s.shift_timeout_s:g} s after it was '
                            f'requested at t = {self._phase_t:.3f} s (engaged: {ge}); still waiting')
        if ph == 'close':
            self._torque = s.torque_zero_nm
            frac = 1.0 if s.clutch_close_s == 0 else min(1.0, self._elapsed(t) / s.clutch_close_s)
            self._clutch = frac
            if frac >= 1.0:
                self._torque_from = self._torque
                self._enter('ramp_up', t)
                ph = 'ramp_up'
            else:
                return self._out()
        if ph == 'ramp_up':
            self._clutch = 1.0
            frac = 1.0 if s.ramp_up_s == 0 else min(1.0, self._elapsed(t) / s.ramp_up_s)
            self._torque = self._torque_from + (drv - self._torque_from) * frac
            if frac >= 1.0:
                self._finish(t)
                self._enter('drive', t)
        return self._out()

    def _out(self) -> AmtCommands:
        self.requested = 0 if self._via_neutral else self.target
        return AmtCommands(engine_torque=self._torque, clutch=self._clutch, gear=self.requested,
                           phase=self.phase)


def settings_fields() -> list[str]:
    """The names of :class:`AmtSettings`' fields, in order (every one in :data:`SETTING_UNITS`)."""
    return [f.name for f in fields(AmtSettings)]
