"""Score the matcher's stages (and optionally OpenCV SGBM) on any dataset's ground truth, with
the metrics of the dataset's benchmark; write report.json, report.md and figures."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from ..datasets import Dataset, Frame
from ..inference.matcher import StereoMatcher
from . import visualize
from .metrics import depth_range_metrics, disparity_metrics, kitti_counts, middlebury_metrics
from .recorded import RecordedStages
from .sgbm import sgbm_disparity


@dataclass(frozen=True)
class Scorer:
    """One benchmark's way to score an image (``score(prediction, frame, mask)``, mask None =
    every ground-truth pixel) and to sum a dataset up (``summarise(records)``); ``columns`` maps
    the summary's keys to table headers."""

    columns: dict[str, str]
    score: Callable[[np.ndarray, Frame, np.ndarray | None], Any]
    summarise: Callable[[list[Any]], dict[str, float]]


def _mean(values: list[float]) -> float:
    """Mean over frames, skipping undefined (NaN) values; an infinite quantile stays infinite."""
    defined = [value for value in values if value is not None and not math.isnan(value)]
    return float(np.mean(defined)) if defined else float("nan")


def mean_per_key(records: list[dict[str, float]]) -> dict[str, float]:
    """Per-image metrics averaged over the images that have evaluated pixels (as Middlebury
    averages over images); {} if none has."""
    scored = [record for record in records if record["pixels"]]
    if not scored:
        return {}
    return {key: _mean([record[key] for record in scored]) for key in scored[0] if key != "pixels"}


SCORERS: dict[str, Scorer] = {
    "generic": Scorer(
        {"bad1": "bad-1 %", "bad2": "bad-2 %", "bad4": "bad-4 %", "avgerr": "avgerr px", "rms": "rms px",
         "A50": "A50", "A90": "A90", "A95": "A95", "A99": "A99", "D1": "D1 %", "density": "density %"},
        lambda prediction, frame, mask: disparity_metrics(prediction, frame.ground_truth, mask), mean_per_key),
    "middlebury": Scorer(
        {"bad0.5": "bad-0.5 %", "bad1": "bad-1 %", "bad2": "bad-2 %", "bad4": "bad-4 %", "invalid": "invalid %",
         "avgerr": "avgerr px", "rms": "rms px", "A50": "A50", "A90": "A90", "A95": "A95", "A99": "A99"},
        lambda prediction, frame, mask: middlebury_metrics(prediction, frame.ground_truth, mask,
                                                           max_disparity=frame.max_disparity), mean_per_key),
    "kitti": Scorer(
        {"D1-bg": "D1-bg %", "D1-fg": "D1-fg %", "D1-all": "D1-all %", "Out-3": "Out-3 px %", "avgerr": "avgerr px",
         "density": "density %"},
        lambda prediction, frame, mask: kitti_counts(prediction, frame.ground_truth, mask, foreground=frame.foreground),
        lambda records: sum(records[1:], records[0]).rates()),
}
REGION_TITLES = {"all": "all pixels with ground truth", "nonocc": "non-occluded pixels"}


def sgbm_range(matcher: StereoMatcher) -> int:
    """SGBM searches what the network searches, in input pixels."""
    return round(matcher.network_max_disparity / matcher.scale)


def predictions(left: np.ndarray, right: np.ndarray, *, matcher: StereoMatcher, sgbm: bool
                ) -> list[tuple[str, np.ndarray, float]]:
    """``(method, disparity (H, W) float32, latency s)`` for every stage, then SGBM2 if asked;
    ``left``/``right`` uint8 RGB ``(H, W, 3)``."""
    found = [(f"stage {result.stage}", result.disparity, result.latency_s)
             for result in matcher.stages(left, right, channel_order="rgb")]
    if sgbm:
        started = cv2.getTickCount()
        disparity = sgbm_disparity(left, right, max_disparity=sgbm_range(matcher), channel_order="rgb")
        found.append(("SGBM2", disparity, (cv2.getTickCount() - started) / cv2.getTickFrequency()))
    return found


def evaluate(dataset: Dataset, *, matcher: StereoMatcher | None = None, recorded: RecordedStages | None = None,
             out: str | Path, sgbm: bool = False, max_frames: int | None = None) -> dict[str, Any]:
    """Score every stage of ``matcher`` (or every disparity a bag has ``recorded``: give one) on
    every frame with ``dataset.benchmark``'s metrics, over all pixels and, where frames have a
    mask, non-occluded ones (plus depth ranges where frames have camera geometry); write
    report.json, report.md, first_frame.png (and errors_by_range.png) to ``out``."""
    if (matcher is None) == (recorded is None):
        raise ValueError("evaluate needs a matcher or recorded disparities, one of the two")
    if recorded is not None and sgbm:
        raise ValueError("SGBM is scored beside a matcher's stages, not beside recorded disparities")

    def predict(frame: Frame) -> list[tuple[str, np.ndarray, float]]:
        if recorded is not None:
            return recorded(frame)
        assert matcher is not None  # one of the two, checked above
        return predictions(frame.left, frame.right, matcher=matcher, sgbm=sgbm)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scorer = SCORERS[dataset.benchmark]
    records: dict[str, dict[str, list[Any]]] = {}
    ranges: dict[str, list[dict[str, dict[str, float]]]] = {}
    latencies: dict[str, list[float]] = {}
    first_frame: dict[str, np.ndarray] = {}
    count = 0
    for frame in tqdm(dataset.frames(max_frames=max_frames), desc="frames", unit="frame"):
        for name, disparity, latency in predict(frame):
            regions = records.setdefault(name, {})
            regions.setdefault("all", []).append(scorer.score(disparity, frame, None))
            if frame.nonoccluded is not None:
                regions.setdefault("nonocc", []).append(scorer.score(disparity, frame, frame.nonoccluded))
            if frame.focal_length is not None and frame.baseline is not None:
                ranges.setdefault(name, []).append(depth_range_metrics(
                    disparity, frame.ground_truth, focal_length=frame.focal_length, baseline=frame.baseline))
            latencies.setdefault(name, []).append(latency)
            if count == 0:
                first_frame[name] = disparity
        if count == 0:
            first_frame["ground truth"] = frame.ground_truth
            first_frame["left"] = frame.left
        count += 1
    if count == 0:
        raise ValueError(f"{dataset.path}: no frame with both images and ground truth")
    methods: dict[str, Any] = {}
    for name, regions in records.items():
        methods[name] = {region: scorer.summarise(region_records) for region, region_records in regions.items()}
        if name in ranges:
            methods[name]["ranges"] = _summarise_ranges(ranges[name])
        methods[name]["latency_s"] = {"p50": float(np.percentile(latencies[name], 50)),
                                      "max": float(np.max(latencies[name]))}
    report: dict[str, Any] = {
        "dataset": str(dataset.path), "format": dataset.format, "benchmark": dataset.benchmark, "frames": count,
        "methods": methods, **_source(matcher, recorded), "skipped": dataset.skipped(),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    (out / "report.md").write_text(format_report(report) + "\n")
    _first_frame_figure(first_frame, out, max_disparity=report["max_disparity"])
    if ranges:
        _errors_by_range_figure(report, out)
    return report


def _source(matcher: StereoMatcher | None, recorded: RecordedStages | None) -> dict[str, Any]:
    """What the report's disparities come from: the matcher's range, scale and precision, or the recording."""
    if recorded is not None:
        return {"recorded": str(recorded.path), "max_disparity": recorded.max_disparity}
    assert matcher is not None
    return {"max_disparity": matcher.network_max_disparity / matcher.scale, "scale": matcher.scale,
            "precision": matcher.precision, "backend": matcher.backend}


def _summarise_ranges(frames: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    """Per depth range, the metrics averaged over the frames with pixels in it ({} if none)."""
    return {bin_name: mean_per_key([frame[bin_name] for frame in frames]) for bin_name in frames[0]}


def _milliseconds(seconds: float) -> str:
    """A latency cell: milliseconds, or - where none was measured (recorded disparities)."""
    return "-" if math.isnan(seconds) else f"{seconds * 1e3:.0f}"


def format_report(report: dict[str, Any]) -> str:
    columns = SCORERS[report["benchmark"]].columns
    source = (f"the disparities recorded in {report['recorded']} (largest bin {report['max_disparity']:g} px)"
              if "recorded" in report else f"search range {report['max_disparity']:g} px, input scale "
              f"{report['scale']:g}, precision {report['precision']}, backend {report['backend']}")
    lines = [f"# Evaluation of {report['dataset']} ({report['format']})", "",
             f"{report['frames']} frames, {source}, "
             f"{report['benchmark']} metrics. A missing prediction counts as wrong"
             + (" (after KITTI's background interpolation)." if report["benchmark"] == "kitti" else ".")]
    first = next(iter(report["methods"].values()))
    for region in (region for region in REGION_TITLES if region in first):
        lines += ["", f"Over {REGION_TITLES[region]}:", "",
                  "| method | " + " | ".join(columns.values()) + " | latency p50 ms |",
                  "|---|" + "---|" * (len(columns) + 1)]
        for name, method in report["methods"].items():
            metrics = method[region]
            lines.append(f"| {name} | " + " | ".join(f"{metrics.get(key, float('nan')):.2f}" for key in columns)
                         + f" | {_milliseconds(method['latency_s']['p50'])} |")
    if "ranges" in first:
        lines += ["", "By ground-truth depth (bad-4 % / avgerr px):", "",
                  "| method | " + " | ".join(first["ranges"]) + " |", "|---|" + "---|" * len(first["ranges"])]
        for name, method in report["methods"].items():
            cells = [f"{m['bad4']:.1f} / {m['avgerr']:.2f}" if m else "-" for m in method["ranges"].values()]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    skipped = report.get("skipped", [])
    if skipped:
        lines += ["", f"{len(skipped)} inputs of the dataset gave no frame:", "",
                  *(f"- {reason}" for reason in skipped)]
    return "\n".join(lines)


def _first_frame_figure(first: dict[str, np.ndarray], out: Path, *, max_disparity: float) -> None:
    pyplot = visualize.pyplot()
    names = [name for name in first if name not in ("left", "ground truth")]
    figure, axes = pyplot.subplots(2, len(names) + 1, figsize=(4 * (len(names) + 1), 6), squeeze=False)
    axes[0, 0].imshow(first["left"])
    axes[0, 0].set_title("left")
    axes[1, 0].imshow(first["ground truth"], cmap="turbo", vmin=0, vmax=max_disparity)
    axes[1, 0].set_title("ground truth")
    for column, name in enumerate(names, start=1):
        axes[0, column].imshow(first[name], cmap="turbo", vmin=0, vmax=max_disparity)
        axes[0, column].set_title(name)
        error = np.abs(first[name] - first["ground truth"])
        error[~np.isfinite(first[name]) & np.isfinite(first["ground truth"])] = 8.0
        image = axes[1, column].imshow(error, cmap="magma", vmin=0, vmax=8)
        axes[1, column].set_title(f"{name}: |error| px (missing = 8)")
    figure.colorbar(image, ax=axes[1, -1], fraction=0.04)
    for axis in axes.flat:
        axis.axis("off")
    figure.tight_layout()
    figure.savefig(out / "first_frame.png", dpi=80)
    pyplot.close(figure)


def _errors_by_range_figure(report: dict[str, Any], out: Path) -> None:
    pyplot = visualize.pyplot()
    methods = list(report["methods"])
    bins = ["all", *next(iter(report["methods"].values()))["ranges"]]
    figure, axes = pyplot.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / len(methods)
    for offset, name in enumerate(methods):
        method = report["methods"][name]
        values = [method["all"]] + [method["ranges"][b] for b in bins[1:]]
        for axis, key in zip(axes, ("bad4", "avgerr")):
            axis.bar(np.arange(len(bins)) + offset * width, [v.get(key, np.nan) for v in values], width, label=name)
    for axis, label in zip(axes, ("bad-4.0 (%)", "avgerr (px)")):
        axis.set_xticks(np.arange(len(bins)) + 0.4 - width / 2, bins)
        axis.set_ylabel(label)
        axis.legend()
    figure.suptitle("error per method and ground-truth depth range")
    figure.tight_layout()
    figure.savefig(out / "errors_by_range.png", dpi=80)
    pyplot.close(figure)
