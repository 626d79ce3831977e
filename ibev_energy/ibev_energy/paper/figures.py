"""Figures of the reproduction report (matplotlib, Agg backend), drawn from our runs only.

* :func:`fig7` - like the paper's Fig. 7 (a-f): the six design models on the flat profile,
  drawn by the energy-monitor helper's ``ibev_energy.monitor.plots.plot_fig7``.
* :func:`fig8` - like Fig. 8: the estimated design-model states of the observer cases.
* :func:`fig9` - like Fig. 9: (a) output, (b) control signal, (c) motor-speed estimation
  error of the observer cases.

Each takes plain ``{label: {column: list}}`` traces (the decimated runner traces of
:mod:`ibev_energy.paper.runs`) and a file path, and returns the path written.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RPM_PER_RADPS = 60.0 / (2.0 * math.pi)


def _col(tr: dict, name: str) -> Optional[np.ndarray]:
    v = tr.get(name)
    return None if v is None else np.asarray(v, dtype=float)


def fig7(traces: Dict[str, dict], path: str, title: str = "") -> str:
    """Fig. 7 (a-f) through the energy-monitor helper's :func:`ibev_energy.monitor.plots.plot_fig7`.

    Maps the runner trace onto its columns: motor speed from the (noise-free) output y =
    omega_m, motor current from the controller's state ``xhat_i_m_a`` (the true state
    when the run has no estimator). Writes ``<stem>_all.png`` and the six panels next to
    ``path``; returns the combined figure's path.
    """
    import os

    from ibev_energy.monitor.plots import plot_fig7

    runs = {}
    for name, tr in traces.items():
        t = _col(tr, "t_s")
        i_m = _col(tr, "xhat_i_m_a")
        runs[name] = {
            "t_s": t, "speed_kmh": _col(tr, "speed_mps") * 3.6,
            "ref_kmh": _col(tr, "ref_speed_mps") * 3.6,
            "omega_m_rpm": _col(tr, "y") * RPM_PER_RADPS,
            "i_m_a": i_m if i_m is not None else np.full_like(t, np.nan),
            "u_c": _col(tr, "u_c"), "soc_frac": _col(tr, "soc_frac"), "v_b_v": _col(tr, "v_b_v"),
        }
    out_dir, fname = os.path.split(path)
    stem = fname[:-len("_all.png")] if fname.endswith("_all.png") else os.path.splitext(fname)[0]
    files = plot_fig7(runs, out_dir, title=title or "Fig. 7 (ours): LQI designs on the flat "
                      "profile, each on its nonlinear plant", prefix=stem)
    return str(files[-1])


def fig8(traces: Dict[str, dict], path: str) -> str:
    """Estimated design-model states (``xhat_*``) of each observer case, one panel per state."""
    cols: List[str] = []
    for tr in traces.values():
        for c in tr:
            if c.startswith("xhat_") and c not in cols:
                cols.append(c)
    n = max(1, len(cols))
    ncol = 2
    nrow = int(math.ceil(n / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 2.8 * nrow), sharex=True, squeeze=False)
    for ax, c in zip(axes.ravel(), cols):
        for name, tr in traces.items():
            if c in tr:
                ax.plot(_col(tr, "t_s"), _col(tr, c), label=name, lw=1.0)
        ax.set_title(c[len("xhat_"):], fontsize=10)
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel()[len(cols):]:
        ax.set_visible(False)
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle("Fig. 8 (ours): design-model states seen by the controller, IMK-1, flat profile")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig9(traces: Dict[str, dict], path: str) -> str:
    """(a) vehicle speed, (b) control signal, (c) omega_m estimation error per case."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 10), sharex=True)
    for name, tr in traces.items():
        t = _col(tr, "t_s")
        axes[0].plot(t, _col(tr, "speed_mps") * 3.6, label=name, lw=1.0)
        axes[1].plot(t, _col(tr, "u_c"), label=name, lw=1.0)
        e = _col(tr, "est_err_omega_m_radps")
        if e is not None:
            axes[2].plot(t[: len(e)], e, label=name, lw=1.0)
    if traces:
        tr0 = next(iter(traces.values()))
        axes[0].plot(_col(tr0, "t_s"), _col(tr0, "ref_speed_mps") * 3.6, "k--", lw=0.8,
                     label="reference")
    axes[0].set_ylabel("(a) vehicle speed [km/h]")
    axes[1].set_ylabel("(b) u_c [-]")
    axes[2].set_ylabel("(c) omega_m estimate - true [rad/s]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 9 (ours): LQI with observers, IMK-1, flat profile")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
