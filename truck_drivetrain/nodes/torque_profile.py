"""The ROS 2 node ``torque_profile`` (executable ``torque_profile``): a torque manoeuvre publisher.

Publishes a named manoeuvre (truck_drivetrain.manoeuvres) as
std_msgs/Float64 on ``engine/torque`` (N·m) or, with ``output:=throttle``,
on ``engine/throttle`` (0..1, the simulator's mapping
M_e = M_emin + throttle·(M_emax − M_emin) inverted). Remap the topic to
feed a controller instead: ``-r engine/torque:=driver/torque``.

Time: the manoeuvre's time τ starts at the first message, τ = now − t_start
on the node's clock, the wall clock or, with ``use_sim_time:=true``, the
simulator's /clock. The first message goes out at once (τ = 0), then one
every 1/rate s of that clock, so in a lockstep simulation, which advances
one publish period per command, the profile and the simulator step
together (give both the same rate); the simulator holds each value for one
publish period, so the offline twin of such a run is ``simulate`` on
``manoeuvre.held(rate)`` (test/test_run_lockstep.py). Before starting, the node waits
``start_delay`` s of wall time (for a recorder to come up) and, with
``wait_for_subscriber``, until its publisher is matched with a
subscription (DDS has paired the two ends, so the first value reaches it);
with ``use_sim_time``, also until its clock has been set from a /clock
message, so τ starts at the simulator's time, not at the 0 of a clock that
has heard nothing yet (a lockstep simulator says its time again every 0.1 s
while it waits for a command). It waits for these events as long as it
takes, saying once what it waits for. The
publisher is transient local with depth 1, so a subscriber that joins later
still receives the value in force (and no backlog).

It ends by itself (exit 0) after ``duration`` s of manoeuvre time (0: it
holds the last value, or loops with ``loop:=true``, until stopped).
Bad input (an unknown manoeuvre, a chirp or random band at or above the
publish rate's Nyquist frequency, a CSV whose time decreases, a throttle
manoeuvre outside [M_emin, M_emax]): one line on stderr, exit code 2.
"""
from __future__ import annotations

import sys
import threading
import time

import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from ..manoeuvres import DEFAULTS, MANOEUVRES, ManoeuvreError, build
from ._main import run_node
from ._node_params import NodeInputError, coerce_integers, declare

__all__ = ['NODE_NAME', 'TorqueProfileNode', 'main']

NODE_NAME = 'torque_profile'


class TorqueProfileNode(Node):
    """Publishes one manoeuvre (see the module docstring); parameters are read at start."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.finished = threading.Event()
        self.exit_code = 0
        d = lambda *a, **k: declare(self, *a, **k)  # noqa: E731
        name = d('manoeuvre', 'paper', 'the manoeuvre to publish', choices=None, read_only=True)
        if name not in MANOEUVRES:
            raise NodeInputError(f"parameter 'manoeuvre' = '{name}': unknown manoeuvre; expected one "
                                 f"of {', '.join(MANOEUVRES)}")
        self.output = d('output', 'torque', "'torque': engine/torque in N·m; 'throttle': "
                        'engine/throttle in 0..1', choices=('torque', 'throttle'), read_only=True)
        self.rate = d('rate', 100.0, 'publish rate (lockstep: the simulator publish_rate)', 'Hz',
                      low=1e-3, high=1e5, read_only=True)
        self.start_delay = d('start_delay', 0.0, 'wall time to wait before the first message', 's',
                             low=0.0, read_only=True)
        self.wait_for_subscriber = d('wait_for_subscriber', True,
                                     'wait for a subscriber before the first message', read_only=True)
        self.loop = d('loop', False, 'repeat the manoeuvre with its own length as period',
                      read_only=True)
        self.duration = d('duration', 0.0, 'manoeuvre time after which the node exits; 0: never',
                          's', low=0.0, read_only=True)
        M_emin = d('M_emin', 150.0, 'throttle 0 (simulator M_emin)', 'N·m', read_only=True)
        M_emax = d('M_emax', 825.0, 'throttle 1 (simulator M_emax)', 'N·m', read_only=True)
        settings = {}
        for key, (default, unit, text) in DEFAULTS.items():
            settings[key] = d(key, default, text, '' if unit == '-' else unit, read_only=True,
                              low=0 if key == 'seed' else None)
        try:
            m = build(name, **settings)
            m.check_rate(self.rate)
            if self.loop:
                m = m.looped()
        except ManoeuvreError as exc:
            raise NodeInputError(str(exc)) from None
        self.manoeuvre = m
        if self.output == 'throttle':
            if not M_emax > M_emin:
                raise NodeInputError(f'M_emin = {M_emin} N·m, M_emax = {M_emax} N·m; expected '
                                     'M_emin < M_emax for a throttle output')
            span = max(m.end_time, 1.0 / self.rate)
            probe = m(np.arange(0.0, span + 1.0 / self.rate, 1.0 / self.rate))
            lo, hi = float(np.min(probe)), float(np.max(probe))
            if lo < M_emin - 1e-9 or hi > M_emax + 1e-9:
                raise NodeInputError(
                    f'{name}: torque from {lo:g} to {hi:g} N·m is outside the throttle range '
                    f'[M_emin, M_emax] = [{M_emin:g}, {M_emax:g}] N·m; expected levels inside it')
            self._scale = (M_emin, M_emax - M_emin)
        self.topic = 'engine/torque' if self.output == 'torque' else 'engine/throttle'
        # Transient local, depth 1: a subscriber that joins late (a controller that starts
        # after the first message) still gets the value in force, never a backlog.
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub = self.create_publisher(Float64, self.topic, qos)
        self.add_pre_set_parameters_callback(lambda ps: coerce_integers(self, ps))
        self._msg = Float64()
        self._t_start = None
        self._timer = None
        self.count = 0
        self._wall_ready = time.monotonic() + self.start_delay
        self._waiting_logged = False
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self._clock_logged = False
        self._clock_set = threading.Event()
        if self.sim_time:
            self._watch_clock()
        # Polls until the start conditions hold (wall clock, whatever use_sim_time says).
        self._starter = self.create_timer(0.02, self._try_start, clock=self._wall_clock())
        self.get_logger().info(
            f"{name} on {self.pub.topic_name} at {self.rate:g} Hz"
            + (f' after {self.start_delay:g} s' if self.start_delay else '')
            + (', looped' if self.loop else '')
            + (f', for {self.duration:g} s' if self.duration else ''))

    def _watch_clock(self) -> None:
        """Note the first /clock message that sets this node's clock (use_sim_time).

        rclpy's TimeSource sets the clock from its own /clock subscription;
        its callback is wrapped, so the event is exactly "the clock has the
        simulator's time", not a second reader's that DDS matches separately.
        """
        from rosgraph_msgs.msg import Clock
        subs = [s for s in self.subscriptions if s.msg_type is Clock]
        if len(subs) != 1:
            raise RuntimeError(f'use_sim_time: expected the one /clock subscription rclpy makes, '
                               f'found {len(subs)}')
        set_clock = subs[0].callback

        def on_clock(msg):
            set_clock(msg)
            self._clock_set.set()
        subs[0].callback = on_clock

    def _wall_clock(self):
        from rclpy.clock import Clock, ClockType
        return Clock(clock_type=ClockType.STEADY_TIME)

    def value(self, tau: float) -> float:
        """The published value at manoeuvre time tau (s): N·m, or throttle 0..1."""
        M = float(self.manoeuvre(tau))
        if self.output == 'throttle':
            return min(max((M - self._scale[0]) / self._scale[1], 0.0), 1.0)
        return M

    def _try_start(self):
        if time.monotonic() < self._wall_ready:
            return
        if self.wait_for_subscriber and self.pub.get_subscription_count() == 0:
            if not self._waiting_logged:
                self.get_logger().info(f'waiting for a subscriber on {self.pub.topic_name}')
                self._waiting_logged = True
            return
        if self.sim_time and not self._clock_set.is_set():
            # Until a /clock message has set the clock it reads 0, which is not the
            # simulator's time unless it happens to stand there.
            if not self._clock_logged:
                self.get_logger().info('use_sim_time: waiting for the time on /clock')
                self._clock_logged = True
            return
        self._starter.cancel()
        self.destroy_timer(self._starter)
        self._t_start = self.get_clock().now().nanoseconds
        if self.sim_time:
            self.get_logger().info(f'first message at t = {self._t_start / 1e9:.6f} s (/clock)')
        self._publish(0.0)
        self._timer = self.create_timer(1.0 / self.rate, self._on_timer)

    def _on_timer(self):
        # A division (correctly rounded) keeps τ on the grid: 5 s is 5.0, not 4.999999999.
        tau = (self.get_clock().now().nanoseconds - self._t_start) / 1e9
        if tau < 0:  # the clock was reset (a simulation restarted): start over
            self._t_start = self.get_clock().now().nanoseconds
            tau = 0.0
        self._publish(tau)

    def _publish(self, tau: float):
        if self.duration and tau > self.duration + 0.5 / self.rate:
            self.get_logger().info(f'{self.count} messages over {self.duration:g} s: done')
            if self._timer is not None:
                self._timer.cancel()
            self.finished.set()
            return
        self._msg.data = self.value(tau)
        self.pub.publish(self._msg)
        self.count += 1


def main(argv=None) -> int:
    """Run the node; 0 when done or stopped, 2 with one line on stderr for bad parameters."""
    return run_node(TorqueProfileNode, argv, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
