"""The serving loop without ROS (hsm_ros.serving.server): rosbags' messages in, a recording sink
out, a stub matcher on the real worker thread. No rclpy is imported here."""

from __future__ import annotations

import gc
import threading
import tracemalloc
from dataclasses import dataclass, field

import numpy as np
import pytest

from hsm_ros.inference.checkpoint import Weights
from hsm_ros.inference.matcher import MatchResult
from hsm_ros.messages import rosbags_messages
from hsm_ros.regions import Region
from hsm_ros.serving import NodeSettings, StereoServer

WIDTH, HEIGHT = 96, 64
BUILD = rosbags_messages()


class Stages:
    """Stages that take no time; stage k's disparity is 10 k everywhere, plus ``offset``: 1000 for
    the matchers :meth:`with_search` makes (a region's refinement; without a deadline the frames
    run on the matcher the factory built)."""

    def __init__(self, offset: float = 0.0) -> None:
        self.offset = offset

    range_warning = None
    backend_warning = None
    backend_choice = None
    precision = "fp32"
    backend = "stub"
    warm_up_size = None
    weights = Weights.load(None)

    def describe_search(self) -> str:
        return "stub search"

    def with_search(self, **options) -> Stages:
        return Stages(offset=1000.0)

    def stages(self, left, right, *, channel_order, max_stage):
        for stage in range(1, max_stage + 1):
            value = 10.0 * stage + self.offset
            yield MatchResult(stage=stage, scale=64 >> stage, disparity=np.full(left.shape[:2], value, np.float32),
                              entropy=np.zeros(left.shape[:2], np.float32), max_disparity=128.0, bin_spacing=16.0,
                              compute_time_s=0.0, latency_s=0.0)


@dataclass
class Log:
    lines: list[tuple[str, str]] = field(default_factory=list)
    #: Set by each error.
    errored: threading.Event = field(default_factory=threading.Event)

    def info(self, text: str) -> None:
        self.lines.append(("info", text))

    def warning(self, text: str, *, throttled: bool = False) -> None:
        self.lines.append(("warning", text))

    def error(self, text: str, *, throttled: bool = False) -> None:
        self.lines.append(("error", text))
        self.errored.set()


class Output:
    """One frame's outputs, kept in ``frame`` (a dict); ``done`` released when it finishes."""

    def __init__(self, frame: dict, stage_done, done: threading.Semaphore) -> None:
        self.frame, self.stage_done, self.done = frame, stage_done, done
        self.answered = False

    def publish(self, result, *, final):
        self.frame["stages"].append(result.stage)
        self.answered = self.answered or final

    def follow_up(self, result):
        self.stage_done(result.stage)

    def finish(self, answer, info, *, roi=None):
        self.frame["answer"], self.frame["info"] = answer.stage, info
        self.frame["disparity"], self.frame["roi"] = answer.disparity, roi
        self.done.release()


class Recording:
    """A sink that keeps every frame's published stages and account."""

    def __init__(self) -> None:
        self.frames: list[dict] = []
        self.done = threading.Semaphore(0)

    def __call__(self, context, settings, stage_done) -> Output:
        frame = {"stamp": context.header.stamp.sec * 10**9 + context.header.stamp.nanosec, "stages": [],
                 "answer": None, "info": None}
        self.frames.append(frame)
        return Output(frame, stage_done, self.done)

    def wait(self, count: int = 1) -> None:
        for _ in range(count):
            assert self.done.acquire(timeout=30), f"{len(self.frames)} frames opened, fewer finished"


@pytest.fixture()
def server():
    log = Log()
    server = StereoServer(NodeSettings.from_values({}), log=log, clock_ns=lambda: 0, matcher_factory=lambda s: Stages())
    server.configure()
    sink = Recording()
    server.activate(sink)
    yield server, sink, log
    server.deactivate()
    server.cleanup()


def _send(server: StereoServer, stamp_ns: int, *, right_width: int = WIDTH, infos: bool = True) -> None:
    header = BUILD.header(stamp_ns, "camera_left")
    if infos:
        for side, info in zip(("left", "right"), BUILD.stereo_camera_infos(
                width=WIDTH, height=HEIGHT, focal_length=100.0, baseline=0.1, header=header)):
            server.add_info(side, info)
    pixels = np.random.default_rng(stamp_ns).integers(0, 256, (HEIGHT, WIDTH, 3), np.uint8)
    server.add_image("left", BUILD.image(pixels, encoding="rgb8", header=header))
    server.add_image("right", BUILD.image(pixels[:, :right_width].copy(), encoding="rgb8", header=header))


def test_a_pair_gives_every_stage_in_order_then_its_account(server):
    server, sink, _ = server
    _send(server, 1_000)
    sink.wait()
    [frame] = sink.frames
    assert frame["stamp"] == 1_000 and frame["stages"] == [1, 2, 3] and frame["answer"] == 3
    assert frame["info"]["stage"] == "3" and frame["info"]["deadline missed"] == "false"
    statistics = server.statistics
    assert (statistics.frames_received, statistics.frames_processed, statistics.final_stage_counts) == (1, 1, {3: 1})


def test_a_pair_that_cannot_be_matched_is_rejected_and_counted_by_reason(server):
    server, sink, log = server
    _send(server, 1_000, right_width=WIDTH // 2)
    assert log.errored.wait(timeout=30), "the bad pair was never refused"
    _send(server, 2_000)
    sink.wait()
    assert [frame["stamp"] for frame in sink.frames] == [2_000], "the bad pair opens no output"
    assert server.statistics.rejections == {"image size": 1}
    assert ("error", "skipped a frame: left 96x64 and right 48x64 differ in size") in log.lines


def test_a_bad_change_is_refused_with_nothing_changed_and_a_good_one_is_logged(server):
    server, _, log = server
    with pytest.raises(ValueError, match="max_stage"):
        server.change({"max_stage": 7})
    assert server.settings.max_stage == 3
    server.change({"max_stage": 2, "deadline_ms": 100})
    assert (server.settings.max_stage, server.settings.deadline_ms) == (2, 100.0)
    assert ("info", "max_stage: 3 -> 2") in log.lines


def test_what_waits_at_deactivation_is_given_up_with_the_reason(server):
    server, _, _ = server
    header = BUILD.header(5_000, "camera_left")
    server.add_image("left", BUILD.image(np.zeros((HEIGHT, WIDTH, 3), np.uint8), encoding="rgb8", header=header))
    server.deactivate()
    [record] = server.statistics.given_up
    assert (record.stamp_ns, record.what) == (5_000, "left image")
    assert record.reason == "the node was deactivated before a right image with its stamp came"
    assert server.statistics.images_unpaired == 1


def test_frames_through_the_server_leave_nothing_behind():
    """Hundreds of frames at 10 Hz (a fake clock: the recent-event windows hold 10 s of them):
    what the server still holds grows by less than 16 bytes a frame from 400 frames to 800 (a
    list that kept one small object per frame would grow by 50 or more)."""
    now = [0.0]
    server = StereoServer(NodeSettings.from_values({"deadline_ms": 100.0, "scale_policy": "fixed"}), log=Log(),
                          clock_ns=lambda: 0, matcher_factory=lambda s: Stages(), monotonic=lambda: now[0])
    server.configure()
    sink = Recording()
    server.activate(sink)

    def run(first: int, count: int) -> None:
        for index in range(first, first + count):
            now[0] = index / 10
            _send(server, 1 + index * 1_000, infos=index % 50 == 0)
            sink.wait()
            sink.frames.clear()

    try:
        run(0, 200)  # past the windows and every first-call allocation
        tracemalloc.start()
        snapshots = []
        for first in (200, 400):  # taken in the same state: the last frame's objects are in both
            run(first, 200 if first == 200 else 400)
            gc.collect()
            snapshots.append(tracemalloc.take_snapshot())
    finally:
        tracemalloc.stop()
        server.deactivate()
        server.cleanup()
    growth = sorted(snapshots[1].compare_to(snapshots[0], "lineno"), key=lambda stat: -stat.size_diff)
    kept = sum(stat.size_diff for stat in growth)
    assert kept < 400 * 16, f"{kept} bytes kept after 400 frames; most from {growth[:3]}"


def test_a_region_is_refined_into_the_answer_of_its_frame_and_published_alone(server):
    """Bug caught: the refinement computed but the answer published without it (or the crop's
    pixels pasted at the crop's origin rather than the region's)."""
    server, sink, _ = server
    server.add_regions([Region(x=50, y=20, width=16, height=12)], stamp_ns=1_000)
    _send(server, 1_000)
    sink.wait()
    [frame] = sink.frames
    disparity = frame["disparity"]
    assert (disparity[20:32, 50:66] == 1030).all()
    outside = np.ones(disparity.shape, bool)
    outside[20:32, 50:66] = False
    assert (disparity[outside] == 30).all()
    alone, window = frame["roi"]
    assert window == Region(x=50, y=20, width=16, height=12) and np.isinf(alone.disparity[outside]).all()
    assert frame["info"]["regions refined"] == "1" and frame["info"]["regions skipped"] == "0"
    assert server.statistics.regions_refined == 1


def test_a_stale_region_is_ignored_and_counted(server):
    """Bug caught: applying the newest set whatever its age (a tracker that stopped keeps its last
    boxes refined for ever)."""
    server, sink, _ = server
    server.add_regions([Region(x=50, y=20, width=16, height=12)], stamp_ns=1_000)
    _send(server, 1_000 + 600_000_000)  # roi_valid_s 0.5 by default
    sink.wait()
    [frame] = sink.frames
    assert frame["roi"] is None and "regions refined" not in frame["info"] and (frame["disparity"] == 30).all()
    assert server.statistics.region_sets_stale == 1
