"""Unlabeled stereo pairs, for self-supervised fine-tuning: left and right views only, the
ground truth of a labelled dataset never opened.

:func:`unlabeled_pairs` reads a plain folder ``left/NAME.*`` + ``right/NAME.*`` (the same stem
on both sides; a ``disparity/`` folder beside them is ignored) or any dataset
:func:`~hsm_ros.datasets.open_dataset` recognises, told by the same layouts in the same order.
KITTI yields every image its left folder shares with its right one (``*_10`` and ``*_11``);
bags yield every stamp with both images after both camera infos, with or without ground truth.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from .bags import Bag, stamped_pairs
from .folder import Folder
from .frame import Dataset, DatasetError, check_views, read_rgb
from .kitti import LAYOUTS, Kitti
from .middlebury import MOTORCYCLE_NDISP, Middlebury2003, Middlebury2014, Motorcycle, _scenes, parse_calibration

#: What a plain folder of unlabeled pairs holds.
PAIR_FOLDER_LAYOUT = "a folder: left/NAME.png, right/NAME.png (any image files OpenCV reads)"


@dataclass(frozen=True)
class Pair:
    """One rectified pair without ground truth: ``left``, ``right`` uint8 RGB ``(H, W, 3)``;
    ``max_disparity`` (px), ``focal_length`` (px) and ``baseline`` (m) where the source says."""

    name: str
    left: np.ndarray
    right: np.ndarray
    max_disparity: float | None = None
    focal_length: float | None = None
    baseline: float | None = None

    def __post_init__(self) -> None:
        check_views(self.name, self.left, self.right)


def unlabeled_pairs(path: str | os.PathLike[str], *, max_pairs: int | None = None) -> Iterator[Pair]:
    """The pairs at ``path`` in the source's order, at most ``max_pairs``; the layout is told
    now (DatasetError naming what was looked for), the files are read as the pairs are drawn."""
    path = Path(path)
    if not Motorcycle.recognises(path) and not path.exists():
        raise DatasetError(f"{path}: no such bag or dataset")
    dataset = next((kind for kind in READERS if kind.recognises(path)), None)
    if dataset is None:
        if not _is_pair_folder(path):
            looked_for = "".join(f"\n  - {kind.layout}" for kind in READERS)
            raise DatasetError(f"{path}: no stereo pairs; looked for\n  - {PAIR_FOLDER_LAYOUT}{looked_for}")
        return islice(_folder_pairs(path), max_pairs)
    return islice(READERS[dataset](path), max_pairs)


def _is_pair_folder(path: Path) -> bool:
    return (path / "left").is_dir() and (path / "right").is_dir()


def _folder_pairs(path: Path) -> Iterator[Pair]:
    rights = {file.stem: file for file in sorted((path / "right").iterdir()) if file.is_file()}
    for left in sorted((path / "left").iterdir()):
        if left.is_file() and left.stem in rights:
            yield Pair(name=left.stem, left=read_rgb(left), right=read_rgb(rights[left.stem]))


def _kitti_pairs(path: Path) -> Iterator[Pair]:
    found = Kitti._root_and_year(path)
    if found is None:
        raise DatasetError(f"{path}: not a KITTI folder ({Kitti.layout})")
    root, year = found
    left_dir, right_dir = (root / name for name in LAYOUTS[year][:2])
    for left in sorted(left_dir.glob("*.png")):
        if (right_dir / left.name).is_file():
            yield Pair(name=left.stem, left=read_rgb(left), right=read_rgb(right_dir / left.name))


def _middlebury2014_pairs(path: Path) -> Iterator[Pair]:
    for scene in _scenes(path, Middlebury2014._is_scene):
        calibration = scene / "calib.txt"
        ndisp = parse_calibration(calibration.read_text(), source=str(calibration)).ndisp \
            if calibration.is_file() else None
        yield Pair(name=scene.name, left=read_rgb(scene / "im0.png"), right=read_rgb(scene / "im1.png"),
                   max_disparity=float(ndisp) if ndisp else None)


def _middlebury2003_pairs(path: Path) -> Iterator[Pair]:
    for scene in _scenes(path, lambda scene: Middlebury2003._files(scene) is not None):
        files = Middlebury2003._files(scene)
        assert files is not None  # _scenes kept only the scenes that have all three files
        left, right, _ = files  # the third, the ground truth, is never opened
        yield Pair(name=scene.name, left=read_rgb(left), right=read_rgb(right))


def _motorcycle_pairs(_: Path) -> Iterator[Pair]:
    from skimage import data

    # The views only: data.stereo_motorcycle() would load the ground truth as well.
    yield Pair(name="motorcycle", left=read_rgb(Path(data.data_dir) / "motorcycle_left.png"),
               right=read_rgb(Path(data.data_dir) / "motorcycle_right.png"), max_disparity=MOTORCYCLE_NDISP)


def _bag_pairs(path: Path) -> Iterator[Pair]:
    for pair in stamped_pairs(path, ground_truth=False):
        yield Pair(name=str(pair.stamp), left=pair.left, right=pair.right, focal_length=pair.geometry.focal_length,
                   baseline=pair.geometry.baseline)


#: The pair reader of each format :func:`~hsm_ros.datasets.open_dataset` tells, in its order
#: (:data:`~hsm_ros.datasets.FORMATS`): the first whose layout matches reads the path.
READERS: dict[type[Dataset], Callable[[Path], Iterator[Pair]]] = {
    Motorcycle: _motorcycle_pairs, Bag: _bag_pairs, Middlebury2014: _middlebury2014_pairs, Kitti: _kitti_pairs,
    Middlebury2003: _middlebury2003_pairs, Folder: _folder_pairs,
}
