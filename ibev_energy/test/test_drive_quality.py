"""Drive quality against analytic cases and constructed counter-examples of every rule."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ibev_energy.metrics import drive_quality as dq

DT_S = 0.01
KMH = 1.0 / 3.6  # m/s per km/h
NO_LOAD = dq.RoadLoad(a_n=0.0, b_n_per_mps=0.0, c_n_per_mps2=0.0, test_mass_kg=1000.0)
SMALL_EV = dq.RoadLoad(a_n=90.0, b_n_per_mps=1.4, c_n_per_mps2=0.42, test_mass_kg=700.0)


def pwl_kmh(knots):
    """Reference callable of a piecewise-linear trace given as (t_s, speed_kmh) knots."""
    t = np.array([k[0] for k in knots], dtype=float)
    v = np.array([k[1] for k in knots], dtype=float) * KMH
    return lambda t_s: np.interp(t_s, t, v)


def grid(t_end_s, dt_s=DT_S):
    return np.arange(int(round(t_end_s / dt_s)) + 1) * dt_s


def steps_where(t, mask):
    return int(np.count_nonzero(mask(t)))


# ------------------------------------------------------------------ driven == target
def test_driven_equal_to_target_rates_zero_everywhere():
    ref = pwl_kmh([(0, 0), (5, 0), (15, 60), (30, 60), (40, 20), (50, 0), (60, 0)])
    t = grid(60.0)
    r = dq.evaluate_drive_quality(ref(t), ref, DT_S, SMALL_EV)
    assert r.band.outside_s == 0.0 and r.band.excursions == 0 and r.band.longest_s == 0.0
    assert r.band.full_load_s == 0.0 and r.band.control_s == 0.0
    j = r.j2951
    assert j.ce_target_j > 0 and j.distance_target_m > 0
    for name in ("er_pct", "dr_pct", "eer_pct", "ascr_pct", "iwr_pct", "rmsse_kmh"):
        assert getattr(j, name) == 0.0, name
    assert r.speed_rmse_kmh == 0.0
    # the target's distance is the trace's: trapezoid of the 1 s knots within smoothing error
    assert j.distance_target_m == pytest.approx(np.trapezoid(ref(t), t), rel=2e-3)


# ------------------------------------------------------------------ band verdicts
RAMP = [(0, 0), (5, 0), (15, 100), (30, 100)]  # 10 km/h per s from 5 s to 15 s


def test_one_second_lag_on_a_ramp_stays_inside():
    # v(t) = ref(t - 1) is the lowest point of the window [t - 1, t + 1] on a rising ramp:
    # 2 km/h inside the band at every step, whatever the slope
    ref = pwl_kmh(RAMP)
    t = grid(30.0)
    r = dq.evaluate_drive_quality(ref(t - 1.0), ref, DT_S, NO_LOAD)
    assert r.band.outside_s == 0.0 and r.band.excursions == 0
    # and with no tolerance at all it touches the edge but is not beyond it
    r0 = dq.evaluate_drive_quality(ref(t - 1.0), ref, DT_S, NO_LOAD, tolerance_kmh=0.0)
    assert r0.band.outside_s == 0.0


def test_two_second_lag_on_a_ramp_has_the_computed_excursion():
    # deficit below the window's lowest point ref(t - 1): ref(t - 1) - ref(t - 2), which is
    # 10 (t - 6) on [6, 7], 10 on [7, 16], 170 - 10 t on [16, 17]: > 2 km/h for 6.2 < t < 16.8
    ref = pwl_kmh(RAMP)
    t = grid(30.0)
    r = dq.evaluate_drive_quality(ref(t - 2.0), ref, DT_S, NO_LOAD)
    n_out = steps_where(t, lambda t: (t > 6.2 + 1e-9) & (t < 16.8 - 1e-9))
    assert n_out == 1059
    assert r.band.outside_s == pytest.approx(n_out * DT_S, abs=1e-12)
    assert r.band.excursions == 1
    (ex,) = r.band.excursion_list
    assert ex.side == dq.BELOW and ex.kind == dq.CONTROL and ex.steps == n_out
    assert ex.start_s == pytest.approx(6.21) and ex.end_s == pytest.approx(16.80)
    assert ex.worst_deviation_kmh == pytest.approx(10.0 - 2.0, abs=1e-9)


def test_constant_offset_of_3_kmh_is_outside_exactly_where_the_window_is_flat():
    # v = ref + 3 km/h is above max(window) + 2 where max(window) - ref(t) < 1 km/h:
    # holds, and ramps only within 0.1 s (up at 10 km/h/s) or 0.2 s (down at 5 km/h/s) of
    # their ends; worked out: [0, 9.1), (14.9, 30.2), (40.8, 50]
    ref = pwl_kmh([(0, 0), (10, 0), (15, 50), (30, 50), (40, 0), (50, 0)])
    t = grid(50.0)
    r = dq.evaluate_drive_quality(ref(t) + 3.0 * KMH, ref, DT_S, NO_LOAD)
    eps = 1e-9
    spans = [(0 <= t) & (t < 9.1 - eps), (t > 14.9 + eps) & (t < 30.2 - eps), (t > 40.8 + eps)]
    counts = [int(np.count_nonzero(s)) for s in spans]
    assert counts == [910, 1529, 920]
    assert r.band.outside_s == pytest.approx(sum(counts) * DT_S, abs=1e-12)
    assert r.band.excursions == 3
    assert [e.steps for e in r.band.excursion_list] == counts
    assert all(e.side == dq.ABOVE for e in r.band.excursion_list)
    assert all(e.worst_deviation_kmh == pytest.approx(1.0, abs=1e-9)
               for e in r.band.excursion_list)
    assert r.band.longest_s == pytest.approx(15.29, abs=1e-9)
    assert r.speed_rmse_kmh == pytest.approx(3.0, abs=1e-9)


@pytest.mark.parametrize("offset_kmh,outside", [(2.0, False), (2.01, True), (-2.0, False),
                                                (-2.01, True)])
def test_tolerance_edge_2_00_inside_2_01_outside(offset_kmh, outside):
    ref = pwl_kmh([(0, 50), (10, 50)])
    t = grid(10.0)
    r = dq.evaluate_drive_quality(np.full(t.size, (50.0 + offset_kmh) * KMH), ref, DT_S,
                                  NO_LOAD)
    assert r.band.outside_s == pytest.approx(t.size * DT_S if outside else 0.0, abs=1e-12)
    if outside:
        (ex,) = r.band.excursion_list
        assert ex.side == (dq.ABOVE if offset_kmh > 0 else dq.BELOW)
        assert ex.worst_deviation_kmh == pytest.approx(0.01, abs=1e-9)


def test_window_reaches_exactly_one_second_either_side():
    # a 60 km/h spike at t = 20 s on a 50 km/h trace; 57 km/h is inside only while the
    # spike is within +-1.0 s (k = 1900 .. 2100), outside 0.01 s further
    ref = pwl_kmh([(0, 50), (19.99, 50), (20.0, 60), (20.01, 50), (40, 50)])
    t = grid(40.0)
    r = dq.evaluate_drive_quality(np.full(t.size, 57.0 * KMH), ref, DT_S, NO_LOAD)
    first, second = r.band.excursion_list
    assert (first.start_s, first.steps) == (0.0, 1900)
    assert first.end_s == pytest.approx(19.0)
    assert second.start_s == pytest.approx(21.01) and second.steps == t.size - 2101


def test_window_ends_are_looked_up_when_not_a_whole_number_of_steps():
    # dt = 0.03 s: the grid inside [t - 1, t + 1] reaches only t - 0.99; a 1 s lag with no
    # tolerance sits exactly on the window's lower end, the reference samples linearly
    # interpolated at t - 1 (the reference is what the controller sees: its samples), and
    # is inside only if that end is looked up
    dt = 0.03
    ref = pwl_kmh(RAMP)
    t = grid(30.0, dt)
    samples = ref(t)
    lagged = np.interp(t - 1.0, t, samples)
    # without the end look-up the lowest grid point of the window is above it on the ramp
    k = np.arange(t.size)
    grid_min = np.array([samples[max(0, i - 33):i + 34].min() for i in k])
    assert np.count_nonzero(lagged < grid_min - 1e-9) > 200
    r = dq.evaluate_drive_quality(lagged, samples, dt, NO_LOAD, tolerance_kmh=0.0)
    assert r.band.outside_s == 0.0
    lag = dq.evaluate_drive_quality(ref(t - 1.1), ref, dt, NO_LOAD, tolerance_kmh=0.0)
    assert lag.band.outside_s > 9.0


# ------------------------------------------------------------------ full load vs control
def _plateau_excursion(at_limit):
    ref = pwl_kmh([(0, 50), (20, 50)])
    t = grid(20.0)
    v = np.full(t.size, 50.0 * KMH)
    out = (t >= 5.0 - 1e-9) & (t < 8.0 - 1e-9)  # 300 steps at 45 km/h
    v[out] = 45.0 * KMH
    return dq.evaluate_drive_quality(v, ref, DT_S, NO_LOAD, at_limit=at_limit(t, out))


def test_excursion_at_the_limit_throughout_is_full_load():
    r = _plateau_excursion(lambda t, out: out.copy())
    (ex,) = r.band.excursion_list
    assert ex.kind == dq.FULL_LOAD and ex.steps == 300 and ex.side == dq.BELOW
    assert r.band.full_load_s == pytest.approx(3.0) and r.band.control_s == 0.0


def test_excursion_with_one_step_not_at_the_limit_is_control():
    def lim(t, out):
        m = out.copy()
        m[np.flatnonzero(out)[150]] = False  # one step in the middle
        return m
    r = _plateau_excursion(lim)
    (ex,) = r.band.excursion_list
    assert ex.kind == dq.CONTROL and ex.steps == 300
    assert r.band.control_s == pytest.approx(3.0) and r.band.full_load_s == 0.0


def test_seconds_outside_split_by_class():
    ref = pwl_kmh([(0, 50), (30, 50)])
    t = grid(30.0)
    v = np.full(t.size, 50.0 * KMH)
    a = (t >= 5.0 - 1e-9) & (t < 7.0 - 1e-9)
    b = (t >= 15.0 - 1e-9) & (t < 15.5 - 1e-9)
    v[a | b] = 55.0 * KMH
    r = dq.evaluate_drive_quality(v, ref, DT_S, NO_LOAD, at_limit=a)
    assert r.band.excursions == 2
    assert r.band.full_load_s == pytest.approx(2.0) and r.band.control_s == pytest.approx(0.5)
    assert r.band.outside_s == pytest.approx(2.5) and r.band.longest_s == pytest.approx(2.0)


# ------------------------------------------------------------------ SAE J2951
def _wavy_positive_kmh(t):
    return (40.0 + 25.0 * np.sin(0.21 * t) + 8.0 * np.sin(0.9 * t + 1.0)) * KMH


@pytest.mark.parametrize("factor", [0.97, 1.05])
def test_scaled_driven_trace_rates_in_powers_of_the_factor(factor):
    # D = f T: distance and absolute speed change scale with f; inertial work and, without
    # road load, cycle energy with f^2 (force and distance both scale)
    t = grid(60.0)
    target = _wavy_positive_kmh(t)  # always above standstill, so no truncation
    ref = dq.reference_from_samples(target, DT_S)
    j = dq.evaluate_drive_quality(factor * target, ref, DT_S, NO_LOAD).j2951
    f = factor
    assert j.dr_pct == pytest.approx((f - 1) * 100, rel=1e-9)
    assert j.ascr_pct == pytest.approx((f - 1) * 100, rel=1e-9)
    assert j.iwr_pct == pytest.approx((f * f - 1) * 100, rel=1e-9)
    assert j.er_pct == pytest.approx((f * f - 1) * 100, rel=1e-9)
    assert j.eer_pct == pytest.approx((1 - f / (f * f)) * 100, rel=1e-9)


@pytest.mark.parametrize("load,power", [(dq.RoadLoad(120.0, 0.0, 0.0, 800.0), 1),
                                        (dq.RoadLoad(0.0, 3.0, 0.0, 800.0), 2),
                                        (dq.RoadLoad(0.0, 0.0, 0.4, 800.0), 3)])
def test_constant_speed_energy_scales_with_the_road_load_term(load, power):
    # no acceleration: CE = F(v) * distance, so A, B v, C v^2 give f, f^2, f^3
    f = 1.1
    t = grid(20.0)
    target = np.full(t.size, 15.0)
    j = dq.evaluate_drive_quality(f * target, dq.reference_from_samples(target, DT_S), DT_S,
                                  load).j2951
    assert j.er_pct == pytest.approx((f ** power - 1) * 100, rel=1e-9)
    assert j.ascr_pct != j.ascr_pct  # no speed change in the target: undefined, NaN
    assert j.iw_target_j == 0.0


def test_small_cycle_energy_by_hand():
    # control at 10 Hz (no resampling), standstill cut 0.03 m/s (no sample is that slow)
    # driven x = 0 0 0 5 5 5 m/s; pass 1 (ends repeated): 0 1 2 3 4 5;
    # pass 2: 0.6 1.2 2 3 3.8 4.4.  a = 0, 7, 9, 9, 7, 0 m/s^2 (central, 0.2 s), distance
    # 0.1 z per sample but none for the first: 0 .12 .2 .3 .38 .44 m (1.44 m).
    # M_e = 1.015 * 200 = 203 kg: F_i = 0, 1421, 1827, 1827, 1421, 0 N;
    # F_rl = 10 + z^2 = -, 11.44, 14, 19, 24.44, 29.36 N.
    # CE = 1432.44 * .12 + 1841 * .2 + 1846 * .3 + 1445.44 * .38 + 29.36 * .44 = 1656.0784 J
    # IW = 1421 * .12 + 1827 * .2 + 1827 * .3 + 1421 * .38 = 1624 J, ASC = .1 * 32 = 3.2 m/s
    # target x = 5 5 5 0 0 0 (the mirror): z = 4.4 3.8 3 2 1.2 0.6, a = 0 -7 -9 -9 -7 0;
    # the braking samples have F < 0 and count nothing: CE = (10 + .36) * .06 = 0.6216 J,
    # IW = 0 (so IWR is undefined), distance 1.06 m, ASC 3.2 m/s.
    # RMSSE: differences -3.8 -2.6 -1 1 2.6 3.8 -> sqrt(44.4 / 6) m/s.
    load = dq.RoadLoad(a_n=10.0, b_n_per_mps=0.0, c_n_per_mps2=1.0, test_mass_kg=200.0)
    r = dq.evaluate_drive_quality([0, 0, 0, 5, 5, 5], [5, 5, 5, 0, 0, 0], 0.1, load)
    j = r.j2951
    assert j.samples_10hz == 6
    assert j.ce_driven_j == pytest.approx(1656.0784, rel=1e-12)
    assert j.iw_driven_j == pytest.approx(1624.0, rel=1e-12)
    assert j.asc_driven_mps == pytest.approx(3.2, rel=1e-12)
    assert j.distance_driven_m == pytest.approx(1.44, rel=1e-12)
    assert j.ce_target_j == pytest.approx(0.6216, rel=1e-12)
    assert j.iw_target_j == 0.0 and math.isnan(j.iwr_pct)
    assert j.distance_target_m == pytest.approx(1.06, rel=1e-12)
    assert j.ascr_pct == pytest.approx(0.0, abs=1e-12)
    assert j.er_pct == pytest.approx((1656.0784 - 0.6216) / 0.6216 * 100, rel=1e-12)
    assert j.dr_pct == pytest.approx((1.44 - 1.06) / 1.06 * 100, rel=1e-12)
    assert j.rmsse_kmh == pytest.approx(math.sqrt(44.4 / 6) * 3.6, rel=1e-12)
    rep = dq.as_report(r)
    assert rep["j2951_iwr_pct"] is None  # NaN in the report is null


def test_standstill_truncation_applies_to_each_trace_on_its_own():
    # a target creeping at 0.02 m/s is standstill; a driven trace at 0.05 m/s is not
    t = grid(5.0, 0.1)
    j = dq.evaluate_drive_quality(np.full(t.size, 0.05), lambda t_s: 0.02, 0.1, NO_LOAD).j2951
    assert j.distance_target_m == 0.0
    assert j.distance_driven_m == pytest.approx(0.05 * 0.1 * (t.size - 1), rel=1e-12)
    assert math.isnan(j.dr_pct)


def _j2951_batch(t, vd, vt, load, standstill_mps=0.03):
    """Independent array implementation of the same J2951 recipe, for the streaming one."""
    tau = np.arange(int(math.floor(t[-1] / 0.1 + 1e-9)) + 1) * 0.1
    out = []
    for v in (vd, vt):
        z = np.interp(tau, t, v)
        for _ in range(2):
            z = np.convolve(np.pad(z, 2, mode="edge"), np.full(5, 0.2), mode="valid")
        z = np.where(z <= standstill_mps, 0.0, z)
        a = np.zeros_like(z)
        a[1:-1] = (z[2:] - z[:-2]) / 0.2
        dd = z * 0.1
        dd[0] = 0.0
        fi = load.equivalent_mass_kg * a
        f = load.force_n(z) + fi
        out.append(dict(ce=np.sum(np.maximum(f, 0) * dd), d=dd.sum(),
                        asc=np.sum(np.abs(a)) * 0.1, iw=np.sum(np.where(fi > 0, fi, 0) * dd),
                        z=z))
    rmsse = math.sqrt(np.mean((out[0]["z"] - out[1]["z"]) ** 2)) * 3.6
    return out, rmsse, tau.size


@pytest.mark.parametrize("dt_s", [0.01, 0.03, 0.25])
def test_streaming_j2951_equals_an_array_implementation(dt_s):
    ref = pwl_kmh([(0, 0), (3, 0), (10, 45), (18, 45), (25, 70), (33, 10), (37, 0), (41, 0)])
    t = grid(41.0, dt_s)
    rng = np.random.default_rng(7)
    vd = np.maximum(ref(t - 0.4) + rng.normal(0, 0.15, t.size), 0.0)
    vt = ref(t)
    (d, tg), rmsse, n = _j2951_batch(t, vd, vt, SMALL_EV)
    j = dq.evaluate_drive_quality(vd, ref, dt_s, SMALL_EV).j2951
    assert j.samples_10hz == n
    for got, want in [(j.ce_driven_j, d["ce"]), (j.ce_target_j, tg["ce"]),
                      (j.distance_driven_m, d["d"]), (j.distance_target_m, tg["d"]),
                      (j.asc_driven_mps, d["asc"]), (j.asc_target_mps, tg["asc"]),
                      (j.iw_driven_j, d["iw"]), (j.iw_target_j, tg["iw"]), (j.rmsse_kmh, rmsse)]:
        assert got == pytest.approx(want, rel=1e-9)
    assert j.er_pct == pytest.approx((d["ce"] - tg["ce"]) / tg["ce"] * 100, rel=1e-9)
    eer = (1 - (1 + j.dr_pct / 100) / (1 + j.er_pct / 100)) * 100
    assert j.eer_pct == pytest.approx(eer, rel=1e-12)


# ------------------------------------------------------------------ streaming
def test_result_mid_stream_does_not_disturb_the_stream():
    ref = pwl_kmh([(0, 0), (4, 30), (8, 30), (12, 0)])
    t = grid(12.0)
    v = ref(t - 0.3) * 1.02
    lim = (t > 2) & (t < 3)
    a = dq.DriveQuality(ref, DT_S, SMALL_EV)
    b = dq.DriveQuality(ref, DT_S, SMALL_EV)
    for k in range(t.size):
        a.add(k, v[k], bool(lim[k]))
        b.add(k, v[k], bool(lim[k]))
        if k % 97 == 0:
            b.result()
    assert a.result() == b.result()


def _brute_force_outside_steps(v, r, w, tol):
    """Out-of-band steps by the definition, window by window (independent of the kernel)."""
    out = 0
    for k in range(v.size):
        win = r[max(0, k - w):k + w + 1]
        out += bool(v[k] > win.max() + tol + 1e-12 or v[k] < win.min() - tol - 1e-12)
    return out


def test_state_does_not_grow_and_stays_right_over_many_ring_wraps():
    # a periodic reference (10 s) with rising and falling parts fills the window's monotone
    # queues as far as they can go; the state vector is allocated once, its size set by the
    # window and dt, and after 20 000 steps (~100 turns of every ring) the verdict still
    # equals a brute-force evaluation of the definition
    def ref(t_s):
        return (30.0 + 20.0 * np.sin(2 * np.pi * t_s / 10.0)) * KMH

    from ibev_energy.metrics import dq_kernels as K

    w = int(round(dq.BAND_WINDOW_S / DT_S))
    peaks = {}
    for n in (2_000, 20_000):
        acc = dq.DriveQuality(ref, DT_S, SMALL_EV)
        state = acc.state
        size0 = acc.state_size
        t = np.arange(n) * DT_S
        v = ref(t - 1.5)  # lags 1.5 s: leaves the band on the steep parts
        peak = 0
        for k in range(n):
            acc.add(k, float(v[k]), False)
            peak = max(peak, int(state[K.D.QMAX_T] - state[K.D.QMAX_H]),
                       int(state[K.D.QMIN_T] - state[K.D.QMIN_H]))
        assert acc.state is state and acc.state_size == size0
        assert size0 == K.state_size(dq.BAND_WINDOW_S, DT_S) < 1500
        peaks[n] = peak
        res = acc.result()
        want = _brute_force_outside_steps(v, ref(t), w, 2.0 * KMH)
        assert want > 0 and round(res.band.outside_s / DT_S) == want
    assert peaks[2_000] == peaks[20_000] <= 2 * w + 1


def test_add_rejects_steps_out_of_order_and_bad_speeds():
    acc = dq.DriveQuality(lambda t_s: 10.0, DT_S, SMALL_EV)
    with pytest.raises(ValueError, match=r"k = 1, but the next step is 0"):
        acc.add(1, 10.0)
    acc.add(0, 10.0)
    with pytest.raises(ValueError, match=r"k = 0, but the next step is 1"):
        acc.add(0, 10.0)
    with pytest.raises(ValueError, match=r"driven_speed_mps = nan at step 1; accepted"):
        acc.add(1, float("nan"))
    with pytest.raises(ValueError, match=r"dt_s = 0.0; accepted: a finite number > 0"):
        dq.DriveQuality(lambda t_s: 0.0, 0.0, SMALL_EV)
    with pytest.raises(ValueError, match=r"test_mass_kg = -1.0; accepted"):
        dq.RoadLoad(0.0, 0.0, 0.0, -1.0)
    bad_ref = dq.DriveQuality(lambda t_s: float("inf"), DT_S, SMALL_EV)
    with pytest.raises(ValueError, match=r"reference_speed_at\(0.0\) = inf"):
        bad_ref.add(0, 1.0)


def test_empty_run_reports_nan_not_an_error():
    r = dq.DriveQuality(lambda t_s: 0.0, DT_S, SMALL_EV).result()
    assert r.steps == 0 and r.band.outside_s == 0.0 and math.isnan(r.speed_rmse_kmh)
    json.dumps(dq.as_report(r), allow_nan=False)


# ------------------------------------------------------------------ road load, WLTC class
def test_module_does_not_import_the_plant():
    code = "import sys, ibev_energy.metrics.drive_quality; print('ibev_plant' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_road_load_from_plant_params():
    from ibev_plant.params import default_params

    p = default_params("liion")
    rl = dq.road_load_from_params(p)
    v, g, m = p.vehicle, p.gear, p.motor
    assert rl.a_n == pytest.approx(v.c_rr * v.m_v_kg * v.g_mps2)
    assert rl.c_n_per_mps2 == pytest.approx(0.5 * v.rho_air_kgpm3 * v.c_d * v.a_f_m2)
    # B from the viscous power at speed v: b omega^2 summed over the shafts = B v^2
    om_w = 1.0 / v.r_w_m  # wheel speed at 1 m/s
    p_visc = (m.b_m_nms_per_rad * (g.n * om_w) ** 2 + g.b_t_nms_per_rad * (g.n_t * om_w) ** 2
              + g.b_w_nms_per_rad * om_w ** 2)
    assert rl.b_n_per_mps == pytest.approx(p_visc)
    assert rl.test_mass_kg == v.m_v_kg
    assert rl.equivalent_mass_kg == pytest.approx(1.015 * v.m_v_kg)
    with pytest.raises(TypeError, match="expected ibev_plant.params.PlantParams"):
        dq.road_load_from_params({"m_v_kg": 700})


@pytest.mark.parametrize("power_w,mass_kg,vmax,cls", [
    (22_000.0, 1000.0, None, "1"), (22_010.0, 1000.0, None, "2"),
    (34_000.0, 1000.0, None, "2"), (34_010.0, 1000.0, None, "3"),
    (34_010.0, 1000.0, 119.9, "3a"), (34_010.0, 1000.0, 120.0, "3b")])
def test_wltc_class_boundaries(power_w, mass_kg, vmax, cls):
    assert dq.wltc_class(dq.power_to_mass_w_per_kg(power_w, mass_kg), vmax) == cls


@pytest.mark.parametrize("cycle,power_w,vmax,warns", [
    ("wltc3b", 30_000.0, 110.0, True),   # class 2 vehicle on class 3b
    ("WLTC2", 30_000.0, 110.0, False),   # its own class
    ("wltc1", 30_000.0, 110.0, False),   # a lower class never warns
    ("wltc2", 22_000.0, 90.0, True),     # 22 W/kg is class 1
    ("wltp", 40_000.0, 115.0, True),     # 3a vehicle on 3b (the alias)
    ("wltc3b", 40_000.0, None, False),   # class 3, v_max unknown: no 3a/3b verdict
    ("nedc", 10_000.0, 90.0, False)])    # not a WLTC
def test_cycle_of_a_higher_class_warns(cycle, power_w, vmax, warns):
    c = dq.check_wltc_class(cycle, power_w, 1000.0, vmax)
    assert (c.warning is not None) == warns
    if warns:
        assert cycle in c.warning and f"class {c.vehicle_class}" in c.warning
    if cycle == "nedc":
        assert c.cycle_class is None


def test_wltc_rejects_bad_inputs():
    with pytest.raises(ValueError, match=r"kerb_mass_kg = 0; accepted: a finite number > 0"):
        dq.power_to_mass_w_per_kg(10_000.0, 0)
    with pytest.raises(ValueError, match=r"pmr_w_per_kg = -3; accepted"):
        dq.wltc_class(-3)


# ------------------------------------------------------------------ report
def test_report_is_flat_strict_json_with_units_in_the_keys():
    ref = pwl_kmh([(0, 50), (20, 50)])
    t = grid(20.0)
    v = np.where((t > 5) & (t < 6), 45.0, 50.0) * KMH
    wltc = dq.check_wltc_class("wltc3b", 15_000.0, 700.0, 100.0)
    r = dq.evaluate_drive_quality(v, ref, DT_S, SMALL_EV, wltc=wltc)
    rep = dq.as_report(r)
    text = json.dumps(rep, allow_nan=False)
    assert json.loads(text) == rep
    for key in ("band_outside_s", "band_excursions", "band_longest_s", "band_full_load_s",
                "band_control_s", "j2951_er_pct", "j2951_dr_pct", "j2951_eer_pct",
                "j2951_ascr_pct", "j2951_iwr_pct", "rmsse_kmh", "speed_rmse_kmh",
                "pmr_w_per_kg", "wltc_class", "wltc_warning"):
        assert key in rep, key
    assert rep["band_excursions"] == 1 and rep["wltc_class"] == "1"
    assert rep["pmr_w_per_kg"] == pytest.approx(15_000.0 / 700.0)
    (ex,) = rep["band_excursion_list"]
    assert ex["kind"] == dq.CONTROL and ex["side"] == dq.BELOW
    assert all(not isinstance(v, (dict, list)) for k, v in rep.items()
               if k != "band_excursion_list")
