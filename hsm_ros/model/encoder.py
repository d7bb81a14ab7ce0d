"""Feature pyramid encoder: a ResNet "butterfly" with spatial pyramid pooling (paper Sec. 3.1)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .layers import Conv2dBN, ResidualBlock2d, pyramid_pool_sizes

#: Channels of the descriptors, coarsest (1/64) first.
DESCRIPTOR_CHANNELS = (32, 16, 16, 16)


class SpatialPyramidPooling(nn.Module):
    """SPP at the coarsest resolution: four average-pooled branches summed into the input.

    Input and output ``(B, C, H, W)``. Each branch pools with a window of ``extent // p``,
    applies a 1x1 conv unit and is bilinearly upsampled back;
    output = ``relu((x + 0.25 * sum(branches)) / 2)``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(Conv2dBN(channels, channels, kernel_size=1) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        # The published network gives the coarsest pooling (largest window) to the first branch.
        pool_sizes = pyramid_pool_sizes(min(height, width))[::-1]
        total = x
        for branch, pool_size in zip(self.branches, pool_sizes):
            window = (height // pool_size, width // pool_size)
            pooled = branch(F.avg_pool2d(x, window, stride=window))
            total = total + 0.25 * F.interpolate(pooled, size=(height, width), mode="bilinear", align_corners=False)
        return F.relu(total / 2.0)


class UpsampleConv(nn.Module):
    """Nearest-neighbour 2x upsampling followed by a 3x3 conv unit.

    Input ``(B, in_channels, H, W)``, output ``(B, out_channels, 2H, 2W)``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = Conv2dBN(in_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


@dataclass(frozen=True)
class EncoderState:
    """The encoder between two levels, for a batch of images: ``path``, the upward path's map
    at the level just described (128 or 64 channels), and ``skips``, the backbone maps the finer
    levels still fuse, finest first (1/8, 1/16, 1/32 after the 1/64 level; one fewer per level)."""

    path: torch.Tensor
    skips: tuple[torch.Tensor, ...]


class FeaturePyramidEncoder(nn.Module):
    """Image ``(B, 3, H, W)`` (H, W multiples of 64) -> descriptors at 1/64, 1/32, 1/16, 1/8.

    Returns a tuple of four maps, coarsest first, with ``DESCRIPTOR_CHANNELS`` channels
    (32, 16, 16, 16). The backbone descends to 1/64 through four strided residual blocks; SPP
    runs at 1/64; a decoder with skip connections climbs back to 1/8.
    """

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            Conv2dBN(3, 16, stride=2),
            Conv2dBN(16, 16),
            Conv2dBN(16, 32),
        )
        # Strided residual blocks: 1/4 -> 1/8, 1/16, 1/32, 1/64.
        self.residual_blocks = nn.ModuleList(
            ResidualBlock2d(in_channels, out_channels, stride=2)
            for in_channels, out_channels in ((32, 64), (64, 128), (128, 128), (128, 128))
        )
        self.spatial_pyramid_pooling = SpatialPyramidPooling(128)
        # Upward path: 1/64 -> 1/32 -> 1/16 -> 1/8, each fused with the backbone's skip.
        self.up_convs = nn.ModuleList(UpsampleConv(128, 64) for _ in range(3))
        self.fuse_convs = nn.ModuleList(
            (Conv2dBN(128 + 64, 128), Conv2dBN(128 + 64, 128), Conv2dBN(64 + 64, 64))
        )
        self.projections = nn.ModuleList(
            Conv2dBN(in_channels, out_channels, kernel_size=1)
            for in_channels, out_channels in zip((128, 128, 128, 64), DESCRIPTOR_CHANNELS)
        )

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        coarsest, coarse, fine, finest = self.levels(image)
        return coarsest, coarse, fine, finest

    def levels(self, image: torch.Tensor) -> Iterator[torch.Tensor]:
        """Yield the four descriptors coarsest first, each computed only when asked for.

        The backbone and SPP run before the 1/64 descriptor (:meth:`begin`); each step of the
        upward path (and its projection) runs when the next finer descriptor is requested
        (:meth:`advance`), so a caller that stops after the 1/32 level never pays for the 1/16
        and 1/8 maps.
        """
        descriptor, state = self.begin(image)
        yield descriptor
        for level in range(1, len(self.projections)):
            descriptor, state = self.advance(level, state)
            yield descriptor

    def begin(self, image: torch.Tensor) -> tuple[torch.Tensor, EncoderState]:
        """The backbone and SPP: the 1/64 descriptor and the state the finer levels start from."""
        x = F.max_pool2d(self.stem(image), 3, stride=2, padding=1)
        skips = []
        for block in self.residual_blocks:
            x = block(x)
            skips.append(x)
        x = self.spatial_pyramid_pooling(skips.pop())
        return self.projections[0](x), EncoderState(path=x, skips=tuple(skips))

    def advance(self, level: int, state: EncoderState) -> tuple[torch.Tensor, EncoderState]:
        """One step of the upward path: the descriptor of ``level`` (1, 2, 3: 1/32, 1/16, 1/8)
        from the state after ``level - 1``, and the state after it."""
        if not 1 <= level < len(self.projections) or len(state.skips) != len(self.projections) - level:
            raise ValueError(f"level {level} needs the state after level {level - 1}, got one with "
                             f"{len(state.skips)} skips")
        x = self.fuse_convs[level - 1](torch.cat((state.skips[-1], self.up_convs[level - 1](state.path)), dim=1))
        return self.projections[level](x), EncoderState(path=x, skips=state.skips[:-1])
