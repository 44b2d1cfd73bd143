"""The simulator node's engine: one tick, one request handler, one table of outputs.

Every clock mode runs this engine: ``fast`` and ``lockstep`` in a thread of the node's
process (nodes/simulator.py), ``realtime`` in the loop's own process or thread
(nodes/rt_loop.py). What differs between them is only where a tick's rows and
messages go, which the caller says with callbacks and sinks. No rclpy here: the node
hands in rclpy's ``serialize_message`` and the publishers.

The outputs. :data:`OUTPUTS` lists every topic the simulator publishes from the state of
a tick, once: its key, topic, type, when in the tick it goes out, whether it needs the
model (``active``), how its bytes are written, and how it is recorded. To add a topic,
add one entry (docs/architecture.md shows one); the node creates its publisher (QoS
overrides, remaps), records it and serves it live, in every clock mode. In ``realtime``
the loop's process publishes the ``STATE`` and ``APPLIED`` entries on time; the others
are made by the node's process from the rows the loop hands back (an :class:`OutputSet`
there, the same table).

Order within a tick (DDS keeps no order across topics, and a closed loop waits for the
state): ``STATE`` (joint_states, acceleration), then ``AFTER`` (/clock, the HIL plant's
topics), then ``APPLIED`` (torque_applied).

Units: SI; stamps in integer ns.
"""
from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass
from typing import Callable

from . import transport as tp
from .packets import Packet, joint_state_packet
from .stepper import ModelCache

__all__ = ['Output', 'OUTPUTS', 'OUTPUT_BY_KEY', 'STATE', 'AFTER', 'APPLIED', 'OutputSet', 'Engine',
           'message_class', 'emitter', 'INPUT_TOPICS', 'model_inputs']

STATE, AFTER, APPLIED = 'state', 'after', 'applied'


def emitter(logger):
    """``emit(level, text)`` onto an rclpy logger (one call site per severity, as rclpy requires)."""
    def emit(level: str, text: str) -> None:
        if level == 'info':
            logger.info(text)
        elif level == 'warn':
            logger.warning(text)
        else:
            logger.error(text)
    return emit


def message_class(type_name: str):
    """The message class of ``type_name`` (``pkg/msg/Name``)."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


#: The run inputs whose topic is not ``<input>/command`` (std_msgs/msg/Float64): (topic, message type).
INPUT_TOPICS = {'gear': ('gearbox/command', 'std_msgs/msg/Int32'), 'grade': ('road/grade', 'std_msgs/msg/Float64')}


def model_inputs(stepper) -> tuple:
    """(input name, relative topic, message type) of each run input ``stepper``'s model takes, in its order.

    The one list every clock mode subscribes from; the values are checked
    (NaN refused, an engagement clamped, a gear out of range refused) by
    ``stepper.set_input``.
    """
    return tuple((name, *INPUT_TOPICS.get(name, (f'{name}/command', 'std_msgs/msg/Float64')))
                 for name in stepper.input_names)


class _Row:
    """What an output is written from: tick k's stamp, state, acceleration and applied torque."""

    __slots__ = ('t', 'x', 'a', 'M', 'st', '_meas')

    def __init__(self, st, t, x, a, M):
        self.st, self.t, self.x, self.a, self.M, self._meas = st, t, x, a, M, None

    def measured(self):
        """The HIL plant's sensors on this row (measured once per row: they hold a delay line and noise)."""
        if self._meas is None:
            st, x, m = self.st, self.x, self.st.model
            n, w, f = m.n, m.wheel, m.flywheel
            self._meas = st.sensors.measure([self.t], [x[w]], [x[f]], [x[n + w]], [x[n + f]], [self.a])
        return self._meas


# ---- how each output's bytes are written: writer(cls, serialize, stepper, frame_id) -> write(row)
def _stamped(cls, serialize, msg, frame_id, stamp='header.stamp') -> Packet:
    if hasattr(msg, 'header'):
        msg.header.frame_id = frame_id
    return Packet(cls, serialize(msg), stamp)


def _joint_states(cls, serialize, st, frame_id):
    pk, oq, oqd = joint_state_packet(cls, serialize, st.joints, frame_id)
    n = st.n

    def write(r):
        p = pk.stamp(r.t)
        p.put_doubles(oq, r.x[:n])
        p.put_doubles(oqd, r.x[n:])
        return ((r.t, p.bytes()),)
    return write


def _acceleration(cls, serialize, st, frame_id):
    pk = _stamped(cls, serialize, cls(), frame_id)
    off = pk.offset('accel.linear.x')

    def write(r):
        pk.stamp(r.t).put_double(off, r.a)
        return ((r.t, pk.bytes()),)
    return write


def _torque_applied(cls, serialize, st, frame_id):
    pk = Packet(cls, serialize(cls()))
    off = pk.offset('data')

    def write(r):
        pk.put_double(off, r.M)
        return ((r.t, pk.bytes()),)
    return write


def _clock(cls, serialize, st, frame_id):
    pk = Packet(cls, serialize(cls()), 'clock')
    return lambda r: ((r.t, pk.stamp(r.t).bytes()),)


def _backlash(cls, serialize, st, frame_id):
    two = [0.0, 0.0]
    pk = _stamped(cls, serialize, cls(name=['half_shafts', 'play_open'], position=two, velocity=two,
                                      effort=two), frame_id)
    op, ov, oe = pk.offset('position', 2), pk.offset('velocity', 2), pk.offset('effort', 2)

    def write(r):
        m = r.st.model
        el, av = m.dead_zone
        n, x = m.n, r.x
        theta = float(x[:n] @ av)
        pk.stamp(r.t)
        pk.put_doubles(op, (theta, 1.0 if abs(theta) <= el.alpha else 0.0))
        pk.put_doubles(ov, (float(x[n:] @ av), 0.0))
        pk.put_doubles(oe, (-float(el.stiffness) * float(el.deflection(theta)), 0.0))
        return ((r.t, pk.bytes()),)
    return write


def _sensor_speeds(cls, serialize, st, frame_id):
    two = [0.0, 0.0]
    pk = _stamped(cls, serialize, cls(name=['wheel', 'flywheel'], position=two, velocity=two), frame_id)
    op, ov = pk.offset('position', 2), pk.offset('velocity', 2)

    def write(r):
        meas, out = r.measured(), []
        for i in range(len(meas)):
            ts = int(meas.stamps_ns[i])
            pk.stamp(ts)
            pk.put_doubles(op, (meas.wheel_angle[i], meas.engine_angle[i]))
            pk.put_doubles(ov, (meas.wheel_speed[i], meas.engine_speed[i]))
            out.append((ts, pk.bytes()))
        return out
    return write


def _sensor_acceleration(cls, serialize, st, frame_id):
    pk = _stamped(cls, serialize, cls(), frame_id)
    off = pk.offset('accel.linear.x')

    def write(r):
        meas, out = r.measured(), []
        for i in range(len(meas)):
            ts = int(meas.stamps_ns[i])
            pk.stamp(ts).put_double(off, float(meas.acceleration[i]))
            out.append((ts, pk.bytes()))
        return out
    return write


def _clutch(cls, serialize, st, frame_id):
    two = [0.0, 0.0]
    pk = _stamped(cls, serialize, cls(name=['clutch', 'mode'], position=two, velocity=two, effort=two), frame_id)
    op, ov, oe = pk.offset('position', 2), pk.offset('velocity', 2), pk.offset('effort', 2)

    def write(r):
        u, slip, torque, mode = r.st.clutch_state()
        pk.stamp(r.t)
        pk.put_doubles(op, (u, mode))
        pk.put_doubles(ov, (slip, 0.0))
        pk.put_doubles(oe, (torque, 0.0))
        return ((r.t, pk.bytes()),)
    return write


def _gearbox(cls, serialize, st, frame_id):
    five = [0.0] * 5
    pk = _stamped(cls, serialize, cls(name=['gear', 'requested', 'splitter', 'main', 'range'], position=five,
                                      velocity=five, effort=five), frame_id)
    op, ov = pk.offset('position', 5), pk.offset('velocity', 5)

    def write(r):
        gear, requested, engaged, slip = r.st.gearbox_state()
        pk.stamp(r.t)
        pk.put_doubles(op, (gear, requested, *engaged))
        pk.put_doubles(ov, (0.0, 0.0, *slip))
        return ((r.t, pk.bytes()),)
    return write


@dataclass(frozen=True)
class Output:
    """One published topic of the simulator (see the module docstring).

    Attributes
    ----------
    key : str
        Its name in the node (and the recording's channel key for ``recorded == 'row'``).
    topic : str
        Relative topic name (the node resolves namespace and remaps).
    type_name : str
        ``pkg/msg/Name``.
    when : str
        :data:`STATE`, :data:`AFTER` or :data:`APPLIED`.
    writer : callable
        ``writer(cls, serialize, stepper, frame_id)`` -> ``write(row)`` -> ((stamp ns, CDR bytes), ...).
    active : callable
        ``active(stepper, clock_mode)``: published at all (checked every tick: a
        parameter change may make a model with a dead zone).
    recorded : str
        'row' (the state row, Recorder.write_states), 'bytes' (the bytes published,
        under ``topic``) or '' (not recorded).
    qos : str
        'state' (the state QoS, qos_overrides apply) or 'clock' (depth 1, reliable).
    engine_state : bool
        Written from the engine's state beyond the row (the switching elements'
        modes and lags): in realtime only the loop can write it; it hands the
        bytes it published back to the node, which records them.
    """

    key: str
    topic: str
    type_name: str
    when: str
    writer: Callable
    active: Callable = lambda st, mode: True
    recorded: str = 'bytes'
    qos: str = 'state'
    engine_state: bool = False

    @property
    def in_loop(self) -> bool:
        """realtime: published by the loop on time (else made by the node from the loop's rows)."""
        return self.when != AFTER or self.engine_state


def _has_dead_zone(st, mode) -> bool:
    return st.model.dead_zone is not None


def _has_sensors(st, mode) -> bool:
    return st.sensors is not None


def _has_clutch(st, mode) -> bool:
    return st.clutch_index is not None


def _has_gearbox(st, mode) -> bool:
    return st.has_gearbox


#: Every topic the simulator publishes from a tick (the contract: shared/INTERFACE.md).
OUTPUTS = (
    Output('joint_states', 'drivetrain/joint_states', 'sensor_msgs/msg/JointState', STATE, _joint_states,
           recorded='row'),
    Output('acceleration', 'vehicle/acceleration', 'geometry_msgs/msg/AccelStamped', STATE, _acceleration,
           recorded='row'),
    Output('clock', '/clock', 'rosgraph_msgs/msg/Clock', AFTER, _clock,
           active=lambda st, mode: mode != 'realtime', recorded='', qos='clock'),
    Output('backlash', 'drivetrain/backlash', 'sensor_msgs/msg/JointState', AFTER, _backlash,
           active=_has_dead_zone),
    Output('sensor_speeds', 'sensors/speeds', 'sensor_msgs/msg/JointState', AFTER, _sensor_speeds,
           active=_has_sensors),
    Output('sensor_acceleration', 'sensors/acceleration', 'geometry_msgs/msg/AccelStamped', AFTER,
           _sensor_acceleration, active=_has_sensors),
    # the clutch and the gearbox at the state's instant (the modes and the lag where the last tick left them)
    Output('clutch', 'drivetrain/clutch', 'sensor_msgs/msg/JointState', AFTER, _clutch, active=_has_clutch,
           engine_state=True),
    Output('gearbox', 'drivetrain/gearbox', 'sensor_msgs/msg/JointState', AFTER, _gearbox, active=_has_gearbox,
           engine_state=True),
    Output('torque_applied', 'engine/torque_applied', 'std_msgs/msg/Float64', APPLIED, _torque_applied,
           recorded='row'),
)
OUTPUT_BY_KEY = {o.key: o for o in OUTPUTS}


class OutputSet:
    """The table of outputs made real for one stepper: packets, and where each one's bytes go.

    Parameters
    ----------
    stepper : Stepper
    mode : str
        The clock mode (``active`` reads it).
    serialize : callable
        rclpy.serialization.serialize_message (the templates' bytes).
    frame_id : str
    sinks_for : callable
        ``sinks_for(output)`` -> list of ``sink(data, stamp_ns)``, asked once: here for
        every output active now (its packet built here too, not in a tick: that takes
        imports and a walk of the message, up to 0.3 s under load), else the first time
        it is; an empty list: this set does not write it.
    """

    def __init__(self, stepper, mode: str, serialize, frame_id: str, sinks_for, outputs=OUTPUTS):
        self.st, self.mode = stepper, mode
        self._make = lambda o: o.writer(message_class(o.type_name), serialize, stepper, frame_id)
        self._sinks_for = sinks_for
        self._slots = {when: [[o, None, None] for o in outputs if o.when == when]
                       for when in (STATE, AFTER, APPLIED)}
        self.count = {STATE: 0, AFTER: 0, APPLIED: 0}   #: messages written, by when
        self.stamp = 0   #: of the last state written
        for slots in self._slots.values():
            for slot in slots:
                if slot[0].active(stepper, mode):
                    self._bind(slot)

    def _bind(self, slot) -> list:
        slot[2] = sinks = list(self._sinks_for(slot[0]))
        if sinks:
            slot[1] = self._make(slot[0])
        return sinks

    @property
    def published(self) -> int:
        """State messages written (joint_states, acceleration, torque_applied)."""
        return self.count[STATE] + self.count[APPLIED]

    def emit(self, when: str, t: int, x, a: float, M: float = math.nan, row: _Row | None = None,
             only: str | None = None) -> _Row:
        """Write every active output of ``when`` (or output ``only``) for the row (t, x, a, M); returns the row."""
        r = row if row is not None else _Row(self.st, t, x, a, M)
        st, mode = self.st, self.mode
        if when == STATE:
            self.stamp = t
        for slot in self._slots[when]:
            o, write, sinks = slot
            if (only is not None and o.key != only) or not o.active(st, mode):
                continue
            if sinks is None:   # active since (a parameter change gave the model a dead zone)
                sinks = self._bind(slot)
                write = slot[1]
            if not sinks:
                continue
            for stamp, data in write(r):
                for sink in sinks:
                    sink(data, stamp)
                self.count[when] += 1
        return r

    def emit_row(self, t: int, x, a: float, M: float) -> None:
        """Every output of one row, in the tick's order (the realtime node: rows from the loop)."""
        r = self.emit(STATE, t, x, a, M)
        self.emit(AFTER, t, x, a, M, r)
        self.emit(APPLIED, t, x, a, M, r)

    def emit_one(self, key: str, t: int) -> None:
        """Output ``key`` alone at stamp ``t`` of the current state (lockstep's /clock again)."""
        when = OUTPUT_BY_KEY[key].when
        if when == STATE:
            raise ValueError(f'{key}: a state output is written with the others')
        self.emit(when, t, self.st.x, math.nan, only=key)


class Engine:
    """Tick, requests and outputs of the simulator's loop, whichever clock mode runs it.

    Parameters
    ----------
    stepper : Stepper
    gate : CommandGate
    outputs : OutputSet
    mode : str
        'realtime', 'fast' or 'lockstep' (a lockstep tick publishes the next state).
    n_ticks : int or None
        The run's ticks (``duration``), None if open-ended.
    log : RateLimitedLog
        Verdicts of refused or clamped commands, at most once a second each.
    emit : callable
        ``emit(level, text)``: what the node's log says.

    Callbacks (attributes, each optional):

    ``before_tick(t_ns)``
        Just before tick k reads its command (inputs, held commands).
    ``record_row(t_ns, x, a, M_d)``
        The row of tick k as recorded (after the advance).
    ``on_model(request, stamp_ns, start_ns, duration_ns)``
        A parameter change took effect.
    ``on_stepped(rid, stamp_ns)``
        A :class:`~truck_drivetrain.transport.Step` request is done.
    ``on_resume()``
        The loop resumed from a pause.
    """

    def __init__(self, stepper, gate, outputs: OutputSet, mode: str, n_ticks=None, log=None, emit=None,
                 paused: bool = False):
        self.st, self.gate, self.out, self.mode = stepper, gate, outputs, mode
        self.lockstep = mode == 'lockstep'
        self.n_ticks = n_ticks
        self.log, self.emit = log, emit or (lambda level, text: None)
        self.paused = bool(paused)
        self.stopping, self.stop_reason = False, ''
        self.models = ModelCache()   # models sent before (a NewModel may name only its key)
        self.before_tick = self.record_row = self.on_model = self.on_stepped = self.on_resume = None
        self.applied = math.nan   #: the torque applied last (N·m)

    # -- commands ----------------------------------------------------------------------
    def offer(self, topic: str, value: float, stamp: int) -> None:
        """A command into the gate; a refused or clamped one is said (rate-limited)."""
        verdict = self.gate.offer(topic, value, stamp)
        if verdict.outcome == 'rejected':
            self.log.log('rejected', 'warn', f'command rejected: {verdict.reason}')
        elif verdict.outcome == 'clamped':
            self.log.log('clamped', 'warn', f'command clamped: {verdict.reason}')

    def command_at(self, t: int) -> float:
        """The torque to apply from stamp t (ns), saying once when the command timed out."""
        M_e, timed_out = self.gate.current(t)
        if timed_out:
            g = self.gate
            self.emit('warn', f'no command for {g.command_timeout:g} s (simulation time): engine torque '
                      f'back to M_emin = {g.M_emin:g} N·m until the next command')
        return M_e

    @property
    def more(self) -> bool:
        """The run has ticks left."""
        return self.n_ticks is None or self.st.k < self.n_ticks

    # -- the tick --------------------------------------------------------------------------
    def observe(self) -> None:
        """Publish the state the loop stands at (lockstep: at the start, after a reset)."""
        st = self.st
        self.publish_state(st.stamp_ns, st.x, st.acceleration(self.gate.torque))

    def publish_state(self, t: int, x, a: float) -> None:
        r = self.out.emit(STATE, t, x, a)
        self.out.emit(AFTER, t, x, a, row=r)

    def tick(self) -> None:
        """Tick k: publish x_k, a_k (fast, realtime) and the torque applied, record, advance to x_{k+1}.

        lockstep: the state x_k and a_k were published when the loop arrived at
        t_k; a_k does not depend on M_e_k (the engine torque acts on the
        flywheel, the acceleration is the wheel's: D_a[0] = 0), so the recorded
        a_k is the one the controller saw. The controller waits for x_{k+1}: it
        goes out first, the record of tick k, /clock and the torque applied after.
        """
        st, gate, out = self.st, self.gate, self.out
        t, x = st.stamp_ns, st.x    # advance() makes a new x; x stays x_k
        if self.before_tick is not None:
            self.before_tick(t)
        M_e = self.command_at(t)
        u = gate.throttle                 # read by an engine map (the HIL plant)
        M_d = st.torque_applied(M_e, u)   # delivered (the HIL plant's engine); M_e for the ideal one
        if not self.lockstep:
            a = st.acceleration(M_e)
            self.publish_state(t, x, a)
            out.emit(APPLIED, t, x, a, M_d)
            st.advance(M_e, u)
            self._record(t, x, M_e, a, M_d)
        else:
            st.advance(M_e, u)
            more = self.more
            if more:   # the torque held from t_k (a timeout is applied, and said, when t_{k+1} is ticked)
                a_next = st.acceleration(gate.torque)
                r = out.emit(STATE, st.stamp_ns, st.x, a_next)
            self._record(t, x, M_e, None, M_d)
            if more:
                out.emit(AFTER, st.stamp_ns, st.x, a_next, row=r)
            out.emit(APPLIED, t, x, math.nan, M_d)
        self.applied = M_d
        for line in st.take_log():   # the plant's own account (a shift requested under load waits, and says so)
            self.emit('info', f'plant: {line}')

    def _record(self, t: int, x, M_e: float, a, M_d: float) -> None:
        if self.record_row is None:
            return
        st = self.st
        if st.engine is not None or a is None:   # a_k as recorded: a hybrid engine's, of tick k's modes
            self.record_row(t, st.recorded_state(x), st.recorded_acceleration(M_e, x), M_d)
        else:
            self.record_row(t, x, a, M_d)

    # -- requests --------------------------------------------------------------------------
    def handle(self, req) -> None:
        """Apply one request between two ticks (transport's request types)."""
        st = self.st
        kind = type(req)
        if kind is tp.NewModel:
            t0 = time.monotonic_ns()
            cand = self.models.get(req.key) if req.candidate is None else req.candidate
            if cand is None:   # the node sent the key of a model this loop never had: its bug
                raise KeyError(f'no model for parameter set {req.key!r}')
            self.models.put(req.key, cand)
            st.apply(cand)
            if self.on_model is not None:
                self.on_model(req, st.stamp_ns, t0, time.monotonic_ns() - t0)
        elif kind is tp.Reset:
            st.reset()
            self.gate.reset(now_ns=st.stamp_ns)
            self.emit('info', f'reset to the equilibrium at {st.initial_torque:g} N·m at '
                      f't = {st.stamp_ns / 1e9:.3f} s')
            if self.lockstep:
                self.observe()
        elif kind is tp.InitialTorque:
            st.initial_torque = req.value   # used by the next ~/reset
            self.gate.initial = req.value
        elif kind is tp.GateSettings:
            self.gate.configure(**req.settings)
        elif kind is tp.Pause:
            if req.paused != self.paused:
                self.paused = req.paused
                self.emit('info', ('paused' if req.paused else 'resumed') + f' at t = {st.stamp_ns / 1e9:.3f} s')
                if not req.paused and self.on_resume is not None:
                    self.on_resume()
        elif kind is tp.Command:
            self.offer(req.topic, req.value, req.stamp)
            if self.lockstep and not self.paused:
                self.tick()
        elif kind is tp.Step:
            if self.more:
                self.tick()
            if self.on_stepped is not None:
                self.on_stepped(req.rid, st.stamp_ns)
        elif kind is tp.Stop:
            self.stopping = True
            self.stop_reason = self.stop_reason or req.reason
        else:  # pragma: no cover - a programming error in the caller
            raise TypeError(f'unknown request {req!r}')
