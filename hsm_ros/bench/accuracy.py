"""Accuracy of a checkpoint per stage, beside OpenCV SGBM: held-out synthetic frames and
scikit-image's Middlebury "motorcycle" pair (our real-image yardstick, never trained on)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..bag.evaluate import sgbm_disparity
from ..datasets import Motorcycle
from ..matcher import StereoMatcher
from ..metrics import disparity_metrics

COLUMNS = ("bad2", "bad4", "avgerr")


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left, right (uint8 RGB) and ground truth (NaN = unknown) of the Middlebury motorcycle pair."""
    frame = next(Motorcycle(Path(Motorcycle.NAME)).frames())
    return frame.left, frame.right, frame.ground_truth


def pool_frames(directory: Path, count: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    frames = []
    for path in sorted(directory.glob("*.npz"))[:count]:
        with np.load(path) as stored:
            frames.append((stored["left"], stored["right"], stored["disparity"].astype(np.float32)))
    return frames


def score(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], matcher: StereoMatcher, *,
          sgbm_range: int) -> dict[str, dict[str, float]]:
    """Mean bad-2, bad-4, avgerr per method over ``frames`` (every GT pixel; missing = wrong)."""
    results: dict[str, list[dict[str, float]]] = {}
    for left, right, truth in frames:
        for result in matcher.stages(left, right):
            results.setdefault(f"stage {result.stage}", []).append(disparity_metrics(result.disparity, truth))
        sgbm = sgbm_disparity(left, right, max_disparity=sgbm_range, channel_order="rgb")
        results.setdefault("SGBM2", []).append(disparity_metrics(sgbm, truth))
    return {name: {key: float(np.mean([m[key] for m in runs])) for key in COLUMNS} for name, runs in results.items()}


def strip_scores(left: np.ndarray, right: np.ndarray, truth: np.ndarray, matcher: StereoMatcher, *,
                 heights: Sequence[int], sgbm_range: int) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`score` per strip height, over the top and bottom full-width strips of that height:
    how accuracy depends on the image's extent (the network's coarse levels see the whole image,
    so a network that only saw short crops can fail on tall images)."""
    image_height = truth.shape[0]
    bad = [height for height in heights if not 1 <= height <= image_height]
    if bad:
        raise ValueError(f"strip heights must lie in [1, {image_height}] (the image's height), got {bad}")
    report = {}
    for height in heights:
        rows = [slice(top, top + height) for top in sorted({0, image_height - height})]
        strips = [tuple(np.ascontiguousarray(image[window]) for image in (left, right, truth)) for window in rows]
        report[str(height)] = score(strips, matcher, sgbm_range=sgbm_range)
    return report


def run(weights: str, *, pool: Path | None, frames: int, strip_heights: Sequence[int] = ()) -> dict[str, Any]:
    report: dict[str, Any] = {"weights": weights}
    left, right, truth = motorcycle()
    matcher = StereoMatcher(weights=weights, max_disparity=128)
    report["metadata"] = matcher.metadata
    sgbm_range = int(16 * np.ceil(np.nanmax(truth) / 16))
    report["motorcycle"] = score([(left, right, truth)], matcher, sgbm_range=sgbm_range)
    report["motorcycle_sgbm_range"] = sgbm_range
    if strip_heights:
        report["motorcycle_strips"] = strip_scores(left, right, truth, matcher, heights=strip_heights,
                                                   sgbm_range=sgbm_range)
    if pool is not None:
        report["synthetic"] = score(pool_frames(pool, frames), matcher, sgbm_range=128)
        report["synthetic_frames"] = min(frames, len(list(pool.glob("*.npz"))))
    return report


def format_table(report: dict[str, Any]) -> str:
    datasets = [name for name in ("synthetic", "motorcycle") if name in report]
    header = " | ".join(f"{dataset} {column}" for dataset in datasets for column in ("bad-2 %", "bad-4 %", "avgerr"))
    lines = [f"| method | {header} |", "|---|" + "---|" * (3 * len(datasets))]
    for method in report[datasets[0]]:
        cells = [f"{report[d][method][c]:.2f}" for d in datasets for c in COLUMNS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    strips = report.get("motorcycle_strips")
    if strips:
        stages = list(next(iter(strips.values())))
        lines += ["", "motorcycle bad-4 % by strip height (full width, top and bottom strips averaged):", "",
                  "| rows | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
        lines += [f"| {height} | " + " | ".join(f"{strips[height][stage]['bad4']:.2f}" for stage in stages) + " |"
                  for height in strips]
    return "\n".join(lines)
