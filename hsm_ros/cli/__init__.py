"""Command-line entry points: argument parsing only, the work lives in the library."""

import argparse
from pathlib import Path

from .. import sizes
from ..choices import (
    AUTO_BACKEND,
    DEFAULT_BACKEND,
    DEFAULT_DEVICE,
    DEFAULT_PRECISION,
    EXPORTED_BACKENDS,
    EXPORTED_READERS,
    MATCHER_BACKENDS,
)
from ..inference.precision import PRECISIONS, resolve_precision


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``, width first; an argparse error for anything else."""
    try:
        return sizes.parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def positive_float(text: str) -> float:
    """A positive, finite number (a search range, an input scale); an argparse error (exit 2) for anything else."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def check_precision(parser: argparse.ArgumentParser, precision: str, device: str = "cpu") -> None:
    """An argparse error (exit 2) where ``device`` ("cpu", "cuda:1", ...) cannot run ``precision``
    (e.g. bf16 on a CPU without the flags it needs), before any network is loaded."""
    try:
        resolve_precision(precision, device.partition(":")[0])
    except ValueError as error:
        parser.error(str(error))


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """``--device``, as the tools that run one matcher take it (checked by :func:`check_precision`)."""
    parser.add_argument("--device", default=DEFAULT_DEVICE,
                        help=f"cpu, cuda, cuda:1, ... (default {DEFAULT_DEVICE}); backend tensorrt runs on cuda[:N], "
                             "onnxruntime and openvino on the CPU")


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision``, as the tools that run one matcher take it (checked by :func:`check_precision`)."""
    parser.add_argument("--precision", choices=PRECISIONS, default=DEFAULT_PRECISION,
                        help=f"network precision (default {DEFAULT_PRECISION}); auto: fp16 on CUDA, bf16 on CPUs with "
                             "native bf16 (AMX, AVX-512 BF16), fp32 elsewhere; onnxruntime and openvino run fp32, "
                             "tensorrt fp16 (auto) or fp32")


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend`` and ``--exported DIR``, as the tools that run one matcher take them (checked
    by :func:`check_backend`)."""
    parser.add_argument("--backend", default=DEFAULT_BACKEND, choices=MATCHER_BACKENDS,
                        help="fast (batch norm folded, oneDNN, channels-last), eager (as trained), onnxruntime or "
                             "openvino (the CPU) or tensorrt (--device cuda[:N]): the graphs of --exported in that "
                             "runtime; auto: on the CPU the (backend, precision) measured fastest at the image's size among "
                             "the ones that run accurately here and --exported, measured once per machine and recorded "
                             "(said on stderr; docs/export.md); "
                             f"default {DEFAULT_BACKEND}")
    parser.add_argument("--exported", type=Path, metavar="DIR",
                        help=f"with --backend {', '.join(EXPORTED_BACKENDS)} or auto: the stages hsm_export wrote "
                             "(for these weights, the images' size and this search range)")


def check_backend(parser: argparse.ArgumentParser, backend: str, exported: Path | None) -> None:
    """An argparse error where ``--exported`` and ``--backend`` do not go together."""
    if backend in EXPORTED_BACKENDS and exported is None:
        parser.error(f"--backend {backend} runs the stages of --exported DIR (write them with hsm_export)")
    if backend not in EXPORTED_READERS and exported is not None:
        parser.error(f"--exported goes with --backend {', '.join(EXPORTED_BACKENDS)} or {AUTO_BACKEND}, not {backend}")
