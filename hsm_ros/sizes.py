"""Image sizes written as text ("640x480"): the one parser for the command line and parameters."""

from __future__ import annotations


def parse_size(text: str, *, name: str = "size") -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``, width first; ValueError naming ``name`` for anything else."""
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"{name} must look like 640x480, got '{text}'") from None
    if width < 1 or height < 1:
        raise ValueError(f"{name} must be positive, got '{text}'")
    return width, height
