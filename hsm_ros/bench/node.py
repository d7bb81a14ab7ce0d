"""End-to-end latency of hsm_node through real DDS, beside the matcher's own time.

The node runs as its own process (the installed ``hsm_node``); this process publishes each
frame, waits for its ``disparity``, and records when every stage topic arrived. The matcher
alone runs the same frames in this process first, so the difference is the node's overhead
(conversion, DDS transport both ways, scheduling).
"""

from __future__ import annotations

import os
import platform
from typing import Any

import numpy as np
from tqdm import tqdm

from ..datasets.frame import Frame
from ..matcher import StereoMatcher
from ..metrics import disparity_metrics
from ..model import STAGES
from ..ros.client import NodeProcess, RosSession, StereoClient
from ..ros.convert import disparity_array, header_stamp_ns, stereo_camera_infos
from ..ros.outputs import OUTPUT_TYPES

RELIABLE_INPUTS = ("left/image_rect", "right/image_rect", "left/camera_info", "right/camera_info")
MEASURED = ("disparity", *(f"disparity/stage_{stage}" for stage in STAGES[1:]))


def percentiles(values: list[float], points: tuple[int, ...] = (50, 90, 99)) -> dict[str, float]:
    if not values:
        return {f"p{point}": float("nan") for point in points}
    return {f"p{point}": float(np.percentile(values, point)) for point in points}


def matcher_latencies(frames: list[Frame], *, weights: str, max_disparity: int | None, warmup: int
                      ) -> dict[int, list[float]]:
    """Per stage, the matcher's time from the call to the result (seconds), after ``warmup`` frames."""
    matcher = StereoMatcher(weights=weights, **({} if max_disparity is None else {"max_disparity": max_disparity}))
    latencies: dict[int, list[float]] = {stage: [] for stage in STAGES[1:]}
    for index, frame in enumerate(tqdm(frames, desc="matcher alone", unit="frame")):
        for result in matcher.stages(frame.left, frame.right):
            if index >= warmup:
                latencies[result.stage].append(result.latency_s)
    return latencies


def node_latencies(
    frames: list[Frame], *, weights: str, max_disparity: int | None, deadline_ms: float, warmup: int,
    timeout_s: float = 60
) -> dict[str, Any]:
    """Run hsm_node in its own process and time every frame through DDS, one frame at a time;
    score what the subscriber receives against each frame's ground truth. ``max_disparity`` None
    leaves the node's default."""
    # Reliable input, so that no frame is lost on the way and every one is measured (best effort,
    # the node's default, may drop a camera-sized image between processes).
    arguments = ["-p", f"weights:={weights}", "-p", f"deadline_ms:={float(deadline_ms)}"]
    for topic in RELIABLE_INPUTS:
        arguments += ["-p", f"qos_overrides./{topic}.subscription.reliability:=reliable"]
    if max_disparity is not None:
        arguments += ["-p", f"max_disparity:={max_disparity}"]
    session = RosSession()
    node = NodeProcess(session, arguments)
    stage_latencies: dict[int, list[float]] = {stage: [] for stage in STAGES[1:]}
    scores: dict[str, list[dict[str, float]]] = {}
    final_latencies: list[float] = []
    final_stages: list[int] = []
    lost = 0
    try:
        # Only what is measured: the node computes its other outputs only for a subscriber.
        client = StereoClient(session, outputs={topic: OUTPUT_TYPES[topic] for topic in MEASURED})
        client.wait_for_subscribers(timeout_s=timeout_s)
        height, width = frames[0].left.shape[:2]
        infos = stereo_camera_infos(width=width, height=height, focal_length=width, baseline=0.1)
        for index, frame in enumerate(tqdm(frames, desc=f"node, deadline {deadline_ms:g} ms", unit="frame")):
            stamp_ns = (index + 1) * 100_000_000
            published_at = client.publish_pair(frame.left, frame.right, stamp_ns, infos=infos)
            try:
                client.wait_for("disparity", index + 1 - lost, timeout_s=timeout_s)
            except TimeoutError:
                lost += 1  # best effort: a frame may be lost on the way; the run goes on
                continue
            if index < warmup:
                continue
            arrivals = {}
            for stage in STAGES[1:]:
                for message, received_at in client.received[f"disparity/stage_{stage}"]:
                    if header_stamp_ns(message.header) == stamp_ns:
                        arrivals[stage] = received_at - published_at
                        scores.setdefault(f"stage {stage}", []).append(
                            disparity_metrics(disparity_array(message), frame.ground_truth))
            for stage, latency in arrivals.items():
                stage_latencies[stage].append(latency)
            final, received_at = client.received["disparity"][-1]
            final_latencies.append(received_at - published_at)
            final_stages.append(max(arrivals))
            scores.setdefault("disparity", []).append(disparity_metrics(disparity_array(final), frame.ground_truth))
    finally:
        node.stop()
        session.close()
    if lost == len(frames):
        raise TimeoutError(f"hsm_node answered none of {len(frames)} frames; its log ends:\n{node.log[-2000:]}")
    accuracy = {name: {key: float(np.mean([m[key] for m in runs])) for key in ("bad2", "bad4", "avgerr")}
                for name, runs in scores.items()}
    return {"stages": stage_latencies, "final": final_latencies, "final_stages": final_stages, "lost": lost,
            "accuracy": accuracy}


def run(frames: list[Frame], *, weights: str, max_disparity: int | None, deadlines_ms: list[float], warmup: int
        ) -> dict:
    """The whole benchmark: the matcher alone, then the node once per deadline."""
    alone = matcher_latencies(frames, weights=weights, max_disparity=max_disparity, warmup=warmup)
    report: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count()},
        "frames": len(frames) - warmup,
        "size": list(frames[0].left.shape[:2]),
        "max_disparity": max_disparity if max_disparity is not None else "node default",
        "matcher": {stage: percentiles(values) for stage, values in alone.items()},
        "node": {},
    }
    for deadline_ms in deadlines_ms:
        measured = node_latencies(frames, weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                                  warmup=warmup)
        overshoot = [latency - deadline_ms / 1e3 for latency in measured["final"]] if deadline_ms > 0 else []
        report["node"][deadline_ms] = {
            "stages": {stage: percentiles(values) for stage, values in measured["stages"].items()},
            "overhead_p50": {
                stage: percentiles(values)["p50"] - report["matcher"][stage]["p50"]
                for stage, values in measured["stages"].items() if values
            },
            "final_stage_share": {
                stage: measured["final_stages"].count(stage) / max(1, len(measured["final_stages"]))
                for stage in STAGES[1:]
            },
            "deadline_overshoot_p99": percentiles(overshoot)["p99"] if overshoot else None,
            "frames_lost": measured["lost"],
            "frames_answered": len(frames) - measured["lost"],
            "accuracy": measured["accuracy"],
        }
    return report


def format_table(report: dict) -> str:
    """The report as a Markdown table (milliseconds)."""
    height, width = report["size"]
    lines = [
        f"hsm_node end to end through DDS vs the matcher alone: {width}x{height}, D={report['max_disparity']}, "
        f"{report['frames']} frames, {report['machine']['cpus']} CPUs, {report['machine']['platform']}",
        "",
        "| deadline ms | stage | matcher p50 | node p50 | node p90 | node p99 | overhead p50 | final share |"
        " overshoot p99 | frames lost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for deadline_ms, node in report["node"].items():
        overshoot = "-" if node["deadline_overshoot_p99"] is None else f"{node['deadline_overshoot_p99'] * 1e3:.1f}"
        for stage in STAGES[1:]:
            measured = node["stages"][stage]
            overhead = node["overhead_p50"].get(stage, float("nan"))
            lines.append(
                f"| {deadline_ms:g} | {stage} | {report['matcher'][stage]['p50'] * 1e3:.1f} | "
                f"{measured['p50'] * 1e3:.1f} | {measured['p90'] * 1e3:.1f} | {measured['p99'] * 1e3:.1f} | "
                f"{overhead * 1e3:.1f} | {node['final_stage_share'][stage]:.0%} | {overshoot} | {node['frames_lost']} |"
            )
    lines += ["", "What the subscriber received, against each frame's ground truth (every pixel with ground truth):", "",
              "| deadline ms | topic | bad-2 % | bad-4 % | avgerr px |", "|---|---|---|---|---|"]
    for deadline_ms, node in report["node"].items():
        for name, values in node["accuracy"].items():
            topic = "disparity" if name == "disparity" else f"disparity/stage_{name.split()[-1]}"
            lines.append(f"| {deadline_ms:g} | {topic} | {values['bad2']:.1f} | {values['bad4']:.1f} | "
                         f"{values['avgerr']:.2f} |")
    return "\n".join(lines)
