"""`truck-drivetrain`: one entry point, one subcommand per job.

Each subcommand lives in ``truck_drivetrain/commands/<name>.py`` with
``register(subparsers)`` (adds its parser, sets ``func``) so that a command's
imports (matplotlib, dask, rclpy) load only when it runs.

Exit codes: 0 success; 2 bad input (a one-line reason on stderr, no
traceback); 1 an unexpected failure (traceback, a bug to report);
130 interrupted.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import errors
from .errors import InputError, TruckDrivetrainError

__all__ = ['main', 'InputError', 'TruckDrivetrainError', 'COMMANDS', 'BAD_INPUT']

#: subcommand -> module under truck_drivetrain.commands
COMMANDS = {
    'simulate': 'simulate',
    'modes': 'modes',
    'paper': 'paper',
    'analyse': 'analyse',
    'sensitivity': 'sensitivity',
    'sweep': 'sweep',
    'comfort': 'comfort',
    'run': 'run',
    'hil': 'hil',
    'drive': 'drive',
    'fmu': 'fmu',
}


#: What the CLI reports as bad input (exit 2, one line): the package's own errors, and the
#: operating system's answer to a path the user gave that cannot be read or written.
BAD_INPUT = errors.BAD_INPUT


def _reason(exc: BaseException) -> str:
    """The first line of an error's message (its class name if it has none), with the file name."""
    text = str(exc).strip()
    msg = text.splitlines()[0] if text else type(exc).__name__
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
        msg = f'{msg}: {exc.filename}'
    return msg


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='truck-drivetrain',
        description='Truck drivetrain torsional vibrations: simulate, record, analyse.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(f'truck_drivetrain.commands.{module}')
        except ModuleNotFoundError as exc:
            if exc.name == f'truck_drivetrain.commands.{module}':
                continue  # not built yet
            raise
        mod.register(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv else ''
    try:
        # `run NAME --ros-args ...` hands everything after NAME to the node untouched.
        if command == 'run':
            from .commands.run import run_executable
            return run_executable(argv[1:])
        args = build_parser().parse_args(argv)
        command = args.command
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f'truck-drivetrain {command}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout closed early (`... | head`): not an error of ours; silence the final flush too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except BAD_INPUT as exc:
        if os.environ.get('TRUCK_DRIVETRAIN_DEBUG'):
            raise
        print(f'truck-drivetrain {command}: error: {_reason(exc)}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
