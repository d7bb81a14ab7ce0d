"""What the node says about its own health: recent events (input and output rates as
diagnostic_updater's FrequencyStatus, shares of missed deadlines and rejected frames), an error text that expires, and why an
input topic delivers nothing. Pure logic with an injected clock, except :func:`input_problem`,
which reads rclpy's endpoint information."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from rclpy.qos import QoSCompatibility, QoSProfile, qos_check_compatible
from rclpy.topic_endpoint_info import TopicEndpointInfo

Clock = Callable[[], float]


class RecentEvents:
    """Events of the last ``window_s`` seconds of ``clock``, each flagged or not: their rate (as
    diagnostic_updater's FrequencyStatus) and the share of flagged ones."""

    def __init__(self, *, window_s: float, clock: Clock = time.monotonic) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be positive, got {window_s}")
        self.window_s = window_s
        self._clock = clock
        self._events: deque[tuple[float, bool]] = deque()

    def add(self, flag: bool = False) -> None:
        self._events.append((self._clock(), bool(flag)))
        self._forget()

    def rate_hz(self) -> float:
        """Events per second over the window."""
        self._forget()
        return len(self._events) / self.window_s

    def share(self) -> tuple[float, int]:
        """(share of flagged events, number of events) in the window; (0.0, 0) when empty."""
        self._forget()
        if not self._events:
            return 0.0, 0
        return sum(flag for _, flag in self._events) / len(self._events), len(self._events)

    def _forget(self) -> None:
        oldest = self._clock() - self.window_s
        while self._events and self._events[0][0] < oldest:
            self._events.popleft()


class ExpiringText:
    """The last text set, for ``keep_s`` seconds after it was set; then empty."""

    def __init__(self, *, keep_s: float, clock: Clock = time.monotonic) -> None:
        self.keep_s = keep_s
        self._clock = clock
        self._text = ""
        self._set_at = -float("inf")

    def set(self, text: str) -> None:
        self._text, self._set_at = text, self._clock()

    def get(self) -> str:
        return self._text if self._clock() - self._set_at <= self.keep_s else ""


class LossReport:
    """What was lost or dropped since the last report, at most one report per ``every_s``: fed
    the running totals by kind, it returns the new counts as text (None when there is nothing new
    or the last report is recent), so a throttled warning never swallows a count."""

    def __init__(self, *, every_s: float, clock: Clock = time.monotonic) -> None:
        self.every_s = every_s
        self._clock = clock
        self._reported: dict[str, int] = {}
        self._reported_at = -float("inf")

    def report(self, totals: Mapping[str, int]) -> str | None:
        now = self._clock()
        new = {kind: total - self._reported.get(kind, 0) for kind, total in totals.items()
               if total > self._reported.get(kind, 0)}
        if not new or now - self._reported_at < self.every_s:
            return None
        self._reported, self._reported_at = dict(totals), now
        return "; ".join(f"{count} {kind} (total {totals[kind]})" for kind, count in new.items())


@dataclass(frozen=True)
class HealthLimits:
    """When /diagnostics turns WARN."""

    #: No frame for this long (while subscribed) is a warning.
    silence_s: float = 5.0
    #: Shares of missed deadlines / rejected frames above these, over the recent window, warn.
    miss_share: float = 0.2
    rejection_share: float = 0.2
    #: Under ``deadline_reference: stamp``, stamps further than this from the node's clock warn.
    stamp_offset_s: float = 1.0
    #: How long the recent-window statistics and the last error are kept.
    window_s: float = 10.0


def input_problem(topic: str, subscription_qos: QoSProfile, publishers: Sequence[TopicEndpointInfo],
                  *, relative_name: str, same_name_elsewhere: Sequence[str] = (),
                  other_transport: tuple[str, str] | None = None) -> str | None:
    """Why ``topic`` (fully qualified; the node subscribed to ``relative_name``) delivers nothing
    to a subscription with ``subscription_qos``, or None when a compatible publisher exists.
    ``same_name_elsewhere`` lists topics in the graph that end in the same relative name (e.g.
    ``/left/image_rect`` for ``/stereo/left/image_rect``), named as the likely remap;
    ``other_transport`` is ``(topic, image_transport value)`` where the same images are published
    in the other transport (``/left/image_rect/compressed`` beside ``/left/image_rect``)."""
    if not publishers:
        hint = ""
        if other_transport is not None:
            other_topic, transport = other_transport
            hint = f"; {other_topic} has publishers: start the node with -p image_transport:={transport}"
        elif same_name_elsewhere:
            hint = (f"; {', '.join(same_name_elsewhere)} has publishers: remap (-r {relative_name}:="
                    f"{same_name_elsewhere[0]}) or start the node in that namespace")
        return f"no publisher on {topic}{hint}"
    reasons = []
    for publisher in publishers:
        compatibility, reason = qos_check_compatible(publisher.qos_profile, subscription_qos)
        if compatibility == QoSCompatibility.ERROR:
            reasons.append(f"{publisher.node_namespace.rstrip('/')}/{publisher.node_name}: {reason}")
    if len(reasons) == len(publishers):
        return (f"every publisher on {topic} has a QoS incompatible with this node's subscription "
                f"({'; '.join(reasons)}): set qos_overrides.{topic}.subscription.reliability to match")
    return None
