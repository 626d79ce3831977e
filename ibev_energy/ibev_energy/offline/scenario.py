"""A closed-loop run, built: the scenario, its vehicle, the design, the objects of one run
and the report (pure: no DDS). Both offline engines
(:mod:`ibev_energy.offline.reference_engine`, :mod:`ibev_energy.offline.fastloop`) run what
:func:`build` returns; :mod:`ibev_energy.offline.runner` picks one.

Construction (:func:`build`): the plant ``Plant(make_model(plant), default_params_for(plant),
dt_s, NoiseSpec(r_vv, noise), seed)``; the design ``linearize(design_model,
default_params_for(design_model), speed_kmh=60)`` (a scenario's ``vehicle`` and
``overrides`` replace those parameter sets, :func:`vehicle_params`); the controller
:func:`make_controller` (LQI, LQI with feedforward, or PI, with the plant's drive current
limits in the anti-windup); the estimator ``make_estimator(kind, lin, dt_s, r_ww, r_vv,
x0=plant.state_as(lin.state_names))`` (the true initial state: standstill, full battery);
``Reference(load_cycle(cycle), dt_s)``.

Design model and plant
----------------------
The paper designs every controller on one model and tests it on a nonlinear IBEV plant.
``ibev_msgs_py.catalogue.DESIGN_PLANT`` is that pairing: SMK-1 -> IMK-1, SMK-2 -> IMK-3,
IMK-k -> IMK-k, and the torque twins likewise. ``model`` names the design model;
``design_model`` and ``plant`` override either side independently. The design is the LQI
(or PI) on ``ibev_plant.linearize.linearize(design_model, params, speed_kmh=60)``, the
paper's operating point "steady cruise at 60 km/h".

Report statistics (:func:`make_report`) use the step samples (and the drive-quality and
estimation-error blocks, :data:`REPORT_BLOCKS`, ``docs/drive_quality.md``): speed error
``ref.speed_mps(k) - m_k.speed_mps`` (true speed, not the noisy y) for ``speed_rmse_kmh``
and ``speed_max_err_kmh``; ``saturated_s = dt_s * #(steps with a saturated command)``;
``current_limited_s`` / ``power_limited_s`` / ``speed_limited_s`` / ``regen_limited_s = dt_s *
#(samples in which the drive's motoring current / motoring power / motor speed /
regeneration current limit had changed the previous command's voltage)``
(``ibev_plant.kernels.limiter_side``); energies, J1-J4 and the distance are the plant's own
quadrature states over [0, t_n]; ``soc_start`` from m_0, ``soc_end`` at t_n.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

# STANDSTILL_MPS: the standstill threshold of lqi_ff (m/s), defined with the law, re-exported
from ibev_controller.lqi import STANDSTILL_MPS  # noqa: F401
from ibev_energy.offline import overrides as ov
from ibev_energy.metrics.indices import EnergyTotals
from ibev_msgs_py import catalogue, provenance

#: The twelve design models a run accepts, and the choices of a run (the catalogue's).
MODELS = catalogue.MODEL_NAMES
ESTIMATORS = catalogue.RUN_ESTIMATORS
CONTROLLERS = catalogue.CONTROLLERS
ENGINES = ("fast", "reference")
#: Which vehicle the controller is designed on: the run's own (``redesign``) or the design
#: model's default parameter set whatever the run's vehicle (``nominal``).
DESIGNS = ("redesign", "nominal")

#: Operating point of the linearized design model (the paper's steady cruise).
DESIGN_SPEED_KMH = 60.0

#: Keys of the report, in output order (``ibev-sim --json``).
REPORT_KEYS = (
    "model", "design_model", "plant", "cycle", "estimator", "controller", "noise", "seed",
    "rate_hz", "engine", "duration_s", "distance_km", "J1", "J2", "J3", "J4", "E1_V2s",
    "E2_Wh", "E3_Wh", "E4_Wh", "E4_traction_Wh", "E4_regen_Wh", "friction_brake_Wh",
    "Wh_per_km", "soc_start", "soc_end", "soc_change", "speed_rmse_kmh",
    "speed_max_err_kmh", "saturated_s", "current_limited_s", "power_limited_s",
    "speed_limited_s", "regen_limited_s", "steps",
    "wall_s",
) + provenance.KEYS
# wall_s: seconds of build (linearization, design, filter, reference) + the loop; the
# imports and, for the fast engine, loading the compiled loop are done before the clock.

#: Nested blocks after :data:`REPORT_KEYS` (every report producer writes them, with the same
#: keys: ``docs/drive_quality.md``); not in sweep rows, which are flat.
REPORT_BLOCKS = ("drive_quality", "estimation_error", "estimation_error_without_truth")


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run.

    Attributes
    ----------
    model : str
        Design model (one of :data:`MODELS`); ``design_model`` overrides it.
    cycle : str
        Cycle name known to ``ibev_profiles.cycles.load_cycle`` (``flat``, ``nedc``,
        ``wltc3b`` ...) or a CSV path.
    design_model, plant : str or None
        Override the design model / the plant; ``None``: ``model`` and its
        ``ibev_msgs_py.catalogue.DESIGN_PLANT``.
    estimator : str
        One of :data:`ESTIMATORS` (``none``: the controller sees the true state).
    controller : str
        ``lqi`` or ``pi``.
    noise : bool
        Measurement noise on y (R_vv = ``r_vv``), seeded with ``seed``.
    seed : int
        Seed of the plant's noise generator (>= 0).
    rate_hz : float
        Control rate (1 .. 10000 Hz).
    r_ww, r_vv : float
        Estimator noise covariances (the paper: 0.2 and 0.2); ``r_vv`` is also the
        measurement noise variance of the plant.
    grade_frac : float or None
        Constant road grade (rise/run) added to the cycle; ``None``: the cycle's own.
    vehicle : str or None
        Path of a vehicle parameter file (tagged YAML, as
        ``ibev_plant/data/molina_itb3_liion.yaml``) for the plant; ``None``: the plant
        model's default set (``ibev_plant.models.default_params_for``).
    overrides : tuple of (str, float)
        Vehicle parameters replaced by name (``(("vehicle.m_v_kg", 800.0),)``, see
        :mod:`ibev_energy.offline.overrides`); a mapping is accepted and stored as sorted pairs.
    design : {"redesign", "nominal"}
        ``redesign``: linearization and controller design on the run's vehicle (``vehicle``
        and ``overrides``); ``nominal``: on the design model's default set, as if the
        controller had been designed once for the nominal car.
    lqi_q_int, lqi_r : float or None
        The LQI's weights (``lqi``, ``lqi_ff``, and the ``pi`` tuned on it): the integrator's
        weight in Q_z and R_z, both > 0, in the coordinates of the design's weight rule
        (normalised: 1 and 1 are the default design, bit for bit). ``None``: the rule's own.

    With ``vehicle`` None, no overrides and no weights a run is the run it was before
    these fields existed (same objects, same report, same ``params_sha256``).
    """

    model: str = "IMK-1"
    cycle: str = "flat"
    design_model: Optional[str] = None
    plant: Optional[str] = None
    estimator: str = catalogue.DEFAULT_ESTIMATOR
    controller: str = catalogue.DEFAULT_CONTROLLER
    noise: bool = False
    seed: int = 0
    rate_hz: float = 100.0
    r_ww: float = 0.2
    r_vv: float = 0.2
    grade_frac: Optional[float] = None
    vehicle: Optional[str] = None
    overrides: Tuple[Tuple[str, float], ...] = ()
    design: str = "redesign"
    lqi_q_int: Optional[float] = None
    lqi_r: Optional[float] = None

    def __post_init__(self):
        # one canonical form (sorted pairs), so equal overrides compare and hash equal
        object.__setattr__(self, "overrides", ov.normalise(self.overrides))
        catalogue.accepted("design", self.design, DESIGNS)
        if self.vehicle is not None and (not isinstance(self.vehicle, str) or not self.vehicle):
            raise ValueError(f"vehicle: {self.vehicle!r}, accepted a vehicle file path or None")
        catalogue.accepted("model", self.model, MODELS)
        if self.design_model is not None:
            catalogue.accepted("design_model", self.design_model, MODELS)
        if self.plant is not None:
            catalogue.accepted("plant", self.plant, MODELS)
        catalogue.accepted("estimator", self.estimator, ESTIMATORS)
        catalogue.accepted("controller", self.controller, CONTROLLERS)
        if not isinstance(self.cycle, str) or not self.cycle:
            raise ValueError(f"cycle: {self.cycle!r}, accepted a cycle name or CSV path")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed: {self.seed!r}, accepted an integer >= 0")
        if not (1.0 <= float(self.rate_hz) <= 10000.0):
            raise ValueError(f"rate_hz: {self.rate_hz!r}, accepted [1, 10000] Hz")
        for name in ("r_ww", "r_vv"):
            v = getattr(self, name)
            if not (float(v) > 0.0 and math.isfinite(float(v))):
                raise ValueError(f"{name}: {v!r}, accepted a finite variance > 0")
        for name in ("lqi_q_int", "lqi_r"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not (float(v) > 0.0 and math.isfinite(float(v)))):
                raise ValueError(f"{name}: {v!r}, accepted a finite weight > 0 or None "
                                 f"(the design rule's own)")
        if self.grade_frac is not None and not (-0.5 <= float(self.grade_frac) <= 0.5):
            raise ValueError(f"grade_frac: {self.grade_frac!r}, accepted [-0.5, 0.5]")
        dm, pl = self.resolved()
        if catalogue.output_kind(dm) != catalogue.output_kind(pl):
            raise ValueError(f"plant: {pl!r} has a different output "
                             f"({catalogue.output_kind(pl)}) from the design model {dm!r} "
                             f"({catalogue.output_kind(dm)}); pair speed with speed "
                             f"(?MK) and torque with torque (?MT) models")

    def resolved(self):
        """``(design_model, plant)`` names after applying the defaults."""
        dm = self.design_model or self.model
        return dm, (self.plant or catalogue.plant_of(dm))

    def label(self) -> str:
        dm, pl = self.resolved()
        extra = ""
        if self.vehicle is not None:
            extra += f" vehicle={self.vehicle}"
        if self.overrides:
            extra += " " + " ".join(f"{k}={v:g}" for k, v in self.overrides)
        if self.vehicle is not None or self.overrides:
            extra += f" design={self.design}"
        for name in ("lqi_q_int", "lqi_r"):
            if getattr(self, name) is not None:
                extra += f" {name}={getattr(self, name):g}"
        return (f"{dm}->{pl} {self.cycle} {self.estimator}/{self.controller}"
                f"{' noise' if self.noise else ''} seed={self.seed}{extra}")

    def nominal_vehicle(self) -> bool:
        """True when the run uses the default parameter sets (no vehicle file, no
        overrides): then it is exactly the run these options did not change."""
        return self.vehicle is None and not self.overrides


#: Fields added later, with the value that means "as before" (left out of hashes).
_ADDED_FIELD_DEFAULTS = (("vehicle", None), ("overrides", ()), ("design", "redesign"),
                         ("lqi_q_int", None), ("lqi_r", None))


def scenario_fields(scenario: Scenario) -> Dict[str, Any]:
    """The scenario as a plain dict for records and hashes; the fields added later (vehicle,
    weights) are left out where they hold their defaults, so a run without them hashes as it
    always did."""
    d = asdict(scenario)
    for name, default in _ADDED_FIELD_DEFAULTS:
        if d[name] == default:
            del d[name]
    if "overrides" in d:
        d["overrides"] = {k: v for k, v in d["overrides"]}
    return d


@functools.lru_cache(maxsize=None)
def _default_set(kind: str):
    # the sets are frozen; one load per process (a sweep resolves thousands of runs)
    from ibev_plant.params import default_params
    return default_params(kind)


def _check_chemistry(model: str, params, role: str) -> None:
    need = catalogue.battery_of(model)
    if need != "none" and params.battery_kind != need:
        raise ValueError(f"vehicle: {params.name!r} is a {params.battery_kind} vehicle; "
                         f"the {role} model {model} needs a {need} vehicle")


def vehicle_params(scenario: Scenario):
    """``(params_design, params_plant)``: the parameter sets of a run's design and plant.

    The plant: ``scenario.vehicle`` (a file) or the plant model's default set, with
    ``scenario.overrides`` applied. The design: the same vehicle under ``design="redesign"``
    (the design model's default set stands in for a missing file), the design model's
    default set under ``design="nominal"``.

    Raises
    ------
    ValueError
        An unknown or derived parameter name, a value out of range, a vehicle whose battery
        does not fit the plant (or redesigned design) model; FileNotFoundError for a
        missing vehicle file.
    """
    dm, pl = scenario.resolved()
    if scenario.nominal_vehicle():
        return _default_set(catalogue.chemistry_of(dm)), _default_set(catalogue.chemistry_of(pl))
    file_set = ov.load_vehicle(scenario.vehicle) if scenario.vehicle is not None else None
    params_plant = ov.apply(file_set or _default_set(catalogue.chemistry_of(pl)),
                            scenario.overrides)
    _check_chemistry(pl, params_plant, "plant")
    if scenario.design == "nominal":
        params_design = _default_set(catalogue.chemistry_of(dm))
    else:
        params_design = ov.apply(file_set or _default_set(catalogue.chemistry_of(dm)),
                                 scenario.overrides)
        _check_chemistry(dm, params_design, "design")
    return params_design, params_plant


def _cycle_file_sha256(cycle: str, cache: Optional[dict]) -> Optional[str]:
    """SHA-256 of a cycle given as a file (its bytes fix the run, not its path); read once
    per ``cache``. None for a shipped cycle (the code identifies it)."""
    from ibev_profiles.cycles import ALIASES, SHIPPED
    name = cycle.strip().lower()
    if ALIASES.get(name, name) in SHIPPED or not os.path.isfile(cycle):
        return None
    if cache is not None and ("cycle", cycle) in cache:
        return cache[("cycle", cycle)]
    digest = hashlib.sha256(Path(cycle).read_bytes()).hexdigest()
    if cache is not None:
        cache[("cycle", cycle)] = digest
    return digest


#: Parameter sets whose plain form (and canonical JSON) one ``cache`` keeps, the most
#: recently used: the shared nominal sets stay, a sweep's one-off vehicles (about 28 kB
#: each) pass through, so the memo does not grow with the sweep.
PLAIN_MEMO_MAX = 64


def _memo(cache: dict, name: str) -> "collections.OrderedDict":
    memo = cache.get(name)
    if memo is None:
        memo = cache[name] = collections.OrderedDict()
    return memo


def _memo_get(memo, obj):
    hit = memo.get(id(obj))
    if hit is not None and hit[0] is obj:  # the id of a live object: not a reused one
        memo.move_to_end(id(obj))
        return hit[1]
    return None


def _memo_put(memo, obj, value) -> None:
    memo[id(obj)] = (obj, value)
    if len(memo) > PLAIN_MEMO_MAX:
        memo.popitem(last=False)


def plain_params(params, cache: Optional[dict] = None) -> Any:
    """``params`` as plain JSON values (memoised by identity in ``cache``, at most
    :data:`PLAIN_MEMO_MAX` sets: nominal runs share theirs)."""
    from ibev_msgs_py.jsonio import json_safe
    if cache is None:
        return json_safe(asdict(params))
    memo = _memo(cache, "plain_params")
    out = _memo_get(memo, params)
    if out is None:
        out = json_safe(asdict(params))
        _memo_put(memo, params, out)
    return out


def plain_json(plain: Any, cache: Optional[dict] = None) -> str:
    """``provenance.canonical_json`` of ``plain`` (a :func:`plain_params` result), memoised
    by identity in ``cache`` like :func:`plain_params`."""
    if cache is None:
        return provenance.canonical_json(plain)
    memo = _memo(cache, "plain_json")
    text = _memo_get(memo, plain)
    if text is None:
        text = provenance.canonical_json(plain)
        _memo_put(memo, plain, text)
    return text


def scenario_identity(scenario: Scenario, cache: Optional[dict] = None) -> Dict[str, Any]:
    """What fixes a run besides the code: the resolved scenario, both resolved parameter
    sets and a cycle file's SHA-256, as plain JSON values.

    The vehicle file's path is left out (its content is in the parameter sets), so the same
    vehicle under another path is the same run. ``cache``: see :func:`plain_params`.
    """
    params_design, params_plant = vehicle_params(scenario)
    fields = scenario_fields(scenario)
    fields.pop("vehicle", None)
    return {"scenario": fields, "vehicle_design": plain_params(params_design, cache),
            "vehicle_plant": plain_params(params_plant, cache),
            "cycle_sha256": _cycle_file_sha256(scenario.cycle, cache)}


@dataclass
class Setup:
    """Every object of one run, built once from a :class:`Scenario` (both engines use it)."""

    scenario: Scenario
    design_model: str
    plant_model: str
    dt_ns: int
    dt_s: float
    params_design: Any
    params_plant: Any
    lin: Any
    design: Any
    plant: Any
    estimator: Any
    controller: Any
    reference: Any
    cycle: Any
    speed_to_output: float
    n_steps: int
    notes: list = field(default_factory=list)


def import_cores() -> None:
    """Import every core module a run needs, so ``wall_s`` does not include import time
    (scipy.linalg too: the cores import it where they design, not at their top)."""
    import scipy.linalg  # noqa: F401
    import ibev_controller.lqi  # noqa: F401
    import ibev_controller.pi  # noqa: F401
    import ibev_estimator  # noqa: F401
    import ibev_plant.integrate  # noqa: F401
    import ibev_plant.linearize  # noqa: F401
    import ibev_profiles.reference  # noqa: F401


def make_controller(kind: str, lin, params_plant, dt_s: float, design_model: str,
                    q_int: Optional[float] = None, r: Optional[float] = None):
    """The LQI design and the controller object of a run: ``(LqiDesign, controller)``.

    ``q_int``, ``r``: the LQI's integrator weight and R_z in place of those of its default
    weight rule (:attr:`Scenario.lqi_q_int`, :attr:`Scenario.lqi_r`).

    ``lqi``: ``LqiController`` on ``design_lqi(lin)`` (default weighting rule), the paper's
    law, with back-calculation anti-windup on the applied duty the engines hand it (no
    current trip). ``lqi_ff``: ``LqiFfController``, the same design with reference
    feedforward and tracking anti-windup on the applied duty (feedforward current up to the
    drive's ``i_max_a``). ``pi``: a ``PiController`` tuned by ``tune_pi`` to the LQI's rise
    time on the same linear model, fed ``C x_hat``; it gets the drive's motor-current limit
    of the *plant* (``[-inf, i_max_a]``: drive side only, see below) for its anti-windup:
    the drive clips the current, a second actuator limit besides the duty. A ROS controller
    node must build the same objects to reproduce this runner's energies.
    """
    from ibev_controller.lqi import LqiController, default_weight_rule, design_lqi
    catalogue.accepted("controller", kind, CONTROLLERS)
    # given weights move the default rule's, they do not switch the rule to raw
    rule = None if r is None else default_weight_rule(lin, design_model)
    design = design_lqi(lin, dt_s=dt_s, model=design_model, weights=rule, r=r, q_int=q_int)
    mp = params_plant.motor
    # drive side only: below -i_regen_max_a the plant's friction brake supplies the missing
    # braking, so the regen limit is no actuator limit (freezing the integrator there kept
    # the command from asking for the brake: WLTC 3b distance +0.7 % with the normalised LQI)
    limits = (-math.inf, mp.i_max_a)
    if kind == "lqi":
        return design, LqiController(design, dt_s=dt_s)
    if kind == "lqi_ff":
        from ibev_controller.lqi import make_lqi_ff
        return design, make_lqi_ff(design, lin, mp.i_max_a, dt_s, p_max_w=mp.p_max_w,
                                   k_e_vs_per_rad=mp.k_e_vs_per_rad)
    from ibev_controller.pi import PiController, tune_pi
    gains = tune_pi(design, lin.A, lin.B)
    i_index = list(design.state_names).index("i_m_a")
    return design, PiController.from_gains(gains, dt_s, C=design.C, i_limits_a=limits,
                                           i_index=i_index)


def build(scenario: Scenario) -> Setup:
    """Construct plant, linear design, controller, estimator and reference of a scenario."""
    from ibev_msgs_py.contract import dt_ns_from_rate
    from ibev_plant.integrate import NoiseSpec, Plant
    from ibev_plant.linearize import linearize
    from ibev_plant.models import make_model
    from ibev_profiles.cycles import load_cycle
    from ibev_profiles.reference import Reference

    dm, pl = scenario.resolved()
    dt_ns = dt_ns_from_rate(scenario.rate_hz)
    dt_s = dt_ns * 1e-9
    params_design, params_plant = vehicle_params(scenario)
    lin = linearize(dm, params_design, speed_kmh=DESIGN_SPEED_KMH)
    plant_model = make_model(pl, params_plant)
    noise = NoiseSpec(r_vv=scenario.r_vv, enabled=bool(scenario.noise))
    plant = Plant(plant_model, params_plant, dt_s, noise=noise, seed=int(scenario.seed))
    plant.reset()

    cyc = load_cycle(scenario.cycle)
    ref = Reference(cyc, dt_s, grade=scenario.grade_frac)
    speed_to_output = float(lin.speed_to_output)

    design, ctl = make_controller(scenario.controller, lin, params_plant, dt_s, dm,
                                  q_int=scenario.lqi_q_int, r=scenario.lqi_r)

    est = None
    if scenario.estimator != "none":
        from ibev_estimator import make_estimator
        x0 = np.asarray(plant.state_as(list(lin.state_names)), dtype=float)
        # the LinearModel itself, as the estimator node gets it (convention: its own)
        est = make_estimator(scenario.estimator, lin, dt_s, r_ww=scenario.r_ww,
                             r_vv=scenario.r_vv, x0=x0)
    return Setup(scenario=scenario, design_model=dm, plant_model=pl, dt_ns=dt_ns, dt_s=dt_s,
                 params_design=params_design, params_plant=params_plant, lin=lin,
                 design=design, plant=plant, estimator=est, controller=ctl, reference=ref,
                 cycle=cyc, speed_to_output=speed_to_output, n_steps=int(ref.n_steps))


@dataclass
class RunStats:
    """Per-step statistics accumulated by either engine (plain floats)."""

    steps: int = 0
    sq_err_kmh2: float = 0.0
    max_err_kmh: float = 0.0
    saturated_steps: int = 0
    current_limited_steps: int = 0
    regen_limited_steps: int = 0
    power_limited_steps: int = 0
    speed_limited_steps: int = 0
    distance_m: float = 0.0
    soc_start: float = float("nan")
    soc_end: float = float("nan")
    #: ``ibev_energy.metrics.drive_quality.DriveQuality`` fed by the engine (None: not measured)
    dq: Any = None
    #: ``ibev_energy.metrics.estimation_error.EstimationError`` (None: no estimator)
    ee: Any = None


@dataclass
class RunResult:
    """Outcome of one run: ``report`` is the ``ibev-sim --json`` object."""

    report: Dict[str, Any]
    energy: Dict[str, float]
    setup: Setup


def make_report(setup: Setup, energy: Dict[str, float], stats: RunStats, wall_s: float,
                engine: str) -> Dict[str, Any]:
    """Assemble the report dict (keys :data:`REPORT_KEYS`) from the run's figures."""
    sc = setup.scenario
    distance_km = stats.distance_m / 1000.0
    totals = EnergyTotals.from_plant_energy(energy)
    n = max(stats.steps, 1)
    rep: Dict[str, Any] = {
        "model": sc.model, "design_model": setup.design_model, "plant": setup.plant_model,
        "cycle": getattr(setup.cycle, "name", sc.cycle), "estimator": sc.estimator,
        "controller": sc.controller, "noise": bool(sc.noise), "seed": int(sc.seed),
        "rate_hz": float(sc.rate_hz), "engine": engine,
        "duration_s": stats.steps * setup.dt_s, "distance_km": distance_km,
    }
    rep.update(totals.report_fields(distance_km))
    rep.update({
        "soc_start": stats.soc_start, "soc_end": stats.soc_end,
        "soc_change": stats.soc_end - stats.soc_start,
        "speed_rmse_kmh": math.sqrt(stats.sq_err_kmh2 / n),
        "speed_max_err_kmh": stats.max_err_kmh,
        "saturated_s": stats.saturated_steps * setup.dt_s,
        "current_limited_s": stats.current_limited_steps * setup.dt_s,
        "power_limited_s": stats.power_limited_steps * setup.dt_s,
        "speed_limited_s": stats.speed_limited_steps * setup.dt_s,
        "regen_limited_s": stats.regen_limited_steps * setup.dt_s,
        "steps": int(stats.steps), "wall_s": float(wall_s),
    })
    rep.update(provenance.report_fields(resolved_parameters(setup)))
    out = {k: rep[k] for k in REPORT_KEYS}
    out.update(quality_blocks(setup, stats))
    return out


def drive_quality_of(setup: Setup):
    """A fresh drive-quality accumulator for a run, fed by an engine step by step."""
    from ibev_energy.metrics.drive_quality import DriveQuality

    vq = vehicle_quality_of(setup)
    return DriveQuality(None, setup.dt_s, vq.road_load, wltc=vq.wltc)


def vehicle_quality_of(setup: Setup):
    """Road load, rated power and WLTC check of the run's plant vehicle."""
    from ibev_energy.metrics.drive_quality import vehicle_quality

    return vehicle_quality(setup.params_plant, setup.plant_model,
                           getattr(setup.cycle, "name", setup.scenario.cycle))


def estimation_error_of(setup: Setup):
    """Estimation-error statistics of a run (None without an estimator)."""
    from ibev_energy.metrics.estimation_error import EstimationError

    if setup.estimator is None:
        return None
    m = setup.plant.model
    return EstimationError(setup.lin.state_names, m.state_names, m.state_units)


def quality_blocks(setup: Setup, stats: RunStats) -> Dict[str, Any]:
    """The :data:`REPORT_BLOCKS` of a run from what its engine accumulated."""
    from ibev_energy.metrics.drive_quality import report_block

    ee = stats.ee
    return {
        "drive_quality": (report_block(stats.dq.result(), vehicle_quality_of(setup))
                          if stats.dq is not None else None),
        "estimation_error": ee.report() if ee is not None else {},
        "estimation_error_without_truth": ee.without_truth() if ee is not None else [],
    }


def resolved_parameters(setup: Setup) -> Dict[str, Any]:
    """Everything that fixes a run's result besides the code: the scenario (its vehicle
    file and overrides included, :func:`scenario_fields`) and both resolved vehicle
    parameter sets (what the report's ``params_sha256`` hashes)."""
    return {"scenario": scenario_fields(setup.scenario), "vehicle_design": setup.params_design,
            "vehicle_plant": setup.params_plant}


def trace_columns(setup: Setup):
    """Columns of the per-step trace (reference engine and fast engine write the same), one
    row per control step k: ``t_s`` (k dt), ``ref_speed_mps`` and ``speed_mps`` (reference
    and driven vehicle speed), ``y`` and ``r_output`` (the measured output of the sample of
    step k, noise included, and its reference, in output units: rad/s of the motor for a
    speed model, N*m for a torque model), ``u_c`` (the command, duty), ``saturated`` (1: the law clipped it), ``v_b_v``,
    ``i_b_a``, ``soc_frac``, ``i_m_a`` (battery voltage and current, state of charge, motor
    current of the sample of step k), ``u_applied`` (the duty the drive applied for the
    command of step k-1, ``V_m / (K_c V_b)``; NaN at step 0, before any command),
    ``limit_side`` (``ibev_plant.kernels.Limit``: which drive limit cut the command, 0 none)
    and ``xhat_<state>`` (the estimate after the update with the sample of step k, in the
    state's own unit).
    """
    names = [f"xhat_{s}" for s in setup.lin.state_names]
    return ["t_s", "ref_speed_mps", "speed_mps", "y", "r_output", "u_c", "saturated",
            "v_b_v", "i_b_a", "soc_frac", "i_m_a", "u_applied", "limit_side"] + names


def scenario_dict(scenario: Scenario) -> Dict[str, Any]:
    """Plain dict of a scenario (for sweep records), every field included."""
    return asdict(scenario)
