"""A second vehicle fitted to the paper's printed matrices (pure core: numpy, scipy, PyYAML).

The paper prints linearized matrices of its six speed models (and their torque twins) but
not the physical constants behind them, and its states are rescaled copies of physical ones
(``shared/research/paper-consistency.md``). This module fits the unknown constants of our
nonlinear plant so that *its* linearization has the printed *scale-free* features:

* diagonal entries ``a_ii`` (rates) and two-state loop products ``a_ij a_ji`` (e.g.
  ``a12 a21 = -k_t k_e / (J L_m)``): unchanged by any rescaling ``x -> D x`` of the states;
* eigenvalues of the rigid models (unchanged by any similarity transform);
* the torque twins' first Markov parameter ``C_T B`` of the simple models, whose input is
  the motor voltage in volts and whose torque row is the printed physical ``k_t``;
* the operating point: ``i_m = 148 A`` at the equilibrium under the "input signal of
  24 volt" (read as the motor voltage ``V_m = 24 V``, which fixes the speed), and the
  lithium-ion RC voltages there.

Every printed feature of that kind is computed and reported (:func:`feature_catalogue`);
those with a weight group enter the weighted least-squares fit, the others are listed with
the reason they are left out. The fit is deterministic: fixed start values
(:data:`FREE_PARAMS`), a fixed forward-difference Jacobian, no random restarts.

Nothing here looks at a printed *result* (Table 2/3 energies, settling times of Fig. 7/9):
those are kept for validation.

Command: ``python -m ibev_plant.fit --out DIR`` (or ``ibev-fit``) writes
``paper_fit_liion.yaml``, ``paper_fit_leadacid.yaml``, ``paper_fit_residuals.json`` and
``paper_fit_residuals.md`` into DIR; the shipped copies live in ``ibev_plant/data``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import yaml
from scipy.optimize import brentq, least_squares, linear_sum_assignment

from ibev_msgs_py import paper
from ibev_msgs_py.catalogue import SPEED_MODELS, TWIN, battery_of

from .linearize import linearize
from .models import make_model
from .params import DATA_DIR, PlantParams, load_params, params_from_dict, with_overrides

#: The paper's "input signal of 24 volt", read as the motor voltage at the operating point.
V_OP_V = 24.0
#: Eigenvalue residuals are relative to max(|printed|, this floor), 1/s: slow modes near 0
#: (SOC, extracted charge) are compared absolutely instead of relatively.
EIG_FLOOR_PER_S = 0.1
#: Significant digits of the fitted values written to the parameter files.
SIG_DIGITS = 6
#: Step of the forward-difference Jacobian in log-parameter space.
JAC_STEP = 1e-5
#: Residual of every component where the parameters admit no operating point.
INFEASIBLE_RESIDUAL = 10.0

TORQUE_OF: Dict[str, str] = {speed: torque for torque, speed in TWIN.items()}

#: Weight of every group of features (all residuals are dimensionless: log ratios or
#: relative distances). A feature without a group is reported, not fitted.
DEFAULT_WEIGHTS: Dict[str, float] = {
    "motor": 1.0,  # a22, a12*a21 of all six models
    "damping": 1.0,  # a11 of IMK-1..4 and SMK-2, a44 (wheel rate) of the flexible models
    "eig": 0.5,  # eigenvalues of IMK-1, IMK-2 (functions of the entries, hence lower)
    # SMK-1's a11 and eigenvalues: 50 times the damping of IMK-1/IMK-2 although (12) and (21)
    # give the integrated model *more* damping (drag); left out, and refitted at weight 1 as
    # the what-if of the sensitivity run
    "simple_rigid": 0.0,
    "battery": 1.0,  # battery rates and the lead-acid branch loop
    "op_current": 1.0,  # i_m = 148 A at the 24 V operating point (IMK-1..4)
    "op_battery": 1.0,  # V_c1, V_c2 at the operating point (IMK-1, IMK-3)
    "markov": 1.0,  # C_T B of SMT-1, SMT-2 (k_t / L_m with a volt input)
}
WEIGHT_GROUPS: Tuple[str, ...] = tuple(DEFAULT_WEIGHTS)

NAME_LIION = "paper_fit_liion"
NAME_LEADACID = "paper_fit_leadacid"
RESIDUALS_STEM = "paper_fit_residuals"


# ------------------------------------------------------------------------------------------
# Linear systems and their features
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LinearSystem:
    """One speed model and its torque twin's output row, as the features see them.

    Attributes
    ----------
    A : ndarray (n, n)
    B : ndarray (n,)
    c_speed, c_torque : ndarray (n,)
        Output rows of the speed model and of its torque twin.
    x_op : ndarray (n,) or None
        Operating point (None where the paper prints none).
    volts_per_input : float
        dV_m/du of the input: 1 for an input in volts (the paper's simple models), K_c V_nom
        for our simple models driven by the duty.
    """

    A: np.ndarray
    B: np.ndarray
    c_speed: np.ndarray
    c_torque: np.ndarray
    x_op: Optional[np.ndarray]
    volts_per_input: float = 1.0

    def rescaled(self, d: Sequence[float]) -> "LinearSystem":
        """The same system in the states ``D x`` (D = diag(d)), as the paper rescales."""
        d = np.asarray(d, dtype=float)
        return LinearSystem(A=(d[:, None] * self.A) / d[None, :], B=d * self.B,
                            c_speed=self.c_speed / d, c_torque=self.c_torque / d,
                            x_op=None if self.x_op is None else d * self.x_op,
                            volts_per_input=self.volts_per_input)


@dataclass(frozen=True)
class Feature:
    """One printed feature of one model.

    Attributes
    ----------
    key : str
        Unique label, e.g. ``"IMK-1 a12*a21"`` (1-based indices in the paper's state order).
    model : str
        Speed model whose matrices are read (its torque twin for ``markov``/``twin_inertia``).
    kind : str
        ``diag`` (a_ii), ``loop`` (a_ij a_ji), ``eig`` (all eigenvalues), ``op`` (x_op[i]),
        ``markov`` (C_T B per volt of input), ``twin_inertia`` (C_T B / (C_speed A B)).
    index : tuple of int
        0-based state indices (``diag``: (i,), ``loop``: (i, j), ``op``: (i,)).
    group : str or None
        Weight group (:data:`DEFAULT_WEIGHTS`); None: reported, not fitted.
    note : str
        What the feature determines, or why it is left out.
    ours_factor : float
        Unit factor from our state to the printed one (SOC fraction -> percent).
    printed_override : float or None
        Use this printed value instead of the one read from the printed matrices.
    band : str
        ``eig`` only: ``"fast"`` compares the printed eigenvalues with |lambda| >=
        :data:`EIG_FLOOR_PER_S`, ``"slow"`` the others (after the fast ones are assigned).
    """

    key: str
    model: str
    kind: str
    index: Tuple[int, ...] = ()
    group: Optional[str] = None
    note: str = ""
    ours_factor: float = 1.0
    printed_override: Optional[float] = None
    band: str = ""

    @property
    def scale_free(self) -> bool:
        """True if the value is unchanged by a rescaling of the states."""
        return self.kind != "op"


KINDS = ("diag", "loop", "eig", "op", "markov", "twin_inertia")


def feature_value(feat: Feature, sys_: LinearSystem, ours: bool = False):
    """The value of ``feat`` on ``sys_`` (float, or a complex ndarray for ``eig``)."""
    a = sys_.A
    if feat.kind == "diag":
        return float(a[feat.index[0], feat.index[0]])
    if feat.kind == "loop":
        i, j = feat.index
        return float(a[i, j] * a[j, i])
    if feat.kind == "eig":
        return np.linalg.eigvals(a)
    if feat.kind == "op":
        if sys_.x_op is None:
            return math.nan
        return float(sys_.x_op[feat.index[0]]) * (feat.ours_factor if ours else 1.0)
    if feat.kind == "markov":
        return float(sys_.c_torque @ sys_.B) / sys_.volts_per_input
    if feat.kind == "twin_inertia":
        return float(sys_.c_torque @ sys_.B) / float(sys_.c_speed @ (a @ sys_.B))
    raise ValueError(f"feature {feat.key!r}: kind = {feat.kind!r}; accepted: {', '.join(KINDS)}")


def match_eigenvalues(printed: np.ndarray, fitted: np.ndarray,
                      exclude: Sequence[int] = ()) -> Tuple[np.ndarray, np.ndarray]:
    """Assign to each ``printed`` eigenvalue a distinct ``fitted`` one.

    The assignment minimises the summed relative distance (:data:`EIG_FLOOR_PER_S`);
    ``fitted`` may have more entries than ``printed``; indices in ``exclude`` are not used.

    Returns
    -------
    (matched, index) : the fitted eigenvalue assigned to each printed one, and its index.
    """
    printed = np.asarray(printed, dtype=complex)
    fitted = np.asarray(fitted, dtype=complex)
    avail = [k for k in range(fitted.size) if k not in set(exclude)]
    if printed.size > len(avail):
        raise ValueError(f"match_eigenvalues: {printed.size} printed vs {len(avail)} available "
                         "fitted eigenvalues")
    if printed.size == 0:
        return np.zeros(0, complex), np.zeros(0, int)
    scale = np.maximum(np.abs(printed), EIG_FLOOR_PER_S)
    cost = np.abs(fitted[avail][None, :] - printed[:, None]) / scale[:, None]
    rows, cols = linear_sum_assignment(cost)
    idx = np.empty(printed.size, dtype=int)
    idx[rows] = np.asarray(avail)[cols]
    return fitted[idx], idx


def eig_bands(printed: np.ndarray, fitted: np.ndarray):
    """``{"fast": (printed, matched), "slow": (printed, matched)}``: the fast printed
    eigenvalues (|lambda| >= :data:`EIG_FLOOR_PER_S`) are assigned first, the slow ones to
    the fitted eigenvalues left over."""
    p = _sorted_eigs(printed)
    fast = p[np.abs(p) >= EIG_FLOOR_PER_S]
    slow = p[np.abs(p) < EIG_FLOOR_PER_S]
    mf, idx = match_eigenvalues(fast, fitted)
    ms, _ = match_eigenvalues(slow, fitted, exclude=idx)
    return {"fast": (fast, mf), "slow": (slow, ms)}


def _sorted_eigs(e: np.ndarray) -> np.ndarray:
    e = np.asarray(e, dtype=complex)
    return e[np.lexsort((e.imag, e.real))]


def residual_components(feat: Feature, printed, fitted) -> np.ndarray:
    """Dimensionless residuals of one feature (unweighted).

    Scalars: ``ln(fitted / printed)`` (NaN if the signs differ). Eigenvalues: for each
    printed eigenvalue of the feature's band, the real and imaginary parts of ``(fitted -
    printed) / max(|printed|, EIG_FLOOR_PER_S)`` after :func:`eig_bands`.
    """
    if feat.kind == "eig":
        p, f = eig_bands(printed, fitted)[feat.band]
        d = (f - p) / np.maximum(np.abs(p), EIG_FLOOR_PER_S)
        return np.column_stack([d.real, d.imag]).ravel()
    ratio = fitted / printed if printed != 0.0 else math.nan
    return np.array([math.log(ratio) if ratio > 0.0 else math.nan])


# ------------------------------------------------------------------------------------------
# The printed features
# ------------------------------------------------------------------------------------------

_LEFT_OUT_SHAFT = ("flexible-shaft entry: SMK-2, IMK-3 and IMK-4 print mutually inconsistent "
                   "shaft blocks (paper-consistency.md); left out")


def feature_catalogue() -> Tuple[Feature, ...]:
    """Every printed feature this module computes, fitted (group set) or reported only."""
    f: List[Feature] = []
    add = f.append
    for m in ("SMK-1", "IMK-1", "IMK-2"):
        simple = m == "SMK-1"
        add(Feature(f"{m} a11", m, "diag", (0,), "simple_rigid" if simple else "damping",
                    ("-b_rig / J_rig (no drag in the simple model): printed 50 times IMK-1/2's "
                     "a11, the reverse of (12)/(21)" if simple else
                     "-(b_rig + d(road load)/d omega) / J_rig: viscous friction, drag slope")))
        add(Feature(f"{m} a22", m, "diag", (1,), "motor",
                    "-(R_m + R_batt (K_c u)^2) / L_m: motor (and series battery) resistance"))
        add(Feature(f"{m} a12*a21", m, "loop", (0, 1), "motor",
                    "-k_t k_e / (J_rig L_m): rigid inertia reflected to the motor"))
        add(Feature(f"{m} eig", m, "eig", (), "simple_rigid" if simple else "eig",
                    ("eigenvalues set by SMK-1's a11" if simple else
                     "eigenvalues |lambda| >= 0.1 1/s"), band="fast"))
        if not simple:
            add(Feature(f"{m} eig slow", m, "eig", (), None,
                        "eigenvalues below 0.1 1/s (battery integrators and their printed "
                        "loops); reported only", band="slow"))
    add(Feature("SMT-1 C_T*B", "SMK-1", "markov", (), "markov",
                "k_t / L_m (V_m input in volts, torque row the printed k_t); uses the reading "
                "fix b2 = 294.1 of paper.py"))
    add(Feature("SMT-1 C_T*B as printed", "SMK-1", "markov", (), None,
                "with the printed b2 = 905.9, the odd one out of the 294.1 entries "
                "(paper-consistency.md); reported only", printed_override=0.078 * 905.9))
    # lithium-ion battery (printed in IMK-1 only; IMK-3's blocks are paper.py copies)
    add(Feature("IMK-1 a33", "IMK-1", "diag", (2,), "battery", "-1/(R_t1 C_t1)"))
    add(Feature("IMK-1 a44", "IMK-1", "diag", (3,), "battery", "-1/(R_t2 C_t2)"))
    for j, lab in ((2, "V_c1"), (3, "V_c2"), (4, "SOC")):
        add(Feature(f"IMK-1 a2{j + 1}*a{j + 1}2", "IMK-1", "loop", (1, j), None,
                    f"i_m <-> {lab} loop: cannot be met with the printed 100 Ah pack at a "
                    "feasible operating point (needs R_t about 8 ohm, or a1-a0 about 7e4 V); "
                    "left out"))
    add(Feature("IMK-1 i_m op", "IMK-1", "op", (1,), "op_current",
                "equilibrium current at V_m = 24 V: road load at the operating speed"))
    add(Feature("IMK-1 V_c1 op", "IMK-1", "op", (2,), "op_battery", "R_t1 i_b at the equilibrium"))
    add(Feature("IMK-1 V_c2 op", "IMK-1", "op", (3,), "op_battery", "R_t2 i_b at the equilibrium"))
    add(Feature("IMK-1 omega_m op", "IMK-1", "op", (0,), None,
                "1720 in rescaled units: with k_e = k_t a 72 V pack cannot reach 1720 rad/s, "
                "and 1720 rpm is not the 24 V equilibrium; the speed follows from V_m = 24 V"))
    add(Feature("IMK-1 SOC_n op", "IMK-1", "op", (4,), None,
                "99.96 % after some discharge; the linearization starts full (100 %)",
                ours_factor=100.0))
    # lead-acid battery (printed in IMK-2)
    add(Feature("IMK-2 a33", "IMK-2", "diag", (2,), "battery",
                "-1/(R_theta C_theta): electrolyte thermal rate"))
    add(Feature("IMK-2 a55", "IMK-2", "diag", (4,), "battery", "-1/(R_1 C_1): branch rate"))
    add(Feature("IMK-2 a25*a52", "IMK-2", "loop", (1, 4), "battery",
                "-(K_c u)^2 / (L_m C_1): branch capacitance"))
    add(Feature("IMK-2 a23*a32", "IMK-2", "loop", (1, 2), None,
                "i_m <-> theta_b loop: printed positive; ours is <= 0 (E_m falls with "
                "temperature, Ceraolo) and 0 at full charge; left out"))
    add(Feature("IMK-2 a24*a42", "IMK-2", "loop", (1, 3), None,
                "i_m <-> Q_b loop: would need K_E about 150 V/K with the printed 100 Ah; "
                "left out"))
    add(Feature("IMK-2 i_m op", "IMK-2", "op", (1,), "op_current",
                "equilibrium current at V_m = 24 V"))
    for j, lab, why in ((0, "omega_m", "rescaled speed, as IMK-1"),
                        (2, "theta_b", "4824 is no electrolyte temperature in any unit"),
                        (3, "Q_b", "741 C extracted; the linearization starts full"),
                        (4, "i_1", "4 A; our branch current settles to i_b")):
        add(Feature(f"IMK-2 {lab} op", "IMK-2", "op", (j,), None, f"{why}; reported only"))
    for m in ("IMK-1", "IMK-2"):
        add(Feature(f"IMT-{m[-1]} C_T*B", m, "markov", (), None,
                    "per unit of the IMK input (duty): k_t K_c V_b / L_m; the printed value "
                    "needs K_c about 0.15, and then the 24 V point needs a duty above 1; "
                    "reported only"))
    for m in ("SMK-1", "IMK-1", "IMK-2"):
        add(Feature(f"{m} twin inertia", m, "twin_inertia", (), None,
                    "C_T B / (C_speed A B) = J if the printed outputs are rad/s and N*m; "
                    "SMK-1 gives J = 0.0094 only with its own k_e = 12.8 mV*s/rad (we hold "
                    "k_e = k_t), the IMK output rows are rescaled; reported only"))
    # flexible shafts: only the motor block and the wheel rate agree between the three
    for m in ("SMK-2", "IMK-3", "IMK-4"):
        add(Feature(f"{m} a11", m, "diag", (0,), "damping",
                    "-(b_m + b_ps/n_g^2) / J_m: propeller-shaft damper at the motor"))
        add(Feature(f"{m} a22", m, "diag", (1,), "motor", "-(R_m + R_batt (K_c u)^2) / L_m"))
        add(Feature(f"{m} a12*a21", m, "loop", (0, 1), "motor",
                    "-k_t k_e / (J_m L_m): motor rotor inertia"))
        add(Feature(f"{m} a44", m, "diag", (3,), "damping",
                    "-(b_ds + b_w + drag slope) / J_f2: wheel-side damping"))
        add(Feature(f"{m} a33", m, "diag", (2,), None,
                    "-5.98e-3 (SMK-2) vs -30.18 (IMK-3/4); " + _LEFT_OUT_SHAFT))
        add(Feature(f"{m} a34*a43", m, "loop", (2, 3), None,
                    "printed sign differs between SMK-2 and IMK-3/4; " + _LEFT_OUT_SHAFT))
        add(Feature(f"{m} a15*a51", m, "loop", (0, 4), None,
                    "motor-side spring, printed 8.6e-5 (SMK-2) vs 0.06 (IMK-3/4); "
                    + _LEFT_OUT_SHAFT))
        for band in ("fast", "slow"):
            add(Feature(f"{m} eig" + (" slow" if band == "slow" else ""), m, "eig", (), None,
                        "functions of the left-out shaft entries (SMK-2's are unstable); "
                        "reported only", band=band))
    add(Feature("SMT-2 C_T*B", "SMK-2", "markov", (), "markov",
                "k_t / L_m; SMT-2's torque row is assembled from (16) with the printed k_t "
                "(its printed row copies the speed row)"))
    for m in ("IMK-3", "IMK-4"):
        add(Feature(f"IMT-{m[-1]} C_T*B", m, "markov", (), None,
                    "per unit of the IMK input; as IMT-1, reported only"))
    add(Feature("IMK-3 i_m op", "IMK-3", "op", (1,), "op_current",
                "equilibrium current at V_m = 24 V"))
    add(Feature("IMK-3 V_c1 op", "IMK-3", "op", (7,), "op_battery",
                "R_t1 i_b (0.12 vs IMK-1's 0.15)"))
    add(Feature("IMK-3 V_c2 op", "IMK-3", "op", (8,), "op_battery", "R_t2 i_b"))
    add(Feature("IMK-3 omega_m op", "IMK-3", "op", (0,), None, "1751, rescaled; reported only"))
    add(Feature("IMK-4 i_m op", "IMK-4", "op", (1,), "op_current",
                "equilibrium current at V_m = 24 V"))
    add(Feature("IMK-4 omega_m op", "IMK-4", "op", (0,), None, "1751, rescaled; reported only"))
    keys = [x.key for x in f]
    assert len(keys) == len(set(keys)), "feature keys must be unique"
    return tuple(f)


def printed_systems() -> Dict[str, LinearSystem]:
    """The printed speed models (with the reading fixes of ``paper.printed_model``)."""
    out = {}
    for m in SPEED_MODELS:
        pm = paper.printed_model(m, fixed=True)
        out[m] = LinearSystem(A=np.asarray(pm["A"], float), B=np.asarray(pm["B"], float),
                              c_speed=np.asarray(pm["C_speed"], float),
                              c_torque=np.asarray(pm["C_torque"], float),
                              x_op=None if pm["x_op"] is None else np.asarray(pm["x_op"], float))
    return out


def printed_value(feat: Feature, printed: Mapping[str, LinearSystem]):
    """The printed value of ``feat``."""
    if feat.printed_override is not None:
        return feat.printed_override
    v = feature_value(feat, printed[feat.model])
    return _sorted_eigs(v) if feat.kind == "eig" else v


# ------------------------------------------------------------------------------------------
# Our side: parameters -> operating point -> linear systems
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FreeParam:
    """One fitted constant: its place in the parameter sets, start value and search bounds.

    ``kind`` None means both sets share the value (motor, mechanics, shafts, vehicle).
    """

    name: str
    section: str
    field: str
    kind: Optional[str]
    start: float
    lo: float
    hi: float
    unit: str


#: The fitted constants with their fixed start values (plausible physical guesses, not the
#: optimum) and search bounds. k_t = 0.078 (printed) and k_e = k_t stay fixed.
FREE_PARAMS: Tuple[FreeParam, ...] = (
    FreeParam("motor.r_m_ohm", "motor", "r_m_ohm", None, 0.012, 1e-4, 0.5, "ohm"),
    FreeParam("motor.l_m_h", "motor", "l_m_h", None, 0.003, 1e-5, 0.1, "H"),
    FreeParam("motor.j_m_kgm2", "motor", "j_m_kgm2", None, 1e-3, 1e-5, 0.1, "kg*m^2"),
    FreeParam("vehicle.m_v_kg", "vehicle", "m_v_kg", None, 50.0, 1.0, 2000.0, "kg"),
    FreeParam("gear.b_w_nms_per_rad", "gear", "b_w_nms_per_rad", None, 0.1, 1e-4, 50.0,
              "N*m*s/rad"),
    FreeParam("shaft.b_ps_nms_per_rad", "shaft", "b_ps_nms_per_rad", None, 0.1, 1e-4, 100.0,
              "N*m*s/rad"),
    FreeParam("shaft.b_ds_nms_per_rad", "shaft", "b_ds_nms_per_rad", None, 1.0, 1e-3, 1e3,
              "N*m*s/rad"),
    FreeParam("liion.r_d_ohm", "battery", "r_d_ohm", "liion", 0.01, 1e-4, 0.5, "ohm"),
    FreeParam("liion.r_t1_ohm", "battery", "r_t1_ohm", "liion", 0.002, 1e-5, 0.1, "ohm"),
    FreeParam("liion.c_t1_f", "battery", "c_t1_f", "liion", 1000.0, 1.0, 1e7, "F"),
    FreeParam("liion.r_t2_ohm", "battery", "r_t2_ohm", "liion", 0.002, 1e-5, 0.1, "ohm"),
    FreeParam("liion.c_t2_f", "battery", "c_t2_f", "liion", 1000.0, 1.0, 1e7, "F"),
    FreeParam("leadacid.r_00_ohm", "battery", "r_00_ohm", "leadacid", 0.05, 1e-4, 0.5, "ohm"),
    FreeParam("leadacid.r_1_ohm", "battery", "r_1_ohm", "leadacid", 0.01, 1e-4, 1.0, "ohm"),
    FreeParam("leadacid.c_1_f", "battery", "c_1_f", "leadacid", 5e4, 10.0, 1e8, "F"),
    FreeParam("leadacid.r_theta_k_per_w", "battery", "r_theta_k_per_w", "leadacid", 1e-3,
              1e-5, 10.0, "K/W"),
)


def free_param(name: str) -> FreeParam:
    """The :class:`FreeParam` called ``name``."""
    for fp in FREE_PARAMS:
        if fp.name == name:
            return fp
    raise KeyError(f"free parameter {name!r}; accepted: {', '.join(p.name for p in FREE_PARAMS)}")


def apply_values(values: Mapping[str, float], base_li: PlantParams,
                 base_la: PlantParams) -> Tuple[PlantParams, PlantParams]:
    """``(liion, leadacid)`` parameter sets with the fitted ``values`` put in."""
    out = []
    for base, kind in ((base_li, "liion"), (base_la, "leadacid")):
        sections: Dict[str, Dict[str, float]] = {}
        for name, val in values.items():
            fp = free_param(name)
            if fp.kind in (None, kind):
                sections.setdefault(fp.section, {})[fp.field] = float(val)
        out.append(with_overrides(base, **sections) if sections else base)
    return out[0], out[1]


def operating_speed_kmh(params: PlantParams, v_m_v: float = V_OP_V) -> float:
    """Cruise speed on the flat at which the steady motor voltage is ``v_m_v``.

    At the equilibrium ``V_m = k_e omega + R_m i`` with ``k_t i`` the steady road load
    (drag included: the IBEV models), so the speed follows from the voltage alone.
    """
    model = make_model("IMK-1" if params.battery_kind == "liion" else "IMK-2", params)
    m = params.motor
    ratio = model.motor_speed_per_vehicle_speed()

    def excess(v):
        return (m.k_e_vs_per_rad * v * ratio
                + m.r_m_ohm * model.steady_torque_nm(v) / m.k_t_nm_per_a - v_m_v)

    lo, hi = 1e-3, 150.0
    if excess(hi) < 0.0:
        raise ValueError(f"operating_speed_kmh: V_m = {v_m_v} V is not reached below "
                         f"{hi * 3.6:.0f} km/h with {params.name!r}")
    return 3.6 * brentq(excess, lo, hi, xtol=1e-13, rtol=1e-14)


def operating_signals(params: PlantParams, speed_kmh: float) -> Dict[str, float]:
    """Motor voltage, battery voltage and current, duty and speed of the rigid IBEV model at
    its linearization point (kernel signals)."""
    from . import kernels as K

    name = "IMK-1" if params.battery_kind == "liion" else "IMK-2"
    lin = linearize(name, params, speed_kmh)
    model = make_model(name, params)
    xk = np.zeros(model.n_states + K.NQ)
    xk[: model.n_states] = lin.x_op
    sig = np.empty(K.NSIG)
    K.signals(int(model.model_id), xk, float(lin.u_op), 0.0, model.p, sig)
    return dict(speed_kmh=float(speed_kmh), omega_m_radps=float(lin.x_op[0]),
                i_m_a=float(lin.x_op[1]), duty=float(lin.u_op), v_m_v=float(sig[K.Sig.V_M]),
                v_b_v=float(sig[K.Sig.V_B]), i_b_a=float(sig[K.Sig.I_B]))


def our_systems(li: PlantParams, la: PlantParams, models: Sequence[str],
                speed_kmh: float) -> Dict[str, LinearSystem]:
    """Our linearized speed models at ``speed_kmh`` with their torque twins' output rows."""
    out = {}
    for m in models:
        params = la if battery_of(m) == "leadacid" else li
        lm = linearize(m, params, speed_kmh)
        c_t = make_model(TORQUE_OF[m], params).output_row()
        vpi = (params.motor.k_c * params.battery.v_nominal_v) if m.startswith("SM") else 1.0
        out[m] = LinearSystem(A=lm.A, B=lm.B, c_speed=lm.C, c_torque=c_t, x_op=lm.x_op,
                              volts_per_input=vpi)
    return out


# ------------------------------------------------------------------------------------------
# The fit
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_parameters`.

    Attributes
    ----------
    values : dict
        Fitted value of every free parameter (physical units).
    start : dict
        The start values used.
    weights : dict
        Group weights used.
    speed_kmh : float
        The operating speed (V_m = 24 V) at the fitted values.
    cost : float
        0.5 * sum of squared weighted residuals.
    nfev : int
    status : int
    message : str
    determined_by : dict
        Parameter name -> [(feature key, elasticity)], largest first: d ln(value) /
        d ln(printed feature) of the weighted least-squares solution (features carrying at
        least 2 % of the squared elasticities). For a parameter at a search bound: the
        features whose residuals push it there, with their share of the gradient.
    at_bound : dict
        Parameter name -> ``"lower"`` or ``"upper"`` for parameters at a search bound.
    """

    values: Dict[str, float]
    start: Dict[str, float]
    weights: Dict[str, float]
    speed_kmh: float
    cost: float
    nfev: int
    status: int
    message: str
    determined_by: Dict[str, List[Tuple[str, float]]] = field(default_factory=dict)
    at_bound: Dict[str, str] = field(default_factory=dict)


class _Problem:
    """The weighted residual vector as a function of log-parameters."""

    def __init__(self, features: Sequence[Feature], free: Sequence[FreeParam],
                 weights: Mapping[str, float], base_li: PlantParams, base_la: PlantParams):
        unknown = [g for g in weights if g not in WEIGHT_GROUPS]
        if unknown:
            raise ValueError(f"weights: unknown group(s) {', '.join(unknown)}; accepted: "
                             f"{', '.join(WEIGHT_GROUPS)}")
        self.free = tuple(free)
        self.weights = dict(weights)
        self.used = [f for f in features if f.group and self.weights.get(f.group, 0.0) > 0.0]
        if not self.used:
            raise ValueError("fit: no feature has a positive weight")
        self.base = (base_li, base_la)
        self.printed = printed_systems()
        self.targets = [printed_value(f, self.printed) for f in self.used]
        self.models = sorted({f.model for f in self.used})
        self.rows: List[str] = []  # feature key of every residual component
        self.row_groups: List[str] = []
        for f, t in zip(self.used, self.targets):
            n = 1
            if f.kind == "eig":
                n = 2 * len(eig_bands(t, t)[f.band][0])
            self.rows += [f.key] * n
            self.row_groups += [f.group] * n
        self.nfev = 0

    def values(self, x: np.ndarray) -> Dict[str, float]:
        return {fp.name: float(math.exp(xi)) for fp, xi in zip(self.free, x)}

    def systems(self, values: Mapping[str, float]):
        li, la = apply_values(values, *self.base)
        speed = operating_speed_kmh(li)
        return our_systems(li, la, self.models, speed), speed

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.nfev += 1
        try:
            systems, _ = self.systems(self.values(x))
        except (RuntimeError, ValueError):
            # no feasible 24 V operating point (e.g. a battery that cannot deliver it): a
            # large constant residual makes the trust region step back
            return np.full(len(self.rows), INFEASIBLE_RESIDUAL)
        parts = []
        for f, t in zip(self.used, self.targets):
            r = residual_components(f, t, feature_value(f, systems[f.model], ours=True))
            # a sign flip cannot be expressed as a log ratio: a large constant penalty
            parts.append(self.weights[f.group] * np.where(np.isfinite(r), r, INFEASIBLE_RESIDUAL))
        return np.concatenate(parts)

    def jac(self, x: np.ndarray) -> np.ndarray:
        f0 = self(x)
        jm = np.empty((f0.size, x.size))
        for k in range(x.size):
            xk = x.copy()
            xk[k] += JAC_STEP
            jm[:, k] = (self(xk) - f0) / JAC_STEP
        return jm


def fit_parameters(features: Optional[Sequence[Feature]] = None,
                   free: Optional[Sequence[FreeParam]] = None,
                   weights: Optional[Mapping[str, float]] = None,
                   base: Optional[Tuple[PlantParams, PlantParams]] = None,
                   start: Optional[Mapping[str, float]] = None,
                   max_nfev: int = 200) -> FitResult:
    """Weighted least squares of the scale-free printed features over ``free``.

    Parameters
    ----------
    features : sequence of Feature, default :func:`feature_catalogue`
        Features with a group whose weight is positive enter the fit.
    free : sequence of FreeParam, default :data:`FREE_PARAMS`
        The fitted constants; every other value is taken from ``base``.
    weights : mapping group -> weight, default :data:`DEFAULT_WEIGHTS`
    base : (liion, leadacid) PlantParams, default :func:`base_params`
    start : mapping name -> value, default the ``start`` of each FreeParam
    max_nfev : int
        Iteration budget of ``scipy.optimize.least_squares``.

    Returns
    -------
    FitResult
        Deterministic: the same inputs give bit-identical values.
    """
    features = feature_catalogue() if features is None else tuple(features)
    free = FREE_PARAMS if free is None else tuple(free)
    weights = dict(DEFAULT_WEIGHTS if weights is None else weights)
    base = base_params() if base is None else base
    start = {fp.name: fp.start for fp in free} if start is None else dict(start)
    prob = _Problem(features, free, weights, *base)
    x0 = np.array([math.log(start[fp.name]) for fp in free])
    lo = np.array([math.log(fp.lo) for fp in free])
    hi = np.array([math.log(fp.hi) for fp in free])
    res = least_squares(prob, np.clip(x0, lo, hi), jac=prob.jac, bounds=(lo, hi), method="trf",
                        x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    values = prob.values(res.x)
    _, speed = prob.systems(values)
    at_bound = {}
    for k, fp in enumerate(free):
        if res.x[k] <= lo[k] + 1e-9:
            at_bound[fp.name] = "lower"
        elif res.x[k] >= hi[k] - 1e-9:
            at_bound[fp.name] = "upper"
    determined = _determined_by(prob, res.x, at_bound)
    return FitResult(values=values, start=start, weights=weights, speed_kmh=speed,
                     cost=float(res.cost), nfev=int(prob.nfev), status=int(res.status),
                     message=str(res.message), determined_by=determined, at_bound=at_bound)


def _determined_by(prob: "_Problem", x: np.ndarray,
                   at_bound: Mapping[str, str]) -> Dict[str, List[Tuple[str, float]]]:
    """Elasticities d ln(theta_k) / d ln(printed_i) of the solution (see :class:`FitResult`).

    With r_i = w_i (ln f_i - ln p_i) and the Gauss-Newton step dtheta = -pinv(J) dr, a
    printed change d ln p_i moves ln theta by pinv(J)[:, i] w_i d ln p_i. Parameters at a
    bound are held there; for them the gradient shares J_ik r_i are listed instead.
    """
    r = prob(x)
    jm = prob.jac(x)
    names = [fp.name for fp in prob.free]
    w_rows = np.array([prob.weights[g] for g in prob.row_groups])
    free_idx = [k for k, n in enumerate(names) if n not in at_bound]
    out: Dict[str, List[Tuple[str, float]]] = {}
    if free_idx:
        g = np.linalg.pinv(jm[:, free_idx]) * w_rows[None, :]
        for row, k in enumerate(free_idx):
            out[names[k]] = _aggregate(prob.rows, g[row], share=False)
    for k, n in enumerate(names):
        if n in at_bound:
            out[n] = _aggregate(prob.rows, jm[:, k] * r, share=True)
    return out


def _aggregate(rows: Sequence[str], vals: np.ndarray, share: bool) -> List[Tuple[str, float]]:
    """Per feature key: the signed value of a one-row feature or the root sum of squares
    (``share``: the fraction of the squared total instead); keys with >= 2 % of the squared
    total, at most six, largest first."""
    sq: Dict[str, float] = {}
    one: Dict[str, float] = {}
    count: Dict[str, int] = {}
    for key, v in zip(rows, vals):
        sq[key] = sq.get(key, 0.0) + float(v) ** 2
        one[key] = float(v)
        count[key] = count.get(key, 0) + 1
    total = sum(sq.values())
    if total <= 0.0:
        return []
    if share:
        agg = {k: sq[k] / total for k in sq}
    else:
        agg = {k: (one[k] if count[k] == 1 else math.sqrt(sq[k])) for k in sq}
    ranked = sorted(sq, key=lambda k: (-sq[k], k))
    return [(k, agg[k]) for k in ranked if sq[k] / total >= 0.02][:6]


def sensitivity(result: FitResult, factors: Sequence[float] = (0.5, 2.0),
                base: Tuple[PlantParams, PlantParams] = None,
                features: Sequence[Feature] = None) -> List[Dict[str, Any]]:
    """Refit with each group weight multiplied by each factor (warm start at ``result``).

    A group left out (weight 0) is refitted once at weight 1 instead (the what-if).

    Returns one dict per run: ``group``, ``factor`` (None for a what-if), ``weight``,
    ``cost``, ``values`` and ``change_pct`` (100 (new / nominal - 1) per parameter).
    """
    out = []
    free = [free_param(n) for n in result.values]
    for g in WEIGHT_GROUPS:
        runs = [None] if result.weights.get(g, 0.0) == 0.0 else list(factors)
        for fac in runs:
            w = dict(result.weights)
            w[g] = 1.0 if fac is None else w[g] * fac
            r = fit_parameters(features=features, free=free, weights=w, base=base,
                               start=result.values)
            out.append(dict(group=g, factor=fac, weight=w[g], cost=r.cost, values=r.values,
                            change_pct={n: 100.0 * (r.values[n] / result.values[n] - 1.0)
                                        for n in r.values}))
    return out


# ------------------------------------------------------------------------------------------
# The parameter files
# ------------------------------------------------------------------------------------------

def _assumed(value, reason):
    return {"value": value, "tag": "assumed", "reason": reason}


#: Assumed values of the paper-fit vehicle that differ from (or need another reason than)
#: the molina set; every other assumed/printed/derived value is the molina set's.
_OVERRIDES: Dict[str, Dict[str, Any]] = {
    "motor.i_max_a": _assumed(700.0, "the same 72 V controller as the molina set"),
    "gear.j_t_kgm2": _assumed(0.005, "small final-drive inertia: the printed a12*a21 leave "
                              "about 0.059 kg*m^2 for the whole reflected drive"),
    "gear.j_w_kgm2": _assumed(0.1, "light wheels of a low-inertia drive (J_w/n^2 = 0.0036 "
                              "kg*m^2 of the 0.059 at the motor)"),
    "shaft.k_ps_nm_per_rad": _assumed(12.0, "not determined (printed shaft entries left "
                                      "out): puts the propeller-shaft mode near 30 Hz with the "
                                      "fitted rotor inertia, as in the molina set"),
    "shaft.k_ds_nm_per_rad": _assumed(300.0, "not determined (printed shaft entries left "
                                      "out): puts the driveline shuffle mode near 10 Hz, as in "
                                      "the molina set"),
    "vehicle.c_d": _assumed(0.05, "the printed matrices show no drag: SMK-2 (no drag) and "
                            "IMK-3/4 (drag) print the same a44 = -0.98, and a drag slope adds "
                            "to the IMK a11 (-0.40); fitted freely, c_d runs to this smallest "
                            "accepted value (MODELS.md)"),
    "vehicle.t_brake_max_nm": _assumed(50.0, "friction brake at the wheels, about 0.7 g for "
                                       "the fitted equivalent mass"),
}


def _template_doc(kind: str) -> Dict[str, Any]:
    doc = yaml.safe_load((DATA_DIR / f"molina_itb3_{kind}.yaml").read_text())
    for key, entry in _OVERRIDES.items():
        sec, name = key.split(".")
        doc[sec][name] = copy.deepcopy(entry)
    return doc


def base_params() -> Tuple[PlantParams, PlantParams]:
    """``(liion, leadacid)`` sets before the fit: the molina values with :data:`_OVERRIDES`."""
    return params_from_dict(_template_doc("liion")), params_from_dict(_template_doc("leadacid"))


def _round(v: float) -> float:
    return float(f"{v:.{SIG_DIGITS}g}")


def _fmt_determined(name: str, result: FitResult, n: int = 4) -> str:
    """Source text of a fitted value: its elasticities, or what pushes it to a bound."""
    det = list(result.determined_by.get(name, []))[:n]
    if name in result.at_bound:
        fp = free_param(name)
        bound = fp.lo if result.at_bound[name] == "lower" else fp.hi
        feats = ", ".join(f"{k} ({100 * v:.0f} % of the gradient)" for k, v in det)
        return (f"weighted least squares (ibev_plant.fit): at its {result.at_bound[name]} "
                f"search bound {bound:g}, pushed there by {feats}")
    feats = ", ".join(f"{k} {v:+.2f}" for k, v in det)
    return (f"weighted least squares (ibev_plant.fit) to the printed features; "
            f"d ln(value)/d ln(printed): {feats}")


def _fmt_residual(name: str, result: FitResult, table: Mapping[str, dict], n: int = 4) -> str:
    """Residual text of a fitted value: printed vs fitted for the features determining it."""
    parts = []
    for key, _ in list(result.determined_by.get(name, []))[:n]:
        # an eig feature's rows are "<key> 1", "<key> 2", ... ("<key> slow k" is another one)
        rows = [table[key]] if key in table else [
            r for k, r in table.items() if k.startswith(key + " ") and k[len(key) + 1:].isdigit()]
        if not rows:
            continue
        if len(rows) == 1:
            parts.append(f"{key}: {_fmt_pr_fit(rows[0])}")
        else:
            worst = max(r["residual"] for r in rows)
            parts.append(f"{key}: {len(rows)} eigenvalues, largest rel. distance {worst:.3f}")
    return "; ".join(parts)


def _fmt_num(v) -> str:
    if isinstance(v, (list, tuple)):
        re_, im = v
        if abs(im) < 1e-12:
            return f"{re_:.4g}"
        return f"{re_:.4g}{'+' if im >= 0 else '-'}{abs(im):.4g}j"
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.4g}"


def _fmt_pr_fit(row: Mapping[str, Any]) -> str:
    res = row["residual"]
    tail = "sign differs" if res is None else (
        f"ln ratio {res:+.3f}" if row["kind"] != "eig" else f"rel. distance {res:.3f}")
    return f"printed {_fmt_num(row['printed'])}, fitted {_fmt_num(row['fitted'])} ({tail})"


def build_docs(result: FitResult, table_rows: Sequence[Mapping[str, Any]],
               substep_flexible_s: float, max_flex_eig: float,
               max_rigid_eig: float) -> Dict[str, Dict[str, Any]]:
    """The two YAML documents: template values, fitted values tagged ``fitted``."""
    table = {r["key"]: r for r in table_rows}
    docs = {}
    for kind, name in (("liion", NAME_LIION), ("leadacid", NAME_LEADACID)):
        doc = _template_doc(kind)
        doc["name"] = name
        chem = ("3 x 24 V / 100 Ah lithium-ion" if kind == "liion"
                else "6 x 12 V / 100 Ah lead-acid")
        doc["description"] = (
            f"Low-inertia drive fitted to the paper's printed matrices ({chem}, 72 V, BLDC "
            f"k_t = 0.078 N*m/A): motor, mechanics, shafts and battery network by weighted "
            f"least squares to the scale-free printed features (ibev_plant.fit). Its "
            f"linearization point is the 24 V equilibrium at {result.speed_kmh:.2f} km/h. Not "
            f"a plausible car: see MODELS.md, 'Second parameter set'.")
        for fname, val in result.values.items():
            fp = free_param(fname)
            if fp.kind not in (None, kind):
                continue
            entry = {"value": _round(val), "tag": "fitted",
                     "source": _fmt_determined(fname, result),
                     "residual": _fmt_residual(fname, result, table)}
            if fp.section == "battery":
                doc["battery"][fp.field] = entry
            else:
                doc[fp.section][fp.field] = entry
        h_rig = 0.01
        tau_cl = float(doc["motor"]["tau_current_loop_s"]["value"])
        doc["integration"]["substep_rigid_s"] = _assumed(
            h_rig,
            f"RK4 sub-step with h*|lambda| = {h_rig * max_rigid_eig:.2f} for the fastest mode "
            f"of the fitted rigid models ({max_rigid_eig:.1f} 1/s); the current limiter's "
            f"1/tau = {1.0 / tau_cl:.0f} 1/s gives {h_rig / tau_cl:.2f}")
        doc["integration"]["substep_flexible_s"] = _assumed(
            substep_flexible_s,
            f"RK4 sub-step with h*|lambda| = {substep_flexible_s * max_flex_eig:.2f} for the "
            f"fastest mode of the fitted flexible models ({max_flex_eig:.0f} 1/s)")
        docs[name] = doc
    return docs


def _yaml_scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        s = repr(float(v))
        mant, _, exp = s.partition("e")
        if exp and "." not in mant:  # PyYAML reads 1e-05 as a string, 1.0e-05 as a float
            s = f"{mant}.0e{exp}"
        return s
    s = str(v)
    if s.replace("_", "").isalnum() and not s[0].isdigit():
        return s
    return json.dumps(s, ensure_ascii=False)


def _yaml_entry(e: Mapping[str, Any]) -> str:
    order = [k for k in ("value", "tag", "source", "reason", "residual") if k in e]
    return "{" + ", ".join(f"{k}: {_yaml_scalar(e[k])}" for k in order) + "}"


_HEADER = """\
# {name}: a second vehicle fitted to the paper's printed matrices ({chem}).
# GENERATED by `python -m ibev_plant.fit --out DIR` (ibev_plant/fit.py); do not edit by hand:
# change fit.py and regenerate. Tags: printed = stated in the paper; derived = computed from
# printed numbers; assumed = chosen (reason given; values not listed in fit.py's overrides are
# the molina set's); fitted = weighted least squares to the scale-free printed features
# (source: the features carrying the value, with their share of its sensitivity; residual:
# printed vs fitted for those features). The residual table is paper_fit_residuals.md.
# Nothing here is fitted to a printed result (Tables 2/3, settling times).
"""


def dump_doc(doc: Mapping[str, Any]) -> str:
    """The YAML text of one parameter document (one tagged entry per line)."""
    chem = "lithium-ion" if doc["battery_kind"] == "liion" else "lead-acid"
    lines = [_HEADER.format(name=doc["name"], chem=chem).rstrip("\n")]
    lines.append(f"name: {doc['name']}")
    lines.append(f"description: {_yaml_scalar(doc['description'])}")
    lines.append(f"battery_kind: {doc['battery_kind']}")
    lines.append(f"inverter_model: {_yaml_entry(doc['inverter_model'])}")
    for sec in ("motor", "gear", "shaft", "vehicle", "battery", "integration"):
        lines.append(f"{sec}:")
        for k, v in doc[sec].items():
            if k == "charge":
                lines.append("  charge:")
                lines += [f"    {ck}: {_yaml_entry(cv)}" for ck, cv in v.items()]
            else:
                lines.append(f"  {k}: {_yaml_entry(v)}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------
# The residual table
# ------------------------------------------------------------------------------------------

def _jsonable(v):
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v]
    if isinstance(v, complex):
        return [float(v.real), float(v.imag)]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def feature_table(li: PlantParams, la: PlantParams, weights: Mapping[str, float],
                  speed_kmh: float, features: Sequence[Feature] = None) -> List[Dict[str, Any]]:
    """One row per printed feature (per printed eigenvalue for ``eig``) on ``li``/``la``.

    Row keys: key, model, kind, group, weight, scale_free, printed, fitted, residual (ln
    ratio, or the relative distance of an eigenvalue; None if the signs differ), note.
    """
    features = feature_catalogue() if features is None else tuple(features)
    printed = printed_systems()
    ours = our_systems(li, la, sorted({f.model for f in features}), speed_kmh)
    rows = []
    for f in features:
        w = float(weights.get(f.group, 0.0)) if f.group else 0.0
        p = printed_value(f, printed)
        v = feature_value(f, ours[f.model], ours=True)
        common = dict(model=f.model, kind=f.kind, group=f.group, weight=w,
                      scale_free=f.scale_free, note=f.note)
        if f.kind == "eig":
            pb, mb = eig_bands(p, v)[f.band]
            comp = residual_components(f, p, v).reshape(-1, 2)
            for k, (pk, mk, ck) in enumerate(zip(pb, mb, comp)):
                rows.append(dict(key=f"{f.key} {k + 1}", printed=_jsonable(complex(pk)),
                                 fitted=_jsonable(complex(mk)),
                                 residual=float(math.hypot(*ck)), **common))
        else:
            r = float(residual_components(f, p, v)[0])
            rows.append(dict(key=f.key, printed=float(p), fitted=_jsonable(float(v)),
                             residual=r if math.isfinite(r) else None, **common))
    return rows


def _fastest(li: PlantParams, la: PlantParams, speed_kmh: float, models: Sequence[str]) -> float:
    """Largest |eigenvalue| of the linearized ``models``, 1/s."""
    sys_ = our_systems(li, la, models, speed_kmh)
    return max(float(np.max(np.abs(np.linalg.eigvals(s.A)))) for s in sys_.values())


def _substep_for(max_eig: float, control_dt_s: float = 0.01) -> float:
    """Largest sub-step dividing ``control_dt_s`` with h*|lambda|max <= 1 (RK4 is stable to 2.8)."""
    for n in range(1, 1001):
        h = control_dt_s / n
        if h * max_eig <= 1.0:
            return h
    raise ValueError(f"fastest flexible mode {max_eig:.3g} 1/s needs a sub-step below 1e-5 s")


def render_markdown(report: Mapping[str, Any]) -> str:
    """The residual report as Markdown (fitted values, features, sensitivity)."""
    L: List[str] = []
    L.append("# Paper-fit parameter sets: fit residuals")
    L.append("")
    L.append("Generated by `python -m ibev_plant.fit --out DIR` (`ibev_plant/fit.py`); do not "
             "edit. Weighted least squares of the scale-free features of the printed matrices "
             "(all six speed models and their torque twins; `ibev_msgs_py.paper.printed_model`"
             " with its reading fixes) over the constants below; every other value is assumed "
             "(see the YAML files). Deterministic: fixed start values, forward-difference "
             f"Jacobian (step {JAC_STEP:g} in log-parameters), no restarts.")
    L.append("")
    fit = report["fit"]
    L.append(f"- Operating point: equilibrium at V_m = {report['v_op_v']:g} V on the flat, "
             f"{report['op_speed_kmh']:.3f} km/h = {report['op_speed_radps']:.2f} rad/s at the "
             f"motor; linearize the shipped sets with `linearize(name, params, speed_kmh="
             f"{report['op_speed_kmh']:.6g})`.")
    L.append(f"- Cost 0.5*sum(r^2) = {fit['cost']:.5g} after {fit['nfev']} evaluations "
             f"(status {fit['status']}: {fit['message']}).")
    L.append("- Residuals: ln(fitted/printed) for scalars; for eigenvalues |fitted - printed| / "
             f"max(|printed|, {report['eig_floor_per_s']:g} 1/s) after an optimal assignment.")
    L.append("- Weights: " + ", ".join(f"{g} {w:g}" for g, w in report["weights"].items())
             + "; a feature without a group is reported, not fitted.")
    L.append("")
    L.append("## Fitted values")
    L.append("")
    L.append("Determined by: the elasticities d ln(value) / d ln(printed feature) of the "
             "solution (largest first); for a value at a search bound, the features pushing "
             "it there (share of the gradient).")
    L.append("")
    L.append("| parameter | start | fitted | unit | determined by |")
    L.append("|---|---|---|---|---|")
    for name, p in report["params"].items():
        if p["at_bound"]:
            det = f"**at the {p['at_bound']} bound**, pushed by " + ", ".join(
                f"{k} ({100 * v:.0f} %)" for k, v in p["determined_by"][:4])
        else:
            det = ", ".join(f"{k} {v:+.2f}" for k, v in p["determined_by"][:5])
        L.append(f"| `{name}` | {p['start']:.4g} | {p['value']:.6g} | {p['unit']} | {det} |")
    L.append("")
    L.append("## Printed features: printed vs fitted")
    L.append("")
    L.append("| feature | group (weight) | printed | fitted | residual | note |")
    L.append("|---|---|---|---|---|---|")
    for r in report["features"]:
        grp = f"{r['group']} ({r['weight']:g})" if r["group"] else "reported only"
        res = "sign differs" if r["residual"] is None else f"{r['residual']:+.3f}"
        sf = "" if r["scale_free"] else " (not scale-free)"
        note = r["note"].replace("|", "\\|")  # a bare | would split the table cell
        L.append(f"| {r['key']} | {grp} | {_fmt_num(r['printed'])} | {_fmt_num(r['fitted'])} "
                 f"| {res} | {note}{sf} |")
    sens = report.get("sensitivity")
    if sens:
        L.append("")
        L.append("## Sensitivity to the weights")
        L.append("")
        L.append("Each group weight times 0.5 and 2 (a group left out: at weight 1, the "
                 "what-if), refitted from the nominal optimum; change of each fitted value in "
                 "percent. The last row is the largest change over the x0.5/x2 runs.")
        L.append("")
        names = list(report["params"])
        short = [n.split(".", 1)[1] for n in names]
        L.append("| weight | cost | " + " | ".join(short) + " |")
        L.append("|---|---|" + "---|" * len(names))
        for s in sens:
            lab = (f"{s['group']} x{s['factor']:g}" if s["factor"] is not None
                   else f"{s['group']} = {s['weight']:g} (what-if)")
            L.append(f"| {lab} | {s['cost']:.4g} | "
                     + " | ".join(f"{s['change_pct'][n]:+.1f}" for n in names) + " |")
        scaled = [s for s in sens if s["factor"] is not None]
        L.append("| max abs (x0.5, x2) | | " + " | ".join(
            f"{max(abs(s['change_pct'][n]) for s in scaled):.1f}" for n in names) + " |")
    return "\n".join(L) + "\n"


# ------------------------------------------------------------------------------------------
# Command
# ------------------------------------------------------------------------------------------

def run(out_dir: Path, with_sensitivity: bool = True) -> Dict[str, Any]:
    """Fit, write the two parameter files and the residual table (JSON + Markdown).

    The table is computed from the written files (values rounded to :data:`SIG_DIGITS`), so
    linearizing the shipped YAML reproduces it.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    base = base_params()
    result = fit_parameters(base=base)
    # provisional table for the source/residual texts, then the files, then the final table
    li0, la0 = apply_values({k: _round(v) for k, v in result.values.items()}, *base)
    max_eig = _fastest(li0, la0, result.speed_kmh, ("SMK-2", "IMK-3", "IMK-4"))
    max_rigid = _fastest(li0, la0, result.speed_kmh, ("SMK-1", "IMK-1", "IMK-2"))
    h_flex = _substep_for(max_eig)
    rows0 = feature_table(li0, la0, result.weights, result.speed_kmh)
    docs = build_docs(result, rows0, h_flex, max_eig, max_rigid)
    paths = {}
    for name, doc in docs.items():
        path = out_dir / f"{name}.yaml"
        path.write_text(dump_doc(doc))
        paths[name] = path
    li, la = load_params(paths[NAME_LIION]), load_params(paths[NAME_LEADACID])
    speed = operating_speed_kmh(li)
    rows = feature_table(li, la, result.weights, speed)
    lin = linearize("IMK-1", li, speed)
    report: Dict[str, Any] = dict(
        generated_by="python -m ibev_plant.fit",
        v_op_v=V_OP_V, eig_floor_per_s=EIG_FLOOR_PER_S, jac_step=JAC_STEP,
        op_speed_kmh=speed, op_speed_radps=float(lin.x_op[0]),
        op_v_m_v=operating_signals(li, speed)["v_m_v"],
        op_signals={k: operating_signals(pp, speed) for k, pp in ((NAME_LIION, li),
                                                                   (NAME_LEADACID, la))},
        weights=result.weights,
        fit=dict(cost=result.cost, nfev=result.nfev, status=result.status,
                 message=result.message),
        params={n: dict(value=_round(v), start=result.start[n], unit=free_param(n).unit,
                        bounds=[free_param(n).lo, free_param(n).hi],
                        at_bound=result.at_bound.get(n),
                        determined_by=[[k, s] for k, s in result.determined_by.get(n, [])])
                for n, v in result.values.items()},
        flexible_fastest_mode_per_s=max_eig, substep_flexible_s=h_flex,
        features=rows,
    )
    if with_sensitivity:
        report["sensitivity"] = sensitivity(result, base=base)
    (out_dir / f"{RESIDUALS_STEM}.json").write_text(
        json.dumps(_jsonable_tree(report), indent=1, sort_keys=False) + "\n")
    (out_dir / f"{RESIDUALS_STEM}.md").write_text(render_markdown(report))
    return report


def _jsonable_tree(obj):
    if isinstance(obj, dict):
        return {k: _jsonable_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable_tree(v) for v in obj]
    return _jsonable(obj)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ibev-fit",
        description="Fit the paper-fit parameter sets to the printed matrices and write "
                    "paper_fit_{liion,leadacid}.yaml and paper_fit_residuals.{json,md}.")
    ap.add_argument("--out", required=True, type=Path,
                    help="output directory (the shipped copies: ibev_plant/ibev_plant/data)")
    ap.add_argument("--no-sensitivity", action="store_true",
                    help="skip the 14 refits with each weight x0.5 and x2")
    args = ap.parse_args(argv)
    rep = run(args.out, with_sensitivity=not args.no_sensitivity)
    print(f"ibev-fit: cost {rep['fit']['cost']:.5g}, operating point {rep['op_speed_kmh']:.3f} "
          f"km/h; wrote {args.out}/{NAME_LIION}.yaml, {NAME_LEADACID}.yaml, "
          f"{RESIDUALS_STEM}.json, {RESIDUALS_STEM}.md")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
