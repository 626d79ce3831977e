"""Plots of a finished sweep: energy and drive quality against each swept parameter.

Read from the sweep's ``runs.jsonl`` (each line: the run's flat row and its full
``scenario``), so that the figures of any sweep folder can be drawn again, by
``ibev-sim --sweep`` at its end or by ``ibev-sweep-plots OUT``. One figure per swept
parameter, ``OUT/plots/<parameter>.png``: every run is a point (its value of the parameter
against :data:`METRICS`), coloured by another swept parameter (:func:`group_of`); a line
joins the mean of each colour's runs at each value (a bar per category). A parameter is
swept when the runs hold at least two values of it: a vehicle parameter (an override,
named as in the spec) or a scenario field of :data:`AXIS_FIELDS`. The seed is a replicate,
not a design choice: its spread shows in the points of every figure. Failed runs (an
``error``) and runs without a metric are left out and counted in the title.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

#: What each figure shows: (row column, axis label with units).
METRICS: Tuple[Tuple[str, str], ...] = (
    ("E4_Wh", "battery energy E4 (Wh)"),
    ("Wh_per_km", "consumption (Wh/km)"),
    ("speed_rmse_kmh", "speed RMSE (km/h)"),
    ("dq_band_outside_s", "outside the tolerance band (s)"),
)
#: Scenario fields that make a figure when the runs hold two values or more.
AXIS_FIELDS: Tuple[str, ...] = ("model", "plant", "cycle", "estimator", "controller", "noise",
                                "rate_hz", "r_ww", "r_vv", "grade_frac", "vehicle", "design",
                                "lqi_q_int", "lqi_r")
#: Most values of the parameter the points are coloured by (more: one colour).
MAX_GROUPS = 8
#: A numeric parameter whose positive values span this factor or more gets a log axis.
LOG_SPAN = 20.0
RUNS_FILE = "runs.jsonl"
PLOTS_DIR = "plots"


def read_runs(out_dir) -> List[Dict[str, Any]]:
    """The runs of ``out_dir/runs.jsonl``, reduced to what the figures need: the metrics,
    ``error``, the scenario fields of :data:`AXIS_FIELDS` and the vehicle overrides."""
    path = Path(out_dir) / RUNS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; accepted a sweep's output folder "
                                f"(it holds {RUNS_FILE})")
    runs = []
    with path.open("r", encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError as exc:
                raise ValueError(f"{path}:{n}: not a JSON line ({exc})") from None
            sc = row.get("scenario") or {}
            run = {m: row.get(m) for m, _ in METRICS}
            run["error"] = row.get("error") or ""
            run["axes"] = {k: sc.get(k, row.get(k)) for k in AXIS_FIELDS}
            run["axes"].update(sc.get("overrides") or {})
            runs.append(run)
    return runs


def swept(runs: Sequence[Dict[str, Any]]) -> List[str]:
    """The parameters the runs hold two values or more of: scenario fields in
    :data:`AXIS_FIELDS` order, then the vehicle overrides in the order first met."""
    names: List[str] = list(AXIS_FIELDS)
    for run in runs:
        for k in run["axes"]:
            if k not in names:
                names.append(k)
    out = []
    for k in names:
        seen = {json.dumps(run["axes"].get(k), sort_keys=True) for run in runs}
        if len(seen) >= 2:
            out.append(k)
    return out


def _number(x: Any) -> Optional[float]:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    return float(x) if math.isfinite(x) else None


def series(runs: Sequence[Dict[str, Any]], name: str, metric: str,
           where: Optional[Tuple[str, Any]] = None) -> Tuple[List[Any], List[float], int]:
    """``(x, y, left_out)``: the value of ``name`` and of ``metric`` of every run that has
    both and did not fail (and, with ``where=(param, value)``, has that value of
    ``param``), in run order, and how many of those runs were left out."""
    xs, ys, left = [], [], 0
    for run in runs:
        if where is not None and run["axes"].get(where[0]) != where[1]:
            continue
        x = run["axes"].get(name)
        y = _number(run.get(metric))
        if run["error"] or y is None or x is None:
            left += 1
            continue
        xs.append(x)
        ys.append(y)
    return xs, ys, left


def group_of(runs: Sequence[Dict[str, Any]], name: str) -> Optional[Tuple[str, List[Any]]]:
    """The swept parameter the points of ``name``'s figure are coloured by: the first other
    one with at most :data:`MAX_GROUPS` values (and those values, first met first)."""
    for other in swept(runs):
        if other == name:
            continue
        values: List[Any] = []
        for run in runs:
            v = run["axes"].get(other)
            if v not in values:
                values.append(v)
        if len(values) <= MAX_GROUPS:
            return other, values
    return None


def _positions(xs: Sequence[Any]) -> Tuple[List[float], Optional[List[str]]]:
    """Numeric values as they are; anything else by its first appearance (tick labels)."""
    if all(_number(x) is not None for x in xs):
        return [float(x) for x in xs], None
    labels: List[str] = []
    for x in xs:
        if str(x) not in labels:
            labels.append(str(x))
    return [float(labels.index(str(x))) for x in xs], labels


def _filename(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".png"


def plot_parameter(runs: Sequence[Dict[str, Any]], name: str, path) -> Path:
    """One figure: each of :data:`METRICS` against ``name``; written to ``path`` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10.0, 7.0), squeeze=False)
    group = group_of(runs, name)
    wheres: List[Optional[Tuple[str, Any]]] = \
        [None] if group is None else [(group[0], v) for v in group[1]]
    # categories by first appearance over all runs, so every group shares the ticks
    _, labels = _positions([run["axes"].get(name) for run in runs
                            if run["axes"].get(name) is not None])
    values = [] if labels is not None else \
        [float(run["axes"][name]) for run in runs if _number(run["axes"].get(name)) is not None]
    # weights and the like span decades: a log axis when all > 0 over LOG_SPAN or more
    log_x = bool(values) and min(values) > 0.0 and max(values) >= LOG_SPAN * min(values)
    left_total = 0
    for ax, (metric, label) in zip(axes.flat, METRICS):
        left_total = max(left_total, series(runs, name, metric)[2])
        drawn = False
        for g, where in enumerate(wheres):
            xs, ys, _ = series(runs, name, metric, where)
            if not xs:
                continue
            drawn = True
            if labels is None:
                pos = [float(x) for x in xs]
            else:  # side by side within a category
                shift = (g - 0.5 * (len(wheres) - 1)) * min(0.1, 0.6 / len(wheres))
                pos = [labels.index(str(x)) + shift for x in xs]
            tag = "all runs" if where is None else f"{where[0]} = {where[1]}"
            pts = ax.plot(pos, ys, "o", ms=3, alpha=0.5)[0]
            means: Dict[float, List[float]] = {}
            for p_, y in zip(pos, ys):
                means.setdefault(p_, []).append(y)
            mx = sorted(means)
            my = [sum(means[p_]) / len(means[p_]) for p_ in mx]
            # a line joins the means of a numeric parameter; categories get a bar each
            ax.plot(mx, my, "-" if labels is None else "_", ms=14, mew=2, lw=1.5,
                    color=pts.get_color(), label=f"{tag} (mean)")
        if not drawn:
            ax.text(0.5, 0.5, "no run has this value", ha="center", va="center",
                    transform=ax.transAxes, color="grey")
        if labels is not None:
            ax.set_xticks(range(len(labels)))
            ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
        elif log_x:
            ax.set_xscale("log")
        ax.set_ylabel(label)
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    shown = len(runs) - left_total
    note = f"; {left_total} run(s) left out (failed or without the value)" if left_total else ""
    fig.suptitle(f"{shown} of {len(runs)} runs against {name}{note}", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_plots(out_dir, names: Optional[Iterable[str]] = None,
                runs: Optional[Sequence[Dict[str, Any]]] = None) -> List[Path]:
    """Draw one figure per swept parameter of the sweep in ``out_dir`` (or of ``names``)
    into ``out_dir/plots/``; returns their paths (none when nothing varies). ``runs``:
    :func:`read_runs` of ``out_dir`` when already read."""
    runs = read_runs(out_dir) if runs is None else runs
    todo = swept(runs) if names is None else list(names)
    if not todo:
        return []
    folder = Path(out_dir) / PLOTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    return [plot_parameter(runs, name, folder / _filename(name)) for name in todo]


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="ibev-sweep-plots",
        description="Draw a finished sweep's figures: energy and drive quality against each "
                    "swept parameter (OUT/plots/<parameter>.png).")
    ap.add_argument("out", help="the sweep's output folder (holds runs.jsonl)")
    ap.add_argument("--params", default=None,
                    help="comma-separated parameters to draw (default: every swept one)")
    args = ap.parse_args(argv)
    try:
        runs = read_runs(args.out)
        names = swept(runs) if args.params is None else \
            [n.strip() for n in args.params.split(",") if n.strip()]
        known = set(AXIS_FIELDS) | {k for run in runs for k in run["axes"]}
        bad = [n for n in names if n not in known]
        if bad:
            sys.stderr.write(f"ibev-sweep-plots: error: --params {', '.join(bad)}: not a "
                             f"parameter of this sweep; accepted: {', '.join(sorted(known))}\n")
            return 2
        paths = write_plots(args.out, names, runs)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"ibev-sweep-plots: error: {exc}\n")
        return 2
    if not paths:
        print(f"{args.out}: no parameter takes two values or more in this sweep: no figure")
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
