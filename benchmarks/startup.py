#!/usr/bin/env python3
"""Benchmark: what one ``ibev-sim`` run costs as a whole process, next to its simulation.

Run from the repository root::

    .venv/bin/python benchmarks/startup.py [--repeats 5] [--model IMK-1] [--cycle wltc3b]

Each round starts, in turn, ``python -c pass`` (the interpreter alone),
``ibev-sim --model M --cycle C --json`` (the whole run: imports, numba-cache load, the built
set-up from the set-up cache, the closed loop, the JSON) and the same with
``IBEV_SETUP_CACHE=0`` (linearization and design in the process, as on a first run). The
run's own ``wall_s`` (set-up and loop inside the process) comes from its JSON; the start-up
overhead is whole process minus that. Figures are medians over the rounds, with min and max;
the ratios are taken round by round. The set-up cache is a fresh temporary folder, filled by
the warm-up run. One more run under ``-X importtime`` lists the costliest imports
(cumulative), so a regression names its module.

Target: the whole process within 1.5 s of the run's own time on this machine.
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OVERHEAD_TARGET_S = 1.5


def _sim_command(model: str, cycle: str) -> list:
    script = Path(sys.executable).with_name("ibev-sim")
    if not script.exists():
        raise SystemExit(f"ibev-sim not found beside {sys.executable}; run "
                         "scripts/setup.sh, then .venv/bin/python benchmarks/startup.py")
    return [sys.executable, str(script), "--model", model, "--cycle", cycle, "--json"]


def _timed(cmd: list, timeout_s: float, env=None) -> tuple:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    wall_s = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {out.returncode}:\n{out.stderr[-2000:]}")
    return wall_s, out.stdout


def top_imports(cmd: list, n: int, timeout_s: float) -> list:
    """The ``n`` top-level imports with the largest cumulative time, as (module, ms)."""
    out = subprocess.run([cmd[0], "-X", "importtime", *cmd[1:]], capture_output=True,
                         text=True, timeout=timeout_s)
    rows = []
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line.split("|", 2)
        if not name.startswith("  ") and cum.strip().isdigit():  # top level only
            rows.append((name.strip(), int(cum) / 1000.0))
    rows.sort(key=lambda r: -r[1])
    return [{"module": m, "cumulative_ms": round(ms, 1)} for m, ms in rows[:n]]


def _stats(xs: list) -> dict:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (default 5)")
    ap.add_argument("--model", default="IMK-1")
    ap.add_argument("--cycle", default="wltc3b")
    ap.add_argument("--timeout-s", type=float, default=300.0,
                    help="bound on each process (default 300 s)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: accepted: 1 or more")

    sim = _sim_command(args.model, args.cycle)
    load_before = list(os.getloadavg())
    with tempfile.TemporaryDirectory(prefix="ibev-startup-") as cache:
        env = dict(os.environ, IBEV_CACHE_DIR=cache, IBEV_SETUP_CACHE="1")
        cold_env = dict(env, IBEV_SETUP_CACHE="0")
        _timed(sim, args.timeout_s, env)  # warm-up: file, numba and set-up caches; not counted
        interp_s, whole_s, run_s, ratio, cold_s, cold_run_s, vs_cold = [], [], [], [], [], [], []
        for i in range(args.repeats):
            interp_s.append(_timed([sys.executable, "-c", "pass"], args.timeout_s)[0])
            w, out = _timed(sim, args.timeout_s, env)
            r = float(json.loads(out)["wall_s"])
            c, out = _timed(sim, args.timeout_s, cold_env)
            cold_s.append(c)
            cold_run_s.append(float(json.loads(out)["wall_s"]))
            whole_s.append(w)
            run_s.append(r)
            ratio.append(w / r)
            vs_cold.append(w / c)
            print(f"round {i + 1}/{args.repeats}: whole process {w:.3f} s, run {r:.3f} s, "
                  f"without the set-up cache {c:.3f} s, interpreter {interp_s[-1]:.3f} s",
                  file=sys.stderr, flush=True)
    overhead_s = [w - r for w, r in zip(whole_s, run_s)]
    imports = top_imports(sim, 8, args.timeout_s)
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0

    print(f"ibev-sim --model {args.model} --cycle {args.cycle} --json, {args.repeats} rounds "
          f"(load average before {load_before[0]:.2f})")
    print(f"{'figure':34s} {'median':>8s} {'min':>8s} {'max':>8s}")
    for name, xs in (("whole process, s", whole_s), ("run (its JSON wall_s), s", run_s),
                     ("start-up overhead, s", overhead_s),
                     ("interpreter alone, s", interp_s), ("whole / run", ratio),
                     ("whole, no set-up cache, s", cold_s),
                     ("run, no set-up cache, s", cold_run_s),
                     ("whole / whole without cache", vs_cold)):
        s = _stats(xs)
        print(f"{name:34s} {s['median']:8.3f} {s['min']:8.3f} {s['max']:8.3f}")
    met = statistics.median(overhead_s) <= OVERHEAD_TARGET_S
    print(f"target: overhead <= {OVERHEAD_TARGET_S} s -> {'met' if met else 'NOT met'}")
    print(f"peak RSS of one child process: {peak_mib:.0f} MiB")
    print("costliest imports (cumulative, one run under -X importtime):")
    for row in imports:
        print(f"  {row['module']:40s} {row['cumulative_ms']:8.1f} ms")
    print(json.dumps({
        "model": args.model, "cycle": args.cycle, "repeats": args.repeats,
        "whole_process_s": _stats(whole_s), "run_s": _stats(run_s),
        "overhead_s": _stats(overhead_s), "interpreter_s": _stats(interp_s),
        "ratio_whole_vs_run": _stats(ratio), "whole_process_no_cache_s": _stats(cold_s),
        "run_no_cache_s": _stats(cold_run_s), "ratio_cache_vs_no_cache": _stats(vs_cold),
        "overhead_target_s": OVERHEAD_TARGET_S,
        "met": met, "peak_rss_mib": round(peak_mib, 1), "top_imports": imports,
        "load_avg_before": load_before,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
