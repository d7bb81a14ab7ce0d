"""The HSM network in pure PyTorch: no ROS, no file I/O."""

from .inference import InferenceOptions, OneDnnConv3d, optimise_for_inference
from .network import MIN_SIZE, SIZE_MULTIPLE, STAGE_SCALES, STAGES, HSMNet, StageOutput

__all__ = [
    "HSMNet",
    "InferenceOptions",
    "MIN_SIZE",
    "OneDnnConv3d",
    "SIZE_MULTIPLE",
    "STAGES",
    "STAGE_SCALES",
    "StageOutput",
    "optimise_for_inference",
]
