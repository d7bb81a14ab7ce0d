"""ROS 2 Jazzy's message types without ROS: rosbags' typestore, CDR (de)serialisation, and the
:class:`~hsm_ros.messages.factory.MessageFactory` that builds its messages.

The CDR bytes are what rclpy's ``serialize_message`` writes (up to alignment padding, which rosbags
zeroes), so an rclpy publisher takes them as they are. Importing rosbags takes a few tenths of a
second: only callers pay it.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

from .factory import BUILT_TYPES, MessageFactory

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore


class MessageTypeError(ValueError):
    """A message type the typestore does not know, or bytes that are not a message of it."""


@cache
def typestore() -> Typestore:
    """rosbags' typestore of ROS 2 Jazzy (sensor_msgs, stereo_msgs, std_msgs, ... included)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def message_type(msgtype: str) -> type:
    """The rosbags class of ``package/msg/Name``; MessageTypeError naming it if Jazzy has none."""
    try:
        return typestore().types[msgtype]
    except KeyError:
        raise MessageTypeError(f"cannot decode message type '{msgtype}': not a ROS 2 Jazzy message type") from None


def msgtype_of(message: Any) -> str:
    """``package/msg/Name`` of a rosbags message; MessageTypeError for anything else (e.g. an rclpy message)."""
    msgtype = getattr(message, "__msgtype__", None)
    if not isinstance(msgtype, str):
        raise MessageTypeError(f"{type(message).__module__}.{type(message).__name__} is not a rosbags message "
                               "(build messages with hsm_ros.messages.rosbags_messages())")
    return msgtype


def serialize(message: Any) -> bytes:
    """A rosbags message as CDR bytes (alignment padding zeroed: equal content, equal bytes)."""
    return bytes(typestore().serialize_cdr(message, msgtype_of(message)))


def deserialize(data: bytes, msgtype: str) -> Any:
    """CDR bytes as a rosbags message of ``msgtype``; MessageTypeError for an unknown type or bytes
    that do not hold one."""
    from rosbags.serde import SerdeError

    message_type(msgtype)
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except (SerdeError, ValueError, IndexError, AssertionError) as error:
        raise MessageTypeError(f"{len(data)} bytes are not a CDR {msgtype}: {error}") from error


@cache
def rosbags_messages() -> MessageFactory:
    """The factory of rosbags messages (what :class:`~hsm_ros.messages.bagfile.BagWriter` writes)."""
    return MessageFactory(types={name: message_type(name) for name in BUILT_TYPES},
                          byte_array=lambda data: np.array(data, dtype=np.uint8))
