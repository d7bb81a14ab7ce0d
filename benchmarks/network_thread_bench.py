"""Why hsm_node runs every torch call on its worker thread: the matcher's per-stage latency when
it runs on the main thread, on a worker thread after the network was built on the main thread
(two threads have then run torch, as the node's constructor and worker once did), and on a
worker thread that built the network itself (what the node does).

    .venv/bin/python benchmarks/network_thread_bench.py [--rounds 4] [--size 640x480] [--max-disparity 128]

Each run is a fresh process (the OpenMP thread teams are per process), the three alternating
round by round; 2 warm-up frames, then the median of 10 frames 50 ms apart (as a node idles
between frames). Prints a Markdown table of the medians over the rounds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time

WHERE = {
    "main": "main thread",
    "second": "worker thread, network built on the main thread",
    "worker": "worker thread that built the network (hsm_node)",
}


def measure(where: str, width: int, height: int, max_disparity: int) -> list[float]:
    import numpy as np

    from hsm_ros.datasets.synthetic import textured_pair
    from hsm_ros.inference.matcher import StereoMatcher

    left, right = textured_pair(height, width, shift=16, seed=0)
    built: dict[str, StereoMatcher] = {}
    if where != "worker":
        built["matcher"] = StereoMatcher(max_disparity=max_disparity)
    latencies: list[list[float]] = []

    def frames() -> None:
        matcher = built.get("matcher") or StereoMatcher(max_disparity=max_disparity)
        for index in range(12):
            stages = [result.latency_s * 1e3 for result in matcher.stages(left, right)]
            if index >= 2:
                latencies.append(stages)
            time.sleep(0.05)

    if where == "main":
        frames()
    else:
        thread = threading.Thread(target=frames)
        thread.start()
        thread.join()
    return [float(value) for value in np.median(latencies, axis=0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--max-disparity", type=int, default=128)
    parser.add_argument("--child", choices=WHERE, help=argparse.SUPPRESS)
    args = parser.parse_args()
    width, height = map(int, args.size.split("x"))
    if args.child:
        print(json.dumps(measure(args.child, width, height, args.max_disparity)))
        return
    from tqdm import tqdm

    from hsm_ros.inference.precision import machine_text

    runs: dict[str, list[list[float]]] = {where: [] for where in WHERE}
    order = list(WHERE)
    with tqdm(total=args.rounds * len(WHERE), unit="process") as progress:
        for _ in range(args.rounds):
            for where in order:
                output = subprocess.run([sys.executable, __file__, "--child", where, "--size", args.size,
                                         "--max-disparity", str(args.max_disparity)],
                                        check=True, capture_output=True, text=True).stdout
                runs[where].append(json.loads(output.strip().splitlines()[-1]))
                progress.update()
            order = order[1:] + order[:1]  # each setting runs first in turn
    print(f"{width}x{height}, max_disparity {args.max_disparity}, the default precision; {machine_text()}; "
          f"median over {args.rounds} fresh processes each", "",
          "| where the network runs | stage 1 ms | stage 2 ms | stage 3 ms | stage 3 vs hsm_node's way |",
          "|---|---|---|---|---|", sep="\n")
    medians = {where: [statistics.median(run[stage] for run in runs[where]) for stage in range(3)] for where in WHERE}
    for where, label in WHERE.items():
        ratio = medians[where][2] / medians["worker"][2]
        print(f"| {label} | " + " | ".join(f"{value:.1f}" for value in medians[where]) + f" | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
