"""The one zero-order-hold discretisation of the package (batched).

Every exact step (the integrators, the hybrid engine's mode combinations,
sensitivity, the sweep's dense path, the comfort controller's loop
analysis, the sampled FRF) comes from :func:`zoh`: the input u held
constant over a step h,

    x_{k+1} = Ad x_k + Bd u_k,   Ad = e^{Ah},   Bd = ∫_0^h e^{As} ds B,

computed as Van Loan's block exponential expm([[A, B], [0, 0]]·h) =
[[Ad, Bd], [0, I]], exact for the linear dynamics at any step
(scipy.signal.cont2discrete's 'zoh' method). A leading batch axis
(A (..., n, n), B (..., n, m)) is discretised set by set; complex matrices
(a complex-step derivative) pass through.

One exception, on purpose: the sweep's modal fast path
(:func:`truck_drivetrain.sweep.modal_batch`) forms the same hold from the
eigen-decomposition of A (e^{λh} and (e^{λh} − 1)/λ per mode, with expm1),
which is what makes thousands of lanes cheap; it is checked against
:func:`zoh`'s dense map and falls back to it when the modal basis is
ill-conditioned.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ['zoh']


def zoh(A, B, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Ad (..., n, n) and Bd (..., n, m) of x' = A x + B u with u held over a step h (s)."""
    A = np.asarray(A)
    B = np.asarray(B)
    if B.ndim == A.ndim - 1:  # one input column given as a vector
        Ad, Bd = zoh(A, B[..., None], h)
        return Ad, Bd[..., 0]
    n, m = A.shape[-1], B.shape[-1]
    aug = np.zeros(A.shape[:-2] + (n + m, n + m), np.result_type(A, B))
    aug[..., :n, :n] = A
    aug[..., :n, n:] = B
    e = scipy.linalg.expm(aug * h)
    return e[..., :n, :n].copy(), e[..., :n, n:].copy()
