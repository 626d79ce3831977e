"""The end-of-run summary and the live progress record."""

import math

import pytest

from ibev_energy.monitor.monitor_node import progress_fields
from ibev_energy.monitor.summary import duration_text, main, summary_lines

REP = {"model": "IMK-1", "design_model": "IMK-1", "plant": "IMK-1", "cycle": "nedc",
       "estimator": "kalman", "controller": "lqi", "noise": False, "duration_s": 1180.0,
       "wall_s": 95.4321, "E4_Wh": 1063.2252232, "Wh_per_km": 96.512945, "distance_km": 11.0163,
       "soc_start": 1.0, "soc_end": 0.85, "speed_rmse_kmh": 1.932098, "speed_max_err_kmh": 7.29,
       "complete": True, "steps": 118000}


@pytest.mark.parametrize("s,text", [(0.04, "0.0 s"), (15.000000000000002, "15.0 s"),
                                    (99.94, "99.9 s"), (185.2, "3 min 05 s"),
                                    (3725.0, "1 h 02 min"), (math.nan, "n/a")])
def test_durations_read_with_sensible_precision(s, text):
    assert duration_text(s) == text


def test_summary_names_the_run_energy_tracking_and_state():
    lines = summary_lines(REP)
    assert lines[0] == "IMK-1 on IMK-1, nedc, kalman/lqi: 19 min 40 s simulated in 95.4 s"
    assert lines[1] == "energy E4 1063 Wh (96.51 Wh/km over 11.016 km), SOC 1.0000 -> 0.8500"
    assert lines[2] == "speed RMSE 1.93 km/h, max error 7.29 km/h"
    assert lines[3] == "run complete, lossless; 118000 steps"


def test_summary_prints_the_band_and_j2951_of_the_drive_quality_block():
    dq = {"band_tolerance_kmh": 2.0, "band_window_s": 1.0, "band_outside_s": 13.35,
          "band_excursions": 2, "band_full_load_s": 12.0, "band_control_s": 1.35,
          "band_longest_s": 12.0, "rmsse_kmh": 0.512, "j2951_iwr_pct": -1.234,
          "j2951_er_pct": 0.5, "j2951_dr_pct": None, "pmr_w_per_kg": 63.31, "wltc_class": "3",
          "wltc_warning": None}
    lines = summary_lines(dict(REP, drive_quality=dq))
    assert lines[2] == ("speed RMSE 1.93 km/h, max error 7.29 km/h; outside the +-2 km/h / "
                        "+-1 s band 13.3 s in 2 excursion(s) (full load 12.0 s, control 1.4 s, "
                        "longest 12.0 s)")
    assert lines[3] == ("SAE J2951: RMSSE 0.51 km/h, IWR -1.23 %, ER +0.50 %, DR n/a; vehicle "
                        "63.3 W/kg, WLTC class 3")
    assert lines[4] == "run complete, lossless; 118000 steps"
    warned = summary_lines(dict(REP, drive_quality=dict(dq, wltc_warning="cycle too high")))
    assert "warning: cycle too high" in warned
    assert not any(line.startswith("warning") for line in lines)


def test_summary_says_when_a_complete_run_lost_steps_or_stopped():
    lost = summary_lines(dict(REP, lossless=False, missing_steps=17))
    assert "run complete, NOT lossless (17 missing); 118000 steps" in lost
    stopped = summary_lines(dict(REP, complete=False, incomplete_reason="interrupted by SIGINT"))
    assert "run INCOMPLETE: interrupted by SIGINT; 118000 steps" in stopped


def test_summary_reads_missing_figures_as_not_available():
    lines = summary_lines(dict(REP, E4_Wh=None, Wh_per_km=math.nan))
    assert lines[1].startswith("energy E4 n/a (n/a over")


def test_summary_command_refuses_a_missing_file(tmp_path, capsys):
    assert main([str(tmp_path / "nope.json")]) == 2
    assert "nope.json" in capsys.readouterr().err


def test_progress_before_the_end_is_known_and_after():
    early = progress_fields({"last_step": None, "end_step": None, "E4_Wh": 0.0}, 0.01, "running")
    assert early["last_step"] == -1 and early["sim_s"] == 0.0 and early["end_s"] is None
    late = progress_fields({"last_step": 1499, "end_step": 1499, "E4_Wh": 57.9}, 0.01, "complete")
    assert late["sim_s"] == pytest.approx(15.0) and late["end_s"] == pytest.approx(15.0)
