"""The truck drivetrain model: element kinds, the variants built from them, the assembled system.

- :mod:`.elements`: spring-dampers on a combination of coordinates, the driving resistance.
- :mod:`.variants`: ``paper`` and ``series`` (shared/MODEL.md) as data; a user's own the same way.
- :mod:`.system`: :class:`System` (batched, complex-safe) and its one-set view
  :class:`DrivetrainModel` (outputs, equilibrium, modes, FRF).
- :mod:`.gearbox`: the ``series`` model's shifting gearbox (ratio tables, stages, thresholds).

Units: rad, rad/s, N·m, N·m/rad, N·m·s/rad, kg·m², m, kg, s.
"""
from __future__ import annotations

from typing import Any, Mapping

from ..params import Params
from .elements import (RESISTANCE_KINDS, DeadZone, FrictionClutch, ModelError, Resistance, SpringDamper,
                       friction_clutch, spring)
from .gearbox import Gearbox, GearStage
from .system import DrivetrainModel, Mode, System, modes_of
from .variants import PAPER, SERIES, VARIANTS, Layout, Variant, get as get_variant, register

__all__ = ['VARIANTS', 'JOINTS', 'SHAFTS', 'DrivetrainModel', 'System', 'Mode', 'modes_of', 'Variant',
           'Layout', 'SpringDamper', 'DeadZone', 'FrictionClutch', 'friction_clutch', 'Resistance', 'RESISTANCE_KINDS', 'spring', 'get_variant', 'register',
           'ModelError', 'PAPER', 'SERIES', 'second_order_matrices', 'resistance_torque', 'Gearbox', 'GearStage']

#: Inertial coordinates of each built-in variant, as joint names (shared/INTERFACE.md).
JOINTS = {v.name: v.joints for v in (PAPER, SERIES)}
#: Paper's coordinate index of each joint (q1, q3, ...), for docs and plots.
PAPER_COORD = {'flywheel': 1, 'gear3': 3, 'gear4': 4, 'gear5': 5, 'gear6': 6, 'gear7': 7,
               'gear8': 8, 'gear9': 9, 'gear10': 10, 'wheel': 11}
#: The built-in variants' shaft-torque outputs, drive torque positive.
SHAFTS = ('clutch', 'shaft1', 'shaft2', 'shaft3', 'half_shafts')


def second_order_matrices(values: Mapping[str, Any], variant: str | Variant = 'paper'):
    """M, C, K (n x n) and F (n x 2) of ``M q'' + C q' + K q = F [M_e, Q11]`` for one value set.

    ``values`` maps parameter names to numbers (float, or complex for a
    complex-step derivative; a 'c_u' entry overrides eq 9); ``variant`` is a
    name or a Variant. The one-set slice of :class:`System`.
    """
    s = System(variant, values)
    return s.M[0], s.C[0], s.K[0], s.F[0]


def resistance_torque(v, p: Params, variant: str | Variant):
    """Generalised force Q11 on the wheel coordinate (eq 11), N·m, at vehicle speed v (m/s).

    ``paper`` takes eq 11 as printed (rolling resistance constant, drag
    KA·v²); ``series`` makes them oppose the motion (f·m·g·cos α·tanh(v/v_eps),
    KA·v·|v|). ``p`` is the truck's Params, ``variant`` a name or a Variant.
    """
    import numpy as np
    return System(variant, p.as_dict()).resistance.torque(np.asarray(v, dtype=float))
