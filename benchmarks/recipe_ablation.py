"""Short fine-tunes of the shipped weights, one recipe change at a time, scored on real pairs:
what each part of scripts/train_real.sh's recipe does to real-image accuracy in its first steps.

    .venv/bin/python benchmarks/recipe_ablation.py [--steps 20] [--real ../shared/real]
        [--work out/recipe_ablation] [--out benchmarks/results/recipe_ablation.md]

Each row is one ``hsm_train`` run from the shipped weights (16 rendered 512x384 scenes, batch 2,
384x256 crops, ranges 128-256 px, lr 1e-4 unless the row says otherwise) validated at 256 px on
motorcycle and the real Middlebury and ETH3D folders; the first row is the shipped weights.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_training_state
from hsm_ros.inference.precision import machine_text

REPO = Path(__file__).resolve().parents[1]
#: (row, mesh share of the pool, extra hsm_train arguments)
RECIPES = (
    ("recipe (mesh world half, camera model, batch norm frozen)", "0.5", []),
    ("without the camera model (--no-sensor)", "0.5", ["--no-sensor"]),
    ("planar world only (--render-mesh-share 0)", "0", []),
    ("learning rate 1e-5", "0.5", ["--learning-rate", "1e-5"]),
    ("batch norm trained (--batch-norm train)", "0.5", ["--batch-norm", "train"]),
    # The statistics alone: at this rate the weights stay as they were, the running statistics move.
    ("batch norm trained, weights held (lr 1e-12)", "0.5", ["--batch-norm", "train", "--learning-rate", "1e-12"]),
)
#: Validation label (the folder's name) -> the metrics shown.
COLUMNS = (("motorcycle", "bad4"), ("middlebury", "bad4"), ("eth3d", "bad2"), ("eth3d", "bad4"))


def scores(entries: dict) -> dict[str, dict[str, float]]:
    """``{folder name: {metric: value}}`` of one validation's stage 3 at 256 px."""
    return {Path(label.replace("skimage:", "")).name: entry["results"]["256"]["3"]["all"]
            for label, entry in entries.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "real")
    parser.add_argument("--work", type=Path, default=REPO / "out" / "recipe_ablation")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "recipe_ablation.md")
    args = parser.parse_args()
    folders = [args.real / name for name in ("middlebury", "eth3d")]
    if args.steps < 1 or not all(folder.is_dir() for folder in folders):
        parser.error(f"need --steps >= 1 and --real holding middlebury/ and eth3d/, got {args.steps}, {args.real}")
    validation = ["--validation-dataset", "skimage:motorcycle",
                  *(part for folder in folders for part in ("--validation-dataset", str(folder)))]
    started = time.monotonic()
    rows = []
    for index, (label, mesh_share, extra) in enumerate(RECIPES):
        run = args.work / f"run_{index}"
        command = [sys.executable, "-m", "hsm_ros.cli.train", "--out", str(run),
                   "--pool", str(args.work / f"pool_mesh_{mesh_share}"), "--render", "16", "--render-size", "512x384",
                   "--render-mesh-share", mesh_share, "--init-weights", str(DEFAULT_WEIGHTS),
                   "--iterations", str(args.steps), "--batch-size", "2", "--crop", "384x256",
                   "--search-ranges", "128", "192", "256", "--validation-ranges", "256", "--learning-rate", "1e-4",
                   "--validate-every", str(args.steps), *validation, *extra]
        if (run / "last.pt").exists():
            subprocess.run(["rm", "-r", str(run)], check=True)
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stderr[-3000:], file=sys.stderr)
            return 1
        _, entries = load_training_state(run / "last.pt")["history"]["dataset_validation"][-1]
        rows.append((label, scores(entries)))
        print(label, json.dumps({name: round(values["bad4"], 2) for name, values in rows[-1][1].items()}), flush=True)
    shipped = subprocess.run([sys.executable, "-c", (
        "import json, sys; from hsm_ros.bench.accuracy import motorcycle, score; from hsm_ros.datasets import "
        "open_dataset; from hsm_ros.inference.matcher import StereoMatcher; m = StereoMatcher(max_disparity=256); "
        "out = {'motorcycle': score([motorcycle()], m, benchmark='middlebury', sgbm=False)['stage 3']}; "
        "out.update({p.split('/')[-1]: score(list(open_dataset(p).frames()), m, sgbm=False)['stage 3'] "
        "for p in sys.argv[1:]}); print(json.dumps(out))"), *map(str, folders)],
        capture_output=True, text=True, check=True)
    rows.insert(0, ("shipped weights", json.loads(shipped.stdout.strip().splitlines()[-1])))
    head = " | ".join(f"{name} {metric.replace('bad', 'bad-')} %" for name, metric in COLUMNS)
    lines = ["# Recipe ablation: short fine-tunes scored on real pairs", "",
             f"`python benchmarks/recipe_ablation.py --steps {args.steps}` ({(time.monotonic() - started) / 60:.0f} min "
             f"on {machine_text()}): "
             f"{args.steps} steps of batch 2 from the shipped weights per row, stage 3 at 256 px, every pixel "
             "with ground truth (means over each folder's pairs). One run per row, one seed: "
             "how much another seed moves a row is not measured here.", "",
             f"| run | {head} |", "|---|" + "---|" * len(COLUMNS)]
    for label, values in rows:
        lines.append(f"| {label} | " + " | ".join(f"{values[name][metric]:.2f}" for name, metric in COLUMNS) + " |")
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
