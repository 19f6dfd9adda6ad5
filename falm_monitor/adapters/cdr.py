"""The replay's fast path: kinematic fields straight from CDR bytes, many at once.

:class:`CdrExtractor` reads the fields :func:`~.fields.fields_from_msg` would
give, without deserialising: messages sharing one layout (the same length and
the same frame ids: the usual case) with one vectorised view, the rest grouped
by layout. A message too short or otherwise malformed is marked not ok (counted
by the caller), never guessed. tf2_msgs/TFMessage (a sequence of transforms)
is parsed message by message (:func:`parse_tf_message`), as is
Float64MultiArray.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..interfaces import TYPES
from .fields import (
    FLOAT64_ARRAY,
    IMU,
    NAVSATFIX,
    NSEC_PER_S,
    ODOMETRY,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    TF_MESSAGE,
    TRANSFORM_STAMPED,
    TWIST_STAMPED,
    AdapterError,
    Fields,
    frame_name,
    stamp_s,
)


@dataclass(frozen=True)
class _Layout:
    """Where a fixed-size type's fields are, after its header strings.

    ``strings``: the string fields after the stamp (frame, child); ``pre``:
    small fields between them and the float64 block, (name, struct code);
    ``floats``: field -> (float64 offset, count) from the 8-aligned block start
    (CDR aligns relative to the byte after the 4-byte encapsulation header);
    ``min_floats``: the block's float64 count (shorter messages are malformed).
    """

    strings: tuple[str, ...]
    floats: dict[str, tuple[int, int]]
    min_floats: int
    pre: tuple[tuple[str, str], ...] = ()


LAYOUTS = {
    ODOMETRY: _Layout(("frame", "child"), {"pos": (0, 3), "quat": (3, 4), "vel": (43, 3),
                                           "rate": (46, 3)}, 3 + 4 + 36 + 3 + 3 + 36),
    POSE_STAMPED: _Layout(("frame",), {"pos": (0, 3), "quat": (3, 4)}, 7),
    POSE_COV_STAMPED: _Layout(("frame",), {"pos": (0, 3), "quat": (3, 4)}, 7 + 36),
    TWIST_STAMPED: _Layout(("frame",), {"vel": (0, 3), "rate": (3, 3)}, 6),
    TRANSFORM_STAMPED: _Layout(("frame", "child"), {"pos": (0, 3), "quat": (3, 4)}, 7),
    IMU: _Layout(("frame",), {"quat": (0, 4), "rate": (13, 3)}, 4 + 9 + 3 + 9 + 3 + 9),
    # NavSatStatus (int8 status, uint16 service) sits between frame_id and the floats
    NAVSATFIX: _Layout(("frame",), {"pos": (0, 3)}, 3 + 9, (("status", "b"), ("service", "H"))),
}
_ALIGN = {"b": 1, "B": 1, "H": 2, "h": 2, "I": 4, "i": 4}
_STAMP = {"<": struct.Struct("<iI"), ">": struct.Struct(">iI")}
#: what :meth:`CdrExtractor.extract_one` gives for a TFMessage without the child frame
ABSENT_FIELDS = Fields(None)


def cdr_string(raw, o: int, endian: str, ln: int) -> tuple[str, int] | None:
    """Read a CDR string at body offset ``o`` (4-aligned); return it and the offset after."""
    o = (o + 3) & ~3
    if 4 + o + 4 > ln:
        return None
    (slen,) = struct.unpack_from(endian + "I", raw, 4 + o)
    if slen == 0 or 4 + o + 4 + slen > ln:
        return None
    text = bytes(raw[4 + o + 4:4 + o + 4 + slen - 1]).decode("utf-8", "replace")
    return text, o + 4 + slen


#: bytes after the float64 block (NavSatFix's uint8 position_covariance_type)
_TAIL = {NAVSATFIX: 1}
#: the MD5 of each fixed-layout type's standard ROS 1 definition (Noetic's; a test checks
#: them against rosbags' Noetic store): a bag's connection with another MD5 has another
#: layout, converted from its own definition
ROS1_MD5 = {
    ODOMETRY: "cd5e73d190d741a2f92e81eda573aca7",
    POSE_STAMPED: "d3812c3cbc69362b77dc0b19b345f8f5",
    POSE_COV_STAMPED: "953b798c0f514ff060a53a3498ce6246",
    TWIST_STAMPED: "98d34b0043a2093cf9d9345ab6eef12e",
    TRANSFORM_STAMPED: "b5764a33bfeb3588febc2682852579b0",
    IMU: "6a62c6daae103f4ff57a132d6f95cec2",
    NAVSATFIX: "2d3a8cd499b9b4a0249fb98fd05cfa48",
}
_U32LE = struct.Struct("<I")


def ros1_to_cdr(raw, msgtype: str) -> bytes | None:
    """Return the CDR bytes of a ROS 1 message of a fixed-layout type, as rosbags converts it.

    The same layout table as the extractor: a ROS 1 message is seq, stamp, its
    strings (length, bytes), the small fields, the float64 block and its tail,
    packed; CDR drops seq, ends each string with a NUL and aligns (4 for lengths,
    the small fields to their size, 8 for the block; zero padding). Byte for byte
    what ``rosbags``' ``ros1_to_cdr`` gives for the standard definition (a test),
    at a fraction of its cost. None when the bytes do not fit the layout (the
    caller converts them the general way, which says why).
    """
    lay = LAYOUTS[msgtype]
    ln = len(raw)
    parts = [b"\x00\x01\x00\x00", bytes(raw[4:12])]
    i, o = 12, 8  # read offset in raw; write offset in the CDR body
    for _ in lay.strings:
        if i + 4 > ln:
            return None
        (slen,) = _U32LE.unpack_from(raw, i)
        if i + 4 + slen > ln:
            return None
        pad = -o & 3
        parts += [b"\x00" * pad, _U32LE.pack(slen + 1), bytes(raw[i + 4:i + 4 + slen]), b"\x00"]
        o += pad + 4 + slen + 1
        i += 4 + slen
    for _, code in lay.pre:
        size = struct.calcsize(code)
        pad = -o & (_ALIGN[code] - 1)
        parts += [b"\x00" * pad, bytes(raw[i:i + size])]
        o += pad + size
        i += size
    if ln - i != 8 * lay.min_floats + _TAIL.get(msgtype, 0):
        return None
    parts += [b"\x00" * (-o & 7), bytes(raw[i:])]
    return b"".join(parts)


class FrameTable:
    """Frame names as small integer codes, shared by the messages of a replay."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self._codes: dict[str, int] = {}

    def code(self, name: str) -> int:
        """Return the code of a frame id (compared without a leading '/')."""
        name = frame_name(name)
        c = self._codes.get(name)
        if c is None:
            c = self._codes[name] = len(self.names)
            self.names.append(name)
        return c


def _endian(raw) -> str | None:
    if len(raw) < 16 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    return "<" if raw[1] == 1 else ">"


class CdrExtractor:
    """Read stamps, frames and kinematic fields straight from CDR-serialised messages.

    ``extract(raws)`` takes a list of ``bytes``/``memoryview`` messages of one
    type and returns ``{'t', 'ok', 'frame', 'child', <fields>}``: arrays of the
    fields the type carries (``pos``, ``vel``, ``quat``, ``rate``, ``arr``,
    ``status``), frame codes of :attr:`frames` (-1 where absent) and the ``ok``
    mask. For a TFMessage, ``present`` marks the messages that hold ``tf_child``.
    """

    def __init__(self, msgtype: str, indices: Sequence[int] = (), tf_child: str = "",
                 frames: FrameTable | None = None) -> None:
        if msgtype not in TYPES:
            raise AdapterError(f"unsupported message type {msgtype!r}")
        self.msgtype = msgtype
        self.indices = np.asarray(list(indices), dtype=np.intp)
        self.tf_child = tf_child
        self.frames = frames if frames is not None else FrameTable()
        # extract_one's last layout: (info, encapsulation header, end of its strings, the
        # bytes after the stamp up to there, frame, child)
        self._last: tuple | None = None

    def _empty(self, n: int) -> dict[str, np.ndarray]:
        out = {"t": np.full(n, np.nan), "ok": np.zeros(n, dtype=bool),
               "frame": np.full(n, -1, dtype=np.int32), "child": np.full(n, -1, dtype=np.int32)}
        if self.msgtype == FLOAT64_ARRAY:
            out["arr"] = np.full((n, len(self.indices)), np.nan)
        elif self.msgtype == TF_MESSAGE:
            out.update(pos=np.full((n, 3), np.nan), quat=np.full((n, 4), np.nan),
                       present=np.zeros(n, dtype=bool))
        else:
            lay = LAYOUTS[self.msgtype]
            for name, (_, cnt) in lay.floats.items():
                out[name] = np.full((n, cnt), np.nan)
            for name, _ in lay.pre:
                out[name] = np.zeros(n, dtype=np.int32)
        return out

    def extract(self, raws: Sequence[bytes]) -> dict[str, np.ndarray]:
        n = len(raws)
        out = self._empty(n)
        if n == 0:
            return out
        if self.msgtype == FLOAT64_ARRAY:
            self._extract_array(raws, out)
            return out
        if self.msgtype == TF_MESSAGE:
            self._extract_tf(raws, out)
            return out
        lay = LAYOUTS[self.msgtype]
        # the usual case: one layout for the whole batch (same length, same frame ids),
        # checked for every message with one vectorised comparison
        lens = np.fromiter(map(len, raws), dtype=np.int64, count=n)
        if (lens == lens[0]).all():
            info = self._layout(raws[0], lay)
            if info is not None:
                arr = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, int(lens[0]))
                cols = np.concatenate([np.arange(a, b) for a, b in info.key_ranges])
                same = (arr[:, cols] == arr[0, cols]).all(axis=1)
                if same.all():
                    self._fill(out, arr, np.arange(n), info, lay)
                    return out
        # mixed layouts: group the messages by layout
        groups: dict[tuple, tuple[_Info, list[int]]] = {}
        for i, raw in enumerate(raws):
            info = self._layout(raw, lay)
            if info is not None:
                groups.setdefault(info.key, (info, []))[1].append(i)
        for info, idx in groups.values():
            arr = np.frombuffer(b"".join([raws[i] for i in idx]), dtype=np.uint8).reshape(
                len(idx), info.length)
            self._fill(out, arr, np.asarray(idx, dtype=np.intp), info, lay)
        return out

    def extract_one(self, raw) -> Fields | None:
        """Read one message into :class:`~.fields.Fields`: the scalar twin of :meth:`extract`.

        The same layout table, the same bytes, so the node (raw subscriptions, one
        message at a time) and the replay (arrays) read bit-identical values. None
        for a malformed message; for a TFMessage without ``tf_child`` a Fields with
        ``t`` None and nothing else (see ``absent``).
        """
        typ = self.msgtype
        if typ == FLOAT64_ARRAY:
            vals = _f64_array_from_cdr(raw)
            need = int(self.indices.max()) + 1 if len(self.indices) else 0
            if vals is None or len(vals) < need:
                return None
            return Fields(None, arr=tuple(vals[self.indices].tolist()))
        if typ == TF_MESSAGE:
            trs = parse_tf_message(raw)
            if trs is None:
                return None
            for t, parent, child, tr, q in trs:
                if child == self.tf_child:
                    return Fields(t, tuple(tr), None, tuple(q), frame=frame_name(parent),
                                  child=frame_name(child))
            return ABSENT_FIELDS
        lay = LAYOUTS[typ]
        last = self._last
        # a stream from one publisher repeats its frame strings: the same bytes up to the
        # end of them (and the same length) is the same layout, found once
        if (last is not None and len(raw) == last[0].length and raw[:4] == last[1]
                and raw[12:last[2]] == last[3]):
            info, frame, child = last[0], last[4], last[5]
        else:
            info = self._layout(raw, lay)
            if info is None:
                return None
            names = dict(zip(lay.strings, info.names))
            frame = frame_name(names.get("frame", ""))
            child = frame_name(names.get("child", ""))
            end = info.key_ranges[-1][1] if len(info.key_ranges) > 1 else 12
            self._last = (info, bytes(raw[:4]), end, bytes(raw[12:end]), frame, child)
        e = info.endian
        sec, nsec = _STAMP[e].unpack_from(raw, 4)
        vals = {}
        for name, (fo, cnt) in lay.floats.items():
            vals[name] = struct.unpack_from(f"{e}{cnt}d", raw, info.block + 8 * fo)
        f = Fields(stamp_s(sec, nsec), vals.get("pos"), vals.get("vel"), vals.get("quat"),
                   vals.get("rate"))
        f.frame = frame
        f.child = child
        for (name, code), off in zip(lay.pre, info.pre):
            if name == "status":
                f.status = struct.unpack_from(e + code, raw, off)[0]
        return f

    def _fill(self, out: dict[str, np.ndarray], arr: np.ndarray, ii: np.ndarray,
              info: _Info, lay: _Layout) -> None:
        e = info.endian
        head = np.ascontiguousarray(arr[:, 4:12]).view(e + "u4")
        # stamp_s, vectorised: nanosec >= 1e9 is no time (NaN: rejected, reason 'stamp')
        out["t"][ii] = np.where(head[:, 1] < NSEC_PER_S,
                                head[:, 0].astype(np.int32) + head[:, 1] * 1e-9, np.nan)
        for name, (fo, cnt) in lay.floats.items():  # copy only the bytes of each field
            a = info.block + 8 * fo
            out[name][ii] = np.ascontiguousarray(arr[:, a:a + 8 * cnt]).view(e + "f8")
        for (name, code), off in zip(lay.pre, info.pre):
            size = struct.calcsize(code)
            out[name][ii] = np.ascontiguousarray(arr[:, off:off + size]).view(
                e + {"b": "i1", "B": "u1", "H": "u2", "h": "i2"}[code])[:, 0]
        for key, name in zip(lay.strings, info.names):
            out[key][ii] = self.frames.code(name)
        out["ok"][ii] = True

    def _layout(self, raw, lay: _Layout) -> _Info | None:
        """Where this message's fields are, or None if it is malformed."""
        endian = _endian(raw)
        if endian is None:
            return None
        ln = len(raw)
        o = 8  # after sec, nanosec (offsets relative to the body start, +4 in raw)
        names, ranges = [], [(0, 4)]  # the encapsulation header
        for _ in lay.strings:
            start = (o + 3) & ~3
            got = cdr_string(raw, o, endian, ln)
            if got is None:
                return None
            names.append(got[0])
            ranges.append((4 + start, 4 + got[1]))  # length word and the bytes
            o = got[1]
        pre = []
        for _, code in lay.pre:
            a = _ALIGN[code]
            o = (o + a - 1) & ~(a - 1)
            pre.append(4 + o)
            o += struct.calcsize(code)
        o = (o + 7) & ~7
        if 4 + o + 8 * lay.min_floats > ln:
            return None
        return _Info(endian, 4 + o, ln, tuple(names), tuple(pre), tuple(ranges),
                     (endian, 4 + o, ln, tuple(names)))

    def _extract_array(self, raws: Sequence[bytes], out: dict[str, np.ndarray]) -> None:
        need = int(self.indices.max()) + 1 if len(self.indices) else 0
        for i, raw in enumerate(raws):
            vals = _f64_array_from_cdr(raw)
            if vals is None or len(vals) < need:
                continue
            out["arr"][i] = vals[self.indices]
            out["ok"][i] = True

    def _extract_tf(self, raws: Sequence[bytes], out: dict[str, np.ndarray]) -> None:
        want = self.tf_child
        for i, raw in enumerate(raws):
            trs = parse_tf_message(raw)
            if trs is None:
                continue
            out["ok"][i] = True
            for t, parent, child, tr, q in trs:
                if child == want:
                    out["t"][i] = t
                    out["pos"][i] = tr
                    out["quat"][i] = q
                    out["frame"][i] = self.frames.code(parent)
                    out["child"][i] = self.frames.code(child)
                    out["present"][i] = True
                    break


@dataclass(frozen=True)
class _Info:
    endian: str
    block: int  # raw offset of the float64 block
    length: int
    names: tuple[str, ...]  # the frame strings
    pre: tuple[int, ...]  # raw offsets of the pre-block fields
    key_ranges: tuple[tuple[int, int], ...]  # bytes that must agree to share this layout
    key: tuple


Transform = tuple[float, str, str, tuple[float, float, float], tuple[float, float, float, float]]


def parse_tf_message(raw) -> list[Transform] | None:
    """Parse a tf2_msgs/TFMessage in CDR: (stamp, parent, child, translation, rotation)s.

    None if malformed.
    """
    ln = len(raw)
    if ln < 8 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    e = "<" if raw[1] == 1 else ">"
    try:
        (count,) = struct.unpack_from(e + "I", raw, 4)
        o = 4
        out = []
        for _ in range(count):
            o = (o + 3) & ~3
            sec, nsec = struct.unpack_from(e + "iI", raw, 4 + o)
            o += 8
            parent = cdr_string(raw, o, e, ln)
            if parent is None:
                return None
            child = cdr_string(raw, parent[1], e, ln)
            if child is None:
                return None
            o = (child[1] + 7) & ~7
            v = struct.unpack_from(e + "7d", raw, 4 + o)
            o += 56
            out.append((stamp_s(sec, nsec), parent[0], child[0], v[:3], v[3:]))
        return out
    except struct.error:
        return None


def _f64_array_from_cdr(raw) -> np.ndarray | None:
    """Return the ``data`` of a Float64MultiArray in CDR, or None if malformed."""
    ln = len(raw)
    e = _endian(raw)
    if e is None:
        return None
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


# -- mode and phase topics: compared as payloads, their header left out ------------------
_HEADER_TYPES = ("Header", "std_msgs/Header", "std_msgs/msg/Header")


def header_first(msgtype: str, msgdef: str = "") -> bool:
    """Whether messages of ``msgtype`` start with a ``std_msgs/Header header`` field.

    From the definition text the log carries (``msgdef``, ROS 1 or ROS 2 form)
    when there is one, else from the Jazzy type store; False for a type known to
    neither (its payload is then compared whole).
    """
    for line in msgdef.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        return len(parts) >= 2 and parts[0] in _HEADER_TYPES and parts[1] == "header"
    try:
        from rosbags.typesys import Stores, get_typestore

        fields = get_typestore(Stores.ROS2_JAZZY).fielddefs[msgtype][1]
    except (KeyError, ImportError):
        return False
    if not fields:
        return False
    name, (_kind, sub) = fields[0]
    return name == "header" and sub == "std_msgs/msg/Header"


def without_header(raw: bytes) -> bytes:
    """CDR bytes of a message with its leading std_msgs/Header cut off.

    Layout: 4 bytes of encapsulation, the stamp (8), frame_id (a uint32 length
    with its NUL, then the bytes). A message too short to hold one is returned
    whole.
    """
    raw = bytes(raw)
    if len(raw) < 16:
        return raw
    n = int.from_bytes(raw[12:16], "little" if raw[1] == 1 else "big")
    return raw[16 + n:] if 16 + n <= len(raw) else raw
