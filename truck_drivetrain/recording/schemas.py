"""What each channel of a rosbag2 MCAP file says: errors, QoS profiles, topic names, schemas.

rosbag2's MCAP storage (Jazzy) writes one schema per type (``pkg/msg/Type``,
encoding ``ros2msg``, the full definition text of
:func:`truck_drivetrain.msgdefs.full_definition`) and channels with message
encoding ``cdr`` and two metadata keys: ``offered_qos_profiles`` (a YAML
sequence of version-9 QoS profiles) and ``topic_type_hash`` (RIHS01_...).
"""
from __future__ import annotations

import math
import re
from typing import Mapping, Sequence

import yaml

from .. import msgdefs
from ..errors import TruckDrivetrainError

__all__ = ['RecordingError', 'BagError', 'DEFAULT_QOS', 'qos_profile', 'qos_profiles_yaml',
           'schema_record', 'channel_metadata', 'absolute_name', 'namespace_prefix']

_NS = 1_000_000_000


class RecordingError(TruckDrivetrainError, ValueError):
    """Bad input to the :class:`~truck_drivetrain.recording.Recorder` (shapes, stamps, names)."""


class BagError(TruckDrivetrainError):
    """A bag that cannot be read as asked: missing, not MCAP, no such topic or field."""


# rmw's infinite duration, as rosbag2 records what a Fast DDS publisher offers
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
#: the QoS profile recorded for every topic unless told otherwise: what an rclpy
#: publisher with depth 10 offers (rosbag2 version-9 form)
DEFAULT_QOS = {
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': dict(_INFINITE), 'lifespan': dict(_INFINITE), 'liveliness': 'automatic',
    'liveliness_lease_duration': dict(_INFINITE), 'avoid_ros_namespace_conventions': False,
}
_QOS_CHOICES = {
    'history': ('keep_last', 'keep_all', 'system_default', 'unknown'),
    'reliability': ('reliable', 'best_effort', 'system_default', 'best_available', 'unknown'),
    'durability': ('volatile', 'transient_local', 'system_default', 'best_available', 'unknown'),
    'liveliness': ('automatic', 'manual_by_topic', 'system_default', 'best_available', 'unknown'),
}
_QOS_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')


def _duration(name, value) -> dict:
    if isinstance(value, Mapping):
        try:
            sec, nsec = int(value['sec']), int(value['nsec'])
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"QoS {name} = {value!r}: expected {{sec: int, nsec: int}}") from None
    elif isinstance(value, str) and value == 'infinite':
        return dict(_INFINITE)
    elif isinstance(value, (int, float)) and math.isfinite(value) and value >= 0:
        sec, nsec = int(value), int(round((value - int(value)) * _NS))
    else:
        raise RecordingError(f"QoS {name} = {value!r}: expected {{sec, nsec}}, seconds >= 0 or 'infinite'")
    if sec < 0 or not 0 <= nsec < _NS:
        raise RecordingError(f'QoS {name} = {value!r}: sec must be >= 0 and nsec in [0, 1e9)')
    return {'sec': sec, 'nsec': nsec}


def qos_profile(qos: Mapping | None) -> dict:
    """:data:`DEFAULT_QOS` updated by `qos` (a mapping of rosbag2 QoS keys), validated.

    Parameters
    ----------
    qos : mapping or None
        Keys of :data:`DEFAULT_QOS`; enums as strings, durations as
        ``{sec, nsec}``, seconds or ``'infinite'``.
    """
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT_QOS.items()}
    if qos is None:
        return out
    if not isinstance(qos, Mapping):
        raise RecordingError(f'qos must be a mapping of QoS keys, got {type(qos).__name__}')
    for key, value in qos.items():
        if key not in out:
            raise RecordingError(f"unknown QoS key {key!r}; expected one of {', '.join(DEFAULT_QOS)}")
        if key in _QOS_CHOICES:
            if value not in _QOS_CHOICES[key]:
                raise RecordingError(f"QoS {key} = {value!r}; expected one of {', '.join(_QOS_CHOICES[key])}")
            out[key] = value
        elif key in _QOS_DURATIONS:
            out[key] = _duration(key, value)
        elif key == 'depth':
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise RecordingError(f'QoS depth = {value!r}; expected an integer >= 0')
            out[key] = value
        else:
            if not isinstance(value, bool):
                raise RecordingError(f'QoS {key} = {value!r}; expected true or false')
            out[key] = value
    return out


def qos_profiles_yaml(profiles: Sequence[Mapping]) -> str:
    """The ``offered_qos_profiles`` channel metadata: a YAML sequence as rosbag2 (v9) dumps it.

    Parameters
    ----------
    profiles : sequence of mapping
        QoS profiles with the keys of :data:`DEFAULT_QOS` (enums as strings,
        durations as ``{sec, nsec}``).
    """
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False,
                          default_flow_style=False).rstrip('\n')


def schema_record(type_name: str) -> tuple[str, str, bytes]:
    """(name, encoding, data) of the schema rosbag2 writes for a type: the full .msg text.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type``.
    """
    return type_name, 'ros2msg', msgdefs.full_definition(type_name).encode()


def channel_metadata(type_name: str, qos_yaml: str) -> dict[str, str]:
    """The metadata of a rosbag2 channel: offered QoS profiles and the RIHS01 type hash ('' if none)."""
    return {'offered_qos_profiles': qos_yaml, 'topic_type_hash': msgdefs.type_hash(type_name)}


_NAME_TOKEN = re.compile(r'^[A-Za-z_][A-Za-z0-9_]*$')


def absolute_name(namespace: str, name: str) -> str:
    """`name` resolved in `namespace` (absolute names stay), checked as a ROS 2 topic name."""
    if not isinstance(name, str) or not name.strip('/'):
        raise RecordingError(f'topic name {name!r} is empty')
    full = name if name.startswith('/') else namespace.rstrip('/') + '/' + name
    tokens = full[1:].split('/')
    if full.endswith('/') or any(not _NAME_TOKEN.match(t) for t in tokens):
        raise RecordingError(f"topic name {full!r} is not a valid ROS 2 name (tokens of letters, digits "
                             "and '_', not starting with a digit, separated by single '/')")
    return full


def namespace_prefix(ns: str) -> str:
    """A ROS namespace as a prefix ending in '/' ('/' for none), checked."""
    if not isinstance(ns, str):
        raise RecordingError(f'namespace must be a string, got {ns!r}')
    ns = '/' + ns.strip('/')
    if ns != '/':
        absolute_name('/', ns)
    return ns if ns.endswith('/') else ns + '/'
