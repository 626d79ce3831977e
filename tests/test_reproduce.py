"""ibev-reproduce: verdict rules, the physical minimum, and a reduced (flat-only) report run."""

import json
import math

import numpy as np
import pytest

from ibev_energy.paper import verdict as rv
from ibev_energy.paper.minimum import MinimumParams, minimum_both, physical_minimum
from ibev_energy.paper.runs import SPEED_MODELS, TABLE3_CASES, JobResult


# --------------------------------------------------------------------------- verdict rules
@pytest.mark.parametrize("printed, unit", [
    (0.008, 1e-3), (294.1, 0.1), (-8.58e-5, 1e-7), (2.02e4, 100.0), (1604.0, 1.0),
    (-0.98, 0.01), (1e-5, 1e-5), (27.25, 0.01), (-490.0, 10.0),
])
def test_print_unit_is_last_printed_digit(printed, unit):
    assert rv.print_unit(printed) == pytest.approx(unit)


def test_print_unit_rejects_zero():
    with pytest.raises(ValueError, match="non-zero"):
        rv.print_unit(0.0)


@pytest.mark.parametrize("ours, verdict", [
    (0.02249, rv.REPRODUCED), (0.02151, rv.REPRODUCED), (0.02251, rv.NOT_REPRODUCED),
    (None, rv.NOT_AVAILABLE), (float("nan"), rv.NOT_AVAILABLE),
])
def test_compare_value_half_unit_rule(ours, verdict):
    c = rv.compare_value(ours, 0.022, unavailable_reason="core missing")
    assert c.verdict == verdict
    assert c.tolerance == pytest.approx(0.0005)
    if verdict == rv.NOT_AVAILABLE:
        assert c.ours is None and "core missing" in c.reason


def test_compare_value_explicit_unit_and_rel_tol():
    assert rv.compare_value(1674.4, 1674.0, unit=1.0).verdict == rv.REPRODUCED
    assert rv.compare_value(1674.6, 1674.0, unit=1.0).verdict == rv.NOT_REPRODUCED
    assert rv.compare_value(105.0, 100.0, rel_tol=0.05).verdict == rv.REPRODUCED
    assert rv.compare_value(106.0, 100.0, rel_tol=0.05).verdict == rv.NOT_REPRODUCED
    with pytest.raises(ValueError, match="rel_tol"):
        rv.compare_value(1.0, 1.0, rel_tol=0.0)


def test_block_zero_uses_finest_digit_of_block_and_structural_override():
    printed = [[0.0, 1.5], [0.25, 0.0]]
    ok = rv.compare_block([[0.004, 1.52], [0.251, -0.004]], printed)
    assert ok.verdict == rv.REPRODUCED and ok.n_reproduced == 4
    bad = rv.compare_block([[0.006, 1.5], [0.25, 0.0]], printed)
    assert bad.verdict == rv.NOT_REPRODUCED and "1 of 4" in bad.reason
    forced = rv.compare_block([[0.0, 1.5], [0.25, 0.0]], printed, structural="identity fails")
    assert forced.verdict == rv.NOT_REPRODUCIBLE and forced.reason.startswith("identity fails")
    shape = rv.compare_block([1.0, 2.0], printed)
    assert shape.verdict == rv.NOT_AVAILABLE and "shape" in shape.reason


@pytest.mark.parametrize("k_i, q_i, r, holds", [
    (-0.032, 1.0, 1000.0, True),    # SMK-1: sqrt(1/1000) = 0.0316
    (-490.0, 100.0, 1000.0, False),  # SMK-2: sqrt(0.1) = 0.316
    (-0.98, 10.0, 10.0, False),     # IMK-2: 1.0 vs 0.98 (half unit 0.005)
    (-1.0, 10.0, 10.0, True),
])
def test_integrator_identity(k_i, q_i, r, holds):
    out = rv.integrator_identity(k_i, q_i, r)
    assert out["holds"] is holds
    assert out["expected"] == pytest.approx(math.sqrt(q_i / r))


def test_identity_is_a_property_of_any_single_input_lqi():
    """The rule the verdict relies on, checked on random stable plants (seeded)."""
    import scipy.linalg

    rng = np.random.default_rng(7)
    for _ in range(5):
        n = 3
        A = rng.normal(size=(n, n)) - 3.0 * np.eye(n)
        B, C = rng.normal(size=n), rng.normal(size=n)
        q_i, r = rng.uniform(0.5, 20.0), rng.uniform(0.1, 10.0)
        A_z = np.zeros((n + 1, n + 1))
        A_z[:n, :n], A_z[n, :n] = A, -C
        B_z = np.concatenate([B, [0.0]])[:, None]
        Q = np.diag(np.concatenate([rng.uniform(0.0, 5.0, n), [q_i]]))
        P = scipy.linalg.solve_continuous_are(A_z, B_z, Q, np.array([[r]]))
        k = (B_z.T @ P / r).ravel()
        assert abs(k[-1]) == pytest.approx(math.sqrt(q_i / r), rel=1e-6)


@pytest.mark.parametrize("ours, paper, verdict", [
    (9.0, 9.2, "holds"), (3.0, 9.2, "holds in direction only"), (-2.0, 9.2, "does not hold"),
    (float("nan"), 9.2, rv.NOT_AVAILABLE),
])
def test_claim_verdict(ours, paper, verdict):
    assert rv.claim_verdict(ours, paper)["verdict"] == verdict


def test_percent_reduction():
    assert rv.percent_reduction(90.0, 100.0) == pytest.approx(10.0)
    assert math.isnan(rv.percent_reduction(1.0, 0.0))


# --------------------------------------------------------------------------- gains, Kalman
def test_smk1_gain_reproduced_only_with_the_reading_fixes():
    from ibev_energy.paper.linear import gains_for_model

    g = gains_for_model("SMK-1")
    assert g["identity"]["holds"]
    assert g["comparisons"]["printed_literal"]["verdict"] == rv.NOT_REPRODUCED
    assert g["comparison_fixed_reading"]["verdict"] == rv.REPRODUCED
    assert g["verdict"] == rv.NOT_REPRODUCED and "reading fixes" in g["reason"]
    k = g["candidates"]["printed_fixed_literal"]["K"]
    assert k[0] == pytest.approx(0.0008, abs=5e-5) and k[2] == pytest.approx(-0.0316, abs=5e-4)


@pytest.mark.parametrize("model", ["SMK-2", "IMK-2", "IMK-3", "IMK-4"])
def test_integrator_identity_rules_out_printed_gains(model):
    from ibev_energy.paper.linear import gains_for_model

    g = gains_for_model(model)
    assert g["verdict"] == rv.NOT_REPRODUCIBLE
    assert "sqrt(q_i/r)" in g["reason"]


def test_imk1_literal_are_has_no_stabilizing_solution_and_identity_slot():
    from ibev_energy.paper.linear import gains_for_model

    g = gains_for_model("IMK-1")
    assert g["candidates"]["printed_literal"]["K"] is None
    assert "uncontrollable" in g["candidates"]["printed_literal"]["why"]
    assert g["identity_slot"] == 4  # 3.16 printed in the SOC slot
    assert g["verdict"] == rv.NOT_REPRODUCIBLE and "slot 5 of 6" in g["reason"]


def test_kalman_gain_verdict():
    from ibev_energy.paper.linear import kalman_section

    k = kalman_section()
    assert k["literal"]["cmp"]["verdict"] == rv.NOT_REPRODUCED
    fit = k["fitted_ratio"]
    lo, hi = fit["interval"]
    assert lo <= fit["noise_ratio"] <= hi and lo == pytest.approx(0.382, abs=0.002)
    # One scalar explains the print to about one unit of its last digit (not exactly).
    assert fit["cmp"]["n_reproduced"] >= 4
    assert np.max(np.abs(np.subtract(fit["L"], k["printed"]["L_kf"]))) < 0.01
    assert k["verdict"] == rv.NOT_REPRODUCED and "noise ratio" in k["reason"]
    assert len(k["eigenvalues"]["rows"]) == 11
    assert all(r["verdict"] in rv.VERDICTS for r in k["eigenvalues"]["rows"])


# --------------------------------------------------------------------------- physical minimum
def _params(**kw):
    base = dict(mass_kg=800.0, m_eff_kg=830.0, wheel_radius_m=0.28, gear_ratio=5.3,
                drag_k_ns2pm2=0.42, rolling_coeff=0.013, k_t_nm_per_a=0.078,
                k_e_vs_per_rad=0.078, r_m_ohm=0.0124, b_motor_nms=1e-3, v_oc_v=76.0,
                r_batt_ohm=0.02, g_mps2=9.81)
    base.update(kw)
    return MinimumParams(**base)


@pytest.mark.parametrize("speed_mps", [5.0, 16.7, 30.0])
def test_constant_speed_work_is_road_load_times_distance(speed_mps):
    p = _params()
    t = np.array([0.0, 20.0])
    res = physical_minimum(t, np.full(2, speed_mps), p)
    road_n = p.drag_k_ns2pm2 * speed_mps ** 2 + p.mass_kg * p.g_mps2 * p.rolling_coeff
    dist = speed_mps * 20.0
    assert res.distance_m == pytest.approx(dist)
    assert res.wheel_work_pos_j == pytest.approx(road_n * dist, rel=1e-12)
    assert res.work_inertia_j == pytest.approx(0.0, abs=1e-9)
    # Copper and viscous losses at the constant current that torque needs.
    omega = p.gear_ratio * speed_mps / p.wheel_radius_m
    i_m = (road_n * p.wheel_radius_m / p.gear_ratio + p.b_motor_nms * omega) / p.k_t_nm_per_a
    assert res.copper_loss_j == pytest.approx(p.r_m_ohm * i_m ** 2 * 20.0, rel=1e-12)
    assert res.e4_terminal_j == pytest.approx(
        (road_n * speed_mps + p.b_motor_nms * omega ** 2 + p.r_m_ohm * i_m ** 2) * 20.0,
        rel=1e-12)


def test_constant_grade_adds_potential_energy():
    p = _params(drag_k_ns2pm2=0.0, rolling_coeff=0.0)
    t, v = np.array([0.0, 10.0]), np.array([10.0, 10.0])
    res = physical_minimum(t, v, p, grade_frac=0.05)
    theta = math.atan(0.05)
    assert res.work_grade_j == pytest.approx(p.mass_kg * p.g_mps2 * math.sin(theta) * 100.0)


def test_lossless_round_trip_recovers_everything_with_perfect_regen():
    # Accelerate 0 -> 20 m/s in 10 s and brake back: no road load, no losses.
    p = _params(drag_k_ns2pm2=0.0, rolling_coeff=0.0, r_m_ohm=0.0, b_motor_nms=0.0,
                r_batt_ohm=0.0, regen_current_limit_a=0.0)
    t = np.array([0.0, 10.0, 20.0])
    v = np.array([0.0, 20.0, 0.0])
    both = minimum_both(t, v, p)
    ke = 0.5 * p.m_eff_kg * 20.0 ** 2
    perfect, limited = both["perfect_regen"], both["model_regen"]
    assert perfect["wheel_work_pos_j"] == pytest.approx(ke, rel=1e-9)
    assert perfect["wheel_work_neg_j"] == pytest.approx(-ke, rel=1e-9)
    assert perfect["e4_terminal_j"] == pytest.approx(0.0, abs=1e-6 * ke)
    # No regeneration allowed: all braking goes to the friction brakes.
    assert limited["friction_brake_j"] == pytest.approx(ke, rel=1e-9)
    assert limited["e4_terminal_j"] == pytest.approx(ke, rel=1e-9)


def test_minimum_flags_traces_beyond_the_current_limit():
    p = _params(current_limit_a=300.0)
    res = physical_minimum(np.array([0.0, 1.0, 5.0]), np.array([0.0, 16.7, 16.7]), p)
    assert res.max_current_a > 300.0
    assert 0.0 < res.infeasible_share <= 0.25 + 1e-9


@pytest.mark.parametrize("field, value, match", [
    ("m_eff_kg", 100.0, "m_eff_kg"), ("rolling_coeff", 0.5, "rolling_coeff"),
    ("battery_law", "magic", "battery_law"),
])
def test_minimum_params_validation_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        _params(**{field: value})


# --------------------------------------------------------------------------- report structure
def _fake_results(table2_offset):
    """Run results for the flat profile with J values offset from the paper's Table 2."""
    from ibev_msgs_py import paper

    out = {}
    for m in SPEED_MODELS:
        pv = paper.TABLE2[("flat", m)]
        rep = {k: pv[k] + table2_offset for k in ("J1", "J2", "J3", "J4")}
        rep.update(E4_Wh=50.0, Wh_per_km=200.0, speed_rmse_kmh=1.0, plant="IMK-1",
                   cycle="flat", distance_km=0.25)
        out[f"t2/flat/{m}"] = JobResult(f"t2/flat/{m}", "table2", {}, True, rep, {})
    return out


@pytest.mark.parametrize("offset, verdict", [(0.4, rv.REPRODUCED), (0.6, rv.NOT_REPRODUCED)])
def test_table2_verdicts_from_plain_data(offset, verdict):
    from ibev_energy.paper.reproduce import section_table2

    sec = section_table2(_fake_results(offset), ["flat"])
    for m in SPEED_MODELS:
        for j in ("J1", "J2", "J3", "J4"):
            assert sec["data"]["flat"][m][j]["verdict"] == verdict


def test_missing_runs_are_not_available_never_filled(tmp_path):
    from ibev_energy.paper.reproduce import build_report

    doc = build_report(str(tmp_path), profiles=["flat"], quiet=True, results={},
                       vehicles=["molina_itb3"])
    for m in SPEED_MODELS:
        for j in ("J1", "J2", "J3", "J4"):
            cell = doc["vehicles"]["molina_itb3"]["table2"]["flat"][m][j]
            assert cell["verdict"] == rv.NOT_AVAILABLE and cell["ours"] is None
    # a settling time whose run is missing is n/a; never "reproduced"
    for row in doc["vehicles"]["molina_itb3"]["heldout"]["rows"]:
        if "rpm" not in row["statement"]:  # a property of the vehicle file, no run
            assert row["verdict"] == rv.NOT_AVAILABLE, row
    assert "not available" in (tmp_path / "report.md").read_text()


@pytest.fixture(scope="module")
def reduced_report(tmp_path_factory):
    """The flat profile on the vehicle-plausible set: main() returns 1 when any run fails,
    so a failing run fails every test below."""
    from ibev_energy.paper.reproduce import main

    out = tmp_path_factory.mktemp("repro")
    assert main(["--out", str(out), "--profiles", "flat", "--vehicles", "molina_itb3",
                 "--jobs", "2", "--quiet"]) == 0
    doc = json.loads((out / "reproduction.json").read_text())
    assert doc["meta"]["failed_runs"] == []
    return out, doc


@pytest.mark.slow
def test_reproduce_exits_1_when_a_run_fails(tmp_path, monkeypatch):
    from ibev_energy.paper import reproduce
    from ibev_energy.paper.runs import JobResult

    def fake_run_all(jobs, n_workers=2, progress=None):
        return {j.key: JobResult(j.key, j.group, j.fields, False, error="RuntimeError: boom")
                for j in jobs}
    monkeypatch.setattr(reproduce, "run_all", fake_run_all)
    assert reproduce.main(["--out", str(tmp_path), "--profiles", "flat", "--vehicles",
                           "molina_itb3", "--quiet"]) == 1
    doc = json.loads((tmp_path / "reproduction.json").read_text())
    assert "molina_itb3/t2/flat/IMK-1" in doc["meta"]["failed_runs"]


@pytest.mark.slow
def test_reduced_run_writes_every_section(reduced_report):
    out, doc = reduced_report
    md = (out / "report.md").read_text()
    sec = doc["vehicles"]["molina_itb3"]
    for key in ("heldout", "matrices", "gains", "table2", "claims", "table3", "figures",
                "minimum"):
        assert key in sec
    counts = doc["summary"]["verdict_counts"]["molina_itb3"]
    assert sum(counts["3. Table 2 values"].values()) == 6 * 4
    assert sum(counts["3. Table 2 rankings (profile x index)"].values()) == 4
    n_entries = sum(sum(counts[f"1. matrix entries: {c}"].values()) for c in rv.ENTRY_CLASSES)
    from ibev_msgs_py import paper
    assert n_entries >= sum(np.asarray(paper.printed_model(m)["A"]).size for m in SPEED_MODELS)
    for title in ("0. Held-out statements", "1. Linearized matrices", "2. Gains", "3. Table 2",
                  "4. The paper's claims", "5. Table 3", "6. Figures",
                  "7. Energy of following the trace, and a lower bound"):
        assert f"## {title}" in md
    assert doc["meta"]["profiles"] == ["flat"]
    for m in SPEED_MODELS:
        assert sec["gains"]["models"][m]["verdict"] in rv.VERDICTS
        assert set(sec["table2"]["flat"][m]) >= {"J1", "J2", "J3", "J4", "E4_Wh"}
    # the IMK-1 reading with its 3.16 in the integrator slot is verdicted like the others
    rd = sec["gains"]["models"]["IMK-1"]["readings"]["identity_slot"]
    assert rd["K"][-1] == pytest.approx(-3.16) and rd["verdict"] in rv.VERDICTS
    assert rd["identity"]["holds"]


@pytest.mark.slow
def test_reduced_run_heldout_and_bound(reduced_report):
    _out, doc = reduced_report
    sec = doc["vehicles"]["molina_itb3"]
    rows = sec["heldout"]["rows"]
    assert len([r for r in rows if r["statement"].startswith("Fig. 7b: ") and "settles" in
                r["statement"]]) == 6
    for r in rows:
        assert r["verdict"] in rv.VERDICTS and r["verdict"] != rv.NOT_AVAILABLE, r
        if r["kind"] == "validation" and r["ours"] is None and r["paper"] is not None:
            assert r["verdict"] == rv.NOT_REPRODUCED  # never settles is a failure
    for d in sec["minimum"]["flat"]["designs"].values():
        assert d["bound_holds"] is True, d
        assert d["bound_run_wh"] <= d["E4_Wh"]


@pytest.mark.slow
def test_reduced_run_every_printed_number_has_a_verdict(reduced_report):
    from ibev_msgs_py import paper

    _out, full = reduced_report
    doc = full["vehicles"]["molina_itb3"]
    for m in SPEED_MODELS:
        d = doc["matrices"][m]
        n_printed = np.asarray(paper.printed_model(m)["A"]).size
        assert len(d["verdicts"]["A"]["entries"]) == n_printed
        assert all(e["verdict"] in rv.VERDICTS for e in d["verdicts"]["A"]["entries"])
        assert len(doc["gains"]["models"][m]["comparisons"]["printed_literal"]["entries"]) == \
            len(paper.PRINTED_GAINS[m]["K"])
        for j in ("J1", "J2", "J3", "J4"):
            cell = doc["table2"]["flat"][m][j]
            assert cell["printed"] == paper.TABLE2[("flat", m)][j]
            assert cell["verdict"] in rv.VERDICTS
    for key, *_ in TABLE3_CASES:
        assert key in doc["table3"]


@pytest.mark.slow
def test_reduced_run_ours_come_from_the_runs(reduced_report):
    _out, full = reduced_report
    doc = full["vehicles"]["molina_itb3"]
    for m in SPEED_MODELS:
        run = full["runs"][f"molina_itb3/t2/flat/{m}"]
        for j in ("J1", "J2", "J3"):
            cell = doc["table2"]["flat"][m][j]
            if run["ok"]:
                assert cell["ours"] == pytest.approx(run["report"][j])
            else:
                assert cell["verdict"] == rv.NOT_AVAILABLE and cell["ours"] is None
                assert run["error"]


@pytest.mark.slow
def test_reduced_run_figures_exist_or_say_why(reduced_report):
    out, full = reduced_report
    for key in ("fig7", "fig8", "fig9"):
        f = full["vehicles"]["molina_itb3"]["figures"][key]
        if "file" in f:
            assert (out / f["file"]).stat().st_size > 1000
        else:
            assert f["not_available"]


def test_drivable_trace_respects_the_current_limit_and_keeps_a_feasible_trace():
    from ibev_energy.paper.minimum import drivable_trace

    p = _params(current_limit_a=700.0)
    t, v = np.array([0.0, 1.0, 20.0]), np.array([0.0, 16.7, 16.7])
    t_d, v_d = drivable_trace(t, v, p)
    assert np.all(v_d <= np.interp(t_d, t, v) + 1e-12)
    res = physical_minimum(t_d, v_d, p)
    assert res.max_current_a <= 700.0 * (1 + 1e-9)
    assert res.infeasible_share == 0.0
    assert v_d[-1] == pytest.approx(16.7)  # catches up within 20 s
    # A trace within the limit is returned unchanged.
    t_s, v_s = drivable_trace(np.array([0.0, 10.0]), np.array([10.0, 10.0]), p)
    assert np.allclose(v_s, 10.0)


def test_settling_time_of_a_first_order_response():
    from ibev_energy.paper.runs import settling_time

    t = np.linspace(0.0, 10.0, 10001)
    y = 1.0 - np.exp(-t / 0.5)
    assert settling_time(t, y, 1.0) == pytest.approx(-0.5 * math.log(0.02), abs=2e-3)
    assert settling_time(t, 0.5 * y, 1.0) is None  # never within 2 %
    assert settling_time(t[:2100], y[:2100], 1.0) is None  # settles < 1 s before the end


def test_printed_claims_checked_against_the_printed_table_finds_swapped_labels():
    """Pure paper data: the li-ion vs lead-acid J2-J4 figures follow from the flexible vs
    rigid IMK rows of Table 2 and vice versa (ratio of sums over all three profiles)."""
    from ibev_energy.paper.claims import section_claims

    data = section_claims({}, ["flat", "nedc", "wltp"])["data"]
    for j in ("J2", "J3", "J4"):
        cons = data["liion_vs_leadacid"]["indices"][j]["paper_consistent_with_its_table"]
        assert cons["verdict"] == "does not follow"
        assert cons["matches_other_comparison"] == ["flexible_vs_rigid_IMK"]
    ibev = data["ibev_vs_simple"]["indices"]["J1"]["paper_consistent_with_its_table"]
    assert ibev["verdict"] == "follows"
    # With no runs, our side is not available, never filled in.
    assert data["ibev_vs_simple"]["indices"]["J1"]["verdict"] == rv.NOT_AVAILABLE


def test_count_verdicts_counts_printed_entries_only():
    from ibev_energy.paper.reproduce import count_verdicts

    data = {"m": {"entries": [{"printed": 1.0, "verdict": rv.REPRODUCED},
                              {"printed": 2.0, "verdict": rv.NOT_REPRODUCED}],
                  "verdict": rv.NOT_REPRODUCED, "reason": "block"},
            "candidates": {"x": {"printed": 3.0, "verdict": rv.REPRODUCED}}}
    assert count_verdicts(data) == {rv.REPRODUCED: 1, rv.NOT_REPRODUCED: 1}


# --------------------------------------------------------------------------- rules that can fail
def test_significance_floor_needs_one_percent_and_ten_numerical_floors():
    assert rv.difference(101.5, 100.0, 0.01)["significant"] is True
    # counter-examples: below 1 %, or below ten numerical floors
    assert rv.difference(100.5, 100.0, 0.01)["significant"] is False
    assert rv.difference(103.0, 100.0, 0.5)["significant"] is False
    assert rv.difference(103.0, 100.0, float("nan"))["significant"] is None


def test_claim_below_the_floor_is_no_measurable_difference():
    assert rv.claim_verdict_measured(9.0, 9.2, 1.0)["verdict"] == "holds"
    # the same claim with our difference under the floor cannot hold, whatever its sign
    assert rv.claim_verdict_measured(0.8, 9.2, 1.0)["verdict"] == rv.NO_MEASURABLE_DIFFERENCE
    assert rv.claim_verdict_measured(-0.8, 9.2, 1.0)["verdict"] == rv.NO_MEASURABLE_DIFFERENCE
    assert rv.claim_verdict_measured(9.0, 9.2, 12.0)["verdict"] == rv.NO_MEASURABLE_DIFFERENCE
    assert rv.floor_pct(1e-6) == pytest.approx(1.0) and rv.floor_pct(0.01) == pytest.approx(10.0)


@pytest.mark.parametrize("printed, structural, circular, cls", [
    (0.0, True, True, rv.PRINTED_ZERO), (1.0, True, True, rv.STRUCTURAL),
    (294.1, False, True, rv.CIRCULAR), (-0.25, False, False, rv.INDEPENDENT),
])
def test_entry_classes(printed, structural, circular, cls):
    assert rv.entry_class(printed, structural=structural, circular=circular) == cls


def test_circular_entries_are_the_fitted_features():
    from ibev_energy.paper.linear import circular_entries, is_structural

    c = circular_entries("IMK-1", "paper_fit")
    assert ("A", "omega_m<-omega_m") in c and ("A", "omega_m<-i_m") in c  # a11, a12*a21
    assert ("A", "i_m<-V_c1") not in c  # a23*a32 is reported only (weight 0)
    assert ("A", "i_m<-V_c1") not in circular_entries("IMK-1", "molina_itb3")
    assert is_structural("A", "theta_m<-omega_m") and not is_structural("A", "omega_m<-i_m")


def test_never_settling_is_not_reproduced_not_na():
    c = rv.transient_verdict(None, 4.0, horizon_s=15.0)
    assert c.verdict == rv.NOT_REPRODUCED and "never" in c.reason
    assert rv.transient_verdict(4.3, 4.0, horizon_s=15.0).verdict == rv.REPRODUCED
    assert rv.transient_verdict(4.6, 4.0, horizon_s=15.0).verdict == rv.NOT_REPRODUCED
    assert rv.transient_verdict(None, 4.0, horizon_s=15.0, ran=False).verdict == rv.NOT_AVAILABLE
    assert rv.never_settles_verdict(None, horizon_s=15.0)["verdict"] == rv.REPRODUCED
    assert rv.never_settles_verdict(3.0, horizon_s=15.0)["verdict"] == rv.NOT_REPRODUCED


def test_ranking_verdict_kendall_tau_discordant_pairs_and_ties():
    printed = {"a": 1.0, "b": 2.0, "c": 3.0}
    ok = rv.ranking_verdict({"a": 10.0, "b": 20.0, "c": 30.0}, printed, {})
    assert ok["verdict"] == rv.REPRODUCED and ok["tau"] == pytest.approx(1.0)
    swap = rv.ranking_verdict({"a": 20.0, "b": 10.0, "c": 30.0}, printed, {})
    assert swap["verdict"] == rv.NOT_REPRODUCED and swap["discordant"] == [["a", "b"]]
    assert swap["tau"] == pytest.approx(1.0 / 3.0)
    # in the printed order, but a and b differ by less than the significance floor
    tie = rv.ranking_verdict({"a": 10.0, "b": 10.05, "c": 30.0}, printed, {})
    assert tie["verdict"] == rv.NOT_REPRODUCED and tie["ties"] == [["a", "b"]]
    assert rv.ranking_verdict({"a": None, "b": 1.0, "c": 2.0}, printed)["verdict"] == \
        rv.NOT_AVAILABLE


def test_ratio_verdict():
    assert rv.ratio_verdict(2.0, 1.0, 1674.0, 837.0, print_unit_abs=1.0)["verdict"] == \
        rv.REPRODUCED
    bad = rv.ratio_verdict(2.1, 1.0, 1674.0, 837.0, print_unit_abs=1.0)
    assert bad["verdict"] == rv.NOT_REPRODUCED and bad["tolerance_rel"] == pytest.approx(0.01)


def test_lower_bound_verdict_fails_below_the_bound():
    assert rv.lower_bound_verdict(10.0, 9.0)["holds"] is True
    assert rv.lower_bound_verdict(8.9, 9.0)["holds"] is False


def _plant(name="molina_itb3_liion"):
    from ibev_plant.params import named_params
    return named_params(name)


def test_run_lower_bound_is_below_following_any_trace_of_that_distance():
    """Random traces from rest covering D in T: following each exactly (perfect regen, the
    model's losses) never costs less than the bound; a constant-speed trace is close."""
    from ibev_energy.paper.minimum import params_from_plant, run_lower_bound

    prm = _plant()
    mp, _ = params_from_plant(prm)
    rng = np.random.default_rng(3)
    T = 60.0
    t = np.linspace(0.0, T, 601)
    for _ in range(5):
        v = np.abs(np.cumsum(rng.normal(0.0, 0.4, t.size)))
        v[0] = 0.0
        res = physical_minimum(t, v, mp)
        b = run_lower_bound(prm, False, res.distance_m, T)
        assert b["bound_j"] <= res.e4_terminal_j
    # nearly constant speed (a gentle 20 s ramp in 600 s): the bound is within 15 %; the gap
    # is the kinetic energy left at the end (a run may brake it away) and the copper loss of
    # the rolling torque, which the bound's current integral leaves out (87 % measured)
    t = np.linspace(0.0, 600.0, 6001)
    v = np.minimum(t / 20.0, 1.0) * 15.0
    res = physical_minimum(t, v, mp)
    b = run_lower_bound(prm, False, res.distance_m, 600.0)
    assert 0.85 * res.e4_terminal_j <= b["bound_j"] <= res.e4_terminal_j


def test_following_the_trace_is_not_a_lower_bound_but_the_bound_is():
    """Counter-example for the old 'physical minimum': a run that lags the trace (covers
    less distance) can use less than following the trace; the bound at its own distance
    still holds for it."""
    from ibev_energy.paper.minimum import params_from_plant, run_lower_bound

    prm = _plant()
    mp, _ = params_from_plant(prm)
    t = np.linspace(0.0, 15.0, 151)
    trace = np.minimum(t, 1.0) * 16.7
    lagging = np.minimum(t / 8.0, 1.0) * 16.7
    follow, lag = physical_minimum(t, trace, mp), physical_minimum(t, lagging, mp)
    assert lag.e4_terminal_j < follow.e4_terminal_j
    assert run_lower_bound(prm, False, lag.distance_m, 15.0)["bound_j"] <= lag.e4_terminal_j


@pytest.mark.slow
@pytest.mark.parametrize("model", ["IMK-1", "IMK-3"])
def test_a_closed_loop_run_is_above_the_bound_at_its_distance(model):
    from ibev_energy.paper.minimum import run_lower_bound
    from ibev_energy.offline.runner import Scenario, run_scenario
    from ibev_plant.params import vehicle_path

    for fam in ("molina_itb3", "paper_fit"):
        rep = run_scenario(Scenario(model=model, cycle="flat", estimator="none",
                                    vehicle=str(vehicle_path(fam, model)))).report
        b = run_lower_bound(_plant(f"{fam}_liion"), model == "IMK-3",
                            rep["distance_km"] * 1000.0, 15.0)
        assert rv.lower_bound_verdict(rep["E4_Wh"], b["bound_wh"])["holds"], (fam, rep, b)
