"""The frame's regions as refinement jobs, in the order they are tried (:class:`RegionJob`,
:func:`region_jobs`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..choices import ChannelOrder
from ..model.layout import MatchResult
from .geometry import Crop, Region, crop_for, region_range

#: The orders a frame's regions are tried in: "disparity", the smallest search range first (the
#: farthest objects, which only the fine stage at full resolution resolves, and the cheapest
#: crops); "given", as the regions came.
ORDERS = ("disparity", "given")


class StageMatcher(Protocol):
    """What a region job needs of a :class:`~hsm_ros.inference.matcher.StereoMatcher`."""

    def stages(self, left: np.ndarray, right: np.ndarray, *, channel_order: ChannelOrder,
               max_stage: int) -> Iterator[MatchResult]: ...


@dataclass(frozen=True)
class RegionJob:
    """One region to refine: where it is (``region``, image pixels), the crop of both views it is
    matched in and the search range it needs (input px; the matcher may search further, and the
    crop covers what it searches)."""

    region: Region
    crop: Crop
    search_range: float

    def stages(self, matcher: StageMatcher, left: np.ndarray, right: np.ndarray, *,
               last_stage: int) -> Iterator[MatchResult]:
        """The crop's stages 1 .. ``last_stage`` by ``matcher`` (one searching ``search_range``
        at the refinement's scale) on uint8 RGB views ``left``, ``right`` (H, W, 3)."""
        rows, columns = self.crop.pixels
        return matcher.stages(np.ascontiguousarray(left[rows, columns]), np.ascontiguousarray(right[rows, columns]),
                              channel_order="rgb", max_stage=last_stage)


def region_jobs(regions: Sequence[Region], *, image_size: tuple[int, int], answer: np.ndarray | None,
                frame_range: float, margin: int, order: str,
                searched: Callable[[float], float] = float) -> list[RegionJob]:
    """A job per region inside an ``image_size`` (H, W) image, in ``order`` (:data:`ORDERS`);
    regions wholly outside the image are left out. ``answer``: the frame's disparity the search
    ranges follow (:func:`region_range`); ``searched(range)``: what the matcher searches for a
    range (input px; the network rounds it up: 128 at least at input scale 1). The crop reaches
    that far left of the region: a search past the crop's content finds the zeros there, not the
    match (a weakly textured far object matched 70 px off with a crop that covered 37 px)."""
    if order not in ORDERS:
        raise ValueError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
    height, width = image_size
    jobs = []
    for region in regions:
        inside = region.clipped(width, height)
        if inside is None:
            continue
        search_range = region_range(inside, answer, frame_range=frame_range)
        jobs.append(RegionJob(inside, crop_for(inside, image_size=image_size, search_range=searched(search_range),
                                               margin=margin), search_range))
    if order == "disparity":
        jobs.sort(key=lambda job: job.search_range)  # stable: equal ranges keep the order given
    return jobs
