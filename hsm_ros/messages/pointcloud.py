"""Disparity -> sensor_msgs/PointCloud2 as stereo_image_proc's point_cloud_node builds it, and back,
on any message implementation (the layout here; :meth:`~hsm_ros.messages.factory.MessageFactory.point_cloud`
builds the message with rclpy's or rosbags' classes).

The 3D maths is image_geometry's StereoCameraModel: the 4x4 reprojection matrix ``Q`` from the
left and right projection matrices, ``[X Y Z W] = Q [u v d 1]`` for the left pixel ``(u, v)``
with raw disparity ``d = x_left - x_right``, the point ``(X, Y, Z) / W`` in metres in the left
optical frame (x right, y down, z forward), so ``Z = fx * baseline / (d - (cx_left - cx_right))``.

The cloud has point_cloud_node's layout: organised ``height x width`` like the left image,
little-endian float32 fields ``x, y, z`` and, with colour, ``rgb`` holding ``0x00RRGGBB``;
``is_dense`` False; invalid points have NaN x, y, z (and still their colour).

point_cloud_node applies that ``Q`` to the values of a DisparityImage, which are pre-adjusted by
``cx_left - cx_right`` (DisparityImage.msg), so where the principal points differ it counts the
offset twice (image_pipeline pull request 349). :func:`point_cloud_layout` takes the raw disparities
and so gives the points the two projection matrices define.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .convert import stereo_geometry
from .fields import CameraInfoMessage, PointCloud2Message

_FLOAT32_SIZE = 4
#: sensor_msgs/PointField's FLOAT32 datatype.
POINT_FIELD_FLOAT32 = 7


def _layout(*, colour: bool, avoid_padding: bool) -> tuple[dict[str, int], int]:
    """Field offsets and point step as point_cloud_node's ``use_color`` and
    ``avoid_point_cloud_padding`` choose them: x, y, z at 0, 4, 8; padded, xyz take 16 bytes
    and rgb another 16 (PointCloud2Modifier's "xyz", "rgb"), unpadded 12 and 4."""
    offsets = {"x": 0, "y": 4, "z": 8}
    xyz_step, rgb_step = (12, 4) if avoid_padding else (16, 16)
    if not colour:
        return offsets, xyz_step
    return offsets | {"rgb": xyz_step}, xyz_step + rgb_step


def reprojection_matrix(left_info: CameraInfoMessage, right_info: CameraInfoMessage) -> np.ndarray:
    """image_geometry's 4x4 float64 ``Q`` (StereoCameraModel::updateQ): ``[X Y Z W]^T = Q [u v d 1]^T``
    for a left pixel ``(u, v)`` and raw disparity ``d = x_left - x_right`` in pixels; the point
    ``(X, Y, Z) / W`` is in metres in the left optical frame. Unlike OpenCV's stereoRectify Q it
    keeps fx and fy apart (a scalar multiple of it where they are equal). The principal-point
    offset ``cx_left - cx_right`` sits in ``Q[3, 3]``. Raises :class:`~hsm_ros.messages.InputError`
    for camera infos :func:`~hsm_ros.messages.stereo_geometry` rejects."""
    stereo_geometry(left_info, right_info)
    fx, fy, cx, cy = (float(left_info.p[index]) for index in (0, 5, 2, 6))
    tx = float(right_info.p[3]) / float(right_info.p[0])  # -baseline
    q = np.zeros((4, 4))
    q[0, 0] = fy * tx
    q[0, 3] = -fy * cx * tx
    q[1, 1] = fx * tx
    q[1, 3] = -fx * cy * tx
    q[2, 3] = fx * fy * tx
    q[3, 2] = -fy
    q[3, 3] = fy * (cx - float(right_info.p[2]))
    return q


def _packed_rgb(colour: np.ndarray) -> np.ndarray:
    """uint8 RGB ``(H, W, 3)`` or mono ``(H, W)`` as little-endian uint32 ``0x00RRGGBB``."""
    rgb = np.repeat(colour[:, :, None], 3, axis=2) if colour.ndim == 2 else colour
    # Bytes b, g, r, 0 read as a little-endian uint32 are 0x00RRGGBB.
    bgr0 = np.zeros(colour.shape[:2] + (4,), np.uint8)
    bgr0[:, :, :3] = rgb[:, :, ::-1]
    return bgr0.view("<u4")[:, :, 0]


@dataclass(frozen=True)
class CloudLayout:
    """A PointCloud2's content: organised ``height x width``, little-endian float32 fields at
    ``offsets`` (name -> byte offset, ``x, y, z`` then ``rgb``), ``point_step`` bytes a point, and
    the ``data``."""

    height: int
    width: int
    offsets: dict[str, int]
    point_step: int
    data: bytes


def point_cloud_layout(
    disparity: np.ndarray,
    left_info: CameraInfoMessage,
    right_info: CameraInfoMessage,
    *,
    colour: np.ndarray | None,
    avoid_padding: bool = False,
    min_disparity: float = 0.0,
) -> CloudLayout:
    """The organised cloud of ``disparity`` as point_cloud_node would publish it.

    ``disparity``: float32 ``(H, W)`` raw disparities ``x_left - x_right`` in pixels at the left
    image's resolution (not pre-adjusted by the principal-point offset), non-finite = invalid.
    ``left_info``, ``right_info``: the pair's CameraInfos (any implementation).
    ``colour``: the left image, uint8 RGB ``(H, W, 3)`` or mono ``(H, W)`` (mono is replicated to
    r = g = b), or None for an xyz-only cloud, as point_cloud_node's ``use_color: false`` gives
    (rather than a made-up colour). ``avoid_padding``: point_cloud_node's
    ``avoid_point_cloud_padding`` (16-byte instead of 32-byte points with colour, 12 instead of 16
    without). ``min_disparity``: the range limit, px.

    A point is invalid (NaN x, y, z) where the disparity is non-finite or ``d - (cx_left -
    cx_right) <= 0`` (at or beyond infinity), where ``d - (cx_left - cx_right) < min_disparity``
    (farther than ``f * baseline / min_disparity``), or where its coordinates overflow float32.
    point_cloud_node instead drops the points OpenCV's missing-value rule sets to MISSING_Z (every
    pixel holding the map's smallest value) or to infinite z, and keeps points behind the camera;
    the explicit rule keeps the farthest points of a map without invalid pixels and drops the
    impossible ones.
    Raises :class:`~hsm_ros.messages.InputError` for camera infos that do not fit the pair or
    the disparity's size, ``ValueError`` for arrays of the wrong type or shape.
    """
    _check_arrays(disparity, colour)
    height, width = disparity.shape
    stereo_geometry(left_info, right_info, image_size=(width, height))
    offsets, point_step = _layout(colour=colour is not None, avoid_padding=avoid_padding)
    words = np.zeros((height, width, point_step // _FLOAT32_SIZE), "<f4")
    words[:, :, :3] = _points(disparity, reprojection_matrix(left_info, right_info), min_disparity=min_disparity)
    if colour is not None:
        words.view("<u4")[:, :, offsets["rgb"] // _FLOAT32_SIZE] = _packed_rgb(colour)
    return CloudLayout(height=height, width=width, offsets=offsets, point_step=point_step, data=words.tobytes())


def _check_arrays(disparity: np.ndarray, colour: np.ndarray | None) -> None:
    """ValueError unless ``disparity`` is float32 ``(H, W)`` and ``colour`` None or uint8
    ``(H, W)`` or ``(H, W, 3)`` of the same size."""
    if disparity.dtype != np.float32 or disparity.ndim != 2:
        raise ValueError(f"disparity must be float32 (H, W), got {disparity.dtype} {disparity.shape}")
    height, width = disparity.shape
    if colour is not None and (colour.dtype != np.uint8 or colour.shape not in ((height, width), (height, width, 3))):
        raise ValueError(f"colour must be uint8 ({height}, {width}) or ({height}, {width}, 3) like the disparity, "
                         f"got {colour.dtype} {colour.shape}")


def _points(disparity: np.ndarray, q: np.ndarray, *, min_disparity: float) -> np.ndarray:
    """float32 ``(H, W, 3)`` x, y, z of every pixel of the raw ``disparity`` through the
    reprojection matrix ``q``, NaN where :func:`point_cloud_layout` calls the point invalid."""
    height, width = disparity.shape
    xyz = np.empty((height, width, 3), "<f4")
    x, y, z = (xyz[:, :, index] for index in range(3))
    # image_geometry's projectDisparityTo3d with Q's non-zero entries, in float64 like OpenCV.
    w = q[3, 2] * disparity.astype(np.float64) + q[3, 3]
    adjusted = w / q[3, 2]  # d - (cx_left - cx_right); NaN or inf where d is
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        valid = np.isfinite(adjusted) & (adjusted > 0) & (adjusted >= min_disparity)
        inverse_w = np.where(valid, 1.0 / w, np.nan)  # NaN: invalid
        x[...] = (q[0, 0] * np.arange(width, dtype=np.float64)[None, :] + q[0, 3]) * inverse_w
        y[...] = (q[1, 1] * np.arange(height, dtype=np.float64)[:, None] + q[1, 3]) * inverse_w
        z[...] = q[2, 3] * inverse_w
    xyz[np.isinf(xyz).any(axis=2)] = np.nan  # beyond float32's range
    return xyz


def point_cloud_array(cloud: PointCloud2Message) -> tuple[np.ndarray, np.ndarray | None]:
    """The inverse of :func:`point_cloud_layout` (a PointCloud2 of any implementation): float32 ``(H, W, 3)`` x, y, z (NaN where invalid) and
    uint8 ``(H, W, 3)`` RGB decoded from ``rgb`` (None without that field). Reads any organised
    cloud with float32 x, y, z (and rgb) fields at any offsets, step and byte order."""
    fields = {field.name: field for field in cloud.fields}
    for name in ("x", "y", "z", "rgb"):
        field = fields.get(name)
        if field is None and name != "rgb":
            raise ValueError(f"cloud has no '{name}' field (fields: {', '.join(fields) or 'none'})")
        if field is not None and (field.datatype != POINT_FIELD_FLOAT32 or field.count != 1):
            raise ValueError(f"field '{name}' must be one FLOAT32 ({POINT_FIELD_FLOAT32}), got datatype "
                             f"{field.datatype} x {field.count}")
    height, width, point_step, row_step = cloud.height, cloud.width, cloud.point_step, cloud.row_step
    if row_step < width * point_step or len(cloud.data) != row_step * height:
        raise ValueError(f"cloud of {width}x{height} points with point_step {point_step}, row_step {row_step} "
                         f"cannot hold {len(cloud.data)} bytes")
    points = np.frombuffer(bytes(cloud.data), np.uint8).reshape(height, row_step)[:, : width * point_step]
    points = points.reshape(height, width, point_step)
    order = ">" if cloud.is_bigendian else "<"

    def field_values(name: str, dtype: str) -> np.ndarray:
        offset = fields[name].offset
        return np.ascontiguousarray(points[:, :, offset: offset + _FLOAT32_SIZE]).view(order + dtype)[:, :, 0]

    xyz = np.stack([field_values(name, "f4") for name in ("x", "y", "z")], axis=2).astype(np.float32)
    if "rgb" not in fields:
        return xyz, None
    packed = field_values("rgb", "u4")
    rgb = np.stack([(packed >> shift) & 0xFF for shift in (16, 8, 0)], axis=2).astype(np.uint8)
    return xyz, rgb
