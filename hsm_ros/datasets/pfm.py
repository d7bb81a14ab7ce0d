"""Portable Float Map (PFM) files, as Middlebury and Scene Flow store disparities.

Layout: a line ``PF`` (3 channels) or ``Pf`` (1 channel), a line ``WIDTH HEIGHT``, a line with
the scale, then float32 samples row by row from the BOTTOM row up. The scale's sign gives the
byte order (negative = little-endian, positive = big-endian); its magnitude is informational
(Middlebury writes ``-1``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .frame import DatasetError


class PfmError(DatasetError):
    """A file that is not a well-formed PFM image (a dataset error wherever a reader meets it)."""


def read_pfm(path: str | os.PathLike[str]) -> tuple[np.ndarray, float]:
    """``(image, scale)``: float32 ``(H, W)`` or ``(H, W, 3)`` top row first, and ``|scale|``."""
    path = Path(path)
    with open(path, "rb") as stream:
        header = [stream.readline() for _ in range(3)]
        payload = stream.read()
    magic = header[0].strip()
    if magic not in (b"PF", b"Pf"):
        raise PfmError(f"{path}: not a PFM file (first line {header[0][:20]!r}, expected b'PF' or b'Pf')")
    try:
        width, height = (int(value) for value in header[1].split())
        scale = float(header[2])
    except ValueError as error:
        raise PfmError(f"{path}: bad PFM header {header[1:]!r}: {error}") from error
    if width <= 0 or height <= 0 or scale == 0:
        raise PfmError(f"{path}: bad PFM header: size {width}x{height}, scale {scale} (need positive size, scale != 0)")
    channels = 3 if magic == b"PF" else 1
    expected = width * height * channels * 4
    if len(payload) < expected:
        raise PfmError(f"{path}: {len(payload)} bytes of samples, {width}x{height}x{channels} float32 needs {expected}")
    samples = np.frombuffer(payload[:expected], dtype="<f4" if scale < 0 else ">f4")
    image = samples.reshape(height, width, channels)[::-1].astype(np.float32)
    return (image[:, :, 0] if channels == 1 else image), abs(scale)


def write_pfm(path: str | os.PathLike[str], image: np.ndarray, *, scale: float = 1.0, little_endian: bool = True
              ) -> Path:
    """Write float ``(H, W)`` or ``(H, W, 3)`` ``image`` (top row first) as PFM; ``scale`` > 0."""
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise PfmError(f"PFM holds (H, W) or (H, W, 3) images, got shape {image.shape}")
    if not scale > 0:
        raise PfmError(f"scale must be positive (its sign is the byte order), got {scale}")
    path = Path(path)
    height, width = image.shape[:2]
    samples = np.ascontiguousarray(image[::-1], dtype="<f4" if little_endian else ">f4")
    magic = b"PF" if image.ndim == 3 else b"Pf"
    signed = -scale if little_endian else scale
    path.write_bytes(magic + f"\n{width} {height}\n{signed:g}\n".encode() + samples.tobytes())
    return path
