"""Offline runs of a :class:`~truck_drivetrain.run.Run`: model + integrator + manoeuvre, as fast as they go.

:func:`simulate` returns the record as arrays; :func:`iter_simulation` streams it
block by block (flat memory for hour-long runs); :func:`record` writes it to
an MCAP file with the same topics and stamps the simulator node publishes.

A record instant t_r = r / rate carries the state x(t_r), the torque M_e
applied from t_r over the next step, and the acceleration
a(t_r) = r_d·q11''(t_r) under that torque.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from .integrators import Integrator, simulate_adaptive
from .model import DrivetrainModel
from .params import ParameterError, Params
from .hybrid import HybridEngine, uses_hybrid
from .plant import Plant, uses_plant
from .run import PAPER_DURATION, Run

__all__ = ['SimulationResult', 'Block', 'simulate', 'iter_simulation', 'record', 'PAPER_DURATION']


@dataclass
class Block:
    """A stretch of the record: times (s), stamps (ns), states (N, 2n), M_e (N·m), a (m/s²)."""

    t: np.ndarray
    stamps_ns: np.ndarray
    states: np.ndarray
    torque: np.ndarray
    acceleration: np.ndarray
    #: The HIL plant only (else None): the torque requested (N·m, the commands as received;
    #: ``torque`` is then the torque delivered) and contact changes in each record period.
    commands: np.ndarray | None = None
    contact_changes: np.ndarray | None = None
    #: Friction clutches only (else None): each clutch's mode (±1 sliding, 0 stuck, 2 free) and the
    #: torque it transmits to its driven side (N·m), at each record instant, (N, C).
    clutch_modes: np.ndarray | None = None
    clutch_torque: np.ndarray | None = None
    #: The model's clutches' engagement u after the actuator lag, (N, C_model); with a gearbox the
    #: gear engaged and requested (N,) and each stage's engaged flag, ratio, slip (rad/s at its
    #: input), mesh torque (N·m at its input), mesh index and engagement offset (N, 3): see
    #: :class:`truck_drivetrain.hybrid.HybridBlock`.
    clutch_input: np.ndarray | None = None
    gear: np.ndarray | None = None
    gear_requested: np.ndarray | None = None
    stage_engaged: np.ndarray | None = None
    stage_ratio: np.ndarray | None = None
    stage_slip: np.ndarray | None = None
    stage_torque: np.ndarray | None = None
    stage_mesh: np.ndarray | None = None
    stage_offset: np.ndarray | None = None


@dataclass
class SimulationResult(Block):
    """The whole record of a run, with the model it came from."""

    model: DrivetrainModel = None
    run: Run = None
    #: The hybrid engine that ran it (switching elements only; else None): its located
    #: ``events``, ``clutch_heat``, ``engine_work`` and energies.
    engine: HybridEngine | None = None

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, :self.model.n]

    @property
    def velocities(self) -> np.ndarray:
        return self.states[:, self.model.n:]

    @property
    def wheel_angle(self) -> np.ndarray:
        """q11, rad."""
        return self.states[:, self.model.wheel]


def _initial_state(model: DrivetrainModel, run: Run) -> np.ndarray:
    if run.initial_state is not None:
        return given_state(model, run)
    if run.start_at_rest:
        return np.zeros(2 * model.n)
    return model.equilibrium(run.start_torque(model.params), run.initial_speed)


def given_state(model: DrivetrainModel, run: Run) -> np.ndarray:
    """The run's ``initial_state`` as x0 (2n,), refused (ParameterError) if its length is not the model's."""
    x0 = np.array(run.initial_state, float)
    if x0.shape != (2 * model.n,):
        raise ParameterError(f'initial_state has {x0.size} values; expected {2 * model.n}: the angles (rad) '
                             f'then the speeds (rad/s) of {", ".join(model.joints)}')
    return x0


def _make_block(model, r0, states, torque, rate) -> Block:
    r = np.arange(r0, r0 + len(states))
    return Block(r / rate, np.round(r * (1e9 / rate)).astype(np.int64), states, torque,
                 model.acceleration(states, torque))


#: The gearbox's per-record arrays of a Block (None without a gearbox).
GEARBOX_FIELDS = ('gear', 'gear_requested', 'stage_engaged', 'stage_ratio', 'stage_slip', 'stage_torque',
                  'stage_mesh', 'stage_offset')


#: The run input of the road's inclination (rad, in place of ``alpha``; the hybrid engine's ``grade``).
GRADE = 'grade'


def _prepare(run: Run, params: Params | None, model: DrivetrainModel | None, dissipation: bool = False):
    # Everything that can refuse the run, before anything is run or written.
    run.offline()
    model = model or DrivetrainModel(params or Params(), run.model)
    if model.params.sensors:   # refuses a sensor_delay off the record period
        from .sensors import Sensors
        Sensors(model.params, run.rate)
    if run.initial_state is not None:
        given_state(model, run)
    if uses_hybrid(model) or GRADE in dict(run.inputs or ()):
        # switching elements (friction clutches, several dead zones), or a road grade over time (the
        # resistance as an input per step): the hybrid engine, exact per mode
        if run.adaptive or run.integrator != 'exact':
            raise ParameterError(f"integrator = '{run.integrator}'{' (adaptive)' if run.adaptive else ''} with "
                                 f"switching elements ({' and '.join(model.nonlinear)}); they run 'exact' at a "
                                 'fixed step (each mode\'s exact discretisation, mode changes located)')
        engine = HybridEngine(model, run.step, dissipation=dissipation)
        run.element_inputs(engine.inputs + (GRADE,), 0)   # refuses an input no element reads
        return model, engine
    if run.inputs:
        run.element_inputs((), 0)
    if uses_plant(model):
        # the HIL plant (backlash, engine dynamics): exact per contact state, fixed step; the Plant
        # refuses another integrator and an engine_delay that is not a whole number of steps
        if run.adaptive:
            raise ParameterError(f"adaptive stepping with the HIL plant ({' and '.join(model.nonlinear)}); "
                                 "the plant runs 'exact' at a fixed step")
        return model, Plant(model, run.step, run.integrator)
    integ = None if run.adaptive else Integrator(model, run.integrator, run.step)  # UnstableStepError
    return model, integ


def iter_simulation(run: Run, block_records: int = 10000, model: DrivetrainModel | None = None, *,
                    params: Params | None = None) -> Iterator[Block]:
    """Run ``run`` and yield the record in blocks of at most ``block_records``.

    ``params`` is the truck (default Table 1); ``model`` may be passed
    instead when the caller has built it already (its params, ``run.model``).
    """
    model, integ = _prepare(run, params, model)
    yield from _blocks(run, model, integ, block_records)


def _blocks(run: Run, model: DrivetrainModel, integ, block_records: int):
    if isinstance(integ, Plant):
        yield from _plant_blocks(run, model, integ, block_records)
        return
    if isinstance(integ, HybridEngine):
        yield from _hybrid_blocks(run, model, integ, block_records)
        return
    x0 = _initial_state(model, run)
    profile = run.torque_input(model.params)
    n_rec = run.n_records
    if run.adaptive:
        t_rec = np.arange(n_rec) / run.rate
        states, _ = simulate_adaptive(model, x0, profile, t_rec, rtol=run.rtol, h0=run.step,
                                      breakpoints=profile.jumps(run.duration))
        torque = profile(t_rec + 1e-9 / run.rate)
        for r0 in range(0, n_rec, block_records):
            sl = slice(r0, r0 + block_records)
            yield _make_block(model, r0, states[sl], torque[sl], run.rate)
        return
    spr = run.steps_per_record
    x = x0
    for r0 in range(0, n_rec, block_records):
        count = min(block_records, n_rec - r0)
        k0 = r0 * spr
        t_steps = (k0 + np.arange(count * spr)) * run.step
        torque_steps = profile(t_steps + run.step * 1e-6)
        states, torque = next(integ.run(x, torque_steps, spr, block_records=count))
        x = integ.final_state
        yield _make_block(model, r0, states, torque, run.rate)


def _hybrid_blocks(run: Run, model: DrivetrainModel, engine: HybridEngine, block_records: int):
    profile = run.torque_input(model.params)
    m0 = run.start_torque(model.params)
    z0 = np.zeros(engine.nz)
    z0[:2 * model.n] = _initial_state(model, run)
    if engine.lag:
        z0[2 * model.n] = m0
    spr, n_rec = run.steps_per_record, run.n_records
    inputs = run.element_inputs(engine.inputs + (GRADE,), defaults=engine.input_defaults + (engine.grade0,))
    # the road grade only when given: without it the engine keeps alpha's one row (the same numbers)
    grade = inputs[-1] if GRADE in dict(run.inputs or ()) else None
    inputs = inputs[:-1]
    engine.reset(z0, m0, inputs[:, 0] if inputs.shape[1] else None)
    for r0 in range(0, n_rec, block_records):
        count = min(block_records, n_rec - r0)
        k0 = r0 * spr
        t_steps = (k0 + np.arange(count * spr)) * run.step
        cmd = profile(t_steps + run.step * 1e-6)
        b = engine.run(cmd, spr, inputs[:, k0:k0 + count * spr],
                       grade=None if grade is None else grade[k0:k0 + count * spr])
        r = np.arange(r0, r0 + count)
        yield Block(r / run.rate, np.round(r * (1e9 / run.rate)).astype(np.int64), b.states[:, :2 * model.n],
                    b.torque_applied, b.acceleration, cmd[::spr].copy(), b.events, b.clutch_modes,
                    b.clutch_torque, b.clutch_input, *(getattr(b, f) for f in GEARBOX_FIELDS))


def _plant_blocks(run: Run, model: DrivetrainModel, plant: Plant, block_records: int):
    # the HIL plant (truck_drivetrain.plant): backlash, engine delay, lag and map
    profile = run.torque_input(model.params)
    m0 = run.start_torque(model.params)
    z0 = np.zeros(plant.nz) if run.start_at_rest else plant.equilibrium(m0, run.initial_speed)
    if run.initial_state is not None:
        z0[:2 * model.n] = given_state(model, run)
    plant.reset(z0, m0)
    spr, n_rec = run.steps_per_record, run.n_records
    for r0 in range(0, n_rec, block_records):
        count = min(block_records, n_rec - r0)
        k0 = r0 * spr
        t_steps = (k0 + np.arange(count * spr)) * run.step
        cmd = profile(t_steps + run.step * 1e-6)
        b = plant.run(cmd, spr)
        r = np.arange(r0, r0 + count)
        x = b.states[:, :2 * model.n]
        # a from the model (as the node's Stepper computes it; the kernel's agrees to rounding)
        yield Block(r / run.rate, np.round(r * (1e9 / run.rate)).astype(np.int64), x,
                    b.torque_applied, model.acceleration(x, b.torque_applied), cmd[::spr].copy(),
                    b.contact_changes)


def simulate(run: Run | None = None, *, params: Params | None = None, dissipation: bool = False,
             **fields) -> SimulationResult:
    """Run ``run`` on the truck ``params`` (default Table 1) and return its whole record.

    Give a :class:`~truck_drivetrain.run.Run` as ``run``, or its fields as ``fields``.
    ``dissipation``: a hybrid run also books the dampers' dissipation
    (``result.engine.damping_dissipation``, J), exactly, at about twice the cost.

    Examples
    --------
    >>> res = simulate(duration=1.0)
    >>> res.acceleration.shape
    (100,)
    """
    run = run or Run(**fields)
    model, integ = _prepare(run, params, None, dissipation)
    blocks = list(_blocks(run, model, integ, 10000))
    keys = ['t', 'stamps_ns', 'states', 'torque', 'acceleration']
    if blocks and blocks[0].commands is not None:
        keys += ['commands', 'contact_changes']
    if blocks and blocks[0].clutch_modes is not None:
        keys += ['clutch_modes', 'clutch_torque', 'clutch_input']
    if blocks and blocks[0].gear is not None:
        keys += list(GEARBOX_FIELDS)
    cat = {k: np.concatenate([getattr(b, k) for b in blocks]) for k in keys}
    res = SimulationResult(**cat, model=model, run=run)
    if isinstance(integ, HybridEngine) and not isinstance(integ, Plant):
        res.engine = integ
    return res


class _Progress:
    """A one-line progress report on stderr, only for runs longer than a few seconds."""

    def __init__(self, total_s: float, stream=sys.stderr, after: float = 2.0):
        self.total, self.stream, self.after = total_s, stream, after
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.shown = False

    def update(self, done_s: float):
        now = time.perf_counter() - self.t0
        if now < self.after or now - self.last < 1.0:
            return
        self.last, self.shown = now, True
        end = '\r' if self.stream.isatty() else '\n'
        self.stream.write(f'  simulated {done_s:,.0f} / {self.total:,.0f} s '
                          f'({100 * done_s / self.total:.0f} %, {done_s / now:,.0f}x real time){end}')
        self.stream.flush()

    def close(self):
        if self.shown and self.stream.isatty():
            self.stream.write('\n')


class PlantTopics:
    """The HIL plant's recorded topics beside the state topics (written only when the plant is on).

    - ``engine/torque``: the torque requested at each record instant, as the
      commands were received (``engine/torque_applied`` is the delivered one),
      when the engine has dynamics;
    - ``drivetrain/backlash`` (sensor_msgs/JointState), with backlash: joint
      ``half_shafts`` (position θ = q_wheel − q_gear10 in rad, velocity θ' in
      rad/s, effort the half-shaft torque −2c_u·D(θ) in N·m, drive positive)
      and joint ``play_open`` (position 1.0 while |θ| <= α, else 0.0);
    - ``sensors/speeds`` (JointState, joints ``wheel`` and ``flywheel``) and
      ``sensors/acceleration`` (AccelStamped), with ``sensors`` true,
      stamped with the measurement time (truck_drivetrain.sensors);
    - ``drivetrain/clutch`` (JointState), with the friction clutch: joint
      ``clutch`` (position the engagement u after the actuator lag, velocity
      the slip q1' − q2' in rad/s, effort the torque it transmits in N·m)
      and joint ``mode`` (position the mode code: ±1 sliding, 0 stuck, 2 free);
    - ``drivetrain/gearbox`` (JointState), with the gearbox tables: joints
      ``gear`` (position the gear engaged, 0 in neutral or while changing),
      ``requested`` (position the gear asked for) and ``splitter``, ``main``,
      ``range`` (position 1 engaged / 0 not, velocity the slip at the stage's
      input in rad/s).
    """

    def __init__(self, model: DrivetrainModel, params: Params, rate: float):
        from .sensors import Sensors
        self.model = model
        self.sensors = Sensors(params, rate) if params.sensors else None
        self.engine = model.engine_dynamics.active
        inputs = [el.input_name for el, _ in model.clutches]
        self.clutch = inputs.index('clutch') if 'clutch' in inputs and 'clutch_disc' in model.joints else None

    def write(self, rec, b: Block) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        m = self.model
        if self.engine and b.commands is not None:
            rec.write_rows('engine/torque', Float64(), b.stamps_ns, {'data': b.commands})
        if m.dead_zone is not None:
            el, a = m.dead_zone
            theta = b.states[:, :m.n] @ a
            zero = np.zeros_like(theta)
            opened = (np.abs(theta) <= el.alpha).astype(float)
            js = JointState(name=['half_shafts', 'play_open'], position=[0.0, 0.0], velocity=[0.0, 0.0],
                            effort=[0.0, 0.0])
            js.header.frame_id = 'base_link'
            rec.write_rows('drivetrain/backlash', js, b.stamps_ns, {
                'position': np.stack([theta, opened], axis=1),
                'velocity': np.stack([b.states[:, m.n:2 * m.n] @ a, zero], axis=1),
                'effort': np.stack([m.shaft_torques(b.states)[el.name], zero], axis=1)})
        if self.clutch is not None and b.clutch_modes is not None:
            c, v = self.clutch, b.states[:, m.n:2 * m.n]
            zero = np.zeros(len(b.t))
            js = JointState(name=['clutch', 'mode'], position=[0.0, 0.0], velocity=[0.0, 0.0], effort=[0.0, 0.0])
            js.header.frame_id = 'base_link'
            rec.write_rows('drivetrain/clutch', js, b.stamps_ns, {
                'position': np.stack([b.clutch_input[:, c], b.clutch_modes[:, c].astype(float)], axis=1),
                'velocity': np.stack([v[:, m.flywheel] - v[:, m.joints.index('clutch_disc')], zero], axis=1),
                'effort': np.stack([b.clutch_torque[:, c], zero], axis=1)})
        if b.gear is not None:
            zero = np.zeros(len(b.t))
            names = ['gear', 'requested', 'splitter', 'main', 'range']
            js = JointState(name=names, position=[0.0] * 5, velocity=[0.0] * 5, effort=[0.0] * 5)
            js.header.frame_id = 'base_link'
            rec.write_rows('drivetrain/gearbox', js, b.stamps_ns, {
                'position': np.column_stack([b.gear, b.gear_requested, b.stage_engaged]).astype(float),
                'velocity': np.column_stack([zero, zero, b.stage_slip]),
                'effort': np.zeros((len(b.t), 5))})
        if self.sensors is not None:
            w, f = m.wheel, m.flywheel
            meas = self.sensors.measure(b.stamps_ns, b.states[:, w], b.states[:, f], b.states[:, m.n + w],
                                        b.states[:, m.n + f], b.acceleration)
            if len(meas):
                write_sensors(rec, meas)


def write_sensors(rec, meas) -> None:
    """Record :class:`~truck_drivetrain.sensors.Measurements` on sensors/speeds and sensors/acceleration."""
    from geometry_msgs.msg import AccelStamped
    from sensor_msgs.msg import JointState
    js = JointState(name=['wheel', 'flywheel'], position=[0.0, 0.0], velocity=[0.0, 0.0])
    js.header.frame_id = 'base_link'
    rec.write_rows('sensors/speeds', js, meas.stamps_ns, {
        'position': np.stack([meas.wheel_angle, meas.engine_angle], axis=1),
        'velocity': np.stack([meas.wheel_speed, meas.engine_speed], axis=1)})
    acc = AccelStamped()
    acc.header.frame_id = 'base_link'
    rec.write_rows('sensors/acceleration', acc, meas.stamps_ns, {'accel.linear.x': meas.acceleration})


def record(run: Run, path, *, params: Params | None = None,
           progress: bool | Callable[[float], None] = True,
           metadata: dict[str, str] | None = None) -> dict:
    """Run ``run`` on the truck ``params`` (default Table 1) and write the node's MCAP recording to ``path``.

    ``progress``: True shows a progress line on stderr for runs longer than a
    few seconds, a callable gets the simulated seconds done. ``metadata``
    (str -> str) is added to the file's metadata record. Returns a summary:
    path, records, simulated and wall seconds, real-time factor.
    """
    from .recording import Recorder  # the writer pulls in rclpy's serialisation

    model, integ = _prepare(run, params, None)   # refuse before the file exists
    meta = {'model': model.variant, 'integrator': run.integrator, 'step': repr(run.step),
            'rate': repr(run.rate), 'source': 'truck-drivetrain simulate'}
    if model.params.plant_changes:   # the HIL plant's settings (absent with the defaults)
        import json
        meta['plant'] = json.dumps({k: list(v) if isinstance(v, tuple) else v
                                    for k, v in model.params.plant_changes.items()})
    meta.update(metadata or {})
    bar = _Progress(run.duration) if progress is True else None
    extra = PlantTopics(model, model.params, run.rate) if model.params.plant_changes else None
    t0 = time.perf_counter()
    n = 0
    with Recorder(path, model.joints, metadata=meta) as rec:
        for b in _blocks(run, model, integ, 10000):
            rec.write_states(b.stamps_ns, b.states[:, :model.n], b.states[:, model.n:],
                             b.acceleration, b.torque)
            if extra is not None:
                extra.write(rec, b)
            n += len(b.t)
            if bar:
                bar.update(n / run.rate)
            elif callable(progress):
                progress(n / run.rate)
    wall = time.perf_counter() - t0
    if bar:
        bar.close()
    return {'path': str(path), 'records': n, 'simulated_s': n / run.rate, 'wall_s': wall,
            'real_time_factor': (n / run.rate) / wall if wall > 0 else math.inf}
