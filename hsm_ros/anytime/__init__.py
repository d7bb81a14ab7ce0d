"""The anytime rule, free of ROS and torch: predict each stage's duration and do not start one
that would end late.

- :class:`AnytimeSettings`: every knob, documented once.
- :class:`StageCostEstimator` (:mod:`.estimator`): what each stage costs, per workload.
- :class:`AnytimeRun` (:mod:`.run`): one run's stages under the stop-or-go rule.
- :class:`ScaleStagePlanner`, :class:`Plan`, :func:`idle_measurement` (:mod:`.planner`): which
  input scale and last stage a deadline allows, and what to measure between frames.
- :class:`AnytimeController` (:mod:`.controller`): one frame end to end (plan, run, fall back,
  refine, observe) and the measuring runs off the critical path.
- :func:`refine_in_time` (:mod:`.regions`): regions of interest after the answer's last stage,
  each started only where it fits the frame's deadline whole.
- :class:`AutoScale`, :func:`auto_scale`, :class:`CalibratedWeights` (:mod:`.scale_policy`) and
  :mod:`.calibration`: a checkpoint's accuracy table that ``scale_policy: auto`` plans by.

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
path, between frames (:func:`idle_measurement`, :meth:`AnytimeController.measure`).

What a first frame gets, with nothing measured: stage 1 (always; under a planner, at the smallest
scale), then each further stage whose prior's highest plausible end, from this frame's measured
previous stage, is before the deadline.
"""

from .calibration import LATE_ERRORS, LATE_SHARE_ERROR, AccuracyTable, AccuracyTableError, find_table, table_path
from .controller import AnytimeController, FrameRecord, Refinement, StagePublisher, StageSource, frame_deadline_s
from .estimator import FINISH, Clock, StageCostEstimator, Work, WorkFunction
from .planner import IdleMeasurement, Plan, ScaleStagePlanner, idle_measurement
from .regions import RegionOutcome, RegionTask, predicted_region_s, refine_in_time, reserve_s
from .run import AnytimeRun, StageResultLike
from .scale_policy import AutoScale, CalibratedWeights, auto_scale
from .settings import AnytimeSettings

__all__ = [
    "FINISH", "LATE_ERRORS", "LATE_SHARE_ERROR", "AccuracyTable", "AccuracyTableError", "AnytimeController",
    "AnytimeRun", "AnytimeSettings", "AutoScale", "CalibratedWeights", "Clock", "FrameRecord", "IdleMeasurement",
    "Plan", "Refinement", "RegionOutcome", "RegionTask", "ScaleStagePlanner", "StageCostEstimator", "StagePublisher", "StageResultLike", "StageSource", "Work",
    "WorkFunction", "auto_scale", "find_table", "frame_deadline_s", "idle_measurement", "predicted_region_s",
    "refine_in_time", "reserve_s", "table_path",
]
