"""``profile`` node: the speed (and grade) reference of the current step, and the end of the cycle.

Thin: parameters -> :class:`ProfileParams`, ``load_cycle`` + ``Reference`` (the pure core),
stamps in, stamped references out.

How the controller always gets the reference of step k
------------------------------------------------------
* ``sim`` mode: the plant publishes ``clock`` = t_k once per step before it waits for the
  command of step k. The profile answers each ``clock`` with ``reference/speed`` (and
  ``reference/grade``) *stamped t_k* and computed for step ``k = t_k / dt_ns`` (exact
  integer division). The controller matches reference and estimate by stamp, so the order in
  which DDS delivers the two topics does not matter. A repeated or older clock is rejected (no
  step doubled); the plant publishes every step's clock on a reliable, deep queue and does not
  advance before the command of step k, which needs this reference (no step skipped).
* ``realtime`` mode: the reference of step 0 goes out at the start (``plant/start``, the
  start protocol), and that of step k+1 when the ``plant/vehicle_speed`` sample of step k
  comes, stamped ``t_{k+1} = t_0 + (k+1) * dt_ns``: the controller holds it before the
  sample of step k+1 comes. The simulated plant publishes ``plant/vehicle_speed`` once it
  has taken the step's command, so the profile never wakes between a sample and the
  command that answers it (with processes it woke on ``plant/joint_states`` in that
  window, one more process on two cores: docs/ros_runtime.md); a driver may publish its
  samples in any order. One step ahead of the time master's samples and never more, the
  profile keeps to the driver's grid whatever its clock. Until the start it also
  subscribes to ``plant/joint_states``, unread: a time master counts its subscribers.

End of the cycle (``reference/end``, latched): in ``sim`` mode it is published once at start
with stamp ``t_{N-1}`` (the last step), so the plant knows before step 0 where to stop and
never publishes a step past the end; the profile node finishes after answering step N-1.
In ``realtime`` mode it is published with the last reference, stamped ``t_{N-1}``.

Input validation (:mod:`ibev_msgs_py.validate`): a clock or sample with a bad value or a
bad stamp (off the step grid, e.g. a plant at another ``rate_hz``; stale; duplicated; out
of order; in sim mode ahead of the next step) is rejected, counted per topic and reason
(one record on ``run/input_counts`` at the end) and logged once per burst; it answers
nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Optional

from geometry_msgs.msg import TwistStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from ibev_msgs_py import contract, convert
from ibev_msgs_py.validate import Rejected
from ibev_msgs_py.ros import (IbevNode, TIME_MODES, matched_subs, node_main,
                              param, validate_fields)


@dataclass(frozen=True)
class ProfileParams:
    """Parameters of the profile node (see each field's description)."""

    cycle: str = param("flat", "drive cycle name known to ibev-cycles, or a CSV path",
                       read_only=True)
    rate_hz: float = param(100.0, "control rate (Hz); fixes dt_ns", lo=1.0, hi=10000.0,
                           read_only=True)
    time_mode: str = param("sim", "sim: answer clock (lock-step); realtime: step 0 at the "
                           "start, step k+1 on the plant/vehicle_speed sample of step k",
                           choices=TIME_MODES, read_only=True)
    grade_frac: float = param(math.nan, "constant road grade (rise/run); NaN = the cycle's own",
                              read_only=True)
    publish_grade: bool = param(False, "also publish reference/grade every step",
                                read_only=True)
    expected_subscribers: int = param(1, "subscribers of reference/speed to wait for before "
                                      "answering the first step", lo=0, hi=100, read_only=True)
    expected_end_subscribers: int = param(1, "subscribers of reference/end to wait for "
                                          "(plant, monitor)", lo=0, hi=100, read_only=True)
    ready_timeout_s: float = param(60.0, "fail if subscribers are not matched in this time (s)",
                                   lo=0.1, hi=3600.0, read_only=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        if not self.cycle:
            raise ValueError("cycle: '' is not accepted; give a cycle name or CSV path")
        if not math.isnan(self.grade_frac) and not -0.5 <= self.grade_frac <= 0.5:
            raise ValueError(f"grade_frac: {self.grade_frac} out of range; accepted "
                             "[-0.5, 0.5] or NaN")

    @property
    def dt_ns(self) -> int:
        return contract.dt_ns_from_rate(self.rate_hz)


def make_reference(p: ProfileParams):
    """The pure core: ``Reference`` of ``p.cycle`` at ``p.rate_hz``."""
    from ibev_profiles.cycles import load_cycle
    from ibev_profiles.reference import Reference
    cyc = load_cycle(p.cycle)
    grade = None if math.isnan(p.grade_frac) else float(p.grade_frac)
    ref = Reference(cyc, p.dt_ns * 1e-9, grade=grade)
    return ref, getattr(cyc, "name", p.cycle)


class ProfileNode(IbevNode):
    """Publishes ``reference/speed`` (+ ``reference/grade``) per step and ``reference/end``.

    Parameters
    ----------
    reference : object, optional
        Injected core with ``n_steps``, ``speed_mps(k)``, ``grade_frac(k)`` (tests); default
        :func:`make_reference` of the parameters.
    cycle_name : str, optional
        Name sent in ``reference/end`` with an injected reference.
    params : ProfileParams, optional
        Use instead of declaring ROS parameters.
    """

    def __init__(self, reference: Any = None, cycle_name: Optional[str] = None,
                 params: Optional[ProfileParams] = None, **node_kwargs):
        super().__init__("profile", ProfileParams, params=params, **node_kwargs)
        p: ProfileParams = self.params
        if reference is None:
            reference, cycle_name = make_reference(p)
        self.ref = reference
        self.cycle_name = cycle_name or p.cycle
        self.n_steps = int(reference.n_steps)
        if self.n_steps < 1:
            raise ValueError(f"cycle {self.cycle_name}: n_steps={self.n_steps}, need >= 1")
        self.dt_ns = p.dt_ns
        self.last_k = -1
        self.ignored = 0  # inputs rejected (see self.inputs for topic and reason)
        # sim: steps from stamp 0; realtime: from t_0 of plant/start (the start protocol)
        self.make_input_guard(self.dt_ns, 0 if p.time_mode == "sim" else None,
                              exact=p.time_mode == "sim")
        self._armed = False
        self._ready_sub = None
        if p.time_mode == "realtime":
            self.await_start(p.ready_timeout_s, on_start=self._on_start_rt)
        self.pub_speed = self.pub(TwistStamped, contract.SPEED_REFERENCE)
        self._speed_msg = self._grade_msg = None  # refilled every step
        self.pub_grade = self.pub(Vector3Stamped, contract.GRADE_REFERENCE) if p.publish_grade \
            else None
        self.pub_end = self.pub(Header, contract.PROFILE_END)
        if p.time_mode == "sim":
            # the end is known before step 0: latched, so the plant and monitor get it
            self.pub_end.publish(convert.end_to_msg(
                contract.stamp_ns(self.n_steps - 1, self.dt_ns), self.cycle_name))
        checks = [(f"{p.expected_subscribers} subscriber(s) of {contract.SPEED_REFERENCE}",
                   matched_subs(self.pub_speed, p.expected_subscribers)),
                  (f"{p.expected_end_subscribers} subscriber(s) of {contract.PROFILE_END}",
                   matched_subs(self.pub_end, p.expected_end_subscribers))]
        if self.pub_grade is not None:
            checks.append((f"1 subscriber of {contract.GRADE_REFERENCE}",
                           matched_subs(self.pub_grade, 1)))
        self.when_ready(checks, self._arm, p.ready_timeout_s)
        self.get_logger().info(f"cycle {self.cycle_name}: {self.n_steps} steps of "
                               f"{self.dt_ns} ns, {p.time_mode} mode")

    def _arm(self) -> None:
        # subscribe to the trigger only now: the time master waits for this subscription
        self._armed = True
        if self.params.time_mode == "sim":
            self.sub_input(Clock, contract.CLOCK, self._on_clock,
                           rejected=lambda rej: self._rejected(contract.CLOCK, rej))
            return
        self.sub_input(TwistStamped, contract.VEHICLE_SPEED, self._on_speed_sample,
                       rejected=lambda rej: self._rejected(contract.VEHICLE_SPEED, rej))
        if self.inputs.origin_ns is None:
            # a time master counts the subscribers of plant/joint_states before it starts
            # (the profile answered them once): this one is that sign of readiness, its
            # samples not read, and it goes at the start
            self._ready_sub = self.sub_input(JointState, contract.JOINT_STATES,
                                             lambda _stamp, _vals: None)
        self._publish_upto(0)

    def _on_start_rt(self, _t0_ns: int) -> None:
        # the start protocol has set the origin (inputs.origin_ns) before this hook
        if self._ready_sub is not None:
            self.destroy_subscription(self._ready_sub)
            self._ready_sub = None
        self._publish_upto(0)  # before the held samples are handed on

    def _on_speed_sample(self, stamp: int, _vals: Dict[str, float]) -> None:
        """Realtime: the sample of step j is in, so step j+1 comes next: its reference now
        (and any left out before it, after a lost sample)."""
        try:
            j = self.inputs.step(contract.VEHICLE_SPEED, stamp, consumed_k=self.last_k - 1)
        except Rejected as rej:
            self._rejected(contract.VEHICLE_SPEED, rej)
            return
        self._publish_upto(j + 1)

    def _publish_upto(self, k_due: int) -> None:
        """Realtime: publish the references up to step ``k_due`` not yet out, once armed
        and started; the last one goes with ``reference/end``."""
        t0_ns = self.inputs.origin_ns  # t_0, from plant/start
        if not self._armed or t0_ns is None or self.done.done():
            return
        k_due = min(int(k_due), self.n_steps - 1)
        while self.last_k < k_due:
            k = self.last_k + 1
            stamp = t0_ns + contract.stamp_ns(k, self.dt_ns)
            self._publish(k, stamp)
            if k == self.n_steps - 1:
                self.pub_end.publish(convert.end_to_msg(stamp, self.cycle_name))
                self.finish()

    def _publish(self, k: int, stamp_ns: int) -> None:
        # one message per topic, refilled (publish serialises before it returns)
        if self.pub_grade is not None:
            self._grade_msg = convert.grade_to_msg(stamp_ns, self.ref.grade_frac(k),
                                                   out=self._grade_msg)
            self.pub_grade.publish(self._grade_msg)
        self._speed_msg = convert.speed_to_msg(stamp_ns, self.ref.speed_mps(k),
                                               out=self._speed_msg)
        self.pub_speed.publish(self._speed_msg)
        self.last_k = k

    def _rejected(self, topic: str, rej: Rejected) -> None:
        self.ignored += 1
        self.inputs.reject(topic, rej)  # counted; one warning per burst

    def _on_clock(self, t_ns: int, _vals: Dict[str, float]) -> None:
        try:
            # repeated, old, off the grid (rate_hz must match the plant's) or ahead of the
            # next step (the plant waits for this step's reference): never answer twice
            k = self.inputs.step(contract.CLOCK, t_ns, consumed_k=self.last_k,
                                 horizon_k=min(self.last_k + 1, self.n_steps - 1))
        except Rejected as rej:
            self._rejected(contract.CLOCK, rej)
            return
        self._publish(k, t_ns)
        if k == self.n_steps - 1:
            self.finish()


main = node_main(ProfileNode)

if __name__ == "__main__":
    main()
