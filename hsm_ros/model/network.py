"""HSMNet: the hierarchical stereo matching network, run coarse to fine in one pass."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .decoder import DecoderBlock
from .encoder import EncoderState, FeaturePyramidEncoder
from .layout import DESCRIPTOR_SCALES, MIN_SIZE, SIZE_MULTIPLE, STAGE_SCALES, STAGES, stage_num_bins
from .regression import distribution_entropy, expected_disparity
from .volume import difference_volume

#: The training path's bins, pixels apart, at every level (``max_disparity / 16`` of them).
TRAINING_BIN_SPACING = 16


@dataclass(frozen=True)
class StageOutput:
    """One stage's result, at the network input's resolution.

    ``disparity`` and ``entropy`` are ``(B, H, W)``; ``scale`` is the downsampling factor of
    the feature volume behind the stage; ``bin_spacing`` the disparity step (pixels) between
    the bins it regressed over; ``compute_time_s`` the time spent on this stage alone (for the
    first stage, including the encoder).
    """

    stage: int
    scale: int
    disparity: torch.Tensor
    entropy: torch.Tensor
    bin_spacing: float
    compute_time_s: float


@dataclass(frozen=True)
class LevelState:
    """The network after one level, what the next level needs: the encoder's state and the
    level's aggregated decoder features ``(B, 32, D / scale, H / scale, W / scale)``."""

    encoder: EncoderState
    features: torch.Tensor


class HSMNet(nn.Module):
    """Hierarchical Stereo Matching network (Yang et al., CVPR 2019).

    Inputs are ImageNet-normalised ``(B, 3, H, W)`` images with H and W multiples of 64 (at
    least 128) and a ``max_disparity`` that is a multiple of 64 (at least 128); the searched
    range is ``[0, max_disparity)`` pixels. Volumes at 1/64, 1/32, 1/16 and 1/8 hold
    ``max_disparity / scale`` bins; the 1/8 decoder strides disparity by 2.
    """

    def __init__(self) -> None:
        super().__init__()
        self.encoder = FeaturePyramidEncoder()
        self.decoders = nn.ModuleList(
            (
                DecoderBlock(in_channels=32, channels=32, num_blocks=6, pyramid_pooling=True, upsample=True),
                DecoderBlock(in_channels=32, channels=32, num_blocks=6, pyramid_pooling=True, upsample=True),
                DecoderBlock(in_channels=32, channels=32, num_blocks=6, upsample=True),
                DecoderBlock(in_channels=32, channels=32, num_blocks=5, disparity_stride=2),
            )
        )
        #: Run the encoder in channels-last and the decoders in channels-last-3D memory layout;
        #: set by :meth:`use_channels_last`.
        self.channels_last = False

    def use_channels_last(self) -> HSMNet:
        """Switch to channels-last layouts (NHWC encoder, NDHWC decoders) in place; returns self.

        Same function and parameters; on the CPU oneDNN's native layout, so convolutions skip a
        reorder and max pooling / trilinear upsampling run their vectorised channels-last
        kernels (docs/performance.md, "The network alone", measures what it buys in inference).
        """
        for module in self.modules():
            # Single-output-channel weights (the cost heads) stay as they are: their gradient
            # comes back contiguous, and a channels-last weight would force a copy every step.
            if isinstance(module, (nn.Conv2d, nn.Conv3d)) and module.out_channels > 1:
                layout = torch.channels_last if module.weight.ndim == 4 else torch.channels_last_3d
                module.weight.data = module.weight.data.contiguous(memory_format=layout)
        self.channels_last = True
        return self

    @torch.no_grad()
    def stages(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        *,
        max_disparity: int,
        first_stage: int = 1,
        last_stage: int = 3,
    ) -> Iterator[StageOutput]:
        """Yield each stage from ``first_stage`` to ``last_stage`` as soon as it is computed.

        The test-time path (eval mode only). Work for a stage starts only when the caller asks
        for it, so a caller that stops after stage k spends nothing on later stages.
        """
        if self.training:
            raise RuntimeError("HSMNet.stages() is the test-time path: call network.eval() first")
        if not (STAGES[0] <= first_stage <= last_stage <= STAGES[-1]):
            raise ValueError(
                f"need {STAGES[0]} <= first_stage <= last_stage <= {STAGES[-1]}, got {first_stage}, {last_stage}"
            )
        size = left.shape[-2:]
        started = device_clock(left.device)
        for stage, features in self._features(left, right, max_disparity=max_disparity, last_level=last_stage):
            if stage < first_stage:
                continue
            disparity, entropy = self.answer(stage, features, size=size, max_disparity=max_disparity)
            finished = device_clock(left.device)
            yield StageOutput(
                stage=stage,
                scale=STAGE_SCALES[stage],
                disparity=disparity,
                entropy=entropy,
                bin_spacing=max_disparity / stage_num_bins(stage, max_disparity),
                compute_time_s=finished - started,
            )
            started = device_clock(left.device)

    def answer(self, stage: int, features: torch.Tensor, *, size: tuple[int, int] | torch.Size,
               max_disparity: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage ``stage``'s test-time answer from its level's aggregated ``features``:
        disparity and entropy ``(B, H, W)`` (pixels, nats) at the input ``size``."""
        cost = self._decoder(stage, "cost", features)
        num_bins = stage_num_bins(stage, max_disparity)
        # Softmax, regression and entropy in float32 whatever the network's precision: a
        # 16-bit softmax over up to 32 bins loses the sub-pixel part of the expectation.
        probabilities = F.softmax(_upsample_cost(cost.float(), num_bins=num_bins, size=size), dim=1)
        disparity = expected_disparity(probabilities, bin_spacing=max_disparity / num_bins)
        return disparity, distribution_entropy(probabilities)

    def forward(self, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int) -> list[torch.Tensor]:
        """Training path: expected disparity ``(B, H, W)`` of all four decoders, coarsest first
        (the expectations of :meth:`training_distributions`)."""
        return [expected_disparity(probabilities, bin_spacing=TRAINING_BIN_SPACING)
                for probabilities in self.training_distributions(left, right, max_disparity=max_disparity)]

    def training_distributions(self, left: torch.Tensor, right: torch.Tensor, *,
                               max_disparity: int) -> Iterator[torch.Tensor]:
        """Lazily yield each decoder's probabilities ``(B, max_disparity / 16, H, W)`` (float32,
        bins :data:`TRAINING_BIN_SPACING` px apart) at the input resolution, coarsest first.

        Every cost volume is upsampled to ``max_disparity / 16`` bins at full resolution before
        the softmax, as the published training code does for its multi-scale loss.
        """
        size = left.shape[-2:]
        num_bins = max_disparity // TRAINING_BIN_SPACING
        for level, features in self._features(left, right, max_disparity=max_disparity, last_level=STAGES[-1]):
            cost = self._decoder(level, "cost", features)
            # Under bf16/fp16 autocast the softmax and the regression still run in float32: a
            # 16-bit softmax over up to 32 bins loses the sub-pixel part of the expectation.
            with torch.autocast(device_type=cost.device.type, enabled=False):
                yield F.softmax(_upsample_cost(cost.float(), num_bins=num_bins, size=size), dim=1)

    def build_volume(self, left: torch.Tensor, right: torch.Tensor, num_bins: int) -> torch.Tensor:
        """The feature volume of one level (see :func:`difference_volume`); a seam for benchmarks."""
        memory_format = torch.channels_last_3d if self.channels_last else torch.contiguous_format
        return difference_volume(left, right, num_bins, memory_format=memory_format)

    def _features(
        self, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int, last_level: int
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """Lazily yield ``(level, aggregated decoder features)`` for levels 0 .. ``last_level``."""
        state = self.first_level(left, right, max_disparity=max_disparity)
        yield 0, state.features
        for level in range(1, last_level + 1):
            state = self.next_level(level, state, max_disparity=max_disparity)
            yield level, state.features

    def first_level(self, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int) -> LevelState:
        """The encoder's backbone and the 1/64 level: the state the finer levels start from."""
        _check_inputs(left, right, max_disparity)
        # Both views go through the encoder as one batch, as in the published network.
        images = torch.cat((left, right), dim=0)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        descriptor, encoder = self.encoder.begin(images)
        return LevelState(encoder=encoder, features=self._aggregate(0, descriptor, None, max_disparity=max_disparity))

    def next_level(self, level: int, state: LevelState, *, max_disparity: int) -> LevelState:
        """Level ``level`` (1, 2, 3) from the state after ``level - 1``: the encoder's next
        descriptor (computed only now: the encoder is lazy too), its volume, aggregated with the
        coarser level's upsampled features."""
        descriptor, encoder = self.encoder.advance(level, state.encoder)
        return LevelState(encoder=encoder, features=self._aggregate(level, descriptor, state.features,
                                                                    max_disparity=max_disparity))

    def _aggregate(self, level: int, descriptor: torch.Tensor, coarser: torch.Tensor | None, *,
                   max_disparity: int) -> torch.Tensor:
        """Decoder ``level``'s features from the pair's ``descriptor`` (left and right stacked on
        the batch) and the coarser level's features (None at level 0)."""
        batch = descriptor.shape[0] // 2
        volume = self.build_volume(descriptor[:batch], descriptor[batch:], max_disparity // DESCRIPTOR_SCALES[level])
        if coarser is not None:
            volume = torch.cat((self._decoder(level - 1, "upsample", coarser), volume), dim=1)
        return self._decoder(level, "aggregate", volume)

    def _decoder(self, level: int, method: str, tensor: torch.Tensor) -> torch.Tensor:
        """``decoders[level].<method>(tensor)``, the 1/64 decoder in float32 under autocast.

        On the CPU (torch 2.13, oneDNN, 2 threads) bf16 gave NaN weight gradients in the 1/64
        decoder now and then (2 bins at a 128 px range); it costs under 1 % of the network.
        """
        call = getattr(self.decoders[level], method)
        if level != 0 or not torch.is_autocast_enabled(tensor.device.type):
            return call(tensor)
        with torch.autocast(device_type=tensor.device.type, enabled=False):
            return call(tensor.float())


def _upsample_cost(cost: torch.Tensor, *, num_bins: int, size: tuple[int, int] | torch.Size) -> torch.Tensor:
    """Cost ``(B, D, h, w)`` -> ``(B, num_bins, H, W)``: bilinear in space, linear in bins."""
    if cost.shape[1] == num_bins:
        # Same as the published trilinear call when the bin count does not change.
        return F.interpolate(cost, size=tuple(size), mode="bilinear", align_corners=False)
    upsampled = F.interpolate(cost.unsqueeze(1), size=(num_bins, *size), mode="trilinear", align_corners=False)
    return upsampled.squeeze(1)


def _check_inputs(left: torch.Tensor, right: torch.Tensor, max_disparity: int) -> None:
    if left.ndim != 4 or left.shape[1] != 3:
        raise ValueError(f"expected left images of shape (B, 3, H, W), got {tuple(left.shape)}")
    if right.shape != left.shape:
        raise ValueError(f"left and right differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
    height, width = left.shape[-2:]
    for name, value in (("height", height), ("width", width), ("max_disparity", max_disparity)):
        if value % SIZE_MULTIPLE or value < MIN_SIZE:
            raise ValueError(f"{name} must be a multiple of {SIZE_MULTIPLE} and at least {MIN_SIZE}, got {value}")


def device_clock(device: torch.device) -> float:
    """Wall-clock seconds, after waiting for queued GPU work on ``device``."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()
