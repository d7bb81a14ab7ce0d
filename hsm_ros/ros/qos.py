"""The QoS profiles of hsm_node's topics and of the tools that feed it. Each call makes a new
profile: rclpy applies a topic's ``qos_overrides`` parameters to the profile object in place."""

from __future__ import annotations

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy


def input_qos(depth: int) -> QoSProfile:
    """hsm_node's subscriptions: best effort (they receive from reliable and best-effort
    publishers alike), keep last ``depth``; overridable through the standard
    ``qos_overrides.<topic>.subscription.<policy>`` parameters."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


def output_qos() -> QoSProfile:
    """hsm_node's publishers: reliable, keep last 1 (a subscriber wants the newest depth, not a
    backlog); overridable through the standard ``qos_overrides.<topic>.publisher.<policy>`` parameters."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)


def player_qos() -> QoSProfile:
    """What feeds hsm_node and listens to it (hsm_replay, the test and benchmark client): reliable,
    keep last 10, so that best-effort and reliable subscribers both get every message, as
    ``ros2 bag play`` publishes."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
