"""Every parameter the node declares does something in the node.

For each parameter of the schema the node is started twice in one context, with a
base configuration and with that parameter changed, and what the node runs is
compared: its subscriptions (topics and QoS), publishers and timers, the executor
the parameter selects, the objects its pipeline built (configuration records left
out, so a value merely stored does not count), the /diagnostics level at a few
input ages, and the indicators and counters its own pipeline makes of one scripted
stream of messages (the stream the input callbacks hand it, with scripted receive
times, so the comparison is deterministic). A parameter whose change leaves all of
that equal does nothing, and fails the test (``state_topic`` once did: declared,
reported by ``ros2 param get``, and not the topic subscribed to).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import import_rclpy, needs

rclpy = import_rclpy()

from rclpy.parameter import Parameter  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from falm_monitor.config import parameter_specs  # noqa: E402
from falm_monitor.core.status import monitor_status  # noqa: E402
from falm_monitor.io.logs.simbags import OdometryEncoder  # noqa: E402
from falm_monitor.ros.node import MonitorNode  # noqa: E402
from falm_monitor.ros.run import make_executor  # noqa: E402

pytestmark = pytest.mark.ros
TS = get_typestore(Stores.ROS2_JAZZY)

ODOM = "nav_msgs/msg/Odometry"
ARRAY = {"components": ["array"], "state_type": "std_msgs/msg/Float64MultiArray",
         "reference_type": "std_msgs/msg/Float64MultiArray"}
TFM = {"state_type": "tf2_msgs/msg/TFMessage", "reference_type": "tf2_msgs/msg/TFMessage",
       "state_tf_child": "lander", "reference_tf_child": "guide", "components": ["position"]}
FAST = {"window_s": 1.0, "min_samples": 5, "amplitude_floor": 1.5, "hold_s": 0.2}

#: parameter -> (the changed value, the base it is changed from: defaults, FAST and
#: this). Each is chosen where the parameter acts on the scripted stream.
CHANGE: dict[str, tuple] = {
    "state_topic": ("/nav/odom", {}),
    "reference_topic": ("/guidance/odom", {}),
    "state_type": ("geometry_msgs/msg/PoseStamped", {"components": ["position"]}),
    "reference_type": ("geometry_msgs/msg/PoseStamped", {"components": ["position"]}),
    "state_tf_child": ("base_link", TFM),
    "reference_tf_child": ("base_link", TFM),
    "components": (["position"], {}),
    "weights": ([2.0], {}),
    "array_indices": ([1], ARRAY),
    "planar": (True, {}),
    "phase_topic": ("phase", {}),
    "phase_type": ("std_msgs/msg/UInt8", {"phase_topic": "phase"}),
    "twist_frame": ("header", {}),
    "frame_policy": ("ignore", {"frame": "odom"}),
    "target_frame": ("map", {}),
    "tf_tolerance_s": (0.5, {}),
    "tf_buffer_s": (30.0, {}),
    "align": ("origin", {"align_s": 1.0}),
    "align_s": (2.0, {"align": "origin", "align_s": 1.0}),
    "state_time_offset_s": (0.01, {}),
    "reference_timeout_s": (0.02, {}),
    "reference_wait_s": (0.3, {}),
    "max_extrapolation_s": (0.0, {}),
    "reference_buffer_s": (0.5, {}),
    "time_source": ("receive", {}),
    "qos_reliability": ("reliable", {}),
    "qos_depth": (7, {}),
    "publish_scalars": (False, {}),
    "publish_rate_hz": (2.0, {}),
    "executor": ("single_threaded", {}),
    "diagnostics_period_s": (0.3, {}),
    "stale_timeout_s": (3.0, {}),
    "window_s": (2.0, {}),
    "p": (1.0, {}),
    "eps": (0.5, {}),
    "min_samples": (40, {}),
    "alpha_resolution": (0.5, {}),
    "beta_min": (1.0, {}),
    "horizon_s": (5.0, {}),
    "v_min": (200.0, {}),
    "max_gap_s": (0.03, {}),
    "late_tolerance_s": (0.001, {}),
    "min_dt_s": (0.03, {}),
    "amplitude_floor": (3.0, {}),
    "amplitude_limit": (2.0, {}),
    "divergence_factor": (1.2, {}),
    "alpha_threshold": (3.0, {}),
    "p_max": (0.99, {}),
    "growth_condition": ("p_bound", {}),
    "hold_s": (0.8, {}),
    "clear_s": (0.2, {}),
    "warning_sigma": (1.5, {}),
    "warning_floor": (0.05, {}),
    "noise_corr_s": (0.5, {}),
    "noise_pool_s": (0.0, {}),
    "phase_settle_s": (20.0, {"phase_topic": "phase"}),
    "phase_settle_divergence": (False, {"phase_topic": "phase", "divergence_factor": 1.2}),
    "phase_floors": ("braking=0.5", {"phase_topic": "phase"}),
    "phase_settle_limit": (2.0, {"phase_topic": "phase"}),
}


#: where a parameter of the node itself shows (the rest act in the pipeline: the
#: objects it built, its indicators and counters, the status levels)
SHOWS_IN = {"state_topic": "subscriptions", "reference_topic": "subscriptions",
            "phase_topic": "subscriptions", "phase_type": "subscriptions",
            "qos_reliability": "subscriptions", "qos_depth": "subscriptions",
            "publish_scalars": "publishers", "publish_rate_hz": "scalar_period",
            "executor": "executor", "diagnostics_period_s": "timers",
            "stale_timeout_s": "levels"}
PIPELINE = ("built", "rows", "counters", "levels")


def quat_z(a: float) -> tuple:
    return (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))


def stream(frame: str = "moon", array: bool = False) -> list[tuple[str, float, bytes]]:
    """(role, receive time, CDR) of 20 s: a reference at 20 Hz, a state at 50 Hz, a
    turning vehicle whose error grows from 12 s; late, early and bad states; a
    reference gap; two guidance phases."""
    rng = np.random.default_rng(4)
    ref_enc, st_enc = OdometryEncoder("moon", "lander"), OdometryEncoder(frame, "lander")
    String = TS.types["std_msgs/msg/String"]  # a class
    msgs = [("phase", t, bytes(TS.serialize_cdr(String(data=d), "std_msgs/msg/String")))
            for t, d in ((10.0, "braking"), (15.0, "terminal"))]
    F64 = TS.types["std_msgs/msg/Float64MultiArray"]
    Layout = TS.types["std_msgs/msg/MultiArrayLayout"]

    def arr(x: float) -> bytes:  # data [x, 2x, 3x]
        return bytes(TS.serialize_cdr(F64(layout=Layout(dim=[], data_offset=0),
                                          data=np.array([x, 2 * x, 3 * x])),
                                      "std_msgs/msg/Float64MultiArray"))

    for k in range(400):
        t = 1.0 + k * 0.05
        if 8.0 < t < 8.6:
            continue
        pos = (100.0 * t, 5.0 * t, 1000.0 - 2.0 * t)
        raw = arr(0.0) if array else ref_enc.encode(t, pos, quat_z(0.05 * t), (100.0, 5, -2),
                                                    (0, 0, 0.05))
        msgs.append(("ref", t + 0.003, raw))
    for k in range(1000):
        slot = 1.0 + k * 0.02 + 0.004
        t = slot - (0.15 if k % 97 == 50 else 0.0)
        grow = math.exp(0.6 * (slot - 12.0)) if slot > 12 else 0.0
        d = rng.normal(size=3) * 0.3 + np.array([grow, 0, 0])
        pos = (100.0 * t + d[0], 5.0 * t + d[1], 1000.0 - 2.0 * t + d[2])
        q = (0.0, 0.0, 0.0, 0.0) if k == 300 else quat_z(0.05 * t + 0.01 * rng.normal())
        raw = arr(d[0] + grow) if array else st_enc.encode(t, pos, q, (100.0 + d[0], 5, -2),
                                                           (0, 0, 0.05))
        msgs.append(("state", slot + 0.004 + 0.01 * rng.random(), raw))
    msgs.sort(key=lambda m: m[1])
    return msgs


def _plain(x, depth: int = 0):
    """The numbers, strings and flags an object holds (a few levels down), configuration
    records left out."""
    from falm_monitor.config import EstimatorConfig, MonitorConfig

    if isinstance(x, (MonitorConfig, EstimatorConfig)) or callable(x) and not hasattr(
            x, "__dict__"):
        return None
    if isinstance(x, (bool, int, float, str, type(None))):
        return round(x, 9) if isinstance(x, float) and math.isfinite(x) else x
    if depth > 4:  # the pipeline, its state or params, a stage, its params, their fields
        return type(x).__name__
    if isinstance(x, (list, tuple)):
        return tuple(_plain(v, depth + 1) for v in x[:20])
    if isinstance(x, dict):
        return tuple(sorted((str(k), _plain(v, depth + 1)) for k, v in list(x.items())[:40]))
    if isinstance(x, np.ndarray):
        return (x.shape, str(x.dtype))
    fields = getattr(x, "__dict__", None)
    if fields is None and hasattr(x, "__slots__"):
        fields = {s: getattr(x, s) for s in x.__slots__ if hasattr(x, s)}
    if fields is None:
        return type(x).__name__
    return (type(x).__name__, tuple(sorted((k, _plain(v, depth + 1)) for k, v in fields.items()
                                           if not k.startswith("__"))))


def observe(node: MonitorNode, msgs) -> dict:
    """What the node runs with and what it makes of ``msgs``."""
    subs = sorted((s.topic_name, s.msg_type.__name__, s.qos_profile.reliability.name,
                   s.qos_profile.durability.name, s.qos_profile.depth) for s in node.subscriptions)
    pubs = sorted(p.topic_name for p in node.publishers)
    timers = sorted(t.timer_period_ns for t in node.timers)
    ex, ex_name = make_executor(node.get_parameter("executor").value, node.context)
    ex.shutdown()
    built = _plain(node.pipeline)
    pipe = node.pipeline
    rows = []
    for role, t, raw in msgs:
        if role == "phase":
            pipe.on_phase(raw)
        elif role == "ref":
            rows += pipe.on_reference_raw(raw, t)
        else:
            rows += pipe.on_state_raw(raw, t)
    rows += pipe.flush()
    last = rows[-1] if rows else None
    levels = [monitor_status(node.config, seen, alarm, a, a).level
              for seen, alarm in ((last, pipe.state.estimator.alarm), (None, False))
              for a in (0.3, 0.8, 2.0, 5.0)]
    return {"subscriptions": subs, "publishers": pubs, "timers": timers, "executor": ex_name,
            "scalar_period": node._scalar_period, "built": built, "levels": levels,
            "rows": [tuple(_plain(v) if v == v else "nan" for v in r) for r in rows],
            "counters": (pipe.state.counters.as_dict(), pipe.state.estimator.counters.as_dict())}


def _node(ctx, values: dict) -> MonitorNode:
    params = [Parameter(k, value=v) for k, v in values.items()]
    return MonitorNode(context=ctx, parameter_overrides=params)


def _cases():
    for name, (value, base) in CHANGE.items():
        marks = needs("tf2_msgs") if base is TFM else []
        yield pytest.param(name, value, base, id=name, marks=marks)


def test_the_walk_covers_every_parameter_of_the_schema():
    assert sorted(CHANGE) == sorted(s.name for s in parameter_specs())


@pytest.fixture(scope="module")
def ctx():
    c = rclpy.Context()
    rclpy.init(context=c)
    yield c
    rclpy.try_shutdown(context=c)


@pytest.mark.parametrize("name, value, base", list(_cases()))
def test_every_declared_parameter_changes_what_the_node_does(ctx, name, value, base):
    base = dict(base)
    frame = base.pop("frame", "moon")
    values = {**FAST, **base}
    msgs = stream(frame=frame, array=base.get("components") == ["array"])
    seen = []
    for v in (values, {**values, name: value}):  # one at a time: a type per topic name
        node = _node(ctx, v)
        try:
            assert node.get_parameter(name).value == v.get(name, node.get_parameter(name).value)
            seen.append(observe(node, msgs))
        finally:
            node.destroy_node()
    before, after = seen
    changed = [k for k in before if before[k] != after[k]]
    where = (SHOWS_IN[name],) if name in SHOWS_IN else PIPELINE
    assert set(changed) & set(where), (
        f"changing {name} to {value!r} changed nothing of {where} (changed: {changed})")


def test_a_live_parameter_change_keeps_the_phase_in_force_and_its_floor(ctx):
    """A change rebuilds the pipeline (the window afresh); the guidance phase in force,
    and so its floor, carry over: not a phase change, and never the default floor until
    the next phase message."""
    node = _node(ctx, {**FAST, "phase_topic": "phase", "phase_floors": "braking=0.5"})
    String = TS.types["std_msgs/msg/String"]
    try:
        node.pipeline.on_phase(bytes(TS.serialize_cdr(String(data="braking"),
                                                      "std_msgs/msg/String")))
        assert node.pipeline.figures().phase_floor == "braking (amplitude floor 0.5)"
        old = node.pipeline
        assert node.set_parameters([Parameter("hold_s", value=0.5)])[0].successful
        assert node.pipeline is not old and node.config.estimator.hold_s == 0.5
        assert node.pipeline.figures().phase_floor == "braking (amplitude floor 0.5)"
        assert node.pipeline.state.phase_changes == 0
        bad = node.set_parameters([Parameter("phase_floors", value="braking=-1")])[0]
        assert not bad.successful and "give a finite number > 0" in bad.reason
    finally:
        node.destroy_node()
