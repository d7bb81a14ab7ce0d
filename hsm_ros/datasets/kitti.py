"""KITTI stereo 2012 and 2015: the ``training`` folder (or the folder above it).

2015: ``image_2`` / ``image_3`` (left / right), ``disp_occ_0`` (all pixels) and ``disp_noc_0``
(non-occluded), ``obj_map`` (0 = background, > 0 = a car: the foreground). 2012: ``colored_0``
/ ``colored_1``, ``disp_occ`` and ``disp_noc``, no object map. Disparities are uint16 PNGs of
256 x disparity, 0 = unknown; only the reference frames ``*_10.png`` have ground truth.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .frame import Dataset, DatasetError, Frame, read_rgb, read_unchanged

#: (left, right, all-pixel disparity, non-occluded disparity) folder names per year.
LAYOUTS = {2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"), 2012: ("colored_0", "colored_1", "disp_occ",
                                                                               "disp_noc")}
DISPARITY_SCALE = 256.0


def read_kitti_disparity(path: Path) -> np.ndarray:
    """A KITTI disparity PNG as float32 pixels, NaN where the stored value is 0 (unknown)."""
    stored = read_unchanged(path, dtype=np.uint16)
    return np.where(stored > 0, stored.astype(np.float32) / np.float32(DISPARITY_SCALE), np.float32(np.nan))


class Kitti(Dataset):
    """KITTI 2012 or 2015 training data (the year is told by the folder names)."""

    format = "kitti"
    benchmark = "kitti"
    layout = ("KITTI 2015: [training/]image_2, image_3, disp_occ_0 (+ disp_noc_0, obj_map); "
              "KITTI 2012: [training/]colored_0, colored_1, disp_occ (+ disp_noc)")

    @staticmethod
    def _root_and_year(path: Path) -> tuple[Path, int] | None:
        for root in (path, path / "training"):
            for year, (left, right, truth, _) in LAYOUTS.items():
                if all((root / name).is_dir() for name in (left, right, truth)):
                    return root, year
        return None

    @classmethod
    def recognises(cls, path: Path) -> bool:
        return cls._root_and_year(path) is not None

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        found = self._root_and_year(self.path)
        if found is None:
            raise DatasetError(f"{self.path}: not a KITTI folder ({self.layout})")
        root, year = found
        left_dir, right_dir, truth_dir, noc_dir = (root / name for name in LAYOUTS[year])
        names = sorted(path.name for path in truth_dir.glob("*_10.png"))
        if not names:
            raise DatasetError(f"{truth_dir}: no ground-truth files *_10.png")
        for name in names[:max_frames]:
            truth = read_kitti_disparity(truth_dir / name)
            nonoccluded = None
            if (noc_dir / name).is_file():
                nonoccluded = np.isfinite(read_kitti_disparity(noc_dir / name))
            foreground = None
            if (root / "obj_map" / name).is_file():
                foreground = read_unchanged(root / "obj_map" / name, dtype=np.uint8) > 0
            yield Frame(name=name.removesuffix(".png"), left=read_rgb(left_dir / name), right=read_rgb(right_dir / name),
                        ground_truth=truth, nonoccluded=nonoccluded, foreground=foreground)
