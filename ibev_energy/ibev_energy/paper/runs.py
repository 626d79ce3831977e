"""The closed-loop runs behind Tables 2-3, the claims and the figures of the report.

Every run is one ``ibev_energy.offline.runner.Scenario`` executed by ``run_scenario`` in a pool of
worker processes (two by default: the machine's cores). A worker returns plain data only
(the report dict, a few derived figures, and a decimated trace for the figures), so the
parent never needs the plant objects. A run that fails is returned with its error; the
report then says "not available: <error>" for that cell.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from ibev_msgs_py import catalogue

#: Report profile name -> cycle names tried in order with ``ibev_profiles.cycles.load_cycle``.
#: The paper says "WLTP (1800 s)" without the class; class 3b is the regulation cycle for
#: cars of this power-to-mass ratio with v_max >= 120 km/h (peers-and-data.md).
CYCLE_CANDIDATES = {"flat": ("flat",), "nedc": ("nedc",), "wltp": ("wltc3b", "wltp", "wltc3")}
PROFILES = ("flat", "nedc", "wltp")
SPEED_MODELS = catalogue.SPEED_MODELS
#: The vehicle families every section runs on, side by side: the vehicle-plausible car and
#: the set fitted to the printed matrices.
VEHICLES = (catalogue.DEFAULT_VEHICLE, catalogue.PAPER_FIT_VEHICLE)
#: Numerical floor: each of these runs again with the plant's integration sub-step halved
#: (the control period, which would change the loop, stays).
FLOOR_PROFILES = PROFILES

#: Table 3 cases of Section V.B on IMK-1, flat profile. ``paper_key`` is the TABLE3 row.
TABLE3_CASES = (
    # key, estimator, noise, paper_key, label
    ("case-1", "none", True, "case-1", "LQI without observer (true state), noise on y"),
    ("case-2", "luenberger4", False, "case-2", "LQI with 4th-order observer"),
    ("case-2-noise", "luenberger4", True, "case-2-noise", "LQI with 4th-order observer, noise"),
    ("case-3", "luenberger5", False, None, "LQI with 5th-order observer"),
    ("case-3-noise", "luenberger5", True, None, "LQI with 5th-order observer, noise"),
    ("case-4-noise", "kalman", True, "case-4", "LQI with Kalman filter, noise"),
)

#: Trace columns kept for the figures (decimated).
FIG_COLUMNS = ("t_s", "ref_speed_mps", "speed_mps", "y", "r_output", "u_c", "v_b_v",
               "i_b_a", "soc_frac", "i_m_a")
#: Samples kept per figure trace.
FIG_SAMPLES = 1500


@dataclass(frozen=True)
class Job:
    """One run: a key for the report, the scenario fields, and whether to keep a trace."""

    key: str
    fields: Dict[str, Any]
    trace: bool = False
    group: str = ""


@dataclass
class JobResult:
    key: str
    group: str
    fields: Dict[str, Any]
    ok: bool
    report: Dict[str, Any] = field(default_factory=dict)
    derived: Dict[str, Any] = field(default_factory=dict)
    trace: Optional[Dict[str, list]] = None
    error: str = ""
    wall_s: float = 0.0


def resolve_cycle(profile: str) -> str:
    """The cycle name ``load_cycle`` knows for a report profile (first that loads)."""
    from ibev_profiles.cycles import load_cycle

    last = None
    for name in CYCLE_CANDIDATES.get(profile, (profile,)):
        try:
            load_cycle(name)
            return name
        except Exception as exc:  # try the next spelling
            last = exc
    raise ValueError(f"profile {profile!r}: no cycle among {CYCLE_CANDIDATES.get(profile)} "
                     f"loads ({last})")


def vehicle_fields(vehicle: str, model: str, halve_substep: bool = False) -> Dict[str, Any]:
    """Scenario fields of a run of design ``model`` on vehicle family ``vehicle``: the
    member of its plant's chemistry as a file, and for a floor run the plant's RK4
    sub-steps halved (overrides)."""
    from ibev_plant.params import load_params, vehicle_path

    path = vehicle_path(vehicle, catalogue.plant_of(model))
    out: Dict[str, Any] = {"vehicle": str(path)}
    if halve_substep:
        ip = load_params(path).integration
        out["overrides"] = (("integration.substep_flexible_s", ip.substep_flexible_s / 2.0),
                            ("integration.substep_rigid_s", ip.substep_rigid_s / 2.0))
    return out


def job_key(vehicle: str, key: str) -> str:
    """A run's key in the results: ``<vehicle family>/<run>`` (``paper_fit/t2/flat/IMK-1``)."""
    return f"{vehicle}/{key}"


def plan(profiles: Sequence[str], vehicles: Sequence[str] = VEHICLES,
         floor_profiles: Sequence[str] = FLOOR_PROFILES) -> List[Job]:
    """Every run of the report for the given profiles and vehicles (Table 2, PI baseline,
    Table 3, and the Table 2 runs of ``floor_profiles`` with the sub-step halved)."""
    jobs: List[Job] = []
    for veh in vehicles:
        catalogue.accepted("vehicle", veh, catalogue.VEHICLE_FAMILIES)
        for prof in profiles:
            for m in SPEED_MODELS:
                base = dict(model=m, profile=prof, estimator="none", controller="lqi",
                            noise=False, seed=0)
                jobs.append(Job(job_key(veh, f"t2/{prof}/{m}"),
                                dict(base, **vehicle_fields(veh, m)),
                                trace=(prof == "flat"), group="table2"))
                if prof in floor_profiles:
                    jobs.append(Job(job_key(veh, f"floor/{prof}/{m}"),
                                    dict(base, **vehicle_fields(veh, m, halve_substep=True)),
                                    trace=(prof == "flat"), group="floor"))
            jobs.append(Job(job_key(veh, f"pi/{prof}/IMK-1"),
                            dict(model="IMK-1", profile=prof, estimator="none",
                                 controller="pi", noise=False, seed=0,
                                 **vehicle_fields(veh, "IMK-1")),
                            trace=(prof == "flat"), group="pi"))
        if "flat" in profiles:
            for key, est, noise, _pk, _lab in TABLE3_CASES:
                jobs.append(Job(job_key(veh, f"t3/{key}"),
                                dict(model="IMK-1", profile="flat", estimator=est,
                                     controller="lqi", noise=noise, seed=0,
                                     **vehicle_fields(veh, "IMK-1")),
                                trace=True, group="table3"))
    # Longest first, so two workers finish together.
    weight = {"wltp": 3, "nedc": 2, "flat": 1}
    jobs.sort(key=lambda j: -weight.get(j.fields["profile"], 1))
    return jobs


def _engine() -> str:
    try:
        from ibev_energy.offline import fastloop  # noqa: F401
        return "fast"
    except Exception:
        return "reference"


def _decimate(tr: Dict[str, np.ndarray], n_keep: int) -> Dict[str, list]:
    n = len(tr["t_s"])
    step = max(1, int(math.ceil(n / n_keep)))
    keep = [c for c in tr if c in FIG_COLUMNS or c.startswith("xhat_")]
    return {c: np.asarray(tr[c][::step], dtype=float).tolist() for c in keep}


def run_job(job: Job, engine: Optional[str] = None) -> JobResult:
    """Execute one job (in a worker); never raises."""
    t0 = time.perf_counter()
    try:
        from ibev_energy.offline.runner import Scenario, run_scenario
        from ibev_energy.offline.trace import read_trace

        f = dict(job.fields)
        cycle = resolve_cycle(f.pop("profile"))
        sc = Scenario(cycle=cycle, **f)
        eng = engine or _engine()
        tmp = None
        if job.trace:
            fd, tmp = tempfile.mkstemp(prefix="ibev_repro_", suffix=".csv")
            os.close(fd)
        try:
            try:
                res = run_scenario(sc, trace_path=tmp, engine=eng)
                eng_note = eng
            except Exception as exc:
                if eng != "fast":
                    raise
                # The reference loop is the definition; use it when the fused loop fails.
                res = run_scenario(sc, trace_path=tmp, engine="reference")
                eng_note = f"reference (fast failed: {type(exc).__name__}: {exc})"
            derived: Dict[str, Any] = {"cycle": cycle, "engine": eng_note,
                                       "speed_to_output": float(res.setup.speed_to_output),
                                       "design_states": list(res.setup.lin.state_names),
                                       "excluded": [s for s, _ in getattr(res.setup.design,
                                                                          "excluded", ())]}
            trace = None
            if tmp is not None:
                tr = read_trace(tmp)
                trace = _decimate(tr, FIG_SAMPLES)
                derived["settling_time_s"] = settling_time(tr["t_s"], tr["speed_mps"],
                                                           tr["ref_speed_mps"][-1])
                # the paper's statements are about the motor speed (the output y)
                derived["settling_motor_s"] = settling_time(tr["t_s"], tr["y"],
                                                            tr["r_output"][-1])
                derived["horizon_s"] = float(tr["t_s"][-1])
                if "i_m_a" in tr:
                    derived["i_m_peak_a"] = float(np.max(tr["i_m_a"]))
                derived["i_max_a"] = float(res.setup.params_plant.motor.i_max_a)
                om_col = next((c for c in tr if c.startswith("xhat_omega_m")), None)
                if om_col is not None:
                    # True omega_m from the true vehicle speed (rigid shaft: omega_m = n v / r_w).
                    err = tr[om_col] - derived["speed_to_output"] * tr["speed_mps"]
                    derived["est_err_omega_m_rms_radps"] = float(np.sqrt(np.mean(err * err)))
                    trace["est_err_omega_m_radps"] = err[:: max(1, int(math.ceil(
                        len(err) / FIG_SAMPLES)))].tolist()
        finally:
            if tmp is not None and os.path.exists(tmp):
                os.remove(tmp)
        return JobResult(job.key, job.group, job.fields, True, dict(res.report), derived, trace,
                         wall_s=time.perf_counter() - t0)
    except Exception as exc:  # reported per cell, the report goes on
        return JobResult(job.key, job.group, job.fields, False,
                         error=f"{type(exc).__name__}: {exc}", wall_s=time.perf_counter() - t0)


def settling_time(t_s, y, target, band: float = 0.02, hold_s: float = 1.0) -> Optional[float]:
    """First time after which ``y`` stays within ``band * |target|`` of ``target``.

    None when it never does, or does only during the last ``hold_s`` seconds of the run
    (too short to call it settled).
    """
    t = np.asarray(t_s, dtype=float)
    e = np.abs(np.asarray(y, dtype=float) - float(target))
    tol = band * abs(float(target))
    outside = np.nonzero(e > tol)[0]
    if outside.size == 0:
        return float(t[0])
    k = int(outside[-1]) + 1
    if k >= t.size or t[-1] - t[k] < hold_s:
        return None
    return float(t[k])


def _run_job_star(args):
    return run_job(*args)


def run_all(jobs: Sequence[Job], n_workers: int = 2,
            progress: Optional[Callable[[str], None]] = None) -> Dict[str, JobResult]:
    """Run every job on ``n_workers`` processes; returns results by key."""
    if int(n_workers) < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {n_workers!r}")
    eng = _engine()
    if eng == "fast":
        try:
            from ibev_energy.offline import fastloop
            if hasattr(fastloop, "warm_up"):
                fastloop.warm_up()  # compile once before forking
        except Exception:
            eng = "reference"
    out: Dict[str, JobResult] = {}
    t0 = time.perf_counter()
    total = len(jobs)
    args = [(j, eng) for j in jobs]
    if n_workers == 1 or total <= 1:
        it = map(_run_job_star, args)
        pool = None
    else:
        ctx = multiprocessing.get_context("fork" if sys.platform != "win32" else "spawn")
        pool = ctx.Pool(processes=int(n_workers))
        it = pool.imap_unordered(_run_job_star, args)
    try:
        for res in it:
            out[res.key] = res
            if progress is not None:
                state = "ok" if res.ok else f"FAILED ({res.error})"
                progress(f"[ibev-reproduce] run {len(out)}/{total} {res.key}: {state} "
                         f"{res.wall_s:.1f} s (elapsed {time.perf_counter() - t0:.0f} s)")
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return out
