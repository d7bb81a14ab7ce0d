"""One frame's run stage by stage under the stop-or-go rule: :class:`AnytimeRun`."""

from __future__ import annotations

import time
from collections.abc import Hashable, Iterator
from typing import Protocol, TypeVar

from .estimator import FINISH, Clock, StageCostEstimator


class StageResultLike(Protocol):
    @property
    def stage(self) -> int: ...  # read-only: frozen dataclasses (MatchResult) satisfy it


Result = TypeVar("Result", bound=StageResultLike)


class AnytimeRun(Iterator[Result]):
    """Iterate stage results until the deadline says stop.

    The first stage always runs, so that every frame gets an answer. After each result, the
    caller has :meth:`decide_next_stage` (or simply iterates): stage k+1 is started only if
    ``now + predicted(k+1) + predicted(FINISH) + margin`` is not after ``deadline_s``. A stage
    never measured is predicted by the estimator's :meth:`~StageCostEstimator.prior` from this
    run's previous stage and started only if its highest plausible end (with finishing, without
    the margin, which is learned from measured predictions) is in time; without a prior it is not
    started under a deadline (it is measured between frames). A stage's measured duration
    runs from the previous result to this one, so it includes what the caller did in between
    (publishing the previous stage). After its final result the caller publishes and calls
    :meth:`finish`, which measures that finishing work and the prediction error. ``deadline_s``
    is on ``clock``'s time line; None means no deadline; ``last_stage`` is the last stage the
    iterator yields.

    With ``planned_stage`` (a :class:`ScaleStagePlanner`'s choice), a stage after it is not
    started on stale measurements rescaled, only on a fresh prediction that fits (or, never
    measured, to be measured): the planner found that stage not to fit, or not worth its risk, on
    the same measurements, and re-measures stale scales itself by its probes.

    With ``slot_s`` instead of a deadline (a measurement between frames), every stage, the first
    included, is started only if its highest plausible duration (measured, else the prior's) is
    at most ``slot_s``: the caller sizes the slot so that a frame arriving as a stage starts still
    gets its answer in time (:func:`idle_measurement`).

    After the run: ``skipped_stage`` is the stage the deadline cut off (None if none), and
    ``missed_deadline`` is True when the run (its :meth:`finish`, or its last result if the
    caller never calls it) ended after the deadline.
    """

    def __init__(
        self,
        stages: Iterator[Result],
        *,
        estimator: StageCostEstimator,
        workload: Hashable,
        deadline_s: float | None,
        last_stage: int,
        planned_stage: int | None = None,
        slot_s: float | None = None,
        clock: Clock = time.monotonic,
    ) -> None:
        if slot_s is not None and (deadline_s is not None or not slot_s > 0):
            raise ValueError(f"slot_s must be positive and goes without a deadline, got slot_s {slot_s}, "
                             f"deadline_s {deadline_s}")
        self._stages = stages
        self._estimator = estimator
        self._workload = workload
        self._deadline_s = deadline_s
        self._last_stage_possible = last_stage
        self._planned_stage = planned_stage
        self._slot_s = slot_s
        self._clock = clock
        self._started = clock()
        self._last_stage: int | None = None
        self._last_result_s = self._started
        self._decision: bool | None = None
        self._predicted_end_s: float | None = None
        self._stage_one_s: float | None = None
        self._previous_s: float | None = None
        self.skipped_stage: int | None = None
        self.missed_deadline = False

    def decide_next_stage(self) -> bool:
        """Decide now, once per result, whether the stage after the last result starts; True if
        it does. A False ends the run: it sets ``skipped_stage`` (where a stage was left) and
        closes the stages. Later calls, and iteration, keep the decision."""
        if self._decision is None:
            self._decision = self._decide()
            if not self._decision:
                if self._last_stage is not None and self._last_stage < self._last_stage_possible:
                    self.skipped_stage = self._last_stage + 1
                self.close()
        return self._decision

    def _decide(self) -> bool:
        upcoming = 1 if self._last_stage is None else self._last_stage + 1
        if upcoming > self._last_stage_possible:
            return False
        if self._slot_s is not None:
            highest = self._highest(upcoming)
            return highest is not None and highest <= self._slot_s
        if self._last_stage is None or self._deadline_s is None:
            return True
        past_plan = self._planned_stage is not None and upcoming > self._planned_stage
        predicted = self._estimator.predict(self._workload, upcoming,
                                            reference_s=None if past_plan else self._stage_one_s)
        finishing = self._estimator.predict(self._workload, FINISH)
        finish = 0.0 if finishing is None else finishing
        if predicted is None:
            if past_plan and self._estimator.last_known(self._workload, upcoming) is not None:
                return False  # measured, but only stale: the planner's probes re-measure it
            prior = self._estimator.prior(self._workload, upcoming, previous_s=self._previous_s)
            self._predicted_end_s = None  # a prior teaches the margin nothing
            return prior is not None and self._clock() + prior[1] + finish <= self._deadline_s
        end = self._clock() + predicted + finish
        if end + self._estimator.margin() > self._deadline_s:
            return False
        self._predicted_end_s = end
        return True

    def _highest(self, stage: int) -> float | None:
        plausible = self._estimator.plausible(self._workload, stage, reference_s=self._stage_one_s,
                                              previous_s=self._previous_s)
        return None if plausible is None else plausible[1]

    def __next__(self) -> Result:
        if not self.decide_next_stage():
            raise StopIteration
        result = next(self._stages)
        finished = self._clock()
        duration = finished - self._last_result_s
        if self._stage_one_s is None:
            self._stage_one_s = duration
        self._previous_s = duration
        self._estimator.record(self._workload, result.stage, duration, reference_s=self._stage_one_s)
        self._last_stage, self._last_result_s, self._decision = result.stage, finished, None
        if self._deadline_s is not None and finished > self._deadline_s:
            self.missed_deadline = True
        return result

    def set_aside(self, seconds: float) -> None:
        """``seconds`` of work between the final result and publishing that is measured on its
        own (regions refined into the answer): the finishing cost and the prediction error are
        measured without it."""
        self._last_result_s += seconds
        if self._predicted_end_s is not None:
            self._predicted_end_s += seconds

    def finish(self) -> None:
        """The caller has published its final result: measure that work, the prediction error
        and whether the deadline held."""
        now = self._clock()
        self._estimator.record(self._workload, FINISH, now - self._last_result_s, reference_s=self._stage_one_s)
        if self._predicted_end_s is not None:
            self._estimator.record_error(now - self._predicted_end_s)
        if self._deadline_s is not None and now > self._deadline_s:
            self.missed_deadline = True

    def close(self) -> None:
        """Close the stages (a generator's ``close``), so that no further stage is computed."""
        close = getattr(self._stages, "close", None)
        if close is not None:
            close()
