"""What the node asks of ROS: message classes, parameter descriptors, summed counters.

Message classes by type name (a missing package is one line naming it), the
descriptor of each parameter of the schema, and the counters /diagnostics adds up
across parameter changes.
"""

from __future__ import annotations

import importlib
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from ..config import ConfigError
from ..core.status import ros_parameter_kind


def msg_class(name: str):
    """Return the message class of a type name (ConfigError, one line, if not installed)."""
    pkg, _, cls = name.split("/")  # its form checked by the schema (TYPE_NAME)
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), cls)
    except AttributeError:
        raise ConfigError(f"type {name}: the ROS package {pkg} has no message {cls}; give a "
                          f"type it has (e.g. {pkg}/msg/...), as 'ros2 interface list' shows"
                          ) from None
    except ImportError:
        apt = "ros-jazzy-" + pkg.replace("_", "-")
        raise ConfigError(f"type {name} needs the ROS package {pkg}, which is not installed "
                          f"here (pip-only ROS has none): install {apt}, or use another "
                          "type") from None


def descriptor(spec) -> ParameterDescriptor:
    # statically typed (the default's type): `param describe` and `param get` agree.
    # A YAML `window_s: 2` (an integer) is made the double before it is declared or
    # set (node._as_declared), and the schema validates every value
    d = ParameterDescriptor(description=spec.describe(), read_only=spec.read_only)
    d.additional_constraints = f"type: {ros_parameter_kind(spec)}"
    if spec.unit:
        d.additional_constraints += f"; unit: {spec.unit}"
    if spec.choices:
        d.additional_constraints += "; one of: " + ", ".join(spec.choices)
    finite = (spec.lo is not None and math.isfinite(spec.lo) and spec.hi is not None
              and math.isfinite(spec.hi))
    if finite and spec.type is float and not spec.lo_open:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                     to_value=float(spec.hi), step=0.0)]
    elif finite and spec.type is int:
        d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi),
                                        step=1)]
    return d


def as_declared(param, spec):
    """Return an integer (or integer array) given for a double parameter as the double.

    rcl types a YAML ``window_s: 12`` as an integer; the parameter is declared a
    double, and must stay one (at start, and in ``ros2 param set``).
    """
    from rclpy.parameter import Parameter

    kind = ros_parameter_kind(spec)
    if kind == "double" and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if kind == "double_array" and param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def sum_counts(a: dict, b: dict) -> dict:
    """Add nested counters (ints, and dicts of counts by reason) key by key."""
    out = dict(b)
    for k, v in a.items():
        w = b.get(k)
        if isinstance(v, dict):
            out[k] = sum_counts(v, w if isinstance(w, dict) else {})
        elif isinstance(v, int) and isinstance(w, int):
            out[k] = v + w
        else:
            out[k] = v if w is None else w
    return out
