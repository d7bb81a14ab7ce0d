"""How much of a DisparityImage's way from ``publish()`` to a subscriber in another process a
publisher can see for itself: the reliable writer's acknowledgements (rclpy's
``Publisher.wait_for_all_acked``), against the subscriber's callback, on one clock.

    .venv/bin/python benchmarks/delivery_ack_probe.py [--frames 30]

The subscriber runs in this process; the publisher in a child, as hsm_node would, publishing one
message every 200 ms stamped with CLOCK_MONOTONIC, then waiting for its acknowledgement while
another Python thread of the child counts (it moves only if the wait releases the GIL). Medians
over the frames after the first two; prints a Markdown table. docs/performance.md ("The anytime
profile", *Not built*) has the result.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time

SIZES = ((640, 480), (1280, 720), (1920, 1080))
TOPIC = "delivery_ack_probe"


def measure(width: int, height: int, frames: int) -> dict:
    """Subscribe, start the publisher child, and return the medians (ms) of publish() itself,
    publish() to acknowledged, publish() to the callback, and the counting thread's rate during
    the wait over its rate during a sleep."""
    from hsm_ros.ros.transport import use_large_data_transport

    use_large_data_transport()
    import rclpy
    from stereo_msgs.msg import DisparityImage

    from hsm_ros.messages import header_stamp_ns
    from hsm_ros.ros.qos import output_qos

    rclpy.init()
    node = rclpy.create_node("delivery_ack_probe_subscriber")
    received: dict[int, int] = {}
    node.create_subscription(DisparityImage, TOPIC, lambda message: received.setdefault(
        header_stamp_ns(message.header), time.monotonic_ns()), output_qos())
    child = subprocess.Popen([sys.executable, __file__, "--publish", f"{width}x{height}", "--frames", str(frames)],
                             stdout=subprocess.PIPE, text=True)
    try:
        ends = time.monotonic() + 120
        while child.poll() is None and time.monotonic() < ends:
            rclpy.spin_once(node, timeout_sec=0.05)
        for _ in range(20):  # what is still on its way
            rclpy.spin_once(node, timeout_sec=0.05)
        published = json.loads(child.communicate(timeout=30)[0])
    finally:
        node.destroy_node()
        rclpy.shutdown()
    rows = [row for row in published[2:] if row["stamp_ns"] in received]
    if len(rows) < frames // 2:
        raise SystemExit(f"{width}x{height}: the subscriber got {len(rows)} of {len(published) - 2} messages")
    return {
        "publish_ms": statistics.median(row["publish_ms"] for row in rows),
        "acked_ms": statistics.median(row["acked_ms"] for row in rows),
        "callback_ms": statistics.median((received[row["stamp_ns"]] - row["stamp_ns"]) / 1e6 for row in rows),
        "other_thread": statistics.median(row["other_thread"] for row in rows),
        "frames": len(rows),
    }


def publish(width: int, height: int, frames: int) -> None:
    """The child: publish, wait for the acknowledgement, print one JSON row per message."""
    from hsm_ros.ros.transport import use_large_data_transport

    use_large_data_transport()
    import numpy as np
    import rclpy
    from rclpy.duration import Duration
    from stereo_msgs.msg import DisparityImage

    from hsm_ros.ros.convert import float_image, stamped_header
    from hsm_ros.ros.qos import output_qos

    rclpy.init()
    node = rclpy.create_node("delivery_ack_probe_publisher")
    publisher = node.create_publisher(DisparityImage, TOPIC, output_qos())
    while publisher.get_subscription_count() == 0:
        time.sleep(0.01)
    time.sleep(1.0)  # discovery completes on both sides before the first sample
    disparity = np.random.default_rng(0).random((height, width), dtype=np.float32)
    count, stop, counting_now = [0], threading.Event(), threading.Event()

    def counting() -> None:  # counts only while counting_now is set, so it competes for nothing else
        while not stop.is_set():
            if counting_now.wait(timeout=0.1):
                count[0] += 1

    counter = threading.Thread(target=counting)
    counter.start()
    rows = []
    for _ in range(frames + 2):
        stamp_ns = time.monotonic_ns()
        header = stamped_header(stamp_ns)
        message = DisparityImage(header=header, image=float_image(disparity, header))  # converted afresh, as the node does
        started = time.monotonic_ns()
        publisher.publish(message)
        published = time.monotonic_ns()
        before = count[0]
        counting_now.set()
        publisher.wait_for_all_acked(Duration(seconds=1.0))
        acked = time.monotonic_ns()
        counting_now.clear()
        during = (count[0] - before) / max(acked - published, 1)
        time.sleep(0.05)  # the message is delivered by now: the reference pace on a quiet machine
        before = count[0]
        counting_now.set()
        time.sleep(0.005)
        counting_now.clear()
        asleep = (count[0] - before) / 5e6
        rows.append({"stamp_ns": stamp_ns, "publish_ms": (published - started) / 1e6,
                     "acked_ms": (acked - stamp_ns) / 1e6, "other_thread": during / asleep if asleep else 0.0})
        time.sleep(0.2)
    stop.set()
    counter.join()
    node.destroy_node()
    rclpy.shutdown()
    print(json.dumps(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=30, help="messages per size (default 30)")
    parser.add_argument("--publish", help=argparse.SUPPRESS)
    parser.add_argument("--measure", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish or args.measure:
        width, height = map(int, (args.publish or args.measure).split("x"))
        if args.publish:
            publish(width, height, args.frames)
        else:
            print(json.dumps(measure(width, height, args.frames)))
        return
    from hsm_ros.inference.precision import machine_text

    print(f"One DisparityImage from publish() to a subscriber in another process (Fast DDS, reliable, keep last 1; "
          f"hsm_ros's large-data profile), stamped on CLOCK_MONOTONIC; medians of {args.frames} messages; "
          f"{machine_text()}\n")
    print("| size | publish() ms | stamp to acknowledged ms | stamp to subscriber callback ms | acknowledged / callback "
          "| other thread's pace during the wait |")
    print("|---|---|---|---|---|---|")
    for width, height in SIZES:
        # Each size in a fresh process: rclpy initialises once per process.
        done = subprocess.run([sys.executable, __file__, "--measure", f"{width}x{height}", "--frames", str(args.frames)],
                              check=True, capture_output=True, text=True, timeout=300)
        result = json.loads(done.stdout.splitlines()[-1])
        print(f"| {width}x{height} | {result['publish_ms']:.2f} | {result['acked_ms']:.2f} | {result['callback_ms']:.2f} "
              f"| {result['acked_ms'] / result['callback_ms']:.0%} | {result['other_thread']:.0%} of its pace asleep |")


if __name__ == "__main__":
    main()
