"""What drives an hsm_node from outside, for ``hsm_bench node`` and the ROS tests (not a part of
the node): a private rclpy context that spins in the background, a client that publishes stereo
frames and records what the node sends, and the installed node run as a process of its own."""

from __future__ import annotations

import functools
import itertools
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from ..ros.convert import array_to_image, stamped_header
from ..ros.diagnostics import DIAGNOSTICS_TOPIC
from ..ros.outputs import OUTPUT_TYPES
from ..ros.qos import player_qos
from ..ros.transport import use_large_data_transport
from ..topics import LEFT_IMAGE, LEFT_INFO, RIGHT_IMAGE, RIGHT_INFO, SIDES

#: What hsm_node publishes (relative names) and the message types.
OUTPUTS: dict[str, type] = {**OUTPUT_TYPES, DIAGNOSTICS_TOPIC: DiagnosticArray}
#: ROS advises domain ids 0-101 on Linux (higher ones reach into the ephemeral port range).
MAX_DOMAIN_ID = 101
_DOMAINS = itertools.count(os.getpid() % MAX_DOMAIN_ID)


class RosSession:
    """A fresh rclpy context on a DDS domain of its own, and a thread spinning its nodes.

    A private domain keeps parallel or leftover processes from cross-talking; a process
    started with ``ROS_DOMAIN_ID=session.domain_id`` joins it.
    """

    def __init__(self) -> None:
        self.domain_id = next(_DOMAINS) % MAX_DOMAIN_ID + 1
        use_large_data_transport()
        self.context = rclpy.Context()
        # No arguments: the command line of the process that opens a session is not a ROS one.
        rclpy.init(args=[], context=self.context, domain_id=self.domain_id)
        self.executor = SingleThreadedExecutor(context=self.context)
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self.nodes: list[Node] = []

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        if self._thread is None:
            self._thread = threading.Thread(target=self._spin, name="ros_session", daemon=True)
            self._thread.start()
        return node

    def _spin(self) -> None:
        while not self._stopping.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self.context.ok():
                    raise
                return

    def close(self) -> None:
        # The spinning thread stops first: a node destroyed while the executor waits on its
        # entities raises InvalidHandle in that thread.
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        for node in self.nodes:
            self.executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.executor.shutdown()


class StereoClient:
    """Publishes a node's inputs (:func:`~hsm_ros.ros.qos.player_qos`: best-effort and reliable
    subscribers both get them) and records every output message with its receipt time
    (``time.monotonic()``)."""

    INPUTS = ((LEFT_IMAGE, Image), (RIGHT_IMAGE, Image), (LEFT_INFO, CameraInfo), (RIGHT_INFO, CameraInfo))

    def __init__(self, session: RosSession, *, namespace: str = "", outputs: dict[str, type] = OUTPUTS) -> None:
        self.node = rclpy.create_node("hsm_client", context=session.context, namespace=namespace)
        self.publishers = {topic: self.node.create_publisher(kind, topic, player_qos()) for topic, kind in self.INPUTS}
        self.received: dict[str, list[tuple[Any, float]]] = defaultdict(list)
        self.lock = threading.Lock()
        self.subscriptions = {
            topic: self.node.create_subscription(kind, topic, functools.partial(self._record, topic), player_qos())
            for topic, kind in outputs.items()
        }
        session.add(self.node)

    def _record(self, topic: str, message: Any) -> None:
        received_at = time.monotonic()
        with self.lock:
            self.received[topic].append((message, received_at))

    def messages(self, topic: str) -> list[Any]:
        with self.lock:
            return [message for message, _ in self.received[topic]]

    def wait_for_subscribers(self, timeout_s: float = 10.0, *, outputs: tuple[str, ...] = ("disparity",),
                             node: NodeProcess | None = None) -> None:
        """Wait until the node subscribes to every input and publishes ``outputs`` to us: a
        message sent before both ends have matched is lost (volatile durability). With the
        ``node``'s process, RuntimeError with its output as soon as it has exited."""
        deadline = time.monotonic() + timeout_s
        while any(publisher.get_subscription_count() == 0 for publisher in self.publishers.values()) or any(
            self.subscriptions[topic].get_publisher_count() == 0 for topic in outputs
        ):
            if node is not None and node.process.poll() is not None:
                raise RuntimeError(f"the node exited (status {node.process.returncode}) before it matched: "
                                   f"{node.process.communicate()[0]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the node did not match the client's inputs and {outputs} within {timeout_s} s")
            time.sleep(0.02)

    def wait_for(self, topic: str, count: int, timeout_s: float = 30.0) -> list[Any]:
        deadline = time.monotonic() + timeout_s
        while len(self.messages(topic)) < count:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{topic}: got {len(self.messages(topic))} of {count} messages in {timeout_s} s")
            time.sleep(0.005)
        return self.messages(topic)

    def publish_infos(self, infos: tuple[CameraInfo, CameraInfo], header: Header | None = None) -> None:
        for (_, info_topic), info in zip(SIDES.values(), infos):
            if header is not None:
                info.header = header
            self.publishers[info_topic].publish(info)

    def publish_pair(self, left: np.ndarray, right: np.ndarray, stamp_ns: int, *, encoding: str = "rgb8",
                     right_encoding: str | None = None, frame_id: str = "camera",
                     infos: tuple[CameraInfo, CameraInfo] | None = None) -> float:
        """Publish one pair stamped ``stamp_ns`` (with its camera infos first, as a camera driver
        does, when given); returns the monotonic time the images were published."""
        header = stamped_header(stamp_ns, frame_id)
        if infos is not None:
            self.publish_infos(infos, header)
        published_at = time.monotonic()
        self.publishers[LEFT_IMAGE].publish(array_to_image(left, encoding=encoding, header=header))
        self.publishers[RIGHT_IMAGE].publish(
            array_to_image(right, encoding=right_encoding or encoding, header=header))
        return published_at


class NodeProcess:
    """The installed ``hsm_node`` (or ``program``, e.g. ``hsm_lifecycle_node``, or a ``command``
    line that runs a node) running as its own process on ``session``'s DDS domain; with
    ``ignore_sigint`` it starts with SIGINT ignored, as a background job of a shell script does."""

    def __init__(self, session: RosSession, ros_arguments: list[str], *, ignore_sigint: bool = False,
                 program: str = "hsm_node", command: list[str] | None = None) -> None:
        if command is None:
            executable = shutil.which(program, path=str(Path(sys.executable).parent)) or shutil.which(program)
            if executable is None:
                raise FileNotFoundError(f"{program} is not installed (pip install -e '.[ros]' or colcon build)")
            command = [executable]
        self.process = subprocess.Popen(
            [*command, "--ros-args", *ros_arguments],
            env={**os.environ, "ROS_DOMAIN_ID": str(session.domain_id)},
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            preexec_fn=(lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None,
        )
        self.log = ""

    def stop(self, sent: signal.Signals = signal.SIGINT) -> int:
        """Interrupt it as Ctrl-C would (or with another signal); its exit status (its output is
        in ``log``)."""
        self.process.send_signal(sent)
        try:
            self.log, _ = self.process.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.log, _ = self.process.communicate()
        return self.process.returncode
