"""The simulator's core: the model advanced one publish period at a time.

Everything the simulator node does to the physics, without ROS: the node's
settings (:class:`NodeConfig`, holding the :class:`~truck_drivetrain.run.Run`
it runs), the model and integrator built
from :class:`~truck_drivetrain.params.Params` (an unstable explicit step is
refused with :class:`~truck_drivetrain.integrators.UnstableStepError`), one
publish tick at a time (:meth:`Stepper.sample`, :meth:`Stepper.advance`),
parameter changes validated into a :class:`Candidate` and swapped in between
ticks (:meth:`Stepper.apply`), and a reset to the starting equilibrium.

What tick k carries, exactly as the offline run records it
(truck_drivetrain.simulation): the state x_k at t_k = k/rate, the torque M_e_k
held from t_k over the next ``run.steps_per_record`` model steps, and
a_k = model.acceleration(x_k, M_e_k). The period's steps run through the
compiled loop of :meth:`Integrator.run`, the same code the offline run uses,
so a node run and an offline run on the recorded torque give the same states
to the last bit.

Units: SI (rad, rad/s, N·m, m/s², s); stamps in integer ns.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from .hybrid import HybridEngine, uses_hybrid
from .integrators import Integrator, UnstableStepError
from .model import DrivetrainModel
from .params import SPEC_BY_NAME, ParameterError, Params
from .plant import Plant, uses_plant
from .realtime import stamp_ns
from .run import Run
from .simulation import GRADE, given_state

__all__ = ['CLOCK_MODES', 'NODE_NAMES', 'NodeConfig', 'Candidate', 'Stepper', 'params_key', 'ModelCache',
           'MODEL_CACHE']

MODEL_CACHE = 8   #: parameter sets kept built (a change back to one of them builds nothing)

CLOCK_MODES = ('realtime', 'fast', 'lockstep')

#: How the node's ROS parameters spell the Run's fields (shared/INTERFACE.md), where they differ.
NODE_NAMES = {'rate': 'publish_rate'}

#: Run fields that are node parameters (with their INTERFACE.md names, see NODE_NAMES).
_RUN_FIELDS = ('model', 'integrator', 'step', 'rate', 'duration', 'initial_torque', 'initial_speed',
               'start_at_rest', 'initial_state')


@dataclass(frozen=True)
class NodeConfig:
    """The simulator node's settings: the :class:`~truck_drivetrain.run.Run` and what only a node has.

    Attributes
    ----------
    run : Run
        What runs: model, integrator, step, rate (``publish_rate``), duration
        (0: until stopped), initial torque and speed, start at rest. Its
        manoeuvre is unused: the torque comes from commands.
    clock_mode : str
        One of :data:`CLOCK_MODES`.
    command_timeout : float
        s of simulation time without a command before the torque returns to M_emin; 0 disables.
    torque_limits : tuple or None
        (low, high) clamp of engine/torque commands, N·m; None: (0, M_emax).
    record_path : str
        MCAP file (or directory) to record to; empty: no recording.
    """

    run: Run = field(default_factory=lambda: Run(duration=0.0))
    clock_mode: str = 'realtime'
    command_timeout: float = 0.0
    torque_limits: tuple | None = None
    record_path: str = ''

    def __post_init__(self):
        if not isinstance(self.run, Run):
            raise ParameterError(f'run = {self.run!r}; expected a truck_drivetrain.run.Run')
        if self.clock_mode not in CLOCK_MODES:
            raise ParameterError(f"clock_mode = '{self.clock_mode}'; expected one of {', '.join(CLOCK_MODES)}")
        if not (isinstance(self.command_timeout, (int, float)) and math.isfinite(self.command_timeout)
                and self.command_timeout >= 0):
            raise ParameterError(
                f'command_timeout = {self.command_timeout!r} s; expected a number >= 0 (0 disables)')

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any], initial_state=()) -> 'NodeConfig':
        """The config of the node's run parameters ``values`` (INTERFACE.md names: ``publish_rate``, ...).

        Errors name the parameter as the node spells it.
        """
        values = dict(values)
        if len(initial_state):
            values['initial_state'] = tuple(initial_state)
        run_fields = {f: values.pop(NODE_NAMES.get(f, f)) for f in _RUN_FIELDS
                      if NODE_NAMES.get(f, f) in values}
        run = Run.named(NODE_NAMES, **run_fields)
        if 'torque_limits' in values and values['torque_limits'] is not None:
            values['torque_limits'] = tuple(values['torque_limits'])
        return cls(run=run, **values)

    @property
    def n_ticks(self) -> int | None:
        """Publish ticks in the run (``duration``·rate), None if open-ended."""
        return None if self.run.open_ended else self.run.n_records


@dataclass(frozen=True)
class Candidate:
    """A validated parameter set, built and ready to swap in between ticks."""

    params: Params
    model: DrivetrainModel
    integrator: Integrator | HybridEngine
    changes: Mapping[str, float] = field(default_factory=dict)  #: what differs from before
    key: tuple = ()   #: the parameter set it was built for (:func:`params_key`)


def params_key(params: Params) -> tuple:
    """A hashable name of the parameter set ``params``: equal for parameter sets that build the same model."""
    return tuple((f.name, tuple(v) if isinstance(v, (list, tuple)) else v)
                 for f in fields(params) for v in (getattr(params, f.name),))


class ModelCache:
    """Built models (Candidates, or anything) by parameter set key, the last ``size`` used."""

    def __init__(self, size: int = MODEL_CACHE):
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()

    def get(self, key):
        item = self._items.get(key)
        if item is not None:
            self._items.move_to_end(key)
        return item

    def put(self, key, item) -> None:
        self._items[key] = item
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def __contains__(self, key) -> bool:
        return key in self._items


def _build(params: Params, variant: str, method: str, step: float) -> tuple[DrivetrainModel, Integrator | HybridEngine]:
    model = DrivetrainModel(params, variant)
    # switching elements and the HIL plant are stepped by the hybrid engine (the Plant is its view of
    # the truck's backlash and engine), the linear model by the Integrator
    if uses_hybrid(model):
        if method != 'exact':
            raise ParameterError(f"integrator = '{method}' with switching elements ({' and '.join(model.nonlinear)});"
                                 " they run 'exact' (each mode's exact discretisation, mode changes located)")
        integ = HybridEngine(model, step)
    else:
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
    run : Run or NodeConfig
        Model variant, integrator, step, publish rate (``run.rate``), initial
        torque, speed or start at rest (a NodeConfig: its ``run``).

    Attributes
    ----------
    k : int
        The current tick: ``x`` is the state at t_k = stamp_ns(k)·1e-9 s.
    x : ndarray (2n,)
        State [angles rad, speeds rad/s].
    """

    def __init__(self, params: Params, run: Run | NodeConfig):
        run = run.run if isinstance(run, NodeConfig) else run
        if not isinstance(run, Run):
            raise ParameterError(f'run = {run!r}; expected a truck_drivetrain.run.Run')
        self.run = run
        self.rate = float(run.rate)
        self.spr = run.steps_per_record
        self.params = params
        try:
            self.model, self.integrator = _build(params, run.model, run.integrator, run.step)
        except ValueError as exc:   # the model's or the plant's refusal, as a parameter error
            if isinstance(exc, (ParameterError, UnstableStepError)):
                raise
            raise ParameterError(str(exc)) from None
        # the node's torque comes from commands: M_emin before the first (the paper pulse at t = 0)
        self.initial_torque = run.start_torque(params)
        self._torque_buf = np.empty(self.spr)
        self._record_buf = np.empty((1, 2 * self.model.n))
        self.k = 0
        self.models = ModelCache()   # candidates built (parameter changes), by parameter set
        self._last_request = self.initial_torque
        engine = self.engine
        #: The run inputs the node takes, by name, each held until set again: the switching elements'
        #: (a clutch's u 0..1, the brake's, the requested gear) and, with the hybrid engine, the road
        #: grade (rad, in place of ``alpha``).
        self.input_names = engine.inputs + (GRADE,) if engine is not None else ()
        # before any command each input is the engine's default (a clutch closed, the brake released,
        # the start gear), not 1
        self._inputs = np.array(engine.input_defaults, float) if engine is not None else np.zeros(0)
        self._grade = None   # None: alpha (the engine's one resistance row, the same numbers as without)
        self._block = None   # the hybrid engine's block of the last tick
        self._a_rec = math.nan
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

    @property
    def engine(self) -> HybridEngine | None:
        """The hybrid engine of a model with friction clutches or several dead zones, else None."""
        integ = self.integrator
        return integ if isinstance(integ, HybridEngine) and not isinstance(integ, Plant) else None

    def set_input(self, name: str, value: float) -> float:
        """Hold ``value`` on input ``name`` from the next tick; returns the value applied.

        A clutch's or the brake's engagement (0 … 1, clamped); the requested
        ``gear``, a whole number 0 (neutral) … n, refused otherwise (never
        clamped: a gear out of range is a wrong command, not a saturated one);
        the road ``grade`` (rad, |grade| < π/2). NaN or infinity is refused.
        Refusals raise ParameterError and leave the input as it was.
        """
        if name not in self.input_names:
            raise ParameterError(f"input '{name}': no element of the '{self.model.variant}' model reads it; "
                                 f"expected one of {', '.join(self.input_names) or 'none'}")
        if name == 'gear':
            n = self.engine.gearbox.n_gears
            if not (math.isfinite(value) and value == round(value) and 0 <= value <= n):
                raise ParameterError(f'gear {value:g} refused; expected a whole number 0 (neutral) … {n}')
            v = float(value)
        elif name == GRADE:
            if not (math.isfinite(value) and abs(value) < math.pi / 2):
                raise ParameterError(f'grade = {value!r} rad; expected a finite angle, |grade| < π/2')
            self._grade = None if float(value) == self.engine.grade0 else float(value)
            return float(value)
        else:
            if not math.isfinite(value):
                raise ParameterError(f"input '{name}' = {value!r}; expected a finite number 0 … 1")
            v = min(max(float(value), 0.0), 1.0)
        self._inputs[self.input_names.index(name)] = v
        return v

    def input_value(self, name: str) -> float:
        """The value input ``name`` holds now (the grade: ``alpha`` until one is given)."""
        if name == GRADE:
            return self.engine.grade0 if self._grade is None else self._grade
        return float(self._inputs[self.input_names.index(name)])

    # -- the switching elements' state, at the current instant ------------------------------
    @property
    def clutch_index(self) -> int | None:
        """The index of the friction clutch named ``clutch`` (with its disc) among the engine's clutches, or None."""
        eng = self.engine
        if eng is None or 'clutch_disc' not in self.model.joints:
            return None
        names = [el.input_name for el, _ in self.model.clutches]
        return names.index('clutch') if 'clutch' in names else None

    @property
    def has_gearbox(self) -> bool:
        """The model has the gearbox tables (a requested ``gear`` input)."""
        return self.engine is not None and self.engine.gearbox is not None

    def clutch_state(self) -> tuple[float, float, float, float]:
        """(u after its lag, slip q1' − q2' rad/s, torque transmitted N·m, mode code) of the clutch at x_k.

        The mode and the lag's output stand where the last tick left them; the
        torque is the friction while sliding, the holding torque while stuck
        (the constraint's force at x_k in the current mode), as the hybrid
        engine's records compute it.
        """
        from .hybrid import _inputs, _key, _lam, q11
        eng, c, m = self.engine, self.clutch_index, self.model
        z = eng.z
        slip = float(z[m.n + m.flywheel] - z[m.n + m.joints.index('clutch_disc')])
        u_all = np.concatenate([np.asarray(eng.lag_u, float), eng.sync_on.astype(float)])
        tmax = np.where(u_all > 0, u_all * eng.cl_cap, 0.0)
        mode = int(eng.cl_mode[c])
        key = _key(eng.dz_reg, eng.cl_mode, eng.ms_on)
        if eng.slot_of[key] < 0:   # a mode no step has run in yet (the start): its matrices now
            eng._add(int(key))
        slot = eng.slot_of[key]
        torque = math.nan
        if slot >= 0:
            u = np.empty(eng.nu)
            _inputs(u, eng.delivered(self._last_request), q11(z, eng.rc_now), eng.dz_reg, eng.dz_alpha, eng.cl_mode,
                    tmax, eng.cl_sp, eng.tw, eng.tf, eng.tl, z, eng.n, eng.ms_on, eng.ms_off)
            torque = float(_lam(eng.Lx, eng.Lu, slot, c, z, u) if mode == 0 else u[2 + eng.D + c])
        return float(eng.lag_u[c]), slip, torque, float(mode)

    def gearbox_state(self) -> tuple[float, float, tuple, tuple]:
        """(gear engaged (0 while changing), gear requested, each stage's 1/0 engaged, each stage's slip rad/s) at x_k."""
        eng = self.engine
        mesh = np.array(eng.st_mesh, np.int64)
        target = np.where(mesh >= 0, mesh, np.array(eng.st_target, np.int64))
        slip = eng._stage_slip(eng.z[None], target[None])
        return (float(eng.engaged_gear), float(eng.requested), tuple(float(k >= 0) for k in mesh),
                tuple(float(v) for v in slip[0]))

    def take_log(self) -> list[str]:
        """The engine's new log lines since the last call (a shift waiting under load, ...)."""
        eng = self.engine
        if eng is None:
            return []
        seen = getattr(self, '_log_seen', 0)
        if seen > len(eng.log):   # the engine was reset (a new model, ~/reset)
            seen = 0
        self._log_seen = len(eng.log)
        return eng.log[seen:]

    def recorded_state(self, x: np.ndarray) -> np.ndarray:
        """x_k as the record has it, once tick k is advanced from its state ``x``.

        ``x`` itself, but with a hybrid engine whose tick began with a clutch
        locking (the speeds projected onto the lock): the state after that.
        """
        return self._x_rec if self.engine is not None else x

    def recorded_acceleration(self, M_e: float, x: np.ndarray) -> float:
        """a_k as the record has it, once tick k is advanced under M_e (N·m) from its state ``x``.

        The hybrid engine's own (with the modes of tick k, its clutch inputs
        applied), else :meth:`acceleration` of ``x``.
        """
        if self.engine is not None:
            return float(self._a_rec)
        return self.acceleration(M_e, x)

    def _warm_up(self) -> None:
        # The first call of a compiled loop loads it from numba's cache (~0.2 s):
        # pay that here, not in the first real-time tick.
        if self.engine is not None:
            import copy
            probe = copy.deepcopy(self.engine)
            probe.run(np.full(self.spr, self.initial_torque), self.spr,
                      np.repeat(self._inputs[:, None], self.spr, axis=1))
            return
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
        """x at t = 0: the equilibrium under ``initial_torque`` (or zeros with start_at_rest, or the run's initial_state)."""
        engine = self.engine
        if engine is not None:
            n2 = 2 * self.model.n
            z = np.zeros(engine.nz)
            if self.run.initial_state is not None:
                z[:n2] = given_state(self.model, self.run)
            elif not self.run.start_at_rest:
                z[:n2] = self.model.equilibrium(self.initial_torque, self.run.initial_speed)
            if engine.lag:
                z[n2] = self.initial_torque
            engine.reset(z, self.initial_torque, self._inputs)
            return z[:n2].copy()
        if self.run.initial_state is not None:
            raise ParameterError("initial_state is taken by models with switching elements only; leave it [] "
                                 "(the equilibrium) or use start_at_rest / initial_speed")
        plant = self.plant
        if plant is not None:
            z = (np.zeros(plant.nz) if self.run.start_at_rest
                 else plant.equilibrium(self.initial_torque, self.run.initial_speed))
            plant.reset(z, self.initial_torque)
            return z[:2 * self.model.n].copy()
        if self.run.start_at_rest:
            return np.zeros(2 * self.model.n)
        return self.model.equilibrium(self.initial_torque, self.run.initial_speed)

    def reset(self, initial_torque: float | None = None) -> None:
        """Back to the starting equilibrium of the current model; the clock (k) runs on."""
        if initial_torque is not None:
            self.initial_torque = float(initial_torque)
        self.x = self.initial_state()

    # -- one tick ------------------------------------------------------------
    def acceleration(self, M_e: float, x: np.ndarray | None = None) -> float:
        """a_k = r_d·q11''(x_k) under M_e (N·m), m/s² (eq 20); of state ``x`` if given."""
        if self.engine is not None and (x is None or x is self.x):
            eng = self.engine
            a = eng.preview_acceleration(eng.delivered(M_e), self._inputs)
            if math.isnan(a):   # a mode no step has run in yet (the start): its matrices, then a
                from .hybrid import _key
                key = int(_key(eng.dz_reg, eng.cl_mode, eng.ms_on))
                if eng.slot_of[key] < 0:
                    eng._add(key)
                    a = eng.preview_acceleration(eng.delivered(M_e), self._inputs)
            return a
        return float(self.model.acceleration(self.x if x is None else x, M_e))

    def torque_applied(self, M_e: float, throttle: float | None = None) -> float:
        """The torque delivered to the flywheel from tick k when M_e (N·m) is requested, N·m.

        M_e itself for the ideal engine; with the HIL plant, the lag's state or
        the delayed, mapped request. ``throttle`` (0..1): the throttle command
        behind M_e, which an engine map reads itself (M_drag + u·(M_full − M_drag)).
        """
        plant = self.plant
        if plant is None:
            engine = self.engine
            return float(M_e) if engine is None else engine.delivered(M_e)
        if throttle is not None and plant.has_map:
            return plant.delivered(throttle, True)
        return plant.delivered(M_e)

    def advance(self, M_e: float, throttle: float | None = None, records: int = 1) -> np.ndarray:
        """Hold M_e (N·m) over ``records`` publish periods: x_k -> x_{k+records}, k += records; returns the new x.

        ``throttle`` (0..1, optional): the throttle command behind M_e; the HIL
        plant's engine map takes it instead of M_e (without a map it is ignored:
        M_e already is M_emin + u·(M_emax − M_emin)). ``records`` > 1 (an FMU's
        communication step): the periods run as one stretch of steps, the
        inputs held; :meth:`recorded_state` and :meth:`recorded_acceleration`
        are then those of tick k.
        """
        steps = self.spr * records
        buf = self._torque_buf if records == 1 else np.empty(steps)
        buf[:] = M_e
        self._last_request = float(M_e)
        integ = self.integrator
        if self.engine is not None:
            b = integ.run(buf, steps, self._inputs[:, None], grade=self._grade)   # a column: held over the steps
            self._block = b
            self._a_rec = b.acceleration[0]
            self._x_rec = b.states[0, :2 * self.model.n]
            x = integ.z[:2 * self.model.n].copy()
        elif self.plant is not None:
            if throttle is not None and integ.has_map:
                integ.run(np.full(steps, float(throttle)), steps, throttle=True)
            else:
                integ.run(buf, steps)
            x = integ.z[:2 * self.model.n].copy()
        else:
            x = integ.advance(self.x, buf, steps, self._record_buf)
        # one sum for a dozen values (a finite state cannot sum to NaN; only an overflow to inf, checked)
        if not math.isfinite(x.sum()) and not np.all(np.isfinite(x)):
            raise FloatingPointError(
                f'the state became non-finite at t = {self.stamp_of(self.k + records) / 1e9:.6g} s '
                f'(M_e = {M_e!r} N·m); the simulation stops rather than publish it')
        self.x = x
        self.k += records
        return x

    # -- parameter changes ------------------------------------------------------
    def candidate(self, changes: Mapping[str, Any], base: Params | None = None) -> Candidate:
        """Validate model-parameter changes on top of ``base`` (default: the current ones).

        Raises ParameterError (bad value, unknown name) or UnstableStepError
        (the integrator's step would be unstable for the changed model), each
        naming the parameter, the value and what was expected. A parameter set
        built before (one of the last :data:`MODEL_CACHE`) is not built again:
        its model and integrator are taken again (:meth:`apply` resets the
        integrator's state).
        """
        base = base or self.params
        for name in changes:
            if name not in SPEC_BY_NAME:
                raise ParameterError(f"'{name}' is not a model parameter")
        params = base.replace(**dict(changes))
        key = params_key(params)
        built = self.models.get(key)
        if built is not None:
            return Candidate(params, built.model, built.integrator, dict(changes), key)
        desc = ', '.join(f'{k} = {v!r}' for k, v in changes.items())
        try:
            model, integ = _build(params, self.run.model, self.run.integrator, self.run.step)
        except UnstableStepError as exc:
            raise UnstableStepError(f'{desc} refused: {exc}') from None
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ParameterError(f'{desc} refused: {exc}') from None
        cand = Candidate(params, model, integ, dict(changes), key)
        self.models.put(key, cand)
        return cand

    def carry_over_refusal(self, cand: Candidate | None = None) -> str | None:
        """Why the state would not carry over to ``cand`` exactly, or None where it does.

        :meth:`apply` takes any candidate (each switching element's mode taken
        again from the state); a runner that promises the same run as one built
        with the new parameters (the FMU) refuses where this says why. Without
        ``cand``: the current model's side only (its switching elements).
        """
        if self.engine is not None:
            return (f"of a model with switching elements ({' and '.join(self.model.nonlinear)}): their modes "
                    'cannot carry over to a rebuilt model')
        if cand is None:
            return None
        new = cand.integrator
        if isinstance(new, HybridEngine) and not isinstance(new, Plant):
            return f"that gives the model switching elements ({' and '.join(cand.model.nonlinear)})"
        # the HIL plant's z, delay line and contact state carry over only into a plant of the same shape
        shape = [(i.nz, i.delay_steps, i.has_dz) if isinstance(i, Plant) else None for i in (self.integrator, new)]
        if shape[0] != shape[1]:
            return ('that turns a part of the HIL plant on or off, or changes engine_delay (backlash, engine_lag '
                    'or engine_delay from or to 0): the state cannot carry over')
        return None

    def apply(self, cand: Candidate) -> None:
        """Swap in a validated model between ticks; the state carries over (same coordinates)."""
        if cand.model.n != self.model.n:  # pragma: no cover - the variant is read-only
            raise ValueError('a parameter change cannot change the number of coordinates')
        old = self.plant
        new = cand.integrator if isinstance(cand.integrator, Plant) else None
        if isinstance(cand.integrator, HybridEngine) and new is None:
            # the state carries over; each element's mode is taken again from it
            z = np.zeros(cand.integrator.nz)
            z[:2 * self.model.n] = self.x
            if cand.integrator.lag:
                z[2 * self.model.n] = self.engine.delivered(self._last_request) if self.engine else self._last_request
            cand.integrator.reset(z, self._last_request, self._inputs)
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
