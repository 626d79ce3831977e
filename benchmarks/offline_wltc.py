#!/usr/bin/env python3
"""Benchmark: the ibev-sim runner on WLTC class 3b at 100 Hz against FASTSim 3.1 on the same trace.

Run from the repository root (FASTSim is a benchmark-only dependency)::

    .venv/bin/pip install -r benchmarks/requirements.txt
    .venv/bin/python benchmarks/offline_wltc.py [--repeats 5]

What is timed (each the median of ``--repeats`` runs, after one untimed warm-up):

* ``ibev_imk1_s`` / ``ibev_imk3_s``: ``run_scenario(Scenario(model, cycle="wltc3b",
  estimator="kalman", controller="lqi", rate_hz=100), engine="fast")``, i.e. exactly what
  ``ibev-sim --model M --cycle wltc3b --estimator kalman --controller lqi`` (the paper's
  pair) runs after argument parsing: building plant, linearized design, LQI,
  Kalman filter and reference, then the 180,000-step fused closed loop. The loop alone is
  reported as ``*_loop_s``.
* ``fastsim_s``: ``SimDrive(veh, cyc)`` + ``run()`` (``walk()``, its deprecated alias, if
  ``run`` is missing) of FASTSim 3.1 (quasi-static, 1 Hz, Rust core) with the vehicle
  resource "2022 Tesla Model 3 RWD thrml.yaml" on a cycle built from the project's own
  WLTC 3b CSV (``ibev_profiles`` data).

Reported separately, not in the ratio: interpreter start (``python -c pass``), the imports
of ibev and of fastsim, and the first (compile / numba-cache load) run.

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

T_SCRIPT0 = time.perf_counter()

FASTSIM_VEHICLE = "2022 Tesla Model 3 RWD thrml.yaml"
TARGET_S = 2.0  # the "now" target for one WLTC run


def interpreter_start_s(repeats: int = 3) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def fastsim_cycle_csv(cycle) -> str:
    """FASTSim's CSV cycle format from an ibev_profiles Cycle (time_s, speed_mps)."""
    rows = ["time_seconds,speed_meters_per_second"]
    for t, v in zip(cycle.time_s, cycle.speed_mps):
        rows.append(f"{float(t)!r},{float(v)!r}")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per case (>= 5)")
    args = ap.parse_args(argv)
    if args.repeats < 5:
        ap.error(f"--repeats: {args.repeats}, accepted >= 5 (the medians need at least 5)")

    t_imp0 = time.perf_counter()
    from ibev_energy.offline import fastloop
    from ibev_energy.offline.runner import Scenario, build, run_scenario
    from ibev_profiles.cycles import load_cycle
    import ibev_plant.linearize  # noqa: F401  (import cost belongs to "imports", not the run)
    import ibev_controller.lqi  # noqa: F401
    import ibev_estimator  # noqa: F401
    ibev_import_s = time.perf_counter() - t_imp0

    t_imp0 = time.perf_counter()
    import fastsim
    fastsim_import_s = time.perf_counter() - t_imp0
    interp_s = interpreter_start_s()

    out = {"cycle": "wltc3b", "rate_hz": 100.0, "estimator": "kalman", "controller": "lqi",
           "repeats": args.repeats,
           "interpreter_start_s": interp_s, "ibev_import_s": ibev_import_s,
           "fastsim_import_s": fastsim_import_s, "numba": fastloop.K.HAVE_NUMBA}

    t0 = time.perf_counter()
    fastloop.warm_up()
    out["ibev_first_run_s"] = time.perf_counter() - t0  # numba compile or cache load

    for model in ("IMK-1", "IMK-3"):
        sc = Scenario(model=model, cycle="wltc3b", estimator="kalman", controller="lqi",
                      rate_hz=100.0)
        run_scenario(sc, engine="fast")  # warm-up: lazy imports inside build()
        walls, loops = [], []
        rep = None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = run_scenario(sc, engine="fast")
            walls.append(time.perf_counter() - t0)
            rep = res.report
            setup = build(sc)
            t1 = time.perf_counter()
            fastloop.run_setup(setup)
            loops.append(time.perf_counter() - t1)
        key = model.replace("-", "").lower()  # imk1 / imk3
        out[f"ibev_{key}_s"] = statistics.median(walls)
        out[f"ibev_{key}_loop_s"] = statistics.median(loops)
        out[f"ibev_{key}_steps"] = rep["steps"]
        out[f"ibev_{key}_distance_km"] = rep["distance_km"]
        out[f"ibev_{key}_E4_Wh"] = rep["E4_Wh"]
        out[f"ibev_{key}_Wh_per_km"] = rep["Wh_per_km"]
        out[f"ibev_{key}_engine"] = rep["engine"]
        print(f"ibev {model} WLTC 3b, 100 Hz, Kalman: run {out[f'ibev_{key}_s']:.3f} s "
              f"(loop {out[f'ibev_{key}_loop_s']:.3f} s, {rep['steps']} steps, "
              f"{rep['steps'] / out[f'ibev_{key}_loop_s'] / 1e6:.2f} M steps/s), "
              f"{1800.0 / out[f'ibev_{key}_s']:.0f}x real time; "
              f"{rep['distance_km']:.3f} km, E4 {rep['E4_Wh']:.1f} Wh, "
              f"{rep['Wh_per_km']:.1f} Wh/km")

    cyc = load_cycle("wltc3b")
    fs_cyc = fastsim.Cycle.from_str(fastsim_cycle_csv(cyc), "csv")
    veh = fastsim.Vehicle.from_resource(FASTSIM_VEHICLE)
    veh.set_save_interval(1)
    sd = fastsim.SimDrive(veh, fs_cyc)
    # FASTSim 3.1 names the whole-cycle simulation run(); walk() is its deprecated alias
    run = "run" if hasattr(sd, "run") else "walk"
    getattr(sd, run)()  # warm-up
    fs_walls = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sd = fastsim.SimDrive(veh, fs_cyc)
        getattr(sd, run)()
        fs_walls.append(time.perf_counter() - t0)
    out["fastsim_s"] = statistics.median(fs_walls)
    try:
        st = sd.to_dict()["veh"]["pt_type"]["BEV"]["res"]["state"]
        fs_kwh = st["energy_out_chemical_joules"] / 3.6e6
        out["fastsim_chemical_kWh"] = fs_kwh
        out["fastsim_Wh_per_km"] = fs_kwh * 1000.0 / cyc.stats()["distance_km"]
    except (KeyError, TypeError):  # pragma: no cover - result layout of another version
        out["fastsim_chemical_kWh"] = None
    print(f"FASTSim 3.1 ({FASTSIM_VEHICLE}) WLTC 3b, 1 Hz: {out['fastsim_s']:.4f} s"
          + (f", {out['fastsim_Wh_per_km']:.1f} Wh/km" if out.get("fastsim_chemical_kWh") else ""))

    for key in ("imk1", "imk3"):
        out[f"ratio_{key}"] = out[f"ibev_{key}_s"] / out["fastsim_s"]
        out[f"ratio_{key}_loop"] = out[f"ibev_{key}_loop_s"] / out["fastsim_s"]
        out[f"{key}_within_target_2s"] = out[f"ibev_{key}_s"] <= TARGET_S
    print(f"ratio ours / FASTSim: IMK-1 {out['ratio_imk1']:.1f} "
          f"(loop {out['ratio_imk1_loop']:.1f}), IMK-3 {out['ratio_imk3']:.1f} "
          f"(loop {out['ratio_imk3_loop']:.1f})")
    print(f"separately: interpreter start {interp_s:.3f} s, ibev imports {ibev_import_s:.3f} s, "
          f"fastsim import {fastsim_import_s:.3f} s, ibev first run (compile/cache) "
          f"{out['ibev_first_run_s']:.3f} s")
    out["script_s"] = time.perf_counter() - T_SCRIPT0
    # one WLTC run holds no per-step arrays (the energies are integrated in the loop), so the
    # peak is the interpreter, numpy/scipy/numba and FASTSim, not the trace length
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak RSS: {out['peak_rss_mb']:.0f} MiB")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
