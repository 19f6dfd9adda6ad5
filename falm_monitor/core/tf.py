"""A ROS-free transform buffer, fed from /tf and /tf_static, shared by node and replay.

Why not tf2_ros in the node: the node and the replay must give the same
indicators on the same bag, and the replay runs without ROS. One buffer with one
set of rules serves both: the node feeds it from its /tf and /tf_static
subscriptions, the replay from the bag's messages, in the same (arrival) order.

Rules (the usual tf2 ones, stated here once):

* the frames form a tree: each child has one parent (a second parent for a child
  replaces the first, counted ``reparented``);
* a static transform (/tf_static) holds at every time; the latest received wins;
* a dynamic transform is interpolated between the two samples around the lookup
  time (translation linearly, rotation by slerp); its samples must come in stamp
  order (an older or equal stamp is dropped, counted ``out_of_order``; one more
  than ``tf_buffer_s`` older clears the edge, as after a bag loop);
* outside its samples it is held (never extrapolated) up to ``tf_tolerance_s``;
  further out the lookup fails, and the caller counts the sample, not a guess;
* samples older than ``tf_buffer_s`` before an edge's newest drop out;
* a lookup sees only what had arrived before the message it is made for: the
  batch form takes each query's arrival number (``seq``) for that.

A lookup of ``target <- source`` chains the edges up to the frames' common
ancestor. Scalar lookups (the node, per message) use plain Python; the batch form
(the replay) scipy's ``Rotation`` over arrays.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..adapters.rotations import quat_mul, quat_rotate, slerp, slerp_batch

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]
IDENTITY: Pose = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def compose(a: Pose, b: Pose) -> Pose:
    """Return ``a b``: the pose ``b`` expressed through ``a`` (apply b, then a)."""
    (ta, qa), (tb, qb) = a, b
    r = quat_rotate(qa, tb)
    return (ta[0] + r[0], ta[1] + r[1], ta[2] + r[2]), quat_mul(qa, qb)


def invert(a: Pose) -> Pose:
    """Return the inverse pose."""
    t, q = a
    qi = (-q[0], -q[1], -q[2], q[3])
    r = quat_rotate(qi, t)
    return (-r[0], -r[1], -r[2]), qi


@dataclass
class _Edge:
    """The transform parent <- child over time: samples in stamp order."""

    parent: str
    static: bool = False
    t: list[float] = field(default_factory=list)
    seq: list[int] = field(default_factory=list)
    trans: list[tuple[float, float, float]] = field(default_factory=list)
    quat: list[tuple[float, float, float, float]] = field(default_factory=list)
    _arrays: tuple | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._arrays is None:
            self._arrays = (np.array(self.t), np.array(self.seq, dtype=np.int64),
                            np.array(self.trans).reshape(-1, 3),
                            np.array(self.quat).reshape(-1, 4))
        return self._arrays


@dataclass
class TfCounters:
    """What happened to the transforms given to the buffer."""

    received: int = 0
    out_of_order: int = 0
    reparented: int = 0
    bad: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class TfBuffer:
    """Transforms by child frame (module docstring for the rules).

    Args:
        tolerance_s: how far beyond (or before) its samples a transform is held.
        buffer_s: how much history each dynamic transform keeps.
    """

    def __init__(self, tolerance_s: float = 0.1, buffer_s: float = 10.0) -> None:
        self.tolerance_s = float(tolerance_s)
        self.buffer_s = float(buffer_s)
        self.edges: dict[str, _Edge] = {}
        self.counters = TfCounters()
        self._seq = 0

    # -- feeding ---------------------------------------------------------------------
    def add(self, parent: str, child: str, t: float, trans, quat, static: bool = False,
            seq: int | None = None, prune: bool = True) -> bool:
        """Add one transform parent <- child at stamp ``t``; return whether it was kept.

        ``seq`` is its arrival number (default: one more than the last). The
        batch feed passes ``prune=False`` and calls :meth:`prune` after its
        lookups, which apply the same cut per query.
        """
        self.counters.received += 1
        seq = self._seq if seq is None else int(seq)
        self._seq = seq + 1
        n = math.sqrt(sum(c * c for c in quat)) if len(quat) == 4 else 0.0
        vals = [*trans, *quat]
        if (not parent or not child or parent == child or len(trans) != 3 or not n > 1e-12
                or not all(math.isfinite(v) for v in vals) or not math.isfinite(t)):
            self.counters.bad += 1
            return False
        q = tuple(c / n for c in quat)
        e = self.edges.get(child)
        if e is None or e.parent != parent or e.static != static:
            if e is not None and e.parent != parent:
                self.counters.reparented += 1
            e = self.edges[child] = _Edge(parent, static)
        if static:  # timeless: the latest received wins (kept with its arrival)
            e.t, e.seq, e.trans, e.quat = [t], [seq], [tuple(trans)], [q]
            e._arrays = None
            return True
        if e.t and t <= e.t[-1]:
            if t < e.t[-1] - self.buffer_s:  # far back: a bag loop, start over
                e.t, e.seq, e.trans, e.quat = [], [], [], []
            else:
                self.counters.out_of_order += 1
                return False
        e.t.append(t)
        e.seq.append(seq)
        e.trans.append(tuple(trans))
        e.quat.append(q)
        e._arrays = None
        if prune:
            self._prune(e)
        return True

    def _prune(self, e: _Edge) -> None:
        cut = bisect_left(e.t, e.t[-1] - self.buffer_s) if e.t else 0
        if cut > 0:
            del e.t[:cut], e.seq[:cut], e.trans[:cut], e.quat[:cut]
            e._arrays = None

    def prune(self) -> None:
        """Drop the samples older than ``buffer_s`` before each edge's newest."""
        for e in self.edges.values():
            if not e.static:
                self._prune(e)

    # -- the tree ------------------------------------------------------------------
    def _chain(self, frame: str) -> list[str]:
        """Return the frame and its ancestors, up to the root."""
        out = [frame]
        seen = {frame}
        while out[-1] in self.edges:
            p = self.edges[out[-1]].parent
            if p in seen:  # a cycle: stop (the tree rule was broken by the publisher)
                break
            out.append(p)
            seen.add(p)
        return out

    def path(self, target: str, source: str) -> tuple[list[str], list[str]] | None:
        """Frames from ``source`` up to the common ancestor, and from ``target`` up to it.

        Each list holds the child frames whose edges are walked; None if the two
        frames are not connected.
        """
        if target == source:
            return [], []
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            return None
        return up_s[:up_s.index(common)], up_t[:up_t.index(common)]

    def can_transform(self, target: str, source: str) -> bool:
        """Whether the tree connects the two frames (at some time)."""
        return self.path(target, source) is not None

    # -- scalar lookup (the node) -----------------------------------------------------
    def _edge_at(self, child: str, t: float) -> Pose | None:
        e = self.edges[child]
        if e.static:
            return e.trans[0], e.quat[0]
        n = len(e.t)
        if n == 0:
            return None
        i = bisect_right(e.t, t)
        if i == 0:
            return (e.trans[0], e.quat[0]) if e.t[0] - t <= self.tolerance_s else None
        if i == n:
            return (e.trans[-1], e.quat[-1]) if t - e.t[-1] <= self.tolerance_s else None
        t0, t1 = e.t[i - 1], e.t[i]
        u = (t - t0) / (t1 - t0)
        a, b = e.trans[i - 1], e.trans[i]
        tr = (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]))
        return tr, tuple(slerp(e.quat[i - 1], e.quat[i], u))

    def lookup(self, target: str, source: str, t: float) -> Pose | None:
        """Return the pose of ``source`` in ``target`` at ``t`` (p_target = T p_source)."""
        p = self.path(target, source)
        if p is None:
            return None
        up_s, up_t = p
        root_s = IDENTITY  # common <- source
        for child in reversed(up_s):
            e = self._edge_at(child, t)
            if e is None:
                return None
            root_s = compose(root_s, e)
        root_t = IDENTITY
        for child in reversed(up_t):
            e = self._edge_at(child, t)
            if e is None:
                return None
            root_t = compose(root_t, e)
        return compose(invert(root_t), root_s)

    # -- batch lookup (the replay) -------------------------------------------------
    def _edge_batch(self, child: str, t: np.ndarray, seq: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return translation (N, 3), rotation (N, 4) and ok (N,) of one edge per query."""
        T, S, TR, Q = self.edges[child].arrays()
        N = len(t)
        m = np.searchsorted(S, seq, side="left")  # samples that had arrived
        if self.edges[child].static:
            ok = m > 0
            return np.tile(TR[0], (N, 1)), np.tile(Q[0], (N, 1)), ok
        has = m > 0
        newest = T[np.maximum(m - 1, 0)] if len(T) else np.zeros(N)
        lo = np.minimum(np.searchsorted(T, newest - self.buffer_s, side="left"),
                        np.maximum(m - 1, 0))
        i = np.clip(np.searchsorted(T, t, side="right"), lo, m) if len(T) else np.zeros(N, int)
        before, after = has & (i == lo), has & (i == m)
        inside = has & ~before & ~after
        j0 = np.where(inside, i - 1, np.where(after, m - 1, lo))
        j0 = np.clip(j0, 0, max(len(T) - 1, 0))
        j1 = np.where(inside, i, j0)
        ok = has & (inside | (before & (T[j0] - t <= self.tolerance_s))
                    | (after & (t - T[j0] <= self.tolerance_s)))
        if not len(T):
            return np.zeros((N, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (N, 1)), ok
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(j1 > j0, (t - T[j0]) / (T[j1] - T[j0]), 0.0)
        tr = TR[j0] + u[:, None] * (TR[j1] - TR[j0])
        q = slerp_batch(Q[j0], Q[j1], u)
        return tr, np.where((j1 > j0)[:, None], q, Q[j0]), ok

    def lookup_batch(self, target: str, source: str, t: np.ndarray, seq: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`lookup` for many stamps: translation (N, 3), rotation (N, 4), ok (N,).

        ``seq[k]`` is the arrival number of the message the k-th lookup is made
        for: only transforms that arrived before it are used.
        """
        t = np.asarray(t, dtype=float)
        N = len(t)
        p = self.path(target, source)
        if p is None:
            return np.zeros((N, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (N, 1)), np.zeros(N, bool)
        ok = np.ones(N, dtype=bool)

        def chain(children: list[str]) -> tuple[Rotation, np.ndarray]:
            rot = Rotation.identity(N) if N else None
            tr = np.zeros((N, 3))
            for child in reversed(children):  # root first: root <- ... <- frame
                et, eq, eok = self._edge_batch(child, t, seq)
                ok[:] &= eok
                er = Rotation.from_quat(eq)
                tr = tr + rot.apply(et)
                rot = rot * er
            return rot, tr

        if N == 0:
            return np.zeros((0, 3)), np.zeros((0, 4)), ok
        rs, ts = chain(p[0])
        rt, tt = chain(p[1])
        inv = rt.inv()
        return inv.apply(ts - tt), (inv * rs).as_quat(), ok
