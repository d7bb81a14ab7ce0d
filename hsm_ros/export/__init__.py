"""Each stage of the network as its own ONNX graph (``hsm_export``): the stage graphs
(:mod:`.graphs`) and the exporter that writes them with their metadata (:mod:`.exporter`). The
directory's layout and the runtimes that run the graphs are the inference core's
(:mod:`hsm_ros.inference.exported_layout`, :mod:`hsm_ros.inference.exported`), free of torch.

Each name loads its module on first use (PEP 562).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_exports

if TYPE_CHECKING:  # the names for type checkers; at run time __getattr__ loads them
    from .exporter import OPSET, export_stages  # noqa: F401
    from .graphs import StageGraph  # noqa: F401

#: Public name -> the module that defines it.
_EXPORTS = {
    "OPSET": "exporter",
    "StageGraph": "graphs",
    "export_stages": "exporter",
}

__all__ = list(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
