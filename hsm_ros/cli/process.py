"""``hsm_process BAG... --out DIR``: recorded stereo bags -> depth bags, without a deadline.

Each input (a rosbag2 directory, split bags included, or an .mcap file) gives ``DIR/<name>``, an
MCAP bag with ``/disparity`` (stereo_msgs/DisparityImage, the last stage), ``/depth`` with
``/depth/camera_info`` and ``/confidence`` (32FC1), and as asked ``/disparity/stage_<k>``,
``/points2`` and every input message copied through, all with the left image's stamp and frame
id. Bags are written atomically and entered in ``DIR/manifest.json`` as they finish; ``--resume``
keeps the finished ones. ``--workers N`` runs N local processes, ``--ray ADDRESS`` one Ray task
per bag (``--ray local`` starts Ray on this machine; needs the ``cluster`` extra).
``--backend onnxruntime|openvino|tensorrt|auto --exported DIR`` runs the stages hsm_export wrote
for the bags' image size (docs/export.md); every worker and Ray task reads DIR.

Exit status: 0 when every bag and frame was processed, 1 when any failed (the summary and the
manifest say which and why), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..choices import DEFAULT_MAX_DISPARITY, DEFAULT_SCALE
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
    parser = argparse.ArgumentParser(prog="hsm_process", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bags", nargs="+", type=Path, help="input bags: rosbag2 directories or .mcap files")
    parser.add_argument("--out", type=Path, required=True, help="output directory: one depth bag per input")
    parser.add_argument("--weights", type=Path, help="checkpoint (default: the shipped weights)")
    parser.add_argument("--max-disparity", type=positive_float, default=DEFAULT_MAX_DISPARITY,
                        help=f"search range in input pixels (default {DEFAULT_MAX_DISPARITY:g}, as hsm_node)")
    parser.add_argument("--scale", type=positive_float, default=DEFAULT_SCALE, help=f"input scale (default {DEFAULT_SCALE:g})")
    parser.add_argument("--stage", type=int, default=3, choices=(1, 2, 3),
                        help="last stage computed, written on /disparity (default 3, the finest)")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_backend_arguments(parser)
    parser.add_argument("--stage-topics", action="store_true", help="also write /disparity/stage_<k> for every stage")
    parser.add_argument("--no-depth", action="store_true", help="leave out /depth and /depth/camera_info")
    parser.add_argument("--no-confidence", action="store_true", help="leave out /confidence")
    parser.add_argument("--points", action="store_true", help="also write /points2 (coloured PointCloud2)")
    parser.add_argument("--copy-inputs", action="store_true",
                        help="copy every input message into the depth bag unchanged (images, camera infos, "
                             "ground truth, anything else)")
    parser.add_argument("--depth-min-disparity", type=float, default=1.0,
                        help="depth and points are invalid below this disparity, px (default 1, as hsm_node)")
    scale_out = parser.add_mutually_exclusive_group()
    scale_out.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    scale_out.add_argument("--ray", metavar="ADDRESS",
                           help="one Ray task per bag: 'local' (a Ray instance on this machine), 'auto' or "
                                "ray://HOST:PORT (a cluster; DIR must be storage every node writes)")
    parser.add_argument("--threads", type=int,
                        help="threads per worker, torch's and the exported backends' (default: the cores shared among "
                             "the workers; 1 per Ray task)")
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--resume", action="store_true",
                          help="keep the bags DIR/manifest.json has finished under these settings, do the rest")
    existing.add_argument("--overwrite", action="store_true", help="redo every bag already in DIR")
    return parser


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_precision(parser, args.precision, args.device)
    check_backend(parser, args.backend, args.exported)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    from ..inference.checkpoint import CheckpointError
    from ..inference.matcher import MatcherSettings
    from ..processing import ProcessSettings, run

    try:
        matcher = MatcherSettings(
            weights=None if args.weights is None else str(args.weights), max_disparity=args.max_disparity,
            scale=args.scale, device=args.device, precision=args.precision, backend=args.backend,
            exported=None if args.exported is None else str(args.exported))
        settings = ProcessSettings(
            matcher=matcher, stage=args.stage,
            stage_topics=args.stage_topics, depth=not args.no_depth, confidence=not args.no_confidence,
            points=args.points, copy_inputs=args.copy_inputs, depth_min_disparity=args.depth_min_disparity,
            threads=args.threads)
        summary = run(args.bags, args.out, settings, workers=args.workers, ray_address=args.ray,
                      resume=args.resume, overwrite=args.overwrite)
    except (CheckpointError, FileNotFoundError, ValueError) as error:
        print(f"hsm_process: error: {error}", file=sys.stderr)
        return 1
    print(summary.text())
    print(f"wrote {args.out}/manifest.json")
    failed = summary.failed_bags or any(outcome.failures for outcome in summary.outcomes)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
