"""The physical minimum of a drive cycle: what the speed trace itself costs.

Given a speed trace v(t) (and a grade), the wheels must deliver

    F_w = m_eff * a + K_d * v^2 + m_v * g * (C_rr * cos(theta) + sin(theta))

whatever the controller does. Through the model's own unavoidable losses at the traced
speeds this sets a battery energy that no controller tracking the trace can beat:

* motor torque ``T_m = F_w * r_w / n + b_m * omega_m`` (viscous friction at the motor side),
* motor current ``i_m = T_m / k_t``, copper loss ``R_m * i_m^2``, electrical power
  ``P_m = k_e * omega_m * i_m + R_m * i_m^2`` (steady-state motor equation, the inductive
  energy returns and is left out),
* the battery: with a power-conserving converter (``i_b = P_m / V_b``) the terminal energy
  is ``int P_m dt`` and the chemical energy adds ``R_b * i_b^2``; with the paper's
  assumption (17) ``i_b = i_m`` the terminal power is ``(V_oc - R_b * i_m) * i_m``, which
  also books the converter mismatch ``(V_b - V_m) * i_m`` as a consequence of the model.

Braking: the regenerative current is chosen to minimise the battery energy within the
allowed range, ``i_m = max(i_required, -k_e*omega_m/(2*R_m), -regen_current_limit_a)``
(below ``-k_e*omega/(2*R_m)`` more current recovers less, the rest goes to the friction
brakes); below ``regen_min_speed_mps`` there is no regeneration. "Perfect regeneration"
means no limit (the copper loss still applies); "model limits" uses the plant's.

Pure numpy; no ROS, no other ibev core.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

J_PER_WH = 3600.0
BATTERY_LAWS = ("power_balance", "ib_eq_im")


def _require(name: str, value: float, lo: float, hi: float = np.inf, lo_open: bool = False):
    v = float(value)
    ok = (v > lo if lo_open else v >= lo) and v <= hi and not np.isnan(v)
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ValueError(f"{name} must be in {rng}, got {value!r}")


@dataclass(frozen=True)
class MinimumParams:
    """Constants of the physical-minimum calculation (SI units).

    Attributes
    ----------
    mass_kg : float
        Vehicle mass m_v (> 0), for rolling and grade forces.
    m_eff_kg : float
        Effective mass for acceleration (>= mass_kg): vehicle plus reflected rotating inertia.
    wheel_radius_m : float
        r_w (> 0).
    gear_ratio : float
        Overall ratio n = omega_m / omega_w (> 0).
    drag_k_ns2pm2 : float
        K_d = rho * C_d * A_f / 2 (N s^2/m^2, >= 0).
    rolling_coeff : float
        C_rr (>= 0, <= 0.1).
    k_t_nm_per_a, k_e_vs_per_rad : float
        Motor torque and back-emf constants (> 0).
    r_m_ohm : float
        Motor winding resistance (>= 0).
    b_motor_nms : float
        Viscous friction at the motor shaft (N m s/rad, >= 0).
    v_oc_v : float
        Battery open-circuit voltage (> 0) at the run's SOC.
    r_batt_ohm : float
        Battery internal resistance (>= 0).
    regen_current_limit_a : float
        Largest regenerative motor current magnitude (>= 0; ``inf`` = no limit).
    regen_min_speed_mps : float
        No regeneration below this vehicle speed (>= 0).
    current_limit_a : float
        Traction current limit (> 0; ``inf`` = none), only to flag infeasible traces.
    g_mps2 : float
        Gravity (9.80665 by default).
    charge_current_limit_a : float
        Largest battery charging current (>= 0; ``inf`` = none).
    battery_law : {"power_balance", "ib_eq_im"}
        How the battery current follows from the motor's (the plant's inverter model).
    capacity_c, soc_start_frac, soc_charge_max_frac, soc_taper_frac : float
        Battery capacity (C; ``inf`` = the charge limit does not taper), SOC at the start,
        and the taper of the charge limit: ``I_charge * clip((soc_max - soc) / taper, 0, 1)``.
    """

    mass_kg: float
    m_eff_kg: float
    wheel_radius_m: float
    gear_ratio: float
    drag_k_ns2pm2: float
    rolling_coeff: float
    k_t_nm_per_a: float
    k_e_vs_per_rad: float
    r_m_ohm: float
    b_motor_nms: float
    v_oc_v: float
    r_batt_ohm: float
    regen_current_limit_a: float = np.inf
    regen_min_speed_mps: float = 0.0
    current_limit_a: float = np.inf
    g_mps2: float = 9.80665
    charge_current_limit_a: float = np.inf
    battery_law: str = "power_balance"
    capacity_c: float = np.inf
    soc_start_frac: float = 1.0
    soc_charge_max_frac: float = 1.0
    soc_taper_frac: float = 0.01

    def __post_init__(self):
        if self.battery_law not in BATTERY_LAWS:
            raise ValueError(f"battery_law must be one of {', '.join(BATTERY_LAWS)}, "
                             f"got {self.battery_law!r}")
        _require("charge_current_limit_a", self.charge_current_limit_a, 0.0)
        _require("capacity_c", self.capacity_c, 0.0, lo_open=True)
        _require("soc_start_frac", self.soc_start_frac, 0.0, 1.0)
        _require("soc_charge_max_frac", self.soc_charge_max_frac, 0.0, 1.0)
        _require("soc_taper_frac", self.soc_taper_frac, 0.0, 1.0, lo_open=True)
        _require("mass_kg", self.mass_kg, 0.0, lo_open=True)
        _require("m_eff_kg", self.m_eff_kg, self.mass_kg)
        _require("wheel_radius_m", self.wheel_radius_m, 0.0, 5.0, lo_open=True)
        _require("gear_ratio", self.gear_ratio, 0.0, lo_open=True)
        _require("drag_k_ns2pm2", self.drag_k_ns2pm2, 0.0)
        _require("rolling_coeff", self.rolling_coeff, 0.0, 0.1)
        _require("k_t_nm_per_a", self.k_t_nm_per_a, 0.0, lo_open=True)
        _require("k_e_vs_per_rad", self.k_e_vs_per_rad, 0.0, lo_open=True)
        _require("r_m_ohm", self.r_m_ohm, 0.0)
        _require("b_motor_nms", self.b_motor_nms, 0.0)
        _require("v_oc_v", self.v_oc_v, 0.0, lo_open=True)
        _require("r_batt_ohm", self.r_batt_ohm, 0.0)
        _require("regen_current_limit_a", self.regen_current_limit_a, 0.0)
        _require("regen_min_speed_mps", self.regen_min_speed_mps, 0.0)
        _require("current_limit_a", self.current_limit_a, 0.0, lo_open=True)
        _require("g_mps2", self.g_mps2, 0.0, lo_open=True)

    def perfect_regen(self) -> "MinimumParams":
        """The same constants without regeneration limits."""
        d = asdict(self)
        d.update(regen_current_limit_a=np.inf, regen_min_speed_mps=0.0,
                 charge_current_limit_a=np.inf, capacity_c=np.inf)
        return MinimumParams(**d)


@dataclass(frozen=True)
class PhysicalMinimum:
    """Result of :func:`physical_minimum` (energies in J; see :meth:`as_dict` for Wh).

    Attributes
    ----------
    distance_m, duration_s : float
    wheel_work_pos_j, wheel_work_neg_j : float
        Positive and negative parts of int F_w v dt (traction demand, braking available).
    work_inertia_j, work_drag_j, work_rolling_j, work_grade_j : float
        Signed integrals of each force component times v (sum = net wheel work).
    copper_loss_j, friction_loss_j : float
        int R_m i_m^2 dt and int b_m omega_m^2 dt.
    friction_brake_j : float
        Braking energy at the wheel not taken by regeneration (>= 0).
    e_motor_j : float
        int P_m dt (motor electrical energy, net).
    e4_terminal_j, e4_chemical_j : float
        Battery terminal energy int V_b i_b dt under ``battery_law`` (the minimum E4), and
        the chemical energy (terminal plus the internal-resistance loss R_b i_b^2).
    e4_terminal_pb_j, e4_terminal_ibim_j : float
        Terminal energy of the same current trace under each law, for comparison.
    max_current_a : float
        Largest traction current the trace needs.
    infeasible_share : float
        Share of time the needed current exceeds ``current_limit_a``.
    battery_infeasible_share : float
        Share of time the needed power exceeds what the battery can deliver at all,
        ``V_oc^2 / (4 R_b)`` (power-conserving converter); there ``e4_chemical_j`` is
        evaluated at that maximum-power current and means nothing.
    """

    distance_m: float
    duration_s: float
    wheel_work_pos_j: float
    wheel_work_neg_j: float
    work_inertia_j: float
    work_drag_j: float
    work_rolling_j: float
    work_grade_j: float
    copper_loss_j: float
    friction_loss_j: float
    friction_brake_j: float
    e_motor_j: float
    e4_terminal_j: float
    e4_chemical_j: float
    e4_terminal_pb_j: float
    e4_terminal_ibim_j: float
    max_current_a: float
    infeasible_share: float
    battery_infeasible_share: float

    def as_dict(self) -> dict:
        """All fields, plus every ``*_j`` field in Wh as ``*_wh`` and Wh/km of the E4s."""
        d = asdict(self)
        out = dict(d)
        for k, v in d.items():
            if k.endswith("_j"):
                out[k[:-2] + "_wh"] = v / J_PER_WH
        km = self.distance_m / 1000.0
        for k in ("e4_terminal", "e4_chemical", "e4_terminal_pb", "e4_terminal_ibim"):
            out[k + "_wh_per_km"] = (d[k + "_j"] / J_PER_WH / km) if km > 0 else float("nan")
        return out


def _grade_array(grade_frac, n: int, t_nodes: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    if grade_frac is None:
        return np.zeros(n)
    g = np.asarray(grade_frac, dtype=float)
    if g.ndim == 0:
        return np.full(n, float(g))
    if g.shape != time_s.shape:
        raise ValueError(f"grade_frac must be a scalar or shaped like time_s {time_s.shape}, "
                         f"got {g.shape}")
    return np.interp(t_nodes, time_s, g)


def physical_minimum(time_s, speed_mps, params: MinimumParams, *, grade_frac=None,
                     dt_s: float = 0.01) -> PhysicalMinimum:
    """The energy the speed trace itself demands, at the wheel and at the battery.

    Parameters
    ----------
    time_s, speed_mps : array_like, shape (n,)
        The trace (strictly increasing time, speed >= 0); linear between samples.
    params : MinimumParams
    grade_frac : None, float or array_like shape (n,)
        Road grade as tan(theta) (rise over run); None = flat.
    dt_s : float
        Quadrature step (s, > 0); midpoint rule on each sub-interval, whose acceleration
        is the exact slope of the linear trace when ``dt_s`` divides the sample spacing.

    Returns
    -------
    PhysicalMinimum
    """
    t = np.asarray(time_s, dtype=float).ravel()
    v_in = np.asarray(speed_mps, dtype=float).ravel()
    if t.shape != v_in.shape or t.size < 2:
        raise ValueError(f"time_s and speed_mps must have the same shape with >= 2 samples, "
                         f"got {t.shape} and {v_in.shape}")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("time_s must be strictly increasing")
    if np.any(v_in < 0.0) or not np.all(np.isfinite(v_in)):
        raise ValueError("speed_mps must be finite and >= 0")
    _require("dt_s", dt_s, 0.0, lo_open=True)
    p = params
    n_sub = max(1, int(np.ceil((t[-1] - t[0]) / dt_s - 1e-9)))
    # Nodes include every original sample so each sub-interval lies inside one segment.
    nodes = np.union1d(np.linspace(t[0], t[-1], n_sub + 1), t)
    v_nodes = np.interp(nodes, t, v_in)
    h = np.diff(nodes)
    acc = np.diff(v_nodes) / h
    v = 0.5 * (v_nodes[:-1] + v_nodes[1:])
    t_mid = 0.5 * (nodes[:-1] + nodes[1:])
    grade = _grade_array(grade_frac, v.size, t_mid, t)
    theta = np.arctan(grade)
    moving = v > 1e-9
    # Rolling and grade forces only while moving: at standstill the brakes hold the car.
    f_inertia = p.m_eff_kg * acc
    f_drag = p.drag_k_ns2pm2 * v * v
    f_roll = np.where(moving, p.mass_kg * p.g_mps2 * p.rolling_coeff * np.cos(theta), 0.0)
    f_grade = np.where(moving, p.mass_kg * p.g_mps2 * np.sin(theta), 0.0)
    f_wheel = f_inertia + f_drag + f_roll + f_grade
    p_wheel = f_wheel * v
    omega_m = p.gear_ratio * v / p.wheel_radius_m
    t_req = f_wheel * p.wheel_radius_m / p.gear_ratio + p.b_motor_nms * omega_m
    i_req = t_req / p.k_t_nm_per_a
    # Best regenerative current within the limits. Power-conserving converter: beyond
    # -k_e*omega/(2 R_m) more current recovers less, and the charge power is bounded by
    # V_oc * I_charge (smaller root, as the plant's limiter). i_b = i_m: the battery power
    # (V_oc - R_b i) i does not depend on the motor voltage, so the most current helps most,
    # bounded by the charge current.
    emf = p.k_e_vs_per_rad * omega_m
    regen_ok = v >= p.regen_min_speed_mps

    def currents(i_charge):
        """Motor and battery current for a charge-current limit per sub-interval."""
        if p.battery_law == "ib_eq_im":
            i_best = -i_charge
        else:
            i_best = (-emf / (2.0 * p.r_m_ohm) if p.r_m_ohm > 0.0
                      else np.full_like(omega_m, -np.inf))
            p_ch = p.v_oc_v * i_charge
            with np.errstate(invalid="ignore", divide="ignore"):
                disc = emf * emf - 4.0 * p.r_m_ohm * p_ch
                i_pow = np.where(np.isfinite(p_ch) & (disc >= 0.0),
                                 -2.0 * p_ch / (emf + np.sqrt(np.maximum(disc, 0.0))), i_best)
            i_best = np.maximum(i_best, np.where(emf > 0.0, i_pow, 0.0))
        i_floor = np.where(regen_ok, np.maximum(i_best, -p.regen_current_limit_a), 0.0)
        i_m = np.where(i_req >= 0.0, i_req, np.maximum(i_req, i_floor))
        p_motor = p.k_e_vs_per_rad * omega_m * i_m + p.r_m_ohm * i_m * i_m
        if p.battery_law == "ib_eq_im":
            i_b = i_m
        elif p.r_batt_ohm > 0.0:
            disc_b = np.maximum(p.v_oc_v ** 2 - 4.0 * p.r_batt_ohm * p_motor, 0.0)
            i_b = 2.0 * p_motor / (p.v_oc_v + np.sqrt(disc_b))
        else:
            i_b = p_motor / p.v_oc_v
        return i_m, p_motor, i_b

    i_charge = np.full_like(omega_m, p.charge_current_limit_a)
    if np.isfinite(p.capacity_c) and np.isfinite(p.charge_current_limit_a):
        # The charge limit tapers near full charge: SOC along the trace from a first pass
        # without regeneration (SOC a little low, so the taper and the minimum err low).
        _i_m0, _p0, i_b0 = currents(np.zeros_like(omega_m))
        soc = p.soc_start_frac - np.cumsum(i_b0 * h) / p.capacity_c
        taper = np.clip((p.soc_charge_max_frac - soc) / p.soc_taper_frac, 0.0, 1.0)
        i_charge = p.charge_current_limit_a * taper
    i_m, p_motor, i_b = currents(i_charge)
    # Braking torque the motor does not take goes to the friction brakes (>= 0 work).
    t_motor_wheel = ((i_m * p.k_t_nm_per_a - p.b_motor_nms * omega_m)
                     * p.gear_ratio / p.wheel_radius_m)
    brake_power = np.maximum(t_motor_wheel - f_wheel, 0.0) * v
    p_ibim = (p.v_oc_v - p.r_batt_ohm * i_m) * i_m
    if p.battery_law == "ib_eq_im":
        p_term, p_chem = p_ibim, p_ibim + p.r_batt_ohm * i_m * i_m
    else:
        p_term, p_chem = p_motor, p_motor + p.r_batt_ohm * i_b * i_b
    dist = float(np.sum(v * h))
    return PhysicalMinimum(
        distance_m=dist,
        duration_s=float(t[-1] - t[0]),
        wheel_work_pos_j=float(np.sum(np.maximum(p_wheel, 0.0) * h)),
        wheel_work_neg_j=float(np.sum(np.minimum(p_wheel, 0.0) * h)),
        work_inertia_j=float(np.sum(f_inertia * v * h)),
        work_drag_j=float(np.sum(f_drag * v * h)),
        work_rolling_j=float(np.sum(f_roll * v * h)),
        work_grade_j=float(np.sum(f_grade * v * h)),
        copper_loss_j=float(np.sum(p.r_m_ohm * i_m * i_m * h)),
        friction_loss_j=float(np.sum(p.b_motor_nms * omega_m * omega_m * h)),
        friction_brake_j=float(np.sum(brake_power * h)),
        e_motor_j=float(np.sum(p_motor * h)),
        e4_terminal_j=float(np.sum(p_term * h)),
        e4_chemical_j=float(np.sum(p_chem * h)),
        e4_terminal_pb_j=float(np.sum(p_motor * h)),
        e4_terminal_ibim_j=float(np.sum(p_ibim * h)),
        max_current_a=float(np.max(i_req)) if i_req.size else 0.0,
        infeasible_share=float(np.sum(h[i_req > p.current_limit_a]) / np.sum(h)),
        battery_infeasible_share=float(
            np.sum(h[(p.battery_law == "power_balance") & (p.r_batt_ohm > 0.0)
                     & (4.0 * p.r_batt_ohm * p_motor > p.v_oc_v ** 2)]) / np.sum(h)),
    )


def minimum_both(time_s, speed_mps, params: MinimumParams, *, grade_frac=None,
                 dt_s: float = 0.01) -> dict:
    """:func:`physical_minimum` with perfect regeneration and with the model's limits.

    Returns
    -------
    dict
        ``{"perfect_regen": PhysicalMinimum.as_dict(), "model_regen": ...}``
    """
    return {
        "perfect_regen": physical_minimum(time_s, speed_mps, params.perfect_regen(),
                                          grade_frac=grade_frac, dt_s=dt_s).as_dict(),
        "model_regen": physical_minimum(time_s, speed_mps, params, grade_frac=grade_frac,
                                        dt_s=dt_s).as_dict(),
    }


def params_from_plant(params, *, soc_frac: Optional[float] = None):
    """Map an ``ibev_plant.params.PlantParams`` onto :class:`MinimumParams`.

    Rigid-shaft mapping for every model (in steady state the shafts add no loss):
    ``m_eff = J_rig n^2 / r_w^2`` with ``J_rig = J_m + J_t/n_g^2 + (J_w + m_v r_w^2)/n^2``,
    ``b = b_m + b_t/n_g^2 + b_w/n^2`` at the motor shaft (as ``ibev_plant`` packs them).
    Battery open-circuit voltage and resistance at ``soc_frac`` (default: the set's initial
    SOC); the charge-current limit includes the plant's taper at that SOC.

    Returns
    -------
    (MinimumParams, dict)
        The constants and ``{"law": ..., "notes": [...]}`` saying how they were mapped.
    """
    m, g, v, b = params.motor, params.gear, params.vehicle, params.battery
    n = g.n
    j_f2 = g.j_w_kgm2 + v.m_v_kg * v.r_w_m ** 2
    j_rig = m.j_m_kgm2 + g.j_t_kgm2 / g.n_g ** 2 + j_f2 / n ** 2
    b_rig = m.b_m_nms_per_rad + g.b_t_nms_per_rad / g.n_g ** 2 + g.b_w_nms_per_rad / n ** 2
    soc = float(b.soc_initial_frac if soc_frac is None else soc_frac)
    if params.battery_kind == "liion":
        v_oc = b.a0_v + (b.a1_v - b.a0_v) * soc
        r_b = b.r_d_ohm
    else:
        q = 1.0 - soc
        v_oc = b.e_m0_v - b.k_e_v_per_k * (273.15 + b.theta_ambient_c) * q
        r_b = b.r_00_ohm * (1.0 + b.a_0 * q)
    c = b.charge
    # Voltage taper at the start's open-circuit voltage; the SOC taper is applied along
    # the trace by physical_minimum.
    taper = min(max((c.v_charge_max_v - v_oc) / c.v_taper_v, 0.0), 1.0)
    law = "ib_eq_im" if params.inverter_model == "paper_17" else "power_balance"
    mp = MinimumParams(
        mass_kg=v.m_v_kg, m_eff_kg=j_rig * n * n / v.r_w_m ** 2, wheel_radius_m=v.r_w_m,
        gear_ratio=n, drag_k_ns2pm2=v.k_d, rolling_coeff=v.c_rr,
        k_t_nm_per_a=m.k_t_nm_per_a, k_e_vs_per_rad=m.k_e_vs_per_rad, r_m_ohm=m.r_m_ohm,
        b_motor_nms=b_rig, v_oc_v=v_oc, r_batt_ohm=r_b,
        regen_current_limit_a=m.i_regen_max_a, regen_min_speed_mps=0.0,
        current_limit_a=m.i_max_a, g_mps2=v.g_mps2,
        charge_current_limit_a=c.i_charge_max_a * taper, battery_law=law,
        capacity_c=b.capacity_ah * 3600.0, soc_start_frac=soc,
        soc_charge_max_frac=c.soc_charge_max_frac, soc_taper_frac=c.soc_taper_frac)
    notes = [f"m_eff = {mp.m_eff_kg:.1f} kg (m_v {v.m_v_kg:g} kg + rotating inertia)",
             f"V_oc = {v_oc:.2f} V, R_b = {r_b * 1e3:.1f} mOhm at SOC {soc:.3f}",
             f"regen limits: motor {m.i_regen_max_a:g} A, battery charge "
             f"{c.i_charge_max_a:g} A x voltage taper {taper:.2f}, tapering to 0 over the "
             f"last {c.soc_taper_frac:.0%} below SOC {c.soc_charge_max_frac:g} (SOC along "
             f"the trace from a pass without regeneration)",
             f"inverter model {params.inverter_model!r}",
             "curvature force and the shaft dynamics are left out (zero in steady state "
             "on a straight road)"]
    return mp, {"law": law, "notes": notes}


def drivable_trace(time_s, speed_mps, params: MinimumParams, *, grade_frac=None,
                   dt_s: float = 0.01):
    """The trace as closely as the motor current limit allows (catch up at full current).

    Forward in time on a grid of ``dt_s``: ``v_{k+1} = min(v_ref(t_{k+1}), v_k + a_max dt)``
    with ``a_max`` the acceleration at ``current_limit_a`` against the road load at v_k;
    decelerations are followed exactly (the friction brakes can always add braking). With
    an infinite current limit this is the trace itself, resampled.

    Returns
    -------
    (t_s, v_mps) : ndarray, ndarray
        Time grid (s) and the drivable speed (m/s), shape (m,).
    """
    t = np.asarray(time_s, dtype=float).ravel()
    v_in = np.asarray(speed_mps, dtype=float).ravel()
    _require("dt_s", dt_s, 0.0, lo_open=True)
    p = params
    n = max(1, int(np.ceil((t[-1] - t[0]) / dt_s - 1e-9)))
    grid = np.linspace(t[0], t[-1], n + 1)
    v_ref = np.interp(grid, t, v_in)
    grade = _grade_array(grade_frac, grid.size, grid, t)
    theta = np.arctan(grade)
    v = np.empty_like(v_ref)
    v[0] = v_ref[0]
    h = grid[1] - grid[0] if grid.size > 1 else dt_s
    for k in range(grid.size - 1):
        vk = v[k]
        omega = p.gear_ratio * vk / p.wheel_radius_m
        f_max = ((p.k_t_nm_per_a * p.current_limit_a - p.b_motor_nms * omega)
                 * p.gear_ratio / p.wheel_radius_m)
        # Road load at the interval's end speed bound (rolling counts once moving), so the
        # current the midpoint rule of physical_minimum books stays within the limit.
        v_hi = min(v_ref[k + 1], vk + max(f_max, 0.0) / p.m_eff_kg * h)
        f_max = ((p.k_t_nm_per_a * p.current_limit_a
                  - p.b_motor_nms * p.gear_ratio * v_hi / p.wheel_radius_m)
                 * p.gear_ratio / p.wheel_radius_m)
        road = p.drag_k_ns2pm2 * v_hi * v_hi + p.mass_kg * p.g_mps2 * (
            p.rolling_coeff * np.cos(theta[k]) + np.sin(theta[k]))
        a_max = (f_max - road) / p.m_eff_kg
        v[k + 1] = max(0.0, min(v_ref[k + 1], vk + a_max * h))
    return grid, v


#: What :func:`run_lower_bound` assumes, stated in the report.
BOUND_ASSUMPTIONS = (
    "the plant model's own equations (kernel ibev_plant.kernels.derivatives) with its "
    "power-conserving inverter (V_b i_b = V_m i_m, so E4 = E3)",
    "the run starts at rest with no current, and no speed (motor, shafts, wheels) is "
    "negative at any time",
    "a flat road (no grade), a straight road or a curvature force >= 0",
    "the run lasts the trace's duration T and covers a distance of at least D",
)


def run_lower_bound(params, flexible: bool, distance_m: float, duration_s: float) -> dict:
    """A true lower bound on the battery energy E4 of *any* run of the plant that covers at
    least ``distance_m`` in ``duration_s`` (assumptions: :data:`BOUND_ASSUMPTIONS`).

    With power balance, E4 = int V_m i_m dt = dE_L + int T_m omega_m dt + int R_m i_m^2 dt,
    and the shaft work is the kinetic and spring energy at the end (>= 0) plus the
    dissipation: drag, rolling, curvature, viscous friction, shaft dampers and friction
    brake (each >= 0). Each term is bounded below with the distance D and the duration T
    only (Hoelder / Cauchy-Schwarz, equality at constant speed):

    * drag: K_d int v^3 dt >= K_d D^3 / T^2;
    * rolling and curvature: F s(v) v with s(v) = v / sqrt(v^2 + eps^2) >= v - eps, so
      >= (m g C_rr + F_curv) (D - eps T);
    * viscous friction: b int omega^2 dt >= b (int omega dt)^2 / T, with the rigid
      b_rig at the motor (omega_m = n v / r_w) or, for a flexible shaft, only the wheel
      side b_w (omega_w = v / r_w; the other dampers are dropped, >= 0);
    * copper: R_m int i_m^2 dt >= R_m (int i_m dt)^2 / T, where int k_t i_m dt = int T_m dt
      is at least the viscous and road-load torque integrals at the motor (accelerations
      integrate to the final speed, >= 0).

    Returns
    -------
    dict
        ``bound_j``, ``bound_wh`` and the terms (``*_j``), with the inputs.
    """
    m, g, v = params.motor, params.gear, params.vehicle
    D = max(float(distance_m), 0.0)
    T = float(duration_s)
    if not (T > 0.0):
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    n = g.n
    mg = v.m_v_kg * v.g_mps2
    f_curv = v.m_v_kg * v.g_mps2 * v.k_tk / v.r_curve_m
    f_const = mg * v.c_rr + max(f_curv, 0.0)
    drag = v.k_d * D ** 3 / T ** 2
    roll = f_const * max(D - v.v_eps_mps * T, 0.0)
    theta_w = D / v.r_w_m
    if flexible:
        b_eff = g.b_w_nms_per_rad  # at the wheel
        visc = b_eff * theta_w ** 2 / T
        torque_int_m = (b_eff * theta_w) / n
    else:
        b_rig = m.b_m_nms_per_rad + g.b_t_nms_per_rad / g.n_g ** 2 + g.b_w_nms_per_rad / n ** 2
        theta_m = n * theta_w
        visc = b_rig * theta_m ** 2 / T
        torque_int_m = b_rig * theta_m
    # road-load torque integral at the motor: drag K_d int v^2 dt >= K_d D^2 / T; the
    # rolling and brake torques are >= 0 for v >= 0 and are dropped
    torque_int_m += v.r_w_m * v.k_d * D ** 2 / T / n
    charge_int = torque_int_m / m.k_t_nm_per_a
    copper = m.r_m_ohm * charge_int ** 2 / T
    total = drag + roll + visc + copper
    return {"bound_j": total, "bound_wh": total / J_PER_WH, "drag_j": drag,
            "rolling_curvature_j": roll, "viscous_j": visc, "copper_j": copper,
            "distance_m": D, "duration_s": T, "flexible": bool(flexible)}
