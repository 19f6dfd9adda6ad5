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

from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions
from std_msgs.msg import Bool, Float64, Float64MultiArray, UInt8

try:  # Jazzy
    from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
except ImportError:  # Humble and older
    from rclpy.qos_event import SubscriptionEventCallbacks, UnsupportedEventTypeError

from ..config import NODE_NAME, ConfigError, MonitorConfig
from ..core.frames import OnlineAligner
from ..core.pipeline import MonitorPipeline
from ..core.status import (
    FRAME_REASONS,
    InputRate,
    float64_cdr,
    indicators_cdr,
)
from ..estimator.records import Transition
from ..interfaces import SCALAR_TOPICS, AlignMode
from .diagnostics import DiagnosticsMixin
from .interfaces import msg_class
from .params import NodeParameters
from .run import make_executor, spin  # noqa: F401  (make_executor: a name users import)
from .tf_listener import TfListener

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)


#: the QoS policies of the inputs ROS 2's qos_overrides parameters may set
#: (``qos_overrides./state.subscription.durability: transient_local``)
INPUT_OVERRIDES = QoSOverridingOptions(policy_kinds=(
    QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY, QoSPolicyKind.HISTORY,
    QoSPolicyKind.DEPTH))

_EVENT_TEXT = {"raised": "alarm raised", "cleared": "alarm cleared",
               "warning": "growth warning", "warning_cleared": "growth warning cleared"}


class _Monitor(DiagnosticsMixin, NodeParameters):
    """The wiring both nodes share (a mixin over rclpy's Node or LifecycleNode)."""

    _active = True  # a lifecycle node is active only between activate and deactivate

    def _furnish(self) -> None:
        """Set every attribute the node has, at construction, to its 'not yet' value.

        The create methods below (re)make them; nothing is read behind a guard for
        an attribute that might not exist.
        """
        self.config: MonitorConfig | None = None
        self.pipeline: MonitorPipeline | None = None
        self._pending: MonitorConfig | None = None  # a checked parameter change
        self._last = None  # the last indicators
        self._aligned_logged = False
        # outputs (_create_publishers)
        self._pubs: dict = {}
        self._log_norm_pub = None
        self._valid_pubs: list = []
        self._scalar_period = 0.0
        self._scalar_t = -math.inf
        self._alarm_pub = self._level_pub = self._ind_pub = None
        self._clock_handle = None
        self._published: tuple[bool, int] | None = None  # (alarm, level) last published
        # inputs (_create_inputs)
        self._subs: list = []
        self._tf_listener: TfListener | None = None  # made when the frames first differ
        self._no_tf2 = False  # TF is needed but tf2_msgs is not installed
        self._jump = None
        self._rates: dict[str, InputRate] | None = None
        self._rate_marks: dict[str, tuple[int, int, int]] = {}  # at the last /diagnostics
        self._carried: dict = {}  # counters of the pipelines before a parameter change
        self._busy_s = 0.0  # time in the input callbacks since the last /diagnostics
        self._busy_since = self._started = time.perf_counter()
        self._lost = {"state": 0, "reference": 0}
        self._qos_incompatible = {"state": 0, "reference": 0}
        self._last_rx: dict[str, float | None] = {"state": None, "reference": None}
        self._last_sample_rx: float | None = None  # steady clock of the last sample made
        # /diagnostics (DiagnosticsMixin._create_diagnostics)
        self._diag_pub = self._diag_timer = None
        self._diag_name = ""

    @staticmethod
    def _counts(pipe: MonitorPipeline) -> dict:
        return {"pipeline": pipe.state.counters.as_dict(),
                "estimator": pipe.state.estimator.counters.as_dict()}

    def _make_pipeline(self, cfg: MonitorConfig) -> MonitorPipeline:
        header = False
        if cfg.phase_topic:  # a Header's stamp changes every message: not a phase change
            fields = msg_class(cfg.phase_type).get_fields_and_field_types()
            header = next(iter(fields.items()), ("", ""))[:2] == ("header", "std_msgs/Header")
        pipe = MonitorPipeline(cfg, phase_header=header, aligner=OnlineAligner(cfg)
                               if cfg.align != AlignMode.NONE else None)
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
        self._clock_handle = self.get_clock().handle
        self._published = None  # (alarm, level) last published

    def _create_inputs(self) -> None:
        c = self.config
        qos = self._input_qos((c.state_topic, c.reference_topic))
        self._rates = {"state": InputRate(), "reference": InputRate()}
        self._rate_marks = {}
        self._carried = {}
        self._busy_s = 0.0
        self._busy_since = self._started = time.perf_counter()
        self._lost = {"state": 0, "reference": 0}
        # raw: the CDR bytes, read with the replay's layouts; no Python message objects
        # (an Odometry costs ~60 us to build in rclpy, the whole pipeline ~15 us)
        self._subs = [
            self._subscribe(msg_class(c.state_type), c.state_topic, "state", self._on_state, qos),
            self._subscribe(msg_class(c.reference_type), c.reference_topic, "reference",
                            self._on_reference, qos),
        ]
        self._tf_listener = None  # made when the frames first differ
        self._no_tf2 = False
        if c.phase_topic:  # guidance phase changes: compared as payloads, any type
            self._subs.append(self.create_subscription(
                msg_class(c.phase_type), c.phase_topic, self._on_phase, 10, raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False)))
        # sim time going backwards (bag loop, simulator reset): start over cleanly
        self._jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1),
                          on_clock_change=True),
            post_callback=self._on_time_jump)
        self._last_rx = {"state": None, "reference": None}  # steady clock, for staleness
        self._last_sample_rx = None
        self._qos_incompatible = {"state": 0, "reference": 0}

    def _subscribe(self, cls, topic: str, role: str, callback, qos):
        """Subscribe ``role`` (state, reference) to ``topic`` (its parameter; a remap wins)."""

        def lost(event, role=role):
            self._lost[role] = event.total_count

        def incompatible(event, role=role):
            self._qos_incompatible[role] = event.total_count
            self.get_logger().warning(
                f"{role} topic {topic}: incompatible QoS with a publisher (policy "
                f"{event.last_policy_kind}); set qos_overrides.{self.resolve_topic_name(topic)}"
                ".subscription.reliability (or durability) to match it")

        # only the events used: every event handler is one more entity in each wait of
        # the executor, and the executor's wait is the node's cost per message
        try:
            events = SubscriptionEventCallbacks(incompatible_qos=incompatible,
                                                message_lost=lost, use_default_callbacks=False)
            return self.create_subscription(cls, topic, callback, qos, event_callbacks=events,
                                            raw=True, qos_overriding_options=INPUT_OVERRIDES)
        except UnsupportedEventTypeError:  # the rmw does not report lost messages
            events = SubscriptionEventCallbacks(incompatible_qos=incompatible,
                                                use_default_callbacks=False)
            return self.create_subscription(cls, topic, callback, qos, event_callbacks=events,
                                            raw=True, qos_overriding_options=INPUT_OVERRIDES)

    def _want_tf(self) -> None:
        """Subscribe to /tf and /tf_static once the frames are seen to differ.

        /tf_static is transient_local, so a late subscriber still gets every static
        transform; two fewer subscriptions (and their waits) where the frames agree.
        The messages feed the pipeline's ROS-free :class:`~falm_monitor.core.tf.TfBuffer`,
        not a tf2_ros.Buffer: the replay uses that buffer on the bag's /tf, so the
        node and the replay interpolate, hold and refuse transforms by the same rules
        (and give the same indicators on a bag), with no listener thread here
        (:class:`~.tf_listener.TfListener`).
        """
        if self._tf_listener is not None or not self.pipeline.state.frames.active or self._no_tf2:
            return
        try:
            TFMessage = msg_class("tf2_msgs/msg/TFMessage")  # a class
        except ConfigError:  # pip-only ROS: no tf2_msgs; /diagnostics says so (ERROR)
            self._no_tf2 = True
            self.get_logger().error(FRAME_REASONS["no_tf2_msgs"])
            return
        # the pipeline of the moment: a parameter change makes a new one
        self._tf_listener = TfListener(
            self, TFMessage, lambda trs, static: self.pipeline.on_transforms(trs, static))
        self.get_logger().info("state and reference frames differ: subscribed to /tf and "
                               "/tf_static")

    def _destroy_inputs(self) -> None:
        for s in self._subs:
            self.destroy_subscription(s)
        self._subs = []
        if self._tf_listener is not None:
            self._tf_listener.destroy()
            self._tf_listener = None
        if self._jump is not None:
            self._jump.unregister()
            self._jump = None

    def _announce(self) -> None:
        for w in self.pipeline.params.warnings:
            self.get_logger().warning(w)  # once, at start: e.g. no header on a topic
        self.get_logger().info(
            f"monitoring {self.resolve_topic_name(self.config.state_topic)} against "
            f"{self.resolve_topic_name(self.config.reference_topic)}: "
            f"dX = {self.pipeline.params.perturbation.labels}")

    # -- callbacks --------------------------------------------------------------------
    def _now_s(self) -> float:
        # the clock's handle: 1.7 us against 7.5 us for Clock.now(), which builds a Time
        # (the ROS time override, sim time, is on the handle: the same value)
        return self._clock_handle.get_now().nanoseconds * 1e-9

    @property
    def incompatible_qos_events(self) -> int:
        """QoS incompatibilities met by the inputs since start (both roles)."""
        return sum(self._qos_incompatible.values())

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
        self._last_rx["reference"] = t0
        pipe = self.pipeline
        released = pipe.on_reference_raw(raw, now)  # held states the reference passed
        self._rates["reference"].add(pipe.state.last_stamp["reference"])
        if released:
            self._emit(released)
        self._busy_s += time.perf_counter() - t0

    def _on_state(self, raw: bytes) -> None:
        if not self._active:
            return
        t0 = time.perf_counter()
        now = self._now_s()
        self._last_rx["state"] = t0
        pipe = self.pipeline
        released = pipe.on_state_raw(raw, now)
        self._rates["state"].add(pipe.state.last_stamp["state"])
        aligner = pipe.state.aligner
        if aligner is not None and aligner.ready and not self._aligned_logged:
            self._aligned_logged = True
            self.get_logger().info(pipe.state.alignment.describe())
        if released:
            self._emit(released)
        elif (pipe.state.last_reason in ("frame_mismatch", "no_transform")
              and self._tf_listener is None):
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
        self._last_sample_rx = time.perf_counter()
        t = ind.t
        # the scalar topics at most publish_rate_hz (a dashboard's rate): one Python
        # publish each costs about as much as the whole monitor's work per sample
        if self._pubs and (t - self._scalar_t >= self._scalar_period or t < self._scalar_t):
            self._scalar_t = t
            if ind.valid:  # serialized here too: a Float64 object costs more than its bytes
                for name, pub in self._valid_pubs:
                    pub.publish(float64_cdr(getattr(ind, name)))
            if self._log_norm_pub is not None:
                self._log_norm_pub.publish(float64_cdr(ind.log_norm))
        # serialized here (core.status.indicators_cdr): rclpy's conversion of the
        # labelled layout from Python objects costs ~0.4 ms a message, the bytes ~2 us
        self._ind_pub.publish(indicators_cdr(ind))
        for ev in pipe.state.estimator.pop_events():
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

class MonitorNode(_Monitor, Node):
    """Transient-stability monitor beside a GNC stack (module docstring)."""

    def __init__(self, argv: list[str] | None = None, **kwargs) -> None:
        self._node_cli_args = list(kwargs.get("cli_args") or [])
        self.executor_name = "external"  # the executor spinning it (executed_by)
        super().__init__(NODE_NAME, **kwargs)
        self._furnish()
        try:
            self._setup_parameters(argv)
            self._create_diagnostics()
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
        self.executor_name = "external"  # the executor spinning it (executed_by)
        super().__init__(NODE_NAME, **kwargs)
        self._furnish()
        try:
            self._setup_parameters(argv)
            self._create_diagnostics()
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
        # the latched outputs once, as the plain node does at start
        alarm = self.pipeline.state.estimator.alarm
        self._published = (alarm, int(self._last.level) if self._last is not None
                           else 2 * alarm)
        self._alarm_pub.publish(Bool(data=self._published[0]))
        self._level_pub.publish(UInt8(data=self._published[1]))
        return ret

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._destroy_inputs()
        for p in (*self._pubs.values(), self._alarm_pub, self._level_pub, self._ind_pub):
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
