"""The node's health logic with a fake clock: rates, recent shares, an expiring error, and the
diagnosis of an input topic that delivers nothing."""

from __future__ import annotations

import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.topic_endpoint_info import TopicEndpointInfo

from hsm_ros.ros.health import input_problem
from hsm_ros.serving import ExpiringText, LossReport, RecentEvents


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_the_rate_counts_the_window_only():
    clock = FakeClock()
    rate = RecentEvents(window_s=10.0, clock=clock)
    for _ in range(20):
        rate.add()
        clock.now += 0.5  # 2 Hz
    assert rate.rate_hz() == pytest.approx(2.0, abs=0.11)
    clock.now += 20
    assert rate.rate_hz() == 0.0


def test_recent_share_forgets_old_events():
    clock = FakeClock()
    share = RecentEvents(window_s=10.0, clock=clock)
    assert share.share() == (0.0, 0)
    share.add(True)
    clock.now += 6
    share.add(False)
    share.add(False)
    assert share.share() == (pytest.approx(1 / 3), 3)
    clock.now += 5  # the miss is 11 s old
    assert share.share() == (0.0, 2)


def test_the_last_error_clears_after_its_window():
    clock = FakeClock()
    error = ExpiringText(keep_s=10.0, clock=clock)
    assert error.get() == ""
    error.set("skipped a frame: bad encoding")
    clock.now += 9
    assert error.get() == "skipped a frame: bad encoding"
    clock.now += 2
    assert error.get() == ""


def _publisher(reliability: ReliabilityPolicy) -> TopicEndpointInfo:
    return TopicEndpointInfo(node_name="camera", node_namespace="/",
                             qos_profile=QoSProfile(depth=1, reliability=reliability))


def test_input_problem_names_the_missing_publisher_and_the_remap():
    subscription = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    topic, relative = "/stereo/left/image_rect", "left/image_rect"
    assert input_problem(topic, subscription, [], relative_name=relative) == "no publisher on /stereo/left/image_rect"
    problem = input_problem(topic, subscription, [], relative_name=relative, same_name_elsewhere=["/left/image_rect"])
    assert "-r left/image_rect:=/left/image_rect" in problem
    assert input_problem("/left/image_rect", subscription, [_publisher(ReliabilityPolicy.RELIABLE)],
                         relative_name=relative) is None


def test_input_problem_names_an_incompatible_qos():
    reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    problem = input_problem("/left/image_rect", reliable, [_publisher(ReliabilityPolicy.BEST_EFFORT)],
                            relative_name="left/image_rect")
    assert "incompatible" in problem and "qos_overrides./left/image_rect.subscription.reliability" in problem
    # One compatible publisher is enough for frames to arrive.
    assert input_problem("/left/image_rect", reliable, [_publisher(ReliabilityPolicy.BEST_EFFORT),
                                                        _publisher(ReliabilityPolicy.RELIABLE)],
                         relative_name="left/image_rect") is None


def test_input_problem_names_the_other_transport_and_its_parameter():
    subscription = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    problem = input_problem("/left/image_rect", subscription, [], relative_name="left/image_rect",
                            other_transport=("/left/image_rect/compressed", "compressed"))
    assert problem == ("no publisher on /left/image_rect; /left/image_rect/compressed has publishers: start the "
                       "node with -p image_transport:=compressed")


def test_a_loss_report_is_throttled_and_loses_no_count():
    clock = FakeClock()
    report = LossReport(every_s=5.0, clock=clock)
    assert report.report({"stale": 0, "unpaired": 0}) is None, "nothing lost: no report"
    counts, advice = report.report({"stale": 2, "unpaired": 0})
    assert counts == "2 pairs dropped unprocessed (a newer pair overtook them while the worker was busy) (total 2)"
    assert advice.startswith("The node matches one pair at a time") and "approximate_sync" not in advice, (
        "no image went unpaired: no pairing advice")
    clock.now += 1.0
    assert report.report({"stale": 3, "unpaired": 1}) is None, "throttled"
    clock.now += 4.0
    # What came during the quiet period is in the next report, one of a kind said as one.
    counts, advice = report.report({"stale": 3, "unpaired": 1})
    assert counts == ("1 pair dropped unprocessed (a newer pair overtook it while the worker was busy) (total 3); "
                      "1 image never paired (none with its stamp arrived on the other side) (total 1)")
    assert "approximate_sync" in advice
    clock.now += 10.0
    assert report.report({"stale": 3, "unpaired": 1}) is None, "nothing new: no report"
