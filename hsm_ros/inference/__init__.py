"""The inference core, no ROS: :class:`StereoMatcher` (images -> the network's stages, on torch or
exported stages), the weights it loads (:mod:`.checkpoint`), which backend runs them
(:mod:`.backends`) and in which precision on this machine (:mod:`.precision`).

Each name loads its module on first use (PEP 562): the precision rules and the parameter table
that reads them load without torch.
"""

from __future__ import annotations

from ..lazy import lazy_exports

#: Public name -> the module (of this package) that defines it.
_EXPORTS = {
    "CheckpointError": "checkpoint",
    "MatchResult": "matcher",
    "StereoMatcher": "matcher",
    "Weights": "checkpoint",
    "load_checkpoint": "checkpoint",
    "load_network": "checkpoint",
    "network_max_disparity": "matcher",
    "resolve_backend": "backends",
    "resolve_precision": "precision",
    "save_checkpoint": "checkpoint",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
