"""How long the tools that build no network take to start: ``hsm_replay`` from launch to its
first message at a subscriber in this process, and ``hsm_make_bag`` (one small frame),
``hsm_eval --help`` and ``hsm_node --help`` from launch to exit.

    .venv/bin/python benchmarks/startup_bench.py [--runs 5] [--json NOW.json] [--before BEFORE.json]

Each tool runs ``--runs`` times as a fresh process (the console scripts of the venv this Python
belongs to); the table gives the median and the range in ms, and whether the tool's process
imported torch (``python -X importtime``). ``--before`` adds the columns of an earlier
``--json`` report beside this one. Writes a Markdown table to stdout and ``--out``
(default benchmarks/results/startup.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
BAG = REPO / "bags" / "sample"
#: A domain of its own, so that no other process's topics reach the subscriber.
DOMAIN_ID = "77"


def _commit() -> str:
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "hsm_ros"], capture_output=True,
                           text=True).stdout.strip()
    return f"{head}{' + working tree' if dirty else ''}"


def _imports_torch(command: list[str]) -> bool:
    """Whether the tool's process imports torch on its way (``-X importtime`` lists every import)."""
    script = BIN / command[0]
    done = subprocess.run([sys.executable, "-X", "importtime", str(script), *command[1:]], capture_output=True,
                          text=True, timeout=120)
    return any(line.rpartition("|")[2].strip() == "torch" for line in done.stderr.splitlines())


def time_to_exit(command: list[str]) -> float:
    """Seconds from launch to exit of ``command`` (a console script of this venv)."""
    started = time.monotonic()
    done = subprocess.run([str(BIN / command[0]), *command[1:]], capture_output=True, text=True, timeout=120)
    elapsed = time.monotonic() - started
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} exited {done.returncode}: {done.stderr[-2000:]}")
    return elapsed


class FirstMessage:
    """Times a replay of ``bag`` to its first message at a subscriber (every topic of the bag,
    best effort) in this process; a fresh subscribing node per replay, so that nothing left over
    from an earlier one counts."""

    def __init__(self, bag: Path) -> None:
        from hsm_ros.ros.transport import use_large_data_transport

        use_large_data_transport()  # the transport hsm_node and hsm_replay use
        import rclpy

        from hsm_ros.messages import BagReader
        from hsm_ros.ros.replay import message_class

        self._rclpy = rclpy
        rclpy.init()
        self._types = {topic: message_class(msgtype) for topic, msgtype in BagReader(bag).topics().items()}

    def measure(self, command: list[str]) -> float:
        """Seconds from launching ``command`` to the first message here; the replay is then stopped."""
        from hsm_ros.ros.qos import input_qos

        node = self._rclpy.create_node("startup_bench")
        received: list[float] = []
        qos = input_qos(10)  # listens as hsm_node does
        for topic, kind in self._types.items():
            node.create_subscription(kind, topic, lambda message: received.append(time.monotonic()), qos)
        started = time.monotonic()
        child = subprocess.Popen([str(BIN / command[0]), *command[1:]], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
        try:
            while not received and child.poll() is None and time.monotonic() - started < 60:
                self._rclpy.spin_once(node, timeout_sec=0.005)
        finally:
            child.terminate()
            _, stderr = child.communicate(timeout=30)
            node.destroy_node()
        if not received:
            raise RuntimeError(f"no message from {' '.join(command)} (exit {child.returncode}): {stderr[-2000:]}")
        return received[0] - started

    def close(self) -> None:
        self._rclpy.shutdown()


def measure(runs: int) -> dict:
    os.environ["ROS_DOMAIN_ID"] = DOMAIN_ID
    with tempfile.TemporaryDirectory() as scratch:
        make_bag = ["hsm_make_bag", str(Path(scratch) / "bag"), "--frames", "1", "--size", "160x120", "--overwrite"]
        subscriber = FirstMessage(BAG)
        # name -> (the command timed, how, a command that exits for the torch check)
        tools: dict[str, tuple[list[str], Callable[[list[str]], float], list[str]]] = {
            "hsm_replay bags/sample --loop (to the first message)": (
                ["hsm_replay", str(BAG), "--loop"], subscriber.measure,
                ["hsm_replay", str(BAG), "--wait-for-subscribers", "0", "--wait-for-all-acked", "1"]),
            "hsm_make_bag OUT --frames 1 --size 160x120 (to exit)": (make_bag, time_to_exit, make_bag),
            "hsm_eval --help (to exit)": (["hsm_eval", "--help"], time_to_exit, ["hsm_eval", "--help"]),
            "hsm_node --help (to exit)": (["hsm_node", "--help"], time_to_exit, ["hsm_node", "--help"]),
        }
        try:
            results = {}
            for name, (command, timer, exiting) in tools.items():
                timer(command)  # warms the file cache; not counted
                seconds = [timer(command) for _ in range(runs)]
                results[name] = {"ms": [round(value * 1e3, 1) for value in seconds],
                                 "imports_torch": _imports_torch(exiting)}
        finally:
            subscriber.close()
    from hsm_ros.inference.precision import machine_report

    return {"machine": machine_report(), "commit": _commit(),
            "load_average_1min": round(os.getloadavg()[0], 2), "runs": runs, "tools": results}


def _cell(result: dict | None) -> str:
    if result is None:
        return "| - | - "
    ms = result["ms"]
    torch = "yes" if result["imports_torch"] else "no"
    return f"| {statistics.median(ms):.0f} ({min(ms):.0f}-{max(ms):.0f}) | {torch} "


def format_table(now: dict, before: dict | None) -> str:
    reports = [("before", before), ("after", now)] if before else [("now", now)]
    from hsm_ros.inference.precision import machine_text

    lines = [f"Start-up of the tools that build no network: {machine_text(now['machine'])}; "
             f"median (range) of {now['runs']} fresh processes in ms after one uncounted run, and whether the "
             "process imports torch.", ""]
    for label, report in reports:
        lines.append(f"- {label}: {report['commit']}, 1-min load average {report['load_average_1min']}")
    lines.append("")
    header = "| tool " + "".join(f"| {label} ms | {label}: torch " for label, _ in reports) + "|"
    lines += [header, "|" + "---|" * (1 + 2 * len(reports))]
    for name in now["tools"]:
        lines.append(f"| {name} " + "".join(_cell(report["tools"].get(name)) for _, report in reports) + "|")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="fresh processes per tool (default 5)")
    parser.add_argument("--json", type=Path, help="also write this run's measurements here")
    parser.add_argument("--before", type=Path, help="an earlier --json report, shown beside this run")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "startup.md",
                        help="the Markdown table (default benchmarks/results/startup.md)")
    args = parser.parse_args()
    now = measure(args.runs)
    if args.json:
        args.json.write_text(json.dumps(now, indent=1) + "\n")
    table = format_table(now, json.loads(args.before.read_text()) if args.before else None)
    args.out.write_text(table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
