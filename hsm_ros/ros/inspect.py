"""What ``ros2 topic list / hz / echo`` and ``ros2 param get / set / dump`` tell about a running
hsm_node, for a machine without the ros2 command line (a pip install): the topics with their
types, publishers, rates and stamp ages (:func:`topic_table`), a one-line summary per answered
frame (:func:`frame_lines`), and a node's parameters (:class:`Parameters`). On the environment's
ROS_DOMAIN_ID, as any ROS tool."""

from __future__ import annotations

import functools
import importlib
import math
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import Parameter as ParameterMessage
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from ..messages import disparity_array, header_stamp_ns
from ..serving.settings import SPECS
from .transport import use_large_data_transport


class Inspector:
    """A node of its own (``name``: hsm_ctl's or hsm_view's) on a context of its own, spun on a
    thread while in use."""

    def __init__(self, *, name: str = "hsm_ctl") -> None:
        # The node's transports: without them a running node's topics were missed one time in three.
        use_large_data_transport()
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node: Node = rclpy.create_node(name, context=self.context)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._stopping = threading.Event()
        self._thread.start()

    def _spin(self) -> None:
        while not self._stopping.is_set() and self.context.ok():
            self._executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self._stopping.set()
        self._thread.join(timeout=5)
        self._executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> Inspector:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def topics(self, *, settle_s: float = 2.0, limit_s: float = 8.0) -> dict[str, str]:
        """Topic -> message type (``pkg/msg/Name``) of every topic seen once the graph has not
        changed for ``settle_s`` (at most ``limit_s`` in all): DDS discovery has no "done" event,
        the graph fills in over time."""
        started = time.monotonic()
        seen: dict[str, str] = {}
        changed = started
        while time.monotonic() - changed < settle_s and time.monotonic() - started < limit_s:
            time.sleep(0.05)
            now = {name: types[0] for name, types in self.node.get_topic_names_and_types() if types}
            if now != seen:
                seen, changed = now, time.monotonic()
        return seen


def message_class(type_name: str) -> type | None:
    """The Python class of ``pkg/msg/Name``, or None where its package is not installed here."""
    package, _, name = type_name.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError):
        return None


def topic_table(inspector: Inspector, *, seconds: float) -> list[dict[str, Any]]:
    """Per topic: its type, publishers, messages per second over ``seconds`` and, for messages
    with a header, the median age of their stamps on arrival (ms, this machine's clock)."""
    topics = inspector.topics()
    counts: dict[str, int] = defaultdict(int)
    ages: dict[str, list[float]] = defaultdict(list)
    clock = inspector.node.get_clock()

    def received(topic: str, message: Any) -> None:
        counts[topic] += 1
        if hasattr(message, "header"):
            ages[topic].append((clock.now().nanoseconds - header_stamp_ns(message.header)) / 1e6)

    subscriptions = []
    for topic, type_name in sorted(topics.items()):
        kind = message_class(type_name)
        if kind is not None and topic != "/parameter_events" and topic != "/rosout":
            subscriptions.append(inspector.node.create_subscription(
                kind, topic, functools.partial(received, topic), qos_profile_sensor_data))
    time.sleep(seconds)
    for subscription in subscriptions:
        inspector.node.destroy_subscription(subscription)
    return [{"topic": topic, "type": type_name, "publishers": inspector.node.count_publishers(topic),
             "rate_hz": counts[topic] / seconds,
             "age_ms": float(np.median(ages[topic])) if ages[topic] else math.nan}
            for topic, type_name in sorted(topics.items())]


def frame_lines(inspector: Inspector, *, namespace: str, count: int, timeout_s: float) -> Iterator[str]:
    """A line per answered frame (``disparity`` joined with ``disparity/info`` by stamp): stamp,
    stage and input scale, size, the valid disparities' range and share, the deadline's account, the
    age on arrival, and the regions refined of those sent where the frame had any."""
    from diagnostic_msgs.msg import DiagnosticArray
    from stereo_msgs.msg import DisparityImage

    prefix = namespace.rstrip("/")
    lock = threading.Condition()
    answers: dict[int, tuple[Any, float]] = {}
    infos: dict[int, dict[str, str]] = {}
    clock = inspector.node.get_clock()

    def on_disparity(message: Any) -> None:
        with lock:
            answers[header_stamp_ns(message.header)] = (message, clock.now().nanoseconds)
            lock.notify_all()

    def on_info(message: Any) -> None:
        if message.status:
            with lock:
                infos[header_stamp_ns(message.header)] = {value.key: value.value for value in message.status[0].values}
                lock.notify_all()

    node = inspector.node
    node.create_subscription(DisparityImage, f"{prefix}/disparity", on_disparity, 10)
    node.create_subscription(DiagnosticArray, f"{prefix}/disparity/info", on_info, 10)
    deadline = time.monotonic() + timeout_s
    printed = 0
    while printed < count:
        with lock:
            ready = sorted(stamp for stamp in answers if stamp in infos)
            if not ready and not lock.wait(timeout=max(0.0, deadline - time.monotonic())):
                return
            if not ready:
                continue
            stamp = ready[0]
            (message, arrived_ns), info = answers.pop(stamp), infos.pop(stamp)
        disparity = disparity_array(message)
        valid = disparity[np.isfinite(disparity)]
        spread = f"{valid.min():.1f}-{valid.max():.1f} px ({valid.size / disparity.size:.0%} valid)" if valid.size \
            else "no valid pixel"
        regions = "" if "regions refined" not in info else (
            f", regions refined {info['regions refined']} of "
            f"{int(info['regions refined']) + int(info.get('regions skipped', 0))}")
        yield (f"{stamp}: stage {info.get('stage', '?')} at input scale {info.get('input scale', '?')}, "
               f"{disparity.shape[1]}x{disparity.shape[0]}, {spread}, "
               f"deadline missed {info.get('deadline missed', '?')}, margin {info.get('margin ms', '?')} ms, "
               f"age {(arrived_ns - stamp) / 1e6:.0f} ms{regions}")
        printed += 1


def parse_value(name: str, text: str) -> Any:
    """A command line's value for parameter ``name``: hsm_node's own as its table types it, any
    other as the first of bool, int, float that reads it, else the text."""
    if name in SPECS:
        default = SPECS[name].default
        if isinstance(default, bool):
            if text.lower() not in ("true", "false"):
                raise ValueError(f"{name} takes true or false, got {text!r}")
            return text.lower() == "true"
        return text if isinstance(default, str) else type(default)(text)
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


class Parameters:
    """A running node's parameters through its services (what ``ros2 param`` calls)."""

    def __init__(self, inspector: Inspector, node_name: str, *, timeout_s: float = 10.0) -> None:
        self._node = inspector.node
        self._name = "/" + node_name.lstrip("/")
        self._timeout_s = timeout_s

    def _call(self, kind: Any, service: str, request: Any) -> Any:
        client = self._node.create_client(kind, f"{self._name}/{service}")
        try:
            if not client.wait_for_service(timeout_sec=self._timeout_s):
                raise TimeoutError(f"no node {self._name} answers on this ROS_DOMAIN_ID (its {service} service "
                                   f"did not appear in {self._timeout_s:g} s)")
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _: done.set())
            if not done.wait(self._timeout_s):
                raise TimeoutError(f"{self._name}/{service} did not answer in {self._timeout_s:g} s")
            return future.result()
        finally:
            self._node.destroy_client(client)

    def names(self) -> list[str]:
        return sorted(self._call(ListParameters, "list_parameters", ListParameters.Request()).result.names)

    def get(self, names: list[str]) -> dict[str, Any]:
        values = self._call(GetParameters, "get_parameters", GetParameters.Request(names=names)).values
        found = {name: Parameter.from_parameter_msg(ParameterMessage(name=name, value=value)).value
                 for name, value in zip(names, values) if value.type != ParameterType.PARAMETER_NOT_SET}
        missing = [name for name in names if name not in found]
        if missing:
            raise KeyError(f"{self._name} has no parameter {', '.join(missing)}")
        return found

    def set(self, name: str, value: Any) -> str:
        """Set ``name``; the node's reason where it refuses (ValueError)."""
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        [result] = self._call(SetParameters, "set_parameters", request).results
        if not result.successful:
            raise ValueError(f"{self._name} refused {name}: {result.reason}")
        return f"{name}: {value!r}"

    def dump(self) -> str:
        """Every parameter as a ``--params-file`` YAML."""
        values = self.get(self.names())
        lines = [f"{self._name.rsplit('/', 1)[-1]}:", "  ros__parameters:"]
        for name, value in values.items():
            text = str(value).lower() if isinstance(value, bool) else repr(value) if isinstance(value, str) else value
            lines.append(f"    {name}: {text}")
        return "\n".join(lines)
