"""What ``hsm_view`` shows a Foxglove client, without ROS: each of hsm_node's outputs converted
from its ROS message (rclpy's classes or rosbags' alike) to the Foxglove message its panels draw
(:data:`VIEWS`). The bridge that subscribes and serves is the ROS edge's, :mod:`hsm_ros.ros.viewer`."""

from .views import VIEWS, View, diagnostics_record, disparity_jpeg, disparity_picture, point_cloud, raw_image

__all__ = ["VIEWS", "View", "diagnostics_record", "disparity_jpeg", "disparity_picture", "point_cloud", "raw_image"]
