"""Shared pieces of the ROS tests: a geometry with a 2 px principal-point offset (so adjustment
shows) and a matcher whose stages take known times."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from sensor_msgs.msg import CameraInfo

from hsm_ros.inference.checkpoint import Weights, default_weights_path
from hsm_ros.inference.matcher import MatchResult
from hsm_ros.ros.convert import stereo_camera_infos

FOCAL = 100.0
BASELINE = 0.5
LEFT_CX, RIGHT_CX = 80.0, 78.0


def camera_infos(width: int, height: int, *, focal: float = FOCAL, baseline: float = BASELINE
                 ) -> tuple[CameraInfo, CameraInfo]:
    return stereo_camera_infos(width=width, height=height, focal_length=focal, baseline=baseline,
                               left_cx=LEFT_CX, right_cx=RIGHT_CX)


def file_weights(path: str | Path | None = None) -> Weights:
    """Weights that name the file at ``path`` (None: the shipped one) and hold no tensors: all a
    stub matcher's weights are read for is the accuracy table beside the file."""
    return Weights(path=default_weights_path() if path is None else Path(path), state_dict={}, metadata={})


class StubMatcher:
    """Stages that take known times (``durations_s[k]``, 0 by default); stage k's disparity is
    10 k everywhere, its entropy 0. With ``scale_durations_s`` (durations per input scale),
    ``with_search(scale=...)`` gives a matcher taking that scale's times; ``produced`` lists the
    (scale, stage) of every stage computed, by this matcher and the ones it made. ``weights``
    (default: the shipped file's, see :func:`file_weights`) serve ``scale_policy: auto`` its table;
    :meth:`with_weights` gives the same stages with other weights."""

    range_warning = None
    backend_warning = None
    backend_choice = None
    precision = "fp32"
    backend = "stub"
    warm_up_size = None

    def __init__(self, durations_s: dict[int, float] | None = None, *,
                 scale_durations_s: dict[float, dict[int, float]] | None = None, scale: float = 1.0,
                 produced: list[tuple[float, int]] | None = None, weights: Weights | None = None) -> None:
        self.scale_durations_s = scale_durations_s
        self.durations_s = durations_s or (scale_durations_s or {}).get(1.0, {})
        self.scale = scale
        self.produced = [] if produced is None else produced
        self.weights = weights or file_weights()

    def describe_search(self) -> str:
        return "stub search"

    def with_search(self, *, scale: float, warn: bool = True, **options) -> StubMatcher:
        if self.scale_durations_s is None:
            return self
        return StubMatcher(self.scale_durations_s[scale], scale_durations_s=self.scale_durations_s, scale=scale,
                           produced=self.produced, weights=self.weights)

    def with_weights(self, path: str | Path | None) -> StubMatcher:
        """These stages, with :func:`file_weights` of ``path`` (a NodeSettings ``weights``: "" is the shipped one)."""
        return StubMatcher(self.durations_s, scale_durations_s=self.scale_durations_s, scale=self.scale,
                           produced=self.produced, weights=file_weights(path or None))

    def stages(self, left, right, *, channel_order, max_stage):
        for stage in range(1, max_stage + 1):
            time.sleep(self.durations_s.get(stage, 0.0))
            self.produced.append((self.scale, stage))
            yield MatchResult(stage=stage, scale=64 >> stage, disparity=np.full(left.shape[:2], 10.0 * stage, np.float32),
                              entropy=np.zeros(left.shape[:2], np.float32), max_disparity=128.0, bin_spacing=16.0,
                              compute_time_s=self.durations_s.get(stage, 0.0), latency_s=0.0)
