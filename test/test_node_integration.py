"""hsm_node as an AV stack meets it (real rclpy and DDS; processes where a user has processes):
point clouds, compressed input, lifecycle, QoS overrides, parameter files, start-up errors, inputs
that deliver nothing, diagnostics under sim time, camera_info checks and a quiet Ctrl-C."""

from __future__ import annotations

import functools
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
from conftest import REPO, awkward_bag, textured_pair
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_harness import StubMatcher, camera_infos
from sensor_msgs.msg import CompressedImage, Image

from hsm_ros.bench.node import RELIABLE_INPUTS
from hsm_ros.bench.node_driver import NodeProcess, RosSession, StereoClient
from hsm_ros.datasets.synthetic_bag import make_bag
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.messages import BagReader, decode_compressed, disparity_array, image_to_array, point_cloud_array
from hsm_ros.ros.node import HsmLifecycleNode, HsmNode
from hsm_ros.serving.settings import SPECS

HEIGHT, WIDTH = 96, 160


def _wait_until(condition, message: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, message
        time.sleep(0.02)


def _play(client: StereoClient, bag: Path, extra_topics: dict[str, type] | None = None) -> None:
    """Publish a bag's messages in order from the client (reliable), as hsm_replay does, one
    frame at a time: the next pair goes out once the node answered the last (the node drops a
    pair that a newer one overtakes, by design)."""
    publishers = dict(client.publishers)
    for topic, kind in (extra_topics or {}).items():
        publishers[topic] = client.node.create_publisher(kind, topic, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE))
    _wait_until(lambda: all(publishers[topic].get_subscription_count() > 0 for topic in extra_topics or {}),
                "the node never subscribed to the compressed topics")
    frames = 0
    for message in BagReader(bag).messages():
        topic = message.topic.lstrip("/")
        if topic in publishers:
            publishers[topic].publish(message.data)  # the stored CDR bytes, as hsm_replay publishes them
        if topic.startswith("right/image_rect"):
            frames += 1
            client.wait_for("disparity", frames, timeout_s=120)


def _call(node, service_type, name: str, request, timeout_s: float = 20.0):
    client = node.create_client(service_type, name)
    assert client.wait_for_service(timeout_sec=timeout_s), f"{name} never appeared"
    future = client.call_async(request)
    _wait_until(future.done, f"{name} did not answer", timeout_s)
    return future.result()


# --- outputs people consume ----------------------------------------------------------------
def test_points2_from_a_synthetic_bag_match_reprojection_and_ground_truth(session, tmp_path):
    bag = make_bag(tmp_path / "bag", frames=1, width=640, height=384, max_disparity=96, progress=False)
    node = session.add(HsmNode(context=session.context, parameter_overrides=[
        Parameter("max_disparity", value=128), Parameter("publish_points", value=True)]))
    client = StereoClient(session)
    client.wait_for_subscribers(outputs=("disparity", "points2"))
    _play(client, bag)
    [cloud] = client.wait_for("points2", 1, timeout_s=120)  # a companion: after the statistics
    [disparity] = client.wait_for("disparity", 1)
    assert cloud.header == disparity.header and cloud.header.frame_id == "camera_left"
    assert (cloud.height, cloud.width, cloud.is_dense) == (384, 640, False)
    assert [field.name for field in cloud.fields] == ["x", "y", "z", "rgb"]
    xyz, rgb = point_cloud_array(cloud)

    # Independent reprojection: OpenCV's Q from the camera infos (as stereoRectify writes it).
    messages = {message.topic: message.decode() for message in BagReader(bag).messages()}
    left_info, right_info = messages["/left/camera_info"], messages["/right/camera_info"]
    fx, cx, cy = left_info.p[0], left_info.p[2], left_info.p[6]
    baseline = -right_info.p[3] / right_info.p[0]
    q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, fx],
                  [0, 0, 1 / baseline, (cx - right_info.p[2]) / baseline]], np.float64)
    raw = disparity_array(disparity)
    expected = cv2.reprojectImageTo3D(np.nan_to_num(raw, nan=-1).astype(np.float32), q)
    valid = np.isfinite(raw) & (raw >= SPECS["depth_min_disparity"].default)  # within the default range limit
    assert valid.mean() > 0.7  # the rest is mostly the sky (under 1 px), beyond the range limit
    np.testing.assert_allclose(xyz[valid], expected[valid], rtol=1e-4, atol=1e-4)
    assert np.isnan(xyz[~valid]).all()
    left_rgb, _ = image_to_array(messages["/left/image_rect"])
    np.testing.assert_array_equal(rgb[valid], left_rgb[valid])

    # Against ground truth: the points lie at the scene's depth, to within the matcher's error
    # (counted in disparity, where it is uniform: 3 px at the far end is a large share of depth).
    truth = disparity_array(messages["/ground_truth/disparity"])
    known = valid & np.isfinite(truth) & (truth > 1)
    error_px = np.abs(fx * baseline / xyz[known][:, 2] - truth[known])
    assert np.mean(error_px > 3) < 0.1, f"{np.mean(error_px > 3):.1%} of points off by more than 3 px"
    assert np.median(error_px) < 1.0, f"median error {np.median(error_px):.2f} px"
    assert node.server.statistics.frames_processed == 1


def test_a_compressed_bag_plays_through_the_node(session, tmp_path, reference_dir):
    bag = make_bag(tmp_path / "bag", frames=2, width=WIDTH, height=HEIGHT, max_disparity=48, progress=False,
                   compressed="png")
    weights = str(reference_dir / "random_official.tar")
    session.add(HsmNode(context=session.context, parameter_overrides=[
        Parameter("weights", value=weights), Parameter("max_disparity", value=128),
        Parameter("precision", value="fp32"), Parameter("image_transport", value="compressed")]))
    client = StereoClient(session)
    _wait_until(lambda: client.subscriptions["disparity"].get_publisher_count() > 0, "the node never published")
    _play(client, bag, {"left/image_rect/compressed": CompressedImage, "right/image_rect/compressed": CompressedImage})
    received = client.wait_for("disparity", 2, timeout_s=60)
    # png is lossless: the node sees exactly the recorded frames.
    messages = [message.decode() for message in BagReader(bag).messages()
                if message.msgtype == "sensor_msgs/msg/CompressedImage"]
    lefts = [decode_compressed(m) for m in messages if m.header.frame_id == "camera_left"]
    rights = [decode_compressed(m) for m in messages if m.header.frame_id == "camera_right"]
    assert len(lefts) == len(rights) == 2
    matcher = StereoMatcher(weights=weights, max_disparity=128, precision="fp32")
    for message, (left, order), (right, _) in zip(received, lefts, rights):
        expected = list(matcher.stages(left, right, channel_order=order))[-1].disparity
        np.testing.assert_allclose(disparity_array(message), expected, atol=1e-4)


# --- lifecycle ----------------------------------------------------------------------------
def test_lifecycle_transitions_through_the_lifecycle_services(session):
    built = []

    def factory(settings):
        built.append(settings)
        return StubMatcher()

    node = session.add(HsmLifecycleNode(context=session.context, matcher_factory=factory))
    client = StereoClient(session)
    caller = client.node

    def state() -> int:
        return _call(caller, GetState, "/hsm_node/get_state", GetState.Request()).current_state.id

    def change(transition: int) -> bool:
        return _call(caller, ChangeState, "/hsm_node/change_state",
                     ChangeState.Request(transition=Transition(id=transition))).success

    subscribed = lambda: client.publishers["left/image_rect"].get_subscription_count() > 0  # noqa: E731
    assert state() == State.PRIMARY_STATE_UNCONFIGURED and built == []
    assert change(Transition.TRANSITION_CONFIGURE) and state() == State.PRIMARY_STATE_INACTIVE
    assert len(built) == 1, "configure loads the network"
    time.sleep(0.5)  # an absence: give discovery the time it takes to show a subscription
    assert not subscribed(), "an inactive node subscribes to nothing"
    assert change(Transition.TRANSITION_ACTIVATE) and state() == State.PRIMARY_STATE_ACTIVE
    client.wait_for_subscribers()
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1_000, infos=camera_infos(WIDTH, HEIGHT))
    assert client.wait_for("disparity", 1)[0].header.stamp.nanosec == 1_000
    assert change(Transition.TRANSITION_DEACTIVATE) and state() == State.PRIMARY_STATE_INACTIVE
    _wait_until(lambda: not subscribed(), "deactivate left the subscriptions in place")
    assert change(Transition.TRANSITION_CLEANUP) and state() == State.PRIMARY_STATE_UNCONFIGURED
    assert node.server.matcher is None
    assert change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) and state() == State.PRIMARY_STATE_FINALIZED


def test_a_lifecycle_configure_with_bad_weights_fails_and_says_why(session, tmp_path):
    (tmp_path / "broken.pt").write_bytes(b"garbage")
    node = session.add(HsmLifecycleNode(context=session.context,
                                        parameter_overrides=[Parameter("weights", value=str(tmp_path / "broken.pt"))]))
    caller = StereoClient(session).node
    response = _call(caller, ChangeState, "/hsm_node/change_state",
                     ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE)))
    assert not response.success
    state = _call(caller, GetState, "/hsm_node/get_state", GetState.Request()).current_state.id
    assert state == State.PRIMARY_STATE_UNCONFIGURED and node.server.matcher is None


# --- QoS and parameters ---------------------------------------------------------------------
def test_qos_overrides_are_the_standard_parameters(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                               parameter_overrides=[
                                   Parameter("qos_overrides./left/image_rect.subscription.reliability", value="reliable"),
                                   Parameter("qos_overrides./disparity.publisher.depth", value=3)]))
    subscriptions = {subscription.topic_name: subscription.qos_profile for subscription in node.subscriptions}
    publishers = {publisher.topic_name: publisher.qos_profile for publisher in node.publishers}
    assert subscriptions["/left/image_rect"].reliability == ReliabilityPolicy.RELIABLE
    assert subscriptions["/right/image_rect"].reliability == ReliabilityPolicy.BEST_EFFORT
    assert publishers["/disparity"].depth == 3
    assert publishers["/disparity/stage_1"].depth == 1 and publishers["/points2"].depth == 1
    assert publishers["/disparity/stage_1"].reliability == ReliabilityPolicy.RELIABLE
    assert node.get_parameter("qos_overrides./right/image_rect.subscription.depth").value == 5


def test_an_integer_for_a_double_is_accepted_at_runtime(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                               parameter_overrides=[Parameter("deadline_ms", value=100)]))
    assert node.get_parameter("deadline_ms").value == 100.0
    [result] = node.set_parameters([Parameter("deadline_ms", value=150)])
    assert result.successful, result.reason
    assert node.get_parameter("deadline_ms").type_ == Parameter.Type.DOUBLE
    assert node.server.settings.deadline_ms == 150.0


def test_the_params_file_applies_under_a_namespace_and_integers_pass_as_doubles(tmp_path, reference_dir):
    # The README's command: -r __ns:=/stereo --params-file config/hsm.yaml (with values changed).
    text = (REPO / "config" / "hsm.yaml").read_text()
    params = tmp_path / "hsm.yaml"
    params.write_text(text.replace("deadline_ms: 0.0", "deadline_ms: 150").replace("max_stage: 3", "max_stage: 1"))
    session = RosSession()
    node = NodeProcess(session, ["-r", "__ns:=/stereo", "--params-file", str(params),
                                 "-p", f"weights:={reference_dir / 'random_official.tar'}", "-p", "input_scale:=1"])
    try:
        caller = rclpy.create_node("caller", context=session.context)
        session.add(caller)
        response = _call(caller, GetParameters, "/stereo/hsm_node/get_parameters",
                         GetParameters.Request(names=["deadline_ms", "max_stage", "input_scale"]), timeout_s=60)
        assert [value.double_value for value in response.values[::2]] == [150.0, 1.0]
        assert response.values[1].integer_value == 1
    finally:
        code = node.stop()
        session.close()
    assert code == 0, node.log
    assert "/stereo/left/image_rect" in node.log and "/stereo/disparity" in node.log, "start-up log names topics"


@pytest.mark.parametrize(("argument", "message"), [
    ("max_stage:=7", "max_stage"), ("deadline_reference:=soon", "deadline_reference must be one of"),
])
def test_an_invalid_start_up_value_is_one_line_and_exit_1(argument, message):
    session = RosSession()
    node = NodeProcess(session, ["-p", argument])
    try:
        output, _ = node.process.communicate(timeout=60)
    finally:
        session.close()
    assert node.process.returncode == 1, output
    assert "Traceback" not in output and message in output
    assert output.strip().count("\n") == 0, output


# --- no silent failure -----------------------------------------------------------------------
def test_an_input_in_another_namespace_is_named_with_the_remap(session):
    node = session.add(HsmNode(context=session.context, namespace="/stereo",
                               matcher_factory=lambda settings: StubMatcher()))
    client = StereoClient(session)  # publishes /left/image_rect ...: the README's trap
    assert client.publishers["left/image_rect"].topic_name == "/left/image_rect"

    def named() -> bool:
        return any("/left/image_rect has publishers" in problem for problem in node.diagnostics.input_problems())

    _wait_until(named, f"no hint at the remap: {node.diagnostics.input_problems()}")
    problem = next(problem for problem in node.diagnostics.input_problems() if "/stereo/left/image_rect" in problem)
    assert problem.startswith("no publisher on /stereo/left/image_rect") and "-r left/image_rect:=/left/image_rect" \
        in problem


def test_an_incompatible_publisher_qos_is_named(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                               parameter_overrides=[Parameter("qos_overrides./left/image_rect.subscription.reliability",
                                                              value="reliable")]))
    publisher_node = rclpy.create_node("camera", context=session.context)
    session.add(publisher_node)
    publisher_node.create_publisher(Image, "/left/image_rect", QoSProfile(depth=1,
                                                                           reliability=ReliabilityPolicy.BEST_EFFORT))
    _wait_until(lambda: any("incompatible" in problem for problem in node.diagnostics.input_problems()),
                f"no QoS diagnosis: {node.diagnostics.input_problems()}")
    assert not any("/right/image_rect" in problem and "incompatible" in problem for problem in node.diagnostics.input_problems())


def test_diagnostics_keep_coming_under_sim_time_and_warn_when_nothing_arrives(session):
    # No /clock at all: a ROS-time timer would never fire.
    session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                        parameter_overrides=[Parameter("use_sim_time", value=True)]))
    client = StereoClient(session, outputs={"/diagnostics": DiagnosticArray})

    def warned() -> bool:
        return any("no stereo pair for" in message.status[0].message for message in client.messages("/diagnostics"))

    _wait_until(warned, "no WARN about missing input", timeout_s=15)
    statuses = [message.status[0] for message in client.messages("/diagnostics")]
    assert len(statuses) >= 4 and statuses[-1].level == statuses[-1].WARN


def test_deadline_misses_and_stamps_far_from_the_clock_turn_diagnostics_warn(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher({1: 0.06}),
                               parameter_overrides=[Parameter("deadline_ms", value=20.0),
                                                    Parameter("max_stage", value=1)]))
    client = StereoClient(session)
    client.wait_for_subscribers()
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=node.get_clock().now().nanoseconds, infos=camera_infos(WIDTH, HEIGHT))
    client.wait_for("disparity/info", 1)  # after the node's statistics
    assert "100% of the last 1 frames missed the deadline" in node.diagnostics.diagnostic_values()["problems"]
    assert node.set_parameters([Parameter("deadline_reference", value="stamp"),
                                Parameter("deadline_ms", value=1000.0)])[0].successful
    client.publish_pair(left, right, stamp_ns=5_000_000_000, infos=camera_infos(WIDTH, HEIGHT))  # 1970
    client.wait_for("disparity/info", 2)
    assert "image stamps are" in node.diagnostics.diagnostic_values()["problems"]


def _infos(case: str):
    left, right = camera_infos(WIDTH, HEIGHT)
    if case == "swapped cameras":
        right.p[3] = -right.p[3]
    elif case == "not rectified":
        right.p[6] += 5.0
    elif case == "camera_info size":
        left.width, right.width = 2 * WIDTH, 2 * WIDTH
    elif case == "binning or roi":
        left.binning_x = right.binning_x = 2
    elif case == "left P[0,3]":
        left.p[3] = -10.0
    return left, right


@pytest.mark.parametrize("case", ["swapped cameras", "not rectified", "camera_info size", "binning or roi",
                                  "left P[0,3]"])
def test_camera_info_problems_skip_the_frame_counted_by_reason(session, case):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher()))
    client = StereoClient(session)
    client.wait_for_subscribers()
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1, infos=_infos(case))
    _wait_until(lambda: node.server.statistics.frames_rejected == 1, "the frame was not rejected")
    assert dict(node.server.statistics.rejections) == {case: 1}
    assert client.messages("disparity") == []
    values = node.diagnostics.diagnostic_values()
    assert f"{case}: 1" in values["rejections by reason"] and values["last error"]
    # A good camera_info (once the node has it: topics are not ordered): the next frame goes through.
    good = camera_infos(WIDTH, HEIGHT)
    client.publish_infos(good)
    _wait_until(lambda: list(node.server.pairing.camera_infos["right"].p) == list(good[1].p) and
                list(node.server.pairing.camera_infos["left"].p) == list(good[0].p) and
                node.server.pairing.camera_infos["left"].width == WIDTH and node.server.pairing.camera_infos["left"].binning_x == 0,
                "the good camera_info never arrived")
    client.publish_pair(left, right, stamp_ns=2)
    assert client.wait_for("disparity", 1)[0].header.stamp.nanosec == 2


def test_an_empty_frame_id_is_processed(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher()))
    client = StereoClient(session)
    client.wait_for_subscribers()
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=3, frame_id="", infos=camera_infos(WIDTH, HEIGHT))
    assert client.wait_for("disparity", 1)[0].header.frame_id == ""
    assert node.server.statistics.frames_rejected == 0


@pytest.mark.parametrize(("parent", "sent"), [("terminal", signal.SIGINT), ("script", signal.SIGINT),
                                              ("launch", signal.SIGTERM)])
def test_ctrl_c_mid_frame_stops_quietly(parent, sent):
    """Ctrl-C in a terminal; SIGINT to a script's background job (which starts with SIGINT
    ignored); SIGTERM, as a launch system sends it."""
    session = RosSession()
    reliable = [argument for topic in RELIABLE_INPUTS  # a lost pair would leave nothing to interrupt
                for argument in ("-p", f"qos_overrides./{topic}.subscription.reliability:=reliable")]
    node = NodeProcess(session, ["-p", "max_disparity:=128", *reliable],  # the shipped weights: stages take a while
                       ignore_sigint=parent == "script")
    try:
        client = StereoClient(session)
        client.wait_for_subscribers(timeout_s=60)
        left, right = textured_pair(480, 640, shift=4)
        client.publish_pair(left, right, stamp_ns=1_000, infos=camera_infos(640, 480))
        client.wait_for("disparity/stage_1", 1, timeout_s=60)
        started = time.monotonic()
        code = node.stop(sent)  # while stages 2 and 3 are computed
        stopped_in = time.monotonic() - started
    finally:
        if node.process.poll() is None:
            node.process.kill()
        session.close()
    assert code == 0, node.log
    assert "ERROR" not in node.log and "Traceback" not in node.log, node.log
    assert stopped_in < 10, f"took {stopped_in:.1f} s to stop"


# --- the first hour ---------------------------------------------------------------------------
def test_a_raw_node_fed_compressed_images_names_the_compressed_topics_and_the_parameter(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher()))
    camera = rclpy.create_node("camera", context=session.context)
    session.add(camera)
    for side in ("left", "right"):
        camera.create_publisher(CompressedImage, f"/{side}/image_rect/compressed", 1)
    hint = "/left/image_rect/compressed has publishers: start the node with -p image_transport:=compressed"
    _wait_until(lambda: any(hint in problem for problem in node.diagnostics.input_problems()),
                f"no hint at the compressed topics: {node.diagnostics.input_problems()}")


def test_a_misspelt_parameter_is_named_accepted_changes_are_logged_and_silence_is_reported_within_5_s():
    """-p deadline:=150 (for deadline_ms) names the parameter at start-up; a runtime set of an
    undeclared one is refused naming it; an accepted change is logged old -> new; the start-up
    log lists only the outputs published; with no input the warning comes 5 s after ready."""
    session = RosSession()
    node = NodeProcess(session, ["-p", "deadline:=150", "-p", "max_disparity:=128", "-p", "max_stage:=2"])
    try:
        listener = StereoClient(session, outputs={"/diagnostics": DiagnosticArray})
        caller = listener.node
        refused = _call(caller, SetParameters, "/hsm_node/set_parameters", SetParameters.Request(
            parameters=[Parameter("deadlin_ms", value=150.0).to_parameter_msg()]), timeout_s=90).results[0]
        accepted = _call(caller, SetParameters, "/hsm_node/set_parameters", SetParameters.Request(
            parameters=[Parameter("max_stage", value=1).to_parameter_msg()])).results[0]
        _wait_until(lambda: any("no stereo pair for" in message.status[0].message
                                for message in listener.messages("/diagnostics")), "no WARN about missing input")
        _wait_until(lambda: len([message for message in listener.messages("/diagnostics")
                                 if "no stereo pair for" in message.status[0].message]) >= 2,
                    "the log line comes with the first WARN; one more report lets it be flushed")

        def silent_s() -> int:
            reports = [message.status[0].message for message in listener.messages("/diagnostics")]
            said = [part for report in reports for part in report.split("; ") if part.startswith("no stereo pair for")]
            return int(said[-1].split()[4]) if said else 0

        _wait_until(lambda: silent_s() >= 12, "no report of 12 s without input", 30)  # two throttle periods more
    finally:
        code = node.stop()
        session.close()
    assert code == 0, node.log
    assert "ignoring unknown parameter 'deadline' (did you mean 'deadline_ms'?)" in node.log, node.log
    assert not refused.successful and "'deadlin_ms' (did you mean 'deadline_ms'?)" in refused.reason
    assert accepted.successful and "max_stage: 2 -> 1" in node.log, node.log
    [ready] = [line for line in node.log.splitlines() if "ready:" in line]
    outputs = ready.split("out: ")[1].split(", ")
    assert "/disparity" in outputs and "/depth" in outputs and "/disparity/stage_2" in outputs
    assert "/points2" not in outputs and "/points2/stage_1" not in outputs, "publish_points is off by default"
    assert "/disparity/stage_3" not in outputs, "max_stage 2 publishes no stage 3"

    def stamp(line: str) -> float:
        return float(line.split("] [")[1].split("]")[0])

    warnings = [line for line in node.log.splitlines() if "no stereo pair for" in line]
    assert len(warnings) == 1, f"said once per silence, not every 5 s: {warnings}"
    [warned] = warnings
    silence_s = stamp(warned) - stamp(ready)
    assert 5.0 <= silence_s <= 5.5, f"the no-input warning came {silence_s:.1f} s after ready"


def test_lifecycle_shutdown_ends_the_process_and_diagnostics_say_finalized():
    session = RosSession()
    node = NodeProcess(session, [], program="hsm_lifecycle_node")
    try:
        listener = StereoClient(session, outputs={"/diagnostics": DiagnosticArray})
        # A report received proves both ends matched: the node waits for the acknowledgement of
        # its last report only from subscribers it has matched when it shuts down.
        listener.wait_for("/diagnostics", 1, timeout_s=90)
        response = _call(listener.node, ChangeState, "/hsm_node/change_state", ChangeState.Request(
            transition=Transition(id=Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)), timeout_s=90)
        assert response.success
        code = node.process.wait(timeout=10)
        node.log = node.process.stdout.read()

        def states() -> list[str]:
            return [{value.key: value.value for value in message.status[0].values}["state"]
                    for message in listener.messages("/diagnostics")]

        # Acknowledged by DDS before the process ended; the client's callback may still be on its way.
        _wait_until(lambda: "finalized" in states(), f"no finalized report after shutdown: {states()}", 10)
        last = listener.messages("/diagnostics")[-1].status[0]
    finally:
        if node.process.poll() is None:
            node.stop()
        session.close()
    assert code == 0, node.log
    values = {value.key: value.value for value in last.values}
    assert values["state"] == "finalized" and last.level == last.WARN and "shut down" in last.message


def _took(statistics, pairing, side: str, images: int, info) -> bool:
    """Whether the node has taken a message of ``side`` since it had ``images`` images and camera info ``info``."""
    return statistics.images_received[side] > images or pairing.camera_infos.get(side) is not info


def test_the_node_pairs_an_awkward_recording_as_hsm_process_does_and_names_what_it_gives_up(session, tmp_path):
    """The bag of test_processing's awkward-recording test played into the node, each message
    taken before the next goes out: the node forms the same pairs, and /diagnostics names each
    stamp it gave up with the same image first."""
    drive = make_bag(tmp_path / "drive", frames=6, width=WIDTH, height=HEIGHT, max_disparity=48, progress=False)
    kept, given_up = awkward_bag(drive, tmp_path / "awkward")
    reliable = [Parameter(f"qos_overrides./{topic}.subscription.reliability", value="reliable")
                for topic in RELIABLE_INPUTS]
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                               parameter_overrides=reliable))
    client = StereoClient(session)
    client.wait_for_subscribers(outputs=("disparity", "/diagnostics"))
    statistics, pairing = node.server.statistics, node.server.pairing
    publishers = {topic.lstrip("/"): publisher for topic, publisher in client.publishers.items()}
    for message in BagReader(tmp_path / "awkward").messages():
        topic = message.topic.lstrip("/")
        if topic not in publishers:
            continue
        side = topic.split("/")[0]
        images, info = statistics.images_received[side], pairing.camera_infos.get(side)
        publishers[topic].publish(message.data)
        _wait_until(functools.partial(_took, statistics, pairing, side, images, info), f"{topic} never reached the node",
                    30)
    _wait_until(lambda: statistics.frames_processed + statistics.frames_dropped_stale == len(kept),
                "the node did not take every pair", 30)
    assert statistics.frames_received == len(kept)

    def answered() -> set[int]:
        return {message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
                for message in client.messages("disparity")}

    _wait_until(lambda: kept[-1] in answered(), "the last pair was never answered", 30)
    assert answered() <= set(kept), (answered(), kept)

    def named() -> str:
        reports = client.messages("/diagnostics")
        values = {value.key: value.value for value in reports[-1].status[0].values} if reports else {}
        return values.get("newest inputs given up", "")

    _wait_until(lambda: all(f"{what} {stamp}: " in named() for stamp, what in given_up.items()),
                f"/diagnostics does not name {given_up}", 10)
    assert "approximate_sync pairs them" in named(), named()


def _ctl(session: RosSession, *arguments: str) -> subprocess.CompletedProcess:
    executable = shutil.which("hsm_ctl", path=str(Path(sys.executable).parent))
    assert executable, "hsm_ctl is not installed next to this Python"
    return subprocess.run([executable, *arguments], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "ROS_DOMAIN_ID": str(session.domain_id)})


def test_hsm_ctl_sees_and_steers_the_node_without_the_ros2_command_line(session):
    """What a pip install offers instead of ros2 topic / param: the node's topics listed, its
    answered frames summarised, deadline_ms set and read back, the parameters dumped as YAML.
    Bugs caught: a set that reports success without reaching the node, an echo that never joins
    disparity with disparity/info."""
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda settings: StubMatcher(),
                               parameter_overrides=[Parameter("scale_policy", value="fixed")]))
    client = StereoClient(session)
    client.wait_for_subscribers()
    topics = _ctl(session, "topics", "--seconds", "1")
    assert topics.returncode == 0, topics.stderr
    assert any(line.startswith("/disparity ") and "stereo_msgs/msg/DisparityImage" in line
               for line in topics.stdout.splitlines()), topics.stdout

    echo = subprocess.Popen([shutil.which("hsm_ctl", path=str(Path(sys.executable).parent)), "echo", "--count", "1",
                             "--timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "ROS_DOMAIN_ID": str(session.domain_id)})
    _wait_until(lambda: node.count_subscribers("/disparity") >= 2 and node.count_subscribers("/disparity/info") >= 2,
                "hsm_ctl echo never subscribed", 60)  # the test client is the other subscriber of each
    client.publish_pair(*textured_pair(HEIGHT, WIDTH, shift=4), stamp_ns=1_000_000_000, infos=camera_infos(WIDTH, HEIGHT))
    output, errors = echo.communicate(timeout=60)
    assert echo.returncode == 0, errors
    assert re.match(r"1000000000: stage 3 at input scale 1, 160x96, [\d.]+-[\d.]+ px \(100% valid\), deadline missed false, "
                    r"margin \S+ ms, age -?\d+ ms\n$", output), output

    changed = _ctl(session, "param", "set", "hsm_node", "deadline_ms", "50")
    assert changed.returncode == 0 and changed.stdout.strip() == "deadline_ms: 50.0", changed.stdout + changed.stderr
    assert node.server.settings.deadline_ms == 50.0
    read = _ctl(session, "param", "get", "hsm_node", "deadline_ms", "max_stage")
    assert read.stdout.splitlines() == ["deadline_ms: 50.0", "max_stage: 3"], read.stdout + read.stderr
    refused = _ctl(session, "param", "set", "hsm_node", "max_stage", "7")
    assert refused.returncode == 1 and "refused max_stage: Parameter max_stage out of range. Min: 1, Max: 3" in refused.stderr
    dumped = _ctl(session, "param", "dump", "hsm_node")
    assert dumped.stdout.startswith("hsm_node:\n  ros__parameters:\n") and "    deadline_ms: 50.0\n" in dumped.stdout
    absent = _ctl(session, "param", "get", "no_such_node", "deadline_ms")
    assert absent.returncode == 1 and "no node /no_such_node answers" in absent.stderr
