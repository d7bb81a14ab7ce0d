"""Convolution units and residual blocks shared by the encoder and the decoders.

Every convolution that is followed by batch norm is a unit with two children, ``conv`` and
``bn``, so that the checkpoint key mapping (``hsm_ros.inference.checkpoint``) is one rule per unit.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

#: Slope of the leaky ReLU used throughout the 2D encoder (the published network's choice).
LEAKY_SLOPE = 0.1


class Conv2dBN(nn.Module):
    """2D convolution (no bias, "same" padding) + batch norm, optionally + LeakyReLU(0.1).

    Input ``(B, in_channels, H, W)``, output ``(B, out_channels, H / stride, W / stride)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int = 3,
        stride: int = 1,
        activation: bool = True,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=False
        )
        self.bn: nn.BatchNorm2d | nn.Identity = nn.BatchNorm2d(out_channels)  # Identity once folded (optimise_for_inference)
        self.activation = activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.conv(x))
        return F.leaky_relu(x, LEAKY_SLOPE) if self.activation else x


class Conv3dBN(nn.Module):
    """3D convolution (no bias, "same" padding) + batch norm, no activation.

    Input ``(B, in_channels, D, H, W)``; ``stride`` is ``(disparity, height, width)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int = 3,
        stride: tuple[int, int, int] = (1, 1, 1),
    ) -> None:
        super().__init__()
        self.conv = nn.Conv3d(
            in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=False
        )
        self.bn: nn.BatchNorm3d | nn.Identity = nn.BatchNorm3d(out_channels)  # Identity once folded (optimise_for_inference)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class ResidualBlock2d(nn.Module):
    """Residual block of the encoder backbone: two 3x3 conv units and a 1x1 shortcut.

    Input ``(B, in_channels, H, W)``, output ``(B, out_channels, H / stride, W / stride)``.
    """

    def __init__(self, in_channels: int, out_channels: int, *, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = Conv2dBN(in_channels, out_channels, stride=stride)
        self.conv2 = Conv2dBN(out_channels, out_channels, activation=False)
        self.shortcut = (
            Conv2dBN(in_channels, out_channels, kernel_size=1, stride=stride, activation=False)
            if stride != 1 or in_channels != out_channels
            else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = x if self.shortcut is None else self.shortcut(x)
        # No activation after the sum: the published network leaves it out, and its
        # checkpoints were trained that way.
        return self.conv2(self.conv1(x)) + residual


class DisparityStridedProjection(nn.Module):
    """1x1x1 projection that subsamples the disparity axis by ``disparity_stride``.

    Input ``(B, in_channels, D, H, W)``, output ``(B, out_channels, ceil(D / stride), H, W)``.
    """

    def __init__(self, in_channels: int, out_channels: int, *, disparity_stride: int) -> None:
        super().__init__()
        # A 2D convolution over (D, H*W) rather than a 3D one: the published checkpoints store
        # this projection as Conv2d + BatchNorm2d weights, so we keep their shapes.
        self.conv = nn.Conv2d(in_channels, out_channels, 1, stride=(disparity_stride, 1), bias=False)
        self.bn: nn.BatchNorm2d | nn.Identity = nn.BatchNorm2d(out_channels)  # Identity once folded (optimise_for_inference)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, channels, bins, height, width = x.shape
        x = self.bn(self.conv(x.reshape(batch, channels, bins, height * width)))
        return x.reshape(batch, x.shape[1], x.shape[2], height, width)


class ResidualBlock3d(nn.Module):
    """Residual conv3D block of a decoder: two 3x3x3 conv units, ReLU, optional projection.

    Input ``(B, in_channels, D, H, W)``, output ``(B, out_channels, D / disparity_stride, H, W)``.
    """

    def __init__(self, in_channels: int, out_channels: int, *, disparity_stride: int = 1) -> None:
        super().__init__()
        self.conv1 = Conv3dBN(in_channels, out_channels, stride=(disparity_stride, 1, 1))
        self.conv2 = Conv3dBN(out_channels, out_channels)
        self.shortcut = (
            DisparityStridedProjection(in_channels, out_channels, disparity_stride=disparity_stride)
            if disparity_stride != 1 or in_channels != out_channels
            else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = x if self.shortcut is None else self.shortcut(x)
        return F.relu(residual + self.conv2(F.relu(self.conv1(x))))


def pyramid_pool_sizes(smallest_extent: int) -> list[int]:
    """The four pooling factors of a pyramid pooling module, finest first.

    The published network spaces them evenly from 1 to ``smallest_extent // 2`` and truncates
    to integers (``numpy.linspace(1, smallest_extent // 2, 4, dtype=int)``); factor ``p``
    averages over windows of ``extent // p`` along every axis.
    """
    top = smallest_extent // 2
    if top < 1:
        raise ValueError(
            f"pyramid pooling needs every axis of its input to be at least 2, got {smallest_extent};"
            " images must be at least 128 pixels high and wide and max_disparity at least 128"
        )
    return [int(1 + index * (top - 1) / 3) for index in range(4)]
