"""Regions of interest refined at full resolution (the paper's far car), free of ROS and torch:

- :mod:`.geometry`: a region of the left image (:class:`Region`), the crop of both views that
  covers it with the search range to its left and a margin of context (:func:`crop_for`), and the
  search range it needs from the frame's answer (:func:`region_range`).
- :mod:`.jobs`: the frame's regions as jobs in the order they are tried (:func:`region_jobs`).
- :mod:`.merge`: a refined region (:class:`RefinedRegion`) pasted into the frame's answer
  (:func:`merge`) or alone (:func:`regions_only`).

When a job runs inside the frame's deadline is the anytime rule's
(:func:`hsm_ros.anytime.refine_in_time`).
"""

from .geometry import CROP_MULTIPLE, DEFAULT_MARGIN, Crop, Region, crop_for, region_range
from .jobs import ORDERS, RegionJob, region_jobs
from .merge import RefinedRegion, bounding_box, merge, regions_only

__all__ = [
    "CROP_MULTIPLE", "DEFAULT_MARGIN", "ORDERS", "Crop", "RefinedRegion", "Region", "RegionJob", "bounding_box",
    "crop_for", "merge", "region_jobs", "region_range", "regions_only",
]
