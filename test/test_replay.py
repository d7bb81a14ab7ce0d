"""hsm_replay: pacing, /clock, restamping, remaps, topic filters, errors (real rclpy and DDS)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image

from hsm_ros.bag.io import BagReader
from hsm_ros.bag.replay import Replayer, ReplayOptions, parse_remap
from hsm_ros.ros.client import RosSession

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"
FRAMES = 6


class Recorder:
    def __init__(self, session: RosSession, topics: dict[str, type], *, best_effort: bool = True) -> None:
        self.node = rclpy.create_node("recorder", context=session.context)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE)
        self.received: dict[str, list] = {topic: [] for topic in topics}
        self._lock = threading.Lock()
        for topic, kind in topics.items():
            self.node.create_subscription(kind, topic, lambda m, t=topic: self._record(t, m), qos)
        session.add(self.node)

    def _record(self, topic, message):
        with self._lock:
            self.received[topic].append((message, time.monotonic()))

    def wait(self, topic: str, count: int, timeout_s: float = 20.0) -> list:
        deadline = time.monotonic() + timeout_s
        while len(self.received[topic]) < count:
            assert time.monotonic() < deadline, (f"{topic}: {len(self.received[topic])} of {count}, stamps "
                                                 f"{[m.header.stamp.nanosec for m, _ in self.received[topic]]}")
            time.sleep(0.01)
        return self.received[topic]


@pytest.fixture()
def session():
    ros = RosSession()
    yield ros
    ros.close()


def _replay(session, options: ReplayOptions, bag: Path = SAMPLE):
    node = rclpy.create_node("replayer", context=session.context)
    session.add(node)
    replayer = Replayer(node, BagReader(bag), options)
    time.sleep(0.5)  # discovery
    started = time.monotonic()
    result = replayer.run()
    return result, time.monotonic() - started


def test_plays_every_message_at_the_recorded_pace(session):
    recorder = Recorder(session, {"/left/image_rect": Image, "/right/camera_info": CameraInfo})
    result, duration = _replay(session, ReplayOptions(rate=2.0))
    assert result.published == FRAMES * 5 and result.stopped_early is None
    left = recorder.wait("/left/image_rect", FRAMES)
    stamps = [m.header.stamp.nanosec for m, _ in left]
    assert stamps == sorted(stamps) and len(set(stamps)) == FRAMES  # original stamps kept
    assert 0.2 <= duration < 1.5  # 0.5 s of bag at rate 2 = 0.25 s
    recorder.wait("/right/camera_info", FRAMES)


def test_topics_filter_remap_clock_and_restamp(session):
    recorder = Recorder(session, {"/stereo/left/image_rect": Image, "/right/image_rect": Image, "/clock": Clock,
                                  "/left/camera_info": CameraInfo}, best_effort=False)
    options = ReplayOptions(rate=5.0, topics=["/left/image_rect", "/right/image_rect"], clock=True, restamp=True,
                            remaps=dict([parse_remap("/left/image_rect:=/stereo/left/image_rect")]))
    before_ns = time.time_ns()
    result, _ = _replay(session, options)
    assert result.published == 2 * FRAMES
    left = recorder.wait("/stereo/left/image_rect", FRAMES)
    right = recorder.wait("/right/image_rect", FRAMES)
    clocks = recorder.wait("/clock", 2 * FRAMES)
    assert recorder.received["/left/camera_info"] == []
    left_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m, _ in left]
    right_stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m, _ in right]
    assert left_stamps == right_stamps, "a restamped pair must stay a pair"
    assert all(stamp >= before_ns for stamp in left_stamps)
    assert clocks[0][0].clock.sec == 1_700_000_000
    # /clock follows the published messages one by one: in time order across topics, as recorded,
    # not each topic's messages one after the other.
    times = [message.clock.sec * 10**9 + message.clock.nanosec for message, _ in clocks]
    assert times == sorted(times) and len(set(times)) == FRAMES


def test_waits_until_reliable_subscribers_acknowledge(session):
    recorder = Recorder(session, {"/left/image_rect": Image}, best_effort=False)
    node = rclpy.create_node("acknowledged", context=session.context)
    session.add(node)
    options = ReplayOptions(rate=100.0, topics=["/left/image_rect"], wait_for_all_acked_ms=10_000)
    replayer = Replayer(node, BagReader(SAMPLE), options)
    time.sleep(0.5)
    replayer.run()
    assert replayer.wait_for_all_acked() == []
    assert len(recorder.wait("/left/image_rect", FRAMES, timeout_s=5.0)) == FRAMES


def test_loop_plays_again(session):
    recorder = Recorder(session, {"/left/camera_info": CameraInfo}, best_effort=False)
    node = rclpy.create_node("looper", context=session.context)
    session.add(node)
    replayer = Replayer(node, BagReader(SAMPLE), ReplayOptions(rate=10.0, loop=True, topics=["/left/camera_info"]))
    time.sleep(0.5)
    replayer.run(should_stop=lambda: replayer.result.published >= 2 * FRAMES + 1)
    assert len(recorder.wait("/left/camera_info", 2 * FRAMES)) >= 2 * FRAMES


def test_start_offset_skips_the_beginning(session):
    recorder = Recorder(session, {"/left/camera_info": CameraInfo}, best_effort=False)
    result, _ = _replay(session, ReplayOptions(rate=10.0, start_offset_s=0.25, topics=["/left/camera_info"]))
    assert result.published == 3  # frames at 0.3, 0.4, 0.5 s
    stamps = [m.header.stamp.nanosec for m, _ in recorder.wait("/left/camera_info", 3)]
    assert stamps == [300_000_000, 400_000_000, 500_000_000]


def test_bad_options():
    with pytest.raises(ValueError, match="rate"):
        ReplayOptions(rate=0)
    with pytest.raises(ValueError, match="wait-for-all-acked must be 0 \\(forever\\) or positive, got -5 ms"):
        ReplayOptions(wait_for_all_acked_ms=-5)
    with pytest.raises(ValueError, match="FROM:=TO"):
        parse_remap("/a=/b")


def _cli(*arguments: str, domain: int) -> subprocess.CompletedProcess:
    executable = shutil.which("hsm_replay", path=str(Path(sys.executable).parent))
    assert executable, "hsm_replay is not installed next to this Python"
    return subprocess.run([executable, *arguments], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "ROS_DOMAIN_ID": str(domain)})


def test_installed_cli_replays_to_another_process(session):
    # Reliable here: best effort across processes may drop a message, and this test counts them.
    recorder = Recorder(session, {"/left/image_rect": Image}, best_effort=False)
    done = _cli(str(SAMPLE), "--rate", "4", "--delay", "2.5", domain=session.domain_id)
    assert done.returncode == 0, done.stderr
    assert "published 30 messages" in done.stdout
    assert len(recorder.wait("/left/image_rect", FRAMES)) == FRAMES


def test_cli_errors(tmp_path, session):
    (tmp_path / "notes.mcap").write_text("not a bag")
    done = _cli(str(tmp_path / "notes.mcap"), domain=session.domain_id)
    assert done.returncode == 1 and "not an MCAP file" in done.stderr
    done = _cli(str(SAMPLE), "--wait-for-all-acked", "-5", domain=session.domain_id)
    assert done.returncode == 1 and "wait-for-all-acked must be 0 (forever) or positive, got -5 ms" in done.stderr
    done = _cli(str(tmp_path / "absent"), domain=session.domain_id)
    assert done.returncode == 1 and "no such bag" in done.stderr
    data = next(SAMPLE.glob("*.mcap")).read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.7)])
    done = _cli(str(tmp_path / "cut.mcap"), "--rate", "10", domain=session.domain_id)
    assert done.returncode == 1 and "stopped after" in done.stderr and "truncated" in done.stderr
    assert "published" in done.stdout
