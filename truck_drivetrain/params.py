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
           'load_params', 'validate_value', 'check_engine_map', 'whole_multiple', 'split_plant', 'PLANT_KEYS',
           'Range', 'Kind', 'KINDS', 'check_spec_value', 'NodeParameter', 'node_parameter', 'node_parameters',
           'coerce', 'check_relations', 'check_driveline', 'DRIVELINE_SPECS', 'c_u', 'DERIVED_SPECS', 'RUNNERS',
           'runner_specs', 'runner_parameters',
           'runner_spec', 'check_runner_value']


class ParameterError(TruckDrivetrainError, ValueError):
    """A parameter value or file that cannot be used; the message says why."""


@dataclass(frozen=True)
class Range:
    """The allowed values lo .. hi of a parameter, each end included or not (inf: no bound)."""

    lo: float
    hi: float
    lo_included: bool = True
    hi_included: bool = True

    def __contains__(self, v) -> bool:
        return ((v >= self.lo if self.lo_included else v > self.lo)
                and (v <= self.hi if self.hi_included else v < self.hi))

    @property
    def closed(self) -> tuple[float, float]:
        """(lo, hi) with both ends in: the form a ROS range takes (a ROS range is closed)."""
        return self.lo, self.hi

    @property
    def inclusive_bounds(self) -> tuple[float | None, float | None]:
        """(min, max) of the ends that are included and finite, None for the others (FMI's min/max)."""
        return (self.lo if self.lo_included and math.isfinite(self.lo) else None,
                self.hi if self.hi_included and math.isfinite(self.hi) else None)


@dataclass(frozen=True)
class Kind:
    """One kind of parameter: its value's type, its allowed range and what a value outside is told."""

    type: str                    # 'double', 'double_array', 'integer' or 'bool'
    range: Range | None = None   # None: any finite value (any whole number, any list of finite numbers)
    rule: str = ''               # the refusal, formatted with kind, article ('a'/'an') and unit


_INF = math.inf
_ABOVE_0 = Range(0.0, _INF, False, False)
_FROM_0 = Range(0.0, _INF, True, False)
_GT0 = '{article} {kind} must be > 0 ({unit})'
#: Every kind of parameter, the one place its rules are written (validation, the node's
#: descriptors and the FMU's min/max are generated from it).
KINDS: dict[str, Kind] = {
    'inertia': Kind('double', _ABOVE_0, _GT0), 'stiffness': Kind('double', _ABOVE_0, _GT0),
    'ratio': Kind('double', _ABOVE_0, _GT0), 'radius': Kind('double', _ABOVE_0, _GT0),
    'mass': Kind('double', _ABOVE_0, _GT0), 'positive': Kind('double', _ABOVE_0, _GT0),
    'damping': Kind('double', _FROM_0, 'must be >= 0 ({unit})'),
    'nonneg': Kind('double', _FROM_0, 'must be >= 0 ({unit})'),
    'fraction': Kind('double', Range(0.0, 1.0, False, True), 'must lie in (0, 1]'),
    'angle': Kind('double', Range(-math.pi / 2, math.pi / 2, False, False),
                  'a road angle must lie in (-pi/2, pi/2) rad'),
    'any': Kind('double'),
    'list': Kind('double_array'),
    'count': Kind('integer', _FROM_0, 'expected a whole number >= 0 ({unit}; 0 = off)'),
    'int': Kind('integer'),
    'bool': Kind('bool'),
}


@dataclass(frozen=True)
class ParamSpec:
    """What one parameter is: its default, unit, meaning and allowed range.

    ``kind`` (a key of :data:`KINDS`) drives validation: 'inertia',
    'stiffness', 'ratio', 'radius', 'mass' and 'positive' must be > 0;
    'damping' and 'nonneg' must be >= 0; 'angle' and 'any' must be finite;
    'fraction' must lie in (0, 1]; 'list' is a list of finite numbers,
    'count' an int >= 0, 'int' an int and 'bool' a bool. A spec whose
    default is .inf (the rigid shaft c_d) may be .inf. ``runtime`` marks the
    values the node may change while running.
    """

    name: str
    default: Any
    unit: str
    description: str
    kind: str
    runtime: bool = False
    #: The offline runners beyond the node that take this parameter ('sweep', 'fmu'). The truck's
    #: own (PARAM_SPECS) go to every runner whatever this says; a plant's or an element's name them.
    runners: tuple = ()

    @property
    def type(self) -> str:
        """The value's type: 'double', 'double_array', 'integer' or 'bool' (KINDS)."""
        return KINDS[self.kind].type

    @property
    def range(self) -> 'Range | None':
        """The allowed interval of the value (KINDS), None where any finite value goes."""
        return KINDS[self.kind].range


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
       'nonneg', True, ('sweep', 'fmu', 'sensitivity')),
    _S('engine_lag', 0.0, 's', 'engine torque first-order time constant τ_e (0 = none)', 'nonneg', True,
       ('sweep', 'fmu', 'sensitivity')),
    _S('engine_delay', 0.0, 's', 'engine torque transport delay T_d, a whole number of steps (0 = none)',
       'nonneg', False, ('fmu',)),
    _S('engine_speed_rpm', (), 'rpm', 'engine map: flywheel speeds, strictly increasing ([] = no map)',
       'list', True),
    _S('engine_full_load_nm', (), 'N·m', 'engine map: full-load torque at each speed', 'list', True),
    _S('engine_drag_nm', (), 'N·m', 'engine map: drag (closed-throttle) torque at each speed, <= full load',
       'list', True),
    _S('wheel_speed_teeth', 0, 'teeth/rev', 'toothed-wheel sensor on the wheel (0 = the true speed)', 'count',
       False, ('sweep',)),
    _S('engine_speed_teeth', 0, 'teeth/rev', 'toothed-wheel sensor on the flywheel (0 = the true speed)',
       'count', False, ('sweep',)),
    _S('sensor_noise_rad_s', 0.0, 'rad/s', 'std of white noise on each measured speed', 'nonneg'),
    _S('accel_noise', 0.0, 'm/s²', 'std of white noise on the measured acceleration', 'nonneg'),
    _S('seed', 0, '-', 'seed of the sensor noise generator', 'int'),
    _S('sensor_delay', 0.0, 's', 'sensor delay, a whole number of publish periods', 'nonneg'),
    _S('sensors', False, '-', 'publish and record sensors/speeds and sensors/acceleration', 'bool'),
)

#: The clutch and the gearbox (shared/MODEL.md "The clutch and the gearbox"; `series` only): off by default.
DRIVELINE_SPECS: tuple[ParamSpec, ...] = (
    _S('clutch_torque_nm', 0.0, 'N·m', 'friction clutch capacity (kinetic, at full engagement; 0 = none, '
       'a rigid connection)', 'nonneg', False, ('sweep', 'fmu')),
    _S('clutch_disc_inertia', 0.1, 'kg·m²', "the clutch disc's friction ring (a coordinate of its own when "
       'clutch_torque_nm > 0)', 'inertia', False, ('sweep', 'fmu')),
    _S('clutch_peak', 1.25, '-', 'static over kinetic friction of the clutch (>= 1)', 'positive', False,
       ('sweep', 'fmu')),
    _S('clutch_mu_slope', 0.0, '1/(rad/s)', 'slip dependence of the clutch friction, '
       'φ = max(0, 1 + slope·|Δω|) (< 0: judder)', 'any', False, ('sweep', 'fmu')),
    _S('clutch_lag', 0.05, 's', 'clutch actuator first-order time constant (0 = none)', 'nonneg', False,
       ('sweep', 'fmu')),
    _S('gearbox_i1', (), '-', 'splitter ratio (gears 3-4) of each forward gear, gear 1 first '
       '([] = the fixed i1)', 'list', False, ('fmu',)),
    _S('gearbox_i2', (), '-', 'main box ratio (gears 5-6) of each forward gear ([] = the fixed i2)', 'list', False, ('fmu',)),
    _S('gearbox_i3', (), '-', 'range ratio (gears 7-8) of each forward gear ([] = the fixed i3)', 'list', False, ('fmu',)),
    _S('gear', 1, '-', 'the gear engaged at the start, 0 (neutral) ... n (1 without tables)', 'count', False,
       ('sweep', 'fmu')),
    _S('shift_release_torque', 50.0, 'N·m', 'a changing stage disengages once the torque at its input is '
       'below this', 'positive', False, ('fmu',)),
    _S('sync_torque_nm', 400.0, 'N·m', 'synchroniser capacity, at the stage input', 'positive', False, ('fmu',)),
    _S('sync_tolerance', 0.5, 'rad/s', "a stage engages once its slip (at its input) is within this",
       'positive', False, ('fmu',)),
    _S('brake_torque_nm', 0.0, 'N·m', 'service brake capacity at the wheels at full brake input (0 = none)', 'nonneg', False, ('fmu',)),
)
del _S

#: Every parameter of Params: the truck's (PARAM_SPECS) and the plant's (PLANT_SPECS).
ALL_SPECS: tuple[ParamSpec, ...] = PARAM_SPECS + PLANT_SPECS + DRIVELINE_SPECS
SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in ALL_SPECS}
#: Names of the plant parameters (optional in a params file: an older file stays valid).
PLANT_KEYS = frozenset(s.name for s in PLANT_SPECS + DRIVELINE_SPECS)
_TRUCK_NAMES = frozenset(s.name for s in PARAM_SPECS)

#: Keys of a params file that configure a run, not the truck; Params ignores them.
RUN_KEYS = frozenset({
    'model', 'integrator', 'step', 'publish_rate', 'clock_mode', 'initial_torque',
    'command_timeout', 'torque_limits', 'record_path', 'duration', 'use_sim_time',
    'start_at_rest', 'initial_speed', 'initial_state',
    # the node's start gating and live view
    'start_paused', 'wait_for_subscribers', 'foxglove_port', 'foxglove_host',
    # lockstep: the input topics a tick waits for, one message of each
    'pair_inputs',
})

# -- the node's parameters, as plain data (the node makes its rclpy descriptors of them; no rclpy here)

@dataclass(frozen=True)
class NodeParameter:
    """How a node declares one parameter: plain data its node turns into a ParameterDescriptor."""

    name: str
    type: str                  # 'double', 'double_array', 'integer', 'bool' or 'string'
    default: Any
    description: str           # with the unit
    read_only: bool
    range: tuple | None = None  # (lo, hi), both included (a ROS range is closed)
    constraints: str = ''
    dynamic_typing: bool = False   # a list: rclpy would type its empty default as a byte array


RUNTIME_TEXT = 'changeable at run time; the model is rebuilt between steps'
READ_ONLY_TEXT = 'read-only: restart the node to change it'


def node_parameter(spec: ParamSpec) -> NodeParameter:
    """The node's declaration of the parameter ``spec``.

    The truck's (PARAM_SPECS) carry their kind's range. The others are left
    to :func:`validate_value` alone: rclpy checks a range before any callback
    and its refusal names no unit, where ours does.
    """
    kind = KINDS[spec.kind]
    rng = kind.range.closed if kind.range is not None and spec.name in _TRUCK_NAMES else None
    text = RUNTIME_TEXT if spec.runtime else READ_ONLY_TEXT
    is_list = kind.type == 'double_array'
    return NodeParameter(spec.name, kind.type, list(spec.default) if is_list else spec.default,
                         f'{spec.description} [{spec.unit}]', not spec.runtime, rng,
                         ('a list of numbers; ' if is_list else '') + text, dynamic_typing=is_list)


def node_parameters() -> dict[str, NodeParameter]:
    """The node's declaration of every parameter of Params (ALL_SPECS), by name."""
    return {s.name: node_parameter(s) for s in ALL_SPECS}


def coerce(declared: str, given: str, value):
    """(type, value) a parameter declared ``declared`` takes for ``value`` given as ``given``, or None.

    Types as :attr:`NodeParameter.type`, and 'integer_array', 'byte_array',
    'not_set' for what was given: a whole number for a double (``-p
    c_s:=20000``, ``ros2 param set``) is the number it is, and so is an
    integer list for a double list; an empty list in a params file, which rcl
    reads as "not set" or bytes, is an empty double list. None: leave it as given.
    """
    if declared == 'double' and given == 'integer':
        return 'double', float(value)
    if declared == 'double_array' and given == 'integer_array':
        return 'double_array', [float(v) for v in value]
    if declared == 'double_array' and given in ('not_set', 'byte_array') and not len(value or ()):
        return 'double_array', []
    return None

def validate_value(name: str, value: Any) -> float:
    """Check one parameter value and return it as a float.

    ``name`` is the parameter (a key of PARAM_SPECS), ``value`` what was given.
    Raises :class:`ParameterError` naming the key, the value and what is allowed.
    """
    spec = SPEC_BY_NAME.get(name)
    if spec is None:
        raise ParameterError(
            f"unknown parameter '{name}'; known parameters: {', '.join(SPEC_BY_NAME)}")
    return check_spec_value(spec, value)


def check_spec_value(spec: ParamSpec, value: Any):
    """``value`` checked against ``spec`` (its kind's rules, :data:`KINDS`), as the kind's type."""
    name, kind = spec.name, KINDS[spec.kind]
    if kind.type != 'double':
        return _validate_other(spec, kind, value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(
            f"parameter '{name}' = {value!r} is not a number; expected a number in {spec.unit}")
    v = float(value)
    if math.isnan(v):
        raise ParameterError(f"parameter '{name}' = nan; expected a number in {spec.unit}")
    infinite_ok = spec.default == _INF
    if math.isinf(v) and not (infinite_ok and v > 0):
        raise ParameterError(
            f"parameter '{name}' = {v}; expected a finite number in {spec.unit}"
            + (' (or .inf for rigid)' if infinite_ok else ''))
    if kind.range is not None and not (math.isinf(v) or v in kind.range):
        raise ParameterError(f"parameter '{name}' = {v!r}; " + _rule(spec, kind))
    return v


def _rule(spec: ParamSpec, kind: Kind) -> str:
    return kind.rule.format(kind=spec.kind, article='an' if spec.kind[0] in 'aeiou' else 'a', unit=spec.unit)


def _validate_other(spec: ParamSpec, kind: Kind, value: Any):
    name = spec.name
    if kind.type == 'bool':
        if not isinstance(value, bool):
            raise ParameterError(f"parameter '{name}' = {value!r}; expected true or false")
        return value
    if kind.type == 'integer':
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"parameter '{name}' = {value!r}; expected a whole number "
                                 f"({'>= 0, ' if kind.range is not None else ''}{spec.unit})")
        if kind.range is not None and value not in kind.range:
            raise ParameterError(f"parameter '{name}' = {value!r}; " + _rule(spec, kind))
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


def check_relations(values: Mapping[str, Any]) -> None:
    """The checks between parameters, each written once: M_emin <= M_emax and the engine map.

    ``values`` is one parameter set (name -> value), or a sweep's: a column
    (P,) for each swept parameter and one value for the others; the error
    then names the first variant that breaks a check. Raises ParameterError.
    """
    lo, hi = values['M_emin'], values['M_emax']
    if isinstance(lo, (int, float)) and isinstance(hi, (int, float)):   # one set (Params builds many)
        if lo > hi:
            raise ParameterError(f'M_emin = {lo:g} is above M_emax = {hi:g}; expected M_emin <= M_emax')
    else:
        import numpy as np
        P = max(np.size(lo), np.size(hi))
        bad = np.flatnonzero(np.broadcast_to(np.asarray(lo) > np.asarray(hi), (P,)))
        if bad.size:
            k = int(bad[0])
            raise ParameterError(f'variant {k}: M_emin = {np.broadcast_to(lo, (P,))[k]:g} is above M_emax = '
                                 f'{np.broadcast_to(hi, (P,))[k]:g}; expected M_emin <= M_emax')
    check_engine_map(values.get('engine_speed_rpm', ()), values.get('engine_full_load_nm', ()),
                     values.get('engine_drag_nm', ()))
    check_driveline(values)


def check_driveline(values: Mapping[str, Any]) -> None:
    """Refuse a clutch or gearbox that cannot be built (ParameterError naming the value).

    ``values``: name -> value of one parameter set. The three ratio tables
    of one length n (or all empty), each ratio > 0, the start gear within
    0 ... n (1 without tables), clutch_peak >= 1.
    """
    peak = values.get('clutch_peak', 1.25)
    if not (isinstance(peak, (int, float)) and peak >= 1.0):
        raise ParameterError(f'clutch_peak = {peak!r}; expected static over kinetic friction >= 1')
    tables = {k: tuple(values.get(k, ())) for k in ('gearbox_i1', 'gearbox_i2', 'gearbox_i3')}
    lens = {len(t) for t in tables.values()}
    if len(lens) > 1:
        raise ParameterError('gearbox ratio tables of unequal length ('
                             + ', '.join(f'{k}: {len(t)}' for k, t in tables.items())
                             + '); expected three lists of one length n, one ratio per forward gear '
                               '(or all empty: the fixed i1, i2, i3)')
    for k, t in tables.items():
        for g, r in enumerate(t, start=1):
            if not r > 0:
                raise ParameterError(f'{k} = {list(t)!r}: gear {g} has ratio {r:g}; expected every ratio > 0')
    n = lens.pop()
    gear = values.get('gear', 1)
    if n == 0 and gear != 1:
        raise ParameterError(f'gear = {gear!r} without gearbox tables; expected 1 (the fixed i1, i2, i3), '
                             'or give gearbox_i1, gearbox_i2, gearbox_i3')
    if n and not 0 <= gear <= n:
        raise ParameterError(f'gear = {gear!r} is out of range; expected 0 (neutral) ... {n} '
                             f'(the tables have {n} gears)')


def c_u(values: Mapping[str, Any]):
    """Drive shaft + tyre in series, 1/c_u = 1/c_o + 1/c_t (eq 9), N·m/rad, the one place it is derived.

    ``values`` name -> value (floats, arrays of a sweep's variants or the
    complex values of a complex step alike); a 'c_u' entry overrides eq 9.
    """
    if 'c_u' in values:
        return values['c_u']
    return 1.0 / (1.0 / values['c_o'] + 1.0 / values['c_t'])


#: Derived values a sensitivity or a sweep may address directly (each then overrides its derivation).
DERIVED_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec('c_u', None, 'N·m/rad', 'drive shaft and tyre in series (eq 9); set directly, it overrides '
              'c_o and c_t', 'stiffness'),
)
#: The runners that study parameters offline, and whether they address DERIVED_SPECS.
RUNNERS = {'sensitivity': True, 'sweep': True, 'fmu': False}


def runner_specs(runner: str) -> tuple[ParamSpec, ...]:
    """The parameters ``runner`` (a key of :data:`RUNNERS`) takes, in table order.

    The truck's own (PARAM_SPECS) every one, the derived ones (c_u) where
    the runner addresses them, and each other spec that names the runner
    in its ``runners``.
    """
    if runner not in RUNNERS:
        raise ParameterError(f"runner '{runner}'; expected one of {', '.join(RUNNERS)}")
    return (PARAM_SPECS + (DERIVED_SPECS if RUNNERS[runner] else ())
            + tuple(s for s in ALL_SPECS if s.name not in _TRUCK_NAMES and runner in s.runners))


def runner_parameters(runner: str) -> tuple[str, ...]:
    """The names of the parameters ``runner`` takes (:func:`runner_specs`)."""
    return tuple(s.name for s in runner_specs(runner))


def runner_spec(runner: str, name: str) -> ParamSpec:
    """The spec of parameter ``name`` that ``runner`` takes; ParameterError listing its known ones if none."""
    spec = next((s for s in runner_specs(runner) if s.name == name), None)
    if spec is None:
        raise ParameterError(f"unknown parameter '{name}'; known parameters: "
                             f"{', '.join(runner_parameters(runner))}")
    return spec


def check_runner_value(runner: str, name: str, value: Any):
    """``value`` of parameter ``name`` checked as Params checks it, for ``runner`` (unknown: ParameterError)."""
    return check_spec_value(runner_spec(runner, name), value)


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


_FIELD_TYPES = {'double': float, 'double_array': tuple, 'integer': int, 'bool': bool}


class _ParamsMethods:
    # What Params does; its fields are generated from the spec table below the class.

    def __post_init__(self):
        for fld in dataclasses.fields(self):
            object.__setattr__(self, fld.name, validate_value(fld.name, getattr(self, fld.name)))
        check_relations(self.__dict__)

    @property
    def plant_changes(self) -> dict[str, Any]:
        """The plant parameters that differ from their defaults (empty: the plain linear model)."""
        return {s.name: getattr(self, s.name) for s in PLANT_SPECS + DRIVELINE_SPECS
                if getattr(self, s.name) != s.default}

    @property
    def has_engine_map(self) -> bool:
        """Whether an engine full-load/drag map is given."""
        return len(self.engine_speed_rpm) > 0

    @property
    def c_u(self) -> float:
        """Equivalent drive shaft + tyre stiffness, 1/c_u = 1/c_o + 1/c_t (eq 9), N·m/rad."""
        return c_u({'c_o': self.c_o, 'c_t': self.c_t})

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



#: The truck's parameters (SI), one field per spec of ALL_SPECS (name, type, default: the table's).
Params = dataclasses.make_dataclass(
    'Params', [(s.name, _FIELD_TYPES[s.type], dataclasses.field(default=s.default)) for s in ALL_SPECS],
    bases=(_ParamsMethods,), frozen=True,
    namespace={'__module__': __name__, '__doc__': """The truck's parameters (SI). Field names are the paper's symbols.

    One field per spec of :data:`ALL_SPECS`, its default the table's.
    Build with ``Params()`` for the defaults, :meth:`from_mapping`, or
    :func:`load_params` for a YAML file; change with :meth:`replace`.
    """})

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
