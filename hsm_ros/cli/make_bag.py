"""``hsm_make_bag OUT``: a synthetic driving bag (rosbag2, MCAP) with ground-truth disparity."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import parse_size, positive_float
from .signals import tool_main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_make_bag", description=__doc__)
    parser.add_argument("out", type=Path, help="bag directory to create")
    parser.add_argument("--frames", type=int, default=10, help="number of stereo frames (default 10)")
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WxH (default 640x480)")
    parser.add_argument("--max-disparity", type=positive_float, default=128, help="largest ground-truth disparity ~ 0.95 x this")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of the stamps (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--focal-length", type=float, metavar="PX",
                        help="focal length of both cameras in pixels (default 0.8 x width)")
    parser.add_argument("--baseline", type=float, metavar="M",
                        help="stereo baseline in metres (default: up to 0.54 m, short enough to keep the road "
                             "inside --max-disparity)")
    parser.add_argument("--noise", type=float, default=1.0, metavar="SIGMA",
                        help="sensor noise on each view, standard deviation in grey levels (default 1)")
    parser.add_argument("--regions", action="store_true",
                        help="also write each frame's far vehicles (60-115 m) as regions of interest on /regions "
                             "(geometry_msgs/PolygonStamped, as hsm_node takes them), as a tracker would send them")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--compressed", choices=("jpeg", "png"),
                        help="write the images as image_transport's compressed streams (sensor_msgs/CompressedImage "
                             "on /left/image_rect/compressed and /right/image_rect/compressed; png is lossless, jpeg "
                             "quality 95) instead of raw /left/image_rect and /right/image_rect (default: raw)")
    return parser


@tool_main()
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ..datasets.synthetic_bag import make_bag
    from ..messages import BagError

    width, height = args.size
    try:
        path = make_bag(args.out, frames=args.frames, width=width, height=height, max_disparity=args.max_disparity,
                        fps=args.fps, seed=args.seed, overwrite=args.overwrite, compressed=args.compressed,
                        focal_length=args.focal_length, baseline=args.baseline, noise=args.noise,
                        regions=args.regions)
    except (BagError, ValueError, OSError) as error:
        print(f"hsm_make_bag: error: {error}", file=sys.stderr)
        return 1
    images = f", {args.compressed} compressed" if args.compressed else ""
    print(f"wrote {args.frames} frames ({width}x{height}{images}, max disparity {args.max_disparity:g}) to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
