"""The node's parameters: declared from the schema, checked in one callback, applied in another.

The pattern of ROS 2's demo_nodes_py parameter demo: a change is checked in the
set-parameters callback (the whole new configuration must hold, by the schema's
rules) and applied in the post-set callback, which builds the new pipeline once.
What arrives at start (params files, ``-p``) goes through the replay's rule first.
"""

from __future__ import annotations

from rcl_interfaces.msg import SetParametersResult
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..config import ConfigError, MonitorConfig, parameter_specs
from ..config.files import (
    check_node_overrides,
    check_qos_overrides,
    node_file_keys,
    params_file_arguments,
)
from ..config.params import shown
from ..config.schema import RETIRED
from ..core.pipeline import MonitorPipeline
from ..core.status import ros_default
from ..interfaces import AlignMode, Reliability
from .interfaces import as_declared, descriptor, sum_counts


class NodeParameters:
    """The parameter half of the monitor node (a mixin; the node supplies the rest)."""

    def _setup_parameters(self, argv: list[str] | None) -> None:
        """Declare the schema's parameters, strictly typed, from checked overrides.

        One rule however parameters arrive: what rcl gave this node (its params files,
        ``-p``) goes through the replay's check (:func:`check_node_overrides`: unknown
        names with the nearest known one, types, ranges), and every params file is
        read strictly too (a key twice is refused; rcl keeps the last). An integer
        for a double is the double, at start and in ``ros2 param set`` alike, so the
        parameter never changes type.
        """
        import sys

        from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

        self._specs = {s.name: s for s in parameter_specs()}
        wildcard: set[str] = set()
        # the process's arguments and the node's own (rclpy's cli_args) both carry files
        argv = [*(sys.argv if argv is None else argv), "--", *self._node_cli_args]
        for path in params_file_arguments(argv):
            try:
                wildcard |= node_file_keys(path, self.get_fully_qualified_name())
            except OSError as err:
                raise ConfigError(f"cannot read params file {shown(path)}: "
                                  f"{err.strerror}") from None
        # rclpy's record of what rcl applied to this node (no public accessor)
        overrides = self._parameter_overrides
        for name, param in list(overrides.items()):
            overrides[name] = self._as_declared(param)
        check_node_overrides({n: p.value for n, p in overrides.items()}, wildcard)
        for spec in self._specs.values():
            try:
                self.declare_parameter(spec.name, ros_default(spec), descriptor(spec))
            except (InvalidParameterValueException, InvalidParameterTypeException):
                # the schema checked the value already; rclpy's range is the same one
                raise ConfigError(f"parameter '{spec.name}': the value given is outside "
                                  f"{spec.describe()[-120:]}") from None
        for name in [n for n in overrides if n in RETIRED]:
            self.get_logger().warning(f"parameter '{name}' is retired and ignored: "
                                      f"{RETIRED[name]}")
        self._pending = None
        self.add_pre_set_parameters_callback(
            lambda params: [self._as_declared(p) for p in params])
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    def _as_declared(self, param):
        spec = self._specs.get(param.name)
        return param if spec is None else as_declared(param, spec)

    def _read_config(self, changed: dict | None = None) -> MonitorConfig:
        values = {n: self.get_parameter(n).value for n in self._specs}
        values.update(changed or {})
        cfg = MonitorConfig.from_flat(values)
        if cfg.align != AlignMode.NONE and not cfg.align_s > 0:
            raise ConfigError("parameter 'align_s' must be > 0 in the node: it fits the "
                              "alignment over the first align_s seconds, then freezes it")
        return cfg

    def _check_parameters(self, params) -> SetParametersResult:
        """Check a change (set-parameters callback): the whole new configuration must hold."""
        changed = {p.name: p.value for p in params if p.name in self._specs}
        if not changed:
            return SetParametersResult(successful=True)
        try:
            cfg = self._read_config(changed)
            MonitorPipeline(cfg)  # components, weights and types must fit together too
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self._pending = cfg
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        """Apply a checked change (post-set callback): a new pipeline, the window afresh."""
        cfg, self._pending = self._pending, None
        if cfg is None or self.pipeline is None:
            return
        self.config = cfg
        # the counters are totals since start: a change resets the window, not them
        self._carried = sum_counts(self._carried, self._counts(self.pipeline))
        phase = self.pipeline.state.phase
        self.pipeline = self._make_pipeline(cfg)
        if phase is not None:  # the phase in force goes on (its floor), not a change
            self.pipeline.set_phase(phase)
        names = ", ".join(p.name for p in params)
        self.get_logger().info(f"parameters changed ({names}): window reset")

    def _input_qos(self, topics: tuple[str, ...]) -> QoSProfile:
        """Return the inputs' QoS: qos_reliability and qos_depth, then qos_overrides.

        ROS 2's qos_overrides parameters of each input (reliability, durability,
        history, depth) override the profile made of the two. The two ways cannot
        disagree: an override that contradicts a qos_reliability or qos_depth also
        given is refused at start, naming both.
        """
        c = self.config
        given = self._parameter_overrides
        check_qos_overrides({k: p.value for k, p in given.items()},
                            {self.resolve_topic_name(t) for t in topics})
        for topic in topics:
            name = self.resolve_topic_name(topic)
            for mine, policy, value in (
                    ("qos_reliability", "reliability", str(c.qos_reliability)),
                    ("qos_depth", "depth", c.qos_depth)):
                key = f"qos_overrides.{name}.subscription.{policy}"
                if mine in given and key in given and given[key].value != value:
                    raise ConfigError(f"parameter '{key}' = {given[key].value!r} contradicts "
                                      f"'{mine}' = {value!r}: give one of them")
        return QoSProfile(
            depth=c.qos_depth,
            reliability=(ReliabilityPolicy.BEST_EFFORT
                         if c.qos_reliability == Reliability.BEST_EFFORT
                         else ReliabilityPolicy.RELIABLE),
            durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
