"""Start-up of the exported backends, cold and from the start-up cache (hsm_ros.inference.startup_cache): the
seconds from constructing a StereoMatcher on exported stages to its first answer (stage 3 of one
pair at the export's camera size), each start a fresh process; cold with an empty cache, warm with
the cache the cold start before it left.

    .venv/bin/python benchmarks/startup_cache_bench.py [--size 640x384] [--runs 5]
        [--backends openvino onnxruntime] [--exported DIR] [--out benchmarks/results/startup_cache_640x384.md]

The stages are hsm_export's defaults for ``--size`` (hsm_node's search range and every set its
scale policy may choose, all loaded at start as hsm_node loads them), written to a temporary
directory unless ``--exported`` names them. A start imports numpy, onnx and the runtime before its
clock starts (the same with or without a cache; its time is given apart). Prints a Markdown table
with the CPU (lscpu's model name) and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from hsm_ros.bench.report import write_table

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: One start, in its own process: argv = backend, export directory, width, height.
START = """
import json, sys, time
began = time.perf_counter()
import numpy as np, onnx, {module}
from hsm_ros.inference.matcher import StereoMatcher
imported = time.perf_counter() - began
backend, exported, width, height = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
left = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
right = np.roll(left, -16, axis=1)
started = time.perf_counter()
matcher = StereoMatcher(backend=backend, exported=exported, precision="fp32", warn=False)
built = time.perf_counter()
last = list(matcher.stages(left, right))[-1]
answered = time.perf_counter()
print(json.dumps({{"import_s": imported, "construct_s": built - started, "first_answer_s": answered - started,
                  "stage": last.stage, "from_cache": matcher.network.from_cache, "sets": matcher.network.describe()}}))
"""
MODULES = {"openvino": "openvino", "onnxruntime": "onnxruntime"}


def cpu_model_name() -> str:
    """lscpu's ``Model name``."""
    listing = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    return next((line.split(":", 1)[1].strip() for line in listing.splitlines() if line.startswith("Model name")),
                "unknown")


def start(backend: str, exported: Path, size: tuple[int, int], cache_home: Path) -> dict:
    """One start in a fresh process with ``cache_home`` as ``$XDG_CACHE_HOME``."""
    done = subprocess.run([sys.executable, "-c", START.format(module=MODULES[backend]), backend, str(exported),
                           str(size[0]), str(size[1])], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "XDG_CACHE_HOME": str(cache_home)})
    if done.returncode != 0:
        raise RuntimeError(f"a {backend} start exited {done.returncode}: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def summary(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def measure(backends: list[str], exported: Path, size: tuple[int, int], runs: int) -> dict[str, dict[str, list[dict]]]:
    """Per backend, ``runs`` cold starts, each followed by a warm one on the cache it left."""
    starts: dict[str, dict[str, list[dict]]] = {backend: {"cold": [], "warm": []} for backend in backends}
    for run in range(runs):
        for backend in backends:
            with tempfile.TemporaryDirectory(prefix="hsm_cache_") as cache_home:
                for kind in ("cold", "warm"):
                    measured = start(backend, exported, size, Path(cache_home))
                    if measured["from_cache"] != (kind == "warm"):
                        raise RuntimeError(f"{backend} {kind} start {run + 1}: from_cache {measured['from_cache']}")
                    starts[backend][kind].append(measured)
                    print(f"{backend} {kind} {run + 1}/{runs}: {measured['first_answer_s']:.2f} s", file=sys.stderr)
    return starts


def table(starts: dict[str, dict[str, list[dict]]], *, size: tuple[int, int], runs: int, command: str,
          load_before: float) -> str:
    from hsm_ros.inference.precision import machine_text

    sets = next(iter(starts.values()))["cold"][0]["sets"]  # as a start loaded them (no runtime here)
    versions = ", ".join(f"{module} {__import__(module).__version__}" for module in MODULES.values())
    lines = [f"`{command}`", "",
             f"Exported backends' start-up, cold (empty start-up cache) and warm (the cache the cold start "
             f"left): {size[0]}x{size[1]} camera images, the sets {sets} (hsm_export's defaults, all loaded at "
             f"start), fp32, a fresh process per start, median (range) of {runs} starts each. CPU: "
             f"{cpu_model_name()} ({machine_text()}); {versions}; 1-minute load average at the "
             f"script's start {load_before:.2f}, at its end {os.getloadavg()[0]:.2f}.", "",
             "| backend | start | imports s (before the clock) | construct s | construct to first answer s |",
             "|---|---|---|---|---|"]
    for backend, kinds in starts.items():
        for kind, measured in kinds.items():
            lines.append(f"| {backend} | {kind} | {summary([start['import_s'] for start in measured])} | "
                         f"{summary([start['construct_s'] for start in measured])} | "
                         f"{summary([start['first_answer_s'] for start in measured])} |")
    lines += ["", "Cold / warm, medians: "
              + "; ".join(f"{backend} construct {ratio(kinds, 'construct_s'):.2f}x, to the first answer "
                          f"{ratio(kinds, 'first_answer_s'):.2f}x" for backend, kinds in starts.items()) + "."]
    return "\n".join(lines) + "\n"


def ratio(kinds: dict[str, list[dict]], key: str) -> float:
    """The median cold start's ``key`` over the median warm one's."""
    return (statistics.median(start[key] for start in kinds["cold"])
            / statistics.median(start[key] for start in kinds["warm"]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x384", help="camera image size WxH (default 640x384)")
    parser.add_argument("--runs", type=int, default=5, help="cold and warm starts per backend (default 5)")
    parser.add_argument("--backends", nargs="+", default=list(MODULES), choices=list(MODULES))
    parser.add_argument("--exported", type=Path, help="stages hsm_export wrote for --size (default: export now)")
    parser.add_argument("--out", type=Path, help="results file (default benchmarks/results/startup_cache_WxH.md)")
    args = parser.parse_args()
    width, height = (int(value) for value in args.size.split("x"))
    out = args.out or REPO / "benchmarks" / "results" / f"startup_cache_{args.size}.md"
    command = " ".join(["python", "benchmarks/startup_cache_bench.py", *sys.argv[1:]])
    load_before = os.getloadavg()[0]  # what else runs here (before this script's own export)
    with tempfile.TemporaryDirectory(prefix="hsm_stages_") as work:
        exported = args.exported
        if exported is None:
            exported = Path(work) / "stages"
            subprocess.run([str(BIN / "hsm_export"), "--size", args.size, "--out", str(exported)], check=True,
                           stdout=subprocess.DEVNULL)
        starts = measure(args.backends, exported, (width, height), args.runs)
        text = table(starts, size=(width, height), runs=args.runs, command=command, load_before=load_before)
    write_table(text, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
