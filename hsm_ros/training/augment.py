"""The paper's training augmentations (Yang et al. 2019, Sec. 4) and a camera model, each
switchable for ablations (:class:`~hsm_ros.training.config.Augmentation`).

Asymmetric ones touch the two views independently or only the target (right) view, so the
network learns to match despite real-world calibration and exposure differences. The camera
model (:func:`sensor_effects`, not in the paper) gives each view its own white balance, blur,
vignetting, noise and JPEG compression: what a real camera adds and a renderer does not. Ground
truth is only changed by the symmetric scaling and cropping.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from ..datasets import Frame
from ..inference.checkpoint import IMAGENET
from .config import Augmentation


def chromatic(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """Brightness, gamma and contrast drawn for this view alone; float32 in [0, 255]."""
    values = image.astype(np.float32) / 255.0
    values = values ** rng.uniform(*augmentation.gamma)
    values = values * rng.uniform(*augmentation.brightness)
    mean = values.mean()
    return _contrast(values, mean, rng.uniform(*augmentation.contrast))


def shared_chromatic(left: np.ndarray, right: np.ndarray, rng: np.random.Generator, augmentation: Augmentation
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Brightness, gamma and contrast drawn once and applied to both views alike (contrast about
    their common mean): one pointwise intensity map for both, so a pixel and its match keep equal
    values, as the photometric loss assumes; float32 in [0, 255]."""
    gamma, brightness = rng.uniform(*augmentation.gamma), rng.uniform(*augmentation.brightness)
    left, right = ((view.astype(np.float32) / 255.0) ** gamma * brightness for view in (left, right))
    mean, contrast = (left.mean() + right.mean()) / 2, rng.uniform(*augmentation.contrast)
    return _contrast(left, mean, contrast), _contrast(right, mean, contrast)


def _contrast(values: np.ndarray, mean: float, contrast: float) -> np.ndarray:
    """``values`` in [0, 1] scaled by ``contrast`` about ``mean``, back to [0, 255] and clipped."""
    return np.clip(((values - mean) * contrast + mean) * 255.0, 0.0, 255.0)


def sensor_effects(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """One camera's imperfections on one view, float32 RGB ``(H, W, 3)`` in [0, 255]: a gain per
    channel (white balance), then with their probabilities Gaussian blur, vignetting (a radial
    darkening to ``1 - strength`` at the corners), Gaussian noise and JPEG compression (the way
    compressed image transport and bags deliver frames)."""
    values = image * rng.uniform(*augmentation.white_balance, 3).astype(np.float32)
    chance, low, high = augmentation.blur
    if rng.uniform() < chance:
        values = cv2.GaussianBlur(values, (0, 0), sigmaX=float(rng.uniform(low, high)))
    chance, low, high = augmentation.vignetting
    if rng.uniform() < chance:
        height, width = values.shape[:2]
        rows, columns = np.ogrid[:height, :width]
        radius = ((rows - (height - 1) / 2) ** 2 + (columns - (width - 1) / 2) ** 2) / (
            ((height - 1) / 2) ** 2 + ((width - 1) / 2) ** 2)
        values = values * (1.0 - rng.uniform(low, high) * radius).astype(np.float32)[..., None]
    chance, low, high = augmentation.noise
    if rng.uniform() < chance:
        values = values + rng.normal(0.0, rng.uniform(low, high), values.shape).astype(np.float32)
    values = np.clip(values, 0.0, 255.0)
    chance, low, high = augmentation.jpeg
    if rng.uniform() < chance:
        quality = int(rng.integers(round(low), round(high) + 1))
        _, encoded = cv2.imencode(".jpg", np.rint(values).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
        decoded = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)
        assert decoded is not None  # what imencode has just written decodes
        values = decoded.astype(np.float32)
    return values.astype(np.float32)


def rigid_jitter(image: np.ndarray, rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """A small rotation about the centre and a translation (both axes): imperfect rectification."""
    height, width = image.shape[:2]
    angle = rng.uniform(-augmentation.max_rotation_deg, augmentation.max_rotation_deg)
    matrix = np.asarray(cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), angle, 1.0), dtype=np.float64)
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
    """The symmetric scale factor for one pair (at least what ``crop`` needs to stay covered).

    Without ``search_range``: uniform in ``[min_scale, max_scale]``. With one, the scale that
    brings the scene's largest known disparity (its 99th percentile) to a share drawn from
    ``range_fill`` of the range (log-uniformly), kept in ``widest_scales``: the network sees
    ranges from barely used to nearly full, whatever disparities the pool was rendered with (a
    scene whose largest disparity is far above 2 % of the range, shrunk by the smallest scale,
    still fills more; the pool's scenes therefore span small largest disparities too). (The paper draws from
    [0.225, 1.2] for its high-resolution sets without tying the draw to the range; tying it lets
    one pool serve every range.) A frame that covers the crop is never shrunk below it; along a
    side where the frame is already smaller than the crop (a 375-row KITTI frame, a 384-row crop)
    nothing is enlarged for it: :func:`pad_to_crop` fills the rest.
    """
    covering = [wanted / have for wanted, have in zip(crop, disparity.shape) if have >= wanted]
    fits = max(covering, default=0.0)
    if search_range is None:
        low = max(augmentation.min_scale, fits)
        return float(rng.uniform(low, max(low, augmentation.max_scale)))
    known = disparity[np.isfinite(disparity) & (disparity > 0)]
    largest = float(np.percentile(known, 99)) if known.size else float(search_range)
    fill = math.exp(rng.uniform(*np.log(augmentation.range_fill)))
    wanted = fill * search_range / max(largest, 1.0)
    low, high = augmentation.widest_scales
    return float(max(fits, min(max(wanted, low), high)))


def nearest_known(known: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """For an output of ``size = (width, height)`` resampled from ``known`` (bool ``(H, W)``):
    per output pixel, the flat input index of its nearest input pixel if that is known, else of
    the known input pixel nearest to its centre within its footprint (shrinking), else -1.
    ``(height, width)`` int64. Every index points at a known input pixel: nothing is invented."""
    in_height, in_width = known.shape
    out_width, out_height = size
    factor_y, factor_x = out_height / in_height, out_width / in_width
    rows = np.minimum(((np.arange(out_height) + 0.5) / factor_y).astype(np.int64), in_height - 1)
    columns = np.minimum(((np.arange(out_width) + 0.5) / factor_x).astype(np.int64), in_width - 1)
    nearest = rows[:, None] * in_width + columns[None, :]
    chosen = np.where(known.ravel()[nearest], nearest, -1)
    if factor_y < 1 or factor_x < 1:
        known_rows, known_columns = np.nonzero(known)
        out_rows = np.minimum(((known_rows + 0.5) * factor_y).astype(np.int64), out_height - 1)
        out_columns = np.minimum(((known_columns + 0.5) * factor_x).astype(np.int64), out_width - 1)
        distance = (((out_rows + 0.5) / factor_y - 0.5 - known_rows) ** 2
                    + ((out_columns + 0.5) / factor_x - 0.5 - known_columns) ** 2)
        cells = out_rows * out_width + out_columns
        order = np.lexsort((distance, cells))
        cells, first = np.unique(cells[order], return_index=True)
        closest = (known_rows * in_width + known_columns)[order][first]
        flat = chosen.ravel()
        empty = flat[cells] < 0
        flat[cells[empty]] = closest[empty]
    return chosen


def resample_ground_truth(disparity: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Disparity float32 ``(H, W)`` in pixels, NaN = unknown, resampled to ``size = (width,
    height)``: each output pixel takes one known input value (see :func:`nearest_known`: sparse
    LiDAR-like ground truth keeps its points when shrunk, and no value is interpolated across a
    gap or an edge) times the horizontal factor ``width / W``; NaN where none is near."""
    sources = nearest_known(np.isfinite(disparity), size)
    values = disparity.ravel()[np.maximum(sources, 0)] * np.float32(size[0] / disparity.shape[1])
    return np.where(sources >= 0, values, np.float32(np.nan)).astype(np.float32)


def resize_frame(frame: Frame, factor: float) -> Frame:
    """``frame`` at ``factor`` times its size (both axes), once, before any augmentation: the views
    resampled (cubic when enlarging, area when shrinking), the ground truth by
    :func:`resample_ground_truth` (values times the factor, nothing interpolated), masks by their
    nearest pixel, the focal length and the search-range hint times the factor (the baseline
    stays). The paper enlarges its low-resolution sets (scales 0.9-4.8, Yang et al. 2019, Sec. 4);
    this brings a small dataset (Middlebury 2014 at quarter size) to the resolution of the images
    it should serve (half size) while the scaling augmentation still draws around it."""
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"{frame.name}: the resize factor must be positive, got {factor}")
    if math.isclose(factor, 1.0):
        return frame
    height, width = frame.ground_truth.shape
    size = (max(1, round(width * factor)), max(1, round(height * factor)))
    interpolation = cv2.INTER_CUBIC if factor > 1 else cv2.INTER_AREA
    left, right = (cv2.resize(view, size, interpolation=interpolation) for view in (frame.left, frame.right))
    masks = {name: cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
             for name in ("nonoccluded", "foreground") if (mask := getattr(frame, name)) is not None}
    scaled = {name: value * factor for name in ("max_disparity", "focal_length")
              if (value := getattr(frame, name)) is not None}
    return dataclasses.replace(frame, left=left, right=right,
                               ground_truth=resample_ground_truth(frame.ground_truth, size), **masks, **scaled)


def pad_to_crop(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, *, crop: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Views and disparity no larger than ``crop = (height, width)``, padded on top and on the
    right as the matcher pads its input: the views with ImageNet's mean colour (0 once
    normalised, the matcher's padding value), the disparity with NaN (unknown, out of the loss)."""
    height, width = disparity.shape
    if (height, width) == crop:
        return left, right, disparity
    top = crop[0] - height
    padded = []
    for view in (left, right):
        canvas = np.empty((*crop, view.shape[2]), np.float32)
        canvas[:] = np.array(IMAGENET.mean, np.float32) * np.float32(255.0)
        canvas[top:, :width] = view
        padded.append(canvas)
    truth = np.full(crop, np.nan, np.float32)
    truth[top:, :width] = disparity
    return padded[0], padded[1], truth


def augment_pair(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, *, crop: tuple[int, int],
                 augmentation: Augmentation | None, rng: np.random.Generator, search_range: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale (symmetric, see :func:`draw_scale`; the ground truth by :func:`resample_ground_truth`),
    crop to ``crop = (height, width)`` (padded by :func:`pad_to_crop` along a side where the scaled
    pair is smaller), then the asymmetric augmentations on the pair's own pixels.

    ``left``/``right`` uint8 or float RGB ``(H, W, 3)`` in [0, 255], ``disparity`` float32 ``(H,
    W)`` pixels, NaN = unknown. Returns float32 views ``(*crop, 3)`` in [0, 255] and the disparity
    ``crop`` (pixels of the crop, NaN = unknown).
    """
    crop_h, crop_w = crop
    if augmentation is not None and augmentation.scaling:
        scale = draw_scale(disparity, crop=crop, augmentation=augmentation, rng=rng, search_range=search_range)
        if not math.isclose(scale, 1.0):
            size = (max(1, round(left.shape[1] * scale)), max(1, round(left.shape[0] * scale)))
            left, right = (cv2.resize(view, size, interpolation=cv2.INTER_LINEAR) for view in (left, right))
            disparity = resample_ground_truth(disparity, size)
    height, width = left.shape[:2]
    window_h, window_w = min(height, crop_h), min(width, crop_w)
    top, start = int(rng.integers(0, height - window_h + 1)), int(rng.integers(0, width - window_w + 1))
    window = (slice(top, top + window_h), slice(start, start + window_w))
    left, right = left[window].astype(np.float32), right[window].astype(np.float32)
    disparity = np.ascontiguousarray(disparity[window], dtype=np.float32)
    if augmentation is not None:
        if augmentation.chromatic:
            left, right = chromatic(left, rng, augmentation), chromatic(right, rng, augmentation)
        if augmentation.sensor:
            left, right = sensor_effects(left, rng, augmentation), sensor_effects(right, rng, augmentation)
        if augmentation.y_disparity and rng.uniform() < 0.5:
            right = rigid_jitter(right, rng, augmentation)
        if augmentation.masking and rng.uniform() < 0.5:
            right = mask_rectangle(right, rng, augmentation)
    return pad_to_crop(left, right, disparity, crop=crop)
