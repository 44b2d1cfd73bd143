"""The drivetrain as an FMI 2.0 co-simulation FMU (``truck-drivetrain fmu``), built with pythonfmu.

:class:`TruckDrivetrain` is the FMU's slave: the importing tool (Simulink,
Dymola, OpenModelica, a dSPACE host, fmpy, ...) loads the FMU's binary, the
binary starts (or joins) a Python interpreter, and that interpreter imports
this module. So the importing side needs a Python 3.10+ runtime with
truck_drivetrain installed (docs/fmu.md); nothing of the model is copied into
the FMU, it runs the installed package.

Each ``doStep`` advances the simulator node's
:class:`~truck_drivetrain.stepper.Stepper` (whichever of the linear model, the
HIL plant or the hybrid engine the model needs, behind its one interface; the
compiled loops ``truck-drivetrain simulate`` runs), the engine torque and the
switching elements' inputs held over the communication step. A communication step
must be a whole number of internal steps; anything else is refused. The
run starts in the equilibrium ``simulate`` starts from, at the torque input
present when initialisation ends.

:func:`build_fmu` writes the FMU: pythonfmu's builder, then the model
description completed with what pythonfmu does not write (units, ranges,
the outputs' dependencies, the initial unknowns).

Units: SI (rad, rad/s, N·m, m/s², s).
"""
from __future__ import annotations

import _ctypes
import atexit
import ctypes
import dataclasses
import functools
import json
import math
import os
import re
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Mapping
from xml.etree import ElementTree as ET

import numpy as np
from pythonfmu import Boolean, DefaultExperiment, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from . import __version__
from .errors import TruckDrivetrainError
from .hybrid import FREE, HybridEngine, _inputs as _hybrid_inputs, _key as _mode_key, _lam, uses_hybrid
from .integrators import METHODS
from .model import VARIANTS, DrivetrainModel
from .model.elements import q11
from .model.variants import get as get_variant
from .params import Params, runner_specs
from .run import Run
from .simulation import GRADE
from .stepper import Stepper

__all__ = ['TruckDrivetrain', 'FmuError', 'build_fmu', 'fmi_unit', 'hold_namespace', 'MODEL_IDENTIFIER',
           'INPUTS', 'OUTPUTS', 'RUN_PARAMETERS', 'CONFIG_FILE', 'GEARBOX_TABLES', 'GEAR_COUNT', 'GRADE_INPUT',
           'element_inputs', 'interface']

#: The FMU's model identifier (binary name) and model name.
MODEL_IDENTIFIER = 'TruckDrivetrain'
#: The build-time settings, a JSON file in the FMU's resources/.
CONFIG_FILE = 'truck_drivetrain_fmu.json'
#: Communication step of the FMU's default experiment, s: the simulator's 100 Hz publish rate.
DEFAULT_COMMUNICATION_STEP = 0.01
#: The paper's record, 4096 points at 0.01 s: the default experiment's stop time, s.
DEFAULT_STOP_TIME = 40.96

#: name -> (unit, description, min, max) of the inputs.
INPUTS = {
    'M_e': ('N·m', 'engine torque M_e applied to the flywheel, held over each communication step '
                   '(used unless use_throttle is true)', None, None),
    'throttle': ('-', 'throttle 0..1, M_e = M_emin + throttle·(M_emax - M_emin); used only when '
                      'use_throttle is true; values outside [0, 1] are clamped', 0.0, 1.0),
}
#: name -> (unit, description) of the outputs.
OUTPUTS = {
    'a': ('m/s²', 'vehicle longitudinal acceleration a = r_d·q11\'\' (eq 20)'),
    'wheel_angle': ('rad', 'drive wheel angle q11'),
    'wheel_speed': ('rad/s', "drive wheel speed q11'"),
    'engine_speed': ('rad/s', "engine (flywheel) speed q1'"),
    'M_e_applied': ('N·m', 'the engine torque applied over the last step (M_e, or the throttle mapped '
                           'onto [M_emin, M_emax])'),
}
#: name -> (unit, description) of the run settings (fixed parameters).
RUN_PARAMETERS = {
    'model': ('', f"model variant: {' or '.join(VARIANTS)} (docs/model.md), or an import path "
                  "'package.module:NAME' of a Variant the running Python can import"),
    'integrator': ('', f"integrator: {', '.join(METHODS)}"),
    'step': ('s', 'internal fixed step h; every communication step must be a whole number of them'),
    'use_throttle': ('', 'true: the throttle input drives the engine, false: the M_e input does'),
    'initial_speed': ('m/s', "vehicle speed at t = 0 ('series' only; 0 starts at rest)"),
}


#: The gearbox's ratio tables (lists in params.py): FMI arrays of Real parameters NAME[1] ... NAME[n],
#: n the gears of the tables the FMU was built with (FMI 2.0 has no list; its structured naming
#: convention, which pythonfmu declares, makes them arrays a tool shows as such).
GEARBOX_TABLES = ('gearbox_i1', 'gearbox_i2', 'gearbox_i3')
#: The fixed Integer parameter that says how many of the arrays' n entries are the tables (1 ... n).
GEAR_COUNT = 'gearbox_gears'
#: params.py name -> FMI name where the two differ: the start gear beside the input ``gear``.
FMI_NAMES = {'gear': 'gear_start'}
#: The road grade input (rad, in place of the parameter alpha), on a model the hybrid engine runs.
GRADE_INPUT = ('rad', "road inclination (uphill positive), in place of the parameter alpha while set; held over "
                      'each communication step; |grade| < pi/4')
#: The gearbox's outputs (Integer): name -> description.
GEAR_OUTPUTS = {
    'gear_engaged': 'the gear engaged at the end of the step (0 in neutral or while changing)',
    'gear_requested': 'the gear the gearbox is changing to or in (the gear input as the last step took it)',
}
#: Each friction element's outputs, NAME_slip, NAME_torque, NAME_mode (NAME its input): suffix -> (unit, description).
ELEMENT_OUTPUTS = {
    'slip': ('rad/s', "slip of element '{name}': its driving side's speed minus its driven side's (q1' - q2' "
                      'for the clutch, as drivetrain/clutch publishes)'),
    'torque': ('N·m', "torque element '{name}' transmits to its driven side (the friction while sliding, the "
                      'holding torque while stuck), in the modes the next step starts in if the inputs hold'),
    'mode': ('', "mode of element '{name}' in Modelica's codes: +1/-1 sliding (the sign of driven minus driving "
                 'speed), 0 stuck, 2 free (open)'),
}


def fmi_name(name: str) -> str:
    """The FMI variable name of the params.py parameter ``name`` (the start ``gear`` is ``gear_start``)."""
    return FMI_NAMES.get(name, name)


class FmuError(TruckDrivetrainError, ValueError):
    """A setting or call the FMU refuses; the message names the thing, the value, what is allowed."""


# -- units -------------------------------------------------------------------------------------
# SI base-unit exponents (kg, m, s, rad) of the unit symbols the parameter table uses.
_BASE = {'N': {'kg': 1, 'm': 1, 's': -2}, 'kg': {'kg': 1}, 'm': {'m': 1}, 's': {'s': 1},
         'rad': {'rad': 1}}


def fmi_unit(unit: str) -> tuple[str | None, dict[str, int] | None]:
    """The FMI unit name and SI base-unit exponents of a unit as params.py writes it.

    ``unit`` e.g. 'N·m·s/rad (as printed)'. Returns ``(name, exponents)``:
    ``name`` in the ASCII notation Modelica tools read ('N.m.s/rad',
    'kg.m2', 'm/s2'), None for a dimensionless '-'; ``exponents`` maps 'kg',
    'm', 's', 'rad' to integers, or is None for a symbol outside that table.
    """
    unit = re.sub(r'\s*\(.*\)\s*$', '', unit.strip())
    if unit in ('', '-'):
        return None, None
    name = unit.replace('·', '.').replace('²', '2').replace('³', '3')
    exps: dict[str, int] = {}
    for sign, part in zip((1, -1), (name.split('/', 1) + [''])[:2]):
        for factor in filter(None, part.split('.')):
            m = re.fullmatch(r'([A-Za-z]+)(\d*)', factor)
            if not m or m.group(1) not in _BASE:
                return name, None
            power = sign * int(m.group(2) or 1)
            for base, e in _BASE[m.group(1)].items():
                exps[base] = exps.get(base, 0) + e * power
    return name, {k: v for k, v in exps.items() if v}


def _param_range(spec) -> tuple[float | None, float | None]:
    # Inclusive FMI bounds where the kind's rule is inclusive; strict ones (> 0) are checked at run time.
    return spec.range.inclusive_bounds if spec.range is not None else (None, None)


def _model_param_specs():
    """The scalar parameters the FMU carries (params.runner_specs('fmu'): the truck's, and the plant's
    and the driveline's that name the FMU), an FMI 2.0 scalar each."""
    return [s for s in runner_specs('fmu') if s.type != 'double_array']


def _table_specs():
    """The list parameters the FMU carries as arrays (the gearbox tables; the engine map is not one)."""
    return [s for s in runner_specs('fmu') if s.type == 'double_array']


def _carried() -> set[str]:
    return {s.name for s in _model_param_specs() + _table_specs()}


#: A switching element's input as an FMI input: (unit, description).
ELEMENT_INPUT = ('-', "input '{name}' of the model's switching elements (a friction clutch's normal force as a "
                      "fraction of its largest, <= 0 opens it; a gearbox's commanded gear), held over each "
                      'communication step; {default:g} unless set')


def _probe_engine(variant: str, params: Params, step: float) -> HybridEngine | None:
    # the hybrid engine the FMU will run, or None (no switching elements, or a set that cannot be built:
    # the FMU then refuses it at initialisation, saying why)
    try:
        model = DrivetrainModel(params, variant)
        return HybridEngine(model, step) if uses_hybrid(model) else None
    except ValueError:
        return None


def element_inputs(variant: str, params: Params, step: float) -> dict[str, float]:
    """The inputs of the switching elements of ``variant`` (a clutch's u, by name), FMI inputs of the FMU.

    ``params`` the truck, ``step`` the internal step (s). Returns name ->
    the value the input holds unless set (the hybrid engine's default: a
    clutch engaged, a brake released, a gearbox's start gear). Empty for a
    variant without switching elements, and for one that cannot be built
    (the FMU then refuses it at initialisation, saying why).
    """
    engine = _probe_engine(variant, params, step)
    return {} if engine is None else dict(zip(engine.inputs, map(float, engine.input_defaults)))


# -- the slave ---------------------------------------------------------------------------------
class TruckDrivetrain(Fmi2Slave):
    """The truck drivetrain as an FMI 2.0 co-simulation slave (pythonfmu).

    Inputs ``M_e`` (N·m) and ``throttle`` (0..1; ``use_throttle`` picks one);
    outputs ``a`` (m/s²), ``wheel_angle`` (rad), ``wheel_speed`` and
    ``engine_speed`` (rad/s), ``M_e_applied`` (N·m); every model parameter of
    :data:`~truck_drivetrain.params.PARAM_SPECS` a tunable parameter; ``model``,
    ``integrator``, ``step``, ``use_throttle``, ``initial_speed`` fixed ones.
    Defaults come from the JSON file :data:`CONFIG_FILE` in the FMU's
    resources (written by :func:`build_fmu`), else from Table 1.

    Parameters
    ----------
    **kwargs
        What pythonfmu passes: ``instance_name``, ``resources`` (the FMU's
        resources folder), ``visible``; pythonfmu's binary adds ``logger``.
    """

    author = 'truck_drivetrain developers'
    description = ('Truck drivetrain torsional vibrations (truck_drivetrain): engine torque or '
                   'throttle in, vehicle acceleration, wheel angle and speeds out. Needs a Python '
                   'runtime with truck_drivetrain installed (docs/fmu.md).')
    version = __version__

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.modelName = MODEL_IDENTIFIER
        config = _read_config(kwargs.get('resources'))
        base = Params.from_mapping(config.get('params', {}), source=f'FMU resources {CONFIG_FILE}')
        self._values: dict[str, Any] = {
            'model': str(config.get('model', 'paper')),
            'integrator': str(config.get('integrator', 'exact')),
            'step': float(config.get('step', 0.001)),
            'use_throttle': bool(config.get('use_throttle', False)),
            'initial_speed': float(config.get('initial_speed', 0.0)),
        }
        for spec in _model_param_specs():
            self._values[fmi_name(spec.name)] = getattr(base, spec.name)
        #: the gears of the tables built in: each table an array of that many Real parameters
        self._n_gears = len(base.gearbox_i1)
        for spec in _table_specs():
            for g, ratio in enumerate(getattr(base, spec.name), start=1):
                self._values[f'{spec.name}[{g}]'] = float(ratio)
        if self._n_gears:
            self._values[GEAR_COUNT] = self._n_gears
        #: the switching elements' inputs, FMI inputs beside M_e and throttle (1: as simulate without one)
        probe = _probe_engine(self._values['model'], base, self._values['step'])
        self._element_inputs = {} if probe is None else dict(zip(probe.inputs, map(float, probe.input_defaults)))
        if 'gear' in self._element_inputs:
            self._element_inputs['gear'] = int(self._element_inputs['gear'])
        #: the friction elements the model has (a clutch, a brake), by input name, with outputs of their own
        self._frictions = tuple(probe.inputs[:probe.Cm]) if probe is not None else ()
        #: the road grade's value unless set (alpha), on a model the hybrid engine runs that has a road (a
        #: rolling, grade or drag force: not a test rig's shafts); None: no such input
        road = probe is not None and bool(np.any(probe.rc[:3] != 0))
        self._grade0 = probe.grade0 if road else None
        self._grade_set = False     # simulate's rows of a grade input only once the master sets it
        self._inputs = {'M_e': float(base.M_emin), 'throttle': 0.0, **self._element_inputs}
        if self._grade0 is not None:
            self._inputs['grade'] = self._grade0
        self._outputs = {name: 0.0 for name in OUTPUTS}
        for name in self._frictions:
            self._outputs.update({f'{name}_slip': 0.0, f'{name}_torque': 0.0, f'{name}_mode': FREE})
        if 'gear' in self._element_inputs:
            self._outputs.update(gear_engaged=0, gear_requested=0)
        self._warned: set[str] = set()
        self._initialized = False
        self._dirty = True           # a model parameter changed since the model was built
        self._stepper: Stepper | None = None   # the one stepper simulate's runners use, built at initialisation
        self._k = 0                  # internal steps since the start time
        self._t0 = 0.0
        self._clamped_warned = False
        h = self._values['step']
        comm = h * max(1, round(DEFAULT_COMMUNICATION_STEP / h))
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=DEFAULT_STOP_TIME,
                                                    step_size=comm)
        self._register()
        # only the binary passes its logger; a slave made in Python (build_fmu's probe) owes it nothing
        self._made_by_binary = 'logger' in kwargs
        if self._made_by_binary:
            _note_binary(kwargs.get('resources'))

    # -- variables ---------------------------------------------------------------------------
    def _register(self):
        taken = {*INPUTS, *OUTPUTS, *RUN_PARAMETERS, *(fmi_name(s.name) for s in _model_param_specs()),
                 *GEAR_OUTPUTS, GEAR_COUNT}
        added = [*self._element_inputs, *(['grade'] if self._grade0 is not None else []),
                 *(n for n in self._outputs if n not in OUTPUTS and n not in GEAR_OUTPUTS)]
        clash = sorted({n for n in added if n in taken} | {n for n in added if added.count(n) > 1})
        if clash:
            raise FmuError(f"the switching element input(s) or output(s) {', '.join(clash)} of model = "
                           f"{self._values['model']!r} have the name of another FMU variable; rename the element")
        described = {**{n: d for n, (_, d, _, _) in INPUTS.items()},
                     **{n: ELEMENT_INPUT[1].format(name=n, default=d) for n, d in self._element_inputs.items()
                        if n != 'gear'}}
        if self._grade0 is not None:
            described['grade'] = GRADE_INPUT[1]
        for name, desc in described.items():
            self.register_variable(Real(name, causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous, description=desc,
                                        getter=lambda n=name: self._inputs[n],
                                        setter=lambda v, n=name: self._set_input(n, v)))
        if 'gear' in self._element_inputs:
            self.register_variable(Integer('gear', causality=Fmi2Causality.input,
                                           variability=Fmi2Variability.discrete,
                                           description=f'the gear requested, 0 (neutral) ... {self._n_gears}, '
                                                       'held over each communication step; out of range refused '
                                                       'at the doStep that gets it (never clamped); the start '
                                                       'gear unless set',
                                           getter=lambda: self._inputs['gear'],
                                           setter=lambda v: self._set_gear(v)))
        for name, (_, desc) in OUTPUTS.items():
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.calculated, description=desc,
                                        getter=lambda n=name: self._outputs[n]))
        for element in self._frictions:
            for suffix, (_, desc) in ELEMENT_OUTPUTS.items():
                name = f'{element}_{suffix}'
                kind, variability = ((Integer, Fmi2Variability.discrete) if suffix == 'mode'
                                     else (Real, Fmi2Variability.continuous))
                self.register_variable(kind(name, causality=Fmi2Causality.output, variability=variability,
                                            initial=Fmi2Initial.calculated, description=desc.format(name=element),
                                            getter=lambda n=name: self._outputs[n]))
        if 'gear' in self._element_inputs:
            for name, desc in GEAR_OUTPUTS.items():
                self.register_variable(Integer(name, causality=Fmi2Causality.output,
                                               variability=Fmi2Variability.discrete,
                                               initial=Fmi2Initial.calculated, description=desc,
                                               getter=lambda n=name: self._outputs[n]))
        for name, (_, desc) in RUN_PARAMETERS.items():
            kind = {'model': String, 'integrator': String, 'use_throttle': Boolean}.get(name, Real)
            self.register_variable(kind(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed, description=desc,
                                        getter=lambda n=name: self._values[n],
                                        setter=lambda v, n=name: self._set_fixed(n, v)))
        for spec in _model_param_specs():
            kind = {'bool': Boolean, 'integer': Integer}.get(spec.type, Real)
            unit = f' [{spec.unit}]' if spec.unit not in ('', '-') else ''
            name = fmi_name(spec.name)
            self.register_variable(kind(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable,
                                        description=spec.description + unit,
                                        getter=lambda n=name: self._values[n],
                                        setter=lambda v, n=name: self._set_tunable(n, v)))
        if self._n_gears:
            # fixed: the gearbox's meshes and synchronisers are built from the tables at initialisation
            n = self._n_gears
            self.register_variable(Integer(GEAR_COUNT, causality=Fmi2Causality.parameter,
                                           variability=Fmi2Variability.fixed,
                                           description=f'how many entries of the gearbox_i1/i2/i3 arrays are '
                                                       f'the forward gears, 1 ... {n} (the first ones)',
                                           getter=lambda: self._values[GEAR_COUNT],
                                           setter=lambda v: self._set_fixed(GEAR_COUNT, v)))
            for spec in _table_specs():
                for g in range(1, n + 1):
                    name = f'{spec.name}[{g}]'
                    self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                                variability=Fmi2Variability.fixed,
                                                description=f'{spec.description}: gear {g}, > 0',
                                                getter=lambda k=name: self._values[k],
                                                setter=lambda v, k=name: self._set_fixed(k, v)))

    def _set_input(self, name: str, value: float):
        self._inputs[name] = float(value)
        if name == 'grade':
            self._grade_set = True

    def _set_gear(self, value: int):
        self._inputs['gear'] = int(value)   # checked at the doStep that takes it (the range is the model's)

    def _set_fixed(self, name: str, value):
        if self._initialized:
            raise FmuError(f"fixed parameter '{name}' = {value!r} refused: it cannot change after "
                           'initialisation (build or instantiate the FMU anew)')
        self._values[name] = value
        self._dirty = True

    def _set_tunable(self, name: str, value):
        self._values[name] = value
        self._dirty = True

    # -- the model ---------------------------------------------------------------------------
    def _params(self) -> Params:
        values = {s.name: self._values[fmi_name(s.name)] for s in _model_param_specs()}
        if self._n_gears:
            count = self._values[GEAR_COUNT]
            if not (isinstance(count, (int, np.integer)) and 1 <= count <= self._n_gears):
                raise FmuError(f'parameter {GEAR_COUNT} = {count!r}; expected 1 ... {self._n_gears} (the gears '
                               'of the arrays gearbox_i1/i2/i3 the FMU was built with)')
            for spec in _table_specs():
                values[spec.name] = [self._values[f'{spec.name}[{g}]'] for g in range(1, count + 1)]
            gear = values['gear']
            if isinstance(gear, (int, np.integer)) and not 0 <= gear <= count:
                raise FmuError(f"parameter {fmi_name('gear')} = {gear!r} (the start gear) is out of range; expected "
                               f'0 (neutral) ... {count} (gearbox_gears)')
        return Params.from_mapping(values, source='FMU parameters')

    def _build(self):
        """(Re)build the stepper from the current parameters; raise FmuError if refused."""
        v = self._values
        try:
            get_variant(v['model'])
        except ValueError as exc:
            raise FmuError(f"parameter model = {v['model']!r}; expected one of {', '.join(VARIANTS)} or an "
                           f"import path 'package.module:NAME' ({exc})") from None
        if v['integrator'] not in METHODS:
            raise FmuError(f"parameter integrator = {v['integrator']!r}; expected one of "
                           f"{', '.join(METHODS)}")
        h = v['step']
        if not (math.isfinite(h) and h > 0):
            raise FmuError(f'parameter step = {h!r} s; expected a positive number of seconds')
        try:
            # the stepper simulate's runners share, one record per internal step: a communication step
            # is a whole number of them (refusals: the hybrid engine's integrator, an unstable step, ...)
            run = Run(model=v['model'], integrator=v['integrator'], step=h, rate=1.0 / h, duration=0.0,
                      initial_speed=v['initial_speed'])
            stepper = Stepper(self._params(), run)
        except ValueError as exc:        # ParameterError, UnstableStepError, HybridError
            raise FmuError(str(exc)) from None
        reads = tuple(n for n in stepper.input_names if n != GRADE)
        if reads != tuple(self._element_inputs):
            raise FmuError(f"model = {v['model']!r} reads the inputs ({', '.join(reads)}), "
                           f"but the FMU was built with ({', '.join(self._element_inputs) or 'none'}); build "
                           'the FMU for this model')
        self._stepper, self._dirty = stepper, False

    @property
    def _model(self) -> DrivetrainModel:
        return self._stepper.model

    def _retune(self):
        """A tunable parameter changed between steps: the stepper takes the new model, the state carries over."""
        st = self._stepper
        why = st.carry_over_refusal()   # before building anything
        if why is None:
            params = self._params()
            changes = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)
                       if getattr(params, f.name) != getattr(st.params, f.name)}
            if not changes:   # set to the value it had: nothing to rebuild
                self._dirty = False
                return
            try:
                cand = st.candidate(changes)
            except ValueError as exc:    # ParameterError, UnstableStepError
                raise FmuError(str(exc)) from None
            why = st.carry_over_refusal(cand)
        if why is not None:
            raise FmuError(f'a tunable parameter changed after initialisation {why}; set it before initialisation')
        st.apply(cand)
        self._dirty = False

    def _element_values(self) -> np.ndarray:
        """The switching elements' inputs now, in the engine's order; refused if one is not finite,
        or a gear out of the gearbox's range (never clamped); a clutch's outside 0..1 warned once (the
        engine clamps it, as simulate and the node do)."""
        u = np.array([self._inputs[n] for n in self._element_inputs], float)
        bad = [n for n, x in zip(self._element_inputs, u) if not math.isfinite(x)]
        t = self._t0 + self._k * self._values['step']
        if bad:
            raise FmuError(f'input {bad[0]} = {self._inputs[bad[0]]!r} at t = {t:.6g} s; expected a finite '
                           'number (0 open ... 1 closed)')
        for name, x in zip(self._element_inputs, u):
            if name == 'gear':
                n = self._stepper.engine.gearbox.n_gears
                if not 0 <= x <= n:
                    raise FmuError(f'input gear = {int(x)} at t = {t:.6g} s is out of range; expected 0 '
                                   f'(neutral) ... {n} (the gearbox has {n} forward gears); refused, not clamped')
            elif not 0.0 <= x <= 1.0 and name not in self._warned:
                self.log(f'input {name} = {x!r} at t = {t:.6g} s clamped to [0, 1]', Fmi2Status.warning)
                self._warned.add(name)
        return u

    def _grade(self):
        """The road grade input for the next steps (rad), or None: the parameter alpha's own numbers."""
        if self._grade0 is None or not self._grade_set:
            return None
        g = self._inputs['grade']
        if not (math.isfinite(g) and abs(g) < math.pi / 4):
            t = self._t0 + self._k * self._values['step']
            raise FmuError(f'input grade = {g!r} rad at t = {t:.6g} s; expected a finite road inclination, '
                           '|grade| < pi/4 rad (100 %)')
        return g

    def _torque(self) -> float:
        """The engine torque the inputs ask for, N·m."""
        if self._values['use_throttle']:
            u = self._inputs['throttle']
            if not math.isfinite(u):
                raise FmuError(f'input throttle = {u!r}; expected a number in [0, 1]')
            if not 0.0 <= u <= 1.0:
                if not self._clamped_warned:
                    self.log(f'input throttle = {u!r} clamped to [0, 1]', Fmi2Status.warning)
                    self._clamped_warned = True
                u = min(1.0, max(0.0, u))
            p = self._model.params
            return p.M_emin + u * (p.M_emax - p.M_emin)
        m_e = self._inputs['M_e']
        if not math.isfinite(m_e):
            raise FmuError(f'input M_e = {m_e!r} N·m; expected a finite torque')
        return m_e

    def _push_inputs(self):
        """The switching elements' inputs (and the grade, once set) into the stepper, for the next step."""
        st = self._stepper
        for name, x in zip(self._element_inputs, self._element_values()):
            st.set_input(name, x)
        grade = self._grade()
        if grade is not None:
            st.set_input(GRADE, grade)

    def _update_outputs(self, m_e: float):
        """The outputs at the present state, ``m_e`` (N·m) the torque the inputs ask for."""
        st = self._stepper
        model, x = st.model, st.x
        applied = st.torque_applied(m_e)   # the plant's delivered torque, else M_e
        # a as the node has it: with switching elements the engine's own, in its present modes
        self._outputs['a'] = st.acceleration(m_e)
        self._outputs['wheel_angle'] = float(x[model.wheel])
        self._outputs['wheel_speed'] = float(x[model.n + model.wheel])
        self._outputs['engine_speed'] = float(x[model.n + model.flywheel])
        self._outputs['M_e_applied'] = float(applied)
        # the outputs the FMU declared for the model's friction elements and gearbox (the hybrid engine's)
        if self._frictions:
            slip, torque, mode = self._friction_outputs(st.engine, applied)
            for c, name in enumerate(self._frictions):
                self._outputs.update({f'{name}_slip': float(slip[c]), f'{name}_torque': float(torque[c]),
                                      f'{name}_mode': int(mode[c])})
        if 'gear' in self._element_inputs:
            self._outputs['gear_engaged'] = int(st.engine.engaged_gear)
            self._outputs['gear_requested'] = int(st.engine.requested)

    def _friction_outputs(self, engine: HybridEngine, m_in: float):
        """Each friction element's slip (rad/s), torque (N·m) and mode at the present state.

        As the record of a step starting now has them (HybridBlock.clutch_torque, the kernel's own
        functions) if the inputs hold: each element's engagement the one its actuator reached, the
        commanded mode changes at a step's start applied (<= 0 frees, > 0 engages a free element that
        slips); a stuck element breaking away, or one engaging at zero slip, shows at the next step.
        """
        n, C, Cm, z = engine.n, engine.C, engine.Cm, engine.z
        held = np.clip(self._element_values()[:Cm], 0.0, 1.0)
        u_el = engine.lag_u.copy()
        at_end = ((held == 0.0) | (held == 1.0)) & (np.abs(u_el - held) < 1e-3)   # the actuator's end stops
        u_el[at_end] = held[at_end]
        u = np.concatenate([u_el, engine.sync_on.astype(float)])
        tmax = np.where(u > 0, u * engine.cl_cap, 0.0)
        w = engine.slip(z)
        mode = engine.cl_mode.copy()
        for c in range(C):
            if tmax[c] <= 0.0:
                mode[c] = FREE
            elif mode[c] == FREE and w[c] != 0.0:
                mode[c] = 1 if w[c] > 0 else -1
        key = int(_mode_key(engine.dz_reg, mode, engine.ms_on))
        if engine.slot_of[key] < 0:
            engine._add(key)   # the mode's matrices, as the next step would add them
        slot = int(engine.slot_of[key])
        uu = np.empty(engine.nu)
        _hybrid_inputs(uu, float(m_in), q11(z, engine.rc_now), engine.dz_reg, engine.dz_alpha, mode, tmax,
                       engine.cl_sp, engine.tw, engine.tf, engine.tl, z, n, engine.ms_on, engine.ms_off)
        torque = np.array([_lam(engine.Lx, engine.Lu, slot, c, z, uu) if mode[c] == 0 else uu[2 + engine.D + c]
                           for c in range(Cm)])
        return -w[:Cm], torque, mode[:Cm]

    # -- FMI calls ---------------------------------------------------------------------------
    def setup_experiment(self, start_time: float, stop_time=None, tolerance=None):
        """Note the start time t0 (s); the FMU's time is t0 + k·step."""
        self._t0 = float(start_time or 0.0)

    def exit_initialization_mode(self):
        """Build the model and start in the equilibrium of the torque input present now."""
        self._build()
        m_e = self._torque()
        self._push_inputs()
        try:
            # the start simulate has: the equilibrium under the torque input now (the plant's play closed
            # on the side it pushes, its delay line full of it), each element's mode from it and its input
            self._stepper.reset(m_e)
        except ValueError as exc:
            raise FmuError(str(exc)) from None
        self._k = 0
        self._initialized = True
        self._update_outputs(m_e)

    def do_step(self, current_time: float, step_size: float) -> bool:
        """Advance ``step_size`` s from ``current_time`` (s) with the inputs held.

        ``step_size`` must be a whole number of internal steps and
        ``current_time`` the FMU's own time (no rollback); else FmuError.
        """
        if not self._initialized:
            raise FmuError('doStep before initialisation ended')
        h = self._values['step']
        t_now = self._t0 + self._k * h
        tol = 1e-6 * h + 8 * np.finfo(float).eps * abs(t_now)
        if abs(current_time - t_now) > tol:
            raise FmuError(f'doStep at t = {current_time!r} s, but the FMU is at t = {t_now!r} s; '
                           'it cannot roll back or skip')
        n = round(step_size / h)
        if n < 1 or abs(step_size - n * h) > tol:
            raise FmuError(
                f'communication step = {step_size!r} s is not a whole number of internal steps of '
                f'{h:g} s ({step_size / h:.6g} steps); expected a multiple of {h:g} s such as '
                f'{h * max(1, round(step_size / h)):g} s, or rebuild the FMU with a --step that divides it')
        if self._dirty:
            self._retune()   # a tunable parameter changed: the state carries over
        m_e = self._torque()
        self._push_inputs()
        try:
            self._stepper.advance(m_e, records=n)   # simulate's compiled loop, n steps with the inputs held
        except FloatingPointError:
            raise FmuError(f'the state became non-finite at t = {t_now + n * h:.6g} s '
                           f'(M_e = {m_e!r} N·m); the FMU stops rather than return it') from None
        except ValueError as exc:   # the engine's own refusals (HybridError), named
            raise FmuError(f'at t = {t_now:.6g} s: {exc}') from None
        self._k += n
        self._update_outputs(m_e)
        return True


# -- pythonfmu 0.7.0's binary ------------------------------------------------------------------
# Three faults of the binary every FMU carries (pythonfmu/resources/binaries/linux64/
# libpythonfmu-export.so), each balanced here from the Python side. Source: NTNU-IHB/PythonFMU at
# its 0.7.0 commit f301adc, pythonfmu/pythonfmu-export/src/pythonfmu/PySlaveInstance.cpp; the
# evidence (refcounts, gdb stacks, the disassembled sites) is in docs/fmu.md.
#
# 1. findClass runs the FMU's script once more, at every instantiation, in its module's namespace
#    (PyModule_GetDict, a borrowed reference, line 57), and ends with Py_DECREF(pGlobals) (line
#    116): the namespace loses one reference per instantiation and is freed while its module still
#    holds it. Each run of the script adds one reference that nothing releases (hold_namespace).
#    A Python-owned one (a list) would not do: it is given back at exit, one too many.
# 2. handle_py_exception, when a call into the slave raises, releases the class, the instance and
#    its log queue (cleanPyObject, line 632) without forgetting them; fmi2FreeInstance's destructor
#    (line 568) reads the queue and releases all three again. A call that raises first adds one
#    never-released reference to each (_binary_call): freed after the error, the counts balance;
#    never freed (fmpy's simulate_fmu), the three stay alive with the leaked instance.
# 3. At process exit, exit() runs the destructor of the static shared_ptr pyState (line 667), which
#    frees the PyState, and only then the ELF destructor onLibraryUnload (line 722), whose
#    finalizePythonInterpreter (line 695) assigns nullptr to the destroyed shared_ptr: a write
#    into the freed block, by then often the list pointer of a free chunk ("corrupted double-linked
#    list" at exit, now and then). It hits each copy of the binary still loaded at exit: the first
#    one loaded (its unique C++ symbols pin it) and any the master never unloaded (fmpy's, after a
#    failed instance). At dlclose the order is right. The PyState only matters where the binary started
#    Python itself; here it holds a finished thread. So this interpreter's exit handler, before
#    exit() runs, has every copy still loaded drop it (_release_binaries calls the copy's own
#    finalizePythonInterpreter), and both destructors then find an empty pointer.
_HELD_NAMESPACES = 0


def hold_namespace(namespace: dict) -> None:
    """Add one never-released reference to the FMU script's module namespace ``namespace`` (fault 1)."""
    global _HELD_NAMESPACES
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(namespace))
    _HELD_NAMESPACES += 1


def _keep_for_binary(slave: 'TruckDrivetrain') -> None:
    """One never-released reference to what handle_py_exception releases early (fault 2)."""
    for obj in (type(slave), slave, slave._get_log_queue()):
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


#: The methods pythonfmu's binary calls on an instance (PyObject_CallMethod); an exception out of
#: any of them goes through handle_py_exception.
_BINARY_CALLS = ('setup_experiment', 'enter_initialization_mode', 'exit_initialization_mode', 'do_step',
                 'terminate', 'set_real', 'set_integer', 'set_boolean', 'set_string', 'get_real',
                 'get_integer', 'get_boolean', 'get_string', '_get_fmu_state', '_set_fmu_state')


def _binary_call(method):
    @functools.wraps(method)
    def call(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except BaseException:
            if self._made_by_binary:
                _keep_for_binary(self)
            raise
    return call


for _name in _BINARY_CALLS:
    setattr(TruckDrivetrain, _name, _binary_call(getattr(TruckDrivetrain, _name)))
del _name


#: Where the binaries of the FMUs instantiated in this process were loaded from (fault 3).
_BINARY_PATHS: set[str] = set()


def _note_binary(resources) -> None:
    """Note the binary of the FMU whose resources folder is ``resources``, to release it at exit."""
    # Linux only (an ELF destructor's order), and only where a Python executable runs this
    # interpreter: sys.orig_argv is empty where the binary started Python itself (a non-Python
    # master), and there the PyState owns the interpreter.
    if not (resources and sys.platform.startswith('linux') and sys.orig_argv):
        return
    if not _BINARY_PATHS:
        atexit.register(_release_binaries)
    _BINARY_PATHS.add(str(Path(resources).parent / 'binaries' / 'linux64' / f'{MODEL_IDENTIFIER}.so'))


def _release_binaries() -> None:
    """Have each noted binary still loaded drop its PyState now, while it is alive (fault 3)."""
    # Runs at exit, after the master's threads ended. RTLD_NOLOAD finds a copy by the name it was
    # loaded under (its file may be deleted by now) and never loads one; a copy the master unloaded
    # is simply not found.
    for path in _BINARY_PATHS:
        try:
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD)
        except OSError:
            continue
        try:
            finalize = getattr(lib, 'finalizePythonInterpreter', None)
            if finalize is not None:
                finalize.argtypes, finalize.restype = [], None
                finalize()      # joins the PyState's finished thread
        finally:
            _ctypes.dlclose(lib._handle)
    _BINARY_PATHS.clear()


def _read_config(resources) -> dict:
    if not resources:
        return {}
    path = Path(resources) / CONFIG_FILE
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


# -- building ------------------------------------------------------------------------------------
_SLAVE_SCRIPT = '''"""The truck_drivetrain FMU's entry point: the slave runs the truck_drivetrain installed here.

Built by truck_drivetrain {version}. The Python that runs this FMU needs
truck_drivetrain (and so numpy, scipy, numba) importable; see docs/fmu.md.
"""
try:
    from truck_drivetrain.fmu import TruckDrivetrain, hold_namespace  # pythonfmu finds the class here
except ImportError as exc:
    raise ImportError(
        "the TruckDrivetrain FMU runs the Python package truck_drivetrain, which the Python "
        "running this FMU cannot import ({{}}); install it there (pip install truck_drivetrain, "
        "built from {version}) or point the importing tool at a Python that has it".format(exc)) from exc
hold_namespace(globals())
'''


def build_fmu(out, params: Params | None = None, variant: str = 'paper', method: str = 'exact',
              step: float = 0.001, use_throttle: bool = False, initial_speed: float = 0.0) -> Path:
    """Write the FMI 2.0 co-simulation FMU to ``out`` (a path ending in .fmu); return its path.

    ``params`` (default Table 1) become the tunable parameters' start values,
    ``variant``, ``method`` (integrator) and ``step`` (s) the fixed ones,
    with ``use_throttle`` (the throttle input drives the engine) and
    ``initial_speed`` (m/s, 'series' only). The settings are checked first,
    as the FMU will check them: an unknown variant or integrator, or an
    unstable explicit step, raises FmuError.
    """
    from pythonfmu import FmuBuilder

    out = Path(out)
    if out.suffix != '.fmu':
        raise FmuError(f'FMU file name {str(out)!r}; expected a name ending in .fmu, like TRUCK.fmu')
    if out.is_dir():
        raise FmuError(f'{out} is a directory; expected a file name like TRUCK.fmu')
    params = params if params is not None else Params()
    dropped = {k: v for k, v in params.plant_changes.items() if k not in _carried()}
    if dropped:
        raise FmuError('the FMU does not carry ' + ', '.join(f'{k} = {v!r}' for k, v in dropped.items())
                       + ' (not a parameter of its own: the engine map, a sensor or a setting of the node); '
                       'build it without them')
    config = {'model': variant, 'integrator': method, 'step': float(step),
              'use_throttle': bool(use_throttle), 'initial_speed': float(initial_speed),
              'params': {**{s.name: getattr(params, s.name) for s in _model_param_specs()},
                         **{s.name: list(getattr(params, s.name)) for s in _table_specs()}},
              'truck_drivetrain_version': __version__}
    with tempfile.TemporaryDirectory(prefix='truck_fmu_') as tmp:
        tmp = Path(tmp)
        # The same checks the FMU makes at initialisation, before anything is written.
        probe = TruckDrivetrain(instance_name='build-check', resources=str(_write_config(tmp, config)))
        probe._build()
        try:
            probe._model.equilibrium(probe._inputs['M_e'], initial_speed)
        except ValueError as exc:
            raise FmuError(str(exc)) from None
        attrs = _slave_attributes(probe)
        script = tmp / 'src' / 'truck_drivetrain_fmu_slave.py'
        script.parent.mkdir()
        script.write_text(_SLAVE_SCRIPT.format(version=__version__))
        out.parent.mkdir(parents=True, exist_ok=True)
        built = FmuBuilder.build_FMU(script, dest=out, project_files=[tmp / CONFIG_FILE])
    _complete_model_description(Path(built), attrs)
    return Path(built)


def interface(fmu) -> tuple[list[str], list[str]]:
    """The input and output names of the FMU file ``fmu``, from its model description, in its order."""
    with zipfile.ZipFile(fmu) as z:
        root = ET.fromstring(z.read('modelDescription.xml'))
    by = {'input': [], 'output': []}
    for sv in root.iter('ScalarVariable'):
        by.get(sv.get('causality'), []).append(sv.get('name'))
    return by['input'], by['output']


def _write_config(folder: Path, config: Mapping) -> Path:
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=1, allow_nan=True))
    return folder


def _variable_attributes() -> dict[str, dict]:
    """name -> {unit, min, max} for every variable that has a unit or a range (the variables every FMU has)."""
    attrs: dict[str, dict] = {}
    for name, (unit, _, lo, hi) in INPUTS.items():
        attrs[name] = {'unit': unit, 'min': lo, 'max': hi}
    for name, (unit, _) in {**OUTPUTS, **RUN_PARAMETERS}.items():
        attrs[name] = {'unit': unit}
    for spec in _model_param_specs():
        lo, hi = _param_range(spec)
        attrs[fmi_name(spec.name)] = {'unit': spec.unit, 'min': lo, 'max': hi}
    return attrs


def _slave_attributes(slave: 'TruckDrivetrain') -> dict[str, dict]:
    """:func:`_variable_attributes` and this instance's own: its elements' inputs and outputs, the tables."""
    attrs = _variable_attributes()
    n = slave._n_gears
    for name in slave._element_inputs:
        attrs[name] = {'min': 0, 'max': n} if name == 'gear' else {'unit': '-', 'min': 0.0, 'max': 1.0}
    if slave._grade0 is not None:
        attrs['grade'] = {'unit': GRADE_INPUT[0], 'min': -math.pi / 4, 'max': math.pi / 4}
    for element in slave._frictions:
        for suffix, (unit, _) in ELEMENT_OUTPUTS.items():
            attrs[f'{element}_{suffix}'] = {'unit': unit}
    for name in GEAR_OUTPUTS:
        attrs[name] = {'min': 0, 'max': n}
    attrs[fmi_name('gear')] = {'min': 0, 'max': n} if n else {'min': 1, 'max': 1}
    if n:
        attrs[GEAR_COUNT] = {'min': 1, 'max': n}
        for spec in _table_specs():   # a ratio > 0 (strict): checked at initialisation
            attrs.update({f'{spec.name}[{g}]': {'unit': spec.unit} for g in range(1, n + 1)})
    return attrs



def _fmt(x: float) -> str:
    if math.isinf(x):
        return 'INF' if x > 0 else '-INF'
    return f'{x:.17g}'


def _complete_model_description(fmu: Path, attrs: dict[str, dict] | None = None) -> None:
    """Add units, ranges, INF, output dependencies and initial unknowns to the FMU's modelDescription.xml.

    pythonfmu writes none of them; FMI 2.0 wants the unit names declared in
    UnitDefinitions, xs:double spells infinity INF, and an output listed
    without dependencies counts as depending on every input (a false direct
    feedthrough that makes Simulink see an algebraic loop around a
    controller). The outputs depend on the state only: a = r_d·q11'' has no
    direct term in M_e (the torque acts on the flywheel).
    """
    with zipfile.ZipFile(fmu) as z:
        entries = {i.filename: z.read(i.filename) for i in z.infolist()}
    root = ET.fromstring(entries['modelDescription.xml'])
    attrs = attrs if attrs is not None else _variable_attributes()
    units: dict[str, dict | None] = {}
    variables = root.find('ModelVariables')
    outputs, index = [], {}
    for k, sv in enumerate(variables.findall('ScalarVariable'), start=1):
        name = sv.get('name')
        index[name] = k
        if sv.get('causality') == 'output':
            outputs.append(k)
        typ = sv[0]
        if typ.get('start', '').lower() in ('inf', '-inf'):
            typ.set('start', 'INF' if typ.get('start').lower() == 'inf' else '-INF')
        a = attrs.get(name, {})
        if typ.tag == 'Integer':   # no unit in FMI 2.0, a range
            for key in ('min', 'max'):
                if a.get(key) is not None:
                    typ.set(key, str(int(a[key])))
            continue
        if typ.tag != 'Real':
            continue
        unit_name, exps = fmi_unit(a.get('unit', ''))
        if unit_name:
            typ.set('unit', unit_name)
            units.setdefault(unit_name, exps)
        for key in ('min', 'max'):
            if a.get(key) is not None:
                typ.set(key, _fmt(a[key]))
    if units:
        ud = ET.Element('UnitDefinitions')
        for unit_name, exps in sorted(units.items()):
            u = ET.SubElement(ud, 'Unit', name=unit_name)
            if exps is not None:
                ET.SubElement(u, 'BaseUnit', {k: str(v) for k, v in exps.items()})
        # Schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
        pos = list(root).index(root.find('CoSimulation')) + 1
        root.insert(pos, ud)
    structure = root.find('ModelStructure')
    for child in list(structure):
        structure.remove(child)
    if outputs:
        node = ET.SubElement(structure, 'Outputs')
        for k in outputs:
            ET.SubElement(node, 'Unknown', index=str(k), dependencies='')
        init = ET.SubElement(structure, 'InitialUnknowns')
        for k in outputs:  # at initialisation they depend on the parameters and the inputs
            ET.SubElement(init, 'Unknown', index=str(k))
    ET.indent(root)
    entries['modelDescription.xml'] = ET.tostring(root, encoding='UTF-8', xml_declaration=True)
    tmp = fmu.with_suffix('.fmu.part')
    with zipfile.ZipFile(tmp, 'w', zipfile.ZIP_DEFLATED) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    tmp.replace(fmu)
