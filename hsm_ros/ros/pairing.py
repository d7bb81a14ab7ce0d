"""From images to frames on the node: :class:`~hsm_ros.serving.StereoPairing` (the pairing
every tool shares) fed rclpy's messages, its pairs and losses counted in the node's
:class:`~hsm_ros.serving.Statistics`."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeAlias

from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from ..messages import header_stamp_ns
from ..serving import GivenUp, InputPair, PairingSettings, Side, Statistics, StereoPairing
from .parameters import NodeSettings

InputImage: TypeAlias = Image | CompressedImage
#: A pair waiting for the worker, as it arrived: the messages themselves (decoded only on the
#: worker, with the settings of that frame), both camera infos and the arrival time the deadline
#: counts from. Hence not :class:`hsm_ros.datasets.Frame`, which holds decoded arrays.
Frame: TypeAlias = InputPair[InputImage, CameraInfo]


def pairing_settings(settings: NodeSettings) -> PairingSettings:
    """The pairing ``settings`` ask for (exact or approximate stamps, queue size)."""
    return PairingSettings(queue_size=settings.queue_size, approximate=settings.approximate_sync,
                           tolerance_ns=round(settings.sync_tolerance_s * 1e9))


class Pairing:
    """Images and camera infos in, frames out, with the pairing counted in ``statistics``. Not
    thread-safe: the node calls it under its lock. ``warn(text)`` is told when a pair is held back
    for want of camera infos; ``clock_ns()`` is the node's clock, which stamps are compared to;
    ``monotonic()`` stamps arrivals."""

    def __init__(self, settings: NodeSettings, statistics: Statistics, *, warn: Callable[[str], None],
                 clock_ns: Callable[[], int], monotonic: Callable[[], float]) -> None:
        self.statistics = statistics
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._warn = warn
        self._pairing: StereoPairing[InputImage, CameraInfo] = StereoPairing(
            pairing_settings(settings), give_up=self._given_up, clock=monotonic)

    def _given_up(self, record: GivenUp) -> None:
        self.statistics.add_given_up(record)

    @property
    def camera_infos(self) -> dict[Side, CameraInfo]:
        """The latest camera info of each side."""
        return self._pairing.camera_infos

    def reconfigure(self, new: NodeSettings) -> None:
        """Pair as ``new`` says (the unpaired images given up where the rule changed)."""
        self._pairing.reconfigure(pairing_settings(new))

    def add_image(self, side: Side, message: InputImage) -> list[Frame]:
        """An image of ``side``: the frame it completes if both camera infos are known (else it waits)."""
        statistics = self.statistics
        statistics.images_received[side] += 1
        statistics.images_since_pair[side] += 1
        formed = self._pairing.pairs_formed
        frames = self._pairing.add_image(side, message, stamp_ns=header_stamp_ns(message.header))
        if self._pairing.pairs_formed == formed:
            return frames
        statistics.images_since_pair.clear()
        statistics.frames_received += 1
        statistics.input_rate.add()
        statistics.last_input_monotonic_s = self._monotonic()
        statistics.stamp_offset_s = (self._clock_ns() - header_stamp_ns(message.header)) / 1e9
        if not frames:
            statistics.frames_held_for_camera_info += 1
            self._warn("holding back a stereo pair: no camera_info yet on "
                       + " and ".join(self._pairing.missing_infos()))
        return frames

    def add_info(self, side: Side, message: CameraInfo) -> list[Frame]:
        """A camera info of ``side``: the frames held back for it, once both sides have one."""
        return self._pairing.add_info(side, message)

    def clear(self, *, reason: str, camera_infos: bool = False) -> None:
        """Give up the unpaired images and the held pairs (and forget the camera infos, with ``camera_infos``)."""
        self._pairing.give_up_all(reason, camera_infos=camera_infos)
