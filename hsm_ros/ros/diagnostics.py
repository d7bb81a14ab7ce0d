""":class:`NodeDiagnostics`, the part of the node that publishes ``/diagnostics`` from the
server's counters (:class:`~hsm_ros.serving.Statistics`), warns about missing or lost input and
says why an input delivers nothing."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from std_msgs.msg import Header

from ..allocator import arena_count, release_free_memory, resident_mb
from ..serving import LIMITS, LossReport, Statistics
from ..serving.server import StereoServer
from ..serving.settings import NodeSettings
from ..topics import COMPRESSED_SUFFIX, SIDES, compressed
from .health import input_problem

THROTTLE_S = 5.0
#: How often the node gives the free pages inside malloc's heaps back (:mod:`hsm_ros.allocator`):
#: a release takes 14-23 ms at 640x480 (benchmarks/malloc_release_bench.py) and the next frame
#: touches its working set anew, so not every frame.
RELEASE_PERIOD_S = 30.0
#: How often the node checks for missing input: the warning comes this soon after silence_s.
INPUT_CHECK_S = 0.25
#: Where the node publishes its health (the ROS convention: one topic for every node).
DIAGNOSTICS_TOPIC = "/diagnostics"
#: The input images' relative names, in either transport.
_IMAGE_INPUTS = frozenset(name for image, _ in SIDES.values() for name in (image, compressed(image)))


class NodeDiagnostics:
    """The node's health: ``/diagnostics`` once a second, a warning about missing input every
    :data:`INPUT_CHECK_S` check and about lost input at most every :data:`THROTTLE_S`, malloc's
    free pages given back every :data:`RELEASE_PERIOD_S`, read from
    the ``server``'s state under its lock. ``subscriptions()`` gives (relative topic name,
    subscription) of each input; :attr:`finalized` is set by a lifecycle shutdown."""

    def __init__(self, node: Node, server: StereoServer, *,
                 subscriptions: Callable[[], list[tuple[str, Any]]]) -> None:
        self._node = node
        self._server = server
        self._subscriptions = subscriptions
        self.finalized = False
        self._loss_report = LossReport(every_s=THROTTLE_S)
        #: The last input (time.monotonic()) whose silence was warned about, and the diagnosis said.
        self._silence_warned: tuple[float, str] | None = None
        self._diagnosed_at = -math.inf
        self.publisher: Publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        # A steady clock: under use_sim_time a ROS-time timer stalls with the bag's /clock.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        node.create_timer(1.0, self.publish, clock=steady)
        node.create_timer(INPUT_CHECK_S, self._check_inputs, clock=steady)
        node.create_timer(RELEASE_PERIOD_S, release_free_memory, clock=steady)

    def input_problems(self) -> list[str]:
        """Why no stereo pairs arrive, topic by topic (empty if each input has a publisher)."""
        server, node = self._server, self._node
        with server.lock:
            subscriptions = list(self._subscriptions())
            images = dict(server.statistics.images_since_pair)
            on_compressed = server.settings.image_transport == "compressed"
        known = [name for name, _ in node.get_topic_names_and_types()]
        problems = []
        for relative, subscription in subscriptions:
            topic = subscription.topic_name
            elsewhere = [name for name in known if name.endswith("/" + relative) and name != topic
                         and node.count_publishers(name) > 0]
            other_transport = None
            if relative in _IMAGE_INPUTS:
                other = topic.removesuffix("/" + COMPRESSED_SUFFIX) if on_compressed else compressed(topic)
                if node.count_publishers(other) > 0:
                    other_transport = (other, "raw" if on_compressed else "compressed")
            problem = input_problem(topic, subscription.qos_profile, node.get_publishers_info_by_topic(topic),
                                    relative_name=relative, same_name_elsewhere=elsewhere,
                                    other_transport=other_transport)
            if problem is not None:
                problems.append(problem)
        if not problems and images.get("left") and images.get("right"):
            problems.append(f"images arrive ({images['left']} left, {images['right']} right) but no pair has "
                            "formed: left and right stamps differ; set approximate_sync (and sync_tolerance_s)")
        return problems

    def _check_inputs(self) -> None:
        """A warning when no pair arrived for LIMITS.silence_s: which input lacks what; once per
        silence and diagnosis (a bag that ended is said once, not every few seconds, while
        /diagnostics stays WARN; a publisher that appears with the wrong QoS is said anew)."""
        now = time.monotonic()
        with self._server.lock:
            silent_s = now - self._server.statistics.last_input_monotonic_s
            last_input = self._server.statistics.last_input_monotonic_s
            if not self._server.active or silent_s < LIMITS.silence_s:
                return
            # The graph is asked again at most every THROTTLE_S of a silence already said, not every check.
            if self._silence_warned is not None and self._silence_warned[0] == last_input and \
                    now - self._diagnosed_at < THROTTLE_S:
                return
            self._diagnosed_at = now
        diagnosis = "; ".join(self.input_problems()) or "every input has a publisher"
        if self._silence_warned == (last_input, diagnosis):
            return
        self._silence_warned = (last_input, diagnosis)
        self._node.get_logger().warning(f"no stereo pair for {silent_s:.0f} s: {diagnosis}")

    def diagnostic_values(self) -> dict[str, str]:
        """``/diagnostics``' key-value pairs, ``problems`` among them (empty when all is well)."""
        server = self._server
        resident, arenas = resident_mb(), arena_count()  # empty where the system cannot say
        with server.lock:
            statistics, settings, matcher = server.statistics, server.settings, server.matcher
            miss_share, miss_count = statistics.recent_misses.share()
            rejection_share, rejection_count = statistics.recent_rejections.share()
            values: dict[str, object] = {
                "state": "finalized" if self.finalized else server.state(),
                "frames received": statistics.frames_received,
                "frames processed": statistics.frames_processed,
                "frames dropped as stale": statistics.frames_dropped_stale,
                "images never paired": statistics.images_unpaired,
                "frames rejected": statistics.frames_rejected,
                "rejections by reason": ", ".join(f"{reason}: {count}"
                                                  for reason, count in sorted(statistics.rejections.items())),
                "frames held for camera_info": statistics.frames_held_for_camera_info,
                "deadline misses": statistics.deadline_misses,
                "region sets received": statistics.region_sets_received,
                "region sets stale": statistics.region_sets_stale,
                "regions refined": statistics.regions_refined,
                "regions skipped": statistics.regions_skipped,
                "input rate hz": f"{statistics.input_rate.rate_hz():.2f}",
                "output rate hz": f"{statistics.output_rate.rate_hz():.2f}",
                f"recent deadline-miss share ({LIMITS.window_s:g} s)": f"{miss_share:.2f} of {miss_count}",
                f"recent rejection share ({LIMITS.window_s:g} s)": f"{rejection_share:.2f} of {rejection_count}",
                "stamp offset s": "" if statistics.stamp_offset_s is None else f"{statistics.stamp_offset_s:.3f}",
                "device": settings.device,
                "backend": matcher.backend if matcher is not None else "",
                "precision": matcher.precision if matcher is not None else "",
                "backend choice": (matcher.backend_choice or "") if matcher is not None else "",
                "scale policy": server.policy_note,
                "deadline ms": settings.deadline_ms,
                "search range": matcher.describe_search() if matcher is not None else "",
                "search range warning": (matcher.range_warning or "") if matcher is not None else "",
                "last error": statistics.last_error.get(),
                "recent input losses": statistics.last_loss.get(),
                "newest inputs given up": "; ".join(record.describe() for record in statistics.given_up),
                "resident set mb": "" if resident is None else f"{resident:.1f}",
                "malloc arenas": "" if arenas is None else arenas,
                **self._latency_values(statistics),
            }
            problems = self._problems(statistics, settings, miss_share, miss_count, rejection_share, rejection_count)
        text = {key: str(value) for key, value in values.items()}
        text["problems"] = "; ".join(problems + [text[key] for key in ("last error", "search range warning",
                                                                      "recent input losses") if text[key]])
        return text

    @staticmethod
    def _latency_values(statistics: Statistics) -> dict[str, object]:
        values: dict[str, object] = {}
        for stage in (1, 2, 3):
            values[f"stage {stage} final count"] = statistics.final_stage_counts.get(stage, 0)
            latencies = statistics.stage_latencies_s.get(stage)
            for percentile in (50, 95):
                value = np.percentile(latencies, percentile) * 1e3 if latencies else math.nan
                values[f"stage {stage} latency p{percentile} ms"] = f"{value:.1f}"
        return values

    def _problems(self, statistics: Statistics, settings: NodeSettings, miss_share: float, miss_count: int,
                  rejection_share: float, rejection_count: int) -> list[str]:
        """What turns /diagnostics WARN, besides the last error and the search-range warning
        (called with the lock held)."""
        problems = ["shut down (lifecycle shutdown): the node publishes nothing more"] if self.finalized else []
        silent_s = time.monotonic() - statistics.last_input_monotonic_s
        if self._server.active and silent_s > LIMITS.silence_s:
            problems.append(f"no stereo pair for {silent_s:.0f} s")
        if miss_count and miss_share > LIMITS.miss_share:
            problems.append(f"{miss_share:.0%} of the last {miss_count} frames missed the deadline")
        if rejection_count and rejection_share > LIMITS.rejection_share:
            problems.append(f"{rejection_share:.0%} of the last {rejection_count} frames were rejected")
        offset = statistics.stamp_offset_s
        if (settings.deadline_reference == "stamp" and settings.deadline_ms > 0 and offset is not None
                and abs(offset) > LIMITS.stamp_offset_s):
            problems.append(f"image stamps are {offset:.2f} s from the node's clock under deadline_reference "
                            "'stamp' (set use_sim_time for a bag with /clock, or use deadline_reference 'arrival')")
        return problems

    def _warn_about_losses(self) -> None:
        """A warning, at most every THROTTLE_S, with what was lost or dropped since the last one."""
        statistics = self._server.statistics
        with self._server.lock:
            report = self._loss_report.report(statistics.losses())
            if report is None:
                return
            text, advice = report
            statistics.last_loss.set(text)
            rates = (f"input {statistics.input_rate.rate_hz():.1f} pairs/s, output "
                     f"{statistics.output_rate.rate_hz():.1f} frames/s over {LIMITS.window_s:g} s")
        self._node.get_logger().warning(f"input dropped: {text}; {rates}. {advice}")

    def publish(self) -> None:
        """Warn about input lost since the last warning, and publish the report."""
        self._warn_about_losses()
        values = self.diagnostic_values()
        problems = values.pop("problems")
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self._node.get_fully_qualified_name()}: stereo matching",
            message=problems or "ok",
            hardware_id=values["device"],
            values=[KeyValue(key=key, value=value) for key, value in values.items()],
        )
        self.publisher.publish(DiagnosticArray(header=Header(stamp=self._node.get_clock().now().to_msg()),
                                               status=[status]))
