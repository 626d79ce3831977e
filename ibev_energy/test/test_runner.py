"""Offline runner: pairing, validation, the two engines agree, energy = plant bookkeeping."""

import io
import math

import numpy as np
import pytest

from ibev_energy.offline import fastloop
from ibev_energy.offline.runner import (MODELS, REPORT_KEYS, Scenario,
                                        build, run_scenario)
from ibev_energy.offline.trace import Progress, TraceWriter, read_trace
from ibev_msgs_py import provenance

NUMERIC = [k for k in REPORT_KEYS if k not in ("model", "design_model", "plant", "cycle",
                                               "estimator", "controller", "noise", "engine",
                                               "wall_s") + provenance.KEYS]


@pytest.mark.parametrize("design,plant", [("SMK-1", "IMK-1"), ("SMK-2", "IMK-3"),
                                          ("IMK-2", "IMK-2"), ("IMK-4", "IMK-4"),
                                          ("SMT-1", "IMT-1"), ("SMT-2", "IMT-3"),
                                          ("IMT-3", "IMT-3")])
def test_default_pairing_follows_the_paper(design, plant):
    assert Scenario(model=design).resolved() == (design, plant)


def test_pairing_overrides_are_independent():
    assert Scenario(model="IMK-1", design_model="SMK-1").resolved() == ("SMK-1", "IMK-1")
    assert Scenario(model="SMK-1", plant="IMK-2").resolved() == ("SMK-1", "IMK-2")
    assert len(MODELS) == 12


@pytest.mark.parametrize("kwargs,needle", [
    (dict(model="IMK-7"), "model: 'IMK-7' is not accepted; accepted: SMK-1"),
    (dict(estimator="ekf"), "estimator: 'ekf' is not accepted"),
    (dict(controller="mpc"), "controller: 'mpc' is not accepted; accepted: lqi, pi"),
    (dict(seed=-1), "seed: -1, accepted an integer >= 0"),
    (dict(rate_hz=0.5), r"rate_hz: 0.5, accepted \[1, 10000\] Hz"),
    (dict(r_vv=0.0), "r_vv: 0.0, accepted a finite variance > 0"),
    (dict(plant="IMT-1"), "different output"),
])
def test_scenario_validation_names_field_and_accepted_values(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        Scenario(**kwargs)


def _assert_reports_close(a, b, rel=1e-9):
    # the same scenario by either engine: the same parameters and code
    assert {k: a[k] for k in provenance.KEYS} == {k: b[k] for k in provenance.KEYS}
    for k in NUMERIC:
        va, vb = a[k], b[k]
        if isinstance(va, float) and math.isnan(va):
            assert math.isnan(vb), k
            continue
        assert vb == pytest.approx(va, rel=rel, abs=1e-12), k
    _assert_blocks_close(a, b, rel)


def _assert_blocks_close(a, b, rel):
    # drive quality (the kernel per step vs per chunk) and the estimation error
    da, db = a["drive_quality"], b["drive_quality"]
    assert set(da) == set(db) and da["dq_steps"] == a["steps"]
    for k, va in da.items():
        if isinstance(va, float):
            assert db[k] == pytest.approx(va, rel=rel, abs=1e-12), k
        elif k == "band_excursion_list":
            assert [(e["kind"], e["steps"], e["side"]) for e in db[k]] == \
                [(e["kind"], e["steps"], e["side"]) for e in va]
        else:
            assert db[k] == va, k
    assert a["estimation_error_without_truth"] == b["estimation_error_without_truth"]
    ea, eb = a["estimation_error"], b["estimation_error"]
    assert set(ea) == set(eb) and (bool(ea) == (a["estimator"] != "none"))
    for label, v in ea.items():
        assert eb[label]["unit"] == v["unit"]
        for f in ("rms", "max"):
            assert eb[label][f] == pytest.approx(v[f], rel=rel, abs=1e-12), (label, f)


@pytest.mark.parametrize("kwargs", [
    dict(model="IMK-1", estimator="none"),
    dict(model="IMK-1", estimator="kalman", noise=True, seed=7),
    dict(model="IMK-1", estimator="luenberger5"),
    dict(model="IMK-3", estimator="kalman", noise=True, seed=5),
    dict(model="SMK-2", estimator="none"),
    dict(model="IMK-1", estimator="luenberger4", noise=True, seed=2),
    dict(model="SMK-1", estimator="none", controller="pi"),
    dict(model="IMK-2", estimator="kalman"),
    # the paper's pair: both on the applied duty
    dict(model="IMK-1", estimator="kalman", controller="lqi", noise=True, seed=4),
    dict(model="IMK-3", estimator="kalman", controller="lqi"),
    dict(model="IMK-1", estimator="kalman_im", controller="lqi_ff", noise=True, seed=3),
    dict(model="IMK-4", estimator="kalman_im", controller="lqi_ff"),
    dict(model="IMK-3", estimator="none", controller="lqi_ff"),
    # the drive's speed limit below the flat test's 3000 rpm: current, power and speed limits
    dict(model="IMK-1", estimator="kalman_im", controller="lqi_ff",
         overrides=(("motor.n_max_rpm", 2600.0),), design="nominal"),
])
def test_fast_engine_equals_reference_on_flat(kwargs):
    sc = Scenario(cycle="flat", **kwargs)
    ref = run_scenario(sc, engine="reference")
    fast = run_scenario(sc, engine="fast")
    assert ref.report["engine"] == "reference" and fast.report["engine"] == "fast"
    _assert_reports_close(ref.report, fast.report)
    if "overrides" in kwargs:  # every motoring limit acted, and both engines count alike
        for key in ("current_limited_s", "power_limited_s", "speed_limited_s"):
            assert ref.report[key] > 0.5 and fast.report[key] == ref.report[key], key
    # E4 of the report is the plant's own bookkeeping (reference engine steps Plant itself)
    assert fast.report["E4_Wh"] * 3600.0 == pytest.approx(ref.setup.plant.energy["E4_J"],
                                                          rel=1e-9)
    assert fast.report["E4_Wh"] == pytest.approx(
        fast.report["E4_traction_Wh"] - fast.report["E4_regen_Wh"], rel=1e-9, abs=1e-9)


def test_noise_seed_changes_result_and_is_reproducible():
    a = run_scenario(Scenario(cycle="flat", estimator="kalman", noise=True, seed=1), engine="fast")
    b = run_scenario(Scenario(cycle="flat", estimator="kalman", noise=True, seed=1), engine="fast")
    c = run_scenario(Scenario(cycle="flat", estimator="kalman", noise=True, seed=2), engine="fast")
    assert a.report["E4_Wh"] == b.report["E4_Wh"]
    assert a.report["E4_Wh"] != c.report["E4_Wh"]


def test_energy_report_is_the_plant_bookkeeping_in_wh():
    res = run_scenario(Scenario(model="IMK-1", cycle="flat", estimator="none"))
    e = res.setup.plant.energy
    rep = res.report
    for key, src in (("E2_Wh", "E2_J"), ("E3_Wh", "E3_J"), ("E4_Wh", "E4_J"),
                     ("E4_traction_Wh", "E4_traction_J"), ("E4_regen_Wh", "E4_regen_J"),
                     ("friction_brake_Wh", "friction_brake_J")):
        assert rep[key] == pytest.approx(e[src] / 3600.0, rel=1e-12), key
    assert rep["E1_V2s"] == e["E1_V2s"] and rep["J1"] == e["J1"]
    assert rep["distance_km"] == pytest.approx(e["distance_m"] / 1000.0, rel=1e-12)
    assert rep["soc_end"] < rep["soc_start"] <= 1.0
    assert rep["duration_s"] == pytest.approx(15.0) and rep["steps"] == 1500


def test_sampled_battery_power_integrates_to_e4(tmp_path):
    # The plant books E4 inside its RK4 step; integrating the 100 Hz samples of V_b i_b
    # with the trapezoid rule (indices module) must land close to it.
    from ibev_energy.metrics import indices as ix
    path = tmp_path / "t.csv"
    res = run_scenario(Scenario(model="IMK-1", cycle="flat", estimator="none"),
                       trace_path=path, engine="fast")
    tr = read_trace(path)
    p_w = ix.battery_power_w(tr["v_b_v"], tr["i_b_a"])
    e4_sampled_j = ix.integrate_uniform(p_w, 0.01, "trapezoid")
    assert e4_sampled_j == pytest.approx(res.report["E4_Wh"] * 3600.0, rel=0.02)


def test_fast_and_reference_traces_agree(tmp_path):
    sc = Scenario(model="IMK-1", cycle="flat", estimator="kalman", noise=True, seed=3)
    run_scenario(sc, trace_path=tmp_path / "r.csv", engine="reference")
    run_scenario(sc, trace_path=tmp_path / "f.csv", engine="fast")
    r, f = read_trace(tmp_path / "r.csv"), read_trace(tmp_path / "f.csv")
    assert list(r) == list(f)
    assert len(r["t_s"]) == 1500
    for k in r:
        np.testing.assert_allclose(f[k], r[k], rtol=1e-9, atol=1e-9, err_msg=k)


def test_progress_is_silent_for_short_runs_and_reports_long_ones():
    t = [0.0]
    buf = io.StringIO()
    prog = Progress("x", stream=buf, quiet_for_s=2.0, every_s=1.0, clock=lambda: t[0])
    prog(10, 100)
    assert buf.getvalue() == ""
    t[0] = 2.5
    prog(50, 100)
    t[0] = 2.7
    prog(60, 100)  # throttled
    t[0] = 3.0
    prog(100, 100)  # final line always once started
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and "step 50/100" in lines[0] and "step 100/100" in lines[1]


def test_trace_writer_checks_widths(tmp_path):
    with TraceWriter(tmp_path / "a.csv", ["a_s", "b_m"]) as w:
        w.write_row([1.0, 2.0])
        w.write_rows(np.array([[3.0, 4.0], [5.0, 6.0]]))
        with pytest.raises(ValueError, match="row has 3 values, the trace has 2 columns"):
            w.write_row([1.0, 2.0, 3.0])
    tr = read_trace(tmp_path / "a.csv")
    np.testing.assert_array_equal(tr["b_m"], [2.0, 4.0, 6.0])


@pytest.mark.parametrize("kind", ["lqi", "lqi_ff"])
def test_engines_agree_on_the_commanded_duty_readings(kind):
    """The paper's pair read without the applied duty (the filter predicting with the
    command, the law not told what was applied): both engines follow the objects' flags."""
    from ibev_energy.offline.reference_engine import reference_loop

    def setup():
        s = build(Scenario(model="IMK-1", cycle="flat", estimator="kalman", controller=kind,
                           noise=True, seed=6))
        s.estimator.applied_input = False
        s.controller.tracks_applied_duty = False
        return s

    ref = reference_loop(setup(), None, None)
    _, fast, _ = fastloop.run_setup(setup())
    for f in ("sq_err_kmh2", "max_err_kmh", "saturated_steps", "current_limited_steps",
              "soc_end"):
        assert getattr(fast, f) == pytest.approx(getattr(ref, f), rel=1e-9, abs=1e-12), f
    np.testing.assert_allclose(fast.ee.acc, ref.ee.acc, rtol=1e-9, atol=1e-12)
    # and it is another run than the one on the applied duty
    on_applied = run_scenario(Scenario(model="IMK-1", cycle="flat", estimator="kalman",
                                       controller=kind, noise=True, seed=6), engine="fast")
    assert on_applied.report["speed_rmse_kmh"] != pytest.approx(
        math.sqrt(ref.sq_err_kmh2 / ref.steps), rel=1e-9)


def test_fast_engine_refuses_what_it_cannot_replay():
    setup = build(Scenario(design_model="IMK-3", plant="IMK-1", cycle="flat", estimator="none"))
    assert "derived plant labels" in fastloop.supports(setup)
    with pytest.raises(ValueError, match="fast engine: estimator 'none' needs derived"):
        fastloop.run_setup(setup)
    # run_scenario(engine="fast") falls back to the reference loop and says so
    res = run_scenario(Scenario(design_model="IMK-3", plant="IMK-1", cycle="flat",
                                estimator="none"), engine="fast")
    assert res.report["engine"] == "reference"


def test_fast_engine_equals_reference_across_chunks_with_noise_and_grade(tmp_path):
    """More steps than one chunk: the per-chunk reference, grade and noise blocks join up."""
    n_samples = 451  # 450 s at 100 Hz = 45000 steps, two chunk boundaries
    t = np.arange(n_samples, dtype=float)
    v_kmh = 40.0 + 20.0 * np.sin(t / 30.0)
    grade = 0.03 * np.sin(t / 50.0)
    path = tmp_path / "hilly.csv"
    path.write_text("time_s,speed_kmh,grade_frac\n" + "".join(
        f"{a:.1f},{b:.6f},{g:.6f}\n" for a, b, g in zip(t, v_kmh, grade)))
    assert (n_samples - 1) * 100 > 2 * fastloop.CHUNK
    sc = Scenario(model="IMK-1", cycle=str(path), estimator="kalman", noise=True, seed=11)
    ref = run_scenario(sc, engine="reference")
    fast = run_scenario(sc, engine="fast")
    assert fast.report["engine"] == "fast" and fast.report["steps"] == 45000
    _assert_reports_close(ref.report, fast.report)


def test_fast_run_memory_does_not_grow_with_the_run_length():
    """Ten times the steps (same cycle at 1000 Hz instead of 100 Hz): the peak traced
    allocation stays within 1.5x (no per-step arrays; it was 6x before the chunked
    reference and noise)."""
    import tracemalloc
    fastloop.load_compiled()
    run_scenario(Scenario(model="IMK-1", cycle="wltc1", estimator="kalman", noise=True),
                 engine="fast")  # imports and caches outside the measured window
    peaks = {}
    for rate_hz in (100.0, 1000.0):
        tracemalloc.start()
        res = run_scenario(Scenario(model="IMK-1", cycle="wltc1", estimator="kalman",
                                    noise=True, seed=1, rate_hz=rate_hz), engine="fast")
        peaks[rate_hz] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert res.report["engine"] == "fast"
        assert res.report["steps"] == round(1611 * rate_hz)
    assert peaks[1000.0] < 1.5 * peaks[100.0], peaks


def test_report_splits_time_at_the_current_limit_from_duty_clipping():
    """The flat test is current-limited for most of its 15 s while the duty is not clipped:
    the report says so (it used to say only saturated_s = 0)."""
    rep = run_scenario(Scenario(model="IMK-1", cycle="flat", controller="lqi_ff",
                                estimator="kalman_im"), engine="fast").report
    assert rep["current_limited_s"] > 10.0 and rep["saturated_s"] < 0.1
    cruise = run_scenario(Scenario(model="IMK-1", cycle="nedc", controller="lqi_ff",
                                   estimator="kalman_im"), engine="fast").report
    # NEDC asks for little power; its stops ask for more braking than regeneration gives
    assert cruise["current_limited_s"] < 0.05 * cruise["duration_s"]
    assert cruise["regen_limited_s"] > 10.0


def test_the_limiter_side_is_where_the_applied_voltage_left_the_command():
    from ibev_plant import kernels as K
    sig = np.zeros(K.NSIG)
    sig[K.Sig.V_CMD], sig[K.Sig.V_M] = 30.0, 30.0
    assert K.limiter_side(0.5, sig) == 0
    sig[K.Sig.V_M] = 12.0
    sig[K.Sig.MOTOR_LIM_KIND] = K.Limit.CURRENT  # what the kernel sets with the drive on
    assert K.limiter_side(0.5, sig) == 1
    sig[K.Sig.V_M] = 40.0
    assert K.limiter_side(-0.2, sig) == -1
    assert K.limiter_side(0.0, sig) == 0  # drive off: the current decays, no limit
