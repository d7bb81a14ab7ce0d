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


#: The share of a scene's disparities below the hot end of its colour scale (:func:`scene_max_disparity`).
SCENE_PERCENTILE = 99.0
#: Height (px) of the strip :func:`with_colour_bar` adds.
BAR_HEIGHT = 28


def scene_max_disparity(disparity: np.ndarray) -> float:
    """The hot end of a colour scale that fits the scene: the :data:`SCENE_PERCENTILE` th
    percentile of its finite disparities (a few outliers do not wash the rest out), at least 1 px."""
    finite = disparity[np.isfinite(disparity)]
    return max(1.0, float(np.percentile(finite, SCENE_PERCENTILE))) if finite.size else 1.0


def with_colour_bar(picture: np.ndarray, max_disparity: float) -> np.ndarray:
    """``picture`` (BGR, from :func:`colorize_disparity` with ``max_disparity``) with a strip
    under it: the colour scale from 0 to ``max_disparity`` px, labelled at both ends and the middle."""
    width = picture.shape[1]
    ramp = np.linspace(0, 255, width).astype(np.uint8)[None, :].repeat(BAR_HEIGHT // 2, axis=0)
    strip = np.zeros((BAR_HEIGHT, width, 3), np.uint8)
    strip[: BAR_HEIGHT // 2] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1
    for fraction in (0.0, 0.5, 1.0):
        text = f"{fraction * max_disparity:.3g} px"
        (text_width, _), _ = cv2.getTextSize(text, font, scale, thickness)
        x = int(np.clip(fraction * width - text_width / 2, 0, max(0, width - text_width)))
        cv2.putText(strip, text, (x, BAR_HEIGHT - 3), font, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return np.concatenate([picture, strip], axis=0)


def pyplot() -> ModuleType:
    """matplotlib's pyplot on the file-only Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as module

    return module
