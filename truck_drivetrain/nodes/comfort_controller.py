"""The ROS 2 node ``comfort_controller`` (executable ``comfort_controller``): a worked anti-jerk loop.

A thin layer around :class:`truck_drivetrain.controllers.ComfortControlLaw`
(the law, its reasoning and its limits are there and in docs/comfort.md).

Subscribes
    ``driver/torque`` (std_msgs/Float64, N·m): the driver's torque request;
    ``drivetrain/joint_states`` (sensor_msgs/JointState): the velocities of
    the joints named by ``flywheel_joint`` and ``wheel_joint``, rad/s;
    ``drivetrain/gearbox`` (sensor_msgs/JointState, joint ``gear``: the gear
    engaged, 0 while changing) with ``gearbox_state`` true: the damping runs
    at the engaged gear's total ratio, from the plant's ``gearbox_i1``,
    ``gearbox_i2``, ``gearbox_i3`` tables and ``i4`` (the simulator's params
    file, e.g. config/amt12.yaml), and is held while the gear changes.
Publishes
    ``engine/torque`` (std_msgs/Float64, N·m): the command, one per joint
    state received, computed from that state (so a lockstep simulator,
    which waits for it, closes the loop without delay).

All three names are relative: remap them (``-r driver/torque:=pedal``) or
push the node into a namespace. The law's time is the joint state's stamp
(simulation time), so a run replays the same whatever the wall clock does.
How states and requests are paired (``pair_driver``):

* false (default): each joint state is answered at once with the latest
  driver request (a pedal, a joystick, any publisher at its own rate); a
  state that arrives before the first request is answered when it comes.
* true: the n-th joint state is answered with the n-th driver request, in
  order. This is the lockstep closed loop with a ``torque_profile`` that
  follows /clock at the simulator's rate: the profile publishes the
  request for t_k when the clock reaches t_k, the simulator waits for the
  command, so the request always belongs to the state it is used with
  and a run is reproducible to the bit. Without the pairing the
  simulator and controller race ahead of the profile (it is not in the
  loop), and the request arrives late by a varying number of samples.
  With ``gearbox_state`` the n-th state is also paired with the n-th gear
  report (the simulator publishes one of each per period); without pairing
  the latest gear report is used. With ``slip_threshold`` > 0 the
  clutch's slip is told from the twist estimate (the law's hysteresis on
  |ω_flywheel − ratio·ω_wheel|, docs/comfort.md): damping faded out while
  it slips, back in after lock, the recovery rate limited. With
  ``clutch_state`` the thresholds apply to the clutch's slip read from
  ``drivetrain/clutch`` (joint ``clutch``, velocity, rad/s; the n-th
  report paired with the n-th state as the gear's; its effort, the clutch's
  torque, N·m). With ``clutch_command`` it also takes the AMT's clutch
  command on ``driver/clutch`` (Float64 0..1, paired as the request) and
  publishes ``clutch/command`` (reliable, transient local, depth 1) before
  each torque; with ``match_gain`` > 0 the engagement after a gear change
  is matched (the clutch capped at the torque before the change, the engine
  torque brought to the clutch's as the slip decays: docs/comfort.md).
  ``enabled:=false`` passes the driver's request
through unchanged (the open loop, through the same node). ``k_d``,
``rate_limit`` and ``enabled`` may be changed while running.
"""
from __future__ import annotations

import math
import sys
import threading
from collections import deque

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ..controllers import ComfortControlLaw, ControllerError, gear_ratios
from ._main import run_node
from ._node_params import JointSpeeds, NodeInputError, check, coerce_integers, declare, subscribe_when_published

__all__ = ['NODE_NAME', 'ComfortControllerNode', 'main']

NODE_NAME = 'comfort_controller'
_RUNTIME = ('k_d', 'rate_limit', 'enabled')


class ComfortControllerNode(Node):
    """Driver request + joint states in, engine torque out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.finished = threading.Event()
        self.exit_code = 0
        d = lambda *a, **k: declare(self, *a, **k)  # noqa: E731
        k_d = d('k_d', 100.0, 'damping gain on the twist rate ω_flywheel − ratio·ω_wheel',
                'N·m·s/rad', low=0.0)
        rate_limit = d('rate_limit', 1000.0, 'rate limit of the shaped driver request; 0: none',
                       'N·m/s', low=0.0)
        self.enabled = d('enabled', True, 'false: pass the driver request through (open loop)')
        play_band = d('play_band', 0.0, 'half-width of the torque band around play_torque where the '
                      "driveline's play opens and closes, crossed at play_rate; 0: none", 'N·m',
                      low=0.0, read_only=True)
        play_rate = d('play_rate', 100.0, 'rate limit inside the play band', 'N·m/s', low=1e-9,
                      read_only=True)
        play_torque = d('play_torque', 0.0, 'engine torque at which the driveline carries no load '
                        '(the centre of the play band)', 'N·m', read_only=True)
        ratio = d('ratio', 121.5, 'rigid-driveline speed ratio ω_flywheel/ω_wheel (series: '
                  'i1·i2·i3·i4)', '-', low=1e-9, read_only=True)
        t_min = d('torque_min', 0.0, 'lowest torque command', 'N·m', read_only=True)
        t_max = d('torque_max', 825.0, 'highest torque command (M_emax)', 'N·m', read_only=True)
        self.flywheel_joint = d('flywheel_joint', 'flywheel', 'joint carrying the engine speed',
                                read_only=True)
        self.wheel_joint = d('wheel_joint', 'wheel', 'joint carrying the wheel speed', read_only=True)
        self.pair_driver = d('pair_driver', False, 'answer the n-th joint state with the n-th driver '
                             'request (lockstep with a torque_profile); false: with the latest',
                             read_only=True)
        self.gearbox_state = d('gearbox_state', False, 'read drivetrain/gearbox and damp at the engaged '
                               "gear's ratio (from gearbox_i1..3 and i4); false: the fixed ratio",
                               read_only=True)
        from .amt_controller import declare_list
        stages = [declare_list(self, f'gearbox_i{k}', [], f"the plant's stage-{k} ratio of each gear "
                               '(with gearbox_state)', '-') for k in (1, 2, 3)]
        i4 = d('i4', 2.0, 'final drive ratio (with gearbox_state)', '-', low=1e-9, read_only=True)
        self.clutch_state = d('clutch_state', False, "read drivetrain/clutch (joint 'clutch', its velocity the "
                              'slip) and apply slip_threshold/lock_threshold to that slip; false: to '
                              '|ω_flywheel − ratio·ω_wheel|', read_only=True)
        # through launch and shifts: the clutch's slip told from |ω_flywheel − ratio·ω_wheel|
        slip = {'slip_threshold': d('slip_threshold', 0.0, '|ω_flywheel − ratio·ω_wheel| above which the '
                                    'clutch is taken as slipping (damping faded out, the request passed); '
                                    '0: never', 'rad/s', low=0.0, read_only=True),
                'lock_threshold': d('lock_threshold', 1.0, '|ω_flywheel − ratio·ω_wheel| below which a '
                                    'slipping clutch is taken as locked again', 'rad/s', low=0.0,
                                    read_only=True),
                'fade_time': d('fade_time', 0.3, 'the damping fades out on a slip and back in after lock '
                               'over this time', 's', low=0.0, read_only=True),
                'recovery_time': d('recovery_time', 0.0, 'time after lock during which the request rises '
                                   'at recovery_rate at most; 0: none', 's', low=0.0, read_only=True),
                'recovery_rate': d('recovery_rate', 500.0, "rate limit of the request's rise after lock",
                                   'N·m/s', low=1e-9, read_only=True),
                # the engagement after a gear change matched (with clutch_state and clutch_command)
                'match_gain': d('match_gain', 0.0, 'rate at which the clutch slip is brought to zero after a '
                                "gear change, the engine torque the clutch's less engine_inertia·match_gain·slip; "
                                '0: none', '1/s', low=0.0, read_only=True),
                'engine_inertia': d('engine_inertia', 3.73, 'inertia on the engine side of the clutch (I_z)',
                                    'kg·m²', low=0.0, read_only=True),
                'clutch_capacity': d('clutch_capacity', 1300.0, 'clutch torque at the command 1 '
                                     '(clutch_torque_nm)', 'N·m', low=0.0, read_only=True),
                'engage_torque_min': d('engage_torque_min', 150.0, 'least clutch torque a matched engagement '
                                       'holds', 'N·m', low=0.0, read_only=True),
                'engage_fraction': d('engage_fraction', 1.0, 'fraction of the torque asked for before the '
                                     'change that the clutch carries through a matched engagement', '-',
                                     low=1e-9, high=1.0, read_only=True),
                'match_rate': d('match_rate', 0.0, 'rate at which the torque goes from the clutch\'s at a '
                                'matched lock to the request, for recovery_time; 0: recovery_rate', 'N·m/s',
                                low=0.0, read_only=True),
                'rest_speed': d('rest_speed', 0.2, 'wheel speed below which no gear change is matched (a '
                                'launch is the AMT\'s)', 'rad/s', low=0.0, read_only=True)}
        self.clutch_command = d('clutch_command', False, "take the AMT's clutch command on driver/clutch and "
                                'pass it on as clutch/command (capped through a matched engagement)',
                                read_only=True)
        if slip['match_gain'] > 0 and not (self.clutch_state and self.clutch_command and self.gearbox_state):
            raise NodeInputError('match_gain > 0 needs clutch_state, clutch_command and gearbox_state true '
                                 "(the clutch's slip and torque, its command and the gear)")
        try:
            ratios = gear_ratios(*stages, i4) if self.gearbox_state else ()
            self.law = ComfortControlLaw(ratio=ratio, k_d=k_d, rate_limit=rate_limit,
                                         torque_min=t_min, torque_max=t_max, play_band=play_band,
                                         play_rate=play_rate, play_torque=play_torque, ratios=ratios,
                                         **slip)
        except ControllerError as exc:
            raise NodeInputError(str(exc)) from None
        self.add_pre_set_parameters_callback(lambda ps: coerce_integers(self, ps))
        self.add_on_set_parameters_callback(self._on_set_parameters)

        cmd_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(Float64, 'engine/torque', cmd_qos)
        if self.clutch_command:
            # as the AMT's: the command in force reaches a late joiner
            self.pub_clutch = self.create_publisher(Float64, 'clutch/command', QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        # Subscribed once their publishers are known, with their durability: a lockstep
        # simulator's first state and torque_profile's request in force reach a late joiner.
        self._subs = [subscribe_when_published(self, Float64, 'driver/torque', self._on_driver, 100),
                      subscribe_when_published(self, JointState, 'drivetrain/joint_states',
                                               self._on_state, 1)]
        if self.gearbox_state:
            self._subs.append(subscribe_when_published(self, JointState, 'drivetrain/gearbox',
                                                       self._on_gearbox, 1000))
        if self.clutch_state:
            self._subs.append(subscribe_when_published(self, JointState, 'drivetrain/clutch',
                                                       self._on_clutch, 1000))
        if self.clutch_command:
            self._subs.append(subscribe_when_published(self, Float64, 'driver/clutch',
                                                       self._on_clutch_request, 1000))
        self._clutch_req = None       # the latest clutch request
        self._clutch_reqs = deque()   # clutch requests not paired yet (pair_driver)
        self._unsent_clutch = None
        self._slip = None             # the latest clutch (slip, torque)
        self._slips = deque()         # clutch reports not paired yet (pair_driver)
        self._gear = None             # the latest gear report
        self._gears = deque()         # gear reports not paired yet (pair_driver)
        self._msg = Float64()
        self._driver = None
        self._pending = deque()       # (t, ω1, ω11) of states not answered yet
        self._requests = deque()      # driver requests not paired yet (pair_driver)
        self._speeds = JointSpeeds(self.flywheel_joint, self.wheel_joint, 'joint states')
        self.commands = 0
        self._unsent = None
        from rclpy.clock import Clock, ClockType
        self.create_timer(0.02, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.saturated = 0
        self._warned = set()
        self.get_logger().info(
            f'k_d = {k_d:g} N·m·s/rad, rate limit {rate_limit:g} N·m/s, '
            + (f'ratio of the gear engaged ({len(ratios)} gears, '
               f'{ratios[0]:g} ... {ratios[-1]:g}), ' if ratios else f'ratio {ratio:g}, ')
            + (f'play band ±{play_band:g} N·m about {play_torque:g} N·m at {play_rate:g} N·m/s, '
               if play_band > 0 else '')
            + (f"clutch slip above {slip['slip_threshold']:g} rad/s (locked below {slip['lock_threshold']:g}): "
               f"damping faded over {slip['fade_time']:g} s, recovery at {slip['recovery_rate']:g} N·m/s for "
               f"{slip['recovery_time']:g} s, " if slip['slip_threshold'] > 0 else '')
            + (f"the engagement after a gear change matched (slip decaying at {slip['match_gain']:g} 1/s, "
               f"J {slip['engine_inertia']:g} kg·m², clutch {slip['clutch_capacity']:g} N·m; clutch/command from "
               'driver/clutch), ' if slip['match_gain'] > 0 else '') +
            f'torque [{t_min:g}, {t_max:g}] N·m; {self.pub.topic_name} from driver/torque and '
            'drivetrain/joint_states' + ('' if self.enabled else ' (disabled: pass-through)'))

    def _warn_once(self, key: str, text: str):
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        try:
            for p in parameters:
                if p.name in ('k_d', 'rate_limit'):
                    check(p.name, p.value, 'N·m·s/rad' if p.name == 'k_d' else 'N·m/s', low=0.0)
        except NodeInputError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        for p in parameters:
            if p.name == 'k_d':
                self.law.k_d = float(p.value)
            elif p.name == 'rate_limit':
                self.law.rate_limit = float(p.value)
            elif p.name == 'enabled':
                self.enabled = bool(p.value)
        return SetParametersResult(successful=True)

    def _finite(self, msg: Float64, what: str) -> bool:
        if math.isfinite(msg.data):
            return True
        self._warn_once(f'{what}-nan', f'{what} request {msg.data!r} ignored (not finite); '
                        'the previous request holds')
        return False

    def _take(self, value, queue, attr: str):
        # an input sample: paired in order with the states (pair_driver), else the latest; then answer
        if self.pair_driver:
            queue.append(value)
            self._answer()
            return
        setattr(self, attr, value)
        while self._pending and self._ready():
            self._command(*self._pending.popleft())

    def _on_driver(self, msg: Float64):
        if self._finite(msg, 'driver'):
            self._take(float(msg.data), self._requests, '_driver')

    def _on_gearbox(self, msg: JointState):
        try:
            gear = int(round(msg.position[list(msg.name).index('gear')]))
        except (ValueError, IndexError):
            self._warn_once('gear-joint', f"drivetrain/gearbox without a 'gear' joint position (names: "
                            f"{', '.join(msg.name)}); the gear report ignored")
            return
        self._take(gear, self._gears, '_gear')

    def _on_clutch_request(self, msg: Float64):
        if self._finite(msg, 'clutch'):
            self._take(float(msg.data), self._clutch_reqs, '_clutch_req')

    def _on_clutch(self, msg: JointState):
        try:
            i = list(msg.name).index('clutch')
            slip = (float(msg.velocity[i]), float(msg.effort[i]) if len(msg.effort) > i else None)
        except (ValueError, IndexError):
            self._warn_once('clutch-joint', f"drivetrain/clutch without a 'clutch' joint velocity (names: "
                            f"{', '.join(msg.name)}); the clutch report ignored")
            return
        self._take(slip, self._slips, '_slip')

    def _ready(self) -> bool:
        return (self._driver is not None and (self._gear is not None or not self.gearbox_state)
                and (self._slip is not None or not self.clutch_state)
                and (self._clutch_req is not None or not self.clutch_command))

    def _on_state(self, msg: JointState):
        state = self._speeds(msg, self._warn_once)
        if state is None:
            return
        if self.pair_driver:
            self._pending.append(state)
            self._answer()
        elif not self._ready():
            self._pending.clear()     # only the latest state is worth answering
            self._pending.append(state)
        else:
            self._command(*state)

    def _answer(self):
        while (self._pending and self._requests and (self._gears or not self.gearbox_state)
               and (self._slips or not self.clutch_state) and (self._clutch_reqs or not self.clutch_command)):
            self._driver = self._requests.popleft()
            if self.clutch_command:
                self._clutch_req = self._clutch_reqs.popleft()
            if self.gearbox_state:
                self._gear = self._gears.popleft()
            if self.clutch_state:
                self._slip = self._slips.popleft()
            self._command(*self._pending.popleft())

    def _command(self, t: float, omega_1: float, omega_11: float):
        if self.law.last_time is not None and t < self.law.last_time:
            self.get_logger().info(f'time went back to {t:.3f} s (a reset): the law starts afresh')
            self.law.reset()
        try:
            slip, torque = self._slip if self.clutch_state else (None, None)
            M_e = self.law.update(t, self._driver, omega_1, omega_11, self._gear if self.gearbox_state else None,
                                  slip, torque, self._clutch_req if self.clutch_command else None)
        except ControllerError as exc:
            self._warn_once('law', f'no command: {exc}')
            return
        clutch = self.law.clutch_command
        if not self.enabled:
            M_e = min(max(self._driver, self.law.torque_min), self.law.torque_max)
            clutch = self._clutch_req
        self.saturated += bool(self.law.saturated and self.enabled)
        self._unsent = M_e
        self._unsent_clutch = clutch
        self._flush()

    def _flush(self):
        # Discovery matches endpoints one by one: the simulator's state can reach us before
        # its command reader is matched with our writer. A lockstep simulator waits for
        # this command, so it is held (the latest only) until a reader is there.
        if self._unsent is None or self.pub.get_subscription_count() == 0:
            return
        if self._unsent_clutch is not None:
            # before the torque, as the AMT sends them: the simulator pairs one of each per tick
            if self.pub_clutch.get_subscription_count() == 0:
                return
            self.pub_clutch.publish(Float64(data=self._unsent_clutch))
            self._unsent_clutch = None
        self._msg.data, self._unsent = self._unsent, None
        self.pub.publish(self._msg)
        self.commands += 1


def main(argv=None) -> int:
    """Run the node until stopped; 2 with one line on stderr for bad parameters."""
    return run_node(ComfortControllerNode, argv, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
