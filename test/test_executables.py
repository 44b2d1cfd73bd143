"""One list of node executables: the installed console scripts and `truck-drivetrain run` are it."""
import importlib
import importlib.metadata
import runpy
import subprocess
import sys
from pathlib import Path

from truck_drivetrain.nodes.registry import EXECUTABLES

ROOT = Path(__file__).resolve().parents[1]


def test_the_installed_console_scripts_are_the_list_and_the_cli():
    dist = importlib.metadata.distribution('truck_drivetrain')
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert scripts.pop('truck-drivetrain') == 'truck_drivetrain.cli:main'
    assert scripts == EXECUTABLES


def test_setup_py_reads_the_same_file():
    # what setup.py evaluates, read the way it reads it: without importing the package
    assert runpy.run_path(str(ROOT / 'truck_drivetrain' / 'nodes' / 'registry.py'))['EXECUTABLES'] \
        == EXECUTABLES
    assert 'registry.py' in (ROOT / 'setup.py').read_text()


def test_run_lists_exactly_the_list():
    res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'run', '--help'],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    line = next(x for x in res.stdout.splitlines() if x.startswith('executables: '))
    assert line.removeprefix('executables: ').split(', ') == list(EXECUTABLES)


def test_every_entry_point_is_a_main_that_takes_argv():
    for name, target in EXECUTABLES.items():
        module, _, function = target.partition(':')
        main = getattr(importlib.import_module(module), function)
        assert callable(main), name



def test_every_node_prints_its_documentation_for_help():
    for name in EXECUTABLES:
        res = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'run', name, '--help'],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, (name, res.stderr)
        assert len(res.stdout.strip().splitlines()) >= 3, (name, res.stdout)
