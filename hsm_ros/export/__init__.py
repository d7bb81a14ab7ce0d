"""Each stage of the network as its own ONNX graph (``hsm_export``), and the graphs run by ONNX
Runtime behind the network's stage interface (``backend: onnxruntime``)."""

from .exporter import METADATA_KEYS, OPSET, export_stages, stage_file, variant_directory
from .graphs import StageGraph, carry_names, stage_inputs, stage_outputs

__all__ = ["METADATA_KEYS", "OPSET", "StageGraph", "carry_names", "export_stages", "stage_file",
           "stage_inputs", "stage_outputs", "variant_directory"]
