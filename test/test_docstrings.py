"""Every public function of the library documents each of its parameters (python-control's habit)."""
import importlib
import inspect
import re

import pytest

MODULES = ['params', 'model', 'model.elements', 'model.variants', 'model.system', 'discretize', 'integrators', 'run', 'simulation', 'recording', 'spectra',
           'analysis', 'plots', 'sensitivity', 'sweep', 'comfort', 'manoeuvres', 'controllers',
           'plant', 'sensors', 'hybrid', 'model.gearbox', 'model.locked', 'amt', 'driver', 'node_engine',
           'transport']


@pytest.mark.parametrize('module', MODULES)
def test_every_public_function_documents_each_of_its_parameters(module):
    mod = importlib.import_module(f'truck_drivetrain.{module}')
    missing = {}
    for name in mod.__all__:
        obj = getattr(mod, name)
        if inspect.isfunction(obj):
            doc = inspect.getdoc(obj) or ''
            lost = [p for p in inspect.signature(obj).parameters if not re.search(rf'\b{p}\b', doc)]
            if lost:
                missing[name] = lost
    assert not missing, f'parameters without a word in the docstring: {missing}'
