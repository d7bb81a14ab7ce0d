"""Regions of interest from messages (rclpy's or rosbags' alike): a list stamped with the image
it belongs to (geometry_msgs/PolygonStamped, :func:`regions_from_polygon`; vision_msgs does not
install here) and one sensor_msgs/RegionOfInterest (:func:`region_from_roi`)."""

from __future__ import annotations

from ..regions import Region
from .convert import InputError, header_stamp_ns
from .fields import PolygonStampedMessage, RegionOfInterestMessage


def regions_from_polygon(message: PolygonStampedMessage) -> tuple[int, list[Region]]:
    """(stamp in ns, regions) of a geometry_msgs/PolygonStamped whose points are the corners of
    boxes in pairs, left-image pixels: (x0, y0) then (x1, y1), exclusive, of each box; the z of a
    box's first corner is its largest disparity in px where the sender knows it (a tracked
    object's distance; 0: the frame's answer sets it). No points: no regions (a set that clears
    the earlier ones). InputError for an odd number of points or a box without area."""
    points = list(message.polygon.points)
    if len(points) % 2:
        raise InputError(f"a region list needs its box corners in pairs, got {len(points)} points", reason="regions")
    regions = []
    for index in range(0, len(points), 2):
        first, second = points[index], points[index + 1]
        x0, y0 = round(min(first.x, second.x)), round(min(first.y, second.y))
        x1, y1 = round(max(first.x, second.x)), round(max(first.y, second.y))
        if x1 <= x0 or y1 <= y0 or x1 <= 0 or y1 <= 0:
            raise InputError(f"region {index // 2} from ({first.x:g}, {first.y:g}) to ({second.x:g}, {second.y:g}) "
                             f"has no area inside the image", reason="regions")
        x0, y0 = max(0, x0), max(0, y0)
        regions.append(Region(x=x0, y=y0, width=x1 - x0, height=y1 - y0,
                              max_disparity=float(first.z) if first.z > 0 else None))
    return header_stamp_ns(message.header), regions


def region_from_roi(message: RegionOfInterestMessage) -> list[Region]:
    """The region a sensor_msgs/RegionOfInterest names; none for its all-zero "full image" value."""
    if message.width == 0 or message.height == 0:
        return []
    return [Region(x=int(message.x_offset), y=int(message.y_offset), width=int(message.width),
                   height=int(message.height))]
