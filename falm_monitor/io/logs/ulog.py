"""PX4 flight logs (ULog) as the monitor's input, read with pyulog.

PX4 logs uORB topics, not ROS messages. The pairs the monitor compares, all in
PX4's local NED frame (position, velocity) or as the body FRD attitude in it:

* position / velocity: state ``vehicle_local_position`` (x, y, z, vx, vy, vz)
  against reference ``vehicle_local_position_setpoint`` (the same fields);
* attitude: state ``vehicle_attitude`` (q) against ``vehicle_attitude_setpoint``
  (q_d); PX4 orders quaternions (w, x, y, z), ROS (x, y, z, w): converted;
* angular_rate: state ``vehicle_angular_velocity`` (xyz) against
  ``vehicle_rates_setpoint`` (roll, pitch, yaw), both body FRD.

Position/velocity and attitude come from different topics at different rates,
so one replay compares one group; ``--state-topic``/``--reference-topic`` pick
other topics with the same fields. Stamps are the log's ``timestamp`` (us since
boot). Setpoints are NaN on uncontrolled axes and before take-off: those
messages are rejected by the conversion rule (never extrapolated over). A
reference and a state at the same stamp are ordered reference first. Only the
first instance (multi_id 0) of a topic is read.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError
from .formats import one_line
from .source import CHUNK, ULOG_TYPE, ListRow, Plan, RawChunk, RawTf, UlogColumns

LOCAL_FRAME = "px4_local_ned"

# group -> (state topic, reference topic, {field: (state columns, reference columns)})
PAIRS = {
    "kinematics": ("vehicle_local_position", "vehicle_local_position_setpoint",
                   {"pos": (("x", "y", "z"), ("x", "y", "z")),
                    "vel": (("vx", "vy", "vz"), ("vx", "vy", "vz"))}),
    "attitude": ("vehicle_attitude", "vehicle_attitude_setpoint",
                 {"quat": (("q[1]", "q[2]", "q[3]", "q[0]"),
                           ("q_d[1]", "q_d[2]", "q_d[3]", "q_d[0]"))}),
    "rates": ("vehicle_angular_velocity", "vehicle_rates_setpoint",
              {"rate": (("xyz[0]", "xyz[1]", "xyz[2]"), ("roll", "pitch", "yaw"))}),
}
_GROUP = {"position": "kinematics", "velocity": "kinematics", "attitude": "attitude",
          "angular_rate": "rates"}


def _pyulog():
    try:
        from pyulog import ULog
    except ImportError:
        raise InputError("reading PX4 ULog files needs pyulog: pip install 'falm_monitor[ulog]' "
                         "(or pip install pyulog)") from None
    return ULog


class _Reads:
    """A file whose reads are watched, to tell whether a ULog message was cut short.

    pyulog stops quietly at a message cut short (the file was truncated: a
    logger killed, a copy cut off) and reports nothing. Its data loop reads a
    3-byte header, then the message's payload; a file that ends cleanly ends
    at a header read that gets nothing. Any other short read there is a cut.
    """

    def __init__(self, fh) -> None:
        self._fh = fh
        self.cut_at: int | None = None  # the offset of the message cut short
        self._after_header = False

    def read(self, n: int = -1) -> bytes:
        pos = self._fh.tell()
        data = self._fh.read(n)
        if n == 3 and not self._after_header:
            if 0 < len(data) < 3:
                self.cut_at = pos
            self._after_header = len(data) == 3
        else:
            if self._after_header and 0 <= len(data) < n:
                self.cut_at = pos - 3
            self._after_header = False
        return data

    def __getattr__(self, name: str):
        return getattr(self._fh, name)


def _reader():
    """Return a ULog class (pyulog) that says where a file is cut short (``cut_at``)."""
    ULog = _pyulog()

    class WatchedULog(ULog):
        cut_at: int | None = None

        def _read_file_data(self, *args, **kwargs):
            fh = self._file_handle
            self._file_handle = watched = _Reads(fh)
            try:
                return super()._read_file_data(*args, **kwargs)
            finally:
                self._file_handle = fh
                if watched.cut_at is not None and self.cut_at is None:
                    self.cut_at = watched.cut_at

    return WatchedULog


@dataclass
class UlogSource:
    """An opened ULog file: its topics (first instances) and whether it is damaged."""

    path: Path
    data: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    kind: str = "ulog"
    notes: list[str] = field(default_factory=list)
    damaged: str = ""
    instances: dict[str, int] = field(default_factory=dict)  # topics logged several times

    # read whole: no stretch of receive times to read apart, no recorder's clock
    start_ns: int = 0
    end_ns: int = 0
    receive_lags = False

    @property
    def topics(self) -> dict[str, int]:
        return {name: len(d["timestamp"]) for name, d in self.data.items()}

    def __enter__(self) -> UlogSource:
        return self

    def __exit__(self, *exc) -> None:
        self.data = {}

    # -- the LogSource protocol ---------------------------------------------------------
    def chunks(self, plan: Plan, chunk: int = CHUNK) -> Iterator[RawChunk]:
        st, rf = self._arrival(plan)
        total = len(st) + len(rf)
        for a in range(0, max(total, 1), chunk):
            b = a + chunk
            parts = [c.take(np.flatnonzero((c.seq >= a) & (c.seq < b))) for c in (st, rf)]
            yield RawChunk(parts[0], parts[1], None, len(parts[0]) + len(parts[1]),
                           np.round(parts[0].t * 1e9).astype(np.int64))

    def stretch(self, plan: Plan, start_ns: int | None, limit: int
                ) -> dict[str, UlogColumns]:
        """Return the whole topics (a ULog is read whole)."""
        st, rf = self._arrival(plan)
        return {"state": st, "reference": rf}

    def tf_start(self, plan: Plan) -> RawTf:
        return RawTf()  # one local frame: no TF

    def _arrival(self, plan: Plan) -> tuple[UlogColumns, UlogColumns]:
        """Return the two topics' rows in arrival order.

        By stamp, a reference before a state at the same stamp.

        Raises:
            InputError: a topic absent from the log.
        """
        out = []
        for role, topic in (("state", plan.state_topic), ("reference", plan.reference_topic)):
            d = self.data.get(topic)
            if d is None:
                have = ", ".join(sorted(self.data)) or "none"
                raise InputError(f"{role} topic '{topic}' is not in the ULog; topics: {have}")
            t = np.asarray(d["timestamp"], dtype=np.float64) * 1e-6
            order = np.argsort(t, kind="stable")  # log order is stamp order; make sure
            out.append(UlogColumns(topic, d, order, np.zeros(len(t), np.int64), t[order]))
        st, rf = out
        stamps = np.concatenate([rf.t, st.t])
        role = np.concatenate([np.zeros(len(rf.t), np.int8), np.ones(len(st.t), np.int8)])
        order = np.lexsort((role, stamps))
        seq = np.empty(len(order), np.int64)
        seq[order] = np.arange(len(order))
        rf.seq, st.seq = seq[:len(rf.t)], seq[len(rf.t):]
        return st, rf

    def claimed_on(self, topics: Sequence[str]) -> int:
        have = self.topics
        return sum(have.get(t, 0) for t in dict.fromkeys(topics))

    def rows(self) -> list[ListRow]:
        rows = []
        for name, d in sorted(self.data.items()):
            t = np.asarray(d["timestamp"], float) * 1e-6
            t = t[t > 0]  # a timestamp of 0: not set (before the clock started)
            rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
            n = self.instances.get(name, 1)
            use = roles_of(name)
            rows.append((name, ULOG_TYPE + (f" (instance 0 of {n})" if n > 1 else ""), len(t),
                         rate, f"{t[0]:.3f}..{t[-1]:.3f}" if len(t) else "-",
                         LOCAL_FRAME if use else "-", use))
        return rows


def open_ulog(path: Path) -> UlogSource:
    """Read a ULog file.

    Raises:
        InputError: pyulog missing, or the file is not a readable ULog.
    """
    ULog = _reader()
    try:
        log = ULog(str(path))
    except Exception as err:  # pyulog raises several types on a bad file
        raise InputError(f"{path}: not a readable ULog file ({one_line(err, 100)})") from None
    src = UlogSource(Path(path))
    for d in log.data_list:
        if "timestamp" not in d.data:
            continue
        if d.multi_id == 0:
            src.data[d.name] = d.data
        else:  # read: instance 0 only; said in --list
            src.instances[d.name] = max(src.instances.get(d.name, 1), d.multi_id + 1)
    if log.cut_at is not None:
        size = Path(path).stat().st_size
        src.damaged = (f"the file ends inside a message at byte {log.cut_at} of {size} "
                       "(truncated); results cover the messages before it")
    elif getattr(log, "file_corruption", False):
        src.damaged = "pyulog found corrupted data in the file; results cover what it could read"
    return src


def roles_of(topic: str) -> str:
    """Return what a ULog topic can be compared as (state or reference of a group), or ''."""
    out = [f"{role} ({group})" for group, (st, rf, _) in PAIRS.items()
           for role, name in (("state", st), ("reference", rf)) if name == topic]
    return ", ".join(out)


def group_of(components: list[str]) -> str:
    """Return the one topic group the components belong to.

    Raises:
        InputError: components from several groups (different topics and rates).
    """
    groups = {_GROUP.get(c) for c in components}
    if None in groups:
        raise InputError(f"a ULog has no topic for components {components}: use position, "
                         "velocity, attitude or angular_rate")
    if len(groups) > 1:
        raise InputError("in a ULog, position/velocity, attitude and angular_rate are logged by "
                         "different topics at different rates: compare one group per replay "
                         f"(components {components})")
    return groups.pop()
