#!/usr/bin/env python3
"""Benchmark: sweep throughput, serial against Dask (a LocalCluster and a separate cluster).

Run from the repository root::

    .venv/bin/python benchmarks/sweep_throughput.py            # 200 runs (several minutes)
    .venv/bin/python benchmarks/sweep_throughput.py --runs 10  # a smoke run

The sweep: ``--runs`` NEDC runs cycling through the six speed models (SMK-1, SMK-2,
IMK-1..4; Kalman filter, measurement noise, a seed per pass through the models). It is run
three ways, and each is timed from the first run submitted to the last result written:

* ``local``: ``ibev_energy.offline.sweep.run_sweep`` with ``--jobs`` local single-thread
  workers, in a fresh child process (this script with ``--local-round``), as an
  ``ibev-sim --sweep`` runs it: the sweep loads the compiled loop in that process, forks
  its workers from it and starts a scheduler, all inside the time. (Where forking is
  refused, ``run_sweep`` spawns a LocalCluster instead: then each worker's start and first
  load are inside. The JSON's ``local_workers`` says which ran.)
* ``serial``: ``run_scenario(sc, engine="fast")`` in a loop in this process, after one
  untimed warm-up (the compiled loop loaded);
* ``scheduler``: ``run_sweep`` against ``dask scheduler`` and ``--jobs`` ``dask worker``
  processes on 127.0.0.1 started beforehand (their start is outside the time: they are a
  service that outlives sweeps; their first compiled-loop load is inside).

The speed of a shared machine drifts by 10-30 % within minutes, more than the difference
being measured, so ``local`` and ``serial`` alternate for ``--rounds`` rounds (local, then
serial) and each round gives its own ratio; the headline ratio is the median of the rounds'
ratios, the times are the medians of the rounds' times. ``scheduler`` runs once, after.

Printed: runs/s of each and the ratio to serial, the peak RSS (VmHWM) of every worker, and
whether the three agree on every energy bit for bit. The last line is one JSON object.

The local workers' peak RSS is read by a watcher process (this script with
``--watch-children PID``) that polls the direct children of this process: a thread here
would make the sweep spawn its workers rather than fork them. A forked worker shares this
process's pages until it writes them, and VmHWM counts the shared pages too, so its figure
overstates what the worker adds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import select
import subprocess
import tempfile
import time
from pathlib import Path

SPEED_MODELS = ("SMK-1", "SMK-2", "IMK-1", "IMK-2", "IMK-3", "IMK-4")
START_TIMEOUT_S = 300.0
SWEEP_TIMEOUT_S = 3600.0


def scenarios(n):
    from ibev_energy.offline.runner import Scenario
    return [Scenario(model=SPEED_MODELS[i % len(SPEED_MODELS)], cycle="nedc",
                     estimator="kalman", controller="lqi", noise=True,
                     seed=i // len(SPEED_MODELS))
            for i in range(n)]


def peak_rss_mb(pid):
    """VmHWM of a live process, MB (None once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class WorkerWatch:
    """Peak RSS of this process's local sweep workers (its direct children), read by a
    watcher process (:func:`watch_children`) until :meth:`stop`; they are gone when
    ``run_sweep`` returns."""

    def __init__(self, period_s=0.2):
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--watch-children", str(os.getpid()),
             "--period-s", str(period_s)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        ready = self.proc.stdout.readline()  # psutil imported: the watch has begun
        if ready.strip() != "ready":
            self.proc.kill()
            self.proc.wait()
            raise RuntimeError(f"the worker watcher did not start (it said {ready!r})")

    def stop(self):
        """Peak RSS, MB, of every worker seen, in increasing order, and how they were made:
        ``"forked"``, ``"spawned"``, ``"forked and spawned"`` or ``"none seen"``."""
        out, _ = self.proc.communicate(timeout=START_TIMEOUT_S)  # its stdin ends: it stops
        seen = json.loads(out.strip().splitlines()[-1])
        kinds = sorted(set(seen["kind"].values()))
        return sorted(seen["peak_mb"].values()), " and ".join(kinds) or "none seen"


def watch_children(parent_pid, period_s):
    """The watcher process: every ``period_s`` the VmHWM of each direct child of
    ``parent_pid`` but itself and multiprocessing's resource tracker (forked workers carry
    the parent's command line, spawned ones ``spawn_main``), until its stdin ends; then one
    JSON line ``{"peak_mb": {pid: MB}, "kind": {pid: "forked" or "spawned"}}``."""
    import psutil
    parent = psutil.Process(parent_pid)
    me = os.getpid()
    peaks, kinds = {}, {}
    print("ready", flush=True)
    while True:
        readable, _, _ = select.select([sys.stdin], [], [], period_s)
        try:
            children = parent.children()
        except psutil.Error:  # the parent has gone
            break
        for child in children:
            try:
                cmd = " ".join(child.cmdline())
            except psutil.Error:
                continue
            if child.pid == me or "resource_tracker" in cmd:
                continue
            mb = peak_rss_mb(child.pid)
            if mb is not None:
                pid = str(child.pid)
                peaks[pid] = max(mb, peaks.get(pid, 0.0))
                kinds[pid] = "spawned" if "spawn_main" in cmd else "forked"
        if readable and not sys.stdin.read():
            break
    print(json.dumps({"peak_mb": peaks, "kind": kinds}), flush=True)


def energies(rows):
    return [(r.get("E4_Wh"), r.get("J1"), r.get("distance_km")) for r in rows]


def run_serial(scs):
    from ibev_energy.offline import fastloop
    from ibev_energy.offline.runner import run_scenario
    from ibev_msgs_py.jsonio import json_safe
    fastloop.warm_up()  # once per process; a no-op after the first round
    t0 = time.perf_counter()
    rows = [json_safe(run_scenario(sc, engine="fast").report) for sc in scs]
    return time.perf_counter() - t0, rows


def run_local(scs, jobs, out):
    from ibev_energy.offline.sweep import run_sweep
    watch = WorkerWatch()
    try:
        t0 = time.perf_counter()
        rows = run_sweep(scs, out, jobs=jobs, quiet=True, progress=False)
        took = time.perf_counter() - t0
    finally:
        peaks, kind = watch.stop()
    return took, rows, peaks, kind


def local_round(runs, jobs, out):
    """One ``local`` sweep in a fresh process (this script with ``--local-round``): a
    sweep process that has run a Dask client before would spawn its workers, not fork them.
    Returns what :func:`run_local` does, the rows reduced to their energies, and the number
    of failed runs."""
    proc = subprocess.run([sys.executable, __file__, "--runs", str(runs), "--jobs", str(jobs),
                           "--local-round", str(out)], capture_output=True, text=True,
                          timeout=SWEEP_TIMEOUT_S)
    if proc.returncode != 0:
        raise RuntimeError(f"local round exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return (res["took_s"], [tuple(e) for e in res["energies"]], res["peaks_mb"], res["kind"],
            res["failed"])


def median(xs):
    ys = sorted(xs)
    mid = len(ys) // 2
    return ys[mid] if len(ys) % 2 else 0.5 * (ys[mid - 1] + ys[mid])


def run_scheduler(scs, jobs, out, base):
    from distributed import Client
    from ibev_energy.offline.sweep import run_sweep
    from ibev_msgs_py import procs
    dask = Path(sys.executable).parent / "dask"
    sched_file = base / "scheduler.json"
    children = [procs.Child([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", sched_file],
                            log_dir=base / "logs", name="dask-scheduler", own_group=False)]
    try:
        t_end = time.monotonic() + START_TIMEOUT_S
        while not (sched_file.exists() and "address" in sched_file.read_text()):
            if time.monotonic() > t_end or not children[0].running():
                raise RuntimeError("dask scheduler did not start\n" + children[0].describe())
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for i in range(jobs):
            children.append(procs.Child(
                [dask, "worker", address, "--nthreads", "1", "--nworkers", "1", "--no-nanny",
                 "--no-dashboard", "--name", f"w{i}", "--local-directory", base / f"w{i}"],
                log_dir=base / "logs", name=f"dask-worker-{i}", own_group=False))
        with Client(address, timeout="120s") as client:
            client.wait_for_workers(jobs, timeout=START_TIMEOUT_S)
        t0 = time.perf_counter()
        rows = run_sweep(scs, out, scheduler=address, quiet=True, progress=False)
        took = time.perf_counter() - t0
        peaks = sorted(peak_rss_mb(c.pid) or 0.0 for c in children[1:])
        return took, rows, peaks
    finally:
        for c in reversed(children):
            c.stop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200, help="runs in the sweep (default 200)")
    ap.add_argument("--jobs", type=int, default=2, help="workers of both clusters (default 2)")
    ap.add_argument("--out", default=None, help="folder for the sweeps' outputs (default: "
                                                "a temporary one, removed)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating local and serial sweeps (default 3)")
    ap.add_argument("--local-round", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--watch-children", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--period-s", type=float, default=0.2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.watch_children is not None:
        watch_children(args.watch_children, args.period_s)
        return 0
    if args.runs < 1 or args.jobs < 1 or args.rounds < 1:
        ap.error(f"--runs {args.runs}, --jobs {args.jobs}, --rounds {args.rounds}: "
                 f"accepted integers >= 1")
    if args.local_round is not None:
        took, rows, peaks, kind = run_local(scenarios(args.runs), args.jobs,
                                            Path(args.local_round))
        print(json.dumps({"took_s": took, "energies": energies(rows), "peaks_mb": peaks,
                          "kind": kind,
                          "failed": sum(1 for r in rows if r.get("error"))}))
        return 0
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="ibev-sweep-bench-")
        base = Path(tmp.name)
    else:
        base = Path(args.out)
        base.mkdir(parents=True, exist_ok=True)
    try:
        scs = scenarios(args.runs)
        rounds = []  # (local_s, serial_s)
        serial_rows = local_energies = None
        local_rss, kinds, local_failed, equal = [], set(), 0, True
        for i in range(args.rounds):
            took, e_local, peaks, kind, failed = local_round(args.runs, args.jobs,
                                                             base / f"local{i}")
            local_rss, local_energies = peaks, e_local
            local_failed += failed
            kinds.add(kind)
            serial_s, serial_rows = run_serial(scs)
            equal = equal and e_local == energies(serial_rows)
            rounds.append((took, serial_s))
            print(f"  round {i + 1}/{args.rounds}: local {took:.1f} s, serial {serial_s:.1f} s"
                  f" ({serial_s / took:.2f} x)", flush=True)
        sched_s, sched_rows, sched_rss = run_scheduler(scs, args.jobs, base / "scheduler",
                                                       base / "cluster")
    finally:
        if tmp is not None:
            tmp.cleanup()
    n = len(scs)
    local_s = median([r[0] for r in rounds])
    serial_s = median([r[1] for r in rounds])
    local_kind = " and ".join(sorted(kinds))
    res = {
        "runs": n, "jobs": args.jobs, "cycle": "nedc", "models": list(SPEED_MODELS),
        "rounds": args.rounds,
        "serial_s": serial_s, "local_s": local_s, "scheduler_s": sched_s,
        "serial_runs_per_s": n / serial_s, "local_runs_per_s": n / local_s,
        "scheduler_runs_per_s": n / sched_s,
        "ratio_local_vs_serial": median([s_ / l_ for l_, s_ in rounds]),
        "ratio_scheduler_vs_serial": serial_s / sched_s,
        "serial_s_rounds": [r[1] for r in rounds], "local_s_rounds": [r[0] for r in rounds],
        "ratio_local_vs_serial_rounds": [s_ / l_ for l_, s_ in rounds],
        "local_workers": local_kind, "peak_rss_mb_local_workers": local_rss,
        "peak_rss_mb_scheduler_workers": sched_rss,
        "failed": {"serial": 0,
                   "local": local_failed,
                   "scheduler": sum(1 for r in sched_rows if r.get("error"))},
        "energies_equal": equal and local_energies == energies(sched_rows),
        "cpu_count": os.cpu_count(),
    }
    print(f"{n} NEDC runs, {args.jobs} workers (local workers {local_kind}); medians of "
          f"{args.rounds} round(s)")
    for name in ("serial", "local", "scheduler"):
        ratio = "" if name == "serial" else \
            f"  ({res[f'ratio_{name}_vs_serial']:.2f} x serial)"
        print(f"  {name:<9} {res[f'{name}_s']:8.1f} s  {res[f'{name}_runs_per_s']:6.2f} runs/s"
              f"{ratio}")
    print("  peak RSS per worker, MB: local " +
          ", ".join(f"{v:.0f}" for v in local_rss) + "; scheduler " +
          ", ".join(f"{v:.0f}" for v in sched_rss))
    print(f"  energies equal bit for bit: {res['energies_equal']}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
