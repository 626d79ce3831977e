"""Sections 1-2 of the reproduction report: printed matrices and gains against ours.

Section 1 compares, per speed model, the printed A, B, C_speed and operating point with
(i) the same blocks re-read with the fixes of paper-consistency.md and (ii) our
linearization of the reconstructed parameter set at the paper's operating point. Because
the paper's IMK states are rescaled copies of physical ones, entry-wise agreement with an
SI-unit linearization is not expected; scale-free invariants (eigenvalues, DC gain from
input to the speed output, the product a12*a21) are shown next to the entries.

Section 2 recomputes each printed K_z (a) from the printed matrices with the stated
weights, literally (ARE (33) over every printed state) and with the pure-integrator states
removed (``ibev_controller.lqi.design_lqi``), and (b) from our linearization; and the
printed Kalman gain L_kf and estimator eigenvalues from the printed IMK-1 matrices.

The other ibev cores are imported lazily inside the functions, so this module imports
without them; a missing core turns into a ``not available: <reason>`` entry.
"""

from __future__ import annotations

import copy
import functools
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import scipy.linalg

from ibev_msgs_py import catalogue
from ibev_energy.paper.verdict import (NOT_REPRODUCED, NOT_REPRODUCIBLE, REPRODUCED,
                                       compare_block, compare_value, entry_class,
                                       find_identity_slot, integrator_identity, print_unit)

SPEED_MODELS = catalogue.SPEED_MODELS
#: The paper's operating point ("24 V input", omega_m = 1720, i_m = 148) reads as steady
#: cruise at 60 km/h (paper-consistency.md): that is where we linearize.
OP_SPEED_KMH = 60.0
DEFAULT_VEHICLE = catalogue.DEFAULT_VEHICLE


def vehicle_params_of(name: str, vehicle: str = DEFAULT_VEHICLE):
    """The parameter set model ``name`` runs on in vehicle family ``vehicle``."""
    from ibev_plant.params import named_params
    return named_params(catalogue.vehicle_member(vehicle, name))


def op_speed_kmh(vehicle: str = DEFAULT_VEHICLE) -> float:
    """Where a vehicle family is linearized: the vehicle-plausible car at steady 60 km/h
    cruise; the paper-fit set at its own 24 V equilibrium (the point it was fitted at,
    ``paper_fit_residuals.json``)."""
    if vehicle == catalogue.PAPER_FIT_VEHICLE:
        import json
        from ibev_plant.params import DATA_DIR
        doc = json.loads((DATA_DIR / "paper_fit_residuals.json").read_text())
        return float(doc["op_speed_kmh"])
    return OP_SPEED_KMH


#: Printed entries a vehicle family's parameters were derived from (molina_itb3's tags:
#: R_m from SMK-1 a22, L_m from the 294.1 entries, k_t from SMT-1's torque row, the RC
#: branches from IMK-1's a33/a44 and operating point). Labels as in section 1.
MOLINA_CIRCULAR: Dict[str, Tuple[Tuple[str, str], ...]] = {
    "SMK-1": (("A", "i_m<-i_m"), ("B", "i_m"), ("C_torque", "i_m")),
    "SMK-2": (("B", "i_m"), ("C_torque", "i_m")),
    "IMK-1": (("A", "V_c1<-V_c1"), ("A", "V_c2<-V_c2"), ("C_torque", "i_m"),
              ("x_op", "V_c1"), ("x_op", "V_c2"), ("x_op", "SOC_n")),
    "IMK-2": (("C_torque", "i_m"),),
    "IMK-3": (("C_torque", "i_m"),),
    "IMK-4": (("C_torque", "i_m"),),
}


def circular_entries(name: str, vehicle: str = DEFAULT_VEHICLE) -> Dict[Tuple[str, str], str]:
    """``{(block, entry label): why}``: the printed entries of model ``name`` that vehicle
    family ``vehicle`` was derived from or fitted to (agreement there cannot fail).

    paper_fit: every feature of ``paper_fit_residuals.json`` with a weight > 0 - a diagonal
    entry, both entries of a loop product, B and C_torque of a Markov parameter, the
    operating-point entries. Eigenvalue features constrain functions of all entries, not
    entries, and leave the entries in their class.
    """
    from ibev_msgs_py import paper

    names = paper.printed_model(name)["state_names"]
    out: Dict[Tuple[str, str], str] = {}
    if vehicle == catalogue.PAPER_FIT_VEHICLE:
        import json
        import re
        from ibev_plant.params import DATA_DIR
        doc = json.loads((DATA_DIR / "paper_fit_residuals.json").read_text())
        for f in doc["features"]:
            if f["model"] != name or not f["weight"] > 0:
                continue
            why = f"fitted feature {f['key']!r} (weight {f['weight']:g})"
            if f["kind"] in ("diag", "loop"):
                for i, j in re.findall(r"a(\d)(\d)", f["key"]):
                    out[("A", f"{names[int(i) - 1]}<-{names[int(j) - 1]}")] = why
            elif f["kind"] == "markov":
                out[("B", "i_m")] = why
                out[("C_torque", "i_m")] = why
            elif f["kind"] == "op":
                state = f["key"].split()[1]
                out[("x_op", state)] = why
                if state == "i_m":
                    out[("u_op_v", "u_op_v")] = why
    else:
        for blk, lab in MOLINA_CIRCULAR.get(name, ()):
            out[(blk, lab)] = "molina_itb3 derives a parameter from it (its YAML tags)"
    return out


#: Printed states that are the integral of another state: their A row only carries the
#: paper's rescaling (theta-dot = omega, charge-dot = current).
INTEGRAL_STATES = ("theta_m", "theta_d", "theta_w", "SOC_n", "Q_b")


def is_structural(block: str, label: str) -> bool:
    """C_speed (the output row), and the A rows of :data:`INTEGRAL_STATES`."""
    if block == "C_speed":
        return True
    if block == "A":
        return label.split("<-")[0] in INTEGRAL_STATES
    return False


def classify_entries(name: str, verdicts: Dict[str, dict], xop: Optional[dict],
                     vehicle: str = DEFAULT_VEHICLE) -> Dict[str, Dict[str, int]]:
    """Add ``class`` (:data:`verdict.ENTRY_CLASSES`) to every entry of the printed
    blocks in place; return ``{class: {verdict: count}}``."""
    circ = circular_entries(name, vehicle)
    counts: Dict[str, Dict[str, int]] = {}
    blocks = [(b, v) for b, v in verdicts.items() if b != "B_per_volt"]
    if xop is not None:
        blocks.append(("x_op", xop))
    for blk, v in blocks:
        for e in v["entries"]:
            c = entry_class(e["printed"], structural=is_structural(blk, e["entry"]),
                            circular=(blk, e["entry"]) in circ)
            e["class"] = c
            if c == "circular":
                e["circular_because"] = circ[(blk, e["entry"])]
            counts.setdefault(c, {})
            counts[c][e["verdict"]] = counts[c].get(e["verdict"], 0) + 1
    return counts


def _arr(x) -> Optional[list]:
    if x is None:
        return None
    return np.asarray(x, dtype=float).tolist()


#: Printed state names whose label in ibev differs by more than a unit suffix.
LABEL_ALIASES = {"soc_n": "soc"}


def _label_match(printed_label: str, ours: Sequence[str]) -> Optional[int]:
    """Index of our state whose label is the printed one plus a unit suffix."""
    p = printed_label.lower()
    p = LABEL_ALIASES.get(p, p)
    for i, s in enumerate(ours):
        s_l = s.lower()
        if s_l == p or s_l.startswith(p + "_"):
            return i
    return None


def reorder_to_printed(printed_names: Sequence[str], our_names: Sequence[str]):
    """Permutation taking our states onto the printed order, or (None, reason)."""
    idx = []
    for name in printed_names:
        j = _label_match(name, our_names)
        if j is None:
            return None, (f"our state set {list(our_names)} has no state for the printed "
                          f"{name!r}")
        idx.append(j)
    if len(set(idx)) != len(idx) or len(idx) != len(our_names):
        return None, (f"our states {list(our_names)} do not map one-to-one onto the printed "
                      f"{list(printed_names)}")
    return idx, ""


def invariants(A, B, C) -> dict:
    """Scale-free quantities of a single-input single-output linear model.

    Eigenvalues are unchanged by a state rescaling; the DC gain ``-C A^-1 B`` from input to
    output is too, once the input and output units agree; ``a12*a21`` (motor coupling) is
    invariant under a diagonal rescaling of omega_m and i_m.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(-1)
    C = np.asarray(C, dtype=float).reshape(-1)
    eig = np.linalg.eigvals(A)
    eig = eig[np.lexsort((eig.imag, eig.real))]
    try:
        cond = np.linalg.cond(A)
        dc = float(-C @ np.linalg.solve(A, B)) if np.isfinite(cond) and cond < 1e12 else None
    except np.linalg.LinAlgError:
        dc = None
    return {"eigenvalues": [[float(z.real), float(z.imag)] for z in eig],
            "dc_gain": dc,
            "a12_a21": float(A[0, 1] * A[1, 0]) if A.shape[0] >= 2 else None,
            "max_real_eig": float(np.max(eig.real))}


@functools.lru_cache(maxsize=None)
def our_linearization(name: str, vehicle: str = DEFAULT_VEHICLE,
                      speed_kmh: Optional[float] = None):
    """``(LinearModel, None)`` from ``ibev_plant`` on vehicle family ``vehicle`` (at
    :func:`op_speed_kmh` unless ``speed_kmh``), or ``(None, reason)``."""
    try:
        from ibev_plant.linearize import linearize
    except Exception as exc:  # a core not there yet is reported, never faked
        return None, f"ibev_plant.linearize not importable ({type(exc).__name__}: {exc})"
    try:
        return (linearize(name, vehicle_params_of(name, vehicle),
                          speed_kmh=op_speed_kmh(vehicle) if speed_kmh is None else speed_kmh),
                None)
    except Exception as exc:
        return None, f"linearize({name!r}) failed: {type(exc).__name__}: {exc}"


def matrices_for_model(name: str, vehicle: str = DEFAULT_VEHICLE) -> dict:
    """Section 1 data for one model on one vehicle family (printed, fixed reading, ours,
    verdicts with entry classes, invariants)."""
    from ibev_msgs_py import paper

    pm = paper.printed_model(name, fixed=False)
    pf = paper.printed_model(name, fixed=True)
    names = pm["state_names"]
    lin, why = our_linearization(name, vehicle)
    ours = {"A": None, "B": None, "C": None, "x_op": None, "state_names": None}
    perm = None
    if lin is not None:
        perm, why_perm = reorder_to_printed(names, list(lin.state_names))
        ours["state_names"] = list(lin.state_names)
        if perm is None:
            why = why_perm
        else:
            A = np.asarray(lin.A, dtype=float)[np.ix_(perm, perm)]
            ours.update(A=A, B=np.asarray(lin.B, dtype=float).reshape(-1)[perm],
                        C=np.asarray(lin.C, dtype=float).reshape(-1)[perm],
                        x_op=np.asarray(lin.x_op, dtype=float).reshape(-1)[perm])
    labels = [f"{r}<-{c}" for r in names for c in names]
    blocks = {
        "A": compare_block(ours["A"], pm["A"], labels=labels, unavailable_reason=why or ""),
        "B": compare_block(ours["B"], pm["B"], labels=list(names), unavailable_reason=why or ""),
        "C_speed": compare_block(ours["C"], pm["C_speed"], labels=list(names),
                                 unavailable_reason=why or ""),
    }
    fixed_blocks = {
        "A": compare_block(ours["A"], pf["A"], labels=labels, unavailable_reason=why or ""),
        "B": compare_block(ours["B"], pf["B"], labels=list(names), unavailable_reason=why or ""),
    }
    # The printed SMK input is the motor voltage; ours is the duty with V_m = K_c V_b u_c
    # and an ideal 72 V source: ours per volt is B / (K_c V_nominal).
    if name.startswith("SM") and ours["B"] is not None:
        try:
            prm = vehicle_params_of(name, vehicle)
            per_volt = ours["B"] / (prm.motor.k_c * prm.battery.v_nominal_v)
            blocks["B_per_volt"] = compare_block(per_volt, pm["B"], labels=list(names))
            fixed_blocks["B_per_volt"] = compare_block(per_volt, pf["B"], labels=list(names))
            ours["B_per_volt"] = per_volt
        except Exception:
            pass
    # Torque output row of the twin (SMT/IMT), from our linearization of the twin.
    twin = name.replace("MK-", "MT-")
    lin_t, why_t = our_linearization(twin, vehicle)
    c_t = None
    if lin_t is not None:
        perm_t, why_pt = reorder_to_printed(names, list(lin_t.state_names))
        if perm_t is None:
            why_t = why_pt
        else:
            c_t = np.asarray(lin_t.C, dtype=float).reshape(-1)[perm_t]
    if pm["C_torque"] is not None:
        blocks["C_torque"] = compare_block(c_t, pm["C_torque"], labels=list(names),
                                           unavailable_reason=why_t or "")
    # "For an input signal of 24 volt": our motor voltage at the operating point.
    v_m_op = None
    if lin is not None and pm["u_op_v"] is not None:
        try:
            mot = vehicle_params_of(name, vehicle).motor
            x = np.asarray(lin.x_op, dtype=float)
            names_o = list(lin.state_names)
            om = x[names_o.index("omega_m_radps")]
            im = x[names_o.index("i_m_a")]
            v_m_op = float(mot.k_e_vs_per_rad * om + mot.r_m_ohm * im)
        except Exception:
            v_m_op = None
    u_op_cmp = (compare_value(v_m_op, pm["u_op_v"], unavailable_reason=why or
                              "operating point not available").as_dict()
                if pm["u_op_v"] is not None else None)
    xop = None
    if pm["x_op"] is not None:
        xop = compare_block(ours["x_op"], pm["x_op"], labels=list(names),
                            unavailable_reason=why or "")
    inv = {"printed": invariants(pm["A"], pm["B"], pm["C_speed"]),
           "fixed": invariants(pf["A"], pf["B"], pf["C_speed"]),
           "ours": (invariants(ours["A"], ours["B"], ours["C"]) if ours["A"] is not None
                    else None)}
    if lin is not None and ours["A"] is None:
        inv["ours"] = invariants(lin.A, lin.B, lin.C)
    verdicts = {k: v.as_dict() for k, v in blocks.items()}
    xop_d = xop.as_dict() if xop is not None else None
    classes = classify_entries(name, verdicts, xop_d, vehicle)
    return {
        "vehicle": vehicle,
        "entry_classes": classes,
        "model": name,
        "state_names_printed": list(names),
        "state_names_ours": ours["state_names"],
        "printed": {"A": _arr(pm["A"]), "B": _arr(pm["B"]), "C_speed": _arr(pm["C_speed"]),
                    "C_torque": _arr(pm["C_torque"]),
                    "x_op": pm["x_op"], "u_op_v": pm["u_op_v"], "notes": pm["notes"]},
        "fixed": {"A": _arr(pf["A"]), "B": _arr(pf["B"]), "C_speed": _arr(pf["C_speed"]),
                  "fixes": pf["fixes"]},
        "ours": {"A": _arr(ours["A"]), "B": _arr(ours["B"]), "C_speed": _arr(ours["C"]),
                 "C_torque": _arr(c_t), "B_per_volt": _arr(ours.get("B_per_volt")),
                 "x_op": _arr(ours["x_op"]),
                 "source": (f"linearize({name!r}, named_params("
                            f"{catalogue.vehicle_member(vehicle, name)!r}), "
                            f"speed_kmh={op_speed_kmh(vehicle):g})"),
                 "excluded": list(getattr(lin, "excluded", ()) or ()) if lin is not None else None,
                 "notes": list(getattr(lin, "notes", ()) or ()) if lin is not None else None,
                 "not_available": why},
        "verdicts": verdicts,
        "verdicts_vs_fixed": {k: v.as_dict() for k, v in fixed_blocks.items()},
        "x_op_verdict": xop_d,
        "u_op_v_verdict": u_op_cmp,
        "invariants": inv,
    }


# --------------------------------------------------------------------------- gains
def literal_lqi(A, B, C, q_diag: Sequence[float], r: float) -> Tuple[Optional[np.ndarray], str]:
    """ARE (33) over every printed state, stated weights: ``(K_z, "")`` or ``(None, why)``."""
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    q = np.asarray(q_diag, dtype=float)
    if q.size != n + 1:
        return None, (f"stated Q_z has {q.size} diagonal entries, the augmented printed "
                      f"model has {n + 1} states")
    A_z = np.zeros((n + 1, n + 1))
    A_z[:n, :n] = A
    A_z[n, :n] = -np.asarray(C, dtype=float)
    B_z = np.zeros((n + 1, 1))
    B_z[:n, 0] = np.asarray(B, dtype=float)
    # PBH: a mode with Re >= 0 that B_z cannot reach rules out a stabilizing ARE solution.
    w, vl = scipy.linalg.eig(A_z, left=True, right=False)
    bad = [complex(lam) for k, lam in enumerate(w) if lam.real > -1e-9
           and np.linalg.norm(vl[:, k].conj() @ B_z) <= 1e-9 * np.linalg.norm(B_z)]
    if bad:
        return None, ("ARE (33) with the stated Q_z over all printed states has no "
                      "stabilizing solution: uncontrollable mode(s) at s = "
                      + ", ".join(f"{z.real:.3g}" for z in bad)
                      + " (pure-integrator states in the augmented system)")
    try:
        P = scipy.linalg.solve_continuous_are(A_z, B_z, np.diag(q), np.array([[r]]))
    except (np.linalg.LinAlgError, ValueError) as exc:
        return None, f"ARE (33) solver failed: {exc}"
    K = (B_z.T @ P / r).reshape(-1)
    poles = np.linalg.eigvals(A_z - B_z @ K[None, :])
    if np.max(poles.real) >= 0:
        return None, "ARE (33) solution does not stabilize the augmented system"
    return K, ""


def _full_gain(design) -> np.ndarray:
    """The continuous design's gain over all physical states plus the integrator.

    The printed K_z are continuous ARE (33) solutions, so they are compared with the
    continuous gains (``K_x_continuous``), not with the sampled law the runs use.
    """
    k_x = getattr(design, "K_x_continuous", None)
    k_i = getattr(design, "K_i_continuous", None)
    if k_x is None or k_i is None:
        k_x, k_i = design.K_x, design.K_i
    return np.concatenate([np.asarray(k_x, dtype=float), [float(k_i)]])


def _design(lin_like, q, r, name):
    try:
        from ibev_controller.lqi import design_lqi
    except Exception as exc:
        return None, f"ibev_controller.lqi not importable ({type(exc).__name__}: {exc})"
    try:
        return design_lqi(lin_like, q_diag=q, r=r, model=name), ""
    except Exception as exc:
        return None, f"design_lqi failed: {type(exc).__name__}: {exc}"


def gains_for_model(name: str, vehicle: str = DEFAULT_VEHICLE) -> dict:
    """Section 2 data for one model: printed K_z against every recomputation, with verdict
    (the 'ours' recomputation on vehicle family ``vehicle``)."""
    from ibev_msgs_py import paper

    g = paper.printed_gains(name, fixed=False)
    gfix = paper.printed_gains(name, fixed=True)
    k_p = np.asarray(g["K"], dtype=float)
    q = list(g["Q_diag"])
    r = float(g["R"])
    ident = integrator_identity(k_p[-1], q[-1], r)
    slot = find_identity_slot(k_p, ident["expected"])
    cands: Dict[str, dict] = {}
    for fixed in (False, True):
        pm = paper.printed_model(name, fixed=fixed)
        tag = "printed_fixed" if fixed else "printed"
        if fixed and not pm["fixes"]:
            continue
        k_lit, why = literal_lqi(pm["A"], pm["B"], pm["C_speed"], q, r)
        cands[f"{tag}_literal"] = {"K": _arr(k_lit), "why": why, "excluded": [],
                                   "matrices": tag}
        try:
            from ibev_controller.design_model import from_printed
            dm = from_printed(name, fixed=fixed)
            des, why2 = _design(dm, q, r, name)
        except Exception as exc:
            des, why2 = None, f"from_printed failed: {type(exc).__name__}: {exc}"
        cands[f"{tag}_excluded"] = {
            "K": _arr(_full_gain(des)) if des is not None else None, "why": why2,
            "excluded": [s for s, _ in des.excluded] if des is not None else None,
            "matrices": tag}
    lin, why_lin = our_linearization(name, vehicle)
    if lin is not None:
        des, why_d = _design(lin, None, None, name)
        cands["ours"] = {"K": _arr(_full_gain(des)) if des is not None else None,
                         "why": why_d, "matrices": "ours",
                         "excluded": [s for s, _ in des.excluded] if des is not None else None,
                         "state_names": list(des.state_names) if des is not None else None,
                         "q_diag": _arr(des.q_diag) if des is not None else None,
                         "r": des.r if des is not None else None}
    else:
        cands["ours"] = {"K": None, "why": why_lin, "matrices": "ours", "excluded": None}
    comparisons = {}
    for key, c in cands.items():
        comparisons[key] = compare_block(c["K"], k_p, unavailable_reason=c["why"]).as_dict()
    fixed_cmp = None
    if gfix["fixes"]:
        best = cands.get("printed_fixed_literal") or cands.get("printed_literal")
        fixed_cmp = compare_block(best["K"], np.asarray(gfix["K"]),
                                  unavailable_reason=best["why"]).as_dict()
    verdict, reason = gain_verdict(ident, slot, cands, comparisons, fixed_cmp, g, gfix)
    readings = {}
    if slot is not None and slot != len(k_p) - 1:
        readings["identity_slot"] = slot_reading(name, k_p, slot, q, r, cands)
    return {"model": name, "readings": readings, "printed": {"K": list(g["K"]), "R": r, "Q_diag": q,
                                       "note": g["note"]},
            "printed_fixed": {"K": list(gfix["K"]), "fixes": gfix["fixes"]},
            "identity": ident, "identity_slot": slot, "candidates": cands,
            "comparisons": comparisons, "comparison_fixed_reading": fixed_cmp,
            "verdict": verdict, "reason": reason}


def gain_verdict(ident: dict, slot: Optional[int], cands: dict, comparisons: dict,
                 fixed_cmp: Optional[dict], g: dict, gfix: dict) -> Tuple[str, str]:
    """One verdict for a printed gain vector, with the reason.

    Order of the rules: (1) a recomputation from the printed matrices reproduces every
    printed entry -> reproduced; (2) the integrator identity fails -> not reproducible as
    stated; (3) only the fixed reading reproduces -> not reproduced as printed (with the
    fix named); (4) the literal ARE has no stabilizing solution -> not reproducible as
    stated; (5) otherwise not reproduced.
    """
    for key in ("printed_literal", "printed_fixed_literal", "printed_excluded",
                "printed_fixed_excluded"):
        c = comparisons.get(key)
        if c is not None and c["verdict"] == REPRODUCED:
            return REPRODUCED, f"every printed entry recomputed within print precision ({key})"
    n = len(g["K"])
    if not ident["holds"]:
        extra = ""
        if slot is not None and slot != n - 1:
            extra = (f"; the value sqrt(q_i/r) = {ident['expected']:.3g} appears in slot "
                     f"{slot + 1} of {n} instead of the integrator slot")
        return NOT_REPRODUCIBLE, ident["reason"] + extra
    if fixed_cmp is not None and fixed_cmp["verdict"] == REPRODUCED:
        return NOT_REPRODUCED, ("as printed not reproduced; with the reading fixes "
                                + "; ".join(gfix["fixes"]) + " every entry is reproduced")
    lit = cands.get("printed_literal", {})
    if lit.get("K") is None and lit.get("why"):
        best = comparisons.get("printed_excluded", {})
        return NOT_REPRODUCIBLE, (lit["why"] + "; with those states removed: "
                                  + best.get("reason", "not available"))
    best = comparisons.get("printed_literal", {})
    return NOT_REPRODUCED, best.get("reason", "no recomputation available")


def slot_reading(name: str, k_p: np.ndarray, slot: int, q: Sequence[float], r: float,
                 cands: dict) -> dict:
    """The printed gain read with the entry that satisfies the integrator identity moved to
    the integrator slot (IMK-1: 3.16 printed in slot 5, the SOC slot), verdicted like the
    printed gain: entries against the recomputations from the printed matrices, the
    identity, and the loop on the printed matrices (stable? the printed LQI pole -1.35?
    the printed 4 s settling of the motor speed, linear step response, 2 %)."""
    from ibev_msgs_py import paper

    k = np.array(k_p, dtype=float)
    n = k.size
    k[[slot, n - 1]] = k[[n - 1, slot]]
    # the integrator gain of every printed vector is negative (u = -K z, z-dot = r - y)
    k[n - 1] = -abs(k[n - 1])
    ident = integrator_identity(k[-1], q[-1], r)
    comps = {key: compare_block(c["K"], k, unavailable_reason=c["why"]).as_dict()
             for key, c in cands.items() if key != "ours"}
    pm = paper.printed_model(name)
    A = np.asarray(pm["A"], dtype=float)
    B = np.asarray(pm["B"], dtype=float)
    C = np.asarray(pm["C_speed"], dtype=float)
    m = A.shape[0]
    A_z = np.zeros((m + 1, m + 1))
    A_z[:m, :m], A_z[m, :m] = A, -C
    B_z = np.concatenate([B, [0.0]])
    A_cl = A_z - np.outer(B_z, k)
    poles = np.linalg.eigvals(A_cl)
    stable = bool(np.max(poles.real) < 0)
    # linear step response of y = C x to a unit reference (integrator input)
    settle = None
    if stable:
        from scipy.signal import StateSpace, step
        e_r = np.zeros(m + 1)
        e_r[m] = 1.0
        t = np.linspace(0.0, 30.0, 30001)
        _t, y = step(StateSpace(A_cl, e_r[:, None], np.concatenate([C, [0.0]])[None, :],
                                np.zeros((1, 1))), T=t)
        from ibev_energy.paper.runs import settling_time
        settle = settling_time(t, y, y[-1])
    printed_pole = -1.35
    near = complex(poles[np.argmin(np.abs(poles - printed_pole))])
    from ibev_energy.paper.verdict import transient_verdict
    pole_cmp = compare_value(near.real if abs(near.imag) < 1e-9 else None, printed_pole,
                             unavailable_reason="nearest loop pole is complex")
    st_cmp = transient_verdict(settle, paper.FACTS["settling_time_s"].get(name, 4.0),
                               horizon_s=30.0, ran=stable)
    best = min(comps.values(), key=lambda c: -c["n_reproduced"])
    entries_ok = any(c["verdict"] == REPRODUCED for c in comps.values())
    if entries_ok and ident["holds"]:
        verdict, reason = REPRODUCED, "a recomputation reproduces every entry of this reading"
    else:
        verdict = NOT_REPRODUCED
        reason = (f"identity {'holds' if ident['holds'] else 'fails'}; best recomputation "
                  f"from the printed matrices: {best['reason']}")
    return {"K": k.tolist(), "description": f"printed entry {slot + 1} ({k_p[slot]:g}) "
            f"moved to the integrator slot {n} (sign as every printed integrator gain)",
            "identity": ident, "comparisons": comps, "verdict": verdict, "reason": reason,
            "loop_poles": [[z.real, z.imag] for z in poles], "stable": stable,
            "pole_vs_printed_-1.35": pole_cmp.as_dict(),
            "settling_time_linear_s": settle, "settling_verdict": st_cmp.as_dict()}


def kalman_section(vehicle: str = DEFAULT_VEHICLE) -> dict:
    """Printed IMK-1 L_kf and estimator eigenvalues against the recomputation (the part
    from the printed matrices once per process; ours on ``vehicle``)."""
    out = copy.deepcopy(_kalman_printed())
    # Our estimator's gain on our linearization.
    lin, why = our_linearization("IMK-1", vehicle)
    try:
        if lin is None:
            raise RuntimeError(why)
        from ibev_estimator import make_estimator
        kf = out["printed"]
        est_o = make_estimator("kalman", lin, 0.01, r_ww=kf["R_ww"], r_vv=kf["R_vv"])
        out["ours"] = {"L": np.asarray(est_o.gain, dtype=float).reshape(-1).tolist(),
                       "state_names": list(lin.state_names),
                       "note": "discrete or continuous as ibev_estimator defines it; on our "
                               "SI-unit linearization, not comparable entry by entry"}
    except Exception as exc:
        out["ours"] = {"L": None, "not_available": f"{type(exc).__name__}: {exc}"}
    return out


@functools.lru_cache(maxsize=None)
def _kalman_printed() -> dict:
    from ibev_msgs_py import paper

    kf = paper.KALMAN_IMK1
    pm = paper.printed_model("IMK-1")
    A = np.asarray(pm["A"], dtype=float)
    B = np.asarray(pm["B"], dtype=float)
    C = np.asarray(pm["C_speed"], dtype=float)
    L_p = np.asarray(kf["L_kf"], dtype=float)

    def kalman(r_ww, r_vv):
        # Dual ARE (38) with B_w = B (process noise on the input, see paper.KALMAN_IMK1).
        P = scipy.linalg.solve_continuous_are(A.T, C[:, None], r_ww * np.outer(B, B),
                                              np.array([[r_vv]]))
        return (P @ C / r_vv).reshape(-1)

    out = {"printed": {"L_kf": L_p.tolist(), "R_vv": kf["R_vv"], "R_ww": kf["R_ww"],
                       "Q_e": kf["Q_e"],
                       "eigenvalues": [[z.real, z.imag] for z in map(complex, kf["eigenvalues"])]},
           "reading": "stationary Kalman filter (37)-(38) on the printed IMK-1 A, C_b = "
                      "C_speed, B_w = B (the paper does not state B_w)"}
    try:
        L_lit = kalman(kf["R_ww"], kf["R_vv"])
        out["literal"] = {"L": L_lit.tolist(),
                          "cmp": compare_block(L_lit, L_p).as_dict()}
    except Exception as exc:
        out["literal"] = {"L": None, "cmp": compare_block(
            None, L_p, unavailable_reason=str(exc)).as_dict()}
    ratio = kf.get("reproduced_with", {}).get("noise_ratio")
    if ratio:
        L_r = kalman(ratio * kf["R_vv"], kf["R_vv"])
        out["ratio_reading"] = {"noise_ratio": ratio, "L": L_r.tolist(),
                                "cmp": compare_block(L_r, L_p).as_dict()}
    # Diagnostic, not a design: is there one noise ratio R_ww/R_vv for which the whole
    # printed L_kf is reproduced? L_kf[0] pins the ratio to an interval (its print
    # precision); scan that interval and test all five entries.
    try:
        from scipy.optimize import brentq

        def ratio_for(target):
            f = lambda lr: kalman(np.exp(lr) * kf["R_vv"], kf["R_vv"])[0] - target
            return float(np.exp(brentq(f, np.log(1e-3), np.log(1e3), xtol=1e-13)))

        tol0 = 0.5 * print_unit(L_p[0])
        lo, hi = sorted((ratio_for(L_p[0] - tol0), ratio_for(L_p[0] + tol0)))
        best = None
        for ratio_k in np.linspace(lo, hi, 201):
            L_k = kalman(ratio_k * kf["R_vv"], kf["R_vv"])
            c = compare_block(L_k, L_p)
            score = (c.n_reproduced, -float(np.max(np.abs(L_k - L_p))))
            if best is None or score > best[0]:
                best = (score, ratio_k, L_k, c)
        _s, ratio_fit, L_f, cmp_f = best
        out["fitted_ratio"] = {"noise_ratio": float(ratio_fit), "interval": [lo, hi],
                               "L": L_f.tolist(), "cmp": cmp_f.as_dict(),
                               "note": "R_ww/R_vv scanned over the interval in which L_kf[0] "
                                       "rounds to the printed 27.25; best ratio shown"}
    except Exception as exc:
        out["fitted_ratio"] = {"not_available": f"{type(exc).__name__}: {exc}"}
    lit_ok = out["literal"]["cmp"]["verdict"] == REPRODUCED
    if lit_ok:
        out["verdict"], out["reason"] = REPRODUCED, "literal R_ww = R_vv = 0.2 reproduces L_kf"
    else:
        rr = out.get("ratio_reading")
        fr = out.get("fitted_ratio", {})
        extra = ""
        if rr and rr["cmp"]["verdict"] == REPRODUCED:
            extra = (f"; the printed L_kf is reproduced to every printed digit with "
                     f"R_ww/R_vv = {ratio} instead of the stated 1 (0.2/0.2)")
        elif fr.get("cmp"):
            if fr["cmp"]["verdict"] == REPRODUCED:
                extra = (f"; one noise ratio R_ww/R_vv = {fr['noise_ratio']:.4f} (instead of the "
                         f"stated 1) reproduces all five entries within print precision, so the "
                         f"printed gain comes from a different noise ratio than stated")
            else:
                extra = (f"; no single noise ratio reproduces all five printed digits: the best, "
                         f"R_ww/R_vv = {fr['noise_ratio']:.4f}, gives "
                         + ", ".join(f"{v:.4g}" for v in fr["L"])
                         + f" ({fr['cmp']['reason']}), i.e. the print agrees with a noise ratio "
                         f"near {fr['noise_ratio']:.3f}, not the stated 1, to within about one "
                         f"unit of the last digit")
        out["verdict"] = NOT_REPRODUCED
        out["reason"] = ("with the stated R_ww = R_vv = 0.2: " + out["literal"]["cmp"]["reason"]
                         + extra)
    # Printed eigenvalues: the union of the estimator poles eig(A - L C) and the LQI loop
    # poles eig(A_z - B_z K_z) with the printed L_kf and K_z (the paper does not say).
    k_p = np.asarray(paper.printed_gains("IMK-1")["K"], dtype=float)
    n = A.shape[0]
    A_z = np.zeros((n + 1, n + 1))
    A_z[:n, :n] = A
    A_z[n, :n] = -C
    B_z = np.zeros(n + 1)
    B_z[:n] = B
    est = np.linalg.eigvals(A - np.outer(L_p, C))
    ctl = np.linalg.eigvals(A_z - np.outer(B_z, k_p))
    pool = [("estimator eig(A - L_kf C)", z) for z in est] + \
           [("LQI loop eig(A_z - B_z K_z)", z) for z in ctl]
    # One-to-one assignment (minimum total distance) of the printed values to our poles.
    from scipy.optimize import linear_sum_assignment

    printed_eigs = [complex(z) for z in kf["eigenvalues"]]
    cost = np.array([[abs(z - zp) for _src, z in pool] for zp in printed_eigs])
    rows_i, cols_j = linear_sum_assignment(cost)
    match = dict(zip(rows_i.tolist(), cols_j.tolist()))
    eig_rows = []
    for i, zp in enumerate(printed_eigs):
        tol = 0.5 * max(print_unit(zp.real) if zp.real else 0.0,
                        print_unit(zp.imag) if zp.imag else 0.0)
        j = match.get(i)
        src, z = pool[j] if j is not None else ("", complex("nan"))
        d = abs(z - zp)
        ok = bool(d <= tol * np.sqrt(2.0) * (1 + 1e-12))
        eig_rows.append({"printed": [zp.real, zp.imag], "nearest": [z.real, z.imag],
                         "source": src, "distance": float(d), "tolerance": tol,
                         "verdict": REPRODUCED if ok else NOT_REPRODUCED})
    out["eigenvalues"] = {"rows": eig_rows,
                          "estimator": [[z.real, z.imag] for z in est],
                          "lqi_loop": [[z.real, z.imag] for z in ctl],
                          "rule": "the eleven printed eigenvalues are assigned one-to-one "
                                  "(least total distance) to the five estimator poles "
                                  "(printed A, L_kf, C_speed) and the six LQI-loop poles "
                                  "(printed A, B, C_speed, K_z); reproduced when within half "
                                  "a unit of the last printed digit (in each of the real and "
                                  "imaginary parts)"}
    return out
