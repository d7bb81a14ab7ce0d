"""Regenerate docs/accuracy.md, docs/accuracy_matrix.png and benchmarks/results/accuracy_matrix.json
and accuracy_real.json: the shipped weights on real pairs with ground truth (Middlebury and ETH3D
folders, motorcycle) and the synthetic search-range matrix (``hsm_bench accuracy --search-ranges ...``).

    .venv/bin/python benchmarks/accuracy_doc.py [--weights W] [--frames 2] [--real DIR]
        [--compare OLD.json LABEL] [--reuse] [--reuse-real]

``--real`` (default ../shared/real beside the repository) holds middlebury/ and eth3d/ in the
plain-folder layout. ``--reuse`` / ``--reuse-real`` write the document from the stored synthetic /
real JSON instead of measuring again. ``--compare`` adds the stage-3 table of an earlier matrix
JSON (e.g. other weights) beside it. Every number in the document comes from the JSON files it names.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from hsm_ros.bench import accuracy
from hsm_ros.cli.bench import main as hsm_bench
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS
from hsm_ros.inference.precision import machine_text

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "accuracy.md"
FIGURE = REPO / "docs" / "accuracy_matrix.png"
RESULT = REPO / "benchmarks" / "results" / "accuracy_matrix.json"
REAL_RESULT = REPO / "benchmarks" / "results" / "accuracy_real.json"
RANGES = ("128", "192", "256", "384", "512")
REAL_RANGES = ("128", "256", "512")
SIZES = ("768x512", "1280x720", "1536x1024")
#: Real rows by the start of their name: (the metric their benchmarks report, the stage-3 target %).
REAL_TARGETS = {"middlebury": ("bad4", 7.0), "eth3d": ("bad2", 6.0), "motorcycle": ("bad4", 8.0)}
METRIC_NAMES = {"bad2": "bad-2", "bad4": "bad-4", "avgerr": "avgerr"}
#: What a missed real-image target is made of and what would close it, by (row name start, stage),
#: from the shipped weights' error analysis (benchmarks/subpixel_analysis.py: pixels pooled over a
#: folder's pairs, so its numbers differ a little from the per-pair means above).
CLOSING = {
    ("middlebury", 3): "A perfect 1/8 map would still be at 3.5 % bad-4 (29 % near depth edges, 8 % of the pixels), "
                       "stage 3 is at 45 % near edges and 6.8 % inside surfaces. Closing it takes both halves: "
                       "training on real indoor scenes with ground truth, as the paper's Middlebury training set, "
                       "for the surfaces, and a finer output than 1/8 near edges (`--scale 2` takes it to 8.9 %, "
                       "but costs the other folders; weights trained for 2x input would not).",
    ("eth3d", 3): "Resolution is not the cause (a perfect 1/8 map: 0.7 % bad-2): the 1/8 volume's regression is "
                  "off by 2-4 px inside smooth, weakly textured real surfaces (13.3 % bad-2 there). Fine-tunes on "
                  "the synthetic worlds have not bought it back (recipe_ablation.md); real surfaces in training "
                  "would: ETH3D/Middlebury-like pairs with ground truth, or self-supervised fine-tuning on "
                  "unlabeled real pairs.",
    ("eth3d", 2): "The same regression at 1/16, with a bias: stage 2 reads a median 0.8 px short inside surfaces "
                  "(a perfect 1/16 map: 1.2 % bad-2, stage 2: 25.5 %). It closes with stage 3's cause.",
    ("motorcycle", 3): "A perfect 1/8 map is already at 7.4 % bad-4 here (24.9 % near the many thin edges, 24 % of "
                       "the pixels), so 8 % needs near-perfect 1/8 answers and a finer output near edges than the "
                       "paper's network has; inside surfaces stage 3 is at 6.4 % against a 1.8 % floor.",
    ("motorcycle", 2): "A perfect 1/16 map: 13.2 % bad-4; stage 2 is at 26.6 %, 24.4 % inside surfaces where the "
                       "floor is 7.0 %, reading a median 1.4 px short there: the 1/16 regression, as on ETH3D.",
}


def measured(command: list[str], path: Path, *, reuse: bool) -> dict[str, Any]:
    """``hsm_bench command``'s JSON report at ``path``, with the minutes it took and the machine
    it ran on recorded in it; with ``reuse``, the stored report as it is."""
    if not reuse:
        started = time.monotonic()
        if hsm_bench(command) != 0:
            raise SystemExit(1)
        report = json.loads(path.read_text())
        report["minutes"] = (time.monotonic() - started) / 60
        report["machine"] = machine_text()
        path.write_text(json.dumps(report, indent=2) + "\n")
    return json.loads(path.read_text())


def shown(command: list[str]) -> str:
    text = " ".join(shlex.quote(part) for part in ["hsm_bench", *command])
    return text.replace(str(REPO) + "/", "").replace(str(REPO.parent) + "/", "../")


def real_rows(report: dict[str, Any]) -> list[tuple[dict[str, Any], str, float]]:
    """The real rows with their headline metric and target."""
    rows = []
    for row in report["rows"]:
        key = next((key for key in REAL_TARGETS if row["name"].startswith(key)), None)
        if key is not None:
            rows.append((row, *REAL_TARGETS[key]))
    return rows


def real_section(report: dict[str, Any], command: list[str]) -> list[str]:
    """Real images: every method at the defaults, the targets, stage 3 by search range."""
    lines = ["## Real images", "",
             "The shipped weights with `hsm_disparity`'s defaults (256 px, full resolution) on real pairs with "
             "ground truth, never trained on: ../shared/real's Middlebury folder (2005 Reindeer, 2006 Cloth3 and "
             "Wood2, 2014 Teddy) and ETH3D folder (delivery_area_1l, electro_1s, forest_1s), and scikit-image's "
             "Middlebury motorcycle; every pixel with ground truth, a missing prediction counted as wrong, SGBM "
             "searching the same range. Means over each folder's pairs.", "",
             f"Regenerate: `python benchmarks/accuracy_doc.py --reuse` measures these again (runs "
             f"`{shown(command)}`, {report.get('minutes', float('nan')):.0f} min on {report.get('machine', '?')}).",
             "", "| input | method | bad-2 % | bad-4 % | avgerr px |", "|---|---|---|---|---|"]
    for row, _, _ in real_rows(report):
        for method, values in row["cells"]["defaults"].items():
            lines.append(f"| {row['name']} | {method} | {values['bad2']:.1f} | {values['bad4']:.1f} | "
                         f"{values['avgerr']:.2f} |")
    lines += ["", "Targets (stage 3 at the defaults; stage 2 against SGBM in the folder's metric):", "",
              "| target | measured | met | what the miss is made of, and what would close it |", "|---|---|---|---|"]
    for row, metric, target in real_rows(report):
        cell = row["cells"]["defaults"]
        name = row["name"].split(" (")[0].split(",")[0]
        key = next(key for key in REAL_TARGETS if name.startswith(key))
        stage2, sgbm = cell["stage 2"][metric], cell["SGBM2"][metric]
        for stage, goal, value in ((3, f"<= {target:g} %", cell["stage 3"][metric]),
                                   (2, f"<= half of SGBM ({sgbm / 2:.1f} %)", stage2)):
            met = value <= (target if stage == 3 else sgbm / 2)
            lines.append(f"| {name} stage {stage} {METRIC_NAMES[metric]} {goal} | {value:.1f} % | "
                         f"{'yes' if met else 'no'} | {'' if met else CLOSING.get((key, stage), '')} |")
    lines += ["", "Every miss is the weights': they have seen synthetic scenes only. The error analysis behind the "
              "last column is `python benchmarks/subpixel_analysis.py` (`benchmarks/results/subpixel_analysis.md`); "
              "the training recipe towards real images, what each of its parts does to these folders, and why "
              "fine-tunes on this CPU have not closed them are in "
              "[training.md](training.md#training-for-real-images).", ""]
    ranges = [str(value) for value in report["search_ranges"]]
    lines += ["Stage 3 by search range (the folder's metric):", "",
              "| input | metric | " + " | ".join(f"{value} px" for value in ranges) + " |",
              "|---|---|" + "---|" * len(ranges)]
    for row, metric, _ in real_rows(report):
        cells = ["-" if row["cells"][value] is None else f"{row['cells'][value]['stage 3'][metric]:.1f}"
                 for value in ranges]
        lines.append(f"| {row['name']} | {METRIC_NAMES[metric]} | " + " | ".join(cells) + " |")
    return lines + [""]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "real")
    parser.add_argument("--compare", nargs=2, metavar=("JSON", "LABEL"))
    parser.add_argument("--reuse", action="store_true", help="write the synthetic matrix from the existing JSON")
    parser.add_argument("--reuse-real", action="store_true", help="write the real-image rows from the existing JSON")
    args = parser.parse_args()
    folders = [args.real / name for name in ("middlebury", "eth3d")]
    if not args.reuse_real and not all(folder.is_dir() for folder in folders):
        parser.error(f"--real {args.real} must hold middlebury/ and eth3d/ (or pass --reuse-real)")
    real_command = ["accuracy", "--weights", args.weights, "--search-ranges", *REAL_RANGES, "--sizes",
                    *(part for folder in folders for part in ("--dataset", str(folder))), "--json", str(REAL_RESULT)]
    real = measured(real_command, REAL_RESULT, reuse=args.reuse_real)
    command = ["accuracy", "--weights", args.weights, "--search-ranges", *RANGES, "--sizes", *SIZES,
               "--frames", str(args.frames), "--json", str(RESULT), "--figure", str(FIGURE)]
    report = measured(command, RESULT, reuse=args.reuse)
    minutes = report.get("minutes", float("nan"))
    sections = [
        "# Accuracy",
        "",
        *real_section(real, real_command),
        "## Synthetic scenes by search range and image size",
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
        f"Regenerate: `python benchmarks/accuracy_doc.py` (runs `{shown(command)}`, {minutes:.0f} min on "
        f"{report.get('machine', 'the machine the JSON does not name')}).",
        "",
        "![stage-3 bad-4 by search range](accuracy_matrix.png)",
        "",
        "### Targets",
        "",
        accuracy.format_targets(report),
        "",
        "### Tables",
        "",
        accuracy.format_matrix_report(report).rsplit("\n\n| target", 1)[0],
    ]
    if args.compare:
        path, label = args.compare
        sections += ["", f"### For comparison: {label}", "", f"From `{Path(path).name}`.", "",
                     accuracy.format_matrix(json.loads(Path(path).read_text()))]
    sections += ["", "Earlier weights trained at 128 px only, and how they were chosen: "
                 "[research/weights_128px.md](research/weights_128px.md).", ""]
    DOC.write_text("\n".join(sections))
    print(f"wrote {DOC.relative_to(REPO)}, {FIGURE.relative_to(REPO)}, {RESULT.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
