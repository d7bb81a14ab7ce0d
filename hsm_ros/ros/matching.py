"""The node's matchers and what the anytime controller needs from them: a matcher per
(weights, device) loaded once (:class:`NetworkMatcherFactory`), the estimator's workload key and
arithmetic (:func:`workload`, :func:`stage_work`), and ``scale_policy`` for
:class:`~hsm_ros.ros.parameters.NodeSettings` (:func:`scale_policy`)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Hashable, Iterator
from typing import Any, Protocol

import numpy as np

from ..anytime import FINISH, AnytimeController, AutoScale, Work, auto_scale
from ..checkpoint import load_network
from ..matcher import (MatchResult, SearchRangeWarning, SlowBackendWarning, StereoMatcher, default_weights_path,
                       network_max_disparity, stage_flops)
from ..model import HSMNet
from .parameters import NodeSettings


class Matcher(Protocol):
    """What the node uses of a :class:`~hsm_ros.matcher.StereoMatcher`."""

    #: Why the search range is one the weights were not validated at, or None.
    range_warning: str | None
    #: Why the backend and precision are far slower than the default, or None.
    backend_warning: str | None
    #: The precision the network runs in ("fp32", "bf16", "fp16").
    precision: str

    def stages(self, left: np.ndarray, right: np.ndarray, *, channel_order: str,
               max_stage: int) -> Iterator[MatchResult]: ...

    def describe_search(self) -> str: ...

    def with_search(self, *, max_disparity: float, scale: float, confidence_threshold: float) -> Matcher: ...


MatcherFactory = Callable[[NodeSettings], Matcher]
#: ``scale_policy: auto`` over the node's matchers.
NodeAutoScale = AutoScale[Matcher]


class NetworkMatcherFactory:
    """Builds StereoMatchers, loading each (weights, device) network once."""

    def __init__(self) -> None:
        self._networks: dict[tuple[str, str], tuple[HSMNet, dict[str, Any]]] = {}

    def __call__(self, settings: NodeSettings) -> StereoMatcher:
        key = (settings.weights, settings.device)
        loaded = self._networks.get(key)
        if loaded is None:
            loaded = load_network(settings.weights or default_weights_path(), device="cpu")
        network, metadata = loaded
        with warnings.catch_warnings():
            # The node logs matcher.range_warning and matcher.backend_warning itself.
            warnings.simplefilter("ignore", SearchRangeWarning)
            warnings.simplefilter("ignore", SlowBackendWarning)
            matcher = StereoMatcher(
                network=network,
                metadata=metadata,
                device=settings.device,
                max_disparity=settings.max_disparity,
                scale=settings.input_scale,
                confidence_threshold=settings.confidence_threshold,
                precision=settings.precision,
                backend=settings.backend,
            )
        self._networks = {key: loaded}  # keep only the network in use
        return matcher


def workload(size: tuple[int, int], settings: NodeSettings, scale: float) -> tuple[Hashable, ...]:
    """Everything that sets a stage's cost: the estimator keeps its durations per workload,
    ``(height, width, max_disparity, scale, precision, backend, device)``."""
    return (*size, settings.max_disparity, scale, settings.precision, settings.backend, settings.device)


def stage_work(key: Hashable, stage: int | str) -> Work | None:
    """A stage's arithmetic for the estimator's prior: its FLOPs at the :func:`workload` ``key``,
    within the rate class of what runs it (precision, backend, device); None for the finishing work."""
    if stage == FINISH or not isinstance(key, tuple) or isinstance(stage, str):
        return None
    height, width, max_disparity, scale, *runs_on = key
    return tuple(runs_on), stage_flops(height, width, max_disparity=max_disparity, scale=scale)[stage]


def scale_policy(settings: NodeSettings, matcher: Matcher,
                 controller: AnytimeController) -> tuple[NodeAutoScale | None, str | None]:
    """``(AutoScale, None)`` under ``scale_policy: auto``; ``(None, why the node runs input_scale
    fixed)`` where no table serves; ``(None, None)`` under ``fixed``. AccuracyTableError (a
    ValueError) for a table file that is broken or belongs to other weights."""
    if settings.scale_policy != "auto":
        return None, None

    def matcher_at(scale: float) -> Matcher:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SearchRangeWarning)  # the fixed matcher's warning is the one logged
            return matcher.with_search(max_disparity=settings.max_disparity, scale=scale,
                                       confidence_threshold=settings.confidence_threshold)

    return auto_scale(controller, weights=settings.weights or str(default_weights_path()),
                      max_disparity=settings.max_disparity, input_scale=settings.input_scale, matcher_at=matcher_at,
                      network_range=lambda scale: network_max_disparity(settings.max_disparity, scale))
