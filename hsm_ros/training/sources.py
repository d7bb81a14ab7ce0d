"""Where training frames come from: the synthetic pool and the user's datasets (any layout
:func:`hsm_ros.datasets.open_dataset` reads, bags included), each with a sampling weight, and the
held-out frames validation scores (a split of each dataset, or datasets of their own)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..datasets import Benchmark, DatasetError, Motorcycle, open_dataset, unlabeled_pairs
from .augment import resize_frame
from .data import load_frame, save_pair, store_frames
from .validation import ValidationSet

#: The label of the synthetic pool among the sources.
POOL = "pool"
#: Sub-directory of the run where the datasets' frames are stored for training.
FRAMES = "frames"


@dataclass(frozen=True)
class Source:
    """Frames training draws from: ``label`` (``"pool"`` or the dataset path as given),
    ``format`` and ``benchmark`` (whose metrics validate it), the sampling ``weight``, the frame
    files ``paths`` and the frames the validation split ``held_out`` (never in ``paths``)."""

    label: str
    format: str
    benchmark: Benchmark
    weight: float
    paths: tuple[Path, ...]
    held_out: tuple[Path, ...] = ()
    #: The factor the frames were resized by when stored (see :func:`~hsm_ros.training.augment.resize_frame`).
    resize: float = 1.0

    def describe(self) -> dict[str, object]:
        return {"label": self.label, "format": self.format, "benchmark": self.benchmark, "weight": self.weight,
                "frames": len(self.paths), "held_out": len(self.held_out), "resize": self.resize}


def check_dataset_path(path: str | os.PathLike[str], *, option: str) -> None:
    """A DatasetError naming ``option`` and ``path`` unless ``hsm_eval`` could read it (layout
    only, nothing is read); training on the Motorcycle pair is refused: it stays the yardstick."""
    try:
        dataset = open_dataset(path)
    except DatasetError as error:
        raise DatasetError(f"{option} {error}") from None
    if option == "--dataset" and isinstance(dataset, Motorcycle):
        raise ValueError(f"--dataset {path}: the Motorcycle pair is the accuracy yardstick, never training data")


def split_frames(count: int, *, fraction: float, seed: int, label: str) -> tuple[list[int], list[int]]:
    """``(training, held out)`` frame numbers of a source of ``count`` frames: ``round(fraction
    count)`` of them (at least 1) held out, drawn by ``seed`` alone; both in ascending order."""
    held = max(1, round(fraction * count))
    if held >= count:
        raise ValueError(f"--validation-split {fraction:g} leaves no training frame in {label} ({count} frames)")
    chosen = set(np.random.default_rng(seed).permutation(count)[:held].tolist())
    return [n for n in range(count) if n not in chosen], sorted(chosen)


def check_known(paths: list[Path], *, min_known_fraction: float, label: str) -> None:
    """A ValueError naming the frame whose share of pixels with ground truth is below
    ``min_known_fraction`` over the whole frame (no crop of it could have enough)."""
    for path in paths:
        frame = load_frame(path)
        known = float(np.isfinite(frame.ground_truth).mean())
        if known < min_known_fraction:
            raise ValueError(f"{label}: frame {frame.name} has ground truth at {100 * known:.2f} % of its pixels, "
                             f"below --min-known-fraction {min_known_fraction:g}")


def dataset_sources(datasets: tuple[str, ...], weights: tuple[float, ...], *, out: Path, validation_split: float,
                    seed: int, min_known_fraction: float, resizes: tuple[float, ...] = (),
                    progress: bool = True) -> list[Source]:
    """One :class:`Source` per dataset path, its frames resized by its factor in ``resizes``
    (empty = 1 each; :func:`~hsm_ros.training.augment.resize_frame`) and stored under
    ``out/frames/NN`` (reused when a run resumes with the same factor), ``validation_split`` of
    them held out (held-out frames are resized alike)."""
    sources = []
    for number, (path, weight, factor) in enumerate(zip(datasets, weights, resizes or (1.0,) * len(datasets))):
        dataset = open_dataset(path)
        frames = (resize_frame(frame, factor) for frame in dataset.frames())
        label = str(path) if factor == 1 else f"{path}, resized by {factor:g}"
        stored = store_frames(frames, out / FRAMES / f"{number:02d}", source=label, progress=progress)
        training, held_out = (list(range(len(stored))), []) if validation_split == 0 else split_frames(
            len(stored), fraction=validation_split, seed=seed, label=path)
        paths = [stored[n] for n in training]
        check_known(paths, min_known_fraction=min_known_fraction, label=path)
        sources.append(Source(label=path, format=dataset.format, benchmark=dataset.benchmark, weight=weight,
                              paths=tuple(paths), held_out=tuple(stored[n] for n in held_out), resize=factor))
    return sources


def pair_sources(paths: tuple[str, ...], *, out: Path, validation_split: float, seed: int,
                 progress: bool = True) -> list[Source]:
    """One :class:`Source` of unlabeled pairs per path (:func:`~hsm_ros.datasets.unlabeled_pairs`:
    the views only, ground truth never opened), stored under ``out/frames/aNN`` as
    :func:`~hsm_ros.training.data.save_pair` files (reused when a run resumes), weight 1 each,
    ``validation_split`` of each path's pairs (at least one; none where it is 0) held out."""
    sources = []
    for number, path in enumerate(paths):
        stored = store_frames(unlabeled_pairs(path), out / FRAMES / f"a{number:02d}", source=str(path),
                              progress=progress, save=save_pair, nothing="no stereo pair with both views")
        training, held_out = (list(range(len(stored))), []) if validation_split == 0 else split_frames(
            len(stored), fraction=validation_split, seed=seed, label=path)
        sources.append(Source(label=path, format="unlabeled pairs", benchmark="generic", weight=1.0,
                              paths=tuple(stored[n] for n in training), held_out=tuple(stored[n] for n in held_out)))
    return sources


def pool_source(pool: Path, *, weight: float) -> Source:
    """The rendered synthetic pairs in ``pool`` (``*.npz``)."""
    return Source(label=POOL, format="hsm_ros.datasets.synthetic layered + driving", benchmark="generic", weight=weight,
                  paths=tuple(sorted(pool.glob("*.npz"))))


def validation_sets(*, pool: Path | None, pool_frames: int, sources: list[Source], datasets: tuple[str, ...],
                    frames: int, out: Path, progress: bool = True) -> list[ValidationSet]:
    """What each validation scores: the first ``pool_frames`` of ``pool`` (inside each range),
    each source's held-out frames, and each of ``datasets`` (stored under ``out/frames/vNN``),
    at most ``frames`` of each dataset."""
    sets = []
    if pool is not None and (pool_paths := sorted(pool.glob("*.npz"))[:pool_frames]):
        sets.append(ValidationSet(label=POOL, benchmark="generic", within_range=True,
                                  frames=tuple(load_frame(path) for path in pool_paths)))
    for source in sources:
        if source.held_out:
            sets.append(ValidationSet(label=f"{source.label} (held out)", benchmark=source.benchmark,
                                      frames=tuple(load_frame(path) for path in source.held_out[:frames])))
    for number, path in enumerate(datasets):
        dataset = open_dataset(path)
        stored = store_frames(dataset.frames(max_frames=frames), out / FRAMES / f"v{number:02d}",
                              source=f"{path}, first {frames} frames", progress=progress)
        sets.append(ValidationSet(label=path, benchmark=dataset.benchmark,
                                  frames=tuple(load_frame(stored_path) for stored_path in stored)))
    return sets
