"""The stop-or-go rule, the estimator and the planner, driven through the anytime controller by a
stub stage iterator on a fake clock (deterministic timing)."""

from __future__ import annotations

from dataclasses import replace

import pytest
from anytime_harness import FakeClock, Publisher, Stage

from hsm_ros.anytime import (
    FINISH,
    AnytimeController,
    AnytimeRun,
    AnytimeSettings,
    IdleMeasurement,
    ScaleStagePlanner,
    StageCostEstimator,
    idle_measurement,
)


def stub_stages(clock: FakeClock, durations: dict[int, float], started: list[int]):
    """Stages 1.. that take known times on the fake clock; records which stages began."""
    for stage, duration in sorted(durations.items()):
        started.append(stage)
        clock.now += duration
        yield Stage(stage)


DURATIONS = {1: 0.010, 2: 0.020, 3: 0.050}
#: Arithmetic per stage, relative: stage 2 is twice stage 1, stage 3 2.5 times stage 2.
WORK = {1: 1.0, 2: 2.0, 3: 5.0}


def stub_work(workload, stage):
    """The prior's arithmetic for the stub stages: one rate class, ``WORK`` per stage."""
    return None if stage == FINISH else ("cpu", WORK[stage])


def estimator_for(clock=None, *, work=None, **knobs):
    """A StageCostEstimator on ``clock`` with the ``knobs`` of AnytimeSettings."""
    return StageCostEstimator(settings=AnytimeSettings(**knobs), work=work,
                              **({} if clock is None else {"clock": clock}))


def _run(estimator, clock, deadline_s, durations=DURATIONS, *, finish_s=0.0, workload="640x480"):
    """One frame through the controller at the fixed scale 1: the stages it produced, those that
    began, and its record."""
    started: list[int] = []
    record = AnytimeController(estimator, clock=clock).run_frame(
        lambda scale, last: stub_stages(clock, {stage: durations[stage] for stage in range(1, last + 1)}, started),
        workload=lambda scale: workload, scale=1.0, deadline_s=deadline_s, max_stage=max(durations),
        publisher=Publisher(clock, finish_s))
    return [stage for _, stage in record.computed], started, record


def _trained_estimator(clock, **options):
    estimator = estimator_for(clock, **options)
    for _ in range(2):  # unconstrained frames measure every stage (the first is a warm-up, not kept)
        _run(estimator, clock, None)
    return estimator


@pytest.mark.parametrize(("budget_s", "expected_stages"), [
    (0.005, [1]), (0.029, [1]), (0.030, [1, 2]), (0.079, [1, 2]), (0.080, [1, 2, 3]), (1.0, [1, 2, 3]),
])
def test_last_stage_is_the_last_that_fits(budget_s, expected_stages):
    clock = FakeClock()
    estimator = _trained_estimator(clock)
    produced, started, run = _run(estimator, clock, clock.now + budget_s)
    assert produced == expected_stages
    assert started == expected_stages, "a stage predicted to overrun was started"
    assert run.skipped_stage == (None if len(expected_stages) == 3 else len(expected_stages) + 1)


def test_stage_one_always_runs_and_a_late_one_is_a_miss():
    clock = FakeClock()
    estimator = _trained_estimator(clock)
    produced, _, run = _run(estimator, clock, clock.now + 0.005)
    assert produced == [1] and run.missed_deadline
    produced, _, run = _run(estimator, clock, clock.now + 0.5)
    assert produced == [1, 2, 3] and not run.missed_deadline


@pytest.mark.parametrize("work", [None, stub_work])
def test_no_stage_starts_once_the_budget_is_spent_measured_or_not(work):
    # A frame with no deadline (each stage's first call is not kept), then 1 ms.
    # A stage without a prediction is not started to measure it once the budget is spent.
    clock = FakeClock()
    estimator = estimator_for(clock, work=work)
    assert _run(estimator, clock, None)[0] == [1, 2, 3]
    produced, started, run = _run(estimator, clock, clock.now + 0.001)
    assert produced == started == [1] and run.skipped_stage == 2
    # A cold estimator, the first frame: the same.
    produced, started, _ = _run(estimator_for(clock, work=work), clock, clock.now + 0.001)
    assert produced == started == [1]


@pytest.mark.parametrize(("budget_s", "expected"), [
    (0.039, [1]),  # stage 2's prior: 10 ms x 2 (its arithmetic) x 1.5 (highest) = 30 ms, ending at 40 ms
    (0.041, [1, 2]),
    (0.130, [1, 2]),  # stage 3's, from this frame's 20 ms stage 2: 20 ms x 2.5 x 1.5 = 75 ms, ending at 105 ms
    (0.106, [1, 2, 3]),
])
def test_a_never_measured_stage_starts_only_when_its_highest_plausible_end_is_in_time(budget_s, expected):
    # What the first frame gets: stage 1, then each stage whose prior (from this frame's previous
    # stage) ends in time at its highest, not its lowest or central value, carried from the stage
    # that ran last rather than from stage 1.
    clock = FakeClock()
    estimator = estimator_for(clock, work=stub_work)
    produced, started, run = _run(estimator, clock, clock.now + budget_s)
    assert produced == started == (expected if budget_s != 0.130 else [1, 2, 3])
    assert not run.missed_deadline


def test_the_prior_carries_the_arithmetic_within_a_rate_class():
    # A smaller workload is never predicted cheaper than its measured larger one in proportion
    # (fixed overheads do not shrink), and no cost carries from another device or precision.
    estimator = estimator_for(work=lambda workload, stage: (workload[0], workload[1] * WORK[stage]))
    assert estimator.prior(("cpu", 4.0), 1) is None, "nothing of the rate class measured"
    estimator.record(("gpu", 1.0), 1, 0.001)
    assert estimator.prior(("cpu", 4.0), 1) is None, "another rate class teaches nothing"
    estimator.record(("cpu", 1.0), 1, 0.010)  # a first call: not kept, but it sets the rate
    assert estimator.predict(("cpu", 1.0), 1) is None
    assert estimator.prior(("cpu", 4.0), 1) == pytest.approx((0.010, 0.060))  # 4 x 10 ms x (0.25, 1.5)
    assert estimator.prior(("cpu", 0.5), 1) == pytest.approx((0.00125, 0.015)), "a smaller one: at most 1.5 x"
    estimator.record(("cpu", 8.0), 1, 0.030)
    assert estimator.prior(("cpu", 4.0), 1) == pytest.approx((0.00375, 0.045)), "the nearest in arithmetic"
    # A later stage from the same workload's previous stage: this frame's, else its newest.
    assert estimator.prior(("cpu", 1.0), 2) == pytest.approx((0.005, 0.030))
    assert estimator.prior(("cpu", 1.0), 2, previous_s=0.020) == pytest.approx((0.010, 0.060))
    with pytest.raises(ValueError, match=r"work must be positive, got 0.0 for stage 1 at \('cpu', 0.0\)"):
        estimator.prior(("cpu", 0.0), 1)
    with pytest.raises(ValueError, match=r"prior_band must be .* got \(2.0, 1.0\)"):
        AnytimeSettings(prior_band=(2.0, 1.0))


def test_no_deadline_runs_everything():
    clock = FakeClock()
    produced, _, run = _run(_trained_estimator(clock), clock, None)
    assert produced == [1, 2, 3] and run.skipped_stage is None and not run.missed_deadline


def test_estimates_follow_the_measurements_per_workload():
    estimator = estimator_for(window=4, quantile=0.75, warmup_samples=0)
    for duration in (0.1, 0.2, 0.3, 0.4, 0.5):  # the window keeps the last four
        estimator.record("a", 2, duration)
    assert estimator.predict("a", 2) == 0.4
    assert estimator.predict("b", 2) is None and estimator.predict("a", 3) is None
    estimator.clear()
    assert estimator.predict("a", 2) is None


def test_slower_stage_cuts_later_frames():
    clock = FakeClock()
    estimator = estimator_for(clock, window=1)
    _run(estimator, clock, None)
    _run(estimator, clock, None, durations={1: 0.010, 2: 0.020, 3: 0.200})  # stage 3 got slower
    produced, _, _ = _run(estimator, clock, clock.now + 0.1)
    assert produced == [1, 2]


def test_bad_settings():
    with pytest.raises(ValueError, match="window must be at least 1, got 0"):
        AnytimeSettings(window=0)
    with pytest.raises(ValueError, match="quantile must be in"):
        AnytimeSettings(quantile=1.5)
    with pytest.raises(ValueError, match="duration_s"):
        StageCostEstimator().record("a", 1, -1.0)
    with pytest.raises(ValueError, match="max_age_s must be positive, got 0"):
        AnytimeSettings(max_age_s=0)
    with pytest.raises(ValueError, match="probe_every must be at least 1, got 0"):
        AnytimeSettings(probe_every=0)
    with pytest.raises(ValueError, match="error_s"):
        StageCostEstimator().record_error(float("nan"))



def test_a_slow_first_call_does_not_switch_a_stage_off():
    # The first frame's stage 3 takes 3 s (first-call set-up); every later one 50 ms.
    clock = FakeClock()
    estimator = estimator_for(clock, work=stub_work)
    _run(estimator, clock, clock.now + 0.5, durations={1: 0.010, 2: 0.020, 3: 3.0})
    for frame in range(5):
        produced, _, _ = _run(estimator, clock, clock.now + 0.5)
        assert produced == [1, 2, 3], f"frame {frame + 2}: stage 3 starved by the first call's 3 s"


def test_a_stage_skipped_after_a_load_spike_is_probed_again():
    clock = FakeClock()
    estimator = _trained_estimator(clock, max_age_s=30.0)
    _run(estimator, clock, clock.now + 0.5, durations={1: 0.010, 2: 0.020, 3: 3.0})  # a spike
    assert _run(estimator, clock, clock.now + 0.5)[0] == [1, 2], "the 3 s measurement is the q90 now"
    stages_per_frame = []
    for _ in range(40):  # one frame a second
        clock.now += 1.0
        stages_per_frame.append(_run(estimator, clock, clock.now + 0.5)[0])
    back = stages_per_frame.index([1, 2, 3])
    assert back <= 30, "stage 3 was never probed again"
    assert all(stages == [1, 2, 3] for stages in stages_per_frame[back:]), "the probe's measurement was not used"


def test_a_stage_that_does_not_fit_is_not_probed_when_its_measurements_expire():
    # Stage 3 takes 1.4 s on a 0.7 s budget, frame after frame: a probe would only miss.
    clock = FakeClock()
    slow = {1: 0.25, 2: 0.30, 3: 1.40}
    estimator = estimator_for(clock, max_age_s=30.0)
    for _ in range(3):
        _run(estimator, clock, None, durations=slow)
    for _ in range(100):  # 100 s of frames, far past max_age_s
        clock.now += 1.0
        produced, _, run = _run(estimator, clock, clock.now + 0.7, durations=slow)
        assert produced == [1, 2] and not run.missed_deadline
    # The machine gets four times as fast (stage 1 shows it): stage 3 now fits and comes back.
    fast = {stage: duration / 4 for stage, duration in slow.items()}
    produced, _, _ = _run(estimator, clock, clock.now + 0.7, durations=fast)
    assert produced == [1, 2, 3]


def test_past_the_planned_stage_only_a_fresh_prediction_starts_a_stage():
    # A run goes past its plan only on a fresh prediction, never on stale measurements rescaled by
    # this frame's stage 1: the planner found that stage not to fit on the same measurements.
    clock = FakeClock()
    estimator = _trained_estimator(clock, max_age_s=30.0)
    clock.now += 60.0  # every measurement stale
    # Past the plan a stale stage 3 is not started; up to the plan it is, rescaled (and so measured
    # afresh); past the plan a fresh stage 3 that fits is started.
    for planned, expected in ((2, [1, 2]), (3, [1, 2, 3]), (2, [1, 2, 3])):
        produced = _run_planned(estimator, clock, planned)
        assert produced == expected, (planned, produced)


def _run_planned(estimator, clock, planned_stage):
    """The stages a run planned to ``planned_stage`` produced (its frame has 1 s)."""
    run = AnytimeRun(stub_stages(clock, DURATIONS, []), estimator=estimator, workload="640x480",
                     deadline_s=clock.now + 1.0, last_stage=3, planned_stage=planned_stage, clock=clock)
    produced = [result.stage for result in run]
    run.finish()
    return produced


def test_estimates_are_kept_per_workload():
    clock = FakeClock()
    estimator = _trained_estimator(clock)
    _run(estimator, clock, None, durations={1: 0.010, 2: 0.020, 3: 0.400}, workload="1280x720")
    _run(estimator, clock, None, durations={1: 0.010, 2: 0.020, 3: 0.400}, workload="1280x720")
    assert _run(estimator, clock, clock.now + 0.1)[0] == [1, 2, 3]
    assert _run(estimator, clock, clock.now + 0.1, workload="1280x720")[0] == [1, 2]


def test_the_finishing_work_counts_against_the_deadline():
    clock = FakeClock()
    estimator = estimator_for(clock)
    for _ in range(3):
        _run(estimator, clock, None, finish_s=0.030)
    assert estimator.predict("640x480", FINISH) == pytest.approx(0.030)
    # Stage 3 ends at 80 ms, its publishing at 110 ms: a 100 ms budget stops after stage 2.
    produced, _, run = _run(estimator, clock, clock.now + 0.100, finish_s=0.030)
    assert produced == [1, 2] and not run.missed_deadline
    produced, _, run = _run(estimator, clock, clock.now + 0.115, finish_s=0.030)
    assert produced == [1, 2, 3] and not run.missed_deadline
    # A finish that overruns is a miss even though every stage ended in time.
    produced, _, run = _run(estimator, clock, clock.now + 0.115, finish_s=0.060)
    assert produced == [1, 2, 3] and run.missed_deadline


def test_the_margin_is_learned_from_late_ends():
    clock = FakeClock()
    estimator = estimator_for(clock, margin_min_samples=2)
    for _ in range(21):  # stage 3 at 50 ms, twenty times: one slower run does not move its q90
        _run(estimator, clock, None)
    # Stage 3 (predicted 50 ms) takes 70 ms: the run ends 20 ms later than predicted.
    late = {1: 0.010, 2: 0.020, 3: 0.070}
    _run(estimator, clock, clock.now + 1.0, durations=late)
    assert estimator.margin() == 0.0, "fewer errors than margin_min_samples"
    _run(estimator, clock, clock.now + 1.0, durations=late)
    assert estimator.margin() == pytest.approx(0.020, abs=1e-9)
    # With the margin, 85 ms no longer admits stage 3 (80 ms predicted end + 20 ms > 85 ms).
    assert _run(estimator, clock, clock.now + 0.085)[0] == [1, 2]
    assert _run(estimator, clock, clock.now + 0.105)[0] == [1, 2, 3]
    for _ in range(100):
        estimator.record_error(-0.5)  # early ends never make the margin negative
    assert estimator.margin() == 0.0


def test_one_spike_does_not_become_the_margin():
    clock = FakeClock()
    estimator = _trained_estimator(clock)
    for _ in range(20):
        _run(estimator, clock, clock.now + 1.0)
    _run(estimator, clock, clock.now + 5.0, durations={1: 0.010, 2: 0.020, 3: 3.0})
    assert estimator.margin() < 0.001


# --- the (scale, stage) planner -------------------------------------------------------------
# Errors and per-stage durations shaped like the shipped weights' at 1280x720, D=256 (bf16):
# F2 beats H3, H3 beats F1, and H costs an eighth of F.
ERRORS = {(1.0, 1): 63.0, (1.0, 2): 12.9, (1.0, 3): 5.6, (0.5, 1): 78.0, (0.5, 2): 34.8, (0.5, 3): 16.1,
          (0.25, 1): 85.6, (0.25, 2): 67.6, (0.25, 3): 44.5}
NETWORK_RANGES = {1.0: 256, 0.5: 128, 0.25: 128}
SCALE_DURATIONS = {1.0: {1: 0.180, 2: 0.300, 3: 0.770}, 0.5: {1: 0.044, 2: 0.028, 3: 0.083},
                   0.25: {1: 0.017, 2: 0.009, 3: 0.019}}


def _planned_frame(planner, estimator, clock, budget_s, durations=SCALE_DURATIONS, max_stage=3, *, scale=1.0):
    """One frame under scale_policy auto through the controller: planned under a deadline, else at
    ``scale``; its record."""
    deadline_s = None if budget_s is None else clock.now + budget_s
    return AnytimeController(estimator, clock=clock).run_frame(
        lambda each, last: stub_stages(clock, {stage: durations[each][stage] for stage in range(1, last + 1)}, []),
        workload=lambda each: ("1280x720", each), scale=scale, deadline_s=deadline_s, max_stage=max_stage,
        publisher=Publisher(clock), planner=planner)


def _stages(record):
    """The stages a frame's answer run produced."""
    return [stage for scale, stage in record.computed if scale == record.scale]


def _measured(clock, **options):
    """An estimator that has measured every stage at every scale (two unconstrained frames each)."""
    estimator = estimator_for(clock, **options)
    for scale in SCALE_DURATIONS:
        for _ in range(2):
            _planned_frame(None, estimator, clock, None, scale=scale)
    return estimator


@pytest.mark.parametrize(("budget_s", "expected"), [
    (0.010, (0.25, 1)),  # nothing fits: the cheapest answer
    (0.030, (0.25, 2)), (0.050, (0.25, 3)), (0.080, (0.5, 2)), (0.160, (0.5, 3)),
    (0.300, (0.5, 3)),   # F1 fits but is worse than H3
    (0.485, (1.0, 2)), (1.245, (1.0, 2)), (1.255, (1.0, 3)), (None, (1.0, 3)),
])
def test_the_plan_is_the_lowest_error_that_fits(budget_s, expected):
    clock = FakeClock()
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, clock=clock)
    estimator = _measured(clock)
    record = _planned_frame(planner, estimator, clock, budget_s)
    plan = record.plan or planner.plan(estimator, workload=lambda scale: ("1280x720", scale), budget_s=None,
                                       max_stage=3)
    assert (plan.scale, plan.last_stage) == expected
    assert record.scale == expected[0] and _stages(record) == list(range(1, expected[1] + 1))
    if budget_s is not None and budget_s >= 0.030:
        assert not record.missed_deadline


@pytest.mark.parametrize(("late_share", "outcomes", "expected"), [
    (0.10, 40, (0.5, 2)),   # H2 expected 34.8 + 10 % x 65.2 = 41.3: still better than Q3's 44.5
    (0.25, 40, (0.25, 3)),  # H2 expected 51.1: Q3, which ends in time however slow, wins
    (1.00, 19, (0.5, 2)),   # too few outcomes to judge the risk by
])
def test_a_pair_that_would_often_end_late_gives_way_to_a_safer_one(late_share, outcomes, expected):
    # H2 is predicted at 72 ms and fits an 80 ms budget by the anytime rule; a frame 1.2x slower than
    # its prediction publishes it at 86 ms, late, and Q3 (45 ms) at 54 ms, in time.
    clock = FakeClock()
    estimator = _measured(clock)
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    planners = {miss_error: ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, miss_error=miss_error,
                                              clock=clock) for miss_error in (100.0, None)}
    for planner in planners.values():
        for index in range(outcomes):
            plan = planner.plan(estimator, workload=workload, budget_s=0.300, max_stage=3)
            ratio = 1.2 if index < late_share * outcomes else 0.9
            predicted = plan.stage_predictions_s[plan.last_stage - 1]
            planner.observe(plan, stage=plan.last_stage, published_s=plan.made_s + ratio * predicted)
    plan = planners[100.0].plan(estimator, workload=workload, budget_s=0.080, max_stage=3)
    assert (plan.scale, plan.last_stage) == expected
    if outcomes >= 20:
        assert plan.miss_risk == (pytest.approx(late_share) if expected == (0.5, 2) else 0.0)
    # Without a value for a late answer the table's error alone ranks the pairs.
    plan = planners[None].plan(estimator, workload=workload, budget_s=0.080, max_stage=3)
    assert (plan.scale, plan.last_stage, plan.miss_risk) == (0.5, 2, 0.0)


def test_the_risk_of_a_scale_is_taken_from_its_own_outcomes():
    # Each scale's risk comes from its own outcomes, not one pool: Q's answers ran 1.5x their
    # predictions; F's ran at 0.7x. F2 predicted at 480 ms for a 500 ms budget is safe by F's own
    # outcomes, and would look late every time by Q's.
    clock = FakeClock()
    estimator = _measured(clock)
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, miss_error=100.0, clock=clock)
    for budget_s, ratio in ((0.050, 1.5), (1.0, 0.7)):
        for _ in range(30):
            plan = planner.plan(estimator, workload=workload, budget_s=budget_s, max_stage=3)
            predicted = plan.stage_predictions_s[plan.last_stage - 1]
            planner.observe(plan, stage=plan.last_stage, published_s=plan.made_s + ratio * predicted)
        assert plan.scale == {0.050: 0.25, 1.0: 1.0}[budget_s]
    assert planner.miss_risk(0.480, 0.500, scale=1.0) == 0.0
    assert planner.miss_risk(0.480, 0.500, scale=0.5) == 0.5, "no outcomes at H: all of them"
    plan = planner.plan(estimator, workload=workload, budget_s=0.500, max_stage=3)
    assert (plan.scale, plan.last_stage, plan.miss_risk) == (1.0, 2, 0.0)


def test_probes_and_unpredicted_stages_teach_no_risk():
    clock = FakeClock()
    estimator = _measured(clock)
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, miss_error=100.0,
                                settings=AnytimeSettings(outcome_min_samples=1), clock=clock)
    plan = planner.plan(estimator, workload=lambda scale: ("1280x720", scale), budget_s=0.080, max_stage=3)
    late = plan.made_s + 2 * plan.stage_predictions_s[plan.last_stage - 1]
    planner.observe(replace(plan, probe=True), stage=plan.last_stage, published_s=late)
    planner.observe(replace(plan, stage_predictions_s=(None,) * 3), stage=plan.last_stage, published_s=late)
    assert planner.miss_risk(0.072, 0.080) == 0.0
    planner.observe(plan, stage=plan.last_stage, published_s=late)
    assert planner.miss_risk(0.072, 0.080) == 1.0


def test_the_plan_respects_max_stage():
    clock = FakeClock()
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, clock=clock)
    plan = planner.plan(_measured(clock), workload=lambda scale: ("1280x720", scale), budget_s=2.0, max_stage=2)
    assert (plan.scale, plan.last_stage) == (1.0, 2)


def test_a_cost_carries_over_to_other_scales_by_the_larger_of_pixel_and_volume_ratio():
    clock = FakeClock()
    estimator = estimator_for(clock, warmup_samples=0)
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    estimator.record(workload(0.25), 3, 0.020)
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, clock=clock)
    # Q -> H: 4x the pixels at the same network range; H -> F: 4x the pixels and 2x the range.
    assert planner.stage_cost(estimator, workload, 0.5, 3) == pytest.approx(0.080)
    assert planner.stage_cost(estimator, workload, 1.0, 3) == pytest.approx(0.020 * 16 * 2)
    estimator.record(workload(0.5), 3, 0.100)  # the nearest measured scale is used
    assert planner.stage_cost(estimator, workload, 1.0, 3) == pytest.approx(0.800)
    assert planner.stage_cost(estimator, workload, 1.0, 2) is None
    estimator.record(workload(0.25), FINISH, 0.030)  # finishing does not scale with the input
    assert planner.stage_cost(estimator, workload, 1.0, FINISH) == pytest.approx(0.030)


def test_a_scale_not_run_lately_keeps_its_measured_cost():
    # Extrapolation is a guess (here it would put F3 at 8 x H3 = 0.66 s); a measurement, even an
    # old one, is not: a scale left out for a while is chosen again as soon as it fits.
    clock = FakeClock()
    estimator = _measured(clock, max_age_s=30.0)
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, settings=AnytimeSettings(probe_every=20), clock=clock)
    plans = []
    for _ in range(60):  # a minute of frames on a budget that only H3 fits
        clock.now += 1.0
        record = _planned_frame(planner, estimator, clock, 0.300)
        first = (record.given_up or (record.plan,))[0]
        plans.append((first.scale, first.last_stage, first.probe, record.computed))
        assert not record.missed_deadline
    # Once F's measurements are stale (30 s), it is probed once per 30 s and 20 plans: stage 1 runs,
    # F2 does not fit, and the 120 ms left give H2, the best plan for the time left.
    probes = [index for index, plan in enumerate(plans) if plan[2]]
    assert len(probes) == 2 and probes[0] >= 19 and probes[1] - probes[0] >= 25, plans
    assert all(plans[index] == (1.0, 3, True, ((1.0, 1), (0.5, 1), (0.5, 2))) for index in probes), plans
    assert all(plan == (0.5, 3, False, ((0.5, 1), (0.5, 2), (0.5, 3)))
               for index, plan in enumerate(plans) if index not in probes)
    assert estimator.predict(workload(1.0), 3) is None, "F3's measurements are stale"
    assert planner.stage_cost(estimator, workload, 1.0, 3) == pytest.approx(0.770)
    record = _planned_frame(planner, estimator, clock, 0.485)
    assert (record.plan.scale, record.plan.last_stage, _stages(record)) == (1.0, 2, [1, 2])
    assert not record.missed_deadline


#: HSM's arithmetic at 1280x720 (FLOPs per padded pixel a + b x network range, as hsm_ros.inference.matcher).
HSM_PIXELS = {1.0: 1280 * 768, 0.5: 640 * 384, 0.25: 320 * 192}
HSM_PER_PIXEL = {1: (17_213.875, 25.365234375), 2: (4_640.0, 182.671875), 3: (9_280.0, 651.6875)}


def hsm_work(workload, stage):
    if stage == FINISH:
        return None
    _, scale = workload
    per_pixel, per_bin = HSM_PER_PIXEL[stage]
    return "cpu", HSM_PIXELS[scale] * (per_pixel + per_bin * NETWORK_RANGES[scale])


def _learn_between_frames(estimator, clock, budget_s, durations=SCALE_DURATIONS):
    """The controller's measuring runs while no frame waits, until nothing is worth one; the
    (scale, stages) each measured."""
    controller = AnytimeController(estimator, clock=clock)
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    measured = []
    while (measurement := controller.idle_measurement(workload=workload, scales=durations, budget_s=budget_s,
                                                      max_stage=3)) is not None:
        started: list[int] = []
        controller.measure(lambda scale, last, started=started: stub_stages(clock, durations[scale], started),
                           workload=workload,
                           measurement=measurement, max_stage=3)
        assert all(durations[measurement.scale][stage] <= measurement.slot_s for stage in started)
        measured.append((measurement.scale, started))
        assert len(measured) < 20, measured
    return measured


@pytest.mark.parametrize("quiet", [True, False])
def test_from_a_cold_start_the_plan_climbs_to_the_best_that_fits_without_missing(quiet):
    # Frames back to back (no time between them) or with the node idle between frames, which it
    # spends measuring. No never-measured stage or scale is started on the critical path to end
    # late: the plan climbs to the best pair that fits without a miss.
    clock = FakeClock()
    planner = ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, clock=clock)
    estimator = estimator_for(clock, work=hsm_work)
    plans, misses, learned = [], [], []
    for _ in range(12):
        record = _planned_frame(planner, estimator, clock, 0.200)
        plans.append((record.scale, record.answer.stage))
        misses.append(record.missed_deadline)
        if quiet:
            learned += _learn_between_frames(estimator, clock, 0.200)
    assert plans[0] == (0.25, 3), "nothing known: stage 1 at the smallest scale, and the stages whose prior fits"
    assert not any(misses), plans
    if quiet:
        # Q and H are measured after the first frame; F1 (its prior 4.6 x H1, 306 ms at the highest)
        # would not fit the 183 ms slot: never measured, never chosen.
        assert {scale for scale, _ in learned} == {0.25, 0.5}, learned
        assert plans[1:] == [(0.5, 3)] * 11, plans
    else:
        # H is planned on Q's costs carried over, its stages started on their priors as they fit.
        assert plans[-3:] == [(0.5, 3)] * 3, plans


def test_between_frames_only_what_is_worth_it_and_safe_is_measured():
    # The slot leaves room for a frame arriving as a measurement starts (it is not the whole
    # budget), and measuring ends once every useful stage is kept.
    clock = FakeClock()
    workload = lambda scale: ("1280x720", scale)  # noqa: E731
    options = {"workload": workload, "scales": SCALE_DURATIONS, "max_stage": 3}
    estimator = estimator_for(clock, work=hsm_work)
    assert idle_measurement(estimator, budget_s=0.2, **options) is None, "no rate known: nothing is safe"
    _planned_frame(ScaleStagePlanner(ERRORS, network_ranges=NETWORK_RANGES, clock=clock), estimator, clock, 0.018)
    for _ in range(20):
        estimator.record_error(0.005)  # a 5 ms margin
    # The cheapest answer is Q1, its first call (17 ms, not kept: its prior, 1.5 x 17 ms at the highest):
    # the slot is 200 - 5 - 25.5 ms.
    assert idle_measurement(estimator, budget_s=0.2, **options) == IdleMeasurement(0.25, pytest.approx(0.1695))
    assert idle_measurement(estimator, budget_s=0.020, **options) is None, "a slot of -10.5 ms holds nothing"
    # At 100 ms, Q is measured; H1's prior (4 x 17 ms x 1.5 = 102 ms) does not fit the 78 ms slot.
    # (Each stage twice: a first call is not kept.)
    assert _learn_between_frames(estimator, clock, 0.100) == [(0.25, [1, 2, 3])] * 2
    assert estimator.last_known(workload(0.25), 3) is not None and estimator.last_known(workload(0.5), 1) is None
    assert _learn_between_frames(estimator, clock, 0.100) == [], "once measured, never again"


def test_a_pair_that_cannot_be_an_answer_in_time_is_not_measured():
    # Stage 3 fits the slot by itself (55 ms at the highest, 60 ms slot) but 10 + 55 + 27.5 ms, its
    # lowest plausible answer, overruns 70 ms: what no frame could publish is not measured.
    clock = FakeClock()
    estimator = estimator_for(clock, work=lambda workload, stage: ("cpu", 1.0), prior_band=(0.5, 1.0))
    durations = {1: 0.010, 2: 0.055, 3: 0.055}
    for _ in range(2):
        _run(estimator, clock, None, durations={1: 0.010, 2: 0.055})
    options = {"workload": lambda scale: "640x480", "scales": [1.0], "max_stage": 3}
    assert idle_measurement(estimator, budget_s=0.070, **options) is None
    assert idle_measurement(estimator, budget_s=0.093, **options) == IdleMeasurement(1.0, pytest.approx(0.083))
    assert durations[3] <= 0.083
