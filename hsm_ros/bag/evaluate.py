"""A bag's frames with ground truth; the scoring itself is :mod:`hsm_ros.evaluation.report` (a bag
is one of its datasets)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..ros.convert import image_to_array, stereo_geometry
from .io import BagReader
from .make import TOPICS, ground_truth_disparity


@dataclass(frozen=True)
class EvaluationFrame:
    stamp_ns: int
    left: np.ndarray
    right: np.ndarray
    channel_order: str
    ground_truth: np.ndarray  # raw disparity x_left - x_right (principal-point offset added back), NaN invalid
    focal_length: float
    baseline: float


def evaluation_frames(path: str | os.PathLike[str], *, max_frames: int | None = None) -> Iterator[EvaluationFrame]:
    """Frames of a bag that has both images, both camera infos and ground truth for a stamp."""
    reader = BagReader(path)
    pending: dict[int, dict[str, Any]] = {}
    infos: dict[str, Any] = {}
    produced = 0
    wanted = {TOPICS["left_image"]: "left", TOPICS["right_image"]: "right", TOPICS["ground_truth"]: "truth"}
    for message in reader.messages([*wanted, TOPICS["left_info"], TOPICS["right_info"]]):
        decoded = message.decode()
        if message.topic in (TOPICS["left_info"], TOPICS["right_info"]):
            infos["left" if message.topic == TOPICS["left_info"] else "right"] = decoded
            continue
        stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
        parts = pending.setdefault(stamp, {})
        parts[wanted[message.topic]] = decoded
        if len(parts) < 3 or len(infos) < 2:
            continue
        del pending[stamp]
        left, order = image_to_array(parts["left"], max_pixels=10**9)
        right, right_order = image_to_array(parts["right"], max_pixels=10**9)
        if right.ndim == 3 and right_order != order:
            right = np.ascontiguousarray(right[:, :, ::-1])
        geometry = stereo_geometry(infos["left"], infos["right"])
        yield EvaluationFrame(stamp, left, right, order,
                              ground_truth_disparity(parts["truth"]) + np.float32(geometry.principal_point_offset),
                              geometry.focal_length, geometry.baseline)
        produced += 1
        if max_frames is not None and produced >= max_frames:
            return
    if reader.stopped_early:
        raise ValueError(reader.stopped_early)
