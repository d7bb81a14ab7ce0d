"""Synthetic driving bags with ground truth: the inputs hsm_node subscribes to, plus
``/ground_truth/disparity`` (stereo_msgs/DisparityImage, same semantics as the node's output).
The images are raw sensor_msgs/Image, or image_transport's compressed streams on
``<image topic>/compressed`` (sensor_msgs/CompressedImage) instead."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..messages import BagWriter, StereoGeometry, rosbags_messages
from ..regions import Region
from ..topics import BAG_COMPRESSED_TOPICS, BAG_REGIONS_TOPIC, BAG_TOPICS
from .frame import Frame
from .synthetic import drive, driving_route, far_vehicle_boxes

#: What ``compressed`` takes.
COMPRESSED_FORMATS = ("jpeg", "png")
BUILD = rosbags_messages()
#: Header stamp of the first frame (2023-11-14T22:13:20Z): far from zero, like a real recording.
FIRST_STAMP_NS = 1_700_000_000 * 1_000_000_000


def make_bag(
    out: str | os.PathLike[str],
    *,
    frames: int,
    width: int,
    height: int,
    max_disparity: float,
    fps: float = 10.0,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    compressed: str | None = None,
    focal_length: float | None = None,
    baseline: float | None = None,
    noise: float = 1.0,
    regions: bool = False,
) -> Path:
    """Write ``frames`` synthetic stereo frames at ``fps`` to a rosbag2 MCAP bag at ``out``; with
    ``compressed`` ("jpeg" or "png") the images go to :data:`~hsm_ros.topics.BAG_COMPRESSED_TOPICS` as
    CompressedImage (jpeg at image_transport's default quality, 95) instead of raw Images.

    The rig: ``focal_length`` (px) and ``baseline`` (m), by default
    :func:`~hsm_ros.datasets.synthetic.stereo_rig`'s for the size and ``max_disparity``; ``noise`` the
    sensor noise's standard deviation in grey levels (default 1). With ``regions``, each frame's far
    vehicles (:func:`~hsm_ros.datasets.synthetic.far_vehicle_boxes`) also go to
    :data:`~hsm_ros.topics.BAG_REGIONS_TOPIC`, stamped as the frame, as a tracker would send them."""
    if compressed is not None and compressed not in COMPRESSED_FORMATS:
        raise ValueError(f"compressed must be one of {', '.join(COMPRESSED_FORMATS)}, got '{compressed}'")
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if not noise >= 0:
        raise ValueError(f"noise must be at least 0, got {noise}")
    # The rig is resolved (and checked) before anything is written.
    route = driving_route(width=width, height=height, max_disparity=max_disparity, frames=frames, fps=fps, seed=seed,
                          focal_length=focal_length, baseline=baseline)
    scenes = drive(width=width, height=height, max_disparity=max_disparity, frames=frames, fps=fps, seed=seed,
                   noise=noise, focal_length=route.focal_length, baseline=route.baseline)
    with BagWriter(out, overwrite=overwrite) as bag:
        for index, frame in enumerate(tqdm(scenes, total=frames, desc="frames", unit="frame", disable=not progress)):
            stamp_ns = FIRST_STAMP_NS + round(index * 1e9 / fps)
            messages = _frame_messages(frame, stamp_ns, max_disparity=max_disparity, compressed=compressed)
            if regions:
                boxes = [Region(x=x, y=y, width=w, height=h)
                         for x, y, w, h in far_vehicle_boxes(route.scene, frame, z=route.z(index))]
                messages.append((BAG_REGIONS_TOPIC, BUILD.region_list(boxes, BUILD.header(stamp_ns, "camera_left"))))
            for topic, message in messages:
                bag.write(topic, message, stamp_ns)
    return Path(out)


def _frame_messages(frame: Frame, stamp_ns: int, *, max_disparity: float,
                    compressed: str | None) -> list[tuple[str, Any]]:
    """(topic, message) of one frame: camera infos, images (raw or ``compressed``), ground truth."""
    assert frame.focal_length is not None and frame.baseline is not None
    height, width = frame.ground_truth.shape
    left_header, right_header = BUILD.header(stamp_ns, "camera_left"), BUILD.header(stamp_ns, "camera_right")
    left_info, right_info = BUILD.stereo_camera_infos(width=width, height=height, header=left_header,
                                                      focal_length=frame.focal_length, baseline=frame.baseline)
    right_info.header = right_header
    geometry = StereoGeometry(frame.focal_length, frame.baseline, 0.0)
    ground_truth = BUILD.disparity_image(frame.ground_truth, geometry, left_header,
                                         max_disparity=float(max_disparity), delta_d=1.0 / 16)
    sides = (("left_image", frame.left, left_header), ("right_image", frame.right, right_header))
    if compressed is None:
        images = [(BAG_TOPICS[key], BUILD.image(pixels, encoding="rgb8", header=header))
                  for key, pixels, header in sides]
    else:
        images = [(BAG_COMPRESSED_TOPICS[key], BUILD.compressed_image(pixels, encoding="rgb8", header=header,
                                                                      format=compressed))
                  for key, pixels, header in sides]
    return [(BAG_TOPICS["left_info"], left_info), (BAG_TOPICS["right_info"], right_info), *images,
            (BAG_TOPICS["ground_truth"], ground_truth)]
