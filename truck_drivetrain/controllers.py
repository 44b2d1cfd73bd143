"""A worked anti-jerk (driveline oscillation) controller: the comfort control law, no ROS.

An example of the closed loop, not a product: the structure most anti-jerk
functions share, and what each part buys on this model. It reads what an
engine ECU has, the driver's torque request M_d, the engine (flywheel)
speed ω1 and the wheel speed ω11, and commands the engine torque

    M_ref = rate_limited(M_d, R)             reference shaping, R in N·m/s
    Δω    = ω1 − i·ω11                       driveline twist rate at the engine, rad/s
    M_e   = clamp(M_ref − k_d·Δω, M_min, M_max)

i is the rigid-body speed ratio ω1/ω11 (:func:`speed_ratio`: i1·i2·i3·i4 =
121.5 in the ``series`` model, where the wheel turns 1/i as fast as the
engine, same sense). The damper k_d acts like a torsional damper across the
whole driveline, referred to the engine; Δω is zero in steady driving (or
steady acceleration), so it changes no steady state and costs no speed.

Why both parts. On the ``series`` model the tip-in's weighted r.m.s.
acceleration is 0.148 m/s² open loop; a perfectly rigid driveline under the
same torque steps would still give 0.063 m/s² (the step in mean
acceleration itself), so damping alone can remove at most 58 % and the rest
needs a slower torque build-up. The rate limit is symmetric, so the
tip-out gives back the torque-time the tip-in delayed: the speed gain over
the manoeuvre is kept.

Limits (docs/comfort.md has the numbers): linear inside the clamp; at
M_d = M_max the damper can only take torque away. The loop is sampled (the
simulator's publish rate): :func:`loop_spectral_radius` says whether a gain
is stable for a rate and a delay in samples. At 100 Hz, k_d = 100 N·m·s/rad
is stable with up to one sample of delay, 200 only without; a low-pass on Δω
destabilises the undamped 14.9 Hz clutch mode (its phase lag there exceeds
90°), so there is none. A locked clutch, no backlash.

Through shifts (``ratios``, the total ratio i1·i2·i3·i4 of each gear): the
twist rate is taken at the ratio of the gear engaged, ``update(..., gear=g)``,
so the damper is right in every gear (the shuffle runs at 1.6 Hz in first,
8 Hz in a direct gear). While the gearbox changes (g = 0) there is no ratio
and ω1 − i·ω11 is not a twist: the damping term is held at its last value
and the shaped request passes (the AMT's governor and torque ramps go
through), and the gear's new ratio takes over once it is engaged.

Through launch and shifts (``slip_threshold`` > 0): while the clutch slips
(a launch, a shift's opening and closing) ω1 − i·ω11 is the clutch's slip,
tens of rad/s, not a twist; damping it holds the engine at a clamp (on the
amt12 drive the truck did not start). A hysteresis tells it: |slip| above
``slip_threshold`` (or the gear reading 0) is a slipping clutch, below
``lock_threshold`` a locked one. The slip is the clutch's measured slip
speed when :meth:`update` is given it (what a transmission controller tells
an engine ECU), else the twist estimate |Δω|. Prefer the measured slip: on
|Δω| the damper defeats its detector, since from a standstill with the clutch
locked (Δω = 0) the term k_d·Δω holds the growing slip at M_ref/k_d, below
any threshold above a shuffle's twist rate (several rad/s), and the truck
does not start. While slipping the damping term is
faded out from its last value and the request passes unshaped (the clutch,
not the engine torque, loads the driveline: the AMT's speed governor and
launch control need their torque); once locked the term fades back in over
``fade_time`` (weight 0 -> 1, live Δω: no step) and the request's recovery
is rate limited at ``recovery_rate`` for ``recovery_time`` (the torque
build-up after the clutch closes is what excites the shuffle).

The engagement after a gear change (``match_gain`` > 0, :meth:`update` given
the clutch's measured slip and torque and the AMT's clutch command): while
the clutch slips there the engine torque does not reach the driveline, the
clutch's does, and at the lock the driveline is left with the engine's; the
AMT holds the engine at zero while its clutch ramp rises to the capacity, so
the lock drops the clutch's whole torque. Torque matching: the clutch command
is capped so that the clutch carries ``engage_fraction`` of the torque asked
for before the change (:attr:`clutch_command`), and the engine torque is the
clutch's less J_e·k·slip: the slip decays at the rate k and the engine
torque meets the clutch's as it locks; after the lock the torque goes to the
request at ``match_rate``.

Units: N·m, N·m/s, rad/s, N·m·s/rad, Hz, s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .discretize import zoh
from .errors import TruckDrivetrainError

__all__ = ['ComfortControlLaw', 'ControllerError', 'speed_ratio', 'shuffle_mode', 'gear_ratios',
           'loop_spectral_radius', 'simulate_loop']


class ControllerError(TruckDrivetrainError, ValueError):
    """A controller setting or input that cannot be used; the message says why."""


def speed_ratio(model) -> float:
    """ω1/ω11 of ``model`` when the driveline turns as one body (the i of Δω = ω1 − i·ω11), -.

    From the variant's kinematics (:attr:`DrivetrainModel.speed_ratio`).
    ``series``: i1·i2·i3·i4 (reduction gears, same sense). ``paper``: eq 3
    makes every stage a speed-up, so the wheel turns i1·i2·i3·i4 times
    faster than the engine, same sense (four reversals), and i = 1/121.5.
    """
    return model.speed_ratio


def gear_ratios(i1, i2, i3, i4) -> tuple[float, ...]:
    """Total ratio ω1/ω11 of each gear from the plant's stage tables (gear 1 first) and final drive i4, -.

    The product in the plant's order (``speed_ratio`` of the series model in
    that gear): i1[g]·i2[g]·i3[g]·i4. Tables of unequal length, empty ones or
    a ratio <= 0 are refused.
    """
    tables = [tuple(i1), tuple(i2), tuple(i3)]
    if not tables[0] or len({len(t) for t in tables}) != 1:
        raise ControllerError(f'gearbox tables of {", ".join(str(len(t)) for t in tables)} gears; expected '
                              'three tables of one length >= 1 (gearbox_i1, gearbox_i2, gearbox_i3)')
    out = []
    for g, (a, b, c) in enumerate(zip(*tables), start=1):
        for name, v in (('gearbox_i1', a), ('gearbox_i2', b), ('gearbox_i3', c), ('i4', i4)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ControllerError(f'{name} = {v!r} in gear {g}; expected a ratio > 0')
        out.append(float(a) * float(b) * float(c) * float(i4))
    return tuple(out)


def _feedback_row(model) -> np.ndarray:
    c = np.zeros(2 * model.n)
    c[model.n + model.flywheel] = 1.0
    c[model.n + model.wheel] = -speed_ratio(model)
    return c


def shuffle_mode(model, k_d: float = 0.0) -> tuple[float, float]:
    """Frequency (Hz) and damping ratio of ``model``'s lowest oscillatory mode with the damper k_d.

    Continuous time (the damper acting without sampling or delay), the
    resistance held constant. k_d in N·m·s/rad; 0 gives the open-loop
    shuffle mode (1.33 Hz, undamped, on ``series``). Once the damper makes
    the shuffle mode overdamped (k_d above about 110 on ``series``) the
    lowest oscillatory mode is the clutch mode near 14 Hz.
    """
    A = model.A - k_d * np.outer(model.B[:, 0], _feedback_row(model))
    lam = np.linalg.eigvals(A)
    scale = np.max(np.abs(lam))
    osc = lam[(lam.imag > 1e-9 * scale) & (np.abs(lam) > 1e-6 * scale)]
    if osc.size == 0:
        raise ControllerError('the model has no oscillatory mode')
    lo = osc[np.argmin(np.abs(osc))]
    return float(abs(lo) / (2 * math.pi)), float(-lo.real / abs(lo))


def loop_spectral_radius(model, k_d: float, rate: float, delay: int = 0) -> float:
    """Largest |eigenvalue| of the sampled loop M_e = −k_d·Δω, rigid-body poles left out.

    The plant is discretised exactly with a zero-order hold over 1/rate s
    (what the simulator does between two commands); the command at sample
    k uses Δω of sample k − delay. Below 1: stable; 1 − 3e-7 open loop on
    ``series`` (the undamped shuffle and clutch modes); 0.99935 when the
    damper works, because lightly damped shaft modes it barely sees remain.

    Parameters
    ----------
    model : DrivetrainModel
    k_d : float
        Damping gain, N·m·s/rad.
    rate : float
        Controller (publish) rate, Hz.
    delay : int
        Loop delay in whole samples (0: the command computed from the state
        it is applied at, as in lockstep).
    """
    if not (math.isfinite(rate) and rate > 0):
        raise ControllerError(f'rate = {rate!r} Hz; expected a positive number')
    if int(delay) != delay or delay < 0:
        raise ControllerError(f'delay = {delay!r} samples; expected a whole number >= 0')
    delay = int(delay)
    n2 = 2 * model.n
    Ad, Bd = zoh(model.A, model.B[:, 0], 1.0 / rate)
    c = _feedback_row(model)
    size = n2 + delay
    F = np.zeros((size, size))
    F[:n2, :n2] = Ad
    meas = np.zeros(size)
    if delay == 0:
        meas[:n2] = c
    else:
        F[n2, :n2] = c                       # the delay line shifts Δω one sample per step
        for j in range(1, delay):
            F[n2 + j, n2 + j - 1] = 1.0
        meas[n2 + delay - 1] = 1.0
    F[:n2] -= k_d * np.outer(Bd, meas)
    lam = np.linalg.eigvals(F)
    lam = lam[np.abs(lam - 1.0) > 1e-6]      # the rolling truck: a double pole at z = 1
    return float(np.max(np.abs(lam)))


def _number(name, value, unit, minimum=None):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ControllerError(f'{name} = {value!r}; expected a finite number in {unit}')
    if minimum is not None and value < minimum:
        raise ControllerError(f'{name} = {value!r}; expected a number >= {minimum} {unit}')
    return float(value)


@dataclass
class ComfortControlLaw:
    """The anti-jerk law of the module docstring, one sample at a time.

    Parameters
    ----------
    ratio : float
        Speed ratio i = ω1/ω11 of the rigid driveline (121.5 for ``series``), -.
    k_d : float
        Damping gain, N·m·s/rad (0 turns the damper off).
    rate_limit : float
        Rate limit R of the shaped request, N·m/s (0: none).
    torque_min, torque_max : float
        Clamp of the commanded torque, N·m.
    play_band : float
        Half-width of the torque band around ``play_torque`` in which the
        driveline's play opens and closes, N·m (0: no band). Inside it the
        shaped request moves at ``play_rate``: the play is traversed slowly,
        so its sides meet gently, before the torque builds at ``rate_limit``.
    play_rate : float
        Rate limit inside the play band, N·m/s (> 0).
    play_torque : float
        Centre of the band, N·m: the engine torque at which the driveline
        carries no load (0; a little above with the rolling resistance).
    ratios : tuple of float
        Total ratio of each forward gear, gear 1 first (:func:`gear_ratios`);
        used when :meth:`update` is given the gear engaged. Empty: ``ratio`` only.
    slip_threshold : float
        |ω1 − i·ω11| above which the clutch is taken as slipping, rad/s (0: never;
        the law of the locked clutch).
    lock_threshold : float
        |ω1 − i·ω11| below which a slipping clutch is taken as locked again, rad/s
        (< slip_threshold).
    fade_time : float
        Time over which the damping term fades out on a slip and back in after lock, s
        (0: at once).
    recovery_time : float
        Time after lock during which the shaped request rises at ``recovery_rate``
        at most, s (0: none).
    recovery_rate : float
        Rate limit of the request's rise after lock, N·m/s (> 0).
    match_gain : float
        Rate k at which a matched engagement brings the clutch's slip to zero, 1/s
        (0: no matching). Needs ``slip_threshold`` > 0 and, in :meth:`update`, the
        measured slip and the clutch request.
    engine_inertia : float
        J_e, the inertia on the engine side of the clutch, kg·m².
    clutch_capacity : float
        The clutch's torque at the command 1, N·m.
    engage_torque_min : float
        Least clutch torque a matched engagement holds, N·m.
    engage_fraction : float
        Fraction of the request before the gear change that the clutch carries
        through a matched engagement, in (0, 1].
    match_rate : float
        Rate at which the torque goes from the clutch's at a matched lock to the
        request, either way, for ``recovery_time``, N·m/s (0: ``recovery_rate``).
    rest_speed : float
        |ω11| below which no gear change is matched (the truck at rest: a launch
        is the AMT's), rad/s.

    Examples
    --------
    >>> law = ComfortControlLaw()
    >>> law.update(0.0, 150.0, 10.0, 10.0 / 121.5)     # steady: the request passes
    150.0
    >>> law.update(0.01, 825.0, 10.0, 10.0 / 121.5)    # tip-in: 1000 N·m/s for 10 ms
    160.0
    """

    ratio: float = 121.5
    k_d: float = 100.0
    rate_limit: float = 1000.0
    torque_min: float = 0.0
    torque_max: float = 825.0
    play_band: float = 0.0
    play_rate: float = 100.0
    play_torque: float = 0.0
    ratios: tuple = ()
    slip_threshold: float = 0.0
    lock_threshold: float = 1.0
    fade_time: float = 0.3
    recovery_time: float = 0.0
    recovery_rate: float = 500.0
    match_gain: float = 0.0
    engine_inertia: float = 3.73
    clutch_capacity: float = 1300.0
    engage_torque_min: float = 150.0
    engage_fraction: float = 1.0
    match_rate: float = 0.0
    rest_speed: float = 0.2

    def __post_init__(self):
        self.ratio = _number('ratio', self.ratio, '(-)')
        if self.ratio <= 0:
            raise ControllerError(f'ratio = {self.ratio!r}; expected a positive speed ratio')
        self.k_d = _number('k_d', self.k_d, 'N·m·s/rad', 0.0)
        self.rate_limit = _number('rate_limit', self.rate_limit, 'N·m/s', 0.0)
        self.torque_min = _number('torque_min', self.torque_min, 'N·m')
        self.torque_max = _number('torque_max', self.torque_max, 'N·m')
        self.play_band = _number('play_band', self.play_band, 'N·m', 0.0)
        self.play_rate = _number('play_rate', self.play_rate, 'N·m/s', 0.0)
        if self.play_rate <= 0:
            raise ControllerError(f'play_rate = {self.play_rate!r} N·m/s; expected a rate > 0')
        self.play_torque = _number('play_torque', self.play_torque, 'N·m')
        self.ratios = tuple(_number(f'ratios[{g}]', r, '(-)') for g, r in enumerate(self.ratios))
        if any(r <= 0 for r in self.ratios):
            raise ControllerError(f'ratios = {list(self.ratios)}; expected positive speed ratios, gear 1 first')
        self.slip_threshold = _number('slip_threshold', self.slip_threshold, 'rad/s', 0.0)
        self.lock_threshold = _number('lock_threshold', self.lock_threshold, 'rad/s', 0.0)
        if self.slip_threshold > 0 and not self.lock_threshold < self.slip_threshold:
            raise ControllerError(f'lock_threshold = {self.lock_threshold!r} rad/s; expected less than '
                                  f'slip_threshold = {self.slip_threshold!r} rad/s')
        self.fade_time = _number('fade_time', self.fade_time, 's', 0.0)
        self.recovery_time = _number('recovery_time', self.recovery_time, 's', 0.0)
        self.recovery_rate = _number('recovery_rate', self.recovery_rate, 'N·m/s', 0.0)
        if self.recovery_rate <= 0:
            raise ControllerError(f'recovery_rate = {self.recovery_rate!r} N·m/s; expected a rate > 0')
        self.match_gain = _number('match_gain', self.match_gain, '1/s', 0.0)
        self.engine_inertia = _number('engine_inertia', self.engine_inertia, 'kg·m²', 0.0)
        self.clutch_capacity = _number('clutch_capacity', self.clutch_capacity, 'N·m', 0.0)
        self.engage_torque_min = _number('engage_torque_min', self.engage_torque_min, 'N·m', 0.0)
        self.engage_fraction = _number('engage_fraction', self.engage_fraction, '(-)', 0.0)
        if not 0 < self.engage_fraction <= 1:
            raise ControllerError(f'engage_fraction = {self.engage_fraction!r}; expected a fraction in (0, 1]')
        self.match_rate = _number('match_rate', self.match_rate, 'N·m/s', 0.0)
        self.rest_speed = _number('rest_speed', self.rest_speed, 'rad/s', 0.0)
        if self.match_gain > 0:
            if self.slip_threshold <= 0:
                raise ControllerError(f'match_gain = {self.match_gain!r} 1/s needs slip_threshold > 0 '
                                      '(the engagement is told by the clutch slip)')
            if self.engine_inertia <= 0 or self.clutch_capacity <= 0:
                raise ControllerError(f'match_gain > 0 needs engine_inertia > 0 and clutch_capacity > 0; got '
                                      f'{self.engine_inertia!r} kg·m², {self.clutch_capacity!r} N·m')
        if not self.torque_min < self.torque_max:
            raise ControllerError(f'torque limits [{self.torque_min}, {self.torque_max}] N·m; '
                                  'expected torque_min < torque_max')
        self.reset()

    def reset(self):
        """Forget the past: the next sample starts the law afresh."""
        self._t = None
        self.reference = None      #: the shaped request M_ref, N·m
        self.command = None        #: the last commanded torque, N·m
        self.saturated = False     #: whether the clamp cut the last command
        self.damping = 0.0         #: the last damping term k_d·Δω, N·m (held while the gear changes)
        self.slipping = False      #: whether the clutch is taken as slipping (slip_threshold > 0)
        self.weight = 1.0          #: the damping term's weight, 0 (slipping) ... 1 (locked, faded in)
        self.locked_at = None      #: time the clutch was last taken as locked after a slip, s
        self._held = 0.0           # the term when the slip began, faded out from there
        self._w0 = 1.0             # the weight when the slip began
        self.clutch_command = None  #: the clutch command passed on, 0..1 (None: no clutch request given)
        self.matching = False      #: whether the engine torque is matched to the clutch's (match_gain > 0)
        self.shifted = False       #: a gear change seen since the last lock (the next engagement is matched)
        self.engage_torque = 0.0   #: the clutch torque the engagement aims at, N·m
        self._pre = 0.0            # the request before the gear change, N·m
        self._matched_lock = False  # the last lock ended a matched engagement

    @property
    def last_time(self) -> float | None:
        """Time of the last update, s (None before the first)."""
        return self._t

    def update(self, t: float, M_d: float, omega_1: float, omega_11: float, gear: int | None = None,
               clutch_slip: float | None = None, clutch_torque: float | None = None,
               clutch_request: float | None = None) -> float:
        """The engine torque command M_e (N·m) for time t (s).

        ``M_d`` is the driver's request (N·m), ``omega_1`` the flywheel and
        ``omega_11`` the wheel speed (rad/s) at t. ``gear``: the gear engaged
        (0 while changing: the damping term held), its ratio from ``ratios``;
        None: the fixed ``ratio``. ``clutch_slip``: the clutch's measured slip
        speed (rad/s), which the slip thresholds then apply to instead of the
        twist estimate. ``clutch_torque`` (N·m, what the clutch transmits) and
        ``clutch_request`` (the AMT's clutch command, 0..1): with ``match_gain``
        > 0 and both given with the slip, the engagement after a gear change
        is matched (:attr:`clutch_command` is the clutch command to pass on;
        without ``clutch_request`` it stays None). Time must not go back; a
        repeated time returns the previous command.
        """
        for name, v in (('t', t), ('M_d', M_d), ('omega_1', omega_1), ('omega_11', omega_11)) + tuple(
                (n, x) for n, x in (('clutch_slip', clutch_slip), ('clutch_torque', clutch_torque),
                                    ('clutch_request', clutch_request)) if x is not None):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ControllerError(f'{name} = {v!r}; expected a finite number')
        ratio = self.ratio
        if gear is not None:
            if isinstance(gear, bool) or not isinstance(gear, (int, np.integer)) or not 0 <= gear <= len(self.ratios):
                raise ControllerError(f'gear = {gear!r}; expected a whole number 0 (changing) ... '
                                      f'{len(self.ratios)} (the gears of ratios)')
            ratio = self.ratios[gear - 1] if gear else None
        target = min(max(float(M_d), self.torque_min), self.torque_max)
        dt = 0.0 if self._t is None else t - self._t
        if dt < 0:
            raise ControllerError(f'time went back from {self._t!r} s to {t!r} s')
        if self._t is not None and dt == 0:
            return self.command
        was_matching = self.matching
        if self.slip_threshold > 0:
            self._track_slip(t, dt, omega_1, omega_11, ratio, clutch_slip)
        self.clutch_command = None if clutch_request is None else float(clutch_request)
        if self.match_gain > 0 and clutch_slip is not None and clutch_request is not None:
            self._engagement(gear, omega_11, clutch_slip, clutch_torque, target)
        else:
            self.matching = False
        if self.locked_at == float(t):
            self._matched_lock = was_matching    # this lock ended a matched engagement
        if self.matching:
            pass                          # self.reference: the clutch's torque, matched (_engagement)
        elif self._t is None or self.slipping:
            self.reference = target       # slipping: the clutch, not this torque, loads the driveline
        else:
            step = target - self.reference
            if self.rate_limit > 0:
                step = min(max(step, -self.rate_limit * dt), self.rate_limit * dt)
            if self.recovery_time > 0 and self.locked_at is not None and t - self.locked_at < self.recovery_time:
                # after a matched lock the torque starts at the clutch's: it goes to the request slowly
                # either way (the AMT's ramp restarts from zero)
                rate = (self.match_rate or self.recovery_rate) if self._matched_lock else self.recovery_rate
                lo = -rate * dt if self._matched_lock else -math.inf
                step = min(max(step, lo), rate * dt)
            if self.play_band > 0:
                step = self._through_the_play(step, dt)
            self.reference += step
        self._t = float(t)
        if self.slip_threshold > 0:
            if self.slipping:
                self.damping = self._held * (self.weight / self._w0) if self._w0 > 0 else 0.0
            else:
                self.damping = self.weight * self.k_d * (omega_1 - ratio * omega_11)
        elif ratio is not None:
            self.damping = self.k_d * (omega_1 - ratio * omega_11)
        raw = self.reference - self.damping
        cmd = min(max(raw, self.torque_min), self.torque_max)
        self.saturated = cmd != raw
        self.command = cmd
        return cmd

    def _engagement(self, gear, omega_11, slip, clutch_torque, target):
        """Torque matching through the clutch's engagement after a gear change (match_gain > 0).

        The clutch torque is held at ``engage_torque`` (the request before the
        change, at least ``engage_torque_min``) by capping the clutch command,
        and the engine torque follows the clutch's less J_e·k·slip: the slip
        decays at the rate k and the engine torque meets the clutch's as it
        locks, so the lock carries on the torque the driveline already has.
        """
        moving = abs(omega_11) > self.rest_speed
        if gear == 0:
            if not self.shifted and moving:
                self.shifted = True
                self.engage_torque = min(max(self.engage_fraction * self._pre, self.engage_torque_min),
                                         self.torque_max, self.clutch_capacity)
        elif not self.slipping:
            self.shifted = False          # engaged and locked (or a clutchless shift): the change is over
            self._pre = target            # in gear and locked: what the driver asks for
        if not moving:
            self.shifted = False          # no shift at rest: a launch is the AMT's own
        self.matching = self.shifted and self.slipping and gear not in (0, None) and slip > 0
        if not self.matching:
            return
        self.clutch_command = min(self.clutch_command, self.engage_torque / self.clutch_capacity)
        m_c = clutch_torque if clutch_torque is not None else self.clutch_command * self.clutch_capacity
        self.reference = min(max(m_c - self.engine_inertia * self.match_gain * slip, self.torque_min),
                             self.torque_max)

    def _track_slip(self, t, dt, omega_1, omega_11, ratio, clutch_slip):
        """Whether the clutch slips (the hysteresis on |slip| or |Δω|), and the damping term's weight."""
        if ratio is None:
            slip = math.inf
        else:
            slip = abs(clutch_slip) if clutch_slip is not None else abs(omega_1 - ratio * omega_11)
        if self._t is None:
            self.slipping = slip > self.slip_threshold
            self.weight = 0.0 if self.slipping else 1.0
            self._held = 0.0
            return
        if not self.slipping and slip > self.slip_threshold:
            # faded out from where it is (weight and term together): no step
            self.slipping, self._held, self._w0 = True, self.damping, self.weight
        elif self.slipping and slip < self.lock_threshold:
            self.slipping, self.locked_at = False, float(t)
        rate = math.inf if self.fade_time == 0 else dt / self.fade_time
        self.weight = max(self.weight - rate, 0.0) if self.slipping else min(self.weight + rate, 1.0)
        if self.slipping and self.weight == 0.0:
            self._held = 0.0

    def _through_the_play(self, step: float, dt: float) -> float:
        """The reference's move over dt when its path [ref, ref + step] meets the play band.

        Outside the band the move keeps its rate; the part of the period spent
        inside the band moves at ``play_rate`` only (time, not distance, is
        shared), so a tip-in or tip-out crosses the band in 2·play_band/play_rate.
        """
        lo, hi = self.play_torque - self.play_band, self.play_torque + self.play_band
        ref = self.reference
        if step == 0 or (step > 0 and (ref >= hi or ref + step <= lo)) or (
                step < 0 and (ref <= lo or ref + step >= hi)):
            return step
        fast = abs(step) / dt                     # the rate outside the band, N·m/s
        sign = 1.0 if step > 0 else -1.0
        entry, exit_ = (lo, hi) if step > 0 else (hi, lo)
        pos, left = ref, dt
        if (entry - pos) * sign > 0:              # reach the band at the fast rate
            t_in = abs(entry - pos) / fast
            pos, left = entry, left - t_in
        slow = min(self.play_rate, fast)
        room = abs(exit_ - pos)
        if slow * left <= room:                   # the period ends inside the band
            return pos + sign * slow * left - ref
        left -= room / slow
        pos = exit_ + sign * fast * left           # leave it at the fast rate again
        end = ref + step
        return (min(pos, end) if step > 0 else max(pos, end)) - ref

    def run(self, t, M_d, omega_1, omega_11) -> np.ndarray:
        """:meth:`update` over equal-length arrays (to replay a recording), N·m."""
        out = np.empty(len(t))
        for k in range(len(t)):
            out[k] = self.update(float(t[k]), float(M_d[k]), float(omega_1[k]), float(omega_11[k]))
        return out


def simulate_loop(model, law, driver, duration: float, rate: float = 100.0, step: float = 0.001,
                  delay: int = 0, x0=None) -> dict:
    """The sampled closed loop offline, as the lockstep simulator runs it with the controller node.

    At each publish instant t_k = k/rate the law gets the driver request
    ``driver(t_k)`` and the speeds of the state x_k (of x_{k−delay} with a
    delay), its command is held over the period, and the model advances
    with the ``exact`` integrator at ``step``. ``law=None`` is the open
    loop (the request applied as it is, clamped to [0, M_emax]). Starts in
    the equilibrium at driver(0) unless x0 is given.

    Parameters
    ----------
    model : DrivetrainModel
    law : ComfortControlLaw or None
    driver : callable
        Driver request M_d(t), N·m (a Manoeuvre or Profile).
    duration : float
        s, a whole number of periods.
    rate : float
        Controller and publish rate, Hz.
    step : float
        Integrator step, s (a whole number per period).
    delay : int
        Samples of loop delay.
    x0 : ndarray, optional
        Initial state.

    Returns
    -------
    dict of ndarray
        ``t`` s, ``acceleration`` m/s², ``speed`` m/s (vehicle), ``torque``
        N·m (applied), ``driver`` N·m (requested), one per publish instant.
    """
    from .integrators import Integrator

    spr = int(round(1.0 / (rate * step)))
    if spr < 1 or abs(spr * step * rate - 1.0) > 1e-9:
        raise ControllerError(f'rate {rate:g} Hz is not a whole number of {step:g} s steps')
    n = int(round(duration * rate))
    integ = Integrator(model, 'exact', step)
    t = np.arange(n) / rate
    request = np.array([float(driver(tk)) for tk in t])
    x = model.equilibrium(request[0]) if x0 is None else np.array(x0, dtype=float)
    out = {'t': t, 'acceleration': np.empty(n), 'speed': np.empty(n), 'torque': np.empty(n),
           'driver': request}
    lo, hi = (law.torque_min, law.torque_max) if law is not None else (0.0, model.params.M_emax)
    past = []
    for k in range(n):
        past.append((x[model.n + model.flywheel], x[model.n + model.wheel]))
        w1, w11 = past[max(0, k - delay)]
        u = request[k] if law is None else law.update(float(t[k]), request[k], w1, w11)
        u = min(max(u, lo), hi)
        out['acceleration'][k] = model.acceleration(x, u)
        out['speed'][k] = model.speed(x)
        out['torque'][k] = u
        next(integ.run(x, np.full(spr, u), spr, block_records=1))
        x = integ.final_state
    return out
