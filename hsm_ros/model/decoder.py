"""Conv3D decoder blocks of the hierarchical pipeline (paper Sec. 3.2-3.3)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .layers import Conv3dBN, ResidualBlock3d, pyramid_pool_sizes


class VolumetricPyramidPooling(nn.Module):
    """Pyramid pooling over the whole 4D volume (disparity and space).

    Input and output ``(B, C, D, H, W)``. Branch ``i`` average-pools with windows of
    ``extent // p_i`` on every axis, applies a 1x1x1 conv unit and is trilinearly upsampled
    back; output = ``relu((x + 0.25 * sum(branches)) / 2)``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(Conv3dBN(channels, channels, kernel_size=1) for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-3:]
        # Unlike the 2D SPP, the published network gives the finest pool size to the first branch.
        pool_sizes = pyramid_pool_sizes(min(size))
        total = x
        # torch has no bfloat16 CPU kernel for avg_pool3d on this layout: pool in float32 (cheap
        # next to the convolutions) and go on in the input's precision.
        pooling_input = x.float() if x.dtype == torch.bfloat16 and x.device.type == "cpu" else x
        for branch, pool_size in zip(self.branches, pool_sizes):
            window = tuple(extent // pool_size for extent in size)
            pooled = branch(F.avg_pool3d(pooling_input, window, stride=window).to(x.dtype))
            total = total + 0.25 * F.interpolate(pooled, size=size, mode="trilinear", align_corners=False)
        return F.relu(total / 2.0)


class CostHead(nn.Module):
    """Features ``(B, C, D, H, W)`` -> matching cost ``(B, D, H, W)`` (higher = more likely)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.hidden = Conv3dBN(channels, channels)
        self.output = nn.Conv3d(channels, 1, 3, padding=1, bias=True)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.output(F.relu(self.hidden(features))).squeeze(1)


class VolumeUpsampler(nn.Module):
    """Trilinear 2x upsampling of a feature volume and a conv unit that halves its channels.

    Input ``(B, C, D, H, W)``, output ``(B, C / 2, 2D, 2H, 2W)``: the half that is
    concatenated with the next finer feature volume.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = Conv3dBN(channels, channels // 2)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        upsampled = F.interpolate(features, scale_factor=2.0, mode="trilinear", align_corners=False)
        return F.relu(self.conv(upsampled))


class DecoderBlock(nn.Module):
    """One level of the coarse-to-fine decoder.

    ``aggregate`` runs ``num_blocks`` residual conv3D blocks (the first strided by
    ``disparity_stride`` along disparity) and, with ``pyramid_pooling``, volumetric pyramid
    pooling: ``(B, in_channels, D, H, W)`` -> ``(B, channels, D / disparity_stride, H, W)``.
    ``cost`` turns those features into a cost volume ``(B, D', H, W)``; ``upsample`` (only with
    ``upsample=True``) prepares them for the next finer level.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        channels: int,
        num_blocks: int,
        disparity_stride: int = 1,
        pyramid_pooling: bool = False,
        upsample: bool = False,
    ) -> None:
        super().__init__()
        self.blocks = nn.Sequential(
            ResidualBlock3d(in_channels, channels, disparity_stride=disparity_stride),
            *(ResidualBlock3d(channels, channels) for _ in range(num_blocks - 1)),
        )
        self.pyramid_pooling = VolumetricPyramidPooling(channels) if pyramid_pooling else None
        self.cost_head = CostHead(channels)
        self.upsampler = VolumeUpsampler(channels) if upsample else None

    def aggregate(self, volume: torch.Tensor) -> torch.Tensor:
        features = self.blocks(volume)
        return features if self.pyramid_pooling is None else self.pyramid_pooling(features)

    def cost(self, features: torch.Tensor) -> torch.Tensor:
        return self.cost_head(features)

    def upsample(self, features: torch.Tensor) -> torch.Tensor:
        if self.upsampler is None:
            raise RuntimeError("this decoder is the finest level and has no upsampling branch")
        return self.upsampler(features)
