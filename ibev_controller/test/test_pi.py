"""PI baseline: law, anti-windup and tuning to the LQI's rise time."""

import numpy as np
import pytest

from ibev_controller.lqi import design_lqi
from ibev_controller.pi import PiController, _step_metrics, lqi_step_response, tune_pi


def test_pi_law_and_conditional_integration():
    pi = PiController(kp=0.5, ki=2.0, dt_s=0.1, u_min=-1, u_max=1)
    assert pi.step(0.0, 0.0) == 0.0                  # bumpless at standstill
    assert pi.step(0.0, 1.0) == pytest.approx(0.5)   # kp * e with xi = 0 (then xi += 0.1)
    assert pi.integrator == pytest.approx(0.1)
    assert pi.step(0.0, 10.0) == 1.0                 # saturated: v = 5 + 0.2 > 1
    assert pi.saturated and pi.integrator == pytest.approx(0.1)   # frozen
    pi.step(0.0, -10.0)                              # v < -1 but e < 0: still pushes down
    assert pi.integrator == pytest.approx(0.1)


def test_pi_accepts_state_vector_with_C():
    pi = PiController(1.0, 0.0, 0.01, u_min=-100, u_max=100, C=np.array([2.0, 0.0]))
    assert pi.step(np.array([1.0, 5.0]), 3.0) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="C has"):
        PiController(1.0, 0.0, 0.01).step(np.array([1.0, 2.0]), 0.0)


@pytest.mark.parametrize("kw,match", [({"dt_s": -1.0}, "dt_s"), ({"u_min": 2.0}, "u_min, u_max")])
def test_pi_validation(kw, match):
    args = dict(kp=1.0, ki=1.0, dt_s=0.01)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        PiController(**args)


def test_step_metrics_first_order_analytic():
    dt, tau = 0.001, 0.5
    t = np.arange(0, 10, dt)
    y = 1 - np.exp(-t / tau)
    tr, os_ = _step_metrics(y, dt)
    assert tr == pytest.approx(tau * np.log(9), rel=1e-2)   # 10-90 % of a first-order lag
    assert os_ == 0.0


def test_tuned_pi_matches_lqi_rise_time_on_a_motor_model():
    # rigid-shaft motor-vehicle model (SMK-1 printed, b2 = 294.1)
    A = np.array([[-19.82, 8.34], [-3.76, -3.65]])
    B = np.array([0.0, 294.1])
    d = design_lqi({"A": A, "B": B, "C": [1.0, 0.0]}, model="SMK-1", dt_s=0.01)
    g = tune_pi(d, A, B)
    assert g.rise_time_s == pytest.approx(g.target_rise_time_s, rel=0.1)
    y_lqi = lqi_step_response(d, A, B, 30.0)
    assert g.target_rise_time_s == pytest.approx(_step_metrics(y_lqi, 0.01)[0], abs=0.05)
    assert g.kp > 0 and g.ki > 0


def test_pi_current_limit_freezes_integrator():
    pi = PiController(kp=0.01, ki=1.0, dt_s=0.1, C=np.array([1.0, 0.0]),
                      i_limits_a=(-300.0, 700.0), i_index=1)
    pi.step(np.array([0.0, 700.0]), 10.0)            # at the current limit, pushing up
    assert pi.integrator == 0.0
    pi.step(np.array([0.0, 100.0]), 10.0)            # below it: integrates
    assert pi.integrator == pytest.approx(1.0)
    pi.step(np.array([0.0, 700.0]), -10.0)           # at the limit but error pulls back
    assert pi.integrator == pytest.approx(0.0)
    with pytest.raises(ValueError, match="i_index"):
        PiController(1.0, 1.0, 0.1, i_limits_a=(-1.0, 1.0))


@pytest.mark.parametrize("name", ["SMK-1", "IMK-2", "IMK-4", "IMT-1"])
def test_fast_tuning_matches_the_search_and_the_lqi_rise_time(name):
    import time

    from ibev_controller.pi import tune_pi_grid
    linearize = pytest.importorskip("ibev_plant.linearize").linearize
    lin = linearize(name)
    d = design_lqi(lin, dt_s=0.01, model=name)
    took_s = []
    for _ in range(3):  # the fastest of three: one scheduler pause does not count
        t0 = time.perf_counter()
        g = tune_pi(d, lin.A, lin.B)
        took_s.append(time.perf_counter() - t0)
    assert g.rise_time_s == pytest.approx(g.target_rise_time_s, abs=0.011)
    assert g.overshoot_pct < 1.0
    t0 = time.perf_counter()
    ref = tune_pi_grid(d, lin.A, lin.B)
    ref_took_s = time.perf_counter() - t0
    # side by side in one run, so a loaded machine slows both: the fast tuning took
    # 1/7 to 1/36 of the grid search's time on these models (measured)
    assert min(took_s) < ref_took_s / 2.0
    assert ref.target_rise_time_s == g.target_rise_time_s
    if name[2] == "K":   # speed: the search lands on nearly the same T_i (torque: another
        assert g.kp == pytest.approx(ref.kp, rel=0.2)   # T_i with the same rise time)
