"""sensor_msgs/Image, CameraInfo and stereo_msgs/DisparityImage -> numpy and stereo geometry,
on any ROS 2 Python message implementation with the standard field names (rclpy's generated
classes, rosbags' typestore classes); building messages is :class:`~hsm_ros.messages.factory.MessageFactory`'s.

DisparityImage follows stereo_image_proc: ``image`` is 32FC1 aligned with the left image,
``f`` the right camera's focal length, ``t`` the baseline ``-P_right[0,3] / P_right[0,0]``,
values adjusted by the principal-point offset ``d' = d - (cx_left - cx_right)``, invalid
pixels below ``min_disparity`` (and below every valid value), header from the left image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..choices import ChannelOrder
from .fields import CameraInfoMessage, DisparityImageMessage, Header, ImageMessage

if TYPE_CHECKING:  # the matcher brings torch, which converting messages needs not
    from ..model.layout import MatchResult


def header_stamp_ns(header: Header) -> int:
    """A header's stamp in nanoseconds."""
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec

#: encoding -> (channels, bytes per channel, channel order handed to the matcher)
ENCODINGS: dict[str, tuple[int, int, ChannelOrder]] = {
    "rgb8": (3, 1, "rgb"),
    "bgr8": (3, 1, "bgr"),
    "rgba8": (4, 1, "rgb"),
    "bgra8": (4, 1, "bgr"),
    "mono8": (1, 1, "rgb"),
    "mono16": (1, 2, "rgb"),
}


class InputError(ValueError):
    """An input message the node cannot use. ``str(error)`` says why, with the offending values
    and the fix; ``reason`` is a short stable key to count rejections by: "encoding",
    "empty image", "image too large", "image layout" (Image messages); "camera_info size",
    "binning or roi", "focal length", "principal point", "not rectified", "left P[0,3]",
    "baseline", "swapped cameras" (CameraInfo pairs); "invalid input" when the raiser gives none."""

    def __init__(self, message: str, *, reason: str = "invalid input") -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class StereoGeometry:
    """What DisparityImage needs from the two camera infos."""

    focal_length: float  # right camera's fx (P_right[0,0]), pixels
    baseline: float  # metres, -P_right[0,3] / P_right[0,0]
    principal_point_offset: float  # cx_left - cx_right, pixels


def image_to_array(message: ImageMessage, *, max_pixels: int | None = None) -> tuple[np.ndarray, ChannelOrder]:
    """An Image as uint8 ``(H, W)`` or ``(H, W, 3)`` and its channel order ("rgb" or "bgr")."""
    if message.encoding not in ENCODINGS:
        raise InputError(f"unsupported encoding '{message.encoding}' (expected one of {', '.join(ENCODINGS)})",
                         reason="encoding")
    channels, depth, channel_order = ENCODINGS[message.encoding]
    height, width, step = message.height, message.width, message.step
    if height == 0 or width == 0:
        raise InputError(f"empty image ({width}x{height})", reason="empty image")
    if max_pixels is not None and height * width > max_pixels:
        raise InputError(f"image of {width}x{height} = {height * width} pixels exceeds the limit of {max_pixels}",
                         reason="image too large")
    if step < width * channels * depth:
        raise InputError(f"step {step} is smaller than width {width} x {channels * depth} bytes per pixel",
                         reason="image layout")
    if len(message.data) != step * height:
        raise InputError(f"data holds {len(message.data)} bytes, step x height = {step} x {height} = {step * height}",
                         reason="image layout")
    rows = np.frombuffer(message.data, dtype=np.uint8).reshape(height, step)[:, : width * channels * depth]
    pixels: np.ndarray
    if depth == 2:
        order = ">" if message.is_bigendian else "<"
        # 16-bit mono: keep the upper byte, the network sees 8-bit images.
        pixels = (rows.view(f"{order}u2") >> 8).astype(np.uint8).reshape(height, width)
    else:
        pixels = rows.reshape(height, width, channels) if channels > 1 else rows.reshape(height, width)
    if channels == 4:
        pixels = pixels[:, :, :3]
    return np.ascontiguousarray(pixels), channel_order


#: Largest ``|cy_left - cy_right|`` (pixels) still taken as one rectified row: absorbs the
#: rounding of calibration files; a larger offset misaligns the rows being matched.
ROW_TOLERANCE_PX = 0.01
#: Largest relative difference between the two cameras' fx (and fy) in a rectified pair.
FOCAL_TOLERANCE = 1e-4


def _size_check(side: str, info: CameraInfoMessage, image_size: tuple[int, int] | None) -> None:
    if image_size is not None and info.width > 0 and info.height > 0 and (info.width, info.height) != tuple(image_size):
        raise InputError(
            f"{side} camera_info is for {info.width}x{info.height} images but the images are "
            f"{image_size[0]}x{image_size[1]}; publish the camera_info that belongs to the rectified images being "
            f"matched (resizing or cropping an image changes its projection matrix)",
            reason="camera_info size",
        )
    if info.binning_x > 1 or info.binning_y > 1:
        raise InputError(
            f"{side} camera_info has binning_x = {info.binning_x}, binning_y = {info.binning_y}: binned images are not "
            f"supported; match full-resolution rectified images (binning 0 or 1)",
            reason="binning or roi",
        )
    roi = info.roi
    # CameraInfo: an all-zero roi means the full image; so does one covering the whole image.
    full_size = (info.width, info.height) if info.width > 0 and info.height > 0 else image_size
    covers_full_size = full_size is None or (roi.width, roi.height) == tuple(full_size)
    if (roi.width > 0 or roi.height > 0) and (roi.x_offset != 0 or roi.y_offset != 0 or not covers_full_size):
        raise InputError(
            f"{side} camera_info has roi x_offset = {roi.x_offset}, y_offset = {roi.y_offset}, width = {roi.width}, "
            f"height = {roi.height}, not the full image: region-of-interest images are not supported; match "
            f"full-frame rectified images (roi all zero)",
            reason="binning or roi",
        )


def stereo_geometry(left: CameraInfoMessage, right: CameraInfoMessage, *, image_size: tuple[int, int] | None = None
                    ) -> StereoGeometry:
    """Focal length, baseline and principal-point offset of a horizontally rectified pair, from
    the two projection matrices as image_geometry's StereoCameraModel reads them.

    ``image_size`` is ``(width, height)`` of the images being matched; when given, camera infos
    with a non-zero width/height must describe that size. Raises :class:`InputError` (its
    ``reason`` names the check) for: a size mismatch, binning or a partial roi, a non-positive
    or non-finite focal length, non-finite principal points, fx/fy or cy that differ between
    the cameras (not rectified), a left P[0,3] other than 0 (left is not the reference camera),
    a zero or non-finite baseline, and a negative baseline (left and right swapped).
    """
    for side, info in (("left", left), ("right", right)):
        _size_check(side, info, image_size)
    for side, info in (("left", left), ("right", right)):
        for name, value in (("P[0,0]", info.p[0]), ("P[1,1]", info.p[5])):
            if not (math.isfinite(float(value)) and float(value) > 0):
                raise InputError(f"{side} camera_info has focal length {name} = {value}; it must be positive (is the "
                                 f"camera calibrated?)", reason="focal length")
    left_cx, right_cx, left_cy, right_cy = (float(left.p[2]), float(right.p[2]), float(left.p[6]), float(right.p[6]))
    if not all(math.isfinite(value) for value in (left_cx, right_cx, left_cy, right_cy)):
        raise InputError(f"camera_info principal points must be finite, got (cx, cy) = ({left_cx}, {left_cy}) left, "
                         f"({right_cx}, {right_cy}) right", reason="principal point")
    for name, index in (("fx P[0,0]", 0), ("fy P[1,1]", 5)):
        if not math.isclose(float(left.p[index]), float(right.p[index]), rel_tol=FOCAL_TOLERANCE):
            raise InputError(f"left and right camera_info differ in {name}: {left.p[index]} vs {right.p[index]}; the "
                             f"pair is not rectified: publish the rectified images' camera_info (stereo calibration's "
                             f"P matrices)", reason="not rectified")
    if abs(left_cy - right_cy) > ROW_TOLERANCE_PX:
        raise InputError(f"left and right camera_info differ in cy P[1,2]: {left_cy} vs {right_cy} (more than "
                         f"{ROW_TOLERANCE_PX} px); the pair is not rectified: publish rectified images and their "
                         f"camera_info (stereo calibration's P matrices)", reason="not rectified")
    if float(left.p[3]) != 0.0:
        raise InputError(f"left camera_info has P[0,3] = {left.p[3]}; the left camera must be the reference with "
                         f"P[0,3] = 0 and the right one carry -fx * baseline: are the left and right topics swapped?",
                         reason="left P[0,3]")
    focal_length = float(right.p[0])
    baseline = -float(right.p[3]) / focal_length
    if not math.isfinite(baseline) or baseline == 0:
        raise InputError(
            f"right camera_info gives baseline -P[0,3]/P[0,0] = {baseline} (P[0,3] = {right.p[3]}); it must be "
            f"non-zero: publish the right camera's rectified projection matrix with P[0,3] = -fx * baseline",
            reason="baseline",
        )
    if baseline < 0:
        raise InputError(
            f"right camera_info gives a negative baseline -P[0,3]/P[0,0] = {baseline} m (P[0,3] = {right.p[3]}): the "
            f"'right' camera is left of the 'left' one; swap the left and right topics (images and camera_info)",
            reason="swapped cameras",
        )
    return StereoGeometry(focal_length, baseline, left_cx - right_cx)


def camera_info_warnings(left_info: CameraInfoMessage, *, frame_id: str) -> list[str]:
    """Problems that leave the geometry right but the output hard to use, as sentences naming
    the fix: an empty ``frame_id`` of the images (the disparity, depth and point cloud take the
    left image's header), and a left camera_info whose frame differs from the images' (the
    depth image and the camera_info beside it would disagree). The right camera_info is not
    compared: its frame may rightly be the right camera's optical frame."""
    warnings = []
    info_frame = left_info.header.frame_id
    if not frame_id:
        hint = f" (its camera_info says '{info_frame}')" if info_frame else ""
        warnings.append(f"the images have an empty frame_id{hint}: point clouds and depth will have no frame; set the "
                        f"camera driver's frame_id")
    elif info_frame and info_frame != frame_id:
        warnings.append(f"the left camera_info's frame_id '{info_frame}' differs from the left image's '{frame_id}': "
                        f"outputs use the image's; make the camera driver publish one frame for both")
    return warnings


def invalid_disparity(geometry: StereoGeometry) -> float:
    """The value of invalid pixels: below min_disparity (0) and below every adjusted valid value."""
    return min(0.0, -geometry.principal_point_offset) - 1.0


def disparity_array(message: DisparityImageMessage, *, principal_point_offset: float = 0.0) -> np.ndarray:
    """The raw disparities ``x_left - x_right`` (float32 ``(H, W)``, NaN where invalid) of a
    DisparityImage whose values are adjusted by ``principal_point_offset`` (``cx_l - cx_r``):
    the inverse of :func:`disparity_image`. Raw disparities are never negative and
    :func:`invalid_disparity` always is, so a negative raw value marks an invalid pixel."""
    image = np.frombuffer(bytes(message.image.data), dtype=np.float32).reshape(message.image.height,
                                                                               message.image.width)
    raw = image + np.float32(principal_point_offset)
    raw[raw < 0] = np.nan
    return raw


def depth(result: MatchResult, geometry: StereoGeometry, *, min_disparity: float) -> np.ndarray:
    """Depth in metres (``f * t / d'``), NaN where the disparity is invalid, not positive or
    below ``min_disparity`` px (farther than ``f * t / min_disparity``)."""
    adjusted = result.disparity - np.float32(geometry.principal_point_offset)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        metres = np.float32(geometry.focal_length * geometry.baseline) / adjusted
        invalid = ~np.isfinite(adjusted) | (adjusted <= 0) | (adjusted < min_disparity) | ~np.isfinite(metres)
    metres[invalid] = np.nan  # inf: d' underflowed
    return metres.astype(np.float32)


def as_rgb(image: np.ndarray, channel_order: ChannelOrder, name: str = "image") -> np.ndarray:
    """uint8 ``(H, W)`` mono (replicated), ``(H, W, 1)`` or ``(H, W, 3)`` in ``channel_order`` -> uint8 RGB
    ``(H, W, 3)``; the one colour conversion of the package. ValueError naming ``name`` otherwise."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        found = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{name} image must be a uint8 numpy array, got {found}")
    if channel_order not in ("rgb", "bgr"):
        raise ValueError(f"channel_order must be 'rgb' or 'bgr', got {channel_order!r}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"{name} image must be (H, W) or (H, W, 3), got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{name} image is empty: shape {image.shape}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, ::-1]) if channel_order == "bgr" else image
