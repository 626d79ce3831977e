"""The twelve IBEV model variants of Table 1, one class per dynamics behind one interface.

SMK-1/SMT-1 (:class:`SimpleRigid`), SMK-2/SMT-2 (:class:`SimpleFlexible`), IMK-1/IMT-1
(:class:`IbevRigidLiIon`), IMK-2/IMT-2 (:class:`IbevRigidLeadAcid`), IMK-3/IMT-3
(:class:`IbevFlexibleLiIon`), IMK-4/IMT-4 (:class:`IbevFlexibleLeadAcid`). A torque twin
(SMT/IMT) is the same dynamics class with ``output_kind = "torque"``: y = T_m = k_t i_m
instead of y = omega_m. Every equation lives once, in :mod:`ibev_plant.kernels`;
``derivatives`` calls it.
"""

from __future__ import annotations

import math
from typing import Tuple, Union

import numpy as np

from ibev_msgs_py.catalogue import (MODEL_NAMES, SPEED_MODELS, TORQUE_MODELS,  # noqa: F401
                                    TWIN, battery_of, check_model as check_model_name,
                                    chemistry_of)

from . import kernels as K
from .params import PlantParams, pack_params


_MECH_RIGID = (("omega_m_radps", "rad/s"), ("i_m_a", "A"))
_MECH_FLEX = _MECH_RIGID + (("omega_d_radps", "rad/s"), ("omega_w_radps", "rad/s"),
                            ("theta_m_rad", "rad"), ("theta_d_rad", "rad"),
                            ("theta_w_rad", "rad"))
_BATT_LI = (("v_c1_v", "V"), ("v_c2_v", "V"), ("soc_frac", "1"))
_BATT_LA = (("theta_b_degc", "degC"), ("q_b_c", "C"), ("i_1_a", "A"))
#: Pure-integrator states (absolute angles, SOC / extracted charge): excluded from LQI.
PURE_INTEGRATORS = ("theta_m_rad", "theta_d_rad", "theta_w_rad", "soc_frac", "q_b_c")

#: Labels of the quadrature (energy) states, in kernel order, with units.
ENERGY_LABELS: Tuple[str, ...] = (
    "E1_V2s", "E2_J", "E3_J", "E4_J", "E3_traction_J", "E3_regen_J", "E4_traction_J",
    "E4_regen_J", "E_source_J", "loss_motor_resistive_J", "loss_battery_resistive_J",
    "loss_inverter_J", "loss_viscous_J", "loss_drag_J", "loss_rolling_J", "work_grade_J",
    "loss_curvature_J", "friction_brake_J", "J1", "J2", "J3", "J4", "distance_m", "charge_c",
)
assert len(ENERGY_LABELS) == K.NQ


class PlantModel:
    """Common interface of the six dynamics classes.

    Parameters
    ----------
    name : str
        One of :data:`MODEL_NAMES` belonging to this dynamics.
    params : PlantParams
        Parameter set; IBEV models need the matching battery kind.
    """

    model_id: K.ModelId
    battery: str  # "none" | "liion" | "leadacid"
    flexible: bool
    _states: Tuple[Tuple[str, str], ...]

    def __init__(self, name: str, params: PlantParams):
        speed_twin = TWIN.get(name, name)
        if speed_twin != self.speed_name:
            raise ValueError(f"{type(self).__name__} implements {self.speed_name} and its "
                             f"torque twin, not {name!r}")
        if self.battery != "none" and params.battery_kind != self.battery:
            raise ValueError(f"{name} needs a {self.battery} parameter set (battery_kind: "
                             f"{self.battery}); got {params.battery_kind!r}")
        self.name = name
        self.params = params
        self.output_kind = "torque" if name in TORQUE_MODELS else "speed"
        self.p = pack_params(params)

    speed_name: str = ""

    @property
    def state_names(self) -> Tuple[str, ...]:
        """State labels with units, in the paper's order (11), (14), (20), (25)."""
        return tuple(n for n, _ in self._states)

    @property
    def state_units(self) -> Tuple[str, ...]:
        return tuple(u for _, u in self._states)

    @property
    def n_states(self) -> int:
        return len(self._states)

    @property
    def output_name(self) -> str:
        return "omega_m_radps" if self.output_kind == "speed" else "torque_m_nm"

    def index(self, label: str) -> int:
        """Index of state ``label``; unknown labels fail with the list of this model's."""
        try:
            return self.state_names.index(label)
        except ValueError:
            raise KeyError(f"{self.name} has no state {label!r}; states: "
                           f"{', '.join(self.state_names)}") from None

    # ---- the one interface --------------------------------------------------------------
    def derivatives(self, t: float, x: np.ndarray, u: float,
                    params_or_ctx: Union[PlantParams, np.ndarray, None] = None,
                    grade_frac: float = 0.0) -> np.ndarray:
        """dx/dt of the physical state.

        Parameters
        ----------
        t : float
            Time, s (the models are time-invariant; kept for ODE-solver signatures).
        x : ndarray, shape (n_states,)
        u : float
            Duty u_c in [-1, 1].
        params_or_ctx : PlantParams, packed ndarray (NP,) or None (this model's params)
        grade_frac : float
            Road grade, rise/run.

        Returns
        -------
        ndarray, shape (n_states,)
        """
        p = self._packed(params_or_ctx)
        xk = np.zeros(self.n_states + K.NQ)
        xk[: self.n_states] = x
        dx = np.empty_like(xk)
        K.derivatives(int(self.model_id), xk, float(u), float(grade_frac), p, dx)
        return dx[: self.n_states]

    def _packed(self, params_or_ctx) -> np.ndarray:
        if params_or_ctx is None:
            return self.p
        if isinstance(params_or_ctx, PlantParams):
            return pack_params(params_or_ctx)
        return np.asarray(params_or_ctx, dtype=np.float64)

    def x0(self, speed_mps: float = 0.0) -> np.ndarray:
        """Consistent initial state: rolling at ``speed_mps``, no current, battery at rest."""
        x = np.zeros(self.n_states)
        g = self.params.gear
        om_w = speed_mps / self.params.vehicle.r_w_m
        x[K.S.OMEGA_M] = om_w * g.n
        if self.flexible:
            x[K.S.OMEGA_D] = om_w * g.n_t
            x[K.S.OMEGA_W] = om_w
        bo = K.battery_offset(int(self.model_id))
        b = self.params.battery
        if self.battery == "liion":
            x[bo + K.Li.SOC] = b.soc_initial_frac
        elif self.battery == "leadacid":
            x[bo + K.La.THETA_B] = b.theta_ambient_c
            x[bo + K.La.Q_B] = (1.0 - b.soc_initial_frac) * b.capacity_ah * 3600.0
        return x

    def output(self, x: np.ndarray) -> float:
        """y: motor speed (rad/s) for speed models, motor torque (N*m) for torque models."""
        if self.output_kind == "speed":
            return float(x[K.S.OMEGA_M])
        return float(self.params.motor.k_t_nm_per_a * x[K.S.I_M])

    def output_row(self) -> np.ndarray:
        """C such that y = C x (shape (n_states,))."""
        c = np.zeros(self.n_states)
        if self.output_kind == "speed":
            c[K.S.OMEGA_M] = 1.0
        else:
            c[K.S.I_M] = self.params.motor.k_t_nm_per_a
        return c

    def motor_speed_per_vehicle_speed(self) -> float:
        """omega_m per vehicle speed, (rad/s)/(m/s) = n / r_w."""
        return self.params.gear.n / self.params.vehicle.r_w_m

    def speed_to_output(self, speed_mps: float) -> float:
        """Reference conversion: the output value that corresponds to ``speed_mps``.

        Speed models: omega_m = n v / r_w. Torque models: the steady motor torque that holds
        ``speed_mps`` on the flat (road load + viscous friction reflected to the motor).
        """
        if self.output_kind == "speed":
            return float(speed_mps * self.motor_speed_per_vehicle_speed())
        return self.steady_torque_nm(speed_mps)

    def steady_torque_nm(self, speed_mps: float) -> float:
        """Motor torque that holds ``speed_mps`` on the flat (road load + viscous), N*m."""
        om = speed_mps * self.motor_speed_per_vehicle_speed()
        v, g = self.params.vehicle, self.params.gear
        s = speed_mps / math.sqrt(speed_mps ** 2 + v.v_eps_mps ** 2)
        f = v.m_v_kg * v.g_mps2 * (v.c_rr * s + v.k_tk / v.r_curve_m * s)
        if self.battery != "none":
            f += v.k_d * speed_mps * abs(speed_mps)
        return float(f * v.r_w_m / g.n + self.p[K.P.B_RIG] * om)

    def speed_mps(self, x: np.ndarray) -> float:
        """Vehicle speed of state ``x``, m/s."""
        if self.flexible:
            return float(x[K.S.OMEGA_W] * self.params.vehicle.r_w_m)
        return float(x[K.S.OMEGA_M] / self.params.gear.n * self.params.vehicle.r_w_m)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {self.params.name!r})"


class SimpleRigid(PlantModel):
    """SMK-1 / SMT-1: motor (3)-(4), rigid shaft (5), road loads without drag, ideal source."""

    speed_name = "SMK-1"
    model_id = K.ModelId.SMK1
    battery = "none"
    flexible = False
    _states = _MECH_RIGID


class SimpleFlexible(PlantModel):
    """SMK-2 / SMT-2: motor, flexible shafts (6)-(8), road loads without drag, ideal source."""

    speed_name = "SMK-2"
    model_id = K.ModelId.SMK2
    battery = "none"
    flexible = True
    _states = _MECH_FLEX


class IbevRigidLiIon(PlantModel):
    """IMK-1 / IMT-1: rigid shaft, drag, lithium-ion 2-RC battery (1), (17)-(18)."""

    speed_name = "IMK-1"
    model_id = K.ModelId.IMK1
    battery = "liion"
    flexible = False
    _states = _MECH_RIGID + _BATT_LI


class IbevRigidLeadAcid(PlantModel):
    """IMK-2 / IMT-2: rigid shaft, drag, lead-acid equivalent network (2)."""

    speed_name = "IMK-2"
    model_id = K.ModelId.IMK2
    battery = "leadacid"
    flexible = False
    _states = _MECH_RIGID + _BATT_LA


class IbevFlexibleLiIon(PlantModel):
    """IMK-3 / IMT-3: flexible shafts, drag, lithium-ion battery."""

    speed_name = "IMK-3"
    model_id = K.ModelId.IMK3
    battery = "liion"
    flexible = True
    _states = _MECH_FLEX + _BATT_LI


class IbevFlexibleLeadAcid(PlantModel):
    """IMK-4 / IMT-4: flexible shafts, drag, lead-acid battery."""

    speed_name = "IMK-4"
    model_id = K.ModelId.IMK4
    battery = "leadacid"
    flexible = True
    _states = _MECH_FLEX + _BATT_LA


_CLASSES = {c.speed_name: c for c in (SimpleRigid, SimpleFlexible, IbevRigidLiIon,
                                      IbevRigidLeadAcid, IbevFlexibleLiIon,
                                      IbevFlexibleLeadAcid)}


def default_params_for(name: str) -> PlantParams:
    """The default parameter set that fits model ``name`` (lithium-ion for simple models)."""
    from .params import default_params

    return default_params(chemistry_of(name))


def make_model(name: str, params: PlantParams = None) -> PlantModel:
    """Model ``name`` (one of :data:`MODEL_NAMES`) on ``params`` (default: the matching set)."""
    check_model_name(name)
    if params is None:
        params = default_params_for(name)
    return _CLASSES[TWIN.get(name, name)](name, params)
