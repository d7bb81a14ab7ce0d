"""4D feature volume: absolute difference of left and disparity-shifted right descriptors."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def difference_volume(
    left: torch.Tensor,
    right: torch.Tensor,
    num_bins: int,
    *,
    memory_format: torch.memory_format = torch.contiguous_format,
) -> torch.Tensor:
    """Build the feature volume ``|left(x) - right(x - d)|`` for ``d = 0 .. num_bins - 1``.

    ``left`` and ``right`` are ``(B, C, H, W)`` descriptors of one pyramid level; the result is
    ``(B, C, num_bins, H, W)``, zero where ``x < d`` (the right view has no pixel there).
    One vectorised operation: a sliding window over the zero-padded right descriptor. The
    result is laid out in ``memory_format`` (``torch.channels_last_3d`` for the fast path).
    """
    if left.shape != right.shape:
        raise ValueError(f"left and right descriptors differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
    if num_bins < 1:
        raise ValueError(f"num_bins must be at least 1, got {num_bins}")
    width = left.shape[-1]
    # windows[..., x, k] = right[..., x + k - (num_bins - 1)], i.e. disparity d = num_bins - 1 - k.
    windows = F.pad(right, (num_bins - 1, 0)).unfold(-1, num_bins, 1)
    volume = (left.unsqueeze(-1) - windows).abs_()
    column = torch.arange(width, device=left.device).unsqueeze(1)
    window_index = torch.arange(num_bins, device=left.device).unsqueeze(0)
    volume.masked_fill_(column + window_index < num_bins - 1, 0.0)
    return volume.flip(-1).permute(0, 1, 4, 2, 3).contiguous(memory_format=memory_format)
