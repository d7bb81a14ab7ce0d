"""Weights -> one ONNX graph per stage (``hsm_export``): ``stage_1.onnx`` .. ``stage_3.onnx`` in
a directory per network input size and search range (:func:`variant_directory`) under the export
directory, each checked by ``onnx.checker`` with its shapes inferred, and carrying in its metadata
what a runtime needs to feed and trust it (:data:`METADATA_KEYS`).

The graphs are static: one network input size (the padded image size, multiples of 64) and one
search range per set. The search range sets the number of disparity bins, and the size the
windows of the pyramid pooling (a fraction of each map's extent, as the published network
computes them), which ONNX's AveragePool takes as constants. The graphs are the eager network
with batch norm folded (the fast CPU backend's oneDNN convolutions and memory layouts are torch's
own, not operators of a graph).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from ..inference.checkpoint import Weights
from ..inference.exported_layout import (
    FORMAT,
    METADATA_KEYS,
    stage_file,
    stage_inputs,
    stage_outputs,
    variant_directory,
)
from ..model import InferenceOptions, optimise_for_inference
from ..model.layout import MIN_SIZE, SIZE_MULTIPLE, STAGES, stage_num_bins
from .graphs import StageGraph

#: The ONNX opset of the graphs (ONNX Runtime 1.16+, TensorRT 8.6+).
OPSET = 18
def export_stages(weights: Weights, directory: str | os.PathLike[str], *, max_disparity: int,
                  input_size: tuple[int, int], image_size: tuple[int, int] | None = None) -> list[Path]:
    """Write the three stage graphs of ``weights`` for network inputs of ``input_size`` (H, W)
    at ``max_disparity`` network pixels to their :func:`variant_directory` under ``directory``;
    returns their paths. All three must be multiples of 64, at least 128 (ValueError naming the
    one that is not). ``image_size`` (H, W), the camera images they are for, goes into the
    metadata (what a node warms up on)."""
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch's exporter needs it)
    except ImportError as error:
        raise ValueError(f"exporting needs onnx and onnxscript ({error}): pip install 'hsm_ros[export]'") from error

    for name, value in (("height", input_size[0]), ("width", input_size[1]), ("max_disparity", max_disparity)):
        if value % SIZE_MULTIPLE or value < MIN_SIZE:
            raise ValueError(f"{name} must be a multiple of {SIZE_MULTIPLE} and at least {MIN_SIZE}, got {value}")
    directory = variant_directory(directory, input_size=input_size, max_disparity=max_disparity)
    directory.mkdir(parents=True, exist_ok=True)
    network = optimise_for_inference(weights.network(), InferenceOptions(onednn_conv3d=False, channels_last=False))
    carried: dict[str, torch.Tensor] = {name: torch.zeros(1, 3, *input_size) for name in stage_inputs(1)}
    written = []
    for stage in STAGES[1:]:
        graph = StageGraph(network, stage=stage, max_disparity=max_disparity).eval()
        example = tuple(carried[name] for name in stage_inputs(stage))
        with torch.no_grad(), _quiet_exporter():
            outputs = graph(*example)
            program = torch.onnx.export(graph, example, dynamo=True, opset_version=OPSET, verbose=False,
                                        input_names=list(stage_inputs(stage)),
                                        output_names=list(stage_outputs(stage)))
        carried.update(zip(stage_outputs(stage), outputs))
        assert program is not None
        model = program.model_proto
        metadata = _metadata(weights, stage=stage, max_disparity=max_disparity, input_size=input_size,
                             image_size=image_size)
        for key, text in metadata.items():
            model.metadata_props.add(key=key, value=text)
        path = stage_file(directory, stage)
        onnx.save(model, path)
        onnx.checker.check_model(str(path), full_check=True)  # opset, types and inferred shapes
        written.append(path)
    return written


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """torch's exporter without its chatter: its log (operators of packages we do not use, such as
    torchvision's) below errors, and its deprecation warnings about its own internals."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        logger.setLevel(level)


def _metadata(weights: Weights, *, stage: int, max_disparity: int, input_size: tuple[int, int],
              image_size: tuple[int, int] | None) -> dict[str, str]:
    """A graph's ``metadata_props`` (:data:`METADATA_KEYS`), every value JSON."""
    values: dict[str, Any] = {
        "hsm_ros.format": FORMAT, "hsm_ros.stage": stage, "hsm_ros.max_disparity": max_disparity,
        "hsm_ros.input_size": list(input_size), "hsm_ros.image_size": None if image_size is None else list(image_size),
        "hsm_ros.bin_spacing": max_disparity / stage_num_bins(stage, max_disparity),
        "hsm_ros.normalisation": {"mean": list(weights.normalisation.mean), "std": list(weights.normalisation.std)},
        "hsm_ros.validated_ranges": None if weights.validated_ranges is None else list(weights.validated_ranges),
        "hsm_ros.weights": None if weights.path is None else weights.path.name,
        "hsm_ros.weights_sha256": weights.sha256,
        # What the exported backends read of the weights in place of the file (which needs torch):
        # the checkpoint's own metadata and the accuracy table that scale_policy auto chooses by.
        "hsm_ros.weights_metadata": dict(weights.metadata),
        "hsm_ros.accuracy_table": None if weights.accuracy_table is None else weights.accuracy_table.to_json(),
        "hsm_ros.inputs": list(stage_inputs(stage)), "hsm_ros.outputs": list(stage_outputs(stage)),
    }
    assert tuple(values) == METADATA_KEYS
    return {key: json.dumps(value) for key, value in values.items()}
