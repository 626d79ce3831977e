"""The shared node helper: parameters from dataclasses, readiness, exit codes, signals."""

import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402

from ibev_msgs_py.ros import (IbevNode, param, qos_profile, topic_qos,  # noqa: E402
                              validate_fields)
from ibev_msgs_py import contract, procs  # noqa: E402

pytestmark = pytest.mark.ros
BIN = Path(sys.executable).parent


@dataclass(frozen=True)
class DemoParams:
    rate_hz: float = param(100.0, "rate (Hz)", lo=1.0, hi=10000.0, read_only=True)
    kind: str = param("a", "kind", choices=("a", "b"), read_only=True)
    count: int = param(2, "count", lo=0, hi=10)
    flag: bool = param(False, "flag")

    def __post_init__(self):
        validate_fields(self)


@pytest.fixture
def ctx(ros_context):
    return ros_context


def make(ctx, **overrides):
    ov = [Parameter(k, value=v) for k, v in overrides.items()]
    return IbevNode("demo", DemoParams, context=ctx, parameter_overrides=ov)


def test_parameters_become_the_frozen_dataclass_with_descriptors(ctx):
    node = make(ctx, rate_hz=50, kind="b", count=3, flag=True)
    try:
        assert node.params == DemoParams(rate_hz=50.0, kind="b", count=3, flag=True)
        desc = node.describe_parameter("rate_hz")
        assert desc.read_only and desc.floating_point_range[0].to_value == 10000.0
        assert "one of: a, b" in node.describe_parameter("kind").additional_constraints
        assert not node.set_parameters([Parameter("rate_hz", value=20.0)])[0].successful
    finally:
        node.destroy_node()


@pytest.mark.parametrize("overrides,match", [
    ({"kind": "c"}, "kind: 'c' is not accepted; accepted: a, b"),
    ({"rate_hz": 0.5}, "rate_hz"),
    ({"count": 11}, "count"),
])
def test_bad_parameters_name_the_field_and_the_accepted_values(ctx, overrides, match):
    with pytest.raises(ValueError, match=match):
        make(ctx, **overrides)


def test_qos_follows_the_contract():
    end = topic_qos(contract.PROFILE_END)
    assert end.durability.name == "TRANSIENT_LOCAL" and end.depth == 1
    loop = qos_profile(contract.LOOP_QOS)
    assert loop.reliability.name == "RELIABLE" and loop.depth == 100


def test_readiness_timeout_fails_loudly(ctx):
    from ibev_msgs_py.ros import make_executor, spin_nodes
    node = IbevNode("waiter", context=ctx)
    node.when_ready([("a thing that never comes", lambda: False)], lambda: None,
                    timeout_s=0.2)
    ex = make_executor("events", context=ctx)
    ex.add_node(node)
    assert spin_nodes([node], ex, timeout_s=120.0)
    assert "not ready after 0.2 s: waiting for a thing that never comes" in node.failure
    ex.shutdown()
    node.destroy_node()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_node_process_stops_cleanly_on_signal(sig, ros_env):
    # a profile that waits for a subscriber that never comes, until the signal
    node = procs.Child([BIN / "profile", "--ros-args", "-p", "expected_subscribers:=5",
                        "-p", "ready_timeout_s:=600.0"], env=ros_env(PYTHONUNBUFFERED=1),
                       name="profile", merge_stderr=True)
    try:
        deadline = time.monotonic() + 300.0
        while "cycle flat" not in node.stdout:  # the node logs its cycle once constructed
            assert time.monotonic() < deadline and node.running(), node.describe()
            time.sleep(0.01)
        node.signal(sig)
        assert node.wait(120.0) == 0, node.describe()
    finally:
        node.stop()


def test_parameter_error_exits_2_with_the_message(ros_env):
    res = procs.run([BIN / "plant", "--ros-args", "-p", "time_mode:=fast"], 300.0,
                    env=ros_env())
    assert res.returncode == 2, res.describe()
    assert "time_mode: 'fast' is not accepted; accepted: sim, realtime" in res.stderr


@pytest.mark.parametrize("node", ["plant", "estimator", "energy_monitor"])
def test_use_sim_time_is_refused_at_start_not_a_silent_hang(ros_env, node, tmp_path):
    """With ROS time and nobody publishing /clock, every ROS timer would stand still; the
    nodes refuse it at once (exit 2, the parameter named)."""
    t0 = time.monotonic()
    res = procs.run([BIN / node, "--ros-args", "-p", "use_sim_time:=true",
                     "-p", f"run_dir:={tmp_path}"], 300.0, env=ros_env())
    assert res.returncode == 2, res.describe()
    assert "use_sim_time: true is not accepted; accepted: false" in res.stderr
    assert time.monotonic() - t0 < 120.0  # a process start on a busy machine, not a timeout


def test_input_subscription_checks_the_bytes_and_falls_back_to_rclpy(ctx):
    """``IbevNode.sub_input``: the callback gets ``validate.decode``'s ``(stamp_ns,
    values)``, read from the bytes or, for bytes the fast reader declines, from rclpy's
    message; a rejected message is counted and never reaches the callback."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from ibev_msgs_py import validate

    node = IbevNode("reader", context=ctx)
    try:
        node.make_input_guard(10_000_000)
        got = []
        sub = node.sub_input(JointState, contract.JOINT_STATES, lambda *a: got.append(a))
        msg = JointState(name=["motor", "wheel"], position=[1.5, math.nan],
                         velocity=[2.0, 3.0])
        msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
        raw = serialize_message(msg)
        sub.callback(raw)
        sub.callback(raw + bytes(16))  # more tail than Fast-CDR leaves: declined, rclpy reads it
        ref = validate.decode(contract.JOINT_STATES, msg)
        assert len(got) == 2
        for stamp, vals in got:
            assert stamp == ref[0] == 12 * 10 ** 9 + 345
            assert list(vals) == list(ref[1]) and vals["motor_omega_radps"] == 2.0
            assert vals["motor_angle_rad"] == 1.5 and math.isnan(vals["wheel_angle_rad"])
        msg.velocity = [math.nan, 3.0]  # the motor speed is the measured output: required
        sub.callback(serialize_message(msg))
        sub.callback(serialize_message(msg) + bytes(16))
        assert len(got) == 2
        assert node.inputs.counts() == {contract.JOINT_STATES: {"nonfinite": 2}}
    finally:
        node.destroy_node()


@pytest.mark.parametrize("hang", [True, False])
def test_exit_timer_ends_a_process_stuck_holding_the_gil(hang):
    """The bounded teardown's timer: ``_exit(status)`` from a native thread while the main
    thread is blocked in C holding the GIL (as in the Fast DDS participant deadlock), and
    nothing once disarmed."""
    script = (
        "import ctypes, sys, time\n"
        "from ibev_msgs_py.ros.teardown import _exit_timer\n"
        "disarm = _exit_timer(7, 0.3)\n"
        "assert disarm is not None\n"
        f"if {hang}:\n"
        "    ctypes.PyDLL(None).pause()  # blocks, GIL held\n"
        "disarm()\n"
        "time.sleep(0.6)\n"
        "sys.exit(0)\n")
    proc = procs.run([sys.executable, "-c", script], 300.0)
    assert proc.returncode == (7 if hang else 0), proc.describe()


def test_a_sigint_raised_while_the_executor_error_is_handled_still_stops_cleanly(
        monkeypatch, ros_env):
    """SIGINT: rclpy's handler shuts the context down (the executor raises an RCLError) and
    Python raises the KeyboardInterrupt at its next call, here inside the handler of that
    error (seen under load: a profile exited -2 with a traceback). Still a clean stop."""
    from ibev_msgs_py.ros import run as run_mod
    monkeypatch.setenv("ROS_DOMAIN_ID", ros_env()["ROS_DOMAIN_ID"])

    armed, raised = [], []

    def spin_hit_by_sigint(nodes, executor, timeout_s=None):
        rclpy.shutdown()  # what the signal handler does
        armed.append(True)
        raise run_mod._RCLError("failed to initialize wait set: the given context is not "
                                "valid")

    real = rclpy.get_default_context

    def default_context(*args, **kwargs):
        if armed and not raised:
            raised.append(True)
            raise KeyboardInterrupt  # the signal's Python side, delivered late
        return real(*args, **kwargs)

    monkeypatch.setattr(run_mod, "spin_nodes", spin_hit_by_sigint)
    monkeypatch.setattr(run_mod.rclpy, "get_default_context", default_context)
    try:
        rc = run_mod.run_nodes([lambda: IbevNode("stopped_by_sigint")], args=["x"])
    except KeyboardInterrupt:
        pytest.fail("the late KeyboardInterrupt escaped run_nodes (a traceback, exit -2)")
    assert rc == 0 and raised
