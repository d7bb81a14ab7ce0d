"""The fields the readers use of each message, as Protocols: rclpy's generated classes and
rosbags' typestore classes both have them (same names), so one reader serves both without
naming either. Read-only properties: a reader never writes a message it is given."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol


class Stamp(Protocol):
    """builtin_interfaces/Time."""

    @property
    def sec(self) -> int: ...

    @property
    def nanosec(self) -> int: ...


class Header(Protocol):
    """std_msgs/Header."""

    @property
    def stamp(self) -> Stamp: ...

    @property
    def frame_id(self) -> str: ...


class Stamped(Protocol):
    """Any message with a header."""

    @property
    def header(self) -> Header: ...


class ImageMessage(Stamped, Protocol):
    """sensor_msgs/Image."""

    @property
    def height(self) -> int: ...

    @property
    def width(self) -> int: ...

    @property
    def encoding(self) -> str: ...

    @property
    def is_bigendian(self) -> int: ...

    @property
    def step(self) -> int: ...

    @property
    def data(self) -> Any: ...  # rclpy: array('B'); rosbags: a uint8 numpy array; both buffers


class CompressedImageMessage(Stamped, Protocol):
    """sensor_msgs/CompressedImage."""

    @property
    def format(self) -> str: ...

    @property
    def data(self) -> Any: ...  # a buffer, as ImageMessage.data


class RegionOfInterestMessage(Protocol):
    """sensor_msgs/RegionOfInterest."""

    @property
    def x_offset(self) -> int: ...

    @property
    def y_offset(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def width(self) -> int: ...


class CameraInfoMessage(Stamped, Protocol):
    """sensor_msgs/CameraInfo (the fields the geometry, the checks and the point cloud read)."""

    @property
    def height(self) -> int: ...

    @property
    def width(self) -> int: ...

    @property
    def p(self) -> Sequence[float]: ...

    @property
    def binning_x(self) -> int: ...

    @property
    def binning_y(self) -> int: ...

    @property
    def roi(self) -> RegionOfInterestMessage: ...


class DisparityImageMessage(Stamped, Protocol):
    """stereo_msgs/DisparityImage."""

    @property
    def image(self) -> ImageMessage: ...


class Point32Message(Protocol):
    """geometry_msgs/Point32."""

    @property
    def x(self) -> float: ...

    @property
    def y(self) -> float: ...

    @property
    def z(self) -> float: ...


class PolygonMessage(Protocol):
    """geometry_msgs/Polygon."""

    @property
    def points(self) -> Sequence[Point32Message]: ...


class PolygonStampedMessage(Stamped, Protocol):
    """geometry_msgs/PolygonStamped."""

    @property
    def polygon(self) -> PolygonMessage: ...


class PointFieldMessage(Protocol):
    """sensor_msgs/PointField."""

    @property
    def name(self) -> str: ...

    @property
    def offset(self) -> int: ...

    @property
    def datatype(self) -> int: ...

    @property
    def count(self) -> int: ...


class PointCloud2Message(Stamped, Protocol):
    """sensor_msgs/PointCloud2."""

    @property
    def height(self) -> int: ...

    @property
    def width(self) -> int: ...

    @property
    def fields(self) -> Sequence[PointFieldMessage]: ...

    @property
    def is_bigendian(self) -> bool: ...

    @property
    def point_step(self) -> int: ...

    @property
    def row_step(self) -> int: ...

    @property
    def data(self) -> Any: ...  # a buffer, as ImageMessage.data


class KeyValueMessage(Protocol):
    """diagnostic_msgs/KeyValue."""

    @property
    def key(self) -> str: ...

    @property
    def value(self) -> str: ...


class DiagnosticStatusMessage(Protocol):
    """diagnostic_msgs/DiagnosticStatus."""

    @property
    def level(self) -> Any: ...  # rclpy: bytes of one byte; rosbags: an int

    @property
    def name(self) -> str: ...

    @property
    def message(self) -> str: ...

    @property
    def hardware_id(self) -> str: ...

    @property
    def values(self) -> Sequence[KeyValueMessage]: ...


class DiagnosticArrayMessage(Stamped, Protocol):
    """diagnostic_msgs/DiagnosticArray."""

    @property
    def status(self) -> Sequence[DiagnosticStatusMessage]: ...
