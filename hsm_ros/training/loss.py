"""The paper's multi-scale loss on expected disparity at all four scales."""

from __future__ import annotations

import torch
from torch.nn import functional as F

#: Weights of the 1/64, 1/32, 1/16, 1/8 predictions: L = L1 + L2/4 + L3/16 + L4/64 with L1 the
#: finest, normalised to sum 1 as the published training code does (64/85, 16/85, 4/85, 1/85).
SCALE_WEIGHTS = (1 / 85, 4 / 85, 16 / 85, 64 / 85)


def valid_mask(target: torch.Tensor, *, max_disparity: int) -> torch.Tensor:
    """Pixels with ground truth inside the searched range."""
    return torch.isfinite(target) & (target >= 0) & (target < max_disparity)


def multiscale_loss(predictions: list[torch.Tensor], target: torch.Tensor, *, max_disparity: int
                    ) -> tuple[torch.Tensor, list[float]]:
    """Weighted smooth-L1 over valid pixels; ``predictions`` coarsest first, each ``(B, H, W)``.

    Returns the loss and each scale's unweighted term (for logging).
    """
    if len(predictions) != len(SCALE_WEIGHTS):
        raise ValueError(f"expected {len(SCALE_WEIGHTS)} predictions, got {len(predictions)}")
    mask = valid_mask(target, max_disparity=max_disparity)
    if not mask.any():
        sums = [prediction.sum() for prediction in predictions]
        zero = sum(sums[1:], sums[0]) * 0.0  # a tensor start: sum()'s own start is the int 0
        return zero, [0.0] * len(predictions)
    terms = [F.smooth_l1_loss(prediction[mask], target[mask]) for prediction in predictions]
    weighted = [weight * term for weight, term in zip(SCALE_WEIGHTS, terms)]
    loss = sum(weighted[1:], weighted[0])  # a tensor start: sum()'s own start is the int 0
    return loss, [float(term.detach()) for term in terms]
