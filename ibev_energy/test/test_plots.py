"""Fig. 7 plots: six panels + combined, from arrays; single run and overlays."""

import numpy as np
import pytest

from ibev_energy.monitor.plots import COLUMNS, PANELS, plot_fig7


def fake_run(rng, n=300, scale=1.0):
    t = np.arange(n) * 0.05
    v = 60.0 * (1.0 - np.exp(-t / 3.0)) * scale
    return {
        "t_s": t, "speed_kmh": v, "ref_kmh": np.minimum(60.0, 20.0 * t),
        "omega_m_rpm": v * 50.0, "i_m_a": 80.0 * np.exp(-t) + rng.normal(0, 1, n),
        "u_c": np.clip(1.0 - t / 10.0, 0, 1), "soc_frac": 1.0 - 1e-4 * t,
        "v_b_v": 72.0 - 2.0 * np.exp(-t),
    }


def test_single_run_writes_seven_pngs(tmp_path):
    rng = np.random.default_rng(0)
    files = plot_fig7(fake_run(rng), tmp_path / "plots", title="IMK-1 / flat")
    assert len(files) == len(PANELS) + 1
    for f in files:
        data = f.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_overlay_of_several_runs(tmp_path):
    rng = np.random.default_rng(1)
    runs = {"SMK-1": fake_run(rng), "IMK-1": fake_run(rng, scale=0.9)}
    files = plot_fig7(runs, tmp_path, prefix="cmp")
    assert sorted(f.name for f in files) == sorted(
        [f"cmp_{p[0]}.png" for p in PANELS] + ["cmp_all.png"])


def test_nan_gaps_are_fine(tmp_path):
    run = fake_run(np.random.default_rng(2))
    run["soc_frac"] = np.full_like(run["t_s"], np.nan)  # simple model: no battery
    assert len(plot_fig7(run, tmp_path)) == 7


@pytest.mark.parametrize("mutate,exc,match", [
    (lambda r: r.pop("v_b_v"), KeyError, "v_b_v"),
    (lambda r: r.__setitem__("u_c", r["u_c"][:10]), ValueError, "u_c"),
])
def test_bad_input_named(tmp_path, mutate, exc, match):
    run = fake_run(np.random.default_rng(3))
    mutate(run)
    with pytest.raises(exc, match=match):
        plot_fig7(run, tmp_path)


def test_columns_cover_the_six_panels():
    assert COLUMNS[0] == "t_s" and len(COLUMNS) == 7


def test_band_is_the_reference_window_extremes_plus_minus_2_kmh():
    from ibev_energy.monitor.plots import band_kmh

    t = np.arange(101) * 0.1  # 0 .. 10 s
    ref = np.where(t >= 5.0 - 1e-9, 50.0, 0.0)  # a step at 5 s
    lo, hi = band_kmh(t, ref)
    i = lambda ts: int(round(ts / 0.1))  # noqa: E731
    # the reference rises between its samples at 4.9 and 5.0 s: the upper edge sees it from
    # exactly 1 s before 5.0, the lower edge until 1 s after 4.9
    assert hi[i(3.9)] == pytest.approx(2.0) and hi[i(4.0)] == pytest.approx(52.0)
    assert lo[i(5.9)] == pytest.approx(-2.0) and lo[i(6.0)] == pytest.approx(48.0)
    assert lo[i(0.0)] == pytest.approx(-2.0) and hi[i(10.0)] == pytest.approx(52.0)
    assert band_kmh(t[[0, 1, 3]], ref[[0, 1, 3]]) is None  # uneven samples: no band


def test_limit_spans_cover_the_samples_at_the_limit():
    from ibev_energy.monitor.plots import limit_spans

    t = np.arange(7, dtype=float)
    assert limit_spans(t, [0, 0, 1, 1, 0, 1, -1]) == [(2.0, 4.0), (5.0, 6.0)]
    assert limit_spans(t, [0, -1, 0, 0, 0, 0, 0]) == []  # the regeneration limit is not shaded


def test_speed_panel_with_band_and_limits_renders(tmp_path):
    rng = np.random.default_rng(2)
    run = fake_run(rng)
    run["limit_side"] = (run["t_s"] < 3.0).astype(float)
    files = plot_fig7(run, tmp_path / "p")
    assert files[0].name == "fig7_a_vehicle_speed.png" and files[0].stat().st_size > 5000
