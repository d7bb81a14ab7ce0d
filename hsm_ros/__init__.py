"""hsm_ros: anytime Hierarchical Stereo Matching, coarse-to-fine disparity within a deadline.

Library API (no ROS): :class:`StereoMatcher` for image pairs, :mod:`hsm_ros.model` for the
network, :mod:`hsm_ros.inference.checkpoint` for weights, :mod:`hsm_ros.anytime` for the anytime rule
(:class:`AnytimeController`, :class:`AnytimeSettings`, :class:`AnytimeRun`,
:class:`StageCostEstimator`, :class:`ScaleStagePlanner`) and a checkpoint's accuracy table
(:class:`AccuracyTable`).

Each name loads its module on first use (PEP 562), so that a tool that builds no network never
pays for importing torch.
"""

from __future__ import annotations

from .lazy import lazy_exports
from .openmp import set_spin_default

set_spin_default()  # before anything loads torch, and libgomp with it

#: Public name -> the module that defines it.
_EXPORTS = {
    "AccuracyTable": "anytime",
    "AccuracyTableError": "anytime",
    "AnytimeController": "anytime",
    "AnytimeRun": "anytime",
    "AnytimeSettings": "anytime",
    "CheckpointError": "inference.checkpoint",
    "MatchResult": "inference.matcher",
    "ScaleStagePlanner": "anytime",
    "StageCostEstimator": "anytime",
    "StereoMatcher": "inference.matcher",
    "Weights": "inference.checkpoint",
    "find_table": "anytime",
    "load_checkpoint": "inference.checkpoint",
    "load_network": "inference.checkpoint",
    "network_max_disparity": "inference.matcher",
    "save_checkpoint": "inference.checkpoint",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
