"""What the replay asks of a log, whatever its format: the :class:`LogSource` protocol.

rosbags' ``rosbag2/reader.py`` is the model: the consumers (the replay, the probe,
calibrate, ``--list``) see one protocol, each format is a backend behind it, and
none of them asks which format it holds. The two backends:

* :class:`~.bags.BagSource` (rosbag2 sqlite3 and mcap, split mcap, ROS 1): a
  stream of messages read by topic (:mod:`.bagread` holds its side of the protocol);
* :class:`~.ulog.UlogSource` (PX4 ULog): topics as arrays, read whole.

A source knows nothing of the monitor that reads it: it yields what it stores,
in arrival order and sorted by role (:class:`RawChunk`: CDR bytes or a ULog's
columns, with receive times and arrival numbers), and the one adapter stage
(:mod:`.extract`) turns that into the pipeline's field arrays (:class:`Chunk`)
by the monitor's configuration. Which topics play which role is decided before
(:mod:`.resolve`), from the source's topic table.

Also here, what the stages share: those records, the storage error
:class:`BagReadError`, and the rule that finds a topic by name (:func:`match_topic`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ...core.conversion import FieldArrays, TfArrays
from ...errors import InputError, short

CHUNK = 1 << 16  # messages per vectorised chunk
TF_TOPICS = {"/tf": False, "/tf_static": True}


class BagReadError(InputError):
    """Reading failed part-way (a truncated or corrupted storage, a CRC failure)."""


@dataclass(frozen=True)
class Plan:
    """What a replay reads: the two topics, their types, the transform topics.

    ``notes``: what choosing them found worth saying (the pairing chosen when no
    topic was named).
    """

    state_topic: str
    reference_topic: str
    tf_topics: tuple[str, ...] = ()
    phase_topic: str = ""
    notes: tuple[str, ...] = ()


@dataclass
class RawMessages:
    """One role's messages as stored: CDR bytes, receive times (ns), arrival numbers."""

    raws: list
    recv_ns: list
    seq: np.ndarray

    def __len__(self) -> int:
        return len(self.raws)


@dataclass
class UlogColumns:
    """One role's rows of a ULog topic.

    Its columns, the rows taken (in stamp order), their arrival numbers and stamps (s).
    """

    topic: str
    data: dict
    rows: np.ndarray
    seq: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)

    def take(self, idx: np.ndarray) -> UlogColumns:
        return UlogColumns(self.topic, self.data, self.rows[idx], self.seq[idx], self.t[idx])


#: what a source yields of one role
RawRole = RawMessages | UlogColumns


@dataclass
class RawTf:
    """The TFMessages of a stretch, as stored: CDR bytes, arrival numbers, static or not."""

    raws: list = field(default_factory=list)
    seq: list = field(default_factory=list)
    static: list = field(default_factory=list)


@dataclass
class RawChunk:
    """One chunk of a log as stored, sorted by role (see the module docstring)."""

    state: RawRole
    reference: RawRole
    tf: RawTf | None
    n_read: int
    state_recv_ns: np.ndarray
    phase: list = field(default_factory=list)  # (arrival number, payload) of phase messages


@dataclass
class Chunk:
    """One chunk of a log: both roles' fields, the transforms, how many messages."""

    state: FieldArrays
    reference: FieldArrays
    tf: TfArrays | None
    n_read: int
    state_recv_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    phase: list = field(default_factory=list)  # (arrival number, payload) of phase messages


#: a row of ``--list``: topic, type, count, rate (Hz), header stamps, frame ids, use
ListRow = tuple[str, str, int, float, str, str, str]


@runtime_checkable
class LogSource(Protocol):
    """An opened log, as the replay uses it (a context manager).

    ``kind`` names the format for a person ('rosbag2', 'rosbag1', 'ulog', ...);
    ``topics`` is its topic table (name -> what the format knows of it), which
    :mod:`.resolve` reads; ``notes`` collects what opening it found worth saying;
    ``damaged`` says why only a prefix could be read ('' if whole).
    ``start_ns``/``end_ns`` bound the receive times (0 and 0 for a log read whole:
    no stretch of it is read apart). ``receive_lags``: whether receive times are a
    recorder's own clock, so that receive minus header stamp measures a topic's lag.
    """

    path: Path
    kind: str
    notes: list[str]
    damaged: str
    start_ns: int
    end_ns: int
    receive_lags: bool

    def __enter__(self) -> LogSource: ...

    def __exit__(self, *exc: object) -> None: ...

    @property
    def topics(self) -> dict: ...

    def chunks(self, plan: Plan, chunk: int = CHUNK) -> Iterator[RawChunk]:
        """Yield the plan's topics as raw chunks in arrival order.

        Raises:
            BagReadError: the storage is damaged part-way (the chunks before it
                were yielded).
        """
        ...

    def stretch(self, plan: Plan, start_ns: int | None, limit: int) -> dict[str, RawRole]:
        """Return both roles' messages over a stretch of the log, as stored.

        The head (``start_ns`` None: at least ``limit`` of each, if there are), or
        from ``start_ns`` to the end.
        """
        ...

    def tf_start(self, plan: Plan) -> RawTf:
        """Return the transforms known before the replay (/tf_static, the start of /tf)."""
        ...

    def claimed_on(self, topics: Sequence[str]) -> int:
        """Return how many messages the log claims on ``topics`` (each counted once)."""
        ...

    def rows(self) -> list[ListRow]:
        """Return the ``--list`` rows, one per topic, in name order."""
        ...


def match_topic(topics: dict, name: str, role: str, where: str = "bag") -> str:
    """Return the topic of ``topics`` that ``name`` means for ``role``.

    An exact name, else a relative one in any namespace (``state`` matches
    ``/robot/state``) when exactly one topic ends so.

    Raises:
        InputError: none or several match (one line, the log's topics listed).
    """
    if name in topics:
        return name
    if not name.startswith("/"):
        if "/" + name in topics:
            return "/" + name
        cands = sorted(t for t in topics if t.endswith("/" + name))
        if len(cands) > 1:
            raise InputError(f"{role} topic '{short(name)}' matches several topics: "
                             f"{', '.join(cands)}; give the full name")
        if cands:
            return cands[0]
    if not topics:
        raise InputError(f"the {where} holds no topics at all (empty?): nothing to replay")
    raise InputError(f"{role} topic '{short(name)}' is not in the {where}; topics: "
                     f"{topic_listing(topics, 110)}")


def has_topic(topics: dict, name: str) -> bool:
    """Whether ``name`` means one topic of ``topics`` (:func:`match_topic`)."""
    try:
        match_topic(topics, name, "")
    except InputError:
        return False
    return True


def topic_listing(topics: dict, limit: int) -> str:
    """Topics and types in at most ``limit`` characters; the rest counted (``--list``)."""
    parts = [f"{t} [{type_text(v)}]" for t, v in sorted(topics.items())]
    out: list[str] = []
    for k, part in enumerate(parts):
        rest = len(parts) - k
        if len(", ".join([*out, part])) > limit and rest:
            return ", ".join(out) + f", ... {rest} more (--list)"
        out.append(part)
    return ", ".join(out)


#: the type --list and the refusals name for a ULog topic
ULOG_TYPE = "px4/ulog"


def type_text(info) -> str:
    """Return the type of a topic as the refusals and ``--list`` name it."""
    if not hasattr(info, "msgtype"):  # a ULog topic: its message count
        return ULOG_TYPE
    fmt = info.serialization
    return info.msgtype if fmt in ("cdr", "ros1") else f"{info.msgtype}, serialized {fmt}"


__all__ = ["CHUNK", "TF_TOPICS", "BagReadError", "Chunk", "ListRow", "LogSource", "Plan",
           "RawChunk", "RawMessages", "RawRole", "RawTf", "UlogColumns", "has_topic",
           "match_topic", "topic_listing", "type_text"]
