"""The ROS 2 node ``truck_drivetrain_bag_player`` (executable ``bag_player``): replay a recording.

Publishes chosen topics of an MCAP bag into the live graph at the pace they
were recorded (log times), ``rate`` times faster, once or in a ``loop``, so
that a recorded drive can be re-run against a simulator with other
parameters. By default it replays the commands, ``/engine/torque`` and
``/engine/throttle``.

Time. Message k is published when the node's clock reaches
``T0 + (L_k - L_0) / rate``, L being the recorded log times and T0 the start of
playback. With ``use_sim_time`` the node's clock is /clock: playback waits
for the first /clock message, then publishes each message once /clock has
passed its time (a paused clock pauses the replay). A loop continues with the
recording's median interval between its last and its first message.

Topics are published under their recorded names made relative (leading '/'
dropped), so a namespace (``-r __ns:=/truck2``) or a remap moves them.
Publishers are reliable, keep-last 100 (what the simulator's command
subscriptions take); when playback falls behind (a /clock jump, a high
rate) it publishes at most 50 messages before waiting for the subscribers to
acknowledge them, so no message is overwritten unsent. With ``wait_for_subscribers`` playback starts once every
played topic has a subscriber (or after ``subscriber_timeout`` s, with a
warning), so the first commands are not lost to discovery; ``start_delay``
waits a further fixed time. At the end the node waits until subscribers have
acknowledged everything (at most 5 s) and exits 0; SIGINT or SIGTERM ends the
playback at once (a standing /clock too) and exits 0. A bad parameter or bag
is one logged line and exit code 2.

With ``foxglove_port`` > 0 the played topics are also served on a Foxglove
WebSocket server (truck_drivetrain.nodes.foxglove_live, as the simulator's
``foxglove_port``): replay ``topics:=[/vehicle/acceleration, ...]`` and the
layout made for the live simulator shows the recording.

Parameters: ``bag_path``, ``topics``, ``rate``, ``loop``, ``start_delay``,
``wait_for_subscribers``, ``subscriber_timeout``, ``foxglove_port``,
``foxglove_host`` (and ``use_sim_time``).
"""
from __future__ import annotations

import heapq
import sys
import threading
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rclpy.time import Time

from ..errors import TruckDrivetrainError
from ._main import run_node

__all__ = ['NODE_NAME', 'DEFAULT_TOPICS', 'PLAYER_QOS', 'BagPlayerNode', 'PlaybackError', 'main']

NODE_NAME = 'truck_drivetrain_bag_player'
DEFAULT_TOPICS = ['/engine/torque', '/engine/throttle']
PLAYER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


#: Messages published back to back (behind schedule) before waiting for acknowledgements: half
#: the writer's history, so nothing unacknowledged is ever overwritten.
_BURST = PLAYER_QOS.depth // 2


class PlaybackError(TruckDrivetrainError, ValueError):
    """A bag or parameters the player cannot use; the message says why."""


def _descriptor(name, ptype, text, fp_range=None) -> ParameterDescriptor:
    d = ParameterDescriptor(name=name, type=ptype, description=text, read_only=True)
    if fp_range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=fp_range[0], to_value=fp_range[1], step=0.0)]
    return d


class BagPlayerNode(Node):
    """Opens the bag, creates one publisher per played topic, and replays them on :meth:`play`."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        P = ParameterType
        self.declare_parameter('bag_path', '', _descriptor('bag_path', P.PARAMETER_STRING,
                                                           'the MCAP recording to replay'))
        self.declare_parameter('topics', list(DEFAULT_TOPICS), _descriptor(
            'topics', P.PARAMETER_STRING_ARRAY, 'recorded topics to replay (absolute names as in the bag)'))
        self.declare_parameter('rate', 1.0, _descriptor('rate', P.PARAMETER_DOUBLE,
                                                        'playback speed factor (2.0: twice as fast)',
                                                        (1e-3, 1e6)))
        self.declare_parameter('loop', False, _descriptor('loop', P.PARAMETER_BOOL,
                                                          'start over at the end, until stopped'))
        self.declare_parameter('start_delay', 0.0, _descriptor(
            'start_delay', P.PARAMETER_DOUBLE, 's (node clock) to wait before the first message', (0.0, 1e6)))
        self.declare_parameter('wait_for_subscribers', True, _descriptor(
            'wait_for_subscribers', P.PARAMETER_BOOL, 'start once every played topic has a subscriber'))
        self.declare_parameter('subscriber_timeout', 10.0, _descriptor(
            'subscriber_timeout', P.PARAMETER_DOUBLE,
            's to wait for subscribers before starting anyway (0: wait as long as it takes)', (0.0, 1e6)))
        self.declare_parameter('foxglove_port', 0, ParameterDescriptor(
            name='foxglove_port', type=P.PARAMETER_INTEGER, read_only=True,
            description='> 0: also serve the replayed topics on a Foxglove WebSocket server at this '
                        'port (ros2msg schemas, cdr), as the simulator does live',
            integer_range=[IntegerRange(from_value=0, to_value=65535, step=1)]))
        self.declare_parameter('foxglove_host', '127.0.0.1', _descriptor(
            'foxglove_host', P.PARAMETER_STRING, 'address the Foxglove server listens on'))
        self.live = None
        self.rate = float(self.get_parameter('rate').value)
        self.loop = bool(self.get_parameter('loop').value)
        self.published = 0
        self.stop = threading.Event()   #: ends the playback (set on SIGINT/SIGTERM)
        self._open()

    # -- set-up ---------------------------------------------------------------------------------
    def _open(self):
        from ..recording import BagError, BagReader
        from ..msgdefs import MessageDefinitionError, message_class

        bag = str(self.get_parameter('bag_path').value)
        if not bag:
            raise PlaybackError('parameter bag_path is empty; expected the MCAP file to replay')
        try:
            self.reader = BagReader(bag)
        except (BagError, OSError) as exc:
            raise PlaybackError(str(exc)) from None
        if self.reader.loss:
            self.get_logger().warning(self.reader.loss)
        wanted = ['/' + t.lstrip('/') for t in self.get_parameter('topics').value]
        if not wanted:
            raise PlaybackError('parameter topics is empty; expected at least one topic to replay')
        present = [t for t in wanted if t in self.reader.topics and self.reader.topics[t].count > 0]
        if not present:
            listing = ', '.join(f'{t.name} ({t.type}, {t.count})' for t in self.reader.topics.values())
            raise PlaybackError(f"none of the topics {', '.join(wanted)} has messages in {bag}; "
                                f'topics: {listing or "none"}')
        for t in wanted:
            if t not in present:
                self.get_logger().info(f'{t}: not in the bag (or no messages), not replayed')
        self.publishers_by_topic = {}
        for t in present:
            info = self.reader.topics[t]
            try:
                cls = message_class(info.type)
            except MessageDefinitionError as exc:
                raise PlaybackError(f'{t}: type {info.type} is not installed, cannot publish it ({exc})') from None
            self.publishers_by_topic[t] = self.create_publisher(cls, t.lstrip('/'), PLAYER_QOS)
        port = int(self.get_parameter('foxglove_port').value)
        if port > 0:
            from .foxglove_live import LiveServer, LiveServerError
            try:
                self.live = LiveServer(str(self.get_parameter('foxglove_host').value), port,
                                       name=self.get_fully_qualified_name())
            except LiveServerError as exc:
                raise PlaybackError(str(exc)) from None
            # Under the names the publishers really use (a namespace or remap moves them).
            self._live_of = {t: self.live.channel(self.publishers_by_topic[t].topic_name,
                                                  self.reader.topics[t].type) for t in present}
            self.get_logger().info(f'Foxglove WebSocket server at {self.live.url}')
        counts = ', '.join(f'{t} ({self.reader.topics[t].count})' for t in present)
        self.get_logger().info(f'replaying {counts} from {bag} at rate {self.rate:g}'
                               + (', looped' if self.loop else ''))

    def _messages(self):
        """(log time ns, topic, message) of every played topic, merged in log-time order."""
        def stream(i, topic):
            # (time, stream, sequence) orders ties without ever comparing two messages.
            for seq, (lt, _, m) in enumerate(self.reader.messages(topic)):
                yield lt, i, seq, topic, m

        streams = [stream(i, t) for i, t in enumerate(self.publishers_by_topic)]
        for lt, _, _, t, m in heapq.merge(*streams):
            yield lt, t, m

    def _median_interval_ns(self) -> int:
        stamps = [lt for lt, _, _ in self._messages()]
        if len(stamps) < 2:
            return 0
        return int(np.median(np.diff(np.array(stamps, dtype=np.int64))))

    # -- waiting --------------------------------------------------------------------------------
    def _sleep_until(self, target: Time, stop: threading.Event) -> bool:
        """Wait on the node's clock (ROS time, /clock when use_sim_time); False if stopped."""
        clock = self.get_clock()
        while not stop.is_set():
            if clock.now() >= target:
                return True
            self._burst = 0
            if self._sim_time:
                # Woken by each /clock (a jump callback), and every 0.2 s of wall time so that a
                # stop is noticed while /clock stands still: rclpy's Clock.sleep_until on ROS
                # time waits in C until /clock passes the target, deaf to signals meanwhile.
                with self._clock_moved:
                    if clock.now() < target and not stop.is_set():
                        self._clock_moved.wait(0.2)
            else:
                left = (target - clock.now()).nanoseconds / 1e9
                stop.wait(max(0.0, min(left, 0.2)))
        return False

    def _wait_for_subscribers(self, stop: threading.Event) -> None:
        if not self.get_parameter('wait_for_subscribers').value:
            return
        timeout = float(self.get_parameter('subscriber_timeout').value)
        deadline = time.monotonic() + timeout if timeout > 0 else float('inf')
        while not stop.is_set():
            missing = [t for t, p in self.publishers_by_topic.items() if p.get_subscription_count() < 1]
            if not missing:
                return
            if time.monotonic() >= deadline:
                self.get_logger().warning(f'no subscriber on {", ".join(missing)} after {timeout:g} s; '
                                          'replaying anyway')
                return
            stop.wait(0.02)

    # -- playback -------------------------------------------------------------------------------
    def play(self, stop: threading.Event) -> int:
        """Replay (once, or until stopped with ``loop``); returns the number of messages published."""
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        self._wait_for_subscribers(stop)
        if self.live is not None:
            self.live.refresh()   # a Foxglove client subscribed by now gets the first message too
        clock = self.get_clock()
        self._clock_moved = threading.Condition()
        if self._sim_time:
            def moved(_jump):
                with self._clock_moved:
                    self._clock_moved.notify_all()
            self._jump = clock.create_jump_callback(
                JumpThreshold(min_forward=Duration(nanoseconds=1), min_backward=None, on_clock_change=True),
                post_callback=moved)
            self.get_logger().info('use_sim_time: waiting for /clock')
            while not stop.is_set() and clock.now().nanoseconds == 0:
                stop.wait(0.01)
        delay = float(self.get_parameter('start_delay').value)
        if delay > 0 and not self._sleep_until(clock.now() + Duration(seconds=delay), stop):
            return self.published
        gap_ns = self._median_interval_ns() if self.loop else 0
        self._burst = 0
        start = clock.now()
        offset_ns = 0  # bag time already played by earlier loops, ns
        while not stop.is_set():
            first = last = None
            for lt, topic, msg in self._messages():
                if first is None:
                    first = lt
                last = lt
                due = start + Duration(nanoseconds=int((offset_ns + lt - first) / self.rate))
                if not self._sleep_until(due, stop):
                    return self.published
                self.publishers_by_topic[topic].publish(msg)
                if self.live is not None:
                    # the recorded stamp as log time: the timeline of the recording itself
                    self._live_of[topic].log(serialize_message(msg), offset_ns + lt)
                self.published += 1
                self._burst += 1
                if self._burst >= _BURST:
                    # Behind schedule (a /clock jump, a high rate): a reliable keep-last writer
                    # would overwrite messages not yet acknowledged, so let the readers catch up.
                    self.drain(1.0)
                    self._burst = 0
            if not self.loop or first is None:
                break
            offset_ns += (last - first) + max(gap_ns, 1)
        return self.published

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait until reliable subscribers have acknowledged what was published (at most ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        for pub in self.publishers_by_topic.values():
            left = max(0.0, deadline - time.monotonic())
            pub.wait_for_all_acked(Duration(seconds=left))

    def close(self):
        self.reader.close()
        if self.live is not None:
            self.live.close()
            self.live = None


def main(argv=None) -> int:
    """Play the bag (the executor thread serves /clock and parameters meanwhile); 0, or 2 for bad input."""
    return run_node(BagPlayerNode, argv, NODE_NAME, work=_play, spin_in_thread=True,
                    on_signal=lambda node, signum: node.stop.set())


def _play(node, executor) -> int:
    # SIGINT/SIGTERM set node.stop (run_node's on_signal) rather than raise KeyboardInterrupt
    # wherever the playback is: inside a C call (deserialising a message) that made exit code 1.
    stop = node.stop
    rclpy.get_default_context().on_shutdown(stop.set)
    n = node.play(stop)
    if not stop.is_set():
        node.drain()
    node.get_logger().info(f'published {n} messages')
    return 0



if __name__ == '__main__':
    sys.exit(main())
