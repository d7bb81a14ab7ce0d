"""What one release of malloc's free pages (hsm_ros.allocator.release_free_memory, hsm_node's
``malloc_trim(0)`` every 30 s) gives back and costs: the default matcher on a synthetic pair,
with the arenas limited as hsm_node limits them, the resident set before and after each release,
its time, and the next frame's time.

    .venv/bin/python benchmarks/malloc_release_bench.py [--size 640x480] [--rounds 4]
        [--out benchmarks/results/malloc_release_640x480.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hsm_ros import allocator
from hsm_ros.bench.report import write_table

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x480", help="WxH of the pair (default 640x480)")
    parser.add_argument("--rounds", type=int, default=4, help="releases, each followed by a frame (default 4)")
    parser.add_argument("--out", type=Path, help="results file (default benchmarks/results/malloc_release_WxH.md)")
    args = parser.parse_args()
    allocator.limit_arenas()  # as hsm_node, before torch starts threads
    from hsm_ros.inference.backend_auto import synthetic_pair
    from hsm_ros.inference.matcher import StereoMatcher
    from hsm_ros.inference.precision import cpu_model, machine_text

    width, height = (int(value) for value in args.size.lower().split("x"))
    left, right = synthetic_pair((height, width))
    matcher = StereoMatcher()
    for _ in range(3):  # warm-up
        list(matcher.stages(left, right))
    lines = [f"`python benchmarks/malloc_release_bench.py {' '.join(sys.argv[1:])}`".replace(" `", "`"), "",
             f"The default matcher ({matcher.describe_search()}, {matcher.backend} {matcher.precision}) on a "
             f"{args.size} synthetic pair, malloc limited to {allocator.ARENA_LIMIT} arenas; "
             f"CPU: {cpu_model()} ({machine_text()}).", "",
             "| round | resident before MB | after MB | release ms | next frame ms |", "|---|---|---|---|---|"]
    for index in range(args.rounds):
        before = allocator.resident_mb() or 0.0
        started = time.perf_counter()
        allocator.release_free_memory()
        released_s = time.perf_counter() - started
        after = allocator.resident_mb() or 0.0
        started = time.perf_counter()
        list(matcher.stages(left, right))
        lines.append(f"| {index + 1} | {before:.1f} | {after:.1f} | {released_s * 1e3:.1f} | "
                     f"{(time.perf_counter() - started) * 1e3:.0f} |")
    write_table("\n".join(lines) + "\n", args.out or REPO / "benchmarks" / "results" / f"malloc_release_{args.size}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
