"""The pairing every tool shares (hsm_ros.messages.pairing), without rclpy: exact and approximate
stamps, bounded queues, pairs held for camera infos, and a record for every input given up."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hsm_ros.serving import GivenUp, PairingSettings, StereoPairing, StereoSynchronizer

MS = 1_000_000


def _synchronizer(**settings) -> tuple[StereoSynchronizer[str], list[tuple[str, int, str]]]:
    dropped: list[tuple[str, int, str]] = []
    return StereoSynchronizer(PairingSettings(**settings), dropped=lambda *record: dropped.append(record)), dropped


def test_the_serving_core_imports_neither_rclpy_nor_torch():
    code = ("import sys, hsm_ros.serving.server; "
            "print(sorted(m for m in ('rclpy', 'torch', 'sensor_msgs') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]", result.stdout


def test_exact_pairs_identical_stamps_in_any_order():
    sync, dropped = _synchronizer()
    assert sync.add("left", 10, "L10") is None
    assert sync.add("left", 20, "L20") is None
    assert sync.add("right", 20, "R20") == ("L20", "R20", 20)
    # L10 is older than the pair: it can only be staler, and it is said so.
    assert dropped == [("left", 10, "a later pair formed first (its partner never came)")]
    assert sync.add("right", 30, "R30") is None
    assert sync.add("left", 30, "L30") == ("L30", "R30", 30)


def test_exact_does_not_pair_near_stamps_and_says_how_near_they_were():
    sync, dropped = _synchronizer(queue_size=1)
    sync.add("left", 10 * MS, "L")
    assert sync.add("right", 10 * MS + 3_000, "R") is None
    assert sync.add("left", 20 * MS, "L2") is None  # the queue of one pushes L out
    [(side, stamp, reason)] = dropped
    assert (side, stamp) == ("left", 10 * MS)
    assert "queue_size" in reason and "+3 us from it: approximate_sync pairs them" in reason, reason


def test_approximate_pairs_closest_within_tolerance():
    sync, _ = _synchronizer(approximate=True, tolerance_ns=5 * MS)
    sync.add("right", 100 * MS, "R100")
    sync.add("right", 108 * MS, "R108")
    assert sync.add("left", 106 * MS, "L106") == ("L106", "R108", 106 * MS)
    assert sync.add("left", 200 * MS, "L200") is None
    assert sync.add("right", 210 * MS, "R210") is None  # 10 ms apart: beyond tolerance


def test_queues_stay_bounded_and_every_overflow_is_recorded():
    sync, dropped = _synchronizer(queue_size=3)
    for stamp in range(100):
        sync.add("left", stamp, stamp)
    assert [stamp for _, stamp, _ in dropped] == list(range(97))
    assert sync.pending() == {"left": [97, 98, 99], "right": []}
    assert sync.add("right", 99, "R") == (99, "R", 99)


def test_bad_arguments():
    with pytest.raises(ValueError, match="queue_size must be at least 1, got 0"):
        PairingSettings(queue_size=0)
    with pytest.raises(ValueError, match="tolerance_ns must be non-negative, got -1"):
        PairingSettings(approximate=True, tolerance_ns=-1)
    with pytest.raises(ValueError, match="side must be 'left' or 'right', got 'middle'"):
        _synchronizer()[0].add("middle", 0, None)  # type: ignore[arg-type]


class Recorder:
    """A pairing on a fake clock, recording what it gives up."""

    def __init__(self, **settings) -> None:
        self.now = 0.0
        self.given_up: list[GivenUp] = []
        self.pairing: StereoPairing[str, str] = StereoPairing(PairingSettings(**settings), give_up=self.given_up.append,
                                                              clock=lambda: self.now)

    def reasons(self) -> list[tuple[int, str]]:
        return [(record.stamp_ns, record.what) for record in self.given_up]


def test_pairs_that_come_before_the_camera_infos_wait_for_them_in_order():
    """The first pairs of a typical recording come before its camera infos: none is lost."""
    recorder = Recorder()
    pairing = recorder.pairing
    for stamp in (1, 2, 3):
        recorder.now = stamp
        assert pairing.add_image("left", f"L{stamp}", stamp_ns=stamp) == []
        assert pairing.add_image("right", f"R{stamp}", stamp_ns=stamp) == []
    assert pairing.waiting_for_camera_info == 3 and pairing.missing_infos() == ["left", "right"]
    assert pairing.add_info("left", "infoL") == []
    released = pairing.add_info("right", "infoR")
    assert [(pair.stamp_ns, pair.left, pair.right, pair.left_info, pair.arrival_s) for pair in released] == [
        (1, "L1", "R1", "infoL", 1.0), (2, "L2", "R2", "infoL", 2.0), (3, "L3", "R3", "infoL", 3.0)]
    assert recorder.given_up == []
    [pair] = pairing.add_image("right", "R4", stamp_ns=4) or pairing.add_image("left", "L4", stamp_ns=4)
    assert pair.stamp_ns == 4 and pairing.pairs_formed == 4


def test_pairs_waiting_for_camera_infos_are_bounded_and_the_oldest_recorded():
    recorder = Recorder(queue_size=2)
    pairing = recorder.pairing
    for stamp in (1, 2, 3):
        pairing.add_image("left", "L", stamp_ns=stamp)
        pairing.add_image("right", "R", stamp_ns=stamp)
    [record] = recorder.given_up
    assert (record.stamp_ns, record.what) == (1, "pair")
    assert record.reason == "no camera_info on left and right while 2 newer pairs formed (queue_size)"


def test_a_missing_right_image_is_recorded_when_the_next_pair_forms_and_the_end_names_the_rest():
    recorder = Recorder()
    pairing = recorder.pairing
    pairing.add_info("left", "infoL")
    pairing.add_info("right", "infoR")
    pairing.add_image("left", "L1", stamp_ns=1)  # its right image never comes
    pairing.add_image("left", "L2", stamp_ns=2)
    assert [pair.stamp_ns for pair in pairing.add_image("right", "R2", stamp_ns=2)] == [2]
    pairing.add_image("right", "R3", stamp_ns=3)  # the input ends before its left image
    pairing.give_up_all("the bag ended")
    assert recorder.reasons() == [(1, "left image"), (3, "right image")]
    assert recorder.given_up[1].reason == "the bag ended before a left image with its stamp came"


def test_changing_the_pairing_rule_gives_up_the_queued_images():
    recorder = Recorder()
    pairing = recorder.pairing
    pairing.add_image("left", "L1", stamp_ns=1)
    pairing.reconfigure(PairingSettings())
    assert recorder.given_up == [], "the same settings keep the queue"
    pairing.reconfigure(PairingSettings(approximate=True, tolerance_ns=5 * MS))
    assert recorder.reasons() == [(1, "left image")]
    assert recorder.given_up[0].reason.startswith("the pairing settings changed")
