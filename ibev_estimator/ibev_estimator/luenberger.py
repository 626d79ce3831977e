"""Luenberger observers by pole placement: full order (5th for IMK-1) and reduced order (4th).

The observers of the paper's reference [23] are not printed (poles unknown). Default poles
(assumed): the poles of the discrete stationary Kalman filter that runs with the same
``R_ww, R_vv`` (as ``s = log(z)/dt_s``), multiplied by ``speedup`` (default 2: a
deterministic design typically places the observer faster than the filter would). The
reduced observer drops the fastest real pole of that set (it estimates one state less).
Poles map back to ``z = exp(s dt_s)``. Negative real Kalman poles (flexible shafts: modes
faster than the sample rate) map to real ``s = log|z| / dt_s`` and repeated poles are
moved apart (single-output placement allows multiplicity 1): :func:`default_poles`.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
# scipy.linalg is imported where a design needs it: a cached set-up loads without it

from ibev_msgs_py.linear_model import LinearModel

from ibev_estimator import kernels
from ibev_estimator.base import Estimator, OutputInjectionEstimator, estimation_basis
from ibev_estimator.kalman import discrete_noise


def unobservable_subspace(A: np.ndarray, c_row: np.ndarray, rtol: float = 1e-8):
    """Orthonormal basis (n, k) of the span of eigenvectors of A that ``c_row`` misses,
    and their eigenvalues (PBH test over *all* modes; e.g. two identical RC branches)."""
    import scipy.linalg
    w, vr = scipy.linalg.eig(A)
    cn = max(np.linalg.norm(c_row), 1e-300)
    lams, vecs = [], []
    for k, lam in enumerate(w):
        v = vr[:, k]
        if abs(c_row @ v) <= rtol * np.linalg.norm(v) * cn:
            lams.append(complex(lam))
            vecs.extend([v.real, v.imag] if abs(lam.imag) > 0 else [v.real])
    if not vecs:
        return np.zeros((A.shape[0], 0)), []
    Vu = scipy.linalg.orth(np.column_stack(vecs))
    return Vu, lams


def place_observer(A: np.ndarray, c_row: np.ndarray, poles: np.ndarray):
    """Gain l (n,) with eig(A - l c_row) = poles on the observable part.

    The unobservable modes (which no gain can move) are split off first:
    ``x = [Vo Vu] xi`` with ``c_row Vu = 0`` and ``A Vu`` inside ``span Vu``; poles are
    placed on ``(Vo^T A Vo, c_row Vo)`` and ``l = Vo l_o``. ``poles`` must have
    ``n - dim(Vu)`` entries. Returns ``(l, unobservable eigenvalues)``.
    """
    import scipy.linalg
    n = A.shape[0]
    Vu, lams = unobservable_subspace(A, c_row)
    Vo = scipy.linalg.null_space(Vu.T) if Vu.shape[1] else np.eye(n)
    poles = np.asarray(poles, dtype=complex)
    if poles.size != Vo.shape[1]:
        raise ValueError(f"poles: {poles.size} given, accepted {Vo.shape[1]} "
                         f"(observable part; unobservable modes {lams} stay)")
    Ao = Vo.T @ A @ Vo
    co = c_row @ Vo
    from scipy.signal import place_poles  # about 1.5 s to import: only observers pay it
    res = place_poles(Ao.T, co.reshape(-1, 1), poles)
    return Vo @ np.asarray(res.gain_matrix).reshape(-1), lams


#: Relative separation enforced between default observer poles: single-output pole
#: placement cannot give a pole a multiplicity above 1 (rank C = 1), and the Kalman filter of
#: two identical RC branches or two pure integrators has repeated poles.
POLE_SEPARATION_FRAC = 1e-3


def continuous_poles(z: np.ndarray, dt_s: float) -> np.ndarray:
    """``s = log(z) / dt_s`` of discrete poles, as a conjugate-symmetric set.

    A negative real ``z`` (the discrete Kalman filter of a mode much faster than the sample
    rate, e.g. the propeller-shaft mode of the flexible models) has no real logarithm:
    ``log(z)`` would be ``log|z| + i pi/dt_s`` with no conjugate partner, which pole
    placement rejects. Such poles are mapped to the real ``log|z| / dt_s`` (same decay per
    sample); ``z = 0`` to ``-700 / dt_s`` (decay 1e-304 per sample). Complex ``z`` come in
    pairs; each pair is rebuilt from its upper member so the set is exactly symmetric.
    """
    z = np.asarray(z, dtype=complex).reshape(-1)
    out = []
    tol = 1e-9
    for zk in z:
        mag = abs(zk)
        if mag == 0.0:
            out.append(complex(-700.0 / dt_s))
        elif abs(zk.imag) <= tol * max(mag, 1e-300):
            out.append(complex(np.log(mag) / dt_s))
        elif zk.imag > 0:
            s = np.log(zk) / dt_s
            out.extend([s, np.conj(s)])
    n_upper = sum(1 for zk in z if abs(zk.imag) > tol * max(abs(zk), 1e-300))
    if len(out) != z.size:
        raise ValueError(f"poles: {z.tolist()} are not conjugate-symmetric "
                         f"({n_upper} complex entries)")
    return np.asarray(out, dtype=complex)


def separate_poles(s: np.ndarray, frac: float = POLE_SEPARATION_FRAC) -> np.ndarray:
    """Move repeated poles apart (relative ``frac`` of their magnitude, or ``frac`` rad/s
    at 0), keeping conjugate symmetry: real repeats slide left, complex pairs move
    together. Distinct poles are untouched."""
    s = np.asarray(s, dtype=complex).copy()
    for i in range(s.size):
        for _ in range(s.size):
            clash = [j for j in range(i) if abs(s[j] - s[i]) <= frac * max(abs(s[i]), 1.0) * 0.5]
            if not clash:
                break
            step = frac * max(abs(s[i]), 1.0)
            if abs(s[i].imag) > 0:
                # move the pair (this one and its conjugate partner after it) together
                new = s[i] - step
                for j in range(i + 1, s.size):
                    if abs(s[j] - np.conj(s[i])) == 0.0:
                        s[j] = np.conj(new)
                        break
                s[i] = new
            else:
                s[i] = s[i] - step
    return s


def default_poles(model: LinearModel, T: np.ndarray, r_ww: float, r_vv: float,
                  speedup: float, dt_s: float) -> np.ndarray:
    """Observer poles (assumed): the poles of the discrete stationary Kalman filter that
    runs at ``dt_s`` with the same noise (``s = log(z) / dt_s``, :func:`continuous_poles`),
    without the unobservable modes (which no gain moves), times ``speedup``, repeated
    poles separated (:func:`separate_poles`)."""
    from ibev_estimator.kalman import StationaryKalman

    kf = StationaryKalman(model, dt_s, r_ww=r_ww, r_vv=r_vv)
    z = list(np.asarray(kf.poles_discrete, dtype=complex))
    Ad_k = T.T @ kf.Ad @ T
    _, lams = unobservable_subspace(Ad_k, (model.C @ T) @ Ad_k)
    for lam in lams:
        i = int(np.argmin([abs(p - lam) for p in z]))
        z.pop(i)
    z = np.asarray(z, dtype=complex)
    # exact conjugate symmetry (eigvals returns pairs equal only to round-off)
    z = np.where(np.abs(z.imag) <= 1e-12 * np.maximum(np.abs(z), 1e-300), z.real + 0j, z)
    return separate_poles(continuous_poles(z, dt_s) * float(speedup))


def _drop_fastest_real(poles: np.ndarray) -> np.ndarray:
    """Remove one pole for the reduced observer: the fastest real one (else the fastest
    complex pair becomes one real pole of its magnitude)."""
    real = [i for i, p in enumerate(poles) if abs(p.imag) < 1e-12]
    if real:
        i = max(real, key=lambda k: abs(poles[k]))
        return np.delete(poles, i)
    i = int(np.argmax(np.abs(poles)))
    j = int(np.argmin(np.abs(poles - np.conj(poles[i])) + (np.arange(poles.size) == i) * 1e300))
    return np.concatenate([np.delete(poles, [i, j]), [-abs(poles[i])]])


class FullOrderLuenberger(OutputInjectionEstimator):
    """Full-order observer in predictor-corrector form (order n; 5 for IMK-1).

    Per-step equations (same as :class:`ibev_estimator.kalman.StationaryKalman`)::

        predict(u):  x = Ad @ x + Bd * u + cd
        update(y):   x = x + L * (y - float(np.dot(C, x)))

    so the prior error obeys ``e+ = Ad (I - L C) e``; ``L`` places ``eig(Ad - L C Ad)``
    at ``exp(poles * dt_s)`` in the coordinates of :func:`estimation_basis` (``L = T L_r``).
    ``variances`` is the observer's model-based steady error covariance under the same
    sampled noise as the Kalman filter (discrete Lyapunov equation).
    """

    kind = "luenberger5"

    def __init__(self, model: LinearModel, dt_s: float, r_ww: float = 0.2,
                 r_vv: float = 0.2, x0: Optional[Sequence[float]] = None,
                 poles: Optional[Sequence[complex]] = None, speedup: float = 2.0):
        import scipy.linalg
        super().__init__(model, dt_s, x0)
        if not (speedup > 0 and np.isfinite(speedup)):
            raise ValueError(f"speedup: {speedup}, accepted > 0")
        T, self.dropped = estimation_basis(model)
        self.basis = T
        n = model.n_states
        if poles is None:
            poles = default_poles(model, T, r_ww, r_vv, speedup, self.dt_s)
        poles = np.asarray(poles, dtype=complex)
        if np.any(poles.real >= 0):
            raise ValueError(f"poles: {poles.tolist()}, accepted Re < 0")
        self.poles_continuous = poles
        self.C = model.C.copy()
        Ad_k, C_k = T.T @ self.Ad @ T, self.C @ T
        z = np.exp(poles * self.dt_s)
        L_k, self.unobservable = place_observer(Ad_k, C_k @ Ad_k, z)
        self.L = T @ L_k
        self.poles_discrete = np.linalg.eigvals(Ad_k - np.outer(L_k, C_k @ Ad_k))
        # model-based steady error covariance under the sampled noise (corrected coords)
        Qd, Rd = discrete_noise(model, self.Ad, self.dt_s, r_ww, r_vv)
        Phi_k = Ad_k - np.outer(Ad_k @ L_k, C_k)
        AL = Ad_k @ L_k
        Pk = scipy.linalg.solve_discrete_lyapunov(Phi_k, T.T @ Qd @ T + Rd * np.outer(AL, AL))
        IminusLC = np.eye(n) - np.outer(self.L, self.C)
        self.P_prior = T @ Pk @ T.T
        self.P_post = IminusLC @ self.P_prior @ IminusLC.T + Rd * np.outer(self.L, self.L)
        self._post = False


class ReducedOrderLuenberger(Estimator):
    """Reduced-order observer (order n - 1; 4 for IMK-1): the output is taken as measured.

    Coordinates ``z = T x`` with ``T = [C; M]`` (``M``: orthonormal basis of the complement
    of ``C``), ``z1 = y`` measured, ``z2 = M x`` estimated. With the ZOH model in z
    (blocks ``A11 (1,1), A12 (1,m), A21 (m,1), A22 (m,m)``, ``B1, B2``, ``c1, c2``) and the
    gain ``Lr`` (m,) placing ``eig(A22 - Lr A12)``, per step::

        predict(u):  w  = F @ z2 + G * y_last + H * u + h      # F = A22 - Lr A12,
                     y_pred = A11 y_last + A12 @ z2 + B1 u + c1 # G = A21 - Lr A11, ...
        update(y):   z2 = w + Lr * y ; y_last = y               # None: y := y_pred
                     (without a preceding predict, e.g. k = 0: y_last = y, z2 kept)
        x = Tinv @ [y_last, z2]

    The estimate's output component is the raw measurement (no filtering of y).
    Unobservable directions of ``(A22, A12)`` keep their open-loop error dynamics
    (:func:`place_observer`), which is harmless for rigid directions only.
    """

    kind = "luenberger4"

    def __init__(self, model: LinearModel, dt_s: float, r_ww: float = 0.2,
                 r_vv: float = 0.2, x0: Optional[Sequence[float]] = None,
                 poles: Optional[Sequence[complex]] = None, speedup: float = 2.0):
        import scipy.linalg
        super().__init__(model, dt_s, x0)
        if not (speedup > 0 and np.isfinite(speedup)):
            raise ValueError(f"speedup: {speedup}, accepted > 0")
        n = model.n_states
        if n < 2:
            raise ValueError(f"model: {n} state(s), a reduced observer needs >= 2")
        T, self.dropped = estimation_basis(model)
        if poles is None:
            poles = _drop_fastest_real(default_poles(model, T, r_ww, r_vv, speedup, self.dt_s))
        poles = np.asarray(poles, dtype=complex)
        if np.any(poles.real >= 0):
            raise ValueError(f"poles: {poles.tolist()}, accepted Re < 0")
        self.poles_continuous = poles
        C = model.C.copy()
        self.C = C
        M = scipy.linalg.null_space(C.reshape(1, n)).T            # (n-1, n)
        T = np.vstack([C.reshape(1, n), M])
        self.T = T
        self.Tinv = np.linalg.inv(T)
        self._build(self.dt_s)
        z = np.exp(poles * self.dt_s)
        self.Lr, self.unobservable = place_observer(self.A22, self.A12.reshape(-1), z)
        self._set_loop()
        self.poles_discrete = np.linalg.eigvals(self.F)
        self.rs = np.zeros(kernels.N_REDUCED)  # y_last, predicted, y_pred
        self._init_observer()
        self._w = self.z2.copy()
        self.gain_full = self.Tinv @ np.concatenate([[1.0], self.Lr])

    def _build(self, dt_s: float) -> None:
        Ad, Bd, cd = self.discrete(dt_s)
        Az = self.T @ Ad @ self.Tinv
        Bz = self.T @ Bd
        cz = self.T @ cd
        self.A11, self.A12 = float(Az[0, 0]), Az[0, 1:].copy()
        self.A21, self.A22 = Az[1:, 0].copy(), Az[1:, 1:].copy()
        self.B1, self.B2 = float(Bz[0]), Bz[1:].copy()
        self.c1, self.c2 = float(cz[0]), cz[1:].copy()

    def _set_loop(self) -> None:
        Lr = self.Lr
        self.F = self.A22 - np.outer(Lr, self.A12)
        self.G = self.A21 - Lr * self.A11
        self.H = self.B2 - Lr * self.B1
        self.h = self.c2 - Lr * self.c1

    def _init_observer(self) -> None:
        zx = self.T @ self._x
        self.z2 = np.ascontiguousarray(zx[1:])
        self.rs[:] = 0.0
        self.rs[kernels.Reduced.Y_LAST] = zx[0]
        self.rs[kernels.Reduced.Y_PRED] = zx[0]

    @property
    def y_last(self) -> float:
        """The output the estimate holds (last measurement, or prediction without one)."""
        return float(self.rs[kernels.Reduced.Y_LAST])

    @property
    def predicted(self) -> bool:
        """True between :meth:`predict` and :meth:`update`."""
        return bool(self.rs[kernels.Reduced.PREDICTED])

    @property
    def w(self) -> np.ndarray:
        """Predicted observer state before the measurement correction (``F z2 + ...``)."""
        return self._w

    def reset(self, x0: Optional[Sequence[float]] = None) -> None:
        super().reset(x0)
        self._init_observer()

    def predict(self, u: float, dt_s: Optional[float] = None) -> None:
        if dt_s is not None and dt_s != self.dt_s:
            self._build(dt_s)
            self._set_loop()
        kernels.reduced_predict(float(u), self.F, self.G, self.H, self.h, self.A11, self.A12,
                                self.B1, self.c1, self.z2, self._w, self.rs)
        if dt_s is not None and dt_s != self.dt_s:
            self._build(self.dt_s)
            self._set_loop()
        # until update() arrives, the estimate is the open-loop prediction
        y_pred = float(self.rs[kernels.Reduced.Y_PRED])
        kernels.reduced_estimate(self.Tinv, y_pred, self._w + self.Lr * y_pred, self._x)

    def update(self, y: Optional[float]) -> None:
        have = y is not None
        kernels.reduced_update(float(y) if have else 0.0, have, self.Lr, self.z2, self._w,
                               self.rs)
        kernels.reduced_estimate(self.Tinv, float(self.rs[kernels.Reduced.Y_LAST]), self.z2,
                                 self._x)

    @property
    def variances(self) -> np.ndarray:
        return np.full(self.model.n_states, np.nan)

    @property
    def gain(self) -> np.ndarray:
        """Gain of y in x_hat, ``Tinv [1; Lr]`` (n,)."""
        return self.gain_full
