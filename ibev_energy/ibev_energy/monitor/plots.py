"""Fig. 7-like plots of a run (matplotlib, Agg backend, no display needed).

Six panels, as the paper's Fig. 7: (a) vehicle speed and its reference, (b) motor speed,
(c) motor current, (d) control signal, (e) battery SOC, (f) battery voltage. One PNG per
panel plus one combined 3x2 figure. The functions take arrays, not a bag, so the bag
analysis, the offline runner's trace and the paper reproduction can all use them, and
several runs can be overlaid (one line per run, as the paper compares six models).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

#: (file stem, column, y label, title) of the six panels, in Fig. 7 order.
PANELS: Tuple[Tuple[str, str, str, str], ...] = (
    ("a_vehicle_speed", "speed_kmh", "vehicle speed (km/h)", "(a) vehicle speed and reference"),
    ("b_motor_speed", "omega_m_rpm", "motor speed (rpm)", "(b) motor speed"),
    ("c_motor_current", "i_m_a", "motor current (A)", "(c) motor current"),
    ("d_control_signal", "u_c", "duty u_c (-)", "(d) control signal"),
    ("e_soc", "soc_frac", "SOC (%)", "(e) battery state of charge"),
    ("f_battery_voltage", "v_b_v", "battery voltage (V)", "(f) battery voltage"),
)
#: Columns every run needs (``ref_kmh`` is drawn in panel a when present, with the WLTP
#: band around it; ``limit_side`` > 0, the drive at its motoring limit, is shaded there).
COLUMNS = ("t_s",) + tuple(p[1] for p in PANELS)


def band_kmh(t_s, ref_kmh):
    """``(lo, hi)``: the WLTP tolerance band around a reference sampled at ``t_s`` (km/h),
    from the drive-quality kernel (``ibev_energy.metrics.drive_quality``); None when the samples
    are not evenly spaced or not all finite (then no band can be drawn)."""
    from ibev_energy.metrics import drive_quality as dq

    t = np.asarray(t_s, dtype=float)
    r = np.asarray(ref_kmh, dtype=float) / dq.KMH_PER_MPS
    if t.size < 2 or not np.all(np.isfinite(r)):
        return None
    dt = np.diff(t)
    if not (dt[0] > 0.0 and np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9)):
        return None
    lo, hi = np.empty(t.size), np.empty(t.size)
    dq.evaluate_drive_quality(r, r, float(dt[0]), None, band_out=(lo, hi))
    return lo * dq.KMH_PER_MPS, hi * dq.KMH_PER_MPS


def limit_spans(t_s, limit_side):
    """``[(t0, t1), ...]``: the spans in which ``limit_side`` > 0 (each sample stands for
    the interval up to the next one)."""
    t = np.asarray(t_s, dtype=float)
    on = np.asarray(limit_side, dtype=float) > 0.0
    if t.size == 0 or not on.any():
        return []
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(np.int8), [0]))))
    return [(float(t[a]), float(t[b - 1]) + step) for a, b in zip(edges[::2], edges[1::2])]


def _runs(data) -> Dict[str, Mapping[str, np.ndarray]]:
    """One run (mapping of columns) or several (label -> mapping of columns)."""
    if isinstance(data, Mapping) and "t_s" in data:
        return {"": data}
    if isinstance(data, Mapping) and data and all(isinstance(v, Mapping) for v in data.values()):
        return dict(data)
    raise ValueError("plot data must be a mapping of columns (with 't_s') or a mapping "
                     "label -> mapping of columns")


def _check(label: str, run: Mapping[str, np.ndarray]) -> None:
    n = len(np.asarray(run["t_s"]))
    for col in COLUMNS:
        if col not in run:
            raise KeyError(f"run {label!r} lacks column {col!r}; needed: {', '.join(COLUMNS)}")
        if len(np.asarray(run[col])) != n:
            raise ValueError(f"run {label!r}: column {col!r} has {len(np.asarray(run[col]))} "
                             f"rows, t_s has {n}")


def _draw_band_and_limits(ax, run, t) -> None:
    """Panel (a) of one run: the tolerance band and the spans at the motoring limit."""
    if "limit_side" in run:
        for i, (a, b) in enumerate(limit_spans(t, run["limit_side"])):
            ax.axvspan(a, b, color="tab:orange", alpha=0.25, lw=0,
                       label="drive at its limit (full load)" if i == 0 else None)
    if "ref_kmh" in run:
        band = band_kmh(t, run["ref_kmh"])
        if band is not None:
            ax.fill_between(t, band[0], band[1], color="0.6", alpha=0.35, lw=0,
                            label="WLTP band +-2 km/h, +-1 s")


def _draw(ax, runs, col: str, ylabel: str, title: str) -> None:
    for label, run in runs.items():
        t = np.asarray(run["t_s"], dtype=float)
        y = np.asarray(run[col], dtype=float)
        if col == "soc_frac":
            y = 100.0 * y
        if col == "speed_kmh" and len(runs) == 1:
            _draw_band_and_limits(ax, run, t)
        line, = ax.plot(t, y, lw=1.2, label=label or ("vehicle" if col == "speed_kmh" else None))
        if col == "speed_kmh" and "ref_kmh" in run:
            ax.plot(t, np.asarray(run["ref_kmh"], dtype=float), lw=1.0, ls="--",
                    color="k" if len(runs) == 1 else line.get_color(),
                    label=("reference" if len(runs) == 1 else None))
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if len(runs) > 1 or col == "speed_kmh":
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=8, loc="best")


def plot_fig7(data, out_dir, title: Optional[str] = None, prefix: str = "fig7",
              dpi: int = 110) -> List[Path]:
    """Write the six Fig. 7 panels and the combined figure as PNG files.

    Parameters
    ----------
    data : mapping
        Either one run, a mapping with float arrays of equal shape (n,): ``t_s`` (s),
        ``speed_kmh``, ``ref_kmh`` (optional), ``omega_m_rpm``, ``i_m_a``, ``u_c``,
        ``soc_frac`` (0..1, drawn in %), ``v_b_v``, ``limit_side`` (optional: > 0 where
        the drive was at its motoring limit, shaded in panel a); or several runs, label ->
        such mapping. NaN samples leave gaps. With one run panel (a) also shows the WLTP
        tolerance band around ``ref_kmh`` (:func:`band_kmh`; from the plotted samples, so a
        decimated trace gives the band of its own spacing).
    out_dir : path-like
        Directory (created if missing).
    title : str, optional
        Super-title of the combined figure.
    prefix : str
        File name prefix: ``<prefix>_<panel>.png`` and ``<prefix>_all.png``.

    Returns
    -------
    list of Path
        The written files, the six panels then the combined figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = _runs(data)
    for label, run in runs.items():
        _check(label, run)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: List[Path] = []
    for stem, col, ylabel, ptitle in PANELS:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        _draw(ax, runs, col, ylabel, ptitle)
        fig.tight_layout()
        f = out / f"{prefix}_{stem}.png"
        fig.savefig(f, dpi=dpi)
        plt.close(fig)
        files.append(f)
    fig, axes = plt.subplots(3, 2, figsize=(11, 10))
    for ax, (stem, col, ylabel, ptitle) in zip(axes.flat, PANELS):
        _draw(ax, runs, col, ylabel, ptitle)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    f = out / f"{prefix}_all.png"
    fig.savefig(f, dpi=dpi)
    plt.close(fig)
    files.append(f)
    return files


def runs_from_columns(columns: Sequence[str], rows: np.ndarray) -> Dict[str, np.ndarray]:
    """Helper: a 2-D array (n, len(columns)) -> mapping of columns."""
    rows = np.asarray(rows, dtype=float)
    return {c: rows[:, i] for i, c in enumerate(columns)}
