"""The one estimator interface and shared discretisation.

Every estimator works on the *absolute* state of the project's linear model
(``ibev_msgs_py.linear_model.LinearModel``, file form docs/linear_model.md): it propagates
``x' = A x + B u + c_abs``, ``y = C x`` (``c_abs = c - A x_op - B u_op``, the model's
absolute-form offset; labels ``LinearModel.state_names``) and is driven, once per control
period, as::

    est.predict(u_prev, dt_s)   # apply the command of the previous step (skip at k = 0)
    est.update(y_k)             # correct with the measurement of step k (None: predict only)
    x_hat = est.x

Noise model (paper (34)): process noise ``w`` enters through ``B_w = B`` with PSD
``R_ww``, sampled as ``Q_d = int_0^dt e^{As} B R_ww B^T e^{A^T s} ds`` (Van Loan).
Measurement noise: ``R_d = R_vv`` is the variance of each sample (output units^2),
the same meaning as ``ibev_plant.integrate.NoiseSpec.r_vv``, so a filter built with the
plant's ``r_vv`` matches the simulated sensor. (The paper's continuous design (37)-(38)
reads ``R_vv`` as a PSD; ``StationaryKalman.L_continuous`` gives that gain.)
``B_w = B`` is what reproduces the printed IMK-1 gain (``kalman.py``).
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import Optional, Sequence, Tuple

import numpy as np
# scipy.linalg is imported where a design needs it: a cached set-up loads without it

from ibev_msgs_py.linear_model import LinearModel, rigid_directions, zoh

from ibev_estimator import kernels


def van_loan_q(A: np.ndarray, G: np.ndarray, q_psd: float, dt_s: float) -> np.ndarray:
    """``Q_d = int_0^dt e^{As} G q G^T e^{A^T s} ds`` for a scalar-PSD input ``G`` (n,)."""
    import scipy.linalg
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = q_psd * np.outer(G, G)
    M[n:, n:] = A.T
    E = scipy.linalg.expm(M * dt_s)
    F = E[n:, n:].T
    Qd = F @ E[:n, n:]
    return 0.5 * (Qd + Qd.T)


def unobservable_modes(A: np.ndarray, C: np.ndarray, stab_tol: float = 1e-9,
                       rtol: float = 1e-9) -> list:
    """Eigenvalues of A with ``Re >= -stab_tol`` that C does not see (PBH test)."""
    import scipy.linalg
    w, vr = scipy.linalg.eig(A)
    out = []
    cn = np.linalg.norm(C)
    for k, lam in enumerate(w):
        if lam.real < -stab_tol:
            continue
        v = vr[:, k]
        if abs(C @ v) <= rtol * np.linalg.norm(v) * max(cn, 1e-300):
            out.append(complex(lam))
    return out


def estimation_basis(m: LinearModel) -> Tuple[np.ndarray, list]:
    """Orthonormal basis T (n, r) of the coordinates the estimator corrects, and
    (label, reason) of what it leaves uncorrected.

    1. Rigid directions (``A v = 0``, ``C v = 0``) are split off exactly: the estimate's
       component along them is predicted open loop and affects no other state.
    2. While an undetectable marginal mode remains, the pure-integrator state(s)
       (``A[j,j] ~ 0``, unmeasured) whose removal clears it are dropped (zero gain).
    The gain is ``L = T L_r``; the producer's ``excluded`` labels are *not* dropped unless
    needed (SOC is usually detectable through the EMF).
    """
    import scipy.linalg
    n = m.n_states
    N = rigid_directions(m.A, m.C)
    dropped = []
    if N.shape[1]:
        T = scipy.linalg.null_space(N.T)
        for k in range(N.shape[1]):
            combo = {m.state_names[i]: round(float(N[i, k]), 6) for i in range(n)
                     if N[i, k] != 0.0}
            dropped.append((f"rigid[{k}]{combo}", "rigid direction (A v = 0, C v = 0): "
                            "unobservable, harmless; predicted open loop"))
    else:
        T = np.eye(n)
    a_scale = max(np.max(np.abs(m.A)), 1e-300)
    c_scale = max(np.max(np.abs(m.C)), 1e-300)
    while True:
        At, Ct = T.T @ m.A @ T, m.C @ T
        bad = unobservable_modes(At, Ct)
        if not bad:
            return T, dropped
        # physical pure integrators still present as (near) unit columns of T
        cands = []
        for j in range(n):
            if abs(m.A[j, j]) <= 1e-9 * a_scale and abs(m.C[j]) <= 1e-12 * c_scale:
                e = np.zeros(n)
                e[j] = 1.0
                if np.linalg.norm(T.T @ e) > 1 - 1e-9:
                    cands.append(j)
        best, best_left = None, len(bad)
        for j in cands:
            e = np.zeros(n)
            e[j] = 1.0
            Tj = scipy.linalg.orth(T - np.outer(e, e @ T))
            left = len(unobservable_modes(Tj.T @ m.A @ Tj, m.C @ Tj))
            if left < best_left:
                best, best_left, T_best = j, left, Tj
        if best is None:
            raise ValueError(f"model: undetectable modes {bad} remain; no stable estimator")
        T = T_best
        dropped.append((m.state_names[best], "undetectable pure integrator (A[j,j] = 0): "
                                             "predicted open loop, zero gain"))


class Estimator(ABC):
    """Common interface; see the module docstring for the call order.

    Attributes
    ----------
    x : ndarray, shape (n,)
        Current estimate (absolute design-model state).
    variances : ndarray, shape (n,)
        Diagonal of the current error covariance (model-based for observers).
    gain : ndarray, shape (n,)
        Correction gain L of :meth:`update`.
    state_names : tuple of str
    """

    kind: str = "base"

    def __init__(self, model: LinearModel, dt_s: float, x0: Optional[Sequence[float]]):
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise ValueError(f"dt_s: {dt_s} s, accepted > 0")
        self.model = model
        self.dt_s = float(dt_s)
        self.state_names = model.state_names
        x0 = np.zeros(model.n_states) if x0 is None else np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (model.n_states,):
            raise ValueError(f"x0: shape {x0.shape}, expected ({model.n_states},)")
        self.x0 = x0.copy()
        self._x = x0.copy()            # the kernels update it in place
        self._work = np.empty_like(self._x)
        self._disc_cache = {}
        self.Ad, self.Bd, self.cd = self.discrete(self.dt_s)

    def discrete(self, dt_s: float):
        """``(Ad, Bd, cd)`` at ``dt_s`` (cached); the gain is not redesigned for other dt."""
        key = float(dt_s)
        if key not in self._disc_cache:
            if not (key > 0 and np.isfinite(key)):
                raise ValueError(f"dt_s: {dt_s} s, accepted > 0")
            m = self.model
            # absolute states; contiguous copies, as the kernels read them
            self._disc_cache[key] = tuple(np.ascontiguousarray(a)
                                          for a in zoh(m.A, m.B, m.c_abs, key))
        return self._disc_cache[key]

    @property
    def x(self) -> np.ndarray:
        """Current estimate (a copy: the estimator keeps updating its own array)."""
        return self._x.copy()

    @x.setter
    def x(self, value) -> None:
        value = np.asarray(value, dtype=float).reshape(-1)
        if value.shape != self._x.shape:
            raise ValueError(f"x: shape {value.shape}, expected {self._x.shape}")
        self._x[:] = value

    def reset(self, x0: Optional[Sequence[float]] = None) -> None:
        self.x = self.x0 if x0 is None else x0

    def started_at(self, x0: Sequence[float]) -> "Estimator":
        """A copy of this estimator that starts from ``x0``: the estimator that building it
        with ``x0`` gives, without repeating the design.

        A realtime node learns ``x0`` from the plant's first sample; the design (a Riccati
        solve, 10-200 ms) is done before the run instead. Call it on an estimator that has
        been stepped or not: the copy is reset (the initial covariance of a time-varying
        filter included).
        """
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != self.x0.shape:
            raise ValueError(f"x0: shape {x0.shape}, expected {self.x0.shape}")
        est = copy.deepcopy(self)
        est.x0 = x0.copy()
        est.reset()
        return est

    @abstractmethod
    def predict(self, u: float, dt_s: Optional[float] = None) -> None:
        """Propagate over one period with the command ``u`` held."""

    @abstractmethod
    def update(self, y: Optional[float]) -> None:
        """Correct with measurement ``y`` (output units); ``None`` = no correction."""

    @property
    @abstractmethod
    def variances(self) -> np.ndarray:
        ...

    @property
    @abstractmethod
    def gain(self) -> np.ndarray:
        ...


class OutputInjectionEstimator(Estimator):
    """Full-order estimators with a constant gain: ``x = Ad x + Bd u + cd`` then
    ``x = x + L (y - C x)``. Subclasses set ``L`` (n,), ``C`` (n,), ``P_prior`` and
    ``P_post`` (n, n) in their design; shared by the stationary Kalman filter and the
    5th-order Luenberger observer, which differ only in how they choose L."""

    L: np.ndarray
    C: np.ndarray
    P_prior: np.ndarray
    P_post: np.ndarray
    _post: bool = False

    def reset(self, x0: Optional[Sequence[float]] = None) -> None:
        super().reset(x0)
        self._post = False  # as built: the variances are the prior's until an update

    def predict(self, u: float, dt_s: Optional[float] = None) -> None:
        Ad, Bd, cd = self.discrete(self.dt_s if dt_s is None else dt_s)
        kernels.linear_predict(self._x, Ad, Bd, cd, float(u), self._work)
        self._post = False

    def update(self, y: Optional[float]) -> None:
        if y is None:
            return
        kernels.linear_update(self._x, self.L, self.C, float(y))
        self._post = True

    @property
    def variances(self) -> np.ndarray:
        return np.diag(self.P_post if self._post else self.P_prior).copy()

    @property
    def gain(self) -> np.ndarray:
        return self.L


class PassThrough(Estimator):
    """``kind="none"``: the estimate is the true state handed to :meth:`update`.

    ``update(x_true)`` with an (n,) array sets ``x``; a scalar or ``None`` only
    predicts (so the interface stays the same). Used for the "LQI without observer" cases.
    """

    kind = "none"

    def predict(self, u: float, dt_s: Optional[float] = None) -> None:
        Ad, Bd, cd = self.discrete(self.dt_s if dt_s is None else dt_s)
        kernels.linear_predict(self._x, Ad, Bd, cd, float(u), self._work)

    def update(self, y) -> None:
        if y is None:
            return
        arr = np.asarray(y, dtype=float).reshape(-1)
        if arr.size == self.model.n_states:
            self.x = arr.copy()

    @property
    def variances(self) -> np.ndarray:
        return np.zeros(self.model.n_states)

    @property
    def gain(self) -> np.ndarray:
        return np.zeros(self.model.n_states)
