"""ibev-reproduce --ensemble: the claims across sampled vehicles (sampler, interval maths,
the significance rule on constructed results, option errors, a small real ensemble)."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from ibev_energy.paper import ensemble as E
from ibev_energy.paper import verdict as rv
from ibev_energy.paper.runs import SPEED_MODELS, JobResult


# --------------------------------------------------------------------------- sampler
def test_sampler_is_deterministic_and_stays_inside_the_ranges():
    cfg = E.EnsembleConfig(n=12, seed=5, profiles=("flat",))
    dims, u = E.prepare(cfg)
    dims2, u2 = E.prepare(cfg)
    assert dims == dims2 and np.array_equal(u, u2)
    assert not np.array_equal(u, E.prepare(E.EnsembleConfig(n=12, seed=6))[1])
    assert u.shape == (12, len(dims)) and np.all((u >= 0.0) & (u < 1.0))
    # Latin hypercube: each of the n strata of every coordinate holds one point
    for j in range(u.shape[1]):
        assert sorted(np.floor(u[:, j] * 12).astype(int)) == list(range(12))
    for i in range(u.shape[0]):
        for kind in ("liion", "leadacid"):
            for name, value in E.point_overrides(dims, u[i], kind).items():
                _k, lo, hi, _nom = next(b for d in dims if d.name == name
                                        for b in d.bounds if b[0] == kind)
                assert lo <= value <= hi, (name, kind, value)


def test_one_coordinate_is_the_same_quantile_on_both_batteries():
    dims, u = E.prepare(E.EnsembleConfig(n=3, profiles=("flat",)))
    li = E.point_overrides(dims, u[0], "liion")
    la = E.point_overrides(dims, u[0], "leadacid")
    assert li["vehicle.m_v_kg"] == la["vehicle.m_v_kg"]  # the same car
    assert "battery.r_d_ohm" in li and "battery.r_d_ohm" not in la
    assert "battery.r_00_ohm" in la and "battery.r_00_ohm" not in li
    # each pack's charge acceptance is its own dimension
    q = [d for d in dims if d.name == "battery.charge.i_charge_max_a"]
    assert [d.label for d in q] == ["battery.charge.i_charge_max_a[liion]",
                                    "battery.charge.i_charge_max_a[leadacid]"]
    for d, got in zip(q, (li, la)):
        _k, lo, hi, _n = d.bounds[0]
        assert (got[d.name] - lo) / (hi - lo) == pytest.approx(u[0, dims.index(d)])
    m = next(d for d in dims if d.name == "vehicle.m_v_kg")
    assert [b[0] for b in m.bounds] == ["liion", "leadacid"]


def test_the_plan_does_not_depend_on_workers_and_floors_follow_the_mode():
    cfg = E.EnsembleConfig(n=2, profiles=("flat",), jobs=1)
    dims, u = E.prepare(cfg)
    a = E.plan_runs(cfg, dims, u)
    b = E.plan_runs(E.EnsembleConfig(n=2, profiles=("flat",), jobs=2), dims, u)
    assert [r.scenario for r in a] == [r.scenario for r in b]
    per_point = len(SPEED_MODELS)
    assert len(a) == 2 * per_point + 2 * per_point  # nominal t2 + floor, then 2 points
    each = E.plan_runs(E.EnsembleConfig(n=2, profiles=("flat",), floor="each"), dims, u)
    assert sum(r.key.startswith("floor/") and r.point == 1 for r in each) == per_point


# --------------------------------------------------------------------------- maths
def test_wilson_interval_analytic_cases():
    z2 = 1.959963984540054 ** 2
    lo, hi = E.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z2 / (10 + z2))
    lo, hi = E.wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(10 / (10 + z2))
    lo, hi = E.wilson_interval(5, 10)  # symmetric about 1/2
    assert lo + hi == pytest.approx(1.0)
    half = math.sqrt(z2) * math.sqrt(0.25 / 10 + z2 / 400) / (1 + z2 / 10)
    assert hi - 0.5 == pytest.approx(half)
    a, b = E.wilson_interval(3, 20)
    c, d = E.wilson_interval(17, 20)
    assert (a, b) == pytest.approx((1 - d, 1 - c))
    assert all(math.isnan(x) for x in E.wilson_interval(0, 0))
    with pytest.raises(ValueError, match="accepted 0 <= k <= n"):
        E.wilson_interval(4, 3)


def _dims(names, kinds=("liion", "leadacid")):
    return tuple(E.Dimension(n, tuple((k, 0.0, 1.0, 0.5) for k in kinds), "test")
                 for n in names)


def test_summary_fractions_and_drivers_on_constructed_outcomes():
    n = 10
    u = np.column_stack([np.linspace(0.05, 0.95, n), np.random.default_rng(1).random(n)])
    dims = _dims(["a.driver", "b.noise"])
    verdicts = ["holds"] * 3 + ["holds in direction only"] * 4 + ["does not hold"] * 2 \
        + [rv.NOT_AVAILABLE]
    outcomes = [{"liion_vs_leadacid/E4_Wh": {"effect_pct": 5.0 * u[i, 0] ** 2 + 1.0,
                                             "verdict": verdicts[i], "paper_pct": 21.88}}
                for i in range(n)]
    st = E.summarise(outcomes, u, dims)["liion_vs_leadacid/E4_Wh"]
    assert st["n_available"] == 9 and st["holds"] == 3 and st["direction"] == 7
    assert st["holds_frac"] == pytest.approx(3 / 9)
    assert st["holds_ci"] == pytest.approx(list(E.wilson_interval(3, 9)))
    assert st["direction_ci"] == pytest.approx(list(E.wilson_interval(7, 9)))
    assert st["spearman"]["a.driver"]["rho"] == pytest.approx(1.0)  # monotone, not linear
    assert st["drivers"][0] == "a.driver"


def test_a_parameter_of_the_other_battery_is_never_a_driver():
    u = np.linspace(0.1, 0.9, 6)[:, None]
    dims = _dims(["battery.r_00_ohm"], kinds=("leadacid",))
    assert dims[0].label == "battery.r_00_ohm[leadacid]"
    outcomes = [{"flexible_vs_rigid_SMK/E4_Wh": {"effect_pct": float(x), "verdict": "holds",
                                                 "paper_pct": 9.8}} for x in u[:, 0]]
    st = E.summarise(outcomes, u, dims)["flexible_vs_rigid_SMK/E4_Wh"]
    assert st["drivers"] == [] and st["spearman"] == {}  # SMK runs on the lithium-ion car


# --------------------------------------------------------------------------- the rule
def _results(e4_flexible_factor, profiles=("flat",)):
    """Fake Table 2 and floor runs: every model uses 100 Wh (and the same J values), the
    flexible-shaft designs ``100 x factor``; the floor runs repeat them exactly."""
    out = {}
    for prof in profiles:
        for m in SPEED_MODELS:
            f = e4_flexible_factor if m in ("SMK-2", "IMK-3", "IMK-4") else 1.0
            rep = {"E4_Wh": 100.0 * f, "J1": 50.0 * f, "J2": 40.0 * f, "J3": 30.0 * f,
                   "J4": 20.0 * f, "soc_change": -0.01}
            for g in ("t2", "floor"):
                out[f"{g}/{prof}/{m}"] = JobResult(f"{g}/{prof}/{m}", g, {}, True, dict(rep))
    return out


def test_an_effect_below_the_significance_floor_is_not_counted_as_holding():
    below = E.point_claims(_results(0.995), ["flat"])   # 0.5 % less: under the 1 % floor
    e = below["flexible_vs_rigid_IMK/E4_Wh"]
    assert e["effect_pct"] == pytest.approx(0.5)
    assert e["verdict"] == rv.NO_MEASURABLE_DIFFERENCE
    near = E.point_claims(_results(1 - 0.0811), ["flat"])  # the paper's 8.11 %
    assert near["flexible_vs_rigid_IMK/E4_Wh"]["verdict"] == "holds"
    u = np.array([[0.2], [0.8]])
    st = E.summarise([below, near], u, _dims(["vehicle.m_v_kg"]))
    s = st["flexible_vs_rigid_IMK/E4_Wh"]
    assert (s["holds"], s["direction"], s["n_available"]) == (1, 1, 2)
    assert s["verdicts"] == {rv.NO_MEASURABLE_DIFFERENCE: 1, "holds": 1}


def test_a_failed_run_makes_the_claims_not_available_and_leaves_the_fraction():
    res = _results(1 - 0.0811)
    res["t2/flat/IMK-3"] = JobResult("t2/flat/IMK-3", "t2", {}, False, error="boom")
    out = E.point_claims(res, ["flat"])
    assert out["flexible_vs_rigid_IMK/E4_Wh"]["verdict"] == rv.NOT_AVAILABLE
    st = E.summarise([out], np.array([[0.5]]), _dims(["vehicle.m_v_kg"]))
    assert st["flexible_vs_rigid_IMK/E4_Wh"]["n_available"] == 0
    assert math.isnan(st["flexible_vs_rigid_IMK/E4_Wh"]["holds_frac"])


def test_section_from_plain_data_writes_table_and_figures(tmp_path):
    cfg = E.EnsembleConfig(n=3, profiles=("flat",))
    dims, u = E.prepare(cfg)
    outs = [E.point_claims(_results(f), ["flat"]) for f in (0.995, 0.92, 0.90)]
    sec = E.section_ensemble(cfg, dims, u, outs, outs[0], str(tmp_path))
    md = "\n".join(sec["md"])
    assert "seed 0" in md and "flexible_vs_rigid_IMK/E4_Wh" in md
    assert (tmp_path / "ensemble_fractions.png").stat().st_size > 0
    assert (tmp_path / "ensemble_drivers.png").stat().st_size > 0
    json.dumps(sec["data"], allow_nan=True)  # plain data


# --------------------------------------------------------------------------- options
@pytest.mark.parametrize("argv, match", [
    (["--ensemble", "0"], r"--ensemble: 0, accepted an integer >= 1"),
    (["--ensemble", "2", "--ensemble-params", "vehicle.nope"],
     r"--ensemble-params: 'vehicle.nope' has no range .*; accepted: .*vehicle.m_v_kg"),
    (["--ensemble", "2", "--ensemble-range", "vehicle.nope=1:2"],
     r"--ensemble-range: 'vehicle.nope' is not a parameter of vehicle .*; accepted: "),
    (["--ensemble", "2", "--ensemble-range", "vehicle.m_v_kg=900:600"],
     r"--ensemble-range vehicle.m_v_kg=900:600: min 900 > max 600; accepted min <= max"),
    (["--ensemble", "2", "--ensemble-range", "vehicle.m_v_kg=900"],
     r"accepted NAME=LO:HI"),
    (["--ensemble", "2", "--ensemble-method", "sobol"], r"sobol"),
    (["--ensemble-seed", "3"], r"--ensemble-seed: given without --ensemble N"),
])
def test_bad_options_exit_2_with_one_message(tmp_path, capsys, argv, match):
    import re

    from ibev_energy.paper.reproduce import main
    assert main(["--out", str(tmp_path / "r"), "--only", "ensemble", "--quiet"] + argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not (tmp_path / "r" / "report.md").exists()  # nothing ran


# --------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_small_real_ensemble_through_the_cli(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "ibev_energy.paper.reproduce", "--out", str(out), "--only",
           "ensemble", "--ensemble", "2", "--profiles", "flat", "--jobs", "1", "--quiet"]
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr  # 1 when an ensemble run failed
    doc = json.loads((out / "reproduction.json").read_text())
    ens = doc["ensemble"]
    assert doc["meta"]["failed_runs"] == [] and ens["failed_runs"] == []
    assert ens["config"]["n"] == 2 and ens["config"]["seed"] == E.DEFAULT_SEED
    assert len(ens["points"]) == 2
    for c, st in ens["claims"].items():
        assert st["n"] == 2
        if st["n_available"]:
            assert 0.0 <= st["holds_ci"][0] <= st["holds_frac"] <= st["holds_ci"][1] <= 1.0
    # the nominal vehicle's claims are the report's own (molina_itb3, flat)
    assert ens["nominal_claims"]["soc_leadacid_faster"]["verdict"] != rv.NOT_AVAILABLE
    md = (out / "report.md").read_text()
    assert "8. The claims across plausible vehicles" in md and "seed 0" in md
    assert (out / "figures" / "ensemble" / "ensemble_fractions.png").exists()
    assert (out / "figures" / "ensemble" / "ensemble_drivers.png").exists()
    assert ens["provenance"]["code"]["commit"]
    # the same command again resumes from the journal and gives the same numbers
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr
    again = json.loads((out / "reproduction.json").read_text())["ensemble"]
    assert again["claims"] == ens["claims"] and again["points"] == ens["points"]
