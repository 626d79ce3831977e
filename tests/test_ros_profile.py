"""Profile node in lock-step with a test clock: one reference per step for a whole cycle."""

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
