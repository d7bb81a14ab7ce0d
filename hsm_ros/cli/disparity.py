"""``hsm_disparity LEFT RIGHT --out DIR``: disparity of one rectified image pair, per stage."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..choices import DEFAULT_CONFIDENCE_THRESHOLD, DEFAULT_MAX_DISPARITY, DEFAULT_SCALE
from . import (
    add_backend_arguments,
    add_device_argument,
    add_precision_argument,
    check_backend,
    check_precision,
    positive_float,
)
from .signals import tool_main

if TYPE_CHECKING:
    import numpy as np


def build_parser() -> argparse.ArgumentParser:
    from ..model import STAGES

    parser = argparse.ArgumentParser(
        prog="hsm_disparity",
        description="Run HSM on a rectified stereo pair and write one disparity map per stage "
        "(stage_<k>.npy: float32 pixels at the input resolution, inf = rejected; stage_<k>.png: colour map).",
    )
    parser.add_argument("left", type=Path, help="left (reference) image file")
    parser.add_argument("right", type=Path, help="right image file, same size")
    parser.add_argument("--out", type=Path, required=True, help="output directory (created if needed)")
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument("--weights", type=Path, help="checkpoint: published HSM .tar or hsm_train output "
                         "(default: the weights shipped with hsm_ros)")
    weights.add_argument("--random-weights", action="store_true",
                         help="untrained network: exercises the pipeline, the disparities mean nothing")
    parser.add_argument("--max-disparity", type=positive_float, default=DEFAULT_MAX_DISPARITY,
                        help=f"search range in input pixels (default {DEFAULT_MAX_DISPARITY})")
    parser.add_argument("--scale", type=positive_float, default=DEFAULT_SCALE,
                        help=f"input scale, e.g. 1, 0.5, 0.25 (default {DEFAULT_SCALE:g})")
    parser.add_argument("--stages", type=int, default=STAGES[-1], choices=STAGES[1:],
                        help="compute stages 1 .. K (default 3)")
    parser.add_argument("--confidence-threshold", type=float, default=DEFAULT_CONFIDENCE_THRESHOLD,
                        help="mark pixels whose confidence (1 - entropy / log(bins), in [0, 1]) is below this "
                             f"invalid (inf); default {DEFAULT_CONFIDENCE_THRESHOLD:g} keeps every pixel")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_backend_arguments(parser)
    return parser


def read_image(path: Path) -> np.ndarray:
    """An 8-bit image in BGR (or mono) order; 16-bit images keep their upper byte."""
    import cv2
    import numpy as np

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise ValueError(f"cannot read image '{path}' (missing, unreadable or not an image)")
    if image.dtype == np.uint16:
        image = (np.asarray(image, dtype=np.uint16) >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ValueError(f"image '{path}' has unsupported pixel type {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_precision(parser, args.precision, args.device)
    check_backend(parser, args.backend, args.exported)
    import cv2
    import numpy as np

    from ..evaluation.visualize import SCENE_PERCENTILE, colorize_disparity, scene_max_disparity, with_colour_bar
    from ..inference.checkpoint import CheckpointError, Weights
    from ..inference.matcher import MatcherSettings

    try:
        if args.out.exists() and not args.out.is_dir():  # said before any work, not as "[Errno 17] File exists"
            raise ValueError(f"--out {args.out} is a file: give a folder for the stage files (e.g. out/pair)")
        left, right = read_image(args.left), read_image(args.right)
        if left.shape[:2] != right.shape[:2]:
            raise ValueError(f"left and right images differ in size: {left.shape[:2]} vs {right.shape[:2]}")
        if args.random_weights:
            print("hsm_disparity: warning: random weights, the disparities are meaningless", file=sys.stderr)
        settings = MatcherSettings(weights=args.weights, device=args.device, max_disparity=args.max_disparity,
                                   scale=args.scale, confidence_threshold=args.confidence_threshold,
                                   precision=args.precision, backend=args.backend, exported=args.exported,
                                   image_size=left.shape[:2])
        # The warnings are said below, once each, in this tool's words.
        matcher = settings.build(weights=Weights.random() if args.random_weights else None)
        for warning in (matcher.backend_warning, matcher.range_warning):
            if warning is not None:
                print(f"hsm_disparity: warning: {warning}", file=sys.stderr)
        if matcher.backend_choice is not None:
            print(f"hsm_disparity: {matcher.backend_choice}", file=sys.stderr)
        args.out.mkdir(parents=True, exist_ok=True)
        print(f"{left.shape[1]}x{left.shape[0]}, {matcher.describe_search()}, device {matcher.device}, "
              f"precision {matcher.precision}, backend {matcher.backend}")
        print(f"{'stage':>5} {'volume':>7} {'stage ms':>9} {'total ms':>9}  file")
        results = []
        for result in matcher.stages(left, right, channel_order="bgr", max_stage=args.stages):
            stem = args.out / f"stage_{result.stage}"
            np.save(stem.with_suffix(".npy"), result.disparity)
            results.append(result)
            print(f"{result.stage:>5} {'1/' + str(result.scale):>7} {result.compute_time_s * 1e3:9.1f} "
                  f"{result.latency_s * 1e3:9.1f}  {stem}.npy")
        # One scale for every stage, fitted to the finest one's disparities, so the stages compare by eye.
        top = scene_max_disparity(results[-1].disparity)
        for result in results:
            picture = with_colour_bar(colorize_disparity(result.disparity, top), top)
            cv2.imwrite(str(args.out / f"stage_{result.stage}.png"), picture)
        print(f"pictures: stage_K.png, colours 0-{top:.3g} px (the finest stage's {SCENE_PERCENTILE:g}th percentile; "
              "the bar under each), invalid black")
    except (ValueError, FileNotFoundError, CheckpointError, OSError) as error:
        print(f"hsm_disparity: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
