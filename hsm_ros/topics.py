"""The topic names hsm_node reads and publishes, as relative names (namespaces and remaps
apply), and the absolute names our bags record them under. No ROS here: names only; the QoS
profiles are :mod:`hsm_ros.ros.qos`'s, the outputs' message types :mod:`hsm_ros.ros.outputs`'."""

from __future__ import annotations

from typing import Literal

#: ``<image topic>/compressed`` carries image_transport's compressed stream of ``<image topic>``.
COMPRESSED_SUFFIX = "compressed"
#: The stereo inputs, stereo_image_proc's names.
LEFT_IMAGE = "left/image_rect"
RIGHT_IMAGE = "right/image_rect"
LEFT_INFO = "left/camera_info"
RIGHT_INFO = "right/camera_info"
#: Each side's (image, camera_info) topic.
SIDES: dict[Literal["left", "right"], tuple[str, str]] = {"left": (LEFT_IMAGE, LEFT_INFO),
                                                       "right": (RIGHT_IMAGE, RIGHT_INFO)}
#: The raw images and camera infos, in the order a camera driver publishes a frame's.
INPUTS = (LEFT_IMAGE, RIGHT_IMAGE, LEFT_INFO, RIGHT_INFO)
#: Ground truth in our bags: a DisparityImage with the node's output semantics.
GROUND_TRUTH = "ground_truth/disparity"

#: hsm_node's outputs (docs/ros.md); the per-stage ones are :func:`stage_topic`'s of the first three.
DISPARITY = "disparity"
CONFIDENCE = "confidence"
POINTS = "points2"
DISPARITY_INFO = "disparity/info"
DISPARITY_IMAGE = "disparity/image"
DISPARITY_IMAGE_COLOR = "disparity/image_color"
DEPTH = "depth"
DEPTH_INFO = "depth/camera_info"
#: The refined regions alone (a DisparityImage of the frame's size, invalid outside them).
DISPARITY_ROI = "disparity/roi"
#: Regions of interest in: a list stamped with its image (geometry_msgs/PolygonStamped), or one
#: sensor_msgs/RegionOfInterest stamped on arrival.
REGIONS = "regions"
ROI = "roi"


def stage_topic(topic: str, stage: int) -> str:
    """The per-stage topic of ``topic``: ``disparity`` -> ``disparity/stage_2``."""
    return f"{topic}/stage_{stage}"


def compressed(image_topic: str) -> str:
    """The compressed stream's topic of ``image_topic``: ``left/image_rect`` -> ``left/image_rect/compressed``."""
    return f"{image_topic}/{COMPRESSED_SUFFIX}"


def absolute(topic: str) -> str:
    """``topic`` under the root namespace, as a bag records it: ``left/image_rect`` -> ``/left/image_rect``."""
    return topic if topic.startswith("/") else f"/{topic}"


#: The topics of a bag hsm_make_bag writes, by role.
BAG_TOPICS = {
    "left_image": absolute(LEFT_IMAGE),
    "right_image": absolute(RIGHT_IMAGE),
    "left_info": absolute(LEFT_INFO),
    "right_info": absolute(RIGHT_INFO),
    "ground_truth": absolute(GROUND_TRUTH),
}
#: The regions of interest a bag may carry (hsm_make_bag --regions), played to hsm_node's ``regions``.
BAG_REGIONS_TOPIC = absolute(REGIONS)
#: The image topics of a bag written with compressed images.
BAG_COMPRESSED_TOPICS = {key: compressed(BAG_TOPICS[key]) for key in ("left_image", "right_image")}

#: hsm_node's outputs as a depth bag (``hsm_process``) records them, by role; per-stage disparities
#: are :func:`stage_disparity`'s.
DEPTH_BAG_TOPICS = {
    "disparity": absolute(DISPARITY),
    "depth": absolute(DEPTH),
    "depth_info": absolute(DEPTH_INFO),
    "confidence": absolute(CONFIDENCE),
    "points": absolute(POINTS),
}


def stage_disparity(stage: int) -> str:
    """The recorded per-stage disparity topic of ``stage``: ``/disparity/stage_<k>`` (hsm_node's)."""
    return absolute(stage_topic(DISPARITY, stage))
