"""hsm_node: the ROS 2 edge. Subscribes to a rectified stereo pair, publishes disparity stage by
stage within a deadline. The work lives in the matcher and the deadline rule; this file wires
ROS topics, parameters, a worker thread and the node's health report around them.

Two executables share one implementation: ``hsm_node`` (a plain node that configures and
activates itself) and ``hsm_lifecycle_node`` (a managed node: configure = load the weights and
warm up, activate = subscribe and publish, deactivate, cleanup, shutdown).
"""

from __future__ import annotations

import gc
import math
import sys
import threading
import time
import warnings
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException, ParameterNotDeclaredException
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future as RosFuture
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from ..anytime.calibration import LATE_ERRORS, find_table, table_path
from ..checkpoint import CheckpointError, load_network
from ..anytime.deadline import (FINISH, AnytimeRun, IdleMeasurement, Plan, ScaleStagePlanner, StageCostEstimator, Work,
                        idle_measurement)
from ..matcher import (SearchRangeWarning, SlowBackendWarning, StereoMatcher, as_rgb, default_weights_path,
                       network_max_disparity, stage_flops)
from ..model import MIN_SIZE, HSMNet
from ..sizes import parse_size
from .compressed import decode_image
from .convert import InputError, camera_info_warnings, header_stamp_ns, stereo_geometry
from .health import ExpiringText, HealthLimits, LossReport, RecentEvents, input_problem
from .outputs import FrameContext, Outputs
from .parameters import (NETWORK_PARAMETERS, PARAMETERS, POLICY_PARAMETERS, SEARCH_PARAMETERS, SPECS, NodeSettings,
                         ParameterSpec, as_declared_type, unknown_parameter)
from .sync import StereoSynchronizer
from .transport import use_large_data_transport

NODE_NAME = "hsm_node"
LATENCY_WINDOW = 200  # per-stage latencies kept for the diagnostics percentiles
THROTTLE_S = 5.0
LIMITS = HealthLimits()
#: How often the node checks for missing input: the warning comes this soon after silence_s.
INPUT_CHECK_S = 0.25
#: How long a shutting-down node waits for /diagnostics subscribers to receive its last report.
LAST_REPORT_S = 1.0


class Matcher(Protocol):
    #: Why the search range is one the weights were not validated at, or None.
    range_warning: str | None
    #: Why the backend and precision are far slower than the default, or None.
    backend_warning: str | None
    #: The precision the network runs in ("fp32", "bf16", "fp16").
    precision: str

    def stages(self, left: np.ndarray, right: np.ndarray, *, channel_order: str, max_stage: int) -> Any: ...

    def describe_search(self) -> str: ...

    def with_search(self, *, max_disparity: float, scale: float, confidence_threshold: float) -> Matcher: ...


MatcherFactory = Callable[[NodeSettings], Matcher]


@dataclass
class Frame:
    """A pair waiting for the worker, as it arrived: the messages themselves (decoded only on the
    worker, with the settings of that frame), both camera infos and the arrival time the deadline
    counts from. Hence not :class:`hsm_ros.datasets.Frame`, which holds decoded arrays."""

    left: Image | CompressedImage
    right: Image | CompressedImage
    left_info: CameraInfo
    right_info: CameraInfo
    stamp_ns: int
    arrival_monotonic_s: float
    #: When the worker took it (set by the worker).
    started_monotonic_s: float = 0.0


@dataclass
class Statistics:
    """Counters and latencies reported on /diagnostics (updated under the node's lock)."""

    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped_stale: int = 0
    frames_rejected: int = 0
    frames_held_for_camera_info: int = 0
    #: Images that left the pairing queue without a partner (overflow, or overtaken by a pair).
    images_unpaired: int = 0
    deadline_misses: int = 0
    #: Images per side since the last pair formed.
    images_since_pair: Counter = field(default_factory=Counter)
    rejections: Counter = field(default_factory=Counter)
    final_stage_counts: dict[int, int] = field(default_factory=dict)
    stage_latencies_s: dict[int, deque] = field(default_factory=dict)
    #: time.monotonic() of the newest pair, or of the activation before the first one.
    last_input_monotonic_s: float = 0.0
    #: Node clock minus the newest pair's stamp, seconds (None before the first pair).
    stamp_offset_s: float | None = None
    input_rate: RecentEvents = field(default_factory=lambda: RecentEvents(window_s=LIMITS.window_s))
    output_rate: RecentEvents = field(default_factory=lambda: RecentEvents(window_s=LIMITS.window_s))
    recent_misses: RecentEvents = field(default_factory=lambda: RecentEvents(window_s=LIMITS.window_s))
    recent_rejections: RecentEvents = field(default_factory=lambda: RecentEvents(window_s=LIMITS.window_s))
    last_error: ExpiringText = field(default_factory=lambda: ExpiringText(keep_s=LIMITS.window_s))
    #: The last warning about lost or dropped input.
    last_loss: ExpiringText = field(default_factory=lambda: ExpiringText(keep_s=LIMITS.window_s))

    def losses(self) -> dict[str, int]:
        """Input lost or dropped so far, by what happened to it (:class:`LossReport`'s totals)."""
        return {"pairs dropped unprocessed (a newer pair overtook them while the worker was busy)":
                self.frames_dropped_stale,
                "images never paired (none with the same stamp arrived on the other side)": self.images_unpaired}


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
            # The node logs matcher.range_warning and matcher.backend_warning itself.
            warnings.simplefilter("ignore", SearchRangeWarning)
            warnings.simplefilter("ignore", SlowBackendWarning)
            matcher = StereoMatcher(
                network=network,
                metadata=metadata,
                device=settings.device,
                max_disparity=settings.max_disparity,
                scale=settings.input_scale,
                confidence_threshold=settings.confidence_threshold,
                precision=settings.precision,
                backend=settings.backend,
            )
        self._networks = {key: loaded}  # keep only the network in use
        return matcher


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    descriptor = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        descriptor.additional_constraints = f"one of: {', '.join(spec.choices)}"
    if isinstance(spec.default, float) and spec.minimum is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=spec.minimum, to_value=spec.maximum)]
    elif isinstance(spec.default, int) and not isinstance(spec.default, bool) and spec.minimum is not None:
        descriptor.integer_range = [IntegerRange(from_value=spec.minimum, to_value=spec.maximum, step=1)]
    return descriptor


def _input_qos(depth: int) -> QoSProfile:
    """Subscriptions: best effort (receives from best-effort and reliable publishers alike)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)


def freeze_heap() -> None:
    """Take every object alive now (the imports, rclpy, torch, the network) out of the garbage
    collector's full collections. A full collection walks every tracked object while it holds the
    GIL: with torch loaded that is ~190,000 objects and ~100 ms on a 2-core EPYC, a stall of the
    stage in flight that no cost estimate foresees. Frozen, it walks only what was created since
    (``python scripts/gc_pause_bench.py``). Frozen objects are still freed by reference counting
    (a network replaced at runtime is); only reference cycles among them are never collected."""
    gc.collect()
    gc.freeze()


def _workload(size: tuple[int, int], settings: NodeSettings, scale: float) -> tuple:
    """Everything that sets a stage's cost: the deadline rule keeps its estimates per workload."""
    return (*size, settings.max_disparity, scale, settings.precision, settings.backend, settings.device)


def _stage_work(workload: tuple, stage: int | str) -> Work | None:
    """A stage's arithmetic for the estimator's prior: its FLOPs, within the rate class of what
    runs it (precision, backend, device); None for the finishing work."""
    if stage == FINISH:
        return None
    height, width, max_disparity, scale, *runs_on = workload
    return tuple(runs_on), stage_flops(height, width, max_disparity=max_disparity, scale=scale)[stage]


@dataclass(frozen=True)
class AutoScale:
    """``scale_policy: auto`` for one matcher: the planner over the accuracy table's entries and a
    matcher (sharing the network) per scale it may choose."""

    planner: ScaleStagePlanner
    matchers: dict[float, Matcher]
    metric: str
    table: str


def auto_scale(settings: NodeSettings, matcher: Matcher) -> tuple[AutoScale | None, str | None]:
    """``(AutoScale, None)`` under ``scale_policy: auto``; ``(None, why the node runs input_scale
    fixed)`` where no table serves; ``(None, None)`` under ``fixed``. AccuracyTableError (a
    ValueError) for a table file that is broken or belongs to other weights."""
    if settings.scale_policy != "auto":
        return None, None
    weights = settings.weights or str(default_weights_path())
    table = find_table(weights)
    fixed = f"scale_policy auto runs input_scale {settings.input_scale:g} fixed"
    if table is None:
        return None, (f"{fixed}: no accuracy table {table_path(weights)} for these weights (measure one with "
                      f"hsm_bench accuracy --calibrate --weights {weights})")
    errors = {pair: error for pair, error in table.errors_for(settings.max_disparity).items()
              if pair[0] <= settings.input_scale}
    if not errors:
        return None, f"{fixed}: {table_path(weights)} has no scale at or below input_scale {settings.input_scale:g}"
    scales = sorted({scale for scale, _ in errors})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchRangeWarning)  # the fixed matcher's warning is the one logged
        matchers = {scale: matcher.with_search(max_disparity=settings.max_disparity, scale=scale,
                                               confidence_threshold=settings.confidence_threshold)
                    for scale in scales}
    planner = ScaleStagePlanner(errors, network_ranges={
        scale: network_max_disparity(settings.max_disparity, scale) for scale in scales},
        miss_error=LATE_ERRORS[table.metric])
    return AutoScale(planner, matchers, table.metric, str(table_path(weights))), None


def _describe_plan(plan: Plan, metric: str) -> str:
    """``disparity/info``'s account of a frame's scale_policy auto choice."""
    predicted = "unknown" if plan.predicted_s is None else f"{plan.predicted_s * 1e3:.0f} ms"
    return (f"input scale {plan.scale:g} to stage {plan.last_stage}: expected {metric} {plan.expected_error:.1f}, "
            f"predicted {predicted}, miss risk {plan.miss_risk:.0%}"
            + (" (a probe: this scale's costs are re-measured)" if plan.probe else ""))


def _as_declared_types(parameters: list[Parameter]) -> list[Parameter]:
    """rclpy's pre-set hook: an integer given for a double parameter becomes that double (at
    start-up from ``-p``/YAML and at runtime), instead of a type error."""
    converted = []
    for parameter in parameters:
        value = as_declared_type(parameter.name, parameter.value)
        converted.append(parameter if value is parameter.value else Parameter(parameter.name, value=value))
    return converted


class HsmBehaviour:
    """What hsm_node does, for :class:`HsmNode` and :class:`HsmLifecycleNode` alike (a mixin
    over rclpy's Node). ``_declare`` at construction; then ``_configure``, ``_activate``,
    ``_deactivate``, ``_cleanup`` as the lifecycle transitions (a plain node runs the first two)."""

    def _declare(self: Any, matcher_factory: MatcherFactory | None) -> None:
        self.add_pre_set_parameters_callback(self._before_set_parameters)  # runtime changes
        # Start-up values (-p, --params-file) are checked against the declared type without the
        # pre-set hook; rclpy keeps them in _parameter_overrides, its only view of them before
        # declaration, so the same conversion is applied there.
        overrides = self._parameter_overrides
        for parameter in _as_declared_types([overrides[name] for name in SPECS if name in overrides]):
            overrides[parameter.name] = parameter
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, _descriptor(spec))
        # rclpy ignores a start-up value of a parameter nobody declares (the qos_overrides.* are
        # declared with their topics, later).
        for name in sorted(overrides):
            if not self.has_parameter(name) and not name.startswith("qos_overrides."):
                self.get_logger().warning(f"ignoring unknown parameter {unknown_parameter(name, SPECS)}")
        self._settings = NodeSettings.from_values({spec.name: self.get_parameter(spec.name).value
                                                   for spec in PARAMETERS})
        self._matcher_factory = matcher_factory or NetworkMatcherFactory()
        self._lock = threading.Condition()
        self._matcher: Matcher | None = None
        self._auto: AutoScale | None = None
        self._policy_note = ""
        self._estimator = StageCostEstimator(work=_stage_work)
        #: (height, width) the node learns stage costs at between frames: the newest frame's, or
        #: the camera_info's before the first frame.
        self._idle_size: tuple[int, int] | None = None
        self._idle_image: np.ndarray | None = None
        self._synchronizer = self._new_synchronizer(self._settings)
        self._camera_infos: dict[str, CameraInfo] = {}
        self._held_for_camera_info: tuple[Any, Any, int, float] | None = None
        self._pending: Frame | None = None
        self._outputs: Outputs | None = None
        #: (relative topic name, subscription) of each input.
        self._input_subscriptions: list[tuple[str, Any]] = []
        self._worker: threading.Thread | None = None
        #: Work for the worker besides frames (:meth:`_on_worker`), done first.
        self._jobs: deque[tuple[Callable[[], Any], Future]] = deque()
        self._stopping = False
        self._busy = False
        self._active = False
        self._finalized = False
        self._inputs_warned_at = -math.inf
        #: Done when a lifecycle shutdown has ended the node: the process then exits.
        self.finished = RosFuture()
        self.statistics = Statistics()
        self._loss_report = LossReport(every_s=THROTTLE_S)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # A steady clock: under use_sim_time a ROS-time timer stalls with the bag's /clock.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.create_timer(INPUT_CHECK_S, self._check_inputs, clock=steady)

    # --- lifecycle -------------------------------------------------------------------------
    def _configure(self: Any) -> None:
        """Start the worker, load the network on it (ValueError, FileNotFoundError or
        CheckpointError if it cannot be) and warm it up at ``warmup_size``."""
        settings = self._settings
        with self._lock:
            self._stopping = False
        self._worker = threading.Thread(target=self._work, name="hsm_inference", daemon=True)
        self._worker.start()
        try:
            matcher, auto, fixed_because = self._on_worker(lambda: self._load(settings))
        except BaseException:
            self._cleanup()
            raise
        with self._lock:
            self._matcher, self._auto = matcher, auto
        self._warn_about_range(matcher)
        if matcher.backend_warning is not None:
            self.get_logger().warning(matcher.backend_warning)
        self._log_policy(auto, fixed_because)

    def _load(self: Any, settings: NodeSettings) -> tuple[Matcher, AutoScale | None, str | None]:
        """The matcher and scale policy for ``settings``, warmed up at ``warmup_size`` (on the worker)."""
        matcher = self._matcher_factory(settings)
        auto, fixed_because = auto_scale(settings, matcher)
        scales = auto.matchers if auto is not None else {settings.input_scale: matcher}
        if not settings.warmup_size:
            # The smallest pair the network takes, once, at the smallest scale: the process's
            # first-call set-up (thread pool, oneDNN) is paid here rather than by the first frame,
            # and the priors get a first measured rate. The camera's size is learned between frames.
            smallest = min(scales)
            self._warm_up(scales[smallest], np.zeros((MIN_SIZE, MIN_SIZE, 3), np.uint8), settings, smallest, runs=1)
        else:
            # Under auto, every scale it may choose: each size pays its own first-call set-up.
            width, height = parse_size(settings.warmup_size, name="warmup_size")
            image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
            started = time.monotonic()
            for scale, each in scales.items():
                self._warm_up(each, image, settings, scale, runs=3)
            self.get_logger().info(f"warmed up at {width}x{height}, input scales "
                                   f"{', '.join(f'{scale:g}' for scale in scales)}, in {time.monotonic() - started:.2f} s")
        freeze_heap()
        return matcher, auto, fixed_because

    def _on_worker(self: Any, job: Callable[[], Any]) -> Any:
        """``job()`` run on the worker thread, after the frame in flight; its result or its
        exception. Every torch call of the node runs on that one thread: a second thread that
        ran one (loading weights, say) would keep a second OpenMP thread team, and with more
        OpenMP threads than cores libgomp stops spinning between parallel regions, which slowed
        the network by 13-38 % at stage 3 (docs/performance.md, "The node's overhead")."""
        if threading.current_thread() is self._worker:
            return job()
        done = Future()
        with self._lock:
            if self._stopping or self._worker is None:
                raise RuntimeError("the node's worker has stopped")
            self._jobs.append((job, done))
            self._lock.notify_all()
        return done.result()

    def _warm_up(self: Any, matcher: Matcher, image: np.ndarray, settings: NodeSettings, scale: float, *,
                 runs: int) -> None:
        """``image`` as both views through every stage ``runs`` times, unpublished: the first run
        pays the first-call set-up (the estimator does not keep a key's first duration), the
        others measure the stage costs at ``scale`` for the image's size (two, so that one slow
        run does not set a scale's cost), so that frames of that size are planned on
        measurements. Under a deadline a run stops at the stage that ends past four times the
        budget: later stages could not fit, and at a large size a full run at full scale would
        cost seconds for nothing."""
        limit_s = 4 * settings.deadline_ms / 1e3 if settings.deadline_ms > 0 else math.inf
        last_stage = settings.max_stage
        for _ in range(runs):
            started = time.monotonic()
            run = AnytimeRun(matcher.stages(image, image, channel_order="rgb", max_stage=last_stage),
                             estimator=self._estimator, workload=_workload(image.shape[:2], settings, scale),
                             deadline_s=None, last_stage=last_stage)
            for result in run:
                if time.monotonic() - started > limit_s:
                    last_stage = result.stage
                    run.close()
                    break

    def _activate(self: Any) -> None:
        """Subscribe to the inputs and create the publishers."""
        settings = self._settings
        outputs = Outputs(self)
        compressed = settings.image_transport == "compressed"
        image_type, suffix = (CompressedImage, "/compressed") if compressed else (Image, "")
        options = QoSOverridingOptions.with_default_policies()
        subscriptions = []
        for side in ("left", "right"):
            for kind, topic, callback in ((image_type, f"{side}/image_rect{suffix}", self._on_image),
                                          (CameraInfo, f"{side}/camera_info", self._on_info)):
                # A profile each: rclpy applies a topic's qos_overrides to the profile object in place.
                subscriptions.append((topic, self.create_subscription(
                    kind, topic, lambda message, s=side, c=callback: c(s, message), _input_qos(settings.queue_size),
                    qos_overriding_options=options)))
        with self._lock:
            self._outputs, self._input_subscriptions, self._active = outputs, subscriptions, True
            self.statistics.last_input_monotonic_s = time.monotonic()
        self.get_logger().info(
            f"ready: device {settings.device}, precision {self._matcher.precision}, "
            f"weights {settings.weights or 'shipped default'}, "
            f"{self._matcher.describe_search()}, deadline {settings.deadline_ms:g} ms; "
            f"in: {', '.join(subscription.topic_name for _, subscription in subscriptions)}; "
            f"out: {', '.join(outputs.topics(settings))}"
        )

    def _deactivate(self: Any) -> None:
        """Stop taking frames, let the frame in flight end at its next stage, drop the topics."""
        with self._lock:
            self._active = False
            self._pending, self._held_for_camera_info = None, None
            self._synchronizer.clear()
            self._lock.wait_for(lambda: not self._busy, timeout=30)
            outputs, subscriptions = self._outputs, self._input_subscriptions
            self._outputs, self._input_subscriptions = None, []
        for _, subscription in subscriptions:
            self.destroy_subscription(subscription)
        if outputs is not None:
            outputs.destroy()

    def _cleanup(self: Any) -> None:
        """Stop the worker and release the network."""
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        if self._worker is not None and self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=30)
        self._worker = None
        with self._lock:
            self._matcher = None
            self._camera_infos.clear()
            jobs, self._jobs = self._jobs, deque()
        for _, done in jobs:
            done.set_exception(RuntimeError("the node's worker has stopped"))

    def _log_policy(self: Any, auto: AutoScale | None, fixed_because: str | None) -> None:
        """Log the scale policy in force and keep it for /diagnostics."""
        if fixed_because is not None:
            self._policy_note = fixed_because
            self.get_logger().warning(fixed_because)
        elif auto is not None:
            self._policy_note = (f"auto: under a deadline, input scales {', '.join(f'{scale:g}' for scale in auto.matchers)}"
                                 f" ranked by {auto.table}")
            self.get_logger().info(f"scale_policy {self._policy_note}")
        else:
            self._policy_note = "fixed"

    def _warn_about_range(self: Any, matcher: Matcher) -> None:
        if matcher.range_warning is not None:
            self.get_logger().warning(matcher.range_warning)

    # --- parameters -------------------------------------------------------------------------
    def _before_set_parameters(self: Any, parameters: list[Parameter]) -> list[Parameter]:
        """rclpy's pre-set hook: a parameter the node does not have is refused by name (rclpy's own
        refusal lists none), with the closest one the node has."""
        unknown = [parameter.name for parameter in parameters if not self.has_parameter(parameter.name)]
        if unknown:
            raise ParameterNotDeclaredException(", ".join(unknown_parameter(name, SPECS) for name in unknown))
        return _as_declared_types(parameters)

    def _on_set_parameters(self: Any, parameters: list[Parameter]) -> SetParametersResult:
        # Only the table's parameters; rclpy declares the read-only qos_overrides.* itself.
        changes = {parameter.name: parameter.value for parameter in parameters if parameter.name in SPECS}
        try:
            candidate = self._settings.with_changes(changes)
            matcher = None
            if self._matcher is not None and candidate.differs(self._settings, NETWORK_PARAMETERS):
                # Another network: loaded and checked now (on the worker, after the frame in
                # flight), so that a bad file is refused.
                matcher = self._on_worker(lambda: self._matcher_factory(candidate))
            elif self._matcher is not None and candidate.differs(self._settings, SEARCH_PARAMETERS):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SearchRangeWarning)  # logged below
                    matcher = self._matcher.with_search(max_disparity=candidate.max_disparity,
                                                        scale=candidate.input_scale,
                                                        confidence_threshold=candidate.confidence_threshold)
            policy = None
            if self._matcher is not None and (matcher is not None or candidate.differs(self._settings,
                                                                                       POLICY_PARAMETERS)):
                policy = auto_scale(candidate, matcher or self._matcher)
        except (ValueError, FileNotFoundError, CheckpointError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        with self._lock:
            if matcher is not None:
                # The worker takes the new matcher with its next frame; the frame in flight ends on the old.
                self._matcher = matcher
                self.get_logger().info(f"matcher: {matcher.describe_search()}")
                self._warn_about_range(matcher)
            if policy is not None:
                self._auto = policy[0]
                self._log_policy(*policy)
            if (candidate.approximate_sync, candidate.sync_tolerance_s, candidate.queue_size) != (
                self._settings.approximate_sync, self._settings.sync_tolerance_s, self._settings.queue_size
            ):
                self._synchronizer = self._new_synchronizer(candidate)
            for name in changes:
                old, new = getattr(self._settings, name), getattr(candidate, name)
                if old != new:
                    self.get_logger().info(f"{name}: {old!r} -> {new!r}")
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
    def _on_image(self: Any, side: str, message: Image | CompressedImage) -> None:
        with self._lock:
            if not self._active:
                return
            self.statistics.images_since_pair[side] += 1
            unpaired = self._synchronizer.unpaired_dropped
            pair = self._synchronizer.add(side, header_stamp_ns(message.header), message)
            self.statistics.images_unpaired += self._synchronizer.unpaired_dropped - unpaired
            if pair is None:
                return
            self.statistics.images_since_pair.clear()
            self.statistics.frames_received += 1
            self.statistics.input_rate.add()
            self.statistics.last_input_monotonic_s = time.monotonic()
            left, right, stamp_ns = pair
            self.statistics.stamp_offset_s = (self.get_clock().now().nanoseconds - stamp_ns) / 1e9
            self._dispatch(left, right, stamp_ns, time.monotonic())

    def _on_info(self: Any, side: str, message: CameraInfo) -> None:
        with self._lock:
            if not self._active:
                return
            self._camera_infos[side] = message
            if side == "left" and self._idle_size is None and message.height and message.width:
                self._idle_size = (message.height, message.width)
                self._lock.notify_all()  # the worker may learn costs at this size
            if self._held_for_camera_info is not None and len(self._camera_infos) == 2:
                held, self._held_for_camera_info = self._held_for_camera_info, None
                self._dispatch(*held)

    def _dispatch(self: Any, left: Any, right: Any, stamp_ns: int, arrival_s: float) -> None:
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
        self._lock.notify_all()

    # --- the worker thread -------------------------------------------------------------------
    def _work(self: Any) -> None:
        while True:
            with self._lock:
                learning = None
                while self._pending is None and not self._jobs and not self._stopping:
                    learning = self._idle_measurement()
                    if learning is not None:
                        break
                    self._lock.wait()
                if self._stopping:
                    return
                job = self._jobs.popleft() if self._jobs else None
                if learning is not None:
                    self._busy = True
                elif job is None:
                    frame, self._pending = self._pending, None
                    frame.started_monotonic_s = time.monotonic()
                    settings, matcher, estimator, outputs = self._settings, self._matcher, self._estimator, self._outputs
                    auto = self._auto
                    self._busy = True
            if job is not None:
                work, done = job
                try:
                    done.set_result(work())
                except BaseException as error:  # the caller re-raises it
                    done.set_exception(error)
                continue
            if learning is not None:
                try:
                    self._learn(*learning)
                except Exception as error:  # learning must not stop the node either
                    if not self._interrupted():
                        self._count_error(f"measuring stage costs failed: {type(error).__name__}: {error}")
                finally:
                    with self._lock:
                        self._busy = False
                        self._lock.notify_all()
                continue
            try:
                self._process(frame, settings, matcher, auto, estimator, outputs)
            except InputError as error:
                self._reject(error)
            except Exception as error:  # a failing frame must not stop the node
                if self._interrupted():
                    pass  # shutting down or deactivated mid-frame: nothing to report
                else:
                    self._count_error(f"matching failed: {type(error).__name__}: {error}")
            finally:
                with self._lock:
                    self._busy = False
                    self._lock.notify_all()

    def _interrupted(self: Any) -> bool:
        return self._stopping or not self._active or not self.context.ok()

    def _idle_measurement(self: Any) -> tuple[IdleMeasurement, Matcher, NodeSettings, tuple[int, int]] | None:
        """What the worker measures while no frame waits (called with the lock held): the
        deadline rule's :func:`idle_measurement` at the newest frame's size, None when there is
        nothing to learn (no deadline, no size yet, every useful stage measured)."""
        settings, auto, matcher, size = self._settings, self._auto, self._matcher, self._idle_size
        if not self._active or matcher is None or size is None or settings.deadline_ms <= 0:
            return None
        matchers = auto.matchers if auto is not None else {settings.input_scale: matcher}
        measurement = idle_measurement(self._estimator, workload=lambda scale: _workload(size, settings, scale),
                                       scales=matchers, budget_s=settings.deadline_ms / 1e3,
                                       max_stage=settings.max_stage)
        return None if measurement is None else (measurement, matchers[measurement.scale], settings, size)

    def _learn(self: Any, measurement: IdleMeasurement, matcher: Matcher, settings: NodeSettings,
               size: tuple[int, int]) -> None:
        """One measuring run between frames (on the worker): as many stages as fit the slot, each
        measured; it ends at the stage in flight when a frame or a job arrives."""
        if self._idle_image is None or self._idle_image.shape[:2] != size:
            self._idle_image = np.random.default_rng(0).integers(0, 256, (*size, 3), dtype=np.uint8)
        image = self._idle_image
        run = AnytimeRun(matcher.stages(image, image, channel_order="rgb", max_stage=settings.max_stage),
                         estimator=self._estimator, workload=_workload(size, settings, measurement.scale),
                         deadline_s=None, last_stage=settings.max_stage, slot_s=measurement.slot_s)
        for _ in run:
            with self._lock:
                if self._pending is not None or self._jobs or self._interrupted():
                    run.close()
                    return

    def _process(self: Any, frame: Frame, settings: NodeSettings, matcher: Matcher, auto: AutoScale | None,
                 estimator: StageCostEstimator, outputs: Outputs) -> None:
        left, left_order = decode_image(frame.left, max_pixels=settings.max_image_pixels)
        right, right_order = decode_image(frame.right, max_pixels=settings.max_image_pixels)
        if left.shape[:2] != right.shape[:2]:
            raise InputError(
                f"left {left.shape[1]}x{left.shape[0]} and right {right.shape[1]}x{right.shape[0]} differ in size",
                reason="image size")
        left, right = as_rgb(left, left_order, "left"), as_rgb(right, right_order, "right")
        header = frame.left.header
        geometry = stereo_geometry(frame.left_info, frame.right_info, image_size=(left.shape[1], left.shape[0]))
        for warning in camera_info_warnings(frame.left_info, frame_id=header.frame_id):
            self.get_logger().warning(warning, throttle_duration_sec=THROTTLE_S)
        context = FrameContext(header=header, left_info=frame.left_info, right_info=frame.right_info,
                               geometry=geometry, left_rgb=left)
        deadline_s = self._deadline_s(frame, settings)
        times = {"queued ms": frame.started_monotonic_s, "decoded ms": time.monotonic()}
        size = left.shape[:2]
        scale, plan = settings.input_scale, None
        with self._lock:
            self._idle_size = size  # costs are learned between frames at the size frames have
        if auto is not None and deadline_s is not None:
            plan = auto.planner.plan(estimator, workload=lambda each: _workload(size, settings, each),
                                     budget_s=deadline_s - time.monotonic(), max_stage=settings.max_stage)
            scale, matcher = plan.scale, auto.matchers[plan.scale]
        run = self._anytime_run(matcher, left, right, size, settings, scale, plan, deadline_s, estimator)
        answer = None
        while answer is None:
            for result in run:
                if self._interrupted():
                    run.close()
                    return
                times[f"stage {result.stage} ms"] = time.monotonic()
                final = not run.next_stage_fits()
                # A run that stopped short of its plan (the frame ran slow, or stale measurements
                # rescaled by this frame's stage 1 put the next stage past the deadline) gives way
                # to a better plan for the time left. Its stage is then not published: the stage
                # topics carry the stages this run published before it, then the fallback's.
                fallback = None if not final or plan is None else auto.planner.fall_back(
                    plan, stage=result.stage, estimator=estimator, workload=lambda each: _workload(size, settings, each),
                    budget_s=deadline_s - time.monotonic(), max_stage=settings.max_stage)
                if fallback is not None:
                    run.close()
                    plan, scale, matcher = fallback, fallback.scale, auto.matchers[fallback.scale]
                    run = self._anytime_run(matcher, left, right, size, settings, scale, plan, deadline_s, estimator)
                    break
                message = outputs.publish_disparity(result, context, settings, final=final)
                if final:
                    run.finish()
                    times["disparity published ms"] = time.monotonic()
                    answer = (result, message)
                    if plan is not None:
                        auto.planner.observe(plan, stage=result.stage, published_s=times["disparity published ms"])
                with self._lock:
                    latencies = self.statistics.stage_latencies_s.setdefault(result.stage,
                                                                             deque(maxlen=LATENCY_WINDOW))
                    latencies.append(time.monotonic() - frame.arrival_monotonic_s)
                outputs.publish_stage_extras(result, context, settings)
        result, message = answer
        with self._lock:
            statistics = self.statistics
            statistics.frames_processed += 1
            statistics.output_rate.add()
            statistics.recent_rejections.add(False)
            statistics.deadline_misses += run.missed_deadline
            if deadline_s is not None:
                statistics.recent_misses.add(run.missed_deadline)
            statistics.final_stage_counts[result.stage] = statistics.final_stage_counts.get(result.stage, 0) + 1
        # Timings on time.monotonic() (CLOCK_MONOTONIC: one line for every process on the machine),
        # so that a subscriber can split its latency into transport, queueing, compute and publishing.
        info = {
            "stage": str(result.stage),
            "bin spacing px": f"{result.bin_spacing:g}",
            "searched range px": f"{result.max_disparity:g}",
            "deadline missed": str(run.missed_deadline).lower(),
            "skipped stage": str(run.skipped_stage or ""),
            "margin ms": f"{estimator.margin() * 1e3:.1f}",
            "input scale": f"{scale:g}",
            "plan": "" if plan is None else _describe_plan(plan, auto.metric),
            "arrival monotonic s": f"{frame.arrival_monotonic_s:.6f}",
            **{name: f"{(at - frame.arrival_monotonic_s) * 1e3:.2f}" for name, at in times.items()},
        }
        outputs.publish_companions(result, context, message, info, settings)

    @staticmethod
    def _anytime_run(matcher: Matcher, left: np.ndarray, right: np.ndarray, size: tuple[int, int],
                     settings: NodeSettings, scale: float, plan: Plan | None, deadline_s: float | None,
                     estimator: StageCostEstimator) -> AnytimeRun:
        """The frame's stages at ``scale`` under the anytime rule. At a planned scale the rule still
        decides stage by stage: it stops early when the frame runs late, and goes past the planned
        stage when a later one is freshly measured and turns out to fit."""
        return AnytimeRun(
            matcher.stages(left, right, channel_order="rgb", max_stage=settings.max_stage),
            estimator=estimator,
            workload=_workload(size, settings, scale),
            deadline_s=deadline_s,
            last_stage=settings.max_stage,
            planned_stage=None if plan is None else plan.last_stage,
        )

    def _deadline_s(self: Any, frame: Frame, settings: NodeSettings) -> float | None:
        """The deadline on the time.monotonic() line, or None."""
        if settings.deadline_ms <= 0:
            return None
        budget_s = settings.deadline_ms / 1e3
        if settings.deadline_reference == "arrival":
            return frame.arrival_monotonic_s + budget_s
        elapsed_s = (self.get_clock().now().nanoseconds - frame.stamp_ns) / 1e9
        return time.monotonic() + budget_s - elapsed_s

    def _reject(self: Any, error: InputError) -> None:
        reason = getattr(error, "reason", "input")
        with self._lock:
            self.statistics.frames_rejected += 1
            self.statistics.rejections[reason] += 1
            self.statistics.recent_rejections.add(True)
        self._count_error(f"skipped a frame: {error}")

    def _count_error(self: Any, text: str) -> None:
        with self._lock:
            self.statistics.last_error.set(text)
        self.get_logger().error(text, throttle_duration_sec=THROTTLE_S)

    # --- health ------------------------------------------------------------------------------
    def input_problems(self: Any) -> list[str]:
        """Why no stereo pairs arrive, topic by topic (empty if each input has a publisher)."""
        with self._lock:
            subscriptions = list(self._input_subscriptions)
            images = dict(self.statistics.images_since_pair)
            compressed = self._settings.image_transport == "compressed"
        known = [name for name, _ in self.get_topic_names_and_types()]
        problems = []
        for relative, subscription in subscriptions:
            topic = subscription.topic_name
            elsewhere = [name for name in known if name.endswith("/" + relative) and name != topic
                         and self.count_publishers(name) > 0]
            other_transport = None
            if relative.endswith("/image_rect") or relative.endswith("/image_rect/compressed"):
                other = topic.removesuffix("/compressed") if compressed else topic + "/compressed"
                if self.count_publishers(other) > 0:
                    other_transport = (other, "raw" if compressed else "compressed")
            problem = input_problem(topic, subscription.qos_profile, self.get_publishers_info_by_topic(topic),
                                    relative_name=relative, same_name_elsewhere=elsewhere,
                                    other_transport=other_transport)
            if problem is not None:
                problems.append(problem)
        if not problems and images.get("left") and images.get("right"):
            problems.append(f"images arrive ({images['left']} left, {images['right']} right) but no pair has "
                            "formed: left and right stamps differ; set approximate_sync (and sync_tolerance_s)")
        return problems

    def _check_inputs(self: Any) -> None:
        """A warning, at most every THROTTLE_S, when no pair arrived for LIMITS.silence_s: which
        input lacks what."""
        now = time.monotonic()
        with self._lock:
            silent_s = now - self.statistics.last_input_monotonic_s
            if not self._active or silent_s < LIMITS.silence_s or now - self._inputs_warned_at < THROTTLE_S:
                return
            self._inputs_warned_at = now
        problems = self.input_problems()
        self.get_logger().warning(
            f"no stereo pair for {silent_s:.0f} s: " + ("; ".join(problems) or "every input has a publisher"))

    def diagnostic_values(self: Any) -> dict[str, str]:
        with self._lock:
            statistics, settings, matcher = self.statistics, self._settings, self._matcher
            miss_share, miss_count = statistics.recent_misses.share()
            rejection_share, rejection_count = statistics.recent_rejections.share()
            values = {
                "state": self._state(),
                "frames received": statistics.frames_received,
                "frames processed": statistics.frames_processed,
                "frames dropped as stale": statistics.frames_dropped_stale,
                "images never paired": statistics.images_unpaired,
                "frames rejected": statistics.frames_rejected,
                "rejections by reason": ", ".join(f"{reason}: {count}"
                                                  for reason, count in sorted(statistics.rejections.items())),
                "frames held for camera_info": statistics.frames_held_for_camera_info,
                "deadline misses": statistics.deadline_misses,
                "input rate hz": f"{statistics.input_rate.rate_hz():.2f}",
                "output rate hz": f"{statistics.output_rate.rate_hz():.2f}",
                f"recent deadline-miss share ({LIMITS.window_s:g} s)": f"{miss_share:.2f} of {miss_count}",
                f"recent rejection share ({LIMITS.window_s:g} s)": f"{rejection_share:.2f} of {rejection_count}",
                "stamp offset s": "" if statistics.stamp_offset_s is None else f"{statistics.stamp_offset_s:.3f}",
                "device": settings.device,
                "scale policy": self._policy_note,
                "deadline ms": settings.deadline_ms,
                "search range": matcher.describe_search() if matcher is not None else "",
                "search range warning": (matcher.range_warning or "") if matcher is not None else "",
                "last error": statistics.last_error.get(),
                "recent input losses": statistics.last_loss.get(),
            }
            for stage in (1, 2, 3):
                values[f"stage {stage} final count"] = statistics.final_stage_counts.get(stage, 0)
                latencies = statistics.stage_latencies_s.get(stage)
                for percentile in (50, 95):
                    value = np.percentile(latencies, percentile) * 1e3 if latencies else math.nan
                    values[f"stage {stage} latency p{percentile} ms"] = f"{value:.1f}"
            problems = self._problems(statistics, settings, miss_share, miss_count, rejection_share, rejection_count)
        values = {key: str(value) for key, value in values.items()}
        values["problems"] = "; ".join(problems + [values[key] for key in ("last error", "search range warning",
                                                                          "recent input losses") if values[key]])
        return values

    def _problems(self: Any, statistics: Statistics, settings: NodeSettings, miss_share: float, miss_count: int,
                  rejection_share: float, rejection_count: int) -> list[str]:
        """What turns /diagnostics WARN, besides the last error and the search-range warning
        (called with the lock held)."""
        problems = ["shut down (lifecycle shutdown): the node publishes nothing more"] if self._finalized else []
        silent_s = time.monotonic() - statistics.last_input_monotonic_s
        if self._active and silent_s > LIMITS.silence_s:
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

    def _state(self: Any) -> str:
        """The lifecycle state /diagnostics reports (called with the lock held)."""
        if self._finalized:
            return "finalized"
        return "active" if self._active else ("inactive" if self._matcher is not None else "unconfigured")

    def _warn_about_losses(self: Any) -> None:
        """A warning, at most every THROTTLE_S, with what was lost or dropped since the last one."""
        with self._lock:
            text = self._loss_report.report(self.statistics.losses())
            if text is None:
                return
            self.statistics.last_loss.set(text)
            rates = (f"input {self.statistics.input_rate.rate_hz():.1f} pairs/s, output "
                     f"{self.statistics.output_rate.rate_hz():.1f} frames/s over {LIMITS.window_s:g} s")
        self.get_logger().warning(
            f"input dropped: {text}; {rates}. The node matches one pair at a time and takes the newest: set "
            "deadline_ms, a smaller input_scale or a lower camera rate. An image whose partner never came was lost "
            "on the way or stamped differently: a reliable subscription "
            "(qos_overrides.<topic>.subscription.reliability:=reliable) or approximate_sync")

    def _publish_diagnostics(self: Any) -> None:
        self._warn_about_losses()
        values = self.diagnostic_values()
        problems = values.pop("problems")
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_fully_qualified_name()}: stereo matching",
            message=problems or "ok",
            hardware_id=values["device"],
            values=[KeyValue(key=key, value=value) for key, value in values.items()],
        )
        self._diagnostics_publisher.publish(DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()),
                                                            status=[status]))

    def _stop(self: Any) -> None:
        if self._active:
            self._deactivate()
        self._cleanup()


class HsmNode(HsmBehaviour, Node):
    """The anytime HSM node (see docs/ros.md for topics and parameters): configures and
    activates itself at construction."""

    def __init__(self, *, matcher_factory: MatcherFactory | None = None, **node_options: Any) -> None:
        Node.__init__(self, NODE_NAME, **node_options)
        self._declare(matcher_factory)
        self._configure()
        self._activate()

    def destroy_node(self) -> None:
        self._stop()
        super().destroy_node()


class HsmLifecycleNode(HsmBehaviour, LifecycleNode):
    """The managed variant (``hsm_lifecycle_node``): starts unconfigured; configure loads the
    weights and warms up, activate subscribes and publishes, deactivate stops both, cleanup
    releases the network, shutdown ends it. A transition that fails says why in the log."""

    def __init__(self, *, matcher_factory: MatcherFactory | None = None, **node_options: Any) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **node_options)
        self._declare(matcher_factory)

    def _transition(self, name: str, action: Callable[[], None]) -> TransitionCallbackReturn:
        try:
            action()
        except (ValueError, FileNotFoundError, CheckpointError) as error:
            self.get_logger().error(f"{name} failed: {error}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("configure", self._configure)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("activate", self._activate)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("deactivate", self._deactivate)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("cleanup", self._cleanup)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = self._transition("shutdown", self._stop)
        with self._lock:
            self._finalized = True
        # The last report says so; the process ends once this transition has answered.
        self._publish_diagnostics()
        self._diagnostics_publisher.wait_for_all_acked(Duration(seconds=LAST_REPORT_S))
        self.finished.set_result(True)
        return result

    def destroy_node(self) -> None:
        self._stop()
        super().destroy_node()


def _run(node_class: type, program: str, args: list[str] | None) -> int:
    use_large_data_transport()
    # rclpy's own SIGINT handler shuts the context down under the worker's feet (its next publish
    # fails); the KeyboardInterrupt that hsm_ros.cli.signals raises on SIGINT and SIGTERM instead
    # lets the node stop its worker first.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = node_class()
        rclpy.spin_until_future_complete(node, node.finished)  # a lifecycle shutdown completes it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError, CheckpointError, ParameterException) as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(args: list[str] | None = None) -> int:
    """``hsm_node [--ros-args ...]`` (the console script is :func:`hsm_ros.cli.node.main`)."""
    return _run(HsmNode, NODE_NAME, args)


def lifecycle_main(args: list[str] | None = None) -> int:
    """``hsm_lifecycle_node [--ros-args ...]``: the managed node, driven by lifecycle_msgs services."""
    return _run(HsmLifecycleNode, "hsm_lifecycle_node", args)
