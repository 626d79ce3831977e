"""run_cycle.sh --params with a vehicle parameter file for the plant: the design model is
linearized on the same file (not on the default set), and the run says so."""

import json
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.ros
@pytest.mark.slow
def test_vehicle_file_reaches_plant_and_design_model(tmp_path, run_script, heavy_vehicle):
    heavy = heavy_vehicle
    overrides = tmp_path / "params.yaml"
    overrides.write_text(f"/**/plant:\n  ros__parameters:\n    params_path: {heavy}\n")
    out = tmp_path / "run"
    res = run_script(["--mode", "composed", "--estimator", "none", "--params", overrides,
                      "--no-plots", "--out", out])
    assert res.returncode == 0, res.describe()
    assert f"vehicle parameters {heavy.resolve()}" in (out / "run.log").read_text()

    def linearize(*extra):
        r = procs.run([ROOT / ".venv/bin/ibev-linearize", "--model", "IMK-1", "--json", *extra],
                      300.0)
        assert r.returncode == 0, r.describe()
        return json.loads(r.stdout)

    used = json.loads((out / "linear_model.json").read_text())
    assert used["A"] == linearize("--params", str(heavy))["A"]
    assert used["A"] != linearize()["A"]  # the mass shows in the linear model
    rep = json.loads((out / "report.json").read_text())
    assert rep["complete"] is True and rep["missing_steps"] == 0
    # the monitor judges drive quality with the road load and mass of the same file
    assert rep["drive_quality"]["test_mass_kg"] == 900.0
