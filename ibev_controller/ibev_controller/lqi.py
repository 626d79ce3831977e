"""LQI design (paper eqs. (28)-(33)) and the discrete LQI law with saturation and anti-windup.

Design
------
The augmented system (30) is ``x_z = [x_v, x_i]`` with ``x_i' = r - C x_v`` (29)::

    A_z = [[A, 0], [-C, 0]],  B_z = [[B], [0]],  u = -K_z x_z  (31)

and ``K_z = R_z^-1 B_z^T P_z`` from the continuous ARE (33), solved with
``control.lqr``.

Weights
-------
The paper's Q_z, R_z (:data:`PAPER_WEIGHTS`) were chosen on its own rescaled state
coordinates "so that they provide the similar vehicle speed time response"; applied to
our SI states they penalise the motor current (A^2) so much that IMK-1 reached only
~51 km/h in the 15 s flat profile. The default rule ``weights="normalised"`` applies
Q_z = I, R_z = 1 to Bryson-normalised coordinates (each quantity divided by the
magnitude that may cost as much as full duty: :func:`nominal_scales`), the same rule for
every model. ``"paper_raw"`` (the paper's numbers on the model's own coordinates; the
default for the printed matrices) and ``"paper_normalised"`` stay available.
:attr:`LqiDesign.weights`, :attr:`LqiDesign.scales` and ``to_dict()["weights"]`` say
what was used.

``K_z`` is ordered as the paper prints it: state gains, then the
integrator gain ``K_i`` (negative for a positive plant gain, as in the paper).

Pure-integrator states (SOC, extracted charge, absolute shaft angles) put an
uncontrollable mode at ``s = 0`` into ``(A_z, B_z)``, so (33) has no stabilising
solution (``theta_m + x_i`` is conserved when ``theta_m' = omega_m`` is the tracked
output). :func:`design_lqi` treats them explicitly:

* absolute angles: the rigid-body rotation ``v`` (``A v = 0``, ``C v = 0``) is removed by
  an orthonormal change of basis; the shaft twists stay in the design (dropping the angle
  *states* would drop the spring stiffness from the design model);
* SOC / extracted charge (they feed the EMF, so no exact elimination exists): dropped as
  states, zero gain; their slow effect acts as a disturbance the integrator rejects;
* then, while the PBH test still finds an uncontrollable mode with ``Re(s) >= 0``, the
  pure-integrator coordinate(s) whose removal clears it are dropped.

:attr:`LqiDesign.excluded` says what was removed and why.

Discrete law
------------
The law runs at the control period ``dt_s`` with a forward-Euler integrator
``x_i[k+1] = x_i[k] + dt_s (r - C x[k])``. Two choices (``law=``):

* ``"dlqr"`` (default): the gains minimise the sampled version of (32) on the exact ZOH
  model of the augmented system, ``sum_k (x_z^T Q_z x_z + R_z u^2) dt_s`` (discrete ARE).
  They tend to the continuous ``K_z`` as ``dt_s -> 0`` and give a stable sampled loop
  whatever the weights. This is needed here: on the physical (SI) linearized models the
  paper's weights put the current-loop pole at ~1e4-1e5 rad/s (B ~ 2e4 A/s per unit duty),
  far beyond 100 Hz, so sampling the continuous ``K_z`` is unstable (|z| up to ~700).
* ``"sampled"``: the continuous ``K_z`` applied sample-and-hold (fine for slow designs such
  as the printed SMK-1).

The continuous design (``K_z``, ``poles``) is always reported; :attr:`LqiDesign.K_x`,
:attr:`LqiDesign.K_i` are the gains of the law actually run, and
:attr:`LqiDesign.poles_discrete` its closed-loop eigenvalues on the ZOH design model.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
# scipy.linalg is imported where a design needs it: a cached set-up loads without it

from ibev_msgs_py.linear_model import LinearModel, rigid_directions, zoh

from ibev_controller import kernels
from ibev_controller.design_model import speed_twin

#: The paper's weights (Section V.A.2) per speed model, as (q on every model state,
#: q on the integrator, R_z). Printed as Q_z = diag(...) over the paper's own state count;
#: applied here to however many states the design model keeps.
PAPER_WEIGHTS: Dict[str, Tuple[float, float, float]] = {
    "SMK-1": (1.0, 1.0, 1000.0),    # Q_z = I3, R_z = 1000
    "SMK-2": (1.0, 100.0, 1000.0),  # Q_z = diag(I7, 100), R_z = 1000
    "IMK-1": (1.0, 1.0, 0.1),       # Q_z = I6, R_z = 0.1
    "IMK-2": (0.1, 10.0, 10.0),     # Q_z = diag(0.1 I5, 10), R_z = 10
    "IMK-3": (1.0, 10.0, 10.0),     # Q_z = diag(I10, 10), R_z = 10
    "IMK-4": (1.0, 10.0, 100.0),    # Q_z = diag(I10, 10), R_z = 100
}

#: Integrator weight of the torque designs (assumed: the paper prints no torque weights).
#: With the speed twin's q_int (1-100) the motor-current weight (A^2) dominates the torque
#: integral ((N*m*s)^2) and a 20 N*m step on the IMT/SMT plants had not settled after 9 s;
#: with 1e4 it settles (2 %) in 0.5 s on all of them (measured, see tests/test_closed_loop.py).
TORQUE_Q_INT = 1.0e4

#: Relative tolerance of the PBH controllability test (|w^H B| <= rtol |w| |B|): loose
#: enough to catch the nearly-uncontrollable theta_m + x_i mode of the printed SMK-2
#: (1.9e-7), whose tiny theta_m feedback (-8.58e-5) leaves the ARE ill-posed.
PBH_RTOL = 1e-6
#: Modes with real part above -STAB_TOL are treated as marginal/unstable.
STAB_TOL = 1e-9


def paper_weights(name: str, n_states: int) -> Tuple[np.ndarray, float, str]:
    """Default ``(q_diag over [states..., integrator], R_z, note)`` for model ``name``.

    Torque models (SMT/IMT) have no printed weights ("torque control can be done by the
    same method"); they use their speed twin's state weight and R_z with the integrator
    weight :data:`TORQUE_Q_INT` (assumed, reason there).
    """
    twin = speed_twin(name)
    if twin not in PAPER_WEIGHTS:
        raise ValueError(f"model: {name!r} has no paper weights; accepted "
                         f"{sorted(PAPER_WEIGHTS)} (or pass q_diag and r)")
    q_state, q_int, r = PAPER_WEIGHTS[twin]
    if twin != name:
        q_int = TORQUE_Q_INT
    q = np.concatenate([np.full(n_states, q_state), [q_int]])
    note = f"paper weights of {twin} (Section V.A.2): q_state={q_state}, q_int={q_int}, R_z={r}"
    if twin != name:
        note = (f"{name}: no printed weights; {twin}'s q_state={q_state} and R_z={r} with "
                f"q_int={q_int} (assumed: TORQUE_Q_INT, so a torque step settles in ~0.5 s)")
    return q, r, note


#: Weighting rules of :func:`design_lqi` (``weights=``); ``None`` picks one (see there).
WEIGHT_RULES = ("normalised", "paper_normalised", "paper_raw", "raw")

#: Bryson-style normalisation of the default rule ``"normalised"``. Each weighted quantity
#: is divided by the magnitude it may reach before it costs as much as full duty (u = 1):
#: Q_z = I and R_z = 1 on the normalised coordinates, the same for every model (the
#: paper's Q_z = I shape; its per-model numbers belong to its own rescaled coordinates,
#: which cannot be recovered, paper-consistency.md).
#: * tracked quantity (the output and the states it is made of): a tolerance band of
#:   TRACK_TOL_FRAC of its operating value (2 %: the settling band of the flat-profile
#:   criterion; assumed). In speed mode the shaft speeds (omega_*) are one physical
#:   quantity, the vehicle speed seen through fixed ratios, so they share one weight
#:   (1/n_speeds each: a flexible model is not penalised three times for one speed error);
#: * the integrator x_i = int (r - y) dt: the output tolerance times INTEGRATOR_TIME_S;
#: * any other state: its nominal magnitude (the largest value it should reach): motor
#:   and branch currents the drive's current limit I_NOMINAL_A, voltages the pack voltage
#:   V_NOMINAL_V, speeds their 60 km/h operating value, angles (twists) the motor speed
#:   scale times INTEGRATOR_TIME_S, temperatures their operating value, charge the
#:   capacity Q_NOMINAL_C, fractions 1;
#: * the duty: 1 (its limit).
TRACK_TOL_FRAC = 0.02
#: Time that normalises the integrator and the angles (assumed: one second, the SI unit the
#: paper's integrator is written in; it sets the integrator pole at about 1/s: measured
#: -1.04 rad/s on all six speed designs).
INTEGRATOR_TIME_S = 1.0
#: The same for the torque designs (assumed; the paper prints no torque weights): the
#: torque is an electrical quantity, and with the 1 s of the speed designs a 20 N*m step
#: on the IMT/SMT plants settled (2 %) in 3.9 s; with 0.1 s in 0.40-0.41 s on all six
#: (measured with tests/test_closed_loop.py's loop, true state).
TORQUE_INTEGRATOR_TIME_S = 0.1
#: Drive current limit of the reconstructed Molina set (ibev_plant data, motor.i_max_a;
#: kept here as data because controller cores do not import the plant).
I_NOMINAL_A = 700.0
#: Pack voltage (printed: 3 x 24 V or 6 x 12 V).
V_NOMINAL_V = 72.0
#: Pack charge (printed: 100 Ah).
Q_NOMINAL_C = 100.0 * 3600.0


def nominal_scales(state_names: Sequence[str], x_op: np.ndarray, C: np.ndarray,
                   mode: str, i_nominal_a: float = I_NOMINAL_A
                   ) -> Tuple[np.ndarray, float, List[str]]:
    """Normalising magnitudes of the rule ``"normalised"`` (see :data:`TRACK_TOL_FRAC`).

    Parameters
    ----------
    state_names : labels with unit suffixes (``_radps``, ``_a``, ``_v``, ``_rad``,
        ``_degc``, ``_c``, ``_frac``)
    x_op : (n,) operating point (the 60 km/h cruise of ``ibev_plant.linearize``)
    C : (n,) output row
    mode : ``"speed"`` or ``"torque"``
    i_nominal_a : current scale [A] (default the drive limit, :data:`I_NOMINAL_A`)

    Returns
    -------
    scales : (n,) magnitude of each state (its units)
    s_int : float, magnitude of the integrator (output units * s)
    why : list of str, one line per state and one for the integrator

    Raises
    ------
    ValueError
        If a magnitude would be zero (no operating point) or a label has no known unit.
    """
    n = len(state_names)
    x_op = np.asarray(x_op, dtype=float)
    C = np.asarray(C, dtype=float)
    tracked = [i for i in range(n) if C[i] != 0.0]
    speeds = [i for i, lab in enumerate(state_names) if lab.endswith("_radps")]
    if mode == "speed":
        tracked = sorted(set(tracked) | set(speeds))
    omega_m = next((abs(x_op[i]) for i in speeds), 0.0)
    t_int = INTEGRATOR_TIME_S if mode == "speed" else TORQUE_INTEGRATOR_TIME_S
    scales = np.zeros(n)
    why = []
    for i, lab in enumerate(state_names):
        if lab.endswith("_radps"):
            nom, what = abs(x_op[i]), "operating speed"
        elif lab.endswith("_a"):
            nom, what = float(i_nominal_a), "drive current limit"
        elif lab.endswith("_v"):
            nom, what = V_NOMINAL_V, "pack voltage"
        elif lab.endswith("_rad"):
            nom = omega_m * t_int * (TRACK_TOL_FRAC if mode == "speed" else 1.0)
            what = "motor speed scale x integrator time (uniform over the angles)"
        elif lab.endswith("_degc"):
            nom, what = abs(x_op[i]), "operating temperature"
        elif lab.endswith("_c"):
            nom, what = Q_NOMINAL_C, "pack capacity"
        elif lab.endswith("_frac"):
            nom, what = 1.0, "full range"
        else:
            raise ValueError(f"state_names: {lab!r} has no unit suffix the normalisation "
                             f"knows (_radps, _a, _v, _rad, _degc, _c, _frac); pass "
                             f"weights='raw' with q_diag and r")
        if i in tracked and not lab.endswith("_rad"):
            nom, what = TRACK_TOL_FRAC * nom, f"{TRACK_TOL_FRAC:g} x {what} (tracked)"
        if not (nom > 0 and np.isfinite(nom)):
            raise ValueError(f"x_op: {lab} scale {nom} from the operating point; the "
                             f"normalisation needs a non-zero operating point (or use "
                             f"weights='paper_raw')")
        scales[i] = nom
        why.append(f"{lab}: {nom:.6g} ({what})")
    y_tol = float(np.sum(np.abs(C) * scales))
    s_int = y_tol * t_int
    why.append(f"x_i: {s_int:.6g} (output tolerance {y_tol:.6g} x integrator time "
               f"{t_int:g} s)")
    return scales, s_int, why


def _share(state_names: Sequence[str], mode: str) -> np.ndarray:
    """Per-state share of the unit weight: the shaft speeds of a speed design share one."""
    w = np.ones(len(state_names))
    speeds = [i for i, lab in enumerate(state_names) if lab.endswith("_radps")]
    if mode == "speed" and speeds:
        w[speeds] = 1.0 / len(speeds)
    return w


def augment(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Augmented matrices of (30): ``A_z`` (n+1, n+1), ``B_z`` (n+1, 1)."""
    n = A.shape[0]
    A_z = np.zeros((n + 1, n + 1))
    A_z[:n, :n] = A
    A_z[n, :n] = -C
    B_z = np.zeros((n + 1, 1))
    B_z[:n, 0] = B
    return A_z, B_z


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, stab_tol: float = STAB_TOL,
                         rtol: float = PBH_RTOL) -> List[complex]:
    """Eigenvalues of A with ``Re >= -stab_tol`` that B cannot reach (PBH eigenvector test)."""
    import scipy.linalg
    B2 = B.reshape(A.shape[0], -1)
    w, vl = scipy.linalg.eig(A, left=True, right=False)
    out = []
    bnorm = np.linalg.norm(B2)
    for k, lam in enumerate(w):
        if lam.real < -stab_tol:
            continue
        v = vl[:, k]
        if np.linalg.norm(v.conj() @ B2) <= rtol * np.linalg.norm(v) * max(bnorm, 1e-300):
            out.append(complex(lam))
    return out




@dataclass(frozen=True)
class LqiDesign:
    """Result of :func:`design_lqi`; all arrays are plain float64 numpy.

    Attributes
    ----------
    model, mode, source : str
        Model name, ``"speed"``/``"torque"``, matrix source.
    state_names : tuple of str, length n
        Labels of the design model (the controller's ``x_hat`` uses them).
    kept : tuple of str, length m
        Labels of the design coordinates the ARE was solved on: physical state labels, or
        ``"twist[k](...)"`` for combinations of states (see ``basis``).
    basis : ndarray, shape (n, m)
        Orthonormal columns: design coordinates ``xi = basis^T x``. Identity columns for
        physical states; the complement of an eliminated rigid direction otherwise.
    excluded : tuple of (label, reason)
        States or directions given zero gain, with the reason.
    q_diag : ndarray, shape (m + 1,)
        Diagonal of Q_z actually used (design coordinates, then integrator).
    r : float
        R_z.
    K_z : ndarray, shape (m + 1,)
        Gain over the reduced augmented state ``[xi, x_i]``, ordered as in the paper.
    K_x : ndarray, shape (n,)
        State gain of the law that runs (``law``), over *all* design states (zero at
        excluded states and along eliminated directions).
    K_i : float
        Integrator gain of the law that runs.
    K_zd : ndarray, shape (m + 1,)
        The running law's gain over ``[xi, x_i]`` (``= K_z`` when ``law == "sampled"``).
    K_x_continuous : ndarray, shape (n,); K_i_continuous : float
        The continuous design mapped to the physical states (``K_i_continuous = K_z[-1]``).
    law : str
        ``"dlqr"`` or ``"sampled"``.
    C : ndarray, shape (n,)
        Output row of the tracked output (omega_m rad/s or T_m N*m).
    x_op : ndarray, shape (n,); u_op : float
        Operating point of the law ``u = u_op - K_x (x - x_op) - K_i x_i``.
    poles : ndarray (complex)
        Continuous closed-loop poles ``eig(A_z - B_z K_z)``.
    poles_discrete : ndarray (complex)
        Poles of the running law at ``dt_s`` on the ZOH model (inside |z| < 1).
    poles_sampled_continuous : ndarray (complex)
        Poles if the continuous ``K_z`` were sampled at ``dt_s`` (for the record).
    dt_s : float
    speed_to_output : float or None
        omega_m [rad/s] per vehicle speed [m/s].
    notes : tuple of str
        What was done (weights used, exclusions, changes from the paper).
    weights : str
        The weighting rule used (:data:`WEIGHT_RULES`).
    scales : tuple of str
        The normalising magnitude of every state and of the integrator, with its reason
        (empty for the raw rules).
    """

    model: str
    mode: str
    source: str
    state_names: Tuple[str, ...]
    kept: Tuple[str, ...]
    basis: np.ndarray
    excluded: Tuple[Tuple[str, str], ...]
    q_diag: np.ndarray
    r: float
    K_z: np.ndarray
    K_x: np.ndarray
    K_i: float
    K_zd: np.ndarray
    K_x_continuous: np.ndarray
    K_i_continuous: float
    law: str
    C: np.ndarray
    x_op: np.ndarray
    u_op: float
    poles: np.ndarray
    poles_discrete: np.ndarray
    poles_sampled_continuous: np.ndarray
    dt_s: float
    speed_to_output: Optional[float] = None
    notes: Tuple[str, ...] = field(default_factory=tuple)
    weights: str = "raw"
    scales: Tuple[str, ...] = ()

    def reduce(self, A: np.ndarray, B: np.ndarray):
        """``(basis^T A basis, basis^T B, C basis)``: a model in the design coordinates."""
        T = self.basis
        return T.T @ np.asarray(A, float) @ T, T.T @ np.asarray(B, float).reshape(-1), self.C @ T

    def to_dict(self) -> Dict[str, Any]:
        """JSON-friendly summary (used by ``ibev-design --json``)."""
        def cplx(p):
            return [[float(np.real(z)), float(np.imag(z))] for z in p]
        return {
            "model": self.model, "mode": self.mode, "source": self.source,
            "state_names": list(self.state_names),
            "kept_states": list(self.kept),
            "excluded": [{"state": s, "reason": why} for s, why in self.excluded],
            "q_diag": [float(v) for v in self.q_diag], "r": float(self.r),
            "K_z": [float(v) for v in self.K_z],
            "K_x_continuous": [float(v) for v in self.K_x_continuous],
            "K_i_continuous": float(self.K_i_continuous),
            "integrator_identity": {"abs_K_i_continuous": abs(float(self.K_i_continuous)),
                                    "sqrt_q_i_over_r": float(np.sqrt(self.q_diag[-1] / self.r))},
            "law": self.law,
            "K_zd": [float(v) for v in self.K_zd],
            "K_x": [float(v) for v in self.K_x], "K_i": float(self.K_i),
            "x_op": [float(v) for v in self.x_op], "u_op": float(self.u_op),
            "poles_continuous": cplx(self.poles),
            "poles_discrete": cplx(self.poles_discrete),
            "max_abs_pole_discrete": float(np.max(np.abs(self.poles_discrete))),
            "max_abs_pole_if_continuous_K_z_sampled":
                float(np.max(np.abs(self.poles_sampled_continuous))),
            "dt_s": float(self.dt_s),
            "speed_to_output": self.speed_to_output,
            "notes": list(self.notes),
            "weights": {"rule": self.weights, "scales": list(self.scales),
                        "track_tol_frac": TRACK_TOL_FRAC,
                        "integrator_time_s": INTEGRATOR_TIME_S if self.mode == "speed"
                        else TORQUE_INTEGRATOR_TIME_S} if self.scales else
                       {"rule": self.weights},
        }


def _solve_lqr(A_z: np.ndarray, B_z: np.ndarray, Q: np.ndarray, r: float) -> np.ndarray:
    import scipy.linalg
    P = scipy.linalg.solve_continuous_are(A_z, B_z, Q, np.array([[r]]))
    return (B_z.T @ P / r).reshape(-1)


def design_basis(names: Sequence[str], N: np.ndarray) -> Tuple[np.ndarray, List[str]]:
    """Orthonormal basis (n, n-k) of the complement of ``N``, physical where possible.

    States outside the support of ``N`` keep their unit vector and label; inside the
    support the complement of ``N`` is labelled ``twist[i](labels...)``.
    """
    import scipy.linalg
    n = len(names)
    if N.shape[1] == 0:
        return np.eye(n), list(names)
    support = [i for i in range(n) if np.max(np.abs(N[i])) > 0.0]
    cols, labels = [], []
    for i in range(n):
        if i not in support:
            e = np.zeros(n)
            e[i] = 1.0
            cols.append(e)
            labels.append(names[i])
    block = scipy.linalg.null_space(N[support].T)           # (|S|, |S| - k)
    tag = ",".join(names[i] for i in support)
    for k in range(block.shape[1]):
        e = np.zeros(n)
        e[support] = block[:, k]
        cols.append(e)
        labels.append(f"twist[{k}]({tag})")
    return np.column_stack(cols), labels


def _paper_twin(name: str) -> str:
    twin = speed_twin(name)
    if twin not in PAPER_WEIGHTS:
        raise ValueError(f"model: {name!r} has no paper weights; accepted "
                         f"{sorted(PAPER_WEIGHTS)} (or pass q_diag and r)")
    return twin


def _q_over_kept(q_diag: Sequence[float], basis: np.ndarray, n: int, m: int,
                 kept_labels: Sequence[str]) -> np.ndarray:
    """Q_z diagonal over the design coordinates + integrator from ``m + 1`` entries (as
    is) or ``n + 1`` entries over all states (``basis^T diag basis``, must stay diagonal)."""
    q = np.asarray(q_diag, dtype=float).reshape(-1)
    if q.size == n + 1 and m != n:
        Qx = basis.T @ np.diag(q[:n]) @ basis
        if np.max(np.abs(Qx - np.diag(np.diag(Qx)))) > 1e-9 * max(np.max(np.abs(Qx)), 1e-300):
            raise ValueError("q_diag: weights over combined states must be uniform "
                             "(give m + 1 entries over the design coordinates instead)")
        q = np.concatenate([np.diag(Qx), q[-1:]])
    if q.size != m + 1:
        raise ValueError(f"q_diag: {q.size} entries, accepted {m + 1} (design coordinates "
                         f"{list(kept_labels)} + integrator) or {n + 1} (all states + "
                         f"integrator)")
    return q


def design_lqi(lin: Any, q_diag: Optional[Sequence[float]] = None, r: Optional[float] = None,
               dt_s: float = 0.01, model: Optional[str] = None, law: str = "dlqr",
               weights: Optional[str] = None, q_int: Optional[float] = None) -> LqiDesign:
    """Design the LQI of (30)-(33) on a linear model.

    Steps: (1) eliminate exact rigid directions ``A v = 0, C v = 0`` by a change of basis
    (:func:`rigid_directions`); (2) drop producer-flagged pure integrators not handled by
    (1); (3) while the PBH test finds an uncontrollable mode with ``Re >= 0`` in the
    augmented system, drop the pure-integrator coordinate(s) (``A[j,j] ~ 0``, unmeasured)
    whose removal clears it; (4) solve (33) on what is left. ``K_x = basis @ K_z[:m]``.

    Parameters
    ----------
    lin : LinearModel, dict or object
        Read by :meth:`ibev_msgs_py.linear_model.LinearModel.coerce` (an operating point
        that is not stated is the origin).
    q_diag : sequence of float, optional
        Diagonal of Q_z over the design coordinates plus the integrator (length m+1), or
        over all physical states plus the integrator (length n+1: ``Q = basis^T diag basis``;
        must then be uniform over any combined states), in the coordinates of the rule
        (model units for ``raw``/``paper_raw``; normalised, length n+1, otherwise).
    r : float, optional
        R_z > 0 (the duty's normalising scale is 1, so R_z is the same in both).
    weights : str, optional
        One of :data:`WEIGHT_RULES`:

        * ``"normalised"``: Q_z = I, R_z = 1 on Bryson-normalised coordinates
          (:func:`nominal_scales`, :data:`TRACK_TOL_FRAC`), the same rule for every model;
        * ``"paper_normalised"``: the paper's per-model numbers (:data:`PAPER_WEIGHTS`) on
          the same normalised coordinates (kept for comparison: on our coordinates they do
          not give the similar responses the paper chose them for);
        * ``"paper_raw"``: the paper's numbers applied to the model's own (SI) coordinates
          (the paper's gain comparison on its printed matrices);
        * ``"raw"``: ``q_diag``/``r`` as given, in model units.

        ``None`` (default): ``raw`` when ``q_diag`` or ``r`` is given; ``paper_raw`` for
        printed matrices (``source == "paper"``) or a model without an operating point;
        ``normalised`` otherwise (the physical linearizations).
    dt_s : float
        Control period for the sampled law and its pole check, > 0.
    model : str, optional
        Model name, overriding the one on ``lin`` (selects the paper weights).
    law : str
        ``"dlqr"`` (default) or ``"sampled"``; see the module docstring.
    q_int : float, optional
        Weight of the integrator state in Q_z, > 0, replacing the rule's (its last entry:
        1 under the normalised rules; in model units under ``raw``/``paper_raw``). With
        ``r`` it moves a design along the rule: more ``q_int``, faster integral action;
        more ``r``, a gentler duty.

    Returns
    -------
    LqiDesign

    Raises
    ------
    ValueError
        On bad weights, or if an unstable/marginal uncontrollable mode remains.
    """
    dm = LinearModel.coerce(lin, model=model)
    if not (dt_s > 0 and np.isfinite(dt_s)):
        raise ValueError(f"dt_s: {dt_s} s, accepted > 0")
    if law not in ("dlqr", "sampled"):
        raise ValueError(f"law: {law!r}, accepted 'dlqr' or 'sampled'")
    red = _reduce(dm)
    basis = red.T[:, red.kept]
    kept_labels = tuple(red.labels[j] for j in red.kept)
    rule, q, r, notes, scale_info = _weights(dm, basis, kept_labels, q_diag, r, weights,
                                             q_int)
    A_z, B_z = red.augmented(red.kept)
    try:
        K_z = _solve_lqr(A_z, B_z, np.diag(q), r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"model {dm.model!r}: ARE (33) failed on the design coordinates "
                         f"{list(kept_labels)}: {exc}") from exc
    poles = np.linalg.eigvals(A_z - B_z @ K_z[None, :])
    K_zd, poles_d, poles_sc = _sampled_law(dm, red, K_z, q, r, dt_s, law, notes)
    m = len(red.kept)
    if red.excluded:
        notes.append("ARE solved on the stabilisable part; excluded states/directions get "
                     "zero gain: " + "; ".join(s for s, _ in red.excluded))
    return LqiDesign(
        model=dm.model, mode=dm.output_kind, source=dm.source, state_names=dm.state_names,
        kept=kept_labels, basis=basis, excluded=tuple(red.excluded), q_diag=q, r=r, K_z=K_z,
        K_x=basis @ K_zd[:m], K_i=float(K_zd[m]), K_zd=K_zd,
        K_x_continuous=basis @ K_z[:m], K_i_continuous=float(K_z[m]), law=law,
        C=dm.C.copy(), x_op=dm.x_op.copy(), u_op=dm.u_op, poles=poles,
        poles_discrete=poles_d, poles_sampled_continuous=poles_sc, dt_s=float(dt_s),
        speed_to_output=(float(dm.speed_to_output) if np.isfinite(dm.speed_to_output)
                         else None),
        notes=tuple(notes) + dm.notes, weights=rule, scales=tuple(scale_info))


@dataclass(frozen=True)
class _Reduction:
    """Design coordinates of a model: basis ``T`` (physical where possible), its labels,
    the model in it (``At``, ``Bt``, ``Ct``), the kept coordinates and why the others went."""

    T: np.ndarray
    labels: List[str]
    At: np.ndarray
    Bt: np.ndarray
    Ct: np.ndarray
    kept: List[int]
    excluded: List[Tuple[str, str]]

    def augmented(self, idx: Sequence[int]) -> Tuple[np.ndarray, np.ndarray]:
        """The LQI-augmented (A_z, B_z) of coordinates ``idx`` plus the integrator."""
        return augment(self.At[np.ix_(idx, idx)], self.Bt[idx], self.Ct[idx])


def _reduce(dm: LinearModel) -> _Reduction:
    """Steps (1)-(3) of :func:`design_lqi`: rigid directions out by a change of basis, the
    producer's flagged integrators out, then pure integrators that leave an uncontrollable
    mode with ``Re >= 0`` in the augmented system."""
    n = dm.n_states
    excluded: List[Tuple[str, str]] = []
    N = rigid_directions(dm.A, dm.C)
    T, labels = design_basis(dm.state_names, N)
    for k in range(N.shape[1]):
        combo = {dm.state_names[i]: round(float(N[i, k]), 6) for i in range(n)
                 if N[i, k] != 0.0}
        excluded.append((f"rigid[{k}]{combo}",
                         "rigid-body direction: A v = 0 and C v = 0 (moves no other state and "
                         "not the output; with the speed integrator it forms an uncontrollable "
                         "mode at s = 0); eliminated exactly by a change of basis"))
    red = _Reduction(T, labels, T.T @ dm.A @ T, T.T @ dm.B, dm.C @ T,
                     list(range(T.shape[1])), excluded)
    kept, At, Ct = red.kept, red.At, red.Ct
    for label in dm.excluded:
        if label in labels:
            j = labels.index(label)
            kept.remove(j)
            excluded.append((label, "flagged by the model producer as a pure integrator "
                                    "(uncontrollable mode at s = 0 in the LQI-augmented "
                                    "system); dropped, zero gain"))
        # flagged labels inside a rigid direction are handled by the change of basis

    a_scale = max(np.max(np.abs(At)), 1e-300)
    c_scale = max(np.max(np.abs(Ct)), 1e-300)
    while True:
        bad = uncontrollable_modes(*red.augmented(kept))
        if not bad:
            return red
        cands = [j for j in kept
                 if abs(At[j, j]) <= 1e-9 * a_scale and abs(Ct[j]) <= 1e-12 * c_scale]
        best, best_left = None, len(bad)
        # smallest set of candidates (singles, then pairs) that clears most of the modes;
        # a pair is needed when two integrators share one uncontrollable combination
        for size in (1, 2):
            for combo in itertools.combinations(cands, size):
                trial = [k for k in kept if k not in combo]
                left = len(uncontrollable_modes(*red.augmented(trial)))
                if left < best_left:
                    best, best_left = combo, left
            if best is not None:
                break
        if best is None:
            raise ValueError(
                f"model {dm.model!r}: uncontrollable modes {bad} with Re >= 0 remain and no "
                f"pure-integrator state (A[j,j] = 0, not measured) removes them; the LQI "
                f"problem (33) has no stabilising solution")
        for j in best:
            kept.remove(j)
            others = [labels[k] for k in best if k != j]
            excluded.append((labels[j],
                             f"pure integrator (A[j,j] = 0); removing it"
                             f"{' with ' + ', '.join(others) if others else ''} clears "
                             f"{len(bad) - best_left} uncontrollable mode(s) of the augmented "
                             f"system at s = {[round(z.real, 9) for z in bad]}; zero gain"))


def default_weight_rule(lin: Any, model: Optional[str] = None) -> str:
    """The rule :func:`design_lqi` takes for ``lin`` when given no weights: ``paper_raw``
    for printed matrices or a model without an operating point, else ``normalised``."""
    dm = LinearModel.coerce(lin, model=model)
    if dm.source == "paper" or not np.any(dm.x_op != 0.0):
        return "paper_raw"      # printed / hand-made models: no nominal magnitudes
    return "normalised"


def _weights(dm: LinearModel, basis: np.ndarray, kept_labels: Sequence[str],
             q_diag: Optional[Sequence[float]], r: Optional[float],
             weights: Optional[str], q_int: Optional[float] = None
             ) -> Tuple[str, np.ndarray, float, List[str], List[str]]:
    """The weight rule of :func:`design_lqi` applied: ``(rule, Q_z diagonal over the kept
    coordinates + integrator, R_z, notes, scale notes)``; ``q_int`` replaces the rule's
    integrator weight (in the rule's coordinates)."""
    n, m = dm.n_states, len(kept_labels)
    notes: List[str] = []
    if q_int is not None and not (float(q_int) > 0.0 and np.isfinite(float(q_int))):
        raise ValueError(f"q_int: {q_int}, accepted a finite weight > 0")
    rule = weights
    if rule is None:
        rule = "raw" if q_diag is not None or r is not None else default_weight_rule(dm)
    if rule not in WEIGHT_RULES:
        raise ValueError(f"weights: {rule!r}, accepted {list(WEIGHT_RULES)}")
    scale_info: List[str] = []
    if rule in ("paper_raw", "raw"):
        if q_diag is None or r is None:
            q_def, r_def, wnote = paper_weights(dm.model, m)
        if q_diag is None:
            q = q_def
            notes.append(wnote if r is None else wnote.split(", R_z")[0] + f"; R_z = {r} given")
        else:
            q = _q_over_kept(q_diag, basis, n, m, kept_labels)
            notes.append("q_diag given by the caller (model units)")
        if r is None:
            r = r_def
        if q_int is not None:
            q = np.asarray(q, dtype=float).copy()
            q[-1] = float(q_int)
            notes.append(f"q_int = {float(q_int):g} given (model units)")
        notes.append(f"weights rule {rule!r}: Q_z, R_z applied to the model's own (SI) "
                     f"coordinates")
    else:
        scales, s_int, scale_info = nominal_scales(dm.state_names, dm.x_op, dm.C,
                                                   dm.output_kind)
        if rule == "normalised":
            q_norm = np.concatenate([_share(dm.state_names, dm.output_kind), [1.0]])
            r_norm = 1.0
            wnote = (f"weights rule 'normalised': Q_z = I, R_z = 1 on Bryson-normalised "
                     f"coordinates (tracked output band {TRACK_TOL_FRAC:g}, integrator time "
                     f"{INTEGRATOR_TIME_S:g} s, shaft speeds share one weight)")
        else:
            q_state, q_int, r_norm = PAPER_WEIGHTS[_paper_twin(dm.model)]
            if speed_twin(dm.model) != dm.model:
                q_int = 1.0     # no printed torque weights; TORQUE_Q_INT is for raw SI
            q_norm = np.concatenate([np.full(n, q_state), [q_int]])
            wnote = (f"weights rule 'paper_normalised': the paper's Q_z, R_z of "
                     f"{_paper_twin(dm.model)} on Bryson-normalised coordinates")
        if q_diag is not None:
            q_norm = np.asarray(q_diag, dtype=float).reshape(-1)
            if q_norm.size != n + 1:
                raise ValueError(f"q_diag: {q_norm.size} entries, accepted {n + 1} (all "
                                 f"states + integrator) with weights={rule!r}")
            wnote += "; q_diag given by the caller (normalised coordinates)"
        if r is not None:
            r_norm = float(r)
            wnote += f"; R_z = {r_norm} given (normalised: duty scale 1)"
        if q_int is not None:
            q_norm = np.array(q_norm, dtype=float)
            q_norm[n] = float(q_int)
            wnote += f"; q_int = {float(q_int):g} given (normalised)"
        q_phys = np.concatenate([q_norm[:n] / scales ** 2, [q_norm[n] / s_int ** 2]])
        q = _q_over_kept(q_phys, basis, n, m, kept_labels)
        r = float(r_norm)       # the duty's scale is 1: R_z is the same in SI
        notes.append(wnote)
    r = float(r)
    if not (r > 0 and np.isfinite(r)):
        raise ValueError(f"r: {r}, accepted R_z > 0")
    if np.any(q < 0) or not np.all(np.isfinite(q)):
        raise ValueError(f"q_diag: {q.tolist()}, accepted finite entries >= 0")
    return rule, q, r, notes, scale_info


def _sampled_law(dm: LinearModel, red: _Reduction, K_z: np.ndarray, q: np.ndarray, r: float,
                 dt_s: float, law: str, notes: List[str]
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step (4) at ``dt_s``: the law's gains ``K_zd`` (discrete LQR, or the continuous
    ``K_z`` sampled), its closed-loop poles and those of the sampled ``K_z``; warnings go
    to ``notes``."""
    import scipy.linalg
    kept, m = red.kept, len(red.kept)
    # ZOH model of the augmented system at dt_s, integrator by forward Euler:
    # x+ = Ad x + Bd u, xi+ = xi + dt (r - C x)
    Ad, Bd, _ = zoh(red.At[np.ix_(kept, kept)], red.Bt[kept], np.zeros(m), dt_s)
    Phi_z = np.zeros((m + 1, m + 1))
    Phi_z[:m, :m] = Ad
    Phi_z[m, :m] = -dt_s * red.Ct[kept]
    Phi_z[m, m] = 1.0
    Gam_z = np.concatenate([Bd, [0.0]]).reshape(-1, 1)

    def loop_poles(K):
        return np.linalg.eigvals(Phi_z - Gam_z @ K.reshape(1, -1))

    poles_sc = loop_poles(K_z)
    if law == "dlqr":
        try:
            Pd = scipy.linalg.solve_discrete_are(Phi_z, Gam_z, np.diag(q) * dt_s,
                                                 np.array([[r * dt_s]]))
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"model {dm.model!r}: discrete ARE failed at dt_s = {dt_s}: "
                             f"{exc}") from exc
        K_zd = np.linalg.solve(r * dt_s + Gam_z.T @ Pd @ Gam_z, Gam_z.T @ Pd @ Phi_z).reshape(-1)
        if np.max(np.abs(poles_sc)) >= 1.0:
            notes.append(f"discrete LQR law: sampling the continuous K_z at dt_s = {dt_s} s "
                         f"would be unstable (max |z| = {np.max(np.abs(poles_sc)):.3g}); the "
                         f"weights are the paper's, the law minimises their sampled cost")
    else:
        K_zd = K_z.copy()
    poles_d = loop_poles(K_zd)
    if np.max(np.abs(poles_d)) >= 1.0:
        notes.append(f"WARNING: the {law} law at dt_s = {dt_s} s is unstable on the "
                     f"design model (max |z| = {np.max(np.abs(poles_d)):.4f})")
    return K_zd, poles_d, poles_sc


#: Tracking time constant of the back-calculation anti-windup of ``lqi`` and ``lqi_ff``, s: per step the
#: integrator takes ``dt_s / TRACKING_TIME_S`` of the gap between command and applied duty.
#: While the drive limits, the command then stays above the applied duty by about
#: ``K_i e TRACKING_TIME_S``, which covers the steps of the feedforward where the governor
#: hands over from the model's bound to the vehicle's; a one-step tracking (``dt_s``) left the
#: command on the limit's edge, and such a step dropped the current under the limit.
#: Chosen 0.1 s on ``lqi_ff``; every drive-quality target held from 0.05 s to 1 s, while at
#: 0.04 s the flat run's current left the limit at 2.2 s (docs/control_laws.md). The
#: paper's law uses the same constant (not tuned on it).
TRACKING_TIME_S = 0.1


class LqiController(kernels.LawState):
    """The paper's discrete LQI law (no feedforward) with saturation, back-calculation
    anti-windup on the applied duty, and a bumpless start.

    Per call of :meth:`step` (``x_hat`` shape (n,), reference ``r`` in output units, ``u_a``
    the duty the drive applied for the last command, NaN if not known), the kernel
    :func:`ibev_controller.kernels.lqi_step` (which the fused loop calls too) does::

        dx = x_hat - x_op                     # elementwise, float64
        e  = r - float(np.dot(C, x_hat))      # tracking error
        if not started:                       # first call: u starts at u_start (0)
            if bumpless: xi = (u_op - float(np.dot(K_x, dx)) - u_start) / K_i  (K_i != 0)
            started = True
        elif u_a is not NaN:                  # track what the actuator did with v_last
            u_last = min(max(v_last, u_min), u_max)
            limited = v_last > 0 and u_a < u_last      # the drive gave less than asked
            gap = v_last - u_a if limited else v_last - u_last
            xi += k_b * gap / K_i             # k_b = min(1, dt_s / tracking_time_s)
        v  = u_op - float(np.dot(K_x, dx)) - K_i * xi    # unsaturated command
        (on that first call v = u_start exactly, not its round-off)
        u  = min(max(v, u_min), u_max)
        saturated = (u != v)
        # conditional integration: freeze xi while saturated, unless the error drives
        # v back into [u_min, u_max] (the derivative of v w.r.t. time is -K_i * e)
        # (while the drive limits, the tracking alone bounds xi: no freeze at the clip)
        ok = limited or (not saturated) or (v > u_max and K_i * e > 0) or (v < u_min and K_i * e < 0)
        # without the applied duty (u_a NaN) and with i_limits_a: freeze while the
        # estimated current is at a trip and the integrator pushes further into it
        if u_a is NaN and i_limits_a is not None:
            i = x_hat[i_index]
            if i >= i_hi_trip and -K_i * e > 0: ok = False
            if i <= i_lo_trip and -K_i * e < 0: ok = False
        if ok:
            xi = xi + dt_s * e
        v_last = v
        return u

    with ``i_hi_trip = i_max - margin * |i_max|``, ``i_lo_trip = i_min + margin * |i_min|``.

    Parameters
    ----------
    design : LqiDesign
    u_min, u_max : float
        Duty limits (default [-1, 1]: ``V_m = K_c V_b u_c`` with |u_c| <= 1).
    dt_s : float, optional
        Control period (default: the design's).
    bumpless : bool
        Initialise the integrator on the first step so that ``u`` starts at ``u_start``.
    u_start : float
        Command of the first step when ``bumpless`` (0: standstill, motor off).
    i_limits_a : (float, float), optional
        ``(i_min, i_max)`` of the drive's motor-current limiter (A; ``i_min <= 0``), for
        callers that cannot give the applied duty: only on a step whose ``u_applied`` is
        NaN does the estimated current at a trip stop the integration (the engines and the
        node give ``u_a`` and build the law without it). The duty limits are not the only
        actuator limit: the ibev drive clips the applied voltage to keep the motor current
        in range, so a long current-limited acceleration (0-60 km/h needs ~700 A) winds the
        integrator up without either. ``i_min = -inf`` disables the lower condition: the
        ibev plant's friction brake supplies the braking the regen limit cannot, so freezing
        there would stop the law asking for the brake.
    i_state : str
        Label of the motor-current state in ``design.state_names`` (default ``i_m_a``).
    i_margin_frac : float
        Trip margin of the current condition (default 2 % of the limit).
    tracking_time_s : float
        Tracking time constant of the anti-windup on the applied duty
        (:data:`TRACKING_TIME_S`), s; ``k_b = min(1, dt_s / tracking_time_s)`` per step.
    """

    #: :meth:`step` takes the applied duty of the last command (the engines and the
    #: controller node hand it ``u_a`` of the drive's sample)
    tracks_applied_duty = True

    def __init__(self, design: LqiDesign, u_min: float = -1.0, u_max: float = 1.0,
                 dt_s: Optional[float] = None, bumpless: bool = True, u_start: float = 0.0,
                 i_limits_a: Optional[Tuple[float, float]] = None, i_state: str = "i_m_a",
                 i_margin_frac: float = 0.02, tracking_time_s: float = TRACKING_TIME_S):
        if not u_min < u_max:
            raise ValueError(f"u_min, u_max: [{u_min}, {u_max}], accepted u_min < u_max")
        dt = design.dt_s if dt_s is None else float(dt_s)
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"dt_s: {dt_s} s, accepted > 0")
        if not u_min <= u_start <= u_max:
            raise ValueError(f"u_start: {u_start}, accepted [{u_min}, {u_max}]")
        if not (tracking_time_s > 0 and math.isfinite(tracking_time_s)):
            raise ValueError(f"tracking_time_s: {tracking_time_s} s, accepted a finite time > 0")
        self.design = design
        self.K_x = np.asarray(design.K_x, dtype=float)
        self.K_i = float(design.K_i)
        self.C = np.asarray(design.C, dtype=float)
        self.x_op = np.asarray(design.x_op, dtype=float)
        self.u_op = float(design.u_op)
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.dt_s = dt
        self.bumpless = bool(bumpless)
        self.u_start = float(u_start)
        self.i_limits_a = None
        self.i_index = -1
        self.i_hi_trip, self.i_lo_trip = np.inf, -np.inf
        if i_limits_a is not None:
            i_min, i_max = (float(v) for v in i_limits_a)
            if not (i_min <= 0.0 < i_max):
                raise ValueError(f"i_limits_a: ({i_min}, {i_max}), accepted i_min <= 0 < i_max")
            if not 0.0 <= i_margin_frac < 1.0:
                raise ValueError(f"i_margin_frac: {i_margin_frac}, accepted [0, 1)")
            if i_state not in design.state_names:
                raise ValueError(f"i_state: {i_state!r} not in {list(design.state_names)}")
            self.i_limits_a = (i_min, i_max)
            self.i_index = list(design.state_names).index(i_state)
            self.i_hi_trip = i_max - i_margin_frac * abs(i_max)
            # i_min = -inf: no lower condition (e.g. a friction brake takes over below it)
            self.i_lo_trip = (i_min + i_margin_frac * abs(i_min)
                              if -np.inf < i_min < 0 else -np.inf)
        #: constants of :func:`ibev_controller.kernels.lqi_step` (the law itself lives there)
        self.prm = np.zeros(kernels.N_LQI)
        Q = kernels.Lqi
        self.k_b = min(1.0, dt / float(tracking_time_s))
        self.prm[[Q.U_OP, Q.K_I, Q.U_MIN, Q.U_MAX, Q.DT, Q.I_HI, Q.I_LO, Q.BUMPLESS,
                  Q.U_START, Q.K_B]] = (self.u_op, self.K_i, self.u_min, self.u_max, self.dt_s,
                                        self.i_hi_trip, self.i_lo_trip,
                                        1.0 if self.bumpless else 0.0, self.u_start, self.k_b)
        self.K_x = np.ascontiguousarray(self.K_x)
        self.C = np.ascontiguousarray(self.C)
        self.x_op = np.ascontiguousarray(self.x_op)
        self.st = kernels.new_state()
        self.reset()

    def reference_from_speed(self, speed_mps: float) -> float:
        """Output-unit reference (omega_m rad/s) for a vehicle speed (speed mode only)."""
        if self.design.speed_to_output is None:
            raise ValueError("speed_to_output: unknown for this design")
        return self.design.speed_to_output * float(speed_mps)

    def step(self, x_hat: np.ndarray, r: float, u_applied: float = math.nan) -> float:
        """One control period; ``u_applied``: the duty the drive applied for the last
        command (NaN: not known, no tracking). Returns the duty ``u_c``; see the class
        docstring."""
        x_hat = np.ascontiguousarray(x_hat, dtype=float)
        return float(kernels.lqi_step(x_hat, float(r), float(u_applied), self.K_x, self.C,
                                      self.x_op, self.i_index, self.prm, self.st))


@dataclass(frozen=True)
class FeedforwardGains:
    """Reference feedforward of a design (deviation form, full state, shape (n,)).

    A constant output reference ``r`` is held by ``x = x_op + N_x (r - r_op)``,
    ``u = u_op + N_u (r - r_op)``; a ramp adds ``x_1 rdot`` and ``u_1 rdot`` (the state and duty
    that make the linear model's state follow ``N_x rdot``, with ``C x_1 = 0``).
    """

    N_x: np.ndarray
    N_u: float
    x_1: np.ndarray
    u_1: float
    r_op: float


def feedforward_gains(design: LqiDesign, lin: LinearModel) -> FeedforwardGains:
    """:class:`FeedforwardGains` of ``design`` on its model ``lin``, solved in the design's
    own coordinates (``design.basis``: rigid rotations and pure integrators left out, whose
    steady state is no equilibrium)."""
    lin = LinearModel.coerce(lin)
    T = design.basis
    A, B, C = T.T @ lin.A @ T, T.T @ lin.B, design.C @ T
    m = A.shape[0]
    M = np.zeros((m + 1, m + 1))
    M[:m, :m], M[:m, m], M[m, :m] = A, B, C
    try:
        s0 = np.linalg.solve(M, np.r_[np.zeros(m), 1.0])
        s1 = np.linalg.solve(M, np.r_[s0[:m], 0.0])
    except np.linalg.LinAlgError:
        raise ValueError(f"model {design.model!r}: the design model has a zero at s = 0 "
                         "(no steady state follows the reference); no feedforward") from None
    return FeedforwardGains(N_x=T @ s0[:m], N_u=float(s0[m]), x_1=T @ s1[:m],
                            u_1=float(s1[m]), r_op=float(design.C @ design.x_op))


#: Below this (estimated) speed a vehicle with zero reference counts as standing: ``lqi_ff``
#: holds it at zero duty instead of braking it with reverse motor torque. Assumed: 0.5 m/s
#: (1.8 km/h, inside the band's 2 km/h; the speed estimate lags the last metre of a stop,
#: when the friction brake the linear model does not know acts).
STANDSTILL_MPS = 0.5

#: While the drive limits, ``lqi_ff``'s governed reference leads the vehicle by at most this
#: (:func:`ibev_controller.kernels.lqi_ff_step`). Assumed: 1 km/h, half the WLTP band's
#: 2 km/h, so the governed reference meets the trace while the car is inside the band.
GOVERNOR_LEAD_MPS = 1.0 / 3.6



class LqiFfController(LqiController):
    """The LQI law with reference feedforward and tracking anti-windup on the applied duty
    (:func:`ibev_controller.kernels.lqi_ff_step`), for drive cycles.

    Parameters
    ----------
    design : LqiDesign
    ff : FeedforwardGains
    i_ff_max_a : float
        Motoring current the feedforward may ask for (the drive's limit), A.
    y_stand : float
        |output| (output units) below which the vehicle counts as standing.
    k_b : float
        Tracking gain of the anti-windup per step (1: the command returns to the applied
        duty within one step).
    u_min, u_max, dt_s, bumpless, u_start : see :class:`LqiController`.
    i_state : str
        Label of the motor-current state (for the feedforward current limit).
    p_over_ke : float
        The drive's shaft-power limit over the motor constant, ``p_max_w / k_e`` (A*rad/s):
        above base speed the feedforward current is limited to it over the motor speed
        (speed models; inf: no power limit).
    lead : float
        While the drive limits, the governed reference leads the output by at most this
        (output units; inf: no bound).
    """

    def __init__(self, design: LqiDesign, ff: FeedforwardGains, i_ff_max_a: float,
                 y_stand: float, u_min: float = -1.0, u_max: float = 1.0,
                 dt_s: Optional[float] = None, bumpless: bool = True, u_start: float = 0.0,
                 k_b: float = 1.0, i_state: str = "i_m_a", p_over_ke: float = math.inf,
                 lead: float = math.inf):
        super().__init__(design, u_min=u_min, u_max=u_max, dt_s=dt_s, bumpless=bumpless,
                         u_start=u_start)
        if not (i_ff_max_a > 0 and np.isfinite(i_ff_max_a)):
            raise ValueError(f"i_ff_max_a: {i_ff_max_a} A, accepted a finite current > 0")
        if not (y_stand >= 0 and np.isfinite(y_stand)):
            raise ValueError(f"y_stand: {y_stand}, accepted a finite value >= 0")
        if not 0.0 < k_b <= 1.0:
            raise ValueError(f"k_b: {k_b}, accepted (0, 1]")
        self.ff = ff
        self.N_x = np.ascontiguousarray(ff.N_x, dtype=float)
        self.x_1 = np.ascontiguousarray(ff.x_1, dtype=float)
        self.i_index = (list(design.state_names).index(i_state)
                        if i_state in design.state_names else -1)
        prm = np.zeros(kernels.N_LQI_FF)
        prm[:kernels.N_LQI] = self.prm
        F = kernels.LqiFf
        if not p_over_ke > 0:
            raise ValueError(f"p_over_ke: {p_over_ke} A*rad/s, accepted > 0 (inf: no limit)")
        if not lead > 0:
            raise ValueError(f"lead: {lead}, accepted > 0 (output units; inf: no bound)")
        self.k_b = float(k_b)
        prm[kernels.Lqi.K_B] = self.k_b
        prm[[F.N_U, F.U_1, F.R_OP, F.I_FF_MAX, F.Y_STAND, F.P_OVER_KE, F.LEAD]] = (
            ff.N_u, ff.u_1, ff.r_op, float(i_ff_max_a), float(y_stand),
            float(p_over_ke), float(lead))
        self.prm = prm

    def step(self, x_hat: np.ndarray, r: float, u_applied: float = math.nan) -> float:
        """One period; ``u_applied``: the duty the drive applied for the last command
        (NaN: not known, no tracking). Returns the duty."""
        x_hat = np.ascontiguousarray(x_hat, dtype=float)
        return float(kernels.lqi_ff_step(x_hat, float(r), float(u_applied), self.K_x, self.C,
                                         self.x_op, self.N_x, self.x_1, self.i_index,
                                         self.prm, self.st))


def make_lqi_ff(design: LqiDesign, lin: LinearModel, i_max_a: float, dt_s: float,
                standstill_mps: float = STANDSTILL_MPS, u_min: float = -1.0,
                u_max: float = 1.0, p_max_w: float = math.inf,
                k_e_vs_per_rad: float = math.nan,
                lead_mps: float = GOVERNOR_LEAD_MPS,
                tracking_time_s: float = TRACKING_TIME_S) -> LqiFfController:
    """The drive-cycle law of a run, as the offline runner and the controller node build it.

    Parameters
    ----------
    design : LqiDesign
        The LQI design on ``lin``.
    lin : LinearModel
        The design model (its feedforward gains and ``speed_to_output``).
    i_max_a : float
        The drive's motoring current limit, A: the most current the feedforward asks for.
    dt_s : float
        Control period, s.
    standstill_mps : float
        Vehicle speed below which, with zero reference, the hold sets the duty to 0
        (:data:`STANDSTILL_MPS`); in output units ``standstill_mps * speed_to_output`` for a
        speed model, 0 (no hold) for a torque model, whose output is no speed.
    u_min, u_max : float
        Duty limits.
    p_max_w, k_e_vs_per_rad : float
        The drive's shaft-power limit (W; inf: none) and the motor's EMF constant (V*s/rad):
        above base speed the feedforward current is limited to ``p_max_w / (k_e omega_m)``
        (speed models only: a torque model's output is no speed).
    lead_mps : float
        While the drive limits, the governed reference leads the vehicle by at most this
        (:data:`GOVERNOR_LEAD_MPS`), m/s; no bound for a torque model.
    tracking_time_s : float
        Tracking time constant of the anti-windup (:data:`TRACKING_TIME_S`), s; at most one
        step's worth per step (``k_b = min(1, dt_s / tracking_time_s)``).
    """
    if not (standstill_mps >= 0 and math.isfinite(standstill_mps)):
        raise ValueError(f"standstill_mps: {standstill_mps} m/s, accepted a finite speed >= 0")
    s2o = float(lin.speed_to_output) if lin.output_kind == "speed" else 0.0
    p_over_ke = math.inf
    if lin.output_kind == "speed" and math.isfinite(p_max_w):
        if not (k_e_vs_per_rad > 0 and math.isfinite(k_e_vs_per_rad)):
            raise ValueError(f"k_e_vs_per_rad: {k_e_vs_per_rad} V*s/rad, accepted a finite "
                             f"value > 0 with a finite p_max_w")
        p_over_ke = float(p_max_w) / float(k_e_vs_per_rad)
    if not (lead_mps > 0 and math.isfinite(lead_mps)):
        raise ValueError(f"lead_mps: {lead_mps} m/s, accepted a finite speed > 0")
    lead = float(lead_mps) * s2o if lin.output_kind == "speed" else math.inf
    if not (tracking_time_s > 0 and math.isfinite(tracking_time_s)):
        raise ValueError(f"tracking_time_s: {tracking_time_s} s, accepted a finite time > 0")
    return LqiFfController(design, feedforward_gains(design, lin), i_ff_max_a=float(i_max_a),
                           y_stand=float(standstill_mps) * s2o, u_min=u_min, u_max=u_max,
                           dt_s=dt_s, p_over_ke=p_over_ke, lead=lead,
                           k_b=min(1.0, float(dt_s) / float(tracking_time_s)))
