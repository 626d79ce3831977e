"""Linearization of the nonlinear models at steady cruise, and the paper's printed matrices.

``linearize`` finds the steady cruise operating point at ``speed_kmh`` on the flat (the duty
that holds that speed, with the fast battery states settled and SOC / extracted charge at
their initial values), then takes the Jacobians of the kernel derivative by central
differences (validated against closed-form entries in the tests).

Both return the project's one linear model type, ``ibev_msgs_py.linear_model.LinearModel``
(deviation form ``x' = A (x - x_op) + B (u - u_op) + c`` with ``c = f(x_op, u_op)``; file
form: docs/linear_model.md). ``from ibev_plant.linearize import LinearModel`` re-exports it.
"""

from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np

from ibev_msgs_py.linear_model import LinearModel

from . import kernels as K
from .models import PURE_INTEGRATORS, PlantModel, TWIN, check_model_name, make_model
from .params import PlantParams


def _kernel_f(model: PlantModel, x: np.ndarray, u: float, grade: float = 0.0) -> np.ndarray:
    return model.derivatives(0.0, x, u, model.p, grade_frac=grade)


def _newton(resid, z0: np.ndarray, tol: float = 1e-10,
            max_iter: int = 60) -> Tuple[np.ndarray, np.ndarray]:
    """Damped Newton on a small square system with a central-difference Jacobian.

    numpy only: scipy.optimize costs a third of a second to import, more than the solve.
    Returns (z, resid(z)); the caller judges the residual.
    """
    z = np.array(z0, dtype=float)
    r = resid(z)
    n = z.size
    for _ in range(max_iter):
        if np.max(np.abs(r)) < tol:
            break
        jac = np.empty((n, n))
        for j in range(n):
            h = 1e-7 * max(abs(z[j]), 1e-3)
            zp = z.copy()
            zm = z.copy()
            zp[j] += h
            zm[j] -= h
            jac[:, j] = (resid(zp) - resid(zm)) / (2.0 * h)
        try:
            dz = np.linalg.solve(jac, -r)
        except np.linalg.LinAlgError:
            break
        step = 1.0
        while True:  # halve the step until the residual shrinks (or the step is negligible)
            z_new = z + step * dz
            r_new = resid(z_new)
            if np.linalg.norm(r_new) < np.linalg.norm(r) or step < 1e-6:
                break
            step *= 0.5
        if not np.linalg.norm(r_new) < np.linalg.norm(r):
            break  # no progress: at the rounding floor
        z, r = z_new, r_new
    return z, r


def operating_point(model: PlantModel, speed_kmh: float = 60.0) -> Tuple[np.ndarray, float]:
    """Steady cruise at ``speed_kmh`` on the flat: (x_op (n,), u_op).

    Fixed: omega_m (from the speed), the absolute wheel angle (0), SOC / Q_b (initial
    values). Solved: duty, motor current, shaft twists and speeds, RC voltages / i_1 and the
    electrolyte temperature, such that all non-integrator derivatives vanish.
    """
    if not (math.isfinite(speed_kmh) and 0.0 < speed_kmh <= 200.0):
        raise ValueError(f"speed_kmh = {speed_kmh!r}; accepted: (0, 200] km/h")
    S, Li, La = K.S, K.Li, K.La
    pr = model.params
    x = model.x0(speed_kmh / 3.6)
    om = float(x[S.OMEGA_M])
    bo = K.battery_offset(int(model.model_id))
    t_guess = model.steady_torque_nm(speed_kmh / 3.6)
    i_guess = t_guess / pr.motor.k_t_nm_per_a
    u_guess = (pr.motor.k_e_vs_per_rad * om + pr.motor.r_m_ohm * i_guess) / (
        pr.motor.k_c * pr.battery.v_nominal_v)

    unknown: List[int] = [S.I_M]
    eqs: List[int] = [S.I_M, S.OMEGA_M]
    x[S.I_M] = i_guess
    if model.flexible:
        unknown += [S.THETA_M, S.THETA_D]
        eqs += [S.OMEGA_D, S.OMEGA_W]
        tw2 = t_guess * pr.gear.n / pr.shaft.k_ds_nm_per_rad
        tw1 = t_guess * pr.gear.n_g / pr.shaft.k_ps_nm_per_rad
        x[S.THETA_D] = tw2 * pr.gear.n_t
        x[S.THETA_M] = (x[S.THETA_D] + tw1) * pr.gear.n_g
    if model.battery == "liion":
        unknown += [bo + Li.V_C1, bo + Li.V_C2]
        eqs += [bo + Li.V_C1, bo + Li.V_C2]
    elif model.battery == "leadacid":
        unknown += [bo + La.THETA_B, bo + La.I_1]
        eqs += [bo + La.THETA_B, bo + La.I_1]

    def resid(z):
        xx = x.copy()
        xx[unknown] = z[1:]
        f = _kernel_f(model, xx, z[0])
        return f[eqs]

    z0 = np.concatenate([[u_guess], x[unknown]])
    z, r = _newton(resid, z0)
    if not np.max(np.abs(r)) < 1e-7:
        raise RuntimeError(f"operating_point({model.name}, {speed_kmh} km/h): no steady cruise "
                           f"found (largest residual {np.max(np.abs(r)):.3g}, accepted: < 1e-7); "
                           "the model may not hold this speed")
    x[unknown] = z[1:]
    u = float(z[0])
    if not (0.0 < u <= 1.0):
        raise RuntimeError(f"{model.name}: holding {speed_kmh} km/h needs duty {u:.3f} "
                           f"outside (0, 1]")
    return x, u


def jacobians(model: PlantModel, x_op: np.ndarray, u_op: float,
              rel_step: float = 1e-6, grade_frac: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Central-difference Jacobians (A (n, n), B (n,)) of the physical derivative."""
    n = model.n_states
    a = np.empty((n, n))
    # unit-aware absolute floor of the perturbation
    floor = {"rad/s": 1e-3, "A": 1e-3, "rad": 1e-5, "V": 1e-5, "1": 1e-7, "degC": 1e-4,
             "C": 1e-2}
    for j in range(n):
        h = max(abs(x_op[j]) * rel_step, floor[model.state_units[j]])
        xp = x_op.copy()
        xm = x_op.copy()
        xp[j] += h
        xm[j] -= h
        a[:, j] = (_kernel_f(model, xp, u_op, grade_frac)
                   - _kernel_f(model, xm, u_op, grade_frac)) / (2.0 * h)
    hu = 1e-6
    b = (_kernel_f(model, x_op, u_op + hu, grade_frac)
         - _kernel_f(model, x_op, u_op - hu, grade_frac)) / (2.0 * hu)
    return a, b


def linearize(name: str, params: Optional[PlantParams] = None,
              speed_kmh: float = 60.0) -> LinearModel:
    """Linearize model ``name`` at steady cruise at ``speed_kmh`` on the flat.

    Parameters
    ----------
    name : str
        One of the twelve model names.
    params : PlantParams or None
        Default: the matching reconstructed Molina set.
    speed_kmh : float
        Cruise speed of the operating point.

    Returns
    -------
    LinearModel
        Source "linearized"; input is the duty u_c; SI-unit states.
    """
    check_model_name(name)
    model = make_model(name, params)
    x_op, u_op = operating_point(model, speed_kmh)
    a, b = jacobians(model, x_op, u_op)
    c_off = _kernel_f(model, x_op, u_op)
    excluded = [s for s in model.state_names if s in PURE_INTEGRATORS]
    om = x_op[K.S.OMEGA_M]
    notes = [
        f"steady cruise at {speed_kmh:g} km/h on the flat: omega_m = {om:.2f} rad/s "
        f"({om * 30.0 / math.pi:.0f} rpm), i_m = {x_op[K.S.I_M]:.2f} A, duty u_c = {u_op:.4f} "
        f"(V_m = {u_op * model.params.motor.k_c:.4f} V_b).",
        "paper's printed operating point: omega_m = 1720, i_m = 148 at a '24 V input' (units "
        "not stated). The current matches this cruise point; 1720 is neither 3000 rpm nor "
        "314 rad/s, so it is not the 60 km/h motor speed in either unit (see MODELS.md).",
        "input is the duty u_c (V_m = K_c V_b u_c); states in SI units; Jacobians by central "
        "differences of the kernel derivative.",
        f"excluded (pure integrators, uncontrollable in LQI): {', '.join(excluded) or 'none'}.",
    ]
    if model.output_kind == "speed":
        s2o = model.motor_speed_per_vehicle_speed()
    else:
        s2o = pr_torque_slope(model, speed_kmh)
    return LinearModel(A=a, B=b, C=model.output_row(), c=c_off, x_op=x_op, u_op=u_op,
                       state_names=model.state_names, state_units=model.state_units,
                       output_name=model.output_name, output_kind=model.output_kind,
                       excluded=excluded, source="linearized", notes=notes, model=name,
                       speed_to_output=float(s2o), speed_kmh=float(speed_kmh))


def linearize_at(name: str, x_op, u_op: float, params: Optional[PlantParams] = None,
                 grade_frac: float = 0.0) -> LinearModel:
    """Linearize model ``name`` at a chosen point (x_op (n,), u_op), not necessarily steady.

    ``c = f(x_op, u_op)`` then carries the drift of every state at that point.
    """
    check_model_name(name)
    model = make_model(name, params)
    x_op = np.asarray(x_op, dtype=np.float64)
    if x_op.shape != (model.n_states,):
        raise ValueError(f"x_op: shape {x_op.shape}, expected ({model.n_states},) for {name} "
                         f"({', '.join(model.state_names)})")
    if not (math.isfinite(u_op) and -1.0 <= u_op <= 1.0):
        raise ValueError(f"u_op = {u_op!r}; accepted: a duty in [-1, 1]")
    a, b = jacobians(model, x_op, u_op, grade_frac=grade_frac)

    def f(xx, uu):
        return _kernel_f(model, xx, uu, grade_frac)

    excluded = [s for s in model.state_names if s in PURE_INTEGRATORS]
    s2o = (model.motor_speed_per_vehicle_speed() if model.output_kind == "speed"
           else pr_torque_slope(model, max(model.speed_mps(x_op), 0.1) * 3.6))
    return LinearModel(A=a, B=b, C=model.output_row(), c=f(x_op, u_op), x_op=x_op,
                       u_op=float(u_op), state_names=model.state_names,
                       state_units=model.state_units, output_name=model.output_name,
                       output_kind=model.output_kind, excluded=excluded, source="linearized",
                       notes=[f"chosen point, grade {grade_frac:g}; c = f(x_op, u_op)"],
                       model=name, speed_to_output=float(s2o),
                       speed_kmh=float(model.speed_mps(x_op) * 3.6))


def pr_torque_slope(model: PlantModel, speed_kmh: float) -> float:
    """d(steady torque)/d(speed) at ``speed_kmh`` for torque models, N*m per m/s."""
    v = speed_kmh / 3.6
    h = 1e-4
    return (model.speed_to_output(v + h) - model.speed_to_output(v - h)) / (2.0 * h)


_PAPER_INTEGRATORS = ("theta_m", "theta_d", "theta_w", "SOC_n", "Q_b")


def paper_matrices(name: str, fixed: bool = False) -> LinearModel:
    """The paper's printed matrices (Section V.A.1) as a :class:`LinearModel`.

    ``fixed=False`` returns them exactly as printed; the reading fixes that
    ``ibev_msgs_py.paper`` knows are listed in ``fixes`` either way (applied only when
    ``fixed=True``). State names are the paper's symbols; units are not stated in the paper.
    """
    check_model_name(name)
    from ibev_msgs_py import paper

    pm = paper.printed_model(name, fixed=fixed)
    avail = paper.printed_model(name, fixed=True)["fixes"]
    torque = name in TWIN
    c_row = pm["C_torque"] if torque else pm["C_speed"]
    n = len(pm["state_names"])
    notes = list(pm["notes"])
    if c_row is None:
        c_row = np.full(n, math.nan)
        notes.append("no printed output row for this variant")
    x_op = np.full(n, math.nan) if pm["x_op"] is None else np.asarray(pm["x_op"], float)
    if fixed:
        fixes = list(pm["fixes"])
    else:
        fixes = [f"NOT applied (as printed): {f}" for f in avail]
    u_op = math.nan if pm["u_op_v"] is None else float(pm["u_op_v"])
    notes.append("input: motor voltage V_m in volts for SMK/SMT; duty u_c for IMK/IMT "
                 "(the paper states no units); designs on these matrices are for gain "
                 "comparison only, never closed loop on the SI plant.")
    return LinearModel(
        A=np.asarray(pm["A"], float), B=np.asarray(pm["B"], float).reshape(-1),
        C=np.asarray(c_row, float).reshape(-1), c=np.zeros(n), x_op=x_op, u_op=u_op,
        state_names=list(pm["state_names"]), state_units=["(not stated)"] * n,
        output_name="T_m" if torque else "omega_m", output_kind="torque" if torque else "speed",
        excluded=[s for s in pm["state_names"] if s in _PAPER_INTEGRATORS],
        source="paper", notes=notes, model=name, fixes=fixes)
