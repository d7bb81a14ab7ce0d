"""What each stage costs: :class:`StageCostEstimator`, the durations measured per workload and
stage, the prior for stages never measured, and the margin learned from late ends."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Hashable

from .settings import AnytimeSettings

Clock = Callable[[], float]
#: The estimator's name for "what follows the final stage" (conversion, serialisation, publishing).
FINISH = "finish"
#: A stage's arithmetic for the prior: ``(rate class, amount)``. Costs carry only between workloads
#: of one rate class (what runs them: device, precision, backend), in proportion to the amount.
Work = tuple[Hashable, float]
#: ``work(workload, stage)``: a stage's :data:`Work`, None where unknown (as for :data:`FINISH`).
WorkFunction = Callable[[Hashable, int | str], Work | None]


def _quantile(values: list[float], quantile: float) -> float:
    ordered = sorted(values)
    index = math.ceil(quantile * len(ordered)) - 1
    return ordered[min(len(ordered) - 1, max(0, index))]


class StageCostEstimator:
    """Predicts a stage's duration from the durations recently measured for it.

    Durations are kept per ``(workload, stage)``: ``workload`` is any hashable holding
    everything that sets the cost (image size, search range, input scale, precision, backend,
    device). The prediction is the ``settings.quantile`` of the last ``settings.window``
    durations that are fresh (at most ``settings.max_age_s`` old on ``clock``).

    Against starvation, where one slow run (a first call, a load spike) would switch a stage
    off for good because a skipped stage is never measured again:

    * the first ``settings.warmup_samples`` durations of each key are not kept (first-call set-up);
    * once a stage's measurements are all stale, it is predicted from them rescaled to the
      machine's present speed (each duration times the ratio of this frame's stage-1 duration to
      the stage-1 duration of the frame it was measured on; stage 1 runs on every frame) and by
      their median rather than the quantile, so that one slow run among them does not keep the
      stage off. A stage that truly does not fit stays off without a probe that would miss the
      deadline; one that got slow once, or a machine that got faster, brings it back.

    ``stage`` may also be :data:`FINISH`, the caller's work after its final stage. The learned
    :meth:`margin` takes up under-prediction (contention, work the prediction misses), while one
    spike, which no rule foresees, does not become the margin.

    With ``work`` (a :data:`WorkFunction`), :meth:`prior` predicts stages never measured.
    """

    def __init__(self, *, settings: AnytimeSettings = AnytimeSettings(), work: WorkFunction | None = None,
                 clock: Clock = time.monotonic) -> None:
        self.settings = settings
        self.work = work
        self._clock = clock
        #: (time measured, duration, that frame's stage-1 duration) per key.
        self._durations: dict[tuple[Hashable, int | str], deque[tuple[float, float, float]]] = {}
        self._seen: dict[tuple[Hashable, int | str], int] = {}
        #: The newest duration of each key, first calls included: what the prior carries over.
        self._latest: dict[tuple[Hashable, int | str], float] = {}
        self._errors: deque[float] = deque(maxlen=settings.margin_window)

    def record(self, workload: Hashable, stage: int | str, duration_s: float, *,
               reference_s: float | None = None) -> None:
        """A measured duration; ``reference_s`` is the stage-1 duration of the same frame
        (default: ``duration_s`` itself, as for stage 1)."""
        if not duration_s >= 0 or math.isinf(duration_s):
            raise ValueError(f"duration_s must be finite and non-negative, got {duration_s}")
        key = (workload, stage)
        self._seen[key] = self._seen.get(key, 0) + 1
        self._latest[key] = duration_s
        if self._seen[key] <= self.settings.warmup_samples:
            return
        reference = duration_s if reference_s is None else reference_s
        self._durations.setdefault(key, deque(maxlen=self.settings.window)).append(
            (self._clock(), duration_s, reference))

    def predict(self, workload: Hashable, stage: int | str, *, reference_s: float | None = None) -> float | None:
        """The predicted duration in seconds; None while the stage was never measured, or when
        all its measurements are stale and no ``reference_s`` (this frame's stage-1 duration)
        is given to rescale them."""
        durations = self._durations.get((workload, stage))
        if not durations:
            return None
        oldest = self._clock() - self.settings.max_age_s
        fresh = [duration for measured, duration, _ in durations if measured >= oldest]
        if fresh:
            return _quantile(fresh, self.settings.quantile)
        if reference_s is None:
            return None
        return _quantile([duration * reference_s / reference if reference > 0 else duration
                          for _, duration, reference in durations], 0.5)

    def last_known(self, workload: Hashable, stage: int | str) -> float | None:
        """The quantile of every kept duration of the stage, however old (None if none): what
        a planner falls back on where nothing fresh is known (as cautious as a fresh prediction:
        a scale chosen on an old measurement that is now too low would miss)."""
        durations = self._durations.get((workload, stage))
        if not durations:
            return None
        return _quantile([duration for _, duration, _ in durations], self.settings.quantile)

    def prior(self, workload: Hashable, stage: int, *, previous_s: float | None = None) -> tuple[float, float] | None:
        """The (lowest, highest) plausible duration of ``stage`` at ``workload`` from its arithmetic,
        for a stage without a measurement of its own. It is carried over from the previous stage
        of the same workload (``previous_s``, this frame's, else its newest duration: the stages
        that ran set the machine's present rate) and from the same stage at the workload of the
        same rate class nearest in arithmetic; where both are known, the range is where theirs
        overlap (the tighter highest of the two). A duration ``d`` carried at an arithmetic ratio
        ``r`` spans ``(d r lowest, d max(1, r) highest)`` (``settings.prior_band``): a smaller
        workload is never predicted cheaper than ``highest`` times the measured larger one, since
        fixed overheads do not shrink with the arithmetic. None without ``work``, for a stage
        whose arithmetic is unknown, or where nothing of its rate class was measured."""
        work = self.work
        target = None if work is None else work(workload, stage)
        if work is None or target is None:
            return None
        kind, amount = target
        if not amount > 0:
            raise ValueError(f"work must be positive, got {amount} for stage {stage} at {workload!r}")
        sources = []
        previous = work(workload, stage - 1) if stage > 1 else None
        duration = previous_s if previous_s is not None else self._latest.get((workload, stage - 1))
        if previous is not None and duration is not None:
            sources.append((duration, previous[1]))
        measured = [(duration, known[1]) for (other, each), duration in self._latest.items() if each == stage
                    for known in (work(other, each),) if known is not None and known[0] == kind]
        if measured:
            sources.append(min(measured, key=lambda source: abs(math.log(amount / source[1]))))
        if not sources:
            return None
        lowest, highest = self.settings.prior_band
        ranges = [(duration * amount / source * lowest, duration * max(1.0, amount / source) * highest)
                  for duration, source in sources]
        high = min(high for _, high in ranges)
        return min(high, max(low for low, _ in ranges)), high

    def plausible(self, workload: Hashable, stage: int | str, *, reference_s: float | None = None,
                  previous_s: float | None = None) -> tuple[float, float] | None:
        """The (lowest, highest) plausible duration of ``stage``: its prediction (with
        ``reference_s`` as in :meth:`predict`), else its last known duration, twice; else the
        :meth:`prior` (with ``previous_s``) of a numbered stage; None where none of them is known."""
        measured = self.predict(workload, stage, reference_s=reference_s)
        if measured is None:
            measured = self.last_known(workload, stage)
        if measured is not None:
            return measured, measured
        return None if stage == FINISH else self.prior(workload, int(stage), previous_s=previous_s)

    def record_error(self, error_s: float) -> None:
        """A run that started a predicted stage ended ``error_s`` later than predicted (negative: earlier)."""
        if not math.isfinite(error_s):
            raise ValueError(f"error_s must be finite, got {error_s}")
        self._errors.append(error_s)

    def margin(self) -> float:
        """Seconds to keep free before a deadline: the ``settings.margin_quantile`` of the recent
        prediction errors, never negative, 0 until ``settings.margin_min_samples`` (and at least
        two) are known, and never the largest error alone (the second largest at most)."""
        if len(self._errors) < max(2, self.settings.margin_min_samples):
            return 0.0
        ordered = sorted(self._errors)
        index = min(len(ordered) - 2, max(0, math.ceil(self.settings.margin_quantile * len(ordered)) - 1))
        return max(0.0, ordered[index])

    def clear(self) -> None:
        self._durations.clear()
        self._seen.clear()
        self._latest.clear()
        self._errors.clear()
