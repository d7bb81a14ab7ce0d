"""Play a bag onto ROS topics the way ``ros2 bag play`` does: original pacing scaled by a rate,
reliable publishers (which reach best-effort and reliable subscribers), raw CDR bytes passed
through unchanged, optional /clock, optional restamping, remaps, looping; and, unlike it, a
bounded wait for subscribers before the first message, so that a consumer that is already
running gets the first frame (a volatile publisher's messages reach only matched subscribers)."""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from ..messages import BagError, BagMessage, BagReader, serialize
from ..ros.qos import player_qos

#: How many recent original stamps restamping remembers (messages of one stamp come close together).
RESTAMP_MEMORY = 50
#: Longest single wait for acknowledgements: Python handles a signal only once rclpy returns.
ACK_SLICE_S = 0.1


#: How long the replay keeps waiting for more subscribers after the last topic matched one.
SETTLE_S = 0.5


def message_class(msgtype: str) -> type:
    """The rclpy class of ``package/msg/Name`` (what a publisher of the topic needs)."""
    package, _, name = msgtype.partition("/msg/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise BagError(f"cannot decode message type '{msgtype}': {error}") from error


@dataclass
class ReplayOptions:
    rate: float = 1.0
    loop: bool = False
    topics: Sequence[str] | None = None
    start_offset_s: float = 0.0
    clock: bool = False
    restamp: bool = False
    remaps: dict[str, str] = field(default_factory=dict)
    #: After playing, how long ``wait_for_all_acked`` waits for reliable subscribers (0 = forever).
    wait_for_all_acked_ms: float = 3000.0
    #: Before playing, how long ``wait_for_subscribers`` waits for every topic to have one (0 = not at all).
    wait_for_subscribers_s: float = 3.0

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"rate must be positive, got {self.rate}")
        if self.start_offset_s < 0:
            raise ValueError(f"start offset must be non-negative, got {self.start_offset_s}")
        if self.wait_for_all_acked_ms < 0:
            raise ValueError("wait-for-all-acked must be 0 (forever) or positive, "
                             f"got {self.wait_for_all_acked_ms:g} ms")
        if self.wait_for_subscribers_s < 0:
            raise ValueError("wait-for-subscribers must be 0 (no wait) or positive, "
                             f"got {self.wait_for_subscribers_s:g} s")


@dataclass
class ReplayResult:
    published: int = 0
    skipped_topics: dict[str, str] = field(default_factory=dict)  # topic -> why
    stopped_early: str | None = None


def parse_remap(text: str) -> tuple[str, str]:
    source, separator, target = text.partition(":=")
    if not separator or not source or not target:
        raise ValueError(f"a remap looks like FROM:=TO, got '{text}'")
    return source, target


class Replayer:
    """Publishes a bag's messages from ``node``; ``run`` returns when the bag (or a loop) ends."""

    def __init__(self, node: Node, reader: BagReader, options: ReplayOptions,
                 *, progress: Callable[[int], object] | None = None) -> None:
        self.node = node
        self.reader = reader
        self.options = options
        self.progress = progress
        self.result = ReplayResult()
        self._publishers: dict[str, Any] = {}
        self._classes: dict[str, type] = {}
        for topic, msgtype in reader.topics().items():
            if options.topics is not None and topic not in options.topics:
                continue
            try:
                kind = message_class(msgtype)
            except BagError as error:
                self.result.skipped_topics[topic] = str(error)
                continue
            self._classes[topic] = kind
            self._publishers[topic] = node.create_publisher(kind, options.remaps.get(topic, topic), player_qos())
        if options.topics is not None:
            for topic in set(options.topics) - set(reader.topics()):
                self.result.skipped_topics[topic] = "not in the bag"
        self._clock = node.create_publisher(Clock, "/clock", 10) if options.clock else None
        #: This pass's original stamp -> new stamp in ns (the most recent ones), and the last new stamp.
        self._stamps: dict[tuple[int, int], int] = {}
        self._last_stamp_ns = -1

    def topics(self) -> list[str]:
        """The bag topics this replayer plays (before remapping)."""
        return list(self._publishers)

    def wait_for_subscribers(self) -> list[str]:
        """Wait until every played topic's publisher has matched a subscriber or, once one has,
        until :data:`SETTLE_S` pass without another topic matching (a node's subscriptions are
        discovered together; a bag's other topics, e.g. ground truth, may have no subscriber at
        all); for at most the options' ``wait_for_subscribers_s``. The match counts are polled
        every 10 ms. Returns the topics still without a subscriber."""
        give_up = time.monotonic() + self.options.wait_for_subscribers_s
        matched_count, last_match = 0, None
        while True:
            unmatched = [topic for topic, publisher in self._publishers.items()
                         if publisher.get_subscription_count() == 0]
            now = time.monotonic()
            if len(self._publishers) - len(unmatched) > matched_count:
                matched_count, last_match = len(self._publishers) - len(unmatched), now
            settled = last_match is not None and now - last_match >= SETTLE_S
            if not unmatched or settled or now >= give_up:
                return unmatched
            time.sleep(0.01)

    def run(self, *, should_stop: Callable[[], bool] = lambda: False) -> ReplayResult:
        while True:
            self._play_once(should_stop)
            if not self.options.loop or should_stop() or self.result.stopped_early:
                return self.result

    def _play_once(self, should_stop: Callable[[], bool]) -> None:
        self._stamps = {}
        first_ns: int | None = None
        started = time.monotonic()
        for message in self.reader.messages(list(self._publishers)):
            if should_stop():
                return
            if first_ns is None:
                first_ns = message.log_time_ns
            offset_s = (message.log_time_ns - first_ns) / 1e9 - self.options.start_offset_s
            if offset_s < 0:
                continue
            delay = started + offset_s / self.options.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if self._clock is not None:
                clock = Clock()
                clock.clock.sec, clock.clock.nanosec = divmod(message.log_time_ns, 1_000_000_000)
                self._clock.publish(clock)
            self._publishers[message.topic].publish(self._payload(message))
            self.result.published += 1
            if self.progress is not None:
                self.progress(1)
        self.result.stopped_early = self.reader.stopped_early

    def wait_for_all_acked(self) -> list[str]:
        """Wait until every reliable subscriber has acknowledged everything published, so that a
        process exiting right after ``run`` does not drop the messages still in flight (large
        images are many UDP fragments). The options' timeout is shared by all topics; the wait
        goes in slices of at most 0.1 s, so that a KeyboardInterrupt ends it promptly. Returns
        the topics still unacknowledged at the timeout."""
        timeout_s = self.options.wait_for_all_acked_ms / 1000
        give_up = time.monotonic() + timeout_s
        unacknowledged = []
        forever = timeout_s == 0
        for topic, publisher in self._publishers.items():
            acknowledged = False
            while not acknowledged:
                slice_s = ACK_SLICE_S if forever else min(ACK_SLICE_S, max(give_up - time.monotonic(), 0.0))
                acknowledged = publisher.wait_for_all_acked(Duration(nanoseconds=int(slice_s * 1e9)))
                if not forever and time.monotonic() >= give_up:
                    break
            if not acknowledged:
                unacknowledged.append(topic)
        return unacknowledged

    def _payload(self, message: BagMessage) -> bytes:
        """The stored CDR bytes, or with ``restamp`` the message with its header stamp set to now:
        one new stamp per original stamp within a pass (so a stereo pair and its camera infos
        stay together), every new stamp later than all before it, across loops too."""
        if not self.options.restamp:
            return message.data
        decoded = message.decode()
        header = getattr(decoded, "header", None)
        if header is None:
            return message.data
        original = (header.stamp.sec, header.stamp.nanosec)
        if original not in self._stamps:
            self._last_stamp_ns = max(self.node.get_clock().now().nanoseconds, self._last_stamp_ns + 1)
            self._stamps[original] = self._last_stamp_ns
            if len(self._stamps) > RESTAMP_MEMORY:
                del self._stamps[next(iter(self._stamps))]
        header.stamp.sec, header.stamp.nanosec = divmod(self._stamps[original], 1_000_000_000)
        return serialize(decoded)
