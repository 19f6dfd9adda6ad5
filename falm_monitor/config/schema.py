"""The schema: every tunable, with its unit, range and description.

:class:`EstimatorConfig` (the estimator and its alarm) and
:class:`MonitorConfig` (topics, types, components, frames, QoS: what the node
and the replay add), and the relations between parameters.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..interfaces import (
    COMPONENTS,
    MESSAGE_TYPES,
    AlignMode,
    ExecutorKind,
    FramePolicy,
    GrowthCondition,
    Reliability,
    TimeSource,
    TwistFrame,
    values_of,
)
from .params import ConfigError, ParamSpec, Validated, param, shown, specs_of
from .phases import phase_floors
from .weights import element_weights, reach_of, weight_matrix

GROWTH_CONDITIONS = values_of(GrowthCondition)
#: the form of a ROS 2 message type name (a package, msg, a CamelCase name)
TYPE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*/msg/[A-Z][A-Za-z0-9]*")
LN_DBL_MAX = math.log(1.7976931348623157e308)
#: No navigation state comes faster: a window that needs more never fills.
MAX_RATE_HZ = 1e4


#: parameters an earlier version had, with what replaced them: a parameter file that
#: still sets one is read with a note (config.files), a live set or --set is refused
RETIRED: dict[str, str] = {
    "warn_p_bound": "p_bound is a value on /diagnostics, never a second level; the status "
                    "level is the monitor's level",
}

@dataclass(frozen=True)
class EstimatorConfig(Validated):
    """Parameters of :class:`falm_monitor.estimator.TransientEstimator` (theory.md s.4).

    All fields have defaults: ``EstimatorConfig()`` works and
    ``EstimatorConfig(window_s=1.0, p=2)`` overrides. Values are checked on
    construction; a bad one raises :class:`ConfigError` naming the parameter.
    Ranges exclude values that would make monitoring impossible (an infinite
    window, a duplicate interval longer than the window, ...).
    """

    window_s: float = param(
        10.0, "sliding time window of ln||dX|| for alpha and beta (longer than the "
        "navigation error's wander, so the early warning can tell growth from it)", unit="s",
        lo=1e-3, hi=1e6,
    )
    p: float = param(
        2.0, "order of the l_p norm of dX (1, 2, inf or any p >= 1)", lo=1.0, hi=math.inf
    )
    eps: float = param(
        1e-12, "floor of ||dX|| before the logarithm (counted as 'floored')", unit="dX units",
        lo=0.0, lo_open=True, hi=1e3,
    )
    min_samples: int = param(10, "samples the window needs before indicators are valid",
                             lo=3, hi=1_000_000)
    alpha_resolution: float = param(
        1e-7, "|alpha| below this reads as 0, so rounding noise of a constant log norm "
        "(a floored or fixed dX) never counts as growth", unit="1/s", lo=0.0, hi=1e3,
    )
    beta_min: float = param(
        1e-9, "floor of beta in j_risk and p_bound", unit="1/s", lo=0.0, lo_open=True, hi=1e6
    )
    horizon_s: float = param(
        1.0, "horizon H of the Chernoff bound p_bound", unit="s", lo=0.0, lo_open=True, hi=1e6
    )
    v_min: float = param(
        0.1, "speed floor of the velocity-normalised alpha_norm", unit="m/s", lo=0.0,
        lo_open=True, hi=1e6,
    )
    max_gap_s: float = param(
        0.5, "a gap between samples longer than this resets the window (inf: never)",
        unit="s", lo=0.0, lo_open=True, hi=math.inf,
    )
    late_tolerance_s: float = param(
        0.5, "a state stamped at most this long before the previous one is late: dropped "
        "and counted (late_t); further back the window resets (bag loop, sim reset)",
        unit="s", lo=0.0, hi=math.inf,
    )
    min_dt_s: float = param(
        1e-9, "samples closer in time than this to the previous one are duplicates", unit="s",
        lo=0.0, lo_open=True, hi=1.0,
    )
    amplitude_floor: float = param(
        1.0, "||dX|| at or below this never alarms (tracking-noise gate)", unit="dX units",
        lo=0.0, hi=1e9,
    )
    amplitude_limit: float = param(
        0.0, "||dX|| above this has diverged: alarm whatever the growth (0: "
        "divergence_factor times amplitude_floor)", unit="dX units", lo=0.0, hi=1e9,
    )
    divergence_factor: float = param(
        3.0, "with amplitude_limit 0, the divergence limit in amplitude floors (with weights "
        "1/tolerance: three tolerances); 0: no divergence alarm", lo=0.0, hi=1e6,
    )
    alpha_threshold: float = param(
        0.05, "growth condition: alpha above this", unit="1/s", lo=-1e6, hi=1e6
    )
    p_max: float = param(
        0.5, "growth condition: p_bound above this", lo=0.0, hi=1.0
    )
    growth_condition: str = param(
        "alpha", "which growth test the alarm applies", choices=GROWTH_CONDITIONS
    )
    hold_s: float = param(
        0.2, "the alarm condition must hold this long before the alarm is raised", unit="s",
        lo=0.0, hi=1e6,
    )
    clear_s: float = param(
        1.0, "the alarm clears once ||dX|| has been back within amplitude_floor and not "
        "growing this long (inf: latch)", unit="s", lo=0.0, hi=math.inf,
    )
    warning_sigma: float = param(
        4.0, "early warning: alpha more than this many standard errors of its window slope "
        "above 0 (0: no warning)", lo=0.0, hi=1e3,
    )
    warning_floor: float = param(
        0.25, "early warning: only with ||dX|| above this (below amplitude_floor, so it "
        "warns first)", unit="dX units", lo=0.0, hi=1e9,
    )
    noise_corr_s: float = param(
        0.0, "optional floor on the navigation error's correlation time: the early "
        "warning's standard error counts the samples as at least this correlated (0: "
        "what the data show, noise_pool_s)", unit="s", lo=0.0, hi=1e6,
    )
    noise_pool_s: float = param(
        300.0, "the early warning learns the error's variance and correlation from the "
        "windows of about this long a past (0: each window alone; until then it assumes "
        "the most correlated error a window admits)", unit="s", lo=0.0, hi=math.inf,
    )
    phase_settle_s: float = param(
        5.0, "after a guidance phase change (phase_topic) nothing raises the alarm this "
        "long (its transient is not instability), nor warns unless the slope test does",
        unit="s", lo=0.0, hi=1e6,
    )
    phase_settle_divergence: bool = param(
        True, "the settling after a phase change silences the divergence limit too (false: "
        "the limit applies through it, as one calibrated on nominal flight, gates included)")
    phase_settle_limit: float = param(
        0.0, "while a phase change settles, ||dX|| above this alarms (the gates' own "
        "divergence limit: falm calibrate --phase-floors); 0: the settling silences the "
        "limit", unit="dX units", lo=0.0, hi=1e9)
    phase_floors: str = param(
        "", "amplitude floors of guidance phases of their own, 'name=floor, ...' (the "
        "std_msgs/String text of phase_topic); the divergence limit is divergence_factor "
        "times the phase's floor; other phases, and before the first phase message: "
        "amplitude_floor", unit="dX units")

    @property
    def warning_clear_s(self) -> float:
        """How long a raised warning's evidence must be absent before it clears.

        ``clear_s``, but at least ``window_s``: the evidence is a window's slope,
        which changes sign on that time scale (alarm.warning_evidence).
        """
        return max(float(self.clear_s), float(self.window_s))

    @property
    def log_limit(self) -> float:
        """Ln of the divergence limit (+inf: no divergence alarm)."""
        return self.log_limit_at(self.amplitude_floor)

    def log_limit_at(self, floor: float) -> float:
        """Ln of the divergence limit over an amplitude floor ``floor`` (a phase's)."""
        if self.amplitude_limit > 0:
            return math.log(self.amplitude_limit)
        if self.divergence_factor > 0 and floor > 0:
            return math.log(self.divergence_factor * floor)
        return math.inf

    @property
    def floors_by_phase(self) -> dict[str, float]:
        """``phase_floors`` read: {phase name: amplitude floor} (config.phases)."""
        return phase_floors(self.phase_floors)

    @property
    def all_floors(self) -> list[float]:
        """Every amplitude floor that can be in force: amplitude_floor and the phases'."""
        return [self.amplitude_floor, *self.floors_by_phase.values()]

    def never_grows(self) -> str:
        """Why the growth condition can never hold ('' if it can): one line.

        The rule "can never alarm" (doc/alarm.md): with ``p_bound`` in
        the condition, ``p_max`` 1 is never exceeded (p_bound <= 1); a growth
        rate at the threshold (or at ``alpha_resolution``, below which alpha
        reads 0) sustained over the window and the hold raises ln||dX|| by
        ``alpha (window_s + hold_s)``; from the amplitude floor that must stay
        below the largest double's logarithm.
        """
        mode = GrowthCondition(self.growth_condition)
        p_dead = (f"p_bound never exceeds p_max = {self.p_max:g}; p_max below 1"
                  if self.p_max >= 1.0 else "")
        rate = max(self.alpha_threshold, self.alpha_resolution)
        rise = rate * (self.window_s + self.hold_s)
        room = LN_DBL_MAX - math.log(max(*self.all_floors, self.eps))
        a_dead = (f"alpha > {rate:g}/s for window_s + hold_s = {self.window_s + self.hold_s:g}"
                  f" s is ||dX|| x e^{rise:.3g}; lower alpha_threshold, alpha_resolution, "
                  "hold_s" if rise > room else "")
        dead = {GrowthCondition.ALPHA: a_dead, GrowthCondition.P_BOUND: p_dead,
                GrowthCondition.ALPHA_OR_P_BOUND: a_dead and p_dead and f"{a_dead}; {p_dead}",
                GrowthCondition.ALPHA_AND_P_BOUND: a_dead or p_dead}[mode]
        return f"'{mode.value}' growth: {dead}" if dead else ""

    def _check_relations(self) -> None:
        if self.amplitude_floor > 0 and self.eps >= self.amplitude_floor:
            raise ConfigError(
                f"parameter 'eps' = {self.eps!r} must be below 'amplitude_floor' = "
                f"{self.amplitude_floor!r}: below eps ||dX|| reads as eps, growth there is "
                "invisible")
        if self.phase_settle_limit > 0 and not self.phase_settle_divergence:
            raise ConfigError("parameter 'phase_settle_limit': with phase_settle_divergence "
                              "false the divergence limit applies through the settling; "
                              "set phase_settle_limit 0, or phase_settle_divergence true")
        if 0 < self.phase_settle_limit <= self.eps:
            raise ConfigError(f"parameter 'phase_settle_limit' = {self.phase_settle_limit!r} "
                              f"must exceed eps = {self.eps!r} (or be 0)")
        for name, floor in self.floors_by_phase.items():  # the same two rules, per phase
            if self.eps >= floor:
                raise ConfigError(f"parameter 'phase_floors': the floor of phase {shown(name)}, "
                                  f"{floor:g}, must exceed eps = {self.eps!r}")
            if self.amplitude_limit and self.amplitude_limit <= floor:
                raise ConfigError(f"parameter 'phase_floors': the floor of phase {shown(name)}, "
                                  f"{floor:g}, must be below amplitude_limit = "
                                  f"{self.amplitude_limit!r} (or set amplitude_limit 0)")
        why = self.never_grows()
        if why:
            raise ConfigError(("can never alarm (no divergence limit): " if self.log_limit ==
                               math.inf else "the growth alarm can never rise: ") + why)
        if 0 < self.divergence_factor <= 1.0:
            raise ConfigError(
                f"parameter 'divergence_factor' = {self.divergence_factor!r} must exceed 1 "
                "(the limit lies beyond the amplitude floor) or be 0 to disable")
        if self.amplitude_limit and self.amplitude_limit <= self.amplitude_floor:
            raise ConfigError(
                f"parameter 'amplitude_limit' = {self.amplitude_limit!r} must exceed "
                f"'amplitude_floor' = {self.amplitude_floor!r} (or be 0 to disable)"
            )
        if (self.min_samples - 1) / self.window_s > MAX_RATE_HZ:
            raise ConfigError(
                f"parameter 'min_samples' = {self.min_samples}: that many samples in window_s = "
                f"{self.window_s:g} s need over {MAX_RATE_HZ:g} Hz, so the window never fills")
        if (self.min_samples - 1) * self.min_dt_s > self.window_s:
            raise ConfigError(
                f"parameter 'min_dt_s' = {self.min_dt_s!r}: {self.min_samples} samples at "
                f"least that far apart never fit in window_s = {self.window_s!r}"
            )
        if self.max_gap_s < max(self.min_dt_s, 1.0 / MAX_RATE_HZ):
            # every step is a duplicate (< min_dt_s) or a gap that resets (> max_gap_s)
            raise ConfigError(
                f"parameter 'max_gap_s' = {self.max_gap_s!r}: every step between samples "
                f"is a duplicate (below min_dt_s = {self.min_dt_s!r}) or a gap, so the window "
                f"never fills; give more than {max(self.min_dt_s, 1.0 / MAX_RATE_HZ):g} s")


FRAME_POLICIES = values_of(FramePolicy)
ALIGNMENTS = values_of(AlignMode)


@dataclass(frozen=True)
class MonitorConfig(Validated):
    """Everything the node and the replay need: topics, types, perturbation, estimator.

    ``estimator`` holds the :class:`EstimatorConfig`; its fields are flattened
    into the same namespace as the others in ROS parameters and YAML.
    """

    state_topic: str = param("state", "navigation state topic (relative, remappable)",
                             read_only=True)
    reference_topic: str = param("reference", "reference (guidance) topic", read_only=True)
    state_type: str = param("nav_msgs/msg/Odometry", "message type of the state topic",
                            choices=MESSAGE_TYPES, read_only=True)
    reference_type: str = param("nav_msgs/msg/Odometry", "message type of the reference topic",
                                choices=MESSAGE_TYPES, read_only=True)
    state_tf_child: str = param(
        "", "child frame whose pose is the state, when state_type is tf2_msgs/msg/TFMessage",
        read_only=True)
    reference_tf_child: str = param(
        "", "child frame whose pose is the reference, when reference_type is "
        "tf2_msgs/msg/TFMessage", read_only=True)
    components: list = param(
        ["position", "velocity"],
        "perturbation components, in order: position, velocity, attitude, angular_rate, array",
        choices=COMPONENTS, item=str,
    )
    weights: list = param(
        [1.0],
        "one value (all elements), one per component, one per element, or n*n values: a "
        "full matrix W row by row (S^(-1/2) of the nominal covariance S: falm calibrate); "
        "dX = W (state - reference); 1/tolerance makes ||dX|| = 1 the tolerance",
        item=float, lo=-1e12, hi=1e12,
    )
    array_indices: list = param(
        [0], "Float64MultiArray element indices used by the 'array' component", item=int,
        lo=0, hi=1_000_000,
    )
    planar: bool = param(
        False, "compare in the x-y plane only: x, y, vx, vy, heading, yaw rate (wheeled "
        "robots); alignment fits a planar transform")
    phase_topic: str = param(
        "", "optional topic that marks guidance phase changes (gain steps, re-targeting): a "
        "message whose payload differs from the last one's is a change (any type; "
        "phase_floors name phases by std_msgs/String text)",
        read_only=True)
    phase_type: str = param(
        "std_msgs/msg/String", "message type of phase_topic (the node subscribes to it; the "
        "replay compares payloads, whatever the type)", read_only=True)
    twist_frame: str = param(
        "child", "frame of nav_msgs/Odometry's twist: child (REP 105: child_frame_id, rotated "
        "into the pose frame before comparing) or header (publishers that put it in the pose "
        "frame)", choices=values_of(TwistFrame))
    frame_policy: str = param(
        "check", "check: never compare state and reference given in different frames without "
        "a transform or an alignment; ignore: compare them as they are", choices=FRAME_POLICIES)
    target_frame: str = param(
        "", "frame in which dX is formed, via TF (empty: the state's frame)")
    tf_tolerance_s: float = param(
        0.1, "a transform is used this far beyond its newest (or before its oldest) sample, "
        "held, never extrapolated", unit="s", lo=0.0, hi=1e6)
    tf_buffer_s: float = param(
        10.0, "how much TF history is kept for interpolation", unit="s", lo=0.0,
        lo_open=True, hi=1e6)
    align: str = param(
        "none", "fit the state (an estimate) to the reference (ground truth) before comparing: "
        "none, origin (first pose), se3 or sim3 (Umeyama)", choices=ALIGNMENTS)
    align_s: float = param(
        0.0, "seconds from the start of the overlap used to fit the alignment (0: all of it "
        "offline; the node needs a positive value)", unit="s", lo=0.0, hi=1e9)
    state_time_offset_s: float = param(
        0.0, "added to every state stamp (a state log stamped from 0 against epoch stamps)",
        unit="s", lo=-1e12, hi=1e12)
    reference_timeout_s: float = param(
        0.5, "a reference older than this makes no sample (counted 'stale_reference')",
        unit="s", lo=0.0, lo_open=True, hi=math.inf,
    )
    reference_wait_s: float = param(
        1.5, "a state is held until a reference stamped at or after it arrives, then "
        "compared with the reference interpolated at its stamp; it waits at most this long "
        "(at most window_s), then is extrapolated or rejected; the alarm's extra latency",
        unit="s", lo=0.0, hi=3600.0,
    )
    max_extrapolation_s: float = param(
        0.2, "a state whose wait ran out is compared with the reference extrapolated at "
        "most this far (counted 'extrapolated'; beyond it 'beyond_extrapolation')",
        unit="s", lo=0.0, hi=1e6,
    )
    reference_buffer_s: float = param(
        2.0, "how much reference history is kept for interpolation", unit="s", lo=0.0,
        lo_open=True, hi=1e6,
    )
    time_source: str = param(
        "header", "time stamp of a sample: message header stamp or receive time",
        choices=values_of(TimeSource),
    )
    qos_reliability: str = param(
        "best_effort", "reliability of the two subscriptions (best_effort accepts both); "
        "qos_overrides./TOPIC.subscription.reliability (and durability, history, depth) "
        "override it per input, never contradicting it",
        choices=values_of(Reliability), read_only=True,
    )
    qos_depth: int = param(100, "history depth of the two subscriptions (100 ms of a 1 kHz "
                           "input)", lo=1, hi=100_000, read_only=True)
    publish_scalars: bool = param(
        True, "also publish alpha, beta, j_risk, p_bound and log_norm as Float64 topics of "
        "their own; false: only falm/indicators, which carries them all (each publish costs "
        "rclpy about 0.1 ms, the node's limit at input rates near 1 kHz; the replay's output "
        "bag always has them)", read_only=True)
    publish_rate_hz: float = param(
        10.0, "the scalar topics (alpha, beta, j_risk, p_bound, log_norm) are published at "
        "most this often, on the state stamps (0: every sample); every sample is still "
        "computed, falm/indicators carries each one, falm/level and falm/alarm publish at "
        "once on a change", unit="Hz", lo=0.0, hi=1e6, read_only=True)
    executor: str = param(
        "auto", "the rclpy executor of monitor_node: events (rclpy.experimental."
        "EventsExecutor, far cheaper per message), single_threaded, or auto (events where "
        "rclpy has it)", choices=values_of(ExecutorKind), read_only=True)
    diagnostics_period_s: float = param(
        1.0, "period of /diagnostics (also when held states whose wait ran out are decided "
        "while every input is silent)", unit="s", lo=0.01, hi=3600.0, read_only=True
    )
    stale_timeout_s: float = param(
        1.0, "inputs silent this long make /diagnostics STALE", unit="s", lo=0.0, lo_open=True,
        hi=math.inf,
    )
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    def _check_relations(self) -> None:
        if not self.components:
            raise ConfigError("parameter 'components': at least one component is needed")
        if len(set(self.components)) != len(self.components):
            raise ConfigError(f"parameter 'components' repeats a component: "
                              f"{shown(self.components)}")
        if not self.weights:
            raise ConfigError("parameter 'weights': at least one weight is needed")
        if weight_matrix(self) is None:  # the per-element forms (a matrix: its own rule)
            if any(w < 0 for w in self.weights):
                raise ConfigError(f"parameter 'weights': {shown(self.weights)} has a negative "
                                  "weight (only a full matrix may have negative entries)")
            if not any(w > 0 for w in self.weights):
                raise ConfigError("parameter 'weights': at least one weight must be > 0 "
                                  "(dX would be 0 always)")
        for role in ("state", "reference"):
            if (getattr(self, f"{role}_type") == "tf2_msgs/msg/TFMessage"
                    and not getattr(self, f"{role}_tf_child")):
                raise ConfigError(f"parameter '{role}_tf_child': {role}_type is "
                                  "tf2_msgs/msg/TFMessage, so name the child frame to read")
        if self.align != AlignMode.NONE and self.target_frame:
            raise ConfigError("parameters 'align' and 'target_frame': an alignment compares in "
                              "the reference's frame; set one of them")
        if not isinstance(self.estimator, EstimatorConfig):
            raise ConfigError("parameter 'estimator' must be an EstimatorConfig")
        element_weights(self)
        est = self.estimator
        if not TYPE_NAME.fullmatch(self.phase_type):
            raise ConfigError(f"parameter 'phase_type': {shown(self.phase_type)} is not a message "
                              "type 'package/msg/Name' (e.g. std_msgs/msg/String)")
        if est.phase_floors and not self.phase_topic:
            raise ConfigError("parameter 'phase_floors': phases are read from phase_topic; "
                              "set phase_topic, or clear phase_floors")
        if est.phase_floors and self.phase_type != "std_msgs/msg/String":
            raise ConfigError(f"parameter 'phase_floors': phases are named by std_msgs/String "
                              f"text, phase_type is {shown(self.phase_type)}; clear "
                              "phase_floors or publish the phase as a String")
        reach = reach_of(self)
        top = max(est.all_floors)
        if reach <= max(top, est.eps):
            what = "amplitude_floor" if top == est.amplitude_floor else "a phase_floors floor"
            raise ConfigError(
                f"can never alarm: with these weights ||dX|| reaches at most {reach:.3g} (errors "
                f"of 4e8 m, 1e5 m/s, pi rad), not {what} = {top:g}; "
                "raise the weights (lower the tolerances)")

    # -- flat views ---------------------------------------------------------------
    def to_flat(self) -> dict[str, Any]:
        """All parameters as one flat mapping (ROS parameter names)."""
        out = {s.name: getattr(self, s.name) for s in specs_of(MonitorConfig)}
        out.update({s.name: getattr(self.estimator, s.name) for s in specs_of(EstimatorConfig)})
        return out

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], base: MonitorConfig | None = None
                  ) -> MonitorConfig:
        """Build from flat parameter names, over ``base`` (defaults if None).

        Raises:
            ConfigError: an unknown name (with the nearest known one), or a bad value.
        """
        base = base or cls()
        mon_names = {s.name for s in specs_of(MonitorConfig)}
        est_names = {s.name for s in specs_of(EstimatorConfig)}
        retired = [k for k in values if k in RETIRED]
        if retired:
            raise ConfigError(f"parameter '{retired[0]}' is retired: {RETIRED[retired[0]]}; "
                              "remove it")
        unknown = [k for k in values if k not in mon_names | est_names]
        if unknown:
            k = unknown[0]
            near = difflib.get_close_matches(k, sorted(mon_names | est_names), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ConfigError(f"unknown parameter {shown(str(k))}{hint}")
        est = dataclasses.replace(
            base.estimator, **{k: v for k, v in values.items() if k in est_names}
        )
        return dataclasses.replace(
            base, estimator=est, **{k: v for k, v in values.items() if k in mon_names}
        )

    def with_values(self, **values: Any) -> MonitorConfig:
        """Return a copy with some flat parameters replaced (validated)."""
        return MonitorConfig.from_flat(values, base=self)


def parameter_specs() -> list[ParamSpec]:
    """Return the whole schema, flat: monitor parameters first, then the estimator's."""
    return specs_of(MonitorConfig) + specs_of(EstimatorConfig)


