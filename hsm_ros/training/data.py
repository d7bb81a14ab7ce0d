"""Training data: a pool of rendered synthetic pairs on disk, and a dataset that crops and
augments them (augmentations in :mod:`hsm_ros.training.augment`)."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler
from tqdm import tqdm

from ..matcher import normalise
from ..synthetic import driving_scene, layered_scene, stereo_rig
from .augment import Augmentation, augment_pair

POOL_BASELINE_M = 0.5


def render_pool(directory: str | os.PathLike[str], *, count: int, width: int, height: int, max_disparity: float,
                seed: int, driving_share: float = 0.2, progress: bool = True) -> list[Path]:
    """Render ``count`` scenes to ``directory/scene_<seed>_<i>.npz`` (skipping ones already there,
    so an interrupted pool resumes). A ``driving_share`` of them are driving scenes, the rest
    generic layered scenes."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in tqdm(range(count), desc=f"rendering {directory.name}", unit="scene", disable=not progress):
        path = directory / f"scene_{seed}_{index:05d}.npz"
        paths.append(path)
        if path.exists():
            continue
        rng = np.random.default_rng([seed, index])
        if rng.uniform() < driving_share:
            focal_length, baseline, nearest_m = stereo_rig(width=width, height=height, max_disparity=max_disparity)
            scene = driving_scene(rng=rng, nearest_m=nearest_m)
        else:
            focal_length, baseline = 0.8 * width, POOL_BASELINE_M
            scene = layered_scene(rng=rng, focal_length=focal_length, baseline=baseline, max_disparity=max_disparity)
        frame = scene.render(width=width, height=height, focal_length=focal_length, baseline=baseline,
                             noise=float(rng.uniform(0.0, 2.0)), seed=int(rng.integers(1 << 30)))
        temporary = path.with_suffix(".tmp.npz")
        np.savez(temporary, left=frame.left, right=frame.right, disparity=frame.ground_truth)
        os.replace(temporary, path)
    return paths


#: One training crop, ``(height, width)`` pixels.
Crop = tuple[int, int]


class StereoPool(Dataset):
    """Augmented random crops of a rendered pool. Items are keyed by ``(scene index, crop,
    search range)`` (see :class:`CropBatchSampler`) and are ``(left, right, disparity, search
    range)``, disparity NaN where invalid. With ``augmentation`` the paper's augmentations are
    applied, the scaling one drawn so that the scene's disparities fill the batch's search range
    (see :func:`~hsm_ros.training.augment.augment_pair`)."""

    def __init__(self, paths: list[Path], *, augmentation: Augmentation | None, seed: int = 0) -> None:
        if not paths:
            raise ValueError("the pool is empty")
        self.paths = paths
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, key: tuple[int, Crop, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
        index, crop, search_range = key
        with np.load(self.paths[index]) as data:
            left, right, disparity = data["left"], data["right"], data["disparity"].astype(np.float32)
        rng = np.random.default_rng([self.seed, self.epoch, index])
        left, right, disparity = augment_pair(left, right, disparity, crop=crop, augmentation=self.augmentation,
                                              rng=rng, search_range=search_range)
        return normalise(left), normalise(right), torch.from_numpy(disparity), search_range


class CropBatchSampler(Sampler[list[tuple[int, Crop, int]]]):
    """Batches of ``batch_size`` indices from ``sampler`` (the last partial batch dropped), each
    batch paired with one crop drawn from ``crops`` and one search range from ``search_ranges``.

    Both depend only on ``(seed, epoch, batch number)``, so every DDP process draws the same ones
    at the same step and their batches stay the same shape. Training on several crop shapes
    keeps the coarse levels from learning the extent of one crop: a network trained on 192-row
    crops only (3 rows at 1/64) fell apart on 512-row images while it was fine on 256-row strips.
    Several search ranges do the same along disparity: weights trained at 128 px only (2 and 4
    bins at 1/64 and 1/32, every bin a border bin) failed at 256 px on the same scene.
    """

    def __init__(self, sampler: Sampler[int], *, batch_size: int, crops: Sequence[Crop], seed: int,
                 search_ranges: Sequence[int] = (128,), epoch: int = 0) -> None:
        if batch_size < 1 or not crops or not search_ranges:
            raise ValueError(f"need batch_size >= 1, at least one crop and one search range, got {batch_size}, "
                             f"{list(crops)}, {list(search_ranges)}")
        self.sampler = sampler
        self.batch_size = batch_size
        self.crops = list(crops)
        self.search_ranges = list(search_ranges)
        self.seed = seed
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.sampler) // self.batch_size  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[list[tuple[int, Crop, int]]]:
        batch: list[int] = []
        batch_number = 0
        for index in self.sampler:
            batch.append(index)
            if len(batch) == self.batch_size:
                rng = np.random.default_rng([self.seed, self.epoch, batch_number])
                crop = self.crops[int(rng.integers(len(self.crops)))]
                search_range = self.search_ranges[int(rng.integers(len(self.search_ranges)))]
                yield [(index, crop, search_range) for index in batch]
                batch, batch_number = [], batch_number + 1
