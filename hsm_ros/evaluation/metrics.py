"""Stereo accuracy metrics, as the benchmarks define them (no ROS, no model).

Errors are ``|prediction - ground truth|`` in pixels over pixels with finite ground truth. A
pixel without a prediction (non-finite) counts as wrong: its error is infinite, so it fails
every bad-N and D1 test and raises the quantiles; avgerr and rms are over predicted pixels and
``density`` says how many those are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BAD_THRESHOLDS = (1.0, 2.0, 4.0)
#: Middlebury v3's bad-N thresholds (px).
MIDDLEBURY_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
#: KITTI 2015's outlier rule: error above 3 px AND above 5 % of the ground truth.
KITTI_OUTLIER_PX, KITTI_OUTLIER_FRACTION = 3.0, 0.05
QUANTILES = (50, 90, 95, 99)


#: The paper's depth ranges (metres) for long-range evaluation.
DEPTH_RANGES_M = ((0.0, 25.0), (25.0, 60.0), (60.0, 115.0))


def kitti_outliers(error: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """KITTI 2015's outlier rule per pixel (bool): ``error`` above :data:`KITTI_OUTLIER_PX` and
    above :data:`KITTI_OUTLIER_FRACTION` of ``|truth|`` (same-shaped arrays, px)."""
    return (error > KITTI_OUTLIER_PX) & (error > KITTI_OUTLIER_FRACTION * np.abs(truth))


def disparity_metrics(prediction: np.ndarray, ground_truth: np.ndarray, mask: np.ndarray | None = None
                      ) -> dict[str, float]:
    """bad-1/2/4 (%), avgerr, rms (px), A50/A90/A95/A99 (px, Middlebury), D1 (%, KITTI), density (%)."""
    evaluated = _evaluated(prediction, ground_truth, mask)
    if evaluated is None:
        return {"pixels": 0}
    truth, error, has_prediction = evaluated
    metrics = _error_summary(error, has_prediction, BAD_THRESHOLDS)
    metrics["D1"] = 100.0 * float(np.mean(kitti_outliers(error, truth)))
    metrics["density"] = 100.0 * float(has_prediction.mean())
    return metrics


def _error_summary(error: np.ndarray, has_prediction: np.ndarray, thresholds: tuple[float, ...]
                   ) -> dict[str, float]:
    """pixels, bad-N (%, missing = bad), avgerr and rms (px, predicted pixels), A50..A99 (px)."""
    metrics: dict[str, float] = {"pixels": error.size}
    for threshold in thresholds:
        metrics[f"bad{threshold:g}"] = 100.0 * float(np.mean(error > threshold))
    finite_error = error[has_prediction]
    metrics["avgerr"] = float(finite_error.mean()) if finite_error.size else float("nan")
    metrics["rms"] = float(np.sqrt(np.mean(finite_error**2))) if finite_error.size else float("nan")
    for quantile in QUANTILES:
        metrics[f"A{quantile}"] = float(np.percentile(error, quantile, method="inverted_cdf"))
    return metrics


def _evaluated(prediction: np.ndarray, ground_truth: np.ndarray, mask: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Over pixels with finite ground truth (and ``mask``): the truth, the error (inf where the
    prediction is missing) and which pixels have a prediction, all 1-D float64; None if none."""
    if prediction.shape != ground_truth.shape:
        raise ValueError(f"prediction {prediction.shape} and ground truth {ground_truth.shape} differ in shape")
    evaluated = np.isfinite(ground_truth) if mask is None else np.isfinite(ground_truth) & mask
    if not evaluated.any():
        return None
    truth = ground_truth[evaluated].astype(np.float64)
    predicted = prediction[evaluated].astype(np.float64)
    has_prediction = np.isfinite(predicted)
    return truth, np.where(has_prediction, np.abs(predicted - truth), np.inf), has_prediction


def middlebury_metrics(prediction: np.ndarray, ground_truth: np.ndarray, mask: np.ndarray | None = None, *,
                       max_disparity: float | None = None) -> dict[str, float]:
    """Middlebury v3, as its SDK's ``evaldisp`` scores one image over finite ground truth (and
    ``mask``, e.g. non-occluded): ``bad0.5``..``bad4`` (%) count missing predictions as bad
    (evaldisp's "totbad"), ``invalid`` (%) is their share, ``avgerr`` and ``rms`` (px) are over
    predicted pixels, ``A50``..``A99`` (px) error quantiles with missing = infinite. Predictions are
    clipped to ``[0, max_disparity]`` first when it is given (evaldisp's clip to ndisp)."""
    if max_disparity is not None:
        prediction = np.where(np.isfinite(prediction), np.clip(prediction, 0.0, max_disparity), np.inf)
    evaluated = _evaluated(prediction, ground_truth, mask)
    if evaluated is None:
        return {"pixels": 0}
    _, error, has_prediction = evaluated
    metrics = _error_summary(error, has_prediction, MIDDLEBURY_THRESHOLDS)
    metrics["invalid"] = 100.0 * float(np.mean(~has_prediction))
    return metrics


def kitti_interpolate_background(disparity: np.ndarray) -> np.ndarray:
    """Fill missing (non-finite) predictions as KITTI's devkit does before scoring a sparse map:
    along each row a gap takes the smaller (farther) of its two neighbours, a row's ends take the
    nearest valid value, then rows with no valid value take the nearest valid row above/below at
    the top and bottom. float32 ``(H, W)`` in, float32 ``(H, W)`` out; 0 where nothing helps (an
    empty map; the devkit leaves its invalid value there, which scores like 0)."""
    filled = disparity.astype(np.float32, copy=True)
    valid = np.isfinite(filled)
    height, width = filled.shape
    columns = np.arange(width)
    previous = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    following = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(height)[:, None]
    left_value = filled[rows, np.clip(previous, 0, width - 1)]
    right_value = filled[rows, np.clip(following, 0, width - 1)]
    gap = ~valid & (previous >= 0) & (following < width)
    filled[gap] = np.minimum(left_value, right_value)[gap]
    filled[~valid & (previous < 0) & (following < width)] = right_value[~valid & (previous < 0) & (following < width)]
    filled[~valid & (previous >= 0) & (following >= width)] = left_value[~valid & (previous >= 0) & (following >= width)]
    empty_rows = ~valid.any(axis=1)
    if empty_rows.any() and not empty_rows.all():
        full = np.flatnonzero(~empty_rows)
        filled[: full[0]] = filled[full[0]]
        filled[full[-1] + 1:] = filled[full[-1]]
    filled[~np.isfinite(filled)] = 0.0
    return filled


@dataclass(frozen=True)
class KittiCounts:
    """KITTI's per-image tallies; they add over images (the devkit pools pixels, not images).

    Over pixels with ground truth: ``pixels``, ``outliers`` (3 px and 5 %), ``outliers_3px``
    (error > 3 px: KITTI 2012's Out-3), ``error_sum`` (px), ``predicted`` (pixels the original,
    uninterpolated map predicted); ``*_fg`` the same over the foreground, None without an
    object map.
    """

    pixels: int
    outliers: int
    outliers_3px: int
    error_sum: float
    predicted: int
    pixels_fg: int | None
    outliers_fg: int | None

    def __add__(self, other: KittiCounts) -> KittiCounts:
        def both(mine: int | None, theirs: int | None) -> int | None:
            # The foreground tallies add where both images have an object map (pixels_fg and
            # outliers_fg are None together).
            return mine + theirs if mine is not None and theirs is not None else None

        return KittiCounts(
            self.pixels + other.pixels, self.outliers + other.outliers, self.outliers_3px + other.outliers_3px,
            self.error_sum + other.error_sum, self.predicted + other.predicted,
            both(self.pixels_fg, other.pixels_fg), both(self.outliers_fg, other.outliers_fg))

    def rates(self) -> dict[str, float]:
        """D1-bg, D1-fg, D1-all, Out-3 (%), avgerr (px), density (% predicted before interpolation)."""
        def percent(part: int | None, whole: int | None) -> float:
            return 100.0 * part / whole if part is not None and whole else float("nan")

        background = None if self.pixels_fg is None else self.pixels - self.pixels_fg
        background_outliers = None if self.outliers_fg is None else self.outliers - self.outliers_fg
        return {"D1-bg": percent(background_outliers, background), "D1-fg": percent(self.outliers_fg, self.pixels_fg),
                "D1-all": percent(self.outliers, self.pixels), "Out-3": percent(self.outliers_3px, self.pixels),
                "avgerr": self.error_sum / self.pixels if self.pixels else float("nan"),
                "density": percent(self.predicted, self.pixels)}


def kitti_counts(prediction: np.ndarray, ground_truth: np.ndarray, mask: np.ndarray | None = None, *,
                 foreground: np.ndarray | None = None) -> KittiCounts:
    """Tallies of one image as the KITTI devkit makes them: the prediction is first filled by
    :func:`kitti_interpolate_background`; pixels with finite ground truth (and ``mask``) count;
    ``foreground`` (bool, KITTI's ``obj_map > 0``) splits D1 into fg and bg."""
    evaluated = _evaluated(kitti_interpolate_background(prediction), ground_truth, mask)
    if evaluated is None:
        return KittiCounts(0, 0, 0, 0.0, 0, None if foreground is None else 0, None if foreground is None else 0)
    truth, error, _ = evaluated
    has_truth = np.isfinite(ground_truth) if mask is None else np.isfinite(ground_truth) & mask
    outlier = kitti_outliers(error, truth)
    pixels_fg = outliers_fg = None
    if foreground is not None:
        in_foreground = foreground[has_truth]
        pixels_fg, outliers_fg = int(in_foreground.sum()), int((outlier & in_foreground).sum())
    return KittiCounts(
        pixels=truth.size, outliers=int(outlier.sum()), outliers_3px=int((error > KITTI_OUTLIER_PX).sum()),
        error_sum=float(error.sum()),
        predicted=int(np.isfinite(prediction[has_truth]).sum()), pixels_fg=pixels_fg, outliers_fg=outliers_fg)


def depth_range_metrics(prediction: np.ndarray, ground_truth: np.ndarray, *, focal_length: float,
                        baseline: float) -> dict[str, dict[str, float]]:
    """:func:`disparity_metrics` per depth range of the ground truth (``f t / d``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = focal_length * baseline / ground_truth
    return {
        f"{near:g}-{far:g} m": disparity_metrics(prediction, ground_truth, (depth >= near) & (depth < far))
        for near, far in DEPTH_RANGES_M
    }
