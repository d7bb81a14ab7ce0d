"""sensor_msgs/Image, CameraInfo and stereo_msgs/DisparityImage <-> numpy and matcher results.

DisparityImage follows stereo_image_proc: ``image`` is 32FC1 aligned with the left image,
``f`` the right camera's focal length, ``t`` the baseline ``-P_right[0,3] / P_right[0,0]``,
values adjusted by the principal-point offset ``d' = d - (cx_left - cx_right)``, invalid
pixels below ``min_disparity`` (and below every valid value), header from the left image.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from ..matcher import MatchResult


def stamped_header(stamp_ns: int, frame_id: str = "camera") -> Header:
    """A header stamped ``stamp_ns`` nanoseconds (the inverse of :func:`header_stamp_ns`)."""
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return header


def header_stamp_ns(header: Header) -> int:
    """A header's stamp in nanoseconds."""
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec

#: encoding -> (channels, bytes per channel, channel order handed to the matcher)
ENCODINGS = {
    "rgb8": (3, 1, "rgb"),
    "bgr8": (3, 1, "bgr"),
    "rgba8": (4, 1, "rgb"),
    "bgra8": (4, 1, "bgr"),
    "mono8": (1, 1, "rgb"),
    "mono16": (1, 2, "rgb"),
}


class InputError(ValueError):
    """An input message the node cannot use; the message says why."""


@dataclass(frozen=True)
class StereoGeometry:
    """What DisparityImage needs from the two camera infos."""

    focal_length: float  # right camera's fx (P_right[0,0]), pixels
    baseline: float  # metres, -P_right[0,3] / P_right[0,0]
    principal_point_offset: float  # cx_left - cx_right, pixels


def image_to_array(message: Image, *, max_pixels: int | None = None) -> tuple[np.ndarray, str]:
    """An Image as uint8 ``(H, W)`` or ``(H, W, 3)`` and its channel order ("rgb" or "bgr")."""
    if message.encoding not in ENCODINGS:
        raise InputError(f"unsupported encoding '{message.encoding}' (expected one of {', '.join(ENCODINGS)})")
    channels, depth, channel_order = ENCODINGS[message.encoding]
    height, width, step = message.height, message.width, message.step
    if height == 0 or width == 0:
        raise InputError(f"empty image ({width}x{height})")
    if max_pixels is not None and height * width > max_pixels:
        raise InputError(f"image of {width}x{height} = {height * width} pixels exceeds the limit of {max_pixels}")
    if step < width * channels * depth:
        raise InputError(f"step {step} is smaller than width {width} x {channels * depth} bytes per pixel")
    if len(message.data) != step * height:
        raise InputError(f"data holds {len(message.data)} bytes, step x height = {step} x {height} = {step * height}")
    rows = np.frombuffer(message.data, dtype=np.uint8).reshape(height, step)[:, : width * channels * depth]
    if depth == 2:
        order = ">" if message.is_bigendian else "<"
        # 16-bit mono: keep the upper byte, the network sees 8-bit images.
        pixels = (rows.view(f"{order}u2") >> 8).astype(np.uint8).reshape(height, width)
    else:
        pixels = rows.reshape(height, width, channels) if channels > 1 else rows.reshape(height, width)
    if channels == 4:
        pixels = pixels[:, :, :3]
    return np.ascontiguousarray(pixels), channel_order


def array_to_image(array: np.ndarray, *, encoding: str, header: Header) -> Image:
    """The inverse of :func:`image_to_array` for uint8 encodings, and mono16 / 32FC1 arrays."""
    data = np.ascontiguousarray(array)
    message = Image(header=header, height=data.shape[0], width=data.shape[1], encoding=encoding)
    message.is_bigendian = data.dtype.byteorder == ">" or (data.dtype.byteorder == "=" and sys.byteorder == "big")
    message.step = data.shape[1] * (data.shape[2] if data.ndim == 3 else 1) * data.dtype.itemsize
    message.data = data.tobytes()
    return message


def float_image(array: np.ndarray, header: Header) -> Image:
    """A float32 ``(H, W)`` array as a 32FC1 Image in this machine's byte order."""
    return array_to_image(np.asarray(array, dtype=np.float32), encoding="32FC1", header=header)


def stereo_camera_infos(
    *,
    width: int,
    height: int,
    focal_length: float,
    baseline: float,
    left_cx: float | None = None,
    right_cx: float | None = None,
    header: Header | None = None,
) -> tuple[CameraInfo, CameraInfo]:
    """CameraInfos of an ideal rectified pair: no distortion, identity R, the right camera's
    ``P[0,3] = -focal_length * baseline`` (principal points default to the image centre)."""
    centre_x, centre_y = (width - 1) / 2, (height - 1) / 2
    infos = []
    for cx, tx in ((left_cx, 0.0), (right_cx, -focal_length * baseline)):
        cx = centre_x if cx is None else cx
        info = CameraInfo(header=header or Header(), width=width, height=height, distortion_model="plumb_bob")
        info.d = [0.0] * 5
        info.k = [focal_length, 0.0, cx, 0.0, focal_length, centre_y, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [focal_length, 0.0, cx, tx, 0.0, focal_length, centre_y, 0.0, 0.0, 0.0, 1.0, 0.0]
        infos.append(info)
    return infos[0], infos[1]


def stereo_geometry(left: CameraInfo, right: CameraInfo) -> StereoGeometry:
    """Focal length, baseline and principal-point offset from the two projection matrices."""
    focal_length = float(right.p[0])
    if not math.isfinite(focal_length) or focal_length <= 0:
        raise InputError(f"right camera_info has focal length P[0,0] = {focal_length}; it must be positive")
    baseline = -float(right.p[3]) / focal_length
    if not math.isfinite(baseline) or baseline == 0:
        raise InputError(
            f"right camera_info gives baseline -P[0,3]/P[0,0] = {baseline} (P[0,3] = {right.p[3]}); it must be non-zero"
        )
    left_cx, right_cx = float(left.p[2]), float(right.p[2])
    if not (math.isfinite(left_cx) and math.isfinite(right_cx)):
        raise InputError(f"camera_info principal points must be finite, got cx = {left_cx}, {right_cx}")
    if not (math.isfinite(float(left.p[0])) and float(left.p[0]) > 0):
        raise InputError(f"left camera_info has focal length P[0,0] = {left.p[0]}; it must be positive")
    return StereoGeometry(focal_length, baseline, left_cx - right_cx)


def invalid_disparity(geometry: StereoGeometry) -> float:
    """The value of invalid pixels: below min_disparity (0) and below every adjusted valid value."""
    return min(0.0, -geometry.principal_point_offset) - 1.0


def disparity_image(
    disparity: np.ndarray, geometry: StereoGeometry, header: Header, *, max_disparity: float, delta_d: float
) -> DisparityImage:
    """A disparity map (pixels, non-finite = invalid) as stereo_image_proc's DisparityImage."""
    adjusted = disparity - np.float32(geometry.principal_point_offset)
    adjusted[~np.isfinite(disparity)] = invalid_disparity(geometry)
    message = DisparityImage(header=header, image=float_image(adjusted, header))
    message.f = geometry.focal_length
    message.t = geometry.baseline
    message.min_disparity = 0.0
    message.max_disparity = float(max_disparity)
    message.delta_d = float(delta_d)
    message.valid_window.x_offset = 0
    message.valid_window.y_offset = 0
    message.valid_window.width = adjusted.shape[1]
    message.valid_window.height = adjusted.shape[0]
    return message


def disparity_array(message: DisparityImage, *, principal_point_offset: float = 0.0) -> np.ndarray:
    """The raw disparities ``x_left - x_right`` (float32 ``(H, W)``, NaN where invalid) of a
    DisparityImage whose values are adjusted by ``principal_point_offset`` (``cx_l - cx_r``):
    the inverse of :func:`disparity_image`. Raw disparities are never negative and
    :func:`invalid_disparity` always is, so a negative raw value marks an invalid pixel."""
    image = np.frombuffer(bytes(message.image.data), dtype=np.float32).reshape(message.image.height,
                                                                               message.image.width)
    raw = image + np.float32(principal_point_offset)
    raw[raw < 0] = np.nan
    return raw


def disparity_message(result: MatchResult, geometry: StereoGeometry, header: Header) -> DisparityImage:
    """A stage result as DisparityImage: ``max_disparity`` is the largest bin the stage
    evaluated (its bins sit at 0, delta_d, ...), ``delta_d`` the bin spacing."""
    return disparity_image(result.disparity, geometry, header, max_disparity=result.max_disparity - result.bin_spacing,
                           delta_d=result.bin_spacing)


def confidence(result: MatchResult) -> np.ndarray:
    """``1 - entropy / log(number of bins)``: 1 = one bin certain, 0 = uniform over all bins."""
    num_bins = max(2.0, result.max_disparity / result.bin_spacing)
    return np.clip(1.0 - result.entropy / math.log(num_bins), 0.0, 1.0).astype(np.float32)


def depth(result: MatchResult, geometry: StereoGeometry) -> np.ndarray:
    """Depth in metres (``f * t / d'``), NaN where the disparity is invalid or not positive."""
    adjusted = result.disparity - np.float32(geometry.principal_point_offset)
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.float32(geometry.focal_length * geometry.baseline) / adjusted
    metres[~np.isfinite(adjusted) | (adjusted <= 0)] = np.nan
    return metres.astype(np.float32)
