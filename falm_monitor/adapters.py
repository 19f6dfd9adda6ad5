"""Message adapters: ROS message -> kinematic fields -> perturbation vector.

One home for every message-to-vector conversion of the project. Two front ends
produce the same :class:`Fields`:

* :func:`fields_from_msg` reads a message *object* (rclpy messages in the node,
  rosbags-deserialised ones in tests: both have the same field names);
* :class:`CdrExtractor` reads the needed fields straight from CDR bytes (the
  replay's fast path), vectorised over many messages, without deserialising.

:class:`Perturbation` turns (state fields, reference fields) into the weighted
``dX = W (x_state - x_ref)`` of theory.md section 4: position, velocity and
angular-rate differences, the attitude error as the rotation vector of
``q_ref^-1 q_state``, and selected Float64MultiArray elements.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .config import ConfigError, MonitorConfig
from .errors import FalmError

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"

#: Which components each supported type carries.
PROVIDES: dict[str, frozenset[str]] = {
    ODOMETRY: frozenset({"position", "velocity", "attitude", "angular_rate"}),
    POSE_STAMPED: frozenset({"position", "attitude"}),
    POSE_COV_STAMPED: frozenset({"position", "attitude"}),
    TWIST_STAMPED: frozenset({"velocity", "angular_rate"}),
    FLOAT64_ARRAY: frozenset({"array"}),
}
HAS_HEADER = {t: t != FLOAT64_ARRAY for t in PROVIDES}
SIZES = {"position": 3, "velocity": 3, "attitude": 3, "angular_rate": 3}


class AdapterError(FalmError):
    """A message cannot be converted (bad quaternion, short array, wrong type)."""


@dataclass(slots=True)
class Fields:
    """Kinematic fields of one message; absent ones are None.

    ``t`` header stamp in s (None without a header); ``pos``/``vel``/``rate`` 3
    floats; ``quat`` (x, y, z, w) unit quaternion; ``arr`` the selected array
    elements.
    """

    t: float | None
    pos: tuple[float, float, float] | None = None
    vel: tuple[float, float, float] | None = None
    quat: tuple[float, float, float, float] | None = None
    rate: tuple[float, float, float] | None = None
    arr: tuple[float, ...] | None = None


def _stamp(header) -> float:
    s = header.stamp
    return s.sec + s.nanosec * 1e-9


def _v3(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _q(q) -> tuple[float, float, float, float]:
    return (q.x, q.y, q.z, q.w)


def fields_from_msg(msg, msgtype: str, indices: Sequence[int] = ()) -> Fields:
    """Extract the kinematic fields of a message object of a supported type.

    Raises:
        AdapterError: unsupported type, or a Float64MultiArray shorter than needed.
    """
    if msgtype == ODOMETRY:
        pose = msg.pose.pose
        tw = msg.twist.twist
        return Fields(_stamp(msg.header), _v3(pose.position), _v3(tw.linear),
                      _q(pose.orientation), _v3(tw.angular))
    if msgtype == POSE_STAMPED:
        return Fields(_stamp(msg.header), _v3(msg.pose.position), None, _q(msg.pose.orientation))
    if msgtype == POSE_COV_STAMPED:
        pose = msg.pose.pose
        return Fields(_stamp(msg.header), _v3(pose.position), None, _q(pose.orientation))
    if msgtype == TWIST_STAMPED:
        tw = msg.twist
        return Fields(_stamp(msg.header), None, _v3(tw.linear), None, _v3(tw.angular))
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


# -- quaternions -----------------------------------------------------------------------
def quat_normalise(q: Sequence[float]) -> tuple[float, float, float, float] | None:
    """Return the unit quaternion (x, y, z, w), or None for a zero or non-finite one."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-12 and math.isfinite(n)):
        return None
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def slerp(q0: Sequence[float], q1: Sequence[float], u: float) -> tuple[float, ...]:
    """Spherical interpolation (u in [0, 1]; u > 1 extrapolates), shortest path."""
    d = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
    if d < 0.0:  # q and -q are one rotation: take the short way
        q1 = (-q1[0], -q1[1], -q1[2], -q1[3])
        d = -d
    if d > 0.9995:
        out = tuple(a + u * (b - a) for a, b in zip(q0, q1))
    else:
        th = math.acos(min(d, 1.0))
        s = math.sin(th)
        w0 = math.sin((1.0 - u) * th) / s
        w1 = math.sin(u * th) / s
        out = tuple(w0 * a + w1 * b for a, b in zip(q0, q1))
    return quat_normalise(out) or tuple(q0)


def attitude_error(q_ref: Sequence[float], q_state: Sequence[float]
                   ) -> tuple[float, float, float]:
    """Rotation vector (rad) of ``q_ref^-1 q_state``, angle in [0, pi] (wraps)."""
    ax, ay, az, aw = -q_ref[0], -q_ref[1], -q_ref[2], q_ref[3]  # conjugate = inverse
    bx, by, bz, bw = q_state
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    if w < 0.0:  # the same rotation with angle <= pi
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)  # small-angle limit
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


# -- the weighted perturbation -----------------------------------------------------------
class Perturbation:
    """``dX = W (state - reference)`` for the configured components.

    Raises ConfigError at construction when a component is not carried by the
    state or the reference type, or the weights do not fit.
    """

    def __init__(self, config: MonitorConfig) -> None:
        comps = list(config.components)
        for role, typ in (("state", config.state_type), ("reference", config.reference_type)):
            missing = [c for c in comps if c not in PROVIDES[typ]]
            if missing:
                raise ConfigError(
                    f"parameter 'components': {role} type {typ} does not carry "
                    f"{', '.join(missing)} (it has: {', '.join(sorted(PROVIDES[typ]))})"
                )
        self.components = comps
        self.indices = tuple(int(i) for i in config.array_indices)
        sizes = [len(self.indices) if c == "array" else SIZES[c] for c in comps]
        self.dim = sum(sizes)
        w = [float(v) for v in config.weights]
        if len(w) == 1:
            full = w * self.dim
        elif len(w) == len(comps):
            full = [wi for wi, n in zip(w, sizes) for _ in range(n)]
        elif len(w) == self.dim:
            full = w
        else:
            raise ConfigError(
                f"parameter 'weights': {len(w)} values fit neither 1, the {len(comps)} "
                f"components nor the {self.dim} elements of dX"
            )
        self.weights = tuple(full)
        self.weight_array = np.array(full)
        self.labels = [
            f"{c}[{i}]" if c == "array" else f"{c}.{a}"
            for c in comps
            for i, a in (
                zip(self.indices, self.indices) if c == "array" else enumerate("xyz")
            )
        ]
        self._uses_quat = "attitude" in comps

    def vector(self, s: Fields, r: Fields) -> list[float]:
        """Return the weighted perturbation of a state and an (interpolated) reference."""
        out: list[float] = []
        for c in self.components:
            if c == "position":
                a, b = s.pos, r.pos
            elif c == "velocity":
                a, b = s.vel, r.vel
            elif c == "angular_rate":
                a, b = s.rate, r.rate
            elif c == "attitude":
                out.extend(attitude_error(r.quat, s.quat))
                continue
            else:
                a, b = s.arr, r.arr
            out.extend(x - y for x, y in zip(a, b))
        w = self.weights
        return [v * wi for v, wi in zip(out, w)]

    def vectors(self, s: dict[str, np.ndarray], r: dict[str, np.ndarray]) -> np.ndarray:
        """Vectorised :meth:`vector` over arrays of fields (N, k) -> (N, dim)."""
        cols = []
        for c in self.components:
            key = {"position": "pos", "velocity": "vel", "angular_rate": "rate",
                   "array": "arr"}.get(c)
            if c == "attitude":
                cols.append(attitude_error_batch(r["quat"], s["quat"]))
            else:
                cols.append(s[key] - r[key])
        return np.concatenate(cols, axis=1) * self.weight_array


# -- vectorised quaternion helpers ------------------------------------------------------------
def quat_normalise_batch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return unit quaternions (N, 4) and a mask of the valid (non-zero, finite) ones."""
    n = np.sqrt(np.einsum("ij,ij->i", q, q))
    ok = np.isfinite(n) & (n > 1e-12)
    safe = np.where(ok, n, 1.0)
    return q / safe[:, None], ok


def slerp_batch(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise :func:`slerp` of (N, 4) arrays."""
    d = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where((d < 0.0)[:, None], -q1, q1)
    d = np.abs(d)
    lin = d > 0.9995
    th = np.arccos(np.minimum(d, 1.0))
    s = np.where(lin, 1.0, np.sin(th))
    w0 = np.where(lin, 1.0 - u, np.sin((1.0 - u) * th) / s)
    w1 = np.where(lin, u, np.sin(u * th) / s)
    out = w0[:, None] * q0 + w1[:, None] * q1
    qn, ok = quat_normalise_batch(out)
    return np.where(ok[:, None], qn, q0)


def attitude_error_batch(q_ref: np.ndarray, q_state: np.ndarray) -> np.ndarray:
    """Row-wise :func:`attitude_error` of (N, 4) arrays -> (N, 3)."""
    ax, ay, az, aw = (-q_ref[:, 0], -q_ref[:, 1], -q_ref[:, 2], q_ref[:, 3])
    bx, by, bz, bw = q_state.T
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    flip = w < 0.0
    x, y, z, w = (np.where(flip, -v, v) for v in (x, y, z, w))
    s = np.sqrt(x * x + y * y + z * z)
    small = s < 1e-12
    k = np.where(small, 2.0, 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return np.stack([k * x, k * y, k * z], axis=1)


# -- CDR fast path ---------------------------------------------------------------------------
# Offsets of the fields after the header's variable-length strings, relative to
# the 8-aligned start of the first float64 block (CDR aligns relative to the
# byte after the 4-byte encapsulation header).
_LAYOUT = {
    # type: (number of strings after the stamp, {field: (float64 offset, count)})
    ODOMETRY: (2, {"pos": (0, 3), "quat": (3, 4), "vel": (3 + 4 + 36, 3),
                   "rate": (3 + 4 + 36 + 3, 3)}),
    POSE_STAMPED: (1, {"pos": (0, 3), "quat": (3, 4)}),
    POSE_COV_STAMPED: (1, {"pos": (0, 3), "quat": (3, 4)}),
    TWIST_STAMPED: (1, {"vel": (0, 3), "rate": (3, 3)}),
}
_MIN_FLOATS = {ODOMETRY: 3 + 4 + 36 + 3 + 3 + 36, POSE_STAMPED: 7, POSE_COV_STAMPED: 7 + 36,
               TWIST_STAMPED: 6}


class CdrExtractor:
    """Read stamps and kinematic fields straight from CDR-serialised messages.

    ``extract(raws)`` takes a list of ``bytes``/``memoryview`` messages of one
    type and returns ``{'t', 'pos', 'vel', 'quat', 'rate', 'arr'}`` arrays (only
    those the type carries) and a per-message ``ok`` mask; a message too short or
    otherwise malformed is marked not ok (counted by the caller), never guessed.
    Messages sharing one layout (the same frame-id lengths: the usual case) are
    read with one vectorised view; the rest one by one with ``struct``.
    """

    def __init__(self, msgtype: str, indices: Sequence[int] = ()) -> None:
        if msgtype not in PROVIDES:
            raise AdapterError(f"unsupported message type {msgtype!r}")
        self.msgtype = msgtype
        self.indices = np.asarray(list(indices), dtype=np.intp)

    def extract(self, raws: Sequence[bytes]) -> dict[str, np.ndarray]:
        n = len(raws)
        if self.msgtype == FLOAT64_ARRAY:
            return self._extract_array(raws)
        nstr, fields = _LAYOUT[self.msgtype]
        out: dict[str, np.ndarray] = {"t": np.full(n, np.nan), "ok": np.zeros(n, dtype=bool)}
        for name, (_, cnt) in fields.items():
            out[name] = np.full((n, cnt), np.nan)
        if n == 0:
            return out
        # the usual case: one layout for the whole batch (same length, same frame-id
        # lengths), checked for every message with one vectorised comparison
        lens = np.fromiter(map(len, raws), dtype=np.int64, count=n)
        if (lens == lens[0]).all():
            lay = self._layout(raws[0], nstr)
            if lay is not None:
                endian, off, length, words = lay
                arr = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, length)
                cols = np.concatenate([np.arange(4)] + [np.arange(w, w + 4) for w in words])
                same = (arr[:, cols] == arr[0, cols]).all(axis=1)
                if same.all():
                    self._fill(out, arr, np.arange(n), endian, off, length, fields)
                    return out
        # mixed layouts: group the messages by layout
        keys: dict[tuple[str, int, int], list[int]] = {}
        for i, raw in enumerate(raws):
            lay = self._layout(raw, nstr)
            if lay is not None:
                keys.setdefault(lay[:3], []).append(i)
        for (endian, off, length), idx in keys.items():
            arr = np.frombuffer(b"".join([raws[i] for i in idx]), dtype=np.uint8).reshape(
                len(idx), length)
            self._fill(out, arr, np.asarray(idx, dtype=np.intp), endian, off, length, fields)
        return out

    @staticmethod
    def _fill(out: dict[str, np.ndarray], arr: np.ndarray, ii: np.ndarray, endian: str,
              off: int, length: int, fields: dict[str, tuple[int, int]]) -> None:
        head = np.ascontiguousarray(arr[:, 4:12]).view(endian + "u4")
        out["t"][ii] = head[:, 0].astype(np.int32) + head[:, 1] * 1e-9
        for name, (fo, cnt) in fields.items():  # copy only the bytes of each field
            a = off + 8 * fo
            out[name][ii] = np.ascontiguousarray(arr[:, a:a + 8 * cnt]).view(endian + "f8")
        out["ok"][ii] = True

    def _layout(self, raw, nstr: int) -> tuple[str, int, int, list[int]] | None:
        """(endianness, float block offset, length, offsets of the string-length words)."""
        ln = len(raw)
        if ln < 16:
            return None
        kind = raw[1]
        if kind not in (0, 1) or raw[0] != 0:
            return None
        endian = "<" if kind == 1 else ">"
        o = 8  # after sec, nanosec (offsets relative to the body start, +4 in raw)
        words = []
        for _ in range(nstr):
            o = (o + 3) & ~3
            if 4 + o + 4 > ln:
                return None
            words.append(4 + o)
            (slen,) = struct.unpack_from(endian + "I", raw, 4 + o)
            o += 4 + slen
        o = (o + 7) & ~7
        need = 4 + o + 8 * _MIN_FLOATS[self.msgtype]
        if need > ln:
            return None
        return endian, 4 + o, ln, words

    def _extract_array(self, raws: Sequence[bytes]) -> dict[str, np.ndarray]:
        n = len(raws)
        k = len(self.indices)
        out = {"t": np.full(n, np.nan), "ok": np.zeros(n, dtype=bool),
               "arr": np.full((n, k), np.nan)}
        need = int(self.indices.max()) + 1 if k else 0
        for i, raw in enumerate(raws):
            vals = _f64_array_from_cdr(raw)
            if vals is None or len(vals) < need:
                continue
            out["arr"][i] = vals[self.indices]
            out["ok"][i] = True
        return out


def _f64_array_from_cdr(raw) -> np.ndarray | None:
    """Return the ``data`` of a Float64MultiArray in CDR, or None if malformed."""
    ln = len(raw)
    if ln < 16 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    e = "<" if raw[1] == 1 else ">"
    o = 0
    try:
        (ndim,) = struct.unpack_from(e + "I", raw, 4 + o)
        o += 4
        for _ in range(ndim):  # MultiArrayDimension: string label, uint32 size, stride
            o = (o + 3) & ~3
            (slen,) = struct.unpack_from(e + "I", raw, 4 + o)
            o += 4 + slen
            o = (o + 3) & ~3
            o += 8
        o = (o + 3) & ~3
        o += 4  # data_offset
        o = (o + 3) & ~3
        (count,) = struct.unpack_from(e + "I", raw, 4 + o)
        o += 4
        o = (o + 7) & ~7
        if 4 + o + 8 * count > ln:
            return None
        return np.frombuffer(bytes(raw), dtype=e + "f8", count=count, offset=4 + o)
    except struct.error:
        return None
