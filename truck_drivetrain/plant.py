"""The HIL plant stepped: backlash, engine delay, lag and map on the `series` model.

shared/MODEL.md "The HIL plant" defines the physics; the elements are in
:mod:`truck_drivetrain.model.elements` (:class:`DeadZone`,
:class:`EngineDynamics`) and their linear parts come from
:meth:`DrivetrainModel.plant_matrices`. They are stepped by the one hybrid
engine (:class:`~truck_drivetrain.hybrid.HybridEngine`, of which
:class:`Plant` is the HIL plant's view), exactly for the linear part of
each contact state:

- the state is z = [q, q', M_e] (M_e only with ``engine_lag`` > 0: with the
  lag the delivered torque is one more state of the linear part, so a held
  request gives the exact first-order response);
- the inputs, held over each step h, are u = [M_in, Q11(z_k), s·α]: M_in
  the requested torque (with a lag) or the delivered one (without), the
  resistance at the step's start (as :class:`~truck_drivetrain.integrators.Integrator`'s
  ``exact``), and the contact offset, s = ±1 on the closed side, 0 in the
  play;
- each contact state (closed, open) has its own zero-order-hold matrices
  from :func:`truck_drivetrain.discretize.zoh`, for the step h and for
  h/2, h/4, ... h/2^L (L = :data:`LEVELS`);
- a step whose end lies in another contact region than its start is redone
  by binary descent: the largest aligned sub-step that stays in the region
  is taken, the contact change is so located to within h/2^L (about 1 µs
  at 1 ms), the state switches and the rest of the step is run in the new
  state (again located, should it change once more).

The transport delay is a ring buffer of the commands (a whole number of
steps, refused otherwise with the nearest allowed values); the map is
evaluated on the flywheel speed at each step's start, on the delayed
command.

Units: rad, rad/s, N·m, m/s², s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .discretize import zoh
from .hybrid import LEVELS, HybridEngine
from .model import DrivetrainModel
from .params import ParameterError, c_u, whole_multiple

__all__ = ['LEVELS', 'Plant', 'PlantBlock', 'uses_plant']

def uses_plant(model: DrivetrainModel) -> bool:
    """Whether ``model`` has backlash, engine dynamics or clutches (runs go through the hybrid engine)."""
    return bool(model.nonlinear)


@dataclass
class PlantBlock:
    """A stretch of records: z at each record start (R, nz), delivered M_e (R,), a (R,), contact changes (R,)."""

    states: np.ndarray
    torque_applied: np.ndarray
    acceleration: np.ndarray
    contact_changes: np.ndarray


class Plant(HybridEngine):
    """The HIL plant of ``model`` stepped at ``step`` (s): exact per contact state, contacts located.

    The :class:`~truck_drivetrain.hybrid.HybridEngine` with the plant's
    start (the play closed on the side the torque pushes) and its views of
    the dead zone; the stepping is the engine's.

    Parameters
    ----------
    model : DrivetrainModel
        A `series` model (its backlash, engine lag, delay and map are read from it).
    step : float
        The fixed step h, s; ``engine_delay`` must be a whole number of it.
    method : str
        Only 'exact' (each contact state's ZOH); another is refused.
    levels : int
        Contact location to within step/2**levels.

    Attributes
    ----------
    nz : int
        Size of z: 2n, plus one with the lag (z[2n] = delivered M_e, N·m).
    delay_steps : int
        The transport delay in steps.
    """

    def __init__(self, model: DrivetrainModel, step: float, method: str = 'exact', levels: int = LEVELS):
        if method != 'exact':
            raise ParameterError(
                f"integrator = '{method}' with the HIL plant ({' and '.join(model.nonlinear)}); the plant "
                "runs 'exact' only (each contact state's exact discretisation, contacts located in the step)")
        super().__init__(model, step, levels)
        if model.flywheel != 0:
            raise ParameterError('the plant expects the engine joint first')
        dz = model.dead_zone
        self.has_dz = dz is not None
        self.alpha = dz[0].alpha if dz is not None else 0.0
        self.ia = self.ib = 0
        if dz is not None:
            a = dz[1]
            plus, minus = np.flatnonzero(a == 1.0), np.flatnonzero(a == -1.0)
            if len(plus) != 1 or len(minus) != 1 or np.count_nonzero(a) != 2:
                raise ParameterError(f"dead zone '{dz[0].name}': the plant takes a twist q_i − q_j only")
            self.ia, self.ib = int(plus[0]), int(minus[0])
        self.contact_changes = 0

    # -- the start ------------------------------------------------------------------
    def equilibrium(self, M_e0: float, v0: float = 0.0) -> np.ndarray:
        """z at t = 0: the equilibrium under M_e0 (N·m) at speed v0 (m/s), the play closed on the side it pushes.

        The linear equilibrium's twist θ_lin becomes D(θ) = θ_lin: the gearbox
        side of the driveline is turned back along its own rigid motion by α
        (wheel angle unchanged), which changes no other element's deflection.
        With a lag the delivered torque starts at M_e0.
        """
        m = self.model
        x = m.equilibrium(M_e0, v0)
        z = np.zeros(self.nz)
        z[:self.n2] = x
        if self.has_dz:
            theta = x[self.ia] - x[self.ib]
            side = np.sign(theta) if theta != 0 else (-1.0 if M_e0 >= 0 else 1.0)
            want = theta + side * self.alpha
            phi = m.rigid_mode
            mask = np.ones(self.n, bool)
            mask[self.ia] = False           # the wheel stays, the gearbox side turns
            c = -(want - theta) / phi[self.ib]
            z[:self.n][mask] += c * phi[mask]
        if self.lag:
            z[self.n2] = M_e0
        return z

    def reset(self, z0: np.ndarray, command0: float, throttle0: bool = False, inputs0=None) -> None:
        """Start at z0 with the delay line full of command0 (the request before t = 0)."""
        super().reset(z0, command0, inputs0, throttle0)
        self.contact_changes = 0

    # -- stepping ---------------------------------------------------------------------
    def run(self, commands, steps_per_record: int, throttle=None, inputs=None) -> PlantBlock:
        """Advance through ``commands`` (one per step: N·m, or throttle 0..1 where ``throttle`` is true).

        Returns the records at the start of every ``steps_per_record``-th step.
        """
        b = super().run(commands, steps_per_record, inputs, throttle)
        self.contact_changes += int(b.events.sum())
        return PlantBlock(b.states, b.torque_applied, b.acceleration, b.events)

    def twist(self, z) -> np.ndarray:
        """θ = q11 − q10 of states z (…, nz), rad (0 without backlash)."""
        z = np.asarray(z)
        return z[..., self.ia] - z[..., self.ib] if self.has_dz else np.zeros(z.shape[:-1])

    def play_open(self, z) -> np.ndarray:
        """|θ| <= α: the play is open (no torque through the half shafts)."""
        return np.abs(self.twist(z)) <= self.alpha if self.has_dz else np.zeros(np.asarray(z).shape[:-1], bool)


# -- sensitivity through the plant ------------------------------------------------------------

#: The complex step of the plant's sensitivities (as truck_drivetrain.sensitivity's).
COMPLEX_STEP = 1e-30


class ContactChangeError(ParameterError):
    """A sensitivity asked across contact changes of the backlash (not implemented); says where."""


def _q11_complex(rc, v):
    # Q11 at wheel speed v (rad/s), complex-safe: |v| continued as v·sign(Re v) (cf. elements._abs)
    speed = rc[3] * v
    absv = speed * (1.0 if np.real(speed) >= 0 else -1.0)
    if np.real(rc[6]) > 0.5:
        force = rc[0] * np.tanh(speed / rc[5]) + rc[1] + rc[2] * speed * absv
    else:
        force = rc[0] + rc[1] + rc[2] * speed * speed
    return -(rc[3] / rc[4]) * force


def plant_sensitivity(values, name: str, variant: str, scenario, initial_speed: float = 0.0):
    """a(t) (m/s²) and S(t) = ∂a/∂p of parameter ``name`` along ``scenario``, through the HIL plant.

    ``values``: one parameter set (Params.as_dict() form, ``name`` at its
    value). The complex step runs the plant's exact steps with every matrix,
    the equilibrium, the lag and the contact offset carrying the derivative:
    correct through the engine lag and delay, and with backlash as long as
    the contact state does not change. A contact change (the play opening or
    closing) would need the dead zone's jump conditions: refused with
    :class:`ContactChangeError`, naming how many and the first. An engine map
    (a clamp) is refused too.

    Returns (a, S), each (R,) at the scenario's record instants.
    """
    from .model import System
    from .model.system import plant_matrices
    vals = dict(values)
    if len(vals.get('engine_speed_rpm', ())):
        raise ParameterError('sensitivity through an engine map is not implemented (the map is a clamp); '
                             'give the engine map lists as []')
    cv = dict(vals)   # only the parameter stepped is complex (c_d = inf stays the real rigid shaft)
    if name == 'c_u' and 'c_u' not in cv:
        cv['c_u'] = c_u(vals)
    if name not in cv:
        cv[name] = 0.0
    cv[name] = cv[name] + 1j * COMPLEX_STEP
    s = System(variant, cv)
    h, spr, R = scenario.step, scenario.steps_per_record, scenario.n_records
    n, n2 = s.n, 2 * s.n
    lag = cv.get('engine_lag', 0.0)
    dz = s.dead_zones[0] if s.dead_zones else None
    Ac, Ao, Bp = plant_matrices(s.A[0], s.B[0], s.M[0], lag, dz)
    nz = Ac.shape[0]
    delay = whole_multiple('engine_delay', float(np.real(cv.get('engine_delay', 0.0))), h, f'{h * 1e3:g} ms steps')
    G, G0 = scenario.torque_basis()
    tc = scenario.torque_coefficients(cv)
    cmd = np.asarray(tc, complex) @ G
    M0 = complex(np.asarray(tc, complex) @ G0)
    if delay:
        cmd = np.concatenate([np.full(delay, M0), cmd[:-delay]])
    x0 = s.equilibrium(M0, initial_speed)[0]
    z = np.zeros(nz, complex)
    z[:n2] = x0
    alpha = 0.0
    reg = 1
    ia = ib = 0
    if dz is not None:
        el, a = dz
        alpha = 0.5 * cv['backlash']
        ia, ib = int(np.flatnonzero(a == 1.0)[0]), int(np.flatnonzero(a == -1.0)[0])
        theta = z[ia] - z[ib]
        side = -1.0 if np.real(theta) < 0 or (np.real(theta) == 0 and np.real(M0) >= 0) else 1.0
        phi = s.rigid_mode[0]
        mask = np.ones(n, bool)
        mask[ia] = False
        z[:n][mask] += (-side * alpha / phi[ib]) * phi[mask]
        reg = int(side)
    if np.real(lag) > 0:
        z[n2] = M0
    A_state = Ac if reg != 0 else Ao
    Ad, Bd = zoh(A_state, Bp, h)
    rc = s.rc[0]
    r_d = cv['r_d']
    w = n + s.wheel
    arow, brow = r_d * A_state[w], r_d * Bp[w]
    out = np.empty(R, complex)
    offset = reg * alpha
    changes, first = 0, None
    k = 0
    for r in range(R):
        for j in range(spr):
            q = _q11_complex(rc, z[w])
            if j == 0:
                out[r] = arow @ z + brow @ np.array([cmd[k], q, offset])
            z = Ad @ z + Bd @ np.array([cmd[k], q, offset])
            k += 1
            if dz is not None:
                th = np.real(z[ia] - z[ib])
                now = 1 if th > np.real(alpha) else (-1 if th < -np.real(alpha) else 0)
                if now != reg:
                    changes += 1
                    first = k * h if first is None else first
                    reg = now
    if changes:
        raise ContactChangeError(
            f'sensitivity across contact changes of the backlash is not implemented (it needs the dead zone\'s '
            f'jump conditions): the play opens or closes {changes} time(s) along this run, first at '
            f't = {first:.3f} s; choose a run that keeps the play closed, or backlash = 0')
    return np.real(out), np.imag(out) / COMPLEX_STEP
