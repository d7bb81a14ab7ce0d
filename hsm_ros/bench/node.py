"""End-to-end latency of hsm_node through real DDS, beside the matcher's own time.

The node runs as its own process (the installed ``hsm_node``); this process publishes each
frame, waits for its ``disparity``, and records when every stage topic arrived. The matcher
alone runs each frame in this process just before the node gets it (the node idle meanwhile), so
that both see the same machine and the difference is the node's overhead (conversion, DDS
transport both ways, scheduling).

:func:`cold_starts` instead starts a fresh node per run and counts every frame from the first:
whether a deadline holds before the node has measured anything.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from geometry_msgs.msg import PolygonStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from tqdm import tqdm

from ..datasets.frame import Frame
from ..evaluation.metrics import disparity_metrics
from ..inference.matcher import StereoMatcher
from ..inference.precision import machine_report, machine_text
from ..messages import disparity_array, header_stamp_ns
from ..model import STAGES
from ..regions import Region
from ..ros.convert import region_list, stamped_header, stereo_camera_infos
from ..ros.outputs import OUTPUT_TYPES
from ..serving.settings import NodeSettings
from ..topics import INPUTS, REGIONS
from .node_driver import NodeProcess, RosSession, StereoClient

#: The node's subscriptions a measurement makes reliable: every input.
RELIABLE_INPUTS = INPUTS
MEASURED = ("disparity", "disparity/info", *(f"disparity/stage_{stage}" for stage in STAGES[1:]))


def percentiles(values: list[float], points: tuple[int, ...] = (50, 90, 99)) -> dict[str, float]:
    if not values:
        return {f"p{point}": float("nan") for point in points}
    return {f"p{point}": float(np.percentile(values, point)) for point in points}


def _wait_for_stamp(client: StereoClient, topic: str, stamp_ns: int, timeout_s: float) -> tuple[Any, float]:
    """The message of ``topic`` stamped ``stamp_ns`` and when it arrived, once it has."""
    give_up = time.monotonic() + timeout_s
    while True:
        with client.lock:
            for message, received_at in reversed(client.received[topic]):
                if header_stamp_ns(message.header) == stamp_ns:
                    return message, received_at
        if time.monotonic() > give_up:
            raise TimeoutError(f"{topic}: nothing stamped {stamp_ns} within {timeout_s} s")
        time.sleep(0.001)


class CpuLoad:
    """``processes`` busy loops at normal priority for as long as the ``with`` block runs: the
    competing load of a robot's other nodes."""

    def __init__(self, processes: int) -> None:
        if processes < 0:
            raise ValueError(f"load must be 0 or more processes, got {processes}")
        self.processes = processes
        self._running: list[subprocess.Popen] = []

    def __enter__(self) -> CpuLoad:
        self._running = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.processes)]
        return self

    def __exit__(self, *exc_info: object) -> None:
        for process in self._running:
            process.kill()
            process.wait()


#: A frame's time from the pair's publication to ``disparity`` at the subscriber, in steps: the
#: node's timeline (``disparity/info``) on the clock both processes share. "to subscriber" is
#: conversion, serialisation, DDS and the subscriber's deserialisation of ``disparity``.
TIMELINE = ("input transport", "queued", "decoded", "computed", "to subscriber")


class NodeUnderTest:
    """One hsm_node process on a DDS domain of its own, and a subscriber that publishes it one
    frame at a time and records what comes back: the per-stage and final latencies at the
    subscriber, the (scale, stage) of each answer, the node's timeline and the error of what was
    received against each frame's ground truth.

    ``max_disparity`` None leaves the node's default; ``parameters`` are further node parameters
    (name to value as ``-p`` takes it). Without ``stage_topics`` the subscriber takes
    ``disparity`` and ``disparity/info`` only, and the final stage's latency is that of
    ``disparity``. Several can run side by side, their frames interleaved, so that they see the
    same machine.
    """

    def __init__(self, *, weights: str, max_disparity: int | None, deadline_ms: float,
                 parameters: Mapping[str, str] | None = None, stage_topics: bool = True, timeout_s: float = 60,
                 keep_answers: bool = False) -> None:
        # Reliable input, so that no frame is lost on the way and every one is measured (best effort,
        # the node's default, may drop a camera-sized image between processes).
        arguments = ["-p", f"weights:={weights}", "-p", f"deadline_ms:={float(deadline_ms)}"]
        for topic in RELIABLE_INPUTS:
            arguments += ["-p", f"qos_overrides./{topic}.subscription.reliability:=reliable"]
        if max_disparity is not None:
            arguments += ["-p", f"max_disparity:={max_disparity}"]
        for name, value in (parameters or {}).items():
            arguments += ["-p", f"{name}:={value}"]
        self.stage_topics = stage_topics
        self.timeout_s = timeout_s
        self.stage_latencies: dict[int, list[float]] = {stage: [] for stage in STAGES[1:]}
        self.scores: dict[str, list[dict[str, float]]] = {}
        self.final_latencies: list[float] = []
        self.final_stages: list[int] = []
        self.final_scales: list[float] = []
        #: disparity/info's ``plan`` of each answer (empty unless scale_policy auto planned it).
        self.final_plans: list[str] = []
        self.timeline: dict[str, list[float]] = {step: [] for step in TIMELINE}
        #: With ``keep_answers``, each recorded answer: its raw disparities (NaN = invalid),
        #: disparity/info and latency (s); otherwise empty (a long run keeps no frame).
        self.keep_answers = keep_answers
        self.answers: list[tuple[np.ndarray, dict[str, str], float]] = []
        self.lost = 0
        self.sent = 0
        self._regions: Any = None
        self._session = RosSession()
        self._node = NodeProcess(self._session, arguments)
        try:
            # Only what is measured: the node computes its other outputs only for a subscriber.
            topics = MEASURED if stage_topics else MEASURED[:2]
            self._client = StereoClient(self._session, outputs={topic: OUTPUT_TYPES[topic] for topic in topics})
            self._client.wait_for_subscribers(timeout_s=timeout_s)
        except BaseException:
            self.close()
            raise

    def measure(self, frame: Frame, *, record: bool = True, regions: Sequence[Region] = ()) -> None:
        """Publish ``frame`` (after its ``regions`` of interest, if any) and wait for the node's
        answer; keep its numbers if ``record``."""
        client, timeout_s = self._client, self.timeout_s
        height, width = frame.left.shape[:2]
        infos = stereo_camera_infos(width=width, height=height, focal_length=width, baseline=0.1)
        self.sent += 1
        stamp_ns = self.sent * 100_000_000
        if regions:
            self._publish_regions(regions, stamp_ns)
        published_at = client.publish_pair(frame.left, frame.right, stamp_ns, infos=infos)
        try:
            # disparity/info follows disparity and carries the node's timeline of the frame.
            client.wait_for("disparity/info", self.sent - self.lost, timeout_s=timeout_s)
        except TimeoutError:
            self.lost += 1  # a frame may be lost on the way; the run goes on
            return
        info = {value.key: value.value for value in client.messages("disparity/info")[-1].status[0].values}
        # Topics are not ordered with each other: wait for this frame's disparity and stages too.
        final_stage = int(info["stage"])
        client.wait_for("disparity", self.sent - self.lost, timeout_s=timeout_s)
        received = {stage: _wait_for_stamp(client, f"disparity/stage_{stage}", stamp_ns, timeout_s)
                    for stage in range(1, final_stage + 1)} if self.stage_topics else {}
        if not record:
            return
        for stage, (message, received_at) in received.items():
            self.stage_latencies[stage].append(received_at - published_at)
            self.scores.setdefault(f"stage {stage}", []).append(
                disparity_metrics(disparity_array(message), frame.ground_truth))
        final, received_at = client.received["disparity"][-1]
        self.final_latencies.append(received_at - published_at)
        if not self.stage_topics:
            self.stage_latencies[final_stage].append(received_at - published_at)
        self.final_stages.append(final_stage)
        self.final_scales.append(float(info["input scale"]))
        self.final_plans.append(info["plan"])
        arrival_s = float(info["arrival monotonic s"])
        marks_ms = [0.0, float(info["queued ms"]), float(info["decoded ms"]),
                    float(info[f"stage {info['stage']} ms"]), (received_at - arrival_s) * 1e3]
        self.timeline["input transport"].append((arrival_s - published_at) * 1e3)
        for step, begin, end in zip(TIMELINE[1:], marks_ms, marks_ms[1:]):
            self.timeline[step].append(end - begin)
        values = disparity_array(final)
        self.scores.setdefault("disparity", []).append(disparity_metrics(values, frame.ground_truth))
        if self.keep_answers:
            self.answers.append((values, info, received_at - published_at))

    def _publish_regions(self, regions: Sequence[Region], stamp_ns: int) -> None:
        """The frame's regions on the node's ``regions`` topic, reliable, before its images (a
        message of a few points arrives before a camera-sized image, and the node matches them by stamp)."""
        client = self._client
        if self._regions is None:
            self._regions = client.node.create_publisher(PolygonStamped, REGIONS, QoSProfile(
                depth=10, reliability=ReliabilityPolicy.RELIABLE))
            deadline = time.monotonic() + self.timeout_s
            while self._regions.get_subscription_count() == 0:
                if time.monotonic() > deadline:
                    raise TimeoutError("hsm_node never subscribed to regions")
                time.sleep(0.02)
        self._regions.publish(region_list(list(regions), stamped_header(stamp_ns, "camera_left")))

    def close(self) -> None:
        self._node.stop()
        self._session.close()

    def results(self) -> dict[str, Any]:
        """What :func:`node_latencies` returns; TimeoutError (with the node's log) if no frame
        was answered. Call after :meth:`close`."""
        if self.lost == self.sent:
            raise TimeoutError(f"hsm_node answered none of {self.sent} frames; its log ends:\n{self._node.log[-2000:]}")
        accuracy = {name: {key: float(np.mean([m[key] for m in runs])) for key in ("bad2", "bad4", "avgerr")}
                    for name, runs in self.scores.items()}
        return {"stages": self.stage_latencies, "final": self.final_latencies, "final_stages": self.final_stages,
                "final_scales": self.final_scales, "final_plans": self.final_plans, "final_scores": self.scores.get("disparity", []), "lost": self.lost,
                "accuracy": accuracy, "timeline_ms": self.timeline}


def node_latencies(
    frames: list[Frame], *, weights: str, max_disparity: int | None, deadline_ms: float, warmup: int,
    load: int = 0, parameters: Mapping[str, str] | None = None, stage_topics: bool = True,
    matcher: StereoMatcher | None = None, timeout_s: float = 60
) -> dict[str, Any]:
    """Run hsm_node in its own process (:class:`NodeUnderTest`) and time every frame through DDS,
    one frame at a time, with ``load`` busy processes competing; the first ``warmup`` frames are
    not recorded. With ``matcher``, each frame first runs through it here, and the results have
    its per-stage latencies under ``"matcher"``."""
    node = NodeUnderTest(weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                         parameters=parameters, stage_topics=stage_topics, timeout_s=timeout_s)
    alone: dict[int, list[float]] = {stage: [] for stage in STAGES[1:]}
    try:
        with CpuLoad(load):
            for index, frame in enumerate(tqdm(frames, desc=f"node, deadline {deadline_ms:g} ms, load {load}",
                                               unit="frame")):
                for result in (matcher.stages(frame.left, frame.right) if matcher is not None else ()):
                    if index >= warmup:
                        alone[result.stage].append(result.latency_s)
                node.measure(frame, record=index >= warmup)
    finally:
        node.close()
    return {**node.results(), "matcher": alone}


def matcher_alone(*, weights: str, max_disparity: int | None, parameters: Mapping[str, str]) -> StereoMatcher:
    """The network the node runs with these node ``parameters`` (backend, exported, precision,
    device; the rest at the defaults), as a matcher at input scale 1."""
    values: dict[str, Any] = {name: parameters[name] for name in ("backend", "exported", "precision", "device")
                              if name in parameters}
    if max_disparity is not None:
        values["max_disparity"] = float(max_disparity)
    # As the node builds it, at input scale 1.
    settings = NodeSettings.from_values({**values, "weights": weights, "input_scale": 1.0})
    return settings.matcher_settings().build(warn=True)


def run(frames: list[Frame], *, weights: str, max_disparity: int | None, deadlines_ms: list[float], warmup: int,
        loads: Sequence[int] = (0,), parameters: Mapping[str, str] | None = None, stage_topics: bool = True) -> dict:
    """The whole benchmark: the node once per (load, deadline), with further node ``parameters``
    if given (``stage_topics``: as :func:`node_latencies`), the matcher alone beside it frame by
    frame."""
    matcher = matcher_alone(weights=weights, max_disparity=max_disparity, parameters=parameters or {})
    report: dict[str, Any] = {
        "machine": machine_report(),
        "frames": len(frames) - warmup,
        "size": list(frames[0].left.shape[:2]),
        "max_disparity": max_disparity if max_disparity is not None else "node default",
        "parameters": dict(parameters or {}),
        "stage_topics": stage_topics,
        "runs": [],
    }
    for load in loads:
        for deadline_ms in deadlines_ms:
            measured = node_latencies(frames, weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                                      warmup=warmup, load=load, parameters=parameters, stage_topics=stage_topics,
                                      matcher=matcher)
            alone = {stage: percentiles(values) for stage, values in measured["matcher"].items()}
            # The matcher alone runs input scale 1: the overhead means something only where every frame did.
            full_scale = all(scale == 1.0 for scale in measured["final_scales"])
            lateness_ms = [latency * 1e3 - deadline_ms for latency in measured["final"]] if deadline_ms > 0 else []
            report["runs"].append({
                "load": load,
                "deadline_ms": deadline_ms,
                "matcher": alone,
                "stages": {stage: percentiles(values) for stage, values in measured["stages"].items()},
                "overhead_p50": {
                    stage: percentiles(values)["p50"] - alone[stage]["p50"]
                    for stage, values in measured["stages"].items() if values and full_scale
                },
                "final_scale_share": {f"{scale:g}": measured["final_scales"].count(scale) / len(measured["final_scales"])
                                      for scale in sorted(set(measured["final_scales"]), reverse=True)},
                "final_stage_share": {
                    stage: measured["final_stages"].count(stage) / max(1, len(measured["final_stages"]))
                    for stage in STAGES[1:]
                },
                "lateness_ms": percentiles(lateness_ms) if lateness_ms else None,
                "miss_share": float(np.mean([value > 0 for value in lateness_ms])) if lateness_ms else None,
                "timeline_ms": {step: percentiles(values) for step, values in measured["timeline_ms"].items()},
                "frames_lost": measured["lost"],
                "frames_answered": len(frames) - measured["lost"],
                "accuracy": measured["accuracy"],
            })
    return report


def format_table(report: dict) -> str:
    """The report as Markdown tables (milliseconds)."""
    height, width = report["size"]
    lines = [
        f"hsm_node end to end through DDS vs the matcher alone: {width}x{height}, D={report['max_disparity']}, "
        f"{report['frames']} frames per run, {machine_text(report['machine'])}"
        + "".join(f", {name}:={value}" for name, value in report.get("parameters", {}).items())
        + ("" if report.get("stage_topics", True) else
           "; the subscriber takes disparity and disparity/info only (the final stage's latency is disparity's)"),
        "",
        "The matcher alone runs input scale 1; a run whose frames the node ran at other scales (scale_policy "
        "auto under a deadline) has no overhead (-). Input scales published per run: "
        + "; ".join(f"load {run['load']}, {run['deadline_ms']:g} ms: "
                    + ", ".join(f"{scale} {share:.0%}" for scale, share in run["final_scale_share"].items())
                    for run in report["runs"]) + ".",
        "",
        "| load | deadline ms | stage | matcher p50 | node p50 | node p90 | node p99 | overhead p50 | final share |"
        " frames lost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in report["runs"]:
        for stage in STAGES[1:]:
            measured = run["stages"][stage]
            overhead = run["overhead_p50"].get(stage)
            overhead_text = "-" if overhead is None else f"{overhead * 1e3:.1f}"
            lines.append(
                f"| {run['load']} | {run['deadline_ms']:g} | {stage} | {run['matcher'][stage]['p50'] * 1e3:.1f} | "
                f"{measured['p50'] * 1e3:.1f} | {measured['p90'] * 1e3:.1f} | {measured['p99'] * 1e3:.1f} | "
                f"{overhead_text} | {run['final_stage_share'][stage]:.0%} | {run['frames_lost']} |"
            )
    lines += ["", "Lateness of `disparity` at the subscriber (received minus published minus the deadline; "
              "negative = early):", "",
              "| load | deadline ms | lateness p50 | p90 | p99 | p99 within +10 % | deadline-miss share |",
              "|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        if run["lateness_ms"] is None:
            continue
        lateness = run["lateness_ms"]
        within = "yes" if lateness["p99"] <= 0.1 * run["deadline_ms"] else "**no**"
        lines.append(f"| {run['load']} | {run['deadline_ms']:g} | {lateness['p50']:.1f} | {lateness['p90']:.1f} | "
                     f"{lateness['p99']:.1f} | {within} | {run['miss_share']:.1%} |")
    lines += ["", "Where a frame's time goes (p50, ms; from the node's timeline in `disparity/info`, one clock for "
              "both processes):", "",
              "| load | deadline ms | " + " | ".join(TIMELINE) + " |", "|---|---|" + "---|" * len(TIMELINE)]
    for run in report["runs"]:
        lines.append(f"| {run['load']} | {run['deadline_ms']:g} | "
                     + " | ".join(f"{run['timeline_ms'][step]['p50']:.1f}" for step in TIMELINE) + " |")
    lines += ["", "What the subscriber received, against each frame's ground truth (every pixel with ground truth):", "",
              "| load | deadline ms | topic | bad-2 % | bad-4 % | avgerr px |", "|---|---|---|---|---|---|"]
    for run in report["runs"]:
        for name, values in run["accuracy"].items():
            topic = "disparity" if name == "disparity" else f"disparity/stage_{name.split()[-1]}"
            lines.append(f"| {run['load']} | {run['deadline_ms']:g} | {topic} | {values['bad2']:.1f} | "
                         f"{values['bad4']:.1f} | {values['avgerr']:.2f} |")
    return "\n".join(lines)


def cold_starts(frames: list[Frame], *, weights: str, max_disparity: int | None, deadlines_ms: list[float],
                runs: int, parameters: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Per deadline, ``runs`` fresh nodes (each started for its run, nothing measured, no
    ``warmup_size`` unless ``parameters`` set one), each sent ``frames`` from its first: the
    lateness of ``disparity`` at this process for every frame, the first one included. The
    subscriber takes ``disparity`` and ``disparity/info`` only."""
    if runs < 1 or not all(deadline > 0 for deadline in deadlines_ms):
        raise ValueError(f"cold starts need runs >= 1 and positive deadlines, got {runs} runs, {deadlines_ms} ms")
    report: dict[str, Any] = {
        "machine": machine_report(), "mode": "cold start", "frames": len(frames), "size": list(frames[0].left.shape[:2]),
        "max_disparity": max_disparity if max_disparity is not None else "node default",
        "parameters": dict(parameters or {}), "runs_per_deadline": runs, "runs": []}
    for deadline_ms in deadlines_ms:
        for index in range(runs):
            measured = node_latencies(frames, weights=weights, max_disparity=max_disparity, deadline_ms=deadline_ms,
                                      warmup=0, parameters=parameters, stage_topics=False)
            report["runs"].append({
                "deadline_ms": deadline_ms, "run": index + 1, "frames_lost": measured["lost"],
                "lateness_ms": [latency * 1e3 - deadline_ms for latency in measured["final"]],
                "answers": [f"{scale:g}/{stage}" for scale, stage in zip(measured["final_scales"],
                                                                         measured["final_stages"])],
            })
    return report


def format_cold_starts(report: dict) -> str:
    """A cold-start report as a Markdown table (milliseconds; lateness: received minus published
    minus the deadline, negative = early)."""
    height, width = report["size"]
    lines = [f"hsm_node from a cold start through DDS: {width}x{height}, D={report['max_disparity']}, a fresh node per "
             f"run, {report['frames']} frames per run counted from the first, {machine_text(report['machine'])}"
             + "".join(f", {name}:={value}" for name, value in report["parameters"].items()), "",
             "| deadline ms | run | first frame lateness | p50 | p99 | worst | p99 within +10 % | late frames |"
             " frames lost | answers (input scale/stage) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for deadline_ms in sorted({run["deadline_ms"] for run in report["runs"]}):
        runs = [run for run in report["runs"] if run["deadline_ms"] == deadline_ms]
        for run in runs + [{"run": "all", "lateness_ms": [value for each in runs for value in each["lateness_ms"]],
                            "frames_lost": sum(each["frames_lost"] for each in runs),
                            "answers": [answer for each in runs for answer in each["answers"]]}]:
            lateness = run["lateness_ms"]
            if not lateness:
                lines.append(f"| {deadline_ms:g} | {run['run']} | - | - | - | - | **no** | - | {run['frames_lost']} | - |")
                continue
            first = ", ".join(f"{each['lateness_ms'][0]:.1f}" for each in runs if each["lateness_ms"]) \
                if run["run"] == "all" else f"{lateness[0]:.1f}"
            shares = ", ".join(f"{answer} {run['answers'].count(answer)}" for answer in sorted(set(run["answers"])))
            p99 = float(np.percentile(lateness, 99))
            within = "yes" if p99 <= 0.1 * deadline_ms and not run["frames_lost"] else "**no**"
            lines.append(f"| {deadline_ms:g} | {run['run']} | {first} | {np.percentile(lateness, 50):.1f} | {p99:.1f} "
                         f"| {max(lateness):.1f} | {within} | {sum(value > 0 for value in lateness)} of "
                         f"{len(lateness)} | {run['frames_lost']} | {shares} |")
    return "\n".join(lines)
