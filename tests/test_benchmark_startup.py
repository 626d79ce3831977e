"""benchmarks/startup.py runs ibev-sim as a whole process and prints what its docstring promises
(a smoke test: the figures are the benchmark's business, not a timed test's)."""

import json
import sys
from pathlib import Path

import pytest

from ibev_msgs_py import procs

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def test_one_round_reports_whole_process_next_to_the_run():
    out = procs.run([sys.executable, "benchmarks/startup.py", "--repeats", "1",
                     "--cycle", "flat"], 600.0, cwd=ROOT)
    assert out.returncode == 0, out.describe()
    res = json.loads(out.stdout.strip().splitlines()[-1])
    whole, run = res["whole_process_s"]["median"], res["run_s"]["median"]
    assert 0.0 < run < whole
    assert res["overhead_s"]["median"] == pytest.approx(whole - run)
    assert res["ratio_whole_vs_run"]["median"] == pytest.approx(whole / run)
    assert res["met"] == (res["overhead_s"]["median"] <= res["overhead_target_s"])
    cold = res["whole_process_no_cache_s"]["median"]
    assert 0.0 < res["run_no_cache_s"]["median"] < cold
    assert res["ratio_cache_vs_no_cache"]["median"] == pytest.approx(whole / cold)
    assert res["top_imports"] and all(r["cumulative_ms"] > 0 for r in res["top_imports"])
    assert "start-up overhead, s" in out.stdout


def test_no_rounds_is_refused_with_the_value():
    out = procs.run([sys.executable, "benchmarks/startup.py", "--repeats", "0"], 120.0,
                    cwd=ROOT)
    assert out.returncode == 2
    assert "--repeats 0: accepted: 1 or more" in out.stderr
