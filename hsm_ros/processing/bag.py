"""One input bag -> one depth bag: pair left/right by stamp as hsm_node does (every stamp given up
is a failure of the outcome, with why), run the matcher on every pair without a deadline, and write what :class:`~hsm_ros.processing.settings.ProcessSettings`
asks for with the left image's header (same stamp and frame id) at the log time of the message
that completed the pair. The depth bag is written under a temporary name and moved into place
only when complete (:class:`~hsm_ros.messages.BagWriter`)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..datasets.bags import StampedPair, StampPairing
from ..messages import BagError, BagReader, BagWriter, InputError, depth, rosbags_messages
from ..topics import DEPTH_BAG_TOPICS, stage_disparity
from .settings import ProcessSettings

if TYPE_CHECKING:
    from ..inference.matcher import StereoMatcher


@dataclass(frozen=True)
class FrameFailure:
    """A frame (or message) that gave no output: its stamp in ns (None when the damage has no
    stamp, e.g. a bag that ends early) and why."""

    stamp: int | None
    reason: str


@dataclass
class BagOutcome:
    """What processing one bag gave: ``frames`` written, ``failures`` (frames skipped and
    why), the seconds it took, and ``error``, set when the bag could not be read or written at
    all (then nothing is under ``output``); the ``threads`` and the ``backend`` (``auto``
    resolved) that made it."""

    input: str
    output: str
    frames: int = 0
    failures: list[FrameFailure] = field(default_factory=list)
    seconds: float = 0.0
    error: str | None = None
    threads: int | None = None
    backend: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> BagOutcome:
        failures = [FrameFailure(**failure) for failure in values.get("failures", [])]
        return cls(**{**values, "failures": failures})


def build_matcher(settings: ProcessSettings) -> StereoMatcher:
    """The matcher ``settings`` describe, with torch (and so the exported runtimes,
    :func:`~hsm_ros.inference.exported.default_threads`) on ``settings.threads`` threads when given."""
    import torch

    if settings.threads is not None:
        torch.set_num_threads(settings.threads)
    return settings.matcher.build()


def process_bag(source: Path, target: Path, settings: ProcessSettings, *, matcher: StereoMatcher,
                on_frame: Callable[[], object] | None = None) -> BagOutcome:
    """Write the depth bag of ``source`` to ``target`` (replacing what is there once complete);
    ``on_frame`` is called after each pair (progress). A frame that cannot be decoded or matched
    is a :class:`FrameFailure` and the bag goes on; a bag that ends early keeps every frame
    before the damage and records it as a failure. A bag that cannot be opened (or an output
    that cannot be written) is the outcome's ``error`` and leaves no output."""
    import torch

    started = time.perf_counter()
    outcome = BagOutcome(input=str(source), output=str(target), threads=torch.get_num_threads(),
                         backend=matcher.backend)
    try:
        with BagReader(source) as reader, BagWriter(target, overwrite=True) as writer:
            _write_frames(reader, writer, settings, matcher=matcher, outcome=outcome, on_frame=on_frame)
            if reader.stopped_early:
                outcome.failures.append(FrameFailure(None, f"bag ends early: {reader.stopped_early}"))
    except BagError as error:
        outcome.error = str(error)
    except OSError as error:
        outcome.error = f"{type(error).__name__}: {error}"
    outcome.seconds = time.perf_counter() - started
    return outcome


def _write_frames(reader: BagReader, writer: BagWriter, settings: ProcessSettings, *, matcher: StereoMatcher,
                  outcome: BagOutcome, on_frame: Callable[[], object] | None) -> None:
    """Every message of ``reader`` through the pairing (and copied when asked), every pair's
    outputs into ``writer``; failures, and every stamp the pairing gave up, into ``outcome``."""
    pairing = StampPairing(ground_truth=False)
    uncopyable: set[str] = set()
    for message in reader.messages(None if settings.copy_inputs else pairing.topics):
        if settings.copy_inputs and message.topic not in uncopyable:
            try:
                writer.copy(message)
            except BagError as error:  # a type rosbags' Jazzy store does not know: said once per topic
                uncopyable.add(message.topic)
                outcome.failures.append(FrameFailure(None, f"not copied: {error}"))
        try:
            pairs = pairing.add(message)
        except (BagError, ValueError) as error:
            outcome.failures.append(FrameFailure(_stamp_of(message), f"{message.topic}: {error}"))
            continue
        for pair in pairs:
            try:
                write_outputs(writer, pair.decode(), settings, matcher=matcher, log_time_ns=message.log_time_ns)
                outcome.frames += 1
            except (InputError, ValueError, RuntimeError) as error:  # RuntimeError: torch's, for a frame it cannot run
                outcome.failures.append(FrameFailure(pair.stamp, str(error)))
            if on_frame is not None:
                on_frame()
    pairing.finish()
    outcome.failures += [FrameFailure(record.stamp_ns, record.describe()) for record in pairing.given_up]


def _stamp_of(message: Any) -> int | None:
    """The header stamp (ns) of a message that may not decode, else None."""
    from ..messages import header_stamp_ns

    try:
        return header_stamp_ns(message.decode().header)
    except (BagError, AttributeError):
        return None


def write_outputs(writer: BagWriter, pair: StampedPair, settings: ProcessSettings, *, matcher: StereoMatcher,
                  log_time_ns: int) -> None:
    """One pair's outputs (see :class:`ProcessSettings`) at ``log_time_ns`` with its left image's header."""
    factory, topics = rosbags_messages(), DEPTH_BAG_TOPICS
    results = list(matcher.stages(pair.left, pair.right, channel_order="rgb", max_stage=settings.stage))
    final, header, geometry = results[-1], pair.header, pair.geometry
    messages: list[tuple[str, Any]] = [(topics["disparity"], factory.disparity_message(final, geometry, header))]
    if settings.stage_topics:
        messages += [(stage_disparity(result.stage), factory.disparity_message(result, geometry, header))
                     for result in results]
    if settings.depth:
        metres = depth(final, geometry, min_disparity=settings.depth_min_disparity)
        messages += [(topics["depth"], factory.float_image(metres, header)),
                     (topics["depth_info"], dataclasses.replace(pair.left_info, header=header))]
    if settings.confidence:
        messages.append((topics["confidence"], factory.float_image(final.confidence, header)))
    if settings.points:
        cloud = factory.point_cloud(final.disparity, pair.left_info, pair.right_info, colour=pair.left, header=header,
                                    min_disparity=settings.depth_min_disparity)
        messages.append((topics["points"], cloud))
    for topic, message in messages:
        writer.write(topic, message, log_time_ns)
