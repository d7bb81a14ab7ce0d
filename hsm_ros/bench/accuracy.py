"""Accuracy of a checkpoint per stage, beside OpenCV SGBM: held-out synthetic frames and
scikit-image's Middlebury "motorcycle" pair (our real-image yardstick, never trained on)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..anytime.calibration import AccuracyTable
from ..datasets import Benchmark, Frame, Motorcycle
from ..evaluation.report import SCORERS, predictions
from ..inference.checkpoint import Weights
from ..inference.matcher import StereoMatcher
from ..model import STAGES

COLUMNS = ("bad2", "bad4", "avgerr")


def motorcycle() -> Frame:
    """The Middlebury motorcycle pair, as ``hsm_eval skimage:motorcycle`` reads it."""
    return next(Motorcycle(Path(Motorcycle.NAME)).frames())


def pool_frames(directory: Path, count: int) -> list[Frame]:
    frames = []
    for path in sorted(directory.glob("*.npz"))[:count]:
        with np.load(path) as stored:
            frames.append(Frame(name=path.stem, left=stored["left"], right=stored["right"],
                                ground_truth=stored["disparity"].astype(np.float32)))
    return frames


def score(frames: Sequence[Frame], matcher: StereoMatcher, *, benchmark: Benchmark = "generic", sgbm: bool = True
          ) -> dict[str, dict[str, float]]:
    """Mean bad-2, bad-4, avgerr per method (every stage, then, with ``sgbm``, SGBM searching what
    the network searches) over ``frames``, every ground-truth pixel, a missing prediction counted
    as wrong: ``hsm_eval``'s own scoring with ``benchmark``'s metrics, so a pair scores the same in
    both."""
    scorer = SCORERS[benchmark]
    records: dict[str, list[dict[str, float]]] = {}
    for frame in frames:
        for name, disparity, _ in predictions(frame.left, frame.right, matcher=matcher, sgbm=sgbm):
            records.setdefault(name, []).append(scorer.score(disparity, frame, None))
    return {name: {key: summary[key] for key in COLUMNS}
            for name, summary in ((name, scorer.summarise(runs)) for name, runs in records.items())}


def strip_scores(frame: Frame, matcher: StereoMatcher, *, heights: Sequence[int], benchmark: Benchmark = "generic"
                 ) -> dict[str, dict[str, dict[str, float]]]:
    """:func:`score` per strip height, over the top and bottom full-width strips of that height:
    how accuracy depends on the image's extent (the network's coarse levels see the whole image,
    so a network that only saw short crops can fail on tall images)."""
    image_height = frame.ground_truth.shape[0]
    bad = [height for height in heights if not 1 <= height <= image_height]
    if bad:
        raise ValueError(f"strip heights must lie in [1, {image_height}] (the image's height), got {bad}")
    report = {}
    for height in heights:
        strips = [_strip(frame, top, height) for top in sorted({0, image_height - height})]
        report[str(height)] = score(strips, matcher, benchmark=benchmark)
    return report


def _strip(frame: Frame, top: int, height: int) -> Frame:
    """Rows ``top`` to ``top + height`` of ``frame``: its views, ground truth and masks."""
    rows: dict[str, Any] = {key: np.ascontiguousarray(getattr(frame, key)[top:top + height])
                            for key in ("left", "right", "ground_truth", "nonoccluded", "foreground")
                            if getattr(frame, key) is not None}
    return dataclasses.replace(frame, name=f"{frame.name} rows {top}-{top + height}", **rows)


def run(weights: Weights, *, pool: Path | None, frames: int, strip_heights: Sequence[int] = ()) -> dict[str, Any]:
    report: dict[str, Any] = {"weights": str(weights.path)}
    pair = motorcycle()
    matcher = StereoMatcher(weights=weights, max_disparity=128)
    report["metadata"] = matcher.metadata
    report["motorcycle"] = score([pair], matcher, benchmark=Motorcycle.benchmark)
    if strip_heights:
        report["motorcycle_strips"] = strip_scores(pair, matcher, heights=strip_heights,
                                                   benchmark=Motorcycle.benchmark)
    if pool is not None:
        report["synthetic"] = score(pool_frames(pool, frames), matcher)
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
#: Scene kinds of the matrix's synthetic rows (see :func:`scene_frames`).
SCENE_KINDS = ("driving", "layered")
#: First seed of the matrix's scenes (training pools use seeds below 1000 and validation 1000).
MATRIX_SEED = 5000


def scene_frames(kind: str, width: int, height: int, *, largest_disparity: float, count: int, seed: int
                 ) -> list[Frame]:
    """``count`` synthetic frames, one scene each, made for a largest disparity of about
    ``largest_disparity`` pixels: ``"driving"``, the scenes ``hsm_make_bag`` records, or
    ``"layered"``, the training pool's generic scenes (other seeds), with dense near shapes and
    large occlusions. Driving scenes fall short of large ranges at small sizes: their baseline is
    capped at 0.54 m, which keeps the road's bottom row near 0.17 x the image height in pixels."""
    from ..datasets.synthetic import drive, layered_scene

    if kind not in SCENE_KINDS:
        raise ValueError(f"scene kind must be one of {', '.join(SCENE_KINDS)}, got {kind!r}")
    frames = []
    for index in range(count):
        frame: Frame
        if kind == "driving":
            # stereo_rig keeps every disparity under ~95 % of the range it is given.
            frame = next(drive(width=width, height=height, max_disparity=largest_disparity / 0.95, frames=1,
                               seed=seed + index))
        else:
            rng = np.random.default_rng([seed, index])
            focal_length, baseline = 0.8 * width, 0.5
            # layered_scene spreads its shapes over [1, 0.95 max_disparity].
            scene = layered_scene(rng=rng, focal_length=focal_length, baseline=baseline,
                                  max_disparity=largest_disparity / 0.95)
            frame = scene.render(width=width, height=height, focal_length=focal_length, baseline=baseline,
                                 noise=1.0, seed=int(rng.integers(1 << 30)))
        frames.append(frame)
    return frames


def range_matrix(weights: Weights, *, sizes: Sequence[tuple[int, int]], search_ranges: Sequence[int], frames: int,
                 datasets: Sequence[str] = (), motorcycle_row: bool = True, progress: bool = True
                 ) -> dict[str, Any]:
    """Per-stage and SGBM scores for every (input, search range) cell.

    Rows: driving scenes at each of ``sizes``, and layered scenes at the first size, made for a
    largest disparity of ~90 % of each search range (each row names what its frames reach); then
    one row per dataset of ``datasets`` (any path ``hsm_eval`` reads; all its frames, scored with
    its benchmark's metrics; kind "dataset"); then the motorcycle pair. Columns: each search
    range (cells whose range is below the row's largest disparity are left out: those pixels
    cannot be found), plus ``defaults``, the matcher as ``hsm_disparity`` runs it with no flags.
    """
    from tqdm import tqdm

    bad = [value for value in search_ranges if value < 1]
    if bad or not search_ranges or not (sizes or datasets or motorcycle_row) or frames < 1:
        raise ValueError(f"need positive search ranges, at least one row and frames >= 1, got "
                         f"{list(search_ranges)}, sizes {list(sizes)}, datasets {list(datasets)}, {frames}")
    read = {path: dataset_frames([path]) for path in datasets}  # a bad path fails before anything is scored
    matchers = {str(value): StereoMatcher(weights=weights, max_disparity=value) for value in sorted(search_ranges)}
    default = StereoMatcher(weights=weights)  # the library's and CLI's default range and scale
    columns = [*matchers, "defaults"]
    rows = matrix_rows(sizes=sizes, search_ranges=search_ranges, datasets=datasets, motorcycle_row=motorcycle_row)
    bar = tqdm(total=len(rows) * len(columns), desc="accuracy matrix", unit="cell", disable=not progress)
    for index, row in enumerate(rows):
        pairs, benchmark = row_pairs(row, index=index, read=read, frames=frames)
        largest = max(float(np.nanmax(pair.ground_truth)) for pair in pairs)
        row["largest_disparity"] = largest
        row["name"] += f", disparities to {largest:.0f} px"
        row["cells"] = {}
        for column in columns:
            matcher = default if column == "defaults" else matchers[column]
            if column != "defaults" and int(column) < largest:
                row["cells"][column] = None
            else:
                row["cells"][column] = score(pairs, matcher, benchmark=benchmark)
            bar.update(1)
    bar.close()
    return {"weights": str(weights.path), "metadata": default.metadata, "search_ranges": sorted(search_ranges),
            "frames_per_row": frames, "columns": columns,
            "defaults": {"max_disparity": default.network_max_disparity / default.scale, "scale": default.scale},
            "rows": rows}


def matrix_rows(*, sizes: Sequence[tuple[int, int]], search_ranges: Sequence[int], datasets: Sequence[str],
                motorcycle_row: bool) -> list[dict[str, Any]]:
    """:func:`range_matrix`'s rows in order, each ``{"name", "kind", "size"}`` and what makes its
    frames (see :func:`row_pairs`): ``"frames"``, (kind, width, height, largest disparity) of a
    synthetic row or None for motorcycle, or ``"dataset"``, a dataset row's path."""
    rows: list[dict[str, Any]] = []
    for kind, kind_sizes in (("driving", sizes), ("layered", sizes[:1])):
        for width, height in kind_sizes:
            for value in sorted(search_ranges):
                rows.append({"name": f"{kind} {width}x{height}", "kind": kind, "size": [width, height],
                             "frames": (kind, width, height, SCENE_FILL * value)})
    for path in datasets:
        rows.append({"name": f"{Path(path).name}", "kind": "dataset", "size": None, "dataset": path})
    if motorcycle_row:
        rows.append({"name": "motorcycle 741x500", "kind": "middlebury", "size": None, "frames": None})
    return rows


def row_pairs(row: dict[str, Any], *, index: int, read: dict[str, list[tuple[Frame, Benchmark]]], frames: int
              ) -> tuple[list[Frame], Benchmark]:
    """The frames of the matrix's row number ``index`` and the benchmark that scores them; takes
    the row's ``"frames"`` or ``"dataset"`` key out. A synthetic row makes ``frames`` scenes
    (seeded by ``index``); a dataset row, all its frames in ``read``, gains ``"dataset"``,
    ``"benchmark"`` and ``"pairs"``, and its name the pair count and the smallest and largest size."""
    spec, path = row.pop("frames", None), row.pop("dataset", None)
    if path is not None:
        pairs, benchmark = [frame for frame, _ in read[path]], read[path][0][1]
        sizes_seen = sorted({pair.ground_truth.shape[::-1] for pair in pairs})
        row.update(dataset=path, benchmark=benchmark, pairs=len(pairs))
        row["name"] += f" ({len(pairs)} pairs, {'-'.join(f'{w}x{h}' for w, h in (sizes_seen[0], sizes_seen[-1]))})"
        return pairs, benchmark
    if spec is None:
        return [motorcycle()], "middlebury"
    return scene_frames(spec[0], spec[1], spec[2], largest_disparity=spec[3], count=frames,
                        seed=MATRIX_SEED + 100 * index), "generic"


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
    tables = [format_matrix(report, method=method, column=column) for method, column in
              (("stage 3", "bad4"), ("stage 2", "bad4"), ("SGBM2", "bad4"), ("stage 3", "avgerr"), ("stage 3", "bad2"))]
    return "\n\n".join([*tables, format_targets(report)])


def matrix_targets(report: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The search-range targets, each ``(target, met or None if not measured, the cells that miss
    it)``, stage-3 bad-4 over
    every ground-truth pixel: at most 6 % in every driving cell and 10 % in every motorcycle cell;
    no cell worse than 1.5x its row's best; motorcycle at 128 px at most 9.9 %; stage 2 better than
    SGBM in every cell; the 1536x1024 driving row made for the 512 px range at most 8 % there.
    (Layered rows are reported beside, not held to these.)"""
    ranges = [str(value) for value in report["search_ranges"]]
    caps = {"driving": 6.0, "middlebury": 10.0}
    misses: dict[str, list[str]] = {key: [] for key in ("cap", "row", "motorcycle128", "sgbm", "large")}
    rows: list[dict[str, Any]] = report["rows"]
    for row in rows:
        kind = row.get("kind", "driving")
        if kind not in caps:
            continue
        scored = {name: cell for name, cell in row["cells"].items() if cell is not None and name in ranges}
        best = min(cell["stage 3"]["bad4"] for cell in scored.values())
        for name, cell in scored.items():
            value = cell["stage 3"]["bad4"]
            where = f"{row['name']} at {name} px: {value:.1f} %"
            if value > caps[kind]:
                misses["cap"].append(where)
            if value > 1.5 * best and value > best + 0.5:
                misses["row"].append(f"{where} (row best {best:.1f} %)")
            if cell["stage 2"]["bad4"] >= cell["SGBM2"]["bad4"]:
                misses["sgbm"].append(f"{row['name']} at {name} px: stage 2 {cell['stage 2']['bad4']:.1f} % vs "
                                      f"SGBM {cell['SGBM2']['bad4']:.1f} %")
        if kind == "middlebury" and "128" in scored and scored["128"]["stage 3"]["bad4"] > 9.9:
            misses["motorcycle128"].append(f"{scored['128']['stage 3']['bad4']:.1f} %")
        if kind == "driving" and row["size"] == [1536, 1024] and row is _row_made_for(report, 512, row["size"]):
            if "512" in scored and scored["512"]["stage 3"]["bad4"] > 8.0:
                misses["large"].append(f"{scored['512']['stage 3']['bad4']:.1f} % (disparities to "
                                       f"{row['largest_disparity']:.0f} px)")
    targets = (("cap", "<= 6 % (driving) / 10 % (motorcycle) wherever the range covers the scene"),
               ("row", "no cell worse than 1.5x the best of its row"),
               ("motorcycle128", "motorcycle at 128 px <= 9.9 %"),
               ("sgbm", "stage 2 better than SGBM in every cell"),
               ("large", "1536x1024 made for 512 px, at 512 px: <= 8 %"))
    measured = {"large": _row_made_for(report, 512, [1536, 1024]) is not None,
                "motorcycle128": 128 in report["search_ranges"]}
    return [(text, None if not measured.get(key, True) else not misses[key], "; ".join(misses[key]))
            for key, text in targets]


def _row_made_for(report: dict[str, Any], search_range: int, size: list[int]) -> dict[str, Any] | None:
    """The driving row at ``size`` made for ``search_range`` (rows come in search-range order)."""
    rows = [row for row in report["rows"] if row.get("kind") == "driving" and row["size"] == size]
    ranges = sorted(report["search_ranges"])
    return rows[ranges.index(search_range)] if search_range in ranges and len(rows) == len(ranges) else None


def format_targets(report: dict[str, Any]) -> str:
    lines = ["| target (stage-3 bad-4) | met | cells that miss |", "|---|---|---|"]
    verdicts = {True: "yes", False: "no", None: "not measured"}
    lines += [f"| {text} | {verdicts[met]} | {misses or '-'} |" for text, met, misses in matrix_targets(report)]
    return "\n".join(lines)


def plot_matrix(report: dict[str, Any], path: Path, *, method: str = "stage 3") -> None:
    """A heat map of ``method``'s bad-4 by row and search range, each cell labelled."""
    from ..evaluation.visualize import pyplot as load_pyplot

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


#: The input scales an accuracy table is measured at: the paper's F, H and Q.
CALIBRATION_SCALES = (1.0, 0.5, 0.25)
#: First seed of the calibration scenes (the matrix uses 5000, the anytime benchmark 8000).
CALIBRATION_SEED = 7000


def calibration_frames(*, size: tuple[int, int], search_range: int, frames: int, motorcycle_pair: bool = True
                       ) -> list[tuple[Frame, Benchmark]]:
    """What a table is measured on at ``search_range``: ``frames`` driving scenes and half as many
    (at least one) layered scenes at ``size``, made for disparities to ~90 % of the range, and the
    motorcycle pair (with its Middlebury scoring) where the range covers its disparities (60 px)."""
    width, height = size
    pairs: list[tuple[Frame, Benchmark]] = []
    for index, (kind, count) in enumerate((("driving", frames), ("layered", max(1, frames // 2)))):
        pairs += [(frame, "generic") for frame in scene_frames(
            kind, width, height, largest_disparity=SCENE_FILL * search_range, count=count,
            seed=CALIBRATION_SEED + 100 * index + search_range)]
    if motorcycle_pair:
        pair = motorcycle()
        if search_range >= np.nanmax(pair.ground_truth):  # a narrower range cannot find its disparities
            pairs.append((pair, Motorcycle.benchmark))
    return pairs


def dataset_frames(paths: Sequence[str]) -> list[tuple[Frame, Benchmark]]:
    """Every frame of each dataset at ``paths`` (anything ``hsm_eval`` reads), with its
    benchmark's scoring; a path that is no dataset fails before any frame is read."""
    from ..datasets import open_dataset

    opened = [open_dataset(path) for path in paths]
    return [(frame, dataset.benchmark) for dataset in opened for frame in dataset.frames()]


def calibrate(weights: Weights, *, search_ranges: Sequence[int], size: tuple[int, int], frames: int,
              scales: Sequence[float] = CALIBRATION_SCALES, metric: str = "bad4", motorcycle_pair: bool = True,
              datasets: Sequence[str] = (), command: str = "", progress: bool = True) -> AccuracyTable:
    """The accuracy table of ``weights`` (read from a file): the mean ``metric`` of every (scale, stage) at each
    search range over the frames of ``datasets`` (the user's own pairs with ground truth, the same
    frames at every range) or, without any, over :func:`calibration_frames` (``size``, ``frames``
    and ``motorcycle_pair`` choose those), with the precision ``auto`` resolves to here (what the
    node runs by default)."""
    from tqdm import tqdm

    if weights.sha256 is None:
        raise ValueError("an accuracy table is measured for a weights file; these weights have none")
    if not search_ranges or min(search_ranges) < 1 or frames < 1 or not scales:
        raise ValueError(f"need positive search ranges, frames >= 1 and scales, got {list(search_ranges)}, "
                         f"{frames}, {list(scales)}")
    bad = [scale for scale in scales if not 0 < scale <= 1]
    if bad:
        raise ValueError(f"scales must be in (0, 1], got {bad}")
    own = dataset_frames(datasets)
    if datasets and not own:
        raise ValueError(f"the datasets {list(datasets)} have no frames")
    base = StereoMatcher(weights=weights)
    errors: dict[int, dict[tuple[float, int], float]] = {}
    bar = tqdm(total=len(search_ranges) * len(scales), desc="calibration", unit="cell", disable=not progress)
    for search_range in sorted(search_ranges):
        pairs = own or calibration_frames(size=size, search_range=search_range, frames=frames,
                                          motorcycle_pair=motorcycle_pair)
        errors[search_range] = {}
        for scale in scales:
            # No warning: the table measures what a range costs, validated or not.
            matcher = base.with_search(max_disparity=search_range, scale=scale, confidence_threshold=0.0, warn=False)
            per_frame = [score([frame], matcher, benchmark=benchmark, sgbm=False) for frame, benchmark in pairs]
            for stage in STAGES[1:]:
                errors[search_range][(scale, stage)] = float(np.mean([scores[f"stage {stage}"][metric]
                                                                      for scores in per_frame]))
            bar.update(1)
    bar.close()
    width, height = size
    inputs = (f"{len(own)} pairs of {', '.join(datasets)} at every search range" if own else
              f"{frames} driving and {max(1, frames // 2)} layered synthetic scenes at {width}x{height} per search "
              f"range, made for disparities to {SCENE_FILL:.0%} of it" + (", and Middlebury motorcycle" if
                                                                          motorcycle_pair else ""))
    inputs += f"; {base.precision}, every ground-truth pixel, mean over frames"
    return AccuracyTable(weights_sha256=weights.sha256, metric=metric, errors=errors, inputs=inputs,
                         command=command)


def format_calibration(table: AccuracyTable) -> str:
    """The table as Markdown: one row per search range and scale, a column per stage."""
    lines = [f"{table.metric} per input scale and last stage ({table.inputs})", "",
             "| search range px | input scale | " + " | ".join(f"stage {stage}" for stage in STAGES[1:]) + " |",
             "|---|---|" + "---|" * len(STAGES[1:])]
    for search_range, entries in sorted(table.errors.items()):
        for scale in sorted({scale for scale, _ in entries}, reverse=True):
            cells = [f"{entries[(scale, stage)]:.2f}" if (scale, stage) in entries else "-" for stage in STAGES[1:]]
            lines.append(f"| {search_range} | {scale:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
