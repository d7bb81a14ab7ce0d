"""hsm_node: the ROS 2 edge. Subscribes to a rectified stereo pair, publishes disparity stage by
stage within a deadline. The serving logic lives in :class:`~hsm_ros.serving.server.StereoServer`
(pairing, the worker thread, the matchers under the anytime controller, the frame's account),
free of ROS; here is what needs rclpy: lifecycle, parameters as rclpy sees them
(:mod:`.declaration`), subscriptions, publishers (:mod:`.outputs`, :mod:`.frames`) and the
node's health (:mod:`.diagnostics`).

Two executables share one implementation: ``hsm_node`` (a plain node that configures and
activates itself) and ``hsm_lifecycle_node`` (a managed node: configure = load the weights and
warm up, activate = subscribe and publish, deactivate, cleanup, shutdown).
"""

from __future__ import annotations

import functools
import math
import re
import sys
import time
from collections.abc import Callable
from typing import Any

import rclpy
from geometry_msgs.msg import PolygonStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future as RosFuture
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, RegionOfInterest

from ..inference.checkpoint import CheckpointError
from ..messages import InputError
from ..messages.regions import region_from_roi, regions_from_polygon
from ..serving.frames import FrameContext
from ..serving.matchers import MatcherFactory
from ..serving.server import SETTING_ERRORS, FrameOutput, StereoServer
from ..serving.settings import SPECS, NodeSettings
from ..topics import REGIONS, ROI, SIDES, compressed
from .declaration import DeclaredParameters
from .diagnostics import THROTTLE_S, NodeDiagnostics
from .frames import FramePublisher
from .outputs import Outputs
from .qos import input_qos
from .transport import use_large_data_transport

NODE_NAME = "hsm_node"
#: How long a shutting-down node waits for /diagnostics subscribers to receive its last report.
LAST_REPORT_S = 1.0


class NodeLog:
    """The server's :class:`~hsm_ros.serving.server.Log` on the node's logger: a throttled line
    at most every :data:`THROTTLE_S` per place in the server's code that says it, as rclpy
    throttles per call site (here every line would come from one site)."""

    def __init__(self, node: Node) -> None:
        self._logger = node.get_logger()
        self._said_at: dict[tuple[str, int], float] = {}

    def _due(self) -> bool:
        caller = sys._getframe(2)  # the server's line that logs
        site, now = (caller.f_code.co_filename, caller.f_lineno), time.monotonic()
        if now - self._said_at.get(site, -math.inf) < THROTTLE_S:
            return False
        self._said_at[site] = now
        return True

    def info(self, text: str) -> None:
        self._logger.info(text)

    def warning(self, text: str, *, throttled: bool = False) -> None:
        if not throttled or self._due():
            self._logger.warning(text)

    def error(self, text: str, *, throttled: bool = False) -> None:
        if not throttled or self._due():
            self._logger.error(text)


class HsmBehaviour(DeclaredParameters):
    """What hsm_node does, for :class:`HsmNode` and :class:`HsmLifecycleNode` alike.
    ``_declare`` at construction; then ``_configure``, ``_activate``, ``_deactivate``,
    ``_cleanup`` as the lifecycle transitions (a plain node runs the first two)."""

    def _declare(self, matcher_factory: MatcherFactory | None) -> None:
        self.server = StereoServer(self._declare_parameters(), log=NodeLog(self), matcher_factory=matcher_factory,
                                   clock_ns=lambda: self.get_clock().now().nanoseconds, alive=self.context.ok)
        self._outputs: Outputs | None = None
        #: (relative topic name, subscription) of each input.
        self._input_subscriptions: list[tuple[str, Any]] = []
        #: The subscriptions to regions of interest (``regions``, ``roi``).
        self._region_subscriptions: list[Any] = []
        self.diagnostics = NodeDiagnostics(self, self.server, subscriptions=lambda: self._input_subscriptions)
        #: Done when a lifecycle shutdown has ended the node: the process then exits.
        self.finished = RosFuture()
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # --- lifecycle -------------------------------------------------------------------------
    def _configure(self) -> None:
        """Load the network and warm it up (ValueError, FileNotFoundError or CheckpointError if
        it cannot be)."""
        self.server.configure()

    def _activate(self) -> None:
        """Subscribe to the inputs and create the publishers."""
        server = self.server
        settings, matcher = server.settings, server.matcher
        if matcher is None:
            raise RuntimeError("activate needs a configured node (no matcher loaded)")
        outputs = Outputs(self)
        on_compressed = settings.image_transport == "compressed"
        image_type = CompressedImage if on_compressed else Image
        options = QoSOverridingOptions.with_default_policies()
        subscriptions = []
        regions = [self.create_subscription(PolygonStamped, REGIONS, self._on_regions, input_qos(settings.queue_size),
                                            qos_overriding_options=options),
                   self.create_subscription(RegionOfInterest, ROI, self._on_roi, input_qos(settings.queue_size),
                                            qos_overriding_options=options)]
        for side, (image_topic, info_topic) in SIDES.items():
            if on_compressed:
                image_topic = compressed(image_topic)
            for kind, topic, callback in ((image_type, image_topic, server.add_image),
                                          (CameraInfo, info_topic, server.add_info)):
                # A profile each: rclpy applies a topic's qos_overrides to the profile object in place.
                subscriptions.append((topic, self.create_subscription(
                    kind, topic, functools.partial(callback, side), input_qos(settings.queue_size),
                    qos_overriding_options=options)))

        def sink(context: FrameContext, frame_settings: NodeSettings, stage_done: Callable[[int], None]) -> FrameOutput:
            return FramePublisher(outputs, context, frame_settings, stage_done=stage_done)

        with server.lock:
            self._outputs, self._input_subscriptions, self._region_subscriptions = outputs, subscriptions, regions
        server.activate(sink)
        self.get_logger().info(
            f"ready: backend {matcher.backend}, device {settings.device}, precision {matcher.precision}, "
            f"weights {matcher.weights.path or 'without a file'}, "
            f"{matcher.describe_search()}, deadline {settings.deadline_ms:g} ms; "
            f"in: {', '.join(subscription.topic_name for _, subscription in subscriptions)}; "
            f"regions in: {', '.join(subscription.topic_name for subscription in regions)}; "
            f"out: {', '.join(outputs.topics(settings))}"
        )

    def _deactivate(self) -> None:
        """Stop taking frames, let the frame in flight end at its next stage, drop the topics."""
        self.server.deactivate()
        with self.server.lock:
            outputs, subscriptions, regions = self._outputs, self._input_subscriptions, self._region_subscriptions
            self._outputs, self._input_subscriptions, self._region_subscriptions = None, [], []
        for subscription in [*(each for _, each in subscriptions), *regions]:
            self.destroy_subscription(subscription)
        if outputs is not None:
            outputs.destroy()

    def _on_regions(self, message: PolygonStamped) -> None:
        try:
            stamp_ns, regions = regions_from_polygon(message)
        except InputError as error:
            self.server.count_error(f"ignored a region list on {REGIONS}: {error}")
            return
        self.server.add_regions(regions, stamp_ns=stamp_ns)

    def _on_roi(self, message: RegionOfInterest) -> None:
        self.server.add_regions(region_from_roi(message), stamp_ns=None)

    def _cleanup(self) -> None:
        """Stop the worker and release the network."""
        self.server.cleanup()

    def _stop(self) -> None:
        if self.server.active:
            self._deactivate()
        self._cleanup()

    # --- parameters -------------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # Only the table's parameters; rclpy declares the read-only qos_overrides.* itself.
        changes = {parameter.name: parameter.value for parameter in parameters if parameter.name in SPECS}
        try:
            self.server.change(changes)
        except SETTING_ERRORS as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)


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
        except SETTING_ERRORS as error:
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
        with self.server.lock:
            self.diagnostics.finalized = True
        # The last report says so; the process ends once this transition has answered.
        self.diagnostics.publish()
        self.diagnostics.publisher.wait_for_all_acked(Duration(seconds=LAST_REPORT_S))
        self.finished.set_result(True)
        return result

    def destroy_node(self) -> None:
        self._stop()
        super().destroy_node()


def ros_argument_error(error: Exception) -> str:
    """rcl's refusal of the ROS arguments in a sentence: what it could not parse, without the C
    source locations (``..., at /project/src/rcl/arguments.c:352``), and how it should read."""
    text = str(error).removeprefix("failed to initialize rcl: ")
    text = re.sub(r"(, at /\S+:\d+)+$", "", text)
    if "parameter override rule" in text:
        text += " (a parameter reads -p NAME:=VALUE)"
    return text


def spin_until_done(executor: Executor, future: RosFuture) -> None:
    """Run ``executor``'s callbacks until ``future`` is done (or the context shuts down). Not
    rclpy's ``spin_until_future_complete``: its SingleThreadedExecutor adds a done callback to the
    future at every wake-up, and the future keeps each one; hsm_node's resident set grew 1.2 KB a
    frame with it (``python benchmarks/soak_bench.py --matcher network``)."""
    future.add_done_callback(lambda _: executor.wake())
    while executor.context.ok() and not future.done():
        executor.spin_once()


def _run(node_class: Callable[[], HsmBehaviour], program: str, args: list[str] | None) -> int:
    use_large_data_transport()
    # rclpy's own SIGINT handler shuts the context down under the worker's feet (its next publish
    # fails); the KeyboardInterrupt that hsm_ros.cli.signals raises on SIGINT and SIGTERM instead
    # lets the node stop its worker first.
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as error:  # a malformed -p or an unreadable --params-file: one line, not a traceback
        print(f"{program}: error: {ros_argument_error(error)}", file=sys.stderr)
        return 2
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = node_class()
        executor.add_node(node)
        spin_until_done(executor, node.finished)  # a lifecycle shutdown completes it
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, FileNotFoundError, CheckpointError, ParameterException) as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        return 1
    finally:
        executor.shutdown(timeout_sec=1)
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
