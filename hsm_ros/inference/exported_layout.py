"""The layout of an ``hsm_export`` directory, free of torch and ONNX: where each set and stage
graph lives, what every graph's metadata holds, and the names of each stage's inputs and outputs
(what one stage hands on to the next)."""

from __future__ import annotations

import os
from pathlib import Path

from ..model.layout import DESCRIPTOR_SCALES, STAGES

#: What every graph's metadata holds (``metadata_props``, JSON values).
METADATA_KEYS = ("hsm_ros.format", "hsm_ros.stage", "hsm_ros.max_disparity", "hsm_ros.input_size",
                 "hsm_ros.image_size", "hsm_ros.bin_spacing",
                 "hsm_ros.normalisation", "hsm_ros.validated_ranges", "hsm_ros.weights", "hsm_ros.weights_sha256",
                 "hsm_ros.weights_metadata", "hsm_ros.accuracy_table", "hsm_ros.inputs", "hsm_ros.outputs")
#: ``hsm_ros.format``'s value: the layout of the graphs' inputs, outputs and metadata.
FORMAT = "hsm_ros-stages-2"


def stage_file(directory: str | os.PathLike[str], stage: int) -> Path:
    """Where stage ``stage``'s graph lives in an export directory."""
    return Path(directory) / f"stage_{stage}.onnx"


def variant_directory(directory: str | os.PathLike[str], *, input_size: tuple[int, int], max_disparity: int) -> Path:
    """Where an export directory keeps the stages for network inputs of ``input_size`` (H, W) at
    ``max_disparity`` network pixels: ``DIR/<W>x<H>_<max_disparity>px``."""
    return Path(directory) / f"{input_size[1]}x{input_size[0]}_{max_disparity}px"


#: The images stage 1 takes: ImageNet-normalised ``(1, 3, H, W)``, H and W multiples of 64.
IMAGE_INPUTS = ("left", "right")
#: What every stage returns first: ``(1, H, W)`` disparity (pixels) and entropy (nats).
ANSWER_OUTPUTS = ("disparity", "entropy")


def carry_names(level: int) -> tuple[str, ...]:
    """The tensors handed on after ``level`` (1 or 2): the encoder's upward path, the backbone
    maps the finer levels still fuse (finest first, named by scale) and the level's features;
    each name carries the level (a graph's input and output names must differ)."""
    skips = tuple(f"skip_1_{DESCRIPTOR_SCALES[finer]}" for finer in range(STAGES[-1], level, -1))
    return tuple(f"level{level}_{name}" for name in ("path", *skips, "features"))


def stage_inputs(stage: int) -> tuple[str, ...]:
    """The input names of stage ``stage``'s graph."""
    return IMAGE_INPUTS if stage == STAGES[1] else carry_names(stage - 1)


def stage_outputs(stage: int) -> tuple[str, ...]:
    """The output names of stage ``stage``'s graph: the answer, then what the next stage takes."""
    return ANSWER_OUTPUTS + (carry_names(stage) if stage < STAGES[-1] else ())
