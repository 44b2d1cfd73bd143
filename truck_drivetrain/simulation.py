"""Offline runs of a scenario: model + integrator + torque profile, as fast as they go.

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
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from .integrators import METHODS, Integrator, simulate_adaptive
from .model import VARIANTS, DrivetrainModel
from .params import Params
from .plant import Plant, uses_plant
from .profiles import Profile, paper_pulse

__all__ = ['RunSpec', 'SimulationResult', 'Block', 'steps_per_record', 'simulate',
           'iter_simulation', 'record']

#: The paper's record: 4096 points at 0.01 s.
PAPER_DURATION = 40.96


def steps_per_record(step: float, rate: float) -> int:
    """Model steps per record (publish) period for ``step`` (s) and ``rate`` (Hz).

    Raises ValueError unless it is a whole number.
    """
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f'step = {step!r} s; expected a positive number of seconds')
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f'rate = {rate!r} Hz; expected a positive number')
    ratio = 1.0 / (step * rate)
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ValueError(f'rate {rate:g} Hz is not a whole number of {step * 1e3:g} ms steps '
                         f'({ratio:.4g} steps per record); choose a rate that divides 1/step = '
                         f'{1 / step:g} Hz')
    return n


@dataclass(frozen=True)
class RunSpec:
    """What to run (SI units): model variant, integrator, steps, scenario."""

    params: Params = field(default_factory=Params)
    variant: str = 'paper'
    method: str = 'exact'
    step: float = 0.001            #: integrator step, s
    rate: float = 100.0            #: record (publish) rate, Hz
    duration: float = PAPER_DURATION  #: simulated time, s
    profile: Profile | None = None  #: engine torque M_e(t), N·m; None: the paper pulse
    initial_torque: float | None = None  #: N·m for the starting equilibrium; None: profile(0)
    start_at_rest: bool = False    #: start from x = 0 (the paper's start-up transient)
    initial_speed: float = 0.0     #: m/s, vehicle speed at t = 0 (series only; see equilibrium)
    adaptive: bool = False         #: kutta-merson with step-size control (offline only)
    rtol: float = 1e-8             #: adaptive tolerance, relative

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"model = '{self.variant}'; expected one of {', '.join(VARIANTS)}")
        if self.method not in METHODS:
            raise ValueError(f"integrator = '{self.method}'; expected one of {', '.join(METHODS)}")
        if self.adaptive and self.method != 'kutta-merson':
            raise ValueError("adaptive stepping needs integrator 'kutta-merson'")
        steps_per_record(self.step, self.rate)
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f'duration = {self.duration!r} s; expected a positive number')
        n = self.duration * self.rate
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f'duration {self.duration:g} s is not a whole number of records at '
                             f'{self.rate:g} Hz')
        if self.initial_speed != 0.0 and self.variant == 'paper':
            raise ValueError(f"initial speed = {self.initial_speed:g} m/s: the 'paper' model is tied "
                             "to ground and cannot roll; use --model series or 0")
        if self.initial_speed != 0.0 and self.start_at_rest:
            raise ValueError('an initial speed and start-at-rest contradict each other; give one')
        if self.params.plant_changes:
            # the HIL plant: the model refuses it for 'paper', the plant a delay that is not a
            # whole number of steps or another integrator, the sensors a delay off the record period
            model = DrivetrainModel(self.params, self.variant)
            if uses_plant(model):
                if self.adaptive:
                    raise ValueError(f"adaptive stepping with the HIL plant ({' and '.join(model.nonlinear)}); "
                                     "the plant runs 'exact' at a fixed step")
                Plant(model, self.step, self.method)
            if self.params.sensors:
                from .sensors import Sensors
                Sensors(self.params, self.rate)
        if self.method != 'exact' and not self.adaptive and not self.params.plant_changes:
            # refuse an unstable explicit step before anything is run or written
            Integrator(DrivetrainModel(self.params, self.variant), self.method, self.step)

    @property
    def torque_profile(self) -> Profile:
        if self.profile is not None:
            return self.profile
        return paper_pulse(self.params.M_emin, self.params.M_emax)

    @property
    def n_records(self) -> int:
        return int(round(self.duration * self.rate))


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


@dataclass
class SimulationResult(Block):
    """The whole record of a run, with the model it came from."""

    model: DrivetrainModel = None
    spec: RunSpec = None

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


def _initial_state(model: DrivetrainModel, spec: RunSpec) -> np.ndarray:
    if spec.start_at_rest:
        return np.zeros(2 * model.n)
    m0 = spec.initial_torque if spec.initial_torque is not None else float(spec.torque_profile(0.0))
    return model.equilibrium(m0, spec.initial_speed)


def _make_block(model, r0, states, torque, rate) -> Block:
    r = np.arange(r0, r0 + len(states))
    return Block(r / rate, np.round(r * (1e9 / rate)).astype(np.int64), states, torque,
                 model.acceleration(states, torque))


def iter_simulation(spec: RunSpec, block_records: int = 10000,
                    model: DrivetrainModel | None = None) -> Iterator[Block]:
    """Run ``spec`` and yield the record in blocks of at most ``block_records``.

    ``model`` may be passed when the caller has built it already (same params and variant).
    """
    model = model or DrivetrainModel(spec.params, spec.variant)
    x0 = _initial_state(model, spec)
    profile = spec.torque_profile
    n_rec = spec.n_records
    if spec.adaptive:
        t_rec = np.arange(n_rec) / spec.rate
        states, _ = simulate_adaptive(model, x0, profile, t_rec, rtol=spec.rtol, h0=spec.step,
                                      breakpoints=[b for b in profile.breakpoints if b < spec.duration])
        torque = profile(t_rec + 1e-9 / spec.rate)
        for r0 in range(0, n_rec, block_records):
            sl = slice(r0, r0 + block_records)
            yield _make_block(model, r0, states[sl], torque[sl], spec.rate)
        return
    spr = steps_per_record(spec.step, spec.rate)
    if uses_plant(model):
        yield from _iter_plant(spec, model, profile, spr, n_rec, block_records)
        return
    integ = Integrator(model, spec.method, spec.step)
    x = x0
    for r0 in range(0, n_rec, block_records):
        count = min(block_records, n_rec - r0)
        k0 = r0 * spr
        t_steps = (k0 + np.arange(count * spr)) * spec.step
        torque_steps = profile(t_steps + spec.step * 1e-6)
        states, torque = next(integ.run(x, torque_steps, spr, block_records=count))
        x = integ.final_state
        yield _make_block(model, r0, states, torque, spec.rate)


def _iter_plant(spec: RunSpec, model: DrivetrainModel, profile, spr: int, n_rec: int, block_records: int):
    # the HIL plant (truck_drivetrain.plant): backlash, engine delay, lag and map
    plant = Plant(model, spec.step, spec.method)
    m0 = spec.initial_torque if spec.initial_torque is not None else float(profile(0.0))
    z0 = np.zeros(plant.nz) if spec.start_at_rest else plant.equilibrium(m0, spec.initial_speed)
    plant.reset(z0, m0)
    for r0 in range(0, n_rec, block_records):
        count = min(block_records, n_rec - r0)
        k0 = r0 * spr
        t_steps = (k0 + np.arange(count * spr)) * spec.step
        cmd = profile(t_steps + spec.step * 1e-6)
        b = plant.run(cmd, spr)
        r = np.arange(r0, r0 + count)
        x = b.states[:, :2 * model.n]
        # a from the model (as the node's Stepper computes it; the kernel's agrees to rounding)
        yield Block(r / spec.rate, np.round(r * (1e9 / spec.rate)).astype(np.int64), x,
                    b.torque_applied, model.acceleration(x, b.torque_applied), cmd[::spr].copy(),
                    b.contact_changes)


def simulate(spec: RunSpec | None = None, **kwargs) -> SimulationResult:
    """Run a scenario and return its whole record.

    Give a :class:`RunSpec` as ``spec``, or its fields as ``kwargs``.

    Examples
    --------
    >>> res = simulate(duration=1.0)
    >>> res.acceleration.shape
    (100,)
    """
    spec = spec or RunSpec(**kwargs)
    model = DrivetrainModel(spec.params, spec.variant)
    blocks = list(iter_simulation(spec, model=model))
    keys = ['t', 'stamps_ns', 'states', 'torque', 'acceleration']
    if blocks and blocks[0].commands is not None:
        keys += ['commands', 'contact_changes']
    cat = {k: np.concatenate([getattr(b, k) for b in blocks]) for k in keys}
    return SimulationResult(**cat, model=model, spec=spec)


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
      stamped with the measurement time (truck_drivetrain.sensors).
    """

    def __init__(self, model: DrivetrainModel, params: Params, rate: float):
        from .sensors import Sensors
        self.model = model
        self.sensors = Sensors(params, rate) if params.sensors else None
        self.engine = model.engine_dynamics.active

    def write(self, rec, b: Block) -> None:
        from geometry_msgs.msg import AccelStamped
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


def record(spec: RunSpec, path, *, progress: bool | Callable[[float], None] = True,
           metadata: dict[str, str] | None = None) -> dict:
    """Run ``spec`` and write the MCAP recording the simulator node would write to ``path``.

    ``progress``: True shows a progress line on stderr for runs longer than a
    few seconds, a callable gets the simulated seconds done. ``metadata``
    (str -> str) is added to the file's metadata record. Returns a summary: path, records, simulated and wall seconds, real-time factor.
    """
    from .recording import Recorder  # the writer pulls in rclpy's serialisation

    model = DrivetrainModel(spec.params, spec.variant)
    meta = {'model': spec.variant, 'integrator': spec.method, 'step': repr(spec.step),
            'rate': repr(spec.rate), 'source': 'truck-drivetrain simulate'}
    if spec.params.plant_changes:   # the HIL plant's settings (absent with the defaults)
        import json
        meta['plant'] = json.dumps({k: list(v) if isinstance(v, tuple) else v
                                    for k, v in spec.params.plant_changes.items()})
    meta.update(metadata or {})
    bar = _Progress(spec.duration) if progress is True else None
    t0 = time.perf_counter()
    n = 0
    extra = PlantTopics(model, spec.params, spec.rate) if spec.params.plant_changes else None
    with Recorder(path, model.joints, metadata=meta) as rec:
        for b in iter_simulation(spec, model=model):
            rec.write_states(b.stamps_ns, b.states[:, :model.n], b.states[:, model.n:],
                             b.acceleration, b.torque)
            if extra is not None:
                extra.write(rec, b)
            n += len(b.t)
            if bar:
                bar.update(n / spec.rate)
            elif callable(progress):
                progress(n / spec.rate)
    wall = time.perf_counter() - t0
    if bar:
        bar.close()
    return {'path': str(path), 'records': n, 'simulated_s': n / spec.rate, 'wall_s': wall,
            'real_time_factor': (n / spec.rate) / wall if wall > 0 else math.inf}
