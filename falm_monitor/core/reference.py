"""The reference rules: which reference a state is compared with, stated once.

The node applies them message by message (:class:`ReferenceBuffer`,
:func:`locate`, :func:`interpolate`), the replay on arrays (:func:`locate_batch`,
:func:`interpolate_batch`); ``test/test_reference.py`` checks each pair.

* References are kept in stamp order. A stamp equal to the newest is ignored
  (``reference_duplicate``); an older one clears the buffer
  (``reference_backwards``, as after a bag loop). References more than
  ``reference_buffer_s`` before the newest reference, or before the newest
  state when the states lag the reference (a state log stamped behind it), drop
  out, none before the first state; at most :data:`MAX_REFERENCES` are kept.
* A rejected reference (NaN, bad quaternion, no fix) ends the history: the
  buffer is cleared, so no interpolation or extrapolation ever spans it; until
  the next good reference a state has none, and a state older than the first
  reference after it is never extrapolated back across it
  (``invalid_reference``).
* A state between two buffered references gets their linear interpolation
  (slerp for the orientation), stale (``stale_reference``) when the nearer one
  is more than ``reference_timeout_s`` away.
* A state outside the buffered references gets the linear extrapolation of the
  two nearest (the newest two after them, the oldest two before them),
  ``extrapolated``; refused (``beyond_extrapolation``) further than
  ``max_extrapolation_s`` and when only one reference is buffered: a held
  reference of a moving vehicle is off by its speed times the age, a silent
  error. Stale (``stale_reference``) beyond the timeout. A state at exactly
  a reference's stamp gets that reference.
* No reference yet: ``no_reference``.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections import deque
from enum import IntEnum

import numpy as np

from ..adapters.fields import Fields
from ..adapters.rotations import slerp, slerp_batch


class Loc(IntEnum):
    """Where a state's stamp falls among the buffered references."""

    INSIDE = 0  # interpolated (or exactly at a reference)
    BEFORE = 1  # older than every reference: extrapolated back from the oldest two
    AFTER = 2  # at or after the newest: extrapolated from the newest two
    STALE = 3  # the reference is more than reference_timeout_s away
    BEYOND = 4  # extrapolation further than max_extrapolation_s
    NONE = 5  # no reference (none yet, or none since a rejected one)


_INSIDE, _BEFORE, _AFTER, _STALE, _BEYOND, _NONE = (Loc.INSIDE, Loc.BEFORE, Loc.AFTER,
                                                   Loc.STALE, Loc.BEYOND, Loc.NONE)


#: the most references the buffer keeps (65 s of a 1 kHz reference), whatever the states do
MAX_REFERENCES = 1 << 16


def trim_cut(t_ref: float, t_state: float, keep_s: float) -> float:
    """Return the stamp below which references drop out when one stamped ``t_ref`` arrives.

    ``t_state`` is the newest state stamp so far (-inf before the first state):
    a reference is kept while a state could still need it. Before the first state
    none drops out (up to :data:`MAX_REFERENCES`): how far the states lag the
    references (a late estimator, a ``state_time_offset_s``) is not known yet, and
    the first states would find their references gone.
    """
    if t_state == -math.inf:
        return -math.inf
    return (t_ref if t_state > t_ref else t_state) - keep_s


class ReferenceBuffer:
    """Buffered references (converted :class:`Fields`), the first rule of the module."""

    def __init__(self, keep_s: float) -> None:
        self.keep_s = float(keep_s)
        self.rows: deque[Fields] = deque()
        self.times: list[float] = []  # the rows' stamps, for bisect
        self.broken = False  # a rejected reference is the newest message
        # the first stamp after the last rejection (-inf: none): nothing older is
        # extrapolated back to, it would cross the rejected reference
        self.floor_t = -math.inf

    def add(self, f: Fields, t_state: float = -math.inf) -> str:
        """Buffer a good reference; return '' or 'reference_duplicate'/'_backwards'.

        ``t_state``: the newest state stamp so far (:func:`trim_cut`).
        """
        what = ""
        if self.rows:
            last = self.times[-1]
            if f.t == last:
                return "reference_duplicate"
            if f.t < last:
                what = "reference_backwards"
                self.clear()
        if self.broken:
            self.floor_t = f.t
        self.rows.append(f)
        self.times.append(f.t)
        self.broken = False
        cut = trim_cut(f.t, t_state, self.keep_s)
        times = self.times
        if times[0] < cut or len(times) > MAX_REFERENCES:
            k = max(bisect_left(times, cut), len(times) - MAX_REFERENCES)
            del times[:k]
            for _ in range(k):
                self.rows.popleft()
        return what

    @property
    def newest(self) -> float:
        """The newest buffered stamp (-inf when empty)."""
        return self.times[-1] if self.times else -math.inf

    def reject(self) -> None:
        """Take a rejected reference: the history ends here."""
        self.clear()
        self.broken = True

    def clear(self) -> None:
        self.rows.clear()
        self.times.clear()

    def reset(self) -> None:
        """Forget every reference and rejection (a time jump: the history starts over)."""
        self.clear()
        self.broken = False
        self.floor_t = -math.inf

    def carry(self, rows: list[Fields], floor_t: float | None = None) -> None:
        """Hold ``rows`` (ascending stamps) as the buffer, as the batch path leaves it.

        ``floor_t``: the first stamp after a rejection in the chunk (None: unchanged).
        What the streaming path's :meth:`add` would have left after the same chunk.
        """
        if floor_t is not None:
            self.floor_t = floor_t
        self.clear()
        self.rows.extend(rows)
        self.times.extend(f.t for f in rows)
        self.broken = False


def locate(times: list[float], t: float, timeout: float, max_extrap: float
           ) -> tuple[Loc, int, int, float]:
    """Locate stamp ``t`` among the buffered reference ``times`` (ascending).

    Returns ``(loc, i0, i1, u)``: the reference is ``rows[i0] + u (rows[i1] -
    rows[i0])`` (slerp for orientations) unless ``loc`` is STALE, BEYOND or NONE.
    """
    n = len(times)
    if n == 0:
        return _NONE, 0, 0, 0.0
    i = bisect_right(times, t)
    if 0 < i < n:
        t0, t1 = times[i - 1], times[i]
        if min(t - t0, t1 - t) > timeout:
            return _STALE, 0, 0, 0.0
        return _INSIDE, i - 1, i, (t - t0) / (t1 - t0)
    if i == 0:
        loc, age, j0 = _BEFORE, times[0] - t, 0
    else:
        loc, age, j0 = _AFTER, t - times[-1], n - 1
        if age == 0.0:  # exactly at the newest
            return _AFTER, j0, j0, 0.0
    if age > timeout:
        return _STALE, 0, 0, 0.0
    if age > max_extrap or n == 1:
        return _BEYOND, 0, 0, 0.0
    j0 = 0 if i == 0 else n - 2
    t0, t1 = times[j0], times[j0 + 1]
    return loc, j0, j0 + 1, (t - t0) / (t1 - t0)


def locate_batch(T: np.ndarray, lo: np.ndarray, m: np.ndarray, t: np.ndarray,
                 timeout: float, max_extrap: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batch form of :func:`locate`: each state sees the references ``T[lo:m]``.

    Returns ``(loc, j0, j1, u)`` arrays (indices into ``T``).
    """
    N = len(t)
    has = m > lo
    if not len(T):
        z = np.zeros(N, dtype=np.intp)
        return np.full(N, int(_NONE), dtype=np.int8), z, z, np.zeros(N)
    i = np.clip(np.searchsorted(T, t, side="right"), lo, m)
    before = has & (i == lo)
    after = has & (i == m) & ~before
    inside = has & ~before & ~after
    n_buf = m - lo
    # the pair each state uses: around it, the newest two after, the oldest two before
    j0 = np.where(inside, i - 1, np.where(after, np.maximum(m - 2, lo), lo))
    j1 = np.where(inside, i, np.where(after, m - 1, np.minimum(lo + 1, m - 1)))
    j0 = np.where(has, j0, 0)
    j1 = np.where(has, j1, 0)
    t0, t1 = T[j0], T[j1]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(j1 > j0, (t - t0) / (t1 - t0), 0.0)
    age = np.where(before, T[np.minimum(lo, len(T) - 1)] - t, t - T[np.maximum(m - 1, 0)])
    at_newest = after & (age == 0.0)
    j0 = np.where(at_newest, j1, j0)
    u = np.where(at_newest, 0.0, u)
    outside = (before | after) & ~at_newest
    loc = np.full(N, int(_NONE), dtype=np.int8)
    loc[inside] = _INSIDE
    loc[before] = _BEFORE
    loc[after] = _AFTER
    stale = (inside & (np.minimum(t - t0, t1 - t) > timeout)) | (outside & (age > timeout))
    beyond = outside & ~stale & ((age > max_extrap) | (n_buf == 1))
    loc[stale] = _STALE
    loc[beyond] = _BEYOND
    return loc, j0, j1, u


def _lerp(a, b, u: float):
    if len(a) == 3:  # the common case, unrolled (the node's hot path)
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]))
    return tuple(x + u * (y - x) for x, y in zip(a, b))


def interpolate(f0: Fields, f1: Fields, u: float, t: float, want: frozenset[str]) -> Fields:
    """Return the reference between ``f0`` and ``f1`` at fraction ``u`` (``want`` fields)."""
    if u == 0.0 or f0 is f1:
        return f0
    return Fields(
        t,
        _lerp(f0.pos, f1.pos, u) if "pos" in want else None,
        None if f0.vel is None else _lerp(f0.vel, f1.vel, u),
        tuple(slerp(f0.quat, f1.quat, u)) if "quat" in want else None,
        _lerp(f0.rate, f1.rate, u) if "rate" in want else None,
        _lerp(f0.arr, f1.arr, u) if "arr" in want else None,
        frame=f1.frame, child=f1.child,
    )


def interpolate_batch(R: dict[str, np.ndarray], j0: np.ndarray, j1: np.ndarray,
                      u: np.ndarray, want: frozenset[str]) -> dict[str, np.ndarray]:
    """Batch form of :func:`interpolate` over field arrays ``R`` (rows of ``T``)."""
    out = {}
    exact = (u == 0.0) | (j0 == j1)
    for k, a in R.items():
        if a is None or (k not in want and k != "vel"):
            continue
        a0, a1 = a[j0], a[j1]
        if k == "quat":
            out[k] = np.where(exact[:, None], a0, slerp_batch(a0, a1, u))
        else:
            out[k] = np.where(exact[:, None], a0, a0 + u[:, None] * (a1 - a0))
    return out
