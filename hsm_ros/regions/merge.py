"""A region's refined answer and how it joins the frame's (:class:`RefinedRegion`,
:func:`merge`, :func:`regions_only`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..model.layout import MatchResult
from .geometry import Crop, Region


@dataclass(frozen=True)
class RefinedRegion:
    """A region (image pixels) with its refinement: ``result`` is the crop's final stage
    (:class:`MatchResult` at the crop's size, input pixel units), matched in ``crop`` with a
    search range of ``search_range`` input px."""

    region: Region
    crop: Crop
    search_range: float
    result: MatchResult

    def region_values(self) -> tuple[np.ndarray, np.ndarray]:
        """The refined (disparity, entropy) over the region's pixels."""
        rows, columns = self.crop.region.pixels
        return self.result.disparity[rows, columns], self.result.entropy[rows, columns]


def _pasted(base: MatchResult, refined: Sequence[RefinedRegion], disparity: np.ndarray,
            entropy: np.ndarray) -> MatchResult:
    for each in refined:
        rows, columns = each.region.pixels
        disparity[rows, columns], entropy[rows, columns] = each.region_values()
    return dataclasses.replace(base, disparity=disparity, entropy=entropy)


def merge(answer: MatchResult, refined: Sequence[RefinedRegion]) -> MatchResult:
    """The frame's ``answer`` with each refined region's pixels replaced by its refinement (later
    regions over earlier ones where they overlap); the answer itself is left as it was. Its
    stage, scale and bin spacing stay the whole frame's: they describe the pixels outside the
    regions."""
    if not refined:
        return answer
    return _pasted(answer, refined, answer.disparity.copy(), answer.entropy.copy())


def regions_only(answer: MatchResult, refined: Sequence[RefinedRegion]) -> MatchResult:
    """The refined regions alone at the frame's size (``disparity/roi``): their pixels as
    :func:`merge` has them, every other pixel ``inf`` (invalid) with an entropy of ``inf``."""
    return _pasted(answer, refined, np.full_like(answer.disparity, np.inf), np.full_like(answer.entropy, np.inf))


def bounding_box(regions: Sequence[Region]) -> Region | None:
    """The smallest box that holds every region (None for none): ``disparity/roi``'s valid window."""
    if not regions:
        return None
    x0, y0 = min(each.x for each in regions), min(each.y for each in regions)
    x1 = max(each.x + each.width for each in regions)
    y1 = max(each.y + each.height for each in regions)
    return Region(x=x0, y=y0, width=x1 - x0, height=y1 - y0)
