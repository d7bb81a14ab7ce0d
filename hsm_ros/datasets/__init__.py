"""Stereo datasets with ground truth, read into one :class:`Frame` type (no ROS below the bag
reader, no model): Middlebury 2014/v3 and 2001/2003, KITTI 2012/2015, a plain folder, our bags,
and scikit-image's Middlebury Motorcycle pair. :func:`open_dataset` tells the format by layout;
:func:`unlabeled_pairs` reads the views alone (and plain left/right folders), never the ground truth.
"""

from __future__ import annotations

import os
from pathlib import Path

from .bags import Bag
from .folder import Folder, read_disparity_file
from .frame import Benchmark, Dataset, DatasetError, Frame
from .kitti import Kitti, read_kitti_disparity
from .middlebury import Middlebury2003, Middlebury2014, MiddleburyCalibration, Motorcycle, parse_calibration
from .pairs import Pair, unlabeled_pairs
from .pfm import PfmError, read_pfm, write_pfm

#: Tried in this order; the first whose layout matches reads the path.
FORMATS: tuple[type[Dataset], ...] = (Motorcycle, Bag, Middlebury2014, Kitti, Middlebury2003, Folder)

__all__ = [
    "FORMATS", "Bag", "Benchmark", "Dataset", "DatasetError", "Folder", "Frame", "Kitti", "Middlebury2003",
    "Middlebury2014", "MiddleburyCalibration", "Motorcycle", "Pair", "PfmError", "open_dataset", "parse_calibration",
    "read_disparity_file", "read_kitti_disparity", "read_pfm", "unlabeled_pairs", "write_pfm",
]


def open_dataset(path: str | os.PathLike[str], *, gt_scale: float | None = None) -> Dataset:
    """The dataset at ``path`` (a file, a folder, or ``skimage:motorcycle``), its format told by
    its layout; ``gt_scale`` is the ground-truth factor of Middlebury 2001/2003 scenes that
    :data:`~hsm_ros.datasets.middlebury.SCALE_2003` does not know."""
    path = Path(path)
    if not Motorcycle.recognises(path) and not path.exists():
        raise DatasetError(f"{path}: no such bag or dataset")
    for dataset in FORMATS:
        if dataset.recognises(path):
            return Middlebury2003(path, gt_scale=gt_scale) if dataset is Middlebury2003 else dataset(path)
    looked_for = "".join(f"\n  - {dataset.layout}" for dataset in FORMATS)
    raise DatasetError(f"{path}: not a dataset hsm_eval reads; looked for{looked_for}")
