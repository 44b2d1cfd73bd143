"""The launch files and `truck-drivetrain hil`: what they start exists, and the HIL set runs over DDS.

``launch`` and ``launch_ros`` are not on PyPI, so the launch files are read
with :mod:`ast` (never imported) and checked against the package itself:
every executable is a console script of the installed distribution, every
parameter is one the running node declares (asked over DDS with
rcl_interfaces/ListParameters), every LaunchConfiguration is a declared
argument, and the set of nodes is the one
:func:`truck_drivetrain.commands.hil.hil_set` defines for
`truck-drivetrain hil`. Where ``launch_ros`` imports (a Jazzy install), the
HIL launch file also runs for real from a colcon install space.
"""
import ast
import importlib
import importlib.metadata
import importlib.util
import os
import subprocess
from pathlib import Path

import numpy as np
import psutil
import pytest

from nodetools import PYTHON, STARTUP_TIMEOUT_S, NodeProcess, RosHarness
from truck_drivetrain.commands.hil import DRIVER_TOPIC, hil_set

SOURCE = Path(__file__).resolve().parents[1]
LAUNCH = {'hil': SOURCE / 'launch' / 'hil.launch.py',
          'simulator': SOURCE / 'launch' / 'simulator.launch.py'}
#: Arguments the issue names for both files, and the one hil.launch.py adds.
REQUIRED_ARGUMENTS = {'model', 'clock_mode', 'record_path', 'params_file'}
HIL_DURATION = 10.0   # s: past the tip-in at 5 s (the controller's ramp shows in the commands), and long
#                      enough in wall time (~3 s in lockstep) for comfort_monitor's 1 s reports to reach the test


def _call_name(node: ast.Call) -> str:
    f = node.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ''


def _literal(node):
    return node.value if isinstance(node, ast.Constant) else None


def launch_file_facts(path: Path) -> dict:
    """What a launch file declares and starts, read from its syntax tree (launch is not imported).

    Returns ``arguments`` (DeclareLaunchArgument names), ``configurations``
    (LaunchConfiguration names used) and ``nodes``: one dict per
    launch_ros Node call with ``package``, ``executable``, ``name``,
    ``parameters`` (every key of every dict literal in ``parameters=``) and
    ``remaps`` (the ``remappings=`` pairs).
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    facts = {'arguments': [], 'configurations': set(), 'nodes': [], 'functions': set()}
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            facts['functions'].add(node.name)
        if not isinstance(node, ast.Call):
            continue
        name = _call_name(node)
        if name == 'DeclareLaunchArgument':
            first = node.args[0] if node.args else next(k.value for k in node.keywords if k.arg == 'name')
            assert _literal(first), f'{path.name}: DeclareLaunchArgument without a literal name'
            facts['arguments'].append(_literal(first))
        elif name == 'LaunchConfiguration':
            assert node.args and _literal(node.args[0]), f'{path.name}: LaunchConfiguration without a literal name'
            facts['configurations'].add(_literal(node.args[0]))
        elif name == 'Node':
            kw = {k.arg: k.value for k in node.keywords}
            params = set()
            for sub in ast.walk(kw['parameters']) if 'parameters' in kw else ():
                if isinstance(sub, ast.Dict):
                    for key in sub.keys:
                        assert isinstance(_literal(key), str), (
                            f'{path.name}: a parameter name that is not a literal string: '
                            f'{ast.unparse(key)}')
                        params.add(_literal(key))
            remaps = {}
            for pair in kw['remappings'].elts if 'remappings' in kw else ():
                remaps[_literal(pair.elts[0])] = _evaluate_constant(pair.elts[1], tree)
            facts['nodes'].append({'package': _evaluate_constant(kw['package'], tree),
                                   'executable': _literal(kw.get('executable')),
                                   'name': _literal(kw.get('name')),
                                   'parameters': params, 'remaps': remaps})
    return facts


def _evaluate_constant(node, tree):
    """A literal, a module-level NAME = 'literal' of the file, or a name it imports from commands.hil."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name):
        for stmt in tree.body:
            if (isinstance(stmt, ast.Assign) and isinstance(stmt.value, ast.Constant)
                    and any(isinstance(t, ast.Name) and t.id == node.id for t in stmt.targets)):
                return stmt.value.value
        for imp in ast.walk(tree):
            if (isinstance(imp, ast.ImportFrom) and imp.module == 'truck_drivetrain.commands.hil'
                    and node.id in {a.name for a in imp.names}):
                return getattr(importlib.import_module(imp.module), node.id)
    raise AssertionError(f'cannot read {ast.unparse(node)} without running the launch file')


@pytest.fixture(scope='module')
def facts():
    return {name: launch_file_facts(path) for name, path in LAUNCH.items()}


def console_scripts() -> set:
    """The console scripts of the installed truck_drivetrain distribution (setup.py's entry points)."""
    dist = importlib.metadata.distribution('truck_drivetrain')
    return {ep.name for ep in dist.entry_points if ep.group == 'console_scripts'}


# ---------------------------------------------------------------------- read from the files
def test_both_launch_files_take_model_clock_mode_record_path_and_params_file(facts):
    for name, f in facts.items():
        assert REQUIRED_ARGUMENTS <= set(f['arguments']), (name, f['arguments'])
        assert len(f['arguments']) == len(set(f['arguments'])), f'{name}: an argument declared twice'
        assert 'generate_launch_description' in f['functions']
    assert 'controller' in facts['hil']['arguments']


def test_every_launch_configuration_is_a_declared_argument_and_every_argument_is_used(facts):
    for name, f in facts.items():
        undeclared = f['configurations'] - set(f['arguments'])
        assert not undeclared, f'{name}.launch.py uses undeclared argument(s) {sorted(undeclared)}'
        unused = set(f['arguments']) - f['configurations']
        assert not unused, f'{name}.launch.py declares argument(s) it never uses: {sorted(unused)}'


def test_every_executable_is_a_console_script_of_the_package(facts):
    scripts = console_scripts()
    for name, f in facts.items():
        assert f['nodes'], f'{name}.launch.py starts no node'
        for n in f['nodes']:
            assert n['package'] == 'truck_drivetrain', n
            assert n['executable'] in scripts, (
                f"{name}.launch.py starts '{n['executable']}', which is not a console script of "
                f'truck_drivetrain (it has: {sorted(scripts)})')


def test_the_nodes_keep_their_own_names(facts):
    # ros2 param / ros2 service, the README and the ListParameters check below use these names
    for f in facts.values():
        for n in f['nodes']:
            module = importlib.import_module(f"truck_drivetrain.nodes.{n['executable']}")
            assert n['name'] == module.NODE_NAME, n


def test_the_launch_files_start_the_hil_table(facts):
    table = hil_set()
    hil = facts['hil']['nodes']
    assert [n['executable'] for n in hil] == [p.executable for p in table]
    for n, p in zip(hil, table):
        assert n['parameters'] == set(p.parameters), (
            f"{n['executable']}: hil.launch.py sets {sorted(n['parameters'])}, "
            f'truck-drivetrain hil sets {sorted(p.parameters)}')
        assert n['remaps'] == p.remaps, n['executable']
    assert table[-1].remaps == {'engine/torque': DRIVER_TOPIC}
    (sim,) = facts['simulator']['nodes']
    assert sim['executable'] == table[0].executable
    assert sim['parameters'] == set(table[0].parameters)


def test_the_ast_reader_sees_a_renamed_parameter(tmp_path):
    # The checks above can fail: a launch file with a typo is caught.
    text = LAUNCH['hil'].read_text().replace("'pair_driver'", "'pair_drivr'")
    bad = tmp_path / 'bad.launch.py'
    bad.write_text(text)
    nodes = {n['executable']: n for n in launch_file_facts(bad)['nodes']}
    assert 'pair_drivr' in nodes['comfort_controller']['parameters']
    assert nodes['comfort_controller']['parameters'] != set(hil_set()[2].parameters)


# ---------------------------------------------------------------------- the real nodes
@pytest.fixture(scope='module')
def declared_parameters():
    """Each node's parameter names, from the running node over DDS (ListParameters)."""
    from rcl_interfaces.srv import ListParameters
    names = {}
    procs = []
    try:
        for executable in ('simulator', 'comfort_monitor', 'comfort_controller', 'torque_profile'):
            module = importlib.import_module(f'truck_drivetrain.nodes.{executable}')
            params = {'clock_mode': 'lockstep'} if executable == 'simulator' else None
            procs.append((module.NODE_NAME, executable, NodeProcess(executable, params=params).start()))
        with RosHarness('launch_params') as ros:
            for node_name, executable, proc in procs:
                try:
                    reply = ros.call(ListParameters, f'/{node_name}/list_parameters', timeout=STARTUP_TIMEOUT_S)
                except TimeoutError:
                    pytest.fail(f'{executable} did not answer list_parameters:\n{proc.output[-2000:]}')
                names[executable] = set(reply.result.names)
    finally:
        for _, _, proc in procs:
            proc.stop()
    return names


def test_every_parameter_a_launch_file_or_the_hil_command_sets_is_declared_by_that_node(
        facts, declared_parameters):
    for name, f in facts.items():
        for n in f['nodes']:
            missing = n['parameters'] - declared_parameters[n['executable']]
            assert not missing, (f"{name}.launch.py sets {sorted(missing)} on {n['executable']}, "
                                 'which does not declare them')
    for p in hil_set():
        assert set(p.parameters) <= declared_parameters[p.executable], p


# ---------------------------------------------------------------------- running the set
def _kill_with_its_nodes(pid: int) -> None:
    """SIGKILL to `hil` and every node it started: they run in sessions of their own, so killing
    `hil` (or its process group) alone would leave them running."""
    try:
        family = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:   # it has just ended (and stopped its nodes)
        return
    for p in family:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(family, timeout=10)


def _hil(tmp_path, *args, timeout=180):
    proc = subprocess.Popen([PYTHON, '-m', 'truck_drivetrain', 'hil', *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env={**os.environ, 'PYTHONUNBUFFERED': '1'})
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill_with_its_nodes(proc.pid)
        out, err = proc.communicate()
        raise AssertionError(f'truck-drivetrain hil {" ".join(args)}: still running after {timeout} s '
                             f'(killed with its nodes)\n{(out + err)[-4000:]}') from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _offline(controller: bool):
    from truck_drivetrain.controllers import ComfortControlLaw, simulate_loop
    from truck_drivetrain.manoeuvres import build
    from truck_drivetrain.model import DrivetrainModel
    return simulate_loop(DrivetrainModel(variant='series'), ComfortControlLaw() if controller else None,
                         build('tip_in_out'), HIL_DURATION)


def test_hil_command_runs_the_closed_loop_over_dds_and_records_it(tmp_path):
    from truck_drivetrain.recording import read_signal
    from diagnostic_msgs.msg import DiagnosticArray
    bag = tmp_path / 'run.mcap'
    with RosHarness('hil_comfort') as ros:
        comfort = ros.subscribe('/comfort', DiagnosticArray, 10)
        proc = _hil(tmp_path, '--model', 'series', '--record', str(bag), '--duration',
                    str(HIL_DURATION), '--clock-mode', 'lockstep')
    out = proc.stdout + proc.stderr
    # comfort_monitor was listening before the loop started: it weighted every sample from t = 0
    reports = [{kv.key: float(kv.value) for kv in m.status[0].values} | {'t': m.header.stamp.sec
               + m.header.stamp.nanosec * 1e-9} for m in comfort.snapshot() if m.status[0].values]
    assert reports, f'no comfort metrics on /comfort during the run\n{out[-3000:]}'
    assert all(r['samples'] == round(r['t'] * 100) + 1 and r['gaps_filled'] == 0 for r in reports), reports
    assert proc.returncode == 0, out[-4000:]
    for p in hil_set():
        assert f'hil: started {p.executable} (pid ' in proc.stdout
    assert 'exit codes simulator 0, comfort_monitor 0, comfort_controller 0, torque_profile 0' in out
    a = read_signal(bag, '/vehicle/acceleration')          # the recording was closed: it reads
    cmd = read_signal(bag, '/engine/torque')                 # the controller's commands, as received
    assert len(a.values) == len(cmd.values) == int(HIL_DURATION * 100)
    offline = _offline(controller=True)
    # Lockstep with paired requests: the loop over DDS is the offline design's, to the bit ...
    np.testing.assert_array_equal(a.values, offline['acceleration'])
    # (the commands to the last bits: the acceleration they produced is equal to the bit)
    np.testing.assert_allclose(cmd.values, offline['torque'], rtol=1e-12, atol=1e-9)
    # ... and the commands are the controller's: the tip-in at 5 s ramps (1000 N·m/s), not a step
    at = lambda t: cmd.values[np.searchsorted(cmd.t, t - 1e-9)]  # noqa: E731
    assert at(4.99) == pytest.approx(150.0, abs=1.0)
    assert 155.0 < at(5.05) < 300.0
    assert read_signal(bag, '/engine/torque_applied').values.max() <= 825.0


def test_hil_command_without_the_controller_passes_the_driver_request_through(tmp_path):
    from truck_drivetrain.manoeuvres import build
    from truck_drivetrain.recording import read_signal
    bag = tmp_path / 'open.mcap'
    proc = _hil(tmp_path, '--record', str(bag), '--duration', str(HIL_DURATION), '--no-controller')
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert '-p enabled:=false' in proc.stdout
    cmd = read_signal(bag, '/engine/torque')
    np.testing.assert_array_equal(cmd.values, build('tip_in_out')(cmd.t + 1e-9))
    np.testing.assert_array_equal(read_signal(bag, '/vehicle/acceleration').values,
                                  _offline(controller=False)['acceleration'])


def test_hil_command_fails_with_one_line_when_a_process_fails(tmp_path):
    proc = _hil(tmp_path, '--record', str(tmp_path / 'no_such_dir' / 'run.mcap'), '--duration', '1')
    assert proc.returncode == 1, proc.stdout + proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last == 'truck-drivetrain hil: error: simulator exited with code 2', proc.stderr[-3000:]
    # the others were stopped, and stopped cleanly (torque_profile is not started without a loop):
    # 0, or 130 for a node the SIGINT reached while it was still importing (a loaded machine)
    (codes,) = [line for line in proc.stdout.splitlines() if line.startswith('hil: exit codes ')]
    codes = dict(item.split() for item in codes[len('hil: exit codes '):].split(', '))
    assert codes.pop('simulator') == '2'
    assert codes and set(codes.values()) <= {'0', '130'}, codes


def test_hil_command_refuses_a_recording_that_exists(tmp_path):
    bag = tmp_path / 'old.mcap'
    bag.write_bytes(b'keep me')
    proc = _hil(tmp_path, '--record', str(bag))
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith('truck-drivetrain hil: error: --record ')
    assert len(proc.stderr.strip().splitlines()) == 1
    assert bag.read_bytes() == b'keep me'
    assert 'hil: started' not in proc.stdout


# ---------------------------------------------------------------------- with launch itself
_RUN_LAUNCH = '''
import sys
import launch
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import AnyLaunchDescriptionSource
path, *args = sys.argv[1:]
service = launch.LaunchService(argv=args)
service.include_launch_description(launch.LaunchDescription([IncludeLaunchDescription(
    AnyLaunchDescriptionSource(path), launch_arguments=[tuple(a.split(':=', 1)) for a in args])]))
sys.exit(service.run())
'''


def _launch_ros_missing() -> str | None:
    """Why ``launch``/``launch_ros`` do not import here (None if they do), asked in a child: the
    test process does not load them."""
    have = subprocess.run([PYTHON, '-c', 'import launch, launch_ros.actions'], capture_output=True,
                          text=True, timeout=60)
    if have.returncode == 0:
        return None
    return (have.stderr.strip().splitlines() or ['no error text'])[-1]


_NO_LAUNCH_ROS = _launch_ros_missing()


@pytest.mark.skipif(_NO_LAUNCH_ROS is not None, reason=(
    'launch_ros does not import here (it is not on PyPI; a Jazzy install has it): the launch files '
    'are checked from their syntax, against the running nodes and through `truck-drivetrain hil` '
    f'only, not run by launch: {_NO_LAUNCH_ROS}'))
def test_hil_launch_file_runs_for_real_where_launch_ros_imports(tmp_path):
    """What ``ros2 launch truck_drivetrain hil.launch.py ...`` does, from a colcon install space."""
    from test_colcon import colcon_command
    from truck_drivetrain.recording import read_signal
    venv = Path(PYTHON).parent.parent
    env = {**os.environ, 'AMENT_PREFIX_PATH': str(venv),
           'PATH': f'{Path(PYTHON).parent}{os.pathsep}{os.environ.get("PATH", "")}'}
    install = tmp_path / 'install'
    build = subprocess.run([*colcon_command(), '--log-base', str(tmp_path / 'log'), 'build',
                            '--base-paths', str(SOURCE), '--build-base', str(tmp_path / 'build'),
                            '--install-base', str(install), '--event-handlers', 'console_direct-'],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    pkg = install / 'truck_drivetrain'
    site = next((pkg / 'lib').glob('python3*/site-packages'))
    env['AMENT_PREFIX_PATH'] = f'{pkg}{os.pathsep}{venv}'
    env['PYTHONPATH'] = f'{site}{os.pathsep}{os.environ.get("PYTHONPATH", "")}'
    bag = tmp_path / 'launched.mcap'
    run = subprocess.run([PYTHON, '-c', _RUN_LAUNCH,
                          str(pkg / 'share' / 'truck_drivetrain' / 'launch' / 'hil.launch.py'),
                          f'duration:={HIL_DURATION}', f'record_path:={bag}'],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=180)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-4000:]
    for executable in ('simulator', 'comfort_monitor', 'comfort_controller', 'torque_profile'):
        assert f'[{executable}-' in out and 'process has finished cleanly' in out
    np.testing.assert_array_equal(read_signal(bag, '/vehicle/acceleration').values,
                                  _offline(controller=True)['acceleration'])


@pytest.mark.parametrize('value', ['', '123', 'true', 'run.mcap', '/tmp/a b/run.mcap', "it's", 'null',
                                   1.0, 100.0, 1e-3, 5, True, False])
def test_parameter_text_reads_back_as_the_same_value_and_type(value):
    # rcl reads `-p name:=TEXT` as YAML; a string that looks like a number or a bool stays a string
    import yaml
    from truck_drivetrain.commands.hil import HilProcess, ros_arguments
    (text,) = [a.split(':=', 1)[1] for a in ros_arguments(HilProcess('simulator', {'x': value}))
               if a.startswith('x:=')]
    back = yaml.safe_load(text)
    assert back == value and type(back) is type(value), (value, text)
