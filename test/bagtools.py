"""Logs the tests write: ROS 2 and ROS 1 bags of any message, split mcap, ULog files.

Messages are built with rosbags' typestores (Jazzy for ROS 2, Noetic for ROS 1)
and written with rosbags' writers, so every byte is what a recorder would write.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore

TS2 = get_typestore(Stores.ROS2_JAZZY)
TS1 = get_typestore(Stores.ROS1_NOETIC)


def stamp(ts, t: float):
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    return ts.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=ns)


def header(ts, t: float, frame: str, seq: int = 0):
    H = ts.types["std_msgs/msg/Header"]
    if ts is TS1:
        return H(seq=seq, stamp=stamp(ts, t), frame_id=frame)
    return H(stamp=stamp(ts, t), frame_id=frame)


def _v3(ts, v, kind="geometry_msgs/msg/Vector3"):
    return ts.types[kind](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(ts, q):
    return ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                     z=float(q[2]), w=float(q[3]))


def pose(ts, p, q):
    return ts.types["geometry_msgs/msg/Pose"](position=_v3(ts, p, "geometry_msgs/msg/Point"),
                                              orientation=_quat(ts, q))


def odometry(ts, t, pos, quat=(0, 0, 0, 1), vel=(0, 0, 0), rate=(0, 0, 0), frame="map",
             child="base_link"):
    T = ts.types
    return T["nav_msgs/msg/Odometry"](
        header=header(ts, t, frame), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(ts, pos, quat),
                                                       covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=_v3(ts, vel), angular=_v3(ts, rate)),
            covariance=np.zeros(36)))


def pose_cov(ts, t, pos, quat=(0, 0, 0, 1), frame="map"):
    T = ts.types
    return T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=header(ts, t, frame),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(ts, pos, quat),
                                                       covariance=np.zeros(36)))


def pose_stamped(ts, t, pos, quat=(0, 0, 0, 1), frame="map"):
    return ts.types["geometry_msgs/msg/PoseStamped"](header=header(ts, t, frame),
                                                     pose=pose(ts, pos, quat))


def transform(ts, t, parent, child, trans, quat=(0, 0, 0, 1)):
    T = ts.types
    return T["geometry_msgs/msg/TransformStamped"](
        header=header(ts, t, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=_v3(ts, trans),
                                                   rotation=_quat(ts, quat)))


def tf_message(ts, transforms):
    """``transforms``: (t, parent, child, translation, quaternion) tuples."""
    return ts.types["tf2_msgs/msg/TFMessage"](
        transforms=[transform(ts, *tr) for tr in transforms])


def twist_stamped(ts, t, vel, rate, frame="base_link"):
    T = ts.types
    return T["geometry_msgs/msg/TwistStamped"](
        header=header(ts, t, frame),
        twist=T["geometry_msgs/msg/Twist"](linear=_v3(ts, vel), angular=_v3(ts, rate)))


def imu(ts, t, quat, rate, frame="imu_link"):
    T = ts.types
    return T["sensor_msgs/msg/Imu"](
        header=header(ts, t, frame), orientation=_quat(ts, quat),
        orientation_covariance=np.zeros(9), angular_velocity=_v3(ts, rate),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=_v3(ts, (0, 0, 9.81)),
        linear_acceleration_covariance=np.zeros(9))


def navsatfix(ts, t, lat, lon, alt, status=0, frame="gps", service=1, cov_type=0):
    T = ts.types
    return T["sensor_msgs/msg/NavSatFix"](
        header=header(ts, t, frame),
        status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=service),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=np.zeros(9),
        position_covariance_type=cov_type)


def write_bag2(path: Path, streams: dict, storage: str = "mcap", extra: tuple = ()) -> Path:
    """A rosbag2 bag of ``streams``: topic -> (msgtype, [(receive ns, message)]).

    ``extra`` adds connections as (topic, msgtype, kwargs for add_connection,
    [(ns, raw bytes)]): a broken definition, a foreign serialization.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    w = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap"
               else StoragePlugin.SQLITE3)
    w.open()
    rows = []
    for topic, (msgtype, msgs) in streams.items():
        c = w.add_connection(topic, msgtype, typestore=TS2)
        rows += [(ns, k, c, bytes(TS2.serialize_cdr(m, msgtype)))
                 for k, (ns, m) in enumerate(msgs)]
    for topic, msgtype, kw, raws in extra:
        c = w.add_connection(topic, msgtype, **kw)
        rows += [(ns, k, c, raw) for k, (ns, raw) in enumerate(raws)]
    for ns, _, c, raw in sorted(rows, key=lambda r: (r[0], r[1])):
        w.write(c, int(ns), raw)
    w.close()
    return Path(path)


def write_bag1(path: Path, streams: dict, merged: bool = False, chunk_bytes: int = 0,
               compression: str = "") -> Path:
    """A ROS 1 bag (rosbags.rosbag1.Writer) of ROS 1 messages (:data:`TS1`).

    ``merged``: the topics written one after the other (a bag merged offline), so
    chunks overlap in time; else in time order, as a recorder writes.
    ``chunk_bytes``: the chunk size (rosbags' default, 1 MiB, when 0);
    ``compression``: '', 'bz2' or 'lz4'.
    """
    from rosbags.rosbag1 import Writer

    w = Writer(Path(path))
    if chunk_bytes:
        w.chunk_threshold = chunk_bytes
    if compression:
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    w.open()
    rows = []
    for topic, (msgtype, msgs) in streams.items():
        c = w.add_connection(topic, msgtype, typestore=TS1)
        rows += [(ns, k, c, bytes(TS1.serialize_ros1(m, msgtype)))
                 for k, (ns, m) in enumerate(msgs)]
    for ns, _, c, raw in (rows if merged else sorted(rows, key=lambda r: (r[0], r[1]))):
        w.write(c, int(ns), raw)
    w.close()
    return Path(path)


# -- ULog --------------------------------------------------------------------------------
_UTYPES = {"uint64_t": "Q", "float": "f", "double": "d", "uint8_t": "B", "int32_t": "i"}


def write_ulog(path: Path, topics: dict[str, dict[str, np.ndarray]]) -> Path:
    """A PX4 ULog file (format version 1) of ``topics``: name -> {field: values}.

    ``timestamp`` (us) must be a field of each; a field named like ``q[2]`` is an
    element of a float array ``q``; a name ``topic#1`` is instance 1 of ``topic``.
    Fields are float32 unless named timestamp.
    """
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0))

    def msg(kind: bytes, payload: bytes) -> None:
        out.extend(struct.pack("<HB", len(payload), kind[0]) + payload)

    msg(b"B", bytes(8) + bytes(8) + bytes(24))  # flag bits: no appended data
    layouts = {}
    for name, fields in topics.items():
        arrays: dict[str, int] = {}
        order = []
        for f in fields:
            if f == "timestamp":
                continue
            base, _, idx = f.partition("[")
            if idx:
                arrays[base] = max(arrays.get(base, 0), int(idx[:-1]) + 1)
                if base not in order:
                    order.append(base)
            else:
                order.append(f)
        spec = ["uint64_t timestamp"]
        cols = ["timestamp"]
        for f in order:
            if f in arrays:
                spec.append(f"float[{arrays[f]}] {f}")
                cols += [f"{f}[{i}]" for i in range(arrays[f])]
            else:
                spec.append(f"float {f}")
                cols.append(f)
        base = name.partition("#")[0]  # "topic#1": instance 1 of topic (multi_id)
        if base not in {n.partition("#")[0] for n in layouts}:
            msg(b"F", f"{base}:{';'.join(spec)};".encode())
        layouts[name] = cols
    rows = []
    for msg_id, (name, fields) in enumerate(topics.items()):
        base, _, inst = name.partition("#")
        msg(b"A", struct.pack("<BH", int(inst or 0), msg_id) + base.encode())
        cols = layouts[name]
        fmt = "<Q" + "f" * (len(cols) - 1)
        ts = np.asarray(fields["timestamp"], dtype=np.uint64)
        for k in range(len(ts)):
            vals = [float(fields[c][k]) for c in cols[1:]]
            rows.append((int(ts[k]), msg_id, struct.pack("<H", msg_id) +
                         struct.pack(fmt, int(ts[k]), *vals)))
    for _, _, payload in sorted(rows, key=lambda r: (r[0], r[1])):
        msg(b"D", payload)
    Path(path).write_bytes(bytes(out))
    return Path(path)
