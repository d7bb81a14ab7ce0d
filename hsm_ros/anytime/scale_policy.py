"""``scale_policy: auto``: the planner over a checkpoint's accuracy table and a matcher per input
scale it may choose (:class:`AutoScale`, built by :func:`auto_scale`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, Protocol, TypeVar

from .calibration import LATE_ERRORS, AccuracyTable
from .controller import AnytimeController
from .planner import ScaleStagePlanner

Matcher = TypeVar("Matcher")


class CalibratedWeights(Protocol):
    """What :func:`auto_scale` reads of a set of weights (:class:`hsm_ros.inference.checkpoint.Weights` has it)."""

    @property
    def path(self) -> Path | None:
        """The weights file; None for weights without one."""

    @property
    def table_path(self) -> Path | None:
        """Where the file's accuracy table lives (it may not exist); None without a file."""

    @property
    def accuracy_table(self) -> AccuracyTable | None:
        """The table there; None where there is none; AccuracyTableError for a broken one or one
        measured for other weights."""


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


def auto_scale(controller: AnytimeController, *, weights: CalibratedWeights, max_disparity: float,
               input_scale: float, matcher_at: Callable[[float], Matcher],
               network_range: Callable[[float], int]) -> tuple[AutoScale[Matcher] | None, str | None]:
    """``(AutoScale, None)`` from the accuracy table of ``weights``, over its scales at or below
    ``input_scale`` at the search range nearest ``max_disparity`` (``matcher_at(scale)`` builds each
    matcher, ``network_range(scale)`` is the network's search range there); ``(None, why
    input_scale runs fixed)`` where no table serves. AccuracyTableError (a ValueError) for a table
    file that is broken or belongs to other weights."""
    fixed = f"scale_policy auto runs input_scale {input_scale:g} fixed"
    path = weights.table_path
    if path is None:
        return None, f"{fixed}: these weights have no file to find an accuracy table beside"
    table = weights.accuracy_table
    if table is None:
        return None, (f"{fixed}: no accuracy table {path} for these weights (measure one with "
                      f"hsm_bench accuracy --calibrate --weights {weights.path})")
    scales = table.scales_for(max_disparity, input_scale=input_scale)
    if not scales:
        return None, f"{fixed}: {path} has no scale at or below input_scale {input_scale:g}"
    errors = {pair: error for pair, error in table.errors_for(max_disparity).items() if pair[0] in scales}
    planner = controller.planner(errors, network_ranges={scale: network_range(scale) for scale in scales},
                                 miss_error=LATE_ERRORS[table.metric])
    return AutoScale(planner, {scale: matcher_at(scale) for scale in scales}, table.metric, str(path)), None
