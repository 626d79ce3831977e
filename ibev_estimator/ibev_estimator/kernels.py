"""The estimator equations, once, as kernels on flat arrays (numba-compiled when available).

The estimator classes and the fused offline loop (``ibev_energy.offline.fastloop``) both call these,
so every engine propagates and corrects the estimate with the same arithmetic.

* full order (stationary Kalman filter, 5th-order Luenberger): :func:`linear_predict`,
  :func:`linear_update`;
* reduced order (4th-order Luenberger, the output taken as measured):
  :func:`reduced_predict`, :func:`reduced_update`, :func:`reduced_estimate`, with its scalar
  state in a vector indexed by :class:`Reduced`.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from ibev_msgs_py.jit import dot as _dot, jit


class Reduced(IntEnum):
    """Scalar state of the reduced-order observer."""

    Y_LAST = 0      # the output the estimate holds (last measurement or prediction)
    PREDICTED = 1   # 1 between predict and update
    Y_PRED = 2      # predicted output of the next sample


N_REDUCED = len(Reduced)


@jit
def linear_predict(x, Ad, Bd, cd, u, work):
    """``x = Ad x + Bd u + cd`` in place (``work``: scratch of the same size)."""
    n = x.size
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Ad[i, j] * x[j]
        work[i] = s + Bd[i] * u + cd[i]
    for i in range(n):
        x[i] = work[i]


@jit
def linear_update(x, L, C, y):
    """``x = x + L (y - C x)`` in place."""
    innov = y - _dot(C, x)
    for i in range(x.size):
        x[i] = x[i] + L[i] * innov


@jit
def reduced_predict(u, F, G, H, h, A11, A12, B1, c1, z2, w, rs):
    """``w = F z2 + G y_last + H u + h`` and ``y_pred = A11 y_last + A12 z2 + B1 u + c1``."""
    yl = rs[Reduced.Y_LAST]
    m = z2.size
    for i in range(m):
        s = 0.0
        for j in range(m):
            s += F[i, j] * z2[j]
        w[i] = s + G[i] * yl + H[i] * u + h[i]
    rs[Reduced.Y_PRED] = A11 * yl + _dot(A12, z2) + B1 * u + c1
    rs[Reduced.PREDICTED] = 1.0


@jit
def reduced_update(y, have_y, Lr, z2, w, rs):
    """Take the measurement ``y`` (``have_y`` False: the prediction stands in for it).

    Without a preceding predict (step 0) only the measurement is taken and ``z2`` kept;
    else ``z2 = w + Lr y``.
    """
    if rs[Reduced.PREDICTED] == 0.0:
        if have_y:
            rs[Reduced.Y_LAST] = y
        return
    yy = y if have_y else rs[Reduced.Y_PRED]
    for i in range(z2.size):
        z2[i] = w[i] + Lr[i] * yy
    rs[Reduced.Y_LAST] = yy
    rs[Reduced.PREDICTED] = 0.0


@jit
def reduced_estimate(Tinv, y, z2, x):
    """``x = Tinv [y, z2]`` in place: the state estimate from output and observer state."""
    n = x.size
    for i in range(n):
        s = Tinv[i, 0] * y
        for j in range(1, n):
            s += Tinv[i, j] * z2[j - 1]
        x[i] = s


@jit
def linear_update_multi(x, L, C, y, innov):
    """``x = x + L (y - C x)`` in place for ``p`` outputs: ``L`` (n, p), ``C`` (p, n),
    ``y`` and the scratch ``innov`` (p,)."""
    p = y.size
    n = x.size
    for j in range(p):
        s = 0.0
        for i in range(n):
            s += C[j, i] * x[i]
        innov[j] = y[j] - s
    for i in range(n):
        s = 0.0
        for j in range(p):
            s += L[i, j] * innov[j]
        x[i] = x[i] + s
