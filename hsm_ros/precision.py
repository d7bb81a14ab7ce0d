"""Which floating-point precision a machine runs the network fastest in (no torch import needed)."""

from __future__ import annotations

from pathlib import Path

#: CPU flags (``lscpu`` / /proc/cpuinfo) with native bf16 dot products that oneDNN uses.
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's flags, empty where /proc/cpuinfo is not readable (e.g. macOS)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def cpu_has_fast_bf16(flags: frozenset[str] | None = None) -> bool:
    """True where the CPU has native bf16 arithmetic (AMX or AVX-512 BF16)."""
    return any(flag in (cpu_flags() if flags is None else flags) for flag in BF16_CPU_FLAGS)
