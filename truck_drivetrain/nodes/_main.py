"""The one ``main()`` of every node: help, init, build, spin, shut down, exit code.

Every executable's ``main(argv)`` is a call to :func:`run_node`; what a
node does differently (its own signal handling, work on the main thread
while an executor thread serves its services, what it closes) it says
through small hooks, so the start-up and shut-down sequence is written once:

1. ``-h``/``--help`` before ``--ros-args`` prints the node's documentation, exit 0.
2. ``rclpy.init``; the node is built; bad input (a package error, a
   parameter rclpy refuses, a file it cannot open) prints
   ``prog: error: <first line of the reason>`` on stderr, exit 2.
3. The executor spins here, or in a thread while ``work`` runs here.
4. SIGINT and SIGTERM are handled here, in Python, on the main thread: they
   set the node's ``finished`` event (or the node's own ``on_signal``), and a
   node without one gets a KeyboardInterrupt. rclpy's own handlers are never
   installed: they shut the context down from a thread of their own while the
   main thread may be destroying the node (a comfort_controller stopped in
   CI died of SIGSEGV that way). KeyboardInterrupt / ExternalShutdownException
   end it cleanly.
5. Always: ``close`` (the node's files), the signal handlers given back, the
   executor shut down, the node destroyed, the context shut down.

The exit code is what ``work`` returned, otherwise the node's ``exit_code``
attribute once it is closed (a failed close can still make it 1), else 0.
"""
from __future__ import annotations

import signal
import sys
import threading
from typing import Callable

import rclpy
import rclpy.exceptions
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from rclpy.qos_overriding_options import InvalidQosOverridesError

from ..errors import BAD_INPUT

__all__ = ['run_node', 'BAD_NODE_INPUT']

#: What a node reports as bad input (one line, exit 2) when it cannot be built.
#: errors.BAD_INPUT, plus rclpy's refusals of a parameter override and of a QoS override
BAD_NODE_INPUT = BAD_INPUT + (rclpy.exceptions.ParameterException, InvalidQosOverridesError)


def _help_requested(argv) -> bool:
    user_args = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    return any(a in ('-h', '--help') for a in user_args)


def _reason(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _wait_until_finished(node, executor, spinning_here: bool) -> None:
    """The default work: until the node sets ``finished`` (if it has one) or the context ends."""
    finished = getattr(node, 'finished', None)
    while rclpy.ok() and not (finished is not None and finished.is_set()):
        if spinning_here:
            executor.spin_once(timeout_sec=0.1)
        elif finished is not None:
            finished.wait(0.1)
        else:
            threading.Event().wait(0.1)


def _default_on_signal(node, signum) -> None:
    finished = getattr(node, 'finished', None)
    if finished is not None:
        finished.set()
    elif not getattr(node, '_interrupted', False):
        node._interrupted = True   # once: a second signal must not break the shutdown under way
        raise KeyboardInterrupt


def _spin(executor, thread_start, node) -> None:
    if thread_start is not None:
        thread_start(node)
    try:
        executor.spin()
    except (ExternalShutdownException, ShutdownException):
        pass


def run_node(factory: Callable, argv=None, prog: str = '', *,
             help_text: Callable[[], str] | None = None,
             bad_input: tuple = BAD_NODE_INPUT,
             work: Callable | None = None,
             spin_in_thread: bool = False,
             thread_start: Callable | None = None,
             on_signal: Callable | None = None,
             close: Callable | None = None) -> int:
    """Run one node from its command line to its exit code.

    Parameters
    ----------
    factory : callable
        Builds the node (after ``rclpy.init``); an exception in ``bad_input`` is bad input.
    argv : list of str, optional
        The command line, program name first; default ``sys.argv``.
    prog : str
        The name in ``prog: error: ...`` lines.
    help_text : callable, optional
        Returns the ``--help`` text; default the docstring of the factory's module.
    bad_input : tuple of exception types
        What building the node may raise for bad input (exit 2, one line).
    work : callable, optional
        ``work(node, executor)`` runs on the main thread once the node is built
        and returns the exit code, or None for the node's ``exit_code``.
        Default: spin until the node's ``finished`` event is set or the context ends.
    spin_in_thread : bool
        Spin the executor in a daemon thread ('ros-executor'), so that
        services and timers are served while ``work`` runs here.
    thread_start : callable, optional
        ``thread_start(node)`` runs first in that thread (e.g. to raise its priority).
    on_signal : callable, optional
        ``on_signal(node, signum)`` handles SIGINT and SIGTERM, for a node that
        must first stop its own loop and close its files; the node then ends
        by setting ``finished``. Default: set the node's ``finished`` event,
        or raise KeyboardInterrupt once if it has none.
    close : callable, optional
        ``close(node)`` on the way out, before the executor stops; default
        the node's ``close()`` method if it has one.

    Returns
    -------
    int
        0 on a clean stop, 2 for bad input, else what ``work`` or the node says.
    """
    argv = list(sys.argv if argv is None else argv)
    if _help_requested(argv):
        if help_text is not None:
            print(help_text())
        else:
            module = sys.modules.get(getattr(factory, '__module__', ''), None)
            print(((module.__doc__ if module else None) or prog).strip())
        return 0
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    on_signal = on_signal or _default_on_signal
    node = executor = spinner = None
    old_handlers = {}
    code = None
    try:
        try:
            node = factory()
        except bad_input as exc:
            print(f'{prog}: error: {_reason(exc)}', file=sys.stderr)
            return 2
        old_handlers = {s: signal.signal(s, lambda signum, frame: on_signal(node, signum))
                        for s in (signal.SIGINT, signal.SIGTERM)}
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        if spin_in_thread:
            spinner = threading.Thread(target=_spin, args=(executor, thread_start, node),
                                       name='ros-executor', daemon=True)
            spinner.start()
        if work is None:
            _wait_until_finished(node, executor, spinning_here=not spin_in_thread)
        else:
            code = work(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if close is not None:
                close(node)
            elif callable(getattr(node, 'close', None)):
                node.close()
        for s, h in old_handlers.items():
            signal.signal(s, h)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if spinner is not None:
            # rclpy's Executor.shutdown does not wait for the callback under way (its check
            # is inverted); the spinning thread ends after it: e.g. after sending the answer
            # of the shutdown transition that ended this node (destroyed first, it was lost)
            spinner.join(5.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    if code is None:
        code = getattr(node, 'exit_code', 0)
    return int(code or 0)
