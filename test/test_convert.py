"""Image / CameraInfo / DisparityImage conversions (real message classes, no DDS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from ros_harness import camera_infos
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from hsm_ros.matcher import MatchResult
from hsm_ros.ros.convert import (
    array_to_image,
    InputError,
    confidence,
    depth,
    disparity_message,
    float_image,
    image_to_array,
    disparity_array,
    invalid_disparity,
    stereo_geometry,
)

RGB = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)


@pytest.mark.parametrize(("encoding", "array", "expected", "order"), [
    ("rgb8", RGB, RGB, "rgb"),
    ("bgr8", RGB, RGB, "bgr"),
    ("mono8", RGB[:, :, 0], RGB[:, :, 0], "rgb"),
    ("rgba8", np.dstack([RGB, np.full((2, 3), 255, np.uint8)]), RGB, "rgb"),
    ("bgra8", np.dstack([RGB, np.full((2, 3), 255, np.uint8)]), RGB, "bgr"),
    ("mono16", RGB[:, :, 0].astype(np.uint16) * 256 + 7, RGB[:, :, 0], "rgb"),
])
def test_supported_encodings(encoding, array, expected, order):
    pixels, channel_order = image_to_array(array_to_image(array, encoding=encoding, header=Header()), max_pixels=100)
    np.testing.assert_array_equal(pixels, expected)
    assert channel_order == order


def test_big_endian_mono16_and_row_padding():
    values = np.array([[0x1234, 0xABCD]], dtype=">u2")
    message = Image(height=1, width=2, encoding="mono16", is_bigendian=1, step=6)
    message.data = values.tobytes() + b"\x00\x00"  # two bytes of row padding
    pixels, _ = image_to_array(message, max_pixels=100)
    np.testing.assert_array_equal(pixels, [[0x12, 0xAB]])


@pytest.mark.parametrize(("change", "message"), [
    ({"encoding": "yuv422"}, "unsupported encoding 'yuv422'"),
    ({"data": bytes(17)}, "data holds 17 bytes"),
    ({"step": 8}, "step 8 is smaller"),
    ({"width": 0, "step": 0, "data": b""}, "empty image"),
])
def test_bad_images(change, message):
    image = array_to_image(RGB, encoding="rgb8", header=Header())
    for key, value in change.items():
        setattr(image, key, value)
    with pytest.raises(InputError, match=message):
        image_to_array(image, max_pixels=100)


def test_too_large_image():
    with pytest.raises(InputError, match="exceeds the limit of 5"):
        image_to_array(array_to_image(RGB, encoding="rgb8", header=Header()), max_pixels=5)


def test_geometry_from_projection_matrices():
    geometry = stereo_geometry(*camera_infos(160, 96, focal=120.0, baseline=0.3))
    assert geometry.focal_length == 120.0
    assert math.isclose(geometry.baseline, 0.3)
    assert geometry.principal_point_offset == 2.0


@pytest.mark.parametrize(("focal", "baseline", "message"), [
    (0.0, 0.5, "focal length"), (math.nan, 0.5, "focal length"), (100.0, 0.0, "baseline"),
    (100.0, math.nan, "baseline"),
])
def test_bad_camera_info(focal, baseline, message):
    with pytest.raises(InputError, match=message):
        stereo_geometry(camera_infos(4, 4)[0], camera_infos(4, 4, focal=focal, baseline=baseline)[1])


def _result(disparity: np.ndarray) -> MatchResult:
    return MatchResult(stage=2, scale=16, disparity=disparity, entropy=np.full(disparity.shape, 0.5, np.float32),
                       max_disparity=128.0, bin_spacing=16.0, compute_time_s=0.0, latency_s=0.0)


def test_disparity_message_semantics():
    geometry = stereo_geometry(*camera_infos(3, 2))
    # 0.5 px lies below the principal-point offset (2 px): its adjusted value is negative.
    disparity = np.array([[10.0, 20.0, np.inf], [30.0, 0.5, 5.0]], dtype=np.float32)
    header = Header(frame_id="left_camera")
    message = disparity_message(_result(disparity), geometry, header)
    image = np.frombuffer(bytes(message.image.data), dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(image[np.isfinite(disparity)], disparity[np.isfinite(disparity)] - 2.0)
    assert image[0, 2] == invalid_disparity(geometry) < message.min_disparity
    assert image[0, 2] < image[np.isfinite(disparity)].min()
    assert (message.f, message.t, message.min_disparity, message.max_disparity, message.delta_d) == (
        100.0, 0.5, 0.0, 112.0, 16.0)
    assert message.header.frame_id == message.image.header.frame_id == "left_camera"
    assert message.image.encoding == "32FC1" and message.image.step == 12
    # The inverse gives the raw disparities back, the invalid pixel as NaN.
    raw = disparity_array(message, principal_point_offset=geometry.principal_point_offset)
    np.testing.assert_array_equal(raw, np.where(np.isfinite(disparity), disparity, np.nan))


def test_depth_and_confidence():
    geometry = stereo_geometry(*camera_infos(3, 1))
    metres = depth(_result(np.array([[12.0, 2.0, np.inf]], dtype=np.float32)), geometry)
    assert metres[0, 0] == pytest.approx(100.0 * 0.5 / 10.0)
    assert np.isnan(metres[0, 1]) and np.isnan(metres[0, 2])  # d' = 0 and invalid
    assert confidence(_result(np.zeros((1, 1), np.float32)))[0, 0] == pytest.approx(1 - 0.5 / math.log(8))


def test_float_image_round_trip():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    message = float_image(array, Header())
    np.testing.assert_array_equal(np.frombuffer(bytes(message.data), dtype=np.float32).reshape(2, 3), array)
