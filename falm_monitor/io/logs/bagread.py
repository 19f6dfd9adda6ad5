"""A bag's side of the :class:`~.source.LogSource` protocol (:class:`~.bags.BagSource`).

* :func:`bag_chunks` yields the plan's topics in chunks of :class:`~.source.RawChunk`
  (the CDR bytes of both roles, the /tf messages, the phase messages, in arrival
  order); the adapter stage (:mod:`.extract`) reads the fields from the bytes;
* :func:`bag_stretch` and :func:`bag_tf_start`: what the probe reads first;
* :func:`bag_rows`: the rows of ``--list``.

Which topics play which role is decided before (:mod:`.resolve`).

The functions take the bag (anything with ``topics``, ``claimed``, ``kind`` and
``messages()``), so this module needs nothing of :mod:`.bags` itself.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from itertools import islice

import numpy as np

from ...adapters.cdr import LAYOUTS, cdr_string
from ...adapters.fields import stamp_s
from ...interfaces import TYPES
from .source import (
    CHUNK,
    TF_TOPICS,
    BagReadError,
    ListRow,
    Plan,
    RawChunk,
    RawMessages,
    RawTf,
)


# -- reading in chunks ------------------------------------------------------------
def bag_chunks(src, plan: Plan, chunk: int = CHUNK) -> Iterator[RawChunk]:
    """Yield the plan's topics as :class:`RawChunk` s in arrival order (module docstring).

    Raises:
        BagReadError: the storage is damaged part-way (the chunks before it were
            yielded).
    """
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
            yield RawChunk(RawMessages(s_raw, s_recv, np.asarray(s_seq, np.int64)),
                           RawMessages(r_raw, r_recv, np.asarray(r_seq, np.int64)),
                           RawTf(t_raw, t_seq, t_static) if t_raw else None, n,
                           np.asarray(s_recv, np.int64), phase)
        if damage is None and n < chunk:
            return
    raise damage


def bag_stretch(src, plan: Plan, start_ns: int | None, limit: int
                ) -> dict[str, RawMessages]:
    """Return :meth:`~.source.LogSource.stretch` of a bag.

    The head of both topics (at least ``limit`` of each, at most ``50 limit``
    messages), or all from ``start_ns`` on.
    """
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
    return {role: RawMessages(r, rc, np.arange(len(r), dtype=np.int64))
            for role, (r, rc) in raws.items()}


def bag_tf_start(src, plan: Plan) -> RawTf:
    """:meth:`~.source.LogSource.tf_start` of a bag: its /tf_static and the start of /tf."""
    out = RawTf()
    if not plan.tf_topics:
        return out
    for n, (conn, _, raw) in enumerate(src.messages(list(plan.tf_topics))):
        out.raws.append(raw)
        out.seq.append(n)
        out.static.append(TF_TOPICS[conn.topic])
        if n > 20_000:  # the tree is known by then; the replay reads all of it
            break
    return out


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
