"""The floor node of ``make bench``: what taking the monitor's inputs costs, and no more.

Raw subscriptions to ``state`` and ``reference`` (the monitor's own QoS), one
Float64MultiArray of the monitor's size published on ``falm/indicators`` per
state (its first element the state's header stamp, read from the CDR bytes),
nothing computed; the same executor and middleware as the node, chosen by the
first argument (``events`` or ``single_threaded``).

Run: ``python bench/floor_node.py events``.
"""

from __future__ import annotations

import struct
import sys

import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from falm_monitor.core.status import INDICATOR_LABELS
from falm_monitor.ros.run import make_executor


def main() -> None:
    kind = sys.argv[1] if len(sys.argv) > 1 else "events"
    rclpy.init(args=sys.argv)
    node = rclpy.create_node("falm_floor")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                     history=HistoryPolicy.KEEP_LAST)
    pub = node.create_publisher(Float64MultiArray, "falm/indicators", 10)
    arr = Float64MultiArray()  # one message, refilled: the cheapest way rclpy has
    arr.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1)
                      for label in INDICATOR_LABELS]
    zeros = [0.0] * (len(INDICATOR_LABELS) - 1)

    def on_state(raw: bytes) -> None:
        sec, nsec = struct.unpack_from("<iI", raw, 4)  # CDR header stamp
        arr.data = [sec + nsec * 1e-9, *zeros]
        pub.publish(arr)

    node.create_subscription(Odometry, "state", on_state, qos, raw=True)
    node.create_subscription(Odometry, "reference", lambda raw: None, qos, raw=True)
    executor, name = make_executor(kind)
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
