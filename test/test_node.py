"""The node under a real ROS 2 (issue 17): topics, alarm, parameters, frames, parity.

Runs against ../shared/ros (``make test`` activates it) or a sourced Jazzy; skips
without ROS, and fails instead under FALM_REQUIRE_ROS=1 (CI). The ROS-free logic
behind the node is tested in test_pipeline.py.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from conftest import have, import_rclpy, needs
from parity import close

rclpy = import_rclpy()

from nav_msgs.msg import Odometry  # noqa: E402
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import DescribeParameters, SetParameters  # noqa: E402
from rostools import Harness, message, odom, play_bag  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from falm_monitor.core.status import INDICATOR_LABELS  # noqa: E402
from falm_monitor.estimator.records import INDICATORS  # noqa: E402
from falm_monitor.ros.node import LifecycleMonitorNode, MonitorNode  # noqa: E402

pytestmark = pytest.mark.ros
FAST = ["-p", "window_s:=0.5", "-p", "amplitude_floor:=0.5", "-p", "hold_s:=0.1",
        "-p", "clear_s:=0.3", "-p", "min_samples:=5", "-p", "stale_timeout_s:=0.5",
        "-p", "diagnostics_period_s:=0.1", "-p", "max_gap_s:=1.0", "-p", "publish_rate_hz:=0.0"]


@pytest.fixture
def harness(request):
    made = []

    def make(*args, **kw):
        h = Harness(MonitorNode, args=(*FAST, *args), **kw)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def drive(h, rate, n, t0=100.0, dt=0.01, x=lambda t: 0.0):
    for k in range(n):
        t = t0 + dt * k
        h.send(h.ref_pub, odom(t))
        h.send(h.state_pub, odom(t, (x(t), 0.0, 0.0)))


def test_alpha_converges_alarm_latches_layout_and_diagnostics_go_stale(harness):
    h = harness()
    rate = 0.8
    drive(h, rate, 300, x=lambda t: math.exp(rate * (t - 100.0)))  # ||dX|| = e^{0.8 t}
    # every state is taken (drive waits for it); the outputs reach the test's
    # subscriptions when they do (a loaded machine: later than a fixed spin)
    h.wait(lambda: h.got["alarm"][-1:] == [True] and h.got["level"][-1:] == [2], 10.0)
    alphas = h.got["alpha"]
    assert alphas and all(math.isfinite(a) for a in alphas)  # never NaN on falm/alpha
    assert alphas[-1] == pytest.approx(rate, rel=1e-6)
    assert h.got["alarm"][-1] is True and h.got["level"][-1] == 2, h.got["alarm"][-5:]
    ind = h.got["indicators"][-1]
    assert [d.label for d in ind.layout.dim] == list(INDICATOR_LABELS)
    assert ind.data[INDICATOR_LABELS.index("alpha")] == pytest.approx(rate, rel=1e-6)
    # a late subscriber (transient_local) gets the current alarm
    got = []
    from std_msgs.msg import Bool

    late = rclpy.create_node("falm_late", context=h.ctx)
    from rostools import LATCHED

    late.create_subscription(Bool, "falm/alarm", lambda m: got.append(m.data), LATCHED)
    h.ex.add_node(late)
    assert h.wait(lambda: bool(got), 5.0) and got[-1] is True
    levels = [d.level for d in h.got["diagnostics"]]
    assert bytes([2]) in levels  # ERROR while alarmed
    h.got["diagnostics"].clear()
    h.spin_for(1.0)  # inputs stop: the latched alarm stays visible (not hidden by STALE)
    last = h.got["diagnostics"][-1]
    assert last.level == bytes([2]) and "silent" in last.message, last.message
    d = {kv.key: kv.value for kv in last.values}
    assert d["alarm"] == "true" and d["level"] == "2"
    late.destroy_node()


def test_alarm_raises_and_clears_without_crashing(harness):
    """rclpy refuses two severities from one logging call site: the clear used to crash."""
    h = harness()
    drive(h, 0.0, 150, x=lambda t: math.exp(2.0 * (t - 100.0)))
    # back within the floor after 1.84 s, and held there beyond clear_s
    drive(h, 0.0, 300, t0=101.5, x=lambda t: math.exp(3.0 - 2.0 * (t - 101.5)))
    h.wait(lambda: True in h.got["alarm"] and h.got["alarm"][-1] is False, 10.0)
    assert True in h.got["alarm"] and h.got["alarm"][-1] is False
    events = h.monitor.pipeline.state.estimator.state.alarm
    assert events.raised is False


def test_no_indicator_publication_until_the_window_is_valid(harness):
    h = harness()
    drive(h, 0.0, 80, x=lambda t: 2.0)
    h.spin_for(0.2)
    valid = [m.data[INDICATOR_LABELS.index("valid")] for m in h.got["indicators"]]
    assert valid[0] == 0.0 and valid[-1] == 1.0
    assert len(h.got["alpha"]) == valid.count(1.0)  # falm/alpha only for valid samples
    assert len(h.got["log_norm"]) == len(valid)


def test_scalar_topics_at_publish_rate_hz_indicators_and_alarm_at_every_sample(harness):
    """The scalars at a dashboard's rate; falm/indicators and the alarm miss no sample."""
    h = harness("-p", "publish_rate_hz:=10.0")
    drive(h, 0.0, 150, x=lambda t: 2.0 if t < 101.0 else 0.0)  # 100 Hz for 1.5 s
    h.spin_for(0.2)
    assert len(h.got["indicators"]) == 150
    stamps = [m.data[0] for m in h.got["indicators"]]
    # at most 10 Hz on the state stamps: 15 of the 150 samples, 0.1 s apart
    assert len(h.got["log_norm"]) == 15
    # falm/alarm follows every sample's alarm flag (not decimated): one True per rise
    flags = [m.data[INDICATOR_LABELS.index("alarm")] for m in h.got["indicators"]]
    rises = sum(1 for a, b in zip([0.0, *flags], flags) if b > a)
    assert rises >= 1 and h.got["alarm"].count(True) == rises
    assert stamps[flags.index(1.0)] < 100.0 + 0.5 and h.got["alarm"][-1] is False


def test_publish_scalars_false_leaves_only_indicators(harness):
    """The high-rate option: one publish per sample, the same values in falm/indicators."""
    h = harness("-p", "publish_scalars:=false")
    drive(h, 0.0, 80, x=lambda t: 2.0)
    h.spin_for(0.2)
    assert len(h.got["indicators"]) == 80
    assert h.got["indicators"][-1].data[INDICATOR_LABELS.index("valid")] == 1.0
    assert not h.got["alpha"] and not h.got["log_norm"]
    names = {n for n, _ in h.monitor.get_publisher_names_and_types_by_node(
        h.monitor.get_name(), h.monitor.get_namespace())}
    assert "/falm/alpha" not in names and "/falm/indicators" in names
    assert h.got["alarm"]  # alarm and level are not scalars: always published


@pytest.mark.parametrize("msgtype", [
    "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TwistStamped",
    "geometry_msgs/msg/TransformStamped",
    pytest.param("tf2_msgs/msg/TFMessage", marks=needs("tf2_msgs")), "sensor_msgs/msg/Imu",
    "sensor_msgs/msg/NavSatFix", "std_msgs/msg/Float64MultiArray"])
def test_every_supported_input_type(harness, msgtype):
    from falm_monitor.interfaces import TYPES
    from falm_monitor.ros.interfaces import msg_class

    comp = {"geometry_msgs/msg/TwistStamped": "velocity", "sensor_msgs/msg/Imu": "angular_rate",
            "std_msgs/msg/Float64MultiArray": "array"}.get(msgtype, "position")
    assert comp in TYPES[msgtype].provides
    args = ["-p", f"state_type:={msgtype}", "-p", f"reference_type:={msgtype}",
            "-p", f"components:=[{comp}]"]
    if msgtype == "tf2_msgs/msg/TFMessage":
        args += ["-p", "state_tf_child:=base_link", "-p", "reference_tf_child:=base_link"]
    cls = msg_class(msgtype)
    h = harness(*args, state_type=cls, reference_type=cls)
    for k in range(60):
        t = 10.0 + 0.02 * k
        h.send(h.ref_pub, message(msgtype, t, 0.0))
        h.send(h.state_pub, message(msgtype, t, 1.0 + 0.01 * k))
    h.spin_for(0.1)
    c = h.monitor.pipeline.state.counters
    assert c.samples >= 58 and c.bad_state == 0, c
    assert h.got["indicators"]


def test_remapping_and_namespace(harness):
    h = harness("-r", "state:=/nav/odom", "-r", "reference:=/guidance/odom",
                namespace="/robot1", state_topic="/nav/odom", reference_topic="/guidance/odom")
    assert h.monitor.resolve_topic_name("state") == "/nav/odom"
    assert h.monitor.get_fully_qualified_name() == "/robot1/falm_monitor"
    drive(h, 0.0, 80, x=lambda t: 1.0)
    h.spin_for(0.2)
    assert h.got["indicators"]  # on /robot1/falm/indicators


def drive_sim(h, n, x):
    """Under sim time from 100 s: /clock, then a reference and a state at 100 Hz."""
    h.clock(100.0)
    assert h.wait(lambda: h.monitor.get_clock().now().nanoseconds >= 100e9)
    for k in range(n):
        t = 100.0 + 0.01 * k
        h.clock(t)
        h.send(h.ref_pub, odom(t))
        h.send(h.state_pub, odom(t, (x(k), 0, 0)))


def test_sim_time_and_a_clock_jump_backwards_reset_the_window(harness):
    h = harness(sim_time=True)
    drive_sim(h, 100, lambda k: 1.0 + 0.01 * k)
    assert h.monitor.pipeline.state.estimator.window_len > 10
    h.clock(50.0)  # a bag loop
    assert h.wait(lambda: h.monitor.pipeline.state.estimator.window_len == 0)
    h.send(h.ref_pub, odom(50.0))
    h.send(h.state_pub, odom(50.0, (1.0, 0, 0)))
    assert h.monitor.pipeline.state.estimator.window_len == 1


def test_diagnostics_go_stale_when_sim_time_stops(harness):
    """/diagnostics runs on the steady clock: when /clock stops, it keeps publishing
    and goes STALE within two periods of the stale timeout (not silent, never 'nominal')."""
    h = harness(sim_time=True)
    drive_sim(h, 80, lambda k: 1.0)
    h.got["diagnostics"].clear()
    h.spin_for(0.5 + 2 * 0.1 + 0.2)  # stale_timeout_s 0.5, diagnostics_period_s 0.1
    assert len(h.got["diagnostics"]) >= 4
    assert h.got["diagnostics"][-1].level == bytes([3]), h.got["diagnostics"][-1].message


def test_two_namespaced_instances_have_distinct_status_names():
    names = []
    for ns in ("/veh1", "/veh2"):
        h = Harness(MonitorNode, args=FAST, namespace=ns)
        try:
            assert h.wait(lambda h=h: bool(h.got["diagnostics"]), 5.0)
            names.append(h.got["diagnostics"][-1].name)
            assert h.got["diagnostics"][-1].hardware_id == f"{ns}/falm_monitor"
        finally:
            h.close()
    assert names == ["/veh1/falm_monitor: transient", "/veh2/falm_monitor: transient"]


def test_qos_mismatch_warns(harness):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    # a best-effort publisher against the node's reliable subscriptions
    h = harness(qos=QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT),
                match=False)
    assert h.wait(lambda: getattr(h.monitor, "incompatible_qos_events", 0) >= 2, 10.0)


def _set(h, name, value: ParameterValue):
    cli = h.io.create_client(SetParameters, "/falm_monitor/set_parameters")
    assert cli.wait_for_service(timeout_sec=5.0)
    fut = cli.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=value)]))
    assert h.wait(fut.done, 5.0)
    return fut.result().results[0]


def test_parameters_through_the_services(harness):
    h = harness()
    drive(h, 0.0, 80, x=lambda t: 1.0)
    assert h.monitor.pipeline.state.estimator.window_len > 10
    r = _set(h, "window_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=1.5))
    assert r.successful
    assert h.monitor.config.estimator.window_s == 1.5
    assert h.monitor.pipeline.state.estimator.window_len == 0  # the window afresh
    r = _set(h, "window_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=-1.0))
    assert not r.successful and "window_s" in r.reason and "range" in r.reason
    # a rule between parameters, which only the schema knows
    r = _set(h, "amplitude_limit", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                   double_value=0.2))
    assert not r.successful and "'amplitude_limit'" in r.reason and "amplitude_floor" in r.reason
    # a configuration that could never alarm, refused by the same rule as the replay's
    r = _set(h, "amplitude_floor", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                   double_value=1e9))
    assert not r.successful and "can never alarm" in r.reason, r.reason
    r = _set(h, "min_samples", ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                               integer_value=1_000_000))
    assert not r.successful and "never fills" in r.reason, r.reason
    # settings that together blind it, set one at a time: the second is refused
    r = _set(h, "min_dt_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=1e-3))
    assert r.successful, r.reason
    r = _set(h, "max_gap_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                             double_value=1e-6))
    assert not r.successful and "never fills" in r.reason and len(r.reason) <= 200, r.reason
    r = _set(h, "state_type", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                              string_value="geometry_msgs/msg/PoseStamped"))
    assert not r.successful  # read-only: needs a restart
    assert h.monitor.config.estimator.window_s == 1.5
    # ros2 param describe shows the unit and the range
    cli = h.io.create_client(DescribeParameters, "/falm_monitor/describe_parameters")
    assert cli.wait_for_service(timeout_sec=5.0)
    fut = cli.call_async(DescribeParameters.Request(names=["window_s", "p_max"]))
    assert h.wait(fut.done, 5.0)
    w, pm = fut.result().descriptors
    assert "[s]" in w.description and "range [0.001, 1e+06]" in w.description
    assert "unit: s" in w.additional_constraints
    assert pm.floating_point_range[0].from_value == 0.0 and \
        pm.floating_point_range[0].to_value == 1.0


def test_the_shipped_params_file():
    from pathlib import Path

    yaml = Path(__file__).resolve().parents[1] / "config" / "monitor.yaml"
    text = yaml.read_text().replace("window_s: 10.0", "window_s: 3.0")
    import tempfile

    f = Path(tempfile.mkdtemp()) / "monitor.yaml"
    f.write_text(text)
    h = Harness(MonitorNode, args=("--params-file", str(f)))
    try:
        assert h.monitor.config.estimator.window_s == 3.0
        assert h.monitor.config.components == ["position", "velocity"]
        drive(h, 0.0, 20, x=lambda t: 1.0)
        assert h.monitor.pipeline.state.counters.samples == 20
    finally:
        h.close()


def test_dropped_inputs_are_counted(harness):
    h = harness()
    for k in range(200):
        if 100 <= k < 110:
            continue  # ten state messages that never arrive
        t = 100.0 + 0.01 * k
        h.send(h.ref_pub, odom(t))
        h.send(h.state_pub, odom(t, (1.0, 0, 0)))
    h.spin_for(0.3)
    d = {kv.key: kv.value for kv in h.got["diagnostics"][-1].values}
    assert d["input.state.dropped_estimated"] == "10"
    # one header stamp of 0 (a driver's unset stamp) is one stray stamp, not 8e10 lost
    # messages nor two jumps
    h.send(h.state_pub, odom(0.0, (1.0, 0, 0)))
    for k in range(200, 220):
        t = 100.0 + 0.01 * k
        h.send(h.ref_pub, odom(t))
        h.send(h.state_pub, odom(t, (1.0, 0, 0)))
    h.spin_for(0.3)
    d = {kv.key: kv.value for kv in h.got["diagnostics"][-1].values}
    assert d["input.state.dropped_estimated"] == "10" and d["input.state.stamp_jumps"] == "1"
    assert float(d["input.busy_fraction"]) < 0.9
    # a parameter change resets the window, not the totals
    received = int(d["estimator.received"])
    assert received >= 200
    r = _set(h, "window_s", ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=1.5))
    assert r.successful
    h.spin_for(0.3)
    d = {kv.key: kv.value for kv in h.got["diagnostics"][-1].values}
    assert int(d["estimator.received"]) == received
    assert h.monitor.pipeline.state.estimator.window_len == 0


def test_frames_differ_without_tf2_msgs_is_an_error_naming_the_package(harness):
    """A pip-only ROS has no tf2_msgs: when TF is needed the node says so, never guesses."""
    if have("tf2_msgs"):
        pytest.skip("tf2_msgs is installed here: the node subscribes to TF (tested below)")
    h = harness("-p", "components:=[position]")
    for k in range(40):
        t = 100.0 + 0.01 * k
        h.send(h.ref_pub, odom(t, (1.0, 0, 0), frame="odom"))
        h.send(h.state_pub, odom(t, (0.0, 0, 0), frame="map"))
    h.spin_for(0.25)
    assert h.monitor.pipeline.state.counters.frame_mismatch == 40 and not h.got["indicators"]
    d = h.got["diagnostics"][-1]
    assert d.level == bytes([2]) and "ros-jazzy-tf2-msgs" in d.message, d.message


@pytest.mark.parametrize("_", [pytest.param(0, marks=needs("tf2_msgs"))])
def test_frames_from_tf_static_and_mismatch_is_an_error(harness, _):
    from rostools import LATCHED  # noqa: F401
    from tf2_msgs.msg import TFMessage

    h = harness("-p", "components:=[position]")
    tr = message("geometry_msgs/msg/TransformStamped", 0.0, 0.0, "map")
    tr.child_frame_id = "odom"
    tr.transform.translation.x, tr.transform.translation.y = 5.0, -2.0
    tr.transform.rotation.z, tr.transform.rotation.w = math.sin(0.3), math.cos(0.3)
    rot = Rotation.from_rotvec([0, 0, 0.6])
    for k in range(80):  # before the transform: frames differ, nothing relates them
        t = 100.0 + 0.01 * k
        h.send(h.ref_pub, odom(t, (1.0, 0, 0), frame="odom"))
        h.send(h.state_pub, odom(t, (0.0, 0, 0), frame="map"))
    h.spin_for(0.25)
    assert h.monitor.pipeline.state.counters.frame_mismatch == 80
    assert not h.got["indicators"]
    assert h.got["diagnostics"][-1].level == bytes([2])
    assert "frames differ" in h.got["diagnostics"][-1].message
    h.tf_static_pub.publish(TFMessage(transforms=[tr]))
    assert h.wait(lambda: bool(h.monitor.pipeline.state.tf.edges), 5.0)
    for k in range(80):
        t = 101.0 + 0.01 * k
        p_odom = (1.0, 0.0, 0.0)
        p_map = rot.apply(p_odom) + [5.0, -2.0, 0.0]
        h.send(h.ref_pub, odom(t, p_odom, frame="odom"))
        h.send(h.state_pub, odom(t, tuple(p_map + [0.3, 0.0, 0.0]), frame="map"))
    h.spin_for(0.1)
    lv = [m.data[1] for m in h.got["indicators"]]
    np.testing.assert_allclose(lv, math.log(0.3), atol=1e-9)


@pytest.mark.slow
def test_lifecycle_node_monitors_only_while_active():
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    h = Harness(LifecycleMonitorNode, args=FAST)
    try:
        cli = h.io.create_client(ChangeState, "/falm_monitor/change_state")
        assert cli.wait_for_service(timeout_sec=5.0)

        def change(tid):
            fut = cli.call_async(ChangeState.Request(transition=Transition(id=tid)))
            assert h.wait(fut.done, 5.0) and fut.result().success

        change(Transition.TRANSITION_CONFIGURE)
        h.wait(lambda: h.state_pub.get_subscription_count() > 0, 5.0)
        for k in range(20):
            h.ref_pub.publish(odom(100 + 0.01 * k))
            h.state_pub.publish(odom(100 + 0.01 * k, (1.0, 0, 0)))
        h.got["diagnostics"].clear()
        h.spin_for(0.3)
        assert h.monitor.pipeline.state.counters.n_state == 0  # configured, not active
        # a heartbeat says so: a supervisor tells inactive from dead
        beat = h.got["diagnostics"][-1]
        assert beat.level == bytes([3]) and "inactive" in beat.message, beat.message
        assert beat.name == "/falm_monitor: transient"
        change(Transition.TRANSITION_ACTIVATE)
        drive(h, 0.0, 60, t0=101.0, x=lambda t: 1.0)
        h.spin_for(0.2)
        assert h.got["indicators"] and h.monitor.pipeline.state.counters.samples == 60
        change(Transition.TRANSITION_DEACTIVATE)
        change(Transition.TRANSITION_CLEANUP)
        h.got["diagnostics"].clear()
        h.spin_for(0.3)
        assert "unconfigured" in h.got["diagnostics"][-1].message
    finally:
        h.close()


# -- node = replay ----------------------------------------------------------------------------
def test_node_equals_replay_on_the_same_bag(tmp_path):
    """The README's claim "the node and the replay run the same core", checked."""
    from bagtools import TS2, write_bag2
    from bagtools import odometry as odometry2

    from falm_monitor.cli import main

    rng = np.random.default_rng(5)
    n = 900
    t = 1.7e9 + np.arange(n) * 0.02
    tau = t - t[0]
    ref = np.stack([2 * tau, np.sin(tau), np.zeros(n)], axis=1)
    st = ref + 0.05 * rng.standard_normal((n, 3))
    st[:, 0] += np.where(tau > 8, 0.3 * np.exp(0.8 * np.maximum(tau - 8, 0)), 0)
    s_msgs = [(int(t[k] * 1e9) + 3_000_000 + int(rng.integers(0, 2_000_000)),
               odometry2(TS2, t[k], st[k], vel=(2.0, math.cos(tau[k]), 0)))
              for k in range(n)]
    r_msgs = [(int(t[k] * 1e9) + 1_000_000, odometry2(TS2, t[k], ref[k],
                                                      vel=(2.0, math.cos(tau[k]), 0)))
              for k in range(0, n, 2)]  # the reference at half the rate: interpolated
    # guidance phases: a change at 5 s (window restarted, quiet), a repeat (no change)
    String = TS2.types["std_msgs/msg/String"]
    p_msgs = [(int((t[0] + a) * 1e9) + 500_000, String(data=d))
              for a, d in ((0.0, "braking"), (5.0, "terminal"), (6.0, "terminal"))]
    bag = write_bag2(tmp_path / "bag", {"/s": ("nav_msgs/msg/Odometry", s_msgs),
                                        "/r": ("nav_msgs/msg/Odometry", r_msgs),
                                        "/phase": ("std_msgs/msg/String", p_msgs)})
    cfg_args = ["-p", "window_s:=1.0", "-p", "amplitude_floor:=1.0", "-p", "hold_s:=0.2",
                "-p", "components:=[position,velocity]", "-p", "weights:=[5.0,2.0]",
                "-p", "phase_topic:=/phase", "-p", "phase_settle_s:=1.0"]
    assert main(["replay", str(bag), "--out", str(tmp_path / "o"), "--state-topic", "/s",
                 "--reference-topic", "/r", "--quiet", "--config", str(_yaml(tmp_path))]) == 0
    h = Harness(MonitorNode, args=cfg_args, sim_time=True)
    try:
        from std_msgs.msg import String as RosString

        play_bag(h, bag, "/s", "/r", Odometry, Odometry, phase=("/phase", RosString))
        # the log ends: the last state waits for a reference that never comes; time goes
        # on past its wait and /diagnostics' timer decides it (the replay: the log's end)
        h.clock(t[-1] + 3.0)
        assert h.wait(lambda: not h.monitor.pipeline.state.held.queue, 5.0)
        h.spin_for(0.2)
        node = np.array([list(m.data) for m in h.got["indicators"]])
        assert h.monitor.pipeline.state.phase_changes == 1
    finally:
        h.close()
    rep = np.loadtxt(tmp_path / "o" / "indicators.csv", delimiter=",", skiprows=1)
    assert node.shape == rep.shape and len(rep) > 800
    np.testing.assert_array_equal(node[:, 0], rep[:, 0])
    for j, spec in enumerate(INDICATORS, start=1):  # by the table, never by position
        a, b = node[:, j], rep[:, j]
        if spec.flag:
            np.testing.assert_array_equal(a, b, spec.name)
            continue
        m = np.isfinite(a)
        np.testing.assert_array_equal(m, np.isfinite(b))
        assert close(spec.name, a[m], b[m]), spec.name
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["phase_changes"] == 1
    raised = np.flatnonzero(np.diff(node[:, INDICATOR_LABELS.index("alarm")]) > 0)
    assert s["alarm_intervals"] and node[raised[0] + 1, 0] == s["alarm_intervals"][0][0]


def _yaml(tmp_path):
    f = tmp_path / "cfg.yaml"
    f.write_text("falm_monitor:\n  ros__parameters:\n    window_s: 1.0\n    amplitude_floor: 1.0\n"
                 "    hold_s: 0.2\n    components: [position, velocity]\n"
                 "    weights: [5.0, 2.0]\n    phase_topic: /phase\n    phase_settle_s: 1.0\n")
    return f


def test_node_equals_replay_on_a_slow_late_reference(tmp_path):
    """A localiser at 1.4 Hz arriving 0.4 s after its stamp: the node holds each state
    until the reference passes it (receive clock), the replay on the reference's stamps;
    both interpolate every state, and the node says how long it held them."""
    from test_association import SLOW, slow_late_bag

    from falm_monitor.cli import main

    slow_late_bag(tmp_path / "bag", n_state=300)
    assert main(["replay", str(tmp_path / "bag"), "--out", str(tmp_path / "o"), *SLOW]) == 0
    h = Harness(MonitorNode, args=["-p", "components:=[position,velocity]",
                                   "-p", "weights:=[2.0]", "-p", "diagnostics_period_s:=0.2"],
                sim_time=True)
    try:
        play_bag(h, tmp_path / "bag", "/odom", "/localisation", Odometry, Odometry)
        h.clock(1.7e9 + 20.0)
        assert h.wait(lambda: not h.monitor.pipeline.state.held.queue, 5.0)
        h.spin_for(0.5)
        node = np.array([list(m.data) for m in h.got["indicators"]])
        c = h.monitor.pipeline.state.counters
        assert c.interpolated == 300 and c.extrapolated == 0 and c.held > 270
        d = {kv.key: kv.value for kv in h.got["diagnostics"][-1].values}
        # held from the state's arrival until the reference after it arrived: up to the
        # reference's period plus its lag, never more than the wait
        assert 0.4 < float(d["association.latency_max_s"]) <= float(d["association.wait_s"])
        assert d["pipeline.interpolated"] == "300" and d["association.held_now"] == "0"
    finally:
        h.close()
    rep = np.loadtxt(tmp_path / "o" / "indicators.csv", delimiter=",", skiprows=1)
    assert node.shape == rep.shape == (300, len(INDICATOR_LABELS))
    np.testing.assert_array_equal(node[:, 0], rep[:, 0])
    np.testing.assert_array_equal(node[:, -2:], rep[:, -2:])
    for j in range(1, rep.shape[1] - 2):
        a, b = node[:, j], rep[:, j]
        m = np.isfinite(a)
        np.testing.assert_array_equal(m, np.isfinite(b))
        assert close(INDICATOR_LABELS[j], a[m], b[m]), INDICATOR_LABELS[j]


def _params_file(tmp_path, key: str, body: str):
    f = tmp_path / "params.yaml"
    f.write_text(f"{key}:\n  ros__parameters:\n" + body)
    return f


@pytest.mark.parametrize("key", ["/**", "/veh1/falm_b", "/**/falm_b"])
def test_a_params_file_applies_under_a_namespace_and_another_node_name(tmp_path, key):
    """The shipped files and calibrate's are keyed /**: any name, any namespace reads
    them; an integer for a double is that double, and stays one when set again."""
    from rclpy.parameter import Parameter as P

    f = _params_file(tmp_path, key, "    window_s: 12\n    amplitude_floor: 5.8\n"
                     "    weights: [1, 2]\n")
    h = Harness(MonitorNode, args=("-r", "__node:=falm_b", "--params-file", str(f)),
                namespace="/veh1")
    try:
        assert h.monitor.get_fully_qualified_name() == "/veh1/falm_b"
        w = h.monitor.get_parameter("window_s")
        assert w.type_ == P.Type.DOUBLE and w.value == 12.0
        assert h.monitor.config.estimator.window_s == 12.0
        assert h.monitor.config.estimator.amplitude_floor == 5.8
        assert h.monitor.get_parameter("weights").type_ == P.Type.DOUBLE_ARRAY
        assert h.monitor.set_parameters([P("window_s", P.Type.INTEGER, 4)])[0].successful
        w = h.monitor.get_parameter("window_s")
        assert w.type_ == P.Type.DOUBLE and w.value == 4.0
        assert h.monitor.config.estimator.window_s == 4.0
    finally:
        h.close()


@pytest.mark.parametrize("body, words", [
    ("    windw_s: 2.0\n", "did you mean 'window_s'"),
    ("    window_s: 2.0\n    window_s: 3.0\n", "appears twice"),
    ("    window_s: fast\n", "parameter 'window_s'"),
    ("    window_s: true\n", "parameter 'window_s'"),
])
def test_a_params_file_the_replay_refuses_the_node_refuses(tmp_path, body, words):
    """One rule for a params file: the node and `falm replay --config` refuse the same
    typo (with the suggestion), duplicate and type, each in one line."""
    from falm_monitor.config import ConfigError, load_config

    f = _params_file(tmp_path, "/**", body)
    with pytest.raises(ConfigError, match=words):
        load_config(f)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(SystemExit) as exc:
            MonitorNode(context=ctx, cli_args=["--ros-args", "--params-file", str(f)])
        text = str(exc.value.code)
        assert words in text and "\n" not in text and len(text) <= 200, text
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_params_file_for_the_node_name_in_another_namespace_is_refused(tmp_path):
    """rcl ignores a section 'falm_b:' for /veh1/falm_b without a word: the node says so."""
    f = _params_file(tmp_path, "falm_b", "    window_s: 12.0\n")
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        with pytest.raises(SystemExit) as exc:
            MonitorNode(context=ctx, namespace="/veh1",
                        cli_args=["--ros-args", "-r", "__node:=falm_b", "--params-file", str(f)])
        text = str(exc.value.code)
        assert "another namespace" in text and "'/**:'" in text and len(text) <= 200, text
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_shared_wildcard_section_may_hold_other_nodes_parameters(tmp_path):
    """A launch file's /** section holds parameters of other nodes too: those are not
    the monitor's business, but a near miss of one of its own is refused."""
    f = _params_file(tmp_path, "/**", "    robot_radius: 0.3\n    use_sim_time: false\n"
                     "    window_s: 3.0\n")
    h = Harness(MonitorNode, args=("--params-file", str(f)))
    try:
        assert h.monitor.config.estimator.window_s == 3.0
    finally:
        h.close()


def test_a_transient_local_reference_published_before_the_start_is_received():
    """qos_overrides, as ROS 2 does it: a reference published once, transient_local,
    before the node starts, reaches it when durability asks for it; a contradiction
    between qos_reliability and its override is refused."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        io = rclpy.create_node("falm_latched_ref", context=ctx)
        pub = io.create_publisher(Odometry, "/reference", QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        pub.publish(odom(100.0))
        over = "qos_overrides./reference.subscription."
        node = MonitorNode(context=ctx, cli_args=[
            "--ros-args", "-p", f"{over}durability:=transient_local",
            "-p", f"{over}reliability:=reliable"])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(io)
        end = time.monotonic() + 10
        while node.pipeline.state.counters.n_reference == 0 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert node.pipeline.state.counters.n_reference == 1
        assert node.get_parameter(
            "qos_overrides./reference.subscription.durability").value == "transient_local"
        ex.shutdown()
        node.destroy_node()
        with pytest.raises(SystemExit, match="contradicts"):
            MonitorNode(context=ctx, cli_args=[
                "--ros-args", "-p", "qos_reliability:=best_effort",
                "-p", "qos_overrides./state.subscription.reliability:=reliable"])
        io.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.mark.slow
def test_the_failed_demo_descent_live_diagnostics_agree_with_the_level(tmp_path):
    """The failed demo bag played into the node (sim time, the demo's params file):
    every /diagnostics status is the monitor's level (no WARN while falm/level is 0,
    p_bound whatever it is), ERROR once the alarm is raised, and after the bag ends
    the latched alarm is still ERROR, saying the inputs are silent."""
    from pathlib import Path

    from std_msgs.msg import String

    from falm_monitor.demo import EPOCH
    from falm_monitor.sim import FAILED, simulate_many, write_bags

    bag = write_bags(simulate_many([FAILED])[0], tmp_path / "failed", storage="mcap",
                     epoch=EPOCH)
    demo = Path(__file__).resolve().parents[1] / "config" / "demo.yaml"
    h = Harness(MonitorNode, args=("--params-file", str(demo), "-p",
                                   "diagnostics_period_s:=0.05"), sim_time=True,
                state_topic="/lander/state", reference_topic="/lander/reference")
    try:
        play_bag(h, bag, "/lander/state", "/lander/reference", Odometry, Odometry,
                 phase=("/lander/phase", String))
        assert h.got["level"] and h.got["level"][-1] == 2  # the failed run alarms
        seen = [(d.level[0], {kv.key: kv.value for kv in d.values}, d.message)
                for d in h.got["diagnostics"]]
        played = [(lv, d, m) for lv, d, m in seen if "level" in d and "t [s]" in d]
        assert len(played) > 50
        # STALE only if this loaded machine stalled the player past stale_timeout_s
        wrong = [(lv, d["level"], m) for lv, d, m in played
                 if lv != int(d["level"]) and lv != 3]
        assert not wrong, wrong[:5]
        assert any(lv == 2 for lv, _, _ in played)
        h.got["diagnostics"].clear()
        h.spin_for(h.monitor.config.stale_timeout_s + 0.5)  # the bag has ended
        last = h.got["diagnostics"][-1]
        d = {kv.key: kv.value for kv in last.values}
        assert last.level == bytes([2]) and "silent" in last.message, last.message
        assert d["alarm"] == "true" and d["level"] == "2"
    finally:
        h.close()


def test_the_indicators_bytes_are_what_rclpy_serializes():
    """falm/indicators is published pre-serialized: the same bytes as rclpy's own
    serialization of the labelled Float64MultiArray, NaN, infinities and flags too."""
    from bagtools import TS2
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

    from falm_monitor.core.status import float64_cdr, indicator_vector, indicators_cdr
    from falm_monitor.estimator import Indicators

    rng = np.random.default_rng(8)
    floats = [s.name for s in INDICATORS if s.kind is float]
    for k in range(200):
        vals = rng.standard_normal(len(floats)) * 10.0 ** rng.integers(-300, 300)
        if k % 3 == 0:
            vals[rng.integers(len(vals))] = rng.choice([np.nan, np.inf, -np.inf])
        given = dict(zip(floats, map(float, vals)))
        # built by the table's names, never by position: a column added anywhere fits
        ind = Indicators(t=1.7e9 + k * 0.01, **{
            s.name: given[s.name] if s.kind is float else
            (int(k % 3) if s.kind is int else bool((k + j) % 2))
            for j, s in enumerate(INDICATORS)})
        msg = Float64MultiArray(data=indicator_vector(ind))
        msg.layout.dim = [MultiArrayDimension(label=lab, size=1, stride=1)
                          for lab in INDICATOR_LABELS]
        raw = indicators_cdr(ind)
        # rclpy's serializer leaves padding bytes as they were in its buffer: compare
        # what a subscriber reads, and the bytes with rosbags' (zeroed) serializer
        back = deserialize_message(raw, Float64MultiArray)
        assert [d.label for d in back.layout.dim] == list(INDICATOR_LABELS)
        assert all((d.size, d.stride) == (1, 1) for d in back.layout.dim)
        np.testing.assert_array_equal(back.data, msg.data)
        assert len(raw) == len(serialize_message(msg))
        for v in msg.data:  # the scalar topics' bytes likewise
            got = deserialize_message(float64_cdr(v), Float64).data
            assert got == v or (got != got and v != v)
            assert float64_cdr(v) == serialize_message(Float64(data=v))
        assert raw == bytes(TS2.serialize_cdr(TS2.types["std_msgs/msg/Float64MultiArray"](
            layout=TS2.types["std_msgs/msg/MultiArrayLayout"](
                dim=[TS2.types["std_msgs/msg/MultiArrayDimension"](label=lab, size=1, stride=1)
                     for lab in INDICATOR_LABELS], data_offset=0),
            data=np.array(msg.data)), "std_msgs/msg/Float64MultiArray")), k


FLOOD = """
import sys, time, rclpy
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy
rclpy.init()
n = rclpy.create_node("falm_flood")
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
st = n.create_publisher(Odometry, "state", qos)
rf = n.create_publisher(Odometry, "reference", qos)
end = time.monotonic() + 20
while time.monotonic() < end and 0 in (st.get_subscription_count(), rf.get_subscription_count()):
    time.sleep(0.05)
m = Odometry()
m.pose.pose.orientation.w = 1.0
k, end = 0, time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    t = 1000.0 + k * 1e-4
    m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t - int(t)) * 1e9)) % 10**9
    rf.publish(m)
    st.publish(m)
    k += 1
print(k)
"""


def test_an_input_flood_turns_diagnostics_warn_or_error_naming_the_share_lost(harness):
    """A flood the node cannot keep up with (a small queue, states as fast as Python
    publishes them): the loss is measured where it happens, and /diagnostics says
    so, WARN or ERROR with the share lost, never OK."""
    import os
    import subprocess
    import sys

    h = harness("-p", "qos_depth:=5", "-p", "diagnostics_period_s:=0.2")
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, "3.0"], stdout=subprocess.PIPE,
                             text=True, env=dict(os.environ))
    try:
        end = time.monotonic() + 25
        while flood.poll() is None and time.monotonic() < end:
            h.ex.spin_once(timeout_sec=0.01)
            # the node's callbacks are slower than the flood: let the queue overflow
            time.sleep(0.0005)
        sent = int(flood.communicate(timeout=10)[0].split()[-1])
    finally:
        flood.kill()
    h.spin_for(0.5)
    taken = h.monitor._rates["state"].received
    assert taken < 0.9 * sent, (taken, sent)  # the flood did overflow the queue
    bad = [d for d in h.got["diagnostics"] if "lost" in d.message]
    assert bad and all(d.level in (bytes([1]), bytes([2])) for d in bad), \
        [d.message for d in h.got["diagnostics"]][-5:]
    assert any("% of its messages" in d.message for d in bad)
