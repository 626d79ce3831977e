"""Offline closed-loop runs: :func:`run_scenario` builds a scenario
(:mod:`ibev_energy.offline.scenario`) and runs it on one of two engines that give the same
report: ``engine="reference"`` (:mod:`ibev_energy.offline.reference_engine`, the plain Python
loop, the definition) and ``engine="fast"`` (:mod:`ibev_energy.offline.fastloop`, the same
kernels fused into one compiled loop; used by ``ibev-sim``). The names of
:mod:`ibev_energy.offline.scenario` are re-exported here.
"""

from __future__ import annotations

import time
from typing import Callable, Optional

from ibev_energy.offline.reference_engine import applied_duty, reference_loop  # noqa: F401
from ibev_energy.offline.scenario import (  # noqa: F401
    CONTROLLERS, DESIGN_SPEED_KMH, DESIGNS, ENGINES, ESTIMATORS, MODELS, REPORT_KEYS,
    STANDSTILL_MPS, RunResult, RunStats, Scenario, Setup, build, import_cores, make_controller,
    make_report, resolved_parameters, scenario_dict, scenario_fields, trace_columns,
    vehicle_params)
from ibev_msgs_py import catalogue


def run_scenario(scenario: Scenario, trace_path=None,
                 progress: Optional[Callable[[int, int], None]] = None,
                 engine: str = "reference", setup_cache: bool = False) -> RunResult:
    """Run one scenario and return its report.

    Parameters
    ----------
    scenario : Scenario
    trace_path : path-like, optional
        Write the per-step trace (:func:`trace_columns`) there, streamed.
    progress : callable(done_steps, total_steps), optional
        Called every few thousand steps (e.g. :class:`ibev_energy.offline.trace.Progress`).
    engine : {"reference", "fast"}
        ``reference``: the Python loop over the core objects (the definition);
        ``fast``: ``ibev_energy.offline.fastloop`` (same matrices and kernel, compiled).
    setup_cache : bool
        Take the built set-up from the disk cache (:mod:`ibev_energy.offline.setup_cache`)
        and store it there: a repeated run skips linearization and design (``ibev-sim``).
        The report is the same either way; ``wall_s`` then counts the cache's load.
    """
    from ibev_energy.offline.setup_cache import timed_setup

    catalogue.accepted("engine", engine, ENGINES)
    if engine == "fast":
        from ibev_energy.offline.fastloop import run_fast
        return run_fast(scenario, trace_path=trace_path, progress=progress,
                        setup_cache=setup_cache)
    setup, wall, _ = timed_setup(scenario, setup_cache)
    t0 = time.perf_counter()
    stats = reference_loop(setup, trace_path, progress)
    energy = dict(setup.plant.energy)
    stats.distance_m = energy["distance_m"]
    wall += time.perf_counter() - t0
    return RunResult(report=make_report(setup, energy, stats, wall, "reference"),
                     energy=energy, setup=setup)
