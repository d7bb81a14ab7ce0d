"""Where stage-3 precision is lost on real pairs: bad-1/2/4 split by region (near depth edges or
inside surfaces), the signed error inside surfaces, the floor that the 1/8 output resolution
alone sets (ground truth taken to 1/8 and bilinearly back, as the network's output is; stage 2's
1/16 likewise), stage 2 beside stage 3, and the same weights at input scale 2 (the paper ran KITTI
at 1.8x).

    .venv/bin/python benchmarks/subpixel_analysis.py [--dataset PATH ...] [--scales 1 2]
        [--out benchmarks/results/subpixel_analysis.md]

Defaults: ../shared/real/eth3d, ../shared/real/middlebury and skimage:motorcycle, at the default
256 px range (``max_disparity 256``: the network searches 256 px at scale 1, 512 at scale 2).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from hsm_ros import StereoMatcher
from hsm_ros.datasets import open_dataset
from hsm_ros.inference.precision import machine_text

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "real"
THRESHOLDS = (1.0, 2.0, 4.0)
#: A pixel is "near an edge" where the ground truth varies by more than this within 5x5 px.
EDGE_PX = 2.0


def edge_mask(truth: np.ndarray) -> np.ndarray:
    filled = np.where(np.isfinite(truth), truth, 0).astype(np.float32)
    kernel = np.ones((5, 5), np.uint8)
    spread = cv2.dilate(filled, kernel) - cv2.erode(filled, kernel)
    unknown_near = cv2.dilate((~np.isfinite(truth)).astype(np.uint8), kernel).astype(bool)
    return (spread > EDGE_PX) | unknown_near


def resolution_floor(truth: np.ndarray, factor: int) -> np.ndarray:
    """The ground truth at 1/``factor`` resolution (area mean of the known pixels) and bilinearly
    back: what a perfect 1/``factor`` disparity map gives after the network's upsampling."""
    height, width = truth.shape
    known = np.isfinite(truth).astype(np.float32)
    filled = np.where(np.isfinite(truth), truth, 0).astype(np.float32)
    small = (width // factor, height // factor)
    mean = cv2.resize(filled, small, interpolation=cv2.INTER_AREA) / np.maximum(
        cv2.resize(known, small, interpolation=cv2.INTER_AREA), 1e-6)
    return cv2.resize(mean, (width, height), interpolation=cv2.INTER_LINEAR)


def bad(error: np.ndarray, mask: np.ndarray) -> list[float]:
    return [100.0 * float((error[mask] > t).mean()) if mask.any() else float("nan") for t in THRESHOLDS]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", nargs="+", default=[str(REAL / "eth3d"), str(REAL / "middlebury"),
                                                          "skimage:motorcycle"])
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--max-disparity", type=float, default=256.0)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "subpixel_analysis.md")
    args = parser.parse_args()
    started = time.monotonic()
    header = ("| dataset | what | pixels % | " + " | ".join(f"bad-{t:g} %" for t in THRESHOLDS)
              + " | median signed px |")
    lines = [header, "|---|---|---|" + "---|" * (len(THRESHOLDS) + 1)]
    matchers = {scale: StereoMatcher(max_disparity=args.max_disparity, scale=scale) for scale in args.scales}
    for path in args.dataset:
        frames = list(open_dataset(path).frames())
        records: dict[str, list[np.ndarray]] = {}
        for frame in frames:
            truth = frame.ground_truth
            known = np.isfinite(truth)
            edges = edge_mask(truth) & known
            inside = known & ~edges
            for factor in (8, 16):
                records.setdefault(f"1/{factor} resolution floor", []).append(resolution_floor(truth, factor) - truth)
            records.setdefault("masks", []).append(np.stack([known, edges, inside]))
            for scale, matcher in matchers.items():
                results = list(matcher.stages(frame.left, frame.right))
                shown = results[-2:] if scale == 1 else results[-1:]  # stage 2 at the default scale only
                for result in shown:
                    records.setdefault(f"stage {result.stage} at input scale {scale:g}", []).append(
                        result.disparity - truth)
        masks = np.concatenate([m.reshape(3, -1) for m in records.pop("masks")], axis=1)
        name = Path(path).name if not path.startswith("skimage:") else path
        for what, values in records.items():
            signed = np.concatenate([v.ravel() for v in values])
            error = np.abs(signed)
            for region, mask in zip(("all", "near edges", "inside surfaces"), masks):
                share = 100.0 * mask.sum() / masks[0].sum()
                label = f"{what}, {region}"
                median = "-" if "floor" in what else f"{float(np.median(signed[mask])):+.2f}"
                lines.append(f"| {name} ({len(frames)} pairs) | {label} | {share:.0f} | "
                             + " | ".join(f"{v:.1f}" for v in bad(error, mask)) + f" | {median} |")
                print(lines[-1], flush=True)
    text = "\n".join([
        "# Where stage-2 and stage-3 precision is lost on real pairs",
        "",
        f"`python benchmarks/subpixel_analysis.py` ({(time.monotonic() - started) / 60:.0f} min on {machine_text()}): "
        f"the shipped weights at max_disparity "
        f"{args.max_disparity:g}, every pixel with ground truth, pooled over each dataset's pairs (hsm_eval "
        f"averages per pair instead). Near edges: the ground truth varies by more than "
        f"{EDGE_PX:g} px within 5x5 px (or borders unknown pixels). The 1/8 resolution floor is the ground truth "
        "averaged to 1/8 and bilinearly upsampled, as the network's 1/8 output is: the error a perfect 1/8 "
        "disparity map would still make; the 1/16 floor likewise for stage 2's 1/16 output.",
        "",
        *lines,
        "",
    ])
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
