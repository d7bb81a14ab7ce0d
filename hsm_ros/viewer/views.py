"""hsm_node's outputs as Foxglove messages, one :class:`View` per output topic (:data:`VIEWS`).

- Disparities (``disparity``, its per-stage topics, ``disparity/roi``): a JPEG of the turbo
  colour map scaled to the scene (0 px to the 99th percentile of the image's valid disparities,
  invalid black), with the colour bar under it that says the scale: what ``hsm_disparity``
  writes, so a picture reads the same live and on disk. Foxglove's Image panel shows it.
- ``depth`` and the left input image: the raw image as it is (Foxglove's Image panel colour-maps
  32FC1 depth itself and reads out values on hover).
- ``points2``: the cloud's bytes with its fields (the 3D panel).
- ``disparity/info`` and ``/diagnostics``: JSON, one record per message, keys in snake case so
  that a Plot panel's path can name them (``/disparity/info.status[0].values.margin_ms``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import foxglove
from foxglove.channels import CompressedImageChannel, PointCloudChannel, RawImageChannel
from foxglove.messages import (
    CompressedImage,
    PackedElementField,
    PackedElementFieldNumericType,
    PointCloud,
    RawImage,
    Timestamp,
)

from ..evaluation.visualize import colorize_disparity, scene_max_disparity, with_colour_bar
from ..messages import disparity_array, header_stamp_ns
from ..messages.fields import DiagnosticArrayMessage, DisparityImageMessage, Header, ImageMessage, PointCloud2Message
from ..model import STAGES
from ..topics import DEPTH, DISPARITY, DISPARITY_INFO, DISPARITY_ROI, LEFT_IMAGE, POINTS, stage_topic

#: JPEG quality of the disparity pictures: a 720p picture is about 100 KB, and colour edges stay sharp.
JPEG_QUALITY = 90
#: sensor_msgs/PointField datatypes (1-8) -> Foxglove's numeric types, which number them otherwise.
POINT_FIELD_TYPES = {1: PackedElementFieldNumericType.Int8, 2: PackedElementFieldNumericType.Uint8,
                     3: PackedElementFieldNumericType.Int16, 4: PackedElementFieldNumericType.Uint16,
                     5: PackedElementFieldNumericType.Int32, 6: PackedElementFieldNumericType.Uint32,
                     7: PackedElementFieldNumericType.Float32, 8: PackedElementFieldNumericType.Float64}
#: The JSON schema of a diagnostics record (:func:`diagnostics_record`).
DIAGNOSTICS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {"stamp_ns": {"type": "integer"}, "status": {"type": "array", "items": {
        "type": "object", "properties": {"name": {"type": "string"}, "level": {"type": "integer"},
                                         "message": {"type": "string"}, "values": {"type": "object"}}}}},
}


class LogChannel(Protocol):
    """A Foxglove channel: typed ones take their message class, JSON ones a dict."""

    def log(self, message: Any, *, log_time: int | None = None) -> None: ...


def _timestamp(header: Header) -> Timestamp:
    return Timestamp(header.stamp.sec, header.stamp.nanosec)


def disparity_jpeg(message: DisparityImageMessage) -> bytes:
    """A DisparityImage as the JPEG the module docstring describes: ``(H + BAR_HEIGHT, W)`` colour pixels."""
    disparity = disparity_array(message)
    top = scene_max_disparity(disparity)
    ok, encoded = cv2.imencode(".jpg", with_colour_bar(colorize_disparity(disparity, top), top),
                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {disparity.shape[1]}x{disparity.shape[0]} picture as JPEG")
    return encoded.tobytes()


def disparity_picture(message: DisparityImageMessage) -> CompressedImage:
    """:func:`disparity_jpeg` as Foxglove's CompressedImage, stamped and framed as the message."""
    return CompressedImage(timestamp=_timestamp(message.header), frame_id=message.header.frame_id,
                           data=disparity_jpeg(message), format="jpeg")


def raw_image(message: ImageMessage) -> RawImage:
    """A sensor_msgs/Image as it is: same encoding, size, row step and bytes."""
    if message.is_bigendian:
        raise ValueError(f"a big-endian {message.encoding} image cannot be shown (Foxglove reads little-endian)")
    return RawImage(timestamp=_timestamp(message.header), frame_id=message.header.frame_id, width=message.width,
                    height=message.height, encoding=message.encoding, step=message.step, data=bytes(message.data))


def point_cloud(message: PointCloud2Message) -> PointCloud:
    """A PointCloud2 as Foxglove's PointCloud: the same bytes, point stride and fields (an
    organised cloud's rows end to end; invalid points stay NaN, which the 3D panel skips)."""
    unknown = [(field.name, field.datatype) for field in message.fields if field.datatype not in POINT_FIELD_TYPES]
    if unknown or message.is_bigendian:
        raise ValueError(f"a point cloud with fields {unknown} (big-endian: {message.is_bigendian}) cannot be shown")
    if message.row_step != message.width * message.point_step:
        raise ValueError(f"rows of {message.row_step} bytes for {message.width} points of {message.point_step}: "
                         "padded rows cannot be shown as one packed cloud")
    fields = [PackedElementField(name=field.name, offset=field.offset, type=POINT_FIELD_TYPES[field.datatype])
              for field in message.fields]
    return PointCloud(timestamp=_timestamp(message.header), frame_id=message.header.frame_id,
                      point_stride=message.point_step, fields=fields, data=bytes(message.data))


def _value(text: str) -> bool | float | str:
    if text in ("true", "false"):
        return text == "true"
    try:
        return float(text)
    except ValueError:
        return text


def diagnostics_record(message: DiagnosticArrayMessage) -> dict[str, Any]:
    """A DiagnosticArray as a JSON record (:data:`DIAGNOSTICS_SCHEMA`): per status its name, level,
    message and values, keys in snake case (``margin ms`` -> ``margin_ms``), numbers as numbers and
    ``true``/``false`` as booleans."""
    return {"stamp_ns": header_stamp_ns(message.header),
            "status": [{"name": status.name,
                        "level": status.level if isinstance(status.level, int) else status.level[0],
                        "message": status.message,
                        "values": {value.key.replace(" ", "_"): _value(value.value) for value in status.values}}
                       for status in message.status]}


def _json_channel(topic: str, context: foxglove.Context) -> LogChannel:
    return foxglove.Channel(topic, schema=DIAGNOSTICS_SCHEMA, context=context)


@dataclass(frozen=True)
class View:
    """One ROS topic as a Foxglove channel: ``topic`` (relative names take the node's namespace,
    absolute ones stand as they are), its ROS message type, ``convert`` from a message of that
    type to what the channel logs, and ``channel(topic, context)`` that makes the channel."""

    topic: str
    ros_type: str
    convert: Callable[[Any], Any]
    channel: Callable[[str, foxglove.Context], LogChannel]


def _picture_view(topic: str) -> View:
    return View(topic, "stereo_msgs/msg/DisparityImage", disparity_picture,
                lambda name, context: CompressedImageChannel(name, context=context))


#: What a Foxglove client of ``hsm_view`` can watch.
VIEWS: tuple[View, ...] = (
    _picture_view(DISPARITY),
    *(_picture_view(stage_topic(DISPARITY, stage)) for stage in STAGES[1:]),
    _picture_view(DISPARITY_ROI),
    View(DISPARITY_INFO, "diagnostic_msgs/msg/DiagnosticArray", diagnostics_record, _json_channel),
    View(DEPTH, "sensor_msgs/msg/Image", raw_image, lambda name, context: RawImageChannel(name, context=context)),
    View(LEFT_IMAGE, "sensor_msgs/msg/Image", raw_image, lambda name, context: RawImageChannel(name, context=context)),
    View(POINTS, "sensor_msgs/msg/PointCloud2", point_cloud,
         lambda name, context: PointCloudChannel(name, context=context)),
    View("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diagnostics_record, _json_channel),
)
