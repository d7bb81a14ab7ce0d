"""Before/after table of ``hsm_train --adapt`` (self-supervised fine-tuning from the shipped weights).

    .venv/bin/python benchmarks/adaptation_table.py [--steps 200] [--frames 16] [--real ../shared/real]
        [--ceiling-learning-rate 1e-4] [--work out/adaptation] [--out benchmarks/results/adaptation.md] [--reuse]

(a) Synthetic shift: an ``hsm_make_bag`` drive (640x384) given a camera look unlike the training
world (gamma 1.5, the right view 25 % darker than the left, vignetting, blur, noise, JPEG);
adapted on its first half, scored on the second half with ground truth (and on that half as
rendered, without the look: what the look costs the shipped weights). Beside it, two measures of
what the photometric loss can teach there: the ceiling, the same 200 steps supervised with the
adapted half's own ground truth (``hsm_train --dataset``), and the loss's witness, whether the
ground truth explains the views better than the shipped answer where that answer is wrong, and
where a free disparity map started from the shipped answer goes when it minimises the loss
itself. (b) Real: adapted on the
left/right images of the real ETH3D and Middlebury folders (ground truth unused: test-time
adaptation; ``--validation-split`` holds one pair of each out for the photometric score), scored
with their ground truth on all their pairs. Motorcycle before/after beside both: the distillation
towards the shipped weights should keep it within a point. Stages 1-3 at 256 px, every pixel with
ground truth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from hsm_ros.bench.accuracy import motorcycle, score
from hsm_ros.cli.train import main as hsm_train
from hsm_ros.datasets import Frame, open_dataset
from hsm_ros.datasets.synthetic_bag import make_bag
from hsm_ros.evaluation.report import SCORERS
from hsm_ros.inference.checkpoint import DEFAULT_WEIGHTS, load_checkpoint
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.inference.precision import machine_report
from hsm_ros.training.augment import sensor_effects
from hsm_ros.training.config import Augmentation
from hsm_ros.training.photometric import SelfSupervisedLoss, photometric_loss, smoothness_loss, unit_view

REPO = Path(__file__).resolve().parents[1]
RANGE = 256
#: The shifted camera: every effect of the camera model on, stronger than training draws them.
LOOK = Augmentation(white_balance=(0.9, 1.1), blur=(1.0, 1.0, 1.4), vignetting=(1.0, 0.35, 0.45),
                    noise=(1.0, 5.0, 7.0), jpeg=(1.0, 35.0, 45.0))
GAMMA, RIGHT_EXPOSURE = 1.5, 0.75
#: The supervised ceiling's default learning rate: ``hsm_train``'s fine-tuning rate (docs/training.md).
CEILING_LEARNING_RATE = 1e-4
#: The free disparity map's descent on the photometric loss: Adam steps and rate (pixels).
FREE_MAP_STEPS, FREE_MAP_RATE = 300, 0.05


def camera_look(image: np.ndarray, rng: np.random.Generator, *, exposure: float) -> np.ndarray:
    """uint8 RGB through the shifted camera: gamma, ``exposure`` gain, then :data:`LOOK`'s effects."""
    values = 255.0 * (image.astype(np.float32) / 255.0) ** GAMMA * exposure
    return np.rint(sensor_effects(values, rng, LOOK)).astype(np.uint8)


def write_folder(frames: list[Frame], root: Path, *, ground_truth: bool) -> None:
    """``root/left``, ``root/right`` PNGs (and ``root/disparity`` .npy with ``ground_truth``)."""
    for folder in ("left", "right", *(("disparity",) if ground_truth else ())):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for frame in frames:
        for folder, view in (("left", frame.left), ("right", frame.right)):
            cv2.imwrite(str(root / folder / f"{frame.name}.png"), np.ascontiguousarray(view[:, :, ::-1]))
        if ground_truth:
            np.save(root / "disparity" / f"{frame.name}.npy", frame.ground_truth)


def shifted_sets(work: Path, *, frames: int) -> tuple[Path, Path, list[Frame]]:
    """The shifted drive's first half as unlabeled pairs (and, apart, with its ground truth for
    the supervised ceiling: ``shift_labelled``) and second half with ground truth, and the second
    half as rendered (before the camera look)."""
    bag = make_bag(work / "drive", frames=frames, width=640, height=384, max_disparity=192, seed=7,
                   overwrite=True, progress=False)
    rng = np.random.default_rng(7)
    rendered = list(open_dataset(bag).frames())
    shifted = [Frame(name=f"{index:03d}", left=camera_look(frame.left, rng, exposure=1.0),
                     right=camera_look(frame.right, rng, exposure=RIGHT_EXPOSURE), ground_truth=frame.ground_truth)
               for index, frame in enumerate(rendered)]
    half = len(shifted) // 2
    write_folder(shifted[:half], work / "shift_adapt", ground_truth=False)
    write_folder(shifted[:half], work / "shift_labelled", ground_truth=True)
    write_folder(shifted[half:], work / "shift_test", ground_truth=True)
    return work / "shift_adapt", work / "shift_test", rendered[half:]


def trained(run: Path, weights: Path, arguments: list[str], *, steps: int, reuse: bool) -> float:
    """``hsm_train --out run`` with ``arguments`` (``steps`` iterations), exported to ``weights``
    (with ``reuse``, weights of that many steps already there are scored as they are); returns
    the seconds per step."""
    if not (reuse and weights.is_file() and load_checkpoint(weights)[1]["iterations"] == steps):
        arguments = ["--out", str(run), *arguments, "--iterations", str(steps), "--validate-every", str(steps),
                     "--validation-ranges", str(RANGE)]
        if hsm_train(arguments) != 0 or hsm_train(["--out", str(run), "--export-weights", str(weights)]) != 0:
            raise SystemExit(f"hsm_train failed for {run}")
    metadata = load_checkpoint(weights)[1]
    return metadata["training_seconds"] / metadata["iterations"]


def adapt(run: Path, paths: list[Path], *, steps: int, weights: Path, reuse: bool) -> float:
    """``hsm_train --adapt paths`` from the shipped weights at its defaults (:func:`trained`)."""
    return trained(run, weights, ["--adapt", *map(str, paths)], steps=steps, reuse=reuse)


def supervised(run: Path, folder: Path, *, steps: int, learning_rate: float, weights: Path, reuse: bool) -> float:
    """The ceiling: ``hsm_train --dataset folder`` from the shipped weights with the adapt run's
    batch, crops, range and frozen batch norm, at ``learning_rate`` (:func:`trained`)."""
    return trained(run, weights, ["--dataset", str(folder), "--init-weights", str(DEFAULT_WEIGHTS),
                                  "--batch-size", "2", "--crop", "640x384", "--search-ranges", str(RANGE),
                                  "--learning-rate", str(learning_rate), "--batch-norm", "frozen",
                                  "--validation-split", "0"], steps=steps, reuse=reuse)


def photometric_witness(frames: list[Frame]) -> tuple[float, float, float]:
    """What the adapt loss says on ``frames``: the share (%) of the shipped stage 3's wrong pixels
    (more than 4 px off, counted by the loss at both disparities) where the ground truth has the
    lower per-pixel photometric error; and bad-4 (%) of a free disparity map, started from the
    shipped answer, before and after :data:`FREE_MAP_STEPS` Adam steps on the photometric loss
    plus the default smoothness (what the loss would make of that answer with unlimited capacity)."""
    matcher = StereoMatcher(weights=DEFAULT_WEIGHTS, max_disparity=RANGE)
    smoothness = SelfSupervisedLoss().smoothness
    truth_lower, before, after = [], [], []
    for frame in frames:
        *_, final = matcher.stages(frame.left, frame.right, channel_order="rgb")
        left, right = unit_view(frame.left), unit_view(frame.right)
        answer = np.where(np.isfinite(final.disparity), final.disparity, 0.0)
        truth = np.where(np.isfinite(frame.ground_truth), frame.ground_truth, 0.0)
        at_answer, at_truth = (photometric_loss(left, right, torch.from_numpy(map_)[None].float(), automask=False)
                               for map_ in (answer, truth))
        counted = (at_answer.mask & at_truth.mask)[0, 0].numpy()
        wrong = counted & np.isfinite(frame.ground_truth) & (np.abs(answer - frame.ground_truth) > 4)
        truth_lower.append(float((at_truth.error[0, 0].numpy() < at_answer.error[0, 0].numpy())[wrong].mean()))
        disparity = torch.tensor(answer[None], dtype=torch.float32, requires_grad=True)
        optimiser = torch.optim.Adam([disparity], lr=FREE_MAP_RATE)
        for _ in range(FREE_MAP_STEPS):
            loss = photometric_loss(left, right, disparity).loss + smoothness * smoothness_loss(disparity, left)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        for scores, map_ in ((before, final.disparity), (after, disparity.detach()[0].numpy())):
            scores.append(SCORERS["generic"].score(map_, frame, None)["bad4"])
    return 100 * float(np.mean(truth_lower)), float(np.mean(before)), float(np.mean(after))


def stage_scores(weights: Path, frames: list[Frame], *, benchmark: str) -> dict[str, dict[str, float]]:
    """Stages 1-3 of ``weights`` at :data:`RANGE` px over ``frames``."""
    return score(frames, StereoMatcher(weights=weights, max_disparity=RANGE), benchmark=benchmark, sgbm=False)


def table_rows(label: str, frames: list[Frame], *, benchmark: str, metrics: tuple[str, ...],
               after: Path, ceiling: Path | None = None) -> list[str]:
    """One row per stage and metric: the shipped weights, ``after`` and the supervised
    ``ceiling`` (blank without one)."""
    runs = [stage_scores(weights, frames, benchmark=benchmark) for weights in (DEFAULT_WEIGHTS, after)]
    tail = stage_scores(ceiling, frames, benchmark=benchmark) if ceiling is not None else None
    return [f"| {label} | {stage} | {metric.replace('bad', 'bad-')} | {runs[0][stage][metric]:.2f} | "
            f"{runs[1][stage][metric]:.2f} | {f'{tail[stage][metric]:.2f}' if tail is not None else ''} |"
            for stage in ("stage 1", "stage 2", "stage 3") for metric in metrics]


def report(args: argparse.Namespace, *, step_s: dict[str, float], rows: list[str], witness: list[str]) -> list[str]:
    """The Markdown lines of the results: the command and machine, the before/after table, the
    supervised ceiling's recipe and the photometric witness."""
    machine = machine_report()
    ceiling_option = ("" if args.ceiling_learning_rate == CEILING_LEARNING_RATE
                      else f" --ceiling-learning-rate {args.ceiling_learning_rate:g}")
    return ["# Self-supervised adaptation (hsm_train --adapt) before and after", "",
            f"`python benchmarks/adaptation_table.py --steps {args.steps} --frames {args.frames}{ceiling_option}` on "
            f"{machine['processor']}, {machine['cpus']} CPUs, flags {' '.join(machine['cpu_flags']) or 'none notable'}, "
            f"{machine['platform']}. {args.steps} steps of `hsm_train --adapt` from the shipped weights per run with "
            f"its defaults (batch 2, 640x384 crops, {RANGE} px, lr 1e-5, batch norm frozen, exposure-matched SSIM + "
            f"L1 with automask and occlusion mask, smoothness 1e-3, distillation 1 below 0.25 nats); "
            f"{step_s['shift']:.1f} s a step in the shift run ({args.steps * step_s['shift'] / 60:.0f} min), "
            f"{step_s['real']:.1f} s in the real run ({args.steps * step_s['real'] / 60:.0f} min). Scores at "
            f"{RANGE} px, every pixel with ground truth, %; one seed.", "",
            "| set | stage | metric | shipped | adapted | supervised ceiling |", "|---|---|---|---|---|---|", *rows,
            "", f"Supervised ceiling: the same {args.steps} steps, batch, crops, range and frozen batch norm with "
            f"the adapted half's own ground truth (`hsm_train --dataset`, lr {args.ceiling_learning_rate:g}; "
            f"{step_s['ceiling']:.1f} s a step).", "",
            "What the photometric loss witnesses on the shipped weights' stage-3 answer: where that answer is "
            "more than 4 px off (and both it and the truth are counted by the loss), the share of pixels whose "
            "truth has the lower SSIM + L1 error; and stage-3 bad-4 of a free disparity map started from the "
            f"shipped answer before and after {FREE_MAP_STEPS} Adam steps (rate {FREE_MAP_RATE} px) on the "
            "adapt loss's photometric and smoothness terms.", "",
            "| set | truth explains the views better, % of wrong pixels | bad-4 shipped | bad-4 at the loss's "
            "optimum |", "|---|---|---|---|", *witness]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200, help="adapt steps per stage (default 200)")
    parser.add_argument("--frames", type=int, default=16, help="frames of the shifted drive, half adapted on")
    parser.add_argument("--ceiling-learning-rate", type=float, default=CEILING_LEARNING_RATE,
                        help=f"the supervised ceiling's learning rate (default {CEILING_LEARNING_RATE:g})")
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "real")
    parser.add_argument("--work", type=Path, default=REPO / "out" / "adaptation")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "adaptation.md")
    parser.add_argument("--reuse", action="store_true",
                        help="score the adapted weights already in --work (of --steps steps) instead of adapting again")
    args = parser.parse_args()
    real = [args.real / name for name in ("eth3d", "middlebury")]
    if args.steps < 1 or args.frames < 4 or not args.ceiling_learning_rate > 0 or not all(folder.is_dir() for folder in real):
        parser.error(f"need --steps >= 1, --frames >= 4, --ceiling-learning-rate > 0 and --real holding eth3d/ "
                     f"and middlebury/, got {args.steps}, {args.frames}, {args.ceiling_learning_rate}, {args.real}")
    adapt_folder, test_folder, unshifted = shifted_sets(args.work, frames=args.frames)
    shift_weights, real_weights = args.work / "shift.pt", args.work / "real.pt"
    ceiling = args.work / f"shift_supervised_lr{args.ceiling_learning_rate:g}.pt"
    step_s = {"shift": adapt(args.work / "run_shift", [adapt_folder], steps=args.steps, weights=shift_weights,
                             reuse=args.reuse),
              "real": adapt(args.work / "run_real", real, steps=args.steps, weights=real_weights, reuse=args.reuse)}
    step_s["ceiling"] = supervised(args.work / ceiling.stem.replace("shift", "run_shift"), args.work / "shift_labelled",
                                   steps=args.steps, learning_rate=args.ceiling_learning_rate, weights=ceiling,
                                   reuse=args.reuse)
    yardstick = [motorcycle()]
    shifted = list(open_dataset(test_folder).frames())
    rows = [*table_rows("synthetic shift, held-out half", shifted, benchmark="generic", metrics=("bad4",),
                        after=shift_weights, ceiling=ceiling),
            *table_rows("same half without the camera look", unshifted, benchmark="generic", metrics=("bad4",),
                        after=shift_weights, ceiling=ceiling),
            *table_rows("motorcycle (shift run)", yardstick, benchmark="middlebury", metrics=("bad4",),
                        after=shift_weights, ceiling=ceiling)]
    for folder, metrics in zip(real, (("bad2", "bad4"), ("bad4",))):
        rows += table_rows(f"{folder.name} (test-time)", list(open_dataset(folder).frames()), benchmark="generic",
                           metrics=metrics, after=real_weights)
    rows += table_rows("motorcycle (real run)", yardstick, benchmark="middlebury", metrics=("bad4",),
                       after=real_weights)
    witness = [f"| {label} | {lower:.1f} | {before:.2f} | {after:.2f} |" for label, (lower, before, after) in
               (("synthetic shift, held-out half", photometric_witness(shifted)),
                ("same half without the camera look", photometric_witness(unshifted)))]
    lines = report(args, step_s=step_s, rows=rows, witness=witness)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
