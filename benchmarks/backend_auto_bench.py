"""What ``backend: auto`` measures and picks on this machine: each candidate (backend, precision)'s
median time to stage 3 on a synthetic pair (hsm_ros.inference.backend_auto: 1 warm-up + 3 timed
frames, the candidates taking turns), the pick, and what a start pays for it (construction measuring, and construction reading
the record a measuring start left).

    .venv/bin/python benchmarks/backend_auto_bench.py [--size 640x384] [--max-disparity 128]
        [--rounds 3] [--exported DIR] [--out benchmarks/results/backend_auto_640x384.md]

The stages are ``hsm_export --size WxH --max-disparity D`` (written to a temporary directory
unless ``--exported`` names them). ``$XDG_CACHE_HOME`` is a temporary directory: the start-up
cache warm after the first round, the record removed before each, so that every round measures
anew (the rounds show how steady the pick is). Prints a Markdown table with the
CPU (model and flags) and writes it to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hsm_ros.bench.report import write_table

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def one_round(exported: Path, *, size: tuple[int, int], max_disparity: int, cache: Path) -> dict:
    """One measuring construction (no record under ``cache``) and one reusing its record."""
    from hsm_ros.inference.matcher import StereoMatcher

    records = cache / "hsm_ros" / "backend_auto"
    shutil.rmtree(records, ignore_errors=True)
    os.environ["XDG_CACHE_HOME"] = str(cache)

    def start() -> tuple[StereoMatcher, float]:
        started = time.perf_counter()
        matcher = StereoMatcher(backend="auto", exported=exported, max_disparity=max_disparity, precision="auto",
                                image_size=size, warn=False)
        return matcher, time.perf_counter() - started

    measured, measuring_s = start()
    reused, reusing_s = start()
    record_file = next(records.glob("*/*.json"))
    record = json.loads(record_file.read_text())
    if reused.backend != measured.backend or "measured earlier" not in str(reused.backend_choice):
        raise RuntimeError(f"the second start did not reuse the record: {reused.backend_choice}")
    return {"pick": f"{measured.backend} {measured.precision}", "note": measured.backend_choice,
            "times_s": record["times_s"], "refused": record["refused"], "measuring_s": measuring_s,
            "reusing_s": reusing_s}


def table(rounds: list[dict], *, size: tuple[int, int], max_disparity: int, command: str, load: tuple[float, float],
          sets: str) -> str:
    from hsm_ros.inference.backend_auto import runtime_versions
    from hsm_ros.inference.precision import machine_text

    height, width = size
    versions = ", ".join(f"{name} {version}" for name, version in runtime_versions().items() if version)
    lines = [f"`{command}`", "",
             f"backend auto on this machine: each candidate's median time to stage 3 (1 warm-up + 3 timed frames "
             f"of a synthetic {width}x{height} pair, max_disparity {max_disparity}, the export's sets {sets}), "
             f"{len(rounds)} rounds, each measuring anew. CPU: {machine_text()}; {versions}; 1-minute load average "
             f"{load[0]:.2f} at the start, {load[1]:.2f} at the end.", "",
             "| candidate | " + " | ".join(f"round {number} ms" for number in range(1, len(rounds) + 1))
             + " | median ms |", "|---|" + "---|" * (len(rounds) + 1)]
    for name in rounds[0]["times_s"]:
        times = [each["times_s"][name] * 1e3 for each in rounds]
        lines.append(f"| {name} | " + " | ".join(f"{value:.0f}" for value in times)
                     + f" | {statistics.median(times):.0f} |")
    for name, why in rounds[0]["refused"].items():
        lines.append(f"| {name} | " + " | ".join("-" for _ in rounds) + f" | not a candidate: {why} |")
    picks = [each["pick"] for each in rounds]
    lines += ["", f"Picks: {', '.join(picks)}. A start that measures constructs the matcher in "
                  f"{statistics.median(each['measuring_s'] for each in rounds):.1f} s (median; every candidate "
                  f"built and timed), one that reads the record in "
                  f"{statistics.median(each['reusing_s'] for each in rounds):.1f} s.", "",
              f"The node's line (round 1): `{rounds[0]['note']}`"]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x384", help="camera image size WxH (default 640x384)")
    parser.add_argument("--max-disparity", type=int, default=128, help="search range in input px (default 128)")
    parser.add_argument("--rounds", type=int, default=3, help="measuring starts (default 3)")
    parser.add_argument("--exported", type=Path, help="stages hsm_export wrote for --size (default: export now)")
    parser.add_argument("--out", type=Path, help="results file (default benchmarks/results/backend_auto_WxH.md)")
    args = parser.parse_args()
    width, height = (int(value) for value in args.size.split("x"))
    out = args.out or REPO / "benchmarks" / "results" / f"backend_auto_{args.size}.md"
    command = " ".join(["python", "benchmarks/backend_auto_bench.py", *sys.argv[1:]])
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="hsm_auto_") as work:
        exported = args.exported
        if exported is None:
            exported = Path(work) / "stages"
            subprocess.run([str(BIN / "hsm_export"), "--size", args.size, "--max-disparity", str(args.max_disparity),
                            "--out", str(exported)], check=True, stdout=subprocess.DEVNULL)
        from hsm_ros.inference.exported import export_sets

        sets = ", ".join(f"{w}x{h} at {d} px" for (h, w), d in sorted(export_sets(exported), reverse=True))
        rounds = []
        for number in range(args.rounds):
            rounds.append(one_round(exported, size=(height, width), max_disparity=args.max_disparity,
                                    cache=Path(work) / "cache"))
            print(f"round {number + 1}/{args.rounds}: {rounds[-1]['note']}", file=sys.stderr)
    text = table(rounds, size=(height, width), max_disparity=args.max_disparity, command=command,
                 load=(load_before, os.getloadavg()[0]), sets=sets)
    write_table(text, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
