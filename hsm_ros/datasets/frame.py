"""The one frame type every dataset reader yields, the reader base class, image-file helpers."""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import cv2
import numpy as np

#: Whose metric definitions a dataset is scored with (see :mod:`hsm_ros.evaluation.metrics`).
Benchmark = Literal["generic", "middlebury", "kitti"]


class DatasetError(ValueError):
    """A path that is not a dataset we read, or a dataset file that is missing or malformed."""


@dataclass(frozen=True)
class Frame:
    """One rectified pair with ground truth for the left view.

    ``left``, ``right``: uint8 RGB ``(H, W, 3)``. ``ground_truth``: float32 ``(H, W)`` disparity
    in pixels (``x_left - x_right``), NaN where unknown. ``nonoccluded``: bool ``(H, W)`` or None,
    True where the benchmark's non-occluded region is. ``foreground``: bool ``(H, W)`` or None
    (KITTI's object map). ``max_disparity``: the dataset's search-range hint in pixels (e.g.
    Middlebury's ``ndisp``) or None. ``focal_length`` (px) and ``baseline`` (m), when known, give
    depth ``f t / d`` for the depth-range metrics.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    ground_truth: np.ndarray
    nonoccluded: np.ndarray | None = None
    foreground: np.ndarray | None = None
    max_disparity: float | None = None
    focal_length: float | None = None
    baseline: float | None = None

    def __post_init__(self) -> None:
        check_views(self.name, self.left, self.right)
        size = self.left.shape[:2]
        if self.ground_truth.dtype != np.float32 or self.ground_truth.shape != size:
            raise DatasetError(f"{self.name}: ground truth must be float32 {size}, got "
                               f"{self.ground_truth.dtype} {self.ground_truth.shape}")
        for mask in ("nonoccluded", "foreground"):
            value = getattr(self, mask)
            if value is not None and (value.dtype != bool or value.shape != size):
                raise DatasetError(f"{self.name}: {mask} must be bool {size}, got {value.dtype} {value.shape}")
        if self.max_disparity is not None and not self.max_disparity > 0:
            raise DatasetError(f"{self.name}: max_disparity hint must be positive, got {self.max_disparity}")


def check_views(name: str, left: np.ndarray, right: np.ndarray) -> None:
    """DatasetError unless ``left`` and ``right`` are uint8 RGB ``(H, W, 3)`` of one size."""
    for view, image in (("left", left), ("right", right)):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DatasetError(f"{name}: {view} must be uint8 (H, W, 3), got {image.dtype} {image.shape}")
    if right.shape[:2] != left.shape[:2]:
        raise DatasetError(f"{name}: left {left.shape} and right {right.shape} differ in size")


class Dataset(ABC):
    """Frames of one dataset in a fixed order; subclasses say what layout they read."""

    #: Short format name shown in reports, e.g. ``"middlebury2014"``.
    format: ClassVar[str]
    #: Whose metrics score it.
    benchmark: ClassVar[Benchmark] = "generic"
    #: What :func:`~hsm_ros.datasets.open_dataset` looks for, for its error message.
    layout: ClassVar[str]

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    @classmethod
    @abstractmethod
    def recognises(cls, path: Path) -> bool:
        """Whether ``path`` has this format's layout (cheap: looks at names only)."""

    @abstractmethod
    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        """The dataset's frames in order, at most ``max_frames``."""

    def skipped(self) -> list[str]:
        """What the last :meth:`frames` gave up on while reading and why (a bag's stamps without
        a partner image, a camera info or ground truth); files of a folder are never skipped."""
        return []

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


def read_rgb(path: Path) -> np.ndarray:
    """An 8-bit image file as uint8 RGB ``(H, W, 3)`` (grey files are replicated)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: cannot read image")
    return np.ascontiguousarray(image[:, :, ::-1])


def read_unchanged(path: Path, *, dtype: type) -> np.ndarray:
    """A single-channel image file with its stored bit depth, which must be ``dtype``."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: cannot read image")
    if image.dtype != dtype or image.ndim != 2:
        raise DatasetError(f"{path}: expected a single-channel {np.dtype(dtype).name} image, got "
                           f"{image.dtype} {image.shape}")
    return image


def first_existing(directory: Path, names: tuple[str, ...]) -> Path | None:
    """The first of ``names`` that is a file in ``directory``, or None."""
    return next((directory / name for name in names if (directory / name).is_file()), None)
