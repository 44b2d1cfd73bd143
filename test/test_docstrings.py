"""Every public function of the library documents each of its parameters (python-control's habit)."""
import importlib
import inspect
import re

import pytest

MODULES = ['params', 'model', 'model.elements', 'model.variants', 'model.system', 'discretize', 'integrators', 'run', 'simulation', 'recording', 'spectra',
           'analysis', 'plots', 'sensitivity', 'sweep', 'comfort', 'manoeuvres', 'controllers',
           'plant', 'sensors', 'hybrid', 'model.gearbox', 'model.locked', 'amt', 'driver', 'node_engine',
           'transport']


def _undocumented(functions, skip=()):
    """name -> the parameters (but ``skip``) that the docstring of each (name, function) never names."""
    missing = {}
    for name, f in functions:
        doc = inspect.getdoc(f) or ''
        lost = [p for p in inspect.signature(f).parameters if p not in skip and not re.search(rf'\b{p}\b', doc)]
        if lost:
            missing[name] = lost
    return missing


@pytest.mark.parametrize('module', MODULES)
def test_every_public_function_documents_each_of_its_parameters(module):
    mod = importlib.import_module(f'truck_drivetrain.{module}')
    missing = _undocumented((name, getattr(mod, name)) for name in mod.__all__
                            if inspect.isfunction(getattr(mod, name)))
    assert not missing, f'parameters without a word in the docstring: {missing}'


#: Modules whose classes' public methods document their parameters too (the AMT's and the driver's).
METHOD_MODULES = ['amt', 'driver']


@pytest.mark.parametrize('module', METHOD_MODULES)
def test_every_public_method_documents_each_of_its_parameters(module):
    mod = importlib.import_module(f'truck_drivetrain.{module}')
    classes = [(name, obj) for name in mod.__all__ for obj in (getattr(mod, name),) if inspect.isclass(obj)]
    missing = _undocumented(((f'{name}.{key}', f) for name, cls in classes for key, f in vars(cls).items()
                             if inspect.isfunction(f) and not key.startswith('_')), skip=('self', 'cls', 'kwargs'))
    assert not missing, f'parameters without a word in the docstring: {missing}'
