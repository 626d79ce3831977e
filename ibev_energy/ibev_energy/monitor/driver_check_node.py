"""The live side of ``ibev-check-driver --listen S``: listen to a driver for S seconds (rclpy).

S seconds of samples from the first message heard (discovery and matching take their own,
load-dependent time: measured up to 2 s on the loaded test machine), waiting at most S
seconds for a first one, so the listen ends after at most 2 S (+ at most ``DRAIN_S``).

Thin: one raw subscription per watched contract topic (the bytes go to
:class:`ibev_energy.monitor.driver_check.DriverCheck`, which deserializes and checks each message
once), the graph polled for the publishers' offered QoS (``get_publishers_info_by_topic``)
and the driver's subscriptions (``control/command``, ``reference/end``). It never waits
longer than the listen time; Ctrl-C (or SIGTERM) ends the listen early and the report of
what was heard is returned marked ``interrupted``.
"""

from __future__ import annotations

import importlib
import signal
import time
from typing import Any, Dict, Optional

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ibev_energy.monitor import bag as bagio
from ibev_energy.monitor.driver_check import (SUBSCRIBED_TOPICS, CheckConfig, DriverCheck,
                                              Endpoint, DRIVER_TOPICS, OPTIONAL_TOPICS,
                                              SIM_ONLY_TOPICS, START_TOPIC)
from ibev_msgs_py import contract
from ibev_msgs_py.ros import default_environment

#: The checker's own subscriptions: reliable (as the nodes'), deep enough that a slow
#: check never drops a sample it should judge.
LISTEN_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
START_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Longest time spent after the listen taking what arrived within it (s).
DRAIN_S = 2.0
#: How often the graph is polled for endpoints (s).
GRAPH_PERIOD_S = 0.25
NODE_NAME = "ibev_check_driver"


def message_class(msgtype: str):
    """The rosidl class of ``pkg/msg/Type``."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def endpoint(info) -> Endpoint:
    """:class:`Endpoint` of an rclpy ``TopicEndpointInfo``."""
    q = info.qos_profile
    rel = {ReliabilityPolicy.RELIABLE: "reliable",
           ReliabilityPolicy.BEST_EFFORT: "best_effort"}.get(q.reliability, "unknown")
    dur = {DurabilityPolicy.VOLATILE: "volatile",
           DurabilityPolicy.TRANSIENT_LOCAL: "transient_local"}.get(q.durability, "unknown")
    # discovery does not carry the history: depth 0 / history unknown = not announced
    depth = int(q.depth) if q.history == HistoryPolicy.KEEP_LAST and q.depth > 0 else None
    ns = info.node_namespace.rstrip("/")
    return Endpoint(node=f"{ns}/{info.node_name}", msgtype=info.topic_type,
                    reliability=rel, durability=dur, depth=depth)


class _Stop(Exception):
    """SIGTERM during the listen."""


class Listener:
    """Listen to the driver topics of ``namespace`` on the current ROS domain.

    Use :meth:`run`, then :meth:`close` (the caller prints the report in between, so a
    slow DDS teardown cannot hold it back).
    """

    def __init__(self, cfg: CheckConfig, namespace: str = "/"):
        default_environment()
        self.cfg = cfg
        self.namespace = namespace
        self.check = DriverCheck(cfg)
        self.context = rclpy.Context()
        # own signal handling: Ctrl-C ends the listen, not the process
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(NODE_NAME, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.taken = 0  # messages checked
        self.calls = 0  # callbacks run (checked or too late)
        self.first_after_s: Optional[float] = None
        self._t_end_ns: Optional[int] = None
        self.watched = DRIVER_TOPICS + OPTIONAL_TOPICS + SIM_ONLY_TOPICS + (START_TOPIC,)
        self.names = {t: bagio.resolve(namespace, t) for t in self.watched + SUBSCRIBED_TOPICS}
        self._pubs: Dict[str, Dict[bytes, Endpoint]] = {t: {} for t in self.watched}
        self._subs: Dict[str, Dict[bytes, Endpoint]] = {t: {} for t in SUBSCRIBED_TOPICS}
        for topic in self.watched:
            msgtype = contract.topic(topic).msg_type
            # plant/start is latched: transient local, so a driver started first is heard
            qos = START_QOS if topic == START_TOPIC else LISTEN_QOS
            self.node.create_subscription(message_class(msgtype), self.names[topic],
                                          self._on(topic, msgtype), qos, raw=True)

    def _on(self, topic: str, msgtype: str):
        feed = self.check.feed

        def on_raw(data, info) -> None:
            # the middleware's times: the publisher's send time and the reception; the
            # executor's take time would add the checker's own scheduling
            self.calls += 1
            info = info if isinstance(info, dict) else {}
            recv = info.get("received_timestamp") or time.time_ns()
            sent = info.get("source_timestamp") or None
            if self._t_end_ns is not None and recv > self._t_end_ns:
                return  # arrived after the listen time (taken while draining)
            self.taken += 1
            feed(topic, msgtype, int(recv), data, sent_ns=None if sent is None else int(sent))
        return on_raw

    def _poll_graph(self) -> None:
        # keyed by the endpoint's GID, newest view wins: discovery may name an endpoint's
        # node only later (_NODE_NAME_UNKNOWN_ first; seen here)
        me = f"/{NODE_NAME}"
        for topic in self.watched:
            for info in self.node.get_publishers_info_by_topic(self.names[topic]):
                self._pubs[topic][bytes(info.endpoint_gid)] = endpoint(info)
        for topic in SUBSCRIBED_TOPICS:
            for info in self.node.get_subscriptions_info_by_topic(self.names[topic]):
                e = endpoint(info)
                if e.node != me:
                    self._subs[topic][bytes(info.endpoint_gid)] = e

    def run(self, seconds: float) -> Dict[str, Any]:
        """Listen ``seconds`` from the first message heard, waiting at most ``seconds``
        for one (no driver: the report after ``seconds``); Ctrl-C / SIGTERM end it early.

        Returns
        -------
        dict
            The checker's report; ``listened_s`` is the whole time, discovery included,
            ``first_message_after_s`` when the first message came.
        """
        def on_term(signum, frame):
            raise _Stop()

        old_term = signal.signal(signal.SIGTERM, on_term)
        t0 = time.monotonic()
        t_end = t0 + float(seconds)
        next_poll = t0
        interrupted = False
        heard = False
        try:
            while True:
                now = time.monotonic()
                if now >= next_poll:
                    self._poll_graph()
                    next_poll = now + GRAPH_PERIOD_S
                if not heard and self.taken:
                    # S seconds of samples, from the first: discovery takes its own time
                    heard = True
                    self.first_after_s = now - t0
                    t_end = now + float(seconds)
                if now >= t_end:
                    break
                self.executor.spin_once(timeout_sec=min(0.05, t_end - now))
            # what arrived within the listen time but is not taken yet (a busy checker
            # lags): take it, for at most DRAIN_S
            self._t_end_ns = time.time_ns()
            drain_end = time.monotonic() + DRAIN_S
            while time.monotonic() < drain_end:
                before = self.calls
                self.executor.spin_once(timeout_sec=0.01)
                if self.calls == before:
                    break
        except (KeyboardInterrupt, _Stop):
            interrupted = True
        finally:
            signal.signal(signal.SIGTERM, old_term)
        listened = time.monotonic() - t0
        for topic, eps in self._pubs.items():
            self.check.publishers(topic, list(eps.values()))
        for topic, eps in self._subs.items():
            self.check.subscribers(topic, list(eps.values()))
        self._hints()
        extra = {"namespace": self.namespace}
        if self.first_after_s is not None:
            extra["first_message_after_s"] = round(self.first_after_s, 3)
        return self.check.report(listened_s=listened, interrupted=interrupted, extra=extra)

    def _hints(self) -> None:
        """Where a topic nobody publishes here is published in another namespace."""
        try:
            graph = self.node.get_topic_names_and_types()
        except Exception:  # noqa: BLE001 - a hint only
            return
        for topic in self.watched:
            if self._pubs[topic]:
                continue
            other = [name for name, _ in graph
                     if name != self.names[topic] and name.endswith("/" + topic)]
            if other:
                self.check.elsewhere(topic, sorted(other))

    def close(self) -> None:
        """Destroy the node and shut this context down (tolerant of a dead context)."""
        for step in (self.executor.shutdown, self.node.destroy_node,
                     lambda: rclpy.try_shutdown(context=self.context)):
            try:
                step()
            except Exception:  # noqa: BLE001 - tearing down
                pass


def listen(cfg: CheckConfig, seconds: float, namespace: str = "/") -> Dict[str, Any]:
    """:meth:`Listener.run` then :meth:`Listener.close`."""
    lst = Listener(cfg, namespace)
    try:
        return lst.run(seconds)
    finally:
        lst.close()
