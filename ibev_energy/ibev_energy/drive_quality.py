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

Everything is computed while the run streams: :class:`DriveQuality` takes one control step
at a time and holds only buffers whose length is set by the window and the filters, never by
the run's length (the list of excursions is the one thing that grows). The batch function
:func:`evaluate_drive_quality` feeds the same accumulator, so arrays and streams share one
implementation. Pure: numpy and the standard library only.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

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
    road_load : RoadLoad
        Road load used for the J2951 energies.
    wltc : WltcCheck or None
        The vehicle's class check, when given.
    """

    steps: int
    dt_s: float
    duration_s: float
    band: BandResult
    j2951: J2951Result
    speed_rmse_kmh: float
    road_load: RoadLoad
    wltc: Optional[WltcCheck]


# ------------------------------------------------------------------------------ streaming parts
class _CentredMean5:
    """Centred 5-point moving mean of a stream, the ends padded by repeating the end samples.

    Output i needs input i + 2, so it lags two samples; :meth:`flush` pads the tail.
    """

    __slots__ = ("buf", "n_in", "n_out", "last")

    def __init__(self):
        self.buf: Deque[float] = deque(maxlen=5)
        self.n_in = 0
        self.n_out = 0
        self.last = 0.0

    def push(self, x: float) -> Optional[float]:
        if self.n_in == 0:
            self.buf.extend((x, x))  # the two samples before the first are the first
        self.buf.append(x)
        self.n_in += 1
        self.last = x
        if len(self.buf) == 5:
            self.n_out += 1
            return sum(self.buf) / 5.0
        return None

    def flush(self) -> List[float]:
        out = []
        while self.n_out < self.n_in:
            self.buf.append(self.last)  # the samples after the last are the last
            if len(self.buf) == 5:
                self.n_out += 1
                out.append(sum(self.buf) / 5.0)
        return out


class _TwoPassMean:
    """Two cascaded :class:`_CentredMean5` passes (each pass pads its own input)."""

    __slots__ = ("p1", "p2")

    def __init__(self):
        self.p1 = _CentredMean5()
        self.p2 = _CentredMean5()

    def push(self, x: float) -> Optional[float]:
        y = self.p1.push(x)
        return None if y is None else self.p2.push(y)

    def flush(self) -> List[float]:
        out = []
        for y in self.p1.flush():
            z = self.p2.push(y)
            if z is not None:
                out.append(z)
        return out + self.p2.flush()


class _J2951Sums:
    """Running sums of J2951 over smoothed (driven, target) sample pairs at 10 Hz.

    Acceleration is the central difference (z[j+1] - z[j-1]) / 0.2 s, zero at the first
    and last sample; sample j covers the distance z[j] x 0.1 s, none for the first
    (REVS_SAEJ2951.m). One sample of look-ahead, so two pairs are held.
    """

    def __init__(self, road_load: RoadLoad, standstill_mps: float):
        self.rl = road_load
        self.me_kg = road_load.equivalent_mass_kg
        self.standstill_mps = standstill_mps
        self.held: Deque[Tuple[float, float]] = deque(maxlen=2)  # z[j-1], z[j]
        self.n = 0  # samples received
        self.ce = [0.0, 0.0]  # driven, target
        self.dist = [0.0, 0.0]
        self.asc = [0.0, 0.0]
        self.iw = [0.0, 0.0]
        self.sq_err = 0.0

    def _cut(self, z: float) -> float:
        # speeds at or below the threshold are standstill (each trace on its own)
        return 0.0 if z <= self.standstill_mps else z

    def _close(self, j: int, z: Tuple[float, float], a: Tuple[float, float]) -> None:
        rl = self.rl
        for i in (0, 1):
            v = z[i]
            dd = v * J2951_DT_S if j >= 1 else 0.0
            f_i = self.me_kg * a[i]
            f = rl.a_n + rl.b_n_per_mps * v + rl.c_n_per_mps2 * v * v + f_i
            if f > 0.0:
                self.ce[i] += f * dd
            if f_i > 0.0:
                self.iw[i] += f_i * dd
            self.asc[i] += abs(a[i]) * J2951_DT_S
            self.dist[i] += dd
        self.sq_err += (z[0] - z[1]) ** 2

    def push(self, zd: float, zt: float) -> None:
        z = (self._cut(zd), self._cut(zt))
        j = self.n
        self.n += 1
        if j == 0:
            self.held.append(z)
            return
        if j == 1:
            self._close(0, self.held[-1], (0.0, 0.0))  # first sample: no acceleration
        else:
            prev, cur = self.held[0], self.held[1]
            a = tuple((z[i] - prev[i]) / (2.0 * J2951_DT_S) for i in (0, 1))
            self._close(j - 1, cur, a)
        self.held.append(z)

    def finish(self) -> None:
        if self.n:
            self._close(self.n - 1, self.held[-1], (0.0, 0.0))  # last sample: none either

    def result(self) -> J2951Result:
        nan = math.nan
        er = _ratio_pct(self.ce[0], self.ce[1])
        dr = _ratio_pct(self.dist[0], self.dist[1])
        if math.isnan(er) or math.isnan(dr) or er == -100.0:
            eer = nan
        else:
            eer = (1.0 - (1.0 + dr / 100.0) / (1.0 + er / 100.0)) * 100.0
        rmsse = math.sqrt(self.sq_err / self.n) * KMH_PER_MPS if self.n else nan
        return J2951Result(
            ce_driven_j=self.ce[0], ce_target_j=self.ce[1], er_pct=er,
            distance_driven_m=self.dist[0], distance_target_m=self.dist[1], dr_pct=dr,
            eer_pct=eer,
            asc_driven_mps=self.asc[0], asc_target_mps=self.asc[1],
            ascr_pct=_ratio_pct(self.asc[0], self.asc[1]),
            iw_driven_j=self.iw[0], iw_target_j=self.iw[1],
            iwr_pct=_ratio_pct(self.iw[0], self.iw[1]),
            rmsse_kmh=rmsse, samples_10hz=self.n)


class _J2951Pipeline:
    """10 Hz samples -> two-pass smoothing of both traces -> J2951 sums."""

    def __init__(self, road_load: RoadLoad, standstill_mps: float):
        self.smooth_d = _TwoPassMean()
        self.smooth_t = _TwoPassMean()
        self.sums = _J2951Sums(road_load, standstill_mps)

    def push(self, vd: float, vt: float) -> None:
        zd = self.smooth_d.push(vd)
        zt = self.smooth_t.push(vt)
        if zd is not None:  # both traces lag alike
            self.sums.push(zd, zt)

    def final(self) -> J2951Result:
        """Flush and finish (call on a copy to keep streaming)."""
        for zd, zt in zip(self.smooth_d.flush(), self.smooth_t.flush()):
            self.sums.push(zd, zt)
        self.sums.finish()
        return self.sums.result()


# ------------------------------------------------------------------------------ accumulator
class DriveQuality:
    """Streaming drive-quality accumulator of one run.

    Feed it every control step in order with :meth:`add`; :meth:`result` can be asked at
    any time (it does not disturb the stream). Memory is bounded: the band window holds
    2 W + 1 reference values (W = window / dt steps), the J2951 filters a few samples each;
    only the list of excursions grows, by one entry per excursion.

    Parameters
    ----------
    reference_speed_at : callable
        ``reference_speed_at(t_s) -> speed_mps``: the reference (target) speed at any time
        of the run, e.g. ``Cycle.speed_at_mps`` or :func:`reference_from_samples`. The cycle
        is known in advance, so the band looks up to ``window_s`` ahead. Beyond the
        cycle's end it must hold the last value (``np.interp`` does), which cuts the window
        at the end as the regulation's trace ends there. Called once or three times a step
        (three when ``window_s`` is not a whole number of steps).
    dt_s : float
        Control period, s; step k is at t = k dt_s.
    road_load : RoadLoad
        Road load and test mass for the J2951 energies.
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
    The band's extremes are taken over the reference at the control steps inside the
    window and at the window's two ends; that is exact for a piecewise-linear reference
    whose knots lie on the control grid (the shipped cycles have 1 s knots, so any rate
    that divides 1 s). The J2951 target is the reference at the control steps, resampled
    to 10 Hz exactly as the driven speed is, so a driven trace equal to the reference
    rates exactly zero.
    """

    def __init__(self, reference_speed_at: ReferenceAt, dt_s: float, road_load: RoadLoad, *,
                 tolerance_kmh: float = BAND_TOLERANCE_KMH, window_s: float = BAND_WINDOW_S,
                 standstill_mps: float = J2951_STANDSTILL_MPS,
                 wltc: Optional[WltcCheck] = None):
        if not callable(reference_speed_at):
            raise TypeError(f"DriveQuality: reference_speed_at must be a callable "
                            f"t_s -> speed_mps, got {type(reference_speed_at).__name__}")
        if not isinstance(road_load, RoadLoad):
            raise TypeError(f"DriveQuality: road_load must be a RoadLoad, got "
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
        self._tol_mps = self.tolerance_kmh / KMH_PER_MPS
        self._eps_mps = BAND_ROUNDING_KMH / KMH_PER_MPS
        # window in whole steps; the ends are looked up directly when it is not whole
        w = self.window_s / self.dt_s
        self._w = int(math.floor(w + 1e-9))
        self._window_whole = abs(w - round(w)) <= 1e-9 * max(1.0, w)
        # 10 Hz resampling: position of 10 Hz sample j on the control grid is j * ratio
        self._ratio = J2951_DT_S / self.dt_s
        self._j10 = 0
        self._prev: Optional[Tuple[float, float]] = None  # (driven, target) at step k - 1
        # band window: monotone deques of (j, r_j) and the reference values ahead
        self._max_q: Deque[Tuple[int, float]] = deque()
        self._min_q: Deque[Tuple[int, float]] = deque()
        self._ahead: Deque[float] = deque()
        self._j_next = 0  # next reference index to look up
        self._k = 0  # next step expected
        self._out_steps = 0
        self._sq_err = 0.0
        self._excursions: List[Excursion] = []
        self._open: Optional[Dict[str, Any]] = None
        self._j2951 = _J2951Pipeline(road_load, self.standstill_mps)

    # -- reference look-ups -----------------------------------------------------------
    def _ref(self, t_s: float) -> float:
        r = float(self._ref_at(t_s))
        if not math.isfinite(r):
            raise ValueError(f"reference_speed_at({t_s!r}) = {r!r}; accepted: a finite speed "
                             f"in m/s")
        return r

    def _push_ref(self, j: int) -> None:
        r = self._ref(j * self.dt_s)
        while self._max_q and self._max_q[-1][1] <= r:
            self._max_q.pop()
        self._max_q.append((j, r))
        while self._min_q and self._min_q[-1][1] >= r:
            self._min_q.pop()
        self._min_q.append((j, r))
        self._ahead.append(r)

    # -- streaming -----------------------------------------------------------------------
    def add(self, k: int, driven_speed_mps: float, at_limit: bool = False) -> None:
        """Take control step ``k``.

        Parameters
        ----------
        k : int
            Step index; must be the next one (0, 1, 2, ... without gaps or repeats).
        driven_speed_mps : float
            Driven (vehicle) speed at t = k dt_s, m/s.
        at_limit : bool
            True when the drive was at a limit in this step (current or power limited,
            duty clipped): an excursion made only of such steps is ``full_load``.

        Raises
        ------
        ValueError
            If ``k`` is not the next step or the speed is not finite.
        """
        if k != self._k or isinstance(k, bool):
            raise ValueError(f"add: k = {k!r}, but the next step is {self._k}; steps must "
                             f"arrive in order, each once, from 0")
        try:
            v = float(driven_speed_mps)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):  # checked inline: this runs at the control rate
            raise ValueError(f"add: driven_speed_mps = {driven_speed_mps!r} at step {k}; "
                             f"accepted: a finite speed in m/s")
        if at_limit is not True and at_limit is not False and at_limit not in (0, 1):
            raise TypeError(f"add: at_limit at step {k} = {at_limit!r}; accepted: True/False")
        k = self._k
        t = k * self.dt_s
        w = self._w
        while self._j_next <= k + w:  # reference up to the window's leading edge
            self._push_ref(self._j_next)
            self._j_next += 1
        while self._max_q[0][0] < k - w:
            self._max_q.popleft()
        while self._min_q[0][0] < k - w:
            self._min_q.popleft()
        hi = self._max_q[0][1]
        lo = self._min_q[0][1]
        if not self._window_whole:
            for te in (t - self.window_s, t + self.window_s):
                if te >= 0.0:  # the window is cut at the trace's start
                    r = self._ref(te)
                    hi, lo = max(hi, r), min(lo, r)
        r_k = self._ahead.popleft()
        self._sq_err += (v - r_k) ** 2
        self._band_step(k, t, v, hi, lo, bool(at_limit))
        self._resample(k, v, r_k)
        self._k = k + 1

    def _band_step(self, k: int, t: float, v: float, hi: float, lo: float,
                   at_limit: bool) -> None:
        above = v - (hi + self._tol_mps)
        below = (lo - self._tol_mps) - v
        dev, side = (above, ABOVE) if above >= below else (below, BELOW)
        if dev <= self._eps_mps:
            if self._open is not None:
                self._excursions.append(self._close(self._open))
                self._open = None
            return
        self._out_steps += 1
        ex = self._open
        if ex is None:
            self._open = {"k0": k, "n": 0, "limit": True, "dev": -1.0, "side": side,
                          "k_worst": k}
            ex = self._open
        ex["n"] += 1
        ex["limit"] = ex["limit"] and at_limit
        if dev > ex["dev"]:
            ex["dev"], ex["side"], ex["k_worst"] = dev, side, k

    def _close(self, ex: Dict[str, Any]) -> Excursion:
        dt = self.dt_s
        start = ex["k0"] * dt
        return Excursion(start_s=start, end_s=(ex["k0"] + ex["n"]) * dt,
                         duration_s=ex["n"] * dt, side=ex["side"],
                         worst_deviation_kmh=ex["dev"] * KMH_PER_MPS,
                         t_worst_s=ex["k_worst"] * dt,
                         kind=FULL_LOAD if ex["limit"] else CONTROL, steps=ex["n"])

    def _resample(self, k: int, vd: float, vt: float) -> None:
        # emit every 10 Hz sample whose time lies in (t_{k-1}, t_k] (t_0 itself at k = 0)
        while True:
            p = self._j10 * self._ratio
            kf = int(math.floor(p + 1e-9))
            frac = p - kf
            if frac <= 1e-9:  # on a control step
                if kf > k:
                    break
                self._j2951.push(vd, vt)  # kf == k: earlier steps were emitted before
            else:
                if kf + 1 > k:
                    break
                pd, pt = self._prev  # kf == k - 1
                self._j2951.push(pd + frac * (vd - pd), pt + frac * (vt - pt))
            self._j10 += 1
        self._prev = (vd, vt)

    # -- results -------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Number of control steps taken."""
        return self._k

    def buffer_lengths(self) -> Dict[str, int]:
        """Lengths of every internal buffer (all bounded, except ``excursions``)."""
        j = self._j2951
        return {
            "band_max": len(self._max_q), "band_min": len(self._min_q),
            "reference_ahead": len(self._ahead),
            "smooth_driven_pass1": len(j.smooth_d.p1.buf),
            "smooth_driven_pass2": len(j.smooth_d.p2.buf),
            "smooth_target_pass1": len(j.smooth_t.p1.buf),
            "smooth_target_pass2": len(j.smooth_t.p2.buf),
            "j2951_held": len(j.sums.held),
            "excursions": len(self._excursions) + (self._open is not None),
        }

    def result(self) -> DriveQualityResult:
        """The figures of the steps taken so far; streaming may go on afterwards."""
        dt = self.dt_s
        exs = list(self._excursions)
        if self._open is not None:
            exs.append(self._close(self._open))  # still running: cut at the last step
        full = sum((e.duration_s for e in exs if e.kind == FULL_LOAD), 0.0)
        ctrl = sum((e.duration_s for e in exs if e.kind == CONTROL), 0.0)
        band = BandResult(outside_s=self._out_steps * dt, excursions=len(exs),
                          longest_s=max((e.duration_s for e in exs), default=0.0),
                          full_load_s=full, control_s=ctrl, excursion_list=tuple(exs),
                          tolerance_kmh=self.tolerance_kmh, window_s=self.window_s)
        j2951 = copy.deepcopy(self._j2951).final()  # a copy: the live filters keep their lag
        n = self._k
        rmse = math.sqrt(self._sq_err / n) * KMH_PER_MPS if n else math.nan
        return DriveQualityResult(steps=n, dt_s=dt, duration_s=n * dt, band=band, j2951=j2951,
                                  speed_rmse_kmh=rmse, road_load=self.road_load, wltc=self.wltc)


# ------------------------------------------------------------------------------ batch
def reference_from_samples(speed_mps: Sequence[float], dt_s: float) -> ReferenceAt:
    """Reference callable from speeds sampled at t = k dt_s (a bag's reference topic).

    Linear between samples and held beyond both ends (so a band window past the end is
    cut at the last sample).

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

    def speed_at_mps(t_s: float) -> float:
        return float(np.interp(t_s, t, v))

    return speed_at_mps


def evaluate_drive_quality(driven_speed_mps: Sequence[float],
                           reference: Union[ReferenceAt, Sequence[float]], dt_s: float,
                           road_load: RoadLoad, at_limit: Optional[Sequence[bool]] = None,
                           **options) -> DriveQualityResult:
    """Drive quality of whole arrays (bags, analysis): feeds a :class:`DriveQuality`.

    Parameters
    ----------
    driven_speed_mps : array_like, shape (n,)
        Driven speed at t = k dt_s, k = 0 .. n - 1, m/s.
    reference : callable or array_like
        ``reference(t_s) -> speed_mps``, or the reference speeds at the same steps (see
        :func:`reference_from_samples`).
    dt_s : float
        Control period, s.
    road_load : RoadLoad
        Road load and test mass.
    at_limit : array_like of bool, shape (n,), optional
        Drive at a limit per step; all False when omitted.
    **options
        Keyword options of :class:`DriveQuality` (``tolerance_kmh``, ``window_s``,
        ``standstill_mps``, ``wltc``).

    Returns
    -------
    DriveQualityResult
    """
    v = np.asarray(driven_speed_mps, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"evaluate_drive_quality: driven_speed_mps must be 1-D, got shape "
                         f"{v.shape}")
    if at_limit is None:
        lim = np.zeros(v.size, dtype=bool)
    else:
        lim = np.asarray(at_limit)
        if lim.shape != v.shape:
            raise ValueError(f"evaluate_drive_quality: at_limit has shape {lim.shape}, "
                             f"accepted: the shape of driven_speed_mps {v.shape}")
        lim = lim.astype(bool)
    ref = reference if callable(reference) else reference_from_samples(reference, dt_s)
    acc = DriveQuality(ref, dt_s, road_load, **options)
    for k in range(v.size):
        acc.add(k, float(v[k]), bool(lim[k]))
    return acc.result()


# ------------------------------------------------------------------------------ report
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
        "road_load_a_n": rl.a_n,
        "road_load_b_n_per_mps": rl.b_n_per_mps,
        "road_load_c_n_per_mps2": rl.c_n_per_mps2,
        "test_mass_kg": rl.test_mass_kg,
        "equivalent_mass_kg": rl.equivalent_mass_kg,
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
