"""The paper's training augmentations (Yang et al. 2019, Sec. 4), each switchable for ablations.

Asymmetric ones touch the two views independently or only the target (right) view, so the
network learns to match despite real-world calibration and exposure differences. Ground truth
is only changed by the symmetric scaling and cropping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Augmentation:
    """Switches and ranges; the defaults are the paper's."""

    chromatic: bool = True  # per view: brightness [0.5, 2], gamma [0.8, 1.2], contrast [0.8, 1.2]
    y_disparity: bool = True  # p 0.5: target view moved by up to 2 px and rotated by up to 0.1 degree
    masking: bool = True  # p 0.5: a 50-150 x 50-150 px rectangle of the target view set to its mean colour
    scaling: bool = True  # both views and the ground truth scaled (see augment_pair)
    brightness: tuple[float, float] = (0.5, 2.0)
    gamma: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    max_shift_px: float = 2.0
    max_rotation_deg: float = 0.1
    mask_size: tuple[int, int] = (50, 150)
    min_scale: float = 0.9
    max_scale: float = 1.1
    #: With a search range: the scene's largest disparity (99th percentile) is scaled to this
    #: share of the range, drawn uniformly; scales stay in [widest_scales] and fit the crop.
    range_fill: tuple[float, float] = (0.25, 0.95)
    #: The paper's scaling range for high-resolution sets.
    widest_scales: tuple[float, float] = (0.225, 1.2)

    def describe(self) -> dict:
        return {key: getattr(self, key) for key in self.__dataclass_fields__}


def chromatic(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """Brightness, gamma and contrast drawn for this view alone; float32 in [0, 255]."""
    values = image.astype(np.float32) / 255.0
    values = values ** rng.uniform(*augmentation.gamma)
    values = values * rng.uniform(*augmentation.brightness)
    mean = values.mean()
    values = (values - mean) * rng.uniform(*augmentation.contrast) + mean
    return np.clip(values * 255.0, 0.0, 255.0)


def rigid_jitter(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """A small rotation about the centre and a translation (both axes): imperfect rectification."""
    height, width = image.shape[:2]
    angle = rng.uniform(-augmentation.max_rotation_deg, augmentation.max_rotation_deg)
    matrix = cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), angle, 1.0)
    matrix[:, 2] += rng.uniform(-augmentation.max_shift_px, augmentation.max_shift_px, 2)
    return cv2.warpAffine(image, matrix, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def mask_rectangle(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """A random rectangle set to the image's mean colour (occlusion-like, target view only)."""
    height, width = image.shape[:2]
    mask_h, mask_w = (int(rng.integers(augmentation.mask_size[0], augmentation.mask_size[1] + 1)) for _ in range(2))
    top, left = int(rng.integers(0, max(1, height - mask_h))), int(rng.integers(0, max(1, width - mask_w)))
    masked = image.copy()
    masked[top:top + mask_h, left:left + mask_w] = image.reshape(-1, image.shape[-1]).mean(axis=0)
    return masked


def draw_scale(disparity: np.ndarray, *, crop: tuple[int, int], augmentation: Augmentation,
               rng: np.random.Generator, search_range: int | None) -> float:
    """The symmetric scale factor for one pair (at least what ``crop`` needs to fit).

    Without ``search_range``: uniform in ``[min_scale, max_scale]``. With one, the scale that
    brings the scene's largest disparity (its 99th percentile) to a share drawn from
    ``range_fill`` of the range, kept in ``widest_scales``: the network sees ranges from barely
    used to nearly full, whatever disparities the pool was rendered with. (The paper draws from
    [0.225, 1.2] for its high-resolution sets without tying the draw to the range; tying it lets
    one pool serve every range.)
    """
    fits = max(crop[0] / disparity.shape[0], crop[1] / disparity.shape[1])
    if search_range is None:
        low = max(augmentation.min_scale, fits)
        return float(rng.uniform(low, max(low, augmentation.max_scale)))
    known = disparity[np.isfinite(disparity) & (disparity > 0)]
    largest = float(np.percentile(known, 99)) if known.size else float(search_range)
    wanted = rng.uniform(*augmentation.range_fill) * search_range / max(largest, 1.0)
    low, high = augmentation.widest_scales
    return float(max(fits, min(max(wanted, low), high)))


def augment_pair(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, *, crop: tuple[int, int],
                 augmentation: Augmentation | None, rng: np.random.Generator, search_range: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale (symmetric, see :func:`draw_scale`), crop to ``crop = (height, width)``, then the
    asymmetric augmentations.

    Returns float32 views in [0, 255] and the disparity (pixels of the crop, NaN = invalid).
    """
    crop_h, crop_w = crop
    if augmentation is not None and augmentation.scaling:
        scale = draw_scale(disparity, crop=crop, augmentation=augmentation, rng=rng, search_range=search_range)
        if not math.isclose(scale, 1.0):
            size = (round(left.shape[1] * scale), round(left.shape[0] * scale))
            left, right = (cv2.resize(view, size, interpolation=cv2.INTER_LINEAR) for view in (left, right))
            disparity = cv2.resize(disparity, size, interpolation=cv2.INTER_NEAREST) * scale
    height, width = left.shape[:2]
    if height < crop_h or width < crop_w:
        raise ValueError(f"pair of {width}x{height} is smaller than the crop {crop_w}x{crop_h}")
    top, start = int(rng.integers(0, height - crop_h + 1)), int(rng.integers(0, width - crop_w + 1))
    window = (slice(top, top + crop_h), slice(start, start + crop_w))
    left, right = left[window].astype(np.float32), right[window].astype(np.float32)
    disparity = np.ascontiguousarray(disparity[window], dtype=np.float32)
    if augmentation is not None:
        if augmentation.chromatic:
            left, right = chromatic(left, rng, augmentation), chromatic(right, rng, augmentation)
        if augmentation.y_disparity and rng.uniform() < 0.5:
            right = rigid_jitter(right, rng, augmentation)
        if augmentation.masking and rng.uniform() < 0.5:
            right = mask_rectangle(right, rng, augmentation)
    return left, right, disparity
