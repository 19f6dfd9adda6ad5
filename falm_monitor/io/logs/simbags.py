"""Writing ROS 2 bags of nav_msgs/Odometry (simulator, tests, benchmarks).

Messages are serialised to CDR here with ``struct`` (a test checks every byte
against ``rosbags``' own deserialiser): a million messages take seconds, not
minutes. Bags are written with ``rosbags.rosbag2.Writer`` (mcap or sqlite3).
"""

from __future__ import annotations

import shutil
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ODOMETRY = "nav_msgs/msg/Odometry"
STRING = "std_msgs/msg/String"


def _cdr_string(s: str, offset: int) -> tuple[bytes, int]:
    """CDR string at body offset ``offset`` (4-aligned): length, bytes, NUL."""
    pad = (-offset) % 4
    raw = s.encode() + b"\x00"
    return b"\x00" * pad + struct.pack("<I", len(raw)) + raw, offset + pad + 4 + len(raw)


class OdometryEncoder:
    """CDR (little-endian) encoder of nav_msgs/Odometry with fixed frame ids."""

    def __init__(self, frame_id: str = "map", child_frame_id: str = "base_link") -> None:
        a, o = _cdr_string(frame_id, 8)
        b, o = _cdr_string(child_frame_id, o)
        pad = (-o) % 8
        self._strings = a + b + b"\x00" * pad
        self._zero36 = bytes(8 * 36)
        self._pack = struct.Struct("<7d").pack
        self._pack6 = struct.Struct("<6d").pack
        self._stamp = struct.Struct("<iI").pack

    def encode(self, t: float, pos, quat, vel, rate) -> bytes:
        """Encode one message.

        Stamp ``t`` (s), position, quaternion (x, y, z, w), linear and angular
        velocity; covariances zero.
        """
        sec = int(np.floor(t))
        nsec = int(round((t - sec) * 1e9))
        if nsec >= 1_000_000_000:
            sec, nsec = sec + 1, nsec - 1_000_000_000
        return b"".join((
            b"\x00\x01\x00\x00", self._stamp(sec, nsec), self._strings,
            self._pack(*pos, *quat), self._zero36, self._pack6(*vel, *rate), self._zero36,
        ))


@dataclass
class OdometrySeries:
    """Arrays for a series of Odometry messages: t (N,), pos/vel/rate (N, 3), quat (N, 4)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray | None = None
    rate: np.ndarray | None = None

    def rows(self):
        n = len(self.t)
        quat = self.quat if self.quat is not None else np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        rate = self.rate if self.rate is not None else np.zeros((n, 3))
        return zip(self.t.tolist(), self.pos.tolist(), quat.tolist(), self.vel.tolist(),
                   rate.tolist())


def encode_string(text: str) -> bytes:
    """CDR (little-endian) std_msgs/String."""
    return b"\x00\x01\x00\x00" + _cdr_string(text, 0)[0]


def write_odometry_bag(path: Path, topics: dict[str, OdometrySeries], *,
                       storage: str = "mcap", receive_delay_s: float = 0.0,
                       frame_id: str = "moon", child_frame_id: str = "lander",
                       overwrite: bool = True,
                       strings: dict[str, list[tuple[float, str]]] | None = None) -> Path:
    """Write Odometry series to a rosbag2 folder, messages in receive-time order.

    ``topics`` maps topic names to series; each message's bag (receive) time is
    its header stamp plus ``receive_delay_s``. ``strings`` maps topic names to
    ``(time [s], text)`` std_msgs/String messages (a mode or phase topic), written
    at their time plus ``receive_delay_s``.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(path)
        shutil.rmtree(path)
    ts = get_typestore(Stores.ROS2_JAZZY)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(path, version=9, storage_plugin=plugin)
    writer.open()
    enc = OdometryEncoder(frame_id, child_frame_id)
    strings = strings or {}
    conns = {name: writer.add_connection(name, ODOMETRY, typestore=ts) for name in topics}
    conns.update({name: writer.add_connection(name, STRING, typestore=ts) for name in strings})
    # merge by receive time (stable: topic order breaks ties)
    times = [np.asarray(s.t, dtype=float) for s in topics.values()]
    times += [np.array([t for t, _ in msgs], dtype=float) for msgs in strings.values()]
    stamps = [np.round((t + receive_delay_s) * 1e9).astype(np.int64) for t in times]
    allns = np.concatenate(stamps)
    which = np.concatenate([np.full(len(ns), k) for k, ns in enumerate(stamps)])
    idx = np.concatenate([np.arange(len(ns)) for ns in stamps])
    order = np.lexsort((which, allns))
    encoded = [[enc.encode(*row) for row in s.rows()] for s in topics.values()]
    encoded += [[encode_string(text) for _, text in msgs] for msgs in strings.values()]
    names = list(topics) + list(strings)
    for o in order.tolist():
        k = int(which[o])
        writer.write(conns[names[k]], int(allns[o]), encoded[k][int(idx[o])])
    writer.close()
    return path
