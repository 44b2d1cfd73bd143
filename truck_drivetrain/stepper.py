"""The simulator's core: the model advanced one publish period at a time.

Everything the simulator node does to the physics, without ROS: the run
configuration checked (:class:`RunConfig`), the model and integrator built
from :class:`~truck_drivetrain.params.Params` (an unstable explicit step is
refused with :class:`~truck_drivetrain.integrators.UnstableStepError`), one
publish tick at a time (:meth:`Stepper.sample`, :meth:`Stepper.advance`),
parameter changes validated into a :class:`Candidate` and swapped in between
ticks (:meth:`Stepper.apply`), and a reset to the starting equilibrium.

What tick k carries, exactly as the offline run records it
(truck_drivetrain.simulation): the state x_k at t_k = k/rate, the torque M_e_k
held from t_k over the next ``steps_per_publish`` model steps, and
a_k = model.acceleration(x_k, M_e_k). The period's steps run through the
compiled loop of :meth:`Integrator.run`, the same code the offline run uses,
so a node run and an offline run on the recorded torque give the same states
to the last bit.

Units: SI (rad, rad/s, N·m, m/s², s); stamps in integer ns.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .integrators import METHODS, Integrator, UnstableStepError
from .model import VARIANTS, DrivetrainModel
from .params import SPEC_BY_NAME, ParameterError, Params
from .plant import Plant, uses_plant
from .realtime import stamp_ns

__all__ = ['CLOCK_MODES', 'RunConfig', 'Candidate', 'Stepper', 'steps_per_publish']

CLOCK_MODES = ('realtime', 'fast', 'lockstep')


def steps_per_publish(step: float, publish_rate: float) -> int:
    """Model steps in one publish period; raises ParameterError unless a whole number.

    ``step`` in s, ``publish_rate`` in Hz: 1/(step·rate) must be an integer
    >= 1 (to 1e-9 relative), e.g. 10 for 1 ms and 100 Hz.
    """
    if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
        raise ParameterError(f'step = {step!r} s; expected a positive number of seconds')
    if not (isinstance(publish_rate, (int, float)) and math.isfinite(publish_rate) and publish_rate > 0):
        raise ParameterError(f'publish_rate = {publish_rate!r} Hz; expected a positive number')
    ratio = 1.0 / (step * publish_rate)
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ParameterError(
            f'publish_rate = {publish_rate:g} Hz is not a whole number of {step * 1e3:g} ms steps '
            f'({ratio:.6g} steps per publish); expected a rate that divides 1/step = {1 / step:g} Hz, '
            f'e.g. {1 / step:g}, {1 / (2 * step):g} or {1 / (10 * step):g}')
    return int(n)


@dataclass(frozen=True)
class RunConfig:
    """The simulator's run parameters (shared/INTERFACE.md), checked on construction.

    Attributes are the ROS parameter names; units: s, Hz, N·m.
    """

    model: str = 'paper'
    integrator: str = 'exact'
    step: float = 0.001                 #: internal fixed step, s
    publish_rate: float = 100.0         #: Hz; a whole number of steps per publish
    clock_mode: str = 'realtime'
    initial_torque: float | None = None  #: N·m; None: M_emin
    command_timeout: float = 0.0        #: s; 0 disables
    torque_limits: tuple | None = None  #: (low, high) N·m; None: (0, M_emax)
    record_path: str = ''
    duration: float = 0.0               #: s of simulated time; 0: until stopped
    start_at_rest: bool = False         #: start from x = 0 instead of the equilibrium
    initial_speed: float = 0.0          #: m/s at t = 0 and after ~/reset (series only)

    def __post_init__(self):
        if self.model not in VARIANTS:
            raise ParameterError(f"model = '{self.model}'; expected one of {', '.join(VARIANTS)}")
        if self.integrator not in METHODS:
            raise ParameterError(f"integrator = '{self.integrator}'; expected one of {', '.join(METHODS)}")
        if self.clock_mode not in CLOCK_MODES:
            raise ParameterError(f"clock_mode = '{self.clock_mode}'; expected one of {', '.join(CLOCK_MODES)}")
        steps_per_publish(self.step, self.publish_rate)
        if self.initial_torque is not None and not math.isfinite(self.initial_torque):
            raise ParameterError(f'initial_torque = {self.initial_torque!r} N·m; expected a finite number')
        if not math.isfinite(self.initial_speed):
            raise ParameterError(f'initial_speed = {self.initial_speed!r} m/s; expected a finite number')
        if self.initial_speed != 0.0 and self.model == 'paper':
            raise ParameterError(f"initial_speed = {self.initial_speed:g} m/s: the 'paper' model is tied "
                                 "to ground and cannot roll; use model 'series' or 0")
        if self.initial_speed != 0.0 and self.start_at_rest:
            raise ParameterError('initial_speed and start_at_rest contradict each other; give one')
        if not (math.isfinite(self.command_timeout) and self.command_timeout >= 0):
            raise ParameterError(
                f'command_timeout = {self.command_timeout!r} s; expected a number >= 0 (0 disables)')
        if not (math.isfinite(self.duration) and self.duration >= 0):
            raise ParameterError(f'duration = {self.duration!r} s; expected a number >= 0 (0: run until stopped)')
        if self.duration > 0:
            n = self.duration * self.publish_rate
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise ParameterError(
                    f'duration = {self.duration:g} s is not a whole number of publish periods at '
                    f'{self.publish_rate:g} Hz; expected a multiple of {1 / self.publish_rate:g} s')

    @property
    def steps_per_publish(self) -> int:
        return steps_per_publish(self.step, self.publish_rate)

    @property
    def n_ticks(self) -> int | None:
        """Publish ticks in the run (``duration``·rate), None if open-ended."""
        return int(round(self.duration * self.publish_rate)) if self.duration > 0 else None


@dataclass(frozen=True)
class Candidate:
    """A validated parameter set, built and ready to swap in between ticks."""

    params: Params
    model: DrivetrainModel
    integrator: Integrator | Plant
    changes: Mapping[str, float] = field(default_factory=dict)  #: what differs from before


def _build(params: Params, variant: str, method: str, step: float) -> tuple[DrivetrainModel, Integrator | Plant]:
    model = DrivetrainModel(params, variant)
    # the HIL plant (backlash, engine dynamics) is stepped by the Plant, the linear model by the Integrator
    integ = Plant(model, step, method) if uses_plant(model) else Integrator(model, method, step)
    if not np.all(np.isfinite(model.A)):
        raise ParameterError('the parameters give a model with non-finite coefficients')
    return model, integ


class Stepper:
    """The model stepped publish tick by publish tick (no ROS, no clock).

    Parameters
    ----------
    params : Params
        The truck (SI).
    config : RunConfig
        Model variant, integrator, step, publish rate, initial torque.

    Attributes
    ----------
    k : int
        The current tick: ``x`` is the state at t_k = stamp_ns(k)·1e-9 s.
    x : ndarray (2n,)
        State [angles rad, speeds rad/s].
    """

    def __init__(self, params: Params, config: RunConfig):
        self.config = config
        self.rate = float(config.publish_rate)
        self.spr = config.steps_per_publish
        self.params = params
        try:
            self.model, self.integrator = _build(params, config.model, config.integrator, config.step)
        except ValueError as exc:   # the model's or the plant's refusal, as a parameter error
            if isinstance(exc, (ParameterError, UnstableStepError)):
                raise
            raise ParameterError(str(exc)) from None
        self.initial_torque = (params.M_emin if config.initial_torque is None
                               else float(config.initial_torque))
        self._torque_buf = np.empty(self.spr)
        self.k = 0
        self._last_request = self.initial_torque
        self.sensors = None
        if params.sensors:
            from .sensors import Sensors
            self.sensors = Sensors(params, self.rate)   # refuses a sensor_delay off the publish period
        self.x = self.initial_state()
        self._warm_up()

    @property
    def plant(self) -> Plant | None:
        """The HIL plant stepping the model, or None for the linear model."""
        return self.integrator if isinstance(self.integrator, Plant) else None

    def _warm_up(self) -> None:
        # The first call of a compiled loop loads it from numba's cache (~0.2 s):
        # pay that here, not in the first real-time tick.
        if self.plant is not None:
            import copy
            probe = copy.copy(self.plant)
            probe.reset(self.plant.z, self.initial_torque)
            probe.run(np.full(self.spr, self.initial_torque), self.spr)
            self.model.acceleration(self.x, self.initial_torque)
            return
        for _ in self.integrator.run(self.x, np.full(self.spr, self.initial_torque), self.spr):
            pass
        self.model.acceleration(self.x, self.initial_torque)

    # -- state ---------------------------------------------------------------
    @property
    def joints(self) -> tuple[str, ...]:
        return self.model.joints

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def stamp_ns(self) -> int:
        """Simulation time of the current tick, ns."""
        return stamp_ns(self.k, self.rate)

    def stamp_of(self, k: int) -> int:
        """Simulation time of tick k, ns."""
        return stamp_ns(k, self.rate)

    def initial_state(self) -> np.ndarray:
        """x at t = 0: the equilibrium under ``initial_torque`` (or zeros with start_at_rest)."""
        plant = self.plant
        if plant is not None:
            z = (np.zeros(plant.nz) if self.config.start_at_rest
                 else plant.equilibrium(self.initial_torque, self.config.initial_speed))
            plant.reset(z, self.initial_torque)
            return z[:2 * self.model.n].copy()
        if self.config.start_at_rest:
            return np.zeros(2 * self.model.n)
        return self.model.equilibrium(self.initial_torque, self.config.initial_speed)

    def reset(self, initial_torque: float | None = None) -> None:
        """Back to the starting equilibrium of the current model; the clock (k) runs on."""
        if initial_torque is not None:
            self.initial_torque = float(initial_torque)
        self.x = self.initial_state()

    # -- one tick ------------------------------------------------------------
    def acceleration(self, M_e: float) -> float:
        """a_k = r_d·q11''(x_k) under M_e (N·m), m/s² (eq 20)."""
        return float(self.model.acceleration(self.x, M_e))

    def torque_applied(self, M_e: float, throttle: float | None = None) -> float:
        """The torque delivered to the flywheel from tick k when M_e (N·m) is requested, N·m.

        M_e itself for the ideal engine; with the HIL plant, the lag's state or
        the delayed, mapped request. ``throttle`` (0..1): the throttle command
        behind M_e, which an engine map reads itself (M_drag + u·(M_full − M_drag)).
        """
        plant = self.plant
        if plant is None:
            return float(M_e)
        if throttle is not None and plant.has_map:
            return plant.delivered(throttle, True)
        return plant.delivered(M_e)

    def advance(self, M_e: float, throttle: float | None = None) -> np.ndarray:
        """Hold M_e (N·m) over one publish period: x_k -> x_{k+1}, k += 1; returns x_{k+1}.

        ``throttle`` (0..1, optional): the throttle command behind M_e; the HIL
        plant's engine map takes it instead of M_e (without a map it is ignored:
        M_e already is M_emin + u·(M_emax − M_emin)).
        """
        self._torque_buf[:] = M_e
        self._last_request = float(M_e)
        integ = self.integrator
        if self.plant is not None:
            if throttle is not None and integ.has_map:
                integ.run(np.full(self.spr, float(throttle)), self.spr, throttle=True)
            else:
                integ.run(self._torque_buf, self.spr)
            x = integ.z[:2 * self.model.n].copy()
        else:
            for _ in integ.run(self.x, self._torque_buf, self.spr, block_records=1):
                pass
            x = integ.final_state
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(
                f'the state became non-finite at t = {self.stamp_of(self.k + 1) / 1e9:.6g} s '
                f'(M_e = {M_e!r} N·m); the simulation stops rather than publish it')
        self.x = x
        self.k += 1
        return x

    # -- parameter changes ------------------------------------------------------
    def candidate(self, changes: Mapping[str, Any], base: Params | None = None) -> Candidate:
        """Validate model-parameter changes on top of ``base`` (default: the current ones).

        Raises ParameterError (bad value, unknown name) or UnstableStepError
        (the integrator's step would be unstable for the changed model), each
        naming the parameter, the value and what was expected.
        """
        base = base or self.params
        for name in changes:
            if name not in SPEC_BY_NAME:
                raise ParameterError(f"'{name}' is not a model parameter")
        params = base.replace(**dict(changes))
        desc = ', '.join(f'{k} = {v!r}' for k, v in changes.items())
        try:
            model, integ = _build(params, self.config.model, self.config.integrator, self.config.step)
        except UnstableStepError as exc:
            raise UnstableStepError(f'{desc} refused: {exc}') from None
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ParameterError(f'{desc} refused: {exc}') from None
        return Candidate(params, model, integ, dict(changes))

    def apply(self, cand: Candidate) -> None:
        """Swap in a validated model between ticks; the state carries over (same coordinates)."""
        if cand.model.n != self.model.n:  # pragma: no cover - the variant is read-only
            raise ValueError('a parameter change cannot change the number of coordinates')
        old = self.plant
        new = cand.integrator if isinstance(cand.integrator, Plant) else None
        if new is not None:
            # the state carries over; the lag's torque state starts at what was delivered last
            n2 = 2 * self.model.n
            z = np.zeros(new.nz)
            z[:n2] = self.x
            if new.lag:
                z[n2] = old.delivered(self._last_request) if old is not None else self._last_request
            new.reset(z, self._last_request)
            if old is not None and len(old.buf_cmd) == len(new.buf_cmd):
                new.buf_cmd[:], new.buf_thr[:], new.head[:] = old.buf_cmd, old.buf_thr, old.head
        self.params, self.model, self.integrator = cand.params, cand.model, cand.integrator
