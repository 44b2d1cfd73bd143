"""ROS 2 message definitions as rosbag2 stores them: full ``ros2msg`` text and type hashes.

rosbag2's MCAP storage (Jazzy) writes, per schema, the root ``.msg`` file
verbatim (comments kept), then for each dependency, depth first and each
once: a newline, a line of 80 ``=``, ``MSG: <name as the field spells it>``
and that file's text (rosbag2_cpp LocalMessageDefinitionSource).  The
``.msg`` and ``.json`` files come from the ament prefix the ROS wheels
installed (``<prefix>/share/<pkg>/msg``); the ``.json`` holds the RIHS01
type hash rosbag2 records as ``topic_type_hash``.

Nothing here imports rclpy: the message classes are imported by name only
when asked for (:func:`message_class`).
"""
from __future__ import annotations

import functools
import importlib
import json
import os
import re
import sys
from pathlib import Path

from .errors import TruckDrivetrainError

__all__ = ['MessageDefinitionError', 'normalize_type', 'type_name_of', 'share_directory',
           'msg_text', 'full_definition', 'type_hash', 'message_class']

#: the separator line rosbag2 puts before each dependency
SEPARATOR = '=' * 80

# The same patterns rosbag2_cpp uses to find a .msg file's dependencies, so the
# text we write lists the same dependencies in the same order.
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPE_NAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$')
_PRIMITIVES = frozenset({'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
                         'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string'})


class MessageDefinitionError(TruckDrivetrainError, LookupError):
    """A message type whose definition or Python class cannot be found."""


def normalize_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``.

    Parameters
    ----------
    name : str
        A message type name.

    Raises
    ------
    MessageDefinitionError
        If `name` is not of either form.
    """
    m = _TYPE_NAME.match(str(name).strip())
    if not m:
        raise MessageDefinitionError(
            f"message type {name!r} is not of the form 'pkg/msg/Type' or 'pkg/Type'")
    return f'{m.group(1)}/msg/{m.group(2)}'


def type_name_of(msg) -> str:
    """The ``pkg/msg/Type`` name of an rclpy message instance or class.

    Parameters
    ----------
    msg : rclpy message instance or class
    """
    cls = msg if isinstance(msg, type) else type(msg)
    parts = cls.__module__.split('.')
    if len(parts) < 2 or parts[1] != 'msg' or not hasattr(cls, 'get_fields_and_field_types'):
        raise MessageDefinitionError(
            f'{cls.__module__}.{cls.__qualname__} is not a ROS 2 message class '
            '(expected one from a <pkg>.msg module)')
    return f'{parts[0]}/msg/{cls.__name__}'


def _prefixes() -> list[Path]:
    """Ament prefixes to search: AMENT_PREFIX_PATH, then this interpreter's prefix.

    The pip-installed ROS wheels put their share/ under the venv prefix and do
    not set AMENT_PREFIX_PATH, so the venv prefix is always searched too.
    """
    out: list[Path] = []
    for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if p:
            out.append(Path(p))
    for p in (sys.prefix, sys.base_prefix):
        if Path(p) not in out:
            out.append(Path(p))
    return out


@functools.lru_cache(maxsize=None)
def share_directory(package: str) -> Path:
    """The ``share/<package>`` directory of an installed ROS 2 package.

    Parameters
    ----------
    package : str
        ROS 2 package name, e.g. ``sensor_msgs``.

    Uses ament_index_python where the ament index is set up, otherwise the
    prefixes of :func:`_prefixes`.

    Raises
    ------
    MessageDefinitionError
        If no prefix holds the package.
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError, ValueError):
        pass
    for prefix in _prefixes():
        d = prefix / 'share' / package
        if d.is_dir():
            return d
    raise MessageDefinitionError(
        f"ROS 2 package {package!r} not found in any ament prefix "
        f"({', '.join(str(p) for p in _prefixes())})")


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    """The text of a type's ``.msg`` file, verbatim (comments kept, as rosbag2 stores it).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` or ``pkg/Type``.
    """
    pkg, _, name = normalize_type(type_name).split('/')
    path = share_directory(pkg) / 'msg' / f'{name}.msg'
    try:
        return path.read_text(encoding='utf-8')
    except OSError as exc:
        raise MessageDefinitionError(f'no .msg definition for {type_name}: {path} ({exc.strerror})') \
            from None


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _FIELD_TYPE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.add(t if '/' in t else f'{package}/{t}')
    # std::set<std::string> order, which is what rosbag2 iterates
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def full_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of a type, as rosbag2 writes it in a schema.

    The root definition first, then every dependency once, depth first, each
    preceded by a newline, 80 ``=`` and ``MSG: <name>`` where the name is as
    the referring field spells it (e.g. ``std_msgs/Header``).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` or ``pkg/Type``.
    """
    root = normalize_type(type_name)
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise MessageDefinitionError(f'definition of {root} nests too deeply')
        text = msg_text(name)
        pkg = normalize_type(name).split('/')[0]
        out = text
        for dep in _dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out += f'\n{SEPARATOR}\nMSG: {dep}\n' + append(dep, depth - 1)
        return out

    return append(root, 50)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of a type from its installed ``.json``, or '' where there is none.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` or ``pkg/Type``.
    """
    full = normalize_type(type_name)
    pkg, _, name = full.split('/')
    try:
        data = json.loads((share_directory(pkg) / 'msg' / f'{name}.json').read_text(encoding='utf-8'))
    except (OSError, ValueError, MessageDefinitionError):
        return ''
    for entry in data.get('type_hashes', ()):
        if entry.get('type_name') == full:
            return str(entry.get('hash_string', ''))
    return ''


@functools.lru_cache(maxsize=None)
def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Type`` (imports ``pkg.msg``).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` or ``pkg/Type``.

    Raises
    ------
    MessageDefinitionError
        If the package's Python message module is not installed.
    """
    pkg, _, name = normalize_type(type_name).split('/')
    try:
        module = importlib.import_module(f'{pkg}.msg')
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise MessageDefinitionError(
            f'message type {type_name} is not installed (no Python class {pkg}.msg.{name})') from None
