"""ROS-free logic behind the node's outputs: diagnostics level, indicator layout.

Kept apart from :mod:`falm_monitor.node` so it is tested without ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import MonitorConfig, ParamSpec
from .estimator import INDICATOR_NAMES, Indicators

# diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}

#: Labels of the ``falm/indicators`` Float64MultiArray, in order (bools as 0/1).
INDICATOR_LABELS: tuple[str, ...] = ("t", *INDICATOR_NAMES)


def indicator_vector(ind: Indicators) -> list[float]:
    """Return the ``falm/indicators`` data of one sample (labels: :data:`INDICATOR_LABELS`)."""
    return [ind.t, ind.log_norm, ind.alpha_inst, ind.alpha, ind.alpha_norm, ind.beta,
            ind.j_risk, ind.p_bound, ind.instability_frequency, ind.cumulative_instability,
            1.0 if ind.alarm else 0.0, 1.0 if ind.valid else 0.0]


@dataclass(frozen=True)
class Status:
    level: int
    message: str


def monitor_status(config: MonitorConfig, last: Indicators | None, alarm: bool,
                   state_age_s: float | None, reference_age_s: float | None) -> Status:
    """Return the /diagnostics level of the monitor.

    STALE: no state or no reference within ``stale_timeout_s`` (ages in seconds
    since the last message; None: never received). ERROR: the alarm is raised.
    WARN: the last valid sample is above the amplitude floor with ``p_bound``
    above ``warn_p_bound`` (elevated risk, not yet an alarm). OK otherwise.
    """
    tmo = config.stale_timeout_s
    for name, age in (("state", state_age_s), ("reference", reference_age_s)):
        if age is None:
            return Status(STALE, f"no {name} received yet")
        if age > tmo:
            return Status(STALE, f"{name} silent for {age:.1f} s")
    if alarm:
        return Status(ERROR, "transient-instability alarm raised")
    if last is not None and last.valid:
        floor = config.estimator.amplitude_floor
        above = floor <= 0 or last.log_norm > math.log(floor)
        if above and last.p_bound > config.warn_p_bound:
            return Status(WARN, f"elevated transient risk: p_bound {last.p_bound:.3g}, "
                                f"alpha {last.alpha:.3g} 1/s")
        return Status(OK, "nominal")
    return Status(OK, "window filling")


def ros_parameter_kind(spec: ParamSpec) -> str:
    """'double', 'integer', 'string', 'bool', or '<kind>_array' for a list parameter."""
    if spec.type is list:
        item = spec.item or float
        return {float: "double_array", int: "integer_array", str: "string_array"}[item]
    return {float: "double", int: "integer", str: "string", bool: "bool"}[spec.type]


def ros_default(spec: ParamSpec):
    """Return the default in the form rclpy declares (lists as lists of the item type)."""
    if spec.type is list:
        return list(spec.default)
    return spec.default
