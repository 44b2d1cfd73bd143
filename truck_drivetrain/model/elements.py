"""The element kinds a drivetrain variant is built from.

A variant (:mod:`~truck_drivetrain.model.variants`) is a list of inertial
coordinates and elements acting on them; the assembled system
(:mod:`~truck_drivetrain.model.system`) adds each element's contribution to
the matrices, whatever the variant. These kinds exist:

:class:`SpringDamper`
    A linear spring and a linear damper on one combination of coordinates,
    δ = Σ a_j·q_j: potential energy ½·k·δ², dissipation ½·b·δ'² (the
    paper's eqs 5-10 are all of this form). It adds k·a·aᵀ to K and b·a·aᵀ
    to C, so both stay symmetric. A shaft's torque, −k·δ with drive torque
    positive, is an output when ``output`` is set.
:class:`Resistance`
    The driving resistance on the wheel coordinate (eq 11), the model's one
    nonlinear element: a function of the vehicle speed v = r_d·q11' that
    enters the linear part as the second input u[1] = Q11. Two forms:
    ``as_printed`` (eq 11 as the paper prints it: constant rolling
    resistance, drag KA·v²) and ``opposing`` (rolling resistance
    f·m·g·cos α·tanh(v/v_ε) and drag KA·v·|v|, both against the motion).

:class:`DeadZone`
    A spring-damper with free play (backlash) 2α on its combination δ: the
    dead-zone model of shared/MODEL.md "The HIL plant", torque
    −k·D(δ) − b·δ'·[|δ| > α] with D(δ) = δ − α·sign δ outside the play and
    0 inside. Piecewise linear: its contribution to K and C is the one of
    the closed contact state (so modes and FRFs are those of the play
    closed) and a runner that steps it must switch contact states, or
    refuse it (:attr:`System.nonlinear` lists it).
:class:`FrictionClutch`
    Stick/slip friction on one combination of coordinates, slip Δω = Σ a_j·q_j'
    (Modelica's Rotational.Components.Clutch): kinetic torque u·T_c·φ(|Δω|)
    against the slip, stuck while the torque that holds Δω = 0 stays within
    ``peak`` times u·T_c, free when its input u (the normal force as a
    fraction of the capacity) is <= 0. No contribution to K and C: a runner
    that steps it switches modes (:mod:`truck_drivetrain.hybrid`), or refuses
    it.
:class:`EngineDynamics`
    The actuator between the requested and the delivered engine torque:
    transport delay T_d, first-order lag τ_e and an optional full-load/drag
    map over flywheel speed (:func:`engine_map_limits` is its compiled
    evaluation). Not a matrix element: runners that honour it add the lag
    as one more state of the linear part.

Every value may be a Python number, a complex number (a complex-step
derivative passes through) or an array of shape (P,) (a batch of P
parameter sets, as sweeps use): the assembly broadcasts.

The resistance has two evaluations, beside each other here: vectorised
numpy (:meth:`Resistance.torque`, for outputs over whole records) and the
compiled scalar kernel :func:`q11` that the integrators' loops call with the
packed :meth:`Resistance.coefficients`. They differ in one respect only:
numpy's and libm's tanh may differ in the last bit, so each path keeps the
one it has always used (recordings stay bit-identical).

Units: SI (N·m/rad and N·m·s/rad on angles; N/m and N·s/m on a mesh
deflection in m, with coefficients in m).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import TruckDrivetrainError

try:  # numba compiles the step loops; without it they run (slowly) as Python
    import numba
    njit = numba.njit(cache=True, fastmath=False, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    def njit(fn):
        return fn
    HAVE_NUMBA = False

__all__ = ['ModelError', 'SpringDamper', 'DeadZone', 'FrictionClutch', 'friction_clutch', 'EngineDynamics', 'Resistance', 'RESISTANCE_KINDS',
           'spring', 'q11', 'q11_lanes', 'q11_dual_lanes', 'engine_map_limits', 'contact_region']


class ModelError(TruckDrivetrainError, ValueError):
    """A model definition or value set that cannot be assembled; the message says why."""


@dataclass(frozen=True)
class SpringDamper:
    """Spring k and damper b on δ = Σ a_j·q_j (energy ½kδ², dissipation ½bδ'²).

    Attributes
    ----------
    name : str
        The element's name (a shaft's output name when ``output`` is set).
    coeffs : tuple of (joint, a_j)
        The combination of coordinates: rad per rad for a shaft, m per rad for
        a gear mesh (the tooth deflection r_i·q_i + r_k·q_k).
    stiffness : number or array (P,)
        k, N·m/rad (N/m for a mesh).
    damping : number or array (P,)
        b, N·m·s/rad (N·s/m for a mesh).
    output : bool
        Its torque −k·δ (N·m, drive torque positive) is one of the model's
        shaft-torque outputs.
    """

    name: str
    coeffs: tuple
    stiffness: Any
    damping: Any = 0.0
    output: bool = False


def spring(name: str, coeffs: Mapping[str, Any], stiffness, damping=0.0, output: bool = False
           ) -> SpringDamper:
    """A :class:`SpringDamper` named ``name`` on δ = Σ coeffs[j]·q_j (``coeffs``: joint -> a_j).

    ``stiffness`` k (N·m/rad, or N/m on a mesh deflection) and ``damping`` b
    (N·m·s/rad or N·s/m); ``output``: its torque −k·δ is a shaft-torque output.
    """
    return SpringDamper(name, tuple(coeffs.items()), stiffness, damping, output)


@dataclass(frozen=True)
class DeadZone(SpringDamper):
    """A :class:`SpringDamper` with free play: no torque while |δ| <= α (backlash).

    Attributes (besides SpringDamper's)
    ----------
    play : number
        The total free play 2α, rad (> 0).

    Its torque on the side of the positive coefficients, drive torque
    positive as the output rows, is −k·D(δ) − b·δ'·[|δ| > α]; in the closed
    state s = sign δ it is the linear spring-damper shifted by the constant
    s·α, which enters the linear part as a third input (:meth:`offset`).
    """

    play: Any = 0.0

    def __post_init__(self):
        if not (np.ndim(self.play) == 0 and float(np.real(self.play)) > 0):
            raise ModelError(f"dead zone '{self.name}': play = {self.play!r} rad; expected one number > 0 "
                             '(a spring-damper without play is a SpringDamper)')

    @property
    def alpha(self) -> float:
        """Half the play, α, rad."""
        return 0.5 * float(np.real(self.play))

    def deflection(self, delta):
        """D(δ): δ − α·sign δ outside the play, 0 inside (rad; any shape)."""
        delta = np.asarray(delta, dtype=float)
        a = self.alpha
        return np.where(delta > a, delta - a, np.where(delta < -a, delta + a, 0.0))

    def torque(self, delta, delta_dot):
        """The element torque k·D(δ) + b·δ'·[|δ| > α], N·m (the sign of a spring's restoring load)."""
        delta = np.asarray(delta, dtype=float)
        closed = np.abs(delta) > self.alpha
        return self.stiffness * self.deflection(delta) + self.damping * np.asarray(delta_dot) * closed


@dataclass(frozen=True)
class FrictionClutch:
    """Coulomb stick/slip friction on the slip Δω = Σ a_j·q_j' (a clutch, a brake, a synchroniser).

    Attributes
    ----------
    name : str
        The element's name; also the name of its input in a run (``Run.inputs``)
        unless ``input`` says otherwise.
    coeffs : tuple of (joint, a_j)
        The combination of coordinates whose rate is the slip, rad/s per rad/s
        (+1 on the driven side, −1 on the driving side: Modelica's w_rel =
        w_b − w_a).
    capacity : float
        T_c, N·m: the kinetic torque at input u = 1 and zero slip (μ·c_geo·F_n,max,
        or the clutch's rated torque).
    peak : float
        Static over kinetic friction (>= 1): stuck while |T_hold| <= peak·u·T_c.
    slip_speeds, mu_scale : tuple of float
        φ(|Δω|), the friction coefficient over its value at zero slip, as a
        table (rad/s strictly increasing from 0, dimensionless >= 0), linear
        between its points and held beyond the last; ``((0,), (1,))``: constant.
    input : str
        The run input that carries u(t) (dimensionless; <= 0: free); '' means ``name``.
    lag : float
        The actuator's first-order time constant between the commanded u and
        the u that acts, s (0: none; the hybrid engine applies it).
    input_default : float
        u where a run gives none: 1 (a clutch engaged), 0 for a brake (released).
    """

    name: str
    coeffs: tuple
    capacity: float
    peak: float = 1.0
    slip_speeds: tuple = (0.0,)
    mu_scale: tuple = (1.0,)
    input: str = ''
    lag: float = 0.0
    input_default: float = 1.0

    def __post_init__(self):
        what = f"friction clutch '{self.name}'"
        if not self.coeffs:
            raise ModelError(f'{what}: no coordinates; expected a combination of joints {{joint: a_j}}')
        if not (np.ndim(self.capacity) == 0 and math.isfinite(float(np.real(self.capacity)))
                and float(np.real(self.capacity)) > 0):
            raise ModelError(f'{what}: capacity = {self.capacity!r} N·m; expected one number > 0')
        if not (np.ndim(self.peak) == 0 and math.isfinite(float(np.real(self.peak)))
                and float(np.real(self.peak)) >= 1.0):
            raise ModelError(f'{what}: peak = {self.peak!r}; expected a number >= 1 (static over kinetic friction)')
        w, f = np.asarray(self.slip_speeds, float), np.asarray(self.mu_scale, float)
        if w.ndim != 1 or w.shape != f.shape or w.size < 1:
            raise ModelError(f'{what}: slip_speeds ({w.size}) and mu_scale ({f.size}) must be lists of equal, '
                             'non-zero length')
        if w[0] != 0.0 or np.any(np.diff(w) <= 0) or not np.all(np.isfinite(w)):
            raise ModelError(f'{what}: slip_speeds = {list(w)} rad/s; expected 0 first, then strictly increasing')
        if np.any(f < 0) or not np.all(np.isfinite(f)):
            raise ModelError(f'{what}: mu_scale = {list(f)}; expected finite numbers >= 0')
        if not (np.ndim(self.lag) == 0 and math.isfinite(float(self.lag)) and float(self.lag) >= 0):
            raise ModelError(f'{what}: lag = {self.lag!r} s; expected one number >= 0')

    @property
    def input_name(self) -> str:
        """The run input that carries this clutch's u(t)."""
        return self.input or self.name

    def phi(self, slip):
        """φ(|Δω|), dimensionless, at slip ``slip`` (rad/s; any shape)."""
        return np.interp(np.abs(slip), self.slip_speeds, self.mu_scale)

    def kinetic_torque(self, u, slip):
        """u·T_c·φ(|Δω|), N·m (>= 0), at input ``u`` and slip ``slip`` (0 where u <= 0)."""
        return np.maximum(np.asarray(u, float), 0.0) * float(np.real(self.capacity)) * self.phi(slip)


def friction_clutch(name: str, coeffs: Mapping[str, Any], capacity, peak=1.0, mu_slope: float = 0.0,
                    table=None, input: str = '', lag: float = 0.0, input_default: float = 1.0) -> FrictionClutch:
    """A :class:`FrictionClutch` named ``name`` slipping at Δω = Σ coeffs[j]·q_j'.

    ``capacity`` T_c (N·m at input 1), ``peak`` (>= 1), and the slip dependence
    of μ either as ``mu_slope`` (1/(rad/s): φ = max(0, 1 + slope·|Δω|), MODEL.md's
    ``clutch_mu_slope``) or as ``table`` = (slip speeds rad/s, φ values).
    ``input``: the run input carrying u(t) (default: ``name``); ``lag``: the
    actuator's time constant, s; ``input_default``: u where a run gives none.
    """
    if table is not None:
        if mu_slope:
            raise ModelError(f"friction clutch '{name}': give mu_slope or table, not both")
        w, f = (tuple(float(x) for x in col) for col in table)
    elif mu_slope < 0:
        w, f = (0.0, -1.0 / mu_slope), (1.0, 0.0)
    elif mu_slope > 0:   # rises without bound: a table far beyond any slip a drivetrain reaches
        w, f = (0.0, 1e6), (1.0, 1.0 + mu_slope * 1e6)
    else:
        w, f = (0.0,), (1.0,)
    return FrictionClutch(name, tuple(coeffs.items()), capacity, peak, w, f, input, lag, input_default)


@njit
def contact_region(delta, alpha):
    """+1 closed on the positive side (δ > α), −1 on the negative side (δ < −α), 0 in the play."""
    if delta > alpha:
        return 1
    if delta < -alpha:
        return -1
    return 0


@dataclass(frozen=True)
class EngineDynamics:
    """The engine between the torque requested and the torque delivered (shared/MODEL.md).

    τ_e·M_e' = M_req(t − T_d) − M_e; with a map, a torque request is
    clamped to [M_drag(n), M_full(n)] and a throttle u gives
    M_drag(n) + u·(M_full(n) − M_drag(n)), n the flywheel speed in rpm,
    linearly interpolated and held beyond the ends.

    Attributes
    ----------
    lag : float
        τ_e, s (0: none, M_e = M_req).
    delay : float
        T_d, s (0: none); a runner refuses one that is not a whole number of its steps.
    speed_rpm, full_load_nm, drag_nm : tuple of float
        The map (all empty: none).
    """

    lag: float = 0.0
    delay: float = 0.0
    speed_rpm: tuple = ()
    full_load_nm: tuple = ()
    drag_nm: tuple = ()

    @classmethod
    def from_values(cls, v: Mapping[str, Any]) -> 'EngineDynamics':
        """From engine_lag, engine_delay and the map lists of ``v`` (absent: off)."""
        # real parts: a complex-step derivative perturbs the lag's value, not whether there is one
        return cls(float(np.real(v.get('engine_lag', 0.0))), float(np.real(v.get('engine_delay', 0.0))),
                   tuple(v.get('engine_speed_rpm', ())), tuple(v.get('engine_full_load_nm', ())),
                   tuple(v.get('engine_drag_nm', ())))

    @property
    def has_map(self) -> bool:
        return len(self.speed_rpm) > 0

    @property
    def active(self) -> bool:
        """Whether it differs from the ideal actuator (M_e = M_req, no map)."""
        return self.lag > 0 or self.delay > 0 or self.has_map

    def map_table(self) -> np.ndarray:
        """(3, N) [rad/s, N·m, N·m] for :func:`engine_map_limits` (N = 0: no map)."""
        rpm = np.asarray(self.speed_rpm, float)
        return np.ascontiguousarray(np.stack([rpm * (2 * np.pi / 60), np.asarray(self.full_load_nm, float),
                                              np.asarray(self.drag_nm, float)]).reshape(3, len(rpm)))

    def limits(self, speed):
        """(M_drag, M_full) at flywheel speed ``speed`` (rad/s; any shape), N·m, held beyond the ends."""
        t = self.map_table()
        return np.interp(speed, t[0], t[2]), np.interp(speed, t[0], t[1])


@njit
def engine_map_limits(table, speed):
    """(M_drag, M_full), N·m, at flywheel speed ``speed`` (rad/s) from a (3, N) map table (compiled).

    Linear between the table's speeds, held beyond its ends (as numpy.interp).
    """
    w = table[0]
    N = w.shape[0]
    if speed <= w[0]:
        return table[2, 0], table[1, 0]
    if speed >= w[N - 1]:
        return table[2, N - 1], table[1, N - 1]
    lo, hi = 0, N - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if w[mid] <= speed:
            lo = mid
        else:
            hi = mid
    f = (speed - w[lo]) / (w[hi] - w[lo])
    return (table[2, lo] + f * (table[2, hi] - table[2, lo]),
            table[1, lo] + f * (table[1, hi] - table[1, lo]))


#: Resistance forms and the code the compiled kernels dispatch on.
RESISTANCE_KINDS = {'as_printed': 0.0, 'opposing': 1.0}


def _abs(v):
    # |v| for real v; v·sign(Re v) for complex v, the analytic continuation a complex step needs
    if np.iscomplexobj(v):
        return v * np.sign(np.real(v))
    return np.abs(v)


@dataclass(frozen=True)
class Resistance:
    """Driving resistance Q11 = −(r_d/η_u)·F(v) on the wheel coordinate, v = r_d·q11' (eq 11).

    Attributes
    ----------
    rolling : f·m·g·cos α, N
    grade : m·g·sin α, N
    KA : aerodynamic drag coefficient, N·s²/m²
    r_d : dynamic wheel radius, m
    eta_u : driveline efficiency, dimensionless
    v_eps : speed scale of the rolling resistance's sign change, m/s (``opposing`` only)
    kind : 'as_printed' or 'opposing' (see the module docstring)
    """

    rolling: Any
    grade: Any
    KA: Any
    r_d: Any
    eta_u: Any
    v_eps: Any
    kind: str = 'opposing'

    def __post_init__(self):
        if self.kind not in RESISTANCE_KINDS:
            raise ModelError(f"resistance kind '{self.kind}'; expected one of {', '.join(RESISTANCE_KINDS)}")

    @classmethod
    def from_values(cls, v: Mapping[str, Any], kind: str) -> 'Resistance':
        """From the parameters m, g, f, alpha, KA, r_d, eta_u, v_eps of ``v``."""
        alpha = v['alpha']
        if np.ndim(alpha) or np.iscomplexobj(alpha):
            cos, sin = np.cos(alpha), np.sin(alpha)
        else:
            cos, sin = math.cos(alpha), math.sin(alpha)
        return cls(v['m'] * v['g'] * v['f'] * cos, v['m'] * v['g'] * sin, v['KA'], v['r_d'],
                   v['eta_u'], v['v_eps'], kind)

    def force(self, v):
        """The resisting force F(v), N, for vehicle speed v (m/s; any shape)."""
        if self.kind == 'as_printed':
            return self.rolling + self.grade + self.KA * v * v
        return self.rolling * np.tanh(v / self.v_eps) + self.grade + self.KA * v * _abs(v)

    def torque(self, v):
        """Q11(v) = −(r_d/η_u)·F(v), N·m, on the wheel coordinate."""
        return -(self.r_d / self.eta_u) * self.force(v)

    def coefficients(self, speed_index: int, size: int = 1) -> np.ndarray:
        """Packed constants for :func:`q11`, shape (size, 8).

        [rolling, grade, KA, r_d, η_u, v_ε, kind code, index of the wheel speed in x].
        """
        cols = [self.rolling, self.grade, self.KA, self.r_d, self.eta_u, self.v_eps,
                RESISTANCE_KINDS[self.kind], float(speed_index)]
        dtype = np.result_type(*[np.asarray(c) for c in cols])
        return np.stack([np.broadcast_to(np.asarray(c, dtype), (size,)) for c in cols], axis=1)


@njit
def q11(x, rc):
    """Q11 (N·m) at state x for one row ``rc`` of :meth:`Resistance.coefficients` (compiled)."""
    v = rc[3] * x[int(rc[7])]
    if rc[6] > 0.5:
        force = rc[0] * math.tanh(v / rc[5]) + rc[1] + rc[2] * v * abs(v)
    else:
        force = rc[0] + rc[1] + rc[2] * v * v
    return -(rc[3] / rc[4]) * force


@njit
def q11_lanes(rc, speed, q):
    """q[l] = Q11 (N·m) at wheel speed speed[l] (rad/s) for lane l of ``rc`` (8, L), as :func:`q11`."""
    if rc[6, 0] > 0.5:
        for l in range(q.shape[0]):
            v = rc[3, l] * speed[l]
            q[l] = -(rc[3, l] / rc[4, l]) * (rc[0, l] * math.tanh(v / rc[5, l]) + rc[1, l] + rc[2, l] * v * abs(v))
    else:
        for l in range(q.shape[0]):
            v = rc[3, l] * speed[l]
            q[l] = -(rc[3, l] / rc[4, l]) * (rc[0, l] + rc[1, l] + rc[2, l] * v * v)


@njit
def q11_dual_lanes(rc, drc, speed, dspeed, q, dq):
    """Q11 and its derivative along a parameter direction, lane by lane (dual numbers).

    ``rc`` (8, L) and ``drc`` (8, L): the packed coefficients and their
    derivatives; ``speed``, ``dspeed`` (L,): the wheel speed (rad/s) and its
    derivative. Writes q (N·m) and dq (N·m per unit of the parameter).
    """
    opposing = rc[6, 0] > 0.5
    for l in range(q.shape[0]):
        R, Gr, KA, r_d, eta, ve = rc[0, l], rc[1, l], rc[2, l], rc[3, l], rc[4, l], rc[5, l]
        v = r_d * speed[l]
        dv = drc[3, l] * speed[l] + r_d * dspeed[l]
        if opposing:
            th = math.tanh(v / ve)
            force = R * th + Gr + KA * v * abs(v)
            dforce = (drc[0, l] * th + R * (1.0 - th * th) * (dv / ve - v * drc[5, l] / (ve * ve))
                      + drc[1, l] + drc[2, l] * v * abs(v) + 2.0 * KA * abs(v) * dv)
        else:
            force = R + Gr + KA * v * v
            dforce = drc[0, l] + drc[1, l] + drc[2, l] * v * v + 2.0 * KA * v * dv
        q[l] = -(r_d / eta) * force
        dq[l] = -((drc[3, l] * eta - r_d * drc[4, l]) / (eta * eta)) * force - (r_d / eta) * dforce
