"""``hsm_export --size WxH --out DIR``: the network's stages as ONNX graphs, one per stage.

Writes ``stage_1.onnx``, ``stage_2.onnx`` and ``stage_3.onnx`` for the weights (default: the
shipped ones) into ``DIR/<W>x<H>_<D>px/`` for each input scale: the network input size (the
images scaled and padded) and the network search range that scale runs at. The graphs are
static (the pyramid pooling's windows follow the size), so an export serves images of one size
at one search range. By default the scales are ``--input-scale`` and every smaller one that
``scale_policy: auto`` may choose from the weights' accuracy table, so that hsm_node runs its
scale policy on the exported stages unchanged; ``--scale`` names them instead.

Stage 1 takes the two normalised, padded images (``(1, 3, H, W)``) and returns its disparity and
entropy and the tensors stage 2 takes, and so on. Each graph is checked by onnx.checker and
carries the search range, input size, bin spacing, input normalisation, validated ranges and the
weights' SHA-256 in its metadata. Run them with ``hsm_disparity --backend onnxruntime|openvino
--exported DIR`` or ``hsm_node -p backend:=onnxruntime -p exported:=DIR`` (same size and range).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ..choices import DEFAULT_MAX_DISPARITY, DEFAULT_SCALE
from ..sizes import parse_size
from . import positive_float
from .signals import tool_main

if TYPE_CHECKING:  # torch only once the arguments are parsed
    from ..inference.checkpoint import Weights


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="export directory (one subdirectory per scale)")
    parser.add_argument("--weights", type=Path, help="checkpoint (default: the shipped weights)")
    parser.add_argument("--size", required=True, help="WxH of the images the graphs will run on, e.g. 1280x720")
    parser.add_argument("--max-disparity", type=positive_float, default=DEFAULT_MAX_DISPARITY,
                        help=f"search range in input pixels (default {DEFAULT_MAX_DISPARITY:g}, hsm_node's and "
                             "hsm_disparity's); the bins are fixed per export")
    parser.add_argument("--input-scale", type=float, default=DEFAULT_SCALE,
                        help=f"the matcher's input scale (default {DEFAULT_SCALE:g}): exported with every smaller "
                             "scale scale_policy auto may choose")
    parser.add_argument("--scale", type=positive_float, action="append",
                        help="export this input scale alone (repeat for several) instead of --input-scale's set")
    return parser


def export_scales(weights: Weights, *, max_disparity: float, input_scale: float) -> list[float]:
    """``input_scale`` and the scales ``scale_policy: auto`` may choose below it from the weights'
    accuracy table (none without a table), largest first."""
    table = weights.accuracy_table
    policy = [] if table is None else table.scales_for(max_disparity, input_scale=input_scale)
    return sorted({input_scale, *policy}, reverse=True)


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        width, height = parse_size(args.size)
    except ValueError as error:
        parser.error(str(error))
    from ..anytime import AccuracyTableError
    from ..export import export_stages
    from ..inference.checkpoint import CheckpointError, Weights
    from ..inference.geometry import network_input_size, network_max_disparity

    started = time.perf_counter()
    try:
        weights = Weights.load(args.weights)
        scales = args.scale or export_scales(weights, max_disparity=args.max_disparity, input_scale=args.input_scale)
        variants: dict[tuple[tuple[int, int], int], list[float]] = {}
        for scale in scales:
            key = (network_input_size(height, width, scale), network_max_disparity(args.max_disparity, scale))
            variants.setdefault(key, []).append(scale)
        for (input_size, max_disparity), shared in variants.items():
            written = export_stages(weights, args.out, max_disparity=max_disparity, input_size=input_size,
                                    image_size=(height, width))
            print(f"scale {', '.join(f'{scale:g}' for scale in shared)}: {input_size[1]}x{input_size[0]} network "
                  f"inputs at a {max_disparity} px network range -> {written[0].parent} "
                  f"({sum(path.stat().st_size for path in written) / 1e6:.1f} MB)", flush=True)
    except (CheckpointError, AccuracyTableError, FileNotFoundError, ValueError, OSError) as error:
        print(f"hsm_export: error: {error}", file=sys.stderr)
        return 1
    print(f"exported {width}x{height} images at {len(variants)} network input size(s) to {args.out} in "
          f"{time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
