"""The pipeline's vectorised twin, the replay's path: the same rules on arrays.

:func:`process_arrays` takes one chunk of messages in arrival order (state and
reference :class:`~falm_monitor.conversion.FieldArrays`, transforms as
:class:`TfArrays`, phase messages) and gives the indicator sequence the
streaming :class:`~falm_monitor.pipeline.MonitorPipeline` would have given
message by message; the pipeline's state (references, transforms, estimator,
counters) is left as the streaming path would have left it, so chunks can
follow each other, and a chunk the vectorised rules cannot take (references
out of stamp order, an online alignment still fitting) goes through the
streaming path. :func:`perturbations` (up to dX) and :func:`estimate` (the
estimator, phase changes in their places) are its two stages.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from .adapters import FrameTable
from .adapters.fields import Fields
from .conversion import NO_FIX, FieldArrays, convert, convert_batch
from .estimator import FLAG_NAMES, INDICATOR_NAMES, BatchResult, Indicators
from .pipeline import _AFTER, _BEFORE, _BEYOND, _NONE, _STALE, MonitorPipeline, PipelineCounters
from .reference import interpolate_batch, locate_batch


@dataclass
class TfArrays:
    """Transforms of many /tf and /tf_static messages, one row per transform."""

    seq: np.ndarray
    t: np.ndarray
    parent: list[str]
    child: list[str]
    trans: np.ndarray
    quat: np.ndarray
    static: np.ndarray

    @classmethod
    def empty(cls) -> TfArrays:
        return cls(np.zeros(0, np.int64), np.zeros(0), [], [], np.zeros((0, 3)),
                   np.zeros((0, 4)), np.zeros(0, bool))


def _feed_tf(pipe: MonitorPipeline, tf: TfArrays | None) -> None:
    if tf is None:
        return
    for k in range(len(tf.seq)):
        pipe.tf.add(tf.parent[k], tf.child[k], float(tf.t[k]), tuple(tf.trans[k].tolist()),
                    tuple(tf.quat[k].tolist()), bool(tf.static[k]), int(tf.seq[k]),
                    prune=False)


@dataclass
class Perturbations:
    """The dX stage of a chunk: each sample's stamp, dX, reference speed, source row.

    ``t`` (N,), ``dx`` (N, D) weighted perturbation vectors, ``speed`` (N,) the
    reference speed (None without a velocity), ``idx`` the state message behind
    each sample (index into the chunk's state arrays) and ``seq`` its arrival
    number (where phase changes fall).
    """

    t: np.ndarray
    dx: np.ndarray
    speed: np.ndarray | None
    idx: np.ndarray
    seq: np.ndarray


def perturbations(pipe: MonitorPipeline, state: FieldArrays, ref: FieldArrays,
                  tf: TfArrays | None = None) -> Perturbations | None:
    """Run a chunk up to dX with the vectorised path (counters updated).

    Returns None when the chunk must take the streaming path instead (references
    out of stamp order, the node's online alignment still fitting): nothing has
    been counted then.
    """
    m = match_arrays(pipe, state, ref, tf)
    if m is None:
        return None
    st, rf, idx = m
    if not len(idx):
        z = np.zeros(0)
        return Perturbations(z, np.zeros((0, pipe.perturbation.dim)), None,
                             np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.int64))
    dx = pipe.perturbation.vectors(st, rf)
    speed = np.sqrt(np.einsum("ij,ij->i", rf["vel"], rf["vel"])) if "vel" in rf else None
    pipe.counters.samples += len(idx)
    return Perturbations(st["t"], dx, speed, idx, state.seq[idx])


def estimate(pipe: MonitorPipeline, p: Perturbations, phase: list | None = None
             ) -> BatchResult | None:
    """Run the estimator over a chunk's perturbations, phase changes in their places.

    ``phase``: (arrival number, payload) of the chunk's phase messages; each is
    taken before the first sample that arrived after it. None when the chunk
    made no sample (the phase messages are still taken).
    """
    if not len(p.idx):
        for _, payload in phase or ():
            pipe.on_phase(payload)
        return None
    est = pipe.estimator
    if not phase:
        return est.update_batch(p.t, p.dx, p.speed)
    parts, a = [], 0
    for p_seq, payload in phase:
        b = int(np.searchsorted(p.seq, p_seq))
        if b > a:
            parts.append(est.update_batch(p.t[a:b], p.dx[a:b],
                                          None if p.speed is None else p.speed[a:b]))
        a = b
        pipe.on_phase(payload)
    if a < len(p.idx) or not parts:
        parts.append(est.update_batch(p.t[a:], p.dx[a:],
                                      None if p.speed is None else p.speed[a:]))
    return _join(parts)


def process_arrays(pipe: MonitorPipeline, state: FieldArrays, ref: FieldArrays,
                   tf: TfArrays | None = None, phase: list | None = None
                   ) -> tuple[BatchResult | None, np.ndarray]:
    """Run one chunk of messages through ``pipe`` with the vectorised path.

    :func:`perturbations` then :func:`estimate`. Returns the estimator's batch
    result over the samples this chunk produced and the index (into ``state``)
    of the state message behind each sample. The pipeline's streaming state
    (references, transforms, estimator, counters) is left as the streaming path
    would have left it, so chunks can follow each other. References out of stamp
    order (a bag loop) and the node's online alignment take the streaming path
    for the chunk: same rules, just slower.
    """
    p = perturbations(pipe, state, ref, tf)
    if p is None:
        return _process_streaming(pipe, state, ref, tf, phase)
    return estimate(pipe, p, phase), p.idx


def _join(parts: list[BatchResult]) -> BatchResult:
    cols = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
    return BatchResult(cols, [e for p in parts for e in p.events], parts[-1].counters)


def _history(ref: FieldArrays, rf_g: FieldArrays, rf_idx: np.ndarray, carried: list,
             buf) -> tuple:
    """Return the references a chunk's states may use: carried ones, then the chunk's.

    Returns (arrival numbers of the rejected references, number carried H,
    stamps T, field arrays R, field names).
    """
    # rejected references end the history: the good ones before each are not usable
    # (a TFMessage without the reference's child carries nothing, and is not one)
    rejected = np.ones(len(ref), dtype=bool)
    rejected[rf_idx] = False
    if ref.present is not None:
        rejected &= ~(ref.ok & ~ref.present)
    bad_seq = ref.seq[rejected]
    H = len(carried)
    T = np.concatenate([buf.times, rf_g.t]) if H else rf_g.t
    keys = ("pos", "vel", "quat", "rate", "arr")
    R = {}
    for k in keys:
        new = getattr(rf_g, k)
        if new is None:
            continue
        old = (np.array([getattr(f, k) for f in carried], dtype=float).reshape(H, -1) if H
               else np.zeros((0, new.shape[1])))
        R[k] = np.concatenate([old, new]) if H else new
    return bad_seq, H, T, R, keys


def _available(pipe: MonitorPipeline, T: np.ndarray, H: int, rf_g: FieldArrays,
               st_g: FieldArrays, bad_seq: np.ndarray) -> tuple:
    """Each state's references ``T[lo:m]`` (the rule of :mod:`falm_monitor.reference`).

    Those earlier in arrival order (below ``m``), after the last rejected one
    before it (``k_bad``: its position in ``bad_seq``, -1 for none), within
    ``reference_buffer_s`` of the newest. Returns (m, k_bad, lo).
    """
    ts = st_g.t
    m = H + np.searchsorted(rf_g.seq, st_g.seq, side="left")
    k_bad = np.searchsorted(bad_seq, st_g.seq, side="left") - 1
    b = (np.where(k_bad >= 0, H + np.searchsorted(rf_g.seq, bad_seq[np.maximum(k_bad, 0)],
                                                  side="left"), 0) if len(bad_seq)
         else np.zeros(len(st_g.seq), dtype=np.intp))
    keep = pipe.config.reference_buffer_s
    newest = T[np.maximum(m - 1, 0)] if len(T) else np.zeros(len(ts))
    lo = np.searchsorted(T, newest - keep, side="left") if len(T) else np.zeros(len(ts), int)
    lo = np.maximum(np.minimum(lo, np.maximum(m - 1, 0)), b)
    return m, k_bad, lo


def match_arrays(pipe: MonitorPipeline, state: FieldArrays, ref: FieldArrays,
                 tf: TfArrays | None = None):
    """Run the vectorised path up to dX: each usable state and its reference, one frame.

    Returns ``(state fields, reference fields, index into state)`` for the
    states that make a sample, with the counters updated; or None when this
    chunk must take the streaming path (the caller then does).
    """
    c = pipe.counters
    _claim_enu(pipe, state, ref)
    st_g, st_idx, st_why = convert_batch(state, pipe.specs["state"], pipe.enu, pipe.frames_table)
    rf_g, rf_idx, rf_why = convert_batch(ref, pipe.specs["reference"], pipe.enu,
                                         pipe.frames_table)
    tr = rf_g.t
    buf = pipe.references
    carried = list(buf.rows)
    monotone = len(tr) < 2 or bool(np.all(tr[1:] > tr[:-1]))
    if carried and len(tr) and not tr[0] > buf.times[-1]:
        monotone = False
    if not monotone or pipe.aligner is not None and not pipe.aligner.ready:
        return None
    _feed_tf(pipe, tf)
    c.n_state += len(state)
    c.n_reference += len(ref)
    _count_reasons(c, "state", st_why)
    _count_reasons(c, "reference", rf_why)
    bad_seq, H, T, R, keys = _history(ref, rf_g, rf_idx, carried, buf)
    ts = st_g.t
    m, k_bad, lo = _available(pipe, T, H, rf_g, st_g, bad_seq)
    loc, j0, j1, u = locate_batch(T, lo, m, ts, pipe.config.reference_timeout_s,
                                  pipe.config.max_extrapolation_s)
    none = loc == _NONE
    broken = (k_bad >= 0) | (buf.broken and not H)
    c.invalid_reference += int((none & broken).sum())
    c.no_reference += int((none & ~broken).sum())
    c.stale_reference += int((loc == _STALE).sum())
    c.beyond_extrapolation += int((loc == _BEYOND).sum())
    use = np.flatnonzero(loc < _STALE)
    _carry_references(pipe, T, R, rf_g, bad_seq, H, keys)
    if not len(use):
        return {}, {}, np.zeros(0, dtype=np.intp)
    rf_at = interpolate_batch(R, j0[use], j1[use], u[use], pipe.want)
    rf_at["t"] = ts[use]
    rf_at["frame"] = _frame_codes(rf_g.frame, j1[use] - H, carried, pipe.frames_table)
    st = {k: getattr(st_g, k)[use] for k in (*keys, "frame")
          if getattr(st_g, k) is not None}
    st["t"] = ts[use]
    if not pipe.alignment.identity:
        st["pos"], st["vel"], st["quat"] = pipe.alignment.apply_batch(
            st.get("pos"), st.get("vel"), st.get("quat"))
        st = {k: v for k, v in st.items() if v is not None}
    extrap = (loc[use] == _BEFORE) | ((loc[use] == _AFTER)
                                      & (ts[use] > T[np.maximum(m[use] - 1, 0)]))
    ok, why = pipe.frames.express_batch(st, rf_at, st_g.seq[use], pipe.frames_table.names)
    for name, n in why.items():
        setattr(c, name, getattr(c, name) + n)
    c.extrapolated += int((extrap & ok).sum())
    sel = np.flatnonzero(ok)
    pipe.tf.prune()
    st = {k: v[sel] for k, v in st.items()}
    rf_at = {k: v[sel] for k, v in rf_at.items()}
    return st, rf_at, st_idx[use[sel]]


def _claim_enu(pipe: MonitorPipeline, state: FieldArrays, ref: FieldArrays) -> None:
    """Claim the ENU origin: the first valid fix of either NavSatFix topic, in order."""
    cands = []
    for fa, role in ((state, "state"), (ref, "reference")):
        if pipe.specs[role].navsat and len(fa):
            t = fa.t if pipe.specs[role].use_header else fa.recv
            good = np.flatnonzero(fa.ok & (fa.status != NO_FIX) & np.isfinite(t)
                                  & np.isfinite(fa.pos).all(axis=1))
            cands.append((fa.seq[good], fa.pos[good]))
    pipe.enu.claim_first(cands)


def _count_reasons(c: PipelineCounters, role: str, why: Counter) -> None:
    for reason, n in why.items():
        if reason == "absent":
            if role == "state":
                c.absent_state += n
            else:
                c.absent_reference += n
            continue
        if role == "state":
            c.bad_state += n
        else:
            c.bad_reference += n
        c.count_reason(role, reason, n)


def _frame_codes(new_frames, rows: np.ndarray, carried: list[Fields], table: FrameTable
                 ) -> np.ndarray:
    """Frame code of each reference row (negative rows: carried references)."""
    if new_frames is None:
        return np.full(len(rows), -1, dtype=np.int32)
    out = np.empty(len(rows), dtype=np.int32)
    old = rows < 0
    if old.any():
        codes = np.array([table.code(f.frame) for f in carried], dtype=np.int32)
        out[old] = codes[rows[old] + len(carried)]
    out[~old] = new_frames[rows[~old]]
    return out


def _carry_references(pipe: MonitorPipeline, T: np.ndarray, R: dict, rf_g: FieldArrays,
                      bad_seq: np.ndarray, H: int, keys) -> None:
    """Leave the reference buffer as the streaming path would after this chunk."""
    buf = pipe.references
    last_good = int(rf_g.seq[-1]) if len(rf_g.seq) else -1
    last_bad = int(bad_seq[-1]) if len(bad_seq) else -1
    if last_bad > last_good or (last_bad >= 0 and not len(T)):
        buf.reject()
        return
    start = H + int(np.searchsorted(rf_g.seq, last_bad, side="right")) if last_bad >= 0 else 0
    if start >= len(T):
        return
    lo = max(int(np.searchsorted(T, T[-1] - pipe.config.reference_buffer_s, side="left")),
             start)
    names = pipe.frames_table.names
    carried = list(buf.rows)
    buf.clear()
    for r in range(lo, len(T)):
        if r < H:
            fr = carried[r].frame
        else:
            code = rf_g.frame[r - H] if rf_g.frame is not None else -1
            fr = names[code] if code >= 0 else ""
        buf.rows.append(Fields(float(T[r]), *(None if k not in R else tuple(R[k][r].tolist())
                                              for k in keys), frame=fr))
        buf.times.append(float(T[r]))
    buf.broken = False


def _process_streaming(pipe: MonitorPipeline, st: FieldArrays, ref: FieldArrays,
                       tf: TfArrays | None, phase: list | None = None
                       ) -> tuple[BatchResult | None, np.ndarray]:
    """Fallback of :func:`process_arrays`: interleave by arrival order, one at a time."""
    names = pipe.frames_table.names
    events = []
    for k in range(len(st)):
        events.append((int(st.seq[k]), 0, k))
    for k in range(len(ref)):
        events.append((int(ref.seq[k]), 1, k))
    if tf is not None:
        for k in range(len(tf.seq)):
            events.append((int(tf.seq[k]), 2, k))
    for k, (p_seq, _) in enumerate(phase or ()):
        events.append((int(p_seq), 3, k))
    events.sort()
    rows: list[Indicators] = []
    src: list[int] = []
    c = pipe.counters
    for _, kind, k in events:
        if kind == 3:
            pipe.on_phase(phase[k][1])
            continue
        if kind == 2:
            pipe.tf.add(tf.parent[k], tf.child[k], float(tf.t[k]),
                        tuple(tf.trans[k].tolist()), tuple(tf.quat[k].tolist()),
                        bool(tf.static[k]), int(tf.seq[k]))
            continue
        fa = st if kind == 0 else ref
        role = "state" if kind == 0 else "reference"
        f, recv = fa.row(k, names)
        if not fa.ok[k]:
            f, reason = None, "malformed"
        else:
            f, reason = convert(f, recv, pipe.specs[role], pipe.enu)
        if kind == 1:
            c.n_reference += 1
            pipe.add_reference(f, reason)
            continue
        c.n_state += 1
        if f is None:
            if reason == "absent":
                c.absent_state += 1
            else:
                c.bad_state += 1
                c.count_reason("state", reason)
            continue
        ind = pipe.add_state(f)
        if ind is not None:
            rows.append(ind)
            src.append(k)
    if not rows:
        return None, np.zeros(0, dtype=np.intp)
    cols = {"t": np.array([r.t for r in rows]), "accepted": np.ones(len(rows), dtype=bool)}
    for name in INDICATOR_NAMES:
        cols[name] = np.array([getattr(r, name) for r in rows],
                              dtype=bool if name in FLAG_NAMES else float)
    res = BatchResult(cols, pipe.estimator.pop_events(), pipe.estimator.counters.copy())
    return res, np.asarray(src, dtype=np.intp)



__all__ = ["FieldArrays", "Perturbations", "TfArrays", "estimate", "match_arrays",
           "perturbations", "process_arrays"]
