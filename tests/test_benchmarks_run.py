"""The ROS benchmarks run and print what their docstrings promise (a smoke test with few
steps: the figures themselves are the benchmarks' business, not a timed test's)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[1]


def _run(args, domain_id):
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("mode,domain_id", [("composed", 130), ("processes", 131)])
def test_contract_floor_runs_its_steps(mode, domain_id):
    res = _run(["benchmarks/ros_floor.py", "--steps", "60", "--mode", mode], domain_id)
    assert res["mode"] == mode and res["steps"] == 60
    assert 0.0 < res["per_step_ms"] < 1000.0


def test_ros_loop_bounds_json_has_the_issue_keys():
    res = _run(["benchmarks/ros_loop.py", "--skip-runs", "--trips", "40", "--floor-steps", "40"],
               132)
    for mode in ("composed", "processes"):
        assert res[f"ring_{mode}_s"] > 0 and res[f"floor_{mode}_s"] > 0
        assert len(res[f"ring_{mode}_step_ms_rounds"]) == 3  # before, between, after
        assert res[f"floor_over_ring_{mode}"] == pytest.approx(
            res[f"floor_{mode}_s"] / res[f"ring_{mode}_s"])
