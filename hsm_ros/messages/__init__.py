"""ROS 2 messages without a ROS installation: numpy <-> sensor_msgs / stereo_msgs messages (on rclpy's
classes or rosbags' alike: same field names), rosbags' Jazzy typestore, rosbag2 MCAP bags, and
left and right images paired by stamp (:mod:`.pairing`, the one pairing the node and the
offline tools share).

The offline layers (datasets, evaluation, tools that write bags) use this package; the ROS edge
(:mod:`hsm_ros.ros`) binds the same conversion to rclpy's classes in :mod:`hsm_ros.ros.convert`.
"""

from .bagfile import BagError, BagMessage, BagReader, BagWriter, bag_files
from .compressed import compress, decode_compressed, decode_image
from .convert import (
    ENCODINGS,
    FOCAL_TOLERANCE,
    ROW_TOLERANCE_PX,
    InputError,
    StereoGeometry,
    as_rgb,
    camera_info_warnings,
    depth,
    disparity_array,
    header_stamp_ns,
    image_to_array,
    invalid_disparity,
    stereo_geometry,
)
from .factory import BUILT_TYPES, MessageFactory
from .pairing import SIDES, GivenUp, InputPair, PairingSettings, Side, StereoPairing, StereoSynchronizer
from .pointcloud import CloudLayout, point_cloud_array, point_cloud_layout, reprojection_matrix
from .typestore import MessageTypeError, deserialize, message_type, msgtype_of, rosbags_messages, serialize, typestore

__all__ = [
    "BUILT_TYPES", "ENCODINGS", "FOCAL_TOLERANCE", "ROW_TOLERANCE_PX", "BagError", "BagMessage", "BagReader",
    "BagWriter", "CloudLayout", "GivenUp", "InputError", "InputPair", "MessageFactory", "MessageTypeError",
    "PairingSettings", "SIDES", "Side", "StereoGeometry", "StereoPairing", "StereoSynchronizer", "as_rgb", "bag_files",
    "camera_info_warnings", "compress", "decode_compressed", "decode_image", "depth", "deserialize",
    "disparity_array", "header_stamp_ns", "image_to_array", "invalid_disparity", "message_type", "msgtype_of",
    "point_cloud_array", "point_cloud_layout", "reprojection_matrix", "rosbags_messages", "serialize",
    "stereo_geometry", "typestore",
]
