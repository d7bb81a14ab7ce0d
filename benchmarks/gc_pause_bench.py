"""Why hsm_node freezes its heap after loading: how long a full garbage collection holds the GIL
in a process that has hsm_node's imports and network, before and after ``freeze_heap()``.

    .venv/bin/python benchmarks/gc_pause_bench.py [--size 640x480] [--max-disparity 128] [--repeats 5]

A full (generation 2) collection runs when enough objects have survived younger ones; while it
runs no other Python thread of the process moves, so a stage in flight stalls for its duration.
The process loads the shipped weights and runs one frame as the node does, then times
``gc.collect()`` ``--repeats`` times before and after the freeze. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import gc
import platform
import statistics
import time


def _pauses_ms(repeats: int) -> list[float]:
    pauses = []
    for _ in range(repeats):
        started = time.perf_counter()
        gc.collect()
        pauses.append((time.perf_counter() - started) * 1e3)
    return pauses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    parser.add_argument("--max-disparity", type=int, default=128, help="search range px (default 128)")
    parser.add_argument("--repeats", type=int, default=5, help="collections timed per row (default 5)")
    options = parser.parse_args()

    from hsm_ros.datasets.synthetic import textured_pair
    from hsm_ros.inference.matcher import StereoMatcher
    from hsm_ros.inference.precision import machine_text
    from hsm_ros.serving.server import freeze_heap
    from hsm_ros.sizes import parse_size

    width, height = parse_size(options.size, name="--size")
    matcher = StereoMatcher(max_disparity=options.max_disparity)
    left, right = textured_pair(height, width, shift=16, seed=0)
    for _ in matcher.stages(left, right, channel_order="rgb", max_stage=3):
        pass
    rows = [("as loaded", len(gc.get_objects()), _pauses_ms(options.repeats))]
    freeze_heap()
    rows.append(("after freeze_heap()", len(gc.get_objects()), _pauses_ms(options.repeats)))
    print(f"Full garbage collection in a process with hsm_node's imports and the shipped network after one "
          f"{width}x{height} frame: {machine_text()}, Python {platform.python_version()}, "
          f"{options.repeats} collections per row")
    print()
    print("| heap | objects a full collection walks | pause median ms | pause max ms |")
    print("|---|---|---|---|")
    for name, objects, pauses in rows:
        print(f"| {name} | {objects:,} | {statistics.median(pauses):.2f} | {max(pauses):.2f} |")
    del matcher


if __name__ == "__main__":
    main()
