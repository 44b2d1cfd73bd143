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

__all__ = ['main', 'InputError', 'COMMANDS']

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
    'fmu': 'fmu',
}


class InputError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def _bad_input_types():
    from .params import ParameterError
    types = [InputError, ParameterError, FileNotFoundError, IsADirectoryError, PermissionError]
    try:
        from .integrators import UnstableStepError
        types.append(UnstableStepError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from .recording import BagError, RecordingError
        types.extend([BagError, RecordingError])
    except ImportError:
        pass
    try:
        from .profiles import ProfileError
        types.append(ProfileError)
    except ImportError:
        pass
    return tuple(types)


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
    # `run NAME --ros-args ...` hands everything after NAME to the node untouched.
    if argv[:1] == ['run']:
        from .commands.run import run_executable
        return run_executable(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f'truck-drivetrain {args.command}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout closed early (`... | head`): not an error of ours; silence the final flush too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except _bad_input_types() as exc:
        if os.environ.get('TRUCK_DRIVETRAIN_DEBUG'):
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
            msg = f'{msg}: {exc.filename}'
        print(f'truck-drivetrain {args.command}: error: {msg}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
