"""What glibc's malloc settings in the environment change for a process that handles
camera-sized buffers: the matcher's per-stage latency, page faults and resident memory per
frame, and the delivery of one DisparityImage to a subscriber in another process; glibc's
defaults against ``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` raised (``kept``:
freed blocks are kept for reuse instead of unmapped). docs/research/malloc.md has the results
and why hsm_ros does not set them itself.

    .venv/bin/python benchmarks/malloc_env_bench.py [--rounds 4] [--frames 8]

Each measurement runs in a fresh process, the two settings alternating round by round, so that
both see the same machine; medians over the rounds. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

SETTINGS = ("default", "kept")
#: The environment of a ``kept`` process: blocks up to 64 MiB from the heap, 256 MiB kept free at its top.
KEPT = {"MALLOC_MMAP_THRESHOLD_": str(64 << 20), "MALLOC_TRIM_THRESHOLD_": str(256 << 20)}
#: (width, height, max_disparity): the node's defaults at 720p, and the overhead benchmark's size.
MATCHER_CASES = ((1280, 720, 256), (640, 480, 128))
DELIVERY_SIZES = ((640, 480), (1280, 720), (1920, 1080))


def measure_matcher(width: int, height: int, max_disparity: int, frames: int) -> dict:
    """Median per-stage latency (ms), minor page faults per frame and resident memory of the
    default matcher, in this process (started with the setting's environment)."""
    import numpy as np

    from hsm_ros.datasets.synthetic import textured_pair
    from hsm_ros.inference.matcher import StereoMatcher

    left, right = textured_pair(height, width, shift=16, seed=0)
    matcher = StereoMatcher(max_disparity=max_disparity)
    for _ in range(2):
        list(matcher.stages(left, right))
    latencies, faults = [], []
    for _ in range(frames):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        latencies.append([result.latency_s * 1e3 for result in matcher.stages(left, right)])
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    resident_pages = int(open("/proc/self/statm").read().split()[1])
    return {"stages_ms": [float(value) for value in np.median(latencies, axis=0)],
            "faults": float(np.median(faults)), "precision": matcher.precision,
            "resident_mib": resident_pages * resource.getpagesize() / 2**20,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def measure_delivery(width: int, height: int, frames: int) -> dict:
    """Median time from ``publish()`` to the subscriber's callback for a ``width x height``
    DisparityImage, the subscriber (this process) under the setting's environment, the publisher (a child
    process, as hsm_node) with glibc's defaults."""
    from hsm_ros.ros.transport import use_large_data_transport

    use_large_data_transport()
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from stereo_msgs.msg import DisparityImage

    from hsm_ros.messages import header_stamp_ns

    rclpy.init()
    node = rclpy.create_node("malloc_env_bench_subscriber")
    delays_ms: list[float] = []
    node.create_subscription(DisparityImage, "malloc_env_bench", lambda message: delays_ms.append(
        (time.monotonic_ns() - header_stamp_ns(message.header)) / 1e6), QoSProfile(
            depth=2, reliability=ReliabilityPolicy.RELIABLE))
    defaults = {name: value for name, value in os.environ.items() if name not in KEPT}
    publisher = subprocess.Popen([sys.executable, __file__, "--publish", f"{width}x{height}", "--frames", str(frames)],
                                 env=defaults)
    try:
        ends = time.monotonic() + 60
        while len(delays_ms) < frames and time.monotonic() < ends:
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        publisher.wait(timeout=30)
        node.destroy_node()
        rclpy.shutdown()
    if len(delays_ms) < frames:
        raise SystemExit(f"received {len(delays_ms)} of {frames} messages")
    return {"delivery_ms": statistics.median(delays_ms[2:])}


def publish(width: int, height: int, frames: int) -> None:
    """The publisher side of :func:`measure_delivery`: one message every 100 ms, stamped with
    CLOCK_MONOTONIC (one clock for both processes), converted afresh each time as the node does."""
    from hsm_ros.ros.transport import use_large_data_transport

    use_large_data_transport()
    import numpy as np
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from stereo_msgs.msg import DisparityImage

    from hsm_ros.ros.convert import stamped_header

    rclpy.init()
    node = rclpy.create_node("malloc_env_bench_publisher")
    publisher = node.create_publisher(DisparityImage, "malloc_env_bench", QoSProfile(
        depth=2, reliability=ReliabilityPolicy.RELIABLE))
    while publisher.get_subscription_count() == 0:
        time.sleep(0.01)
    time.sleep(0.5)  # discovery completes on both sides before the first sample
    disparity = np.random.default_rng(0).random((height, width), dtype=np.float32)
    message = DisparityImage()
    message.image.height, message.image.width, message.image.encoding, message.image.step = height, width, "32FC1", 4 * width
    for _ in range(frames + 5):
        message.image.data = disparity.tobytes()
        message.header = stamped_header(time.monotonic_ns())
        publisher.publish(message)
        time.sleep(0.1)
    node.destroy_node()
    rclpy.shutdown()


def _child(setting: str, arguments: list[str]) -> dict:
    environment = {name: value for name, value in os.environ.items() if name not in KEPT}
    if setting == "kept":
        environment.update(KEPT)
    output = subprocess.run([sys.executable, __file__, *arguments], check=True, capture_output=True, text=True,
                            env=environment).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--child", choices=("matcher", "delivery"), help=argparse.SUPPRESS)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--publish", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        width, height = map(int, args.publish.split("x"))
        return publish(width, height, args.frames)
    if args.child:
        numbers = [int(value) for value in args.case.split(",")]
        result = (measure_matcher(*numbers, args.frames) if args.child == "matcher"
                  else measure_delivery(*numbers, 30))
        print(json.dumps(result))
        return None
    from tqdm import tqdm

    from hsm_ros.inference.precision import machine_text

    cases = [("matcher", case) for case in MATCHER_CASES] + [("delivery", size) for size in DELIVERY_SIZES]
    results: dict = {}
    with tqdm(total=args.rounds * len(cases) * len(SETTINGS), unit="process") as progress:
        for round_index in range(args.rounds):
            # The order of the two settings alternates, so that neither always runs first.
            order = SETTINGS if round_index % 2 == 0 else SETTINGS[::-1]
            for what, case in cases:
                for setting in order:
                    results.setdefault((what, case, setting), []).append(
                        _child(setting, ["--child", what, "--case", ",".join(map(str, case)), "--frames",
                                str(args.frames)]))
                    progress.update()
    print(f"{machine_text()}; "
          f"median over {args.rounds} rounds of fresh processes, the settings alternating", "",
          "The matcher alone (the default precision; median of "
          f"{args.frames} frames after 2 warm-ups, per process):", "",
          "| size, range | setting | stage 1 ms | stage 2 ms | stage 3 ms | page faults per frame | resident MiB after | peak MiB | stage 3 default / kept |",
          "|---|---|---|---|---|---|---|---|---|", sep="\n")
    for width, height, max_disparity in MATCHER_CASES:
        rows = {setting: results[("matcher", (width, height, max_disparity), setting)] for setting in SETTINGS}
        stages = {setting: [statistics.median(run["stages_ms"][stage] for run in runs) for stage in range(3)]
                  for setting, runs in rows.items()}
        for setting in SETTINGS:
            faults, resident, peak = (statistics.median(run[key] for run in rows[setting])
                                      for key in ("faults", "resident_mib", "peak_mib"))
            ratio = f"{stages['default'][2] / stages['kept'][2]:.2f}x" if setting == "kept" else ""
            print(f"| {width}x{height}, {max_disparity} px | {setting} | "
                  + " | ".join(f"{value:.1f}" for value in stages[setting]) + f" | {faults:.0f} | {resident:.0f} | {peak:.0f} | {ratio} |")
    print("", "One DisparityImage from publish() to the subscriber's callback (another process, "
          "Fast DDS shared memory, reliable; the publisher with glibc's defaults, as hsm_node):", "",
          "| size | subscriber default ms | subscriber kept ms | default / kept |", "|---|---|---|---|", sep="\n")
    for width, height in DELIVERY_SIZES:
        delivery = {setting: statistics.median(run["delivery_ms"] for run in results[("delivery", (width, height), setting)])
                    for setting in SETTINGS}
        print(f"| {width}x{height} | {delivery['default']:.2f} | {delivery['kept']:.2f} | "
              f"{delivery['default'] / delivery['kept']:.2f}x |")


if __name__ == "__main__":
    main()
