"""A bag's frames with ground truth; the scoring itself is :mod:`hsm_ros.evaluation.report` (a bag
is one of its datasets)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any


from ..datasets.frame import Frame
from ..matcher import as_rgb
from ..ros.compressed import decode_image
from ..ros.convert import disparity_array, header_stamp_ns, stereo_geometry
from .io import BagError, BagReader
from .make import COMPRESSED_TOPICS, TOPICS


def evaluation_frames(path: str | os.PathLike[str], *, max_frames: int | None = None) -> Iterator[Frame]:
    """Frames (RGB, named by their stamp in ns) of a bag that has both images, both camera infos
    and ground truth for a stamp; BagError where the bag is damaged."""
    with BagReader(path) as reader:
        yield from _frames(reader, max_frames=max_frames)
        if reader.stopped_early:
            raise BagError(reader.stopped_early)


def _frames(reader: BagReader, *, max_frames: int | None) -> Iterator[Frame]:
    pending: dict[int, dict[str, Any]] = {}
    infos: dict[str, Any] = {}
    produced = 0
    wanted = {TOPICS["left_image"]: "left", TOPICS["right_image"]: "right", TOPICS["ground_truth"]: "truth",
              COMPRESSED_TOPICS["left_image"]: "left", COMPRESSED_TOPICS["right_image"]: "right"}
    for message in reader.messages([*wanted, TOPICS["left_info"], TOPICS["right_info"]]):
        decoded = message.decode()
        if message.topic in (TOPICS["left_info"], TOPICS["right_info"]):
            infos["left" if message.topic == TOPICS["left_info"] else "right"] = decoded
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
