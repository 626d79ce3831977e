"""The project's vocabulary, defined once: models, pairings, chemistries, estimator and
controller kinds (pure, no imports beyond the standard library).

Every package reads these names from here, so the cores never need each other to agree on
what "IMK-2" is or which battery it has. Paper Table 1 is the source of the model names and
chemistries; the design/plant pairing is the paper's Section V.
"""

from __future__ import annotations

from typing import Dict, Iterable, Tuple

#: Speed-control models of Table 1 (output omega_m in rad/s).
SPEED_MODELS: Tuple[str, ...] = ("SMK-1", "SMK-2", "IMK-1", "IMK-2", "IMK-3", "IMK-4")
#: Torque-control twins (output T_m in N*m); each shares its dynamics with a speed model.
TORQUE_MODELS: Tuple[str, ...] = ("SMT-1", "SMT-2", "IMT-1", "IMT-2", "IMT-3", "IMT-4")
#: The twelve accepted model names.
MODEL_NAMES: Tuple[str, ...] = SPEED_MODELS + TORQUE_MODELS
#: Torque twin -> speed twin (``IMT-1`` -> ``IMK-1``).
TWIN: Dict[str, str] = dict(zip(TORQUE_MODELS, SPEED_MODELS))

#: Design model -> the nonlinear plant the paper closes the loop on: the simple models
#: (ideal source, rigid or flexible shaft) are tested on the integrated model with the same
#: shaft and a lithium-ion battery; every integrated model on itself.
DESIGN_PLANT: Dict[str, str] = {
    "SMK-1": "IMK-1", "SMK-2": "IMK-3",
    "IMK-1": "IMK-1", "IMK-2": "IMK-2", "IMK-3": "IMK-3", "IMK-4": "IMK-4",
    "SMT-1": "IMT-1", "SMT-2": "IMT-3",
    "IMT-1": "IMT-1", "IMT-2": "IMT-2", "IMT-3": "IMT-3", "IMT-4": "IMT-4",
}

#: The two reconstructed vehicle parameter sets (``ibev_plant/data/molina_itb3_<kind>.yaml``).
BATTERY_KINDS: Tuple[str, ...] = ("liion", "leadacid")
#: Vehicle families: one parameter set per chemistry, ``ibev_plant/data/<family>_<kind>.yaml``.
#: ``molina_itb3``: the vehicle-plausible car (drive cycles, the default of every run);
#: ``paper_fit``: the set fitted to the printed matrices (the paper's own tests).
VEHICLE_FAMILIES: Tuple[str, ...] = ("molina_itb3", "paper_fit")
DEFAULT_VEHICLE: str = "molina_itb3"
PAPER_FIT_VEHICLE: str = "paper_fit"
#: Every accepted vehicle name: the families, then their members ``<family>_<kind>``.
VEHICLE_NAMES: Tuple[str, ...] = VEHICLE_FAMILIES + tuple(
    f"{fam}_{kind}" for fam in VEHICLE_FAMILIES for kind in BATTERY_KINDS)

#: Every estimator the cores build (``ibev_estimator.make_estimator``); ``none`` passes the
#: true state through (a ROS run without an estimator has no estimator node).
ESTIMATOR_KINDS: Tuple[str, ...] = ("kalman", "kalman_tv", "kalman_im", "luenberger4",
                                    "luenberger5", "none")
#: The estimator choices of a closed-loop run, offline (``ibev-sim``) and over ROS
#: (``run_cycle.sh``; ``none``: no estimator node, the controller reads the true plant
#: state). ``kalman_tv`` is not offered: the fused offline loop replays stationary gains
#: only, and a run's offline and ROS results must stay equal.
RUN_ESTIMATORS: Tuple[str, ...] = ("kalman", "kalman_im", "luenberger4", "luenberger5", "none")
#: The kinds an estimator node runs (a node always estimates something).
NODE_ESTIMATORS: Tuple[str, ...] = tuple(k for k in ESTIMATOR_KINDS if k != "none")
#: Estimators that predict with the duty the drive applied (``kalman``: the paper's filter on
#: ``y``; ``kalman_im``: also corrected with the drive's measured current): their node reads
#: ``plant/motor`` of each step and no ``control/command``.
APPLIED_INPUT_ESTIMATORS: Tuple[str, ...] = ("kalman", "kalman_im")
#: Control laws of a run (offline and over ROS) and of the controller node: the paper's LQI
#: with integral action (``ibev_controller.lqi.LqiController``), the PI baseline, and the LQI with reference feedforward and
#: tracking anti-windup on the applied duty (``ibev_controller.lqi.LqiFfController``).
CONTROLLERS: Tuple[str, ...] = ("lqi", "pi", "lqi_ff")
#: Control laws that take the applied duty of the step (``plant/motor``) besides estimate
#: and reference (their back-calculation anti-windup tracks it).
APPLIED_INPUT_CONTROLLERS: Tuple[str, ...] = ("lqi", "lqi_ff")
#: The paper's law and estimator (its LQI structure and weights, no feedforward; the
#: Kalman filter on the motor speed), with anti-windup on the applied duty and the filter
#: predicting with it: what the reproduction runs.
PAPER_CONTROLLER: str = "lqi"
PAPER_ESTIMATOR: str = "kalman"
#: The default of a drive-cycle run (``ibev-sim``, ``run_cycle.sh``, sweeps): the law with
#: reference feedforward and applied-duty anti-windup, and the estimator that predicts with
#: the applied duty and measures the motor current (docs/control_laws.md), so that designs
#: compared on a cycle drive it equally well.
DEFAULT_CONTROLLER: str = "lqi_ff"
DEFAULT_ESTIMATOR: str = "kalman_im"


def accepted(field: str, value: str, choices: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``choices``; else raise ``ValueError`` naming the
    field, the value and what is accepted."""
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{field}: {value!r} is not accepted; accepted: {', '.join(choices)}")
    return value


def check_model(name: str, field: str = "model") -> str:
    """Return ``name`` if it is one of :data:`MODEL_NAMES`; else fail naming the twelve."""
    return accepted(field, name, MODEL_NAMES)


def speed_twin(name: str) -> str:
    """The speed model sharing dynamics with ``name`` (``IMT-1`` -> ``IMK-1``; speed models
    map to themselves)."""
    return TWIN.get(check_model(name), name)


def output_kind(name: str) -> str:
    """``"torque"`` for the SMT/IMT models, ``"speed"`` for the SMK/IMK models."""
    return "torque" if check_model(name) in TORQUE_MODELS else "speed"


def battery_of(name: str) -> str:
    """The battery dynamics model ``name`` integrates: ``"none"`` for the simple models
    (ideal 72 V source), ``"leadacid"`` for IMK/IMT-2 and -4, ``"liion"`` for -1 and -3."""
    twin = speed_twin(name)
    if twin.startswith("SM"):
        return "none"
    return "leadacid" if twin[-1] in "24" else "liion"


def chemistry_of(name: str) -> str:
    """The parameter set (one of :data:`BATTERY_KINDS`) model ``name`` runs on: its own
    battery, and the lithium-ion vehicle for the simple models, which have none."""
    kind = battery_of(name)
    return "leadacid" if kind == "leadacid" else "liion"


def plant_of(design: str) -> str:
    """The plant the paper tests a design made on model ``design`` on (:data:`DESIGN_PLANT`)."""
    return DESIGN_PLANT[check_model(design, "design_model")]


def vehicle_member(name: str, model: str) -> str:
    """The parameter-set name a run of plant ``model`` uses for vehicle ``name``.

    A family (:data:`VEHICLE_FAMILIES`) gives its member of the model's chemistry
    (``paper_fit`` with ``IMK-2`` -> ``paper_fit_leadacid``); a member is returned as is.
    """
    accepted("vehicle", name, VEHICLE_NAMES)
    if name in VEHICLE_FAMILIES:
        return f"{name}_{chemistry_of(model)}"
    return name


def vehicle_family(name: str) -> str:
    """The family of a vehicle name (a family maps to itself)."""
    accepted("vehicle", name, VEHICLE_NAMES)
    return name if name in VEHICLE_FAMILIES else name.rsplit("_", 1)[0]
