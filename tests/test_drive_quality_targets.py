"""Drive quality of the default drive-cycle law (``lqi_ff`` with ``kalman_im``) against the
targets a control engineer sets, each shown failing on a counter-example: the paper's law
(``lqi`` with ``kalman``, both on the applied duty) where it still misses the target, and
where it meets it (no chatter at the current limit) the same law and filter read without
the applied duty (``NAIVE``: the filter predicting with the commanded duty, the law freezing
its integrator on a trip of the *estimated* motor current instead of tracking the applied
duty), which is how the paper's pair ran before.

Definitions (docs/drive_quality.md): the WLTP band is +-2 km/h / +-1 s around the reference,
judged in the run itself (the report's ``drive_quality`` block: the compiled kernel; a step is
at full load by the one rule ``ibev_plant.kernels.at_full_load``: the drive's limiter cut the
command, the duty is full, or the motor current is within 2 % of the motoring limit in force,
its current limit or above base speed its power limit); the speed RMSE outside full load is
the block's ``speed_rmse_off_limit_kmh``; a duty reversal is a sign change between successive
duty increments larger than 0.02.

The rated drive (12.45 kW, ibev_plant/MODELS.md) tops out near 100 km/h: NEDC's 120 km/h and
WLTC 3b's high and extra-high phases are driven at full load, so there the targets ask that
every band excursion is a full-load one and that the speed error elsewhere is small.
"""

import functools
import math

import numpy as np
import pytest

from ibev_energy.metrics import drive_quality as dq

DEFAULT = ("lqi_ff", "kalman_im")
PAPER = ("lqi", "kalman")
#: the paper's pair without the applied duty (module docstring)
NAIVE = ("lqi", "kalman", "commanded")
LIMIT_FRAC = 0.98  # "current-limited": within 2 % of the limit (ripple, reversals)
TRIP_MARGIN_FRAC = 0.02  # NAIVE's trip: 2 % below the current limit


def _naive(setup):
    """``setup`` with the filter predicting with the command and the law freezing on a trip
    of the estimated current (``[-inf, i_max_a]``), not told the applied duty."""
    from ibev_controller.lqi import LqiController

    setup.estimator.applied_input = False
    ctl = LqiController(setup.design, dt_s=setup.dt_s,
                        i_limits_a=(-math.inf, setup.params_plant.motor.i_max_a),
                        i_margin_frac=TRIP_MARGIN_FRAC)
    ctl.tracks_applied_duty = False
    setup.controller = ctl
    return setup


@functools.lru_cache(maxsize=None)
def drive(model, cycle, law, tmp="/tmp"):
    """(report, trace columns as arrays, drive-quality block, i_max_a) of one fast run."""
    import tempfile
    from ibev_energy.offline import fastloop
    from ibev_energy.offline.runner import Scenario, run_scenario
    from ibev_energy.offline.scenario import build, make_report
    from ibev_energy.offline.trace import read_trace
    from ibev_plant.models import default_params_for

    controller, estimator = law[:2]
    sc = Scenario(model=model, cycle=cycle, controller=controller, estimator=estimator)
    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/trace.csv"
        if law == NAIVE:
            setup = _naive(build(sc))
            energy, stats, _ = fastloop.run_setup(setup, path)
            report, plant_model = make_report(setup, energy, stats, 0.0, "fast"), \
                setup.plant_model
        else:
            res = run_scenario(sc, trace_path=path, engine="fast")
            report, plant_model = res.report, res.setup.plant_model
        tr = read_trace(path)
    tr = {k: np.asarray(v, dtype=float) for k, v in tr.items()}
    params = default_params_for(plant_model)
    i_max = params.motor.i_max_a
    block = report["drive_quality"]
    return report, tr, block, i_max


def reversals_per_s_while_limited(tr, i_max, dt_s):
    du = np.diff(tr["u_c"])
    limited = tr["i_m_a"][1:] >= LIMIT_FRAC * i_max
    big = np.flatnonzero(np.abs(du) > 0.02)
    flips = [k for a, k in zip(big[:-1], big[1:]) if np.sign(du[a]) != np.sign(du[k])
             and limited[k]]
    t_lim = limited.sum() * dt_s
    return len(flips) / t_lim if t_lim else 0.0, t_lim


def current_ripple_frac(tr, i_max, dt_s, edge_s=0.5):
    """Peak-to-peak motor current over the current-limited stretch (its first and last
    ``edge_s`` left out: entering and leaving the limit is no ripple), per limit."""
    lim = np.flatnonzero(tr["i_m_a"] >= LIMIT_FRAC * i_max)
    if lim.size == 0:
        return 0.0
    e = int(round(edge_s / dt_s))
    inner = np.arange(lim[0] + e, lim[-1] - e)
    if inner.size == 0:
        return 0.0
    i = tr["i_m_a"][inner]
    return float((i.max() - i.min()) / i_max)


@pytest.mark.slow
@pytest.mark.parametrize("law,ok", [(DEFAULT, True), (PAPER, True), (NAIVE, False)])
def test_flat_no_chatter_at_the_current_limit(law, ok):
    rep, tr, _, i_max = drive("IMK-1", "flat", law)
    dt = rep["duration_s"] / rep["steps"]
    rate, t_lim = reversals_per_s_while_limited(tr, i_max, dt)
    assert t_lim > 5.0  # the flat test is current-limited most of the time either way
    ripple = current_ripple_frac(tr, i_max, dt)
    assert bool(rate <= 1.0 and ripple < 0.01) is ok, (rate, ripple)


def _only_full_load_excursions(model, cycle, law):
    """Every band excursion of the report's block at full load, and the block's speed RMSE
    outside full load within 0.8 km/h."""
    _, _, q, _ = drive(model, cycle, law)
    rmse_free = q["speed_rmse_off_limit_kmh"]
    return (q["band_control_s"] == 0.0 and rmse_free <= 0.8,
            (q["band_control_s"], q["band_full_load_s"], rmse_free))


@pytest.mark.slow
@pytest.mark.parametrize("model", ["IMK-1", "IMK-3"])
def test_nedc_only_full_load_excursions(model):
    ok, why = _only_full_load_excursions(model, "nedc", DEFAULT)
    assert ok, why
    # the 120 km/h of the extra-urban phase is beyond the rated drive: that is the one miss
    assert why[1] > 30.0, why


@pytest.mark.slow
def test_nedc_paper_law_leaves_the_band_under_control():
    ok, why = _only_full_load_excursions("IMK-1", "nedc", PAPER)
    assert not ok, why


@pytest.mark.slow
@pytest.mark.parametrize("model", ["IMK-1", "IMK-3"])
def test_wltc3b_only_full_load_excursions(model):
    ok, why = _only_full_load_excursions(model, "wltc3b", DEFAULT)
    assert ok, why


@pytest.mark.slow
@pytest.mark.parametrize("law,ok", [(DEFAULT, True), (PAPER, False)])
def test_no_negative_duty_at_standstill(law, ok):
    _, tr, _, _ = drive("IMK-1", "nedc", law)
    stand = (tr["ref_speed_mps"] == 0.0) & (np.abs(tr["speed_mps"]) < 0.1)
    assert stand.sum() > 1000
    assert bool(float(tr["u_c"][stand].mean()) >= 0.0) is ok


@pytest.mark.slow
@pytest.mark.parametrize("law,ok", [(DEFAULT, True), (PAPER, False)])
def test_motor_current_estimate_within_5_percent_of_the_limit(law, ok):
    _, tr, _, i_max = drive("IMK-1", "nedc", law)
    rms = math.sqrt(float(np.mean((tr["xhat_i_m_a"] - tr["i_m_a"]) ** 2)))
    assert bool(rms < 0.05 * i_max) is ok, rms


@pytest.fixture(scope="module")
def full_load_step(tmp_path_factory):
    """A cycle no drive of this class follows: 0 to 30 km/h in 2.5 s, then held to 10 s
    (the drive accelerates at its current limit to about 6.7 s)."""
    path = tmp_path_factory.mktemp("cycles") / "step_30kmh.csv"
    path.write_text("# 0-30 km/h in 2.5 s, held\ntime_s,speed_kmh\n0,0\n2.5,30\n10,30\n")
    return str(path)


def landing(tr, i_max):
    """After the last step at the current limit: the lowest duty while the car is more than
    0.05 km/h below the reference, the largest speed error from 1 s after it on, and the
    largest overshoot (km/h)."""
    dt = float(tr["t_s"][1] - tr["t_s"][0])
    k0 = int(np.flatnonzero(tr["i_m_a"] >= LIMIT_FRAC * i_max)[-1])
    v, r, u = (tr["speed_mps"][k0:] * 3.6, tr["ref_speed_mps"][k0:] * 3.6, tr["u_c"][k0:])
    below = r - v > 0.05
    k1 = int(round(1.0 / dt))
    return (float(u[below].min()), float(np.max(np.abs(v[k1:] - r[k1:]))),
            float(np.max(v - r)))


@pytest.mark.slow
@pytest.mark.parametrize("model,law,ok", [("IMK-1", DEFAULT, True), ("IMK-3", DEFAULT, True),
                                          ("IMK-1", PAPER, False)])
def test_after_full_load_the_car_lands_on_the_reference(full_load_step, model, law, ok):
    """No braking while below the reference, within 0.2 km/h of it 1 s after the drive
    leaves its limit, no overshoot beyond 0.2 km/h. The paper's law (no feedforward) is
    still 1.7 km/h below after that second."""
    _, tr, _, i_max = drive(model, full_load_step, law)
    u_min, err_kmh, over_kmh = landing(tr, i_max)
    assert bool(u_min >= 0.0 and err_kmh <= 0.2 and over_kmh <= 0.2) is ok, \
        (u_min, err_kmh, over_kmh)
