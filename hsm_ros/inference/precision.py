"""Which floating-point precision a machine runs the network fastest in (no torch import needed)."""

from __future__ import annotations

import os
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: CPU flags (``lscpu`` / /proc/cpuinfo) with native bf16 dot products that oneDNN uses.
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def _first_processor_field(key: str, cpuinfo: Path) -> str:
    """The value of ``key`` for the first processor in /proc/cpuinfo, empty where it is not
    readable (e.g. macOS) or has no such line."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return ""
    for line in text.splitlines():
        if line.startswith(key):
            return line.partition(":")[2].strip()
    return ""


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's flags, empty where unknown."""
    return frozenset(_first_processor_field("flags", cpuinfo).split())


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The first processor's model name ("AMD EPYC 9R14 ..."), empty where unknown."""
    return _first_processor_field("model name", cpuinfo)


#: The flags a benchmark records: what decides which kernels (and precisions) run fast.
NOTABLE_CPU_FLAGS = frozenset({"avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16",
                               "amx_int8", "avx512_fp16"})


def machine_report(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """What a benchmark report records of the machine it ran on: ``platform``, ``processor`` (the
    CPU model, else the architecture), ``cpu_flags`` (its :data:`NOTABLE_CPU_FLAGS`, sorted) and
    ``cpus`` (the CPU count); reports of one machine have equal records."""
    return {"platform": platform.platform(), "processor": cpu_model(cpuinfo) or platform.machine(),
            "cpu_flags": sorted(cpu_flags(cpuinfo) & NOTABLE_CPU_FLAGS), "cpus": os.cpu_count()}


def machine_text(report: Mapping[str, Any] | None = None) -> str:
    """A :func:`machine_report` (this machine's by default) as a results file names it:
    ``"AMD EPYC, 2 CPUs, flags avx2 fma, Linux-..."``."""
    report = machine_report() if report is None else report
    flags = " ".join(report["cpu_flags"]) or "none of the notable ones"
    return f"{report['processor']}, {report['cpus']} CPUs, flags {flags}, {report['platform']}"


def cpu_has_fast_bf16(flags: frozenset[str] | None = None) -> bool:
    """True where the CPU has native bf16 arithmetic (AMX or AVX-512 BF16)."""
    return any(flag in (cpu_flags() if flags is None else flags) for flag in BF16_CPU_FLAGS)


#: oneDNN's bf16 convolutions run on a CPU with every flag of one of these sets; elsewhere they
#: raise ("mkldnn_convolution: bf16 path needs the cpu support ..."), and torch's other kernels
#: emulate bf16 about a hundred times slower than fp32.
BF16_CONVOLUTION_FLAGS = (("avx512bw", "avx512vl", "avx512dq"), ("avx_ne_convert",))


def bf16_refusal(flags: frozenset[str] | None = None, model: str | None = None) -> str | None:
    """Why this CPU cannot run the network in bf16, in one sentence naming the flags it needs and
    the CPU (``model``, default :func:`cpu_model`); None where it can, or where its flags are
    unknown (no /proc/cpuinfo flags line, e.g. macOS or an ARM CPU: torch decides there)."""
    flags = cpu_flags() if flags is None else flags
    if not flags or any(flags.issuperset(needed) for needed in BF16_CONVOLUTION_FLAGS):
        return None
    model = cpu_model() if model is None else model
    needed = " or ".join(" + ".join(names) for names in BF16_CONVOLUTION_FLAGS)
    return (f"precision bf16 needs a CPU with {needed} (oneDNN's bf16 convolutions); this one "
            f"({model or 'model unknown'}) has neither set: use fp32, or auto, which picks fp32 here")


#: The precisions the network runs in; "auto" picks per device (:func:`resolve_precision`).
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def resolve_precision(precision: str, device_type: str, *, flags: frozenset[str] | None = None,
                      model: str | None = None) -> str:
    """``precision`` for a device of ``device_type`` ("cpu", "cuda", ...): "auto" is fp16 on CUDA,
    bf16 on CPUs with native bf16 arithmetic (see :func:`cpu_has_fast_bf16`), fp32 elsewhere.
    ValueError for an unknown name, fp16 off CUDA (CPUs have no fast float16 path), or bf16 on a
    CPU that cannot run it (:func:`bf16_refusal`; ``flags`` and ``model`` default to this CPU's)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        if device_type == "cuda":
            return "fp16"
        fast = device_type == "cpu" and cpu_has_fast_bf16(flags) and bf16_refusal(flags, model) is None
        return "bf16" if fast else "fp32"
    if precision == "fp16" and device_type != "cuda":
        raise ValueError(f"precision fp16 needs a CUDA device, got {device_type}; on the CPU use bf16 (or auto)")
    if precision == "bf16" and device_type == "cpu" and (refusal := bf16_refusal(flags, model)) is not None:
        raise ValueError(refusal)
    return precision
