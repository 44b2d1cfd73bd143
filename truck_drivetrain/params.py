"""The truck's parameters: Table 1 of the paper plus the values shared/MODEL.md pins.

One typed, validated, immutable object (:class:`Params`), loaded from a ROS 2
parameter YAML file (``config/truck.yaml``, the same file the simulator node
takes with ``--params-file``) or from a plain mapping.

All values are SI: rad, N·m, N·m/rad, N·m·s/rad, kg·m², m, kg, s.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from .errors import TruckDrivetrainError

__all__ = ['Params', 'ParamSpec', 'PARAM_SPECS', 'PLANT_SPECS', 'ALL_SPECS', 'RUN_KEYS', 'ParameterError',
           'load_params', 'validate_value', 'check_engine_map', 'whole_multiple', 'split_plant', 'PLANT_KEYS']


class ParameterError(TruckDrivetrainError, ValueError):
    """A parameter value or file that cannot be used; the message says why."""


@dataclass(frozen=True)
class ParamSpec:
    """What one parameter is: its default, unit, meaning and allowed range.

    ``kind`` drives validation: 'inertia', 'stiffness', 'ratio', 'radius',
    'mass' and 'positive' must be > 0; 'damping' and 'nonneg' must be >= 0;
    'angle' and 'any' must be finite; 'fraction' must lie in (0, 1].
    ``runtime`` marks stiffness and damping values the node may change
    while running. The HIL plant's parameters (:data:`PLANT_SPECS`) add
    'list' (a list of finite numbers), 'count' (an int >= 0), 'int' and
    'bool'.
    """

    name: str
    default: Any
    unit: str
    description: str
    kind: str
    runtime: bool = False


_S = ParamSpec
#: Every model parameter, in the order of Table 1, then the pinned ones.
PARAM_SPECS: tuple[ParamSpec, ...] = (
    _S('c_s', 14300.0, 'N·m/rad', 'clutch torsional stiffness', 'stiffness', True),
    _S('c_d', math.inf, 'N·m/rad', 'clutch-to-gearbox shaft stiffness (not in the paper; .inf = rigid)',
       'stiffness', True),
    _S('c1', 500000.0, 'N·m/rad', 'gearbox shaft stiffness (q4-q5)', 'stiffness', True),
    _S('c2', 693000.0, 'N·m/rad', 'propeller shaft stiffness (q6-q7)', 'stiffness', True),
    _S('c3', 500000.0, 'N·m/rad', 'final drive shaft stiffness (q8-q9)', 'stiffness', True),
    _S('c_t', 3200000.0, 'N·m/rad', 'tyre tangential stiffness (eq 9)', 'stiffness', True),
    _S('c_o', 250000.0, 'N·m/rad', 'drive (half) shaft stiffness (eq 9)', 'stiffness', True),
    _S('c34', 5000.0, 'N·m/rad (as printed)', 'tooth stiffness, gear pair 3-4 (paper model)', 'stiffness', True),
    _S('c56', 5000.0, 'N·m/rad (as printed)', 'tooth stiffness, gear pair 5-6 (paper model)', 'stiffness', True),
    _S('c78', 5000.0, 'N·m/rad (as printed)', 'tooth stiffness, gear pair 7-8 (paper model)', 'stiffness', True),
    _S('c910', 5000.0, 'N·m/rad (as printed)', 'tooth stiffness, gear pair 9-10 (paper model)', 'stiffness', True),
    _S('k34', 6000.0, 'N·m·s/rad (as printed)', 'tooth/oil damping, gear pair 3-4 (paper model)', 'damping', True),
    _S('k56', 6000.0, 'N·m·s/rad (as printed)', 'tooth/oil damping, gear pair 5-6 (paper model)', 'damping', True),
    _S('k78', 7000.0, 'N·m·s/rad (as printed)', 'tooth/oil damping, gear pair 7-8 (paper model)', 'damping', True),
    _S('k910', 7000.0, 'N·m·s/rad (as printed)', 'tooth/oil damping, gear pair 9-10 (paper model)', 'damping', True),
    _S('I_z', 3.73, 'kg·m²', 'flywheel inertia (printed as "z")', 'inertia'),
    _S('I_t', 18.5, 'kg·m²', 'inertia of one wheel (printed as "I_p")', 'inertia'),
    _S('I3', 2.5, 'kg·m²', 'gear 3 inertia', 'inertia'),
    _S('I4', 4.0, 'kg·m²', 'gear 4 inertia', 'inertia'),
    _S('I5', 4.0, 'kg·m²', 'gear 5 inertia', 'inertia'),
    _S('I6', 2.5, 'kg·m²', 'gear 6 inertia', 'inertia'),
    _S('I7', 2.5, 'kg·m²', 'gear 7 inertia', 'inertia'),
    _S('I8', 4.0, 'kg·m²', 'gear 8 inertia', 'inertia'),
    _S('I9', 2.5, 'kg·m²', 'gear 9 inertia', 'inertia'),
    _S('I10', 2.5, 'kg·m²', 'inertia of each of the two gears 10 (not in the paper; = I9)', 'inertia'),
    _S('i1', 4.5, '-', 'gear ratio, first gearbox pair (3-4)', 'ratio'),
    _S('i2', 4.5, '-', 'gear ratio, second gearbox pair (5-6)', 'ratio'),
    _S('i3', 3.0, '-', 'gear ratio, final drive pair (7-8)', 'ratio'),
    _S('i4', 2.0, '-', 'gear ratio, final drive pair (9-10)', 'ratio'),
    _S('r4', 0.15, 'm', 'radius of gear 4', 'radius'),
    _S('r6', 0.3, 'm', 'radius of gear 6', 'radius'),
    _S('r8', 0.15, 'm', 'radius of gear 8', 'radius'),
    _S('r10', 0.3, 'm', 'radius of gear 10', 'radius'),
    _S('r_d', 0.5, 'm', 'dynamic radius of the drive wheels (not in the paper)', 'radius'),
    _S('m', 18895.0, 'kg', 'vehicle mass', 'mass'),
    _S('M_emin', 150.0, 'N·m', 'engine torque, low level of the paper pulse', 'any'),
    _S('M_emax', 825.0, 'N·m', 'engine torque, high level of the paper pulse', 'positive'),
    _S('eta_u', 0.88, '-', 'overall transmission efficiency', 'fraction'),
    _S('f', 0.01, '-', 'rolling resistance coefficient', 'nonneg'),
    _S('g', 9.81, 'm/s²', 'gravitational acceleration', 'positive'),
    _S('KA', 0.75, 'N·s²/m²', 'aerodynamic drag coefficient times frontal area', 'nonneg'),
    _S('alpha', 0.0, 'rad', 'road inclination (uphill positive)', 'angle'),
    _S('k_mesh', 4.0e8, 'N/m', 'gear mesh stiffness, every mesh (series model only)', 'stiffness', True),
    _S('zeta_mesh', 0.05, '-', 'gear mesh damping ratio (series model only)', 'nonneg', True),
    _S('v_eps', 0.01, 'm/s', 'rolling resistance smoothing speed (series model only)', 'positive'),
    _S('k_s', 0.0, 'N·m·s/rad', 'clutch damping (not in the paper; 0)', 'damping', True),
    _S('k1', 0.0, 'N·m·s/rad', 'gearbox shaft damping (not in the paper; 0)', 'damping', True),
    _S('k2', 0.0, 'N·m·s/rad', 'propeller shaft damping (not in the paper; 0)', 'damping', True),
    _S('k3', 0.0, 'N·m·s/rad', 'final drive shaft damping (not in the paper; 0)', 'damping', True),
    _S('k_u', 0.0, 'N·m·s/rad', 'half-shaft/tyre damping per branch (not in the paper; 0)', 'damping', True),
)

#: The HIL plant (shared/MODEL.md "The HIL plant"; `series` only): every one off by default.
PLANT_SPECS: tuple[ParamSpec, ...] = (
    _S('backlash', 0.0, 'rad', 'total free play 2α of the driveline, at the half shafts (0 = none)',
       'nonneg', True),
    _S('engine_lag', 0.0, 's', 'engine torque first-order time constant τ_e (0 = none)', 'nonneg', True),
    _S('engine_delay', 0.0, 's', 'engine torque transport delay T_d, a whole number of steps (0 = none)',
       'nonneg'),
    _S('engine_speed_rpm', (), 'rpm', 'engine map: flywheel speeds, strictly increasing ([] = no map)',
       'list', True),
    _S('engine_full_load_nm', (), 'N·m', 'engine map: full-load torque at each speed', 'list', True),
    _S('engine_drag_nm', (), 'N·m', 'engine map: drag (closed-throttle) torque at each speed, <= full load',
       'list', True),
    _S('wheel_speed_teeth', 0, 'teeth/rev', 'toothed-wheel sensor on the wheel (0 = the true speed)', 'count'),
    _S('engine_speed_teeth', 0, 'teeth/rev', 'toothed-wheel sensor on the flywheel (0 = the true speed)',
       'count'),
    _S('sensor_noise_rad_s', 0.0, 'rad/s', 'std of white noise on each measured speed', 'nonneg'),
    _S('accel_noise', 0.0, 'm/s²', 'std of white noise on the measured acceleration', 'nonneg'),
    _S('seed', 0, '-', 'seed of the sensor noise generator', 'int'),
    _S('sensor_delay', 0.0, 's', 'sensor delay, a whole number of publish periods', 'nonneg'),
    _S('sensors', False, '-', 'publish and record sensors/speeds and sensors/acceleration', 'bool'),
)
del _S

#: Every parameter of Params: the truck's (PARAM_SPECS) and the plant's (PLANT_SPECS).
ALL_SPECS: tuple[ParamSpec, ...] = PARAM_SPECS + PLANT_SPECS
SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in ALL_SPECS}
#: Names of the plant parameters (optional in a params file: an older file stays valid).
PLANT_KEYS = frozenset(s.name for s in PLANT_SPECS)

#: Keys of a params file that configure a run, not the truck; Params ignores them.
RUN_KEYS = frozenset({
    'model', 'integrator', 'step', 'publish_rate', 'clock_mode', 'initial_torque',
    'command_timeout', 'torque_limits', 'record_path', 'duration', 'use_sim_time',
    'start_at_rest', 'initial_speed',
})

_POSITIVE = {'inertia', 'stiffness', 'ratio', 'radius', 'mass', 'positive'}


def validate_value(name: str, value: Any) -> float:
    """Check one parameter value and return it as a float.

    ``name`` is the parameter (a key of PARAM_SPECS), ``value`` what was given.
    Raises :class:`ParameterError` naming the key, the value and what is allowed.
    """
    spec = SPEC_BY_NAME.get(name)
    if spec is None:
        raise ParameterError(
            f"unknown parameter '{name}'; known parameters: {', '.join(SPEC_BY_NAME)}")
    if spec.kind in ('list', 'count', 'int', 'bool'):
        return _validate_plant(spec, value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(
            f"parameter '{name}' = {value!r} is not a number; expected a number in {spec.unit}")
    v = float(value)
    if math.isnan(v):
        raise ParameterError(f"parameter '{name}' = nan; expected a number in {spec.unit}")
    infinite_ok = name == 'c_d'
    if math.isinf(v) and not (infinite_ok and v > 0):
        raise ParameterError(
            f"parameter '{name}' = {v}; expected a finite number in {spec.unit}"
            + (' (or .inf for rigid)' if infinite_ok else ''))
    if spec.kind in _POSITIVE and not v > 0:
        raise ParameterError(
            f"parameter '{name}' = {v!r}; {'an' if spec.kind[0] in 'aeiou' else 'a'} {spec.kind} "
            f"must be > 0 ({spec.unit})")
    if spec.kind in ('damping', 'nonneg') and v < 0:
        raise ParameterError(f"parameter '{name}' = {v!r}; must be >= 0 ({spec.unit})")
    if spec.kind == 'fraction' and not 0 < v <= 1:
        raise ParameterError(f"parameter '{name}' = {v!r}; must lie in (0, 1]")
    if spec.kind == 'angle' and not abs(v) < math.pi / 2:
        raise ParameterError(f"parameter '{name}' = {v!r}; a road angle must lie in (-pi/2, pi/2) rad")
    return v


def _validate_plant(spec: ParamSpec, value: Any):
    name = spec.name
    if spec.kind == 'bool':
        if not isinstance(value, bool):
            raise ParameterError(f"parameter '{name}' = {value!r}; expected true or false")
        return value
    if spec.kind in ('count', 'int'):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"parameter '{name}' = {value!r}; expected a whole number "
                                 f"({'>= 0, ' if spec.kind == 'count' else ''}{spec.unit})")
        if spec.kind == 'count' and value < 0:
            raise ParameterError(f"parameter '{name}' = {value!r}; expected a whole number >= 0 "
                                 f'({spec.unit}; 0 = off)')
        return int(value)
    if isinstance(value, (str, bytes)) or not hasattr(value, '__iter__'):
        raise ParameterError(f"parameter '{name}' = {value!r}; expected a list of numbers ({spec.unit})")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParameterError(f"parameter '{name}' = {list(value)!r}: {v!r} is not a finite number; "
                                 f'expected a list of finite numbers ({spec.unit})')
        out.append(float(v))
    return tuple(out)


def check_engine_map(rpm, full, drag) -> None:
    """Refuse an engine map that cannot be interpolated (ParameterError naming the list and value).

    ``rpm``, ``full``, ``drag``: the three lists (rpm, N·m, N·m); all empty
    means no map. Equal lengths, rpm strictly increasing, drag <= full load.
    """
    lens = {'engine_speed_rpm': len(rpm), 'engine_full_load_nm': len(full), 'engine_drag_nm': len(drag)}
    if len(set(lens.values())) > 1:
        raise ParameterError('engine map lists of unequal length ('
                             + ', '.join(f'{k}: {n}' for k, n in lens.items())
                             + '); expected three lists of one length (or all empty: no map)')
    for a, b in zip(rpm, rpm[1:]):
        if not b > a:
            raise ParameterError(f'engine_speed_rpm = {list(rpm)!r}: {b:g} after {a:g}; '
                                 'expected strictly increasing speeds')
    for n, f, d in zip(rpm, full, drag):
        if d > f:
            raise ParameterError(f'engine_drag_nm = {d:g} N·m at {n:g} rpm is above engine_full_load_nm = '
                                 f'{f:g} N·m; expected drag <= full load')


def split_plant(values: Mapping[str, Any]) -> tuple[dict, dict]:
    """(the values without the plant's keys, the plant parameters that are on) of a value mapping.

    A plant value is on when it differs from its default (for an array
    column: anywhere); ``seed`` alone turns nothing on.
    """
    linear, on = {}, {}
    for k, v in values.items():
        spec = SPEC_BY_NAME.get(k)
        if spec is None or k not in PLANT_KEYS:
            linear[k] = v
            continue
        if k == 'seed':
            continue
        if spec.kind == 'list':
            if len(v):
                on[k] = v
        elif bool(np_any_differs(v, spec.default)):
            on[k] = v
    return linear, on


def np_any_differs(v, default) -> bool:
    """Whether a value or array column differs anywhere from ``default``."""
    import numpy as np
    return bool(np.any(np.asarray(v) != default))


def whole_multiple(name: str, value: float, period: float, what: str) -> int:
    """``value``/``period`` as an int, or ParameterError naming the nearest allowed values.

    ``name`` is the parameter (s), ``period`` the unit it must be a whole
    number of (s), ``what`` that unit's name ('steps of 1 ms').
    """
    ratio = value / period
    n = round(ratio)
    if abs(ratio - n) > 1e-9 * max(1.0, ratio):
        lo, hi = math.floor(ratio) * period, math.ceil(ratio) * period
        raise ParameterError(f'{name} = {value:g} s is not a whole number of {what}; '
                             f'the nearest allowed values are {lo:g} s and {hi:g} s')
    return int(n)


@dataclass(frozen=True)
class Params:
    """The truck's parameters (SI). Field names are the paper's symbols.

    Build with ``Params()`` for the defaults, :meth:`from_mapping`, or
    :func:`load_params` for a YAML file; change with :meth:`replace`.
    """

    c_s: float = 14300.0
    c_d: float = math.inf
    c1: float = 500000.0
    c2: float = 693000.0
    c3: float = 500000.0
    c_t: float = 3200000.0
    c_o: float = 250000.0
    c34: float = 5000.0
    c56: float = 5000.0
    c78: float = 5000.0
    c910: float = 5000.0
    k34: float = 6000.0
    k56: float = 6000.0
    k78: float = 7000.0
    k910: float = 7000.0
    I_z: float = 3.73
    I_t: float = 18.5
    I3: float = 2.5
    I4: float = 4.0
    I5: float = 4.0
    I6: float = 2.5
    I7: float = 2.5
    I8: float = 4.0
    I9: float = 2.5
    I10: float = 2.5
    i1: float = 4.5
    i2: float = 4.5
    i3: float = 3.0
    i4: float = 2.0
    r4: float = 0.15
    r6: float = 0.3
    r8: float = 0.15
    r10: float = 0.3
    r_d: float = 0.5
    m: float = 18895.0
    M_emin: float = 150.0
    M_emax: float = 825.0
    eta_u: float = 0.88
    f: float = 0.01
    g: float = 9.81
    KA: float = 0.75
    alpha: float = 0.0
    k_mesh: float = 4.0e8
    zeta_mesh: float = 0.05
    v_eps: float = 0.01
    k_s: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k_u: float = 0.0
    # -- the HIL plant (PLANT_SPECS; `series` only, all off by default) --
    backlash: float = 0.0
    engine_lag: float = 0.0
    engine_delay: float = 0.0
    engine_speed_rpm: tuple = ()
    engine_full_load_nm: tuple = ()
    engine_drag_nm: tuple = ()
    wheel_speed_teeth: int = 0
    engine_speed_teeth: int = 0
    sensor_noise_rad_s: float = 0.0
    accel_noise: float = 0.0
    seed: int = 0
    sensor_delay: float = 0.0
    sensors: bool = False

    def __post_init__(self):
        for fld in dataclasses.fields(self):
            object.__setattr__(self, fld.name, validate_value(fld.name, getattr(self, fld.name)))
        if self.M_emin > self.M_emax:
            raise ParameterError(
                f'M_emin = {self.M_emin} is above M_emax = {self.M_emax}; expected M_emin <= M_emax')
        check_engine_map(self.engine_speed_rpm, self.engine_full_load_nm, self.engine_drag_nm)

    @property
    def plant_changes(self) -> dict[str, Any]:
        """The plant parameters that differ from their defaults (empty: the plain linear model)."""
        return {s.name: getattr(self, s.name) for s in PLANT_SPECS if getattr(self, s.name) != s.default}

    @property
    def has_engine_map(self) -> bool:
        """Whether an engine full-load/drag map is given."""
        return len(self.engine_speed_rpm) > 0

    @property
    def c_u(self) -> float:
        """Equivalent drive shaft + tyre stiffness, 1/c_u = 1/c_o + 1/c_t (eq 9), N·m/rad."""
        return 1.0 / (1.0 / self.c_o + 1.0 / self.c_t)

    @property
    def c_sd(self) -> float:
        """Clutch in series with the shaft c_d (q2 eliminated by eq 13), N·m/rad."""
        if math.isinf(self.c_d):
            return self.c_s
        return self.c_s * self.c_d / (self.c_s + self.c_d)

    @property
    def total_ratio(self) -> float:
        """i1·i2·i3·i4, the engine-to-wheel ratio (121.5 with the defaults)."""
        return self.i1 * self.i2 * self.i3 * self.i4

    def as_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (name -> SI value).

        The truck's every one; the HIL plant's (PLANT_SPECS) only where they
        differ from their defaults (the map lists as tuples), so that a
        runner of the linear model sees the same numbers-only dict as before
        the plant existed, and one that cannot take the plant sees it.
        """
        out = {s.name: getattr(self, s.name) for s in PARAM_SPECS}
        out.update(self.plant_changes)
        return out

    def replace(self, **changes: float) -> 'Params':
        """A copy with some values changed, validated like a load."""
        for k in changes:
            if k not in SPEC_BY_NAME:
                validate_value(k, 0.0)  # raises the 'unknown parameter' error
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, require_all: bool = False,
                     source: str = 'parameters') -> 'Params':
        """Build from a mapping of name -> value; run keys (RUN_KEYS) are ignored.

        With ``require_all`` every model parameter must be present (a params
        file is complete, so a missing key there is a typo to report).
        """
        model_values = {}
        for k, v in values.items():
            if k in RUN_KEYS:
                continue
            if k not in SPEC_BY_NAME:
                raise ParameterError(
                    f"{source}: unknown parameter '{k}'; known parameters: {', '.join(SPEC_BY_NAME)}")
            try:
                model_values[k] = validate_value(k, v)
            except ParameterError as exc:
                raise ParameterError(f'{source}: {exc}') from None
        if require_all:
            missing = [s.name for s in PARAM_SPECS if s.name not in model_values]  # plant keys optional
            if missing:
                raise ParameterError(f"{source}: missing parameter(s) {', '.join(missing)}")
        try:
            return cls(**model_values)
        except ParameterError as exc:
            raise ParameterError(f'{source}: {exc}') from None


def read_params_yaml(path: str | Path) -> dict[str, Any]:
    """The ``ros__parameters`` of a ROS 2 params file, merged over its node entries.

    Accepts the ROS 2 form (``node_name: {ros__parameters: {...}}``, including
    the ``/**`` wildcard) and, for convenience, a flat mapping.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ParameterError(f'parameter file {path} not found') from None
    except OSError as exc:
        raise ParameterError(f'cannot read parameter file {path}: {exc.strerror}') from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(exc, 'problem', None) or str(exc).splitlines()[0]
        raise ParameterError(f'{path}: not valid YAML{where}: {problem}') from None
    if not isinstance(doc, dict):
        raise ParameterError(
            f'{path}: expected a mapping "<node>: {{ros__parameters: {{...}}}}", got {type(doc).__name__}')
    merged: dict[str, Any] = {}
    nodes = [v for v in doc.values() if isinstance(v, dict) and 'ros__parameters' in v]
    if nodes:
        for entry in nodes:
            rp = entry['ros__parameters']
            if not isinstance(rp, dict):
                raise ParameterError(f'{path}: ros__parameters must be a mapping')
            merged.update(rp)
    else:
        merged.update(doc)
    return merged


def load_params(path: str | Path) -> Params:
    """Load and validate the params file at ``path`` (see :func:`read_params_yaml`).

    Every model parameter must be there; run keys (RUN_KEYS) are ignored.
    """
    return Params.from_mapping(read_params_yaml(path), require_all=True, source=str(path))
