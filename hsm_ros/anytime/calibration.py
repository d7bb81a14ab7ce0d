"""The accuracy table of a checkpoint: the expected error of every (input scale, last stage) pair,
measured per search range, that the node's ``scale_policy: auto`` ranks its choices by.

``hsm_bench accuracy --calibrate`` measures it and writes it beside the weights as
``<weights stem>.accuracy.json`` (the shipped weights ship theirs). The table names the SHA-256 of
the weights it was measured for: a table beside other weights is refused, never used. No torch
here, so that the ROS layer and the deadline rule can read it cheaply.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The file name a table takes beside its weights: ``hsm_ros_default.pt`` -> ``hsm_ros_default.accuracy.json``.
TABLE_SUFFIX = ".accuracy.json"
#: The format this module reads and writes.
FORMAT = "hsm_ros accuracy table 1"
#: The metrics a table may rank by (lower is better for each).
METRICS = ("bad2", "bad4", "avgerr")
#: What an answer published after its deadline is worth as a bad-N share (%): every pixel wrong.
LATE_SHARE_ERROR = 100.0
#: What an answer published after the deadline is worth in each metric, to weigh a plan's risk of
#: being late: :data:`LATE_SHARE_ERROR` for a bad-N share; an average error has no worst value
#: (None: the planner ranks by the table's error alone).
LATE_ERRORS: dict[str, float | None] = {"bad2": LATE_SHARE_ERROR, "bad4": LATE_SHARE_ERROR, "avgerr": None}


class AccuracyTableError(ValueError):
    """A file that is not a valid accuracy table, or one measured for other weights."""


def table_path(weights: str | os.PathLike[str]) -> Path:
    """Where the accuracy table of ``weights`` lives: beside it, ``<stem>.accuracy.json``."""
    weights = Path(weights)
    return weights.with_name(weights.stem + TABLE_SUFFIX)


def file_sha256(path: str | os.PathLike[str]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class AccuracyTable:
    """Expected ``metric`` (lower = better) per search range (network input px, as the node's
    ``max_disparity``), input scale and last stage: ``errors[search_range][(scale, stage)]``.

    ``weights_sha256`` ties it to one weights file; ``inputs`` says what it was measured on and
    ``command`` how to measure it again.
    """

    weights_sha256: str
    metric: str
    errors: Mapping[int, Mapping[tuple[float, int], float]]
    inputs: str = ""
    command: str = ""

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise AccuracyTableError(f"metric must be one of {', '.join(METRICS)}, got {self.metric!r}")
        if not self.errors:
            raise AccuracyTableError("an accuracy table needs at least one search range")
        for search_range, entries in self.errors.items():
            if not isinstance(search_range, int) or search_range < 1:
                raise AccuracyTableError(f"search ranges must be positive integers, got {search_range!r}")
            if not entries:
                raise AccuracyTableError(f"search range {search_range} has no entries")
            for (scale, stage), error in entries.items():
                if not 0 < scale <= 1 or stage not in (1, 2, 3) or not math.isfinite(error) or error < 0:
                    raise AccuracyTableError(f"bad entry at search range {search_range}: scale {scale!r}, stage "
                                             f"{stage!r}, {self.metric} {error!r} (need 0 < scale <= 1, stage 1-3, "
                                             "a finite non-negative error)")

    def errors_for(self, max_disparity: float) -> dict[tuple[float, int], float]:
        """The entries of the calibrated search range nearest ``max_disparity`` (by ratio)."""
        nearest = min(self.errors, key=lambda value: (abs(math.log(value / max_disparity)), value))
        return dict(self.errors[nearest])

    def scales_for(self, max_disparity: float, *, input_scale: float) -> list[float]:
        """The input scales ``scale_policy: auto`` may choose at ``input_scale``: the table's at the
        search range nearest ``max_disparity``, at or below ``input_scale``, ascending."""
        return sorted({scale for scale, _ in self.errors_for(max_disparity) if scale <= input_scale})

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "weights_sha256": self.weights_sha256,
            "metric": self.metric,
            "inputs": self.inputs,
            "command": self.command,
            "search_ranges": {
                str(search_range): [{"scale": scale, "stage": stage, self.metric: error}
                                    for (scale, stage), error in sorted(entries.items(), key=lambda item: (
                                        -item[0][0], item[0][1]))]
                for search_range, entries in sorted(self.errors.items())
            },
        }

    @classmethod
    def from_json(cls, document: Any, *, source: str = "accuracy table") -> AccuracyTable:
        """The table in ``document`` (as :meth:`to_json` writes it); AccuracyTableError naming
        ``source`` and the offending field otherwise."""
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            found = document.get("format") if isinstance(document, dict) else type(document).__name__
            raise AccuracyTableError(f"{source}: not an accuracy table (format {found!r}, expected {FORMAT!r})")
        try:
            metric = document["metric"]
            errors = {int(search_range): {(float(entry["scale"]), int(entry["stage"])): float(entry[metric])
                                          for entry in entries}
                      for search_range, entries in document["search_ranges"].items()}
            return cls(weights_sha256=str(document["weights_sha256"]), metric=metric, errors=errors,
                       inputs=str(document.get("inputs", "")), command=str(document.get("command", "")))
        except AccuracyTableError as error:
            raise AccuracyTableError(f"{source}: {error}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise AccuracyTableError(f"{source}: malformed accuracy table ({type(error).__name__}: {error})") from None

    def save(self, path: str | os.PathLike[str]) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, weights: str | os.PathLike[str]) -> AccuracyTable:
        """The table at ``path``, checked against the ``weights`` file it is for."""
        try:
            document = json.loads(Path(path).read_text())
        except json.JSONDecodeError as error:
            raise AccuracyTableError(f"{path}: not JSON ({error})") from None
        table = cls.from_json(document, source=str(path))
        actual = file_sha256(weights)
        if table.weights_sha256 != actual:
            raise AccuracyTableError(
                f"{path} was measured for other weights (SHA-256 {table.weights_sha256[:12]}..., {weights} is "
                f"{actual[:12]}...): measure this checkpoint's with hsm_bench accuracy --calibrate --weights {weights}")
        return table


def find_table(weights: str | os.PathLike[str]) -> AccuracyTable | None:
    """The accuracy table beside ``weights``; None if there is none; AccuracyTableError if the
    file there is broken or belongs to other weights."""
    path = table_path(weights)
    if not path.is_file():
        return None
    return AccuracyTable.load(path, weights=weights)
