"""The simulator's real-time loop: stepping, command intake and publishing, with nothing beside it.

bench/bench_realtime.py measured the arrangement before this one (a loop
thread, a command thread, the executor thread and the recording writer in
one process, one GIL): at 1 kHz with a 1 kHz controller, p99 lateness
1.8-3 ms, max 120+ ms, 1.5-2 % missed deadlines. A model rebuild for a
parameter change alone holds the GIL for 25-40 ms. So here the loop runs in
a **process of its own** (``TRUCK_DRIVETRAIN_RT_LOOP=process``, the
default), which owns exactly what must be on time:

* the :class:`~truck_drivetrain.node_engine.Engine` (the same tick,
  request handler and outputs as the node's other clock modes) over its
  :class:`~truck_drivetrain.stepper.Stepper` and
  :class:`~truck_drivetrain.command_input.CommandGate`;
* the command subscriptions, taken without blocking at each tick
  (:mod:`.rclpy_adapter`; with rclpy's public API only, the loop's wait
  is an executor's ``spin_once``);
* the state publishers (pre-serialised packets).

Its node (``<name>_loop``, same namespace) is built with
``use_global_arguments=False`` on the topic names and QoS profiles the
simulator node resolved (namespace, remaps and QoS overrides included),
and has no services, parameters or timers. Everything else stays in the
simulator node's process (:class:`RtLoopHost`): parameters (validated and
built there; a new model handed over pickled, 0.2 ms to load between two
ticks, one the loop held before by its key alone: the loop keeps the last
8, a look-up and a state copy), services, /diagnostics, the recording, and
the outputs the loop does not publish itself (the HIL plant's topics,
Foxglove), made from its rows. The loop hands every row it publishes,
every command as received and every event (parameter change applied,
garbage collection) to the host through a single-producer single-consumer
ring in shared memory (:class:`~truck_drivetrain.transport.Ring`), in the
order they happened; typed requests (truck_drivetrain.transport) go the
other way over a socket pair, polled between ticks. If the host dies
(SIGKILL), the socket closes and the loop exits.

``TRUCK_DRIVETRAIN_RT_LOOP=thread`` runs the same :class:`RtLoop` in a
thread of the node's process instead (the comparison in the benchmark, and
the arrangement where a second process is not possible).

Scheduling (measured in bench/bench_realtime.py, not assumed):
``TRUCK_DRIVETRAIN_RT_PRIORITY`` (SCHED_FIFO priority of the loop, 0 =
normal scheduling) and ``TRUCK_DRIVETRAIN_RT_CPUS`` (CPU numbers the loop
is pinned to, e.g. ``1``; empty: not pinned) and
``TRUCK_DRIVETRAIN_RT_DDS_PRIORITY`` (SCHED_FIFO priority the loop process's
middleware threads inherit; default 5 below the loop's, 0: normal scheduling).
With a real-time priority the loop's process also locks its memory
(realtime.lock_memory; ``TRUCK_DRIVETRAIN_RT_MLOCK=0``: not).

Lateness of tick k (ns) is its wake time minus its deadline; a tick more
than one period late has missed its deadline: counted, run at once, never
skipped (truck_drivetrain.realtime). Units: ns for times, SI otherwise.
"""
from __future__ import annotations

import gc
import math
import mmap
import os
import platform
import resource
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import Connection

import numpy as np

from .. import transport as tp
from ..command_input import THROTTLE, TORQUE, CommandCounters, CommandGate
from ..errors import TruckDrivetrainError
from ..node_engine import OUTPUTS
from ..params import ParameterError
from ..ratelimit import RateLimitedLog
from ..realtime import (DEFAULT_SPIN_NS, DeadlineSchedule, LatenessHistogram, normal_priority,
                        lock_memory, set_timer_slack, try_realtime_priority)
from ..stepper import ModelCache
from ..transport import BYTES, COMMAND, GC, PARAMS, STATE, Ring
from . import rclpy_adapter

__all__ = ['RtLoop', 'RtLoopHost', 'loop_arrangement', 'ARRANGEMENT_ENV', 'CPUS_ENV']


class LoopSettingError(TruckDrivetrainError, ValueError):
    """A setting of the realtime loop (its environment variables) that cannot be used; says why."""

ARRANGEMENT_ENV = 'TRUCK_DRIVETRAIN_RT_LOOP'
CPUS_ENV = 'TRUCK_DRIVETRAIN_RT_CPUS'
DDS_PRIORITY_ENV = 'TRUCK_DRIVETRAIN_RT_DDS_PRIORITY'

_TOPICS = (TORQUE, THROTTLE)
_DIAG_STATUS_S = 0.1    # the loop sends its counters this often
_BYTES_WIDTH = 48       # floats a ring row holds where messages go as bytes (384 B: drivetrain/gearbox is ~250)


def _channels(spec: dict) -> list:
    """(topic, type name, how recorded, key) of each :data:`~truck_drivetrain.transport.BYTES` channel.

    The same list on both sides of the ring (from the spec): the outputs
    only the loop can write (node_engine.Output.engine_state), then the run
    inputs the loop subscribes to (a Float64 recorded as a command, as the
    other clock modes do; an Int32 as its bytes).
    """
    topics = spec['topics']
    outs = [(topics[o.key][0], o.type_name, 'bytes', o.key) for o in OUTPUTS if o.engine_state and o.key in topics]
    ins = [(topic, type_name, 'command' if type_name == 'std_msgs/msg/Float64' else 'bytes', name)
           for name, topic, type_name, _qos in spec.get('inputs', ())]
    return outs + ins


def loop_arrangement() -> str:
    """'process' or 'thread' (TRUCK_DRIVETRAIN_RT_LOOP; process where the platform allows it)."""
    text = os.environ.get(ARRANGEMENT_ENV, '').strip().lower() or 'process'
    if text not in ('process', 'thread'):
        raise LoopSettingError(f"{ARRANGEMENT_ENV} = '{text}'; expected 'process' or 'thread'")
    if text == 'process' and not process_possible():
        return 'thread'
    return text


def process_possible() -> bool:
    """The ring needs memfd (Linux) and a CPU that keeps stores in order (x86-64)."""
    return hasattr(os, 'memfd_create') and platform.machine().lower() in ('x86_64', 'amd64')


def _dds_priority_setting(loop_priority: int) -> int:
    """SCHED_FIFO priority of the loop process's middleware threads (0: normal scheduling).

    TRUCK_DRIVETRAIN_RT_DDS_PRIORITY where set, else 5 below the loop's when
    the loop has one: measured in bench/bench_realtime.py (``process-ddsfifo``
    against ``process``), normal-priority middleware threads let a tick's
    publish wait 10-25 ms for a lock one of them held while preempted.
    """
    text = os.environ.get(DDS_PRIORITY_ENV, '').strip()
    if not text:
        return max(0, int(loop_priority) - 5) if loop_priority > 5 else 0
    try:
        return max(0, min(int(text), 98))
    except ValueError:
        return 0


def _cpus_setting() -> set[int] | None:
    text = os.environ.get(CPUS_ENV, '').strip()
    if not text:
        return None
    try:
        cpus = {int(c) for c in text.replace(',', ' ').split()}
    except ValueError:
        raise LoopSettingError(f"{CPUS_ENV} = '{text}'; expected CPU numbers such as '1' or '0,1'") from None
    return cpus


# ---------------------------------------------------------------------------------------- the loop
class _Intake:
    """Commands from the two subscriptions into ``on_command(topic_index, value, received_ns)``.

    ``take`` path: every waiting message is taken at each tick without
    blocking (rclpy_adapter.take_raw). ``executor`` path (public API only):
    the subscription callbacks queue them, and the loop's waits spin the
    executor (``wait(deadline)``); in a thread of the node's process the
    node's own executor runs them.
    """

    def __init__(self, subs, msg_type, executor=None):
        # one message type for all, or one per subscription (the run inputs: Float64 or Int32)
        self.subs = subs
        self.types = list(msg_type) if isinstance(msg_type, (list, tuple)) else [msg_type] * len(subs)
        ok, self.how = rclpy_adapter.internals_available()
        self.take_path = ok
        self.executor = None if ok else executor
        self.queue: deque = deque()   # executor path: (index, bytes, received wall ns)

    def on_raw(self, index: int, data: bytes, info=None) -> None:
        self.queue.append((index, data, rclpy_adapter.received_ns(info), rclpy_adapter.message_key(info)))

    def drain(self):
        """(index, bytes, received wall ns, identity) of every command waiting now."""
        if self.take_path:
            for i, sub in enumerate(self.subs):
                while True:
                    got = rclpy_adapter.take_raw(sub, self.types[i])
                    if got is None:
                        break
                    yield (i, *got)
        q = self.queue
        while q:
            yield q.popleft()


def _publisher_count(sub) -> int:
    import rclpy.exceptions
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    try:
        return sub.get_publisher_count()
    except (rclpy.exceptions.InvalidHandle, impl.RCLError):   # destroyed, or a middleware error: unknown
        return -1


def _preemptions() -> int:
    """Involuntary context switches of the calling thread so far (0 where unknown)."""
    try:
        return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw
    except (AttributeError, OSError):
        return 0


class RtLoop:
    """The engine's ticks on time: wait for the deadline, take commands, tick, hand the row over.

    Parameters
    ----------
    engine : truck_drivetrain.node_engine.Engine
        The tick, the request handler and the outputs (the same as the other clock modes).
    intake : _Intake
    ring : Ring
    conn : multiprocessing.connection.Connection
        Requests in (truck_drivetrain.transport), replies and status out.
    """

    def __init__(self, engine, intake: _Intake, ring: Ring, conn, spin_ns=DEFAULT_SPIN_NS, scheduling='',
                 inputs: _Intake | None = None, input_specs=(), input_channel0: int = 0):
        self.eng, self.st, self.gate = engine, engine.st, engine.gate
        self.intake, self.ring, self.conn = intake, ring, conn
        # the run inputs (a clutch's engagement, the gear, ...): (name, topic, type name) per subscription,
        # handed back on BYTES channels from input_channel0 on
        self.inputs, self.input_specs, self.input_channel0 = inputs, tuple(input_specs), int(input_channel0)
        self.spin_ns = int(spin_ns)
        self.scheduling = scheduling
        self.sched = DeadlineSchedule(self.st.rate)
        self.wall_minus_mono = 0
        self.wall_at_t0 = ''
        self._gc_started = 0
        self._gc_events: deque = deque()
        self._held: deque = deque()
        self._late = self._woke = 0   # of the scheduled tick at hand (0: a ~/step)
        self._work_ns = 0
        self._switches = _preemptions()
        self._fds = [conn.fileno()]
        self._status_next = 0.0
        self._log_next = 0.0
        engine.before_tick = self._release_held
        engine.record_row = self._row
        engine.on_model = lambda req, stamp, t0, dur: ring.put(PARAMS, stamp, req.rid, t0, None, (float(dur),))
        engine.on_stepped = lambda rid, stamp: conn.send(tp.Stepped(rid, stamp))
        engine.on_resume = self._resume

    # -- garbage collection is an event the host hears about -----------------------------
    def _on_gc(self, phase, info) -> None:
        now = time.monotonic_ns()
        if phase == 'start':
            self._gc_started = now
        elif self._gc_started:
            self._gc_events.append((info.get('generation', -1), self._gc_started, now - self._gc_started))

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> tuple[str, int]:
        """Run until stopped; returns (why it stopped, exit code)."""
        code = 0
        eng, st = self.eng, self.st
        gc.callbacks.append(self._on_gc)
        try:
            set_timer_slack(1000)
            self._anchor(time.monotonic_ns() + 20_000_000)
            self._send_status()
            while not eng.stopping:
                if not eng.more:
                    eng.stopping, eng.stop_reason = True, f'duration {st.k / st.rate:g} s reached'
                    break
                if eng.paused:
                    self._take_commands()
                    self._between_ticks(wait=0.02)
                    continue
                woke = self._wait(self.sched.deadline(st.k))
                if eng.stopping:
                    break
                if woke is None:   # paused while waiting
                    continue
                self._late, self._woke = self.sched.mark(st.k, woke), woke
                self._take_commands()
                eng.tick()
                self._late = self._woke = 0
                self._work_ns = time.monotonic_ns() - woke
                self._between_ticks()
        except (EOFError, OSError, BrokenPipeError):
            eng.stopping, eng.stop_reason = True, eng.stop_reason or 'the simulator node went away'
        except Exception as exc:  # noqa: BLE001 - the host logs it and stops with exit code 1
            code = 1
            eng.stop_reason = f'error: {type(exc).__name__}: {exc}'
            eng.emit('error', f'simulation stopped: {type(exc).__name__}: {exc}')
        finally:
            gc.callbacks.remove(self._on_gc)
            eng.log.flush()
        return eng.stop_reason or 'stopped', code

    def _anchor(self, anchor_ns: int) -> None:
        self.sched.start(anchor_ns)
        self.wall_minus_mono = time.time_ns() - time.monotonic_ns()
        self.wall_at_t0 = f'{(self.wall_minus_mono + anchor_ns) / 1e9:.6f}'

    def _resume(self) -> None:
        # Resume where the clock stopped: tick k is due now, nothing is owed.
        self._anchor(time.monotonic_ns() - self.st.stamp_ns)

    def _release_held(self, t: int) -> None:
        held = self._held
        while held and held[0][2] <= t:
            index, value, stamp = held.popleft()
            if index < len(_TOPICS):
                self.eng.offer(_TOPICS[index], value, stamp)
            else:   # a run input: its message's bytes
                self._apply_input(index - len(_TOPICS), value)

    def _apply_input(self, i: int, data: bytes) -> None:
        """Hold input ``i`` from the next tick (checked by Stepper.set_input: NaN and a gear out of range refused)."""
        name, topic, type_name = self.input_specs[i]
        try:
            self.st.set_input(name, tp.value_of(type_name, data))
        except ParameterError as exc:   # the input keeps its value; said at most once a second per input
            self.eng.log.log(f'input-{name}', 'warn', f'{topic} rejected: {exc}')

    def _row(self, t: int, x, a: float, M_d: float) -> None:
        switches = _preemptions()
        self.ring.put(STATE, t, self._late, self._woke, x, (a, M_d), self._work_ns, switches - self._switches)
        self._switches = switches

    def _wait(self, deadline_ns: int) -> int | None:
        """Wait for tick k's deadline; returns the wake time (ns), None if paused meanwhile.

        The sleep is a poll of the request socket (GIL released), so a stop
        or a pause is seen at once; with rclpy's public API only it is the
        executor's ``spin_once`` instead, until 0.5 ms before the deadline
        (its wake-up costs ~0.2 ms). The last ``spin_ns`` are spun: the
        kernel wakes a sleeper tens of µs late.
        """
        spin, ex, fds, eng = self.spin_ns, self.intake.executor, self._fds, self.eng
        while not eng.stopping:
            left = deadline_ns - time.monotonic_ns() - spin
            if left <= 0:
                break
            if ex is not None and left > 600_000:
                ex.spin_once(timeout_sec=min(left - 500_000, 50_000_000) / 1e9)
            # select(): its timeout is in µs (Connection.poll's poll() rounds to whole ms,
            # measured as 0.5 ms median lateness)
            elif left > 300_000:
                if select.select(fds, (), (), min(left - 200_000, 50_000_000) / 1e9)[0]:
                    self._requests()   # a request now acts from this tick on
                    if eng.paused:
                        return None
            else:
                time.sleep(left / 1e9)
        while True:
            now = time.monotonic_ns()
            if now >= deadline_ns:
                return now

    def _requests(self) -> None:
        conn, eng = self.conn, self.eng
        while not eng.stopping and conn.poll():
            req = conn.recv()
            if type(req) is tp.Commands:
                self._take_commands(req.items)
            else:
                eng.handle(req)

    def _stamp_of(self, received_wall: int, now: int) -> int:
        # The simulation time at which the middleware received it (never before the last
        # published state; while paused, the state it acts on).
        if self.eng.paused:
            return self.st.stamp_ns
        mono = received_wall - self.wall_minus_mono if received_wall > 0 else now
        return max(self.eng.out.stamp, min(mono, now) - self.sched.anchor_ns, 0)

    def _take_commands(self, items=None) -> None:
        """Commands waiting on the loop's subscriptions (or ``items`` the node took before it ran)."""
        eng, st = self.eng, self.st
        for index, data, received_wall, _key in (self.intake.drain() if items is None else items):
            value = tp.float64_of(data)
            now = time.monotonic_ns()
            stamp = self._stamp_of(received_wall, now)
            self.ring.put(COMMAND, stamp, index, now, None, (value,))
            if stamp > st.stamp_ns or self._held:
                # It came after tick k's deadline (the tick woke late): it acts from the
                # next tick on, never on a state stamped before it arrived.
                self._held.append((index, value, stamp))
            else:
                eng.offer(_TOPICS[index], value, stamp)
        if self.inputs is not None and items is None:
            self._take_inputs()

    def _take_inputs(self) -> None:
        """The run inputs waiting, stamped and applied (or held) as the commands are; handed back as received."""
        st = self.st
        for index, data, received_wall, _key in self.inputs.drain():
            stamp = self._stamp_of(received_wall, time.monotonic_ns())
            data = bytes(data)
            self.ring.put_bytes(stamp, self.input_channel0 + index, data)
            if stamp > st.stamp_ns or self._held:
                self._held.append((len(_TOPICS) + index, data, stamp))
            else:
                self._apply_input(index, data)

    def _between_ticks(self, wait: float = 0.0) -> None:
        """Requests, GC events, status: after the tick's messages are out."""
        if self.conn.poll(wait):
            self._requests()
        while self._gc_events:
            gen, start, dur = self._gc_events.popleft()
            self.ring.put(GC, self.st.stamp_ns, gen, start, None, (float(dur),))
        if self.ring.pending:
            self.ring.flush()
        now = time.monotonic()
        if now >= self._status_next:
            self._send_status()
            if now >= self._log_next:
                self._log_next = now + 1.0
                self.eng.log.flush()

    def _send_status(self) -> None:
        self._status_next = time.monotonic() + _DIAG_STATUS_S
        g, eng = self.gate, self.eng
        c = g.snapshot()
        self.conn.send(tp.Status({
            'k': self.st.k, 'stamp_ns': self.st.stamp_ns, 'published': eng.out.published,
            'applied': eng.applied, 'mono_ns': time.monotonic_ns(),
            'counters': vars(c), 'torque': g.torque, 'timed_out': g.timed_out,
            'last_command_ns': g._last_ns, 'paused': eng.paused, 'wall_time_at_t0': self.wall_at_t0,
            'scheduling': self.scheduling, 'overruns': self.sched.overruns,
            'ring_pending': self.ring.pending,
            'sub_publishers': [_publisher_count(sub) for sub in self.intake.subs]}))


# ---------------------------------------------------------------------------------------- child side
# Each mode combination the hybrid engine meets first is discretised in the step that meets it: 10-90 ms
# on amt12 (a shift's modes, bench/bench_realtime_drivetrain.py), a missed deadline at 100 Hz. So the
# loop's process discretises every combination a run can reach before the first tick.
_PREBUILD_BYTES = 512e6   # most memory the loop's mode cache may take (amt12: 576 combinations, 46 MB)


def _warm_modes(st) -> str:
    """Discretise every mode combination the run can reach before it starts (the loop's process; says what it did).

    :meth:`~truck_drivetrain.hybrid.HybridEngine.prebuild`, from the
    gearbox's stages and synchronisers and the clutches, the cache grown to
    hold them all (they stay: a run never takes a matrix exponential). Only
    where the engine does not hold every mode from the start (more
    combinations than its cache's slots).
    """
    eng = st.engine
    if eng is None:
        return ''
    # the first Python call of each compiled function a tick's outputs read loads it (50-60 ms each)
    st.acceleration(st.initial_torque)
    if st.clutch_index is not None:
        st.clutch_state()
    if st.has_gearbox:
        st.gearbox_state()
    if eng.n_keys <= eng.slots:
        return ''
    done = eng.prebuild(grow=True, max_bytes=_PREBUILD_BYTES)
    return str(done) if done.held == done.reachable else (
        f'{done}: more than the {_PREBUILD_BYTES / 1e6:.0f} MB the loop gives its mode cache')


def _apply_scheduling(priority: int, cpus) -> str:
    parts = []
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            parts.append(f'pinned to CPU {",".join(map(str, sorted(cpus)))}')
        except (AttributeError, OSError) as exc:
            parts.append(f'not pinned ({exc})')
    ok, text = try_realtime_priority(priority)
    return ', '.join([text, *parts])


def _build_and_run(spec: dict, conn, ring: Ring, in_thread: bool, node=None, subs=None, pubs=None,
                   executor=None, intake_ref=None) -> tuple[str, int]:
    """Build the loop's side (node, publishers, subscriptions, engine) and run it."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    from rclpy.event_handler import SubscriptionEventCallbacks

    from ..node_engine import OUTPUT_BY_KEY, Engine, OutputSet, emitter, message_class
    from ..stepper import Stepper

    st = Stepper(spec['params'], spec['config'])
    warmed = _warm_modes(st)
    g = spec['gate']
    gate = CommandGate(g['M_emin'], g['M_emax'], tuple(g['torque_limits']), g['command_timeout'],
                       g['initial'])
    owned = node is None
    if owned:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions
        from rclpy.event_handler import PublisherEventCallbacks
        ctx = Context()
        dds_priority = _dds_priority_setting(spec['rt_priority'])
        if dds_priority > 0:
            # The middleware's threads start with the context and inherit this policy: at
            # SCHED_FIFO just below the loop, no normal task can preempt one of them while it
            # holds a lock the loop's publish waits for.
            try_realtime_priority(dds_priority)
        rclpy.init(args=[], context=ctx, domain_id=spec['domain_id'],
                   signal_handler_options=SignalHandlerOptions.NO)
        node = Node(spec['node_name'], namespace=spec['namespace'], context=ctx,
                    use_global_arguments=False, start_parameter_services=False,
                    enable_rosout=True)
        t = spec['topics']
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        # the node's outputs the loop publishes on time (node_engine.Output.in_loop), as the node resolved them
        pubs = {key: node.create_publisher(message_class(OUTPUT_BY_KEY[key].type_name), name,
                                           rclpy_adapter.qos_from_dict(qos), event_callbacks=quiet)
                for key, (name, qos) in t.items() if key in OUTPUT_BY_KEY}
        public = rclpy_adapter.public_only()
        subs = []
        intake_ref = []
        for i, key in enumerate(('torque_cmd', 'throttle_cmd')):
            cb = (lambda data, info, i=i: intake_ref[0].on_raw(i, data, info))
            subs.append(node.create_subscription(
                Float64, t[key][0], cb, rclpy_adapter.qos_from_dict(t[key][1]), raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
        if public:
            from rclpy.executors import SingleThreadedExecutor
            executor = SingleThreadedExecutor(context=ctx)
            executor.add_node(node)
        intake = _Intake(subs, Float64, executor)
        intake_ref.append(intake)
    else:
        intake = _Intake(subs, Float64, None)   # executor path: the node's own executor feeds it
        intake_ref.append(intake)
    channels = _channels(spec)
    n_out = len(channels) - len(spec.get('inputs', ()))   # the outputs' channels come first
    inputs, input_specs = None, []
    if spec.get('inputs'):
        if not owned:   # the node refuses this before it starts the loop (simulator.py)
            raise LoopSettingError('the run inputs of a switching element are taken in the loop\'s own process only')
        # the run inputs (node_engine.model_inputs, as the node resolved them): taken before each tick
        input_subs, types, input_ref = [], [], []
        for i, (name, topic, type_name, qos) in enumerate(spec['inputs']):
            cls = message_class(type_name)
            cb = (lambda data, info, i=i: input_ref[0].on_raw(i, data, info))
            input_subs.append(node.create_subscription(
                cls, topic, cb, rclpy_adapter.qos_from_dict(qos), raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
            types.append(cls)
            input_specs.append((name, topic, type_name))
        inputs = _Intake(input_subs, types, executor)
        input_ref.append(inputs)
    emit = emitter(node.get_logger())
    channel_of = {c[3]: i for i, c in enumerate(channels[:n_out])}

    def sinks_for(o):
        pub = pubs.get(o.key) if o.in_loop else None
        if pub is None:
            return []
        sinks = [lambda data, stamp, publish=pub.publish: publish(data)]
        if o.engine_state:   # the node records the very bytes published (only this engine can write them)
            sinks.append(lambda data, stamp, ch=channel_of[o.key]: ring.put_bytes(stamp, ch, data))
        return sinks
    outputs = OutputSet(st, 'realtime', serialize_message, spec['frame_id'], sinks_for)
    engine = Engine(st, gate, outputs, 'realtime', spec['n_ticks'], RateLimitedLog(emit, 1.0), emit,
                    paused=spec['paused'])

    scheduling = _apply_scheduling(spec['rt_priority'], spec['cpus'])
    if owned:
        dds = _dds_priority_setting(spec['rt_priority'])
        scheduling += f', middleware threads SCHED_FIFO {dds}' if dds else ', middleware threads normal'
        if spec['rt_priority'] > 0:
            scheduling += ', ' + lock_memory()[1]   # its own process: the node's memory is not locked
    where = f'thread of pid {os.getpid()}' if in_thread else f'process pid {os.getpid()}'
    scheduling = f'{where}, {scheduling}, commands: {intake.how if intake.take_path else "executor (public API)"}'
    loop = RtLoop(engine, intake, ring, conn, spin_ns=spec['spin_ns'], scheduling=scheduling,
                  inputs=inputs, input_specs=input_specs, input_channel0=n_out)
    emit('info', f'real-time loop: {scheduling}')
    if warmed:
        emit('info', f'real-time loop: {warmed}')
    if not in_thread:
        # Everything built so far lives as long as the process: frozen, the
        # collector never walks it again (a full collection of it took 45 ms).
        gc.collect()
        gc.freeze()
    conn.send(tp.Ready(scheduling))
    try:
        reason, code = loop.run()
    finally:
        if in_thread:
            normal_priority()
    if owned:
        import rclpy.exceptions
        from rclpy.duration import Duration
        from rclpy.impl.implementation_singleton import rclpy_implementation as impl
        for p in pubs.values():   # reliable subscribers get the last states before we go
            try:
                p.wait_for_all_acked(Duration(nanoseconds=100_000_000))
            except (rclpy.exceptions.InvalidHandle, impl.RCLError):   # shutting down: nobody to wait for
                pass
    try:
        conn.send(tp.Finished(reason, code, outputs.published, st.k))
    except OSError:
        pass
    if owned:
        try:
            if executor is not None:
                executor.shutdown(0.1)
            node.destroy_node()
            rclpy.try_shutdown(context=node.context)
        except Exception:  # noqa: BLE001 - the process ends anyway
            pass
    return reason, code


def _child_main(argv) -> int:
    """Entry of the loop's process: ``python -m truck_drivetrain.nodes.rt_loop SOCKET_FD RING_FD``."""
    # The simulator node decides when to stop; a Ctrl-C to the process group is its to handle.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(int(argv[0]))
    fd = int(argv[1])
    # While the node still sets itself up: the imports (rclpy, the compiled model) take seconds.
    import rclpy  # noqa: F401
    from .. import node_engine, stepper  # noqa: F401
    from ..integrators import Integrator  # noqa: F401
    try:
        spec = conn.recv()
    except (EOFError, OSError):
        return 0   # the node never started the run (bad parameters): nothing to say
    mm = mmap.mmap(fd, Ring.nbytes(spec['capacity'], spec['width']))
    ring = Ring(mm, spec['capacity'], spec['width'])
    try:
        _, code = _build_and_run(spec, conn, ring, in_thread=False)
    except Exception as exc:  # noqa: BLE001 - said to the host, which stops with it
        try:
            conn.send(tp.Finished(f'error: the real-time loop could not start: {type(exc).__name__}: {exc}', 1))
        except OSError:
            pass
        code = 1
    return code


# ---------------------------------------------------------------------------------------- host side
class RtLoopHost:
    """The simulator node's end of the real-time loop: start it, talk to it, record what it did.

    Built early (``RtLoopHost(n_joints, rate, arrangement)``: for 'process'
    the loop's process starts at once and imports what it needs while the
    node sets itself up), then :meth:`start` hands it the run.

    Parameters
    ----------
    n_joints : int
        Coordinates of the model (a row holds 2·n_joints + 2 values).
    rate : float
        Publish rate, Hz (a tick more than 1/rate late missed its deadline).
    arrangement : 'process' or 'thread'
    """

    def __init__(self, n_joints: int, rate: float, arrangement: str = 'process', message_bytes: bool = False):
        self.arrangement = arrangement
        self.n2 = 2 * int(n_joints)   # a state row: x (2n), acceleration, torque
        # message_bytes: rows carry messages as bytes too (transport.BYTES: a clutch or gearbox, run inputs)
        self.width = width = max(self.n2 + 2, _BYTES_WIDTH if message_bytes else 0)
        self.channels: list = []
        self.capacity = capacity = 1 << 15   # 16 s at 1 kHz with a 1 kHz controller
        self.period_ns = 1e9 / rate
        self.histogram = LatenessHistogram()
        self.window = LatenessHistogram()
        self.overruns = 0
        self.window_overruns = 0
        self.status: dict = {}
        self.scheduling = ''
        self.finished = threading.Event()
        self.stop_reason = ''
        self.exit_code = 0
        self.published_final = None
        self.longest = (0, 0, 0)          # lateness ns, wake ns, stamp ns of the longest stall
        self.longest_with = 'nothing yet'
        self._longest_loop = (0, 0)       # the previous tick's work ns, preemptions
        self._events: deque = deque(maxlen=512)   # (start ns, end ns, what) of recent happenings
        self._changes: dict = {}          # request id -> the parameters set (for /parameter_events)
        self._loop_models = ModelCache()  # the keys of the models the loop holds, in its order
        self._next_id = 0
        self._waiters = tp.Waiters()
        self._send_lock = threading.Lock()
        self._ready = threading.Event()
        self._proc = None
        self._thread = None
        self._reader = None
        self._intake_ref: list = []
        self._early: list | None = []
        self.on_states = None         # on_states(stamps, q, qd, acc, tq): each block of rows
        self.rows = 0
        self.records = None
        nbytes = Ring.nbytes(capacity, width)
        a, b = socket.socketpair()
        self.conn = Connection(os.dup(a.fileno()))
        a.close()
        if arrangement == 'process':
            self._fd = os.memfd_create('truck_drivetrain_rt_ring')
            os.ftruncate(self._fd, nbytes)
            self._mm = mmap.mmap(self._fd, nbytes)
            child_fd = os.dup(b.fileno())
            b.close()
            self._proc = subprocess.Popen(
                [sys.executable, '-m', 'truck_drivetrain.nodes.rt_loop', str(child_fd), str(self._fd)],
                pass_fds=(child_fd, self._fd))
            os.close(child_fd)
            self._child_conn = None
        else:
            self._fd = None
            self._mm = bytearray(nbytes)
            self._child_conn = Connection(os.dup(b.fileno()))
            b.close()
        self.ring = Ring(self._mm, capacity, width)
        gc.callbacks.append(self._on_gc)
        self._gc_t = 0

    def _on_gc(self, phase, info) -> None:
        now = time.monotonic_ns()
        if phase == 'start':
            self._gc_t = now
        elif self._gc_t:
            self._events.append((self._gc_t, now, f'garbage collection in the node process '
                                 f'(generation {info.get("generation")}, {(now - self._gc_t) / 1e6:.1f} ms)'))

    # -- life cycle ----------------------------------------------------------------------
    def start(self, spec: dict, records, parameter_event, command_topics, thread_parts=None,
              on_finished=None, logger=None, timeout: float = 60.0) -> None:
        """Hand the loop its run and wait until it runs (its first tick is 20 ms later).

        ``spec``: what the loop builds from (SimulatorNode._start_rt): params,
        config, gate settings, topics with QoS, frame id, node name and
        namespace, domain id, priority, CPUs, start paused, n_ticks.
        ``records``: the RecordQueue rows and commands go to (or None);
        ``parameter_event(changes, stamp_ns)``: the message recorded on
        /parameter_events when a change took effect; ``command_topics``: the
        names the commands are recorded under; ``thread_parts``: for
        'thread', the node, publishers and subscriptions to use;
        ``on_finished(reason, exit_code)``, called from the reader thread.
        """
        self.spec = {**spec, 'width': self.width, 'capacity': self.capacity}
        self.channels = _channels(self.spec)
        self.records = records
        self.parameter_event = parameter_event
        self.command_topics = tuple(command_topics)
        self.on_finished = on_finished or (lambda reason, code: None)
        self.emit = logger or (lambda level, text: None)
        if self._proc is not None:
            self.send_spec()
        else:
            with self._send_lock:
                early, self._early = self._early, None
                for req in early:
                    self.conn.send(req)
            self._thread = threading.Thread(
                target=self._run_thread, args=(self._child_conn, thread_parts or {}), name='sim-loop',
                daemon=True)
            self._thread.start()
        self._reader = threading.Thread(target=self._read, name='rt-reader', daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.05):
            if self.finished.is_set():
                raise RuntimeError(f'the real-time loop did not start: {self.stop_reason}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'the real-time loop did not start within {timeout:g} s')

    def send_spec(self) -> None:
        with self._send_lock:
            self.conn.send(self.spec)
            for req in self._early:   # requests made before the run was handed over
                self.conn.send(req)
            self._early = None

    def _run_thread(self, conn, parts) -> None:
        try:
            _build_and_run(self.spec, conn, self.ring, in_thread=True, node=parts['node'],
                           subs=parts['subs'], pubs=parts['pubs'], intake_ref=self._intake_ref)
        except Exception as exc:  # noqa: BLE001 - said to the host
            conn.send(tp.Finished(f'error: {type(exc).__name__}: {exc}', 1))

    def on_raw_command(self, index: int, data: bytes, info=None) -> None:
        """Public API only: the node's executor hands in a command from its own subscriptions."""
        if self._intake_ref:      # thread: the loop's intake takes it
            self._intake_ref[0].on_raw(index, data, info)

    def send(self, req) -> None:
        """A request (truck_drivetrain.transport) to the loop, applied between two ticks."""
        with self._send_lock:
            if self._early is not None:
                self._early.append(req)
                return
            try:
                self.conn.send(req)
            except OSError:
                pass   # the loop is gone; finished says why

    def apply_parameters(self, req: tp.NewModel) -> None:
        """Hand a validated, built model to the loop; recorded when it takes effect.

        A parameter set the loop holds already goes by its key alone: the loop
        unpickles nothing and builds nothing (bench_realtime's process-load
        alternates two values of c_s every 100 ms).
        """
        with self._send_lock:
            self._next_id += 1
            rid = self._next_id
            self._changes[rid] = dict(req.changes or {})
            known = req.key in self._loop_models
            self._loop_models.put(req.key, True)   # as the loop's own cache does, in the same order
        self.send(tp.NewModel(rid, req.key, None if known else req.candidate))

    def step(self, timeout: float = 5.0) -> int | None:
        """One tick while paused; the stamp it advanced to, or None."""
        rid = self._waiters.new()
        self.send(tp.Step(rid))
        return self._waiters.wait(rid, timeout)

    def stop(self, reason: str, timeout: float = 1.5) -> None:
        """Ask the loop to stop; wait for it and for its last rows to be handed over."""
        self.send(tp.Stop(reason))
        self.finished.wait(timeout)
        if self._proc is not None:
            try:
                self._proc.wait(max(0.1, timeout / 2))
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(2)
        if self._thread is not None:
            self._thread.join(timeout)
        if self._reader is not None:
            self._reader.join(timeout)
        self._drain()
        if self.ring.pending:   # thread arrangement: rows that found the ring full
            self.ring.flush()
            self._drain()

    # -- the reader thread ----------------------------------------------------------------
    def _read(self) -> None:
        conn = self.conn
        try:
            while not self.finished.is_set():
                if conn.poll(0.02):
                    while conn.poll():
                        self._reply(conn.recv())
                self._drain()
                if self._proc is not None and self._proc.poll() is not None and not self.finished.is_set():
                    # what it said just before it exited (its Finished at the run's end) is still
                    # in the pipe: the exit can be seen between the poll above and this one
                    try:
                        while conn.poll():
                            self._reply(conn.recv())
                    except EOFError:
                        pass
                    self._drain()
                    if not self.finished.is_set():
                        self._finish(f'error: the real-time loop process exited with {self._proc.returncode}', 1)
        except (EOFError, OSError):
            if not self.finished.is_set():
                self._finish('error: the real-time loop went away', 1)
        except Exception as exc:  # noqa: BLE001 - the node stops with it
            self._finish(f'error: recording the real-time loop failed: {type(exc).__name__}: {exc}', 1)

    def _reply(self, msg) -> None:
        kind = type(msg)
        if kind is tp.Status:
            self.status = msg.values
            self.scheduling = msg.values.get('scheduling', self.scheduling)
        elif kind is tp.Ready:
            self.scheduling = msg.scheduling
            self._ready.set()
        elif kind is tp.Stepped:
            self._drain()   # the stepped row first, so the caller sees it recorded
            self._waiters.done(msg.rid, msg.stamp)
        elif kind is tp.Finished:
            self._drain()
            self.published_final = msg.published
            self.status = {**self.status, 'published': msg.published, 'k': msg.k}
            self._finish(msg.reason, msg.code)

    def _finish(self, reason: str, code: int) -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self.exit_code = max(self.exit_code, code)
        self.finished.set()
        self.on_finished(reason, code)

    def _drain(self) -> None:
        got = self.ring.take()
        if got is None:
            return
        ints, floats = got
        rec = self.records
        kinds = ints[:, 0]
        n2 = self.n2
        # Consecutive state rows go to the writer as one block; the rest in their place.
        i, count = 0, len(kinds)
        while i < count:
            kind = kinds[i]
            if kind == STATE:
                j = i
                while j < count and kinds[j] == STATE:
                    j += 1
                self._lateness(ints[i:j])
                n = n2 // 2
                if rec is not None:
                    rec.put_state_block(ints[i:j, 1], floats[i:j, :n], floats[i:j, n:n2], floats[i:j, n2],
                                        floats[i:j, n2 + 1])
                if self.on_states is not None:
                    self.on_states(ints[i:j, 1], floats[i:j, :n], floats[i:j, n:n2], floats[i:j, n2],
                                   floats[i:j, n2 + 1])
                self.rows += j - i
                i = j
                continue
            row, vals = ints[i], floats[i]
            if kind == COMMAND:
                if rec is not None:
                    rec.put_command(self.command_topics[int(row[2])], int(row[1]), float(vals[0]))
            elif kind == PARAMS:
                changes = self._changes.pop(int(row[2]), None)
                start, dur = int(row[3]), int(vals[0])
                self._events.append((start, start + dur, f'parameter change ({dur / 1e6:.2f} ms to apply)'))
                if rec is not None and changes is not None:
                    rec.put_message('/parameter_events', self.parameter_event(changes, int(row[1])), int(row[1]))
            elif kind == BYTES:
                topic, type_name, how, _key = self.channels[int(row[2])]
                if rec is not None:
                    data = Ring.row_bytes(row, vals)
                    if how == 'command':
                        rec.put_command(topic, int(row[1]), tp.value_of(type_name, data))
                    else:
                        rec.put_serialized(topic, type_name, int(row[1]), data)
            elif kind == GC:
                start, dur = int(row[3]), int(vals[0])
                self._events.append((start, start + dur, f'garbage collection in the loop (generation '
                                     f'{int(row[2])}, {dur / 1e6:.2f} ms)'))
            i += 1

    def _lateness(self, ints: np.ndarray) -> None:
        late = ints[:, 2]
        self.histogram.add_many(late)
        self.window.add_many(late)
        over = int(np.count_nonzero(late > self.period_ns))
        self.overruns += over
        self.window_overruns += over
        j = int(np.argmax(late))
        if late[j] > self.longest[0]:
            self.longest = (int(late[j]), int(ints[j, 3]), int(ints[j, 1]))
            self._longest_loop = (int(ints[j, 4]), int(ints[j, 5]))
            self.longest_with = None   # worked out when asked (the events may still come)

    def note(self, start_ns: int, end_ns: int, what: str) -> None:
        """Something that happened in the node's process (a recording flush, ...)."""
        self._events.append((start_ns, end_ns, what))

    def coincided_with(self) -> str:
        """What overlapped the longest stall, as far as anyone saw."""
        if self.longest_with is None:
            late, woke, _ = self.longest
            lo, hi = woke - late - 2_000_000, woke
            kinds: dict = {}
            for s, e, what in list(self._events):
                if s <= hi and e >= lo:
                    kind = what.split(' (')[0]
                    kinds[kind] = kinds.get(kind, 0) + 1
            hits = [k if n == 1 else f'{k} x{n}' for k, n in kinds.items()]
            work, preempted = self._longest_loop
            if work > self.period_ns:
                hits.append(f'the tick before took {work / 1e6:.2f} ms')
            if preempted:
                hits.append(f'the loop was preempted ({preempted} involuntary context switch'
                            f'{"es" if preempted > 1 else ""})')
            self.longest_with = '; '.join(hits) if hits else 'nothing the node saw'
        return self.longest_with

    # -- what /diagnostics shows -----------------------------------------------------------
    def diagnostic_values(self) -> dict:
        win, win_over = self.window, self.window_overruns
        self.window, self.window_overruns = LatenessHistogram(), 0
        tot = self.histogram
        ms = lambda ns: f'{ns / 1e6:.4f}'  # noqa: E731
        late, _, stamp = self.longest
        st = self.status
        return {
            'step_overruns': str(self.overruns),
            'missed_deadlines': str(self.overruns),
            'step_overruns_last_period': str(win_over),
            'late_step_p50_ms': ms(win.percentile(50)),
            'late_step_p99_ms': ms(win.percentile(99)),
            'late_step_p999_ms': ms(win.percentile(99.9)),
            'late_step_max_ms': ms(win.max_ns) if win.count else 'nan',
            'late_step_p50_total_ms': ms(tot.percentile(50)),
            'late_step_p99_total_ms': ms(tot.percentile(99)),
            'late_step_p999_total_ms': ms(tot.percentile(99.9)),
            'late_step_max_total_ms': ms(tot.max_ns) if tot.count else 'nan',
            'longest_stall_ms': ms(late),
            'longest_stall_at_sim_s': f'{stamp / 1e9:.6f}',
            'longest_stall_coincided_with': self.coincided_with() if tot.count else 'nothing yet',
            'wall_time_at_t0': st.get('wall_time_at_t0', ''),
            'loop_scheduling': self.scheduling,
            'loop_arrangement': self.arrangement,
            'loop_ring_backlog': str(self.ring.backlog + int(st.get('ring_pending', 0))),
        }, win_over

    def discard(self) -> None:
        """Let go of the loop (its process ends: it sees the socket close)."""
        self.close()
        if self._proc is not None and self._proc.poll() is None:
            try:
                self._proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(2.0)

    def gate_view(self) -> 'RemoteGate':
        return RemoteGate(self.status)

    def close(self) -> None:
        try:
            gc.callbacks.remove(self._on_gc)
        except ValueError:
            pass
        try:
            self.conn.close()
        except OSError:
            pass


class RemoteGate:
    """The loop's command gate as its last status showed it (for /diagnostics)."""

    def __init__(self, status: dict):
        self._s = status

    def snapshot(self) -> CommandCounters:
        return CommandCounters(**self._s.get('counters', {}))

    def age_s(self, now_ns: int) -> float:
        last = self._s.get('last_command_ns')
        return math.inf if last is None else max(0, now_ns - last) / 1e9

    @property
    def timed_out(self) -> bool:
        return bool(self._s.get('timed_out', False))

    @property
    def torque(self) -> float:
        return float(self._s.get('torque', math.nan))


if __name__ == '__main__':
    sys.exit(_child_main(sys.argv[1:]))
