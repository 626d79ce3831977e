"""``ibev-sim --sweep``: a grid of closed-loop runs over both cores, JSON lines + CSV table.

The grid is models x cycles x estimators x seeds (in that nesting order, seeds fastest);
every other setting is shared. Runs go to a pool of ``jobs`` worker processes (default 2,
the machine's cores); results are written in grid order as they arrive, so the output
files do not depend on scheduling. A run that fails is recorded with its error and the
sweep continues.

Outputs in ``out_dir``: ``runs.jsonl`` (one report object per line, plus the scenario
fields) and ``runs.csv`` (the same, one row per run, columns :data:`CSV_COLUMNS`).
"""

from __future__ import annotations

import csv
import itertools
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, replace
from typing import Any, Dict, Iterable, List, Optional, Sequence, TextIO, Tuple

from ibev_energy.runner import REPORT_KEYS, Scenario, run_scenario
from ibev_msgs_py import jsonio, provenance
from ibev_msgs_py.jsonio import json_safe  # noqa: F401 (re-exported)

CSV_COLUMNS = REPORT_KEYS + ("error",)


def dumps_report(report: Dict[str, Any]) -> str:
    """One report as a single strict-JSON line (key order kept)."""
    return jsonio.dumps(report, indent=None)


def grid(base: Scenario, models: Sequence[str], cycles: Sequence[str],
         estimators: Sequence[str], seeds: Sequence[int]) -> List[Scenario]:
    """The scenarios of a sweep, validated (a bad name fails before anything runs)."""
    for label, seq in (("models", models), ("cycles", cycles), ("estimators", estimators),
                       ("seeds", seeds)):
        if len(seq) == 0:
            raise ValueError(f"--{label}: empty list, accepted at least one value")
    out = []
    for m, c, e, s in itertools.product(models, cycles, estimators, seeds):
        out.append(replace(base, model=m, design_model=None, cycle=c, estimator=e, seed=int(s)))
    return out


def _worker(args: Tuple[int, Scenario, str]) -> Tuple[int, Dict[str, Any]]:
    idx, sc, engine = args
    try:
        rep = run_scenario(sc, engine=engine).report
        rep["error"] = ""
    except Exception as exc:  # recorded, the sweep goes on
        dm, pl = sc.resolved()
        rep = {k: None for k in REPORT_KEYS}
        rep.update(model=sc.model, design_model=dm, plant=pl, cycle=sc.cycle,
                   estimator=sc.estimator, controller=sc.controller, noise=sc.noise,
                   seed=sc.seed, rate_hz=sc.rate_hz, engine=engine)
        # the vehicle was not resolved: the hash covers the scenario alone
        rep.update(provenance.report_fields({"scenario": asdict(sc)}))
        rep["error"] = f"{type(exc).__name__}: {exc}"
    return idx, rep


def _warm(engine: str) -> None:
    """Compile the fast loop once in the parent so forked workers inherit it."""
    if engine == "fast":
        from ibev_energy import fastloop
        fastloop.warm_up()


def run_sweep(scenarios: Sequence[Scenario], out_dir, jobs: int = 2, engine: str = "fast",
              stream: Optional[TextIO] = None, quiet: bool = False) -> List[Dict[str, Any]]:
    """Run every scenario, write ``runs.jsonl`` and ``runs.csv`` in ``out_dir``.

    Parameters
    ----------
    scenarios : sequence of Scenario
    out_dir : path-like
        Created if missing.
    jobs : int
        Worker processes (>= 1); 1 runs in this process.
    engine : {"fast", "reference"}
    stream : text stream, optional
        Where one JSON line per finished run is also echoed (e.g. stdout), in grid order.
    quiet : bool
        No progress lines on stderr.

    Returns
    -------
    list of dict
        The reports in grid order (each with an ``error`` field, empty on success).
    """
    if int(jobs) < 1:
        raise ValueError(f"jobs: {jobs!r}, accepted an integer >= 1")
    os.makedirs(out_dir, exist_ok=True)
    jsonl_path = os.path.join(out_dir, "runs.jsonl")
    csv_path = os.path.join(out_dir, "runs.csv")
    total = len(scenarios)
    t0 = time.perf_counter()
    _warm(engine)
    tasks = [(i, sc, engine) for i, sc in enumerate(scenarios)]
    results: Dict[int, Dict[str, Any]] = {}
    next_out = 0
    ordered: List[Dict[str, Any]] = []
    with open(jsonl_path, "w", encoding="utf-8") as fj, \
            open(csv_path, "w", encoding="utf-8", newline="") as fc:
        writer = csv.DictWriter(fc, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
        writer.writeheader()

        def flush():
            nonlocal next_out
            while next_out in results:
                rep = results.pop(next_out)
                line = dumps_report(rep)
                fj.write(line + "\n")
                fj.flush()
                writer.writerow({k: ("" if rep.get(k) is None else rep.get(k))
                                 for k in CSV_COLUMNS})
                fc.flush()
                if stream is not None:
                    stream.write(line + "\n")
                    stream.flush()
                ordered.append(rep)
                next_out += 1

        def note(i, rep, done):
            if quiet:
                return
            status = "FAILED " + rep["error"] if rep.get("error") else \
                f"E4 {rep['E4_Wh']:.2f} Wh, {rep['wall_s']:.2f} s"
            sys.stderr.write(f"[ibev-sim] sweep {done}/{total} ({time.perf_counter() - t0:.1f} s): "
                             f"{scenarios[i].label()}: {status}\n")
            sys.stderr.flush()

        if int(jobs) == 1 or total == 1:
            it: Iterable = map(_worker, tasks)
            pool = None
        else:
            ctx = multiprocessing.get_context("fork")
            pool = ctx.Pool(processes=min(int(jobs), total))
            it = pool.imap_unordered(_worker, tasks)
        try:
            for done, (i, rep) in enumerate(it, start=1):
                results[i] = rep
                note(i, rep, done)
                flush()
        finally:
            if pool is not None:
                pool.close()
                pool.join()
    return ordered
