"""The exported stages run one after another by ONNX Runtime or OpenVINO on the CPU (``backend:
onnxruntime``, ``openvino``) or by ONNX Runtime's TensorRT engines on a CUDA GPU (``tensorrt``),
behind :meth:`HSMNet.stages`' interface, so that the matcher, the deadline rule and the scale
policy run them unchanged: each stage is computed only when the caller asks for it. What ONNX
Runtime and OpenVINO make of a graph at the first start is kept for the next
(:mod:`hsm_ros.inference.startup_cache`).
:class:`ExportedStages` is one set (one network input size and range), :class:`ExportedNetwork`
every set of an export directory, run by the one that fits the inputs, and
:class:`ExportedWeights` what an export says of its weights. Nothing here needs torch: an
installation without it runs the exported stages (``pip install 'hsm_ros[runtime]'``)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..anytime.calibration import AccuracyTable, AccuracyTableError
from ..model.layout import STAGE_SCALES, STAGES, StageArrays
from . import startup_cache as cache
from .checkpoint import Normalisation, validated_search_ranges
from .exported_layout import FORMAT, stage_file, stage_inputs, stage_outputs

#: A loaded stage: named input arrays -> named output arrays.
Runner = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


class ExportError(ValueError):
    """An export directory that is not a complete, consistent set of hsm_ros stage graphs."""


@dataclass(frozen=True)
class RuntimeOptions:
    """How a runtime runs the graphs: ``threads`` CPU threads (None: :func:`default_threads`);
    for ``tensorrt``, the CUDA device ``device_index`` and fp16 engines with ``fp16`` (else fp32)."""

    threads: int | None = None
    device_index: int = 0
    fp16: bool = False


def default_threads() -> int:
    """The CPU threads a runtime gets by default: torch's count where this process has loaded
    torch (it honours ``OMP_NUM_THREADS`` and ``torch.set_num_threads``, so that both run on the
    same cores), else 0, the runtime's own default (its physical cores, as torch's)."""
    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else 0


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


@dataclass(frozen=True)
class LoadedStage:
    """A stage graph as a runtime loaded it: ``run`` it, and whether the runtime's compiled form
    came ``from_cache``, the start-up cache (:mod:`hsm_ros.inference.startup_cache`; onnxruntime and
    openvino), instead of being made now (tensorrt's engines are cached by ONNX Runtime itself:
    False)."""

    run: Runner
    from_cache: bool


def _session_runner(session: Any) -> Runner:
    names = [node.name for node in session.get_outputs()]
    return lambda inputs: dict(zip(names, session.run(names, inputs)))


#: The file an ONNX Runtime cache entry holds: the graph as ONNX Runtime optimised it for this CPU.
OPTIMISED_GRAPH = "optimised.onnx"


def _onnxruntime_runner(path: Path, options: RuntimeOptions) -> LoadedStage:
    """Stage graph ``path`` in an ONNX Runtime CPU session of ``options.threads`` intra-op threads.
    The graph ONNX Runtime optimised at the first start is kept in the start-up cache and loaded,
    without optimising it again, at later ones."""
    onnxruntime = _import_onnxruntime("onnxruntime")

    def session(graph: Path, *, optimise: bool, keep: Path | None = None) -> Any:
        session_options = onnxruntime.SessionOptions()
        session_options.intra_op_num_threads = options.threads or default_threads()
        session_options.inter_op_num_threads = 1
        # ONNX Runtime's threads spin after each run by default, holding the cores that the node's
        # other threads (DDS, publishing, the next stage's inputs) need between stages.
        session_options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if not optimise:  # a graph ONNX Runtime optimised already
            session_options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_DISABLE_ALL
        if keep is not None:
            session_options.optimized_model_filepath = str(keep)
            # Its warning that the saved graph suits this CPU alone is what the entry's CPU key is for.
            session_options.log_severity_level = 3
        return onnxruntime.InferenceSession(str(graph), session_options, providers=["CPUExecutionProvider"])

    entry = cache.entry_directory(path, runtime="onnxruntime", version=onnxruntime.__version__)
    if entry is None:
        return LoadedStage(_session_runner(session(path, optimise=True)), from_cache=False)
    optimised = entry / OPTIMISED_GRAPH
    if optimised.is_file():
        try:
            return LoadedStage(_session_runner(session(optimised, optimise=False)), from_cache=True)
        except Exception as error:  # ONNX Runtime's errors derive from Exception alone; a bad entry is made again
            cache.LOG.warning("hsm_ros: start-up cache entry %s unreadable, made again: %s", optimised, error)
    staging = cache.staging_path(optimised)
    loaded = session(path, optimise=True, keep=staging)
    failure = cache.publish(staging, optimised)
    if failure is not None:
        cache.LOG.warning("hsm_ros: start-up cache: %s", failure)
    return LoadedStage(_session_runner(loaded), from_cache=False)


def _tensorrt_runner(path: Path, options: RuntimeOptions) -> LoadedStage:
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
    return LoadedStage(_session_runner(session), from_cache=False)


def _openvino_runner(path: Path, options: RuntimeOptions) -> LoadedStage:
    """Stage graph ``path`` compiled by OpenVINO for the CPU, fp32, ``options.threads`` threads;
    OpenVINO keeps the compiled model in the start-up cache (its ``CACHE_DIR``) and imports it at
    later starts."""
    try:
        import openvino
    except ImportError as error:
        raise ExportError(f"backend openvino needs OpenVINO ({error}): pip install 'hsm_ros[openvino]'") from error
    config: dict[str, Any] = {"INFERENCE_NUM_THREADS": options.threads or default_threads(),
                              "INFERENCE_PRECISION_HINT": "f32"}
    entry = cache.entry_directory(path, runtime="openvino", version=openvino.get_version())
    if entry is not None:
        config["CACHE_DIR"] = str(entry)
    compiled = openvino.Core().compile_model(str(path), "CPU", config)
    return LoadedStage(lambda inputs: {port.get_any_name(): value for port, value in compiled(inputs).items()},
                       from_cache=entry is not None and bool(compiled.get_property("LOADED_FROM_CACHE")))


#: How each exported backend loads a stage graph.
RUNNERS: dict[str, Callable[[Path, RuntimeOptions], LoadedStage]] = {
    "onnxruntime": _onnxruntime_runner, "openvino": _openvino_runner, "tensorrt": _tensorrt_runner}


@dataclass(frozen=True, kw_only=True)
class ExportedWeights:
    """What an export says of the weights it was exported from: what the exported backends need of
    them, so that they run without the weights file (and without torch). ``path`` is the weights
    file's name as exported (None: weights without a file), ``sha256`` its checksum, ``metadata``
    what its checkpoint says about itself, ``normalisation`` the input normalisation, and
    ``accuracy_table`` the table beside it at export time (None: none). ``table_path`` is where
    that table was read from: the export directory."""

    path: Path | None
    sha256: str | None
    metadata: Mapping[str, Any] = field(default_factory=dict)
    normalisation: Normalisation
    accuracy_table: AccuracyTable | None
    table_path: Path

    @property
    def validated_ranges(self) -> tuple[int, ...] | None:
        """As :attr:`hsm_ros.inference.checkpoint.Weights.validated_ranges`."""
        return validated_search_ranges(self.metadata)


def _exported_weights(directory: Path, metadata: Mapping[str, Any]) -> ExportedWeights:
    """:class:`ExportedWeights` of a graph's decoded ``metadata``; ExportError for a table that is
    not one, or one measured for other weights."""
    name, sha256, table = metadata["hsm_ros.weights"], metadata["hsm_ros.weights_sha256"], None
    if metadata["hsm_ros.accuracy_table"] is not None:
        try:
            table = AccuracyTable.from_json(metadata["hsm_ros.accuracy_table"], source=f"{directory}'s accuracy table")
        except AccuracyTableError as error:
            raise ExportError(str(error)) from None
        if table.weights_sha256 != sha256:
            raise ExportError(f"{directory}: its accuracy table was measured for other weights (SHA-256 "
                              f"{table.weights_sha256}) than the stages' ({sha256})")
    normalisation = metadata["hsm_ros.normalisation"]
    return ExportedWeights(path=None if name is None else Path(name), sha256=sha256,
                           metadata=dict(metadata["hsm_ros.weights_metadata"]),
                           normalisation=Normalisation(mean=tuple(normalisation["mean"]), std=tuple(normalisation["std"])),
                           accuracy_table=table, table_path=directory)


#: The metadata every graph of a set must agree on (its search range, sizes and weights).
SHARED_METADATA = ("hsm_ros.max_disparity", "hsm_ros.input_size", "hsm_ros.image_size", "hsm_ros.weights",
                   "hsm_ros.weights_sha256", "hsm_ros.weights_metadata", "hsm_ros.normalisation",
                   "hsm_ros.accuracy_table")


class ExportedStages:
    """The graphs of an ``hsm_export`` directory, loaded by ``runtime`` (a key of
    :data:`RUNNERS`) with ``options`` (default: the CPU, :func:`default_threads`), onnxruntime and
    openvino through the start-up cache (:mod:`hsm_ros.inference.startup_cache`). The metadata of every graph
    is checked first: format, stage, inputs and outputs, and one search range, input size and
    weights for all three (:class:`ExportError` naming the file otherwise)."""

    def __init__(self, directory: str | os.PathLike[str], *, runtime: str = "onnxruntime",
                 options: RuntimeOptions = RuntimeOptions()) -> None:
        if runtime not in RUNNERS:
            raise ValueError(f"runtime must be one of {', '.join(RUNNERS)}, got {runtime!r}")
        self.directory = Path(directory)
        self.runtime = runtime
        metadata = {stage: _checked_metadata(self.directory, stage) for stage in STAGES[1:]}
        for key in SHARED_METADATA:
            if len({json.dumps(values[key], sort_keys=True) for values in metadata.values()}) != 1:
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
        #: The weights they were exported from.
        self.weights = _exported_weights(self.directory, first)
        self.bin_spacing = {stage: float(values["hsm_ros.bin_spacing"]) for stage, values in metadata.items()}
        load = RUNNERS[runtime]
        #: Each stage as the runtime loaded it (its start-up cache entry reused or written).
        self.loaded = {stage: load(stage_file(self.directory, stage), options) for stage in STAGES[1:]}

    def stages(self, left: np.ndarray, right: np.ndarray, *, max_disparity: int,
               last_stage: int = 3) -> Iterator[StageArrays]:
        """Stages 1 .. ``last_stage`` of normalised float32 ``(1, 3, H, W)`` views, each computed
        when the caller asks for the next (as :meth:`HSMNet.stages`). ValueError for another search
        range or input size than the export's."""
        if max_disparity != self.max_disparity:
            raise ValueError(f"{self.directory} was exported at a {self.max_disparity} px network range, asked for "
                             f"{max_disparity} px (export again with --max-disparity {max_disparity})")
        if not STAGES[1] <= last_stage <= STAGES[-1]:
            raise ValueError(f"last_stage must be between {STAGES[1]} and {STAGES[-1]}, got {last_stage}")
        for name, view in (("left", left), ("right", right)):
            if not isinstance(view, np.ndarray) or view.ndim != 4 or view.shape[:2] != (1, 3) or view.dtype != np.float32:
                raise ValueError(f"expected a float32 (1, 3, H, W) {name} view, got "
                                 f"{getattr(view, 'dtype', type(view).__name__)} {tuple(getattr(view, 'shape', ()))}")
        if tuple(left.shape[-2:]) != self.input_size:
            raise ValueError(f"{self.directory} was exported for {self.input_size[1]}x{self.input_size[0]} network inputs "
                             f"(padded), got {left.shape[-1]}x{left.shape[-2]} (export again with --size for these "
                             "images)")
        carried: dict[str, np.ndarray] = {"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right)}
        for stage in range(STAGES[1], last_stage + 1):
            started = time.perf_counter()
            names = stage_outputs(stage)
            results = self.loaded[stage].run({name: carried.pop(name) for name in stage_inputs(stage)})
            carried.update((name, np.ascontiguousarray(results[name])) for name in names)
            disparity, entropy = carried.pop("disparity"), carried.pop("entropy")
            yield StageArrays(stage=stage, scale=STAGE_SCALES[stage], disparity=disparity[0], entropy=entropy[0],
                              bin_spacing=self.bin_spacing[stage], compute_time_s=time.perf_counter() - started)


@dataclass(frozen=True)
class GraphHeader:
    """What hsm_ros reads of a stage graph before a runtime loads it: its ``hsm_ros.*`` metadata
    as written (key -> JSON text) and its input and output names."""

    metadata: dict[str, str]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]


#: The file a graph's start-up cache entry keeps its :class:`GraphHeader` in.
HEADER_FILE = "header.json"


def graph_header(path: Path) -> GraphHeader:
    """Graph ``path``'s :class:`GraphHeader`: from its start-up cache entry where an earlier start
    read it (reading it from the graph needs onnx, whose import takes 1.5 s on a 2-core EPYC),
    else from the graph, and kept there. ExportError where ``path`` is not an ONNX graph."""
    entry = cache.entry_directory(path, runtime="header", version=FORMAT)
    kept = None if entry is None else entry / HEADER_FILE
    if kept is not None and kept.is_file():
        try:
            values = json.loads(kept.read_text())
            return GraphHeader(dict(values["metadata"]), tuple(values["inputs"]), tuple(values["outputs"]))
        except (OSError, ValueError, KeyError, TypeError) as error:
            cache.LOG.warning("hsm_ros: start-up cache entry %s unreadable, made again: %s", kept, error)
    try:
        import onnx
        from google.protobuf.message import DecodeError
    except ImportError as error:
        raise ExportError(f"reading the stage graphs needs onnx ({error}): pip install 'hsm_ros[runtime]'") from error
    try:
        model = onnx.load(str(path), load_external_data=False)
    except (DecodeError, ValueError) as error:
        raise ExportError(f"{path}: not an ONNX graph: {error}") from error
    header = GraphHeader({entry.key: entry.value for entry in model.metadata_props if entry.key.startswith("hsm_ros.")},
                         tuple(node.name for node in model.graph.input), tuple(node.name for node in model.graph.output))
    failure = None if kept is None else cache.keep_text(kept, json.dumps(dataclasses.asdict(header)))
    if failure is not None:
        cache.LOG.warning("hsm_ros: start-up cache: %s", failure)
    return header


def _checked_metadata(directory: Path, stage: int) -> dict[str, Any]:
    """The decoded ``hsm_ros.*`` metadata of stage ``stage``'s graph in ``directory``;
    ExportError where the file is missing or not an ONNX graph, or where it or the graph's
    inputs and outputs are not what :func:`~hsm_ros.export.export_stages` writes for that stage."""
    path = stage_file(directory, stage)
    if not path.is_file():
        raise ExportError(f"{directory}: no {path.name} (write the stages with hsm_export)")
    header = graph_header(path)
    try:
        metadata = {key: json.loads(value) for key, value in header.metadata.items()}
    except json.JSONDecodeError as error:
        raise ExportError(f"{path}: unreadable hsm_ros metadata: {error}") from error
    if metadata.get("hsm_ros.format") != FORMAT or metadata.get("hsm_ros.stage") != stage:
        raise ExportError(f"{path}: not hsm_ros stage {stage} ({FORMAT}): format {metadata.get('hsm_ros.format')!r}, "
                          f"stage {metadata.get('hsm_ros.stage')!r}")
    if header.inputs != stage_inputs(stage) or header.outputs != stage_outputs(stage):
        raise ExportError(f"{path}: inputs {header.inputs} and outputs {header.outputs}, expected "
                          f"{stage_inputs(stage)} and {stage_outputs(stage)}")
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
        checksums = {stages.weights.sha256 for stages in self.variants.values()}
        if len(checksums) != 1:
            raise ExportError(f"{self.directory}: its sets come from different weights (SHA-256 "
                              f"{', '.join(sorted(map(str, checksums)))}): export each weights file to its own directory")
        #: The weights the stages were exported from.
        self.weights = next(iter(self.variants.values())).weights
        image_sizes = {stages.image_size for stages in self.variants.values() if stages.image_size is not None}
        #: The camera images (H, W) the stages were exported for (the largest where several were).
        self.image_size = max(image_sizes, key=lambda size: (size[0] * size[1], size)) if image_sizes else None

    @property
    def from_cache(self) -> bool:
        """Whether every stage of every set came from the start-up cache (:class:`LoadedStage`)."""
        return all(loaded.from_cache for stages in self.variants.values() for loaded in stages.loaded.values())

    def describe(self) -> str:
        """The sets, e.g. ``'1280x768 at 256 px, 640x384 at 128 px'`` (network inputs, network ranges)."""
        return ", ".join(f"{width}x{height} at {max_disparity} px"
                         for (height, width), max_disparity in sorted(self.variants, reverse=True))

    def stages(self, left: np.ndarray, right: np.ndarray, *, max_disparity: int,
               last_stage: int = 3) -> Iterator[StageArrays]:
        """:meth:`ExportedStages.stages` of the set for these inputs' size and ``max_disparity``;
        ValueError naming what the directory has where no set fits."""
        height, width = left.shape[-2:]
        variant = self.variants.get(((int(height), int(width)), max_disparity))
        if variant is None:
            raise ValueError(f"{self.directory} has no stages for {width}x{height} network inputs at a {max_disparity} px "
                             f"network range (it has {self.describe()}): export them with hsm_export --size (these "
                             "images), --max-disparity and --scale as the matcher runs")
        return variant.stages(left, right, max_disparity=max_disparity, last_stage=last_stage)


def export_sets(directory: str | os.PathLike[str]) -> dict[tuple[tuple[int, int], int], tuple[int, int] | None]:
    """Every set of an export directory, read from its stage-1 graph's metadata without loading a
    runtime: ``(network input (H, W), network range) -> the camera size (H, W) it was exported for``
    (None: not recorded). ExportError as :class:`ExportedNetwork` for a directory without sets."""
    root = Path(directory)
    sets: dict[tuple[tuple[int, int], int], tuple[int, int] | None] = {}
    for path in sorted(path.parent for path in root.glob(f"*/{stage_file('', STAGES[1]).name}")):
        metadata = _checked_metadata(path, STAGES[1])
        height, width = metadata["hsm_ros.input_size"]
        image = metadata["hsm_ros.image_size"]
        sets[(int(height), int(width)), int(metadata["hsm_ros.max_disparity"])] = (
            None if image is None else (int(image[0]), int(image[1])))
    if not sets:
        raise ExportError(f"{root}: no exported stages in it (write them with hsm_export --size WxH --out {root})")
    return sets
