"""Fine-tune the shipped weights on a rig unlike the training scenes, and on KITTI- and
Middlebury-layout fixtures written from synthetic frames; score held-out frames of each with
``hsm_eval`` before and after. Writes ``benchmarks/results/finetune_<experiment>.json``.

    nice -n 19 .venv/bin/python benchmarks/finetune_rig.py --work /tmp/finetune --experiment rig

Every step is a command a user would type (``hsm_make_bag``, ``hsm_train``, ``hsm_eval``), run
as a subprocess and recorded with its wall time; the fixtures come from :mod:`hsm_ros.datasets.synthetic`
(never the Motorcycle pair).
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hsm_ros.datasets.frame import Frame
from hsm_ros.datasets.synthetic import drive, layered_scene
from hsm_ros.datasets.write import write_kitti, write_middlebury2014

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SHIPPED = REPO / "hsm_ros" / "weights" / "hsm_ros_default.pt"
RESULTS = REPO / "benchmarks" / "results"


def run(command: list[str], log: list[dict[str, Any]]) -> float:
    """Run ``command`` (its output to the terminal), record it and its wall time; seconds."""
    printable = shlex.join(command).replace(str(BIN) + "/", "")
    print(f"$ {printable}", flush=True)
    started = time.monotonic()
    subprocess.run(command, check=True)
    seconds = time.monotonic() - started
    log.append({"command": printable, "wall_s": round(seconds, 1)})
    return seconds


def stage3(report_dir: Path) -> dict[str, float]:
    report = json.loads((report_dir / "report.json").read_text())
    return report["methods"]["stage 3"]["all"]


def rig_data(work: Path, log: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """Bags of a wide-baseline, noisy rig (f 400 px, baseline 1 m, noise 8 grey levels, against
    the default 512 px, 0.54 m, 1): 4 x 5 frames to train on, 2 x 4 held out."""
    rig = ["--size", "640x384", "--max-disparity", "192", "--focal-length", "400", "--baseline", "1.0",
           "--noise", "8", "--fps", "2"]
    train, held = [], []
    for seed, frames, names in [(seed, 5, train) for seed in (101, 102, 103, 104)] + \
                                [(seed, 4, held) for seed in (201, 202)]:
        out = work / "bags" / f"rig_{seed}"
        if not out.exists():
            run([str(BIN / "hsm_make_bag"), str(out), "--frames", str(frames), "--seed", str(seed), *rig], log)
        names.append(str(out))
    return train, held


def _kitti_frames(seeds: tuple[int, ...], frames: int) -> list[Frame]:
    return [frame for seed in seeds for frame in drive(width=1242, height=375, max_disparity=192, frames=frames,
                                                        fps=2, seed=seed, noise=2.0, focal_length=721.0,
                                                        baseline=0.54)]


def kitti_data(work: Path, log: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """KITTI 2015 layout, 1242x375, f 721 px, baseline 0.54 m; 20 % of the pixels keep their
    ground truth (LiDAR-like): 16 frames to train on, 6 held out."""
    train, held = work / "kitti_train", work / "kitti_held_out"
    started = time.monotonic()
    if not train.exists():
        write_kitti(_kitti_frames((301, 302, 303, 304), 4), train, keep=0.2, seed=1)
        write_kitti(_kitti_frames((401, 402), 3), held, keep=0.2, seed=2)
    log.append({"command": "write_kitti(drive(1242x375, f 721, baseline 0.54, noise 2), keep=0.2)",
                "wall_s": round(time.monotonic() - started, 1)})
    return [str(train)], [str(held)]


def _middlebury_frames(seeds: tuple[int, ...]) -> list[Frame]:
    frames = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        scene = layered_scene(rng=rng, focal_length=700.0, baseline=0.16, max_disparity=160)
        frame = scene.render(width=640, height=480, focal_length=700.0, baseline=0.16, noise=3.0, seed=seed)
        frames.append(Frame(**{**frame.__dict__, "name": f"scene{seed}"}))
    return frames


def middlebury_data(work: Path, log: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """Middlebury 2014 layout, 640x480 layered scenes (disparities up to ~150 px, ndisp 160,
    occlusion masks): 12 scenes to train on, 4 held out."""
    train, held = work / "middlebury_train", work / "middlebury_held_out"
    started = time.monotonic()
    if not train.exists():
        write_middlebury2014(_middlebury_frames(tuple(range(501, 513))), train, ndisp=160)
        write_middlebury2014(_middlebury_frames((601, 602, 603, 604)), held, ndisp=160)
    log.append({"command": "write_middlebury2014(layered_scene(640x480, f 700, baseline 0.16, noise 3))",
                "wall_s": round(time.monotonic() - started, 1)})
    return [str(train)], [str(held)]


EXPERIMENTS = {
    # name: (data, search range, crops, headline metrics)
    "rig": (rig_data, 192, ["512x256"], ("bad4", "D1")),
    "kitti": (kitti_data, 192, ["512x256", "640x384"], ("D1-all", "Out-3")),
    "middlebury": (middlebury_data, 192, ["512x256"], ("bad4", "bad2")),
}


def experiment(name: str, *, work: Path, steps: int, batch_size: int, learning_rate: float) -> dict[str, Any]:
    make_data, search_range, crops, metrics = EXPERIMENTS[name]
    work = work / name
    work.mkdir(parents=True, exist_ok=True)
    log: list[dict[str, Any]] = []
    train, held = make_data(work, log)

    def score(weights: Path, out: Path) -> dict[str, float]:
        per_set = []
        for number, path in enumerate(held):
            report = out / f"set{number}"
            run([str(BIN / "hsm_eval"), path, "--max-disparity", str(search_range), "--out", str(report), "--overwrite",
                 "--weights", str(weights)], log)
            per_set.append(stage3(report))
        return {key: float(np.mean([scores[key] for scores in per_set])) for key in per_set[0]}

    before = score(SHIPPED, work / "eval_before")
    run_dir, exported = work / "run", work / "finetuned.pt"
    datasets = [argument for path in train for argument in ("--dataset", path)]
    validation = [argument for path in held for argument in ("--validation-dataset", path)]
    train_s = run([str(BIN / "hsm_train"), "--out", str(run_dir), *datasets, *validation,
                   "--init-weights", str(SHIPPED), "--iterations", str(steps), "--batch-size", str(batch_size),
                   "--crop", *crops, "--search-ranges", str(search_range), "--validation-ranges", str(search_range),
                   "--learning-rate", str(learning_rate), "--validate-every", str(max(1, steps // 2)),
                   "--batch-norm", "train"], log)
    run([str(BIN / "hsm_train"), "--out", str(run_dir), "--export-weights", str(exported), *datasets,
         "--recalibrate-batch-norm", "25", "--batch-size", "4", "--crop", crops[0], "--search-ranges",
         str(search_range), "--validated-ranges", str(search_range)], log)
    after = score(exported, work / "eval_after")
    history = torch.load(run_dir / "last.pt", weights_only=True)["training_state"]["history"]["dataset_validation"]
    return {"experiment": name, "train": train, "held_out": held, "search_range": search_range, "crops": crops,
            "steps": steps, "batch_size": batch_size, "learning_rate": learning_rate,
            "training_wall_s": round(train_s, 1), "before": before, "after": after, "headline": list(metrics),
            "validation_history": history, "commands": log, "machine": platform.platform(),
            "cpu_threads": torch.get_num_threads()}


def report() -> str:
    """``finetune_rig.md``: the before / after table of every experiment with a result file."""
    lines = ["# Fine-tuning the shipped weights on other rigs and layouts", "",
             "Written by `benchmarks/finetune_rig.py`; stage 3, held-out frames, scored by `hsm_eval` at the "
             "search range shown (mean over the held-out sets). Wall times on a 2-core AMD EPYC shared with "
             "another job (bf16 autocast).", "",
             "| experiment | metric | shipped | fine-tuned | steps | batch | crops | training wall s |",
             "|---|---|---|---|---|---|---|---|"]
    commands = []
    for name in EXPERIMENTS:
        path = RESULTS / f"finetune_{name}.json"
        if not path.is_file():
            continue
        result = json.loads(path.read_text())
        for metric in result["headline"]:
            lines.append(f"| {name} at {result['search_range']} px | {metric} % | {result['before'][metric]:.2f} | "
                         f"{result['after'][metric]:.2f} | {result['steps']} | {result['batch_size']} | "
                         f"{' '.join(result['crops'])} | {result['training_wall_s']:.0f} |")
        commands += ["", f"## {name}", "", "```bash", *(f"{entry['command']}   # {entry['wall_s']} s"
                                                      for entry in result["commands"]), "```"]
    return "\n".join(lines + commands) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, help="directory for data, runs and reports")
    parser.add_argument("--experiment", choices=[*EXPERIMENTS, "all"], default="all")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--learning-rate", type=float, default=1e-4)
    parser.add_argument("--report", action="store_true", help="only write finetune_rig.md from the result files")
    args = parser.parse_args()
    if args.report:
        (RESULTS / "finetune_rig.md").write_text(report())
        return 0
    if args.work is None:
        parser.error("--work is required to run experiments")
    for name in EXPERIMENTS if args.experiment == "all" else [args.experiment]:
        result = experiment(name, work=args.work, steps=args.steps, batch_size=args.batch_size,
                            learning_rate=args.learning_rate)
        path = RESULTS / f"finetune_{name}.json"
        path.write_text(json.dumps(result, indent=1) + "\n")
        print(f"{name}: before {result['before']}\n{name}: after {result['after']}\nwrote {path}")
    (RESULTS / "finetune_rig.md").write_text(report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
