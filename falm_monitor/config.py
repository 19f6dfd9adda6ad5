"""One parameter schema for the estimator, the node, the replay and the YAML file.

Every tunable of the project is a field of :class:`EstimatorConfig` (the
streaming estimator of theory.md section 4) or :class:`MonitorConfig` (topics,
message types, perturbation components: what the node and the replay need on top
of the estimator). Each field carries its unit, range and a one-line description
in ``dataclasses.field(metadata=...)``; :func:`parameter_specs` turns that into
the list the node declares as ROS parameters, the replay turns into options, and
:func:`load_config` reads from a ROS 2 parameter file::

    falm_monitor:            # or /** or /<namespace>/falm_monitor
      ros__parameters:
        window_s: 2.0
        components: [position, velocity]

Parameter names are flat (``window_s``, not ``estimator.window_s``) so that
``ros2 param set /falm_monitor window_s 1.0`` works as a user expects.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import FalmError
from .interfaces import COMPONENTS, MESSAGE_TYPES, GrowthCondition

NODE_NAME = "falm_monitor"

# An echoed value is cut short: a YAML file with anchors can expand to gigabytes
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 6
_REPR.maxlevel = 2
_INF_WORDS = {"inf": math.inf, "+inf": math.inf, ".inf": math.inf, "infinity": math.inf,
              "-inf": -math.inf, "-.inf": -math.inf, "-infinity": -math.inf}


def shown(value: Any, limit: int = 60) -> str:
    """Return a value as an error message shows it: its repr, a few dozen characters."""
    text = _REPR.repr(value)  # bounded work: reprlib stops at a depth and a length
    return text if len(text) <= limit else text[:limit - 3] + "..."


class ConfigError(FalmError, ValueError):
    """A parameter has a bad value or a configuration file cannot be used.

    The message names the parameter (or file) and says what is wrong, on one line.
    """


def param(
    default: Any,
    description: str,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: Sequence[str] | None = None,
    read_only: bool = False,
    item: type | None = None,
) -> Any:
    """Declare one schema field: default, unit, range and description.

    ``lo``/``hi`` bound numbers (``lo_open`` excludes ``lo`` itself); a number
    must be finite unless the bound on that side is explicitly infinite
    (``hi=math.inf``: inf is a meaningful value, e.g. a latched alarm's
    ``clear_s``). ``choices`` lists the allowed strings; ``item`` is the
    element type of a list field; ``read_only`` marks parameters that need a
    restart of the node to change.
    """
    meta = {
        "description": description,
        "unit": unit,
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "choices": tuple(choices) if choices else None,
        "read_only": read_only,
        "item": item,
    }
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ParamSpec:
    """What the node, the replay's options and the docs need of one parameter."""

    name: str
    default: Any
    type: type
    description: str
    unit: str
    lo: float | None
    hi: float | None
    lo_open: bool
    choices: tuple[str, ...] | None
    read_only: bool
    item: type | None

    def describe(self) -> str:
        """One line: description, unit and range, as shown in ``--help`` and ROS."""
        parts = [self.description]
        if self.unit:
            parts.append(f"[{self.unit}]")
        if self.choices:
            parts.append("one of " + ", ".join(self.choices))
        if self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else f"{self.lo:g}"
            hi = "inf" if self.hi is None else f"{self.hi:g}"
            parts.append(f"range {'(' if self.lo_open else '['}{lo}, {hi}]")
        return " ".join(parts)


def _check_number(spec: ParamSpec, value: Any) -> float | int:
    """Coerce a number (never a bool; text only as an infinity word) and check its range."""
    kind = "an integer" if spec.type is int else "a number"
    if isinstance(value, bool):  # YAML true is not 1.0
        raise ConfigError(f"parameter '{spec.name}': expected {kind}, got {shown(value)}")
    if isinstance(value, str):
        # text is not a number (YAML '5' is a string); the one exception is an
        # infinity word, which `ros2 param set` and some YAML writers produce
        word = value.strip().lower()
        if word not in _INF_WORDS or spec.type is int:
            raise ConfigError(f"parameter '{spec.name}': expected {kind}, got the text "
                              f"{shown(value)} (write numbers without quotes)")
        value = _INF_WORDS[word]
    if not isinstance(value, (int, float)):
        try:
            value = float(value)  # numpy scalars and the like
        except (TypeError, ValueError, OverflowError):
            raise ConfigError(
                f"parameter '{spec.name}': expected {kind}, got {shown(value)}") from None
    if spec.type is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"parameter '{spec.name}': expected an integer, "
                              f"got {shown(value)}")
        value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float
            value = math.inf if value > 0 else -math.inf
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(f"parameter '{spec.name}': NaN is not a valid value")
    if isinstance(value, float) and math.isinf(value):
        bound = spec.hi if value > 0 else spec.lo
        if bound != value:
            raise ConfigError(f"parameter '{spec.name}' = {value!r} must be finite: "
                              f"{spec.describe()}")
    low = spec.lo is not None and (value < spec.lo or (spec.lo_open and value == spec.lo))
    if low or (spec.hi is not None and value > spec.hi):
        raise ConfigError(
            f"parameter '{spec.name}' = {shown(value)} is out of range: {spec.describe()}"
        )
    return value


def check_value(spec: ParamSpec, value: Any) -> Any:
    """Coerce ``value`` to the parameter's type and check its range.

    Raises:
        ConfigError: naming the parameter, on a wrong type or an out-of-range value.
    """
    if spec.type is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(f"parameter '{spec.name}': expected true or false, "
                          f"got {shown(value)}")
    if spec.type is str:
        if not isinstance(value, str):
            raise ConfigError(f"parameter '{spec.name}': expected a string, got {shown(value)}")
        if spec.choices and value not in spec.choices:
            raise ConfigError(f"parameter '{spec.name}' = {shown(value)}: expected one of "
                              f"{', '.join(spec.choices)}")
        return value
    if spec.type is list:
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(f"parameter '{spec.name}': expected a list, got {shown(value)}")
        if len(value) > 10_000:
            raise ConfigError(f"parameter '{spec.name}': a list of {len(value)} values is "
                              "too long")
        out = []
        for v in value:
            if spec.item is str:
                if not isinstance(v, str):
                    raise ConfigError(f"parameter '{spec.name}': expected strings, "
                                      f"got {shown(v)}")
                if spec.choices and v not in spec.choices:
                    raise ConfigError(f"parameter '{spec.name}': {shown(v)} is not one of "
                                      f"{', '.join(spec.choices)}")
                out.append(v)
            else:
                sub = dataclasses.replace(spec, type=spec.item or float)
                out.append(_check_number(sub, v))
        return out
    return _check_number(spec, value)


def _specs_of(cls: type) -> list[ParamSpec]:
    specs = []
    for f in dataclasses.fields(cls):
        if not f.metadata:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        typ = type(default)
        specs.append(
            ParamSpec(
                name=f.name,
                default=default,
                type=typ,
                description=f.metadata["description"],
                unit=f.metadata["unit"],
                lo=f.metadata["lo"],
                hi=f.metadata["hi"],
                lo_open=f.metadata["lo_open"],
                choices=f.metadata["choices"],
                read_only=f.metadata["read_only"],
                item=f.metadata["item"],
            )
        )
    return specs


class _Validated:
    """Mixin: validate every schema field after construction."""

    def __post_init__(self) -> None:
        for spec in _specs_of(type(self)):
            object.__setattr__(self, spec.name, check_value(spec, getattr(self, spec.name)))
        self._check_relations()

    def _check_relations(self) -> None:
        """Constraints between parameters; overridden where there are some."""


GROWTH_CONDITIONS = tuple(g.value for g in GrowthCondition)


@dataclass(frozen=True)
class EstimatorConfig(_Validated):
    """Parameters of :class:`falm_monitor.estimator.TransientEstimator` (theory.md s.4).

    All fields have defaults: ``EstimatorConfig()`` works and
    ``EstimatorConfig(window_s=1.0, p=2)`` overrides. Values are checked on
    construction; a bad one raises :class:`ConfigError` naming the parameter.
    Ranges exclude values that would make monitoring impossible (an infinite
    window, a duplicate interval longer than the window, ...).
    """

    window_s: float = param(
        2.0, "sliding time window of ln||dX|| for alpha and beta", unit="s", lo=1e-3, hi=1e6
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
        1.0, "correlation time of the navigation error (a filter's error wanders, it is not "
        "white): the early warning's standard error counts the window's samples as this "
        "correlated at least (0: only what the window itself shows)", unit="s", lo=0.0,
        hi=1e6,
    )
    phase_settle_s: float = param(
        5.0, "after a guidance phase change (phase_topic) nothing raises the alarm this "
        "long (its transient is not instability): what would alarm warns", unit="s",
        lo=0.0, hi=1e6,
    )

    def _check_relations(self) -> None:
        if 0 < self.divergence_factor <= 1.0:
            raise ConfigError(
                f"parameter 'divergence_factor' = {self.divergence_factor!r} must exceed 1 "
                "(the limit lies beyond the amplitude floor) or be 0 to disable")
        if self.amplitude_limit and self.amplitude_limit <= self.amplitude_floor:
            raise ConfigError(
                f"parameter 'amplitude_limit' = {self.amplitude_limit!r} must exceed "
                f"'amplitude_floor' = {self.amplitude_floor!r} (or be 0 to disable)"
            )
        if (self.min_samples - 1) * self.min_dt_s > self.window_s:
            raise ConfigError(
                f"parameter 'min_dt_s' = {self.min_dt_s!r}: {self.min_samples} samples at "
                f"least that far apart never fit in window_s = {self.window_s!r}"
            )


FRAME_POLICIES = ("check", "ignore")
ALIGNMENTS = ("none", "origin", "se3", "sim3")


@dataclass(frozen=True)
class MonitorConfig(_Validated):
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
        "weight per component (one value: all), per scalar element (one per element), or "
        "one per component; dX = W (state - reference); 1/tolerance makes ||dX|| = 1 the "
        "tolerance", item=float, lo=0.0, hi=1e12,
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
        "message whose payload differs from the last one's is a change (any type)",
        read_only=True)
    phase_type: str = param(
        "std_msgs/msg/String", "message type of phase_topic (the node subscribes to it; the "
        "replay compares payloads, whatever the type)", read_only=True)
    twist_frame: str = param(
        "child", "frame of nav_msgs/Odometry's twist: child (REP 105: child_frame_id, rotated "
        "into the pose frame before comparing) or header (publishers that put it in the pose "
        "frame)", choices=("child", "header"))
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
    max_extrapolation_s: float = param(
        0.2, "a state newer than the newest reference is compared with the reference "
        "extrapolated at most this far (counted 'extrapolated'; beyond it "
        "'beyond_extrapolation')", unit="s", lo=0.0, hi=1e6,
    )
    reference_buffer_s: float = param(
        2.0, "how much reference history is kept for interpolation", unit="s", lo=0.0,
        lo_open=True, hi=1e6,
    )
    time_source: str = param(
        "header", "time stamp of a sample: message header stamp or receive time",
        choices=("header", "receive"),
    )
    qos_reliability: str = param(
        "best_effort", "reliability of the two subscriptions (best_effort accepts both)",
        choices=("best_effort", "reliable"), read_only=True,
    )
    qos_depth: int = param(100, "history depth of the two subscriptions (100 ms of a 1 kHz "
                           "input)", lo=1, hi=100_000, read_only=True)
    diagnostics_period_s: float = param(
        1.0, "period of /diagnostics", unit="s", lo=0.01, hi=3600.0, read_only=True
    )
    stale_timeout_s: float = param(
        1.0, "inputs silent this long make /diagnostics STALE", unit="s", lo=0.0, lo_open=True,
        hi=math.inf,
    )
    warn_p_bound: float = param(
        0.9, "/diagnostics WARN when p_bound exceeds this above the amplitude floor",
        lo=0.0, hi=1.0,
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
        if not any(w > 0 for w in self.weights):
            raise ConfigError("parameter 'weights': at least one weight must be > 0 "
                              "(dX would be 0 always)")
        for role in ("state", "reference"):
            if (getattr(self, f"{role}_type") == "tf2_msgs/msg/TFMessage"
                    and not getattr(self, f"{role}_tf_child")):
                raise ConfigError(f"parameter '{role}_tf_child': {role}_type is "
                                  "tf2_msgs/msg/TFMessage, so name the child frame to read")
        if self.align != "none" and self.target_frame:
            raise ConfigError("parameters 'align' and 'target_frame': an alignment compares in "
                              "the reference's frame; set one of them")
        if not isinstance(self.estimator, EstimatorConfig):
            raise ConfigError("parameter 'estimator' must be an EstimatorConfig")

    # -- flat views ---------------------------------------------------------------
    def to_flat(self) -> dict[str, Any]:
        """All parameters as one flat mapping (ROS parameter names)."""
        out = {s.name: getattr(self, s.name) for s in _specs_of(MonitorConfig)}
        out.update({s.name: getattr(self.estimator, s.name) for s in _specs_of(EstimatorConfig)})
        return out

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], base: MonitorConfig | None = None
                  ) -> MonitorConfig:
        """Build from flat parameter names, over ``base`` (defaults if None).

        Raises:
            ConfigError: an unknown name (with the nearest known one), or a bad value.
        """
        base = base or cls()
        mon_names = {s.name for s in _specs_of(MonitorConfig)}
        est_names = {s.name for s in _specs_of(EstimatorConfig)}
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
    return _specs_of(MonitorConfig) + _specs_of(EstimatorConfig)


def _yaml_loader():
    """Return a SafeLoader that refuses duplicate keys (PyYAML keeps the last)."""
    import yaml  # PyYAML: the format ROS 2 parameter files use; a dependency

    class _Loader(yaml.SafeLoader):
        pass

    def mapping(loader, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            try:
                dup = key in seen
            except TypeError:  # an unhashable key: the constructor below says so
                break
            if dup:
                raise ConfigError(f"line {key_node.start_mark.line + 1}: key {shown(key)} "
                                  "appears twice in one mapping")
            seen.add(key)
        return loader.construct_mapping(node, deep=deep)

    _Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return _Loader


def _yaml_safe_load(text: str, source: str) -> Any:
    import yaml

    try:
        return yaml.load(text, Loader=_yaml_loader())  # noqa: S506 (a SafeLoader)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{source}:{where} is not valid YAML") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply to be a parameter file") from None


def params_from_yaml(text: str, source: str = "<yaml>", node_name: str = NODE_NAME,
                     notes: list[str] | None = None) -> dict[str, Any]:
    """Return the flat parameter mapping in a ROS 2 parameter file's text.

    Accepts ``falm_monitor:``, ``/falm_monitor:``, ``/<ns>/falm_monitor:`` and the
    wildcard ``/**:`` as node keys (wildcard values first, the node's own override),
    each with ``ros__parameters``; a plain mapping of parameters is accepted too.
    Nested mappings under ``ros__parameters`` are flattened with dots, as ROS does.
    A key twice in one mapping is an error; an empty file gives no parameters and
    a line in ``notes``.
    """
    data = _yaml_safe_load(text, source)
    if data is None:
        if notes is not None:
            notes.append(f"{source} is empty: every parameter keeps its default")
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    sections = []
    for key, value in data.items():
        key_s = str(key)
        if isinstance(value, Mapping) and "ros__parameters" in value:
            if key_s in ("/**", "**"):
                sections.insert(0, value["ros__parameters"])
            elif key_s.rstrip("/").split("/")[-1] == node_name:
                sections.append(value["ros__parameters"])
    if not sections:
        if any(isinstance(v, Mapping) and "ros__parameters" in v for v in data.values()):
            raise ConfigError(f"{source}: no section for node '{node_name}' or '/**'")
        sections = [data]
    flat: dict[str, Any] = {}
    for section in sections:
        if section is None:
            continue
        if not isinstance(section, Mapping):
            raise ConfigError(f"{source}: ros__parameters must be a mapping")
        try:
            flat.update(_flatten(section))
        except RecursionError:
            raise ConfigError(f"{source}: nested too deeply to be a parameter file") from None
    return flat


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def load_values(path: str | Path | None, notes: list[str] | None = None) -> dict[str, Any]:
    """Return the flat parameters a ROS 2 parameter file sets ({} without a file).

    Raises:
        ConfigError: file missing or unreadable, bad YAML, a duplicate key.
    """
    if path is None:
        return {}
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {p} is a folder; give a YAML file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {p}: {shown(str(err))}") from None
    return params_from_yaml(text, str(p), notes=notes)


def load_config(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None,
                notes: list[str] | None = None) -> MonitorConfig:
    """Read a ROS 2 parameter file into a :class:`MonitorConfig` (no ROS needed).

    Args:
        path: the YAML file; ``None`` gives the defaults.
        overrides: flat parameters applied after the file (command-line options;
            None values are ignored).
        notes: a list that receives remarks worth a line (an empty file).

    Raises:
        ConfigError: file missing or unreadable, bad YAML, a duplicate key, an
            unknown parameter, a bad value.
    """
    values = load_values(path, notes)
    if overrides:
        values.update({k: v for k, v in overrides.items() if v is not None})
    return MonitorConfig.from_flat(values)


def config_to_yaml(config: MonitorConfig, node_name: str = NODE_NAME) -> str:
    """Return the ROS 2 parameter file for ``config`` (inf written as YAML's .inf)."""
    import yaml

    flat = config.to_flat()
    return yaml.safe_dump({node_name: {"ros__parameters": flat}}, sort_keys=False)


def documented_yaml(config: MonitorConfig | None = None, node_name: str = NODE_NAME,
                    header: str = "") -> str:
    """Return a parameter file with every parameter, each under its one-line description.

    ``config/monitor.yaml`` is this with the defaults (``python -m falm_monitor.config``
    writes it), so a user sees every parameter, its unit and range.
    """
    import yaml

    config = config or MonitorConfig()
    flat = config.to_flat()
    lines = [header.rstrip("\n")] if header else []
    lines += [f"{node_name}:", "  ros__parameters:"]
    for spec in parameter_specs():
        lines.append(f"    # {spec.describe()}")
        value = yaml.safe_dump({spec.name: flat[spec.name]}, default_flow_style=True,
                               width=1000).strip()
        lines.append(f"    {value[1:-1]}")
    return "\n".join(lines) + "\n"


_HEADER = """# falm_monitor parameters (ROS 2 parameter file; also read by `falm replay`).
# Every parameter of the schema (falm_monitor/config.py) with its default; this
# file is written by `python -m falm_monitor.config config/monitor.yaml`.
# Weights: divide each component by its tracking tolerance, so that ||dX|| = 1
# means 'at tolerance'; amplitude_floor and amplitude_limit are in those units."""

if __name__ == "__main__":
    import sys

    Path(sys.argv[1]).write_text(documented_yaml(header=_HEADER), encoding="utf-8")
