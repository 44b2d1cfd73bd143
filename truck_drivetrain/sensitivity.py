"""Forward sensitivity of the vehicle acceleration to a model parameter (Table 2, Figs 13-14).

The sensitivity function of the acceleration a(t) = r_d·q11''(t) to a
parameter p along a scenario is

    S_p(t) = ∂a(t)/∂p,  in (m/s²) per unit of p,

and its normalised (relative) form is (p / max_t |a|)·S_p(t), dimensionless.

It is computed exactly, not by perturbing and re-running: the drivetrain is
``x' = A x + B u`` with u = [M_e, Q11(x)] (see :mod:`truck_drivetrain.model`),
discretised by the zero-order hold over the integrator step h,

    x_{k+1} = A_d x_k + B_d u_k,   A_d = e^{Ah},  B_d = ∫_0^h e^{As} ds B.

Differentiating that recursion with respect to p gives the forward
sensitivity s_k = ∂x_k/∂p of the *discrete* trajectory the simulator
computes:

    s_{k+1} = A_d s_k + (∂A_d/∂p) x_k + (∂B_d/∂p) u_k + B_d (∂u_k/∂x s_k + ∂u_k/∂p)
    S_p,k   = C_a s_k + (∂C_a/∂p) x_k + (∂D_a/∂p) u_k + D_a (∂u_k/∂x s_k + ∂u_k/∂p)

∂A_d/∂p and ∂B_d/∂p come out of one matrix exponential (Van Loan's block
form of the augmented system [x; s], whose lower-left block is the Fréchet
derivative of e^{Ah} in the direction (∂A/∂p)·h). ∂A/∂p, ∂B/∂p, ∂C_a/∂p,
∂D_a/∂p and the resistance torque's coefficients are differentiated by the
complex step (p → p + i·10⁻³⁰, derivative = imaginary part / 10⁻³⁰), exact to
rounding because :class:`~truck_drivetrain.model.System` (the one model) is
complex-safe. The run starts in the static equilibrium at M_e(0), which
depends on p too: s_0 = ∂x_0/∂p (for the paper model
∂q_0/∂p = K⁻¹ (∂F/∂p u_0 + F ∂u_0/∂p − ∂K/∂p q_0); see docs/sensitivity.md).

Units: stiffness p in N·m/rad gives S_p in rad/(N·s²), damping in N·m·s/rad
gives rad/(N·s³), which are the units the paper's Table 2 note prints.
:func:`sensitivity_unit` names the unit for every parameter.

Many parameter values (and many parameters) run together: each lane of a
batch is one (parameter set, parameter direction) pair, and one compiled loop
advances all lanes, lane index innermost so that it vectorises.
"""
from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .discretize import zoh
from .model import System
from .model.elements import njit as _njit, q11_dual_lanes
from .params import (DRIVELINE_SPECS, PLANT_KEYS, ParameterError, Params, check_relations, check_runner_value, runner_parameters,
                     runner_spec, split_plant)
from .run import Run

__all__ = ['SensitivityResult', 'Table2Row', 'TABLE2', 'TABLE2_COLUMNS', 'COMPLEX_STEP',
           'known_parameters', 'parameter_unit', 'sensitivity_unit', 'variant_values', 'refuse_switching',
           'mode_changes', 'refuse_mode_changes',
           'check_value', 'parameter_grid', 'default_range', 'simulate_sensitivity', 'single_threaded_blas', 'sensitivity', 'table2', 'table2_grid',
           'write_table2', 'table2_markdown', 'plot_sensitivity']

#: Imaginary step of the complex-step derivative (absolute; no cancellation, so tiny is safe).
COMPLEX_STEP = 1e-30

#: Lanes per call of the compiled loop: enough to vectorise, few enough to stay in L1/L2 cache.
LANES = 64

# ----------------------------------------------------------------------------------------------
# Parameters: names, units, values
# ----------------------------------------------------------------------------------------------

def known_parameters() -> tuple[str, ...]:
    """Every parameter a sensitivity can address: Table 1's names and ``c_u`` (params.runner_parameters)."""
    return runner_parameters('sensitivity')


def parameter_unit(name: str) -> str:
    """SI unit of the parameter ``name`` as the spec table states it (a sweep's columns' too)."""
    return runner_spec('sweep', name).unit.replace(' (as printed)', '')


# (m/s²) divided by the parameter's unit, simplified (N = kg·m/s²).
_SENS_UNITS = {
    'N·m/rad': 'rad/(N·s²)',
    'N·m·s/rad': 'rad/(N·s³)',
    'kg·m²': '1/(kg·m·s²)',
    'kg': 'm/(kg·s²)',
    'm': '1/s²',
    '-': 'm/s²',
    'N·m': '1/(kg·m)',
    'm/s²': '-',
    'N·s²/m²': 'm²/(kg·s²)',
    'rad': 'm/(s²·rad)',
    'N/m': 'm²/(N·s²)',
    'm/s': '1/s',
    's': 'm/s³',
}


def sensitivity_unit(name: str) -> str:
    """Unit of S_p = ∂a/∂p for parameter ``name``: (m/s²) per unit of p, simplified.

    >>> sensitivity_unit('c_s'), sensitivity_unit('k34')
    ('rad/(N·s²)', 'rad/(N·s³)')
    """
    return _SENS_UNITS[parameter_unit(name)]


def refuse_switching(system: System, by: str, locked_ok: bool = False) -> None:
    """Refuse, in one line naming them, the switching elements ``by`` ('a sensitivity', 'a sweep') does not step.

    ``system`` is the model's :class:`~truck_drivetrain.model.System`.
    Those are friction clutches, and every dead zone beyond the HIL plant's
    one (truck_drivetrain.plant steps one, with its contact changes
    located). With ``locked_ok`` the clutches and the gearbox pass (the
    runner takes their locked linear model where no mode changes) but a dead
    zone beside them does not. Raises ParameterError.
    """
    extra = [] if locked_ok else [f"friction clutch '{el.name}'" for el, _ in system.clutches]
    if locked_ok and (system.clutches or system.gearbox is not None) and system.dead_zones:
        extra += [f"backlash at '{system.dead_zones[0][0].name}' beside the clutch or gearbox"]
    if len(system.dead_zones) > 1:
        extra += [f"{len(system.dead_zones)} dead zones ({', '.join(el.name for el, _ in system.dead_zones)})"]
    if extra:
        raise ParameterError(f"{by} of a model with {' and '.join(extra)} is not implemented: those switch mode "
                             'with the state (a clutch between stick, slip and free), which it does not step '
                             'nor differentiate across; run the model with simulate')


#: The clutch's and the gearbox's parameters: structure (scalars shared by a batch), not lane columns.
_DRIVELINE = frozenset(s.name for s in DRIVELINE_SPECS)


def _driveline_on(system: System) -> bool:
    return bool(system.clutches) or system.gearbox is not None


def mode_changes(values: Mapping[str, float], variant, scenario: Run) -> list:
    """The hybrid engine's mode changes along ``scenario`` for the parameter set ``values`` of ``variant``.

    ``values``: one set (Params.as_dict() form; a 'c_u' entry overrides eq 9);
    ``variant``: a name or Variant. Returns the engine's located events.

    The run (its clutch and gear inputs too) starts, as a sensitivity does,
    in the static equilibrium under M_e(0) of the locked model (:mod:`truck_drivetrain.model.locked`) with
    every clutch stuck and the gearbox in the start gear. An empty list: the
    run is exactly the locked linear model's.
    """
    from .hybrid import HybridEngine
    from .model import DrivetrainModel
    from .model.locked import expand_state, locked_variant, merged_joints
    values = dict(values)
    given = {k: v for k, v in values.items() if k != 'c_u'}
    if 'c_u' in values:   # eq 9 overridden: the drive shaft c_o that gives that c_u with this c_t
        if not values['c_u'] < values['c_t']:
            raise ParameterError(f"c_u = {values['c_u']:g} N·m/rad >= c_t = {values['c_t']:g}: no drive shaft "
                                 'gives it (1/c_u = 1/c_o + 1/c_t) for the hybrid engine\'s check of the modes')
        given['c_o'] = 1.0 / (1.0 / values['c_u'] - 1.0 / values['c_t'])
    params = Params.from_mapping(given)
    from .model import ModelError
    try:
        full = DrivetrainModel(params, variant)
        locked = System(locked_variant(variant), values)
    except ModelError as exc:   # neutral, a clutch the locked model cannot merge: the caller's input
        raise ParameterError(str(exc)) from None
    m0 = float(np.real(scenario.torque_coefficients(values) @ scenario.torque_basis()[1]))
    z0 = np.zeros(full.n * 2)
    z0[:] = expand_state(locked.equilibrium(m0)[0], locked.joints, full.joints,
                         merged_joints(full.definition, full.system.layout))
    eng = HybridEngine(full, scenario.step)
    if eng.lag:
        raise ParameterError('a sensitivity of a model with a clutch or gearbox and engine_lag is not implemented; '
                             'set engine_lag to 0')
    inputs = scenario.element_inputs(eng.inputs, defaults=eng.input_defaults)
    eng.reset(z0, m0, inputs[:, 0] if inputs.shape[1] else None)
    G, _ = scenario.torque_basis()
    eng.run(np.real(scenario.torque_coefficients(values)) @ G, scenario.steps_per_record, inputs)
    return eng.events


def refuse_mode_changes(events, by: str) -> None:
    """Refuse, in one line naming how many and the first, a run whose hybrid engine changed mode.

    ``events``: :func:`mode_changes`'s list (empty: nothing refused); ``by``
    names the runner ('a sensitivity'). Raises ParameterError.
    """
    if events:
        e = events[0]
        raise ParameterError(
            f'{by} across mode changes is not implemented (the derivative jumps where a clutch slips or the '
            f'gear changes): this run changes mode {len(events)} time(s), first at t = {e.time:.4f} s '
            f'({e.element} {e.old} -> {e.new}); choose a run that keeps the clutch locked and the gear engaged')


def _check_name(name: str) -> None:
    runner_spec('sensitivity', name)


def check_value(name: str, value) -> float:
    """Validate ``value`` of parameter ``name`` and return it as a float.

    As params.validate_value; c_u must be finite and > 0. Raises ParameterError.
    """
    return check_runner_value('sensitivity', name, value)


def variant_values(params: Params | Mapping[str, float], overrides: Mapping[str, float] | None = None
                   ) -> dict[str, float]:
    """The plain dict of one parameter set: ``params`` with ``overrides`` applied and validated.

    ``params`` is a Params or its ``as_dict()`` (already valid; the dict is
    faster when building thousands of variants).

    A 'c_u' override bypasses eq 9 (c_o and c_t then no longer matter).
    Each override is checked as Params checks it, and so is the one
    constraint between parameters (M_emin <= M_emax).
    """
    values = params.as_dict() if isinstance(params, Params) else dict(params)
    if not overrides:
        return values
    for k, v in overrides.items():
        values[k] = check_value(k, v)
    check_relations(values)
    return values


def parameter_grid(name: str, vmin: float, vmax: float, points: int) -> np.ndarray:
    """``points`` evenly spaced values of ``name`` from vmin to vmax (SI), each validated.

    Raises ParameterError for an unknown name, vmin >= vmax, points < 2 or a
    value the parameter cannot take (a negative stiffness, say).
    """
    _check_name(name)
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
        raise ParameterError(f'points = {points!r} for {name}; expected a whole number >= 2')
    for label, v in (('minimum', vmin), ('maximum', vmax)):
        if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise ParameterError(f'{label} of {name} = {v!r}; expected a finite number in {parameter_unit(name)}')
    if not vmin < vmax:
        raise ParameterError(f'range of {name}: minimum {vmin:g} >= maximum {vmax:g}; expected minimum < maximum')
    grid = np.linspace(float(vmin), float(vmax), int(points))
    for v in grid:
        try:
            check_value(name, float(v))
        except ParameterError as exc:
            raise ParameterError(f'range {vmin:g} .. {vmax:g} of {name} holds a value it cannot take: {exc}') \
                from None
    return grid


def default_range(name: str, params: Params) -> tuple[float, float]:
    """The range a sensitivity study of ``name`` uses when none is given, SI.

    Table 2's printed range for its thirteen parameters; otherwise the same
    rule the paper's ranges follow, 0.7 to 1.4 times the value in ``params``.
    """
    row = _TABLE2_BY_NAME.get(name)
    if row is not None:
        return row.minimum, row.maximum
    nominal = params.c_u if name == 'c_u' else getattr(params, name)
    if not (math.isfinite(nominal) and nominal != 0):
        raise ParameterError(f'{name} = {nominal!r} has no default range (0.7x to 1.4x of it is not a '
                             'range); give --min and --max')
    lo, hi = sorted((0.7 * nominal, 1.4 * nominal))
    return lo, hi


def _run_for(run: Run | None, by: str) -> Run:
    """``run`` (default: the paper's, Run()), refused unless it is what sensitivities compute along.

    The run's manoeuvre (default the paper's pulse at each variant's own
    M_emin and M_emax, so that those are parameters like any other) from
    the static equilibrium under M_e(0), exact zero-order hold.
    """
    run = Run() if run is None else run
    if not isinstance(run, Run):
        raise ParameterError(f'run = {run!r}; expected a truck_drivetrain.run.Run')
    if run.inputs:   # a clutch or gear profile: honoured where it changes no mode (mode_changes says)
        run.replace(inputs=None).exact_from_equilibrium(by)
        return run
    return run.exact_from_equilibrium(by)


def single_threaded_blas():
    """A context in which BLAS/LAPACK run on one thread (threadpoolctl, when installed).

    The batch set-up does thousands of 12x12..28x28 products, eigen-decompositions and
    matrix exponentials; a multi-threaded BLAS spends more on waking its threads than on
    such matrices (5x-40x slower on a busy 2-core machine). Dask workers already run
    with one BLAS thread; this gives the in-process run the same.
    """
    controller = _threadpool_controller()
    if controller is None:  # pragma: no cover - optional: only speed depends on it
        import contextlib
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api='blas')


@functools.lru_cache(maxsize=1)
def _threadpool_controller():
    # Finding the loaded BLAS libraries walks the process's shared objects (milliseconds);
    # once is enough, they are loaded with numpy and scipy.
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover
        return None
    return ThreadpoolController()


# ----------------------------------------------------------------------------------------------
# The compiled loop: state and sensitivity of many lanes together
# ----------------------------------------------------------------------------------------------

@_njit
def _run_sensitivity(Ad, Bd, dAd, dBd, Ca, Da, dCa, dDa, rc, drc, iw,
                     x0, s0, G, tc, dtc, spr, out_a, out_s):
    """Advance all lanes; lane index last in every array (n2, ..., L), so the lane loop vectorises.

    out_a[r, l], out_s[r, l]: a and S_p at the start of record r, under the
    torque applied from that instant (as simulation.simulate records it).
    """
    n2, L = x0.shape
    nb = G.shape[0]
    x = x0.copy()
    s = s0.copy()
    y = np.empty((n2, L))
    ys = np.empty((n2, L))
    me = np.empty(L)
    dme = np.empty(L)
    q = np.empty(L)
    dq = np.empty(L)
    k = 0
    for r in range(out_a.shape[0]):
        for _ in range(spr):
            for l in range(L):
                acc = 0.0
                dacc = 0.0
                for b in range(nb):
                    acc += tc[b, l] * G[b, k]
                    dacc += dtc[b, l] * G[b, k]
                me[l] = acc
                dme[l] = dacc
            # Q11 and its derivative (dual numbers): through the wheel speed and the coefficients.
            q11_dual_lanes(rc, drc, x[iw], s[iw], q, dq)
            if k % spr == 0:
                for l in range(L):
                    out_a[r, l] = Da[0, l] * me[l] + Da[1, l] * q[l]
                    out_s[r, l] = (dDa[0, l] * me[l] + dDa[1, l] * q[l]
                                   + Da[0, l] * dme[l] + Da[1, l] * dq[l])
                for j in range(n2):
                    for l in range(L):
                        out_a[r, l] += Ca[j, l] * x[j, l]
                        out_s[r, l] += dCa[j, l] * x[j, l] + Ca[j, l] * s[j, l]
            for i in range(n2):
                for l in range(L):
                    y[i, l] = Bd[i, 0, l] * me[l] + Bd[i, 1, l] * q[l]
                    ys[i, l] = (dBd[i, 0, l] * me[l] + dBd[i, 1, l] * q[l]
                                + Bd[i, 0, l] * dme[l] + Bd[i, 1, l] * dq[l])
                for j in range(n2):
                    for l in range(L):
                        y[i, l] += Ad[i, j, l] * x[j, l]
                        ys[i, l] += dAd[i, j, l] * x[j, l] + Ad[i, j, l] * s[j, l]
            for i in range(n2):
                for l in range(L):
                    x[i, l] = y[i, l]
                    s[i, l] = ys[i, l]
            k += 1


def _lanes_last(stack: np.ndarray) -> np.ndarray:
    # (L, ...) -> (..., L), contiguous
    return np.ascontiguousarray(np.moveaxis(np.asarray(stack), 0, -1))


def _lane_arrays(lanes, variant, scenario: Run, G0: np.ndarray) -> tuple:
    """Every per-lane input of :func:`_run_sensitivity` up to ``x0, s0``, then ``tc, dtc``; lanes last.

    The chunk's lanes are one batched :class:`~truck_drivetrain.model.System` (the values) and one
    complex one (each lane's parameter stepped by i·COMPLEX_STEP, the others real): the derivative
    of every matrix, coefficient and the equilibrium is the complex system's imaginary part.
    """
    h = scenario.step
    for values, name in lanes:
        plant = {k: v for k, v in split_plant(values)[1].items() if k not in _DRIVELINE}
        if plant:
            raise ParameterError(
                'sensitivity takes the linear model only, not the HIL plant (' + ', '.join(
                    f'{k} = {v!r}' for k, v in plant.items()) + '): across contact changes of the backlash '
                'the derivatives would need the dead zone\'s jump conditions, which are not implemented; '
                'set the plant parameters to 0')
    keys = [k for k in lanes[0][0] if k not in PLANT_KEYS]
    for values, name in lanes:
        if name is not None and name not in values:
            raise ParameterError(f"parameter '{name}' is not in the parameter set; "
                                 f"known parameters: {', '.join(known_parameters())}")
    batch = {k: np.array([values[k] for values, _ in lanes], float) for k in keys}
    cbatch = {k: col.astype(complex) for k, col in batch.items()}
    for l, (_, name) in enumerate(lanes):
        if name is not None:
            cbatch[name][l] += 1j * COMPLEX_STEP
    # the clutch and gearbox values: the structure of the (locked) model, shared by the chunk's lanes
    fixed = {k: lanes[0][0][k] for k in _DRIVELINE if k in lanes[0][0]}
    batch.update(fixed)
    cbatch.update(fixed)
    ss, css = System(variant, batch), System(variant, cbatch)
    tc = np.array([np.real(scenario.torque_coefficients({k: batch[k][l] for k in keys}))
                   for l in range(len(lanes))])
    ctc = np.array([scenario.torque_coefficients({k: cbatch[k][l] for k in keys}) for l in range(len(lanes))])
    dtc = np.imag(ctc) / COMPLEX_STEP
    x0 = ss.equilibrium(tc @ G0)
    s0 = np.imag(css.equilibrium(ctc @ G0)) / COMPLEX_STEP

    def d(f):
        return np.imag(getattr(css, f)) / COMPLEX_STEP

    # The augmented system [x; s] = [[A, 0], [dA, A]] [x; s] + [[B, 0], [dB, B]] [u; du]: its
    # exact discretisation's lower-left blocks are the Fréchet derivatives of (Ad, Bd) along p.
    n2 = ss.A.shape[1]
    A_aug = np.zeros((len(lanes), 2 * n2, 2 * n2))
    A_aug[:, :n2, :n2] = ss.A
    A_aug[:, n2:, :n2] = d('A')
    A_aug[:, n2:, n2:] = ss.A
    B_aug = np.zeros((len(lanes), 2 * n2, 4))
    B_aug[:, :n2, :2] = ss.B
    B_aug[:, n2:, :2] = d('B')
    B_aug[:, n2:, 2:] = ss.B
    e_A, e_B = zoh(A_aug, B_aug, h)
    Ad, dAd = e_A[:, :n2, :n2], e_A[:, n2:, :n2]
    Bd, dBd = e_B[:, :n2, :2], e_B[:, n2:, :2]
    iw = n2 // 2 + ss.wheel   # the wheel speed q11' in the state vector
    return (_lanes_last(Ad), _lanes_last(Bd), _lanes_last(dAd), _lanes_last(dBd),
            _lanes_last(ss.C_a), _lanes_last(ss.D_a), _lanes_last(d('C_a')), _lanes_last(d('D_a')),
            _lanes_last(ss.rc), _lanes_last(d('rc')), iw,
            _lanes_last(x0), _lanes_last(s0)), (_lanes_last(tc), _lanes_last(dtc))


def simulate_sensitivity(lanes: Sequence[tuple[Mapping[str, float], str | None]],
                         run: Run | None = None) -> tuple[np.ndarray, np.ndarray]:
    """a(t) and S_p(t) for many (parameter set, parameter) lanes, at the run's record instants.

    Parameters
    ----------
    lanes : sequence of (values, name)
        ``values``: a full parameter dict (see :func:`variant_values`);
        ``name``: the parameter to differentiate by, or None (S = 0).
    run : Run, default the paper's (``Run()``)
        Model variant (``run.model``), manoeuvre, duration, step and rate;
        exact zero-order hold from the equilibrium (anything else is refused).

    Returns
    -------
    a : ndarray (len(lanes), n_records)
        Vehicle acceleration, m/s².
    S : ndarray (len(lanes), n_records)
        ∂a/∂p, (m/s²) per unit of each lane's parameter (:func:`sensitivity_unit`).
    """
    scenario = _run_for(run, 'a sensitivity')
    variant = scenario.model
    lanes = list(lanes)
    # the elements come of the truck's structure and of the plant's and driveline's values, not of Table 1's
    seen, switched = set(), []
    for values, _ in lanes:
        plant = repr(sorted(split_plant(values)[1].items()))
        if plant not in seen:
            seen.add(plant)
            system = System(variant, values)
            refuse_switching(system, 'a sensitivity', locked_ok=True)
            if _driveline_on(system):
                other = sorted(k for k in split_plant(values)[1] if k not in _DRIVELINE)
                if other:
                    raise ParameterError(f"a sensitivity of a model with a clutch or gearbox and the HIL plant's "
                                         f"{', '.join(other)} is not implemented; set those to their off values")
                switched.append(plant)
    if scenario.inputs and len(switched) < len(seen):
        scenario.element_inputs((), 0)   # a set without clutch or gearbox reads none: refused, named
    if switched:
        # exact on the locked linear model, where the hybrid run of each set changes no mode
        from .model.locked import locked_variant
        checked = set()
        for values, _ in lanes:
            key = repr(sorted(values.items()))
            if key not in checked and repr(sorted(split_plant(values)[1].items())) in switched:
                checked.add(key)
                refuse_mode_changes(mode_changes(values, variant, scenario), 'a sensitivity')
        variant = locked_variant(variant)
    if any(k not in _DRIVELINE for values, _ in lanes for k in split_plant(values)[1]):
        # the HIL plant: lane by lane through its exact steps (truck_drivetrain.plant), correct
        # through the engine lag and delay; a contact change of the backlash is refused there
        from .plant import plant_sensitivity
        out = [plant_sensitivity(values, name or 'M_emin', variant, scenario) for values, name in lanes]
        a = np.array([o[0] for o in out])
        S = np.array([o[1] if name is not None else np.zeros_like(o[1]) for o, (_, name) in zip(out, lanes)])
        return a, S
    if not lanes:
        raise ParameterError('no parameter sets to run; expected at least one')
    G, G0 = scenario.torque_basis()
    P, R = len(lanes), scenario.n_records
    a = np.empty((P, R))
    S = np.empty((P, R))
    # lanes with the same parameter names form one batch (a 'c_u' entry replaces eq 9 in its lanes)
    groups: dict[tuple, list[int]] = {}
    for i, (values, _) in enumerate(lanes):
        groups.setdefault((tuple(values), repr([values.get(k) for k in sorted(_DRIVELINE)])), []).append(i)
    for members in groups.values():
        for start in range(0, len(members), LANES):
            idx = members[start:start + LANES]
            chunk = [lanes[i] for i in idx]
            # A lane's arithmetic is the same in the vectorised loop body and in its scalar
            # remainder (plain IEEE operations in the same order), so a lane's result does not
            # depend on the batch it is in (tested).
            with single_threaded_blas():
                per_lane, (tc, dtc) = _lane_arrays(chunk, variant, scenario, G0)
            # records-major output: each record's lanes are written contiguously
            out_a = np.empty((R, len(chunk)))
            out_s = np.empty((R, len(chunk)))
            _run_sensitivity(*per_lane, G, tc, dtc, scenario.steps_per_record, out_a, out_s)
            a[idx] = out_a.T
            S[idx] = out_s.T
    return a, S


# ----------------------------------------------------------------------------------------------
# One parameter over a range
# ----------------------------------------------------------------------------------------------

@dataclass
class SensitivityResult:
    """S_p(t) of one parameter at several of its values (SI units).

    Attributes
    ----------
    parameter : str
    unit : str
        Unit of the parameter.
    sensitivity_unit : str
        Unit of S_p (:func:`sensitivity_unit`).
    values : ndarray (P,)
        The parameter values, in ``unit``.
    t : ndarray (R,), s
    torque : ndarray (P, R), N·m, M_e applied from each instant
    acceleration : ndarray (P, R), m/s²
    sensitivity : ndarray (P, R), ``sensitivity_unit``
    """

    parameter: str
    unit: str
    sensitivity_unit: str
    values: np.ndarray
    t: np.ndarray
    torque: np.ndarray
    acceleration: np.ndarray
    sensitivity: np.ndarray
    variant: str = 'paper'
    scenario: str = 'paper'

    @property
    def max_abs_acceleration(self) -> np.ndarray:
        """max_t |a| per value, m/s²."""
        return np.max(np.abs(self.acceleration), axis=1)

    @property
    def normalised(self) -> np.ndarray:
        """(p / max_t |a|)·S_p(t), dimensionless (nan where a is identically 0)."""
        amax = self.max_abs_acceleration
        with np.errstate(divide='ignore', invalid='ignore'):
            scale = np.where(amax > 0, self.values / amax, np.nan)
        return scale[:, None] * self.sensitivity

    @property
    def max_abs_sensitivity(self) -> np.ndarray:
        """max_t |S_p(t)| per value (the paper's 'maximum value of sensitivity function')."""
        return np.max(np.abs(self.sensitivity), axis=1)

    @property
    def max_abs_normalised(self) -> np.ndarray:
        """max_t |(p / max|a|)·S_p(t)| per value, dimensionless."""
        return np.max(np.abs(self.normalised), axis=1)

    @property
    def index_of_max(self) -> int:
        """Index into ``values`` of the largest max_t |S_p| (the first, on ties)."""
        return int(np.argmax(self.max_abs_sensitivity))

    @property
    def max(self) -> float:
        """The largest max_t |S_p(t)| over the values."""
        return float(self.max_abs_sensitivity[self.index_of_max])

    @property
    def at_value(self) -> float:
        """The parameter value where :attr:`max` occurs."""
        return float(self.values[self.index_of_max])

    def as_dict(self) -> dict:
        """The JSON form: parameter, units, values, per-value maxima, the overall max and where."""
        norm = self.max_abs_normalised
        finite = np.isfinite(norm)
        k_norm = int(np.argmax(np.where(finite, norm, -np.inf))) if finite.any() else None
        return {
            'parameter': self.parameter,
            'unit': self.unit,
            'sensitivity_unit': self.sensitivity_unit,
            'model': self.variant,
            'scenario': self.scenario,
            'values': [float(v) for v in self.values],
            'max_abs_sensitivity': [float(v) for v in self.max_abs_sensitivity],
            'max_abs_normalised': [float(v) if np.isfinite(v) else None for v in norm],
            'max_abs_acceleration': [float(v) for v in self.max_abs_acceleration],
            'max': self.max,
            'at_value': self.at_value,
            'max_normalised': float(norm[k_norm]) if k_norm is not None else None,
            'at_value_normalised': float(self.values[k_norm]) if k_norm is not None else None,
        }


def sensitivity(name: str, values, *, params: Params | None = None,
                run: Run | None = None) -> SensitivityResult:
    """S_p(t) = ∂a/∂p of parameter ``name`` at each of ``values`` (SI), along ``run``.

    Every other parameter keeps its value in ``params`` (default Table 1);
    ``run`` is the model variant, manoeuvre, duration, step and rate
    (default the paper's, ``Run()``).

    Examples
    --------
    >>> r = sensitivity('c2', [693000.0], run=Run(duration=10.0))
    >>> r.sensitivity_unit
    'rad/(N·s²)'
    """
    params = params or Params()
    _check_name(name)
    values = np.atleast_1d(np.asarray(values, dtype=float))
    lanes = [(variant_values(params, {name: float(v)}), name) for v in values]
    run = _run_for(run, 'a sensitivity')
    a, S = simulate_sensitivity(lanes, run)
    torque = np.array([run.torque(v) for v, _ in lanes])
    return SensitivityResult(name, parameter_unit(name), sensitivity_unit(name), values, run.t,
                             torque, a, S, run.model, run.name)


# ----------------------------------------------------------------------------------------------
# Table 2
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Table2Row:
    """One row of the paper's Table 2, as printed (SI: N·m/rad or N·m·s/rad)."""

    name: str
    minimum: float
    starting: float
    maximum: float
    paper_max: float       #: 'maximum value of sensitivity function', unit unclear in the paper
    paper_at_value: float  #: 'parameter at that value', as printed


#: Table 2 of the paper. Every printed range is 0.7x .. 1.4x the starting value and every
#: 'parameter at that value' is 0.7 + 0.7·24/31 = 1.2419x it (truncated to an integer): the
#: 25th of 32 points. c_u's 28798 is the exception, outside its own range: 1.2419 x 231884
#: = 287985, so the print has lost a digit; it is kept here as printed.
TABLE2: tuple[Table2Row, ...] = (
    Table2Row('c1', 350000, 500000, 700000, 40.33333187950767, 620967),
    Table2Row('c2', 485100, 693000, 970200, 40.33333222946309, 860661),
    Table2Row('c3', 350000, 500000, 700000, 40.33333186229384, 620967),
    Table2Row('c34', 3500, 5000, 7000, 40.33318706562991, 6209),
    Table2Row('c56', 3500, 5000, 7000, 40.33318715383798, 6209),
    Table2Row('c78', 3500, 5000, 7000, 40.33318758402521, 6209),
    Table2Row('c910', 3500, 5000, 7000, 40.33317993158095, 6209),
    Table2Row('c_s', 10010, 14300, 20020, 40.33331271039408, 17759),
    Table2Row('c_u', 162318, 231884, 324637, 40.33333016018359, 28798),
    Table2Row('k34', 4200, 6000, 8400, 40.33321165583845, 7451),
    Table2Row('k56', 4200, 6000, 8400, 40.33321165583845, 7451),
    Table2Row('k78', 4900, 7000, 9800, 40.33322960856957, 8693),
    Table2Row('k910', 4900, 7000, 9800, 40.33317658515675, 8693),
)
_TABLE2_BY_NAME = {r.name: r for r in TABLE2}

#: Columns of the Table 2 CSV (and of the golden file), in order.
TABLE2_COLUMNS = ('parameter', 'unit', 'sensitivity_unit', 'minimum', 'starting', 'maximum', 'points',
                  'paper_max_sensitivity', 'paper_at_value', 'max_abs_sensitivity', 'at_value',
                  'max_abs_normalised', 'at_value_normalised', 'starting_max_abs_sensitivity',
                  'starting_max_abs_normalised')


def table2_grid(row: Table2Row, points: int = 21) -> np.ndarray:
    """The values of one Table 2 row: ``points`` evenly from its printed minimum to maximum."""
    return parameter_grid(row.name, float(row.minimum), float(row.maximum), points)


def table2(points: int = 21, *, params: Params | None = None, run: Run | None = None,
           rows: Sequence[Table2Row] = TABLE2) -> list[dict]:
    """Recompute Table 2: for each row, max_t |S_p| over its printed range and where it peaks.

    All rows run as one batch (13 x ``points`` lanes, plus each row's
    starting value), with every other parameter as in ``params`` (default
    Table 1), along ``run`` (model variant, manoeuvre, duration, step, rate;
    default the paper's, ``Run()``); ``rows`` are the Table 2 rows to compute.
    Returns one dict per row with the keys of :data:`TABLE2_COLUMNS` (SI;
    normalised values dimensionless).
    """
    params = params or Params()
    run = _run_for(run, 'Table 2')
    grids = [table2_grid(row, points) for row in rows]
    lanes = []
    for row, grid in zip(rows, grids):
        lanes += [(variant_values(params, {row.name: float(v)}), row.name) for v in grid]
        lanes.append((variant_values(params, {row.name: float(row.starting)}), row.name))
    a, S = simulate_sensitivity(lanes, run)
    out, k = [], 0
    for row, grid in zip(rows, grids):
        n = len(grid) + 1
        res = SensitivityResult(row.name, parameter_unit(row.name), sensitivity_unit(row.name),
                                np.append(grid, float(row.starting)), run.t, None, a[k:k + n],
                                S[k:k + n], run.model, run.name)
        k += n
        raw, norm = res.max_abs_sensitivity, res.max_abs_normalised
        i_raw = int(np.argmax(raw[:-1]))
        i_norm = int(np.argmax(norm[:-1]))
        out.append({
            'parameter': row.name, 'unit': res.unit, 'sensitivity_unit': res.sensitivity_unit,
            'minimum': float(row.minimum), 'starting': float(row.starting), 'maximum': float(row.maximum),
            'points': len(grid), 'paper_max_sensitivity': row.paper_max,
            'paper_at_value': float(row.paper_at_value),
            'max_abs_sensitivity': float(raw[i_raw]), 'at_value': float(grid[i_raw]),
            'max_abs_normalised': float(norm[i_norm]), 'at_value_normalised': float(grid[i_norm]),
            'starting_max_abs_sensitivity': float(raw[-1]), 'starting_max_abs_normalised': float(norm[-1]),
        })
    return out


def table2_markdown(rows: Sequence[Mapping]) -> str:
    """Table 2 as Markdown (``rows`` as :func:`table2` returns them), the paper's maximum beside ours."""
    lines = [
        '| parameter | min | starting | max | paper: max of S | paper: at | ours: max\\|S_p\\| | unit | at | '
        'ours: max\\|(p/max\\|a\\|)·S_p\\| | at |',
        '|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|',
    ]
    for r in rows:
        lines.append(
            f"| {r['parameter']} | {r['minimum']:g} | {r['starting']:g} | {r['maximum']:g} | "
            f"{r['paper_max_sensitivity']:.10g} | {r['paper_at_value']:g} | {r['max_abs_sensitivity']:.6g} | "
            f"{r['sensitivity_unit']} | {r['at_value']:.6g} | {r['max_abs_normalised']:.6g} | "
            f"{r['at_value_normalised']:.6g} |")
    return '\n'.join(lines) + '\n'


def write_table2(rows: Sequence[Mapping], stem: str | Path, *, note: str = '') -> tuple[Path, Path]:
    """Write the ``rows`` of :func:`table2` to ``stem``.csv (full precision) and ``stem``.md.

    ``note`` is a line for the Markdown (how it was computed). Returns both paths.
    """
    stem = Path(stem)
    if stem.suffix.lower() in ('.csv', '.md'):
        stem = stem.with_suffix('')
    csv_path, md_path = stem.with_suffix('.csv'), stem.with_suffix('.md')
    with csv_path.open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(TABLE2_COLUMNS)
        for r in rows:
            w.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in TABLE2_COLUMNS])
    text = ('# Table 2 of the paper, recomputed\n\n'
            'max|S_p| is the largest |∂a/∂p| over the run (a in m/s²), for each of the row\'s '
            'values; "at" is the value of p where it peaks. The normalised column is '
            '(p / max|a|)·∂a/∂p, dimensionless. The paper\'s 40.33 has no stated normalisation: '
            'it cannot be compared with either column (see docs/sensitivity.md).\n\n'
            + (note + '\n\n' if note else '') + table2_markdown(rows))
    md_path.write_text(text)
    return csv_path, md_path


# ----------------------------------------------------------------------------------------------
# Figures 13-14
# ----------------------------------------------------------------------------------------------

def plot_sensitivity(result: SensitivityResult, path: str | Path, *, which: Sequence[int] | None = None,
                     zoom: tuple[float, float] | None = None) -> Path:
    """Draw S_p(t) like the paper's Figs 13-14, with the torque above it, to the PNG ``path``.

    Left column: the whole run; right column: a zoom on the first torque
    step (or ``zoom`` = (t0, t1), s), where the waveform can be read. Rows:
    M_e(t) in N·m, S_p(t) in its unit, and the normalised (p/max|a|)·S_p.

    ``which``: indices into ``result.values`` to draw (default: the first,
    the middle, the last and the one where the maximum occurs).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    P = len(result.values)
    which = sorted(set(which) if which is not None else {0, P // 2, result.index_of_max, P - 1})
    t = result.t
    if zoom is None:
        m = result.torque[which[0]]
        jumps = np.flatnonzero(np.abs(np.diff(m)) > 0)
        t0 = t[jumps[0] + 1] - 0.2 if jumps.size else t[0]
        zoom = (max(t[0], t0), min(t[-1], max(t[0], t0) + 1.5))
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex='col',
                             gridspec_kw={'height_ratios': [1, 2.2, 2.2], 'width_ratios': [2.2, 1]})
    fig.suptitle(f'Sensitivity of the vehicle acceleration to {result.parameter}: S = ∂a/∂{result.parameter} '
                 f'({result.variant} model, scenario {Path(result.scenario).name})')
    cmap = plt.get_cmap('viridis')
    norm = result.normalised
    sel = (t >= zoom[0]) & (t <= zoom[1])
    for col, mask in ((0, slice(None)), (1, sel)):
        ax_m, ax_s, ax_n = axes[:, col]
        ax_m.plot(t[mask], result.torque[which[0]][mask], color='0.3', lw=1.2, drawstyle='steps-post')
        colours = {i: cmap(0.1 + 0.8 * j / max(1, len(which) - 1)) for j, i in enumerate(which)}
        # largest amplitude first, so that the smaller curves stay visible on top of it
        for i in sorted(which, key=lambda i: -result.max_abs_sensitivity[i]):
            label = f'{result.parameter} = {result.values[i]:.6g} {result.unit}'
            if i == result.index_of_max:
                label += ' (largest max|S|)'
            ax_s.plot(t[mask], result.sensitivity[i][mask], color=colours[i], lw=0.9, label=label)
        for i in sorted(which, key=lambda i: -np.nan_to_num(result.max_abs_normalised[i])):
            ax_n.plot(t[mask], norm[i][mask], color=colours[i], lw=0.9)
        for ax in (ax_m, ax_s, ax_n):
            ax.grid(True, alpha=0.3)
            ax.axhline(0.0, color='0.6', lw=0.6)
        ax_n.set_xlabel('time t, s')
    axes[0, 0].set_ylabel('M_e, N·m')
    axes[1, 0].set_ylabel(f'∂a/∂{result.parameter}, {result.sensitivity_unit}')
    axes[2, 0].set_ylabel(f'({result.parameter}/max|a|)·∂a/∂{result.parameter}, -')
    axes[0, 0].set_title('whole run', fontsize=10)
    axes[0, 1].set_title(f'zoom {zoom[0]:.4g} to {zoom[1]:.4g} s', fontsize=10)
    axes[1, 0].legend(loc='best', fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
