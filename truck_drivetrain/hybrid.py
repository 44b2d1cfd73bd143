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

Energy is booked exactly for held inputs: over a (sub-)step the slip's
integral is the change of the slip angle, so a sliding clutch dissipates
s·T·Δδ (>= 0), the engine does M_e·Δq_engine and the resistance Q11·Δq_wheel.

Units: rad, rad/s, N·m, J, s.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .discretize import zoh
from .errors import TruckDrivetrainError
from .model import DrivetrainModel
from .model.elements import HAVE_NUMBA, contact_region, engine_map_limits, njit, q11

if HAVE_NUMBA:   # the step's helpers inlined: a call passing a dozen arrays costs more than its body
    import numba
    _inline = numba.njit(cache=True, fastmath=False, nogil=True, inline='always')
else:  # pragma: no cover
    _inline = njit
from .params import ParameterError, whole_multiple

__all__ = ['LEVELS', 'FREE', 'STUCK', 'HybridEngine', 'HybridBlock', 'HybridError', 'uses_hybrid']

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
    """Whether ``model`` has friction clutches or more than one dead zone (the hybrid engine's own)."""
    return bool(model.clutches) or len(model.dead_zones) > 1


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
def _key(dz_reg, cl_mode):
    key = 0
    D = dz_reg.shape[0]
    for d in range(D):
        if dz_reg[d] == 0:
            key |= 1 << d
    for c in range(cl_mode.shape[0]):
        if cl_mode[c] == 0:
            key |= 1 << (D + c)
    return key


@_inline
def _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n):
    # cl_a here is the (ix, cf) pair of the clutches' sparse slip combinations
    # u = [M_in, Q11, s_d·α_d ..., f_c ...]; a sliding clutch's f = −s·T_max·φ(|Δω|) at the state z
    D = dz_reg.shape[0]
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
def _mv(A, B, z, u, y):
    nz = z.shape[0]
    nu = u.shape[0]
    for i in range(nz):
        acc = 0.0
        for j in range(nu):
            acc += B[i, j] * u[j]
        for j in range(nz):
            acc += A[i, j] * z[j]
        y[i] = acc


@_inline
def _lam(Lx, Lu, c, z, u):
    acc = 0.0
    for j in range(u.shape[0]):
        acc += Lu[c, j] * u[j]
    for j in range(z.shape[0]):
        acc += Lx[c, j] * z[j]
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
            if abs(_lam(Lx[slot], Lu[slot], c, y, u)) > cl_peak[c] * tmax[c]:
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
             tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, frac):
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
        key = _key(dz_reg, trial)
        slot = slot_of[key]
        if slot < 0:
            need[0] = key
            return _NEED
        _inputs(u, m_in, q, dz_reg, dz_alpha, trial, tmax, cl_a, tw, tf, tl, z, n)
        worst, ratio, lw = -1, 0.0, 0.0
        for c in range(C):
            if trial[c] == 0:
                lim = cl_peak[c] * tmax[c]
                lam = _lam(Lx[slot], Lu[slot], c, z, u)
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
    _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n)
    return slot_of[_key(dz_reg, cl_mode)]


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
def _run(Ad, Bd, Lx, Lu, Pj, arow, brow, slot_of, rc, n, lag, engine, wheel, Mdiag,
         dz_a, dz_alpha, dz_reg, cl_a, cl_cap, cl_peak, tw, tf, tl, cl_mode,
         table, has_map, M_lo, M_hi, cmd, thr, clin, delay, buf_cmd, buf_thr, head,
         z, spr, k0, k1, out_z, out_me, out_a, out_mode, out_tq, out_ev,
         heat, work, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, need, complete):
    """Advance steps k0 .. k1-1 (of this call's arrays); records at every spr-th step from the call's start.

    Returns the step reached: k1 when done, or the step to restart from after
    the matrices of need[0] are added (the state is that step's start).
    """
    nz = z.shape[0]
    D = dz_reg.shape[0]
    C = cl_mode.shape[0]
    nu = 2 + D + C
    L = Ad.shape[1] - 1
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
        r = k // spr
        s = k - r * spr
        if delay > 0:
            c_out, t_out = buf_cmd[head[0]], buf_thr[head[0]]
        else:
            c_out, t_out = cmd[k], thr[k]
        m_in = _deliver(c_out, t_out > 0.5, table, has_map, M_lo, M_hi, z[n + engine])
        q = q11(z, rc)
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
        slot = slot_of[_key(dz_reg, cl_mode)]
        if slot < 0 and not any_cand:
            need[0] = _key(dz_reg, cl_mode)
            z[:] = z_save
            dz_reg[:] = dz_save
            cl_mode[:] = cl_save
            ev_n[0] = ev_save
            return k
        _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n)
        # a stuck clutch whose limit fell below its holding torque breaks away at the step's start
        if not any_cand and slot >= 0:
            for c in range(C):
                if cl_mode[c] == 0 and abs(_lam(Lx[slot], Lu[slot], c, z, u)) > cl_peak[c] * tmax[c]:
                    any_cand = True
        if any_cand:
            was[:] = cl_mode
            slot = _resolve(z, u, slot_of, Lx, Lu, dz_reg, cl_mode, cand, tmax, cl_peak, m_in, q, dz_alpha,
                            cl_a, tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k, 0)
            if slot < 0:
                z[:] = z_save
                dz_reg[:] = dz_save
                cl_mode[:] = cl_save
                ev_n[0] = ev_save
                return k
            _lock(z, Pj, slot, n, Mdiag, was, cl_mode, heat)
            _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n)
        if s == 0:
            for i in range(nz):
                out_z[r, i] = z[i]
            out_a[r] = _dot(arow[slot], z, nz) + _dot(brow[slot], u, nu)
            out_me[r] = z[2 * n] if lag else m_in
            for c in range(C):
                out_mode[r, c] = cl_mode[c]
                out_tq[r, c] = _lam(Lx[slot], Lu[slot], c, z, u) if cl_mode[c] == 0 else u[2 + D + c]
        events_before = ev_n[0]
        units = 0
        lev = 0
        restart = False
        while units < N:
            lev = 0
            while units % (N >> lev) != 0:
                lev += 1
            while True:
                _mv(Ad[slot, lev], Bd[slot, lev], z, u, y)
                ok = _stays(y, u, slot, dz_reg, dz_a, dz_alpha, cl_mode, cl_a, cl_peak, tmax, Lx, Lu, n)
                if ok or lev == L:
                    break
                lev += 1
            # energy over the sub-step, exact for inputs held over it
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
            slot = slot_of[_key(dz_reg, cl_mode)]
            if any_cand or slot < 0:
                was[:] = cl_mode
                slot = _resolve(z, u, slot_of, Lx, Lu, dz_reg, cl_mode, cand, tmax, cl_peak, m_in, q,
                                dz_alpha, cl_a, tw, tf, tl, n, need, ev_k, ev_f, ev_e, ev_old, ev_new, ev_n, k,
                                frac)
                if slot < 0:
                    restart = True
                    break
                _lock(z, Pj, slot, n, Mdiag, was, cl_mode, heat)
            _inputs(u, m_in, q, dz_reg, dz_alpha, cl_mode, tmax, cl_a, tw, tf, tl, z, n)
        if restart:
            z[:] = z_save
            dz_reg[:] = dz_save
            cl_mode[:] = cl_save
            heat[:] = heat_save
            work[:] = work_save
            ev_n[0] = ev_save
            return k
        if delay > 0:   # the command enters the delay line once its step is done
            h = head[0]
            buf_cmd[h], buf_thr[h] = cmd[k], thr[k]
            head[0] = (h + 1) % delay
        if ev_n[0] != events_before:
            out_ev[r] += ev_n[0] - events_before
    return k1


@njit
def _preview(arow, brow, slot_of, rc, n, m_in, dz_reg, dz_alpha, cl_mode, tmax, cl_sp, tw, tf, tl, z):
    slot = slot_of[_key(dz_reg, cl_mode)]
    if slot < 0:
        return np.nan
    u = np.empty(2 + dz_reg.shape[0] + cl_mode.shape[0])
    _inputs(u, m_in, q11(z, rc), dz_reg, dz_alpha, cl_mode, tmax, cl_sp, tw, tf, tl, z, n)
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
    torque while stuck).
    """

    states: np.ndarray
    torque_applied: np.ndarray
    acceleration: np.ndarray
    events: np.ndarray
    clutch_modes: np.ndarray
    clutch_torque: np.ndarray


@dataclass(frozen=True)
class ModeEvent:
    """A located mode change: at ``time`` s, element ``element`` went from mode ``old`` to ``new``."""

    time: float
    element: str
    old: int
    new: int


class HybridEngine:
    """The drivetrain ``model`` with its switching elements, stepped at ``step`` (s).

    Parameters
    ----------
    model : DrivetrainModel
        Any variant; its dead zones, friction clutches and engine dynamics are read from it.
    step : float
        The fixed step h, s (``engine_delay`` a whole number of it).
    levels : int
        Mode changes located to within step/2**levels.
    cache_slots : int
        Most mode combinations whose matrices are kept; with no more
        combinations than this, all are computed at construction.

    Attributes
    ----------
    nz : int
        Size of z: 2n, plus one with ``engine_lag`` (z[2n] = delivered M_e, N·m).
    inputs : tuple of str
        The run inputs the clutches read (their u(t)), in clutch order.
    elements : tuple of str
        Dead zones then clutches, the order of :attr:`events`' element indices.
    """

    def __init__(self, model: DrivetrainModel, step: float, levels: int = LEVELS, cache_slots: int = 64):
        self.model, self.h = model, float(step)
        s = model.system
        n = model.n
        self.n, self.n2 = n, 2 * n
        eng = model.engine_dynamics
        self.delay_steps = whole_multiple('engine_delay', eng.delay, self.h, f'{self.h * 1e3:g} ms steps')
        self.lag = eng.lag > 0
        self.nz = 2 * n + (1 if self.lag else 0)
        self.dead_zones, self.clutches = list(s.dead_zones), list(s.clutches)
        D, C = len(self.dead_zones), len(self.clutches)
        if D + C > MAX_ELEMENTS:
            raise HybridError(f'{D + C} switching elements; the hybrid engine takes at most {MAX_ELEMENTS}')
        if not np.all(np.isfinite(model.A)):
            raise ParameterError('the parameters give a model with non-finite coefficients')
        self.D, self.C, self.nu = D, C, 2 + D + C
        self.levels = int(levels)
        self.elements = tuple(el.name for el, _ in self.dead_zones) + tuple(el.name for el, _ in self.clutches)
        self.inputs = tuple(el.input_name for el, _ in self.clutches)
        M = np.real(model.M).astype(float)
        self.Mdiag = np.ascontiguousarray(np.diagonal(M))
        self.Minv = 1.0 / self.Mdiag
        self.K, self.Cd = np.real(model.K).astype(float), np.real(model.C).astype(float)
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
        self.M_lo, self.M_hi = float(model.params.M_emin), float(model.params.M_emax)
        self.r_d = float(model.params.r_d)
        # the mode table: key -> slot; the slots' matrices
        E = D + C
        self.n_keys = 1 << E
        self.slots = max(min(self.C + 2, self.n_keys), min(int(cache_slots), self.n_keys))
        L1 = self.levels + 1
        self.slot_of = np.full(self.n_keys, -1, np.int64)
        self.Ad = np.zeros((self.slots, L1, self.nz, self.nz))
        self.Bd = np.zeros((self.slots, L1, self.nz, self.nu))
        self.Lx = np.zeros((self.slots, C, self.nz))
        self.Lu = np.zeros((self.slots, C, self.nu))
        self.Pj = np.zeros((self.slots, n, n))
        self.arow = np.zeros((self.slots, self.nz))
        self.brow = np.zeros((self.slots, self.nu))
        self._lru: OrderedDict[int, int] = OrderedDict()
        self.exponentials = 0   #: mode combinations discretised so far (a loop's warm-up takes them all)
        if self.n_keys <= self.slots:
            for key in range(self.n_keys):
                self._add(key)
        else:
            self._add(0)
        self.z = None

    # -- one mode combination ---------------------------------------------------------------
    def mode_matrices(self, key: int):
        """(A, B, Lx, Lu, Pj) of the mode combination ``key`` (bit d: dead zone d open; bit D+c: clutch c stuck).

        x' = A z + B u; the stuck clutches' holding torques λ = Lx z + Lu u
        (rows of clutches not stuck are zero); Pj projects speeds onto the
        stuck constraints conserving momentum.
        """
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
        return A, B, Lx, Lu, Pj

    def _add(self, key: int) -> None:
        if key in self._lru:
            self._lru.move_to_end(key)
            return
        if len(self._lru) < self.slots:
            slot = len(self._lru)
        else:   # least recently used out
            old, slot = self._lru.popitem(last=False)
            self.slot_of[old] = -1
        A, B, Lx, Lu, Pj = self.mode_matrices(key)
        for lev in range(self.levels + 1):
            self.Ad[slot, lev], self.Bd[slot, lev] = zoh(A, B, self.h / 2 ** lev)
        self.Lx[slot], self.Lu[slot], self.Pj[slot] = Lx, Lu, Pj
        w = self.n + self.model.wheel
        self.arow[slot], self.brow[slot] = self.r_d * A[w], self.r_d * B[w]
        self.slot_of[key] = slot
        self._lru[key] = slot
        self.exponentials += 1

    # -- the start ----------------------------------------------------------------------------
    def initial_modes(self, z: np.ndarray, inputs0) -> None:
        """The modes at state z: each dead zone's region; a clutch free (u <= 0), sliding with its slip, or stuck."""
        n = self.n
        self.dz_reg = np.array([contact_region(float(self.dz_a[d] @ z[:n]), self.dz_alpha[d])
                                for d in range(self.D)], np.int64)
        modes = []
        for c in range(self.C):
            w = float(self.cl_a[c] @ z[n:2 * n])
            modes.append(FREE if inputs0[c] <= 0 else (1 if w > 0 else (-1 if w < 0 else STUCK)))
        self.cl_mode = np.array(modes, np.int64)

    def reset(self, z0, command0: float = 0.0, inputs0=None, throttle0: bool = False) -> None:
        """Start at z0 (nz,) with the delay line full of command0 and the clutch inputs ``inputs0`` (C,)."""
        self.z = np.array(z0, float, copy=True)
        if self.z.shape != (self.nz,):
            raise HybridError(f'initial state of length {self.z.size}; expected {self.nz} '
                              f'(angles and speeds of {self.model.joints}' + (', then M_e)' if self.lag else ')'))
        d = max(self.delay_steps, 1)
        self.buf_cmd = np.full(d, float(command0))
        self.buf_thr = np.full(d, 1.0 if throttle0 else 0.0)
        self.head = np.zeros(1, np.int64)
        inputs0 = np.ones(self.C) if inputs0 is None else np.asarray(inputs0, float)
        self.initial_modes(self.z, inputs0)
        self.heat = np.zeros(self.C)
        self.work = np.zeros(2)
        self.k = 0
        self._events: list[ModeEvent] = []

    # -- stepping -----------------------------------------------------------------------------
    def run(self, commands, steps_per_record: int, inputs=None, throttle=None) -> HybridBlock:
        """Advance through ``commands`` (one per step: N·m, or throttle 0..1 where ``throttle`` is true).

        ``inputs`` (C, steps): each clutch's u per step (default 1: engaged).
        Returns the records at the start of every ``steps_per_record``-th step.
        """
        cmd = np.ascontiguousarray(commands, dtype=float)
        N = cmd.shape[0]
        spr = int(steps_per_record)
        if N % spr:
            raise HybridError(f'{N} steps is not a whole number of records of {spr}')
        thr = (np.zeros(N) if throttle is None
               else np.ascontiguousarray(np.broadcast_to(np.asarray(throttle, float), (N,))))
        clin = (np.ones((self.C, N)) if inputs is None
                else np.ascontiguousarray(np.broadcast_to(np.asarray(inputs, float), (self.C, N))))
        if not (np.all(np.isfinite(cmd)) and np.all(np.isfinite(clin))):
            raise HybridError('a non-finite engine command or clutch input; expected finite numbers')
        R = N // spr
        out_z = np.empty((R, self.nz))
        out_me, out_a = np.empty(R), np.empty(R)
        out_ev = np.zeros(R, np.int64)
        out_mode = np.empty((R, self.C), np.int64)
        out_tq = np.empty((R, self.C))
        cap = 64 + 4 * N // spr
        ev = [np.empty(cap, np.int64) for _ in range(5)]
        ev_n = np.zeros(1, np.int64)
        need = np.zeros(1, np.int64)
        k = 0
        while k < N:
            k = _run(self.Ad, self.Bd, self.Lx, self.Lu, self.Pj, self.arow, self.brow, self.slot_of, self.rc,
                     self.n, self.lag, self.model.flywheel, self.model.wheel, self.Mdiag,
                     self.dz_sp, self.dz_alpha, self.dz_reg, self.cl_sp, self.cl_cap, self.cl_peak,
                     self.tw, self.tf, self.tl, self.cl_mode, self.table, self.has_map, self.M_lo, self.M_hi,
                     cmd, thr, clin, self.delay_steps, self.buf_cmd, self.buf_thr, self.head,
                     self.z, spr, k, N, out_z, out_me, out_a, out_mode, out_tq, out_ev,
                     self.heat, self.work, *ev, ev_n, need, self.n_keys <= self.slots)
            if k < N:
                self._add(int(need[0]))
        m = min(int(ev_n[0]), cap)
        scale = self.h / (1 << self.levels)
        for i in range(m):
            t = (self.k + ev[0][i]) * self.h + ev[1][i] * scale
            self._events.append(ModeEvent(t, self.elements[ev[2][i]], int(ev[3][i]), int(ev[4][i])))
        self.k += N
        return HybridBlock(out_z, out_me, out_a, out_ev, out_mode, out_tq)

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

        What a record starting now would say unless an input changes a mode
        first (the record itself, :attr:`HybridBlock.acceleration`, is taken
        after the step's commanded changes).
        """
        u = np.ones(self.C) if inputs is None else np.asarray(inputs, float)
        tmax = np.where(u > 0, u * self.cl_cap, 0.0)
        return float(_preview(self.arow, self.brow, self.slot_of, self.rc, self.n, float(m_in), self.dz_reg,
                              self.dz_alpha, self.cl_mode, tmax, self.cl_sp, self.tw, self.tf, self.tl, self.z))

    @property
    def events(self) -> list[ModeEvent]:
        """Every located mode change since :meth:`reset`, in order."""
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

    def potential_energy(self, z) -> np.ndarray:
        """½ qᵀ K q of the springs, each dead zone's play cut out, J."""
        q = np.asarray(z)[..., :self.n]
        e = 0.5 * np.einsum('...i,ij,...j->...', q, self.K, q)
        for d in range(self.D):
            delta = q @ self.dz_a[d]
            k, a = self.dz_k[d], self.dz_alpha[d]
            D = np.where(delta > a, delta - a, np.where(delta < -a, delta + a, 0.0))
            e = e - 0.5 * k * (delta * delta - D * D)
        return e

    @property
    def clutch_heat(self) -> np.ndarray:
        """Energy each clutch has dissipated since :meth:`reset`, J (>= 0)."""
        return self.heat.copy()

    @property
    def engine_work(self) -> float:
        """Work of the engine torque on the engine joint since :meth:`reset`, J."""
        return float(self.work[0])

    @property
    def resistance_work(self) -> float:
        """Work of the driving resistance on the wheel since :meth:`reset`, J (<= 0 when it opposes)."""
        return float(self.work[1])
