"""What a serving loop counts about itself, free of ROS: recent events (input and output rates
as diagnostic_updater's FrequencyStatus, shares of missed deadlines and rejected frames), an
error text that expires, throttled loss reports, and :class:`Statistics`, the counters that the
node's ``/diagnostics`` reads. Pure logic with an injected clock."""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from ..messages.pairing import GivenUp

Clock = Callable[[], float]
LATENCY_WINDOW = 200  # per-stage latencies kept for the diagnostics percentiles
#: The newest records of inputs given up that :class:`Statistics` keeps.
GIVEN_UP_WINDOW = 5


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


@dataclass(frozen=True)
class LossKind:
    """A kind of input loss as a report says it: ``1 pair dropped ...``, ``2 pairs dropped ...``,
    and what helps against it."""

    one: str
    many: str
    advice: str

    def count(self, number: int) -> str:
        return f"{number} {self.one if number == 1 else self.many}"


#: The losses :meth:`Statistics.losses` counts, by key.
LOSSES = {
    "stale": LossKind("pair dropped unprocessed (a newer pair overtook it while the worker was busy)",
                      "pairs dropped unprocessed (a newer pair overtook them while the worker was busy)",
                      "The node matches one pair at a time and takes the newest: set deadline_ms, a smaller "
                      "input_scale or a lower camera rate."),
    "unpaired": LossKind("image never paired (none with its stamp arrived on the other side)",
                         "images never paired (none with their stamps arrived on the other side)",
                         "An image whose partner never came was lost on the way or stamped differently: a "
                         "reliable subscription (qos_overrides.<topic>.subscription.reliability:=reliable) or "
                         "approximate_sync."),
}


class LossReport:
    """What was lost or dropped since the last report, at most one report per ``every_s``: fed
    the running totals by :data:`LOSSES` key, it returns the new counts as text and the advice
    for the kinds among them (None when there is nothing new or the last report is recent), so
    a throttled warning never swallows a count."""

    def __init__(self, *, every_s: float, clock: Clock = time.monotonic) -> None:
        self.every_s = every_s
        self._clock = clock
        self._reported: dict[str, int] = {}
        self._reported_at = -float("inf")

    def report(self, totals: Mapping[str, int]) -> tuple[str, str] | None:
        """(the new counts, the advice for them), or None."""
        now = self._clock()
        new = {kind: total - self._reported.get(kind, 0) for kind, total in totals.items()
               if total > self._reported.get(kind, 0)}
        if not new or now - self._reported_at < self.every_s:
            return None
        self._reported, self._reported_at = dict(totals), now
        counts = "; ".join(f"{LOSSES[kind].count(count)} (total {totals[kind]})" for kind, count in new.items())
        return counts, " ".join(LOSSES[kind].advice for kind in new)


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


LIMITS = HealthLimits()


@dataclass
class Statistics:
    """Counters and latencies reported on /diagnostics (the node updates them under its lock);
    the recent-window ones on ``clock``."""

    clock: Clock = time.monotonic

    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped_stale: int = 0
    frames_rejected: int = 0
    frames_held_for_camera_info: int = 0
    #: Images that left the pairing queue without a partner (overflow, or overtaken by a pair).
    images_unpaired: int = 0
    deadline_misses: int = 0
    #: Region sets received; frames that passed over a set older than roi_valid_s; regions refined
    #: into an answer, and regions that did not fit their frame's deadline (or the set's limit).
    region_sets_received: int = 0
    region_sets_stale: int = 0
    regions_refined: int = 0
    regions_skipped: int = 0
    #: Images per side received.
    images_received: Counter[str] = field(default_factory=Counter)
    #: Images per side since the last pair formed.
    images_since_pair: Counter[str] = field(default_factory=Counter)
    rejections: Counter[str] = field(default_factory=Counter)
    final_stage_counts: dict[int, int] = field(default_factory=dict)
    stage_latencies_s: dict[int, deque[float]] = field(default_factory=dict)
    #: time.monotonic() of the newest pair, or of the activation before the first one.
    last_input_monotonic_s: float = 0.0
    #: Node clock minus the newest pair's stamp, seconds (None before the first pair).
    stamp_offset_s: float | None = None
    input_rate: RecentEvents = field(init=False)
    output_rate: RecentEvents = field(init=False)
    recent_misses: RecentEvents = field(init=False)
    recent_rejections: RecentEvents = field(init=False)
    last_error: ExpiringText = field(init=False)
    #: The last warning about lost or dropped input.
    last_loss: ExpiringText = field(init=False)
    #: The newest images and pairs the pairing gave up on, with why.
    given_up: deque[GivenUp] = field(default_factory=lambda: deque(maxlen=GIVEN_UP_WINDOW))

    def __post_init__(self) -> None:
        for name in ("input_rate", "output_rate", "recent_misses", "recent_rejections"):
            setattr(self, name, RecentEvents(window_s=LIMITS.window_s, clock=self.clock))
        self.last_error = ExpiringText(keep_s=LIMITS.window_s, clock=self.clock)
        self.last_loss = ExpiringText(keep_s=LIMITS.window_s, clock=self.clock)

    def add_given_up(self, record: GivenUp) -> None:
        """An image or pair the pairing gave up on, counted by what it was and kept with the newest."""
        if record.what == "pair":
            self.frames_dropped_stale += 1
        else:
            self.images_unpaired += 1
        self.given_up.append(record)

    def losses(self) -> dict[str, int]:
        """Input lost or dropped so far, by :data:`LOSSES` key (:class:`LossReport`'s totals)."""
        return {"stale": self.frames_dropped_stale, "unpaired": self.images_unpaired}

    def add_latency(self, stage: int, latency_s: float) -> None:
        self.stage_latencies_s.setdefault(stage, deque(maxlen=LATENCY_WINDOW)).append(latency_s)

    def add_regions(self, *, refined: int, skipped: int) -> None:
        """A frame's regions: ``refined`` into its answer, ``skipped`` for want of time."""
        self.regions_refined += refined
        self.regions_skipped += skipped

    def add_answer(self, stage: int, *, missed_deadline: bool, under_deadline: bool) -> None:
        """A frame answered with ``stage``; ``under_deadline``: it had a deadline."""
        self.frames_processed += 1
        self.output_rate.add()
        self.recent_rejections.add(False)
        self.deadline_misses += missed_deadline
        if under_deadline:
            self.recent_misses.add(missed_deadline)
        self.final_stage_counts[stage] = self.final_stage_counts.get(stage, 0) + 1


