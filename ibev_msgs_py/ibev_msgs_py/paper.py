"""The printed numbers of the IBEV paper, transcribed verbatim (pure data, numpy only).

Source: R. Ristiana et al., "A New Approach of EV Modeling and Its Control Applications to
Reduce Energy Consumption", IEEE Access 7 (2019), DOI 10.1109/ACCESS.2019.2941001.
Section V.A.1 a-f (linearized matrices), V.A.2 (LQI weights and gains), V.A.3 (Table 2 and
its percentage claims), V.B (Kalman design, Table 3 and its claims).

Every package compares against this module; nothing here is fitted. Where the printed
blocks are laid out inconsistently with the symbolic equations (21)/(26), the assembly
rule is stated in the ``notes`` of :func:`printed_model`. Where a printed number is
most likely a misprint (see ``shared/research/paper-consistency.md``), the verbatim value
stays the default and ``fixed=True`` applies the reading fix and lists it in ``fixes``.

Units: the paper states none for its matrices. The SMK models have the motor voltage
(volts) as input; the IMK models the PWM duty ``u_c``. The IMK states are rescaled
copies of physical ones (e.g. C_speed = 1.52, IMT torque row 294.1), so none of these
matrices may be mixed with SI-unit models except through their own C rows.
"""

from __future__ import annotations

import copy
from typing import Dict, List, Optional, Tuple

import numpy as np

from ibev_msgs_py import catalogue

#: The six speed-control models of Table 1, whose matrices the paper prints.
MODEL_NAMES: Tuple[str, ...] = catalogue.SPEED_MODELS
#: Torque-control twins share A and B with their speed twin and use ``C_torque``.
TORQUE_TWINS: Dict[str, str] = catalogue.TWIN

# --------------------------------------------------------------------------------------
# Section V.A.1: printed blocks, verbatim (row-major lists, as printed)
# --------------------------------------------------------------------------------------

# a: SMK-1 (12), (13)
_SMK1_A = [[-19.82, 8.34], [-3.76, -3.65]]
_SMK1_B = [0.0, 905.9]
_SMK1_C_SPEED = [1.0, 0.0]
_SMK1_C_TORQUE = [0.0, 0.078]

# b: SMK-2 (15), (16)
_SMK2_A_BS1 = [[-159.5, 2182.0], [-3.76, -3.65]]
_SMK2_A_BS2 = [[8.07, 0.0, -8.58e-5, 2.02e4, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]]
#: Printed with four rows, the last one "0 0 0" (three entries); see notes.
_SMK2_A_BS3_PRINTED = [[0.0, 0.0], [0.0, -4.64e-2], [1.0, 0.0], [0.0, 0.0, 0.0]]
_SMK2_A_BS4 = [
    [-5.98e-3, -5.98e-3, 0.0, -1.49e-4, -1.49e-4],
    [3.40e-5, -0.98, 0.0, 8.50e-5, -8.50e-5],
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0, 0.0],
]
_SMK2_B = [0.0, 294.1, 0.0, 0.0, 0.0, 0.0, 0.0]
#: Printed "SMK-2: C_sf,w = [1 0 0 0 0 0]^T" (six entries for seven states).
_SMK2_C_SPEED_PRINTED = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]

# c: IMK-1 (21), (22), (24)
_IMK1_X_OP = [1720.0, 148.0, 0.15, 0.15, 99.96]
_IMK1_A_IR = [[-0.401, 1604.0], [-0.019, -3.941]]
_IMK1_A_C1 = [[0.0, 0.0, 0.0], [-0.25, -0.25, -0.023]]  # printed 2x3
_IMK1_A_C2 = [[0.0, 294.1], [0.0, 294.1], [0.0, 294.1]]  # printed 3x2
_IMK1_A_C3 = [[-0.291, 0.0, 0.0], [0.0, -0.291, 0.0], [0.0, 0.0, 0.0]]  # printed 3x3
_IMK1_B = [0.0, 0.802, 0.0, 0.0, 0.0]
_IMK1_C_SPEED = [1.52, 0.0, 0.0, 0.0, 0.0]
_IMK1_C_TORQUE = [0.0, 294.1, 0.0, 0.0, 0.0]

# d: IMK-2 (21), (23), (24)
_IMK2_X_OP = [1720.0, 148.0, 4824.0, 741.0, 4.0]
_IMK2_A_IR = [[-0.39, 1604.0], [-0.019, -10.71]]
_IMK2_A_C1 = [[0.0, 0.0, 0.0], [8.27e-4, -0.016, 0.0012]]  # printed 2x3
_IMK2_A_C2 = [[0.0, 19.61], [0.0, 294.1], [0.0, -0.29]]  # printed 3x2
_IMK2_A_C3 = [  # printed 3x3
    [-0.33, -4.73e-4, 0.0],
    [0.0, 0.0, 0.0],
    [6.67e-5, -3.36e-4, -9.81e-4],
]
_IMK2_B = [0.0, 0.817, 0.0, 0.0, 0.0]
_IMK2_C_SPEED = [1.52, 0.0, 0.0, 0.0, 0.0]
_IMK2_C_TORQUE = [0.0, 294.1, 0.0, 0.0, 0.0]

# e: IMK-3 (26), (27)
_IMK3_X_OP = [1751.0, 148.0, 110.0, 110.0, 1740.0, 990.0, 993.0, 0.12, 0.12, 99.93]
_IMK3_A_BI1 = [[-159.5, 31.82], [-258.1, -3.94]]
_IMK34_A_BI2 = [[30.18, 0.0, -2.99e-5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]]
#: Printed with four rows for five shaft states; see notes.
_IMK34_A_BI3_PRINTED = [[0.0, 0.0], [0.0, 1604.0], [2016.0, 0.0], [0.0, 0.0]]
_IMK34_A_BI4 = [
    [-30.18, 0.17, 0.0, -1e-5, 0.0],
    [30.18, -0.98, 0.0, 0.0, -1e-5],
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [7544.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.43, 0.0, 0.0, 0.0],
]
#: Printed with seven entries for ten states.
_IMK3_B_PRINTED = [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
#: Printed as one 2x6 "C_vf,ion_w": row 1 speed, row 2 torque (six entries for ten states).
_IMK34_C_PRINTED = [[2016.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 294.1, 0.0, 0.0, 0.0, 0.0]]

# f: IMK-4 (26), (27)
_IMK4_X_OP = [1751.0, 148.0, 110.0, 110.0, 1740.0, 990.0, 993.0, 4824.0, 741.0, 4.0]
_IMK4_A_BI1 = [[-159.5, 31.82], [-258.1, -10.71]]
_IMK4_B_PRINTED = [0.0, 0.917, 0.0, 0.0, 0.0, 0.0, 0.0]

_STATES_A = ["omega_m", "i_m"]
_STATES_B = ["omega_d", "omega_w", "theta_m", "theta_d", "theta_w"]
_STATES_ION = ["V_c1", "V_c2", "SOC_n"]
_STATES_ACID = ["theta_b", "Q_b", "i_1"]

#: "For an input signal of 24 volt, the operating point is obtained at ..." (IMK only).
U_OP_V = 24.0


def _pad(row: List[float], n: int) -> np.ndarray:
    out = np.zeros(n)
    out[: len(row)] = row
    return out


def _shaft_rows_from_bi3(printed: List[List[float]]) -> np.ndarray:
    """Five shaft rows x two motor columns from a block printed with four rows."""
    block = np.zeros((5, 2))
    for i, row in enumerate(printed):
        block[i, : min(2, len(row))] = row[:2]
    return block


def _assemble_rigid(a_ir, a_c1, a_c2, a_c3) -> np.ndarray:
    return np.block([[np.array(a_ir), np.array(a_c1)], [np.array(a_c2), np.array(a_c3)]])


_NOTE_RIGID_IBEV = (
    "A (5x5) = [[A_ir, A_c1], [A_c2, A_c3]] over states [omega_m, i_m, battery x3]: the "
    "printed 2x3 'A_c1' is the top-right block (motor rows, battery columns), the printed "
    "3x2 'A_c2' the bottom-left block (battery rows, motor columns) and the printed 3x3 "
    "'A_c3' the bottom-right block. Eq. (21) names the blocks differently (A_c1 3x2 "
    "bottom-left, A_c2 3x3 bottom-right, top-right 0); the dimensions dictate this layout "
    "and, for IMK-1, the stationary Kalman filter on it reproduces the printed L_kf "
    "(see KALMAN_IMK1 and test_paper.py); the 294.1 entries are used literally."
)
_NOTE_FLEX_MECH = (
    "Mechanical part (7x7) = [[A_bi1, A_bi2], [A_bi3, A_bi4]] over [omega_m, i_m, omega_d, "
    "omega_w, theta_m, theta_d, theta_w]. The printed A_bi3 has four rows for five shaft "
    "states; read as rows (omega_d, omega_w, theta_m, theta_d) with the fifth row "
    "(theta_w) zero, as in the symbolic (15) (theta_w depends on omega_w only, which "
    "A_bi4's last row already carries)."
)
_NOTE_FLEX_BATT = (
    "Section V.A.1 e/f prints no battery blocks for the flexible IBEV models ((26): 'A_c1, "
    "A_c2 ... as in (21) and (22)'). The battery rows/columns are filled with the printed "
    "{src} blocks in the same layout as {src} (top-right 2x3 into the motor rows, "
    "bottom-left 3x2 into the battery rows' motor columns, bottom-right 3x3); all couplings "
    "between the shaft states and the battery are zero. This is an assembly assumption."
)
_NOTE_FLEX_BC = (
    "B printed with 7 entries and C printed as one 2x6 block (row 1 speed, row 2 torque); "
    "both zero-padded to 10 states, as (26)/(27) dictate ([C_s,f 0] and [B_i,NL; 0])."
)


def _model_smk1(fixed: bool) -> dict:
    b = list(_SMK1_B)
    fixes: List[str] = []
    if fixed:
        b[1] = 294.1
        fixes.append(
            "SMK-1 B: b2 = 294.1 (= 1/L_m, as in SMK-2's B and the IMT rows) instead of "
            "the printed 905.9; with it the motor row gives k_e*1720 + R_m*148 = 23.8 V "
            "(the '24 V input') and the LQI gain of (31) with R=1000, Q=I3 matches the "
            "printed K_z."
        )
    return dict(
        A=np.array(_SMK1_A),
        B=np.array(b),
        C_speed=np.array(_SMK1_C_SPEED),
        C_torque=np.array(_SMK1_C_TORQUE),
        state_names=list(_STATES_A),
        x_op=None,
        u_op_v=None,
        fixes=fixes,
        notes=[
            "A, B, C exactly as printed in V.A.1 a; states [omega_m, i_m] per (11); input "
            "is the motor voltage V_m (volts). No operating point is printed.",
        ],
    )


def _model_smk2(fixed: bool) -> dict:
    a = np.block(
        [
            [np.array(_SMK2_A_BS1), np.array(_SMK2_A_BS2)],
            [_shaft_rows_from_bi3(_SMK2_A_BS3_PRINTED), np.array(_SMK2_A_BS4)],
        ]
    )
    return dict(
        A=a,
        B=np.array(_SMK2_B),
        C_speed=_pad(_SMK2_C_SPEED_PRINTED, 7),
        C_torque=_pad([0.0, 0.078], 7),
        state_names=_STATES_A + _STATES_B,
        x_op=None,
        u_op_v=None,
        fixes=[],
        notes=[
            "A (7x7) = [[A_bs1, A_bs2], [A_bs3, A_bs4]] over [omega_m, i_m, omega_d, "
            "omega_w, theta_m, theta_d, theta_w] per (14). The printed A_bs3 has four rows "
            "(the last printed '0 0 0'); read as rows (omega_d, omega_w, theta_m, theta_d) = "
            "([0 0], [0 -4.64e-2], [1 0], [0 0]) and theta_w row [0 0], as in (15).",
            "C_speed printed with six entries ([1 0 0 0 0 0]^T); zero-padded to 7 per (16).",
            "C_torque: the paper prints SMT-2's row as a copy of the speed row; C_torque is "
            "assembled from (16) as [C_sT,r 0_1x5] with SMT-1's printed k_t = 0.078.",
            "Input is the motor voltage V_m (volts). No operating point is printed. As "
            "printed, A is open-loop unstable (see paper-consistency.md); kept verbatim.",
        ],
    )


def _model_imk_rigid(name: str) -> dict:
    if name == "IMK-1":
        parts = (_IMK1_A_IR, _IMK1_A_C1, _IMK1_A_C2, _IMK1_A_C3)
        b, cs, ct, xop, batt = _IMK1_B, _IMK1_C_SPEED, _IMK1_C_TORQUE, _IMK1_X_OP, _STATES_ION
    else:
        parts = (_IMK2_A_IR, _IMK2_A_C1, _IMK2_A_C2, _IMK2_A_C3)
        b, cs, ct, xop, batt = _IMK2_B, _IMK2_C_SPEED, _IMK2_C_TORQUE, _IMK2_X_OP, _STATES_ACID
    return dict(
        A=_assemble_rigid(*parts),
        B=np.array(b),
        C_speed=np.array(cs),
        C_torque=np.array(ct),
        state_names=_STATES_A + batt,
        x_op=list(xop),
        u_op_v=U_OP_V,
        fixes=[],
        notes=[
            _NOTE_RIGID_IBEV,
            "B and both C rows exactly as printed; input is the duty u_c. The states are "
            "rescaled (C_speed 1.52, IMT torque row 294.1 instead of k_t).",
        ],
    )


def _model_imk_flex(name: str) -> dict:
    if name == "IMK-3":
        a_bi1, b, xop = _IMK3_A_BI1, _IMK3_B_PRINTED, _IMK3_X_OP
        src, batt = "IMK-1", _STATES_ION
        a_c1, a_c2, a_c3 = _IMK1_A_C1, _IMK1_A_C2, _IMK1_A_C3
    else:
        a_bi1, b, xop = _IMK4_A_BI1, _IMK4_B_PRINTED, _IMK4_X_OP
        src, batt = "IMK-2", _STATES_ACID
        a_c1, a_c2, a_c3 = _IMK2_A_C1, _IMK2_A_C2, _IMK2_A_C3
    a = np.zeros((10, 10))
    mech = np.block(
        [
            [np.array(a_bi1), np.array(_IMK34_A_BI2)],
            [_shaft_rows_from_bi3(_IMK34_A_BI3_PRINTED), np.array(_IMK34_A_BI4)],
        ]
    )
    a[:7, :7] = mech
    a[0:2, 7:10] = a_c1
    a[7:10, 0:2] = a_c2
    a[7:10, 7:10] = a_c3
    return dict(
        A=a,
        B=_pad(b, 10),
        C_speed=_pad(_IMK34_C_PRINTED[0], 10),
        C_torque=_pad(_IMK34_C_PRINTED[1], 10),
        state_names=_STATES_A + _STATES_B + batt,
        x_op=list(xop),
        u_op_v=U_OP_V,
        fixes=[],
        notes=[_NOTE_FLEX_MECH, _NOTE_FLEX_BATT.format(src=src), _NOTE_FLEX_BC],
    )


def printed_model(name: str, fixed: bool = False) -> dict:
    """The printed linear model of Section V.A.1, assembled into full matrices.

    Parameters
    ----------
    name : str
        One of :data:`MODEL_NAMES`, or a torque twin (SMT-1 ... IMT-4), which returns
        the same matrices as its speed twin (use ``C_torque``).
    fixed : bool
        Apply the reading fixes of paper-consistency.md (listed in ``fixes``).

    Returns
    -------
    dict
        ``A`` (n, n), ``B`` (n,), ``C_speed`` (n,), ``C_torque`` (n,) or None,
        ``state_names`` (n labels), ``x_op`` (list as printed, or None), ``u_op_v``
        (24.0 or None), ``fixes`` (list[str]), ``notes`` (list[str]). Fresh copies.
    """
    key = TORQUE_TWINS.get(name, name)
    if key == "SMK-1":
        out = _model_smk1(fixed)
    elif key == "SMK-2":
        out = _model_smk2(fixed)
    elif key in ("IMK-1", "IMK-2"):
        out = _model_imk_rigid(key)
    elif key in ("IMK-3", "IMK-4"):
        out = _model_imk_flex(key)
    else:
        accepted = ", ".join(MODEL_NAMES + tuple(TORQUE_TWINS))
        raise KeyError(f"printed_model: unknown model {name!r}; accepted: {accepted}")
    if key != name:
        out["notes"].append(f"{name} is the torque twin of {key}: same A, B; output C_torque.")
    return out


# --------------------------------------------------------------------------------------
# Section V.A.2: LQI weights and printed gains (u_c = -K_z x_z, x_z = [x_v, x_i])
# --------------------------------------------------------------------------------------

PRINTED_GAINS: Dict[str, dict] = {
    "SMK-1": dict(
        K=[0.008, 0.022, -0.032],
        R=1000.0,
        Q_diag=[1.0, 1.0, 1.0],
        note="K printed 0.008 first; with b2 = 294.1 the LQI gives 0.0008 (a lost zero), "
        "see K_fixed. |K_i| = sqrt(q_i/r) = 0.0316 holds.",
        K_fixed=[0.0008, 0.022, -0.032],
        fixes=["SMK-1 K_z[0]: 0.0008 instead of the printed 0.008 (a lost zero)."],
    ),
    "SMK-2": dict(
        K=[0.68, 0.16, 0.33, 0.15, 0.03, 0.04, 0.03, -490.0],
        R=1000.0,
        Q_diag=[1.0] * 7 + [100.0],
        note="Integrator gain -490 cannot come from the stated weights (single-input LQI "
        "gives |K_i| = sqrt(100/1000) = 0.316).",
        K_fixed=[0.68, 0.16, 0.33, 0.15, 0.03, 0.04, 0.03, -490.0],
        fixes=[],
    ),
    "IMK-1": dict(
        K=[3.30, 18.86, 0.11, 0.11, 3.16, -0.03],
        R=0.1,
        Q_diag=[1.0] * 6,
        note="sqrt(q_i/r) = 3.16 appears in the fifth (SOC) slot, not the integrator slot; "
        "with SOC in the design model the augmented system has an uncontrollable mode at 0.",
        K_fixed=[3.30, 18.86, 0.11, 0.11, 3.16, -0.03],
        fixes=[],
    ),
    "IMK-2": dict(
        K=[0.97, 4.85, 0.001, 0.005, 0.001, -0.98],
        R=10.0,
        Q_diag=[0.1] * 5 + [10.0],
        note="Printed Q_z = [0.1_{5x5} 0; 0 10], read as 0.1*I5 for the states. "
        "|K_i| = sqrt(10/10) = 1.0 vs printed 0.98.",
        K_fixed=[0.97, 4.85, 0.001, 0.005, 0.001, -0.98],
        fixes=[],
    ),
    "IMK-3": dict(
        K=[0.06, 0.02, 0.02, 0.003, 0.003, 0.003, 1.12, 0.09, 0.009, 0.11, -0.69],
        R=10.0,
        Q_diag=[1.0] * 10 + [10.0],
        note="Printed as K_z1 (6 entries) and K_z2 (5 entries), concatenated here. "
        "|K_i| = sqrt(10/10) = 1.0 vs printed 0.69.",
        K_fixed=[0.06, 0.02, 0.02, 0.003, 0.003, 0.003, 1.12, 0.09, 0.009, 0.11, -0.69],
        fixes=[],
    ),
    "IMK-4": dict(
        K=[0.68, 0.012, 0.002, 0.02, 0.03, 0.002, 0.16, 0.002, 0.05, 0.03, -1.98],
        R=100.0,
        Q_diag=[1.0] * 10 + [10.0],
        note="Printed as K_z1 (6 entries) and K_z2 (5 entries), concatenated here. "
        "|K_i| = sqrt(10/100) = 0.316 vs printed 1.98.",
        K_fixed=[0.68, 0.012, 0.002, 0.02, 0.03, 0.002, 0.16, 0.002, 0.05, 0.03, -1.98],
        fixes=[],
    ),
}


def printed_gains(name: str, fixed: bool = False) -> dict:
    """One entry of :data:`PRINTED_GAINS` with ``K`` replaced by ``K_fixed`` if ``fixed``.

    Returns a deep copy with keys K, R, Q_diag, note, fixes ([] when not fixed).
    """
    if name not in PRINTED_GAINS:
        raise KeyError(f"printed_gains: unknown model {name!r}; accepted: {', '.join(MODEL_NAMES)}")
    entry = copy.deepcopy(PRINTED_GAINS[name])
    if fixed:
        entry["K"] = entry["K_fixed"]
    else:
        entry["fixes"] = []
    return entry


# --------------------------------------------------------------------------------------
# Section V.B: Kalman design for IMK-1
# --------------------------------------------------------------------------------------

KALMAN_IMK1: dict = dict(
    R_vv=0.2,
    R_ww=0.2,
    L_kf=[27.25, 0.36, 5.01, 5.01, 4.99],
    #: Printed "eigenvalues of the estimator": eleven values for the 6-state LQI loop
    #: plus the 5-state estimator (the paper does not say which is which).
    eigenvalues=[
        complex(-4.29, 6.56),
        complex(-4.29, -6.56),
        -1.35,
        -0.05,
        -0.290,
        -0.291,
        complex(-25.50, 23.64),
        complex(-25.50, -23.64),
        -0.042,
        -0.291,
        -0.291,
    ],
    Q_e=0.02,
    #: How the printed L_kf is reproduced (verified in test_paper.py): stationary Kalman
    #: filter (37)/(38) on the printed IMK-1 A (294.1 literal), C_b = C_speed, process
    #: noise entering with the input (B_w = B) and R_ww/R_vv = 0.382; with the printed
    #: R_ww = R_vv = 0.2 the same filter gives [36.5 0.64 6.70 6.70 6.69].
    reproduced_with=dict(B_w="B", noise_ratio=0.382, C_b="C_speed"),
)

# --------------------------------------------------------------------------------------
# Table 2: energy consumption, values as printed (the paper's "Wh")
# --------------------------------------------------------------------------------------

_T2_ROWS = {
    "flat": {
        "SMK-1": (1.674e3, 2.512e3, 2.765e3, 2.955e3),
        "SMK-2": (1.540e3, 2.415e3, 2.626e3, 2.895e3),
        "IMK-1": (0.823e3, 1.196e3, 1.335e3, 1.393e3),
        "IMK-2": (0.896e3, 1.303e3, 1.456e3, 1.516e3),
        "IMK-3": (0.705e3, 0.925e3, 1.025e3, 1.088e3),
        "IMK-4": (0.925e3, 1.008e3, 1.119e3, 1.184e3),
    },
    "nedc": {
        "SMK-1": (2.938e3, 4.025e3, 4.237e3, 4.323e3),
        "SMK-2": (2.703e3, 3.864e3, 4.025e3, 4.236e3),
        "IMK-1": (1.445e3, 1.916e3, 2.046e3, 2.039e3),
        "IMK-2": (1.573e3, 2.088e3, 2.231e3, 2.218e3),
        "IMK-3": (1.137e3, 1.482e3, 1.571e3, 1.592e3),
        "IMK-4": (1.237e3, 1.615e3, 1.714e3, 1.733e3),
    },
    "wltp": {
        "SMK-1": (5.318e3, 7.286e3, 7.669e3, 7.826e3),
        "SMK-2": (4.892e3, 6.994e3, 7.285e3, 7.669e3),
        "IMK-1": (2.616e3, 3.469e3, 3.703e3, 3.691e3),
        "IMK-2": (2.848e3, 3.779e3, 4.039e3, 4.017e3),
        "IMK-3": (2.058e3, 2.684e3, 2.845e3, 2.883e3),
        "IMK-4": (2.240e3, 2.924e3, 3.102e3, 3.138e3),
    },
}

#: TABLE2[(profile, model)] -> {"J1", "J2", "J3", "J4"}; profile in flat, nedc, wltp.
TABLE2: Dict[Tuple[str, str], Dict[str, float]] = {
    (profile, model): dict(zip(("J1", "J2", "J3", "J4"), values))
    for profile, rows in _T2_ROWS.items()
    for model, values in rows.items()
}
#: Table 2's section headings: flat "(15 seconds)" (heading partly illegible in the
#: source text, 15 s from Section V.A.2), "NEDC profile (1200 seconds)",
#: "WLTP profile (1800 seconds)".
TABLE2_DURATIONS_S: Dict[str, float] = {"flat": 15.0, "nedc": 1200.0, "wltp": 1800.0}
TABLE2_UNIT = "Wh (as printed; the indices J1..J4 of (39)-(42) are not in Wh)"

# --------------------------------------------------------------------------------------
# Table 3: energy consumption for LQI with observer (IMK-1, flat profile)
# --------------------------------------------------------------------------------------

#: The paper labels the third row "2" again although its text calls it case-2 with
#: noise (case-3 is excluded in the text); the label is kept verbatim.
TABLE3: Dict[str, dict] = {
    "case-1": dict(label="1 (LQI without observer)", J2=2.205e3, J3=2.808e3),
    "case-2": dict(label="2 (LQI with 4th order observer)", J2=1.935e3, J3=1.944e3),
    "case-2-noise": dict(
        label="2 (LQI with 4th order observer and noise)", J2=2.331e3, J3=2.581e3
    ),
    "case-4": dict(label="4 (LQI with Kalman Filter and noise)", J2=1.732e3, J3=1.781e3),
}
TABLE3_NOTE = (
    "Case number '2' is printed twice (rows 2 and 3); row 3 is case-2 with noise. "
    "Case-3 (5th order observer) is excluded from the table by the text."
)

# --------------------------------------------------------------------------------------
# Printed percentage claims (Sections V.A.3, V.B, VI)
# --------------------------------------------------------------------------------------

CLAIMS: dict = {
    # "For SMK-2 (flexile shaft) energy consumption is lower than for SMK-1 ... by about"
    # "For the flexible shaft models (IMK-3, IMK-4) it is lower than for the rigid ..."
    "flexible_vs_rigid": {
        "SMK": {"J1": 9.2, "J2": 9.6, "J3": 9.5, "J4": 9.8},
        "IMK": {"J1": 8.13, "J2": 8.22, "J3": 8.13, "J4": 8.11},
    },
    # "(IMK-1, IMK-3) consumes less energy than (IMK-2, IMK-4) by"
    "liion_vs_leadacid": {"J1": 21.34, "J2": 22.63, "J3": 23.18, "J4": 21.88},
    # "IMK-1 consumes less energy than SMK-1 and that IMK-2 consumes less energy than
    # SMK-2 by" (pairing verbatim)
    "ibev_vs_simple": {"J1": 46.44, "J2": 48.0, "J3": 47.33, "J4": 48.67},
    # "Case-4 consumes less energy by 27.31% (J2), and 57.66% (J3) compared to case-1."
    "case4_vs_case1": {"J2": 27.31, "J3": 57.66},
    # Conclusion: flexible shaft "consumes 10% less energy" than rigid.
    "flexible_vs_rigid_conclusion_pct": 10.0,
    # "The battery SOC of IMK-2 and IMK-4 models decreases about 10% faster"
    "soc_leadacid_faster_pct": 10.0,
}

# --------------------------------------------------------------------------------------
# Stated facts
# --------------------------------------------------------------------------------------

FACTS: dict = {
    "pack_voltage_v": 72.0,
    "capacity_ah": 100.0,
    "liion_pack": "3 x 24 V / 100 Ah lithium-ion in series",
    "leadacid_pack": "6 x 12 V / 100 Ah lead-acid in series",
    "k_t_nm_per_a": 0.078,  # SMT-1 torque row [0 0.078]
    "rpm_at_60kmh": 3000.0,  # "The motor speed response reaches about 3000 rpm"
    "u_op_v": U_OP_V,
    # Operating points as printed (units not stated), omega_m and i_m per model.
    "op_point": {
        "IMK-1": {"omega_m": 1720.0, "i_m": 148.0},
        "IMK-2": {"omega_m": 1720.0, "i_m": 148.0},
        "IMK-3": {"omega_m": 1751.0, "i_m": 148.0},
        "IMK-4": {"omega_m": 1751.0, "i_m": 148.0},
    },
    # "accelerate the vehicle on a flat surface driving profile from standstill
    # condition to constant speed at 60 km/hour for 15 seconds"
    "flat_profile": {"target_kmh": 60.0, "duration_s": 15.0, "grade_frac": 0.0},
    "nedc_duration_s_printed": 1200.0,
    "wltp_duration_s_printed": 1800.0,
    # Settling times of the motor speed, flat profile (Section V.A.2)
    "settling_time_s": {
        "SMK-1": 4.0,
        "IMK-1": 4.0,
        "IMK-2": 3.0,
        "SMK-2": 2.0,
        "IMK-3": 2.0,
        "IMK-4": 2.0,
    },
    "rigid_current_overshoot_s": 2.0,  # "about 2 seconds of overshoot"
    # Section V.B: settling about 2 s for cases 1, 3, 4; about 5 s for case 2.
    "observer_settling_time_s": {"case-1": 2.0, "case-3": 2.0, "case-4": 2.0, "case-2": 5.0},
}


def table2_models() -> List[str]:
    """The model names of Table 2 in printed order."""
    return list(MODEL_NAMES)


def table2_profiles() -> List[str]:
    """The profiles of Table 2 in printed order."""
    return list(_T2_ROWS)


def op_point(name: str) -> Optional[list]:
    """The printed operating point of a model (None for the simple models)."""
    return printed_model(name)["x_op"]
