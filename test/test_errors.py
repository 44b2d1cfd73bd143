"""One exception base: every error class of the package derives from TruckDrivetrainError,
and the command line turns any of them into exit code 2 with a one-line reason."""
import importlib
import inspect
import pkgutil
import subprocess
import sys

import pytest

import truck_drivetrain
from truck_drivetrain import cli
from truck_drivetrain.errors import InputError, TruckDrivetrainError


def package_exception_classes():
    """Every exception class defined at module level anywhere in the package, found by walking it."""
    found = {}
    for info in pkgutil.walk_packages(truck_drivetrain.__path__, 'truck_drivetrain.'):
        if info.name == 'truck_drivetrain.__main__':
            continue  # running it is the CLI itself
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if (inspect.isclass(obj) and issubclass(obj, BaseException)
                    and obj.__module__ == module.__name__):
                found[f'{module.__name__}.{name}'] = obj
    return found


CLASSES = package_exception_classes()


def test_the_walk_finds_the_package_errors():
    # a walk that found nothing would pass the next test vacuously
    names = {c.__name__ for c in CLASSES.values()}
    assert {'TruckDrivetrainError', 'ParameterError', 'ManoeuvreError', 'RunError', 'ModelError', 'SpectrumError',
            'UnstableStepError', 'NodeInputError', 'BagError', 'CdrError'} <= names, sorted(names)
    assert len(CLASSES) >= 15, sorted(CLASSES)


@pytest.mark.parametrize('qualname', sorted(CLASSES))
def test_every_exception_class_derives_from_truck_drivetrain_error(qualname):
    assert issubclass(CLASSES[qualname], TruckDrivetrainError), (
        f'{qualname} bases {[b.__name__ for b in CLASSES[qualname].__mro__[1:]]}; '
        'expected TruckDrivetrainError among them')


def test_the_built_in_bases_are_kept():
    """`except ValueError` (and LookupError) written before the common base still catches them."""
    from truck_drivetrain.msgdefs import MessageDefinitionError
    value_errors = [c for q, c in CLASSES.items() if c.__name__ not in (
        'TruckDrivetrainError', 'BagError', 'MessageDefinitionError', 'LiveServerError')]
    for cls in value_errors:
        assert issubclass(cls, ValueError), cls
    assert issubclass(MessageDefinitionError, LookupError)
    from truck_drivetrain.nodes.foxglove_live import LiveServerError
    assert issubclass(LiveServerError, OSError)


def test_run_checks_raise_the_package_error_with_their_message():
    from truck_drivetrain.run import Run, steps_per_record
    with pytest.raises(TruckDrivetrainError, match='rate = 300 Hz is not a whole number of 1 ms steps'):
        steps_per_record(0.001, 300.0)
    with pytest.raises(TruckDrivetrainError, match="integrator = 'euler'; expected one of"):
        Run(integrator='euler')
    from truck_drivetrain.command_input import validate_torque_limits
    with pytest.raises(TruckDrivetrainError, match='expected low <= high'):
        validate_torque_limits([900.0, 100.0])


def test_cli_maps_every_package_error_to_its_one_line_reason(monkeypatch, capsys):
    """A package error of any kind, raised deep inside a command, is exit 2 and its first line."""
    import truck_drivetrain.commands.modes as modes
    for cls in sorted(set(CLASSES.values()), key=lambda c: c.__name__):
        def fail(args, cls=cls):
            msg = f'{cls.__name__}: the value and what was expected\nsecond line, not shown'
            try:
                exc = cls(msg)
            except TypeError:   # an error whose constructor takes more (RunError: field, template)
                exc = cls.__new__(cls)
                Exception.__init__(exc, msg)
            raise exc
        monkeypatch.setattr(modes, 'run', fail)
        assert cli.main(['modes']) == 2, cls
        err = capsys.readouterr().err
        assert err == f'truck-drivetrain modes: error: {cls.__name__}: the value and what was expected\n'


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, '-m', 'truck_drivetrain', *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize('args,reason', [
    (['simulate', '--rate', '300', '--out', 'x.mcap'],
     'truck-drivetrain simulate: error: --rate = 300 Hz is not a whole number of 1 ms steps'),
    (['run', 'no_such_node'],
     "truck-drivetrain run: error: unknown executable 'no_such_node'; expected one of simulator, "),
])
def test_bad_input_at_the_cli_is_exit_2_with_the_reason(tmp_path, args, reason):
    res = run_cli(*args, cwd=tmp_path)
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert 'Traceback' not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stderr.startswith(reason), res.stderr


def test_input_error_is_the_cli_s_and_the_package_s():
    assert cli.InputError is InputError and issubclass(InputError, TruckDrivetrainError)
