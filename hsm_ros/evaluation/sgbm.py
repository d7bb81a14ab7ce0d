"""The classical anchor every score is set beside: OpenCV SGBM (no ROS, no model)."""

from __future__ import annotations

import math

import cv2
import numpy as np


def sgbm_disparity(left: np.ndarray, right: np.ndarray, *, max_disparity: int, channel_order: str) -> np.ndarray:
    """OpenCV StereoSGBM in the configuration Middlebury lists as SGBM2 (full 8-path dynamic
    programming, 3x3 blocks, P1/P2 = 8/32 x channels x block area); invalid pixels are NaN."""
    block = 3
    # OpenCV needs numDisparities to be a multiple of 16 and smaller than the image width.
    width = left.shape[1]
    if width <= 16:
        raise ValueError(f"SGBM needs images wider than 16 px, got {width}")
    disparities = min(16 * math.ceil(max_disparity / 16), 16 * ((width - 1) // 16))
    matcher = cv2.StereoSGBM.create(
        minDisparity=0, numDisparities=disparities, blockSize=block,
        P1=8 * 3 * block**2, P2=32 * 3 * block**2, disp12MaxDiff=1, uniquenessRatio=10,
        speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_HH,
    )
    convert = cv2.COLOR_RGB2BGR if channel_order == "rgb" else None
    views = [cv2.cvtColor(view, convert) if convert is not None and view.ndim == 3 else view for view in (left, right)]
    disparity = matcher.compute(*views).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan
    return disparity
