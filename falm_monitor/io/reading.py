"""From an opened log to the pipeline's arrays: topics, chunks, a look before replaying.

* :func:`resolve` finds the state and reference topics (relative names match
  any namespace), takes their types from the log unless the configuration sets
  them, and refuses what cannot be compared, with the log's topics listed.
* :func:`read_chunks` yields the log in chunks of :class:`Chunk` (field arrays
  of both roles and the /tf transforms, in arrival order), reading the needed
  fields straight from the CDR bytes.
* :func:`probe` reads the first and last messages of both topics (and the
  transforms known at the start) for the checks that must come before a
  replay: do the stamps overlap, are the frames related.
* :func:`list_topics` is ``falm replay LOG --list``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from ..adapters import CdrExtractor, FrameTable, parse_tf_message
from ..adapters.cdr import _LAYOUTS, _string
from ..adapters.fields import TF_MESSAGE
from ..config import ConfigError, MonitorConfig
from ..core.conversion import FieldArrays
from ..core.pipeline_batch import TfArrays
from ..errors import InputError, short
from ..interfaces import TYPES
from . import pairing
from .bags import BagReadError, BagSource
from .ulog import LOCAL_FRAME, ULOG_TYPE, UlogSource, roles_of, ulog_arrays, ulog_topics

CHUNK = 1 << 16  # messages per vectorised chunk
TF_TOPICS = {"/tf": False, "/tf_static": True}


@dataclass(frozen=True)
class Plan:
    """What a replay reads: the two topics, their types, the transform topics."""

    state_topic: str
    reference_topic: str
    tf_topics: tuple[str, ...] = ()
    phase_topic: str = ""


@dataclass
class Chunk:
    """One chunk of a log: both roles' fields, the transforms, how many messages."""

    state: FieldArrays
    reference: FieldArrays
    tf: TfArrays | None
    n_read: int
    state_recv_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    phase: list = field(default_factory=list)  # (arrival number, payload) of phase messages


def _match(topics: dict, name: str, role: str, where: str = "bag") -> str:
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
                     f"{_listing(topics, 110)}")


def _listing(topics: dict, limit: int) -> str:
    """Topics and types in at most ``limit`` characters; the rest counted (``--list``)."""
    parts = [f"{t} [{_type_of(v)}]" for t, v in sorted(topics.items())]
    out: list[str] = []
    for k, part in enumerate(parts):
        rest = len(parts) - k
        if len(", ".join([*out, part])) > limit and rest:
            return ", ".join(out) + f", ... {rest} more (--list)"
        out.append(part)
    return ", ".join(out)


def _type_of(info) -> str:
    if not hasattr(info, "msgtype"):
        return ULOG_TYPE
    fmt = info.serialization
    return info.msgtype if fmt in ("cdr", "ros1") else f"{info.msgtype}, serialized {fmt}"


def resolve(src: BagSource | UlogSource, config: MonitorConfig, explicit: set[str]
            ) -> tuple[MonitorConfig, Plan]:
    """Resolve the topics and types of a replay; return the configuration to use.

    ``explicit`` names the parameters the user set (file or command line): a type
    set there must match the log; otherwise the log's type is used.

    Raises:
        InputError: a topic absent (the log's topics listed), the same topic twice,
            an unsupported type (the supported ones listed), a serialization that
            is not CDR, a topic with no messages.
    """
    if isinstance(src, UlogSource):
        if config.phase_topic:
            raise InputError(f"phase_topic '{config.phase_topic}' is set, but a ULog log has "
                             "no ROS topics to take guidance phases from; leave phase_topic "
                             "empty for ULog logs")
        st, rf = ulog_topics(config, explicit)
        st, rf = (_match(src.data, st, "state", "ULog"),
                  _match(src.data, rf, "reference", "ULog"))
        if st == rf:
            raise InputError(f"state and reference are the same ULog topic '{st}'")
        # a ULog topic reads like an Odometry whose velocity is in the pose frame (NED)
        config = config.with_values(state_type="nav_msgs/msg/Odometry",
                                    reference_type="nav_msgs/msg/Odometry",
                                    twist_frame="header")
        return config, Plan(st, rf)
    topics = src.topics
    config = _pair_when_unnamed(src, config, explicit)
    names = {}
    values = {}
    for role in ("state", "reference"):
        name = _match(topics, getattr(config, f"{role}_topic"), role)
        info = topics[name]
        key = f"{role}_type"
        if key in explicit and info.msgtype != getattr(config, key):
            raise InputError(f"{role} topic '{name}' has type {info.msgtype}, but the "
                             f"configuration expects {getattr(config, key)} (set {key}, or "
                             f"--{role}-type)")
        if info.serialization not in ("cdr", "ros1"):
            raise InputError(f"{role} topic '{name}' has serialization format "
                             f"'{info.serialization}'; only cdr (and ROS 1 bags) are supported")
        if info.msgtype not in TYPES:
            raise InputError(f"{role} topic '{name}' has type {info.msgtype}, which the "
                             "monitor cannot read (the supported types: falm replay --help; "
                             "which topics can be used: --list)")
        if not info.count:
            claimed = src.claimed.get(name, 0)
            if claimed:
                raise InputError(f"{src.path}: metadata claims {claimed} messages on {role} "
                                 f"topic '{name}', but none could be read (truncated or "
                                 "corrupted?)")
            raise InputError(f"{role} topic '{name}' has no messages in the log")
        names[role] = name
        values[key] = info.msgtype
    if names["state"] == names["reference"] and not _two_children(config, values):
        raise InputError(f"state and reference are the same topic '{names['state']}': dX would "
                         "be zero; give two topics (--list shows them)" + (
                             ", or two child frames (--state-tf-child, --reference-tf-child)"
                             if values["state_type"] == TF_MESSAGE else ""))
    try:
        config = config.with_values(**values)
    except ConfigError as err:
        raise InputError(f"the log's types do not fit the configuration: {err}") from None
    tf = tuple(t for t in TF_TOPICS if t in topics and topics[t].msgtype ==
               "tf2_msgs/msg/TFMessage" and t not in names.values())
    phase = _match(topics, config.phase_topic, "phase") if config.phase_topic else ""
    return config, Plan(names["state"], names["reference"], tf, phase)


def _two_children(config: MonitorConfig, values: dict) -> bool:
    """One TF topic compared with itself: fine when the two roles read two child frames."""
    return (values["state_type"] == TF_MESSAGE and config.state_tf_child != ""
            and config.reference_tf_child not in ("", config.state_tf_child))


def _pair_when_unnamed(src: BagSource, config: MonitorConfig, explicit: set[str]
                       ) -> MonitorConfig:
    """No topic given and none by the default names: the pairing rule (:mod:`.pairing`)."""
    topics = src.topics
    if {"state_topic", "reference_topic"} & set(explicit) or any(
            _has(topics, getattr(config, f"{r}_topic")) for r in ("state", "reference")):
        return config
    chosen = pairing.choose(topics)
    if chosen is None:
        ranked = pairing.pairings(topics)
        if not ranked:
            return config  # no pair of readable types: the usual refusal names the topics
        _, s, r = ranked[0]
        raise InputError(f"no topics given, and several pairings are possible; e.g. "
                         f"--state-topic {s} --reference-topic {r} (--list shows all)")
    s, r = chosen
    values = {"state_topic": s, "reference_topic": r}
    if "components" not in explicit:
        values["components"] = pairing.shared_components(topics[s].msgtype, topics[r].msgtype)
        if "weights" in explicit and len(config.weights) != 1:
            values.pop("components")
    comps = ",".join(values.get("components", config.components))
    src.notes.append(f"no topics given: comparing {s} (state) with {r} (reference), the "
                     f"likely pairing; components {comps}")
    try:
        return config.with_values(**values)
    except ConfigError as err:
        raise InputError(f"the likely pairing {s} / {r} does not fit the configuration: {err}"
                         ) from None


def _has(topics: dict, name: str) -> bool:
    try:
        _match(topics, name, "")
    except InputError:
        return False
    return True


# -- reading in chunks --------------------------------------------------------------
def _arrays(ext: CdrExtractor, raws: list, recv: list, seq: np.ndarray) -> FieldArrays:
    return FieldArrays.from_extract(ext.extract(raws), seq, recv)


def _tf_arrays(raws: list, seqs: np.ndarray, static: list[bool]) -> TfArrays:
    rows_seq, t, par, chi, tr, q, st = [], [], [], [], [], [], []
    for raw, s, is_static in zip(raws, seqs.tolist(), static):
        for stamp, parent, child, trans, rot in parse_tf_message(raw) or ():
            rows_seq.append(s)
            t.append(stamp)
            par.append(parent.lstrip("/"))
            chi.append(child.lstrip("/"))
            tr.append(trans)
            q.append(rot)
            st.append(is_static)
    if not rows_seq:
        return TfArrays.empty()
    return TfArrays(np.array(rows_seq, np.int64), np.array(t), par, chi, np.array(tr),
                    np.array(q), np.array(st, bool))


def extractors(config: MonitorConfig, indices, frames: FrameTable
               ) -> tuple[CdrExtractor, CdrExtractor]:
    return (CdrExtractor(config.state_type, indices, config.state_tf_child, frames),
            CdrExtractor(config.reference_type, indices, config.reference_tf_child, frames))


def read_chunks(src: BagSource | UlogSource, config: MonitorConfig, plan: Plan,
                frames: FrameTable, indices=(), chunk: int = CHUNK) -> Iterator[Chunk]:
    """Yield the log as :class:`Chunk` s in arrival order (see the module docstring).

    Raises:
        BagReadError: the storage is damaged part-way (the chunks before it were
            yielded).
    """
    if isinstance(src, UlogSource):
        yield from _ulog_chunks(src, config, plan, frames, chunk)
        return
    st_ext, rf_ext = extractors(config, indices, frames)
    # one TF topic for both (two child frames): each message is read for both roles
    shared = plan.state_topic == plan.reference_topic
    role_of = {plan.reference_topic: 1, plan.state_topic: 5 if shared else 0}
    for t in plan.tf_topics:
        role_of[t] = 3 if TF_TOPICS[t] else 2
    if plan.phase_topic:
        role_of[plan.phase_topic] = 4
    # the roles by connection identity (the storages yield their own connection objects)
    by_id = {id(c): role_of[name] for name in role_of for c in src.topics[name].connections}
    sc = src.topics[plan.state_topic].connections
    s_conn = sc[0] if len(sc) == 1 and not shared else None
    it = src.messages(list(role_of))
    read = 0  # messages read
    k = 0  # arrival positions: a shared message takes two, its reference part first
    damage = None
    while damage is None:
        # the per-message loop is the replay's floor: keep it to appends
        s_raw, s_recv, s_seq, r_raw, r_recv, r_seq, t_raw, t_seq, t_static = (
            [], [], [], [], [], [], [], [], [])
        phase: list = []
        try:
            for conn, ts, raw in islice(it, chunk):
                role = 0 if conn is s_conn else by_id[id(conn)]
                if role == 0:
                    s_raw.append(raw)
                    s_recv.append(ts)
                    s_seq.append(k)
                elif role == 1:
                    r_raw.append(raw)
                    r_recv.append(ts)
                    r_seq.append(k)
                elif role == 5:
                    r_raw.append(raw)
                    r_recv.append(ts)
                    r_seq.append(k)
                    k += 1
                    s_raw.append(raw)
                    s_recv.append(ts)
                    s_seq.append(k)
                elif role == 4:
                    phase.append((k, bytes(raw)))
                else:
                    t_raw.append(raw)
                    t_seq.append(k)
                    t_static.append(role == 3)
                k += 1
        except BagReadError as err:  # keep what came before the damage
            damage = err
        n = len(r_raw) + len(t_raw) + len(phase) + (0 if shared else len(s_raw))
        if damage is not None:
            damage = BagReadError(f"{damage} after {read + n} messages of the replayed topics")
        if n:
            read += n
            tf = _tf_arrays(t_raw, np.asarray(t_seq, np.int64), t_static) if t_raw else None
            yield Chunk(_arrays(st_ext, s_raw, s_recv, np.asarray(s_seq, np.int64)),
                        _arrays(rf_ext, r_raw, r_recv, np.asarray(r_seq, np.int64)), tf, n,
                        np.asarray(s_recv, np.int64), phase)
        if damage is None and n < chunk:
            return
    raise damage


#: messages a :class:`ChunkTape` keeps for its second pass (about 160 bytes each)
KEEP_MESSAGES = 1_000_000


class ChunkTape:
    """A log read once for two passes: an alignment fit, then the replay.

    :meth:`first` yields the chunks and keeps them; :meth:`second` yields the kept
    chunks, then reads on from where the first pass stopped (a fit over the first
    ``align_s`` seconds stops early). Past :data:`KEEP_MESSAGES` the kept chunks
    are dropped and the second pass reads the log again, so memory stays bounded.
    A damaged storage met in the first pass ends it there; the second pass raises
    the same :class:`~.bags.BagReadError` after the chunks before the damage.
    """

    def __init__(self, src: BagSource | UlogSource, config: MonitorConfig, plan: Plan,
                 frames: FrameTable, indices=(), keep: int | None = None) -> None:
        self._args = (src, config, plan, frames, indices)
        self._it = read_chunks(*self._args)
        self._kept: list[Chunk] | None = []
        self._held = 0
        self._keep = KEEP_MESSAGES if keep is None else keep
        self._error: BagReadError | None = None
        self.rereads = 0  # whether the second pass had to read the log again (0 or 1)

    def first(self) -> Iterator[Chunk]:
        try:
            for ch in self._it:
                if self._kept is not None:
                    self._kept.append(ch)
                    self._held += ch.n_read
                    if self._held > self._keep:
                        self._kept = None
                yield ch
        except BagReadError as err:
            self._error = err

    def second(self) -> Iterator[Chunk]:
        if self._kept is None:
            self._it.close()
            self.rereads = 1
            yield from read_chunks(*self._args)
            return
        kept, self._kept = self._kept, []
        kept.reverse()
        while kept:  # each chunk let go as it is handed on
            yield kept.pop()
        if self._error is not None:
            raise self._error
        yield from self._it


def _ulog_chunks(src: UlogSource, config: MonitorConfig, plan: Plan, frames: FrameTable,
                 chunk: int) -> Iterator[Chunk]:
    st, rf = ulog_arrays(src, config, plan.state_topic, plan.reference_topic, frames)
    total = len(st) + len(rf)
    for a in range(0, max(total, 1), chunk):
        b = a + chunk
        si = np.flatnonzero((st.seq >= a) & (st.seq < b))
        ri = np.flatnonzero((rf.seq >= a) & (rf.seq < b))
        part = st.take(si)
        yield Chunk(part, rf.take(ri), None, len(si) + len(ri),
                    np.round(part.t * 1e9).astype(np.int64))


# -- --list --------------------------------------------------------------------------
def _header_ros1(raw) -> tuple[float, str] | None:
    """Return stamp and frame_id of a ROS 1 message that starts with a std_msgs/Header.

    Its layout: uint32 seq, uint32 sec, uint32 nsec, frame_id (uint32 length, bytes).
    """
    if len(raw) < 16:
        return None
    sec, nsec, n = struct.unpack_from("<III", raw, 4)
    if 16 + n > len(raw):
        return None
    return sec + nsec * 1e-9, bytes(raw[16:16 + n]).decode("utf-8", "replace")


def _header(raw) -> tuple[float, str] | None:
    """Return stamp and frame_id of a CDR message that starts with a std_msgs/Header."""
    if len(raw) < 16 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    e = "<" if raw[1] == 1 else ">"
    sec = int.from_bytes(bytes(raw[4:8]), "little" if e == "<" else "big", signed=True)
    nsec = int.from_bytes(bytes(raw[8:12]), "little" if e == "<" else "big")
    got = _string(raw, 8, e, len(raw))
    return (sec + nsec * 1e-9, got[0]) if got else None


def list_topics(src: BagSource | UlogSource) -> str:
    """Return a table of the log's topics: type, count, rate, stamps, frames, use."""
    rows = []
    if isinstance(src, UlogSource):
        for name, d in sorted(src.data.items()):
            t = np.asarray(d["timestamp"], float) * 1e-6
            t = t[t > 0]  # a timestamp of 0: not set (before the clock started)
            rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
            n = src.instances.get(name, 1)
            use = roles_of(name)
            rows.append((name, ULOG_TYPE + (f" (instance 0 of {n})" if n > 1 else ""), len(t),
                         rate, f"{t[0]:.3f}..{t[-1]:.3f}" if len(t) else "-",
                         LOCAL_FRAME if use else "-", use))
    else:
        seen: dict[str, list] = {n: [] for n in src.topics}
        frames: dict[str, set] = {n: set() for n in src.topics}
        headed = {n for n, i in src.topics.items() if _has_header(i)}
        recv: dict[str, list] = {n: [] for n in src.topics}
        # a ROS 1 bag's headers read as stored: converting every message to CDR (camera
        # images too) would cost most of the listing
        native = src.kind == "rosbag1"
        header = _header_ros1 if native else _header
        for conn, ts, raw in src.messages(list(src.topics), native=native):
            topic = conn.topic
            recv[topic].append(ts)
            if topic in headed:
                h = header(raw)
                if h is not None:
                    seen[topic].append(h[0])
                    if len(frames[topic]) < 4:
                        frames[topic].add(h[1])
        for name, info in sorted(src.topics.items()):
            r = np.asarray(recv[name], float) * 1e-9
            rate = (len(r) - 1) / (r[-1] - r[0]) if len(r) > 1 and r[-1] > r[0] else 0.0
            st = seen[name]
            span = f"{min(st):.3f}..{max(st):.3f}" if st else "-"
            use = "state/reference" if info.msgtype in TYPES else ""
            rows.append((name, info.msgtype, info.count, rate, span,
                         ",".join(sorted(frames[name])) or "-", use))
    head = ("topic", "type", "count", "rate [Hz]", "header stamps [s]", "frame ids", "usable as")
    widths = [max(len(str(r[i])) if i != 3 else 9 for r in [head, *rows]) for i in range(7)]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(head, widths))]
    for r in rows:
        cells = [r[0], r[1], str(r[2]), f"{r[3]:.3g}", r[4], r[5], r[6]]
        lines.append("  ".join(c.ljust(w) for c, w in zip(cells, widths)))
    lines.append(f"({src.kind}: {src.path})")
    return "\n".join(lines)


def _has_header(info) -> bool:
    if info.msgtype in _LAYOUTS:
        return True
    if info.msgtype in TYPES:
        return TYPES[info.msgtype].header and info.msgtype != "tf2_msgs/msg/TFMessage"
    c = info.connections[0] if info.connections else None
    text = getattr(getattr(c, "msgdef", None), "data", "") or ""
    first = next((ln.split() for ln in text.splitlines()
                  if ln.strip() and not ln.lstrip().startswith(("#", "="))), [])
    return bool(first) and first[0] in ("std_msgs/Header", "Header", "std_msgs/msg/Header")


__all__ = ["CHUNK", "Chunk", "ChunkTape", "Plan", "list_topics", "read_chunks", "resolve"]
