"""A plain folder of pairs: ``left/NAME.png``, ``right/NAME.png``, ``disparity/NAME.EXT``.

The ground truth ``disparity/NAME`` is ``.pfm`` (float, inf or NaN = unknown), ``.npy`` (float
array, non-finite = unknown) or a 16-bit ``.png`` of 256 x disparity with 0 = unknown (KITTI's
encoding). Left and right are any 8-bit image files OpenCV reads; pairs match by file stem.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .frame import Dataset, DatasetError, Frame, read_rgb
from .kitti import read_kitti_disparity
from .pfm import read_pfm

SUBFOLDERS = ("left", "right", "disparity")


def read_disparity_file(path: Path) -> np.ndarray:
    """Ground truth from ``.pfm``, ``.npy`` or 16-bit ``.png`` as float32, NaN = unknown."""
    if path.suffix == ".pfm":
        disparity, _ = read_pfm(path)
    elif path.suffix == ".npy":
        disparity = np.load(path, allow_pickle=False)
    elif path.suffix == ".png":
        return read_kitti_disparity(path)
    else:
        raise DatasetError(f"{path}: ground truth must be .pfm, .npy or 16-bit .png, got {path.suffix!r}")
    if disparity.ndim != 2 or disparity.dtype.kind != "f":
        raise DatasetError(f"{path}: ground truth must be a float (H, W) array, got {disparity.dtype} {disparity.shape}")
    disparity = disparity.astype(np.float32)
    disparity[~np.isfinite(disparity)] = np.nan
    return disparity


class Folder(Dataset):
    """Pairs in ``left/``, ``right/`` and ``disparity/``, in file-name order."""

    format = "folder"
    layout = "a folder: left/NAME.png, right/NAME.png, disparity/NAME.pfm|.npy|.png"

    @classmethod
    def recognises(cls, path: Path) -> bool:
        return all((path / name).is_dir() for name in SUBFOLDERS)

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        truths = {path.stem: path for path in sorted((self.path / "disparity").iterdir()) if path.is_file()}
        if not truths:
            raise DatasetError(f"{self.path / 'disparity'}: no ground-truth files")
        for stem in sorted(truths)[:max_frames]:
            views = []
            for side in ("left", "right"):
                matches = sorted((self.path / side).glob(f"{stem}.*"))
                if not matches:
                    raise DatasetError(f"{self.path / side}: no image named {stem}.* for {truths[stem]}")
                views.append(read_rgb(matches[0]))
            yield Frame(name=stem, left=views[0], right=views[1], ground_truth=read_disparity_file(truths[stem]))
