"""The ROS benchmarks run and print what their docstrings promise (a smoke test with few
steps: the figures themselves are the benchmarks' business, not a timed test's), and a
benchmark that is stopped, or stops its children, leaves no process behind."""

import json
import os
import signal
import sys
import time
import uuid
from pathlib import Path

import pytest

from ibev_msgs_py import procs

pytestmark = [pytest.mark.ros, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[1]


def _run(args, ros_env, timeout_s=600.0):
    out = procs.run([sys.executable, *args], timeout_s, cwd=ROOT, env=ros_env())
    assert out.returncode == 0, out.describe()
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("mode", ["composed", "processes"])
def test_contract_floor_runs_its_steps(mode, ros_env):
    res = _run(["benchmarks/ros_floor.py", "--steps", "60", "--mode", mode], ros_env)
    assert res["mode"] == mode and res["steps"] == 60
    assert 0.0 < res["per_step_ms"] < 1000.0


def test_ros_loop_bounds_json_has_the_issue_keys(ros_env):
    res = _run(["benchmarks/ros_loop.py", "--skip-runs", "--trips", "40", "--floor-steps", "40"],
               ros_env)
    for mode in ("composed", "processes"):
        assert res[f"ring_{mode}_s"] > 0 and res[f"floor_{mode}_s"] > 0
        assert len(res[f"ring_{mode}_step_ms_rounds"]) == 3  # before, between, after
        assert res[f"floor_over_ring_{mode}"] == pytest.approx(
            res[f"floor_{mode}_s"] / res[f"ring_{mode}_s"])


def test_ros_realtime_json_has_the_issue_keys(ros_env):
    """A 2 s realtime run at 100 Hz, composed: the plant's latency line reaches the JSON."""
    res = _run(["benchmarks/ros_realtime.py", "--duration-s", "2", "--rates", "100",
                "--modes", "composed", "--no-warmup", "--timeout-margin-s", "240"], ros_env)
    r = res["composed"]["100"]
    assert "error" not in r, r
    for key in ("p50_ms", "p99_ms", "max_ms", "missed", "steps", "period_jitter_ms"):
        assert key in r, key
    assert r["steps"] == 200 and 0 <= r["missed"] <= r["steps"]
    assert 0.0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
    assert r["period_jitter_ms"] >= 0.0 and len(r["load_avg_before"]) == 3
    assert "composed" in res["highest_rate_without_miss"] and "processes" not in res
    assert res["target_100hz"]["composed"]["met"] in (True, False)


def _marked_env(ros_env):
    """The run's environment with a marker of its own, to find every process it started."""
    marker = uuid.uuid4().hex
    return dict(ros_env(), IBEV_SURVIVOR_MARK=marker), marker


def test_a_benchmark_that_times_out_stops_every_child(ros_env):
    """The floor's timed stand-in cannot finish 10^7 steps in 8 s: the benchmark fails
    naming the timeout, with each child's status and log, and no stand-in is left."""
    env, marker = _marked_env(ros_env)
    out = procs.run([sys.executable, "benchmarks/ros_floor.py", "--mode", "processes",
                     "--steps", "10000000", "--timeout-s", "8"], 300.0, cwd=ROOT, env=env)
    assert out.returncode != 0
    assert "did not end within 8 s" in out.stderr, out.describe()
    assert "child4-plant" in out.stderr and "child0-monitor" in out.stderr
    assert procs.processes_with_env("IBEV_SURVIVOR_MARK", marker) == {}


def _has_dds(pid):
    """The process has loaded the ROS middleware (its node exists, DDS is up)."""
    try:
        return "librmw_fastrtps" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _floor_with_children_up(env, marker):
    """A processes-mode floor that runs far longer than any test, once its five stand-ins
    run their nodes (six marked processes with the benchmark, each child with DDS up)."""
    child = procs.Child([sys.executable, "benchmarks/ros_floor.py", "--mode", "processes",
                         "--steps", "100000000"], cwd=ROOT, env=env)
    t_end = time.monotonic() + 300.0
    while True:
        marked = procs.processes_with_env("IBEV_SURVIVOR_MARK", marker)
        stand_ins = [pid for pid in marked if pid != child.pid]
        if len(stand_ins) == 5 and all(_has_dds(pid) for pid in stand_ins):
            return child
        assert child.running(), child.describe()
        assert time.monotonic() < t_end, f"the floor's stand-ins did not start: {marked}"
        time.sleep(0.1)


def test_a_benchmark_stopped_by_its_deadline_leaves_no_process(ros_env):
    """The caller's deadline passes: the benchmark's process group goes, stand-ins and all."""
    env, marker = _marked_env(ros_env)
    child = _floor_with_children_up(env, marker)
    with pytest.raises(procs.ChildTimeout, match="did not end within 2 s"):
        child.wait(2.0)
    assert procs.processes_with_env("IBEV_SURVIVOR_MARK", marker) == {}


def test_a_benchmark_killed_alone_takes_its_children_along(ros_env):
    """SIGKILL to the benchmark's pid only: its stand-ins get SIGTERM from the kernel
    (parent-death signal) and end by themselves within their bounded teardown."""
    env, marker = _marked_env(ros_env)
    child = _floor_with_children_up(env, marker)
    os.kill(child.pid, signal.SIGKILL)
    t_end = time.monotonic() + 60.0
    while procs.processes_with_env("IBEV_SURVIVOR_MARK", marker):
        assert time.monotonic() < t_end, procs.processes_with_env("IBEV_SURVIVOR_MARK", marker)
        time.sleep(0.1)
    child.stop()
