"""rosbag2 bags with MCAP storage, read and written with rosbags: a writer and a reader that mirror
each other, on rosbags' message objects (:mod:`hsm_ros.messages.typestore`), no ROS installation.

In the bag, messages are CDR bytes (profile ``ros2``, schema encoding ``ros2msg``, message encoding
``cdr``), exactly what an rclpy publisher takes, so a replay hands them over unchanged. A bag is a
directory with metadata.yaml and the .mcap files it lists (rosbag2 splits a recording into several
with ``--max-bag-size``), a directory of .mcap files without metadata.yaml (a recording that was
killed), or one .mcap file; the reader reads every file, merged in time order. A file that ends
early (truncated) yields every message before the damage, then :attr:`BagReader.stopped_early`
says where reading stopped.
"""

from __future__ import annotations

import contextlib
import heapq
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .typestore import MessageTypeError, deserialize, msgtype_of, serialize, typestore

if TYPE_CHECKING:
    from rosbags.rosbag2 import Writer

#: The first and last 8 bytes of every complete MCAP file.
MCAP_MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """A path that is not a readable rosbag2 MCAP bag, or a message we cannot decode."""


@dataclass(frozen=True)
class BagMessage:
    """One message as stored: topic, type, log time (ns) and the CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes

    def decode(self) -> Any:
        """The message as a rosbags object (field names as in rclpy's); BagError if it cannot be decoded."""
        try:
            return deserialize(self.data, self.msgtype)
        except MessageTypeError as error:
            raise BagError(f"{self.topic} at {self.log_time_ns} ns: {error}") from error


class BagWriter:
    """Write a rosbag2 bag (directory with metadata.yaml and one .mcap file) of rosbags messages.

    ``with BagWriter(path) as bag: bag.write("/left/image_rect", message, log_time_ns)``; a
    topic's type is taken from its first message. The bag is written under a temporary name
    beside ``path`` and moved into place when the block ends without an error, so a failed or
    interrupted write leaves no half bag and never touches an existing one; an existing ``path``
    is refused unless ``overwrite``, and then replaced only once the new bag is complete.
    """

    def __init__(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path} already exists (replace it with --overwrite, overwrite=True in Python)")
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
                        raise BagError(f"{self.path} appeared while writing (replace it with --overwrite, overwrite=True in Python)")
                    shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
                os.replace(self._staging / self.path.name, self.path)
        finally:
            shutil.rmtree(self._staging, ignore_errors=True)

    def write(self, topic: str, message: Any, log_time_ns: int) -> None:
        """Append ``message`` (a rosbags message) to ``topic`` at ``log_time_ns``."""
        if self._writer is None:
            raise BagError("BagWriter.write outside its with block")
        try:
            msgtype = msgtype_of(message)
        except MessageTypeError as error:
            raise BagError(f"{topic}: {error}") from error
        self._write(topic, msgtype, log_time_ns, serialize(message))

    def copy(self, message: BagMessage) -> None:
        """Append a message read by :class:`BagReader` as it is stored (same topic, type, log
        time and bytes): the reader's inverse."""
        if self._writer is None:
            raise BagError("BagWriter.copy outside its with block")
        self._write(message.topic, message.msgtype, message.log_time_ns, message.data)

    def _write(self, topic: str, msgtype: str, log_time_ns: int, data: bytes) -> None:
        assert self._writer is not None
        connection = self._connections.get(topic)
        if connection is None:
            if msgtype not in typestore().types:
                raise BagError(f"{topic}: cannot record type {msgtype}: not a ROS 2 Jazzy message type")
            connection = self._writer.add_connection(topic, msgtype, typestore=typestore())
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise BagError(f"topic {topic} holds {connection.msgtype}, not {msgtype}")
        self._writer.write(connection, log_time_ns, data)
        self.count += 1


def bag_files(path: Path) -> list[Path]:
    """The MCAP files of the bag at ``path``, in recording order: the one file, the files
    metadata.yaml lists, or (no metadata.yaml) every ``*.mcap`` by the number rosbag2 appends
    (``name_0``, ``name_1``, ..., ``name_10``). BagError naming the path where there is no bag."""
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if path.is_file():
        files = [path]
    elif (path / "metadata.yaml").is_file():
        files = _listed_files(path)
    else:
        files = sorted(path.glob("*.mcap"), key=lambda file: [int(part) if part.isdigit() else part
                                                              for part in re.split(r"(\d+)", file.name)])
        if not files:
            raise BagError(f"{path}: not an MCAP bag (no .mcap file inside)")
    for file in files:
        with open(file, "rb") as stream:
            if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise BagError(f"{file}: not an MCAP file (bad magic bytes)")
    return files


def _listed_files(path: Path) -> list[Path]:
    """The storage files of a rosbag2 directory's metadata.yaml; BagError for metadata that is
    unreadable, names no files, files that are missing, or storage other than plain MCAP."""
    from ruamel.yaml import YAML, YAMLError  # rosbags' own YAML reader

    metadata_path = path / "metadata.yaml"
    try:
        information = YAML(typ="safe").load(metadata_path.read_text())["rosbag2_bagfile_information"]
        storage, names = information["storage_identifier"], list(information["relative_file_paths"])
        compression = information.get("compression_mode") or "none"
    except (OSError, YAMLError, KeyError, TypeError) as error:
        raise BagError(f"{metadata_path}: not rosbag2 metadata ({type(error).__name__}: {error})") from error
    if storage != "mcap" or compression.lower() != "none":
        raise BagError(f"{path}: storage '{storage}' with compression '{compression}'; only uncompressed MCAP bags "
                       "are read")
    files = [path / Path(name).name for name in names]
    missing = [str(file) for file in files if not file.is_file()]
    if not files or missing:
        raise BagError(f"{metadata_path} lists {names}; missing: {missing or 'every file (none listed)'}")
    return files


def _complete(file: Path) -> bool:
    """Whether ``file`` ends with the MCAP magic, as a file whose writer finished does."""
    with open(file, "rb") as stream:
        stream.seek(0, os.SEEK_END)
        if stream.tell() < 2 * len(MCAP_MAGIC):
            return False
        stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return stream.read() == MCAP_MAGIC


class BagReader:
    """Read a rosbag2 MCAP bag (see :func:`bag_files`): every message of every file, in log-time
    order (messages of equal time in the order they were written).

    ``with BagReader(path) as bag: for message in bag.messages(): ...``; each call of
    :meth:`messages` is a new pass over the files (e.g. a looping replay). Complete files are
    read by rosbags through their index; a file that ends early is read record by record up to
    the damage, and :attr:`stopped_early` then says where and why.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.files = bag_files(self.path)
        #: Set when a file ended early or is damaged: where reading stopped and why.
        self.stopped_early: str | None = None
        self._topics: dict[str, str] | None = None
        self._passes: set[contextlib.ExitStack] = set()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        for stack in list(self._passes):
            stack.close()
        self._passes.clear()

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
        """Every message (of ``topics`` only, when given), merged across files by log time."""
        wanted = None if topics is None else set(topics)
        with contextlib.ExitStack() as stack:
            self._passes.add(stack)
            try:
                streams = [self._file_messages(file, stack, wanted) for file in self.files]
                yield from heapq.merge(*streams, key=lambda message: message.log_time_ns)
            finally:
                self._passes.discard(stack)

    def topics(self) -> dict[str, str]:
        """Topic -> message type of every file's channels (read once, then kept)."""
        if self._topics is None:
            topics: dict[str, str] = {}
            with contextlib.ExitStack() as stack:
                for file in self.files:
                    if _complete(file):
                        reader = self._open(file, stack)
                        for connection in reader.connections:
                            topics.setdefault(connection.topic, connection.msgtype)
                    else:
                        for topic, msgtype, _ in self._salvage(file, channels_only=True):
                            topics.setdefault(topic, msgtype)
            self._topics = topics
        return dict(self._topics)

    def _open(self, file: Path, stack: contextlib.ExitStack) -> Any:
        from rosbags.rosbag2 import Reader, ReaderError

        try:
            return stack.enter_context(Reader(file))
        except ReaderError as error:
            raise BagError(f"{file}: not a readable rosbag2 MCAP file: {error}") from error

    def _file_messages(self, file: Path, stack: contextlib.ExitStack, wanted: set[str] | None
                       ) -> Iterator[BagMessage]:
        if not _complete(file):
            for topic, msgtype, record in self._salvage(file, channels_only=False):
                if wanted is None or topic in wanted:
                    yield BagMessage(topic, msgtype, record.log_time, bytes(record.data))
            return
        reader = self._open(file, stack)
        connections = [connection for connection in reader.connections if wanted is None or connection.topic in wanted]
        if connections:
            for connection, log_time_ns, data in reader.messages(connections=connections):
                yield BagMessage(connection.topic, connection.msgtype, log_time_ns, bytes(data))

    def _salvage(self, file: Path, *, channels_only: bool) -> Iterator[tuple[str, str, Any]]:
        """A file without its end, record by record: (topic, type, record) per channel record
        with ``channels_only``, else per message record; sets :attr:`stopped_early` at the damage."""
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        read = 0
        with open(file, "rb") as stream:
            try:
                for record in StreamReader(stream, skip_magic=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Channel):
                        channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                        if channels_only:
                            yield (*channels[record.id], record)
                    elif isinstance(record, Message) and not channels_only:
                        read += 1
                        yield (*channels[record.channel_id], record)
            except (McapError, EOFError, ValueError, KeyError) as error:
                if not channels_only:
                    reason = "the file ends early (truncated)" if "EndOfFile" in type(error).__name__ else (
                        f"{type(error).__name__}: {error}")
                    self.stopped_early = f"{file}: stopped after {read} messages: {reason}"
