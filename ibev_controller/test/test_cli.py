"""ibev-design CLI."""

import json

import pytest

from ibev_controller.cli import main

pytest.importorskip("ibev_msgs_py.paper")


def run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_design_smk1_paper_json(capsys):
    out = run_json(capsys, ["--model", "SMK-1", "--source", "paper", "--json"])
    assert out["model"] == "SMK-1" and out["mode"] == "speed"
    assert [round(v, 4) for v in out["K_z"]] == [0.0008, 0.0222, -0.0316]
    assert out["printed_K_z"] == [0.008, 0.022, -0.032]
    assert out["excluded"] == []
    assert all(re < 0 for re, _ in out["poles_continuous"])
    assert "warning" in out


def test_design_imk1_with_kalman_reports_exclusion_and_estimator(capsys):
    out = run_json(capsys, ["--model", "IMK-1", "--source", "paper", "--estimator", "kalman",
                            "--json"])
    assert [e["state"] for e in out["excluded"]] == ["SOC_n"]
    assert "pure integrator" in out["excluded"][0]["reason"]
    est = out["estimator"]
    assert est["kind"] == "kalman"
    assert est["L_continuous"][0] == pytest.approx(36.48, rel=1e-3)   # R_ww = R_vv = 0.2
    assert len(est["L_discrete"]) == 5
    assert all(re < 0 for re, _ in est["poles_continuous"])


def test_custom_weights_and_text_output(capsys):
    assert main(["--model", "SMK-1", "--source", "paper", "--q-diag", "1", "1", "4",
                 "--r", "1"]) == 0
    text = capsys.readouterr().out
    assert "K_z = [" in text and "x_i" in text
    out = run_json(capsys, ["--model", "SMK-1", "--source", "paper", "--q-diag", "1", "1", "4",
                            "--r", "1", "--json"])
    assert abs(out["K_i_continuous"]) == pytest.approx(2.0)   # sqrt(q_i / r)


def test_bad_weights_exit_2(capsys):
    assert main(["--model", "SMK-1", "--source", "paper", "--q-diag", "1", "--json"]) == 2
    assert "q_diag" in capsys.readouterr().err


def test_design_linearized_source(capsys):
    pytest.importorskip("ibev_plant.linearize")
    out = run_json(capsys, ["--model", "IMK-3", "--source", "linearized", "--json"])
    assert out["source"] == "linearized"
    names = [e["state"] for e in out["excluded"]]
    assert names[0].startswith("rigid[0]") and "soc_frac" in names
    assert any(k.startswith("twist[") for k in out["kept_states"])   # the shaft stays in
    assert out["max_abs_pole_discrete"] < 1.0
    assert out["integrator_identity"]["abs_K_i_continuous"] == pytest.approx(
        out["integrator_identity"]["sqrt_q_i_over_r"], rel=1e-6)
    assert out["speed_to_output"] == pytest.approx(18.85, rel=1e-3)


@pytest.mark.parametrize("argv,rule,n_scales", [
    (["--model", "IMK-1"], "normalised", 6),
    (["--model", "IMK-1", "--weights", "paper_raw"], "paper_raw", 0),
    (["--model", "IMK-3", "--weights", "paper_normalised"], "paper_normalised", 11),
    (["--model", "SMK-1", "--source", "paper"], "paper_raw", 0),
])
def test_json_states_the_weighting_rule_and_scales(capsys, argv, rule, n_scales):
    pytest.importorskip("ibev_plant.linearize")
    out = run_json(capsys, argv + ["--json"])
    assert out["weights"]["rule"] == rule
    assert len(out["weights"].get("scales", [])) == n_scales
    assert any(f"weights rule {rule!r}" in n or f"weights rule '{rule}'" in n
               for n in out["notes"]) or rule == "paper_raw"


@pytest.mark.parametrize("model,chemistry", [("IMK-2", "leadacid"), ("IMT-4", "leadacid"),
                                             ("IMK-3", "liion"), ("SMK-1", "liion")])
def test_linearized_design_picks_the_models_own_parameter_set(capsys, model, chemistry):
    """No --battery: the design is the one on the catalogue's set (as ibev-sim uses it);
    --battery with the other set is a different design, so the default is not a no-op."""
    pytest.importorskip("ibev_plant")
    auto = run_json(capsys, ["--model", model, "--source", "linearized", "--json"])
    given = run_json(capsys, ["--model", model, "--source", "linearized", "--battery",
                              chemistry, "--json"])
    assert auto["K_z"] == given["K_z"]
    if model.startswith("IM"):
        other = "liion" if chemistry == "leadacid" else "leadacid"
        assert main(["--model", model, "--source", "linearized", "--battery", other,
                     "--json"]) == 2
        assert "needs a" in capsys.readouterr().err
