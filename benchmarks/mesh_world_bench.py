"""Pairs per second of each synthetic world, side by side in one run: the planar world
(hsm_ros.datasets.synthetic: layered and driving scenes) and the mesh world (hsm_ros.datasets.mesh_world: floating
solids and streets), the way hsm_train --render draws them (hsm_ros.training.data.render_scene).

    .venv/bin/python benchmarks/mesh_world_bench.py [--sizes 768x512 1280x720] [--pairs 4]
        [--out benchmarks/results/mesh_world.md]

Prints a markdown table (and writes it to --out) with the machine, its CPU model and flags, the
load average at the start, and each kind's seconds per pair (median) and pairs per second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from hsm_ros.cli import parse_size
from hsm_ros.inference.precision import machine_text
from hsm_ros.training.data import render_scene

REPO = Path(__file__).resolve().parents[1]
#: (label, render_scene's driving_share, mesh_share)
KINDS = (("planar layered", 0.0, 0.0), ("planar driving", 1.0, 0.0), ("mesh floating", 0.0, 1.0),
         ("mesh street", 1.0, 1.0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=parse_size, nargs="+", default=[(768, 512), (1280, 720)])
    parser.add_argument("--pairs", type=int, default=4, help="pairs per kind and size (default 4)")
    parser.add_argument("--max-disparity", type=float, default=256.0)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "mesh_world.md")
    args = parser.parse_args()
    if args.pairs < 1:
        parser.error(f"--pairs must be at least 1, got {args.pairs}")
    load = os.getloadavg()[0]
    rows = []
    for width, height in args.sizes:
        for label, driving_share, mesh_share in KINDS:
            seconds = []
            for index in range(args.pairs):
                started = time.perf_counter()
                render_scene(np.random.default_rng([7, index]), width=width, height=height,
                             max_disparity=args.max_disparity, driving_share=driving_share, mesh_share=mesh_share)
                seconds.append(time.perf_counter() - started)
            median = statistics.median(seconds)
            rows.append(f"| {width}x{height} | {label} | {median:.2f} | {1 / median:.2f} |")
            print(rows[-1], flush=True)
    lines = [
        "# Synthetic worlds: pairs per second",
        "",
        f"`python benchmarks/mesh_world_bench.py --pairs {args.pairs}`: {args.pairs} pairs per kind and size (largest "
        f"disparity up to {args.max_disparity:g} px, drawn as `hsm_train --render` draws it), the median. Machine: "
        f"{machine_text()}; load average "
        f"{load:.1f} at the start (other jobs slow every kind alike).",
        "",
        "| size | kind | s per pair | pairs per s |",
        "|---|---|---|---|",
        *rows,
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
