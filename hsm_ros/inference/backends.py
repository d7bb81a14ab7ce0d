"""Which backend runs a matcher's network, on what and in which precision: the torch network
(``fast``, ``eager``) on a torch device, or exported stages in ONNX Runtime, OpenVINO or
TensorRT; ``auto`` is measured on the CPU (:mod:`.backend_auto`, through the matcher) and
resolved by :func:`resolve_backend`'s rule on CUDA and where nothing can be measured. No torch
is imported for the exported backends."""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..choices import AUTO_BACKEND, DEFAULT_BACKEND, EXPORTED_BACKENDS, EXPORTED_READERS, MATCHER_BACKENDS
from .exported import RuntimeOptions, has_tensorrt
from .precision import resolve_precision

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class BackendChoice:
    """What a matcher runs: ``backend`` ("auto" resolved), the ``exported`` directory (None: the
    torch network), the ``device`` it runs on ("cpu", "cuda:1", ...: torch's for the torch
    backends, the runtime's for the exported ones), the ``precision`` asked for (an exported
    backend's: "fp32" or "fp16"), and the exported runtime's ``runtime`` options."""

    backend: str
    exported: str | os.PathLike[str] | None
    device: str
    precision: str
    runtime: RuntimeOptions | None


def choose_backend(backend: str, *, exported: str | os.PathLike[str] | None, device: str | torch.device,
                   precision: str) -> BackendChoice:
    """:class:`BackendChoice` of the matcher's arguments; ValueError for an unknown backend or
    device, exported stages without an exported backend or the other way round, or a torch backend
    where torch is not installed."""
    check_backend(backend, exported=exported)
    if backend == AUTO_BACKEND:
        backend = backend_to_run(backend, exported=exported is not None, device=device, precision=precision)
        exported = exported if backend in EXPORTED_BACKENDS else None
    if backend not in EXPORTED_BACKENDS:
        return BackendChoice(backend, None, str(parse_device(device, backend=backend)), precision, None)
    runtime = exported_runtime_options(backend, device, precision)
    return BackendChoice(backend, exported, f"cuda:{runtime.device_index}" if backend == "tensorrt" else "cpu",
                         "fp16" if runtime.fp16 else "fp32", runtime)


def check_backend(backend: str, *, exported: str | os.PathLike[str] | None) -> None:
    """ValueError, naming the values, for an unknown ``backend``, an exported backend without
    ``exported`` stages, or ``exported`` stages beside a torch backend (``auto`` takes either)."""
    if backend not in MATCHER_BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(MATCHER_BACKENDS)}, got {backend!r}")
    if backend in EXPORTED_BACKENDS and exported is None:
        raise ValueError(f"backend {backend} runs exported stages: give the hsm_export directory (--exported DIR, "
                         "-p exported:=DIR)")
    if backend not in EXPORTED_READERS and exported is not None:
        raise ValueError(f"backend {backend} runs the torch network, not the exported stages in {exported}: those go "
                         f"with backend {', '.join(EXPORTED_BACKENDS)} or auto")


def installed(module: str) -> bool:
    """Whether ``module`` can be imported here (without importing it)."""
    return importlib.util.find_spec(module) is not None


def backend_to_run(backend: str, *, exported: bool, device: str | torch.device, precision: str,
                   flags: frozenset[str] | None = None) -> str:
    """``backend`` itself, unless it is ``auto``: then :func:`resolve_backend` for ``device``'s
    type at ``precision`` as :func:`~hsm_ros.inference.precision.resolve_precision` resolves it there, on a
    CPU with ``flags`` (default this one's: :func:`~hsm_ros.inference.precision.cpu_flags`)."""
    if backend != AUTO_BACKEND:
        return backend
    device_type = str(device).partition(":")[0]
    return resolve_backend(exported=exported, device_type=device_type,
                           precision=resolve_precision(precision, device_type, flags=flags))


def resolve_backend(*, exported: bool, device_type: str, precision: str) -> str:
    """What ``backend: auto`` runs where it measures nothing (on CUDA, or where no CPU candidate
    can run: :func:`~hsm_ros.inference.matcher.auto_pick`), by the measurements of
    docs/performance.md on one CPU: with ``exported``
    stages, "tensorrt" on CUDA where ONNX Runtime has its TensorRT provider, and on the CPU
    "openvino" where it is installed and the network would run in fp32 (faster than the fast
    backend at every stage; ONNX Runtime is slower, so it is never the pick where torch runs);
    "fast" otherwise (``precision``, resolved: on CPUs with native bf16 the fast backend runs bf16,
    which OpenVINO's fp32 graphs were not measured against). Without torch, exported stages run
    in OpenVINO where it is installed, else in ONNX Runtime."""
    if exported and device_type == "cuda" and has_tensorrt():
        return "tensorrt"
    torch_runs = installed("torch")
    if exported and device_type == "cpu" and (precision == "fp32" or not torch_runs) and installed("openvino"):
        return "openvino"
    return "fast" if torch_runs or not exported else "onnxruntime"


def exported_runtime_options(backend: str, device: str | torch.device, precision: str) -> RuntimeOptions:
    """How exported ``backend`` runs on ``device`` in ``precision``: onnxruntime and openvino on
    the CPU in fp32 ("auto" or "fp32"); tensorrt on "cuda[:N]" in fp16 ("auto" or "fp16") or fp32.
    The device is not torch's: a CPU-only torch (or none) serves a GPU runtime. ValueError otherwise."""
    kind, _, index = str(device).partition(":")
    if backend != "tensorrt":
        if kind != "cpu" or precision not in ("auto", "fp32"):
            raise ValueError(f"backend {backend!r} runs fp32 on the CPU, got device {device} and precision "
                             f"{precision!r}")
        return RuntimeOptions()
    if kind != "cuda" or not (index == "" or index.isdigit()) or precision not in ("auto", "fp16", "fp32"):
        raise ValueError(f"backend 'tensorrt' runs on a CUDA device ('cuda' or 'cuda:N') in fp16 (auto) or fp32, got "
                         f"device {device} and precision {precision!r}")
    return RuntimeOptions(device_index=int(index or 0), fp16=precision != "fp32")


def parse_device(device: str | torch.device, *, backend: str = DEFAULT_BACKEND) -> torch.device:
    """``device`` as torch's, for torch ``backend``; ValueError for one torch or this machine does
    not have, or where torch is not installed."""
    try:
        import torch
    except ImportError as error:
        raise ValueError(f"backend {backend!r} runs the torch network, and torch is not installed here ({error}): "
                         f"pip install 'hsm_ros[torch]', or run exported stages (hsm_export) with backend "
                         f"{', '.join(EXPORTED_BACKENDS)} or auto") from error
    try:
        parsed = torch.device(device)
    except RuntimeError as error:
        raise ValueError(f"not a torch device: {device!r} ({error})") from error
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but CUDA is not available on this machine")
    if parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:N]', got {device!r}")
    return parsed
