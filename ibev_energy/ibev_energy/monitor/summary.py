"""A few lines a person reads at the end of a run
(``python -m ibev_energy.monitor.summary REPORT``).

``scripts/run_cycle.sh`` prints them after every run; the numbers come from ``report.json``
alone, with the precision a reader needs (energies to 4 significant digits, times to 0.1 s).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence


def _num(v: Any, fmt: str, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:{fmt}}{unit}"


def duration_text(seconds: Optional[float]) -> str:
    """``"42.0 s"``, ``"3 min 05 s"``, ``"1 h 02 min"``: a wall or simulated time."""
    if seconds is None or not math.isfinite(seconds):
        return "n/a"
    if seconds < 100.0:
        return f"{seconds:.1f} s"
    s = int(round(seconds))
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def summary_lines(rep: Mapping[str, Any], run_dir: Optional[Path] = None) -> List[str]:
    """The summary of one report: what ran, energy, tracking, completeness, where to look."""
    lines = [f"{rep.get('design_model') or rep.get('model')} on {rep.get('plant')}, "
             f"{rep.get('cycle')}, {rep.get('estimator')}/{rep.get('controller')}"
             f"{', noise' if rep.get('noise') else ''}: "
             f"{duration_text(rep.get('duration_s'))} simulated in "
             f"{duration_text(rep.get('wall_s'))}"]
    lines.append(f"energy E4 {_num(rep.get('E4_Wh'), '.4g', ' Wh')} "
                 f"({_num(rep.get('Wh_per_km'), '.4g', ' Wh/km')} over "
                 f"{_num(rep.get('distance_km'), '.3f', ' km')}), SOC "
                 f"{_num(rep.get('soc_start'), '.4f')} -> {_num(rep.get('soc_end'), '.4f')}")
    track = (f"speed RMSE {_num(rep.get('speed_rmse_kmh'), '.2f', ' km/h')}, max error "
             f"{_num(rep.get('speed_max_err_kmh'), '.2f', ' km/h')}")
    dq = rep.get("drive_quality")
    if isinstance(dq, Mapping):
        track += (f"; outside the +-{_num(dq.get('band_tolerance_kmh'), 'g')} km/h / "
                  f"+-{_num(dq.get('band_window_s'), 'g')} s band "
                  f"{_num(dq.get('band_outside_s'), '.1f', ' s')} in "
                  f"{dq.get('band_excursions', 'n/a')} excursion(s) (full load "
                  f"{_num(dq.get('band_full_load_s'), '.1f', ' s')}, control "
                  f"{_num(dq.get('band_control_s'), '.1f', ' s')}, longest "
                  f"{_num(dq.get('band_longest_s'), '.1f', ' s')})")
    lines.append(track)
    if isinstance(dq, Mapping):
        lines.append(f"SAE J2951: RMSSE {_num(dq.get('rmsse_kmh'), '.2f', ' km/h')}, IWR "
                     f"{_num(dq.get('j2951_iwr_pct'), '+.2f', ' %')}, ER "
                     f"{_num(dq.get('j2951_er_pct'), '+.2f', ' %')}, DR "
                     f"{_num(dq.get('j2951_dr_pct'), '+.2f', ' %')}; vehicle "
                     f"{_num(dq.get('pmr_w_per_kg'), '.1f', ' W/kg')}, WLTC class "
                     f"{dq.get('wltc_class') or 'n/a'}")
        if dq.get("wltc_warning"):
            lines.append(f"warning: {dq['wltc_warning']}")
    complete = rep.get("complete")
    if complete is not None:
        state = "complete" if complete else "INCOMPLETE"
        if complete and rep.get("lossless") is False:
            state += f", NOT lossless ({rep.get('missing_steps')} missing)"
        elif complete:
            state += ", lossless"
        if rep.get("incomplete_reason"):
            state += f": {rep['incomplete_reason']}"
        lines.append(f"run {state}; {rep.get('steps')} steps")
    if run_dir is not None:
        plots = run_dir / "plots"
        lines.append(f"report {run_dir / 'report.json'}"
                     + (f", plots {plots}/" if plots.is_dir() else ""))
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m ibev_energy.monitor.summary RUN_DIR/report.json``: print the summary (exit 2
    if the file cannot be read)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m ibev_energy.monitor.summary REPORT.json", file=sys.stderr)
        return 2
    path = Path(args[0])
    try:
        rep: Dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        print(f"summary: error: {path}: {exc}", file=sys.stderr)
        return 2
    for line in summary_lines(rep, path.parent):
        print(line)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
