"""The linear model a hybrid run is while no mode changes: every clutch stuck, the gearbox in its gear.

A friction clutch that stays stuck holds its slip Δω = Σ a_j·q_j' at zero and
passes whatever torque that takes; a gearbox that does not shift keeps the
meshes of its gear engaged at their start offsets. Over such a run the
hybrid engine (:mod:`truck_drivetrain.hybrid`) steps exactly a linear model,
and this module builds that model as a variant of its own, so that the
linear runners (sensitivity, sweep) take it as they take any other:

- a stuck clutch between two joints at equal speed (coefficients −a and +a,
  as the series truck's between the flywheel and its disc) merges them: the
  inertias add, the elements on the one taken out act on the other;
- a gearbox is held in the start gear (the ``gear`` parameter): its tables
  resolve to that gear's fixed ratios i1, i2, i3 (:func:`in_gear`), which is
  the layout the hybrid engine starts from (gear 0, neutral, splits the
  driveline and is refused).

Whether a run stays in those modes is the hybrid engine's to say (a runner
runs it and refuses the run otherwise); :func:`expand_state` maps a state of
the locked model to the full coordinates, the merged joint beside the one it
rides with.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from .elements import FrictionClutch, ModelError
from .variants import Layout, Variant, get

__all__ = ['locked_variant', 'in_gear', 'merged_joints', 'expand_state']


def merged_joints(variant: Variant, layout: Layout) -> dict[str, str]:
    """{joint taken out: joint it rides with} for each friction clutch of ``layout`` (a ``variant`` layout).

    Refuses (ModelError) a clutch that is not a pure equal-speed lock of two
    joints, and one between the engine and the wheel joints.
    """
    out: dict[str, str] = {}
    for el in layout.elements:
        if not isinstance(el, FrictionClutch):
            continue
        coeffs = [(j, float(np.real(c))) for j, c in el.coeffs if float(np.real(c)) != 0.0]
        if len(coeffs) != 2 or coeffs[0][1] != -coeffs[1][1]:
            raise ModelError(f"friction clutch '{el.name}' on {dict(coeffs)}: only a clutch locking two joints "
                             'at equal speed (coefficients -a and +a) has a locked linear model here')
        (ja, _), (jb, _) = coeffs
        ja, jb = out.get(ja, ja), out.get(jb, jb)
        roles = {variant.engine, variant.wheel}
        if ja in roles and jb in roles:
            raise ModelError(f"friction clutch '{el.name}' locks the engine and the wheel joints together; "
                             'no locked linear model of it here')
        gone, keep = (jb, ja) if ja in roles else (ja, jb) if jb in roles else (jb, ja)
        for k, v in list(out.items()):
            if v == gone:
                out[k] = keep
        out[gone] = keep
    return out


_TABLES = ('gearbox_i1', 'gearbox_i2', 'gearbox_i3')


def in_gear(values: Mapping[str, Any]) -> dict:
    """``values`` with the gearbox tables resolved to the fixed ratios i1, i2, i3 of gear ``values['gear']``.

    What the tables mean (the spec table: "[] = the fixed i1"): in gear g the
    stages take row g. Without tables, ``values`` as they are. Refuses gear 0
    (neutral: the driveline splits) and a gear beyond the tables (ModelError).
    """
    v = dict(values)
    tables = [tuple(v.get(k, ())) for k in _TABLES]
    if not any(tables):
        return v
    g = v.get('gear', 1)
    if isinstance(g, (float, np.floating)) and float(g).is_integer():   # a sweep's column is floats
        g = int(g)
    n = max(len(t) for t in tables)
    if g == 0:
        raise ModelError('gear = 0 (neutral): the engine is not connected to the wheels, there is no locked '
                         f'driveline to run; give a gear 1 ... {n}')
    if not (isinstance(g, (int, np.integer)) and 1 <= g <= n) or any(len(t) != n for t in tables):
        raise ModelError(f'gear = {g!r} with gearbox tables of {[len(t) for t in tables]} gears; expected '
                         f'equal tables and a gear 1 ... {n}')
    for k, (name, t) in enumerate(zip(('i1', 'i2', 'i3'), tables)):
        v[name] = float(t[g - 1])
        v[_TABLES[k]] = ()
    v['gear'] = 1
    return v


def _locked_layout(variant: Variant, values: Mapping[str, Any]) -> Layout:
    layout = variant.build(in_gear(values))
    gb = layout.gearbox
    joints = tuple(layout.joints) if layout.joints is not None else variant.joints
    merge = merged_joints(variant, layout)
    if not merge:
        return dataclasses.replace(layout, gearbox=None) if gb is not None else layout
    keep = [j for j in joints if j not in merge]
    J = dict(zip(joints, layout.inertias))
    inertias = []
    for j in keep:
        total = J[j]
        for gone, into in merge.items():
            if into == j:
                total = total + J[gone]
        inertias.append(total)
    elements = []
    for el in layout.elements:
        if isinstance(el, FrictionClutch):
            continue
        coeffs: dict[str, Any] = {}
        for j, c in el.coeffs:
            j = merge.get(j, j)
            coeffs[j] = coeffs[j] + c if j in coeffs else c
        elements.append(dataclasses.replace(el, coeffs=tuple(coeffs.items())))
    kin = None
    if layout.kinematics is not None:
        kin = [k for j, k in zip(joints, layout.kinematics) if j not in merge]
    return dataclasses.replace(layout, inertias=inertias, elements=elements, kinematics=kin,
                               joints=tuple(keep), gearbox=None)


def locked_variant(variant: str | Variant) -> Variant:
    """``variant`` with every friction clutch stuck and its gearbox held in the start gear: a linear variant.

    Its layout for the values ``v`` is the one of ``v`` with each clutch's
    two joints merged (:func:`merged_joints`) and the gearbox's tables
    dropped (the meshes of gear ``v['gear']`` stay). A variant without
    clutches or gearbox for ``v`` gives its own layout.
    """
    var = get(variant)
    return Variant(f'{var.name} (locked)', var.joints, lambda v: _locked_layout(var, v), rolls=var.rolls,
                   description=f'{var.name} with its clutches stuck and its gearbox in one gear',
                   engine=var.engine, wheel=var.wheel)


def expand_state(x, locked_joints, full_joints, merge: Mapping[str, str], offsets: Mapping[str, float] | None = None):
    """A locked model's state(s) x (..., 2·len(locked_joints)) in the full coordinates (..., 2·len(full_joints)).

    ``merge`` is :func:`merged_joints`'s {joint taken out: joint it rides
    with}: a merged joint turns with that one, at its angle plus
    ``offsets[joint]`` (rad, default 0).
    """
    x = np.asarray(x)
    nl, nf = len(locked_joints), len(full_joints)
    ix = {j: k for k, j in enumerate(locked_joints)}
    out = np.zeros(x.shape[:-1] + (2 * nf,), x.dtype)
    for k, j in enumerate(full_joints):
        src = ix[merge.get(j, j)]
        out[..., k] = x[..., src] + (offsets or {}).get(j, 0.0)
        out[..., nf + k] = x[..., nl + src]
    return out
