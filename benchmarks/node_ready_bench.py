"""hsm_node from its start to ready (its ``ready:`` log line: weights or exported stages loaded,
every scale warmed up, subscriptions made), a fresh process per start: the first start on an
empty cache (``$XDG_CACHE_HOME``), then a second on the cache the first left (backend auto's
measurement, OpenVINO's compiled models, ONNX Runtime's optimised graphs).

    .venv/bin/python benchmarks/node_ready_bench.py [--size 640x480] [--runs 3]
        [--exported DIR] [--out benchmarks/results/node_ready_640x480.md]

Rows: ``hsm_node`` with no ``-p`` (the default: torch), and with ``-p backend:=auto``,
``openvino`` and ``onnxruntime`` on the stages ``hsm_export --size`` writes for the camera size
(written to a temporary directory unless ``--exported`` names them). Prints a Markdown table with
the CPU and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from startup_cache_bench import BIN, REPO, summary

from hsm_ros.bench.report import write_table

#: (row name, hsm_node's parameters; {exported} stands for the export directory).
CONFIGURATIONS = (
    ("default (no -p)", ()),
    ("backend auto", ("backend:=auto", "exported:={exported}")),
    ("backend openvino", ("backend:=openvino", "exported:={exported}")),
    ("backend onnxruntime", ("backend:=onnxruntime", "exported:={exported}")),
)


def start_to_ready(parameters: list[str], cache_home: Path, *, timeout_s: float = 600) -> tuple[float, str]:
    """Seconds from starting ``hsm_node`` to its ``ready:`` line, and what backend auto said."""
    command = [str(BIN / "hsm_node"), "--ros-args", *(item for parameter in parameters for item in ("-p", parameter))]
    environment = {**os.environ, "XDG_CACHE_HOME": str(cache_home), "ROS_DOMAIN_ID": str(random.randint(120, 200))}
    began = time.monotonic()
    process = subprocess.Popen(command, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert process.stdout is not None
    choice, lines = "", []
    try:
        for line in process.stdout:
            lines.append(line)
            if "backend auto:" in line:
                choice = line.split("backend auto:", 1)[1].strip()
            if "ready:" in line:
                return time.monotonic() - began, choice
            if time.monotonic() - began > timeout_s:
                break
        raise RuntimeError(f"{' '.join(command)} never said ready:\n{''.join(lines[-20:])}")
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x480", help="camera image size WxH (default 640x480)")
    parser.add_argument("--runs", type=int, default=3, help="first and second starts per row (default 3)")
    parser.add_argument("--exported", type=Path, help="stages hsm_export wrote for --size (default: export now)")
    parser.add_argument("--out", type=Path, help="results file (default benchmarks/results/node_ready_WxH.md)")
    args = parser.parse_args()
    if args.runs < 1:
        parser.error(f"--runs must be at least 1, got {args.runs}")
    out = args.out or REPO / "benchmarks" / "results" / f"node_ready_{args.size}.md"
    command = " ".join(["python", "benchmarks/node_ready_bench.py", *sys.argv[1:]])
    load_before = os.getloadavg()[0]
    times: dict[str, dict[str, list[float]]] = {name: {"first": [], "second": []} for name, _ in CONFIGURATIONS}
    choices: list[str] = []
    with tempfile.TemporaryDirectory(prefix="hsm_ready_") as work:
        exported = args.exported
        if exported is None:
            exported = Path(work) / "stages"
            subprocess.run([str(BIN / "hsm_export"), "--size", args.size, "--out", str(exported)], check=True,
                           stdout=subprocess.DEVNULL)
        for run in range(args.runs):
            for name, parameters in CONFIGURATIONS:
                cache_home = Path(work) / f"cache_{run}_{name.replace(' ', '_')}"
                for kind in ("first", "second"):
                    seconds, choice = start_to_ready([p.format(exported=exported) for p in parameters], cache_home)
                    times[name][kind].append(seconds)
                    if choice:
                        choices.append(f"{kind}: {choice}")
                    print(f"{name} {kind} {run + 1}/{args.runs}: {seconds:.2f} s", file=sys.stderr)
    from hsm_ros.inference.precision import cpu_model, machine_text

    lines = [f"`{command}`", "",
             f"hsm_node from start to its `ready:` line, {args.size} camera size (the exported stages: "
             f"hsm_export's defaults for it), a fresh process per start; the second start on the cache the "
             f"first left. Median (range) of {args.runs}. CPU: {cpu_model()} ({machine_text()}); 1-minute "
             f"load average at the start {load_before:.2f}, at the end {os.getloadavg()[0]:.2f}.", "",
             "| hsm_node | first start s | second start s |", "|---|---|---|"]
    lines += [f"| {name} | {summary(kinds['first'])} | {summary(kinds['second'])} |" for name, kinds in times.items()]
    lines += ["", "What backend auto said at each start: " + "; ".join(choices)]
    text = "\n".join(lines) + "\n"
    write_table(text, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
