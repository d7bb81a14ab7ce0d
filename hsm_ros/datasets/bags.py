"""Our rosbag2 MCAP bags (``hsm_make_bag``, recordings with ``/ground_truth/disparity``) as a dataset."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np

from ..messages import (
    BagError,
    BagReader,
    StereoGeometry,
    decode_image,
    disparity_array,
    header_stamp_ns,
    stereo_geometry,
)
from ..topics import BAG_COMPRESSED_TOPICS, BAG_TOPICS
from .frame import Dataset, Frame


class Bag(Dataset):
    """Frames of a bag that has both images, both camera infos and ground truth for a stamp
    (see :func:`evaluation_frames`); named by their stamp in ns."""

    format = "rosbag2-mcap"
    layout = "a rosbag2 MCAP bag: a .mcap file, or a folder with metadata.yaml or *.mcap"

    @classmethod
    def recognises(cls, path: Path) -> bool:
        if path.is_file():
            return path.suffix == ".mcap"
        return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        yield from evaluation_frames(self.path, max_frames=max_frames)


def evaluation_frames(path: str | os.PathLike[str], *, max_frames: int | None = None) -> Iterator[Frame]:
    """Frames (RGB, named by their stamp in ns) of a bag that has both images (raw or
    compressed), both camera infos and ground truth for a stamp, the camera infos being the
    latest before it; BagError where the bag is damaged."""
    for pair in islice(stamped_pairs(path, ground_truth=True), max_frames):
        truth = disparity_array(pair.ground_truth, principal_point_offset=pair.geometry.principal_point_offset)
        yield Frame(name=str(pair.stamp), left=pair.left, right=pair.right, ground_truth=truth,
                    focal_length=pair.geometry.focal_length, baseline=pair.geometry.baseline)


@dataclass(frozen=True)
class StampedPair:
    """Both views of one stamp (ns) as uint8 RGB ``(H, W, 3)``, the geometry of the latest camera
    infos before it, and its decoded ground-truth DisparityImage (None unless asked for)."""

    stamp: int
    left: np.ndarray
    right: np.ndarray
    geometry: StereoGeometry
    ground_truth: Any | None


def stamped_pairs(path: str | os.PathLike[str], *, ground_truth: bool) -> Iterator[StampedPair]:
    """The stamps of a bag that have both images (raw or compressed) after both camera infos,
    and with ``ground_truth`` a ground-truth message too; without it the ground-truth topic is
    never decoded. BagError where the bag is damaged."""
    from ..matcher import as_rgb  # torch: only a reader of frames pays it

    pending: dict[int, dict[str, Any]] = {}
    infos: dict[str, Any] = {}
    info_sides = {BAG_TOPICS["left_info"]: "left", BAG_TOPICS["right_info"]: "right"}
    wanted = {BAG_TOPICS["left_image"]: "left", BAG_TOPICS["right_image"]: "right",
              BAG_COMPRESSED_TOPICS["left_image"]: "left", BAG_COMPRESSED_TOPICS["right_image"]: "right"}
    if ground_truth:
        wanted[BAG_TOPICS["ground_truth"]] = "truth"
    parts_needed = len(set(wanted.values()))
    with BagReader(path) as reader:
        for message in reader.messages([*wanted, *info_sides]):
            decoded = message.decode()
            if message.topic in info_sides:
                infos[info_sides[message.topic]] = decoded
                continue
            stamp = header_stamp_ns(decoded.header)
            parts = pending.setdefault(stamp, {})
            parts[wanted[message.topic]] = decoded
            if len(parts) < parts_needed or len(infos) < 2:
                continue
            del pending[stamp]
            left, right = (as_rgb(*decode_image(parts[side]), side) for side in ("left", "right"))
            yield StampedPair(stamp=stamp, left=left, right=right,
                              geometry=stereo_geometry(infos["left"], infos["right"]), ground_truth=parts.get("truth"))
        if reader.stopped_early:
            raise BagError(reader.stopped_early)
