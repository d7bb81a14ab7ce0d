"""Command-line entry points: argument parsing only, the work lives in the library."""

import argparse

from .. import sizes


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``, width first; an argparse error for anything else."""
    try:
        return sizes.parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
