"""The control laws, once, as kernels on flat arrays (numba-compiled when available).

:class:`ibev_controller.lqi.LqiController`, :class:`ibev_controller.pi.PiController` and the
fused offline loop (``ibev_energy.offline.fastloop``) all call these functions, so a ROS run, the
reference engine and the fast engine compute the same command from the same numbers.

Layout: a law's constants are a float64 vector indexed by :class:`Lqi` or :class:`Pi`, its
state a float64 vector indexed by :class:`Law` (updated in place); the command is returned.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np

from ibev_msgs_py.jit import dot, jit


class Lqi(IntEnum):
    """Constants of :func:`lqi_step`."""

    U_OP = 0        # duty at the operating point
    K_I = 1         # integrator gain (of the law that runs)
    U_MIN = 2       # duty limits
    U_MAX = 3
    DT = 4          # integration period, s
    I_HI = 5        # estimated-current trips, used only without the applied duty, A
    I_LO = 6        # (+-inf: none)
    BUMPLESS = 7    # 1: the first step sets the integrator so that u = U_START
    U_START = 8
    K_B = 9         # tracking gain of the anti-windup on the applied duty (1: one step)


class LqiFf(IntEnum):
    """Constants of :func:`lqi_ff_step` (after those of :class:`Lqi`)."""

    N_U = 10        # steady-state duty per output unit of reference (deviation form)
    U_1 = 11        # duty per unit of reference rate (ramp feedforward)
    R_OP = 12       # output at the operating point
    I_FF_MAX = 13   # motoring current the feedforward may ask for, A
    Y_STAND = 14    # |output| below which a vehicle with zero reference stands
    P_OVER_KE = 15  # the drive's shaft-power limit over k_e, A*rad/s (inf: none); above
                    # base speed the feedforward current is limited to it over omega_m
    LEAD = 16       # while the drive limits, the governed reference leads the output by at
                    # most this (output units; inf: no bound)


class Pi(IntEnum):
    """Constants of :func:`pi_law`."""

    K_P = 0
    K_I = 1
    U_MIN = 2
    U_MAX = 3
    DT = 4
    I_HI = 5
    I_LO = 6


class Law(IntEnum):
    """State of either law."""

    XI = 0          # integrator
    STARTED = 1     # 1 after the first step
    SAT = 2         # 1 if the last command was clipped
    V = 3           # last unsaturated command
    R_GOV = 4       # governed reference: the reference as fast as the drive can follow it
    LAND = 5        # 0: no landing; 1: the last step was governed; 2: landing
    R_LAND = 6      # landing: the feedforward rate added to the reference's own (tapers)
    R_FB = 7        # landing: the reference the law follows, from the output to r_g


#: A landing ends once its reference is within this fraction of ``lead`` of ``r_g``; the
#: law's reference then steps onto ``r_g`` by at most that (1 % of 1 km/h: a duty step
#: below 0.01 on IMK-1).
LAND_END_FRAC = 0.01

N_LQI = len(Lqi)
N_LQI_FF = len(Lqi) + len(LqiFf)
N_PI = len(Pi)
N_LAW = len(Law)


def new_state(integrator: float = 0.0) -> np.ndarray:
    """A law state vector: integrator set, not started."""
    st = np.zeros(N_LAW)
    st[Law.XI] = integrator
    return st


class LawState:
    """What a controller class shows of its kernel's state vector ``st`` (:class:`Law`)."""

    st: np.ndarray

    def reset(self, integrator: float = 0.0) -> None:
        """Set the integrator (default 0), clear the flags, re-arm a bumpless start."""
        self.st[:] = new_state(float(integrator))

    @property
    def integrator(self) -> float:
        """Integrator state x_i (output unit * s)."""
        return float(self.st[Law.XI])

    @integrator.setter
    def integrator(self, value: float) -> None:
        self.st[Law.XI] = float(value)

    @property
    def started(self) -> bool:
        """True once the first step ran (a bumpless start is spent)."""
        return bool(self.st[Law.STARTED])

    @property
    def saturated(self) -> bool:
        """True if the last command was clipped."""
        return bool(self.st[Law.SAT])

    @property
    def u_unsat(self) -> float:
        """The last unsaturated command."""
        return float(self.st[Law.V])


@jit
def lqi_step(xh, r, u_a, Kx, C, x_op, i_index, prm, st):
    """One period of the paper's discrete LQI law; returns the duty, updates ``st``.

    ``v = u_op - K_x (x_hat - x_op) - K_i x_i``, clipped to [u_min, u_max]; the integrator
    integrates ``r - C x_hat``. No feedforward, no governor: the paper's structure.

    Anti-windup by back-calculation on the applied duty, as :func:`lqi_ff_step`: with
    ``u_a``, the duty the drive applied for the last command (NaN: not known), the
    integrator is first moved by ``k_b`` of the gap between the last unsaturated command
    and what was applied: ``u_a`` where the drive gave less than asked while motoring (its
    current or power limiter), else the clipped command where the duty limits cut it. At
    the duty limits it integrates only back inwards (conditional integration), except while
    the drive limits: there the tracking alone bounds the integrator, so that a command
    above the duty clip stays there instead of switching on and off it. Without
    ``u_a`` there is no tracking; then, and only then, the estimated motor current
    ``x_hat[i_index]`` (``i_index < 0``: none) stops the integration while it is at a trip
    ``I_HI``/``I_LO`` and the integrator pushes further into it (callers that cannot give
    the applied duty). The first call of a bumpless law sets ``x_i`` so that
    ``v = u_start`` exactly.
    """
    ki = prm[Lqi.K_I]
    started = st[Law.STARTED] != 0.0
    known = u_a == u_a   # not NaN
    limited = False      # the drive applied less than the last (motoring) command
    kdx = 0.0
    for i in range(xh.size):
        kdx += Kx[i] * (xh[i] - x_op[i])
    e = r - dot(C, xh)
    first = False
    if not started:
        if prm[Lqi.BUMPLESS] != 0.0 and ki != 0.0:
            st[Law.XI] = (prm[Lqi.U_OP] - kdx - prm[Lqi.U_START]) / ki
            first = True
        st[Law.STARTED] = 1.0
    elif known and ki != 0.0:
        v_last = st[Law.V]
        u_last = min(max(v_last, prm[Lqi.U_MIN]), prm[Lqi.U_MAX])
        gap = v_last - u_last        # the duty limits: what the clip took off
        if v_last > 0.0 and u_a < u_last:
            gap = v_last - u_a       # motoring, and the drive applied less than the command
            limited = True
        if gap != 0.0:
            st[Law.XI] = st[Law.XI] + prm[Lqi.K_B] * gap / ki
    v = prm[Lqi.U_OP] - kdx - ki * st[Law.XI]
    if first:
        v = prm[Lqi.U_START]   # exact: the line above equals it only up to round-off
    u = min(max(v, prm[Lqi.U_MIN]), prm[Lqi.U_MAX])
    sat = u != v
    # while the drive limits, the tracking bounds the integrator (v settles at
    # u_a + |K_i e| T_t); freezing it as well at the duty clip switched the command
    # between the clip and below it every few steps
    ok = (limited or (not sat) or (v > prm[Lqi.U_MAX] and ki * e > 0)
          or (v < prm[Lqi.U_MIN] and ki * e < 0))
    if i_index >= 0 and not known:
        i_m = xh[i_index]
        if i_m >= prm[Lqi.I_HI] and -ki * e > 0:
            ok = False
        if i_m <= prm[Lqi.I_LO] and -ki * e < 0:
            ok = False
    if ok:
        st[Law.XI] = st[Law.XI] + prm[Lqi.DT] * e
    st[Law.SAT] = 1.0 if sat else 0.0
    st[Law.V] = v
    return u


@jit
def lqi_ff_step(xh, r, u_a, Kx, C, x_op, Nx, x1, i_index, prm, st):
    """One period of the LQI with reference feedforward and tracking anti-windup.

    Reference governor: the law follows ``r_g``, which moves to the reference ``r`` each step
    unless that needs more motoring current than the drive has (its current limit, and above
    base speed its power limit over the motor speed ``y = C x_hat``); then it rises at the
    rate ``rdot_max`` the feedforward current ``x_op + N_x dr + x_1 rdot`` (at ``i_index``)
    reaches the limit with. While that bound holds or the drive limits the last command (it
    applied less than asked while motoring), ``r_g`` also rises no further than ``lead``
    above the output, ``r_g <= max(r_g,prev, y + lead)``. It never falls for the output (a
    flexible driveline's oscillating speed would drive it), and while either bound holds
    the feedforward rate is ``rdot_max`` (so it asks for the limit's current), not the
    difference of ``r_g``, which would differentiate the noisy output. The linear model
    underrates the road load at high speed, so a governor on the model alone runs ahead of
    the car; where it then met a levelling or falling reference, its rate and with it the
    feedforward fell at once while the car was still far below, and the command dropped
    under the limit. Bounded by the car, ``r_g`` meets ``r`` only within ``lead`` of it.
    ``r_g`` and its rate give the state and duty the linear model needs to follow them,
    ``x_r = x_op + N_x dr + x_1 rdot`` and ``u_r = u_op + N_u dr + u_1 rdot``
    (``dr = r_g - r_op``). The law is ``v = u_r - K_x (x_hat - x_r) - K_i x_i``, clipped to
    [u_min, u_max]; the integrator integrates ``r_g - C x_hat``. On a reference the drive can
    follow, ``r_g = r`` and the rate is the backward difference of successive references.

    Landing: when the governor lets go (``r_g`` meets ``r``), the output is still up to
    ``lead`` below it and the feedforward rate falls from ``rdot_max`` to the reference's
    own. Followed at once, that asks for the steady current in one step (the command fell
    from the limit's duty to a negative one, braking a car below its reference), and the
    integrator still holds what back-calculation put there against the feedback on the
    lead (its slow unwinding left the car below the reference for seconds). Instead the law
    lands: it follows ``r_f``, which starts at the output and rises at the reference's own
    rate plus a landing rate that starts at ``rdot_max`` and tapers as ``r_f`` closes on
    ``r_g`` (an exponential approach with the time constant gap / ``rdot_max``, so the
    feedforward asks for just the missing speed); the integrator is moved so that the
    command of the hand-over is the one the law gives on ``r_g`` (it drops what it held
    against the lead) and integrates ``r_f - y`` while landing. The landing ends within
    ``LAND_END_FRAC`` of ``lead``, when the governor takes over again, or when the drive
    has no acceleration left (``rdot_max = 0``).

    Anti-windup by back-calculation (no switching, so no limit cycle): the integrator is
    moved by ``k_b`` of the gap between the last unsaturated command and what was applied:
    ``u_a``, the duty the drive applied for it (NaN: not known), where the drive gave less
    than asked while motoring; else the clipped command, where the duty limits cut it (below
    the regeneration limit the friction brake completes the braking, so there the duty clip
    is the only limit). At the duty limits it integrates only back inwards. A vehicle with
    zero reference that stands is held at zero duty (the integrator is set so that
    ``v = 0``): neither driven nor braked with reverse motor torque.
    """
    dt = prm[Lqi.DT]
    ki = prm[Lqi.K_I]
    started = st[Law.STARTED] != 0.0
    y = dot(C, xh)
    v_last = st[Law.V]
    u_last = min(max(v_last, prm[Lqi.U_MIN]), prm[Lqi.U_MAX])
    # u_a is not NaN, and the drive applied less than the (motoring) command asked for
    limited = started and u_a == u_a and v_last > 0.0 and u_a < u_last
    rdot = 0.0
    r_g = r
    r_f = r           # the reference the law follows: r_g, or the landing reference
    landing = False
    handover = False  # the first landing step
    if started:
        r_prev = st[Law.R_GOV]
        rdot_max = math.inf
        if i_index >= 0 and x1[i_index] > 0.0:
            i_ss = x_op[i_index] + Nx[i_index] * (r_prev - prm[LqiFf.R_OP])
            i_lim = prm[LqiFf.I_FF_MAX]
            if y > 0.0 and prm[LqiFf.P_OVER_KE] < i_lim * y:   # above base speed
                i_lim = prm[LqiFf.P_OVER_KE] / y
            rdot_max = max((i_lim - i_ss) / x1[i_index], 0.0)
            r_g = min(r, r_prev + rdot_max * dt)
        governed = r_g < r
        if limited or governed:      # rise no further than lead above the output
            r_cap = max(r_prev, y + prm[LqiFf.LEAD])
            if r_g > r_cap:
                r_g = r_cap
                governed = True
        if governed and rdot_max < math.inf:
            rdot = rdot_max          # the feedforward asks for the limit's current
            st[Law.LAND] = 1.0
            st[Law.R_LAND] = rdot_max
        else:
            rdot = (r_g - r_prev) / dt
            if st[Law.LAND] != 0.0:
                handover = st[Law.LAND] == 1.0
                r_from = min(y, r_g) if handover else st[Law.R_FB]
                gap = r_g - r_from
                rate = st[Law.R_LAND]
                if gap > LAND_END_FRAC * prm[LqiFf.LEAD] and rate > 0.0 and rdot_max > 0.0:
                    rdot = min(rdot + rate, rdot_max)
                    r_f = min(r_from + rdot * dt, r_g)
                    landing = True
                    st[Law.LAND] = 2.0
                    st[Law.R_LAND] = rate * math.exp(-dt * rate / gap)
                    st[Law.R_FB] = r_f
                else:
                    handover = False
                    st[Law.LAND] = 0.0
    st[Law.R_GOV] = r_g
    if not landing:
        r_f = r_g
    dr = r_f - prm[LqiFf.R_OP]
    kdx = 0.0
    for i in range(xh.size):
        kdx += Kx[i] * (xh[i] - x_op[i] - Nx[i] * dr - x1[i] * rdot)
    u_ref = prm[Lqi.U_OP] + prm[LqiFf.N_U] * dr + prm[LqiFf.U_1] * rdot
    e = r_f - y
    if handover and ki != 0.0:
        # the command the law gives on r_g: the integrator lets go of the lead's share
        dv = prm[LqiFf.N_U] * (r_f - r_g)
        for i in range(xh.size):
            dv += Kx[i] * Nx[i] * (r_f - r_g)
        st[Law.XI] = st[Law.XI] + dv / ki
    standing = r == 0.0 and abs(y) < prm[LqiFf.Y_STAND]
    if not started:
        if prm[Lqi.BUMPLESS] != 0.0 and ki != 0.0:
            st[Law.XI] = (u_ref - kdx - prm[Lqi.U_START]) / ki
        st[Law.STARTED] = 1.0
    elif ki != 0.0:
        gap = v_last - u_last        # the duty limits: what the clip took off
        if limited:
            gap = v_last - u_a       # motoring, and the drive applied less than the command
        if gap != 0.0:
            st[Law.XI] = st[Law.XI] + prm[Lqi.K_B] * gap / ki
    v = u_ref - kdx - ki * st[Law.XI]
    if standing and ki != 0.0:       # hold: zero duty, neither driven nor braked backwards
        st[Law.XI] = (u_ref - kdx) / ki
        v = 0.0
    u = min(max(v, prm[Lqi.U_MIN]), prm[Lqi.U_MAX])
    sat = u != v
    if (not sat) or (v > prm[Lqi.U_MAX] and ki * e > 0) or (v < prm[Lqi.U_MIN] and ki * e < 0):
        st[Law.XI] = st[Law.XI] + dt * e
    st[Law.SAT] = 1.0 if sat else 0.0
    st[Law.V] = v
    return u


@jit
def pi_law(y, r, i_m, prm, st):
    """One period of the PI law on the output ``y``; ``i_m`` the motor current (NaN: not
    known, no current condition). Same anti-windup rules as :func:`lqi_step`."""
    e = r - y
    ki = prm[Pi.K_I]
    v = prm[Pi.K_P] * e + ki * st[Law.XI]
    u = min(max(v, prm[Pi.U_MIN]), prm[Pi.U_MAX])
    sat = u != v
    ok = (not sat) or (v > prm[Pi.U_MAX] and ki * e < 0) or (v < prm[Pi.U_MIN] and ki * e > 0)
    if i_m >= prm[Pi.I_HI] and ki * e > 0:
        ok = False
    if i_m <= prm[Pi.I_LO] and ki * e < 0:
        ok = False
    if ok:
        st[Law.XI] = st[Law.XI] + prm[Pi.DT] * e
    st[Law.STARTED] = 1.0
    st[Law.SAT] = 1.0 if sat else 0.0
    st[Law.V] = v
    return u


@jit
def pi_step(xh, r, C, i_index, prm, st):
    """:func:`pi_law` on an estimated state: ``y = C x_hat``, current ``x_hat[i_index]``."""
    i_m = xh[i_index] if i_index >= 0 else math.nan
    return pi_law(dot(C, xh), r, i_m, prm, st)
