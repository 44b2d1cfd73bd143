"""Parameter sweeps: many truck variants, each a full run of the scenario, batched and on Dask.

A sweep is a table of variants (a grid, a random sample, or a grid crossed
with a random sample, over any parameters of Table 1 and ``c_u``). Each
variant is simulated along the scenario (by default the paper's pulse, from
the static equilibrium, 1 ms exact zero-order hold, output at 100 Hz) and
summarised in one row: the lowest and the clutch mode, peak and r.m.s.
acceleration, the ISO 2631-1 weighted r.m.s. a_w (and VDV, MTVV) from
:mod:`truck_drivetrain.comfort`, and optionally max_t |∂a/∂p| for chosen p.

Batched: a batch's set-up is array code over all its variants at once (the
matrices of every variant stacked, one batched eigen-decomposition, the
exact discretisation from the eigenvalues), and one compiled loop advances
all variants, lane (variant) index innermost so that it vectorises. Each
variant's ZOH map is brought to real modal form, x = T z with
T⁻¹ e^{Ah} T block diagonal (2x2 blocks: a complex pole pair or two real
poles, the wheel-speed row zero in each block's second column) and
simulated about its static equilibrium, which removes the engine-torque
input between torque changes: a step of the paper truck costs about 43
multiply-adds instead of the dense map's 168. A variant whose modal basis is ill-conditioned
(cond(T) >= 1e8, e.g. two modes about to coincide), and the rolling
``series`` truck (its rigid-body angles grow without bound), run the dense
map instead, so every variant gets the exact ZOH trajectory to rounding.

On a cluster (dask.distributed), the variant table is split into batches
and the same batch function maps over the workers; a lane's arithmetic does
not depend on the batch it is in, so the table is the same as in-process.
"""
from __future__ import annotations

import csv
import functools
import itertools
import math
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from .discretize import zoh
from .model import DrivetrainModel, System
from .model.elements import njit as _njit, q11_lanes
from .params import (ParameterError, Params, c_u, check_driveline, check_relations, check_runner_value, runner_parameters,
                     split_plant)
from .run import Run
from .sensitivity import (_DRIVELINE, known_parameters as _known_linear, mode_changes, parameter_unit,
                          refuse_switching, simulate_sensitivity, single_threaded_blas)


def known_parameters() -> tuple[str, ...]:
    """The sweepable parameters (params.runner_parameters('sweep')): the linear model's and c_u, and
    the plant's that a sweep takes as columns (each set of those then runs through
    truck_drivetrain.plant.Plant, one by one: the modal and batched dense loops are linear)."""
    return runner_parameters('sweep')


def check_value(name: str, value) -> float:
    """One swept value checked as Params checks it (a column is floats: a whole count is the int it is)."""
    return float(check_runner_value('sweep', name, value))


__all__ = ['OUTPUT_COLUMNS', 'OUTPUT_UNITS', 'MODAL_LANES', 'parse_grid', 'parse_range', 'design',
           'modal_form', 'modal_batch', 'simulate_batch',
           'mode_summary', 'check_columns', 'run_batch', 'run_sweep', 'write_results', 'column_units',
           'comfort_hook', 'TextProgress', 'local_cluster']

#: Lanes of one chunk of the modal loop. Every chunk is full (the last is padded with
#: copies), so every lane runs the same vector instructions; a chunk's working set
#: (~0.6 kB a lane) stays in the 48 kB L1 cache.
MODAL_LANES = 64
#: Lanes per call of the dense loop.
DENSE_LANES = 256
#: Largest condition number of a modal basis that is used; above it the dense map runs.
MAX_MODAL_COND = 1e8

#: Summary columns of every sweep row, with their units.
OUTPUT_UNITS = {
    'lowest_mode_hz': 'Hz', 'lowest_mode_damping': '-',
    'clutch_mode_hz': 'Hz', 'clutch_mode_damping': '-',
    'peak_abs_a_mps2': 'm/s²', 'rms_a_mps2': 'm/s²',
    'a_w_mps2': 'm/s²', 'vdv_mps175': 'm/s^1.75', 'mtvv_mps2': 'm/s²',
    'modal': '1 = modal form, 0 = dense map',
}
OUTPUT_COLUMNS = tuple(OUTPUT_UNITS)


# ----------------------------------------------------------------------------------------------
# The design: which variants
# ----------------------------------------------------------------------------------------------

def _float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ParameterError(f'{what}: {text!r} is not a number') from None


def _split(spec: str, form: str) -> tuple[str, str]:
    name, sep, rhs = spec.partition('=')
    name = name.strip()
    if not sep or not name or not rhs.strip():
        raise ParameterError(f'{spec!r}: expected {form}')
    if name not in known_parameters():
        raise ParameterError(f"{spec!r}: unknown parameter '{name}'; known parameters: "
                             f"{', '.join(known_parameters())}")
    return name, rhs.strip()


def parse_grid(spec: str) -> tuple[str, np.ndarray]:
    """One grid axis from ``spec``: ``NAME=MIN:MAX:N`` (N evenly spaced values), ``NAME=V1,V2,...``
    or ``NAME=V`` (SI). Every value is checked; returns (name, values).

    >>> parse_grid('c_s=10000:20000:3')
    ('c_s', array([10000., 15000., 20000.]))
    """
    form = 'NAME=MIN:MAX:N, NAME=V1,V2,... or NAME=V'
    name, rhs = _split(spec, form)
    if ':' in rhs:
        parts = rhs.split(':')
        if len(parts) != 3:
            raise ParameterError(f'{spec!r}: expected {form}')
        lo, hi = _float(parts[0], spec), _float(parts[1], spec)
        try:
            n = int(parts[2])
        except ValueError:
            raise ParameterError(f'{spec!r}: N = {parts[2]!r}; expected a whole number >= 2') from None
        if n < 2:
            raise ParameterError(f'{spec!r}: N = {n}; expected a whole number >= 2 (or NAME=V for one value)')
        if not lo < hi:
            raise ParameterError(f'{spec!r}: MIN {lo:g} >= MAX {hi:g}; expected MIN < MAX')
        values = np.linspace(lo, hi, n)
    else:
        values = np.array([_float(v, spec) for v in rhs.split(',')])
    for v in values:
        check_value(name, float(v))
    return name, values


def parse_range(spec: str) -> tuple[str, float, float]:
    """A sampling range from ``spec`` = ``NAME=MIN:MAX`` (SI); returns (name, min, max).

    Both ends must be values the parameter can take.
    """
    name, rhs = _split(spec, 'NAME=MIN:MAX')
    parts = rhs.split(':')
    if len(parts) != 2:
        raise ParameterError(f'{spec!r}: expected NAME=MIN:MAX')
    lo, hi = _float(parts[0], spec), _float(parts[1], spec)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ParameterError(f'{spec!r}: expected finite MIN < MAX')
    # every constraint on a parameter is an interval, so both ends valid -> all between valid
    check_value(name, lo)
    check_value(name, hi)
    return name, lo, hi


def design(grid: Sequence[tuple[str, np.ndarray]] = (), ranges: Sequence[tuple[str, float, float]] = (),
           n_random: int = 0, seed: int | None = None, sampling: str = 'uniform',
           params: Params | None = None) -> dict[str, np.ndarray]:
    """The variant table: one column per swept parameter, one row per variant (SI).

    A grid is the Cartesian product of its axes (the first varies slowest).
    ``n_random`` samples over ``ranges`` are drawn uniformly, or as a Latin
    hypercube with ``sampling='lhs'``, from ``numpy.random.default_rng(seed)``.
    With both, every grid point is crossed with the same random samples.
    ``params`` (default Table 1) supplies the unswept values for the one
    cross-check between parameters (M_emin <= M_emax).
    """
    names = [g[0] for g in grid] + [r[0] for r in ranges]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ParameterError(f"parameter(s) {', '.join(dup)} given more than once in the sweep")
    if ranges and n_random < 1:
        raise ParameterError('--range needs --random N (N >= 1 samples)')
    if n_random and not ranges:
        raise ParameterError(f'--random {n_random} needs at least one --range NAME=MIN:MAX')
    if not grid and not ranges:
        raise ParameterError('nothing to sweep; give --grid NAME=MIN:MAX:N and/or --random N --range NAME=MIN:MAX')
    cols: dict[str, np.ndarray] = {}
    if grid:
        mesh = list(itertools.product(*[g[1] for g in grid]))
        g_cols = {name: np.array([m[k] for m in mesh], float) for k, (name, _) in enumerate(grid)}
    else:
        g_cols = {}
    if ranges:
        rng = np.random.default_rng(seed)
        lo = np.array([r[1] for r in ranges])
        hi = np.array([r[2] for r in ranges])
        if sampling == 'uniform':
            u = rng.random((n_random, len(ranges)))
        elif sampling == 'lhs':
            from scipy.stats import qmc
            u = qmc.LatinHypercube(d=len(ranges), seed=rng).random(n_random)
        else:
            raise ParameterError(f"sampling = '{sampling}'; expected 'uniform' or 'lhs'")
        samples = lo + u * (hi - lo)
        r_cols = {name: samples[:, k] for k, (name, _, _) in enumerate(ranges)}
    else:
        r_cols = {}
    n_g = len(next(iter(g_cols.values()))) if g_cols else 1
    n_r = n_random if r_cols else 1
    for name, col in g_cols.items():
        cols[name] = np.repeat(col, n_r)
    for name, col in r_cols.items():
        cols[name] = np.tile(col, n_g)
    _check_relations((params or Params()).as_dict(), cols)
    return cols


def _check_relations(base: Mapping[str, object], cols: Mapping[str, np.ndarray]) -> None:
    # params.check_relations over the columns (M_emin <= M_emax, variant by variant); the clutch's and the
    # gearbox's checks (tables, gear, peak) take one set: each variant's own
    drive = [k for k in cols if k in _DRIVELINE]
    check_relations({**base, **{k: c for k, c in cols.items() if k not in drive}})
    P = len(next(iter(cols.values()))) if drive else 0
    for i in range(P):
        try:
            check_driveline({**base, **{k: int(cols[k][i]) if k == 'gear' else float(cols[k][i]) for k in drive}})
        except ParameterError as exc:
            raise ParameterError(f'variant {i}: {exc}') from None


# ----------------------------------------------------------------------------------------------
# The model matrices of a whole batch at once
# ----------------------------------------------------------------------------------------------

def _as_batch(values: Mapping[str, object]) -> tuple[dict, int]:
    # swept parameters as float arrays (P,), the others as Python floats: the System broadcasts the mix
    sizes = {np.shape(v)[0] for v in values.values() if np.ndim(v)}
    if len(sizes) > 1:
        raise ParameterError(f'parameter columns of different lengths {sorted(sizes)}; expected one length')
    P = sizes.pop() if sizes else 1
    return {k: (np.asarray(v, float) if np.ndim(v) else float(v)) for k, v in values.items()}, P


# ----------------------------------------------------------------------------------------------
# Real modal form of the exact discretisation
# ----------------------------------------------------------------------------------------------

def modal_form(A: np.ndarray, Ad: np.ndarray, Bd: np.ndarray, max_cond: float = MAX_MODAL_COND):
    """A real basis T in which Ad = e^{Ah} is block diagonal with 2x2 blocks, or None.

    ``A`` is the continuous state matrix (1/s), ``Ad`` and ``Bd`` its exact
    ZOH over one step; a basis with condition number above ``max_cond`` is
    refused. This is the one-variant reference form (from a computed
    ``Ad``); the sweep builds the same blocks for a whole batch at once from
    the eigenvalues, see :func:`modal_batch`.

    Columns of T: Re and Im of each complex eigenvector of A, real
    eigenvectors two by two. A with zero poles (the rolling ``series``
    truck) gets None: see the comment in the code.

    Returns
    -------
    dict or None
        ``T``, ``Ti`` (its inverse), ``blocks`` (n_blocks, 4): [Λ00, Λ01, Λ10, Λ11]
        of each 2x2 block of Ti·A_d·T, ``Bz`` = Ti·B_d, ``cond`` = cond(T);
        None when no well-conditioned block-diagonal basis exists.
    """
    n2 = A.shape[0]
    lam, V = np.linalg.eig(A)
    scale = float(np.max(np.abs(lam))) if lam.size else 1.0
    zero = np.abs(lam) < 1e-6 * scale
    if zero.any():
        # A rolling driveline: its rigid-body coordinates grow without bound (tens of
        # thousands of rad), and the rounding-level coupling a computed modal basis leaves
        # between them and the deflections (~1e-12) would then swamp the deflections. The
        # dense map keeps the rigid motion and the deflections in one exact product.
        return None
    cols = []
    upper = ~zero & (lam.imag > 1e-9 * scale)
    real = ~zero & (np.abs(lam.imag) <= 1e-9 * scale)
    for k in np.flatnonzero(upper):
        cols += [V[:, k].real, V[:, k].imag]
    rk = np.flatnonzero(real)
    if rk.size % 2:
        return None
    for k in rk[np.argsort(lam[rk].real)]:
        cols.append(V[:, k].real)
    if len(cols) != n2:
        return None
    T = np.array(cols).T
    c = np.linalg.cond(T)
    if not c < max_cond:
        return None
    Ti = np.linalg.inv(T)
    Lam = Ti @ Ad @ T
    nb = n2 // 2
    blocks = np.array([[Lam[2 * p, 2 * p], Lam[2 * p, 2 * p + 1], Lam[2 * p + 1, 2 * p], Lam[2 * p + 1, 2 * p + 1]]
                       for p in range(nb)])
    off = Lam.copy()
    for p in range(nb):
        off[2 * p:2 * p + 2, 2 * p:2 * p + 2] = 0.0
    if np.max(np.abs(off)) > 1e-9 * np.max(np.abs(Lam)):
        return None
    return {'T': T, 'Ti': Ti, 'blocks': blocks, 'Bz': Ti @ Bd, 'cond': float(c), 'eig': (lam, V)}


def modal_batch(A: np.ndarray, B: np.ndarray, h: float, max_cond: float = MAX_MODAL_COND,
                eig: tuple[np.ndarray, np.ndarray] | None = None, zero_row: int | None = None
                ) -> dict[str, np.ndarray]:
    """The real modal form of the exact ZOH of P state-space models at once.

    For each A (P, n2, n2) with input matrix B (P, n2, m) and step
    ``h`` (s): T (real; columns Re and Im of each complex eigenvector, then
    the real eigenvectors two by two in ascending order of their poles, as
    :func:`modal_form` orders them; see ``zero_row``) such that Ti·A·T is
    block diagonal with 2x2 blocks, and the exact discrete map in that
    basis: for a complex pole λ = σ + iω (block [[σ, ω], [-ω, σ]] of Ti·A·T)

        e^{λh}          -> [[Re, Im], [-Im, Re]]   (the block of Ti·e^{Ah}·T)
        (e^{λh} - 1)/λ  -> the same form           (its share of Ti·B_d = Φ·Ti·B)

    and for a pair of real poles the diagonal of e^{λh} and (e^{λh} - 1)/λ
    (triangular with ``zero_row``);
    e^{λh} - 1 is formed with expm1 so that slow modes keep their digits.
    No matrix exponential is taken: the eigen-decomposition gives it.

    A variant gets ``ok`` False (it then needs the dense map) when A has a
    pole at zero (a rolling driveline), an odd number of real poles, a basis
    with condition number >= ``max_cond``, or when h·|Ti·A·T - blocks| > 1e-9
    (the modal map would be off the exact one by more than that per step).

    Parameters
    ----------
    A : ndarray (P, n2, n2)
        Continuous state matrices, x' = A x + B u (SI: 1, 1/s² and 1/s by block).
    B : ndarray (P, n2, m)
        Input matrices.
    h : float
        Step, s.
    max_cond : float
        Largest accepted condition number of T (2-norm).
    eig : (lam, V), optional
        ``np.linalg.eig(A)`` when already computed.
    zero_row : int, optional
        Choose the basis within each block so that this row of T is zero in
        the block's second column: a complex pair's eigenvector turned to
        make its entry real, of two real eigenvectors the one with the
        smaller entry less a multiple of the other (the block is then upper
        triangular). The sweep passes the wheel-speed row, which makes the
        wheel speed Σ_p T[row, 2p]·z_2p, half the work. None: the columns as
        :func:`modal_form` has them.

    Returns
    -------
    dict of stacked arrays: ``ok`` (P,) bool; ``T``, ``Ti`` (P, n2, n2);
    ``blocks`` (P, n2/2, 4) = [Λ00, Λ01, Λ10, Λ11] of each block of the
    discrete map; ``Bz`` (P, n2, m) = Ti·B_d; ``cond`` (P,); ``lam``, ``V``
    (the eigen-decomposition of A). Entries of lanes that are not ``ok`` are
    not meaningful.
    """
    P, n2, _ = A.shape
    nb = n2 // 2
    lam, V = eig if eig is not None else np.linalg.eig(A)
    absl = np.abs(lam)
    scale = np.max(absl, axis=1, keepdims=True)
    zero = absl < 1e-6 * scale
    upper = ~zero & (lam.imag > 1e-9 * scale)
    real = ~zero & (np.abs(lam.imag) <= 1e-9 * scale)
    nu, nr = upper.sum(axis=1), real.sum(axis=1)
    ok = ~zero.any(axis=1) & (2 * nu + nr == n2) & (nr % 2 == 0) & (scale[:, 0] > 0)
    # Column order: upper complex poles in LAPACK's order, then the real ones ascending
    # (stable sorts: first by the real poles' values, then by kind).
    kind = np.where(upper, 0, np.where(real, 1, 2))
    o1 = np.argsort(np.where(real, lam.real, 0.0), axis=1, kind='stable')
    order = np.take_along_axis(o1, np.argsort(np.take_along_axis(kind, o1, 1), axis=1, kind='stable'), 1)
    lo = np.take_along_axis(lam, order, 1)
    Vo = np.take_along_axis(V, order[:, None, :], 2)
    col = np.arange(n2)[None, :]
    cplx_col = col < 2 * nu[:, None]
    src = np.where(cplx_col, col // 2, col - nu[:, None])      # which sorted eigenvector feeds column col
    src = np.minimum(src, n2 - 1)
    Tc = np.take_along_axis(Vo, src[:, None, :], 2)
    T = np.where((cplx_col & (col % 2 == 1))[:, None, :], Tc.imag, Tc.real)
    la = np.take_along_axis(lo, src[:, 0::2], 1)             # (P, nb): the pole of each block's first column
    lb = np.take_along_axis(lo, src[:, 1::2], 1)
    cplx = cplx_col[:, 0::2]
    la_r, lb_r = la.real, lb.real
    shear = np.zeros((P, nb))
    if zero_row is not None:
        ra, rb = T[:, zero_row, 0::2], T[:, zero_row, 1::2]
        # a complex pair: turn its eigenvector (a rotation of the pair's two columns, which
        # leaves the block and cond(T) as they are) so that its row entry is real
        r_c = ra + 1j * rb
        mag = np.abs(r_c)
        turn = np.where(cplx & (mag > 0), np.conj(r_c) / np.where(mag > 0, mag, 1.0), 1.0)
        vc = (T[:, :, 0::2] + 1j * T[:, :, 1::2]) * turn[:, None, :]
        # two real poles: keep the eigenvector with the larger row entry, take the other
        # less `shear` times it (|shear| <= 1): the block becomes [[λa, shear·(λb - λa)], [0, λb]]
        swap = ~cplx & (np.abs(rb) > np.abs(ra))
        va = np.where(swap[:, None, :], T[:, :, 1::2], T[:, :, 0::2])
        vb = np.where(swap[:, None, :], T[:, :, 0::2], T[:, :, 1::2])
        la_r, lb_r = np.where(swap, lb_r, la_r), np.where(swap, la_r, lb_r)
        pa, pb = np.where(swap, rb, ra), np.where(swap, ra, rb)
        with np.errstate(divide='ignore', invalid='ignore'):
            shear = np.where(~cplx & (pa != 0), pb / pa, 0.0)
        T = np.empty_like(T)
        T[:, :, 0::2] = np.where(cplx[:, None, :], vc.real, va)
        T[:, :, 1::2] = np.where(cplx[:, None, :], vc.imag, vb - shear[:, None, :] * va)
        T[:, zero_row, 1::2] = 0.0        # zero to rounding by construction; exactly, by definition
    sig = np.where(cplx, la.real, la_r)
    om = np.where(cplx, la.imag, 0.0)
    sh, oh = sig * h, om * h
    grow = np.exp(sh)
    cos, sin = np.cos(oh), np.sin(oh)
    e_re, e_im = grow * cos, grow * sin
    # e^{λh} - 1 without cancellation: expm1(σh)·cos(ωh) - 2 sin²(ωh/2) + i e^{σh} sin(ωh)
    em1 = (np.expm1(sh) * cos - 2.0 * np.sin(0.5 * oh) ** 2) + 1j * e_im
    with np.errstate(divide='ignore', invalid='ignore'):
        phi = em1 / np.where(cplx, sig + 1j * om, sig)
        phi_b = np.expm1(lb_r * h) / lb_r
    e_b = np.exp(lb_r * h)
    # f of a triangular block [[a, c·(b - a)], [0, b]] is [[f(a), c·(f(b) - f(a))], [0, f(b)]]
    blocks = np.stack([e_re, np.where(cplx, e_im, shear * (e_b - e_re)), np.where(cplx, -e_im, 0.0),
                       np.where(cplx, e_re, e_b)], axis=2)
    phis = np.stack([phi.real, np.where(cplx, phi.imag, shear * (phi_b - phi.real)),
                     np.where(cplx, -phi.imag, 0.0), np.where(cplx, phi.real, phi_b)], axis=2)
    ok &= np.all(np.isfinite(T), axis=(1, 2))
    # inverting a singular T (a defective A) must not stop the batch: those lanes are refused
    Tsafe = np.where(ok[:, None, None], T, np.eye(n2))
    sv = np.linalg.svd(Tsafe, compute_uv=False)
    cond = sv[:, 0] / sv[:, -1]
    ok &= cond < max_cond
    Tsafe = np.where(ok[:, None, None], Tsafe, np.eye(n2))
    Ti = np.linalg.inv(Tsafe)
    # Ti·A·T against the blocks it should be
    lam_c = np.zeros((P, n2, n2))
    r = np.arange(nb)
    lam_c[:, 2 * r, 2 * r] = sig
    lam_c[:, 2 * r, 2 * r + 1] = np.where(cplx, om, shear * (lb_r - sig))
    lam_c[:, 2 * r + 1, 2 * r] = -om
    lam_c[:, 2 * r + 1, 2 * r + 1] = np.where(cplx, sig, lb_r)
    resid = np.max(np.abs(Ti @ A @ Tsafe - lam_c), axis=(1, 2))
    ok &= h * resid <= 1e-9
    TiB = Ti @ B
    Bz = np.empty_like(TiB)
    Bz[:, 0::2] = phis[:, :, 0, None] * TiB[:, 0::2] + phis[:, :, 1, None] * TiB[:, 1::2]
    Bz[:, 1::2] = phis[:, :, 2, None] * TiB[:, 0::2] + phis[:, :, 3, None] * TiB[:, 1::2]
    return {'ok': ok, 'T': T, 'Ti': Ti, 'blocks': blocks, 'Bz': Bz, 'cond': cond, 'lam': lam, 'V': V}


# ----------------------------------------------------------------------------------------------
# The compiled loops
# ----------------------------------------------------------------------------------------------

try:
    import numba
    try:
        from numba.core.compiler import Compiler, Flags
        _pipeline = {} if not hasattr(Flags, 'noalias') else None
    except ImportError:  # pragma: no cover - another numba: correct, not vectorised
        _pipeline = {}
    if _pipeline is None:
        class _NoAliasPipeline(Compiler):
            # numba's own pipeline with its `noalias` flag on: every array argument is declared
            # not to overlap another, which lets LLVM vectorise the lane loops without run-time
            # overlap checks (a step touches ~80 arrays). The callers pass separate arrays.
            def define_pipelines(self):
                self.state.flags.noalias = True
                return super().define_pipelines()
        _pipeline = {'pipeline_class': _NoAliasPipeline}

    # error_model='numpy': no Python-style zero-division checks in the lane loops (they stop
    # vectorisation). 'contract' lets the modal loop fuse multiply-adds (~15 % faster): its
    # chunks are always full, so every lane runs the same vector instructions and a lane's
    # numbers do not depend on its slot, chunk or batch. The dense loop keeps plain IEEE
    # arithmetic, the same sums as integrators._run_exact.
    _njit_modal = numba.njit(cache=True, nogil=True, error_model='numpy', fastmath={'contract'}, **_pipeline)
    _njit_dense = numba.njit(cache=True, nogil=True, error_model='numpy', fastmath=False)
except ImportError:  # pragma: no cover - without numba the loops run as (slow) Python
    _njit_modal = _njit_dense = _njit

#: Blocks of the modal loop: the paper truck's six coordinates (12 states, six 2x2 blocks).
#: A compile-time constant, so that the block loop unrolls inside the lane loop and one
#: vectorised lane loop does a whole step.
MODAL_BLOCKS = 6


@_njit_modal
def _run_modal(coef, Caz, dq, dm, y0, tc, chg_k, chg_dG, spr, out, y, w, dme):
    """Advance chunks of L = MODAL_LANES lanes in modal coordinates about the static equilibrium.

    Arrays are chunk-major with the lane index last, each chunk's rows flattened:
    coef (nc, NB·7·L), Caz and dm (nc, 2NB·L), dq and y0 (nc, L), tc (nc, n_basis·L);
    out (R, >= nc·L) takes lane l of chunk c in column c·L + l. Work arrays (arguments,
    so that they are known not to overlap): y (2NB·L,), w and dme (L,). With L and NB
    compile-time constants, every row of a chunk is at a fixed offset from the chunk's
    start, which keeps the step's ~50 coefficient rows on one base register.

    The state is y = Ti·x - (the static equilibrium under the torque now applied), which
    starts at dm·y0 (0 unless the first step's torque differs from M_e(0)). Between
    torque changes a step is

        s = w²,  [ya, yb] <- Λ_p [ya, yb] + e_p·s  (each block p),  w = Σ_p t_p·ya

    with coef rows [Λ00, Λ01, Λ10, Λ11, e_a, e_b, t_p] of block p: its exact map,
    its share of Ti·B_d times the drag coefficient (Q11 = Q11(0) + qb·q11'², the paper
    model's), and its entry of the wheel-speed row of T (the basis is chosen so
    that the row is zero in the block's second column: modal_batch(zero_row)). Sums may
    be contracted into fused multiply-adds; every lane runs the same instructions. When M_e changes after
    step chg_k[i] by -Σ_b tc_b·chg_dG[b, i], y moves by dm (the equilibrium's shift per
    N·m, all in angles: the speeds and a do not jump). The output is
    out[r] = Caz·y + dq·w² = a at the start of record r (the equilibrium part of a is 0).
    """
    L = MODAL_LANES
    nc = coef.shape[0]
    nbasis = tc.shape[1] // L
    n_chg = chg_k.shape[0]
    for c in range(nc):
        for j in range(2 * MODAL_BLOCKS):
            for l in range(L):
                y[j * L + l] = dm[c, j * L + l] * y0[c, l]
        for l in range(L):
            w[l] = 0.0
        i = 0
        k = 0
        for r in range(out.shape[0]):
            for st in range(spr):
                if st == 0:
                    for l in range(L):
                        acc = dq[c, l] * (w[l] * w[l])
                        for j in range(2 * MODAL_BLOCKS):
                            acc += Caz[c, j * L + l] * y[j * L + l]
                        out[r, c * L + l] = acc
                for l in range(L):
                    s = w[l] * w[l]
                    acc = 0.0
                    for p in range(MODAL_BLOCKS):
                        o = 7 * p * L + l
                        u0 = y[2 * p * L + l]
                        u1 = y[(2 * p + 1) * L + l]
                        ya = (coef[c, o] * u0 + coef[c, o + L] * u1) + coef[c, o + 4 * L] * s
                        yb = (coef[c, o + 2 * L] * u0 + coef[c, o + 3 * L] * u1) + coef[c, o + 5 * L] * s
                        y[2 * p * L + l] = ya
                        y[(2 * p + 1) * L + l] = yb
                        acc += coef[c, o + 6 * L] * ya
                    w[l] = acc
                if i < n_chg and chg_k[i] == k:
                    for l in range(L):
                        d = 0.0
                        for b in range(nbasis):
                            d += tc[c, b * L + l] * chg_dG[b, i]
                        dme[l] = d
                    for j in range(2 * MODAL_BLOCKS):
                        for l in range(L):
                            y[j * L + l] += dm[c, j * L + l] * dme[l]
                    i += 1
                k += 1


@_njit_dense
def _run_dense(Ad, Bd, Ca, Da, rc, iw, x0, G, tc, spr, out):
    """Advance all lanes with the dense ZOH map; arrays lanes-last: Ad (n2, n2, L), x0 (n2, L).

    The same sums in the same order as integrators._run_exact, lane by lane.
    """
    n2, L = x0.shape
    nbasis = G.shape[0]
    x = x0.copy()
    y = np.empty((n2, L))
    q = np.empty(L)
    me = np.empty(L)
    k = 0
    for r in range(out.shape[0]):
        for st in range(spr):
            for l in range(L):
                acc = 0.0
                for b in range(nbasis):
                    acc += tc[b, l] * G[b, k]
                me[l] = acc
            q11_lanes(rc, x[iw], q)
            if st == 0:
                for l in range(L):
                    out[r, l] = Da[0, l] * me[l] + Da[1, l] * q[l]
                for j in range(n2):
                    for l in range(L):
                        out[r, l] += Ca[j, l] * x[j, l]
            for i in range(n2):
                for l in range(L):
                    y[i, l] = Bd[i, 0, l] * me[l] + Bd[i, 1, l] * q[l]
                for j in range(n2):
                    for l in range(L):
                        y[i, l] += Ad[i, j, l] * x[j, l]
            for i in range(n2):
                for l in range(L):
                    x[i, l] = y[i, l]
            k += 1


@_njit_dense
def _summarise(a, sos, zi_unit, nw, fs, peak, rms, a_w, vdv, mtvv):
    """Peak and r.m.s. of a (R, L) records-major, m/s², and its ISO 2631-1 Wd metrics, per lane.

    The weighting is the cascade ``sos`` run as scipy.signal.sosfilt runs it (transposed
    direct form II), starting in steady state on the first sample (zi_unit·a[0]) as
    comfort.ComfortMeter does; a_w = r.m.s. of the weighted signal, VDV = (Σ a_w⁴/fs)^¼,
    MTVV = the largest r.m.s. over the last ``nw`` samples (the time before the record
    counted as zero). The window sum is updated sample by sample and summed afresh
    every ``nw`` samples, so its rounding does not grow with the record.
    """
    R, L = a.shape
    ns = sos.shape[0]
    z0 = np.empty((ns, L))
    z1 = np.empty((ns, L))
    x = np.empty(L)
    ring = np.zeros((nw, L))
    win = np.zeros(L)
    s2 = np.zeros(L)
    s4 = np.zeros(L)
    sa2 = np.zeros(L)
    for s in range(ns):
        for l in range(L):
            z0[s, l] = zi_unit[s, 0] * a[0, l]
            z1[s, l] = zi_unit[s, 1] * a[0, l]
    for l in range(L):
        peak[l] = 0.0
        mtvv[l] = 0.0
    pos = 0
    for r in range(R):
        for l in range(L):
            v = a[r, l]
            sa2[l] += v * v
            peak[l] = max(peak[l], abs(v))
            x[l] = v
        for s in range(ns):
            b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
            for l in range(L):
                xc = x[l]
                xn = b0 * xc + z0[s, l]
                z0[s, l] = b1 * xc - a1 * xn + z1[s, l]
                z1[s, l] = b2 * xc - a2 * xn
                x[l] = xn
        for l in range(L):
            sq = x[l] * x[l]
            s2[l] += sq
            s4[l] += sq * sq
            win[l] += sq - ring[pos, l]
            ring[pos, l] = sq
        pos += 1
        if pos == nw:
            pos = 0
            for l in range(L):
                win[l] = 0.0
            for j in range(nw):
                for l in range(L):
                    win[l] += ring[j, l]
        for l in range(L):
            mtvv[l] = max(mtvv[l], math.sqrt(max(win[l], 0.0) / nw))
    for l in range(L):
        rms[l] = math.sqrt(sa2[l] / R)
        a_w[l] = math.sqrt(s2[l] / R)
        vdv[l] = (s4[l] / fs) ** 0.25


def _lanes_last(stack) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(np.asarray(stack), 0, -1))


def _chunked(stack: np.ndarray, n_chunks: int) -> np.ndarray:
    # (P_padded, ...) -> (n_chunks, rows·MODAL_LANES): each chunk's rows of lanes, flattened;
    # a fresh array (the compiled loop is told its arguments do not overlap)
    s = np.asarray(stack)
    s = s.reshape((n_chunks, MODAL_LANES, -1))
    return np.ascontiguousarray(np.moveaxis(s, 1, -1)).reshape(n_chunks, -1)


# ----------------------------------------------------------------------------------------------
# One batch of variants
# ----------------------------------------------------------------------------------------------

def simulate_batch(value_sets: Sequence[Mapping[str, float]] | Mapping[str, object], run: Run | None = None,
                   modal: bool = True) -> dict[str, np.ndarray]:
    """Run P parameter sets along ``run``, batched; SI.

    Parameters
    ----------
    value_sets : sequence of mappings, or mapping
        P full parameter dicts (see :func:`~truck_drivetrain.sensitivity.variant_values`),
        or one mapping of every parameter to a number or an array (P,) (as for
        :class:`~truck_drivetrain.model.System`; values already validated).
    run : Run, default the paper's (``Run()``)
        Model variant (``run.model``), manoeuvre, duration, step and rate;
        exact zero-order hold from the equilibrium (anything else is refused).
    modal : bool
        Run the modal form wherever it is well-conditioned (default). False:
        the dense map for every variant (the reference the modal form is
        checked against; several times slower).

    Returns
    -------
    dict with
        ``a`` (P, R) acceleration at the output instants, m/s²;
        ``modal`` (P,) bool, whether the modal form ran (else the dense map);
        ``lam`` (P, 2n), ``V`` (P, 2n, 2n): eigenvalues (1/s) and eigenvectors of A;
        ``M`` (P, n, n) mass matrices, kg·m².
    """
    scenario = _run_for(run)
    variant = scenario.model
    if isinstance(value_sets, Mapping):
        values = dict(value_sets)
    else:
        sets = list(value_sets)
        if not sets:
            raise ParameterError('no parameter sets to run; expected at least one')
        values = {k: np.array([s[k] for s in sets], float) for k in sets[0]}
    with single_threaded_blas():
        res = _simulate(values, variant, scenario, modal)
    rec, column = res.pop('records'), res.pop('column')
    res['a'] = np.ascontiguousarray(rec.T[column])
    return res


def _run_for(run: Run | None) -> Run:
    # the default run, and a refusal of what the batched loops do not compute (never ignored)
    run = Run() if run is None else run
    if not isinstance(run, Run):
        raise ParameterError(f'run = {run!r}; expected a truck_drivetrain.run.Run')
    if run.inputs:   # a clutch or gear profile: honoured in rows where it changes no mode (checked per row)
        run.replace(inputs=None).exact_from_equilibrium('a sweep')
        return run
    return run.exact_from_equilibrium('a sweep')


def _torque_basis(scenario: Run):
    # Run.torque_basis, kept for the paper pulse (sampling 40,960 steps costs ~3 ms a batch)
    if scenario.manoeuvre is not None:
        return scenario.torque_basis()
    return _paper_torque_basis(scenario.duration, scenario.step, scenario.rate)


@functools.lru_cache(maxsize=4)
def _paper_torque_basis(duration: float, step: float, rate: float):
    G, G0 = Run(duration=duration, step=step, rate=rate).torque_basis()
    G.setflags(write=False)
    G0.setflags(write=False)
    return G, G0


def _simulate(values: Mapping[str, object], variant: str, scenario: Run, modal: bool = True,
              locked: bool = False) -> dict[str, np.ndarray]:
    # The batch: matrices, eigen-decomposition and modal maps stacked, then the loops.
    # 'records' (R, W) is records-major, as the loops write it: the modal lanes in whole
    # chunks (padding included), then the dense ones; variant i is column column[i].
    linear, plant = split_plant(values)
    if locked:   # a locked model's batch: its structure is in the variant, the disc's inertia a number
        linear.update({k: values[k] for k in ('clutch_disc_inertia',) if k in values})
    elif any(k in _DRIVELINE for k in plant):
        return _simulate_locked(values, variant, scenario, modal)
    elif plant:
        return _simulate_plant(values, linear, variant, scenario)
    v, P = _as_batch(linear)
    R, h, spr = scenario.n_records, scenario.step, scenario.steps_per_record
    G, G0 = _torque_basis(scenario)
    ss = System(variant, v)
    n = ss.n
    iw = n + ss.wheel                            # the wheel speed q11' in the state vector
    vt = dict(v, M_emin=np.broadcast_to(v['M_emin'], (P,)), M_emax=np.broadcast_to(v['M_emax'], (P,)))
    tc = np.ascontiguousarray(np.broadcast_to(np.asarray(scenario.torque_coefficients(vt), float).reshape(
        G.shape[0], -1).T, (P, G.shape[0])))
    rc = ss.rc
    lam, V = np.linalg.eig(ss.A)
    # the modal loop's step assumes a grounded driveline (no zero pole) and eq 11's drag as
    # printed (Q11 = Q11(0) + qb·q11'²), in the paper model's six blocks
    if modal and ss.rigid_mode is None and ss.resistance.kind == 'as_printed' and n == MODAL_BLOCKS:
        mf = modal_batch(ss.A, ss.B, h, eig=(lam, V), zero_row=iw)
        in_modal = mf['ok']
    else:
        in_modal = np.zeros(P, bool)
    idx = np.flatnonzero(in_modal)
    dense = np.flatnonzero(~in_modal)
    nc = -(-idx.size // MODAL_LANES)
    Wm = nc * MODAL_LANES
    rec = np.empty((R, Wm + dense.size))
    column = np.empty(P, np.int64)
    column[idx] = np.arange(idx.size)
    column[dense] = Wm + np.arange(dense.size)
    if idx.size:
        pad = np.concatenate([idx, np.full(nc * MODAL_LANES - idx.size, idx[-1])])   # whole chunks
        T, Ti = mf['T'][pad], mf['Ti'][pad]
        # paper Q11 = -(r_d/η)(R + G + KA·(r_d q11')²) = Q11(0) + qb·q11'²
        r_d, eta, KA = rc[pad, 3], rc[pad, 4], rc[pad, 2]
        qb = -(r_d / eta) * (KA * r_d * r_d)
        e = mf['Bz'][pad, :, 1] * qb[:, None]
        coef = np.empty((pad.size, n, 7))
        coef[:, :, :4] = mf['blocks'][pad]
        coef[:, :, 4], coef[:, :, 5] = e[:, 0::2], e[:, 1::2]
        coef[:, :, 6] = T[:, iw, 0::2]         # T[iw, 1::2] = 0: modal_batch(zero_row=iw)
        Caz = np.einsum('pj,pjk->pk', ss.C_a[pad], T)
        dq = ss.D_a[pad, 1] * qb
        # the static deflection per N·m of M_e (K q = F[:, 0]), in modal coordinates
        xs = np.linalg.solve(ss.K[pad], ss.F[pad, :, 0, None])[:, :, 0]
        dm = np.einsum('pjk,pk->pj', Ti[:, :, :n], xs)
        dG = G[:, :-1] - G[:, 1:]
        chg = np.flatnonzero(np.any(dG != 0.0, axis=0))
        # the run starts in equilibrium under M_e(0); the first step may hold another value
        y0 = tc[pad] @ (G0 - G[:, 0])
        _run_modal(_chunked(coef, nc), _chunked(Caz, nc), _chunked(dq, nc), _chunked(dm, nc), _chunked(y0, nc),
                   _chunked(tc[pad], nc), chg.astype(np.int64), np.ascontiguousarray(dG[:, chg]), spr, rec,
                   np.empty(2 * MODAL_BLOCKS * MODAL_LANES), np.empty(MODAL_LANES), np.empty(MODAL_LANES))
    if dense.size:
        x0 = ss.equilibrium(tc @ G0)
        for start in range(0, dense.size, DENSE_LANES):
            d = dense[start:start + DENSE_LANES]
            Ad, Bd = zoh(ss.A[d], ss.B[d], h)
            out = np.empty((R, d.size))
            _run_dense(_lanes_last(Ad), _lanes_last(Bd), _lanes_last(ss.C_a[d]),
                       _lanes_last(ss.D_a[d]), _lanes_last(rc[d]), iw, _lanes_last(x0[d]),
                       G, _lanes_last(tc[d]), spr, out)
            rec[:, Wm + start:Wm + start + d.size] = out
    return {'records': rec, 'column': column, 'modal': in_modal, 'lam': lam, 'V': V, 'M': ss.M}


#: The clutch's and gearbox's values that shape the locked model (each group of rows shares them); the
#: disc's inertia is the one that also enters it as a number (a batch column).
_STRUCTURE = tuple(sorted(_DRIVELINE - {'clutch_disc_inertia'}))


def _row(values: Mapping[str, object], i: int) -> dict:
    # one row's values of a batch (columns are arrays (P,); the tables stay tuples)
    return {k: (c[i] if isinstance(c, np.ndarray) and c.ndim else c) for k, c in values.items()}


def _structure_key(row: Mapping[str, object]) -> tuple:
    # a row's locked structure: its gear, and whether it has a clutch (its capacity is only the mode
    # check's: in the locked model the clutch holds whatever it takes)
    return (int(round(float(row.get('gear', 1)))), float(row.get('clutch_torque_nm', 0.0)) > 0)


def _simulate_locked(values: Mapping[str, object], variant: str, scenario: Run, modal: bool) -> dict:
    # Rows with a clutch or a gearbox, none of which changes mode (checked before: _refuse_mode_changes):
    # each row is its locked linear model (model.locked), rows of one gear and clutch together as one
    # linear batch, the results put back in row order.
    from .model.locked import locked_variant
    P = max([np.shape(c)[0] for c in values.values() if isinstance(c, np.ndarray) and c.ndim] or [1])
    groups: dict[tuple, list[int]] = {}
    for i in range(P):
        groups.setdefault(_structure_key(_row(values, i)), []).append(i)
    locked = locked_variant(variant)
    parts = []
    for idx in groups.values():
        sub = {k: (c[idx] if isinstance(c, np.ndarray) and c.ndim else c) for k, c in values.items()}
        first = _row(values, idx[0])
        for k in _STRUCTURE:   # the group's shared structure, as the one value the build takes
            if k in sub and isinstance(sub[k], np.ndarray):
                sub[k] = first[k]
        if 'gear' in sub:
            sub['gear'] = int(round(float(sub['gear'])))
        plain = {k: c for k, c in sub.items() if k not in _STRUCTURE}
        # the locked model is linear: its structure goes into the build, not into the batch
        res = _simulate(plain, _with_structure(locked, {k: sub[k] for k in _STRUCTURE if k in sub}), scenario,
                        modal, locked=True)
        parts.append((np.asarray(idx), res))
    W = sum(r['records'].shape[1] for _, r in parts)
    rec = np.empty((scenario.n_records, W))
    column = np.empty(P, np.int64)
    modal_rows = np.zeros(P, bool)
    first = parts[0][1]
    lam = np.empty((P,) + first['lam'].shape[1:], first['lam'].dtype)
    V = np.empty((P,) + first['V'].shape[1:], first['V'].dtype)
    M = np.empty((P,) + first['M'].shape[1:], first['M'].dtype)
    off = 0
    for idx, r in parts:
        w = r['records'].shape[1]
        rec[:, off:off + w] = r['records']
        column[idx] = off + r['column']
        modal_rows[idx] = r['modal']
        for dst, key in ((lam, 'lam'), (V, 'V'), (M, 'M')):
            dst[idx] = np.broadcast_to(r[key], (len(idx),) + r[key].shape[1:])
        off += w
    return {'records': rec, 'column': column, 'modal': modal_rows, 'lam': lam, 'V': V, 'M': M}


def _with_structure(variant, fixed: Mapping[str, object]):
    # ``variant`` built with the scalar values ``fixed`` added to every value set it is given
    from .model import Variant
    return Variant(variant.name, variant.joints, lambda v: variant.build({**v, **fixed}), rolls=variant.rolls,
                   description=variant.description, engine=variant.engine, wheel=variant.wheel)


def _check_model(columns: Mapping[str, np.ndarray], base: Mapping[str, object], variant: str) -> bool:
    # before any batch runs: a variant that refuses the plant (paper) says so, and switching elements
    # the sweep does not step (more than the plant's one dead zone; a dead zone beside a clutch) are
    # refused. Returns whether rows have a clutch or gearbox (each then checked for mode changes).
    probe = dict(base)
    linear = _known_linear()
    for k, c in columns.items():   # a plant column's largest value (a whole count is taken as the int it is)
        probe[k] = float(c[0]) if k in linear else float(np.max(c))
    if 'gear' in columns:
        probe['gear'] = int(np.min(columns['gear']))   # neutral, if any row asks for it, is refused below
    try:
        model = DrivetrainModel(Params.from_mapping(probe), variant)
    except ValueError as exc:
        raise ParameterError(str(exc)) from None
    refuse_switching(model.system, 'a sweep', locked_ok=True)
    on = bool(model.system.clutches) or model.system.gearbox is not None
    other = sorted(k for k in split_plant(probe)[1] if k not in _DRIVELINE)
    if on and other:
        raise ParameterError(f"a sweep of a model with a clutch or gearbox and the HIL plant's {', '.join(other)} "
                             'is not implemented; set those to their off values')
    return on


#: Mode checks done in this process: (row, run) -> the number of mode changes and the first (a sweep's
#: check before any batch, and each batch's own, run the hybrid engine once per row).
_MODE_CHECKS: dict = {}


def _refuse_mode_changes(columns: Mapping[str, np.ndarray], base: Mapping[str, object], scenario: Run) -> None:
    # every row with a clutch or a gearbox through the hybrid engine: a row that slips or shifts is
    # refused in one line, naming the row, how many mode changes and the first
    P = len(next(iter(columns.values())))
    for i in range(P):
        row = {**base, **{k: float(c[i]) for k, c in columns.items()}}
        if 'gear' in row:
            row['gear'] = int(round(row['gear']))
        key = (repr(sorted(row.items())), repr(scenario))
        if key not in _MODE_CHECKS:
            if len(_MODE_CHECKS) > 100000:
                _MODE_CHECKS.clear()
            try:
                events = mode_changes(row, scenario.model, scenario)
            except ParameterError as exc:
                raise ParameterError(f'a sweep: row {i}: {exc}') from None
            _MODE_CHECKS[key] = (len(events), events[0] if events else None)
        count, e = _MODE_CHECKS[key]
        if count:
            swept = ', '.join(f'{k} = {row[k]:g}' for k in columns)
            raise ParameterError(
                f'a sweep across mode changes is not implemented (the linear batch would not be that run): row {i} '
                f'({swept}) changes mode {count} time(s), first at t = {e.time:.4f} s ({e.element} {e.old} -> '
                f'{e.new}); sweep values that keep the clutch locked and the gear engaged, or run that row with simulate')


def _simulate_plant(values: Mapping[str, object], linear: Mapping[str, object], variant: str,
                    scenario: Run) -> dict[str, np.ndarray]:
    # The HIL plant, set by set: each contact state's exact steps (truck_drivetrain.plant); the
    # modes reported are those of the linear part with the play closed.
    from .plant import Plant
    v, _ = _as_batch(linear)
    P = max([np.shape(c)[0] for c in values.values() if isinstance(c, np.ndarray) and c.ndim] or [1])
    R, h, spr = scenario.n_records, scenario.step, scenario.steps_per_record
    rec = np.empty((R, P))
    for p in range(P):
        one = {k: (col[p] if isinstance(col, np.ndarray) and col.ndim else col) for k, col in values.items()}
        params = Params.from_mapping(one)   # a whole float for a count is the int it is
        model = DrivetrainModel(params, variant)
        plant = Plant(model, h)
        profile = scenario.torque_input(params)
        m0 = float(profile(0.0))
        plant.reset(plant.equilibrium(m0, 0.0), m0)
        t_steps = np.arange(R * spr) * h
        b = plant.run(profile(t_steps + h * 1e-6), spr)
        rec[:, p] = model.acceleration(b.states[:, :2 * model.n], b.torque_applied)
    ss = System(variant, v)
    lam, V = np.linalg.eig(ss.A)
    M = ss.M
    if len(lam) != P:   # only plant parameters swept: one linear part for every set
        lam, V, M = (np.repeat(a, P, axis=0) for a in (lam, V, M))
    return {'records': rec, 'column': np.arange(P), 'modal': np.zeros(P, bool), 'lam': lam, 'V': V, 'M': M}


# ----------------------------------------------------------------------------------------------
# Summaries
# ----------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _weighting(fs: float):
    # the Wd filter of comfort.ComfortMeter at fs (its design is a fit: do it once per rate)
    from .comfort import ComfortMeter
    meter = ComfortMeter(fs)
    return (np.ascontiguousarray(meter.sos), np.ascontiguousarray(meter._zi_unit), int(meter.n_window))


def _summaries(records: np.ndarray, fs: float, column: np.ndarray | None = None) -> dict[str, np.ndarray]:
    # peak, r.m.s. and comfort metrics of every column of a records-major (R, W) array,
    # then of the columns ``column`` (one per variant)
    W = records.shape[1]
    sos, zi, nw = _weighting(float(fs))
    out = {k: np.empty(W) for k in ('peak', 'rms', 'a_w', 'vdv', 'mtvv')}
    _summarise(np.ascontiguousarray(records), sos, zi, nw, float(fs), out['peak'], out['rms'], out['a_w'],
               out['vdv'], out['mtvv'])
    return out if column is None else {k: x[column] for k, x in out.items()}


def comfort_hook(fs: float) -> Callable | None:
    """A function A (P, R) m/s² at fs Hz -> dict of ISO 2631-1 metric arrays (P,), or None.

    The weighting is :class:`truck_drivetrain.comfort.ComfortMeter`'s Wd
    filter (designed once per rate), run over all P records together in a
    compiled loop, starting in steady state on each record's first sample as
    the meter does; a_w, VDV and MTVV follow the meter's definitions (tested
    equal to ``comfort.metrics`` per record). None without the comfort module.
    """
    try:
        _weighting(float(fs))
    except ImportError:
        return None

    def measure(A):
        m = _summaries(np.asarray(A, float).T, fs)
        return {'a_w': m['a_w'], 'vdv': m['vdv'], 'mtvv': m['mtvv']}
    return measure


def mode_summary(lam: np.ndarray, V: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(lowest f Hz, its ζ, clutch-mode f Hz, its ζ) of each of P variants, (P, 4).

    ``lam`` (P, 2n) and ``V`` (P, 2n, 2n) are the eigenvalues (1/s) and
    eigenvectors of A, ``M`` (P, n, n) the mass matrices (kg·m²). Lowest:
    the lowest-frequency oscillatory mode (rigid-body and real poles
    excluded). Clutch mode: the oscillatory mode with the largest share of
    its kinetic energy in the flywheel (q1), J1|q1|² / Σ J_i|q_i|². NaN for
    a variant without an oscillatory mode.
    """
    n = M.shape[1]
    absl = np.abs(lam)
    scale = np.max(absl, axis=1, keepdims=True)
    osc = lam.imag > 1e-9 * scale
    with np.errstate(divide='ignore', invalid='ignore'):
        f = absl / (2 * np.pi)
        zeta = -lam.real / absl
        J = np.diagonal(M, axis1=1, axis2=2).real
        shapes = np.abs(V[:, :n, :]) ** 2 * J[:, :, None]
        share = shapes[:, 0, :] / np.sum(shapes, axis=1)
    lo = np.argmin(np.where(osc, f, np.inf), axis=1)[:, None]
    cl = np.argmax(np.where(osc, share, -np.inf), axis=1)[:, None]
    out = np.stack([np.take_along_axis(f, lo, 1)[:, 0], np.take_along_axis(zeta, lo, 1)[:, 0],
                    np.take_along_axis(f, cl, 1)[:, 0], np.take_along_axis(zeta, cl, 1)[:, 0]], axis=1)
    out[~osc.any(axis=1)] = np.nan
    return out


def _with_parameter(values: Mapping[str, float], name: str) -> Mapping[str, float]:
    # c_u by eq 9 when it is not set directly, so that it can be differentiated by
    if name == 'c_u' and 'c_u' not in values:
        values = dict(values, c_u=c_u(values))
    return values


def check_columns(columns: Mapping[str, np.ndarray], base: Mapping[str, float]) -> dict[str, np.ndarray]:
    """Validate swept columns (name -> values, SI) as Params validates one value; returns float arrays.

    Every constraint on one parameter is an interval, so a column's smallest
    and largest values decide; the error names the first variant that breaks
    it. M_emin <= M_emax is checked variant by variant against ``base``.
    """
    cols: dict[str, np.ndarray] = {}
    P = None
    for name, col in columns.items():
        if name not in known_parameters():
            raise ParameterError(f"unknown parameter '{name}'; known parameters: {', '.join(known_parameters())}")
        try:
            arr = np.asarray(col, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"parameter '{name}': values {col!r} are not numbers") from None
        if arr.ndim != 1:
            raise ParameterError(f"parameter '{name}': {arr.ndim}-d values; expected one value per variant")
        if P is not None and arr.size != P:
            raise ParameterError(f"parameter '{name}' has {arr.size} values, the others {P}; expected one per variant")
        P = arr.size
        if arr.size:
            try:
                for extreme in (np.min(arr), np.max(arr)):      # nan propagates into the min
                    check_value(name, float(extreme))
            except ParameterError:
                for k, x in enumerate(arr):
                    try:
                        check_value(name, float(x))
                    except ParameterError as exc:
                        raise ParameterError(f'variant {k}: {exc}') from None
                raise
        cols[name] = arr
    _check_relations(base, cols)
    return cols


def run_batch(columns: Mapping[str, np.ndarray], base: Mapping[str, float] | None = None,
              run: Run | None = None, sensitivity: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Simulate and summarise one batch of variants (the unit of work of a Dask task).

    Parameters
    ----------
    columns : mapping name -> array (P,)
        The swept parameters of each variant (SI).
    base : mapping, optional
        Every other parameter (default Table 1); ``Params.as_dict()`` form.
    run : Run, default the paper's (``Run()``)
        Model variant, manoeuvre, duration, step and rate.
    sensitivity : sequence of str
        Parameters p for which to add ``max_abs_S_<p>`` (max_t |∂a/∂p|, in
        :func:`~truck_drivetrain.sensitivity.sensitivity_unit` of p) and
        ``max_abs_S_<p>_normalised`` ((p/max|a|)·max_t |∂a/∂p|, dimensionless).

    Returns
    -------
    dict name -> array (P,): the columns of :data:`OUTPUT_COLUMNS` and the
    sensitivity columns.
    """
    scenario = _run_for(run)
    variant = scenario.model
    base_values = (Params.from_mapping(base) if base is not None else Params()).as_dict()
    cols = check_columns(columns, base_values)
    if not cols or not len(next(iter(cols.values()))):
        raise ParameterError('no variants in the batch; expected at least one')
    if _check_model(cols, base_values, variant):
        _refuse_mode_changes(cols, base_values, scenario)
    elif scenario.inputs:
        scenario.element_inputs((), 0)   # no clutch or gearbox reads them: refused, named
    values = dict(base_values)
    values.update(cols)
    with single_threaded_blas():
        res = _simulate(values, variant, scenario)
    out: dict[str, np.ndarray] = {}
    modes = mode_summary(res['lam'], res['V'], res['M'])
    out['lowest_mode_hz'], out['lowest_mode_damping'] = modes[:, 0], modes[:, 1]
    out['clutch_mode_hz'], out['clutch_mode_damping'] = modes[:, 2], modes[:, 3]
    m = _summaries(res['records'], scenario.rate, res['column'])
    out['peak_abs_a_mps2'] = m['peak']
    out['rms_a_mps2'] = m['rms']
    out['a_w_mps2'], out['vdv_mps175'], out['mtvv_mps2'] = m['a_w'], m['vdv'], m['mtvv']
    out['modal'] = res['modal'].astype(np.int64)
    if sensitivity:
        P = len(next(iter(cols.values())))
        sets = [{**base_values, **{k: float(c[i]) for k, c in cols.items()}} for i in range(P)]
        for p in sensitivity:
            lanes = [(_with_parameter(s, p), p) for s in sets]
            a_s, S = simulate_sensitivity(lanes, scenario)
            raw = np.max(np.abs(S), axis=1)
            pv = np.array([s[p] for s, _ in lanes])
            amax = np.max(np.abs(a_s), axis=1)
            out[f'max_abs_S_{p}'] = raw
            with np.errstate(divide='ignore', invalid='ignore'):
                out[f'max_abs_S_{p}_normalised'] = np.where(amax > 0, np.abs(pv) / amax * raw, np.nan)
    return out


# ----------------------------------------------------------------------------------------------
# Running a sweep: in-process or on a Dask cluster
# ----------------------------------------------------------------------------------------------

class TextProgress:
    """A progress bar on stderr: redrawn in place on a terminal, a line per 10 % otherwise."""

    def __init__(self, total: int, label: str = 'variants', stream=None, enabled: bool = True):
        self.total, self.label = total, label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and total > 0
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self.t0 = time.perf_counter()
        self.done = 0
        self._last_decile = -1
        self._lock = threading.Lock()     # batches may finish on several threads

    def update(self, n: int) -> None:
        with self._lock:
            self._update(n)

    def _update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        frac = self.done / self.total
        rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
        if self.tty:
            bar = '#' * int(30 * frac)
            self.stream.write(f'\r[{bar:<30}] {100 * frac:5.1f} %  {self.done}/{self.total} {self.label}'
                              f'  {rate:,.0f}/s')
            if self.done >= self.total:
                self.stream.write('\n')
        elif int(10 * frac) > self._last_decile:
            self._last_decile = int(10 * frac)
            self.stream.write(f'{100 * frac:.0f} % ({self.done}/{self.total} {self.label}, {rate:,.0f}/s)\n')
        self.stream.flush()


def _batches(columns: Mapping[str, np.ndarray], batch_size: int) -> list[dict[str, np.ndarray]]:
    P = len(next(iter(columns.values())))
    return [{k: np.asarray(v[s:s + batch_size]) for k, v in columns.items()} for s in range(0, P, batch_size)]


def local_cluster(n_workers: int):
    """A dask.distributed LocalCluster of ``n_workers`` processes, one thread each."""
    import logging

    from distributed import LocalCluster
    # ':0': its HTTP endpoint on a free port, not 8787 (another user's cluster may hold it)
    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=':0',
                        silence_logs=logging.WARNING)


def run_sweep(columns: Mapping[str, np.ndarray], *, params: Params | None = None, run: Run | None = None,
              sensitivity: Sequence[str] = (), batch_size: int = 256,
              client=None, threads: int = 1, progress: bool | TextProgress = False) -> dict[str, np.ndarray]:
    """Run every variant of ``columns`` (see :func:`design`) and return the result table.

    Parameters
    ----------
    columns : mapping name -> array (P,), SI
    params : Params
        The values of every parameter not swept (default Table 1).
    run : Run, default the paper's (``Run()``)
        Model variant, manoeuvre, duration, step and rate.
    sensitivity : sequence of str
        Add max_t |∂a/∂p| columns for these parameters (see :func:`run_batch`).
    client : distributed.Client, optional
        Map the batches over this cluster; in-process when None.
    threads : int
        In-process only: run this many batches at once, on threads (the
        compiled loops and LAPACK release the GIL, so that they use as many
        cores). The table is the same for any number of threads.
    batch_size : int
        Variants per batch (per Dask task or thread).
    progress : bool or TextProgress
        Show progress on stderr (with a Client on a terminal: dask's own bar).

    Returns
    -------
    dict name -> array (P,): ``variant`` (row index), the swept parameters,
    then :func:`run_batch`'s columns, in the design's order.
    """
    run = _run_for(run)
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ParameterError(f'batch size = {batch_size!r}; expected a whole number >= 1')
    for p in sensitivity:
        if p not in _known_linear():
            raise ParameterError(f"sensitivity to unknown parameter '{p}'; known parameters: "
                                 f"{', '.join(known_parameters())}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ParameterError(f'threads = {threads!r}; expected a whole number >= 1')
    if not columns or not len(next(iter(columns.values()))):
        raise ParameterError('no variants to run')
    params = params or Params()
    base = params.as_dict()
    columns = check_columns(columns, base)     # bad input is refused before any batch starts
    if _check_model(columns, base, run.model):   # before any batch: each row with a clutch or gearbox
        _refuse_mode_changes(columns, base, run)
    elif run.inputs:
        run.element_inputs((), 0)
    batches = _batches(columns, batch_size)
    P = sum(len(next(iter(b.values()))) for b in batches)
    bar = progress if isinstance(progress, TextProgress) else TextProgress(P, enabled=bool(progress))
    kwargs = dict(base=base, run=run, sensitivity=tuple(sensitivity))
    if client is None and threads == 1:
        results = []
        for b in batches:
            results.append(run_batch(b, **kwargs))
            bar.update(len(next(iter(b.values()))))
    elif client is None:
        from concurrent.futures import ThreadPoolExecutor

        def one(b):
            r = run_batch(b, **kwargs)
            bar.update(len(next(iter(b.values()))))
            return r
        # one BLAS thread for the whole pool: the batches' own limits then nest inside it
        with single_threaded_blas(), ThreadPoolExecutor(max_workers=threads) as pool:
            results = list(pool.map(one, batches))
    else:
        from distributed import as_completed
        futures = client.map(run_batch, batches, pure=False, **kwargs)
        sizes = {f.key: len(next(iter(b.values()))) for f, b in zip(futures, batches)}
        if bar.enabled and bar.tty and sys.stdout.isatty():
            from distributed import progress as dask_progress
            dask_progress(futures)
        else:
            for f in as_completed(futures):
                bar.update(sizes[f.key])
        results = client.gather(futures)
    table: dict[str, np.ndarray] = {'variant': np.arange(P)}
    for k, v in columns.items():
        table[k] = np.asarray(v, float)
    for key in results[0]:
        table[key] = np.concatenate([r[key] for r in results])
    return table


def column_units(table: Mapping[str, np.ndarray]) -> dict[str, str]:
    """The unit of every column of a result table."""
    from .sensitivity import sensitivity_unit
    units = {}
    for k in table:
        if k == 'variant':
            units[k] = '-'
        elif k in OUTPUT_UNITS:
            units[k] = OUTPUT_UNITS[k]
        elif k.startswith('max_abs_S_'):
            p = k[len('max_abs_S_'):]
            units[k] = '-' if p.endswith('_normalised') else sensitivity_unit(p)
        else:
            units[k] = parameter_unit(k)
    return units


def write_results(table: Mapping[str, np.ndarray], path: str | Path, metadata: Mapping[str, str] | None = None
                  ) -> Path:
    """Write the result ``table`` to ``path``: ``.csv`` (full precision) or ``.parquet``.

    Parquet (pyarrow) carries each column's unit and ``metadata`` in the file's metadata.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in ('.csv', '.parquet'):
        raise ParameterError(f'output {path}: expected a .csv or .parquet file name')
    if path.parent and not path.parent.exists():
        raise FileNotFoundError(f'output directory {path.parent} does not exist')
    units = column_units(table)
    if suffix == '.csv':
        keys = list(table)
        cols = [np.asarray(table[k]) for k in keys]
        with path.open('w', newline='') as fh:
            w = csv.writer(fh)
            w.writerow(keys)
            for i in range(len(cols[0]) if cols else 0):
                w.writerow([repr(float(c[i])) if c.dtype.kind == 'f' else int(c[i]) for c in cols])
        return path
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ParameterError(f'output {path}: writing Parquet needs pyarrow (pip install pyarrow); '
                             'or write .csv') from None
    meta = {f'unit:{k}': v for k, v in units.items()}
    meta.update(metadata or {})
    tbl = pa.table({k: np.asarray(v) for k, v in table.items()})
    tbl = tbl.replace_schema_metadata({k.encode(): str(v).encode() for k, v in meta.items()})
    pq.write_table(tbl, path)
    return path
