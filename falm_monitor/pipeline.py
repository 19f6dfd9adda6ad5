"""The ROS-free monitor pipeline: state/reference messages in, indicators out.

The node and the replay both run this; neither holds math of its own.

Streaming (:class:`MonitorPipeline`, the node): ``on_reference`` converts and
buffers a reference; ``on_tf`` feeds the transform buffer; ``on_state``
converts the state, finds its reference (:mod:`falm_monitor.reference`),
expresses both in one frame (:mod:`falm_monitor.frames`), forms ``dX``
(:class:`~falm_monitor.adapters.Perturbation`) and feeds the
:class:`~falm_monitor.estimator.TransientEstimator`.

Vectorised (:func:`process_arrays`, the replay): the same rules on arrays of
fields in arrival order, giving the same indicator sequence; the pipeline's
streaming state is left as the streaming path would have left it, so chunks
can follow each other.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, fields

import numpy as np

from .adapters import AdapterError, CdrExtractor, FrameTable, Perturbation, fields_from_msg
from .adapters.cdr import ABSENT_FIELDS, without_header
from .adapters.fields import Fields
from .align import NO_ALIGNMENT, Alignment
from .config import MonitorConfig
from .conversion import (
    FIELD_OF,
    NO_FIX,
    EnuOrigin,
    FieldArrays,
    RoleSpec,
    convert,
    convert_batch,
)
from .estimator import FLAG_NAMES, INDICATOR_NAMES, BatchResult, Indicators, TransientEstimator
from .frames import FrameRule
from .reference import Loc, ReferenceBuffer, interpolate, interpolate_batch, locate, locate_batch
from .tf import TfBuffer

_INSIDE, _BEFORE, _AFTER, _STALE, _BEYOND, _NONE = (Loc.INSIDE, Loc.BEFORE, Loc.AFTER,
                                                   Loc.STALE, Loc.BEYOND, Loc.NONE)


@dataclass
class PipelineCounters:
    """What happened to the messages (the estimator counts the samples it gets).

    Every state message is counted once in ``n_state`` and ends in exactly one
    of: ``samples`` (given to the estimator), ``bad_state`` (rejected by the
    conversion rule; reasons in ``bad_state_reasons``), ``absent_state`` (a
    TFMessage without the state's child frame), ``aligning`` (the node's
    alignment was still being fitted), ``no_reference``, ``invalid_reference``
    (none since a rejected reference), ``stale_reference``,
    ``beyond_extrapolation``, ``no_transform`` (TF could not relate the frames
    at that stamp) or ``frame_mismatch`` (different frames, nothing relates
    them). ``extrapolated`` counts the samples whose reference was extrapolated.
    """

    n_state: int = 0
    n_reference: int = 0
    samples: int = 0
    bad_state: int = 0
    absent_state: int = 0
    aligning: int = 0
    no_reference: int = 0
    invalid_reference: int = 0
    stale_reference: int = 0
    beyond_extrapolation: int = 0
    no_transform: int = 0
    frame_mismatch: int = 0
    extrapolated: int = 0
    bad_reference: int = 0
    absent_reference: int = 0
    reference_duplicate: int = 0
    reference_backwards: int = 0
    bad_state_reasons: dict = field(default_factory=dict)
    bad_reference_reasons: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, int | dict]:
        return {f.name: (dict(getattr(self, f.name)) if isinstance(getattr(self, f.name), dict)
                         else getattr(self, f.name)) for f in fields(self)}

    def count_reason(self, role: str, reason: str, n: int = 1) -> None:
        d = self.bad_state_reasons if role == "state" else self.bad_reference_reasons
        d[reason] = d.get(reason, 0) + n

    def unmatched(self) -> dict[str, int]:
        """Return the state messages that made no sample, by reason."""
        keys = ("bad_state", "absent_state", "aligning", "no_reference", "invalid_reference",
                "stale_reference", "beyond_extrapolation", "no_transform", "frame_mismatch")
        return {k: getattr(self, k) for k in keys}


_LOC_COUNTER = {_STALE: "stale_reference", _BEYOND: "beyond_extrapolation"}


class MonitorPipeline:
    """Streaming pipeline of one monitor (see the module docstring for the rules).

    Args:
        config: the monitor configuration (topics' types, components, weights,
            frames, estimator parameters).
        alignment: a fitted transform applied to every state (the replay fits it
            beforehand; the node fits it online, :class:`falm_monitor.frames.OnlineAligner`).
    """

    def __init__(self, config: MonitorConfig | None = None,
                 alignment: Alignment = NO_ALIGNMENT) -> None:
        self.config = c = config if config is not None else MonitorConfig()
        self.perturbation = Perturbation(c)
        self.estimator = TransientEstimator(c.estimator)
        self.counters = PipelineCounters()
        self.warnings: list[str] = []
        self.specs = {r: RoleSpec.of(c, r) for r in ("state", "reference")}
        self.references = ReferenceBuffer(c.reference_buffer_s)
        self.tf = TfBuffer(c.tf_tolerance_s, c.tf_buffer_s)
        self.frames_table = FrameTable()
        self.enu = EnuOrigin()
        self.frames = FrameRule(c, self.tf)
        self.alignment = alignment
        self.aligner = None  # the node's OnlineAligner, when it fits one
        self.last_reason = ""  # why the last state made no sample ('' if it made one)
        self.last_stamp: dict[str, float | None] = {"state": None, "reference": None}
        self.phase: bytes | None = None  # the last phase message's payload
        self.phase_header = False  # phase messages start with a Header (left out)
        self.phase_changes = 0
        self.phase_messages = 0
        # the node's raw subscriptions read CDR bytes with the replay's own layouts
        self.extractors = {r: CdrExtractor(sp.msgtype, self.perturbation.indices, sp.tf_child,
                                           self.frames_table) for r, sp in self.specs.items()}
        self._idx = self.perturbation.indices
        for role, spec in self.specs.items():
            if c.time_source == "header" and not spec.use_header:
                self.warnings.append(f"{role} type {spec.msgtype} has no header: its samples "
                                     "are stamped with receive time")
        # which reference fields to interpolate: the perturbation's (velocity always,
        # for alpha_norm's speed)
        self.want = frozenset(FIELD_OF[k] for k in c.components) | {"vel"}

    # -- inputs ------------------------------------------------------------------------
    def _convert(self, msg, role: str, recv_t: float) -> tuple[Fields | None, str]:
        spec = self.specs[role]
        try:
            f = fields_from_msg(msg, spec.msgtype, self._idx, spec.tf_child)
        except (AdapterError, AttributeError, TypeError, ValueError):
            return None, "malformed"
        return convert(f, recv_t, spec, self.enu)

    def _convert_raw(self, raw, role: str, recv_t: float) -> tuple[Fields | None, str]:
        f = self.extractors[role].extract_one(raw)
        if f is None:
            return None, "malformed"
        if f is ABSENT_FIELDS:
            return None, "absent"
        self.last_stamp[role] = f.t
        return convert(f, recv_t, self.specs[role], self.enu)

    def on_reference(self, msg, recv_t: float) -> None:
        """Convert and buffer one reference message received at ``recv_t`` (s)."""
        self.counters.n_reference += 1
        self.add_reference(*self._convert(msg, "reference", recv_t))

    def on_reference_raw(self, raw: bytes, recv_t: float) -> None:
        """:meth:`on_reference` for a CDR-serialised message (the node's raw subscription)."""
        self.counters.n_reference += 1
        self.add_reference(*self._convert_raw(raw, "reference", recv_t))

    def add_reference(self, f: Fields | None, reason: str = "") -> None:
        """Buffer converted reference fields, or a rejection (``f`` None with its reason)."""
        c = self.counters
        if f is None:
            if reason == "absent":
                c.absent_reference += 1
                return
            c.bad_reference += 1
            c.count_reason("reference", reason)
            self.references.reject()
            return
        what = self.references.add(f)
        if what:
            setattr(c, what, getattr(c, what) + 1)

    def on_phase(self, payload: bytes) -> bool:
        """Take a message of the phase topic; return whether it changes the phase.

        A payload that differs from the last one is a guidance phase change (the
        first message only sets the phase); with ``phase_header`` the header (its
        stamp changes every message) is left out of the comparison. On a change
        the estimator restarts its window at the next sample and nothing alarms
        for ``phase_settle_s``.
        """
        self.phase_messages += 1
        payload = without_header(payload) if self.phase_header else bytes(payload)
        changed = self.phase is not None and payload != self.phase
        self.phase = payload
        if changed:
            self.phase_changes += 1
            self.estimator.phase_change()
        return changed

    def on_tf(self, msg, static: bool = False) -> None:
        """Feed the transforms of one tf2_msgs/TFMessage (from /tf or /tf_static)."""
        for tr in msg.transforms:
            s = tr.header.stamp
            x = tr.transform
            self.tf.add(tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"),
                        s.sec + s.nanosec * 1e-9,
                        (x.translation.x, x.translation.y, x.translation.z),
                        (x.rotation.x, x.rotation.y, x.rotation.z, x.rotation.w), static)

    def on_state(self, msg, recv_t: float) -> Indicators | None:
        """Process one state message; return its indicators, or None (counted)."""
        self.counters.n_state += 1
        return self._state(*self._convert(msg, "state", recv_t))

    def on_state_raw(self, raw: bytes, recv_t: float) -> Indicators | None:
        """:meth:`on_state` for a CDR-serialised message (the node's raw subscription)."""
        self.counters.n_state += 1
        return self._state(*self._convert_raw(raw, "state", recv_t))

    def _state(self, f: Fields | None, reason: str) -> Indicators | None:
        if f is None:
            c = self.counters
            if reason == "absent":
                c.absent_state += 1
                self.last_reason = "absent_state"
            else:
                c.bad_state += 1
                c.count_reason("state", reason)
                self.last_reason = f"bad_state ({reason})"
            return None
        return self.add_state(f)

    def reference_at(self, t: float) -> tuple[Fields | None, Loc]:
        """Return the reference at ``t`` by the rules of :mod:`falm_monitor.reference`."""
        buf = self.references
        loc, i0, i1, u = locate(buf.times, t, self.config.reference_timeout_s,
                                self.config.max_extrapolation_s)
        if loc >= _STALE:
            return None, loc
        rows = buf.rows
        return interpolate(rows[i0], rows[i1], u, t, self.want), loc

    def add_state(self, f: Fields) -> Indicators | None:
        """Process converted state fields (used by on_state and the replay's fallback)."""
        c = self.counters
        r, loc = self.reference_at(f.t)
        if r is None:
            if loc is _NONE:
                name = "invalid_reference" if self.references.broken else "no_reference"
            else:
                name = _LOC_COUNTER[loc]
            return self._unmatched(name)
        if self.aligner is not None and not self.aligner.ready:
            self.aligner.add(f, r)
            if self.aligner.ready:
                self.alignment = self.aligner.alignment
            return self._unmatched("aligning")
        if not self.alignment.identity:
            f.pos, f.vel, f.quat = self.alignment.apply(f.pos, f.vel, f.quat)
        pair = self.frames.express(f, r)
        if isinstance(pair, str):
            return self._unmatched(pair)
        s_f, r_f = pair
        if loc is _BEFORE or loc is _AFTER and f.t > self.references.times[-1]:
            c.extrapolated += 1
        dx = self.perturbation.vector(s_f, r_f)
        speed = None
        if r.vel is not None:
            v = r.vel
            speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        c.samples += 1
        self.last_reason = ""
        return self.estimator.update(f.t, dx, speed)

    def _unmatched(self, name: str) -> None:
        setattr(self.counters, name, getattr(self.counters, name) + 1)
        self.last_reason = name
        return None

    def reset(self) -> None:
        """Forget references, transforms and the window (time jumped: sim reset, bag loop)."""
        self.references.clear()
        self.references.broken = False
        self.tf = TfBuffer(self.config.tf_tolerance_s, self.config.tf_buffer_s)
        self.frames = FrameRule(self.config, self.tf)
        self.estimator.reset()


# -- vectorised twin ---------------------------------------------------------------------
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
    # rejected references end the history: the good ones before each are not usable
    # (a TFMessage without the reference's child carries nothing, and is not one)
    rejected = np.ones(len(ref), dtype=bool)
    rejected[rf_idx] = False
    if ref.present is not None:
        rejected &= ~(ref.ok & ~ref.present)
    bad_seq = ref.seq[rejected]
    H = len(carried)
    T = np.concatenate([buf.times, tr]) if H else tr
    keys = ("pos", "vel", "quat", "rate", "arr")
    R = {}
    for k in keys:
        new = getattr(rf_g, k)
        if new is None:
            continue
        old = (np.array([getattr(f, k) for f in carried], dtype=float).reshape(H, -1) if H
               else np.zeros((0, new.shape[1])))
        R[k] = np.concatenate([old, new]) if H else new
    ts = st_g.t
    # references available to each state: those earlier in arrival order, after the
    # last rejected one before it, within reference_buffer_s of the newest
    m = H + np.searchsorted(rf_g.seq, st_g.seq, side="left")
    k_bad = np.searchsorted(bad_seq, st_g.seq, side="left") - 1
    b = (np.where(k_bad >= 0, H + np.searchsorted(rf_g.seq, bad_seq[np.maximum(k_bad, 0)],
                                                  side="left"), 0) if len(bad_seq)
         else np.zeros(len(st_g.seq), dtype=np.intp))
    keep = pipe.config.reference_buffer_s
    newest = T[np.maximum(m - 1, 0)] if len(T) else np.zeros(len(ts))
    lo = np.searchsorted(T, newest - keep, side="left") if len(T) else np.zeros(len(ts), int)
    lo = np.maximum(np.minimum(lo, np.maximum(m - 1, 0)), b)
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


__all__ = ["FieldArrays", "MonitorPipeline", "Perturbations", "PipelineCounters", "TfArrays",
           "estimate", "match_arrays", "perturbations", "process_arrays"]
