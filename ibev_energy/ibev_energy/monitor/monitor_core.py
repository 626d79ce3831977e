"""Pure core of the energy monitor: validate, align by step, integrate, report.

One class, :class:`RunMonitor`, is fed decoded contract messages one at a time, in arrival
order, and keeps everything the report needs in O(1) memory (a bounded window of pending
steps). The live ``energy_monitor`` node and ``ibev-analyse`` (which replays a bag) both
drive exactly this class, so the two runtimes produce the same report from the same
messages. No rclpy here: messages are read by attribute (duck typing), which works for
rclpy message objects and for the ``rosbags`` typestore objects alike.

Step alignment
--------------
A message stamped ``t`` belongs to step ``k = round((t - origin_ns) / dt_ns)``. The
exception is ``plant/energy``: it is stamped at the end of the integrated interval
(``t_{k+1}``), so its cumulative values are filed under step ``k`` ("after step k").
A step is *finalised* (folded into the accumulators and forgotten) once a message of a
step more than ``window_steps`` later has been accepted, or when the report is built.

Rejections (each counted per topic and reason; rejected messages never touch an
accumulator)
---------------------------------------------------------------------------------------
``nonfinite``  a NaN or inf in a used field (BatteryState temperature/charge/capacity and
               the paper forms ``J*`` of ``plant/energy`` may be NaN by contract);
``range``      a value outside its plausibility bound (:data:`LIMITS`, assumed bounds,
               each about ten times the reconstructed vehicle's capability);
``length``     labelled arrays whose lengths disagree with ``name``;
``unknown_joint`` a joint name that the contract does not define;
``off_grid``   a stamp further than a quarter period from the step grid;
``stale``      a step at or before the finalised watermark, or before the origin;
``duplicate``  a step already accepted on that topic;
``out_of_order`` a step older than the newest accepted one on that topic (never seen).

Missing and duplicated steps
----------------------------
``missing_steps`` is the number of (topic, step) pairs without an accepted message, over
the loop topics that delivered at least one message and steps ``0 .. last_step``;
``duplicate_steps`` the number of duplicate messages. Both are also given per topic.
These definitions depend only on the set of messages, not on how they interleave
across topics, so a bag replay reproduces the live counts.

The nodes' own input counters come on ``run/input_counts`` (one record per node,
:mod:`ibev_msgs_py.inputs_report`) and go into the report as ``input_rejections`` and
``input_dropped``; the awaited nodes that never sent one are ``input_counts_missing``.

Energies
--------
When ``plant/energy`` is on the bus (simulation) E1..E4, their splits, the friction
brake and J1..J4 are the plant's exact cumulative bookkeeping (``energy_source: plant``).
Otherwise (a real-vehicle bag) they are integrated from the sampled contract topics over
the step grid ``t_k = k dt`` (stamps snapped to the grid, so a jittered driver clock does
not bias the integrals; ``energy_source: sampled``): J1 = sum u_c^2 dt with the command held over
its step (zero-order hold, as it is applied), every other integrand with the trapezoid rule
between consecutive steps that carry it; traction/regeneration parts are split at the
linear zero crossing. Quantities that need states not on the bus are NaN and
``unavailable`` names the reason. The sampled figures are always computed as well and
reported under ``sampled`` for comparison.

The other report fields follow the offline runner's definitions (``ibev_energy.offline.runner``,
``RunStats``) with the same float operations in the same step order: speed error
``|v_ref(t_k) - v(t_k)|`` in km/h from ``reference/speed`` and ``plant/vehicle_speed``,
distance the plant's ``distance_m`` from ``plant/energy`` (else ``sum_k v(t_k) dt``),
``saturated_s = dt * #(steps with u_c != unsaturated
command)``, SOC from ``plant/state`` (float64 true state, label ``soc*``) else from
``plant/battery`` (float32). ``soc_end`` is the last sample's SOC (t_{N-1}) unless
``plant/energy`` carries ``soc_frac`` (t_N, as the runner). ``wall_s`` is the receive-time
span of the loop messages (identical live and from the bag).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, List, Mapping, Optional, Tuple

from ibev_energy.metrics import indices
from ibev_msgs_py import contract, inputs_report, provenance
# the shared validation pieces (one table of limits, one vocabulary, one throttle); the
# names are part of this module's interface too (``ibev-analyse``, the monitor node)
from ibev_msgs_py.validate import (KNOWN_JOINTS, LIMITS, REJECT_REASONS,  # noqa: F401
                                   BurstThrottle, Rejected)
from ibev_msgs_py.validate import decode as _decode
from ibev_msgs_py.validate import stamp_of, step_on_grid

#: Joules per watt-hour (the runner's constant).
J_PER_WH = indices.J_PER_WH
#: m/s -> km/h.
KMH_PER_MPS = 3.6
#: rad/s -> rpm.
RPM_PER_RADPS = 60.0 / (2.0 * math.pi)

#: Loop topics (contract names) that the monitor aligns by step.
LOOP_TOPICS = tuple(t.name for t in contract.loop_topics())
#: Topics whose step is the stamp minus one period (stamped at the end of the interval).
END_STAMPED = (contract.PLANT_ENERGY,)
_PLANT_ENERGY = contract.PLANT_ENERGY


# --------------------------------------------------------------------------- decoding
def decode(topic: str, msg: Any) -> Tuple[int, Dict[str, float]]:
    """Validate one contract message and return ``(stamp_ns, values)``.

    The project's one decoder, :func:`ibev_msgs_py.validate.decode`, with the monitor's
    rules (``strict=False``: a joint or label name given twice is not rejected, the later
    value wins; a stamp is ``sec * 1e9 + nanosec`` whatever ``nanosec``). It reads
    messages by attribute, so rclpy and rosbags message objects work alike.

    Parameters
    ----------
    topic : str
        Contract (relative) topic name, e.g. ``"plant/motor"``.
    msg : message object
        rclpy or rosbags message of the contract type of ``topic``.

    Returns
    -------
    stamp_ns : int
        Header stamp (``clock`` for ``clock``) in nanoseconds.
    values : dict[str, float]
        The used fields with unit-carrying names (``i_m_a``, ``v_b_v``, ...). For labelled
        vectors (``plant/state``, ``plant/energy``, ``estimator/state``) the labels.

    Raises
    ------
    Rejected
        With the reason (see module docstring).
    KeyError
        ``topic`` is not a contract topic the decoder knows.
    """
    return _decode(topic, msg, strict=False)


# --------------------------------------------------------------------------- helpers
class Decimator:
    """Keep at most ``max_points`` evenly strided rows of a stream (for plots).

    When full, every other kept row is dropped and the stride doubles, so memory is
    bounded and the kept rows stay evenly spaced in arrival index.
    """

    def __init__(self, columns: Tuple[str, ...], max_points: int = 20000):
        if max_points < 2:
            raise ValueError(f"max_points must be >= 2, got {max_points}")
        self.columns = tuple(columns)
        self.max_points = int(max_points)
        self.stride = 1
        self._n = 0
        self.rows: List[Tuple[float, ...]] = []

    def add(self, row: Tuple[float, ...]) -> None:
        if self._n % self.stride == 0:
            self.rows.append(row)
            if len(self.rows) >= self.max_points:
                self.rows = self.rows[::2]
                self.stride *= 2
        self._n += 1

    def arrays(self) -> Dict[str, Any]:
        """Columns as float64 numpy arrays, shape (n_kept,)."""
        import numpy as np

        data = np.asarray(self.rows, dtype=float).reshape(-1, len(self.columns))
        return {c: data[:, i] for i, c in enumerate(self.columns)}


class _Trapezoid:
    """Streaming trapezoid of f over (t_s, f) pairs, with positive/negative parts."""

    __slots__ = ("t", "f", "total", "pos", "neg")

    def __init__(self) -> None:
        self.t: Optional[float] = None
        self.f = 0.0
        self.total = 0.0
        self.pos = 0.0
        self.neg = 0.0

    def add(self, t_s: float, f: float) -> None:
        if self.t is not None:
            h = t_s - self.t
            a, b = self.f, f
            self.total += 0.5 * (a + b) * h
            if a >= 0.0 and b >= 0.0:
                self.pos += 0.5 * (a + b) * h
            elif a <= 0.0 and b <= 0.0:
                self.neg += 0.5 * (a + b) * h
            else:  # split at the linear zero crossing
                tz = h * a / (a - b)
                if a > 0.0:
                    self.pos += 0.5 * a * tz
                    self.neg += 0.5 * b * (h - tz)
                else:
                    self.neg += 0.5 * a * tz
                    self.pos += 0.5 * b * (h - tz)
        self.t, self.f = t_s, f


# --------------------------------------------------------------------------- the core
@dataclass(frozen=True)
class MonitorConfig:
    """Parameters of :class:`RunMonitor`.

    Attributes
    ----------
    rate_hz : float
        Expected control rate (1 .. 10000 Hz); fixes ``dt_ns``.
    origin_ns : int or None
        Stamp of step 0. ``0`` in sim mode; ``None`` = the first accepted loop stamp (a
        real vehicle stamps with its own clock).
    window_steps : int or None
        Steps kept pending before finalisation (>= 2). ``None``: one second of steps,
        at least 20 (assumed: DDS never delays a loop message by more than 1 s).
    scenario : mapping
        Scenario metadata copied into the report (model, cycle, ...).
    trace_points : int
        Rows kept for plots (:class:`Decimator`); 0 keeps none (the live node).
    vehicle : str or None
        Vehicle parameter file of the plant, for the drive-quality road load, rated power
        and the drive's K_c; None: the default set of the scenario's ``plant`` model
        (none known: the energy ratings and the class are null).
    input_nodes : tuple of str
        Fully qualified names of the nodes that publish ``run/input_counts``; the end of
        a run waits for their records (:meth:`RunMonitor.inputs_in`) and the report lists
        those that never came (``input_counts_missing``). Empty: none awaited.
    """

    rate_hz: float = 100.0
    origin_ns: Optional[int] = 0
    window_steps: Optional[int] = None
    scenario: Mapping[str, Any] = field(default_factory=dict)
    trace_points: int = 20000
    vehicle: Optional[str] = None
    input_nodes: Tuple[str, ...] = ()

    def __post_init__(self) -> None:
        contract.dt_ns_from_rate(self.rate_hz)  # raises with the accepted range
        if self.origin_ns is not None and int(self.origin_ns) < 0:
            raise ValueError(f"origin_ns must be >= 0 or None, got {self.origin_ns}")
        if self.window_steps is not None and int(self.window_steps) < 2:
            raise ValueError(f"window_steps must be >= 2 or None, got {self.window_steps}")
        if int(self.trace_points) != 0 and int(self.trace_points) < 2:
            raise ValueError(f"trace_points must be 0 or >= 2, got {self.trace_points}")

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)

    @property
    def window(self) -> int:
        if self.window_steps is not None:
            return int(self.window_steps)
        return max(20, int(round(self.rate_hz)))


#: Plant-bookkeeping label -> (report key, divisor).
_PLANT_ENERGY_KEYS = (
    ("E1_V2s", "E1_V2s", 1.0),
    ("E2_J", "E2_Wh", J_PER_WH),
    ("E3_J", "E3_Wh", J_PER_WH),
    ("E4_J", "E4_Wh", J_PER_WH),
    ("E4_traction_J", "E4_traction_Wh", J_PER_WH),
    ("E4_regen_J", "E4_regen_Wh", J_PER_WH),
    ("friction_brake_J", "friction_brake_Wh", J_PER_WH),
)
_J_KEYS = ("J1", "J2", "J3", "J4")

#: Columns kept for the Fig. 7 plots (``limit_side``: ``ibev_plant.kernels.limiter_side``
#: of the sample, 1 at the motoring limit).
TRACE_COLUMNS = ("t_s", "speed_kmh", "ref_kmh", "omega_m_rpm", "i_m_a", "u_c", "soc_frac",
                 "v_b_v", "limit_side")


def _find_label(values: Mapping[str, float], key: str) -> Optional[float]:
    """Value of ``key`` or None."""
    return values.get(key)


class RunMonitor:
    """Streaming monitor of one run (see module docstring).

    Feed messages with :meth:`feed`; read :meth:`report` at any time (it finalises all
    pending steps first, so call it at the end, or use :meth:`snapshot` while running).
    """

    def __init__(self, config: MonitorConfig):
        self.config = config
        self.dt_ns = config.dt_ns
        self.dt_s = self.dt_ns * 1e-9
        self._quarter_dt_ns = self.dt_ns // 4
        self.window = config.window
        self.origin_ns: Optional[int] = (None if config.origin_ns is None
                                         else int(config.origin_ns))
        self.accepted: Dict[str, int] = {t: 0 for t in LOOP_TOPICS}
        self.rejected: Dict[str, Dict[str, int]] = {}
        self.duplicates: Dict[str, int] = {t: 0 for t in LOOP_TOPICS}
        self._last_k: Dict[str, int] = {}
        self._recent: Dict[str, Deque[int]] = {t: deque(maxlen=4 * self.window + 8)
                                               for t in LOOP_TOPICS}
        self._pending: Dict[int, Dict[str, Dict[str, float]]] = {}
        self._newest_k = -1
        self._watermark = -1  # steps <= watermark are finalised
        self.end_k: Optional[int] = None
        self.end_cycle: Optional[str] = None
        # run/input_counts: the newest record of each node, and the unreadable ones
        self.input_records: Dict[str, Dict[str, Any]] = {}
        self.input_malformed = 0
        # energy bookkeeping of the plant: latest cumulative values and their step
        self.plant_energy: Optional[Dict[str, float]] = None
        self.plant_energy_k = -1
        # step accumulators
        self.steps = 0  # steps with a command
        self.last_step = -1
        self._n_err = 0
        self._sum_err2 = 0.0
        self._max_err = 0.0
        self._n_sat = 0
        self.soc_start: Optional[float] = None
        self.soc_end: Optional[float] = None
        self._soc_src: Optional[str] = None
        self._distance_m = 0.0
        self._e1, self._e2 = _Trapezoid(), _Trapezoid()
        self._e3, self._e4 = _Trapezoid(), _Trapezoid()
        self._j2, self._j3 = _Trapezoid(), _Trapezoid()
        self._j1 = 0.0
        self._state_soc_label: Optional[str] = None
        self.trace: Optional[Decimator] = (Decimator(TRACE_COLUMNS, config.trace_points)
                                           if config.trace_points else None)
        self._t_first_ns: Optional[int] = None
        self._t_last_ns = 0
        self._init_quality()

    # ------------------------------------------------------------------ input
    def _reject(self, topic: str, reason: str) -> None:
        per = self.rejected.setdefault(topic, {})
        per[reason] = per.get(reason, 0) + 1

    def step_of(self, stamp_ns: int, topic: str = "stamp") -> int:
        """Step index of a stamp, a quarter period of jitter accepted
        (:func:`ibev_msgs_py.validate.step_on_grid`: ``stale``, ``off_grid``)."""
        assert self.origin_ns is not None
        return step_on_grid(topic, stamp_ns, self.origin_ns, self.dt_ns, self._quarter_dt_ns)

    def feed(self, topic: str, msg: Any, log_time_ns: Optional[int] = None) -> Optional[Rejected]:
        """Validate and file one message; return the rejection or None if accepted.

        Parameters
        ----------
        topic : str
            Contract (relative) topic name; other names are ignored (returns None).
        msg : message object
            rclpy or rosbags message of the contract type.
        log_time_ns : int, optional
            Receive time (the bag's log time); its span over the loop messages is the
            report's ``wall_s`` (the same figure live and from the bag).
        """
        if topic == contract.PLANT_START:
            return self._start(msg)
        if topic == contract.INPUT_COUNTS:
            records, bad = inputs_report.records_from_msg(msg)
            self.input_records.update((r["node"], r) for r in records)
            self.input_malformed += bad
            return None
        if topic != contract.PROFILE_END and topic not in self.accepted:
            return None
        if topic in self.accepted:
            self._log_time(log_time_ns)
        try:
            stamp, values = decode(topic, msg)
            if topic == contract.PROFILE_END:
                if self.origin_ns is None:
                    self.origin_ns = stamp
                self.end_k = self.step_of(stamp, topic)
                self.end_cycle = str(getattr(msg, "frame_id", "")) or None
                return None
        except Rejected as rej:
            self._reject(topic, rej.reason)
            return rej
        return self._file(topic, stamp, values)

    def _start(self, msg: Any) -> Optional[Rejected]:
        """``plant/start``: the run's origin ``t_0`` (the start protocol). Before any loop
        message it fixes the origin; one that contradicts an origin already fixed (sim: 0,
        or an earlier start) is rejected as ``duplicate``."""
        try:
            stamp, _ = decode(contract.PLANT_START, msg)
            if self.origin_ns is None:
                self.origin_ns = int(stamp)
            elif int(stamp) != self.origin_ns:
                raise Rejected("duplicate", f"{contract.PLANT_START}: t_0 {stamp} ns, but the "
                               f"run's origin is {self.origin_ns} ns already")
        except Rejected as rej:
            self._reject(contract.PLANT_START, rej.reason)
            return rej
        return None

    def feed_raw(self, topic: str, raw, msgtype: str, fast: Any = None,
                 log_time_ns: Optional[int] = None) -> Tuple[Optional[Rejected], Optional[int]]:
        """:meth:`feed` for serialized bytes (live and from a bag): decoded by ``fast`` (an
        :class:`ibev_msgs_py.wire.WireDecoder` with ``strict=False``), or the reference way
        (rosbags, then :func:`decode` in :meth:`feed`) where it declines or is None.

        Returns
        -------
        rejection : Rejected or None
        stamp_ns : int or None
            The message's stamp when it was accepted (None otherwise).
        """
        if fast is not None and topic in self.accepted:
            try:
                got = fast.decode(topic, raw)
            except Rejected as rej:
                self._log_time(log_time_ns)
                self._reject(topic, rej.reason)
                return rej, None
            if got is not None:
                rej = self.feed_decoded(topic, got[0], got[1], log_time_ns=log_time_ns)
                return rej, (got[0] if rej is None else None)
        from ibev_energy.monitor.bag import deserialize  # rosbags only where something declines
        msg = deserialize(raw, msgtype)
        rej = self.feed(topic, msg, log_time_ns=log_time_ns)
        return rej, (stamp_of(topic, msg) if rej is None else None)

    def _log_time(self, log_time_ns: Optional[int]) -> None:
        if log_time_ns is not None:
            if self._t_first_ns is None:
                self._t_first_ns = int(log_time_ns)
            self._t_last_ns = int(log_time_ns)

    def feed_decoded(self, topic: str, stamp_ns: int, values: Dict[str, float],
                     log_time_ns: Optional[int] = None) -> Optional[Rejected]:
        """:meth:`feed` for a loop message already decoded: ``(stamp_ns, values)`` must be
        what :func:`decode` returns for it (:class:`ibev_msgs_py.wire.WireDecoder` gives
        exactly that).

        Raises
        ------
        KeyError
            ``topic`` is not a loop topic (``reference/end`` goes through :meth:`feed`).
        """
        if topic not in self.accepted:
            raise KeyError(f"feed_decoded: {topic!r} is not a loop topic; accepted: "
                           f"{', '.join(self.accepted)}")
        if log_time_ns is not None:  # _log_time, inline: this runs for every message
            if self._t_first_ns is None:
                self._t_first_ns = int(log_time_ns)
            self._t_last_ns = int(log_time_ns)
        return self._file(topic, stamp_ns, values)

    def _file(self, topic: str, stamp: int, values: Dict[str, float]) -> Optional[Rejected]:
        """Align a decoded loop message to its step and keep it (or reject it)."""
        try:
            end_stamped = topic in END_STAMPED
            origin = self.origin_ns
            if origin is None:
                origin = self.origin_ns = stamp - (self.dt_ns if end_stamped else 0)
            k = step_on_grid(topic, stamp, origin, self.dt_ns, self._quarter_dt_ns)
            if end_stamped:
                k -= 1
            if k < 0:
                raise Rejected("stale", f"{topic} stamp {stamp} ns before the first step")
            if k <= self._watermark:
                raise Rejected("stale",
                               f"{topic} step {k} already finalised (<= {self._watermark})")
            last = self._last_k.get(topic)
            if last is not None and k <= last:
                if k in self._recent[topic]:
                    self.duplicates[topic] += 1
                    raise Rejected("duplicate", f"{topic} step {k} already received")
                raise Rejected("out_of_order", f"{topic} step {k} after step {last}")
        except Rejected as rej:
            self._reject(topic, rej.reason)
            return rej
        self._last_k[topic] = k
        self._recent[topic].append(k)
        self.accepted[topic] += 1
        rec = self._pending.get(k)
        if rec is None:
            rec = self._pending[k] = {}
        rec[topic] = values
        if topic == _PLANT_ENERGY and k > self.plant_energy_k:
            self.plant_energy, self.plant_energy_k = values, k
        if k > self._newest_k:
            self._newest_k = k
            self._finalise_upto(k - self.window)
        return None

    # ------------------------------------------------------------------ steps
    def _finalise_upto(self, k_max: int) -> None:
        w = self._watermark
        if k_max <= w:
            return
        pending = self._pending  # every key is > the watermark (older steps are stale)
        if k_max - w <= 2 * len(pending) + 8:  # the usual case: the window moves a step
            for k in range(w + 1, k_max + 1):
                rec = pending.pop(k, None)
                if rec is not None:
                    self._finalise(k, rec)
        else:  # a jump: only the pending steps, in order
            for k in sorted(j for j in pending if j <= k_max):
                self._finalise(k, pending.pop(k))
        self._watermark = k_max

    def _finalise(self, k: int, rec: Dict[str, Dict[str, float]]) -> None:
        t_s = k * self.dt_s
        if self.end_k is not None and k > self.end_k:
            # a sample after the last step (the state at t_N): only the final SOC counts
            soc = self._soc(rec.get(contract.PLANT_STATE), rec.get(contract.BATTERY))
            if soc is not None:
                self.soc_end = soc
            return
        cmd = rec.get(contract.COMMAND)
        veh = rec.get(contract.VEHICLE_SPEED)
        ref = rec.get(contract.SPEED_REFERENCE)
        mot = rec.get(contract.MOTOR)
        js = rec.get(contract.JOINT_STATES)
        bat = rec.get(contract.BATTERY)
        st = rec.get(contract.PLANT_STATE)
        side = self._quality_step(k, veh, ref, mot, cmd, st, rec.get(contract.ESTIMATE), js)
        if cmd is not None:
            self.steps += 1
            self.last_step = max(self.last_step, k)
            u = cmd["u_c"]
            self._j1 += u * u * self.dt_s  # held over [t_k, t_k+1)
            if abs(cmd["u_unsat"] - u) > 0.0:
                self._n_sat += 1
        if veh is not None and ref is not None:
            # same float operations, in the same order, as the offline runner's RunStats
            err_kmh = abs(ref["speed_mps"] - veh["speed_mps"]) * KMH_PER_MPS
            self._n_err += 1
            self._sum_err2 += err_kmh * err_kmh
            if err_kmh > self._max_err:
                self._max_err = err_kmh
        if veh is not None:
            # rectangle sum, as the runner (equal to the trapezoid for a cycle that starts
            # and ends at rest); a missing step contributes nothing
            self._distance_m += veh["speed_mps"] * self.dt_s
        soc = self._soc(st, bat)
        if soc is not None:
            if self.soc_start is None:
                self.soc_start = soc
            self.soc_end = soc
        omega = js.get("motor_omega_radps") if js else None
        if mot is not None:
            self._e1.add(t_s, mot["v_m_v"] ** 2)
            self._e3.add(t_s, mot["v_m_v"] * mot["i_m_a"])
            if omega is not None:
                self._j2.add(t_s, mot["i_m_a"] * omega)
            if cmd is not None:
                self._j3.add(t_s, cmd["u_c"] * mot["i_m_a"])
        if js is not None and omega is not None and "motor_torque_nm" in js:
            self._e2.add(t_s, js["motor_torque_nm"] * omega)
        if bat is not None:
            v_b = mot["v_b_v"] if mot is not None else bat["v_b_v"]  # float64 copy if present
            self._e4.add(t_s, v_b * bat["i_b_a"])
        if self.trace is None:
            return
        self.trace.add((
            t_s,
            veh["speed_mps"] * KMH_PER_MPS if veh else math.nan,
            ref["speed_mps"] * KMH_PER_MPS if ref else math.nan,
            omega * RPM_PER_RADPS if omega is not None else math.nan,
            mot["i_m_a"] if mot else math.nan,
            cmd["u_c"] if cmd else math.nan,
            soc if soc is not None else math.nan,
            (mot["v_b_v"] if mot else (bat["v_b_v"] if bat else math.nan)),
            float(side),
        ))

    def _soc(self, st: Optional[Dict[str, float]],
             bat: Optional[Dict[str, float]]) -> Optional[float]:
        # prefer the float64 true state when the plant publishes it (BatteryState is float32)
        if st is not None:
            if self._state_soc_label is None:
                self._state_soc_label = next((n for n in st if n.startswith("soc")), "")
            if self._state_soc_label and self._state_soc_label in st:
                return st[self._state_soc_label]
        if bat is not None:
            return bat["soc_frac"]
        return None

    # ------------------------------------------------------------------ quality
    def _init_quality(self) -> None:
        """Drive quality and estimation error (``docs/drive_quality.md``): the vehicle from
        ``config.vehicle`` or the plant model's default set."""
        import numpy as np

        from ibev_energy.metrics.drive_quality import DriveQuality
        from ibev_plant import kernels as PK

        sc = self.config.scenario
        plant = sc.get("plant")
        self._params = None
        self._plant_states: Optional[Tuple[Tuple[str, ...], Tuple[str, ...]]] = None
        if self.config.vehicle:
            from ibev_energy.offline.overrides import load_vehicle
            self._params = load_vehicle(self.config.vehicle)
        elif plant:
            from ibev_plant.models import default_params_for
            self._params = default_params_for(plant)
        if plant and self._params is not None:
            from ibev_plant.models import make_model
            m = make_model(plant, self._params)
            self._plant_states = (tuple(m.state_names), tuple(m.state_units))
        self._k_c = self._params.motor.k_c if self._params is not None else 1.0
        from ibev_plant.params import pack_params
        self._p_pack = pack_params(self._params) if self._params is not None else None
        vq = self._vehicle_quality()
        self.dq = DriveQuality(None, self.dt_s, vq.road_load)
        self._dq_filled = 0
        self._dq_last = (0.0, 0.0)  # (speed, reference) held over a missing step
        self._u_prev = 0.0  # the command of the step before (the drive's held duty)
        self._sig = np.zeros(PK.NSIG)
        self._limiter_side = PK.limiter_side
        self._at_full_load = PK.at_full_load
        self._sig_cmd, self._sig_vm = int(PK.Sig.V_CMD), int(PK.Sig.V_M)
        self.ee = None  # EstimationError, made at the first step with both vectors

    def _vehicle_quality(self):
        from ibev_energy.metrics.drive_quality import vehicle_quality
        sc = self.config.scenario
        return vehicle_quality(self._params, sc.get("plant"),
                               sc.get("cycle") or self.end_cycle or "")

    def _at_limit(self, mot: Optional[Dict[str, float]], js=None, st=None) -> bool:
        """Full load in the sample of this step (``ibev_plant.kernels.at_full_load``): the
        plant's signals rebuilt from the bus, V_cmd = K_c V_b u (the held command, clipped as
        the plant clips it) and the applied V_m; the motor current of ``plant/motor`` and the
        motor speed of ``plant/state`` (simulation: the true state, as offline) or else of
        the joint states. Unlimited, the drive's V_b is the commanded one and V_m equals
        V_cmd to rounding; the kernel's 1e-6 relative margin absorbs that."""
        if mot is None:
            return False
        u = min(max(self._u_prev, -1.0), 1.0)
        sig = self._sig
        sig[self._sig_cmd] = self._k_c * mot["v_b_v"] * u
        sig[self._sig_vm] = mot["v_m_v"]
        if self._limiter_side(u, sig) > 0:
            return True
        omega = math.nan
        if st is not None:
            omega = st.get("omega_m_radps", math.nan)
        if not math.isfinite(omega) and js is not None:
            omega = js.get("motor_omega_radps", math.nan)
        if self._p_pack is None or not math.isfinite(omega):
            return u >= 1.0
        return bool(self._at_full_load(u, sig, mot["i_m_a"], omega, self._p_pack))

    def _quality_step(self, k: int, veh, ref, mot, cmd, st, est, js=None) -> int:
        """Feed step k to the drive-quality accumulator and the estimation error; returns
        the limiter side (for the trace). Missing steps before it are filled by holding."""
        dq = self.dq
        while dq.steps < k:  # steps with no message at all: hold the last values
            dq.add(dq.steps, self._dq_last[0], False, reference_mps=self._dq_last[1])
            self._dq_filled += 1
        v = veh["speed_mps"] if veh is not None else self._dq_last[0]
        r = ref["speed_mps"] if ref is not None else self._dq_last[1]
        if veh is None or ref is None:
            self._dq_filled += 1
        limited = self._at_limit(mot, js, st)
        dq.add(k, v, limited, reference_mps=r)
        self._dq_last = (v, r)
        if cmd is not None:
            self._u_prev = cmd["u_c"]
        if st is not None and est is not None:
            if self.ee is None:
                self._make_ee(st, est)
            if self.ee is not None:
                try:
                    self.ee.add([est[n] for n in self.ee.design_labels],
                                [st[n] for n in self.ee.plant_labels])
                except KeyError:
                    pass  # a message with other labels: not this run's estimate
        return 1 if limited else 0

    def warm_up(self) -> None:
        """Two finalised steps of a copy of this core (at rest, the plant's state names for
        the estimate too): the kernels a step calls (drive quality, the full-load test, the
        estimation error) are loaded. A live monitor's first finalised step would pay for
        them otherwise (25 ms measured), in a realtime run in the loop's process."""
        import copy
        c = copy.deepcopy(self)
        names = c._plant_states[0] if c._plant_states is not None else ("omega_m_radps",)
        st = {n: 0.0 for n in names}
        mot = {"v_b_v": 300.0, "v_m_v": 10.0, "i_m_a": 1.0}
        for k in range(2):
            c._quality_step(k, {"speed_mps": 1.0}, {"speed_mps": 1.0}, mot, {"u_c": 0.1},
                            st, dict(st), {"motor_omega_radps": 10.0})

    def _make_ee(self, st: Dict[str, float], est: Dict[str, float]) -> None:
        from ibev_energy.metrics.estimation_error import EstimationError
        if self._plant_states is not None:
            names, units = self._plant_states
            have = [(n, u) for n, u in zip(names, units) if n in st]
        else:  # a foreign bag: the published labels are the truth, units unknown
            have = [(n, "") for n in st]
        self.ee = EstimationError(tuple(est), [n for n, _ in have], [u for _, u in have])

    def quality_blocks(self) -> Dict[str, Any]:
        """The report's ``drive_quality`` and ``estimation_error`` blocks (as the offline
        runner's, ``ibev_energy.offline.scenario.quality_blocks``)."""
        from ibev_energy.metrics.drive_quality import report_block
        vq = self._vehicle_quality()
        self.dq.wltc = vq.wltc
        ee = self.ee
        return {
            "drive_quality": report_block(self.dq.result(), vq, self._dq_filled),
            "estimation_error": ee.report() if ee is not None else {},
            "estimation_error_without_truth": ee.without_truth() if ee is not None else [],
        }

    # ------------------------------------------------------------------ output
    def is_finished(self) -> bool:
        """True once ``reference/end`` arrived and the last step's command (and, if the plant
        publishes bookkeeping, the final ``plant/energy``) were accepted."""
        if self.end_k is None:
            return False
        if self._last_k.get(contract.COMMAND, -1) < self.end_k:
            return False
        if self.accepted[contract.PLANT_ENERGY] and self.plant_energy_k < self.end_k:
            return False
        return True

    def all_at_end(self) -> bool:
        """True once every loop topic the run carries has its last step too: the end
        (:meth:`is_finished`) can arrive before the last sample of another topic, since
        DDS does not order messages across topics (the final books before the last
        estimate)."""
        if self.end_k is None:
            return False
        return all(self._last_k.get(t, -1) >= self.end_k for t in LOOP_TOPICS
                   if self.accepted[t])

    def inputs_in(self) -> bool:
        """True once every node of ``config.input_nodes`` has sent its input counters."""
        return all(n in self.input_records for n in self.config.input_nodes)

    def counters(self) -> Dict[str, Any]:
        """Missing/duplicate/rejected counters as of now (see module docstring)."""
        last = self.end_k if self.end_k is not None else self.last_step
        n = last + 1
        missing: Dict[str, int] = {}
        for t in LOOP_TOPICS:
            if self.accepted[t]:
                # accepted steps of a topic are unique and increasing; those after `last`
                # (a step in flight when the run stopped) are still in the recent window
                beyond = sum(1 for k in self._recent[t] if k > last)
                missing[t] = max(0, n - (self.accepted[t] - beyond))
        return {
            "missing_steps": int(sum(missing.values())),
            "missing_by_topic": {t: v for t, v in missing.items() if v},
            "duplicate_steps": int(sum(self.duplicates.values())),
            "duplicates_by_topic": {t: v for t, v in self.duplicates.items() if v},
            "rejected": {t: dict(sorted(r.items())) for t, r in sorted(self.rejected.items())},
            "rejected_total": int(sum(sum(r.values()) for r in self.rejected.values())),
            "messages": {t: v for t, v in self.accepted.items() if v},
        }

    def energy_fields(self) -> Tuple[Dict[str, float], str, Dict[str, str]]:
        """(fields, energy_source, unavailable) for E1..E4, splits, friction brake, J1..J4."""
        sampled = {
            "E1_V2s": self._e1.total,
            "E2_Wh": self._e2.total / J_PER_WH,
            "E3_Wh": self._e3.total / J_PER_WH,
            "E4_Wh": self._e4.total / J_PER_WH,
            "E4_traction_Wh": self._e4.pos / J_PER_WH,
            "E4_regen_Wh": 0.0 - self._e4.neg / J_PER_WH,  # >= 0, as the plant books it
            "friction_brake_Wh": math.nan,
            "J1": self._j1, "J2": self._j2.total, "J3": self._j3.total, "J4": math.nan,
        }
        unavailable = {
            "friction_brake_Wh": "the friction brake is not on the contract topics",
            "J4": "(42a)/(42b) need battery model states (SOC_n, V_c1, V_c2 / Q_b, theta_b, i_1) "
                  "that are not on the contract topics",
        }
        if self.accepted[contract.MOTOR] == 0:
            for key in ("E1_V2s", "E3_Wh", "J2", "J3"):
                sampled[key] = math.nan
                unavailable[key] = "plant/motor not on the bus"
        if self.accepted[contract.BATTERY] == 0:
            for key in ("E4_Wh", "E4_traction_Wh", "E4_regen_Wh"):
                sampled[key] = math.nan
                unavailable[key] = "plant/battery not on the bus"
        if self.accepted[contract.JOINT_STATES] == 0:
            for key in ("E2_Wh", "J2"):
                sampled[key] = math.nan
                unavailable[key] = "plant/joint_states not on the bus"
        if self.plant_energy is None:
            return sampled, "sampled", unavailable
        pe = self.plant_energy
        try:
            # the one copy of the J -> Wh block, shared with the offline runner
            fields = indices.EnergyTotals.from_plant_energy(pe).report_fields(1.0)
            fields.pop("Wh_per_km")
            return fields, "plant", {}
        except (KeyError, ValueError) as exc:
            reason = str(exc)
        out: Dict[str, float] = {}
        unavailable = {}
        for label, key, div in _PLANT_ENERGY_KEYS:
            v = pe.get(label)
            out[key] = math.nan if v is None else v / div
            if v is None or not math.isfinite(v):
                unavailable[key] = f"plant/energy: {reason}"
        for key in _J_KEYS:
            v = pe.get(key)
            out[key] = math.nan if v is None else v
            if v is None:
                unavailable[key] = f"plant/energy has no label {key}"
        return out, "plant", unavailable

    def report(self, complete: Optional[bool] = None,
               wall_s: Optional[float] = None) -> Dict[str, Any]:
        """Finalise every pending step and return the report dict.

        Parameters
        ----------
        complete : bool or None
            Override; ``None`` = :meth:`is_finished`.
        wall_s : float, optional
            Wall time of the run (s); default :meth:`wall_span_s`.
        """
        self._finalise_upto(max(self._pending, default=self._watermark))
        return self._build(complete, self.wall_span_s() if wall_s is None else wall_s)

    def _build(self, complete: Optional[bool], wall_s: float) -> Dict[str, Any]:
        sc = dict(self.config.scenario)
        energy, source, unavailable = self.energy_fields()
        if source == "plant":
            sampled, _, _ = self._sampled_only()
        else:
            sampled = None
        distance_m = self._distance_m
        soc_end = self.soc_end
        if source == "plant" and self.plant_energy is not None:
            # the runner's distance is the plant's own quadrature state over [0, t_N]
            distance_m = self.plant_energy.get("distance_m", distance_m)
            # the runner's soc_end is the state after the last step (t_N); the samples stop
            # at t_{N-1}, so a plant that books soc_frac with its energies (stamped t_{k+1})
            # supplies the exact figure
            soc_end = self.plant_energy.get("soc_frac", soc_end)
        distance_km = distance_m / 1000.0
        rep: Dict[str, Any] = {
            "model": sc.get("model"),
            "design_model": sc.get("design_model"),
            "plant": sc.get("plant"),
            "cycle": sc.get("cycle") or self.end_cycle,
            "estimator": sc.get("estimator"),
            "controller": sc.get("controller"),
            "noise": sc.get("noise"),
            "seed": sc.get("seed"),
            "rate_hz": float(self.config.rate_hz),
            "engine": sc.get("engine", "ros"),
            "duration_s": self.steps * self.dt_s,
            "distance_km": distance_km,
        }
        rep.update(energy)
        rep.update({
            "Wh_per_km": (energy["E4_Wh"] / distance_km) if distance_km > 0 else math.nan,
            "soc_start": self.soc_start if self.soc_start is not None else math.nan,
            "soc_end": soc_end if soc_end is not None else math.nan,
            "soc_change": ((soc_end - self.soc_start) if self.soc_start is not None
                           and soc_end is not None else math.nan),
            "speed_rmse_kmh": math.sqrt(self._sum_err2 / self._n_err) if self._n_err else math.nan,
            "speed_max_err_kmh": self._max_err if self._n_err else math.nan,
            "saturated_s": self._n_sat * self.dt_s,
            "steps": self.steps,
            "wall_s": wall_s,
            "complete": self.is_finished() if complete is None else bool(complete),
            "last_step": self.last_step,
            "end_step": self.end_k,
            "energy_source": source,
            "energy_step": self.plant_energy_k if source == "plant" else self.last_step,
        })
        rep.update({k: sc[k] for k in provenance.KEYS if k in sc})
        rep.update(self.counters())
        if self.input_records or self.input_malformed or self.config.input_nodes:
            rep.update(inputs_report.report_fields(self.input_records, self.input_malformed,
                                                   self.config.input_nodes))
        if rep["complete"]:  # a stopped run misses its rest anyway: complete false says it
            rep.update(lossless_fields(rep))
        rep["unavailable"] = unavailable
        if sampled is not None:
            rep["sampled"] = sampled
        rep.update(self.quality_blocks())
        order = [k for k in report_keys() if k in rep]
        return {**{k: rep[k] for k in order}, **{k: v for k, v in rep.items() if k not in order}}

    def _sampled_only(self):
        saved = self.plant_energy
        self.plant_energy = None
        try:
            return self.energy_fields()
        finally:
            self.plant_energy = saved

    def snapshot(self) -> Dict[str, Any]:
        """The report as of now without finalising pending steps (for live publishing)."""
        return self._build(None, self.wall_span_s())

    def wall_span_s(self) -> float:
        """Receive-time span (s) of the loop messages fed with a ``log_time_ns`` (NaN if none)."""
        if self._t_first_ns is None:
            return math.nan
        return (self._t_last_ns - self._t_first_ns) * 1e-9


def lossless_fields(rep: Dict[str, Any]) -> Dict[str, Any]:
    """``{"lossless": False, "loss": "..."}`` when ``rep`` misses steps, else ``{}``.

    ``complete`` says the run reached its end; this says what of it never arrived. Added to
    complete reports only (an incomplete one misses the steps after its stop anyway).
    """
    missing = int(rep.get("missing_steps") or 0)
    if missing <= 0:
        return {}
    by_topic = rep.get("missing_by_topic") or {}
    where = ", ".join(f"{t} {n}" for t, n in sorted(by_topic.items()))
    return {"lossless": False,
            "loss": f"{missing} (topic, step) pair(s) never received ({where}); figures "
                    "integrated from the samples lack them"}


def report_keys() -> Tuple[str, ...]:
    """Keys of the ``ibev-sim --json`` report in its order (the report of both engines)."""
    from ibev_energy.offline.scenario import REPORT_KEYS  # lazy: it pulls in the cores
    return tuple(REPORT_KEYS)
