"""``hsm_bag_to_folder BAG --out DIR``: a bag's stereo pairs as a plain folder (``left/NAME.png``,
``right/NAME.png``, with ``--ground-truth`` also ``disparity/NAME.npy``), named by stamp, paired as
hsm_node pairs them; what ``hsm_train --adapt`` / ``--unlabeled`` and ``hsm_eval`` read. Every stamp
the pairing gives up is named with why."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from .signals import tool_main

if TYPE_CHECKING:
    import numpy as np


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hsm_bag_to_folder", description=__doc__)
    parser.add_argument("bag", type=Path, help="a rosbag2 MCAP bag (a folder with metadata.yaml, or an .mcap file)")
    parser.add_argument("--out", type=Path, required=True, help="folder to write (must not hold pairs yet)")
    parser.add_argument("--ground-truth", action="store_true",
                        help="also write /ground_truth/disparity as disparity/NAME.npy (pairs without it are skipped)")
    parser.add_argument("--every", type=int, default=1, metavar="N", help="keep every Nth pair (default 1: all)")
    parser.add_argument("--overwrite", action="store_true", help="write into a folder that already holds pairs")
    return parser


@tool_main()
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.every < 1:
        parser.error(f"argument --every: must be at least 1, got {args.every}")
    if (args.out / "left").is_dir() and any((args.out / "left").iterdir()) and not args.overwrite:
        print(f"hsm_bag_to_folder: error: {args.out} already holds pairs (replace them with --overwrite)",
              file=sys.stderr)
        return 1
    from tqdm import tqdm

    from ..datasets.bags import stamped_pairs
    from ..datasets.write import write_folder
    from ..messages import BagError, GivenUp, InputError, disparity_array

    given_up: list[GivenUp] = []

    def pairs() -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]]:
        for index, pair in enumerate(tqdm(stamped_pairs(args.bag, ground_truth=args.ground_truth, given_up=given_up),
                                          desc="pairs", unit="pair")):
            if index % args.every == 0:
                truth = None if pair.ground_truth is None else disparity_array(
                    pair.ground_truth, principal_point_offset=pair.geometry.principal_point_offset)
                yield str(pair.stamp), pair.left, pair.right, truth

    try:
        written = write_folder(pairs(), args.out)
    except (BagError, InputError, ValueError, OSError) as error:
        print(f"hsm_bag_to_folder: error: {error}", file=sys.stderr)
        return 1
    for record in given_up:
        print(f"hsm_bag_to_folder: skipped {record.describe()}", file=sys.stderr)
    print(f"wrote {written} pair(s) to {args.out}" + (f"; {len(given_up)} input(s) gave no pair" if given_up else ""))
    return 0 if written else 1


if __name__ == "__main__":
    sys.exit(main())
