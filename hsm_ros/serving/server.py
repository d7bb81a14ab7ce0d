"""hsm_node's serving loop without ROS (:class:`StereoServer`): inputs paired by stamp, one
inference thread, the matchers by input scale under the anytime controller, the frame's account
in :class:`~hsm_ros.serving.Statistics`. What it needs from its host is passed in: a
:class:`Log`, the host's clock for stamps, and, once active, a :data:`FrameSink` that publishes
a frame's stages. The ROS node (:mod:`hsm_ros.ros.node`) is such a host: it adds lifecycle,
parameters as rclpy sees them, subscriptions, publishers and timers.

Threads: the host's callbacks (:meth:`add_image`, :meth:`add_info`, :meth:`change`) and the
worker share :attr:`lock`; every torch call runs on the worker (:class:`~hsm_ros.serving.worker.Worker`).
"""

from __future__ import annotations

import gc
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from ..anytime import AnytimeController, Clock, IdleMeasurement, StageCostEstimator, StagePublisher, frame_deadline_s
from ..inference.checkpoint import CheckpointError
from ..inference.matcher import MatchResult
from ..messages import InputError, header_stamp_ns
from ..messages.pairing import InputPair, PairingSettings, Side, StereoPairing
from ..model import MIN_SIZE
from ..regions import Region
from ..sizes import parse_size
from .frames import FrameContext, decode, frame_info
from .matchers import (
    Matcher,
    MatcherFactory,
    NetworkMatcherFactory,
    NodeAutoScale,
    import_backend,
    matchers_by_scale,
    scale_policy,
    stage_work,
    workload,
)
from .regions import FrameRegions, RegionStore
from .settings import NETWORK_PARAMETERS, POLICY_PARAMETERS, SEARCH_PARAMETERS, NodeSettings
from .statistics import Statistics
from .worker import Task, Worker

#: A pair waiting for the worker, as it arrived (decoded only on the worker, with that frame's settings).
Frame = InputPair[Any, Any]
#: The errors a bad setting (a weights file, a table, a value) raises; the change is refused.
SETTING_ERRORS = (ValueError, FileNotFoundError, CheckpointError)


class Log(Protocol):
    """Where the server says what it does; ``throttled`` lines may be rate-limited by the host."""

    def info(self, text: str) -> None: ...

    def warning(self, text: str, *, throttled: bool = False) -> None: ...

    def error(self, text: str, *, throttled: bool = False) -> None: ...


class FrameOutput(StagePublisher[MatchResult], Protocol):
    """One frame's outputs: its stages as they come (the controller's StagePublisher), then
    :meth:`finish` with the answer, the frame's account and its refined regions alone with the
    box around them (``roi``; None where no region was refined); :attr:`answered` once the frame's
    answer went out."""

    @property
    def answered(self) -> bool: ...

    def finish(self, answer: MatchResult, info: dict[str, str], *,
               roi: tuple[MatchResult, Region] | None = None) -> None: ...


#: Opens a frame's outputs: ``sink(context, settings, stage_done)``, ``stage_done(stage)`` to be
#: told after each stage published.
FrameSink = Callable[[FrameContext, NodeSettings, Callable[[int], None]], FrameOutput]


def freeze_heap() -> None:
    """Take every object alive now (the imports, rclpy, torch, the network) out of the garbage
    collector's full collections, which walk every tracked object while they hold the GIL: a
    stall of the stage in flight that no cost estimate foresees. Frozen, a collection walks only
    what was created since (docs/performance.md; ``python benchmarks/gc_pause_bench.py``). Frozen
    objects are still freed by reference counting (a network replaced at runtime is); only
    reference cycles among them are never collected."""
    gc.collect()
    gc.freeze()


def pairing_settings(settings: NodeSettings) -> PairingSettings:
    """The pairing ``settings`` ask for (exact or approximate stamps, queue size)."""
    return PairingSettings(queue_size=settings.queue_size, approximate=settings.approximate_sync,
                           tolerance_ns=round(settings.sync_tolerance_s * 1e9))


class StereoServer:
    """Pairs in, stages out within each frame's deadline: :meth:`configure` (load and warm up
    on the worker), :meth:`activate` (take inputs, publish to a sink), :meth:`deactivate`,
    :meth:`cleanup`; :meth:`change` applies new settings at runtime. ``clock_ns()`` is the clock
    stamps are compared with (the host's: ROS time under ``use_sim_time``); ``alive()`` False
    ends the frame in flight at its next stage (the host shutting down)."""

    def __init__(self, settings: NodeSettings, *, log: Log, clock_ns: Callable[[], int],
                 matcher_factory: MatcherFactory | None = None, alive: Callable[[], bool] = lambda: True,
                 monotonic: Clock = time.monotonic) -> None:
        self.settings = settings
        self.log = log
        self._clock_ns = clock_ns
        self._alive = alive
        self._monotonic = monotonic
        self._matcher_factory: MatcherFactory = matcher_factory or NetworkMatcherFactory()
        #: Guards everything below; the worker waits on it.
        self.lock = threading.Condition()
        self.statistics = Statistics(clock=monotonic)
        self.matcher: Matcher | None = None
        self.auto: NodeAutoScale | None = None
        #: The scale policy in force, in words.
        self.policy_note = ""
        self.active = False
        self.anytime = AnytimeController(StageCostEstimator(work=stage_work))
        #: (height, width) stage costs are learned at between frames: the newest frame's, or the
        #: camera_info's before the first frame.
        self._idle_size: tuple[int, int] | None = None
        self._idle_image: np.ndarray | None = None
        self._sink: FrameSink | None = None
        self.worker: Worker[Frame] = Worker(self.lock, take=self._take_frame, idle=self._idle_task)
        self.pairing: StereoPairing[Any, Any] = StereoPairing(pairing_settings(settings),
                                                              give_up=self.statistics.add_given_up, clock=monotonic)
        #: The region sets that came in (:meth:`add_regions`), matched to frames by stamp.
        self.regions = RegionStore()
        #: The newest answer's disparity (H, W) while regions come in: its ranges set the next
        #: frame's region reserve.
        self._previous_answer: np.ndarray | None = None

    # --- lifecycle -------------------------------------------------------------------------
    def configure(self) -> None:
        """Start the worker, load the network on it (ValueError, FileNotFoundError or
        CheckpointError if it cannot be) and warm it up at ``warmup_size``."""
        settings = self.settings
        import_backend(settings)  # here, where Ctrl-C interrupts an import; on the worker it could not
        self.worker.start()
        try:
            matcher, auto, fixed_because = self.worker.call(lambda: self._load(settings))
        except BaseException:
            self.cleanup()
            raise
        with self.lock:
            self.matcher, self.auto = matcher, auto
        if matcher.range_warning is not None:
            self.log.warning(matcher.range_warning)
        if matcher.backend_warning is not None:
            self.log.warning(matcher.backend_warning)
        if matcher.backend_choice is not None:
            self.log.info(matcher.backend_choice)
        self._note_policy(auto, fixed_because)

    def _load(self, settings: NodeSettings) -> tuple[Matcher, NodeAutoScale | None, str | None]:
        """The matcher and scale policy for ``settings``, warmed up at ``warmup_size`` (on the worker)."""
        matcher = self._matcher_factory(settings)
        auto, fixed_because = scale_policy(settings, matcher, self.anytime)
        scales = matchers_by_scale(settings, matcher, auto)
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
            self.log.info(f"warmed up at {width}x{height}, input scales "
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
        self.anytime.warm_up(lambda _, last: matcher.stages(image, image, channel_order="rgb", max_stage=last),
                             workload=lambda each: workload(size, settings, each), scale=scale,
                             max_stage=settings.max_stage, runs=runs,
                             limit_s=4 * settings.deadline_ms / 1e3 if settings.deadline_ms > 0 else math.inf)

    def activate(self, sink: FrameSink) -> None:
        """Take inputs from now on and publish each frame to ``sink``."""
        with self.lock:
            if self.matcher is None:
                raise RuntimeError("activate needs a configured server (no matcher loaded)")
            self._sink, self.active = sink, True
            self.statistics.last_input_monotonic_s = self._monotonic()

    def deactivate(self) -> None:
        """Stop taking frames and let the frame in flight end at its next stage; what waits is
        given up (and recorded)."""
        with self.lock:
            self.active = False
            self.worker.pending = None
            self.pairing.give_up_all("the node was deactivated")
            self.regions.clear()  # sets sent before a deactivation do not steer frames after it
            self.worker.wait_until_idle(timeout_s=30)
            self._sink = None

    def cleanup(self) -> None:
        """Stop the worker and release the network."""
        self.worker.stop(timeout_s=30)
        with self.lock:
            self.matcher = None
            self.pairing.give_up_all("the node was cleaned up", camera_infos=True)

    def state(self) -> str:
        """"active", "inactive" (configured) or "unconfigured" (called with the lock held)."""
        return "active" if self.active else ("inactive" if self.matcher is not None else "unconfigured")

    def _note_policy(self, auto: NodeAutoScale | None, fixed_because: str | None) -> None:
        """Log the scale policy in force and keep it in words."""
        if fixed_because is not None:
            self.policy_note = fixed_because
            self.log.warning(fixed_because)
        elif auto is not None:
            self.policy_note = auto.describe()
            self.log.info(f"scale_policy {self.policy_note}")
        else:
            self.policy_note = "fixed"

    # --- settings at runtime ----------------------------------------------------------------
    def change(self, changes: Mapping[str, Any]) -> None:
        """Apply ``changes`` (name -> value); ValueError, FileNotFoundError or CheckpointError
        (nothing changed) where they cannot be had. A new matcher serves from the next frame;
        the frame in flight ends on the old one."""
        candidate = self.settings.with_changes(changes)
        matcher, policy = self._matcher_for(candidate)
        with self.lock:
            if matcher is not None:
                self.matcher = matcher
                self.log.info(f"matcher: {matcher.describe_search()}")
                if matcher.backend_choice is not None:
                    self.log.info(matcher.backend_choice)
                if matcher.range_warning is not None:
                    self.log.warning(matcher.range_warning)
            if policy is not None:
                self.auto = policy[0]
                self._note_policy(*policy)
            self.pairing.reconfigure(pairing_settings(candidate))
            for name in changes:
                old, new = getattr(self.settings, name), getattr(candidate, name)
                if old != new:
                    self.log.info(f"{name}: {old!r} -> {new!r}")
            self.settings = candidate

    def _matcher_for(self, candidate: NodeSettings) -> tuple[
            Matcher | None, tuple[NodeAutoScale | None, str | None] | None]:
        """The matcher ``candidate`` needs (None: the present one serves) and its scale policy
        (None: unchanged)."""
        present = self.matcher
        if present is None:
            return None, None
        matcher = None
        if candidate.differs(self.settings, NETWORK_PARAMETERS):
            # Another network: loaded and checked now (on the worker, after the frame in flight),
            # so that a bad file is refused.
            matcher = self.worker.call(lambda: self._matcher_factory(candidate))
        elif candidate.differs(self.settings, SEARCH_PARAMETERS):
            # Its range_warning is logged when it is applied.
            matcher = present.with_search(max_disparity=candidate.max_disparity, scale=candidate.input_scale,
                                          confidence_threshold=candidate.confidence_threshold, warn=False)
        policy = None
        if matcher is not None or candidate.differs(self.settings, POLICY_PARAMETERS):
            policy = scale_policy(candidate, matcher or present, self.anytime)
        return matcher, policy

    # --- inputs (never block on the network) -------------------------------------------------
    def add_image(self, side: Side, message: Any) -> None:
        """An image of ``side`` (a message with a ``header``): paired, and a completed frame
        handed to the worker."""
        with self.lock:
            if not self.active:
                return
            statistics = self.statistics
            statistics.images_received[side] += 1
            statistics.images_since_pair[side] += 1
            formed = self.pairing.pairs_formed
            stamp_ns = header_stamp_ns(message.header)
            frames = self.pairing.add_image(side, message, stamp_ns=stamp_ns)
            if self.pairing.pairs_formed > formed:
                statistics.images_since_pair.clear()
                statistics.frames_received += 1
                statistics.input_rate.add()
                statistics.last_input_monotonic_s = self._monotonic()
                statistics.stamp_offset_s = (self._clock_ns() - stamp_ns) / 1e9
                if not frames:
                    statistics.frames_held_for_camera_info += 1
                    self.log.warning("holding back a stereo pair: no camera_info yet on "
                                     + " and ".join(self.pairing.missing_infos()), throttled=True)
            self._dispatch(frames)

    def add_info(self, side: Side, message: Any) -> None:
        """A camera info of ``side``: the frames held back for it handed to the worker."""
        with self.lock:
            if not self.active:
                return
            if side == "left" and self._idle_size is None and message.height and message.width:
                self._idle_size = (message.height, message.width)
                self.lock.notify_all()  # the worker may learn costs at this size
            self._dispatch(self.pairing.add_info(side, message))

    def add_regions(self, regions: list[Region], *, stamp_ns: int | None) -> None:
        """Regions of interest for the image stamped ``stamp_ns`` (None: stamped now, on the
        host's clock), refined in the frames they apply to (``roi_valid_s``)."""
        with self.lock:
            if not self.active:
                return
            self.regions.add(self._clock_ns() if stamp_ns is None else stamp_ns, regions)
            self.statistics.region_sets_received += 1

    def _dispatch(self, frames: list[Frame]) -> None:
        """Hand frames to the worker; the newest wins (called with the lock held)."""
        for frame in frames:
            if self.worker.offer(frame):
                self.statistics.frames_dropped_stale += 1

    # --- on the worker -----------------------------------------------------------------------
    def interrupted(self) -> bool:
        return self.worker.stopping or not self.active or not self._alive()

    def count_error(self, text: str) -> None:
        with self.lock:
            self.statistics.last_error.set(text)
        self.log.error(text, throttled=True)

    def _take_frame(self, frame: Frame) -> Task:
        """The task for ``frame`` with the settings, matcher and sink in force now (called
        with the lock held)."""
        started_s = self._monotonic()
        settings, matcher, auto, sink = self.settings, self.matcher, self.auto, self._sink

        def task() -> None:
            try:
                if matcher is None or sink is None:
                    raise RuntimeError("a frame reached an unconfigured or inactive server")
                self._process(frame, started_s, settings, matcher, auto, sink)
            except InputError as error:
                self._reject(error)
            except Exception as error:  # a failing frame must not stop the server
                if not self.interrupted():  # shutting down or deactivated mid-frame: nothing to report
                    self.count_error(f"matching failed: {type(error).__name__}: {error}")

        return task

    def _idle_task(self) -> Task | None:
        """What the worker measures while no frame waits (called with the lock held): the
        controller's :meth:`~AnytimeController.idle_measurement` at the newest frame's size;
        None when there is nothing to learn (no deadline, no size yet, every useful stage measured)."""
        settings, matcher, size = self.settings, self.matcher, self._idle_size
        if not self.active or matcher is None or size is None or settings.deadline_ms <= 0:
            return None
        matchers = matchers_by_scale(settings, matcher, self.auto)
        measurement = self.anytime.idle_measurement(workload=lambda scale: workload(size, settings, scale),
                                                    scales=matchers, budget_s=settings.deadline_ms / 1e3,
                                                    max_stage=settings.max_stage)
        if measurement is None:
            return None

        def task() -> None:
            try:
                self._learn(measurement, matchers[measurement.scale], settings, size)
            except Exception as error:  # learning must not stop the server either
                if not self.interrupted():
                    self.count_error(f"measuring stage costs failed: {type(error).__name__}: {error}")

        return task

    def _learn(self, measurement: IdleMeasurement, matcher: Matcher, settings: NodeSettings,
               size: tuple[int, int]) -> None:
        """One measuring run between frames: as many stages as fit the slot, each measured; it
        ends at the stage in flight when a frame or a job arrives."""
        if self._idle_image is None or self._idle_image.shape[:2] != size:
            self._idle_image = np.random.default_rng(0).integers(0, 256, (*size, 3), dtype=np.uint8)
        image = self._idle_image

        def stop() -> bool:
            with self.lock:
                return self.worker.has_work() or self.interrupted()

        self.anytime.measure(lambda _, last: matcher.stages(image, image, channel_order="rgb", max_stage=last),
                             workload=lambda scale: workload(size, settings, scale), measurement=measurement,
                             max_stage=settings.max_stage, stop=stop)

    def _process(self, frame: Frame, started_s: float, settings: NodeSettings, matcher: Matcher,
                 auto: NodeAutoScale | None, sink: FrameSink) -> None:
        """One frame: decoded, run by the anytime controller (each stage published as it comes),
        counted, and its companions published after the answer."""
        left, right, context = decode(frame, settings, warn=lambda text: self.log.warning(text, throttled=True))
        stamp_age_s = (self._clock_ns() - frame.stamp_ns) / 1e9
        deadline_s = frame_deadline_s(budget_ms=settings.deadline_ms, reference=settings.deadline_reference,
                                      arrival_s=frame.arrival_s, stamp_age_s=stamp_age_s, now_s=self._monotonic())
        times = {"queued ms": started_s, "decoded ms": self._monotonic()}
        size = (left.shape[0], left.shape[1])
        with self.lock:
            self._idle_size = size  # costs are learned between frames at the size frames have
            regions = self._regions_for(frame.stamp_ns, settings)
            previous = self._previous_answer
        refinement = None if not regions else FrameRegions(
            regions, left=left, right=right, matcher=matcher, settings=settings, estimator=self.anytime.estimator,
            previous=previous if previous is not None and previous.shape == size else None, clock=self._monotonic)
        planned = auto if auto is not None and deadline_s is not None else None
        matchers = matchers_by_scale(settings, matcher, planned)

        def stage_done(stage: int) -> None:
            with self.lock:
                self.statistics.add_latency(stage, self._monotonic() - frame.arrival_s)

        output = sink(context, settings, stage_done)
        record = self.anytime.run_frame(
            lambda scale, last: matchers[scale].stages(left, right, channel_order="rgb", max_stage=last),
            workload=lambda scale: workload(size, settings, scale), scale=settings.input_scale,
            deadline_s=deadline_s, max_stage=settings.max_stage, publisher=output,
            planner=None if planned is None else planned.planner, refinement=refinement, cancelled=self.interrupted)
        if record is None or not output.answered:
            return  # shutting down or deactivated mid-frame
        with self.lock:
            self.statistics.add_answer(record.answer.stage, missed_deadline=record.missed_deadline,
                                       under_deadline=deadline_s is not None)
            # Kept only while regions come in: a node without them holds no frame past its answer.
            self._previous_answer = record.answer.disparity if self.regions else None
            if refinement is not None:
                self.statistics.add_regions(refined=len(refinement.refined), skipped=refinement.skipped)
        plan = "" if record.plan is None or planned is None else record.plan.describe(planned.metric)
        info = frame_info(record, arrival_s=frame.arrival_s, times=times, plan=plan)
        if refinement is not None:
            info |= refinement.describe() | {"regions reserved ms": f"{record.reserved_s * 1e3:.2f}",
                                             "regions ms": f"{record.refined_s * 1e3:.2f}"}
        output.finish(record.answer, info, roi=None if refinement is None else refinement.alone(record.answer))

    def _regions_for(self, stamp_ns: int, settings: NodeSettings) -> list[Region]:
        """The regions that apply to the frame stamped ``stamp_ns`` (called with the lock held);
        a set passed over as stale is counted."""
        region_set, stale = self.regions.for_frame(stamp_ns, valid_s=settings.roi_valid_s)
        if stale:
            self.statistics.region_sets_stale += 1
        return [] if region_set is None else list(region_set.regions)

    def _reject(self, error: InputError) -> None:
        reason = getattr(error, "reason", "input")
        with self.lock:
            self.statistics.frames_rejected += 1
            self.statistics.rejections[reason] += 1
            self.statistics.recent_rejections.add(True)
        self.count_error(f"skipped a frame: {error}")
