"""The association on arrays: which reference each state of a chunk is compared with.

:func:`match_arrays` is the batch form of the streaming pipeline's hold, wait and
decide (:mod:`falm_monitor.core.association`, on the stamp clock): it converts a
chunk's messages, releases the held states where the streaming queue would, locates
and interpolates the references, and carries over to the next chunk what the
streaming path would keep (references, held states, transforms, counters). Used by
:func:`falm_monitor.core.pipeline_batch.process_arrays`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..adapters import FrameTable
from ..adapters.fields import Fields
from .association import Clock, deadline, release_positions
from .conversion import NO_FIX, FieldArrays, TfArrays, convert_batch
from .pipeline_state import PipelineCounters, PipelineParams, PipelineState
from .reference import MAX_REFERENCES, Loc, interpolate_batch, locate_batch

_BEFORE, _AFTER, _STALE, _BEYOND, _NONE = (Loc.BEFORE, Loc.AFTER, Loc.STALE, Loc.BEYOND,
                                          Loc.NONE)


def _feed_tf(ps: PipelineState, pp: PipelineParams, tf: TfArrays | None) -> None:
    if tf is None:
        return
    for k in range(len(tf.seq)):
        ps.tf.add(tf.parent[k], tf.child[k], float(tf.t[k]), tuple(tf.trans[k].tolist()),
                    tuple(tf.quat[k].tolist()), bool(tf.static[k]), int(tf.seq[k]),
                    prune=False)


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


@dataclass
class Matched:
    """The vectorised path up to dX: the released states with their references, one frame.

    ``state`` and ``reference`` map field names to arrays (one row per sample),
    ``idx`` the state message behind each sample (index into the chunk's state
    arrays, -1 for a state held over from an earlier chunk), ``pos`` the
    position it was released at, ``recv`` its receive time (s).
    """

    state: dict
    reference: dict
    idx: np.ndarray
    pos: np.ndarray
    recv: np.ndarray


def _deadlines(ps: PipelineState, pp: PipelineParams,
               due: np.ndarray, t: np.ndarray, arrival: np.ndarray,
               seg_a: np.ndarray, T: np.ndarray, ref_seq: np.ndarray, H: int, n_h: int) -> None:
    """Set the chunk's states' deadlines in ``due``; the carried ones keep theirs.

    As the streaming queue does: from the newest reference of the current
    history at each state's arrival.
    """
    if n_h == len(due):
        return
    a = arrival[n_h:]
    m_a = H + np.searchsorted(ref_seq, a, side="left")  # references that had arrived
    have = m_a > seg_a[n_h:]
    newest = np.where(have, T[np.maximum(m_a - 1, 0)] if len(T) else -np.inf, -np.inf)
    due[n_h:] = deadline(Clock.STAMP, t[n_h:], None, pp.wait_s, newest, pp.lead_s)


def _queue(ps: PipelineState, pp: PipelineParams, st_g: FieldArrays, keys) -> tuple:
    """Return the association queue of a chunk: the states held over, then the chunk's.

    Returns (stamps, arrival positions, deadlines, receive times, field arrays,
    frame codes, chunk index, number carried); the chunk's deadlines are NaN
    here, set by :func:`_deadlines` once the references are known.
    """
    held = list(ps.held.queue)
    n_h = len(held)
    t = st_g.t
    arrival = st_g.seq + 1  # a state is in the queue from the position after it
    due = np.full(len(t), np.nan)
    recv = st_g.recv if st_g.recv is not None else np.zeros(len(t))
    fields = {k: getattr(st_g, k) for k in keys if getattr(st_g, k) is not None}
    frame = st_g.frame
    idx = np.arange(len(t), dtype=np.intp)
    if not n_h:
        return t, arrival, due, recv, fields, frame, idx, 0
    names = ps.frames_table
    ht = np.array([f.t for f, _, _ in held])
    fields = {k: np.concatenate([np.array([getattr(f, k) for f, _, _ in held],
                                          dtype=float).reshape(n_h, -1), v])
              for k, v in fields.items()}
    hframe = np.array([names.code(f.frame) for f, _, _ in held], dtype=np.int32)
    return (np.concatenate([ht, t]),
            np.concatenate([np.full(n_h, -1, np.int64), arrival]),
            np.concatenate([np.array([d for _, _, d in held]), due]),
            np.concatenate([np.array([r for _, r, _ in held]), recv]),
            fields,
            np.concatenate([hframe, frame]) if frame is not None else None,
            np.concatenate([np.full(n_h, -1, np.intp), idx]), n_h)


def _segment_start(pos: np.ndarray, bad_seq: np.ndarray, ref_seq: np.ndarray, H: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """First reference index of the history current at each position, and its rejection.

    Returns (start index into the stamps, position in ``bad_seq`` of the last
    rejection before the position, -1 for none).
    """
    k_bad = np.searchsorted(bad_seq, pos, side="left") - 1
    if not len(bad_seq):
        return np.zeros(len(pos), dtype=np.intp), k_bad
    start = np.where(k_bad >= 0, H + np.searchsorted(ref_seq, bad_seq[np.maximum(k_bad, 0)],
                                                     side="left"), 0)
    return start, k_bad


def _trim_cuts(ps: PipelineState, pp: PipelineParams, T: np.ndarray, H: int, rf_g: FieldArrays,
               st_g: FieldArrays) -> np.ndarray:
    """Return the running trim stamp after each of the chunk's references (trim_cut)."""
    if not len(rf_g):
        return np.zeros(0)
    t_prev = ps.t_state
    if len(st_g):
        cm = np.maximum(np.maximum.accumulate(st_g.t), t_prev)
        k = np.searchsorted(st_g.seq, rf_g.seq, side="left") - 1
        s_t = np.where(k >= 0, cm[np.maximum(k, 0)], t_prev)
    else:
        s_t = np.full(len(rf_g), t_prev)
    tr = T[H:]
    # reference.trim_cut on arrays: none drops out before the first state
    cut = np.where(s_t > tr, tr, s_t) - pp.config.reference_buffer_s
    cut[s_t == -np.inf] = -np.inf
    return np.maximum.accumulate(cut)


def match_arrays(ps: PipelineState, pp: PipelineParams, state: FieldArrays, ref: FieldArrays,
                 tf: TfArrays | None = None, final: bool = False) -> Matched | None:
    """Run the vectorised path up to dX: each released state and its reference, one frame.

    Returns the samples this chunk released (:class:`Matched`), with the
    counters updated and the states still held left in the pipeline's queue
    (decided when ``final``); or None when this chunk must take the streaming
    path instead (the caller then does; nothing was counted).
    """
    c = ps.counters
    buf = ps.references
    if (pp.clock is not Clock.STAMP or ps.aligner is not None and not ps.aligner.ready):
        return None
    st_g, st_idx, st_why = convert_batch(state, pp.specs["state"], ps.enu, ps.frames_table)
    rf_g, rf_idx, rf_why = convert_batch(ref, pp.specs["reference"], ps.enu,
                                         ps.frames_table)
    tr = rf_g.t
    carried = list(buf.rows)
    monotone = len(tr) < 2 or bool(np.all(tr[1:] > tr[:-1]))
    if carried and len(tr) and not tr[0] > buf.times[-1]:
        monotone = False
    if not monotone:
        return None
    _claim_enu(ps, pp, state, ref)
    _feed_tf(ps, pp, tf)
    c.n_state += len(state)
    c.n_reference += len(ref)
    _count_reasons(c, "state", st_why)
    _count_reasons(c, "reference", rf_why)
    bad_seq, H, T, R, keys = _history(ref, rf_g, rf_idx, carried, buf)
    was_broken = buf.broken  # before this chunk (the buffer is carried on below)
    floor0 = buf.floor_t
    # the association (falm_monitor.core.association): where each queued state is released
    qt, arrival, due, recv, qf, qframe, qidx, n_h = _queue(ps, pp, st_g, keys)
    seg_a, _ = _segment_start(arrival, bad_seq, rf_g.seq, H)
    _deadlines(ps, pp, due, qt, arrival, seg_a, T, rf_g.seq, H, n_h)
    pos, held = release_positions(qt, arrival, due, T, rf_g.seq, H, bad_seq, seg_a, final)
    c.held += int(held[n_h:].sum())
    cuts = _trim_cuts(ps, pp, T, H, rf_g, st_g)
    if len(st_g):
        ps.t_state = max(ps.t_state, float(st_g.t.max()))
    dec = np.flatnonzero(pos >= 0)
    _hold_rest(ps, pp, np.flatnonzero(pos < 0), qt, recv, due, qf, qframe, keys)
    _carry_references(ps, pp, T, R, rf_g, bad_seq, H, keys, cuts)
    empty = Matched({}, {}, np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.int64),
                    np.zeros(0))
    if not len(dec):
        return empty
    p = pos[dec]
    ts = qt[dec]
    m = H + np.searchsorted(rf_g.seq, p, side="left")  # the references that had arrived
    seg, k_bad = _segment_start(p, bad_seq, rf_g.seq, H)
    lo_trim = np.zeros(len(p), dtype=np.intp)
    new = m > H
    if len(cuts) and new.any():
        lo_trim[new] = np.searchsorted(T, cuts[m[new] - 1 - H], side="left")
    lo_trim = np.maximum(lo_trim, m - MAX_REFERENCES)
    lo = np.maximum(seg, np.minimum(lo_trim, np.maximum(m - 1, 0)))
    loc, j0, j1, u = locate_batch(T, lo, m, ts, pp.config.reference_timeout_s,
                                  pp.config.max_extrapolation_s)
    # never back across a rejected reference (reference.py): older than its history's start
    fresh = (k_bad >= 0) | (was_broken and not H)
    floor = np.where(fresh, T[np.minimum(seg, len(T) - 1)] if len(T) else np.inf, floor0)
    back = ts < floor
    loc = np.where(back, np.int8(_NONE), loc)
    newest = T[np.maximum(m - 1, 0)] if len(T) else np.full(len(p), -np.inf)
    ready = (m > lo) & (newest >= ts)
    c.wait_expired += int((~ready).sum())
    none = loc == _NONE
    broken = (k_bad >= 0) | (was_broken and not H) | back
    c.invalid_reference += int((none & broken).sum())
    c.no_reference += int((none & ~broken).sum())
    c.stale_reference += int((loc == _STALE).sum())
    c.beyond_extrapolation += int((loc == _BEYOND).sum())
    use = np.flatnonzero(loc < _STALE)
    if not len(use):
        return empty
    rf_at = interpolate_batch(R, j0[use], j1[use], u[use], pp.want)
    rf_at["t"] = ts[use]
    rf_at["frame"] = _frame_codes(rf_g.frame, j1[use] - H, carried, ps.frames_table)
    d_use = dec[use]
    st = {k: v[d_use] for k, v in qf.items()}
    if qframe is not None:
        st["frame"] = qframe[d_use]
    st["t"] = ts[use]
    if not ps.alignment.identity:
        st["pos"], st["vel"], st["quat"] = ps.alignment.apply_batch(
            st.get("pos"), st.get("vel"), st.get("quat"))
        st = {k: v for k, v in st.items() if v is not None}
    lu = loc[use]
    extrap = (lu == _BEFORE) | ((lu == _AFTER) & (ts[use] > newest[use]))
    ok, why = ps.frames.express_batch(st, rf_at, p[use], ps.frames_table.names)
    for name, n in why.items():
        setattr(c, name, getattr(c, name) + n)
    c.extrapolated += int((extrap & ok).sum())
    c.interpolated += int((~extrap & ok).sum())
    sel = np.flatnonzero(ok)
    ps.tf.prune()
    st = {k: v[sel] for k, v in st.items()}
    rf_at = {k: v[sel] for k, v in rf_at.items()}
    rows = d_use[sel]
    return Matched(st, rf_at, qidx[rows], p[use][sel], recv[rows])


def _hold_rest(ps: PipelineState, pp: PipelineParams,
               rest: np.ndarray, qt, recv, due, qf: dict, qframe,
               keys) -> None:
    """Leave the states still held in the pipeline's queue (as the streaming path would)."""
    names = ps.frames_table.names
    entries = []
    for r in rest.tolist():
        code = int(qframe[r]) if qframe is not None else -1
        f = Fields(float(qt[r]), *(None if k not in qf else tuple(qf[k][r].tolist())
                                   for k in keys), frame=names[code] if code >= 0 else "")
        entries.append((f, float(recv[r]), float(due[r])))
    ps.held.carry(entries)


def _claim_enu(ps: PipelineState, pp: PipelineParams,
               state: FieldArrays, ref: FieldArrays) -> None:
    """Claim the ENU origin: the first valid fix of either NavSatFix topic, in order."""
    cands = []
    for fa, role in ((state, "state"), (ref, "reference")):
        if pp.specs[role].navsat and len(fa):
            t = fa.t if pp.specs[role].use_header else fa.recv
            good = np.flatnonzero(fa.ok & (fa.status != NO_FIX) & np.isfinite(t)
                                  & np.isfinite(fa.pos).all(axis=1))
            cands.append((fa.seq[good], fa.pos[good]))
    ps.enu.claim_first(cands)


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


def _carry_references(ps: PipelineState, pp: PipelineParams,
                      T: np.ndarray, R: dict, rf_g: FieldArrays,
                      bad_seq: np.ndarray, H: int, keys, cuts: np.ndarray) -> None:
    """Leave the reference buffer as the streaming path would after this chunk."""
    buf = ps.references
    last_good = int(rf_g.seq[-1]) if len(rf_g.seq) else -1
    last_bad = int(bad_seq[-1]) if len(bad_seq) else -1
    if last_bad > last_good or (last_bad >= 0 and not len(T)):
        buf.reject()
        return
    start = H + int(np.searchsorted(rf_g.seq, last_bad, side="right")) if last_bad >= 0 else 0
    if start >= len(T) or not len(cuts):
        return
    lo = max(int(np.searchsorted(T, cuts[-1], side="left")), len(T) - MAX_REFERENCES, start)
    # the history after a rejection starts at T[start]
    floor = float(T[start]) if last_bad >= 0 or buf.broken else None
    names = ps.frames_table.names
    carried = list(buf.rows)
    rows = []
    for r in range(lo, len(T)):
        if r < H:
            fr = carried[r].frame
        else:
            code = rf_g.frame[r - H] if rf_g.frame is not None else -1
            fr = names[code] if code >= 0 else ""
        rows.append(Fields(float(T[r]), *(None if k not in R else tuple(R[k][r].tolist())
                                          for k in keys), frame=fr))
    buf.carry(rows, floor)
    if pp.clock is Clock.STAMP:
        ps.now = float(T[-1])


__all__ = ["Matched", "match_arrays"]
