"""``hsm_view``'s bridge: a running hsm_node's outputs and parameters served to Foxglove clients
(the Foxglove app, web or desktop, or any client of the Foxglove WebSocket protocol) without a ROS
installation on the watching side, as foxglove_bridge does where ROS is installed.

Every output of :data:`hsm_ros.viewer.VIEWS` is advertised as a channel from the start, but a ROS
topic is subscribed only while some client subscribes to its channel: with nobody watching, the
bridge has no subscription on the node's outputs, so the node computes and sends nothing for it
(its optional outputs are computed only while they have a subscriber). Parameters go through the
node's own parameter services, so a value the node refuses is refused with the node's reason (a
status message in the app); changes made elsewhere (``hsm_ctl param set``) reach the app through
``/parameter_events``.
"""

from __future__ import annotations

import array
import functools
import threading
from typing import Any

import foxglove
from foxglove import Capability, ParameterType, StatusLevel
from foxglove.websocket import ChannelView, Client, ServerListener
from rcl_interfaces.msg import ParameterEvent
from rclpy.parameter import Parameter as RosParameter
from rclpy.qos import qos_profile_sensor_data
from rclpy.subscription import Subscription

from ..messages import header_stamp_ns
from ..viewer import VIEWS, View
from ..viewer.views import LogChannel
from .inspect import Inspector, Parameters, message_class

#: The Foxglove WebSocket protocol's usual port, where the app looks first.
DEFAULT_PORT = 8765


def full_name(namespace: str, name: str) -> str:
    """``name`` under ``namespace`` unless it is absolute: ("/stereo", "disparity") -> "/stereo/disparity"."""
    return name if name.startswith("/") else f"{namespace.rstrip('/')}/{name}"


def foxglove_parameter(name: str, value: Any) -> foxglove.Parameter:
    """An rclpy parameter value as Foxglove's, floats marked as floats (``50.0`` is not sent as an integer)."""
    if isinstance(value, (array.array, tuple)):
        value = list(value)
    hint = None
    if isinstance(value, float):
        hint = ParameterType.Float64
    elif isinstance(value, list) and value and all(isinstance(item, float) for item in value):
        hint = ParameterType.Float64Array
    return foxglove.Parameter(name, value=value, type=hint)


class ViewerBridge(ServerListener):
    """Serves ``node_name``'s outputs (its topics under ``namespace``) and parameters on a Foxglove
    WebSocket server at ``host``:``port`` (0: a free port, see :attr:`port`) until :meth:`close`."""

    def __init__(self, inspector: Inspector, *, node_name: str = "hsm_node", namespace: str = "/",
                 host: str = "127.0.0.1", port: int = DEFAULT_PORT, views: tuple[View, ...] = VIEWS) -> None:
        self._inspector = inspector
        self.node_name = full_name(namespace, node_name)
        self._parameters = Parameters(inspector, self.node_name)
        self._lock = threading.Lock()
        self._context = foxglove.Context()
        self._views: dict[str, tuple[View, LogChannel]] = {}
        for view in views:
            topic = full_name(namespace, view.topic)
            self._views[topic] = (view, view.channel(topic, self._context))
        self._watched: dict[str, tuple[Subscription, set[int]]] = {}
        self._refused: set[str] = set()
        self.server = foxglove.start_server(name="hsm_view", host=host, port=port,
                                            capabilities=[Capability.Parameters], server_listener=self,
                                            context=self._context)
        self._events = inspector.node.create_subscription(ParameterEvent, "/parameter_events",
                                                          self._on_parameter_event, 10)

    @property
    def port(self) -> int:
        return self.server.port

    def watched(self) -> list[str]:
        """The ROS topics subscribed now (those some client watches)."""
        with self._lock:
            return sorted(self._watched)

    def close(self) -> None:
        self.server.stop()
        with self._lock:
            for subscription, _ in self._watched.values():
                self._inspector.node.destroy_subscription(subscription)
            self._watched.clear()
        self._inspector.node.destroy_subscription(self._events)

    # The server's listener (foxglove.websocket.ServerListener), called on the server's threads.

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        view, log_channel = self._views[channel.topic]
        with self._lock:
            if channel.topic not in self._watched:
                kind = message_class(view.ros_type)
                if kind is None:
                    raise RuntimeError(f"{view.ros_type} is not installed here (pip install -e '.[ros]')")
                subscription = self._inspector.node.create_subscription(
                    kind, channel.topic, functools.partial(self._forward, channel.topic, view, log_channel),
                    qos_profile_sensor_data)
                self._watched[channel.topic] = (subscription, set())
            self._watched[channel.topic][1].add(client.id)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            if channel.topic not in self._watched:
                return
            subscription, clients = self._watched[channel.topic]
            clients.discard(client.id)
            if not clients:
                del self._watched[channel.topic]
                self._inspector.node.destroy_subscription(subscription)

    def on_get_parameters(self, client: Client, param_names: list[str],
                          request_id: str | None = None) -> list[foxglove.Parameter]:
        """The named parameters, or every one where none is named (the app's Parameters panel)."""
        try:
            values = self._parameters.get(param_names or self._parameters.names())
        except (TimeoutError, KeyError) as error:
            self.server.publish_status(str(error).strip("'"), StatusLevel.Error)
            return []
        return [foxglove_parameter(name, value) for name, value in values.items()]

    def on_set_parameters(self, client: Client, parameters: list[foxglove.Parameter],
                          request_id: str | None = None) -> list[foxglove.Parameter]:
        """Each through the node's set_parameters; a refusal is a status message with the node's
        reason. Answers the parameters' values after the attempt (a refused one's unchanged)."""
        for parameter in parameters:
            value = parameter.get_value()
            if value is None:
                continue
            try:
                self._parameters.set(parameter.name, value)
            except (TimeoutError, ValueError) as error:
                self.server.publish_status(str(error), StatusLevel.Error)
        return self.on_get_parameters(client, [parameter.name for parameter in parameters], request_id)

    # ROS callbacks, on the inspector's thread.

    def _forward(self, topic: str, view: View, channel: LogChannel, message: Any) -> None:
        try:
            converted = view.convert(message)
        except ValueError as error:
            if topic not in self._refused:  # once per topic: a stream of the same refusal says nothing more
                self._refused.add(topic)
                self.server.publish_status(f"{topic}: {error}", StatusLevel.Warning)
            return
        channel.log(converted, log_time=header_stamp_ns(message.header))

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        if event.node != self.node_name:
            return
        changed = [*event.new_parameters, *event.changed_parameters]
        if changed:
            self.server.publish_parameter_values(
                [foxglove_parameter(item.name, RosParameter.from_parameter_msg(item).value) for item in changed])
