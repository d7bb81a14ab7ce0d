"""One frame under the anytime rule, end to end (:class:`AnytimeController`): plan, run stage by
stage, fall back, observe; and the runs that measure costs off the critical path (a warm-up,
a measurement between frames). No ROS and no torch: stages come from a :data:`StageSource` and
time from an injected clock."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

from .estimator import FINISH, Clock, StageCostEstimator
from .planner import IdleMeasurement, Plan, ScaleStagePlanner, idle_measurement
from .run import AnytimeRun, Result, StageResultLike

#: ``stages(scale, last_stage)``: a fresh iterator of one frame's stage results at input ``scale``,
#: stage 1 to ``last_stage`` (a matcher's ``stages`` for the frame's images).
StageSource = Callable[[float, int], Iterator[Result]]
#: ``workload(scale)``: the estimator's key for the frame's stages at input ``scale``.
WorkloadAt = Callable[[float], Hashable]

Published = TypeVar("Published", bound=StageResultLike, contravariant=True)


class StagePublisher(Protocol[Published]):
    """Where a frame's stages go, in the order the controller calls it."""

    def publish(self, result: Published, *, final: bool) -> None:
        """Publish a stage's answer; ``final``: the frame's answer, whose end the deadline counts."""

    def follow_up(self, result: Published) -> None:
        """What follows a published stage that the deadline does not wait for (after the answer's end)."""


class Refinement(Protocol[Result]):
    """Work on a frame's answer after its last stage and before it is published, inside the same
    deadline (regions of interest refined into it)."""

    def reserve_s(self) -> float:
        """Seconds to keep free before the deadline for it (the whole frame is planned in the rest)."""

    def refine(self, answer: Result, *, deadline_s: float | None, finish_s: float) -> Result:
        """The answer to publish: ``answer`` with what fits by ``deadline_s`` done, the
        publishing's predicted ``finish_s`` kept free."""


@dataclass(frozen=True)
class FrameRecord(Generic[Result]):
    """What happened to one frame."""

    #: The published answer: the last stage of the run that ended the frame.
    answer: Result
    #: The input scale of the answer.
    scale: float
    #: The plan the answer came from (the fallback where one was taken); None without a planner or deadline.
    plan: Plan | None
    #: Plans whose runs stopped short and gave way to a fallback, in order (their last stage unpublished).
    given_up: tuple[Plan, ...]
    #: (scale, stage) of every stage computed, in order.
    computed: tuple[tuple[float, int], ...]
    #: (scale, stage) of every stage published, in order; the answer's last.
    published: tuple[tuple[float, int], ...]
    #: When each stage's result came, on the clock (a fallback's stage overwrites the given-up run's).
    stage_s: Mapping[int, float]
    #: When the answer's publishing ended, on the clock.
    published_s: float
    #: The stage the deadline cut off in the answer's run (None if none).
    skipped_stage: int | None
    #: Whether the answer's run ended after the deadline.
    missed_deadline: bool
    #: The estimator's margin after the frame, seconds.
    margin_s: float
    #: Seconds kept free before the deadline for the refinement, and spent on it.
    reserved_s: float = 0.0
    refined_s: float = 0.0


@dataclass
class _Frame(Generic[Result]):
    """A frame's inputs and its record while it runs."""

    stages: StageSource[Result]
    workload: WorkloadAt
    deadline_s: float | None
    max_stage: int
    publisher: StagePublisher[Result]
    planner: ScaleStagePlanner | None
    cancelled: Callable[[], bool]
    refinement: Refinement[Result] | None
    #: The frame's own deadline (``deadline_s`` is what its stages get: less the reserve).
    final_deadline_s: float | None
    refined_s: float = 0.0
    computed: list[tuple[float, int]] = field(default_factory=list)
    published: list[tuple[float, int]] = field(default_factory=list)
    stage_s: dict[int, float] = field(default_factory=dict)
    published_s: float = math.nan


def _never() -> bool:
    return False


def frame_deadline_s(*, budget_ms: float, reference: str, arrival_s: float, stamp_age_s: float,
                     now_s: float) -> float | None:
    """A frame's deadline on the clock of ``arrival_s`` and ``now_s``: ``budget_ms`` after the
    pair's arrival (``reference`` "arrival") or after its stamp, ``stamp_age_s`` old at ``now_s``
    ("stamp"); None for a budget of 0 or less (no deadline)."""
    if reference not in ("arrival", "stamp"):
        raise ValueError(f"reference must be 'arrival' or 'stamp', got {reference!r}")
    if budget_ms <= 0:
        return None
    budget_s = budget_ms / 1e3
    return arrival_s + budget_s if reference == "arrival" else now_s + budget_s - stamp_age_s


class AnytimeController:
    """Runs frames under the anytime rule and keeps what it learns (:attr:`estimator`).

    A frame (:meth:`run_frame`): with a planner and a deadline, the planner picks its input scale
    and planned stage; the stages then run one by one (:class:`AnytimeRun`), each published as it
    comes, until the rule stops. A run that stops short of its plan where a better plan fits the
    time left (:meth:`ScaleStagePlanner.fall_back`) leaves its last stage unpublished and gives
    way to that plan; the answer's outcome teaches the planner (:meth:`ScaleStagePlanner.observe`).
    Costs are measured off the critical path by :meth:`warm_up` and :meth:`measure` (between
    frames, what :meth:`idle_measurement` names). ``estimator`` holds the costs learned (and the
    settings); ``clock`` is the time line of deadlines, the estimator's own.
    """

    def __init__(self, estimator: StageCostEstimator, *, clock: Clock = time.monotonic) -> None:
        self.estimator = estimator
        self._clock = clock

    def planner(self, errors: Mapping[tuple[float, int], float], *, network_ranges: Mapping[float, int],
                miss_error: float | None) -> ScaleStagePlanner:
        """A :class:`ScaleStagePlanner` over ``errors`` on the estimator's settings and this clock."""
        return ScaleStagePlanner(errors, network_ranges=network_ranges, miss_error=miss_error,
                                 settings=self.estimator.settings, clock=self._clock)

    def run_frame(self, stages: StageSource[Result], *, workload: WorkloadAt, scale: float,
                  deadline_s: float | None, max_stage: int, publisher: StagePublisher[Result],
                  planner: ScaleStagePlanner | None = None, refinement: Refinement[Result] | None = None,
                  cancelled: Callable[[], bool] = _never) -> FrameRecord[Result] | None:
        """One frame: its stages at ``scale`` (or the planner's choice, under a deadline) to the
        answer, each published through ``publisher``. None when ``cancelled()`` turned True after
        a stage (that stage and the rest unpublished). With ``refinement``, the stages and the plan
        see the deadline less its :meth:`~Refinement.reserve_s` (at most the settings'
        ``region_share`` of the time left), and the answer is refined before it is published."""
        reserved_s = 0.0
        stages_deadline_s = deadline_s
        if refinement is not None and deadline_s is not None:
            share = self.estimator.settings.region_share
            reserved_s = min(refinement.reserve_s(), share * max(0.0, deadline_s - self._clock()))
            stages_deadline_s = deadline_s - reserved_s
        plan = None
        if planner is not None and stages_deadline_s is not None:
            plan = planner.plan(self.estimator, workload=workload, budget_s=stages_deadline_s - self._clock(),
                                max_stage=max_stage)
            scale = plan.scale
        frame = _Frame(stages, workload, stages_deadline_s, max_stage, publisher, planner, cancelled, refinement,
                       deadline_s)
        given_up: list[Plan] = []
        while True:
            run = AnytimeRun(stages(scale, max_stage), estimator=self.estimator, workload=workload(scale),
                             deadline_s=stages_deadline_s, last_stage=max_stage,
                             planned_stage=None if plan is None else plan.last_stage, clock=self._clock)
            outcome = self._through(run, scale, plan, frame)
            if outcome is None:
                return None
            if not isinstance(outcome, Plan):
                missed = run.missed_deadline if refinement is None else (
                    deadline_s is not None and frame.published_s > deadline_s)
                return FrameRecord(answer=outcome, scale=scale, plan=plan, given_up=tuple(given_up),
                                   computed=tuple(frame.computed), published=tuple(frame.published),
                                   stage_s=dict(frame.stage_s), published_s=frame.published_s,
                                   skipped_stage=run.skipped_stage, missed_deadline=missed,
                                   margin_s=self.estimator.margin(), reserved_s=reserved_s,
                                   refined_s=frame.refined_s)
            assert plan is not None  # only a planned run gives way
            given_up.append(plan)
            plan, scale = outcome, outcome.scale

    def _through(self, run: AnytimeRun[Result], scale: float, plan: Plan | None,
                 frame: _Frame[Result]) -> Result | Plan | None:
        """``run`` to its answer (returned, published), or to the fallback plan it gives way to,
        or None when cancelled."""
        for result in run:
            if frame.cancelled():
                run.close()
                return None
            frame.stage_s[result.stage] = self._clock()
            frame.computed.append((scale, result.stage))
            final = not run.decide_next_stage()
            planner, deadline_s = frame.planner, frame.deadline_s
            if final and plan is not None and planner is not None and deadline_s is not None:
                fallback = planner.fall_back(plan, stage=result.stage, estimator=self.estimator,
                                             workload=frame.workload, budget_s=deadline_s - self._clock(),
                                             max_stage=frame.max_stage)
                if fallback is not None:
                    run.close()
                    return fallback
            if final and frame.refinement is not None:
                result = self._refined(result, run, scale, frame)
            frame.publisher.publish(result, final=final)
            frame.published.append((scale, result.stage))
            if final:
                run.finish()
                frame.published_s = self._clock()
                if plan is not None and planner is not None:
                    # The planner's predictions are of the stages: the refinement's time is not theirs.
                    planner.observe(plan, stage=result.stage, published_s=frame.published_s - frame.refined_s)
            frame.publisher.follow_up(result)
            if final:
                return result
        raise RuntimeError(f"the stages at input scale {scale:g} ended after (scale, stage) "
                           f"{frame.computed[-1:]}, before stage {frame.max_stage}")

    def _refined(self, answer: Result, run: AnytimeRun[Result], scale: float, frame: _Frame[Result]) -> Result:
        """``answer`` through the frame's refinement by its own deadline, the time set aside from
        the run's finishing measurement."""
        assert frame.refinement is not None
        began = self._clock()
        finishing = self.estimator.predict(frame.workload(scale), FINISH)
        refined = frame.refinement.refine(answer, deadline_s=frame.final_deadline_s,
                                          finish_s=0.0 if finishing is None else finishing)
        frame.refined_s = self._clock() - began
        run.set_aside(frame.refined_s)
        return refined

    def idle_measurement(self, *, workload: WorkloadAt, scales: Iterable[float], budget_s: float,
                         max_stage: int) -> IdleMeasurement | None:
        """What to measure while no frame waits, for a ``budget_s`` deadline (:func:`idle_measurement`)."""
        return idle_measurement(self.estimator, workload=workload, scales=scales, budget_s=budget_s,
                                max_stage=max_stage)

    def measure(self, stages: StageSource[Result], *, workload: WorkloadAt, measurement: IdleMeasurement,
                max_stage: int, stop: Callable[[], bool] = _never) -> None:
        """One measuring run between frames at ``measurement.scale``: as many stages as fit its
        slot, each measured; it ends after the stage in flight once ``stop()`` is True."""
        run = AnytimeRun(stages(measurement.scale, max_stage), estimator=self.estimator,
                         workload=workload(measurement.scale), deadline_s=None, last_stage=max_stage,
                         slot_s=measurement.slot_s, clock=self._clock)
        for _ in run:
            if stop():
                run.close()
                return

    def warm_up(self, stages: StageSource[Result], *, workload: WorkloadAt, scale: float, max_stage: int,
                runs: int, limit_s: float = math.inf) -> None:
        """``runs`` unpublished runs at ``scale``, every stage measured: the first pays the first-call
        set-up (the estimator does not keep a key's first duration). A run stops at the stage that
        ends more than ``limit_s`` after the run began, and later runs go no further."""
        last_stage = max_stage
        for _ in range(runs):
            started = self._clock()
            run = AnytimeRun(stages(scale, last_stage), estimator=self.estimator, workload=workload(scale),
                             deadline_s=None, last_stage=last_stage, clock=self._clock)
            for result in run:
                if self._clock() - started > limit_s:
                    last_stage = result.stage
                    run.close()
                    break
