"""Stopping a node: a signal is not a failure, and a dead reader costs the exit flush once.

* ``IbevNode.guard``: an rcl error raised because a SIGINT/SIGTERM shut the context down in
  the middle of a callback (``RCLError: Failed to publish: publisher's context is invalid``)
  is not a node failure; the same error with the context ok, and any other exception, is.
  A node process whose callback is cut short like that by SIGTERM exits 0.
* ``flush_publishers``: one deadline for all reliable publishers of a process, so a reader
  that no longer acknowledges (SIGSTOPped here, as a SIGKILLed one looks until its
  liveliness expires) delays the exit by the timeout once, not once per publisher.
"""

from __future__ import annotations

import os
import signal
import sys
import textwrap
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ibev_msgs_py import procs  # noqa: E402
from ibev_msgs_py.ros import IbevNode, flush_publishers  # noqa: E402

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def ctx(ros_context):
    return ros_context


def test_publish_cut_short_by_shutdown_is_not_a_failure(ctx):
    genuine, stopping, buggy = (IbevNode(name, context=ctx)
                                for name in ("genuine", "stopping", "buggy"))
    pub = stopping.pub(Header, "plant/energy")
    try:
        def rcl_error():
            raise RCLError("Failed to publish: a genuine rcl error")

        genuine.guard(rcl_error)()  # an rcl error with the context ok: a failure
        assert "RCLError: Failed to publish: a genuine rcl error" in genuine.failure
        assert genuine.done.done() and genuine.shutdown_errors == 0

        def signal_lands_mid_callback():
            ctx.shutdown()  # what rclpy's signal handler does from its own thread
            pub.publish(Header())  # RCLError: publisher's context is invalid

        stopping.guard(signal_lands_mid_callback)()
        assert stopping.failure is None and not stopping.done.done()
        assert stopping.shutdown_errors == 1

        def bug_during_shutdown():
            raise ZeroDivisionError("a bug stays a bug")

        buggy.guard(bug_during_shutdown)()  # the context is down, but this is no rcl error
        assert "ZeroDivisionError: a bug stays a bug" in buggy.failure
    finally:
        for n in (genuine, stopping, buggy):
            n.destroy_node()


SIGTERM_MID_PUBLISH = textwrap.dedent("""
    import os, signal, sys, time
    from std_msgs.msg import Header
    from ibev_msgs_py.ros import IbevNode, run_nodes

    class Stopping(IbevNode):
        def __init__(self):
            super().__init__("stopping")
            self.out = self.pub(Header, "plant/energy")
            self.create_timer(0.01, self.guard(self.tick))

        def tick(self):
            os.kill(os.getpid(), signal.SIGTERM)
            t_end = time.monotonic() + 20.0
            while self.context.ok() and time.monotonic() < t_end:
                time.sleep(0.001)  # the signal handler's thread shuts the context down
            print("context ok:", self.context.ok(), flush=True)
            self.out.publish(Header())  # RCLError: publisher's context is invalid

    rc = run_nodes([Stopping], args=["stopping"])
    print("rc", rc, flush=True)
    sys.exit(rc)
""")


def test_node_stopped_by_sigterm_mid_publish_exits_0(ros_env):
    res = procs.run([sys.executable, "-c", SIGTERM_MID_PUBLISH], 300.0, env=ros_env())
    assert "context ok: False" in res.stdout, res.describe()
    assert res.returncode == 0, res.describe()
    assert "rc 0" in res.stdout and "RCLError" not in res.stderr


READER = textwrap.dedent("""
    import signal, sys
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Header
    from ibev_msgs_py.ros import topic_qos
    rclpy.init()
    node = Node("reader")
    topics = sys.argv[1:]
    subs = [node.create_subscription(Header, t, lambda m: None, topic_qos(t)) for t in topics]
    while not all(s.get_publisher_count() >= 1 for s in subs):
        rclpy.spin_once(node, timeout_sec=0.05)
    print("matched", flush=True)
    signal.pause()  # the test stops it (SIGSTOP) once the writer has matched it as well
""")


def _stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "T"


def test_flush_waits_once_for_a_reader_that_stopped_acknowledging(ctx, ros_env):
    topics = ["plant/joint_states", "plant/battery", "plant/motor", "plant/energy"]
    node = IbevNode("writer", context=ctx)
    pubs = [node.pub(Header, t) for t in topics]
    reader = procs.Child([sys.executable, "-c", READER, *topics], env=ros_env(),
                         name="reader")
    try:
        # both sides matched before the reader goes silent: discovery is two-way, and a
        # reader stopped early can leave the writer without its announcement for good
        t_end = time.monotonic() + 300.0
        while not all(p.get_subscription_count() >= 1 for p in pubs) \
                or "matched" not in reader.stdout:
            assert time.monotonic() < t_end and reader.running(), \
                "reader and writer not matched\n" + reader.describe()
            time.sleep(0.01)  # polling the match counts, not waiting for an effect
        os.kill(reader.pid, signal.SIGSTOP)  # alive but silent: no acknowledgement any more
        while not _stopped(reader.pid):
            assert time.monotonic() < t_end, "reader not stopped\n" + reader.describe()
            time.sleep(0.01)
        for p in pubs:
            p.publish(Header())
        t0 = time.monotonic()
        acked = flush_publishers(node, timeout_s=2.0)
        elapsed = time.monotonic() - t0
        # one shared deadline: about 2 s for the four publishers (8 s with 2 s each); the
        # upper bound leaves a loaded machine 3 s of slack and still tells the two apart
        assert not acked
        assert 1.9 <= elapsed < 5.0, f"flush took {elapsed:.2f} s for {len(pubs)} publishers"
    finally:
        reader.stop(grace_s=0.0)  # SIGSTOPped: SIGTERM waits until SIGKILL
        node.destroy_node()
