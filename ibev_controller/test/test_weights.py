"""Weighting rules of design_lqi: Bryson normalisation, rule selection, closed-loop goal."""

import csv

import numpy as np
import pytest

from ibev_controller.design_model import from_printed
from ibev_controller.lqi import (I_NOMINAL_A, INTEGRATOR_TIME_S, TRACK_TOL_FRAC, WEIGHT_RULES,
                                 design_lqi, nominal_scales)

SPEED = ["SMK-1", "SMK-2", "IMK-1", "IMK-2", "IMK-3", "IMK-4"]


def rigid_op_model():
    # omega_m, i_m with an operating point (60 km/h-like): the normalisation needs one
    A = np.array([[-0.4, 0.3], [-20.0, -3.6]])
    return {"A": A, "B": [0.0, 2.0e4], "C": [1.0, 0.0], "x_op": [314.0, 150.0],
            "u_op": 0.35, "c": [0.0, 0.0], "state_names": ["omega_m_radps", "i_m_a"],
            "name": "IMK-1"}


def test_nominal_scales_follow_the_documented_rule():
    s, s_int, why = nominal_scales(["omega_m_radps", "i_m_a", "v_c1_v", "soc_frac"],
                                   np.array([314.0, 150.0, 0.05, 1.0]),
                                   np.array([1.0, 0, 0, 0]), "speed")
    assert s[0] == pytest.approx(TRACK_TOL_FRAC * 314.0)     # tracked: tolerance band
    assert s[1] == I_NOMINAL_A and s[2] == 72.0 and s[3] == 1.0
    assert s_int == pytest.approx(TRACK_TOL_FRAC * 314.0 * INTEGRATOR_TIME_S)
    assert len(why) == 5 and "drive current limit" in why[1]
    with pytest.raises(ValueError, match="non-zero operating point"):
        nominal_scales(["omega_m_radps"], np.zeros(1), np.ones(1), "speed")
    with pytest.raises(ValueError, match="'x7' has no unit suffix"):
        nominal_scales(["x7"], np.ones(1), np.ones(1), "speed")


def test_normalised_rule_is_unit_weights_on_scaled_states():
    lin = rigid_op_model()
    d = design_lqi(lin, dt_s=0.01)
    assert d.weights == "normalised"
    s, s_int, _ = nominal_scales(lin["state_names"], np.array(lin["x_op"]),
                                 np.array(lin["C"]), "speed")
    np.testing.assert_allclose(d.q_diag, [1 / s[0] ** 2, 1 / s[1] ** 2, 1 / s_int ** 2])
    assert d.r == 1.0
    # single-input LQI identity |K_i| = sqrt(q_i / r): here 1 / s_int
    assert abs(d.K_i_continuous) == pytest.approx(1.0 / s_int, rel=1e-8)
    # the same design as raw weights given in SI
    raw = design_lqi(lin, q_diag=list(d.q_diag), r=1.0, dt_s=0.01)
    assert raw.weights == "raw"
    np.testing.assert_allclose(raw.K_zd, d.K_zd, rtol=1e-10)
    assert d.to_dict()["weights"]["rule"] == "normalised"
    assert len(d.to_dict()["weights"]["scales"]) == 3


@pytest.mark.parametrize("rule,expect_r", [("paper_raw", 0.1), ("paper_normalised", 0.1),
                                           ("normalised", 1.0)])
def test_rules_can_be_chosen(rule, expect_r):
    d = design_lqi(rigid_op_model(), dt_s=0.01, weights=rule)
    assert d.weights == rule and d.r == expect_r
    if rule == "paper_raw":
        np.testing.assert_allclose(d.q_diag, [1.0, 1.0, 1.0])   # IMK-1: Q_z = I6 in SI
        assert d.scales == ()
    with pytest.raises(ValueError, match="weights: 'bryson', accepted"):
        design_lqi(rigid_op_model(), weights="bryson")
    assert set(WEIGHT_RULES) >= {"normalised", "paper_raw"}


def test_printed_matrices_keep_the_raw_paper_weights():
    pytest.importorskip("ibev_msgs_py.paper")
    d = design_lqi(from_printed("SMK-1"), dt_s=0.01)
    assert d.weights == "paper_raw"
    assert [round(v, 4) for v in d.K_z] == [0.0008, 0.0222, -0.0316]


def _flat_run(model, tmp_path, cycle="flat"):
    """The paper's law on the true state. The drive's power limit is lifted (1 GW): the rated
    12.45 kW need 15.5 s for 0-60 km/h at full command (ibev_plant/MODELS.md), so the
    15 s goal these weights were chosen for is a property of the current-limited drive."""
    runner = pytest.importorskip("ibev_energy.offline.runner")
    path = tmp_path / f"{model}.csv"
    res = runner.run_scenario(runner.Scenario(model=model, cycle=cycle, estimator="none",
                                              controller="lqi",
                                              overrides={"motor.p_max_w": 1e9}),
                              trace_path=path, engine="fast")
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    v = np.array([float(r["speed_mps"]) for r in rows]) * 3.6
    i = np.array([float(r["xhat_i_m_a"]) for r in rows])
    return res, v, i


def test_six_speed_designs_meet_the_flat_goal(tmp_path):
    """Default rule, true state, each design on the plant the paper tests it on: full current
    when far from the reference, within 2 % of 60 km/h at the end of the 15 s profile,
    and similar responses (the measured speeds are in the helper report)."""
    v_end = {}
    for m in SPEED:
        _, v, i = _flat_run(m, tmp_path)
        # 2-10 s: at the drive limit (dips to ~650 A where the limiter and the law meet)
        assert np.mean(i[200:1000]) >= 0.97 * I_NOMINAL_A, m
        assert np.min(i[200:1000]) >= 0.9 * I_NOMINAL_A, m
        v_end[m] = v[-1]
        assert v[-1] >= (1 - 0.02) * 60.0, m
        assert np.max(v) <= 60.0 * 1.002, m                        # no overshoot
    assert max(v_end.values()) - min(v_end.values()) < 1.0


@pytest.mark.parametrize("model", ["IMK-1", "IMK-4"])
def test_hold_settles_without_oscillation(model, tmp_path):
    csv_path = tmp_path / "flat40.csv"
    csv_path.write_text("time_s,speed_kmh\n0,0\n" + "".join(f"{t},60\n" for t in range(1, 41)))
    _, v, _ = _flat_run(model, tmp_path, cycle=str(csv_path))
    tail = v[2000:]
    assert np.all(np.abs(tail - 60.0) < 0.005 * 60.0)
    # monotone approach: no dip on the way up, no overshoot after
    assert np.all(np.diff(v[:1500]) >= -1e-6)
    assert np.max(v) <= 60.0 * 1.002


@pytest.mark.parametrize("rule", ["normalised", "paper_raw"])
def test_q_int_and_r_move_a_design_along_its_rule(rule):
    lin = rigid_op_model()
    base = design_lqi(lin, dt_s=0.01, weights=rule)
    same_r = base.r  # the rule's own R_z
    # the rule's own values given explicitly: the same design, bit for bit
    q_rule = (1.0 if rule == "normalised" else None)
    if q_rule is not None:
        again = design_lqi(lin, dt_s=0.01, weights=rule, q_int=q_rule, r=same_r)
        assert np.array_equal(again.K_x, base.K_x) and again.K_i == base.K_i
    # a heavier R_z: a smaller gain; a heavier integrator weight: a larger integral gain
    gentle = design_lqi(lin, dt_s=0.01, weights=rule, r=10.0 * same_r)
    assert np.linalg.norm(gentle.K_x) < np.linalg.norm(base.K_x)
    assert abs(gentle.K_i) < abs(base.K_i)
    integ = design_lqi(lin, dt_s=0.01, weights=rule, q_int=100.0 * base.q_diag[-1]
                       if rule == "paper_raw" else 100.0)
    assert abs(integ.K_i) > abs(base.K_i)
    with pytest.raises(ValueError, match=r"q_int: -1.0, accepted a finite weight > 0"):
        design_lqi(lin, dt_s=0.01, weights=rule, q_int=-1.0)
