"""The replay's output bag: the node's output topics as an mcap rosbag2 (``--write-bag``)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ...errors import OutputError
from ...interfaces import OUTPUT_TOPICS, SCALAR_TOPICS
from .outputs import CSV_COLUMNS, os_problem


def _float64_cdr(v: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", v)


def _bool_cdr(v: bool) -> bytes:
    return b"\x00\x01\x00\x00" + (b"\x01" if v else b"\x00") + b"\x00\x00\x00"


def _uint8_cdr(v: int) -> bytes:
    return b"\x00\x01\x00\x00" + bytes([int(v) & 0xFF]) + b"\x00\x00\x00"


class OutputBag:
    """An mcap bag of the node's output topics (Foxglove, PlotJuggler, ros2 bag play).

    Written into a fresh folder of the run (it never deletes anything); a
    context manager.
    """

    def __init__(self, path: Path, namespace: str = "/falm") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
        self.namespace = namespace
        self._open = False
        self._published: tuple[bool, int] | None = None  # (alarm, level) last written

    def __enter__(self) -> OutputBag:
        self.writer.open()
        self._open = True
        self.conns = {name: self.writer.add_connection(f"{self.namespace}/{name}", typ,
                                                       typestore=self.ts)
                      for name, typ in OUTPUT_TOPICS.items()}
        M = self.ts.types["std_msgs/msg/Float64MultiArray"]
        L = self.ts.types["std_msgs/msg/MultiArrayLayout"]
        D = self.ts.types["std_msgs/msg/MultiArrayDimension"]
        self._array = M
        self._layout = L(dim=[D(label=n, size=1, stride=1) for n in CSV_COLUMNS],
                         data_offset=0)
        return self

    def write(self, stamps_ns: np.ndarray, res) -> None:
        """Write the samples as the node publishes them (``ros.node``).

        falm/indicators and log_norm every sample, the other scalars only while the
        window is valid (never NaN), falm/alarm and falm/level when they change.
        """
        M = self._array
        cols = {n: res[n] for n in CSV_COLUMNS}
        w = self.writer.write
        valid = np.asarray(cols["valid"], dtype=bool)
        for i, ts in enumerate(stamps_ns.tolist()):
            for name in SCALAR_TOPICS:
                if name == "log_norm" or valid[i]:
                    w(self.conns[name], ts, _float64_cdr(float(cols[name][i])))
            now = (bool(cols["alarm"][i]), int(cols["level"][i]))
            if self._published is None or now[0] != self._published[0]:
                w(self.conns["alarm"], ts, _bool_cdr(now[0]))
            if self._published is None or now[1] != self._published[1]:
                w(self.conns["level"], ts, _uint8_cdr(now[1]))
            self._published = now
            data = np.array([float(cols[n][i]) for n in CSV_COLUMNS])
            raw = self.ts.serialize_cdr(M(layout=self._layout, data=data), M.__msgtype__)
            w(self.conns["indicators"], ts, bytes(raw))

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._open:
            self._open = False
            try:
                self.writer.close()
            except OSError as err:
                if exc_type is None:
                    raise OutputError(f"cannot write the output bag: {os_problem(err)}") \
                        from None
