"""What the small nodes (torque_profile, comfort_controller, comfort_monitor, amt_controller) share.

Declaring parameters with descriptors that state the unit and range, taking
``-p k_d:=100`` (an integer on the command line) for a double parameter,
and subscribing with the QoS a publisher offers. Their ``main`` is :func:`._main.run_node`.
"""
from __future__ import annotations

import math

import rclpy
import rclpy.exceptions
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..errors import TruckDrivetrainError
from ..params import coerce
from . import rclpy_adapter

__all__ = ['NodeInputError', 'declare', 'coerce_integers', 'subscribe_when_published', 'JointSpeeds']

_TYPES = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
          str: Parameter.Type.STRING}


class NodeInputError(TruckDrivetrainError, ValueError):
    """A parameter value a node cannot start (or go on) with; the message says why."""


def coerce_integers(node, parameters):
    """Integers given for double parameters become doubles (``-p rate:=100``, ``ros2 param set``)."""
    return [as_declared(p, Parameter.Type(node.describe_parameter(p.name).type))
            if node.has_parameter(p.name) else p for p in parameters]


def as_declared(p: Parameter, declared: Parameter.Type) -> Parameter:
    """``p`` as a parameter declared of type ``declared`` takes it (the rule: params.coerce)."""
    c = coerce(declared.name.lower(), p.type_.name.lower(), p.value)
    return p if c is None else Parameter(p.name, Parameter.Type[c[0].upper()], c[1])


def declare(node, name: str, default, description: str, unit: str = '', *, read_only: bool = False,
            low: float | None = None, high: float | None = None, choices=None):
    """Declare one parameter with a descriptor; return its value (checked against range/choices)."""
    ptype = _TYPES[type(default)]
    # rclpy has no public reader of overrides before declaring: the adapter's (empty on the public path)
    overrides = rclpy_adapter.parameter_overrides(node)
    if name in overrides:
        overrides[name] = as_declared(overrides[name], ptype)
    text = f'{description} [{unit}]' if unit else description
    if choices:
        text += f"; one of: {', '.join(choices)}"
    d = ParameterDescriptor(name=name, type=ptype.value, description=text, read_only=read_only)
    if low is not None or high is not None:
        lo = -math.inf if low is None else low
        hi = math.inf if high is None else high
        if ptype == Parameter.Type.DOUBLE:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        elif ptype == Parameter.Type.INTEGER:
            d.integer_range = [IntegerRange(from_value=int(max(lo, -2 ** 63)),
                                            to_value=int(min(hi, 2 ** 63 - 1)), step=1)]
    try:
        value = node.declare_parameter(name, default, d).value
    except rclpy.exceptions.InvalidParameterTypeException as exc:
        hint = ' (with a decimal point, e.g. 100.0)' if ptype == Parameter.Type.DOUBLE else ''
        raise NodeInputError(f"parameter '{name}': {exc}; expected a {ptype.name.lower()}{hint}") from None
    except rclpy.exceptions.InvalidParameterValueException as exc:
        raise NodeInputError(f"parameter '{name}': {exc}") from None
    check(name, value, unit, low=low, high=high, choices=choices)
    return value


def check(name, value, unit='', *, low=None, high=None, choices=None):
    """Raise NodeInputError unless value is finite, within [low, high] and among choices."""
    if choices and value not in choices:
        raise NodeInputError(f"parameter '{name}' = {value!r}; expected one of {', '.join(choices)}")
    if isinstance(value, float):
        u = f' {unit}' if unit else ''
        if not math.isfinite(value):
            raise NodeInputError(f"parameter '{name}' = {value!r}; expected a finite number{u}")
        if low is not None and value < low:
            raise NodeInputError(f"parameter '{name}' = {value!r}{u}; expected >= {low:g}{u}")
        if high is not None and value > high:
            raise NodeInputError(f"parameter '{name}' = {value!r}{u}; expected <= {high:g}{u}")


def subscribe_when_published(node, msg_type, topic: str, callback, depth: int = 10):
    """Subscribe to ``topic`` once a publisher of it is discovered, with QoS matching it.

    Transient local when every publisher offers it (a late joiner then gets
    what was published before it came: the simulator's first state in
    lockstep), volatile otherwise; reliable when every publisher is. The
    rule of rmw's BEST_AVAILABLE, applied once the publishers are known:
    BEST_AVAILABLE itself is fixed when the subscription is created and so
    races with discovery (rmw's documentation says as much). Polls every
    50 ms of wall time.
    """
    from rclpy.clock import Clock, ClockType

    name = node.resolve_topic_name(topic)
    holder = {}

    def poll():
        infos = node.get_publishers_info_by_topic(name)
        if not infos:
            return
        holder['timer'].cancel()
        node.destroy_timer(holder['timer'])
        tl = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        rel = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=ReliabilityPolicy.RELIABLE if rel else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if tl else DurabilityPolicy.VOLATILE)
        holder['sub'] = node.create_subscription(msg_type, name, callback, qos)
        node.get_logger().info(f"subscribed to {name} ({'transient local' if tl else 'volatile'}, "
                               f"{'reliable' if rel else 'best effort'})")

    holder['timer'] = node.create_timer(0.05, poll, clock=Clock(clock_type=ClockType.STEADY_TIME))
    return holder


class JointSpeeds:
    """The stamp and two joints' velocities of a JointState, the joints' indices kept per name list.

    ``what`` names the stream in the warnings (``speeds``, ``joint states``);
    ``warn_once(key, text)`` is the node's. A message without either joint or
    without velocities gives None and a warning, once per key.
    """

    def __init__(self, first: str, second: str, what: str):
        self.first, self.second, self.what = first, second, what
        self._index = None      # (names tuple, i_first, i_second)

    def __call__(self, msg, warn_once):
        names = tuple(msg.name)
        if self._index is None or self._index[0] != names:
            try:
                self._index = (names, names.index(self.first), names.index(self.second))
            except ValueError:
                warn_once('joints', f"{self.what} without '{self.first}' and '{self.second}' "
                          f"(names: {', '.join(names)}); no command")
                self._index = None
                return None
        _, i, j = self._index
        if len(msg.velocity) <= max(i, j):
            warn_once('velocity', f'{self.what} without velocities; no command')
            return None
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        return t, float(msg.velocity[i]), float(msg.velocity[j])
