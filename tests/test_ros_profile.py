"""Profile node: in lock-step with a test clock (sim), one reference per step for a whole
cycle; in realtime, a step ahead of a driver's samples from the start."""

import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ibev_msgs_py import contract, convert  # noqa: E402
from ibev_msgs_py.ros import IbevNode, make_executor, matched_pubs, matched_subs  # noqa: E402
from ibev_msgs_py.ros import spin_nodes  # noqa: E402

pytestmark = pytest.mark.ros


def run_to_the_end(ros_domain, build, timeout_s):
    """Spin the nodes ``build(context)`` returns, in one EventsExecutor, until each is done
    (none failed); they are destroyed and returned."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        nodes = build(ctx)
        ex = make_executor("events", context=ctx)
        for node in nodes:
            ex.add_node(node)
        assert spin_nodes(nodes, ex, timeout_s=timeout_s)
        assert [node.failure for node in nodes if node.failure] == []
        ex.shutdown()
        for node in nodes:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    return nodes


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
    clock, profile = run_to_the_end(ros_domain, lambda ctx: [
        LockstepClock(dt_ns, repeat_every=97, context=ctx),
        ProfileNode(params=ProfileParams(cycle=cycle, rate_hz=rate_hz), context=ctx)], 600.0)
    assert profile.ignored >= ref.n_steps // 97  # the duplicates were seen and dropped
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


class SampleDriver(IbevNode):
    """A driver whose clock is an hour behind the host's: publishes ``plant/start`` once the
    profile is ready, then the ``plant/vehicle_speed`` sample of step k only after the
    reference of step k came (and that sample twice at ``repeat``), and records, for each
    reference, how many samples had been sent when it arrived."""

    def __init__(self, dt_ns, repeat, **kw):
        super().__init__("test_driver", **kw)
        self.dt_ns, self.repeat = dt_ns, repeat
        self.t0_ns = None
        self.sent = 0
        self.refs = []  # (stamp, speed, samples sent before it arrived)
        self.end = None
        self.pub_start = self.pub(Header, contract.PLANT_START)
        self.pub_speed = self.pub(TwistStamped, contract.VEHICLE_SPEED)
        sub_ref = self.sub(TwistStamped, contract.SPEED_REFERENCE, self._on_ref)
        sub_end = self.sub(Header, contract.PROFILE_END, self._on_end)
        self.when_ready([("reference publisher", matched_pubs(sub_ref, 1)),
                         ("end publisher", matched_pubs(sub_end, 1)),
                         ("the profile's sample subscription", matched_subs(self.pub_speed, 1))],
                        self._start, timeout_s=300.0)

    def _start(self):
        self.t0_ns = self.get_clock().now().nanoseconds - 3600 * 10**9
        self.pub_start.publish(convert.start_to_msg(self.t0_ns))

    def _on_ref(self, msg):
        stamp, speed = convert.speed_from_msg(msg)
        self.refs.append((stamp, speed, self.sent))
        k = (stamp - self.t0_ns) // self.dt_ns
        for _ in range(2 if k == self.repeat else 1):  # a repeated sample: stale, answers nothing
            self.pub_speed.publish(convert.speed_to_msg(stamp, 1.0))
        self.sent += 1

    def _on_end(self, msg):
        self.end = convert.end_from_msg(msg)
        self.finish()


def test_realtime_profile_answers_the_speed_sample_of_step_k_with_the_reference_of_k_plus_1(
        ros_domain):
    """Realtime: the reference of step 0 at the start, that of k+1 on the sample of step k,
    never earlier, each once, stamped on the driver's grid (its clock an hour off the
    host's), the last with ``reference/end``; a repeated sample is rejected."""
    from ibev_profiles.node import ProfileNode, ProfileParams

    rate_hz, n, repeat = 100.0, 30, 7
    dt_ns = contract.dt_ns_from_rate(rate_hz)
    params = ProfileParams(rate_hz=rate_hz, time_mode="realtime", expected_subscribers=1,
                           expected_end_subscribers=1)
    drv, profile = run_to_the_end(ros_domain, lambda ctx: [
        SampleDriver(dt_ns, repeat, context=ctx),
        ProfileNode(reference=_Steps(n), cycle_name="steps", params=params, context=ctx)],
        120.0)
    assert profile.ignored == 1  # the repeated sample
    t0 = drv.t0_ns
    assert [s for s, _, _ in drv.refs] == [t0 + k * dt_ns for k in range(n)]
    assert [v for _, v, _ in drv.refs] == [0.5 * k for k in range(n)]
    assert [sent for _, _, sent in drv.refs] == list(range(n))  # k+1 only after sample k
    assert drv.end == (t0 + (n - 1) * dt_ns, "steps")
