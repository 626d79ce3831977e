"""Parameter sets of the plant: frozen, validated dataclasses loaded from tagged YAML.

Every YAML value is written as
``{value: ..., tag: printed|derived|assumed|fitted, source|reason: ...}`` so each number says
where it came from; ``assumed`` values must carry a ``reason``, the others a ``source``.
``fitted`` values come from the least-squares fit of :mod:`ibev_plant.fit` to the paper's
printed matrices; their ``source`` names the printed features that determine them and an
optional ``residual`` says how well those features are met. An ``assumed`` value may also
carry a plausible range, ``range: [lo, hi]`` with its ``range_reason`` (what the ensemble
of ``ibev-reproduce --ensemble`` samples); the range must contain the value and lie inside
the field's accepted range. Files without ranges load as before. The canonical files are
package data: ``ibev_plant/data/molina_itb3_{liion,leadacid}.yaml`` (the default everywhere) and
``ibev_plant/data/paper_fit_{liion,leadacid}.yaml`` (:func:`named_params`).

Validation happens in ``__post_init__``: every error names the section and field, the value
and the accepted range (or accepted names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np
import yaml

from ibev_msgs_py.catalogue import BATTERY_KINDS

from . import kernels as K

#: libyaml's safe loader where PyYAML has it (about 10x faster; same resolver, so the same
#: values), the pure-Python one otherwise.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

DATA_DIR = Path(__file__).resolve().parent / "data"
TAGS = ("printed", "derived", "assumed", "fitted")
#: Tags whose entries must name a ``source`` (``assumed`` names a ``reason`` instead).
SOURCED_TAGS = ("printed", "derived", "fitted")
INVERTER_MODELS = ("power_balance", "paper_17")


def _rng(lo: float, hi: float, unit: str):
    """Dataclass field with an accepted closed range [lo, hi] and a unit (metadata)."""
    return field(metadata={"range": (lo, hi), "unit": unit})


def _limit(lo: float, unit: str):
    """Dataclass field of a drive limit: a number >= lo, or inf for no limit (metadata)."""
    return field(metadata={"range": (lo, math.inf), "unit": f"{unit} (inf = no limit)"})


def _validate(obj: Any, section: str) -> None:
    for f in fields(obj):
        if "range" not in f.metadata:
            continue
        lo, hi = f.metadata["range"]
        val = getattr(obj, f.name)
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise TypeError(f"{section}.{f.name}: expected a number in [{lo}, {hi}] "
                            f"{f.metadata['unit']}, got {val!r}")
        finite_ok = math.isfinite(float(val)) or (hi == math.inf and float(val) == hi)
        if not (finite_ok and lo <= float(val) <= hi):
            raise ValueError(f"{section}.{f.name} = {val!r} is outside the accepted range "
                             f"[{lo}, {hi}] {f.metadata['unit']}")


@dataclass(frozen=True)
class MotorParams:
    """BLDC motor (3)-(4) and its drive (PWM gain (18), current, power and speed limiter).

    ``p_max_w`` bounds the motoring shaft power ``k_e omega_m i_m`` (the limiter lowers the
    motoring current limit to ``p_max_w / (k_e omega_m)`` above the base speed
    ``p_max_w / (k_t i_max_a)``); above ``n_max_rpm`` no motoring current flows, reached by a
    linear ramp over the last ``n_taper_rpm``. ``p_cont_w`` (continuous rating) is recorded
    for reference and not used by the model (it has no thermal state).
    """

    k_t_nm_per_a: float = _rng(1e-3, 10.0, "N*m/A")
    k_e_vs_per_rad: float = _rng(1e-3, 10.0, "V*s/rad")
    r_m_ohm: float = _rng(1e-5, 10.0, "ohm")
    l_m_h: float = _rng(1e-6, 1.0, "H")
    j_m_kgm2: float = _rng(1e-5, 10.0, "kg*m^2")
    b_m_nms_per_rad: float = _rng(0.0, 10.0, "N*m*s/rad")
    k_c: float = _rng(0.01, 10.0, "1")
    i_max_a: float = _rng(1.0, 1e4, "A")
    i_regen_max_a: float = _rng(0.0, 1e4, "A")
    tau_current_loop_s: float = _rng(1e-4, 1.0, "s")
    p_max_w: float = _limit(1.0, "W")
    p_cont_w: float = _limit(1.0, "W")
    n_max_rpm: float = _limit(1.0, "rpm")
    n_taper_rpm: float = _rng(1e-3, 1e5, "rpm")

    def __post_init__(self):
        _validate(self, "motor")
        if not self.p_cont_w <= self.p_max_w:
            raise ValueError(f"motor.p_cont_w = {self.p_cont_w!r} must not exceed motor.p_max_w "
                             f"= {self.p_max_w!r} (continuous rating <= peak rating)")
        if not self.n_taper_rpm < self.n_max_rpm:
            raise ValueError(f"motor.n_taper_rpm = {self.n_taper_rpm!r} must be below "
                             f"motor.n_max_rpm = {self.n_max_rpm!r} (the ramp ends at n_max)")
        if abs(self.k_e_vs_per_rad - self.k_t_nm_per_a) > 1e-12 * self.k_t_nm_per_a:
            raise ValueError(
                f"motor.k_e_vs_per_rad = {self.k_e_vs_per_rad!r} must equal motor.k_t_nm_per_a "
                f"= {self.k_t_nm_per_a!r} (SI units: energy conservation of the motor)")


@dataclass(frozen=True)
class GearTrainParams:
    """Rigid gear train (5) and Appendix A: ratios, inertias and viscous friction."""

    n_g: float = _rng(0.1, 50.0, "1")  # gearbox ratio (motor : propeller shaft)
    n_t: float = _rng(0.1, 50.0, "1")  # final-drive ratio (propeller : wheel)
    j_t_kgm2: float = _rng(1e-5, 10.0, "kg*m^2")  # final drive, at the propeller-shaft speed
    b_t_nms_per_rad: float = _rng(0.0, 10.0, "N*m*s/rad")
    j_w_kgm2: float = _rng(1e-3, 100.0, "kg*m^2")  # all four wheels
    b_w_nms_per_rad: float = _rng(0.0, 100.0, "N*m*s/rad")

    def __post_init__(self):
        _validate(self, "gear")

    @property
    def n(self) -> float:
        """Overall ratio motor speed / wheel speed."""
        return self.n_g * self.n_t


@dataclass(frozen=True)
class FlexibleShaftParams:
    """Torsional stiffness and damping of the propeller shaft and drive shafts (6)-(8)."""

    k_ps_nm_per_rad: float = _rng(1.0, 1e7, "N*m/rad")
    b_ps_nms_per_rad: float = _rng(0.0, 1e4, "N*m*s/rad")
    k_ds_nm_per_rad: float = _rng(1.0, 1e7, "N*m/rad")
    b_ds_nms_per_rad: float = _rng(0.0, 1e4, "N*m*s/rad")

    def __post_init__(self):
        _validate(self, "shaft")


@dataclass(frozen=True)
class VehicleParams:
    """Longitudinal vehicle and road (Appendix A) and the friction brake."""

    # down to 1 kg: the set fitted to the printed matrices is a low-inertia drive of about
    # 20 kg equivalent mass (MODELS.md, "Second parameter set")
    m_v_kg: float = _rng(1.0, 5e4, "kg")
    r_w_m: float = _rng(0.05, 2.0, "m")
    c_d: float = _rng(0.05, 2.0, "1")
    a_f_m2: float = _rng(0.1, 20.0, "m^2")
    rho_air_kgpm3: float = _rng(0.5, 2.0, "kg/m^3")
    c_rr: float = _rng(0.0, 0.1, "1")
    g_mps2: float = _rng(9.0, 10.5, "m/s^2")
    k_tk: float = _rng(0.0, 10.0, "m")  # curvature constant: F_tk = m g k_tk / R
    r_curve_m: float = _rng(1.0, 1e9, "m")
    v_eps_mps: float = _rng(1e-4, 1.0, "m/s")  # smoothing of sign(v) for rolling/brake
    t_brake_max_nm: float = _rng(0.0, 1e5, "N*m")  # friction brake, at the wheels

    def __post_init__(self):
        _validate(self, "vehicle")

    @property
    def k_d(self) -> float:
        """Drag constant K_d = rho C_d A_f / 2, N/(m/s)^2."""
        return 0.5 * self.rho_air_kgpm3 * self.c_d * self.a_f_m2


@dataclass(frozen=True)
class ChargeLimits:
    """Regenerative charging acceptance of a pack (current, voltage and SOC limits)."""

    i_charge_max_a: float = _rng(0.0, 1e4, "A")
    v_charge_max_v: float = _rng(1.0, 1e4, "V")
    v_taper_v: float = _rng(1e-3, 100.0, "V")
    soc_charge_max_frac: float = _rng(0.0, 1.0, "1")
    soc_taper_frac: float = _rng(1e-4, 1.0, "1")

    def __post_init__(self):
        _validate(self, "battery.charge")


@dataclass(frozen=True)
class LiIonParams:
    """Lithium-ion pack, 2-RC Thevenin model (1) with a linear open-circuit voltage."""

    v_nominal_v: float = _rng(1.0, 1e4, "V")
    capacity_ah: float = _rng(0.1, 1e4, "A*h")
    a0_v: float = _rng(1.0, 1e4, "V")  # OCV at SOC = 0
    a1_v: float = _rng(1.0, 1e4, "V")  # OCV at SOC = 1
    r_d_ohm: float = _rng(0.0, 10.0, "ohm")
    r_t1_ohm: float = _rng(1e-6, 10.0, "ohm")
    c_t1_f: float = _rng(1e-3, 1e8, "F")
    r_t2_ohm: float = _rng(1e-6, 10.0, "ohm")
    c_t2_f: float = _rng(1e-3, 1e8, "F")
    soc_initial_frac: float = _rng(0.0, 1.0, "1")
    charge: ChargeLimits = None  # type: ignore[assignment]

    def __post_init__(self):
        _validate(self, "battery")
        if not self.a1_v > self.a0_v:
            raise ValueError(f"battery.a1_v = {self.a1_v!r} must exceed battery.a0_v = "
                             f"{self.a0_v!r} (OCV rises with SOC)")
        if not isinstance(self.charge, ChargeLimits):
            raise TypeError("battery.charge: a ChargeLimits section is required")


@dataclass(frozen=True)
class LeadAcidParams:
    """Lead-acid pack, equivalent electric network (2) after Ceraolo/Jackey (one RC branch)."""

    v_nominal_v: float = _rng(1.0, 1e4, "V")
    capacity_ah: float = _rng(0.1, 1e4, "A*h")
    e_m0_v: float = _rng(1.0, 1e4, "V")  # OCV at full charge
    k_e_v_per_k: float = _rng(0.0, 10.0, "V/K")  # E_m = E_m0 - K_E (273.15 + theta) (1 - SOC)
    r_00_ohm: float = _rng(1e-6, 10.0, "ohm")
    a_0: float = _rng(-0.9, 10.0, "1")  # R_0 = R_00 (1 + A_0 (1 - SOC))
    r_1_ohm: float = _rng(1e-6, 10.0, "ohm")
    c_1_f: float = _rng(1e-3, 1e9, "F")
    c_theta_j_per_k: float = _rng(1.0, 1e8, "J/K")
    r_theta_k_per_w: float = _rng(1e-5, 100.0, "K/W")
    theta_ambient_c: float = _rng(-40.0, 60.0, "degC")
    soc_initial_frac: float = _rng(0.0, 1.0, "1")
    charge: ChargeLimits = None  # type: ignore[assignment]

    def __post_init__(self):
        _validate(self, "battery")
        if not isinstance(self.charge, ChargeLimits):
            raise TypeError("battery.charge: a ChargeLimits section is required")


@dataclass(frozen=True)
class IntegrationParams:
    """Internal RK4 sub-step bounds (the control period is split into n_sub sub-steps)."""

    substep_rigid_s: float = _rng(1e-5, 0.1, "s")
    substep_flexible_s: float = _rng(1e-5, 0.1, "s")

    def __post_init__(self):
        _validate(self, "integration")


@dataclass(frozen=True)
class PlantParams:
    """One complete, self-consistent vehicle: motor, gear train, shafts, vehicle, battery."""

    name: str
    battery_kind: str
    inverter_model: str
    motor: MotorParams
    gear: GearTrainParams
    shaft: FlexibleShaftParams
    vehicle: VehicleParams
    battery: Union[LiIonParams, LeadAcidParams]
    integration: IntegrationParams
    tags: Mapping[str, str] = field(default_factory=dict, compare=False)
    notes: Mapping[str, str] = field(default_factory=dict, compare=False)
    #: ``section.field`` -> (lo, hi, reason): the plausible range of an assumed value
    ranges: Mapping[str, Tuple[float, float, str]] = field(default_factory=dict, compare=False)

    def __post_init__(self):
        if self.battery_kind not in BATTERY_KINDS:
            raise ValueError(f"battery_kind = {self.battery_kind!r}; accepted: "
                             f"{', '.join(BATTERY_KINDS)}")
        if self.inverter_model not in INVERTER_MODELS:
            raise ValueError(f"inverter_model = {self.inverter_model!r}; accepted: "
                             f"{', '.join(INVERTER_MODELS)}")
        want = LiIonParams if self.battery_kind == "liion" else LeadAcidParams
        if not isinstance(self.battery, want):
            raise TypeError(f"battery: battery_kind {self.battery_kind!r} needs {want.__name__}")

    @property
    def rpm_per_kmh(self) -> float:
        """Motor rpm per km/h of vehicle speed (rigid kinematics)."""
        return self.gear.n / self.vehicle.r_w_m / 3.6 * 60.0 / (2.0 * math.pi)


# ------------------------------------------------------------------------------------------
# YAML loading
# ------------------------------------------------------------------------------------------

_SECTIONS = {
    "motor": MotorParams,
    "gear": GearTrainParams,
    "shaft": FlexibleShaftParams,
    "vehicle": VehicleParams,
    "integration": IntegrationParams,
}


def _field_names(cls) -> Tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.name != "charge")


def _unpack_tagged(section: str, name: str, entry: Any, tags: Dict[str, str],
                   notes: Dict[str, str], ranges: Optional[Dict[str, tuple]] = None) -> Any:
    key = f"{section}.{name}"
    if not isinstance(entry, Mapping) or "value" not in entry:
        raise ValueError(f"{key}: expected a mapping {{value: ..., tag: {'|'.join(TAGS)}}},"
                         f" got {entry!r}")
    tag = entry.get("tag")
    if tag not in TAGS:
        raise ValueError(f"{key}.tag = {tag!r}; accepted: {', '.join(TAGS)}")
    if tag == "assumed" and not str(entry.get("reason", "")).strip():
        raise ValueError(f"{key}: tag 'assumed' requires a 'reason'")
    if tag in SOURCED_TAGS and not str(entry.get("source", "")).strip():
        raise ValueError(f"{key}: tag {tag!r} requires a 'source'")
    tags[key] = tag
    notes[key] = str(entry.get("reason") or entry.get("source"))
    if "range" in entry or "range_reason" in entry:
        if ranges is None:
            raise ValueError(f"{key}.range: not accepted here; accepted on the numeric "
                             f"fields of the motor, gear, shaft, vehicle, battery and "
                             f"integration sections")
        ranges[key] = _unpack_range(key, entry, tag)
    return entry["value"]


def _unpack_range(key: str, entry: Mapping[str, Any], tag: str) -> Tuple[float, float, str]:
    """The ``range: [lo, hi]`` and ``range_reason`` of one entry (checked against the value
    and the field's accepted range once the value itself passed: :func:`_check_ranges`)."""
    if tag != "assumed":
        raise ValueError(f"{key}.range: given on a {tag!r} value; accepted only on 'assumed' "
                         f"values (a printed, derived or fitted number is not a choice)")
    if "range" not in entry:
        raise ValueError(f"{key}.range_reason: given without 'range'; accepted both together")
    raw = entry["range"]
    if (not isinstance(raw, (list, tuple)) or len(raw) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float))
                   or not math.isfinite(float(v)) for v in raw)):
        raise ValueError(f"{key}.range = {raw!r}; accepted [lo, hi], two finite numbers")
    lo, hi = (float(v) for v in raw)
    if lo > hi:
        raise ValueError(f"{key}.range = [{lo:g}, {hi:g}]: min > max; accepted lo <= hi")
    reason = str(entry.get("range_reason", "") or "").strip()
    if not reason:
        raise ValueError(f"{key}.range: requires a 'range_reason' (why these bounds)")
    return lo, hi, reason


def _check_ranges(params: "PlantParams") -> None:
    """Every plausible range contains its value and lies inside its field's accepted range
    (a sampled vehicle must be a valid vehicle at either bound)."""
    for key, (lo, hi, _why) in params.ranges.items():
        *path, name = key.split(".")
        obj = params
        for part in path:
            obj = getattr(obj, part)
        value = getattr(obj, name)
        if not lo <= float(value) <= hi:
            raise ValueError(f"{key}.range = [{lo:g}, {hi:g}] does not contain the value "
                             f"{value!r}; accepted a range with lo <= value <= hi")
        meta = next(f.metadata for f in fields(obj) if f.name == name)
        a, b = meta.get("range", (-math.inf, math.inf))
        if not (a <= lo and hi <= b):
            raise ValueError(f"{key}.range = [{lo:g}, {hi:g}] leaves the accepted range "
                             f"[{a}, {b}] {meta.get('unit', '')}".rstrip())


def _build_section(section: str, cls, raw: Any, tags, notes, extra: Optional[dict] = None,
                   ranges: Optional[Dict[str, tuple]] = None):
    if not isinstance(raw, Mapping):
        raise ValueError(f"{section}: missing section (fields: {', '.join(_field_names(cls))})")
    names = _field_names(cls)
    missing = [n for n in names if n not in raw]
    if missing:
        raise ValueError(f"{section}: missing field(s) {', '.join(missing)}; "
                         f"required: {', '.join(names)}")
    unknown = [k for k in raw if k not in names and k not in (extra or {})]
    if unknown:
        raise ValueError(f"{section}: unknown field(s) {', '.join(map(str, unknown))}; "
                         f"accepted: {', '.join(names)}")
    kwargs = {n: _unpack_tagged(section, n, raw[n], tags, notes, ranges) for n in names}
    if extra:
        kwargs.update(extra)
    return cls(**kwargs)


def params_from_dict(doc: Mapping[str, Any]) -> PlantParams:
    """Build :class:`PlantParams` from the parsed YAML document (see module docstring)."""
    if not isinstance(doc, Mapping):
        raise ValueError("parameter file: expected a YAML mapping at the top level")
    top = ("name", "battery_kind", "inverter_model", "motor", "gear", "shaft", "vehicle",
           "battery", "integration", "description")
    unknown = [k for k in doc if k not in top]
    if unknown:
        raise ValueError(f"parameter file: unknown top-level key(s) {', '.join(map(str, unknown))};"
                         f" accepted: {', '.join(top)}")
    for k in top[:-1]:
        if k not in doc:
            raise ValueError(f"parameter file: missing top-level key {k!r}; required: "
                             f"{', '.join(top[:-1])}")
    tags: Dict[str, str] = {}
    notes: Dict[str, str] = {}
    ranges: Dict[str, tuple] = {}
    kind = doc["battery_kind"]
    if kind not in BATTERY_KINDS:
        raise ValueError(f"battery_kind = {kind!r}; accepted: {', '.join(BATTERY_KINDS)}")
    inv = _unpack_tagged("top", "inverter_model", doc["inverter_model"], tags, notes)
    secs = {s: _build_section(s, cls, doc[s], tags, notes, ranges=ranges)
            for s, cls in _SECTIONS.items()}
    braw = doc["battery"]
    if not isinstance(braw, Mapping) or "charge" not in braw:
        raise ValueError("battery: missing section or its 'charge' sub-section (fields: "
                         f"{', '.join(_field_names(ChargeLimits))})")
    charge = _build_section("battery.charge", ChargeLimits, braw["charge"], tags, notes,
                            ranges=ranges)
    bcls = LiIonParams if kind == "liion" else LeadAcidParams
    battery = _build_section("battery", bcls, {k: v for k, v in braw.items() if k != "charge"},
                             tags, notes, extra={"charge": charge}, ranges=ranges)
    params = PlantParams(name=str(doc["name"]), battery_kind=kind, inverter_model=inv,
                         battery=battery, tags=tags, notes=notes, ranges=ranges, **secs)
    _check_ranges(params)
    return params


def load_params(path: Union[str, Path]) -> PlantParams:
    """Load and validate a parameter file (YAML with tagged values)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"parameter file {str(path)!r} does not exist") from None
    try:
        doc = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError:
        doc = yaml.safe_load(text)  # raises again: the pure-Python parser says what it expected
    return params_from_dict(doc)


def default_params(kind: str = "liion") -> PlantParams:
    """The reconstructed Molina ITB model-3 set: ``"liion"`` or ``"leadacid"``."""
    if kind not in BATTERY_KINDS:
        raise ValueError(f"default_params: kind = {kind!r}; accepted: {', '.join(BATTERY_KINDS)}")
    return load_params(DATA_DIR / f"molina_itb3_{kind}.yaml")


def named_params(name: str) -> PlantParams:
    """A parameter set of the package data by its file stem, e.g. ``"paper_fit_liion"``.

    The accepted names are the ``*.yaml`` files of :data:`DATA_DIR` (the molina sets of
    :func:`default_params` and the paper-fit sets of :mod:`ibev_plant.fit`).
    """
    names = available_params()
    if name not in names:
        raise ValueError(f"named_params: name = {name!r}; accepted: {', '.join(names)}")
    return load_params(DATA_DIR / f"{name}.yaml")


def available_params() -> Tuple[str, ...]:
    """The names :func:`named_params` accepts (sorted file stems of the package data)."""
    return tuple(sorted(p.stem for p in DATA_DIR.glob("*.yaml")))


def vehicle_path(vehicle: Union[str, Path], model: str) -> Path:
    """The parameter file of a vehicle given by name or path, for a plant of ``model``.

    Parameters
    ----------
    vehicle : str or Path
        A vehicle family (``catalogue.VEHICLE_FAMILIES``, e.g. ``paper_fit``: the member of
        the model's chemistry), a member (``paper_fit_leadacid``) or a YAML file path.
    model : str
        The plant model whose battery chooses a family's member (``IMK-2`` -> lead-acid;
        the simple models run on the lithium-ion member).

    Raises
    ------
    ValueError
        ``vehicle`` is neither an accepted name nor an existing file; the message lists the
        names (:func:`vehicle_listing`).
    """
    from ibev_msgs_py import catalogue

    text = str(vehicle)
    if text in catalogue.VEHICLE_NAMES:
        return DATA_DIR / f"{catalogue.vehicle_member(text, model)}.yaml"
    path = Path(text)
    if path.is_file():
        return path
    raise ValueError(f"vehicle: {text!r} is neither a vehicle name nor a file; accepted: "
                     f"{', '.join(catalogue.VEHICLE_NAMES)} (families choose the member of "
                     f"the model's chemistry) or a YAML parameter file")


def vehicle_listing() -> Tuple[dict, ...]:
    """One row per accepted vehicle name: name, kind (family/member), members or file,
    and the set's mass and description (what ``--list-vehicles`` prints)."""
    from ibev_msgs_py import catalogue

    rows = []
    for name in catalogue.VEHICLE_NAMES:
        if name in catalogue.VEHICLE_FAMILIES:
            members = [f"{name}_{k}" for k in BATTERY_KINDS]
            p = load_params(DATA_DIR / f"{members[0]}.yaml")
            rows.append(dict(name=name, kind="family", members=members,
                             default=name == catalogue.DEFAULT_VEHICLE,
                             m_v_kg=p.vehicle.m_v_kg, rpm_per_kmh=p.rpm_per_kmh))
        else:
            p = load_params(DATA_DIR / f"{name}.yaml")
            rows.append(dict(name=name, kind="member", battery_kind=p.battery_kind,
                             file=str(DATA_DIR / f"{name}.yaml"), m_v_kg=p.vehicle.m_v_kg,
                             rpm_per_kmh=p.rpm_per_kmh))
    return tuple(rows)


def with_overrides(params: PlantParams, **sections: Mapping[str, Any]) -> PlantParams:
    """Copy of ``params`` with some fields replaced, e.g. ``motor={"i_max_a": 500.0}``."""
    import dataclasses

    kw = {}
    for sec, changes in sections.items():
        if sec in ("inverter_model", "name"):
            kw[sec] = changes
            continue
        kw[sec] = dataclasses.replace(getattr(params, sec), **dict(changes))
    return dataclasses.replace(params, **kw)


# ------------------------------------------------------------------------------------------
# Packing for the kernels
# ------------------------------------------------------------------------------------------

def pack_params(params: PlantParams) -> np.ndarray:
    """Pack ``params`` into the float64 array of :class:`ibev_plant.kernels.P` (shape (NP,))."""
    m, g, s, v, b = params.motor, params.gear, params.shaft, params.vehicle, params.battery
    p = np.zeros(K.NP)
    P = K.P
    n = g.n
    p[P.K_T] = m.k_t_nm_per_a
    p[P.K_E] = m.k_e_vs_per_rad
    p[P.R_M] = m.r_m_ohm
    p[P.L_M] = m.l_m_h
    p[P.K_C] = m.k_c
    p[P.I_MAX] = m.i_max_a
    p[P.I_REGEN_MAX] = m.i_regen_max_a
    p[P.TAU_CL] = m.tau_current_loop_s
    p[P.J_M] = m.j_m_kgm2
    p[P.B_M] = m.b_m_nms_per_rad
    p[P.J_T] = g.j_t_kgm2
    p[P.B_T] = g.b_t_nms_per_rad
    j_f2 = g.j_w_kgm2 + v.m_v_kg * v.r_w_m ** 2
    p[P.J_F2] = j_f2
    p[P.B_W] = g.b_w_nms_per_rad
    # rigid: Appendix A's J_eq, b_eq plus the vehicle mass, all at the motor shaft
    p[P.J_RIG] = m.j_m_kgm2 + g.j_t_kgm2 / g.n_g ** 2 + j_f2 / n ** 2
    p[P.B_RIG] = m.b_m_nms_per_rad + g.b_t_nms_per_rad / g.n_g ** 2 + g.b_w_nms_per_rad / n ** 2
    p[P.K_PS] = s.k_ps_nm_per_rad
    p[P.B_PS] = s.b_ps_nms_per_rad
    p[P.K_DS] = s.k_ds_nm_per_rad
    p[P.B_DS] = s.b_ds_nms_per_rad
    p[P.N_G] = g.n_g
    p[P.N_T] = g.n_t
    p[P.N] = n
    p[P.R_W] = v.r_w_m
    p[P.M_V] = v.m_v_kg
    p[P.G] = v.g_mps2
    p[P.K_D] = v.k_d
    p[P.C_RR] = v.c_rr
    p[P.F_CURV] = v.m_v_kg * v.g_mps2 * v.k_tk / v.r_curve_m
    p[P.V_EPS] = v.v_eps_mps
    p[P.T_FB_MAX_W] = v.t_brake_max_nm
    p[P.V_NOM] = b.v_nominal_v
    p[P.Q_CAP_C] = b.capacity_ah * 3600.0
    if isinstance(b, LiIonParams):
        p[P.LI_A0] = b.a0_v
        p[P.LI_A1] = b.a1_v
        p[P.LI_RD] = b.r_d_ohm
        p[P.LI_RT1] = b.r_t1_ohm
        p[P.LI_CT1] = b.c_t1_f
        p[P.LI_RT2] = b.r_t2_ohm
        p[P.LI_CT2] = b.c_t2_f
    else:
        p[P.LA_EM0] = b.e_m0_v
        p[P.LA_KE] = b.k_e_v_per_k
        p[P.LA_R00] = b.r_00_ohm
        p[P.LA_A0] = b.a_0
        p[P.LA_R1] = b.r_1_ohm
        p[P.LA_C1] = b.c_1_f
        p[P.LA_CTH] = b.c_theta_j_per_k
        p[P.LA_RTH] = b.r_theta_k_per_w
        p[P.LA_THA] = b.theta_ambient_c
    c = b.charge
    p[P.I_CH_MAX] = c.i_charge_max_a
    p[P.V_CH_MAX] = c.v_charge_max_v
    p[P.V_TAPER] = c.v_taper_v
    p[P.SOC_CH_MAX] = c.soc_charge_max_frac
    p[P.SOC_TAPER] = c.soc_taper_frac
    p[P.IB_MODE] = 0.0 if params.inverter_model == "power_balance" else 1.0
    rpm = 2.0 * math.pi / 60.0
    p[P.P_MAX] = m.p_max_w
    p[P.OMEGA_MAX] = m.n_max_rpm * rpm
    p[P.OMEGA_TAPER] = m.n_taper_rpm * rpm
    return p
