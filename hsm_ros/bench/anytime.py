"""The anytime profile: the error of what a subscriber receives on ``disparity`` against the
deadline, for the node at fixed input scales (the paper's F, H, Q) and under ``scale_policy:
auto``, through real DDS with hsm_node in its own process.

A frame whose ``disparity`` arrives after the deadline brings the subscriber nothing in time: it
counts as every pixel wrong in the profile's error (and is reported as a miss beside it).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..anytime.calibration import LATE_SHARE_ERROR
from ..datasets.frame import Frame
from ..inference.precision import machine_report
from .accuracy import SCENE_FILL, scene_frames

#: The policies a profile can compare: name -> node parameters.
POLICIES: dict[str, dict[str, str]] = {
    "F": {"scale_policy": "fixed", "input_scale": "1.0"},
    "H": {"scale_policy": "fixed", "input_scale": "0.5"},
    "Q": {"scale_policy": "fixed", "input_scale": "0.25"},
    "auto": {},  # the node's default
}
#: First seed of the profile's scenes (the calibration uses 7000: the profile is measured on others).
ANYTIME_SEED = 8000
#: What the profile ranks by: bad-4 over every ground-truth pixel, as the accuracy table.
METRIC = "bad4"


def profile_frames(*, size: tuple[int, int], max_disparity: int, scenes: int, count: int) -> list[Frame]:
    """``count`` frames cycling over ``scenes`` driving scenes at ``size``, made for disparities to
    ~90 % of ``max_disparity``."""
    width, height = size
    unique = scene_frames("driving", width, height, largest_disparity=SCENE_FILL * max_disparity, count=scenes,
                          seed=ANYTIME_SEED)
    return [unique[index % len(unique)] for index in range(count)]


def run(frames: list[Frame], *, weights: str, max_disparity: int | None, deadlines_ms: Sequence[float],
        policies: Sequence[str], warmup: int, parameters: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Per deadline, one node per policy, side by side: each frame goes to every node in turn
    (the order rotating from frame to frame), so that all policies see the same machine at the
    same time; every node also takes ``parameters`` (e.g. backend and exported). Per cell: the
    error, lateness and (scale, stage) of what the subscriber got, after ``warmup`` frames."""
    from tqdm import tqdm

    from .node import NodeUnderTest

    unknown = sorted(set(policies) - set(POLICIES))
    if unknown or not policies:
        raise ValueError(f"policies must be among {', '.join(POLICIES)}, got {list(policies)}")
    bad = [value for value in deadlines_ms if not value > 0]
    if bad or not deadlines_ms:
        raise ValueError(f"deadlines must be positive (ms), got {list(deadlines_ms)}")
    report: dict[str, Any] = {
        "machine": machine_report(),
        "size": list(frames[0].left.shape[:2]),
        "max_disparity": max_disparity if max_disparity is not None else "node default",
        "parameters": dict(parameters or {}),
        "frames": len(frames) - warmup,
        "warmup": warmup,
        "metric": METRIC,
        "cells": [],
    }
    bar = tqdm(total=len(deadlines_ms) * len(frames) * len(policies), desc="anytime profile", unit="frame")
    cells: dict[tuple[str, float], dict[str, Any]] = {}
    for deadline_ms in deadlines_ms:
        nodes: dict[str, NodeUnderTest] = {}
        try:
            for policy in policies:
                nodes[policy] = NodeUnderTest(weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                                              parameters={**(parameters or {}), **POLICIES[policy]})
            for index, frame in enumerate(frames):
                for turn in range(len(policies)):
                    nodes[policies[(index + turn) % len(policies)]].measure(frame, record=index >= warmup)
                    bar.update(1)
        finally:
            for node in nodes.values():
                node.close()
        for policy, node in nodes.items():
            measured = node.results()
            # Per frame, what the node planned, what came of it and where its time went (the
            # node's timeline, ms): why a cell is what it is.
            timelines = [dict(zip(measured["timeline_ms"], steps)) for steps in zip(*measured["timeline_ms"].values())]
            frames_measured = [{"plan": plan, "published": f"{_scale_name(scale)}{stage}",
                                "lateness_ms": latency * 1e3 - deadline_ms, METRIC: scores[METRIC],
                                "timeline_ms": timeline}
                               for plan, scale, stage, latency, scores, timeline in zip(
                                   measured["final_plans"], measured["final_scales"], measured["final_stages"],
                                   measured["final"], measured["final_scores"], timelines)]
            cells[(policy, deadline_ms)] = {"policy": policy, "deadline_ms": deadline_ms,
                                            **summarise(frames_measured), "frames_lost": measured["lost"],
                                            "frames": frames_measured}
    bar.close()
    report["cells"] = [cells[(policy, deadline_ms)] for policy in policies for deadline_ms in deadlines_ms]
    return report


def summarise(frames: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One cell's numbers from its frames (each as :func:`run` records it: ``published`` (scale
    and stage), ``lateness_ms`` and the metric's error in %): the error on time (a late frame
    counts 100 %), the error of what was received, the miss share, the p99 lateness and how often
    each (scale, stage) was published."""
    if not frames or any(key not in frame for frame in frames for key in ("published", "lateness_ms", METRIC)):
        raise ValueError(f"need frames with published, lateness_ms and {METRIC}, got {list(frames)[:2]}")
    late = [frame["lateness_ms"] > 0 for frame in frames]
    errors = [frame[METRIC] for frame in frames]
    choices: dict[str, int] = {}
    for frame in frames:
        choices[frame["published"]] = choices.get(frame["published"], 0) + 1
    return {
        "error_on_time": float(np.mean([LATE_SHARE_ERROR if miss else error for miss, error in zip(late, errors)])),
        "error_received": float(np.mean(errors)),
        "miss_share": float(np.mean(late)),
        "lateness_p99_ms": float(np.percentile([frame["lateness_ms"] for frame in frames], 99)),
        "choices": dict(sorted(choices.items(), key=lambda item: -item[1])),
    }


def pool(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One report of several runs' frames (their ``--json`` reports): each cell holds every run's
    frames of that policy and deadline, in run order and marked with their ``run`` (1, 2, ...), so
    that the paired comparison pairs frame ``i`` of run ``k`` across the policies and resamples
    the runs as well as the frames. ValueError for reports of different machines, sizes,
    search ranges, node parameters or cells, which do not pool."""
    if not reports:
        raise ValueError("nothing to pool")
    pooled = [index for index, report in enumerate(reports, start=1) if report.get("runs")]
    if pooled:
        raise ValueError(f"report {pooled[0]} is a pool already: pool the runs' own reports")
    first = reports[0]
    for index, report in enumerate(reports[1:], start=2):
        for key in ("machine", "size", "max_disparity", "metric", "warmup", "parameters"):
            if report.get(key, {}) != first.get(key, {}):  # reports before parameters were recorded: none
                raise ValueError(f"report {index} differs from report 1 in {key}: {report.get(key)!r} vs "
                                 f"{first.get(key)!r}")
        keys = [(cell["policy"], cell["deadline_ms"]) for cell in report["cells"]]
        if keys != [(cell["policy"], cell["deadline_ms"]) for cell in first["cells"]]:
            raise ValueError(f"report {index} has other cells (policy, deadline) than report 1: {keys}")
    cells = []
    for position, cell in enumerate(first["cells"]):
        frames = [{**frame, "run": run} for run, report in enumerate(reports, start=1)
                  for frame in report["cells"][position]["frames"]]
        cells.append({"policy": cell["policy"], "deadline_ms": cell["deadline_ms"], **summarise(frames),
                      "frames_lost": sum(report["cells"][position]["frames_lost"] for report in reports),
                      "frames": frames})
    return {**first, "frames": sum(report["frames"] for report in reports), "runs": len(reports), "cells": cells}


def _scale_name(scale: float) -> str:
    return {1.0: "F", 0.5: "H", 0.25: "Q"}.get(scale, f"x{scale:g} ")


def auto_verdict(report: dict[str, Any]) -> tuple[bool | None, list[str]]:
    """Whether auto's on-time error is at or below the best fixed policy's at every deadline, and
    the deadlines where it is not (None when the report lacks auto or every fixed policy)."""
    cells = {(cell["policy"], cell["deadline_ms"]): cell["error_on_time"] for cell in report["cells"]}
    fixed = [policy for policy in ("F", "H", "Q") if any(key[0] == policy for key in cells)]
    if not fixed or not any(key[0] == "auto" for key in cells):
        return None, []
    worse = []
    for (policy, deadline_ms), error in sorted(cells.items(), key=lambda item: item[0][1]):
        if policy != "auto":
            continue
        best = min(cells[(other, deadline_ms)] for other in fixed if (other, deadline_ms) in cells)
        if error > best:
            worse.append(f"{deadline_ms:g} ms: auto {error:.1f} vs best fixed {best:.1f}")
    return not worse, worse


def worse_beyond_chance(report: dict[str, Any]) -> list[str]:
    """The deadlines where auto's paired difference from the best fixed policy
    (:func:`paired_difference`) is above 0 with its whole 95 % interval: auto worse than chance
    explains. The best fixed policy is picked per deadline after the fact, from means that carry
    the frames' (and, in a pool, the runs') noise, so a policy equal to it in distribution is
    literally above it at about half the deadlines where they tie; this is the verdict that tells
    a worse policy from a tie."""
    worse = []
    for deadline_ms in sorted({cell["deadline_ms"] for cell in report["cells"]}):
        difference = paired_difference(report, deadline_ms)
        if difference is not None and difference[2] > 0:
            best, mean, low, high = difference
            worse.append(f"{deadline_ms:g} ms: {mean:+.1f} ({low:+.1f} .. {high:+.1f}) against {best}")
    return worse


def paired_difference(report: dict[str, Any], deadline_ms: float, *, resamples: int = 10_000,
                      seed: int = 0) -> tuple[str, float, float, float] | None:
    """Auto against the best fixed policy at ``deadline_ms``, frame by frame: every node got the
    same frames, so the difference of their on-time errors (a late frame 100 %) is paired. Returns
    (the best fixed policy, the mean difference, the 2.5 and 97.5 percentiles of its bootstrap);
    None where the cells lack auto, a fixed policy or per-frame errors.

    Within one run the bootstrap resamples the frames. That leaves out what differs between runs:
    each run starts its own node processes, and two nodes running the same plan differ by a few ms
    per frame for as long as they run, which near a deadline moves frames between on time and
    late (docs/performance.md). For a :func:`pool` of runs the bootstrap therefore resamples the
    runs, then the frames within each."""
    cells = {cell["policy"]: cell for cell in report["cells"] if cell["deadline_ms"] == deadline_ms}
    fixed = [policy for policy in ("F", "H", "Q") if policy in cells]
    if "auto" not in cells or not fixed:
        return None
    best = min(fixed, key=lambda policy: cells[policy]["error_on_time"])

    def on_time(cell: dict[str, Any]) -> np.ndarray | None:
        frames = cell.get("frames", [])
        if not frames or any(METRIC not in frame for frame in frames):
            return None
        return np.array([LATE_SHARE_ERROR if frame["lateness_ms"] > 0 else frame[METRIC] for frame in frames])

    auto, other = on_time(cells["auto"]), on_time(cells[best])
    if auto is None or other is None or len(auto) != len(other):
        return None
    difference = auto - other
    runs = np.array([frame.get("run", 1) for frame in cells["auto"]["frames"]])
    groups = [difference[runs == run] for run in np.unique(runs)]
    rng = np.random.default_rng(seed)
    if len(groups) == 1:
        picks = rng.integers(0, len(difference), (resamples, len(difference)))
        means = difference[picks].mean(axis=1)
    else:
        # Per slot of a resample, a run drawn at random and its frames resampled on their own.
        chosen = rng.integers(0, len(groups), (resamples, len(groups)))
        sizes = np.array([len(group) for group in groups])
        totals = np.zeros(resamples)
        for slot in range(len(groups)):
            sums = np.stack([group[rng.integers(0, len(group), (resamples, len(group)))].sum(axis=1)
                             for group in groups], axis=1)
            totals += sums[np.arange(resamples), chosen[:, slot]]
        means = totals / sizes[chosen].sum(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return best, float(difference.mean()), float(low), float(high)


def format_table(report: dict[str, Any]) -> str:
    """The profile as markdown: its heading; per deadline and policy the error on time and what
    was published; where a frame's time went (where the node's timeline was recorded); and auto
    against the best fixed policy."""
    lines = [_profile_heading(report), "",
             f"{report['metric']} % of `disparity` at the subscriber, a frame later than the deadline counting as "
             "every pixel wrong (miss share in brackets):", "",
             *_policy_grid(report, _on_time_text),
             "", "What each run published (input scale F/H/Q and last stage: frames) and its p99 lateness "
             "(ms past the deadline, negative = early):", "",
             *_policy_grid(report, _published_text),
             *_timeline_table(report), *_auto_against_fixed(report)]
    return "\n".join(lines)


def _profile_heading(report: dict[str, Any]) -> str:
    """The profile's first line: the scenes, the runs and frames measured, and the machine."""
    height, width = report["size"]
    machine = report["machine"]
    return (f"Anytime profile of hsm_node through DDS: {width}x{height} driving scenes, D={report['max_disparity']}, "
            + (f"{report['runs']} runs pooled, {report['frames']} frames per cell, each run " if report.get("runs")
               else f"{report['frames']} frames per run ")
            + f"after {report['warmup']} warm-up frames, {machine['processor']} "
            f"({' '.join(machine['cpu_flags'])}), {machine['cpus']} CPUs, {machine['platform']}"
            + "".join(f", {name}:={value}" for name, value in report.get("parameters", {}).items()))


def _on_time_text(cell: dict[str, Any]) -> str:
    """A cell's error on time and, in brackets, its miss share."""
    return f"{cell['error_on_time']:.1f} ({cell['miss_share']:.0%})"


def _published_text(cell: dict[str, Any]) -> str:
    """What a cell's run published (frames per input scale and last stage) and its p99 lateness."""
    choices = " ".join(f"{name}: {count}" for name, count in cell["choices"].items())
    return f"{choices}; p99 {cell['lateness_p99_ms']:+.0f}"


def _policy_grid(report: dict[str, Any], text: Callable[[dict[str, Any]], str]) -> list[str]:
    """A markdown table of ``text(cell)`` per deadline (rows, ascending) and policy (columns, in
    the order of the report's cells); "-" where the report has no such cell."""
    policies = list(dict.fromkeys(cell["policy"] for cell in report["cells"]))
    cells = {(cell["policy"], cell["deadline_ms"]): cell for cell in report["cells"]}
    lines = ["| deadline ms | " + " | ".join(policies) + " |", "|---|" + "---|" * len(policies)]
    for deadline_ms in sorted({cell["deadline_ms"] for cell in report["cells"]}):
        row = [text(cells[policy, deadline_ms]) if (policy, deadline_ms) in cells else "-" for policy in policies]
        lines.append(f"| {deadline_ms:g} | " + " | ".join(row) + " |")
    return lines


def _timeline_table(report: dict[str, Any]) -> list[str]:
    """The median of each step of the node's timeline per cell, by deadline (a blank line and a
    title first); empty where a cell's frames lack the timeline."""
    timed = [cell for cell in report["cells"]
             if cell.get("frames") and all("timeline_ms" in frame for frame in cell["frames"])]
    if not timed:
        return []
    steps = list(timed[0]["frames"][0]["timeline_ms"])
    lines = ["", "Where a frame's time went (p50 over the frames of the node's timeline in `disparity/info`, ms; "
             "computed = decoded to the answer's stage, planning included):", "",
             "| deadline ms | policy | " + " | ".join(steps) + " |", "|---|---|" + "---|" * len(steps)]
    for cell in sorted(timed, key=lambda cell: cell["deadline_ms"]):
        medians = [np.median([frame["timeline_ms"][step] for frame in cell["frames"]]) for step in steps]
        lines.append(f"| {cell['deadline_ms']:g} | {cell['policy']} | "
                     + " | ".join(f"{value:.1f}" for value in medians) + " |")
    return lines


def _auto_against_fixed(report: dict[str, Any]) -> list[str]:
    """Auto against the best fixed policy, each part after a blank line: the paired difference
    per deadline with its bootstrap interval, the verdict, and whether auto is worse beyond
    chance; empty where neither the differences nor the verdict can be had."""
    metric = report["metric"]
    lines: list[str] = []
    deadlines = sorted({cell["deadline_ms"] for cell in report["cells"]})
    differences = {deadline_ms: paired_difference(report, deadline_ms) for deadline_ms in deadlines}
    compared = any(difference is not None for difference in differences.values())
    if compared:
        resampled = "the runs and their frames" if report.get("runs") else "the frames (within this run)"
        lines += ["", f"auto minus the best fixed policy, frame by frame ({metric} points on time; the 95 % "
                  f"interval of the mean from 10,000 bootstrap resamples of {resampled}; an interval across 0 "
                  "is within what chance gives):", "",
                  "| deadline ms | best fixed | auto - best fixed | 95 % interval |", "|---|---|---|---|"]
        for deadline_ms, difference in differences.items():
            if difference is not None:
                best, mean, low, high = difference
                lines.append(f"| {deadline_ms:g} | {best} | {mean:+.1f} | {low:+.1f} .. {high:+.1f} |")
    met, worse = auto_verdict(report)
    if met is not None:
        lines += ["", f"auto at or below the best fixed policy at every deadline: {'yes' if met else 'no'}"
                  + ("" if met else f" ({'; '.join(worse)})")]
    if compared:
        beyond = worse_beyond_chance(report)
        lines += ["", "auto worse than the best fixed policy beyond chance (the 95 % interval above 0) at any "
                  f"deadline: {'yes (' + '; '.join(beyond) + ')' if beyond else 'no'}"]
    return lines


def plot(report: dict[str, Any], path: Path) -> None:
    """Error on time against the deadline, one line per policy."""
    from ..evaluation.visualize import pyplot as load_pyplot

    pyplot = load_pyplot()
    figure, axis = pyplot.subplots(figsize=(7, 4.2))
    styles = {"F": ("tab:blue", "o"), "H": ("tab:orange", "s"), "Q": ("tab:green", "^"), "auto": ("black", "D")}
    for policy in dict.fromkeys(cell["policy"] for cell in report["cells"]):
        cells = sorted((cell for cell in report["cells"] if cell["policy"] == policy),
                       key=lambda cell: cell["deadline_ms"])
        colour, marker = styles.get(policy, ("grey", "x"))
        axis.plot([cell["deadline_ms"] for cell in cells], [cell["error_on_time"] for cell in cells], marker=marker,
                  color=colour, linewidth=2.5 if policy == "auto" else 1.5,
                  label="auto (scale_policy default)" if policy == "auto" else f"fixed {policy}")
    height, width = report["size"]
    axis.set_xscale("log")
    axis.set_xlabel("deadline ms (log)")
    axis.set_ylabel(f"{report['metric']} % on time (late = all wrong)")
    axis.set_ylim(0, 100)
    axis.set_title(f"hsm_node anytime profile, {width}x{height}, D={report['max_disparity']}"
                   + (f", {report['runs']} runs pooled" if report.get("runs") else ""))
    axis.grid(True, which="both", alpha=0.3)
    axis.legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    pyplot.close(figure)
