"""The reference engine: the offline closed loop as a plain Python loop over the objects of
:func:`ibev_energy.offline.scenario.build` (the definition the fused loop and the ROS runtime
follow).

Time and step order
-------------------
``dt_ns = ibev_msgs_py.contract.dt_ns_from_rate(rate_hz)``, ``dt_s = dt_ns * 1e-9``; step k
has ``t_k = k * dt_s`` for k = 0 .. n_steps-1 (``Reference.n_steps``). In every step::

    m_k   = plant.measure()                       # sample at t_k (noisy y if noise is on;
                                                  #   one rng.standard_normal() per call)
    u_a   = V_m / (K_c V_b) of m_k (k > 0)        # the duty the drive applied over
                                                  #   [t_{k-1}, t_k]
    est.predict(u_a)  (k > 0)                     # estimators that predict with the applied
    est.update((y_k, i_m,k)) or est.update(y_k)   #   duty (kalman, kalman_im); those that
                                                  #   measure the current (kalman_im) update
                                                  #   on (y, i_m), the others on y alone
    est.update(m_k.y)                             # the others ("none": skipped)
    x_hat = est.x                                 # ("none": plant.state_as(design labels))
    r_k   = speed_to_output * ref.speed_mps(k)    # output units (omega_m, rad/s)
    u_k   = ctl.step(x_hat, r_k[, u_a])           # duty, held over [t_k, t_{k+1}); lqi and
                                                  #   lqi_ff also take the applied duty
    est.predict(u_k, dt_s)                        # the others ("none": skipped)
    plant.step(u_k, grade_frac=ref.grade_frac(k)) # integrates t_k -> t_{k+1}

Beside the statistics each step feeds the drive-quality kernel (speed, reference and the
at-limit flag ``limiter_side(...) > 0`` of the sample) and the estimation error (``x_hat``
after the update against ``plant.x``, the true state at t_k).
"""

from __future__ import annotations

import math

import numpy as np

from ibev_energy.offline.scenario import (RunStats, Setup, drive_quality_of, estimation_error_of,
                                          trace_columns)
from ibev_msgs_py.drive import applied_duty


def reference_loop(setup: Setup, trace_path, progress) -> RunStats:
    """Run ``setup`` step by step (module docstring); returns the statistics."""
    from ibev_energy.offline.trace import TraceWriter
    from ibev_plant import kernels as K
    from ibev_plant.kernels import Limit, at_full_load, limiter_side

    plant, est, ctl, ref = setup.plant, setup.estimator, setup.controller, setup.reference
    dt_s, n = setup.dt_s, setup.n_steps
    labels = list(setup.lin.state_names)
    s2o = setup.speed_to_output
    stats = RunStats(dq=drive_quality_of(setup), ee=estimation_error_of(setup))
    dqa, ee = stats.dq, stats.ee
    writer = TraceWriter(trace_path, trace_columns(setup)) if trace_path else None
    every = max(1, n // 100)
    k_c = setup.params_plant.motor.k_c
    applied = est is not None and getattr(est, "applied_input", False)
    measures_current = applied and getattr(est, "measures_current", False)
    tracking = getattr(ctl, "tracks_applied_duty", False)
    try:
        for k in range(n):
            m = plant.measure()
            if k == 0:
                stats.soc_start = float(m.soc_frac)
            u_a = applied_duty(m.v_m_v, m.v_b_v, k_c) if k > 0 else math.nan
            if applied:
                if k > 0:
                    est.predict(u_a, dt_s)
                est.update((m.y, m.i_m_a) if measures_current else m.y)
                x_hat = est.x
            elif est is not None:
                est.update(m.y)
                x_hat = est.x
            else:
                x_hat = np.asarray(plant.state_as(labels), dtype=float)
            if ee is not None:  # the estimate after the update with the sample of step k
                ee.add(x_hat, plant.x)
            v_ref = ref.speed_mps(k)
            r_k = s2o * v_ref
            u = ctl.step(x_hat, r_k, u_a) if tracking else ctl.step(x_hat, r_k)
            if est is not None and not applied:
                est.predict(u, dt_s)
            err_kmh = abs(v_ref - m.speed_mps) * 3.6
            stats.sq_err_kmh2 += err_kmh * err_kmh
            if err_kmh > stats.max_err_kmh:
                stats.max_err_kmh = err_kmh
            if ctl.saturated:
                stats.saturated_steps += 1
            sig = plant.signals()
            side = limiter_side(m.u_c, sig)
            if side == Limit.CURRENT:
                stats.current_limited_steps += 1
            elif side == Limit.POWER:
                stats.power_limited_steps += 1
            elif side == Limit.SPEED:
                stats.speed_limited_steps += 1
            elif side == Limit.REGEN:
                stats.regen_limited_steps += 1
            x_true = plant.x  # the sample's true state (the fused loop's x)
            full = at_full_load(m.u_c, sig, x_true[K.S.I_M], x_true[K.S.OMEGA_M], plant.p)
            dqa.add(k, m.speed_mps, full, reference_mps=v_ref)
            if writer is not None:
                writer.write_row([k * dt_s, v_ref, m.speed_mps, m.y, r_k, u,
                                  1.0 if ctl.saturated else 0.0, m.v_b_v, m.i_b_a,
                                  m.soc_frac, m.i_m_a, u_a, float(side),
                                  *np.asarray(x_hat, dtype=float)])
            plant.step(u, grade_frac=ref.grade_frac(k))
            if progress is not None and (k + 1) % every == 0:
                progress(k + 1, n)
        stats.steps = n
        stats.soc_end = float(plant.measure().soc_frac)
        if progress is not None:
            progress(n, n)
    finally:
        if writer is not None:
            writer.close()
    return stats
