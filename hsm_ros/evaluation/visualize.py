"""Pictures of disparity maps (no ROS, no model)."""

from __future__ import annotations

from types import ModuleType

import cv2
import numpy as np


def colorize_disparity(disparity: np.ndarray, max_disparity: float) -> np.ndarray:
    """float disparity ``(H, W)`` -> BGR uint8 ``(H, W, 3)`` (turbo colour map, invalid black).

    0 maps to the cold end and ``max_disparity`` to the hot end, so stages compare by eye.
    """
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be positive, got {max_disparity}")
    valid = np.isfinite(disparity)
    levels = np.zeros(disparity.shape, dtype=np.uint8)
    levels[valid] = np.clip(disparity[valid] / max_disparity * 255.0, 0, 255).astype(np.uint8)
    picture = cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)
    picture[~valid] = 0
    return picture


def pyplot() -> ModuleType:
    """matplotlib's pyplot on the file-only Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as module

    return module
