"""Kalman filters (paper (34)-(38)): stationary (ARE) and time-varying (filterpy).

Continuous design (the paper's): ``L_kf = P_e C^T / R_vv`` with ``P_e`` from (38),
``B_w = B`` (:func:`continuous_kalman`, python-control ``lqe``). With the printed IMK-1
matrices and ``R_ww/R_vv = 0.382`` this reproduces the printed ``L_kf``;
``R_ww = R_vv = 0.2`` (the paper's stated values) give a different gain (see tests).

The filters that run are discrete at the control period: ``Q_d`` by Van Loan from the
PSD ``R_ww`` and ``R_d = R_vv`` the per-sample measurement variance (as the plant's
``NoiseSpec.r_vv``). Scale: on the SI linearized models ``B`` is ~2e4 A/s per unit
duty, so the paper's ``R_ww = 0.2`` (duty^2 s, meant for its rescaled states) read raw is
a very large process noise and the filter follows the measurement closely. The classes
take ``r_ww`` in model units as given; ``ibev_estimator.make_estimator`` reads the
paper's value in normalised coordinates by default (its ``noise_rule``, package docstring). With ``R_d = R_vv / dt_s`` instead the discrete filter would approach
the continuous one for small ``dt_s``; that reading is kept for :attr:`L_continuous`.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np
# scipy.linalg is imported where a design needs it: a cached set-up loads without it

from ibev_msgs_py.linear_model import LinearModel

from ibev_estimator import kernels
from ibev_estimator.base import (Estimator, OutputInjectionEstimator, estimation_basis,
                                 van_loan_q)


def continuous_kalman(A: np.ndarray, B_w: np.ndarray, C: np.ndarray, r_ww: float,
                      r_vv: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stationary continuous Kalman gain of (37)-(38) (the ARE (38) solved by scipy, the
    same as python-control's ``lqe``).

    Parameters
    ----------
    A : (n, n); B_w : (n,); C : (n,)
    r_ww, r_vv : float
        Process- and measurement-noise PSDs (> 0).

    Returns
    -------
    L : (n,) gain, P : (n, n) error covariance, poles : (n,) eig(A - L C)
    """
    import scipy.linalg
    _check_noise(r_ww, r_vv)
    n = A.shape[0]
    G = B_w.reshape(n, 1)
    Cm = C.reshape(1, n)
    Qn = r_ww * (G @ G.T)
    P = scipy.linalg.solve_continuous_are(A.T, Cm.T, 0.5 * (Qn + Qn.T), np.array([[r_vv]]))
    L = (P @ Cm.T / r_vv).reshape(-1)
    return L, P, np.linalg.eigvals(A - np.outer(L, C))


def _check_noise(r_ww: float, r_vv: float) -> None:
    for name, v in (("r_ww", r_ww), ("r_vv", r_vv)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: {v}, accepted > 0")


def discrete_noise(model: LinearModel, Ad: np.ndarray, dt_s: float, r_ww: float,
                   r_vv: float) -> Tuple[np.ndarray, float]:
    """``(Q_d, R_d)`` of the sampled noise model (see module docstring)."""
    _check_noise(r_ww, r_vv)
    return van_loan_q(model.A, model.B, r_ww, dt_s), float(r_vv)


class StationaryKalman(OutputInjectionEstimator):
    """Discrete stationary Kalman filter (constant gain from the DARE), the paper's estimator.

    Per-step equations (:func:`ibev_estimator.kernels.linear_predict` and
    :func:`~ibev_estimator.kernels.linear_update`, which the fused loop calls too)::

        predict(u):  x = Ad @ x + Bd * u + cd
        update(y):   x = x + L * (y - float(np.dot(C, x)))      # None: no change

    The engines and the estimator node predict it with the duty the drive *applied*
    (``applied_input``: ``V_m / (K_c V_b)`` of the drive's sample of step k, before the update
    with ``y_k``), not the command: the drive's current limiter applies less than commanded,
    and a prediction with the command runs the current estimate far above the limit. It
    measures ``y`` alone (``measures_current`` False; :class:`MeasuredCurrentKalman` adds the
    current).

    ``L = P^- C^T / (C P^- C^T + R_d)`` with ``P^-`` from the DARE on ``(Ad, C, Q_d, R_d)``
    in the coordinates of :func:`ibev_estimator.base.estimation_basis` (``L = T L_r``).

    Attributes (plain arrays)
    -------------------------
    Ad (n, n), Bd (n,), cd (n,), C (n,), L (n,), P_prior, P_post (n, n);
    L_continuous (n,), poles_continuous: the paper's continuous design (37)-(38).
    """

    kind = "kalman"
    #: the update takes ``y`` alone (no motor-current measurement)
    measures_current = False

    def __init__(self, model: LinearModel, dt_s: float, r_ww: float = 0.2,
                 r_vv: float = 0.2, x0: Optional[Sequence[float]] = None,
                 applied_input: bool = True):
        import scipy.linalg
        super().__init__(model, dt_s, x0)
        #: the engines feed :meth:`predict` the applied duty of the drive's sample of step k,
        #: before :meth:`update` with ``y_k``; False: the command of step k-1 after the update
        #: of step k-1 (the predict-with-the-command reading, kept for comparison)
        self.applied_input = bool(applied_input)
        self.r_ww, self.r_vv = float(r_ww), float(r_vv)
        T, self.dropped = estimation_basis(model)
        self.basis = T
        n = model.n_states
        self.C = model.C.copy()
        self.Qd, self.Rd = discrete_noise(model, self.Ad, self.dt_s, r_ww, r_vv)
        Ad_k, C_k, Q_k = T.T @ self.Ad @ T, self.C @ T, T.T @ self.Qd @ T
        P_k = scipy.linalg.solve_discrete_are(Ad_k.T, C_k.reshape(-1, 1), Q_k,
                                              np.array([[self.Rd]]))
        L_k = P_k @ C_k / (C_k @ P_k @ C_k + self.Rd)
        self.L = T @ L_k
        self.P_prior = T @ P_k @ T.T
        self.P_post = (np.eye(n) - np.outer(self.L, self.C)) @ self.P_prior
        # the paper's continuous stationary design, on the same coordinates
        Lc_k, _, poles = continuous_kalman(T.T @ model.A @ T, T.T @ model.B, C_k, r_ww, r_vv)
        self.L_continuous = T @ Lc_k
        self.poles_continuous = poles
        self.poles_discrete = np.linalg.eigvals(Ad_k - np.outer(Ad_k @ L_k, C_k))
        self._post = False


#: Variance of the motor-current measurement, A^2 (assumed: a drive's current sensor with
#: about 1 % of the 700 A range as noise, 7 A standard deviation).
R_II_DEFAULT = 49.0


class MeasuredCurrentKalman(OutputInjectionEstimator):
    """Stationary Kalman filter on two measurements: the paper's output ``y`` and the motor
    current the drive measures, predicting with the duty the drive *applied*.

    A linear model taken at 60 km/h does not know the drive's current limiter, the friction
    brake or the missing regeneration at standstill; with the current measured, the current
    estimate cannot drift from the truth there, and the applied duty
    (``V_m / (K_c V_b)`` of the drive's sample) is the input that actually drove the motor.
    Per step k (``ibev_estimator.kernels``)::

        predict(u_applied):  x = Ad @ x + Bd * u_applied + cd     # the duty over [t_{k-1}, t_k]
        update([y, i_m]):    x = x + L @ ([y, i_m] - C2 @ x)

    Parameters
    ----------
    model : LinearModel
    dt_s : float
    r_ww, r_vv : float
        As :class:`StationaryKalman` (process-noise PSD, output variance per sample).
    x0 : array-like, optional
    r_ii : float
        Variance of the current measurement per sample, A^2 (:data:`R_II_DEFAULT`).
    i_state : str
        Label of the motor-current state.
    """

    kind = "kalman_im"
    #: the engines feed :meth:`predict` the applied duty of the drive's sample, before
    #: :meth:`update` of the same sample
    applied_input = True
    #: the update takes ``(y, i_m)``: the drive's measured motor current besides ``y``
    measures_current = True

    def __init__(self, model: LinearModel, dt_s: float, r_ww: float = 0.2,
                 r_vv: float = 0.2, x0: Optional[Sequence[float]] = None,
                 r_ii: float = R_II_DEFAULT, i_state: str = "i_m_a"):
        import scipy.linalg
        super().__init__(model, dt_s, x0)
        if not (r_ii > 0 and np.isfinite(r_ii)):
            raise ValueError(f"r_ii: {r_ii} A^2, accepted a finite variance > 0")
        if i_state not in model.state_names:
            raise ValueError(f"i_state: {i_state!r} is not a state of the model; accepted: "
                             f"{', '.join(model.state_names)}")
        self.r_ww, self.r_vv, self.r_ii = float(r_ww), float(r_vv), float(r_ii)
        T, self.dropped = estimation_basis(model)
        n = model.n_states
        self.i_index = list(model.state_names).index(i_state)
        self.C = model.C.copy()
        C2 = np.vstack([model.C, np.eye(n)[self.i_index]])
        self.C2 = np.ascontiguousarray(C2)
        self.Qd, self.Rd = discrete_noise(model, self.Ad, self.dt_s, r_ww, r_vv)
        R = np.diag([self.Rd, self.r_ii])
        Ad_k, C_k, Q_k = T.T @ self.Ad @ T, C2 @ T, T.T @ self.Qd @ T
        P_k = scipy.linalg.solve_discrete_are(Ad_k.T, C_k.T, Q_k, R)
        L_k = P_k @ C_k.T @ np.linalg.inv(C_k @ P_k @ C_k.T + R)
        self.L2 = np.ascontiguousarray(T @ L_k)
        self.P_prior = T @ P_k @ T.T
        self.P_post = (np.eye(n) - self.L2 @ C2) @ self.P_prior
        self.poles_discrete = np.linalg.eigvals(Ad_k - Ad_k @ L_k @ C_k)
        self._y2 = np.zeros(2)
        self._innov = np.zeros(2)
        self._post = False

    # predict (with the applied duty the engines hand it) and variances: the base class's

    def update(self, y) -> None:
        """Correct with ``(y, i_m)``; a scalar ``y`` alone, or None, does not correct."""
        if y is None:
            return
        arr = np.asarray(y, dtype=float).reshape(-1)
        if arr.size != 2:
            raise ValueError(f"y: {arr.size} value(s), accepted 2 (output, motor current A)")
        self._y2[:] = arr
        kernels.linear_update_multi(self._x, self.L2, self.C2, self._y2, self._innov)
        self._post = True

    @property
    def gain(self) -> np.ndarray:
        """Gain of the output ``y`` (the first column of L)."""
        return self.L2[:, 0].copy()


class TimeVaryingKalman(Estimator):
    """Discrete time-varying Kalman filter (filterpy ``KalmanFilter``).

    Same ``Q_d``, ``R_d`` as :class:`StationaryKalman`; the affine offset enters as a second
    input (``B = [Bd, cd]``, ``u = [u, 1]``). ``P`` starts at ``p0_diag`` (default
    ``(0.1 * max(|x_op|, 1))^2`` per state, i.e. 10 % of the operating value: assumed)
    and converges to the stationary filter's ``P`` (for a detectable model; an undetectable
    state's variance would grow without bound: use ``kind="kalman"`` then).
    """

    kind = "kalman_tv"

    def __init__(self, model: LinearModel, dt_s: float, r_ww: float = 0.2,
                 r_vv: float = 0.2, x0: Optional[Sequence[float]] = None,
                 p0_diag: Optional[Sequence[float]] = None):
        from filterpy.kalman import KalmanFilter

        super().__init__(model, dt_s, x0)
        n = model.n_states
        self.r_ww, self.r_vv = float(r_ww), float(r_vv)
        self.Qd, self.Rd = discrete_noise(model, self.Ad, self.dt_s, r_ww, r_vv)
        self.C = model.C.copy()
        kf = KalmanFilter(dim_x=n, dim_z=1, dim_u=2)
        kf.x = self.x.reshape(n, 1).copy()
        kf.F = self.Ad.copy()
        kf.B = np.column_stack([self.Bd, self.cd])
        kf.H = self.C.reshape(1, n).copy()
        kf.Q = self.Qd.copy()
        kf.R = np.array([[self.Rd]])
        if p0_diag is None:
            p0 = (0.1 * np.maximum(np.abs(model.x_op), 1.0)) ** 2
        else:
            p0 = np.asarray(p0_diag, dtype=float).reshape(-1)
            if p0.shape != (n,) or np.any(p0 < 0):
                raise ValueError(f"p0_diag: {p0.tolist()}, accepted {n} entries >= 0")
        kf.P = np.diag(p0)
        self.kf = kf
        self._p_start = kf.P.copy()

    def reset(self, x0: Optional[Sequence[float]] = None) -> None:
        """Back to ``x0`` (default: the construction's) and the initial covariance."""
        super().reset(x0)
        self.kf.x = self.x.reshape(-1, 1).copy()
        self.kf.P = self._p_start.copy()

    def predict(self, u: float, dt_s: Optional[float] = None) -> None:
        dt = self.dt_s if dt_s is None else dt_s
        if dt != self.dt_s:
            Ad, Bd, cd = self.discrete(dt)
            self.kf.F = Ad
            self.kf.B = np.column_stack([Bd, cd])
            self.kf.Q = van_loan_q(self.model.A, self.model.B, self.r_ww, dt)
        self.kf.predict(u=np.array([[float(u)], [1.0]]))
        self.x = self.kf.x.reshape(-1).copy()

    def update(self, y: Optional[float]) -> None:
        if y is None:
            return
        self.kf.update(np.array([[float(y)]]))
        self.x = self.kf.x.reshape(-1).copy()

    @property
    def variances(self) -> np.ndarray:
        return np.diag(self.kf.P).copy()

    @property
    def gain(self) -> np.ndarray:
        return np.asarray(self.kf.K).reshape(-1).copy()
