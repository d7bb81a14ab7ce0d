"""Regions of interest through hsm_node over DDS (real rclpy, the shipped network): a region's
pixels refined at full resolution into ``disparity`` and alone on ``disparity/roi``, a stale region
ignored, a region that does not fit the deadline skipped and counted, never late."""

from __future__ import annotations

import time

import numpy as np
from conftest import textured_pair
from geometry_msgs.msg import PolygonStamped
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_harness import LEFT_CX, RIGHT_CX, camera_infos

from hsm_ros.bench.node_driver import RosSession, StereoClient
from hsm_ros.messages import disparity_array
from hsm_ros.regions import Region
from hsm_ros.ros.convert import region_list, stamped_header
from hsm_ros.ros.node import HsmNode
from hsm_ros.topics import REGIONS

HEIGHT, WIDTH = 128, 256
#: The region: x, y, width, height.
BOX = (160, 40, 48, 40)
OFFSET = LEFT_CX - RIGHT_CX


def _node(session: RosSession, *overrides: Parameter) -> tuple[HsmNode, StereoClient, object]:
    """The node with the whole frame at half scale (fixed), a client, and a region publisher."""
    node = session.add(HsmNode(context=session.context, parameter_overrides=[
        Parameter("input_scale", value=0.5), Parameter("scale_policy", value="fixed"),
        Parameter("max_disparity", value=64), *overrides]))
    client = StereoClient(session)
    regions = client.node.create_publisher(PolygonStamped, REGIONS,
                                           QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    client.wait_for_subscribers(timeout_s=30, outputs=("disparity", "disparity/roi", "disparity/info"))
    _wait(lambda: regions.get_subscription_count() > 0, "the node never subscribed to regions")
    return node, client, regions


def _send_regions(publisher, stamp_ns: int) -> None:
    x, y, width, height = BOX
    publisher.publish(region_list([Region(x=x, y=y, width=width, height=height)], stamped_header(stamp_ns, "camera_left")))


def _info(message) -> dict[str, str]:
    return {value.key: value.value for value in message.status[0].values}


def test_a_region_is_refined_into_the_answer_and_published_alone_and_a_stale_one_is_ignored(session):
    """Bugs caught: the refinement computed but not merged into ``disparity`` (its box equals the
    half-scale answer), and a region applied to frames long after its stamp (``roi_valid_s``)."""
    node, client, regions = _node(session)
    left, right = textured_pair(HEIGHT, WIDTH, shift=6)
    _send_regions(regions, 1_000_000_000)
    # The region set has to be at the node before its frame: wait for the count.
    _wait(lambda: node.server.statistics.region_sets_received == 1, "the region set never arrived")
    client.publish_pair(left, right, stamp_ns=1_000_000_000, infos=camera_infos(WIDTH, HEIGHT))
    [refined] = client.wait_for("disparity", 1, timeout_s=120)
    [alone] = client.wait_for("disparity/roi", 1, timeout_s=30)
    client.publish_pair(left, right, stamp_ns=2_000_000_000)  # 1 s later: the set is stale (0.5 s)
    plain = client.wait_for("disparity", 2, timeout_s=120)[1]
    infos = client.wait_for("disparity/info", 2, timeout_s=30)
    x, y, width, height = BOX
    box = (slice(y, y + height), slice(x, x + width))
    refined_values, alone_values = (disparity_array(message, principal_point_offset=OFFSET) for message in (refined, alone))
    plain_values = disparity_array(plain, principal_point_offset=OFFSET)
    window = alone.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == BOX
    np.testing.assert_array_equal(refined_values[box], alone_values[box])
    outside = np.ones((HEIGHT, WIDTH), bool)
    outside[box] = False
    assert np.isnan(alone_values[outside]).all()
    np.testing.assert_array_equal(refined_values[outside], plain_values[outside])
    assert np.nanmean(np.abs(refined_values[box] - plain_values[box])) > 0.05  # full resolution, not the half-scale answer
    first, second = _info(infos[0]), _info(infos[1])
    assert first["regions refined"] == "1" and first["regions skipped"] == "0"
    assert "regions refined" not in second and len(client.messages("disparity/roi")) == 1
    assert node.server.statistics.region_sets_stale == 1


def test_a_region_that_does_not_fit_the_deadline_is_skipped_and_counted(session):
    """Bug caught: starting a region whatever the time left, which publishes the answer late."""
    node, client, regions = _node(session, Parameter("deadline_ms", value=1.0))
    left, right = textured_pair(HEIGHT, WIDTH, shift=6)
    _send_regions(regions, 1_000_000_000)
    _wait(lambda: node.server.statistics.region_sets_received == 1, "the region set never arrived")
    client.publish_pair(left, right, stamp_ns=1_000_000_000, infos=camera_infos(WIDTH, HEIGHT))
    client.wait_for("disparity", 1, timeout_s=120)
    [info] = client.wait_for("disparity/info", 1, timeout_s=30)
    values = _info(info)
    assert values["stage"] == "1" and values["regions refined"] == "0" and values["regions skipped"] == "1"
    assert float(values["regions ms"]) < 1.0  # nothing of the region ran
    assert client.messages("disparity/roi") == [] and node.server.statistics.regions_skipped == 1


def _wait(condition, message: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, message
        time.sleep(0.02)
