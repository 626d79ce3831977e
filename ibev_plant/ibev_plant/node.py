"""``plant`` node: the simulated vehicle, lock-step time master (sim) or wall-timed (realtime).

Thin: parameters -> :class:`PlantNodeParams`, the pure core ``ibev_plant.integrate.Plant``,
commands in, contract samples out. The stepping of both modes lives here; flow control
(:mod:`ibev_plant.flow_control`), the command watchdog (:mod:`ibev_plant.watchdog`) and the
latency record (:mod:`ibev_plant.latency`) are pure bookkeeping the node feeds.

* sim (lock-step, deterministic): once every expected reader is matched and
  ``reference/end`` named the last step, step k publishes ``clock`` = t_k and the samples
  stamped t_k, waits for ``control/command`` (and ``reference/grade``) stamped t_k,
  integrates to t_{k+1} and publishes ``plant/energy`` stamped t_{k+1}.
* realtime: ``plant/start`` (latched) carries t_0; a wall timer at ``rate_hz`` integrates
  with the latest valid command and publishes the next step's samples on the grid
  ``t_0 + k * dt_ns``. At the end one ``IBEV_LATENCY {json}`` stdout line.
* Inputs are validated (:mod:`ibev_msgs_py.validate`); an invalid command for the current
  step answers it with the held one, so a faulty controller never stalls the lock-step.
* When the watchdog trips the plant applies :data:`ibev_plant.integrate.COAST_U_C`; a sim
  run then ends with :data:`WATCHDOG_EXIT_STATUS`, a realtime run coasts until valid
  commands return.

docs/ros_runtime.md (time modes, lock-step protocol, watchdog) has the whole protocol.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import BatteryState, JointState
from std_msgs.msg import Header

from ibev_msgs_py import catalogue, contract, convert
from ibev_msgs_py.validate import Rejected
from ibev_msgs_py.ros import (IbevNode, TIME_MODES, matched_pubs, matched_subs,
                              param, run_nodes, validate_fields)
from ibev_plant.flow_control import FlowControl
from ibev_plant.integrate import COAST_U_C
from ibev_plant.latency import LatencyRecorder, format_line
from ibev_plant.watchdog import CommandWatchdog

CHEMISTRIES = ("auto",) + catalogue.BATTERY_KINDS
#: Exit status of the ``plant`` console script when the watchdog ended a sim run.
WATCHDOG_EXIT_STATUS = 3
#: Start-up left out of the latency line's ``*_settled`` figures (s): the other
#: nodes' first callbacks (imports, compiled kernels loaded) answer late once.
LATENCY_SETTLE_S = 1.0
#: Realtime: ``plant/start`` goes out this long (rounded up to whole periods) before the
#: sample of step 0, so that the other nodes take the start before step 0 comes. Taking it
#: costs each node 0.4-0.7 ms (measured, composed at 100 Hz); with step 0 right behind the
#: start, step 0 was answered 14-17 ms late.
START_LEAD_S = 0.02
#: Topics the plant publishes, in the order of one step: first what the loop waits for
#: (the estimator's measurement, the applied-input laws' motor current), then what only the
#: energy monitor takes.
SAMPLE_TOPICS = (contract.JOINT_STATES, contract.MOTOR, contract.BATTERY,
                 contract.VEHICLE_SPEED, contract.PLANT_STATE)


def parse_expect(text: str) -> Dict[str, int]:
    """``"clock=2, plant/joint_states=2"`` -> ``{"clock": 2, "plant/joint_states": 2}``."""
    out: Dict[str, int] = {}
    allowed = (contract.CLOCK,) + SAMPLE_TOPICS + (contract.PLANT_ENERGY,)
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, count = item.partition("=")
        name = name.strip()
        if not sep or name not in allowed:
            raise ValueError(f"expect: {item!r} is not accepted; use topic=count with topic "
                             f"one of: {', '.join(allowed)}")
        try:
            out[name] = int(count)
        except ValueError:
            raise ValueError(f"expect: count {count!r} of {name} is not an integer") from None
        if out[name] < 0:
            raise ValueError(f"expect: count {out[name]} of {name} must be >= 0")
    return out


def parse_labels(text: str) -> Tuple[str, ...]:
    """Comma-separated labels -> tuple (empty string -> empty tuple)."""
    return tuple(s.strip() for s in text.split(",") if s.strip())


@dataclass(frozen=True)
class PlantNodeParams:
    """Parameters of the plant node."""

    model: str = param("IMK-1", "plant model", choices=catalogue.MODEL_NAMES, read_only=True)
    chemistry: str = param("auto", "battery parameter set; auto: lead-acid for IMK/IMT-2 and -4, "
                           "else lithium-ion (the paper's Table 1)", choices=CHEMISTRIES,
                           read_only=True)
    params_path: str = param("", "YAML parameter file; overrides chemistry when set",
                             read_only=True)
    rate_hz: float = param(100.0, "control rate (Hz)", lo=1.0, hi=10000.0, read_only=True)
    time_mode: str = param("sim", "sim: lock-step time master; realtime: wall timer",
                           choices=TIME_MODES, read_only=True)
    noise: bool = param(False, "measurement noise on y (variance r_vv)", read_only=True)
    r_vv: float = param(0.2, "measurement noise variance (the paper's R_vv = 0.2)",
                        lo=1e-12, hi=1e6, read_only=True)
    seed: int = param(0, "seed of the noise generator", lo=0, hi=2**31 - 1, read_only=True)
    u_min: float = param(-1.0, "lowest accepted duty command", lo=-1.0, hi=1.0)
    u_max: float = param(1.0, "highest accepted duty command", lo=-1.0, hi=1.0)
    use_grade: bool = param(False, "sim: wait for reference/grade of each step and apply it",
                            read_only=True)
    state_labels: str = param("", "labels of plant/state (comma-separated, e.g. the design "
                              "model's); empty: the plant model's own", read_only=True)
    expect: str = param("", "subscribers to wait for before step 0, e.g. "
                        "'clock=2,plant/joint_states=2' (matched counts)", read_only=True)
    max_steps: int = param(0, "stop after this many steps (0: at reference/end)",
                           lo=0, hi=2**31 - 1, read_only=True)
    ready_timeout_s: float = param(60.0, "fail if not ready in this time (s)", lo=0.1,
                                   hi=3600.0, read_only=True)
    watchdog_timeout_s: float = param(2.0, "apply the safe command (coast, zero torque) when "
                                      "no valid command came for this long (s, wall clock; "
                                      "armed by the first valid command; 0: off); sim: then "
                                      "end the run as a fault (exit 3)", lo=0.0, hi=3600.0,
                                      read_only=True)
    ack_window_steps: int = param(0, "sim: flow control for the energy monitor: publish step k "
                                  "only when the monitor acknowledged (energy/ack) step k - "
                                  "this; must stay below the loop QoS depth "
                                  f"({contract.LOOP_QOS.depth}); 0: off (direct use); "
                                  "composed plan sets it when the monitor runs", lo=0,
                                  hi=contract.LOOP_QOS.depth - 1, read_only=True)
    ack_timeout_s: float = param(10.0, "flow control: drop it for the rest of the run (one "
                                 "warning) when a step has been held this long without ack "
                                 "progress (s, wall clock); also dropped at once when "
                                 "energy/ack has no publisher any more", lo=0.1, hi=3600.0,
                                 read_only=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min, u_max: [{self.u_min}, {self.u_max}], accepted u_min < u_max")
        parse_expect(self.expect)
        if self.ack_window_steps and self.time_mode != "sim":
            raise ValueError(f"ack_window_steps: {self.ack_window_steps} is not accepted in "
                             f"{self.time_mode} mode (the plant cannot wait for the monitor "
                             "there); accepted: 0")

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)


def make_plant(p: PlantNodeParams, vehicle: Any = None):
    """The pure core: ``Plant`` of ``p.model`` with its parameter set (reset to t = 0).

    ``vehicle``: the parameter set already read from ``p.params_path`` (the node reads it
    inside ``config_file`` so a bad file is a parameter error); read here when None.
    """
    from ibev_plant.integrate import NoiseSpec, Plant
    from ibev_plant.models import default_params_for, make_model
    from ibev_plant.params import default_params, load_params
    if vehicle is not None:
        params = vehicle
    elif p.params_path:
        params = load_params(p.params_path)
    elif p.chemistry == "auto":
        params = default_params_for(p.model)
    else:
        params = default_params(p.chemistry)
    model = make_model(p.model, params)
    plant = Plant(model, params, p.dt_ns * 1e-9, noise=NoiseSpec(r_vv=p.r_vv, enabled=p.noise),
                  seed=int(p.seed))
    plant.reset()
    return plant


def state_names_of(core: Any) -> Tuple[str, ...]:
    """State labels of a plant core (``core.state_names`` or ``core.model.state_names``)."""
    names = getattr(core, "state_names", None)
    if names is None:
        names = core.model.state_names
    return tuple(names)


def output_kind_of(core: Any) -> str:
    kind = getattr(core, "output_kind", None)
    if kind is None:
        kind = getattr(getattr(core, "model", None), "output_kind", "speed")
    return kind


def sample_msgs(stamp_ns: int, m: Any, output_kind: str, capacity_ah: float,
                state_labels: Sequence[str], state: Callable[[], np.ndarray],
                outs: Optional[Dict[str, Any]] = None) -> Iterator[Tuple[str, Any]]:
    """The step's contract messages from one ``Measurement`` (topic, message) in publish order.

    A generator, in :data:`SAMPLE_TOPICS` order: ``plant/joint_states`` and ``plant/motor``
    (what the loop waits on) go out before the other messages are even built. ``state()``
    gives the true state in ``state_labels`` order (called for the last message only).
    ``outs`` (topic -> message of an earlier call) are refilled instead of built anew.

    The measured output y (noisy when noise is on) is the motor joint's velocity for speed
    models and its effort for torque models; the other joint fields are the true values.
    """
    nan = math.nan
    omega_m = m.y if output_kind == "speed" else m.omega_m_radps
    torque_m = m.y if output_kind == "torque" else getattr(m, "torque_m_nm", nan)
    names = [convert.MOTOR_JOINT, convert.WHEEL_JOINT]
    pos = [getattr(m, "theta_m_rad", nan), getattr(m, "theta_w_rad", nan)]
    vel = [omega_m, getattr(m, "omega_w_radps", nan)]
    eff = [torque_m, nan]
    omega_d = getattr(m, "omega_d_radps", nan)
    if math.isfinite(omega_d):  # flexible shaft: the final drive is a joint of its own
        names.append(convert.FINAL_DRIVE_JOINT)
        pos.append(getattr(m, "theta_d_rad", nan))
        vel.append(omega_d)
        eff.append(nan)
    o = {} if outs is None else outs
    yield contract.JOINT_STATES, convert.joint_states_to_msg(
        stamp_ns, names, pos, vel, eff, out=o.get(contract.JOINT_STATES))
    yield contract.MOTOR, convert.motor_to_msg(stamp_ns, m.i_m_a, m.v_m_v, m.v_b_v,
                                               out=o.get(contract.MOTOR))
    yield contract.BATTERY, convert.battery_to_msg(
        stamp_ns, m.v_b_v, m.i_b_a, m.soc_frac, capacity_ah, getattr(m, "temp_c", nan),
        out=o.get(contract.BATTERY))
    yield contract.VEHICLE_SPEED, convert.speed_to_msg(stamp_ns, m.speed_mps,
                                                       out=o.get(contract.VEHICLE_SPEED))
    yield contract.PLANT_STATE, convert.labelled_to_msg(stamp_ns, state_labels, state(),
                                                        out=o.get(contract.PLANT_STATE))


def warm_up(core: Any, output_kind: str, state_labels: Sequence[str]) -> None:
    """Two steps of a copy of ``core`` and their messages: its kernels are loaded."""
    plant = copy.deepcopy(core)
    for u in (0.0, 0.5):
        plant.step(u, grade_frac=0.0)
        for _ in sample_msgs(0, plant.measure(), output_kind, 1.0, state_labels,
                             lambda: np.asarray(plant.state_as(list(state_labels)))):
            pass
        convert.energy_to_msg(0, plant.energy)


class PlantNode(IbevNode):
    """The simulated vehicle (see module docstring).

    Parameters
    ----------
    core : object, optional
        Injected plant core with ``step(u_c, grade_frac=...)``, ``measure()``, ``energy``,
        ``state_as(names)`` and state labels (tests); default :func:`make_plant`.
    params : PlantNodeParams, optional
    """

    def __init__(self, core: Any = None, params: Optional[PlantNodeParams] = None,
                 **node_kwargs):
        super().__init__("plant", PlantNodeParams, params=params, **node_kwargs)
        p: PlantNodeParams = self.params
        vehicle = None
        if core is None and p.params_path:
            from ibev_plant.params import load_params
            # every error of reading or validating the file names parameter and file
            with self.config_file("params_path", "YAML parameter file; overrides chemistry "
                                  "when set"):
                vehicle = load_params(p.params_path)
        self.core = core if core is not None else make_plant(p, vehicle)
        self.dt_ns = p.dt_ns
        self.output_kind = output_kind_of(self.core)
        self.state_labels = parse_labels(p.state_labels) or state_names_of(self.core)
        battery = getattr(getattr(self.core, "params", None), "battery", None)
        self.capacity_ah = float(getattr(battery, "capacity_ah", math.nan))
        if core is None:
            self.warm_up("plant", lambda: warm_up(self.core, self.output_kind,
                                                  self.state_labels))
        self.k = -1  # step whose samples are out
        self.t0_ns = 0
        self.end_stamp_ns: Optional[int] = None
        self.u_valid = 0.0  # command held until the first valid one arrives
        self.pending_u: Optional[float] = None
        self.grades: Dict[int, float] = {}
        self.stale = 0  # commands not answering the current step (also in `rejected`)
        # input checks: origin 0 in sim; realtime: t0_ns, known once the plant started
        self.make_input_guard(self.dt_ns, 0 if p.time_mode == "sim" else None,
                              exact=p.time_mode == "sim")
        self.safe_u = COAST_U_C
        self.watchdog = CommandWatchdog(p.watchdog_timeout_s)
        self._grade_held = 0.0
        self.flow = FlowControl(p.ack_window_steps if p.time_mode == "sim" else 0,
                                p.ack_timeout_s)
        # realtime: built here, off the start's critical path; its origin is set at the start
        self.latency: Optional[LatencyRecorder] = (
            LatencyRecorder(self.dt_ns, settle_steps=int(round(LATENCY_SETTLE_S * 1e9
                                                               / self.dt_ns)))
            if p.time_mode == "realtime" else None)
        self.pub_clock = self.pub(Clock, contract.CLOCK) if p.time_mode == "sim" else None
        self.pub_start = self.pub(Header, contract.PLANT_START)  # latched: late joiners too
        self.pubs = {name: self.pub(t, name) for name, t in (
            (contract.JOINT_STATES, JointState), (contract.BATTERY, BatteryState),
            (contract.MOTOR, Vector3Stamped), (contract.VEHICLE_SPEED, TwistStamped),
            (contract.PLANT_STATE, JointState), (contract.PLANT_ENERGY, JointState))}
        # one message per topic, refilled every step (publish serialises before returning)
        self._outs: Dict[str, Any] = {name: t() for name, t in (
            (contract.JOINT_STATES, JointState), (contract.BATTERY, BatteryState),
            (contract.MOTOR, Vector3Stamped), (contract.VEHICLE_SPEED, TwistStamped),
            (contract.PLANT_STATE, JointState), (contract.PLANT_ENERGY, JointState),
            (contract.CLOCK, Clock))}
        self._energy_due: Optional[Any] = None  # plant/energy deferred behind the next step
        # realtime: step k's monitor-only samples, sent once its command is taken
        self._rest: Optional[Iterator[Tuple[str, Any]]] = None
        self._lead_ticks = 0  # realtime: timer ticks left before step 0
        self.sub_cmd = self.sub_input(Vector3Stamped, contract.COMMAND, self._on_command,
                                      rejected=self._on_bad_command)
        self.sub_end = self.sub(Header, contract.PROFILE_END, self._on_end)
        self.sub_grade = (self.sub_input(Vector3Stamped, contract.GRADE_REFERENCE,
                                         self._on_grade)
                          if p.use_grade else None)
        self.sub_ack = (self.sub(Header, contract.ENERGY_ACK, self._on_ack)
                        if self.flow.on else None)
        checks = [(f"a publisher of {contract.COMMAND}", matched_pubs(self.sub_cmd, 1))]
        for name, count in parse_expect(p.expect).items():
            pub = self.pub_clock if name == contract.CLOCK else self.pubs[name]
            if pub is not None:
                checks.append((f"{count} subscriber(s) of {name}", matched_subs(pub, count)))
        if self.sub_grade is not None:
            checks.append((f"a publisher of {contract.GRADE_REFERENCE}",
                           matched_pubs(self.sub_grade, 1)))
        if self.sub_ack is not None:
            checks.append((f"a publisher of {contract.ENERGY_ACK} (ack_window_steps "
                           f"{self.flow.window_steps})", matched_pubs(self.sub_ack, 1)))
        if p.time_mode == "sim" and p.max_steps == 0:
            checks.append((f"{contract.PROFILE_END} (the last step)",
                           lambda: self.end_stamp_ns is not None))
        self.when_ready(checks, self._start, p.ready_timeout_s)

    # -- callbacks -----------------------------------------------------------------
    def _on_end(self, msg: Header) -> None:
        end = self.inputs.take_end(msg)
        if end is not None:
            self.end_stamp_ns = end

    def _guard_origin(self) -> None:
        if self.inputs.origin_ns is None and self.k >= 0:
            self.inputs.origin_ns = self.t0_ns  # realtime: the grid of the plant's samples

    def _on_grade(self, stamp: int, vals: Dict[str, float]) -> None:
        self._guard_origin()
        try:
            # grade k+1 cannot exist before the samples of step k+1 are out
            self.inputs.step(contract.GRADE_REFERENCE, stamp, consumed_k=self.k - 1,
                             horizon_k=self.k)
        except Rejected as rej:
            self.inputs.reject(contract.GRADE_REFERENCE, rej)
            return
        self.grades[stamp] = vals["grade_frac"]
        self._try_advance()

    def _on_ack(self, msg: Header) -> None:
        """``energy/ack``: the monitor has taken ``plant/energy`` up to this stamp (t_{j+1})."""
        stamp = convert.time_to_ns(msg.stamp)
        try:
            k = self.inputs.step_of(contract.ENERGY_ACK, stamp)
            if k > self.k + 1:  # plant/energy of step k (t_{k+1}) is the newest out
                raise Rejected("out_of_order", f"{contract.ENERGY_ACK}: step {k} is ahead of "
                               f"the newest plant/energy (stamped step {self.k + 1})")
        except Rejected as rej:
            self.inputs.reject(contract.ENERGY_ACK, rej)
            return
        if self.flow.ack(k - 1, time.monotonic()):
            self._release_hold()

    @property
    def rejected(self) -> int:
        """Commands rejected, any reason (the input guard's count)."""
        return int(sum(self.inputs.rejected.get(contract.COMMAND, {}).values()))

    def _on_command(self, stamp: int, vals: Dict[str, float]) -> None:
        p = self.params
        self._guard_origin()
        self._command(stamp, self.inputs.take_duty(vals, p.u_min, p.u_max))

    def _on_bad_command(self, rej: Rejected) -> None:
        self.inputs.reject(contract.COMMAND, rej)
        self._guard_origin()
        self._command(rej.stamp_ns, None)

    def _command(self, stamp: int, u: Optional[float]) -> None:
        """A command stamped ``stamp`` whose duty ``u`` is None when it was rejected
        (counted once already)."""
        p = self.params
        # only the answer to the current step k counts (the next cannot exist yet); an
        # invalid one answers it with the held command (the lock-step never stalls)
        # sim: steps before k are integrated; realtime: the latest command wins, whatever
        # its stamp, so only one older than the newest taken is stale
        newest = self.inputs.newest(contract.COMMAND)
        consumed = self.k - 1 if p.time_mode == "sim" else (-1 if newest is None else newest)
        try:
            k = self.inputs.step(contract.COMMAND, stamp, consumed_k=consumed, horizon_k=self.k)
        except Rejected as rej:
            self.stale += 1
            if u is not None:
                self.inputs.reject(contract.COMMAND, rej)
            return
        if u is not None:
            self._watchdog_feed()  # a valid command for its step: only such a one feeds it
        if p.time_mode == "realtime":
            if u is not None:
                self.u_valid = u
                if self.latency is not None:
                    self.latency.command_taken(k, time.monotonic_ns())
            if k == self.k:
                self._publish_rest()
            return
        self.pending_u = self.u_valid if u is None else u
        self._try_advance()

    # -- stepping ------------------------------------------------------------------
    def _stamp(self, k: int) -> int:
        return self.t0_ns + contract.stamp_ns(k, self.dt_ns)

    def _is_last(self, k: int) -> bool:
        p = self.params
        if p.max_steps and k + 1 >= p.max_steps:
            return True
        return self.end_stamp_ns is not None and self._stamp(k) >= self.end_stamp_ns

    def _start(self) -> None:
        p = self.params
        self.get_logger().info(f"{p.model}: starting, {p.time_mode} mode, {p.rate_hz} Hz")
        from rclpy.clock import Clock, ClockType
        if p.watchdog_timeout_s > 0:
            period_s = min(0.1, max(0.005, p.watchdog_timeout_s / 10.0))
            self.create_timer(period_s, self.guard(self._on_watchdog),
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.flow.on:
            period_s = min(0.05, max(0.005, p.ack_timeout_s / 10.0))
            self.create_timer(period_s, self.guard(self._on_ack_timer),
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        if p.time_mode == "sim":
            self.pub_start.publish(convert.start_to_msg(0))
            self._publish_step(0)
        else:
            # step 0 is the timer's lead-th tick: its ticks keep to t_0 + k * dt, and the
            # latency figures' grid starts at t_0, on the steady clock
            lead = max(1, math.ceil(START_LEAD_S * 1e9 / self.dt_ns))
            self._lead_ticks = lead
            self.t0_ns = self.get_clock().now().nanoseconds + lead * self.dt_ns
            self.latency.start(time.monotonic_ns() + lead * self.dt_ns)
            self.create_timer(self.dt_ns * 1e-9, self.guard(self._on_tick))
            # the start protocol: t_0 goes out (latched) before the first sample
            self.pub_start.publish(convert.start_to_msg(self.t0_ns))

    def _publish_step(self, k: int) -> None:
        """Publish step k: what the loop waits for first (``plant/joint_states`` for the
        estimator, ``clock`` for the profile in sim mode, ``plant/motor``), then the deferred
        ``plant/energy`` of step k-1 and the samples only the energy monitor takes; in
        realtime those last go out once the command of step k is taken (or at the next
        tick), so that the loop's answer does not wait behind them."""
        self.k = k
        stamp = self._stamp(k)
        msgs = sample_msgs(stamp, self.core.measure(), self.output_kind, self.capacity_ah,
                           self.state_labels, self._true_state, outs=self._outs)
        name, msg = next(msgs)  # plant/joint_states
        if self.latency is not None:
            self.latency.sample_published(k, time.monotonic_ns())
        self.pubs[name].publish(msg)
        if self.pub_clock is not None:
            self.pub_clock.publish(convert.clock_to_msg(stamp, out=self._outs[contract.CLOCK]))
        name, msg = next(msgs)  # plant/motor
        self.pubs[name].publish(msg)
        self._rest = msgs
        if self.params.time_mode == "sim" or k == 0:  # the estimator's x0: plant/state of step 0
            self._publish_rest()

    def _publish_rest(self) -> None:
        """The deferred ``plant/energy`` and the rest of step k's samples, if still due.
        Called before anything changes the plant's state (the state message reads it)."""
        self._publish_energy()
        rest, self._rest = self._rest, None
        if rest is not None:
            for name, msg in rest:
                self.pubs[name].publish(msg)

    def _true_state(self) -> np.ndarray:
        return np.asarray(self.core.state_as(list(self.state_labels)), dtype=np.float64)

    def _integrate(self, u: float, grade: float, hold: bool = True,
                   defer_energy: bool = False) -> None:
        """Integrate step k with ``u``; ``plant/energy`` (stamped t_{k+1}) goes out now, or
        with ``defer_energy`` right after the critical messages of step k+1."""
        self.core.step(u, grade_frac=grade)
        self._grade_held = grade
        if hold:  # the safe command is not a command to hold after recovery
            self.u_valid = u
        self._energy_due = convert.energy_to_msg(self._stamp(self.k + 1), self.core.energy,
                                                 out=self._outs[contract.PLANT_ENERGY])
        if not defer_energy:
            self._publish_energy()

    def _publish_energy(self) -> None:
        if self._energy_due is not None:
            msg, self._energy_due = self._energy_due, None
            self.pubs[contract.PLANT_ENERGY].publish(msg)

    def _try_advance(self) -> None:
        if self.pending_u is None or self.k < 0:
            return
        stamp = self._stamp(self.k)
        if self.sub_grade is not None:
            if stamp not in self.grades:
                return
            grade = self.grades.pop(stamp)
        else:
            grade = 0.0
        u, self.pending_u = self.pending_u, None
        go_on = not self._is_last(self.k) and not self.flow.blocks(self.k + 1)
        self._integrate(u, grade, defer_energy=go_on)
        if self._is_last(self.k):
            self._end()
        elif self.flow.blocks(self.k + 1):
            self.flow.hold(self.k + 1, time.monotonic())
        else:
            self._publish_step(self.k + 1)

    def _on_tick(self) -> None:
        if self.k < 0:  # realtime start: step 0 at the lead-th tick (t_0)
            self._lead_ticks -= 1
            if self._lead_ticks <= 0:
                self._publish_step(0)
            return
        self._publish_rest()  # step k was not answered in time: its samples go out now
        grade = self.grades.pop(self._stamp(self.k), 0.0) if self.sub_grade is not None else 0.0
        # plant/energy goes out with the rest of the next step's samples, after its command
        if self.watchdog.tripped:
            self._integrate(self.safe_u, grade, hold=False, defer_energy=True)
        else:
            self._integrate(self.u_valid, grade, defer_energy=True)
        if self._is_last(self.k):
            self._end()
            return
        self._publish_step(self.k + 1)

    def _end(self) -> None:
        self._publish_rest()
        if self.latency is not None:
            self.latency.finish(time.monotonic_ns())
            print(format_line(dict(node=self.get_fully_qualified_name(),
                                   rate_hz=self.params.rate_hz, **self.latency.summary())),
                  flush=True)
        self.get_logger().info(f"end after step {self.k}: {self.rejected} command(s) rejected, "
                               f"{self.stale} stale")
        if self.flow.on:
            self.get_logger().info(self.flow.summary())
        self.finish()

    # -- flow control (sim; ibev_plant.flow_control) -------------------------------
    def _release_hold(self) -> None:
        now = time.monotonic()
        k = self.flow.release(now)
        self.watchdog.restart(now)  # the wait was for the monitor, not for a command
        self._publish_step(k)

    def _drop_flow_control(self, reason: str) -> None:
        self.flow.dropped = reason
        self.get_logger().warning(
            f"flow control dropped at step {self.k + 1}: {reason}; going on without waiting "
            "for the energy monitor (a slow monitor may now lose steps; its report counts "
            "them)")
        if self.flow.held_k is not None:
            self._release_hold()

    def _on_ack_timer(self) -> None:
        """Steady timer: drop flow control when the monitor is gone or stopped acking."""
        if self.flow.dropped is not None or self.k < 0:
            return
        if self.sub_ack.get_publisher_count() == 0:
            self._drop_flow_control(f"{contract.ENERGY_ACK} has no publisher any more (the "
                                    "energy monitor is gone)")
            return
        quiet_s = self.flow.stalled_s(time.monotonic())
        if quiet_s is not None:
            self._drop_flow_control(
                f"step {self.flow.held_k} held {quiet_s:.3g} s without {contract.ENERGY_ACK} "
                f"progress (ack_timeout_s {self.params.ack_timeout_s:g}; newest ack: step "
                f"{self.flow.acked_k})")

    # -- watchdog (ibev_plant.watchdog) ----------------------------------------------
    def _watchdog_feed(self) -> None:
        """A valid command arrived: (re)arm; in realtime, leave the safe command."""
        quiet_s = self.watchdog.feed(time.monotonic())
        if quiet_s is not None:
            self.get_logger().info(f"valid commands again at step {self.k} after "
                                   f"{quiet_s:.3g} s: back under control")

    def _on_watchdog(self) -> None:
        """Steady timer: trip when no valid command came for ``watchdog_timeout_s``."""
        p = self.params
        if self.k < 0:
            return
        if p.time_mode == "sim" and self.pending_u is not None:
            return  # the command of step k is here (waiting for its grade): not a command fault
        if self.flow.held_k is not None:
            return  # step k+1 is held for the energy monitor: no command is due
        quiet_s = self.watchdog.overdue_s(time.monotonic())
        if quiet_s is None:
            return
        self.watchdog.trip()
        self.get_logger().warning(
            f"no valid command for {quiet_s:.3g} s after step {self.k} (watchdog_timeout_s "
            f"{p.watchdog_timeout_s:g}): applying the safe command (coast)")
        if p.time_mode != "sim":
            return  # realtime: _on_tick coasts until valid commands return
        stamp = self._stamp(self.k)
        grade = self.grades.pop(stamp, self._grade_held) if self.sub_grade is not None else 0.0
        self._integrate(self.safe_u, grade, hold=False)
        self.watchdog.fault = (f"watchdog: no valid command for {quiet_s:.3g} s after step "
                               f"{self.k}; step {self.k} integrated with the safe command "
                               f"(coast), run incomplete")
        self.get_logger().error(f"stopped after step {self.k} by the watchdog (safe command "
                                f"applied): run incomplete, exit status "
                                f"{WATCHDOG_EXIT_STATUS}; {self.rejected} command(s) rejected, "
                                f"{self.stale} stale")
        # The samples of step k went out seconds ago; only plant/energy and clock still matter
        # for the live readers. A dead reader (the node that failed) would hold the exit flush
        # (run_nodes waits for every reliable publisher's acks) for seconds per publisher.
        for name in SAMPLE_TOPICS:
            self.destroy_publisher(self.pubs.pop(name))
        self.finish()

def main(args: Optional[List[str]] = None) -> None:
    """Console script ``plant``: exit 0 at the end of the cycle or on SIGINT/SIGTERM, 1 if the
    node failed, 2 for a parameter error, :data:`WATCHDOG_EXIT_STATUS` (3) when the watchdog
    ended a sim run with the safe command."""
    import sys
    made: List[PlantNode] = []

    def factory() -> PlantNode:
        made.append(PlantNode())
        return made[-1]

    def status(rc: int) -> int:
        return WATCHDOG_EXIT_STATUS if rc == 0 and made and made[0].watchdog.fault else rc

    sys.exit(run_nodes([factory], args=args if args is not None else sys.argv, process=True,
                       final_status=status, exit_process=True))

if __name__ == "__main__":
    main()
