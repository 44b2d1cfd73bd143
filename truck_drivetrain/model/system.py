"""The assembled drivetrain: a variant laid out for a batch of parameter sets.

:class:`System` assembles any :class:`~truck_drivetrain.model.variants.Variant`
from a mapping of parameter values, each a number, a complex number (a
complex-step derivative passes through) or an array (P,) for a batch of P
sets (a sweep); one set is a batch of one. Every array carries the batch as
its leading axis::

    M q'' + C q' + K q = F u,   u = [M_e, Q11(v)],   v = r_d·q_wheel'
    x = [q, q'],  x' = A x + B u,  a = C_a x + D_a u  (eq 20: a = r_d·q_wheel'')

Each spring-damper element adds k·a·aᵀ to K and b·a·aᵀ to C (energy
½k(aᵀq)², dissipation ½b(aᵀq')²), so K and C are symmetric by
construction; the resistance is the one nonlinear term, kept out of (A, B)
as the second input.

:class:`DrivetrainModel` is the one-set view every single-run runner uses
(the offline run, the node's stepper, the comfort controller's design, the
FMU): the same arrays with the batch axis taken off, plus outputs (a, shaft
torques, energy), the starting equilibrium, modes and the analytic FRF.

Units: rad, rad/s, N·m, N·m/rad, N·m·s/rad, kg·m², m, kg, s.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Mapping

import numpy as np

from ..params import Params
from .elements import DeadZone, FrictionClutch, ModelError
from .variants import Variant, get

__all__ = ['System', 'DrivetrainModel', 'Mode', 'modes_of', 'plant_matrices']


def _batch(values: Mapping[str, Any]) -> tuple[int, type]:
    # the engine map's lists (tuples) are not batch columns
    sizes = {np.shape(v)[0] for v in values.values() if np.ndim(v) and not isinstance(v, (tuple, list))}
    if len(sizes) > 1:
        raise ModelError(f'parameter columns of different lengths {sorted(sizes)}; expected one length')
    cplx = any(isinstance(x, (complex, np.complexfloating)) or
               (isinstance(x, np.ndarray) and np.iscomplexobj(x)) for x in values.values())
    return (sizes.pop() if sizes else 1), (complex if cplx else float)


def _per_set(x, P: int, dtype) -> np.ndarray:
    # a value per batch member, (P,)
    return np.broadcast_to(np.asarray(x, dtype), (P,))


class System:
    """A variant assembled for P parameter sets; every array has the batch as its first axis.

    Parameters
    ----------
    variant : str or Variant
        'paper', 'series', a registered name, 'package.module:NAME', or a Variant.
    values : mapping
        Parameter name -> value (SI): numbers, complex numbers, or arrays (P,).
        A 'c_u' entry overrides eq 9.

    Attributes
    ----------
    variant : Variant
    joints : tuple of str; n : int; P : int
    wheel, engine : int
        Indices of the wheel and engine coordinates.
    M, C, K : ndarray (P, n, n)
        Inertia kg·m², damping N·m·s/rad, stiffness N·m/rad.
    F : ndarray (P, n, 2)
        Column 0 carries M_e to the engine joint, column 1 Q11 to the wheel.
    A : ndarray (P, 2n, 2n); B : ndarray (P, 2n, 2)
    C_a : ndarray (P, 2n); D_a : ndarray (P, 2)
        a = C_a·x + D_a·u, m/s².
    rc : ndarray (P, 8)
        The resistance's packed coefficients for the compiled kernels.
    kinematics : ndarray (P, n) or None
        The driveline turning as one body, rad per rad of the engine joint.
    rigid_mode : ndarray (P, n) or None
        The kinematics of a variant that rolls (its rigid-body mode); None
        for one tied to ground.
    S : ndarray (P, n_out, n)
        Shaft torques (N·m, drive positive) = S·q, one row per output element.
    outputs : tuple of str
        Names of the rows of S.
    """

    def __init__(self, variant: str | Variant, values: Mapping[str, Any]):
        self.variant = var = get(variant)
        values = dict(values)
        P, dtype = _batch(values)
        try:
            layout = var.build(values)
        except KeyError as exc:
            raise ModelError(f"variant '{var.name}' needs parameter {exc}, which the value set lacks") from None
        joints = tuple(layout.joints) if layout.joints is not None else var.joints
        n = len(joints)
        if len(layout.inertias) != n:
            raise ModelError(f"variant '{var.name}': {len(layout.inertias)} inertias for {n} joints")
        self.values, self.layout, self.joints, self.n, self.P, self.dtype = values, layout, joints, n, P, dtype
        ix = {j: k for k, j in enumerate(joints)}
        self.wheel, self.engine = ix[var.wheel], ix[var.engine]
        #: The shifting gearbox (model.gearbox.Gearbox), None for fixed ratios.
        self.gearbox = layout.gearbox

        def per(x):
            return x[:, None, None] if np.ndim(x) else x

        K = np.zeros((P, n, n), dtype)
        C = np.zeros((P, n, n), dtype)
        S_rows, names = [], []
        self.clutches = []     # (element, its slip combination a (n,)) of each FrictionClutch
        for el in layout.elements:
            if isinstance(el, FrictionClutch):   # no stiffness: it acts through the switching engine only
                ac = np.zeros(n)
                for joint, coef in el.coeffs:
                    if joint not in ix:
                        raise ModelError(f"clutch '{el.name}' acts on '{joint}', not a joint of '{var.name}' "
                                         f"{joints}")
                    ac[ix[joint]] = float(np.real(coef))
                self.clutches.append((el, ac))
                continue
            a = np.zeros((P, n), dtype)
            for joint, coef in el.coeffs:
                if joint not in ix:
                    raise ModelError(f"element '{el.name}' acts on '{joint}', not a joint of '{var.name}' {joints}")
                a[:, ix[joint]] = coef
            aa = a[:, :, None] * a[:, None, :]
            K[...] += per(el.stiffness) * aa
            C[...] += per(el.damping) * aa
            if el.output:
                S_rows.append(-(el.stiffness[:, None] if np.ndim(el.stiffness) else el.stiffness) * a)
                names.append(el.name)
        M = np.zeros((P, n, n), dtype)
        M[:, np.arange(n), np.arange(n)] = np.stack([_per_set(J, P, dtype) for J in layout.inertias], axis=1)
        F = np.zeros((P, n, 2), dtype)
        F[:, self.engine, 0] = 1.0
        F[:, self.wheel, 1] = 1.0
        self.M, self.C, self.K, self.F = M, C, K, F
        self.S = np.stack(S_rows, axis=1) if S_rows else np.zeros((P, 0, n), dtype)
        self.outputs = tuple(names)

        Minv = 1.0 / np.diagonal(M, axis1=1, axis2=2)
        A = np.zeros((P, 2 * n, 2 * n), dtype)
        A[:, :n, n:] = np.eye(n)
        A[:, n:, :n] = -Minv[:, :, None] * K
        A[:, n:, n:] = -Minv[:, :, None] * C
        B = np.zeros((P, 2 * n, 2), dtype)
        B[:, n:, :] = Minv[:, :, None] * F
        r_d = values['r_d']
        r_d = np.asarray(r_d)[:, None] if np.ndim(r_d) else r_d
        self.A, self.B = A, B
        self.C_a = r_d * A[:, n + self.wheel, :]
        self.D_a = r_d * B[:, n + self.wheel, :]
        self.resistance = layout.resistance
        self.rc = layout.resistance.coefficients(n + self.wheel, P)
        self.kinematics = (None if layout.kinematics is None else
                           np.stack([_per_set(p, P, dtype) for p in layout.kinematics], axis=1))
        if var.rolls and self.kinematics is None:
            raise ModelError(f"variant '{var.name}' rolls but its layout gives no kinematics (rigid-body mode)")
        self.rigid_mode = self.kinematics if var.rolls else None
        # The HIL plant: elements a purely linear runner cannot step (shared/MODEL.md "The HIL plant")
        self.engine_dynamics = layout.engine
        self.dead_zones = []    # (element, its coefficient vector a (n,)) of each DeadZone
        for el in layout.elements:
            if isinstance(el, DeadZone):
                a = np.zeros(n)
                for joint, coef in el.coeffs:
                    a[ix[joint]] = float(np.real(coef))
                self.dead_zones.append((el, a))
        nonlinear = [f"backlash {el.play:g} rad at '{el.name}'" for el, _ in self.dead_zones]
        nonlinear += [f"friction clutch '{el.name}'" for el, _ in self.clutches]
        if self.gearbox is not None:
            nonlinear.append(f'a {self.gearbox.n_gears}-speed gearbox')
        eng = layout.engine
        nonlinear += [f'{name} {val:g} s' for name, val in (('engine_lag', eng.lag), ('engine_delay', eng.delay))
                      if val > 0]
        if eng.has_map:
            nonlinear.append('an engine map')
        #: What the linear runners cannot take (empty: the model is A, B and the resistance alone).
        self.nonlinear = tuple(nonlinear)

    def require_linear(self, runner: str, hint: str = '') -> None:
        """Refuse, naming them, the plant elements ``runner`` does not step (ModelError, one line)."""
        if self.nonlinear:
            raise ModelError(f"{runner} takes the linear model only, not {' and '.join(self.nonlinear)}"
                             + (f'; {hint}' if hint else ''))

    def __len__(self) -> int:
        return self.P

    def poles(self) -> np.ndarray:
        """Eigenvalues of A, (P, 2n), 1/s."""
        return np.linalg.eigvals(self.A)

    def equilibrium(self, M_e0, v0: float = 0.0) -> np.ndarray:
        """The starting state under a constant engine torque M_e0 (N·m; scalar or (P,)), (P, 2n).

        Tied to ground: the static equilibrium K q = F u0, speeds zero (v0 must
        be 0). A driveline that rolls: the deflections of the steadily
        accelerating truck (every inertia accelerating along the rigid mode
        φ), wheel angle zero, every inertia turning with the vehicle speed v0
        (m/s). At rest the rolling resistance f·m·g·tanh(v/v_eps) is zero and
        appears as the truck starts to move, which rings the shuffle mode; a
        small rolling speed (v0 >> v_eps) starts without that transient.

        K is singular along φ for a rolling driveline. Real sets take the
        least-squares solution shifted to a zero wheel angle (the numbers the
        recordings have always had); complex sets (a complex step) solve the
        grounded system instead (wheel row and column removed: regular, and
        analytic in the parameters). The two agree to rounding.
        """
        v0 = float(v0)
        if not np.isfinite(v0):
            raise ModelError(f'initial speed = {v0!r} m/s; expected a finite number')
        P, n, w = self.P, self.n, self.wheel
        phi = self.rigid_mode
        if phi is None and v0 != 0.0:
            raise ModelError(f"initial speed = {v0:g} m/s: the '{self.variant.name}' model is tied to "
                             "ground and cannot roll; use the 'series' model or 0")
        x0 = np.zeros((P, 2 * n), np.result_type(self.dtype, np.asarray(M_e0)))
        r_d = self.values['r_d']
        if phi is not None:
            x0[:, n:] = phi * (v0 / np.reshape(r_d, (-1, 1)) if np.ndim(r_d) else v0 / r_d) / phi[:, w:w + 1]
        u = np.empty((P, 2), x0.dtype)
        u[:, 0] = M_e0
        speed = (np.asarray(r_d) if np.ndim(r_d) else r_d) * x0[:, n + w]
        u[:, 1] = self.resistance.torque(speed)
        load = np.einsum('pij,pj->pi', self.F, u)
        if phi is None:
            x0[:, :n] = np.linalg.solve(self.K, load[:, :, None])[:, :, 0]
            return x0
        if self.clutches:
            return self._locked_equilibrium(x0, load, phi, w)
        if x0.dtype != complex:
            for p in range(P):
                f, Mp = phi[p], self.M[p]
                alpha = (f @ load[p]) / (f @ Mp @ f)
                rhs = load[p] - Mp @ f * alpha
                q, *_ = np.linalg.lstsq(self.K[p], rhs, rcond=None)
                q -= f * q[w] / f[w]
                x0[p, :n] = q
            return x0
        Mphi = np.einsum('pij,pj->pi', self.M, phi)
        alpha = np.sum(phi * load, axis=1) / np.sum(phi * Mphi, axis=1)
        rhs = load - Mphi * alpha[:, None]
        keep = np.flatnonzero(np.arange(n) != w)
        x0[:, keep] = np.linalg.solve(self.K[:, keep[:, None], keep[None, :]], rhs[:, keep, None])[:, :, 0]
        return x0

    def _locked_equilibrium(self, x0, load, phi, w):
        """:meth:`equilibrium` of a rolling driveline with friction clutches: those whose two sides
        turn together in the rigid motion (a closed main clutch) held stuck, the others (a
        synchroniser across another ratio, a brake) carrying nothing.

        A clutch adds no stiffness, so K alone leaves its two sides apart and a least-squares
        solve would not put the torque through it: solve on the coordinates the locks leave,
        q = T·r with T the null space of the locked slip rows (the holding torques are the
        constraint forces, which do no work along T).
        """
        import scipy.linalg
        if np.iscomplexobj(x0) or np.iscomplexobj(load):
            raise ModelError('a complex-step equilibrium of a model with friction clutches is not offered; '
                             'use the locked model (model.locked)')
        n = self.n
        for p in range(self.P):
            f, Mp = np.real(phi[p]).astype(float), np.real(self.M[p]).astype(float)
            rows = [a for _, a in self.clutches if abs(a @ f) <= 1e-12 * np.linalg.norm(a) * np.linalg.norm(f)]
            T = scipy.linalg.null_space(np.array(rows)) if rows else np.eye(n)
            Kp = np.real(self.K[p]).astype(float)
            lp = np.real(load[p]).astype(float)
            alpha = (f @ lp) / (f @ Mp @ f)
            rhs = T.T @ (lp - Mp @ f * alpha)
            r, *_ = np.linalg.lstsq(T.T @ Kp @ T, rhs, rcond=None)
            q = T @ r
            q -= f * q[w] / f[w]
            x0[p, :n] = q
        return x0


@dataclass(frozen=True)
class Mode:
    """One mode of the linearised model (a pole pair, or one real pole)."""

    frequency_hz: float      #: natural frequency |λ|/2π, Hz
    damping_ratio: float     #: -Re λ / |λ|, dimensionless (1 for a real pole, 0 for a zero pole)
    shape: tuple[float, ...]  #: angle amplitudes per joint, largest = 1 (real part after phase alignment)
    kind: str                #: 'oscillatory', 'overdamped' or 'rigid-body'

    def as_dict(self, joints) -> dict:
        return {'frequency_hz': self.frequency_hz, 'damping_ratio': self.damping_ratio,
                'shape': list(self.shape), 'joints': list(joints), 'kind': self.kind}


def modes_of(A: np.ndarray, n: int, rigid_mode: np.ndarray | None = None) -> list[Mode]:
    """Natural frequencies, damping ratios and shapes of one state matrix A (2n, 2n), lowest first.

    ``n`` is the number of coordinates (the first n states are angles, whose
    amplitudes make the shape).

    A complex pole pair gives one oscillatory mode; each real pole gives an
    overdamped entry (damping ratio 1) or, at zero, a rigid-body entry
    (python-control's ``damp`` convention) whose shape is ``rigid_mode``
    where given.
    """
    lam, vec = np.linalg.eig(A)
    scale = np.max(np.abs(lam)) if lam.size else 1.0
    scale = scale if scale > 0 else 1.0   # every pole zero (free inertias, no springs): all rigid-body
    modes = []
    for k, l in enumerate(lam):
        wn = abs(l)
        shape = vec[:n, k]
        # A double zero pole (Jordan block) is perturbed by ~sqrt(eps)·|λ|max.
        if wn < 1e-6 * scale:
            kind, zeta, wn = 'rigid-body', 0.0, 0.0
            shape = rigid_mode if rigid_mode is not None else shape
        elif l.imag < -1e-9 * scale:
            continue  # the conjugate carries this pair
        elif abs(l.imag) <= 1e-9 * scale:
            kind, zeta = 'overdamped', 1.0 if l.real < 0 else -1.0
        else:
            kind, zeta = 'oscillatory', -l.real / wn
        shape = np.asarray(shape, dtype=complex)
        big = shape[np.argmax(np.abs(shape))]
        shape = (shape / big).real if abs(big) > 0 else shape.real
        modes.append(Mode(float(wn / (2 * np.pi)), float(zeta), tuple(float(s) for s in shape), kind))
    modes.sort(key=lambda md: (md.frequency_hz, md.damping_ratio))
    return modes


def plant_matrices(A, B, M, lag, dead_zone):
    """(A_closed, A_open, B_plant) of the HIL plant from one set's A (2n, 2n), B (2n, 2), M (n, n).

    ``lag``: τ_e, s (0: none; a complex value passes through); ``dead_zone``:
    (DeadZone, a (n,)) or None. Complex-safe (a complex-step derivative).
    """
    n2 = A.shape[0]
    n = n2 // 2
    has_lag = np.real(lag) > 0
    nz = n2 + (1 if has_lag else 0)
    dt = np.result_type(A, B, M, np.asarray(lag), *(() if dead_zone is None else
                                                     (np.asarray(dead_zone[0].stiffness),
                                                      np.asarray(dead_zone[0].damping))))
    Ac = np.zeros((nz, nz), dt)
    Ac[:n2, :n2] = A
    Bp = np.zeros((nz, 3), dt)
    Bp[:n2, 1] = B[:, 1]
    if has_lag:
        Ac[:n2, n2] = B[:, 0]
        Ac[n2, n2] = -1.0 / lag
        Bp[n2, 0] = 1.0 / lag
    else:
        Bp[:n2, 0] = B[:, 0]
    Ao = Ac.copy()
    if dead_zone is not None:
        el, a = dead_zone
        minv = 1.0 / np.diagonal(M)
        aa = np.outer(minv * a, a)
        Ao[n:n2, :n] += el.stiffness * aa
        Ao[n:n2, n:n2] += el.damping * aa
        Bp[n:n2, 2] = el.stiffness * minv * a
    return Ac, Ao, Bp


class DrivetrainModel:
    """One parameter set of a variant: ``x' = A x + B u``, ``u = [M_e, Q11(x)]``.

    The :class:`System` of a batch of one, with the batch axis taken off.

    Parameters
    ----------
    params : Params
        The truck (SI units).
    variant : str or Variant
        'paper' (default), 'series' (shared/MODEL.md), or a user's own.

    Attributes
    ----------
    system : System
        The batch-of-one system these arrays come from.
    variant : str
        The variant's name.
    joints : tuple of str
        Names of the n inertial coordinates (positions x[:n], speeds x[n:]).
    M, C, K : ndarray (n, n); F : ndarray (n, 2)
    A : ndarray (2n, 2n), 1/s and 1/s²
    B : ndarray (2n, 2), rad/(N·m·s²) in the speed rows
    C_a : ndarray (2n,); D_a : ndarray (2,)
        a = C_a·x + D_a·u, m/s².
    """

    def __init__(self, params: Params | None = None, variant: str | Variant = 'paper'):
        self.params = params if params is not None else Params()
        self.system = s = System(variant, self.params.as_dict())
        self.definition = s.variant
        self.variant = s.variant.name
        self.joints, self.n = s.joints, s.n
        self.wheel, self.flywheel = s.wheel, s.engine
        self.M, self.C, self.K, self.F = s.M[0], s.C[0], s.K[0], s.F[0]
        self.A, self.B, self.C_a, self.D_a = s.A[0], s.B[0], s.C_a[0], s.D_a[0]
        self.rc = s.rc[0]
        self.resistance_element = s.resistance
        self.dead_zone = s.dead_zones[0] if s.dead_zones else None   #: (DeadZone, a (n,)) or None
        self.dead_zones = s.dead_zones   #: every (DeadZone, a (n,))
        self.clutches = s.clutches       #: every (FrictionClutch, a (n,))
        self.gearbox = s.gearbox         #: the shifting gearbox, or None
        self.engine_dynamics = s.engine_dynamics
        self.nonlinear = s.nonlinear

    # -- the dead zone ---------------------------------------------------------
    def twist(self, x) -> np.ndarray:
        """The dead zone's δ = aᵀq (θ = q11 − q10 for the half shafts), rad; 0 without one."""
        x = np.asarray(x)
        if self.dead_zone is None:
            return np.zeros(x.shape[:-1])
        return x[..., :self.n] @ self.dead_zone[1]

    def play_open(self, x) -> np.ndarray:
        """Whether the play is open (|δ| <= α), per state; always False without backlash."""
        if self.dead_zone is None:
            return np.zeros(np.asarray(x).shape[:-1], bool)
        return np.abs(self.twist(x)) <= self.dead_zone[0].alpha

    def _dead_zone_load(self, x) -> np.ndarray:
        # generalised force of the dead zone minus that of its closed linear spring-damper (in K, C)
        el, a = self.dead_zone
        x = np.asarray(x)
        d = x[..., :self.n] @ a
        dd = x[..., self.n:] @ a
        extra = el.stiffness * (d - el.deflection(d)) + el.damping * dd * (np.abs(d) <= el.alpha)
        return np.asarray(extra)[..., None] * a

    def plant_matrices(self):
        """The linear part of the HIL plant for the exact steps of each contact state.

        z = [q, q', M_e (with engine_lag > 0)], u = [M_in, Q11, s·α], with
        M_in the requested torque (with a lag) or the delivered one (without),
        s = ±1 the closed side (0 in the play). Returns (A_closed, A_open, B):
        (nz, nz), (nz, nz), (nz, 3). Without backlash A_open is A_closed.
        See :func:`plant_matrices`.
        """
        return plant_matrices(self.A, self.B, self.M, self.engine_dynamics.lag, self.dead_zone)

    # -- the nonlinear term -------------------------------------------------
    def speed(self, x) -> np.ndarray:
        """Vehicle speed v = r_d·q_wheel', m/s (x: state or array of states, last axis 2n)."""
        return self.params.r_d * np.asarray(x)[..., self.n + self.wheel]

    def resistance(self, x):
        """Q11 at state x, N·m (the variant's :class:`~truck_drivetrain.model.elements.Resistance`)."""
        return self.resistance_element.torque(self.speed(x))

    def inputs(self, x, M_e) -> np.ndarray:
        """u = [M_e, Q11(x)] (N·m)."""
        return np.array([M_e, float(self.resistance(x))])

    def derivative(self, x, M_e) -> np.ndarray:
        """x' for state x under engine torque M_e (N·m)."""
        return self.A @ x + self.B @ self.inputs(x, M_e)

    # -- outputs -----------------------------------------------------------
    def acceleration(self, x, M_e):
        """Vehicle longitudinal acceleration a = r_d·q_wheel'' (eq 20), m/s².

        Vectorised: x may be (N, 2n) with M_e of length N.
        """
        x = np.asarray(x)
        M_e = np.asarray(M_e, dtype=float)
        Q = self.resistance(x)
        a = x @ self.C_a + self.D_a[0] * M_e + self.D_a[1] * Q
        if self.dead_zone is not None:  # the play: the closed spring's load taken back out
            a = a + self.params.r_d * self._dead_zone_load(x)[..., self.wheel] / self.M[self.wheel, self.wheel]
        return a

    @property
    def shafts(self) -> tuple[str, ...]:
        """Names of the shaft-torque outputs (rows of :attr:`shaft_matrix`)."""
        return self.system.outputs

    @property
    def shaft_matrix(self) -> np.ndarray:
        """S (n_shafts x n): shaft torques = S @ q, N·m, drive torque positive."""
        return self.system.S[0]

    def shaft_torques(self, x) -> dict[str, np.ndarray]:
        """Torque in each shaft element (both half shafts together), N·m."""
        t = np.asarray(x)[..., :self.n] @ self.shaft_matrix.T
        out = {name: t[..., k] for k, name in enumerate(self.shafts)}
        if self.dead_zone is not None:  # −k·D(δ): no torque in the play
            el = self.dead_zone[0]
            if el.name in out:
                out[el.name] = -el.stiffness * el.deflection(self.twist(x))
        return out

    def energy(self, x) -> np.ndarray:
        """Kinetic + potential energy ½q'ᵀMq' + ½qᵀKq, J."""
        x = np.asarray(x)
        q, qd = x[..., :self.n], x[..., self.n:2 * self.n]
        e = 0.5 * np.einsum('...i,ij,...j->...', qd, self.M, qd) + \
            0.5 * np.einsum('...i,ij,...j->...', q, self.K, q)
        if self.dead_zone is not None:  # ½k·D(δ)² in place of ½k·δ²
            el = self.dead_zone[0]
            d = self.twist(x[..., :2 * self.n])
            e = e - 0.5 * el.stiffness * (d * d - el.deflection(d) ** 2)
        return e

    # -- equilibrium -------------------------------------------------------
    @property
    def speed_ratio(self) -> float:
        """ω_engine/ω_wheel when the driveline turns as one body, dimensionless.

        The variant's own (i1·i2·i3·i4 for ``series``, its inverse for
        ``paper``), else from its kinematics.
        """
        given = self.system.layout.speed_ratio
        if given is not None:
            return float(given)
        kin = self.system.kinematics
        if kin is None:
            raise ModelError(f"variant '{self.variant}' gives neither a speed ratio nor its kinematics")
        return float(kin[0, self.flywheel] / kin[0, self.wheel])

    @cached_property
    def rigid_mode(self) -> np.ndarray | None:
        """The driveline's rigid-body motion per rad of flywheel (None when tied to ground)."""
        phi = self.system.rigid_mode
        return None if phi is None else phi[0]

    def equilibrium(self, M_e: float, v0: float = 0.0) -> np.ndarray:
        """The state that starts a run without a transient, under constant M_e (N·m).

        See :meth:`System.equilibrium`: the static equilibrium of a grounded
        variant, or the steadily accelerating one of a rolling variant at
        vehicle speed ``v0`` (m/s).
        """
        return self.system.equilibrium(M_e, v0)[0]

    # -- modal analysis ----------------------------------------------------
    def poles(self) -> np.ndarray:
        """Eigenvalues of A (1/s)."""
        return np.linalg.eigvals(self.A)

    def modes(self) -> list[Mode]:
        """Natural frequencies, damping ratios and shapes of A, lowest frequency first (:func:`modes_of`).

        With friction clutches, the modes with every clutch locked (stuck):
        the coordinates reduced to those the locks leave free (q = T·r, T the
        null space of the clutches' slip rows), the shapes mapped back to
        every joint. A slipping clutch passes a torque that does not depend
        on the twist, so the slipping driveline's modes are those of its two
        sides apart.
        """
        if not self.clutches:
            return modes_of(self.A, self.n, self.rigid_mode)
        import scipy.linalg
        G = np.array([a for _, a in self.clutches])
        T = scipy.linalg.null_space(G)
        M, K, C = (np.real(x) for x in (self.M, self.K, self.C))
        Mr, Kr, Cr = T.T @ M @ T, T.T @ K @ T, T.T @ C @ T
        r = T.shape[1]
        A = np.zeros((2 * r, 2 * r))
        A[:r, r:] = np.eye(r)
        A[r:, :r] = -np.linalg.solve(Mr, Kr)
        A[r:, r:] = -np.linalg.solve(Mr, Cr)
        out = []
        for md in modes_of(A, r):
            q = T @ np.asarray(md.shape)
            if md.kind == 'rigid-body' and self.rigid_mode is not None:
                q = self.rigid_mode
            big = q[np.argmax(np.abs(q))]
            q = q / big if big != 0 else q
            out.append(Mode(md.frequency_hz, md.damping_ratio, tuple(float(v) for v in q), md.kind))
        return out

    def frf(self, frequencies_hz) -> np.ndarray:
        """Analytic frequency response from M_e to a, (m/s²)/(N·m), complex.

        The linear part only (the resistance torque held constant), which is
        the model's linearisation for the paper variant (dQ11/dv = 0 at v = 0).
        """
        w = 2j * np.pi * np.asarray(frequencies_hz, dtype=float)
        n2 = 2 * self.n
        out = np.empty(w.shape, dtype=complex)
        b = self.B[:, 0]
        for k, s in enumerate(w.ravel()):
            xs = np.linalg.solve(s * np.eye(n2) - self.A, b)
            out.flat[k] = self.C_a @ xs + self.D_a[0]
        return out
