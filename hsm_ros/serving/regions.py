"""The server's regions of interest: the sets that came in, matched to frames by stamp
(:class:`RegionStore`), and one frame's refinement inside its deadline (:class:`FrameRegions`,
the controller's :class:`~hsm_ros.anytime.Refinement`)."""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..anytime import RegionOutcome, RegionTask, StageCostEstimator, refine_in_time, reserve_s
from ..inference.geometry import network_max_disparity
from ..inference.matcher import MatchResult
from ..model import STAGES
from ..regions import RefinedRegion, Region, RegionJob, bounding_box, merge, region_jobs, regions_only
from .matchers import Matcher, Workload
from .settings import NodeSettings

#: Region sets kept for matching (a tracker a few frames ahead of the images still finds its frame).
KEPT_SETS = 16
#: Regions of one set that are refined; the rest are left out (and counted).
MAX_REGIONS = 32


@dataclass(frozen=True)
class RegionSet:
    """Regions for the image stamped ``stamp_ns`` (left-image pixels)."""

    stamp_ns: int
    regions: tuple[Region, ...]


class RegionStore:
    """The newest region sets, by stamp. A frame takes the newest set stamped at or before it and
    at most ``valid_s`` older (a tracker publishes at its own rate); a newer set than the frame
    waits for its own frame."""

    def __init__(self) -> None:
        self._sets: deque[RegionSet] = deque(maxlen=KEPT_SETS)

    def add(self, stamp_ns: int, regions: Sequence[Region]) -> None:
        self._sets.append(RegionSet(stamp_ns, tuple(regions)))

    def for_frame(self, stamp_ns: int, *, valid_s: float) -> tuple[RegionSet | None, bool]:
        """(the set for the frame stamped ``stamp_ns`` or None, whether a set was passed over as
        stale: the newest set before the frame is more than ``valid_s`` older)."""
        earlier = [each for each in self._sets if each.stamp_ns <= stamp_ns]
        if not earlier:
            return None, False
        newest = max(earlier, key=lambda each: each.stamp_ns)
        if (stamp_ns - newest.stamp_ns) / 1e9 > valid_s:
            return None, True
        return newest, False

    def __len__(self) -> int:
        return len(self._sets)

    def clear(self) -> None:
        self._sets.clear()


class FrameRegions:
    """One frame's regions refined into its answer (:class:`~hsm_ros.anytime.Refinement`): the
    fine stage at ``roi_scale`` on a crop per region (:func:`~hsm_ros.regions.region_jobs`), each
    started only where it fits the deadline whole (:func:`~hsm_ros.anytime.refine_in_time`).
    ``previous`` is the newest answer's disparity at this size, whose ranges set the time reserved
    before this frame's answer exists. After :meth:`refine`: :attr:`outcome` and :meth:`alone`."""

    def __init__(self, regions: Sequence[Region], *, left: np.ndarray, right: np.ndarray, matcher: Matcher,
                 settings: NodeSettings, estimator: StageCostEstimator, previous: np.ndarray | None,
                 clock: Callable[[], float]) -> None:
        self._regions = list(regions)[:MAX_REGIONS]
        self.left_out = max(0, len(regions) - MAX_REGIONS)
        self._left, self._right = left, right
        self._settings = settings
        self._estimator = estimator
        self._previous = previous
        self._clock = clock
        self._matcher = matcher
        self.outcome: RegionOutcome[RegionJob, MatchResult] | None = None
        self.refined: list[RefinedRegion] = []

    def _jobs(self, answer: np.ndarray | None) -> list[RegionJob]:
        settings = self._settings
        scale = settings.roi_scale
        return region_jobs(self._regions, image_size=self._left.shape[:2], answer=answer,
                           frame_range=settings.max_disparity, margin=settings.roi_margin, order=settings.roi_order,
                           searched=lambda needed: network_max_disparity(needed, scale) / scale)

    def _workload(self, job: RegionJob) -> Workload:
        height, width = job.crop.size
        settings = self._settings
        return Workload(height, width, max_disparity=job.search_range, scale=settings.roi_scale,
                        precision=settings.precision, backend=settings.backend, device=settings.device)

    def reserve_s(self) -> float:
        return reserve_s(self._estimator, [self._workload(job) for job in self._jobs(self._previous)],
                         last_stage=STAGES[-1])

    def refine(self, answer: MatchResult, *, deadline_s: float | None, finish_s: float) -> MatchResult:
        settings = self._settings
        tasks = []
        for job in self._jobs(answer.disparity):
            matcher = self._matcher.with_search(max_disparity=job.search_range, scale=settings.roi_scale,
                                                confidence_threshold=settings.confidence_threshold, warn=False)
            tasks.append(RegionTask(item=job, workload=self._workload(job),
                                    stages=functools.partial(job.stages, matcher, self._left, self._right,
                                                             last_stage=STAGES[-1])))
        self.outcome = refine_in_time(tasks, estimator=self._estimator, deadline_s=deadline_s,
                                      last_stage=STAGES[-1], finish_s=finish_s, clock=self._clock)
        self.refined = [RefinedRegion(job.region, job.crop, job.search_range, result)
                        for job, result in self.outcome.refined]
        return merge(answer, self.refined)

    @property
    def skipped(self) -> int:
        """How many regions were not refined: those that did not fit the deadline (none before
        :meth:`refine`) and those past :data:`MAX_REGIONS`."""
        return self.left_out + (0 if self.outcome is None else len(self.outcome.skipped))

    def describe(self) -> dict[str, str]:
        """``disparity/info``'s region values: how many were refined and skipped, and where."""
        return {"regions refined": str(len(self.refined)), "regions skipped": str(self.skipped),
                "refined regions": "; ".join(f"{each.region.width}x{each.region.height}+{each.region.x}+{each.region.y}"
                                             f" range {each.search_range:.0f} px" for each in self.refined)}

    def alone(self, answer: MatchResult) -> tuple[MatchResult, Region] | None:
        """The refined regions alone at the frame's size and the box around them
        (``disparity/roi``); None where none was refined."""
        window = bounding_box([each.region for each in self.refined])
        return None if window is None else (regions_only(answer, self.refined), window)
