"""Middlebury stereo: the 2014 / v3 (MiddEval3) layout, the 2001 / 2003 layout, and the 2014
"Motorcycle" pair that scikit-image ships (``skimage:motorcycle``).

A path is one scene folder or a folder of scene folders (e.g. ``MiddEval3/trainingQ``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .frame import Dataset, DatasetError, Frame, first_existing, read_rgb, read_unchanged
from .pfm import read_pfm

CALIBRATION_KEYS = ("cam0", "cam1", "doffs", "baseline", "width", "height", "ndisp")
GROUND_TRUTH_2014 = ("disp0GT.pfm", "disp0.pfm")  # MiddEval3 names it disp0GT, the 2014 scenes disp0
#: 2001/2003 file names (left, right, ground truth) without extension, and the extensions tried.
NAMES_2003 = (("im2", "im6", "disp2"), ("scene1.row3.col3", "scene1.row3.col4", "truedisp.row3.col3"))
EXTENSIONS_2003 = (".png", ".ppm", ".pgm")
#: Ground-truth scale factors of the 2001/2003 scenes (stored value = factor x disparity).
SCALE_2003 = {"tsukuba": 16, "venus": 8, "sawtooth": 8, "map": 8, "barn1": 8, "barn2": 8, "bull": 8, "poster": 8,
              "teddy": 4, "cones": 4}
#: scikit-image's Motorcycle is the 2014 scene at quarter size: calib.txt's ndisp 280 / 4.
MOTORCYCLE_NDISP = 70.0


@dataclass(frozen=True)
class MiddleburyCalibration:
    """A 2014 / v3 ``calib.txt``: intrinsics ``cam0``/``cam1`` (3x3, px), ``doffs`` (px, the
    principal points' x difference, so depth Z = baseline f / (d + doffs)), ``baseline`` (mm), image ``width``/``height``, ``ndisp`` (a bound on the disparities), and any
    further keys (vmin, vmax, isint, dyavg, dymax) in ``extra``."""

    cam0: np.ndarray
    cam1: np.ndarray
    doffs: float
    baseline: float
    width: int
    height: int
    ndisp: int
    extra: dict[str, float] = field(default_factory=dict)


def parse_calibration(text: str, *, source: str = "calib.txt") -> MiddleburyCalibration:
    """Parse ``key=value`` lines; matrices are written ``[a b c; d e f; g h i]``."""
    values: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, equals, value = line.partition("=")
        if not equals:
            raise DatasetError(f"{source}:{number}: expected key=value, got {line!r}")
        values[key.strip()] = value.strip()
    missing = [key for key in CALIBRATION_KEYS if key not in values]
    if missing:
        raise DatasetError(f"{source}: missing {', '.join(missing)} (found {', '.join(values) or 'nothing'})")
    try:
        matrices = {key: _matrix(values[key]) for key in ("cam0", "cam1")}
        extra = {key: float(value) for key, value in values.items() if key not in CALIBRATION_KEYS}
        return MiddleburyCalibration(
            **matrices, doffs=float(values["doffs"]), baseline=float(values["baseline"]), width=int(values["width"]),
            height=int(values["height"]), ndisp=int(values["ndisp"]), extra=extra)
    except ValueError as error:
        raise DatasetError(f"{source}: {error}") from error


def _matrix(text: str) -> np.ndarray:
    rows = [row.split() for row in text.strip().removeprefix("[").removesuffix("]").split(";")]
    if [len(row) for row in rows] != [3, 3, 3]:
        raise ValueError(f"expected a 3x3 matrix [a b c; d e f; g h i], got {text!r}")
    return np.array(rows, dtype=np.float64)


def _scenes(path: Path, is_scene: Callable[[Path], bool]) -> list[Path]:
    """``[path]`` if it is a scene, else its scene subfolders in name order."""
    if is_scene(path):
        return [path]
    return sorted(child for child in path.iterdir() if child.is_dir() and is_scene(child)) if path.is_dir() else []


class Middlebury2014(Dataset):
    """Middlebury 2014 / v3: ``im0.png``, ``im1.png``, ``disp0GT.pfm`` (or ``disp0.pfm``; inf =
    unknown), optional ``mask0nocc.png`` (255 = non-occluded) and ``calib.txt`` (ndisp hint)."""

    format = "middlebury2014"
    benchmark = "middlebury"
    layout = "Middlebury 2014/v3: im0.png, im1.png, disp0GT.pfm or disp0.pfm (+ calib.txt, mask0nocc.png)"

    @staticmethod
    def _is_scene(path: Path) -> bool:
        return (path / "im0.png").is_file() and (path / "im1.png").is_file()

    @classmethod
    def recognises(cls, path: Path) -> bool:
        return bool(_scenes(path, cls._is_scene))

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        for scene in _scenes(self.path, self._is_scene)[:max_frames]:
            truth_path = first_existing(scene, GROUND_TRUTH_2014)
            if truth_path is None:
                raise DatasetError(f"{scene}: no ground truth ({' or '.join(GROUND_TRUTH_2014)})")
            truth, _ = read_pfm(truth_path)
            if truth.ndim != 2:
                raise DatasetError(f"{truth_path}: ground truth must have one channel, got shape {truth.shape}")
            truth[~np.isfinite(truth)] = np.nan
            mask_path = scene / "mask0nocc.png"
            calibration = None
            if (scene / "calib.txt").is_file():
                calibration = parse_calibration((scene / "calib.txt").read_text(), source=str(scene / "calib.txt"))
            yield Frame(
                name=scene.name, left=read_rgb(scene / "im0.png"), right=read_rgb(scene / "im1.png"),
                ground_truth=truth,
                nonoccluded=read_unchanged(mask_path, dtype=np.uint8) == 255 if mask_path.is_file() else None,
                max_disparity=float(calibration.ndisp) if calibration else None)


class Middlebury2003(Dataset):
    """Middlebury 2001 / 2003: ``im2`` / ``im6`` (or Tsukuba's ``scene1.row3.col3`` / ``col4``),
    8-bit ground truth ``disp2`` (``truedisp.row3.col3``) = factor x disparity, 0 = unknown;
    optional ``nonocc.png`` (255 = non-occluded). ``gt_scale`` is the factor; None = the known
    factor of the scene named by the folder (:data:`SCALE_2003`)."""

    format = "middlebury2003"
    benchmark = "middlebury"
    layout = ("Middlebury 2001/2003: im2 + im6 + disp2 (or scene1.row3.col3/col4 + truedisp.row3.col3), "
              ".png/.ppm/.pgm")

    def __init__(self, path: str | os.PathLike[str], *, gt_scale: float | None = None) -> None:
        super().__init__(path)
        if gt_scale is not None and not gt_scale > 0:
            raise DatasetError(f"gt_scale must be positive, got {gt_scale}")
        self.gt_scale = gt_scale

    @staticmethod
    def _files(scene: Path) -> tuple[Path, Path, Path] | None:
        for names in NAMES_2003:
            left, right, truth = (first_existing(scene, tuple(name + extension for extension in EXTENSIONS_2003))
                                  for name in names)
            if left and right and truth:
                return left, right, truth
        return None

    @classmethod
    def recognises(cls, path: Path) -> bool:
        return bool(_scenes(path, lambda scene: cls._files(scene) is not None))

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        for scene in _scenes(self.path, lambda scene: self._files(scene) is not None)[:max_frames]:
            files = self._files(scene)
            assert files is not None  # _scenes kept only the scenes that have all three files
            left, right, truth_path = files
            scale = self.gt_scale or SCALE_2003.get(scene.name.lower())
            if scale is None:
                raise DatasetError(f"{scene}: unknown scene {scene.name!r}, so its ground-truth scale factor is "
                                   f"unknown (known: {', '.join(SCALE_2003)}); pass gt_scale (hsm_eval --gt-scale)")
            stored = read_unchanged(truth_path, dtype=np.uint8)
            truth = np.where(stored > 0, stored.astype(np.float32) / np.float32(scale), np.float32(np.nan))
            mask_path = scene / "nonocc.png"
            yield Frame(name=scene.name, left=read_rgb(left), right=read_rgb(right), ground_truth=truth,
                        nonoccluded=read_unchanged(mask_path, dtype=np.uint8) == 255 if mask_path.is_file() else None)


class Motorcycle(Dataset):
    """scikit-image's copy of Middlebury 2014 "Motorcycle" (quarter size, 500x741), named
    ``skimage:motorcycle``; no non-occlusion mask ships with it."""

    format = "skimage-motorcycle"
    benchmark = "middlebury"
    layout = "the name skimage:motorcycle"
    NAME = "skimage:motorcycle"

    @classmethod
    def recognises(cls, path: Path) -> bool:
        return str(path) == cls.NAME

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        if max_frames == 0:
            return
        from skimage import data

        left, right, truth = data.stereo_motorcycle()
        truth = truth.astype(np.float32)
        truth[~np.isfinite(truth)] = np.nan
        yield Frame(name="motorcycle", left=left, right=right, ground_truth=truth, max_disparity=MOTORCYCLE_NDISP)
