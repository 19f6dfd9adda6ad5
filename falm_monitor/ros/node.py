"""The rclpy monitor node: thin wiring around :class:`~falm_monitor.core.pipeline.MonitorPipeline`.

Subscribes to ``state`` and ``reference`` (relative, remappable), and to /tf and
/tf_static once it sees their frames differ; publishes under ``falm/``
(:data:`~falm_monitor.interfaces.OUTPUT_TOPICS`)
and ``/diagnostics``. Parameters are declared from the one schema in
:mod:`falm_monitor.config`; a change is checked in the set-parameters callback
and applied in the post-set callback (the pattern of ROS 2's demo_nodes_py
parameter demo), which builds the new pipeline once.

What is published when: ``falm/indicators`` (a labelled Float64MultiArray whose
``valid`` element says whether the window is filled) for every sample, once the
time-association rule released it (:mod:`falm_monitor.core.association`: a state
waits until the reference has passed its stamp); ``falm/log_norm`` and, for
valid samples only (never NaN), ``falm/alpha``, ``beta``, ``j_risk`` and
``p_bound`` at most ``publish_rate_hz`` (none with ``publish_scalars`` false);
``falm/alarm`` and ``falm/level`` (reliable, transient_local: a late subscriber
gets the current value) on the sample that changes them.

Runs on rclpy's EventsExecutor where rclpy has it (``executor`` parameter), and
on the card's PyPI rclpy: tf2_msgs, which PyPI lacks, is imported only when the
frames differ and TF is needed (without it /diagnostics says so, ERROR).

Two nodes: :class:`MonitorNode` (``monitor_node``) starts monitoring at once;
:class:`LifecycleMonitorNode` (``monitor_lifecycle_node``) is a managed node
that reads its parameters on configure and monitors only while active.

Run: ``ros2 run falm_monitor monitor_node --ros-args --params-file monitor.yaml``
or ``ros2 launch falm_monitor monitor.launch.py``.
"""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    SetParametersResult,
)
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Bool, Float64, Float64MultiArray, MultiArrayDimension, UInt8

try:  # Jazzy
    from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
except ImportError:  # Humble and older
    from rclpy.qos_event import SubscriptionEventCallbacks, UnsupportedEventTypeError

from ..config import NODE_NAME, ConfigError, MonitorConfig, parameter_specs
from ..config.files import check_node_overrides, node_file_keys, params_file_arguments
from ..config.params import shown
from ..core.frames import OnlineAligner
from ..core.pipeline import MonitorPipeline
from ..core.status import (
    _FRAME_REASONS,
    INDICATOR_LABELS,
    LEVEL_NAMES,
    WARN,
    InputRate,
    indicator_vector,
    monitor_status,
    ros_default,
    ros_parameter_kind,
)
from ..estimator.records import Transition
from ..interfaces import SCALAR_TOPICS, AlignMode, Reliability
from .interfaces import BUSY_WARN, descriptor, msg_class, sum_counts
from .run import make_executor, spin  # noqa: F401  (make_executor: a name users import)

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
TF_STATIC = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL,
                       history=HistoryPolicy.KEEP_LAST)
TF_DYNAMIC = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                        history=HistoryPolicy.KEEP_LAST)


_EVENT_TEXT = {"raised": "alarm raised", "cleared": "alarm cleared",
               "warning": "growth warning", "warning_cleared": "growth warning cleared"}


class _Monitor:
    """The wiring both nodes share (a mixin over rclpy's Node or LifecycleNode)."""

    _active = True  # a lifecycle node is active only between activate and deactivate

    # -- parameters -------------------------------------------------------------------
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
            except ConfigError as err:
                raise ConfigError(f"params file {shown(path)}: {err}") from None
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
        self._pending: MonitorConfig | None = None
        self.add_pre_set_parameters_callback(
            lambda params: [self._as_declared(p) for p in params])
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    def _as_declared(self, param):
        """Return an integer (or integer array) given for a double parameter as the double."""
        from rclpy.parameter import Parameter

        spec = self._specs.get(param.name)
        if spec is None:
            return param
        kind = ros_parameter_kind(spec)
        if kind == "double" and param.type_ == Parameter.Type.INTEGER:
            return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
        if kind == "double_array" and param.type_ == Parameter.Type.INTEGER_ARRAY:
            return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY,
                             [float(v) for v in param.value])
        return param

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
        if cfg is None or not hasattr(self, "pipeline"):
            return
        self.config = cfg
        # the counters are totals since start: a change resets the window, not them
        self._carried = sum_counts(self._carried, self._counts(self.pipeline))
        self.pipeline = self._make_pipeline(cfg)
        names = ", ".join(p.name for p in params)
        self.get_logger().info(f"parameters changed ({names}): window reset")

    @staticmethod
    def _counts(pipe: MonitorPipeline) -> dict:
        return {"pipeline": pipe.counters.as_dict(),
                "estimator": pipe.estimator.counters.as_dict()}

    def _make_pipeline(self, cfg: MonitorConfig) -> MonitorPipeline:
        pipe = MonitorPipeline(cfg)
        if cfg.phase_topic:  # a Header's stamp changes every message: not a phase change
            fields = msg_class(cfg.phase_type).get_fields_and_field_types()
            pipe.phase_header = next(iter(fields.items()), ("", ""))[:2] == (
                "header", "std_msgs/Header")
        if cfg.align != AlignMode.NONE:
            pipe.aligner = OnlineAligner(cfg)
        self._last = None
        self._aligned_logged = False
        return pipe

    # -- entities ---------------------------------------------------------------------
    def _create_publishers(self, make) -> None:
        # the scalar topics are a convenience (falm/indicators carries the same values);
        # five publishes per sample are most of the node's cost at high input rates
        self._pubs = ({n: make(Float64, "falm/" + n, 10) for n in SCALAR_TOPICS}
                      if self.config.publish_scalars else {})
        self._log_norm_pub = self._pubs.get("log_norm")  # every sample; the rest when valid
        self._valid_pubs = [(n, p) for n, p in self._pubs.items() if n != "log_norm"]
        rate = self.config.publish_rate_hz
        # a hair under the period: stamps 0.01 s apart must give 10 Hz, not 9.09
        self._scalar_period = (1.0 - 1e-6) / rate if rate > 0 else 0.0
        self._scalar_t = -math.inf  # stamp of the last scalar publish
        self._alarm_pub = make(Bool, "falm/alarm", LATCHED)
        self._level_pub = make(UInt8, "falm/level", LATCHED)
        self._ind_pub = make(Float64MultiArray, "falm/indicators", 10)
        self._diag_pub = make(DiagnosticArray, "/diagnostics", 10)
        self._layout_dims = [MultiArrayDimension(label=label, size=1, stride=1)
                             for label in INDICATOR_LABELS]
        # one message, refilled per sample: building one and checking its layout costs
        # 6 us, refilling 1 us (publish serialises it at once)
        self._ind_msg = Float64MultiArray()
        self._ind_msg.layout.dim = self._layout_dims
        self._clock_handle = self.get_clock().handle
        self._published = None  # (alarm, level) last published

    def _create_inputs(self) -> None:
        c = self.config
        qos = QoSProfile(
            depth=c.qos_depth,
            reliability=(ReliabilityPolicy.BEST_EFFORT
                         if c.qos_reliability == Reliability.BEST_EFFORT
                         else ReliabilityPolicy.RELIABLE),
            history=HistoryPolicy.KEEP_LAST)
        self._rates = {"state": InputRate(), "reference": InputRate()}
        self._carried: dict = {}  # counters of the pipelines before a parameter change
        self._busy_s = 0.0  # time in the input callbacks since the last /diagnostics
        self._busy_since = time.perf_counter()
        self._lost = {"state": 0, "reference": 0}
        # raw: the CDR bytes, read with the replay's layouts; no Python message objects
        # (an Odometry costs ~60 us to build in rclpy, the whole pipeline ~15 us)
        self._subs = [
            self._subscribe(msg_class(c.state_type), c.state_topic, "state", self._on_state, qos),
            self._subscribe(msg_class(c.reference_type), c.reference_topic, "reference",
                            self._on_reference, qos),
        ]
        self._tf_subs = []  # made when the frames first differ (_want_tf)
        self._no_tf2 = False  # TF is needed but tf2_msgs is not installed
        if c.phase_topic:  # guidance phase changes: compared as payloads, any type
            self._subs.append(self.create_subscription(
                msg_class(c.phase_type), c.phase_topic, self._on_phase, 10, raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
        self._timer = self.create_timer(c.diagnostics_period_s, self._publish_diagnostics)
        # sim time going backwards (bag loop, simulator reset): start over cleanly
        self._jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1),
                          on_clock_change=True),
            post_callback=self._on_time_jump)
        self._last_rx = {"state": None, "reference": None}

    def _subscribe(self, cls, topic: str, role: str, callback, qos):
        """Subscribe ``role`` (state, reference) to ``topic`` (its parameter; a remap wins)."""

        def lost(event, role=role):
            self._lost[role] = event.total_count

        # only the events used: every event handler is one more entity in each wait of
        # the executor, and the executor's wait is the node's cost per message
        try:
            events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos,
                                                message_lost=lost, use_default_callbacks=False)
            return self.create_subscription(cls, topic, callback, qos, event_callbacks=events,
                                            raw=True)
        except UnsupportedEventTypeError:  # the rmw does not report lost messages
            events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible_qos,
                                                use_default_callbacks=False)
            return self.create_subscription(cls, topic, callback, qos, event_callbacks=events,
                                            raw=True)

    def _want_tf(self) -> None:
        """Subscribe to /tf and /tf_static once the frames are seen to differ.

        /tf_static is transient_local, so a late subscriber still gets every static
        transform; two fewer subscriptions (and their waits) where the frames agree.
        The messages feed the pipeline's ROS-free :class:`~falm_monitor.core.tf.TfBuffer`,
        not a tf2_ros.Buffer: the replay uses that buffer on the bag's /tf, so the
        node and the replay interpolate, hold and refuse transforms by the same rules
        (and give the same indicators on a bag), with no listener thread here.
        """
        if self._tf_subs or not self.pipeline.frames.active or self._no_tf2:
            return
        try:
            TFMessage = msg_class("tf2_msgs/msg/TFMessage")  # noqa: N806 (a class)
        except ConfigError:  # pip-only ROS: no tf2_msgs; /diagnostics says so (ERROR)
            self._no_tf2 = True
            self.get_logger().error(_FRAME_REASONS["no_tf2_msgs"])
            return
        none = SubscriptionEventCallbacks(use_default_callbacks=False)
        self._tf_subs = [
            self.create_subscription(TFMessage, "/tf", lambda m: self.pipeline.on_tf(m, False),
                                     TF_DYNAMIC, event_callbacks=none),
            self.create_subscription(TFMessage, "/tf_static",
                                     lambda m: self.pipeline.on_tf(m, True), TF_STATIC,
                                     event_callbacks=none)]
        self.get_logger().info("state and reference frames differ: subscribed to /tf and "
                               "/tf_static")

    def _destroy_inputs(self) -> None:
        for s in getattr(self, "_subs", []) + getattr(self, "_tf_subs", []):
            self.destroy_subscription(s)
        self._subs, self._tf_subs = [], []
        if getattr(self, "_timer", None) is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        if getattr(self, "_jump", None) is not None:
            self._jump.unregister()
            self._jump = None

    def _announce(self) -> None:
        for w in self.pipeline.warnings:
            self.get_logger().warning(w)  # once, at start: e.g. no header on a topic
        self.get_logger().info(
            f"monitoring {self.resolve_topic_name(self.config.state_topic)} against "
            f"{self.resolve_topic_name(self.config.reference_topic)}: "
            f"dX = {self.pipeline.perturbation.labels}")

    # -- callbacks --------------------------------------------------------------------
    def _now_s(self) -> float:
        # the clock's handle: 1.7 us against 7.5 us for Clock.now(), which builds a Time
        # (the ROS time override, sim time, is on the handle: the same value)
        return self._clock_handle.get_now().nanoseconds * 1e-9

    def _on_incompatible_qos(self, event) -> None:
        self.incompatible_qos_events = getattr(self, "incompatible_qos_events", 0) + 1
        self.get_logger().warning(
            f"incompatible QoS with a publisher (policy {event.last_policy_kind}); set "
            "qos_reliability to match it")

    def _on_time_jump(self, _info) -> None:
        self._emit(self.pipeline.reset())
        self.get_logger().info("time jumped backwards: monitor reset")

    def _on_phase(self, raw: bytes) -> None:
        if self._active and self.pipeline.on_phase(raw):
            self.get_logger().info("guidance phase changed: window restarted, growth quiet "
                                   f"for {self.config.estimator.phase_settle_s:g} s")

    def _on_reference(self, raw: bytes) -> None:
        if not self._active:
            return
        t0 = time.perf_counter()
        now = self._now_s()
        self._last_rx["reference"] = now
        pipe = self.pipeline
        released = pipe.on_reference_raw(raw, now)  # held states the reference passed
        self._rates["reference"].add(pipe.last_stamp["reference"])
        if released:
            self._emit(released)
        self._busy_s += time.perf_counter() - t0

    def _on_state(self, raw: bytes) -> None:
        if not self._active:
            return
        t0 = time.perf_counter()
        now = self._now_s()
        self._last_rx["state"] = now
        pipe = self.pipeline
        released = pipe.on_state_raw(raw, now)
        self._rates["state"].add(pipe.last_stamp["state"])
        if pipe.aligner is not None and pipe.aligner.ready and not self._aligned_logged:
            self._aligned_logged = True
            self.get_logger().info(pipe.alignment.describe())
        if released:
            self._emit(released)
        elif pipe.last_reason in ("frame_mismatch", "no_transform") and not self._tf_subs:
            self._want_tf()
        self._busy_s += time.perf_counter() - t0

    def _emit(self, released) -> None:
        """Publish the indicators of released samples, in order.

        The association may release several held states at once.
        """
        for ind in released:
            self._publish(ind)

    def _publish(self, ind) -> None:
        pipe = self.pipeline
        self._last = ind
        t = ind.t
        # the scalar topics at most publish_rate_hz (a dashboard's rate): one Python
        # publish each costs about as much as the whole monitor's work per sample
        if self._pubs and (t - self._scalar_t >= self._scalar_period or t < self._scalar_t):
            self._scalar_t = t
            if ind.valid:
                for name, pub in self._valid_pubs:
                    pub.publish(Float64(data=float(getattr(ind, name))))
            if self._log_norm_pub is not None:
                self._log_norm_pub.publish(Float64(data=float(ind.log_norm)))
        arr = self._ind_msg
        arr.data = indicator_vector(ind)
        self._ind_pub.publish(arr)
        for ev in pipe.estimator.pop_events():
            text = f"{_EVENT_TEXT.get(ev.kind, ev.kind)} at t={ev.t:.3f} s (cause: {ev.cause})"
            if ev.kind == Transition.RAISED:  # one severity per call site: rclpy requires it
                self.get_logger().error(text)
            elif ev.kind == Transition.WARNING:
                self.get_logger().warning(text)
            else:
                self.get_logger().info(text)
        now_pub = (ind.alarm, int(ind.level))
        if now_pub != self._published:
            if self._published is None or now_pub[0] != self._published[0]:
                self._alarm_pub.publish(Bool(data=ind.alarm))
            if self._published is None or now_pub[1] != self._published[1]:
                self._level_pub.publish(UInt8(data=now_pub[1]))
            self._published = now_pub

    def _publish_diagnostics(self) -> None:
        if not self._active:
            return
        now = self._now_s()
        pipe = self.pipeline
        if pipe.held.queue:  # inputs silent: the held states whose wait ran out
            self._emit(pipe.tick(now))
        ages = {k: None if v is None else now - v for k, v in self._last_rx.items()}
        dropped = {k: self._rates[k].dropped for k in self._rates}
        reason = ("no_tf2_msgs" if self._no_tf2 and pipe.last_reason in
                  ("frame_mismatch", "no_transform") else pipe.last_reason)
        st = monitor_status(self.config, self._last, pipe.estimator.alarm, ages["state"],
                            ages["reference"], reason, pipe.aligner)
        wall = time.perf_counter()
        busy = self._busy_s / max(wall - self._busy_since, 1e-9)
        self._busy_s, self._busy_since = 0.0, wall
        level, message = st.level, st.message
        if busy > BUSY_WARN and level < WARN:  # its queues overflow: inputs are being lost
            level, message = WARN, (f"busy {100 * busy:.0f} % of the time in its input "
                                    "callbacks: messages are dropped from the queues (lower "
                                    "the input rate, or publish_scalars false)")
        status = DiagnosticStatus(level=bytes([level]),
                                  name=f"{self.get_name()}: transient",
                                  message=message, hardware_id=self.get_fully_qualified_name())
        values = {"level": LEVEL_NAMES[level], "input.busy_fraction": f"{busy:.3f}"}
        if self._last is not None:
            values.update({k: f"{v}" for k, v in self._last.as_dict().items()})
        for role in ("state", "reference"):
            values[f"input.{role}.dropped_estimated"] = str(dropped[role])
            values[f"input.{role}.stamp_jumps"] = str(self._rates[role].jumps)
            values[f"input.{role}.message_lost"] = str(self._lost[role])
        counts = sum_counts(self._carried, self._counts(pipe))
        values.update({f"pipeline.{k}": str(v) for k, v in counts["pipeline"].items()})
        values.update({"association.wait_s": f"{pipe.wait_s:g}",
                       "association.held_now": str(len(pipe.held)),
                       "association.latency_s": f"{pipe.latency_s:.6f}",
                       "association.latency_max_s": f"{pipe.latency_max_s:.6f}"})
        if self.config.phase_topic:
            values["pipeline.phase_changes"] = str(pipe.phase_changes)
        values.update({f"estimator.{k}": str(v) for k, v in counts["estimator"].items()})
        if not pipe.alignment.identity:
            values["alignment"] = pipe.alignment.describe()
        values["executor"] = getattr(self, "executor_name", "external")
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)


class MonitorNode(_Monitor, Node):
    """Transient-stability monitor beside a GNC stack (module docstring)."""

    def __init__(self, argv: list[str] | None = None, **kwargs) -> None:
        self._node_cli_args = list(kwargs.get("cli_args") or [])
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._setup_parameters(argv)
            self.config = self._read_config()
            self.pipeline = self._make_pipeline(self.config)
            self._create_publishers(self.create_publisher)
            self._alarm_pub.publish(Bool(data=False))
            self._level_pub.publish(UInt8(data=0))
            self._published = (False, 0)  # once at start; then on the sample that changes it
            self._create_inputs()
        except ConfigError as err:
            self.destroy_node()
            raise SystemExit(f"{NODE_NAME}: {err}") from None
        self._announce()


class LifecycleMonitorNode(_Monitor, LifecycleNode):
    """The managed variant: configure reads the parameters, activate starts monitoring."""

    _active = False

    def __init__(self, argv: list[str] | None = None, **kwargs) -> None:
        self._node_cli_args = list(kwargs.get("cli_args") or [])
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._setup_parameters(argv)
        except ConfigError as err:
            self.destroy_node()
            raise SystemExit(f"{NODE_NAME}: {err}") from None

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self.config = self._read_config()
            self.pipeline = self._make_pipeline(self.config)
            self._create_publishers(self.create_lifecycle_publisher)
            self._create_inputs()
        except ConfigError as err:
            self.get_logger().error(str(err))
            self._destroy_inputs()
            return TransitionCallbackReturn.FAILURE
        self._announce()
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # activates the lifecycle publishers
        self._active = True
        self._alarm_pub.publish(Bool(data=self.pipeline.estimator.alarm))
        return ret

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._destroy_inputs()
        for p in (*self._pubs.values(), self._alarm_pub, self._level_pub, self._ind_pub,
                  self._diag_pub):
            self.destroy_publisher(p)
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._destroy_inputs()
        return TransitionCallbackReturn.SUCCESS


def main(args=None) -> None:
    """Entry point of ``ros2 run falm_monitor monitor_node``."""
    spin(MonitorNode, args)


def lifecycle_main(args=None) -> None:
    """Entry point of ``ros2 run falm_monitor monitor_lifecycle_node``."""
    spin(LifecycleMonitorNode, args)


if __name__ == "__main__":
    main()
