"""Frames written in the KITTI 2015, Middlebury 2014 and plain folder layouts (what :class:`~.kitti.Kitti`,
:class:`~.middlebury.Middlebury2014` and :class:`~.folder.Folder` read): fixtures from synthetic frames, or a user's own
recordings put into a layout every tool here reads."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from .frame import DatasetError, Frame
from .kitti import DISPARITY_SCALE, LAYOUTS
from .pfm import write_pfm


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise DatasetError(f"{path}: cannot write image")


def lidar_like(ground_truth: np.ndarray, *, keep: float, rng: np.random.Generator) -> np.ndarray:
    """``ground_truth`` (float32 ``(H, W)`` px, NaN = unknown) with only a random ``keep`` share
    of its pixels known, the rest NaN: sparse like LiDAR points projected into the left view."""
    if not 0 < keep <= 1:
        raise ValueError(f"keep must be in (0, 1], got {keep}")
    return np.where(rng.uniform(size=ground_truth.shape) < keep, ground_truth, np.float32(np.nan)).astype(np.float32)


def write_kitti(frames: Iterable[Frame], root: str | os.PathLike[str], *, keep: float = 1.0, seed: int = 0) -> Path:
    """Frames as KITTI 2015 training data under ``root/training``: ``image_2``/``image_3``
    ``NNNNNN_10.png``, ``disp_occ_0`` (every known pixel) and, where a frame has a non-occlusion
    mask, ``disp_noc_0``, as uint16 PNGs of 256 x disparity, 0 = unknown. With ``keep`` < 1 only
    that share of the pixels keeps its ground truth (:func:`lidar_like`, drawn by ``seed``).
    Disparities must be below 256 px (the format's limit). Returns ``root``."""
    training = Path(root) / "training"
    left_dir, right_dir, occ_dir, noc_dir = (training / name for name in LAYOUTS[2015])
    rng = np.random.default_rng(seed)
    for number, frame in enumerate(frames):
        for directory in (left_dir, right_dir, occ_dir, noc_dir):
            directory.mkdir(parents=True, exist_ok=True)
        truth = lidar_like(frame.ground_truth, keep=keep, rng=rng) if keep < 1 else frame.ground_truth
        if np.nanmax(truth, initial=0.0) * DISPARITY_SCALE >= 65536:
            raise DatasetError(f"{frame.name}: disparities up to {np.nanmax(truth):.1f} px do not fit KITTI's "
                               f"uint16 PNG (below 256 px)")
        name = f"{number:06d}_10.png"
        _write_rgb(left_dir / name, frame.left)
        _write_rgb(right_dir / name, frame.right)
        masks = [(occ_dir, np.isfinite(truth))]
        if frame.nonoccluded is not None:
            masks.append((noc_dir, np.isfinite(truth) & frame.nonoccluded))
        for directory, known in masks:
            # Known pixels store at least 1 (0 is "unknown"), so a disparity under 1/256 px survives.
            stored = np.where(known, np.maximum(np.rint(np.nan_to_num(truth) * DISPARITY_SCALE), 1), 0)
            cv2.imwrite(str(directory / name), stored.astype(np.uint16))
    return Path(root)


def write_middlebury2014(frames: Iterable[Frame], root: str | os.PathLike[str], *, ndisp: int) -> Path:
    """Frames as Middlebury 2014 scenes ``root/<name>/``: ``im0.png``, ``im1.png``,
    ``disp0GT.pfm`` (inf = unknown), ``mask0nocc.png`` where a frame has a non-occlusion mask (255
    non-occluded, 128 occluded, 0 unknown) and ``calib.txt`` (``ndisp``; focal length in px and
    baseline in mm where the frame knows them, else 1). Returns ``root``."""
    root = Path(root)
    for frame in frames:
        scene = root / frame.name
        scene.mkdir(parents=True, exist_ok=True)
        _write_rgb(scene / "im0.png", frame.left)
        _write_rgb(scene / "im1.png", frame.right)
        write_pfm(scene / "disp0GT.pfm", np.where(np.isfinite(frame.ground_truth), frame.ground_truth, np.inf))
        if frame.nonoccluded is not None:
            mask = np.where(frame.nonoccluded, 255, 128) * np.isfinite(frame.ground_truth)
            cv2.imwrite(str(scene / "mask0nocc.png"), mask.astype(np.uint8))
        height, width = frame.ground_truth.shape
        focal = frame.focal_length or 1.0
        matrix = f"[{focal:g} 0 {(width - 1) / 2:g}; 0 {focal:g} {(height - 1) / 2:g}; 0 0 1]"
        (scene / "calib.txt").write_text(
            f"cam0={matrix}\ncam1={matrix}\ndoffs=0\nbaseline={(frame.baseline or 0.001) * 1000:g}\n"
            f"width={width}\nheight={height}\nndisp={ndisp}\n")
    return root


def write_folder(pairs: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]],
                 root: str | os.PathLike[str]) -> int:
    """``(name, left RGB, right RGB, ground truth or None)`` pairs as the plain folder layout
    (:class:`~.folder.Folder`, and ``hsm_train --adapt``/``--unlabeled``): ``left/NAME.png``,
    ``right/NAME.png`` and, where given, ``disparity/NAME.npy`` (float32, NaN = unknown);
    returns how many were written."""
    root = Path(root)
    count = 0
    for name, left, right, truth in pairs:
        for side, view in (("left", left), ("right", right)):
            (root / side).mkdir(parents=True, exist_ok=True)
            _write_rgb(root / side / f"{name}.png", view)
        if truth is not None:
            (root / "disparity").mkdir(parents=True, exist_ok=True)
            np.save(root / "disparity" / f"{name}.npy", truth.astype(np.float32))
        count += 1
    return count
