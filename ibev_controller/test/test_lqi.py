"""LQI design and law: analytic cases, exclusion of pure integrators, saturation, anti-windup."""

import math

import numpy as np
import pytest
import scipy.linalg

from ibev_controller.lqi import (TRACKING_TIME_S, LqiController, augment, design_lqi,
                                 uncontrollable_modes, zoh)
from ibev_msgs_py.linear_model import LinearModel


def first_order(a=2.0, b=3.0, x_op=0.0, u_op=0.0):
    return {"A": [[-a]], "B": [b], "C": [1.0], "x_op": [x_op], "u_op": u_op,
            "c": [a * x_op - b * u_op], "state_names": ["omega_m_radps"]}


@pytest.mark.parametrize("a,b,q1,q2,r", [(2.0, 3.0, 1.0, 1.0, 1.0), (0.5, 10.0, 4.0, 0.3, 20.0),
                                         (-1.0, 1.0, 1.0, 9.0, 0.5)])
def test_first_order_lqi_matches_closed_form(a, b, q1, q2, r):
    # x' = -a x + b u, y = x; the ARE of (33) solved by hand:
    # p12 = -sqrt(q2 r)/b, (b^2/r) p11^2 + 2 a p11 + 2 p12 - q1 = 0
    d = design_lqi(first_order(a, b), q_diag=[q1, q2], r=r)
    p12 = -np.sqrt(q2 * r) / b
    beta = b * b / r
    p11 = (-2 * a + np.sqrt(4 * a * a + 4 * beta * (q1 - 2 * p12))) / (2 * beta)
    assert d.K_x_continuous[0] == pytest.approx(b * p11 / r, rel=1e-9)
    assert d.K_i_continuous == pytest.approx(b * p12 / r, rel=1e-9)
    assert np.all(d.poles.real < 0)


def test_double_integrator_lqi_solves_the_ARE():
    lin = {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [0.0, 1.0], "C": [1.0, 0.0]}
    d = design_lqi(lin, q_diag=[1.0, 2.0, 5.0], r=0.5)
    A_z, B_z = augment(np.array(lin["A"]), np.array(lin["B"]), np.array(lin["C"]))
    P = scipy.linalg.solve_continuous_are(A_z, B_z, np.diag([1.0, 2.0, 5.0]), np.array([[0.5]]))
    Q = np.diag([1.0, 2.0, 5.0])
    residual = Q + A_z.T @ P + P @ A_z - P @ B_z @ B_z.T @ P / 0.5
    assert np.max(np.abs(residual)) < 1e-9
    np.testing.assert_allclose(d.K_z, (B_z.T @ P / 0.5).ravel(), rtol=1e-10)
    assert d.excluded == ()  # the measured position is an integrator but C != 0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_integrator_gain_identity_random_models(seed):
    rng = np.random.default_rng(seed)
    n = 4
    A = rng.normal(size=(n, n)) - 2 * np.eye(n)
    B = rng.normal(size=n)
    C = rng.normal(size=n)
    q = rng.uniform(0.1, 10, size=n + 1)
    r = float(rng.uniform(0.1, 10))
    d = design_lqi({"A": A, "B": B, "C": C}, q_diag=q, r=r)
    assert abs(d.K_i_continuous) == pytest.approx(np.sqrt(q[-1] / r), rel=1e-8)


def soc_model():
    # omega, i, soc: soc' = -i/Q (pure integrator) and soc feeds the current row (EMF)
    A = np.array([[-0.5, 20.0, 0.0], [-2.0, -5.0, 0.3], [0.0, -0.01, 0.0]])
    return {"A": A, "B": [0.0, 50.0, 0.0], "C": [1.0, 0.0, 0.0],
            "state_names": ["omega_m_radps", "i_m_a", "soc_frac"]}


def test_pure_integrator_makes_full_problem_unsolvable_and_is_excluded():
    lin = soc_model()
    A_z, B_z = augment(lin["A"], np.array(lin["B"]), np.array(lin["C"]))
    bad = uncontrollable_modes(A_z, B_z)
    assert len(bad) == 1 and abs(bad[0]) < 1e-9
    with pytest.raises((np.linalg.LinAlgError, ValueError)):
        K = scipy.linalg.solve_continuous_are(A_z, B_z, np.eye(4), np.array([[1.0]]))
        # if a solution is returned anyway it cannot be stabilising
        if np.all(np.linalg.eigvals(A_z - B_z @ (B_z.T @ K)).real < -1e-9):
            raise AssertionError("unexpected stabilising solution")
        raise ValueError("not stabilising")
    d = design_lqi(lin, q_diag=[1, 1, 1, 1], r=1.0)
    assert [s for s, _ in d.excluded] == ["soc_frac"]
    assert "pure integrator" in d.excluded[0][1]
    assert d.K_x[2] == 0.0 and d.K_x_continuous[2] == 0.0
    assert d.kept == ("omega_m_radps", "i_m_a")
    assert any("zero gain" in n for n in d.notes)
    assert np.all(d.poles.real < 0)


def two_mass_model(k_nm_per_rad=400.0):
    # motor inertia (omega_1, i) -- shaft spring k (theta_1 - theta_2) -- load inertia omega_2
    k = k_nm_per_rad
    A = np.array([[-0.1, 2.0, 0.0, -k, k],
                  [-1.0, -5.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, -0.5, k / 4, -k / 4],
                  [1.0, 0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0, 0.0, 0.0]])
    return {"A": A, "B": [0.0, 20.0, 0.0, 0.0, 0.0], "C": [1.0, 0.0, 0.0, 0.0, 0.0],
            "state_names": ["omega_1_radps", "i_a", "omega_2_radps", "theta_1_rad", "theta_2_rad"],
            "excluded": ["theta_1_rad", "theta_2_rad"]}


def test_absolute_angles_eliminated_as_a_rigid_direction_keeping_the_twist():
    lin = two_mass_model()
    d = design_lqi(lin, q_diag=[1, 1, 1, 1, 1, 10], r=1.0, dt_s=0.001)
    assert len(d.excluded) == 1 and d.excluded[0][0].startswith("rigid[0]")
    v = np.array([0, 0, 0, 1.0, 1.0]) / np.sqrt(2)
    assert abs(d.K_x @ v) < 1e-9                         # no gain on the rigid rotation
    assert abs(d.K_x[3]) > 1e-6                           # but a gain on the twist
    assert d.K_x[3] == pytest.approx(-d.K_x[4], rel=1e-9)
    assert d.basis.shape == (5, 4)
    assert abs(d.K_i_continuous) == pytest.approx(np.sqrt(10.0), rel=1e-9)
    assert abs(d.K_x_continuous @ v) < 1e-9
    # the sampled loop on the full model: everything but the rigid rotation settles
    y, u, sat, _ = simulate(d, lin, 5.0, 20000, 0.001, u_min=-1e3, u_max=1e3)
    assert y[-1] == pytest.approx(5.0, rel=1e-4)


def test_producer_flagged_exclusion_is_respected():
    lin = dict(soc_model(), excluded=["soc_frac"])
    d = design_lqi(lin, q_diag=[1, 1, 1, 1], r=1.0)  # all-states q_diag, soc entry dropped
    assert d.q_diag.tolist() == [1, 1, 1]
    assert "flagged by the model producer" in d.excluded[0][1]


def test_unfixable_model_raises_naming_the_problem():
    # an unstable mode that the input cannot reach and no integrator candidate
    lin = {"A": [[1.0, 0.0], [0.0, -1.0]], "B": [0.0, 1.0], "C": [0.0, 1.0]}
    with pytest.raises(ValueError, match="no stabilising solution"):
        design_lqi(lin, q_diag=[1, 1, 1], r=1.0)


@pytest.mark.parametrize("kw,match", [({"r": -1.0}, "r: -1.0"), ({"q_diag": [1.0]}, "q_diag: 1 entries"),
                                      ({"dt_s": 0.0}, "dt_s: 0.0")])
def test_bad_arguments_name_the_field(kw, match):
    args = {"q_diag": [1.0, 1.0], "r": 1.0}
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        design_lqi(first_order(), **args)


def test_default_weights_need_a_known_model():
    with pytest.raises(ValueError, match="no paper weights"):
        design_lqi(first_order())
    d = design_lqi(first_order(), model="IMK-1")
    assert d.r == 0.1 and d.q_diag.tolist() == [1.0, 1.0]
    t = design_lqi(first_order(), model="IMT-2")
    assert t.r == 10.0 and t.q_diag.tolist() == [0.1, 1.0e4]
    assert any("assumed" in n for n in t.notes)


def reference_step(ctl_state, K_x, K_i, C, x_op, u_op, u_min, u_max, dt, x_hat, r):
    """The law exactly as written in the LqiController docstring."""
    dx = x_hat - x_op
    e = r - float(np.dot(C, x_hat))
    if not ctl_state["started"]:
        ctl_state["xi"] = (u_op - float(np.dot(K_x, dx)) - 0.0) / K_i
        ctl_state["started"] = True
    v = u_op - float(np.dot(K_x, dx)) - K_i * ctl_state["xi"]
    u = min(max(v, u_min), u_max)
    sat = u != v
    if (not sat) or (v > u_max and K_i * e > 0) or (v < u_min and K_i * e < 0):
        ctl_state["xi"] = ctl_state["xi"] + dt * e
    return u


def test_step_matches_documented_equations_bit_for_bit():
    rng = np.random.default_rng(7)
    lin = dict(soc_model(), x_op=[100.0, 50.0, 0.9], u_op=0.3)
    d = design_lqi(lin, q_diag=[1, 1, 1, 1], r=0.01, dt_s=0.01)
    ctl = LqiController(d, u_min=-1, u_max=1)
    st = {"started": False, "xi": 0.0}
    for _ in range(300):
        x = rng.normal(size=3) * [50, 30, 0.1] + [100, 50, 0.9]
        r = float(rng.uniform(0, 200))
        u1 = ctl.step(x, r)
        u2 = reference_step(st, d.K_x, d.K_i, d.C, d.x_op, d.u_op, -1.0, 1.0, 0.01, x, r)
        assert u1 == u2
        assert ctl.integrator == st["xi"]


def test_bumpless_start_from_standstill():
    lin = dict(first_order(2.0, 3.0, x_op=50.0, u_op=0.4))
    d = design_lqi(lin, q_diag=[1, 1], r=1.0)
    ctl = LqiController(d)
    assert ctl.step(np.array([0.0]), 0.0) == 0.0


def simulate(design, lin, r, n_steps, dt, u_min=-1.0, u_max=1.0, x0=None):
    dm = LinearModel.coerce(lin)
    Ad, Bd, cd = zoh(dm.A, dm.B, dm.c_abs, dt)
    ctl = LqiController(design, u_min=u_min, u_max=u_max, dt_s=dt)
    x = np.zeros(dm.n_states) if x0 is None else np.asarray(x0, float)
    ys, us, sats = [], [], []
    for _ in range(n_steps):
        u = ctl.step(x, r)
        x = Ad @ x + Bd * u + cd
        ys.append(dm.C @ x)
        us.append(u)
        sats.append(ctl.saturated)
    return np.array(ys), np.array(us), np.array(sats), ctl


def test_affine_model_tracks_with_zero_steady_state_error():
    lin = dict(soc_model(), x_op=[100.0, 5.0, 0.8], u_op=0.2)
    dm = LinearModel.coerce(lin)
    # affine offset such that x_op is an equilibrium of the (non-soc) rows at u_op
    c = -(dm.A @ dm.x_op + dm.B * dm.u_op)
    c[2] = 0.0
    lin["c"] = c
    d = design_lqi(lin, q_diag=[1, 1, 1, 10], r=0.1, dt_s=0.01)
    y, u, sat, _ = simulate(d, lin, 80.0, 3000, 0.01, u_min=-50, u_max=50)
    assert y[-1] == pytest.approx(80.0, rel=1e-4)
    assert not sat.any()


class WindupController(LqiController):
    """Same law, integrating always (no anti-windup), to show what conditional integration buys."""

    def step(self, x_hat, r):
        xi_before = self.integrator
        u = super().step(x_hat, r)
        e = float(r) - float(np.dot(self.C, np.asarray(x_hat, float)))
        if self.integrator == xi_before and self.started:
            self.integrator = xi_before + self.dt_s * e
        return u


def test_anti_windup_freezes_integrator_and_limits_overshoot():
    lin = first_order(1.0, 1.0)
    d = design_lqi(lin, q_diag=[1.0, 100.0], r=1.0, dt_s=0.01)
    dm = LinearModel.coerce(lin)
    Ad, Bd, cd = zoh(dm.A, dm.B, dm.c_abs, 0.01)
    peaks = {}
    for cls in (LqiController, WindupController):
        ctl = cls(d, u_min=-1, u_max=1)
        x = np.zeros(1)
        ys, frozen_ok, n_sat = [], True, 0
        for _ in range(3000):
            xi0 = ctl.integrator
            u = ctl.step(x, 0.8)
            if cls is LqiController and ctl.saturated and ctl.u_unsat > 1.0:
                e = 0.8 - x[0]
                frozen_ok &= (ctl.integrator == xi0) or (d.K_i * e > 0)
            n_sat += ctl.saturated
            assert -1.0 <= u <= 1.0
            x = Ad @ x + Bd * u + cd
            ys.append(x[0])
        peaks[cls.__name__] = max(ys)
        assert ys[-1] == pytest.approx(0.8, rel=1e-3)
        assert n_sat > 10  # the limit is really active
        assert frozen_ok
    assert peaks["LqiController"] < 0.8 * 1.05
    assert peaks["WindupController"] > peaks["LqiController"] + 0.01


def test_controller_argument_validation():
    d = design_lqi(first_order(), q_diag=[1, 1], r=1.0)
    with pytest.raises(ValueError, match="u_min, u_max"):
        LqiController(d, u_min=1.0, u_max=-1.0)
    with pytest.raises(ValueError, match="u_start"):
        LqiController(d, u_start=2.0)
    with pytest.raises(ValueError, match="speed_to_output"):
        LqiController(d).reference_from_speed(10.0)


def test_sampled_poles_inside_unit_circle_and_reported():
    d = design_lqi(first_order(), q_diag=[1, 1], r=1.0, dt_s=0.01)
    assert np.max(np.abs(d.poles_discrete)) < 1.0
    out = d.to_dict()
    assert out["integrator_identity"]["abs_K_i_continuous"] == pytest.approx(1.0)
    assert out["max_abs_pole_discrete"] < 1.0


@pytest.mark.parametrize("dt_s", [1e-2, 1e-3, 1e-4])
def test_discrete_law_tends_to_continuous_gain(dt_s):
    d = design_lqi(first_order(2.0, 3.0), q_diag=[1.0, 4.0], r=0.5, dt_s=dt_s)
    assert d.law == "dlqr"
    # O(dt) convergence of the sampled-cost LQR to the continuous one
    np.testing.assert_allclose(d.K_zd, d.K_z, rtol=20 * dt_s * max(1.0, np.max(np.abs(d.poles))))
    s = design_lqi(first_order(2.0, 3.0), q_diag=[1.0, 4.0], r=0.5, dt_s=dt_s, law="sampled")
    np.testing.assert_array_equal(s.K_zd, s.K_z)


def test_discrete_law_stable_where_sampling_the_continuous_gain_is_not():
    # a fast current loop (B ~ 2e4 per unit duty, as the SI IBEV models): continuous poles
    # far beyond 1/dt
    lin = {"A": [[-0.02, 0.036], [-22.9, -3.65]], "B": [0.0, 2.1e4], "C": [1.0, 0.0]}
    d = design_lqi(lin, q_diag=[1.0, 1.0, 1.0], r=0.1, dt_s=0.01)
    assert np.max(np.abs(d.poles_sampled_continuous)) > 1.0
    assert np.max(np.abs(d.poles_discrete)) < 1.0
    assert any("discrete LQR law" in n for n in d.notes)
    y, u, sat, _ = simulate(d, {**lin, "state_names": ["w", "i"]}, 50.0, 30000, 0.01,
                            u_min=-1e3, u_max=1e3)
    assert y[-1] == pytest.approx(50.0, rel=1e-4)
    with pytest.raises(ValueError, match="law: 'euler'"):
        design_lqi(lin, q_diag=[1.0, 1.0, 1.0], r=0.1, law="euler")


def test_current_limit_condition_freezes_integrator():
    lin = dict(soc_model())
    lin["state_names"] = ["omega_m_radps", "i_m_a", "soc_frac"]
    d = design_lqi(lin, q_diag=[1, 1, 1, 1], r=1.0)
    ctl = LqiController(d, u_min=-1e9, u_max=1e9, i_limits_a=(-300.0, 700.0), bumpless=False)
    ctl.step(np.array([0.0, 700.0, 0.9]), 100.0)      # e > 0 and -K_i e > 0: into the limit
    assert ctl.integrator == 0.0
    ctl.step(np.array([0.0, 100.0, 0.9]), 100.0)
    assert ctl.integrator == pytest.approx(0.01 * 100.0)
    with pytest.raises(ValueError, match="i_state"):
        LqiController(d, i_limits_a=(-1.0, 1.0), i_state="current")
    with pytest.raises(ValueError, match="i_limits_a"):
        LqiController(d, i_limits_a=(1.0, 2.0))


def test_current_condition_can_be_one_sided():
    from ibev_controller.lqi import design_lqi as dl
    d = dl({"A": [[-1.0, 1.0], [-1.0, -5.0]], "B": [0.0, 10.0], "C": [1.0, 0.0],
            "state_names": ["omega_m_radps", "i_m_a"]}, q_diag=[1, 1, 1], r=1.0)
    ctl = LqiController(d, i_limits_a=(-np.inf, 700.0), u_min=-1e6, u_max=1e6)
    assert ctl.i_lo_trip == -np.inf and ctl.i_hi_trip == pytest.approx(686.0)
    ctl.step(np.array([0.0, 0.0]), 0.0)
    xi0 = ctl.integrator
    ctl.step(np.array([5.0, -1e5]), 0.0)     # far below any regen limit, error pulls down
    assert ctl.integrator != xi0             # still integrates: no lower freeze


def test_a_trace_of_a_weakly_coupled_state_does_not_spoil_the_rigid_direction(monkeypatch):
    """On the fitted lead-acid vehicle the battery charge q_b couples so weakly (EMF slope
    per coulomb) that the SVD's rigid rotation of the shaft angles carries a 4e-8 trace of
    it; kept, that trace merges q_b's weight (1/360000^2) with the angles' in one twist and
    the design refuses the weights. The direction without the trace is still null."""
    from ibev_msgs_py import linear_model as lm
    from ibev_plant.linearize import linearize
    from ibev_plant.params import named_params

    lin = linearize("IMK-4", named_params("paper_fit_leadacid"))
    N = lm.rigid_directions(lin.A, lin.C)
    support = [lin.state_names[i] for i in np.flatnonzero(N[:, 0])]
    assert support == ["theta_m_rad", "theta_d_rad", "theta_w_rad"]
    design_lqi(lin, model="IMK-4")  # designs

    monkeypatch.setattr(lm, "RIGID_SNAP", 0.0)  # counter-example: keep the trace
    N = lm.rigid_directions(lin.A, lin.C)
    assert "q_b_c" in [lin.state_names[i] for i in np.flatnonzero(N[:, 0])]
    with pytest.raises(ValueError, match="weights over combined states must be uniform"):
        design_lqi(lin, model="IMK-4")


def _imk1_design(dt_s=0.01):
    from ibev_plant.linearize import linearize
    lin = linearize("IMK-1")
    return design_lqi(lin, dt_s=dt_s, model="IMK-1")


def _limited_run(ctl, x, r, n, u_lim, u_a_known=True):
    """``n`` periods on state ``x`` towards ``r``; the drive applies at most ``u_lim`` of each
    command (``u_a`` of the last command handed to the law, NaN if not ``u_a_known``)."""
    u_a, out = math.nan, []
    for _ in range(n):
        u = ctl.step(x, r, u_a if u_a_known else math.nan)
        u_a = min(u, u_lim)
        out.append((u, ctl.u_unsat, ctl.integrator))
    return np.array(out)


def test_the_paper_law_tracks_the_applied_duty():
    d = _imk1_design()
    ctl = LqiController(d, bumpless=False)
    assert ctl.tracks_applied_duty
    assert ctl.k_b == pytest.approx(0.01 / TRACKING_TIME_S)
    x = np.array(d.x_op, dtype=float)
    r = float(d.C @ x) + 50.0                   # 50 rad/s below the reference
    ctl.step(x, r)
    xi0, v0 = ctl.integrator, ctl.u_unsat
    u_a = 0.5 * min(v0, 1.0)                    # the drive applied half the command
    ctl.step(x, r, u_a)
    gap = v0 - u_a if v0 > 0 else 0.0
    assert gap > 0
    # tracking of the gap, then the integration of the error (the drive limits: no freeze)
    assert ctl.integrator == pytest.approx(xi0 + ctl.k_b * gap / d.K_i + 0.01 * 50.0,
                                           rel=1e-12)


def test_while_the_drive_limits_the_command_settles_instead_of_winding_up():
    d = _imk1_design()
    x = np.array(d.x_op, dtype=float)
    r = float(d.C @ x) + 5.0                    # a small error: v settles inside the clip
    run = _limited_run(LqiController(d, bumpless=False), x, r, 2000, u_lim=0.2)
    v = run[:, 1]
    # v tends to u_a + |K_i e| T_t: the applied duty plus the error's tracking offset
    assert v[-1] == pytest.approx(0.2 + abs(d.K_i) * 5.0 * TRACKING_TIME_S, rel=1e-6)
    assert run[-1, 0] < 0.3
    # counter-example: the same law not told the applied duty integrates the error up to
    # the duty clip and stays there, asking five times what the drive gives
    free = _limited_run(LqiController(d, bumpless=False), x, r, 2000, u_lim=0.2,
                        u_a_known=False)
    assert free[-1, 0] == 1.0 and free[-1, 1] >= 1.0


def test_above_the_duty_clip_the_command_stays_on_it():
    d = _imk1_design()
    x = np.array(d.x_op, dtype=float)
    r = float(d.C @ x) + 100.0                  # K_i e T_t >> 1: v settles above the clip
    run = _limited_run(LqiController(d, bumpless=False), x, r, 500, u_lim=0.2)
    assert np.all(run[100:, 0] == 1.0)          # no switching on and off the clip
    assert np.isfinite(run[-1, 2]) and run[-1, 1] == pytest.approx(
        0.2 + abs(d.K_i) * 100.0 * TRACKING_TIME_S, rel=1e-6)


def test_with_the_applied_duty_the_current_trip_is_off():
    lin = dict(soc_model())
    lin["state_names"] = ["omega_m_radps", "i_m_a", "soc_frac"]
    d = design_lqi(lin, q_diag=[1, 1, 1, 1], r=1.0)
    ctl = LqiController(d, u_min=-1e9, u_max=1e9, i_limits_a=(-300.0, 700.0), bumpless=False)
    ctl.step(np.array([0.0, 100.0, 0.9]), 100.0)
    xi0, v0 = ctl.integrator, ctl.u_unsat
    ctl.step(np.array([0.0, 700.0, 0.9]), 100.0, v0)  # at the trip, but the drive applied v0
    assert ctl.integrator == pytest.approx(xi0 + 0.01 * 100.0)
