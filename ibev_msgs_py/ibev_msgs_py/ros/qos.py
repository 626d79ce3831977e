"""Contract QoS as rclpy profiles, and matched-endpoint checks for readiness waits."""

from __future__ import annotations

from typing import Callable

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ibev_msgs_py import contract


def qos_profile(spec: contract.QosSpec) -> QoSProfile:
    """rclpy QoS of a contract :class:`~ibev_msgs_py.contract.QosSpec`."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(spec.depth),
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )


def topic_qos(name: str) -> QoSProfile:
    """QoS of contract topic ``name`` (``clock`` and unknown names get the loop QoS)."""
    row = contract.TOPICS_BY_NAME.get(name)
    return qos_profile(row.qos if row is not None else contract.LOOP_QOS)


def matched_subs(publisher, at_least: int) -> Callable[[], bool]:
    """Check: ``publisher`` has at least ``at_least`` matched subscriptions."""
    return lambda: publisher.get_subscription_count() >= at_least


def matched_pubs(subscription, at_least: int) -> Callable[[], bool]:
    """Check: ``subscription`` has at least ``at_least`` matched publishers."""
    return lambda: subscription.get_publisher_count() >= at_least
