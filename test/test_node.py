"""The rclpy node on a real ROS 2 install (skipped where rclpy is absent).

Runs in the Jazzy workflow (.github/workflows/ros.yml). The node's logic is
tested without ROS in test_pipeline.py; this checks the wiring: topics, latched
alarm, parameters.
"""

from __future__ import annotations

import math
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2) is not installed here")

from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Bool, Float64  # noqa: E402

from falm_monitor.node import MonitorNode  # noqa: E402


def odom(t, x):
    m = Odometry()
    m.header.stamp.sec = int(t)
    m.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
    m.pose.pose.position.x = x
    m.pose.pose.orientation.w = 1.0
    return m


@pytest.fixture
def ros():
    rclpy.init(args=["--ros-args", "-p", "window_s:=0.5", "-p", "amplitude_floor:=0.5",
                     "-p", "hold_s:=0.1", "-p", "qos_reliability:=reliable"])
    yield
    rclpy.try_shutdown()


def test_node_publishes_alpha_and_latched_alarm(ros):
    monitor = MonitorNode()
    io = rclpy.create_node("falm_test_io")
    st = io.create_publisher(Odometry, "state", 10)
    rf = io.create_publisher(Odometry, "reference", 10)
    alphas = []
    io.create_subscription(Float64, "falm/alpha", lambda m: alphas.append(m.data), 10)
    ex = MultiThreadedExecutor()
    ex.add_node(monitor)
    ex.add_node(io)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    time.sleep(1.0)  # discovery
    rate = 0.8
    for k in range(300):
        t = 100.0 + 0.01 * k
        rf.publish(odom(t, 0.0))
        st.publish(odom(t, math.exp(rate * (t - 100.0))))  # ||dX|| = e^{0.8 t}
        time.sleep(0.002)
    time.sleep(0.5)
    latched = []
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    late = rclpy.create_node("falm_late_subscriber")  # joins after the alarm was raised
    late.create_subscription(Bool, "falm/alarm", lambda m: latched.append(m.data), qos)
    ex.add_node(late)
    time.sleep(1.0)
    ex.shutdown()
    finite = [a for a in alphas if math.isfinite(a)]
    assert finite and finite[-1] == pytest.approx(rate, rel=1e-6)
    assert latched and latched[-1] is True
    for n in (monitor, io, late):
        n.destroy_node()
