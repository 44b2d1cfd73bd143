"""Fixed-step (and adaptive) time integration of a :class:`~truck_drivetrain.model.DrivetrainModel`.

Three methods behind one interface (:class:`Integrator`):

``exact``
    Zero-order hold of the linear part by the matrix exponential: over a step
    h, ``x_{k+1} = e^{Ah} x_k + ∫_0^h e^{As} ds B u_k`` with u = [M_e, Q11(x_k)],
    i.e. the engine torque and the resistance torque held over the step. Exact
    for the linear dynamics at any step; the default.
``rk4``
    The classical 4th-order Runge-Kutta method (resistance evaluated at every stage).
``kutta-merson``
    The paper's method: 5 stages, 4th order, with Merson's embedded error
    estimate ``(2k1 - 9k3 + 8k4 - k5)/30``. Fixed-step for real time;
    :func:`simulate_adaptive` runs it with step-size control offline.

Explicit steps are checked against the model's poles before any run
(:func:`largest_stable_step`): a step that would blow up is refused, naming
the largest stable one.
"""
from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from .discretize import zoh
from .errors import TruckDrivetrainError
from .model import DrivetrainModel
from .params import ParameterError
from .model.elements import njit as _njit, q11 as _q11

__all__ = ['METHODS', 'Integrator', 'UnstableStepError', 'largest_stable_step',
           'stability_function', 'simulate_adaptive', 'resistance_coefficients']

METHODS = ('exact', 'rk4', 'kutta-merson')

# Butcher tableaux (a, b) of the explicit methods; used for the step and the stability check.
_TABLEAU = {
    'rk4': (np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1, 0]], float),
            np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6])),
    'kutta-merson': (np.array([[0, 0, 0, 0, 0],
                               [1 / 3, 0, 0, 0, 0],
                               [1 / 6, 1 / 6, 0, 0, 0],
                               [1 / 8, 0, 3 / 8, 0, 0],
                               [1 / 2, 0, -3 / 2, 2, 0]], float),
                     np.array([1 / 6, 0, 0, 2 / 3, 1 / 6])),
}
# Merson's error estimate weights on k1..k5 (times h): E = (2k1 - 9k3 + 8k4 - k5)/30.
_MERSON_ERROR = np.array([2.0, 0.0, -9.0, 8.0, -1.0]) / 30.0


class UnstableStepError(TruckDrivetrainError, ValueError):
    """An explicit integrator step the model's fastest poles make unstable."""


def stability_function(method: str, z):
    """R(z) of an explicit method: one step of y' = λy multiplies y by R(hλ)."""
    if method == 'exact':
        return np.exp(z)
    a, b = _TABLEAU[method]
    z = np.asarray(z, dtype=complex)
    s = len(b)
    # R(z) = 1 + z bᵀ (I - zA)⁻¹ 1, expanded as a polynomial since A is strictly lower.
    out = np.ones_like(z)
    term = np.ones(s)
    for power in range(1, s + 1):
        coef = b @ term
        out = out + coef * z ** power
        term = a @ term
    return out


def largest_stable_step(model: DrivetrainModel, method: str) -> float:
    """The largest fixed step (s) for which ``method`` is stable on ``model``'s poles.

    ``inf`` for ``exact``. Stability: |R(hλ)| <= 1 for every pole λ of A.
    """
    if method not in METHODS:
        raise ParameterError(f"unknown integrator '{method}'; expected one of {METHODS}")
    if method == 'exact':
        return math.inf
    lam = model.poles()
    lam = lam[np.abs(lam) > 1e-6 * np.max(np.abs(lam))]

    def stable(h):
        return np.max(np.abs(stability_function(method, h * lam))) <= 1.0 + 1e-12

    lo, hi = 0.0, 10.0 / np.max(np.abs(lam))
    while stable(hi):  # pragma: no cover - the stability regions are bounded
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def resistance_coefficients(model: DrivetrainModel) -> np.ndarray:
    """Packed constants of Q11 for the compiled loops (the model's Resistance element)."""
    return model.rc


@_njit
def _run_exact(Ad, Bd, rc, x, torque, steps_per_record, out):
    """Advance len(out) records; out[r] is the state at the start of record r."""
    n2 = x.shape[0]
    y = np.empty(n2)
    k = 0
    for r in range(out.shape[0]):
        for i in range(n2):
            out[r, i] = x[i]
        for _ in range(steps_per_record):
            me = torque[k]
            q = _q11(x, rc)
            for i in range(n2):
                acc = Bd[i, 0] * me + Bd[i, 1] * q
                for j in range(n2):
                    acc += Ad[i, j] * x[j]
                y[i] = acc
            for i in range(n2):
                x[i] = y[i]
            k += 1
    return x


@_njit
def _deriv(A, B, rc, x, me, out):
    # The same sums as _run_exact's step, which keeps them inline: a shared helper, even
    # inlined by numba, made the exact loop 1.6x slower (bench: thread time per step).
    n2 = x.shape[0]
    q = _q11(x, rc)
    for i in range(n2):
        acc = B[i, 0] * me + B[i, 1] * q
        for j in range(n2):
            acc += A[i, j] * x[j]
        out[i] = acc


@_njit
def _run_rk(A, B, rc, a_tab, b_tab, h, x, torque, steps_per_record, out):
    n2 = x.shape[0]
    s = b_tab.shape[0]
    ks = np.empty((s, n2))
    stage = np.empty(n2)
    k = 0
    for r in range(out.shape[0]):
        for i in range(n2):
            out[r, i] = x[i]
        for _ in range(steps_per_record):
            me = torque[k]
            for st in range(s):
                for i in range(n2):
                    acc = x[i]
                    for m in range(st):
                        acc += h * a_tab[st, m] * ks[m, i]
                    stage[i] = acc
                _deriv(A, B, rc, stage, me, ks[st])
            for i in range(n2):
                acc = x[i]
                for st in range(s):
                    acc += h * b_tab[st] * ks[st, i]
                x[i] = acc
            k += 1
    return x


def _refuse_plant(model: DrivetrainModel, who: str) -> None:
    # the HIL plant's backlash and engine dynamics are stepped by truck_drivetrain.plant.Plant
    model.system.require_linear(who, 'the HIL plant is stepped by truck_drivetrain.plant.Plant')


class Integrator:
    """One fixed step of ``method`` for ``model``; the engine torque is held over a step.

    Parameters
    ----------
    model : DrivetrainModel
    method : {'exact', 'rk4', 'kutta-merson'}
    step : float
        Fixed step h, s. An explicit method with h above :func:`largest_stable_step`
        raises :class:`UnstableStepError`.

    Examples
    --------
    >>> from truck_drivetrain.model import DrivetrainModel
    >>> m = DrivetrainModel()
    >>> integ = Integrator(m, 'exact', 0.001)
    >>> x = m.equilibrium(150.0)
    >>> x = integ.step(x, 825.0)        # one millisecond of the tip-in
    """

    def __init__(self, model: DrivetrainModel, method: str = 'exact', step: float = 0.001):
        if method not in METHODS:
            raise ParameterError(f"unknown integrator '{method}'; expected one of {', '.join(METHODS)}")
        if not (isinstance(step, (int, float)) and math.isfinite(step) and step > 0):
            raise ParameterError(f'integrator step = {step!r}; expected a positive number of seconds')
        _refuse_plant(model, 'Integrator')
        self.model, self.method, self.h = model, method, float(step)
        h_max = largest_stable_step(model, method)
        if self.h > h_max:
            raise UnstableStepError(
                f"integrator '{method}' with step {self.h:g} s is unstable for the '{model.variant}' "
                f"model (fastest pole {np.max(np.abs(model.poles())) / (2 * np.pi):.0f} Hz); the "
                f"largest stable step is {h_max * 1e3:.4g} ms (or use 'exact', stable at any step)")
        self._rc = resistance_coefficients(model)
        if method == 'exact':
            self.Ad, self.Bd = zoh(model.A, model.B, self.h)
        else:
            self._a, self._b = _TABLEAU[method]

    def _f(self, x, M_e):
        return self.model.A @ x + self.model.B @ np.array([M_e, _q11(x, self._rc)])

    def step(self, x, M_e: float) -> np.ndarray:
        """The state one step h after x, with M_e (N·m) held over the step."""
        if self.method == 'exact':
            return self.Ad @ x + self.Bd @ np.array([M_e, _q11(x, self._rc)])
        ks = self._stages(x, M_e)
        return x + self.h * (self._b @ ks)

    def _stages(self, x, M_e):
        a, h = self._a, self.h
        ks = np.empty((len(self._b), x.shape[0]))
        for s in range(len(self._b)):
            ks[s] = self._f(x + h * (a[s, :s] @ ks[:s]), M_e)
        return ks

    def step_with_error(self, x, M_e: float):
        """Kutta-Merson step and Merson's estimate of its local error (same units as x)."""
        if self.method != 'kutta-merson':
            raise ValueError(f"an error estimate needs 'kutta-merson', not '{self.method}'")
        ks = self._stages(x, M_e)
        return x + self.h * (self._b @ ks), self.h * (_MERSON_ERROR @ ks)

    def run(self, x0, torque_per_step, steps_per_record: int, block_records: int = 1000
            ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Advance through ``torque_per_step`` (N·m, one value per step), in blocks.

        Yields ``(states, torque)`` per block: the state at the start of every
        ``steps_per_record``-th step and the torque applied from it, so memory
        stays flat whatever the duration. The compiled loop does the work.
        """
        torque_per_step = np.ascontiguousarray(torque_per_step, dtype=float)
        n_steps = torque_per_step.shape[0]
        if n_steps % steps_per_record:
            raise ValueError(f'{n_steps} steps is not a whole number of records of {steps_per_record}')
        n_rec = n_steps // steps_per_record
        x = np.array(x0, dtype=float, copy=True)
        for start in range(0, n_rec, block_records):
            count = min(block_records, n_rec - start)
            out = np.empty((count, x.shape[0]))
            seg = torque_per_step[start * steps_per_record:(start + count) * steps_per_record]
            x = self._kernel(x, seg, steps_per_record, out)
            self.final_state = x  # the state after the block, for a caller that resumes
            yield out, seg[::steps_per_record].copy()


    def advance(self, x0, torque_per_step, steps_per_record: int, out: np.ndarray | None = None
                ) -> np.ndarray:
        """The state after ``torque_per_step`` (one record of steps) from x0, as a new array.

        The compiled loop of :meth:`run` for one record, without its generator
        and copies: a node's tick. ``out`` (1, 2n), if given, is scratch space
        reused between calls. ``torque_per_step`` must be float64, contiguous.
        """
        x = np.array(x0, dtype=float, copy=True)
        if out is None:
            out = np.empty((1, x.shape[0]))
        return self._kernel(x, torque_per_step, steps_per_record, out)

    def _kernel(self, x, torque_per_step, steps_per_record: int, out) -> np.ndarray:
        """The compiled loop of this method: x (changed in place) through the steps; records into out."""
        if self.method == 'exact':
            return _run_exact(self.Ad, self.Bd, self._rc, x, torque_per_step, steps_per_record, out)
        return _run_rk(self.model.A, self.model.B, self._rc, self._a, self._b, self.h, x,
                       torque_per_step, steps_per_record, out)


def simulate_adaptive(model: DrivetrainModel, x0, torque_at, t_records, *, rtol: float = 1e-8,
                      atol: float = 1e-12, h0: float = 0.01, breakpoints=()):
    """Kutta-Merson with step-size control (offline), states at ``t_records`` (s).

    Starts from state ``x0`` of ``model``; ``torque_at(t)`` gives M_e (N·m)
    at time t; the step never crosses a record time or one of the
    ``breakpoints`` (torque discontinuities, s), so steps stay exact there.
    The paper started from h0 = 0.01 s. Merson's estimate is compared with
    ``atol + rtol·|x|`` per component; a step is halved on failure and doubled
    when the error is below 1/32 of the tolerance.

    Returns
    -------
    states : ndarray (len(t_records), 2n)
    stats : dict with 'steps', 'rejected', 'h_min', 'h_max'
    """
    _refuse_plant(model, 'adaptive stepping')
    t_records = np.asarray(t_records, float)
    integ = Integrator.__new__(Integrator)
    integ.model, integ.method, integ.h = model, 'kutta-merson', h0
    integ._rc = resistance_coefficients(model)
    integ._a, integ._b = _TABLEAU['kutta-merson']
    h_cap = largest_stable_step(model, 'kutta-merson')
    marks = np.unique(np.concatenate([t_records, np.asarray(breakpoints, float)]))
    out = np.empty((len(t_records), 2 * model.n))
    x = np.array(x0, float)
    t, h = float(marks[0]), min(h0, h_cap)
    stats = {'steps': 0, 'rejected': 0, 'h_min': math.inf, 'h_max': 0.0}
    rec = 0
    for mark in marks:
        while t < mark - 1e-12:
            hs = min(h, mark - t)
            integ.h = hs
            me = torque_at(t)
            x_new, err = integ.step_with_error(x, me)
            tol = atol + rtol * np.maximum(np.abs(x), np.abs(x_new))
            ratio = np.max(np.abs(err) / tol)
            if ratio > 1.0 and hs > 1e-9:
                h = hs / 2
                stats['rejected'] += 1
                continue
            x, t = x_new, t + hs
            stats['steps'] += 1
            stats['h_min'] = min(stats['h_min'], hs)
            stats['h_max'] = max(stats['h_max'], hs)
            if ratio < 1 / 32 and hs == h:
                h = min(2 * h, h_cap)
        while rec < len(t_records) and abs(t_records[rec] - t) < 1e-9:
            out[rec] = x
            rec += 1
    return out, stats
