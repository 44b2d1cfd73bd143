"""The package's front door: `import truck_drivetrain` gives the public API, cheaply and without ROS."""
import subprocess
import sys

import truck_drivetrain as td


def test_every_public_name_resolves_to_what_its_module_defines():
    import importlib
    for name in td.__all__:
        module, attr = td._EXPORTS[name]
        mod = importlib.import_module(f'truck_drivetrain.{module}')
        assert getattr(td, name) is (mod if attr is None else getattr(mod, attr)), name


def test_the_physics_and_the_api_import_without_rclpy():
    code = ('import sys, truck_drivetrain as td\n'
            'names = [getattr(td, n) for n in td.__all__]\n'
            'res = td.simulate(td.Run(duration=0.5))\n'
            "print(int('rclpy' in sys.modules), len(res.t))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split() == ['0', '50']


def test_an_unknown_name_is_an_attribute_error_naming_it():
    import pytest
    with pytest.raises(AttributeError, match="no attribute 'Simulate'"):
        td.Simulate
