"""truck_drivetrain: a truck drivetrain's torsional vibrations, simulated, recorded and analysed.

The public API, importable from here (each name is loaded from its module on
first use, so ``import truck_drivetrain`` stays cheap and pulls in no rclpy):

- parameters: :class:`Params`, :func:`load_params`
- the model: :class:`DrivetrainModel` (one parameter set), :class:`System` (a
  batch, complex-safe), :class:`Variant`, :class:`Layout`, :class:`SpringDamper`,
  :func:`spring`, switching elements :class:`FrictionClutch` (:func:`friction_clutch`) and
  :class:`DeadZone`, the engine that steps them (:class:`HybridEngine`), :class:`Resistance`, :func:`register_variant`, :func:`zoh`
- a run and its runners: :class:`Run`, :class:`Manoeuvre` (and the
  :mod:`~truck_drivetrain.manoeuvres` module), :class:`Integrator`,
  :func:`simulate`, :func:`iter_simulation`, :func:`record`
- recordings: :class:`Recorder`, :class:`BagReader`, :func:`read_signal`,
  :class:`Signal`, :func:`parse_signal_spec`
- analysis: :func:`welch_estimate`, :func:`analytic_frf`, :func:`run_report`,
  comfort metrics (:func:`comfort_metrics`, :class:`ComfortMeter`)
- sensitivity and sweeps: :func:`parameter_sensitivity` (the function
  :func:`truck_drivetrain.sensitivity.sensitivity`), :func:`table2`, :func:`run_sweep`,
  :func:`sweep_design`
- errors: :class:`TruckDrivetrainError` (every error on bad input; the CLI's exit 2)

The physics imports no rclpy; the ROS 2 nodes live in :mod:`truck_drivetrain.nodes`,
recording and reading need rclpy's serialisation (loaded when first used).

Example
-------
>>> import truck_drivetrain as td
>>> res = td.simulate(td.Run(model='series', duration=2.0))
>>> res.acceleration.shape
(200,)
"""
from __future__ import annotations

import importlib

__version__ = '0.1.0'

#: public name -> (module, attribute)
_EXPORTS = {
    'TruckDrivetrainError': ('errors', 'TruckDrivetrainError'),
    'Params': ('params', 'Params'),
    'load_params': ('params', 'load_params'),
    'ParameterError': ('params', 'ParameterError'),
    'DrivetrainModel': ('model', 'DrivetrainModel'),
    'System': ('model', 'System'),
    'Variant': ('model', 'Variant'),
    'Layout': ('model', 'Layout'),
    'SpringDamper': ('model', 'SpringDamper'),
    'spring': ('model', 'spring'),
    'FrictionClutch': ('model', 'FrictionClutch'),
    'friction_clutch': ('model', 'friction_clutch'),
    'DeadZone': ('model', 'DeadZone'),
    'HybridEngine': ('hybrid', 'HybridEngine'),
    'Resistance': ('model', 'Resistance'),
    'register_variant': ('model', 'register'),
    'VARIANTS': ('model', 'VARIANTS'),
    'zoh': ('discretize', 'zoh'),
    'Run': ('run', 'Run'),
    'Manoeuvre': ('manoeuvres', 'Manoeuvre'),
    'manoeuvres': ('manoeuvres', None),
    'Integrator': ('integrators', 'Integrator'),
    'simulate': ('simulation', 'simulate'),
    'iter_simulation': ('simulation', 'iter_simulation'),
    'record': ('simulation', 'record'),
    'Recorder': ('recording', 'Recorder'),
    'BagReader': ('recording', 'BagReader'),
    'read_signal': ('recording', 'read_signal'),
    'Signal': ('recording', 'Signal'),
    'parse_signal_spec': ('recording', 'parse_signal_spec'),
    'welch_estimate': ('spectra', 'welch_estimate'),
    'analytic_frf': ('spectra', 'analytic_frf'),
    'run_report': ('analysis', 'run_report'),
    'comfort_metrics': ('comfort', 'metrics'),
    'ComfortMeter': ('comfort', 'ComfortMeter'),
    'parameter_sensitivity': ('sensitivity', 'sensitivity'),
    'table2': ('sensitivity', 'table2'),
    'run_sweep': ('sweep', 'run_sweep'),
    'sweep_design': ('sweep', 'design'),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    try:
        module, attr = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'truck_drivetrain' has no attribute '{name}'") from None
    mod = importlib.import_module(f'.{module}', __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value   # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
