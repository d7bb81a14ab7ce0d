"""Message builders at the ROS edge: :mod:`hsm_ros.messages`' builders bound to rclpy's classes
(what the node, its client and the benchmarks publish). The readers work on any message
implementation and live in :mod:`hsm_ros.messages` (see :mod:`hsm_ros.messages.convert` for the
DisparityImage semantics).
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point32, Polygon, PolygonStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from ..messages.factory import MessageFactory


def _byte_array(data: np.ndarray) -> array.array:
    """A flat uint8 array as rclpy's uint8[] storage, in one copy (numpy would go element by element)."""
    buffer = array.array("B")
    buffer.frombytes(data.data)
    return buffer


#: Builds rclpy messages.
RCLPY_MESSAGES = MessageFactory(types={
    "builtin_interfaces/msg/Time": Time, "std_msgs/msg/Header": Header, "sensor_msgs/msg/Image": Image,
    "sensor_msgs/msg/CompressedImage": CompressedImage, "sensor_msgs/msg/CameraInfo": CameraInfo,
    "sensor_msgs/msg/RegionOfInterest": RegionOfInterest, "stereo_msgs/msg/DisparityImage": DisparityImage,
    "sensor_msgs/msg/PointCloud2": PointCloud2, "sensor_msgs/msg/PointField": PointField,
    "geometry_msgs/msg/Point32": Point32, "geometry_msgs/msg/Polygon": Polygon,
    "geometry_msgs/msg/PolygonStamped": PolygonStamped,
}, byte_array=_byte_array)

stamped_header = RCLPY_MESSAGES.header
array_to_image = RCLPY_MESSAGES.image
float_image = RCLPY_MESSAGES.float_image
stereo_camera_infos = RCLPY_MESSAGES.stereo_camera_infos
disparity_image = RCLPY_MESSAGES.disparity_image
disparity_message = RCLPY_MESSAGES.disparity_message
encode_compressed = RCLPY_MESSAGES.compressed_image
point_cloud = RCLPY_MESSAGES.point_cloud
region_list = RCLPY_MESSAGES.region_list

__all__ = [
    "RCLPY_MESSAGES", "array_to_image", "disparity_image", "disparity_message", "encode_compressed", "float_image",
    "point_cloud", "region_list", "stereo_camera_infos", "stamped_header",
]
