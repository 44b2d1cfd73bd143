"""An independent reference for Modelica's CoupledClutches example, with located events.

The model is Modelica.Mechanics.Rotational.Examples.CoupledClutches. Four inertias J1..J4
(1 kg·m² each) form a chain. Three clutches join them, clutch k between J_k and J_k+1
(k = 1, 2, 3). J1 starts at 10 rad/s and the others at rest. A torque of 10·sin(2π·5·t) N·m
drives J1, whose support is fixed. J4 is free. Each clutch follows Components.Clutch:

- normal force fn_k = fn_max·f_k(t), with fn_max = 20 N;
- f_1 = sin(2π·0.2·t + phase), f_2 a step 0 → 1 at 0.4 s, f_3 a step 0 → 1 at 0.9 s;
- μ = 0.5 whatever the slip (mu_pos = [0, 0.5]), cgeo = 1, peak = 1.1.

The state machine is Interfaces.PartialFriction's. The relative speed is
w_rel = w(J_k+1) − w(J_k), and the modes keep Modelica's codes:

- free (2) when fn ≤ 0: no torque.
- sliding, +1 (forward) or −1 (backward), the sign of w_rel: the torque T = ±μ·cgeo·fn
  acts +T on J_k and −T on J_k+1, so it reduces |w_rel|.
- stuck (0): w_rel = 0 held by the torque T that the constraint needs. The holding
  torques of every stuck clutch are solved together. J's joined by stuck clutches move as
  one group, and each holding torque is the torque balance of the part of its group
  on J_k's side: the constrained (KKT) linear system, solved in closed form for a chain.
  test/test_coupled_clutches_reference.py checks it against numpy's solve of the full
  system.

Events are located by solve_ivp (DOP853) between them:

- stick: a sliding clutch reaches w_rel = 0. It sticks if the holding torque it would
  need is inside peak·μ·cgeo·fn. If not, it slides on to the other side.
- break-away: a stuck clutch's holding torque reaches ±peak·μ·cgeo·fn. It then slides
  the way that torque pushes, +1 for a positive torque.
- release and engage: fn reaches 0 (clutch 1 near 1.25 s).
- the steps of fn at 0.4 and 0.9 s are time events, and the integration stops at each.

At every event the modes of all clutches whose w_rel is 0 are decided together. The
combination must be consistent: stuck ones within their limits, and those sliding from
w_rel = 0 accelerating the way they slide. Among consistent combinations, the one with
the most stuck clutches wins, as in Modelica, where a clutch reaching zero is first
stuck and breaks only if its holding torque is too large.

The bookkeeping integrates with the speeds:

- the input work ∫τ·w1 dt;
- each clutch's dissipated energy ∫T·w_rel dt, which is μ·cgeo·fn·|w_rel| ≥ 0 while
  sliding and 0 otherwise.

The kinetic energy is ½·Σ J·w². The balance input work = ΔKE + Σ dissipation +
projection_loss holds to the integration tolerance. projection_loss is the energy that
the located stick events remove when they make a group's speeds exactly equal: about
1e-30 J here.

Phase: MSL versions before 4 have `phase=1.57` in this example, and the FMI Cross-Check
result (test/data/coupled_clutches/) is of that model. MSL 4 has π/2. In the first phase the
data fit 1.57 to 2e-8 rad/s and π/2 only to 7.8e-4 rad/s, so the default is PHASE_MSL3.
Pass `phase=PHASE_MSL4` for the MSL 4 model, i.e. fn_1 = 20·cos(0.4πt). Against the data
it is 2.9e-3 rad/s off at worst.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ['FREE', 'STUCK', 'FORWARD', 'BACKWARD', 'PHASE_MSL3', 'PHASE_MSL4', 'Event', 'Solution',
           'solve']

FREE, STUCK, FORWARD, BACKWARD = 2, 0, 1, -1

#: phase of clutch 1's normal-force sine (rad): MSL before 4 (the reference data's), and MSL 4.
PHASE_MSL3 = 1.57
PHASE_MSL4 = math.pi / 2

J = np.ones(4)                       # kg·m²
W0 = np.array([10.0, 0.0, 0.0, 0.0])  # rad/s
FN_MAX, MU, CGEO, PEAK = 20.0, 0.5, 1.0, 1.1
DRIVE_AMPLITUDE, DRIVE_FREQ = 10.0, 5.0   # N·m, Hz
FN1_FREQ = 0.2                             # Hz
STEP_TIMES = (None, 0.4, 0.9)              # clutch 2's and 3's steps (s); clutch 1 has a sine

#: |w_rel| (rad/s) below which a clutch counts as at zero when modes are decided at an event.
#: The events are located to about 1e-13 rad/s. Outside events no w_rel is this small
#: without an event having fired.
W_ZERO = 1e-9
#: A chain of events at one instant longer than this means the mode logic does not settle.
MAX_EVENTS_AT_ONE_INSTANT = 12


class Event(NamedTuple):
    """A mode change: time (s), clutch (1..3, Modelica's clutch1..clutch3), old and new mode."""
    time: float
    clutch: int
    old: int
    new: int


def drive_torque(t: float) -> float:
    """The torque on J1 (N·m): Modelica's sin1, amplitude 10, 5 Hz."""
    return DRIVE_AMPLITUDE * math.sin(2 * math.pi * DRIVE_FREQ * t)


def normal_forces(t: float, phase: float) -> np.ndarray:
    """fn_k (N) of the three clutches at time t (Modelica's Step is 1 from startTime on)."""
    f1 = math.sin(2 * math.pi * FN1_FREQ * t + phase)
    return FN_MAX * np.array([f1, float(t >= STEP_TIMES[1]), float(t >= STEP_TIMES[2])])


def dynamics(t: float, w: np.ndarray, modes, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Accelerations (rad/s²) of J1..J4 and clutch torques T (N·m) in the given modes.

    T_k acts +T_k on J_k and −T_k on J_k+1. For a stuck clutch it is the holding torque.
    """
    fn = normal_forces(t, phase)
    f = np.zeros(4)
    f[0] = drive_torque(t)
    T = np.zeros(3)
    for k, m in enumerate(modes):
        if m in (FORWARD, BACKWARD):
            T[k] = m * MU * CGEO * fn[k]
            f[k] += T[k]
            f[k + 1] -= T[k]
    a = np.empty(4)
    start = 0
    for end in range(4):
        if end < 3 and modes[end] == STUCK:
            continue                     # J_end and J_end+1 are in the same group
        group = slice(start, end + 1)
        a[group] = f[group].sum() / J[group].sum()
        # The cut after J_k: the left part's torque balance is the clutch's holding torque.
        for k in range(start, end):
            T[k] = np.sum(J[start:k + 1] * a[start:k + 1] - f[start:k + 1])
        start = end + 1
    return a, T


def _rhs(t, y, modes, phase):
    w = y[:4]
    a, T = dynamics(t, w, modes, phase)
    w_rel = w[1:] - w[:-1]
    sliding = np.array([m in (FORWARD, BACKWARD) for m in modes])
    # stuck clutches have w_rel = 0 by construction; free ones carry no torque
    dissipation = np.where(sliding, T * w_rel, 0.0)
    return np.concatenate([a, [drive_torque(t) * w[0]], dissipation])


def _limit(t, k, phase):
    return PEAK * MU * CGEO * normal_forces(t, phase)[k]


def _event_functions(modes, phase):
    """Terminal event functions for the current modes, each tagged with what it means."""
    funcs = []

    def add(g, direction, tag):
        g.terminal = True
        g.direction = direction
        g.tag = tag
        funcs.append(g)

    for k, m in enumerate(modes):
        if m in (FORWARD, BACKWARD):
            add(lambda t, y, *_, k=k, m=m: m * (y[k + 1] - y[k]), -1, ('stick', k))
        elif m == STUCK:
            for sign in (1, -1):
                add(lambda t, y, *_, k=k, sign=sign:
                    _limit(t, k, phase) - sign * dynamics(t, y[:4], modes, phase)[1][k], -1,
                    ('break', k))
        if STEP_TIMES[k] is None:        # a continuous fn: it can reach zero either way
            if m == FREE:
                add(lambda t, y, *_, k=k: normal_forces(t, phase)[k], 1, ('engage', k))
            else:
                add(lambda t, y, *_, k=k: normal_forces(t, phase)[k], -1, ('release', k))
    return funcs


def _project(w, modes):
    """Speeds of each group of J's joined by stuck clutches made equal (momentum kept)."""
    w = w.copy()
    start = 0
    for end in range(4):
        if end < 3 and modes[end] == STUCK:
            continue
        g = slice(start, end + 1)
        w[g] = np.sum(J[g] * w[g]) / J[g].sum()
        start = end + 1
    return w


def _consistent(t, w, modes, at_zero, phase):
    a, T = dynamics(t, w, modes, phase)
    for k in at_zero:
        if modes[k] == STUCK and abs(T[k]) > _limit(t, k, phase):
            return False
        if modes[k] in (FORWARD, BACKWARD) and modes[k] * (a[k + 1] - a[k]) <= 0:
            return False
    return True


def _resolve(t, w, modes, allowed, phase, engaged=None):
    """New modes at an event: all clutches at w_rel = 0 decided together.

    allowed: clutch -> the modes it may take, in order of preference (default: stuck, +1, −1).
    engaged: clutch -> whether it is engaged, where a located release or engage says so
    (there fn is 0 to rounding, of either sign).
    """
    fn = normal_forces(t, phase)
    engaged = {k: fn[k] > 0 for k in range(3)} | (engaged or {})
    w_rel = w[1:] - w[:-1]
    new = list(modes)
    at_zero = []
    for k in range(3):
        if not engaged[k]:
            new[k] = FREE
        elif k in allowed or modes[k] == STUCK or abs(w_rel[k]) <= W_ZERO:
            at_zero.append(k)
        elif modes[k] == FREE:
            new[k] = FORWARD if w_rel[k] > 0 else BACKWARD
    choices = [allowed.get(k, (STUCK, FORWARD, BACKWARD)) for k in at_zero]
    combos = sorted(itertools.product(*choices), key=lambda c: sum(m != STUCK for m in c))
    for combo in combos:
        trial = list(new)
        for k, m in zip(at_zero, combo):
            trial[k] = m
        if _consistent(t, _project(w, trial), trial, at_zero, phase):
            return trial
    raise RuntimeError(f'no consistent clutch modes at t = {t!r} s for clutches '
                       f'{[k + 1 for k in at_zero]} (w = {w.tolist()}, modes {modes})')


@dataclass
class _Segment:
    t0: float
    t1: float
    modes: tuple
    sol: object          # scipy OdeSolution over [t0, t1]


def _segment_at(segments: list[_Segment], t: float) -> _Segment:
    for s in reversed(segments):         # the later segment at an event: right-continuous
        if s.t0 <= t <= s.t1:
            return s
    raise ValueError(f't = {t!r} s is outside the solution [0, {segments[-1].t1}] s')


@dataclass
class Solution:
    """The run on its output grid, with the events and what is needed to evaluate it anywhere.

    t: output times (s), 0 to t_end every dt, t_end included. w: speeds of J1..J4 (rad/s), one
    row per time. modes: modes of clutch 1..3 at each time, taken just after any event at that
    time. events: the mode changes in order. input_work, kinetic_energy: J. dissipated: J per
    clutch, one row per time. projection_loss: J removed by the stick projections.
    """
    t: np.ndarray
    w: np.ndarray
    modes: np.ndarray
    events: list[Event]
    input_work: np.ndarray
    kinetic_energy: np.ndarray
    dissipated: np.ndarray
    projection_loss: float
    phase: float
    n_rhs: int
    segments: list[_Segment] = field(repr=False)

    def state(self, t: float) -> np.ndarray:
        """[w1..w4 (rad/s), input work, dissipation 1..3 (J)] at time t (s), by dense output."""
        return _segment_at(self.segments, t).sol(t)

    def speeds(self, t) -> np.ndarray:
        """Speeds of J1..J4 (rad/s) at time(s) t (s): shape (4,) or (len(t), 4)."""
        if np.ndim(t) == 0:
            return self.state(float(t))[:4]
        return np.array([self.state(float(x))[:4] for x in t])

    def modes_at(self, t: float) -> tuple:
        """Modes of clutch 1..3 at time t (s), just after any event at t."""
        return _segment_at(self.segments, t).modes

    def dynamics_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations of J1..J4 (rad/s²) and clutch torques (N·m) at time t (s)."""
        s = _segment_at(self.segments, t)
        return dynamics(t, s.sol(t)[:4], s.modes, self.phase)


def solve(t_end: float = 1.5, rtol: float = 1e-10, atol: float = 1e-12, phase: float = PHASE_MSL3,
          dt: float = 1e-3, method: str = 'DOP853') -> Solution:
    """Solve CoupledClutches from 0 to t_end with located mode changes.

    Parameters
    ----------
    t_end: end time (s), > 0.
    rtol, atol: solve_ivp's tolerances (atol in rad/s and J).
    phase: phase of clutch 1's normal-force sine (rad): PHASE_MSL3 (1.57, the FMI Cross-Check
        data's model) or PHASE_MSL4 (π/2).
    dt: output grid step (s), > 0.
    method: solve_ivp method with dense output ('DOP853', 'Radau', ...).
    """
    for name, value in (('t_end', t_end), ('rtol', rtol), ('atol', atol), ('dt', dt)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f'{name} must be a finite number > 0, got {value!r}')
    if not (isinstance(phase, (int, float)) and math.isfinite(phase)):
        raise ValueError(f'phase must be a finite number (rad), got {phase!r}')

    t = 0.0
    w = W0.copy()
    modes = tuple(_resolve(t, w, [FREE] * 3, {}, phase))
    y = np.concatenate([w, np.zeros(4)])
    events: list[Event] = []
    segments: list[_Segment] = []
    projection_loss = 0.0
    n_rhs = 0
    stops = sorted({s for s in STEP_TIMES if s is not None and 0 < s < t_end} | {t_end})
    same_instant = 0
    while t < t_end:
        stop = next(s for s in stops if s > t)
        funcs = _event_functions(modes, phase)
        r = solve_ivp(_rhs, (t, stop), y, method=method, rtol=rtol, atol=atol, dense_output=True,
                      events=funcs, args=(modes, phase))
        if r.status < 0:
            raise RuntimeError(f'solve_ivp failed after t = {t!r} s: {r.message}')
        n_rhs += r.nfev
        t_new, y = float(r.t[-1]), r.y[:, -1].copy()
        if t_new > t:
            segments.append(_Segment(t, t_new, modes, r.sol))
        same_instant = same_instant + 1 if t_new == t else 0
        if same_instant > MAX_EVENTS_AT_ONE_INSTANT:
            raise RuntimeError(f'the clutch modes do not settle at t = {t!r} s (modes {modes})')
        t = t_new
        if r.status == 1:                 # a located event
            fired = [g.tag for g, te in zip(funcs, r.t_events) if len(te)]
            allowed, engaged = {}, {}
            for kind, k in fired:
                if kind in ('release', 'engage'):
                    engaged[k] = kind == 'engage'
                elif kind == 'stick':     # w_rel reached 0 and would change sign if it slid on
                    allowed[k] = (STUCK, -modes[k])
                elif kind == 'break':
                    T = dynamics(t, y[:4], modes, phase)[1][k]
                    allowed[k] = (FORWARD, BACKWARD) if T > 0 else (BACKWARD, FORWARD)
        elif t < t_end:                   # a step of a normal force
            allowed, engaged = {}, {}
        else:
            break
        new = tuple(_resolve(t, y[:4], modes, allowed, phase, engaged))
        w_proj = _project(y[:4], new)
        # a momentum-keeping projection removes ½·Σ J·(w − w_group)² exactly
        projection_loss += 0.5 * np.sum(J * (y[:4] - w_proj) ** 2)
        y[:4] = w_proj
        events += [Event(t, k + 1, old, m) for k, (old, m) in enumerate(zip(modes, new)) if old != m]
        modes = new

    n = int(math.floor(t_end / dt + 1e-9))
    grid = np.arange(n + 1) * dt
    if grid[-1] < t_end - 1e-12:
        grid = np.append(grid, t_end)
    at = [_segment_at(segments, float(x)) for x in grid]
    states = np.array([s.sol(float(x)) for s, x in zip(at, grid)])
    return Solution(t=grid, w=states[:, :4], modes=np.array([s.modes for s in at], int),
                    events=events, input_work=states[:, 4],
                    kinetic_energy=0.5 * np.sum(J * states[:, :4] ** 2, axis=1),
                    dissipated=states[:, 5:8], projection_loss=projection_loss, phase=phase,
                    n_rhs=n_rhs, segments=segments)


if __name__ == '__main__':
    import time
    t0 = time.perf_counter()
    s = solve()
    elapsed = time.perf_counter() - t0
    print(f'solved in {elapsed:.2f} s, {s.n_rhs} right-hand-side calls, {len(s.segments)} segments')
    for e in s.events:
        print(f'  t = {e.time:.12f} s  clutch {e.clutch}: {e.old:+d} -> {e.new:+d}')
    ke0 = s.kinetic_energy[0]
    print('final speeds', s.w[-1])
    print('input work', s.input_work[-1], 'ΔKE', s.kinetic_energy[-1] - ke0,
          'dissipated', s.dissipated[-1], 'projection loss', s.projection_loss)
