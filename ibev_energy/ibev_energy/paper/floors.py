"""The numerical floor of the report's numbers: how much a Table 2 value changes when the
plant's integration sub-step is halved (the ``floor/...`` runs of
:func:`ibev_energy.paper.runs.plan`), which every significance verdict of the report and of
the ensemble stands on."""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence

from ibev_energy.paper.report_text import INDICES
from ibev_energy.paper.runs import SPEED_MODELS, JobResult



def _ours_value(rep: Dict[str, Any], key: str) -> Optional[float]:
    v = rep.get(key) if rep else None
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


FLOOR_KEYS = INDICES + ("E4_Wh", "soc_change")


def numerical_floors(results: Dict[str, JobResult], profiles: Sequence[str]
                     ) -> Dict[str, Dict[str, Dict[str, float]]]:
    """``{profile: {model: {index: floor}}}``: |ours - ours with the plant's integration
    sub-step halved| per Table 2 run (NaN where a run is missing or failed)."""
    out: Dict[str, Dict[str, Dict[str, float]]] = {}
    for prof in profiles:
        out[prof] = {}
        for m in SPEED_MODELS:
            a, b = results.get(f"t2/{prof}/{m}"), results.get(f"floor/{prof}/{m}")
            cell = {}
            for k in FLOOR_KEYS:
                va = _ours_value(a.report, k) if (a is not None and a.ok) else None
                vb = _ours_value(b.report, k) if (b is not None and b.ok) else None
                ok = va is not None and vb is not None
                cell[k] = abs(va - vb) if ok else float("nan")
                cell["rel_" + k] = (abs(va - vb) / abs(va) if ok and va != 0.0
                                    else float("nan"))
            out[prof][m] = cell
    return out


def _floor_rel(floors, profiles, models, key) -> float:
    """Largest relative numerical floor of ``key`` over the models and profiles, from the
    floors and the values of the Table 2 runs (NaN when one is missing)."""
    worst = 0.0
    for prof in profiles:
        for m in models:
            f = floors.get(prof, {}).get(m, {}).get("rel_" + key, float("nan"))
            if not math.isfinite(f):
                return float("nan")
            worst = max(worst, f)
    return worst
