"""What each input scale costs, stage by stage, and what publishing a stage costs the node: the
numbers behind docs/performance.md's anytime-profile and overhead sections.

    .venv/bin/python benchmarks/scale_costs.py [--size 1280x720] [--max-disparity 256] [--repeats 5]

Prints two Markdown tables: the matcher's median latency per stage at input scales 1, 0.5 and
0.25 (shipped weights, the default precision, a textured pair, after one warm-up run), and the
median time to convert one stage to a DisparityImage and to serialise it, at ``--size``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from rclpy.serialization import serialize_message

from hsm_ros.bench.accuracy import CALIBRATION_SCALES
from hsm_ros.cli import parse_size
from hsm_ros.datasets.synthetic import textured_pair
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.inference.precision import machine_text
from hsm_ros.messages import stereo_geometry
from hsm_ros.ros.convert import disparity_message, stamped_header, stereo_camera_infos


def median_ms(action, repeats: int) -> float:
    action()  # warm-up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        action()
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=parse_size, default=(1280, 720))
    parser.add_argument("--max-disparity", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    width, height = args.size
    left, right = textured_pair(height, width, shift=16, seed=0)
    base = StereoMatcher(max_disparity=args.max_disparity)
    print(f"{width}x{height}, max_disparity {args.max_disparity}, {base.precision}, {machine_text()}, "
          f"median of {args.repeats} after one warm-up", "", "| input scale | stage 1 ms | stage 2 ms | stage 3 ms |",
          "|---|---|---|---|", sep="\n")
    for scale in CALIBRATION_SCALES:
        matcher = base.with_search(max_disparity=args.max_disparity, scale=scale, confidence_threshold=0.0)
        runs = []
        for _ in range(args.repeats + 1):
            runs.append([result.latency_s * 1e3 for result in matcher.stages(left, right)])
        latencies = np.median(np.array(runs[1:]), axis=0)
        print(f"| {scale:g} | " + " | ".join(f"{value:.0f}" for value in latencies) + " |")
    result = next(base.stages(left, right, max_stage=1))
    left_info, right_info = stereo_camera_infos(width=width, height=height, focal_length=width, baseline=0.1)
    geometry = stereo_geometry(left_info, right_info, image_size=(width, height))
    header = stamped_header(1)
    message = disparity_message(result, geometry, header)
    convert = median_ms(lambda: disparity_message(result, geometry, header), 20)
    serialise = median_ms(lambda: serialize_message(message), 20)
    print("", "| one stage's DisparityImage | conversion ms | serialisation ms |", "|---|---|---|",
          f"| {width}x{height} | {convert:.2f} | {serialise:.2f} |", sep="\n")


if __name__ == "__main__":
    main()
