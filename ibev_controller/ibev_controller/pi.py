"""PI baseline speed controller (the comparison of the paper's reference [20]).

Same interface, saturation and anti-windup as :class:`ibev_controller.lqi.LqiController`,
so the energy claim "LQI uses less energy than PI" can be checked on equal terms.
:func:`tune_pi` tunes it to the LQI's rise time on the linear design model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from ibev_controller import kernels
from ibev_controller.lqi import LqiDesign, zoh


@dataclass(frozen=True)
class PiGains:
    """PI gains ``v = kp * e + ki * xi`` with ``xi' = e`` (duty per output unit)."""

    kp: float
    ki: float
    rise_time_s: float  # 10-90 % rise time of the linear closed loop with these gains
    target_rise_time_s: float  # the LQI's, on the same linear model
    overshoot_pct: float
    note: str = ""

    def __post_init__(self) -> None:
        for name in ("kp", "ki"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"{name}: {v}, accepted finite")


class PiController(kernels.LawState):
    """Discrete PI law, per :meth:`step` call in this order::

        y = float(np.dot(C, x)) if x is a state vector (C given) else float(x)
        e = r - y
        v = kp * e + ki * xi
        u = min(max(v, u_min), u_max); saturated = (u != v)
        ok = (not saturated) or (v > u_max and ki * e < 0) or (v < u_min and ki * e > 0)
        if i_limits_a is not None and x is a state vector:     # drive current limiter
            if x[i_index] >= i_hi_trip and ki * e > 0: ok = False
            if x[i_index] <= i_lo_trip and ki * e < 0: ok = False
        if ok:
            xi = xi + dt_s * e          # conditional integration (anti-windup)
        return u

    (trip levels as in :class:`ibev_controller.lqi.LqiController`).

    Bumpless start from standstill is automatic: ``xi = 0`` and ``e = 0`` give ``u = 0``.

    Parameters
    ----------
    kp, ki : float
        Proportional [duty per output unit] and integral [duty per output unit per s] gains.
    dt_s : float
        Control period, > 0.
    u_min, u_max : float
        Duty limits.
    C : ndarray, shape (n,), optional
        Output row, to accept a state estimate instead of the measured output.
    i_limits_a : (float, float), optional
        Drive current limits, the same extra anti-windup condition as the LQI (needs a
        state vector and ``i_index``).
    i_index : int, optional
        Index of the motor current in the state vector.
    i_margin_frac : float
        Trip margin (2 % default).
    """

    def __init__(self, kp: float, ki: float, dt_s: float, u_min: float = -1.0,
                 u_max: float = 1.0, C: Optional[np.ndarray] = None,
                 i_limits_a: Optional[Tuple[float, float]] = None,
                 i_index: Optional[int] = None, i_margin_frac: float = 0.02):
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise ValueError(f"dt_s: {dt_s} s, accepted > 0")
        if not u_min < u_max:
            raise ValueError(f"u_min, u_max: [{u_min}, {u_max}], accepted u_min < u_max")
        if not (np.isfinite(kp) and np.isfinite(ki)):
            raise ValueError(f"kp, ki: ({kp}, {ki}), accepted finite")
        self.kp, self.ki, self.dt_s = float(kp), float(ki), float(dt_s)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.C = None if C is None else np.asarray(C, dtype=float)
        self.i_limits_a = None
        self.i_index = -1
        self.i_hi_trip, self.i_lo_trip = np.inf, -np.inf
        if i_limits_a is not None:
            i_min, i_max = (float(v) for v in i_limits_a)
            if not (i_min <= 0.0 < i_max):
                raise ValueError(f"i_limits_a: ({i_min}, {i_max}), accepted i_min <= 0 < i_max")
            if i_index is None or self.C is None or not 0 <= int(i_index) < self.C.size:
                raise ValueError(f"i_index: {i_index}, accepted an index into C (C required)")
            self.i_limits_a = (i_min, i_max)
            self.i_index = int(i_index)
            self.i_hi_trip = i_max - i_margin_frac * abs(i_max)
            # i_min = -inf: no lower condition (e.g. a friction brake takes over below it)
            self.i_lo_trip = (i_min + i_margin_frac * abs(i_min)
                              if -np.inf < i_min < 0 else -np.inf)
        #: constants of :func:`ibev_controller.kernels.pi_law` (the law itself lives there)
        self.prm = np.zeros(kernels.N_PI)
        P = kernels.Pi
        self.prm[[P.K_P, P.K_I, P.U_MIN, P.U_MAX, P.DT, P.I_HI, P.I_LO]] = (
            self.kp, self.ki, self.u_min, self.u_max, self.dt_s, self.i_hi_trip, self.i_lo_trip)
        self.Cc = None if self.C is None else np.ascontiguousarray(self.C)
        self.st = kernels.new_state()
        self.reset()

    @classmethod
    def from_gains(cls, gains: PiGains, dt_s: float, u_min: float = -1.0, u_max: float = 1.0,
                   C: Optional[np.ndarray] = None, **kwargs) -> "PiController":
        return cls(gains.kp, gains.ki, dt_s, u_min, u_max, C, **kwargs)

    def step(self, x_hat_or_y, r: float) -> float:
        """One control period; returns the duty."""
        arr = np.asarray(x_hat_or_y, dtype=float)
        if arr.ndim == 0 or arr.size == 1:   # the measured output: no current condition
            return float(kernels.pi_law(float(arr.reshape(-1)[0]), float(r), math.nan,
                                        self.prm, self.st))
        if self.C is None or self.C.size != arr.size:
            raise ValueError(f"x_hat: {arr.size} states given but C has "
                             f"{None if self.C is None else self.C.size} entries")
        return float(kernels.pi_step(np.ascontiguousarray(arr), float(r), self.Cc,
                                     self.i_index, self.prm, self.st))


def _step_metrics(y: np.ndarray, dt_s: float, y_final: Optional[float] = None) -> Tuple[float, float]:
    """(10-90 % rise time [s], overshoot [%]) of a step response ``y`` towards ``y_final``
    (default: its last sample). inf if it never reaches 90 % or is not finite."""
    yf = y[-1] if y_final is None else y_final
    if not np.all(np.isfinite(y)) or not np.isfinite(yf) or yf <= 0:
        return np.inf, np.inf
    above90 = y >= 0.9 * yf
    if not above90.any():
        return np.inf, 0.0
    i10 = np.argmax(y >= 0.1 * yf)
    i90 = np.argmax(above90)
    return (i90 - i10) * dt_s, max(0.0, (np.max(y) - yf) / yf * 100.0)


def _simulate(Phi: np.ndarray, Gam: np.ndarray, out: np.ndarray, n_steps: int) -> np.ndarray:
    """``y_k = out . z_k`` for ``z_{k+1} = Phi z_k + Gam``, ``z_0 = 0`` (vectorised by modes).

    ``z_k = V diag((1 - lam^k) / (1 - lam)) V^-1 Gam``; inf is returned for an unstable loop.
    """
    lam, V = np.linalg.eig(Phi)
    if np.max(np.abs(lam)) >= 1.0 - 1e-12:
        return np.full(n_steps, np.inf)
    w = np.linalg.solve(V, Gam.astype(complex))
    coef = (out @ V) * w / (1.0 - lam)                      # (m,)
    k = np.arange(n_steps)
    return np.real(coef.sum() - (lam[None, :] ** k[:, None]) @ coef)


def lqi_step_response(design: LqiDesign, A: np.ndarray, B: np.ndarray, horizon_s: float,
                      dt_s: Optional[float] = None) -> np.ndarray:
    """Unit reference step of the sampled LQI loop on the linear model (kept states)."""
    dt = design.dt_s if dt_s is None else dt_s
    Ar, Br, C = design.reduce(A, B)
    m = Ar.shape[0]
    Ad, Bd, _ = zoh(Ar, Br, np.zeros(m), dt)
    Kx, Ki = design.K_zd[:m], design.K_i
    Phi = np.zeros((m + 1, m + 1))
    Phi[:m, :m] = Ad - np.outer(Bd, Kx)
    Phi[:m, m] = -Bd * Ki
    Phi[m, :m] = -dt * C
    Phi[m, m] = 1.0
    Gam = np.zeros(m + 1)
    Gam[m] = dt
    return _simulate(Phi, Gam, np.concatenate([C, [0.0]]), int(round(horizon_s / dt)))


def _pi_response(Ad, Bd, C, kp, ki, dt, n_steps):
    m = Ad.shape[0]
    # u = kp (1 - C x) + ki xi ; xi+ = xi + dt (1 - C x)
    Phi = np.zeros((m + 1, m + 1))
    Phi[:m, :m] = Ad - kp * np.outer(Bd, C)
    Phi[:m, m] = ki * Bd
    Phi[m, :m] = -dt * C
    Phi[m, m] = 1.0
    Gam = np.concatenate([kp * Bd, [dt]])
    return _simulate(Phi, Gam, np.concatenate([C, [0.0]]), n_steps)


#: Frequency grid [rad/s] on which :func:`first_order_fit` looks for the -45 degree phase.
FIT_OMEGA_RADPS = np.logspace(-4, 4, 161)


def first_order_fit(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> Tuple[float, float]:
    """``(K, tau)`` of the first-order lag ``K / (tau s + 1)`` fitted to
    ``G(s) = C (sI - A)^-1 B`` at its corner: the lowest frequency ``omega_45`` where the
    phase lag reaches 45 degrees (grid :data:`FIT_OMEGA_RADPS`, then linear interpolation
    in log omega). ``tau = 1 / omega_45``, ``K = sqrt(2) |G(j omega_45)|``.

    A fit at the corner is not distorted by modes far below it (the lead-acid electrolyte
    temperature, ~1e-3 rad/s, which makes the moment fit ``-G'(0)/G(0)`` negative) or far
    above it (the motor current).
    """
    n = A.shape[0]
    B = B.astype(complex)
    g = np.array([complex(C @ np.linalg.solve(1j * w * np.eye(n) - A, B))
                  for w in FIT_OMEGA_RADPS])
    if not np.all(np.isfinite(g)) or abs(g[0]) == 0.0:
        raise ValueError("A, B, C: frequency response not finite or zero")
    g = g * np.sign(g[0].real or 1.0)               # positive DC direction
    lag = -np.unwrap(np.angle(g))
    k = np.nonzero(lag >= np.pi / 4)[0]
    if k.size == 0 or k[0] == 0:
        raise ValueError("A, B, C: no 45 degree phase lag inside the fit grid "
                         f"[{FIT_OMEGA_RADPS[0]:g}, {FIT_OMEGA_RADPS[-1]:g}] rad/s")
    k1 = int(k[0])
    lw = np.log(FIT_OMEGA_RADPS[[k1 - 1, k1]])
    f = (np.pi / 4 - lag[k1 - 1]) / (lag[k1] - lag[k1 - 1])
    w45 = float(np.exp(lw[0] + f * (lw[1] - lw[0])))
    mag = float(np.exp(np.interp(np.log(w45), lw, np.log(np.abs(g[[k1 - 1, k1]])))))
    return np.sqrt(2.0) * mag * float(np.sign(g[0].real or 1.0)), 1.0 / w45


#: Rise-time iterations of :func:`tune_pi` (each one closed-loop step response).
PI_TUNE_MAX_ITER = 12


def tune_pi(design: LqiDesign, A: np.ndarray, B: np.ndarray,
            horizon_s: Optional[float] = None) -> PiGains:
    """PI gains giving the LQI's 10-90 % rise time on the linear design model (fast).

    Method (lambda / IMC tuning): the LQI's sampled unit-step response on the kept states
    gives the target rise time ``t_r``. The duty-to-output transfer of the same model is
    replaced by the first-order model of :func:`first_order_fit` (``K``, ``tau``, fitted
    at the phase corner); the PI
    ``kp (1 + 1/(T_i s))`` with ``T_i = tau`` cancels its pole, so the loop is the
    first-order lag ``1 / (lambda s + 1)`` with ``kp = tau / (K lambda)``, rise time
    ``lambda ln 9``. Start at ``lambda = t_r / ln 9``; then, because the real model is not
    first order and the loop is sampled, ``lambda`` is rescaled by the measured/target
    rise-time ratio of the sampled PI loop on the full linear model until they agree to
    ``dt_s`` (a few step responses; :func:`tune_pi_grid` is the slower search it replaces).
    A step response is a proxy for the flat 0-60 km/h ramp.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(-1)
    dt = design.dt_s
    slow = np.min(np.abs(design.poles.real[design.poles.real < 0]))
    horizon = horizon_s if horizon_s is not None else min(60.0, max(5.0, 8.0 / slow))
    y_lqi = lqi_step_response(design, A, B, horizon)
    t_target, _ = _step_metrics(y_lqi, dt)
    if not np.isfinite(t_target):
        raise ValueError("design: LQI step response does not settle; cannot tune a PI to it")
    Ar, Br, C = design.reduce(A, B)
    m = Ar.shape[0]
    Ad, Bd, _ = zoh(Ar, Br, np.zeros(m), dt)
    lam = t_target / np.log(9.0)
    K, tau = first_order_fit(Ar, Br, C)
    n_steps = int(round(max(6.0 * t_target, 20.0 * dt) / dt))  # the 90 % crossing and more
    best = None
    for _ in range(PI_TUNE_MAX_ITER):
        kp = tau / (K * lam)
        ki = kp / tau
        y = _pi_response(Ad, Bd, C, kp, ki, dt, n_steps)
        tr, os_ = _step_metrics(y, dt, y_final=1.0)
        if not np.isfinite(tr):       # unstable or too slow for the horizon: slow down/up
            lam = lam * (2.0 if not np.all(np.isfinite(y)) else 0.5)
            continue
        if best is None or abs(tr - t_target) < abs(best[2] - t_target):
            best = (kp, ki, tr, os_)
        if abs(tr - t_target) <= dt:
            break
        lam = lam * t_target / tr
    if best is None or abs(best[2] - t_target) > max(2 * dt, 0.1 * t_target):
        raise ValueError(f"design {design.model!r}: no PI with rise time {t_target:.3f} s "
                         f"found (first-order fit K = {K:.4g}, tau = {tau:.4g} s)")
    kp, ki, tr, os_ = best
    return PiGains(kp=float(kp), ki=float(ki), rise_time_s=float(tr),
                   target_rise_time_s=float(t_target), overshoot_pct=float(os_),
                   note=(f"lambda tuning on the linear design model (first-order fit "
                         f"K = {K:.4g} per duty, tau = T_i = {tau:.4g} s), refined to the "
                         f"LQI's 10-90 % step rise time"))


def tune_pi_grid(design: LqiDesign, A: np.ndarray, B: np.ndarray,
                 horizon_s: Optional[float] = None) -> PiGains:
    """PI gains giving the LQI's 10-90 % rise time, by search (slow: ~0.1-2 s).

    The earlier method, kept for comparison with :func:`tune_pi`. Method: the LQI's sampled unit-step response on the kept states gives the target rise
    time ``t_r``. For each integral time ``T_i`` on a log grid (0.05 ... 20 s) ``kp`` is
    found by bisection so that the PI loop (same sampling, output feedback only) has rise
    time ``t_r``; of those, the stable one with least overshoot is returned
    (``ki = kp / T_i``). A step response is a proxy for the flat 0-60 km/h ramp.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(-1)
    dt = design.dt_s
    slow = np.min(np.abs(design.poles.real[design.poles.real < 0]))
    horizon = horizon_s if horizon_s is not None else min(60.0, max(5.0, 8.0 / slow))
    n_steps = int(round(horizon / dt))
    y_lqi = lqi_step_response(design, A, B, horizon)
    t_target, _ = _step_metrics(y_lqi, dt)
    if not np.isfinite(t_target):
        raise ValueError("design: LQI step response does not settle; cannot tune a PI to it")
    Ar, Br, C = design.reduce(A, B)
    m = Ar.shape[0]
    Ad, Bd, _ = zoh(Ar, Br, np.zeros(m), dt)
    # DC gain from duty to output: sets the kp scale
    g0 = float(C @ np.linalg.solve(np.eye(m) - Ad, Bd))
    sign = 1.0 if g0 >= 0 else -1.0
    best = None
    for Ti in np.logspace(np.log10(0.05), np.log10(20.0), 10):
        lo, hi = 1e-6 / abs(g0), 1e3 / abs(g0)
        found = None
        for _ in range(40):
            kp = np.sqrt(lo * hi)
            y = _pi_response(Ad, Bd, C, sign * kp, sign * kp / Ti, dt, n_steps)
            if not np.all(np.isfinite(y)):      # unstable loop: gain too high
                hi = kp
                continue
            tr, os_ = _step_metrics(y, dt, y_final=1.0)   # integral action: DC gain 1
            if np.isfinite(tr):
                found = (sign * kp, sign * kp / Ti, tr, os_)
            if tr > t_target:
                lo = kp
            else:
                hi = kp
            if abs(tr - t_target) <= dt or hi / lo < 1.0 + 1e-6:
                break
        if found is None or abs(found[2] - t_target) > max(2 * dt, 0.1 * t_target):
            continue
        if best is None or found[3] < best[3]:
            best = found
    if best is None:
        raise ValueError(f"design {design.model!r}: no PI with rise time {t_target:.3f} s found")
    kp, ki, tr, os_ = best
    return PiGains(kp=float(kp), ki=float(ki), rise_time_s=float(tr),
                   target_rise_time_s=float(t_target), overshoot_pct=float(os_),
                   note="tuned on the linear design model to the LQI's 10-90 % step rise time")
