"""``hsm_eval DATASET``: score every stage (and OpenCV SGBM) against a dataset's ground truth, or
sweep the paper's perturbations (``--perturb``).

DATASET is one of our rosbag2 MCAP bags, a Middlebury 2014/v3 or 2001/2003 scene (or a folder of
scenes), a KITTI 2012/2015 ``training`` folder, a folder with left/, right/ and disparity/, or
``skimage:motorcycle`` (scikit-image's Middlebury Motorcycle pair); the format is told by layout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..choices import AUTO_BACKEND, DEFAULT_MAX_DISPARITY, DEFAULT_SCALE
from ..evaluation.perturb import PERTURBATIONS
from . import (
    add_backend_arguments,
    add_device_argument,
    add_precision_argument,
    check_backend,
    check_precision,
    positive_float,
)
from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="bag, Middlebury/KITTI/plain folder, or skimage:motorcycle")
    parser.add_argument("--recorded", action="store_true",
                        help="score the disparities the bag records (an hsm_process depth bag with the inputs copied: "
                             "/disparity/stage_<k>, else /disparity) instead of running the network")
    parser.add_argument("--out", type=Path, default=Path("out/eval"), help="report directory (default out/eval)")
    parser.add_argument("--overwrite", action="store_true", help="replace the report --out already holds")
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument("--weights", type=Path, help="checkpoint (default: the shipped weights)")
    weights.add_argument("--random-weights", action="store_true", help="untrained network (pipeline check only)")
    parser.add_argument("--max-disparity", type=positive_float,
                        help="search range in pixels (default: the first frame's hint, e.g. Middlebury's ndisp; "
                             f"else {DEFAULT_MAX_DISPARITY:g}, what hsm_node and hsm_disparity search by default)")
    parser.add_argument("--scale", type=positive_float, default=DEFAULT_SCALE, help=f"input scale (default {DEFAULT_SCALE:g})")
    parser.add_argument("--frames", type=int, help="evaluate at most N frames")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_backend_arguments(parser)
    parser.add_argument("--sgbm", action="store_true", help="also score OpenCV SGBM (Middlebury's SGBM2 settings)")
    parser.add_argument("--gt-scale", type=float,
                        help="Middlebury 2001/2003 ground-truth factor for scenes it does not know by name")
    parser.add_argument("--perturb", action="append", choices=[*PERTURBATIONS, "all"], metavar="KIND",
                        help=f"sweep a perturbation of the right view instead: {', '.join(PERTURBATIONS)} or all "
                             "(repeatable); writes robustness.json, robustness.md, robustness_KIND.png (always with SGBM)")
    parser.add_argument("--levels", type=int,
                        help="levels per sweep, spread over its range, first and last kept (default: all)")
    return parser


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_precision(parser, args.precision, args.device)
    check_backend(parser, args.backend, args.exported)
    if args.recorded and (args.weights or args.random_weights or args.perturb or args.sgbm):
        parser.error("--recorded scores what the bag holds: --weights, --random-weights, --perturb and --sgbm "
                     "run the network or SGBM")
    held = [name for name in ("report.json", "robustness.json") if (args.out / name).exists()]
    if held and not args.overwrite:
        print(f"hsm_eval: error: {args.out} already holds {' and '.join(held)} (replace it with --overwrite, or give "
              "another --out)", file=sys.stderr)
        return 1
    from ..datasets import open_dataset
    from ..evaluation.report import evaluate, format_report
    from ..evaluation.robustness import format_sweeps, sweep, write_sweeps
    from ..inference.checkpoint import CheckpointError, Weights
    from ..inference.matcher import MatcherSettings

    try:
        dataset = open_dataset(args.dataset, gt_scale=args.gt_scale)
        if args.recorded:
            return _score_recorded(dataset, args)
        frames = list(dataset.frames(max_frames=args.frames)) if args.perturb else None
        first = frames[0] if frames else None
        if first is None and (args.max_disparity is None or args.backend == AUTO_BACKEND):
            first = next(iter(dataset.frames(max_frames=1)), None)
        max_disparity = args.max_disparity
        if max_disparity is None:
            max_disparity = first.max_disparity if first is not None and first.max_disparity else DEFAULT_MAX_DISPARITY
        # backend auto measures at the first frame's size.
        first_size = None if first is None else (int(first.left.shape[0]), int(first.left.shape[1]))
        if args.random_weights:
            print("hsm_eval: warning: random weights, the scores mean nothing", file=sys.stderr)
        weights = Weights.random() if args.random_weights else Weights.load(args.weights)
        matcher = MatcherSettings(device=args.device, max_disparity=max_disparity, scale=args.scale,
                                  precision=args.precision, backend=args.backend,
                                  exported=args.exported, image_size=first_size).build(weights=weights, warn=True)
        if matcher.backend_choice is not None:
            print(f"hsm_eval: {matcher.backend_choice}", file=sys.stderr)
        if frames is not None:  # --perturb: its frames were read above
            kinds = list(PERTURBATIONS) if "all" in args.perturb else list(dict.fromkeys(args.perturb))
            report = sweep(frames, matcher=matcher, kinds=kinds, levels=args.levels,
                           progress=lambda message: print(f"hsm_eval: {message}", file=sys.stderr))
            report = {"dataset": str(args.dataset), "format": dataset.format,
                      "weights": "random" if args.random_weights else str(args.weights or "shipped default"), **report}
            written = write_sweeps(report, args.out)
            print(format_sweeps(report))
            print(f"\nwrote {', '.join(str(path) for path in written)}")
            return 0
        report = evaluate(dataset, matcher=matcher, out=args.out, sgbm=args.sgbm, max_frames=args.frames)
    except (CheckpointError, FileNotFoundError, ValueError) as error:
        print(f"hsm_eval: error: {error}", file=sys.stderr)
        return 1
    print(format_report(report))
    print(f"\nwrote {args.out}/report.json, report.md, first_frame.png"
          + (", errors_by_range.png" if "ranges" in next(iter(report["methods"].values())) else ""))
    return 0


def _score_recorded(dataset: Any, args: argparse.Namespace) -> int:
    """``--recorded``: the bag's own disparities against its ground truth."""
    from ..evaluation.recorded import RecordedStages
    from ..evaluation.report import evaluate, format_report
    from ..messages import BagError

    try:
        recorded = RecordedStages(args.dataset)
    except BagError as error:
        raise ValueError(str(error)) from error
    report = evaluate(dataset, recorded=recorded, out=args.out, max_frames=args.frames)
    print(format_report(report))
    print(f"\nwrote {args.out}/report.json, report.md, first_frame.png"
          + (", errors_by_range.png" if "ranges" in next(iter(report["methods"].values())) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
