"""Regenerate docs/accuracy.md, docs/accuracy_matrix.png and benchmarks/results/accuracy_matrix.json:
the search-range matrix of the shipped weights (``hsm_bench accuracy --search-ranges ...``).

    .venv/bin/python scripts/accuracy_doc.py [--weights W] [--frames 2] [--compare OLD.json LABEL]

``--compare`` adds the stage-3 table of an earlier matrix JSON (e.g. other weights) beside it.
Every number in the document comes from the JSON files it names.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

from hsm_ros.bench import accuracy
from hsm_ros.cli.bench import main as hsm_bench
from hsm_ros.matcher import DEFAULT_WEIGHTS
from hsm_ros.precision import cpu_flags

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "accuracy.md"
FIGURE = REPO / "docs" / "accuracy_matrix.png"
RESULT = REPO / "benchmarks" / "results" / "accuracy_matrix.json"
RANGES = ("128", "192", "256", "384", "512")
SIZES = ("768x512", "1280x720", "1536x1024")


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.partition(":")[2].strip()
    return platform.processor() or platform.machine()


def report_minutes(path: Path) -> float:
    """The minutes the stored run took (recorded with it), for a document written with --reuse."""
    return float(json.loads(path.read_text()).get("minutes", float("nan")))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--compare", nargs=2, metavar=("JSON", "LABEL"))
    parser.add_argument("--reuse", action="store_true", help="write the document from the existing JSON")
    args = parser.parse_args()
    command = ["accuracy", "--weights", args.weights, "--search-ranges", *RANGES, "--sizes", *SIZES,
               "--frames", str(args.frames), "--json", str(RESULT), "--figure", str(FIGURE)]
    started = time.monotonic()
    if not args.reuse and hsm_bench(command) != 0:
        return 1
    minutes = (time.monotonic() - started) / 60 if not args.reuse else report_minutes(RESULT)
    report = json.loads(RESULT.read_text())
    if not args.reuse:
        report["minutes"] = minutes
        RESULT.write_text(json.dumps(report, indent=2) + "\n")
    flags = sorted(flag for flag in cpu_flags() if flag.startswith(("avx", "amx")))
    shown = " ".join(shlex.quote(part) for part in ["hsm_bench", *command]).replace(str(REPO) + "/", "")
    sections = [
        "# Accuracy by search range and image size",
        "",
        "Stage-3 bad-4 (%, over every pixel with ground truth; a missing prediction counts as wrong) of the "
        "shipped weights at every network search range (`max_disparity`, input_scale 1), on inputs made for "
        "that range, beside OpenCV SGBM (Middlebury's SGBM2 settings, searching the same range). Rows:",
        "",
        "- **driving** scenes, the ones `hsm_make_bag` records, at 768x512, 1280x720 and 1536x1024, made for "
        "largest disparities of ~90 % of each range. Each row names the largest disparity its frames reach: the "
        "driving rig's baseline is capped at 0.54 m, so small images fall short of the large ranges;",
        "- **layered** scenes at 768x512 (the training pool's generic kind, unseen seeds): near shapes with "
        "large occlusions, whose occluded pixels are scored too, so they are harder than driving scenes;",
        "- the Middlebury **motorcycle** pair (scikit-image's 741x500 copy, never trained on), at every range.",
        "",
        "A cell is left out (-) where the range is below the row's largest disparity. `defaults` is the matcher "
        f"as `hsm_disparity` and `hsm_node` run it with no flags (max_disparity "
        f"{report['defaults']['max_disparity']:g}, scale {report['defaults']['scale']:g}). "
        f"{report['frames_per_row']} frame(s), one scene each, per synthetic row.",
        "",
        f"Regenerate: `python scripts/accuracy_doc.py` (runs `{shown}`, {minutes:.0f} min here). "
        f"Machine: {cpu_model()}, {platform.platform()}, CPU flags {' '.join(flags) or 'none of avx/amx'}.",
        "",
        "![stage-3 bad-4 by search range](accuracy_matrix.png)",
        "",
        "## Targets",
        "",
        accuracy.format_targets(report),
        "",
        "## Tables",
        "",
        accuracy.format_matrix_report(report).rsplit("\n\n| target", 1)[0],
    ]
    if args.compare:
        path, label = args.compare
        sections += ["", f"## For comparison: {label}", "", f"From `{Path(path).name}`.", "",
                     accuracy.format_matrix(json.loads(Path(path).read_text()))]
    sections += ["", "Earlier weights trained at 128 px only, and how they were chosen: "
                 "[research/weights_128px.md](research/weights_128px.md).", ""]
    DOC.write_text("\n".join(sections))
    print(f"wrote {DOC.relative_to(REPO)}, {FIGURE.relative_to(REPO)}, {RESULT.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
