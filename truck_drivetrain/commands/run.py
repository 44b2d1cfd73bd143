"""`truck-drivetrain run NAME [--ros-args ...]`: start one of the package's ROS 2 executables.

The same executables `ros2 run truck_drivetrain NAME` starts after a colcon
build; here for a pip install, where there is no `ros2` CLI.
"""
from __future__ import annotations

import importlib

from ..errors import InputError
from ..nodes.registry import EXECUTABLES


def register(sub):
    p = sub.add_parser('run', help='start a ROS 2 executable of this package (simulator, ...)',
                       description='Start a ROS 2 executable: truck-drivetrain run NAME [--ros-args ...]')
    p.add_argument('name', choices=list(EXECUTABLES))
    p.add_argument('args', nargs='*', help='passed to the node (e.g. --ros-args -p step:=0.001)')
    p.set_defaults(func=lambda a: run_executable([a.name, *a.args]))


def run_executable(argv) -> int:
    if not argv or argv[0] in ('-h', '--help'):
        print('usage: truck-drivetrain run NAME [--ros-args ...]\n'
              f'executables: {", ".join(EXECUTABLES)}')
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in EXECUTABLES:
        raise InputError(f"unknown executable '{name}'; expected one of {', '.join(EXECUTABLES)}")
    module, _, function = EXECUTABLES[name].partition(':')
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            raise InputError(f"executable '{name}' is not built yet") from None
        raise
    return int(getattr(mod, function)([f'truck-drivetrain-{name}', *rest]) or 0)
