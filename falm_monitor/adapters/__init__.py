"""Message adapters: ROS message -> kinematic fields -> perturbation vector.

One home for every message-to-vector conversion of the project. Two front ends
produce the same :class:`Fields`:

* :func:`fields_from_msg` (:mod:`.fields`) reads a message *object* (rclpy
  messages in the node, rosbags-deserialised ones in tests: both have the same
  field names);
* :class:`CdrExtractor` (:mod:`.cdr`) reads the needed fields straight from CDR
  bytes (the replay's fast path), vectorised over many messages.

:class:`Perturbation` (:mod:`.perturbation`) turns (state fields, reference
fields) into the weighted ``dX``; :mod:`.rotations` holds the quaternion
arithmetic, :mod:`.geodesy` the NavSatFix conversion to local ENU.
"""

from .cdr import CdrExtractor, FrameTable, parse_tf_message
from .fields import (
    FLOAT64_ARRAY,
    IMU,
    NAVSATFIX,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    TF_MESSAGE,
    TRANSFORM_STAMPED,
    TWIST_STAMPED,
    AdapterError,
    Fields,
    fields_from_msg,
    tf_from_msg,
)
from .perturbation import Perturbation
from .rotations import (
    attitude_error,
    attitude_error_batch,
    quat_normalise,
    quat_normalise_batch,
    slerp,
    slerp_batch,
)

__all__ = [
    "FLOAT64_ARRAY", "IMU", "NAVSATFIX", "ODOMETRY", "POSE_COV_STAMPED", "POSE_STAMPED",
    "TF_MESSAGE", "TRANSFORM_STAMPED", "TWIST_STAMPED", "AdapterError", "CdrExtractor",
    "Fields", "FrameTable", "Perturbation", "attitude_error", "attitude_error_batch",
    "fields_from_msg", "parse_tf_message", "quat_normalise", "quat_normalise_batch", "slerp",
    "slerp_batch", "tf_from_msg",
]
