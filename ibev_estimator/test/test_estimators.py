"""Estimators: analytic Riccati cases, the printed IMK-1 Kalman gain, convergence, noise RMS."""

import numpy as np
import pytest
import scipy.linalg

from ibev_estimator import ESTIMATOR_KINDS, continuous_kalman, make_estimator
from ibev_msgs_py import catalogue
from ibev_estimator.base import van_loan_q, zoh


@pytest.mark.parametrize("a,b,c,q,r", [(1.0, 1.0, 1.0, 1.0, 1.0), (0.3, 2.0, 1.5, 0.2, 0.7),
                                       (-0.5, 1.0, 2.0, 3.0, 0.1)])
def test_scalar_continuous_kalman_closed_form(a, b, c, q, r):
    # x' = -a x + b w, y = c x + v: 0 = -2 a p + b^2 q - c^2 p^2 / r
    L, P, poles = continuous_kalman(np.array([[-a]]), np.array([b]), np.array([c]), q, r)
    p = r * (-2 * a + np.sqrt(4 * a * a + 4 * c * c * b * b * q / r)) / (2 * c * c)
    assert P[0, 0] == pytest.approx(p, rel=1e-9)
    assert L[0] == pytest.approx(p * c / r, rel=1e-9)
    assert poles[0].real == pytest.approx(-a - L[0] * c, rel=1e-9)


def test_scalar_discrete_stationary_kalman_closed_form():
    a, b, c, q, r, dt = 0.8, 1.5, 2.0, 0.4, 0.3, 0.05
    est = make_estimator("kalman", {"A": [[-a]], "B": [b], "C": [c]}, dt, r_ww=q, r_vv=r)
    phi = np.exp(-a * dt)
    Qd = b * b * q * (1 - np.exp(-2 * a * dt)) / (2 * a)
    Rd = r
    assert est.Qd[0, 0] == pytest.approx(Qd, rel=1e-9)
    # scalar DARE: p = phi^2 p Rd / (c^2 p + Rd) + Qd  ->  c^2 p^2 + (Rd - phi^2 Rd - c^2 Qd) p - Qd Rd = 0
    k1 = Rd * (1 - phi * phi) - c * c * Qd
    p = (-k1 + np.sqrt(k1 * k1 + 4 * c * c * Qd * Rd)) / (2 * c * c)
    assert est.P_prior[0, 0] == pytest.approx(p, rel=1e-8)
    assert est.gain[0] == pytest.approx(p * c / (c * c * p + Rd), rel=1e-8)


def test_van_loan_matches_quadrature():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3)) - np.eye(3)
    G = rng.normal(size=3)
    dt = 0.2
    s = np.linspace(0, dt, 401)
    integrand = [scipy.linalg.expm(A * si) @ np.outer(G, G) @ scipy.linalg.expm(A.T * si) for si in s]
    Q_num = np.trapezoid(np.array(integrand), s, axis=0) * 0.7
    np.testing.assert_allclose(van_loan_q(A, G, 0.7, dt), Q_num, rtol=1e-5, atol=1e-6)


paper = pytest.importorskip("ibev_msgs_py.paper")


def imk1():
    pm = paper.printed_model("IMK-1")
    return {"A": pm["A"], "B": pm["B"], "C": pm["C_speed"], "state_names": pm["state_names"]}


def test_imk1_printed_kalman_gain_with_noise_ratio_0382():
    lin = imk1()
    L, _, poles = continuous_kalman(lin["A"], lin["B"], lin["C"], 0.382, 1.0)
    np.testing.assert_allclose(L, paper.KALMAN_IMK1["L_kf"], rtol=0.01)
    assert np.all(poles.real < 0)


def test_imk1_kalman_gain_with_the_stated_noise_values():
    # what R_ww = R_vv = 0.2 (the paper's text) actually gives, next to the printed gain
    lin = imk1()
    L, _, _ = continuous_kalman(lin["A"], lin["B"], lin["C"], 0.2, 0.2)
    np.testing.assert_allclose(L, [36.48, 0.640, 6.701, 6.701, 6.689], rtol=1e-3)
    assert L[0] / paper.KALMAN_IMK1["L_kf"][0] == pytest.approx(1.339, rel=1e-3)
    est = make_estimator("kalman", lin, 0.01)
    np.testing.assert_allclose(est.L_continuous, L, rtol=1e-9)


def affine_model():
    # omega, i, v_c (RC), soc: a physical-looking IBEV-like model with an offset
    A = np.array([[-0.4, 16.0, 0.0, 0.0], [-2.0, -8.0, -2.0, 1.0],
                  [0.0, 0.05, -0.3, 0.0], [0.0, -1e-4, 0.0, 0.0]])
    B = np.array([0.0, 60.0, 0.0, 0.0])
    C = np.array([1.0, 0.0, 0.0, 0.0])
    c = np.array([-1.0, 0.5, 0.0, 0.0])
    return {"A": A, "B": B, "C": C, "c": c, "state_names": ["omega", "i", "vc", "soc"]}


@pytest.mark.parametrize("kind", ["kalman", "kalman_tv", "luenberger4", "luenberger5"])
def test_estimators_converge_without_noise(kind):
    lin = affine_model()
    dt = 0.01
    Ad, Bd, cd = zoh(lin["A"], lin["B"], lin["c"], dt)
    x = np.array([50.0, 3.0, 0.2, 0.9])
    est = make_estimator(kind, lin, dt, x0=[0.0, 0.0, 0.0, 0.9])
    rng = np.random.default_rng(0)
    u = 0.0
    err0 = None
    for k in range(6000):
        if k:
            est.predict(u, dt)
        est.update(float(lin["C"] @ x))
        if err0 is None:
            err0 = np.abs(est.x - x)[:3].max()
        u = 0.3 + 0.1 * np.sin(0.01 * k) + 0.02 * rng.normal()
        x = Ad @ x + Bd * u + cd
    assert err0 > 1.0
    # compare with the true state of step k (the estimate is a posteriori at step k)
    x_prev = np.linalg.solve(Ad, x - Bd * u - cd)
    assert np.abs(est.x - x_prev)[:3].max() < 1e-3 * max(1.0, np.abs(x_prev[:3]).max())


def test_update_none_predicts_only_and_equations_are_as_documented():
    lin = affine_model()
    est = make_estimator("kalman", lin, 0.01, x0=[1.0, 2.0, 0.1, 0.5])
    x = est.x.copy()
    est.predict(0.4, 0.01)
    expect = est.Ad @ x + est.Bd * 0.4 + est.cd
    assert np.array_equal(est.x, expect)
    est.update(None)
    assert np.array_equal(est.x, expect)
    est.update(3.0)
    assert np.array_equal(est.x, expect + est.L * (3.0 - float(np.dot(est.C, expect))))


def test_time_varying_gain_converges_to_stationary():
    lin = affine_model()
    st = make_estimator("kalman", lin, 0.01)
    tv = make_estimator("kalman_tv", lin, 0.01)
    for _ in range(20000):
        tv.predict(0.0, 0.01)
        tv.update(0.0)
    np.testing.assert_allclose(tv.gain[:3], st.gain[:3], rtol=1e-3, atol=1e-9)


@pytest.mark.parametrize("kind", ["kalman", "kalman_tv", "luenberger4", "luenberger5"])
def test_reset_starts_the_filter_again_as_built(kind):
    """After steps, ``reset()`` gives the estimator it was when built: the same estimates
    over the same inputs (the time-varying filter's covariance included)."""
    lin = affine_model()
    fresh = make_estimator(kind, lin, 0.01)
    used = make_estimator(kind, lin, 0.01)
    y = (lambda k: 0.1 * k)
    for k in range(50):
        used.predict(0.3, 0.01)
        used.update(y(k))
    if kind == "kalman_tv":  # stepping moved the covariance: what reset must undo
        assert not np.array_equal(used.kf.P, fresh.kf.P)
    used.reset()
    for k in range(20):
        for est in (fresh, used):
            est.predict(0.2, 0.01)
            est.update(y(k))
        assert np.array_equal(used.x, fresh.x), (kind, k)
        # NaN where an observer has no covariance: equal as NaN
        np.testing.assert_array_equal(used.variances, fresh.variances, err_msg=f"{kind} {k}")
    used.reset()  # right after an update: its variances are again those of a new filter
    np.testing.assert_array_equal(used.variances, make_estimator(kind, lin, 0.01).variances)


def test_none_is_a_passthrough_and_kinds_are_validated():
    lin = affine_model()
    est = make_estimator("none", lin, 0.01)
    est.update(np.array([1.0, 2.0, 3.0, 4.0]))
    assert est.x.tolist() == [1.0, 2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="kind: 'ukf'"):
        make_estimator("ukf", lin, 0.01)
    with pytest.raises(ValueError, match="dt_s"):
        make_estimator("kalman", lin, 0.0)
    with pytest.raises(ValueError, match="r_vv"):
        make_estimator("kalman", lin, 0.01, r_vv=-1.0)
    assert set(ESTIMATOR_KINDS) == {"kalman", "kalman_tv", "kalman_im", "luenberger4",
                                    "luenberger5", "none"}


def test_observer_poles_are_placed():
    lin = affine_model()
    poles = np.array([-20.0, -21.0, -22.0, -23.0])
    est = make_estimator("luenberger5", lin, 0.01, poles=poles)
    np.testing.assert_allclose(np.sort(np.abs(est.poles_discrete)), np.sort(np.exp(poles * 0.01)),
                               rtol=1e-8)
    red = make_estimator("luenberger4", lin, 0.01, poles=poles[:3])
    np.testing.assert_allclose(np.sort(np.abs(red.poles_discrete)), np.sort(np.exp(poles[:3] * 0.01)),
                               rtol=1e-8)


def noise_rms(kind, lin, seed, n_steps=4000, dt=0.01, r_ww=0.2, r_vv=0.2):
    """RMS of the omega estimation error on the linear model with the design noise."""
    rng = np.random.default_rng(seed)
    A, B, C = lin["A"], lin["B"], lin["C"]
    c = lin.get("c", np.zeros(len(B)))
    Ad, Bd, cd = zoh(A, B, c, dt)
    Qd = van_loan_q(A, B, r_ww, dt)
    Lq = np.linalg.cholesky(Qd + 1e-15 * np.eye(len(B)))
    est = make_estimator(kind, lin, dt, r_ww=r_ww, r_vv=r_vv)
    x = np.zeros(len(B))
    errs = []
    u = 0.0
    for k in range(n_steps):
        if k:
            est.predict(u, dt)
        est.update(float(C @ x) + rng.normal() * np.sqrt(r_vv))
        errs.append(C @ (est.x - x))
        u = 0.05 * np.sin(0.5 * k * dt)
        x = Ad @ x + Bd * u + cd + Lq @ rng.normal(size=len(B))
    e = np.array(errs[n_steps // 4:])
    return float(np.sqrt(np.mean(e ** 2)))


def test_noise_rms_kalman_is_best_on_imk1():
    lin = imk1()
    rms = {k: noise_rms(k, lin, seed=11) for k in ("kalman", "luenberger4", "luenberger5")}
    # the Kalman filter is the minimum-variance linear estimator for this noise
    assert rms["kalman"] < rms["luenberger5"]
    assert rms["kalman"] < rms["luenberger4"]
    # the reduced observer passes the raw measurement: its output error is the noise itself
    assert rms["luenberger4"] == pytest.approx(np.sqrt(0.2), rel=0.1)


@pytest.mark.parametrize("kind", ["luenberger4", "luenberger5", "kalman_tv", "none"])
def test_update_none_is_the_open_loop_prediction(kind):
    lin = affine_model()
    x0 = np.array([10.0, 2.0, 0.1, 0.8])
    est = make_estimator(kind, lin, 0.01, x0=x0)
    est.update(float(lin["C"] @ x0))       # k = 0: consistent measurement, no change
    np.testing.assert_allclose(est.x, x0, rtol=1e-12, atol=1e-12)
    est.predict(0.3, 0.01)
    est.update(None)
    Ad, Bd, cd = zoh(lin["A"], lin["B"], lin["c"], 0.01)
    np.testing.assert_allclose(est.x, Ad @ x0 + Bd * 0.3 + cd, rtol=1e-9, atol=1e-9)


def test_rigid_direction_is_split_off_for_estimation():
    # two inertias and a shaft spring with absolute angles: A v = 0, C v = 0 for v = (0,0,1,1)
    k = 300.0
    A = np.array([[-0.5, 0.0, -k, k], [0.0, -0.2, k / 3, -k / 3],
                  [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    lin = {"A": A, "B": [5.0, 0.0, 0.0, 0.0], "C": [1.0, 0.0, 0.0, 0.0]}
    for kind in ("kalman", "luenberger5", "luenberger4"):
        est = make_estimator(kind, lin, 0.01)
        v = np.array([0, 0, 1.0, 1.0]) / np.sqrt(2)
        assert abs(est.gain @ v) < 1e-9 if kind != "luenberger4" else True
        assert est.dropped and est.dropped[0][0].startswith("rigid[0]")
        assert np.max(np.abs(est.poles_discrete)) <= 1.0 + 1e-12


SPEED_DESIGN_MODELS = catalogue.SPEED_MODELS


@pytest.mark.parametrize("name", SPEED_DESIGN_MODELS)
@pytest.mark.parametrize("kind", ["luenberger4", "luenberger5"])
def test_observer_default_poles_work_on_every_design_model(name, kind):
    # the flexible models' Kalman filter has negative real discrete poles (log(z) complex
    # without a partner); the default observer design must still build and be stable
    linearize = pytest.importorskip("ibev_plant.linearize").linearize
    lin = linearize(name)
    est = make_estimator(kind, lin, 0.01)
    s = np.asarray(est.poles_continuous)
    np.testing.assert_allclose(np.sort_complex(s), np.sort_complex(np.conj(s)), atol=1e-9)
    assert np.all(s.real < 0)
    assert np.max(np.abs(est.poles_discrete)) <= 1.0 + 1e-9
    # the requested poles are the ones placed (observable part)
    placed = np.exp(s * 0.01)
    for z in placed:
        assert np.min(np.abs(est.poles_discrete - z)) <= 1e-6 * max(1.0, abs(z)) + 1e-9


def test_continuous_poles_maps_negative_real_z_to_a_real_pole():
    from ibev_estimator.luenberger import continuous_poles, separate_poles
    dt = 0.01
    z = np.array([-0.25, 0.5 + 0.2j, 0.5 - 0.2j, 0.0, 0.9])
    s = continuous_poles(z, dt)
    assert s[0] == pytest.approx(np.log(0.25) / dt)       # same decay per sample, real
    assert np.count_nonzero(np.abs(s.imag) > 0) == 2
    np.testing.assert_allclose(np.exp(s[1:3] * dt), [0.5 + 0.2j, 0.5 - 0.2j], rtol=1e-12)
    assert s[3].real == pytest.approx(-700.0 / dt)
    with pytest.raises(ValueError, match="not conjugate-symmetric"):
        continuous_poles(np.array([0.5 + 0.2j]), dt)
    sep = separate_poles(np.array([-2.0, -2.0, -1 + 1j, -1 - 1j, -1 + 1j, -1 - 1j]))
    assert len(set(np.round(sep, 9))) == 6
    np.testing.assert_allclose(np.sort_complex(sep), np.sort_complex(np.conj(sep)))


@pytest.mark.parametrize("name", ["IMK-1", "IMK-4"])
def test_linear_model_is_read_in_deviation_form(name):
    # LinearModel: x' = A (x - x_op) + B (u - u_op) + c, c = f(x_op, u_op), non-zero only
    # in the pure-integrator rows: from x_op with u_op the prediction moves by ~ c dt only
    linearize = pytest.importorskip("ibev_plant.linearize").linearize
    lin = linearize(name)
    est = make_estimator("kalman", lin, 0.01, x0=lin.x_op)
    est.predict(lin.u_op, 0.01)
    scale = np.maximum(np.abs(lin.x_op), 1.0)
    np.testing.assert_allclose(est.x, lin.x_op + np.asarray(lin.c) * 0.01,
                               atol=1e-9 * scale.max(), rtol=1e-6)


def test_noise_rule_reads_r_ww_in_normalised_coordinates():
    from ibev_estimator import effective_r_ww
    from ibev_msgs_py.linear_model import LinearModel
    lin = dict(affine_model(), x_op=[300.0, 0.0, 0.0, 0.0])
    m = LinearModel.coerce(lin)
    y_tol = 0.02 * abs(float(m.C @ m.x_op))
    eff, rule, note = effective_r_ww(m, 0.2)
    assert rule == "normalised" and eff == pytest.approx(0.2 / y_tol ** 2, rel=1e-12)
    assert "tolerance band" in note
    assert effective_r_ww(m, 0.2, "paper_raw")[:2] == (0.2, "paper_raw")
    assert effective_r_ww(affine_model(), 0.2)[1] == "paper_raw"   # no x_op
    with pytest.raises(ValueError, match="noise_rule: 'loose', accepted"):
        effective_r_ww(m, 0.2, "loose")
    # the filter built by make_estimator uses the effective value; the ratio is what counts
    a = make_estimator("kalman", lin, 0.01, r_ww=0.2, r_vv=0.2)
    b = make_estimator("kalman", lin, 0.01, r_ww=0.2 / y_tol ** 2, r_vv=0.2,
                       noise_rule="paper_raw")
    np.testing.assert_allclose(a.gain, b.gain, rtol=1e-12)
    assert a.noise_rule == "normalised" and a.r_ww_given == 0.2


def test_importing_the_estimators_does_not_load_scipy_signal():
    """Start-up: scipy.signal (about 1.5 s) is loaded only by the observers that place
    poles, when they are built."""
    import subprocess
    import sys
    code = ("import sys, ibev_estimator; print('scipy.signal' in sys.modules); "
            "from ibev_plant.linearize import linearize; "
            "ibev_estimator.make_estimator('luenberger5', linearize('IMK-1'), 0.01); "
            "print('scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()
    assert out == ["False", "True"]


def _drive(est, n_steps=60):
    """Estimates of ``n_steps`` periods with a fixed, non-trivial input sequence."""
    rng = np.random.default_rng(7)
    out = []
    for k in range(n_steps):
        if k:
            est.predict(0.3 + 0.1 * rng.normal(), est.dt_s)
        y = 40.0 + rng.normal()
        est.update((y, 2.0 + rng.normal()) if getattr(est, "measures_current", False) else y)
        out.append(np.concatenate([est.x, est.variances]))
    return np.array(out)


@pytest.mark.parametrize("kind", ESTIMATOR_KINDS)
@pytest.mark.parametrize("model", ["IMK-1", "IMK-4", "affine"])
def test_started_at_is_the_estimator_built_with_that_x0(kind, model):
    # a realtime node designs before the run and starts the copy at the plant's first state:
    # the same estimates, bit for bit, as an estimator designed with that x0
    if model == "affine":  # kalman_im measures the state named i_m_a
        lin = dict(affine_model(), state_names=["omega", "i_m_a", "vc", "soc"])
    else:
        lin = pytest.importorskip("ibev_plant.linearize").linearize(model)
    n = len(lin["state_names"] if isinstance(lin, dict) else lin.state_names)
    x0 = np.linspace(0.5, 3.0, n) * (1.0 + np.arange(n))
    proto = make_estimator(kind, lin, 0.01)
    a = make_estimator(kind, lin, 0.01, x0=x0)
    b = proto.started_at(x0)
    np.testing.assert_array_equal(b.x, x0)
    np.testing.assert_array_equal(_drive(b), _drive(a))
    # the prototype is untouched and can start another run
    np.testing.assert_array_equal(proto.x, np.zeros(n))
    np.testing.assert_array_equal(_drive(proto.started_at(x0)), _drive(
        make_estimator(kind, lin, 0.01, x0=x0)))
    with pytest.raises(ValueError, match=r"x0: shape \(2,\), expected"):
        proto.started_at([1.0, 2.0])
