"""The three-stage gearbox of the ``series`` model: ratio tables, the gear engaged, how a shift runs.

shared/MODEL.md "The clutch and the gearbox": a splitter × main × range
box (stage 1, gears 3-4; stage 2, gears 5-6; stage 3, gears 7-8) whose
stages take the ratios of row g of the tables in gear g; gear 0 is
neutral (the main stage carries nothing). This module only describes the
box; the hybrid engine (:mod:`truck_drivetrain.hybrid`) makes one mesh and
one synchroniser per distinct ratio of each stage and runs the shifts.

Units: N·m, rad/s, m, N/m.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from .elements import ModelError

__all__ = ['GearStage', 'Gearbox', 'STAGES', 'gearbox_from_values']

#: (stage name, pinion joint, driven joint, the driven gear's radius parameter, its fixed ratio parameter)
STAGES = (('splitter', 'gear3', 'gear4', 'r4', 'i1'), ('main', 'gear5', 'gear6', 'r6', 'i2'),
          ('range', 'gear7', 'gear8', 'r8', 'i3'))
#: The stage that neutral frees.
NEUTRAL_STAGE = 1


@dataclass(frozen=True)
class GearStage:
    """One stage: its mesh between ``pinion`` and ``driven`` and its ratio in every forward gear.

    ``r_driven`` (m) is the driven gear's radius, the pinion's r_driven/i in
    ratio i; ``k`` (N/m) and ``zeta`` the mesh stiffness and damping ratio.
    """

    name: str
    pinion: str
    driven: str
    r_driven: float
    ratios: tuple
    k: float
    zeta: float

    @property
    def choices(self) -> tuple:
        """The stage's distinct ratios, in order of first use (gear 1 first)."""
        return tuple(dict.fromkeys(self.ratios))


@dataclass(frozen=True)
class Gearbox:
    """The stages, the start gear (0 neutral ... n) and the shift's thresholds (N·m, N·m, rad/s)."""

    stages: tuple
    gear: int
    release_torque: float
    sync_torque: float
    sync_tolerance: float

    @property
    def n_gears(self) -> int:
        return len(self.stages[0].ratios)

    def ratio(self, stage: int, gear: int):
        """Stage ``stage``'s ratio in ``gear`` (None: the main stage in neutral, free).

        In neutral the other stages are as in gear 1 at the start; a shift to
        neutral while driving leaves them as they are (the hybrid engine).
        """
        if gear == 0:
            return None if stage == NEUTRAL_STAGE else self.stages[stage].ratios[0]
        return self.stages[stage].ratios[gear - 1]

    def totals(self) -> tuple:
        """i1·i2·i3 of every forward gear."""
        return tuple(a * b * c for a, b, c in zip(*(st.ratios for st in self.stages)))


def gearbox_from_values(v: Mapping[str, Any]) -> Gearbox | None:
    """The gearbox of the values ``v`` (gearbox_i1..3, gear, the shift thresholds), None without tables."""
    from ..params import ParameterError, check_driveline
    tables = [tuple(v.get(f'gearbox_i{k}', ())) for k in (1, 2, 3)]
    if not any(tables):
        return None
    try:
        check_driveline(v)
    except ParameterError as exc:
        raise ModelError(str(exc)) from None
    stages = tuple(GearStage(name, pinion, driven, float(v[r]), tuple(float(x) for x in t),
                             float(v['k_mesh']), float(v['zeta_mesh']))
                   for (name, pinion, driven, r, _), t in zip(STAGES, tables))
    return Gearbox(stages, int(v.get('gear', 1)), float(v.get('shift_release_torque', 50.0)),
                   float(v.get('sync_torque_nm', 400.0)), float(v.get('sync_tolerance', 0.5)))
