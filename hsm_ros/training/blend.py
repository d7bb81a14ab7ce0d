"""Weights made of other checkpoints of one network: the fine-tuned weights pulled back towards the
ones they started from (WiSE-FT, Wortsman et al., CVPR 2022), which keeps what the start did well
on data the fine-tune never saw while keeping most of what the fine-tune bought; and the mean of
a run's snapshots (a uniform "model soup", Wortsman et al., ICML 2022, over one run's path, as
stochastic weight averaging takes it), which averages out how far one snapshot strays from the
next."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ..anytime.calibration import file_sha256
from ..inference.checkpoint import load_checkpoint, load_network, save_checkpoint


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


def soup_checkpoints(paths: list[Path], *, out: str | os.PathLike[str]) -> Path:
    """Write to ``out`` the mean of the checkpoints ``paths`` (floating-point tensors averaged,
    integer buffers the last one's), with the last one's metadata and a ``soup`` record (each
    file and its SHA-256). A ValueError for fewer than two, or checkpoints that do not match."""
    if len(paths) < 2:
        raise ValueError(f"a soup needs at least two checkpoints, got {len(paths)}")
    network, metadata = load_network(paths[-1])
    mean = network.state_dict()
    for count, path in enumerate(paths[:-1], start=2):
        state, _ = load_checkpoint(path)
        mean = blend_state(state, mean, share=(count - 1) / count)  # the running mean over ``count`` files
    network.load_state_dict(mean)
    record = [{"path": str(path), "sha256": file_sha256(path)} for path in paths]
    save_checkpoint(out, network, metadata={**metadata, "soup": record})
    return Path(out)
