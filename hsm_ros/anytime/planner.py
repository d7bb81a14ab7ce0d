"""Which input scale and last stage a deadline allows (:class:`ScaleStagePlanner`, its
:class:`Plan`), and what to measure between frames (:func:`idle_measurement`)."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass

from .estimator import FINISH, Clock, StageCostEstimator
from .settings import AnytimeSettings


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

    def describe(self, metric: str) -> str:
        """The plan in words, its expected error named ``metric`` (``disparity/info``'s ``plan``)."""
        predicted = "unknown" if self.predicted_s is None else f"{self.predicted_s * 1e3:.0f} ms"
        return (f"input scale {self.scale:g} to stage {self.last_stage}: expected {metric} "
                f"{self.expected_error:.1f}, predicted {predicted}, miss risk {self.miss_risk:.0%}"
                + (" (a probe: this scale's costs are re-measured)" if self.probe else ""))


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
    (fixed overheads do not shrink with the pixels); the last known at another scale, scaled. A pair with a stage
    known nowhere is not chosen (the anytime rule may still reach it on its priors; the node
    measures the other scales between frames, :func:`idle_measurement`).
    When nothing fits, the cheapest answer is chosen: stage 1 at the scale predicted fastest (the
    smallest scale when nothing is known), since a frame always gets an answer.

    Against a scale switched off for good by old measurements (a load spike, a machine that got
    faster): when a pair better than the chosen one has a stage without a fresh measurement, and
    its stage 1 is predicted to fit, the plan is that pair, marked ``probe``, at most once per
    ``settings.probe_interval_s`` (on ``clock``) and per ``settings.probe_every`` plans, per scale. The anytime rule
    then runs as many of its stages as fit, rescaling the stale ones by this frame's stage 1, and
    never starts a stage that is predicted to end late. When a run (a probe's or any other) stops
    short of its plan at a pair worse than the best plan for the time left (:meth:`fall_back`), the
    frame answers with that plan: a probe costs an answer only where nothing better fits after it
    (or, where its stale stage-1 prediction is low, a late frame).

    A pair that fits can still end late: the predictions are quantiles, and a frame slowed by
    contention overruns them. With ``miss_error`` (what a late answer is worth to the subscriber
    in the table's metric: 100 for a bad-N share, every pixel wrong), the pairs that fit are
    ranked by their expected error counting that risk, ``(1 - risk) x error + risk x miss_error``,
    where ``risk`` is the share of the last ``settings.outcome_window`` planned frames at the pair's
    scale (at any scale while fewer than ``settings.outcome_min_samples`` are known there;
    :meth:`observe`) whose time to the published answer, relative to its prediction, would have
    put this pair past the budget (0 until that many are known at all). A pair predicted close to
    the budget thus gives way to a slightly less accurate one with room to spare, where late
    frames would cost more than the accuracy gained. Without ``miss_error`` the table's error
    alone ranks them.
    """

    def __init__(self, errors: Mapping[tuple[float, int], float], *, network_ranges: Mapping[float, int],
                 miss_error: float | None = None, settings: AnytimeSettings = AnytimeSettings(),
                 clock: Clock = time.monotonic) -> None:
        if not errors:
            raise ValueError("a planner needs at least one (scale, stage) error")
        worst = max(errors.values())
        if miss_error is not None and not miss_error >= worst:
            raise ValueError(f"miss_error must be at least the worst error in the table ({worst:g}), got {miss_error}")
        missing = sorted({scale for scale, _ in errors} - set(network_ranges))
        if missing:
            raise ValueError(f"network_ranges lacks the scales {missing}")
        self.errors = dict(errors)
        self.network_ranges = dict(network_ranges)
        self.scales = sorted({scale for scale, _ in errors})
        self.miss_error = miss_error
        self.settings = settings
        self._clock = clock
        self._plans = 0
        #: Per scale, (clock time, plan count) of its last probe.
        self._probed: dict[float, tuple[float, int]] = {}
        #: Per planned frame, its time to the published answer over the time predicted for it: all
        #: frames, and per scale (how far a prediction is off depends on the scale).
        self._outcomes: deque[float] = deque(maxlen=settings.outcome_window)
        self._scale_outcomes: dict[float, deque[float]] = {scale: deque(maxlen=settings.outcome_window)
                                                           for scale in self.scales}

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
        ``settings.outcome_min_samples`` are known, else all; 0 while fewer than that are known at all."""
        needed = self.settings.outcome_min_samples
        outcomes: deque[float] = self._scale_outcomes.get(scale, deque()) if scale is not None else deque()
        if len(outcomes) < needed:
            outcomes = self._outcomes
        if len(outcomes) < needed:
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
        fitting = {pair: cost for pair, cost in costs.items() if cost is not None and cost + margin <= budget_s}
        risks = {pair: 0.0 if self.miss_error is None else self.miss_risk(cost, budget_s, scale=pair[0])
                 for pair, cost in fitting.items()}
        if fitting:
            chosen = min(fitting, key=lambda pair: (self._with_risk(candidates[pair], risks[pair]), costs[pair]))
        else:
            known = [pair for pair in candidates if pair[1] == 1 and costs[pair] is not None]
            chosen = (min(known, key=lambda pair: (costs[pair], pair[0])) if known
                      else min((pair for pair in candidates if pair[1] == 1), default=min(candidates)))
        due = [] if fallback else self._due_probes(estimator, workload, candidates, chosen, costs,
                                                   budget_s=budget_s, margin=margin, now=now)
        if due:
            chosen = min(due, key=lambda pair: candidates[pair])
            self._probed[chosen[0]] = (now, self._plans)
        predicted = costs[chosen]
        return Plan(*chosen, candidates[chosen], None if predicted is None else predicted + margin,
                    probe=bool(due), miss_risk=risks.get(chosen, 0.0), stage_predictions_s=predictions[chosen[0]],
                    made_s=now, fallback=fallback)

    def _due_probes(self, estimator: StageCostEstimator, workload: Callable[[float], Hashable],
                    candidates: Mapping[tuple[float, int], float], chosen: tuple[float, int],
                    costs: Mapping[tuple[float, int], float | None], *, budget_s: float, margin: float,
                    now: float) -> list[tuple[float, int]]:
        """Counts a plan; the pairs better than ``chosen`` that are due a probe: a stage without a
        fresh measurement, stage 1 predicted to fit ``budget_s`` with the ``margin``, and
        the scale not probed within ``settings.probe_interval_s`` and ``settings.probe_every`` plans."""
        self._plans += 1

        def due(scale: float, stage: int) -> bool:
            probed_s, probed_plan = self._probed.get(scale, (-math.inf, 0))
            stage_one = costs.get((scale, 1))
            return (now - probed_s >= self.settings.probe_interval_s
                    and self._plans - probed_plan >= self.settings.probe_every
                    and any(estimator.predict(workload(scale), each) is None for each in range(1, stage + 1))
                    and stage_one is not None and stage_one + margin <= budget_s)

        return [pair for pair, error in candidates.items() if error < candidates[chosen] and due(*pair)]

    def _cumulative_costs(self, estimator: StageCostEstimator, workload: Callable[[float], Hashable], scale: float,
                          max_stage: int) -> list[float | None]:
        """The predicted time to the published answer of stage 1 .. ``max_stage`` at ``scale``
        (stages so far and finishing, without the margin); None from the first stage known
        nowhere on."""
        finishing = self.stage_cost(estimator, workload, scale, FINISH)
        total: float | None = 0.0 if finishing is None else finishing
        costs: list[float | None] = []
        for stage in range(1, max_stage + 1):
            cost = self.stage_cost(estimator, workload, scale, stage)
            total = None if total is None or cost is None else total + cost
            costs.append(total)
        return costs


@dataclass(frozen=True)
class IdleMeasurement:
    """A run to make while no frame waits: input ``scale`` from stage 1 on, each stage started only
    if its highest plausible duration is at most ``slot_s`` (:class:`~hsm_ros.anytime.AnytimeRun`'s ``slot_s``)."""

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
    finish_bounds = {scale: estimator.plausible(workload(scale), FINISH) for scale in scales}
    finish = {scale: 0.0 if known is None else known[1] for scale, known in finish_bounds.items()}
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
        plausible = [estimator.plausible(workload(scale), stage) for stage in range(1, unmeasured + 1)]
        bounds = [known for known in plausible if known is not None]
        if len(bounds) < len(plausible):
            continue
        if (sum(lowest for lowest, _ in bounds) + finish[scale] <= budget_s
                and all(highest <= slot_s for _, highest in bounds)):
            return IdleMeasurement(scale, slot_s)
    return None
