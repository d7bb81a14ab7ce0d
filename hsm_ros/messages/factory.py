"""numpy and matcher results -> sensor_msgs / stereo_msgs messages, for one ROS 2 Python message
implementation at a time: rclpy's generated classes (the ROS edge, :mod:`hsm_ros.ros.convert`) or
rosbags' typestore classes (bags, offline: :func:`hsm_ros.messages.typestore.rosbags_messages`).

The messages are the inverses of :mod:`hsm_ros.messages.convert`'s readers; DisparityImage follows
stereo_image_proc (see there).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .compressed import compress
from .convert import StereoGeometry, invalid_disparity
from .pointcloud import POINT_FIELD_FLOAT32, point_cloud_layout

if TYPE_CHECKING:  # the matcher brings torch, which building messages needs not
    from ..model.layout import MatchResult
    from ..regions import Region

#: The message types a factory builds (``package/msg/Name``).
BUILT_TYPES = ("builtin_interfaces/msg/Time", "std_msgs/msg/Header", "sensor_msgs/msg/Image",
               "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/RegionOfInterest",
               "stereo_msgs/msg/DisparityImage", "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/PointField",
               "geometry_msgs/msg/Point32", "geometry_msgs/msg/Polygon", "geometry_msgs/msg/PolygonStamped")


class MessageFactory:
    """Builds messages with the classes in ``types`` (``package/msg/Name`` -> class, every name of
    :data:`BUILT_TYPES`). Every field is set by keyword, which both implementations take (rosbags'
    classes have no defaults); fixed and float arrays are float64 numpy arrays; a uint8[] field gets
    ``byte_array(flat uint8 array)``, since rclpy stores array('B') (converting numpy to it goes element
    by element) and rosbags numpy. A missing type is a KeyError naming it."""

    def __init__(self, *, types: Mapping[str, type], byte_array: Callable[[np.ndarray], Any]) -> None:
        missing = [name for name in BUILT_TYPES if name not in types]
        if missing:
            raise KeyError(f"a MessageFactory needs the classes of {', '.join(missing)}")
        self.types = dict(types)
        self.byte_array = byte_array

    def header(self, stamp_ns: int, frame_id: str = "camera") -> Any:
        """A header stamped ``stamp_ns`` nanoseconds (the inverse of
        :func:`~hsm_ros.messages.convert.header_stamp_ns`)."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def image(self, pixels: np.ndarray, *, encoding: str, header: Any) -> Any:
        """The inverse of :func:`~hsm_ros.messages.convert.image_to_array` for uint8 encodings, and
        mono16 / 32FC1 arrays (in this machine's byte order)."""
        data = np.ascontiguousarray(pixels)
        step = data.shape[1] * (data.shape[2] if data.ndim == 3 else 1) * data.dtype.itemsize
        big_endian = data.dtype.byteorder == ">" or (data.dtype.byteorder == "=" and sys.byteorder == "big")
        return self.types["sensor_msgs/msg/Image"](
            header=header, height=data.shape[0], width=data.shape[1], encoding=encoding, is_bigendian=int(big_endian),
            step=step, data=self.byte_array(data.reshape(-1).view(np.uint8)))

    def float_image(self, array: np.ndarray, header: Any) -> Any:
        """A float32 ``(H, W)`` array as a 32FC1 Image in this machine's byte order."""
        return self.image(np.asarray(array, dtype=np.float32), encoding="32FC1", header=header)

    def compressed_image(self, array: np.ndarray, *, encoding: str, header: Any, format: str = "jpeg",
                         jpeg_quality: int = 95) -> Any:
        """The CompressedImage image_transport's ``compressed`` plugin publishes for an Image of
        ``encoding`` (see :func:`~hsm_ros.messages.compressed.compress` for the arguments)."""
        format_string, data = compress(array, encoding=encoding, format=format, jpeg_quality=jpeg_quality)
        return self.types["sensor_msgs/msg/CompressedImage"](header=header, format=format_string,
                                                             data=self.byte_array(data))

    def region_of_interest(self, *, width: int = 0, height: int = 0) -> Any:
        """A RegionOfInterest at the origin (all zero: the full image)."""
        return self.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=height, width=width,
                                                              do_rectify=False)

    def region_list(self, regions: Sequence[Region], header: Any) -> Any:
        """Regions of interest as hsm_node's ``regions`` topic takes them: a PolygonStamped whose
        points are each box's corners in pairs, the first's ``z`` its ``max_disparity`` (0: none);
        the inverse of :func:`~hsm_ros.messages.regions.regions_from_polygon`."""
        point = self.types["geometry_msgs/msg/Point32"]
        points = []
        for region in regions:
            points += [point(x=float(region.x), y=float(region.y), z=float(region.max_disparity or 0.0)),
                       point(x=float(region.x + region.width), y=float(region.y + region.height), z=0.0)]
        return self.types["geometry_msgs/msg/PolygonStamped"](
            header=header, polygon=self.types["geometry_msgs/msg/Polygon"](points=points))

    def stereo_camera_infos(self, *, width: int, height: int, focal_length: float, baseline: float,
                            left_cx: float | None = None, right_cx: float | None = None,
                            header: Any = None) -> tuple[Any, Any]:
        """CameraInfos of an ideal rectified pair: no distortion, identity R, the right camera's
        ``P[0,3] = -focal_length * baseline`` (principal points default to the image centre; the
        header to an unstamped one without a frame)."""
        centre_x, centre_y = (width - 1) / 2, (height - 1) / 2
        infos = []
        for cx, tx in ((left_cx, 0.0), (right_cx, -focal_length * baseline)):
            cx = centre_x if cx is None else cx
            infos.append(self.types["sensor_msgs/msg/CameraInfo"](
                header=self.header(0, "") if header is None else header, height=height, width=width,
                distortion_model="plumb_bob", d=np.zeros(5),
                k=np.array([focal_length, 0.0, cx, 0.0, focal_length, centre_y, 0.0, 0.0, 1.0]),
                r=np.eye(3).reshape(-1),
                p=np.array([focal_length, 0.0, cx, tx, 0.0, focal_length, centre_y, 0.0, 0.0, 0.0, 1.0, 0.0]),
                binning_x=0, binning_y=0, roi=self.region_of_interest()))
        return infos[0], infos[1]

    def disparity_image(self, disparity: np.ndarray, geometry: StereoGeometry, header: Any, *, max_disparity: float,
                        delta_d: float) -> Any:
        """A disparity map (pixels, non-finite = invalid) as stereo_image_proc's DisparityImage."""
        adjusted = disparity - np.float32(geometry.principal_point_offset)
        adjusted[~np.isfinite(disparity)] = invalid_disparity(geometry)
        return self.types["stereo_msgs/msg/DisparityImage"](
            header=header, image=self.float_image(adjusted, header), f=float(geometry.focal_length),
            t=float(geometry.baseline), valid_window=self.region_of_interest(width=adjusted.shape[1],
                                                                             height=adjusted.shape[0]),
            min_disparity=0.0, max_disparity=float(max_disparity), delta_d=float(delta_d))

    def disparity_message(self, result: MatchResult, geometry: StereoGeometry, header: Any) -> Any:
        """A stage result as DisparityImage: ``max_disparity`` is the largest bin the stage
        evaluated (its bins sit at 0, ``result.bin_spacing``, ...); ``delta_d`` is the resolution of
        the published values, float32's spacing at ``max_disparity`` (about 1e-5 px at 128 px)."""
        max_disparity = result.max_disparity - result.bin_spacing
        # The regression is an expectation over the bins, continuous rather than a pick of one bin,
        # so the values are as fine as float32 makes them. As stereo_image_proc publishes 1/16 px
        # for its 1/16-px SGBM output, delta_d is that output resolution, taken at the top of the
        # range where float32 is coarsest; the bin spacing stays on the MatchResult.
        return self.disparity_image(result.disparity, geometry, header, max_disparity=max_disparity,
                                    delta_d=float(np.spacing(np.float32(max_disparity))))

    def point_cloud(self, disparity: np.ndarray, left_info: Any, right_info: Any, *, colour: np.ndarray | None,
                    header: Any, avoid_padding: bool = False, min_disparity: float = 0.0) -> Any:
        """An organised PointCloud2 of ``disparity`` as point_cloud_node would publish it, with
        ``header`` (the left image's: left optical frame); the arguments and the invalid points
        are :func:`~hsm_ros.messages.pointcloud.point_cloud_layout`'s."""
        layout = point_cloud_layout(disparity, left_info, right_info, colour=colour, avoid_padding=avoid_padding,
                                    min_disparity=min_disparity)
        fields = [self.types["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=POINT_FIELD_FLOAT32,
                                                            count=1) for name, offset in layout.offsets.items()]
        return self.types["sensor_msgs/msg/PointCloud2"](
            header=header, height=layout.height, width=layout.width, fields=fields, is_bigendian=False,
            point_step=layout.point_step, row_step=layout.point_step * layout.width,
            data=self.byte_array(np.frombuffer(layout.data, np.uint8)), is_dense=False)
