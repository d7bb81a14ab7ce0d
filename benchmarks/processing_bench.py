"""Throughput of ``hsm_process`` against the matcher alone, side by side in one run: the same pairs
through ``StereoMatcher.stages`` in memory (no bag read, no decode, no write), then
``hsm_process`` with its defaults (stage 3, 256 px, /disparity + /depth + /confidence) in one
process, in ``--workers 2`` processes and as Ray tasks on a local instance.

    .venv/bin/python benchmarks/processing_bench.py [--size 1280x720] [--bags 3] [--frames 3]
        [--out benchmarks/results/processing_1280x720.md]

Every configuration starts cold (a new matcher: oneDNN builds its kernels on the first frame) and
is timed from the call to the last bag written; frames/s is frames over that wall time. This
process first runs a small pair once, so that the first configuration does not also pay its
one-time library start-up (worker processes and Ray tasks pay theirs: it is their overhead). The
ratio is against the matcher alone with torch's default threads (all cores). Writes a Markdown
table to stdout and ``--out``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hsm_ros.datasets import open_dataset
from hsm_ros.datasets.synthetic_bag import make_bag
from hsm_ros.inference.precision import machine_text
from hsm_ros.processing import ProcessSettings, build_matcher, run

REPO = Path(__file__).resolve().parents[1]


def matcher_alone(bags: list[Path], settings: ProcessSettings) -> tuple[int, float]:
    """Frames and seconds of the matcher (built cold) over every pair, read into memory first."""
    pairs = [(frame.left, frame.right) for bag in bags for frame in open_dataset(bag).frames()]
    started = time.perf_counter()
    matcher = build_matcher(settings)
    for left, right in pairs:
        for _ in matcher.stages(left, right, max_stage=settings.stage):
            pass
    return len(pairs), time.perf_counter() - started


def processed(bags: list[Path], settings: ProcessSettings, **options: object) -> tuple[int, float]:
    """Frames and seconds of one ``hsm_process`` run into a fresh directory."""
    with tempfile.TemporaryDirectory() as out:
        summary = run(bags, Path(out), settings, progress=False, **options)  # type: ignore[arg-type]
    if summary.failed_bags or any(outcome.failures for outcome in summary.outcomes):
        raise SystemExit(f"processing failed:\n{summary.text()}")
    return summary.frames, summary.seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1280x720", help="WxH of the synthetic drives (default 1280x720)")
    parser.add_argument("--bags", type=int, default=3)
    parser.add_argument("--frames", type=int, default=3, help="frames per bag")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    width, height = (int(value) for value in args.size.split("x"))
    out = args.out or REPO / "benchmarks" / "results" / f"processing_{args.size}.md"
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as work:
        bags = [make_bag(Path(work) / f"drive_{index}", frames=args.frames, width=width, height=height,
                         max_disparity=192, seed=index, progress=False) for index in range(args.bags)]
        settings = ProcessSettings()
        small = np.zeros((64, 128, 3), np.uint8)
        for _ in build_matcher(settings).stages(small, small):
            pass
        rows = [("matcher alone, in memory", f"{torch.get_num_threads()}", *matcher_alone(bags, settings)),
                ("hsm_process (defaults)", f"{torch.get_num_threads()}", *processed(bags, settings))]
        # --workers 2 shares the cores out: cores // 2 threads each (hsm_ros.processing.run).
        rows.append(("hsm_process --workers 2", f"2 x {max(1, cores // 2)}", *processed(bags, settings, workers=2)))
        rows.append(("hsm_process --ray local", f"{cores} x 1", *processed(bags, settings, ray_address="local")))
    baseline = rows[0][2] / rows[0][3]
    lines = [f"# hsm_process throughput, {args.size}, stage 3, 256 px", "",
             f"`python benchmarks/processing_bench.py --size {args.size} --bags {args.bags} --frames {args.frames}` "
             f"on {machine_text()}. {args.bags} synthetic drives of {args.frames} frames; each "
             "configuration cold (a new matcher), timed to the last bag written; outputs /disparity, /depth, "
             "/confidence.", "",
             "| configuration | torch threads | frames | seconds | frames/s | vs matcher alone |", "|---|---|---|---|---|---|"]
    for name, threads, frames, seconds in rows:
        lines.append(f"| {name} | {threads} | {frames} | {seconds:.1f} | {frames / seconds:.3f} | "
                     f"{frames / seconds / baseline:.2f} |")
    text = "\n".join(lines) + "\n"
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
