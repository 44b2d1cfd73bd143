"""The ROS 2 node ``amt_controller`` (executable ``amt_controller``): the AMT's shift sequence and strategy.

A thin layer around :class:`truck_drivetrain.amt.Amt` (the sequence, the
strategy, the launch and every setting are there).

Subscribes
    ``sensors/speeds`` (sensor_msgs/JointState): the velocities of the joints
    named by ``flywheel_joint`` and ``wheel_joint``, rad/s (the simulator's
    toothed-wheel sensors; remap ``sensors/speeds:=drivetrain/joint_states``
    for the true speeds when its ``sensors`` are off);
    ``driver/pedal`` (std_msgs/Float64, 0..1): the driver's torque request;
    ``drivetrain/gearbox`` (sensor_msgs/JointState, joint ``gear``: position =
    the gear engaged, 0 while changing; joint ``main``, when there: position
    1 the main stage engaged, 0 free, which a range change via neutral
    waits for), with ``gearbox_state`` true.
Publishes, once per speed sample, in this order
    ``gearbox/command`` (std_msgs/Int32): the requested gear;
    ``clutch/command`` (std_msgs/Float64): engagement 0 (open) … 1 (closed);
    ``engine/torque`` (std_msgs/Float64, N·m): last, since a lockstep
    simulator advances on it (remap it to ``driver/torque`` to put the
    comfort_controller between the AMT and the engine).
Both commands are reliable and transient local (depth 1): the value in
force reaches a late subscriber.

Time is the speed sample's stamp (simulation time), so a run replays the
same whatever the wall clock does; a stamp that goes back (a reset) starts
the controller afresh. How inputs are paired (``pair_inputs``):

* false (default): each speed sample is answered at once with the latest
  pedal and gear report (a sample before the first pedal waits for it);
* true: the n-th speed sample with the n-th pedal (and the n-th gear
  report): the lockstep closed loop, where the driver answers each sample
  too, reproducible to the bit.

Without ``gearbox_state`` (a plant with one fixed ratio, today's
simulator) the AMT never shifts: it idles, launches on the clutch and
drives in ``start_gear``. Commands are held until the simulator's
subscriptions are matched (``engine/torque``, and with ``gearbox_state``
also the clutch and gearbox commands): a lockstep simulator waits for them.

Parameters: every setting of :class:`truck_drivetrain.amt.AmtSettings`
under its own name, with its unit; the ratios from the plant's
``gearbox_i1``, ``gearbox_i2``, ``gearbox_i3`` tables and ``i4`` when the
tables are given (the same params file as the simulator's, e.g.
config/amt12.yaml), else from ``ratios``; ``range_ratios`` (which shifts
change the range, ``range_via_neutral``) from ``gearbox_i3``. Bad values:
one line, exit 2.
"""
from __future__ import annotations

import math
import sys
import threading
from collections import deque
from dataclasses import fields

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Int32

from ..amt import SETTING_UNITS, Amt, AmtError, AmtSensors, AmtSettings
from ._main import run_node
from ._node_params import JointSpeeds, NodeInputError, coerce_integers, declare, subscribe_when_published

__all__ = ['NODE_NAME', 'AmtControllerNode', 'main', 'declare_list']

NODE_NAME = 'amt_controller'
_DEFAULTS = AmtSettings()


def declare_list(node, name: str, default, description: str, unit: str) -> list:
    """Declare a list-of-numbers parameter (an integer list and ``[]`` taken as numbers); return it."""
    d = ParameterDescriptor(name=name, description=f'{description} [{unit}]', read_only=True,
                            dynamic_typing=True, additional_constraints='a list of numbers')
    value = node.declare_parameter(name, list(default), d).value
    if value is None or isinstance(value, (bytes, bytearray)):
        return []
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise NodeInputError(f"parameter '{name}' = {value!r}; expected a list of numbers [{unit}]") from None
    if not all(math.isfinite(v) for v in out):
        raise NodeInputError(f"parameter '{name}' = {value!r}; expected finite numbers [{unit}]")
    return out


class AmtControllerNode(Node):
    """Speeds, pedal and gear report in; gear, clutch and torque commands out (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.finished = threading.Event()
        self.exit_code = 0
        self.add_pre_set_parameters_callback(lambda ps: coerce_integers(self, ps))
        values = {}
        for f in fields(AmtSettings):
            if f.name in ('ratios', 'final_drive', 'range_ratios'):   # from the stage tables
                continue
            unit, text = SETTING_UNITS[f.name]
            default = getattr(_DEFAULTS, f.name)
            values[f.name] = declare(self, f.name, default, text, '' if unit == '-' else unit,
                                     read_only=True)
        ratios = declare_list(self, 'ratios', _DEFAULTS.ratios, SETTING_UNITS['ratios'][1]
                              + ' (used when the gearbox_i1..i3 tables are empty)', '-')
        stages = [declare_list(self, f'gearbox_i{k}', [], f'the plant\'s stage-{k} ratio of each gear', '-')
                  for k in (1, 2, 3)]
        i4 = declare(self, 'i4', _DEFAULTS.final_drive, SETTING_UNITS['final_drive'][1], low=1e-9,
                     read_only=True)
        self.flywheel_joint = declare(self, 'flywheel_joint', 'flywheel', 'joint carrying the engine speed',
                                      read_only=True)
        self.wheel_joint = declare(self, 'wheel_joint', 'wheel', 'joint carrying the wheel speed',
                                   read_only=True)
        self.gearbox_state = declare(self, 'gearbox_state', True, 'read drivetrain/gearbox (false: a '
                                     'plant with one fixed ratio; no shifts)', read_only=True)
        self.pair_inputs = declare(self, 'pair_inputs', False, 'answer the n-th speed sample with the '
                                   'n-th pedal and gear report (lockstep); false: with the latest',
                                   read_only=True)
        try:
            if any(stages):
                settings = AmtSettings.from_stages(*stages, final_drive=i4, **values)
            else:
                settings = AmtSettings(ratios=tuple(ratios), final_drive=i4, **values)
        except AmtError as exc:
            raise NodeInputError(str(exc)) from None
        self.amt = Amt(settings)

        cmd_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
        held_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_gear = self.create_publisher(Int32, 'gearbox/command', held_qos)
        self.pub_clutch = self.create_publisher(Float64, 'clutch/command', held_qos)
        self.pub_torque = self.create_publisher(Float64, 'engine/torque', cmd_qos)
        self._subs = [subscribe_when_published(self, Float64, 'driver/pedal', self._on_pedal, 1000),
                      subscribe_when_published(self, JointState, 'sensors/speeds', self._on_speeds, 1000)]
        if self.gearbox_state:
            self._subs.append(subscribe_when_published(self, JointState, 'drivetrain/gearbox',
                                                       self._on_gearbox, 1000))
        self._states = deque()     # (t, ω_e, ω_w) not answered yet
        self._pedals = deque()     # pedals not paired yet (pair_inputs)
        self._gears = deque()      # gear reports not paired yet (pair_inputs)
        self._pedal = None
        self._gear = None
        self._speeds = JointSpeeds(self.flywheel_joint, self.wheel_joint, 'speeds')
        self._unsent = deque()
        self._last_phase = None
        self._faults_told = 0
        self.commands = 0
        self._warned = set()
        from rclpy.clock import Clock, ClockType
        self.create_timer(0.02, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))
        s = settings
        self.get_logger().info(
            f'{s.gears} gears (i_g·i4 {s.total_ratio(1):.3g} … {s.total_ratio(s.gears):.3g}), shifts up at '
            f'{s.upshift_rpm:g} rpm, down at {s.downshift_rpm:g} rpm (hysteresis {s.hysteresis_rpm:g} rpm, '
            f'at least {s.min_shift_interval_s:g} s apart), launch at {s.launch_rpm:g} rpm'
            + (', clutchless shifts' if s.clutchless else '')
            + (', range changes via neutral' if s.range_via_neutral and s.range_ratios and self.gearbox_state
               else '')
            + ('' if self.gearbox_state else '; no gearbox state: no shifts'))

    def _warn_once(self, key: str, text: str):
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    # ------------------------------------------------------------------ inputs
    def _on_pedal(self, msg: Float64):
        if not math.isfinite(msg.data):
            self._warn_once('pedal-nan', f'pedal {msg.data!r} ignored (not finite); the previous one holds')
            if not self.pair_inputs or self._pedal is None:
                return
            value = self._pedal
        else:
            value = float(msg.data)
        if self.pair_inputs:
            self._pedals.append(value)
        self._pedal = value
        self._answer()

    def _on_gearbox(self, msg: JointState):
        names = list(msg.name)
        try:
            gear = int(round(msg.position[names.index('gear')]))
            # the main stage's flag (a range change via neutral waits for it); None without it
            main = bool(round(msg.position[names.index('main')])) if 'main' in names else None
        except (ValueError, IndexError):
            self._warn_once('gear-joint', f"drivetrain/gearbox without a 'gear' joint position (names: "
                            f"{', '.join(msg.name)}); the gear report ignored")
            return
        gear = (gear, main)
        if self.pair_inputs:
            self._gears.append(gear)
        self._gear = gear
        self._answer()

    def _on_speeds(self, msg: JointState):
        state = self._speeds(msg, self._warn_once)
        if state is None:
            return
        if not self.pair_inputs and self._pedal is None:
            self._states.clear()    # only the latest sample is worth answering
        self._states.append(state)
        self._answer()

    def _answer(self):
        while self._states:
            if self.pair_inputs:
                if not self._pedals or (self.gearbox_state and not self._gears):
                    return
                pedal = self._pedals.popleft()
                gear = self._gears.popleft() if self.gearbox_state else (None, None)
            else:
                if self._pedal is None or (self.gearbox_state and self._gear is None):
                    return
                pedal, gear = self._pedal, (self._gear if self.gearbox_state else (None, None))
            self._command(*self._states.popleft(), pedal, *gear)

    # ------------------------------------------------------------------ outputs
    def _command(self, t, w_e, w_w, pedal, gear, main):
        if self.amt.t is not None and t < self.amt.t:
            self.get_logger().info(f'time went back to {t:.3f} s (a reset): the AMT starts afresh')
            self.amt.reset()
        try:
            cmd = self.amt.step(t, AmtSensors(w_e, w_w, pedal, gear, main))
        except AmtError as exc:
            self._warn_once('amt', f'no command: {exc}')
            return
        if cmd.phase != self._last_phase:
            self.get_logger().info(f't = {t:.3f} s: {cmd.phase} (gear {cmd.gear}, engaged {gear})')
            self._last_phase = cmd.phase
        for text in self.amt.faults[self._faults_told:]:
            self.get_logger().warning(text)
        self._faults_told = len(self.amt.faults)
        if not self.pair_inputs:
            self._unsent.clear()      # on the wall clock only the latest command is worth sending
        self._unsent.append(cmd)
        self._flush()

    def _ready(self) -> bool:
        # Discovery matches endpoints one by one; a lockstep simulator waits for these commands.
        if self.pub_torque.get_subscription_count() == 0:
            return False
        return not self.gearbox_state or (self.pub_clutch.get_subscription_count() > 0
                                          and self.pub_gear.get_subscription_count() > 0)

    def _flush(self):
        if not self._unsent or not self._ready():
            return
        while self._unsent:
            cmd = self._unsent.popleft()
            self.pub_gear.publish(Int32(data=int(cmd.gear)))
            self.pub_clutch.publish(Float64(data=float(cmd.clutch)))
            self.pub_torque.publish(Float64(data=float(cmd.engine_torque)))
            self.commands += 1


def main(argv=None) -> int:
    """Run the node until stopped; 2 with one line on stderr for bad parameters."""
    return run_node(AmtControllerNode, argv, NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
