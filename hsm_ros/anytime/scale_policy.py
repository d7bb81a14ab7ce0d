"""``scale_policy: auto``: the planner over a checkpoint's accuracy table and a matcher per input
scale it may choose (:class:`AutoScale`, built by :func:`auto_scale`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Generic, TypeVar

from .calibration import LATE_ERRORS, find_table, table_path
from .controller import AnytimeController
from .planner import ScaleStagePlanner

Matcher = TypeVar("Matcher")


@dataclass(frozen=True)
class AutoScale(Generic[Matcher]):
    """The planner over the accuracy table's entries, a matcher per scale it may choose, the
    table's metric and the table file's path."""

    planner: ScaleStagePlanner
    matchers: Mapping[float, Matcher]
    metric: str
    table: str

    def describe(self) -> str:
        """The policy in words (the node's log and ``/diagnostics``)."""
        return (f"auto: under a deadline, input scales {', '.join(f'{scale:g}' for scale in self.matchers)}"
                f" ranked by {self.table}")


def auto_scale(controller: AnytimeController, *, weights: str, max_disparity: float, input_scale: float,
               matcher_at: Callable[[float], Matcher],
               network_range: Callable[[float], int]) -> tuple[AutoScale[Matcher] | None, str | None]:
    """``(AutoScale, None)`` from the accuracy table beside ``weights``, over its scales at or below
    ``input_scale`` at the search range nearest ``max_disparity`` (``matcher_at(scale)`` builds each
    matcher, ``network_range(scale)`` is the network's search range there); ``(None, why
    input_scale runs fixed)`` where no table serves. AccuracyTableError (a ValueError) for a table
    file that is broken or belongs to other weights."""
    table = find_table(weights)
    fixed = f"scale_policy auto runs input_scale {input_scale:g} fixed"
    if table is None:
        return None, (f"{fixed}: no accuracy table {table_path(weights)} for these weights (measure one with "
                      f"hsm_bench accuracy --calibrate --weights {weights})")
    errors = {pair: error for pair, error in table.errors_for(max_disparity).items() if pair[0] <= input_scale}
    if not errors:
        return None, f"{fixed}: {table_path(weights)} has no scale at or below input_scale {input_scale:g}"
    scales = sorted({scale for scale, _ in errors})
    planner = controller.planner(errors, network_ranges={scale: network_range(scale) for scale in scales},
                                 miss_error=LATE_ERRORS[table.metric])
    return AutoScale(planner, {scale: matcher_at(scale) for scale in scales}, table.metric,
                     str(table_path(weights))), None
