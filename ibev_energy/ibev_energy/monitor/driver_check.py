"""Does a vehicle driver keep the topic contract? The pure core of ``ibev-check-driver``
(the command: :mod:`ibev_energy.monitor.driver_check_cli`).

A hardware-in-the-loop user replaces the simulated plant by a driver node of a real vehicle
(``docs/ros_runtime.md``, "Replacing the simulated plant with a real vehicle driver"). This
module checks, topic by topic, what such a driver publishes against the contract
(:mod:`ibev_msgs_py.contract`) before a run, from a live listen (``--listen S``, the rclpy
side is :mod:`ibev_energy.monitor.driver_check_node`) or from a bag (``--bag DIR``):

``present``      the topic has messages (a missing driver topic, or a publisher that sends
                 nothing, fails);
``publishers``   (live) exactly one publisher;
``type``         the contract's message type, and bytes that decode as that type;
``rate``         samples per second of stamp time and, live or from a realtime bag, the
                 wall-clock rate (1 / the median interval of the publish times live, of
                 the receive times in a bag) within 10 % of ``--rate-hz``;
``stamp_grid``   every stamp on the grid ``t_0 + k dt`` of the rate (a quarter period, the
                 monitor's rule: :class:`ibev_msgs_py.validate.InputGuard`);
``stamp_order``  stamps increase, no step twice, no step left out;
``common_grid``  every topic on the grid of ``plant/joint_states`` (one sample time per step);
``finite``       no NaN or inf where the contract does not allow one
                 (:func:`ibev_msgs_py.validate.decode`);
``range``        every value within the nodes' rejection bounds (``validate.LIMITS``) and
                 within the plausible physical range of :data:`PLAUSIBLE`;
``fields``       array lengths, joint names (``motor`` and ``wheel``, nothing unknown), labels;
``battery_sign`` the ROS sign of ``BatteryState.current`` (negative while discharging): while
                 the motor takes electrical power the battery must deliver at least about
                 as much (power balance ``V_b i_b`` vs ``V_m i_m``);
``v_b_match``    ``plant/motor`` z (battery voltage) equals ``plant/battery`` voltage (a
                 swapped vector component shows here);
``qos``          the publisher's offered reliability, durability and depth (live: from the
                 graph; a bag: its ``offered_qos_profiles``) against the contract;
``sim_only``     a driver publishes none of ``clock`` and ``plant/energy`` (simulation only:
                 the monitor would take its energies from ``plant/energy`` instead of
                 integrating the samples); allowed when the source is a simulation;
``subscribed``   (live) the driver subscribes to ``control/command`` and, latched
                 (transient local), to ``reference/end``;
``start``        (realtime) ``plant/start`` came exactly once, and the first sample of
                 ``plant/joint_states`` lies at or after its stamp t_0, on the grid
                 ``t_0 + k dt`` (the start protocol: every node takes its step 0 from it).

:class:`DriverCheck` is the core: feed it ``(topic, type, receive time, message or raw
bytes)`` and the endpoints' QoS, then :meth:`DriverCheck.report`. It decodes every message
once, with :func:`ibev_msgs_py.validate.decode` (raw bytes through
:func:`ibev_energy.monitor.bag.deserialize` first), and applies the stamp rules of
:class:`~ibev_msgs_py.validate.InputGuard`; it keeps running statistics, so memory does
not grow with a long bag. No rclpy here.

Exit status of the command: 0 every check ok (or skipped), 1 a check failed, 2 bad usage,
130 interrupted (Ctrl-C; the report of what was heard is printed).
"""

from __future__ import annotations

import array
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ibev_msgs_py import contract, validate
from ibev_msgs_py.validate import Rejected

#: What a driver publishes (required), may publish, and must not publish (simulation only).
DRIVER_TOPICS = (contract.JOINT_STATES, contract.BATTERY, contract.MOTOR,
                 contract.VEHICLE_SPEED)
OPTIONAL_TOPICS = (contract.PLANT_STATE,)
SIM_ONLY_TOPICS = (contract.CLOCK, contract.PLANT_ENERGY)
#: What a driver subscribes to (checked live: a bag does not record subscriptions).
SUBSCRIBED_TOPICS = (contract.COMMAND, contract.PROFILE_END)
#: Published once, latched, before the first sample (the start protocol).
START_TOPIC = contract.PLANT_START
#: The topic whose grid every other one must share (the profile answers it in realtime).
GRID_TOPIC = contract.JOINT_STATES
#: Joints ``plant/joint_states`` must hold (``validate.KNOWN_JOINTS`` lists the allowed ones).
REQUIRED_JOINTS = ("motor", "wheel")

STATUSES = ("ok", "FAIL", "skip")
TIME_MODES = ("realtime", "sim")

#: Plausible physical range of each decoded value kind: ``(lo, hi, reason)``. Each lies
#: within ``validate.LIMITS`` (what every node rejects, about ten times the reconstructed
#: vehicle); between the two a value passes the nodes but is not a road EV's, usually a
#: unit or wiring error. Assumed from the reconstructed 72 V vehicle and road EVs in general.
PLAUSIBLE: Dict[str, Tuple[float, float, str]] = {
    "speed_mps": (-20.0, 70.0, "a road vehicle: up to 252 km/h forward, 72 km/h reverse "
                  "(km/h sent as m/s shows here at speed)"),
    "omega_radps": (-2000.0, 2000.0, "traction motors turn below about 19000 rpm (the "
                    "reconstructed vehicle: about 3000 rpm at 60 km/h); rpm sent as rad/s "
                    "shows here"),
    "torque_nm": (-5000.0, 5000.0, "motor torque up to hundreds of N*m, times the final "
                  "drive at the wheel"),
    "current_a": (-2000.0, 2000.0, "traction currents are hundreds of amperes (the "
                  "reconstructed drive limits i_m to 700 A); mA sent as A shows here"),
    "v_b_v": (1.0, 1000.0, "a traction battery's voltage is positive (0 = not measured) and "
              "at most about 1000 V (800 V class packs)"),
    "v_m_v": (-1000.0, 1000.0, "the motor voltage is at most the battery's (V_m = K_c V_b u_c)"),
    "soc_frac": (0.0, 1.0, "BatteryState.percentage is the state of charge as a fraction "
                 "0..1, not percent"),
    "temp_c": (-40.0, 80.0, "a cell temperature in degC (NaN when not measured); kelvin shows "
               "here"),
    "charge_ah": (0.0, 5000.0, "the charge of a traction pack: tens to hundreds of Ah (NaN when "
                  "not measured)"),
}
#: ``validate.LIMITS`` kind of each :data:`PLAUSIBLE` kind (a test checks the nesting).
LIMITS_KIND = {"speed_mps": "speed_mps", "omega_radps": "omega_radps",
               "torque_nm": "torque_nm", "current_a": "current_a", "v_b_v": "voltage_v",
               "v_m_v": "voltage_v", "soc_frac": "soc_frac", "temp_c": "temp_c",
               "charge_ah": "charge_ah"}

#: Above this motor electrical power (W) the battery must be discharging, whatever the
#: losses (assumed: below it a current sensor's offset could decide the sign).
MOTORING_MIN_W = 100.0
#: Motoring samples needed before the battery sign is judged.
MIN_MOTORING_SAMPLES = 10
#: Share of motoring samples that must agree on a sign (either way) to call it.
SIGN_AGREEMENT = 0.95
#: While motoring, battery power / motor electrical power below this breaks the power
#: balance (the battery cannot deliver less than the motor takes): a scaled current or
#: voltage, or another battery.
MIN_POWER_RATIO = 0.5
#: ``plant/motor`` z and ``plant/battery`` voltage agree within max(this V, 2 %) (BatteryState
#: is float32; a real driver may read them from two sensors).
V_B_MATCH_ABS_V, V_B_MATCH_REL = 1.0, 0.02
#: Stamp-paired samples kept while waiting for their partner topic (bounded memory).
MAX_PENDING = 4096


def _median_rate(gaps: Sequence[int]) -> Optional[float]:
    """1 / the median interval (Hz), None without intervals."""
    if not len(gaps):
        return None
    med = statistics.median(gaps)
    return 1e9 / med if med > 0 else math.inf


def _ms(ns: int) -> str:
    return f"{ns * 1e-6:g} ms"


def kind_of(key: str) -> Optional[str]:
    """:data:`PLAUSIBLE` kind of a value key of :func:`validate.decode` (None: no range)."""
    if key in PLAUSIBLE and key not in ("omega_radps", "torque_nm"):
        return key
    if key in ("i_m_a", "i_b_a"):
        return "current_a"
    if key.endswith("_omega_radps"):
        return "omega_radps"
    if key.endswith("_torque_nm"):
        return "torque_nm"
    return None  # joint angles are cumulative; labelled vectors carry their own units


@dataclass(frozen=True)
class Endpoint:
    """One publisher or subscription of a topic, as the graph or a bag describes it.

    ``reliability`` / ``durability`` in the contract's words (``reliable``,
    ``best_effort``, ``volatile``, ``transient_local``) or ``unknown``; ``depth`` None
    where it is not announced (DDS discovery does not carry the history depth).
    """

    node: str
    msgtype: str
    reliability: str = "unknown"
    durability: str = "unknown"
    depth: Optional[int] = None


@dataclass(frozen=True)
class CheckConfig:
    """What the driver is checked against.

    Parameters
    ----------
    rate_hz : float
        Control rate (Hz); the stamp grid's period is ``contract.dt_ns_from_rate``.
    time_mode : str
        ``realtime`` (a vehicle driver: sim-only topics fail, the receive rate is checked)
        or ``sim`` (a simulated plant in lock-step, e.g. the bag of a ``run_cycle.sh`` run:
        sim-only topics allowed, receive times are not the control rate).
    source : str
        ``listen`` or ``bag`` (what the report says; ``publishers`` and ``subscribed``
        are checked live only).
    rate_tolerance : float
        Accepted relative error of the rates (samples per second of stamp time and of
        receive time).
    """

    rate_hz: float = 100.0
    time_mode: str = "realtime"
    source: str = "listen"
    rate_tolerance: float = 0.10

    def __post_init__(self):
        contract.dt_ns_from_rate(self.rate_hz)  # raises naming the accepted range
        if self.time_mode not in TIME_MODES:
            raise ValueError(f"time_mode: {self.time_mode!r} is not accepted; accepted: "
                             f"{', '.join(TIME_MODES)}")
        if self.source not in ("listen", "bag"):
            raise ValueError(f"source: {self.source!r} is not accepted; accepted: listen, bag")
        if not (0.0 < self.rate_tolerance < 1.0):
            raise ValueError(f"rate_tolerance: {self.rate_tolerance!r}, accepted (0, 1)")

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)


class _Count:
    """How often something happened, and the first time's description."""

    __slots__ = ("n", "first")

    def __init__(self):
        self.n, self.first = 0, ""

    def hit(self, detail: str) -> None:
        if not self.n:
            self.first = detail
        self.n += 1


@dataclass
class _TopicStats:
    count: int = 0
    first_recv_ns: Optional[int] = None
    last_recv_ns: Optional[int] = None
    recv_gaps: array.array = field(default_factory=lambda: array.array("q"))  # ns
    last_sent_ns: Optional[int] = None
    sent_gaps: array.array = field(default_factory=lambda: array.array("q"))  # ns
    types: Dict[str, int] = field(default_factory=dict)
    undecodable: _Count = field(default_factory=_Count)
    accepted: int = 0  # messages whose stamp the guard accepted
    first_stamp: Optional[int] = None
    last_stamp: Optional[int] = None
    last_k: Optional[int] = None
    jitter_ns: int = 0
    missing_steps: int = 0
    first_gap: str = ""
    stamp_reasons: Dict[str, _Count] = field(default_factory=dict)
    value_reasons: Dict[str, _Count] = field(default_factory=dict)
    implausible: Dict[str, _Count] = field(default_factory=dict)
    joints_missing: _Count = field(default_factory=_Count)


class DriverCheck:
    """The driver contract checker (pure): feed messages and endpoints, then :meth:`report`.

    Parameters
    ----------
    cfg : CheckConfig
    """

    def __init__(self, cfg: CheckConfig):
        self.cfg = cfg
        self.dt_ns = cfg.dt_ns
        self._stats: Dict[str, _TopicStats] = {}
        self._guards: Dict[str, validate.InputGuard] = {}
        self._pubs: Dict[str, List[Endpoint]] = {}
        self._subs: Dict[str, List[Endpoint]] = {}
        self._other_ns: Dict[str, List[str]] = {}
        # stamp-paired power samples: stamp -> (P_m, z = V_b of plant/motor) / (P_b, V_b)
        self._motor: Dict[int, Tuple[float, float]] = {}
        self._battery: Dict[int, Tuple[float, float]] = {}
        self.motoring = 0
        self.discharging = _Count()
        self.charging = _Count()  # battery charging while the motor takes power
        self.ratios = array.array("d")  # V_b i_b / V_m i_m while motoring
        self.v_b_pairs = 0
        self.v_b_mismatch = _Count()
        self._listened_s: Optional[float] = None
        self.start_stamps: List[int] = []  # plant/start stamps heard (one expected)
        self.start_types: Dict[str, int] = {}

    # ------------------------------------------------------------------ inputs
    @staticmethod
    def watched(topic: str) -> bool:
        """True for the topics this checker looks at."""
        return topic in DRIVER_TOPICS + OPTIONAL_TOPICS + SIM_ONLY_TOPICS + (START_TOPIC,)

    def publishers(self, topic: str, endpoints: Sequence[Endpoint]) -> None:
        """The publishers of ``topic`` (live graph, or a bag's connections)."""
        self._pubs[topic] = list(endpoints)

    def subscribers(self, topic: str, endpoints: Sequence[Endpoint]) -> None:
        """The subscriptions of ``topic`` other than the checker's own (live only)."""
        self._subs[topic] = list(endpoints)

    def elsewhere(self, topic: str, names: Sequence[str]) -> None:
        """Fully qualified names of ``topic`` found in other namespaces (a hint when missing)."""
        self._other_ns[topic] = list(names)

    def feed(self, topic: str, msgtype: str, recv_ns: int, msg: Any,
             sent_ns: Optional[int] = None) -> None:
        """One received message.

        Parameters
        ----------
        topic : str
            Contract (relative) name; topics the checker does not watch are ignored.
        msgtype : str
            The type it was sent as (``pkg/msg/Type``).
        recv_ns : int
            Receive time (ns; a bag's log time).
        msg : message object, or bytes
            An rclpy or rosbags message, or its CDR bytes (deserialized here, once).
        sent_ns : int, optional
            When the publisher sent it (live: the middleware's source timestamp). The rate
            is judged on these where given: the receive side adds the checker's own
            machine (bursts when its process is starved or a reliable repair delivers
            several samples at once, measured here under load), which is not the driver.
        """
        if not self.watched(topic):
            return
        if topic == START_TOPIC:
            self._start(msgtype, msg)
            return
        st = self._stats.setdefault(topic, _TopicStats())
        st.count += 1
        if st.first_recv_ns is None:
            st.first_recv_ns = int(recv_ns)
        else:
            st.recv_gaps.append(int(recv_ns) - st.last_recv_ns)
        st.last_recv_ns = int(recv_ns)
        if sent_ns is not None:
            if st.last_sent_ns is not None:
                st.sent_gaps.append(int(sent_ns) - st.last_sent_ns)
            st.last_sent_ns = int(sent_ns)
        st.types[msgtype] = st.types.get(msgtype, 0) + 1
        if msgtype != contract.topic(topic).msg_type:
            return
        if topic in SIM_ONLY_TOPICS and self.cfg.time_mode == "realtime":
            return  # counted; a driver must not publish it (sim_only)
        if isinstance(msg, (bytes, bytearray, memoryview)):
            from ibev_energy.monitor.bag import deserialize  # rosbags, only for bytes
            try:
                msg = deserialize(msg, msgtype)
            except Exception as exc:  # noqa: BLE001 - any decoder error is the finding
                st.undecodable.hit(f"{type(exc).__name__}: {exc}")
                return
        values = None
        try:
            _, values = validate.decode(topic, msg, strict=True)
        except Rejected as rej:
            st.value_reasons.setdefault(rej.reason, _Count()).hit(rej.detail)
        except (AttributeError, TypeError) as exc:
            st.undecodable.hit(f"{type(exc).__name__}: {exc}")
            return
        stamp = validate.stamp_of(topic, msg)
        if stamp is not None:
            self._stamp(topic, st, stamp)
        if values is not None:
            self._values(topic, st, stamp, values)

    def _start(self, msgtype: str, msg: Any) -> None:
        self.start_types[msgtype] = self.start_types.get(msgtype, 0) + 1
        if msgtype != contract.topic(START_TOPIC).msg_type:
            return
        if isinstance(msg, (bytes, bytearray, memoryview)):
            from ibev_energy.monitor.bag import deserialize
            try:
                msg = deserialize(msg, msgtype)
            except Exception:  # noqa: BLE001 - counted under its type; no stamp
                return
        stamp = validate.stamp_of(START_TOPIC, msg)
        if stamp is not None:
            self.start_stamps.append(int(stamp))

    def _stamp(self, topic: str, st: _TopicStats, stamp: int) -> None:
        guard = self._guards.get(topic)
        if guard is None:
            guard = self._guards[topic] = validate.InputGuard(self.dt_ns, origin_ns=None)
        try:
            k = guard.step(topic, stamp)
        except Rejected as rej:
            st.stamp_reasons.setdefault(rej.reason, _Count()).hit(rej.detail)
            if rej.reason == "off_grid" and st.last_k is not None:
                # a sample, badly stamped: its nearest step is not also a gap
                near = contract.nearest_step(stamp, self.dt_ns, guard.origin_ns)[0]
                if near == st.last_k + 1:
                    st.last_k = near
            return
        st.accepted += 1
        off = stamp - (guard.origin_ns + k * self.dt_ns)
        st.jitter_ns = max(st.jitter_ns, abs(off))
        if st.first_stamp is None:
            st.first_stamp = stamp
        if st.last_k is not None and k > st.last_k + 1:
            if not st.missing_steps:
                st.first_gap = (f"steps {st.last_k + 1}..{k - 1} (from stamp "
                                f"{guard.origin_ns + (st.last_k + 1) * self.dt_ns} ns)")
            st.missing_steps += k - st.last_k - 1
        st.last_k, st.last_stamp = k, stamp

    def _values(self, topic: str, st: _TopicStats, stamp: Optional[int],
                values: Mapping[str, float]) -> None:
        for key, v in values.items():
            kind = kind_of(key)
            if kind is None or math.isnan(v):
                continue
            lo, hi, _ = PLAUSIBLE[kind]
            if not lo <= v <= hi:
                st.implausible.setdefault(key, _Count()).hit(
                    f"{key} = {v!r} at stamp {stamp} ns outside the plausible [{lo:g}, {hi:g}]")
        if topic == contract.JOINT_STATES:
            suffix = "_omega_radps"  # one key per joint (validate.decode)
            names = [k[:-len(suffix)] for k in values if k.endswith(suffix)]
            missing = [j for j in REQUIRED_JOINTS if j not in names]
            if missing:
                st.joints_missing.hit(f"joint(s) {missing} missing (name = {names})")
        if stamp is None:
            return
        if topic == contract.MOTOR:
            self._pair(stamp, motor=(values["v_m_v"] * values["i_m_a"], values["v_b_v"]))
        elif topic == contract.BATTERY:
            self._pair(stamp, battery=(values["v_b_v"] * values["i_b_a"], values["v_b_v"]))

    def _pair(self, stamp: int, motor=None, battery=None) -> None:
        mine, other = (self._motor, self._battery) if motor is not None else (
            self._battery, self._motor)
        if stamp not in other:
            mine[stamp] = motor if motor is not None else battery
            while len(mine) > MAX_PENDING:
                mine.pop(next(iter(mine)))
            return
        partner = other.pop(stamp)
        (p_m, z), (p_b, v_b) = (motor, partner) if motor is not None else (partner, battery)
        self.v_b_pairs += 1
        if abs(z - v_b) > max(V_B_MATCH_ABS_V, V_B_MATCH_REL * abs(v_b)):
            self.v_b_mismatch.hit(f"stamp {stamp} ns: plant/motor z = {z!r} V, "
                                  f"plant/battery voltage = {v_b!r} V")
        if p_m > MOTORING_MIN_W:
            self.motoring += 1
            desc = (f"stamp {stamp} ns: V_m i_m = {p_m:.1f} W, V_b i_b = {p_b:.1f} W "
                    "(i_b in the paper sign, from -BatteryState.current)")
            (self.discharging if p_b > 0.0 else self.charging).hit(desc)
            self.ratios.append(p_b / p_m)

    # ------------------------------------------------------------------ report
    def report(self, listened_s: Optional[float] = None, interrupted: bool = False,
               extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """The checks as rows ``{topic, check, status, detail}`` plus per-topic figures.

        Returns
        -------
        dict
            ``ok`` (bool: no row failed), ``failed`` (count), ``rows``, ``topics``
            (``count``, ``rate_hz_stamps``, ``rate_hz_received``, ``publishers``), the
            configuration, and ``extra``.
        """
        self._listened_s = listened_s
        rows: List[Dict[str, str]] = []
        figures: Dict[str, Dict[str, Any]] = {}

        def row(topic, check, ok, detail):
            status = ok if isinstance(ok, str) else ("ok" if ok else "FAIL")
            rows.append({"topic": topic, "check": check, "status": status, "detail": detail})

        grid_origin = self._grid_origin()
        for topic in DRIVER_TOPICS + OPTIONAL_TOPICS + SIM_ONLY_TOPICS:
            self._topic_rows(topic, row, figures, grid_origin)
        self._start_rows(row)
        if self.cfg.source == "listen":
            for topic in SUBSCRIBED_TOPICS:
                self._subscribed_row(topic, row)
        failed = sum(1 for r in rows if r["status"] == "FAIL")
        out: Dict[str, Any] = {
            "ok": failed == 0, "failed": failed, "source": self.cfg.source,
            "rate_hz": self.cfg.rate_hz, "time_mode": self.cfg.time_mode,
            "listened_s": listened_s, "interrupted": bool(interrupted),
        }
        out.update(extra or {})
        out["rows"] = rows
        out["topics"] = figures
        return out

    def _grid_origin(self) -> Optional[Tuple[str, int]]:
        st = self._stats.get(GRID_TOPIC)
        if st is not None and st.first_stamp is not None:
            return GRID_TOPIC, st.first_stamp
        firsts = [(s.first_stamp, t) for t, s in self._stats.items()
                  if s.first_stamp is not None and t in DRIVER_TOPICS]
        return (min(firsts)[1], min(firsts)[0]) if firsts else None

    def _topic_rows(self, topic, row, figures, grid_origin) -> None:
        st = self._stats.get(topic)
        pubs = self._pubs.get(topic, [])
        want = contract.topic(topic).msg_type
        n = 0 if st is None else st.count
        sim_only = topic in SIM_ONLY_TOPICS
        optional = topic in OPTIONAL_TOPICS or (sim_only and self.cfg.time_mode == "sim")
        if sim_only and self.cfg.time_mode == "realtime":
            if n or pubs:
                who = ", ".join(sorted({e.node for e in pubs})) or "a publisher"
                row(topic, "sim_only", False,
                    f"{n} message(s) from {who}: a vehicle driver does not publish {topic} "
                    "(simulation only" + ("; the monitor would take its energies from it "
                                          "instead of integrating the samples)"
                                          if topic == contract.PLANT_ENERGY else ")"))
            return
        figures[topic] = {"count": n, "publishers": [e.node for e in pubs]}
        if n == 0:
            if optional and not pubs:
                row(topic, "present", "skip", "not published (optional)")
                return
            if pubs:
                detail = (f"{len(pubs)} publisher(s) ({', '.join(e.node for e in pubs)}, type "
                          f"{', '.join(sorted({e.msgtype for e in pubs}))}) but no message "
                          + (f"in {self._listen_text()}" if self.cfg.source == "listen"
                             else "in the bag"))
                bad_type = [e for e in pubs if e.msgtype != want]
                if bad_type:
                    row(topic, "present", False, detail)
                    row(topic, "type", False, f"offered {bad_type[0].msgtype}, accepted {want}")
                else:
                    row(topic, "present", False, detail + " (QoS incompatible, or not "
                        "publishing)")
                self._qos_row(topic, pubs, row)
                return
            where = (f"no publisher and no message in {self._listen_text()}"
                     if self.cfg.source == "listen" else "not in the bag")
            hint = self._other_ns.get(topic)
            if hint:
                where += f"; found as {', '.join(hint)} (another namespace? --namespace)"
            row(topic, "present", False, where)
            return
        row(topic, "present", True, f"{n} message(s)")
        if self.cfg.source == "listen":
            nodes = sorted({e.node for e in pubs})
            if len(pubs) == 1:
                row(topic, "publishers", True, f"one publisher: {pubs[0].node}")
            elif not pubs:
                row(topic, "publishers", "skip", "the graph named no publisher")
            else:
                row(topic, "publishers", False, f"{len(pubs)} publishers ({', '.join(nodes)}): "
                    "one driver expected (the simulated plant still running?)")
        # type
        wrong = {t: c for t, c in st.types.items() if t != want}
        if wrong:
            row(topic, "type", False, "; ".join(f"{c} message(s) of type {t}" for t, c in
                                                wrong.items()) + f"; accepted {want}")
            self._qos_row(topic, pubs, row)
            return
        if st.undecodable.n:
            row(topic, "type", False, f"{st.undecodable.n} message(s) do not decode as {want}: "
                f"{st.undecodable.first}")
            if st.undecodable.n == st.count:  # nothing else to judge
                self._qos_row(topic, pubs, row)
                return
        else:
            row(topic, "type", True, want)
        self._rate_rows(topic, st, row, figures, grid_origin)
        if topic != contract.CLOCK:  # a clock carries nothing but its stamp
            self._value_rows(topic, st, row)
        self._qos_row(topic, pubs, row)

    def _listen_text(self) -> str:
        s = self._listened_s
        return "the listen time" if s is None else f"{s:.1f} s"

    def _rate_rows(self, topic, st, row, figures, grid_origin) -> None:
        fig = figures[topic]
        expected = self.cfg.rate_hz
        # 1 / the median interval: a burst (a subscription matching, a repair, a starved
        # checker) does not count as the rate
        recv_rate, sent_rate = _median_rate(st.recv_gaps), _median_rate(st.sent_gaps)
        stamp_rate = None
        if st.accepted >= 2 and st.last_stamp > st.first_stamp:
            stamp_rate = (st.accepted - 1) * 1e9 / (st.last_stamp - st.first_stamp)
        fig.update(rate_hz_stamps=stamp_rate, rate_hz_published=sent_rate,
                   rate_hz_received=recv_rate, missing_steps=st.missing_steps,
                   max_grid_offset_ns=st.jitter_ns)
        problems = []
        tol = self.cfg.rate_tolerance
        if stamp_rate is None:
            problems.append(f"{st.accepted} message(s) with accepted stamps: no rate to measure")
        elif abs(stamp_rate / expected - 1.0) > tol:
            problems.append(f"{stamp_rate:.4g} samples per second of stamp time, accepted "
                            f"{expected:g} Hz +- {tol:.0%} (--rate-hz)")
        # wall rate: publish times where known, else receive times; not in sim time
        wall, what = (sent_rate, "published") if st.sent_gaps else (recv_rate, "received")
        wall_checked = self.cfg.time_mode == "realtime"
        if wall_checked:
            if wall is None:
                problems.append(f"fewer than two messages {what}: no wall-clock rate")
            elif abs(wall / expected - 1.0) > tol:
                problems.append(f"{what} at {wall:.4g} Hz (median interval), accepted "
                                f"{expected:g} Hz +- {tol:.0%}")
        parts = [f"{st.count} message(s)",
                 "stamps " + (f"{stamp_rate:.4g} Hz" if stamp_rate else "-")]
        if not wall_checked:
            parts.append("wall clock not checked (sim time)")
        else:
            if st.sent_gaps:
                parts.append("published " + (f"{sent_rate:.4g} Hz" if sent_rate else "-"))
            parts.append("received " + (f"{recv_rate:.4g} Hz" if recv_rate else "-")
                         + (" (not judged: the receiving side)" if st.sent_gaps else ""))
        detail = "; ".join(parts) + f"; expected {expected:g} Hz"
        row(topic, "rate", not problems, "; ".join(problems) if problems else detail)
        # stamps
        grid = st.stamp_reasons.get("off_grid")
        quarter, period = _ms(self.dt_ns // 4), _ms(self.dt_ns)
        if grid is not None:
            row(topic, "stamp_grid", False, f"{grid.n} stamp(s) more than {quarter} (a quarter "
                f"period) off the {period} grid; first: {grid.first}")
        elif st.accepted:
            row(topic, "stamp_grid", True, f"every stamp within {quarter} of the {period} grid "
                f"(largest offset {_ms(st.jitter_ns)})")
        else:
            row(topic, "stamp_grid", False, "no readable stamp")
        order = {r: c for r, c in st.stamp_reasons.items() if r != "off_grid"}
        if order or st.missing_steps:
            parts = [f"{c.n} {r.replace('_', ' ')}: {c.first}" for r, c in sorted(order.items())]
            if st.missing_steps:
                parts.append(f"{st.missing_steps} step(s) without a sample, first {st.first_gap}")
            row(topic, "stamp_order", False, "; ".join(parts) + " (accepted: one sample per "
                "step, increasing stamps)")
        elif st.accepted:
            row(topic, "stamp_order", True, f"{st.accepted} increasing stamps, one per step, "
                "no gap")
        if grid_origin is not None and st.first_stamp is not None:
            ref_topic, ref = grid_origin
            if topic == ref_topic:
                row(topic, "common_grid", True, "the reference grid (first stamp "
                    f"{ref} ns)")
            else:
                # same grid, origin moved back to before both first stamps (validate's rule
                # needs stamps after its origin)
                back = -(-(ref - min(ref, st.first_stamp)) // self.dt_ns)
                guard = validate.InputGuard(self.dt_ns, origin_ns=ref - back * self.dt_ns)
                try:
                    guard.step_of(topic, st.first_stamp)
                    row(topic, "common_grid", True, f"on the grid of {ref_topic}")
                except Rejected as rej:
                    row(topic, "common_grid", False, f"first stamp {st.first_stamp} ns is not on "
                        f"the grid of {ref_topic} (first stamp {ref} ns): {rej.detail}; "
                        "accepted: every topic stamped with the same sample times")

    def _value_rows(self, topic, st, row) -> None:
        nonfinite = st.value_reasons.get("nonfinite")
        if nonfinite:
            row(topic, "finite", False, f"{nonfinite.n} message(s): {nonfinite.first} (accepted: "
                "finite; NaN only where the contract allows it: positions, efforts, other "
                "joints' speeds, temperature, charge)")
        else:
            row(topic, "finite", True, "every used field finite (NaN only where allowed)")
        rng = st.value_reasons.get("range")
        parts = []
        if rng:
            parts.append(f"{rng.n} message(s) rejected by every node: {rng.first} "
                         "(validate.LIMITS)")
        for key, c in st.implausible.items():
            reason = PLAUSIBLE[kind_of(key)][2]
            parts.append(f"{c.n} sample(s) implausible: {c.first} ({reason})")
        if parts:
            row(topic, "range", False, "; ".join(parts))
        else:
            row(topic, "range", True, "every value within its plausible range")
        fields = [st.value_reasons[r] for r in ("length", "unknown_joint") if r in
                  st.value_reasons]
        parts = [f"{c.n} message(s): {c.first}" for c in fields]
        if st.joints_missing.n:
            parts.append(f"{st.joints_missing.n} message(s): {st.joints_missing.first}; "
                         f"accepted: name = [motor, wheel] (+ final_drive)")
        if parts:
            row(topic, "fields", False, "; ".join(parts))
        else:
            row(topic, "fields", True, "joint names motor, wheel" if topic == contract.JOINT_STATES
                else "array lengths and labels")
        if topic == contract.BATTERY:
            self._sign_row(row)
        if topic == contract.MOTOR:
            self._v_b_row(row)

    def _sign_row(self, row) -> None:
        topic = contract.BATTERY
        if self.motoring < MIN_MOTORING_SAMPLES:
            row(topic, "battery_sign", "skip", f"{self.motoring} sample(s) with the motor "
                f"taking more than {MOTORING_MIN_W:g} W (plant/motor V_m i_m), "
                f"{MIN_MOTORING_SAMPLES} needed: drive the motor during the check to test the "
                "sign")
            return
        share = self.discharging.n / self.motoring
        ratio = statistics.median(self.ratios)
        accepted = ("accepted: BatteryState.current < 0 while discharging (ROS sign), i.e. "
                    "V_b i_b > 0 in the paper sign while the motor takes power")
        if share >= SIGN_AGREEMENT:
            if ratio < MIN_POWER_RATIO:
                row(topic, "battery_sign", False, f"sign right, but the battery delivers a "
                    f"median {ratio:.3g} x the motor's electrical power while motoring (accepted "
                    f">= {MIN_POWER_RATIO:g}: it cannot deliver less): current or voltage "
                    f"scaled? first: {self.discharging.first}")
            else:
                row(topic, "battery_sign", True, f"discharging in {self.discharging.n} of "
                    f"{self.motoring} motoring samples; median V_b i_b / V_m i_m = {ratio:.3g}")
        elif share <= 1.0 - SIGN_AGREEMENT:
            row(topic, "battery_sign", False, f"flipped: the battery charges in "
                f"{self.charging.n} of {self.motoring} samples while the motor takes power "
                f"(first: {self.charging.first}); {accepted}")
        else:
            row(topic, "battery_sign", False, f"inconsistent: discharging in only "
                f"{self.discharging.n} of {self.motoring} motoring samples (first charging: "
                f"{self.charging.first}); {accepted}")

    def _v_b_row(self, row) -> None:
        topic = contract.MOTOR
        if not self.v_b_pairs:
            row(topic, "v_b_match", "skip", "no plant/battery sample with the same stamp")
        elif self.v_b_mismatch.n:
            row(topic, "v_b_match", False, f"{self.v_b_mismatch.n} of {self.v_b_pairs} samples: "
                f"{self.v_b_mismatch.first}; accepted: z = the battery voltage within "
                f"max({V_B_MATCH_ABS_V:g} V, {V_B_MATCH_REL:.0%}) (x = i_m, y = V_m, z = V_b)")
        else:
            row(topic, "v_b_match", True, f"z = plant/battery voltage in {self.v_b_pairs} "
                "stamp-paired samples")

    def _start_rows(self, row) -> None:
        """``plant/start``: present once (required in realtime), t_0 at or before the first
        sample and on its grid, and its QoS (latched)."""
        t = START_TOPIC
        pubs = self._pubs.get(t, [])
        want = contract.topic(t).msg_type
        n = len(self.start_stamps)
        wrong = {k: c for k, c in self.start_types.items() if k != want}
        if wrong:
            row(t, "type", False, "; ".join(f"{c} message(s) of type {k}" for k, c in
                                            wrong.items()) + f"; accepted {want}")
        if n == 0:
            if self.cfg.time_mode == "sim":
                row(t, "start", "skip", "not published (sim: the origin is 0)")
            else:
                row(t, "start", False, "no plant/start " + (
                    f"in {self._listen_text()}" if self.cfg.source == "listen"
                    else "in the bag") + ": realtime nodes hold every sample until it comes "
                    "(and fail after 60 s); publish it once, latched, stamped with step 0, "
                    "before the first sample (ibev_msgs_py.ros.publish_start)")
            if pubs:
                self._qos_row(t, pubs, row)
            return
        t0 = self.start_stamps[0]
        if len(set(self.start_stamps)) > 1:
            row(t, "start", False, f"{n} starts with different stamps "
                f"({', '.join(str(x) for x in sorted(set(self.start_stamps))[:3])} ns): the "
                "nodes take the first and reject the others")
        else:
            js = self._stats.get(GRID_TOPIC)
            first = None if js is None else js.first_stamp
            if first is None:
                row(t, "start", "skip", f"t_0 = {t0} ns; no {GRID_TOPIC} sample to compare")
            else:
                half = self.dt_ns // 2
                k, rem = divmod(first - t0 + half, self.dt_ns)
                if first < t0:
                    row(t, "start", False, f"t_0 = {t0} ns is after the first {GRID_TOPIC} "
                        f"sample ({first} ns): the nodes reject samples before t_0 as stale")
                elif abs(rem - half) > self.dt_ns // 4:
                    row(t, "start", False, f"t_0 = {t0} ns: the first {GRID_TOPIC} sample "
                        f"({first} ns) is {rem - half} ns off the grid t_0 + k dt")
                else:
                    row(t, "start", True, f"t_0 = {t0} ns; the first {GRID_TOPIC} sample "
                        f"heard is step {k}")
        self._qos_row(t, pubs, row)

    def _qos_row(self, topic, endpoints, row) -> None:
        spec = contract.topic(topic).qos
        want = f"{spec.reliability}, {spec.durability}, depth >= {spec.depth}"
        if not endpoints:
            row(topic, "qos", "skip", "no offered QoS known" + (
                " (the bag records no offered_qos_profiles)" if self.cfg.source == "bag" else ""))
            return
        bad, unknown_depth = [], False
        for e in endpoints:
            wrong = []
            if e.reliability != spec.reliability:
                wrong.append(f"reliability {e.reliability}")
            if e.durability != spec.durability:
                wrong.append(f"durability {e.durability}")
            if e.depth is None:
                unknown_depth = True
            elif e.depth < spec.depth:
                wrong.append(f"depth {e.depth}")
            if wrong:
                bad.append(f"{e.node}: {', '.join(wrong)}")
        if bad:
            row(topic, "qos", False, "; ".join(bad) + f"; accepted {want} (best effort: the "
                "nodes' reliable subscriptions get nothing; transient local: a late joiner "
                "gets old samples)")
        else:
            row(topic, "qos", True, f"{spec.reliability}, {spec.durability}" + (
                ", depth not announced (DDS discovery does not carry it): not checked"
                if unknown_depth else f", depth >= {spec.depth}"))

    def _subscribed_row(self, topic, row) -> None:
        subs = self._subs.get(topic, [])
        spec = contract.topic(topic).qos
        if not subs:
            row(topic, "subscribed", False, f"no subscription of {topic}: the driver does not "
                + ("take the controller's commands" if topic == contract.COMMAND
                   else "hear the end of the cycle"))
            return
        want = contract.topic(topic).msg_type
        bad = []
        for e in subs:
            if e.msgtype != want:
                bad.append(f"{e.node}: type {e.msgtype}")
            elif e.reliability not in ("reliable", "unknown"):
                bad.append(f"{e.node}: reliability {e.reliability}")
            elif spec.durability == "transient_local" and e.durability != "transient_local":
                bad.append(f"{e.node}: durability {e.durability} (a latched message sent before "
                           "it joined never arrives)")
        if bad:
            row(topic, "subscribed", False, "; ".join(bad) + f"; accepted {want}, "
                f"{spec.reliability}, {spec.durability}")
        else:
            row(topic, "subscribed", True, ", ".join(sorted({e.node for e in subs})))


# --------------------------------------------------------------------------- output
def format_table(report: Mapping[str, Any]) -> str:
    """The report as a human table: topic, check, ok/FAIL/skip, detail."""
    rows = report["rows"]
    w_topic = max([len("topic")] + [len(r["topic"]) for r in rows])
    w_check = max([len("check")] + [len(r["check"]) for r in rows])
    head = (f"ibev-check-driver: {report['source']}"
            + (f" {report['listened_s']:.1f} s" if report.get("listened_s") is not None else "")
            + (f" {report['bag']}" if report.get("bag") else "")
            + (f", namespace {report['namespace']}" if report.get("namespace") else "")
            + f", {report['rate_hz']:g} Hz, {report['time_mode']}"
            + (" (interrupted)" if report.get("interrupted") else ""))
    lines = [head, f"{'topic':<{w_topic}}  {'check':<{w_check}}  {'':4}  detail"]
    for r in rows:
        lines.append(f"{r['topic']:<{w_topic}}  {r['check']:<{w_check}}  {r['status']:<4}  "
                     f"{r['detail']}")
    n = len(rows)
    lines.append(("all %d checks ok" % n) if report["ok"] else
                 f"{report['failed']} of {n} checks FAILED")
    return "\n".join(lines)


def exit_status(report: Mapping[str, Any]) -> int:
    """0 every check ok or skipped, 1 a check failed, 130 interrupted."""
    if report.get("interrupted"):
        return 130
    return 0 if report["ok"] else 1


# --------------------------------------------------------------------------- bags
def bag_endpoints(path) -> Dict[str, List[Endpoint]]:
    """Per contract topic, the bag's connections as :class:`Endpoint` (offered QoS, if any).

    Read from ``metadata.yaml`` (``topics_with_message_count``: a list of profiles, or in
    older bags a YAML string of one); an unclosed bag has no metadata, so it gives ``{}``.
    """
    import yaml

    from ibev_energy.monitor import bag as bagio

    path = Path(path)
    if not bagio.is_closed(path):
        return {}
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    info = yaml.load((path / "metadata.yaml").read_text(), Loader=loader)
    info = info["rosbag2_bagfile_information"]
    ns = bagio.read_run_meta(path).get("namespace")
    out: Dict[str, List[Endpoint]] = {}
    for entry in info.get("topics_with_message_count") or []:
        meta = entry.get("topic_metadata") or {}
        name = bagio.contract_name(str(meta.get("name", "")), ns)
        if name is None or name == bagio.RUN_META_TOPIC:
            continue
        profiles = meta.get("offered_qos_profiles") or []
        if isinstance(profiles, str):
            profiles = yaml.load(profiles, Loader=loader) or []
        eps = out.setdefault(name, [])
        for q in profiles:
            eps.append(_endpoint_from_profile(str(meta.get("name")), str(meta.get("type")), q))
    return out


def _endpoint_from_profile(topic: str, msgtype: str, q: Mapping[str, Any]) -> Endpoint:
    """:class:`Endpoint` of one ``offered_qos_profiles`` entry (names or rmw enum numbers)."""
    def word(key, numbers):
        v = q.get(key, "unknown")
        return numbers.get(v, "unknown") if isinstance(v, int) else str(v).lower()

    rel = word("reliability", {1: "reliable", 2: "best_effort"})
    dur = word("durability", {1: "transient_local", 2: "volatile"})
    hist = word("history", {1: "keep_last", 2: "keep_all"})
    depth = q.get("depth")
    # rosbag2 records a discovered publisher's history as unknown, depth 0: not announced
    if hist == "keep_all":
        depth = 2 ** 31 - 1
    elif hist != "keep_last" or not depth:
        depth = None
    return Endpoint(node=f"bag connection {topic}", msgtype=msgtype, reliability=rel,
                    durability=dur, depth=None if depth is None else int(depth))


def check_bag(path, rate_hz: Optional[float] = None, time_mode: Optional[str] = None,
              namespace: Optional[str] = None) -> Dict[str, Any]:
    """Run the checks on a recorded bag (closed, or left unclosed by a killed recorder).

    The rate and time mode come from the arguments, else the bag's run metadata, else the
    rate is inferred from the stamps (:func:`ibev_energy.monitor.analyse.infer_rate_hz`) and the
    time mode is ``realtime`` (a foreign bag: a vehicle).
    """
    from ibev_energy.monitor import bag as bagio

    path = Path(path)
    meta = bagio.read_run_meta(path)
    extra: Dict[str, Any] = {"bag": str(path)}
    if rate_hz is None:
        rate_hz = meta.get("rate_hz")
    if rate_hz is None:
        from ibev_energy.monitor.analyse import infer_rate_hz

        inferred = infer_rate_hz(path)
        if inferred is None:
            raise ValueError(f"{path}: no run metadata and no loop topic to infer the rate "
                             "from; pass --rate-hz")
        rate_hz = float(f"{inferred:.4g}")
        extra["rate_inferred"] = True
    mode = time_mode or ("sim" if meta.get("time_mode") == "sim" else "realtime")
    ns = namespace if namespace is not None else meta.get("namespace")
    if ns is not None:
        extra["namespace"] = ns
    chk = DriverCheck(CheckConfig(rate_hz=float(rate_hz), time_mode=mode, source="bag"))
    for name, eps in bag_endpoints(path).items():
        chk.publishers(name, eps)
    status: Dict[str, Any] = {}
    for name, msgtype, t_ns, raw in bagio.iter_contract_messages(path, ns, with_status=status):
        if chk.watched(name):
            chk.feed(name, msgtype, t_ns, raw)
    extra["bag_truncated"] = bool(status.get("truncated"))
    return chk.report(extra=extra)
