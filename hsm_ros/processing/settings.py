"""What ``hsm_process`` computes and writes for every frame: one frozen, checked record of plain
values (it travels to worker processes and Ray tasks, and into the manifest)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from typing import Any

from ..inference.backends import check_backend
from ..inference.matcher import MatcherSettings
from ..inference.precision import PRECISIONS


@dataclass(frozen=True, kw_only=True)
class ProcessSettings:
    """The matcher and outputs of a processing run. ``matcher`` is the network that runs (its
    weights, search range, scale, device, precision and backend), up to ``stage`` (no deadline:
    every stage up to it is computed). Every frame gets ``/disparity``
    (the last stage, DisparityImage as hsm_node publishes it); ``stage_topics`` adds
    ``/disparity/stage_<k>`` for every stage computed, ``depth`` ``/depth`` (32FC1 metres) with
    ``/depth/camera_info``, ``confidence`` ``/confidence`` (32FC1 in [0, 1]), ``points``
    ``/points2`` (coloured PointCloud2), ``copy_inputs`` every input message unchanged.
    ``depth_min_disparity`` is hsm_node's: depth and points are invalid below it. ``threads`` is
    the thread count per worker, torch's and the exported runtimes' (None = torch's default for one
    worker; a parallel run shares the cores out)."""

    matcher: MatcherSettings = MatcherSettings()
    stage: int = 3
    stage_topics: bool = False
    depth: bool = True
    confidence: bool = True
    points: bool = False
    copy_inputs: bool = False
    depth_min_disparity: float = 1.0
    threads: int | None = None

    def __post_init__(self) -> None:
        # Checked here, before any worker starts, rather than by each worker's StereoMatcher.
        matcher = self.matcher
        if not matcher.max_disparity > 0:
            raise ValueError(f"max_disparity must be positive (px), got {matcher.max_disparity}")
        if not matcher.scale > 0:
            raise ValueError(f"scale must be positive, got {matcher.scale}")
        if matcher.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {matcher.precision!r}")
        check_backend(matcher.backend, exported=matcher.exported)
        from ..model import STAGES  # torch: whoever builds settings runs the network

        if self.stage not in STAGES[1:]:
            raise ValueError(f"stage must be one of {list(STAGES[1:])}, got {self.stage}")
        if not self.depth_min_disparity >= 0:
            raise ValueError(f"depth_min_disparity must be >= 0 (px), got {self.depth_min_disparity}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")

    def outputs(self) -> dict[str, Any]:
        """What decides a depth bag's content (everything but ``threads``), for the manifest."""
        values = dataclasses.asdict(self)
        del values["threads"]
        return values

    def fingerprint(self) -> str:
        """A short hash of :meth:`outputs`: a finished bag is reused only under equal settings."""
        return hashlib.sha256(json.dumps(self.outputs(), sort_keys=True).encode()).hexdigest()[:16]
