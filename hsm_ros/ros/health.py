"""Why an input topic delivers nothing (:func:`input_problem`), from rclpy's endpoint
information; the node's counters are ROS-free (:mod:`hsm_ros.serving.statistics`)."""

from __future__ import annotations

from collections.abc import Sequence

from rclpy.qos import QoSCompatibility, QoSProfile, qos_check_compatible
from rclpy.topic_endpoint_info import TopicEndpointInfo


def input_problem(topic: str, subscription_qos: QoSProfile, publishers: Sequence[TopicEndpointInfo],
                  *, relative_name: str, same_name_elsewhere: Sequence[str] = (),
                  other_transport: tuple[str, str] | None = None) -> str | None:
    """Why ``topic`` (fully qualified; the node subscribed to ``relative_name``) delivers nothing
    to a subscription with ``subscription_qos``, or None when a compatible publisher exists.
    ``same_name_elsewhere`` lists topics in the graph that end in the same relative name (e.g.
    ``/left/image_rect`` for ``/stereo/left/image_rect``), named as the likely remap;
    ``other_transport`` is ``(topic, image_transport value)`` where the same images are published
    in the other transport (``/left/image_rect/compressed`` beside ``/left/image_rect``)."""
    if not publishers:
        hint = ""
        if other_transport is not None:
            other_topic, transport = other_transport
            hint = f"; {other_topic} has publishers: start the node with -p image_transport:={transport}"
        elif same_name_elsewhere:
            hint = (f"; {', '.join(same_name_elsewhere)} has publishers: remap (-r {relative_name}:="
                    f"{same_name_elsewhere[0]}) or start the node in that namespace")
        return f"no publisher on {topic}{hint}"
    reasons = []
    for publisher in publishers:
        compatibility, reason = qos_check_compatible(publisher.qos_profile, subscription_qos)
        if compatibility == QoSCompatibility.ERROR:
            reasons.append(f"{publisher.node_namespace.rstrip('/')}/{publisher.node_name}: {reason}")
    if len(reasons) == len(publishers):
        return (f"every publisher on {topic} has a QoS incompatible with this node's subscription "
                f"({'; '.join(reasons)}): set qos_overrides.{topic}.subscription.reliability to match")
    return None
