"""From images to frames: pair left and right by stamp and hold a pair back until both camera
infos are known (:class:`Pairing`); a :class:`Frame` is a pair ready for the worker."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeAlias

from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from ..messages import header_stamp_ns
from .diagnostics import Statistics
from .parameters import NodeSettings
from .sync import Side, StereoSynchronizer

InputImage: TypeAlias = Image | CompressedImage


@dataclass
class Frame:
    """A pair waiting for the worker, as it arrived: the messages themselves (decoded only on the
    worker, with the settings of that frame), both camera infos and the arrival time the deadline
    counts from. Hence not :class:`hsm_ros.datasets.Frame`, which holds decoded arrays."""

    left: InputImage
    right: InputImage
    left_info: CameraInfo
    right_info: CameraInfo
    stamp_ns: int
    arrival_monotonic_s: float
    #: When the worker took it (set by the worker).
    started_monotonic_s: float = 0.0


@dataclass(frozen=True)
class _Held:
    left: InputImage
    right: InputImage
    stamp_ns: int
    arrival_s: float


def synchronizer(settings: NodeSettings) -> StereoSynchronizer[InputImage]:
    """The stereo synchronizer ``settings`` ask for (exact or approximate stamps, queue size)."""
    return StereoSynchronizer(queue_size=settings.queue_size, approximate=settings.approximate_sync,
                              tolerance_ns=round(settings.sync_tolerance_s * 1e9))


class Pairing:
    """Images and camera infos in, frames out, with the pairing counted in ``statistics``. Not
    thread-safe: the node calls it under its lock. ``warn(text)`` is told when a pair is held back
    for want of camera infos; ``clock_ns()`` is the node's clock, which stamps are compared to."""

    def __init__(self, settings: NodeSettings, statistics: Statistics, *, warn: Callable[[str], None],
                 clock_ns: Callable[[], int]) -> None:
        self.statistics = statistics
        self._clock_ns = clock_ns
        self.camera_infos: dict[Side, CameraInfo] = {}
        self._synchronizer = synchronizer(settings)
        self._held: _Held | None = None
        self._warn = warn

    def reconfigure(self, old: NodeSettings, new: NodeSettings) -> None:
        """A new synchronizer (unpaired images dropped) where the pairing settings changed."""
        fields = ("approximate_sync", "sync_tolerance_s", "queue_size")
        if any(getattr(old, name) != getattr(new, name) for name in fields):
            self._synchronizer = synchronizer(new)

    def add_image(self, side: Side, message: InputImage, *, arrival_s: float) -> Frame | None:
        """An image of ``side``: the frame it completes, if both camera infos are known, else None."""
        statistics = self.statistics
        statistics.images_since_pair[side] += 1
        unpaired = self._synchronizer.unpaired_dropped
        pair = self._synchronizer.add(side, header_stamp_ns(message.header), message)
        statistics.images_unpaired += self._synchronizer.unpaired_dropped - unpaired
        if pair is None:
            return None
        statistics.images_since_pair.clear()
        statistics.frames_received += 1
        statistics.input_rate.add()
        statistics.last_input_monotonic_s = arrival_s
        left, right, stamp_ns = pair
        statistics.stamp_offset_s = (self._clock_ns() - stamp_ns) / 1e9
        return self._frame(_Held(left, right, stamp_ns, arrival_s))

    def add_info(self, side: Side, message: CameraInfo) -> Frame | None:
        """A camera info of ``side``: the frame held back for it, if this completes the pair of infos."""
        self.camera_infos[side] = message
        if self._held is None or len(self.camera_infos) < 2:
            return None
        held, self._held = self._held, None
        return self._frame(held)

    def _frame(self, pair: _Held) -> Frame | None:
        if len(self.camera_infos) < 2:
            if self._held is not None:
                self.statistics.frames_dropped_stale += 1
            self._held = pair
            self.statistics.frames_held_for_camera_info += 1
            missing = sorted({"left", "right"} - set(self.camera_infos))
            self._warn(f"holding back a stereo pair: no camera_info yet on {' and '.join(missing)}")
            return None
        return Frame(pair.left, pair.right, self.camera_infos["left"], self.camera_infos["right"], pair.stamp_ns,
                     pair.arrival_s)

    def clear(self, *, camera_infos: bool = False) -> None:
        """Drop the unpaired images and the held pair (and the camera infos, with ``camera_infos``)."""
        self._held = None
        self._synchronizer.clear()
        if camera_infos:
            self.camera_infos.clear()
