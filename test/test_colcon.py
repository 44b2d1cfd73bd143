"""The package builds with colcon (ament_python) into an install space that `ros2 run` would use.

colcon comes from PyPI (colcon-common-extensions, in the package's `test`
extra). If it is missing the test tries to pip-install it, and skips, saying
so, only if that fails (no network, no pip). The build goes to a temporary
build/install/log base: nothing is written into the source tree.
"""
import os
import subprocess
from pathlib import Path

import pytest

from nodetools import PYTHON, ros_args

SOURCE = Path(__file__).resolve().parents[1]


def colcon_command() -> list[str]:
    """How to run colcon here, installing it from PyPI first if needed (skips if impossible)."""
    def have() -> bool:
        return subprocess.run([PYTHON, '-c', 'import colcon_core, colcon_ros'],
                              capture_output=True).returncode == 0
    if not have():
        pip = subprocess.run([PYTHON, '-m', 'pip', 'install', '--quiet', 'colcon-common-extensions'],
                             capture_output=True, text=True, timeout=300)
        if pip.returncode != 0 or not have():
            pytest.skip('colcon is not installed and `pip install colcon-common-extensions` failed: '
                        + (pip.stderr.strip().splitlines() or ['no output'])[-1])
    exe = Path(PYTHON).parent / 'colcon'
    return [str(exe)] if exe.exists() else [PYTHON, '-m', 'colcon']


def test_colcon_build_installs_the_simulator_and_the_ament_index_entry(tmp_path):
    colcon = colcon_command()
    env = {**os.environ,
           # the ROS wheels put their ament prefix (share/ament_index, .msg files) in the venv
           'AMENT_PREFIX_PATH': str(Path(PYTHON).parent.parent),
           'PATH': f'{Path(PYTHON).parent}{os.pathsep}{os.environ.get("PATH", "")}'}
    install = tmp_path / 'install'
    before = [d for d in ('build', 'install', 'log') if (SOURCE / d).exists()]
    proc = subprocess.run([*colcon, '--log-base', str(tmp_path / 'log'), 'build',
                           '--base-paths', str(SOURCE), '--build-base', str(tmp_path / 'build'),
                           '--install-base', str(install), '--event-handlers', 'console_direct-'],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'Summary: 1 package finished' in proc.stdout
    pkg = install / 'truck_drivetrain'
    simulator = pkg / 'lib' / 'truck_drivetrain' / 'simulator'
    assert simulator.is_file() and os.access(simulator, os.X_OK)
    assert (pkg / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'truck_drivetrain').is_file()
    assert (pkg / 'share' / 'truck_drivetrain' / 'package.xml').is_file()
    assert (pkg / 'share' / 'truck_drivetrain' / 'config' / 'truck.yaml').is_file()
    # what `ros2 launch truck_drivetrain NAME.launch.py` and the layouts' README commands open
    share = pkg / 'share' / 'truck_drivetrain'
    for name in ('simulator.launch.py', 'hil.launch.py'):
        assert (share / 'launch' / name).read_bytes() == (SOURCE / 'launch' / name).read_bytes(), name
    for name in ('foxglove_layout.json', 'plotjuggler_layout.xml'):
        assert (share / 'config' / name).read_bytes() == (SOURCE / 'config' / name).read_bytes(), name

    # the installed copy runs, from the install space (what `ros2 run` starts)
    site = next((pkg / 'lib').glob('python3*/site-packages'))
    run_env = {**os.environ, 'PYTHONPATH': f'{site}{os.pathsep}{os.environ.get("PYTHONPATH", "")}'}
    where = subprocess.run([PYTHON, '-c', 'import truck_drivetrain; print(truck_drivetrain.__file__)'],
                           capture_output=True, text=True, env=run_env, cwd=tmp_path)
    assert Path(where.stdout.strip()).is_relative_to(install), where.stdout + where.stderr
    run = subprocess.run([str(simulator), *ros_args(
        {'clock_mode': 'fast', 'duration': 0.2},
        params_file=pkg / 'share' / 'truck_drivetrain' / 'config' / 'truck.yaml')],
        capture_output=True, text=True, env=run_env, cwd=tmp_path, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert 'stopped: duration 0.2 s reached' in run.stdout + run.stderr
    assert [d for d in ('build', 'install', 'log') if (SOURCE / d).exists()] == before
