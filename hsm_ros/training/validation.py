"""Validation during training: held-out whole frames through the inference path, scored as
``hsm_eval`` scores them (:data:`hsm_ros.evaluation.report.SCORERS`, the dataset's own metrics:
bad-N for Middlebury and generic sets, D1 for KITTI), and the snapshot rule."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..datasets import Benchmark, Frame
from ..evaluation.report import SCORERS, predictions
from ..inference.matcher import StereoMatcher
from ..model import HSMNet

#: The metric the snapshot rule and the curves follow, per benchmark (stage 3, all pixels).
HEADLINE: dict[str, str] = {"generic": "bad4", "middlebury": "bad4", "kitti": "D1-all"}
#: What the synthetic pool's validation keeps (its history layout, read by the curves).
POOL_METRICS = ("bad2", "bad4", "avgerr")
SNAPSHOT_RULE = ("the lowest stage-3 headline error (D1-all for KITTI, bad-4 otherwise) averaged over the "
                 "validation datasets and ranges; without validation datasets, stage-3 bad-4 of the pool's "
                 "validation frames averaged over the ranges")


@dataclass(frozen=True)
class ValidationSet:
    """Held-out frames scored together: ``label`` names them in the history, ``benchmark`` picks
    the metrics. ``within_range``: score only ground truth inside each search range (the synthetic
    pool, whose scenes hold more than the smaller ranges); otherwise every pixel with ground
    truth counts, exactly as ``hsm_eval --max-disparity RANGE`` counts it."""

    label: str
    benchmark: Benchmark
    frames: tuple[Frame, ...]
    within_range: bool = False


def score_stages(network: HSMNet, validation: ValidationSet, *, search_ranges: tuple[int, ...],
                 device: torch.device) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Stages 1-3 of ``validation``'s frames, whole and padded as users run them
    (:class:`StereoMatcher` with its defaults), at each search range (px):
    ``{range: {stage: {region: metrics}}}``, region "all" and, where every frame has a
    non-occlusion mask, "nonocc", metrics as ``hsm_eval`` summarises them. Leaves ``network`` in
    training mode."""
    scorer = SCORERS[validation.benchmark]
    results: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    with_masks = all(frame.nonoccluded is not None for frame in validation.frames)
    for search_range in search_ranges:
        matcher = StereoMatcher(network=network, device=device, max_disparity=search_range)
        records: dict[str, dict[str, list[Any]]] = {}
        for frame in validation.frames:
            inside = frame.ground_truth < search_range if validation.within_range else None
            regions = {"all": inside}
            if with_masks:
                nonoccluded = frame.nonoccluded
                assert nonoccluded is not None  # with_masks: every frame has its mask
                regions["nonocc"] = nonoccluded if inside is None else nonoccluded & inside
            for method, disparity, _ in predictions(frame.left, frame.right, matcher=matcher, sgbm=False):
                stage = method.removeprefix("stage ")
                for region, mask in regions.items():
                    records.setdefault(stage, {}).setdefault(region, []).append(scorer.score(disparity, frame, mask))
        results[str(search_range)] = {stage: {region: scorer.summarise(scored) for region, scored in by_region.items()}
                                      for stage, by_region in records.items()}
    network.train()
    return results


def pool_summary(results: dict[str, dict[str, dict[str, dict[str, float]]]]) -> dict[str, Any]:
    """The synthetic pool's entry of the history: ``{range: {stage: {bad2, bad4, avgerr}}}``."""
    return {search_range: {stage: {key: by_region["all"][key] for key in POOL_METRICS}
                           for stage, by_region in by_stage.items()}
            for search_range, by_stage in results.items()}


def snapshot_score(*, pool: dict[str, Any] | None, datasets: dict[str, Any] | None) -> float:
    """The snapshot rule (:data:`SNAPSHOT_RULE`; lower is better) over one validation's
    ``pool`` entry and ``datasets`` entry (``{label: {"benchmark", "results"}}``)."""
    if datasets:
        return float(np.mean([by_stage["3"]["all"][HEADLINE[entry["benchmark"]]]
                              for entry in datasets.values() for by_stage in entry["results"].values()]))
    if pool:
        return float(np.mean([by_stage["3"]["bad4"] for by_stage in pool.values()]))
    raise ValueError("nothing was validated")


def validation_series(validations: list[tuple[int, dict[str, Any]]]) -> dict[str, list[tuple[int, float]]]:
    """Curves of the pool's bad-4 by step: one per stage for validations keyed by stage (a single
    search range, as older runs recorded them), stage 3 per search range for validations keyed by range."""
    series: dict[str, list[tuple[int, float]]] = {}
    for step, metrics in validations:
        if "3" in metrics and "bad4" in metrics["3"]:
            for stage, values in metrics.items():
                series.setdefault(f"stage {stage}", []).append((step, values["bad4"]))
        else:
            for search_range, by_stage in metrics.items():
                series.setdefault(f"stage 3 at {search_range} px", []).append((step, by_stage["3"]["bad4"]))
    return series


def dataset_series(validations: list[tuple[int, dict[str, Any]]]) -> dict[str, list[tuple[int, float]]]:
    """Curves of each validation dataset's headline metric by step, per stage and search range."""
    series: dict[str, list[tuple[int, float]]] = {}
    for step, entries in validations:
        for label, entry in entries.items():
            metric = HEADLINE[entry["benchmark"]]
            for search_range, by_stage in entry["results"].items():
                for stage, by_region in by_stage.items():
                    name = f"{Path(label).name}: stage {stage} {metric} at {search_range} px"
                    series.setdefault(name, []).append((step, by_region["all"][metric]))
    return series
