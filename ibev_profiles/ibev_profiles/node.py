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
* ``realtime`` mode: the reference is a schedule, not an answer. From ``t_0`` of
  ``plant/start`` (the start protocol) the profile publishes the reference of step 0 at
  once and that of step k >= 1 at ``t_k - dt/2`` on its own clock (:func:`due_step`),
  stamped ``t_k = t_0 + k * dt_ns``: the controller holds it before the sample of step k
  comes, and the profile reads no sample (it subscribes to ``plant/joint_states`` only
  until the start, as the sign for the time master that it is ready), so a sample wakes
  only the nodes that need it
  (with processes, one process fewer woken inside each step: docs/ros_runtime.md). A
  driver's clock must therefore agree with the profile's to within half a period (the
  same host, or a synchronised one).

End of the cycle (``reference/end``, latched): in ``sim`` mode it is published once at start
with stamp ``t_{N-1}`` (the last step), so the plant knows before step 0 where to stop and
never publishes a step past the end; the profile node finishes after answering step N-1.
In ``realtime`` mode it is published with the last reference, stamped ``t_{N-1}``.

Input validation (:mod:`ibev_msgs_py.validate`): a clock (sim) with a bad stamp (off the
step grid, e.g. a plant at another ``rate_hz``; stale; duplicated; out of order; ahead of
the next step) is rejected, counted per topic and reason (one record on
``run/input_counts`` at the end) and logged once per burst; it answers nothing.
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
    time_mode: str = param("sim", "sim: answer clock (lock-step); realtime: publish each "
                           "step's reference half a period before its stamp (from plant/start)",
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


def due_step(now_ns: int, t0_ns: int, dt_ns: int) -> int:
    """Realtime: the newest step whose reference is due at ``now_ns``: step k is due
    half a period before its stamp ``t0_ns + k * dt_ns`` (step 0 at once, so -1 never)."""
    return max(0, (int(now_ns) - int(t0_ns) + int(dt_ns) // 2) // int(dt_ns))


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
        self.t0_ns: Optional[int] = None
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
        # sim: subscribe to the trigger only now (the plant waits for this subscription);
        # realtime: the schedule starts once the subscribers and t_0 are both there
        self._armed = True
        if self.params.time_mode == "sim":
            self.sub_input(Clock, contract.CLOCK, self._on_clock,
                           rejected=lambda rej: self._rejected(contract.CLOCK, rej))
        elif self.t0_ns is None:
            # the time master starts once it sees this subscription (its subscriber count
            # of plant/joint_states), so only after the profile is ready; the samples are
            # not read, and the subscription goes at the start
            self._ready_sub = self.sub_input(JointState, contract.JOINT_STATES,
                                             lambda _stamp, _vals: None)
        else:
            self._begin_schedule()

    def _on_start_rt(self, t0_ns: int) -> None:
        if self.t0_ns is None:
            self.t0_ns = int(t0_ns)
            if self._ready_sub is not None:
                self.destroy_subscription(self._ready_sub)
                self._ready_sub = None
            self._begin_schedule()

    def _begin_schedule(self) -> None:
        """Realtime: the reference of step 0 now, then a timer on the node's clock whose
        ticks fall half a period before each step's stamp (the first one arms it)."""
        if not self._armed or self.t0_ns is None or self.last_k >= 0:
            return
        self._publish_due()
        if self.done.done():
            return
        now = self.get_clock().now().nanoseconds
        first_ns = self.t0_ns + (due_step(now, self.t0_ns, self.dt_ns) + 1) * self.dt_ns \
            - self.dt_ns // 2
        self._phase_timer = self.create_timer(max(first_ns - now, 1_000) * 1e-9,
                                              self.guard(self._on_phase))

    def _on_phase(self) -> None:
        # rclpy has no one-shot timer: this one starts the periodic one in phase and goes
        self.destroy_timer(self._phase_timer)
        self.create_timer(self.dt_ns * 1e-9, self.guard(self._publish_due))
        self._publish_due()

    def _publish_due(self) -> None:
        """Publish every reference due by now not yet out (more than one only after a
        late tick); the last one goes with ``reference/end``."""
        if self.done.done():
            return
        k_due = min(self.n_steps - 1,
                    due_step(self.get_clock().now().nanoseconds, self.t0_ns, self.dt_ns))
        while self.last_k < k_due:
            k = self.last_k + 1
            stamp = self.t0_ns + contract.stamp_ns(k, self.dt_ns)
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
