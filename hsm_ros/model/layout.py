"""The network's pyramid, free of torch: its stages and their scales, the sizes it takes, the bins
each stage regresses over, one stage's answer for one pair as arrays (what the exported
backends return and the matcher reads) and as the matcher gives it (:class:`MatchResult`, low
enough for the message conversions to name it). The torch network (:mod:`hsm_ros.model.network`) and the
exported stages (:mod:`hsm_ros.inference.exported`) share these, so that an installation without
torch runs the exported stages."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Downsampling factor of each descriptor of the encoder, coarsest first.
DESCRIPTOR_SCALES = (64, 32, 16, 8)
#: Stages in coarse-to-fine order. Stage k is computed by decoder k on the 1/SCALE volume;
#: stages 1, 2, 3 are the paper's test-time outputs HSM-x1, x2, x3, stage 0 the 1/64 head.
STAGES = (0, 1, 2, 3)
STAGE_SCALES = dict(zip(STAGES, DESCRIPTOR_SCALES))
#: Inputs (height, width, max_disparity) must be multiples of the coarsest scale ...
SIZE_MULTIPLE = 64
#: ... and at least this large, so that every pyramid pooling window is well defined.
MIN_SIZE = 128


def stage_num_bins(stage: int, max_disparity: int) -> int:
    """The number of disparity bins stage ``stage`` regresses over (their step is
    ``max_disparity / stage_num_bins``)."""
    # Stage 1 regresses over the 1/32 volume's own bins, as the published test path does; the
    # 1/64 head (stage 0) goes through D/16 bins, as it is supervised.
    return max_disparity // 32 if stage == 1 else max_disparity // 16


@dataclass(frozen=True)
class StageArrays:
    """One stage's answer for one pair, at the network input's resolution, on the CPU.

    ``disparity`` (pixels) and ``entropy`` (nats) are float32 ``(H, W)``; ``scale``, ``bin_spacing``
    and ``compute_time_s`` as in :class:`~hsm_ros.model.StageOutput`.
    """

    stage: int
    scale: int
    disparity: np.ndarray
    entropy: np.ndarray
    bin_spacing: float
    compute_time_s: float


@dataclass(frozen=True)
class MatchResult:
    """One stage for one image pair, at the input image's resolution and pixel units.

    ``disparity`` is float32 ``(H, W)``, ``inf`` where the entropy threshold rejected the
    pixel; ``entropy`` float32 ``(H, W)`` in nats. ``max_disparity`` is the searched range and
    ``bin_spacing`` the stage's bin step, both in input pixels. ``compute_time_s`` is the
    network's time for this stage; ``latency_s`` the time from the call to this result.
    """

    stage: int
    scale: int
    disparity: np.ndarray
    entropy: np.ndarray
    max_disparity: float
    bin_spacing: float
    compute_time_s: float
    latency_s: float

    @property
    def num_bins(self) -> float:
        """The number of disparity bins of this stage's volume (at least 2)."""
        return max(2.0, self.max_disparity / self.bin_spacing)

    @property
    def confidence(self) -> np.ndarray:
        """float32 ``(H, W)`` in [0, 1]: ``1 - entropy / log(num_bins)``, 1 = one bin certain,
        0 = uniform over every bin; comparable between stages with different bin counts."""
        return confidence_from_entropy(self.entropy, self.num_bins)


def confidence_from_entropy(entropy: np.ndarray, num_bins: float) -> np.ndarray:
    """``1 - entropy / log(num_bins)``, clipped to [0, 1], as float32."""
    return np.clip(1.0 - entropy / math.log(num_bins), 0.0, 1.0).astype(np.float32)
