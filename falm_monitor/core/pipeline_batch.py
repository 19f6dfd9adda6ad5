"""The pipeline's vectorised twin, the replay's path: the same rules on arrays.

:func:`process_arrays` takes one chunk of messages in arrival order (state and
reference :class:`~falm_monitor.core.conversion.FieldArrays`, transforms as
:class:`TfArrays`, phase messages) and gives the indicator sequence the
streaming :class:`~falm_monitor.core.pipeline.MonitorPipeline` (on the stamp clock
of :mod:`falm_monitor.core.association`) would have given message by message; the
pipeline's state (references, held states, transforms, estimator, counters) is
left as the streaming path would have left it, so chunks can follow each
other (states still held at the end of a chunk wait in the pipeline's queue
for the next; ``final=True`` decides them, the end of a log), and a chunk the
vectorised rules cannot take (references out of stamp order, an online
alignment still fitting, the receive clock) goes through the streaming path.
:func:`perturbations` (up to dX) and :func:`estimate` (the estimator, phase
changes in their places) are its two stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..estimator import FLAG_NAMES, INDICATOR_NAMES, BatchResult, Indicators
from ..estimator.state import thresholds
from . import pipeline as streaming
from .conversion import FieldArrays, TfArrays, convert
from .matching import Matched, match_arrays
from .phases import phase_starts
from .pipeline_state import PipelineParams, PipelineState


@dataclass
class Perturbations:
    """The dX stage of a chunk: each sample's stamp, dX, reference speed, source row.

    ``t`` (N,), ``dx`` (N, D) weighted perturbation vectors, ``speed`` (N,) the
    reference speed (None without a velocity), ``idx`` the state message behind
    each sample (index into the chunk's state arrays; -1 for a state held over
    from an earlier chunk), ``seq`` the position it was released at (where phase
    changes fall) and ``recv`` its state message's receive time (s).
    """

    t: np.ndarray
    dx: np.ndarray
    speed: np.ndarray | None
    idx: np.ndarray
    seq: np.ndarray
    recv: np.ndarray


def perturbations(ps: PipelineState, pp: PipelineParams, state: FieldArrays, ref: FieldArrays,
                  tf: TfArrays | None = None, final: bool = False) -> Perturbations | None:
    """Run a chunk up to dX with the vectorised path (counters updated).

    ``final``: the log ends with this chunk (the held states are decided).
    Returns None when the chunk must take the streaming path instead (references
    out of stamp order, the node's online alignment still fitting, the receive
    clock): nothing has been counted then.
    """
    m = match_arrays(ps, pp, state, ref, tf, final)
    if m is None:
        return None
    if not len(m.idx):
        z = np.zeros(0)
        return Perturbations(z, np.zeros((0, pp.perturbation.dim)), None,
                             np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.int64), z)
    st, rf = m.state, m.reference
    dx = pp.perturbation.vectors(st, rf)
    speed = np.sqrt(np.einsum("ij,ij->i", rf["vel"], rf["vel"])) if "vel" in rf else None
    ps.counters.samples += len(m.idx)
    return Perturbations(st["t"], dx, speed, m.idx, m.pos, m.recv)


def estimate(ps: PipelineState, pp: PipelineParams, p: Perturbations, phase: list | None = None
             ) -> BatchResult | None:
    """Run the estimator over a chunk's perturbations, phase changes in their places.

    ``phase``: (arrival number, payload) of the chunk's phase messages; each is
    taken before the first sample released after it (core.phases.phase_starts).
    None when the chunk made no sample (the phase messages are still taken).
    """
    if not len(p.idx):
        for _, payload in phase or ():
            streaming.on_phase(ps, pp, payload)
        return None
    est = ps.estimator
    if not phase:
        return est.update_batch(p.t, p.dx, p.speed)
    parts, a = [], 0
    starts = phase_starts(p.seq, [s for s, _ in phase]).tolist()
    for (_, payload), b in zip(phase, starts):
        if b > a:
            parts.append(est.update_batch(p.t[a:b], p.dx[a:b],
                                          None if p.speed is None else p.speed[a:b]))
        a = b
        streaming.on_phase(ps, pp, payload)
    if a < len(p.idx) or not parts:
        parts.append(est.update_batch(p.t[a:], p.dx[a:],
                                      None if p.speed is None else p.speed[a:]))
    return _join(parts)


def process_arrays(ps: PipelineState, pp: PipelineParams, state: FieldArrays, ref: FieldArrays,
                   tf: TfArrays | None = None, phase: list | None = None, final: bool = False
                   ) -> tuple[BatchResult | None, np.ndarray]:
    """Run one chunk of messages through the pipeline ``ps``/``pp`` with the vectorised path.

    :func:`perturbations` then :func:`estimate`. Returns the estimator's batch
    result over the samples this chunk released and the receive time (s) of the
    state message behind each sample. The pipeline's streaming state
    (references, held states, transforms, estimator, counters) is left as the
    streaming path would have left it, so chunks can follow each other; with
    ``final`` the states still held are decided (the log ends). References out
    of stamp order (a bag loop), the node's online alignment and the receive
    clock take the streaming path for the chunk: same rules, just slower.
    """
    p = perturbations(ps, pp, state, ref, tf, final)
    if p is None:
        return _process_streaming(ps, pp, state, ref, tf, phase, final)
    return estimate(ps, pp, p, phase), p.recv


def _join(parts: list[BatchResult]) -> BatchResult:
    cols = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
    floor = (None if any(p.log_floor is None for p in parts)
             else np.concatenate([p.log_floor for p in parts]))
    return BatchResult(cols, [e for p in parts for e in p.events], parts[-1].counters, floor)


def _process_streaming(ps: PipelineState, pp: PipelineParams, st: FieldArrays, ref: FieldArrays,
                       tf: TfArrays | None, phase: list | None = None, final: bool = False
                       ) -> tuple[BatchResult | None, np.ndarray]:
    """Fallback of :func:`process_arrays`: interleave by arrival order, one at a time."""
    names = ps.frames_table.names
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
    floors: list[float] = []  # the floor in force as each row was released (phase_floors)
    by_phase = bool(ps.estimator.params.phase_alarm)
    c = ps.counters
    with streaming.receive_times(ps) as recvs:  # the receive time of each released sample
        for _, kind, k in events:
            if by_phase:  # the rows the last message released, under the floor it left
                floors += [_log_floor(ps)] * (len(rows) - len(floors))
            if kind == 3:
                streaming.on_phase(ps, pp, phase[k][1])
                continue
            if kind == 2:
                ps.tf.add(tf.parent[k], tf.child[k], float(tf.t[k]),
                            tuple(tf.trans[k].tolist()), tuple(tf.quat[k].tolist()),
                            bool(tf.static[k]), int(tf.seq[k]))
                continue
            fa = st if kind == 0 else ref
            role = "state" if kind == 0 else "reference"
            f, recv = fa.row(k, names)
            if not fa.ok[k]:
                f, reason = None, "malformed"
            else:
                f, reason = convert(f, recv, pp.specs[role], ps.enu)
            if kind == 1:
                c.n_reference += 1
                rows += streaming.add_reference(ps, pp, f, reason, recv)
                continue
            c.n_state += 1
            rows += streaming.add_state(ps, pp, f, reason, recv)
        if by_phase:
            floors += [_log_floor(ps)] * (len(rows) - len(floors))
        if final:
            rows += streaming.flush(ps, pp)
        if by_phase:
            floors += [_log_floor(ps)] * (len(rows) - len(floors))
    if not rows:
        return None, np.zeros(0)
    cols = {"t": np.array([r.t for r in rows]), "accepted": np.ones(len(rows), dtype=bool)}
    for name in INDICATOR_NAMES:
        cols[name] = np.array([getattr(r, name) for r in rows],
                              dtype=bool if name in FLAG_NAMES else float)
    res = BatchResult(cols, ps.estimator.pop_events(), ps.estimator.counters.copy(),
                      np.array(floors) if by_phase else None)
    return res, np.array(recvs)


def _log_floor(ps: PipelineState) -> float:
    est = ps.estimator
    return thresholds(est.state, est.params).log_floor


__all__ = ["FieldArrays", "Matched", "Perturbations", "TfArrays", "estimate", "match_arrays",
           "perturbations", "process_arrays"]
