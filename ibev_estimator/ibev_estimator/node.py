"""``estimator`` node: measurements and the last command in, stamped state estimate out.

Thin: parameters -> :class:`EstimatorNodeParams`, the linear model file (``ibev-linearize
--json``, read-only parameter ``linear_model_path``; format: docs/linear_model.md) ->
``make_estimator`` (pure core).

Event-driven on stamps, the same in both time modes, with one difference in how strictly
the command of the previous step is awaited:

* ``sim`` (lock-step, deterministic): for step k it needs ``plant/joint_states`` stamped t_k
  and, for k > 0, ``control/command`` stamped t_{k-1}; DDS does not order messages across
  topics, so both are buffered by stamp. Per step, exactly as the offline runner:
  ``predict(u_{k-1}, dt_s)`` (once the command of k-1 is there), ``update(y_k)``, publish
  ``estimator/state`` stamped t_k.
* ``realtime``: a sample never waits: it is predicted with the latest command received
  (a real driver applies the latest command too), then corrected and published.

Kinds that predict with the applied duty (``catalogue.APPLIED_INPUT_ESTIMATORS``:
``kalman``, ``kalman_im``) do not subscribe to ``control/command`` at all; they read the
drive's ``plant/motor`` sample (x = i_m, y = V_m, z = V_b) of the same step instead, exactly
as the offline reference engine (``ibev_energy.offline.reference_engine``); the update takes
``(y_k, i_m,k)`` for a core that measures the current (``measures_current``: ``kalman_im``),
``y_k`` alone otherwise (``kalman``):

* ``sim``: step k needs ``plant/joint_states`` and ``plant/motor`` stamped t_k (buffered by
  stamp); for k > 0 ``predict(u_a, dt_s)`` with ``u_a = V_m / (K_c V_b)`` of that motor
  sample (``ibev_msgs_py.drive.applied_duty``: the duty the drive applied over
  [t_{k-1}, t_k]), then the update; at k = 0 the update alone.
* ``realtime``: a joint sample of stamp t is computed as soon as the motor sample of stamp
  t is there too (whichever comes second). It waits for it at most until a joint or motor
  sample of a later stamp arrives; it is then computed with the newest motor sample older
  than t (its applied duty and current stand in; counted as ``stand_in`` in its
  ``run/input_counts`` record, one warning for the first), or dropped (counted) if no motor sample
  has come at all.

``k_c`` (the drive's voltage ratio, the vehicle's ``motor.k_c``) is a parameter: required
(finite, > 0) for ``kalman_im``; for ``kalman`` NaN means the drive reports no applied duty
(a driver without ``plant/motor``), and it then predicts with ``control/command`` as the
other kinds; unused by those.

``x0`` (``x0_source``): ``plant_state`` takes the true state of the first ``plant/state``
sample projected onto the design labels (what the offline runner does; simulation only),
``x_op`` the model's operating point, ``zeros`` the origin.

Input validation (:mod:`ibev_msgs_py.validate`): a message with NaN, inf, huge values,
wrong array lengths, unknown joints or missing labels, or with a bad stamp (off the grid,
stale, duplicated, out of order; in sim mode ahead of what the lock-step can deliver) is
rejected, counted per topic and reason (its ``run/input_counts`` record) and logged once
per burst; it changes nothing (no NaN reaches the filter). As the plant, an invalid
command answers its step with the last valid one.

Buffers: in sim the lock-step horizon keeps at most one sample and two commands pending; in
realtime, samples that arrive before x0 (``x0_source: plant_state``, and no ``plant/state``
on the bus) are kept for ``max_pending_steps`` behind the newest, older ones are dropped and
counted (``dropped`` in its ``run/input_counts`` record).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from ibev_msgs_py import catalogue, contract, convert
from ibev_msgs_py.linear_model import LinearModel
from ibev_msgs_py.validate import (Rejected, applied_duty_of, motor_output, oldest_unanswered,
                                   select_labels, warm_up_applied_duty)
from ibev_msgs_py.ros import (IbevNode, TIME_MODES, matched_pubs, matched_subs, node_main,
                              param, read_linear_model, validate_fields)

KINDS = catalogue.NODE_ESTIMATORS
X0_SOURCES = ("plant_state", "x_op", "zeros")
OUTPUT_FIELDS = ("auto", "velocity", "effort")


@dataclass(frozen=True)
class EstimatorNodeParams:
    """Parameters of the estimator node."""

    kind: str = param("kalman", "estimator kind", choices=KINDS, read_only=True)
    linear_model_path: str = param("", "design model JSON (ibev-linearize --json)",
                                   read_only=True)
    model: str = param("", "design model name (informative; selects nothing here)",
                       read_only=True)
    rate_hz: float = param(100.0, "control rate (Hz)", lo=1.0, hi=10000.0, read_only=True)
    time_mode: str = param("sim", "sim: wait for the command of k-1 by stamp; realtime: use "
                           "the latest command", choices=TIME_MODES, read_only=True)
    r_ww: float = param(0.2, "process noise intensity (the paper's 0.2)", lo=1e-12, hi=1e6,
                        read_only=True)
    r_vv: float = param(0.2, "measurement noise variance (the paper's 0.2)", lo=1e-12,
                        hi=1e6, read_only=True)
    x0_source: str = param("plant_state", "initial estimate", choices=X0_SOURCES,
                           read_only=True)
    output_field: str = param("auto", "joint field holding y (auto: effort for torque "
                              "models, else velocity)", choices=OUTPUT_FIELDS, read_only=True)
    u_min: float = param(-1.0, "lowest duty the plant accepts: a command outside "
                         "[u_min, u_max] or not finite is replaced by the last valid one, "
                         "as the plant does", lo=-1.0, hi=1.0, read_only=True)
    u_max: float = param(1.0, "highest duty the plant accepts", lo=-1.0, hi=1.0,
                         read_only=True)
    expected_subscribers: int = param(1, "subscribers of estimator/state to wait for "
                                      "before subscribing to the samples", lo=0, hi=100,
                                      read_only=True)
    ready_timeout_s: float = param(60.0, "fail if not ready in this time (s)", lo=0.1,
                                   hi=3600.0, read_only=True)
    max_pending_steps: int = param(100, "samples and commands waiting for their partner (or, "
                                   "realtime, for x0) are kept for this many steps behind the "
                                   "newest; older ones are dropped and counted", lo=1,
                                   hi=1000000, read_only=True)
    k_c: float = param(math.nan, "the drive's voltage ratio K_c (V_m = K_c V_b u_c; the "
                       "vehicle's motor.k_c): the applied duty V_m / (K_c V_b) of plant/motor "
                       "for kalman and kalman_im (required for kalman_im); NaN: not given "
                       "(kalman then predicts with control/command; the other kinds do not "
                       "use it)",
                       read_only=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.linear_model_path:
            raise ValueError("linear_model_path: '' is not accepted; give the JSON file "
                             "written by ibev-linearize --json")
        if self.applied_input and not (self.k_c > 0 and math.isfinite(self.k_c)):
            raise ValueError(f"k_c: {self.k_c} is not accepted with kind {self.kind!r}; "
                             "accepted: the drive's voltage ratio, finite and > 0")

    @property
    def applied_input(self) -> bool:
        """True for kinds that predict with the applied duty of ``plant/motor``:
        ``kalman_im``, and ``kalman`` when ``k_c`` is given (NaN: the drive reports no
        applied duty; ``kalman`` then predicts with ``control/command``)."""
        if self.kind not in catalogue.APPLIED_INPUT_ESTIMATORS:
            return False
        return self.kind == "kalman_im" or math.isfinite(self.k_c)

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)


def output_field_of(lin: LinearModel, choice: str) -> str:
    """Which ``JointState`` field carries y for this model (``velocity`` or ``effort``)."""
    if choice != "auto":
        return choice
    return "effort" if lin.output_kind == "torque" else "velocity"


def make_core(p: EstimatorNodeParams, lin: LinearModel, x0=None):
    """The pure core: ``make_estimator(kind, lin, dt_s, r_ww, r_vv, x0)``."""
    from ibev_estimator import make_estimator
    core = make_estimator(p.kind, lin, p.dt_ns * 1e-9, r_ww=p.r_ww, r_vv=p.r_vv, x0=x0)
    if p.kind in catalogue.APPLIED_INPUT_ESTIMATORS and not p.applied_input:
        core.applied_input = False  # kalman without k_c: predicts with the command
    if bool(getattr(core, "applied_input", False)) != p.applied_input:
        raise ValueError(f"kind: {p.kind!r}: the core's applied_input disagrees with "
                         "ibev_msgs_py.catalogue.APPLIED_INPUT_ESTIMATORS")
    return core


def warm_up(core, applied: bool = False, k_c: float = 1.0) -> None:
    """Two periods of a copy of ``core``, and with ``applied`` the decoding of a
    ``plant/motor`` sample: their kernels are loaded."""
    est = core.started_at(core.x0)
    y = (0.0, 0.0) if getattr(est, "measures_current", False) else 0.0
    for _ in range(2):
        est.predict(0.0, est.dt_s)
        est.update(y)
    if applied:
        warm_up_applied_duty(k_c)


class EstimatorNode(IbevNode):
    """Stamped estimate per sample (see module docstring).

    Parameters
    ----------
    core_factory : callable(x0) -> estimator, optional
        Injected core (tests); default :func:`make_core` on the linear model file.
    state_names : sequence of str, optional
        Design labels with an injected core.
    params : EstimatorNodeParams, optional
    """

    def __init__(self, core_factory=None, state_names=None,
                 params: Optional[EstimatorNodeParams] = None, **node_kwargs):
        super().__init__("estimator", EstimatorNodeParams, params=params, **node_kwargs)
        p: EstimatorNodeParams = self.params
        if core_factory is None:
            lin = read_linear_model(self)  # a malformed file: a parameter error (exit 2)
            # designed now, started at x0 when it is known (the first plant/state)
            proto = make_core(p, lin)
            self.warm_up("estimator", lambda: warm_up(proto, p.applied_input, p.k_c))
            core_factory = proto.started_at
            state_names = lin.state_names
            # x0_source x_op: the operating point the filter works about (zeros if the file
            # has none; entries it leaves null read as 0, as make_estimator reads them)
            self.x_op = np.array(LinearModel.coerce(lin).x_op)
            self.field = output_field_of(lin, p.output_field)
        else:
            self.x_op = np.zeros(len(state_names))
            self.field = "velocity" if p.output_field == "auto" else p.output_field
        self.core_factory = core_factory
        self.labels = tuple(state_names)
        self.core = None
        self.dt_s = p.dt_ns * 1e-9
        self.k_next = 0  # stamp index of the next estimate to publish
        self.meas: Dict[int, float] = {}
        self.cmds: Dict[int, float] = {}
        # applied-input kinds: the drive's samples, stamp -> (applied duty, motor current)
        self.applied = p.applied_input
        self.motor: Dict[int, Tuple[float, float]] = {}
        # realtime stand-in: the newest motor sample already consumed, (u_a, i_m_a)
        self.motor_held: Optional[Tuple[float, float]] = None
        self.newest_seen = -1  # realtime: newest accepted stamp of a joint or motor sample
        self.stand_ins = 0
        self.u_latest = 0.0
        self.last_stamp: Optional[int] = None
        self.end_stamp: Optional[int] = None
        # sim: stamps exactly k * dt_ns from 0; realtime: from t_0 of plant/start
        self.make_input_guard(p.dt_ns, 0 if p.time_mode == "sim" else None,
                              exact=p.time_mode == "sim")
        if p.time_mode == "realtime":
            self.await_start(p.ready_timeout_s)
        self.pub_est = self.pub(JointState, contract.ESTIMATE)
        self._est_msg = None  # the estimate message, refilled every step
        self.sub_cmd = None
        if not self.applied:  # applied-input kinds predict with plant/motor, not the command
            self.sub_cmd = self.sub_input(Vector3Stamped, contract.COMMAND, self._on_command,
                                          rejected=self._on_bad_command)
        self.sub(Header, contract.PROFILE_END, self._on_end)
        self.sub_state = None
        if p.x0_source == "plant_state":
            self.sub_state = self.sub_input(JointState, contract.PLANT_STATE, self._on_state,
                                            rejected=self._on_bad_state)
        else:
            x0 = self.x_op.copy() if p.x0_source == "x_op" else np.zeros(len(self.labels))
            self.core = self.core_factory(x0)
        checks = [(f"{p.expected_subscribers} subscriber(s) of {contract.ESTIMATE}",
                   matched_subs(self.pub_est, p.expected_subscribers))]
        if self.sub_cmd is not None:
            checks.append((f"a publisher of {contract.COMMAND}", matched_pubs(self.sub_cmd, 1)))
        self.when_ready(checks, self._arm, p.ready_timeout_s)

    def _arm(self) -> None:
        # the plant waits for these subscriptions: the estimate's subscribers are matched now
        if self.applied:
            self.sub_input(Vector3Stamped, contract.MOTOR, self._on_motor)
        self.sub_input(JointState, contract.JOINT_STATES, self._on_sample)

    def input_summary(self):
        out = super().input_summary()
        if out is not None and self.stand_ins:
            out["stand_in"] = {contract.MOTOR: self.stand_ins}
        return out

    def waiting(self):
        held = {contract.JOINT_STATES: self.meas}
        held[contract.MOTOR if self.applied else contract.COMMAND] = \
            self.motor if self.applied else self.cmds
        return oldest_unanswered(held, (contract.JOINT_STATES,), self.last_stamp,
                                 self.end_stamp, self.core is not None)

    def _sim(self) -> bool:
        return self.params.time_mode == "sim"

    def _newest(self, topic: str) -> int:
        k = self.inputs.newest(topic)
        return -1 if k is None else k

    def _on_bad_state(self, rej: Rejected) -> None:
        if self.core is None:  # x0 only: once it is taken, plant/state is not read
            self.inputs.reject(contract.PLANT_STATE, rej)

    def _on_state(self, stamp: int, vals: Dict[str, float]) -> None:
        if self.core is not None:
            return
        try:
            x0 = select_labels(vals, self.labels, contract.PLANT_STATE)
            # sim: x0 is the state of step 0 (the first the plant publishes)
            self.inputs.step(contract.PLANT_STATE, stamp,
                             horizon_k=self.k_next if self._sim() else None)
        except Rejected as rej:
            self.inputs.reject(contract.PLANT_STATE, rej)
            return
        self.core = self.core_factory(x0)
        self.destroy_subscription(self.sub_state)  # x0 only
        self.sub_state = None
        self._drain()

    def _on_end(self, msg: Header) -> None:
        end = self.inputs.take_end(msg)
        if end is None:
            return
        self.end_stamp = end
        self._check_end()

    def _check_end(self) -> None:
        if self.end_stamp is not None and self.last_stamp is not None \
                and self.last_stamp >= self.end_stamp:
            self.finish()

    def _on_command(self, stamp: int, vals: Dict[str, float]) -> None:
        p = self.params
        self._command(stamp, self.inputs.take_duty(vals, p.u_min, p.u_max))

    def _on_bad_command(self, rej: Rejected) -> None:
        self.inputs.reject(contract.COMMAND, rej)
        self._command(rej.stamp_ns, None)

    def _command(self, stamp: int, u: Optional[float]) -> None:
        """A command stamped ``stamp`` whose duty ``u`` is None when it was rejected
        (counted once already)."""
        # sim: command k-1 is used for step k; command k needs estimate k first.
        # realtime: the latest command wins; it answers a sample already taken
        if self._sim():
            consumed, horizon = self.k_next - 2, self.k_next - 1
        else:
            consumed, horizon = self._newest(contract.COMMAND), self._newest(contract.JOINT_STATES)
        try:
            self.inputs.step(contract.COMMAND, stamp, consumed_k=consumed, horizon_k=horizon)
        except Rejected as rej:
            if u is not None:
                self.inputs.reject(contract.COMMAND, rej)
            return
        # predict with what the plant applies: it rejects invalid commands and holds the last
        if u is not None:
            self.u_latest = u
        if self._sim():
            self.cmds[stamp] = self.u_latest
            self.inputs.bound(contract.COMMAND, self.cmds, stamp, self.params.max_pending_steps)
            self._drain()

    def _on_sample(self, stamp: int, vals: Dict[str, float]) -> None:
        try:
            y = motor_output(vals, self.field)
            if self._sim():  # step k_next is the only one the plant can have sent
                self.inputs.step(contract.JOINT_STATES, stamp, consumed_k=self.k_next - 1,
                                 horizon_k=self.k_next)
            else:  # realtime: never go back in time
                self.inputs.step(contract.JOINT_STATES, stamp,
                                 consumed_k=self._newest(contract.JOINT_STATES))
        except Rejected as rej:
            self.inputs.reject(contract.JOINT_STATES, rej)
            return
        if self.params.time_mode == "sim":
            self.meas[stamp] = y
            self.inputs.bound(contract.JOINT_STATES, self.meas, stamp,
                              self.params.max_pending_steps)
            self._drain()
            return
        if self.applied:
            self.newest_seen = max(self.newest_seen, stamp)
            self.meas[stamp] = y
            self.inputs.bound(contract.JOINT_STATES, self.meas, stamp,
                              self.params.max_pending_steps)
            self._drain_realtime_applied()
            return
        if self.core is None:
            self.meas[stamp] = y  # x0 not there yet (bounded: plant/state may never come)
            self.inputs.bound(contract.JOINT_STATES, self.meas, stamp,
                              self.params.max_pending_steps)
            return
        if self.last_stamp is not None:
            if stamp <= self.last_stamp:
                return
            self.core.predict(self.u_latest, self.dt_s)
        self._correct_publish(stamp, y)

    def _on_motor(self, stamp: int, vals: Dict[str, float]) -> None:
        """``plant/motor`` (applied-input kinds): the applied duty and current of a step."""
        try:
            u_a = applied_duty_of(vals, self.params.k_c)
            if self._sim():  # as plant/joint_states: step k_next only
                self.inputs.step(contract.MOTOR, stamp, consumed_k=self.k_next - 1,
                                 horizon_k=self.k_next)
            else:
                self.inputs.step(contract.MOTOR, stamp,
                                 consumed_k=self._newest(contract.MOTOR))
        except Rejected as rej:
            self.inputs.reject(contract.MOTOR, rej)
            return
        self.motor[stamp] = (u_a, vals["i_m_a"])
        self.inputs.bound(contract.MOTOR, self.motor, stamp, self.params.max_pending_steps)
        if self._sim():
            self._drain()
        else:
            self.newest_seen = max(self.newest_seen, stamp)
            self._drain_realtime_applied()

    def _motor_before(self, stamp: int) -> Optional[Tuple[float, float]]:
        """The newest motor sample older than ``stamp`` (buffered or consumed), or None."""
        older = [s for s in self.motor if s < stamp]
        return self.motor[max(older)] if older else self.motor_held

    def _drain_realtime_applied(self) -> None:
        """Realtime, applied-input kinds: compute every joint sample whose motor sample of
        the same stamp is there, or which a later sample has overtaken (stand-in: the
        newest older motor sample), in stamp order."""
        if self.core is None:
            return
        for stamp in sorted(self.meas):
            if self.last_stamp is not None and stamp <= self.last_stamp:
                del self.meas[stamp]  # never go back in time
                continue
            if stamp in self.motor:
                sample = self.motor[stamp]
            elif self.newest_seen > stamp:  # a later step has begun: wait no longer
                sample = self._motor_before(stamp)
                if sample is None:  # no motor sample at all yet: nothing to predict with
                    del self.meas[stamp]
                    self.inputs.dropped[contract.JOINT_STATES] = \
                        self.inputs.dropped.get(contract.JOINT_STATES, 0) + 1
                    continue
                self.stand_ins += 1
                if self.stand_ins == 1:
                    self.get_logger().warning(
                        f"no {contract.MOTOR} sample stamped {stamp} ns when a later sample "
                        f"arrived: computed with the newest older one (its applied duty and "
                        f"current); further stand-ins are counted (input counters: stand_in)")
            else:
                return  # wait for the motor sample of this stamp
            u_a, i_m = sample
            if self.last_stamp is not None:
                self.core.predict(u_a, self.dt_s)
            self._correct_publish(stamp, self._measurement(self.meas.pop(stamp), i_m))
            self._forget_motor(stamp)
            if self.done.done():
                return

    def _forget_motor(self, stamp: int) -> None:
        """Drop the motor samples up to ``stamp`` (consumed), keeping the newest as held."""
        for s in sorted(s for s in self.motor if s <= stamp):
            self.motor_held = self.motor.pop(s)

    def _measurement(self, y: float, i_m_a: float):
        """What the core's update takes: ``(y, i_m)`` if it measures the motor current
        (``measures_current``: kalman_im), else ``y`` alone."""
        return (y, i_m_a) if getattr(self.core, "measures_current", False) else y

    def _correct_publish(self, stamp: int, y) -> None:
        self.core.update(y)
        var = getattr(self.core, "variances", None)
        self._est_msg = convert.labelled_to_msg(
            stamp, self.labels, self.core.x,
            np.zeros(len(self.labels)) if var is None else var,
            out=self._est_msg)  # refilled: publish serialises at once
        self.pub_est.publish(self._est_msg)
        self.last_stamp = stamp
        self._check_end()

    def _drain(self) -> None:
        """Sim mode: process every step whose inputs are all buffered, in step order."""
        if self.core is None or self.params.time_mode != "sim":
            if self.core is not None and self.applied:  # realtime: x0 just arrived
                self._drain_realtime_applied()
            elif self.core is not None and self.meas:
                for stamp in sorted(self.meas):
                    self._correct_publish(stamp, self.meas.pop(stamp))
            return
        dt_ns = self.params.dt_ns
        while True:
            stamp = contract.stamp_ns(self.k_next, dt_ns)
            if stamp not in self.meas:
                return
            if self.applied:
                # the drive's sample of step k: the duty applied over [t_{k-1}, t_k], then
                # the update with its measured current (the reference engine's order)
                if stamp not in self.motor:
                    return
                u_a, i_m = self.motor.pop(stamp)
                if self.k_next > 0:
                    self.core.predict(u_a, self.dt_s)
                self._correct_publish(stamp, self._measurement(self.meas.pop(stamp), i_m))
            else:
                if self.k_next > 0:
                    prev = stamp - dt_ns
                    if prev not in self.cmds:
                        return
                    self.core.predict(self.cmds.pop(prev), self.dt_s)
                self._correct_publish(stamp, self.meas.pop(stamp))
            self.k_next += 1
            if self.done.done():
                return


main = node_main(EstimatorNode)

if __name__ == "__main__":
    main()
