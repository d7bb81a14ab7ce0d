"""The node's parameters: one table of names, defaults, ranges and descriptions, and the
validated settings snapshot built from them (no rclpy here, so it is testable on its own)."""

from __future__ import annotations

import dataclasses
import difflib
import math
import textwrap
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from ..choices import (
    DEFAULT_BACKEND,
    DEFAULT_CONFIDENCE_THRESHOLD,
    DEFAULT_DEVICE,
    DEFAULT_MAX_DISPARITY,
    DEFAULT_PRECISION,
    DEFAULT_SCALE,
    EXPORTED_READERS,
    MATCHER_BACKENDS,
)
from ..inference.matcher import MatcherSettings
from ..inference.precision import PRECISIONS
from ..messages.pairing import PairingSettings
from ..regions import DEFAULT_MARGIN, ORDERS
from ..sizes import parse_size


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


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("deadline_ms", 0.0, "Latency budget per frame in ms; 0 = no deadline. A stage predicted to "
                  "end after it is not started; stage 1 always runs.", 0.0, 60_000.0),
    ParameterSpec("deadline_reference", "arrival", "Where the budget starts: 'arrival' (when the pair is "
                  "complete at the node) or 'stamp' (the images' header stamp, on the node's clock).",
                  choices=("arrival", "stamp")),
    ParameterSpec("max_disparity", DEFAULT_MAX_DISPARITY, "Search range in input pixels (rounded up as the published code does: "
                  "scaled, to a multiple of 64, at least 128).", 1, 4096),
    ParameterSpec("input_scale", DEFAULT_SCALE, "Scale the images by this before matching (paper: 1 = F, 0.5 = H, "
                  "0.25 = Q; up to 2 upsamples them, at 4x the cost: see docs/training.md on when that helps); "
                  "disparities are always published at full resolution.", 0.05, 2.0),
    ParameterSpec("scale_policy", "auto", "'auto': under a deadline, run each frame at the (input scale, last "
                  "stage) with the lowest expected error that is predicted to fit, from the weights' accuracy table "
                  "(<weights stem>.accuracy.json, made by hsm_bench accuracy --calibrate; shipped for the default "
                  "weights) and the measured stage costs, among the table's scales up to input_scale; without a "
                  "deadline, or without a table (logged), it runs as 'fixed'. 'fixed': always input_scale.",
                  choices=("auto", "fixed")),
    ParameterSpec("max_stage", 3, "Finest stage to compute: 1 (1/32 volume), 2 (1/16) or 3 (1/8).", 1, 3),
    ParameterSpec("confidence_threshold", DEFAULT_CONFIDENCE_THRESHOLD,
                  "Pixels whose confidence (1 - entropy / log(bins), the same "
                  "scale for every stage) is below this are published as invalid; 0 keeps every pixel.", 0.0, 1.0),
    ParameterSpec("device", DEFAULT_DEVICE,
                  "Torch device: 'cpu', 'cuda' or 'cuda:N'. Changing it at runtime reloads "
                  "the network on the new device before the next frame, or is refused with the reason."),
    ParameterSpec("weights", "", "Checkpoint file (published HSM .tar or hsm_train output); empty = the "
                  "weights shipped with hsm_ros. A runtime change is loaded and checked first, then used "
                  "from the next frame; a file that does not load is refused with the reason."),
    ParameterSpec("precision", DEFAULT_PRECISION,
                  "Network precision: 'auto' (fp16 on CUDA, bf16 on CPUs with native bf16 "
                  "arithmetic (AMX, AVX-512 BF16), fp32 elsewhere), 'fp32', 'bf16' or 'fp16' (CUDA only). Softmax, "
                  "regression and confidence are computed in float32 in every case.", choices=PRECISIONS),
    ParameterSpec("backend", DEFAULT_BACKEND,
                  "How the network runs: 'fast' (batch norm folded, oneDNN 3D convolutions, "
                  "channels-last on the CPU; same results within float32 rounding), 'eager' (as trained), the "
                  "stages hsm_export wrote (the exported parameter) in 'onnxruntime' or 'openvino' (fp32, CPU) or "
                  "'tensorrt' (device cuda[:N], fp16 engines; fp32 with precision fp32), or 'auto': on the CPU the "
                  "(backend, precision) measured fastest at warmup_size (else the export's camera size) among the "
                  "ones that run accurately here, measured once per machine and recorded (logged, and in "
                  "/diagnostics' 'backend choice'); on CUDA tensorrt with exported (docs/export.md).", choices=MATCHER_BACKENDS),
    ParameterSpec("exported", "", "The hsm_export directory backends onnxruntime, openvino, tensorrt and auto run "
                  "(exported for the camera's image size, max_disparity and input_scale; hsm_export's default "
                  "scales serve scale_policy auto); unused by fast and eager (so a runtime switch can set it first)."),
    ParameterSpec("warmup_size", "", "WxH: run three frames of this size through the network when the node "
                  "starts (or is configured), at every input scale scale_policy may choose, so that the first real "
                  "frame does not pay for first-call set-up and is planned on measured stage costs; empty = the "
                  "costs are learned between frames at the camera's size (the first frames get what the stage "
                  "costs predicted from the network's arithmetic fit)."),
    ParameterSpec("approximate_sync", False, "Pair left and right images by nearest stamp within "
                  "sync_tolerance_s instead of by identical stamps."),
    ParameterSpec("sync_tolerance_s", 0.005, "Largest stamp difference for approximate pairing, seconds.",
                  0.0, 1.0),
    ParameterSpec("queue_size", PairingSettings().queue_size, "Unpaired images kept per side while waiting for "
                  "the other side, and pairs kept waiting for camera infos; also the depth of the subscriptions.",
                  1, 100),
    ParameterSpec("image_transport", "raw", "Input images: 'raw' (sensor_msgs/Image on <side>/image_rect) or "
                  "'compressed' (sensor_msgs/CompressedImage, jpeg or png, on <side>/image_rect/compressed).",
                  choices=("raw", "compressed"), read_only=True),
    ParameterSpec("publish_stages", True, "Publish disparity/stage_<k> as each stage finishes."),
    ParameterSpec("publish_disparity_image", True, "Publish the final disparity as images for viewers: "
                  "disparity/image (32FC1, the DisparityImage's image) and disparity/image_color (rgb8); "
                  "each only while it has a subscriber."),
    ParameterSpec("publish_confidence", True, "Publish confidence (32FC1 in [0, 1], the final stage) and "
                  "confidence/stage_<k>; each only while it has a subscriber."),
    ParameterSpec("publish_depth", True, "Publish depth (32FC1, metres, NaN = invalid) and depth/camera_info "
                  "(the left camera's) for the final stage; only while depth has a subscriber."),
    ParameterSpec("depth_min_disparity", 1.0, "Smallest disparity (px, after the principal-point offset) that "
                  "depth, points2 and points2/stage_<k> turn into a distance: a pixel below it is invalid there (NaN), "
                  "as the sky's near-zero disparities are, which would otherwise become finite points millions of "
                  "metres away. At 1 px a half-pixel error is half the depth, and the farthest point is f x "
                  "baseline (120 m at f = 1000 px, 0.12 m); 0 keeps every positive disparity. disparity itself "
                  "keeps every value.", 0.0, 4096.0),
    ParameterSpec("publish_points", False, "Publish points2 (sensor_msgs/PointCloud2 as stereo_image_proc's "
                  "point_cloud_node: x, y, z, rgb, left optical frame, NaN = invalid) for the final stage."),
    ParameterSpec("publish_stage_points", False, "Also publish points2/stage_<k> as each stage finishes."),
    ParameterSpec("max_image_pixels", 12_000_000, "Larger images are rejected (bounds memory and time).",
                  1, 100_000_000),
    ParameterSpec("roi_valid_s", 0.5, "How long a set of regions (on regions, stamped; or roi, stamped on "
                  "arrival) applies to later frames: a frame takes the newest set stamped at or before it and at "
                  "most this much older; an older one is stale and ignored (counted).", 0.0, 60.0),
    ParameterSpec("roi_scale", 1.0, "Input scale of the regions' refinement: the fine stage on a crop of both "
                  "views per region, at this scale whatever scale the whole frame ran at (up to 2 upsamples the "
                  "crop).", 0.25, 2.0),
    ParameterSpec("roi_margin", DEFAULT_MARGIN, "Context around a region in its crop, input px on every side "
                  "(besides the search range to its left); benchmarks/results/region_crops.md measures it.", 0, 256),
    ParameterSpec("roi_order", "disparity", "Which regions come first when not all fit the deadline: "
                  "'disparity' (the smallest search range first: the farthest objects) or 'given' (as listed).",
                  choices=ORDERS),
)
SPECS = {spec.name: spec for spec in PARAMETERS}
#: Parameters that need another network (a load, and the inference rewrites): a new matcher.
NETWORK_PARAMETERS = ("weights", "device", "precision", "backend", "exported")
#: Parameters of the search alone: the matcher keeps its network (``StereoMatcher.with_search``).
SEARCH_PARAMETERS = ("max_disparity", "input_scale", "confidence_threshold")
#: Parameters that set the scale policy's choices (with the network and search ones).
POLICY_PARAMETERS = ("scale_policy",)


def unknown_parameter(name: str, known: Iterable[str]) -> str:
    """``name`` (a parameter the node does not have) and the closest of ``known``, for a warning
    or a refusal: ``'deadline' (did you mean 'deadline_ms'?)``."""
    closest = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f"'{name}'" + (f" (did you mean '{closest[0]}'?)" if closest else " (hsm_node --help lists every parameter)")


def as_declared_type(name: str, value: Any) -> Any:
    """``value`` as the parameter's type where that loses nothing: an integer given for a double
    (``-p deadline_ms:=150``, which YAML and the ROS command line read as an integer)."""
    spec = SPECS.get(name)
    if spec is not None and isinstance(spec.default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def parameters_yaml() -> str:
    """config/hsm.yaml: every parameter with its default and description, keyed ``/**`` so that
    it applies under any node name and namespace (a file keyed ``hsm_node:`` is ignored by a node
    started with ``-r __ns:=/stereo``)."""
    lines = ["# hsm_node parameters, every one with its default.",
             "# Use: ros2 run hsm_ros hsm_node --ros-args --params-file config/hsm.yaml",
             "# (installed copy: share/hsm_ros/config/hsm.yaml). '/**' applies to any node name and namespace.",
             "# Runtime changes (ros2 param set) take effect on the next frame; read-only ones need a restart.",
             "# QoS: the standard read-only qos_overrides.<topic>.<publisher|subscription>.<policy> parameters,",
             "# e.g. qos_overrides./left/image_rect.subscription.reliability: reliable (topics fully qualified).",
             "# Generated from hsm_ros/serving/settings.py (python -m hsm_ros.serving.settings > config/hsm.yaml).",
             "/**:", "  ros__parameters:"]
    for spec in PARAMETERS:
        notes = []
        if spec.minimum is not None:
            notes.append(f"range [{spec.minimum}, {spec.maximum}]")
        if spec.choices:
            notes.append(f"one of {', '.join(spec.choices)}")
        if spec.read_only:
            notes.append("read-only")
        text = f"{spec.name}: {spec.description}" + (f" ({'; '.join(notes)})" if notes else "")
        lines.extend("    # " + line for line in textwrap.wrap(text, 94, subsequent_indent="  "))
        lines.append(f"    {spec.name}: {_yaml_value(spec.default)}")
    return "\n".join(lines) + "\n"


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


@dataclass(frozen=True)
class NodeSettings:
    """A validated snapshot of every parameter; the worker reads one snapshot per frame."""

    deadline_ms: float
    deadline_reference: str
    max_disparity: int
    input_scale: float
    scale_policy: str
    max_stage: int
    confidence_threshold: float
    device: str
    weights: str
    precision: str
    backend: str
    exported: str
    warmup_size: str
    approximate_sync: bool
    sync_tolerance_s: float
    queue_size: int
    image_transport: str
    publish_stages: bool
    publish_disparity_image: bool
    publish_confidence: bool
    publish_depth: bool
    depth_min_disparity: float
    publish_points: bool
    publish_stage_points: bool
    max_image_pixels: int
    roi_valid_s: float
    roi_scale: float
    roi_margin: int
    roi_order: str

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> NodeSettings:
        """Settings from parameter values; ValueError (saying which and why) if one is invalid."""
        unknown = set(values) - set(SPECS)
        if unknown:
            raise ValueError(f"unknown parameters: {sorted(unknown)}")
        values = {name: as_declared_type(name, value) for name, value in values.items()}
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
        if values.get("warmup_size"):
            parse_size(values["warmup_size"], name="warmup_size")
        return cls(**{spec.name: values.get(spec.name, spec.default) for spec in PARAMETERS})

    def with_changes(self, changes: Mapping[str, Any]) -> NodeSettings:
        return NodeSettings.from_values({**dataclasses.asdict(self), **changes})

    def matcher_settings(self) -> MatcherSettings:
        """The matcher these parameters ask for (``weights`` "" is the shipped one; ``exported``
        only for the backends that read it, so that a runtime switch can set it first)."""
        return MatcherSettings(weights=self.weights or None, device=self.device, max_disparity=self.max_disparity,
                               scale=self.input_scale, confidence_threshold=self.confidence_threshold,
                               precision=self.precision, backend=self.backend,
                               exported=(self.exported or None) if self.backend in EXPORTED_READERS else None,
                               image_size=self.warmup_image_size())

    def warmup_image_size(self) -> tuple[int, int] | None:
        """``warmup_size`` as (H, W), None where empty: the size ``backend: auto`` measures at."""
        if not self.warmup_size:
            return None
        width, height = parse_size(self.warmup_size, name="warmup_size")
        return height, width

    def differs(self, other: NodeSettings, names: tuple[str, ...]) -> bool:
        """Whether any of the parameters ``names`` differ between the two snapshots."""
        return any(getattr(self, name) != getattr(other, name) for name in names)


if __name__ == "__main__":
    print(parameters_yaml(), end="")
