"""``backend: auto`` on the CPU: the candidates (backend, precision) this machine can run
accurately for what is given, each one's time to its last stage measured on a synthetic pair at
the camera size and search range the matcher will run, and the fastest picked. The measurement
is recorded per machine, runtime versions, weights, exported graphs, size, range and threads
(``$XDG_CACHE_HOME/hsm_ros/backend_auto/<cpu>/<key>.json``, beside the start-up cache), so that a
later start with the same key reuses it without measuring. No torch is imported here: the caller
builds and runs each candidate (:data:`Build`)."""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import os
import platform
import statistics
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..anytime.calibration import file_sha256
from ..model.layout import STAGES
from .exported import default_threads
from .exported_layout import stage_file
from .precision import BF16_CPU_FLAGS, cpu_model, resolve_precision
from .startup_cache import cache_root, cpu_key, keep_text

LOG = logging.getLogger(__name__)
#: The exported runtimes measured on the CPU (fp32 graphs; they answer as torch fp32, test_export).
CPU_RUNTIMES = ("onnxruntime", "openvino")
#: The runtimes whose versions key a record (where installed).
RECORDED_RUNTIMES = ("torch", "onnxruntime", "openvino")
#: The image size (H, W) measured at where neither the caller nor an export names one.
DEFAULT_MEASURE_SIZE = (480, 640)
#: The record's layout: a change measures again.
RECORD_FORMAT = "hsm_ros-backend-auto-1"


@dataclass(frozen=True, order=True)
class Candidate:
    """One way to run the network: ``backend`` in ``precision`` ("fp32", "bf16")."""

    backend: str
    precision: str

    @property
    def name(self) -> str:
        """``"openvino fp32"``: how logs and records name it."""
        return f"{self.backend} {self.precision}"


@dataclass(frozen=True)
class Candidates:
    """What ``backend: auto`` chooses among (``usable``, in a fixed order) and what it left out,
    ``refused``: candidate name -> why, in words."""

    usable: tuple[Candidate, ...]
    refused: Mapping[str, str] = field(default_factory=dict)


#: A network set: (network input (H, W), network range px).
NetworkSet = tuple[tuple[int, int], int]


def cpu_candidates(*, precision: str, flags: frozenset[str] | None, has_torch: bool, runtimes: frozenset[str],
                   export_sets: frozenset[NetworkSet] | None, wanted: NetworkSet) -> Candidates:
    """The candidates on the CPU, a pure function of what is given: fast fp32 where torch is
    installed; fast bf16 only where the CPU (``flags``, None: this one's) has native bf16
    (:func:`~hsm_ros.inference.precision.resolve_precision`'s auto rule); onnxruntime and openvino
    fp32 where ``export_sets`` (None: no exported directory) has the ``wanted`` set and the runtime
    is among the installed ``runtimes``. A ``precision`` other than "auto" keeps that precision's
    candidates alone."""
    usable: list[Candidate] = []
    refused: dict[str, str] = {}

    def consider(candidate: Candidate, why_not: str | None) -> None:
        if why_not is None and precision not in ("auto", candidate.precision):
            why_not = f"precision {precision} asked for"
        if why_not is None:
            usable.append(candidate)
        else:
            refused[candidate.name] = why_not

    no_torch = None if has_torch else "torch is not installed"
    consider(Candidate("fast", "fp32"), no_torch)
    native = resolve_precision("auto", "cpu", flags=flags) == "bf16"
    consider(Candidate("fast", "bf16"), no_torch or (None if native else
                                                     f"no native bf16 on this CPU (needs {' or '.join(BF16_CPU_FLAGS)})"))
    for runtime in CPU_RUNTIMES:
        consider(Candidate(runtime, "fp32"), _exported_refusal(runtime, runtimes, export_sets, wanted))
    return Candidates(tuple(usable), refused)


def _exported_refusal(runtime: str, runtimes: frozenset[str], export_sets: frozenset[NetworkSet] | None,
                      wanted: NetworkSet) -> str | None:
    """Why exported ``runtime`` cannot run the ``wanted`` set, or None where it can."""
    if export_sets is None:
        return "no exported stages given"
    if runtime not in runtimes:
        return f"{runtime} is not installed"
    if wanted not in export_sets:
        (height, width), network_range = wanted
        has = ", ".join(f"{w}x{h} at {d} px" for (h, w), d in sorted(export_sets)) or "none"
        return f"the export has no set for {width}x{height} network inputs at {network_range} px (it has {has})"
    return None


def synthetic_pair(size: tuple[int, int], *, shift: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A textured uint8 RGB pair of ``size`` (H, W), the right view the left shifted by ``shift``
    px: what a candidate is timed on (the same pair for every candidate and run)."""
    height, width = size
    texture = np.random.default_rng(0).integers(0, 256, (height, width + shift, 3), dtype=np.uint8)
    return np.ascontiguousarray(texture[:, shift:]), np.ascontiguousarray(texture[:, :width])


#: One pass of the synthetic pair through a built candidate to its last stage: its latency, s.
Run = Callable[[], float]
#: Builds a candidate (its network loaded) and returns its :data:`Run`.
Build = Callable[[Candidate], Run]
#: Times the candidates from their :data:`Run` (candidate name -> run): name -> seconds (tests
#: inject fake timings here).
Measure = Callable[[Mapping[str, Run]], dict[str, float]]


def median_times(runs: Mapping[str, Run], *, warm_up: int = 1, frames: int = 3) -> dict[str, float]:
    """Each run's median latency over ``frames`` runs after ``warm_up`` untimed ones (first-call
    set-up), the candidates taking turns frame by frame, so that a change in the machine's load
    meanwhile falls on all of them alike."""
    for _ in range(warm_up):
        for run in runs.values():
            run()
    latencies: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(frames):
        for name, run in runs.items():
            latencies[name].append(run())
    return {name: statistics.median(values) for name, values in latencies.items()}


def runtime_versions() -> dict[str, str | None]:
    """The installed version of each of :data:`RECORDED_RUNTIMES` (None: not installed), read
    without importing them."""
    versions: dict[str, str | None] = {}
    for name in RECORDED_RUNTIMES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def graph_checksums(directory: str | os.PathLike[str] | None) -> dict[str, str]:
    """Each stage graph of an export directory (``<set>/stage_K.onnx``) -> its SHA-256; empty for None."""
    if directory is None:
        return {}
    root = Path(directory)
    graphs = sorted(path for stage in STAGES[1:] for path in root.glob(f"*/{stage_file('', stage).name}"))
    return {str(path.relative_to(root)): file_sha256(path) for path in graphs}


def record_key(*, candidates: Candidates, weights_sha256: str | None, exported: str | os.PathLike[str] | None,
               image_size: tuple[int, int], max_disparity: float, scale: float) -> dict[str, Any]:
    """What a measurement depends on: the machine (CPU model and flags, :func:`cpu_key`), the
    runtime versions, the weights' and exported graphs' SHA-256, the image size, search range,
    input scale and threads, and the candidates measured."""
    return {"format": RECORD_FORMAT, "machine": {"cpu": cpu_key(), "model": cpu_model(), "arch": platform.machine()},
            "runtimes": runtime_versions(), "weights_sha256": weights_sha256, "graphs": graph_checksums(exported),
            "image_size": list(image_size), "max_disparity": max_disparity, "scale": scale,
            "threads": default_threads() or os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "candidates": [candidate.name for candidate in candidates.usable]}


def record_path(key: Mapping[str, Any]) -> Path:
    """Where the record of ``key`` lives: ``<cache root>/backend_auto/<cpu>/<key digest>.json``."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return cache_root() / "backend_auto" / str(key["machine"]["cpu"]) / f"{digest}.json"


def read_record(path: Path, key: Mapping[str, Any]) -> dict[str, float] | None:
    """Each candidate's time (s) recorded at ``path`` for ``key``; None where there is no record,
    or it is unreadable, another key's or without a time for every candidate of ``key``."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    times = record.get("times_s") if isinstance(record, dict) and record.get("key") == key else None
    names = key["candidates"]
    if not isinstance(times, dict) or not all(isinstance(times.get(name), (int, float)) for name in names):
        return None
    return {name: float(times[name]) for name in names}


def write_record(path: Path, record: Mapping[str, Any]) -> str | None:
    """Write ``record`` to ``path`` in one step (a reader sees all of it or none); None, or why not."""
    return keep_text(path, json.dumps(record, indent=1, sort_keys=True))


@dataclass(frozen=True)
class AutoPick:
    """What ``backend: auto`` picked: ``candidate``, every measured candidate's time
    (``times_s``, empty where there was one candidate), what was ``refused`` and why, the image
    ``size`` (H, W) and network ``network_range`` measured at, and where the measurement is
    recorded (``recorded``: the file, or why it is not; ``reused``: read there, not measured now)."""

    candidate: Candidate
    times_s: Mapping[str, float]
    refused: Mapping[str, str]
    size: tuple[int, int]
    network_range: int
    recorded: str
    reused: bool = False

    @property
    def note(self) -> str:
        """One line for the log, /diagnostics and the tools' stderr: the pick and why."""
        picked = self.candidate.name
        refusals = "".join(f"; {name}: {why}" for name, why in self.refused.items())
        if not self.times_s:
            return f"backend auto: {picked} (the only candidate{refusals})"
        others = ", ".join(f"{name} {seconds * 1e3:.0f} ms" for name, seconds in self.times_s.items() if name != picked)
        when = "measured earlier" if self.reused else "measured"
        return (f"backend auto: {picked} ({when} {self.times_s[picked] * 1e3:.0f} ms to stage {STAGES[-1]} at "
                f"{self.size[1]}x{self.size[0]}, network range {self.network_range} px, vs {others}{refusals}; "
                f"{self.recorded})")


def pick_backend(candidates: Candidates, *, key: Mapping[str, Any] | None, build: Build, measure: Measure,
                 size: tuple[int, int], network_range: int) -> AutoPick:
    """The fastest of ``candidates`` (at least one): the only one unmeasured; else from the record
    of ``key`` where there is one, else all built and timed by ``measure`` now and recorded
    (``key`` None, e.g. weights without a file: measured, not recorded). An unwritable record is
    logged in one line and the pick stands."""
    usable, refused = candidates.usable, dict(candidates.refused)
    if not usable:
        raise ValueError(f"backend auto has no candidate to run: {'; '.join(f'{n}: {w}' for n, w in refused.items())}")
    if len(usable) == 1:
        return AutoPick(usable[0], {}, refused, size, network_range, recorded="not measured")
    found = recorded_pick(usable, key=key)
    if found is not None:
        return AutoPick(found[0], found[1], refused, size, network_range, recorded=f"recorded in {found[2]}",
                        reused=True)
    path = None if key is None else record_path(key)
    times = measure({candidate.name: build(candidate) for candidate in usable})
    fastest = _fastest(usable, times)
    if path is None:
        return AutoPick(fastest, times, refused, size, network_range, recorded="not recorded: weights without a file")
    failure = write_record(path, {"key": key, "pick": fastest.name, "times_s": times, "refused": refused})
    if failure is not None:
        LOG.warning("hsm_ros: backend auto measures again at the next start: %s", failure)
    return AutoPick(fastest, times, refused, size, network_range,
                    recorded=f"recorded in {path}" if failure is None else f"not recorded: {failure}")


def recorded_pick(usable: tuple[Candidate, ...], *, key: Mapping[str, Any] | None,
                  ) -> tuple[Candidate, dict[str, float], Path] | None:
    """The fastest of ``usable`` by the record of ``key``, the record's times and its file; None
    where there is no such record (or no ``key``)."""
    if key is None:
        return None
    path = record_path(key)
    times = read_record(path, key)
    return None if times is None else (_fastest(usable, times), times, path)


def _fastest(usable: tuple[Candidate, ...], times: Mapping[str, float]) -> Candidate:
    """The candidate of ``usable`` with the least time (the first of equal ones)."""
    return min(usable, key=lambda candidate: times[candidate.name])
