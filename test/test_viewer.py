"""``hsm_view`` as a user's Foxglove app sees it: the Foxglove WebSocket protocol's own client
library (``test/foxglove_client``, installed by ``npm ci --prefix test/foxglove_client``; the
test skips by name where it is not installed and fails where HSM_REQUIRE_VIEWER_CLIENT is set, as
in CI) connects to a running ``hsm_view`` beside a running node, decodes the stage pictures with
the schemas the channels advertise, and reads, sets and is refused parameters."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_harness import StubMatcher, camera_infos

from hsm_ros.bench.node_driver import StereoClient
from hsm_ros.evaluation.visualize import BAR_HEIGHT
from hsm_ros.inference.matcher import MatchResult
from hsm_ros.messages import header_stamp_ns
from hsm_ros.ros.node import HsmNode
from hsm_ros.viewer import VIEWS, disparity_jpeg

CLIENT_DIR = Path(__file__).resolve().parent / "foxglove_client"
WIDTH, HEIGHT = 160, 96


def _client_command() -> list[str]:
    node = shutil.which("node")
    if node is None or not (CLIENT_DIR / "node_modules").is_dir():
        reason = ("the Foxglove client library is not installed here: npm ci --prefix test/foxglove_client "
                  f"(node: {node or 'not found'})")
        if os.environ.get("HSM_REQUIRE_VIEWER_CLIENT"):
            pytest.fail(reason)
        pytest.skip(reason)
    return [node, str(CLIENT_DIR / "client.mjs")]


class RampMatcher(StubMatcher):
    """Stage k's disparity runs from 10 k px at the left edge to 10 k + 20 px at the right, so
    that each stage's picture differs from the others' after the colour scale fits the scene."""

    def stages(self, left, right, *, channel_order, max_stage):
        ramp = np.linspace(0.0, 20.0, left.shape[1], dtype=np.float32)[None, :].repeat(left.shape[0], axis=0)
        for result in super().stages(left, right, channel_order=channel_order, max_stage=max_stage):
            yield MatchResult(**{**result.__dict__, "disparity": result.disparity + ramp})


def _wait_until(condition, message: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, message
        time.sleep(0.02)


def _viewer_subscribes(node: HsmNode, topic: str) -> bool:
    return any(info.node_name == "hsm_view" for info in node.get_subscriptions_info_by_topic(topic))


def _picture(path: str) -> np.ndarray:
    picture = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_COLOR)
    assert picture is not None, f"{path} is not an image"
    return picture.astype(np.float32)


def test_a_foxglove_client_watches_the_stages_and_steers_the_node(session, tmp_path):
    """The app's view of the node: every output advertised; stage 1's and stage 3's pictures
    decoded from the advertised schema, each the colour map of that stage's DisparityImage (and
    not of the other's); disparity/info as JSON with numbers; every parameter read; deadline_ms
    set to 50 from a number field (an integer on the wire: the node keeps it a float) and a negative
    value refused with the node's reason; and, with the client gone or never there, no subscription of hsm_view on the
    node's outputs. Bugs caught: subscribing every output at start (the node would compute for
    nobody), a channel fed by the wrong topic, a refusal that never reaches the app, a subscription left after the
    client leaves."""
    command = _client_command()
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: RampMatcher(),
                               parameter_overrides=[Parameter("scale_policy", value="fixed")]))
    client = StereoClient(session)
    client.wait_for_subscribers()
    view = subprocess.Popen([shutil.which("hsm_view", path=str(Path(sys.executable).parent)), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "ROS_DOMAIN_ID": str(session.domain_id)})
    try:
        ready = view.stdout.readline()
        assert "ws://127.0.0.1:" in ready, ready + view.stdout.read()
        url = ready.split()[4]
        _wait_until(lambda: "hsm_view" in node.get_node_names(), "hsm_view never joined the graph")

        feeding, left = threading.Event(), np.full((HEIGHT, WIDTH, 3), 128, np.uint8)

        def feed() -> None:
            stamp = 1_700_000_000_000_000_000
            while not feeding.wait(0.2):
                client.publish_pair(left, left, stamp, infos=camera_infos(WIDTH, HEIGHT), frame_id="camera_left")
                stamp += 100_000_000

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        watched = ["/disparity/stage_1", "/disparity/stage_3", "/disparity/info"]
        plan = {"topics": watched, "set": {"deadline_ms": 50}, "refused": {"deadline_ms": -5},
                "out": str(tmp_path), "timeout_s": 90}
        try:
            run = subprocess.run([*command, url, json.dumps(plan)], capture_output=True, text=True, timeout=120)
            unwatched = [topic for topic in ("/disparity/stage_2", "/depth", "/points2", "/left/image_rect")
                         if _viewer_subscribes(node, topic)]
        finally:
            feeding.set()
            feeder.join()
        assert run.returncode == 0, run.stdout + run.stderr
        seen = json.loads(run.stdout)
        assert not unwatched, f"hsm_view subscribed to {unwatched}, which no client watched"

        assert {channel["topic"] for channel in seen["advertised"]} >= {
            view_.topic if view_.topic.startswith("/") else f"/{view_.topic}" for view_ in VIEWS}
        sent = {topic: {header_stamp_ns(message.header): message for message in client.messages(topic.lstrip("/"))}
                for topic in watched[:2]}
        for topic, other in zip(watched[:2], reversed(watched[:2])):
            message = seen["messages"][topic]
            assert message["format"] == "jpeg" and message["frameId"] == "camera_left", message
            stamp = message["timestamp"]["seconds"] * 10**9 + message["timestamp"]["nanos"]
            found = _picture(message["data"])
            assert found.shape == (HEIGHT + BAR_HEIGHT, WIDTH, 3)
            expected, wrong = (cv2.imdecode(np.frombuffer(disparity_jpeg(source[stamp]), np.uint8),
                                            cv2.IMREAD_COLOR).astype(np.float32) for source in (sent[topic], sent[other]))
            assert np.abs(found - expected).mean() < 3.0, topic
            assert np.abs(found - wrong).mean() > 10.0, f"{topic}'s picture is also {other}'s"
        info = seen["messages"]["/disparity/info"]["status"][0]["values"]
        assert info["stage"] == 3 and info["deadline_missed"] is False and not isinstance(info["margin_ms"], str), info

        assert seen["parameters"]["deadline_ms"] == 0 and "max_disparity" in seen["parameters"]
        assert seen["set"] == [{"name": "deadline_ms", "type": "float64", "value": 50}], seen["set"]
        assert node.get_parameter("deadline_ms").type_ == Parameter.Type.DOUBLE and node.get_parameter("deadline_ms").value == 50.0
        assert any(status["level"] == 2 and "deadline_ms" in status["message"] and "-5" in status["message"]
                   for status in seen["status"]), seen["status"]
        assert seen["refused"] == [{"name": "deadline_ms", "type": "float64", "value": 50}], seen["refused"]

        _wait_until(lambda: not _viewer_subscribes(node, "/disparity/stage_1"),
                    "hsm_view kept its subscription after the client left")
    finally:
        view.send_signal(signal.SIGINT)
        log, _ = view.communicate(timeout=20)
    assert view.returncode == 0, log
