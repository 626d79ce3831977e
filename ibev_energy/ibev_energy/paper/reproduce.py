"""``ibev-reproduce``: the generated paper-reproduction report.

``ibev-reproduce --out DIR [--profiles flat,nedc,wltp] [--jobs 2] [--quiet]`` writes

* ``DIR/report.md`` - the report, sections 1-7 (matrices, gains, Table 2, the paper's
  claims, Table 3, figures, the physical minimum),
* ``DIR/reproduction.json`` - the same numbers, keyed by section, model, profile, index,
* ``DIR/figures/*.png`` - Fig. 7-, 8- and 9-like figures from our runs.

``--ensemble N`` adds section 8: the claims on N vehicles sampled within the plausible
ranges of the assumed parameters (:mod:`ibev_energy.paper.ensemble`; its runs are a sweep
in ``DIR/ensemble_runs``, on ``--scheduler tcp://HOST:PORT`` when given), its figures in
``DIR/figures/ensemble``; ``--only ensemble`` writes that section alone.

Nothing in it is written by hand: every paper value comes from ``ibev_msgs_py.paper`` and
is labelled "paper"; every other number is computed in this run and labelled "ours".
Where we cannot reproduce a printed number the report shows what we get and why
(:mod:`ibev_energy.paper.verdict` holds the rules). A core that is missing or a run that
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

from ibev_energy.paper import verdict as rv
from ibev_energy.paper.claims import FOLLOWS_TOL_PTS, section_claims
from ibev_energy.paper.floors import _floor_rel, _ours_value, numerical_floors
from ibev_energy.paper.report_text import (INDICES, SHORT, _section, _unavailable, fmt,
                                           md_table)
from ibev_energy.paper.runs import (PROFILES, SPEED_MODELS, TABLE3_CASES, VEHICLES, JobResult,
                                    plan, run_all)

#: Table 2/3 are printed as d.ddd x 10^3: one print unit is 1 (the paper's "Wh").
TABLE_PRINT_UNIT = 1.0


# --------------------------------------------------------------------------- section 1
CLASS_NOTE = (
    "Every printed entry is in one of four classes: *printed zero* (a 0 says only 'below "
    "the print'), *structural* (the output row C_speed, and the rows of states that are the "
    "integral of another - theta-dot = omega, charge-dot = current - which carry only the "
    "paper's rescaling), *circular* (the entry, or a loop product it is part of, was used to "
    "derive or fit a parameter of this vehicle: agreement cannot fail to be arranged) and "
    "*independent* (the rest: the only entries that can test the model). The headline count "
    "is the independent class.")


def section_matrices(models: Sequence[str] = SPEED_MODELS,
                     vehicle: str = catalogue.DEFAULT_VEHICLE) -> dict:
    """Section 1: printed matrices, their fixed reading, and our linearization on
    vehicle family ``vehicle``, with the class of every printed entry."""
    from ibev_energy.paper import linear as rl

    title = "1. Linearized matrices"
    md = [
        "Per speed model: the printed A, B, C_speed (paper), the same re-read with the fixes "
        "of paper-consistency.md (paper, fixed) and our linearization of the reconstructed "
        f"parameter set at the paper's operating point read as steady cruise at "
        f"{rl.op_speed_kmh(vehicle):.4g} km/h (ours, vehicle `{vehicle}`), states mapped onto "
        "the printed order by label.",
        "Verdict per printed entry: reproduced when |ours - paper| <= half a unit of its last "
        "printed digit; a printed 0 uses the finest digit printed in the same block. Our "
        "model is in SI units while the paper's IMK states are rescaled (C_speed = 1.52, "
        "torque row 294.1), so entry-wise agreement is not expected there; the scale-free "
        "invariants (eigenvalues, DC gain, a12*a21) are listed for that reason. Units of "
        "ours: omega in rad/s, currents in A, voltages in V, SOC as a fraction (the paper "
        "prints SOC in %), angles in rad; the paper states no units. C_torque is the output "
        "row of the torque twin (SMT/IMT), which shares A and B.",
        "", CLASS_NOTE, "",
    ]
    data = {}
    totals: Dict[str, Dict[str, int]] = {}
    for m in models:
        try:
            d = rl.matrices_for_model(m, vehicle)
        except Exception as exc:
            data[m] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md += [f"### {m}", "", f"not available: {type(exc).__name__}: {exc}", ""]
            continue
        data[m] = d
        for cls, cnt in d["entry_classes"].items():
            for verdict, k in cnt.items():
                totals.setdefault(cls, {})
                totals[cls][verdict] = totals[cls].get(verdict, 0) + k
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
                             fmt(e["ours"]), SHORT[e["verdict"]], e.get("class", "n/a")])
        md += md_table(["block", "entry (row<-col)", "paper", "paper, fixed", "ours", "verdict",
                        "class"], rows)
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
    data["entry_classes"] = totals
    md += ["### Entries by class (all six models)", ""]
    md += md_table(["class", "printed entries", "reproduced", "not reproduced", "n/a"],
                   [[c, str(sum(totals.get(c, {}).values())),
                     str(totals.get(c, {}).get(rv.REPRODUCED, 0)),
                     str(totals.get(c, {}).get(rv.NOT_REPRODUCED, 0)),
                     str(totals.get(c, {}).get(rv.NOT_AVAILABLE, 0))]
                    for c in rv.ENTRY_CLASSES])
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


def section_gains(models: Sequence[str] = SPEED_MODELS,
                  vehicle: str = catalogue.DEFAULT_VEHICLE) -> dict:
    """Section 2: printed K_z against the recomputations (ours on ``vehicle``), and the
    Kalman gain."""
    from ibev_energy.paper import linear as rl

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
            g = rl.gains_for_model(m, vehicle)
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
        for rkey, rd in g.get("readings", {}).items():
            pc, sv = rd["pole_vs_printed_-1.35"], rd["settling_verdict"]
            md += [f"- **reading: {rd['description']}**, K = "
                   + ", ".join(fmt(v) for v in rd["K"]) + f": {SHORT[rd['verdict']]} - "
                   f"{rd['reason']}; integrator identity {rd['identity']['reason']}; on the "
                   f"printed matrices the loop is {'stable' if rd['stable'] else 'unstable'}, "
                   f"nearest loop pole to the printed -1.35: {fmt(pc['ours'])} "
                   f"({SHORT[pc['verdict']]}); linear step settling of the motor speed "
                   f"{fmt(rd['settling_time_linear_s'], 3)} s vs the paper's "
                   f"{fmt(sv['printed'])} s ({SHORT[sv['verdict']]})", ""]
    # Kalman
    try:
        kf = rl.kalman_section(vehicle)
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
def section_table2(results: Dict[str, JobResult], profiles: Sequence[str],
                   floors: Optional[dict] = None) -> dict:
    """Section 3: Table 2, paper against ours, with E4 in Wh and Wh/km; and the scale-free
    verdicts: our ranking of the six models per profile and index against the printed one,
    and the printed ratios between models."""
    from ibev_msgs_py import paper

    floors = floors if floors is not None else numerical_floors(results, profiles)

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
    # Scale-free: rankings and ratios (the J indices mix units; their order and their
    # ratios between models of the same index are what a unit change leaves alone).
    md += ["### Scale-free verdicts: ranking and ratios", "",
           "Ranking: our order of the six design models per profile and index against the "
           "printed order (Kendall tau-b); reproduced only when all 15 pairs are in the printed "
           "order *and* each of our differences exceeds the significance floor (1 % and 10 "
           "times the numerical floor, i.e. the change when the plant's integration sub-step "
           "is halved); a pair below it is a tie. Ratios: each model over IMK-1, same profile "
           "and index; reproduced within the print precision of both printed values or the "
           "significance floor, whichever is larger.", ""]
    data["ranking"], data["ratios"] = {}, {}
    rrows, qrows = [], []
    for prof in profiles:
        data["ranking"][prof], data["ratios"][prof] = {}, {}
        for j in INDICES:
            ours = {m: data[prof][m][j]["ours"] for m in SPEED_MODELS}
            printed = {m: paper.TABLE2[(prof, m)][j] for m in SPEED_MODELS}
            fl = {m: floors.get(prof, {}).get(m, {}).get(j, float("nan")) for m in SPEED_MODELS}
            rk = rv.ranking_verdict(ours, printed, fl)
            data["ranking"][prof][j] = rk
            rrows.append([prof, j, " < ".join(sorted(printed, key=printed.get)),
                          " < ".join(sorted(ours, key=lambda k: (ours[k] is None, ours[k] or 0)))
                          if None not in ours.values() else "n/a",
                          fmt(rk["tau"], 3), "; ".join("/".join(p) for p in rk["discordant"])
                          or "-", "; ".join("/".join(p) for p in rk["ties"]) or "-",
                          SHORT[rk["verdict"]]])
            ref = "IMK-1"
            data["ratios"][prof][j] = {}
            for m in SPEED_MODELS:
                if m == ref:
                    continue
                on, od = ours[m], ours[ref]
                nf = max(fl[m] / abs(on) if on else float("nan"),
                         fl[ref] / abs(od) if od else float("nan"))
                rq = rv.ratio_verdict(on if on is not None else float("nan"),
                                      od if od is not None else float("nan"),
                                      printed[m], printed[ref], print_unit_abs=TABLE_PRINT_UNIT,
                                      numerical_floor_rel=nf if math.isfinite(nf) else 0.0)
                data["ratios"][prof][j][m] = rq
                qrows.append([prof, j, f"{m}/{ref}", fmt(rq["printed"], 4), fmt(rq["ours"], 4),
                              SHORT[rq["verdict"]]])
    md += md_table(["profile", "index", "paper order (low to high)", "ours", "Kendall tau",
                    "pairs in the other order", "pairs without a measurable difference",
                    "verdict"], rrows) + [""]
    md += md_table(["profile", "index", "ratio", "paper", "ours", "verdict"], qrows) + [""]
    return _section("table2", title, md, data)


# --------------------------------------------------------------------------- section 5
def section_table3(results: Dict[str, JobResult], floors: Optional[dict] = None) -> dict:
    """Section 5: Table 3, the observer cases of Section V.B on IMK-1, flat profile."""
    from ibev_msgs_py import paper

    floors = floors if floors is not None else numerical_floors(results, ["flat"])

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
        # the IMK-1 plant's floor on this profile (the estimator does not change the
        # plant's integration)
        v = rv.claim_verdict_measured(ours, p_pct,
                                      rv.floor_pct(_floor_rel(floors, ["flat"], ["IMK-1"], j)))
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
def section_figures(results: Dict[str, JobResult], fig_dir: str, rel: str = "figures") -> dict:
    """Section 6: Fig. 7-, 8- and 9-like figures from our flat-profile runs (written to
    ``fig_dir``, linked as ``rel/<file>`` from the report)."""
    from ibev_energy.paper import figures as rf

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
    for key, fname, traces, fn, caption in specs:
        if not traces:
            data[key] = {"not_available": "no flat-profile traces (runs failed or not planned)"}
            md.append(f"- {key}: not available: no flat-profile traces "
                      "(runs failed or not planned)")
            continue
        path = os.path.join(fig_dir, fname)
        try:
            fn(traces, path)
            data[key] = {"file": f"{rel}/{fname}", "caption": caption,
                         "series": list(traces)}
            if key == "fig7":
                data[key]["panels"] = sorted(f"{rel}/{f}" for f in os.listdir(fig_dir)
                                             if f.startswith("fig7_") and f != fname)
            md += [f"![{caption}]({rel}/{fname})", "", f"*{caption}*", ""]
        except Exception as exc:
            data[key] = {"not_available": f"{type(exc).__name__}: {exc}"}
            md.append(f"- {key}: not available: {type(exc).__name__}: {exc}")
    return _section("figures", title, md, data)


# --------------------------------------------------------------------------- held out
VALIDATION = "validation"
CONSISTENCY = "consistency check"
#: Fig. 9's statements: case -> (run key, printed settling time or None for "cannot reach
#: steady state").
FIG9_STATEMENTS = (
    ("case-1 settles in about 2 s", "t3/case-1", 2.0),
    ("case-3 settles in about 2 s", "t3/case-3", 2.0),
    ("case-4 settles in about 2 s", "t3/case-4-noise", 2.0),
    ("case-2 settles in about 5 s", "t3/case-2", 5.0),
    ("case-2 with noise settles in about 5 s", "t3/case-2-noise", 5.0),
    ("case-3 with noise does not reach steady state", "t3/case-3-noise", None),
)


def _row(statement, kind, paper_v, ours_v, verdict, reason, **extra) -> dict:
    return {"statement": statement, "kind": kind, "paper": paper_v, "ours": ours_v,
            "verdict": verdict, "reason": reason, **extra}


def section_heldout(results: Dict[str, JobResult], vehicle: str,
                    floors: Optional[dict] = None) -> dict:
    """Section 0: the printed statements no parameter was fitted to (Fig. 7 and Fig. 9
    settling times, Fig. 7e's SOC order), with the paper's law (``lqi``) on ``vehicle``;
    statements that follow from an assumption of the vehicle are consistency checks."""
    from ibev_msgs_py import paper
    from ibev_energy.paper import linear as rl

    floors = floors if floors is not None else numerical_floors(results, ["flat"])
    title = "0. Held-out statements (Fig. 7, Fig. 9)"
    md = [
        "Printed statements about the closed-loop transients, none of which entered a "
        "parameter of either vehicle. Each design's LQI (paper weights, `--controller lqi`) on "
        "its plant, flat profile; settling: the motor speed (the output y) stays within 2 % "
        "of its final reference from then on (at least 1 s before the end); a response that "
        "never settles within the run is *not reproduced*. Tolerance: half a unit of the "
        "printed 'about N s' (0.5 s). Rows marked *consistency check* follow from an "
        "assumption of the vehicle (the ratio chosen for 3000 rpm at 60 km/h, an assumed "
        "current limit) and validate nothing.", ""]
    rows: List[dict] = []
    for m in SPEED_MODELS:
        r = results.get(f"t2/flat/{m}")
        ran = r is not None and r.ok
        d = r.derived if ran else {}
        c = rv.transient_verdict(d.get("settling_motor_s"), paper.FACTS["settling_time_s"][m],
                                 horizon_s=d.get("horizon_s", 15.0), ran=ran)
        rows.append(_row(f"Fig. 7b: {m} motor speed settles in about "
                         f"{paper.FACTS['settling_time_s'][m]:g} s", VALIDATION, c.printed,
                         c.ours, c.verdict, c.reason if ran else (r.error if r else "not run"),
                         model=m, plant=r.report.get("plant") if ran else None))
    for m in SPEED_MODELS:
        r = results.get(f"t2/flat/{m}")
        ran = r is not None and r.ok
        d = r.derived if ran else {}
        peak, lim = d.get("i_m_peak_a"), d.get("i_max_a")
        if peak is None or lim is None:
            v, why = rv.NOT_AVAILABLE, "run failed or no current trace"
        else:
            ok = peak <= lim * (1.0 + 1e-6)
            v = rv.REPRODUCED if ok else rv.NOT_REPRODUCED
            why = (f"peak {peak:.4g} A {'<=' if ok else '>'} limit {lim:.4g} A (the limit is "
                   f"assumed and enforced by the drive model)")
        rows.append(_row(f"Fig. 7d: {m} motor current stays below its limit", CONSISTENCY,
                         lim, peak, v, why, model=m))
    prm = rl.vehicle_params_of("IMK-1", vehicle)
    rpm = prm.rpm_per_kmh * 60.0
    c = rv.compare_value(rpm, paper.FACTS["rpm_at_60kmh"], rel_tol=0.05)
    rows.append(_row("Fig. 7b: the motor reaches about 3000 rpm at 60 km/h", CONSISTENCY,
                     paper.FACTS["rpm_at_60kmh"], rpm, c.verdict,
                     "the overall ratio n_g n_t / r_w was chosen from it (YAML tags); " + c.reason))
    # Fig. 7e: the SOC of IMK-2/IMK-4 falls about 10 % faster than IMK-1/IMK-3
    soc = {}
    for m in SPEED_MODELS[2:]:
        r = results.get(f"t2/flat/{m}")
        soc[m] = _ours_value(r.report, "soc_change") if (r is not None and r.ok) else None
    if all(soc.get(m) is not None and soc[m] < 0 for m in soc):
        faster = 100.0 * ((soc["IMK-2"] + soc["IMK-4"]) / (soc["IMK-1"] + soc["IMK-3"]) - 1.0)
    else:
        faster = float("nan")
    fp = rv.floor_pct(_floor_rel(floors, ["flat"], SPEED_MODELS[2:], "soc_change"))
    cv = rv.claim_verdict_measured(faster, float(paper.CLAIMS["soc_leadacid_faster_pct"]), fp)
    v = {"holds": rv.REPRODUCED}.get(cv["verdict"], rv.NOT_REPRODUCED
                                     if cv["verdict"] != rv.NOT_AVAILABLE else rv.NOT_AVAILABLE)
    rows.append(_row("Fig. 7e: the SOC of IMK-2, IMK-4 falls about 10 % faster than IMK-1, "
                     "IMK-3", VALIDATION, paper.CLAIMS["soc_leadacid_faster_pct"], faster, v,
                     f"{cv['verdict']}: {cv['reason']} (floor {fmt(fp, 3)} points)",
                     soc_change=soc, claim_verdict=cv["verdict"]))
    for statement, key, p_s in FIG9_STATEMENTS:
        r = results.get(key)
        ran = r is not None and r.ok
        d = r.derived if ran else {}
        hz = d.get("horizon_s", 15.0)
        if p_s is None:
            nv = rv.never_settles_verdict(d.get("settling_motor_s"), horizon_s=hz, ran=ran)
            rows.append(_row("Fig. 9a: " + statement, VALIDATION, None, nv["ours"],
                             nv["verdict"], nv["reason"], run=key))
        else:
            c = rv.transient_verdict(d.get("settling_motor_s"), p_s, horizon_s=hz, ran=ran)
            rows.append(_row("Fig. 9a: " + statement, VALIDATION, p_s, c.ours, c.verdict,
                             c.reason, run=key))
    md += md_table(["statement", "kind", "paper", "ours", "verdict", "why"],
                   [[x["statement"], x["kind"], fmt(x["paper"]), fmt(x["ours"], 4),
                     SHORT[x["verdict"]], x["reason"]] for x in rows]) + [""]
    # Can the six designs be told apart on the flat profile at all?
    e4 = {}
    for m in SPEED_MODELS:
        r = results.get(f"t2/flat/{m}")
        e4[m] = _ours_value(r.report, "E4_Wh") if (r is not None and r.ok) else None
    have = {m: v for m, v in e4.items() if v is not None}
    spread = None
    if len(have) >= 2:
        hi, lo = max(have, key=have.get), min(have, key=have.get)
        nf = max(floors.get("flat", {}).get(m, {}).get("E4_Wh", float("nan")) for m in have)
        spread = {"largest": hi, "smallest": lo, **rv.difference(have[hi], have[lo], nf),
                  "numerical_floor_wh": nf}
    missing = [m for m, v in e4.items() if v is None]
    md += ["Flat-profile E4 of the six designs (ours, Wh; numerical floor = |E4 - E4 with the "
           "integration sub-step halved|): "
           + ", ".join(f"{m} {fmt(v, 7)} ({fmt(floors.get('flat', {}).get(m, {}).get('E4_Wh'), 2)})"
                       for m, v in have.items())
           + (f"; not available: {', '.join(missing)}" if missing else "") + ". "
           + (f"Largest ({spread['largest']}) minus smallest ({spread['smallest']}): "
              f"{fmt(spread['diff'], 3)} Wh against the floor {fmt(spread['floor'], 3)} Wh: "
              + ("a measurable difference" if spread["significant"] else
                 "**no measurable difference** between any two designs")
              if spread else "fewer than two designs ran") + ".", ""]
    return _section("heldout", title, md, {"rows": rows, "flat_e4_wh": e4,
                                           "flat_e4_spread": spread})


# --------------------------------------------------------------------------- section 7
REG_LABEL = {"perfect_regen": "following the trace, perfect regen",
             "model_regen": "following the trace, model regen limits",
             "drivable_perfect_regen": "following the drivable trace (current limit), "
                                       "perfect regen",
             "drivable_model_regen": "following the drivable trace (current limit), model "
                                     "regen limits"}


def section_minimum(results: Dict[str, JobResult], profiles: Sequence[str],
                    vehicle: str = catalogue.DEFAULT_VEHICLE) -> dict:
    """Section 7: the energy of following each trace, a true lower bound on any run that
    covers the trace's distance, and each design's E4 against both."""
    from ibev_energy.paper import minimum as rmin
    from ibev_energy.paper.runs import resolve_cycle

    title = "7. Energy of following the trace, and a lower bound"
    md = [
        "Two different quantities. (a) *Following the trace*: what the speed trace itself "
        "demands at the wheels (inertia, drag, rolling, grade) and the battery energy that "
        "follows through the model's losses at the traced speeds (copper loss at the current "
        "the torque needs, viscous friction, battery resistance), with perfect regeneration "
        "and with the model's limits. It is *not* a lower bound on a run: a run that lags "
        "the trace, or drives it at another speed, can use less. (b) *Lower bound*: "
        "`paper.minimum.run_lower_bound`, what any run of the plant that covers at least the "
        "distance D in the time T must use (drag >= K_d D^3/T^2, rolling >= m g C_rr "
        "(D - eps T), viscous and copper by Cauchy-Schwarz). It assumes: "
        + "; ".join(rmin.BOUND_ASSUMPTIONS) + ". Every run is checked against the bound "
        "at its own distance (the bound grows with D, so a run covering at least the "
        "trace's distance is above the bound at the trace's distance).",
        "",
    ]
    data: Dict[str, Any] = {"assumptions": list(rmin.BOUND_ASSUMPTIONS)}
    try:
        from ibev_plant.models import make_model
        from ibev_plant.params import named_params
        from ibev_profiles.cycles import load_cycle
    except Exception as exc:
        return _unavailable("minimum", title, f"core not importable ({type(exc).__name__}: {exc})")
    for prof in profiles:
        try:
            cyc = load_cycle(resolve_cycle(prof))
            grade = getattr(cyc, "grade_frac", None)
            per_chem = {}
            for chem in ("liion", "leadacid"):
                mp, info = rmin.params_from_plant(named_params(f"{vehicle}_{chem}"))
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
                f"`paper.minimum.drivable_trace`).")
        md.append("")
        drows = []
        for m in SPEED_MODELS:
            res = results.get(f"t2/{prof}/{m}")
            rep = res.report if (res is not None and res.ok) else {}
            e4 = _ours_value(rep, "E4_Wh")
            plant = rep.get("plant")
            chem = catalogue.chemistry_of(plant or catalogue.plant_of(m))
            d = per_chem[chem]
            t_trace = float(cyc.time_s[-1] - cyc.time_s[0])
            pl_name = plant or catalogue.plant_of(m)
            prm = named_params(f"{vehicle}_{chem}")
            flex = make_model(pl_name, prm).flexible
            b_trace = rmin.run_lower_bound(prm, flex, d["perfect_regen"]["distance_m"],
                                           t_trace)
            dist_m = (_ours_value(rep, "distance_km") or float("nan")) * 1000.0
            b_run = (rmin.run_lower_bound(prm, flex, dist_m, t_trace)
                     if math.isfinite(dist_m) else None)
            bv = rv.lower_bound_verdict(e4 if e4 is not None else float("nan"),
                                        b_run["bound_wh"] if b_run else float("nan"))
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
                                        "bound_trace_wh": b_trace["bound_wh"],
                                        "bound_run_wh": b_run["bound_wh"] if b_run else None,
                                        "bound_terms_run": b_run, "bound_holds": bv["holds"],
                                        "bound_reason": bv["reason"],
                                        "not_available": (None if rep else
                                                          (res.error if res else "not run"))}
            drows.append([m, plant or "n/a", fmt(e4),
                          fmt(dist_run / dist_trace if dist_run else None, 4),
                          fmt(b_trace["bound_wh"]),
                          fmt(b_run["bound_wh"] if b_run else None),
                          {True: "yes", False: "NO", None: "n/a"}[bv["holds"]]]
                         + [f"{fmt(mins.get(reg))} / {fmt(ratios.get(reg), 3)} / "
                            f"{fmt(per_km.get(reg), 3)}" for reg in REG_LABEL])
        md += ["E4 of each design (ours, Table 2 run) against the lower bound and the energy "
               "of following the trace on its plant's vehicle; trace cells: energy [Wh] / E4 "
               "ours over it / the same per km. A ratio below 1 means the run did not drive "
               "the trace (it lagged or cut it short); 'distance' is the run's distance over "
               "the trace's; 'above the bound' checks E4 against the bound at the run's own "
               "distance.", ""]
        md += md_table(["design model", "plant", "E4 ours [Wh]", "distance ours / trace",
                        "lower bound at the trace's D [Wh]", "lower bound at the run's D [Wh]",
                        "E4 above the bound"]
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


def _gain_counts(data: dict) -> Dict[str, int]:
    """Section 2's counts: each printed gain entry takes its vector's verdict (the identity
    and ARE rules act on the whole vector), each further reading of a vector counts as one
    more vector; L_kf entries and eigenvalues their own."""
    c: Dict[str, int] = {}
    for g in data.get("models", {}).values():
        if "verdict" in g:
            c[g["verdict"]] = c.get(g["verdict"], 0) + len(g["printed"]["K"])
        for rd in g.get("readings", {}).values():
            c[rd["verdict"]] = c.get(rd["verdict"], 0) + len(rd["K"])
    kf = data.get("kalman", {})
    if "verdict" in kf:
        c[kf["verdict"]] = c.get(kf["verdict"], 0) + len(kf["printed"]["L_kf"])
        count_verdicts(kf.get("eigenvalues", {}).get("rows", []), c)
    return c


def _cell(c: Dict[str, int]) -> str:
    n = sum(c.values())
    return (f"{c.get(rv.REPRODUCED, 0)} / {n}" + (f" ({c[rv.NOT_REPRODUCIBLE]} not reproducible)"
                                                  if c.get(rv.NOT_REPRODUCIBLE) else "")
            + (f" ({c[rv.NOT_AVAILABLE]} n/a)" if c.get(rv.NOT_AVAILABLE) else ""))


def vehicle_counts(secs: Dict[str, dict]) -> Dict[str, Dict[str, int]]:
    """``{row: {verdict: count}}`` of one vehicle's sections (the summary's rows)."""
    out: Dict[str, Dict[str, int]] = {}
    mat = secs.get("matrices", {}).get("data", {}).get("entry_classes", {})
    for cls in rv.ENTRY_CLASSES:
        out[f"1. matrix entries: {cls}"] = dict(mat.get(cls, {}))
    out["2. gains (entries), L_kf, eigenvalues"] = _gain_counts(secs.get("gains", {}).get("data",
                                                                                          {}))
    t2 = secs.get("table2", {}).get("data", {})
    out["3. Table 2 values"] = count_verdicts({k: v for k, v in t2.items()
                                               if k not in ("ranking", "ratios")})
    rk: Dict[str, int] = {}
    for prof in t2.get("ranking", {}).values():
        for x in prof.values():
            rk[x["verdict"]] = rk.get(x["verdict"], 0) + 1
    out["3. Table 2 rankings (profile x index)"] = rk
    rq: Dict[str, int] = {}
    for prof in t2.get("ratios", {}).values():
        for j in prof.values():
            for x in j.values():
                rq[x["verdict"]] = rq.get(x["verdict"], 0) + 1
    out["3. Table 2 ratios to IMK-1"] = rq
    t3 = secs.get("table3", {}).get("data", {})
    out["5. Table 3 values"] = count_verdicts({k: v for k, v in t3.items()
                                               if k != "case4_vs_case1"})
    return out


def summary_lines(per_vehicle: Dict[str, Dict[str, dict]],
                  counts_out: Optional[dict] = None) -> List[str]:
    """The report's opening summary, one column per vehicle family: reproduced / compared
    per class of printed number, every held-out statement and every claim.

    ``counts_out`` (optional dict) receives ``{vehicle: {row: {verdict: count}}}``.
    """
    vehicles = list(per_vehicle)
    counts_out = {} if counts_out is None else counts_out
    for veh, secs in per_vehicle.items():
        counts_out[veh] = vehicle_counts(secs)
    rows = [[row] + [_cell(counts_out[v][row]) for v in vehicles]
            for row in counts_out[vehicles[0]]] if vehicles else []
    out = ["Printed numbers: reproduced / compared, per vehicle (section 1 by entry class - "
           "only *independent* entries can test the model; section 2: every entry of a gain "
           "vector carries the vector's verdict).", ""]
    out += md_table(["printed numbers"] + [f"`{v}`" for v in vehicles], rows)
    # held-out statements and claims, side by side
    first = per_vehicle[vehicles[0]] if vehicles else {}
    h_rows = []
    for i, x in enumerate(first.get("heldout", {}).get("data", {}).get("rows", [])):
        cells = []
        for v in vehicles:
            y = per_vehicle[v].get("heldout", {}).get("data", {}).get("rows", [])
            y = y[i] if i < len(y) else None
            if y and y["ours"] is None and y["verdict"] == rv.NOT_REPRODUCED:
                cells.append("never settles: not reproduced")
            elif y and y["ours"] is None and y["verdict"] == rv.REPRODUCED:
                cells.append("never settles: reproduced")
            else:
                cells.append(f"{fmt(y['ours'], 3)}: {SHORT[y['verdict']]}" if y else "n/a")
        h_rows.append([x["statement"], x["kind"], fmt(x["paper"])] + cells)
    if h_rows:
        out += ["", "Held-out statements (section 0; ours: seconds, amperes, rpm or %):", ""]
        out += md_table(["statement", "kind", "paper"] + [f"`{v}`" for v in vehicles], h_rows)
    c_rows = []
    for name in ("flexible_vs_rigid_SMK", "flexible_vs_rigid_IMK", "liion_vs_leadacid",
                 "ibev_vs_simple"):
        e0 = first.get("claims", {}).get("data", {}).get(name, {}).get("indices", {}).get("E4_Wh")
        if not e0:
            continue
        cells = []
        for v in vehicles:
            e = per_vehicle[v].get("claims", {}).get("data", {}).get(name, {}).get(
                "indices", {}).get("E4_Wh") or {}
            cells.append(f"{fmt(e.get('ours_pct', {}).get('all'), 3)} %: {e.get('verdict')}")
        c_rows.append([name, fmt(e0["paper_pct"], 4)] + cells)
    if c_rows:
        out += ["", "Claims on our physical E4 (section 4; % less):", ""]
        out += md_table(["claim", "paper %"] + [f"`{v}`" for v in vehicles], c_rows)
    b_rows = []
    for v in vehicles:
        mdat = per_vehicle[v].get("minimum", {}).get("data", {})
        hold = [d.get("bound_holds") for p in mdat.values() if isinstance(p, dict)
                for d in p.get("designs", {}).values()]
        b_rows.append(f"`{v}`: E4 above the lower bound in {sum(h is True for h in hold)} of "
                      f"{len(hold)} runs" + (f", BELOW it in {sum(h is False for h in hold)}"
                                             if any(h is False for h in hold) else ""))
    if b_rows:
        out += ["", "Lower bound (section 7): " + "; ".join(b_rows) + "."]
    return out


def _git_rev() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here,
                              capture_output=True, text=True, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def _vehicle_results(results: Dict[str, JobResult], vehicle: str) -> Dict[str, JobResult]:
    """The runs of one vehicle family, keyed without the vehicle prefix."""
    pre = vehicle + "/"
    return {k[len(pre):]: r for k, r in results.items() if k.startswith(pre)}


def vehicle_sections(results: Dict[str, JobResult], profiles: Sequence[str], vehicle: str,
                     fig_dir: str, say=lambda m: None) -> Dict[str, dict]:
    """Every section of the report for one vehicle family (results keyed without the
    vehicle prefix); a section that raises becomes "not available: <reason>"."""
    floors = numerical_floors(results, profiles)
    out: Dict[str, dict] = {}
    specs = (
        ("heldout", section_heldout, (results, vehicle, floors)),
        ("matrices", section_matrices, (SPEED_MODELS, vehicle)),
        ("gains", section_gains, (SPEED_MODELS, vehicle)),
        ("table2", section_table2, (results, profiles, floors)),
        ("claims", section_claims, (results, profiles, floors)),
        ("table3", section_table3, (results, floors)),
        ("figures", section_figures, (results, os.path.join(fig_dir, vehicle),
                                      f"figures/{vehicle}")),
        ("minimum", section_minimum, (results, profiles, vehicle)),
    )
    for key, fn, args in specs:
        say(f"[ibev-reproduce] {vehicle}: section {key}")
        if key in ("table3", "heldout") and "flat" not in profiles:
            out[key] = _unavailable(key, key, "the flat profile was not run (--profiles)")
            continue
        try:
            out[key] = fn(*args)
        except Exception as exc:
            out[key] = _unavailable(key, key, f"{type(exc).__name__}: {exc}")
    return out


def build_report(out_dir: str, profiles: Sequence[str] = PROFILES, jobs: int = 2,
                 quiet: bool = False, results: Optional[Dict[str, JobResult]] = None,
                 vehicles: Sequence[str] = VEHICLES, ensemble=None,
                 only: Optional[str] = None) -> dict:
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
        Pre-computed run results keyed ``<vehicle>/<run>`` (tests); skips the runs.
    vehicles : sequence of str
        Vehicle families (``catalogue.VEHICLE_FAMILIES``); every section runs on each.
    ensemble : ibev_energy.paper.ensemble.EnsembleConfig, optional
        Also the claims across sampled vehicles (section 8, ``ensemble`` in the JSON).
    only : {"ensemble"}, optional
        Only that section (no other runs).

    Returns
    -------
    dict
        The JSON document written: ``meta``, ``summary``, ``vehicles`` (``{vehicle:
        {section key: data}}``), ``runs`` and, with ``ensemble``, ``ensemble``.
    """
    bad = [p for p in profiles if p not in PROFILES]
    if bad or not profiles:
        raise ValueError(f"profiles: {list(profiles)!r}; accepted a non-empty subset of "
                         f"{', '.join(PROFILES)}")
    if not vehicles:
        raise ValueError("vehicles: empty; accepted a non-empty subset of "
                         + ", ".join(catalogue.VEHICLE_FAMILIES))
    for v in vehicles:
        catalogue.accepted("vehicles", v, catalogue.VEHICLE_FAMILIES)
    if only not in (None, "ensemble"):
        raise ValueError(f"--only: {only!r}; accepted: ensemble")
    if only == "ensemble" and ensemble is None:
        raise ValueError("--only ensemble: needs --ensemble N")
    if ensemble is not None:
        from ibev_energy.paper import ensemble as repro_ensemble
        repro_ensemble.prepare(ensemble)  # a bad range or name fails before any run
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not quiet:
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()

    os.makedirs(out_dir, exist_ok=True)
    if only == "ensemble":
        results, vehicles = {}, []
    if results is None:
        jobs_list = plan(profiles, vehicles)
        say(f"[ibev-reproduce] {len(jobs_list)} runs on {jobs} worker(s)")
        results = run_all(jobs_list, n_workers=jobs, progress=say)
    t_runs = time.perf_counter() - t0
    fig_dir = os.path.join(out_dir, "figures")
    per_vehicle = {v: vehicle_sections(_vehicle_results(results, v), profiles, v, fig_dir, say)
                   for v in vehicles}
    runs = {k: {"ok": r.ok, "error": r.error, "fields": r.fields, "report": r.report,
                "derived": r.derived, "wall_s": r.wall_s} for k, r in sorted(results.items())}
    ens = None
    if ensemble is not None:
        from ibev_energy.paper import ensemble as repro_ensemble
        say(f"[ibev-reproduce] ensemble: {ensemble.n} vehicles around {ensemble.vehicle}, "
            f"seed {ensemble.seed}")
        nominal = (_vehicle_results(results, ensemble.vehicle)
                   if tuple(ensemble.profiles) == tuple(profiles) else None)
        try:
            ens = repro_ensemble.run_ensemble(ensemble, out_dir, os.path.join(fig_dir,
                                              "ensemble"), "figures/ensemble", quiet=quiet,
                                              nominal_results=nominal)
        except Exception as exc:  # the rest of the report stands
            ens = _unavailable("ensemble", "8. The claims across plausible vehicles "
                               "(ensemble)", f"{type(exc).__name__}: {exc}")
            ens["data"]["failed_runs"] = [f"ensemble: {type(exc).__name__}: {exc}"]
    doc = {
        "meta": {"generated_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                 "git": _git_rev(), "profiles": list(profiles), "vehicles": list(vehicles),
                 "jobs": int(jobs), "wall_s": None, "runs_wall_s": t_runs,
                 "verdict_values": list(rv.VERDICTS),
                 "labels": "'paper' = printed in the paper (ibev_msgs_py.paper); "
                           "'ours' = computed in this run"},
        "vehicles": {v: {k: s["data"] for k, s in secs.items()} for v, secs in
                     per_vehicle.items()},
        "runs": runs,
    }
    if ens is not None:
        doc["ensemble"] = ens["data"]
        doc["meta"]["ensemble_seed"] = ensemble.seed
    md = ["# IBEV paper reproduction report (generated)", "",
          f"Generated by `ibev-reproduce` at {doc['meta']['generated_utc']} (git "
          f"{doc['meta']['git']}), profiles {', '.join(profiles)}, "
          + (f"vehicles {', '.join(vehicles)}" if vehicles else "only the ensemble section "
             "(--only ensemble)") + ". Paper: R. Ristiana et al., "
          "IEEE Access 7 (2019), DOI 10.1109/ACCESS.2019.2941001. 'paper' marks a printed "
          "value, 'ours' a value computed in this run; no paper value is shown as ours. "
          "Verdicts: reproduced (within print precision), not reproduced, not reproducible "
          "as stated (a structural identity rules the printed value out), n/a (not "
          "available, with the reason); differences between our own numbers count only above "
          "a significance floor (1 % and 10 x the numerical floor measured by halving the "
          "plant's integration sub-step), below it: no measurable difference. Every section "
          "runs on each vehicle family: `molina_itb3` (the vehicle-plausible car, the default "
          "of the drive cycles) and `paper_fit` (fitted to the printed matrices, the paper's "
          "own tests; ibev_plant/MODELS.md). Machine-readable: reproduction.json. The rules: "
          "`ibev_energy/paper/verdict.py`.", ""]
    counts: Dict[str, Dict[str, Dict[str, int]]] = {}
    if per_vehicle:
        md += ["## Summary", ""] + summary_lines(per_vehicle, counts) + [""]
    doc["summary"] = {"verdict_counts": counts}
    keys = list(next(iter(per_vehicle.values())).keys()) if per_vehicle else []
    for key in keys:
        title = next((secs[key]["title"] for secs in per_vehicle.values()
                      if secs[key]["title"] != key), key)
        md += [f"## {title}", ""]
        for v, secs in per_vehicle.items():
            md += [f"### Vehicle `{v}`", ""]
            # one heading level down inside a vehicle
            md += [("#" + line) if line.startswith("### ") else line for line in secs[key]["md"]]
            md.append("")
    if ens is not None:
        md += [f"## {ens['title']}", ""] + ens["md"] + [""]
    failed = [k for k, r in results.items() if not r.ok]
    doc["meta"]["failed_runs"] = sorted(failed) + (
        ["ensemble/" + f for f in ens["data"].get("failed_runs", [])] if ens is not None
        else [])
    doc["meta"]["wall_s"] = time.perf_counter() - t0
    md += ["## Runs", "",
           f"{len(results)} runs, {len(failed)} failed"
           + (": " + "; ".join(f"{k}: {results[k].error}" for k in sorted(failed))
              if failed else "")
           + f". Wall time {doc['meta']['wall_s']:.0f} s (runs {t_runs:.0f} s)"
           + (f"; the ensemble's {ens['data'].get('n_runs', 0)} runs are in section 8"
              if ens is not None else "") + ".", ""]
    with open(os.path.join(out_dir, "report.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(md) + "\n")
    with open(os.path.join(out_dir, "reproduction.json"), "w", encoding="utf-8") as fh:
        json.dump(json_safe(doc), fh, indent=1, allow_nan=False)
    say(f"[ibev-reproduce] wrote {out_dir}/report.md, reproduction.json, figures/ "
        f"in {doc['meta']['wall_s']:.0f} s")
    return doc


def _ensemble_default_n() -> int:
    from ibev_energy.paper.ensemble import DEFAULT_N
    return DEFAULT_N


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="ibev-reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--profiles", default=",".join(PROFILES),
                    help="comma-separated subset of flat,nedc,wltp (default: all)")
    ap.add_argument("--vehicles", default=",".join(VEHICLES),
                    help="comma-separated vehicle families (default: "
                         + ",".join(VEHICLES) + ", side by side)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ens = ap.add_argument_group("ensemble: the claims across plausible vehicles")
    ens.add_argument("--ensemble", type=int, metavar="N", default=None, nargs="?",
                     const=_ensemble_default_n(),
                     help="also sample N vehicles within the plausible ranges of the assumed "
                          "values and report how often each claim holds (N default "
                          f"{_ensemble_default_n()})")
    ens.add_argument("--ensemble-seed", type=int, default=None,
                     help="seed of the sample (default 0, printed in the report)")
    ens.add_argument("--ensemble-method", default="lhs", help="lhs (default) or random")
    ens.add_argument("--ensemble-profiles", default=None,
                     help="profiles each sampled vehicle runs (default: --profiles)")
    ens.add_argument("--ensemble-vehicle", default=catalogue.DEFAULT_VEHICLE,
                     help="vehicle family sampled around (its files carry the ranges; "
                          f"default {catalogue.DEFAULT_VEHICLE})")
    ens.add_argument("--ensemble-params", default=None,
                     help="comma-separated parameters to sample (default: every ranged one)")
    ens.add_argument("--ensemble-range", action="append", default=[], metavar="NAME=LO:HI",
                     help="range of a parameter, replacing the file's (repeatable)")
    ens.add_argument("--ensemble-floor", default="nominal",
                     help="significance floor from the nominal vehicle's halved-sub-step runs "
                          "(nominal, default) or each vehicle's own (each: twice the runs)")
    ens.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                     help="run the ensemble on that Dask cluster (default: a LocalCluster "
                          "of --jobs workers)")
    ens.add_argument("--only", default=None, choices=("ensemble",),
                     help="only this section (no other runs)")
    return ap.parse_args(argv)


def ensemble_config(args: argparse.Namespace, profiles: Sequence[str]):
    """The :class:`ibev_energy.paper.ensemble.EnsembleConfig` of the options (None without
    ``--ensemble``); ``ValueError`` naming the option, the value and what is accepted."""
    from ibev_energy.paper import ensemble as E

    if args.ensemble is None:
        for opt in ("ensemble_seed", "ensemble_profiles", "ensemble_params", "scheduler"):
            if getattr(args, opt) is not None:
                raise ValueError(f"--{opt.replace('_', '-')}: given without --ensemble N")
        if args.ensemble_range:
            raise ValueError("--ensemble-range: given without --ensemble N")
        return None
    eprof = (profiles if args.ensemble_profiles is None else
             [p.strip() for p in args.ensemble_profiles.split(",") if p.strip()])
    names = (None if args.ensemble_params is None else
             tuple(n.strip() for n in args.ensemble_params.split(",") if n.strip()))
    return E.EnsembleConfig(
        n=args.ensemble, seed=E.DEFAULT_SEED if args.ensemble_seed is None else args.ensemble_seed,
        method=args.ensemble_method, profiles=tuple(eprof), vehicle=args.ensemble_vehicle,
        params=names, ranges=tuple(E.parse_range(r) for r in args.ensemble_range),
        floor=args.ensemble_floor, scheduler=args.scheduler, jobs=args.jobs)


def main(argv=None) -> int:
    """Exit 0 when every run succeeded, 1 when a run failed (the report is still written,
    its cells "not available"), 2 for a bad option."""
    args = parse_args(argv)
    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    vehicles = [v.strip() for v in args.vehicles.split(",") if v.strip()]
    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        ens = ensemble_config(args, profiles)
        doc = build_report(args.out, profiles=profiles, jobs=args.jobs, quiet=args.quiet,
                           vehicles=vehicles, ensemble=ens, only=args.only)
    except ValueError as exc:
        sys.stderr.write(f"ibev-reproduce: error: {exc}\n")
        return 2
    if doc["meta"]["failed_runs"]:
        failed = doc["meta"]["failed_runs"]
        shown = 5  # the rest are in the report (an ensemble can fail hundreds at once)
        sys.stderr.write(f"ibev-reproduce: {len(failed)} run(s) failed: "
                         + ", ".join(failed[:shown])
                         + (f" (and {len(failed) - shown} more: report.md)"
                            if len(failed) > shown else "") + "\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
