"""The simulator node's side of the HIL plant: its parameters.

Kept out of nodes/simulator.py so that the node's own code only calls in:
:func:`declare_plant_parameters` and :func:`plant_values`.

Parameters (shared/INTERFACE.md "Additions"): the doubles as doubles, the
teeth and the seed as integers, ``sensors`` as a bool, the engine map's lists
as double arrays (an integer list, and ``[]`` in a params file, which rcl
reads as "not set", are taken as the numbers they are). Each value is
checked by :func:`truck_drivetrain.params.validate_value`, so a bad one is
refused with the parameter, the value and what is allowed, at start and at a
run-time change.

Its topics (truck_drivetrain.node_engine.OUTPUTS), every publish period: ``drivetrain/backlash`` (sensor_msgs/JointState,
with backlash: joint ``half_shafts`` position θ rad, velocity θ' rad/s,
effort the half-shaft torque N·m; joint ``play_open`` position 1.0 while the
play is open), and with ``sensors`` true ``sensors/speeds`` (JointState,
joints ``wheel`` and ``flywheel``) and ``sensors/acceleration``
(AccelStamped), stamped with the measurement time. All are recorded.
"""
from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter

from ..params import PLANT_SPECS, ParameterError, validate_value

__all__ = ['declare_plant_parameters', 'plant_values', 'coerce_plant_parameter']

_SCALAR_TYPE = {'nonneg': Parameter.Type.DOUBLE, 'count': Parameter.Type.INTEGER,
                'int': Parameter.Type.INTEGER, 'bool': Parameter.Type.BOOL}
_NAMES = {s.name for s in PLANT_SPECS}


def coerce_plant_parameter(p: Parameter) -> Parameter:
    """An integer for a double plant parameter, or an integer list for a map list, as doubles."""
    spec = next((s for s in PLANT_SPECS if s.name == p.name), None)
    if spec is None:
        return p
    if spec.kind == 'nonneg' and p.type_ == Parameter.Type.INTEGER:
        return Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
    if spec.kind == 'list' and p.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
    if spec.kind == 'list' and p.type_ in (Parameter.Type.NOT_SET, Parameter.Type.BYTE_ARRAY):
        return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [])
    return p


def declare_plant_parameters(node, overrides: dict) -> None:
    """Declare the plant's parameters on ``node``, checking the given ``overrides`` (name -> Parameter) first."""
    for name in list(overrides):
        if name in _NAMES:
            overrides[name] = p = coerce_plant_parameter(overrides[name])
            validate_value(name, list(p.value) if p.type_ == Parameter.Type.DOUBLE_ARRAY else p.value)
    for spec in PLANT_SPECS:
        runtime = 'changeable at run time; the model is rebuilt between steps' if spec.runtime else \
            'read-only: restart the node to change it'
        if spec.kind == 'list':
            # dynamic typing: rclpy types an empty default as a byte array
            d = ParameterDescriptor(name=spec.name, description=f'{spec.description} [{spec.unit}]',
                                    read_only=not spec.runtime, dynamic_typing=True,
                                    additional_constraints='a list of numbers; ' + runtime)
            node.declare_parameter(spec.name, list(spec.default), d)
        else:
            d = ParameterDescriptor(name=spec.name, type=_SCALAR_TYPE[spec.kind].value,
                                    description=f'{spec.description} [{spec.unit}]',
                                    read_only=not spec.runtime, additional_constraints=runtime)
            node.declare_parameter(spec.name, spec.default, d)


def plant_values(node) -> dict:
    """The plant's parameter values of ``node`` (name -> value, lists as lists of float)."""
    out = {}
    for spec in PLANT_SPECS:
        v = node.get_parameter(spec.name).value
        out[spec.name] = list(v) if spec.kind == 'list' else v
    return out


def plant_change(p: Parameter):
    """(name, checked value) of a run-time change of a plant parameter, or None for another parameter."""
    if p.name not in _NAMES:
        return None
    p = coerce_plant_parameter(p)
    value = list(p.value) if p.type_ == Parameter.Type.DOUBLE_ARRAY else p.value
    return p.name, validate_value(p.name, value)


def refuse(exc: Exception) -> ParameterError:
    """A plant refusal as the node's ParameterError."""
    return exc if isinstance(exc, ParameterError) else ParameterError(str(exc))
