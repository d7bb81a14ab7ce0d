"""hsm_node over real rclpy and DDS: outputs, deadlines, bursts, bad input, parameters, a process."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from dataclasses import replace

import numpy as np
import pytest
from conftest import EXPORTED_IMAGE_SIZE, REPO, textured_pair
from rclpy.parameter import Parameter
from ros_harness import BASELINE, FOCAL, LEFT_CX, RIGHT_CX, StubMatcher, camera_infos

from hsm_ros.allocator import ARENA_LIMIT, release_free_memory
from hsm_ros.bench.node_driver import NodeProcess, RosSession, StereoClient
from hsm_ros.inference.matcher import StereoMatcher
from hsm_ros.messages import disparity_array, point_cloud_array
from hsm_ros.ros.convert import array_to_image, stamped_header
from hsm_ros.ros.diagnostics import RELEASE_PERIOD_S
from hsm_ros.ros.node import HsmNode
from hsm_ros.serving.settings import SPECS

HEIGHT, WIDTH = EXPORTED_IMAGE_SIZE
OFFSET = LEFT_CX - RIGHT_CX


def _start(session: RosSession, parameters: dict, *, durations_s: dict[int, float] | None = None,
           matcher: StubMatcher | None = None):
    """The node in this process with ``parameters``: the real matcher, a stub taking
    ``durations_s`` at every stage, or the given stub ``matcher`` (with the ``weights`` the node is
    given); its client; both camera infos."""
    if durations_s is not None:
        # A stub takes the same time at every input scale: scale_policy auto would be planning on
        # costs the stub does not have (its own tests give the stub per-scale times).
        parameters = {"scale_policy": "fixed", **parameters}
        matcher = StubMatcher(durations_s)
    overrides = [Parameter(name, value=value) for name, value in parameters.items()]
    factory = None if matcher is None else (lambda settings: matcher.with_weights(settings.weights))
    node = session.add(HsmNode(context=session.context, parameter_overrides=overrides, matcher_factory=factory))
    client = StereoClient(session)
    client.wait_for_subscribers()
    client.publish_infos(camera_infos(WIDTH, HEIGHT))
    _wait_until(lambda: len(node.server.pairing.camera_infos) == 2, "the node never got both camera infos")
    return node, client


def _poll(condition, timeout_s: float) -> bool:
    """Poll ``condition`` until it holds (True) or ``timeout_s`` has passed (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True


def _wait_until(condition, message: str, timeout_s: float = 20.0) -> None:
    """Poll ``condition`` until it holds; fail with ``message`` after ``timeout_s``."""
    assert _poll(condition, timeout_s), message


def _replaced(node, side: str):
    """A condition: the node's camera info of ``side`` is another message than it is now."""
    before = node.server.pairing.camera_infos.get(side)
    return lambda: node.server.pairing.camera_infos.get(side) is not before


def _image(message) -> np.ndarray:
    return np.frombuffer(bytes(message.image.data), dtype=np.float32).reshape(message.image.height, message.image.width)


@pytest.mark.parametrize("backend", ["fast", "onnxruntime"])
def test_a_frame_gives_every_stage_in_order_and_one_disparity(session, reference_dir, exported_stages, backend):
    # The torch backend with the published-layout random weights; the exported stages (the
    # shipped weights', hsm_export's defaults) behind the same contract; both in fp32.
    parameters = ({"weights": str(reference_dir / "random_official.tar"), "max_disparity": 128} if backend == "fast"
                  else {"backend": backend, "exported": str(exported_stages)}) | {"precision": "fp32"}
    node, client = _start(session, parameters)
    left, right = textured_pair(HEIGHT, WIDTH, shift=6)
    client.publish_pair(left, right, stamp_ns=1_500_000_123)
    final = client.wait_for("disparity", 1)[0]
    matcher = StereoMatcher(weights=parameters.get("weights") or None, max_disparity=parameters.get("max_disparity", 256),
                            backend=backend, exported=parameters.get("exported"), precision="fp32")
    expected = list(matcher.stages(left, right))
    arrival = []
    for result in expected:
        [(message, received_at)] = client.received[f"disparity/stage_{result.stage}"]
        arrival.append(received_at)
        np.testing.assert_allclose(_image(message), result.disparity - OFFSET, atol=1e-4)
        assert message.f == FOCAL and message.t == pytest.approx(BASELINE)
        assert (message.min_disparity, message.max_disparity) == (0.0, matcher.searched_range - result.bin_spacing)
        # delta_d is the output's resolution (continuous regression, float32), not the bin spacing.
        assert 0 < message.delta_d == float(np.spacing(np.float32(message.max_disparity))) < 1e-4
        assert message.header.stamp.sec == 1 and message.header.stamp.nanosec == 500_000_123
        assert message.header.frame_id == "camera" and (message.image.height, message.image.width) == (HEIGHT, WIDTH)
    assert arrival == sorted(arrival), "stages did not arrive coarse to fine"
    np.testing.assert_array_equal(_image(final), _image(client.messages("disparity/stage_3")[0]))
    metres = np.frombuffer(bytes(client.wait_for("depth", 1)[0].data), dtype=np.float32).reshape(HEIGHT, WIDTH)
    adjusted = expected[-1].disparity - OFFSET
    in_range = adjusted >= SPECS["depth_min_disparity"].default  # the default range limit
    np.testing.assert_allclose(metres[in_range], FOCAL * BASELINE / adjusted[in_range], rtol=1e-5)
    assert np.isnan(metres[~in_range]).all()
    [depth_info] = client.wait_for("depth/camera_info", 1)
    assert depth_info.header == final.header and list(depth_info.p) == list(camera_infos(WIDTH, HEIGHT)[0].p)
    confidence = np.frombuffer(bytes(client.wait_for("confidence", 1)[0].data), dtype=np.float32)
    np.testing.assert_allclose(confidence, expected[-1].confidence.ravel(), atol=1e-6)
    assert confidence.min() >= 0 and confidence.max() <= 1
    # The companions of `disparity`: same stamp, the stage that made it, images for viewers.
    [info] = client.wait_for("disparity/info", 1)
    values = {value.key: value.value for value in info.status[0].values}
    assert info.header == final.header and values["stage"] == "3" and values["bin spacing px"] == f"{expected[-1].bin_spacing:g}"
    [viewer] = client.wait_for("disparity/image", 1)
    assert viewer.encoding == "32FC1" and bytes(viewer.data) == bytes(final.image.data)
    [colour] = client.wait_for("disparity/image_color", 1)
    assert (colour.encoding, colour.height, colour.width, colour.header) == ("rgb8", HEIGHT, WIDTH, final.header)

    # A runtime change: pixels below the median confidence rejected -> below min_disparity.
    threshold = float(np.median(expected[-1].confidence))
    assert node.set_parameters([Parameter("confidence_threshold", value=threshold)])[0].successful
    client.publish_pair(left, right, stamp_ns=2_000_000_000)
    rejected = np.isnan(disparity_array(client.wait_for("disparity", 2)[1], principal_point_offset=OFFSET))
    np.testing.assert_array_equal(rejected, expected[-1].confidence < threshold)
    assert 0 < rejected.sum() < rejected.size


def _final_stage(client: StereoClient, frames: int) -> int:
    """Which stage the latest `disparity` carries (the stub's disparity is 10 x stage), once the
    frame is done (its `disparity/info` comes after the node's statistics are updated)."""
    client.wait_for("disparity/info", frames)
    return round(float(_image(client.wait_for("disparity", frames)[-1])[0, 0]) / 10)


def test_deadline_picks_the_last_stage_that_fits(session):
    node, client = _start(session, {}, durations_s={1: 0.05, 2: 0.10, 3: 0.20})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    settings = [
        ({}, 3),  # no deadline: every stage; the first measurement of each is a warm-up, not kept
        ({}, 3),  # every stage gets measured
        ({"deadline_ms": 200.0}, 2),  # 50 + 100 fit, + 200 would not
        ({"deadline_ms": 80.0}, 1),
        ({"deadline_ms": 0.0, "max_stage": 2}, 2),
        ({"deadline_ms": 1000.0, "max_stage": 3}, 3),
    ]
    for frame, (changes, expected) in enumerate(settings, start=1):
        results = node.set_parameters([Parameter(name, value=value) for name, value in changes.items()])
        assert all(result.successful for result in results)
        client.publish_pair(left, right, stamp_ns=frame * 1_000_000_000)
        assert _final_stage(client, frame) == expected, f"frame {frame} with {changes}"
    assert node.server.statistics.final_stage_counts == {1: 1, 2: 2, 3: 3}
    assert node.server.statistics.deadline_misses == 0


def test_a_late_stage_one_counts_as_a_miss(session):
    node, client = _start(session, {"deadline_ms": 20.0, "max_stage": 1}, durations_s={1: 0.06})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1)
    assert _final_stage(client, 1) == 1
    assert node.server.statistics.deadline_misses == 1


def test_bursts_drop_stale_pairs_and_queue_nothing(session):
    node, client = _start(session, {"max_stage": 1}, durations_s={1: 0.25})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    statistics = node.server.statistics
    for frame in range(20):
        received = statistics.frames_received
        client.publish_pair(left, right, stamp_ns=(frame + 1) * 10_000_000)
        # best effort may lose a pair
        _poll(lambda received=received: statistics.frames_received > received, timeout_s=0.5)
    newest = lambda: client.messages("disparity")[-1:] and client.messages("disparity")[-1].header.stamp  # noqa: E731
    _wait_until(lambda: newest() and newest().nanosec == 200_000_000, f"the newest pair won no answer: {statistics}")
    _wait_until(lambda: statistics.frames_processed + statistics.frames_dropped_stale == statistics.frames_received
                and node.server.worker.pending is None and not node.server.worker.busy
                and len(client.messages("disparity")) == statistics.frames_processed,
                f"the burst was not worked off: {statistics}")
    assert statistics.frames_received >= 15  # best effort on loopback: nearly all arrive
    assert statistics.frames_processed <= 4 and statistics.frames_dropped_stale >= statistics.frames_received - 4
    assert statistics.frames_processed + statistics.frames_dropped_stale == statistics.frames_received
    assert len(client.messages("disparity")) == statistics.frames_processed
    last = client.messages("disparity")[-1]
    assert last.header.stamp.nanosec == 200_000_000, "the newest pair must win"
    values = {status.key: status.value for status in client.wait_for("/diagnostics", 1)[-1].status[0].values}
    assert int(values["frames dropped as stale"]) >= 1 and "stage 1 latency p95 ms" in values


def test_dropped_and_unpaired_input_is_reported_with_counts(session):
    node, client = _start(session, {"max_stage": 1}, durations_s={1: 0.3})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publishers["left/image_rect"].publish(array_to_image(left, encoding="rgb8", header=stamped_header(1)))
    for frame in range(4):  # the first is taken, the rest overtake each other while the worker is busy
        client.publish_pair(left, right, stamp_ns=(frame + 2) * 10_000_000)
    statistics = node.server.statistics
    _wait_until(lambda: statistics.frames_received == 4 and node.server.worker.pending is None and not node.server.worker.busy,
                f"the burst was not taken: {statistics}")
    dropped, unpaired = statistics.frames_dropped_stale, statistics.images_unpaired
    assert dropped >= 2 and unpaired == 1, "the lone left image left the queue when a later pair formed"
    # The warning, and /diagnostics: the counts and a WARN level while the loss is recent.
    expected = f"{dropped} pairs dropped unprocessed"

    def reported():
        status = client.messages("/diagnostics")[-1].status[0] if client.messages("/diagnostics") else None
        return status is not None and expected in status.message and status.level == status.WARN

    _wait_until(reported, f"no WARN with '{expected}': {client.messages('/diagnostics')[-1:]}")
    values = {status.key: status.value for status in client.messages("/diagnostics")[-1].status[0].values}
    assert values["images never paired"] == "1" and values["frames dropped as stale"] == str(dropped)
    assert "1 image never paired" in values["recent input losses"]
    assert not any("no pair has formed" in problem for problem in node.diagnostics.input_problems()), "pairs did form"


def test_depth_and_points_beyond_the_range_limit_are_invalid(session):
    # The stub's stage 3 is 30 px everywhere, d' = 28 px after the 2 px principal-point offset.
    node, client = _start(session, {"depth_min_disparity": 28.5, "publish_points": True}, durations_s={})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1)
    metres = np.frombuffer(bytes(client.wait_for("depth", 1)[0].data), np.float32)
    xyz, _ = point_cloud_array(client.wait_for("points2", 1)[0])
    assert np.isnan(metres).all() and np.isnan(xyz).all(), "d' = 28 px is below the limit of 28.5"
    assert node.set_parameters([Parameter("depth_min_disparity", value=27.5)])[0].successful
    client.publish_pair(left, right, stamp_ns=2)
    metres = np.frombuffer(bytes(client.wait_for("depth", 2)[1].data), np.float32)
    xyz, _ = point_cloud_array(client.wait_for("points2", 2)[1])
    np.testing.assert_allclose(metres, FOCAL * BASELINE / 28.0, rtol=1e-6)
    np.testing.assert_allclose(xyz[:, :, 2], FOCAL * BASELINE / 28.0, rtol=1e-6)


def _bad_frame(node, client: StereoClient, case: str) -> None:
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    if case == "sizes":
        client.publish_pair(left, right[:, :150].copy(), stamp_ns=5)
    elif case == "encoding":
        client.publish_pair(left, right, stamp_ns=5, encoding="yuv422")
    elif case == "truncated":
        message = array_to_image(right, encoding="rgb8", header=stamped_header(5))
        message.data = bytes(message.data)[:-10]
        client.publishers["left/image_rect"].publish(array_to_image(left, encoding="rgb8", header=stamped_header(5)))
        client.publishers["right/image_rect"].publish(message)
    elif case in ("zero focal", "nan focal", "zero baseline"):
        focal = {"zero focal": 0.0, "nan focal": float("nan")}.get(case, FOCAL)
        baseline = 0.0 if case == "zero baseline" else BASELINE
        arrived = _replaced(node, "right")
        client.publishers["right/camera_info"].publish(camera_infos(WIDTH, HEIGHT, focal=focal, baseline=baseline)[1])
        _wait_until(arrived, "the bad camera_info never arrived")
        client.publish_pair(left, right, stamp_ns=5)
    elif case == "too large":
        big = np.zeros((200, 200, 3), np.uint8)
        client.publish_pair(big, big, stamp_ns=5)


@pytest.mark.parametrize(("case", "reason"), [
    ("sizes", "differ in size"), ("encoding", "unsupported encoding 'yuv422'"), ("truncated", "data holds"),
    ("zero focal", "focal length"), ("nan focal", "focal length"), ("zero baseline", "baseline"),
    ("too large", "exceeds the limit"),
])
def test_bad_input_is_skipped_counted_and_the_node_goes_on(session, case, reason):
    node, client = _start(session, {"max_image_pixels": 30_000}, durations_s={})
    _bad_frame(node, client, case)
    _wait_until(lambda: node.server.statistics.frames_rejected > 0, "the bad frame was not rejected", timeout_s=10)
    assert reason in node.server.statistics.last_error.get()
    assert client.messages("disparity") == []
    arrived = [_replaced(node, side) for side in ("left", "right")]
    client.publish_infos(camera_infos(WIDTH, HEIGHT))
    _wait_until(lambda: all(each() for each in arrived), "the good camera infos never arrived")
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=6)
    assert _final_stage(client, 1) == 3
    assert node.server.statistics.frames_rejected == 1


def test_pairs_wait_for_camera_info(session):
    node = session.add(HsmNode(context=session.context, matcher_factory=lambda s: StubMatcher({})))
    client = StereoClient(session)
    client.wait_for_subscribers()
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=7)
    _wait_until(lambda: node.server.statistics.frames_held_for_camera_info == 1, "the pair was not held back")
    assert client.messages("disparity") == []
    client.publish_infos(camera_infos(WIDTH, HEIGHT))
    assert client.wait_for("disparity", 1)[0].header.stamp.nanosec == 7


def test_approximate_sync(session):
    node, client = _start(session, {}, durations_s={})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publishers["left/image_rect"].publish(array_to_image(left, encoding="rgb8", header=stamped_header(1_000_000_000)))
    client.publishers["right/image_rect"].publish(
        array_to_image(right, encoding="rgb8", header=stamped_header(1_003_000_000)))
    since = node.server.statistics.images_since_pair
    _wait_until(lambda: since["left"] == 1 and since["right"] == 1, "the node did not get both images")
    assert node.server.statistics.frames_received == 0, "exact sync paired different stamps"
    changes = [Parameter("approximate_sync", value=True), Parameter("sync_tolerance_s", value=0.005)]
    assert all(result.successful for result in node.set_parameters(changes))
    client.publishers["left/image_rect"].publish(array_to_image(left, encoding="rgb8", header=stamped_header(2_000_000_000)))
    client.publishers["right/image_rect"].publish(
        array_to_image(right[:, :, ::-1], encoding="bgr8", header=stamped_header(2_004_000_000)))
    assert client.wait_for("disparity", 1)[0].header.stamp.sec == 2


def test_invalid_parameters_are_refused_with_a_reason(session, reference_dir, tmp_path):
    node, _ = _start(session, {"weights": str(reference_dir / "random_official.tar"), "max_disparity": 128})
    (tmp_path / "broken.pt").write_bytes(b"garbage")
    cases = [
        (Parameter("deadline_reference", value="soon"), "one of arrival, stamp"),
        (Parameter("max_stage", value=5), ""),  # rclpy enforces the declared range
        (Parameter("image_transport", value="compressed"), "read-only"),
        (Parameter("confidence_threshold", value=1.5), ""),  # rclpy enforces the declared range
        (Parameter("weights", value=str(tmp_path / "broken.pt")), "broken.pt"),
        (Parameter("weights", value=str(tmp_path / "absent.pt")), "no such checkpoint file"),
        (Parameter("precision", value="fp16"), "CUDA"),
        (Parameter("device", value="cuda:3"), "CUDA is not available"),
        (Parameter("backend", value="onnxruntime"), "give the hsm_export directory"),  # exported unset
    ]
    for parameter, reason in cases:
        [result] = node.set_parameters([parameter])
        assert not result.successful, parameter.name
        assert reason in result.reason, result.reason
    assert node.get_parameter("weights").value.endswith("random_official.tar")
    assert node.get_parameter("max_stage").value == 3
    # All or nothing: one bad value in a batch leaves the good one unapplied.
    result = node.set_parameters_atomically([Parameter("deadline_ms", value=50.0),
                                             Parameter("deadline_reference", value="never")])
    assert not result.successful and node.get_parameter("deadline_ms").value == 0.0


def test_installed_executable_in_a_namespace(reference_dir):
    """Bugs caught: -p or a namespace ignored; hsm_node starting its threads before it limits
    glibc's arenas."""
    session = RosSession()
    node = NodeProcess(session, ["-r", "__ns:=/stereo", "--params-file", str(REPO / "config" / "hsm.yaml"),
                                 "-p", f"weights:={reference_dir / 'random_official.tar'}", "-p", "max_disparity:=128",
                                 "-p", "max_stage:=1"])
    try:
        client = StereoClient(session, namespace="/stereo")
        client.wait_for_subscribers(timeout_s=60)
        # Camera-sized images into the node's best-effort subscriptions, across processes: the
        # large-data transport profile is what lets them through (without it none arrived).
        left, right = textured_pair(480, 640, shift=4)
        for attempt in range(5):  # a stream, as a camera sends one: best effort may lose a pair
            client.publish_pair(left, right, stamp_ns=3_000_000_000 + attempt, infos=camera_infos(640, 480))
            with contextlib.suppress(TimeoutError):
                client.wait_for("disparity", 1, timeout_s=10)
                break
        message = client.wait_for("disparity", 1, timeout_s=10)[0]
        assert message.header.stamp.sec == 3
        [info] = client.wait_for("disparity/info", 1, timeout_s=10)
        assert {value.key: value.value for value in info.status[0].values}["stage"] == "1"
        assert (message.image.height, message.image.width) == (480, 640)
        assert client.messages("disparity/stage_2") == [], "max_stage from -p was not applied"
        # glibc's arenas limited before the node's threads start (the DDS threads, the worker and
        # torch's would have one each): the resident set stays flat over days.
        report = client.wait_for("/diagnostics", 1, timeout_s=10)[-1]
        values = {value.key: value.value for value in report.status[0].values}
        assert 0 < int(values["malloc arenas"]) <= ARENA_LIMIT, values["malloc arenas"]
        assert float(values["resident set mb"]) > 100, "the node with torch loaded holds more than 100 MB"
    finally:
        code = node.stop()
        session.close()
    assert code == 0, node.log
    assert "ready" in node.log


def test_stamp_reference_counts_from_the_header_stamp(session):
    node, client = _start(session, {}, durations_s={1: 0.02, 2: 0.05, 3: 0.05})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1)  # measures every stage
    assert _final_stage(client, 1) == 3
    one_second_ago = node.get_clock().now().nanoseconds - 1_000_000_000
    changes = [Parameter("deadline_ms", value=500.0), Parameter("deadline_reference", value="arrival")]
    assert all(result.successful for result in node.set_parameters(changes))
    client.publish_pair(left, right, stamp_ns=one_second_ago)
    assert _final_stage(client, 2) == 3, "500 ms from arrival leaves room for every stage"
    assert node.set_parameters([Parameter("deadline_reference", value="stamp")])[0].successful
    client.publish_pair(left, right, stamp_ns=one_second_ago + 1)
    assert _final_stage(client, 3) == 1, "500 ms from a stamp 1 s old is already over"
    assert node.server.statistics.deadline_misses == 1


def test_diagnostics_name_the_backend_its_precision_and_what_backend_auto_picked(session):
    """Bugs caught: /diagnostics without backend auto's pick and why, or without the backend and
    precision that run."""
    node, _ = _start(session, {}, durations_s={})
    values = node.diagnostics.diagnostic_values()
    assert (values["backend"], values["precision"], values["backend choice"]) == ("stub", "fp32", "")
    note = "backend auto: openvino fp32 (measured 256 ms to stage 3 at 640x384, ...)"
    node.server.matcher.backend_choice = note
    assert node.diagnostics.diagnostic_values()["backend choice"] == note


def test_the_node_gives_mallocs_free_pages_back_periodically(session):
    """Bug caught: the release timer never created (the resident set creeps up in steps)."""
    node, _ = _start(session, {}, durations_s={})
    periods = [timer.timer_period_ns for timer in node.timers if timer.callback is release_free_memory]
    assert periods == [int(RELEASE_PERIOD_S * 1e9)]


def test_a_search_range_outside_the_validated_ones_is_reported_on_diagnostics(session):
    # 1024 px is beyond every range the shipped weights were validated at.
    node, client = _start(session, {"max_disparity": 1024})
    status = client.wait_for("/diagnostics", 1)[-1].status[0]
    values = {value.key: value.value for value in status.values}
    assert "validated at" in values["search range warning"] and "input_scale" in values["search range warning"]
    assert values["search range"] == "searching disparities 0-1024 input px (network range 1024 px at input_scale 1)"
    assert status.level == status.WARN and values["search range warning"] in status.message
    # A range they were validated at clears it.
    assert node.set_parameters([Parameter("max_disparity", value=128)])[0].successful
    assert node.diagnostics.diagnostic_values()["search range warning"] == ""


def test_a_bgr8_right_view_beside_an_rgb8_left_gives_the_same_depth(session):
    # The real matcher with the shipped weights: a channel-order slip changes what it sees.
    node, client = _start(session, {"max_disparity": 128})
    left, right = textured_pair(HEIGHT, WIDTH, shift=8)
    client.publish_pair(left, right, stamp_ns=1_000_000_000)
    [same] = client.wait_for("disparity", 1, timeout_s=60)
    client.publishers["left/image_rect"].publish(array_to_image(left, encoding="rgb8", header=stamped_header(2_000_000_000)))
    client.publishers["right/image_rect"].publish(
        array_to_image(np.ascontiguousarray(right[:, :, ::-1]), encoding="bgr8", header=stamped_header(2_000_000_000)))
    mixed = client.wait_for("disparity", 2, timeout_s=60)[-1]
    assert mixed.header.stamp.sec == 2
    np.testing.assert_array_equal(_image(mixed), _image(same))


def test_search_parameters_keep_the_network_and_network_parameters_replace_it(session, reference_dir):
    node, _ = _start(session, {"max_disparity": 128})
    network = node.server.matcher.network
    for change in (Parameter("max_disparity", value=256), Parameter("confidence_threshold", value=0.5),
                   Parameter("input_scale", value=0.5)):
        assert node.set_parameters([change])[0].successful
        assert node.server.matcher.network is network, f"{change.name} rebuilt the network"
    assert (node.server.matcher.searched_range, node.server.matcher.confidence_threshold) == (256, 0.5)
    assert node.set_parameters([Parameter("weights", value=str(reference_dir / "random_official.tar"))])[0].successful
    assert node.server.matcher.network is not network
    assert (node.server.matcher.max_disparity, node.server.matcher.scale) == (256, 0.5)  # the search carries over


def test_every_network_call_runs_on_the_worker_thread(session):
    # Loading the weights, warming up, matching and building a new network all run on the one
    # worker thread, never on the constructor's or the executor's (a second thread that runs
    # torch keeps an OpenMP team of its own, and with more OpenMP threads than cores libgomp
    # stops spinning between parallel regions).
    threads = []

    class RecordingMatcher(StubMatcher):
        def stages(self, left, right, **options):
            threads.append(("stages", threading.current_thread()))
            yield from super().stages(left, right, **options)

    def factory(settings):
        threads.append(("load", threading.current_thread()))
        return RecordingMatcher()

    overrides = [Parameter("warmup_size", value=f"{WIDTH}x{HEIGHT}"), Parameter("scale_policy", value="fixed")]
    node = session.add(HsmNode(context=session.context, parameter_overrides=overrides, matcher_factory=factory))
    client = StereoClient(session)
    client.wait_for_subscribers()
    client.publish_infos(camera_infos(WIDTH, HEIGHT))
    _wait_until(lambda: len(node.server.pairing.camera_infos) == 2, "the node never got both camera infos")
    client.publish_pair(*textured_pair(HEIGHT, WIDTH, shift=4), stamp_ns=1_000_000_000)
    client.wait_for("disparity", 1)
    assert node.set_parameters([Parameter("backend", value="eager")])[0].successful
    calls = [call for call, _ in threads]
    assert calls.count("load") == 2 and "stages" in calls, calls  # start-up, the change; warm-up and the frame
    assert {thread for _, thread in threads} == {node.server.worker.thread}, [(call, thread.name) for call, thread in threads]


def test_the_loaded_node_leaves_full_collections_nothing_to_walk(session):
    # After loading, the heap is frozen: a full garbage collection walks only what was created
    # since, not every object of torch, rclpy and the network with the GIL held mid-stage.
    import gc

    gc.unfreeze()
    node, client = _start(session, {}, durations_s={})
    assert gc.get_freeze_count() > 50_000, "the node's heap is not frozen after loading"
    client.publish_pair(*textured_pair(HEIGHT, WIDTH, shift=4), stamp_ns=1_000_000_000)
    client.wait_for("disparity", 1)
    assert len(gc.get_objects(generation=2)) < 0.1 * gc.get_freeze_count()


def test_help_prints_the_parameters_and_exits():
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    executable = shutil.which("hsm_node", path=str(Path(sys.executable).parent))
    assert executable, "hsm_node is not installed next to this Python"
    done = subprocess.run([executable, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: hsm_node") and "max_disparity (default 256)" in done.stdout


def test_ros_arguments_before_ros_args_are_refused_not_ignored():
    """``hsm_node -p deadline_ms:=50`` (no --ros-args): rclpy would start with deadline 0 without a word."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    executable = shutil.which("hsm_node", path=str(Path(sys.executable).parent))
    done = subprocess.run([executable, "-p", "deadline_ms:=50"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip() == ("hsm_node: error: -p deadline_ms:=50: ROS arguments go after --ros-args "
                                   "(hsm_node --ros-args -p deadline_ms:=50); hsm_node --help lists the parameters")


# Durations per input scale shaped like the shipped weights' at 720p (F costs 8x H): F1 alone
# overruns a 150 ms budget, H3 fits it.
SCALE_DURATIONS = {1.0: {1: 0.16, 2: 0.20, 3: 0.40}, 0.5: {1: 0.02, 2: 0.02, 3: 0.05},
                   0.25: {1: 0.01, 2: 0.01, 3: 0.01}}
TABLE_ERRORS = {(1.0, 1): 63.0, (1.0, 2): 12.9, (1.0, 3): 5.6, (0.5, 1): 78.0, (0.5, 2): 34.8, (0.5, 3): 16.1,
                (0.25, 1): 85.6, (0.25, 2): 67.6, (0.25, 3): 44.5}


def _weights_with_table(directory, errors=TABLE_ERRORS):
    from hsm_ros.anytime.calibration import AccuracyTable, file_sha256, table_path

    weights = directory / "rig.pt"
    weights.write_bytes(b"stand-in weights: the stub matcher never reads them")
    AccuracyTable(weights_sha256=file_sha256(weights), metric="bad4", errors={256: errors}).save(table_path(weights))
    return weights


def _info(client, frames):
    [*_, info] = client.wait_for("disparity/info", frames)
    return {value.key: value.value for value in info.status[0].values}


def _learned(node) -> None:
    """Wait until the node, idle, has nothing left to measure between frames."""
    def done():
        with node.server.lock:
            return not node.server.worker.busy and node.server.worker.pending is None and node.server._idle_task() is None
    _wait_until(done, "the node kept measuring between frames")


def test_scale_policy_auto_picks_the_scale_and_stage_that_fit(session, tmp_path):
    weights = _weights_with_table(tmp_path)
    node, client = _start(session, {"weights": str(weights), "deadline_ms": 150.0},
                          matcher=StubMatcher(scale_durations_s=SCALE_DURATIONS))
    assert node.diagnostics.diagnostic_values()["scale policy"].startswith("auto")
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    chosen = []
    for frame in range(1, 7):
        client.publish_pair(left, right, stamp_ns=frame * 1_000_000_000)
        values = _info(client, frame)
        chosen.append((values["input scale"], values["stage"], values["deadline missed"]))
        _learned(node)
    # The first frame, with nothing measured, gets stage 1 at the smallest scale and the stages
    # whose priors fit; the node measures H between frames, and in time.
    assert chosen[0][:2] == ("0.25", "3") and chosen[1:] == [("0.5", "3", "false")] * 5, chosen
    assert values["plan"].startswith("input scale 0.5 to stage 3: expected bad4 16.1, predicted")
    assert node.server.statistics.deadline_misses == 0, chosen
    # Planned frames' outcomes teach the planner the risk of a late answer (bad-4: 100 %); those
    # planned on nothing measured (the first) teach nothing.
    assert node.server.auto.planner.miss_error == 100.0
    assert 3 <= node.server.auto.planner.outcomes <= 5
    # fixed: full scale, where F1 alone overruns the budget.
    assert node.set_parameters([Parameter("scale_policy", value="fixed")])[0].successful
    client.publish_pair(left, right, stamp_ns=7_000_000_000)
    values = _info(client, 7)
    assert (values["input scale"], values["plan"], values["deadline missed"]) == ("1", "", "true")


def test_a_run_that_stops_short_of_its_plan_gives_way_to_the_best_plan_for_the_time_left(session, tmp_path):
    # At 300 ms, H3 (90 ms) is the plan; F2 (360 ms) does not fit, F1 (160 ms) does. With F's
    # measurements stale, a probe runs F1, finds F2 still too slow, and the 140 ms left still fit
    # H3: the frame publishes H3, in time, not the probe's F1 (63 % bad-4).
    weights = _weights_with_table(tmp_path)
    stub = StubMatcher(scale_durations_s=SCALE_DURATIONS)
    node, client = _start(session, {"weights": str(weights), "deadline_ms": 300.0}, matcher=stub)
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    for frame in (1, 2):
        client.publish_pair(left, right, stamp_ns=frame * 1_000_000_000)
        values = _info(client, frame)
        _learned(node)
    assert (values["input scale"], values["stage"]) == ("0.5", "3")
    durations = node.server.anytime.estimator._durations  # per (workload, stage); the workload has its scale
    for key in [key for key in durations if key[0].scale == 1.0]:  # F's measurements made stale
        durations[key] = deque(((0.0, duration, reference) for _, duration, reference in durations[key]),
                               maxlen=durations[key].maxlen)
    node.server.auto.planner.settings = replace(node.server.auto.planner.settings, probe_every=1)
    del stub.produced[:]
    client.publish_pair(left, right, stamp_ns=3_000_000_000)
    values = _info(client, 3)
    assert stub.produced == [(1.0, 1), (0.5, 1), (0.5, 2), (0.5, 3)], "F1 probed, then H3"
    assert (values["input scale"], values["stage"], values["deadline missed"]) == ("0.5", "3", "false")
    assert values["plan"].startswith("input scale 0.5 to stage 3")


def test_scale_policy_auto_without_a_usable_table(session, tmp_path):
    weights = tmp_path / "other.pt"
    weights.write_bytes(b"weights without a table")
    node, _ = _start(session, {"weights": str(weights), "deadline_ms": 100.0, "scale_policy": "auto"}, durations_s={})
    note = node.diagnostics.diagnostic_values()["scale policy"]
    assert "runs input_scale 1 fixed: no accuracy table" in note and "hsm_bench accuracy --calibrate" in note
    # A table beside other weights is refused, naming both.
    stale = _weights_with_table(tmp_path)
    stale.write_bytes(b"retrained weights")
    result = node.set_parameters([Parameter("weights", value=str(stale))])[0]
    assert not result.successful and "measured for other weights" in result.reason
    assert node.server.settings.weights == str(weights)


def test_a_warm_up_lets_the_first_frame_be_planned_on_measurements(session, tmp_path):
    weights = _weights_with_table(tmp_path)
    _, client = _start(session, {"weights": str(weights), "deadline_ms": 150.0, "warmup_size": f"{WIDTH}x{HEIGHT}"},
                       matcher=StubMatcher(scale_durations_s=SCALE_DURATIONS))
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1_000_000_000)
    values = _info(client, 1)
    assert (values["input scale"], values["stage"], values["deadline missed"]) == ("0.5", "3", "false")


def test_scale_policy_auto_chooses_among_the_table_scales_up_to_input_scale(tmp_path):
    from hsm_ros.anytime import AnytimeController, StageCostEstimator
    from hsm_ros.serving.matchers import scale_policy
    from hsm_ros.serving.settings import NodeSettings

    weights = _weights_with_table(tmp_path)
    stub = StubMatcher(scale_durations_s=SCALE_DURATIONS).with_weights(weights)
    controller = AnytimeController(StageCostEstimator())
    auto, why = scale_policy(NodeSettings.from_values({"weights": str(weights), "input_scale": 0.5}), stub, controller)
    assert why is None and sorted(auto.matchers) == [0.25, 0.5]
    assert auto.matchers[0.25].durations_s == SCALE_DURATIONS[0.25]
    auto, why = scale_policy(NodeSettings.from_values({"weights": str(weights), "input_scale": 0.2}), stub, controller)
    assert auto is None and "no scale at or below input_scale 0.2" in why
    assert scale_policy(NodeSettings.from_values({"weights": str(weights), "scale_policy": "fixed"}), stub,
                        controller) == (None, None)


def test_from_a_cold_start_no_stage_runs_past_the_budget_and_the_rest_is_learned_between_frames(session, tmp_path):
    # A deadline from start-up, nothing measured, no warmup_size: the first frame of a size runs
    # only what fits its budget; the other scales are measured between frames.
    weights = _weights_with_table(tmp_path)
    stub = StubMatcher(scale_durations_s=SCALE_DURATIONS)
    node, client = _start(session, {"weights": str(weights), "deadline_ms": 150.0}, matcher=stub)
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1_000_000_000)
    values = _info(client, 1)
    assert values["input scale"] != "1" and values["deadline missed"] == "false", values
    _learned(node)
    assert stub.produced.count((0.5, 3)) >= 2, "H is measured between frames"
    client.publish_pair(left, right, stamp_ns=2_000_000_000)
    values = _info(client, 2)
    assert (values["input scale"], values["stage"], values["deadline missed"]) == ("0.5", "3", "false"), values


@pytest.mark.parametrize("backend", ["fast", "onnxruntime"])
def test_a_budget_set_at_runtime_holds_from_the_next_frame(session, exported_stages, backend):
    # With the shipped weights: a frame without a deadline (every stage runs once, first calls,
    # not kept), then deadline_ms 1: a stage without a kept measurement does not start once the
    # budget is spent, so frames give stage 1 alone. The exported stages behind the same rule.
    node, client = _start(session, {} if backend == "fast" else {"backend": backend, "exported": str(exported_stages)})
    left, right = textured_pair(HEIGHT, WIDTH, shift=4)
    client.publish_pair(left, right, stamp_ns=1_000_000_000)
    assert _info(client, 1)["stage"] == "3"
    assert node.set_parameters([Parameter("deadline_ms", value=1.0)])[0].successful
    for frame in (2, 3):
        client.publish_pair(left, right, stamp_ns=frame * 1_000_000_000)
        values = _info(client, frame)
        assert (values["stage"], values["skipped stage"], values["deadline missed"]) == ("1", "2", "true"), values
    assert [len(client.messages(f"disparity/stage_{stage}")) for stage in (1, 2, 3)] == [3, 1, 1]


def test_exported_stages_are_warmed_up_at_their_camera_size_at_every_scale_the_policy_may_choose(
        session, exported_stages):
    # No warmup_size: exported stages take only the size they were exported for, so the node
    # measures that size at start-up, at every scale of the shipped table: the first frame is
    # planned on measurements.
    node, _ = _start(session, {"backend": "onnxruntime", "exported": str(exported_stages), "deadline_ms": 500.0})
    from hsm_ros.serving.matchers import workload

    for scale in (1.0, 0.5, 0.25):
        key = workload(EXPORTED_IMAGE_SIZE, node.server.settings, scale)
        assert all(node.server.anytime.estimator.last_known(key, stage) is not None for stage in (1, 2, 3)), scale


@pytest.mark.parametrize("case", ["override without :=", "missing params file", "broken params file"])
def test_malformed_ros_arguments_are_one_line_not_a_traceback(case, tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    broken = tmp_path / "broken.yaml"
    broken.write_text("hsm_node:\n  ros__parameters:\n    deadline_ms: [1,\n")
    arguments = {"override without :=": ["-p", "deadline_ms=50"], "missing params file": ["--params-file", "/nope.yaml"],
                 "broken params file": ["--params-file", str(broken)]}[case]
    executable = shutil.which("hsm_node", path=str(Path(sys.executable).parent))
    done = subprocess.run([executable, "--ros-args", *arguments], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "/project/src" not in done.stderr, done.stderr
    [line] = [line for line in done.stderr.splitlines() if line.startswith("hsm_node: error: ")]
    assert ("a parameter reads -p NAME:=VALUE" in line) == (case == "override without :="), line
    assert "Couldn't parse" in line and arguments[-1] in line, line


def test_spinning_until_shutdown_keeps_nothing_per_callback():
    """hsm_node's main loop over a thousand callbacks (a 1 ms timer) keeps no memory per callback.
    Bug caught: spinning with rclpy's spin_until_future_complete, which adds a done callback to the
    future at every wake-up (66 KB here; 1.2 KB a frame in hsm_node's resident set)."""
    import tracemalloc

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.task import Future

    from hsm_ros.ros.node import spin_until_done

    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    try:
        node = rclpy.create_node("spinner", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        finished, ticks = Future(), []

        def tick() -> None:
            ticks.append(None)
            if len(ticks) == 1000:
                finished.set_result(True)

        node.create_timer(0.001, tick)
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        spin_until_done(executor, finished)
        kept = sum(stat.size_diff for stat in tracemalloc.take_snapshot().compare_to(before, "filename"))
        tracemalloc.stop()
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert kept < 20_000, f"{kept} B kept over 1000 callbacks"
