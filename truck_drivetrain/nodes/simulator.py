"""The ROS 2 simulator node ``truck_drivetrain_sim`` (executable ``simulator``).

shared/INTERFACE.md, "Simulator node", is the contract: it subscribes to
``engine/torque`` and ``engine/throttle`` (std_msgs/Float64), publishes
``drivetrain/joint_states``, ``vehicle/acceleration``,
``engine/torque_applied``, ``/clock`` (fast and lockstep modes) and
``/diagnostics``, offers ``~/reset``, ``~/pause``, ``~/step``, and records
its run to MCAP inside the process (nothing lost to QoS).

A thin layer: the physics is truck_drivetrain.stepper (model, integrator,
parameter swaps), commands go through truck_drivetrain.command_input,
deadlines and lateness are truck_drivetrain.realtime, the file is written
by truck_drivetrain.record_queue in front of truck_drivetrain.recording.

Arrangement. In ``realtime`` mode the loop (stepping, command intake,
publishing) runs in a process of its own, nodes/rt_loop.py, beside nothing
that could hold it up; this node keeps parameters (validated and built
here, handed over ready), services, /diagnostics and the recording, fed
through a shared-memory ring (bench/bench_realtime.py has the numbers, and
the in-process alternatives they were measured against). In ``fast`` the
loop is a thread of this node and the commands have a thread of their own
blocked on a wait set (nodes/rclpy_adapter.py). In ``lockstep`` the loop
thread waits itself, on the command subscriptions and a guard condition
that requests (services, parameters) trigger: from command to published
state nothing changes threads (bench/bench_lockstep.py). With rclpy's
public API only, the executor serves the commands in both. Services and
parameters run in a SingleThreadedExecutor, the MCAP writer in
truck_drivetrain.record_queue.

Time. Every message is stamped with simulation time: t_k = k/publish_rate,
from 0 at the first state, in every clock mode (so a node run and an offline
``truck-drivetrain simulate`` run carry the same stamps). In ``realtime`` the
simulation clock runs with the wall clock from the start of the loop; the
wall time at t = 0 is in /diagnostics (``wall_time_at_t0``). Command stamps
in the recording: in ``realtime``, the simulation time the wall clock stood
at when the command arrived; in ``fast`` and ``lockstep``, the stamp of the
state the command will act on (never the wall clock, so lockstep runs are
reproducible to the bit).
"""
from __future__ import annotations

import gc
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime
from pathlib import Path

import numpy as np
import rclpy
import rclpy.exceptions
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterEvent, SetParametersResult
from rclpy.callback_groups import CallbackGroup
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.guard_condition import GuardCondition
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions, QoSPolicyKind
from rclpy.serialization import serialize_message
from rclpy.subscription import Subscription
from std_msgs.msg import Float64, Int32
from std_srvs.srv import SetBool, Trigger

from ..command_input import THROTTLE, TORQUE, CommandGate, validate_torque_limits
from ..integrators import UnstableStepError
from ..params import DRIVELINE_SPECS, PARAM_SPECS, SPEC_BY_NAME, NodeParameter, ParameterError, Params, node_parameters, validate_value
from ..ratelimit import RateLimitedLog
from ..realtime import DEFAULT_RT_PRIORITY, DEFAULT_SPIN_NS, keep_process_off, set_timer_slack
from ..record_queue import RecordQueue
from ..node_engine import INPUT_TOPICS as NE_INPUT_TOPICS
from ..node_engine import OUTPUTS, Engine, Output, OutputSet, emitter, message_class, model_inputs
from ..stepper import NodeConfig, Stepper
from .. import transport as tp
from . import rclpy_adapter
from ._main import run_node
from ._node_params import as_declared
from ._plant_io import plant_values
from .rt_loop import ARRANGEMENT_ENV, RtLoopHost, loop_arrangement

__all__ = ['NODE_NAME', 'SimulatorNode', 'main', 'RUN_PARAMETERS']

NODE_NAME = 'truck_drivetrain_sim'
FRAME_ID = 'base_link'
DIAGNOSTICS_PERIOD_S = 1.0
_DRAIN_MAX = 2000   # commands taken per wake-up, at most

#: The run inputs whose topic is not ``<input>/command`` (Float64): (topic, message class); one list,
#: node_engine.INPUT_TOPICS (the realtime loop's process subscribes from it too).
INPUT_TOPICS = {name: (topic, message_class(type_name)) for name, (topic, type_name) in NE_INPUT_TOPICS.items()}


def _input_type(name: str):
    return INPUT_TOPICS.get(name, (None, Float64))[1]


_int32_of = tp.int32_of

# Run parameters (shared/INTERFACE.md): name -> (default, description with unit,
# read_only, floating-point range or None, additional constraints).
# 'initial_torque' and 'torque_limits' defaults depend on M_emin/M_emax (None here).
_INF = math.inf
RUN_PARAMETERS = {
    'model': ('paper', "model variant: 'paper' (the paper's model; the driveline is tied to ground "
              "by the tooth springs) or 'series' (a driveline that rolls)", True, None,
              'one of: paper, series'),
    'integrator': ('exact', "integration method: 'exact' (matrix exponential, stable at any step), "
                   "'rk4' or 'kutta-merson' (fixed step; refused if the step is unstable)", True, None,
                   'one of: exact, rk4, kutta-merson'),
    'step': (0.001, 'internal fixed integration step [s]', True, (0.0, 1.0), ''),
    'publish_rate': (100.0, 'publish and record rate [Hz]; 1/(step*publish_rate) must be a whole '
                     'number', True, (0.0, 1e6), 'a whole number of steps per publish period'),
    'clock_mode': ('realtime', "'realtime' (wall clock), 'fast' (as fast as it can, publishing /clock), "
                   "'lockstep' (one publish period per command received or per ~/step call, "
                   "publishing /clock)", True, None, 'one of: realtime, fast, lockstep'),
    'initial_torque': (None, 'engine torque of the starting equilibrium and of ~/reset [N·m]; '
                       'default M_emin', False, None, ''),
    'command_timeout': (0.0, 'seconds of simulation time without a command after which the torque '
                        'returns to M_emin [s]; 0 disables', False, (0.0, _INF), ''),
    'torque_limits': (None, 'clamp range [low, high] for engine/torque commands [N·m]; default '
                      '[0, M_emax]', False, None, 'two finite numbers, low <= high'),
    'record_path': ('', 'MCAP file to record the run to (an existing directory: a timestamped file '
                    'in it); empty: no recording', True, None, 'the file must not exist yet'),
    'duration': (0.0, 'simulated time after which the node stops by itself [s]; 0 runs until '
                 'stopped', True, (0.0, _INF), 'a whole number of publish periods'),
    'start_at_rest': (False, 'start from x = 0 (the paper\'s start-up transient) instead of the '
                      'static equilibrium at initial_torque', True, None, ''),
    'initial_speed': (0.0, "vehicle speed at t = 0 and after ~/reset [m/s]; 'series' only. At rest "
                      '(0) the rolling resistance appears as the truck starts and rings the shuffle '
                      'mode; a rolling start (e.g. 1 m/s) has none', True, (-100.0, 100.0), ''),
    'initial_state': ([], 'the state at t = 0 and after ~/reset, angles [rad] then speeds [rad/s] of every '
                      'joint, for a model with switching elements (friction clutches); [] starts at the '
                      'equilibrium', True, None, 'empty, or 2 values per joint'),
}


# Start gating and live view (shared/INTERFACE.md, "Additions"): name -> (default,
# description with unit, integer range or None). Read-only; kept apart from
# RUN_PARAMETERS, which describe the simulated run itself (and go into the Run of the NodeConfig).
START_PARAMETERS = {
    'start_paused': (False, "the loop waits for ~/pause (false) before its first step "
                     "(simulator_managed: before its first step after activate)", None),
    'wait_for_subscribers': (0, "'fast' and 'lockstep': wait until this many subscribers match "
                             'vehicle/acceleration before the first step (a late use_sim_time '
                             'node then gets /clock from t = 0); 0: start at once', (0, 10_000)),
    'pair_inputs': ('', "'lockstep': the inputs (comma-separated names: clutch, gear, brake, grade; 'all': "
                    'every one the model takes) of which each tick takes exactly one message beside its '
                    'torque command, waiting for the set to be complete (DDS keeps no order across '
                    'topics); empty: inputs are taken as they come, just before a tick', None),
    'foxglove_port': (0, 'TCP port of a Foxglove WebSocket server serving every published topic '
                      'live (ros2msg schemas, cdr); 0: no server', (0, 65535)),
    'foxglove_host': ('127.0.0.1', 'address the Foxglove server listens on (0.0.0.0: every '
                      'interface)', None),
}

#: The QoS policies the standard ``qos_overrides.<topic>.<publisher|subscription>.<policy>``
#: parameters may set on the command subscriptions and the state publishers.
QOS_OVERRIDES = QoSOverridingOptions(policy_kinds=(
    QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY))

def _run_parameter(name, default, description, read_only, rng, constraints) -> NodeParameter:
    # RUN_PARAMETERS/START_PARAMETERS entries as the plain data the model's come as (params.py)
    kind = {str: 'string', bool: 'bool', float: 'double', int: 'integer', list: 'double_array'}[type(default)]
    # rclpy types an empty list default as bytes: initial_state's [] needs dynamic typing
    return NodeParameter(name, kind, default, description, read_only, rng, constraints,
                         dynamic_typing=kind == 'double_array' and not default)


def _descriptor(d: NodeParameter) -> ParameterDescriptor:
    """The rclpy descriptor of a parameter's plain data (params.NodeParameter)."""
    out = ParameterDescriptor(
        name=d.name, type=Parameter.Type.NOT_SET.value if d.dynamic_typing else Parameter.Type[d.type.upper()].value,
        description=d.description, read_only=d.read_only, additional_constraints=d.constraints,
        dynamic_typing=d.dynamic_typing)
    if d.range is not None and d.type == 'double':
        out.floating_point_range = [FloatingPointRange(from_value=d.range[0], to_value=d.range[1], step=0.0)]
    elif d.range is not None and d.type == 'integer':
        out.integer_range = [IntegerRange(from_value=d.range[0], to_value=d.range[1], step=1)]
    return out


def _coerced(p: Parameter, d: NodeParameter) -> Parameter:
    """``p`` as the parameter ``d`` is declared (params.coerce): an integer for a double, and so on."""
    return as_declared(p, Parameter.Type[d.type.upper()])


class _OwnThread(CallbackGroup):
    """Entities the node serves from its own thread: the executor never takes them."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


def _offered_qos(q: QoSProfile) -> dict:
    """A publisher's QoS as rosbag2's offered_qos_profiles keys (history, depth, reliability, durability)."""
    return {'history': 'keep_all' if q.history == HistoryPolicy.KEEP_ALL else 'keep_last',
            'depth': int(q.depth),
            'reliability': 'reliable' if q.reliability == ReliabilityPolicy.RELIABLE else 'best_effort',
            'durability': ('transient_local' if q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                           else 'volatile')}


def _stamp(msg_stamp, t_ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(t_ns), 1_000_000_000)


def _resolve_record_path(path: str) -> Path | None:
    if not path:
        return None
    p = Path(path).expanduser()
    if p.is_dir() or path.endswith(os.sep):
        p.mkdir(parents=True, exist_ok=True)
        p = p / f'{NODE_NAME}_{datetime.now():%Y%m%d-%H%M%S}.mcap'
    if p.exists():
        raise ParameterError(f"record_path = '{path}' already exists; expected a new file "
                             '(a recording is never overwritten)')
    if not p.parent.is_dir():
        raise ParameterError(f"record_path = '{path}': directory {p.parent} does not exist")
    return p


class SimulatorNode(Node):
    """The truck drivetrain simulator (see the module docstring and shared/INTERFACE.md).

    Parameters
    ----------
    context : rclpy.context.Context, optional
    **kwargs
        Passed to :class:`rclpy.node.Node` (``namespace``, ``parameter_overrides``, ...).

    Raises
    ------
    ParameterError, UnstableStepError
        For a parameter set that cannot run; the message names the parameter,
        the value and what was expected.
    """

    #: Build the model, the interfaces and the recording in __init__ (the plain
    #: node); the lifecycle node (simulator_managed) builds them at configure.
    _BUILD_AT_INIT = True

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self._declare_parameters()
        self.stepper: Stepper | None = None   # None until built (lifecycle: unconfigured)
        self.records: RecordQueue | None = None
        self.live = None                      # the Foxglove server (foxglove_port > 0)
        self._staged = None                   # candidate between on-set and post-set
        self._log = RateLimitedLog(self._emit_log, 1.0)
        self._entities = []                   # publishers, subscriptions, services (to tear down)
        if self._BUILD_AT_INIT:
            self._build()
        self.add_pre_set_parameters_callback(self._coerce_numbers)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._post_set_parameters)

    def _build(self) -> None:
        """Model, command gate, loop state, publishers/subscriptions/services, recording.

        What the plain node does in ``__init__`` and the lifecycle node at
        configure. Raises ParameterError / UnstableStepError / OSError for a
        parameter set that cannot run.
        """
        params, config = self._read_parameters()
        self.config = config
        self.stepper = Stepper(params, config)
        self.mode = config.clock_mode
        self.n_ticks = config.n_ticks
        limits = tuple(self.get_parameter('torque_limits').value)
        self.gate = CommandGate(params.M_emin, params.M_emax, validate_torque_limits(limits),
                                config.command_timeout, self.stepper.initial_torque)
        self._live_params = params            # after the last accepted change
        self._staged = None

        # Loop state shared with callbacks (the executor thread).
        self._cond = threading.Condition()
        self._requests: deque = deque()
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.stop_reason = ''
        self.exit_code = 0
        self._start_paused = bool(self.get_parameter('start_paused').value)
        self._paused_rt = self._start_paused   # realtime: as last asked (the loop's own says when)
        self._waiters = tp.Waiters()
        self._wait_for = int(self.get_parameter('wait_for_subscribers').value)
        self._started_wall_ns = 0
        self._wall_at_t0 = ''
        self._diag_next = time.monotonic()
        self._diag_last = (time.monotonic_ns(), 0)
        self._thread = threading.Thread(target=self._loop, name='sim-loop', daemon=True)
        self._listener = None
        self._wake = None     # lockstep: a guard condition in the loop's wait set (requests, stop)

        # realtime: the loop runs in nodes/rt_loop.py (its own process by default);
        # only it may ask for SCHED_FIFO. This process's threads keep normal scheduling.
        self._rt: RtLoopHost | None = None
        self._rt_priority = self._rt_priority_setting()
        self._make_interfaces()
        self._start_live()   # before the recording: a port in use leaves no file behind
        self.record_path = _resolve_record_path(config.record_path)
        if self.mode == 'realtime':
            # Its process starts now and imports while this node builds the rest
            # (it ends by itself if this one never starts it).
            self._rt = RtLoopHost(self.stepper.n, self.stepper.rate, loop_arrangement(),
                                  message_bytes=bool(self._rt_inputs or any(
                                      o.engine_state and o.active(self.stepper, self.mode) for o in OUTPUTS)))
        self.records = None
        if self.record_path is not None:
            self._open_recording()
        self.outputs = OutputSet(self.stepper, self.mode, serialize_message, FRAME_ID, self._sinks_for)
        self.engine = self._make_engine() if self.mode != 'realtime' else None

    def _teardown(self) -> None:
        """Destroy what :meth:`_build` made (after :meth:`close`): back to unconfigured."""
        for entity in reversed(self._entities):
            if isinstance(entity, Publisher):
                self.destroy_publisher(entity)
            elif isinstance(entity, Subscription):
                self.destroy_subscription(entity)
            else:
                self.destroy_service(entity)
        self._entities = []
        if getattr(self, '_rt', None) is not None:   # a loop never started (configure, cleanup) ends now
            self._rt.discard()
            self._rt = None
        self.stepper = self.engine = None
        self.records = None

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        # Every declaration from plain data: the model's and the plant's from params.py (node_parameters),
        # the run's from RUN_PARAMETERS/START_PARAMETERS. An override is first taken as the type declared
        # (`-p c_s:=20000` arrives as an integer) and the model's are checked for our reason, before rclpy's.
        overrides = rclpy_adapter.parameter_overrides(self)
        self._schema = node_parameters()
        for name in list(overrides):
            if name in self._schema:
                overrides[name] = p = _coerced(overrides[name], self._schema[name])
                validate_value(name, p.value)
        for d in list(self._schema.values()):
            self._declare(d)
        M_emin = self.get_parameter('M_emin').value
        M_emax = self.get_parameter('M_emax').value
        defaults = {'initial_torque': float(M_emin), 'torque_limits': [0.0, float(M_emax)]}
        run = [_run_parameter(name, defaults.get(name, default), *rest)
               for name, (default, *rest) in RUN_PARAMETERS.items()]
        run += [_run_parameter(name, default, text, True, rng, '')
                for name, (default, text, rng) in START_PARAMETERS.items()]
        for d in run:
            self._schema[d.name] = d
            if d.name in overrides:
                overrides[d.name] = _coerced(overrides[d.name], d)
            self._declare(d)
        # rclpy ignores overrides nobody declares: a typo in a params file would
        # silently leave the default in place. Say which (a warning: a `/**` file
        # may carry other nodes' parameters too).
        unknown = sorted(n for n in overrides if not self.has_parameter(n) and '.' not in n)
        if unknown:
            self.get_logger().warning(
                f"ignoring parameter(s) this node does not have: {', '.join(unknown)} "
                f'(see `simulator --help` for its parameters)')

    def _declare(self, d: NodeParameter) -> None:
        descriptor = _descriptor(d)
        try:
            self.declare_parameter(d.name, d.default, descriptor)
        except rclpy.exceptions.InvalidParameterTypeException as exc:
            raise ParameterError(f"parameter '{d.name}': {exc}; expected {d.type}") from None
        except rclpy.exceptions.InvalidParameterValueException as exc:
            if d.range is not None:
                value = rclpy_adapter.parameter_overrides(self).get(d.name)
                value = value.value if value is not None else '?'
                raise ParameterError(
                    f"parameter '{d.name}' = {value!r} is outside [{d.range[0]:g}, "
                    f"{d.range[1]:g}]; {d.description}") from None
            raise ParameterError(f"parameter '{d.name}': {exc}") from None

    def _read_parameters(self) -> tuple[Params, NodeConfig]:
        values = {s.name: self.get_parameter(s.name).value for s in PARAM_SPECS}
        values.update(plant_values(self))
        # the clutch and the gearbox (declared with the rest, node_parameters)
        for spec in DRIVELINE_SPECS:
            v = self.get_parameter(spec.name).value
            values[spec.name] = list(v or ()) if spec.kind == 'list' else v
        params = Params.from_mapping(values, source='parameters')
        config = NodeConfig.from_parameters({n: self.get_parameter(n).value for n in (
            'model', 'integrator', 'step', 'publish_rate', 'duration', 'initial_torque', 'initial_speed',
            'start_at_rest', 'clock_mode', 'command_timeout', 'torque_limits', 'record_path')},
            initial_state=self._initial_state_parameter())
        try:
            validate_torque_limits(config.torque_limits)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        return params, config

    def _initial_state_parameter(self) -> list:
        v = self.get_parameter('initial_state').value
        if v is None or (isinstance(v, (bytes, list, tuple)) and len(v) == 0):
            return []
        if not (isinstance(v, (list, tuple)) or hasattr(v, 'tolist')) or isinstance(v, (str, bytes)):
            raise ParameterError(f'parameter initial_state = {v!r}; expected a list of numbers (rad, then rad/s)')
        return [float(x) for x in v]

    def _coerce_numbers(self, parameters):
        # Run-time sets as declared: `ros2 param set ... c_s 20000` sends an integer.
        return [_coerced(p, self._schema[p.name]) if p.name in self._schema else p for p in parameters]

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        changes = {}
        try:
            for p in parameters:
                if p.name in SPEC_BY_NAME:
                    changes[p.name] = validate_value(p.name, p.value)
                elif p.name == 'torque_limits':
                    validate_torque_limits(p.value)
                elif p.name == 'command_timeout':
                    CommandGate._check_timeout(p.value)
                elif p.name == 'initial_torque':
                    if not math.isfinite(p.value):
                        raise ParameterError(f'initial_torque = {p.value!r} N·m; expected a finite number')
            # Not built (simulator_managed, unconfigured): the values are read at configure.
            self._staged = (self.stepper.candidate(changes, base=self._live_params)
                            if changes and self.stepper is not None else None)
        except (ParameterError, UnstableStepError, ValueError) as exc:
            self._staged = None
            self._log.log('param', 'warn', f'parameter change refused: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _post_set_parameters(self, parameters) -> None:
        cand, self._staged = self._staged, None
        if self.stepper is None:
            return
        for p in parameters:
            if p.name == 'torque_limits':
                self._request(tp.GateSettings({'torque_limits': tuple(p.value)}))
            elif p.name == 'command_timeout':
                self._request(tp.GateSettings({'command_timeout': p.value}))
            elif p.name == 'initial_torque':
                self._request(tp.InitialTorque(float(p.value)))
        if cand is not None:
            self._live_params = cand.params
            self._request(tp.NewModel(0, cand.key, cand, dict(cand.changes)))
            self.get_logger().info(
                'model rebuilt (' + ', '.join(f'{k} = {v:g}' for k, v in cand.changes.items())
                + '); it takes effect at the next publish instant')

    # ------------------------------------------------------------------ interfaces
    def _state_qos(self) -> QoSProfile:
        # A fresh profile each: rclpy applies qos_overrides.* to the profile in place.
        if self.mode == 'lockstep':
            # The state a lockstep controller acts on is the latest one: a late
            # joiner (TRANSIENT_LOCAL) gets exactly it, never an older one.
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)

    def _publisher(self, o: Output) -> Publisher:
        """The publisher of output ``o`` (node_engine.OUTPUTS), made the first time it is asked for."""
        pub = self._pubs.get(o.key)
        if pub is None:
            if o.qos == 'clock':
                # /clock: depth 1 (only the latest time matters). Reliable, so that reliable
                # subscribers match too; rclpy's TimeSource and rclcpp's ClockQoS subscribe
                # best effort, which costs a reliable writer nothing extra (measured).
                qos, overrides = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                            reliability=ReliabilityPolicy.RELIABLE), None
            else:
                qos, overrides = self._state_qos(), QOS_OVERRIDES
            # Without the default QoS-event handlers: each is a waitable the executor
            # walks on every wake-up (about 30 µs each), and a publisher's only
            # event, a subscriber asking for more than it offers, is the subscriber's to report.
            pub = self.create_publisher(message_class(o.type_name), o.topic, qos,
                                        event_callbacks=PublisherEventCallbacks(use_default_callbacks=False),
                                        qos_overriding_options=overrides)
            self._entities.append(pub)
            self._pubs[o.key] = pub
        return pub

    def _sinks_for(self, o: Output) -> list:
        """Where output ``o``'s bytes go from this process: its publisher, the recording, Foxglove."""
        sinks = []
        if self.mode == 'realtime' and o.engine_state:
            return sinks   # the loop writes it from its engine and hands the bytes back (RtLoopHost records them)
        if not (self.mode == 'realtime' and o.in_loop):   # realtime: the loop publishes those on time
            publish = self._publisher(o).publish
            sinks.append(lambda data, stamp: publish(data))
            if o.recorded == 'bytes' and self.records is not None:
                rec, topic, type_name = self.records, o.topic, o.type_name
                sinks.append(lambda data, stamp: rec.put_serialized(topic, type_name, stamp, data))
        if self.live is not None:   # the very bytes published, to the Foxglove clients
            sinks.append(self._live_channel(o).log)
        return sinks

    def _make_interfaces(self) -> None:
        ents = self._entities
        self._pubs = {}
        for o in OUTPUTS:   # the rest (a dead zone a parameter change makes) when first published
            if o.active(self.stepper, self.mode):
                self._publisher(o)
        self.pub_joints, self.pub_accel, self.pub_torque = (
            self._pubs[k] for k in ('joint_states', 'acceleration', 'torque_applied'))
        self.pub_clock = self._pubs.get('clock')
        self.qos = self.pub_accel.qos_profile   # as offered, overrides applied
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', QoSProfile(depth=10),
                                              event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
        ents.append(self.pub_diag)
        # Commands: reliable and KEEP_ALL, so a burst that cannot be taken at once
        # slows the sender down (DDS flow control) instead of losing commands. A
        # best-effort publisher does not match a reliable subscription: publish
        # commands reliably (the rclpy and `ros2 topic pub` default), or say
        # qos_overrides./engine/torque.subscription.reliability:=best_effort.
        cmd_qos = lambda: QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1,  # noqa: E731
                                     reliability=ReliabilityPolicy.RELIABLE)
        # The command subscriptions are served by the node's own thread
        # (_listen_commands), not by the executor: a wake-up of rclpy's executor
        # costs ~0.3 ms of Python (it rebuilds its wait set from every entity of
        # the node), i.e. 30 % of a core for a 1 kHz controller, and it takes one
        # message per wake-up. raw=True: the double is read from the CDR bytes.
        self._listener_group = _OwnThread() if not rclpy_adapter.public_only() else None
        self._subs = {}
        self._cmd_topics = {}
        for topic in (TORQUE, THROTTLE):
            if self.mode == 'realtime' and loop_arrangement() == 'process':
                # The loop's process subscribes (nodes/rt_loop.py); this node only resolves
                # the name and the QoS, overrides included, for it. A subscription here
                # too would be matched by senders and take commands nobody applies.
                name = self.resolve_topic_name(topic)
                self._cmd_topics[topic] = (name, rclpy_adapter.overridden_qos(
                    self, name, cmd_qos(), QOS_OVERRIDES, 'subscription'))
                continue
            self._subs[topic] = self.create_subscription(
                Float64, topic, lambda data, info, topic=topic: self._on_raw_command(topic, data, info),
                cmd_qos(), raw=True, callback_group=self._listener_group,
                qos_overriding_options=QOS_OVERRIDES)
            ents.append(self._subs[topic])
        # The switching elements' inputs (a clutch's engagement, `<input>/command`): taken by the loop
        # itself just before each tick, never a trigger of one. In lockstep a controller that has its
        # input acknowledged (Publisher.wait_for_all_acked) before it sends the tick's torque has it
        # applied from that tick.
        self._input_subs = {}
        self._input_queue = []
        names = self.stepper.input_names
        self._rt_inputs = []   # realtime: (input, topic, type, QoS) as resolved here; the loop's process subscribes
        if names and self.mode == 'realtime':
            if loop_arrangement() != 'process':
                raise ParameterError(f"clock_mode 'realtime' takes the inputs of the model's switching elements "
                                     f"({', '.join(names)}) in the loop's own process only; "
                                     f"{ARRANGEMENT_ENV} = 'thread' does not (unset it, or use 'fast' or 'lockstep')")
            for name, topic, type_name in model_inputs(self.stepper):
                resolved = self.resolve_topic_name(topic)
                self._rt_inputs.append((name, resolved, type_name, rclpy_adapter.overridden_qos(
                    self, resolved, cmd_qos(), QOS_OVERRIDES, 'subscription')))
            names = ()   # pair_inputs still refused outside lockstep
        self._paired = self._pair_inputs_parameter(names)
        self._pending = {name: deque() for name in self._paired}   # paired inputs taken, not applied yet
        self._pending_cmds = deque()   # torque commands waiting for their paired inputs
        for name in names:
            topic, kind = INPUT_TOPICS.get(name, (f'{name}/command', Float64))
            self._input_subs[name] = sub = self.create_subscription(
                kind, topic, lambda data, info=None, name=name: self._queue_input(name, data),
                cmd_qos(), raw=True, callback_group=self._listener_group, qos_overriding_options=QOS_OVERRIDES)
            ents.append(sub)
        if self.mode == 'lockstep' and self._listener_group is not None:
            self._wake = GuardCondition(None, None, self.context)
        # fast: a thread of their own. lockstep: the loop thread takes them itself, between ticks
        # (one thread from command to published state: no hand-over on the closed loop's path).
        self._listener = (threading.Thread(target=self._listen_commands, name='commands', daemon=True)
                          if self._listener_group is not None and self.mode == 'fast' else None)
        ents.append(self.create_service(Trigger, '~/reset', self._srv_reset))
        ents.append(self.create_service(SetBool, '~/pause', self._srv_pause))
        ents.append(self.create_service(Trigger, '~/step', self._srv_step))

    def _pair_inputs_parameter(self, names) -> tuple:
        text = str(self.get_parameter('pair_inputs').value).strip()
        if not text:
            return ()
        if self.mode != 'lockstep':
            raise ParameterError(f"pair_inputs = '{text}' pairs inputs with the commands of a lockstep tick; "
                                 f"clock_mode is '{self.mode}' (leave it empty)")
        paired = tuple(names) if text == 'all' else tuple(n.strip() for n in text.split(',') if n.strip())
        bad = [n for n in paired if n not in names]
        if bad:
            raise ParameterError(f"pair_inputs: '{bad[0]}' is not an input of this model; it takes "
                                 f"{', '.join(names) or 'none'}")
        return paired

    def _make_engine(self) -> Engine:
        """fast, lockstep: the engine this node's loop thread runs (realtime: nodes/rt_loop.py's)."""
        eng = Engine(self.stepper, self.gate, self.outputs, self.mode, self.n_ticks, self._log, self._emit_log,
                     paused=self._start_paused)
        eng.before_tick = self._before_tick if self._input_subs else None
        rec = self.records
        if rec is not None:
            eng.record_row = rec.put_state
            eng.on_model = lambda req, stamp, t0, dur: rec.put_message(
                '/parameter_events', self._parameter_event(req.changes, stamp), stamp)
        eng.on_stepped = self._waiters.done
        return eng

    def _open_recording(self) -> None:
        from ..recording import Recorder  # pulls in the MCAP writer only when recording
        cfg = self.config
        run = cfg.run
        meta = {'source': f'{NODE_NAME} node', 'model': run.model, 'integrator': run.integrator,
                'step': repr(run.step), 'rate': repr(run.rate), 'clock_mode': cfg.clock_mode,
                'initial_torque': repr(self.stepper.initial_torque),
                'start_at_rest': str(run.start_at_rest).lower(),
                'initial_speed': repr(run.initial_speed)}
        rows = [o.key for o in OUTPUTS if o.recorded == 'row']
        offered = {key: _offered_qos(self._pubs[key].qos_profile) for key in rows}
        if len({tuple(sorted(q.items())) for q in offered.values()}) > 1:
            # Recorder takes one profile for the three state channels.
            self.get_logger().warning(
                'the state publishers have different QoS (qos_overrides); the recording lists '
                f"vehicle/acceleration's for all three: {offered['acceleration']}")
        # the names the publishers really use, so a remapped topic is recorded where it is published
        rec = Recorder(str(self.record_path), self.stepper.joints, namespace=self.get_namespace(),
                       frame_id=FRAME_ID, qos=offered['acceleration'], metadata=meta,
                       topics={key: self._pubs[key].topic_name for key in rows})
        self.records = RecordQueue(rec, self.stepper.n)

    def _start_live(self) -> None:
        """The Foxglove WebSocket server (foxglove_port > 0): every published topic, live."""
        self.live = None
        self._live = {}
        port = int(self.get_parameter('foxglove_port').value)
        if port <= 0:
            return
        from .foxglove_live import LiveServer
        host = str(self.get_parameter('foxglove_host').value)
        # Normal scheduling: in realtime the loop has a process of its own (nodes/rt_loop.py).
        self.live = LiveServer(host, port, name=self.get_fully_qualified_name())
        # The channels of the recording: same topic names, schemas and CDR bytes.
        for o in OUTPUTS:
            if o.key in self._pubs:
                self._live_channel(o)
        self._live_diag = self.live.channel(self.pub_diag.topic_name, 'diagnostic_msgs/msg/DiagnosticArray')
        self.get_logger().info(f'Foxglove WebSocket server at ws://{host}:{self.live.port}')

    def _live_channel(self, o: Output):
        ch = self._live.get(o.key)
        if ch is None:
            ch = self._live[o.key] = self.live.channel(self._pubs[o.key].topic_name, o.type_name)
        return ch

    # ------------------------------------------------------------------ callbacks
    def _sim_now_ns(self) -> int:
        """Simulation time to stamp a command received now with (fast, lockstep: the next state's)."""
        return self.stepper.stamp_of(self.stepper.k)

    def _on_raw_command(self, topic: str, data: bytes, info=None) -> None:
        # The executor's path (rclpy's public API only, see rclpy_adapter).
        if self._rt is not None:   # the realtime loop thread takes it from here
            self._rt.on_raw_command(0 if topic == TORQUE else 1, data, info)
            return
        self._on_command(topic, tp.float64_of(data))

    def _take_pending(self, topic: str) -> None:
        """Take every command waiting on ``topic`` (up to a bound; rclpy_adapter.take_raw)."""
        sub = self._subs[topic]
        for _ in range(_DRAIN_MAX):
            taken = rclpy_adapter.take_raw(sub, Float64)
            if taken is None:
                return
            self._on_command(topic, tp.float64_of(taken[0]))

    def _listen_commands(self) -> None:
        """The command thread: wait on the two subscriptions (GIL released), take all.

        The same wait set rclpy.wait_for_message builds (rclpy_adapter.RawWaitSet),
        kept for the node's life. Only in ``fast`` and ``lockstep``; the realtime
        loop takes its commands itself (nodes/rt_loop.py).
        """
        subs = list(self._subs.items())
        ws = rclpy_adapter.RawWaitSet(self.context, [sub for _, sub in subs])
        try:
            while not self._stop.is_set():
                ready = ws.wait(100_000_000)   # 0.1 s: how long a stop may wait for this thread
                for topic, sub in subs:
                    if sub in ready:
                        self._take_pending(topic)
        except rclpy.exceptions.InvalidHandle:
            pass   # the node is being destroyed
        except Exception as exc:  # noqa: BLE001 - without commands the run is meaningless
            self.get_logger().error(f'command listener failed: {type(exc).__name__}: {exc}')
            self.exit_code = 1
            self.request_stop(f'error: command listener: {exc}')

    def _queue_input(self, name: str, data: bytes) -> None:
        # the executor's path (rclpy's public API only): the loop applies them before its next tick
        with self._cond:
            if name in self._pending:
                self._pending[name].append(data)
                self._cond.notify_all()
            else:
                self._input_queue.append((name, data))
        if name in self._pending:
            self._wake_loop()

    def _take_inputs(self, t_ns: int = 0) -> None:
        """Apply every (unpaired) input command waiting, in arrival order per input (the loop thread, before a tick)."""
        if self._listener_group is not None:
            for name, sub in self._input_subs.items():
                if name in self._pending:
                    continue
                for _ in range(_DRAIN_MAX):
                    taken = rclpy_adapter.take_raw(sub, _input_type(name))
                    if taken is None:
                        break
                    self._apply_input(name, taken[0])
        with self._cond:
            queued, self._input_queue = self._input_queue, []
        for name, data in queued:
            self._apply_input(name, data)

    def _before_tick(self, t_ns: int = 0) -> None:
        self._take_inputs(t_ns)

    def _take_paired(self) -> None:
        """lockstep, internals path: every paired input message waiting, into its queue (not applied yet)."""
        for name in self._paired:
            sub = self._input_subs[name]
            for _ in range(_DRAIN_MAX):
                taken = rclpy_adapter.take_raw(sub, _input_type(name))
                if taken is None:
                    break
                with self._cond:
                    self._pending[name].append(taken[0])

    def _complete_ticks(self) -> None:
        """Tick on every complete set: a torque command and one message of each paired input, in order."""
        eng = self.engine
        while self._pending_cmds and not eng.paused and not self._stop.is_set():
            with self._cond:
                if not all(self._pending[name] for name in self._paired):
                    return
                taken = [(name, self._pending[name].popleft()) for name in self._paired]
            for name, data in taken:
                self._apply_input(name, data)
            cmd = self._pending_cmds.popleft()
            # stamped as the tick it acts on, as an unpaired command is when it arrives
            eng.handle(tp.Command(*self._received(cmd[0], cmd[1])))

    def _apply_input(self, name: str, data: bytes) -> None:
        """Apply input ``name`` from its message's CDR bytes (the gear an Int32, the others Float64); recorded as received."""
        topic = self._input_subs[name].topic_name
        if _input_type(name) is Int32:
            value = _int32_of(data)
            if self.records is not None:
                self.records.put_serialized(topic, 'std_msgs/msg/Int32', self._sim_now_ns(), bytes(data))
        else:
            value = tp.float64_of(data)
            if self.records is not None:
                self.records.put_command(topic, self._sim_now_ns(), value)
        try:
            self.stepper.set_input(name, value)
        except ParameterError as exc:
            # refused, never clamped into range: the input keeps its value (rate-limited, per input)
            self._log.log(f'input-{name}', 'warn', f'{topic} rejected: {exc}')

    def _on_command(self, topic: str, value: float) -> None:
        payload = self._received(topic, value)
        if self.mode == 'lockstep':
            self._request(tp.Command(*payload))
            return
        self.engine.offer(*payload)

    def _received(self, topic: str, value: float) -> tuple:
        """Record a command as received (the name it came on, remaps included); (topic, value, stamp)."""
        stamp = self._sim_now_ns()
        if self.records is not None:
            self.records.put_command(self._subs[topic].topic_name, stamp, value)
        return topic, value, stamp

    def _request(self, req) -> None:
        """A request (truck_drivetrain.transport) to the loop, applied between two ticks."""
        if self._rt is not None:   # realtime: the loop's own process or thread applies it
            if isinstance(req, tp.NewModel):
                self._rt.apply_parameters(req)
                return
            if isinstance(req, tp.Pause):
                self._paused_rt = req.paused
            self._rt.send(req)
            return
        with self._cond:
            self._requests.append(req)
            self._cond.notify_all()
        self._wake_loop()

    @property
    def _paused(self) -> bool:
        eng = getattr(self, 'engine', None)
        return eng.paused if eng is not None else self._paused_rt

    @property
    def messages_published(self) -> int:
        """State messages published (joint_states, acceleration, torque_applied)."""
        return self.outputs.published

    def _srv_reset(self, request, response):
        self._request(tp.Reset())
        response.success = True
        response.message = (f'reset to the equilibrium at {self.gate.initial:g} N·m; it takes effect '
                            'at the next publish instant (the clock runs on)')
        return response

    def _srv_pause(self, request, response):
        self._request(tp.Pause(bool(request.data)))
        response.success = True
        response.message = 'paused' if request.data else 'running'
        return response

    def _srv_step(self, request, response):
        if self.mode != 'lockstep' and not self._paused:
            response.success = False
            response.message = (f"~/step advances the simulation only in lockstep mode or while paused "
                                f"(clock_mode is '{self.mode}', not paused)")
            return response
        if self._rt is not None:
            stamp = self._rt.step(5.0)
        else:
            rid = self._waiters.new()
            self._request(tp.Step(rid))
            stamp = self._waiters.wait(rid, 5.0)
        response.success = stamp is not None
        response.message = (f'advanced to t = {stamp / 1e9:.6f} s' if stamp is not None
                            else 'the simulation did not advance within 5 s')
        return response

    def _emit_log(self, level: str, text: str) -> None:
        emitter(self.get_logger())(level, text)

    def _rows(self, stamps, q, qd, acc, tq) -> None:
        """realtime: every output this process makes (the HIL plant's topics, Foxglove) of the loop's rows.

        The same numbers as the other clock modes, stamped with their measurement
        time, published a few ms after the loop published the state.
        """
        emit = self.outputs.emit_row
        for t, qk, qdk, a, m in zip(stamps.tolist(), q, qd, acc.tolist(), tq.tolist()):
            emit(t, np.concatenate([qk, qdk]), a, m)

    # ------------------------------------------------------------------ the loop
    def _rt_priority_setting(self) -> int:
        """SCHED_FIFO priority for the realtime loop: TRUCK_DRIVETRAIN_RT_PRIORITY, default 50."""
        if self.mode != 'realtime':
            return 0   # fast mode never sleeps: a FIFO thread there would starve its core
        text = os.environ.get('TRUCK_DRIVETRAIN_RT_PRIORITY', str(DEFAULT_RT_PRIORITY)).strip() or '0'
        try:
            return max(0, min(int(text), 99))
        except ValueError:
            self.get_logger().warning(f"TRUCK_DRIVETRAIN_RT_PRIORITY = '{text}' is not an integer "
                                      f'(0 off, 1-99); using {DEFAULT_RT_PRIORITY}')
            return DEFAULT_RT_PRIORITY

    def start(self) -> None:
        """Start the simulation loop thread (and the command thread)."""
        # Everything built so far (rclpy, numba, numpy, the model: ~10^6 objects)
        # lives as long as the process. Frozen, the collector no longer walks it:
        # a full collection took 45 ms mid-run (a 45 ms stall of the loop, measured
        # with gc.callbacks), frozen it takes 0.2 ms.
        gc.collect()
        gc.freeze()
        self._started_wall_ns = time.monotonic_ns()
        if self.mode == 'realtime':
            self._start_rt()
        elif self._listener is not None:
            self._listener.start()
        self._thread.start()

    def _start_rt(self) -> None:
        """Hand stepping, commands and publishing to the real-time loop (nodes/rt_loop.py)."""
        arrangement = self._rt.arrangement
        st, gate = self.stepper, self.gate
        state_pubs = {o.key: self._pubs[o.key] for o in OUTPUTS if o.in_loop and o.key in self._pubs}
        # The names and QoS as this node resolved them (namespace, remaps, QoS overrides).
        topics = {key: (e.topic_name, rclpy_adapter.qos_to_dict(e.qos_profile))
                  for key, e in state_pubs.items()}
        if arrangement == 'process':
            for key, topic in (('torque_cmd', TORQUE), ('throttle_cmd', THROTTLE)):
                name, qos = self._cmd_topics[topic]
                topics[key] = (name, rclpy_adapter.qos_to_dict(qos))
        else:
            cmd_subs = {'torque_cmd': self._subs[TORQUE], 'throttle_cmd': self._subs[THROTTLE]}
            topics.update({key: (e.topic_name, rclpy_adapter.qos_to_dict(e.qos_profile))
                           for key, e in cmd_subs.items()})
        spec = {
            'params': self._live_params, 'config': self.config, 'joints': st.joints,
            'gate': {'M_emin': gate.M_emin, 'M_emax': gate.M_emax, 'torque_limits': gate.torque_limits,
                     'command_timeout': gate.command_timeout, 'initial': gate.initial},
            'topics': topics, 'frame_id': FRAME_ID, 'node_name': f'{self.get_name()}_loop',
            'namespace': self.get_namespace(), 'domain_id': self.context.get_domain_id(),
            'rt_priority': self._rt_priority, 'cpus': _rt_cpus(self.get_logger()),
            'paused': self._paused, 'n_ticks': self.n_ticks, 'spin_ns': DEFAULT_SPIN_NS,
            'inputs': [(name, topic, type_name, rclpy_adapter.qos_to_dict(qos))
                       for name, topic, type_name, qos in self._rt_inputs],
        }
        parts = None
        if arrangement == 'process':
            # The loop's own node publishes and listens; this one must not (a second
            # publisher per topic, and KEEP_ALL commands nobody takes would hold the sender up).
            for key, pub in state_pubs.items():
                self.destroy_publisher(pub)
                del self._pubs[key]
            self.pub_joints = self.pub_accel = self.pub_torque = None
        else:
            parts = {'node': self, 'subs': list(cmd_subs.values()), 'pubs': state_pubs}
        if self.records is not None:
            self.records.on_write = self._rt.note
        if spec['cpus']:
            # the recording's write and flush, the executor and this process's middleware threads:
            # never on the loop's CPU (the loop's thread, made after this, pins itself)
            self.get_logger().info(keep_process_off(spec['cpus']))
        if self.live is not None or any(not o.in_loop and o.active(st, self.mode) for o in OUTPUTS):
            self._rt.on_states = self._rows
        self._rt.start(spec, self.records, self._parameter_event,
                       (topics['torque_cmd'][0], topics['throttle_cmd'][0]), parts,
                       on_finished=self._rt_finished, logger=self._emit_log)

    def _rt_finished(self, reason: str, code: int) -> None:
        if code:
            self.exit_code = max(self.exit_code, code)
            self.get_logger().error(f'simulation stopped: {reason}')
        self.request_stop(reason)

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop after the current tick (thread- and signal-safe)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()
        if self._rt is not None and not self._rt.finished.is_set():
            self._rt.send(tp.Stop(reason))
        with self._cond:
            self._cond.notify_all()
        self._wake_loop()

    def _wake_loop(self) -> None:
        wake = self._wake
        if wake is not None:
            try:
                wake.trigger()
            except rclpy.exceptions.InvalidHandle:
                pass   # closed: the loop has ended

    def _loop(self) -> None:
        try:
            set_timer_slack(1000)
            self._diag_next = time.monotonic()
            self._diag_last = (time.monotonic_ns(), 0)
            self._gate_start()
            if self._stop.is_set():
                return
            {'realtime': self._loop_realtime, 'fast': self._loop_fast,
             'lockstep': self._loop_lockstep}[self.mode]()
        except Exception as exc:  # noqa: BLE001 - the node stops and says why
            self.exit_code = 1
            self.stop_reason = self.stop_reason or f'error: {exc}'
            self.get_logger().error(f'simulation stopped: {type(exc).__name__}: {exc}')
        finally:
            self.finished.set()

    def _gate_start(self) -> None:
        """Hold the first step: until wait_for_subscribers match (fast, lockstep); say start_paused.

        The pause itself is the loops' (a paused loop serves requests and does
        not step), so ~/pause false, ~/step and a stop work as at any other time.
        """
        if self._wait_for > 0:
            if self.mode == 'realtime':
                self.get_logger().warning(
                    f'wait_for_subscribers = {self._wait_for} has no effect in realtime mode (the '
                    "simulation runs with the wall clock); it holds 'fast' and 'lockstep'")
            else:
                self._await_subscribers(self._wait_for)
        if self._paused and not self._stop.is_set():
            self.get_logger().info(f'start_paused: waiting at t = {self.stepper.stamp_ns / 1e9:g} s for '
                                   f'~/pause false ({self.get_fully_qualified_name()}/pause)')

    def _await_subscribers(self, need: int) -> None:
        """Wait until ``need`` subscriptions match vehicle/acceleration, then for discovery to settle."""
        topic = self.pub_accel.topic_name
        self.get_logger().info(f'waiting for {need} subscriber(s) of {topic} before the first step')
        while not self._stop.is_set() and self.pub_accel.get_subscription_count() < need:
            self._stop.wait(0.01)
            self._diagnostics()
        # A subscriber's other endpoints (its /clock subscription above all) are
        # matched in the same discovery exchange but not at the same instant: wait
        # (at most 1 s) until each publisher is matched with every subscription the
        # graph knows of on its topic, so the first /clock reaches them too.
        pubs = list(self._pubs.values())
        deadline = time.monotonic() + 1.0
        while not self._stop.is_set() and time.monotonic() < deadline:
            if all(p.get_subscription_count() >= self.count_subscribers(p.topic_name) for p in pubs):
                break
            self._stop.wait(0.01)
        if not self._stop.is_set():
            self.get_logger().info(f'{self.pub_accel.get_subscription_count()} subscriber(s) of '
                                   f'{topic}: starting')

    def _await_acks(self, timeout_s: float = 2.0) -> None:
        """After the first state (wait_for_subscribers): until reliable readers have it.

        A writer matches a reader before the reader has matched the writer (two
        discovery messages); what the reader gets in between it drops, and asks
        for again once it knows the writer. Holding here until the t = 0
        messages are acknowledged makes sure they are not overwritten first.
        Best-effort readers (rclpy's /clock TimeSource) cannot acknowledge.
        """
        deadline = time.monotonic() + timeout_s
        for p in list(self._pubs.values()):
            if not self._stop.is_set():
                left = max(0.0, deadline - time.monotonic())
                p.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))

    def _done(self) -> bool:
        if self.n_ticks is not None and self.stepper.k >= self.n_ticks:
            self.request_stop(f'duration {self.config.run.duration:g} s reached')
        if self.records is not None and self.records.error is not None:
            raise RuntimeError(f'recording to {self.record_path} failed: {self.records.error}')
        return self._stop.is_set()

    def _parameter_event(self, changes: dict, stamp_ns: int) -> ParameterEvent:
        ev = ParameterEvent()
        _stamp(ev.stamp, stamp_ns)
        ev.node = self.get_fully_qualified_name()
        ev.changed_parameters = [Parameter(k, Parameter.Type.DOUBLE, float(v)).to_parameter_msg()
                                 for k, v in changes.items()]
        return ev

    def _take_requests(self):
        with self._cond:
            items = list(self._requests)
            self._requests.clear()
        return items

    def _loop_realtime(self) -> None:
        """realtime: the loop is nodes/rt_loop.py's; this thread publishes /diagnostics."""
        rt = self._rt
        while not rt.finished.wait(0.1):
            self._done()   # a failed recording stops the run
            self._diagnostics()
        if rt.exit_code:
            self.exit_code = max(self.exit_code, rt.exit_code)

    def _serve_requests(self) -> bool:
        """Apply queued requests between ticks; True while paused (after waiting a little)."""
        eng = self.engine
        for req in self._take_requests():
            eng.handle(req)
        if not eng.paused:
            return False
        with self._cond:
            if not self._requests and not self._stop.is_set():
                self._cond.wait(0.1)
        self._diagnostics()
        return True

    def _loop_fast(self) -> None:
        st, eng = self.stepper, self.engine
        first = self._wait_for > 0
        while not self._done():
            if self._serve_requests():
                continue
            eng.tick()
            if first:
                first = False
                self._await_acks()
            if self.records is not None and self.records.backlog > self.records.max_rows:
                self.records.wait_for_room()
            if st.k % 64 == 0:
                self._diagnostics()

    def _loop_lockstep(self) -> None:
        eng = self.engine
        eng.observe()
        if self._wait_for > 0:
            self._await_acks()
        ws = None
        if self._listener_group is not None:   # rclpy_adapter: commands and requests in one wait
            ws = rclpy_adapter.RawWaitSet(self.context, list(self._subs.values())
                                          + [self._input_subs[name] for name in self._paired], [self._wake])
        while not self._done():
            if ws is None:   # the public path: the executor's callbacks queue the commands
                with self._cond:
                    if not self._requests and not self._stop.is_set():
                        self._cond.wait(0.1)
                items = self._take_requests()
                if not items:
                    self._clock_again()
                for req in items:
                    if self._paired and type(req) is tp.Command:
                        self._pending_cmds.append((req.topic, req.value))
                    else:
                        eng.handle(req)
                if self._paired:
                    self._complete_ticks()
            else:
                try:
                    ready = ws.wait(100_000_000)   # 0.1 s: how long a stop may wait
                except rclpy.exceptions.InvalidHandle:
                    return   # the node is being destroyed
                items = self._take_requests()   # services, parameters: first come
                if not ready and not items:
                    self._clock_again()
                for req in items:
                    eng.handle(req)
                if self._paired:
                    # a tick on a complete set only: its torque and one message of each paired input
                    self._take_paired()
                for topic, sub in self._subs.items():
                    # One command each, taken and ticked here: the closed loop's path has no
                    # hand-over; if more are waiting, the next wait returns at once.
                    if sub in ready:
                        taken = rclpy_adapter.take_raw(sub, Float64)
                        if taken is None:
                            continue
                        if self._paired:
                            self._pending_cmds.append((topic, tp.float64_of(taken[0])))
                        else:
                            eng.handle(tp.Command(*self._received(topic, tp.float64_of(taken[0]))))
                if self._paired:
                    self._complete_ticks()
            self._diagnostics()
            if self.records is not None and self.records.backlog > self.records.max_rows:
                self.records.wait_for_room()

    def _clock_again(self) -> None:
        """Waiting 0.1 s for a command: /clock once more, at the time it stands at.

        A use_sim_time node whose /clock reader was matched just after the
        last /clock went out (discovery matches endpoints one by one; rclpy's
        reader is volatile) would never see that time and never answer. The
        same time again moves no clock and fires no timer twice.
        """
        self.outputs.emit_one('clock', self.outputs.stamp)

    # ------------------------------------------------------------------ diagnostics
    def _diagnostics(self) -> None:
        now = time.monotonic()
        if now < self._diag_next:
            return
        self._diag_next = now + DIAGNOSTICS_PERIOD_S
        self._log.flush()
        msg = self.diagnostics_message()
        self.pub_diag.publish(msg)
        if self.live is not None:
            self._live_diag.log(serialize_message(msg), self.stepper.stamp_ns)

    def diagnostics_message(self, final: bool = False) -> DiagnosticArray:
        """The /diagnostics message now (one DiagnosticStatus named after the node).

        ``final``: the last one, sent on the way out, says 'stopped: <reason>'.
        """
        st, gate = self.stepper, self.gate
        k, published = st.k, self.messages_published
        last_torque = self.engine.applied if self.engine is not None else math.nan
        if self._rt is not None:   # the loop's counters, as its last status said
            gate = self._rt.gate_view()
            status = self._rt.status
            k, published = status.get('k', 0), status.get('published', 0)
            last_torque = status.get('applied', math.nan)
        wall_ns = time.monotonic_ns()
        if self._rt is not None:   # the time the loop's counters were taken at
            wall_ns = self._rt.status.get('mono_ns', wall_ns)
        last_wall, last_k = self._diag_last
        self._diag_last = (wall_ns, k)
        dt_wall = (wall_ns - last_wall) / 1e9
        rtf = ((k - last_k) / st.rate) / dt_wall if dt_wall > 0 else math.nan
        elapsed = (wall_ns - self._started_wall_ns) / 1e9
        c = gate.snapshot()
        t_ns = st.stamp_of(k)
        kv = {
            'clock_mode': self.mode,
            'paused': str(self._paused).lower(),
            'sim_time_s': f'{t_ns / 1e9:.6f}',
            'real_time_factor': f'{rtf:.4g}',
            'real_time_factor_total': f'{(t_ns / 1e9) / elapsed:.4g}' if elapsed > 0 else 'nan',
            'publish_ticks': str(k),
            'messages_published': str(published),
            'model_steps': str(k * st.spr),
        }
        level, problems = DiagnosticStatus.OK, []
        if self._rt is not None:
            # lateness p50/p99/p99.9/max, missed deadlines, the longest stall and what it met
            values, win_over = self._rt.diagnostic_values()
            kv.update(values)
            if win_over:
                level = DiagnosticStatus.WARN
                problems.append(f'{win_over} overruns')
        else:
            kv.update({'step_overruns': '0', 'late_step_p99_ms': 'n/a (not realtime)'})
        age = gate.age_s(t_ns)
        kv.update({
            'torque_applied_nm': f'{last_torque:g}',
            'commands_received': str(c.received),
            'commands_rejected': str(c.rejected),
            'commands_clamped': str(c.clamped),
            'command_timeouts': str(c.timeouts),
            'command_age_s': f'{age:.3f}' if math.isfinite(age) else 'none received',
            'command_timed_out': str(gate.timed_out).lower(),
        })
        if gate.timed_out:
            level = max(level, DiagnosticStatus.WARN)
            problems.append('command timed out')
        if self.records is not None:
            kv.update({'record_path': str(self.record_path),
                       'messages_recorded': str(self.records.messages_written),
                       'state_messages_recorded': str(3 * self.records.rows_written),
                       'record_backlog': str(self.records.backlog)})
            if self.records.error is not None:
                level = DiagnosticStatus.ERROR
                problems.append(f'recording failed: {self.records.error}')
        else:
            kv.update({'record_path': '', 'messages_recorded': '0'})
        status = DiagnosticStatus(level=level, name=f'{self.get_fully_qualified_name()}: simulator',
                                  hardware_id='truck_drivetrain',
                                  message='; '.join(problems) if problems else
                                  (f'stopped: {self.stop_reason}' if final else 'running'))
        status.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        return arr

    # ------------------------------------------------------------------ shutdown
    def close(self, timeout: float = 1.5) -> None:
        """Stop the loop, write what is queued and close the recording (footer)."""
        if self.stepper is None:
            return   # never built, or torn down already
        self.request_stop(self.stop_reason or 'closed')
        if self._rt is not None:
            self._rt.stop(self.stop_reason, timeout)
            if self._rt.exit_code:
                self.exit_code = max(self.exit_code, self._rt.exit_code)
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._listener is not None and self._listener.is_alive():
            self._listener.join(timeout)
        if self._wake is not None and not self._thread.is_alive():
            wake, self._wake = self._wake, None
            wake.destroy()
        if self.records is not None:
            self.records.drain(timeout=max(timeout, 5.0))
        try:
            # The last word: final counters (messages published = recorded) for whoever listens.
            self._log.flush()
            self.pub_diag.publish(self.diagnostics_message(final=True))
            # Reliable subscribers (the last state messages too) get it before we go.
            for pub in (self.pub_diag, self.pub_torque):
                if pub is not None:
                    pub.wait_for_all_acked(Duration(nanoseconds=100_000_000))
        except Exception:  # noqa: BLE001 - shutting down; the recording matters more
            pass
        if self.records is not None:
            try:
                self.records.close(timeout=max(timeout, 5.0))
            except Exception as exc:  # noqa: BLE001 - reported, and the exit code says so
                self.exit_code = 1
                self.get_logger().error(f'closing the recording {self.record_path} failed: {exc}')
            else:
                self.get_logger().info(f'recording closed: {self.record_path} '
                                       f'({self.records.messages_written} messages)')
        if self.live is not None:
            self.live.close()
            self.live = None


_HELP = """usage: simulator [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] ...]

The truck drivetrain simulator node ({node}). ROS 2 arguments as for any node,
e.g. --ros-args --params-file config/truck.yaml -p clock_mode:=fast -p record_path:=run.mcap

Run parameters:
{run}

Start gating and live view:
{start}

QoS: qos_overrides.<topic>.<publisher|subscription>.<history|depth|reliability|durability>
on /engine/torque, /engine/throttle (subscription) and the three state topics (publisher),
e.g. -p qos_overrides./engine/torque.subscription.reliability:=best_effort

Model parameters (Table 1; * = changeable at run time):
{model}

Services: ~/reset (Trigger), ~/pause (SetBool), ~/step (Trigger; lockstep, or while paused).
Environment: TRUCK_DRIVETRAIN_RT_PRIORITY = SCHED_FIFO priority of the realtime loop
(default 50, 0 = normal scheduling; kept only where the system permits it);
TRUCK_DRIVETRAIN_RT_CPUS = CPUs to pin the realtime loop to (e.g. 1; default: not pinned);
TRUCK_DRIVETRAIN_RT_LOOP = process (default) or thread (the loop in this process);
TRUCK_DRIVETRAIN_RCLPY_PUBLIC_ONLY = 1: rclpy's public API only (no take_message/WaitSet).
"""


def _rt_cpus(logger) -> set[int] | None:
    """TRUCK_DRIVETRAIN_RT_CPUS as a set of CPU numbers (None: not pinned)."""
    from .rt_loop import _cpus_setting
    try:
        return _cpus_setting()
    except ValueError as exc:
        logger.warning(f'{exc}; the loop is not pinned')
        return None


def _help_text() -> str:
    shown = {'initial_torque': 'M_emin', 'torque_limits': '[0, M_emax]'}
    run = '\n'.join(f'  {n:16s} {shown.get(n, repr(d)):>12}  {desc}'
                    for n, (d, desc, *_) in RUN_PARAMETERS.items())
    model = '\n'.join(f'  {s.name:9s}{"*" if s.runtime else " "} {s.default!r:>12}  {s.unit:22s} {s.description}'
                      for s in PARAM_SPECS)
    start = '\n'.join(f'  {n:20s} {d!r:>12}  {desc}' for n, (d, desc, _) in START_PARAMETERS.items())
    return _HELP.format(node=NODE_NAME, run=run, model=model, start=start)


def main(argv=None) -> int:
    """Run the simulator node until SIGINT/SIGTERM or ``duration``; returns the exit code.

    0 on a clean stop, 2 for parameters it cannot run with (one line on
    stderr), 1 if the simulation or the recording failed.
    """
    sys.setswitchinterval(1e-4)   # a waiting loop thread gets the GIL within 0.1 ms
    # Our own signal handlers, not rclpy's (which would shut the context down under the
    # loop thread): they stop the loop; closing then ends the recording, then ROS shuts down.
    return run_node(SimulatorNode, argv, NODE_NAME, help_text=_help_text,
                    work=_start_and_wait, spin_in_thread=True, thread_start=_executor_priority,
                    on_signal=_on_signal, close=_close)


def _on_signal(node, signum) -> None:
    if node.stop_reason.startswith('signal'):
        os._exit(130)   # a second signal while closing: give up at once
    node.request_stop(f'signal {signal.Signals(signum).name}')


def _executor_priority(node) -> None:
    """The executor thread keeps normal scheduling: only the real-time loop asks for SCHED_FIFO."""


def _start_and_wait(node, executor) -> None:
    run = node.config.run
    node.get_logger().info(
        f'{run.model} model, {run.integrator} at {run.step * 1e3:g} ms, '
        f'publishing at {run.rate:g} Hz, clock_mode {node.mode}'
        + (f', recording to {node.record_path}' if node.record_path else ''))
    node.start()
    while not node.finished.wait(0.1):
        pass


def _close(node) -> None:
    node.close()
    node.get_logger().info(f'stopped: {node.stop_reason}')


if __name__ == '__main__':
    sys.exit(main())
