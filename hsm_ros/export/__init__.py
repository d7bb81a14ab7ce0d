"""Each stage of the network as its own ONNX graph (``hsm_export``), and the graphs run by ONNX
Runtime, OpenVINO or TensorRT behind the network's stage interface (``backend: onnxruntime``,
``openvino``, ``tensorrt``).

Each name loads its module on first use (PEP 562): the directory layout
(:mod:`hsm_ros.export.layout`) and the runtimes (:mod:`hsm_ros.export.runtime`) without torch,
the exporter with it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

if TYPE_CHECKING:  # the names for type checkers; at run time __getattr__ loads them
    from .exporter import OPSET, export_stages  # noqa: F401
    from .graphs import StageGraph  # noqa: F401
    from .layout import METADATA_KEYS, carry_names, stage_file, stage_inputs, stage_outputs, variant_directory  # noqa: F401

#: Public name -> the module that defines it.
_EXPORTS = {
    "METADATA_KEYS": "layout",
    "OPSET": "exporter",
    "StageGraph": "graphs",
    "carry_names": "layout",
    "export_stages": "exporter",
    "stage_file": "layout",
    "stage_inputs": "layout",
    "stage_outputs": "layout",
    "variant_directory": "layout",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
