"""The sizes and the arithmetic the network sees for an input: its search range and padded input
at an input scale, and each stage's FLOPs (what a stage costs before it is measured)."""

from __future__ import annotations

import math

from ..model.layout import MIN_SIZE, SIZE_MULTIPLE

#: The largest input scale: above 1 the images are upsampled (cubic) before matching, 4 input px
#: per stage-3 bin at 4x the pixels (the paper ran KITTI at 1.8x, with weights trained for it).
MAX_INPUT_SCALE = 2.0


def network_max_disparity(max_disparity: float, scale: float) -> int:
    """The network's search range for ``max_disparity`` input pixels at input ``scale``.

    As the published script: scaled, rounded up to a multiple of 64, at least 128.
    """
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be positive, got {max_disparity}")
    return max(MIN_SIZE, SIZE_MULTIPLE * math.ceil(max_disparity * scale / SIZE_MULTIPLE))


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The size cv2.resize produces for ``fx = fy = scale`` (rounded, at least 1)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def padded_size(extent: int) -> int:
    """``extent`` rounded up to a multiple of 64, and at least 128 (what the network needs)."""
    return max(MIN_SIZE, SIZE_MULTIPLE * math.ceil(extent / SIZE_MULTIPLE))


def network_input_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The network input (H, W) of ``height x width`` images at input ``scale``: scaled as
    cv2.resize does, then padded (:func:`padded_size`)."""
    if not 0 < scale <= MAX_INPUT_SCALE:
        raise ValueError(f"scale must be in (0, {MAX_INPUT_SCALE:g}], got {scale}")
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    scaled_height, scaled_width = scaled_size(height, width, scale)
    return padded_size(scaled_height), padded_size(scaled_width)


#: FLOPs per network-input pixel (padded) of each stage alone, ``a + b x network range`` in px:
#: the encoder and the 2D layers grow with the pixels, the cost volumes with pixels x bins. Counted
#: by torch's FlopCounterMode on HSMNet (test_bench checks them at another size and range).
STAGE_FLOPS_PER_PIXEL = {1: (17_213.875, 25.365234375), 2: (4_640.0, 182.671875), 3: (9_280.0, 651.6875)}


def stage_flops(height: int, width: int, *, max_disparity: float, scale: float) -> dict[int, float]:
    """The arithmetic (FLOPs, multiply-add = 2) of each stage for an ``height`` x ``width`` pair at
    input ``scale`` and ``max_disparity`` input px: what a stage costs before it is measured."""
    scaled_height, scaled_width = scaled_size(height, width, scale)
    pixels = padded_size(scaled_height) * padded_size(scaled_width)
    network_range = network_max_disparity(max_disparity, scale)
    return {stage: pixels * (per_pixel + per_bin * network_range)
            for stage, (per_pixel, per_bin) in STAGE_FLOPS_PER_PIXEL.items()}
