"""One run description: what to run, the same for every runner (SI units).

A :class:`Run` says which model variant, integrator, step, record (publish)
rate, duration and torque manoeuvre, and how the run starts. It is checked
once, here, and taken as it is by the offline run
(:func:`truck_drivetrain.simulation.simulate`, ``record``), the simulator
node's :class:`~truck_drivetrain.stepper.Stepper` (inside a
:class:`~truck_drivetrain.stepper.NodeConfig` with the node's own
settings), :func:`truck_drivetrain.sensitivity.sensitivity` and
:func:`truck_drivetrain.sweep.run_sweep`.

The truck itself (:class:`~truck_drivetrain.params.Params`) is not part of
it: the node changes parameters while it runs and a sweep varies them, so
each runner takes the parameters beside the run.

Names are the same everywhere. Only the outer spellings differ: the ROS
parameter ``publish_rate`` and the CLI's ``--rate`` are :attr:`Run.rate`;
``model``/``--model`` is :attr:`Run.model`. An error names the field in the
caller's spelling (:meth:`Run.named`), its value and what is allowed.

Examples
--------
>>> run = Run(model='series', duration=10.0)
>>> run.steps_per_record, run.n_records
(10, 1000)
>>> Run(rate=300.0)
Traceback (most recent call last):
...
truck_drivetrain.run.RunError: rate = 300 Hz is not a whole number of 1 ms steps (3.333 steps per publish period); expected a rate that divides 1/step = 1000 Hz, e.g. 1000, 500 or 100
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .integrators import METHODS
from .manoeuvres import Manoeuvre, paper
from .model import VARIANTS, ModelError, Variant, get_variant
from .params import ParameterError, Params

__all__ = ['PAPER_DURATION', 'Run', 'RunError', 'steps_per_record']

#: The paper's record: 4096 points at 0.01 s.
PAPER_DURATION = 40.96


class _Names(dict):
    """Field name -> the caller's spelling of it; a field nobody renamed keeps its name."""

    def __missing__(self, key):
        return key


def _v(value) -> str:
    # a value inside a message template: its braces are text, not placeholders
    return str(value).replace('{', '{{').replace('}', '}}')


class RunError(ParameterError):
    """A run description that cannot run; the message names the field, the value and what is allowed.

    Attributes
    ----------
    field : str
        The :class:`Run` field at fault.
    template : str
        The message with ``{field}`` placeholders, for :meth:`named`.
    """

    def __init__(self, field: str, template: str, names: Mapping[str, str] | None = None):
        self.field, self.template = field, template
        super().__init__(template.format_map(_Names(names or {})))

    def named(self, names: Mapping[str, str]) -> 'RunError':
        """The same error with fields spelled as ``names`` says (e.g. rate -> publish_rate)."""
        return RunError(self.field, self.template, names)


def _number(x) -> bool:
    return (isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)
            and math.isfinite(x))


def steps_per_record(step: float, rate: float, names: Mapping[str, str] | None = None) -> int:
    """Model steps per record (publish) period for ``step`` (s) and ``rate`` (Hz).

    1/(step·rate) must be a whole number >= 1 (to 1e-9 relative), e.g. 10
    for 1 ms and 100 Hz. Raises :class:`RunError` otherwise, the fields
    spelled as ``names`` says (default: ``step``, ``rate``).
    """
    if not (_number(step) and step > 0):
        raise RunError('step', f'{{step}} = {_v(repr(step))} s; expected a positive number of seconds',
                       names)
    if not (_number(rate) and rate > 0):
        raise RunError('rate', f'{{rate}} = {_v(repr(rate))} Hz; expected a positive number', names)
    ratio = 1.0 / (step * rate)
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise RunError(
            'rate', f'{{rate}} = {rate:g} Hz is not a whole number of {step * 1e3:g} ms steps '
                    f'({ratio:.4g} steps per publish period); expected a rate that divides 1/step = '
                    f'{1 / step:g} Hz, e.g. {1 / step:g}, {1 / (2 * step):g} or {1 / (10 * step):g}',
            names)
    return int(n)


@dataclass(frozen=True)
class Run:
    """What to run, checked on construction (SI units).

    Attributes
    ----------
    model : str or Variant
        The model variant: one of ``model.VARIANTS``, a registered name, an
        import path 'package.module:NAME', or a :class:`~truck_drivetrain.model.Variant`.
    integrator : str
        One of ``integrators.METHODS``.
    step : float
        Integrator step, s.
    rate : float
        Records (node: publishes) per second, Hz; 1/(step·rate) a whole number.
    duration : float
        Simulated time, s, a whole number of record periods. 0: open-ended,
        which only the node can run (until stopped).
    manoeuvre : Manoeuvre or None
        The engine torque M_e(t), N·m. None: the paper's pulse (Fig 6) at the
        truck's own M_emin and M_emax (so that a sensitivity treats them as
        parameters). The node takes its torque from commands instead.
    initial_torque : float or None
        N·m of the starting equilibrium; None: the manoeuvre at t = 0 (the
        node: M_emin).
    initial_speed : float
        Vehicle speed at t = 0, m/s (``series`` only; see model.equilibrium).
    start_at_rest : bool
        Start from x = 0 (the paper's start-up transient), not the equilibrium.
    adaptive : bool
        Kutta-Merson with step-size control, ``step`` the first step (offline only).
    rtol : float
        Relative tolerance of the adaptive integrator.
    inputs : mapping of str to Manoeuvre, or None
        The inputs of the model's switching elements over time, by name: a
        friction clutch's u(t) (its normal force as a fraction of its
        capacity; <= 0 frees it). An element without one is fully engaged
        (u = 1). Stored as a tuple of (name, Manoeuvre) pairs.
    initial_state : sequence of float or None
        The state at t = 0, angles (rad) then speeds (rad/s) of every joint,
        in place of the equilibrium.
    """

    model: str | Variant = 'paper'
    integrator: str = 'exact'
    step: float = 0.001
    rate: float = 100.0
    duration: float = PAPER_DURATION
    manoeuvre: Manoeuvre | None = None
    initial_torque: float | None = None
    initial_speed: float = 0.0
    start_at_rest: bool = False
    adaptive: bool = False
    rtol: float = 1e-8
    inputs: tuple | None = None
    initial_state: tuple | None = None

    def __post_init__(self):
        try:
            variant = get_variant(self.model)
        except ModelError:
            raise RunError('model', f"{{model}} = {_v(repr(self.model))}; expected one of {', '.join(VARIANTS)}, "
                                    "or a user's variant ('package.module:NAME' or a Variant)") from None
        if not (isinstance(self.integrator, str) and self.integrator in METHODS):
            raise RunError('integrator', f"{{integrator}} = {_v(repr(self.integrator))}; expected one of "
                                         f"{', '.join(METHODS)}")
        steps_per_record(self.step, self.rate)
        d = self.duration
        if not (_number(d) and d >= 0):
            raise RunError('duration', f'{{duration}} = {_v(repr(d))} s; expected a number of seconds >= 0 '
                                       '(0: open-ended, until stopped)')
        if d > 0:
            n = d * self.rate
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise RunError('duration', f'{{duration}} = {d:g} s is not a whole number of publish periods '
                                           f'at {self.rate:g} Hz; expected a multiple of {1 / self.rate:g} s')
        if self.manoeuvre is not None and not isinstance(self.manoeuvre, Manoeuvre):
            raise RunError('manoeuvre', f'{{manoeuvre}} = {_v(repr(self.manoeuvre))}; expected a Manoeuvre '
                                        '(truck_drivetrain.manoeuvres) or None for the paper pulse')
        if self.initial_torque is not None and not _number(self.initial_torque):
            raise RunError('initial_torque', f'{{initial_torque}} = {_v(repr(self.initial_torque))} N·m; '
                                             'expected a finite number')
        if not _number(self.initial_speed):
            raise RunError('initial_speed', f'{{initial_speed}} = {_v(repr(self.initial_speed))} m/s; '
                                            'expected a finite number')
        if self.initial_speed != 0.0 and not variant.rolls:
            raise RunError('initial_speed', f"{{initial_speed}} = {self.initial_speed:g} m/s: the '{variant.name}' "
                                            "model is tied to ground and cannot roll; use {model} 'series' "
                                            'or 0')
        if not isinstance(self.start_at_rest, (bool, np.bool_)):
            raise RunError('start_at_rest', f'{{start_at_rest}} = {_v(repr(self.start_at_rest))}; '
                                            'expected true or false')
        if self.initial_speed != 0.0 and self.start_at_rest:
            raise RunError('initial_speed', '{initial_speed} and {start_at_rest} contradict each other; '
                                            'give one')
        if self.adaptive and self.integrator != 'kutta-merson':
            raise RunError('adaptive', f"{{adaptive}} stepping needs {{integrator}} 'kutta-merson', not "
                                       f"{_v(repr(self.integrator))}")
        if self.inputs is not None:
            pairs = tuple(self.inputs.items()) if isinstance(self.inputs, Mapping) else tuple(self.inputs)
            for pair in pairs:
                if not (isinstance(pair, tuple) and len(pair) == 2 and isinstance(pair[0], str)
                        and isinstance(pair[1], Manoeuvre)):
                    raise RunError('inputs', f'{{inputs}} entry {_v(repr(pair))}; expected name -> Manoeuvre '
                                             '(truck_drivetrain.manoeuvres)')
            object.__setattr__(self, 'inputs', pairs)
        if self.initial_state is not None:
            x0 = np.asarray(self.initial_state, dtype=float)
            if x0.ndim != 1 or not np.all(np.isfinite(x0)):
                raise RunError('initial_state', f'{{initial_state}} = {_v(repr(self.initial_state))}; expected '
                                                'a list of finite angles (rad) then speeds (rad/s)')
            if self.start_at_rest or self.initial_speed != 0.0:
                raise RunError('initial_state', '{initial_state} contradicts {start_at_rest} and '
                                                '{initial_speed}; give one')
            object.__setattr__(self, 'initial_state', tuple(float(x) for x in x0))
        if not (_number(self.rtol) and 0 < self.rtol < 1):
            raise RunError('rtol', f'{{rtol}} = {_v(repr(self.rtol))}; expected a relative tolerance '
                                   'between 0 and 1')

    @classmethod
    def named(cls, names: Mapping[str, str], **fields) -> 'Run':
        """A Run of ``fields``, its errors spelling the fields as ``names`` says.

        ``names`` maps a field to the caller's name for it, e.g.
        ``{'rate': 'publish_rate'}`` (ROS) or ``{'rate': '--rate'}`` (CLI).
        """
        try:
            return cls(**fields)
        except RunError as exc:
            raise exc.named(names) from None

    def replace(self, **changes) -> 'Run':
        """A copy with ``changes`` (field=value), checked again."""
        return dataclasses.replace(self, **changes)

    # -- derived -------------------------------------------------------------------------
    @property
    def steps_per_record(self) -> int:
        """Model steps per record (publish) period."""
        return steps_per_record(self.step, self.rate)

    @property
    def open_ended(self) -> bool:
        """True for duration 0: the run goes on until stopped (node only)."""
        return self.duration == 0

    @property
    def n_records(self) -> int:
        """Records (publish ticks) in the run, duration·rate (0 if open-ended)."""
        return int(round(self.duration * self.rate))

    @property
    def n_steps(self) -> int:
        """Model steps in the run."""
        return self.n_records * self.steps_per_record

    @property
    def t(self) -> np.ndarray:
        """Record instants, s."""
        return np.arange(self.n_records) / self.rate

    @property
    def name(self) -> str:
        """The manoeuvre's name ('paper' for the default pulse), for reports and metadata."""
        return 'paper' if self.manoeuvre is None else self.manoeuvre.name

    def offline(self, names: Mapping[str, str] | None = None) -> 'Run':
        """This run, refused (RunError) if an offline runner cannot run it: it must end.

        ``names`` spells the fields in the error as :meth:`named` does.
        """
        if self.open_ended:
            raise RunError('duration', '{duration} = 0 s: an offline run needs a duration > 0 s '
                                       '(only the node runs until stopped)', names)
        return self

    def exact_from_equilibrium(self, by: str, names: Mapping[str, str] | None = None) -> 'Run':
        """This run, refused if it asks for what ``by`` (sensitivity, a sweep) does not compute.

        Those run the exact zero-order hold from the static equilibrium under
        M_e(0); another integrator, a start at rest, an initial torque or
        speed would otherwise be ignored without a word. ``names`` as in
        :meth:`named`.
        """
        self.offline(names)
        for fld, bad, what in (
                ('integrator', self.integrator != 'exact', f"{{integrator}} = '{self.integrator}'"),
                ('adaptive', self.adaptive, '{adaptive} stepping'),
                ('start_at_rest', self.start_at_rest, '{start_at_rest}'),
                ('initial_torque', self.initial_torque is not None,
                 f'{{initial_torque}} = {self.initial_torque!r} N·m'),
                ('initial_speed', self.initial_speed != 0.0, f'{{initial_speed}} = {self.initial_speed!r} m/s'),
                ('initial_state', self.initial_state is not None, '{initial_state}'),
                ('inputs', bool(self.inputs), '{inputs} of switching elements')):
            if bad:
                raise RunError(fld, f'{by} runs the exact zero-order hold from the static equilibrium under '
                                    f'M_e(0): {what} is not supported; leave it at its default', names)
        from .model import System
        clutches = System(self.model, Params().as_dict()).clutches
        if clutches:
            raise RunError('model', f"{by} of the '{get_variant(self.model).name}' model is not implemented: its "
                                    f"friction clutches ({', '.join(el.name for el, _ in clutches)}) switch between "
                                    'stick, slip and free, which the linear runners do not step; run it with '
                                    'simulate', names)
        return self

    def element_inputs(self, names, n_steps: int | None = None, defaults=None) -> np.ndarray:
        """The switching elements' inputs ``names`` per step, (len(names), steps).

        Where none is given, ``defaults`` (one value per name; default 1: a
        clutch engaged; a gearbox's ``gear`` its start gear). Refuses an input
        no element of the model reads.
        """
        given = dict(self.inputs or ())
        unknown = sorted(set(given) - set(names))
        if unknown:
            raise RunError('inputs', f"{{inputs}} names {', '.join(map(repr, unknown))}, which no element of the "
                                     f"model reads; expected some of {', '.join(map(repr, names)) or 'none'}")
        n = self.n_steps if n_steps is None else n_steps
        out = np.ones((len(names), n))
        if defaults is not None:
            out *= np.asarray(defaults, float)[:, None]
        for i, name in enumerate(names):
            if name in given:
                out[i] = given[name].per_step(self.step, n)
        return out

    # -- the torque input ----------------------------------------------------------------------
    def torque_input(self, params: Params) -> Manoeuvre:
        """M_e(t) of this run for the truck ``params``: the manoeuvre, or the paper pulse at its M_emin, M_emax."""
        if self.manoeuvre is not None:
            return self.manoeuvre
        return paper(params.M_emin, params.M_emax)

    def start_torque(self, params: Params) -> float:
        """N·m of the starting equilibrium for ``params``: ``initial_torque``, else M_e(0)."""
        if self.initial_torque is not None:
            return float(self.initial_torque)
        return float(self.torque_input(params)(0.0))

    def breakpoints(self, params: Params) -> tuple[float, ...]:
        """Jump times of M_e within the run, s (adaptive stepping stops at each), for ``params``."""
        return self.torque_input(params).jumps(self.duration)

    def torque_basis(self) -> tuple[np.ndarray, np.ndarray]:
        """M_e per step as a combination of fixed shapes: M_e,k = Σ_b c_b·G[b, k].

        Returns ``G`` (n_basis, n_steps) and ``G0`` (n_basis,), the shapes at
        t = 0 for the starting equilibrium. The paper pulse is
        M_emin·(low shape) + M_emax·(high shape), exactly (shapes of 0 and 1),
        so its coefficients are the parameters M_emin, M_emax; any other
        manoeuvre is one shape with coefficient 1.
        """
        n, h = self.n_steps, self.step
        if self.manoeuvre is None:
            low, high = paper(1.0, 0.0), paper(0.0, 1.0)
            G = np.vstack([low.per_step(h, n), high.per_step(h, n)])
            G0 = np.array([float(low(0.0)), float(high(0.0))])
        else:
            G = self.manoeuvre.per_step(h, n)[None, :]
            G0 = np.array([float(self.manoeuvre(0.0))])
        return np.ascontiguousarray(G), G0

    def torque_coefficients(self, values: Mapping[str, float]) -> np.ndarray:
        """The c_b of :meth:`torque_basis` for one parameter set ``values`` (complex-safe)."""
        if self.manoeuvre is None:
            return np.array([values['M_emin'], values['M_emax']])
        return np.array([1.0])

    def torque(self, values: Mapping[str, float]) -> np.ndarray:
        """M_e at the record instants, N·m, for one parameter set ``values``."""
        G, _ = self.torque_basis()
        return self.torque_coefficients(values) @ G[:, ::self.steps_per_record]
