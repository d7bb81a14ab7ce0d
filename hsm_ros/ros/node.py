"""hsm_node: the ROS 2 edge. Subscribes to a rectified stereo pair, publishes disparity stage by
stage within a deadline. The work lives in the matcher and the deadline rule; this file wires
ROS topics, parameters and a worker thread around them."""

from __future__ import annotations

import math
import sys
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from ..checkpoint import CheckpointError, load_network
from ..deadline import AnytimeRun, StageCostEstimator
from ..matcher import MatchResult, SearchRangeWarning, StereoMatcher, as_rgb, default_weights_path
from ..model import HSMNet, STAGES
from .convert import (InputError, confidence, depth, disparity_message, float_image, header_stamp_ns, image_to_array,
                      stereo_geometry)
from .parameters import NETWORK_PARAMETERS, PARAMETERS, SEARCH_PARAMETERS, NodeSettings, ParameterSpec
from .sync import StereoSynchronizer
from .transport import use_large_data_transport

LATENCY_WINDOW = 200  # per-stage latencies kept for the diagnostics percentiles
THROTTLE_S = 5.0


class Matcher(Protocol):
    #: Why the search range is one the weights were not validated at, or None.
    range_warning: str | None

    def stages(self, left: np.ndarray, right: np.ndarray, *, channel_order: str, max_stage: int) -> Any: ...

    def describe_search(self) -> str: ...

    def with_search(self, *, max_disparity: float, scale: float, entropy_threshold: float | None) -> Matcher: ...


MatcherFactory = Callable[[NodeSettings], Matcher]


@dataclass
class Frame:
    """A pair waiting for the worker, as it arrived: the messages themselves (decoded only on the
    worker, with the settings of that frame), both camera infos and the arrival time the deadline
    counts from. Hence not :class:`hsm_ros.datasets.Frame`, which holds decoded arrays."""

    left: Image
    right: Image
    left_info: CameraInfo
    right_info: CameraInfo
    stamp_ns: int
    arrival_monotonic_s: float


@dataclass
class Statistics:
    """Counters and latencies reported on /diagnostics (updated under the node's lock)."""

    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped_stale: int = 0
    frames_rejected: int = 0
    frames_held_for_camera_info: int = 0
    deadline_misses: int = 0
    final_stage_counts: dict[int, int] = field(default_factory=dict)
    stage_latencies_s: dict[int, deque] = field(default_factory=dict)
    last_error: str = ""


class NetworkMatcherFactory:
    """Builds StereoMatchers, loading each (weights, device) network once."""

    def __init__(self) -> None:
        self._networks: dict[tuple[str, str], tuple[HSMNet, dict[str, Any]]] = {}

    def __call__(self, settings: NodeSettings) -> StereoMatcher:
        key = (settings.weights, settings.device)
        loaded = self._networks.get(key)
        if loaded is None:
            loaded = load_network(settings.weights or default_weights_path(), device="cpu")
        network, metadata = loaded
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SearchRangeWarning)  # the node logs matcher.range_warning itself
            matcher = StereoMatcher(
                network=network,
                metadata=metadata,
                device=settings.device,
                max_disparity=settings.max_disparity,
                scale=settings.input_scale,
                entropy_threshold=_entropy_threshold(settings),
                half_precision=settings.half_precision,
                backend=settings.backend,
            )
        self._networks = {key: loaded}  # keep only the network in use
        return matcher


def _entropy_threshold(settings: NodeSettings) -> float | None:
    """The matcher's threshold: a negative parameter keeps every pixel."""
    return settings.entropy_threshold if settings.entropy_threshold >= 0 else None


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        descriptor.additional_constraints = f"one of: {', '.join(spec.choices)}"
    if isinstance(spec.default, float) and spec.minimum is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=spec.minimum, to_value=spec.maximum)]
    elif isinstance(spec.default, int) and not isinstance(spec.default, bool) and spec.minimum is not None:
        descriptor.integer_range = [IntegerRange(from_value=spec.minimum, to_value=spec.maximum, step=1)]
    return descriptor


def _qos(reliability: str, depth: int) -> QoSProfile:
    policy = ReliabilityPolicy.BEST_EFFORT if reliability == "best_effort" else ReliabilityPolicy.RELIABLE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=policy)


class HsmNode(Node):
    """The anytime HSM node (see the README for topics and parameters)."""

    def __init__(self, *, matcher_factory: MatcherFactory | None = None, **node_options: Any) -> None:
        super().__init__("hsm_node", **node_options)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        self._matcher_factory = matcher_factory or NetworkMatcherFactory()
        settings = NodeSettings.from_values({spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS})
        self._lock = threading.Condition()
        self._settings = settings
        self._matcher = self._matcher_factory(settings)
        self._estimator = StageCostEstimator()
        self._synchronizer = self._new_synchronizer(settings)
        self._camera_infos: dict[str, CameraInfo] = {}
        self._held_for_camera_info: tuple[Image, Image, int, float] | None = None
        self._pending: Frame | None = None
        self._stopping = False
        self.statistics = Statistics()
        self.add_on_set_parameters_callback(self._on_set_parameters)

        input_qos = _qos(settings.input_qos, settings.queue_size)
        for side in ("left", "right"):
            self.create_subscription(Image, f"{side}/image_rect", lambda m, s=side: self._on_image(s, m), input_qos)
            self.create_subscription(CameraInfo, f"{side}/camera_info", lambda m, s=side: self._on_info(s, m),
                                     input_qos)
        output_qos = _qos(settings.output_qos, 5)
        self._disparity_publisher = self.create_publisher(DisparityImage, "disparity", output_qos)
        self._stage_publishers = {
            stage: self.create_publisher(DisparityImage, f"disparity/stage_{stage}", output_qos) for stage in STAGES[1:]
        }
        self._confidence_publishers = {
            stage: self.create_publisher(Image, f"confidence/stage_{stage}", output_qos) for stage in STAGES[1:]
        }
        self._depth_publisher = self.create_publisher(Image, "depth", output_qos)
        self._diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="hsm_inference", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"ready: device {settings.device}, weights {settings.weights or 'shipped default'}, "
            f"{self._matcher.describe_search()}, deadline {settings.deadline_ms:g} ms"
        )
        self._warn_about_range(self._matcher)

    def _warn_about_range(self, matcher: Matcher) -> None:
        if matcher.range_warning is not None:
            self.get_logger().warning(matcher.range_warning)

    # --- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[rclpy.parameter.Parameter]) -> SetParametersResult:
        try:
            candidate = self._settings.with_changes({parameter.name: parameter.value for parameter in parameters})
            matcher = None
            if candidate.differs(self._settings, NETWORK_PARAMETERS):
                # Another network: loaded and checked here, so that a bad file is refused.
                matcher = self._matcher_factory(candidate)
            elif candidate.differs(self._settings, SEARCH_PARAMETERS):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SearchRangeWarning)  # logged below
                    matcher = self._matcher.with_search(max_disparity=candidate.max_disparity,
                                                        scale=candidate.input_scale,
                                                        entropy_threshold=_entropy_threshold(candidate))
        except (ValueError, FileNotFoundError, CheckpointError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        with self._lock:
            if matcher is not None:
                # The worker takes the new matcher with its next frame; the frame in flight ends on the old.
                self._matcher = matcher
                if candidate.differs(self._settings, NETWORK_PARAMETERS + ("max_disparity", "input_scale")):
                    self._estimator = StageCostEstimator()  # stage costs of the old matcher no longer apply
                self.get_logger().info(f"matcher: {matcher.describe_search()}")
                self._warn_about_range(matcher)
            if (candidate.approximate_sync, candidate.sync_tolerance_s, candidate.queue_size) != (
                self._settings.approximate_sync, self._settings.sync_tolerance_s, self._settings.queue_size
            ):
                self._synchronizer = self._new_synchronizer(candidate)
            self._settings = candidate
        return SetParametersResult(successful=True)

    @staticmethod
    def _new_synchronizer(settings: NodeSettings) -> StereoSynchronizer[Image]:
        return StereoSynchronizer(
            queue_size=settings.queue_size,
            approximate=settings.approximate_sync,
            tolerance_ns=round(settings.sync_tolerance_s * 1e9),
        )

    # --- input callbacks (never block on the network) ---------------------------------------
    def _on_image(self, side: str, message: Image) -> None:
        with self._lock:
            pair = self._synchronizer.add(side, header_stamp_ns(message.header), message)
            if pair is None:
                return
            self.statistics.frames_received += 1
            left, right, stamp_ns = pair
            self._dispatch(left, right, stamp_ns, time.monotonic())

    def _on_info(self, side: str, message: CameraInfo) -> None:
        with self._lock:
            self._camera_infos[side] = message
            if self._held_for_camera_info is not None and len(self._camera_infos) == 2:
                held, self._held_for_camera_info = self._held_for_camera_info, None
                self._dispatch(*held)

    def _dispatch(self, left: Image, right: Image, stamp_ns: int, arrival_s: float) -> None:
        """Hand a pair to the worker; the newest pair wins (called with the lock held)."""
        if len(self._camera_infos) < 2:
            if self._held_for_camera_info is not None:
                self.statistics.frames_dropped_stale += 1
            self._held_for_camera_info = (left, right, stamp_ns, arrival_s)
            self.statistics.frames_held_for_camera_info += 1
            missing = sorted({"left", "right"} - set(self._camera_infos))
            self.get_logger().warning(
                f"holding back a stereo pair: no camera_info yet on {' and '.join(missing)}",
                throttle_duration_sec=THROTTLE_S,
            )
            return
        if self._pending is not None:
            self.statistics.frames_dropped_stale += 1
        self._pending = Frame(left, right, self._camera_infos["left"], self._camera_infos["right"], stamp_ns, arrival_s)
        self._lock.notify()

    # --- the worker thread -------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._stopping:
                    self._lock.wait()
                if self._stopping:
                    return
                frame, self._pending = self._pending, None
                settings, matcher, estimator = self._settings, self._matcher, self._estimator
            try:
                self._process(frame, settings, matcher, estimator)
            except InputError as error:
                self._count_error(f"skipped a frame: {error}", rejected=True)
            except Exception as error:  # a failing frame must not stop the node
                self._count_error(f"matching failed: {type(error).__name__}: {error}", rejected=False)

    def _process(self, frame: Frame, settings: NodeSettings, matcher: Matcher, estimator: StageCostEstimator) -> None:
        left, left_order = image_to_array(frame.left, max_pixels=settings.max_image_pixels)
        right, right_order = image_to_array(frame.right, max_pixels=settings.max_image_pixels)
        if left.shape[:2] != right.shape[:2]:
            raise InputError(
                f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size"
            )
        left, right = as_rgb(left, left_order, "left"), as_rgb(right, right_order, "right")
        geometry = stereo_geometry(frame.left_info, frame.right_info)
        header = frame.left.header
        run = AnytimeRun(
            matcher.stages(left, right, channel_order="rgb", max_stage=settings.max_stage),
            estimator=estimator,
            workload=left.shape[:2],
            deadline_s=self._deadline_s(frame, settings),
        )
        final: tuple[MatchResult, DisparityImage | None] | None = None
        for result in run:
            message = None
            if settings.publish_stages:
                message = disparity_message(result, geometry, header)
                self._stage_publishers[result.stage].publish(message)
            if settings.publish_confidence:
                self._confidence_publishers[result.stage].publish(float_image(confidence(result), header))
            with self._lock:
                latencies = self.statistics.stage_latencies_s.setdefault(result.stage, deque(maxlen=LATENCY_WINDOW))
                latencies.append(time.monotonic() - frame.arrival_monotonic_s)
            final = (result, message)
        result, message = final
        self._disparity_publisher.publish(message or disparity_message(result, geometry, header))
        if settings.publish_depth:
            self._depth_publisher.publish(float_image(depth(result, geometry), header))
        with self._lock:
            self.statistics.frames_processed += 1
            self.statistics.deadline_misses += run.missed_deadline
            counts = self.statistics.final_stage_counts
            counts[result.stage] = counts.get(result.stage, 0) + 1

    def _deadline_s(self, frame: Frame, settings: NodeSettings) -> float | None:
        """The deadline on the time.monotonic() line, or None."""
        if settings.deadline_ms <= 0:
            return None
        budget_s = settings.deadline_ms / 1e3
        if settings.deadline_reference == "arrival":
            return frame.arrival_monotonic_s + budget_s
        elapsed_s = (self.get_clock().now().nanoseconds - frame.stamp_ns) / 1e9
        return time.monotonic() + budget_s - elapsed_s

    def _count_error(self, text: str, *, rejected: bool) -> None:
        with self._lock:
            self.statistics.last_error = text
            self.statistics.frames_rejected += rejected
        self.get_logger().error(text, throttle_duration_sec=THROTTLE_S)

    # --- diagnostics ---------------------------------------------------------------------------
    def diagnostic_values(self) -> dict[str, str]:
        with self._lock:
            statistics, settings = self.statistics, self._settings
            values = {
                "frames received": statistics.frames_received,
                "frames processed": statistics.frames_processed,
                "frames dropped as stale": statistics.frames_dropped_stale,
                "frames rejected": statistics.frames_rejected,
                "frames held for camera_info": statistics.frames_held_for_camera_info,
                "deadline misses": statistics.deadline_misses,
                "device": settings.device,
                "deadline ms": settings.deadline_ms,
                "search range": self._matcher.describe_search(),
                "search range warning": self._matcher.range_warning or "",
                "last error": statistics.last_error,
            }
            for stage in STAGES[1:]:
                values[f"stage {stage} final count"] = statistics.final_stage_counts.get(stage, 0)
                latencies = statistics.stage_latencies_s.get(stage)
                for percentile in (50, 95):
                    value = np.percentile(latencies, percentile) * 1e3 if latencies else math.nan
                    values[f"stage {stage} latency p{percentile} ms"] = f"{value:.1f}"
        return {key: str(value) for key, value in values.items()}

    def _publish_diagnostics(self) -> None:
        values = self.diagnostic_values()
        problems = [values[key] for key in ("last error", "search range warning") if values[key]]
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_fully_qualified_name()}: stereo matching",
            message="; ".join(problems) or "ok",
            hardware_id=values["device"],
            values=[KeyValue(key=key, value=value) for key, value in values.items()],
        )
        self._diagnostics_publisher.publish(DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[status]))

    def destroy_node(self) -> None:
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=30)
        super().destroy_node()


def usage() -> str:
    """``hsm_node --help``: how to run it, its topics and every parameter with its default."""
    lines = ["usage: hsm_node [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] [-r FROM:=TO ...]]", "",
             "Anytime HSM stereo: subscribes to left/image_rect, right/image_rect, left/camera_info and",
             "right/camera_info; publishes disparity/stage_1..3, disparity and /diagnostics.", "", "parameters:"]
    for spec in PARAMETERS:
        lines.append(f"  {spec.name} (default {spec.default!r}{', read-only' if spec.read_only else ''}): "
                     f"{spec.description}")
    return "\n".join(lines)


def main(args: list[str] | None = None) -> int:
    """``hsm_node [--ros-args ...]``; ``--help`` before any ROS arguments prints :func:`usage`."""
    own = (sys.argv[1:] if args is None else args[1:])
    own = own[: own.index("--ros-args")] if "--ros-args" in own else own
    if "-h" in own or "--help" in own:
        print(usage())
        return 0
    use_large_data_transport()
    rclpy.init(args=args)
    node = None
    try:
        node = HsmNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError, CheckpointError) as error:
        print(f"hsm_node: error: {error}", file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
