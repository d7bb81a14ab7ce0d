"""The node's parameters: one table of names, defaults, ranges and descriptions, and the
validated settings snapshot built from them (no rclpy here, so it is testable on its own)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..matcher import DEFAULT_MAX_DISPARITY


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter: ``minimum``/``maximum`` become the descriptor's range, ``choices`` are
    checked by the node; ``read_only`` ones are fixed at start-up (e.g. QoS)."""

    name: str
    default: Any
    description: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False


QOS_CHOICES = ("best_effort", "reliable")

PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("deadline_ms", 0.0, "Latency budget per frame in ms; 0 = no deadline. A stage predicted to "
                  "end after it is not started; stage 1 always runs.", 0.0, 60_000.0),
    ParameterSpec("deadline_reference", "arrival", "Where the budget starts: 'arrival' (when the pair is "
                  "complete at the node) or 'stamp' (the images' header stamp, on the node's clock).",
                  choices=("arrival", "stamp")),
    ParameterSpec("max_disparity", DEFAULT_MAX_DISPARITY, "Search range in input pixels (rounded up as the published code does: "
                  "scaled, to a multiple of 64, at least 128).", 1, 4096),
    ParameterSpec("input_scale", 1.0, "Scale the images by this before matching (paper: 1 = F, 0.5 = H, "
                  "0.25 = Q); disparities are always published at full resolution.", 0.05, 1.0),
    ParameterSpec("max_stage", 3, "Finest stage to compute: 1 (1/32 volume), 2 (1/16) or 3 (1/8).", 1, 3),
    ParameterSpec("entropy_threshold", -1.0, "Pixels whose disparity distribution has a higher entropy (nats) "
                  "are published as invalid; negative = keep every pixel.", -1.0, 10.0),
    ParameterSpec("device", "cpu", "Torch device: 'cpu', 'cuda' or 'cuda:N'. Changing it at runtime reloads "
                  "the network on the new device before the next frame, or is refused with the reason."),
    ParameterSpec("weights", "", "Checkpoint file (published HSM .tar or hsm_train output); empty = the "
                  "weights shipped with hsm_ros. A runtime change is loaded and checked first, then used "
                  "from the next frame; a file that does not load is refused with the reason."),
    ParameterSpec("half_precision", False, "float16 inference (CUDA only)."),
    ParameterSpec("backend", "fast", "How the network runs: 'fast' (batch norm folded, oneDNN 3D convolutions, "
                  "channels-last on the CPU; same results within float32 rounding) or 'eager' (as trained).",
                  choices=("fast", "eager")),
    ParameterSpec("approximate_sync", False, "Pair left and right images by nearest stamp within "
                  "sync_tolerance_s instead of by identical stamps."),
    ParameterSpec("sync_tolerance_s", 0.005, "Largest stamp difference for approximate pairing, seconds.",
                  0.0, 1.0),
    ParameterSpec("queue_size", 5, "Unpaired images kept per side while waiting for the other side; also the "
                  "depth of the subscriptions.", 1, 100),
    ParameterSpec("input_qos", "best_effort", "Reliability of the subscriptions ('best_effort' receives from "
                  "both kinds of publisher).", choices=QOS_CHOICES, read_only=True),
    ParameterSpec("output_qos", "reliable", "Reliability of the publishers.", choices=QOS_CHOICES,
                  read_only=True),
    ParameterSpec("publish_stages", True, "Publish disparity/stage_<k> as each stage finishes."),
    ParameterSpec("publish_confidence", False, "Publish confidence/stage_<k> (32FC1, 1 - entropy/log(bins))."),
    ParameterSpec("publish_depth", False, "Publish depth (32FC1, metres, NaN = invalid) for the final stage."),
    ParameterSpec("max_image_pixels", 12_000_000, "Larger images are rejected (bounds memory and time).",
                  1, 100_000_000),
)
SPECS = {spec.name: spec for spec in PARAMETERS}
#: Parameters that need another network (a load, and the inference rewrites): a new matcher.
NETWORK_PARAMETERS = ("weights", "device", "half_precision", "backend")
#: Parameters of the search alone: the matcher keeps its network (``StereoMatcher.with_search``).
SEARCH_PARAMETERS = ("max_disparity", "input_scale", "entropy_threshold")


@dataclass(frozen=True)
class NodeSettings:
    """A validated snapshot of every parameter; the worker reads one snapshot per frame."""

    deadline_ms: float
    deadline_reference: str
    max_disparity: int
    input_scale: float
    max_stage: int
    entropy_threshold: float
    device: str
    weights: str
    half_precision: bool
    backend: str
    approximate_sync: bool
    sync_tolerance_s: float
    queue_size: int
    input_qos: str
    output_qos: str
    publish_stages: bool
    publish_confidence: bool
    publish_depth: bool
    max_image_pixels: int

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> NodeSettings:
        """Settings from parameter values; ValueError (saying which and why) if one is invalid."""
        unknown = set(values) - set(SPECS)
        if unknown:
            raise ValueError(f"unknown parameters: {sorted(unknown)}")
        for name, value in values.items():
            spec = SPECS[name]
            if type(value) is not type(spec.default):
                raise ValueError(f"{name} must be a {type(spec.default).__name__}, got {value!r}")
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
            if spec.minimum is not None and not spec.minimum <= value <= spec.maximum:
                raise ValueError(f"{name} must be in [{spec.minimum}, {spec.maximum}], got {value}")
            if spec.choices and value not in spec.choices:
                raise ValueError(f"{name} must be one of {', '.join(spec.choices)}; got '{value}'")
        return cls(**{spec.name: values.get(spec.name, spec.default) for spec in PARAMETERS})

    def with_changes(self, changes: Mapping[str, Any]) -> NodeSettings:
        return NodeSettings.from_values({**dataclasses.asdict(self), **changes})

    def differs(self, other: NodeSettings, names: tuple[str, ...]) -> bool:
        """Whether any of the parameters ``names`` differ between the two snapshots."""
        return any(getattr(self, name) != getattr(other, name) for name in names)
