"""Message objects (rclpy's, or rosbags' deserialised ones) to kinematic fields.

:class:`Fields` holds what one message says, as the message says it: position,
velocity, orientation, angular rate or array elements, its stamp and frames.
Expressing them in a common frame (Odometry's twist rotated out of the child
frame, NavSatFix to local ENU) is the conversion rule of :mod:`falm_monitor.core.frames`.
What each type's fields mean: ``doc/frames.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import FalmError
from ..interfaces import MsgType

ODOMETRY = MsgType.ODOMETRY.value
POSE_STAMPED = MsgType.POSE_STAMPED.value
POSE_COV_STAMPED = MsgType.POSE_COV_STAMPED.value
TWIST_STAMPED = MsgType.TWIST_STAMPED.value
TRANSFORM_STAMPED = MsgType.TRANSFORM_STAMPED.value
TF_MESSAGE = MsgType.TF_MESSAGE.value
IMU = MsgType.IMU.value
NAVSATFIX = MsgType.NAVSATFIX.value
FLOAT64_ARRAY = MsgType.FLOAT64_ARRAY.value


def frame_name(name: str) -> str:
    """Return a frame id as frames are compared: without a leading '/' (ROS 1 style)."""
    return name[1:] if name.startswith("/") else name


class AdapterError(FalmError):
    """A message cannot be converted (short array, unsupported type)."""


@dataclass(slots=True)
class Fields:
    """Kinematic fields of one message; absent ones are None.

    ``t`` header stamp in s (None without a header); ``pos``/``vel``/``rate`` 3
    floats (NavSatFix: ``pos`` is latitude, longitude in degrees and altitude in
    m until converted); ``quat`` (x, y, z, w); ``arr`` the selected array
    elements; ``frame`` the header's frame_id, ``child`` the child frame id
    (Odometry, TransformStamped, TFMessage); ``status`` NavSatFix's fix status
    (negative: no fix).
    """

    t: float | None
    pos: tuple[float, float, float] | None = None
    vel: tuple[float, float, float] | None = None
    quat: tuple[float, float, float, float] | None = None
    rate: tuple[float, float, float] | None = None
    arr: tuple[float, ...] | None = None
    frame: str = ""
    child: str = ""
    status: int = 0


#: builtin_interfaces/Time's nanosec is below this: a stamp at or above it is no time
NSEC_PER_S = 1_000_000_000


def stamp_s(sec: int, nsec: int) -> float:
    """Return a (sec, nanosec) stamp in seconds; NaN when nanosec is no nanosecond count.

    The one stamp rule of every reader (message objects, CDR one by one and in
    blocks, TF): nanosec >= 1e9 is malformed, and a NaN time is rejected and
    counted (the conversion rule's 'stamp' reason; TF's 'bad'), never taken as a
    time a second or more later.
    """
    return sec + nsec * 1e-9 if 0 <= nsec < NSEC_PER_S else float("nan")


def _stamp(header) -> float:
    s = header.stamp
    return stamp_s(s.sec, s.nanosec)


def _v3(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _q(q) -> tuple[float, float, float, float]:
    return (q.x, q.y, q.z, q.w)


def _transform(tr) -> Fields:
    x = tr.transform
    return Fields(_stamp(tr.header), _v3(x.translation), None, _q(x.rotation),
                  frame=tr.header.frame_id, child=tr.child_frame_id)


def tf_from_msg(msg) -> list[tuple[float, str, str, tuple[float, float, float],
                                   tuple[float, float, float, float]]]:
    """Read a tf2_msgs/TFMessage object: (stamp, parent, child, translation, rotation)s.

    The message-object twin of :func:`~.cdr.parse_tf_message` (its CDR form), in the
    same records, the stamp by :func:`stamp_s`.
    """
    out = []
    for tr in msg.transforms:
        x = tr.transform
        out.append((_stamp(tr.header), tr.header.frame_id, tr.child_frame_id,
                    _v3(x.translation), _q(x.rotation)))
    return out


def fields_from_msg(msg, msgtype: str, indices: Sequence[int] = (), tf_child: str = ""
                    ) -> Fields | None:
    """Extract the kinematic fields of a message object of a supported type.

    ``tf_child`` selects, in a tf2_msgs/TFMessage, the transform whose
    child_frame_id it is; a TFMessage without it gives None (nothing to take from
    this message: not an error).

    Raises:
        AdapterError: unsupported type, or a Float64MultiArray shorter than needed.
    """
    if msgtype == ODOMETRY:
        pose = msg.pose.pose
        tw = msg.twist.twist
        return Fields(_stamp(msg.header), _v3(pose.position), _v3(tw.linear),
                      _q(pose.orientation), _v3(tw.angular), frame=msg.header.frame_id,
                      child=msg.child_frame_id)
    if msgtype in (POSE_STAMPED, POSE_COV_STAMPED):
        pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
        return Fields(_stamp(msg.header), _v3(pose.position), None, _q(pose.orientation),
                      frame=msg.header.frame_id)
    if msgtype == TWIST_STAMPED:
        tw = msg.twist
        return Fields(_stamp(msg.header), None, _v3(tw.linear), None, _v3(tw.angular),
                      frame=msg.header.frame_id)
    if msgtype == TRANSFORM_STAMPED:
        return _transform(msg)
    if msgtype == TF_MESSAGE:
        for tr in msg.transforms:
            if tr.child_frame_id == tf_child:
                return _transform(tr)
        return None
    if msgtype == IMU:
        return Fields(_stamp(msg.header), None, None, _q(msg.orientation),
                      _v3(msg.angular_velocity), frame=msg.header.frame_id)
    if msgtype == NAVSATFIX:
        return Fields(_stamp(msg.header), (msg.latitude, msg.longitude, msg.altitude),
                      frame=msg.header.frame_id, status=int(msg.status.status))
    if msgtype == FLOAT64_ARRAY:
        data = msg.data
        try:
            arr = tuple(float(data[i]) for i in indices)
        except IndexError:
            raise AdapterError(
                f"Float64MultiArray has {len(data)} elements; array_indices needs "
                f"{max(indices) + 1}"
            ) from None
        return Fields(None, arr=arr)
    raise AdapterError(f"unsupported message type {msgtype!r}")
