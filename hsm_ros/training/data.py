"""Training data: frames on disk (a pool of rendered synthetic pairs, or any dataset's frames
stored once by :func:`store_frames`), a dataset that crops and augments them (augmentations in
:mod:`hsm_ros.training.augment`), and the sampler that weighs their sources."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler
from tqdm import tqdm

from ..datasets import Frame, Pair
from ..datasets.synthetic import driving_scene, layered_scene, stereo_rig
from ..datasets.textures import TextureLibrary, object_textures, use_texture_library
from ..inference.checkpoint import IMAGENET
from .augment import augment_pair, shared_chromatic
from .config import Augmentation, Crop
from .loss import valid_mask

POOL_BASELINE_M = 0.5


#: The smallest largest-disparity (px) of a rendered scene (see :func:`scene_max_disparity`).
SMALLEST_SCENE_DISPARITY = 8.0


def scene_max_disparity(rng: np.random.Generator, max_disparity: float) -> float:
    """A scene's largest disparity, log-uniform in ``[SMALLEST_SCENE_DISPARITY, max_disparity]``.

    The scaling augmentation fits each scene to a share of the batch's range, but only within
    the paper's scales [0.225, 1.2] and what the crop needs (at least 0.67 for a 512x256 crop of a
    768x512 pair): a pool whose scenes all reach the largest range could never fill 2-25 % of a
    256 px range, the way real scenes at the default range do."""
    low = min(SMALLEST_SCENE_DISPARITY, max_disparity)
    return float(math.exp(rng.uniform(math.log(low), math.log(max_disparity))))


def render_scene(rng: np.random.Generator, *, width: int, height: int, max_disparity: float,
                 driving_share: float = 0.2, mesh_share: float = 0.5) -> Frame:
    """One random training pair: from the mesh world (a ``mesh_share`` of draws; solids, shading,
    shadows, highlights: :func:`~hsm_ros.datasets.mesh_world.render_mesh_pair`) or the planar world,
    ``driving_share`` of either a street, with its largest disparity drawn by
    :func:`scene_max_disparity`."""
    if not 0 <= mesh_share <= 1 or not 0 <= driving_share <= 1:
        raise ValueError(f"mesh_share and driving_share must be in [0, 1], got {mesh_share}, {driving_share}")
    driving, largest = rng.uniform() < driving_share, scene_max_disparity(rng, max_disparity)
    if rng.uniform() < mesh_share:
        from ..datasets.mesh_world import render_mesh_pair  # trimesh and Embree load only where they are used

        return render_mesh_pair(rng, width=width, height=height, max_disparity=largest, driving_share=float(driving))
    if driving:
        focal_length, baseline, nearest_m = stereo_rig(width=width, height=height, max_disparity=largest)
        scene = driving_scene(rng=rng, nearest_m=nearest_m)
    else:
        focal_length, baseline = 0.8 * width, POOL_BASELINE_M
        scene = layered_scene(rng=rng, focal_length=focal_length, baseline=baseline, max_disparity=largest)
    return scene.render(width=width, height=height, focal_length=focal_length, baseline=baseline,
                        noise=float(rng.uniform(0.0, 2.0)), seed=int(rng.integers(1 << 30)))


#: A rendered pool's record of the photographs its scenes wear (see :func:`render_pool`).
POOL_TEXTURES = "textures.json"


def render_pool(directory: str | os.PathLike[str], *, count: int, width: int, height: int, max_disparity: float,
                seed: int, driving_share: float = 0.2, mesh_share: float = 0.5, textures: TextureLibrary | None = None,
                progress: bool = True) -> list[Path]:
    """Render ``count`` scenes (:func:`render_scene`) to ``directory/scene_<seed>_<i>.npz``
    (skipping ones already there, so an interrupted pool resumes), their photographs drawn from
    the scikit-image set and ``textures`` (a texture library, or None). ``directory/textures.json``
    records the library; resuming a pool with another one is a ValueError naming both."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    library_files = 0 if textures is None else len(textures.files)
    record = {"library": None if textures is None else str(textures.root),
              "digest": None if textures is None else textures.digest,
              "photographs": len(object_textures(with_surfaces=True)) + library_files}
    recorded = directory / POOL_TEXTURES
    if recorded.is_file() and (earlier := json.loads(recorded.read_text()))["digest"] != record["digest"]:
        raise ValueError(f"{directory} was rendered with the textures of {earlier['library'] or 'scikit-image alone'}, "
                         f"not {record['library'] or 'scikit-image alone'}: render into another pool")
    recorded.write_text(json.dumps(record, indent=1) + "\n")
    paths = []
    with use_texture_library(textures):
        for index in tqdm(range(count), desc=f"rendering {directory.name}", unit="scene", disable=not progress):
            path = directory / f"scene_{seed}_{index:05d}.npz"
            paths.append(path)
            if path.exists():
                continue
            frame = render_scene(np.random.default_rng([seed, index]), width=width, height=height,
                                 max_disparity=max_disparity, driving_share=driving_share, mesh_share=mesh_share)
            temporary = path.with_suffix(".tmp.npz")
            np.savez(temporary, left=frame.left, right=frame.right, disparity=frame.ground_truth)
            os.replace(temporary, path)
    return paths


#: Draws of crop and augmentation for one item before a frame is given up (see :class:`StereoPool`).
CROP_DRAWS = 20
#: Frame fields stored as scalars (NaN = None) in a frame file.
SCALAR_FIELDS = ("max_disparity", "focal_length", "baseline")
#: The list of a store's frames, written last: its presence says the store is complete.
STORE_INDEX = "frames.json"


def save_frame(path: Path, frame: Frame) -> None:
    """Write ``frame`` to ``path`` (.npz: ``left``, ``right``, ``disparity`` as a rendered pool's
    pairs, plus the masks and scalars the frame has), atomically."""
    arrays: dict[str, np.ndarray] = {"left": frame.left, "right": frame.right, "disparity": frame.ground_truth,
                                     "name": np.array(frame.name)}
    arrays.update({mask: getattr(frame, mask) for mask in ("nonoccluded", "foreground")
                   if getattr(frame, mask) is not None})
    arrays.update({field: np.array(getattr(frame, field)) for field in SCALAR_FIELDS
                   if getattr(frame, field) is not None})
    temporary = path.with_suffix(".tmp.npz")
    np.savez(temporary, **arrays)  # type: ignore[arg-type]  # numpy's stub: **kwds might bind allow_pickle
    os.replace(temporary, path)


def load_frame(path: Path) -> Frame:
    """A frame file of :func:`save_frame` or a rendered pool's pair (named by its file stem)."""
    with np.load(path) as data:
        optional: dict[str, Any] = {mask: data[mask] for mask in ("nonoccluded", "foreground") if mask in data}
        optional.update({field: float(data[field]) for field in SCALAR_FIELDS if field in data})
        return Frame(name=str(data["name"]) if "name" in data else path.stem, left=data["left"], right=data["right"],
                     ground_truth=data["disparity"].astype(np.float32), **optional)


def store_frames(frames: Iterable[Any], directory: Path, *, source: str, progress: bool = True,
                 save: Callable[[Path, Any], None] = save_frame,
                 nothing: str = "no frame with both images and ground truth") -> list[Path]:
    """Frames of ``source`` (a dataset path, for the record; :class:`Frame` objects saved by
    :func:`save_frame`, or :class:`Pair` objects by :func:`save_pair`) saved once by ``save`` to
    ``directory`` as ``frame_NNNNN.npz`` in their order, so training can draw any frame at any
    step (a bag is read from start to end only); a complete store of the same source is reused as
    it is. None at all: a ValueError, ``source: nothing``."""
    index = directory / STORE_INDEX
    if index.is_file():
        stored = json.loads(index.read_text())
        if stored["source"] == source:
            return [directory / name for name in stored["files"]]
    directory.mkdir(parents=True, exist_ok=True)
    files = []
    for number, frame in enumerate(tqdm(frames, desc=f"reading {source}", unit="frame", disable=not progress)):
        files.append(f"frame_{number:05d}.npz")
        save(directory / files[-1], frame)
    if not files:
        raise ValueError(f"{source}: {nothing}")
    index.write_text(json.dumps({"source": source, "files": files}, indent=1) + "\n")
    return [directory / name for name in files]


class StereoPool(Dataset):
    """Augmented random crops of frames on disk (see :func:`load_frame`). Items are keyed by
    ``(frame index, crop, search range)`` (see :class:`CropBatchSampler`) and are ``(left, right,
    disparity, search range)``: normalised views ``(3, *crop)`` and disparity ``crop`` in pixels,
    NaN where unknown (never 0: unknown pixels stay out of the loss). With ``augmentation`` the
    paper's augmentations are applied, the scaling one drawn so that the scene's disparities fill
    the batch's search range (see :func:`~hsm_ros.training.augment.augment_pair`).

    A crop in which less than ``min_known_fraction`` of the pixels have ground truth inside the
    search range (sparse LiDAR, a crop of sky) is drawn again, with new augmentations, up to
    :data:`CROP_DRAWS` times; then a ValueError names the frame. With ``exclude_occluded`` the
    pixels a frame marks occluded (its ``nonoccluded`` mask is False) are unknown too.
    """

    def __init__(self, paths: list[Path], *, augmentation: Augmentation | None, seed: int = 0,
                 min_known_fraction: float = 0.0, exclude_occluded: bool = False) -> None:
        if not paths:
            raise ValueError("the pool is empty")
        if not 0 <= min_known_fraction <= 1:
            raise ValueError(f"min_known_fraction must be in [0, 1], got {min_known_fraction}")
        self.paths = paths
        self.augmentation = augmentation
        self.seed = seed
        self.min_known_fraction = min_known_fraction
        self.exclude_occluded = exclude_occluded
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, key: tuple[int, Crop, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
        index, crop, search_range = key
        frame = load_frame(self.paths[index])
        disparity = frame.ground_truth
        if self.exclude_occluded and frame.nonoccluded is not None:
            disparity = np.where(frame.nonoccluded, disparity, np.float32(np.nan))
        best = 0.0
        for draw in range(CROP_DRAWS):
            rng = np.random.default_rng([self.seed, self.epoch, index] + ([draw] if draw else []))
            left, right, target_array = augment_pair(frame.left, frame.right, disparity, crop=crop,
                                                     augmentation=self.augmentation, rng=rng, search_range=search_range)
            target = torch.from_numpy(target_array)
            known = float(valid_mask(target, max_disparity=search_range).float().mean())
            if known >= self.min_known_fraction:
                return torch.from_numpy(IMAGENET(left)), torch.from_numpy(IMAGENET(right)), target, search_range
            best = max(best, known)
        raise ValueError(
            f"{self.paths[index]} ({frame.name}): in {CROP_DRAWS} draws of a {crop[1]}x{crop[0]} crop at a "
            f"{search_range} px range at most {100 * best:.2f} % of the pixels had ground truth, below "
            f"--min-known-fraction {self.min_known_fraction:g}; lower it, use larger crops or leave the frame out")


def save_pair(path: Path, pair: Pair) -> None:
    """Write the unlabeled ``pair`` to ``path`` (.npz: ``left``, ``right``, ``name``), atomically."""
    temporary = path.with_suffix(".tmp.npz")
    np.savez(temporary, left=pair.left, right=pair.right, name=np.array(pair.name))
    os.replace(temporary, path)


def load_pair(path: Path) -> Pair:
    """A pair file of :func:`save_pair`."""
    with np.load(path) as data:
        return Pair(name=str(data["name"]), left=data["left"], right=data["right"])


class PairPool(Dataset):
    """Random crops of unlabeled pairs on disk (:func:`save_pair`) for self-supervised training,
    keyed as :class:`StereoPool` is (see :class:`CropBatchSampler`); items are ``(left, right,
    search range)``, normalised views ``(3, *crop)``. Both views are cut by the same window (a
    frame smaller than the crop is padded as :func:`~hsm_ros.training.augment.pad_to_crop` pads)
    and, with ``augmentation.chromatic``, toned by the same brightness, gamma and contrast
    (:func:`~hsm_ros.training.augment.shared_chromatic`); nothing else changes either view, so
    a pixel and its match keep equal values (the photometric loss's model). Draws depend on
    ``(seed, epoch, index)``."""

    def __init__(self, paths: list[Path], *, augmentation: Augmentation, seed: int = 0) -> None:
        if not paths:
            raise ValueError("no unlabeled pairs to train on")
        self.paths = paths
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, key: tuple[int, Crop, int]) -> tuple[torch.Tensor, torch.Tensor, int]:
        index, crop, search_range = key
        pair = load_pair(self.paths[index])
        rng = np.random.default_rng([self.seed, self.epoch, index])
        unknown = np.full(pair.left.shape[:2], np.nan, np.float32)
        left, right, _ = augment_pair(pair.left, pair.right, unknown, crop=crop, augmentation=None, rng=rng)
        if self.augmentation.chromatic:
            left, right = shared_chromatic(left, right, rng, self.augmentation)
        return torch.from_numpy(IMAGENET(left)), torch.from_numpy(IMAGENET(right)), search_range


class SourceSampler(Sampler[int]):
    """Indices into the concatenated frames of several sources (``sizes[i]`` frames each), an
    epoch of ``sum(sizes)`` draws (at least ``min_draws``: one batch on every process) in which
    source ``i`` has the share ``weights[i] / sum(weights)``
    (a small set is resampled up, a large one down, as the paper brings every set to one size),
    each source's frames cycled in a shuffled order so none repeats before all have come.

    The order depends only on ``(seed, epoch)``; process ``rank`` of ``world_size`` takes every
    ``world_size``-th index of it, the same count on every process (DDP).
    """

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], *, seed: int, rank: int = 0,
                 world_size: int = 1, min_draws: int = 1) -> None:
        if not sizes or len(sizes) != len(weights) or min(sizes) < 1:
            raise ValueError(f"need one weight per source and at least one frame each, got sizes {list(sizes)} "
                             f"and weights {list(weights)}")
        if not all(math.isfinite(weight) and weight > 0 for weight in weights):
            raise ValueError(f"source weights must be positive, got {list(weights)}")
        if not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got {rank}, {world_size}")
        self.sizes, self.weights = list(sizes), list(weights)
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.total = max(sum(self.sizes), min_draws)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def draws(self) -> list[int]:
        """Draws per source in one epoch (largest remainders: they add up to the epoch's draws)."""
        total = self.total
        shares = [total * weight / sum(self.weights) for weight in self.weights]
        counts = [math.floor(share) for share in shares]
        for source in sorted(range(len(shares)), key=lambda i: counts[i] - shares[i])[: total - sum(counts)]:
            counts[source] += 1
        return counts

    def __len__(self) -> int:
        return self.total // self.world_size

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        offsets = np.cumsum([0, *self.sizes[:-1]])
        chosen = []
        for offset, size, count in zip(offsets, self.sizes, self.draws()):
            cycles: np.ndarray | list[int] = (
                np.concatenate([rng.permutation(size) for _ in range(-(-count // size))]) if count else [])
            chosen.append(offset + np.asarray(cycles[:count], dtype=np.int64))
        order = rng.permutation(np.concatenate(chosen))
        yield from (int(index) for index in order[self.rank::self.world_size][: len(self)])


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
