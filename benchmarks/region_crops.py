"""What a crop does to the network: regions matched in a crop of both views (the search range to
their left, a margin of context) against the full image's fine stage on the same pixels.

    python benchmarks/region_crops.py [--out benchmarks/results/region_crops.md] [--margins 0 16 32 64]

Pairs: ../shared/real/eth3d, ../shared/real/middlebury, motorcycle and a synthetic 1280x720
driving frame; three regions a pair (192x192 centred, 128x96 upper right, 256x192 lower left).
Per crop margin and search range (the frame's 256 px, or the range the frame's half-scale answer
gives the region, :func:`hsm_ros.regions.region_range`): the mean absolute difference from the full
image's stage 3 over the region's pixels, bad-4 against the ground truth of both, and the crop's
time over the full image's (stage 3, input scale 1, fp32, the fast backend, the shipped weights).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from hsm_ros.datasets import open_dataset, synthetic
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.regions import Region, RegionJob, crop_for, region_range

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("HSM_SHARED", ROOT.parent / "shared"))
RANGE = 256
#: (x, y, width, height) as shares of the image: centre, upper right, lower left.
BOXES = ((0.5, 0.5, 192, 192), (0.75, 0.35, 128, 96), (0.3, 0.62, 256, 192))


def pairs() -> list[tuple[str, object]]:
    found = []
    for folder in ("eth3d", "middlebury"):
        found += [(folder, frame) for frame in open_dataset(SHARED / "real" / folder).frames()]
    found += [("motorcycle", frame) for frame in open_dataset("skimage:motorcycle").frames()]
    found += [("synthetic driving", next(synthetic.drive(width=1280, height=720, max_disparity=RANGE, frames=1,
                                                         seed=3)))]
    return found


def regions(height: int, width: int) -> list[Region]:
    boxes = []
    for share_x, share_y, box_width, box_height in BOXES:
        box_width, box_height = min(box_width, width // 2), min(box_height, height // 2)
        x = min(width - box_width, max(0, round(share_x * width - box_width / 2)))
        y = min(height - box_height, max(0, round(share_y * height - box_height / 2)))
        boxes.append(Region(x=x, y=y, width=box_width, height=box_height))
    return boxes


def timed_stage3(matcher: StereoMatcher, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, float]:
    started = time.perf_counter()
    *_, result = matcher.stages(left, right, channel_order="rgb", max_stage=3)
    return result.disparity, time.perf_counter() - started


def bad4(prediction: np.ndarray, truth: np.ndarray) -> tuple[int, int]:
    known = np.isfinite(truth)
    error = np.where(np.isfinite(prediction), np.abs(prediction - truth), np.inf)[known]
    return int((error > 4).sum()), int(known.sum())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "region_crops.md")
    parser.add_argument("--margins", type=int, nargs="+", default=[0, 16, 32, 64])
    args = parser.parse_args(argv)
    full = StereoMatcher(max_disparity=RANGE, precision="fp32", backend="fast")
    half = full.with_search(max_disparity=RANGE, scale=0.5, confidence_threshold=full.confidence_threshold)
    # per (range rule, margin): folder -> [bad crop, bad full, pixels with truth], differences, time ratios
    counts: dict[tuple[str, int], dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0, 0]))
    differences: dict[tuple[str, int], list[float]] = defaultdict(list)
    ratios: dict[tuple[str, int], list[float]] = defaultdict(list)
    ranges: dict[str, list[float]] = defaultdict(list)
    everything = pairs()
    for index, (folder, frame) in enumerate(everything):
        left, right, truth = frame.left, frame.right, frame.ground_truth
        timed_stage3(full, left[:128, :128], right[:128, :128])  # first-call set-up
        whole, whole_s = timed_stage3(full, left, right)
        coarse, _ = timed_stage3(half, left, right)
        for region in regions(*left.shape[:2]):
            rows, columns = region.pixels
            for rule in ("frame range", "from the half-scale answer"):
                search = RANGE if rule == "frame range" else region_range(region, coarse, frame_range=full.searched_range)
                ranges[rule].append(search)
                matcher = full.with_search(max_disparity=search, scale=1, confidence_threshold=full.confidence_threshold,
                                           warn=False)
                for margin in args.margins:
                    job = RegionJob(region, crop_for(region, image_size=left.shape[:2], search_range=matcher.searched_range,
                                                     margin=margin), matcher.searched_range)
                    started = time.perf_counter()
                    *_, result = job.stages(matcher, left, right, last_stage=3)
                    elapsed = time.perf_counter() - started
                    local_rows, local_columns = job.crop.region.pixels
                    refined = result.disparity[local_rows, local_columns]
                    reference = whole[rows, columns]
                    both = np.isfinite(refined) & np.isfinite(reference)
                    differences[rule, margin].append(float(np.abs(refined - reference)[both].mean()))
                    ratios[rule, margin].append(elapsed / whole_s)
                    bad_crop, known = bad4(refined, truth[rows, columns])
                    bad_full, _ = bad4(reference, truth[rows, columns])
                    cell = counts[rule, margin][folder]
                    cell[0] += bad_crop
                    cell[1] += bad_full
                    cell[2] += known
        print(f"{index + 1}/{len(everything)} {frame.name}", file=sys.stderr, flush=True)
    folders = list(dict.fromkeys(folder for folder, _ in everything))
    lines = ["# Regions matched in crops against the full image", "",
             f"`python benchmarks/region_crops.py` on {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} CPUs ({cpu_model()}): stage 3 at input scale 1, fp32, the fast backend, the shipped "
             f"weights; {len(everything)} pairs, {len(BOXES)} regions each (192x192 centred, 128x96 upper right, "
             "256x192 lower left, halved where the image is small). A crop covers the region, the search range to "
             "its left and the margin on every side, grown to a multiple of 64 px with image content. "
             "bad-4: % of the regions' pixels with ground truth, crop / full image, pixels pooled per folder. "
             "|diff|: the mean absolute difference from the full image's stage 3 over the regions' pixels (px), "
             "the mean over regions. time: the crop's stages over the full image's, the median over regions.", "",
             "| search range | margin px | " + " | ".join(f"{folder} bad-4" for folder in folders)
             + " | \\|diff\\| px | time |", "|---|---|" + "---|" * (len(folders) + 2)]
    for (rule, margin), by_folder in counts.items():
        cells = [f"{100 * by_folder[folder][0] / by_folder[folder][2]:.1f} / {100 * by_folder[folder][1] / by_folder[folder][2]:.1f}"
                 for folder in folders]
        lines.append(f"| {rule} | {margin} | " + " | ".join(cells)
                     + f" | {statistics.fmean(differences[rule, margin]):.2f} | "
                     f"{100 * statistics.median(ratios[rule, margin]):.0f} % |")
    lines += ["", "Search ranges the regions got (input px): " + "; ".join(
        f"{rule}: median {statistics.median(values):.0f}, {min(values):.0f}-{max(values):.0f}"
        for rule, values in ranges.items()), ""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())
