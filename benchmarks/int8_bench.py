"""Whether int8 exported stages are worth offering on this CPU: ONNX Runtime's post-training static
quantisation of the three stage graphs (QDQ, int8 weights per channel or per tensor, uint8
activations), calibrated on real training pairs, against the fp32 graphs, on ONNX Runtime and
OpenVINO: time to stage 3 and stage-3 bad-4 on the validation folders.

    .venv/bin/python benchmarks/int8_bench.py [--size 640x384] [--max-disparity 128]
        [--calibration 16] [--out benchmarks/results/int8_640x384_d128.md]

Every pair (calibration and scoring) is resized to ``--size`` and its ground truth with it, so
that one export at input scale 1 serves them all; the scores compare the variants with each
other, not with the accuracy tables at the pairs' own sizes (docs/accuracy.md). Calibration
takes the first pairs of ../shared/real-train/{eth3d,middlebury} in turn (never ../shared/real);
the scores are ../shared/real/eth3d, ../shared/real/middlebury and motorcycle. The gate: int8 is
worth offering only where its bad-4 is within 0.5 point of fp32 on the same runtime in every
folder, and where it is faster than the fastest fp32 runtime.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from hsm_ros.bench.report import write_table

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SHARED = REPO.parent / "shared"
#: Variant name -> quantize_static's per_channel (None: the fp32 graphs).
VARIANTS = {"fp32": None, "int8 per channel": True, "int8 per tensor": False}
RUNTIMES = ("onnxruntime", "openvino")
GATE_POINTS = 0.5


def folder_pairs(folder: Path, size: tuple[int, int]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """The pairs of a plain folder (left/, right/, disparity/), resized to ``size`` (W, H) with
    their ground truth (disparities scaled by the width's factor; None where there is none)."""
    for left_path in sorted((folder / "left").glob("*.png")):
        left, right = (cv2.cvtColor(cv2.imread(str(folder / side / left_path.name)), cv2.COLOR_BGR2RGB)
                       for side in ("left", "right"))
        truth_path = folder / "disparity" / f"{left_path.stem}.npy"
        truth = np.load(truth_path) if truth_path.is_file() else None
        yield resized(left, right, truth, size)


def resized(left: np.ndarray, right: np.ndarray, truth: np.ndarray | None,
            size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    factor = size[0] / left.shape[1]
    views = [cv2.resize(view, size, interpolation=cv2.INTER_AREA) for view in (left, right)]
    if truth is not None:
        truth = cv2.resize(truth.astype(np.float32), size, interpolation=cv2.INTER_NEAREST) * factor
    return views[0], views[1], truth


def motorcycle(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from skimage import data

    left, right, truth = data.stereo_motorcycle()
    truth = np.where(np.isfinite(truth), truth, np.nan).astype(np.float32)
    views = resized(left, right, truth, size)
    assert views[2] is not None
    return views[0], views[1], views[2]


def bad4(disparity: np.ndarray, truth: np.ndarray) -> float:
    """The share (%) of pixels with ground truth whose error exceeds 4 px (invalid counts as wrong)."""
    valid = np.isfinite(truth) & (truth > 0)
    error = np.abs(np.where(np.isfinite(disparity), disparity, np.inf) - truth)
    return float(np.mean(error[valid] > 4) * 100)


def calibration_feeds(exported: Path, pairs: list[tuple[np.ndarray, np.ndarray]], max_disparity: int,
                      ) -> dict[int, list[dict[str, np.ndarray]]]:
    """Every stage's inputs while the fp32 stages (ONNX Runtime) run ``pairs``."""
    from hsm_ros.inference.exported import LoadedStage
    from hsm_ros.inference.matcher import StereoMatcher

    matcher = StereoMatcher(backend="onnxruntime", exported=exported, precision="fp32", max_disparity=max_disparity,
                            warn=False)
    [stages] = matcher.network.variants.values()
    feeds: dict[int, list[dict[str, np.ndarray]]] = {stage: [] for stage in stages.loaded}
    for stage, loaded in list(stages.loaded.items()):
        def record(inputs, run=loaded.run, stage=stage):
            feeds[stage].append({name: value.copy() for name, value in inputs.items()})
            return run(inputs)
        stages.loaded[stage] = LoadedStage(record, from_cache=loaded.from_cache)
    for left, right in pairs:
        list(matcher.stages(left, right))
    return feeds


def quantise(exported: Path, target: Path, feeds: dict[int, list[dict[str, np.ndarray]]], *, per_channel: bool) -> None:
    """``target``: ``exported`` with each stage graph statically quantised (its hsm_ros metadata kept)."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from hsm_ros.inference.exported_layout import stage_file

    shutil.copytree(exported, target)
    [source_set] = [path.parent for path in exported.glob("*/stage_1.onnx")]
    target_set = target / source_set.name

    class Feeds(CalibrationDataReader):
        def __init__(self, stage: int) -> None:
            self.remaining = iter(feeds[stage])

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.remaining, None)

    for stage in feeds:
        source, out = stage_file(source_set, stage), stage_file(target_set, stage)
        quantize_static(str(source), str(out), Feeds(stage), quant_format=QuantFormat.QDQ, per_channel=per_channel,
                        weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8)
        model = onnx.load(str(out))
        del model.metadata_props[:]
        model.metadata_props.extend(onnx.load(str(source), load_external_data=False).metadata_props)
        onnx.save(model, str(out))


def score(exported: Path, runtime: str, folders: dict[str, list], max_disparity: int, timing_pair) -> dict:
    """Stage-3 bad-4 per folder (mean over its pairs) and the median time to stage 3 of 5 runs."""
    from hsm_ros.inference.matcher import StereoMatcher

    try:
        matcher = StereoMatcher(backend=runtime, exported=exported, precision="fp32", max_disparity=max_disparity,
                                warn=False)
    except Exception as error:  # a runtime's compile errors derive from Exception alone
        return {"error": [line for line in str(error).splitlines() if line.strip()][-1].strip()[:160]}
    scores = {name: float(np.mean([bad4(list(matcher.stages(left, right))[-1].disparity, truth)
                                   for left, right, truth in pairs])) for name, pairs in folders.items()}
    times = [list(matcher.stages(*timing_pair))[-1].latency_s for _ in range(6)][1:]
    return {"bad4": scores, "ms": 1e3 * float(np.median(times))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x384", help="WxH every pair is resized to (default 640x384)")
    parser.add_argument("--max-disparity", type=int, default=128, help="search range in px (default 128)")
    parser.add_argument("--calibration", type=int, default=16, help="calibration pairs (default 16)")
    parser.add_argument("--out", type=Path, help="results file (default benchmarks/results/int8_WxH_dD.md)")
    args = parser.parse_args()
    width, height = (int(value) for value in args.size.lower().split("x"))
    size = (width, height)
    out = args.out or REPO / "benchmarks" / "results" / f"int8_{args.size}_d{args.max_disparity}.md"
    command = " ".join(["python", "benchmarks/int8_bench.py", *sys.argv[1:]])
    train = [list(folder_pairs(SHARED / "real-train" / name, size)) for name in ("eth3d", "middlebury")]
    interleaved = [pair for pairs in zip(*train) for pair in pairs] + [pair for pairs in train for pair in pairs]
    calibration = [(left, right) for left, right, _ in interleaved[:args.calibration]]
    folders = {"real/eth3d": list(folder_pairs(SHARED / "real" / "eth3d", size)),
               "real/middlebury": list(folder_pairs(SHARED / "real" / "middlebury", size)),
               "motorcycle": [motorcycle(size)]}
    timing_pair = folders["motorcycle"][0][:2]
    results: dict[tuple[str, str], dict] = {}
    with tempfile.TemporaryDirectory(prefix="hsm_int8_") as work:
        fp32 = Path(work) / "fp32"
        subprocess.run([str(BIN / "hsm_export"), "--size", args.size, "--max-disparity", str(args.max_disparity),
                        "--scale", "1", "--out", str(fp32)], check=True, stdout=subprocess.DEVNULL)
        feeds = calibration_feeds(fp32, calibration, args.max_disparity)
        for variant, per_channel in VARIANTS.items():
            directory = fp32
            if per_channel is not None:
                directory = Path(work) / variant.replace(" ", "_")
                quantise(fp32, directory, feeds, per_channel=per_channel)
            for runtime in RUNTIMES:
                results[variant, runtime] = score(directory, runtime, folders, args.max_disparity, timing_pair)
                print(f"{variant} on {runtime}: {results[variant, runtime]}", file=sys.stderr)
    write_table(table(results, folders=list(folders), command=command, size=args.size,
                      max_disparity=args.max_disparity, calibration=len(calibration)), out)
    return 0


def table(results: dict[tuple[str, str], dict], *, folders: list[str], command: str, size: str, max_disparity: int,
          calibration: int) -> str:
    from hsm_ros.inference.precision import cpu_model, machine_text

    fastest_fp32 = min(result["ms"] for (variant, _), result in results.items() if variant == "fp32" and "ms" in result)
    lines = [f"`{command}`", "",
             f"Stage graphs exported at {size} (input scale 1, {max_disparity} px), fp32 and statically quantised by "
             f"ONNX Runtime (QDQ, int8 weights, uint8 activations, {calibration} calibration pairs of real-train); every "
             f"pair resized to {size}. Stage-3 bad-4 (%) per folder, time to stage 3 on motorcycle (median of 5). "
             f"CPU: {cpu_model()} ({machine_text()}).", "",
             "| graphs | runtime | ms to stage 3 | " + " | ".join(folders) + " | worst change vs fp32 | offered |",
             "|---|---|---|" + "---|" * len(folders) + "---|---|"]
    for (variant, runtime), result in results.items():
        if "error" in result:
            lines.append(f"| {variant} | {runtime} | does not compile: {result['error']} |" + " |" * (len(folders) + 2))
            continue
        reference = results["fp32", runtime]
        change = max(result["bad4"][name] - reference["bad4"][name] for name in folders)
        offered = ("fp32" if variant == "fp32" else
                   "yes" if change <= GATE_POINTS and result["ms"] < fastest_fp32 else
                   "no: less accurate" if change > GATE_POINTS else "no: not faster than fp32")
        lines.append(f"| {variant} | {runtime} | {result['ms']:.0f} | "
                     + " | ".join(f"{result['bad4'][name]:.2f}" for name in folders)
                     + f" | {change:+.2f} | {offered} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
