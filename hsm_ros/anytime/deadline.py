"""The anytime rule: predict each stage's duration and do not start one that would end late.

No torch and no ROS here: the scheduler wraps any iterator of stage results (objects with a
``stage`` attribute, stages numbered consecutively) and a clock, so that tests can drive it
with known durations.

What a subscriber sees is the moment the answer is *published*, so a run's end is the end of the
caller's publishing (:meth:`AnytimeRun.finish`), not the end of the last stage's compute. The
rule therefore adds, to a stage's predicted duration, the predicted cost of finishing (what the
caller does after its final stage: conversion, serialisation, publishing) and a margin learned
from how much later than predicted recent runs ended.

A stage never measured is not a stage without a cost: it is predicted from its arithmetic (the
caller's ``work``, e.g. FLOPs) and the measured time of a stage that ran, as a range from its
lowest to its highest plausible duration (:meth:`StageCostEstimator.prior`). Under a deadline a
stage starts only when its highest plausible end is in time, so a stage whose lowest plausible
cost already overruns never starts, measured or not. Real costs are learned off the critical
path, between frames (:func:`idle_measurement`, :class:`AnytimeRun`'s ``slot_s``).

What a first frame gets, with nothing measured: stage 1 (always; under a planner, at the smallest
scale), then each further stage whose prior's highest plausible end, from this frame's measured
previous stage, is before the deadline.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol, TypeVar

Clock = Callable[[], float]
#: The estimator's name for "what follows the final stage" (conversion, serialisation, publishing).
FINISH = "finish"
#: A stage's arithmetic for the prior: ``(rate class, amount)``. Costs carry only between workloads
#: of one rate class (what runs them: device, precision, backend), in proportion to the amount.
Work = tuple[Hashable, float]


class StageResultLike(Protocol):
    stage: int


Result = TypeVar("Result", bound=StageResultLike)


def _quantile(values: list[float], quantile: float) -> float:
    ordered = sorted(values)
    index = math.ceil(quantile * len(ordered)) - 1
    return ordered[min(len(ordered) - 1, max(0, index))]


class StageCostEstimator:
    """Predicts a stage's duration from the durations recently measured for it.

    Durations are kept per ``(workload, stage)``: ``workload`` is any hashable holding
    everything that sets the cost (the node uses image size, search range, input scale,
    precision, backend and device). The prediction is the ``quantile`` (0.9: a stage is started
    when it fits in 9 of 10 recent cases) of the last ``window`` durations that are at most
    ``max_age_s`` old on ``clock``.

    Against starvation, where one slow run (a first call, a load spike) would switch a stage
    off for good because a skipped stage is never measured again:

    * the first ``warmup_samples`` durations of each key are not kept (first-call set-up);
    * measurements older than ``max_age_s`` are stale: a stage the deadline keeps skipping is
      never measured again, so once its measurements are stale it is predicted from them
      rescaled to the machine's present speed (each duration times the ratio of this frame's
      stage-1 duration to the stage-1 duration of the frame it was measured on; stage 1 runs on
      every frame) and by their median rather than the ``quantile``, so that one slow run among
      them does not keep the stage off. A stage that truly does not fit stays off without a
      probe that would miss the deadline; one that got slow once, or a machine that got faster,
      brings it back.

    ``stage`` may also be :data:`FINISH`, the caller's work after its final stage. The learned
    margin is the ``margin_quantile`` (0.99: the contract is on the 99th percentile) of the last
    ``margin_window`` prediction errors (actual end minus predicted end of runs that started a
    predicted stage), never negative, 0 until ``margin_min_samples`` errors are known, and never
    the largest error alone (the second largest at most): it takes up under-prediction
    (contention, work the prediction misses), while one spike, which no rule foresees, does not
    become the margin.

    ``work(workload, stage)`` (None: no prior) gives a stage's arithmetic as a :data:`Work` (None
    where unknown, as for :data:`FINISH`); with it, :meth:`prior` predicts stages never measured.
    ``prior_band`` is the (lowest, highest) plausible duration of a stage as a multiple of its
    duration carried over in proportion to the arithmetic.
    """

    def __init__(self, *, window: int = 32, quantile: float = 0.9, max_age_s: float = 30.0,
                 warmup_samples: int = 1, margin_window: int = 100, margin_quantile: float = 0.99,
                 margin_min_samples: int = 20, work: Callable[[Hashable, int | str], Work | None] | None = None,
                 prior_band: tuple[float, float] = (0.25, 1.5),
                 clock: Clock = time.monotonic) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1, got {window}")
        for name, value in (("quantile", quantile), ("margin_quantile", margin_quantile)):
            if not 0 <= value <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be positive, got {max_age_s}")
        if warmup_samples < 0 or margin_window < 1:
            raise ValueError(f"warmup_samples must be >= 0 and margin_window >= 1, got {warmup_samples}, "
                             f"{margin_window}")
        if not 0 < prior_band[0] <= prior_band[1]:
            raise ValueError(f"prior_band must be (lowest, highest) with 0 < lowest <= highest, got {prior_band}")
        self.window = window
        self.quantile = quantile
        self.max_age_s = max_age_s
        self.warmup_samples = warmup_samples
        self.margin_quantile = margin_quantile
        self.margin_min_samples = margin_min_samples
        self.work = work
        self.prior_band = prior_band
        self._clock = clock
        #: (time measured, duration, that frame's stage-1 duration) per key.
        self._durations: dict[tuple[Hashable, int | str], deque[tuple[float, float, float]]] = {}
        self._seen: dict[tuple[Hashable, int | str], int] = {}
        #: The newest duration of each key, first calls included: what the prior carries over.
        self._latest: dict[tuple[Hashable, int | str], float] = {}
        self._errors: deque[float] = deque(maxlen=margin_window)

    def record(self, workload: Hashable, stage: int | str, duration_s: float, *,
               reference_s: float | None = None) -> None:
        """A measured duration; ``reference_s`` is the stage-1 duration of the same frame
        (default: ``duration_s`` itself, as for stage 1)."""
        if not duration_s >= 0 or math.isinf(duration_s):
            raise ValueError(f"duration_s must be finite and non-negative, got {duration_s}")
        key = (workload, stage)
        self._seen[key] = self._seen.get(key, 0) + 1
        self._latest[key] = duration_s
        if self._seen[key] <= self.warmup_samples:
            return
        reference = duration_s if reference_s is None else reference_s
        self._durations.setdefault(key, deque(maxlen=self.window)).append((self._clock(), duration_s, reference))

    def predict(self, workload: Hashable, stage: int | str, *, reference_s: float | None = None) -> float | None:
        """The predicted duration in seconds; None while the stage was never measured, or when
        all its measurements are stale and no ``reference_s`` (this frame's stage-1 duration)
        is given to rescale them."""
        durations = self._durations.get((workload, stage))
        if not durations:
            return None
        oldest = self._clock() - self.max_age_s
        fresh = [duration for measured, duration, _ in durations if measured >= oldest]
        if fresh:
            return _quantile(fresh, self.quantile)
        if reference_s is None:
            return None
        return _quantile([duration * reference_s / reference if reference > 0 else duration
                          for _, duration, reference in durations], 0.5)

    def last_known(self, workload: Hashable, stage: int | str) -> float | None:
        """The ``quantile`` of every kept duration of the stage, however old (None if none): what
        a planner falls back on where nothing fresh is known (as cautious as a fresh prediction:
        a scale chosen on an old measurement that is now too low would miss)."""
        durations = self._durations.get((workload, stage))
        return _quantile([duration for _, duration, _ in durations], self.quantile) if durations else None

    def prior(self, workload: Hashable, stage: int, *, previous_s: float | None = None) -> tuple[float, float] | None:
        """The (lowest, highest) plausible duration of ``stage`` at ``workload`` from its arithmetic,
        for a stage without a measurement of its own. It is carried over from the previous stage
        of the same workload (``previous_s``, this frame's, else its newest duration: the stages
        that ran set the machine's present rate) and from the same stage at the workload of the
        same rate class nearest in arithmetic; where both are known, the range is where theirs
        overlap (the tighter highest of the two). A duration ``d`` carried at an arithmetic ratio
        ``r`` spans ``(d r lowest, d max(1, r) highest)`` (``prior_band``): a smaller workload is
        never predicted cheaper than ``highest`` times the measured larger one, since fixed
        overheads do not shrink with the arithmetic. None without ``work``, for a stage whose
        arithmetic is unknown, or where nothing of its rate class was measured."""
        target = None if self.work is None else self.work(workload, stage)
        if target is None:
            return None
        kind, amount = target
        if not amount > 0:
            raise ValueError(f"work must be positive, got {amount} for stage {stage} at {workload!r}")
        sources = []
        previous = self.work(workload, stage - 1) if stage > 1 else None
        duration = previous_s if previous_s is not None else self._latest.get((workload, stage - 1))
        if previous is not None and duration is not None:
            sources.append((duration, previous[1]))
        measured = [(duration, work[1]) for (other, each), duration in self._latest.items() if each == stage
                    for work in (self.work(other, each),) if work is not None and work[0] == kind]
        if measured:
            sources.append(min(measured, key=lambda source: abs(math.log(amount / source[1]))))
        if not sources:
            return None
        lowest, highest = self.prior_band
        ranges = [(duration * amount / source * lowest, duration * max(1.0, amount / source) * highest)
                  for duration, source in sources]
        high = min(high for _, high in ranges)
        return min(high, max(low for low, _ in ranges)), high

    def plausible(self, workload: Hashable, stage: int, *, reference_s: float | None = None,
                  previous_s: float | None = None) -> tuple[float, float] | None:
        """The (lowest, highest) plausible duration of ``stage``: its prediction (with
        ``reference_s`` as in :meth:`predict`), else its last known duration, twice; else the
        :meth:`prior` (with ``previous_s``); None where none of them is known."""
        measured = self.predict(workload, stage, reference_s=reference_s)
        if measured is None:
            measured = self.last_known(workload, stage)
        if measured is not None:
            return measured, measured
        return self.prior(workload, stage, previous_s=previous_s)

    def record_error(self, error_s: float) -> None:
        """A run that started a predicted stage ended ``error_s`` later than predicted (negative: earlier)."""
        if not math.isfinite(error_s):
            raise ValueError(f"error_s must be finite, got {error_s}")
        self._errors.append(error_s)

    def margin(self) -> float:
        """Seconds to keep free before a deadline, learned from recent prediction errors."""
        if len(self._errors) < max(2, self.margin_min_samples):
            return 0.0
        ordered = sorted(self._errors)
        index = min(len(ordered) - 2, max(0, math.ceil(self.margin_quantile * len(ordered)) - 1))
        return max(0.0, ordered[index])

    def clear(self) -> None:
        self._durations.clear()
        self._seen.clear()
        self._latest.clear()
        self._errors.clear()


class AnytimeRun(Iterator[Result]):
    """Iterate stage results until the deadline says stop.

    The first stage always runs, so that every frame gets an answer. After each result, the
    caller asks :meth:`next_stage_fits` (or simply iterates): stage k+1 is started only if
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
    the same measurements, and re-measures stale scales itself by its probes. (Rescaled stale
    medians are the fixed policy's way back for a skipped stage; past a plan they started stages
    that ended late.)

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

    def next_stage_fits(self) -> bool:
        """Whether the stage after the last result will be started (decided once, now)."""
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
        finish = self._estimator.predict(self._workload, FINISH) or 0.0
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
        if not self.next_stage_fits():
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
        close = getattr(self._stages, "close", None)
        if close is not None:
            close()


@dataclass(frozen=True)
class Plan:
    """One frame's choice: input ``scale`` and the ``last_stage`` predicted to fit there (the node
    then runs that scale under :class:`AnytimeRun`, which goes further when a later stage turns out
    to fit). ``expected_error`` is the accuracy table's value for the pair; ``predicted_s`` the
    predicted time from the plan to the published answer (None without a deadline, or where a
    cost was unknown)."""

    scale: float
    last_stage: int
    expected_error: float
    predicted_s: float | None
    #: True when the plan re-measures a scale whose measurements went stale (see ScaleStagePlanner).
    probe: bool = False
    #: The share of recent planned frames that, as slow relative to their prediction, would have
    #: published this pair after the budget (0 while too few are known, or without a deadline).
    miss_risk: float = 0.0
    #: Predicted time from the plan to each stage's published answer at ``scale`` (stage 1 first;
    #: without the margin; None where unknown), for :meth:`ScaleStagePlanner.observe`.
    stage_predictions_s: tuple[float | None, ...] = ()
    #: When the plan was made, on the planner's clock.
    made_s: float = 0.0
    #: True for a frame's second plan, made when the first stopped short (see ScaleStagePlanner.plan).
    fallback: bool = False


class ScaleStagePlanner:
    """Picks, per frame, the (input scale, last stage) with the lowest expected error that is
    predicted to be published within the budget (the paper's Table 3 made a rule: a finer stage at
    a coarser scale can beat a coarser stage at full scale, for less time).

    ``errors`` maps ``(scale, stage)`` to an expected error (lower is better; an accuracy table's
    entries); ``network_ranges`` maps each scale to the network's search range there (px), which
    with the pixel count sets how a cost measured at one scale carries over to another.

    A pair's predicted time is the sum of its stages' predictions, plus finishing, plus the
    learned margin, from the :class:`StageCostEstimator` the frames' :class:`AnytimeRun` feed. A
    stage's prediction at a scale is, in order: fresh there; the last known there (a scale not
    chosen lately keeps its measured cost, so that it is chosen again when it fits; a machine that
    got slower since shows on that scale's next run, which the anytime rule still guards stage by
    stage); fresh at the nearest other scale, scaled by the larger of the pixel ratio and the
    cost-volume ratio (pixels x network range), so that an extrapolated stage is never predicted
    cheaper than either model says, and a smaller scale never cheaper than the larger one measured
    (fixed overheads do not shrink with the pixels: at 640x480 on 2 busy cores Q1 took a quarter
    to a half of F1, not a sixteenth); the last known at another scale, scaled. A pair with a stage
    known nowhere is not chosen (the anytime rule may still reach it on its priors; the node
    measures the other scales between frames, :func:`idle_measurement`).
    When nothing fits, the cheapest answer is chosen: stage 1 at the scale predicted fastest (the
    smallest scale when nothing is known), since a frame always gets an answer.

    Against a scale switched off for good by old measurements (a load spike, a machine that got
    faster): when a pair better than the chosen one has a stage without a fresh measurement, and
    its stage 1 is predicted to fit, the plan is that pair, marked ``probe``, at most once per
    ``probe_interval_s`` (on ``clock``) and per ``probe_every`` plans, per scale. The anytime rule
    then runs as many of its stages as fit, rescaling the stale ones by this frame's stage 1, and
    never starts a stage that is predicted to end late. When a run (a probe's or any other) stops
    short of its plan at a pair worse than the best plan for the time left (:meth:`fall_back`), the
    node answers with that plan: a probe costs an answer only where nothing
    better fits after it (or, where its stale stage-1 prediction is low, a late frame). At a
    camera's 10 Hz that is at most one frame in 300 per scale.

    A pair that fits can still end late: the predictions are quantiles, and a frame slowed by
    contention overruns them. With ``miss_error`` (what a late answer is worth to the subscriber
    in the table's metric: 100 for a bad-N share, every pixel wrong), the pairs that fit are
    ranked by their expected error counting that risk, ``(1 - risk) x error + risk x miss_error``,
    where ``risk`` is the share of the last ``outcome_window`` planned frames at the pair's scale
    (at any scale while fewer than ``outcome_min_samples`` are known there; :meth:`observe`) whose
    time to the published answer, relative to its prediction, would have put this pair past the
    budget (0 until ``outcome_min_samples`` are known). A pair predicted close to the budget
    thus gives way to a slightly less accurate one with room to spare, where late frames would
    cost more than the accuracy gained (at 150 ms, H2 at 32 % bad-4 against Q3 at 41 %: H2 is
    worth its risk only below 13 %). Without ``miss_error`` the table's error alone ranks them.
    """

    def __init__(self, errors: Mapping[tuple[float, int], float], *, network_ranges: Mapping[float, int],
                 probe_interval_s: float = 30.0, probe_every: int = 100, miss_error: float | None = None,
                 outcome_window: int = 100, outcome_min_samples: int = 20, clock: Clock = time.monotonic) -> None:
        if not errors:
            raise ValueError("a planner needs at least one (scale, stage) error")
        if not probe_interval_s > 0 or probe_every < 1:
            raise ValueError(f"probe_interval_s must be positive and probe_every at least 1, got {probe_interval_s}, "
                             f"{probe_every}")
        if outcome_window < 1 or outcome_min_samples < 1:
            raise ValueError(f"outcome_window and outcome_min_samples must be at least 1, got {outcome_window}, "
                             f"{outcome_min_samples}")
        worst = max(errors.values())
        if miss_error is not None and not miss_error >= worst:
            raise ValueError(f"miss_error must be at least the worst error in the table ({worst:g}), got {miss_error}")
        missing = sorted({scale for scale, _ in errors} - set(network_ranges))
        if missing:
            raise ValueError(f"network_ranges lacks the scales {missing}")
        self.errors = dict(errors)
        self.network_ranges = dict(network_ranges)
        self.scales = sorted({scale for scale, _ in errors})
        self.probe_interval_s = probe_interval_s
        self.probe_every = probe_every
        self.miss_error = miss_error
        self.outcome_min_samples = outcome_min_samples
        self._clock = clock
        self._plans = 0
        #: Per scale, (clock time, plan count) of its last probe.
        self._probed: dict[float, tuple[float, int]] = {}
        #: Per planned frame, its time to the published answer over the time predicted for it: all
        #: frames, and per scale (how far a prediction is off depends on the scale: DDS jitter
        #: weighs on a 50 ms answer, contention on a 900 ms one).
        self._outcomes: deque[float] = deque(maxlen=outcome_window)
        self._scale_outcomes: dict[float, deque[float]] = {scale: deque(maxlen=outcome_window) for scale in self.scales}

    def _ratio(self, source: float, target: float) -> float:
        pixels = (target / source) ** 2
        return max(1.0, pixels, pixels * self.network_ranges[target] / self.network_ranges[source])

    def stage_cost(self, estimator: StageCostEstimator, workload: Callable[[float], Hashable], scale: float,
                   stage: int | str) -> float | None:
        """The predicted duration of ``stage`` (or :data:`FINISH`) at ``scale``, None if unknown."""
        others = sorted((other for other in self.scales if other != scale),
                        key=lambda other: abs(math.log(other / scale)))
        # Finishing works on full-resolution outputs: its cost does not scale with the input scale.
        carry = (lambda source: 1.0) if stage == FINISH else (lambda source: self._ratio(source, scale))
        for lookup in (estimator.predict, estimator.last_known):
            found = lookup(workload(scale), stage)
            if found is not None:
                return found
        for lookup in (estimator.predict, estimator.last_known):
            for other in others:
                found = lookup(workload(other), stage)
                if found is not None:
                    return found * carry(other)
        return None

    def observe(self, plan: Plan, *, stage: int, published_s: float) -> None:
        """A planned frame's outcome: its answer, stage ``stage`` at the plan's scale, was published
        at ``published_s`` on the planner's clock. Probes (stale predictions by design) and stages
        without a prediction teach nothing and are left out."""
        if plan.probe or not 1 <= stage <= len(plan.stage_predictions_s):
            return
        predicted = plan.stage_predictions_s[stage - 1]
        if predicted is not None and predicted > 0:
            ratio = (published_s - plan.made_s) / predicted
            self._outcomes.append(ratio)
            self._scale_outcomes[plan.scale].append(ratio)

    @property
    def outcomes(self) -> int:
        """How many planned frames' outcomes the risk is taken from."""
        return len(self._outcomes)

    def miss_risk(self, predicted_s: float, budget_s: float, *, scale: float | None = None) -> float:
        """The share of recent outcomes by which an answer predicted at ``predicted_s`` (without
        the margin) would be published after ``budget_s``: those at ``scale`` where at least
        ``outcome_min_samples`` are known, else all; 0 while fewer than that are known at all."""
        outcomes = self._scale_outcomes.get(scale, ())
        if len(outcomes) < self.outcome_min_samples:
            outcomes = self._outcomes
        if len(outcomes) < self.outcome_min_samples:
            return 0.0
        return sum(predicted_s * ratio > budget_s for ratio in outcomes) / len(outcomes)

    def expected_error(self, plan: Plan) -> float:
        """A plan's expected error with its risk of a late answer counted."""
        return self._with_risk(plan.expected_error, plan.miss_risk)

    def _with_risk(self, error: float, risk: float) -> float:
        return error if self.miss_error is None else error + risk * (self.miss_error - error)

    def fall_back(self, plan: Plan, *, stage: int, estimator: StageCostEstimator,
                  workload: Callable[[float], Hashable], budget_s: float, max_stage: int) -> Plan | None:
        """Where a run of ``plan`` stopped short of it, at ``stage``, with ``budget_s`` left: the plan
        for the time left when its expected error is lower than that stage's (the frame then
        answers with it), else None. None too for a fallback plan (one per frame) or a run that
        reached its plan."""
        if plan.fallback or stage >= plan.last_stage:
            return None
        candidate = self.plan(estimator, workload=workload, budget_s=budget_s, max_stage=max_stage, fallback=True)
        return candidate if self.expected_error(candidate) < self.errors[(plan.scale, stage)] else None

    def plan(self, estimator: StageCostEstimator, *, workload: Callable[[float], Hashable], budget_s: float | None,
             max_stage: int, fallback: bool = False) -> Plan:
        """The pair for a frame with ``budget_s`` seconds left (None: no deadline, the lowest
        error wins); ``workload(scale)`` is the estimator's key at that scale. ``fallback=True``
        is a frame's second plan (:meth:`fall_back`): it is never a probe and does not count
        towards the probes' rate."""
        candidates = {pair: error for pair, error in self.errors.items() if pair[1] <= max_stage}
        if not candidates:
            raise ValueError(f"no (scale, stage) pair at or below max_stage {max_stage}")
        now = self._clock()
        if budget_s is None:
            (scale, stage), error = min(candidates.items(), key=lambda item: (item[1], -item[0][0]))
            return Plan(scale, stage, error, None, made_s=now)
        predictions = {scale: tuple(self._cumulative_costs(estimator, workload, scale, max_stage))
                       for scale in self.scales}
        costs = {(scale, stage): cost for scale in self.scales
                 for stage, cost in enumerate(predictions[scale], start=1) if (scale, stage) in candidates}
        margin = estimator.margin()
        fitting = [pair for pair, cost in costs.items() if cost is not None and cost + margin <= budget_s]
        risks = {pair: 0.0 if self.miss_error is None else self.miss_risk(costs[pair], budget_s, scale=pair[0])
                 for pair in fitting}
        if fitting:
            chosen = min(fitting, key=lambda pair: (self._with_risk(candidates[pair], risks[pair]), costs[pair]))
        else:
            known = [pair for pair in candidates if pair[1] == 1 and costs[pair] is not None]
            chosen = (min(known, key=lambda pair: (costs[pair], pair[0])) if known
                      else min((pair for pair in candidates if pair[1] == 1), default=min(candidates)))
        due: list[tuple[float, int]] = []
        if not fallback:
            self._plans += 1
            due = [(scale, stage) for (scale, stage), error in candidates.items() if error < candidates[chosen]
                   and now - self._probed.get(scale, (-math.inf, 0))[0] >= self.probe_interval_s
                   and self._plans - self._probed.get(scale, (-math.inf, 0))[1] >= self.probe_every
                   and any(estimator.predict(workload(scale), each) is None for each in range(1, stage + 1))
                   and (costs.get((scale, 1)) or math.inf) + margin <= budget_s]
        if due:
            chosen = min(due, key=lambda pair: candidates[pair])
            self._probed[chosen[0]] = (now, self._plans)
        predicted = costs[chosen]
        return Plan(*chosen, candidates[chosen], None if predicted is None else predicted + margin,
                    probe=bool(due), miss_risk=risks.get(chosen, 0.0), stage_predictions_s=predictions[chosen[0]],
                    made_s=now, fallback=fallback)

    def _cumulative_costs(self, estimator: StageCostEstimator, workload: Callable[[float], Hashable], scale: float,
                          max_stage: int) -> list[float | None]:
        """The predicted time to the published answer of stage 1 .. ``max_stage`` at ``scale``
        (stages so far and finishing, without the margin); None from the first stage known
        nowhere on."""
        total: float | None = self.stage_cost(estimator, workload, scale, FINISH) or 0.0
        costs: list[float | None] = []
        for stage in range(1, max_stage + 1):
            cost = self.stage_cost(estimator, workload, scale, stage)
            total = None if total is None or cost is None else total + cost
            costs.append(total)
        return costs


@dataclass(frozen=True)
class IdleMeasurement:
    """A run to make while no frame waits: input ``scale`` from stage 1 on, each stage started only
    if its highest plausible duration is at most ``slot_s`` (:class:`AnytimeRun`'s ``slot_s``)."""

    scale: float
    slot_s: float


def idle_measurement(estimator: StageCostEstimator, *, workload: Callable[[float], Hashable],
                     scales: Iterable[float], budget_s: float, max_stage: int) -> IdleMeasurement | None:
    """What to measure between frames for a ``budget_s`` deadline, so that frames are planned on
    measured costs rather than priors; None when nothing is both worth it and safe.

    Safe: the slot is the budget less the learned margin and the highest plausible time of the
    cheapest answer (stage 1 and finishing at the scale where that is lowest), so that a frame
    arriving as a measured stage starts still gets an answer in time. Nothing is measured before
    any stage-1 cost is plausibly known (a first frame sets the rate). Worth it: a scale's first
    stage without a kept measurement, whose lowest plausible time to the published answer (its
    stages and finishing) is within the budget, and every stage up to it fitting the slot. The
    smallest such scale comes first: its measurements narrow the priors of the larger ones. Each
    (scale, stage) is measured until the estimator keeps it (its first call is not kept), then
    never again here."""
    scales = sorted(scales)
    finish = {scale: estimator.plausible(workload(scale), FINISH) for scale in scales}
    finish = {scale: 0.0 if known is None else known[1] for scale, known in finish.items()}
    answers = [known[1] + finish[scale] for scale in scales
               for known in (estimator.plausible(workload(scale), 1),) if known is not None]
    if not answers:
        return None
    slot_s = budget_s - estimator.margin() - min(answers)
    if not slot_s > 0:
        return None
    for scale in scales:
        unmeasured = next((stage for stage in range(1, max_stage + 1)
                           if estimator.last_known(workload(scale), stage) is None), None)
        if unmeasured is None:
            continue
        bounds = [estimator.plausible(workload(scale), stage) for stage in range(1, unmeasured + 1)]
        if any(known is None for known in bounds):
            continue
        if (sum(lowest for lowest, _ in bounds) + finish[scale] <= budget_s
                and all(highest <= slot_s for _, highest in bounds)):
            return IdleMeasurement(scale, slot_s)
    return None
