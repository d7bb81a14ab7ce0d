"""The server's matchers and what the anytime controller needs from them: a matcher per
weights file read once (:class:`NetworkMatcherFactory`), the estimator's workload key and
arithmetic (:class:`Workload`, :func:`stage_work`), the matchers by input scale
(:func:`matchers_by_scale`) and ``scale_policy`` for
:class:`~hsm_ros.serving.settings.NodeSettings` (:func:`scale_policy`)."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Hashable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..anytime import FINISH, AnytimeController, AutoScale, CalibratedWeights, Work, auto_scale
from ..choices import ChannelOrder
from ..inference.backends import installed
from ..inference.checkpoint import Weights
from ..inference.geometry import network_max_disparity, stage_flops
from ..inference.matcher import MatchResult, StereoMatcher
from .settings import NodeSettings


class Matcher(Protocol):
    """What the node uses of a :class:`~hsm_ros.inference.matcher.StereoMatcher`."""

    #: Why the search range is one the weights were not validated at, or None.
    range_warning: str | None
    #: Why the backend and precision are far slower than the default, or None.
    backend_warning: str | None
    #: The precision the network runs in ("fp32", "bf16", "fp16").
    precision: str
    #: What runs the network ("auto" resolved).
    backend: str
    #: What ``backend: auto`` picked and why, one line (None: another backend was asked for).
    backend_choice: str | None
    #: The image size (H, W) the network must be warmed up on (exported stages), or None: any.
    warm_up_size: tuple[int, int] | None

    @property
    def weights(self) -> CalibratedWeights:
        """The weights the network runs with: ``scale_policy: auto`` reads their accuracy table."""

    def stages(self, left: np.ndarray, right: np.ndarray, *, channel_order: ChannelOrder,
               max_stage: int) -> Iterator[MatchResult]: ...

    def describe_search(self) -> str: ...

    def with_search(self, *, max_disparity: float, scale: float, confidence_threshold: float,
                    warn: bool = True) -> Matcher: ...


MatcherFactory = Callable[[NodeSettings], Matcher]
#: ``scale_policy: auto`` over the node's matchers.
NodeAutoScale = AutoScale[Matcher]


class NetworkMatcherFactory:
    """Builds StereoMatchers, reading each weights file once (and its accuracy table with it);
    the exported backends read what they need of the weights from the export (no torch)."""

    def __init__(self) -> None:
        self._weights: dict[str, Weights] = {}

    def __call__(self, settings: NodeSettings) -> StereoMatcher:
        # warn=False: the node logs range_warning and backend_warning itself.
        matcher = settings.matcher_settings().build(weights=self._weights.get(settings.weights))
        # Keep only the weights in use (none where the matcher runs exported stages).
        self._weights = {settings.weights: matcher.weights} if isinstance(matcher.weights, Weights) else {}
        return matcher


def import_backend(settings: NodeSettings) -> None:
    """Import torch's network modules now where the matcher ``settings`` build may run torch
    (:meth:`~hsm_ros.inference.matcher.MatcherSettings.runs_torch`: ``backend: auto`` measuring the
    torch backends beside the exported ones counts), so that the calling thread (the main one,
    where Ctrl-C interrupts an import; the worker's cannot be) pays for them, not the worker that
    builds the matcher. Nothing where the exported stages run alone: their start skips torch."""
    if installed("torch") and settings.matcher_settings().runs_torch():
        importlib.import_module("hsm_ros.model.inference")


@dataclass(frozen=True)
class Workload:
    """Everything that sets a stage's cost: the estimator keeps its durations per workload."""

    height: int
    width: int
    max_disparity: float
    scale: float
    precision: str
    backend: str
    device: str

    @property
    def runs_on(self) -> tuple[str, str, str]:
        """The rate class of what runs it: stages on the same one share a FLOP rate."""
        return self.precision, self.backend, self.device


def workload(size: tuple[int, int], settings: NodeSettings, scale: float) -> Workload:
    """The workload of a ``size`` (H, W) pair at ``scale`` under ``settings``."""
    return Workload(*size, max_disparity=settings.max_disparity, scale=scale, precision=settings.precision,
                    backend=settings.backend, device=settings.device)


def stage_work(key: Hashable, stage: int | str) -> Work | None:
    """A stage's arithmetic for the estimator's prior: its FLOPs at the :class:`Workload` ``key``,
    within the rate class of what runs it; None for the finishing work."""
    if stage == FINISH or not isinstance(key, Workload) or isinstance(stage, str):
        return None
    return key.runs_on, stage_flops(key.height, key.width, max_disparity=key.max_disparity, scale=key.scale)[stage]


def matchers_by_scale(settings: NodeSettings, matcher: Matcher, auto: NodeAutoScale | None) -> dict[float, Matcher]:
    """The matcher of each input scale the node may run: every scale of ``scale_policy: auto``,
    else ``input_scale``'s alone."""
    return dict(auto.matchers) if auto is not None else {settings.input_scale: matcher}


def scale_policy(settings: NodeSettings, matcher: Matcher,
                 controller: AnytimeController) -> tuple[NodeAutoScale | None, str | None]:
    """``(AutoScale, None)`` under ``scale_policy: auto``; ``(None, why the node runs input_scale
    fixed)`` where no table serves; ``(None, None)`` under ``fixed``. AccuracyTableError (a
    ValueError) for a table file that is broken or belongs to other weights."""
    if settings.scale_policy != "auto":
        return None, None

    def matcher_at(scale: float) -> Matcher:
        # The fixed matcher's range_warning is the one logged.
        return matcher.with_search(max_disparity=settings.max_disparity, scale=scale,
                                   confidence_threshold=settings.confidence_threshold, warn=False)

    return auto_scale(controller, weights=matcher.weights,
                      max_disparity=settings.max_disparity, input_scale=settings.input_scale, matcher_at=matcher_at,
                      network_range=lambda scale: network_max_disparity(settings.max_disparity, scale))
