"""The local cluster of a sweep: workers forked from the warm sweep process, their energies
equal to serial runs bit for bit, the fallback to spawned workers when the process has a
thread, and no process left behind whichever way the sweep ends.

Each sweep runs in a fresh process (``tests/sweep_local_probe.py`` or ``ibev-sim``) in a
process group of its own; a test checks that group is empty once the sweep process has
ended. Deadlines are sized for a busy two-core machine; waits poll for a condition.
"""

import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from ibev_msgs_py import procs

pytestmark = pytest.mark.slow

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PROBE = HERE / "sweep_local_probe.py"
BIN = Path(sys.executable).parent
SWEEP_TIMEOUT_S = 600.0
#: Seconds for workers whose sweep process was killed to leave by themselves.
ORPHAN_TIMEOUT_S = 120.0


def _wait_for(cond, what, timeout_s, child=None):
    t_end = time.monotonic() + timeout_s
    while not cond():
        if child is not None:
            assert child.running(), f"{child.name} ended while waiting for {what}\n" \
                                    f"{child.describe()}"
        assert time.monotonic() < t_end, f"timeout after {timeout_s:g} s waiting for {what}" \
            + ("" if child is None else "\n" + child.describe())
        time.sleep(0.05)


def _ended(child, timeout_s=SWEEP_TIMEOUT_S):
    """Wait for ``child`` alone (not its group) and return its exit status."""
    return child.proc.wait(timeout=timeout_s)


def _probe(mode, tmp_path):
    """Run the probe in ``mode``; its JSON, its stderr and the pids left in its group."""
    child = procs.Child([sys.executable, PROBE, mode, tmp_path / "out"], cwd=ROOT,
                        log_dir=tmp_path / "logs", name=f"probe-{mode}")
    try:
        rc = _ended(child)
        left = procs.group_members(child.pid)
        assert rc == 0, child.describe()
        return json.loads(child.stdout.strip().splitlines()[-1]), child.stderr, left
    finally:
        child.stop()


def _probe_scenarios():
    sys.path.insert(0, str(HERE))
    try:
        import sweep_local_probe
    finally:
        sys.path.remove(str(HERE))
    return sweep_local_probe.scenarios()


def _assert_forked(res):
    workers = res["during"]
    assert len(workers) == 2, workers
    for w in workers:
        # forked: a child of the sweep process with its command line, no spawn_main
        assert w["ppid"] == res["pid"] and w["cmdline"] == res["cmdline"], w


def test_local_workers_are_forked_from_the_sweep_and_agree_bit_for_bit(tmp_path,
                                                                      sweep_checks):
    res, err, left = _probe("normal", tmp_path)
    assert res["error"] == "", err
    _assert_forked(res)
    assert "spawned, not forked" not in err, err
    assert res["after"] == [] and left == []
    serial = sweep_checks.serial_reports(_probe_scenarios())
    sweep_checks.assert_rows_equal_reports(res["rows"], serial)


def test_forked_workers_hold_the_compiled_loop_before_their_first_task(tmp_path):
    res, err, left = _probe("warm", tmp_path)
    assert res["notes"] == [], res["notes"]
    assert len(res["workers"]) == 2
    for w in res["workers"]:
        assert w["ppid"] == res["pid"], w
        assert w["compiled_loop_loaded"], w
        assert w["first_run_modules"] == ["ibev_energy.metrics.estimation_error",
                                          "ibev_energy.offline.trace"], w
    assert res["after"] == [] and left == []


def test_the_local_cluster_runs_without_dasks_frequent_timers(tmp_path):
    """Each wake-up of a worker's event loop takes the GIL from its run: a local cluster
    runs with ``LOCAL_CLUSTER_CONFIG`` (no stack sampling, the tick and the monitors at
    1-5 s, no HTTP routes), and the sweep process's own settings are Dask's again afterwards."""
    from ibev_energy.offline.sweep import LOCAL_CLUSTER_CONFIG
    res, err, left = _probe("warm", tmp_path)
    want = {k: v for k, v in LOCAL_CLUSTER_CONFIG.items()}
    assert len(res["workers"]) == 2
    for w in res["workers"]:
        t = w["timers"]
        assert t["config"] == want and t["profile"] is False, t
        # Dask's defaults: tick 20 ms, memory monitor 100 ms, system monitor 500 ms
        assert t["periodic_ms"]["tick"] == 1000, t
        assert t["periodic_ms"]["memory_monitor"] == 1000, t
        assert t["periodic_ms"]["monitor"] == 5000, t
        assert t["http_route_modules"] == [], t  # no HTTP routes imported before a task
    assert res["scheduler_timers"]["periodic_ms"]["tick"] == 1000, res["scheduler_timers"]
    assert res["scheduler_timers"]["http_route_modules"] == [], res["scheduler_timers"]
    # the counter-example: outside the cluster, Dask's own (frequent) settings
    after = res["config_after"]
    assert after["distributed.worker.profile.enabled"] is True, after
    assert after["distributed.admin.tick.interval"] == "20ms", after
    assert "distributed.http.health" in after["distributed.worker.http.routes"], after
    assert after != want
    assert res["after"] == [] and left == []


@pytest.mark.parametrize("mode,error", [("raise", "RuntimeError"),
                                        ("interrupt", "KeyboardInterrupt")])
def test_no_worker_outlives_a_sweep_that_stops_in_the_middle(tmp_path, mode, error):
    res, err, left = _probe(mode, tmp_path)
    assert res["error"] == error, err
    _assert_forked(res)
    assert res["after"] == [] and left == [], (res["after"], left)


def test_a_thread_at_fork_time_makes_the_sweep_spawn_its_workers_and_say_so(tmp_path,
                                                                            sweep_checks):
    res, err, left = _probe("thread", tmp_path)
    assert res["error"] == "", err
    assert ("local workers spawned, not forked: 1 thread(s) besides the main one run in "
            "this process (probe-thread); forking needs the main thread alone") in err, err
    spawned = [w for w in res["during"] if "spawn_main" in " ".join(w["cmdline"])]
    assert len(spawned) == 2, res["during"]
    assert res["after"] == [] and left == []
    serial = sweep_checks.serial_reports(_probe_scenarios())
    sweep_checks.assert_rows_equal_reports(res["rows"], serial)


NEDC_SPEC = """\
axes:
  seed: 0-{last}
base:
  model: IMK-1
  cycle: nedc
  estimator: none
  noise: true
"""


def _journal_lines(out):
    path = Path(out) / "journal.jsonl"
    return path.read_text().count("\n") if path.exists() else 0


def _sweep_child(tmp_path, runs, name):
    spec = tmp_path / "spec.yaml"
    spec.write_text(NEDC_SPEC.format(last=runs - 1))
    out = tmp_path / "out"
    child = procs.Child([BIN / "ibev-sim", "--sweep", "--spec", spec, "--out", out,
                         "--jobs", "2", "--batch-s", "0"], log_dir=tmp_path / "logs",
                        name=name, env=dict(os.environ, MPLBACKEND="Agg"))
    return child, out


def _forked_workers(child):
    import psutil
    parent = psutil.Process(child.pid)
    return [c for c in parent.children() if c.cmdline() == parent.cmdline()]


def test_ctrl_c_ends_the_sweep_and_its_forked_workers(tmp_path):
    child, out = _sweep_child(tmp_path, 12, "sweep-ctrl-c")
    try:
        _wait_for(lambda: _journal_lines(out) >= 1, "a finished run", SWEEP_TIMEOUT_S, child)
        assert len(_forked_workers(child)) == 2
        os.killpg(child.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        assert _ended(child) == 130, child.describe()
        assert procs.group_members(child.pid) == [], child.describe()
        assert "interrupted; finished runs are kept" in child.stderr
        # the workers ignored the signal: none died of it with a traceback
        assert "Traceback" not in child.stderr, child.describe()
    finally:
        child.stop()


def test_forked_workers_leave_by_themselves_when_the_sweep_is_killed(tmp_path):
    child, out = _sweep_child(tmp_path, 12, "sweep-killed")
    try:
        _wait_for(lambda: _journal_lines(out) >= 1, "a finished run", SWEEP_TIMEOUT_S, child)
        assert len(_forked_workers(child)) == 2
        os.kill(child.pid, signal.SIGKILL)  # the sweep alone: no clean-up runs
        _ended(child)
        _wait_for(lambda: procs.group_members(child.pid) == [],
                  "the orphaned workers to leave", ORPHAN_TIMEOUT_S)
    finally:
        child.stop()


def test_a_forked_worker_killed_mid_sweep_is_replaced_and_the_sweep_completes(tmp_path):
    child, out = _sweep_child(tmp_path, 12, "sweep-worker-killed")
    try:
        _wait_for(lambda: _journal_lines(out) >= 1, "a finished run", SWEEP_TIMEOUT_S, child)
        victim = _forked_workers(child)[0]
        victim.kill()
        done_before = _journal_lines(out)
        assert _ended(child) == 0, child.describe()
        assert procs.group_members(child.pid) == [], child.describe()
    finally:
        child.stop()
    assert done_before < 12, "the sweep ended before the kill; nothing was tested"
    assert (f"forked worker pid {victim.pid} ended (exit code -9); a spawned worker takes "
            f"its place") in child.stderr, child.describe()
    assert _journal_lines(out) == 12
    rows = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == list(range(12))
    assert all(r["error"] == "" for r in rows)
