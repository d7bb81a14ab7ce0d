"""rosbag2 bags with MCAP storage: a writer (rosbags) and a reader (mcap) that mirror each other.

Messages are rclpy messages on the way in and out; in the bag they are CDR bytes exactly as
rclpy serialises them (profile ``ros2``, schema encoding ``ros2msg``, message encoding
``cdr``), so a reader can hand the raw bytes to a publisher unchanged. The reader streams the
file record by record, so a truncated bag yields every message before the damage and then
says where it stopped (:attr:`BagReader.stopped_early`).
"""

from __future__ import annotations

import importlib
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from rclpy.serialization import deserialize_message, serialize_message

if TYPE_CHECKING:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys.store import Typestore


class BagError(ValueError):
    """A path that is not a readable rosbag2 MCAP bag, or a message we cannot decode."""


def message_class(msgtype: str) -> type:
    """The rclpy class of ``package/msg/Name``."""
    package, _, name = msgtype.partition("/msg/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError, ValueError) as error:
        raise BagError(f"cannot decode message type '{msgtype}': {error}") from error


def msgtype_of(message: Any) -> str:
    """``package/msg/Name`` of an rclpy message."""
    module = type(message).__module__.split(".")[0]
    return f"{module}/msg/{type(message).__name__}"


@dataclass(frozen=True)
class BagMessage:
    """One message as stored: topic, type, log time (ns) and the CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes

    def decode(self) -> Any:
        return deserialize_message(self.data, message_class(self.msgtype))


@cache
def _typestore() -> Typestore:
    """The message definitions a written bag records (importing rosbags takes a few tenths of a
    second: only writers pay it)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class BagWriter:
    """Write a rosbag2 bag (directory with metadata.yaml and one .mcap file).

    ``with BagWriter(path) as bag: bag.write("/left/image_rect", message, log_time_ns)``; a
    topic's type is taken from its first message. The bag is written under a temporary name
    beside ``path`` and moved into place when the block ends without an error, so a failed or
    interrupted write leaves no half bag and never touches an existing one; an existing ``path``
    is refused unless ``overwrite``, and then replaced only once the new bag is complete.
    """

    def __init__(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path} already exists (pass overwrite to replace it)")
        self.overwrite = overwrite
        self.count = 0
        self._staging: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[str, Any] = {}

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        # rosbags names the .mcap file after the bag directory: stage under the final name.
        self._writer = Writer(self._staging / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc_info: object) -> None:
        assert self._writer is not None and self._staging is not None
        try:
            self._writer.close()
            if exc_type is None:
                if self.path.exists():
                    if not self.overwrite:
                        raise BagError(f"{self.path} appeared while writing (pass overwrite to replace it)")
                    shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
                os.replace(self._staging / self.path.name, self.path)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)

    def write(self, topic: str, message: Any, log_time_ns: int) -> None:
        if self._writer is None:
            raise BagError("BagWriter.write outside its with block")
        msgtype = msgtype_of(message)
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=_typestore())
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise BagError(f"topic {topic} holds {connection.msgtype}, not {msgtype}")
        self._writer.write(connection, log_time_ns, serialize_message(message))
        self.count += 1


def _mcap_file(path: Path) -> Path:
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if path.is_file():
        candidates = [path]
    else:
        candidates = sorted(path.glob("*.mcap"))
        if not candidates:
            raise BagError(f"{path}: not an MCAP bag (no .mcap file inside)")
    with open(candidates[0], "rb") as stream:
        if stream.read(8) != b"\x89MCAP0\r\n":
            raise BagError(f"{candidates[0]}: not an MCAP file (bad magic bytes)")
    return candidates[0]


class BagReader:
    """Read a rosbag2 MCAP bag (directory or .mcap file): its messages in file order, which is
    the order they were written (time order for every bag hsm_ros writes).

    ``with BagReader(path) as bag: for message in bag.messages(): ...``; each call of
    :meth:`messages` is a new pass over the file (e.g. a looping replay). A damaged file yields
    every message before the damage; :attr:`stopped_early` then says where and why.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.file = _mcap_file(self.path)
        #: Set when the file ended early or is damaged: where reading stopped and why.
        self.stopped_early: str | None = None
        self._topics: dict[str, str] | None = None
        self._streams: set[BinaryIO] = set()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        for stream in list(self._streams):
            stream.close()
        self._streams.clear()

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
        wanted = None if topics is None else set(topics)
        for message in self._pass(messages=True):
            if wanted is None or message.topic in wanted:
                yield message

    def topics(self) -> dict[str, str]:
        """Topic -> message type of every channel (read once, then kept)."""
        if self._topics is None:
            self._topics = {}
            for _ in self._pass(messages=False):
                pass
        return dict(self._topics)

    def _pass(self, *, messages: bool) -> Iterator[BagMessage]:
        """The one record loop: schemas and channels into :meth:`topics`, messages out."""
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        read = 0
        stream = open(self.file, "rb")
        self._streams.add(stream)
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                    if self._topics is not None:
                        self._topics.setdefault(*channels[record.id])
                elif isinstance(record, Message) and messages:
                    topic, msgtype = channels[record.channel_id]
                    read += 1
                    yield BagMessage(topic, msgtype, record.log_time, bytes(record.data))
        except (McapError, EOFError, ValueError, KeyError) as error:
            reason = "the file ends early (truncated)" if "EndOfFile" in type(error).__name__ else (
                f"{type(error).__name__}: {error}")
            self.stopped_early = f"{self.file}: stopped after {read} messages: {reason}"
        finally:
            stream.close()
            self._streams.discard(stream)
