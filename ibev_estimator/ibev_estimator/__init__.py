"""Kalman filters and Luenberger observers for the IBEV models, and the estimator node.

``make_estimator(kind, lin, dt_s, r_ww=0.2, r_vv=0.2, x0=None)`` builds one of
``"kalman"`` (stationary, DARE), ``"kalman_tv"`` (time-varying, filterpy),
``"luenberger4"`` (reduced order), ``"luenberger5"`` (full order) or ``"none"``
(passthrough of the true state). ``lin`` is an ``ibev_msgs_py.linear_model.LinearModel``
(or a dict/object with its fields, read by ``LinearModel.coerce``).
The paper's noise values are ``R_ww = R_vv = 0.2`` (Section V.B).

Noise rule (``noise_rule=``, see :func:`effective_r_ww`): ``R_vv`` is always the sensor's
per-sample variance in output units (the plant's ``NoiseSpec.r_vv``). ``R_ww`` is read

* ``"normalised"`` (default for a model with an operating point): in the coordinates of
  the controller's default weighting rule (duty per unit, output per tolerance band
  ``y_tol = TRACK_TOL_FRAC |C x_op|``), so the paper's *ratio* ``R_ww / R_vv = 1`` holds
  there; in the model's SI units this is ``R_ww / y_tol^2`` (0.2 -> 5.07e-3 duty^2 s for
  the speed models, y_tol = 6.28 rad/s). Reason: read raw, 0.2 duty^2 s is a process
  noise of ~4.5 full duties per 10 ms sample on the SI models; the filter then follows
  the sensor (L[i_m] ~ 1.1e3 A per rad/s on IMK-1) and the noisy loop saturated 5.8 of
  the 15 s of the flat profile (measured, helper report);
* ``"paper_raw"``: as given, in the model's own units (the paper's number taken literally;
  also used for models without an operating point, e.g. the printed matrices).
"""

from typing import Any, Optional, Sequence, Tuple

import numpy as np

from ibev_msgs_py import catalogue
from ibev_msgs_py.linear_model import LinearModel

from ibev_estimator.base import Estimator, PassThrough
from ibev_estimator.kalman import (MeasuredCurrentKalman, StationaryKalman, TimeVaryingKalman,
                                   continuous_kalman)
from ibev_estimator.luenberger import FullOrderLuenberger, ReducedOrderLuenberger

ESTIMATOR_KINDS = catalogue.ESTIMATOR_KINDS

_CLASSES = {
    "kalman": StationaryKalman,
    "kalman_tv": TimeVaryingKalman,
    "kalman_im": MeasuredCurrentKalman,
    "luenberger4": ReducedOrderLuenberger,
    "luenberger5": FullOrderLuenberger,
}


#: Noise rules of :func:`make_estimator` (module docstring).
NOISE_RULES = ("normalised", "paper_raw")
#: Output tolerance band of the normalised rule, as a fraction of the operating output
#: (the same 2 % as ``ibev_controller.lqi.TRACK_TOL_FRAC``; cores do not import each other).
TRACK_TOL_FRAC = 0.02


def effective_r_ww(model: Any, r_ww: float,
                   noise_rule: Optional[str] = None) -> Tuple[float, str, str]:
    """``(R_ww in model units, rule used, note)`` for the given ``r_ww`` and rule.

    ``model`` is a ``LinearModel`` (or what ``LinearModel.coerce`` reads). ``None`` picks
    ``"normalised"`` when the model has a non-zero operating output ``C x_op``, else
    ``"paper_raw"``. Normalised: ``R_ww / y_tol^2`` with
    ``y_tol = TRACK_TOL_FRAC |C x_op|`` (see the module docstring).
    """
    if not (np.isfinite(r_ww) and r_ww > 0):
        raise ValueError(f"r_ww: {r_ww}, accepted > 0")
    model = LinearModel.coerce(model)
    y_op = abs(float(model.C @ model.x_op))
    rule = noise_rule
    if rule is None:
        rule = "normalised" if y_op > 0.0 else "paper_raw"
    if rule not in NOISE_RULES:
        raise ValueError(f"noise_rule: {rule!r}, accepted {list(NOISE_RULES)}")
    if rule == "paper_raw":
        return float(r_ww), rule, f"R_ww = {r_ww:g} as given (model units)"
    if y_op == 0.0:
        raise ValueError("noise_rule: 'normalised' needs a non-zero operating output C x_op")
    y_tol = TRACK_TOL_FRAC * y_op
    eff = float(r_ww) / y_tol ** 2
    return eff, rule, (f"R_ww = {r_ww:g} read in normalised coordinates (output per "
                       f"tolerance band y_tol = {TRACK_TOL_FRAC:g} x |C x_op| = {y_tol:.6g}): "
                       f"{eff:.6g} in model units; R_vv = sensor variance as given")


def make_estimator(kind: str, lin: Any, dt_s: float, r_ww: float = 0.2, r_vv: float = 0.2,
                   x0: Optional[Sequence[float]] = None, noise_rule: Optional[str] = None,
                   **kwargs) -> Estimator:
    """Build an estimator of ``kind`` on the linear model ``lin`` at period ``dt_s``.

    ``x0`` defaults to zeros (standstill for physical models). ``noise_rule`` says how
    ``r_ww`` is read (:func:`effective_r_ww`; module docstring). The estimator records
    ``noise_rule``, ``r_ww_given``, ``r_ww_model`` and ``noise_note``. Extra keyword
    arguments go to the class (``poles``, ``speedup`` for observers, ``p0_diag`` for
    ``kalman_tv``).
    """
    if kind not in ESTIMATOR_KINDS:
        raise ValueError(f"kind: {kind!r}, accepted {list(ESTIMATOR_KINDS)}")
    model = LinearModel.coerce(lin)
    if kind == "none":
        est = PassThrough(model, dt_s, x0)
        eff, rule, note = float(r_ww), "none", "no filter"
    else:
        eff, rule, note = effective_r_ww(model, r_ww, noise_rule)
        est = _CLASSES[kind](model, dt_s, r_ww=eff, r_vv=r_vv, x0=x0, **kwargs)
    est.noise_rule, est.r_ww_given, est.r_ww_model, est.noise_note = rule, float(r_ww), eff, note
    return est


__all__ = ["make_estimator", "effective_r_ww", "NOISE_RULES", "ESTIMATOR_KINDS", "Estimator",
           "PassThrough", "StationaryKalman", "TimeVaryingKalman", "FullOrderLuenberger",
           "ReducedOrderLuenberger", "continuous_kalman"]
