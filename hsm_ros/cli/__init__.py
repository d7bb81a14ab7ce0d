"""Command-line entry points: argument parsing only, the work lives in the library."""

import argparse

from .. import sizes
from ..precision import resolve_precision


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``, width first; an argparse error for anything else."""
    try:
        return sizes.parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def check_precision(parser: argparse.ArgumentParser, precision: str, device: str = "cpu") -> None:
    """An argparse error (exit 2) where ``device`` ("cpu", "cuda:1", ...) cannot run ``precision``
    (e.g. bf16 on a CPU without the flags it needs), before any network is loaded."""
    try:
        resolve_precision(precision, device.partition(":")[0])
    except ValueError as error:
        parser.error(str(error))
