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
    GivenUp,
    InputPair,
    PairingSettings,
    Side,
    StereoGeometry,
    StereoPairing,
    as_rgb,
    decode_image,
    disparity_array,
    header_stamp_ns,
    stereo_geometry,
)
from ..topics import BAG_COMPRESSED_TOPICS, BAG_TOPICS
from .frame import Dataset, Frame


class Bag(Dataset):
    """Frames of a bag that has both images, both camera infos and ground truth for a stamp
    (see :func:`evaluation_frames`); named by their stamp in ns. The stamps given up while
    reading (no partner image, no camera info, no ground truth) are :meth:`skipped`."""

    format = "rosbag2-mcap"
    layout = "a rosbag2 MCAP bag: a .mcap file, or a folder with metadata.yaml or *.mcap"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        self._given_up: list[GivenUp] = []

    @classmethod
    def recognises(cls, path: Path) -> bool:
        if path.is_file():
            return path.suffix == ".mcap"
        return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))

    def frames(self, *, max_frames: int | None = None) -> Iterator[Frame]:
        self._given_up.clear()
        yield from evaluation_frames(self.path, max_frames=max_frames, given_up=self._given_up)

    def skipped(self) -> list[str]:
        return [record.describe() for record in self._given_up]


def evaluation_frames(path: str | os.PathLike[str], *, max_frames: int | None = None,
                      given_up: list[GivenUp] | None = None) -> Iterator[Frame]:
    """Frames (RGB, named by their stamp in ns) of a bag that has both images (raw or
    compressed), both camera infos and ground truth for a stamp, the camera infos being the
    latest before it; BagError where the bag is damaged. The stamps given up are appended to
    ``given_up``."""
    for pair in islice(stamped_pairs(path, ground_truth=True, given_up=given_up), max_frames):
        assert pair.ground_truth is not None  # asked for: pairs without it are given up
        truth = disparity_array(pair.ground_truth, principal_point_offset=pair.geometry.principal_point_offset)
        yield Frame(name=str(pair.stamp), left=pair.left, right=pair.right, ground_truth=truth,
                    focal_length=pair.geometry.focal_length, baseline=pair.geometry.baseline)


@dataclass(frozen=True)
class StampedPair:
    """Both views of one stamp (ns) as uint8 RGB ``(H, W, 3)``, the left image's header (stamp and
    optical frame), the camera infos in force and their geometry, and its decoded ground-truth
    DisparityImage (None unless asked for); messages as rosbags decodes them."""

    stamp: int
    left: np.ndarray
    right: np.ndarray
    header: Any
    left_info: Any
    right_info: Any
    geometry: StereoGeometry
    ground_truth: Any | None


@dataclass(frozen=True)
class BagPair:
    """A pair as it came out of the bag, undecoded (:meth:`decode` makes the :class:`StampedPair`),
    and its ground-truth message (None unless asked for)."""

    pair: InputPair[Any, Any]
    ground_truth: Any | None

    @property
    def stamp(self) -> int:
        return self.pair.stamp_ns

    def decode(self) -> StampedPair:
        """Both views as RGB and the camera geometry; InputError for images or camera infos the
        pair cannot use."""
        pair = self.pair
        left, right = (as_rgb(*decode_image(image), side) for image, side in ((pair.left, "left"),
                                                                              (pair.right, "right")))
        return StampedPair(stamp=pair.stamp_ns, left=left, right=right, header=pair.left.header,
                           left_info=pair.left_info, right_info=pair.right_info,
                           geometry=stereo_geometry(pair.left_info, pair.right_info), ground_truth=self.ground_truth)


class StampPairing:
    """A bag's messages paired as hsm_node pairs its inputs (:class:`~hsm_ros.serving.StereoPairing`,
    under the node's default ``settings`` unless given): both images (raw or compressed) of a
    stamp with the latest camera infos of both sides, and with ``ground_truth`` the ground-truth
    message of that stamp too; without ``ground_truth`` that topic is never decoded. Feed it the
    messages of :attr:`topics` in log-time order (:meth:`add`), then :meth:`finish`. Every image
    or pair that gives no :class:`BagPair` is in :attr:`given_up` with why, at its log time."""

    def __init__(self, *, ground_truth: bool, settings: PairingSettings | None = None,
                 given_up: list[GivenUp] | None = None) -> None:
        self.settings = settings or PairingSettings()
        #: What was given up, in the order it was (``given_up`` where given).
        self.given_up: list[GivenUp] = [] if given_up is None else given_up
        self._log_time_ns = 0
        self._pairing: StereoPairing[Any, Any] = StereoPairing(self.settings, give_up=self.given_up.append,
                                                               clock=lambda: self._log_time_ns / 1e9)
        self._info_sides: dict[str, Side] = {BAG_TOPICS["left_info"]: "left", BAG_TOPICS["right_info"]: "right"}
        self._image_sides: dict[str, Side] = {
            BAG_TOPICS["left_image"]: "left", BAG_TOPICS["right_image"]: "right",
            BAG_COMPRESSED_TOPICS["left_image"]: "left", BAG_COMPRESSED_TOPICS["right_image"]: "right"}
        self._truth_topic = BAG_TOPICS["ground_truth"] if ground_truth else None
        #: Pairs waiting for their ground truth and ground truths waiting for their pair, by stamp.
        self._pairs: dict[int, InputPair[Any, Any]] = {}
        self._truths: dict[int, Any] = {}
        #: The topics :meth:`add` reads.
        self.topics: list[str] = [*self._image_sides, *self._info_sides]
        if self._truth_topic is not None:
            self.topics.append(self._truth_topic)

    def add(self, message: BagMessage) -> list[BagPair]:
        """The pairs ``message`` completes, oldest first (messages of other topics are ignored);
        BagError for a message that cannot be decoded."""
        self._log_time_ns = message.log_time_ns
        if message.topic in self._info_sides:
            return self._ready(self._pairing.add_info(self._info_sides[message.topic], message.decode()))
        if message.topic in self._image_sides:
            decoded = message.decode()
            return self._ready(self._pairing.add_image(self._image_sides[message.topic], decoded,
                                                       stamp_ns=header_stamp_ns(decoded.header)))
        if message.topic == self._truth_topic:
            decoded = message.decode()
            stamp = header_stamp_ns(decoded.header)
            pair = self._pairs.pop(stamp, None)
            if pair is not None:
                return [BagPair(pair, decoded)]
            self._keep(self._truths, stamp, decoded, None)
        return []

    def _ready(self, pairs: list[InputPair[Any, Any]]) -> list[BagPair]:
        if self._truth_topic is None:
            return [BagPair(pair, None) for pair in pairs]
        ready = []
        for pair in pairs:
            truth = self._truths.pop(pair.stamp_ns, None)
            if truth is not None:
                ready.append(BagPair(pair, truth))
            else:
                self._keep(self._pairs, pair.stamp_ns, pair, "pair")
        return ready

    def _keep(self, waiting: dict[int, Any], stamp: int, item: Any, what: str | None) -> None:
        """Keep ``item`` until its partner comes, at most ``queue_size`` of them: the oldest
        beyond that is given up (a pair is recorded; a ground truth without a pair is not a frame)."""
        waiting[stamp] = item
        if len(waiting) > self.settings.queue_size:
            oldest = min(waiting)
            del waiting[oldest]
            if what is not None:
                self._give_up(oldest, f"no ground truth with its stamp among the next {self.settings.queue_size} "
                                      "pairs (queue_size)")

    def _give_up(self, stamp: int, reason: str) -> None:
        self.given_up.append(GivenUp(stamp_ns=stamp, what="pair", reason=reason, at_s=self._log_time_ns / 1e9))

    def finish(self) -> None:
        """The bag ended: what still waits is given up."""
        self._pairing.give_up_all("the bag ended")
        for stamp in sorted(self._pairs):
            self._give_up(stamp, "the bag ended before a ground truth with its stamp")
        self._pairs.clear()


def stamped_pairs(path: str | os.PathLike[str], *, ground_truth: bool,
                  given_up: list[GivenUp] | None = None) -> Iterator[StampedPair]:
    """The pairs of a bag (:class:`StampPairing`) in log-time order; BagError where the bag is
    damaged, InputError for a pair that cannot be decoded. The stamps given up are appended to
    ``given_up`` (those at the bag's end once the iteration is over)."""
    pairing = StampPairing(ground_truth=ground_truth, given_up=given_up)
    with BagReader(path) as reader:
        for message in reader.messages(pairing.topics):
            for pair in pairing.add(message):
                yield pair.decode()
        pairing.finish()
        if reader.stopped_early:
            raise BagError(reader.stopped_early)
