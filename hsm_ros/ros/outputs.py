"""Everything hsm_node publishes for a frame, and the publishers behind it.

Per stage, as it finishes: ``disparity/stage_<k>`` (DisparityImage), ``confidence/stage_<k>``
and ``points2/stage_<k>``. For the frame's final stage: ``disparity`` first (what the deadline is
for), then ``disparity/info`` (which stage, bin spacing, timings: same stamp), the viewer images
``disparity/image`` and ``disparity/image_color``, ``confidence``, ``depth`` with
``depth/camera_info``, and ``points2``; where regions were refined, ``disparity/roi`` (the regions
alone). Every output except ``disparity``, ``disparity/info``, ``disparity/roi`` and the stage
disparities is computed only while it has a subscriber.
"""

from __future__ import annotations

import copy
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, RegionOfInterest
from stereo_msgs.msg import DisparityImage

from ..evaluation.visualize import colorize_disparity
from ..inference.matcher import MatchResult
from ..messages import depth
from ..model import STAGES
from ..regions import Region
from ..serving.frames import FrameContext
from ..serving.settings import NodeSettings
from ..topics import (
    CONFIDENCE,
    DEPTH,
    DEPTH_INFO,
    DISPARITY,
    DISPARITY_IMAGE,
    DISPARITY_IMAGE_COLOR,
    DISPARITY_INFO,
    DISPARITY_ROI,
    POINTS,
    stage_topic,
)
from .convert import array_to_image, disparity_message, float_image, point_cloud
from .qos import output_qos

#: Every topic hsm_node publishes (relative names) and its message type.
OUTPUT_TYPES: dict[str, type] = {
    DISPARITY: DisparityImage,
    DISPARITY_INFO: DiagnosticArray,
    DISPARITY_IMAGE: Image,
    DISPARITY_IMAGE_COLOR: Image,
    CONFIDENCE: Image,
    DEPTH: Image,
    DEPTH_INFO: CameraInfo,
    POINTS: PointCloud2,
    DISPARITY_ROI: DisparityImage,
    **{stage_topic(DISPARITY, stage): DisparityImage for stage in STAGES[1:]},
    **{stage_topic(CONFIDENCE, stage): Image for stage in STAGES[1:]},
    **{stage_topic(POINTS, stage): PointCloud2 for stage in STAGES[1:]},
}

#: The parameter that switches each optional output on; the others are always published.
OUTPUT_SWITCHES: dict[str, str] = {
    DISPARITY_IMAGE: "publish_disparity_image",
    DISPARITY_IMAGE_COLOR: "publish_disparity_image",
    CONFIDENCE: "publish_confidence",
    DEPTH: "publish_depth",
    DEPTH_INFO: "publish_depth",
    POINTS: "publish_points",
    **{stage_topic(DISPARITY, stage): "publish_stages" for stage in STAGES[1:]},
    **{stage_topic(CONFIDENCE, stage): "publish_confidence" for stage in STAGES[1:]},
    **{stage_topic(POINTS, stage): "publish_stage_points" for stage in STAGES[1:]},
}


def published(topic: str, settings: NodeSettings) -> bool:
    """Whether ``settings`` publish ``topic`` (relative name): its switch is on and, for a stage
    topic, the stage is computed (up to ``max_stage``)."""
    stage = topic.rsplit("/stage_", 1)[1] if "/stage_" in topic else None
    switch = OUTPUT_SWITCHES.get(topic)
    return (switch is None or getattr(settings, switch)) and (stage is None or int(stage) <= settings.max_stage)


class Outputs:
    """The publishers of one active node: one per topic of :data:`OUTPUT_TYPES`, with QoS from
    :func:`~hsm_ros.ros.qos.output_qos` and the node's ``qos_overrides`` parameters. Which outputs a frame gets
    is the frame's settings' choice (``publish_*``), so those can change at runtime."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._publishers = {  # output_qos() per publisher: rclpy applies overrides to the profile in place
            topic: node.create_publisher(kind, topic, output_qos(),
                                         qos_overriding_options=QoSOverridingOptions.with_default_policies())
            for topic, kind in OUTPUT_TYPES.items()
        }

    def topics(self, settings: NodeSettings) -> list[str]:
        """The fully qualified names of the topics ``settings`` publish (:func:`published`)."""
        return [publisher.topic_name for topic, publisher in self._publishers.items() if published(topic, settings)]

    def _subscribed(self, topic: str, settings: NodeSettings) -> Any:
        """The publisher of ``topic`` if its switch is on and someone subscribes to it, else None."""
        publisher = self._publishers[topic]
        return publisher if getattr(settings, OUTPUT_SWITCHES[topic]) and publisher.get_subscription_count() > 0 \
            else None

    def publish_disparity(self, result: MatchResult, frame: FrameContext, settings: NodeSettings, *,
                          final: bool) -> DisparityImage:
        """A stage's DisparityImage: on ``disparity`` first when it is the frame's answer (what the
        deadline is for), then on ``disparity/stage_<k>``. Returns the message."""
        message = disparity_message(result, frame.geometry, frame.header)
        if final:
            self._publishers[DISPARITY].publish(message)
        if settings.publish_stages:
            self._publishers[stage_topic(DISPARITY, result.stage)].publish(message)
        return message

    def publish_stage_extras(self, result: MatchResult, frame: FrameContext, settings: NodeSettings) -> None:
        """``confidence/stage_<k>`` and ``points2/stage_<k>``, for their subscribers."""
        publisher = self._subscribed(stage_topic(CONFIDENCE, result.stage), settings)
        if publisher is not None:
            publisher.publish(float_image(result.confidence, frame.header))
        publisher = self._subscribed(stage_topic(POINTS, result.stage), settings)
        if publisher is not None:
            publisher.publish(self._points(result, frame, settings))

    def publish_companions(self, result: MatchResult, frame: FrameContext, message: DisparityImage,
                           info: dict[str, str], settings: NodeSettings) -> None:
        """What accompanies the frame's answer, after it (same header): ``disparity/info``, the
        viewer images, ``confidence``, ``depth`` with its camera info, ``points2``."""
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"{self._node.get_fully_qualified_name()}: disparity",
                                  message=f"stage {result.stage}",
                                  values=[KeyValue(key=key, value=value) for key, value in info.items()])
        self._publishers[DISPARITY_INFO].publish(DiagnosticArray(header=frame.header, status=[status]))
        publisher = self._subscribed(DISPARITY_IMAGE, settings)
        if publisher is not None:
            publisher.publish(message.image)
        publisher = self._subscribed(DISPARITY_IMAGE_COLOR, settings)
        if publisher is not None:
            colour = colorize_disparity(result.disparity, result.max_disparity)[:, :, ::-1]
            publisher.publish(array_to_image(colour, encoding="rgb8", header=frame.header))
        publisher = self._subscribed(CONFIDENCE, settings)
        if publisher is not None:
            publisher.publish(float_image(result.confidence, frame.header))
        publisher = self._subscribed(DEPTH, settings)
        if publisher is not None:
            publisher.publish(float_image(depth(result, frame.geometry, min_disparity=settings.depth_min_disparity),
                                          frame.header))
            info_message = copy.copy(frame.left_info)
            info_message.header = frame.header  # depth_image_proc pairs depth and info by stamp
            self._publishers[DEPTH_INFO].publish(info_message)
        publisher = self._subscribed(POINTS, settings)
        if publisher is not None:
            publisher.publish(self._points(result, frame, settings))

    def publish_regions(self, result: MatchResult, window: Region, frame: FrameContext) -> None:
        """``disparity/roi``: the refined regions alone (``result``, invalid outside them), its
        ``valid_window`` the box around them."""
        message = disparity_message(result, frame.geometry, frame.header)
        message.valid_window = RegionOfInterest(x_offset=window.x, y_offset=window.y, width=window.width,
                                                height=window.height)
        self._publishers[DISPARITY_ROI].publish(message)

    @staticmethod
    def _points(result: MatchResult, frame: FrameContext, settings: NodeSettings) -> PointCloud2:
        return point_cloud(result.disparity, frame.left_info, frame.right_info, colour=frame.left_rgb,
                           header=frame.header, min_disparity=settings.depth_min_disparity)

    def destroy(self) -> None:
        for publisher in self._publishers.values():
            self._node.destroy_publisher(publisher)
        self._publishers.clear()
