"""The one switch between compiled and plain-Python kernels (numba is optional).

Every kernel module (plant, estimator, controller) decorates its flat-array functions with
:func:`jit`; with numba they are compiled (``cache=True``: compiled once per machine), without
it, or with ``IBEV_NO_NUMBA=1``, the same code runs as Python. Results are the same either way
(no fastmath), which the fallback tests check.
"""

from __future__ import annotations

import os

try:
    if os.environ.get("IBEV_NO_NUMBA", "") == "1":
        raise ImportError("disabled by IBEV_NO_NUMBA=1")
    import numba

    HAVE_NUMBA = True

    def jit(fn):
        """Compile ``fn`` with ``numba.njit(cache=True, fastmath=False)``."""
        return numba.njit(cache=True, fastmath=False)(fn)

except ImportError:  # pragma: no cover - exercised by the fallback test in a subprocess
    HAVE_NUMBA = False

    def jit(fn):
        """numba is not there: ``fn`` runs as plain Python."""
        return fn


@jit
def dot(a, b):
    """``sum a[i] b[i]`` in index order: the one summation order of every kernel, so that
    all engines compute a product bit for bit alike."""
    s = 0.0
    for i in range(a.size):
        s += a[i] * b[i]
    return s
