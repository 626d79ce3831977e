"""The fused closed loop: plant kernel, estimator, controller and statistics in one compiled loop.

Same scenario, same objects as :mod:`ibev_energy.offline.runner` (the reference engine), same step
order. Every law is called, not restated: the plant's kernels
(``ibev_plant.kernels.rk4_step_inplace``, ``signals``), the estimator kernels
(``ibev_estimator.kernels``) and the control-law kernels (``ibev_controller.kernels``) that
the classes of the reference engine and the ROS nodes call too. This module only wires them
into one ``numba.njit`` loop over the matrices and state vectors those objects expose.

Per step k:

* measurement (``Plant.measure``): signals at ``(x_k, u_{k-1}, grade_{k-1})``;
  ``y = omega_m`` (speed models) or ``T_m`` (torque models), plus
  ``sqrt(r_vv) * n_k`` with ``n_k`` drawn in sequence from ``default_rng(seed)`` (chunk by
  chunk; the same stream as ``standard_normal(n_steps + 1)``) when noise is on;
* estimators that predict with the applied duty (``applied_input``): for k > 0
  ``linear_predict`` with ``u_a`` of the sample of step k, then the update (``kalman_im``,
  ``measures_current``: ``linear_update_multi`` on ``(y_k, i_m,k)``; ``kalman``:
  ``linear_update`` on ``y_k``);
* the others: estimator update with ``y_k`` (``luenberger5``, ``kalman`` predicting with
  the command: ``linear_update``;
  ``luenberger4``: ``reduced_update`` and ``reduced_estimate``; ``none``: the true state,
  when every design label is a plant state, otherwise the reference engine runs,
  :func:`supports`);
* controller (``lqi_step`` / ``lqi_ff_step`` with ``u_a``, NaN unless the controller
  ``tracks_applied_duty``; ``pi_step``), statistics (``estimation_error_add`` among
  them), trace row; the step's speed and at-limit flag (``limiter_side > 0``) are kept for
  the drive-quality kernel, which takes each chunk after it (``dq_kernels.dq_run``, the
  same per-step function the other producers call; in a tight loop of its own it costs a
  third of what it cost inside this one);
* estimator predict with ``u_k`` (those that do not take the applied duty); plant: ``u`` clipped to [-1, 1],
  ``rk4_step_inplace(model_id, x, u, grade_k, dt, n_sub, p)``.

The loop runs in chunks of :data:`CHUNK` steps so that progress can be reported and a trace
streamed to disk with bounded memory.

Without numba (``IBEV_NO_NUMBA=1`` or numba missing) :func:`run_fast` runs the reference
engine instead (the fused function would run as plain Python, slower than it); the report's
``engine`` field says which ran.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Optional

import numpy as np

from ibev_msgs_py.jit import jit
from ibev_controller import kernels as CK
from ibev_estimator import kernels as EK
from ibev_plant import kernels as K

from ibev_energy.metrics import dq_kernels as DQ
from ibev_energy.offline.scenario import (RunResult, RunStats, Scenario, Setup, build,
                                          drive_quality_of, estimation_error_of, make_report,
                                          trace_columns)

#: Steps per compiled chunk (progress / trace granularity).
CHUNK = 20000

EST_NONE, EST_LINEAR, EST_REDUCED, EST_MEASURED_CURRENT, EST_APPLIED_LINEAR = 0, 1, 2, 3, 4
CTL_LQI, CTL_PI, CTL_LQI_FF = 0, 1, 2
#: Indices into the statistics vector ``st``.
ST_SQERR, ST_MAXERR, ST_SATSTEPS, ST_CURLIM, ST_REGENLIM, ST_POWLIM, ST_SPDLIM = range(7)
N_ST = 7
#: Indices into the run-constants vector ``rc``.
RC_DT, RC_S2O, RC_NOISE_SD, RC_KC, RC_TRACK = range(5)
N_RC = 5

def _drop_stale_cache() -> None:
    """Delete this module's numba cache when a kernel it calls has changed.

    numba keys a cached function on its own source file only, so after an edit of a kernel
    module the fused loop would load machine code that still runs the old law. A stamp of
    the kernel sources next to the cache decides (a read-only install just compiles anew).
    """
    import hashlib
    from pathlib import Path

    import ibev_controller.kernels
    import ibev_estimator.kernels
    import ibev_msgs_py.drive
    import ibev_msgs_py.jit

    here = Path(__file__).resolve()
    sources = [here] + [Path(m.__file__) for m in (K, EK, CK, DQ, ibev_controller.kernels,
                                                    ibev_estimator.kernels, ibev_msgs_py.jit,
                                                    ibev_msgs_py.drive)]
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(set(sources)))).hexdigest()
    cache = here.parent / "__pycache__"
    stamp = cache / f"{here.stem}.kernels-sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        for f in cache.glob(f"{here.stem}.*.nb[ic]"):
            f.unlink()
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # no write access: numba then caches elsewhere or compiles each time
        pass


if K.HAVE_NUMBA:
    _drop_stale_cache()
_jit = jit


@_jit
def _chunk(k0, k1, model_id, torque_out, p, n_sub, x, work, sig, up,
           ref_v, ref_g, noise, rc,
           est_kind, Ad, Bd, cd, Ce, L, xh, ework, proj,
           F, G, H, h, Lr, Tinv, A11, A12, B1, c1, z2, w, rs, L2, C2, y2, innov,
           ctl_kind, Kx, Cc, x_op, Nx, x1, i_index, prm, ls, dq_v, dq_lim, eidx, eacc,
           st, trace, want_trace):
    """Steps k0 .. k1-1; every array argument is updated in place (see module docstring)."""
    n = xh.size
    dt = rc[RC_DT]
    s2o = rc[RC_S2O]
    nsd = rc[RC_NOISE_SD]
    for k in range(k0, k1):
        # ---- measure(k): signals at the held command of the previous step ----
        K.signals(model_id, x, up[0], up[1], p, sig)
        if torque_out:
            y = sig[K.Sig.T_M]
        else:
            y = x[K.S.OMEGA_M]
        if nsd > 0.0:
            y = y + nsd * noise[k - k0]
        speed = sig[K.Sig.SPEED]
        # the duty the drive applied over [t_{k-1}, t_k] (18), from the sample of step k
        u_a = math.nan
        if k > 0:
            u_a = K.applied_duty(sig[K.Sig.V_M], sig[K.Sig.V_B], rc[RC_KC])
        # ---- estimator update(y_k) ----
        if est_kind == EST_MEASURED_CURRENT:
            if k > 0:
                EK.linear_predict(xh, Ad, Bd, cd, u_a, ework)
            y2[0] = y
            y2[1] = x[K.S.I_M]
            EK.linear_update_multi(xh, L2, C2, y2, innov)
        elif est_kind == EST_APPLIED_LINEAR:
            if k > 0:
                EK.linear_predict(xh, Ad, Bd, cd, u_a, ework)
            EK.linear_update(xh, L, Ce, y)
        elif est_kind == EST_LINEAR:
            EK.linear_update(xh, L, Ce, y)
        elif est_kind == EST_REDUCED:
            EK.reduced_update(y, True, Lr, z2, w, rs)
            EK.reduced_estimate(Tinv, rs[EK.Reduced.Y_LAST], z2, xh)
        else:
            for i in range(n):
                xh[i] = x[proj[i]]
        if est_kind != EST_NONE:  # estimate after the update against the true state x_k
            DQ.estimation_error_add(xh, x, eidx, eacc)
        # ---- controller step(x_hat_k, r_k) ----
        v_ref = ref_v[k - k0]
        r = s2o * v_ref
        u_t = u_a if rc[RC_TRACK] != 0.0 else math.nan   # what the law is told was applied
        if ctl_kind == CTL_LQI:
            u = CK.lqi_step(xh, r, u_t, Kx, Cc, x_op, i_index, prm, ls)
        elif ctl_kind == CTL_LQI_FF:
            u = CK.lqi_ff_step(xh, r, u_t, Kx, Cc, x_op, Nx, x1, i_index, prm, ls)
        else:
            u = CK.pi_step(xh, r, Cc, i_index, prm, ls)
        sat = ls[CK.Law.SAT] != 0.0
        # ---- statistics and trace of step k (x_hat after update, before predict) ----
        err = abs(v_ref - speed) * 3.6
        st[ST_SQERR] += err * err
        if err > st[ST_MAXERR]:
            st[ST_MAXERR] = err
        if sat:
            st[ST_SATSTEPS] += 1.0
        side = K.limiter_side(up[0], sig)   # how the drive limited the previous command
        if side == K.Limit.CURRENT:
            st[ST_CURLIM] += 1.0
        elif side == K.Limit.POWER:
            st[ST_POWLIM] += 1.0
        elif side == K.Limit.SPEED:
            st[ST_SPDLIM] += 1.0
        elif side == K.Limit.REGEN:
            st[ST_REGENLIM] += 1.0
        dq_v[k - k0] = speed  # the drive-quality kernel takes the chunk after it
        dq_lim[k - k0] = 1.0 if K.at_full_load(up[0], sig, x[K.S.I_M], x[K.S.OMEGA_M], p) \
            else 0.0
        if want_trace:
            row = k - k0
            trace[row, 0] = k * dt
            trace[row, 1] = v_ref
            trace[row, 2] = speed
            trace[row, 3] = y
            trace[row, 4] = r
            trace[row, 5] = u
            trace[row, 6] = 1.0 if sat else 0.0
            trace[row, 7] = sig[K.Sig.V_B]
            trace[row, 8] = sig[K.Sig.I_B]
            trace[row, 9] = sig[K.Sig.SOC]
            trace[row, 10] = x[K.S.I_M]
            trace[row, 11] = u_a
            trace[row, 12] = side
            for i in range(n):
                trace[row, 13 + i] = xh[i]
        # ---- estimator predict(u_k) ----
        if est_kind == EST_LINEAR:
            EK.linear_predict(xh, Ad, Bd, cd, u, ework)
        elif est_kind == EST_REDUCED:
            EK.reduced_predict(u, F, G, H, h, A11, A12, B1, c1, z2, w, rs)
        # ---- plant step(u_k): t_k -> t_{k+1} ----
        uc = min(max(u, -1.0), 1.0)
        g = ref_g[k - k0]
        K.rk4_step_inplace(model_id, x, uc, g, dt, n_sub, p, work)
        up[0] = uc
        up[1] = g


def supports(setup: Setup) -> Optional[str]:
    """``None`` if the fast engine replays this setup exactly, else the reason it cannot."""
    est = setup.estimator
    if setup.scenario.estimator == "none":
        names = list(setup.plant.model.state_names)
        missing = [s for s in setup.lin.state_names if s not in names]
        if missing:
            return (f"estimator 'none' needs derived plant labels {missing} "
                    f"(Plant.state_as); the fast engine only maps plant states")
    elif est is not None and est.kind not in ("kalman", "kalman_im", "luenberger5",
                                              "luenberger4"):
        return f"estimator kind {est.kind!r} is not replayed by the fast engine"
    return None


def _f(a, shape=None):
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    return arr if shape is None else arr.reshape(shape)


def _arrays(setup: Setup):
    """Everything the compiled loop needs, read from the objects of ``setup`` (copies of
    their state, so a run leaves the objects as they were built)."""
    plant, est, ctl, lin = setup.plant, setup.estimator, setup.controller, setup.lin
    n = len(lin.state_names)
    rc = np.zeros(N_RC)
    rc[RC_DT] = plant.dt_s
    rc[RC_S2O] = setup.speed_to_output
    rc[RC_NOISE_SD] = math.sqrt(plant.noise.r_vv) if plant.noise.enabled else 0.0
    e1, e2 = np.zeros(1), np.zeros((1, 1))
    a = dict(Ad=e2, Bd=e1, cd=e1, Ce=e1, L=e1, F=e2, G=e1, H=e1, h=e1, Lr=e1,
             Tinv=e2, A11=0.0, A12=e1, B1=0.0, c1=0.0, z2=e1, w=e1, rs=np.zeros(EK.N_REDUCED),
             L2=e2, C2=e2, y2=np.zeros(2), innov=np.zeros(2))
    rc[RC_KC] = setup.params_plant.motor.k_c
    rc[RC_TRACK] = 1.0 if getattr(ctl, "tracks_applied_duty", False) else 0.0
    proj = np.zeros(n, dtype=np.int64)
    if est is None:
        est_kind = EST_NONE
        names = list(plant.model.state_names)
        proj[:] = [names.index(s) for s in lin.state_names]
        xh = np.zeros(n)
    elif getattr(est, "applied_input", False) and getattr(est, "measures_current", False):
        est_kind = EST_MEASURED_CURRENT
        a.update(Ad=_f(est.Ad), Bd=_f(est.Bd), cd=_f(est.cd), L2=_f(est.L2), C2=_f(est.C2))
        xh = _f(est.x).copy()
    elif est.kind in ("kalman", "luenberger5"):
        est_kind = (EST_APPLIED_LINEAR if getattr(est, "applied_input", False)
                    else EST_LINEAR)
        a.update(Ad=_f(est.Ad), Bd=_f(est.Bd), cd=_f(est.cd), Ce=_f(est.C), L=_f(est.L))
        xh = _f(est.x).copy()
    else:
        est_kind = EST_REDUCED
        a.update(F=_f(est.F), G=_f(est.G), H=_f(est.H), h=_f(est.h), Lr=_f(est.Lr),
                 Tinv=_f(est.Tinv), A11=float(est.A11), A12=_f(est.A12), B1=float(est.B1),
                 c1=float(est.c1), z2=_f(est.z2).copy(), w=_f(est.w).copy(),
                 rs=_f(est.rs).copy())
        xh = _f(est.x).copy()
    Nx, x1 = np.zeros(n), np.zeros(n)
    if setup.scenario.controller == "lqi":
        ctl_kind = CTL_LQI
        Kx, x_op = _f(ctl.K_x), _f(ctl.x_op)
    elif setup.scenario.controller == "lqi_ff":
        ctl_kind = CTL_LQI_FF
        Kx, x_op, Nx, x1 = _f(ctl.K_x), _f(ctl.x_op), _f(ctl.N_x), _f(ctl.x_1)
    else:
        ctl_kind = CTL_PI
        Kx, x_op = np.zeros(n), np.zeros(n)
    # reference and noise of one chunk at a time (run_setup fills them per chunk)
    size = max(1, min(CHUNK, setup.n_steps))
    noise = np.zeros(size if plant.noise.enabled else 1)
    return dict(model_id=int(plant.model_id),
                torque_out=plant.model.output_kind == "torque",
                p=_f(plant.p), n_sub=int(plant.n_sub), x=plant.kernel_state,
                work=np.empty((6, plant.kernel_state.size)), sig=np.empty(K.NSIG),
                up=np.zeros(2), ref_v=np.zeros(size), ref_g=np.zeros(size),
                noise=noise, rc=rc, est_kind=est_kind, xh=xh, ework=np.empty(n), proj=proj,
                ctl_kind=ctl_kind, Kx=Kx, Cc=_f(ctl.C), x_op=x_op, Nx=Nx, x1=x1,
                i_index=int(ctl.i_index),
                prm=_f(ctl.prm).copy(), ls=_f(ctl.st).copy(), **a)


_ORDER = ("model_id", "torque_out", "p", "n_sub", "x", "work", "sig", "up", "ref_v", "ref_g",
          "noise", "rc", "est_kind", "Ad", "Bd", "cd", "Ce", "L", "xh", "ework", "proj", "F",
          "G", "H", "h", "Lr", "Tinv", "A11", "A12", "B1", "c1", "z2", "w", "rs", "L2", "C2",
          "y2", "innov", "ctl_kind", "Kx", "Cc", "x_op", "Nx", "x1", "i_index", "prm", "ls")


def run_setup(setup: Setup, trace_path=None,
              progress: Optional[Callable[[int, int], None]] = None):
    """Run the fused loop on a built setup; returns ``(energy dict, RunStats, final x)``."""
    from ibev_energy.offline.trace import TraceWriter
    from ibev_plant.models import ENERGY_LABELS

    why = supports(setup)
    if why is not None:
        raise ValueError(f"fast engine: {why}")
    a = _arrays(setup)
    args = [a[k] for k in _ORDER]
    dqa, ee = drive_quality_of(setup), estimation_error_of(setup)
    dqa.rows = DQ.new_excursion_rows(CHUNK // 2 + 2)  # a chunk's excursions always fit
    size = min(CHUNK, max(setup.n_steps, 1))
    dq_v, dq_lim = np.zeros(size), np.zeros(size)
    no_band = np.zeros(1)
    if ee is None:
        eidx, eacc = np.full(a["xh"].size, -1, dtype=np.int64), np.zeros((a["xh"].size, 3))
    else:
        eidx, eacc = ee.index, ee.acc
    n = setup.n_steps
    cols = trace_columns(setup)
    st = np.zeros(N_ST)
    writer = TraceWriter(trace_path, cols) if trace_path else None
    trace = np.empty((min(CHUNK, n), len(cols)) if writer else (1, 1))
    x = a["x"]
    K.signals(a["model_id"], x, 0.0, 0.0, a["p"], a["sig"])
    soc_start = float(a["sig"][K.Sig.SOC])
    ref = setup.reference
    i_ref_v, i_ref_g, i_noise = (_ORDER.index(name) for name in ("ref_v", "ref_g", "noise"))
    rng = (np.random.default_rng(setup.plant.seed) if setup.plant.noise.enabled else None)
    try:
        for k0 in range(0, n, CHUNK):
            k1 = min(n, k0 + CHUNK)
            # O(CHUNK) memory: this chunk's reference, and its noise drawn in sequence from
            # one generator (the same stream as one draw per step in the reference engine)
            _, v_blk, g_blk, _ = ref.block(k0, k1)
            args[i_ref_v], args[i_ref_g] = _f(v_blk), _f(g_blk)
            if rng is not None:
                args[i_noise] = rng.standard_normal(k1 - k0)
            _chunk(k0, k1, *args, dq_v, dq_lim, eidx, eacc, st, trace, writer is not None)
            m = k1 - k0
            DQ.dq_run(dqa.state, dqa.rows, dq_v[:m], dq_lim[:m], args[i_ref_v][:m], no_band,
                      no_band, False)
            dqa.drain()
            if writer is not None:
                writer.write_rows(trace[: k1 - k0])
            if progress is not None:
                progress(k1, n)
    finally:
        if writer is not None:
            writer.close()
    K.signals(a["model_id"], x, a["up"][0], a["up"][1], a["p"], a["sig"])
    n_phys = setup.plant.n_phys
    energy = {lab: float(x[n_phys + i]) for i, lab in enumerate(ENERGY_LABELS)}
    if setup.plant.model.battery == "none":
        energy["J4"] = math.nan
    stats = RunStats(steps=n, sq_err_kmh2=float(st[ST_SQERR]), max_err_kmh=float(st[ST_MAXERR]),
                     saturated_steps=int(st[ST_SATSTEPS]),
                     current_limited_steps=int(st[ST_CURLIM]),
                     regen_limited_steps=int(st[ST_REGENLIM]),
                     power_limited_steps=int(st[ST_POWLIM]),
                     speed_limited_steps=int(st[ST_SPDLIM]), distance_m=energy["distance_m"],
                     soc_start=soc_start, soc_end=float(a["sig"][K.Sig.SOC]), dq=dqa, ee=ee)
    return energy, stats, x


def run_fast(scenario: Scenario, trace_path=None,
             progress: Optional[Callable[[int, int], None]] = None,
             setup_cache: bool = False) -> RunResult:
    """Build the scenario like the reference engine and run it with the fused loop.

    Falls back to the reference engine (report field ``engine`` says which ran) when
    numba is missing or :func:`supports` says the fast loop cannot replay the setup exactly.
    ``setup_cache``: take the set-up from :mod:`ibev_energy.offline.setup_cache`.
    """
    from ibev_energy.offline.reference_engine import reference_loop
    from ibev_energy.offline.setup_cache import timed_setup

    setup, wall, _ = timed_setup(scenario, setup_cache)
    # without numba the fused loop is plain Python, slower than the reference loop
    if not K.HAVE_NUMBA or supports(setup) is not None:
        t0 = time.perf_counter()
        stats = reference_loop(setup, trace_path, progress)
        energy = dict(setup.plant.energy)
        stats.distance_m = energy["distance_m"]
        engine = "reference"
    else:
        load_compiled(setup)  # off the clock: numba's cache load or compile, once a process
        t0 = time.perf_counter()
        energy, stats, _ = run_setup(setup, trace_path, progress)
        engine = "fast"
    wall += time.perf_counter() - t0
    return RunResult(report=make_report(setup, energy, stats, wall, engine), energy=energy,
                     setup=setup)


_LOADED = False


def load_compiled(setup: Optional[Setup] = None) -> None:
    """Compile or load (numba cache) the fused loop once per process, off the run's clock.

    A zero-step call with the argument types of a real run triggers numba's dispatch. A run
    passes its own ``setup``, so the specialisation it needs is the one loaded (setups of
    other estimators can differ in array layout); without one (a worker warming up before
    its first run) a flat-cycle setup is built for it.
    """
    global _LOADED
    if _LOADED or not K.HAVE_NUMBA:
        return
    if setup is None:
        setup = build(Scenario(model="IMK-1", cycle="flat", estimator="none"))
    a = _arrays(setup)
    n = a["xh"].size
    _chunk(0, 0, *[a[k] for k in _ORDER], np.zeros(1), np.zeros(1),
           np.full(n, -1, dtype=np.int64), np.zeros((n, 3)), np.zeros(N_ST), np.empty((1, 1)),
           False)
    dqa = drive_quality_of(setup)
    DQ.dq_run(dqa.state, dqa.rows, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1),
              np.zeros(1), False)
    _LOADED = True


def warm_up() -> float:
    """Compile (or load from the numba cache) the fused loop; returns the seconds it took."""
    t0 = time.perf_counter()
    run_fast(Scenario(model="IMK-1", cycle="flat", estimator="none"))
    return time.perf_counter() - t0
