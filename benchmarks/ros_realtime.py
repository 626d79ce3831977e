"""Realtime benchmark: sense-to-actuate latency of the simulated plant's loop on the wall clock.

For each mode (``scripts/run_cycle.sh --mode processes`` and ``--mode composed``) and each
rate, one ``run_cycle.sh --time-mode realtime`` run of a constant-speed cycle (30 km/h after
a ramp from rest over min(5 s, a quarter of the run)) of ``--duration-s`` seconds. The plant
measures, on the steady clock (``ibev_plant.latency``, its ``IBEV_LATENCY`` line in
run.log):

* latency: from publishing the sample of step k (``plant/joint_states``) to taking the
  command that answers it (stamped with step k's stamp): p50, p99, max;
* missed: steps whose command was not taken before the next sample was due (the plant's
  next tick on its grid), or never; ``missed_settled`` leaves out the first second;
* period jitter: p99 of |period - 1 / rate| of the published samples; lost periods (grid
  points at which the plant's timer, too late, published nothing).

A warm-up run (2 s, composed, the first rate; not reported) comes first, unless
``--no-warmup``: the first run of a checkout compiles the numba kernels (tens of seconds
inside the first callbacks), which is not what this measures.

Each run is in a process group of its own and is killed, group and all, past
``duration + --timeout-margin-s``; recorded with each run: the load average before and
after, the peak RSS of its largest process and the CPU time of all its processes.
``--gc off`` disables Python's cyclic garbage collector in every node process (a
``sitecustomize`` on PYTHONPATH), ``--executor single`` runs the nodes on rclpy's
SingleThreadedExecutor instead of the EventsExecutor: both to see what stands in the way
of higher rates.

The last line printed is one JSON object: ``{"composed": {"100": {"p50_ms", "p99_ms",
"max_ms", "missed", "steps", "period_jitter_ms", ...}, ...}, "processes": {...},
"highest_rate_without_miss": {...}, "target_100hz": {...}, "load_avg": ..., ...}``.

Usage::

    .venv/bin/python benchmarks/ros_realtime.py [--duration-s 60] [--rates 100,200,500,1000]
        [--modes processes,composed] [--gc on|off] [--executor events|single] [--no-warmup]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
MODES = ("processes", "composed")
#: Run-level figures copied from the plant's IBEV_LATENCY line into the JSON.
KEYS = ("p50_ms", "p99_ms", "max_ms", "missed", "steps", "period_jitter_ms", "missed_settled",
        "p99_settled_ms", "max_settled_ms", "first_missed_step", "last_missed_step",
        "stale_steps", "lost_periods", "period_jitter_max_ms", "tick_late_p50_ms",
        "tick_late_p99_ms", "tick_late_max_ms", "commands", "untimed", "pending")
#: Targets of the issue: at 100 Hz no miss and p99 below this, in both modes.
TARGET_100HZ_P99_MS = 2.0
GOAL_HZ = {"composed": 1000.0, "processes": 500.0}


def _csv_list(text: str, kind, name: str, accepted: str):
    try:
        out = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name} {text!r} is not accepted; accepted: "
                                         f"{accepted}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"{name} {text!r} is empty; accepted: {accepted}")
    return out


def _rates(text: str):
    rates = _csv_list(text, float, "--rates", "comma-separated rates in Hz, 1 to 10000")
    bad = [r for r in rates if not 1.0 <= r <= 10000.0]
    if bad:
        raise argparse.ArgumentTypeError(f"--rates {bad[0]:g} is not accepted; accepted: "
                                         "rates in Hz from 1 to 10000")
    return rates


def _modes(text: str):
    modes = _csv_list(text, str, "--modes", "processes, composed (comma-separated)")
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise argparse.ArgumentTypeError(f"--modes {bad[0]!r} is not accepted; accepted: "
                                         f"{', '.join(MODES)} (comma-separated)")
    return modes


def rate_key(rate_hz: float) -> str:
    """``100.0`` -> ``"100"`` (the JSON key of a rate)."""
    return f"{rate_hz:g}"


def write_cycle(path: Path, duration_s: float, speed_kmh: float) -> Path:
    """A constant-speed cycle CSV (``time_s,speed_kmh``): a ramp from rest, then held."""
    ramp_s = min(5.0, duration_s / 4.0)
    path.write_text(f"# ros_realtime: {speed_kmh:g} km/h after a {ramp_s:g} s ramp, "
                    f"{duration_s:g} s\ntime_s,speed_kmh\n0,0\n{ramp_s:g},{speed_kmh:g}\n"
                    f"{duration_s:g},{speed_kmh:g}\n")
    return path


def gc_off_dir(parent: Path) -> Path:
    """A folder with a ``sitecustomize.py`` that disables the cyclic GC at start-up."""
    d = parent / "gc_off"
    d.mkdir(exist_ok=True)
    (d / "sitecustomize.py").write_text(
        "# ros_realtime --gc off: no cyclic garbage collection in this process\n"
        "import gc\ngc.disable()\n")
    return d


def run_group(cmd, env, log_path: Path, timeout_s: float):
    """Run ``cmd`` in a process group of its own; (exit status, peak RSS MiB, CPU s, timed
    out).

    ``os.wait4`` gives the rusage of that child including the descendants it waited for
    (run_cycle.sh waits for every node): the peak RSS of the run's largest process and the
    CPU time (user + system) of all of them, start-up and report included. Past
    ``timeout_s`` the group gets SIGTERM (run_cycle.sh stops its nodes), SIGKILL 30 s
    later; whatever is left in the group when the child ends is killed too.
    """
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    done = threading.Event()
    timed_out = []

    def kill_group(sig):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def on_timeout():
        timed_out.append(True)
        kill_group(signal.SIGTERM)
        if not done.wait(30.0):
            kill_group(signal.SIGKILL)

    timer = threading.Timer(timeout_s, on_timeout)
    timer.daemon = True
    timer.start()
    try:
        _, status, usage = os.wait4(proc.pid, 0)
    except BaseException:  # interrupted: the run's group goes with this script
        kill_group(signal.SIGTERM)
        time.sleep(2.0)
        kill_group(signal.SIGKILL)
        raise
    finally:
        done.set()
        timer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    kill_group(signal.SIGKILL)  # nothing of the run outlives it
    cpu_s = usage.ru_utime + usage.ru_stime
    return proc.returncode, usage.ru_maxrss / 1024.0, cpu_s, bool(timed_out)


def run_one(mode: str, rate_hz: float, cycle: Path, out: Path, a, env) -> dict:
    """One realtime run: the plant's latency figures, load, RSS, or an ``error``."""
    from ibev_plant.latency import parse_lines
    cmd = ["bash", str(ROOT / "scripts/run_cycle.sh"), "--cycle", str(cycle), "--mode", mode,
           "--time-mode", "realtime", "--rate-hz", f"{rate_hz:g}", "--controller",
           a.controller, "--estimator", a.estimator, "--out", str(out)]
    timeout_s = a.duration_s + a.timeout_margin_s
    load_before = os.getloadavg()
    t0 = time.monotonic()
    rc, rss_mb, cpu_s, timed_out = run_group(cmd, env, out.parent / f"{out.name}.stdout",
                                             timeout_s)
    wall_s = time.monotonic() - t0
    res = {"rc": rc, "wall_s": round(wall_s, 1), "cpu_s": round(cpu_s, 1),
           "peak_rss_mb": round(rss_mb, 1),
           "load_avg_before": [round(x, 2) for x in load_before],
           "load_avg_after": [round(x, 2) for x in os.getloadavg()]}
    log = out / "run.log"
    lines = log.read_text(errors="replace").splitlines() if log.exists() else []
    try:
        found = parse_lines(lines)
    except ValueError as exc:
        found, res["error"] = [], str(exc)
    if found:
        res.update({k: found[-1].get(k) for k in KEYS})
    report = out / "report.json"
    if report.exists():
        try:
            doc = json.loads(report.read_text())
            res["monitor_missing_steps"] = doc.get("missing_steps")
        except (OSError, ValueError):
            pass
    if timed_out:
        res["error"] = f"timed out after {timeout_s:g} s (group killed)"
    elif not found and "error" not in res:
        res["error"] = f"no IBEV_LATENCY line in {log} (exit status {rc})"
    elif rc != 0:
        res["error"] = f"run_cycle.sh exited {rc} (see {log})"
    return res


def _fmt(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def print_table(results: dict) -> None:
    print(f"{'mode':<10} {'rate':>6} {'steps':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
          f"{'missed':>7} {'settled':>7} {'lost':>5} {'jit99 ms':>8} {'RSS MiB':>7} "
          f"{'load':>10}", flush=True)
    for mode, by_rate in results.items():
        for key, r in by_rate.items():
            if "steps" not in r:
                print(f"{mode:<10} {key:>6} error: {r.get('error')}", flush=True)
                continue
            load = f"{r['load_avg_before'][0]:.1f}/{r['load_avg_after'][0]:.1f}"
            print(f"{mode:<10} {key:>6} {r['steps']:>6} {_fmt(r['p50_ms']):>8} "
                  f"{_fmt(r['p99_ms']):>8} {_fmt(r['max_ms'], '.1f'):>8} {r['missed']:>7} "
                  f"{r['missed_settled']:>7} {r['lost_periods']:>5} "
                  f"{_fmt(r['period_jitter_ms']):>8} {r['peak_rss_mb']:>7.0f} {load:>10}"
                  + (f"  ({r['error']})" if "error" in r else ""), flush=True)


def summarise(results: dict, rates) -> dict:
    """Highest rate without a miss per mode, and the 100 Hz target."""
    best, target = {}, {}
    for mode, by_rate in results.items():
        ok = [r for r in rates if by_rate.get(rate_key(r), {}).get("missed") == 0
              and "error" not in by_rate[rate_key(r)]]
        best[mode] = max(ok) if ok else None
        r100 = by_rate.get(rate_key(100.0))
        if r100 is not None and "steps" in r100:
            target[mode] = {"missed": r100["missed"], "p99_ms": r100["p99_ms"],
                            "met": r100["missed"] == 0 and r100["p99_ms"] is not None
                            and r100["p99_ms"] < TARGET_100HZ_P99_MS}
    return {"highest_rate_without_miss": best, "target_100hz": target}


def _stopped(signum, frame):
    """SIGTERM: unwind like Ctrl-C, through :func:`run_group`, which stops the run's group."""
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="length of each run (s)")
    ap.add_argument("--rates", type=_rates, default=[100.0, 200.0, 500.0, 1000.0],
                    help="comma-separated rates (Hz)")
    ap.add_argument("--modes", type=_modes, default=list(MODES),
                    help="comma-separated: processes, composed")
    ap.add_argument("--speed-kmh", type=float, default=30.0, help="speed of the cycle")
    ap.add_argument("--controller", default="lqi_ff")
    ap.add_argument("--estimator", default="kalman_im")
    ap.add_argument("--gc", choices=("on", "off"), default="on",
                    help="off: no cyclic garbage collection in the node processes")
    ap.add_argument("--executor", choices=("events", "single"), default="events",
                    help="executor of the nodes (IBEV_EXECUTOR)")
    ap.add_argument("--timeout-margin-s", type=float, default=300.0,
                    help="a run is killed after its duration plus this (s)")
    ap.add_argument("--no-warmup", action="store_true",
                    help="skip the short warm-up run (numba kernels compiled or loaded)")
    ap.add_argument("--keep", default=None,
                    help="keep the run directories under this folder (default: removed)")
    a = ap.parse_args(argv)
    if not a.duration_s >= 1.0:
        ap.error(f"--duration-s {a.duration_s:g} is not accepted; accepted: >= 1 s")

    signal.signal(signal.SIGTERM, _stopped)
    # ROS_DOMAIN_ID: the caller's, else run_cycle.sh holds a free one per run
    env = dict(os.environ, IBEV_EXECUTOR=a.executor)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    results = {m: {} for m in a.modes}
    failed = 0
    with tempfile.TemporaryDirectory(prefix="ibev-realtime-") as tmp:
        base = Path(a.keep) if a.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        if a.gc == "off":
            env["PYTHONPATH"] = os.pathsep.join(
                [str(gc_off_dir(Path(tmp)))] + [p for p in [env.get("PYTHONPATH")] if p])
        cycle = write_cycle(Path(tmp) / f"const_{a.duration_s:g}s.csv", a.duration_s,
                            a.speed_kmh)
        if not a.no_warmup:
            warm = write_cycle(Path(tmp) / "warmup.csv", 2.0, a.speed_kmh)
            r = run_one("composed", a.rates[0], warm, Path(tmp) / "warmup", a, env)
            print(f"warm-up (composed, {rate_key(a.rates[0])} Hz, 2 s): "
                  f"{r.get('error', 'ok')}", flush=True)
        for mode in a.modes:
            for rate in a.rates:
                out = base / f"{mode}-{rate_key(rate)}hz"
                r = run_one(mode, rate, cycle, out, a, env)
                results[mode][rate_key(rate)] = r
                failed += "error" in r
                print(f"{mode} {rate_key(rate)} Hz: " + (
                    f"p50 {_fmt(r.get('p50_ms'))} ms, p99 {_fmt(r.get('p99_ms'))} ms, max "
                    f"{_fmt(r.get('max_ms'), '.1f')} ms, missed {r.get('missed')} of "
                    f"{r.get('steps')} ({r.get('missed_settled')} after the first s), "
                    f"jitter p99 {_fmt(r.get('period_jitter_ms'))} ms, lost periods "
                    f"{r.get('lost_periods')}; load {r['load_avg_before'][0]:.2f} -> "
                    f"{r['load_avg_after'][0]:.2f}" if "steps" in r else
                    f"error: {r['error']}"), flush=True)
    print_table(results)
    out = dict(results)
    out.update(summarise(results, a.rates))
    out.update({"duration_s": a.duration_s, "rates_hz": a.rates, "gc": a.gc,
                "executor": a.executor, "controller": a.controller, "estimator": a.estimator,
                "load_avg": [round(x, 2) for x in os.getloadavg()],
                "cpus": os.cpu_count(),
                "peak_rss_mb": max([r.get("peak_rss_mb", 0.0) for m in results.values()
                                    for r in m.values()] or [0.0]),
                "peak_rss_benchmark_mb": round(
                    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
                "failed_runs": failed})
    print(json.dumps(out))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
