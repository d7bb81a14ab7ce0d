"""StereoMatcher: rectified uint8 image pairs in, disparity stage by stage out (no ROS).

It does what the published test script does around the network: RGB conversion, the weights'
input normalisation (ImageNet's), an input scale (the paper's F, H, Q: 1, 0.5, 0.25), zero padding on top and
right to a multiple of 64, the max-disparity rounding, cropping back, and returning
disparities at the input image's resolution and in its pixel units.
"""

from __future__ import annotations

import copy
import os
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ..anytime.calibration import file_sha256
from ..choices import (
    AUTO_BACKEND,
    DEFAULT_BACKEND,
    DEFAULT_CONFIDENCE_THRESHOLD,
    DEFAULT_DEVICE,
    DEFAULT_MAX_DISPARITY,
    DEFAULT_PRECISION,
    DEFAULT_SCALE,
    EXPORTED_BACKENDS,
    ChannelOrder,
)
from ..messages.convert import as_rgb
from ..model.layout import STAGES, MatchResult, StageArrays, confidence_from_entropy
from .backend_auto import (
    CPU_RUNTIMES,
    DEFAULT_MEASURE_SIZE,
    AutoPick,
    Candidate,
    Candidates,
    Measure,
    Run,
    cpu_candidates,
    median_times,
    pick_backend,
    record_key,
    recorded_pick,
    synthetic_pair,
)
from .backends import backend_to_run, choose_backend, installed, parse_device
from .checkpoint import CheckpointError, Weights, default_weights_path
from .exported import ExportedNetwork, ExportedWeights, RuntimeOptions, export_sets
from .geometry import MAX_INPUT_SCALE, network_input_size, network_max_disparity, padded_size, scaled_size
from .precision import resolve_precision

if TYPE_CHECKING:  # torch: only the torch backends pay it; onnxruntime: only the exported ones
    import torch

    from ..model import HSMNet

class SearchRangeWarning(UserWarning):
    """The matcher searches a range its weights were not validated at."""


class SlowBackendWarning(UserWarning):
    """The matcher runs a combination of backend and precision far slower than the default."""


def backend_warning(backend: str, precision: str, device_type: str) -> str | None:
    """Why ``backend`` in ``precision`` on ``device_type`` is far slower than the default, or None."""
    if backend == "eager" and precision == "bf16" and device_type == "cpu":
        return ("backend 'eager' in bf16 on the CPU can be over a hundred times slower than the default (its "
                "convolutions emulate bf16): for bf16 use backend 'fast' (the default)")
    return None


def search_range_warning(validated: tuple[int, ...] | None, *, max_disparity: float, scale: float) -> str | None:
    """Why ``max_disparity`` input pixels at input ``scale`` is a search range outside the network
    ranges ``validated`` (:attr:`Weights.validated_ranges`), with the way out; None if it is one of
    them (or ``validated`` is None: the weights say nothing)."""
    network_range = network_max_disparity(max_disparity, scale)
    if validated is None or network_range in validated:
        return None
    largest = max(validated)
    # The tip names a scale of the scale policy's kind (1, 0.5, 0.25, ...), not an odd 0.512.
    tip = 1.0
    while max_disparity * tip > largest:
        tip /= 2
    return (f"max_disparity {max_disparity:g} at input_scale {scale:g} is a network search range of "
            f"{network_range} px, but these weights were validated at {', '.join(map(str, validated))} px only: "
            f"expect poor depth. Keep max_disparity x input_scale at most {largest} "
            f"(e.g. input_scale {tip:g} for max_disparity {max_disparity:g}).")


class StereoMatcher:
    """Stage-by-stage stereo matching on rectified images.

    Keyword arguments: ``weights`` (a :class:`~hsm_ros.inference.checkpoint.Weights` or a checkpoint path;
    None = the shipped default; with ``exported``, None = the weights the stages were exported
    from, and weights given must be those, by checksum) or a ready ``network`` (with its
    checkpoint's ``metadata``, if known); ``device`` ("cpu", "cuda",
    "cuda:1", ...); ``max_disparity`` in input pixels; ``scale`` the input scale (0 < scale <= :data:`MAX_INPUT_SCALE`;
    above 1 the images are upsampled); ``confidence_threshold`` in [0, 1] (pixels
    whose :attr:`MatchResult.confidence` is below it become ``inf``; 0 keeps every pixel);
    ``precision`` (one of :data:`hsm_ros.inference.precision.PRECISIONS`: "auto" = fp16 on CUDA, bf16 on CPUs with native bf16,
    fp32 elsewhere; the network's weights and activations in that type, its softmax, regression
    and entropy in float32; the resolved choice is in ``precision``); ``backend``
    (one of :data:`~hsm_ros.choices.MATCHER_BACKENDS`; the default "fast" gives the eager results
    within float32 rounding; "onnxruntime" or "openvino" with ``exported``, an ``hsm_export``
    directory with a set at the matcher's network range and padded input size, in fp32 on the
    CPU, without torch; "tensorrt" with ``exported`` on a ``device`` "cuda[:N]"; "auto" on the CPU
    the candidate measured fastest for what is given at ``image_size`` (H, W; None: the export's
    camera size, else :data:`~hsm_ros.inference.backend_auto.DEFAULT_MEASURE_SIZE`), timed by
    ``measure`` and recorded per machine (:func:`auto_pick`; why, in ``backend_choice``), on CUDA
    :func:`~hsm_ros.inference.backends.resolve_backend`'s rule).
    The defaults are :mod:`hsm_ros.choices`' ``DEFAULT_*``, which the tools and the node share.

    A search range outside the ones the weights were validated at
    (:attr:`~hsm_ros.inference.checkpoint.Weights.validated_ranges`) is kept in ``range_warning`` and a far
    slower backend and precision in ``backend_warning``; with ``warn`` (the default) each also
    raises one :class:`SearchRangeWarning` / :class:`SlowBackendWarning`. A caller that words them
    itself passes ``warn=False`` and reads the two attributes.
    """

    #: What runs the stages: the torch network (as the backend prepared it) or the exported graphs.
    network: HSMNet | ExportedNetwork
    #: The weights the network runs with (their file, validated ranges, accuracy table,
    #: normalisation); for the exported backends, what the export says of them.
    weights: Weights | ExportedWeights

    def __init__(
        self,
        *,
        weights: Weights | str | os.PathLike[str] | None = None,
        network: HSMNet | None = None,
        metadata: Mapping[str, Any] | None = None,
        device: str | torch.device = DEFAULT_DEVICE,
        max_disparity: float = DEFAULT_MAX_DISPARITY,
        scale: float = DEFAULT_SCALE,
        confidence_threshold: float = DEFAULT_CONFIDENCE_THRESHOLD,
        precision: str = DEFAULT_PRECISION,
        backend: str = DEFAULT_BACKEND,
        exported: str | os.PathLike[str] | None = None,
        warn: bool = True,
        image_size: tuple[int, int] | None = None,
        measure: Measure = median_times,
    ) -> None:
        #: What ``backend: auto`` picked and why, in one line (None: another backend was asked for).
        self.backend_choice: str | None = None
        if backend == AUTO_BACKEND:
            pick = auto_pick(weights=weights, network=network, metadata=metadata, device=device,
                             max_disparity=max_disparity, scale=scale, precision=precision, exported=exported,
                             image_size=image_size, measure=measure)
            if pick is not None:
                backend, precision = pick.candidate.backend, pick.candidate.precision
                exported = exported if backend in EXPORTED_BACKENDS else None
                self.backend_choice = pick.note
        choice = choose_backend(backend, exported=exported, device=device, precision=precision)
        if backend == AUTO_BACKEND:
            self.backend_choice = (f"backend auto: {choice.backend} {choice.precision} (not measured: the rule for "
                                   f"{choice.device}, docs/performance.md)")
        self.backend, self._runtime = choice.backend, choice.runtime
        #: The device the network runs on ("cpu", "cuda:0", ...).
        self.device = choice.device
        self.precision = resolve_precision(choice.precision, self.device.partition(":")[0])
        #: Why this backend and precision are far slower than the default, or None.
        self.backend_warning = backend_warning(self.backend, self.precision, self.device.partition(":")[0])
        if self.backend_warning is not None and warn:
            warnings.warn(self.backend_warning, SlowBackendWarning, stacklevel=2)
        if weights is not None and network is not None:
            raise ValueError("pass weights or network, not both")
        if metadata is not None and network is None:
            raise ValueError("metadata goes with network; a weights file brings its own")
        #: The image size (H, W) to warm up on where the backend has one (the camera size of the
        #: exported stages); None: any size does.
        self.warm_up_size: tuple[int, int] | None = None
        if choice.exported is not None and self._runtime is not None:
            given = Weights.of_network(network, metadata) if network is not None else weights
            self.network, self.weights = self._exported_stages(choice.exported, self._runtime, given)
            self.warm_up_size = self.network.image_size
        else:
            self.weights = (Weights.of_network(network, metadata) if network is not None
                            else weights if isinstance(weights, Weights) else Weights.load(weights))
            self.network = self._torch_network(network if network is not None else self.weights.network())
        self._set_search(max_disparity, scale, confidence_threshold, warn=warn)

    def _torch_network(self, network: HSMNet) -> HSMNet:
        """``network`` on the matcher's device and precision, as its backend runs it (a copy
        where that changes it: the caller's network stays as it was)."""
        from ..model import InferenceOptions, optimise_for_inference
        from ..model.inference import DTYPES

        device = parse_device(self.device)
        network = network.to(device).eval()
        if self.backend == "fast":
            network = optimise_for_inference(network, InferenceOptions.for_device(device))  # a copy
        elif self.precision != "fp32":
            network = copy.deepcopy(network)
        return network.to(DTYPES[self.precision])

    def _exported_stages(self, directory: str | os.PathLike[str], options: RuntimeOptions,
                         weights: Weights | str | os.PathLike[str] | None) -> tuple[ExportedNetwork, ExportedWeights]:
        """The stages of ``directory`` in this backend's runtime and what they say of their weights;
        ``weights`` given (a file or a :class:`Weights`) must be the ones they were exported from."""
        stages = ExportedNetwork(directory, runtime=self.backend, options=options)
        if weights is not None:
            if isinstance(weights, Weights):
                name, sha256 = str(weights.path or "the network given"), weights.sha256
            elif Path(weights).is_file():  # its checksum alone: reading the file would need torch
                name, sha256 = str(weights), file_sha256(weights)
            else:
                raise CheckpointError(f"{weights}: no such checkpoint file")
            if sha256 != stages.weights.sha256:
                raise ValueError(f"{directory} was exported from other weights (SHA-256 {stages.weights.sha256}) than "
                                 f"{name} ({sha256}): pass the weights it was exported from, or export these")
        return stages, stages.weights

    @property
    def metadata(self) -> Mapping[str, Any]:
        """What the weights' checkpoint says about itself (empty where unknown)."""
        return self.weights.metadata

    def _set_search(self, max_disparity: float, scale: float, confidence_threshold: float, *, warn: bool) -> None:
        if not 0 < scale <= MAX_INPUT_SCALE:
            raise ValueError(f"scale must be in (0, {MAX_INPUT_SCALE:g}], got {scale}")
        if not 0 <= confidence_threshold <= 1:
            raise ValueError(f"confidence_threshold must be in [0, 1], got {confidence_threshold}")
        self.network_max_disparity = network_max_disparity(max_disparity, scale)
        self.max_disparity = max_disparity
        self.scale = scale
        self.confidence_threshold = confidence_threshold
        self.range_warning = search_range_warning(self.weights.validated_ranges, max_disparity=max_disparity,
                                                  scale=scale)
        if self.range_warning is not None and warn:
            warnings.warn(self.range_warning, SearchRangeWarning, stacklevel=3)

    def with_search(self, *, max_disparity: float, scale: float, confidence_threshold: float,
                    warn: bool = True) -> StereoMatcher:
        """A matcher sharing this one's network (no reload, no re-optimisation) with another search
        range, input scale and confidence threshold; the same checks, ``range_warning`` and
        ``warn`` as the constructor."""
        other = copy.copy(self)
        other._set_search(max_disparity, scale, confidence_threshold, warn=warn)
        return other

    @property
    def searched_range(self) -> float:
        """The disparities searched, ``[0, searched_range)``, in input pixels."""
        return self.network_max_disparity / self.scale

    def describe_search(self) -> str:
        """One line for logs: the searched range in input pixels and how it comes about."""
        return (f"searching disparities 0-{self.searched_range:g} input px (network range {self.network_max_disparity}"
                f" px at input_scale {self.scale:g})")

    def stages(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        channel_order: ChannelOrder = "rgb",
        max_stage: int = 3,
    ) -> Iterator[MatchResult]:
        """Yield stages 1 .. ``max_stage`` for one rectified pair as each is computed.

        ``left`` and ``right`` are uint8 arrays ``(H, W)`` (mono, replicated to three channels)
        or ``(H, W, 3)`` in ``channel_order``. Stop iterating at any time: later stages cost
        nothing.
        """
        started = time.perf_counter()
        if not 1 <= max_stage <= STAGES[-1]:
            raise ValueError(f"max_stage must be between 1 and {STAGES[-1]}, got {max_stage}")
        left_rgb = as_rgb(left, channel_order, "left")
        right_rgb = as_rgb(right, channel_order, "right")
        if left_rgb.shape != right_rgb.shape:
            raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")
        height, width = left_rgb.shape[:2]
        left_view, right_view = (self._prepare(image) for image in (left_rgb, right_rgb))
        scaled_height, scaled_width = scaled_size(height, width, self.scale)
        top_pad = left_view.shape[-2] - scaled_height
        outputs = self._network_stages(left_view, right_view, last_stage=max_stage)
        while True:
            output = next(outputs, None)
            if output is None:
                return
            disparity = output.disparity[top_pad:, :scaled_width]
            entropy = output.entropy[top_pad:, :scaled_width]
            confidence = confidence_from_entropy(entropy, max(2.0, self.network_max_disparity / output.bin_spacing))
            yield MatchResult(
                stage=output.stage,
                scale=output.scale,
                disparity=self._to_input_pixels(disparity, confidence, (height, width)),
                entropy=_resize(entropy, (height, width), cv2.INTER_LINEAR),
                max_disparity=self.searched_range,
                bin_spacing=output.bin_spacing / self.scale,
                compute_time_s=output.compute_time_s,
                latency_s=time.perf_counter() - started,
            )

    def _network_stages(self, left: np.ndarray, right: np.ndarray, *, last_stage: int) -> Iterator[StageArrays]:
        """The network's stages 1 .. ``last_stage`` of two views :meth:`_prepare` made, as arrays."""
        if isinstance(self.network, ExportedNetwork):
            yield from self.network.stages(left, right, max_disparity=self.network_max_disparity, last_stage=last_stage)
            return
        import torch

        from ..model.inference import DTYPES

        left_tensor, right_tensor = (torch.from_numpy(view).to(self.device, DTYPES[self.precision])
                                     for view in (left, right))
        for output in self.network.stages(left_tensor, right_tensor, max_disparity=self.network_max_disparity,
                                          last_stage=last_stage):
            yield StageArrays(stage=output.stage, scale=output.scale, disparity=output.disparity[0].float().cpu().numpy(),
                              entropy=output.entropy[0].float().cpu().numpy(), bin_spacing=output.bin_spacing,
                              compute_time_s=output.compute_time_s)

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        """uint8 RGB ``(H, W, 3)`` -> normalised, scaled, padded float32 ``(1, 3, H', W')``."""
        height, width = image.shape[:2]
        scaled: np.ndarray = image.astype(np.float32)
        if self.scale != 1:
            scaled_height, scaled_width = scaled_size(height, width, self.scale)
            # Cubic resampling of the float image, as the published test script does.
            scaled = cv2.resize(scaled, (scaled_width, scaled_height), interpolation=cv2.INTER_CUBIC)
        scaled_height, scaled_width = scaled.shape[:2]
        # Zero padding (of the normalised image) on top and right: the published script's layout,
        # so that row 0 of the image sits at row top_pad of the network input.
        padding = ((0, 0), (padded_size(scaled_height) - scaled_height, 0), (0, padded_size(scaled_width) - scaled_width))
        return np.pad(self.weights.normalisation(scaled), padding)[None]

    def _to_input_pixels(self, disparity: np.ndarray, confidence: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Network-resolution disparity -> input resolution and pixel units, invalid as ``inf``."""
        disparity = _resize(disparity / self.scale, size, cv2.INTER_LINEAR)
        if self.confidence_threshold > 0:
            # The published script thresholds entropy in nats; a confidence normalised by the
            # stage's bin count means the same for 8-bin and 16-bin stages. The mask is resized on
            # its own (nearest) rather than resizing inf values as the published script does,
            # which would smear invalid pixels onto their neighbours.
            rejected = _resize((confidence < self.confidence_threshold).astype(np.uint8), size, cv2.INTER_NEAREST)
            disparity[rejected.astype(bool)] = np.inf
        return disparity


@dataclass(frozen=True)
class AutoPlan:
    """What ``backend: auto`` chooses among on the CPU: the ``candidates``, the ``key`` of its
    record (None: not recorded), and the image ``size`` (H, W) and ``network_range`` it measures at."""

    candidates: Candidates
    key: Mapping[str, Any] | None
    size: tuple[int, int]
    network_range: int


def auto_plan(*, weights: Weights | str | os.PathLike[str] | None, network: HSMNet | None,
              device: str | torch.device, max_disparity: float, scale: float, precision: str,
              exported: str | os.PathLike[str] | None, image_size: tuple[int, int] | None) -> AutoPlan | None:
    """``backend: auto``'s candidates (:func:`~hsm_ros.inference.backend_auto.cpu_candidates`) for
    these arguments, measured at ``image_size`` (H, W; None: the export's camera size, else the
    default); None off the CPU or where no candidate can run (the rule decides). Loads no runtime
    and no torch."""
    if str(device).partition(":")[0] != "cpu":
        return None
    sets = export_sets(exported) if exported is not None else None
    camera = max((size for size in (sets or {}).values() if size is not None), default=None,
                 key=lambda size: (size[0] * size[1], size))
    size = image_size or camera or DEFAULT_MEASURE_SIZE
    network_range = network_max_disparity(max_disparity, scale)
    candidates = cpu_candidates(precision=precision, flags=None, has_torch=installed("torch"),
                                runtimes=frozenset(filter(installed, CPU_RUNTIMES)),
                                export_sets=None if sets is None else frozenset(sets),
                                wanted=(network_input_size(*size, scale), network_range))
    if not candidates.usable:
        return None
    weights_sha256 = (None if network is not None else weights.sha256 if isinstance(weights, Weights)
                      else file_sha256(default_weights_path() if weights is None else weights))
    torch_runs = any(candidate.backend not in EXPORTED_BACKENDS for candidate in candidates.usable)
    key = None if torch_runs and weights_sha256 is None else record_key(
        candidates=candidates, weights_sha256=weights_sha256, exported=exported, image_size=size,
        max_disparity=max_disparity, scale=scale)
    return AutoPlan(candidates, key, size, network_range)


def auto_pick(*, weights: Weights | str | os.PathLike[str] | None, network: HSMNet | None,
              metadata: Mapping[str, Any] | None, device: str | torch.device, max_disparity: float, scale: float,
              precision: str, exported: str | os.PathLike[str] | None, image_size: tuple[int, int] | None,
              measure: Measure) -> AutoPick | None:
    """What ``backend: auto`` runs on the CPU (:func:`~hsm_ros.inference.backend_auto.pick_backend`
    among :func:`auto_plan`'s candidates), each candidate a matcher of these arguments timed on a
    synthetic pair of the plan's size; None where :func:`auto_plan` is."""
    plan = auto_plan(weights=weights, network=network, device=device, max_disparity=max_disparity, scale=scale,
                     precision=precision, exported=exported, image_size=image_size)
    if plan is None:
        return None

    def build(candidate: Candidate) -> Run:
        matcher = StereoMatcher(weights=weights, network=network, metadata=metadata, device=device,
                                max_disparity=max_disparity, scale=scale, precision=candidate.precision,
                                backend=candidate.backend, warn=False,
                                exported=exported if candidate.backend in EXPORTED_BACKENDS else None)
        left, right = synthetic_pair(plan.size)
        return lambda: [*matcher.stages(left, right)][-1].latency_s

    return pick_backend(plan.candidates, key=plan.key, build=build, measure=measure, size=plan.size,
                        network_range=plan.network_range)


@dataclass(frozen=True, kw_only=True)
class MatcherSettings:
    """What a :class:`StereoMatcher` is built from, as plain values (they travel to worker
    processes and into manifests): ``weights`` a checkpoint path (None: the shipped weights),
    ``exported`` the exported stages the exported backends (and ``auto``) read, the rest as
    :class:`StereoMatcher` takes them. The node's parameters, hsm_process, hsm_disparity,
    hsm_eval and hsm_bench all build their matcher through :meth:`build`."""

    weights: str | None = None
    device: str = DEFAULT_DEVICE
    max_disparity: float = DEFAULT_MAX_DISPARITY
    scale: float = DEFAULT_SCALE
    confidence_threshold: float = DEFAULT_CONFIDENCE_THRESHOLD
    precision: str = DEFAULT_PRECISION
    backend: str = DEFAULT_BACKEND
    exported: str | None = None
    #: The camera size (H, W) ``backend: auto`` measures at (None: the export's, else the default).
    image_size: tuple[int, int] | None = None

    def runs_torch(self) -> bool:
        """Whether the matcher these settings build may run torch: an exported backend does not,
        nor does ``backend: auto`` where it takes an exported backend without measuring (the only
        candidate, or the one its record names, :func:`auto_plan`); else it measures or runs the
        torch backends."""
        if self.backend != AUTO_BACKEND:
            return self.backend not in EXPORTED_BACKENDS
        plan = auto_plan(weights=self.weights, network=None, device=self.device, max_disparity=self.max_disparity,
                         scale=self.scale, precision=self.precision, exported=self.exported,
                         image_size=self.image_size)
        if plan is None:  # off the CPU: the rule decides
            return backend_to_run(self.backend, exported=self.exported is not None, device=self.device,
                                  precision=self.precision) not in EXPORTED_BACKENDS
        usable = plan.candidates.usable
        found = (usable[0],) if len(usable) == 1 else recorded_pick(usable, key=plan.key)
        return found is None or found[0].backend not in EXPORTED_BACKENDS

    def build(self, *, weights: Weights | None = None, warn: bool = False) -> StereoMatcher:
        """The matcher; ``weights`` already read (or random) stand in for the ``weights`` path.
        ``warn``: also issue the range and backend warnings (the tools say them in their own words)."""
        return StereoMatcher(weights=weights if weights is not None else self.weights, device=self.device,
                             max_disparity=self.max_disparity, scale=self.scale,
                             confidence_threshold=self.confidence_threshold, precision=self.precision,
                             backend=self.backend, exported=self.exported, warn=warn, image_size=self.image_size)


def _resize(image: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    if image.shape[:2] == size:
        return np.ascontiguousarray(image)
    return cv2.resize(image, (size[1], size[0]), interpolation=interpolation)
