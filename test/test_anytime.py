"""The anytime controller end to end on a fake clock: fake stage iterators per input scale, a
recording publisher, no ROS (this module must not import rclpy)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from anytime_harness import FakeClock, Publisher, Stage

from hsm_ros.anytime import (
    LATE_ERRORS,
    LATE_SHARE_ERROR,
    AccuracyTable,
    AnytimeController,
    AnytimeSettings,
    IdleMeasurement,
    StageCostEstimator,
    auto_scale,
    frame_deadline_s,
    table_path,
)
from hsm_ros.anytime.calibration import file_sha256, find_table

#: Per input scale, each stage's duration (s): F1 alone is 160 ms, H3 90 ms, Q3 30 ms.
DURATIONS = {1.0: {1: 0.16, 2: 0.20, 3: 0.40}, 0.5: {1: 0.02, 2: 0.02, 3: 0.05}, 0.25: {1: 0.01, 2: 0.01, 3: 0.01}}
ERRORS = {(1.0, 1): 63.0, (1.0, 2): 12.9, (1.0, 3): 5.6, (0.5, 1): 78.0, (0.5, 2): 34.8, (0.5, 3): 16.1,
          (0.25, 1): 85.6, (0.25, 2): 67.6, (0.25, 3): 44.5}
RANGES = {1.0: 256, 0.5: 128, 0.25: 128}


class Stages:
    """A stage source: stage k at a scale takes ``durations[scale][k]`` on the fake clock;
    ``computed`` lists every (scale, stage) produced."""

    def __init__(self, clock: FakeClock, durations=DURATIONS) -> None:
        self.clock, self.durations, self.computed = clock, durations, []

    def __call__(self, scale: float, last_stage: int):
        for stage in range(1, last_stage + 1):
            self.clock.now += self.durations[scale][stage]
            self.computed.append((scale, stage))
            yield Stage(stage)


def workload(scale: float) -> tuple[str, float]:
    return "640x480", scale


def work(key, stage):
    """The prior's arithmetic: in proportion to the fake durations, one rate class."""
    return None if stage == "finish" else ("cpu", DURATIONS[key[1]][stage])


def _controller(clock: FakeClock, **knobs) -> AnytimeController:
    estimator = StageCostEstimator(settings=AnytimeSettings(**knobs), work=work, clock=clock)
    return AnytimeController(estimator, clock=clock)


def _frame(controller, clock, stages, *, budget_s, planner=None, scale=1.0, max_stage=3, publisher=None, **options):
    publisher = publisher or Publisher(clock)
    record = controller.run_frame(stages, workload=workload, scale=scale, max_stage=max_stage, planner=planner,
                                  deadline_s=None if budget_s is None else clock.now + budget_s,
                                  publisher=publisher, **options)
    return record, publisher


def _measure_all(controller, clock, stages, scales=DURATIONS):
    """Two unconstrained frames per scale: every stage measured (a first call is not kept)."""
    for scale in scales:
        for _ in range(2):
            _frame(controller, clock, stages, budget_s=None, scale=scale)


def _planner(controller):
    return controller.planner(ERRORS, network_ranges=RANGES, miss_error=LATE_SHARE_ERROR)


def test_the_anytime_package_imports_neither_ros_nor_torch():
    code = "import sys, hsm_ros.anytime; print(sorted({'rclpy', 'torch'} & set(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.strip() == "[]"


def test_without_a_deadline_every_stage_is_published_in_order_and_the_last_is_the_answer():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    record, publisher = _frame(controller, clock, stages, budget_s=None, planner=_planner(controller))
    assert publisher.published == [(1, False), (2, False), (3, True)]
    assert publisher.followed == [1, 2, 3], "each published stage is followed up"
    assert (record.answer.stage, record.scale, record.plan, record.skipped_stage) == (3, 1.0, None, None)
    assert record.computed == record.published == ((1.0, 1), (1.0, 2), (1.0, 3))
    assert record.stage_s == pytest.approx({1: 0.16, 2: 0.36, 3: 0.76}) and record.published_s == pytest.approx(0.76)
    assert not record.missed_deadline


def test_the_frame_stops_after_the_last_stage_that_fits():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    _measure_all(controller, clock, stages, scales=[1.0])
    stages.computed.clear()
    record, publisher = _frame(controller, clock, stages, budget_s=0.40)  # 160 + 200 fit, + 400 would not
    assert stages.computed == [(1.0, 1), (1.0, 2)], "stage 3 was started"
    assert publisher.published == [(1, False), (2, True)]
    assert (record.answer.stage, record.skipped_stage, record.missed_deadline) == (2, 3, False)


def test_a_frame_with_no_stage_in_time_still_answers_with_stage_one_and_counts_a_miss():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    _measure_all(controller, clock, stages, scales=[1.0])
    record, publisher = _frame(controller, clock, stages, budget_s=0.05)
    assert publisher.published == [(1, True)]
    assert (record.answer.stage, record.skipped_stage, record.missed_deadline) == (1, 2, True)


def test_the_answers_publishing_counts_against_the_deadline():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    _measure_all(controller, clock, stages, scales=[1.0])
    record, _ = _frame(controller, clock, stages, budget_s=0.40, max_stage=2, publisher=Publisher(clock, 0.05))
    assert record.answer.stage == 2 and record.missed_deadline, "360 ms of stages and 50 ms publishing end at 410"


def test_a_planned_frame_runs_the_best_pair_that_fits_and_teaches_the_planner():
    clock = FakeClock()
    controller = _controller(clock, outcome_min_samples=1)
    stages = Stages(clock)
    _measure_all(controller, clock, stages)
    planner = _planner(controller)
    stages.computed.clear()
    record, publisher = _frame(controller, clock, stages, budget_s=0.15, planner=planner)
    assert (record.plan.scale, record.plan.last_stage, record.scale) == (0.5, 3, 0.5)
    assert stages.computed == [(0.5, 1), (0.5, 2), (0.5, 3)] and publisher.published[-1] == (3, True)
    assert not record.missed_deadline and not record.given_up
    assert planner.outcomes == 1, "the answer's outcome was not observed"


def test_without_a_deadline_a_planner_is_not_asked_and_the_given_scale_runs():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    record, _ = _frame(controller, clock, stages, budget_s=None, planner=_planner(controller), scale=0.5)
    assert (record.plan, record.scale, record.answer.stage) == (None, 0.5, 3)


def test_a_probe_that_stops_short_gives_way_to_the_best_plan_for_the_time_left():
    # F's measurements are stale: the planner probes F3; F1 runs, F2 does not fit, and the 140 ms
    # left still fit H3, which the frame publishes (F1 is never published).
    clock = FakeClock()
    controller = _controller(clock, probe_every=1)
    stages = Stages(clock)
    _measure_all(controller, clock, stages, scales=[1.0])
    clock.now += 60.0  # F's measurements stale
    _measure_all(controller, clock, stages, scales=[0.5, 0.25])
    stages.computed.clear()
    record, publisher = _frame(controller, clock, stages, budget_s=0.30, planner=_planner(controller))
    [probe] = record.given_up
    assert (probe.scale, probe.last_stage, probe.probe) == (1.0, 3, True)
    assert (record.plan.scale, record.plan.last_stage, record.plan.fallback) == (0.5, 3, True)
    assert record.computed == ((1.0, 1), (0.5, 1), (0.5, 2), (0.5, 3)) == tuple(stages.computed)
    assert record.published == ((0.5, 1), (0.5, 2), (0.5, 3)), "the given-up run's stage was published"
    assert publisher.published == [(1, False), (2, False), (3, True)] and not record.missed_deadline


def test_unmeasured_scales_are_measured_between_frames_within_a_safe_slot():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    assert controller.idle_measurement(workload=workload, scales=DURATIONS, budget_s=0.15, max_stage=3) is None, \
        "with nothing known, no slot is safe"
    _frame(controller, clock, stages, budget_s=None, scale=0.25)
    measured = []
    while (measurement := controller.idle_measurement(workload=workload, scales=DURATIONS, budget_s=0.15,
                                                      max_stage=3)) is not None:
        stages.computed.clear()
        controller.measure(stages, workload=workload, measurement=measurement, max_stage=3)
        assert all(DURATIONS[scale][stage] <= measurement.slot_s for scale, stage in stages.computed)
        measured.append(measurement.scale)
        assert len(measured) < 10, measured
    # Q's first calls ran in the frame; H's stages (their priors fit the slot) twice, the first not
    # kept; F1's prior (16 x Q1 x 1.5) does not fit the slot: never measured.
    assert measured == [0.25, 0.5, 0.5], measured
    assert controller.estimator.last_known(workload(1.0), 1) is None
    assert controller.estimator.last_known(workload(0.25), 3) is not None


def test_a_measurement_ends_after_the_stage_in_flight_when_told_to_stop():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    _frame(controller, clock, stages, budget_s=None, scale=0.25)  # sets the priors' rate
    stages.computed.clear()
    controller.measure(stages, workload=workload, measurement=IdleMeasurement(0.5, 1.0), max_stage=3,
                       stop=lambda: len(stages.computed) >= 1)
    assert stages.computed == [(0.5, 1)]


def test_a_cancelled_frame_publishes_nothing_more_and_has_no_record():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    record, publisher = _frame(controller, clock, stages, budget_s=None, cancelled=lambda: len(stages.computed) >= 2)
    assert record is None and publisher.published == [(1, False)] and stages.computed == [(1.0, 1), (1.0, 2)]


def test_stages_that_end_before_the_last_stage_are_an_error_naming_them():
    clock = FakeClock()
    controller = _controller(clock)
    short = Stages(clock)
    with pytest.raises(RuntimeError, match=r"input scale 1 ended after \(scale, stage\) \[\(1.0, 2\)\], before stage 3"):
        controller.run_frame(lambda scale, last: short(scale, 2), workload=workload, scale=1.0, deadline_s=None,
                             max_stage=3, publisher=Publisher(clock))


def test_a_warm_up_measures_every_stage_and_stops_runs_past_its_limit():
    clock = FakeClock()
    controller = _controller(clock)
    stages = Stages(clock)
    controller.warm_up(stages, workload=workload, scale=1.0, max_stage=3, runs=3, limit_s=0.30)
    assert stages.computed == [(1.0, 1), (1.0, 2)] * 3, "stage 2 ends at 360 ms, past 300: no run goes further"
    assert controller.estimator.predict(workload(1.0), 2) == pytest.approx(0.20)


def test_after_a_warm_up_run_stops_early_the_later_runs_stop_there_too():
    # The first run's stage 1 (first-call set-up) alone overruns the limit; the later ones are fast.
    clock = FakeClock()
    controller = _controller(clock)
    first, later = Stages(clock, {1.0: {**DURATIONS[1.0], 1: 0.35}}), Stages(clock)
    sources = iter([first, later, later])
    controller.warm_up(lambda scale, last: next(sources)(scale, last), workload=workload, scale=1.0, max_stage=3,
                       runs=3, limit_s=0.30)
    assert first.computed == [(1.0, 1)] and later.computed == [(1.0, 1)] * 2


@pytest.mark.parametrize(("reference", "expected"), [("arrival", 10.15), ("stamp", 11.15 - 0.4)])
def test_the_deadline_counts_from_arrival_or_from_the_stamp(reference, expected):
    assert frame_deadline_s(budget_ms=150.0, reference=reference, arrival_s=10.0, stamp_age_s=0.4,
                            now_s=11.0) == pytest.approx(expected)
    assert frame_deadline_s(budget_ms=0.0, reference=reference, arrival_s=10.0, stamp_age_s=0.4, now_s=11.0) is None
    with pytest.raises(ValueError, match="reference must be 'arrival' or 'stamp', got 'soon'"):
        frame_deadline_s(budget_ms=1.0, reference="soon", arrival_s=0.0, stamp_age_s=0.0, now_s=0.0)


@dataclass(frozen=True)
class FileWeights:
    """Weights known by their file alone, without torch: what auto_scale reads of weights."""

    path: Path | None

    @property
    def table_path(self) -> Path | None:
        return None if self.path is None else table_path(self.path)

    @property
    def accuracy_table(self) -> AccuracyTable | None:
        return None if self.path is None else find_table(self.path)


def test_auto_scale_plans_over_the_table_scales_up_to_input_scale(tmp_path):
    weights = tmp_path / "rig.pt"
    weights.write_bytes(b"stand-in weights")
    AccuracyTable(weights_sha256=file_sha256(weights), metric="bad4", errors={256: ERRORS}).save(table_path(weights))
    controller = _controller(FakeClock())
    options = {"max_disparity": 256, "matcher_at": lambda scale: f"matcher {scale:g}",
               "network_range": lambda scale: RANGES[scale]}
    auto, why = auto_scale(controller, weights=FileWeights(weights), input_scale=0.5, **options)
    assert why is None and dict(auto.matchers) == {0.25: "matcher 0.25", 0.5: "matcher 0.5"}
    assert auto.planner.miss_error == LATE_ERRORS["bad4"] == LATE_SHARE_ERROR and auto.metric == "bad4"
    assert auto.describe() == f"auto: under a deadline, input scales 0.25, 0.5 ranked by {table_path(weights)}"
    auto, why = auto_scale(controller, weights=FileWeights(weights), input_scale=0.2, **options)
    assert auto is None and "has no scale at or below input_scale 0.2" in why
    other = tmp_path / "other.pt"
    auto, why = auto_scale(controller, weights=FileWeights(other), input_scale=1.0, **options)
    assert auto is None and f"no accuracy table {table_path(other)}" in why
    assert f"hsm_bench accuracy --calibrate --weights {other})" in why
    auto, why = auto_scale(controller, weights=FileWeights(None), input_scale=1.0, **options)
    assert auto is None and "runs input_scale 1 fixed: these weights have no file" in why


def test_a_stage_one_measured_at_zero_seconds_is_known_and_lets_a_probe_run():
    # F's stages measured long ago at 0, 0 and 10 s: F2 is the plan that fits, and F3, better,
    # is due a probe, its stage 1 (0 s) fitting the budget.
    clock = FakeClock()
    controller = _controller(clock, warmup_samples=0, probe_every=1)
    for stage, duration in ((1, 0.0), (2, 0.0), (3, 10.0), ("finish", 0.0)):
        controller.estimator.record(workload(1.0), stage, duration)
    clock.now += 60.0
    plan = _planner(controller).plan(controller.estimator, workload=workload, budget_s=0.1, max_stage=3)
    assert (plan.scale, plan.last_stage, plan.probe) == (1.0, 3, True)
