"""`truck-drivetrain run NAME [--ros-args ...]`: start one of the package's ROS 2 executables.

The same executables `ros2 run truck_drivetrain NAME` starts after a colcon
build; here for a pip install, where there is no `ros2` CLI.
"""
from __future__ import annotations

import importlib
import sys

EXECUTABLES = ('simulator', 'simulator_managed', 'analyser', 'bag_player', 'torque_profile',
               'comfort_controller', 'comfort_monitor')


def register(sub):
    p = sub.add_parser('run', help='start a ROS 2 executable of this package (simulator, ...)',
                       description='Start a ROS 2 executable: truck-drivetrain run NAME [--ros-args ...]')
    p.add_argument('name', choices=EXECUTABLES)
    p.add_argument('args', nargs='*', help='passed to the node (e.g. --ros-args -p step:=0.001)')
    p.set_defaults(func=lambda a: run_executable([a.name, *a.args]))


def run_executable(argv) -> int:
    if not argv or argv[0] in ('-h', '--help'):
        print('usage: truck-drivetrain run NAME [--ros-args ...]\n'
              f'executables: {", ".join(EXECUTABLES)}')
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in EXECUTABLES:
        print(f"truck-drivetrain run: error: unknown executable '{name}'; "
              f"expected one of {', '.join(EXECUTABLES)}", file=sys.stderr)
        return 2
    try:
        mod = importlib.import_module(f'truck_drivetrain.nodes.{name}')
    except ModuleNotFoundError as exc:
        if exc.name == f'truck_drivetrain.nodes.{name}':
            print(f"truck-drivetrain run: error: executable '{name}' is not built yet", file=sys.stderr)
            return 2
        raise
    return int(mod.main([f'truck-drivetrain-{name}', *rest]) or 0)
