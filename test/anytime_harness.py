"""Shared pieces of the anytime tests: a fake clock, a stage result and a publisher that records
what the controller publishes (no ROS)."""

from __future__ import annotations

from dataclasses import dataclass


class FakeClock:
    """A clock that moves only when told to (``now`` seconds)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Stage:
    stage: int


class Publisher:
    """The controller's publisher: records (stage, final) per publish and each follow-up;
    publishing the answer takes ``finish_s`` on the fake clock."""

    def __init__(self, clock: FakeClock, finish_s: float = 0.0) -> None:
        self.clock, self.finish_s, self.published, self.followed = clock, finish_s, [], []

    def publish(self, result, *, final):
        self.published.append((result.stage, final))
        if final:
            self.clock.now += self.finish_s

    def follow_up(self, result):
        self.followed.append(result.stage)
