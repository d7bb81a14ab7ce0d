"""Weights between two checkpoints of one network: the fine-tuned weights pulled back towards the
ones they started from (WiSE-FT, Wortsman et al., CVPR 2022), which keeps what the start did well
on data the fine-tune never saw while keeping most of what the fine-tune bought."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ..anytime.calibration import file_sha256
from ..checkpoint import load_checkpoint, load_network, save_checkpoint


def blend_state(start: dict[str, torch.Tensor], tuned: dict[str, torch.Tensor], *, share: float
                ) -> dict[str, torch.Tensor]:
    """``(1 - share) start + share tuned`` for every floating-point tensor (``share`` 0 = ``start``,
    1 = ``tuned``); integer buffers (batch norm's step counts) are ``tuned``'s. The two must hold
    the same keys and shapes: a ValueError names the first that differs."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    if start.keys() != tuned.keys():
        raise ValueError(f"the checkpoints hold different tensors: {sorted(start.keys() ^ tuned.keys())[:5]}")
    blended = {}
    for key, value in tuned.items():
        if start[key].shape != value.shape:
            raise ValueError(f"{key}: shape {tuple(start[key].shape)} against {tuple(value.shape)}")
        blended[key] = torch.lerp(start[key].to(value.dtype), value, share) if value.is_floating_point() else value
    return blended


def blend_checkpoints(start: str | os.PathLike[str], tuned: str | os.PathLike[str], *, share: float,
                      out: str | os.PathLike[str]) -> Path:
    """Write to ``out`` the weights :func:`blend_state` makes of the checkpoints ``start`` and
    ``tuned``, with ``tuned``'s metadata and a ``blend`` record (both files' SHA-256, ``share``)."""
    start_state, _ = load_checkpoint(start)
    network, metadata = load_network(tuned)
    network.load_state_dict(blend_state(start_state, network.state_dict(), share=share))
    record: dict[str, Any] = {"start": str(start), "start_sha256": file_sha256(start), "tuned": str(tuned),
                              "tuned_sha256": file_sha256(tuned), "share": share}
    save_checkpoint(out, network, metadata={**metadata, "blend": record})
    return Path(out)
