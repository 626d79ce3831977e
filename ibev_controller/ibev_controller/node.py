"""``controller`` node: estimate and reference in, stamped command out.

Thin: parameters -> :class:`ControllerNodeParams`, the linear model file (read-only
parameter ``linear_model_path``; format: docs/linear_model.md) -> ``design_lqi`` +
``LqiController`` (pure core).

Event-driven on stamps, unchanged between sim and realtime: when it holds the state
(``estimator/state``, or ``plant/state`` with ``state_topic`` for the estimator "none") *and*
``reference/speed`` with the same stamp t_k, it computes
``u_k = ctl.step(x_hat_k, speed_to_output * v_ref_k)`` and publishes ``control/command``
stamped t_k (x = u_c, y = unsaturated command, z = integrator). Inputs are buffered by stamp
because DDS does not order messages across topics; a stamp older than the last answered one
is dropped (it can only happen in realtime). The buffers are bounded: a state or reference
more than ``max_pending_steps`` behind the newest of its topic is dropped and counted
(``dropped`` in its ``run/input_counts`` record), so a realtime controller whose estimator
stopped does not grow with the run (in sim the lock-step keeps at most one step pending anyway).

Input validation (:mod:`ibev_msgs_py.validate`): a state or reference with NaN, inf, huge
values, wrong lengths or missing labels, or with a bad stamp (off the grid, stale,
duplicated, out of order; in sim mode ahead of the next step) is rejected, counted per
topic and reason (its ``run/input_counts`` record) and logged once per burst; nothing is
commanded from it.

The laws of ``catalogue.APPLIED_INPUT_CONTROLLERS`` (``lqi``, the paper's, and ``lqi_ff``,
the drive-cycle law) also take the duty the drive applied, ``u_a = V_m / (K_c V_b)`` of the ``plant/motor`` sample
stamped t_k (``ibev_msgs_py.drive.applied_duty``; the duty over [t_{k-1}, t_k], as the
offline reference engine): ``u_k = ctl.step(x_hat_k, r_k, u_a)``, with ``u_a`` NaN (not
known) for the first step it answers (k = 0 in sim; its motor sample is awaited all the
same). It then subscribes to ``plant/motor`` and answers a step when it holds state,
reference *and* motor sample of that stamp. In
``realtime`` the wait for the motor sample is bounded: when a state, reference or motor
sample of a later stamp arrives first, the step is answered with the newest older motor
sample (NaN if none came yet), counted as ``stand_in`` in its ``run/input_counts`` record.
Parameters they need: ``k_c`` (the drive's voltage ratio); for ``lqi_ff`` also ``i_max_a``
(the feedforward's current limit), both required there. ``lqi`` without ``k_c`` (NaN) reads
no ``plant/motor`` (a driver that does not report it) and runs without the applied duty, on
the estimated-current trip with ``i_max_a``; ``standstill_mps`` (the hold) defaults to the
runner's ``ibev_controller.lqi.STANDSTILL_MPS``.

No state, no command: the controller never commands without a state for the stamp. When
references newer than every state it holds are pending but no state has come for
``state_timeout_s`` (wall clock, steady; e.g. the estimator died), it logs ONE warning that
it stops commanding, and one info line when states come again. References older than a
state held (late ones, whose states never came) wait for nothing and are not counted. The plant's watchdog then applies its safe command.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Any, Dict, Optional

import numpy as np
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from ibev_msgs_py import catalogue, contract, convert
from ibev_msgs_py.linear_model import LinearModel
from ibev_msgs_py.validate import (Rejected, applied_duty_of, oldest_unanswered, select_labels,
                                   warm_up_applied_duty)
from ibev_msgs_py.ros import (IbevNode, TIME_MODES, matched_pubs, matched_subs, node_main,
                              param, read_linear_model, validate_fields)
from ibev_controller.lqi import STANDSTILL_MPS

STATE_TOPICS = (contract.ESTIMATE, contract.PLANT_STATE)
CONTROLLERS = catalogue.CONTROLLERS


@dataclass(frozen=True)
class ControllerNodeParams:
    """Parameters of the controller node."""

    linear_model_path: str = param("", "design model JSON (ibev-linearize --json)",
                                   read_only=True)
    model: str = param("", "design model name: selects the paper's weights; empty: the "
                       "name in the model file", read_only=True)
    controller: str = param("lqi", "control law", choices=CONTROLLERS, read_only=True)
    rate_hz: float = param(100.0, "control rate (Hz)", lo=1.0, hi=10000.0, read_only=True)
    time_mode: str = param("sim", "informative: the node acts on stamps in both modes",
                           choices=TIME_MODES, read_only=True)
    q_diag: str = param("", "LQI weights diag(Q_z), comma-separated; empty: the paper's",
                        read_only=True)
    r: float = param(math.nan, "LQI input weight R_z; NaN: the paper's", read_only=True)
    u_min: float = param(-1.0, "lowest duty", lo=-1.0, hi=1.0, read_only=True)
    u_max: float = param(1.0, "highest duty", lo=-1.0, hi=1.0, read_only=True)
    i_min_a: float = param(math.nan, "drive current limit on the regen side for the "
                           "anti-windup (A, <= 0); NaN: none (the runner: none, the friction "
                           "brake takes over)", read_only=True)
    i_max_a: float = param(math.nan, "drive motor-current limit (A, > 0): pi's anti-windup "
                           "trip, and lqi's without k_c; lqi_ff: required, the most current "
                           "its feedforward asks for; NaN: none",
                           read_only=True)
    k_c: float = param(math.nan, "the drive's voltage ratio K_c (V_m = K_c V_b u_c; the "
                       "vehicle's motor.k_c): the applied duty V_m / (K_c V_b) of plant/motor "
                       "for lqi and lqi_ff (required for lqi_ff); NaN: not given (lqi then "
                       "reads no plant/motor and freezes on the estimated-current trip with "
                       "i_max_a; pi does not use it)", read_only=True)
    p_max_w: float = param(math.nan, "lqi_ff: the drive's motoring shaft-power limit (W, the "
                           "vehicle's motor.p_max_w): above base speed its feedforward asks "
                           "for at most p_max_w / (k_e omega_m); NaN: no power limit",
                           read_only=True)
    k_e_vs_per_rad: float = param(math.nan, "lqi_ff with p_max_w: the motor's EMF constant "
                                  "(V*s/rad, motor.k_e_vs_per_rad)", read_only=True)
    standstill_mps: float = param(STANDSTILL_MPS, "lqi_ff: vehicle speed (m/s) below which, "
                                  "with zero reference, the duty is held at 0", lo=0.0,
                                  hi=100.0, read_only=True)
    speed_to_output: float = param(math.nan, "omega_m per m/s of vehicle speed ((rad/s)/(m/s)); "
                                   "NaN: from the model file", read_only=True)
    state_topic: str = param(contract.ESTIMATE, "state input: the estimate, or the true "
                             "plant state (estimator none)", choices=STATE_TOPICS,
                             read_only=True)
    expected_subscribers: int = param(1, "subscribers of control/command to wait for "
                                      "before publishing it (plant, estimator, monitor)",
                                      lo=0, hi=100, read_only=True)
    ready_timeout_s: float = param(60.0, "fail if not ready in this time (s)", lo=0.1,
                                   hi=3600.0, read_only=True)
    state_timeout_s: float = param(1.0, "warn once (and do not command) when references are "
                                   "pending but no state came for this long (s, wall clock; "
                                   "0: off)", lo=0.0, hi=3600.0, read_only=True)
    max_pending_steps: int = param(100, "states and references waiting for their partner "
                                   "are kept for this many steps behind the newest; older ones "
                                   "are dropped and counted (realtime: bounded memory when one "
                                   "input stops)", lo=1, hi=1000000, read_only=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.linear_model_path:
            raise ValueError("linear_model_path: '' is not accepted; give the JSON file "
                             "written by ibev-linearize --json")
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min, u_max: [{self.u_min}, {self.u_max}], accepted u_min < u_max")
        parse_floats(self.q_diag)
        if self.applied_input:  # lqi_ff's feedforward also asks for up to i_max_a
            for name in (("i_max_a", "k_c") if self.controller == "lqi_ff" else ("k_c",)):
                v = getattr(self, name)
                if not (v > 0 and math.isfinite(v)):
                    raise ValueError(f"{name}: {v} is not accepted with controller "
                                     f"{self.controller!r}; accepted: finite and > 0")

    @property
    def applied_input(self) -> bool:
        """True for laws that take the applied duty of ``plant/motor``: ``lqi_ff``, and
        ``lqi`` when ``k_c`` is given (NaN: the drive reports no applied duty; ``lqi`` then
        runs without it, on the estimated-current trip with ``i_max_a``)."""
        if self.controller not in catalogue.APPLIED_INPUT_CONTROLLERS:
            return False
        return self.controller == "lqi_ff" or math.isfinite(self.k_c)

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)


def parse_floats(text: str) -> Optional[list]:
    """``"1, 2.5"`` -> ``[1.0, 2.5]``; empty -> None."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        return None
    try:
        return [float(s) for s in items]
    except ValueError:
        raise ValueError(f"q_diag: {text!r} is not a comma-separated list of numbers") from None


def make_core(p: ControllerNodeParams, lin: LinearModel):
    """The pure core: the LQI (or PI tuned on it) designed on the model file."""
    from ibev_controller.lqi import LqiController, design_lqi
    dt_s = p.dt_ns * 1e-9
    name = p.model or lin.model or None
    design = design_lqi(lin, q_diag=parse_floats(p.q_diag),
                        r=None if math.isnan(p.r) else p.r, dt_s=dt_s, model=name)
    if p.controller == "lqi_ff":  # as the runner builds it (ibev_energy.offline.scenario)
        from ibev_controller.lqi import make_lqi_ff
        return make_lqi_ff(design, lin, p.i_max_a, dt_s, standstill_mps=p.standstill_mps,
                           u_min=p.u_min, u_max=p.u_max,
                           p_max_w=math.inf if math.isnan(p.p_max_w) else p.p_max_w,
                           k_e_vs_per_rad=p.k_e_vs_per_rad)
    limits = None
    if not math.isnan(p.i_max_a):
        limits = (-math.inf if math.isnan(p.i_min_a) else p.i_min_a, p.i_max_a)
    if p.controller == "lqi":
        if p.applied_input:  # anti-windup on the applied duty: no current trip
            return LqiController(design, u_min=p.u_min, u_max=p.u_max, dt_s=dt_s)
        # no applied duty known (k_c NaN): the trip on the estimated current, if given
        core = LqiController(design, u_min=p.u_min, u_max=p.u_max, dt_s=dt_s,
                             i_limits_a=limits)
        core.tracks_applied_duty = False
        return core
    from ibev_controller.pi import PiController, tune_pi
    gains = tune_pi(design, lin.A, lin.B)
    kw = {}
    if limits is not None:
        kw = {"i_limits_a": limits, "i_index": list(design.state_names).index("i_m_a")}
    return PiController.from_gains(gains, dt_s, C=design.C, **kw)


def warm_up(core: Any, n_states: int, applied: bool, k_c: float = 1.0) -> None:
    """Three steps of a copy of ``core`` (at rest, then moving), and with ``applied`` the
    decoding of a ``plant/motor`` sample: their kernels are loaded."""
    c = copy.deepcopy(core)
    x = np.zeros(n_states)
    for r, u_a in ((0.0, math.nan), (100.0, 0.1), (100.0, 0.1)):
        c.step(x, r, u_a) if applied else c.step(x, r)
    if applied:
        warm_up_applied_duty(k_c)


class ControllerNode(IbevNode):
    """Stamped command per (state, reference) pair (see module docstring).

    Parameters
    ----------
    core : object, optional
        Injected control law with ``step(x_hat, r)`` (tests); default :func:`make_core`.
    state_names : sequence of str, optional
        Design labels with an injected core.
    speed_to_output : float, optional
        Reference conversion with an injected core.
    params : ControllerNodeParams, optional
    """

    def __init__(self, core: Any = None, state_names=None, speed_to_output=None,
                 params: Optional[ControllerNodeParams] = None, **node_kwargs):
        super().__init__("controller", ControllerNodeParams, params=params, **node_kwargs)
        p: ControllerNodeParams = self.params
        built = core is None
        if built:
            lin = read_linear_model(self)  # a malformed file: a parameter error (exit 2)
            core = make_core(p, lin)
            state_names = lin.state_names
            if speed_to_output is None:
                speed_to_output = lin.speed_to_output  # NaN if the file has none
        if not math.isnan(p.speed_to_output):
            speed_to_output = p.speed_to_output
        if speed_to_output is None or not math.isfinite(float(speed_to_output)):
            raise ValueError("speed_to_output: unknown; set the parameter or give a model "
                             "file with speed_to_output")
        self.core = core
        self.applied = p.applied_input
        if self.applied != bool(getattr(core, "tracks_applied_duty", False)):
            raise ValueError(f"controller: {p.controller!r}: the core's tracks_applied_duty "
                             "disagrees with ibev_msgs_py.catalogue.APPLIED_INPUT_CONTROLLERS")
        self.s2o = float(speed_to_output)
        self.labels = tuple(state_names)
        if built:
            self.warm_up("control law", lambda: warm_up(core, len(self.labels), self.applied,
                                                             p.k_c))
        self.states: Dict[int, np.ndarray] = {}
        self.refs: Dict[int, float] = {}
        # lqi_ff: applied duty of the drive's samples by stamp; the newest consumed one
        # (realtime stand-in); stand-ins used
        self.motor: Dict[int, float] = {}
        self.motor_held = math.nan
        self.newest_seen = -1
        self.stand_ins = 0
        self.last_stamp = -1
        self.end_stamp: Optional[int] = None
        self.steps = 0
        # inputs: sim stamps exactly k * dt_ns from 0; realtime: from t_0 of plant/start
        self.make_input_guard(p.dt_ns, 0 if p.time_mode == "sim" else None,
                              exact=p.time_mode == "sim")
        if p.time_mode == "realtime":
            self.await_start(p.ready_timeout_s)
        # state timeout: monotonic times of the last state and of the first check that saw a
        # reference waiting (None: none waits); warned once per gap
        self._state_seen_s: Optional[float] = None
        self._ref_wait_s: Optional[float] = None
        self.state_timed_out = False
        self.state_timeouts = 0
        self.sub_state = self.sub_input(JointState, p.state_topic, self._on_state)
        self.sub_ref = self.sub_input(TwistStamped, contract.SPEED_REFERENCE,
                                      self._on_reference)
        self.sub(Header, contract.PROFILE_END, self._on_end)
        self.sub_motor = None
        if self.applied:
            self.sub_motor = self.sub_input(Vector3Stamped, contract.MOTOR, self._on_motor)
        self.pub_cmd = None
        self.armed = False
        checks = [(f"a publisher of {p.state_topic}", matched_pubs(self.sub_state, 1)),
                  (f"a publisher of {contract.SPEED_REFERENCE}", matched_pubs(self.sub_ref, 1))]
        if self.sub_motor is not None:
            checks.append((f"a publisher of {contract.MOTOR}", matched_pubs(self.sub_motor, 1)))
        self.when_ready(checks, self._arm, p.ready_timeout_s)

    def _arm(self) -> None:
        # the command publisher appears only now: the plant and the estimator wait for it
        self.pub_cmd = self.pub(Vector3Stamped, contract.COMMAND)
        self._cmd_msg = None  # the command message, refilled every step
        self.when_ready([(f"{self.params.expected_subscribers} subscriber(s) of "
                          f"{contract.COMMAND}",
                          matched_subs(self.pub_cmd, self.params.expected_subscribers))],
                        self._go, self.params.ready_timeout_s)

    def _go(self) -> None:
        self.armed = True
        p = self.params
        if p.state_timeout_s > 0:
            from rclpy.clock import Clock, ClockType
            if self._state_seen_s is None:
                self._state_seen_s = time.monotonic()
            period_s = min(0.1, max(0.005, p.state_timeout_s / 10.0))
            self.create_timer(period_s, self.guard(self._check_state_timeout),
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._try()

    def _state_taken(self) -> None:
        """A state passed the checks: the state timeout starts afresh (a rejected one is no
        state)."""
        now = time.monotonic()
        if self.state_timed_out:
            self.state_timed_out = False
            self.get_logger().info(f"{self.params.state_topic} again after "
                                   f"{now - self._state_seen_s:.3g} s: commanding again")
        self._state_seen_s = now

    def _check_state_timeout(self) -> None:
        """Steady timer: ONE warning when references wait but no state came for the timeout."""
        if self.state_timed_out or self._state_seen_s is None:
            return
        # a reference older than a state already held waits for nothing: that state came,
        # and one estimator's states arrive in order (its own may never come)
        answered_s = max(self.states, default=self.last_stamp)
        if not any(s > max(self.last_stamp, answered_s) for s in self.refs):
            self._ref_wait_s = None
            return  # no reference waiting for a state: nothing to command
        now = time.monotonic()
        if self._ref_wait_s is None:
            self._ref_wait_s = now
        # quiet since the last state, counted from when a reference was seen waiting
        quiet_s = now - max(self._state_seen_s, self._ref_wait_s)
        if quiet_s <= self.params.state_timeout_s:
            return
        quiet_s = now - self._state_seen_s
        self.state_timed_out = True
        self.state_timeouts += 1
        last = (f"last command stamped {self.last_stamp} ns" if self.last_stamp >= 0
                else "no command yet")
        self.get_logger().warning(
            f"no {self.params.state_topic} for {quiet_s:.3g} s while references arrive "
            f"({len(self.refs)} pending; {last}): not commanding (the controller never "
            f"commands without a state)")

    def _on_end(self, msg: Header) -> None:
        end = self.inputs.take_end(msg)
        if end is None:
            return
        self.end_stamp = end
        if self.last_stamp >= self.end_stamp:
            self.finish()

    def _check_stamp(self, topic: str, stamp: int) -> None:
        """Stamp checks: older than the last answered step is stale; in sim, only the next
        step can come (step k+2 needs the command of k+1 first)."""
        consumed = -1 if self.last_stamp < 0 else self.inputs.step_of(topic, self.last_stamp)
        horizon = consumed + 1 if self.params.time_mode == "sim" else None
        self.inputs.step(topic, stamp, consumed_k=consumed, horizon_k=horizon)

    def _on_state(self, stamp: int, vals: Dict[str, float]) -> None:
        topic = self.params.state_topic
        try:
            x_hat = select_labels(vals, self.labels, topic)  # float64, bit-exact
            self._check_stamp(topic, stamp)
        except Rejected as rej:
            self.inputs.reject(topic, rej)  # counted; one warning per burst
            return
        self._state_taken()
        self.states[stamp] = x_hat
        self.inputs.bound(topic, self.states, stamp, self.params.max_pending_steps)
        self._try(stamp)

    def _on_reference(self, stamp: int, vals: Dict[str, float]) -> None:
        try:
            self._check_stamp(contract.SPEED_REFERENCE, stamp)
        except Rejected as rej:
            self.inputs.reject(contract.SPEED_REFERENCE, rej)
            return
        self.refs[stamp] = vals["speed_mps"]
        self.inputs.bound(contract.SPEED_REFERENCE, self.refs, stamp,
                          self.params.max_pending_steps)
        # no stamp passed on: a reference comes ahead of its step (realtime), so it is no
        # sign that a later step has begun; only a state or motor sample is
        self._try()

    def input_summary(self):
        out = super().input_summary()
        if out is not None and self.stand_ins:
            out["stand_in"] = {contract.MOTOR: self.stand_ins}
        return out

    def waiting(self):
        held = {self.params.state_topic: self.states, contract.SPEED_REFERENCE: self.refs}
        if self.sub_motor is not None:
            held[contract.MOTOR] = self.motor
        return oldest_unanswered(held, (self.params.state_topic, contract.SPEED_REFERENCE),
                                 self.last_stamp, self.end_stamp, self.armed)

    def _on_motor(self, stamp: int, vals: Dict[str, float]) -> None:
        """``plant/motor`` (lqi_ff): the duty the drive applied over [t_{k-1}, t_k]."""
        try:
            u_a = applied_duty_of(vals, self.params.k_c)
            self._check_stamp(contract.MOTOR, stamp)
        except Rejected as rej:
            self.inputs.reject(contract.MOTOR, rej)
            return
        self.motor[stamp] = u_a
        self.inputs.bound(contract.MOTOR, self.motor, stamp, self.params.max_pending_steps)
        self._try(stamp)

    def _try(self, stamp: Optional[int] = None) -> None:
        if not self.armed:
            return
        if self.applied:
            self._try_applied(stamp)
            return
        stamps = [stamp] if stamp is not None else sorted(set(self.states) & set(self.refs))
        for s in stamps:
            if s in self.states and s in self.refs:
                self._answer(s)

    def _try_applied(self, stamp: Optional[int]) -> None:
        """lqi, lqi_ff: answer every step holding state, reference and its motor sample (none
        needed for the first step); realtime: also a step a later input has overtaken."""
        if stamp is not None:
            self.newest_seen = max(self.newest_seen, stamp)
        realtime = self.params.time_mode != "sim"
        for s in sorted(set(self.states) & set(self.refs)):
            if s in self.motor:
                # the first step has no command before it: no applied duty (its sample is
                # still awaited, so that it cannot arrive late and be rejected as stale)
                u_a = self.motor[s] if self.last_stamp >= 0 else math.nan
            elif realtime and self.newest_seen > s:  # a later step has begun: wait no longer
                older = [m for m in self.motor if m < s]
                u_a = self.motor[max(older)] if older else self.motor_held
                if self.last_stamp < 0:
                    u_a = math.nan
                self.stand_ins += 1
                if self.stand_ins == 1:
                    self.get_logger().warning(
                        f"no {contract.MOTOR} sample stamped {s} ns when a later input "
                        f"arrived: answered with the newest older applied duty ({u_a}); "
                        f"further stand-ins are counted (input counters: stand_in)")
            else:
                return  # wait for the motor sample of this stamp
            self._answer(s, u_a)
            if self.done.done():
                return

    def _answer(self, stamp: int, u_a: Optional[float] = None) -> None:
        x_hat = self.states.pop(stamp)
        r = self.s2o * self.refs.pop(stamp)
        u = self.core.step(x_hat, r) if u_a is None else self.core.step(x_hat, r, u_a)
        self._cmd_msg = convert.command_to_msg(
            stamp, u, float(getattr(self.core, "u_unsat", u)),
            float(getattr(self.core, "integrator", math.nan)),
            out=self._cmd_msg)  # refilled: publish serialises at once
        self.pub_cmd.publish(self._cmd_msg)
        self.steps += 1
        self.last_stamp = stamp
        # drop anything older (realtime: a sample whose partner never came)
        for d in (self.states, self.refs):
            for s in [s for s in d if s <= stamp]:
                del d[s]
        for s in sorted(s for s in self.motor if s <= stamp):
            self.motor_held = self.motor.pop(s)
        if self.end_stamp is not None and stamp >= self.end_stamp:
            self.finish()


main = node_main(ControllerNode)

if __name__ == "__main__":
    main()
