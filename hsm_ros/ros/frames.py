"""One frame on the worker, around the anytime controller: the pair decoded and checked
(:func:`decode`), its stages published as they come (:class:`FramePublisher`) and the frame's
account on ``disparity/info`` (:func:`frame_info`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from stereo_msgs.msg import DisparityImage

from ..anytime import FrameRecord
from ..matcher import MatchResult, as_rgb
from ..messages import InputError, camera_info_warnings, decode_image, stereo_geometry
from .outputs import FrameContext, Outputs
from .pairing import Frame
from .parameters import NodeSettings


def decode(frame: Frame, settings: NodeSettings, *,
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


class FramePublisher:
    """A frame's stages onto the node's outputs (the controller's
    :class:`~hsm_ros.anytime.StagePublisher`): each stage's disparity, then its extra topics;
    ``stage_done(stage)`` is told after each published stage. ``answer`` is the frame's
    ``disparity`` message once published."""

    def __init__(self, outputs: Outputs, context: FrameContext, settings: NodeSettings, *,
                 stage_done: Callable[[int], None]) -> None:
        self._outputs = outputs
        self._context = context
        self._settings = settings
        self._stage_done = stage_done
        self.answer: DisparityImage | None = None

    def publish(self, result: MatchResult, *, final: bool) -> None:
        message = self._outputs.publish_disparity(result, self._context, self._settings, final=final)
        if final:
            self.answer = message

    def follow_up(self, result: MatchResult) -> None:
        self._stage_done(result.stage)
        self._outputs.publish_stage_extras(result, self._context, self._settings)


def frame_info(record: FrameRecord[MatchResult], *, arrival_s: float, times: Mapping[str, float],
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
