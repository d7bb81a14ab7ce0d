"""``hsm_bench regions``: far vehicles refined at full resolution inside a budget where the
whole-frame plan runs at half scale, against the whole frame at full resolution (the quality
target) and the whole-frame plan the budget allows (the cost target).

hsm_node runs in its own process with its defaults but for the deadline (:class:`NodeUnderTest`),
frames and their regions go to it through DDS one at a time, and the latency is taken where a
subscriber takes it. A region per far vehicle (60-115 m) comes from the synthetic scene's
geometry, as a tracker would send it
(:func:`~hsm_ros.datasets.synthetic.far_vehicle_boxes`).
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from ..datasets.frame import Frame
from ..datasets.synthetic import FAR_M, driving_scene, far_pixels, far_vehicle_boxes, stereo_rig
from ..evaluation.visualize import colorize_disparity, scene_max_disparity, with_colour_bar
from ..inference.checkpoint import default_weights_path
from ..inference.precision import machine_report, machine_text
from ..regions import Region
from ..serving import NodeSettings
from .accuracy import SCENE_FILL
from .node import NodeUnderTest, percentiles

#: First seed of the benchmark's scenes.
REGIONS_SEED = 9000


@dataclass(frozen=True)
class FarFrame:
    """A rendered frame and a region per far vehicle in it."""

    frame: Frame
    regions: tuple[Region, ...]


def far_vehicle_frames(*, size: tuple[int, int], max_disparity: float, count: int,
                       seed: int = REGIONS_SEED) -> list[FarFrame]:
    """``count`` driving frames at ``size`` (W, H), made for disparities to ~90 % of
    ``max_disparity``, each showing at least one far vehicle, with a region per far vehicle
    (:func:`~hsm_ros.datasets.synthetic.far_vehicle_boxes`)."""
    width, height = size
    focal_length, baseline, nearest_m = stereo_rig(width=width, height=height,
                                                   max_disparity=SCENE_FILL * max_disparity)
    frames: list[FarFrame] = []
    scene_seed = seed
    while len(frames) < count:
        scene = driving_scene(rng=np.random.default_rng(scene_seed), nearest_m=nearest_m)
        frame = scene.render(width=width, height=height, focal_length=focal_length, baseline=baseline,
                             noise=1.0, seed=scene_seed)
        boxes = far_vehicle_boxes(scene, frame)
        if boxes:
            frames.append(FarFrame(frame, tuple(Region(x=x, y=y, width=w, height=h) for x, y, w, h in boxes)))
        scene_seed += 1
    return frames


def _far_mask(far: FarFrame) -> np.ndarray:
    """The regions' pixels whose ground truth lies in the far bin."""
    inside = np.zeros(far.frame.ground_truth.shape, bool)
    for region in far.regions:
        inside[region.pixels] = True
    return inside & far_pixels(far.frame)


def _score(frames: Sequence[FarFrame], answers: Sequence[tuple[np.ndarray, dict[str, str], float]],
           deadline_ms: float) -> dict[str, Any]:
    """A row: far bad-4 and mean error inside the regions, the whole frame's bad-4 (pixels pooled
    over the frames), the latency at the subscriber, and what answered."""
    far_errors, all_errors, latencies_ms, answered = [], [], [], []
    refined = skipped = 0
    for far, (disparity, info, latency_s) in zip(frames, answers):
        truth = far.frame.ground_truth
        error = np.abs(np.where(np.isfinite(disparity), disparity, np.inf) - truth)
        far_errors.append(error[_far_mask(far)])
        all_errors.append(error[np.isfinite(truth)])
        latencies_ms.append(latency_s * 1e3)
        answered.append(f"{info['input scale']}/{info['stage']}")
        refined += int(info.get("regions refined", 0))
        skipped += int(info.get("regions skipped", 0))
    far_error, every_error = np.concatenate(far_errors), np.concatenate(all_errors)
    finite = far_error[np.isfinite(far_error)]
    return {"far_pixels": int(far_error.size), "far_bad4": 100 * float(np.mean(far_error > 4)),
            "far_mean_error_px": float(finite.mean()) if finite.size else math.nan,
            "frame_bad4": 100 * float(np.mean(every_error > 4)), "latency_ms": percentiles(latencies_ms),
            "late": sum(latency > deadline_ms for latency in latencies_ms) if deadline_ms > 0 else 0,
            "frames": len(answers), "answers": {each: answered.count(each) for each in sorted(set(answered))},
            "regions_refined": refined, "regions_skipped": skipped}


def _node_rows(cases: Sequence[FarFrame], *, weights: str, max_disparity: int, deadline_ms: float,
               parameters: dict[str, str], passes: int, regions: Sequence[bool]) -> list[list[Any]]:
    """One hsm_node process through DDS: ``passes`` runs of the frames per entry of ``regions``
    (with the frames' regions or without), the last of each kept."""
    node = NodeUnderTest(weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                         parameters=parameters, stage_topics=False, timeout_s=300, keep_answers=True)
    kept = []
    try:
        for with_regions in regions:
            for index in range(passes):
                node.answers.clear()
                label = (f"deadline {deadline_ms:g} ms" if deadline_ms > 0 else "no deadline") + \
                    (", regions" if with_regions else "") + f", pass {index + 1} of {passes}"
                for case in tqdm(cases, desc=label, unit="frame"):
                    node.measure(case.frame, regions=case.regions if with_regions else ())
            if node.lost:
                raise TimeoutError(f"hsm_node lost {node.lost} of {node.sent} frames")
            kept.append(list(node.answers))
    finally:
        node.close()
    return kept


def regions_benchmark(*, size: tuple[int, int], frames: int, deadlines_ms: Sequence[float] | None,
                      passes: int = 2, max_disparity: int | None = None, figure: Path | None = None) -> dict[str, Any]:
    """The report: the quality target (hsm_node at full resolution, no deadline), then per
    deadline the node's defaults with the whole frame alone and with the far vehicles' regions;
    ``passes`` runs of the frames per row, the last scored (the earlier ones teach the costs, as a
    running node learns them). Without ``deadlines_ms``: twice and 1.25 times the node's time at
    half scale, budgets the half-scale plan fits and full resolution does not. ``figure``: a PNG of
    the first frame's far vehicles in each row (:func:`regions_figure`)."""
    search = NodeSettings.from_values({}).max_disparity if max_disparity is None else max_disparity
    cases = far_vehicle_frames(size=size, max_disparity=search, count=frames)
    width, height = size
    weights = str(default_weights_path())
    warm = {"warmup_size": f"{width}x{height}"}
    started = time.monotonic()
    rows: list[dict[str, Any]] = []
    [full] = _node_rows(cases, weights=weights, max_disparity=search, deadline_ms=0.0,
                        parameters={**warm, "scale_policy": "fixed"}, passes=passes, regions=(False,))
    rows.append({"name": "whole frame, full resolution, no deadline (quality target)", "deadline_ms": 0.0,
                 **_score(cases, full, 0.0)})
    pictures = {"full resolution": full[0][0]}
    if deadlines_ms is None:
        [half] = _node_rows(cases, weights=weights, max_disparity=search, deadline_ms=0.0,
                            parameters={**warm, "scale_policy": "fixed", "input_scale": "0.5"}, passes=1,
                            regions=(False,))
        half_ms = statistics.median(latency * 1e3 for *_, latency in half)
        deadlines_ms = [round(2 * half_ms), round(1.25 * half_ms)]
    for deadline_ms in deadlines_ms:
        alone, refined = _node_rows(cases, weights=weights, max_disparity=search, deadline_ms=float(deadline_ms),
                                    parameters=warm, passes=passes, regions=(False, True))
        for name, answers in (("whole frame alone (cost target)", alone), ("whole frame and far regions", refined)):
            rows.append({"name": f"{name}, deadline {deadline_ms:g} ms", "deadline_ms": float(deadline_ms),
                         **_score(cases, answers, float(deadline_ms))})
        pictures[f"whole frame alone, {deadline_ms:g} ms"] = alone[0][0]
        pictures[f"with regions, {deadline_ms:g} ms"] = refined[0][0]
    if figure is not None:
        regions_figure(cases[0], pictures, figure)
    return {"size": f"{width}x{height}", "max_disparity": search, "frames": frames, "passes": passes,
            "regions": sum(len(case.regions) for case in cases), "far_m": FAR_M, "rows": rows,
            "wall_s": round(time.monotonic() - started, 1), "machine": machine_report()}


def regions_figure(case: FarFrame, disparities: dict[str, np.ndarray], path: Path, *, zoom: int = 3,
                   context: int = 48) -> None:
    """``path`` (PNG): the part of ``case``'s frame around its far vehicles, ``zoom`` times, as the
    left image and then each named disparity, every one in the ground truth's colour scale there,
    the regions outlined."""
    height, width = case.frame.ground_truth.shape
    x0 = max(0, min(region.x for region in case.regions) - context)
    y0 = max(0, min(region.y for region in case.regions) - context)
    x1 = min(width, max(region.x + region.width for region in case.regions) + context)
    y1 = min(height, max(region.y + region.height for region in case.regions) + context)
    window = (slice(y0, y1), slice(x0, x1))
    top = scene_max_disparity(case.frame.ground_truth[window])
    panels = [("left image", cv2.cvtColor(case.frame.left[window], cv2.COLOR_RGB2BGR)),
              ("ground truth", colorize_disparity(case.frame.ground_truth[window], top)),
              *((name, colorize_disparity(values[window], top)) for name, values in disparities.items())]
    rows = []
    for name, panel in panels:
        panel = cv2.resize(panel, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
        for region in case.regions:
            corner = ((region.x - x0) * zoom, (region.y - y0) * zoom)
            cv2.rectangle(panel, corner, (corner[0] + region.width * zoom, corner[1] + region.height * zoom),
                          (255, 255, 255), 1)
        cv2.putText(panel, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(panel)
    picture = with_colour_bar(np.concatenate(rows, axis=0), top)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture):
        raise ValueError(f"{path}: could not write the figure")


def regions_table(report: dict[str, Any]) -> str:
    """The report as markdown."""
    lines = [f"Far vehicles ({report['far_m'][0]:g}-{report['far_m'][1]:g} m) at {report['size']}, "
             f"max_disparity {report['max_disparity']}, {report['frames']} frames with {report['regions']} far "
             f"regions, the last of {report['passes']} passes per row scored; hsm_node in its own process, "
             f"latency from publishing the pair to receiving `disparity`; {report['wall_s']} s on "
             f"{machine_text(report['machine'])}.", "",
             "| run | far bad-4 % (regions) | far mean error px | frame bad-4 % | latency ms p50 / p99 | "
             "late | answers (input scale/stage: frames) | regions refined / skipped |",
             "|---|---|---|---|---|---|---|---|"]
    for row in report["rows"]:
        answers = ", ".join(f"{key}: {count}" for key, count in row["answers"].items())
        latency = row["latency_ms"]
        lines.append(f"| {row['name']} | {row['far_bad4']:.1f} | {row['far_mean_error_px']:.2f} | "
                     f"{row['frame_bad4']:.1f} | {latency['p50']:.0f} / {latency['p99']:.0f} | "
                     f"{row['late']} of {row['frames']} | {answers} | {row['regions_refined']} / "
                     f"{row['regions_skipped']} |")
    return "\n".join(lines) + "\n"
