"""Energy indices of the paper, J1-J4 (39)-(42), and their physical counterparts E1-E4.

The paper gives every index twice: a physical form (E1 = int V_m^2 dt, E2 = int T_m w_m dt,
E3 = int V_m i_m dt, E4 = int V_b i dt) and a "paper form" J1-J4 written in the state
variables of the IBEV models (x_a1 = omega_m, x_a2 = i_m, V_c1, V_c2, SOC_n, ...).
This module holds the pure functions for both:

* the integrands (vectorised, work on scalars and arrays alike),
* integration rules for uniformly sampled signals (zero-order hold and trapezoid),
* the traction / regeneration split of a signed power,
* unit conversions and the report block that turns the plant's cumulative bookkeeping
  (``Plant.energy``, joules) into the Wh figures of ``ibev-sim``.

The plant integrates its own energies as extra states of the same RK4 step as the
dynamics (exact to the plant's integration order), with the same integrands (a test checks
the rates agree at arbitrary states). The sampled rules here are what a
consumer that only sees the published samples (the energy monitor, a bag analysis) can
do; with the trapezoid rule on 100 Hz samples they agree with the plant's bookkeeping to
O(dt^2). Sign convention: battery current is positive while discharging (paper sign), so
a positive battery power is traction and a negative one is regeneration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Tuple

import numpy as np

#: Joules per watt-hour.
J_PER_WH = 3600.0

#: Integration rules for uniformly sampled signals.
RULES = ("hold", "trapezoid")


# --------------------------------------------------------------------------- integrands
def control_energy_integrand(v_m_v):
    """E1 integrand V_m^2 (V^2); any shape."""
    v = np.asarray(v_m_v, dtype=float)
    return v * v


def mechanical_power_w(torque_m_nm, omega_m_radps):
    """E2 integrand T_m * omega_m (W); shapes broadcast."""
    return np.asarray(torque_m_nm, dtype=float) * np.asarray(omega_m_radps, dtype=float)


def electrical_power_w(v_m_v, i_m_a):
    """E3 integrand V_m * i_m (W); shapes broadcast."""
    return np.asarray(v_m_v, dtype=float) * np.asarray(i_m_a, dtype=float)


def battery_power_w(v_b_v, i_b_a):
    """E4 integrand V_b * i_b (W), positive while discharging; shapes broadcast."""
    return np.asarray(v_b_v, dtype=float) * np.asarray(i_b_a, dtype=float)


def j1_integrand(u_c):
    """Paper form of (39): u_c^2 (duty squared, dimensionless)."""
    u = np.asarray(u_c, dtype=float)
    return u * u


def j2_integrand(x_a1, x_a2):
    """Paper form of (40): x_a2 * x_a1 = i_m * omega_m (A rad/s)."""
    return np.asarray(x_a2, dtype=float) * np.asarray(x_a1, dtype=float)


def j3_integrand(u_c, x_a2):
    """Paper form of (41): u_c * x_a2 = u_c * i_m (A)."""
    return np.asarray(u_c, dtype=float) * np.asarray(x_a2, dtype=float)


def j4_ion_integrand(soc_n, v_c1, v_c2, x_a2):
    """Paper form (42a), lithium-ion: (SOC_n - V_c1 - V_c2 - x_a2) * x_a2.

    Taken literally as printed: the paper mixes units (SOC, volts and amperes in one
    bracket), so J4 is a figure of merit, not an energy. E4 is the physical one.
    ``soc_n`` in the unit the caller wants the form in; the plant's bookkeeping uses
    percent (the paper's SOC_n, e.g. 99.93 at its operating point), so pass ``100 * soc_frac``
    to reproduce ``Plant.energy["J4"]``.
    """
    i = np.asarray(x_a2, dtype=float)
    return (np.asarray(soc_n, dtype=float) - np.asarray(v_c1, dtype=float)
            - np.asarray(v_c2, dtype=float) - i) * i


def j4_acid_integrand(q_b, theta_b, i_1, x_a2):
    """Paper form (42b), lead-acid: (Q_b + Q_b theta_b - Q_b i_1 + Q_b x_a2 - x_a2) * x_a2.

    Taken literally as printed (same caveat as :func:`j4_ion_integrand`). The plant's
    bookkeeping uses Q_b in coulombs, theta_b in degC, i_1 and x_a2 = i_m in amperes.
    """
    q = np.asarray(q_b, dtype=float)
    i = np.asarray(x_a2, dtype=float)
    return (q + q * np.asarray(theta_b, dtype=float) - q * np.asarray(i_1, dtype=float)
            + q * i - i) * i


# --------------------------------------------------------------------------- integration
def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not (dt > 0.0 and np.isfinite(dt)):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    return dt


def _check_rule(rule: str) -> str:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {', '.join(RULES)}, got {rule!r}")
    return rule


def integrate_uniform(values, dt_s: float, rule: str = "trapezoid") -> float:
    """Integral over uniformly spaced samples.

    Parameters
    ----------
    values : array_like, shape (n,)
        Samples f(t_k), t_k = k * dt_s, k = 0 .. n-1.
    dt_s : float
        Sample spacing (s), > 0.
    rule : {"hold", "trapezoid"}
        ``hold``: zero-order hold, f(t_k) held over [t_k, t_{k+1}) for every sample (the
        interval is n * dt_s long; right for a held command). ``trapezoid``: linear between
        samples over [t_0, t_{n-1}] (right for a sampled continuous signal).

    Returns
    -------
    float
        The integral, in units of f times seconds.
    """
    dt = _check_dt(dt_s)
    rule = _check_rule(rule)
    f = np.asarray(values, dtype=float).reshape(-1)
    if f.size == 0:
        return 0.0
    if rule == "hold":
        return float(np.sum(f) * dt)
    if f.size == 1:
        return 0.0
    return float((np.sum(f) - 0.5 * (f[0] + f[-1])) * dt)


def split_signed(values, dt_s: float, rule: str = "trapezoid") -> Tuple[float, float]:
    """Integral of the positive and of the negative part of a signed signal.

    The parts are integrated separately with the same rule, so
    ``pos + neg == integrate_uniform(values)`` up to rounding for ``hold``; for the
    trapezoid rule a sign change between two samples is split at the linear zero crossing,
    which keeps that identity as well.

    Returns
    -------
    (positive_part, negative_part) : tuple of float
        ``positive_part >= 0`` (traction for a battery power), ``negative_part <= 0``
        (regeneration), both in units of f times seconds.
    """
    dt = _check_dt(dt_s)
    rule = _check_rule(rule)
    f = np.asarray(values, dtype=float).reshape(-1)
    if f.size == 0:
        return 0.0, 0.0
    if rule == "hold":
        return float(np.sum(np.maximum(f, 0.0)) * dt), float(np.sum(np.minimum(f, 0.0)) * dt)
    if f.size == 1:
        return 0.0, 0.0
    a, b = f[:-1], f[1:]
    same = (a >= 0.0) == (b >= 0.0)
    area = 0.5 * (a + b) * dt
    pos = np.where(same & (a >= 0.0), area, 0.0)
    neg = np.where(same & (a < 0.0), area, 0.0)
    # A sign change inside the interval: each side is a triangle up to the zero crossing.
    cross = ~same
    denom = np.where(cross, np.abs(a) + np.abs(b), 1.0)
    frac_a = np.where(cross, np.abs(a) / denom, 0.0)  # share of the interval on a's side
    tri_a = 0.5 * a * frac_a * dt
    tri_b = 0.5 * b * (1.0 - frac_a) * dt
    pos = pos + np.where(cross, np.where(a > 0.0, tri_a, tri_b), 0.0)
    neg = neg + np.where(cross, np.where(a > 0.0, tri_b, tri_a), 0.0)
    return float(np.sum(pos)), float(np.sum(neg))


def joules_to_wh(energy_j):
    """Joules -> watt-hours."""
    if np.ndim(energy_j) == 0:
        return float(energy_j) / J_PER_WH
    return np.asarray(energy_j, dtype=float) / J_PER_WH


# --------------------------------------------------------------------------- report block
#: Keys the plant's bookkeeping (``Plant.energy``) must provide, in joules / V^2 s.
PLANT_ENERGY_KEYS = ("E1_V2s", "E2_J", "E3_J", "E4_J", "E4_traction_J", "E4_regen_J",
                     "friction_brake_J", "J1", "J2", "J3", "J4")


@dataclass(frozen=True)
class EnergyTotals:
    """Cumulative energies of one run, as the plant booked them.

    Attributes
    ----------
    e1_v2s : float
        E1 = int V_m^2 dt (V^2 s).
    e2_j, e3_j, e4_j : float
        Mechanical (T_m w_m), electrical (V_m i_m) and net battery (V_b i_b) energy (J).
    e4_traction_j, e4_regen_j : float
        Battery energy delivered while discharging and energy returned while charging,
        both >= 0 (J), so ``e4_j = e4_traction_j - e4_regen_j`` (the plant's convention).
    friction_brake_j : float
        Energy dissipated in the friction brakes (>= 0), J.
    j1, j2, j3, j4 : float
        The paper forms (39)-(42) on the plant's states; ``j4`` is NaN for the simple
        models, which have no battery.
    """

    e1_v2s: float
    e2_j: float
    e3_j: float
    e4_j: float
    e4_traction_j: float
    e4_regen_j: float
    friction_brake_j: float
    j1: float
    j2: float
    j3: float
    j4: float

    def __post_init__(self):
        for name, value in self.__dict__.items():
            if name != "j4" and not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        for name in ("e4_traction_j", "e4_regen_j", "friction_brake_j"):
            value = getattr(self, name)
            if value < 0.0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")

    @classmethod
    def from_plant_energy(cls, energy: Mapping[str, float]) -> "EnergyTotals":
        """Build from the plant's bookkeeping dict; a missing key is named in the error."""
        missing = [k for k in PLANT_ENERGY_KEYS if k not in energy]
        if missing:
            raise KeyError(f"plant energy bookkeeping lacks {', '.join(missing)}; "
                           f"expected keys: {', '.join(PLANT_ENERGY_KEYS)}")
        return cls(
            e1_v2s=float(energy["E1_V2s"]), e2_j=float(energy["E2_J"]),
            e3_j=float(energy["E3_J"]), e4_j=float(energy["E4_J"]),
            e4_traction_j=float(energy["E4_traction_J"]),
            e4_regen_j=float(energy["E4_regen_J"]),
            friction_brake_j=float(energy["friction_brake_J"]),
            j1=float(energy["J1"]), j2=float(energy["J2"]), j3=float(energy["J3"]),
            j4=float(energy["J4"]),
        )

    def report_fields(self, distance_km: float) -> dict:
        """The energy block of the ``ibev-sim`` report (Wh, Wh/km).

        ``Wh_per_km`` is the net battery energy per distance (E4 / distance); NaN when the
        vehicle did not move.
        """
        e4_wh = self.e4_j / J_PER_WH
        return {
            "J1": self.j1, "J2": self.j2, "J3": self.j3, "J4": self.j4,
            "E1_V2s": self.e1_v2s,
            "E2_Wh": self.e2_j / J_PER_WH,
            "E3_Wh": self.e3_j / J_PER_WH,
            "E4_Wh": e4_wh,
            "E4_traction_Wh": self.e4_traction_j / J_PER_WH,
            "E4_regen_Wh": self.e4_regen_j / J_PER_WH,
            "friction_brake_Wh": self.friction_brake_j / J_PER_WH,
            "Wh_per_km": e4_wh / distance_km if distance_km > 0.0 else float("nan"),
        }
