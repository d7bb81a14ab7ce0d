"""Regions refined after the frame's answer, inside the same deadline (:func:`refine_in_time`):
the anytime rule for work that is worth something only when it is whole. No ROS, no torch."""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from .estimator import Clock, StageCostEstimator
from .run import Result

Item = TypeVar("Item")


@dataclass(frozen=True)
class RegionTask(Generic[Item, Result]):
    """One region's refinement: ``item`` is what the caller knows it by; ``stages()`` a fresh
    iterator of its stages 1 .. ``last_stage`` (only the last is its answer); ``workload`` the
    estimator's key for their costs (a crop is a workload like any image size)."""

    item: Item
    workload: Hashable
    stages: Callable[[], Iterator[Result]]


@dataclass(frozen=True)
class RegionOutcome(Generic[Item, Result]):
    """What became of a frame's regions: ``refined`` (item, last stage) in the order run;
    ``skipped`` the items that did not fit (never started, or stopped before a stage that would
    have ended late), in order."""

    refined: tuple[tuple[Item, Result], ...]
    skipped: tuple[Item, ...]


def predicted_region_s(estimator: StageCostEstimator, workload: Hashable, *, last_stage: int,
                       from_stage: int = 1, previous_s: float | None = None,
                       reference_s: float | None = None) -> float | None:
    """The highest plausible time of stages ``from_stage`` .. ``last_stage`` at ``workload``
    (:meth:`StageCostEstimator.plausible`; a stage never measured by its prior, carried from the
    stage before it); None where a stage's cost is unknown."""
    total = 0.0
    for stage in range(from_stage, last_stage + 1):
        plausible = estimator.plausible(workload, stage, reference_s=reference_s, previous_s=previous_s)
        if plausible is None:
            return None
        total += plausible[1]
        previous_s = plausible[1]
    return total


def reserve_s(estimator: StageCostEstimator, workloads: Sequence[Hashable], *, last_stage: int) -> float:
    """The predicted time of every region at ``workloads`` (a region whose cost is unknown adds
    nothing: it runs only where the time left allows it)."""
    total = 0.0
    for workload in workloads:
        predicted = predicted_region_s(estimator, workload, last_stage=last_stage)
        total += predicted or 0.0
    return total


def refine_in_time(tasks: Sequence[RegionTask[Item, Result]], *, estimator: StageCostEstimator,
                   deadline_s: float | None, last_stage: int, finish_s: float = 0.0,
                   clock: Clock = time.monotonic) -> RegionOutcome[Item, Result]:
    """Run ``tasks`` in order, each only where it fits: a task starts only if its highest
    plausible time (:func:`predicted_region_s`), the frame's predicted finishing ``finish_s`` (its
    publishing, which follows the regions) and the estimator's margin end by ``deadline_s`` (on
    ``clock``; None: every task runs), and before each of its later stages the same is asked
    again of what is left, on the durations this task has measured. A task that does not fit is skipped and the next one tried (a smaller region may
    still fit). Every stage run is measured into ``estimator``."""
    refined: list[tuple[Item, Result]] = []
    skipped: list[Item] = []
    for task in tasks:
        outcome = _run(task, estimator=estimator, deadline_s=deadline_s, last_stage=last_stage, finish_s=finish_s,
                       clock=clock)
        if outcome is None:
            skipped.append(task.item)
        else:
            refined.append((task.item, outcome))
    return RegionOutcome(tuple(refined), tuple(skipped))


def _fits(estimator: StageCostEstimator, predicted_s: float | None, *, deadline_s: float | None,
          finish_s: float, clock: Clock) -> bool:
    if deadline_s is None:
        return True
    return predicted_s is not None and clock() + predicted_s + finish_s + estimator.margin() <= deadline_s


def _run(task: RegionTask[Item, Result], *, estimator: StageCostEstimator, deadline_s: float | None,
         last_stage: int, finish_s: float, clock: Clock) -> Result | None:
    """The task's last stage, or None where it did not fit (its stages closed): before each stage,
    what is left of the task (from this task's measured durations once it has begun) must fit."""
    stages = task.stages()
    started = clock()
    stage_one_s: float | None = None
    previous_s: float | None = None
    result: Result | None = None
    try:
        for stage in range(1, last_stage + 1):
            left = predicted_region_s(estimator, task.workload, last_stage=last_stage, from_stage=stage,
                                      previous_s=previous_s, reference_s=stage_one_s)
            if not _fits(estimator, left, deadline_s=deadline_s, finish_s=finish_s, clock=clock):
                return None
            result = next(stages)
            finished = clock()
            previous_s = finished - started
            stage_one_s = previous_s if stage_one_s is None else stage_one_s
            estimator.record(task.workload, stage, previous_s, reference_s=stage_one_s)
            started = finished
    finally:
        close = getattr(stages, "close", None)
        if close is not None:
            close()
    return result
