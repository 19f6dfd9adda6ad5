"""/tf and /tf_static into a callback: a listener as thin as tf2_ros's TransformListener.

The transforms go to the pipeline's ROS-free :class:`~falm_monitor.core.tf.TfBuffer`
(through the callback), not to a tf2_ros.Buffer: the replay uses that buffer on a
bag's /tf, so the node and the replay interpolate, hold and refuse transforms by the
same rules. /tf_static is transient_local, so a late listener still gets every
static transform. Each message is read by :func:`~falm_monitor.adapters.tf_from_msg`,
the message-object twin of the replay's CDR reader.
"""

from __future__ import annotations

from collections.abc import Callable

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

try:  # Jazzy
    from rclpy.event_handler import SubscriptionEventCallbacks
except ImportError:  # Humble and older
    from rclpy.qos_event import SubscriptionEventCallbacks

from ..adapters import tf_from_msg

#: tf2_ros's profiles: /tf_static latched and reliable, /tf best effort, both deep
TF_STATIC = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL,
                       history=HistoryPolicy.KEEP_LAST)
TF_DYNAMIC = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
                        history=HistoryPolicy.KEEP_LAST)


class TfListener:
    """Subscribe ``node`` to /tf and /tf_static; hand each message's transforms on.

    ``feed(transforms, static)`` gets the (stamp, parent, child, translation,
    rotation) records of one message. ``tf_message``: the TFMessage class (the
    caller has it, or knows it is missing).
    """

    def __init__(self, node, tf_message, feed: Callable[[list, bool], None]) -> None:
        self._node = node
        none = SubscriptionEventCallbacks(use_default_callbacks=False)
        self.subscriptions = [
            node.create_subscription(tf_message, "/tf",
                                     lambda m: feed(tf_from_msg(m), False), TF_DYNAMIC,
                                     event_callbacks=none),
            node.create_subscription(tf_message, "/tf_static",
                                     lambda m: feed(tf_from_msg(m), True), TF_STATIC,
                                     event_callbacks=none)]

    def destroy(self) -> None:
        """Unsubscribe (the node stays)."""
        for s in self.subscriptions:
            self._node.destroy_subscription(s)
        self.subscriptions = []


__all__ = ["TF_DYNAMIC", "TF_STATIC", "TfListener"]
