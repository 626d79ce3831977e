"""Helper of ``tests/test_sweep_local.py`` (not a test): one local sweep in a fresh process.

``python tests/sweep_local_probe.py MODE OUT_DIR`` runs :func:`scenarios` with
``run_sweep(jobs=2)`` and prints one JSON object: this process's pid and command line, its
child processes as seen at the first finished run (``during``) and after ``run_sweep``
left (``after``), the error it left with and the rows. MODE:

* ``normal``: the sweep runs to its end, with its progress bar (on stderr);
* ``raise`` / ``interrupt``: the second finished run raises RuntimeError / KeyboardInterrupt
  in this process (the sweep's main loop), as a bug or a Ctrl-C there would;
* ``thread``: a thread of this process runs while the sweep starts (so it must not fork);
* ``warm``: no sweep; ``sweep.connect`` starts the local cluster and each worker reports what
  it holds before its first task (:func:`worker_state`) and its timers (:func:`timers`);
  the JSON has ``workers``, ``notes``, ``scheduler_timers`` and ``config_after`` (this
  process's Dask settings once ``connect`` has left) then.
"""

import json
import sys
import threading

import psutil

from ibev_energy.offline import sweep
from ibev_energy.offline.runner import Scenario
from ibev_msgs_py import jsonio

MODES = ("normal", "raise", "interrupt", "thread", "warm")
#: Modules that only a run (not an import of the cores) brings in.
FIRST_RUN_MODULES = ("ibev_energy.metrics.estimation_error", "ibev_energy.offline.trace")


def scenarios():
    """Eight flat runs (0.1-0.3 s each): two models, two estimators, two noise seeds."""
    return [Scenario(model=m, cycle="flat", estimator=e, noise=True, seed=s)
            for m in ("IMK-1", "SMK-1") for e in ("kalman", "none") for s in (0, 1)]


def children():
    """Every live descendant of this process: pid, parent pid and command line."""
    out = []
    for c in psutil.Process().children(recursive=True):
        try:
            out.append({"pid": c.pid, "ppid": c.ppid(), "cmdline": c.cmdline()})
        except psutil.Error:  # gone meanwhile
            pass
    return out


def worker_state():
    """On a worker: its pid and parent's, whether the compiled loop is loaded and the
    modules of a first run imported."""
    import os
    from ibev_energy.offline import fastloop
    return {"pid": os.getpid(), "ppid": os.getppid(),
            "compiled_loop_loaded": fastloop._LOADED,
            "first_run_modules": [m for m in FIRST_RUN_MODULES if m in sys.modules]}


def timers(server) -> dict:
    """A Dask server's periodic callbacks (ms) and, for a worker, whether it samples its
    stacks (the profile) and the Dask settings it runs with."""
    import dask
    out = {"periodic_ms": {k: v.callback_time for k, v in server.periodic_callbacks.items()},
           "http_route_modules": sorted(m for m in sys.modules
                                        if m.startswith("distributed.http.")
                                        and m.split(".")[-1] in ("prometheus", "health"))}
    if hasattr(server, "profile_recent"):
        out["profile"] = bool(dask.config.get("distributed.worker.profile.enabled"))
        out["config"] = {k: dask.config.get(k) for k in sweep.LOCAL_CLUSTER_CONFIG}
    return out


def warm() -> int:
    import dask
    notes = []
    with sweep.connect(None, 2, notes.append) as (client, _):
        workers = list(client.run(worker_state).values())
        for w, t in zip(workers, client.run(lambda dask_worker: timers(dask_worker)).values()):
            w["timers"] = t
        sched = client.run_on_scheduler(lambda dask_scheduler: timers(dask_scheduler))
    print(jsonio.dumps({"pid": psutil.Process().pid, "notes": notes, "workers": workers,
                        "scheduler_timers": sched, "after": children(),
                        "config_after": {k: dask.config.get(k)
                                         for k in sweep.LOCAL_CLUSTER_CONFIG}},
                       indent=None))
    return 0


def main(mode: str, out_dir: str) -> int:
    if mode not in MODES:
        raise SystemExit(f"mode: {mode!r}, accepted one of {', '.join(MODES)}")
    if mode == "warm":
        return warm()
    seen = {}
    real_append = sweep.Journal.append

    def append(self, record):
        seen["appended"] = seen.get("appended", 0) + 1
        if seen["appended"] == 1:
            seen["during"] = children()
        elif mode == "raise":
            raise RuntimeError("a bug in the middle of the sweep")
        elif mode == "interrupt":
            raise KeyboardInterrupt
        real_append(self, record)

    sweep.Journal.append = append  # this process only: the workers never journal
    release = threading.Event()
    other = threading.Thread(target=release.wait, name="probe-thread", daemon=True)
    if mode == "thread":
        other.start()
    rows, error = [], ""
    try:
        rows = sweep.run_sweep(scenarios(), out_dir, jobs=2, batch_s=0.0,
                               progress=mode == "normal")
    except (Exception, KeyboardInterrupt) as exc:
        error = type(exc).__name__
    finally:
        release.set()
    if other.is_alive():
        other.join()
    print(jsonio.dumps({"pid": psutil.Process().pid, "cmdline": psutil.Process().cmdline(),
                        "during": seen.get("during", []), "after": children(),
                        "error": error, "rows": rows}, indent=None))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
