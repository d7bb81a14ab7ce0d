"""Pairing by stamp, the one way every tool pairs its inputs: ``hsm_node`` live, ``hsm_process``
and ``hsm_eval`` over a bag. Left and right images pair by header stamp (exact, or nearest
within a tolerance: :class:`StereoSynchronizer`, the small part of message_filters we need); a
pair waits for both camera infos (:class:`StereoPairing`). Every queue is bounded, and every
image or pair that leaves a queue without becoming an :class:`InputPair` is told to the caller
as a :class:`GivenUp`, with its stamp and why: nothing is lost without a record. No ROS types
here: messages are whatever the caller feeds (rclpy's or rosbags'), stamps are given beside them.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

Image = TypeVar("Image")
Info = TypeVar("Info")
Message = TypeVar("Message")
Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")
#: Stamps closer than this to an image given up are named in its reason (a hint at approximate pairing).
NEAR_NS = 50_000_000


def _other(side: Side) -> Side:
    return "right" if side == "left" else "left"


@dataclass(frozen=True)
class PairingSettings:
    """How images pair: ``queue_size`` unpaired images kept per side (and pairs kept waiting for
    camera infos); with ``approximate``, the nearest stamp of the other side within
    ``tolerance_ns`` pairs, else identical stamps only."""

    queue_size: int = 5
    approximate: bool = False
    tolerance_ns: int = 0

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {self.queue_size}")
        if self.tolerance_ns < 0:
            raise ValueError(f"tolerance_ns must be non-negative, got {self.tolerance_ns}")


@dataclass(frozen=True)
class GivenUp:
    """An input the pairing gave up on: the stamp (ns) of an image (``what`` "left image" or
    "right image") or of a pair ("pair"), why, and when (the pairing's clock, seconds)."""

    stamp_ns: int
    what: str
    reason: str
    at_s: float

    def describe(self) -> str:
        return f"{self.what} {self.stamp_ns}: {self.reason}"


GiveUp = Callable[[GivenUp], None]


class StereoSynchronizer(Generic[Message]):
    """Feed it ``add(side, stamp_ns, message)``; it returns ``(left, right, stamp_ns)`` when a pair
    forms (the left image's stamp). Each side keeps at most ``settings.queue_size`` unpaired
    messages; once a pair forms, everything older on both sides leaves (it can only be staler
    than what was just paired). ``dropped(side, stamp_ns, reason)`` is told of every message
    that leaves unpaired."""

    def __init__(self, settings: PairingSettings, *, dropped: Callable[[Side, int, str], None]) -> None:
        self.settings = settings
        self._tolerance_ns = settings.tolerance_ns if settings.approximate else 0
        self._dropped = dropped
        self._queues: dict[Side, deque[tuple[int, Message]]] = {side: deque() for side in SIDES}

    def add(self, side: Side, stamp_ns: int, message: Message) -> tuple[Message, Message, int] | None:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        other_side = _other(side)
        other = self._queues[other_side]
        matches = [(abs(other_stamp - stamp_ns), index) for index, (other_stamp, _) in enumerate(other)
                   if abs(other_stamp - stamp_ns) <= self._tolerance_ns]
        if not matches:
            queue = self._queues[side]
            if len(queue) == self.settings.queue_size:
                oldest, _ = queue.popleft()
                self._drop(side, oldest, f"no {other_side} image with its stamp among the next "
                                         f"{self.settings.queue_size} {side} images (queue_size)")
            queue.append((stamp_ns, message))
            return None
        _, index = min(matches)
        other_stamp, other_message = other[index]
        del other[index]
        self._drop_up_to(min(stamp_ns, other_stamp))
        if side == "left":
            return message, other_message, stamp_ns
        return other_message, message, other_stamp

    def pending(self) -> dict[Side, list[int]]:
        """The stamps of the unpaired messages, per side, oldest first."""
        return {side: [stamp for stamp, _ in queue] for side, queue in self._queues.items()}

    def give_up_all(self, reason: str) -> None:
        """Every unpaired message leaves, told to ``dropped`` as given up for ``reason`` (e.g.
        "the bag ended") before its partner came."""
        for side, queue in self._queues.items():
            while queue:
                self._drop(side, queue.popleft()[0], f"{reason} before a {_other(side)} image with its stamp came")

    def _drop_up_to(self, stamp_ns: int) -> None:
        for side, queue in self._queues.items():
            while queue and queue[0][0] <= stamp_ns:
                self._drop(side, queue.popleft()[0], "a later pair formed first (its partner never came)")

    def _drop(self, side: Side, stamp_ns: int, reason: str) -> None:
        """Tell ``dropped``, naming the nearest stamp of the other side where one is near: the
        sign of two cameras stamping a little apart."""
        other = [other_stamp for other_stamp, _ in self._queues[_other(side)]]
        nearest = min(other, key=lambda other_stamp: abs(other_stamp - stamp_ns), default=None)
        if nearest is not None and abs(nearest - stamp_ns) <= NEAR_NS:
            offset_us = (nearest - stamp_ns) / 1e3
            hint = "approximate_sync" if not self.settings.approximate else "a larger sync_tolerance_s"
            reason += f"; a {_other(side)} image is stamped {offset_us:+.0f} us from it: {hint} pairs them"
        self._dropped(side, stamp_ns, reason)


@dataclass(frozen=True)
class InputPair(Generic[Image, Info]):
    """Both images of one stamp (ns, the left image's) with the camera infos in force, as they
    arrived (undecoded), and when the pair completed (``arrival_s``, the pairing's clock)."""

    left: Image
    right: Image
    left_info: Info
    right_info: Info
    stamp_ns: int
    arrival_s: float


@dataclass(frozen=True)
class _Waiting(Generic[Image]):
    left: Image
    right: Image
    stamp_ns: int
    arrival_s: float


class StereoPairing(Generic[Image, Info]):
    """Images and camera infos in, :class:`InputPair` s out. A pair that forms before both
    camera infos are known waits for them (at most ``settings.queue_size`` pairs; the oldest
    beyond that is given up); the latest camera info of each side is the one in force. Every
    image or pair given up is told to ``give_up``. Not thread-safe; ``clock()`` (seconds) stamps
    arrivals and records."""

    def __init__(self, settings: PairingSettings, *, give_up: GiveUp, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self._give_up = give_up
        self._clock = clock
        self.settings = settings
        self._synchronizer: StereoSynchronizer[Image] = self._new_synchronizer(settings)
        self._waiting: deque[_Waiting[Image]] = deque()
        #: The latest camera info of each side.
        self.camera_infos: dict[Side, Info] = {}
        #: Pairs formed so far (completed or waiting for camera infos).
        self.pairs_formed = 0

    def _new_synchronizer(self, settings: PairingSettings) -> StereoSynchronizer[Image]:
        return StereoSynchronizer(settings, dropped=lambda side, stamp, reason: self._record(
            stamp, f"{side} image", reason))

    def _record(self, stamp_ns: int, what: str, reason: str) -> None:
        self._give_up(GivenUp(stamp_ns=stamp_ns, what=what, reason=reason, at_s=self._clock()))

    @property
    def waiting_for_camera_info(self) -> int:
        """Pairs formed that wait for a camera info."""
        return len(self._waiting)

    def add_image(self, side: Side, message: Image, *, stamp_ns: int) -> list[InputPair[Image, Info]]:
        """An image of ``side``: the pair it completes (a list of one) where both camera infos
        are known, else none (the pair waits for them)."""
        pair = self._synchronizer.add(side, stamp_ns, message)
        if pair is None:
            return []
        self.pairs_formed += 1
        left, right, pair_stamp = pair
        waiting = _Waiting(left, right, pair_stamp, self._clock())
        if len(self.camera_infos) < 2:
            if len(self._waiting) == self.settings.queue_size:
                oldest = self._waiting.popleft()
                self._record(oldest.stamp_ns, "pair", f"no camera_info on {' and '.join(self.missing_infos())} while "
                             f"{self.settings.queue_size} newer pairs formed (queue_size)")
            self._waiting.append(waiting)
            return []
        return [self._complete(waiting)]

    def add_info(self, side: Side, message: Info) -> list[InputPair[Image, Info]]:
        """A camera info of ``side``: the pairs that waited for it, oldest first, once both sides have one."""
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self.camera_infos[side] = message
        if len(self.camera_infos) < 2:
            return []
        waiting, self._waiting = self._waiting, deque()
        return [self._complete(each) for each in waiting]

    def missing_infos(self) -> list[Side]:
        """The sides without a camera info yet."""
        return [side for side in SIDES if side not in self.camera_infos]

    def _complete(self, waiting: _Waiting[Image]) -> InputPair[Image, Info]:
        return InputPair(waiting.left, waiting.right, self.camera_infos["left"], self.camera_infos["right"],
                         waiting.stamp_ns, waiting.arrival_s)

    def reconfigure(self, settings: PairingSettings) -> None:
        """Pair by ``settings`` from now on; where the pairing rule changed, the unpaired images
        are given up (they were queued under the old one)."""
        if settings != self.settings:
            self._synchronizer.give_up_all("the pairing settings changed")
            self._synchronizer = self._new_synchronizer(settings)
            self.settings = settings

    def give_up_all(self, reason: str, *, camera_infos: bool = False) -> None:
        """Give up every unpaired image and waiting pair with ``reason`` (and forget the camera
        infos, with ``camera_infos``): the input stopped (a deactivation, a bag's end)."""
        self._synchronizer.give_up_all(reason)
        waiting, self._waiting = self._waiting, deque()
        for each in waiting:
            self._record(each.stamp_ns, "pair", f"{reason} before a camera_info on {' and '.join(self.missing_infos())}")
        if camera_infos:
            self.camera_infos.clear()
