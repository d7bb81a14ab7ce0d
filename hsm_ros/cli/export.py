"""``hsm_export --size WxH --out DIR``: the network's stages as ONNX graphs, one per stage.

Writes ``DIR/stage_1.onnx``, ``stage_2.onnx`` and ``stage_3.onnx`` for the weights (default: the
shipped ones), for images of one size at one search range and input scale (the graphs are
static: the pyramid pooling's windows follow the size). Stage 1 takes the two normalised, padded
images (``(1, 3, H, W)``) and returns its disparity and entropy and the tensors stage 2 takes,
and so on. Each graph is checked by onnx.checker and carries the search range, input size, bin
spacing, input normalisation, validated ranges and the weights' SHA-256 in its metadata. Run them
with ``hsm_disparity --backend onnxruntime|openvino --exported DIR`` (same size, range and scale).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..choices import DEFAULT_MAX_DISPARITY, DEFAULT_SCALE
from ..sizes import parse_size
from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="directory for stage_1.onnx .. stage_3.onnx")
    parser.add_argument("--weights", type=Path, help="checkpoint (default: the shipped weights)")
    parser.add_argument("--size", required=True, help="WxH of the images the graphs will run on, e.g. 1280x720")
    parser.add_argument("--max-disparity", type=float, default=DEFAULT_MAX_DISPARITY,
                        help=f"search range in input pixels (default {DEFAULT_MAX_DISPARITY:g}, hsm_node's and "
                             "hsm_disparity's); the bins are fixed per export")
    parser.add_argument("--scale", type=float, default=DEFAULT_SCALE, help=f"input scale (default {DEFAULT_SCALE:g})")
    return parser


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        width, height = parse_size(args.size)
    except ValueError as error:
        parser.error(str(error))
    from ..checkpoint import CheckpointError, Weights
    from ..export import export_stages
    from ..matcher import network_input_size, network_max_disparity

    started = time.perf_counter()
    try:
        input_size = network_input_size(height, width, args.scale)
        max_disparity = network_max_disparity(args.max_disparity, args.scale)
        written = export_stages(Weights.load(args.weights), args.out, max_disparity=max_disparity,
                                input_size=input_size)
    except (CheckpointError, FileNotFoundError, ValueError, OSError) as error:
        print(f"hsm_export: error: {error}", file=sys.stderr)
        return 1
    sizes = ", ".join(f"{path.name} ({path.stat().st_size / 1e6:.1f} MB)" for path in written)
    print(f"wrote {sizes} to {args.out} in {time.perf_counter() - started:.0f} s: {width}x{height} images at scale "
          f"{args.scale:g} ({input_size[1]}x{input_size[0]} network inputs), network range {max_disparity} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
