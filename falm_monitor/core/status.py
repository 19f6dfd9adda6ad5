"""ROS-free logic behind the node's outputs: diagnostics level, indicator layout, inputs.

Kept apart from :mod:`falm_monitor.ros.node` so it is tested without ROS. The output
topics themselves are listed once in :data:`falm_monitor.interfaces.OUTPUT_TOPICS`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ..config import MonitorConfig, ParamSpec
from ..estimator import INDICATOR_NAMES, Indicators
from ..estimator.records import FLAG_NAMES, INDICATORS, Level
from .result import DiagnosticsReport

# diagnostic_msgs/msg/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3

#: Labels of the ``falm/indicators`` Float64MultiArray, in order (flags as 0/1); also
#: the columns of the replay's indicators.csv.
INDICATOR_LABELS: tuple[str, ...] = ("t", *INDICATOR_NAMES)


def _float64_multiarray_prefix(labels: tuple[str, ...]) -> bytes:
    """Return the CDR bytes of a std_msgs/Float64MultiArray up to its first double.

    The layout (one dimension per label, size 1, stride 1, data_offset 0) and the
    data's length are the same for every sample; CDR aligns each field to its size,
    counted from the end of the 4-byte encapsulation header (little-endian CDR).
    """
    body = bytearray()

    def align(n: int) -> None:
        body.extend(b"\0" * (-len(body) % n))

    body += struct.pack("<I", len(labels))
    for label in labels:
        text = label.encode("utf-8") + b"\0"
        align(4)
        body += struct.pack("<I", len(text)) + text
        align(4)
        body += struct.pack("<II", 1, 1)
    align(4)
    body += struct.pack("<II", 0, len(labels))  # data_offset, then the data's length
    align(8)
    return b"\x00\x01\x00\x00" + bytes(body)


_INDICATORS_PREFIX = _float64_multiarray_prefix(INDICATOR_LABELS)
_INDICATORS_DATA = struct.Struct(f"<{len(INDICATOR_LABELS)}d")


def indicators_cdr(ind: Indicators) -> bytes:
    """Return the serialized ``falm/indicators`` message of one sample.

    Byte for byte what rclpy serializes from a Float64MultiArray with the labelled
    layout and :func:`indicator_vector`'s data (a test checks it); publishing these
    bytes skips rclpy's conversion of the fifteen-dimension layout from Python
    objects, which was most of the node's cost per sample (about 0.4 ms).
    """
    return _INDICATORS_PREFIX + _INDICATORS_DATA.pack(*ind)


_FLOAT64 = struct.Struct("<4sd")


def float64_cdr(value: float) -> bytes:
    """Return the serialized std_msgs/Float64 of ``value`` (the scalar topics)."""
    return _FLOAT64.pack(b"\x00\x01\x00\x00", value)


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
FRAME_REASONS = {"frame_mismatch": "state and reference frames differ and nothing relates "
                                    "them: publish TF, or set frame_policy / align",
                  "no_transform": "TF cannot relate the state and reference frames at the "
                                  "state's stamp (tf_tolerance_s)",
                  "no_tf2_msgs": "frames differ and TF is needed, but the tf2_msgs package is "
                                 "not installed: install ros-jazzy-tf2-msgs, or set "
                                 "frame_policy / align"}


#: the share of an input's messages lost (over a diagnostics period) above which
#: /diagnostics is WARN, and above which ERROR: the monitor then sees a fraction of
#: the navigation state, and what it computes is not what it claims to be
LOSS_WARN, LOSS_ERROR = 0.01, 0.25
#: above this share of wall time in its input callbacks the node's queues overflow
BUSY_WARN = 0.9


def loss_fraction(received: int, lost: int) -> float:
    """Return the share of messages lost: lost / (received + lost), 0 if none were."""
    return lost / (received + lost) if lost > 0 else 0.0


def monitor_status(config: MonitorConfig, last: Indicators | None, alarm: bool,
                   state_age_s: float | None, reference_age_s: float | None,
                   last_reason: str = "", aligner=None,
                   since_sample_s: float | None = None,
                   lost: dict[str, float] | None = None, busy: float = 0.0) -> Status:
    """Return the /diagnostics level of the monitor (REP 107 levels).

    The level is the monitor's level (OK 0, WARN 1 growth warning, ERROR 2 alarm),
    raised only where the monitor cannot see: ERROR when the frames cannot be
    related, STALE when an input is silent for ``stale_timeout_s`` (ages in seconds
    since its last message; None: never received), WARN when inputs arrive but no
    sample was made for ``stale_timeout_s`` (``since_sample_s``: every state
    rejected, the reason named). A raised alarm stays ERROR while the inputs are
    silent (the message says so): STALE would hide it from an aggregator, which
    ranks STALE above ERROR. ``lost``: each input's share of messages lost over
    the last period (:func:`loss_fraction`): WARN above :data:`LOSS_WARN`, ERROR
    above :data:`LOSS_ERROR`, the share named. ``busy``: the share of wall time
    in the input callbacks; above :data:`BUSY_WARN` the queues overflow, so the
    status is at least WARN. ``p_bound`` and every other figure are values, never
    a level of their own.
    """
    st = _status(config, last, alarm, state_age_s, reference_age_s, last_reason, aligner,
                 since_sample_s, lost)
    if busy > BUSY_WARN and st.level < WARN:
        return Status(WARN, f"busy {100 * busy:.0f} % of the time in its input callbacks: "
                            "messages are dropped from the queues (lower the input rate, or "
                            "publish_scalars false)")
    return st


def _status(config, last, alarm, state_age_s, reference_age_s, last_reason, aligner,
            since_sample_s, lost) -> Status:
    tmo = config.stale_timeout_s
    silent = ""
    for name, age in (("state", state_age_s), ("reference", reference_age_s)):
        if age is None:
            silent = f"no {name} received yet"
            break
        if age > tmo:
            silent = f"{name} silent for {age:.1f} s"
            break
    if alarm:
        return Status(ERROR, "transient-instability alarm raised" + (
            f" (latched; {silent}: no new samples)" if silent else ""))
    if silent:
        return Status(STALE, silent)
    if last_reason in FRAME_REASONS:
        return Status(ERROR, FRAME_REASONS[last_reason])
    role, share = max((lost or {"state": 0.0}).items(), key=lambda kv: kv[1])
    losing = (f"the {role} input lost {100 * share:.0f} % of its messages in the last "
              f"{config.diagnostics_period_s:g} s (header-stamp gaps): the monitor sees a "
              "fraction of them; lower the rate or raise qos_depth")
    if share > LOSS_ERROR:
        return Status(ERROR, losing)
    if last is not None and last.level == Level.WARNING:
        return Status(WARN, f"growth warning: alpha {last.alpha:.3g} 1/s, "
                            f"{last.alpha / last.alpha_se:.1f} standard errors above 0"
                      if last.alpha_se > 0 else "growth warning")
    if share > LOSS_WARN:
        return Status(WARN, losing)
    if last_reason == "aligning" and aligner is not None:
        extra = f" ({aligner.error})" if aligner.error else ""
        return Status(OK, f"fitting the alignment over align_s{extra}")
    if since_sample_s is not None and since_sample_s > tmo:
        why = f": the states are rejected ({last_reason})" if last_reason else ""
        return Status(WARN, f"no sample for {since_sample_s:.1f} s{why}")
    if last is not None and last.valid:
        return Status(OK, "nominal")
    return Status(OK, "window filling")


#: /diagnostics keys of the indicators: the name, with its unit where it has one
INDICATOR_KEYS: tuple[str, ...] = ("t [s]", *(f"{s.name} [{s.unit}]" if s.unit else s.name
                                              for s in INDICATORS))


def indicator_values(last: Indicators | None, alarm: bool) -> dict[str, str]:
    """Return the indicators' /diagnostics values, one key each (:data:`INDICATOR_KEYS`).

    ``level`` is always the monitor's level (0 before the first sample) and
    ``alarm`` the estimator's latched alarm, whatever the status level.
    """
    if last is None:
        return {"level": "0", "alarm": str(bool(alarm)).lower()}
    out = {}
    for key, spec_name, v in zip(INDICATOR_KEYS, ("t", *INDICATOR_NAMES), last):
        if spec_name in FLAG_NAMES:
            out[key] = str(bool(v)).lower()
        elif spec_name == "level":
            out[key] = str(int(v))
        else:
            out[key] = f"{v:.9g}"
    out["alarm"] = str(bool(alarm)).lower()
    return out


def diagnostic_values(report: DiagnosticsReport) -> dict[str, str]:
    """Return the /diagnostics key-values of one report (the node only publishes them).

    One key, one meaning: the indicators with their units (:func:`indicator_values`),
    then per input its figures, the pipeline's and estimator's counters since start,
    the association's latency, the alignment and the executor.
    """
    fig = report.figures
    values = indicator_values(report.last, fig.alarm)
    values["input.busy_fraction"] = f"{report.busy_fraction:.3f}"
    for role, f in report.inputs.items():
        values[f"input.{role}.age_s"] = "never" if f.age_s is None else f"{f.age_s:.3f}"
        values[f"input.{role}.dropped_estimated"] = str(f.dropped_estimated)
        values[f"input.{role}.stamp_jumps"] = str(f.stamp_jumps)
        values[f"input.{role}.message_lost"] = str(f.message_lost)
        values[f"input.{role}.qos_incompatible"] = str(f.qos_incompatible)
    values.update({f"pipeline.{k}": str(v) for k, v in fig.pipeline.items()})
    values["pipeline.last_rejection"] = report.last_rejection or "none"
    values.update({"association.wait_s": f"{fig.wait_s:g}",
                   "association.held_now": str(fig.held_now),
                   "association.latency_s": f"{fig.latency_s:.6f}",
                   "association.latency_max_s": f"{fig.latency_max_s:.6f}"})
    if fig.phase_changes is not None:
        values["pipeline.phase_changes"] = str(fig.phase_changes)
    if fig.phase_floor is not None:
        values["pipeline.phase"] = fig.phase_floor
    values.update({f"estimator.{k}": str(v) for k, v in fig.estimator.items()})
    if fig.alignment_text is not None:
        values["alignment"] = fig.alignment_text
    values["executor"] = report.executor
    return values


#: a gap in an input's stamps longer than this is a jump of its clock, not lost messages
MAX_OUTAGE_S = 60.0


class InputRate:
    """Counts messages an input probably lost: gaps in its header stamps.

    The period is the median of the last 32 stamp steps; a step longer than 1.5
    periods means ``round(step / period) - 1`` lost messages. Cheap, and it sees
    what the middleware's own message-lost event (where the rmw has one) does not:
    messages dropped from a full subscription queue (a flood overflows the queue
    in bursts: the messages kept come in runs, whose steps keep the period).

    A stamp that breaks the pattern (a gap, a step back, a jump beyond
    :data:`MAX_OUTAGE_S`) is held as a suspect until the next one says what it
    was: if the series goes on from the stamp before it, the suspect was one
    outlier (one stamp jump, no loss: a driver's stray stamp costs one event,
    never hundreds of phantom losses); if it goes on from the suspect, the gap was
    real (its losses counted) or the clock jumped (one jump). It cannot see a
    steady loss (every fourth message kept: the median step is four periods).
    """

    __slots__ = ("last", "steps", "dropped", "jumps", "received", "_suspect")

    def __init__(self) -> None:
        self.last: float | None = None
        self.steps: list[float] = []
        self.dropped = 0
        self.jumps = 0
        self.received = 0  # messages with a stamp
        self._suspect: float | None = None

    def _period(self) -> float | None:
        return sorted(self.steps)[len(self.steps) // 2] if len(self.steps) >= 8 else None

    def _normal(self, d: float, slots: float = 1.5) -> bool:
        """Whether a step continues the series (no gap, not back, not a jump).

        ``slots``: periods a step may span (2.5 past a stray stamp, which took one).
        """
        period = self._period()
        return 0.0 <= d <= (slots * period if period is not None else MAX_OUTAGE_S)

    def _take(self, d: float) -> None:
        """Count a normal step into the period's history."""
        if d > 0.0:
            self.steps.append(d)
            if len(self.steps) > 32:
                del self.steps[0]

    def _confirm(self, suspect: float) -> None:
        """Take the suspect as real: a gap (its losses) or a jump of the clock."""
        d = suspect - self.last
        period = self._period()
        if 0.0 < d <= MAX_OUTAGE_S and period is not None:
            self.dropped += max(int(round(d / period)) - 1, 0)
            self._take(d)
        else:
            self.jumps += 1
        self.last = suspect

    def add(self, t: float | None) -> None:
        """Take a message's header stamp (None: the type has none)."""
        if t is None or t != t:
            return
        self.received += 1
        if self.last is None:
            self.last = t
            return
        suspect = self._suspect
        if suspect is not None:
            self._suspect = None
            if self._normal(t - self.last, 2.5) and not self._normal(t - suspect):
                self.jumps += 1  # one stray stamp; the series goes on from before it
                self.last = t
                return
            self._confirm(suspect)  # real: the series goes on from it (or, unclear, as came)
        d = t - self.last
        if self._normal(d):
            self._take(d)
            self.last = t
        else:
            self._suspect = t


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
