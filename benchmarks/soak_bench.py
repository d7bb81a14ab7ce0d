"""Whether hsm_node's memory stays flat frame after frame: the resident set of the node while it
answers ``--frames`` pairs, one at a time (the next pair goes out once the last was answered),
and the slope of a straight line fitted to it after the warm-up, in KB per frame.

    .venv/bin/python benchmarks/soak_bench.py [--frames 20000] [--size 640x480]
        [--matcher stub|network] [--deadline-ms 100] [--out benchmarks/results/soak.md]

``--matcher network`` runs the installed ``hsm_node`` as its own process with the shipped
weights (what a user runs; its RSS read from /proc); ``stub`` runs the node in this process with
stages that cost nothing (ROS, DDS, pairing, the server and the publishers alone, at hundreds of
frames a second). Prints a Markdown table with the machine; ``--out`` also writes it.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the stub matcher and camera infos of the test harness


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def soak(frames: int, width: int, height: int, matcher: str, deadline_ms: float) -> dict:
    from rclpy.parameter import Parameter
    from ros_harness import StubMatcher, camera_infos
    from stereo_msgs.msg import DisparityImage
    from tqdm import tqdm

    from hsm_ros.bench.node import RELIABLE_INPUTS
    from hsm_ros.bench.node_driver import NodeProcess, RosSession, StereoClient

    session = RosSession()
    process = None
    reliable = {f"qos_overrides./{topic}.subscription.reliability": "reliable" for topic in RELIABLE_INPUTS}
    parameters = {"deadline_ms": deadline_ms, **reliable}
    if matcher == "stub":
        from hsm_ros.ros.node import HsmNode

        class Stages(StubMatcher):
            def stages(self, left, right, *, channel_order, max_stage):
                self.produced.clear()  # the harness's record of every stage would grow
                yield from super().stages(left, right, channel_order=channel_order, max_stage=max_stage)

        stub = Stages()
        session.add(HsmNode(context=session.context, matcher_factory=lambda settings: stub, parameter_overrides=[
            Parameter(name, value=value) for name, value in {**parameters, "scale_policy": "fixed"}.items()]))
        pid = os.getpid()
    else:
        arguments = [item for name, value in parameters.items() for item in ("-p", f"{name}:={value}")]
        process = NodeProcess(session, arguments)
        pid = process.process.pid
    client = StereoClient(session, outputs={"disparity": DisparityImage})
    client.wait_for_subscribers(timeout_s=300, node=process)
    infos = camera_infos(width, height)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (height, width, 3), np.uint8)
    right = np.roll(left, -8, axis=1)
    samples: list[tuple[int, int]] = []
    started = time.monotonic()
    try:
        for index in tqdm(range(frames), desc="frames", unit="frame", mininterval=5):
            client.publish_pair(left, right, stamp_ns=1_000_000_000 + index * 100_000_000, infos=infos)
            client.wait_for("disparity", 1, timeout_s=120)
            with client.lock:
                client.received.clear()
            if index % 100 == 0:
                samples.append((index, rss_kb(pid)))
    finally:
        if process is not None:
            process.stop()
        session.close()
    seconds = time.monotonic() - started
    warm = [(index, rss) for index, rss in samples if index >= frames // 5]
    slope, _ = np.polyfit([index for index, _ in warm], [rss for _, rss in warm], 1)
    return {"frames": frames, "seconds": seconds, "first_rss_mb": samples[0][1] / 1024,
            "warm_rss_mb": warm[0][1] / 1024, "last_rss_mb": samples[-1][1] / 1024,
            "slope_kb_per_frame": float(slope), "samples": samples}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--size", default="640x480", help="WxH of the pairs (default 640x480)")
    parser.add_argument("--matcher", choices=("stub", "network"), default="network")
    parser.add_argument("--deadline-ms", type=float, default=100.0)
    parser.add_argument("--out", type=Path, help="also write the table here")
    options = parser.parse_args()
    if options.frames < 500:
        parser.error(f"--frames must be at least 500 (a fifth is warm-up), got {options.frames}")
    width, height = (int(part) for part in options.size.lower().split("x"))
    result = soak(options.frames, width, height, options.matcher, options.deadline_ms)
    flags = [flag for flag in ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
             if flag in Path("/proc/cpuinfo").read_text().split()]
    lines = [
        f"# hsm_node soak: {options.frames} frames of {width}x{height}, matcher {options.matcher}, "
        f"deadline_ms {options.deadline_ms:g}", "",
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, flags {' '.join(flags)}; "
        f"command: `python benchmarks/soak_bench.py --frames {options.frames} --size {options.size} "
        f"--matcher {options.matcher} --deadline-ms {options.deadline_ms:g}`", "",
        "| frames | frames/s | RSS at start MB | RSS after warm-up (1/5) MB | RSS at end MB | slope after warm-up KB/frame |",
        "|---|---|---|---|---|---|",
        f"| {result['frames']} | {result['frames'] / result['seconds']:.1f} | {result['first_rss_mb']:.1f} | "
        f"{result['warm_rss_mb']:.1f} | {result['last_rss_mb']:.1f} | {result['slope_kb_per_frame']:.4f} |",
        "",
        "The resident set every tenth of the run (frame: MB): " + ", ".join(
            f"{index}: {rss / 1024:.1f}" for index, rss in result["samples"][:: max(1, len(result["samples"]) // 10)]),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if options.out is not None:
        options.out.write_text(text)


if __name__ == "__main__":
    main()
