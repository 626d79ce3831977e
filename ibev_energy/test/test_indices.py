"""Energy indices against analytic cases."""

import math

import numpy as np
import pytest

from ibev_energy.metrics import indices as ix


@pytest.mark.parametrize("v_v,r_ohm,t_s,dt_s", [(72.0, 0.5, 10.0, 0.01), (24.0, 2.0, 3.0, 0.001)])
@pytest.mark.parametrize("rule", ix.RULES)
def test_constant_voltage_into_resistor(v_v, r_ohm, t_s, dt_s, rule):
    # Constant V across R for t_s: E1 = V^2 t, E3 = V^2 t / R, exact for both rules.
    n = int(round(t_s / dt_s)) + (1 if rule == "trapezoid" else 0)
    v = np.full(n, v_v)
    i = v / r_ohm
    e1 = ix.integrate_uniform(ix.control_energy_integrand(v), dt_s, rule)
    e3 = ix.integrate_uniform(ix.electrical_power_w(v, i), dt_s, rule)
    assert e1 == pytest.approx(v_v ** 2 * t_s, rel=1e-12)
    assert e3 == pytest.approx(v_v ** 2 * t_s / r_ohm, rel=1e-12)
    assert ix.joules_to_wh(e3) == pytest.approx(v_v ** 2 * t_s / r_ohm / 3600.0, rel=1e-12)


def _rc_battery(i_a, e0_v, r0_ohm, r1_ohm, c1_f, t_s):
    """Terminal voltage of an RC battery discharged at constant current from rest."""
    tau = r1_ohm * c1_f
    return e0_v - i_a * r0_ohm - i_a * r1_ohm * (1.0 - np.exp(-t_s / tau))


def _rc_battery_energy_j(i_a, e0_v, r0_ohm, r1_ohm, c1_f, t_end_s):
    """int_0^T V_b(t) i dt in closed form."""
    tau = r1_ohm * c1_f
    return (i_a * (e0_v - i_a * r0_ohm - i_a * r1_ohm) * t_end_s
            + i_a ** 2 * r1_ohm * tau * (1.0 - math.exp(-t_end_s / tau)))


@pytest.mark.parametrize("i_a", [150.0, -80.0])
def test_constant_current_into_rc_battery_trapezoid_is_second_order(i_a):
    e0, r0, r1, c1, t_end = 75.0, 0.02, 0.015, 200.0, 12.0  # tau = 3 s
    exact = _rc_battery_energy_j(i_a, e0, r0, r1, c1, t_end)
    errors = []
    for dt in (0.04, 0.02, 0.01):
        t = np.arange(int(round(t_end / dt)) + 1) * dt
        p = ix.battery_power_w(_rc_battery(i_a, e0, r0, r1, c1, t), i_a)
        errors.append(abs(ix.integrate_uniform(p, dt, "trapezoid") - exact))
    assert errors[-1] / abs(exact) < 1e-7
    # halving dt divides the error by ~4
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.01)
    assert errors[1] / errors[2] == pytest.approx(4.0, rel=0.01)


def test_constant_current_into_rc_battery_hold_is_first_order():
    i_a, e0, r0, r1, c1, t_end = 100.0, 75.0, 0.02, 0.015, 200.0, 12.0
    exact = _rc_battery_energy_j(i_a, e0, r0, r1, c1, t_end)
    errors = []
    for dt in (0.02, 0.01):
        t = np.arange(int(round(t_end / dt))) * dt  # left samples, held over each step
        p = ix.battery_power_w(_rc_battery(i_a, e0, r0, r1, c1, t), i_a)
        errors.append(ix.integrate_uniform(p, dt, "hold") - exact)
    # voltage falls, so the left-held sample over-estimates; error halves with dt
    assert errors[0] > 0.0 and errors[1] > 0.0
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.01)


@pytest.mark.parametrize("rule,n_per_period",
                         [("trapezoid", 1000), ("hold", 1000), ("trapezoid", 7)])
def test_split_signed_sine(rule, n_per_period):
    # P = A sin(2 pi t / T) over one period: traction A T / pi, regeneration -A T / pi.
    amp_w, period_s = 500.0, 4.0
    dt = period_s / n_per_period
    n = n_per_period + (1 if rule == "trapezoid" else 0)
    t = np.arange(n) * dt
    p = amp_w * np.sin(2.0 * np.pi * t / period_s + 0.3)  # phase so samples straddle zeros
    pos, neg = ix.split_signed(p, dt, rule)
    assert pos >= 0.0 and neg <= 0.0
    assert pos + neg == pytest.approx(ix.integrate_uniform(p, dt, rule), abs=1e-9)
    if n_per_period >= 1000:
        assert pos == pytest.approx(amp_w * period_s / np.pi, rel=1e-4)
        assert neg == pytest.approx(-amp_w * period_s / np.pi, rel=1e-4)


def test_split_signed_zero_crossing_is_exact_for_a_line():
    # f from -1 to 3 over one interval of 1 s: negative triangle -1/8, positive 9/8.
    pos, neg = ix.split_signed([-1.0, 3.0], 1.0, "trapezoid")
    assert pos == pytest.approx(9.0 / 8.0, rel=1e-12)
    assert neg == pytest.approx(-1.0 / 8.0, rel=1e-12)


def test_paper_forms_against_hand_values():
    # one state sample of each form, values arbitrary but hand-computed
    assert ix.j1_integrand(0.5) == pytest.approx(0.25)
    assert ix.j2_integrand(300.0, 150.0) == pytest.approx(45000.0)
    assert ix.j3_integrand(-0.2, 10.0) == pytest.approx(-2.0)
    assert ix.j4_ion_integrand(0.9, 0.1, 0.2, 2.0) == pytest.approx((0.9 - 0.3 - 2.0) * 2.0)
    assert ix.j4_acid_integrand(2.0, 25.0, 0.5, 3.0) == pytest.approx(
        (2.0 + 50.0 - 1.0 + 6.0 - 3.0) * 3.0)


def test_integrands_broadcast_seeded():
    rng = np.random.default_rng(4)
    v, i = rng.normal(size=(2, 50))
    np.testing.assert_allclose(ix.electrical_power_w(v, i), v * i)
    np.testing.assert_allclose(ix.mechanical_power_w(v, 2.0), 2.0 * v)


@pytest.mark.parametrize("dt_s", [0.0, -1.0, float("nan")])
def test_bad_dt_is_named(dt_s):
    with pytest.raises(ValueError, match="dt_s must be"):
        ix.integrate_uniform([1.0, 2.0], dt_s)


def test_bad_rule_is_named():
    with pytest.raises(ValueError, match="rule must be one of hold, trapezoid, got 'simpson'"):
        ix.integrate_uniform([1.0, 2.0], 0.1, "simpson")


def _energy(**over):
    d = {"E1_V2s": 10.0, "E2_J": 7200.0, "E3_J": 9000.0, "E4_J": 10800.0,
         "E4_traction_J": 14400.0, "E4_regen_J": 3600.0, "friction_brake_J": 360.0,
         "J1": 1.0, "J2": 2.0, "J3": 3.0, "J4": 4.0}
    d.update(over)
    return d


def test_energy_totals_report_in_wh():
    rep = ix.EnergyTotals.from_plant_energy(_energy()).report_fields(distance_km=2.0)
    assert rep["E4_Wh"] == pytest.approx(3.0)
    assert rep["E4_traction_Wh"] - rep["E4_regen_Wh"] == pytest.approx(rep["E4_Wh"])
    assert rep["Wh_per_km"] == pytest.approx(1.5)
    assert rep["friction_brake_Wh"] == pytest.approx(0.1)
    assert math.isnan(ix.EnergyTotals.from_plant_energy(_energy()).report_fields(0.0)["Wh_per_km"])


def test_energy_totals_missing_key_named():
    d = _energy()
    del d["E4_regen_J"]
    with pytest.raises(KeyError, match="lacks E4_regen_J"):
        ix.EnergyTotals.from_plant_energy(d)


def test_energy_totals_sign_checked():
    with pytest.raises(ValueError, match="e4_regen_j must be >= 0, got -5.0"):
        ix.EnergyTotals.from_plant_energy(_energy(E4_regen_J=-5.0))


def test_energy_totals_j4_may_be_nan_for_simple_models():
    tot = ix.EnergyTotals.from_plant_energy(_energy(J4=float("nan")))
    assert math.isnan(tot.report_fields(1.0)["J4"])
    with pytest.raises(ValueError, match="j3 must be finite"):
        ix.EnergyTotals.from_plant_energy(_energy(J3=float("inf")))


@pytest.mark.parametrize("model", ["IMK-1", "IMK-2", "IMK-3", "SMK-1"])
def test_integrands_equal_the_plant_kernel_quadrature_rates(model):
    # The plant integrates the same integrands as quadrature states of its RK4 step; the
    # sampled forms here must give the same rates at any state (one formula, two callers).
    from ibev_plant import kernels as K
    from ibev_plant.models import make_model
    from ibev_plant.params import pack_params

    m = make_model(model)
    p = pack_params(m.params)
    mid = int(m.model_id)
    n_phys = m.n_states
    rng = np.random.default_rng(11)
    x = np.zeros(n_phys + K.NQ)
    x[:n_phys] = m.x0()
    x[K.S.OMEGA_M] = 250.0
    x[K.S.I_M] = 120.0
    bo = K.battery_offset(mid)
    if m.battery == "liion":
        x[bo + K.Li.V_C1], x[bo + K.Li.V_C2], x[bo + K.Li.SOC] = 0.3, 0.2, 0.8
    elif m.battery == "leadacid":
        x[bo + K.La.THETA_B], x[bo + K.La.Q_B], x[bo + K.La.I_1] = 30.0, 5.0e4, 90.0
    for u in rng.uniform(0.05, 0.9, size=3):
        dx = np.empty_like(x)
        sig = np.empty(K.NSIG)
        K.derivatives(mid, x, u, 0.0, p, dx)
        K.signals(mid, x, u, 0.0, p, sig)
        q = dx[n_phys:]
        v_m, v_b, i_b, t_m = sig[K.Sig.V_M], sig[K.Sig.V_B], sig[K.Sig.I_B], sig[K.Sig.T_M]
        om, im = x[K.S.OMEGA_M], x[K.S.I_M]
        assert q[K.Q.E1_V2S] == pytest.approx(ix.control_energy_integrand(v_m), rel=1e-12)
        assert q[K.Q.E2_J] == pytest.approx(ix.mechanical_power_w(t_m, om), rel=1e-12)
        assert q[K.Q.E3_J] == pytest.approx(ix.electrical_power_w(v_m, im), rel=1e-12)
        assert q[K.Q.E4_J] == pytest.approx(ix.battery_power_w(v_b, i_b), rel=1e-12)
        assert q[K.Q.J1] == pytest.approx(ix.j1_integrand(u), rel=1e-12)
        assert q[K.Q.J2] == pytest.approx(ix.j2_integrand(om, im), rel=1e-12)
        assert q[K.Q.J3] == pytest.approx(ix.j3_integrand(u, im), rel=1e-12)
        if m.battery == "liion":  # the plant states SOC_n in percent (paper's unit)
            j4 = ix.j4_ion_integrand(100.0 * x[bo + K.Li.SOC], x[bo + K.Li.V_C1],
                                     x[bo + K.Li.V_C2], im)
            assert q[K.Q.J4] == pytest.approx(j4, rel=1e-12)
        elif m.battery == "leadacid":
            j4 = ix.j4_acid_integrand(x[bo + K.La.Q_B], x[bo + K.La.THETA_B],
                                      x[bo + K.La.I_1], im)
            assert q[K.Q.J4] == pytest.approx(j4, rel=1e-12)
