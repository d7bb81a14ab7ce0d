"""Where a region's refinement looks: the region (:class:`Region`), the crop of both views that
covers it (:class:`Crop`, :func:`crop_for`), and the search range it needs (:func:`region_range`).
Pixels are the left image's, at input resolution; no ROS, no torch."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The network's size multiple: a crop is grown to it with image content rather than padding.
CROP_MULTIPLE = 64
#: Context kept around a region on every side, in input pixels (the margin the crop study picks:
#: ``python benchmarks/region_crops.py``, benchmarks/results/region_crops.md).
DEFAULT_MARGIN = 32


@dataclass(frozen=True, kw_only=True)
class Region:
    """A box of the left image to refine: ``x``, ``y`` its top-left pixel, ``width`` x ``height``
    pixels (input resolution). ``max_disparity`` (input px) bounds its search where the caller
    knows it (a tracked object's distance); None: the search follows the frame's answer."""

    x: int
    y: int
    width: int
    height: int
    max_disparity: float | None = None

    def __post_init__(self) -> None:
        if self.x < 0 or self.y < 0 or self.width < 1 or self.height < 1:
            raise ValueError(f"a region needs x, y >= 0 and a positive size, got x {self.x}, y {self.y}, "
                             f"{self.width}x{self.height}")
        if self.max_disparity is not None and not self.max_disparity > 0:
            raise ValueError(f"a region's max_disparity must be positive, got {self.max_disparity}")

    def clipped(self, width: int, height: int) -> Region | None:
        """The part of the region inside a ``width`` x ``height`` image (None if none)."""
        x1, y1 = min(width, self.x + self.width), min(height, self.y + self.height)
        if x1 <= self.x or y1 <= self.y:
            return None
        return Region(x=self.x, y=self.y, width=x1 - self.x, height=y1 - self.y, max_disparity=self.max_disparity)

    @property
    def pixels(self) -> tuple[slice, slice]:
        """(rows, columns) of the region in the image."""
        return slice(self.y, self.y + self.height), slice(self.x, self.x + self.width)


@dataclass(frozen=True)
class Crop:
    """The window of both views that a region is matched in: columns ``x0:x1``, rows ``y0:y1`` of
    the image; ``region`` is where the region lies inside it (crop pixels)."""

    x0: int
    y0: int
    x1: int
    y1: int
    region: Region

    @property
    def pixels(self) -> tuple[slice, slice]:
        """(rows, columns) of the crop in the image."""
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the crop."""
        return self.y1 - self.y0, self.x1 - self.x0


def _grown(low: int, high: int, extent: int, *, before: int, after: int) -> tuple[int, int]:
    """``[low - before, high + after)`` within ``[0, extent)``, then grown (to the right or down,
    else the other way) to a multiple of :data:`CROP_MULTIPLE` where the image allows: the network
    pads to that multiple anyway, so image content fills it instead of zeros."""
    start, stop = max(0, low - before), min(extent, high + after)
    wanted = min(extent, CROP_MULTIPLE * math.ceil((stop - start) / CROP_MULTIPLE))
    stop = min(extent, start + wanted)
    start = max(0, stop - wanted)
    return start, stop


def crop_for(region: Region, *, image_size: tuple[int, int], search_range: float, margin: int) -> Crop:
    """The crop that covers ``region`` of an image of ``image_size`` (H, W) for a search of
    ``search_range`` input px: ``margin`` px of context on every side, and the search range to
    the region's left as well (a left pixel at column u matches the right view at u - d, and
    both views are cropped alike, so the right view must reach ``search_range`` px further left).
    Clipped to the image; a region outside it is a ValueError."""
    height, width = image_size
    inside = region.clipped(width, height)
    if inside is None:
        raise ValueError(f"region x {region.x}, y {region.y}, {region.width}x{region.height} lies outside the "
                         f"{width}x{height} image")
    if margin < 0 or not search_range > 0:
        raise ValueError(f"margin must be >= 0 and search_range positive, got {margin} and {search_range}")
    x0, x1 = _grown(inside.x, inside.x + inside.width, width, before=margin + math.ceil(search_range), after=margin)
    y0, y1 = _grown(inside.y, inside.y + inside.height, height, before=margin, after=margin)
    local = Region(x=inside.x - x0, y=inside.y - y0, width=inside.width, height=inside.height,
                   max_disparity=inside.max_disparity)
    return Crop(x0, y0, x1, y1, local)


def region_range(region: Region, answer: np.ndarray | None, *, frame_range: float, headroom: float = 1.25,
                 slack: float = 16.0) -> float:
    """The search range (input px) a region needs: its own ``max_disparity`` where given; else
    the frame's answer ``answer`` (H, W; ``inf`` where rejected) inside the region, its 99th
    percentile times ``headroom`` plus ``slack`` px (a far object has small disparities, which is
    where a region pays); never more than ``frame_range``, the frame's searched range. Without an
    answer, or with no valid pixel in the region, the frame's range."""
    if region.max_disparity is not None:
        return min(region.max_disparity, frame_range)
    if answer is None:
        return frame_range
    values = answer[region.pixels]
    values = values[np.isfinite(values)]
    if values.size == 0:
        return frame_range
    return float(min(frame_range, np.percentile(values, 99) * headroom + slack))
