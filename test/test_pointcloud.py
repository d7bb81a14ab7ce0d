"""Disparity -> PointCloud2 (real messages, OpenCV and the synthetic renderer as references)."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from ros_harness import BASELINE, FOCAL, LEFT_CX, RIGHT_CX, camera_infos
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from hsm_ros.datasets.synthetic import drive
from hsm_ros.messages import InputError, point_cloud_array, reprojection_matrix
from hsm_ros.ros.convert import point_cloud, stamped_header, stereo_camera_infos

WIDTH, HEIGHT = 160, 96


def _disparity_with_invalid_pixels() -> np.ndarray:
    """Random raw disparities in (2, 60] px with NaN, inf, d' = 0 and d' < 0 pixels (the
    principal-point offset is 2 px)."""
    disparity = np.random.default_rng(3).uniform(2.01, 60.0, (HEIGHT, WIDTH)).astype(np.float32)
    disparity[5, 7] = np.nan
    disparity[10, :] = np.inf
    disparity[20, 30] = LEFT_CX - RIGHT_CX  # d' = 0: at infinity
    disparity[21, 31] = 1.0  # d' < 0: behind the camera
    disparity[22, 32] = 0.0
    return disparity


def _opencv_q(left, right) -> np.ndarray:
    """Q as OpenCV's stereoRectify writes it for a horizontal pair (documented in calib3d):
    ``[[1, 0, 0, -cx1], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1/Tx, (cx1 - cx2)/Tx]]`` with
    ``Tx = P2[0,3] / P2[0,0]``."""
    f, cx1, cy, cx2 = left.p[0], left.p[2], left.p[6], right.p[2]
    tx = right.p[3] / right.p[0]
    return np.array([[1.0, 0.0, 0.0, -cx1], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f],
                     [0.0, 0.0, -1.0 / tx, (cx1 - cx2) / tx]])


def test_matches_opencv_reprojection_with_principal_point_offset():
    left, right = camera_infos(WIDTH, HEIGHT)
    disparity = _disparity_with_invalid_pixels()
    xyz, _ = point_cloud_array(point_cloud(disparity, left, right, colour=None, header=Header()))
    expected = cv2.reprojectImageTo3D(disparity, _opencv_q(left, right))
    valid = np.isfinite(disparity) & (disparity - (LEFT_CX - RIGHT_CX) > 0)
    assert valid.sum() == HEIGHT * WIDTH - WIDTH - 4
    np.testing.assert_allclose(xyz[valid], expected[valid], rtol=1e-6)
    assert np.isnan(xyz[~valid]).all()
    # The exposed Q is image_geometry's: a multiple of OpenCV's (fx = fy here).
    q = reprojection_matrix(left, right)
    np.testing.assert_allclose(q / q[0, 0], _opencv_q(left, right), rtol=1e-12)


@pytest.mark.parametrize("principal_point_offset", [0.0, 2.5])
def test_points_match_synthetic_ground_truth(principal_point_offset):
    frame = next(drive(width=96, height=64, max_disparity=32, frames=1))
    height, width = frame.ground_truth.shape
    centre_x, centre_y = (width - 1) / 2, (height - 1) / 2  # the renderer's principal point
    # A right principal point further left adds the offset to every raw disparity x_l - x_r.
    left, right = stereo_camera_infos(width=width, height=height, focal_length=frame.focal_length,
                                      baseline=frame.baseline, left_cx=centre_x,
                                      right_cx=centre_x - principal_point_offset)
    raw = frame.ground_truth + np.float32(principal_point_offset)
    xyz, _ = point_cloud_array(point_cloud(raw, left, right, colour=frame.left, header=Header()))
    valid = np.isfinite(xyz).all(axis=2)
    assert valid.all()  # the synthetic scene has a surface (at most 5 km away) behind every pixel
    depth = frame.focal_length * frame.baseline / frame.ground_truth.astype(np.float64)
    np.testing.assert_allclose(xyz[:, :, 2], depth, rtol=1e-5)
    v, u = np.mgrid[0:height, 0:width]
    np.testing.assert_allclose(xyz[:, :, 0], (u - centre_x) * depth / frame.focal_length, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(xyz[:, :, 1], (v - centre_y) * depth / frame.focal_length, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("with_colour", "avoid_padding", "offsets", "point_step"), [
    (True, False, {"x": 0, "y": 4, "z": 8, "rgb": 16}, 32),
    (True, True, {"x": 0, "y": 4, "z": 8, "rgb": 12}, 16),
    (False, False, {"x": 0, "y": 4, "z": 8}, 16),
    (False, True, {"x": 0, "y": 4, "z": 8}, 12),
])
def test_layout_like_point_cloud_node(with_colour, avoid_padding, offsets, point_step):
    left, right = camera_infos(3, 2)
    disparity = np.array([[10.0, np.nan, 12.0], [30.0, 5.0, 40.0]], np.float32)
    colour = np.arange(18, dtype=np.uint8).reshape(2, 3, 3) if with_colour else None
    header = stamped_header(1_500_000_007, "left_camera_optical_frame")
    cloud = point_cloud(disparity, left, right, colour=colour, header=header, avoid_padding=avoid_padding)
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        (name, offset, PointField.FLOAT32, 1) for name, offset in offsets.items()]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (2, 3, point_step, 3 * point_step)
    assert len(cloud.data) == 2 * 3 * point_step
    assert cloud.is_dense is False and cloud.is_bigendian is False
    assert cloud.header == header
    # Decoded by hand: little-endian float32 x, y, z of pixel (row 1, column 2), NaN at (0, 1).
    data = bytes(cloud.data)
    x, y, z = struct.unpack_from("<3f", data, (1 * 3 + 2) * point_step)
    depth = FOCAL * BASELINE / (40.0 - (LEFT_CX - RIGHT_CX))
    assert (x, y, z) == pytest.approx(((2 - LEFT_CX) * depth / FOCAL, (1 - 0.5) * depth / FOCAL, depth), rel=1e-6)
    assert all(np.isnan(struct.unpack_from("<3f", data, 1 * point_step)))


def test_rgb_packing_for_rgb_and_mono():
    left, right = camera_infos(2, 1)
    disparity = np.array([[10.0, np.nan]], np.float32)
    rgb = np.array([[[0x12, 0x34, 0x56], [0xFE, 0x01, 0x80]]], np.uint8)
    cloud = point_cloud(disparity, left, right, colour=rgb, header=Header())
    data = bytes(cloud.data)
    # 0x00RRGGBB in a little-endian uint32 at offset 16; the invalid point keeps its colour.
    assert [struct.unpack_from("<I", data, pixel * 32 + 16)[0] for pixel in (0, 1)] == [0x123456, 0xFE0180]
    assert point_cloud_array(cloud)[1].tolist() == rgb.tolist()
    mono = np.array([[0x42, 0xC8]], np.uint8)
    cloud = point_cloud(disparity, left, right, colour=mono, header=Header())
    assert [struct.unpack_from("<I", bytes(cloud.data), pixel * 32 + 16)[0] for pixel in (0, 1)] == [0x424242,
                                                                                                    0xC8C8C8]
    np.testing.assert_array_equal(point_cloud_array(cloud)[1], np.repeat(mono[:, :, None], 3, axis=2))


def test_reader_follows_fields_and_byte_order():
    """point_cloud_array reads another writer's layout: big-endian, rgb first, padded rows."""
    xyz = np.array([[[1.5, -2.0, 3.25], [np.nan, np.nan, np.nan]], [[4.0, 5.0, 6.0], [-7.0, 8.5, 9.0]]], np.float32)
    packed = [[0xA0B0C0, 0x010203], [0xFFFFFF, 0x000080]]
    cloud = PointCloud2(height=2, width=2, is_bigendian=True, point_step=20, row_step=44)
    cloud.fields = [PointField(name=name, offset=offset, datatype=PointField.FLOAT32, count=1)
                    for name, offset in (("rgb", 0), ("x", 8), ("y", 12), ("z", 16))]
    cloud.data = b"".join(b"".join(struct.pack(">I4x3f", packed[row][column], *xyz[row, column])
                                   for column in range(2)) + bytes(4) for row in range(2))
    read_xyz, read_rgb = point_cloud_array(cloud)
    np.testing.assert_array_equal(read_xyz, xyz)
    assert read_rgb.tolist() == [[[0xA0, 0xB0, 0xC0], [0x01, 0x02, 0x03]], [[0xFF, 0xFF, 0xFF], [0x00, 0x00, 0x80]]]


def test_camera_infos_must_fit_the_disparity():
    left, right = camera_infos(WIDTH, HEIGHT)
    with pytest.raises(InputError, match="camera_info is for 160x96 images but the images are 160x95") as error:
        point_cloud(np.ones((HEIGHT - 1, WIDTH), np.float32), left, right, colour=None, header=Header())
    assert error.value.reason == "camera_info size"
    with pytest.raises(ValueError, match=r"colour must be uint8 \(96, 160\).*got uint8 \(96, 160, 4\)"):
        point_cloud(np.ones((HEIGHT, WIDTH), np.float32), left, right, colour=np.zeros((HEIGHT, WIDTH, 4), np.uint8),
                    header=Header())


def test_the_range_limit_makes_far_points_invalid():
    """Sky pixels (d' ~ 1e-5 px) are not points 10^7 m away: below min_disparity they are NaN."""
    left, right = camera_infos(4, 1)
    offset = LEFT_CX - RIGHT_CX
    disparity = np.array([[offset + 1e-5, offset + 0.999, offset + 1.0, offset + 40.0]], np.float32)
    unlimited, _ = point_cloud_array(point_cloud(disparity, left, right, colour=None, header=Header()))
    assert np.isfinite(unlimited).all() and unlimited[0, 0, 2] > 1e5, "without a limit every positive d' is a point"
    xyz, _ = point_cloud_array(point_cloud(disparity, left, right, colour=None, header=Header(), min_disparity=1.0))
    assert np.isnan(xyz[0, :2]).all()
    np.testing.assert_allclose(xyz[0, 2:, 2], [FOCAL * BASELINE / 1.0, FOCAL * BASELINE / 40.0], rtol=1e-5)
