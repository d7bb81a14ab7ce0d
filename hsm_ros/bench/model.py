"""Per-stage latency of the network alone: each backend beside the published way of computing it.

All backends run in this process, one after the other, on the same inputs (scikit-image's
Middlebury motorcycle pair resized to each size, so the features are those of a real scene).
A stage's **latency** is the time from the call to that stage's result (the anytime number); its
**time** is its own share. FLOPs per stage are counted by ``torch.utils.flop_counter`` on the
eager network (the same arithmetic for every backend), so ``GFLOP/s`` = stage FLOPs / stage time,
printed beside the rate of a large matrix product measured in the same run: how much of what
this machine can do each stage gets.
"""

from __future__ import annotations

import copy
import dataclasses
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from ..choices import EXPORTED_BACKENDS, TORCH_BACKENDS
from ..inference.checkpoint import IMAGENET, Weights
from ..inference.exported import ExportedStages, RuntimeOptions
from ..inference.precision import machine_report, resolve_precision
from ..model import STAGES, HSMNet, InferenceOptions, optimise_for_inference
from ..model.inference import DTYPES
from ..model.network import device_clock


class PublishedStyleHSMNet(HSMNet):
    """The published implementation's way of computing the same network, kept as the yardstick.

    The feature volume is filled by a Python loop, one slice assignment per disparity bin; batch
    norm runs as its own pass after every convolution; the default convolution dispatch (which
    sends small batch-1 3D convolutions to ``slow_conv3d``); float32, eager. Same weights, same
    function as :class:`HSMNet`.
    """

    def build_volume(self, left: torch.Tensor, right: torch.Tensor, num_bins: int) -> torch.Tensor:
        batch, channels, height, width = left.shape
        volume = left.new_zeros(batch, channels, num_bins, height, width)
        for disparity in range(num_bins):
            volume[:, :, disparity, :, disparity:] = (left[..., disparity:] - right[..., : width - disparity]).abs()
        return volume


#: Leave-one-out variants of "fast" (``--ablation``): what each rewrite buys within the others.
ABLATIONS = tuple(f"fast-no-{field.name.replace('_', '-')}" for field in dataclasses.fields(InferenceOptions))


def build_backend(network: HSMNet, backend: str) -> HSMNet:
    """An eval-mode network for ``backend`` with ``network``'s weights.

    ``backend`` is "baseline", one of ``TORCH_BACKENDS`` or one of ``ABLATIONS``.
    """
    device = next(network.parameters()).device
    if backend == "baseline":
        baseline = PublishedStyleHSMNet().to(device)
        baseline.load_state_dict(network.state_dict())
        return baseline.eval()
    if backend == "eager":
        return network.eval()
    if backend == "fast":
        return optimise_for_inference(network, InferenceOptions.for_device(device))
    if backend in ABLATIONS:
        lever = backend.removeprefix("fast-no-").replace("-", "_")
        return optimise_for_inference(network, dataclasses.replace(InferenceOptions(), **{lever: False}))
    raise ValueError(f"unknown backend {backend!r}: choose from baseline, {', '.join(TORCH_BACKENDS + ABLATIONS)}")


#: The precisions each exported backend runs in (the graphs are fp32; TensorRT builds fp16 engines of them).
EXPORTED_PRECISIONS = {"onnxruntime": ("fp32",), "openvino": ("fp32",), "tensorrt": ("fp16", "fp32")}


def exported_backend(network: HSMNet, directory: Path, *, runtime: str, width: int, height: int,
                     max_disparity: int, precision: str, device: torch.device) -> ExportedStages:
    """``network``'s stages exported to ``directory`` for ``width x height`` inputs at
    ``max_disparity``, loaded by ``runtime`` (an exported backend) with torch's thread count, in
    ``precision`` (fp16: tensorrt's fp16 engines) on ``device`` (tensorrt: its CUDA index)."""
    from ..export import export_stages

    written = export_stages(Weights.of_network(network), directory, max_disparity=max_disparity,
                            input_size=(height, width))
    options = RuntimeOptions(device_index=device.index or 0, fp16=precision == "fp16")
    return ExportedStages(written[0].parent, runtime=runtime, options=options)


def benchmark_inputs(width: int, height: int, *, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The motorcycle pair resized to ``width x height``, ImageNet-normalised ``(1, 3, H, W)`` tensors."""
    from .accuracy import motorcycle

    pair = motorcycle()
    resized = [cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA) for image in (pair.left, pair.right)]
    left, right = (torch.from_numpy(IMAGENET(image))[None].to(device) for image in resized)
    return left, right


def stage_flops(network: HSMNet, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int) -> dict[int, int]:
    """FLOPs (multiply-add = 2) of each stage alone, counted on one run of ``network``."""
    counter = FlopCounterMode(display=False)
    flops, counted = {}, 0
    with counter:
        for output in network.stages(left, right, max_disparity=max_disparity):
            total = counter.get_total_flops()
            flops[output.stage], counted = total - counted, total
    return flops


def matmul_rate(*, device: torch.device, dtype: torch.dtype = torch.float32, repeats: int = 5) -> float:
    """GFLOP/s of a large square matrix product (2048 on the CPU, 8192 on a GPU), best of ``repeats``."""
    size = 8192 if device.type == "cuda" else 2048
    a = torch.randn(size, size, device=device, dtype=dtype)
    best = float("inf")
    for _ in range(repeats + 1):
        started = device_clock(device)
        a @ a
        best = min(best, device_clock(device) - started)
    return 2 * size**3 / best / 1e9


def _timed_run(network: HSMNet | ExportedStages, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int
               ) -> Iterator[tuple[int, float, torch.Tensor, int]]:
    """Yield (stage, latency s, disparity, peak bytes) for one pass; peak memory on CUDA only.
    Exported stages take the views as arrays: the conversion is timed with them."""
    device = left.device
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    started = device_clock(device)
    if isinstance(network, ExportedStages):
        views = (left.cpu().numpy(), right.cpu().numpy())
        answers = ((answer.stage, torch.from_numpy(answer.disparity)[None])
                   for answer in network.stages(*views, max_disparity=max_disparity))
    else:
        answers = ((output.stage, output.disparity.float()) for output in network.stages(left, right,
                                                                                         max_disparity=max_disparity))
    for stage, disparity in answers:
        latency = device_clock(device) - started
        peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else 0
        yield stage, latency, disparity, peak


def run(
    network: HSMNet,
    *,
    sizes: list[tuple[int, int]],
    max_disparity: int,
    backends: list[str],
    baseline: bool,
    device: torch.device,
    precisions: list[str],
    repeats: int,
    warmup: int,
    progress: bool = True,
) -> dict[str, Any]:
    """Median per-stage latency of every (size, backend, precision), with ratios to the first row.
    ``precisions`` are names of :data:`hsm_ros.inference.precision.PRECISIONS` ("auto" is resolved for
    ``device``); the network runs cast to each, as :class:`hsm_ros.StereoMatcher` runs it."""
    precisions = list(dict.fromkeys(resolve_precision(precision, device.type) for precision in precisions))
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got {repeats}, {warmup}")
    network = network.to(device).eval()
    variants = [("baseline", "fp32")] if baseline else []
    variants += [(backend, precision) for backend in backends for precision in precisions]
    report: dict[str, Any] = {
        "machine": {**machine_report(), "threads": torch.get_num_threads(), "torch": str(torch.__version__),
                    "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"},
        "matmul_gflops": {precision: matmul_rate(device=device, dtype=DTYPES[precision])
                          for precision in dict.fromkeys(["fp32", *precisions])},
        "date": time.strftime("%Y-%m-%d"),
        "max_disparity": max_disparity, "repeats": repeats, "warmup": warmup, "rows": [],
    }
    bar = tqdm(total=len(sizes) * len(variants) * (repeats + warmup), desc="hsm_bench model", unit="run",
               disable=not progress)
    for width, height in sizes:
        report["rows"] += _size_rows(network, width, height, variants=variants, max_disparity=max_disparity,
                                     device=device, repeats=repeats, warmup=warmup, bar=bar)
    bar.close()
    report["reference_row"] = f"{variants[0][0]} {variants[0][1]}"
    return report


def _size_rows(network: HSMNet, width: int, height: int, *, variants: list[tuple[str, str]], max_disparity: int,
               device: torch.device, repeats: int, warmup: int, bar: tqdm) -> list[dict[str, Any]]:
    """:func:`run`'s rows of one input size: per (backend, precision) of ``variants`` and stage,
    latency, own time, FLOPs and rate, speedup over and largest disparity difference from the
    first variant, and (CUDA) peak memory."""
    inputs = benchmark_inputs(width, height, device=device)
    flops = stage_flops(network, *inputs, max_disparity=max_disparity)
    reference: dict[int, torch.Tensor] = {}
    first_latency: dict[int, float] = {}
    rows = []
    for backend, precision in variants:
        if backend in EXPORTED_BACKENDS:
            if precision not in EXPORTED_PRECISIONS[backend]:
                bar.update(repeats + warmup)
                continue
            with tempfile.TemporaryDirectory() as directory:
                model: HSMNet | ExportedStages = exported_backend(network, Path(directory), runtime=backend,
                                                                  width=width, height=height,
                                                                  max_disparity=max_disparity, precision=precision,
                                                                  device=device)
        else:
            model = build_backend(network, backend)
            if precision != "fp32":
                model = (copy.deepcopy(model) if model is network else model).to(DTYPES[precision])
        # The exported graphs take float32 views at every precision.
        left, right = (tensor.to(DTYPES["fp32" if backend in EXPORTED_BACKENDS else precision]) for tensor in inputs)
        measured = _measure(model, left, right, max_disparity=max_disparity, repeats=repeats, warmup=warmup, bar=bar)
        previous = 0.0
        for stage, (latency, peak, disparity) in measured.items():
            reference.setdefault(stage, disparity)
            first_latency.setdefault(stage, latency)
            stage_time = latency - previous
            previous = latency
            rows.append({
                "size": f"{width}x{height}", "backend": backend, "precision": precision, "stage": stage,
                "latency_ms": latency * 1e3, "stage_ms": stage_time * 1e3, "gflop": flops[stage] / 1e9,
                "gflops_per_s": flops[stage] / 1e9 / stage_time if stage_time > 0 else float("nan"),
                "speedup": first_latency[stage] / latency,
                "max_abs_difference_px": float((disparity - reference[stage]).abs().max()),
                "peak_memory_mib": peak / 2**20 if device.type == "cuda" else None,
            })
    return rows


def _measure(model: HSMNet | ExportedStages, left: torch.Tensor, right: torch.Tensor, *, max_disparity: int, repeats: int,
             warmup: int, bar: tqdm) -> dict[int, tuple[float, int, torch.Tensor]]:
    """Per stage from 1 on, in order: the median latency (s) of ``repeats`` timed calls after
    ``warmup`` untimed ones, the peak memory (bytes) of all calls and the last call's disparity;
    ``bar`` advances once per call."""
    latencies: dict[int, list[float]] = {stage: [] for stage in STAGES[1:]}
    peaks: dict[int, int] = {}
    disparities: dict[int, torch.Tensor] = {}
    for repeat in range(warmup + repeats):
        for stage, latency, disparity, peak in _timed_run(model, left, right, max_disparity=max_disparity):
            if repeat >= warmup:
                latencies[stage].append(latency)
            peaks[stage], disparities[stage] = max(peak, peaks.get(stage, 0)), disparity
        bar.update(1)
    return {stage: (statistics.median(latencies[stage]), peaks[stage], disparities[stage]) for stage in STAGES[1:]}


def format_table(report: dict[str, Any]) -> str:
    machine = report["machine"]
    rates = ", ".join(f"{precision} {rate:.0f} GFLOP/s" for precision, rate in report["matmul_gflops"].items())
    lines = [
        f"{machine['device']} ({machine['processor']}; {' '.join(machine['cpu_flags'])}; {machine['threads']} threads), "
        f"torch {machine['torch']}, "
        f"D = {report['max_disparity']}, median of {report['repeats']} after {report['warmup']} warm-up; "
        f"large matrix product: {rates}; speed-up and max |difference| relative to {report['reference_row']}",
        "",
        "| size | backend | precision | stage | latency ms | stage ms | GFLOP | GFLOP/s | speed-up | max diff px |"
        + (" peak MiB |" if machine["device"] != "cpu" else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if machine["device"] != "cpu" else ""),
    ]
    for row in report["rows"]:
        line = (f"| {row['size']} | {row['backend']} | {row['precision']} | {row['stage']} | {row['latency_ms']:.1f} | "
                f"{row['stage_ms']:.1f} | {row['gflop']:.2f} | {row['gflops_per_s']:.0f} | {row['speedup']:.2f}x | "
                f"{row['max_abs_difference_px']:.1e} |")
        if row["peak_memory_mib"] is not None:
            line += f" {row['peak_memory_mib']:.0f} |"
        lines.append(line)
    return "\n".join(lines)

