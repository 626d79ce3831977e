"""End to end: the installed ibev-sim on WLTC 3b, as a user runs it (separate process)."""

import json
import os
import shutil
import sys

import pytest

from ibev_msgs_py import procs

WLTC3B_KM = 23.266  # regulation trace, sum of the 1 Hz samples / 3600 (UN GTR No. 15)


def _covers_wltc3b_at_full_load(rep):
    """The rated 12.45 kW drive (ibev_plant/MODELS.md, 'Drive limits') tops out near 100 km/h:
    the high and extra-high phases run power-limited, and the vehicle drives 95.5 % of the
    regulation distance (22.22 km; 23.25 km without the power limit)."""
    return (0.94 < rep["distance_km"] / WLTC3B_KM < 0.97 and rep["power_limited_s"] > 200.0
            and rep["speed_limited_s"] == 0.0)


def _ibev_sim():
    exe = os.path.join(os.path.dirname(sys.executable), "ibev-sim")
    if os.path.exists(exe):
        return [exe]
    found = shutil.which("ibev-sim")
    return [found] if found else [sys.executable, "-m", "ibev_energy.offline.sim_cli"]


@pytest.mark.parametrize("model,estimator", [("IMK-1", "kalman")])
def test_wltc3b_distance_energy_and_speed(model, estimator):
    cmd = _ibev_sim() + ["--model", model, "--cycle", "wltc3b", "--estimator", estimator,
                         "--json", "--quiet"]
    res = procs.run(cmd, 900.0)
    assert res.returncode == 0, res.describe()
    assert res.stderr == ""  # --quiet
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1
    rep = json.loads(lines[0])
    assert rep["steps"] == 180000 and rep["duration_s"] == pytest.approx(1800.0)
    assert rep["engine"] == "fast"
    assert _covers_wltc3b_at_full_load(rep)
    assert rep["E4_Wh"] > 0 and rep["E4_regen_Wh"] > 0
    assert rep["E4_Wh"] == pytest.approx(rep["E4_traction_Wh"] - rep["E4_regen_Wh"], rel=1e-9)
    assert rep["soc_end"] < rep["soc_start"]
    # the "now" target: one WLTC run within 2 s (the simulation itself)
    assert rep["wall_s"] < 2.0 * 3  # generous on a loaded CI machine; benchmark states the figure


def test_progress_goes_to_stderr_for_long_runs(tmp_path):
    # reference engine at 50 Hz: 90,000 Python-loop steps, several seconds -> progress lines
    cmd = _ibev_sim() + ["--model", "IMK-1", "--cycle", "wltc3b", "--estimator", "none",
                         "--engine", "reference", "--rate-hz", "50", "--json"]
    res = procs.run(cmd, 900.0)
    assert res.returncode == 0, res.describe()
    assert "[ibev-sim]" in res.stderr and "step 90000/90000" in res.stderr
    assert json.loads(res.stdout)["engine"] == "reference"


@pytest.mark.parametrize("controller", ["lqi_ff", "lqi"])
def test_wltc3b_fast_engine_equals_reference_and_plant_books(controller):
    # Whole WLTC 3b at 100 Hz (180,000 steps), Kalman filter (with lqi: the paper's pair):
    # the fused loop and the Python loop over the core objects give the same report; E4 is
    # the Plant's own books.
    from ibev_energy.offline.runner import Scenario, run_scenario
    sc = Scenario(model="IMK-1", cycle="wltc3b", estimator="kalman", controller=controller)
    ref = run_scenario(sc, engine="reference")
    fast = run_scenario(sc, engine="fast")
    assert fast.report["E4_Wh"] * 3600.0 == pytest.approx(ref.setup.plant.energy["E4_J"],
                                                          rel=1e-9)
    for k in ("E1_V2s", "E2_Wh", "E3_Wh", "E4_Wh", "E4_traction_Wh", "E4_regen_Wh",
              "friction_brake_Wh", "J1", "J2", "J3", "J4", "distance_km", "soc_end",
              "speed_rmse_kmh", "speed_max_err_kmh", "saturated_s", "current_limited_s",
              "power_limited_s", "speed_limited_s", "regen_limited_s"):
        assert fast.report[k] == pytest.approx(ref.report[k], rel=1e-9, abs=1e-12), k
    assert _covers_wltc3b_at_full_load(fast.report)
