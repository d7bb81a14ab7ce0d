"""The training program: run the next leg of scripts/train_program.toml, score it on the real
folders at the defaults, and record it in the ledger (benchmarks/results/training_ledger.json and
.md), whether it wins or not.

    python scripts/train_program.py [--work out/program] [--minutes M] [--leg NAME]
    python scripts/train_program.py --report      # the ledger's .md again from its .json
    python scripts/train_program.py --rescore LEG # judge a recorded leg's runs again, no training

A leg runs from the best committed state (the shipped weights); its runs train side by side, the
cores shared out, for the leg's minutes, then stop cleanly (hsm_train saves on SIGTERM). Running
the script again with the work folder in place resumes the leg's runs from their last.pt; on a
fresh machine, a leg without a ledger entry starts again. Every run validates on
../shared/real/middlebury, ../shared/real/eth3d and motorcycle at 256 px every 100 steps; the
snapshot that is best against the start on its worst folder is a candidate, and so is the soup
(mean) of the snapshots of the run's later half, each also pulled back towards the start (WiSE-FT
shares). Every candidate and the start are
then scored by `hsm_eval FOLDER --max-disparity 256 --precision fp32` (the default range; fp32 so
that ledger rows compare across CPUs). A candidate better than the start on every folder at stage
3 is written to WORK/LEG/best.pt with the commands that ship it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PROGRAM = ROOT / "scripts" / "train_program.toml"
LEDGER = ROOT / "benchmarks" / "results" / "training_ledger.json"
SHIPPED = ROOT / "hsm_ros" / "weights" / "hsm_ros_default.pt"
#: The folders every leg is scored on and the stage-3 metric each is judged by (the issue's targets).
FOLDERS = {"eth3d": ("real/eth3d", "bad2"), "middlebury": ("real/middlebury", "bad4"),
           "motorcycle": ("skimage:motorcycle", "bad4")}
SCORE_RANGE = 256
#: What a leg's table prints per stage and folder.
METRICS = ("bad1", "bad2", "bad4", "avgerr")


def shared_folder() -> Path:
    return Path(os.environ.get("HSM_SHARED", ROOT.parent / "shared"))


def folder_path(folder: str) -> str:
    where = FOLDERS[folder][0]
    return where if where.startswith("skimage:") else str(shared_folder() / where)


def load_ledger(path: Path) -> list[dict[str, Any]]:
    return json.loads(path.read_text()) if path.is_file() else []


def score(weights: Path, out: Path) -> dict[str, dict[str, dict[str, float]]]:
    """``{folder: {"stage K": {metric: value}}}`` of ``weights`` by hsm_eval at the default range."""
    scores = {}
    for folder in FOLDERS:
        report = out / folder
        subprocess.run([sys.executable, "-m", "hsm_ros.cli.evaluate", folder_path(folder), "--weights", str(weights),
                        "--max-disparity", str(SCORE_RANGE), "--precision", "fp32", "--out", str(report), "--overwrite"],
                       check=True, stdout=subprocess.DEVNULL)
        methods = json.loads((report / "report.json").read_text())["methods"]
        scores[folder] = {stage: {metric: round(float(values["all"][metric]), 3) for metric in METRICS}
                          for stage, values in methods.items() if stage.startswith("stage")}
    return scores


def headline(scores: dict[str, dict[str, dict[str, float]]]) -> dict[str, float]:
    """Stage 3's judging metric per folder."""
    return {folder: scores[folder]["stage 3"][metric] for folder, (_, metric) in FOLDERS.items()}


def worst_ratio(values: dict[str, float], start: dict[str, float]) -> float:
    """The largest ratio of a folder's value to the start's: below 1 = better on every folder."""
    return max(values[folder] / start[folder] for folder in FOLDERS)


def expand(arguments: list[str], *, run_folder: Path) -> list[str]:
    """The TOML's placeholders filled in: {real_train}, {real_unlabeled} and {run_folder} (the
    run's own folder, e.g. for a pool it renders)."""
    shared = shared_folder()
    return [argument.format(real_train=shared / "real-train", real_unlabeled=shared / "real-unlabeled",
                            run_folder=run_folder) for argument in arguments]


def validation_arguments() -> list[str]:
    return [option for folder in FOLDERS for option in ("--validation-dataset", folder_path(folder))]


def run_command(run: dict[str, Any], defaults: dict[str, Any], *, out: Path, init: Path) -> list[str]:
    return [sys.executable, "-m", "hsm_ros.cli.train", "--out", str(out), "--init-weights", str(init),
            *expand(defaults["args"], run_folder=out.parent), *expand(run["args"], run_folder=out.parent),
            *validation_arguments()]


def train_side_by_side(leg: dict[str, Any], defaults: dict[str, Any], *, work: Path, init: Path,
                       minutes: float) -> dict[str, int]:
    """Every run of ``leg`` at once, ``os.cpu_count() // runs`` threads each, stopped by SIGTERM
    after ``minutes``; returns the threads each had."""
    runs = leg["run"]
    threads = max(1, (os.cpu_count() or 1) // len(runs))
    environment = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    processes = {}
    for run in runs:
        folder = work / run["name"]
        folder.mkdir(parents=True, exist_ok=True)
        log = open(folder / "train.log", "a")
        processes[run["name"]] = (subprocess.Popen(run_command(run, defaults, out=folder / "run", init=init),
                                                   stdout=log, stderr=subprocess.STDOUT, env=environment), log)
        print(f"{run['name']}: training, {threads} threads, log {folder / 'train.log'}")
    deadline = time.monotonic() + minutes * 60
    try:
        while any(process.poll() is None for process, _ in processes.values()):
            if time.monotonic() > deadline:
                for process, _ in processes.values():
                    if process.poll() is None:
                        process.send_signal(signal.SIGTERM)
                break
            time.sleep(5)
        for name, (process, log) in processes.items():
            status = process.wait()
            log.close()
            print(f"{name}: hsm_train ended with status {status}")
            if status != 0 and not (work / name / "run" / "last.pt").is_file():
                tail = (work / name / "train.log").read_text(errors="replace")[-2000:]
                raise SystemExit(f"train_program: {name} failed before its first checkpoint (status {status}):\n{tail}")
    except KeyboardInterrupt:
        for process, _ in processes.values():
            process.send_signal(signal.SIGTERM)
        for process, _ in processes.values():
            process.wait()
        raise
    return dict.fromkeys(processes, threads)


def run_history(run_folder: Path) -> dict[str, Any]:
    from hsm_ros.inference.checkpoint import load_resumable

    _, _, state = load_resumable(run_folder / "last.pt")
    return {"step": state["step"], "seconds": state["seconds"], "history": state["history"]}


def snapshot_table(history: dict[str, Any]) -> list[dict[str, Any]]:
    """Per validation: the step and each folder's stage-3 judging metric at the scoring range."""
    labels = {folder_path(folder): folder for folder in FOLDERS}
    rows = []
    for step, datasets in history.get("dataset_validation", []):
        row: dict[str, Any] = {"step": step}
        for label, entry in datasets.items():
            if label in labels:
                folder = labels[label]
                row[folder] = round(entry["results"][str(SCORE_RANGE)]["3"]["all"][FOLDERS[folder][1]], 3)
        if all(folder in row for folder in FOLDERS):
            rows.append(row)
    return rows


def candidates(leg: dict[str, Any], defaults: dict[str, Any], *, work: Path, init: Path,
               start: dict[str, float], known: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run, scored, each with its blends towards ``init``: the snapshot best against
    ``start`` on its worst folder, and the soup (mean) of the snapshots of the run's later half.
    A candidate in ``known`` (by name, from the same weights file) keeps its scores."""
    from hsm_ros.training.blend import blend_checkpoints, soup_checkpoints

    found = []
    for run in leg["run"]:
        run_folder = work / run["name"] / "run"
        rows = snapshot_table(run_history(run_folder)["history"])
        if not rows:
            print(f"{run['name']}: no validation yet, no candidate")
            continue
        best = min(rows, key=lambda row: (worst_ratio(row, start), -row["step"]))
        bases = [(f"{run['name']} step {best['step']}", best["step"],
                  run_folder / "snapshots" / f"step_{best['step']:06d}.pt")]
        later = [row["step"] for row in rows if row["step"] > rows[-1]["step"] / 2]
        if len(later) >= 2:
            bases.append((f"{run['name']} soup of steps {later[0]}-{later[-1]}", later[-1], soup_checkpoints(
                [run_folder / "snapshots" / f"step_{step:06d}.pt" for step in later],
                out=work / run["name"] / f"soup_{later[0]}_{later[-1]}.pt")))
        for base_name, step, base in bases:
            for share in (*defaults["blend_shares"], 1.0):
                name = base_name + ("" if share == 1 else f" blended {share:g}")
                path = base if share == 1 else blend_checkpoints(
                    init, base, share=share, out=work / run["name"] / f"{base.stem}_blend_{share:g}.pt")
                if name in known and known[name]["weights"] == str(path):
                    scores = known[name]["scores"]
                else:
                    print(f"scoring {name}")
                    scores = score(path, work / run["name"] / "scores" / path.stem)
                found.append({"name": name, "run": run["name"], "step": step, "share": share, "weights": str(path),
                              "scores": scores, "worst_ratio": round(worst_ratio(headline(scores), start), 4)})
    return found


def judge(entry: dict[str, Any], leg: dict[str, Any], defaults: dict[str, Any], *, work: Path, init: Path) -> None:
    """Into ``entry`` (a leg's runs trained, the start scored): the candidates, where the
    unblended ones differ from the start, the best and the verdict; a winner is copied to
    ``work/best.pt`` and the commands that ship it are printed."""
    start = headline(entry["start"]["scores"])
    found = candidates(leg, defaults, work=work, init=init, start=start,
                       known={candidate["name"]: candidate for candidate in entry.get("candidates", [])})
    best = min(found, key=lambda candidate: candidate["worst_ratio"]) if found else None
    wins = best is not None and best["worst_ratio"] < 1
    entry.update(candidates=found, best=best["name"] if best else None,
                 where={candidate["name"]: where_it_changes(init, Path(candidate["weights"]))
                        for candidate in found if candidate["share"] == 1},
                 verdict="beats the start on every folder" if wins else "no candidate beats the start on every folder")
    if wins:
        assert best is not None
        target = work / "best.pt"
        target.write_bytes(Path(best["weights"]).read_bytes())
        print(f"{best['name']} beats the start on every folder: {target}. To ship it:\n"
              f"  cp {target} {SHIPPED.relative_to(ROOT)}\n  hsm_bench accuracy --calibrate\n"
              "  python benchmarks/accuracy_doc.py   # the synthetic matrix: no cell worse by more than 1 point")


#: Ground-truth disparity bands (px) the ``where`` record splits each folder's judged metric into.
BANDS = ((0.0, 16.0), (16.0, 48.0), (48.0, math.inf))


def band_name(low: float, high: float) -> str:
    return f"{low:g}-{high:g} px" if math.isfinite(high) else f"{low:g}+ px"


def where_it_changes(start: Path, tuned: Path) -> dict[str, Any]:
    """Where ``tuned`` differs from ``start`` at stage 3 (256 px, fp32), per folder: the judged
    metric of every pair, and of the pixels in each ground-truth disparity band of :data:`BANDS`
    (pixels pooled over the folder), as ``[start, tuned]``."""
    import numpy as np

    from hsm_ros.datasets import open_dataset
    from hsm_ros.inference.matcher import StereoMatcher

    matchers = [StereoMatcher(weights=weights, max_disparity=SCORE_RANGE, precision="fp32") for weights in (start, tuned)]
    record: dict[str, Any] = {}
    for folder, (_, metric) in FOLDERS.items():
        threshold = float(metric.removeprefix("bad"))
        pairs: dict[str, list[float]] = {}
        wrong = {band: [0, 0] for band in BANDS}
        counted = dict.fromkeys(BANDS, 0)
        for frame in open_dataset(folder_path(folder)).frames():
            known = np.isfinite(frame.ground_truth)
            truth = frame.ground_truth[known]
            pairs[frame.name] = []
            for index, matcher in enumerate(matchers):
                *_, final = matcher.stages(frame.left, frame.right, channel_order="rgb")
                found = np.where(np.isfinite(final.disparity), final.disparity, np.inf)[known]
                miss = np.abs(found - truth) > threshold
                pairs[frame.name].append(round(100 * float(miss.mean()), 2))
                for low, high in BANDS:
                    inside = (truth >= low) & (truth < high)
                    wrong[(low, high)][index] += int(miss[inside].sum())
                    if index == 0:
                        counted[(low, high)] += int(inside.sum())
        record[folder] = {"metric": metric, "pairs": pairs,
                          "bands": {band_name(*band): [round(100 * value / counted[band], 2) for value in wrong[band]]
                                    + [counted[band]] for band in BANDS if counted[band]}}
    return record


def machine() -> dict[str, Any]:
    from hsm_ros.inference.precision import machine_report

    return machine_report()


def run_leg(leg: dict[str, Any], defaults: dict[str, Any], *, work: Path, minutes: float) -> dict[str, Any]:
    from hsm_ros.anytime.calibration import file_sha256

    init = SHIPPED
    work.mkdir(parents=True, exist_ok=True)
    print(f"leg {leg['name']}: scoring the start ({init.name})")
    start_scores = score(init, work / "start_scores")
    began = time.time()
    threads = train_side_by_side(leg, defaults, work=work, init=init, minutes=minutes)
    runs = []
    for run in leg["run"]:
        record = run_history(work / run["name"] / "run")
        history = record["history"]
        runs.append({"name": run["name"], "args": run["args"], "threads": threads[run["name"]],
                     "steps": record["step"], "training_seconds": round(record["seconds"]),
                     "seconds_per_step": round(record["seconds"] / max(1, record["step"]), 2),
                     "skipped_steps": len(history.get("skipped_steps", [])), "snapshots": snapshot_table(history)})
    entry = {"leg": leg["name"], "question": " ".join(leg["question"].split()),
             "date": datetime.date.today().isoformat(), "machine": machine(),
             "wall_minutes": round((time.time() - began) / 60, 1), "defaults": defaults["args"],
             "start": {"weights": str(init.relative_to(ROOT)), "sha256": file_sha256(init), "scores": start_scores},
             "runs": runs}
    judge(entry, leg, defaults, work=work, init=init)
    return entry


def snapshot_steps(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Per folder, the median absolute change of the judged metric between consecutive snapshots
    over every run; empty where no run has two snapshots."""
    changes: dict[str, list[float]] = {folder: [] for folder in FOLDERS}
    for run in runs:
        for before, after in zip(run["snapshots"], run["snapshots"][1:]):
            for folder in FOLDERS:
                changes[folder].append(abs(after[folder] - before[folder]))
    return {folder: statistics.median(values) for folder, values in changes.items()} if changes["eth3d"] else {}


def band_cells(bands: dict[str, list[float]]) -> list[str]:
    """``start / tuned (share of the pixels)`` per band of :data:`BANDS`; "-" for a band under
    0.1 % of the folder's pixels."""
    pixels = sum(count for *_, count in bands.values())
    cells = []
    for limits in BANDS:
        before, after, count = bands.get(band_name(*limits), (0.0, 0.0, 0))
        cells.append(f"{before:.2f} / {after:.2f} ({100 * count / pixels:.0f} % of pixels)"
                     if count >= pixels / 1000 else "-")
    return cells


def run_spread(run: dict[str, Any], start: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """Per folder, a run's validation against the start over its snapshots (points, tuned minus
    start): (mean, lowest, highest). The spread over snapshots stands in for a second seed."""
    spread = {}
    for folder in FOLDERS:
        changes = [row[folder] - start[folder] for row in run["snapshots"]]
        spread[folder] = (statistics.fmean(changes), min(changes), max(changes)) if changes else (math.nan,) * 3
    return spread


def lever_table(ledger: list[dict[str, Any]]) -> list[str]:
    """What each run bought against the start, every leg in one table: per folder the mean change
    of the judged stage-3 metric over the run's snapshots with its range (the spread over
    snapshots), and the run's best candidate's worst ratio."""
    lines = ["## What each lever bought", "",
             "Every run of every leg against the start, stage 3, points of the judged metric (tuned minus start; "
             "negative is better): the mean over the run's validation snapshots, and in brackets the lowest and "
             "highest snapshot, the spread a second seed would have to clear. \"best ratio\": the run's best "
             "candidate (snapshot, soup or blend), its worst ratio to the start over the folders.", "",
             "| leg | run | steps | " + " | ".join(f"{folder} {FOLDERS[folder][1]}" for folder in FOLDERS)
             + " | best ratio |", "|---|---|---|" + "---|" * (len(FOLDERS) + 1)]
    for entry in ledger:
        start = headline(entry["start"]["scores"])
        for run in entry["runs"]:
            spread = run_spread(run, start)
            ratios = [candidate["worst_ratio"] for candidate in entry["candidates"] if candidate.get("run") == run["name"]]
            cells = [f"{mean:+.2f} ({low:+.2f} to {high:+.2f})" for mean, low, high in spread.values()]
            best = f"{min(ratios):.3f}" if ratios else "-"
            lines.append(f"| {entry['leg']} | {run['name']} | {run['steps']} | " + " | ".join(cells) + f" | {best} |")
    return lines + [""]


def markdown(ledger: list[dict[str, Any]]) -> str:
    """The ledger as tables: what each run bought against the start (all legs), then per leg the
    machine, each run's steps and snapshot scores, each candidate against the start at every stage."""
    lines = ["# Training ledger", "",
             "Every leg of `scripts/train_program.toml`, by `python scripts/train_program.py`, newest last. "
             "Scores: `hsm_eval FOLDER --max-disparity 256 --precision fp32`, every pixel with ground truth; stage 3 "
             "is judged by ETH3D bad-2, Middlebury bad-4 and motorcycle bad-4 (%). \"worst ratio\" is the largest "
             "ratio of a candidate's judged score to the start's over the three folders: under 1 beats the start "
             "everywhere, and the issue's target is 0.9 or less.", ""]
    lines += lever_table(ledger)
    for entry in ledger:
        machine_record = entry["machine"]
        lines += [f"## {entry['leg']} ({entry['date']})", "", entry["question"], "",
                  f"Machine: {machine_record['processor']}, {machine_record['cpus']} CPUs, flags "
                  f"{' '.join(machine_record['cpu_flags'])}; {entry['wall_minutes']} min from the first step to the "
                  f"last score. Every run: `{' '.join(entry['defaults'])}`, from `{entry['start']['weights']}` "
                  f"(sha256 {entry['start']['sha256'][:12]}).", "",
                  "| run | own options | threads | steps | s/step | skipped |", "|---|---|---|---|---|---|"]
        lines += [f"| {run['name']} | `{' '.join(run['args'])}` | {run['threads']} | {run['steps']} | "
                  f"{run['seconds_per_step']} | {run['skipped_steps']} |" for run in entry["runs"]]
        lines += ["", "Validation during training, stage 3 (the start: "
                  + ", ".join(f"{folder} {value:.2f}" for folder, value in
                              headline(entry["start"]["scores"]).items()) + "):", "",
                  "| run | step | " + " | ".join(FOLDERS) + " |", "|---|---|" + "---|" * len(FOLDERS)]
        for run in entry["runs"]:
            lines += [f"| {run['name']} | {row['step']} | " + " | ".join(f"{row[folder]:.2f}" for folder in FOLDERS)
                      + " |" for row in run["snapshots"]]
        if steps := snapshot_steps(entry["runs"]):
            lines += ["", "How far one validation moves from the next (the noise a difference must clear with one "
                      "seed and these few pairs), the median absolute change between consecutive snapshots of a "
                      "run: " + ", ".join(f"{folder} {steps[folder]:.2f}" for folder in FOLDERS) + " points."]
        lines += ["", "Candidates (stages 1 / 2 / 3; judged metric per folder):", "",
                  "| weights | " + " | ".join(f"{folder} {FOLDERS[folder][1]}" for folder in FOLDERS)
                  + " | worst ratio |", "|---|" + "---|" * (len(FOLDERS) + 1)]
        rows = [("start", entry["start"]["scores"], 1.0)] + [
            (candidate["name"], candidate["scores"], candidate["worst_ratio"]) for candidate in entry["candidates"]]
        for name, scores, ratio in rows:
            cells = [" / ".join(f"{scores[folder][f'stage {stage}'][FOLDERS[folder][1]]:.2f}" for stage in (1, 2, 3))
                     for folder in FOLDERS]
            bold = name == entry["best"]
            lines.append(f"| {'**' + name + '**' if bold else name} | " + " | ".join(cells) + f" | {ratio:.3f} |")
        for name, record in entry.get("where", {}).items():
            lines += ["", f"Where {name} differs from the start (stage 3, start / tuned, %; pixels pooled per band, bands under 0.1 % of the pixels left out):", "",
                      "| folder | metric | " + " | ".join(band_name(*band) for band in BANDS) + " | per pair |",
                      "|---|---|" + "---|" * (len(BANDS) + 1)]
            for folder, values in record.items():
                bands = band_cells(values["bands"])
                pairs = ", ".join(f"{pair.removeprefix('eth3d_')} {before:.1f} / {after:.1f}"
                                  for pair, (before, after) in values["pairs"].items())
                lines.append(f"| {folder} | {values['metric']} | " + " | ".join(bands) + f" | {pairs} |")
        lines += ["", f"Verdict: {entry['verdict']}.", ""]
    return "\n".join(lines)


def write_ledger(ledger: list[dict[str, Any]], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ledger, indent=1) + "\n")
    path.with_suffix(".md").write_text(markdown(ledger))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "program", help="runs and scores (default out/program)")
    parser.add_argument("--leg", help="run this leg (default: the first without a ledger entry)")
    parser.add_argument("--minutes", type=float, help="training minutes (default: the program's)")
    parser.add_argument("--report", action="store_true", help="only write the ledger's .md from its .json")
    parser.add_argument("--rescore", metavar="LEG", help="judge LEG's recorded runs again (its work folder still "
                                                           "there) by today's candidate rules, without training")
    parser.add_argument("--program", type=Path, default=PROGRAM, help="the legs (default scripts/train_program.toml)")
    parser.add_argument("--ledger", type=Path, default=LEDGER,
                        help="the ledger's .json (default benchmarks/results/training_ledger.json; .md beside it)")
    args = parser.parse_args(argv)
    ledger = load_ledger(args.ledger)
    if args.report:
        write_ledger(ledger, args.ledger)
        return 0
    if sys.version_info < (3, 11):
        print("train_program: needs Python 3.11 or newer (tomllib reads the program)", file=sys.stderr)
        return 2
    import tomllib

    program = tomllib.loads(args.program.read_text())
    legs, defaults = program["leg"], program["defaults"]
    done = {entry["leg"] for entry in ledger}
    wanted = args.rescore or args.leg
    chosen = [leg for leg in legs if (leg["name"] == wanted if wanted else leg["name"] not in done)]
    if not chosen:
        print(f"train_program: {'no leg named ' + wanted if wanted else 'every leg has a ledger entry'}; "
              f"add a leg to {args.program}", file=sys.stderr)
        return 2
    if args.rescore:
        entry = next((old for old in ledger if old["leg"] == args.rescore), None)
        if entry is None or chosen[0]["name"] != args.rescore:
            print(f"train_program: no recorded leg {args.rescore} in {args.ledger}", file=sys.stderr)
            return 2
        judge(entry, chosen[0], defaults, work=args.work / args.rescore, init=ROOT / entry["start"]["weights"])
        write_ledger(ledger, args.ledger)
        print(f"ledger: {args.ledger} and .md; verdict: {entry['verdict']}")
        return 0
    minutes = args.minutes if args.minutes is not None else float(defaults["minutes"])
    if not (math.isfinite(minutes) and minutes > 0):
        print(f"train_program: --minutes must be positive, got {minutes}", file=sys.stderr)
        return 2
    entry = run_leg(chosen[0], defaults, work=args.work / chosen[0]["name"], minutes=minutes)
    write_ledger([*[old for old in ledger if old["leg"] != entry["leg"]], entry], args.ledger)
    print(f"ledger: {args.ledger} and .md; verdict: {entry['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
