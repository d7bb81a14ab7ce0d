"""The HSM network in pure PyTorch: no ROS, no file I/O.

Each name loads its module on first use (PEP 562): the pyramid's layout
(:mod:`hsm_ros.model.layout`: stages, scales, sizes) without torch, for the exported backends of
an installation that has none.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

if TYPE_CHECKING:  # the names for type checkers; at run time __getattr__ loads them
    from .inference import InferenceOptions, OneDnnConv3d, optimise_for_inference  # noqa: F401
    from .layout import MIN_SIZE, SIZE_MULTIPLE, STAGE_SCALES, STAGES, StageArrays  # noqa: F401
    from .network import HSMNet, StageOutput  # noqa: F401

#: Public name -> the module that defines it.
_EXPORTS = {
    "HSMNet": "network",
    "InferenceOptions": "inference",
    "MIN_SIZE": "layout",
    "OneDnnConv3d": "inference",
    "SIZE_MULTIPLE": "layout",
    "STAGES": "layout",
    "STAGE_SCALES": "layout",
    "StageArrays": "layout",
    "StageOutput": "network",
    "optimise_for_inference": "inference",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
