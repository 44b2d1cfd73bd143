"""The simulator as a lifecycle (managed) node (executable ``simulator_managed``).

The same node as ``simulator`` (truck_drivetrain.nodes.simulator: name
``truck_drivetrain_sim``, parameters, topics, services, recording), driven
by the ROS 2 lifecycle (rclpy.lifecycle) instead of starting at once:

============  =================================================================
transition    what the simulator does
============  =================================================================
configure     reads the parameters, builds the model, creates the publishers,
              subscriptions and services, opens the recording (``record_path``)
activate      runs the loop (the first time: starts it, from t = 0; later:
              resumes where it stopped, as ``~/pause false``)
deactivate    pauses the loop (no step, nothing published or recorded)
cleanup       stops the loop, closes the recording (footer written), destroys
              the publishers, subscriptions and services: back to unconfigured
shutdown      as cleanup, then the process exits (code 0)
============  =================================================================

Parameters can be changed while unconfigured (``ros2 param set``, except the
read-only ones); configure reads them. A record_path that names a file makes
a second configure (after cleanup) fail, because a recording is never
overwritten: give a directory to get a new timestamped file each time.

Driven with the lifecycle_msgs services ``~/change_state`` and ``~/get_state``
(``ros2 lifecycle set /truck_drivetrain_sim configure``, or a launch file's
lifecycle events). SIGINT/SIGTERM in any state close the recording and exit.
"""
from __future__ import annotations

import os
import sys
import threading
import time

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from ._main import run_node

from ._main import BAD_NODE_INPUT
from .. import transport as tp
from ..realtime import normal_priority, try_realtime_priority
from .simulator import NODE_NAME, SimulatorNode, _help_text

__all__ = ['ManagedSimulatorNode', 'main']

_PAUSE_TIMEOUT_S = 2.0   # how long deactivate waits for the loop to finish its tick


class ManagedSimulatorNode(SimulatorNode, LifecycleNode):
    """:class:`~truck_drivetrain.nodes.simulator.SimulatorNode` as a lifecycle node.

    Built at ``configure`` (not in ``__init__``); see the module docstring
    for what each transition does.

    Attributes
    ----------
    exit_requested : threading.Event
        Set by the shutdown transition (and by SIGINT/SIGTERM in :func:`main`).
    """

    _BUILD_AT_INIT = False

    def __init__(self, **kwargs):
        self.exit_requested = threading.Event()
        self.exit_code = 0
        self._loop_started = False
        super().__init__(**kwargs)

    # -- transitions ------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._build()
        except BAD_NODE_INPUT + (ValueError,) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            self._discard()
            return TransitionCallbackReturn.FAILURE
        self._loop_started = False
        if self._rt_priority > 2:
            # Transitions run in the executor's thread: in realtime mode it takes the
            # priority the plain node gives its executor (below loop and commands).
            try_realtime_priority(self._rt_priority - 2)
        run = self.config.run
        self.get_logger().info(
            f'configured: {run.model} model, {run.integrator} at {run.step * 1e3:g} ms, publishing at '
            f'{run.rate:g} Hz, clock_mode {self.mode}'
            + (f', recording to {self.record_path}' if self.record_path else ''))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._loop_started:
            self._loop_started = True
            self.start()   # start_paused still holds this first start
        else:
            self._request(tp.Pause(False))
        self.get_logger().info('active: the loop runs')
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._request(tp.Pause(True))
        # The pause is applied between ticks: return once it is, so that nothing is
        # published or recorded after "inactive" is reported.
        deadline = time.monotonic() + _PAUSE_TIMEOUT_S
        while not self._paused and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.001)
        if not self._paused and self._thread.is_alive():
            self.get_logger().error(f'deactivate: the loop did not pause within {_PAUSE_TIMEOUT_S:g} s')
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f'inactive: paused at t = {self.stepper.stamp_ns / 1e9:.3f} s')
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._discard()
        normal_priority()   # nothing real-time left to serve
        self.get_logger().info('cleaned up: unconfigured')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._discard()
        self.get_logger().info('shut down: finalized')
        self.exit_requested.set()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f'error in a transition from {state.label}: cleaning up')
        self._discard()
        return TransitionCallbackReturn.SUCCESS

    def _loop(self) -> None:
        super()._loop()
        # Ended by itself (duration, an error) or by cleanup/shutdown: the state stays
        # where it is; cleanup closes the recording.
        self.get_logger().info(f'loop stopped at t = {self.stepper.stamp_ns / 1e9:.3f} s: {self.stop_reason}')

    def _discard(self) -> None:
        """Stop the loop, close the recording, destroy what configure made (if anything)."""
        if self.stepper is None and not self._entities:
            return
        if self.stepper is not None:
            self.close()
        self._teardown()


def main(argv=None) -> int:
    """Run the managed simulator until the shutdown transition or SIGINT/SIGTERM; the exit code.

    0 on a clean exit, 2 for parameters it cannot declare, 1 if the
    recording could not be closed.
    """
    sys.setswitchinterval(1e-4)   # a waiting loop thread gets the GIL within 0.1 ms
    return run_node(ManagedSimulatorNode, argv, NODE_NAME,
                    help_text=lambda: __doc__.strip() + '\n\n' + _help_text().replace(
                        'usage: simulator', 'usage: simulator_managed'),
                    work=_wait_for_exit, spin_in_thread=True, on_signal=_on_signal,
                    close=lambda node: node._discard())   # the recording is closed in any state


def _on_signal(node, signum) -> None:
    if node.exit_requested.is_set():
        os._exit(130)   # a second signal while closing: give up at once
    node.exit_requested.set()


def _wait_for_exit(node, executor):
    node.get_logger().info(f'unconfigured; waiting for lifecycle transitions on '
                           f'{node.get_fully_qualified_name()}/change_state')
    while not node.exit_requested.wait(0.1):
        pass
    return node.exit_code


if __name__ == '__main__':
    sys.exit(main())
