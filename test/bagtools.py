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


# -- mcap as other writers lay it out: one compressed chunk, lz4, no message index, lies ---------
def mcap_records(path: Path) -> list[tuple[int, bytes]]:
    """The (opcode, body) records inside the chunks of an mcap file, in order."""
    from rosbags.rosbag2.storage_mcap import decompress

    raw = Path(path).read_bytes()
    out, pos = [], 8
    while pos + 9 <= len(raw):
        op, n = struct.unpack_from("<BQ", raw, pos)
        body = raw[pos + 9:pos + 9 + n]
        if op in (0x02, 0x0F):
            break
        if op == 0x06:
            _, _, usize, crc, clen = struct.unpack_from("<QQQII", body)
            kind = body[32:32 + clen].decode()
            (csize,) = struct.unpack_from("<Q", body, 32 + clen)
            data = decompress(body[40 + clen:40 + clen + csize], kind, usize, crc)
            k = 0
            while k < len(data):
                o, m = struct.unpack_from("<BQ", data, k)
                out.append((o, data[k + 9:k + 9 + m]))
                k += 9 + m
        elif op in (0x03, 0x04, 0x05):
            out.append((op, body))
        pos += 9 + n
    return out


def write_mcap(path: Path, records: list[tuple[int, bytes]], compression: str = "zstd",
               chunk_bytes: int = 2**30, message_index: bool = True, summary: bool = True,
               index_only: int | None = None, empty_counts: bool = False) -> Path:
    """An mcap of ``records`` (see :func:`mcap_records`) laid out as asked.

    ``chunk_bytes``: uncompressed bytes per chunk (the default: one chunk);
    ``compression``: 'zstd', 'lz4' or '' (CRC written, as the mcap library does);
    ``message_index``: write each chunk's message index records (optional in the spec);
    ``summary``: the summary (schemas, channels, chunk indexes, statistics), else a footer
    with no summary offset;
    ``index_only``: a lying summary that indexes only the first ``index_only`` chunks;
    ``empty_counts``: statistics whose per-channel count map is empty (spec-valid).
    """
    import zlib

    import lz4.frame
    from backports import zstd

    def rec(op, body):
        return struct.pack("<BQ", op, len(body)) + body

    def s(text):
        b = text.encode() if isinstance(text, str) else text
        return struct.pack("<I", len(b)) + b

    press = {"zstd": zstd.compress, "lz4": lz4.frame.compress, "": lambda b: b}[compression]
    out = bytearray(b"\x89MCAP0\r\n" + rec(0x01, s("ros2") + s("falm-test")))
    groups, cur = [], []
    for op, body in records:
        cur.append((op, body))
        if sum(9 + len(b) for _, b in cur) >= chunk_bytes:
            groups.append(cur)
            cur = []
    if cur:
        groups.append(cur)
    chunk_index, counts, times = [], {}, []
    for group in groups:
        plain, idx = bytearray(), {}
        for op, body in group:
            if op == 0x05:
                cid, _, log_t = struct.unpack_from("<HIQ", body)
                idx.setdefault(cid, []).append((log_t, len(plain)))
                counts[cid] = counts.get(cid, 0) + 1
                times.append(log_t)
            plain += rec(op, body)
        ts = [t for v in idx.values() for t, _ in v] or [0]
        comp = press(bytes(plain))
        start = len(out)
        out += rec(0x06, struct.pack("<QQQI", min(ts), max(ts), len(plain),
                                     zlib.crc32(plain)) + s(compression)
                   + struct.pack("<Q", len(comp)) + comp)
        chunk_len = len(out) - start
        offsets = {}
        if message_index:
            for cid, entries in idx.items():
                offsets[cid] = len(out)
                out += rec(0x07, struct.pack("<HI", cid, 16 * len(entries))
                           + b"".join(struct.pack("<QQ", t, o) for t, o in entries))
        chunk_index.append(struct.pack("<QQQQ", min(ts), max(ts), start, chunk_len)
                           + struct.pack("<I", 10 * len(offsets))
                           + b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
                           + struct.pack("<Q", len(out) - start - chunk_len) + s(compression)
                           + struct.pack("<QQ", len(comp), len(plain)))
    out += rec(0x0F, struct.pack("<I", 0))
    if not summary:  # a footer that points at no summary
        return _write(path, out + rec(0x02, struct.pack("<QQI", 0, 0, 0)) + b"\x89MCAP0\r\n")
    summary_start = len(out)
    for op, body in records:
        if op in (0x03, 0x04):
            out += rec(op, body)
    for ci in chunk_index[:index_only]:
        out += rec(0x08, ci)
    per = {} if empty_counts else counts
    out += rec(0x0B, struct.pack("<QHIIIIQQ", len(times), 0, len(counts), 0, 0, 0,
                                 min(times, default=0), max(times, default=0))
               + struct.pack("<I", 10 * len(per))
               + b"".join(struct.pack("<HQ", c, n) for c, n in per.items()))
    out += rec(0x02, struct.pack("<QQI", summary_start, 0, 0)) + b"\x89MCAP0\r\n"
    return _write(path, out)


def _write(path: Path, data) -> Path:
    Path(path).write_bytes(bytes(data))
    return Path(path)
