"""Helpers of the node tests: a context per test, a harness, message builders, a player.

Only imported by tests that already imported rclpy (conftest.import_rclpy).
"""

from __future__ import annotations

import gc
import math
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import (
    PoseStamped,
    PoseWithCovarianceStamped,
    TransformStamped,
    TwistStamped,
)
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Bool, Float64, Float64MultiArray, UInt8

try:  # not on PyPI: the tests that need it are marked (conftest.needs)
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None

LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def set_stamp(header, t: float) -> None:
    sec = math.floor(t)
    header.stamp.sec = int(sec)
    header.stamp.nanosec = min(int(round((t - sec) * 1e9)), 999_999_999)


def odom(t, pos=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0),
         frame="map", child="base_link") -> Odometry:
    m = Odometry()
    set_stamp(m.header, t)
    m.header.frame_id, m.child_frame_id = frame, child
    p = m.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in pos)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v)
                                                                          for v in quat)
    m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z = (float(v)
                                                                              for v in vel)
    return m


def message(msgtype: str, t: float, x: float, frame="map"):
    """A message of ``msgtype`` whose compared components are offset by ``x``."""
    if msgtype == "nav_msgs/msg/Odometry":
        return odom(t, (x, 0, 0), frame=frame)
    if msgtype in ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"):
        m = PoseStamped() if msgtype.endswith("PoseStamped") and "Cov" not in msgtype \
            else PoseWithCovarianceStamped()
        set_stamp(m.header, t)
        m.header.frame_id = frame
        pose = m.pose if isinstance(m, PoseStamped) else m.pose.pose
        pose.position.x = float(x)
        pose.orientation.w = 1.0
        return m
    if msgtype == "geometry_msgs/msg/TwistStamped":
        m = TwistStamped()
        set_stamp(m.header, t)
        m.header.frame_id = frame
        m.twist.linear.x = float(x)
        return m
    if msgtype == "geometry_msgs/msg/TransformStamped":
        m = TransformStamped()
        set_stamp(m.header, t)
        m.header.frame_id, m.child_frame_id = frame, "base_link"
        m.transform.translation.x = float(x)
        m.transform.rotation.w = 1.0
        return m
    if msgtype == "tf2_msgs/msg/TFMessage":
        tr = message("geometry_msgs/msg/TransformStamped", t, x, frame)
        return TFMessage(transforms=[tr])
    if msgtype == "sensor_msgs/msg/Imu":
        m = Imu()
        set_stamp(m.header, t)
        m.header.frame_id = "imu_link"
        m.orientation.w = 1.0
        m.angular_velocity.x = float(x)
        return m
    if msgtype == "sensor_msgs/msg/NavSatFix":
        m = NavSatFix()
        set_stamp(m.header, t)
        m.header.frame_id = "gps"
        m.latitude, m.longitude, m.altitude = 48.0 + x * 1e-5, 11.0, 500.0
        m.status.status = 0  # a fix (Jazzy defaults to STATUS_UNKNOWN)
        return m
    if msgtype == "std_msgs/msg/Float64MultiArray":
        return Float64MultiArray(data=[float(x), 0.0])
    raise ValueError(msgtype)


class Harness:
    """A monitor node and a test node in one context, spun by one executor.

    Publishing is deterministic: :meth:`send` waits until the monitor took the
    message (its pipeline counted it).
    """

    def __init__(self, node_cls, args=(), namespace=None, sim_time=False,
                 state_type=Odometry, reference_type=Odometry, qos=RELIABLE,
                 state_topic="state", reference_topic="reference", match=True) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        cli = ["--ros-args", "-p", "qos_reliability:=reliable", "-p", "qos_depth:=1000",
               *args]
        if sim_time:
            cli += ["-p", "use_sim_time:=true"]
        kw = {"context": self.ctx, "cli_args": cli}
        if namespace:
            kw["namespace"] = namespace
        self.monitor = node_cls(**kw)
        self.io = rclpy.create_node("falm_test_io", context=self.ctx)
        ns = (namespace.rstrip("/") + "/") if namespace else ""

        def full(topic: str) -> str:
            return topic if topic.startswith("/") else ns + topic

        self.state_pub = self.io.create_publisher(state_type, full(state_topic), qos)
        self.ref_pub = self.io.create_publisher(reference_type, full(reference_topic), qos)
        self.clock_pub = self.io.create_publisher(Clock, "/clock", 10)
        self.tf_static_pub = (self.io.create_publisher(TFMessage, "/tf_static", LATCHED)
                              if TFMessage is not None else None)
        self.got: dict[str, list] = {k: [] for k in ("alpha", "beta", "j_risk", "p_bound",
                                                     "log_norm", "indicators", "alarm",
                                                     "level", "diagnostics")}
        for name in ("alpha", "beta", "j_risk", "p_bound", "log_norm"):
            self.io.create_subscription(Float64, ns + "falm/" + name,
                                        lambda m, n=name: self.got[n].append(m.data), 1000)
        self.io.create_subscription(Float64MultiArray, ns + "falm/indicators",
                                    lambda m: self.got["indicators"].append(m), 1000)
        self.io.create_subscription(Bool, ns + "falm/alarm",
                                    lambda m: self.got["alarm"].append(m.data), LATCHED)
        self.io.create_subscription(UInt8, ns + "falm/level",
                                    lambda m: self.got["level"].append(m.data), LATCHED)
        self.io.create_subscription(DiagnosticArray, "/diagnostics",
                                    lambda m: self.got["diagnostics"].append(m.status[0]), 100)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.monitor)
        self.ex.add_node(self.io)
        if match:
            self.wait(lambda: self.state_pub.get_subscription_count() > 0
                      and self.ref_pub.get_subscription_count() > 0, 10.0)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def wait(self, cond, timeout: float = 5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.ex.spin_once(timeout_sec=0.01)
        return cond()

    def taken(self) -> int:
        p = self.monitor.pipeline.state.counters
        return p.n_state + p.n_reference

    def send(self, pub, msg, timeout: float = 5.0) -> None:
        n = self.taken()
        pub.publish(msg)
        assert self.wait(lambda: self.taken() > n, timeout), "the monitor did not take it"

    def clock(self, t: float) -> None:
        c = Clock()
        c.clock.sec = int(math.floor(t))
        c.clock.nanosec = min(int(round((t - math.floor(t)) * 1e9)), 999_999_999)
        self.clock_pub.publish(c)

    def close(self) -> None:
        self.ex.shutdown()
        self.monitor.destroy_node()
        self.io.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        # a destroyed LifecycleNode stays in the ROS graph until it is garbage
        # collected (rclpy keeps its handle in a reference cycle; cf. ros2/rclpy#1710):
        # collect now, so no later test sees a node of this one's name
        self.monitor = self.io = None
        gc.collect()


def play_bag(h: Harness, bag: Path, state_topic: str, ref_topic: str, state_cls, ref_cls,
             sim_time: bool = True, phase: tuple | None = None) -> int:
    """Publish a bag's state and reference messages into the monitor in bag order.

    Under sim time, /clock follows each message's receive time first; each message
    is published only after the monitor took the one before. ``phase``: (topic,
    message class) of a phase topic to play too. Returns the count.
    """
    from falm_monitor.io.logs.bags import open_log

    n = 0
    topics = [state_topic, ref_topic] + ([phase[0]] if phase else [])
    phase_pub = h.io.create_publisher(phase[1], phase[0], 10) if phase else None
    if phase_pub is not None:
        h.wait(lambda: phase_pub.get_subscription_count() > 0, 10.0)
    with open_log(bag) as src:
        for conn, ns, raw in src.messages(topics):
            if sim_time:
                c = Clock()
                c.clock.sec, c.clock.nanosec = divmod(int(ns), 1_000_000_000)
                h.clock_pub.publish(c)
                h.wait(lambda ns=ns: h.monitor.get_clock().now().nanoseconds >= ns, 2.0)
            if phase and conn.topic == phase[0]:
                k = h.monitor.pipeline.state.phase_messages
                phase_pub.publish(deserialize_message(bytes(raw), phase[1]))
                assert h.wait(lambda k=k: h.monitor.pipeline.state.phase_messages > k, 5.0)
            elif conn.topic == state_topic:
                h.send(h.state_pub, deserialize_message(bytes(raw), state_cls))
            else:
                h.send(h.ref_pub, deserialize_message(bytes(raw), ref_cls))
            n += 1
    return n
