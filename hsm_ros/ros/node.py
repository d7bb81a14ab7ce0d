"""hsm_node: the ROS 2 edge. Subscribes to a rectified stereo pair, publishes disparity stage by
stage within a deadline. The work lives in the matcher and the anytime controller
(:mod:`hsm_ros.anytime`); the node wires ROS topics and parameters around them, from parts each
with one concern: pairing (:mod:`.pairing`), the worker thread (:mod:`.worker`), a frame on the
worker (:mod:`.frames`) and the node's health (:mod:`.diagnostics`). Here: lifecycle, parameters.

Two executables share one implementation: ``hsm_node`` (a plain node that configures and
activates itself) and ``hsm_lifecycle_node`` (a managed node: configure = load the weights and
warm up, activate = subscribe and publish, deactivate, cleanup, shutdown).
"""

from __future__ import annotations

import functools
import gc
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future as RosFuture
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from ..anytime import AnytimeController, IdleMeasurement, StageCostEstimator, frame_deadline_s
from ..checkpoint import CheckpointError
from ..messages import InputError
from ..model import MIN_SIZE
from ..serving import Side
from ..sizes import parse_size
from ..topics import SIDES, compressed
from . import matching
from .declaration import DeclaredParameters
from .diagnostics import THROTTLE_S, NodeDiagnostics
from .frames import FramePublisher, decode, frame_info
from .matching import Matcher, MatcherFactory, NetworkMatcherFactory, NodeAutoScale, scale_policy, stage_work, workload
from .outputs import Outputs
from .pairing import Frame, InputImage, Pairing
from .parameters import NETWORK_PARAMETERS, POLICY_PARAMETERS, SEARCH_PARAMETERS, SPECS, NodeSettings
from .qos import input_qos
from .transport import use_large_data_transport
from .worker import Task, Worker

NODE_NAME = "hsm_node"
#: How long a shutting-down node waits for /diagnostics subscribers to receive its last report.
LAST_REPORT_S = 1.0


def freeze_heap() -> None:
    """Take every object alive now (the imports, rclpy, torch, the network) out of the garbage
    collector's full collections, which walk every tracked object while they hold the GIL: a
    stall of the stage in flight that no cost estimate foresees. Frozen, a collection walks only
    what was created since (docs/performance.md; ``python benchmarks/gc_pause_bench.py``). Frozen
    objects are still freed by reference counting (a network replaced at runtime is); only
    reference cycles among them are never collected."""
    gc.collect()
    gc.freeze()


class HsmBehaviour(DeclaredParameters, NodeDiagnostics):
    """What hsm_node does, for :class:`HsmNode` and :class:`HsmLifecycleNode` alike.
    ``_declare`` at construction; then ``_configure``, ``_activate``, ``_deactivate``,
    ``_cleanup`` as the lifecycle transitions (a plain node runs the first two)."""

    def _declare(self, matcher_factory: MatcherFactory | None) -> None:
        self._settings = self._declare_parameters()
        self._matcher_factory: MatcherFactory = matcher_factory or NetworkMatcherFactory()
        self._lock = threading.Condition()
        self._matcher = None
        self._auto: NodeAutoScale | None = None
        self._policy_note = ""
        self._anytime = AnytimeController(StageCostEstimator(work=stage_work))
        #: (height, width) the node learns stage costs at between frames: the newest frame's, or
        #: the camera_info's before the first frame.
        self._idle_size: tuple[int, int] | None = None
        self._idle_image: np.ndarray | None = None
        self._outputs: Outputs | None = None
        self._input_subscriptions = []
        self._worker: Worker[Frame] = Worker(self._lock, take=self._take_frame, idle=self._idle_task)
        self._active = False
        self._finalized = False
        #: Done when a lifecycle shutdown has ended the node: the process then exits.
        self.finished = RosFuture()
        self._start_diagnostics()
        self._pairing = Pairing(self._settings, self.statistics,
                                warn=lambda text: self.get_logger().warning(text, throttle_duration_sec=THROTTLE_S),
                                clock_ns=lambda: self.get_clock().now().nanoseconds, monotonic=time.monotonic)
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # --- lifecycle -------------------------------------------------------------------------
    def _configure(self) -> None:
        """Start the worker, load the network on it (ValueError, FileNotFoundError or
        CheckpointError if it cannot be) and warm it up at ``warmup_size``."""
        settings = self._settings
        matching.import_backend(settings)  # here, where Ctrl-C interrupts an import; on the worker it could not
        self._worker.start()
        try:
            matcher, auto, fixed_because = self._worker.call(lambda: self._load(settings))
        except BaseException:
            self._cleanup()
            raise
        with self._lock:
            self._matcher, self._auto = matcher, auto
        self._warn_about_range(matcher)
        if matcher.backend_warning is not None:
            self.get_logger().warning(matcher.backend_warning)
        self._log_policy(auto, fixed_because)

    def _load(self, settings: NodeSettings) -> tuple[Matcher, NodeAutoScale | None, str | None]:
        """The matcher and scale policy for ``settings``, warmed up at ``warmup_size`` (on the worker)."""
        matcher = self._matcher_factory(settings)
        auto, fixed_because = scale_policy(settings, matcher, self._anytime)
        scales = dict(auto.matchers) if auto is not None else {settings.input_scale: matcher}
        if not settings.warmup_size and matcher.warm_up_size is None:
            # The smallest pair the network takes, once, at the smallest scale: the process's
            # first-call set-up (thread pool, oneDNN) is paid here rather than by the first frame,
            # and the priors get a first measured rate. The camera's size is learned between frames.
            smallest = min(scales)
            self._warm_up(scales[smallest], np.zeros((MIN_SIZE, MIN_SIZE, 3), np.uint8), settings, smallest, runs=1)
        else:
            # Under auto, every scale it may choose: each size pays its own first-call set-up.
            # Exported stages take the camera size they were exported for and no other.
            if settings.warmup_size:
                width, height = parse_size(settings.warmup_size, name="warmup_size")
            else:
                assert matcher.warm_up_size is not None
                height, width = matcher.warm_up_size
            image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
            started = time.monotonic()
            for scale, each in scales.items():
                self._warm_up(each, image, settings, scale, runs=3)
            self.get_logger().info(f"warmed up at {width}x{height}, input scales "
                                   f"{', '.join(f'{scale:g}' for scale in scales)}, in {time.monotonic() - started:.2f} s")
        freeze_heap()
        return matcher, auto, fixed_because

    def _warm_up(self, matcher: Matcher, image: np.ndarray, settings: NodeSettings, scale: float, *,
                 runs: int) -> None:
        """``image`` as both views through every stage ``runs`` times, unpublished
        (:meth:`AnytimeController.warm_up`): after the first run, which pays the first-call
        set-up, the stage costs at ``scale`` for the image's size are measured (two runs, so that
        one slow run does not set a scale's cost). Under a deadline a run stops at the stage that
        ends past four times the budget: later stages could not fit."""
        size = (image.shape[0], image.shape[1])
        self._anytime.warm_up(lambda _, last: matcher.stages(image, image, channel_order="rgb", max_stage=last),
                              workload=lambda each: workload(size, settings, each), scale=scale,
                              max_stage=settings.max_stage, runs=runs,
                              limit_s=4 * settings.deadline_ms / 1e3 if settings.deadline_ms > 0 else math.inf)

    def _activate(self) -> None:
        """Subscribe to the inputs and create the publishers."""
        settings, matcher = self._settings, self._matcher
        if matcher is None:
            raise RuntimeError("activate needs a configured node (no matcher loaded)")
        outputs = Outputs(self)
        on_compressed = settings.image_transport == "compressed"
        image_type = CompressedImage if on_compressed else Image
        options = QoSOverridingOptions.with_default_policies()
        subscriptions = []
        for side, (image_topic, info_topic) in SIDES.items():
            if on_compressed:
                image_topic = compressed(image_topic)
            for kind, topic, callback in ((image_type, image_topic, self._on_image),
                                          (CameraInfo, info_topic, self._on_info)):
                # A profile each: rclpy applies a topic's qos_overrides to the profile object in place.
                subscriptions.append((topic, self.create_subscription(
                    kind, topic, functools.partial(callback, side), input_qos(settings.queue_size),
                    qos_overriding_options=options)))
        with self._lock:
            self._outputs, self._input_subscriptions, self._active = outputs, subscriptions, True
            self.statistics.last_input_monotonic_s = time.monotonic()
        self.get_logger().info(
            f"ready: backend {matcher.backend}, device {settings.device}, precision {matcher.precision}, "
            f"weights {matcher.weights.path or 'without a file'}, "
            f"{matcher.describe_search()}, deadline {settings.deadline_ms:g} ms; "
            f"in: {', '.join(subscription.topic_name for _, subscription in subscriptions)}; "
            f"out: {', '.join(outputs.topics(settings))}"
        )

    def _deactivate(self) -> None:
        """Stop taking frames, let the frame in flight end at its next stage, drop the topics."""
        with self._lock:
            self._active = False
            self._worker.pending = None
            self._pairing.clear(reason="the node was deactivated")
            self._worker.wait_until_idle(timeout_s=30)
            outputs, subscriptions = self._outputs, self._input_subscriptions
            self._outputs, self._input_subscriptions = None, []
        for _, subscription in subscriptions:
            self.destroy_subscription(subscription)
        if outputs is not None:
            outputs.destroy()

    def _cleanup(self) -> None:
        """Stop the worker and release the network."""
        self._worker.stop(timeout_s=30)
        with self._lock:
            self._matcher = None
            self._pairing.clear(reason="the node was cleaned up", camera_infos=True)

    def _stop(self) -> None:
        if self._active:
            self._deactivate()
        self._cleanup()

    def _log_policy(self, auto: NodeAutoScale | None, fixed_because: str | None) -> None:
        """Log the scale policy in force and keep it for /diagnostics."""
        if fixed_because is not None:
            self._policy_note = fixed_because
            self.get_logger().warning(fixed_because)
        elif auto is not None:
            self._policy_note = auto.describe()
            self.get_logger().info(f"scale_policy {self._policy_note}")
        else:
            self._policy_note = "fixed"

    def _warn_about_range(self, matcher: Matcher) -> None:
        if matcher.range_warning is not None:
            self.get_logger().warning(matcher.range_warning)

    # --- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # Only the table's parameters; rclpy declares the read-only qos_overrides.* itself.
        changes = {parameter.name: parameter.value for parameter in parameters if parameter.name in SPECS}
        try:
            candidate = self._settings.with_changes(changes)
            matcher, policy = self._matcher_for(candidate)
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
            self._pairing.reconfigure(candidate)
            for name in changes:
                old, new = getattr(self._settings, name), getattr(candidate, name)
                if old != new:
                    self.get_logger().info(f"{name}: {old!r} -> {new!r}")
            self._settings = candidate
        return SetParametersResult(successful=True)

    def _matcher_for(self, candidate: NodeSettings) -> tuple[
            Matcher | None, tuple[NodeAutoScale | None, str | None] | None]:
        """The matcher ``candidate`` needs (None: the present one serves) and its scale policy
        (None: unchanged); ValueError, FileNotFoundError or CheckpointError where it cannot be had."""
        present = self._matcher
        if present is None:
            return None, None
        matcher = None
        if candidate.differs(self._settings, NETWORK_PARAMETERS):
            # Another network: loaded and checked now (on the worker, after the frame in flight),
            # so that a bad file is refused.
            matcher = self._worker.call(lambda: self._matcher_factory(candidate))
        elif candidate.differs(self._settings, SEARCH_PARAMETERS):
            # Its range_warning is logged when it is applied.
            matcher = present.with_search(max_disparity=candidate.max_disparity, scale=candidate.input_scale,
                                          confidence_threshold=candidate.confidence_threshold, warn=False)
        policy = None
        if matcher is not None or candidate.differs(self._settings, POLICY_PARAMETERS):
            policy = scale_policy(candidate, matcher or present, self._anytime)
        return matcher, policy

    # --- input callbacks (never block on the network) ---------------------------------------
    def _on_image(self, side: Side, message: InputImage) -> None:
        with self._lock:
            if not self._active:
                return
            for frame in self._pairing.add_image(side, message):
                self._dispatch(frame)

    def _on_info(self, side: Side, message: CameraInfo) -> None:
        with self._lock:
            if not self._active:
                return
            if side == "left" and self._idle_size is None and message.height and message.width:
                self._idle_size = (message.height, message.width)
                self._lock.notify_all()  # the worker may learn costs at this size
            for frame in self._pairing.add_info(side, message):
                self._dispatch(frame)

    def _dispatch(self, frame: Frame) -> None:
        """Hand a frame to the worker; the newest wins (called with the lock held)."""
        if self._worker.offer(frame):
            self.statistics.frames_dropped_stale += 1

    # --- on the worker -----------------------------------------------------------------------
    def _interrupted(self) -> bool:
        return self._worker.stopping or not self._active or not self.context.ok()

    def _take_frame(self, frame: Frame) -> Task:
        """The task for ``frame`` with the settings, matcher and outputs in force now (called
        with the lock held)."""
        started_s = time.monotonic()
        settings, matcher, auto, outputs = self._settings, self._matcher, self._auto, self._outputs

        def task() -> None:
            try:
                if matcher is None or outputs is None:
                    raise RuntimeError("a frame reached an unconfigured or inactive node")
                self._process(frame, started_s, settings, matcher, auto, outputs)
            except InputError as error:
                self._reject(error)
            except Exception as error:  # a failing frame must not stop the node
                if not self._interrupted():  # shutting down or deactivated mid-frame: nothing to report
                    self._count_error(f"matching failed: {type(error).__name__}: {error}")

        return task

    def _idle_task(self) -> Task | None:
        """What the worker measures while no frame waits (called with the lock held): the
        controller's :meth:`~AnytimeController.idle_measurement` at the newest frame's size;
        None when there is nothing to learn (no deadline, no size yet, every useful stage measured)."""
        settings, auto, matcher, size = self._settings, self._auto, self._matcher, self._idle_size
        if not self._active or matcher is None or size is None or settings.deadline_ms <= 0:
            return None
        matchers = dict(auto.matchers) if auto is not None else {settings.input_scale: matcher}
        measurement = self._anytime.idle_measurement(workload=lambda scale: workload(size, settings, scale),
                                                     scales=matchers, budget_s=settings.deadline_ms / 1e3,
                                                     max_stage=settings.max_stage)
        if measurement is None:
            return None

        def task() -> None:
            try:
                self._learn(measurement, matchers[measurement.scale], settings, size)
            except Exception as error:  # learning must not stop the node either
                if not self._interrupted():
                    self._count_error(f"measuring stage costs failed: {type(error).__name__}: {error}")

        return task

    def _learn(self, measurement: IdleMeasurement, matcher: Matcher, settings: NodeSettings,
               size: tuple[int, int]) -> None:
        """One measuring run between frames: as many stages as fit the slot, each measured; it
        ends at the stage in flight when a frame or a job arrives."""
        if self._idle_image is None or self._idle_image.shape[:2] != size:
            self._idle_image = np.random.default_rng(0).integers(0, 256, (*size, 3), dtype=np.uint8)
        image = self._idle_image

        def stop() -> bool:
            with self._lock:
                return self._worker.has_work() or self._interrupted()

        self._anytime.measure(lambda _, last: matcher.stages(image, image, channel_order="rgb", max_stage=last),
                              workload=lambda scale: workload(size, settings, scale), measurement=measurement,
                              max_stage=settings.max_stage, stop=stop)

    def _process(self, frame: Frame, started_s: float, settings: NodeSettings, matcher: Matcher, auto: NodeAutoScale | None,
                 outputs: Outputs) -> None:
        """One frame: decoded, run by the anytime controller (each stage published as it comes),
        counted, and its companions published after the answer."""
        left, right, context = decode(
            frame, settings, warn=lambda text: self.get_logger().warning(text, throttle_duration_sec=THROTTLE_S))
        stamp_age_s = (self.get_clock().now().nanoseconds - frame.stamp_ns) / 1e9
        deadline_s = frame_deadline_s(budget_ms=settings.deadline_ms, reference=settings.deadline_reference,
                                      arrival_s=frame.arrival_s, stamp_age_s=stamp_age_s,
                                      now_s=time.monotonic())
        times = {"queued ms": started_s, "decoded ms": time.monotonic()}
        size = (left.shape[0], left.shape[1])
        with self._lock:
            self._idle_size = size  # costs are learned between frames at the size frames have
        planned = auto if auto is not None and deadline_s is not None else None
        matchers = dict(planned.matchers) if planned is not None else {settings.input_scale: matcher}

        def stage_done(stage: int) -> None:
            with self._lock:
                self.statistics.add_latency(stage, time.monotonic() - frame.arrival_s)

        publisher = FramePublisher(outputs, context, settings, stage_done=stage_done)
        record = self._anytime.run_frame(
            lambda scale, last: matchers[scale].stages(left, right, channel_order="rgb", max_stage=last),
            workload=lambda scale: workload(size, settings, scale), scale=settings.input_scale,
            deadline_s=deadline_s, max_stage=settings.max_stage, publisher=publisher,
            planner=None if planned is None else planned.planner, cancelled=self._interrupted)
        if record is None or publisher.answer is None:
            return  # shutting down or deactivated mid-frame
        with self._lock:
            self.statistics.add_answer(record.answer.stage, missed_deadline=record.missed_deadline,
                                       under_deadline=deadline_s is not None)
        plan = "" if record.plan is None or planned is None else record.plan.describe(planned.metric)
        info = frame_info(record, arrival_s=frame.arrival_s, times=times, plan=plan)
        outputs.publish_companions(record.answer, context, publisher.answer, info, settings)

    def _reject(self, error: InputError) -> None:
        reason = getattr(error, "reason", "input")
        with self._lock:
            self.statistics.frames_rejected += 1
            self.statistics.rejections[reason] += 1
            self.statistics.recent_rejections.add(True)
        self._count_error(f"skipped a frame: {error}")


class HsmNode(HsmBehaviour):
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


def _run(node_class: Callable[[], HsmBehaviour], program: str, args: list[str] | None) -> int:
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
