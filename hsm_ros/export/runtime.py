"""The exported stages run one after another by ONNX Runtime or OpenVINO (``backend: onnxruntime``,
``openvino``), behind :meth:`HSMNet.stages`' interface, so that the matcher, the deadline rule and
the scale policy run them unchanged: each stage is computed only when the caller asks for it."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..model import STAGES, StageOutput
from ..model.network import STAGE_SCALES
from .exporter import FORMAT, stage_file
from .graphs import stage_inputs, stage_outputs

#: A loaded stage: named input arrays -> named output arrays.
Runner = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


class ExportError(ValueError):
    """An export directory that is not a complete, consistent set of hsm_ros stage graphs."""


def _onnxruntime_runner(path: Path, threads: int) -> Runner:
    """Stage graph ``path`` in an ONNX Runtime CPU session of ``threads`` intra-op threads."""
    try:
        import onnxruntime
    except ImportError as error:
        raise ExportError(f"backend onnxruntime needs ONNX Runtime ({error}): pip install 'hsm_ros[runtime]'") \
            from error
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [node.name for node in session.get_outputs()]
    return lambda inputs: dict(zip(names, session.run(names, inputs)))


def _openvino_runner(path: Path, threads: int) -> Runner:
    """Stage graph ``path`` compiled by OpenVINO for the CPU, fp32, ``threads`` threads."""
    try:
        import openvino
    except ImportError as error:
        raise ExportError(f"backend openvino needs OpenVINO ({error}): pip install 'hsm_ros[openvino]'") from error
    core = openvino.Core()
    compiled = core.compile_model(core.read_model(str(path)), "CPU",
                                  {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32"})
    return lambda inputs: {port.get_any_name(): value for port, value in compiled(inputs).items()}


#: How each exported backend loads a stage graph.
RUNNERS: dict[str, Callable[[Path, int], Runner]] = {"onnxruntime": _onnxruntime_runner,
                                                      "openvino": _openvino_runner}


class ExportedStages:
    """The graphs of an ``hsm_export`` directory, loaded by ``runtime`` (a key of
    :data:`RUNNERS`) for the CPU with ``threads`` threads (default torch's count). The metadata
    of every graph is checked first: format, stage, inputs and outputs, and one search range,
    input size and weights checksum for all three (:class:`ExportError` naming the file otherwise)."""

    def __init__(self, directory: str | os.PathLike[str], *, runtime: str = "onnxruntime",
                 threads: int | None = None) -> None:
        if runtime not in RUNNERS:
            raise ValueError(f"runtime must be one of {', '.join(RUNNERS)}, got {runtime!r}")
        self.directory = Path(directory)
        self.runtime = runtime
        metadata = {stage: _checked_metadata(self.directory, stage) for stage in STAGES[1:]}
        for key in ("hsm_ros.max_disparity", "hsm_ros.input_size", "hsm_ros.weights_sha256", "hsm_ros.normalisation"):
            if len({json.dumps(values[key]) for values in metadata.values()}) != 1:
                raise ExportError(f"{self.directory}: the stages disagree on {key}: "
                                  f"{[values[key] for values in metadata.values()]} (export them together)")
        first = metadata[STAGES[1]]
        #: The network search range the graphs were exported at (pixels).
        self.max_disparity: int = first["hsm_ros.max_disparity"]
        #: The network input (H, W) the graphs take: the padded image size.
        height, width = first["hsm_ros.input_size"]
        self.input_size = (int(height), int(width))
        #: The SHA-256 of the weights file they were exported from (None: weights without a file).
        self.weights_sha256: str | None = first["hsm_ros.weights_sha256"]
        self.bin_spacing = {stage: float(values["hsm_ros.bin_spacing"]) for stage, values in metadata.items()}
        load = RUNNERS[runtime]
        self.runners = {stage: load(stage_file(self.directory, stage), threads or torch.get_num_threads())
                        for stage in STAGES[1:]}

    def stages(self, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int, first_stage: int = 1,
               last_stage: int = 3) -> Iterator[StageOutput]:
        """As :meth:`HSMNet.stages` for normalised ``(1, 3, H, W)`` float32 views; every stage
        from 1 is computed (the later ones need the earlier ones' tensors), those before
        ``first_stage`` are not yielded. ValueError for another search range than the export's."""
        if max_disparity != self.max_disparity:
            raise ValueError(f"{self.directory} was exported at a {self.max_disparity} px network range, asked for "
                             f"{max_disparity} px (export again with --max-disparity {max_disparity})")
        if not STAGES[1] <= first_stage <= last_stage <= STAGES[-1]:
            raise ValueError(f"need {STAGES[1]} <= first_stage <= last_stage <= {STAGES[-1]}, got {first_stage}, "
                             f"{last_stage}")
        if tuple(left.shape[-2:]) != self.input_size:
            raise ValueError(f"{self.directory} was exported for {self.input_size[1]}x{self.input_size[0]} network inputs "
                             f"(padded), got {left.shape[-1]}x{left.shape[-2]} (export again with --size for these "
                             "images)")
        carried: dict[str, np.ndarray] = {"left": _array(left), "right": _array(right)}
        for stage in range(STAGES[1], last_stage + 1):
            started = time.perf_counter()
            names = stage_outputs(stage)
            results = self.runners[stage]({name: carried.pop(name) for name in stage_inputs(stage)})
            carried.update((name, np.ascontiguousarray(results[name])) for name in names)
            disparity, entropy = carried.pop("disparity"), carried.pop("entropy")
            if stage >= first_stage:
                yield StageOutput(stage=stage, scale=STAGE_SCALES[stage], disparity=torch.from_numpy(disparity),
                                  entropy=torch.from_numpy(entropy), bin_spacing=self.bin_spacing[stage],
                                  compute_time_s=time.perf_counter() - started)


def _array(view: torch.Tensor) -> np.ndarray:
    if view.ndim != 4 or view.shape[:2] != (1, 3) or view.dtype != torch.float32:
        raise ValueError(f"expected a float32 (1, 3, H, W) view, got {view.dtype} {tuple(view.shape)}")
    return np.ascontiguousarray(view.cpu().numpy())


def _checked_metadata(directory: Path, stage: int) -> dict[str, Any]:
    """The decoded ``hsm_ros.*`` metadata of stage ``stage``'s graph in ``directory``;
    ExportError where the file is missing or not an ONNX graph, or where it or the graph's
    inputs and outputs are not what :func:`~hsm_ros.export.export_stages` writes for that stage."""
    try:
        import onnx
        from google.protobuf.message import DecodeError
    except ImportError as error:
        raise ExportError(f"reading the stage graphs needs onnx ({error}): pip install 'hsm_ros[runtime]'") from error
    path = stage_file(directory, stage)
    if not path.is_file():
        raise ExportError(f"{directory}: no {path.name} (write the stages with hsm_export)")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except (DecodeError, ValueError) as error:
        raise ExportError(f"{path}: not an ONNX graph: {error}") from error
    try:
        metadata = {entry.key: json.loads(entry.value) for entry in model.metadata_props
                    if entry.key.startswith("hsm_ros.")}
    except json.JSONDecodeError as error:
        raise ExportError(f"{path}: unreadable hsm_ros metadata: {error}") from error
    if metadata.get("hsm_ros.format") != FORMAT or metadata.get("hsm_ros.stage") != stage:
        raise ExportError(f"{path}: not hsm_ros stage {stage} ({FORMAT}): format {metadata.get('hsm_ros.format')!r}, "
                          f"stage {metadata.get('hsm_ros.stage')!r}")
    inputs = tuple(node.name for node in model.graph.input)
    outputs = tuple(node.name for node in model.graph.output)
    if inputs != stage_inputs(stage) or outputs != stage_outputs(stage):
        raise ExportError(f"{path}: inputs {inputs} and outputs {outputs}, expected {stage_inputs(stage)} and "
                          f"{stage_outputs(stage)}")
    return metadata
