"""hsm_replay: pacing, /clock, restamping (across loops too), remaps, topic filters, waiting for
subscribers, Ctrl-C, errors (real rclpy and DDS, the installed CLI as its own process)."""

from __future__ import annotations

import os
import shutil
import signal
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
from stereo_msgs.msg import DisparityImage

from hsm_ros.bench.node_driver import RosSession
from hsm_ros.datasets.synthetic_bag import FIRST_STAMP_NS, make_bag
from hsm_ros.messages import BagError, BagReader
from hsm_ros.ros.replay import Replayer, ReplayOptions, message_class, parse_remap
from hsm_ros.topics import BAG_TOPICS as TOPICS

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


def _wait_for_match(node, recorder: Recorder, timeout_s: float = 10.0) -> None:
    """Poll until each of ``node``'s publishers on a topic ``recorder`` subscribes to has matched
    its subscription (a volatile publisher's messages reach only matched subscribers)."""
    publishers = [publisher for publisher in node.publishers if publisher.topic_name in recorder.received]
    assert publishers, f"{node.get_name()} publishes none of {sorted(recorder.received)}"
    deadline = time.monotonic() + timeout_s
    while unmatched := [publisher.topic_name for publisher in publishers if publisher.get_subscription_count() == 0]:
        assert time.monotonic() < deadline, f"no subscriber matched {unmatched} within {timeout_s} s"
        time.sleep(0.01)


def _replay(session, recorder: Recorder, options: ReplayOptions, bag: Path = SAMPLE):
    node = rclpy.create_node("replayer", context=session.context)
    session.add(node)
    replayer = Replayer(node, BagReader(bag), options)
    _wait_for_match(node, recorder)
    started = time.monotonic()
    result = replayer.run()
    return result, time.monotonic() - started


def test_plays_every_message_at_the_recorded_pace(session):
    recorder = Recorder(session, {"/left/image_rect": Image, "/right/camera_info": CameraInfo})
    result, duration = _replay(session, recorder, ReplayOptions(rate=2.0))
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
    result, _ = _replay(session, recorder, options)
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
    _wait_for_match(node, recorder)
    replayer.run()
    assert replayer.wait_for_all_acked() == []
    assert len(recorder.wait("/left/image_rect", FRAMES, timeout_s=5.0)) == FRAMES


def test_loop_plays_again(session):
    recorder = Recorder(session, {"/left/camera_info": CameraInfo}, best_effort=False)
    node = rclpy.create_node("looper", context=session.context)
    session.add(node)
    replayer = Replayer(node, BagReader(SAMPLE), ReplayOptions(rate=10.0, loop=True, topics=["/left/camera_info"]))
    _wait_for_match(node, recorder)
    replayer.run(should_stop=lambda: replayer.result.published >= 2 * FRAMES + 1)
    assert len(recorder.wait("/left/camera_info", 2 * FRAMES)) >= 2 * FRAMES


def test_restamped_loops_keep_time_moving_forward(session):
    topics = {"/left/image_rect": Image, "/right/image_rect": Image, "/left/camera_info": CameraInfo}
    recorder = Recorder(session, topics, best_effort=False)
    node = rclpy.create_node("restamping_looper", context=session.context)
    session.add(node)
    replayer = Replayer(node, BagReader(SAMPLE), ReplayOptions(rate=20.0, loop=True, restamp=True, topics=list(topics)))
    assert replayer.wait_for_subscribers() == []
    passes = 3
    replayer.run(should_stop=lambda: replayer.result.published >= passes * len(topics) * FRAMES)
    stamps = {topic: [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                      for m, _ in recorder.wait(topic, passes * FRAMES)] for topic in topics}
    left = stamps["/left/image_rect"]
    assert all(earlier < later for earlier, later in zip(left, left[1:])), f"stamps go back or repeat: {left}"
    assert stamps["/right/image_rect"] == left and stamps["/left/camera_info"] == left, "a frame must share one stamp"


def test_start_offset_skips_the_beginning(session):
    recorder = Recorder(session, {"/left/camera_info": CameraInfo}, best_effort=False)
    result, _ = _replay(session, recorder, ReplayOptions(rate=10.0, start_offset_s=0.25,
                                                          topics=["/left/camera_info"]))
    assert result.published == 3  # frames at 0.3, 0.4, 0.5 s
    stamps = [m.header.stamp.nanosec for m, _ in recorder.wait("/left/camera_info", 3)]
    assert stamps == [300_000_000, 400_000_000, 500_000_000]


def test_unknown_message_type():
    """A type rclpy cannot import is a BagError naming it (the replay then skips its topic)."""
    with pytest.raises(BagError, match="cannot decode message type 'nonexistent_msgs/msg/Foo'"):
        message_class("nonexistent_msgs/msg/Foo")


def test_bad_options():
    with pytest.raises(ValueError, match="rate"):
        ReplayOptions(rate=0)
    with pytest.raises(ValueError, match="wait-for-all-acked must be 0 \\(forever\\) or positive, got -5 ms"):
        ReplayOptions(wait_for_all_acked_ms=-5)
    with pytest.raises(ValueError, match="wait-for-subscribers must be 0 \\(no wait\\) or positive, got -1 s"):
        ReplayOptions(wait_for_subscribers_s=-1)
    with pytest.raises(ValueError, match="FROM:=TO"):
        parse_remap("/a=/b")


def _executable() -> str:
    executable = shutil.which("hsm_replay", path=str(Path(sys.executable).parent))
    assert executable, "hsm_replay is not installed next to this Python"
    return executable


def _cli(*arguments: str, domain: int) -> subprocess.CompletedProcess:
    return subprocess.run([_executable(), *arguments], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "ROS_DOMAIN_ID": str(domain)})


BAG_TYPES = {TOPICS["left_image"]: Image, TOPICS["right_image"]: Image, TOPICS["left_info"]: CameraInfo,
             TOPICS["right_info"]: CameraInfo, TOPICS["ground_truth"]: DisparityImage}


def test_installed_cli_replays_to_another_process(session):
    # Reliable here: best effort across processes may drop a message, and this test counts them.
    recorder = Recorder(session, BAG_TYPES, best_effort=False)
    done = _cli(str(SAMPLE), "--rate", "4", domain=session.domain_id)
    assert done.returncode == 0, done.stderr
    assert "published 30 messages" in done.stdout and "no subscriber" not in done.stderr
    for topic in BAG_TYPES:
        assert len(recorder.wait(topic, FRAMES)) == FRAMES


@pytest.fixture(scope="module")
def camera_sized_bag(tmp_path_factory) -> Path:
    """Two 1280x720 frames: without a wait for subscribers, discovery costs the first one."""
    return make_bag(tmp_path_factory.mktemp("bags") / "hd", frames=2, width=1280, height=720, max_disparity=128,
                    progress=False)


def test_cli_waits_for_subscribers_so_the_first_frame_arrives(session, camera_sized_bag):
    # hsm_node's four inputs, best effort as it subscribes; nobody takes the bag's ground truth.
    inputs = {topic: kind for topic, kind in BAG_TYPES.items() if topic != TOPICS["ground_truth"]}
    recorder = Recorder(session, inputs)
    images = {TOPICS["left_image"]: Image, TOPICS["right_image"]: Image}
    started = time.monotonic()
    done = _cli(str(camera_sized_bag), "--delay", "0", "--wait-for-subscribers", "60", domain=session.domain_id)
    assert done.returncode == 0, done.stderr
    assert time.monotonic() - started < 30, "it waited for the bound (the ground truth's subscriber), not the match"
    assert "no subscriber" not in done.stderr
    for topic in images:
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m, _ in recorder.wait(topic, 2)]
        assert stamps == [FIRST_STAMP_NS, FIRST_STAMP_NS + 100_000_000], f"{topic}: {stamps}"


def test_cli_says_when_nobody_subscribes(session):
    done = _cli(str(SAMPLE), "--topics", "/left/camera_info", "--rate", "10", "--wait-for-subscribers", "0.2",
                domain=session.domain_id)
    assert done.returncode == 0, done.stderr
    assert "hsm_replay: warning: no subscriber on /left/camera_info within 0.2 s; playing anyway" in done.stderr
    assert "published 6 messages" in done.stdout


@pytest.mark.parametrize("parent", ["terminal", "script"])
@pytest.mark.parametrize("loop", [True, False], ids=["loop", "once"])
def test_ctrl_c_exits_cleanly(session, loop, parent):
    """SIGINT as a terminal's Ctrl-C sends it, and as a script sends it to a background job, which
    starts with SIGINT ignored (where only rclpy's own handler would see it)."""
    recorder = Recorder(session, {"/left/image_rect": Image}, best_effort=False)
    # Looping fast (publishing most of the time), or one slow pass still playing when the signal comes.
    arguments = ["--topics", "/left/image_rect", "--rate", "50" if loop else "0.2", *(["--loop"] if loop else [])]
    ignore_sigint = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if parent == "script" else None
    process = subprocess.Popen([_executable(), str(SAMPLE), *arguments], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, preexec_fn=ignore_sigint,
                               env={**os.environ, "ROS_DOMAIN_ID": str(session.domain_id)})
    try:
        recorder.wait("/left/image_rect", 2)  # it is publishing
        process.send_signal(signal.SIGINT)
        interrupted = time.monotonic()
        output, _ = process.communicate(timeout=10)
        took = time.monotonic() - interrupted
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, output
    assert took < 1.5, f"took {took:.2f} s to exit"  # about 0.5 s here; slack for a loaded machine
    assert "Error" not in output and "Traceback" not in output, output
    assert "interrupted: published" in output


def test_cli_errors(tmp_path, session):
    (tmp_path / "notes.mcap").write_text("not a bag")
    done = _cli(str(tmp_path / "notes.mcap"), domain=session.domain_id)
    assert done.returncode == 1 and "not an MCAP file" in done.stderr
    done = _cli(str(SAMPLE), "--wait-for-all-acked", "-5", domain=session.domain_id)
    assert done.returncode == 1 and "wait-for-all-acked must be 0 (forever) or positive, got -5 ms" in done.stderr
    done = _cli(str(SAMPLE), "--wait-for-subscribers", "-1", domain=session.domain_id)
    assert done.returncode == 1 and "wait-for-subscribers must be 0 (no wait) or positive, got -1 s" in done.stderr
    done = _cli(str(tmp_path / "absent"), domain=session.domain_id)
    assert done.returncode == 1 and "no such bag" in done.stderr
    data = next(SAMPLE.glob("*.mcap")).read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.7)])
    done = _cli(str(tmp_path / "cut.mcap"), "--rate", "10", "--wait-for-subscribers", "0", domain=session.domain_id)
    assert done.returncode == 1 and "stopped after" in done.stderr and "truncated" in done.stderr
    assert "published" in done.stdout
