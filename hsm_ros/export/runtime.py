"""The exported stages run one after another by ONNX Runtime or OpenVINO on the CPU (``backend:
onnxruntime``, ``openvino``) or by ONNX Runtime's TensorRT engines on a CUDA GPU (``tensorrt``),
behind :meth:`HSMNet.stages`' interface, so that the matcher, the deadline rule and the scale
policy run them unchanged: each stage is computed only when the caller asks for it.
:class:`ExportedStages` is one set (one network input size and range), :class:`ExportedNetwork`
every set of an export directory, run by the one that fits the inputs."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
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


@dataclass(frozen=True)
class RuntimeOptions:
    """How a runtime runs the graphs: ``threads`` CPU threads (None: torch's count); for
    ``tensorrt``, the CUDA device ``device_index`` and fp16 engines with ``fp16`` (else fp32)."""

    threads: int | None = None
    device_index: int = 0
    fp16: bool = False


def _import_onnxruntime(backend: str) -> Any:
    try:
        import onnxruntime
    except ImportError as error:
        raise ExportError(f"backend {backend} needs ONNX Runtime ({error}): pip install 'hsm_ros[runtime]'"
                          + (" and onnxruntime-gpu" if backend == "tensorrt" else "")) from error
    return onnxruntime


def has_tensorrt() -> bool:
    """Whether this ONNX Runtime (if installed) has its TensorRT execution provider."""
    try:
        import onnxruntime
    except ImportError:
        return False
    return "TensorrtExecutionProvider" in onnxruntime.get_available_providers()


def _session_runner(session: Any) -> Runner:
    names = [node.name for node in session.get_outputs()]
    return lambda inputs: dict(zip(names, session.run(names, inputs)))


def _onnxruntime_runner(path: Path, options: RuntimeOptions) -> Runner:
    """Stage graph ``path`` in an ONNX Runtime CPU session of ``options.threads`` intra-op threads."""
    onnxruntime = _import_onnxruntime("onnxruntime")
    session_options = onnxruntime.SessionOptions()
    session_options.intra_op_num_threads = options.threads or torch.get_num_threads()
    session_options.inter_op_num_threads = 1
    # ONNX Runtime's threads spin after each run by default, holding the cores that the node's
    # other threads (DDS, publishing, the next stage's inputs) need between stages.
    session_options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return _session_runner(onnxruntime.InferenceSession(str(path), session_options,
                                                        providers=["CPUExecutionProvider"]))


def _tensorrt_runner(path: Path, options: RuntimeOptions) -> Runner:
    """Stage graph ``path`` as a TensorRT engine (fp16 with ``options.fp16``) on CUDA device
    ``options.device_index``, built by ONNX Runtime's TensorRT execution provider and cached
    beside the graph (``tensorrt/``), so that only the first load of an export pays the build.
    ExportError where this ONNX Runtime has no TensorRT provider or cannot start it."""
    onnxruntime = _import_onnxruntime("tensorrt")
    if not has_tensorrt():
        raise ExportError(f"backend tensorrt needs ONNX Runtime's TensorRT execution provider (onnxruntime-gpu with "
                          f"TensorRT, on a CUDA machine); this ONNX Runtime has "
                          f"{', '.join(onnxruntime.get_available_providers())}")
    provider = {"device_id": options.device_index, "trt_fp16_enable": options.fp16, "trt_engine_cache_enable": True,
                "trt_engine_cache_path": str(path.parent / "tensorrt")}
    session = onnxruntime.InferenceSession(str(path), providers=[("TensorrtExecutionProvider", provider)])
    # ONNX Runtime falls back to the CPU where the provider fails to start (missing TensorRT libraries).
    if session.get_providers()[0] != "TensorrtExecutionProvider":
        raise ExportError(f"{path}: ONNX Runtime could not start TensorRT on cuda:{options.device_index} (it runs "
                          f"{', '.join(session.get_providers())}): check the CUDA and TensorRT libraries it logged")
    return _session_runner(session)


def _openvino_runner(path: Path, options: RuntimeOptions) -> Runner:
    """Stage graph ``path`` compiled by OpenVINO for the CPU, fp32, ``options.threads`` threads."""
    try:
        import openvino
    except ImportError as error:
        raise ExportError(f"backend openvino needs OpenVINO ({error}): pip install 'hsm_ros[openvino]'") from error
    core = openvino.Core()
    compiled = core.compile_model(core.read_model(str(path)), "CPU",
                                  {"INFERENCE_NUM_THREADS": options.threads or torch.get_num_threads(),
                                   "INFERENCE_PRECISION_HINT": "f32"})
    return lambda inputs: {port.get_any_name(): value for port, value in compiled(inputs).items()}


#: How each exported backend loads a stage graph.
RUNNERS: dict[str, Callable[[Path, RuntimeOptions], Runner]] = {
    "onnxruntime": _onnxruntime_runner, "openvino": _openvino_runner, "tensorrt": _tensorrt_runner}


class ExportedStages:
    """The graphs of an ``hsm_export`` directory, loaded by ``runtime`` (a key of
    :data:`RUNNERS`) with ``options`` (default: the CPU with torch's thread count). The metadata
    of every graph is checked first: format, stage, inputs and outputs, and one search range,
    input size and weights checksum for all three (:class:`ExportError` naming the file otherwise)."""

    def __init__(self, directory: str | os.PathLike[str], *, runtime: str = "onnxruntime",
                 options: RuntimeOptions = RuntimeOptions()) -> None:
        if runtime not in RUNNERS:
            raise ValueError(f"runtime must be one of {', '.join(RUNNERS)}, got {runtime!r}")
        self.directory = Path(directory)
        self.runtime = runtime
        metadata = {stage: _checked_metadata(self.directory, stage) for stage in STAGES[1:]}
        for key in ("hsm_ros.max_disparity", "hsm_ros.input_size", "hsm_ros.image_size", "hsm_ros.weights_sha256",
                    "hsm_ros.normalisation"):
            if len({json.dumps(values[key]) for values in metadata.values()}) != 1:
                raise ExportError(f"{self.directory}: the stages disagree on {key}: "
                                  f"{[values[key] for values in metadata.values()]} (export them together)")
        first = metadata[STAGES[1]]
        #: The network search range the graphs were exported at (pixels).
        self.max_disparity: int = first["hsm_ros.max_disparity"]
        #: The network input (H, W) the graphs take: the padded image size.
        height, width = first["hsm_ros.input_size"]
        self.input_size = (int(height), int(width))
        #: The camera images (H, W) they were exported for (None: not recorded).
        image_size = first["hsm_ros.image_size"]
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        #: The SHA-256 of the weights file they were exported from (None: weights without a file).
        self.weights_sha256: str | None = first["hsm_ros.weights_sha256"]
        self.bin_spacing = {stage: float(values["hsm_ros.bin_spacing"]) for stage, values in metadata.items()}
        load = RUNNERS[runtime]
        self.runners = {stage: load(stage_file(self.directory, stage), options) for stage in STAGES[1:]}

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


class ExportedNetwork:
    """Every set of stages under an ``hsm_export`` directory (one per network input size and
    search range, :func:`~hsm_ros.export.variant_directory`), all loaded now, so that no frame
    pays for a runtime's set-up, by ``runtime`` with ``options`` (as :class:`ExportedStages`).
    ExportError for a directory without sets, or with sets of different weights."""

    def __init__(self, directory: str | os.PathLike[str], *, runtime: str = "onnxruntime",
                 options: RuntimeOptions = RuntimeOptions()) -> None:
        self.directory = Path(directory)
        self.runtime = runtime
        if not self.directory.is_dir():
            raise ExportError(f"{self.directory}: no such directory (write the stages with hsm_export)")
        found = sorted(path.parent for path in self.directory.glob(f"*/{stage_file('', STAGES[1]).name}"))
        if not found:
            raise ExportError(f"{self.directory}: no exported stages in it (write them with hsm_export --size WxH "
                              f"--out {self.directory})")
        #: ``(network input (H, W), network range) -> its stages``.
        self.variants: dict[tuple[tuple[int, int], int], ExportedStages] = {}
        for path in found:
            stages = ExportedStages(path, runtime=runtime, options=options)
            self.variants[stages.input_size, stages.max_disparity] = stages
        checksums = {stages.weights_sha256 for stages in self.variants.values()}
        if len(checksums) != 1:
            raise ExportError(f"{self.directory}: its sets come from different weights (SHA-256 "
                              f"{', '.join(sorted(map(str, checksums)))}): export each weights file to its own directory")
        #: The SHA-256 of the weights file the stages were exported from (None: weights without a file).
        self.weights_sha256: str | None = checksums.pop()
        image_sizes = {stages.image_size for stages in self.variants.values() if stages.image_size is not None}
        #: The camera images (H, W) the stages were exported for (the largest where several were).
        self.image_size = max(image_sizes, key=lambda size: (size[0] * size[1], size)) if image_sizes else None

    def describe(self) -> str:
        """The sets, e.g. ``'1280x768 at 256 px, 640x384 at 128 px'`` (network inputs, network ranges)."""
        return ", ".join(f"{width}x{height} at {max_disparity} px"
                         for (height, width), max_disparity in sorted(self.variants, reverse=True))

    def stages(self, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int, first_stage: int = 1,
               last_stage: int = 3) -> Iterator[StageOutput]:
        """:meth:`ExportedStages.stages` of the set for these inputs' size and ``max_disparity``;
        ValueError naming what the directory has where no set fits."""
        height, width = left.shape[-2:]
        variant = self.variants.get(((int(height), int(width)), max_disparity))
        if variant is None:
            raise ValueError(f"{self.directory} has no stages for {width}x{height} network inputs at a {max_disparity} px "
                             f"network range (it has {self.describe()}): export them with hsm_export --size (these "
                             "images), --max-disparity and --scale as the matcher runs")
        return variant.stages(left, right, max_disparity=max_disparity, first_stage=first_stage, last_stage=last_stage)
