"""Profile node: in lock-step with a test clock (sim), one reference per step for a whole
cycle; in realtime, on its own schedule from the start."""

import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ibev_msgs_py import contract, convert  # noqa: E402
from ibev_msgs_py.ros import IbevNode, make_executor, matched_pubs, matched_subs  # noqa: E402
from ibev_msgs_py.ros import spin_nodes  # noqa: E402

pytestmark = pytest.mark.ros


class LockstepClock(IbevNode):
    """Publishes clock k only after the reference of k-1 arrived; repeats some clocks."""

    def __init__(self, dt_ns, repeat_every, **kw):
        super().__init__("test_clock", **kw)
        self.dt_ns = dt_ns
        self.repeat_every = repeat_every
        self.refs = []  # (stamp, speed) in arrival order
        self.end = None
        self.pub_clock = self.pub(Clock, contract.CLOCK)
        sub_ref = self.sub(TwistStamped, contract.SPEED_REFERENCE, self._on_ref)
        self.sub(Header, contract.PROFILE_END, self._on_end)
        self.when_ready([("clock subscriber", matched_subs(self.pub_clock, 1)),
                         ("reference publisher", matched_pubs(sub_ref, 1)),
                         ("end", lambda: self.end is not None)],
                        lambda: self._tick(0), timeout_s=300.0)

    def _on_end(self, msg):
        self.end = convert.end_from_msg(msg)

    def _tick(self, k):
        self.pub_clock.publish(convert.clock_to_msg(k * self.dt_ns))

    def _on_ref(self, msg):
        stamp, speed = convert.speed_from_msg(msg)
        self.refs.append((stamp, speed))
        k = stamp // self.dt_ns
        if stamp == self.end[0]:
            self._tick(k)  # a clock after the end: must be ignored
            self.finish()
            return
        if k % self.repeat_every == 0:
            self._tick(k)  # duplicate clock of an answered step: must be ignored
        self._tick(k + 1)


@pytest.mark.parametrize("cycle,rate_hz", [("flat", 100.0)])
def test_profile_answers_each_step_exactly_once(cycle, rate_hz, ros_domain):
    from ibev_profiles.cycles import load_cycle
    from ibev_profiles.node import ProfileNode, ProfileParams
    from ibev_profiles.reference import Reference

    dt_ns = contract.dt_ns_from_rate(rate_hz)
    ref = Reference(load_cycle(cycle), dt_ns * 1e-9)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        clock = LockstepClock(dt_ns, repeat_every=97, context=ctx)
        profile = ProfileNode(params=ProfileParams(cycle=cycle, rate_hz=rate_hz), context=ctx)
        ex = make_executor("events", context=ctx)
        for n in (clock, profile):
            ex.add_node(n)
        assert spin_nodes([clock, profile], ex, timeout_s=600.0)
        assert clock.failure is None and profile.failure is None
        assert profile.ignored >= ref.n_steps // 97  # the duplicates were seen and dropped
        ex.shutdown()
        for n in (clock, profile):
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    n = ref.n_steps
    assert clock.end == ((n - 1) * dt_ns, cycle)
    stamps = [s for s, _ in clock.refs]
    assert stamps == [k * dt_ns for k in range(n)]  # none skipped, none doubled, in order
    assert [v for _, v in clock.refs] == [ref.speed_mps(k) for k in range(n)]


class _Steps:
    """An injected profile core: ``n_steps`` steps, speed 0.5 k m/s, no grade."""

    def __init__(self, n_steps):
        self.n_steps = n_steps

    def speed_mps(self, k):
        return 0.5 * k

    def grade_frac(self, k):
        return 0.0


class StartAndListen(IbevNode):
    """Publishes ``plant/start`` (t_0 ``lead_ns`` ahead, latched) once the profile's
    reference publisher is matched, and records each reference with its arrival time on
    the node's clock."""

    def __init__(self, lead_ns, **kw):
        super().__init__("test_start", **kw)
        self.lead_ns = lead_ns
        self.t0_ns = None
        self.refs = []  # (stamp, speed, arrival ns)
        self.end = None
        self.pub_start = self.pub(Header, contract.PLANT_START)
        sub_ref = self.sub(TwistStamped, contract.SPEED_REFERENCE, self._on_ref)
        sub_end = self.sub(Header, contract.PROFILE_END, self._on_end)
        self.when_ready([("reference publisher", matched_pubs(sub_ref, 1)),
                         ("end publisher", matched_pubs(sub_end, 1))],
                        self._start, timeout_s=300.0)

    def _start(self):
        self.t0_ns = self.get_clock().now().nanoseconds + self.lead_ns
        self.pub_start.publish(convert.start_to_msg(self.t0_ns))

    def _on_ref(self, msg):
        stamp, speed = convert.speed_from_msg(msg)
        self.refs.append((stamp, speed, self.get_clock().now().nanoseconds))

    def _on_end(self, msg):
        self.end = convert.end_from_msg(msg)
        self.finish()


def test_due_step_is_half_a_period_ahead_of_each_stamp():
    from ibev_profiles.node import due_step
    t0, dt = 10_000_000_000, 10_000_000
    assert due_step(t0 - 20_000_000, t0, dt) == 0  # before t_0: step 0 at once
    assert due_step(t0 + dt // 2 - 1, t0, dt) == 0
    assert due_step(t0 + dt // 2, t0, dt) == 1  # t_1 - dt/2
    assert due_step(t0 + 7 * dt + dt // 2 - 1, t0, dt) == 7
    assert due_step(t0 + 7 * dt + dt // 2, t0, dt) == 8


def test_realtime_profile_publishes_each_reference_half_a_period_before_its_stamp(ros_domain):
    """Realtime: no samples, only the start. Every step's reference comes once, in order,
    stamped on t_0's grid, never before t_k - dt/2 (the profile's timer does not run early),
    and most come before t_k; the last one comes with ``reference/end`` stamped t_{N-1}."""
    from ibev_profiles.node import ProfileNode, ProfileParams

    rate_hz, n = 20.0, 20  # dt 50 ms: a tick late by less than 25 ms is still ahead
    dt_ns = contract.dt_ns_from_rate(rate_hz)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        test = StartAndListen(lead_ns=2 * dt_ns, context=ctx)
        profile = ProfileNode(reference=_Steps(n), cycle_name="steps",
                              params=ProfileParams(rate_hz=rate_hz, time_mode="realtime"),
                              context=ctx)
        ex = make_executor("events", context=ctx)
        for node in (test, profile):
            ex.add_node(node)
        assert spin_nodes([test, profile], ex, timeout_s=120.0)
        assert test.failure is None and profile.failure is None
        ex.shutdown()
        for node in (test, profile):
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    t0 = test.t0_ns
    assert [s for s, _, _ in test.refs] == [t0 + k * dt_ns for k in range(n)]
    assert [v for _, v, _ in test.refs] == [0.5 * k for k in range(n)]
    assert test.end == (t0 + (n - 1) * dt_ns, "steps")
    ahead_ns = [t0 + k * dt_ns - got for k, (_, _, got) in enumerate(test.refs)][1:]
    assert max(ahead_ns) <= dt_ns // 2, "a reference came before t_k - dt/2"
    assert sorted(ahead_ns)[len(ahead_ns) // 2] > 0, "most references came after their stamp"
