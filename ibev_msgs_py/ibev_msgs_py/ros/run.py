"""Spinning nodes: the executor, the standard ``main(args=None)``, a clean shutdown."""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Callable, Iterable, List, Optional, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from rclpy.task import Future

from ibev_msgs_py.errors import construction_error
from ibev_msgs_py.ros.node import _BUILDING, IbevNode, _context_ok, _RCLError
from ibev_msgs_py.ros.params import check_choice
from ibev_msgs_py.ros.teardown import _bounded_teardown, _teardown

#: Prefix of the one stdout line per node with its input rejections (``inputs_report``).
INPUTS_PREFIX = "IBEV_INPUTS "
#: Longest wait at exit for the acknowledgements of every reliable publisher of a process
#: (:func:`flush_publishers`): what a dead reader can cost, once.
FLUSH_TIMEOUT_S = 2.0
EXECUTORS = ("events", "single")


def make_executor(kind: Optional[str] = None, context=None):
    """``EventsExecutor`` (default; measured fastest) or ``SingleThreadedExecutor``.

    ``kind`` defaults to ``$IBEV_EXECUTOR`` or ``events``. MultiThreadedExecutor is not
    offered: it stalls the lock-step loop on this stack.
    """
    kind = kind or os.environ.get("IBEV_EXECUTOR", "events")
    check_choice("IBEV_EXECUTOR", kind, EXECUTORS)
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def default_environment() -> None:
    """LOCALHOST discovery unless the caller chose otherwise (the scripts' default)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def spin_nodes(nodes: Sequence[IbevNode], executor, timeout_s: Optional[float] = None) -> bool:
    """Spin ``nodes`` on ``executor`` until all are done (or the context shuts down).

    Returns True when every node is done, False on ``timeout_s``.
    """
    all_done = Future()

    def check(_=None):
        if all(n.done.done() for n in nodes) and not all_done.done():
            all_done.set_result(True)

    for n in nodes:
        n.done.add_done_callback(check)
    check()
    # spin in slices: EventsExecutor does not return on a signal-driven shutdown by itself
    t_end = None if timeout_s is None else time.monotonic() + float(timeout_s)
    context = nodes[0].context if nodes else None
    while not all_done.done():
        if context is not None and not context.ok():
            raise ExternalShutdownException()
        left = 0.25 if t_end is None else min(0.25, t_end - time.monotonic())
        if left <= 0:
            break
        executor.spin_until_future_complete(all_done, timeout_sec=left)
    return all_done.done()


def flush_publishers(node: Node, timeout_s: float = 2.0,
                     deadline_s: Optional[float] = None) -> bool:
    """Wait until every reliable publisher's messages are acknowledged (before exiting).

    One deadline for all publishers: ``deadline_s`` (a ``time.monotonic()`` value; share
    it between the nodes of a process) or ``timeout_s`` from now. A dead reader (a killed
    subscriber whose liveliness has not expired) holds each wait until the deadline, so
    the exit is delayed by at most ``timeout_s`` in all, not per publisher.

    Returns
    -------
    bool
        True if every reliable publisher was acknowledged in time.
    """
    from rclpy.duration import Duration
    if deadline_s is None:
        deadline_s = time.monotonic() + float(timeout_s)
    acked = True
    for pub in list(node.publishers):
        try:
            if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = max(0.0, deadline_s - time.monotonic())
            # 0 s left still checks once (returns at once if everything is acknowledged)
            acked = bool(pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))) and acked
        except Exception:  # noqa: BLE001 - the context may be shutting down
            acked = False
    return acked


def run_nodes(factories: Sequence[Callable[[], IbevNode]], args: Optional[List[str]] = None,
              executor_kind: Optional[str] = None, process: bool = False,
              final_status: Optional[Callable[[int], int]] = None,
              exit_process: bool = False) -> int:
    """Create the nodes, spin them on one executor until done, shut down cleanly.

    Parameters
    ----------
    exit_process : bool
        With ``process``: end the process with ``_exit(status)`` right after the teardown
        instead of returning (:func:`_bounded_teardown`; the node mains, which have nothing
        to do after this call).
    process : bool
        True in a node process (the console scripts): the teardown is bounded by
        :data:`TEARDOWN_TIMEOUT_S`, after which the process ends with its status anyway
        (:func:`~ibev_msgs_py.ros.teardown._exit_timer`; why: docs/ros_runtime.md).
    final_status : callable, optional
        Maps the status to the process's exit status before the teardown (the plant's
        watchdog status), so that a bounded teardown exits with it too.

    Returns
    -------
    int
        0 success (or stopped by SIGINT/SIGTERM), 1 a node failed, 2 a parameter error.
    """
    default_environment()
    rclpy.init(args=args)  # installs SIGINT and SIGTERM handlers that shut the context down
    nodes: List[IbevNode] = []
    executor = None
    stopped = False
    try:
        try:
            for factory in factories:
                _BUILDING.clear()
                nodes.append(factory())
            _BUILDING.clear()
            executor = make_executor(executor_kind)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as exc:  # noqa: BLE001 - sorted into configuration errors and bugs
            building = _BUILDING[0]() if _BUILDING else None
            _BUILDING.clear()
            message = construction_error(exc)
            if message is None:
                raise  # a bug: the traceback, exit 1
            print(f"[ibev] parameter error: {message}", file=sys.stderr)
            _teardown(nodes + ([building] if building is not None and building not in nodes
                               else []), executor)
            return 2
        for n in nodes:
            executor.add_node(n)
        spin_nodes(nodes, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        stopped = True  # a signal (at any point): stop cleanly
    except _RCLError:
        try:
            genuine = _context_ok(rclpy.get_default_context())
        except KeyboardInterrupt:
            # the SIGINT whose handler shut the context down: Python raises its
            # KeyboardInterrupt at the first call after the executor's error
            genuine = False
        if genuine:
            raise  # a genuine rcl error
        stopped = True  # the executor hit the context a signal had just shut down
    rc = 1 if any(n.failure is not None for n in nodes) else 0
    if not stopped:
        deadline = time.monotonic() + FLUSH_TIMEOUT_S  # one deadline for the whole process
        try:
            for n in nodes:
                flush_publishers(n, deadline_s=deadline)
        except KeyboardInterrupt:
            pass  # SIGINT while flushing: the nodes were done, stop now
    print_input_summaries(nodes)
    if final_status is not None:
        rc = final_status(rc)
    if process:
        _bounded_teardown(nodes, executor, rc, exit_process=exit_process)
    else:
        _teardown(nodes, executor)
    return rc


def print_input_summaries(nodes: Sequence[Node], stream=None) -> int:
    """Print one ``IBEV_INPUTS {json}`` line per node that has an input summary (flushed).

    Returns the number of lines printed. Errors of one node (e.g. a dead context) skip it.
    """
    stream = sys.stdout if stream is None else stream
    printed = 0
    for n in nodes:
        try:
            summary = n.input_summary() if hasattr(n, "input_summary") else None
            if summary is None:
                continue
            stream.write(INPUTS_PREFIX + json.dumps(summary, sort_keys=False) + "\n")
            stream.flush()
            printed += 1
        except (Exception, KeyboardInterrupt):  # noqa: BLE001 - never block the teardown
            pass
    return printed


def node_main(factory: Callable[[], IbevNode]) -> Callable[[Optional[List[str]]], None]:
    """The standard ``main(args=None)`` of a one-node process built by ``factory``."""
    def main(args: Optional[List[str]] = None) -> None:
        sys.exit(run_nodes([factory], args=args if args is not None else sys.argv,
                           process=True, exit_process=True))
    return main


def remaining_args(argv: Iterable[str]) -> List[str]:
    """Arguments before ``--ros-args`` (the node's own CLI, if any)."""
    out = []
    for a in argv:
        if a == "--ros-args":
            break
        out.append(a)
    return out
