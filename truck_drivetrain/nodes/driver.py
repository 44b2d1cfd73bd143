"""The ROS 2 node ``driver`` (executable ``driver``): follows a speed profile, publishes the pedal.

A thin layer around :class:`truck_drivetrain.driver.Driver` (the PI law,
its anti-windup, the profile format and the built-in drive are there).

Subscribes
    ``sensors/speeds`` (sensor_msgs/JointState): the velocity of the joint
    named by ``wheel_joint``, rad/s (remap ``sensors/speeds:=drivetrain/joint_states``
    for the true speed when the simulator's ``sensors`` are off);
    ``drivetrain/gearbox`` (sensor_msgs/JointState, joint ``gear``), with
    ``gearbox_state`` true: while it reports 0 with a gear requested the
    gearbox is changing and the law's integral is held.
Publishes, once per speed sample
    ``driver/pedal`` (std_msgs/Float64, 0..1): what the amt_controller reads;
    ``brake/command`` (std_msgs/Float64, 0..1): the wheel brake (the plant has
    none yet: docs/drivetrain_control.md proposes it);
    ``road/grade`` (std_msgs/Float64, rad): the profile's grade at that time
    (the plant's ``alpha`` is a fixed parameter today);
    ``driver/speed_reference`` (std_msgs/Float64, m/s): the profile's speed.

``profile`` is ``builtin`` (0 → 80 km/h → stop over a 1 % hill, 230 s) or
a CSV file ``time_s,speed_mps[,grade_rad]``; the profile's time is the
speed sample's stamp (simulation time). With ``pair_inputs`` the n-th
speed sample is answered with the n-th gear report (the lockstep loop,
reproducible to the bit); otherwise with the latest. A stamp that goes back
(a reset) starts the driver afresh. With ``stop_at_end`` the node exits 0
once a sample is past the profile's end. The pedal is held until a reader
of it is matched (the amt_controller, which waits for it in lockstep).
Bad input (a profile file that is missing or malformed, a bad gain): one
line on stderr, exit code 2.
"""
from __future__ import annotations

import math
import sys
import threading
from collections import deque

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ..driver import SETTING_UNITS, Driver, DriverError, DriverSettings, builtin_drive, load_profile
from ._main import run_node
from ._node_params import NodeInputError, coerce_integers, declare, subscribe_when_published

__all__ = ['NODE_NAME', 'DriverNode', 'main']

NODE_NAME = 'driver'
_DEFAULTS = DriverSettings()


class DriverNode(Node):
    """Wheel speed in, pedal and brake out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.finished = threading.Event()
        self.exit_code = 0
        self.add_pre_set_parameters_callback(lambda ps: coerce_integers(self, ps))
        profile = declare(self, 'profile', 'builtin', "'builtin' or a CSV file time_s,speed_mps[,grade_rad]",
                          read_only=True)
        values = {}
        for name, (unit, text) in SETTING_UNITS.items():
            values[name] = declare(self, name, float(getattr(_DEFAULTS, name)), text,
                                   '' if unit == '-' else unit, low=0.0, read_only=True)
        self.wheel_joint = declare(self, 'wheel_joint', 'wheel', 'joint carrying the wheel speed',
                                   read_only=True)
        self.gearbox_state = declare(self, 'gearbox_state', True, 'read drivetrain/gearbox to hold the '
                                     'integral while the gear changes (false: no gearbox)', read_only=True)
        self.pair_inputs = declare(self, 'pair_inputs', False, 'answer the n-th speed sample with the '
                                   'n-th gear report (lockstep); false: with the latest', read_only=True)
        self.stop_at_end = declare(self, 'stop_at_end', False, "exit once a sample is past the profile's end",
                                   read_only=True)
        try:
            prof = builtin_drive() if profile == 'builtin' else load_profile(profile)
            self.law = Driver(prof, DriverSettings(**values))
        except DriverError as exc:
            raise NodeInputError(str(exc)) from None
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_pedal = self.create_publisher(Float64, 'driver/pedal', qos)
        self.pub_brake = self.create_publisher(Float64, 'brake/command', qos)
        self.pub_grade = self.create_publisher(Float64, 'road/grade', qos)
        self.pub_ref = self.create_publisher(Float64, 'driver/speed_reference', qos)
        self._subs = [subscribe_when_published(self, JointState, 'sensors/speeds', self._on_speeds, 1000)]
        if self.gearbox_state:
            self._subs.append(subscribe_when_published(self, JointState, 'drivetrain/gearbox',
                                                       self._on_gearbox, 1000))
        self._states = deque()     # (t, ω_w) not answered yet
        self._gears = deque()      # (engaged, requested) not paired yet
        self._gear = None
        self._index = None
        self._unsent = deque()
        self.samples = 0
        self._warned = set()
        from rclpy.clock import Clock, ClockType
        self.create_timer(0.02, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'following {prof.source} ({prof.duration:g} s, up to '
                               f'{max(prof.speed_mps) * 3.6:.1f} km/h); {self.pub_pedal.topic_name} from '
                               f'{self.resolve_topic_name("sensors/speeds")}')

    def _warn_once(self, key: str, text: str):
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _on_gearbox(self, msg: JointState):
        names = list(msg.name)
        try:
            engaged = int(round(msg.position[names.index('gear')]))
            requested = int(round(msg.position[names.index('requested')])) if 'requested' in names \
                else engaged
        except (ValueError, IndexError):
            self._warn_once('gear-joint', "drivetrain/gearbox without a 'gear' joint position; ignored")
            return
        if self.pair_inputs:
            self._gears.append((engaged, requested))
        self._gear = (engaged, requested)
        self._answer()

    def _on_speeds(self, msg: JointState):
        names = tuple(msg.name)
        if self._index is None or self._index[0] != names:
            try:
                self._index = (names, names.index(self.wheel_joint))
            except ValueError:
                self._warn_once('joints', f"speeds without '{self.wheel_joint}' (names: {', '.join(names)}); "
                                'no pedal')
                self._index = None
                return
        i_w = self._index[1]
        if len(msg.velocity) <= i_w:
            self._warn_once('velocity', 'speeds without velocities; no pedal')
            return
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self._states.append((t, float(msg.velocity[i_w])))
        self._answer()

    def _answer(self):
        while self._states:
            if self.gearbox_state:
                if self.pair_inputs:
                    if not self._gears:
                        return
                    gear = self._gears.popleft()
                elif self._gear is None:
                    return
                else:
                    gear = self._gear
                shifting = gear[0] == 0 and gear[1] != 0
            else:
                shifting = False
            t, w_w = self._states.popleft()
            self._step(t, w_w, shifting)

    def _step(self, t, w_w, shifting):
        if self.law.t is not None and t < self.law.t:
            self.get_logger().info(f'time went back to {t:.3f} s (a reset): the driver starts afresh')
            self.law.reset()
        if not math.isfinite(w_w):
            self._warn_once('speed-nan', f'wheel speed {w_w!r} at t = {t:.3f} s; the sample is skipped')
            return
        c = self.law.step(t, w_w, shifting)
        self.samples += 1
        if not self.pair_inputs:
            self._unsent.clear()
        self._unsent.append(c)
        self._flush()
        if self.stop_at_end and t > self.law.profile.duration and not self.finished.is_set():
            self.get_logger().info(f'the profile ended ({self.law.profile.duration:g} s); stopping')
            self.finished.set()

    def _flush(self):
        if not self._unsent or self.pub_pedal.get_subscription_count() == 0:
            return
        while self._unsent:
            c = self._unsent.popleft()
            self.pub_brake.publish(Float64(data=c.brake))
            self.pub_grade.publish(Float64(data=c.grade))
            self.pub_ref.publish(Float64(data=c.speed_ref))
            self.pub_pedal.publish(Float64(data=c.pedal))   # last: what the AMT answers on

    def close(self):
        """Send what is still held (the last pedal) before the node goes."""
        self._flush()


def main(argv=None) -> int:
    """Run the node until stopped; 2 with one line on stderr for bad parameters."""
    return run_node(DriverNode, argv, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
