"""The node's parameters as rclpy sees them (:class:`DeclaredParameters`): declared with
descriptors (type, range, choices, read-only), integers given for doubles taken as doubles, and
unknown names refused or warned about with the closest known one."""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..serving.settings import PARAMETERS, SPECS, NodeSettings, ParameterSpec, as_declared_type, unknown_parameter


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """rclpy's descriptor of ``spec``: its description, read-only flag, choices and range."""
    described = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        described.additional_constraints = f"one of: {', '.join(spec.choices)}"
    if isinstance(spec.default, float) and spec.minimum is not None:
        described.floating_point_range = [FloatingPointRange(from_value=spec.minimum, to_value=spec.maximum)]
    elif isinstance(spec.default, int) and not isinstance(spec.default, bool) and spec.minimum is not None:
        described.integer_range = [IntegerRange(from_value=spec.minimum, to_value=spec.maximum, step=1)]
    return described


def as_declared_types(parameters: list[Parameter]) -> list[Parameter]:
    """An integer given for a double parameter becomes that double (at start-up from ``-p``/YAML
    and at runtime), instead of a type error."""
    converted = []
    for parameter in parameters:
        value = as_declared_type(parameter.name, parameter.value)
        converted.append(parameter if value is parameter.value else Parameter(parameter.name, value=value))
    return converted


class DeclaredParameters(Node):
    """The node's parameter declaration (a part of :class:`~hsm_ros.ros.node.HsmBehaviour`)."""

    def _declare_parameters(self) -> NodeSettings:
        """Declare every parameter of :data:`~hsm_ros.serving.settings.PARAMETERS` and hook the
        runtime checks; the settings the start-up values give."""
        self.add_pre_set_parameters_callback(self._before_set_parameters)  # runtime changes
        # Start-up values (-p, --params-file) are checked against the declared type without the
        # pre-set hook; rclpy keeps them in _parameter_overrides, its only view of them before
        # declaration, so the same conversion is applied there.
        overrides = self._parameter_overrides
        for parameter in as_declared_types([overrides[name] for name in SPECS if name in overrides]):
            overrides[parameter.name] = parameter
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, descriptor(spec))
        # rclpy ignores a start-up value of a parameter nobody declares (the qos_overrides.* are
        # declared with their topics, later).
        for name in sorted(overrides):
            if not self.has_parameter(name) and not name.startswith("qos_overrides."):
                self.get_logger().warning(f"ignoring unknown parameter {unknown_parameter(name, SPECS)}")
        return NodeSettings.from_values({spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS})

    def _before_set_parameters(self, parameters: list[Parameter]) -> list[Parameter]:
        """rclpy's pre-set hook: a parameter the node does not have is refused by name (rclpy's own
        refusal lists none), with the closest one the node has."""
        unknown = [parameter.name for parameter in parameters if not self.has_parameter(parameter.name)]
        if unknown:
            raise ParameterNotDeclaredException(", ".join(unknown_parameter(name, SPECS) for name in unknown))
        return as_declared_types(parameters)
