"""hsm_ros: anytime Hierarchical Stereo Matching, coarse-to-fine disparity within a deadline.

Library API (no ROS): :class:`StereoMatcher` for image pairs, :mod:`hsm_ros.model` for the
network, :mod:`hsm_ros.checkpoint` for weights, :mod:`hsm_ros.deadline` for the anytime rule
(:class:`AnytimeRun`, :class:`StageCostEstimator`, :class:`ScaleStagePlanner`) and
:mod:`hsm_ros.calibration` for a checkpoint's accuracy table.
"""

from .openmp import set_spin_default

set_spin_default()  # before the imports below load torch, and libgomp with it

from .calibration import AccuracyTable, AccuracyTableError, find_table
from .checkpoint import CheckpointError, load_checkpoint, load_network, save_checkpoint
from .deadline import AnytimeRun, ScaleStagePlanner, StageCostEstimator
from .matcher import MatchResult, StereoMatcher, network_max_disparity

__all__ = [
    "AccuracyTable",
    "AccuracyTableError",
    "AnytimeRun",
    "CheckpointError",
    "MatchResult",
    "ScaleStagePlanner",
    "StageCostEstimator",
    "StereoMatcher",
    "find_table",
    "load_checkpoint",
    "load_network",
    "network_max_disparity",
    "save_checkpoint",
]
