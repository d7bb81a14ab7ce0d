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
    BagMessage,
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
    """Both views of one stamp (ns) as uint8 RGB ``(H, W, 3)``, the left image's header (stamp and
    optical frame), the latest camera infos before it and their geometry, and its decoded
    ground-truth DisparityImage (None unless asked for); messages as rosbags decodes them."""

    stamp: int
    left: np.ndarray
    right: np.ndarray
    header: Any
    left_info: Any
    right_info: Any
    geometry: StereoGeometry
    ground_truth: Any | None


class StampPairing:
    """Pairs a bag's messages by stamp as hsm_node pairs its inputs: both images (raw or
    compressed) of a stamp, and with ``ground_truth`` its ground-truth message too, with the
    latest camera infos of both sides before them; without ``ground_truth`` that topic is never
    decoded. Feed it the messages of :attr:`topics` in log-time order (:meth:`add`)."""

    def __init__(self, *, ground_truth: bool) -> None:
        self._infos: dict[str, Any] = {}
        self._pending: dict[int, dict[str, Any]] = {}
        self._info_sides = {BAG_TOPICS["left_info"]: "left", BAG_TOPICS["right_info"]: "right"}
        self._wanted = {BAG_TOPICS["left_image"]: "left", BAG_TOPICS["right_image"]: "right",
                        BAG_COMPRESSED_TOPICS["left_image"]: "left", BAG_COMPRESSED_TOPICS["right_image"]: "right"}
        if ground_truth:
            self._wanted[BAG_TOPICS["ground_truth"]] = "truth"
        self._parts_needed = len(set(self._wanted.values()))
        #: The topics :meth:`add` reads.
        self.topics = [*self._wanted, *self._info_sides]

    def add(self, message: BagMessage) -> StampedPair | None:
        """The pair ``message`` completes, else None (messages of other topics are ignored);
        BagError for a message that cannot be decoded, InputError for images or camera infos the
        pair cannot use (the stamp's other parts are then dropped)."""
        from ..matcher import as_rgb  # torch: only a reader of frames pays it

        if message.topic in self._info_sides:
            self._infos[self._info_sides[message.topic]] = message.decode()
            return None
        role = self._wanted.get(message.topic)
        if role is None:
            return None
        decoded = message.decode()
        stamp = header_stamp_ns(decoded.header)
        parts = self._pending.setdefault(stamp, {})
        parts[role] = decoded
        if len(parts) < self._parts_needed or len(self._infos) < 2:
            return None
        del self._pending[stamp]
        left, right = (as_rgb(*decode_image(parts[side]), side) for side in ("left", "right"))
        left_info, right_info = self._infos["left"], self._infos["right"]
        return StampedPair(stamp=stamp, left=left, right=right, header=parts["left"].header, left_info=left_info,
                           right_info=right_info, geometry=stereo_geometry(left_info, right_info),
                           ground_truth=parts.get("truth"))


def stamped_pairs(path: str | os.PathLike[str], *, ground_truth: bool) -> Iterator[StampedPair]:
    """The pairs of a bag (:class:`StampPairing`) in log-time order; BagError where the bag is damaged."""
    pairing = StampPairing(ground_truth=ground_truth)
    with BagReader(path) as reader:
        for message in reader.messages(pairing.topics):
            pair = pairing.add(message)
            if pair is not None:
                yield pair
        if reader.stopped_early:
            raise BagError(reader.stopped_early)
