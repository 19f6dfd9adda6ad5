"""Rotations of the monitor: unit quaternions (x, y, z, w), as ROS orders them.

Scalar forms for the node's per-message path (a scipy ``Rotation`` costs about
10 us to build, more than the whole message), batch forms on scipy's
``Rotation`` for arrays (the replay and the TF buffer). Each pair is tested
against the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

Quat = tuple[float, float, float, float]


def quat_normalise(q: Sequence[float]) -> Quat | None:
    """Return the unit quaternion (x, y, z, w), or None for a zero or non-finite one."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-12 and math.isfinite(n)):
        return None
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_normalise_batch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return unit quaternions (N, 4) and a mask of the valid (non-zero, finite) ones."""
    # summed in the scalar form's order (not einsum's): both paths give the same bits
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
                    + q[:, 3] * q[:, 3])
    ok = np.isfinite(n) & (n > 1e-12)
    safe = np.where(ok, n, 1.0)
    return q / safe[:, None], ok


def quat_mul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product ``a b`` (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate the vector ``v`` by the unit quaternion ``q`` (``q v q*``)."""
    x, y, z, w = q
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx = 2.0 * (y * v[2] - z * v[1])
    ty = 2.0 * (z * v[0] - x * v[2])
    tz = 2.0 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + (y * tz - z * ty),
            v[1] + w * ty + (z * tx - x * tz),
            v[2] + w * tz + (x * ty - y * tx))


def rotate_batch(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise :func:`quat_rotate` of (N, 4) unit quaternions and (N, 3) vectors.

    The same expression as the scalar form, vectorised (rather than scipy's
    matrix product): both paths give the same bits, so a vector that overflows
    on one overflows on the other and the conversion rule rejects it on both.
    """
    if not len(q):
        return np.zeros((0, 3))
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    with np.errstate(over="ignore", invalid="ignore"):
        tx = 2.0 * (y * v2 - z * v1)
        ty = 2.0 * (z * v0 - x * v2)
        tz = 2.0 * (x * v1 - y * v0)
        return np.stack([v0 + w * tx + (y * tz - z * ty),
                         v1 + w * ty + (z * tx - x * tz),
                         v2 + w * tz + (x * ty - y * tx)], axis=1)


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


def attitude_error(q_ref: Sequence[float], q_state: Sequence[float]
                   ) -> tuple[float, float, float]:
    """Rotation vector (rad) of ``q_ref^-1 q_state``, angle in [0, pi] (wraps)."""
    x, y, z, w = quat_mul((-q_ref[0], -q_ref[1], -q_ref[2], q_ref[3]), q_state)
    if w < 0.0:  # the same rotation with angle <= pi
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)  # small-angle limit
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def attitude_error_batch(q_ref: np.ndarray, q_state: np.ndarray) -> np.ndarray:
    """Row-wise :func:`attitude_error` of (N, 4) arrays -> (N, 3), with scipy's rotvec."""
    if not len(q_ref):
        return np.zeros((0, 3))
    return (Rotation.from_quat(q_ref).inv() * Rotation.from_quat(q_state)).as_rotvec()


def yaw(q: Sequence[float]) -> float:
    """Heading (rad, about z) of a unit quaternion: the planar attitude."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_batch(q: np.ndarray) -> np.ndarray:
    """Row-wise :func:`yaw`."""
    x, y, z, w = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap_angle(a):
    """Return an angle difference in [-pi, pi): of a float, or of each element of an array.

    One body for both paths: Python's ``%`` on floats and numpy's on arrays are the
    same floored modulo (fmod, then the divisor's sign), so the bits agree.
    """
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def z_towards(dirs: np.ndarray) -> np.ndarray:
    """Return unit quaternions (N, 4) turning the body z-axis onto each direction (a thrust)."""
    z = np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(dirs, axis=1, keepdims=True)
    d = np.where(n > 0, dirs / np.where(n > 0, n, 1.0), z)
    axis = np.cross(z, d)
    s = np.linalg.norm(axis, axis=1)
    ang = np.arctan2(s, d[:, 2])
    k = np.where(s > 1e-12, np.sin(ang / 2) / np.where(s > 1e-12, s, 1.0), 0.0)
    q = np.concatenate([axis * k[:, None], np.cos(ang / 2)[:, None]], axis=1)
    q[s <= 1e-12] = (0.0, 0.0, 0.0, 1.0)
    return q
