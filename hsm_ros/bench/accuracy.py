"""Accuracy of a checkpoint per stage, beside OpenCV SGBM: held-out synthetic frames and
scikit-image's Middlebury "motorcycle" pair (our real-image yardstick, never trained on)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..sgbm import sgbm_disparity
from ..datasets import Motorcycle
from ..matcher import StereoMatcher
from ..metrics import disparity_metrics

COLUMNS = ("bad2", "bad4", "avgerr")


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left, right (uint8 RGB) and ground truth (NaN = unknown) of the Middlebury motorcycle pair."""
    frame = next(Motorcycle(Path(Motorcycle.NAME)).frames())
    return frame.left, frame.right, frame.ground_truth


def pool_frames(directory: Path, count: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    frames = []
    for path in sorted(directory.glob("*.npz"))[:count]:
        with np.load(path) as stored:
            frames.append((stored["left"], stored["right"], stored["disparity"].astype(np.float32)))
    return frames


def score(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], matcher: StereoMatcher, *,
          sgbm_range: int) -> dict[str, dict[str, float]]:
    """Mean bad-2, bad-4, avgerr per method over ``frames`` (every GT pixel; missing = wrong)."""
    results: dict[str, list[dict[str, float]]] = {}
    for left, right, truth in frames:
        for result in matcher.stages(left, right):
            results.setdefault(f"stage {result.stage}", []).append(disparity_metrics(result.disparity, truth))
        sgbm = sgbm_disparity(left, right, max_disparity=sgbm_range, channel_order="rgb")
        results.setdefault("SGBM2", []).append(disparity_metrics(sgbm, truth))
    return {name: {key: float(np.mean([m[key] for m in runs])) for key in COLUMNS} for name, runs in results.items()}


def strip_scores(left: np.ndarray, right: np.ndarray, truth: np.ndarray, matcher: StereoMatcher, *,
                 heights: Sequence[int], sgbm_range: int) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`score` per strip height, over the top and bottom full-width strips of that height:
    how accuracy depends on the image's extent (the network's coarse levels see the whole image,
    so a network that only saw short crops can fail on tall images)."""
    image_height = truth.shape[0]
    bad = [height for height in heights if not 1 <= height <= image_height]
    if bad:
        raise ValueError(f"strip heights must lie in [1, {image_height}] (the image's height), got {bad}")
    report = {}
    for height in heights:
        rows = [slice(top, top + height) for top in sorted({0, image_height - height})]
        strips = [tuple(np.ascontiguousarray(image[window]) for image in (left, right, truth)) for window in rows]
        report[str(height)] = score(strips, matcher, sgbm_range=sgbm_range)
    return report


def run(weights: str, *, pool: Path | None, frames: int, strip_heights: Sequence[int] = ()) -> dict[str, Any]:
    report: dict[str, Any] = {"weights": weights}
    left, right, truth = motorcycle()
    matcher = StereoMatcher(weights=weights, max_disparity=128)
    report["metadata"] = matcher.metadata
    sgbm_range = int(16 * np.ceil(np.nanmax(truth) / 16))
    report["motorcycle"] = score([(left, right, truth)], matcher, sgbm_range=sgbm_range)
    report["motorcycle_sgbm_range"] = sgbm_range
    if strip_heights:
        report["motorcycle_strips"] = strip_scores(left, right, truth, matcher, heights=strip_heights,
                                                   sgbm_range=sgbm_range)
    if pool is not None:
        report["synthetic"] = score(pool_frames(pool, frames), matcher, sgbm_range=128)
        report["synthetic_frames"] = min(frames, len(list(pool.glob("*.npz"))))
    return report


def format_table(report: dict[str, Any]) -> str:
    datasets = [name for name in ("synthetic", "motorcycle") if name in report]
    header = " | ".join(f"{dataset} {column}" for dataset in datasets for column in ("bad-2 %", "bad-4 %", "avgerr"))
    lines = [f"| method | {header} |", "|---|" + "---|" * (3 * len(datasets))]
    for method in report[datasets[0]]:
        cells = [f"{report[d][method][c]:.2f}" for d in datasets for c in COLUMNS]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    strips = report.get("motorcycle_strips")
    if strips:
        stages = list(next(iter(strips.values())))
        lines += ["", "motorcycle bad-4 % by strip height (full width, top and bottom strips averaged):", "",
                  "| rows | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
        lines += [f"| {height} | " + " | ".join(f"{strips[height][stage]['bad4']:.2f}" for stage in stages) + " |"
                  for height in strips]
    return "\n".join(lines)


#: The share of a row's search range that its scenes' largest disparity reaches.
SCENE_FILL = 0.9
#: First seed of the matrix's scenes (training pools use seeds below 1000 and validation 1000).
MATRIX_SEED = 5000


def driving_frames(width: int, height: int, *, largest_disparity: float, count: int, seed: int
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``count`` driving frames (the scenes ``hsm_make_bag`` records) whose largest disparity is
    about ``largest_disparity`` pixels; one scene per frame."""
    from ..synthetic import drive

    # stereo_rig keeps every disparity under ~95 % of the range it is given.
    frames = []
    for index in range(count):
        frame = next(drive(width=width, height=height, max_disparity=largest_disparity / 0.95, frames=1,
                           seed=seed + index))
        frames.append((frame.left, frame.right, frame.ground_truth))
    return frames


def range_matrix(weights: str, *, sizes: Sequence[tuple[int, int]], search_ranges: Sequence[int], frames: int,
                 progress: bool = True) -> dict[str, Any]:
    """Per-stage and SGBM scores for every (input, search range) cell.

    Rows: driving scenes at each size whose largest disparity is ~90 % of each search range,
    then the motorcycle pair. Columns: each search range (cells whose range is below the row's
    largest disparity are left out: those pixels cannot be found), plus ``defaults``, the
    matcher as ``hsm_disparity`` runs it with no flags.
    """
    from tqdm import tqdm

    bad = [value for value in search_ranges if value < 1]
    if bad or not search_ranges or not sizes or frames < 1:
        raise ValueError(f"need positive search ranges, at least one size and frames >= 1, got "
                         f"{list(search_ranges)}, {list(sizes)}, {frames}")
    matchers = {str(value): StereoMatcher(weights=weights, max_disparity=value) for value in sorted(search_ranges)}
    default = StereoMatcher(weights=weights)  # the library's and CLI's default range and scale
    columns = [*matchers, "defaults"]
    rows: list[dict[str, Any]] = []
    for width, height in sizes:
        for value in sorted(search_ranges):
            rows.append({"name": f"{width}x{height}", "size": [width, height],
                         "frames": (width, height, SCENE_FILL * value)})
    rows.append({"name": "motorcycle 741x500", "size": None, "frames": None})
    cells = sum(1 for row in rows for _ in columns)
    bar = tqdm(total=cells, desc="accuracy matrix", unit="cell", disable=not progress)
    for index, row in enumerate(rows):
        spec = row.pop("frames")
        pairs = ([motorcycle()] if spec is None else
                 driving_frames(spec[0], spec[1], largest_disparity=spec[2], count=frames, seed=MATRIX_SEED + 97 * index))
        largest = max(float(np.nanmax(truth)) for _, _, truth in pairs)
        row["largest_disparity"] = largest
        row["name"] += f", disparities to {largest:.0f} px"
        row["cells"] = {}
        for column in columns:
            matcher = default if column == "defaults" else matchers[column]
            if column != "defaults" and int(column) < largest:
                row["cells"][column] = None
            else:
                sgbm = 16 * int(np.ceil(matcher.network_max_disparity / matcher.scale / 16))
                row["cells"][column] = score(pairs, matcher, sgbm_range=sgbm)
            bar.update(1)
    bar.close()
    return {"weights": weights, "metadata": default.metadata, "search_ranges": sorted(search_ranges),
            "frames_per_row": frames, "columns": columns,
            "defaults": {"max_disparity": default.network_max_disparity / default.scale, "scale": default.scale},
            "rows": rows}


def format_matrix(report: dict[str, Any], *, method: str = "stage 3", column: str = "bad4") -> str:
    """One markdown table of ``method``'s ``column`` per row and search range."""
    columns = report["columns"]
    heads = [f"{name} px" if name != "defaults" else "defaults" for name in columns]
    lines = [f"{method} {column} (every ground-truth pixel; - = range below the scene's disparities)", "",
             "| input | " + " | ".join(heads) + " |", "|---|" + "---|" * len(columns)]
    for row in report["rows"]:
        cells = ["-" if row["cells"][name] is None else f"{row['cells'][name][method][column]:.1f}"
                 for name in columns]
        lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_matrix_report(report: dict[str, Any]) -> str:
    """Stage 3 and stage 2 bad-4, stage 3 avgerr and SGBM bad-4, one table each."""
    return "\n\n".join(format_matrix(report, method=method, column=column) for method, column in
                       (("stage 3", "bad4"), ("stage 2", "bad4"), ("SGBM2", "bad4"), ("stage 3", "avgerr"),
                        ("stage 3", "bad2")))


def plot_matrix(report: dict[str, Any], path: Path, *, method: str = "stage 3") -> None:
    """A heat map of ``method``'s bad-4 by row and search range, each cell labelled."""
    from ..visualize import pyplot as load_pyplot

    pyplot = load_pyplot()
    columns = report["columns"]
    values = np.array([[np.nan if row["cells"][name] is None else row["cells"][name][method]["bad4"]
                        for name in columns] for row in report["rows"]])
    figure, axis = pyplot.subplots(figsize=(1.3 * len(columns) + 4, 0.45 * len(values) + 1.5))
    image = axis.imshow(np.clip(values, 0, 30), cmap="RdYlGn_r", vmin=0, vmax=30, aspect="auto")
    for (row, column), value in np.ndenumerate(values):
        axis.text(column, row, "-" if np.isnan(value) else f"{value:.1f}", ha="center", va="center", fontsize=8)
    axis.set_xticks(range(len(columns)), [f"{name} px" if name != "defaults" else "defaults" for name in columns])
    axis.set_yticks(range(len(values)), [row["name"] for row in report["rows"]], fontsize=8)
    axis.set_xlabel("search range (max_disparity)")
    axis.set_title(f"{method} bad-4.0 % (colour clipped at 30 %)")
    figure.colorbar(image, ax=axis)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    pyplot.close(figure)
