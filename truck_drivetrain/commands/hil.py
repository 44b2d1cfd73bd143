"""`truck-drivetrain hil`: the HIL set of nodes (simulator, torque_profile, comfort_controller, comfort_monitor) without launch.

The same processes as ``launch/hil.launch.py``, for a pip install where
there is no ``ros2 launch``: each is ``truck-drivetrain run NAME --ros-args
...`` in a child process. :func:`hil_set` is the one definition of the set
(which executables, with which parameters and remappings); the command
starts it and test/test_launch.py checks the launch files against it.

Wiring (as examples/hil_tip_in.py)::

    torque_profile --driver/torque--> comfort_controller --engine/torque--> simulator
                                          ^--- drivetrain/joint_states ----'  |
    comfort_monitor <--------------------- vehicle/acceleration --------------'
          `--> comfort (ISO 2631-1 metrics, DiagnosticArray)

The controller is always in the loop; ``--no-controller`` sets its
``enabled`` to false, which passes the driver's request through unchanged
(the open loop through the same node, so both runs record the same topics).
Clock modes: in ``lockstep`` (the default) the simulator advances one
publish period per command, the profile follows /clock and the controller
pairs the n-th request with the n-th state, so a run is reproducible to the
bit (the offline :func:`truck_drivetrain.controllers.simulate_loop` gives
the same numbers); ``fast`` and ``realtime`` run without waiting for the
loop. torque_profile, which starts the loop, is started last, once
comfort_monitor is subscribed to the acceleration, so the metrics cover
the run from t = 0.

Exit codes: 0 when every process exited 0 (the simulator after its
``--duration``, or all of them after Ctrl-C / SIGTERM, which is forwarded
to each as SIGINT); 1 with a one-line reason if one failed or did not stop;
2 for bad input; 130 for a Ctrl-C that came while a node was still
starting (before it handles signals).
"""
from __future__ import annotations

import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ['HilProcess', 'hil_set', 'controller_settings', 'ros_arguments', 'register',
           'CLOCK_MODES', 'PUBLISH_RATE', 'DRIVER_TOPIC', 'MANOEUVRE', 'STOP_TIMEOUT_S']

CLOCK_MODES = ('lockstep', 'fast', 'realtime')
#: Simulator publish rate = torque_profile rate = controller rate, Hz (lockstep needs them equal).
PUBLISH_RATE = 100.0
#: Where torque_profile's request goes; the controller reads it and commands engine/torque.
DRIVER_TOPIC = 'driver/torque'
#: The driver's manoeuvre: tip-in 150 -> 825 N·m at t_on, tip-out at t_off (s).
MANOEUVRE = {'manoeuvre': 'tip_in_out', 't_on': 5.0, 't_off': 8.0}
#: How long a process may take to exit after SIGINT before it is killed, s.
STOP_TIMEOUT_S = 20.0
#: Subscribers that must be matched before torque_profile, which starts the loop, is started:
#: comfort_monitor on the acceleration, so that its metrics cover the run from t = 0 (in
#: lockstep and fast the simulation runs ahead of a slow start-up). Waited for at most
#: LISTENER_TIMEOUT_S of wall time.
LISTENERS_BEFORE_DRIVER = {'/vehicle/acceleration': 1}
LISTENER_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class HilProcess:
    """One process of the HIL set: an executable of the package and its ROS arguments.

    ``parameters`` are node parameters (SI values), ``remaps`` topic
    remappings, ``params_file`` a ROS 2 params YAML given before them.
    """

    executable: str
    parameters: dict = field(default_factory=dict)
    remaps: dict = field(default_factory=dict)
    params_file: str | None = None


def controller_settings(model: str = 'series', params_file: str | None = None) -> dict:
    """The comfort_controller parameters that follow the truck: ``ratio`` (-) and ``torque_max`` (N·m).

    ``ratio`` is ω_flywheel/ω_wheel of the rigid driveline of ``model``
    (:func:`truck_drivetrain.controllers.speed_ratio`: i1·i2·i3·i4 for
    ``series``, its inverse for ``paper``), ``torque_max`` the truck's
    M_emax, both of the parameters in ``params_file`` (a ROS 2 params YAML;
    default: Table 1), so a params file with other gears or another engine
    keeps the controller right.
    """
    from ..controllers import speed_ratio
    from ..model import DrivetrainModel
    from ..params import Params, load_params
    params = load_params(params_file) if params_file else Params()
    return {'ratio': float(speed_ratio(DrivetrainModel(params, model))),
            'torque_max': float(params.M_emax)}


def hil_set(model: str = 'series', clock_mode: str = 'lockstep', record_path: str = '',
            controller: bool = True, duration: float = 14.0,
            params_file: str | None = None) -> list[HilProcess]:
    """The HIL set in start order: simulator, comfort_monitor, comfort_controller, torque_profile.

    Parameters
    ----------
    model : str
        Simulator model variant, ``series`` (rolls) or ``paper``.
    clock_mode : str
        ``lockstep``, ``fast`` or ``realtime`` (the simulator's ``clock_mode``).
    record_path : str
        MCAP file the simulator records to; empty: no recording.
    controller : bool
        False: the controller passes the driver's request through (open loop).
    duration : float
        Simulated time after which the simulator stops, s; 0: until stopped.
    params_file : str, optional
        Truck parameters (ROS 2 params YAML, as config/truck.yaml) for the simulator.
    """
    if clock_mode not in CLOCK_MODES:
        raise ValueError(f"clock_mode '{clock_mode}'; expected one of {', '.join(CLOCK_MODES)}")
    sim_time = clock_mode != 'realtime'
    return [
        HilProcess('simulator', {'model': model, 'clock_mode': clock_mode,
                                 'publish_rate': PUBLISH_RATE, 'duration': float(duration),
                                 'record_path': str(record_path)}, params_file=params_file),
        HilProcess('comfort_monitor', {'sample_rate': PUBLISH_RATE}),
        HilProcess('comfort_controller', {'enabled': bool(controller),
                                          # lockstep: the n-th request answers the n-th state
                                          'pair_driver': clock_mode == 'lockstep',
                                          **controller_settings(model, params_file)}),
        HilProcess('torque_profile', {**MANOEUVRE, 'rate': PUBLISH_RATE, 'use_sim_time': sim_time},
                   {'engine/torque': DRIVER_TOPIC}),
    ]


def _value_text(value) -> str:
    """A parameter value as ``-p name:=TEXT`` that the node parses back to the same type."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):   # a YAML sequence of the items' own texts (an array parameter)
        return '[' + ', '.join(_value_text(v) for v in value) + ']'
    if isinstance(value, float):
        text = repr(value)
        return text if any(c in text for c in '.en') else text + '.0'
    if isinstance(value, int):
        return str(value)
    text = str(value)
    import json

    import yaml
    # rcl reads the text as YAML: quote a string that YAML would read as something else
    # (a JSON string is a YAML double-quoted scalar)
    return text if text and yaml.safe_load(text) == text else json.dumps(text)


def ros_arguments(p: HilProcess) -> list[str]:
    """``['--ros-args', ...]`` for ``p``, one process of the set: its params file, parameters, remaps."""
    out = ['--ros-args']
    if p.params_file:
        out += ['--params-file', str(p.params_file)]
    for name, value in p.parameters.items():
        out += ['-p', f'{name}:={_value_text(value)}']
    for src, dst in p.remaps.items():
        out += ['-r', f'{src}:={dst}']
    return out


def _model_choice(text: str) -> str:
    from .common import _variant   # the model only when parsed: parsers stay light
    return _variant(text)


def register(sub):
    """Add the ``hil`` subcommand to ``sub`` (the CLI's subparsers)."""
    import argparse
    p = sub.add_parser('hil', help='start the HIL set: simulator, torque_profile, comfort_controller, '
                       'comfort_monitor (what launch/hil.launch.py starts)',
                       description=__doc__.split('\n\n')[0])
    p.add_argument('--model', type=_model_choice, default='series', metavar='series|paper|MODULE:NAME',
                   help="simulator model variant (default series, the one that rolls), or a variant of your "
                        "own as 'package.module:NAME'")
    p.add_argument('--record', metavar='RUN.mcap', default='',
                   help='record the run to this MCAP file (must not exist); default: no recording')
    p.add_argument('--controller', action=argparse.BooleanOptionalAction, default=True,
                   help='comfort_controller on (default) or, with --no-controller, passing the '
                        "driver's request through")
    p.add_argument('--duration', type=float, default=14.0, metavar='S',
                   help='simulated seconds after which the simulator stops and the rest are '
                        'stopped (default 14: the tip-in at 5 s, the tip-out at 8 s and settling); '
                        '0: run until Ctrl-C')
    p.add_argument('--clock-mode', choices=CLOCK_MODES, default='lockstep',
                   help='simulator clock (default lockstep: the closed loop reproducible to the bit)')
    p.add_argument('--params-file', metavar='YAML', default=None,
                   help='truck parameters for the simulator and the controller (ROS 2 params YAML, '
                        'as config/truck.yaml); default: Table 1')
    p.set_defaults(func=run)


def _check_args(args) -> None:
    from ..cli import InputError
    if not args.duration >= 0 or args.duration == float('inf'):
        raise InputError(f'--duration {args.duration:g}: expected a finite number of seconds >= 0')
    if args.record and Path(args.record).exists():
        raise InputError(f'--record {args.record}: the file exists already; expected a new path '
                         '(the simulator never overwrites a recording)')
    if args.params_file and not Path(args.params_file).is_file():
        raise InputError(f'--params-file {args.params_file}: no such file')


def run(args) -> int:
    """Start the set, wait for the simulator (or Ctrl-C), stop the rest; 0 if all exited 0."""
    _check_args(args)
    record = str(Path(args.record).resolve()) if args.record else ''
    params_file = str(Path(args.params_file).resolve()) if args.params_file else None
    procs = hil_set(args.model, args.clock_mode, record, args.controller, args.duration, params_file)
    return _supervise(procs, record)


def _supervise(procs: list[HilProcess], record: str) -> int:
    stop = {'signal': None}
    children: list[tuple[HilProcess, subprocess.Popen]] = []

    def on_signal(signum, frame):
        if stop['signal'] is not None:   # a second Ctrl-C: do not wait any longer
            for _, c in children:
                if c.poll() is None:
                    c.kill()
        stop['signal'] = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    failure = None
    try:
        for p in procs:
            if p is procs[-1] and not _wait_for_listeners(LISTENERS_BEFORE_DRIVER, stop, children):
                break
            argv = ['run', p.executable, *ros_arguments(p)]
            # Own session: a Ctrl-C in the terminal reaches this process only, which forwards
            # it once (a second SIGINT makes the simulator give up closing its recording).
            child = subprocess.Popen([sys.executable, '-m', 'truck_drivetrain', *argv],
                                     start_new_session=True)
            children.append((p, child))
            print(f'hil: started {p.executable} (pid {child.pid}): truck-drivetrain '
                  f'{shlex.join(argv)}', flush=True)
        sim = children[0][1]
        while stop['signal'] is None and sim.poll() is None and failure is None:
            failure = _early_failure(children[1:])
            time.sleep(0.1)
        failure = failure or _early_failure(children)
        reason = (f"{stop['signal']}" if stop['signal'] else
                  'the simulator ended' if sim.poll() is not None else failure)
        print(f'hil: stopping ({reason}): SIGINT to every process still running', flush=True)
    finally:
        for _, c in children:
            if c.poll() is None:
                c.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for p, c in children:
            try:
                c.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.kill()
                c.wait()
                failure = failure or (f'{p.executable} (pid {c.pid}) did not exit within '
                                      f'{STOP_TIMEOUT_S:g} s of SIGINT; killed')
        for s, h in old.items():
            signal.signal(s, h)
    codes = {p.executable: c.returncode for p, c in children}
    print('hil: exit codes ' + ', '.join(f'{n} {rc}' for n, rc in codes.items()), flush=True)
    # A Ctrl-C that comes while a node is still importing ends it before it handles signals:
    # that is the user's stop, not a failure of the node.
    early = [n for n, rc in codes.items() if rc == -signal.SIGINT]
    if stop['signal'] is not None and failure is None and early:
        print(f"truck-drivetrain hil: interrupted while {', '.join(early)} "
              f"{'was' if len(early) == 1 else 'were'} still starting", file=sys.stderr)
        return 130
    if failure is None:
        bad = [(n, rc) for n, rc in codes.items() if rc != 0]
        if bad:
            failure = ', '.join(f'{n} exited with code {rc}' for n, rc in bad)
    if failure is not None:
        print(f'truck-drivetrain hil: error: {failure}', file=sys.stderr)
        return 1
    if record:
        print(f'hil: recorded {record}')
    return 0


def _early_failure(children) -> str | None:
    """A one-line reason if one of ``children`` (HilProcess, Popen) already exited non-zero."""
    for p, c in children:
        if c.poll() not in (None, 0):
            return f'{p.executable} exited with code {c.returncode}'
    return None


def _wait_for_listeners(topics: dict, stop: dict, children) -> bool:
    """Wait until each of ``topics`` (name -> count) has that many subscribers; False to give up.

    Gives up (False) on a stop request in ``stop`` or when one of
    ``children`` has failed; after LISTENER_TIMEOUT_S s of wall time it says
    so and goes on (True). The graph is read from a node of our own.
    """
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    context = rclpy.Context()
    # our SIGINT handler stays in place (rclpy's would take it over)
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = Node('truck_drivetrain_hil', context=context, start_parameter_services=False,
                enable_rosout=False)
    try:
        deadline = time.monotonic() + LISTENER_TIMEOUT_S
        while time.monotonic() < deadline:
            if stop['signal'] is not None or _early_failure(children):
                return False
            if all(node.count_subscribers(t) >= n for t, n in topics.items()):
                return True
            time.sleep(0.1)
        print(f"hil: {', '.join(topics)} not subscribed after {LISTENER_TIMEOUT_S:g} s; "
              'starting the driver anyway', flush=True)
        return True
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
