"""The report's text: the labels of the J indices and of the verdicts, the number format,
markdown tables and the section record (``{"key", "title", "md", "data"}``) that every section
of ``ibev-reproduce`` returns (:mod:`ibev_energy.paper.reproduce`,
:mod:`ibev_energy.paper.claims`, :mod:`ibev_energy.paper.ensemble`)."""

from __future__ import annotations

import math
from typing import Any, List, Sequence

from ibev_energy.paper import verdict as rv

INDICES = ("J1", "J2", "J3", "J4")
SHORT = {rv.REPRODUCED: "reproduced", rv.NOT_REPRODUCED: "not reproduced",
         rv.NOT_REPRODUCIBLE: "not reproducible as stated", rv.NOT_AVAILABLE: "n/a"}


# --------------------------------------------------------------------------- formatting
def fmt(x: Any, sig: int = 4) -> str:
    """Number for the markdown tables (``n/a`` for None/NaN)."""
    if x is None:
        return "n/a"
    if isinstance(x, (list, tuple)) and len(x) == 2:  # complex as [re, im]
        re_, im_ = x
        if abs(im_) < 1e-12:
            return fmt(re_, sig)
        return f"{fmt(re_, sig)}{'+' if im_ >= 0 else '-'}{fmt(abs(im_), sig)}i"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(v):
        return "n/a"
    if v == 0.0:
        return "0"
    return f"{v:.{sig}g}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> List[str]:
    """GitHub markdown table lines."""
    out = ["| " + " | ".join(str(h) for h in header) + " |",
           "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(c).replace("|", "/") for c in r) + " |")
    return out


def _section(key: str, title: str, md: List[str], data: Any) -> dict:
    return {"key": key, "title": title, "md": md, "data": data}


def _unavailable(key: str, title: str, reason: str) -> dict:
    return _section(key, title, [f"not available: {reason}"],
                    {"not_available": reason})
