"""The package's exception base class, and the error for bad command-line input.

Every error the package raises on bad input (a parameter, a file, a
profile, a setting, a command-line option) derives from
:class:`TruckDrivetrainError`, so that one ``except TruckDrivetrainError``
catches them all. The ``truck-drivetrain`` command turns it into exit code
2 with a one-line reason on stderr; anything else is a bug (exit 1, with a
traceback). Each subclass also keeps the built-in base it had before
(``ValueError`` for most), so ``except ValueError`` still works.

Nothing here imports anything: setup-time and node code can use it cheaply.
"""
from __future__ import annotations

__all__ = ['TruckDrivetrainError', 'InputError', 'BAD_INPUT']


class TruckDrivetrainError(Exception):
    """Bad input to the package: every error it raises for a bad input derives from this.

    The message is the reason, its first line a complete sentence naming the
    thing, the value and what was expected; the CLI prints that line and
    exits with code 2.
    """


class InputError(TruckDrivetrainError, ValueError):
    """A command-line option or argument that cannot be used; the message says why."""


#: What every entry point (the CLI's commands, every node's start) takes as bad input: the
#: package's own errors and a file that cannot be opened, read or written. One line, exit 2.
BAD_INPUT = (TruckDrivetrainError, OSError)
