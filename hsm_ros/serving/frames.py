"""One frame's data on the way through the server, free of ROS types: the pair decoded and
checked (:func:`decode`), what its outputs share (:class:`FrameContext`) and its account
(:func:`frame_info`, the node's ``disparity/info``). Messages are rclpy's or rosbags' alike."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..anytime import FrameRecord
from ..messages import InputError, StereoGeometry, as_rgb, camera_info_warnings, decode_image, stereo_geometry
from ..messages.pairing import InputPair
from .settings import NodeSettings


@dataclass(frozen=True)
class FrameContext:
    """What every output of one frame shares: the left image's header (stamp and optical frame),
    the pair's camera infos and geometry, and the left image as uint8 RGB ``(H, W, 3)`` (point
    colours)."""

    header: Any
    left_info: Any
    right_info: Any
    geometry: StereoGeometry
    left_rgb: np.ndarray


def decode(frame: InputPair[Any, Any], settings: NodeSettings, *,
           warn: Callable[[str], None]) -> tuple[np.ndarray, np.ndarray, FrameContext]:
    """The pair as uint8 RGB arrays and what its outputs share; InputError (with a ``reason``)
    for a pair that cannot be matched. ``warn`` is told what is odd about the camera infos."""
    left, left_order = decode_image(frame.left, max_pixels=settings.max_image_pixels)
    right, right_order = decode_image(frame.right, max_pixels=settings.max_image_pixels)
    if left.shape[:2] != right.shape[:2]:
        raise InputError(
            f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size",
            reason="image size")
    left, right = as_rgb(left, left_order, "left"), as_rgb(right, right_order, "right")
    header = frame.left.header
    geometry = stereo_geometry(frame.left_info, frame.right_info, image_size=(left.shape[1], left.shape[0]))
    for warning in camera_info_warnings(frame.left_info, frame_id=header.frame_id):
        warn(warning)
    context = FrameContext(header=header, left_info=frame.left_info, right_info=frame.right_info,
                           geometry=geometry, left_rgb=left)
    return left, right, context


def frame_info(record: FrameRecord[Any], *, arrival_s: float, times: Mapping[str, float],
               plan: str) -> dict[str, str]:
    """``disparity/info``'s values for a frame answered as ``record`` says. Timings on
    time.monotonic() (CLOCK_MONOTONIC: one line for every process on the machine), as ms from
    the pair's arrival (``times``: name -> when, the controller's stage and publish times added),
    so that a subscriber can split its latency into transport, queueing, compute and publishing."""
    result = record.answer
    timeline = {**times, **{f"stage {stage} ms": at for stage, at in record.stage_s.items()},
                "disparity published ms": record.published_s}
    return {
        "stage": str(result.stage),
        "bin spacing px": f"{result.bin_spacing:g}",
        "searched range px": f"{result.max_disparity:g}",
        "deadline missed": str(record.missed_deadline).lower(),
        "skipped stage": str(record.skipped_stage or ""),
        "margin ms": f"{record.margin_s * 1e3:.1f}",
        "input scale": f"{record.scale:g}",
        "plan": plan,
        "arrival monotonic s": f"{arrival_s:.6f}",
        **{name: f"{(at - arrival_s) * 1e3:.2f}" for name, at in timeline.items()},
    }
