"""Linearization (numeric Jacobian vs closed form), operating point, paper matrices, CLI."""

import json
import math

import numpy as np
import pytest

from ibev_msgs_py import procs

from ibev_plant import kernels as K
from ibev_plant.cli import main
from ibev_plant.linearize import _newton, linearize, operating_point, paper_matrices
from ibev_plant.models import MODEL_NAMES, PURE_INTEGRATORS, make_model


def _roll_slope(params, v):
    """d/dv of the smoothed rolling force F_r v / sqrt(v^2 + eps^2)."""
    veh = params.vehicle
    eps = veh.v_eps_mps
    return veh.m_v_kg * veh.g_mps2 * veh.c_rr * eps ** 2 / (v * v + eps * eps) ** 1.5


def test_smk1_jacobian_equals_closed_form():
    lin = linearize("SMK-1")
    m = make_model("SMK-1")
    p, pr = m.p, m.params
    j, kt, r, l = p[K.P.J_RIG], p[K.P.K_T], p[K.P.R_M], p[K.P.L_M]
    g = pr.vehicle.r_w_m / pr.gear.n  # m/s per rad/s of motor
    v = lin.x_op[K.S.OMEGA_M] * g
    a_cf = np.array([[-(p[K.P.B_RIG] + g * g * _roll_slope(pr, v)) / j, kt / j],
                     [-p[K.P.K_E] / l, -r / l]])
    np.testing.assert_allclose(lin.A, a_cf, rtol=1e-6)
    np.testing.assert_allclose(lin.B, [0.0, pr.motor.k_c * 72.0 / l], rtol=1e-8)
    np.testing.assert_array_equal(lin.C, [1.0, 0.0])


def test_imk1_jacobian_equals_closed_form():
    lin = linearize("IMK-1")
    m = make_model("IMK-1")
    p, pr = m.p, m.params
    x, u = lin.x_op, lin.u_op
    kc, rd, l, j = p[K.P.K_C], p[K.P.LI_RD], p[K.P.L_M], p[K.P.J_RIG]
    bo = 2
    i = x[K.S.I_M]
    e = p[K.P.LI_A0] + (p[K.P.LI_A1] - p[K.P.LI_A0]) * x[bo + K.Li.SOC] - x[2] - x[3]
    g = pr.vehicle.r_w_m / pr.gear.n
    v = x[K.S.OMEGA_M] * g
    a = np.zeros((5, 5))
    a[0, 0] = -(p[K.P.B_RIG] + g * g * (2 * p[K.P.K_D] * v + _roll_slope(pr, v))) / j
    a[0, 1] = p[K.P.K_T] / j
    a[1, 0] = -p[K.P.K_E] / l
    a[1, 1] = (-p[K.P.R_M] - (kc * u) ** 2 * rd) / l
    a[1, 2] = a[1, 3] = -kc * u / l
    a[1, 4] = kc * u * (p[K.P.LI_A1] - p[K.P.LI_A0]) / l
    a[2, 1] = kc * u / p[K.P.LI_CT1]
    a[2, 2] = -1.0 / (p[K.P.LI_RT1] * p[K.P.LI_CT1])
    a[3, 1] = kc * u / p[K.P.LI_CT2]
    a[3, 3] = -1.0 / (p[K.P.LI_RT2] * p[K.P.LI_CT2])
    a[4, 1] = -kc * u / p[K.P.Q_CAP_C]
    np.testing.assert_allclose(lin.A, a, rtol=1e-5, atol=1e-9)
    b = np.array([0.0, kc * (e - 2 * rd * kc * u * i) / l, kc * i / p[K.P.LI_CT1],
                  kc * i / p[K.P.LI_CT2], -kc * i / p[K.P.Q_CAP_C]])
    np.testing.assert_allclose(lin.B, b, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_model_linearizes_with_integrators_excluded(name):
    lin = linearize(name)
    n = make_model(name).n_states
    assert lin.A.shape == (n, n) and lin.B.shape == (n,) and lin.C.shape == (n,)
    assert len(lin.state_names) == n and len(lin.state_units) == n
    for k, label in enumerate(lin.state_names):
        if label in lin.excluded:
            continue
        assert abs(lin.c[k]) < 1e-6, f"{label} not steady at the operating point"
    want = {"theta_m_rad", "theta_d_rad", "theta_w_rad", "soc_frac", "q_b_c"}
    assert set(lin.excluded) == want & set(lin.state_names)
    assert lin.speed_to_output > 0
    red = lin.reduced()
    assert not set(red.state_names) & want
    # the reduced model is stable (no pure integrators left)
    assert np.all(np.linalg.eigvals(red.A).real < 0)


def test_speed_to_output_is_n_over_rw():
    lin = linearize("IMK-1")
    m = make_model("IMK-1")
    assert lin.speed_to_output == pytest.approx(m.params.gear.n / m.params.vehicle.r_w_m)


def test_cli_paper_smk1(capsys):
    assert main(["--model", "SMK-1", "--source", "paper", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["A"] == [[-19.82, 8.34], [-3.76, -3.65]]
    assert doc["B"] == [0.0, 905.9]  # as printed
    assert doc["source"] == "paper"
    assert any("294.1" in f and "NOT applied" in f for f in doc["fixes"])


def test_cli_paper_fixed_applies_reading_fix(capsys):
    assert main(["--model", "SMK-1", "--source", "paper", "--fixed", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["B"] == [0.0, 294.1]
    assert doc["fixes"] and "NOT applied" not in doc["fixes"][0]


def test_cli_linearized_json_round_trips_through_the_loader(tmp_path, capsys):
    from ibev_msgs_py.linear_model import LinearModel

    out = tmp_path / "imk1.json"
    assert main(["--model", "IMK-1", "--speed-kmh", "50", "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["state_names"] == ["omega_m_radps", "i_m_a", "v_c1_v", "v_c2_v", "soc_frac"]
    assert doc["x_op"][0] == pytest.approx(50 / 3.6 * 5.278 / 0.28, rel=1e-3)
    loaded = LinearModel.load(out)
    np.testing.assert_array_equal(loaded.A, linearize("IMK-1", speed_kmh=50.0).A)


def test_cli_unknown_model_lists_names(capsys):
    assert main(["--model", "XYZ-1", "--json"]) == 2
    err = capsys.readouterr().err
    assert "model: 'XYZ-1' is not accepted; accepted: SMK-1, SMK-2, IMK-1" in err
    assert "IMT-4" in err


def test_paper_torque_twin_uses_torque_row():
    lin = paper_matrices("SMT-1")
    np.testing.assert_array_equal(lin.C, [0.0, 0.078])
    assert lin.output_name == "T_m"


def test_operating_point_bad_speed():
    with pytest.raises(ValueError, match=r"speed_kmh = -5\.0; accepted: \(0, 200\] km/h"):
        linearize("IMK-1", speed_kmh=-5.0)


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("speed_kmh", [5.0, 60.0, 90.0])
def test_operating_point_is_a_steady_state(name, speed_kmh):
    model = make_model(name)
    x_op, u_op = operating_point(model, speed_kmh)
    f = model.derivatives(0.0, x_op, u_op, model.p, grade_frac=0.0)
    moving = [i for i, s in enumerate(model.state_names) if s not in PURE_INTEGRATORS]
    assert np.max(np.abs(f[moving])) < 1e-7
    assert x_op[K.S.OMEGA_M] == pytest.approx(speed_kmh / 3.6 * model.motor_speed_per_vehicle_speed())
    assert 0.0 < u_op <= 1.0


def test_operating_point_out_of_reach_is_refused_with_the_speed():
    with pytest.raises(RuntimeError, match=r"IMK-1, 150\.0 km/h\): no steady cruise found"):
        operating_point(make_model("IMK-1"), 150.0)


def test_newton_solves_a_coupled_system_and_reports_a_root_that_does_not_exist():
    z, r = _newton(lambda z: np.array([z[0] ** 2 + z[1] - 3.0, z[0] - z[1] + 1.0]),
                   np.array([5.0, -5.0]))
    np.testing.assert_allclose(z, [1.0, 2.0], rtol=1e-12)
    assert np.max(np.abs(r)) < 1e-10
    _, r = _newton(lambda z: np.array([z[0] ** 2 + 1.0]), np.array([0.3]))  # no real root
    assert not np.max(np.abs(r)) < 1e-7


def test_smk2_jacobian_equals_closed_form():
    lin = linearize("SMK-2")
    m = make_model("SMK-2")
    p, pr = m.p, m.params
    P = K.P
    ng, nt, jm, jt, jw = p[P.N_G], p[P.N_T], p[P.J_M], p[P.J_T], p[P.J_F2]
    kps, bps, kds, bds = p[P.K_PS], p[P.B_PS], p[P.K_DS], p[P.B_DS]
    rw = p[P.R_W]
    v = lin.x_op[K.S.OMEGA_W] * rw
    a = np.zeros((7, 7))
    a[0] = [-(p[P.B_M] + bps / ng ** 2) / jm, p[P.K_T] / jm, bps / (ng * jm), 0,
            -kps / (ng ** 2 * jm), kps / (ng * jm), 0]
    a[1, :2] = [-p[P.K_E] / p[P.L_M], -p[P.R_M] / p[P.L_M]]
    a[2] = [bps / (ng * jt), 0, -(bps + p[P.B_T] + bds / nt ** 2) / jt, bds / (nt * jt),
            kps / (ng * jt), -(kps + kds / nt ** 2) / jt, kds / (nt * jt)]
    a[3] = [0, 0, bds / (nt * jw), -(bds + p[P.B_W] + rw * rw * _roll_slope(pr, v)) / jw, 0,
            kds / (nt * jw), -kds / jw]
    a[4, 0] = a[5, 2] = a[6, 3] = 1.0
    np.testing.assert_allclose(lin.A, a, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_paper_matrices_for_every_name(name):
    lin = paper_matrices(name)
    n = len(lin.state_names)
    assert lin.A.shape == (n, n) and lin.B.shape == (n,) and lin.C.shape == (n,)
    assert lin.source == "paper" and lin.notes


def test_console_script_prints_the_printed_smk1_matrix():
    import shutil
    import sys
    from pathlib import Path

    exe = shutil.which("ibev-linearize") or str(Path(sys.executable).parent / "ibev-linearize")
    res = procs.run([exe, "--model", "SMK-1", "--source", "paper", "--json"], 600.0)
    assert res.returncode == 0, res.describe()
    assert json.loads(res.stdout)["A"] == [[-19.82, 8.34], [-3.76, -3.65]]


def test_json_is_strict(capsys):
    assert main(["--model", "SMK-1", "--source", "paper", "--json"]) == 0
    text = capsys.readouterr().out
    doc = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    assert doc["x_op"] == [None, None] and doc["u_op"] is None


def test_linearize_at_a_chosen_point_matches_cruise_linearization():
    from ibev_plant.linearize import linearize_at

    ref = linearize("IMK-3")
    got = linearize_at("IMK-3", ref.x_op, ref.u_op)
    np.testing.assert_allclose(got.A, ref.A, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.B, ref.B, rtol=1e-9)
    # off-equilibrium: c carries the drift
    x = ref.x_op.copy()
    x[K.S.I_M] += 50.0
    off = linearize_at("IMK-3", x, ref.u_op)
    assert off.c[K.S.OMEGA_M] > 0
    with pytest.raises(ValueError, match=r"x_op: shape \(3,\), expected \(10,\) for IMK-3"):
        linearize_at("IMK-3", [1.0, 2.0, 3.0], 0.3)
