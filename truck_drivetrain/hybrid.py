"""The hybrid engine: a linear drivetrain with any number of switching elements, stepped exactly.

A switching element has modes, and in each mode the drivetrain is linear:

- a dead zone (:class:`~truck_drivetrain.model.elements.DeadZone`, backlash):
  closed on either side (the spring acts, shifted by ±α) or open (no torque);
- a friction clutch (:class:`~truck_drivetrain.model.elements.FrictionClutch`):
  sliding forward or backward (a torque u·T_c·φ(|Δω|) against the slip, held
  over the step like the engine torque), stuck (the slip held at zero by a
  constraint torque, solved together with every other stuck clutch) or free
  (u <= 0, no torque).

Each combination of modes that changes the matrices (which dead zones are
open, which clutches are stuck) has its own zero-order hold, computed once by
:func:`truck_drivetrain.discretize.zoh` for the step h and its binary
fractions h/2 ... h/2^L, and cached (all of them at construction when there
are at most ``cache_slots`` combinations, so a loop never takes a matrix
exponential after warm-up; otherwise on first use, least recently used out).

In a mode with the stuck set S (rows g_k of the slip combinations), the
coordinates obey M q'' = Q(z, u) + Gᵀλ with G q'' = 0, so

    q'' = P·Q,   P = M⁻¹ − M⁻¹Gᵀ W G M⁻¹,   λ = −W G M⁻¹ Q,   W = (G M⁻¹ Gᵀ)⁻¹

both linear in the state and the inputs: λ, the torque each stuck clutch
transmits, is an output of the mode, checked against its static limit
peak·u·T_c.

What the engine provides (issue 17):

- **located mode changes**: a step whose end lies in another mode than its
  start is redone by binary descent, as the dead zone's always was: the
  largest aligned sub-step that stays in the mode is taken, so a change is
  located to within h/2^L (about 1 µs at 1 ms), the modes switch, and the
  rest of the step runs in the new mode. Several elements may change within
  one step, each located.
- **consistent modes for coupled elements**: where clutches stick, or one
  breaks away, the stuck set is resolved as one: the constraint torques of
  the candidate set are solved together, the clutch most over its limit
  slides (in the direction its torque pushes) and the rest are solved
  again, until every stuck clutch holds. The speeds are then projected onto
  the constraints conserving momentum (the lock is inelastic; the few µJ
  this loses are counted as that clutch's heat).
- **commanded modes**: an input that changes a mode (u falling to 0 frees a
  clutch, u > 0 engages a free one) acts between steps, then the modes are
  resolved as above.

What it adds for a gearbox (issue 18; :mod:`truck_drivetrain.model.gearbox`, docs/drivetrain.md):

- **gear meshes**: one switching element per ratio a stage can take, engaged
  or not by command (a bit of the mode key each); an engaged mesh acts on its
  deflection from the offset δ0 it engaged at, δ0 one more held input;
- **synchronisers**: a friction clutch per ratio on the slip across it, its
  input switched by the gearbox;
- **watches**: one linear function of the state per stage, checked at each
  step's end (a mesh's torque below the release torque, a synchroniser's slip
  within tolerance); the kernel stops the call there and the gearbox, in
  Python, releases or engages between steps, then the run goes on.

Energy is booked exactly for held inputs: over a (sub-)step the slip's
integral is the change of the slip angle, so a sliding clutch dissipates
s·T·Δδ (>= 0), the engine does M_e·Δq_engine and the resistance Q11·Δq_wheel;
on request (``dissipation``) the dampers' ∫q'ᵀCq'dt, exactly, per sub-step.

Units: rad, rad/s, N·m, J, s.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .discretize import zoh
from .errors import TruckDrivetrainError
from .model import DrivetrainModel
from .model.gearbox import NEUTRAL_STAGE
from .model.elements import HAVE_NUMBA, contact_region, engine_map_limits, njit, q11

if HAVE_NUMBA:   # the step's helpers inlined: a call passing a dozen arrays costs more than its body
    import numba
    _inline = numba.njit(cache=True, fastmath=False, nogil=True, inline='always')
else:  # pragma: no cover
    _inline = njit
from .params import ParameterError, whole_multiple

__all__ = ['LEVELS', 'FREE', 'STUCK', 'HybridEngine', 'Prebuild', 'HybridBlock', 'HybridError', 'uses_hybrid']

#: Binary levels of the event location: a change is located to within step/2**LEVELS.
LEVELS = 10
#: Clutch mode codes (Modelica's): ±1 sliding with the sign of the slip, 0 stuck, 2 free.
STUCK, FREE = 0, 2
#: Most switching elements one engine takes (the mode table has 2**elements entries).
MAX_ELEMENTS = 20
_NEED = -1   # kernel status: a mode combination's matrices are missing (its key in need[0])


class HybridError(TruckDrivetrainError, ValueError):
    """A hybrid model or run that cannot be stepped; the message says why."""


def uses_hybrid(model: DrivetrainModel) -> bool:
    """Whether ``model`` has friction clutches, more than one dead zone or a gearbox (the hybrid engine's own)."""
    return (bool(model.clutches) or len(model.dead_zones) > 1
            or getattr(model.system, 'gearbox', None) is not None)


# -- the compiled kernel ----------------------------------------------------------------------

@_inline
def _phi(tw, tf, tl, c, w):
    # φ(|w|) of clutch c from its table (linear, held beyond the last point)
    w = abs(w)
    m = tl[c]
    if w >= tw[c, m - 1]:
        return tf[c, m - 1]
    lo, hi = 0, m - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if tw[c, mid] <= w:
            lo = mid
        else:
            hi = mid
    return tf[c, lo] + (w - tw[c, lo]) / (tw[c, hi] - tw[c, lo]) * (tf[c, hi] - tf[c, lo])


@_inline
def _dot(a, z, n):
    acc = 0.0
    for j in range(n):
        acc += a[j] * z[j]
    return acc


@_inline
def _sdot(ix, cf, e, z, off):
    # Σ_j cf[e, j]·z[off + ix[e, j]] over the element's nonzero coefficients (ix < 0 ends the list)
    acc = 0.0
    for j in range(ix.shape[1]):
        i = ix[e, j]
        if i < 0:
            break
        acc += cf[e, j] * z[off + i]
    return acc


@_inline
def _key(dz_reg, cl_mode, ms_on):
    key = 0
    D = dz_reg.shape[0]
    C = cl_mode.shape[0]
    for d in range(D):
        if dz_reg[d] == 0:
            key |= 1 << d
    for c in range(C):
        if cl_mode[c] == 0:
            key |= 1 << (D + c)
    for m in range(ms_on.shape[0]):   # a gear mesh engaged (its bit set), commanded from outside
        if ms_on[m] != 0:
            key |= 1 << (D + C + m)
    return key


@_inline
def _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off):
    # cl_a here is the (ix, cf) pair of the clutches' sparse slip combinations
    # u = [M_in, Q11, s_d·α_d ..., f_c ..., δ0_m ...]; a sliding clutch's f = −s·T_max·φ(|Δω|) at the
    # state z; an engaged mesh's spring acts on its deflection from δ0_m, the one it engaged at
    D = dz_reg.shape[0]
    C = cl_mode.shape[0]
    for m in range(ms_on.shape[0]):
        u[2 + D + C + m] = ms_off[m] if ms_on[m] != 0 else 0.0
    u[0] = m_in
    u[1] = q
    for d in range(D):
        u[2 + d] = dz_reg[d] * dz_alpha[d]
    for c in range(cl_mode.shape[0]):
        mo = cl_mode[c]
        if mo == 1 or mo == -1:
            w = _sdot(cl_a[0], cl_a[1], c, z, n)
            u[2 + D + c] = -mo * tmax[c] * _phi(tw, tf, tl, c, w)
        else:
            u[2 + D + c] = 0.0


@_inline
def _mv(AdT, BdT, slot, lev, z, u, y, ju):
    # y = Ad·z + Bd·u of the slot and level from their transposes, column by column: each y[i] sums
    # its terms in the same order as a row's dot product would (the inputs, then the states), so the
    # result is that one to the bit, but the rows' sums run side by side (no chain of dependent adds).
    # Only the nonzero inputs: a free clutch's, a disengaged mesh's are 0 (x + 0·b = x). Indexed in
    # place: a view per call costs its reference counting.
    nz = z.shape[0]
    m = 0
    for j in range(u.shape[0]):
        if u[j] != 0.0:
            ju[m] = j
            m += 1
    for i in range(nz):
        y[i] = 0.0
    for jj in range(m):
        j = ju[jj]
        uj = u[j]
        for i in range(nz):
            y[i] += BdT[slot, lev, j, i] * uj
    for j in range(nz):
        zj = z[j]
        for i in range(nz):
            y[i] += AdT[slot, lev, j, i] * zj


@_inline
def _lam(Lx, Lu, slot, c, z, u):
    acc = 0.0
    for j in range(u.shape[0]):
        acc += Lu[slot, c, j] * u[j]
    for j in range(z.shape[0]):
        acc += Lx[slot, c, j] * z[j]
    return acc


@_inline
def _stays(y, u, slot, dz_reg, dz_a, dz_alpha, cl_mode, cl_a, cl_peak, tmax, Lx, Lu, n):
    # whether the state y lies in the modes of the step's start
    for d in range(dz_reg.shape[0]):
        if contact_region(_sdot(dz_a[0], dz_a[1], d, y, 0), dz_alpha[d]) != dz_reg[d]:
            return False
    for c in range(cl_mode.shape[0]):
        mo = cl_mode[c]
        if mo == 1 or mo == -1:
            if mo * _sdot(cl_a[0], cl_a[1], c, y, n) <= 0.0:
                return False
        elif mo == 0:
            if abs(_lam(Lx, Lu, slot, c, y, u)) > cl_peak[c] * tmax[c]:
                return False
    return True


@njit
def _log(ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, frac, e, old, new):
    i = ev_n[0]
    if i < ev_k.shape[0]:
        ev_k[i], ev_f[i], ev_e[i], ev_old[i], ev_new[i] = k, frac, e, old, new
    ev_n[0] = i + 1


@njit
def _resolve(z, u, slot_of, Lx, Lu, dz_reg, cl_mode, cand, tmax, cl_peak, m_in, q, dz_alpha, cl_a,
             tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, frac, ms_on, ms_off):
    """One consistent stuck set at state z: the candidates (cand) and today's stuck clutches, solved together.

    Returns the slot of the resolved modes, or _NEED with the missing key in need[0].
    """
    C = cl_mode.shape[0]
    D = dz_reg.shape[0]
    trial = cl_mode.copy()   # only at events
    for c in range(C):
        if cand[c]:
            trial[c] = 0
    for _ in range(C + 1):
        key = _key(dz_reg, trial, ms_on)
        slot = slot_of[key]
        if slot < 0:
            need[0] = key
            return _NEED
        _inputs(u, m_in, q, dz_reg, dz_alpha, trial, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off)
        worst, ratio, lw = -1, 0.0, 0.0
        for c in range(C):
            if trial[c] == 0:
                lim = cl_peak[c] * tmax[c]
                lam = _lam(Lx, Lu, slot, c, z, u)
                if abs(lam) > lim:
                    r = abs(lam) / lim if lim > 0.0 else np.inf
                    if worst < 0 or r > ratio:
                        worst, ratio, lw = c, r, lam
        if worst < 0:
            break
        trial[worst] = -1 if lw > 0.0 else 1   # slides the way its holding torque pushes: f = −s·T
    for c in range(C):
        if trial[c] != cl_mode[c]:
            _log(ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, frac, D + c, cl_mode[c], trial[c])
            cl_mode[c] = trial[c]
    _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off)
    return slot_of[_key(dz_reg, cl_mode, ms_on)]


@njit
def _project(z, Pj, slot, n, Mdiag):
    # speeds onto the stuck constraints, momentum conserved; returns the kinetic energy it takes (J)
    v = z[n:2 * n].copy()
    e0 = 0.0
    for i in range(n):
        e0 += 0.5 * Mdiag[i] * v[i] * v[i]
    e1 = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += Pj[slot, i, j] * v[j]
        z[n + i] = acc
        e1 += 0.5 * Mdiag[i] * acc * acc
    return e0 - e1


@_inline
def _deliver(cmd, thr, table, has_map, M_lo, M_hi, speed):
    # the requested torque (N·m) for a command (torque, or throttle when thr) at flywheel speed (rad/s)
    if has_map:
        drag, full = engine_map_limits(table, speed)
        if thr:
            uu = min(max(cmd, 0.0), 1.0)
            return drag + uu * (full - drag)
        return min(max(cmd, drag), full)
    if thr:
        return M_lo + min(max(cmd, 0.0), 1.0) * (M_hi - M_lo)
    return cmd


@njit
def _lock(z, Pj, slot, n, Mdiag, was, cl_mode, heat):
    # a clutch that has just stuck: the speeds projected onto the stuck set (momentum conserved), the
    # kinetic energy this takes booked as its heat; none newly stuck, nothing touched (no rounding)
    for c in range(cl_mode.shape[0]):
        if cl_mode[c] == 0 and was[c] != 0:
            heat[c] += _project(z, Pj, slot, n, Mdiag)
            return


@njit
def _run(AdT, BdT, Lx, Lu, Pj, arow, brow, slot_of, rc, n, lag, engine, wheel, Mdiag,
         dz_a, dz_alpha, dz_reg, cl_a, cl_cap, cl_peak, tw, tf, tl, cl_mode,
         table, has_map, M_lo, M_hi, cmd, thr, clin, delay, buf_cmd, buf_thr, head,
         z, spr, k0, k1, out_z, out_me, out_a, out_mode, out_tq, out_ev,
         heat, work, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, need, complete,
         ms_on, ms_off, wt_w, wt_c, wt_thr, wt_on, hit, Wq, Tw, diss):
    """Advance steps k0 .. k1-1 (of this call's arrays); records at every spr-th step from the call's start.

    rc: the resistance's coefficients, one row (8,) for the run or one per step (a road grade input).
    Returns the step reached: k1 when done, or the step to restart from after
    the matrices of need[0] are added (the state is that step's start), or,
    with hit[0] = w + 1, the step after the one at whose end watch w held
    (|wt_w[w]·z + wt_c[w]| < wt_thr[w], for the caller to act on: a gear
    stage's release or engagement). With Wq (slots, levels, nz+nu, nz+nu) the
    dissipation of the dampers, ∫ q'ᵀ C q' dt, is added to diss[0], exactly
    for held inputs (a quadratic form in the sub-step's start and inputs).
    """
    nz = z.shape[0]
    D = dz_reg.shape[0]
    C = cl_mode.shape[0]
    nu = 2 + D + C + ms_on.shape[0]
    W = wt_on.shape[0]
    dis_on = Wq.shape[2] == nz + nu
    diss_save = 0.0
    xa = np.empty(nz + nu)
    xb = np.empty(nz + nu)
    ju = np.empty(nu, np.int64)
    L = AdT.shape[1] - 1
    N = 1 << L
    u = np.empty(nu)
    y = np.empty(nz)
    tmax = np.empty(C)
    cand = np.zeros(C, np.bool_)
    z_save = np.empty(nz)
    heat_save = np.empty(C)
    work_save = np.empty(2)
    dz_save = np.empty(D, np.int64)
    cl_save = np.empty(C, np.int64)
    was = np.empty(C, np.int64)
    for k in range(k0, k1):
        # the start of the step, kept so that a missing mode combination restarts it exactly
        # (never needed when every combination's matrices are there)
        ev_save = ev_n[0]
        if not complete:
            z_save[:] = z
            dz_save[:] = dz_reg
            cl_save[:] = cl_mode
            heat_save[:] = heat
            work_save[:] = work
            diss_save = diss[0]
        r = k // spr
        s = k - r * spr
        if delay > 0:
            c_out, t_out = buf_cmd[head[0]], buf_thr[head[0]]
        else:
            c_out, t_out = cmd[k], thr[k]
        m_in = _deliver(c_out, t_out > 0.5, table, has_map, M_lo, M_hi, z[n + engine])
        q = q11(z, rc[k if rc.shape[0] > 1 else 0])   # rc: one row, or one per step (a road grade given)
        # commanded modes: an input at or below zero frees a clutch, above zero engages a free one
        any_cand = False
        for c in range(C):
            uc = clin[c, k]
            tmax[c] = uc * cl_cap[c] if uc > 0.0 else 0.0
            cand[c] = False
            if tmax[c] <= 0.0:
                if cl_mode[c] != FREE:
                    _log(ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, 0, D + c, cl_mode[c], FREE)
                    cl_mode[c] = FREE
            elif cl_mode[c] == FREE:
                w = _sdot(cl_a[0], cl_a[1], c, z, n)
                new = 1 if w > 0.0 else (-1 if w < 0.0 else FREE)
                if new == FREE:
                    cand[c] = True
                    any_cand = True
                else:
                    _log(ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, 0, D + c, FREE, new)
                    cl_mode[c] = new
        slot = slot_of[_key(dz_reg, cl_mode, ms_on)]
        if slot < 0 and not any_cand:
            need[0] = _key(dz_reg, cl_mode, ms_on)
            z[:] = z_save
            dz_reg[:] = dz_save
            cl_mode[:] = cl_save
            ev_n[0] = ev_save
            return k
        _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off)
        # a stuck clutch whose limit fell below its holding torque breaks away at the step's start
        if not any_cand and slot >= 0:
            for c in range(C):
                if cl_mode[c] == 0 and abs(_lam(Lx, Lu, slot, c, z, u)) > cl_peak[c] * tmax[c]:
                    any_cand = True
        if any_cand:
            was[:] = cl_mode
            slot = _resolve(z, u, slot_of, Lx, Lu, dz_reg, cl_mode, cand, tmax, cl_peak, m_in, q, dz_alpha,
                            cl_a, tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, 0,
                            ms_on, ms_off)
            if slot < 0:
                z[:] = z_save
                dz_reg[:] = dz_save
                cl_mode[:] = cl_save
                ev_n[0] = ev_save
                return k
            _lock(z, Pj, slot, n, Mdiag, was, cl_mode, heat)
            _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off)
        if s == 0:
            for i in range(nz):
                out_z[r, i] = z[i]
            out_a[r] = _dot(arow[slot], z, nz) + _dot(brow[slot], u, nu)
            out_me[r] = z[2 * n] if lag else m_in
            for c in range(C):
                out_mode[r, c] = cl_mode[c]
                out_tq[r, c] = _lam(Lx, Lu, slot, c, z, u) if cl_mode[c] == 0 else u[2 + D + c]
        events_before = ev_n[0]
        units = 0
        lev = 0
        restart = False
        while units < N:
            lev = 0
            while units % (N >> lev) != 0:
                lev += 1
            while True:
                _mv(AdT, BdT, slot, lev, z, u, y, ju)
                ok = _stays(y, u, slot, dz_reg, dz_a, dz_alpha, cl_mode, cl_a, cl_peak, tmax, Lx, Lu, n)
                if ok or lev == L:
                    break
                lev += 1
            # energy over the sub-step, exact for inputs held over it
            if dis_on:
                # the form on [w, q', (M_e), u], w the position-dependent forces (−K·q and the springs'
                # offsets): their large terms (absolute angles, a mesh's offset) cancel here, linearly,
                # not inside a quadratic form
                for i in range(nz):
                    xa[i] = z[i]
                for j in range(nu):
                    xa[nz + j] = u[j]
                for i in range(n):
                    acc = 0.0
                    for j in range(nz + nu):
                        acc += Tw[slot, i, j] * xa[j]
                    xb[i] = acc
                for i in range(n, nz + nu):
                    xb[i] = xa[i]
                acc = 0.0
                for i in range(nz + nu):
                    row = 0.0
                    for j in range(nz + nu):
                        row += Wq[slot, lev, i, j] * xb[j]
                    acc += xb[i] * row
                diss[0] += acc
            work[0] += (z[2 * n] if lag else m_in) * (y[engine] - z[engine])
            work[1] += q * (y[wheel] - z[wheel])
            for c in range(C):
                mo = cl_mode[c]
                if mo == 1 or mo == -1:
                    heat[c] -= u[2 + D + c] * (_sdot(cl_a[0], cl_a[1], c, y, 0) - _sdot(cl_a[0], cl_a[1], c, z, 0))
            for i in range(nz):
                z[i] = y[i]
            units += N >> lev
            if ok:
                continue
            # located to within h/2^L: the elements that left their mode take their new one
            frac = units
            for d in range(D):
                reg = contact_region(_sdot(dz_a[0], dz_a[1], d, z, 0), dz_alpha[d])
                if reg != dz_reg[d]:
                    _log(ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, frac, d, dz_reg[d], reg)
                    dz_reg[d] = reg
            any_cand = False
            for c in range(C):
                cand[c] = False
                mo = cl_mode[c]
                if (mo == 1 or mo == -1) and mo * _sdot(cl_a[0], cl_a[1], c, z, n) <= 0.0:
                    cand[c] = True          # the slip passed zero: stick, or slide on the other side
                    any_cand = True
                elif mo == 0:
                    any_cand = True         # a stuck clutch over its limit (the resolution finds which)
            slot = slot_of[_key(dz_reg, cl_mode, ms_on)]
            if any_cand or slot < 0:
                was[:] = cl_mode
                slot = _resolve(z, u, slot_of, Lx, Lu, dz_reg, cl_mode, cand, tmax, cl_peak, m_in, q,
                                dz_alpha, cl_a, tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k,
                                frac, ms_on, ms_off)
                if slot < 0:
                    restart = True
                    break
                _lock(z, Pj, slot, n, Mdiag, was, cl_mode, heat)
            _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n, ms_on, ms_off)
        if restart:
            z[:] = z_save
            dz_reg[:] = dz_save
            cl_mode[:] = cl_save
            heat[:] = heat_save
            work[:] = work_save
            diss[0] = diss_save
            ev_n[0] = ev_save
            return k
        if delay > 0:   # the command enters the delay line once its step is done
            h = head[0]
            buf_cmd[h], buf_thr[h] = cmd[k], thr[k]
            head[0] = (h + 1) % delay
        if ev_n[0] != events_before:
            out_ev[r] += ev_n[0] - events_before
        for w in range(W):   # a watched condition at the step's end: the caller acts between steps
            if wt_on[w] != 0 and abs(_dot(wt_w[w], z, nz) + wt_c[w]) < wt_thr[w]:
                hit[0] = w + 1
                return k + 1
    return k1


@njit
def _preview(arow, brow, slot_of, rc, n, m_in, dz_reg, dz_alpha, cl_mode, tmax, cl_sp, tw, tf, tl, z, ms_on,
             ms_off):
    slot = slot_of[_key(dz_reg, cl_mode, ms_on)]
    if slot < 0:
        return np.nan
    u = np.empty(2 + dz_reg.shape[0] + cl_mode.shape[0] + ms_on.shape[0])
    _inputs(u, m_in, q11(z, rc), dz_reg, dz_alpha, cl_mode, tmax, cl_sp, tw, tf, tl, z, n, ms_on, ms_off)
    return _dot(arow[slot], z, z.shape[0]) + _dot(brow[slot], u, u.shape[0])


# -- the Python side --------------------------------------------------------------------------

def _sparse(a: np.ndarray):
    # (indices, coefficients) of each row's nonzeros, -1 padded: an element acts on a few coordinates
    width = max(1, max((int(np.count_nonzero(r)) for r in a), default=1))
    ix = np.full((a.shape[0], width), -1, np.int64)
    cf = np.zeros((a.shape[0], width))
    for e, row in enumerate(a):
        nz = np.flatnonzero(row)
        ix[e, :len(nz)], cf[e, :len(nz)] = nz, row[nz]
    return ix, cf


@dataclass
class HybridBlock:
    """A stretch of records, each at a record's start.

    states (R, nz), torque_applied (R,) N·m, acceleration (R,) m/s², events
    (R,) mode changes in each record period; clutch_modes (R, C) (±1, 0
    stuck, 2 free) and clutch_torque (R, C) N·m (the torque each clutch
    transmits to its driven side: the friction while sliding, the holding
    torque while stuck), the model's clutches first, then the gearbox's
    synchronisers.

    The model's clutches' engagement u after their actuator lag, (R, C_model),
    is ``clutch_input``. With a gearbox (else None): ``gear`` (R,) the gear
    engaged (0 in neutral or while changing), ``gear_requested`` (R,), and per
    stage (R, S) in :attr:`HybridEngine.stages` order: ``stage_engaged`` (1/0),
    ``stage_ratio`` (the ratio engaged or being synchronised to; nan while
    free), ``stage_slip`` (rad/s at the stage's input across that ratio, 0
    while free), ``stage_torque`` (N·m at the stage's input through its mesh,
    0 while disengaged), ``stage_mesh`` (the engaged mesh's index in
    :attr:`HybridEngine.meshes`, −1 none) and ``stage_offset`` (its engagement
    deflection δ0, m).
    """

    states: np.ndarray
    torque_applied: np.ndarray
    acceleration: np.ndarray
    events: np.ndarray
    clutch_modes: np.ndarray
    clutch_torque: np.ndarray
    clutch_input: np.ndarray | None = None
    gear: np.ndarray | None = None
    gear_requested: np.ndarray | None = None
    stage_engaged: np.ndarray | None = None
    stage_ratio: np.ndarray | None = None
    stage_target: np.ndarray | None = None   #: the mesh engaged or being synchronised to, (R, S), −1 none
    _outputs: object = field(default=None, repr=False)   # the engine's stage outputs, computed when asked

    @property
    def stage_slip(self) -> np.ndarray | None:
        return None if self._outputs is None else self._stage()[0]

    @property
    def stage_torque(self) -> np.ndarray | None:
        return None if self._outputs is None else self._stage()[1]

    def _stage(self):
        # a node's tick reads the slip at most: neither is computed unless asked, then once
        if not isinstance(self._outputs, tuple):
            self._outputs = self._outputs(self.states, self.stage_target, self.stage_mesh, self.stage_offset)
        return self._outputs
    stage_mesh: np.ndarray | None = None
    stage_offset: np.ndarray | None = None


@dataclass(frozen=True)
class ModeEvent:
    """A located mode change: at ``time`` s, element ``element`` went from mode ``old`` to ``new``.

    Gearbox entries: element ``gear_requested`` (old and new requested gear),
    ``gear`` (the gear engaged, 0 while changing) and a stage's name
    (``splitter``, ``main``, ``range``: 1 engaged, 0 disengaged).
    """

    time: float
    element: str
    old: int
    new: int


@dataclass(frozen=True)
class Mesh:
    """One candidate gear mesh of a gearbox stage: ``ratio`` on the deflection a·q (m), k (N/m), b (N·s/m)."""

    name: str
    stage: int
    ratio: float
    a: np.ndarray
    k: float
    b: float
    r_pinion: float
    #: +1 or −1: the pinion's sense of rotation when the truck drives forward (drive torque positive)
    sense: float = 1.0


@dataclass(frozen=True)
class Prebuild:
    """What :meth:`HybridEngine.prebuild` did: combinations reachable, discretised now, held; the cache."""

    reachable: int
    built: int
    held: int
    slots: int
    seconds: float
    cache_bytes: int

    def __str__(self) -> str:
        text = (f'{self.held} of the {self.reachable} reachable mode combinations held ({self.built} '
                f'discretised in {self.seconds:.1f} s; cache {self.slots} slots, {self.cache_bytes / 1e6:.0f} MB)')
        if self.held < self.reachable:
            text += f'; {self.reachable - self.held} left to their first use, in a step'
        return text


#: A gearbox stage's phases: engaged, waiting to release under load, waiting for the stages downstream
#: of it, synchronising, free (neutral).
ENGAGED, RELEASE, WAIT, SYNC, FREE_STAGE = 'engaged', 'release', 'wait', 'sync', 'free'


class HybridEngine:
    """The drivetrain ``model`` with its switching elements, stepped at ``step`` (s).

    Parameters
    ----------
    model : DrivetrainModel
        Any variant; its dead zones, friction clutches, gearbox and engine dynamics are read from it.
    step : float
        The fixed step h, s (``engine_delay`` a whole number of it).
    levels : int
        Mode changes located to within step/2**levels.
    cache_slots : int
        Most mode combinations whose matrices are kept; with no more
        combinations than this, all are computed at construction.
    dissipation : bool
        Also book the dampers' dissipation ∫ q'ᵀ C q' dt (:attr:`damping_dissipation`),
        exactly per held sub-step (costs about as much as the step itself).

    Attributes
    ----------
    nz : int
        Size of z: 2n, plus one with ``engine_lag`` (z[2n] = delivered M_e, N·m).
    inputs : tuple of str
        The run inputs the model reads: its clutches' u(t), in clutch order,
        then ``gear`` (the requested gear) with a gearbox.
    input_defaults : tuple of float
        Each input's value when none is given (1: a clutch engaged; the start gear).
    elements : tuple of str
        Dead zones, clutches (the synchronisers last), then gear meshes: the
        order of :attr:`events`' element indices and of the mode key's bits.
    stages : tuple of str
        The gearbox's stages (empty without one).
    """

    def __init__(self, model: DrivetrainModel, step: float, levels: int = LEVELS, cache_slots: int = 64,
                 dissipation: bool = False):
        self.model, self.h = model, float(step)
        s = model.system
        n = model.n
        self.n, self.n2 = n, 2 * n
        eng = model.engine_dynamics
        self.delay_steps = whole_multiple('engine_delay', eng.delay, self.h, f'{self.h * 1e3:g} ms steps')
        self.lag = eng.lag > 0
        self.nz = 2 * n + (1 if self.lag else 0)
        self.gearbox = gb = getattr(s, 'gearbox', None)
        self.dead_zones = list(s.dead_zones)
        self.Cm = len(s.clutches)
        meshes, syncs = self._gear_elements(model, gb)
        self.clutches = list(s.clutches) + syncs
        self.meshes = meshes
        D, C, Mn = len(self.dead_zones), len(self.clutches), len(meshes)
        if D + C + Mn > MAX_ELEMENTS:
            raise HybridError(f'{D + C + Mn} switching elements; the hybrid engine takes at most {MAX_ELEMENTS}')
        if not np.all(np.isfinite(model.A)):
            raise ParameterError('the parameters give a model with non-finite coefficients')
        self.D, self.C, self.Mn, self.nu = D, C, Mn, 2 + D + C + Mn
        self.levels = int(levels)
        self.elements = (tuple(el.name for el, _ in self.dead_zones) + tuple(el.name for el, _ in self.clutches)
                         + tuple(m.name for m in meshes))
        model_inputs = tuple(el.input_name for el, _ in s.clutches)
        self.stages = tuple(st.name for st in gb.stages) if gb is not None else ()
        self.inputs = model_inputs + (('gear',) if gb is not None else ())
        # a clutch engaged (1), a brake released (its element's input_default, 0)
        self.input_defaults = (tuple(float(getattr(el, 'input_default', 1.0)) for el, _ in s.clutches)
                               + ((float(gb.gear),) if gb is not None else ()))
        self.cl_lag = np.array([float(getattr(el, 'lag', 0.0)) for el, _ in s.clutches])
        M = np.real(model.M).astype(float)
        self.Mdiag = np.ascontiguousarray(np.diagonal(M))
        self.Minv = 1.0 / self.Mdiag
        self.K, self.Cd = np.real(model.K).astype(float), np.real(model.C).astype(float)
        self.ms_a = np.array([m.a for m in meshes]).reshape(Mn, n)
        self._ms_sense, self._ms_rp = np.array([m.sense for m in meshes]), np.array([m.r_pinion for m in meshes])
        self._ms_k, self._ms_b = np.array([m.k for m in meshes]), np.array([m.b for m in meshes])
        self.ms_on0 = np.zeros(Mn, np.int64)
        if gb is not None:   # the base matrices without any mesh; each mode adds the meshes it engages
            for si in range(len(gb.stages)):
                m = self._mesh_of(si, gb.ratio(si, gb.gear))
                if m >= 0:
                    self.ms_on0[m] = 1
                    a = meshes[m].a
                    self.K = self.K - meshes[m].k * np.outer(a, a)
                    self.Cd = self.Cd - meshes[m].b * np.outer(a, a)
        self.F = np.real(model.F).astype(float)
        self.dz_a = np.ascontiguousarray(np.array([a for _, a in self.dead_zones]).reshape(D, n))
        self.dz_alpha = np.array([el.alpha for el, _ in self.dead_zones], float)
        self.dz_k = np.array([float(np.real(el.stiffness)) for el, _ in self.dead_zones])
        self.dz_b = np.array([float(np.real(el.damping)) for el, _ in self.dead_zones])
        self.cl_a = np.ascontiguousarray(np.array([a for _, a in self.clutches]).reshape(C, n))
        self.cl_cap = np.array([float(np.real(el.capacity)) for el, _ in self.clutches])
        self.cl_peak = np.array([float(np.real(el.peak)) for el, _ in self.clutches])
        self.dz_sp, self.cl_sp = _sparse(self.dz_a), _sparse(self.cl_a)
        T = max([len(el.slip_speeds) for el, _ in self.clutches], default=1)
        self.tw, self.tf = np.zeros((C, T)), np.zeros((C, T))
        self.tl = np.ones(C, np.int64)
        for c, (el, _) in enumerate(self.clutches):
            m = len(el.slip_speeds)
            self.tw[c, :m], self.tf[c, :m], self.tl[c] = el.slip_speeds, el.mu_scale, m
        self.lag_tau = eng.lag
        self.table = eng.map_table() if eng.has_map else np.zeros((3, 1))
        self.has_map = eng.has_map
        self.rc = np.ascontiguousarray(np.real(model.rc), dtype=float)
        self._rc1 = np.ascontiguousarray(self.rc[None])   # the run's one row (no grade input)
        self.rc_now = self.rc   #: the resistance row of the last step run (a road grade input changes it)
        P = model.params
        self.grade0 = float(np.real(P.alpha))   #: the road grade without a ``grade`` input, rad
        self._mgf, self._mg = float(np.real(P.m * P.g * P.f)), float(np.real(P.m * P.g))
        self.M_lo, self.M_hi = float(model.params.M_emin), float(model.params.M_emax)
        self.r_d = float(model.params.r_d)
        # the mode table: key -> slot; the slots' matrices
        E = D + C + Mn
        self.n_keys = 1 << E
        self.slots = max(min(self.C + 2, self.n_keys), min(int(cache_slots), self.n_keys))
        L1 = self.levels + 1
        self.slot_of = np.full(self.n_keys, -1, np.int64)
        # each level's hold transposed (column-wise products in the kernel)
        self.AdT = np.zeros((self.slots, L1, self.nz, self.nz))
        self.BdT = np.zeros((self.slots, L1, self.nu, self.nz))
        self.Lx = np.zeros((self.slots, C, self.nz))
        self.Lu = np.zeros((self.slots, C, self.nu))
        self.Pj = np.zeros((self.slots, n, n))
        self.arow = np.zeros((self.slots, self.nz))
        self.brow = np.zeros((self.slots, self.nu))
        self.dissipation = bool(dissipation)
        na = self.nz + self.nu
        self.Wq = np.zeros((self.slots, L1, na, na) if self.dissipation else (1, 1, 1, 1))
        self.Tw = np.zeros((self.slots, n, na) if self.dissipation else (1, 1, 1))
        self._lru: OrderedDict[int, int] = OrderedDict()
        self.exponentials = 0   #: mode combinations discretised so far (a loop's warm-up takes them all)
        if self.n_keys <= self.slots:
            for key in range(self.n_keys):
                self._add(key)
        else:
            self._add(0)
        S = len(self.stages)
        self.wt_w, self.wt_c = np.zeros((S, self.nz)), np.zeros(S)
        self.wt_thr, self.wt_on = np.zeros(S), np.zeros(S, np.int64)
        self.z = None

    # -- the gearbox's elements -----------------------------------------------------------------
    @staticmethod
    def _gear_elements(model, gb):
        # each stage: one mesh and one synchroniser per distinct ratio of its table, in the same order
        if gb is None:
            return [], []
        from .model.elements import FrictionClutch
        ix = {j: k for k, j in enumerate(model.joints)}
        J = np.real(np.diagonal(model.M))
        rigid = np.real(model.rigid_mode)
        meshes, syncs = [], []
        for si, st in enumerate(gb.stages):
            ip, idr = ix[st.pinion], ix[st.driven]
            for r in st.choices:
                rp = st.r_driven / r
                a = np.zeros(model.n)
                a[ip], a[idr] = rp, st.r_driven
                # damping from zeta_mesh on the pair's equivalent mass, as the series layout's mesh
                m_eq = 1.0 / (rp ** 2 / J[ip] + st.r_driven ** 2 / J[idr])
                b = 2.0 * st.zeta * np.sqrt(st.k * m_eq)
                meshes.append(Mesh(f'mesh_{st.name}_{r:g}', si, float(r), a, float(st.k), float(b), float(rp),
                                   1.0 if rigid[ip] > 0 else -1.0))
                el = FrictionClutch(f'sync_{st.name}_{r:g}', ((st.pinion, 1.0), (st.driven, float(r))),
                                    float(gb.sync_torque), 1.0)
                sa = np.zeros(model.n)
                sa[ip], sa[idr] = 1.0, float(r)   # slip at the stage's input across ratio r, rad/s
                syncs.append((el, sa))
        return meshes, syncs

    def _mesh_of(self, si: int, ratio) -> int:
        # index of stage si's mesh of ratio ``ratio`` (-1 for None: the stage free)
        if ratio is None:
            return -1
        for m, mesh in enumerate(self.meshes):
            if mesh.stage == si and mesh.ratio == float(ratio):
                return m
        raise HybridError(f'no mesh of ratio {ratio:g} in stage {self.stages[si]}')  # pragma: no cover

    # -- one mode combination ---------------------------------------------------------------
    def mode_matrices(self, key: int):
        """(A, B, Lx, Lu, Pj) of the mode combination ``key``.

        Bit d: dead zone d open; bit D+c: clutch c stuck; bit D+C+m: gear mesh m engaged.
        x' = A z + B u; the stuck clutches' holding torques λ = Lx z + Lu u
        (rows of clutches not stuck are zero); Pj projects speeds onto the
        stuck constraints conserving momentum.
        """
        return self._mode(key)[:5]

    def _mode(self, key: int):
        n, n2, nz, nu, D, C = self.n, self.n2, self.nz, self.nu, self.D, self.C
        K, Cd = self.K.copy(), self.Cd.copy()
        Fg = np.zeros((n, nu))
        Fg[:, 1] = self.F[:, 1]
        if not self.lag:
            Fg[:, 0] = self.F[:, 0]
        for d in range(D):
            a = self.dz_a[d]
            if key >> d & 1:   # open: the closed spring-damper taken back out
                K -= self.dz_k[d] * np.outer(a, a)
                Cd -= self.dz_b[d] * np.outer(a, a)
            Fg[:, 2 + d] = self.dz_k[d] * a
        for c in range(C):
            Fg[:, 2 + D + c] = self.cl_a[c]
        for m, mesh in enumerate(self.meshes):
            if key >> (D + C + m) & 1:   # engaged: k on the deflection from its engagement offset δ0
                K = K + mesh.k * np.outer(mesh.a, mesh.a)
                Cd = Cd + mesh.b * np.outer(mesh.a, mesh.a)
                Fg[:, 2 + D + C + m] = mesh.k * mesh.a
        Fz = np.zeros((n, nz))
        Fz[:, :n], Fz[:, n:n2] = -K, -Cd
        if self.lag:
            Fz[:, n2] = self.F[:, 0]
        stuck = [c for c in range(C) if key >> (D + c) & 1]
        Minv = np.diag(self.Minv)
        Lx, Lu = np.zeros((C, nz)), np.zeros((C, nu))
        Pj = np.eye(n)
        if stuck:
            G = self.cl_a[stuck]
            GMi = G @ Minv
            W = np.linalg.inv(GMi @ G.T)
            P = Minv - GMi.T @ W @ GMi
            Lx[stuck] = -W @ GMi @ Fz
            Lu[stuck] = -W @ GMi @ Fg
            Pj = np.eye(n) - Minv @ G.T @ W @ G
        else:
            P = Minv
        A = np.zeros((nz, nz))
        B = np.zeros((nz, nu))
        A[:n, n:n2] = np.eye(n)
        A[n:n2] = P @ Fz if stuck else self.Minv[:, None] * Fz
        B[n:n2] = P @ Fg if stuck else self.Minv[:, None] * Fg
        if self.lag:
            A[n2, n2] = -1.0 / self.lag_tau
            B[n2, 0] = 1.0 / self.lag_tau
        return A, B, Lx, Lu, Pj, Cd, K, (P if stuck else np.diag(self.Minv)), Fg

    def _add(self, key: int) -> None:
        if key in self._lru:
            self._lru.move_to_end(key)
            return
        if len(self._lru) < self.slots:
            slot = len(self._lru)
        else:   # least recently used out
            old, slot = self._lru.popitem(last=False)
            self.slot_of[old] = -1
        A, B, Lx, Lu, Pj, Cd, K, P, Fg = self._mode(key)
        for lev in range(self.levels + 1):
            Ad, Bd = zoh(A, B, self.h / 2 ** lev)
            self.AdT[slot, lev], self.BdT[slot, lev] = Ad.T, Bd.T
        if self.dissipation:
            self.Wq[slot], self.Tw[slot] = self._dissipation_forms(A, B, Cd, K, P, Fg)
        self.Lx[slot], self.Lu[slot], self.Pj[slot] = Lx, Lu, Pj
        w = self.n + self.model.wheel
        self.arow[slot], self.brow[slot] = self.r_d * A[w], self.r_d * B[w]
        self.slot_of[key] = slot
        self._lru[key] = slot
        self.exponentials += 1

    # -- every mode combination a run can meet, before the run ----------------------------------
    def reachable_keys(self) -> list[int]:
        """The mode keys a run can meet, from the elements' structure, the likeliest first.

        Each dead zone open or closed and each of the model's clutches stuck or
        not, independently. With a gearbox, each stage engaged in one of its
        ratios or in none, and at most one synchroniser stuck: the gearbox
        drives one stage's synchroniser at a time (a stage synchronises once
        every stage downstream of it is in its new ratio), and the one it
        drove last can still read stuck between two steps, after its stage
        engaged or was given another target, whatever the other stages do (the
        next step frees it). Without a gearbox: every combination.
        """
        D, C = self.D, self.C
        base = [0]
        for bit in range(D + self.Cm):
            base += [k | 1 << bit for k in base]
        if self.gearbox is None:
            return base
        patterns = [0]
        for si in range(len(self.stages)):
            bits = [0] + [1 << (D + C + m) for m, ms in enumerate(self.meshes) if ms.stage == si]
            patterns = [p | b for p in patterns for b in bits]
        # the synchronisers are the clutches after the model's, one per mesh in mesh order
        syncs = [0] + [1 << (D + self.Cm + m) for m in range(self.Mn)]
        return [s | p | b for s in syncs for p in patterns for b in base]

    def slot_bytes(self) -> int:
        """Bytes of one slot of the mode cache (every level's hold and the mode's outputs)."""
        return sum(a[0].nbytes for a in self._slot_arrays().values()) if self.slots else 0

    def _slot_arrays(self) -> dict:
        names = ('AdT', 'BdT', 'Lx', 'Lu', 'Pj', 'arow', 'brow') + (('Wq', 'Tw') if self.dissipation else ())
        return {name: getattr(self, name) for name in names}

    def grow_cache(self, slots: int) -> None:
        """Hold up to ``slots`` mode combinations (never fewer than now); those held keep their slots.

        Nothing is discretised here; a step restarts on a missing combination
        unless every one is held (``run`` asks which).
        """
        slots = min(int(slots), self.n_keys)
        if slots <= self.slots:
            return
        for name, a in self._slot_arrays().items():
            new = np.zeros((slots,) + a.shape[1:], a.dtype)
            new[:self.slots] = a
            setattr(self, name, new)
        self.slots = slots

    def prebuild(self, grow: bool = False, max_bytes: float = 512e6) -> 'Prebuild':
        """Discretise every mode combination a run can meet (:meth:`reachable_keys`) now, not in a step.

        ``grow``: first enlarge the cache to hold them all, up to ``max_bytes``
        of it (a real-time loop's own process); otherwise, or beyond that, the
        likeliest that fit (the rest are discretised on first use, as before).
        On one BLAS thread: a threaded BLAS spends more waking its threads than
        on these matrices (40 ms a combination on a busy 2-core machine, 2.3 ms
        on one thread; the same numbers to the bit). Returns what it did.
        """
        from .sensitivity import single_threaded_blas
        t0 = time.monotonic()
        keys = self.reachable_keys()
        if grow:
            fit = int(max_bytes // max(self.slot_bytes(), 1))
            self.grow_cache(min(len(keys), max(fit, self.slots)))
        before = self.exponentials
        held = [k for k in keys if self.slot_of[k] >= 0]
        for k in held:   # the ones held already are used last: a full cache lets others go first
            self._lru.move_to_end(k)
        todo = [k for k in keys if self.slot_of[k] < 0][:max(self.slots - len(held), 0)]
        with single_threaded_blas():
            for key in todo:
                self._add(key)
        held = sum(1 for k in keys if self.slot_of[k] >= 0)
        return Prebuild(len(keys), self.exponentials - before, held, self.slots, time.monotonic() - t0,
                        self.slots * self.slot_bytes())

    def _dissipation_forms(self, A, B, Cd, K, P, Fg):
        # The dampers' ∫_0^τ q'ᵀ C q' dt over a sub-step with u held, as a quadratic form x_bᵀ W x_b in
        # x_b = [w, q', (M_e), u], w = −K q + the offset inputs' forces (Tw·[z, u]): in w and q' the
        # motion is closed (w' = −K q', q'' = P(w − C q' + ...)), and w is small where q is not.
        # W = F22ᵀ F12 of expm([[-A_bᵀ, Q], [0, A_b]]·τ) (Van Loan), Q the dampers on q'.
        import scipy.linalg
        nz, nu, n, n2, D, C = self.nz, self.nu, self.n, self.n2, self.D, self.C
        na = nz + nu
        off = [2 + d for d in range(D)] + [2 + D + C + m for m in range(self.Mn)]
        Tw = np.zeros((n, na))
        Tw[:, :n] = -K
        Tw[:, [nz + j for j in off]] = Fg[:, off]
        Ab = np.zeros((na, na))
        Ab[:n, n:n2] = -K
        Ab[n:n2, :n] = P
        Ab[n:nz, n:nz] = A[n:, n:]
        Ab[n:nz, nz:] = B[n:]
        Ab[n:n2, [nz + j for j in off]] = 0.0   # inside w
        Q = np.zeros((na, na))
        Q[n:n2, n:n2] = Cd
        big = np.zeros((2 * na, 2 * na))
        big[:na, :na], big[:na, na:], big[na:, na:] = -Ab.T, Q, Ab
        out = np.empty((self.levels + 1, na, na))
        for lev in range(self.levels + 1):
            e = scipy.linalg.expm(big * (self.h / 2 ** lev))
            W = e[na:, na:].T @ e[:na, na:]
            out[lev] = 0.5 * (W + W.T)
        return out, Tw

    # -- the start ----------------------------------------------------------------------------
    def initial_modes(self, z: np.ndarray, inputs0) -> None:
        """The modes at state z: each dead zone's region; a clutch free (u <= 0), sliding with its slip, or stuck.

        ``inputs0``: each clutch's u (the synchronisers' too; C values).
        """
        n = self.n
        self.dz_reg = np.array([contact_region(float(self.dz_a[d] @ z[:n]), self.dz_alpha[d])
                                for d in range(self.D)], np.int64)
        modes = []
        for c in range(self.C):
            w = float(self.cl_a[c] @ z[n:2 * n])
            modes.append(FREE if inputs0[c] <= 0 else (1 if w > 0 else (-1 if w < 0 else STUCK)))
        self.cl_mode = np.array(modes, np.int64)

    def reset(self, z0, command0: float = 0.0, inputs0=None, throttle0: bool = False) -> None:
        """Start at z0 (nz,) with the delay line full of command0 and the inputs ``inputs0`` (:attr:`inputs`).

        The gearbox starts in its start gear (the ``gear`` parameter); a
        ``gear`` input that differs is a request the first step acts on.
        """
        self.z = np.array(z0, float, copy=True)
        if self.z.shape != (self.nz,):
            raise HybridError(f'initial state of length {self.z.size}; expected {self.nz} '
                              f'(angles and speeds of {self.model.joints}' + (', then M_e)' if self.lag else ')'))
        d = max(self.delay_steps, 1)
        self.buf_cmd = np.full(d, float(command0))
        self.buf_thr = np.full(d, 1.0 if throttle0 else 0.0)
        self.head = np.zeros(1, np.int64)
        given = np.asarray(self.input_defaults if inputs0 is None else inputs0, float)
        # the clutch actuators start where their command is (closed, 1, unless told otherwise)
        self.lag_u = np.clip(given[:self.Cm], 0.0, 1.0) if self.Cm else np.zeros(0)
        self.initial_modes(self.z, np.concatenate([given[:self.Cm], np.zeros(self.C - self.Cm)]))
        self.heat = np.zeros(self.C)
        self.work = np.zeros(2)
        self.diss = np.zeros(1)
        self.release_energy = 0.0
        self.rc_now = self.rc
        self.k = 0
        self._events: list[ModeEvent] = []
        self.log: list[str] = []   #: what the gearbox said (a shift waiting under load), in order
        self.ms_on = self.ms_on0.copy()
        self.ms_off = np.zeros(self.Mn)
        self.sync_on = np.zeros(self.Mn, bool)
        gb = self.gearbox
        if gb is not None:
            self.requested = self.engaged_gear = int(gb.gear)
            self.st_mesh = [self._mesh_of(si, gb.ratio(si, gb.gear)) for si in range(len(gb.stages))]
            self.st_target = list(self.st_mesh)
            self.st_phase = [ENGAGED if m >= 0 else FREE_STAGE for m in self.st_mesh]
            self.wt_on[:] = 0

    # -- the gearbox between steps ----------------------------------------------------------------
    def _t(self, k: int) -> float:
        return (self.k + k) * self.h

    def _event(self, k, element, old, new):
        self._py_events.append(ModeEvent(self._t(k), element, int(old), int(new)))

    def _watch(self, si: int) -> None:
        # stage si's watched condition: its mesh torque below the release torque, or its slip within tolerance
        n, gb = self.n, self.gearbox
        w = self.wt_w[si]
        w[:] = 0.0
        self.wt_c[si] = 0.0
        phase = self.st_phase[si]
        if phase == RELEASE:
            ms = self.meshes[self.st_mesh[si]]
            w[:n] = ms.r_pinion * ms.k * ms.a
            w[n:2 * n] = ms.r_pinion * ms.b * ms.a
            self.wt_c[si] = -ms.r_pinion * ms.k * self.ms_off[self.st_mesh[si]]
            self.wt_thr[si] = gb.release_torque
        elif phase == SYNC:
            w[n:2 * n] = self.cl_a[self.Cm + self.st_target[si]]
            self.wt_thr[si] = gb.sync_tolerance
        self.wt_on[si] = 1 if phase in (RELEASE, SYNC) else 0

    def _watched(self, si: int) -> float:
        return float(self.wt_w[si] @ self.z + self.wt_c[si])

    def _request(self, g: int, k: int) -> None:
        gb = self.gearbox
        self._event(k, 'gear_requested', self.requested, g)
        self.requested = g
        for si in range(len(gb.stages)):
            if g == 0 and si != NEUTRAL_STAGE:   # neutral frees the main stage and stops there
                continue
            self.st_target[si] = self._mesh_of(si, gb.ratio(si, g))
        for si in range(len(gb.stages) - 1, -1, -1):   # from the output side: a stage waits for those after it
            target = self.st_target[si]
            if self.st_mesh[si] >= 0:
                if self.st_mesh[si] == target:
                    self.st_phase[si] = ENGAGED
                    self._watch(si)
                    continue
                self.st_phase[si] = RELEASE
                self._watch(si)
                torque = self._watched(si)
                if abs(torque) < gb.release_torque:
                    self._disengage(si, k)
                else:
                    self.log.append(f't = {self._t(k):.4f} s: gear {g} requested; the {gb.stages[si].name} '
                                    f'stage carries {torque:.0f} N·m (shift_release_torque {gb.release_torque:g} '
                                    'N·m): it waits to disengage until the torque through it falls below')
            else:
                self._aim(si, k)
        self._gear_state(k)

    def _disengage(self, si: int, k: int) -> None:
        m = self.st_mesh[si]
        ms = self.meshes[m]
        d = float(ms.a @ self.z[:self.n]) - self.ms_off[m]
        self.release_energy += 0.5 * ms.k * d * d   # the little spring energy the release lets go
        self.ms_on[m] = 0
        self.st_mesh[si] = -1
        self._event(k, self.stages[si], 1, 0)
        self._aim(si, k)

    def _aim(self, si: int, k: int) -> None:
        # a disengaged stage: synchronise towards its target once every stage downstream of it is in
        # its new ratio (its input side then carries only its own shafts, not what is upstream), or
        # stay free (neutral)
        target = self.st_target[si]
        ready = all(self.st_mesh[j] == self.st_target[j] for j in range(si + 1, len(self.stages)))
        for m, ms in enumerate(self.meshes):
            if ms.stage == si:
                self.sync_on[m] = m == target and ready
        self.st_phase[si] = FREE_STAGE if target < 0 else (SYNC if ready else WAIT)
        self._watch(si)
        if self.st_phase[si] == SYNC and abs(self._watched(si)) < self.gearbox.sync_tolerance:
            self._engage(si, k)

    def _engage(self, si: int, k: int) -> None:
        m = self.st_target[si]
        self.ms_on[m] = 1
        # a dog clutch engages where it stands: the deflection now is the spring's zero (no preload)
        self.ms_off[m] = float(self.meshes[m].a @ self.z[:self.n])
        self.sync_on[m] = False
        self.st_mesh[si] = m
        self.st_phase[si] = ENGAGED
        self._watch(si)
        self._event(k, self.stages[si], 0, 1)
        self._gear_state(k)
        for j in range(si - 1, -1, -1):   # the next stage upstream that waited for this one
            if self.st_phase[j] == WAIT:
                self._aim(j, k)
                break

    def _gear_state(self, k: int) -> None:
        done = self.requested > 0 and all(self.st_mesh[si] == self.st_target[si] for si in range(len(self.stages)))
        g = self.requested if done else 0
        if g != self.engaged_gear:
            self._event(k, 'gear', self.engaged_gear, g)
            self.engaged_gear = g

    def _on_watch(self, si: int, k: int) -> None:
        if self.st_phase[si] == RELEASE:
            self._disengage(si, k)
        elif self.st_phase[si] == SYNC:
            self._engage(si, k)

    def _gear_requests(self, row: np.ndarray) -> tuple[np.ndarray, list]:
        # the requested gear of each step (checked) and the steps at which it changes
        n = self.gearbox.n_gears
        lo, hi = float(row.min()), float(row.max())
        if lo == hi and lo == round(lo) and 0 <= lo <= n:   # one request held (a node's tick)
            return np.full(row.shape[0], int(lo), np.int64), []
        if lo >= 0 and hi <= n and np.array_equal(row, np.round(row)):
            req = row.astype(np.int64)
            return req, (np.flatnonzero(np.diff(req)) + 1).tolist()
        bad = ~((row == np.round(row)) & (row >= 0) & (row <= n))
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise HybridError(f'gear input {row[k]:g} at t = {self._t(k):g} s; expected a whole number 0 '
                              f'(neutral) ... {n}')
        req = row.astype(np.int64)
        return req, (np.flatnonzero(np.diff(req)) + 1).tolist()

    def _scratch(self, N: int, spr: int):
        # the kernel's work arrays that no block keeps (the event log, its counters, a zero throttle):
        # kept for the next call of the same length (a node's ticks), not made again every tick
        scr = self.__dict__.get('_scr')
        if scr is None or scr[0] != (N, spr):
            cap = 64 + 4 * N // spr
            scr = ((N, spr), cap, np.zeros(N), [np.empty(cap, np.int64) for _ in range(5)],
                   np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64))
            self._scr = scr
        return scr[1:]

    def _stage_row(self) -> tuple:
        # each stage's (engaged mesh, mesh engaged or aimed at, its ratio, the engaged mesh's offset)
        mesh, sel, ratio, off = [], [], [], []
        for si in range(len(self.stages)):
            m = self.st_mesh[si]
            t = m if m >= 0 else self.st_target[si]
            mesh.append(m)
            sel.append(t)
            ratio.append(self.meshes[t].ratio if t >= 0 else np.nan)
            off.append(self.ms_off[m] if m >= 0 else 0.0)
        return mesh, sel, ratio, off

    # -- stepping -----------------------------------------------------------------------------
    def run(self, commands, steps_per_record: int, inputs=None, throttle=None, grade=None) -> HybridBlock:
        """Advance through ``commands`` (one per step: N·m, or throttle 0..1 where ``throttle`` is true).

        ``inputs`` (len(:attr:`inputs`), steps): each clutch's (and the
        brake's) commanded u per step (default :attr:`input_defaults`: a
        clutch engaged, the brake released; through its actuator lag), then
        the requested gear (default: the start gear); a column (len, 1) holds
        its values over the steps.
        ``grade``: the road's inclination per step (or one value), rad, in place
        of the parameter ``alpha`` for these steps (held over each step, as the
        resistance is); None: ``alpha``.
        Returns the records at the start of every ``steps_per_record``-th step.
        """
        cmd = np.ascontiguousarray(commands, dtype=float)
        N = cmd.shape[0]
        rc = self._rc1 if grade is None else self.grade_rows(grade, N)
        spr = int(steps_per_record)
        if N % spr:
            raise HybridError(f'{N} steps is not a whole number of records of {spr}')
        cap, zeros, ev, ev_n, need, hit = self._scratch(N, spr)
        thr = (zeros if throttle is None
               else np.ascontiguousarray(np.broadcast_to(np.asarray(throttle, float), (N,))))
        NI = len(self.inputs)
        given = (np.broadcast_to(np.asarray(self.input_defaults, float)[:, None], (NI, N)) if inputs is None
                 else np.broadcast_to(np.asarray(inputs, float), (NI, N)))
        # one sum each: finite numbers cannot sum to NaN (an overflow to inf is checked in full)
        if not math.isfinite(float(cmd.sum()) + float(given.sum())) and not (
                np.all(np.isfinite(cmd)) and np.all(np.isfinite(given))):
            raise HybridError('a non-finite engine command or clutch input; expected finite numbers')
        clin = np.zeros((self.C, N))
        for c in range(self.Cm):
            clin[c] = self._actuate(c, given[c])
        gb = self.gearbox
        req, changes = self._gear_requests(given[self.Cm]) if gb is not None else (None, [])
        R = N // spr
        out_z = np.empty((R, self.nz))
        out_me, out_a = np.empty(R), np.empty(R)
        out_ev = np.zeros(R, np.int64)
        out_mode = np.empty((R, self.C), np.int64)
        out_tq = np.empty((R, self.C))
        spans = []   # the gearbox's records over each stretch the kernel ran: (r0, r1, gear, requested, stages)
        ev_n[0] = 0
        self._py_events = []
        ci = 0
        k = 0
        while k < N:
            if req is not None and req[k] != self.requested:
                self._request(int(req[k]), k)
            while ci < len(changes) and changes[ci] <= k:
                ci += 1
            k_stop = changes[ci] if ci < len(changes) else N
            if self.Mn:   # the synchronisers over this stretch, as the stages ask
                clin[self.Cm:, k:k_stop] = self.sync_on[:, None]
            hit[0] = 0
            k_from = k
            k = _run(self.AdT, self.BdT, self.Lx, self.Lu, self.Pj, self.arow, self.brow, self.slot_of, rc,
                     self.n, self.lag, self.model.flywheel, self.model.wheel, self.Mdiag,
                     self.dz_sp, self.dz_alpha, self.dz_reg, self.cl_sp, self.cl_cap, self.cl_peak,
                     self.tw, self.tf, self.tl, self.cl_mode, self.table, self.has_map, self.M_lo, self.M_hi,
                     cmd, thr, clin, self.delay_steps, self.buf_cmd, self.buf_thr, self.head,
                     self.z, spr, k, k_stop, out_z, out_me, out_a, out_mode, out_tq, out_ev,
                     self.heat, self.work, *ev, ev_n, need, len(self._lru) == self.n_keys,
                     self.ms_on, self.ms_off, self.wt_w, self.wt_c, self.wt_thr, self.wt_on, hit, self.Wq,
                     self.Tw, self.diss)
            if gb is not None:
                r0, r1 = -(-k_from // spr), -(-k // spr)
                if r1 > r0:
                    spans.append((r0, r1, self.engaged_gear, self.requested) + self._stage_row())
            if hit[0]:
                self._on_watch(int(hit[0]) - 1, k)
            elif k < k_stop:
                self._add(int(need[0]))
        if N:
            self.rc_now = rc[-1] if rc.shape[0] > 1 else rc[0]
        m = min(int(ev_n[0]), cap)
        if m or self._py_events:
            scale = self.h / (1 << self.levels)
            kernel_events = []
            for i in range(m):
                t = (self.k + ev[0][i]) * self.h + ev[1][i] * scale
                kernel_events.append(ModeEvent(t, self.elements[ev[2][i]], int(ev[3][i]), int(ev[4][i])))
            # the gearbox's own changes act between steps: merged in time order (sorted() is stable)
            self._events.extend(sorted(kernel_events + self._py_events, key=lambda e: e.time))
        self.k += N
        block = HybridBlock(out_z, out_me, out_a, out_ev, out_mode, out_tq,
                            np.ascontiguousarray(clin[:self.Cm, ::spr].T))
        if gb is not None:
            S = len(self.stages)
            gear, requested = np.zeros(R, np.int64), np.zeros(R, np.int64)
            mesh, target = np.full((R, S), -1, np.int64), np.full((R, S), -1, np.int64)
            ratio, offset = np.full((R, S), np.nan), np.zeros((R, S))
            for r0, r1, g, q, m_, t_, ra, of in spans:
                gear[r0:r1], requested[r0:r1] = g, q
                mesh[r0:r1], target[r0:r1], ratio[r0:r1], offset[r0:r1] = m_, t_, ra, of
            block.gear, block.gear_requested = gear, requested
            block.stage_mesh, block.stage_offset, block.stage_ratio = mesh, offset, ratio
            block.stage_engaged = (mesh >= 0).astype(np.int64)
            block.stage_target, block._outputs = target, self._stage_outputs
        return block

    def grade_rows(self, grade, steps: int) -> np.ndarray:
        """The resistance's coefficients (steps, 8) on the road grade ``grade`` (rad, one per step or one).

        Rolling resistance m·g·f·cos θ and grade force m·g·sin θ per step, as
        :meth:`~truck_drivetrain.model.elements.Resistance.from_values` has them for ``alpha``.
        """
        if steps == 0:
            return self._rc1
        th = np.broadcast_to(np.asarray(grade, float), (steps,))
        bad = ~(np.isfinite(th) & (np.abs(th) < math.pi / 4))
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise HybridError(f'grade input {th[k]!r} rad at t = {self._t(k):g} s; expected a finite road '
                              'inclination, |grade| < pi/4 rad (100 %)')
        rows = np.repeat(self._rc1, steps, axis=0)
        rows[:, 0] = self._mgf * np.cos(th)
        rows[:, 1] = self._mg * np.sin(th)
        return rows

    def _actuate(self, c: int, command: np.ndarray) -> np.ndarray:
        # the commanded engagement (clamped to 0..1) through the actuator's first-order lag, exact
        # for a command held over each step; the value at each step's start is what the step holds.
        # The lag's own sequence does not depend on how a run is cut into calls (a node's ticks give
        # an offline run's numbers); what acts is it with the end stops: fully open or closed within
        # 0.1 % of the travel
        u_cmd = np.clip(command, 0.0, 1.0)
        tau = self.cl_lag[c]
        if tau <= 0:
            self.lag_u[c] = u_cmd[-1]
            return u_cmd
        a = math.exp(-self.h / tau)
        b0 = 1.0 - a
        y = self.lag_u[c]
        if len(u_cmd) and b0 * float(u_cmd[0]) + a * y == y and u_cmd.min() == u_cmd.max():
            # a held command with the lag at rest on it (the recursion's fixed point): y every step
            u0 = float(u_cmd[0])
            return np.full(len(u_cmd), u0 if u0 in (0.0, 1.0) and abs(y - u0) < 1e-3 else y)
        out = np.empty_like(u_cmd)
        if len(u_cmd) <= 64:   # a node's tick: a loop costs less than the filter's call
            for k in range(len(u_cmd)):
                out[k] = y
                y = b0 * u_cmd[k] + a * y
        else:   # the same recursion, y_k+1 = (1 − a)·u_k + a·y_k
            from scipy.signal import lfilter
            nxt, _ = lfilter([b0], [1.0, -a], u_cmd, zi=[a * y])
            out[0] = y
            out[1:] = nxt[:-1]
            y = nxt[-1]
        self.lag_u[c] = y
        for end in (0.0, 1.0):
            out[(u_cmd == end) & (np.abs(out - end) < 1e-3)] = end
        return out

    def _stage_outputs(self, states, target, mesh, offset):
        # each stage's slip across its ratio (engaged or being synchronised to) and mesh torque, drive positive
        n = self.n
        q, v = states[:, None, :n], states[:, None, n:2 * n]
        m = np.maximum(mesh, 0)
        sense, rp = self._ms_sense, self._ms_rp
        slip = self._stage_slip(states, target)
        a = self.ms_a[m]
        torque = np.where(mesh >= 0, sense[m] * rp[m] * (self._ms_k[m] * (np.sum(q * a, axis=2) - offset)
                                                          + self._ms_b[m] * np.sum(v * a, axis=2)), 0.0)
        return slip, torque

    def _stage_slip(self, states, target):
        # each stage's slip across its ratio (engaged or being synchronised to), rad/s at its input
        t = np.maximum(target, 0)
        v = states[:, None, self.n:self.n2]
        return np.where(target >= 0, self._ms_sense[t] * np.sum(v * self.cl_a[self.Cm:][t], axis=2), 0.0)

    def delivered(self, command: float, throttle: bool = False) -> float:
        """The torque (N·m) the next step delivers to the engine joint if ``command`` is given now.

        The lag's state with ``engine_lag``; else the command leaving the delay
        line (``command`` itself without a delay), through the map at the
        current engine speed.
        """
        if self.lag:
            return float(self.z[self.n2])
        if self.delay_steps:
            c, t = self.buf_cmd[self.head[0]], self.buf_thr[self.head[0]] > 0.5
        else:
            c, t = float(command), throttle
        return float(_deliver(c, t, self.table, self.has_map, self.M_lo, self.M_hi, self.z[self.n + self.model.flywheel]))

    def preview_acceleration(self, m_in: float, inputs=None) -> float:
        """a (m/s²) at the current state in the current modes under the delivered torque ``m_in`` (N·m).

        ``inputs``: the model's clutches' u (default 1; the synchronisers as
        the gearbox has them). What a record starting now would say unless an
        input changes a mode first (the record itself,
        :attr:`HybridBlock.acceleration`, is taken after the step's commanded
        changes).
        """
        u = np.ones(self.Cm) if inputs is None else np.asarray(inputs, float)[:self.Cm]
        u = np.concatenate([u, self.sync_on.astype(float)])
        tmax = np.where(u > 0, u * self.cl_cap, 0.0)
        return float(_preview(self.arow, self.brow, self.slot_of, self.rc_now, self.n, float(m_in), self.dz_reg,
                              self.dz_alpha, self.cl_mode, tmax, self.cl_sp, self.tw, self.tf, self.tl, self.z,
                              self.ms_on, self.ms_off))

    @property
    def events(self) -> list[ModeEvent]:
        """Every located mode change since :meth:`reset`, in order (the gearbox's between steps)."""
        return list(self._events)

    # -- outputs ----------------------------------------------------------------------------------
    def slip(self, z) -> np.ndarray:
        """Each clutch's slip Δω = aᵀq' of states z (…, nz), rad/s, (…, C)."""
        z = np.asarray(z)
        return z[..., self.n:self.n2] @ self.cl_a.T

    def kinetic_energy(self, z) -> np.ndarray:
        """½ q'ᵀ M q', J."""
        v = np.asarray(z)[..., self.n:self.n2]
        return 0.5 * np.sum(self.Mdiag * v * v, axis=-1)

    def potential_energy(self, z, stage_mesh=None, stage_offset=None) -> np.ndarray:
        """½ qᵀ K q of the springs, each dead zone's play cut out, J.

        With a gearbox, the engaged meshes of each record, ``stage_mesh`` and
        ``stage_offset`` (R, S) of a :class:`HybridBlock`, add ½k(aᵀq − δ0)².
        """
        q = np.asarray(z)[..., :self.n]
        e = 0.5 * np.einsum('...i,ij,...j->...', q, self.K, q)
        for d in range(self.D):
            delta = q @ self.dz_a[d]
            k, a = self.dz_k[d], self.dz_alpha[d]
            D = np.where(delta > a, delta - a, np.where(delta < -a, delta + a, 0.0))
            e = e - 0.5 * k * (delta * delta - D * D)
        if self.Mn:
            if stage_mesh is None:
                raise HybridError('potential_energy of a gearbox model needs the records\' stage_mesh and '
                                  'stage_offset (which meshes were engaged, and where)')
            for m, ms in enumerate(self.meshes):
                on = np.asarray(stage_mesh) == m
                if np.any(on):
                    r, s = np.nonzero(on)
                    d = q[r] @ ms.a - np.asarray(stage_offset)[r, s]
                    np.add.at(e, r, 0.5 * ms.k * d * d)
        return e

    def stored_energy(self) -> float:
        """Kinetic and spring energy at the current state, the meshes as engaged now, J."""
        z = self.z[None]
        if not self.Mn:
            return float(self.kinetic_energy(z)[0] + self.potential_energy(z)[0])
        mesh = np.array([self.st_mesh])
        off = np.array([[self.ms_off[m] if m >= 0 else 0.0 for m in self.st_mesh]])
        return float(self.kinetic_energy(z)[0] + self.potential_energy(z, mesh, off)[0])

    @property
    def clutch_heat(self) -> np.ndarray:
        """Energy each clutch has dissipated since :meth:`reset`, J (>= 0); the synchronisers last."""
        return self.heat.copy()

    @property
    def engine_work(self) -> float:
        """Work of the engine torque on the engine joint since :meth:`reset`, J."""
        return float(self.work[0])

    @property
    def resistance_work(self) -> float:
        """Work of the driving resistance on the wheel since :meth:`reset`, J (<= 0 when it opposes)."""
        return float(self.work[1])

    @property
    def damping_dissipation(self) -> float:
        """Energy the dampers have dissipated since :meth:`reset`, J (needs ``dissipation=True``)."""
        if not self.dissipation:
            raise HybridError('damping_dissipation is booked only by an engine made with dissipation=True')
        return float(self.diss[0])
