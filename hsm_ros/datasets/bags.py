"""Our rosbag2 MCAP bags (``hsm_make_bag``, recordings with ``/ground_truth/disparity``) as a dataset."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..messages import BagError, BagReader, decode_image, disparity_array, header_stamp_ns, stereo_geometry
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
    with BagReader(path) as reader:
        yield from _frames(reader, max_frames=max_frames)
        if reader.stopped_early:
            raise BagError(reader.stopped_early)


def _frames(reader: BagReader, *, max_frames: int | None) -> Iterator[Frame]:
    from ..matcher import as_rgb  # torch: only a reader of frames pays it

    pending: dict[int, dict[str, Any]] = {}
    infos: dict[str, Any] = {}
    produced = 0
    info_sides = {BAG_TOPICS["left_info"]: "left", BAG_TOPICS["right_info"]: "right"}
    wanted = {BAG_TOPICS["left_image"]: "left", BAG_TOPICS["right_image"]: "right", BAG_TOPICS["ground_truth"]: "truth",
              BAG_COMPRESSED_TOPICS["left_image"]: "left", BAG_COMPRESSED_TOPICS["right_image"]: "right"}
    for message in reader.messages([*wanted, *info_sides]):
        decoded = message.decode()
        if message.topic in info_sides:
            infos[info_sides[message.topic]] = decoded
            continue
        stamp = header_stamp_ns(decoded.header)
        parts = pending.setdefault(stamp, {})
        parts[wanted[message.topic]] = decoded
        if len(parts) < 3 or len(infos) < 2:
            continue
        del pending[stamp]
        left, right = (as_rgb(*decode_image(parts[side]), side) for side in ("left", "right"))
        geometry = stereo_geometry(infos["left"], infos["right"])
        truth = disparity_array(parts["truth"], principal_point_offset=geometry.principal_point_offset)
        yield Frame(name=str(stamp), left=left, right=right, ground_truth=truth, focal_length=geometry.focal_length,
                    baseline=geometry.baseline)
        produced += 1
        if max_frames is not None and produced >= max_frames:
            return
