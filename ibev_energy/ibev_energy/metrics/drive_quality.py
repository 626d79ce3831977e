"""How well a run drove its cycle: WLTP tolerance band, SAE J2951 ratings, WLTC class.

Energy figures of two controllers are comparable only when both drove the trace equally
well, so every run gets these figures beside its energies (definitions, sources and our own
choices: ``docs/drive_quality.md``):

* **WLTP tolerance band** (Regulation (EU) 2017/1151, Annex XXI, Sub-Annex 6, 2.6.8.3.1):
  at every control step the driven speed must lie within [lowest reference point within
  +-1 s minus 2 km/h, highest point within +-1 s plus 2 km/h]. Maximal runs of
  out-of-band steps are *excursions*; one during which the drive was at a limit at every
  step is ``full_load`` (the vehicle could not do more), any other is ``control``.
* **SAE J2951 drive-quality ratings** as EPA's ``REVS_SAEJ2951.m`` computes them: both
  traces at 10 Hz, two passes of a centred 5-point mean, road load A + B v + C v^2,
  inertial force 1.015 m a; CE, ER, DR, EER, ASCR, IWR and RMSSE. Beside them the plain
  speed RMSE at the control rate.
* **WLTC class** of the vehicle from its power-to-mass ratio, with a warning when the cycle
  driven is of a higher class.

Every rule is computed once, by the compiled streaming kernel :mod:`ibev_energy.metrics.dq_kernels`
(flat arrays, one state vector whose size is set by the window and dt, never by the run's
length). This module is its Python face: validation, the result types, the report block,
road load and WLTC class. :class:`DriveQuality` takes one control step at a time (the
reference engine, the energy monitor); :func:`evaluate_drive_quality` runs the kernel over
whole arrays; the fused offline loop calls the kernel inside its compiled loop. Pure: numpy,
the standard library and ``ibev_msgs_py.jit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ibev_energy.metrics import dq_kernels as K

#: km/h per m/s.
KMH_PER_MPS = 3.6

#: WLTP band: half-width of the time window (s) and speed tolerance (km/h), 2.6.8.3.1.
BAND_WINDOW_S = 1.0
BAND_TOLERANCE_KMH = 2.0
#: A step counts as outside only when it is beyond the band edge by more than this (km/h):
#: room for rounding, so that a deviation of exactly the tolerance stays inside.
BAND_ROUNDING_KMH = 1e-9

#: Excursion classes and sides.
FULL_LOAD = "full_load"
CONTROL = "control"
ABOVE = "above"
BELOW = "below"

#: SAE J2951: resampling rate, equivalent-mass factor, standstill truncation.
J2951_DT_S = 0.1
J2951_MASS_FACTOR = 1.015
J2951_STANDSTILL_MPS = 0.03

#: WLTC classes by power-to-mass ratio (W/kg): class 1 <= 22 < class 2 <= 34 < class 3.
WLTC_CLASS1_MAX_W_PER_KG = 22.0
WLTC_CLASS2_MAX_W_PER_KG = 34.0
#: Class 3b from this maximum vehicle speed on (km/h), 3a below it.
WLTC_3B_MIN_VMAX_KMH = 120.0
#: Cycle names that are WLTC cycles, with their class ("wltp" is the project's alias).
WLTC_CYCLE_CLASSES = {"wltc1": "1", "wltc2": "2", "wltc3a": "3a", "wltc3b": "3b", "wltp": "3b"}

ReferenceAt = Callable[[float], float]

#: Rows of the excursion buffer the kernel writes into between two drains.
EXCURSION_ROWS = 4096


def _finite(name: str, value: Any, lo: float = -math.inf, lo_open: bool = False) -> float:
    """``value`` as a float, or a ValueError that names it and the accepted range."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} = {value!r}: expected a real number") from None
    ok = math.isfinite(x) and (x > lo if lo_open else x >= lo)
    if not ok:
        rng = f"{'>' if lo_open else '>='} {lo}" if lo > -math.inf else "finite"
        raise ValueError(f"{name} = {value!r}; accepted: a finite number {rng}")
    return x


def _ratio_pct(driven: float, target: float) -> float:
    """(driven - target) / target in percent; NaN when the target is zero (undefined)."""
    if target == 0.0:
        return math.nan
    return (driven - target) / target * 100.0


# ------------------------------------------------------------------------------ road load
@dataclass(frozen=True)
class RoadLoad:
    """Road-load polynomial F = A + B v + C v^2 and the test mass of one vehicle.

    Attributes
    ----------
    a_n : float
        Constant term A, N.
    b_n_per_mps : float
        Linear term B, N/(m/s).
    c_n_per_mps2 : float
        Quadratic term C, N/(m/s)^2.
    test_mass_kg : float
        Test mass (ETW in J2951), kg; the inertial force uses 1.015 times it.
    """

    a_n: float
    b_n_per_mps: float
    c_n_per_mps2: float
    test_mass_kg: float

    def __post_init__(self):
        for name in ("a_n", "b_n_per_mps", "c_n_per_mps2"):
            _finite(f"RoadLoad.{name}", getattr(self, name))
        _finite("RoadLoad.test_mass_kg", self.test_mass_kg, 0.0, lo_open=True)

    @property
    def equivalent_mass_kg(self) -> float:
        """M_e = 1.015 x test mass (J2951's allowance for rotating inertia), kg."""
        return J2951_MASS_FACTOR * self.test_mass_kg

    def force_n(self, speed_mps):
        """Road-load force A + B v + C v^2 at ``speed_mps`` (any shape), N."""
        v = np.asarray(speed_mps, dtype=float)
        return self.a_n + self.b_n_per_mps * v + self.c_n_per_mps2 * v * v


def road_load_from_params(params) -> RoadLoad:
    """Road-load coefficients and test mass of a plant parameter set.

    What a coast-down of the simulated vehicle on a flat, straight road would measure:
    A = c_rr m g (rolling), B = the viscous friction of motor, final drive and wheels
    referred to the road, (b_m n^2 + b_t n_t^2 + b_w) / r_w^2, and C = rho c_d A_f / 2
    (drag). Grade and curvature belong to the road, not the vehicle, and are left out.
    The test mass is the vehicle mass ``m_v_kg``.

    Parameters
    ----------
    params : ibev_plant.params.PlantParams
        The run's vehicle.

    Returns
    -------
    RoadLoad

    Raises
    ------
    TypeError
        If ``params`` is not a ``PlantParams``.
    """
    from ibev_plant.params import PlantParams  # lazy: this module stays free of the plant

    if not isinstance(params, PlantParams):
        raise TypeError(f"road_load_from_params: expected ibev_plant.params.PlantParams, "
                        f"got {type(params).__name__}")
    veh, gear, mot = params.vehicle, params.gear, params.motor
    b_at_wheel = (mot.b_m_nms_per_rad * gear.n ** 2 + gear.b_t_nms_per_rad * gear.n_t ** 2
                  + gear.b_w_nms_per_rad)
    return RoadLoad(a_n=veh.c_rr * veh.m_v_kg * veh.g_mps2,
                    b_n_per_mps=b_at_wheel / veh.r_w_m ** 2,
                    c_n_per_mps2=0.5 * veh.rho_air_kgpm3 * veh.c_d * veh.a_f_m2,
                    test_mass_kg=veh.m_v_kg)


# ------------------------------------------------------------------------------ WLTC class
def power_to_mass_w_per_kg(rated_power_w: float, kerb_mass_kg: float) -> float:
    """Power-to-mass ratio, rated power / kerb mass, W/kg.

    Raises
    ------
    ValueError
        If the power is not finite and > 0 or the mass not finite and > 0.
    """
    p = _finite("rated_power_w", rated_power_w, 0.0, lo_open=True)
    m = _finite("kerb_mass_kg", kerb_mass_kg, 0.0, lo_open=True)
    return p / m


def wltc_class(pmr_w_per_kg: float, v_max_kmh: Optional[float] = None) -> str:
    """WLTC class of a vehicle: ``"1"``, ``"2"``, ``"3a"``, ``"3b"``, or ``"3"``.

    Class 1 up to 22 W/kg, class 2 above 22 up to 34 W/kg, class 3 above 34 W/kg; class 3
    splits into 3a (``v_max_kmh`` < 120) and 3b (>= 120), or stays ``"3"`` when
    ``v_max_kmh`` is None.

    Raises
    ------
    ValueError
        If ``pmr_w_per_kg`` is not finite and > 0, or ``v_max_kmh`` not finite and > 0.
    """
    pmr = _finite("pmr_w_per_kg", pmr_w_per_kg, 0.0, lo_open=True)
    if pmr <= WLTC_CLASS1_MAX_W_PER_KG:
        return "1"
    if pmr <= WLTC_CLASS2_MAX_W_PER_KG:
        return "2"
    if v_max_kmh is None:
        return "3"
    vmax = _finite("v_max_kmh", v_max_kmh, 0.0, lo_open=True)
    return "3b" if vmax >= WLTC_3B_MIN_VMAX_KMH else "3a"


def cycle_wltc_class(cycle_name: str) -> Optional[str]:
    """WLTC class of a cycle name (``wltc1``, ``wltc2``, ``wltc3a``, ``wltc3b``, ``wltp``).

    Case-insensitive; None for any other cycle (NEDC, EPA cycles, own CSVs).
    """
    return WLTC_CYCLE_CLASSES.get(str(cycle_name).strip().lower())


def _class_exceeds(cycle_cls: str, vehicle_cls: str) -> bool:
    """True when a cycle of ``cycle_cls`` is of a higher class than the vehicle's."""
    cyc, veh = int(cycle_cls[0]), int(vehicle_cls[0])
    if cyc != veh:
        return cyc > veh
    # within class 3 only a known 3a vehicle on 3b is "higher"; "3" (v_max unknown) is not
    return cycle_cls == "3b" and vehicle_cls == "3a"


@dataclass(frozen=True)
class WltcCheck:
    """A vehicle's WLTC class against the cycle it drives.

    Attributes
    ----------
    pmr_w_per_kg : float
        Power-to-mass ratio, W/kg.
    vehicle_class : str
        ``"1"``, ``"2"``, ``"3a"``, ``"3b"`` or ``"3"`` (class 3, v_max not given).
    cycle : str
        The cycle name as given.
    cycle_class : str or None
        The cycle's WLTC class; None for a cycle that is not a WLTC.
    warning : str or None
        Set when the cycle is of a higher class than the vehicle: trace misses at full
        load are then a property of the vehicle, not of its controller.
    """

    pmr_w_per_kg: float
    vehicle_class: str
    cycle: str
    cycle_class: Optional[str]
    warning: Optional[str]


def check_wltc_class(cycle_name: str, rated_power_w: float, kerb_mass_kg: float,
                     v_max_kmh: Optional[float] = None) -> WltcCheck:
    """The vehicle's WLTC class and a warning if ``cycle_name`` is of a higher class.

    Parameters
    ----------
    cycle_name : str
        Cycle being driven, e.g. ``"wltc3b"``, ``"wltc2"``, ``"nedc"``.
    rated_power_w : float
        Rated (maximum) power of the drive, W.
    kerb_mass_kg : float
        Kerb mass, kg.
    v_max_kmh : float, optional
        Maximum vehicle speed, km/h; only splits class 3 into 3a / 3b.

    Returns
    -------
    WltcCheck
    """
    pmr = power_to_mass_w_per_kg(rated_power_w, kerb_mass_kg)
    veh = wltc_class(pmr, v_max_kmh)
    cyc = cycle_wltc_class(cycle_name)
    warning = None
    if cyc is not None and _class_exceeds(cyc, veh):
        warning = (f"cycle {cycle_name!r} is WLTC class {cyc}, but the vehicle's power-to-mass "
                   f"ratio {pmr:.1f} W/kg ({rated_power_w:g} W / {kerb_mass_kg:g} kg"
                   + (f", v_max {v_max_kmh:g} km/h" if v_max_kmh is not None else "")
                   + f") makes it class {veh}: band excursions at full load are expected and "
                   f"belong to the vehicle, not to its controller")
    return WltcCheck(pmr_w_per_kg=pmr, vehicle_class=veh, cycle=str(cycle_name),
                     cycle_class=cyc, warning=warning)


#: Motor fields read as the rated power when a parameter set has one (W).
RATED_POWER_FIELDS = ("p_rated_w", "p_max_w", "power_max_w")


def rated_power_from_params(params) -> Tuple[float, str]:
    """``(power_w, source)``: the rated power of a vehicle's drive and where it came from.

    A motor field of :data:`RATED_POWER_FIELDS` when the set has one; otherwise (the
    shipped sets have none) the peak shaft power at the corner of the drive's current
    limit and the nominal voltage, ``k_t i_max (K_c V_nom - R_m i_max) / k_e``: the most
    the drive can give, so the class it yields is the highest the vehicle could claim.
    """
    mot = params.motor
    for name in RATED_POWER_FIELDS:
        v = getattr(mot, name, None)
        if v is not None and math.isfinite(float(v)) and float(v) > 0.0:
            return float(v), f"motor.{name}"
    v_nom = params.battery.v_nominal_v
    omega = (mot.k_c * v_nom - mot.r_m_ohm * mot.i_max_a) / mot.k_e_vs_per_rad
    p = mot.k_t_nm_per_a * mot.i_max_a * omega
    return p, ("peak shaft power k_t i_max (K_c V_nom - R_m i_max) / k_e: the parameter set "
               "has no rated power")


@dataclass(frozen=True)
class VehicleQuality:
    """What the drive-quality figures of one run need from its vehicle.

    Attributes
    ----------
    road_load : RoadLoad or None
        The J2951 road load (None: vehicle unknown).
    wltc : WltcCheck or None
        Class check against the run's cycle.
    rated_power_w : float or None
        Power used for the power-to-mass ratio, W.
    rated_power_source : str or None
        Where it came from (:func:`rated_power_from_params`).
    vehicle : str or None
        Name of the parameter set.
    """

    road_load: Optional[RoadLoad]
    wltc: Optional[WltcCheck]
    rated_power_w: Optional[float]
    rated_power_source: Optional[str]
    vehicle: Optional[str]


def vehicle_quality(params, plant_model: Optional[str], cycle_name: str) -> VehicleQuality:
    """Road load, rated power and WLTC class check of a run's vehicle.

    Parameters
    ----------
    params : ibev_plant.params.PlantParams or None
        The plant's parameter set; None: nothing is known (energy ratings and class NaN).
    plant_model : str or None
        The plant model; the simple models (no battery, SMK/SMT) have no drag in the
        plant, so their road load has C = 0.
    cycle_name : str
        The cycle driven (its WLTC class, if any, is checked): a cycle name, or a CSV path
        whose file stem is its name (as ``ibev_profiles.cycles.load_cycle`` names it).
    """
    if cycle_name.endswith(".csv"):  # a trace file: its name is the file stem (load_cycle)
        cycle_name = Path(cycle_name).stem
    if params is None:
        return VehicleQuality(None, None, None, None, None)
    rl = road_load_from_params(params)
    if plant_model:
        from ibev_msgs_py import catalogue

        if catalogue.battery_of(plant_model) == "none":
            rl = RoadLoad(rl.a_n, rl.b_n_per_mps, 0.0, rl.test_mass_kg)
    power, source = rated_power_from_params(params)
    wltc = check_wltc_class(cycle_name, power, params.vehicle.m_v_kg)
    return VehicleQuality(rl, wltc, power, source, getattr(params, "name", None))


# ------------------------------------------------------------------------------ results
@dataclass(frozen=True)
class Excursion:
    """One maximal run of consecutive control steps outside the tolerance band.

    Each step stands for the interval [t_k, t_k + dt), so ``end_s`` is the last
    out-of-band step's time plus dt and ``duration_s`` is steps x dt.

    Attributes
    ----------
    start_s, end_s, duration_s : float
        Time span of the run, s.
    side : str
        ``"above"`` or ``"below"`` the band, taken at the worst step.
    worst_deviation_kmh : float
        Largest distance beyond the band edge in the run, km/h (> 0).
    t_worst_s : float
        Time of that step, s.
    kind : str
        ``"full_load"`` when the drive was at a limit at every step of the run, else
        ``"control"``.
    steps : int
        Number of control steps in the run.
    """

    start_s: float
    end_s: float
    duration_s: float
    side: str
    worst_deviation_kmh: float
    t_worst_s: float
    kind: str
    steps: int


@dataclass(frozen=True)
class BandResult:
    """WLTP tolerance-band verdict of a run (control rate).

    Attributes
    ----------
    outside_s : float
        Out-of-band steps x dt, s.
    excursions : int
        Number of excursions (maximal runs of out-of-band steps).
    longest_s : float
        Duration of the longest excursion, s (0 without any).
    full_load_s, control_s : float
        ``outside_s`` split by excursion class, s.
    excursion_list : tuple of Excursion
        Every excursion in time order (the last one cut at the last step if still open).
    tolerance_kmh, window_s : float
        The band used: speed tolerance, km/h, and half-window, s.
    """

    outside_s: float
    excursions: int
    longest_s: float
    full_load_s: float
    control_s: float
    excursion_list: Tuple[Excursion, ...]
    tolerance_kmh: float
    window_s: float


@dataclass(frozen=True)
class J2951Result:
    """SAE J2951 drive-quality ratings (10 Hz, smoothed traces).

    Ratings are in percent of the target's figure and NaN where the target's figure is
    zero (a standstill trace has no cycle energy to compare with).

    Attributes
    ----------
    ce_driven_j, ce_target_j : float
        Cycle energy, sum of max(F_rl + F_i, 0) x distance per sample, J.
    er_pct : float
        Energy rating, (CE_D - CE_T) / CE_T, %.
    distance_driven_m, distance_target_m : float
        Distance, m.
    dr_pct : float
        Distance rating, %.
    eer_pct : float
        Energy economy rating, [1 - (1 + DR) / (1 + ER)], %.
    asc_driven_mps, asc_target_mps : float
        Absolute speed change, sum of |a| x 0.1 s, m/s.
    ascr_pct : float
        Absolute speed change rating, %.
    iw_driven_j, iw_target_j : float
        Inertial work, sum of F_i x distance where F_i > 0, J.
    iwr_pct : float
        Inertial work rating, %.
    rmsse_kmh : float
        Root mean square of the smoothed speed difference, km/h.
    samples_10hz : int
        Number of 10 Hz samples.
    """

    ce_driven_j: float
    ce_target_j: float
    er_pct: float
    distance_driven_m: float
    distance_target_m: float
    dr_pct: float
    eer_pct: float
    asc_driven_mps: float
    asc_target_mps: float
    ascr_pct: float
    iw_driven_j: float
    iw_target_j: float
    iwr_pct: float
    rmsse_kmh: float
    samples_10hz: int


@dataclass(frozen=True)
class DriveQualityResult:
    """Everything :class:`DriveQuality` reports about one run.

    Attributes
    ----------
    steps : int
        Control steps taken.
    dt_s, duration_s : float
        Control period and steps x dt, s.
    band : BandResult
        WLTP tolerance band.
    j2951 : J2951Result
        SAE J2951 ratings.
    speed_rmse_kmh : float
        RMS of driven minus reference speed over the control steps, km/h.
    road_load : RoadLoad or None
        Road load used for the J2951 energies (None: unknown, energy ratings NaN).
    wltc : WltcCheck or None
        The vehicle's class check, when given.
    speed_rmse_off_limit_kmh : float
        The same RMS over the steps not at a drive limit (outside full load), km/h; NaN if
        every step was at a limit.
    """

    steps: int
    dt_s: float
    duration_s: float
    band: BandResult
    j2951: J2951Result
    speed_rmse_kmh: float
    road_load: Optional[RoadLoad]
    wltc: Optional[WltcCheck]
    speed_rmse_off_limit_kmh: float = math.nan


# ------------------------------------------------------------------------------ accumulator
def _result_from_state(s: np.ndarray, excursions: Sequence[Excursion],
                       road_load: Optional[RoadLoad],
                       wltc: Optional[WltcCheck], tolerance_kmh: float, window_s: float,
                       energy_known: bool = True) -> DriveQualityResult:
    """The figures of a *finished* kernel state (:func:`dq_kernels.dq_finish`)."""
    dt = float(s[K.D.DT])
    n = int(s[K.D.K])
    full = float(s[K.D.FULL]) * dt
    ctrl = float(s[K.D.CTRL]) * dt
    band = BandResult(outside_s=float(s[K.D.OUT]) * dt, excursions=int(s[K.D.N_EX]),
                      longest_s=float(s[K.D.LONGEST]) * dt, full_load_s=full, control_s=ctrl,
                      excursion_list=tuple(excursions), tolerance_kmh=tolerance_kmh,
                      window_s=window_s)
    ce_d, ce_t = float(s[K.D.CE_D]), float(s[K.D.CE_T])
    dist_d, dist_t = float(s[K.D.DIST_D]), float(s[K.D.DIST_T])
    asc_d, asc_t = float(s[K.D.ASC_D]), float(s[K.D.ASC_T])
    iw_d, iw_t = float(s[K.D.IW_D]), float(s[K.D.IW_T])
    n10 = int(s[K.D.N10])
    nan = math.nan
    if not energy_known:  # no vehicle: the road-load and mass terms are unknown
        ce_d = ce_t = iw_d = iw_t = nan
    er = _ratio_pct(ce_d, ce_t) if energy_known else nan
    dr = _ratio_pct(dist_d, dist_t)
    if math.isnan(er) or math.isnan(dr) or er == -100.0:
        eer = nan
    else:
        eer = (1.0 - (1.0 + dr / 100.0) / (1.0 + er / 100.0)) * 100.0
    rmsse = math.sqrt(float(s[K.D.SQ10]) / n10) * KMH_PER_MPS if n10 else nan
    j2951 = J2951Result(
        ce_driven_j=ce_d, ce_target_j=ce_t, er_pct=er,
        distance_driven_m=dist_d, distance_target_m=dist_t, dr_pct=dr, eer_pct=eer,
        asc_driven_mps=asc_d, asc_target_mps=asc_t, ascr_pct=_ratio_pct(asc_d, asc_t),
        iw_driven_j=iw_d, iw_target_j=iw_t,
        iwr_pct=_ratio_pct(iw_d, iw_t) if energy_known else nan,
        rmsse_kmh=rmsse, samples_10hz=n10)
    rmse = math.sqrt(float(s[K.D.SQ_ERR]) / n) * KMH_PER_MPS if n else nan
    n_free = float(s[K.D.N_FREE])
    rmse_free = math.sqrt(float(s[K.D.SQ_FREE]) / n_free) * KMH_PER_MPS if n_free else nan
    return DriveQualityResult(steps=n, dt_s=dt, duration_s=n * dt, band=band, j2951=j2951,
                              speed_rmse_kmh=rmse, road_load=road_load, wltc=wltc,
                              speed_rmse_off_limit_kmh=rmse_free)


def _excursions_from_rows(rows: np.ndarray, dt_s: float) -> List[Excursion]:
    out = []
    for row in rows:
        k0, n = int(row[K.X.K0]), int(row[K.X.STEPS])
        out.append(Excursion(start_s=k0 * dt_s, end_s=(k0 + n) * dt_s, duration_s=n * dt_s,
                             side=ABOVE if row[K.X.SIDE] > 0 else BELOW,
                             worst_deviation_kmh=float(row[K.X.DEV]) * KMH_PER_MPS,
                             t_worst_s=int(row[K.X.K_WORST]) * dt_s,
                             kind=FULL_LOAD if row[K.X.FULL_LOAD] > 0.5 else CONTROL,
                             steps=n))
    return out


class DriveQuality:
    """Streaming drive-quality accumulator of one run (the compiled kernel's state).

    Feed it every control step in order with :meth:`add`; :meth:`result` can be asked at
    any time (it finishes a copy of the state, the stream goes on). Memory is bounded: the
    kernel state (``state_size`` floats, set by the window and dt) never grows; only the
    list of excursions does, by one entry per excursion.

    Parameters
    ----------
    reference_speed_at : callable or None
        ``reference_speed_at(t_s) -> speed_mps``, sampled at every control step; None: the
        caller passes each step's reference to :meth:`add` (``reference_mps``, as the
        monitor gets it from ``reference/speed``).
    dt_s : float
        Control period, s; step k is at t = k dt_s.
    road_load : RoadLoad or None
        Road load and test mass for the J2951 energies; None (vehicle unknown): CE, IW,
        ER, EER and IWR are NaN, the rest is computed.
    tolerance_kmh : float, optional
        Band tolerance, km/h (WLTP: 2.0).
    window_s : float, optional
        Band half-window, s (WLTP: 1.0).
    standstill_mps : float, optional
        J2951 smoothed speeds at or below this count as standstill (EPA: 0.03 m/s).
    wltc : WltcCheck, optional
        The vehicle's class check, carried into the result and the report.

    Notes
    -----
    The band of step k is known once the reference up to t_k + window_s has arrived, so a
    step is judged ``window_s / dt_s`` steps (one more when that is not whole) after it was
    added; :meth:`result` judges the steps still waiting with the window cut at the last
    step added. The reference is the linear interpolation of its samples at the control
    steps (what the controller and the monitor see); the window's extremes are the samples
    inside it plus the interpolated values at its two ends when the window is not a whole
    number of steps. The J2951 target is the same reference samples, resampled to 10 Hz
    exactly as the driven speed is, so a driven trace equal to the reference rates zero.
    """

    def __init__(self, reference_speed_at: Optional[ReferenceAt], dt_s: float,
                 road_load: Optional[RoadLoad], *, tolerance_kmh: float = BAND_TOLERANCE_KMH,
                 window_s: float = BAND_WINDOW_S, standstill_mps: float = J2951_STANDSTILL_MPS,
                 wltc: Optional[WltcCheck] = None):
        if reference_speed_at is not None and not callable(reference_speed_at):
            raise TypeError(f"DriveQuality: reference_speed_at must be a callable "
                            f"t_s -> speed_mps or None, got "
                            f"{type(reference_speed_at).__name__}")
        if road_load is not None and not isinstance(road_load, RoadLoad):
            raise TypeError(f"DriveQuality: road_load must be a RoadLoad or None, got "
                            f"{type(road_load).__name__}")
        if wltc is not None and not isinstance(wltc, WltcCheck):
            raise TypeError(f"DriveQuality: wltc must be a WltcCheck or None, got "
                            f"{type(wltc).__name__}")
        self._ref_at = reference_speed_at
        self.dt_s = _finite("dt_s", dt_s, 0.0, lo_open=True)
        self.tolerance_kmh = _finite("tolerance_kmh", tolerance_kmh, 0.0)
        self.window_s = _finite("window_s", window_s, 0.0)
        self.standstill_mps = _finite("standstill_mps", standstill_mps, 0.0)
        self.road_load = road_load
        self.wltc = wltc
        rl = road_load if road_load is not None else RoadLoad(0.0, 0.0, 0.0, 1.0)
        self.state = K.new_state(self.dt_s, self.window_s, self.tolerance_kmh / KMH_PER_MPS,
                                 BAND_ROUNDING_KMH / KMH_PER_MPS, self.standstill_mps,
                                 rl.a_n, rl.b_n_per_mps, rl.c_n_per_mps2,
                                 rl.equivalent_mass_kg)
        self.rows = K.new_excursion_rows(EXCURSION_ROWS)
        self.excursions: List[Excursion] = []

    # -- streaming -----------------------------------------------------------------------
    def add(self, k: int, driven_speed_mps: float, at_limit: bool = False,
            reference_mps: Optional[float] = None) -> None:
        """Take control step ``k``.

        Parameters
        ----------
        k : int
            Step index; must be the next one (0, 1, 2, ... without gaps or repeats).
        driven_speed_mps : float
            Driven (vehicle) speed at t = k dt_s, m/s.
        at_limit : bool
            True when the drive was at a limit in this step: an excursion made only of such
            steps is ``full_load``.
        reference_mps : float, optional
            The reference of this step; required without ``reference_speed_at``.

        Raises
        ------
        ValueError
            If ``k`` is not the next step, or a speed is not finite.
        """
        nxt = int(self.state[K.D.K])
        if k != nxt or isinstance(k, bool):
            raise ValueError(f"add: k = {k!r}, but the next step is {nxt}; steps must "
                             f"arrive in order, each once, from 0")
        try:
            v = float(driven_speed_mps)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"add: driven_speed_mps = {driven_speed_mps!r} at step {k}; "
                             f"accepted: a finite speed in m/s")
        if at_limit is not True and at_limit is not False and at_limit not in (0, 1):
            raise TypeError(f"add: at_limit at step {k} = {at_limit!r}; accepted: True/False")
        if reference_mps is None:
            if self._ref_at is None:
                raise ValueError(f"add: step {k} without reference_mps, and no "
                                 f"reference_speed_at was given")
            t_s = k * self.dt_s
            r = float(self._ref_at(t_s))
            if not math.isfinite(r):
                raise ValueError(f"reference_speed_at({t_s!r}) = {r!r}; accepted: a finite "
                                 f"speed in m/s")
        else:
            r = float(reference_mps)
            if not math.isfinite(r):
                raise ValueError(f"add: reference_mps = {reference_mps!r} at step {k}; "
                                 f"accepted: a finite speed in m/s")
        K.dq_push(self.state, self.rows, v, 1.0 if at_limit else 0.0, r)
        if self.state[K.D.EX_ROWS]:
            self.drain()

    def drain(self) -> None:
        """Move the excursions the kernel closed into :attr:`excursions`."""
        n = int(self.state[K.D.EX_ROWS])
        if n:
            self.excursions.extend(_excursions_from_rows(self.rows[:n], self.dt_s))
            self.state[K.D.EX_ROWS] = 0.0

    # -- results -------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Number of control steps taken."""
        return int(self.state[K.D.K])

    @property
    def state_size(self) -> int:
        """Floats held by the kernel state (fixed by window and dt, not by run length)."""
        return int(self.state.size)

    def result(self) -> DriveQualityResult:
        """The figures of the steps taken so far; streaming may go on afterwards."""
        self.drain()
        s = self.state.copy()
        rows = K.new_excursion_rows(int(s[K.D.DELAY]) + 2)  # what finishing can close
        K.dq_finish(s, rows)
        tail = _excursions_from_rows(rows[: int(s[K.D.EX_ROWS])], self.dt_s)
        return _result_from_state(s, self.excursions + tail, self.road_load, self.wltc,
                                  self.tolerance_kmh, self.window_s,
                                  energy_known=self.road_load is not None)


# ------------------------------------------------------------------------------ batch
def reference_from_samples(speed_mps: Sequence[float], dt_s: float) -> ReferenceAt:
    """Reference callable from speeds sampled at t = k dt_s (a bag's reference topic).

    Linear between samples and held beyond both ends.

    Raises
    ------
    ValueError
        If the samples are empty, not 1-D or not finite, or ``dt_s`` is not > 0.
    """
    dt = _finite("dt_s", dt_s, 0.0, lo_open=True)
    v = np.array(speed_mps, dtype=float)
    if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"reference_from_samples: speed_mps must be a non-empty 1-D array "
                         f"of finite speeds, got shape {v.shape}")
    t = np.arange(v.size) * dt
    v.setflags(write=False)

    def speed_at_mps(t_s):
        return np.interp(t_s, t, v)

    return speed_at_mps


def _sampled_reference(reference, n: int, dt_s: float) -> np.ndarray:
    """The reference at the steps k = 0 .. n-1, from a callable or samples."""
    if callable(reference):
        t = np.arange(n) * dt_s
        try:
            r = np.asarray(reference(t), dtype=float)
        except (TypeError, ValueError):
            r = None
        if r is None or r.shape != t.shape:  # a scalar-only callable
            r = np.array([float(reference(float(x))) for x in t], dtype=float)
    else:
        r = np.asarray(reference, dtype=float)
        if r.shape != (n,):
            raise ValueError(f"evaluate_drive_quality: reference has shape {r.shape}, "
                             f"accepted: a callable or the shape of driven_speed_mps ({n},)")
    bad = np.flatnonzero(~np.isfinite(r))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"reference_speed_at({k * dt_s!r}) = {r[k]!r}; accepted: a finite "
                         f"speed in m/s")
    return r


def evaluate_drive_quality(driven_speed_mps: Sequence[float],
                           reference: Union[ReferenceAt, Sequence[float]], dt_s: float,
                           road_load: Optional[RoadLoad],
                           at_limit: Optional[Sequence[bool]] = None,
                           band_out: Optional[Tuple[np.ndarray, np.ndarray]] = None,
                           **options) -> DriveQualityResult:
    """Drive quality of whole arrays (analysis, plots): the compiled kernel over arrays.

    Parameters
    ----------
    driven_speed_mps : array_like, shape (n,)
        Driven speed at t = k dt_s, k = 0 .. n - 1, m/s.
    reference : callable or array_like
        ``reference(t_s) -> speed_mps`` (sampled at the steps), or the reference speeds at
        the same steps.
    dt_s : float
        Control period, s.
    road_load : RoadLoad or None
        Road load and test mass (None: the energy ratings are NaN).
    at_limit : array_like of bool, shape (n,), optional
        Drive at a limit per step; all False when omitted.
    band_out : (lo, hi) arrays of shape (n,), optional
        Filled with the band edges of every step, m/s (the plots draw them).
    **options
        Keyword options of :class:`DriveQuality` (``tolerance_kmh``, ``window_s``,
        ``standstill_mps``, ``wltc``).

    Returns
    -------
    DriveQualityResult
    """
    v = np.ascontiguousarray(driven_speed_mps, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"evaluate_drive_quality: driven_speed_mps must be 1-D, got shape "
                         f"{v.shape}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise ValueError(f"evaluate_drive_quality: driven_speed_mps = {v[bad[0]]!r} at step "
                         f"{int(bad[0])}; accepted: finite speeds in m/s")
    if at_limit is None:
        lim = np.zeros(v.size)
    else:
        lim = np.asarray(at_limit)
        if lim.shape != v.shape:
            raise ValueError(f"evaluate_drive_quality: at_limit has shape {lim.shape}, "
                             f"accepted: the shape of driven_speed_mps {v.shape}")
        lim = np.ascontiguousarray(lim.astype(bool), dtype=float)
    r = np.ascontiguousarray(_sampled_reference(reference, v.size, float(dt_s)))
    acc = DriveQuality(None, dt_s, road_load, **options)
    want = band_out is not None
    lo, hi = (band_out if want else (np.zeros(1), np.zeros(1)))
    if want and (lo.shape != v.shape or hi.shape != v.shape):
        raise ValueError(f"evaluate_drive_quality: band_out arrays must have shape {v.shape}")
    chunk = 2 * (EXCURSION_ROWS - 2)  # an excursion takes two steps: the buffer never fills
    for k0 in range(0, v.size, chunk):
        k1 = min(v.size, k0 + chunk)
        K.dq_run(acc.state, acc.rows, v[k0:k1], lim[k0:k1], r[k0:k1], lo, hi, want)
        acc.drain()
    if want:
        s = acc.state.copy()
        rows = K.new_excursion_rows(int(s[K.D.DELAY]) + 2)
        K.dq_finish_band(s, rows, lo, hi)
    return acc.result()



# ------------------------------------------------------------------------------ report
#: The drive-quality figures a sweep row carries as flat columns (``dq_<field>``), so that
#: energy can be plotted against how well each run drove the trace.
SWEEP_FIELDS: Tuple[str, ...] = ("band_outside_s", "band_excursions", "band_longest_s",
                                 "band_full_load_s", "band_control_s", "rmsse_kmh",
                                 "speed_rmse_off_limit_kmh",
                                 "j2951_er_pct", "j2951_dr_pct", "j2951_eer_pct",
                                 "j2951_ascr_pct", "j2951_iwr_pct")
#: The sweep columns of :data:`SWEEP_FIELDS`.
SWEEP_COLUMNS: Tuple[str, ...] = tuple(f"dq_{k}" for k in SWEEP_FIELDS)


def sweep_columns(block: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """The ``dq_`` columns of one report's ``drive_quality`` block (None without a block)."""
    block = block or {}
    return {f"dq_{k}": block.get(k) for k in SWEEP_FIELDS}


def _json_number(x: float) -> Optional[float]:
    return None if isinstance(x, float) and not math.isfinite(x) else x


def as_report(result: DriveQualityResult) -> Dict[str, Any]:
    """Flat JSON-ready report: units in every key, NaN written as None (strict JSON).

    Keys: ``band_*`` (WLTP band), ``j2951_*`` (ratings and their driven / target parts),
    ``rmsse_kmh``, ``speed_rmse_kmh``, ``road_load_*``, ``test_mass_kg``,
    ``pmr_w_per_kg``, ``wltc_*`` (None without a class check), and
    ``band_excursion_list``, one flat dict per excursion.
    """
    if not isinstance(result, DriveQualityResult):
        raise TypeError(f"as_report: expected a DriveQualityResult, got "
                        f"{type(result).__name__}")
    b, j, rl, w = result.band, result.j2951, result.road_load, result.wltc
    rep: Dict[str, Any] = {
        "dq_steps": result.steps,
        "dq_dt_s": result.dt_s,
        "dq_duration_s": result.duration_s,
        "band_tolerance_kmh": b.tolerance_kmh,
        "band_window_s": b.window_s,
        "band_outside_s": b.outside_s,
        "band_excursions": b.excursions,
        "band_longest_s": b.longest_s,
        "band_full_load_s": b.full_load_s,
        "band_control_s": b.control_s,
        "j2951_ce_driven_j": j.ce_driven_j,
        "j2951_ce_target_j": j.ce_target_j,
        "j2951_er_pct": j.er_pct,
        "j2951_distance_driven_m": j.distance_driven_m,
        "j2951_distance_target_m": j.distance_target_m,
        "j2951_dr_pct": j.dr_pct,
        "j2951_eer_pct": j.eer_pct,
        "j2951_asc_driven_mps": j.asc_driven_mps,
        "j2951_asc_target_mps": j.asc_target_mps,
        "j2951_ascr_pct": j.ascr_pct,
        "j2951_iw_driven_j": j.iw_driven_j,
        "j2951_iw_target_j": j.iw_target_j,
        "j2951_iwr_pct": j.iwr_pct,
        "j2951_samples_10hz": j.samples_10hz,
        "rmsse_kmh": j.rmsse_kmh,
        "speed_rmse_kmh": result.speed_rmse_kmh,
        "speed_rmse_off_limit_kmh": result.speed_rmse_off_limit_kmh,
        "road_load_a_n": rl.a_n if rl else None,
        "road_load_b_n_per_mps": rl.b_n_per_mps if rl else None,
        "road_load_c_n_per_mps2": rl.c_n_per_mps2 if rl else None,
        "test_mass_kg": rl.test_mass_kg if rl else None,
        "equivalent_mass_kg": rl.equivalent_mass_kg if rl else None,
        "pmr_w_per_kg": w.pmr_w_per_kg if w else None,
        "wltc_class": w.vehicle_class if w else None,
        "wltc_cycle": w.cycle if w else None,
        "wltc_cycle_class": w.cycle_class if w else None,
        "wltc_warning": w.warning if w else None,
    }
    rep = {key: _json_number(val) for key, val in rep.items()}
    rep["band_excursion_list"] = [
        {"start_s": e.start_s, "end_s": e.end_s, "duration_s": e.duration_s, "side": e.side,
         "worst_deviation_kmh": e.worst_deviation_kmh, "t_worst_s": e.t_worst_s,
         "kind": e.kind, "steps": e.steps}
        for e in b.excursion_list]
    return rep


#: Excursions listed in a report block (the count and seconds cover all of them).
REPORT_EXCURSIONS_MAX = 100
#: What "at a limit" means in the reports.
AT_LIMIT_RULE = ("ibev_plant.kernels.at_full_load for the sample of the step: the drive's "
                 "limiter cut the command, the duty is full, or the motor current is within "
                 "2 % of the motoring limit in force")


def report_block(result: DriveQualityResult, vehicle: VehicleQuality,
                 steps_filled: int = 0) -> Dict[str, Any]:
    """The ``drive_quality`` block of a run report (``ibev-sim``, ``report.json``,
    ``ibev-analyse``): :func:`as_report` plus the vehicle's power, the at-limit rule, the
    steps a stream had to fill, and the excursion list cut at
    :data:`REPORT_EXCURSIONS_MAX` entries (``band_excursions_listed`` says how many)."""
    rep = as_report(result)
    rep["band_excursion_list"] = rep["band_excursion_list"][:REPORT_EXCURSIONS_MAX]
    rep["band_excursions_listed"] = len(rep["band_excursion_list"])
    rep.update({
        "vehicle": vehicle.vehicle,
        "rated_power_w": vehicle.rated_power_w,
        "rated_power_source": vehicle.rated_power_source,
        "at_limit_rule": AT_LIMIT_RULE,
        "steps_filled": int(steps_filled),
    })
    return rep
