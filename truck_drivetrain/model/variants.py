"""The model variants, each defined once, as data: coordinates, inertias, elements, resistance.

A :class:`Variant` names its inertial coordinates (joints) and gives a
``build(values)`` function that returns a :class:`Layout` for a mapping of
parameter values (numbers, complex numbers or arrays (P,): the assembly in
:mod:`~truck_drivetrain.model.system` broadcasts). Nothing else in the
package knows what a variant contains; runners take the assembled system.

Built in (shared/MODEL.md):

``paper``
    The model the paper computed: gear pairs kinematically rigid (eq 3),
    q2 massless (eq 13), six coordinates; the tooth springs and dampers of
    eqs 8 and 10 act on absolute angles, so this driveline is tied to ground
    (no rigid-body mode): it winds up and vibrates, it does not roll away.
``series``
    The physical reading of the same parameters, a driveline that rolls:
    every gear its own coordinate, gears reduce speed, each mesh a linear
    spring-damper on the tooth deflection (``k_mesh``, ``zeta_mesh``), the
    resistance opposing the motion.

A user's own variant is a :class:`Variant` too: pass the object wherever a
variant name is taken, or register it (:func:`register`), or name it by
import path, ``'package.module:NAME'`` (how a node started from the command
line finds it).
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .elements import DeadZone, EngineDynamics, ModelError, Resistance, SpringDamper, friction_clutch, spring
from .gearbox import Gearbox, gearbox_from_values

__all__ = ['Layout', 'Variant', 'PAPER', 'SERIES', 'VARIANTS', 'get', 'register', 'c_u', 'c_sd']


@dataclass(frozen=True)
class Layout:
    """What a variant is for one value set (or a batch of them).

    Attributes
    ----------
    inertias : sequence, one per joint
        Inertia of each coordinate, kg·m² (numbers or arrays (P,)).
    elements : sequence of SpringDamper
        Springs and dampers, added in this order.
    resistance : Resistance
        The driving resistance on the wheel coordinate.
    kinematics : sequence or None
        The driveline turning as one body (the gear-train kinematics), rad
        per rad of the engine joint: the rigid-body mode (the null vector of
        K) of a variant that rolls; None for one tied to ground.
    speed_ratio : number or None
        ω_engine/ω_wheel with the driveline turning as one body, the i of a
        comfort controller's twist rate ω_engine − i·ω_wheel; None: from the
        kinematics.
    """

    inertias: Sequence[Any]
    elements: Sequence[SpringDamper]
    resistance: Resistance
    kinematics: Sequence[Any] | None = None
    speed_ratio: Any = None
    #: The actuator between requested and delivered engine torque (default: ideal).
    engine: EngineDynamics = field(default_factory=EngineDynamics)
    #: The coordinates of this layout where they differ from the variant's (a clutch disc added).
    joints: Sequence[str] | None = None
    #: The shifting gearbox (ratio tables), None for fixed ratios.
    gearbox: Gearbox | None = None


@dataclass(frozen=True)
class Variant:
    """One drivetrain model: its coordinates and how to lay it out from parameter values.

    Attributes
    ----------
    name : str
        The variant's name (the ``model`` parameter, ``--model``).
    joints : tuple of str
        Inertial coordinates, in state order; ``engine`` takes M_e,
        ``wheel`` carries the resistance and gives a = r_d·q''.
    build : callable
        values mapping -> :class:`Layout`.
    rolls : bool
        Whether the driveline has a rigid-body mode along its kinematics (it
        can drive away; an initial speed is allowed). Such a variant's
        layout must give its kinematics.
    description : str
        One line for help texts and recordings.
    """

    name: str
    joints: tuple
    build: Callable[[Mapping[str, Any]], Layout] = field(repr=False)
    rolls: bool = False
    description: str = ''
    engine: str = 'flywheel'
    wheel: str = 'wheel'

    def __post_init__(self):
        if len(set(self.joints)) != len(self.joints):
            raise ModelError(f"variant '{self.name}': joint names repeat in {self.joints}")
        for role in ('engine', 'wheel'):
            if getattr(self, role) not in self.joints:
                raise ModelError(f"variant '{self.name}': {role} joint '{getattr(self, role)}' is not "
                                 f"one of its joints {self.joints}")

    def index(self, joint: str) -> int:
        """Position of ``joint`` among the coordinates."""
        return self.joints.index(joint)


# -- derived stiffnesses (complex- and batch-safe) --------------------------------------------

def c_u(v: Mapping[str, Any]):
    """Drive shaft + tyre in series, 1/c_u = 1/c_o + 1/c_t (eq 9), N·m/rad, from the values ``v``.

    A 'c_u' entry of ``v`` overrides eq 9.
    """
    from ..params import c_u as derived   # eq 9 is written once, there
    return derived(v)


def c_sd(v: Mapping[str, Any]):
    """The clutch c_s in series with the shaft c_d of the values ``v`` (q2 eliminated, eq 13), N·m/rad.

    c_d = inf: a rigid shaft, c_sd = c_s.
    """
    c_s, c_d = v['c_s'], v['c_d']
    if np.ndim(c_d):
        with np.errstate(invalid='ignore'):
            return np.where(np.isinf(np.real(c_d)), c_s, c_s * c_d / (c_s + c_d))
    if not np.iscomplexobj(c_d) and math.isinf(float(np.real(c_d))):
        return c_s
    return c_s * c_d / (c_s + c_d)


def _wheel_inertia(v):
    # J11 = 4·I_t + m·r_d²/η_u: four wheels and the vehicle's mass reflected to the wheel angle
    return 4.0 * v['I_t'] + v['m'] * v['r_d'] ** 2 / v['eta_u']


#: The HIL plant's parameters and their 'off' values (shared/MODEL.md: `series` only).
PLANT_OFF = {'backlash': 0.0, 'engine_lag': 0.0, 'engine_delay': 0.0, 'engine_speed_rpm': (),
             'engine_full_load_nm': (), 'engine_drag_nm': (), 'wheel_speed_teeth': 0,
             'engine_speed_teeth': 0, 'sensor_noise_rad_s': 0.0, 'accel_noise': 0.0, 'sensor_delay': 0.0,
             'sensors': False}


#: The clutch's and the gearbox's parameters and their 'off' values (shared/MODEL.md: `series` only).
DRIVELINE_OFF = {'clutch_torque_nm': 0.0, 'clutch_disc_inertia': 0.1, 'clutch_peak': 1.25,
                 'clutch_mu_slope': 0.0, 'clutch_lag': 0.05, 'gearbox_i1': (), 'gearbox_i2': (),
                 'gearbox_i3': (), 'gear': 1, 'shift_release_torque': 50.0, 'sync_torque_nm': 400.0,
                 'sync_tolerance': 0.5, 'brake_torque_nm': 0.0}


def _refuse_plant(v: Mapping[str, Any], model: str) -> None:
    for name, off in DRIVELINE_OFF.items():
        value = v.get(name, off)
        on = len(value) > 0 if isinstance(value, (tuple, list)) else bool(np.any(np.asarray(value) != off))
        if on:
            raise ModelError(f"{name} = {value!r}: the '{model}' model has no friction clutch or gearbox (its "
                             f"gear pairs are rigid); use model 'series' or {name} = {off!r}")
    for name, off in PLANT_OFF.items():
        value = v.get(name, off)
        on = len(value) > 0 if isinstance(value, (tuple, list)) else bool(np.any(np.asarray(value) != off))
        if on:
            raise ModelError(f"{name} = {value!r}: the '{model}' model has no HIL plant (it is tied to "
                             f"ground); use model 'series' or {name} = {off!r}")


def _paper(v: Mapping[str, Any]) -> Layout:
    _refuse_plant(v, 'paper')
    i1, i2, i3, i4 = v['i1'], v['i2'], v['i3'], v['i4']
    inertias = [v['I_z'], v['I3'] + i1 ** 2 * v['I4'], v['I5'] + i2 ** 2 * v['I6'],
                v['I7'] + i3 ** 2 * v['I8'], v['I9'] + 2.0 * i4 ** 2 * v['I10'], _wheel_inertia(v)]
    # Shafts between rigid gear pairs: q4 = -i1 q3 etc. (eq 3), so c1 acts on q5 + i1 q3.
    elements = [
        spring('clutch', {'flywheel': -1.0, 'gear3': 1.0}, c_sd(v), v['k_s'], output=True),
        spring('shaft1', {'gear3': i1, 'gear5': 1.0}, v['c1'], v['k1'], output=True),
        spring('shaft2', {'gear5': i2, 'gear7': 1.0}, v['c2'], v['k2'], output=True),
        spring('shaft3', {'gear7': i3, 'gear9': 1.0}, v['c3'], v['k3'], output=True),
        # two half-shaft/tyre branches: energy c_u (q11 + i4 q9)^2 = ½ (2 c_u)(...)^2
        spring('half_shafts', {'gear9': i4, 'wheel': 1.0}, 2.0 * c_u(v), 2.0 * v['k_u'], output=True),
    ]
    # Tooth terms of eqs 8 and 10: on absolute angles, i.e. to ground.
    for joint, c_key, k_key, i, r in (('gear3', 'c34', 'k34', i1, v['r4']), ('gear5', 'c56', 'k56', i2, v['r6']),
                                      ('gear7', 'c78', 'k78', i3, v['r8']), ('gear9', 'c910', 'k910', i4, v['r10'])):
        factor = 4.0 * i ** 2 * r ** 2
        elements.append(spring(f'teeth_{joint}', {joint: 1.0}, factor * v[c_key], factor * v[k_key]))
    # eq 3 makes every stage a speed-up (q_{i+1} = -i_k q_i): as one body the wheel would
    # turn i1·i2·i3·i4 times faster than the engine, same sense (four reversals)
    return Layout(inertias, elements, Resistance.from_values(v, 'as_printed'), None,
                  speed_ratio=1.0 / (i1 * i2 * i3 * i4))


def _series(v: Mapping[str, Any]) -> Layout:
    gearbox = gearbox_from_values(v)
    if gearbox is None:
        i1, i2, i3 = v['i1'], v['i2'], v['i3']
        if v.get('gear', 1) != 1:
            raise ModelError(f"gear = {v['gear']!r} without gearbox tables; expected 1 or give gearbox_i1..3")
    else:   # the start gear's row; in neutral the main stage has no mesh
        i1, i2, i3 = (gearbox.ratio(s, gearbox.gear) for s in range(3))
    i4 = v['i4']
    T_c = v.get('clutch_torque_nm', 0.0)
    if np.ndim(T_c) or np.ndim(v.get('gear', 1)):
        raise ModelError('clutch_torque_nm and gear cannot be batch columns of the System (each is a '
                         'different model); run the sets one by one')
    disc = float(np.real(T_c)) > 0
    joints = SERIES_CLUTCH_JOINTS if disc else SERIES_JOINTS
    inertias = [v['I_z']] + ([v.get('clutch_disc_inertia', 0.1)] if disc else []) + [
        v['I3'], v['I4'], v['I5'], v['I6'], v['I7'], v['I8'], v['I9'], 2.0 * v['I10'], _wheel_inertia(v)]
    J = dict(zip(joints, inertias))
    elements = [
        # with a clutch, its damper spring c_s (in series with c_d) joins the disc to the gearbox input
        spring('clutch', {'clutch_disc' if disc else 'flywheel': -1.0, 'gear3': 1.0}, c_sd(v), v['k_s'],
               output=True),
        spring('shaft1', {'gear4': -1.0, 'gear5': 1.0}, v['c1'], v['k1'], output=True),
        spring('shaft2', {'gear6': -1.0, 'gear7': 1.0}, v['c2'], v['k2'], output=True),
        spring('shaft3', {'gear8': -1.0, 'gear9': 1.0}, v['c3'], v['k3'], output=True),
        _half_shafts(v),
    ]
    if disc:
        elements.append(_clutch(v))
    T_b = float(np.real(v.get('brake_torque_nm', 0.0)))
    if T_b > 0:
        # the service brake: Coulomb friction between the wheel and ground (stuck holds the truck at
        # rest, which a viscous brake cannot), its run input 'brake' released unless given
        elements.append(friction_clutch('brake', {'wheel': 1.0}, T_b, 1.0, input='brake', input_default=0.0))
    # Meshes on the tooth deflection δ = r_i q_i + r_{i+1} q_{i+1}: the driven gear's radius is
    # given, the pinion's is r_{i+1}/i_k (reduction gears); damping from zeta_mesh on the pair's m_eq.
    for pinion, driven, i, r_driven in (('gear3', 'gear4', i1, v['r4']), ('gear5', 'gear6', i2, v['r6']),
                                        ('gear7', 'gear8', i3, v['r8']), ('gear9', 'gear10', i4, v['r10'])):
        if i is None:   # neutral: the main stage's mesh carries nothing
            continue
        r_pinion = r_driven / i
        m_eq = 1.0 / (r_pinion ** 2 / J[pinion] + r_driven ** 2 / J[driven])
        b = 2.0 * v['zeta_mesh'] * np.sqrt(v['k_mesh'] * m_eq)
        elements.append(spring(f'mesh_{pinion}_{driven}', {pinion: r_pinion, driven: r_driven},
                               v['k_mesh'], b))
    # Rigid-body motion: each reduction stage turns the next shaft 1/i_k as fast, opposite sense
    # (in neutral, as gear 1's main ratio would: the shape of a mode the split driveline does not have)
    i2k = gearbox.stages[1].ratios[0] if i2 is None else i2
    phi5 = -1.0 / i1
    phi7 = -phi5 / i2k
    phi9 = -phi7 / i3
    phi11 = -phi9 / i4
    rigid = [1.0] + ([1.0] if disc else []) + [1.0, phi5, phi5, phi7, phi7, phi9, phi9, phi11, phi11]
    return Layout(inertias, elements, Resistance.from_values(v, 'opposing'), rigid,
                  speed_ratio=i1 * i2k * i3 * i4, engine=EngineDynamics.from_values(v),
                  joints=joints if disc else None, gearbox=gearbox)


def _clutch(v: Mapping[str, Any]):
    # the friction faces between the flywheel and the disc; φ as a table (MODEL.md's max(0, 1 + slope·|Δω|))
    slope = float(np.real(v.get('clutch_mu_slope', 0.0)))
    if slope < 0:
        table = ((0.0, -1.0 / slope), (1.0, 0.0))
    elif slope > 0:   # rising: a far point, beyond any slip a drivetrain reaches
        table = ((0.0, 1e4), (1.0, 1.0 + slope * 1e4))
    else:
        table = ((0.0,), (1.0,))
    return friction_clutch('clutch_friction', {'flywheel': -1.0, 'clutch_disc': 1.0},
                           float(np.real(v['clutch_torque_nm'])), float(np.real(v.get('clutch_peak', 1.25))),
                           table=table, input='clutch', lag=float(np.real(v.get('clutch_lag', 0.05))))


def _half_shafts(v: Mapping[str, Any]) -> SpringDamper:
    # θ = q11 − q10; with backlash the dead-zone element of shared/MODEL.md "The HIL plant"
    coeffs = {'gear10': -1.0, 'wheel': 1.0}
    play = v.get('backlash', 0.0)
    if np.ndim(play):
        raise ModelError('backlash cannot be a batch column of the System (each contact state is '
                         'its own linear system); run the sets one by one')
    if np.real(play) > 0:
        return DeadZone('half_shafts', tuple(coeffs.items()), 2.0 * c_u(v), 2.0 * v['k_u'], True, play)
    return spring('half_shafts', coeffs, 2.0 * c_u(v), 2.0 * v['k_u'], output=True)


PAPER_JOINTS = ('flywheel', 'gear3', 'gear5', 'gear7', 'gear9', 'wheel')
SERIES_JOINTS = ('flywheel', 'gear3', 'gear4', 'gear5', 'gear6', 'gear7', 'gear8', 'gear9', 'gear10', 'wheel')
#: The series model's coordinates with a friction clutch: its disc between the flywheel and gear 3.
SERIES_CLUTCH_JOINTS = SERIES_JOINTS[:1] + ('clutch_disc',) + SERIES_JOINTS[1:]

PAPER = Variant('paper', PAPER_JOINTS, _paper, rolls=False,
                description="the paper's model: rigid gear pairs, tied to ground by the tooth terms")
SERIES = Variant('series', SERIES_JOINTS, _series, rolls=True,
                 description='a driveline that rolls: reduction gears, compliant meshes, opposing resistance')

_REGISTRY: dict[str, Variant] = {PAPER.name: PAPER, SERIES.name: SERIES}
#: The built-in variant names.
VARIANTS = tuple(_REGISTRY)


def register(variant: Variant) -> Variant:
    """Make ``variant`` known by its name (for ``get`` and every runner that takes a name)."""
    if not isinstance(variant, Variant):
        raise ModelError(f'register() takes a Variant, not {type(variant).__name__}')
    if variant.name in VARIANTS and _REGISTRY[variant.name] is not variant:
        raise ModelError(f"'{variant.name}' is a built-in variant; choose another name")
    _REGISTRY[variant.name] = variant
    return variant


def get(variant: str | Variant) -> Variant:
    """The :class:`Variant` that ``variant`` names.

    ``variant``: a registered name ('paper', 'series', or one given to
    :func:`register`), an import path 'package.module:NAME', or a Variant
    (returned as is).
    """
    if isinstance(variant, Variant):
        return variant
    if not isinstance(variant, str):
        raise ModelError(f'model = {variant!r}; expected a variant name ({", ".join(_REGISTRY)}) or a Variant')
    if variant in _REGISTRY:
        return _REGISTRY[variant]
    if ':' in variant:
        module, _, attr = variant.partition(':')
        try:
            found = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ModelError(f"model = '{variant}': cannot import it ({exc}); expected 'package.module:NAME' "
                             'naming a Variant') from None
        if not isinstance(found, Variant):
            raise ModelError(f"model = '{variant}' is a {type(found).__name__}, not a Variant")
        return found
    raise ModelError(f"unknown model variant '{variant}'; expected one of {tuple(_REGISTRY)} "
                     "or an import path 'package.module:NAME'")
