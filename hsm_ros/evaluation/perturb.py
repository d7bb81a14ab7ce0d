"""Adverse conditions of the HSM paper's robustness study (§4.4), applied to one view (no ROS,
no model: numpy and OpenCV). Each function takes a uint8 ``(H, W)`` or ``(H, W, 3)`` image and a
keyword-only strength and returns a new uint8 image of the same shape; strength 0 (gain and
gamma: 1) returns an equal copy. The sweeps perturb the target (right) view only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

OCCLUSION_GREY = 128


def _check(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"expected a uint8 (H, W) or (H, W, 3) image, got "
                         f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}")


def occlude(image: np.ndarray, *, area: float) -> np.ndarray:
    """A grey (128) rectangle with the image's aspect ratio covering the fraction ``area``
    (0..1) of the image, centred on the image centre: a dirty or blocked lens."""
    _check(image)
    if not 0 <= area <= 1:
        raise ValueError(f"area must be a fraction in [0, 1], got {area}")
    height, width = image.shape[:2]
    box_height, box_width = round(height * math.sqrt(area)), round(width * math.sqrt(area))
    top, left = (height - box_height) // 2, (width - box_width) // 2
    occluded = image.copy()
    occluded[top:top + box_height, left:left + box_width] = OCCLUSION_GREY
    return occluded


def _warp(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    height, width = image.shape[:2]
    return cv2.warpAffine(image, matrix, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def rotate(image: np.ndarray, *, degrees: float) -> np.ndarray:
    """The image rotated by ``degrees`` about its centre (counter-clockwise as displayed, bilinear,
    replicated border): a calibration (rectification) error about the optical axis."""
    _check(image)
    if degrees == 0:
        return image.copy()
    height, width = image.shape[:2]
    return _warp(image, cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), degrees, 1.0))


def translate_y(image: np.ndarray, *, pixels: float) -> np.ndarray:
    """The image content moved down by ``pixels`` (sub-pixel, bilinear, replicated border): a
    vertical rectification error, so that epipolar lines no longer coincide."""
    _check(image)
    if pixels == 0:
        return image.copy()
    return _warp(image, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, pixels]]))


def exposure(image: np.ndarray, *, gain: float) -> np.ndarray:
    """Intensities times ``gain`` (> 0), rounded and clipped to 0..255: a different exposure time
    (gain > 1 saturates highlights, < 1 loses shadow detail)."""
    _check(image)
    if not gain > 0:
        raise ValueError(f"gain must be positive, got {gain}")
    return np.clip(np.rint(image.astype(np.float32) * gain), 0, 255).astype(np.uint8)


def lighting(image: np.ndarray, *, gamma: float) -> np.ndarray:
    """``255 (I / 255) ** gamma`` (gamma > 0): a non-linear change of the response, as under a
    different light or camera curve (gamma > 1 darkens mid-tones, black and white stay)."""
    _check(image)
    if not gamma > 0:
        raise ValueError(f"gamma must be positive, got {gamma}")
    table = np.clip(np.rint(255.0 * (np.arange(256) / 255.0) ** gamma), 0, 255).astype(np.uint8)
    return table[image]


@dataclass(frozen=True)
class Perturbation:
    """A sweep: ``levels`` of one function's strength, the first being the unperturbed identity;
    ``unit`` formats a level for tables (e.g. ``"{:g}°"``)."""

    name: str
    apply: Callable[[np.ndarray, float], np.ndarray]
    levels: tuple[float, ...]
    unit: str
    description: str

    def label(self, level: float) -> str:
        return self.unit.format(level)

    def subsampled(self, count: int | None) -> tuple[float, ...]:
        """``count`` levels spread over the range, always the first and the last (None = all)."""
        if count is None or count >= len(self.levels):
            return self.levels
        if count < 2:
            raise ValueError(f"a sweep needs at least 2 levels, got {count}")
        picks = np.rint(np.linspace(0, len(self.levels) - 1, count)).astype(int)
        return tuple(self.levels[index] for index in picks)


PERTURBATIONS: dict[str, Perturbation] = {
    "occlusion": Perturbation("occlusion", lambda image, level: occlude(image, area=level / 100),
                              (0.0, 1.0, 2.5, 5.0, 10.0, 20.0), "{:g} % area",
                              "grey rectangle of the given share of the image area at the right view's centre"),
    "rotation": Perturbation("rotation", lambda image, level: rotate(image, degrees=level),
                             tuple(round(0.05 * step, 2) for step in range(9)), "{:g}°",
                             "right view rotated about its centre"),
    "ytranslation": Perturbation("ytranslation", lambda image, level: translate_y(image, pixels=level),
                                 tuple(0.5 * step for step in range(9)), "{:g} px",
                                 "right view shifted down (vertical rectification error)"),
    "exposure": Perturbation("exposure", lambda image, level: exposure(image, gain=level),
                             (1.0, 1.25, 1.5, 1.75, 2.0), "gain {:g}",
                             "right view's intensities multiplied (clipped at 255)"),
    "lighting": Perturbation("lighting", lambda image, level: lighting(image, gamma=level),
                             (1.0, 1.25, 1.5, 2.0, 2.5), "gamma {:g}",
                             "right view's intensities through a gamma curve"),
}
