"""``ibev-reproduce``: the generated paper-reproduction report.

``ibev-reproduce --out DIR [--profiles flat,nedc,wltp] [--jobs 2] [--quiet]`` writes

* ``DIR/report.md`` - the report, sections 1-7 (matrices, gains, Table 2, the paper's
  claims, Table 3, figures, the physical minimum),
* ``DIR/reproduction.json`` - the same numbers, keyed by section, model, profile, index,
* ``DIR/figures/*.png`` - Fig. 7-, 8- and 9-like figures from our runs.

Nothing in it is written by hand: every paper value comes from ``ibev_msgs_py.paper`` and
is labelled "paper"; every other number is computed in this run and labelled "ours".
Where we cannot reproduce a printed number the report shows what we get and why
(:mod:`ibev_energy.repro_verdict` holds the rules). A core that is missing or a run that
fails makes its cells "not available: <reason>"; nothing is filled in.

The builders take plain data (dicts of run results) so that they can be tested without
running anything; :func:`build_report` composes them.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from ibev_msgs_py import catalogue
from ibev_msgs_py.jsonio import json_safe

from ibev_energy import repro_verdict as rv
from ibev_energy.repro_runs import (PROFILES, SPEED_MODELS, TABLE3_CASES, JobResult, plan,
                                    run_all)

INDICES = ("J1", "J2", "J3", "J4")
#: Table 2/3 are printed as d.ddd x 10^3: one print unit is 1 (the paper's "Wh").
TABLE_PRINT_UNIT = 1.0
SHORT = {rv.REPRODUCED: "reproduced", rv.NOT_REPRODUCED: "not reproduced",
         rv.NOT_REPRODUCIBLE: "not reproducible as stated", rv.NOT_AVAILABLE: "n/a"}


# --------------------------------------------------------------------------- formatting
def fmt(x: Any, sig: int = 4) -> str:
    """Number for the markdown tables (``n/a`` for None/NaN)."""
    if x is None:
        return "n/a"
    if isinstance(x, (list, tuple)) and len(x) == 2:  # complex as [re, im]
        re_, im_ = x
        if abs(im_) < 1e-12:
            return fmt(re_, sig)
        return f"{fmt(re_, sig)}{'+' if im_ >= 0 else '-'}{fmt(abs(im_), sig)}i"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(v):
        return "n/a"
    if v == 0.0:
        return "0"
    return f"{v:.{sig}g}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> List[str]:
    """GitHub markdown table lines."""
    out = ["| " + " | ".join(str(h) for h in header) + " |",
           "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(c).replace("|", "/") for c in r) + " |")
    return out


def _section(key: str, title: str, md: List[str], data: Any) -> dict:
    return {"key": key, "title": title, "md": md, "data": data}


def _unavailable(key: str, title: str, reason: str) -> dict:
    return _section(key, title, [f"not available: {reason}"],
                    {"not_available": reason})


# --------------------------------------------------------------------------- section 1
def section_matrices(models: Sequence[str] = SPEED_MODELS) -> dict:
    """Section 1: printed matrices, their fixed reading, and our linearization."""
    from ibev_energy import repro_linear as rl

    title = "1. Linearized matrices"
    md = [
        "Per speed model: the printed A, B, C_speed (paper), the same re-read with the fixes "
        "of paper-consistency.md (paper, fixed) and our linearization of the reconstructed "
        f"parameter set at the paper's operating point read as steady cruise at "
        f"{rl.OP_SPEED_KMH:g} km/h (ours), states mapped onto the printed order by label.",
        "Verdict per printed entry: reproduced when |ours - paper| <= half a unit of its last "
        "printed digit; a printed 0 uses the finest digit printed in the same block. Our "
        "model is in SI units while the paper's IMK states are rescaled (C_speed = 1.52, "
        "torque row 294.1), so entry-wise agreement is not expected there; the scale-free "
        "invariants (eigenvalues, DC gain, a12*a21) are listed for that reason. Units of "
        "ours: omega in rad/s, currents in A, voltages in V, SOC as a fraction (the paper "
        "prints SOC in %), angles in rad; the paper states no units. C_torque is the output "
        "row of the torque twin (SMT/IMT), which shares A and B.",
        "",
    ]
    data = {}
    for m in models:
        try:
            d = rl.matrices_for_model(m)
        except Exception as exc:
            data[m] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md += [f"### {m}", "", f"not available: {type(exc).__name__}: {exc}", ""]
            continue
        data[m] = d
        md += [f"### {m}", ""]
        md.append(f"- states (paper): {', '.join(d['state_names_printed'])}; "
                  f"ours: {', '.join(d['state_names_ours'] or ['n/a'])}")
        md.append(f"- ours from: `{d['ours']['source']}`"
                  + (f" - not available: {d['ours']['not_available']}"
                     if d["ours"]["not_available"] else ""))
        if d["ours"].get("excluded"):
            md.append(f"- ours flags pure integrators: {', '.join(d['ours']['excluded'])}")
        for f in d["fixed"]["fixes"]:
            md.append(f"- fix applied in 'paper, fixed': {f}")
        for note in d["printed"]["notes"]:
            md.append(f"- assembly (paper): {note}")
        for blk in ("A", "B", "B_per_volt", "C_speed", "C_torque"):
            if blk not in d["verdicts"]:
                continue
            v = d["verdicts"][blk]
            label = blk + (" (torque twin " + m.replace("MK-", "MT-") + ")"
                           if blk == "C_torque" else "")
            if blk == "B_per_volt":
                label = "B per volt of V_m (ours / (K_c V_nominal), the paper's SMK input)"
            md.append(f"- **{label}**: {SHORT[v['verdict']]} - {v['reason']}")
            if blk == "B_per_volt":
                vf = d["verdicts_vs_fixed"]["B_per_volt"]
                md.append(f"- **B per volt against the fixed reading**: {SHORT[vf['verdict']]}"
                          f" - {vf['reason']}")
        if d.get("u_op_v_verdict"):
            v = d["u_op_v_verdict"]
            md.append(f"- **'input signal of 24 volt'** (paper {fmt(v['printed'])} V) against our "
                      f"motor voltage k_e omega_m + R_m i_m at the operating point "
                      f"{fmt(v['ours'])} V: {SHORT[v['verdict']]} - {v['reason']}")
        if d["x_op_verdict"] is not None:
            v = d["x_op_verdict"]
            md.append(f"- **operating point** (paper {d['printed']['x_op']}): "
                      f"{SHORT[v['verdict']]} - {v['reason']}")
        md.append("")
        rows = []
        fixed_entries = {("A", e["entry"]): e for e in d["verdicts_vs_fixed"]["A"]["entries"]}
        fixed_entries.update({("B", e["entry"]): e for e in d["verdicts_vs_fixed"]["B"]["entries"]})
        if "B_per_volt" in d["verdicts_vs_fixed"]:
            fixed_entries.update({("B_per_volt", e["entry"]): e
                                  for e in d["verdicts_vs_fixed"]["B_per_volt"]["entries"]})
        zero_counts = {}
        for blk in ("A", "B", "B_per_volt", "C_speed", "C_torque"):
            if blk not in d["verdicts"]:
                continue
            for e in d["verdicts"][blk]["entries"]:
                fe = fixed_entries.get((blk, e["entry"]))
                pf = fe["printed"] if fe is not None else e["printed"]
                if e["printed"] == 0.0 and pf == 0.0 and e["verdict"] != rv.NOT_REPRODUCED:
                    zc = zero_counts.setdefault(blk, [0, 0])
                    zc[0] += 1
                    zc[1] += e["verdict"] == rv.REPRODUCED
                    continue
                rows.append([blk, e["entry"], fmt(e["printed"]),
                             fmt(pf) + (" (fixed)" if pf != e["printed"] else ""),
                             fmt(e["ours"]), SHORT[e["verdict"]]])
        md += md_table(["block", "entry (row<-col)", "paper", "paper, fixed", "ours", "verdict"],
                       rows)
        md.append("")
        for blk, (n0, nrep) in zero_counts.items():
            md.append(f"- {blk}: {n0} further printed zeros; ours within tolerance at {nrep} of "
                      f"them" + ("" if nrep == n0 else " (the others not available)"))
        if d["x_op_verdict"] is not None:
            md += [""] + md_table(["operating point", "paper", "ours", "verdict"],
                                  [[e["entry"], fmt(e["printed"]), fmt(e["ours"]),
                                    SHORT[e["verdict"]]] for e in d["x_op_verdict"]["entries"]])
        inv = d["invariants"]
        md += ["", "Invariants (not printed; derived from each matrix set):", ""]
        ours_inv = inv["ours"] or {}
        md += md_table(
            ["quantity", "paper", "paper, fixed", "ours"],
            [["eigenvalues of A", ", ".join(fmt(z, 3) for z in inv["printed"]["eigenvalues"]),
              ", ".join(fmt(z, 3) for z in inv["fixed"]["eigenvalues"]),
              ", ".join(fmt(z, 3) for z in ours_inv.get("eigenvalues", [])) or "n/a"],
             ["DC gain input -> speed output", fmt(inv["printed"]["dc_gain"]),
              fmt(inv["fixed"]["dc_gain"]), fmt(ours_inv.get("dc_gain"))],
             ["a12*a21", fmt(inv["printed"]["a12_a21"]), fmt(inv["fixed"]["a12_a21"]),
              fmt(ours_inv.get("a12_a21"))]])
        md.append("")
    return _section("matrices", title, md, data)


# --------------------------------------------------------------------------- section 2
CAND_LABEL = {
    "printed_literal": "(a) paper matrices, ARE over all printed states",
    "printed_excluded": "(a) paper matrices, pure integrators removed",
    "printed_fixed_literal": "(a) paper matrices with fixes, ARE over all states",
    "printed_fixed_excluded": "(a) paper matrices with fixes, pure integrators removed",
    "ours": "(b) our linearization (design_lqi, paper weights)",
}


def section_gains(models: Sequence[str] = SPEED_MODELS) -> dict:
    """Section 2: printed K_z against the recomputations, and the Kalman gain."""
    from ibev_energy import repro_linear as rl

    title = "2. Gains"
    md = [
        "Each printed K_z (paper) against the gain recomputed (a) from the printed matrices "
        "with the stated weights - literally over every printed state, and with the "
        "pure-integrator states removed as `ibev_controller.lqi.design_lqi` does - and (b) "
        "from our linearization with the paper's weights. Verdict rules: reproduced when a "
        "recomputation from the printed matrices matches every printed entry within half a "
        "unit of its last digit; not reproducible as stated when a structural identity "
        "rules the printed value out (|K_i| = sqrt(q_i/r) for a single-input LQI with "
        "diagonal Q; no stabilizing ARE solution); otherwise not reproduced.",
        "",
    ]
    data: Dict[str, Any] = {"models": {}}
    for m in models:
        try:
            g = rl.gains_for_model(m)
        except Exception as exc:
            data["models"][m] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md += [f"### {m}", "", f"not available: {type(exc).__name__}: {exc}", ""]
            continue
        data["models"][m] = g
        md += [f"### {m}: {SHORT[g['verdict']]}", "",
               f"- verdict: **{g['verdict']}** - {g['reason']}",
               f"- weights (paper): R_z = {fmt(g['printed']['R'])}, diag(Q_z) = "
               f"{[fmt(q) for q in g['printed']['Q_diag']]}",
               f"- integrator identity: {g['identity']['reason']}",
               f"- paper's note: {g['printed']['note']}"]
        for f in g["printed_fixed"]["fixes"]:
            md.append(f"- reading fix of the printed gain: {f}")
        md.append("")
        keys = [k for k in CAND_LABEL if k in g["candidates"]]
        n = len(g["printed"]["K"])
        rows = []
        for i in range(n):
            row = [str(i + 1), fmt(g["printed"]["K"][i])]
            if g["printed_fixed"]["fixes"]:
                row.append(fmt(g["printed_fixed"]["K"][i]))
            for k in keys:
                K = g["candidates"][k]["K"]
                e = g["comparisons"][k]["entries"][i]
                row.append("n/a" if K is None or i >= len(K) else
                           f"{fmt(K[i])} ({SHORT[e['verdict']]})")
            rows.append(row)
        hdr = ["entry", "paper"] + (["paper, fixed"] if g["printed_fixed"]["fixes"] else []) \
            + [CAND_LABEL[k] for k in keys]
        md += md_table(hdr, rows)
        md.append("")
        for k in keys:
            c = g["candidates"][k]
            cmp_ = g["comparisons"][k]
            line = f"- {CAND_LABEL[k]}: {SHORT[cmp_['verdict']]} - {cmp_['reason']}"
            if c.get("excluded"):
                line += f"; states removed: {', '.join(c['excluded'])}"
            if k == "ours" and c.get("K") is not None and c.get("state_names"):
                line += ("; ours over " + ", ".join(c["state_names"]) + " + integrator = "
                         + ", ".join(fmt(v) for v in c["K"]))
            md.append(line)
        md.append("")
    # Kalman
    try:
        kf = rl.kalman_section()
        data["kalman"] = kf
        md += [f"### Kalman gain L_kf (IMK-1): {SHORT[kf['verdict']]}", "",
               f"- verdict: **{kf['verdict']}** - {kf['reason']}",
               f"- reading: {kf['reading']}",
               f"- Q_e = {fmt(kf['printed']['Q_e'])} (paper, 'the matrix weight Q_e = 0.02 "
               f"obtained by the Kalman gain'): not reproducible as stated - (34)-(38) define "
               f"no Q_e, so there is nothing to recompute it from", ""]
        rows = []
        for i, lp in enumerate(kf["printed"]["L_kf"]):
            lit = kf["literal"]["L"]
            rr = kf.get("ratio_reading")
            rows.append([str(i + 1), fmt(lp),
                         f"{fmt(lit[i]) if lit else 'n/a'} "
                         f"({SHORT[kf['literal']['cmp']['entries'][i]['verdict']]})",
                         (f"{fmt(rr['L'][i])} ({SHORT[rr['cmp']['entries'][i]['verdict']]})"
                          if rr else "n/a")])
        md += md_table(["entry", "paper", "ours, R_ww = R_vv = 0.2 (stated)",
                        "ours, R_ww/R_vv = "
                        f"{kf.get('ratio_reading', {}).get('noise_ratio', 'n/a')}"],
                       rows)
        ours = kf.get("ours", {})
        md.append("")
        if ours.get("L") is not None:
            md.append("- our estimator (`make_estimator('kalman', our IMK-1 linearization)`) "
                      "gain over " + ", ".join(ours["state_names"]) + ": "
                      + ", ".join(fmt(v) for v in ours["L"]) + f" ({ours['note']})")
        else:
            md.append(f"- our estimator's gain: not available: {ours.get('not_available')}")
        md += ["", f"Printed estimator eigenvalues: {kf['eigenvalues']['rule']}.", ""]
        md += md_table(["paper", "nearest (ours)", "from", "verdict"],
                       [[fmt(r["printed"]), fmt(r["nearest"]), r["source"], SHORT[r["verdict"]]]
                        for r in kf["eigenvalues"]["rows"]])
        md.append("")
    except Exception as exc:
        data["kalman"] = {"not_available": f"{type(exc).__name__}: {exc}"}
        md += ["### Kalman gain L_kf", "", f"not available: {type(exc).__name__}: {exc}", ""]
    return _section("gains", title, md, data)


# --------------------------------------------------------------------------- section 3
def _ours_value(rep: Dict[str, Any], key: str) -> Optional[float]:
    v = rep.get(key) if rep else None
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def section_table2(results: Dict[str, JobResult], profiles: Sequence[str]) -> dict:
    """Section 3: Table 2, paper against ours, with E4 in Wh and Wh/km."""
    from ibev_msgs_py import paper

    title = "3. Table 2: energy consumption"
    md = [
        "Each design model's LQI (paper weights, full state, no noise) on its nonlinear "
        "plant (column 'plant'): the paper's J1-J4 (printed as 'Wh'), ours (the paper forms "
        "(39)-(42) integrated over the run in the design model's state variables) and "
        "ours/paper. The J indices are not energies in Wh (they mix units), so the physical "
        "E4 = int V_b i_b dt is listed next to them. Verdict per printed value: reproduced "
        f"when |ours - paper| <= {TABLE_PRINT_UNIT / 2:g} (half a unit of the printed "
        "d.ddd x 10^3).",
        "",
    ]
    data: Dict[str, Any] = {}
    for prof in profiles:
        data[prof] = {}
        rows = []
        for m in SPEED_MODELS:
            res = results.get(f"t2/{prof}/{m}")
            pv = paper.TABLE2[(prof, m)]
            rep = res.report if (res is not None and res.ok) else {}
            why = (res.error if res is not None else "run not planned") if not rep else ""
            cell = {"plant": rep.get("plant"), "cycle": rep.get("cycle"),
                    "not_available": why or None}
            row = [m, rep.get("plant", "n/a")]
            for j in INDICES:
                ours = _ours_value(rep, j)
                reason = why or ("J4 has no paper form for a design model without battery "
                                 "states" if j == "J4" and m.startswith("SM") else
                                 "our value is not finite")
                c = rv.compare_value(ours, pv[j], unit=TABLE_PRINT_UNIT, unavailable_reason=reason)
                cell[j] = c.as_dict()
                row.append(f"{fmt(pv[j])} / {fmt(ours)} / {fmt(c.ratio, 3)} "
                           f"({SHORT[c.verdict]})")
            for k in ("E4_Wh", "Wh_per_km", "E4_traction_Wh", "E4_regen_Wh", "speed_rmse_kmh",
                      "distance_km", "soc_change", "saturated_s"):
                cell[k] = _ours_value(rep, k)
            row += [fmt(cell["E4_Wh"]), fmt(cell["Wh_per_km"]), fmt(cell["speed_rmse_kmh"], 3),
                    f"not available: {why}" if why else ""]
            data[prof][m] = cell
            rows.append(row)
        cyc = next((c["cycle"] for c in data[prof].values() if c.get("cycle")), prof)
        md += [f"### {prof} (cycle `{cyc}`; paper: {paper.TABLE2_DURATIONS_S[prof]:g} s)", ""]
        md += md_table(["design model", "plant"] + [f"{j} paper / ours / ratio" for j in INDICES]
                       + ["E4 ours [Wh]", "ours [Wh/km]", "speed RMSE ours [km/h]", "note"], rows)
        md.append("")
    return _section("table2", title, md, data)


# --------------------------------------------------------------------------- section 4
CLAIM_SETS = {
    "flexible_vs_rigid_SMK": (("SMK-2",), ("SMK-1",), ("flexible_vs_rigid", "SMK")),
    "flexible_vs_rigid_IMK": (("IMK-3", "IMK-4"), ("IMK-1", "IMK-2"), ("flexible_vs_rigid", "IMK")),
    "liion_vs_leadacid": (("IMK-1", "IMK-3"), ("IMK-2", "IMK-4"), ("liion_vs_leadacid", None)),
    "ibev_vs_simple": (("IMK-1", "IMK-2"), ("SMK-1", "SMK-2"), ("ibev_vs_simple", None)),
}


def claim_numbers(table: Dict[str, Dict[str, Dict[str, float]]], profiles: Sequence[str],
                  first: Sequence[str], second: Sequence[str], key: str) -> Dict[str, float]:
    """Percent by which the ``first`` set uses less than the ``second`` (per profile, all).

    ``table[profile][model][key]`` -> value; sums over the set's models (and, for "all",
    over the profiles). NaN when a value is missing.
    """
    out = {}
    tot_a = tot_b = 0.0
    ok_all = True
    for prof in profiles:
        try:
            a = sum(float(table[prof][m][key]) for m in first)
            b = sum(float(table[prof][m][key]) for m in second)
        except (KeyError, TypeError, ValueError):
            a = b = float("nan")
        if not (math.isfinite(a) and math.isfinite(b)) or a <= 0.0 or b <= 0.0:
            # A "% less" of a sum that is not a positive amount means nothing.
            ok_all = False
            out[prof] = float("nan")
            continue
        out[prof] = rv.percent_reduction(a, b)
        tot_a += a
        tot_b += b
    out["all"] = rv.percent_reduction(tot_a, tot_b) if ok_all and profiles else float("nan")
    return out


#: A printed percentage "follows" from the printed table within this many points (the
#: paper does not say how it aggregates over models and profiles, so not half a unit of
#: its last digit, 0.005, but ten of them).
FOLLOWS_TOL_PTS = 0.1


def paper_consistency(printed_pct: float, from_table: Dict[str, float],
                      profiles: Sequence[str]) -> dict:
    """Does a printed percentage follow from the printed table?

    The paper does not say how it aggregates over models and profiles, so two readings
    are tried: the ratio of sums ("all") and the mean of the per-profile percentages.
    The printed figure "follows" when either is within :data:`FOLLOWS_TOL_PTS` percentage
    points of it.
    """
    mean_pp = float(np.mean([from_table[p] for p in profiles])) if profiles else float("nan")
    cands = {"ratio_of_sums": from_table.get("all", float("nan")), "mean_of_profiles": mean_pp}
    ok = [k for k, v in cands.items()
          if math.isfinite(v) and abs(v - printed_pct) <= FOLLOWS_TOL_PTS]
    return {"verdict": "follows" if ok else "does not follow", "readings": cands,
            "matching_reading": ok[0] if ok else None}


def section_claims(results: Dict[str, JobResult], profiles: Sequence[str]) -> dict:
    """Section 4: the paper's three claims with our numbers, and the PI baseline."""
    from ibev_msgs_py import paper

    title = "4. The paper's claims, tested"
    md = [
        "Percent less = 100 (1 - sum(first set) / sum(second set)), summed over the design "
        "models of each set and over the profiles run ('all'). Rule: a claim *holds* when "
        "ours is within 25 % of the paper's figure and has the same sign; *holds in "
        "direction only* when the sign agrees but not the size; otherwise *does not hold*. "
        "'paper from its Table 2' applies the same formula to the printed Table 2, to show "
        "whether the printed percentage follows from the printed table ('follows' when the "
        "ratio of sums or the mean of the per-profile percentages of the printed table is "
        f"within {FOLLOWS_TOL_PTS:g} points of the printed percentage). A percentage is "
        "n/a when a value is missing or a sum is not positive (our J4 paper form can be "
        "negative: it mixes SOC, volts and amperes).",
        "",
    ]
    ours_tab: Dict[str, Dict[str, Dict[str, float]]] = {}
    for prof in profiles:
        ours_tab[prof] = {}
        for m in SPEED_MODELS:
            res = results.get(f"t2/{prof}/{m}")
            rep = res.report if (res is not None and res.ok) else {}
            ours_tab[prof][m] = {k: (_ours_value(rep, k) if _ours_value(rep, k) is not None
                                     else float("nan")) for k in INDICES + ("E4_Wh",)}
    paper_tab = {prof: {m: paper.TABLE2[(prof, m)] for m in SPEED_MODELS} for prof in profiles}
    data: Dict[str, Any] = {}
    for cname, (first, second, (pkey, sub)) in CLAIM_SETS.items():
        printed = paper.CLAIMS[pkey] if sub is None else paper.CLAIMS[pkey][sub]
        entry = {"first": list(first), "second": list(second), "indices": {}}
        rows = []
        for j in INDICES + ("E4_Wh",):
            paper_j = "J4" if j == "E4_Wh" else j
            p_pct = float(printed[paper_j])
            ours = claim_numbers(ours_tab, profiles, first, second, j)
            from_tab = claim_numbers(paper_tab, profiles, first, second, paper_j) \
                if j != "E4_Wh" else {}
            v = rv.claim_verdict(ours["all"], p_pct)
            cons = paper_consistency(p_pct, from_tab, profiles) if from_tab else None
            entry["indices"][j] = {"paper_pct": p_pct, "ours_pct": ours,
                                   "paper_from_table2_pct": from_tab,
                                   "paper_consistent_with_its_table": cons, **v}
            rows.append([j + (" (vs paper J4 claim)" if j == "E4_Wh" else ""), fmt(p_pct, 4),
                         (f"{fmt(from_tab.get('all'), 4)} ({cons['verdict']})"
                          if from_tab else "-"),
                         ", ".join(f"{p}: {fmt(ours[p], 3)}" for p in profiles),
                         fmt(ours["all"], 3), v["verdict"]])
        data[cname] = entry
        md += [f"### {cname.replace('_', ' ')}: {', '.join(first)} vs {', '.join(second)}", ""]
        md += md_table(["index", "paper % less", "paper from its Table 2 (all; follows?)",
                        "ours % less per profile", "ours (all)", "verdict"], rows)
        md.append("")
    # A printed percentage that does not follow from its own comparison may follow from
    # another one (a swapped label): check every printed figure against every comparison.
    swaps = []
    for cname, entry in data.items():
        for j, e in entry["indices"].items():
            cons = e.get("paper_consistent_with_its_table")
            if not cons or cons["verdict"] == "follows":
                continue
            for other, oentry in data.items():
                if other == cname:
                    continue
                oc = paper_consistency(e["paper_pct"],
                                       oentry["indices"][j]["paper_from_table2_pct"], profiles)
                if oc["verdict"] == "follows":
                    cons.setdefault("matches_other_comparison", []).append(other)
                    swaps.append([f"{cname} {j}", fmt(e["paper_pct"], 4), other,
                                  fmt(oc["readings"][oc["matching_reading"]], 4)])
    if swaps:
        md += ["### Printed percentages that follow from a different comparison", "",
               "These printed figures do not follow from the printed Table 2 for the models "
               "they are stated for, but do (within "
               f"{FOLLOWS_TOL_PTS:g} points) for another comparison - most likely swapped "
               "labels in the paper:", ""]
        md += md_table(["printed claim", "paper %", "follows from comparison",
                        "that comparison's % from the printed Table 2"], swaps) + [""]
    # Two further printed percentages: the conclusion's "10 % less" (flexible vs rigid) and
    # "the SOC of IMK-2 and IMK-4 decreases about 10 % faster" (flat profile, Fig. 7e).
    extra_rows = []
    fr = data["flexible_vs_rigid_IMK"]["indices"]["E4_Wh"]["ours_pct"]["all"]
    v = rv.claim_verdict(fr, float(paper.CLAIMS["flexible_vs_rigid_conclusion_pct"]))
    data["flexible_vs_rigid_conclusion"] = {"paper_pct": paper.CLAIMS[
        "flexible_vs_rigid_conclusion_pct"], "ours_pct": fr, **v}
    extra_rows.append(["conclusion: flexible shaft uses 10 % less than rigid (IMK, E4)",
                       fmt(paper.CLAIMS["flexible_vs_rigid_conclusion_pct"]), fmt(fr, 3),
                       v["verdict"]])
    soc = {}
    for m in ("IMK-1", "IMK-2", "IMK-3", "IMK-4"):
        res = results.get(f"t2/flat/{m}")
        soc[m] = _ours_value(res.report, "soc_change") if (res is not None and res.ok) else None
    if all(soc.get(m) is not None and soc[m] < 0 for m in soc):
        faster = 100.0 * ((soc["IMK-2"] + soc["IMK-4"]) / (soc["IMK-1"] + soc["IMK-3"]) - 1.0)
    else:
        faster = float("nan")
    v = rv.claim_verdict(faster, float(paper.CLAIMS["soc_leadacid_faster_pct"]))
    data["soc_leadacid_faster"] = {"paper_pct": paper.CLAIMS["soc_leadacid_faster_pct"],
                                   "ours_pct": faster, "soc_change_flat": soc, **v}
    extra_rows.append(["SOC of IMK-2, IMK-4 falls about 10 % faster than IMK-1, IMK-3 (flat)",
                       fmt(paper.CLAIMS["soc_leadacid_faster_pct"]), fmt(faster, 3), v["verdict"]])
    md += ["### Further printed percentages", ""]
    md += md_table(["claim", "paper %", "ours %", "verdict"], extra_rows) + [""]
    # PI baseline
    pi_rows = []
    data["pi_baseline"] = {}
    for prof in profiles:
        lq = results.get(f"t2/{prof}/IMK-1")
        pi = results.get(f"pi/{prof}/IMK-1")
        if lq is None or pi is None or not lq.ok or not pi.ok:
            why = "; ".join(r.error for r in (lq, pi) if r is not None and not r.ok) \
                or "runs missing"
            data["pi_baseline"][prof] = {"not_available": why}
            pi_rows.append([prof, "n/a", "n/a", "n/a", "n/a", f"not available: {why}"])
            continue
        e_l, e_p = _ours_value(lq.report, "E4_Wh"), _ours_value(pi.report, "E4_Wh")
        r_l = _ours_value(lq.report, "speed_rmse_kmh")
        r_p = _ours_value(pi.report, "speed_rmse_kmh")
        same_tracking = (r_l is not None and r_p is not None
                         and abs(r_l - r_p) <= 0.2 * max(r_l, r_p, 1e-9))
        less = e_l is not None and e_p is not None and e_l < e_p
        if not same_tracking:
            verdict = (f"LQI uses {'less' if less else 'more'} energy, but the tracking "
                       "differs by more than 20 %, so this is not a like-for-like comparison")
        else:
            verdict = f"LQI uses {'less' if less else 'more'} energy at comparable tracking"
        data["pi_baseline"][prof] = {"E4_lqi_Wh": e_l, "E4_pi_Wh": e_p, "rmse_lqi_kmh": r_l,
                                     "rmse_pi_kmh": r_p, "lqi_less": bool(less),
                                     "comparable_tracking": bool(same_tracking),
                                     "verdict": verdict}
        pi_rows.append([prof, fmt(e_l), fmt(e_p), fmt(r_l, 3), fmt(r_p, 3), verdict])
    md += ["### PI baseline (IMK-1 design on the IMK-1 plant, full state, no noise)", "",
           "The PI is `ibev_controller.pi.tune_pi` (tuned to the LQI's rise time on the same "
           "linear model). 'Comparable tracking': speed RMSE within 20 % of each other.", ""]
    md += md_table(["profile", "E4 LQI [Wh]", "E4 PI [Wh]", "RMSE LQI [km/h]", "RMSE PI [km/h]",
                    "verdict"], pi_rows)
    md.append("")
    return _section("claims", title, md, data)


# --------------------------------------------------------------------------- section 5
def section_table3(results: Dict[str, JobResult]) -> dict:
    """Section 5: Table 3, the observer cases of Section V.B on IMK-1, flat profile."""
    from ibev_msgs_py import paper

    title = "5. Table 3: LQI with observers (IMK-1, flat profile, measurement noise)"
    md = [
        "Cases of Section V.B on the IMK-1 design and plant, flat profile; noise is white "
        "measurement noise on y = omega_m with variance R_vv = 0.2 (seed 0). Case 1 "
        "('without observer') feeds the controller the true state, so the measurement noise "
        "does not reach it. Case 3 (5th-order observer) is not in the paper's table (the "
        "text drops it); ours is shown. Estimation error: RMS of the estimated minus the true "
        "omega_m over the run. Verdict rule as Table 2 (half a unit of d.ddd x 10^3).",
        f"Paper's note on the table: {paper.TABLE3_NOTE}",
        "",
    ]
    data: Dict[str, Any] = {}
    rows = []
    for key, est, noise, pkey, label in TABLE3_CASES:
        res = results.get(f"t3/{key}")
        rep = res.report if (res is not None and res.ok) else {}
        why = (res.error if res is not None else "run not planned") if not rep else ""
        prow = paper.TABLE3.get(pkey) if pkey else None
        cell = {"estimator": est, "noise": noise, "paper_row": pkey,
                "paper_label": prow["label"] if prow else None, "not_available": why or None}
        row = [label, prow["label"] if prow else "(not in paper's table)"]
        for j in ("J2", "J3"):
            ours = _ours_value(rep, j)
            if prow is not None:
                c = rv.compare_value(ours, prow[j], unit=TABLE_PRINT_UNIT,
                                     unavailable_reason=why or "not finite")
                cell[j] = c.as_dict()
                row.append(f"{fmt(prow[j])} / {fmt(ours)} / {fmt(c.ratio, 3)} ({SHORT[c.verdict]})")
            else:
                cell[j] = {"printed": None, "ours": ours}
                row.append(f"- / {fmt(ours)}")
        err = res.derived.get("est_err_omega_m_rms_radps") if rep else None
        cell.update(E4_Wh=_ours_value(rep, "E4_Wh"),
                    speed_rmse_kmh=_ours_value(rep, "speed_rmse_kmh"),
                    est_err_omega_m_rms_radps=err)
        row += [fmt(cell["E4_Wh"]), fmt(err, 3), fmt(cell["speed_rmse_kmh"], 3),
                f"not available: {why}" if why else ""]
        data[key] = cell
        rows.append(row)
    md += md_table(["case (ours)", "paper row", "J2 paper / ours / ratio",
                    "J3 paper / ours / ratio",
                    "E4 ours [Wh]", "omega_m est. error RMS [rad/s]", "speed RMSE [km/h]", "note"],
                   rows)
    # Claim case-4 vs case-1
    c1, c4 = data.get("case-1", {}), data.get("case-4-noise", {})
    md += ["", "Claim 'case-4 consumes less energy than case-1':", ""]
    crow = []
    data["case4_vs_case1"] = {}
    for j in ("J2", "J3"):
        p_pct = float(paper.CLAIMS["case4_vs_case1"][j])
        a = (c4.get(j) or {}).get("ours")
        b = (c1.get(j) or {}).get("ours")
        ours = rv.percent_reduction(a, b) if (a is not None and b is not None) else float("nan")
        from_tab = rv.percent_reduction(paper.TABLE3["case-4"][j], paper.TABLE3["case-1"][j])
        follows = abs(from_tab - p_pct) <= FOLLOWS_TOL_PTS
        v = rv.claim_verdict(ours, p_pct)
        data["case4_vs_case1"][j] = {"paper_pct": p_pct, "paper_from_table3_pct": from_tab,
                                     "paper_consistent_with_its_table": follows,
                                     "ours_pct": ours, **v}
        crow.append([j, fmt(p_pct, 4),
                     f"{fmt(from_tab, 4)} ({'follows' if follows else 'does not follow'})",
                     fmt(ours, 3), v["verdict"]])
    md += md_table(["index", "paper % less", "paper from its Table 3 (follows?)", "ours % less",
                    "verdict"], crow)
    md.append("")
    return _section("table3", title, md, data)


# --------------------------------------------------------------------------- section 6
def section_figures(results: Dict[str, JobResult], fig_dir: str) -> dict:
    """Section 6: Fig. 7-, 8- and 9-like figures from our flat-profile runs."""
    from ibev_energy import repro_figures as rf

    title = "6. Figures (ours)"
    md: List[str] = []
    data: Dict[str, Any] = {}
    os.makedirs(fig_dir, exist_ok=True)
    for f in os.listdir(fig_dir):  # figures of an earlier run in the same directory
        if f.startswith("fig") and f.endswith(".png"):
            os.remove(os.path.join(fig_dir, f))
    t7 = {}
    for m in SPEED_MODELS:
        r = results.get(f"t2/flat/{m}")
        if r is not None and r.ok and r.trace:
            t7[f"{m} (plant {r.report.get('plant')})"] = r.trace
    specs = [("fig7", "fig7_all.png", t7, rf.fig7,
              "Like Fig. 7 (a-f): the six LQI designs on the flat profile, each on its plant.")]
    t89 = {}
    for key, _e, _n, _p, label in TABLE3_CASES:
        r = results.get(f"t3/{key}")
        if r is not None and r.ok and r.trace:
            t89[label] = r.trace
    specs += [("fig8", "fig8_observer_states.png", t89, rf.fig8,
               "Like Fig. 8: the design-model states the controller sees, per observer case."),
              ("fig9", "fig9_observer_response.png", t89, rf.fig9,
               "Like Fig. 9: (a) vehicle speed, (b) control signal, (c) omega_m estimation error.")]
    # The paper's stated settling times of the motor speed (Section V.A.2), against ours:
    # vehicle speed within 2 % of the final reference (= motor speed for a rigid shaft).
    from ibev_msgs_py import paper

    st_rows = []
    data["settling_time_s"] = {}
    for m in SPEED_MODELS:
        r = results.get(f"t2/flat/{m}")
        ours = r.derived.get("settling_time_s") if (r is not None and r.ok) else None
        p_st = paper.FACTS["settling_time_s"].get(m)
        c = rv.compare_value(ours, p_st, unit=1.0,
                             unavailable_reason=("run failed" if r is None or not r.ok
                                                 else "never settles within 2 % in the run"))
        data["settling_time_s"][m] = c.as_dict()
        st_rows.append([m, fmt(p_st), fmt(ours, 3), SHORT[c.verdict]])
    md += ["Settling time on the flat profile (paper: 'about', read to 1 s; ours: vehicle speed "
           "stays within 2 % of 60 km/h from then on):", ""]
    md += md_table(["design model", "paper [s]", "ours [s]", "verdict"], st_rows) + [""]
    for key, fname, traces, fn, caption in specs:
        if not traces:
            data[key] = {"not_available": "no flat-profile traces (runs failed or not planned)"}
            md.append(f"- {key}: not available: no flat-profile traces "
                      "(runs failed or not planned)")
            continue
        path = os.path.join(fig_dir, fname)
        try:
            fn(traces, path)
            data[key] = {"file": f"figures/{fname}", "caption": caption,
                         "series": list(traces)}
            if key == "fig7":
                data[key]["panels"] = sorted(f"figures/{f}" for f in os.listdir(fig_dir)
                                             if f.startswith("fig7_") and f != fname)
            md += [f"![{caption}](figures/{fname})", "", f"*{caption}*", ""]
        except Exception as exc:
            data[key] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md.append(f"- {key}: not available: {type(exc).__name__}: {exc}")
    return _section("figures", title, md, data)


# --------------------------------------------------------------------------- section 7
REG_LABEL = {"perfect_regen": "trace as given, perfect regen",
             "model_regen": "trace as given, model regen limits",
             "drivable_perfect_regen": "drivable trace (current limit), perfect regen",
             "drivable_model_regen": "drivable trace (current limit), model regen limits"}


def section_minimum(results: Dict[str, JobResult], profiles: Sequence[str]) -> dict:
    """Section 7: the physical minimum per cycle and each design's E4 as a ratio to it."""
    from ibev_energy import repro_minimum as rmin
    from ibev_energy.repro_runs import resolve_cycle

    title = "7. The physical minimum per cycle"
    md = [
        "What the speed trace itself demands at the wheels (inertia, drag, rolling, grade), "
        "and the battery energy that follows through the model's own unavoidable losses at "
        "the traced speeds (motor copper loss at the current the torque needs, viscous "
        "friction, battery internal resistance), with perfect regeneration and with the "
        "model's regeneration limits. See `ibev_energy.repro_minimum` for the formulas.",
        "",
    ]
    data: Dict[str, Any] = {}
    try:
        from ibev_plant.params import default_params
        from ibev_profiles.cycles import load_cycle
    except Exception as exc:
        return _unavailable("minimum", title, f"core not importable ({type(exc).__name__}: {exc})")
    for prof in profiles:
        try:
            cyc = load_cycle(resolve_cycle(prof))
            grade = getattr(cyc, "grade_frac", None)
            per_chem = {}
            for chem in ("liion", "leadacid"):
                mp, info = rmin.params_from_plant(default_params(chem))
                per_chem[chem] = {"params": asdict(mp), "law": info["law"],
                                  "mapping": info["notes"],
                                  **rmin.minimum_both(cyc.time_s, cyc.speed_mps, mp,
                                                      grade_frac=grade)}
                if np.isfinite(mp.current_limit_a):
                    t_d, v_d = rmin.drivable_trace(cyc.time_s, cyc.speed_mps, mp,
                                                   grade_frac=grade)
                    g_d = None if grade is None else np.interp(t_d, cyc.time_s, grade)
                    both_d = rmin.minimum_both(t_d, v_d, mp, grade_frac=g_d)
                    per_chem[chem]["drivable_perfect_regen"] = both_d["perfect_regen"]
                    per_chem[chem]["drivable_model_regen"] = both_d["model_regen"]
        except Exception as exc:
            data[prof] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md += [f"### {prof}", "", f"not available: {type(exc).__name__}: {exc}", ""]
            continue
        data[prof] = {"cycle": cyc.name, "chemistry": per_chem, "designs": {}}
        pr = per_chem["liion"]["perfect_regen"]
        md += [f"### {prof} (cycle `{cyc.name}`, {fmt(pr['distance_m'] / 1000, 4)} km)", ""]
        rows = []
        for chem, d in per_chem.items():
            law_key = "e4_terminal"
            for reg in ("perfect_regen", "model_regen", "drivable_perfect_regen",
                        "drivable_model_regen"):
                if reg not in d:
                    continue
                x = d[reg]
                rows.append([chem, REG_LABEL[reg], fmt(x["wheel_work_pos_wh"]),
                             fmt(x["wheel_work_neg_wh"]), fmt(x["work_inertia_wh"]),
                             fmt(x["work_drag_wh"]), fmt(x["work_rolling_wh"]),
                             fmt(x["work_grade_wh"]), fmt(x["copper_loss_wh"]),
                             fmt(x["friction_brake_wh"]), fmt(x[law_key + "_wh"]),
                             fmt(x["e4_chemical_wh"]), fmt(x["max_current_a"])])
        md += md_table(["vehicle", "regeneration", "wheel work + [Wh]", "wheel work - [Wh]",
                        "inertia [Wh]", "drag [Wh]", "rolling [Wh]", "grade [Wh]",
                        "copper loss [Wh]", "friction brakes [Wh]",
                        "E4 min (model's battery law) [Wh]",
                        "chemical (+ R_b i_b^2) [Wh]", "peak current needed [A]"], rows)
        md.append("")
        for chem, d in per_chem.items():
            md.append(f"- {chem}: battery law `{d['law']}`; " + "; ".join(d["mapping"]))
        x = per_chem["liion"]["model_regen"]
        feasible = x["infeasible_share"] == 0.0 and x["battery_infeasible_share"] == 0.0
        data[prof]["trace_feasible"] = bool(feasible)
        if not feasible:
            md.append(
                f"- **the trace is not drivable as given**: it needs more than the motor "
                f"current limit ({fmt(per_chem['liion']['params']['current_limit_a'])} A) during "
                f"{fmt(100 * x['infeasible_share'], 3)} % of the time (peak "
                f"{fmt(x['max_current_a'])} A), more than the battery can deliver during "
                f"{fmt(100 * x['battery_infeasible_share'], 3)} %. A controller within the limits "
                f"lags the trace, so the 'as given' minimum is what following the trace exactly "
                f"would cost, not a lower bound on a run's E4 (its chemical figure is "
                f"meaningless). The 'drivable trace' rows follow the trace as closely as the "
                f"motor current limit allows (catch-up at the limit, "
                f"`repro_minimum.drivable_trace`).")
        md.append("")
        drows = []
        for m in SPEED_MODELS:
            res = results.get(f"t2/{prof}/{m}")
            rep = res.report if (res is not None and res.ok) else {}
            e4 = _ours_value(rep, "E4_Wh")
            plant = rep.get("plant")
            chem = catalogue.chemistry_of(plant) if plant else "liion"
            d = per_chem[chem]
            law_key = "e4_terminal_wh"
            mins = {reg: d[reg][law_key] for reg in REG_LABEL if reg in d}
            ratios = {reg: (e4 / v if (e4 is not None and v and v > 0) else None)
                      for reg, v in mins.items()}
            dist_run = _ours_value(rep, "distance_km")
            dist_trace = d["perfect_regen"]["distance_m"] / 1000.0
            per_km = {reg: ((e4 / dist_run) / (v / (d[reg]["distance_m"] / 1000.0))
                            if (e4 is not None and dist_run and v and v > 0) else None)
                      for reg, v in mins.items()}
            data[prof]["designs"][m] = {"plant": plant, "E4_Wh": e4, "min_Wh": mins,
                                        "ratio": ratios, "distance_km": dist_run,
                                        "trace_distance_km": dist_trace,
                                        "ratio_per_km": per_km,
                                        "not_available": (None if rep else
                                                          (res.error if res else "not run"))}
            drows.append([m, plant or "n/a", fmt(e4),
                          fmt(dist_run / dist_trace if dist_run else None, 4)]
                         + [f"{fmt(mins.get(reg))} / {fmt(ratios.get(reg), 3)} / "
                            f"{fmt(per_km.get(reg), 3)}" for reg in REG_LABEL])
        md += ["E4 of each design (ours, Table 2 run) against the minimum of its plant's "
               "vehicle; cells: minimum [Wh] / E4 ours over it / the same per km (E4 per km "
               "of the run over the minimum per km of that trace). A ratio below 1 means the "
               "run did not "
               "drive the trace (it lagged or cut it short), not that it beat physics; "
               "'distance' is the run's distance over the trace's.", ""]
        md += md_table(["design model", "plant", "E4 ours [Wh]", "distance ours / trace"]
                       + [REG_LABEL[r] for r in REG_LABEL], drows)
        md.append("")
    return _section("minimum", title, md, data)


# --------------------------------------------------------------------------- assembly
def count_verdicts(node: Any, counts: Optional[Dict[str, int]] = None) -> Dict[str, int]:
    """Count the verdicts of printed numbers in a section's data (entries with both a
    ``printed`` value and a ``verdict``; block summaries carry no ``printed`` and are skipped)."""
    counts = {} if counts is None else counts
    if isinstance(node, dict):
        if "verdict" in node and "printed" in node and not isinstance(node["printed"], dict) \
                and node["verdict"] in rv.VERDICTS:
            counts[node["verdict"]] = counts.get(node["verdict"], 0) + 1
        for k, v in node.items():
            if k in ("verdicts_vs_fixed", "candidates", "B_per_volt"):
                continue  # the same printed numbers again (fixed reading / raw candidates)
            count_verdicts(v, counts)
    elif isinstance(node, list):
        for v in node:
            count_verdicts(v, counts)
    return counts


def summary_lines(sections: Sequence[dict], counts_out: Optional[dict] = None) -> List[str]:
    """The report's opening summary: verdict counts per section and the headline verdicts.

    ``counts_out`` (optional dict) receives ``{section key: {verdict: count}}``.
    """
    rows = []
    counts_out = {} if counts_out is None else counts_out
    for sec in sections:
        if sec["key"] in ("figures", "minimum", "claims"):
            continue
        data = sec["data"]
        if sec["key"] == "gains":
            # Each printed gain entry takes its vector's verdict (the identity and ARE rules
            # act on the whole vector); L_kf entries and eigenvalues their own.
            c: Dict[str, int] = {}
            for g in data.get("models", {}).values():
                if "verdict" in g:
                    c[g["verdict"]] = c.get(g["verdict"], 0) + len(g["printed"]["K"])
            kf = data.get("kalman", {})
            if "verdict" in kf:
                c[kf["verdict"]] = c.get(kf["verdict"], 0) + len(kf["printed"]["L_kf"])
                count_verdicts(kf.get("eigenvalues", {}).get("rows", []), c)
            total = sum(c.values())
            counts_out[sec["key"]] = c
            rows.append([sec["title"], str(total)] + [str(c.get(v, 0)) for v in rv.VERDICTS])
            continue
        c = count_verdicts(data)
        counts_out[sec["key"]] = c
        total = sum(c.values())
        rows.append([sec["title"], str(total)] + [str(c.get(v, 0)) for v in rv.VERDICTS])
    out = ["Printed numbers compared, by verdict (entry level; section 1 counts the printed "
           "zeros of the matrices too; in section 2 every entry of a gain vector carries the "
           "vector's verdict):", ""]
    out += md_table(["section", "printed numbers", *[SHORT[v] if v != rv.NOT_AVAILABLE
                                                      else "not available" for v in rv.VERDICTS]],
                    rows)
    gains = next((sec["data"] for sec in sections if sec["key"] == "gains"), {})
    gl = [f"{m}: {g['verdict']}" for m, g in gains.get("models", {}).items() if "verdict" in g]
    if gl:
        out += ["", "Gain vectors: " + "; ".join(gl) + "."]
    kf = gains.get("kalman", {})
    if "verdict" in kf:
        out.append(f"Kalman gain L_kf: {kf['verdict']}.")
    claims = next((sec["data"] for sec in sections if sec["key"] == "claims"), {})
    cl = []
    for name in ("flexible_vs_rigid_SMK", "flexible_vs_rigid_IMK", "liion_vs_leadacid",
                 "ibev_vs_simple"):
        e = claims.get(name, {}).get("indices", {}).get("E4_Wh")
        if e:
            cl.append(f"{name}: {e['verdict']} (ours {fmt(e['ours_pct'].get('all'), 3)} % vs "
                      f"paper {fmt(e['paper_pct'], 4)} %)")
    if cl:
        out.append("Claims, on our physical E4: " + "; ".join(cl) + ".")
    return out


def _git_rev() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here,
                              capture_output=True, text=True, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def build_report(out_dir: str, profiles: Sequence[str] = PROFILES, jobs: int = 2,
                 quiet: bool = False, results: Optional[Dict[str, JobResult]] = None) -> dict:
    """Run everything and write ``report.md``, ``reproduction.json`` and ``figures/``.

    Parameters
    ----------
    out_dir : str
        Output directory (created).
    profiles : sequence of str
        Subset of flat, nedc, wltp.
    jobs : int
        Worker processes for the runs.
    quiet : bool
        No progress on stderr.
    results : dict, optional
        Pre-computed run results (tests); skips the runs.

    Returns
    -------
    dict
        The JSON document written.
    """
    bad = [p for p in profiles if p not in PROFILES]
    if bad or not profiles:
        raise ValueError(f"profiles: {list(profiles)!r}; accepted a non-empty subset of "
                         f"{', '.join(PROFILES)}")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not quiet:
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()

    os.makedirs(out_dir, exist_ok=True)
    if results is None:
        jobs_list = plan(profiles)
        say(f"[ibev-reproduce] {len(jobs_list)} runs on {jobs} worker(s)")
        results = run_all(jobs_list, n_workers=jobs, progress=say)
    sections = []
    for fn, args in ((section_matrices, ()), (section_gains, ()),
                     (section_table2, (results, profiles)), (section_claims, (results, profiles)),
                     (section_table3, (results,)),
                     (section_figures, (results, os.path.join(out_dir, "figures"))),
                     (section_minimum, (results, profiles))):
        say(f"[ibev-reproduce] section {fn.__name__[len('section_'):]}")
        if fn is section_table3 and "flat" not in profiles:
            sections.append(_unavailable("table3", "5. Table 3",
                                         "the flat profile was not run (--profiles)"))
            continue
        try:
            sections.append(fn(*args))
        except Exception as exc:
            key = fn.__name__[len("section_"):]
            sections.append(_unavailable(key, key, f"{type(exc).__name__}: {exc}"))
    runs = {k: {"ok": r.ok, "error": r.error, "fields": r.fields, "report": r.report,
                "derived": r.derived, "wall_s": r.wall_s} for k, r in sorted(results.items())}
    doc = {
        "meta": {"generated_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                 "git": _git_rev(), "profiles": list(profiles), "jobs": int(jobs),
                 "wall_s": None,
                 "verdict_values": list(rv.VERDICTS),
                 "labels": "'paper' = printed in the paper (ibev_msgs_py.paper); "
                           "'ours' = computed in this run"},
        **{s["key"]: s["data"] for s in sections},
        "runs": runs,
    }
    doc["meta"]["wall_s"] = time.perf_counter() - t0
    md = ["# IBEV paper reproduction report (generated)", "",
          f"Generated by `ibev-reproduce` at {doc['meta']['generated_utc']} (git "
          f"{doc['meta']['git']}), profiles {', '.join(profiles)}. Paper: R. Ristiana et al., "
          "IEEE Access 7 (2019), DOI 10.1109/ACCESS.2019.2941001. 'paper' marks a printed "
          "value, 'ours' a value computed in this run; no paper value is shown as ours. "
          "Verdicts: reproduced (within print precision), not reproduced, not reproducible "
          "as stated (a structural identity rules the printed value out), n/a (not "
          "available, with the reason). Machine-readable: reproduction.json.", ""]
    counts: Dict[str, Dict[str, int]] = {}
    md += ["## Summary", ""] + summary_lines(sections, counts) + [""]
    doc["summary"] = {"verdict_counts": counts}
    for s in sections:
        md += [f"## {s['title']}", ""] + s["md"] + [""]
    failed = [k for k, r in results.items() if not r.ok]
    md += ["## Runs", "",
           f"{len(results)} runs, {len(failed)} failed"
           + (": " + "; ".join(f"{k}: {results[k].error}" for k in sorted(failed))
              if failed else "")
           + f". Wall time {doc['meta']['wall_s']:.0f} s.", ""]
    with open(os.path.join(out_dir, "report.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(md) + "\n")
    with open(os.path.join(out_dir, "reproduction.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe(doc), fh, indent=1, allow_nan=False)
    say(f"[ibev-reproduce] wrote {out_dir}/report.md, reproduction.json, figures/ "
        f"in {doc['meta']['wall_s']:.0f} s")
    return doc


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="ibev-reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--profiles", default=",".join(PROFILES),
                    help="comma-separated subset of flat,nedc,wltp (default: all)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        build_report(args.out, profiles=profiles, jobs=args.jobs, quiet=args.quiet)
    except ValueError as exc:
        sys.stderr.write(f"ibev-reproduce: error: {exc}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
