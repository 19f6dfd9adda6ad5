"""The rclpy monitor node: thin wiring around :class:`~falm_monitor.pipeline.MonitorPipeline`.

Subscribes to ``state`` and ``reference`` (relative, remappable), publishes under
``falm/`` (``alpha``, ``beta``, ``j_risk``, ``p_bound``, ``log_norm`` as
std_msgs/Float64, ``alarm`` as a latched std_msgs/Bool, ``indicators`` as a
labelled std_msgs/Float64MultiArray) and ``/diagnostics``. Parameters are
declared from the one schema in :mod:`falm_monitor.config`.

Run: ``ros2 run falm_monitor monitor_node --ros-args --params-file monitor.yaml``
or ``ros2 launch falm_monitor monitor.launch.py``.
"""

from __future__ import annotations

import importlib
import math

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from std_msgs.msg import Bool, Float64, Float64MultiArray, MultiArrayDimension

try:  # Jazzy
    from rclpy.event_handler import SubscriptionEventCallbacks
except ImportError:  # Humble and older
    from rclpy.qos_event import SubscriptionEventCallbacks

from .config import NODE_NAME, ConfigError, MonitorConfig, parameter_specs
from .pipeline import MonitorPipeline
from .status import (
    INDICATOR_LABELS,
    LEVEL_NAMES,
    indicator_vector,
    monitor_status,
    ros_default,
    ros_parameter_kind,
)


def _msg_class(name: str):
    pkg, _, cls = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), cls)


def _descriptor(spec) -> ParameterDescriptor:
    # dynamic typing: a YAML `window_s: 2` (an integer) must not stop the node; the
    # schema coerces and validates every value in _on_set_parameters instead
    d = ParameterDescriptor(description=spec.describe(), read_only=spec.read_only,
                            dynamic_typing=True)
    d.additional_constraints = f"type: {ros_parameter_kind(spec)}"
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


class MonitorNode(Node):
    """Transient-stability monitor beside a GNC stack (module docstring)."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self._specs = {s.name: s for s in parameter_specs()}
        for spec in self._specs.values():
            self.declare_parameter(spec.name, ros_default(spec), _descriptor(spec))
        try:
            self.config = self._read_config()
        except ConfigError as err:
            raise SystemExit(f"{NODE_NAME}: {err}") from None
        self.pipeline = MonitorPipeline(self.config)
        for w in self.pipeline.warnings:
            self.get_logger().warning(w)  # once, at start: e.g. no header on a topic
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._last = None
        self._last_state_rx = None
        self._last_ref_rx = None

        out = "falm/"
        self._pubs = {n: self.create_publisher(Float64, out + n, 10)
                      for n in ("alpha", "beta", "j_risk", "p_bound", "log_norm")}
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             history=HistoryPolicy.KEEP_LAST)
        self._alarm_pub = self.create_publisher(Bool, out + "alarm", latched)
        self._ind_pub = self.create_publisher(Float64MultiArray, out + "indicators", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._alarm_pub.publish(Bool(data=False))
        self._published_alarm = False
        self._layout_dims = [MultiArrayDimension(label=label, size=1, stride=1)
                             for label in INDICATOR_LABELS]

        qos = QoSProfile(
            depth=self.config.qos_depth,
            reliability=(ReliabilityPolicy.BEST_EFFORT
                         if self.config.qos_reliability == "best_effort"
                         else ReliabilityPolicy.RELIABLE),
            history=HistoryPolicy.KEEP_LAST,
        )
        events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos)
        self.create_subscription(_msg_class(self.config.state_type), "state", self._on_state,
                                 qos, event_callbacks=events)
        self.create_subscription(_msg_class(self.config.reference_type), "reference",
                                 self._on_reference, qos, event_callbacks=events)
        self.create_timer(self.config.diagnostics_period_s, self._publish_diagnostics)
        # sim time going backwards (bag loop, simulator reset): start over cleanly
        self._jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1),
                          on_clock_change=True),
            post_callback=self._on_time_jump)
        self.get_logger().info(
            f"monitoring {self.resolve_topic_name('state')} against "
            f"{self.resolve_topic_name('reference')}: dX = {self.pipeline.perturbation.labels}")

    # -- parameters -------------------------------------------------------------------
    def _read_config(self, changed: dict | None = None) -> MonitorConfig:
        values = {n: self.get_parameter(n).value for n in self._specs}
        values.update(changed or {})
        return MonitorConfig.from_flat(values)

    def _on_set_parameters(self, params) -> SetParametersResult:
        changed = {p.name: p.value for p in params if p.name in self._specs}
        if not changed:
            return SetParametersResult(successful=True)
        try:
            cfg = self._read_config(changed)
            MonitorPipeline(cfg)  # components/weights/types must fit together too
        except ConfigError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.config = cfg
        # a new window length, norm or alarm setting starts the window afresh
        self.pipeline = MonitorPipeline(cfg)
        self.get_logger().info(f"parameters changed ({', '.join(changed)}): window reset")
        return SetParametersResult(successful=True)

    # -- callbacks --------------------------------------------------------------------
    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_incompatible_qos(self, event) -> None:
        self.get_logger().warning(
            f"incompatible QoS with a publisher (policy {event.last_policy_kind}); set "
            "qos_reliability to match it")

    def _on_time_jump(self, _info) -> None:
        self.pipeline.reset()
        self.get_logger().info("time jumped backwards: monitor reset")

    def _on_reference(self, msg) -> None:
        now = self._now_s()
        self._last_ref_rx = now
        self.pipeline.on_reference(msg, now)

    def _on_state(self, msg) -> None:
        now = self._now_s()
        self._last_state_rx = now
        ind = self.pipeline.on_state(msg, now)
        if ind is None:
            return
        self._last = ind
        for name, pub in self._pubs.items():
            pub.publish(Float64(data=float(getattr(ind, name))))
        arr = Float64MultiArray(data=indicator_vector(ind))
        arr.layout.dim = self._layout_dims
        self._ind_pub.publish(arr)
        for ev in self.pipeline.estimator.pop_events():
            log = self.get_logger().error if ev.kind == "raised" else self.get_logger().info
            log(f"alarm {ev.kind} at t={ev.t:.3f} s (cause: {ev.cause})")
        if ind.alarm != self._published_alarm:
            self._alarm_pub.publish(Bool(data=ind.alarm))
            self._published_alarm = ind.alarm

    def _publish_diagnostics(self) -> None:
        now = self._now_s()
        st = monitor_status(
            self.config, self._last, self.pipeline.estimator.alarm,
            None if self._last_state_rx is None else now - self._last_state_rx,
            None if self._last_ref_rx is None else now - self._last_ref_rx)
        status = DiagnosticStatus(level=bytes([st.level]), name=f"{self.get_name()}: transient",
                                  message=st.message, hardware_id=self.get_fully_qualified_name())
        values = {"level": LEVEL_NAMES[st.level]}
        if self._last is not None:
            for k, v in self._last.as_dict().items():
                values[k] = f"{v}"
        values.update({f"pipeline.{k}": str(v)
                       for k, v in self.pipeline.counters.as_dict().items()})
        values.update({f"estimator.{k}": str(v)
                       for k, v in self.pipeline.estimator.counters.as_dict().items()})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)


def main(args=None) -> None:
    """Entry point of ``ros2 run falm_monitor monitor_node`` (Jazzy shutdown pattern)."""
    rclpy.init(args=args)
    node = None
    try:
        node = MonitorNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
