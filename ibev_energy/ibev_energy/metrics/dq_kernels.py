"""Compiled streaming kernels of the drive-quality rules and the estimation-error statistics.

The one copy of every drive-quality rule (definitions and sources: ``docs/drive_quality.md``),
on flat float64 arrays so that ``ibev_msgs_py.jit.jit`` compiles it and the fused offline
loop (``ibev_energy.offline.fastloop``) can call it inside its compiled loop. The reference engine,
the energy monitor (and through it ``ibev-analyse``) and the array functions of
:mod:`ibev_energy.metrics.drive_quality` call the same functions.

State
-----
Everything of one run lives in one float64 vector ``s`` made by :func:`new_state`; its size
is fixed by the band window (``window_s / dt_s`` steps) and never grows with the run:

* header slots :class:`D` (constants, counters, running sums, the open excursion);
* five rings of ``R >= 2 W + 3`` entries (W = whole steps in the window; a power of two,
  since an integer modulo cost more than the rest of the step): reference
  samples, driven speeds and at-limit flags of the steps not judged yet, and the step
  indices of the two monotone queues that give the window's maximum and minimum;
* the four 5-sample rings of the two smoothing passes of each J2951 trace.

Streaming
---------
:func:`dq_push` takes control step k (driven speed, at-limit flag, reference sample of the
same step) and judges step ``m = k - delay``: the band of step m needs the reference up to
``t_m + window_s``. ``delay = W`` when the window is a whole number of steps, ``W + 1``
otherwise (the window's leading end is interpolated between two samples). The J2951
resampling and the RMSE take step k at once (they need no look-ahead). :func:`dq_finish`
judges the steps still waiting (the window cut at the last step pushed), flushes the
smoothing filters and closes a running excursion; called on a copy of ``s`` it gives the
figures so far without disturbing the stream.

Closed excursions are written as rows of ``ex`` (shape ``(cap, EX_COLS)``, columns
:class:`X`) from row ``s[D.EX_ROWS]`` on; the caller reads and resets ``s[D.EX_ROWS]`` to 0
(the offline loops after every chunk). Rows that do not fit are counted in
``s[D.EX_LOST]``; the figures (seconds, counts, longest) never depend on ``ex``.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np

from ibev_msgs_py.jit import jit


class D(IntEnum):
    """Header slots of the drive-quality state vector."""

    # constants (set by new_state)
    DT = 0  # control period, s
    W = 1  # whole steps in the half-window
    FRAC = 2  # fractional part of window / dt (0: whole)
    DELAY = 3  # steps between push and judgement
    R = 4  # ring length (a power of two, so that a ring index is ``j & (R - 1)``)
    TOL = 5  # band tolerance, m/s
    EPS = 6  # rounding allowance at the band edge, m/s
    STAND = 7  # J2951 standstill threshold, m/s
    RL_A = 8  # road load A, N
    RL_B = 9  # road load B, N/(m/s)
    RL_C = 10  # road load C, N/(m/s)^2
    ME = 11  # equivalent mass 1.015 m, kg
    RATIO = 12  # 10 Hz period / dt
    # stream counters
    K = 13  # steps pushed
    JUDGED = 14  # steps judged
    INS = 15  # next reference index to enter the monotone queues
    QMAX_H = 16  # head / tail counters of the two queues
    QMAX_T = 17
    QMIN_H = 18
    QMIN_T = 19
    SQ_ERR = 20  # sum of (v - r)^2 over the steps pushed, (m/s)^2
    # band
    OUT = 21  # out-of-band steps
    N_EX = 22  # excursions closed
    LONGEST = 23  # steps of the longest closed excursion
    FULL = 24  # steps in closed full-load excursions
    CTRL = 25  # steps in closed control excursions
    OPEN = 26  # 1 while an excursion runs
    OK0 = 27  # open excursion: first step, steps, all-at-limit flag, worst deviation (m/s),
    ON = 28  # its side (+1 above, -1 below) and the step of the worst deviation
    OLIM = 29
    ODEV = 30
    OSIDE = 31
    OKW = 32
    EX_ROWS = 33  # rows of ``ex`` written since the caller last reset it
    EX_LOST = 34  # closed excursions that found ``ex`` full
    LAST_M = 35  # the step judged last and its band edges (m/s), for plots
    LAST_LO = 36
    LAST_HI = 37
    # J2951: 10 Hz resampling
    J10 = 38  # next 10 Hz sample index
    PREV_D = 39  # driven and target speed at the previous control step
    PREV_T = 40
    # J2951 smoothing passes (driven pass 1, driven pass 2, target pass 1, target pass 2):
    # samples in the ring, inputs, outputs, last input, ring write position
    F0_CNT = 41
    F0_NIN = 42
    F0_NOUT = 43
    F0_LAST = 44
    F0_POS = 45
    F1_CNT = 46
    F1_NIN = 47
    F1_NOUT = 48
    F1_LAST = 49
    F1_POS = 50
    F2_CNT = 51
    F2_NIN = 52
    F2_NOUT = 53
    F2_LAST = 54
    F2_POS = 55
    F3_CNT = 56
    F3_NIN = 57
    F3_NOUT = 58
    F3_LAST = 59
    F3_POS = 60
    # J2951 sums: samples, held smoothed samples z[j-1], z[j] of both traces, sums
    N10 = 61
    H0_D = 62
    H1_D = 63
    H0_T = 64
    H1_T = 65
    CE_D = 66
    CE_T = 67
    DIST_D = 68
    DIST_T = 69
    ASC_D = 70
    ASC_T = 71
    IW_D = 72
    IW_T = 73
    SQ10 = 74  # sum of (z_D - z_T)^2, (m/s)^2
    FINISHED = 75  # 1 after dq_finish (no more pushes)
    SQ_FREE = 76  # sum of (v - r)^2 over the steps not at a limit, (m/s)^2
    N_FREE = 77  # steps not at a limit


#: Header length; the rings follow.
NH = len(D)
#: Slots per smoothing pass in the header (CNT, NIN, NOUT, LAST, POS).
_FSLOTS = 5
#: Columns of an excursion row.
EX_COLS = 6


class X(IntEnum):
    """Columns of an excursion row of ``ex``."""

    K0 = 0  # first step
    STEPS = 1  # steps outside
    SIDE = 2  # +1 above, -1 below (at the worst step)
    DEV = 3  # largest distance beyond the band edge, m/s
    K_WORST = 4  # step of that distance
    FULL_LOAD = 5  # 1: at the limit at every step, 0: control


#: J2951 resampling period (s) and the rounding allowance of the grid arithmetic.
J2951_DT_S = 0.1
_GRID_EPS = 1e-9


def window_steps(window_s: float, dt_s: float):
    """``(W, frac)``: whole steps in the half-window and the fractional rest (0 if whole)."""
    w = window_s / dt_s
    whole_w = int(math.floor(w + 1e-9))
    if abs(w - round(w)) <= 1e-9 * max(1.0, w):
        return whole_w, 0.0
    return whole_w, w - whole_w


def ring_length(w: int) -> int:
    """Ring length for a half-window of ``w`` whole steps: the power of two >= 2 w + 3."""
    r = 1
    while r < 2 * w + 3:
        r *= 2
    return r


def state_size(window_s: float, dt_s: float) -> int:
    """Length of the state vector for this window and period (independent of run length)."""
    w, _ = window_steps(window_s, dt_s)
    return NH + 5 * ring_length(w) + 4 * 5


def new_state(dt_s: float, window_s: float, tolerance_mps: float, eps_mps: float,
              standstill_mps: float, a_n: float, b_n_per_mps: float, c_n_per_mps2: float,
              equivalent_mass_kg: float) -> np.ndarray:
    """A fresh state vector (arguments already validated by the caller)."""
    w, frac = window_steps(window_s, dt_s)
    s = np.zeros(state_size(window_s, dt_s))
    s[D.DT] = dt_s
    s[D.W] = w
    s[D.FRAC] = frac
    s[D.DELAY] = w + (1 if frac > 0.0 else 0)
    s[D.R] = ring_length(w)
    s[D.TOL] = tolerance_mps
    s[D.EPS] = eps_mps
    s[D.STAND] = standstill_mps
    s[D.RL_A] = a_n
    s[D.RL_B] = b_n_per_mps
    s[D.RL_C] = c_n_per_mps2
    s[D.ME] = equivalent_mass_kg
    s[D.RATIO] = J2951_DT_S / dt_s
    s[D.LAST_M] = -1.0
    s[D.LAST_LO] = math.nan
    s[D.LAST_HI] = math.nan
    return s


def new_excursion_rows(cap: int) -> np.ndarray:
    """An excursion buffer of ``cap`` rows (at least 1)."""
    return np.zeros((max(1, int(cap)), EX_COLS))


# --------------------------------------------------------------------------- ring layout
@jit
def _ring(s, which):
    """Offset of ring ``which`` (0 reference, 1 driven, 2 at-limit, 3 max queue, 4 min
    queue, 5 the smoothing rings)."""
    return NH + which * int(s[D.R])


@jit
def _ref_at(s, j):
    return s[NH + (j & (int(s[D.R]) - 1))]


# --------------------------------------------------------------------------- band
@jit
def _close_excursion(s, ex):
    """Close the running excursion: aggregates, and one row of ``ex`` if there is room."""
    n = s[D.ON]
    s[D.N_EX] += 1.0
    if n > s[D.LONGEST]:
        s[D.LONGEST] = n
    if s[D.OLIM] > 0.5:
        s[D.FULL] += n
    else:
        s[D.CTRL] += n
    row = int(s[D.EX_ROWS])
    if row < ex.shape[0]:
        ex[row, X.K0] = s[D.OK0]
        ex[row, X.STEPS] = n
        ex[row, X.SIDE] = s[D.OSIDE]
        ex[row, X.DEV] = s[D.ODEV]
        ex[row, X.K_WORST] = s[D.OKW]
        ex[row, X.FULL_LOAD] = 1.0 if s[D.OLIM] > 0.5 else 0.0
        s[D.EX_ROWS] = row + 1
    else:
        s[D.EX_LOST] += 1.0
    s[D.OPEN] = 0.0


@jit
def band_verdict(v, lo, hi, tol):
    """``(deviation, side)`` of driven speed ``v`` against the window extremes ``lo``,
    ``hi`` with tolerance ``tol`` (all m/s): the distance beyond the band edge it is
    nearer to crossing, and its side (+1 above, -1 below); the step is outside when the
    deviation exceeds the rounding allowance."""
    above = v - (hi + tol)
    below = (lo - tol) - v
    if above >= below:
        return above, 1.0
    return below, -1.0


@jit
def _judge(s, ex, last):
    """Judge the next step m (window cut at step ``last``, the last one pushed).

    The window's extremes come from two monotone queues of step indices (amortised O(1)
    a step): the leading edge enters, indices behind the trailing edge leave. Written as
    one function on local variables: this runs in the fused loop at every step."""
    m = int(s[D.JUDGED])
    w = int(s[D.W])
    mask = int(s[D.R]) - 1
    q_max = NH + 3 * (mask + 1)
    q_min = NH + 4 * (mask + 1)
    hmax = int(s[D.QMAX_H])
    tmax = int(s[D.QMAX_T])
    hmin = int(s[D.QMIN_H])
    tmin = int(s[D.QMIN_T])
    ins = int(s[D.INS])
    hi_end = min(m + w, last)
    while ins <= hi_end:  # the window's leading edge enters both queues
        v_in = s[NH + (ins & mask)]
        while tmax > hmax and s[NH + (int(s[q_max + ((tmax - 1) & mask)]) & mask)] <= v_in:
            tmax -= 1
        s[q_max + (tmax & mask)] = ins
        tmax += 1
        while tmin > hmin and s[NH + (int(s[q_min + ((tmin - 1) & mask)]) & mask)] >= v_in:
            tmin -= 1
        s[q_min + (tmin & mask)] = ins
        tmin += 1
        ins += 1
    lo_index = m - w
    while tmax - hmax > 1 and int(s[q_max + (hmax & mask)]) < lo_index:
        hmax += 1
    while tmin - hmin > 1 and int(s[q_min + (hmin & mask)]) < lo_index:
        hmin += 1
    s[D.QMAX_H] = hmax
    s[D.QMAX_T] = tmax
    s[D.QMIN_H] = hmin
    s[D.QMIN_T] = tmin
    s[D.INS] = ins
    hi = s[NH + (int(s[q_max + (hmax & mask)]) & mask)]
    lo = s[NH + (int(s[q_min + (hmin & mask)]) & mask)]
    f = s[D.FRAC]
    if f > 0.0:
        # the window's ends between two samples: the linearly interpolated reference there
        if m - w - 1 >= 0:
            a = _ref_at(s, m - w)
            e = a + f * (_ref_at(s, m - w - 1) - a)
            hi = max(hi, e)
            lo = min(lo, e)
        if m + w + 1 <= last:
            a = _ref_at(s, m + w)
            e = a + f * (_ref_at(s, m + w + 1) - a)
            hi = max(hi, e)
            lo = min(lo, e)
    tol = s[D.TOL]
    s[D.LAST_M] = m
    s[D.LAST_LO] = lo - tol
    s[D.LAST_HI] = hi + tol
    v = s[NH + (mask + 1) + (m & mask)]
    dev, side = band_verdict(v, lo, hi, tol)
    s[D.JUDGED] = m + 1
    if dev <= s[D.EPS]:
        if s[D.OPEN] > 0.5:
            _close_excursion(s, ex)
        return
    at_limit = s[NH + 2 * (mask + 1) + (m & mask)] > 0.5
    s[D.OUT] += 1.0
    if s[D.OPEN] < 0.5:
        s[D.OPEN] = 1.0
        s[D.OK0] = m
        s[D.ON] = 0.0
        s[D.OLIM] = 1.0
        s[D.ODEV] = -1.0
        s[D.OSIDE] = side
        s[D.OKW] = m
    s[D.ON] += 1.0
    if not at_limit:
        s[D.OLIM] = 0.0
    if dev > s[D.ODEV]:
        s[D.ODEV] = dev
        s[D.OSIDE] = side
        s[D.OKW] = m


# --------------------------------------------------------------------------- J2951
@jit
def _mean5_push(s, f, x):
    """Centred 5-point mean pass ``f`` (0..3): take x; returns (has_output, output).

    The two samples before the first are the first (ends padded by repetition)."""
    base = D.F0_CNT + _FSLOTS * f
    ring = _ring(s, 5) + 5 * f
    if s[base + 1] == 0.0:  # first input: pad with two copies of it
        s[ring] = x
        s[ring + 1] = x
        s[base] = 2.0
        s[base + 4] = 2.0
    pos = int(s[base + 4])
    s[ring + pos % 5] = x
    s[base + 4] = (pos + 1) % 5
    cnt = min(int(s[base]) + 1, 5)
    s[base] = cnt
    s[base + 1] += 1.0
    s[base + 3] = x
    if cnt == 5:
        s[base + 2] += 1.0
        start = (pos + 1) % 5  # oldest first: the sum order of a left-to-right window
        acc = 0.0
        for i in range(5):
            acc += s[ring + (start + i) % 5]
        return True, acc / 5.0
    return False, 0.0


@jit
def _mean5_flush_one(s, f):
    """One output of the padded tail of pass ``f`` (the samples after the last are the
    last); (has_output, output)."""
    base = D.F0_CNT + _FSLOTS * f
    if s[base + 2] >= s[base + 1]:
        return False, 0.0
    ring = _ring(s, 5) + 5 * f
    pos = int(s[base + 4])
    s[ring + pos % 5] = s[base + 3]
    s[base + 4] = (pos + 1) % 5
    s[base] = 5.0
    s[base + 2] += 1.0
    start = (pos + 1) % 5
    acc = 0.0
    for i in range(5):
        acc += s[ring + (start + i) % 5]
    return True, acc / 5.0


@jit
def _j2951_close(s, j, zd, zt, ad, at):
    """Fold smoothed sample j (both traces, accelerations ad, at) into the sums."""
    for i in range(2):
        z = zd if i == 0 else zt
        a = ad if i == 0 else at
        dd = z * J2951_DT_S if j >= 1 else 0.0
        f_i = s[D.ME] * a
        f = s[D.RL_A] + s[D.RL_B] * z + s[D.RL_C] * z * z + f_i
        if f > 0.0:
            s[D.CE_D + i] += f * dd
        if f_i > 0.0:
            s[D.IW_D + i] += f_i * dd
        s[D.ASC_D + i] += abs(a) * J2951_DT_S
        s[D.DIST_D + i] += dd
    s[D.SQ10] += (zd - zt) ** 2


@jit
def _j2951_sample(s, zd, zt):
    """One smoothed pair: standstill cut (each trace by its own speed), central difference."""
    st = s[D.STAND]
    if zd <= st:
        zd = 0.0
    if zt <= st:
        zt = 0.0
    j = int(s[D.N10])
    s[D.N10] = j + 1
    if j == 0:
        s[D.H1_D] = zd
        s[D.H1_T] = zt
        return
    if j == 1:
        _j2951_close(s, 0, s[D.H1_D], s[D.H1_T], 0.0, 0.0)  # first sample: no acceleration
    else:
        ad = (zd - s[D.H0_D]) / (2.0 * J2951_DT_S)
        at = (zt - s[D.H0_T]) / (2.0 * J2951_DT_S)
        _j2951_close(s, j - 1, s[D.H1_D], s[D.H1_T], ad, at)
    s[D.H0_D] = s[D.H1_D]
    s[D.H0_T] = s[D.H1_T]
    s[D.H1_D] = zd
    s[D.H1_T] = zt


@jit
def _j2951_push10(s, vd, vt):
    """A 10 Hz sample of both traces through the two smoothing passes."""
    ok1d, y1d = _mean5_push(s, 0, vd)
    ok1t, y1t = _mean5_push(s, 2, vt)
    if ok1d and ok1t:
        ok2d, y2d = _mean5_push(s, 1, y1d)
        ok2t, y2t = _mean5_push(s, 3, y1t)
        if ok2d and ok2t:
            _j2951_sample(s, y2d, y2t)


@jit
def _j2951_resample(s, k, vd, vt):
    """Emit every 10 Hz sample in (t_{k-1}, t_k] (t_0 itself at k = 0), linearly
    interpolated between control steps."""
    ratio = s[D.RATIO]
    if s[D.J10] * ratio > k + _GRID_EPS:  # the next 10 Hz sample lies after t_k
        s[D.PREV_D] = vd
        s[D.PREV_T] = vt
        return
    while True:
        p = s[D.J10] * ratio
        kf = int(math.floor(p + _GRID_EPS))
        frac = p - kf
        if frac <= _GRID_EPS:  # on a control step
            if kf > k:
                break
            _j2951_push10(s, vd, vt)
        else:
            if kf + 1 > k:
                break
            pd = s[D.PREV_D]
            pt = s[D.PREV_T]
            _j2951_push10(s, pd + frac * (vd - pd), pt + frac * (vt - pt))
        s[D.J10] += 1.0
    s[D.PREV_D] = vd
    s[D.PREV_T] = vt


# --------------------------------------------------------------------------- public
@jit
def dq_push(s, ex, v_mps, at_limit, r_mps):
    """Take the next control step: driven speed, at-limit flag (> 0.5: the drive was at a
    limit in this step), reference speed of the same step (all m/s); judge the step
    ``delay`` steps back when there is one."""
    k = int(s[D.K])
    ring = int(s[D.R])
    i = NH + (k & (ring - 1))
    s[i] = r_mps
    s[i + ring] = v_mps
    s[i + 2 * ring] = 1.0 if at_limit > 0.5 else 0.0
    s[D.K] = k + 1
    d = v_mps - r_mps
    s[D.SQ_ERR] += d * d
    if at_limit <= 0.5:
        s[D.SQ_FREE] += d * d
        s[D.N_FREE] += 1.0
    if s[D.J10] * s[D.RATIO] <= k + _GRID_EPS:  # a 10 Hz sample falls in (t_{k-1}, t_k]
        _j2951_resample(s, k, v_mps, r_mps)
    else:
        s[D.PREV_D] = v_mps
        s[D.PREV_T] = r_mps
    if k >= int(s[D.DELAY]):
        _judge(s, ex, k)


@jit
def dq_finish(s, ex):
    """End of the run: judge the waiting steps, flush the smoothing, close a running
    excursion (call on a copy to read the figures mid-stream)."""
    if s[D.FINISHED] > 0.5:
        return
    last = int(s[D.K]) - 1
    while int(s[D.JUDGED]) <= last:
        _judge(s, ex, last)
    if s[D.OPEN] > 0.5:
        _close_excursion(s, ex)
    # padded tails of the passes, both traces in step (they hold equal counts)
    while True:
        ok1d, y1d = _mean5_flush_one(s, 0)
        ok1t, y1t = _mean5_flush_one(s, 2)
        if not (ok1d and ok1t):
            break
        ok2d, y2d = _mean5_push(s, 1, y1d)
        ok2t, y2t = _mean5_push(s, 3, y1t)
        if ok2d and ok2t:
            _j2951_sample(s, y2d, y2t)
    while True:
        ok2d, y2d = _mean5_flush_one(s, 1)
        ok2t, y2t = _mean5_flush_one(s, 3)
        if not (ok2d and ok2t):
            break
        _j2951_sample(s, y2d, y2t)
    if s[D.N10] > 0.0:
        _j2951_close(s, int(s[D.N10]) - 1, s[D.H1_D], s[D.H1_T], 0.0, 0.0)  # last: a = 0
    s[D.FINISHED] = 1.0


@jit
def dq_run(s, ex, v_mps, at_limit, r_mps, lo_out, hi_out, want_band):
    """:func:`dq_push` over arrays (steps in order); with ``want_band`` the band edges of
    every step judged go into ``lo_out`` / ``hi_out`` at the step's index (m/s)."""
    for i in range(v_mps.size):
        before = s[D.JUDGED]
        dq_push(s, ex, v_mps[i], at_limit[i], r_mps[i])
        if want_band and s[D.JUDGED] > before:
            m = int(s[D.LAST_M])
            lo_out[m] = s[D.LAST_LO]
            hi_out[m] = s[D.LAST_HI]


@jit
def dq_finish_band(s, ex, lo_out, hi_out):
    """:func:`dq_finish`, writing the band edges of the steps it judges."""
    last = int(s[D.K]) - 1
    while int(s[D.JUDGED]) <= last and s[D.FINISHED] < 0.5:
        _judge(s, ex, last)
        m = int(s[D.LAST_M])
        lo_out[m] = s[D.LAST_LO]
        hi_out[m] = s[D.LAST_HI]
    dq_finish(s, ex)


# --------------------------------------------------------------------------- estimation error
@jit
def estimation_error_add(x_hat, x_true, index, acc):
    """Add one step's estimation error ``x_hat[i] - x_true[index[i]]`` to ``acc``
    (shape (n, 3): sum of squares, largest magnitude, steps) for every i with
    ``index[i] >= 0`` (a design label that is a true state of the plant)."""
    for i in range(x_hat.size):
        j = index[i]
        if j >= 0:
            e = x_hat[i] - x_true[j]
            acc[i, 0] += e * e
            if abs(e) > acc[i, 1]:
                acc[i, 1] = abs(e)
            acc[i, 2] += 1.0
