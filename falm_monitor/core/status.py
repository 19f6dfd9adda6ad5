"""ROS-free logic behind the node's outputs: diagnostics level, indicator layout, inputs.

Kept apart from :mod:`falm_monitor.ros.node` so it is tested without ROS. The output
topics themselves are listed once in :data:`falm_monitor.interfaces.OUTPUT_TOPICS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import MonitorConfig, ParamSpec
from ..estimator import INDICATOR_NAMES, Indicators
from ..estimator.records import Level

# diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}

#: Labels of the ``falm/indicators`` Float64MultiArray, in order (flags as 0/1); also
#: the columns of the replay's indicators.csv.
INDICATOR_LABELS: tuple[str, ...] = ("t", *INDICATOR_NAMES)


def indicator_vector(ind: Indicators) -> list[float]:
    """Return the ``falm/indicators`` data of one sample (labels: :data:`INDICATOR_LABELS`).

    The record is the table's order (:class:`~..estimator.Indicators`); flags and
    the level as 0.0/1.0/2.0.
    """
    return list(map(float, ind))


@dataclass(frozen=True)
class Status:
    level: int
    message: str


# why the last state made no sample -> the diagnostics it calls for
_FRAME_REASONS = {"frame_mismatch": "state and reference frames differ and nothing relates "
                                    "them: publish TF, or set frame_policy / align",
                  "no_transform": "TF cannot relate the state and reference frames at the "
                                  "state's stamp (tf_tolerance_s)",
                  "no_tf2_msgs": "frames differ and TF is needed, but the tf2_msgs package is "
                                 "not installed: install ros-jazzy-tf2-msgs, or set "
                                 "frame_policy / align"}


def monitor_status(config: MonitorConfig, last: Indicators | None, alarm: bool,
                   state_age_s: float | None, reference_age_s: float | None,
                   last_reason: str = "", aligner=None) -> Status:
    """Return the /diagnostics level of the monitor.

    STALE: no state or no reference within ``stale_timeout_s`` (ages in seconds
    since the last message; None: never received). ERROR: the alarm is raised,
    or the frames cannot be related (no indicators are computed). WARN: the
    last valid sample is above the amplitude floor with ``p_bound`` above
    ``warn_p_bound`` (elevated risk, not yet an alarm), or the last state made
    no sample for another reason (named). OK otherwise.
    """
    tmo = config.stale_timeout_s
    for name, age in (("state", state_age_s), ("reference", reference_age_s)):
        if age is None:
            return Status(STALE, f"no {name} received yet")
        if age > tmo:
            return Status(STALE, f"{name} silent for {age:.1f} s")
    if alarm:
        return Status(ERROR, "transient-instability alarm raised")
    if last is not None and last.level == Level.WARNING:
        return Status(WARN, f"growth warning: alpha {last.alpha:.3g} 1/s, "
                            f"{last.alpha / last.alpha_se:.1f} standard errors above 0"
                      if last.alpha_se > 0 else "growth warning")
    if last_reason in _FRAME_REASONS:
        return Status(ERROR, _FRAME_REASONS[last_reason])
    if last_reason == "aligning" and aligner is not None:
        extra = f" ({aligner.error})" if aligner.error else ""
        return Status(OK, f"fitting the alignment over align_s{extra}")
    if last_reason:
        return Status(WARN, f"the last state made no sample: {last_reason}")
    if last is not None and last.valid:
        floor = config.estimator.amplitude_floor
        above = floor <= 0 or last.log_norm > math.log(floor)
        if above and last.p_bound > config.warn_p_bound:
            return Status(WARN, f"elevated transient risk: p_bound {last.p_bound:.3g}, "
                                f"alpha {last.alpha:.3g} 1/s")
        return Status(OK, "nominal")
    return Status(OK, "window filling")


#: a gap in an input's stamps longer than this is a jump of its clock, not lost messages
MAX_OUTAGE_S = 60.0


class InputRate:
    """Counts messages an input probably lost: gaps in its header stamps.

    The period is the median of the last 32 stamp steps; a step longer than 1.5
    periods counts ``round(step / period) - 1`` lost messages. Cheap, and it
    sees what the middleware's own message-lost event (where the rmw has one)
    does not: messages dropped from a full subscription queue. A step longer
    than :data:`MAX_OUTAGE_S`, or back in time, is a jump of the stamps (one
    stamp of 0, a clock reset), not a loss: counted in ``jumps``, and the
    steps next to it are not periods. It cannot see a steady loss (every
    fourth message kept: the median step is four periods); the node's busy
    fraction says when its queues overflow.
    """

    def __init__(self) -> None:
        self.last: float | None = None
        self.steps: list[float] = []
        self.dropped = 0
        self.jumps = 0

    def add(self, t: float | None) -> None:
        """Take a message's header stamp (None: the type has none)."""
        if t is None or t != t:
            return
        if self.last is not None:
            d = t - self.last
            if d > MAX_OUTAGE_S or d < 0.0:
                self.jumps += 1
            elif d > 0.0:
                if len(self.steps) >= 8:
                    period = sorted(self.steps)[len(self.steps) // 2]
                    if d > 1.5 * period:
                        self.dropped += max(int(round(d / period)) - 1, 0)
                self.steps.append(d)
                if len(self.steps) > 32:
                    del self.steps[0]
        self.last = t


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
