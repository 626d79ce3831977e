"""Section 4 of the report: the paper's claims, tested (``ibev-reproduce``); the ensemble
(:mod:`ibev_energy.paper.ensemble`) decides them on each sampled vehicle with the same
functions."""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence

import numpy as np

from ibev_energy.paper import verdict as rv
from ibev_energy.paper.floors import _floor_rel, _ours_value, numerical_floors
from ibev_energy.paper.report_text import INDICES, _section, fmt, md_table
from ibev_energy.paper.runs import SPEED_MODELS, JobResult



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


def section_claims(results: Dict[str, JobResult], profiles: Sequence[str],
                   floors: Optional[dict] = None) -> dict:
    """Section 4: the paper's three claims with our numbers, and the PI baseline."""
    from ibev_msgs_py import paper

    floors = floors if floors is not None else numerical_floors(results, profiles)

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
        "negative: it mixes SOC, volts and amperes). Significance: a claim holds (in size or "
        "direction) only when our percentage exceeds the floor of max(1 %, 10 x the largest "
        "relative numerical floor of the runs involved) - the numerical floor is the change "
        "when the plant's integration sub-step is halved; below it the verdict is *no "
        "measurable difference*.",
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
            fp = rv.floor_pct(_floor_rel(floors, profiles, first + second, j))
            v = rv.claim_verdict_measured(ours["all"], p_pct, fp)
            cons = paper_consistency(p_pct, from_tab, profiles) if from_tab else None
            entry["indices"][j] = {"paper_pct": p_pct, "ours_pct": ours,
                                   "paper_from_table2_pct": from_tab,
                                   "paper_consistent_with_its_table": cons, **v}
            rows.append([j + (" (vs paper J4 claim)" if j == "E4_Wh" else ""), fmt(p_pct, 4),
                         (f"{fmt(from_tab.get('all'), 4)} ({cons['verdict']})"
                          if from_tab else "-"),
                         ", ".join(f"{p}: {fmt(ours[p], 3)}" for p in profiles),
                         fmt(ours["all"], 3), fmt(fp, 3), v["verdict"]])
        data[cname] = entry
        md += [f"### {cname.replace('_', ' ')}: {', '.join(first)} vs {', '.join(second)}", ""]
        md += md_table(["index", "paper % less", "paper from its Table 2 (all; follows?)",
                        "ours % less per profile", "ours (all)", "floor [points]", "verdict"],
                       rows)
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
    v = rv.claim_verdict_measured(
        fr, float(paper.CLAIMS["flexible_vs_rigid_conclusion_pct"]),
        rv.floor_pct(_floor_rel(floors, profiles, SPEED_MODELS[2:], "E4_Wh")))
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
    v = rv.claim_verdict_measured(
        faster, float(paper.CLAIMS["soc_leadacid_faster_pct"]),
        rv.floor_pct(_floor_rel(floors, ["flat"], SPEED_MODELS[2:], "soc_change"))
        if "flat" in profiles else float("nan"))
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
