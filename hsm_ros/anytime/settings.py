"""The anytime rule's knobs, in one place: :class:`AnytimeSettings`."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AnytimeSettings:
    """Every setting of the stage-cost estimates, the stop-or-go rule and the (scale, stage)
    planner. :class:`~hsm_ros.anytime.StageCostEstimator` and
    :class:`~hsm_ros.anytime.ScaleStagePlanner` take one; ValueError, naming the value, for one
    out of range."""

    #: How many recent durations of a (workload, stage) a prediction is taken from.
    window: int = 32
    #: The quantile of those durations a fresh prediction is (0.9: a stage starts when it fits in
    #: 9 of 10 recent cases).
    quantile: float = 0.9
    #: How old (seconds on the estimator's clock) a duration may be and still be fresh; older ones
    #: are stale and predict only rescaled to the machine's present speed, by their median.
    max_age_s: float = 30.0
    #: How many first durations of each (workload, stage) are not kept (first-call set-up).
    warmup_samples: int = 1
    #: How many recent prediction errors (actual minus predicted end of a run) the margin is taken from.
    margin_window: int = 100
    #: The quantile of those errors the margin is (0.99: the contract is on the 99th percentile).
    margin_quantile: float = 0.99
    #: How many prediction errors must be known before the margin is other than 0.
    margin_min_samples: int = 20
    #: (lowest, highest) plausible duration of a never-measured stage, as a multiple of a measured
    #: duration carried over in proportion to the arithmetic.
    prior_band: tuple[float, float] = (0.25, 1.5)
    #: The planner probes a scale with stale measurements at most once per this many seconds...
    probe_interval_s: float = 30.0
    #: ...and at most once per this many plans.
    probe_every: int = 100
    #: How many recent planned frames' outcomes (time to the published answer over its prediction)
    #: a pair's risk of a late answer is taken from.
    outcome_window: int = 100
    #: How many outcomes must be known (at a scale, else at all) before a risk is other than 0.
    outcome_min_samples: int = 20
    #: The largest share of a frame's budget kept free for its regions of interest (their
    #: predicted time, at most this share): the whole frame is planned in the rest.
    region_share: float = 0.5

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be at least 1, got {self.window}")
        for name, value in (("quantile", self.quantile), ("margin_quantile", self.margin_quantile),
                            ("region_share", self.region_share)):
            if not 0 <= value <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        for name, value in (("max_age_s", self.max_age_s), ("probe_interval_s", self.probe_interval_s)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if self.warmup_samples < 0 or self.margin_min_samples < 0:
            raise ValueError(f"warmup_samples and margin_min_samples must be >= 0, got {self.warmup_samples}, "
                             f"{self.margin_min_samples}")
        for name, count in (("margin_window", self.margin_window), ("probe_every", self.probe_every),
                            ("outcome_window", self.outcome_window),
                            ("outcome_min_samples", self.outcome_min_samples)):
            if count < 1:
                raise ValueError(f"{name} must be at least 1, got {count}")
        lowest, highest = self.prior_band
        if not 0 < lowest <= highest:
            raise ValueError(f"prior_band must be (lowest, highest) with 0 < lowest <= highest, got {self.prior_band}")
