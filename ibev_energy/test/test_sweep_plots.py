"""The sweep's figures (energy and drive quality against each swept parameter), drawn from
a constructed runs.jsonl, and the sweep's heavy libraries staying out of a single run."""

import json
import subprocess
import sys

import pytest

from ibev_energy.offline import sweep_plots as sp

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _row(model, mass, seed, e4, error="", cycle="nedc"):
    return {"model": model, "cycle": cycle, "seed": seed, "E4_Wh": e4, "Wh_per_km": None if e4 is None else e4 / 10.0,
            "speed_rmse_kmh": 1.0 + seed, "dq_band_outside_s": 2.0, "error": error,
            "vehicle.m_v_kg": mass,
            "scenario": {"model": model, "plant": None, "cycle": cycle, "estimator": "kalman_im",
                         "controller": "lqi_ff", "noise": True, "seed": seed, "rate_hz": 100.0,
                         "r_ww": 0.2, "r_vv": 0.2, "grade_frac": None, "vehicle": None,
                         "design": "redesign", "overrides": {"vehicle.m_v_kg": mass}}}


def _write(tmp_path, rows):
    with (tmp_path / sp.RUNS_FILE).open("w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    return tmp_path


@pytest.fixture
def grid(tmp_path):
    rows = [_row(m, mass, seed, 800.0 + 0.5 * mass + (10.0 if m == "IMK-1" else 0.0))
            for m in ("SMK-1", "IMK-1") for mass in (600.0, 750.0, 900.0) for seed in (0, 1)]
    rows.append(_row("IMK-1", 900.0, 2, None, error="RuntimeError: diverged"))
    rows.append(_row("SMK-1", 600.0, 2, None))  # finished, but without this metric
    return _write(tmp_path, rows)


def test_swept_parameters_are_those_with_two_values_the_seed_is_a_replicate(grid, tmp_path):
    runs = sp.read_runs(grid)
    assert sp.swept(runs) == ["model", "vehicle.m_v_kg"]  # cycle is constant, seed left out
    # the counter-example: a second cycle makes the cycle a swept parameter
    (tmp_path / "other").mkdir()
    other = _write(tmp_path / "other", [_row("SMK-1", 600.0, 0, 900.0),
                                        _row("SMK-1", 600.0, 0, 950.0, cycle="flat")])
    assert sp.swept(sp.read_runs(other)) == ["cycle"]


def test_series_are_the_rows_values_without_failed_runs(grid):
    runs = sp.read_runs(grid)
    xs, ys, left = sp.series(runs, "vehicle.m_v_kg", "E4_Wh")
    assert left == 2  # the failed run and the one without E4
    want = [(r["axes"]["vehicle.m_v_kg"], r["E4_Wh"]) for r in runs
            if not r["error"] and r["E4_Wh"] is not None]
    assert list(zip(xs, ys)) == want and len(xs) == 12
    xs, ys, _ = sp.series(runs, "vehicle.m_v_kg", "E4_Wh", where=("model", "IMK-1"))
    assert ys == [800.0 + 0.5 * x + 10.0 for x in xs] and len(xs) == 6
    # the mass figure is coloured by the model, the model figure by the mass
    assert sp.group_of(runs, "vehicle.m_v_kg") == ("model", ["SMK-1", "IMK-1"])
    assert sp.group_of(runs, "model") == ("vehicle.m_v_kg", [600.0, 750.0, 900.0])


def test_a_parameter_with_many_values_colours_nothing(tmp_path):
    rows = [_row("SMK-1", 600.0 + 10 * i, 0, 900.0 + i) for i in range(sp.MAX_GROUPS + 1)]
    rows += [_row("IMK-1", 600.0, 0, 950.0)]
    runs = sp.read_runs(_write(tmp_path, rows))
    assert sp.group_of(runs, "model") is None  # the mass has 9 values
    assert sp.group_of(runs, "vehicle.m_v_kg") == ("model", ["SMK-1", "IMK-1"])


def test_one_png_per_swept_parameter(grid):
    paths = sp.write_plots(grid)
    assert [p.name for p in paths] == ["model.png", "vehicle.m_v_kg.png"]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, p


def test_nothing_swept_draws_nothing(tmp_path):
    out = _write(tmp_path, [_row("SMK-1", 600.0, s, 900.0) for s in range(3)])
    assert sp.write_plots(out) == [] and not (out / sp.PLOTS_DIR).exists()


def test_the_command_refuses_an_unknown_parameter_and_a_folder_without_runs(grid, tmp_path,
                                                                           capsys):
    assert sp.main([str(grid), "--params", "vehicle.mass"]) == 2
    err = capsys.readouterr().err
    assert "vehicle.mass" in err and "accepted:" in err and "vehicle.m_v_kg" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert sp.main([str(empty)]) == 2
    assert "runs.jsonl" in capsys.readouterr().err
    assert sp.main([str(grid), "--params", "model"]) == 0
    assert capsys.readouterr().out.strip().endswith("model.png")


def test_a_single_run_loads_neither_dask_nor_pyarrow_nor_matplotlib():
    code = r"""
import contextlib, io, json, sys
from ibev_energy.offline.sim_cli import main
with contextlib.redirect_stdout(io.StringIO()):
    rc = main(["--model", "SMK-1", "--cycle", "flat", "--json"])
mods = ("dask", "distributed", "pyarrow", "matplotlib")
single = {m: m in sys.modules for m in mods}
from ibev_energy.offline import sweep
sweep.parquet_schema(["E4_Wh"])  # the counter-example: what a sweep loads
sweep.warm_for_runs("reference")
print(json.dumps({"rc": rc, "single": single,
                  "sweep": {m: m in sys.modules for m in mods[:3]}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, start_new_session=True)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["rc"] == 0
    assert res["single"] == {"dask": False, "distributed": False, "pyarrow": False,
                             "matplotlib": False}, res
    assert res["sweep"] == {"dask": True, "distributed": True, "pyarrow": True}, res
