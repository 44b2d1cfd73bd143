"""Tools for tests and benchmarks that run this package's ROS 2 nodes over real DDS.

Two pieces, used together::

    from nodetools import RosHarness, SimulatorProcess
    from std_msgs.msg import Float64
    from geometry_msgs.msg import AccelStamped

    with SimulatorProcess(params={'clock_mode': 'realtime', 'record_path': str(tmp / 'run.mcap')}) as sim, \\
            RosHarness('probe') as ros:
        acc = ros.subscribe('/vehicle/acceleration', AccelStamped)
        torque = ros.publisher('/engine/torque', Float64)
        sim.wait_ready(ros)                      # its services are up
        ros.wait_for_subscribers(torque)         # DDS has matched us with it
        torque.publish(Float64(data=825.0))
        assert acc.wait_for(100, timeout=5)
        sim.stop()                               # SIGINT, waits, returns the exit code
    # sim.returncode == 0, sim.output holds its log

:class:`NodeProcess` / :class:`SimulatorProcess`
    A node in a child process (``python -m truck_drivetrain.nodes.NAME
    --ros-args ...``), its stdout/stderr captured to a file; ``stop()`` sends
    SIGINT (or any signal) and waits, ``kill()`` sends SIGKILL. The child
    inherits ROS_DOMAIN_ID and the localhost-only discovery that
    test/conftest.py sets, so concurrent test runs never meet. Leaving the
    ``with`` block always ends the process (SIGINT, then SIGKILL after a timeout).

:class:`RosHarness`
    The test's side of the graph: its own rclpy Context, one node, and a
    SingleThreadedExecutor spinning in a background thread. ``subscribe()``
    returns a :class:`Collector` (thread-safe list of received messages with
    their receive time), ``publisher()``, ``call()`` for services,
    ``set_parameters()`` / ``get_parameters()`` on another node, and
    ``wait_until()`` for anything else. Several harnesses can live in one
    process (each is its own context), e.g. a controller and a probe.

:func:`ros_args`
    ``--ros-args`` for a dict of parameters, formatted so that rclpy reads
    each value with the intended type (floats always with a decimal point,
    lists, strings, bools).

Everything waits with timeouts and raises ``TimeoutError`` naming what it
waited for; nothing here mocks ROS or DDS.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile

__all__ = ['ros_args', 'format_param', 'NodeProcess', 'SimulatorProcess', 'RosHarness', 'Collector',
           'stamp_ns', 'PYTHON']

#: How long a wait on DDS discovery may take here (a participant's periodic announcement can
#: be missed, and under load the next one, seconds later, is what pairs two endpoints).
DISCOVERY_TIMEOUT_S = 20.0
#: How long a node's process may take to come up: on a loaded machine a start that compiles
#: kernels (a changed source invalidates numba's cache) takes a minute or more.
STARTUP_TIMEOUT_S = 180.0
#: How long a test waits for messages it expects from a running node (endpoints that may still be
#: pairing included): a bound for a hang, never a rate. At load 15-20 a process stalls for seconds.
DELIVERY_TIMEOUT_S = 30.0

#: The interpreter the tests run under (the venv's): children use the same.
PYTHON = sys.executable
SIM_NODE = 'truck_drivetrain_sim'


def stamp_ns(msg) -> int:
    """header.stamp of a message (or a builtin_interfaces/Time) in integer ns."""
    s = msg.header.stamp if hasattr(msg, 'header') else msg
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def format_param(value: Any) -> str:
    """A parameter value as ``-p name:=VALUE`` text that rclpy parses back to the same type.

    Floats keep a decimal point (``100.0``, not ``100``, which would be an
    integer), infinities are ``.inf``, lists are YAML flow sequences,
    strings are quoted when YAML would read them as something else.
    """
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return '.nan'
        if math.isinf(value):
            return '.inf' if value > 0 else '-.inf'
        text = repr(value)
        return text if any(c in text for c in '.e') else text + '.0'
    if isinstance(value, (list, tuple)):
        return '[' + ','.join(format_param(v) for v in value) + ']'
    if isinstance(value, (str, os.PathLike)):
        text = str(value)
        if text == '' or text.lower() in ('true', 'false', 'yes', 'no', 'on', 'off', 'null', '~'):
            return f"'{text}'"
        try:
            float(text)
            return f"'{text}'"
        except ValueError:
            return text
    raise TypeError(f'parameter value {value!r} of type {type(value).__name__}; '
                    'expected bool, int, float, str or a list of them')


def ros_args(params: Mapping[str, Any] | None = None, params_file: str | os.PathLike | None = None,
             namespace: str | None = None, remaps: Mapping[str, str] | None = None,
             log_level: str | None = None) -> list[str]:
    """``['--ros-args', ...]`` for the given parameters, file, namespace and remappings."""
    out = ['--ros-args']
    if params_file is not None:
        out += ['--params-file', str(params_file)]
    for name, value in (params or {}).items():
        out += ['-p', f'{name}:={format_param(value)}']
    if namespace:
        out += ['-r', f'__ns:={namespace}']
    for src, dst in (remaps or {}).items():
        out += ['-r', f'{src}:={dst}']
    if log_level:
        out += ['--log-level', log_level]
    return out


class NodeProcess:
    """One of the package's executables in a child process.

    Parameters
    ----------
    executable : str
        Module under ``truck_drivetrain.nodes`` (``simulator``, ``analyser``, ...).
    params, params_file, namespace, remaps, log_level
        See :func:`ros_args`.
    args : list of str, optional
        Extra arguments before ``--ros-args``.
    env : mapping, optional
        Extra environment variables for the child.
    cwd : path, optional
        Working directory of the child (default: this process's).

    Attributes
    ----------
    returncode : int or None
        Set once the process has exited.
    log_path : Path
        File holding the child's stdout and stderr.
    """

    def __init__(self, executable: str = 'simulator', *, params: Mapping[str, Any] | None = None,
                 params_file=None, namespace: str | None = None, remaps: Mapping[str, str] | None = None,
                 log_level: str | None = None, args: Iterable[str] = (), env: Mapping[str, str] | None = None,
                 cwd=None):
        self.executable = executable
        self.argv = [PYTHON, '-m', f'truck_drivetrain.nodes.{executable}', *args,
                     *ros_args(params, params_file, namespace, remaps, log_level)]
        self.env = {**os.environ, 'PYTHONUNBUFFERED': '1', 'PYTHONFAULTHANDLER': '1', **(env or {})}
        self.cwd = cwd
        self.namespace = namespace
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None
        fd, name = tempfile.mkstemp(prefix=f'{executable}-', suffix='.log')
        os.close(fd)
        self.log_path = Path(name)
        self.started_at: float | None = None

    # -- life cycle ---------------------------------------------------------------------
    def start(self) -> 'NodeProcess':
        """Start the child (returns at once; use :meth:`wait_ready` or a topic to know it is up)."""
        self._log = open(self.log_path, 'wb')
        self.started_at = time.monotonic()
        self.proc = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=self.env, cwd=self.cwd)
        return self

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        """True while the child runs."""
        return self.proc is not None and self.proc.poll() is None

    def wait_exit(self, timeout: float = 10.0) -> int:
        """Wait for the child to end by itself; returns its exit code (TimeoutError if it does not)."""
        try:
            self.returncode = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f'{self.executable} (pid {self.pid}) still running after {timeout:g} s; '
                               f'log:\n{self.output[-3000:]}') from None
        self._log.close()
        return self.returncode

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Send ``sig`` and wait up to ``timeout`` s; SIGKILL after that. Returns the exit code."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.returncode = self.proc.returncode
        if not self._log.closed:
            self._log.close()
        return self.returncode

    def kill(self) -> int:
        """SIGKILL: the process gets no chance to clean up (what a crash or OOM does)."""
        return self.stop(signal.SIGKILL, timeout=5.0)

    @property
    def output(self) -> str:
        """Everything the child wrote to stdout and stderr so far."""
        try:
            return self.log_path.read_text(errors='replace')
        except FileNotFoundError:
            return ''

    def __enter__(self) -> 'NodeProcess':
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop(signal.SIGINT, timeout=5.0)


class SimulatorProcess(NodeProcess):
    """The simulator node in a child process (see :class:`NodeProcess`).

    ``SimulatorProcess(params={...})``; ``params_file`` defaults to none (the
    node's built-in defaults are Table 1), pass ``config/truck.yaml`` to
    exercise the file.
    """

    def __init__(self, **kwargs):
        super().__init__('simulator', **kwargs)

    @property
    def node_name(self) -> str:
        """Fully qualified node name, e.g. ``/truck_drivetrain_sim`` or ``/ns/truck_drivetrain_sim``."""
        ns = (self.namespace or '').rstrip('/')
        if ns and not ns.startswith('/'):
            ns = '/' + ns
        return f'{ns}/{SIM_NODE}'

    def topic(self, relative: str) -> str:
        """A relative topic of the node resolved in its namespace."""
        ns = (self.namespace or '').strip('/')
        return f'/{ns}/{relative}' if ns else f'/{relative}'

    def wait_ready(self, ros: 'RosHarness', timeout: float = 20.0) -> None:
        """Wait until the node's services answer discovery (it has declared everything and runs).

        Raises RuntimeError with the node's log if it exits first.
        """
        from std_srvs.srv import Trigger
        client = ros.node.create_client(Trigger, f'{self.node_name}/step')
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                if not self.alive():
                    raise RuntimeError(f'the simulator exited with {self.proc.returncode} before it was '
                                       f'ready; log:\n{self.output[-3000:]}')
                if client.wait_for_service(timeout_sec=0.1):
                    return
            raise TimeoutError(f'the simulator was not ready within {timeout:g} s; log:\n{self.output[-3000:]}')
        finally:
            ros.node.destroy_client(client)


class Collector:
    """Messages received on one subscription, with their receive times (thread-safe).

    Attributes
    ----------
    messages : list of (receive monotonic ns, message)
    """

    def __init__(self, keep: Callable[[Any], Any] | None = None):
        self._lock = threading.Condition()
        self.messages: list[tuple[int, Any]] = []
        self._keep = keep
        self.callbacks: list[Callable[[Any], None]] = []

    def __call__(self, msg) -> None:
        now = time.monotonic_ns()
        item = msg if self._keep is None else self._keep(msg)
        with self._lock:
            self.messages.append((now, item))
            self._lock.notify_all()
        for cb in self.callbacks:
            cb(msg)

    def __len__(self) -> int:
        return len(self.messages)

    def snapshot(self) -> list:
        """The messages so far (without receive times)."""
        with self._lock:
            return [m for _, m in self.messages]

    def times(self) -> list[int]:
        """Receive times so far, monotonic ns."""
        with self._lock:
            return [t for t, _ in self.messages]

    def last(self):
        with self._lock:
            return self.messages[-1][1] if self.messages else None

    def clear(self) -> None:
        with self._lock:
            self.messages.clear()

    def wait_for(self, count: int = 1, timeout: float = 5.0,
                 where: Callable[[Any], bool] | None = None, start: int = 0) -> bool:
        """Wait until ``count`` messages (matching ``where``, if given) have come; False on timeout.

        ``start``: count only messages from that index on (``len(collector)``
        before an action: what came after it).
        """
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                have = (len(self.messages) - start if where is None
                        else sum(1 for _, m in self.messages[start:] if where(m)))
                if have >= count:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.05))


class RosHarness:
    """A test-side ROS 2 node in its own context, spun in a background thread.

    Parameters
    ----------
    name : str
        Node name (unique per test is kinder to ``ros2 node list``).
    use_sim_time : bool
        Follow /clock (for checking fast/lockstep mode).
    """

    def __init__(self, name: str = 'test_harness', use_sim_time: bool = False):
        self.context = Context()
        rclpy.init(context=self.context)
        overrides = [Parameter('use_sim_time', Parameter.Type.BOOL, use_sim_time)]
        self.node = Node(name, context=self.context, parameter_overrides=overrides)
        self._clients: dict = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f'{name}-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        # spin_once in a loop, not spin(): close() must be able to end this thread before the
        # executor and the node go (rclpy's Executor.shutdown destroys its guard conditions
        # under a wait still in progress: InvalidHandle / NoneType.handle in this thread)
        try:
            while not self._stop.is_set():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, rclpy.executors.ShutdownException):
            pass

    # -- topics ---------------------------------------------------------------------------
    def subscribe(self, topic: str, msg_type, qos: QoSProfile | int = 100,
                  keep: Callable[[Any], Any] | None = None) -> Collector:
        """Collect every message on ``topic`` (``keep`` may reduce each to what the test needs)."""
        col = Collector(keep)
        self.node.create_subscription(msg_type, topic, col, qos)
        return col

    def publisher(self, topic: str, msg_type, qos: QoSProfile | int = 100):
        """A publisher on ``topic`` (wait for its subscribers with :meth:`wait_for_subscribers`)."""
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = DISCOVERY_TIMEOUT_S) -> None:
        """Wait until ``publisher`` is matched with ``count`` subscriptions (TimeoutError if not)."""
        if not self.wait_until(lambda: publisher.get_subscription_count() >= count, timeout):
            raise TimeoutError(f'{publisher.topic_name}: {publisher.get_subscription_count()} '
                               f'subscriber(s) after {timeout:g} s; expected {count}')

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = DISCOVERY_TIMEOUT_S) -> None:
        """Wait until ``count`` publishers of ``topic`` are known (TimeoutError if not)."""
        if not self.wait_until(lambda: self.node.count_publishers(topic) >= count, timeout):
            raise TimeoutError(f'{topic}: {self.node.count_publishers(topic)} publisher(s) after '
                               f'{timeout:g} s; expected {count}')

    @staticmethod
    def wait_until(predicate: Callable[[], bool], timeout: float = 5.0, interval: float = 0.01) -> bool:
        """Poll ``predicate`` until it is true (True) or ``timeout`` s pass (False)."""
        deadline = time.monotonic() + timeout
        while True:
            if predicate():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(interval)

    # -- services and parameters -------------------------------------------------------------
    def call(self, srv_type, name: str, request=None, timeout: float = DISCOVERY_TIMEOUT_S):
        """Call a service and return its response (TimeoutError naming the service if none).

        One client per service, kept for the harness's life: a fresh client's request can be
        answered before the server has matched the client's reply reader, and that answer is
        lost (Fast DDS); a kept client is matched from its second call on.
        """
        key = (srv_type, name)
        client = self._clients.get(key)
        if client is None:
            client = self._clients[key] = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} not available after {timeout:g} s')
        future = client.call_async(request if request is not None else srv_type.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            raise TimeoutError(f'service {name} did not answer within {timeout:g} s')
        return future.result()

    def set_parameters(self, node_name: str, values: Mapping[str, Any], timeout: float = DISCOVERY_TIMEOUT_S):
        """Set parameters of another node; returns its SetParametersResult list (one per value)."""
        from rcl_interfaces.srv import SetParameters
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return self.call(SetParameters, f'{node_name}/set_parameters', req, timeout).results

    def get_parameters(self, node_name: str, names: Iterable[str], timeout: float = DISCOVERY_TIMEOUT_S) -> dict:
        """Values of another node's parameters, by name (Python values)."""
        from rcl_interfaces.srv import GetParameters
        names = list(names)
        req = GetParameters.Request(names=names)
        res = self.call(GetParameters, f'{node_name}/get_parameters', req, timeout)
        from rclpy.parameter import parameter_value_to_python
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def describe_parameters(self, node_name: str, names: Iterable[str], timeout: float = DISCOVERY_TIMEOUT_S) -> dict:
        """ParameterDescriptors of another node's parameters, by name."""
        from rcl_interfaces.srv import DescribeParameters
        names = list(names)
        res = self.call(DescribeParameters, f'{node_name}/describe_parameters',
                        DescribeParameters.Request(names=names), timeout)
        return dict(zip(names, res.descriptors))

    # -- end ----------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop spinning (the thread ends first), then the executor, the node and the context."""
        self._stop.set()
        self._thread.join(30.0)   # one callback at most: far less, unless the machine stalls
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> 'RosHarness':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- loops that start on a matched graph ---------------------------------------------------------


def wait_for_match(endpoint, count: int = 1, timeout: float = DISCOVERY_TIMEOUT_S) -> None:
    """Wait until a publisher or subscription is matched with ``count`` endpoints of the other kind.

    The count is what DDS has paired with this very endpoint (a publisher's
    subscriptions, a subscription's publishers), not what the graph knows of
    the topic: discovery matches endpoints one by one, so a name in the graph
    is not yet a path for data. TimeoutError naming the endpoint if not.
    """
    is_pub = hasattr(endpoint, 'get_subscription_count')
    matched = endpoint.get_subscription_count if is_pub else endpoint.get_publisher_count
    if not RosHarness.wait_until(lambda: matched() >= count, timeout):
        what = 'publisher' if is_pub else 'subscription'
        other = 'subscription' if is_pub else 'publisher'
        raise TimeoutError(f'{what} on {endpoint.topic_name}: matched with {matched()} {other}(s) '
                           f'after {timeout:g} s; expected {count}')


def lockstep_controller(ros: RosHarness, answer: Callable[[Any], float], *, sim: SimulatorProcess | None = None,
                        state_topic: str = '/vehicle/acceleration', state_type=None,
                        command_topic: str = '/engine/torque', keep: Callable[[Any], Any] | None = stamp_ns,
                        timeout: float = DISCOVERY_TIMEOUT_S, startup_timeout: float = STARTUP_TIMEOUT_S) -> Collector:
    """A controller that answers each state with one Float64 command, ``answer(state)``.

    It starts on a matched graph. Its command writer is matched with the
    simulator's reader before it subscribes to the state, so even its first
    answer (to the state at t = 0, which the simulator keeps for a late
    joiner) reaches the simulator; a command written before that match is
    lost, and a lockstep simulator would wait for it for ever. Then its state
    subscription is matched with the simulator's writer. ``sim``: first wait
    until that simulator is up (its log if it exits; within
    ``startup_timeout``), each discovery then within ``timeout``. Returns the
    :class:`Collector` of the states it answered (``keep`` applied).
    """
    from geometry_msgs.msg import AccelStamped
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from std_msgs.msg import Float64
    if sim is not None:
        sim.wait_ready(ros, timeout=startup_timeout)
    command = ros.publisher(command_topic, Float64, 10)
    wait_for_match(command, 1, timeout)
    seen = Collector(keep)
    seen.callbacks.append(lambda msg: command.publish(Float64(data=float(answer(msg)))))
    # The latest state, kept for a late joiner: what a lockstep simulator offers.
    latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = ros.node.create_subscription(state_type or AccelStamped, state_topic, seen, latest)
    wait_for_match(sub, 1, timeout)
    return seen


def probe_node(ros: RosHarness, listen: Mapping[str, Any], send: Mapping[str, Any], depth: int = 1000,
               timeout: float = STARTUP_TIMEOUT_S) -> tuple[dict[str, Collector], dict[str, Any]]:
    """Stand in for a node's neighbours: collect what it sends, publish what it reads.

    ``listen``: topic -> message type of each output (a Float64 or Int32: its
    ``data`` is collected); ``send``: topic -> message type of each input.
    Both with ``depth``-deep queues, so that a sample per answer never drops
    one. Returns (collectors, publishers) by topic, each publisher matched
    with the node's reader (within ``timeout``: the node may still be coming up).
    """
    got = {topic: ros.subscribe(topic, kind, depth, keep=lambda m: m.data) for topic, kind in listen.items()}
    pubs = {topic: ros.publisher(topic, kind, depth) for topic, kind in send.items()}
    for pub in pubs.values():
        ros.wait_for_subscribers(pub, timeout=timeout)
    return got, pubs
