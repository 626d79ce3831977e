"""The LQI with reference feedforward and tracking anti-windup (``lqi_ff``), on IMK-1's
linearized model: analytic steady states, the reference governor and the landing after it,
back-calculation on the applied duty and the standstill hold, each against a
counter-example."""

import math

import numpy as np
import pytest

from ibev_controller.kernels import Law
from ibev_controller.lqi import (LqiController, LqiFfController, design_lqi,
                                 feedforward_gains)

DT = 0.01


@pytest.fixture(scope="module")
def setup():
    from ibev_plant.linearize import linearize
    lin = linearize("IMK-1")
    design = design_lqi(lin, dt_s=DT, model="IMK-1")
    return lin, design, feedforward_gains(design, lin)


def make(setup, **kw):
    lin, design, ff = setup
    kw.setdefault("bumpless", False)
    return LqiFfController(design, ff, i_ff_max_a=700.0,
                           y_stand=0.5 * float(lin.speed_to_output), dt_s=DT, **kw)


def test_feedforward_is_a_steady_state_of_the_model(setup):
    lin, design, ff = setup
    T = design.basis
    dr = -100.0  # 100 rad/s below the operating point
    dx, du = ff.N_x * dr, ff.N_u * dr
    resid = T.T @ (lin.A @ dx + lin.B * du)
    assert np.max(np.abs(resid)) < 1e-9 * max(1.0, np.max(np.abs(T.T @ lin.A @ dx)))
    assert float(design.C @ dx) == pytest.approx(dr, rel=1e-12)
    assert float(design.C @ ff.x_1) == pytest.approx(0.0, abs=1e-9)  # a ramp moves no output


def test_on_the_feedforward_state_the_law_gives_the_feedforward_duty(setup):
    lin, design, ff = setup
    ctl = make(setup)
    r = ff.r_op - 100.0
    x = design.x_op + ff.N_x * (r - ff.r_op)
    u = ctl.step(x, r, math.nan)
    assert u == pytest.approx(design.u_op + ff.N_u * (r - ff.r_op), abs=1e-12)
    # the paper's law on the same state adds feedback on x - x_op: another duty
    assert LqiController(design, dt_s=DT, bumpless=False).step(x, r) != pytest.approx(u)


def test_a_feasible_ramp_is_followed_and_an_infeasible_one_governed(setup):
    lin, design, ff = setup
    i = list(design.state_names).index("i_m_a")
    slow = make(setup)
    x = design.x_op + ff.N_x * (-200.0)
    slow.step(x, ff.r_op - 200.0, math.nan)
    slow.step(x, ff.r_op - 200.0 + 0.01, math.nan)          # 1 rad/s^2: feasible
    assert slow.st[4] == pytest.approx(ff.r_op - 200.0 + 0.01)
    fast = make(setup)
    fast.step(x, ff.r_op - 200.0, math.nan)
    fast.step(x, ff.r_op, math.nan)                         # 200 rad/s in one step
    r_g = fast.st[4]
    rate = (r_g - (ff.r_op - 200.0)) / DT
    i_ff = design.x_op[i] + ff.N_x[i] * (-200.0) + ff.x_1[i] * rate
    assert ff.r_op - 200.0 < r_g < ff.r_op and i_ff == pytest.approx(700.0, rel=1e-9)


def _at_the_limit(setup, dr=-200.0):
    """The model's steady state ``dr`` below the operating point, with the motor current at
    the drive's 700 A limit (accelerating at full load)."""
    lin, design, ff = setup
    x = design.x_op + ff.N_x * dr
    x[list(design.state_names).index("i_m_a")] = 700.0
    return x


def _limited_steps(ctl, x, r, n, y_noise=None, u_lim=0.4, start=True):
    """``n`` periods on the state ``x`` towards ``r``, the drive applying at most ``u_lim``
    (its limit); optional per-step noise on the speed state. Returns the commands. With
    ``start``, a first period asks for the car's own speed (the governor starts from it)."""
    u = ctl.step(x, float(ctl.C @ x), math.nan) if start else math.nan
    out = []
    for k in range(n):
        xk = x.copy()
        if y_noise is not None:
            xk[0] += y_noise[k]
        u = ctl.step(xk, r, min(u, u_lim))
        out.append(u)
    return np.array(out)


def test_while_the_drive_limits_the_governed_reference_leads_the_output_by_at_most_lead(
        setup):
    lin, design, ff = setup
    x = _at_the_limit(setup)                      # the car 200 rad/s below the reference
    y = float(design.C @ x)
    bounded = make(setup, lead=2.0, bumpless=True, u_start=0.5)
    _limited_steps(bounded, x, ff.r_op, 2000)
    assert bounded.st[4] == pytest.approx(y + 2.0, abs=1e-9)
    free = make(setup, bumpless=True, u_start=0.5)  # counter-example: no lead bound
    _limited_steps(free, x, ff.r_op, 2000)
    assert free.st[4] > y + 20.0                  # the model's governor runs on alone


def test_the_governed_reference_does_not_fall_with_the_output(setup):
    lin, design, ff = setup
    x = _at_the_limit(setup)
    ctl = make(setup, lead=2.0, bumpless=True, u_start=0.5)
    _limited_steps(ctl, x, ff.r_op, 2000)
    r_g = ctl.st[4]
    lower = x - ff.N_x * 5.0                      # the output 5 rad/s lower (a shaft swing)
    _limited_steps(ctl, lower, ff.r_op, 10, start=False)
    assert ctl.st[4] == r_g and r_g > float(design.C @ lower) + 2.0


def test_at_the_limit_the_feedforward_does_not_differentiate_output_noise(setup):
    lin, design, ff = setup
    x = _at_the_limit(setup)
    noise = np.random.default_rng(0).normal(0.0, 0.05, 400)  # rad/s on the speed estimate
    u = _limited_steps(make(setup, lead=2.0, bumpless=True, u_start=0.5), x, ff.r_op, 400,
                       y_noise=noise)[200:]
    assert 0.0 < u.min() and u.max() < 1.0        # never clipped
    # the state feedback alone moves the duty by K_x[omega] * 0.05 rad/s = 0.008 RMS; a
    # feedforward rate taken from the difference of the output would add about 0.3
    assert float(np.std(np.diff(u))) < 3.0 * abs(design.K_x[0]) * 0.05 * math.sqrt(2.0)


def _hand_over(ctl, x, r):
    """Periods on the state ``x`` (at the drive's limit, which applies at most 0.4) with
    the reference ``r(k)``, until the governed reference meets it. Returns (last governed
    command, command of the hand-over)."""
    u = ctl.step(x, float(ctl.C @ x), math.nan)
    for k in range(2000):
        u_prev, rk = u, r(k)
        u = ctl.step(x, rk, min(u, 0.4))
        if ctl.st[Law.R_GOV] == rk:
            return u_prev, u
    raise AssertionError("the governor never let go")


def test_at_the_hand_over_the_command_holds_and_the_law_lands_from_the_output(setup):
    lin, design, ff = setup
    x = _at_the_limit(setup)
    y = float(design.C @ x)
    # the governed reference held 5 rad/s above the output (its lead) until the reference
    # comes within the lead
    ctl = make(setup, lead=5.0, bumpless=True, u_start=0.5)
    u_gov, u_hand = _hand_over(ctl, x, lambda k: y + (15.0 if k < 300 else 5.0))
    assert u_hand == pytest.approx(u_gov, abs=0.01)
    r_land, rate = ctl.st[Law.R_FB], ctl.st[Law.R_LAND]
    assert ctl.st[Law.LAND] == 2.0 and y < r_land < y + 0.5     # landing, from the output
    u = [ctl.step(x, y + 5.0, 0.4) for _ in range(3)]
    assert ctl.st[Law.R_LAND] < rate and ctl.st[Law.R_FB] > r_land and min(u) > 0.0  # tapers
    # counter-example: an unbounded governor (a torque model's: no lead, no landing) that
    # meets a constant reference drops its feedforward rate at once, and the command
    free = make(setup, bumpless=True, u_start=0.5)
    u_gov, u_hand = _hand_over(free, x, lambda k: y + 15.0)
    assert u_gov - u_hand > 0.1, (u_gov, u_hand)


def test_back_calculation_returns_the_command_to_what_the_drive_applied(setup):
    lin, design, ff = setup
    ctl = make(setup)
    x = design.x_op.copy()
    r = ff.r_op + 1.0
    v0 = ctl.step(x, r, math.nan)
    assert 0.0 < v0 < 1.0 and not ctl.saturated
    xi0 = ctl.integrator
    ctl.step(x, r, v0 - 0.05)       # the drive applied 0.05 less than the command
    # k_b = 1 (make's default): the integrator moved by the whole gap, then integrated the
    # error (1 rad/s)
    assert ctl.integrator == pytest.approx(xi0 + 0.05 / design.K_i + DT * 1.0, rel=1e-9)


def test_motoring_without_a_gap_only_integrates(setup):
    lin, design, ff = setup
    ctl = make(setup)
    x = design.x_op.copy()
    v0 = ctl.step(x, ff.r_op + 1.0, math.nan)
    xi0 = ctl.integrator
    ctl.step(x, ff.r_op + 1.0, v0)  # applied what was asked
    assert ctl.integrator == pytest.approx(xi0 + DT * 1.0, rel=1e-9)


def test_standing_with_zero_reference_holds_zero_duty(setup):
    lin, design, ff = setup
    x0 = np.zeros(len(design.state_names))
    # an integrator wound so that the paper's law brakes at standstill (v = -0.5)
    xi = (design.u_op + float(design.K_x @ design.x_op) + 0.5) / design.K_i
    held = make(setup)
    held.reset(integrator=xi)
    assert held.step(x0, 0.0, 0.0) == 0.0
    assert held.step(x0, 0.0, 0.0) == 0.0
    paper = LqiController(design, dt_s=DT, bumpless=False)
    paper.reset(integrator=xi)
    assert paper.step(x0, 0.0) == pytest.approx(-0.5)  # counter-example: the paper's law pushes backwards


def test_parameters_are_validated(setup):
    lin, design, ff = setup
    with pytest.raises(ValueError, match=r"i_ff_max_a: 0.0 A, accepted a finite current > 0"):
        LqiFfController(design, ff, i_ff_max_a=0.0, y_stand=1.0, dt_s=DT)
    with pytest.raises(ValueError, match=r"k_b: 1.5, accepted \(0, 1\]"):
        LqiFfController(design, ff, i_ff_max_a=700.0, y_stand=1.0, dt_s=DT, k_b=1.5)
    with pytest.raises(ValueError, match=r"lead: 0.0, accepted > 0"):
        LqiFfController(design, ff, i_ff_max_a=700.0, y_stand=1.0, dt_s=DT, lead=0.0)
