"""The one place the simulator reaches below rclpy's public API, each access with a public fallback.

rclpy (Jazzy, 7.x) has no public call that takes a waiting message without
an executor, and its executors cost ~0.2-0.4 ms of Python per wake-up
(measured: ``SingleThreadedExecutor.spin_once(timeout_sec=0)`` on a node
with two subscriptions, 0.3 ms; ``rclpy.experimental.EventsExecutor``,
0.19 ms of wall time). A 1 kHz loop cannot pay that every period. rclpy's
own executors and ``rclpy.wait_for_message`` take messages with
``Subscription.handle.take_message`` and wait with the implementation's
``WaitSet``; this module uses the same two calls, and nothing else does:

:func:`take_raw`
    Take one serialised message waiting on a ``raw=True`` subscription,
    with its reception time, without blocking (~5 µs).
:class:`RawWaitSet`
    Block (GIL released) until any of a few subscriptions has a message or a
    guard condition is triggered.

Version check: both are used only on an rclpy whose major version is in
:data:`TESTED_RCLPY_MAJOR` and where the calls exist with the expected
shape (probed once, :func:`internals_available`); anywhere else, or with
``TRUCK_DRIVETRAIN_RCLPY_PUBLIC_ONLY=1`` in the environment, the callers
take the public path instead: subscription callbacks run by an executor
(:func:`public_only` says which applies). test/test_rt_loop.py runs
the node both ways.

:func:`parameter_overrides`
    The node's overrides before they are declared (to coerce ``-p c_s:=20000``
    to a double and to name a bad value in the node's words).

Also here, because rclpy's QoSProfile does not pickle (its durations are
C objects): :func:`qos_to_dict` / :func:`qos_from_dict`, to hand a profile
to the real-time loop's process.
"""
from __future__ import annotations

import os
from importlib import metadata
from typing import Iterable

__all__ = ['TESTED_RCLPY_MAJOR', 'rclpy_version', 'internals_available', 'public_only', 'take_raw',
           'received_ns', 'message_key', 'overridden_qos', 'parameter_overrides',
           'RawWaitSet', 'qos_to_dict', 'qos_from_dict', 'PUBLIC_ONLY_ENV']

#: rclpy major versions whose internals this module was tested against (7 = Jazzy).
TESTED_RCLPY_MAJOR = (7,)
#: Set to 1 to force the public path everywhere (tests, or an untested rclpy that misbehaves).
PUBLIC_ONLY_ENV = 'TRUCK_DRIVETRAIN_RCLPY_PUBLIC_ONLY'

_probe: tuple[bool, str] | None = None


def rclpy_version() -> str:
    """The installed rclpy's version ('' if no distribution says)."""
    for dist in ('rclpy', 'ros-jazzy-rclpy', 'ros-rclpy'):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return ''


def public_only() -> bool:
    """True if the caller must use rclpy's public API only (forced, or internals unavailable)."""
    return not internals_available()[0]


def internals_available() -> tuple[bool, str]:
    """Whether :func:`take_raw` and :class:`RawWaitSet` may be used, and why (in words)."""
    global _probe
    if os.environ.get(PUBLIC_ONLY_ENV, '').strip() not in ('', '0'):
        return False, f'public rclpy API only ({PUBLIC_ONLY_ENV} is set)'
    if _probe is None:
        _probe = _check()
    return _probe


def _check() -> tuple[bool, str]:
    version = rclpy_version()
    try:
        major = int(version.split('.')[0])
    except ValueError:
        return False, f"public rclpy API only (rclpy version '{version}' unknown)"
    if major not in TESTED_RCLPY_MAJOR:
        return False, (f'public rclpy API only (rclpy {version}: the internals were tested on '
                       f'{", ".join(map(str, TESTED_RCLPY_MAJOR))}.x)')
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation as impl
        ws_cls = impl.WaitSet
        sub_cls = impl.Subscription
    except (ImportError, AttributeError) as exc:
        return False, f'public rclpy API only (rclpy {version}: {exc})'
    for cls, names in ((ws_cls, ('clear_entities', 'add_subscription', 'add_guard_condition', 'wait',
                                 'get_ready_entities')),
                       (sub_cls, ('take_message',))):
        missing = [n for n in names if not hasattr(cls, n)]
        if missing:
            return False, f'public rclpy API only (rclpy {version}: no {cls.__name__}.{missing[0]})'
    return True, f'rclpy {version} take_message/WaitSet (the calls its executors use)'


def take_raw(sub, msg_type) -> tuple[bytes, int, tuple] | None:
    """One serialised message waiting on ``sub``, its reception time and identity, or None.

    Never blocks. ``sub`` is an rclpy Subscription created with ``raw=True``;
    the time is the middleware's ``received_timestamp`` (ns on the system
    clock, 0 where the middleware does not say); the identity is
    :func:`message_key` of its info. Only when :func:`internals_available`.
    """
    with sub.handle:
        taken = sub.handle.take_message(msg_type, True)
    if taken is None:
        return None
    data, info = taken
    return data, received_ns(info), message_key(info)


def received_ns(info) -> int:
    """``received_timestamp`` of a message info (rclpy's MessageInfo dict), 0 if unknown."""
    try:
        return int(info['received_timestamp'])
    except (TypeError, KeyError, ValueError):
        return 0


def message_key(info) -> tuple:
    """(source_timestamp, publication_sequence_number): the same message seen by two readers."""
    try:
        return (info.get('source_timestamp'), info.get('publication_sequence_number'))
    except AttributeError:
        return (None, None)


class RawWaitSet:
    """A wait set over a few subscriptions and guard conditions, kept for their lifetime.

    Only when :func:`internals_available`. ``wait(timeout_ns)`` blocks with
    the GIL released until a message waits on one of the subscriptions, a
    guard condition (rclpy.guard_condition.GuardCondition, public) is
    triggered, or the timeout; it returns the subscriptions with a message.
    """

    def __init__(self, context, subscriptions: Iterable, guards: Iterable = ()):
        from rclpy.impl.implementation_singleton import rclpy_implementation as impl
        self._subs = list(subscriptions)
        self._guards = list(guards)
        self._ws = impl.WaitSet(len(self._subs), len(self._guards), 0, 0, 0, 0, context.handle)

    def wait(self, timeout_ns: int) -> list:
        """The subscriptions with a message waiting after at most ``timeout_ns`` (may be empty)."""
        handles = [s.handle for s in self._subs]
        guards = [g.handle for g in self._guards]
        for h in handles + guards:
            h.__enter__()
        try:
            self._ws.clear_entities()
            for h in handles:
                self._ws.add_subscription(h)
            for g in guards:
                self._ws.add_guard_condition(g)
            self._ws.wait(int(timeout_ns))
            ready = self._ws.get_ready_entities('subscription')
        finally:
            for h in reversed(handles + guards):
                h.__exit__(None, None, None)
        return [s for s in self._subs if s.handle.pointer in ready]


def overridden_qos(node, topic_name: str, qos, options, entity: str = 'subscription'):
    """``qos`` with the standard ``qos_overrides.<topic>.<entity>.<policy>`` parameters applied.

    What ``create_subscription(..., qos_overriding_options=options)`` does to
    the profile (the same parameter names, read-only, declared on ``node``
    with the profile's values as defaults), with the public parameter API,
    for an entity another process creates (nodes/rt_loop.py). ``topic_name``
    is the resolved name; ``entity`` 'subscription' or 'publisher'. Returns
    the profile (changed in place).
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy import qos as q
    from rclpy.duration import Duration
    enums = {'history': q.HistoryPolicy, 'reliability': q.ReliabilityPolicy,
             'durability': q.DurabilityPolicy, 'liveliness': q.LivelinessPolicy}
    suffix = '' if options.entity_id is None else f'_{options.entity_id}'
    for policy in options.policy_kinds:
        pname = policy.name.lower()
        if entity == 'subscription' and pname == 'lifespan':
            continue
        current = getattr(qos, pname)
        if pname in enums:
            default = current.name.lower()
        elif isinstance(current, Duration):
            default = current.nanoseconds
        else:
            default = current
        name = f'qos_overrides.{topic_name}.{entity}{suffix}.{pname}'
        desc = ParameterDescriptor(
            description=f'{pname} for {entity} `{topic_name}` with id `{options.entity_id}`',
            read_only=True)
        value = (node.get_parameter(name) if node.has_parameter(name)
                 else node.declare_parameter(name, default, desc)).value
        if pname in enums:
            try:
                value = enums[pname][str(value).upper()]
            except KeyError:
                raise ValueError(f"{name} = '{value}'; expected one of "
                                 f"{', '.join(m.lower() for m in enums[pname].__members__)}") from None
        elif isinstance(current, Duration):
            value = Duration(nanoseconds=int(value))
        setattr(qos, pname, value)
    return qos


def parameter_overrides(node) -> dict:
    """The node's parameter overrides (-p, --params-file): name -> rclpy Parameter, changeable.

    rclpy has no public reader of them before declaring, and its
    ``automatically_declare_parameters_from_overrides`` refuses an empty list
    (``engine_speed_rpm: []`` in config/truck.yaml: "statically typed
    parameter ... PARAMETER_NOT_SET"). So on a tested rclpy this is the dict
    ``declare_parameter`` reads (``Node._parameter_overrides``; a coerced
    entry put back here is what gets declared); anywhere else, or with the
    public API forced, an empty dict: the node then declares its defaults
    and rclpy applies the overrides itself, without the node's integer-to-
    double coercion or its own wording of a bad value.
    """
    if internals_available()[0]:
        overrides = getattr(node, '_parameter_overrides', None)
        if isinstance(overrides, dict):
            return overrides
    return {}


_QOS_ENUMS = ('history', 'reliability', 'durability', 'liveliness')
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def qos_to_dict(qos) -> dict:
    """A QoSProfile as plain values (enums as ints, durations as ns) that pickle."""
    out = {'depth': int(qos.depth),
           'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions)}
    for name in _QOS_ENUMS:
        out[name] = int(getattr(qos, name))
    for name in _QOS_DURATIONS:
        out[name] = int(getattr(qos, name).nanoseconds)
    return out


def qos_from_dict(d: dict):
    """The QoSProfile :func:`qos_to_dict` described."""
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                           ReliabilityPolicy)
    kinds = {'history': HistoryPolicy, 'reliability': ReliabilityPolicy,
             'durability': DurabilityPolicy, 'liveliness': LivelinessPolicy}
    kw = {name: kinds[name](d[name]) for name in _QOS_ENUMS}
    kw.update({name: Duration(nanoseconds=d[name]) for name in _QOS_DURATIONS})
    return QoSProfile(depth=d['depth'], avoid_ros_namespace_conventions=d['avoid_ros_namespace_conventions'],
                      **kw)
