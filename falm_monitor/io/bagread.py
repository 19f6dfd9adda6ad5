"""A bag's side of the :class:`~.source.LogSource` protocol (:class:`~.bags.BagSource`).

* :func:`resolve_bag` finds the state and reference topics (relative names match
  any namespace), takes their types from the bag unless the configuration sets
  them, and refuses what cannot be compared, with the bag's topics listed;
* :func:`bag_chunks` yields the bag in chunks of :class:`~.source.Chunk` (field
  arrays of both roles and the /tf transforms, in arrival order), reading the
  needed fields straight from the CDR bytes;
* :func:`bag_stretch` and :func:`bag_tf_start`: what the probe reads first;
* :func:`bag_rows`: the rows of ``--list``.

The functions take the bag (anything with ``topics``, ``claimed``, ``kind`` and
``messages()``), so this module needs nothing of :mod:`.bags` itself.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from itertools import islice

import numpy as np

from ..adapters import CdrExtractor, FrameTable, parse_tf_message
from ..adapters.cdr import LAYOUTS, cdr_string
from ..adapters.fields import TF_MESSAGE, stamp_s
from ..config import ConfigError, MonitorConfig
from ..core.conversion import FieldArrays, TfArrays
from ..core.tf import TfBuffer
from ..errors import InputError
from ..interfaces import TYPES
from . import pairing
from .source import (
    CHUNK,
    TF_TOPICS,
    BagReadError,
    Chunk,
    ListRow,
    Plan,
    has_topic,
    match_topic,
    topic_listing,
)


def resolve_bag(src, config: MonitorConfig, explicit: set[str]
                ) -> tuple[MonitorConfig, Plan]:
    """:meth:`~.source.LogSource.resolve` of a bag.

    ``explicit`` names the parameters the user set (file or command line): a type
    set there must match the log; otherwise the log's type is used. No topic given
    and none by the default names: the pairing rule (:mod:`.pairing`).

    Raises:
        InputError: a topic absent (the log's topics listed), the same topic twice
            (but one TF topic read as two child frames), an unsupported type, a
            serialization that is not CDR, a topic with no messages.
    """
    topics = src.topics
    if topics and not any(i.count for i in topics.values()) and not any(src.claimed.values()):
        raise InputError(f"{src.path}: the log is empty: its {len(topics)} topic(s) hold no "
                         "message")
    config = _pair_when_unnamed(src, config, explicit)
    names = {}
    values = {}
    for role in ("state", "reference"):
        name = match_topic(topics, getattr(config, f"{role}_topic"), role)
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
    phase = match_topic(topics, config.phase_topic, "phase") if config.phase_topic else ""
    return config, Plan(names["state"], names["reference"], tf, phase)


def _two_children(config: MonitorConfig, values: dict) -> bool:
    """One TF topic compared with itself: fine when the two roles read two child frames."""
    return (values["state_type"] == TF_MESSAGE and config.state_tf_child != ""
            and config.reference_tf_child not in ("", config.state_tf_child))


def _pair_when_unnamed(src, config: MonitorConfig, explicit: set[str]
                       ) -> MonitorConfig:
    """No topic given and none by the default names: the pairing rule (:mod:`.pairing`)."""
    topics = src.topics
    if {"state_topic", "reference_topic"} & set(explicit) or any(
            has_topic(topics, getattr(config, f"{r}_topic")) for r in ("state", "reference")):
        return config
    chosen = pairing.choose(topics)
    if chosen is None:
        ranked = pairing.pairings(topics)
        if not ranked:
            if topics and not any(i.msgtype in TYPES for i in topics.values()):
                raise InputError(f"no topics given, and none of the {len(topics)} topics has a "
                                 f"type the monitor reads: {topic_listing(topics, 75)} "
                                 "(falm replay --help)")
            return config  # one readable topic, no pair: the usual refusal names the topics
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
    others = [f"{a} / {b}" for score, a, b in pairing.pairings(topics)[1:]
              if score > 0 and {a, b} != {s, r}][:2]
    src.notes.append(f"no topics given: comparing {s} (state) with {r} (reference), the "
                     f"likely pairing; components {comps}" + (
                         f"; also possible (state / reference): {'; '.join(others)}"
                         if others else ""))
    try:
        return config.with_values(**values)
    except ConfigError as err:
        raise InputError(f"the likely pairing {s} / {r} does not fit the configuration: {err}"
                         ) from None


# -- reading in chunks ------------------------------------------------------------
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


def bag_chunks(src, config: MonitorConfig, plan: Plan, frames: FrameTable, indices=(),
               chunk: int = CHUNK) -> Iterator[Chunk]:
    """Yield the log as :class:`Chunk` s in arrival order (see the module docstring).

    Raises:
        BagReadError: the storage is damaged part-way (the chunks before it were
            yielded).
    """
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


def bag_stretch(src, config: MonitorConfig, plan: Plan, frames: FrameTable,
                start_ns: int | None, limit: int, indices=()) -> dict[str, FieldArrays]:
    """Return :meth:`~.source.LogSource.stretch` of a bag.

    The head of both topics (at least ``limit`` of each, at most ``50 limit``
    messages), or all from ``start_ns`` on.
    """
    st_ext, rf_ext = extractors(config, indices, frames)
    raws = {"state": ([], []), "reference": ([], [])}
    # a topic's roles (one TF topic can hold both, as two child frames)
    topic_roles: dict[str, list[str]] = {}
    for role in ("state", "reference"):
        topic_roles.setdefault(getattr(plan, f"{role}_topic"), []).append(role)
    try:
        for n, (conn, ts, raw) in enumerate(src.messages(list(topic_roles), start_ns)):
            for role in topic_roles[conn.topic]:
                r, rc = raws[role]
                r.append(raw)
                rc.append(ts)
            if start_ns is None and (n >= 50 * limit or n >= 4 * limit and all(
                    len(v[0]) >= limit for v in raws.values())):
                break  # the head: enough of both (the tail is read to the end)
    except BagReadError:
        pass  # a stretch is what came before the damage: the replay's read reports it
    return {role: _arrays(ext, *raws[role], np.arange(len(raws[role][0]), dtype=np.int64))
            for role, ext in (("state", st_ext), ("reference", rf_ext))}


def bag_tf_start(src, config: MonitorConfig, plan: Plan) -> TfBuffer:
    """:meth:`~.source.LogSource.tf_start` of a bag: its /tf_static and the start of /tf."""
    tf = TfBuffer(config.tf_tolerance_s, math.inf)
    if not plan.tf_topics:
        return tf
    for n, (conn, _, raw) in enumerate(src.messages(list(plan.tf_topics))):
        for stamp, parent, child, trans, rot in parse_tf_message(raw) or ():
            tf.add(parent.lstrip("/"), child.lstrip("/"), stamp, trans, rot,
                   TF_TOPICS[conn.topic])
        if n > 20_000:  # the tree is known by then; the replay reads all of it
            break
    return tf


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
    return stamp_s(sec, nsec), bytes(raw[16:16 + n]).decode("utf-8", "replace")


def _header(raw) -> tuple[float, str] | None:
    """Return stamp and frame_id of a CDR message that starts with a std_msgs/Header."""
    if len(raw) < 16 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    e = "<" if raw[1] == 1 else ">"
    sec = int.from_bytes(bytes(raw[4:8]), "little" if e == "<" else "big", signed=True)
    nsec = int.from_bytes(bytes(raw[8:12]), "little" if e == "<" else "big")
    got = cdr_string(raw, 8, e, len(raw))
    return (stamp_s(sec, nsec), got[0]) if got else None


def bag_rows(src) -> list[ListRow]:
    """Return :meth:`~.source.LogSource.rows` of a bag.

    Counts from the metadata; rates from the receive times, header stamps and frames
    from the messages (a ROS 1 bag's headers read as stored).
    """
    rows = []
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
    return rows


def _has_header(info) -> bool:
    if info.msgtype in LAYOUTS:
        return True
    if info.msgtype in TYPES:
        return TYPES[info.msgtype].header and info.msgtype != "tf2_msgs/msg/TFMessage"
    c = info.connections[0] if info.connections else None
    text = getattr(getattr(c, "msgdef", None), "data", "") or ""
    first = next((ln.split() for ln in text.splitlines()
                  if ln.strip() and not ln.lstrip().startswith(("#", "="))), [])
    return bool(first) and first[0] in ("std_msgs/Header", "Header", "std_msgs/msg/Header")
