"""Image / CameraInfo / DisparityImage conversions (real message classes, no DDS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from ros_harness import camera_infos
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from hsm_ros.inference.matcher import MatchResult
from hsm_ros.messages import (
    InputError,
    StereoGeometry,
    camera_info_warnings,
    depth,
    disparity_array,
    image_to_array,
    invalid_disparity,
    stereo_geometry,
)
from hsm_ros.ros.convert import array_to_image, disparity_message, float_image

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


@pytest.mark.parametrize(("change", "message", "reason"), [
    ({"encoding": "yuv422"}, "unsupported encoding 'yuv422'", "encoding"),
    ({"data": bytes(17)}, "data holds 17 bytes", "image layout"),
    ({"step": 8}, "step 8 is smaller", "image layout"),
    ({"width": 0, "step": 0, "data": b""}, "empty image", "empty image"),
])
def test_bad_images(change, message, reason):
    image = array_to_image(RGB, encoding="rgb8", header=Header())
    for key, value in change.items():
        setattr(image, key, value)
    with pytest.raises(InputError, match=message) as error:
        image_to_array(image, max_pixels=100)
    assert error.value.reason == reason


def test_too_large_image():
    with pytest.raises(InputError, match="exceeds the limit of 5") as error:
        image_to_array(array_to_image(RGB, encoding="rgb8", header=Header()), max_pixels=5)
    assert error.value.reason == "image too large"


def test_input_error_default_reason():
    assert InputError("left and right differ in size").reason == "invalid input"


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
    with pytest.raises(InputError, match=message) as error:
        stereo_geometry(camera_infos(4, 4)[0], camera_infos(4, 4, focal=focal, baseline=baseline)[1])
    assert error.value.reason == message


def _set_p(info: CameraInfo, index: int, value: float) -> None:
    p = list(info.p)
    p[index] = value
    info.p = p


def _roi(info: CameraInfo, x_offset: int, y_offset: int, width: int, height: int) -> None:
    info.roi.x_offset, info.roi.y_offset, info.roi.width, info.roi.height = x_offset, y_offset, width, height


def _swap(left: CameraInfo, right: CameraInfo) -> None:
    left.p, right.p = list(right.p), list(left.p)


# (change to the (left, right) camera infos of a 160x96 pair, image_size, reason, message naming the values and fix)
REJECTED_CAMERA_INFOS = {
    "size": (lambda left, right: None, (320, 192), "camera_info size",
             r"left camera_info is for 160x96 images but the images are 320x192; publish the camera_info that belongs"),
    "right size": (lambda left, right: setattr(right, "height", 95), (160, 96), "camera_info size",
                   "right camera_info is for 160x95 images"),
    "binning": (lambda left, right: setattr(right, "binning_x", 2), None, "binning or roi",
                "right camera_info has binning_x = 2, binning_y = 0: binned images are not supported; match "
                "full-resolution"),
    "roi": (lambda left, right: _roi(left, 8, 0, 152, 96), None, "binning or roi",
            "left camera_info has roi x_offset = 8, y_offset = 0, width = 152, height = 96, not the full image: "
            "region-of-interest images are not supported"),
    "roi smaller": (lambda left, right: _roi(right, 0, 0, 80, 48), (160, 96), "binning or roi", "width = 80"),
    # The full size unknown: the offsets tell.
    "roi offset": (lambda left, right: (_roi(left, 8, 4, 152, 92), setattr(left, "width", 0),
                                        setattr(left, "height", 0)),
                   None, "binning or roi", "x_offset = 8, y_offset = 4"),
    "left tx": (lambda left, right: _set_p(left, 3, -50.0), None, "left P[0,3]",
                r"left camera_info has P\[0,3\] = -50.0; the left camera must be the reference .* swapped"),
    "swapped infos": (_swap, None, "left P[0,3]", r"P\[0,3\] = -50.0"),
    "cy": (lambda left, right: _set_p(right, 6, right.p[6] + 0.5), None, "not rectified",
           r"differ in cy P\[1,2\]: 47.5 vs 48.0 .* the pair is not rectified: publish rectified images"),
    "fx": (lambda left, right: _set_p(right, 0, 101.0), None, "not rectified",
           r"differ in fx P\[0,0\]: 100.0 vs 101.0; the pair is not rectified"),
    "fy": (lambda left, right: _set_p(left, 5, 99.0), None, "not rectified", r"differ in fy P\[1,1\]"),
    "left fy": (lambda left, right: _set_p(left, 5, 0.0), None, "focal length",
                r"left camera_info has focal length P\[1,1\] = 0.0; it must be positive"),
    "principal point": (lambda left, right: _set_p(left, 2, float("inf")), None, "principal point",
                        r"principal points must be finite, got \(cx, cy\) = \(inf, 47.5\) left"),
    "negative baseline": (lambda left, right: _set_p(right, 3, 50.0), None, "swapped cameras",
                          r"negative baseline -P\[0,3\]/P\[0,0\] = -0.5 m \(P\[0,3\] = 50.0\).*swap the left and "
                          r"right topics"),
}


@pytest.mark.parametrize("case", REJECTED_CAMERA_INFOS)
def test_camera_info_checks(case):
    change, image_size, reason, message = REJECTED_CAMERA_INFOS[case]
    left, right = camera_infos(160, 96)
    change(left, right)
    with pytest.raises(InputError, match=message) as error:
        stereo_geometry(left, right, image_size=image_size)
    assert error.value.reason == reason


@pytest.mark.parametrize("change", [
    lambda left, right: None,
    lambda left, right: (setattr(left, "binning_x", 1), setattr(right, "binning_y", 1)),  # 1 = no binning
    lambda left, right: _roi(left, 0, 0, 160, 96),  # a roi covering the whole image
    lambda left, right: (setattr(left, "width", 0), setattr(left, "height", 0)),  # size not given: not compared
    lambda left, right: _set_p(right, 6, right.p[6] + 0.005),  # cy within the tolerance
], ids=["good pair", "binning 1", "full roi", "no size", "cy rounding"])
def test_camera_info_checks_pass(change):
    left, right = camera_infos(160, 96)
    change(left, right)
    geometry = stereo_geometry(left, right, image_size=(160, 96))
    assert (geometry.focal_length, geometry.principal_point_offset) == (100.0, 2.0)
    assert math.isclose(geometry.baseline, 0.5)


def test_camera_info_warnings():
    left, _ = camera_infos(4, 4)
    assert camera_info_warnings(left, frame_id="left_optical") == []
    left.header.frame_id = "left_optical"
    assert camera_info_warnings(left, frame_id="left_optical") == []
    (warning,) = camera_info_warnings(left, frame_id="")
    assert "point clouds and depth will have no frame; set the camera driver's frame_id" in warning
    assert "'left_optical'" in warning
    (warning,) = camera_info_warnings(left, frame_id="camera")
    assert "frame_id 'left_optical' differs from the left image's 'camera'" in warning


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
    assert (message.f, message.t, message.min_disparity, message.max_disparity) == (100.0, 0.5, 0.0, 112.0)
    # delta_d is the continuous output's resolution: float32's spacing at 112 px (64 <= 112 < 128),
    # not the 16 px bin spacing.
    assert message.delta_d == 2.0 ** (6 - 23)
    assert message.header.frame_id == message.image.header.frame_id == "left_camera"
    assert message.image.encoding == "32FC1" and message.image.step == 12
    # The inverse gives the raw disparities back, the invalid pixel as NaN.
    raw = disparity_array(message, principal_point_offset=geometry.principal_point_offset)
    np.testing.assert_array_equal(raw, np.where(np.isfinite(disparity), disparity, np.nan))


def test_depth_and_confidence():
    geometry = stereo_geometry(*camera_infos(3, 1))
    metres = depth(_result(np.array([[12.0, 2.0, np.inf]], dtype=np.float32)), geometry, min_disparity=0.0)
    assert metres[0, 0] == pytest.approx(100.0 * 0.5 / 10.0)
    assert np.isnan(metres[0, 1:]).all()  # d' = 0 and invalid
    tiny = depth(_result(np.array([[1e-38]], dtype=np.float32)), StereoGeometry(100.0, 0.5, 0.0), min_disparity=0.0)
    assert np.isnan(tiny[0, 0]), "f t / d' overflowed to inf"
    # The range limit: a sky pixel (d' = 1e-5 px) is not 5e6 m away but invalid, as is anything below it.
    limited = depth(_result(np.array([[1e-5, 0.99, 1.0]], dtype=np.float32)), StereoGeometry(100.0, 0.5, 0.0),
                    min_disparity=1.0)
    assert np.isnan(limited[0, :2]).all() and limited[0, 2] == pytest.approx(50.0)
    assert _result(np.zeros((1, 1), np.float32)).confidence[0, 0] == pytest.approx(1 - 0.5 / math.log(8))


def test_float_image_round_trip():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    message = float_image(array, Header())
    np.testing.assert_array_equal(np.frombuffer(bytes(message.data), dtype=np.float32).reshape(2, 3), array)


def _rosbags_content(message) -> bytes:
    """An rclpy message's content as rosbags re-serialises it (rclpy leaves CDR padding uninitialised)."""
    from rclpy.serialization import serialize_message

    from hsm_ros.messages import deserialize, serialize

    kind = type(message)
    return serialize(deserialize(serialize_message(message), f"{kind.__module__.split('.')[0]}/msg/{kind.__name__}"))


def test_rclpy_and_rosbags_factories_build_the_same_messages():
    """Each builder makes the same message, field for field, from rclpy's classes (the node) and from
    rosbags' (the bags), and the readers read the rosbags ones as they read rclpy's."""
    from hsm_ros.messages import rosbags_messages, serialize
    from hsm_ros.ros.convert import RCLPY_MESSAGES

    truth = np.linspace(1, 40, 12, dtype=np.float32).reshape(3, 4)
    truth[0, 0] = np.nan
    geometry = StereoGeometry(100.0, 0.5, 2.0)
    built = {}
    for name, factory in (("rclpy", RCLPY_MESSAGES), ("rosbags", rosbags_messages())):
        header = factory.header(1_700_000_000_123_456_789, "camera_left")
        built[name] = [
            header,
            factory.image(RGB, encoding="rgb8", header=header),
            factory.image(RGB[:, :, 0].astype(np.uint16) * 257, encoding="mono16", header=header),
            *factory.stereo_camera_infos(width=4, height=3, focal_length=100.0, baseline=0.5, left_cx=1.5,
                                         right_cx=-0.5, header=header),
            factory.disparity_image(truth, geometry, header, max_disparity=64.0, delta_d=0.0625),
            factory.compressed_image(RGB, encoding="rgb8", header=header, format="png"),
        ]
    assert [_rosbags_content(message) for message in built["rclpy"]] == [serialize(m) for m in built["rosbags"]]
    image, disparity = built["rosbags"][1], built["rosbags"][5]
    np.testing.assert_array_equal(image_to_array(image)[0], RGB)
    np.testing.assert_array_equal(disparity_array(disparity, principal_point_offset=2.0), truth)
    assert stereo_geometry(*built["rosbags"][3:5]) == stereo_geometry(*built["rclpy"][3:5])
