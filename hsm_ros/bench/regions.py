"""``hsm_bench regions``: far vehicles refined at full resolution inside a budget where the
whole-frame plan runs at half scale, against the whole frame at full resolution (the quality
target) and the whole-frame plan the budget allows (the cost target).

In process: hsm_node's serving core (:class:`~hsm_ros.serving.StereoServer`, the real network on
its worker thread, the node's defaults but for the deadline), fed as the node's callbacks feed it;
times are at the server's sink (where the node publishes), without DDS. A region per far vehicle
(60-115 m) comes from the synthetic scene's geometry, as a tracker would send it.
"""

from __future__ import annotations

import math
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..datasets.frame import Frame
from ..datasets.synthetic import FAR_M, driving_scene, far_pixels, far_vehicle_boxes, stereo_rig
from ..evaluation.visualize import colorize_disparity, scene_max_disparity, with_colour_bar
from ..messages import rosbags_messages
from ..precision import machine_report
from ..regions import Region
from ..serving import NodeSettings, StereoServer
from .accuracy import SCENE_FILL

#: First seed of the benchmark's scenes.
REGIONS_SEED = 9000
MESSAGES = rosbags_messages()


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


@dataclass
class _Sink:
    """The server's sink: each frame's answer, account and refined regions; ``done`` per frame."""

    answers: list[dict[str, Any]] = field(default_factory=list)
    done: threading.Semaphore = field(default_factory=lambda: threading.Semaphore(0))

    def __call__(self, context: Any, settings: NodeSettings, stage_done: Any) -> _Output:
        return _Output(self)


class _Output:
    def __init__(self, sink: _Sink) -> None:
        self._sink = sink
        self.answered = False

    def publish(self, result: Any, *, final: bool) -> None:
        self.answered = self.answered or final

    def follow_up(self, result: Any) -> None:
        pass

    def finish(self, answer: Any, info: dict[str, str], *, roi: Any = None) -> None:
        self._sink.answers.append({"disparity": answer.disparity, "info": info})
        self._sink.done.release()


class _Log:
    """The server's log: an error ends the frame it belongs to as a failure of the benchmark."""

    def __init__(self, sink: _Sink) -> None:
        self._sink = sink

    def info(self, text: str) -> None:
        pass

    def warning(self, text: str, *, throttled: bool = False) -> None:
        pass

    def error(self, text: str, *, throttled: bool = False) -> None:
        self._sink.answers.append({"error": text})
        self._sink.done.release()


class _Feed:
    """Frames into a server as hsm_node's callbacks hand them in, one at a time."""

    def __init__(self, server: StereoServer, sink: _Sink) -> None:
        self.server, self.sink = server, sink
        self._stamp_ns = 1_000_000_000

    def send(self, far: FarFrame, *, with_regions: bool) -> dict[str, Any]:
        self._stamp_ns += 100_000_000
        frame, stamp_ns = far.frame, self._stamp_ns
        header = MESSAGES.header(stamp_ns, "camera_left")
        height, width = frame.left.shape[:2]
        assert frame.focal_length is not None and frame.baseline is not None
        if with_regions:
            self.server.add_regions(list(far.regions), stamp_ns=stamp_ns)
        for side, info in zip(("left", "right"), MESSAGES.stereo_camera_infos(
                width=width, height=height, focal_length=frame.focal_length, baseline=frame.baseline,
                header=header)):
            self.server.add_info(side, info)
        self.server.add_image("left", MESSAGES.image(frame.left, encoding="rgb8", header=header))
        self.server.add_image("right", MESSAGES.image(frame.right, encoding="rgb8", header=header))
        if not self.sink.done.acquire(timeout=600):
            raise RuntimeError("the server never answered")
        answer = self.sink.answers[-1]
        if "error" in answer:
            raise RuntimeError(answer["error"])
        return answer


def _far_mask(far: FarFrame) -> np.ndarray:
    """The regions' pixels whose ground truth lies in the far bin."""
    inside = np.zeros(far.frame.ground_truth.shape, bool)
    for region in far.regions:
        inside[region.pixels] = True
    return inside & far_pixels(far.frame)


def _score(frames: Sequence[FarFrame], answers: Sequence[dict[str, Any]]) -> dict[str, Any]:
    far_errors, all_errors, published, scales, refined, skipped = [], [], [], [], 0, 0
    misses = 0
    for far, answer in zip(frames, answers):
        truth = far.frame.ground_truth
        error = np.abs(np.where(np.isfinite(answer["disparity"]), answer["disparity"], np.inf) - truth)
        far_errors.append(error[_far_mask(far)])
        all_errors.append(error[np.isfinite(truth)])
        info = answer["info"]
        published.append(float(info["disparity published ms"]))
        scales.append(f"{info['input scale']}/{info['stage']}")
        misses += info["deadline missed"] == "true"
        refined += int(info.get("regions refined", 0))
        skipped += int(info.get("regions skipped", 0))
    far_error, every_error = np.concatenate(far_errors), np.concatenate(all_errors)
    finite = far_error[np.isfinite(far_error)]
    return {"far_pixels": int(far_error.size), "far_bad4": 100 * float(np.mean(far_error > 4)),
            "far_mean_error_px": float(finite.mean()) if finite.size else math.nan,
            "frame_bad4": 100 * float(np.mean(every_error > 4)),
            "published_ms_median": statistics.median(published), "published_ms_max": max(published),
            "misses": misses, "frames": len(answers), "answers": dict(sorted(
                (each, scales.count(each)) for each in set(scales))), "regions_refined": refined,
            "regions_skipped": skipped}


def regions_benchmark(*, size: tuple[int, int], frames: int, deadlines_ms: Sequence[float] | None,
                      passes: int = 2, max_disparity: int | None = None, figure: Path | None = None) -> dict[str, Any]:
    """The report: the quality target (whole frame at full resolution, no deadline), then per
    deadline the whole-frame plan alone and with the far vehicles' regions; ``passes`` runs of the
    frames per row, the last scored (the earlier ones teach the costs, as a running node learns
    them). Without ``deadlines_ms``: twice and 1.25 times the measured time of the half-scale
    whole frame, budgets the half-scale plan fits and full resolution does not. ``figure``: a PNG of the first
    frame's far vehicles in each row (:func:`regions_figure`)."""
    defaults = NodeSettings.from_values({})
    search = defaults.max_disparity if max_disparity is None else max_disparity
    cases = far_vehicle_frames(size=size, max_disparity=search, count=frames)
    width, height = size
    # Warmed up at the frames' size at every scale the policy may choose, every stage measured.
    sink = _Sink()
    server = StereoServer(NodeSettings.from_values({"warmup_size": f"{width}x{height}", "max_disparity": search}),
                          log=_Log(sink), clock_ns=time.time_ns)
    started = time.monotonic()
    server.configure()
    server.activate(sink)
    feed = _Feed(server, sink)
    rows: list[dict[str, Any]] = []
    try:
        server.change({"deadline_ms": 0.0, "scale_policy": "fixed"})
        full = [[feed.send(case, with_regions=False) for case in cases] for _ in range(passes)][-1]
        rows.append({"name": "whole frame, full resolution, no deadline (quality target)", "deadline_ms": 0.0,
                     **_score(cases, full)})
        print(f"regions: {rows[-1]['name']} done", file=sys.stderr, flush=True)
        pictures = {"full resolution": full[0]["disparity"]}
        if deadlines_ms is None:
            server.change({"input_scale": 0.5})
            half = [feed.send(case, with_regions=False) for case in cases]
            half_ms = statistics.median(float(each["info"]["disparity published ms"]) for each in half)
            deadlines_ms = [round(2 * half_ms), round(1.25 * half_ms)]
            server.change({"input_scale": 1.0})
        server.change({"scale_policy": "auto"})
        for deadline_ms in deadlines_ms:
            server.change({"deadline_ms": float(deadline_ms)})
            for with_regions in (False, True):
                answers = [[feed.send(case, with_regions=with_regions) for case in cases] for _ in range(passes)][-1]
                name = "whole frame and far regions" if with_regions else "whole frame alone (cost target)"
                rows.append({"name": f"{name}, deadline {deadline_ms:g} ms", "deadline_ms": float(deadline_ms),
                             **_score(cases, answers)})
                print(f"regions: {rows[-1]['name']} done", file=sys.stderr, flush=True)
                pictures[f"{'with regions' if with_regions else 'whole frame alone'}, {deadline_ms:g} ms"] = \
                    answers[0]["disparity"]
    finally:
        server.deactivate()
        server.cleanup()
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
             f"regions, the last of {report['passes']} passes per row scored; {report['wall_s']} s.", "",
             "| run | far bad-4 % (regions) | far mean error px | frame bad-4 % | published ms median / max | "
             "late | answers (input scale/stage: frames) | regions refined / skipped |",
             "|---|---|---|---|---|---|---|---|"]
    for row in report["rows"]:
        answers = ", ".join(f"{key}: {count}" for key, count in row["answers"].items())
        lines.append(f"| {row['name']} | {row['far_bad4']:.1f} | {row['far_mean_error_px']:.2f} | "
                     f"{row['frame_bad4']:.1f} | {row['published_ms_median']:.0f} / {row['published_ms_max']:.0f} | "
                     f"{row['misses']} of {row['frames']} | {answers} | {row['regions_refined']} / "
                     f"{row['regions_skipped']} |")
    return "\n".join(lines) + "\n"
