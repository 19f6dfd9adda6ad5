"""The project's tables of names: message types, components, output topics.

One home for what several modules must agree on (rosbags' ``interfaces`` is the
model: frozen records and enums). The configuration schema takes its choices
from here, the adapters their dispatch, the node and the replay's output bag
their topics.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class MsgType(str, Enum):
    """The message types the monitor reads (the value is the ROS 2 type name)."""

    ODOMETRY = "nav_msgs/msg/Odometry"
    POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
    POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
    TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
    TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
    TF_MESSAGE = "tf2_msgs/msg/TFMessage"
    IMU = "sensor_msgs/msg/Imu"
    NAVSATFIX = "sensor_msgs/msg/NavSatFix"
    FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"

    def __str__(self) -> str:
        return self.value


class Component(str, Enum):
    """A part of the perturbation dX (parameter ``components``)."""

    POSITION = "position"
    VELOCITY = "velocity"
    ATTITUDE = "attitude"
    ANGULAR_RATE = "angular_rate"
    ARRAY = "array"


class AlignMode(str, Enum):
    """Parameter ``align``: how the state is fitted to the reference before comparing."""

    NONE = "none"
    ORIGIN = "origin"
    SE3 = "se3"
    SIM3 = "sim3"


class FramePolicy(str, Enum):
    """Parameter ``frame_policy``: compare across frames only with a transform (CHECK)."""

    CHECK = "check"
    IGNORE = "ignore"


class TimeSource(str, Enum):
    """Parameter ``time_source``: a sample's stamp, its header's or its receive time."""

    HEADER = "header"
    RECEIVE = "receive"


class TwistFrame(str, Enum):
    """Parameter ``twist_frame``: Odometry's twist in the child frame (REP 105) or not."""

    CHILD = "child"
    HEADER = "header"


class Reliability(str, Enum):
    """Parameter ``qos_reliability`` of the two input subscriptions."""

    BEST_EFFORT = "best_effort"
    RELIABLE = "reliable"


class ExecutorKind(str, Enum):
    """Parameter ``executor`` of monitor_node."""

    AUTO = "auto"
    EVENTS = "events"
    SINGLE_THREADED = "single_threaded"


def values_of(enum: type[Enum]) -> tuple[str, ...]:
    """Return the parameter values of a mode (its members' values, in order)."""
    return tuple(m.value for m in enum)


class GrowthCondition(str, Enum):
    """Which growth test the alarm applies (parameter ``growth_condition``)."""

    ALPHA = "alpha"
    P_BOUND = "p_bound"
    ALPHA_OR_P_BOUND = "alpha_or_p_bound"
    ALPHA_AND_P_BOUND = "alpha_and_p_bound"


@dataclass(frozen=True)
class TypeInfo:
    """What one message type carries, and where its frames are.

    ``provides``: the components it can give. ``header``: it has a
    std_msgs/Header (stamp and frame_id). ``child``: it names a child frame
    (Odometry, TransformStamped, TFMessage). Odometry's twist is in the child
    frame (REP 105): the conversion rule rotates it (``twist_frame``).
    """

    provides: frozenset[str]
    header: bool = True
    child: bool = False


P, V, A, R, ARR = (c.value for c in Component)
TYPES: dict[str, TypeInfo] = {
    MsgType.ODOMETRY.value: TypeInfo(frozenset({P, V, A, R}), child=True),
    MsgType.POSE_STAMPED.value: TypeInfo(frozenset({P, A})),
    MsgType.POSE_COV_STAMPED.value: TypeInfo(frozenset({P, A})),
    MsgType.TWIST_STAMPED.value: TypeInfo(frozenset({V, R})),
    MsgType.TRANSFORM_STAMPED.value: TypeInfo(frozenset({P, A}), child=True),
    MsgType.TF_MESSAGE.value: TypeInfo(frozenset({P, A}), child=True),
    MsgType.IMU.value: TypeInfo(frozenset({A, R})),
    MsgType.NAVSATFIX.value: TypeInfo(frozenset({P})),
    MsgType.FLOAT64_ARRAY.value: TypeInfo(frozenset({ARR}), header=False),
}
#: The supported type names, in the order help texts list them.
MESSAGE_TYPES: tuple[str, ...] = tuple(TYPES)
COMPONENTS: tuple[str, ...] = tuple(c.value for c in Component)
SIZES = {P: 3, V: 3, A: 3, R: 3}
#: Elements of each component with ``planar: true`` (x, y; heading; yaw rate).
PLANAR_SIZES = {P: 2, V: 2, A: 1, R: 1}
#: The largest difference of one element a monitor could ever see, in SI units: a
#: configuration whose amplitude floor lies beyond ||W * REACH|| can never alarm.
#: Position 4e8 m (the Moon's distance: no vehicle strays further from its own
#: reference), velocity 1e5 m/s (faster than any spacecraft), attitude pi rad (the
#: largest rotation angle), angular rate 1e4 rad/s (beyond any gyro's range),
#: array elements, of unknown units, 1e12.
REACH = {P: 4e8, V: 1e5, A: 3.141592653589793, R: 1e4, ARR: 1e12}

#: The node's output topics under its namespace (``falm/<name>``) and their types;
#: the replay's output bag writes the same.
OUTPUT_TOPICS: dict[str, str] = {
    "alpha": "std_msgs/msg/Float64",
    "beta": "std_msgs/msg/Float64",
    "j_risk": "std_msgs/msg/Float64",
    "p_bound": "std_msgs/msg/Float64",
    "log_norm": "std_msgs/msg/Float64",
    "alarm": "std_msgs/msg/Bool",
    "level": "std_msgs/msg/UInt8",
    "indicators": "std_msgs/msg/Float64MultiArray",
}
#: The Float64 output topics, each one indicator of the same name.
SCALAR_TOPICS: tuple[str, ...] = tuple(n for n, t in OUTPUT_TOPICS.items()
                                       if t == "std_msgs/msg/Float64")
