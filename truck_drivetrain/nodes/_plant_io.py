"""The simulator node's side of the HIL plant: its parameters and its extra topics.

Kept out of nodes/simulator.py so that the node's own code only calls in:
:func:`declare_plant_parameters`, :func:`plant_values` and :class:`PlantOutputs`.

Parameters (shared/INTERFACE.md "Additions"): the doubles as doubles, the
teeth and the seed as integers, ``sensors`` as a bool, the engine map's lists
as double arrays (an integer list, and ``[]`` in a params file, which rcl
reads as "not set", are taken as the numbers they are). Each value is
checked by :func:`truck_drivetrain.params.validate_value`, so a bad one is
refused with the parameter, the value and what is allowed, at start and at a
run-time change.

Topics, every publish period: ``drivetrain/backlash`` (sensor_msgs/JointState,
with backlash: joint ``half_shafts`` position θ rad, velocity θ' rad/s,
effort the half-shaft torque N·m; joint ``play_open`` position 1.0 while the
play is open), and with ``sensors`` true ``sensors/speeds`` (JointState,
joints ``wheel`` and ``flywheel``) and ``sensors/acceleration``
(AccelStamped), stamped with the measurement time. All are recorded.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import AccelStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from ..params import PLANT_SPECS, ParameterError, validate_value

__all__ = ['declare_plant_parameters', 'plant_values', 'coerce_plant_parameter', 'PlantOutputs']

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


class PlantOutputs:
    """Publishes (and records) drivetrain/backlash and sensors/* each tick; see the module docstring.

    The messages are pre-serialised Packets (truck_drivetrain.packets): per
    tick only the numbers are written, and the recording takes the same bytes.
    """

    def __init__(self, node, stepper, qos, frame_id: str, make_publisher):
        from rclpy.serialization import serialize_message

        from ..packets import Packet
        self.node, self.stepper, self.frame_id = node, stepper, frame_id
        self._make = lambda t, name: make_publisher(t, name, qos)

        def packet(cls, msg):
            if hasattr(msg, 'header'):
                msg.header.frame_id = frame_id
            return Packet(cls, serialize_message(msg), 'header.stamp')
        two = [0.0, 0.0]
        self._pk_bl = packet(JointState, JointState(name=['half_shafts', 'play_open'], position=two,
                                                    velocity=two, effort=two))
        self._off_bl = (self._pk_bl.offset('position', 2), self._pk_bl.offset('velocity', 2),
                        self._pk_bl.offset('effort', 2))
        self._pk_sp = packet(JointState, JointState(name=['wheel', 'flywheel'], position=two, velocity=two))
        self._off_sp = (self._pk_sp.offset('position', 2), self._pk_sp.offset('velocity', 2))
        self._pk_acc = packet(AccelStamped, AccelStamped())
        self._off_acc = self._pk_acc.offset('accel.linear.x')
        self.pub_backlash = None
        self.pub_speeds = self.pub_accel = None
        if stepper.sensors is not None:
            self.pub_speeds = self._make(JointState, 'sensors/speeds')
            self.pub_accel = self._make(AccelStamped, 'sensors/acceleration')

    @property
    def active(self) -> bool:
        return self.stepper.sensors is not None or self.stepper.model.dead_zone is not None

    def publish(self, t_ns: int, x: np.ndarray, a: float, records) -> None:
        """Tick k's plant topics: state x_k and a_k at t_k = ``t_ns``; ``records`` a RecordQueue or None."""
        st = self.stepper
        m = st.model
        n = m.n
        if m.dead_zone is not None:
            el, av = m.dead_zone
            if self.pub_backlash is None:
                self.pub_backlash = self._make(JointState, 'drivetrain/backlash')
            theta = float(x[:n] @ av)
            pk, (op, ov, oe) = self._pk_bl.stamp(t_ns), self._off_bl
            pk.put_doubles(op, (theta, 1.0 if abs(theta) <= el.alpha else 0.0))
            pk.put_doubles(ov, (float(x[n:] @ av), 0.0))
            pk.put_doubles(oe, (-float(el.stiffness) * float(el.deflection(theta)), 0.0))
            data = pk.bytes()
            self.pub_backlash.publish(data)
            if records is not None:
                records.put_serialized('drivetrain/backlash', 'sensor_msgs/msg/JointState', t_ns, data)
        if st.sensors is not None:
            w, f = m.wheel, m.flywheel
            meas = st.sensors.measure([t_ns], [x[w]], [x[f]], [x[n + w]], [x[n + f]], [a])
            for i in range(len(meas)):
                ts = int(meas.stamps_ns[i])
                sp, (op, ov) = self._pk_sp.stamp(ts), self._off_sp
                sp.put_doubles(op, (meas.wheel_angle[i], meas.engine_angle[i]))
                sp.put_doubles(ov, (meas.wheel_speed[i], meas.engine_speed[i]))
                acc = self._pk_acc.stamp(ts)
                acc.put_double(self._off_acc, float(meas.acceleration[i]))
                d_sp, d_acc = sp.bytes(), acc.bytes()
                self.pub_speeds.publish(d_sp)
                self.pub_accel.publish(d_acc)
                if records is not None:
                    records.put_serialized('sensors/speeds', 'sensor_msgs/msg/JointState', ts, d_sp)
                    records.put_serialized('sensors/acceleration', 'geometry_msgs/msg/AccelStamped', ts, d_acc)


def refuse(exc: Exception) -> ParameterError:
    """A plant refusal as the node's ParameterError."""
    return exc if isinstance(exc, ParameterError) else ParameterError(str(exc))
