"""The ROS-free monitor pipeline: state/reference messages in, indicators out.

The node and the replay both run this; neither holds math of its own.

Streaming (:class:`MonitorPipeline`, the node): ``on_reference`` buffers a
reference; ``on_state`` converts the state, interpolates the reference to the
state's stamp, forms ``dX`` (:class:`~falm_monitor.adapters.Perturbation`) and
feeds the :class:`~falm_monitor.estimator.TransientEstimator`.

Vectorised (:func:`process_arrays`, the replay): the same rules on arrays of
fields in bag order, giving the same indicator sequence.

Reference rules (both paths):

* references are kept in time order; a stamp equal to the newest is ignored
  (``reference_duplicate``), an older one clears the buffer (``reference_backwards``,
  as after a bag loop); references older than ``reference_buffer_s`` before the
  newest drop out;
* a state between two buffered references gets their linear interpolation
  (slerp for attitude), stale when the nearer one is more than
  ``reference_timeout_s`` away; a state newer than every reference gets the
  linear extrapolation of the last two (the newest alone when there is one),
  stale beyond the timeout; a state older than every reference gets the oldest,
  stale beyond the timeout;
* a stale reference makes no sample (``stale_reference``); no reference yet:
  ``no_reference``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from .adapters import (
    HAS_HEADER,
    AdapterError,
    Fields,
    Perturbation,
    fields_from_msg,
    quat_normalise,
    quat_normalise_batch,
    slerp,
    slerp_batch,
)
from .config import MonitorConfig
from .estimator import INDICATOR_NAMES, BatchResult, Indicators, TransientEstimator


@dataclass(slots=True)
class PipelineCounters:
    """What happened to the messages (the estimator counts the samples it gets)."""

    n_state: int = 0
    n_reference: int = 0
    samples: int = 0
    no_reference: int = 0
    stale_reference: int = 0
    bad_state: int = 0
    bad_reference: int = 0
    reference_duplicate: int = 0
    reference_backwards: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _lerp(a, b, u: float):
    if len(a) == 3:  # the common case, unrolled (the node's hot path)
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]))
    return tuple(x + u * (y - x) for x, y in zip(a, b))


def _finite(f: Fields) -> bool:
    # one sum is finite only if every term is (inf - inf is NaN); only a sum that
    # overflows from finite terms needs the element-wise look
    acc = 0.0
    for v in (f.pos, f.vel, f.rate, f.arr):
        if v is not None:
            for x in v:
                acc += x
    if math.isfinite(acc):
        return True
    return all(math.isfinite(x) for v in (f.pos, f.vel, f.rate, f.arr) if v is not None
               for x in v)


class MonitorPipeline:
    """Streaming pipeline of one monitor (see the module docstring for the rules).

    Args:
        config: the monitor configuration (topics' types, components, weights,
            estimator parameters).
    """

    def __init__(self, config: MonitorConfig | None = None) -> None:
        self.config = config if config is not None else MonitorConfig()
        self.perturbation = Perturbation(self.config)
        self.estimator = TransientEstimator(self.config.estimator)
        self.counters = PipelineCounters()
        self.warnings: list[str] = []
        self._buf: deque[Fields] = deque()
        self._idx = self.perturbation.indices
        self._timeout = self.config.reference_timeout_s
        self._keep = self.config.reference_buffer_s
        self._use_header = self.config.time_source == "header"
        for role, typ in (("state", self.config.state_type),
                          ("reference", self.config.reference_type)):
            if not HAS_HEADER[typ] and self._use_header:
                self.warnings.append(
                    f"{role} type {typ} has no header: its samples are stamped with "
                    "receive time"
                )
        comps = self.perturbation.components
        self._needs_quat = "attitude" in comps
        # which reference fields to interpolate: the perturbation's, and the
        # velocity for alpha_norm's speed
        self._lerp_pos = "position" in comps
        self._lerp_rate = "angular_rate" in comps
        self._lerp_arr = "array" in comps

    # -- conversion --------------------------------------------------------------------
    def _convert(self, msg, msgtype: str, recv_t: float) -> Fields | None:
        try:
            f = fields_from_msg(msg, msgtype, self._idx)
        except (AdapterError, AttributeError, TypeError, ValueError):
            return None
        return self._finish(f, recv_t)

    def _finish(self, f: Fields, recv_t: float) -> Fields | None:
        if f.t is None or not self._use_header:
            f.t = float(recv_t)
        if not math.isfinite(f.t):
            return None
        if self._needs_quat:
            if f.quat is None:
                return None
            q = quat_normalise(f.quat)
            if q is None:
                return None
            f.quat = q
        if not _finite(f):
            return None
        return f

    # -- inputs ------------------------------------------------------------------------
    def on_reference(self, msg, recv_t: float) -> None:
        """Buffer one reference message received at ``recv_t`` (s)."""
        self.counters.n_reference += 1
        f = self._convert(msg, self.config.reference_type, recv_t)
        if f is None:
            self.counters.bad_reference += 1
            return
        self.add_reference(f)

    def add_reference(self, f: Fields) -> None:
        """Buffer converted reference fields (used by on_reference and the replay)."""
        buf = self._buf
        if buf:
            last = buf[-1].t
            if f.t == last:
                self.counters.reference_duplicate += 1
                return
            if f.t < last:
                self.counters.reference_backwards += 1
                buf.clear()
        buf.append(f)
        cut = f.t - self._keep
        while buf[0].t < cut:
            buf.popleft()

    def on_state(self, msg, recv_t: float) -> Indicators | None:
        """Process one state message; return its indicators, or None (counted)."""
        self.counters.n_state += 1
        f = self._convert(msg, self.config.state_type, recv_t)
        if f is None:
            self.counters.bad_state += 1
            return None
        return self.add_state(f)

    def _interp(self, f0: Fields, f1: Fields, u: float, t: float) -> Fields:
        if u == 0.0:
            return f0
        return Fields(
            t,
            _lerp(f0.pos, f1.pos, u) if self._lerp_pos else None,
            None if f0.vel is None else _lerp(f0.vel, f1.vel, u),
            slerp(f0.quat, f1.quat, u) if self._needs_quat else None,
            _lerp(f0.rate, f1.rate, u) if self._lerp_rate else None,
            _lerp(f0.arr, f1.arr, u) if self._lerp_arr else None,
        )

    def reference_at(self, t: float) -> Fields | None:
        """Return the reference at ``t`` by the module's rules; None if none or stale."""
        buf = self._buf
        n = len(buf)
        if n == 0:
            self.counters.no_reference += 1
            return None
        i = n
        while i > 0 and buf[i - 1].t > t:
            i -= 1
        tmo = self._timeout
        if i == 0:
            f0 = buf[0]
            if f0.t - t > tmo:
                self.counters.stale_reference += 1
                return None
            return f0
        if i < n:
            f0, f1 = buf[i - 1], buf[i]
            if min(t - f0.t, f1.t - t) > tmo:
                self.counters.stale_reference += 1
                return None
            return self._interp(f0, f1, (t - f0.t) / (f1.t - f0.t), t)
        f1 = buf[-1]
        if t - f1.t > tmo:
            self.counters.stale_reference += 1
            return None
        if n == 1:
            return f1
        f0 = buf[-2]
        return self._interp(f0, f1, (t - f0.t) / (f1.t - f0.t), t)

    def add_state(self, f: Fields) -> Indicators | None:
        """Process converted state fields (used by on_state and the replay)."""
        r = self.reference_at(f.t)
        if r is None:
            return None
        dx = self.perturbation.vector(f, r)
        speed = None
        if r.vel is not None:
            v = r.vel
            speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        self.counters.samples += 1
        return self.estimator.update(f.t, dx, speed)

    def reset(self) -> None:
        """Forget references and the estimator's window (time jumped: sim reset, bag loop)."""
        self._buf.clear()
        self.estimator.reset()


# -- vectorised twin ---------------------------------------------------------------------
@dataclass
class FieldArrays:
    """Fields of many messages of one role, in bag order.

    ``seq`` is each message's position in the bag's message order (state and
    reference share one numbering), ``t`` the time stamp used (header or
    receive), and ``pos``/``vel``/``quat``/``rate``/``arr`` (N, k) arrays (absent
    ones None); ``ok`` marks messages that could be read.
    """

    seq: np.ndarray
    t: np.ndarray
    ok: np.ndarray
    pos: np.ndarray | None = None
    vel: np.ndarray | None = None
    quat: np.ndarray | None = None
    rate: np.ndarray | None = None
    arr: np.ndarray | None = None

    def take(self, idx: np.ndarray) -> FieldArrays:
        def sub(a):
            return None if a is None else a[idx]

        return FieldArrays(self.seq[idx], self.t[idx], self.ok[idx], sub(self.pos),
                           sub(self.vel), sub(self.quat), sub(self.rate), sub(self.arr))

    def row(self, i: int) -> Fields:
        def tup(a):
            return None if a is None else tuple(a[i].tolist())

        return Fields(float(self.t[i]), tup(self.pos), tup(self.vel), tup(self.quat),
                      tup(self.rate), tup(self.arr))


def _clean(pipe: MonitorPipeline, fa: FieldArrays) -> tuple[FieldArrays, np.ndarray]:
    """Apply the streaming conversion checks to arrays; return the good rows."""
    ok = fa.ok & np.isfinite(fa.t)
    if pipe._needs_quat:
        q, qok = quat_normalise_batch(np.where(np.isfinite(fa.quat), fa.quat, 0.0))
        fa = FieldArrays(fa.seq, fa.t, fa.ok, fa.pos, fa.vel, q, fa.rate, fa.arr)
        ok &= qok
    for a in (fa.pos, fa.vel, fa.rate, fa.arr):
        if a is not None:
            ok &= np.isfinite(a).all(axis=1)
    good = np.flatnonzero(ok)
    return fa.take(good), good


def process_arrays(pipe: MonitorPipeline, state: FieldArrays, ref: FieldArrays
                   ) -> tuple[BatchResult | None, np.ndarray]:
    """Run one chunk of messages through ``pipe`` with the vectorised path.

    Returns the estimator's batch result over the samples this chunk produced and
    the index (into ``state``) of the state message behind each sample. The
    pipeline's streaming state (reference buffer, estimator, counters) is left as
    the streaming path would have left it, so chunks can follow each other.
    Reference stamps that are not strictly increasing (a bag loop) take the
    streaming path for this chunk: same rules, just slower.
    """
    c = pipe.counters
    c.n_state += len(state.t)
    c.n_reference += len(ref.t)
    ref_g, _ = _clean(pipe, ref)
    c.bad_reference += len(ref.t) - len(ref_g.t)
    st_g, st_idx = _clean(pipe, state)
    c.bad_state += len(state.t) - len(st_g.t)
    # the carried buffer first, as references that arrived before everything here
    carried = list(pipe._buf)
    tr_new = ref_g.t
    monotone = (len(tr_new) < 2 or bool(np.all(tr_new[1:] > tr_new[:-1])))
    if carried and len(tr_new) and not tr_new[0] > carried[-1].t:
        monotone = False
    if not monotone:
        return _process_streaming(pipe, st_g, st_idx, ref_g)
    H = len(carried)
    keys = ("pos", "vel", "quat", "rate", "arr")

    def stack(name: str, new: np.ndarray | None) -> np.ndarray | None:
        if new is None:
            return None
        if H == 0:
            return new
        old = np.array([getattr(f, name) for f in carried], dtype=float).reshape(H, -1)
        return np.concatenate([old, new])

    T = np.concatenate([[f.t for f in carried], tr_new]) if H else tr_new
    R = {k: stack(k, getattr(ref_g, k)) for k in keys}
    # references available to each state: those earlier in bag order
    m = H + np.searchsorted(ref_g.seq, st_g.seq, side="left")
    ts = st_g.t
    keep = pipe.config.reference_buffer_s
    tmo = pipe.config.reference_timeout_s
    has = m > 0
    newest = T[np.maximum(m - 1, 0)] if len(T) else np.zeros(len(ts))
    lo = np.searchsorted(T, newest - keep, side="left") if len(T) else np.zeros(len(ts), int)
    lo = np.minimum(lo, np.maximum(m - 1, 0))
    i = np.clip(np.searchsorted(T, ts, side="right"), lo, m) if len(T) else np.zeros(len(ts),
                                                                                   int)
    before = has & (i == lo)
    inside = has & (i > lo) & (i < m)
    after = has & (i == m) & ~before
    n_buf = m - lo
    # bracketing rows and the interpolation weight, per case
    j0 = np.where(inside, i - 1, np.where(after, np.maximum(m - 2, lo), lo))
    j1 = np.where(inside, i, np.where(after, m - 1, lo))
    j0 = np.where(has, j0, 0)
    j1 = np.where(has, j1, 0)
    t0 = T[j0] if len(T) else np.zeros(len(ts))
    t1 = T[j1] if len(T) else np.zeros(len(ts))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(j1 > j0, (ts - t0) / (t1 - t0), 0.0)
    stale = np.zeros(len(ts), dtype=bool)
    stale |= before & ((t0 - ts) > tmo)
    stale |= inside & (np.minimum(ts - t0, t1 - ts) > tmo)
    stale |= after & ((ts - t1) > tmo)
    single_after = after & (n_buf == 1)
    u = np.where(single_after | before, 0.0, u)
    j0 = np.where(single_after, j1, j0)
    c.no_reference += int((~has).sum())
    c.stale_reference += int(stale.sum())
    use = has & ~stale
    k_use = np.flatnonzero(use)
    ref_at: dict[str, np.ndarray] = {}
    wanted = {"pos": pipe._lerp_pos, "vel": True, "quat": pipe._needs_quat,
              "rate": pipe._lerp_rate, "arr": pipe._lerp_arr}
    for k in keys:
        a = R[k]
        if a is None or not wanted[k]:
            continue
        a0, a1, uu = a[j0[k_use]], a[j1[k_use]], u[k_use]
        if k == "quat":
            interp = slerp_batch(a0, a1, uu)
            exact = (uu == 0.0) | (j0[k_use] == j1[k_use])
            ref_at[k] = np.where(exact[:, None], a0, interp)
        else:
            ref_at[k] = a0 + uu[:, None] * (a1 - a0)
    st_use = {k: getattr(st_g, k)[k_use] for k in keys
              if getattr(st_g, k) is not None and wanted[k]}
    # the reference buffer after the chunk, as the streaming path keeps it
    if len(T):
        lo_end = int(np.searchsorted(T, T[-1] - keep, side="left"))
        pipe._buf = deque(
            Fields(float(T[r]), *(None if R[k] is None else tuple(R[k][r].tolist())
                                  for k in keys))
            for r in range(lo_end, len(T))
        )
    if len(k_use) == 0:
        return None, np.zeros(0, dtype=np.intp)
    dx = pipe.perturbation.vectors(st_use, ref_at)
    speed = np.sqrt(np.einsum("ij,ij->i", ref_at["vel"], ref_at["vel"])) if "vel" in ref_at \
        else None
    c.samples += len(k_use)
    res = pipe.estimator.update_batch(ts[k_use], dx, speed)
    return res, st_idx[k_use]


def _process_streaming(pipe: MonitorPipeline, st: FieldArrays, st_idx: np.ndarray,
                       ref: FieldArrays) -> tuple[BatchResult | None, np.ndarray]:
    """Fallback of :func:`process_arrays`: interleave by bag order, one at a time."""
    order = np.argsort(np.concatenate([st.seq, ref.seq]), kind="stable")
    ns = len(st.seq)
    rows: list[Indicators] = []
    src: list[int] = []
    for o in order:
        if o >= ns:
            pipe.add_reference(ref.row(int(o - ns)))
        else:
            ind = pipe.add_state(st.row(int(o)))
            if ind is not None:
                rows.append(ind)
                src.append(int(st_idx[o]))
    if not rows:
        return None, np.zeros(0, dtype=np.intp)
    cols = {"t": np.array([r.t for r in rows]), "accepted": np.ones(len(rows), dtype=bool)}
    for name in INDICATOR_NAMES:
        dtype = bool if name in ("alarm", "valid") else float
        cols[name] = np.array([getattr(r, name) for r in rows], dtype=dtype)
    res = BatchResult(cols, pipe.estimator.pop_events(), pipe.estimator.counters.copy())
    return res, np.asarray(src, dtype=np.intp)


__all__ = ["MonitorPipeline", "PipelineCounters", "FieldArrays", "process_arrays"]
