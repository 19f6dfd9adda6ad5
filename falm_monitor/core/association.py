"""The time-association rule: when a state is compared, and with which reference.

Stated once here, applied by the node (one message at a time,
:class:`HeldStates` inside :class:`~falm_monitor.core.pipeline.MonitorPipeline`)
and by the replay (on arrays, :func:`release_positions`); the pattern of
tf2's message filter and of message_filters' synchronisers: hold a message
until the data it needs has arrived.

1. **Hold.** A state is held until the reference stream has *passed its
   stamp*: a reference stamped at or after it has arrived. It is then compared
   with the reference interpolated at its own stamp
   (:func:`falm_monitor.core.reference.locate`); a causal monitor that compared it
   at once could only extrapolate the reference from the past, which on a slow
   or late reference (a localiser at 1 Hz, a pose arriving 0.4 s after its
   stamp) is wrong by the vehicle's motion over the lag.
2. **Wait at most** ``reference_wait_s`` (bounded by ``window_s``, see
   :func:`wait_of`) on the monitor's clock (:class:`Clock`). When the wait
   runs out the state is decided with the references it has: extrapolated
   within ``max_extrapolation_s``, or rejected and counted by reason
   (``beyond_extrapolation``, ``stale_reference``, ...).
3. **In order.** Held states leave in the order they arrived (first in, first
   out), so the estimator sees the samples in arrival order; a state behind a
   held one waits for it.
4. **The history ends.** A reference that ends the history (rejected, or
   stamped before the newest: a loop) and the end of a log first decide every
   held state with the references before it; no comparison spans them.

The clock: the node measures the wait in receive time (:attr:`Clock.RECEIVE`),
so a sample's extra latency, and so the alarm's, is at most the wait. The
replay measures it on the reference's stamps (:attr:`Clock.STAMP`: a held
state expires when a reference stamped more than the wait after it arrives),
so the recording's transport lag and any ``--time-offset`` inside the overlap
give the same comparison as interpolating the reference at the state stamps.
The two agree whenever the node's wait covers the reference's lag.
"""

from __future__ import annotations

import math
from collections import deque
from enum import Enum

import numpy as np

from ..adapters.fields import Fields

#: a release position beyond every message (the end of a log: decide what is held)
END = np.iinfo(np.int64).max


class Clock(str, Enum):
    """What the wait of rule 2 is measured on."""

    RECEIVE = "receive"  # the node: receive time of the messages (its own clock)
    STAMP = "stamp"  # the replay: the reference stream's stamps


def wait_of(reference_wait_s: float, window_s: float) -> float:
    """Return the wait in force: ``reference_wait_s``, at most ``window_s``.

    A sample held longer than the window would make the alarm later than the
    stretch of data it measures; the summary and /diagnostics print the value.
    """
    return min(float(reference_wait_s), float(window_s))


def lead_of(state_time_offset_s: float, reference_buffer_s: float) -> float:
    """Return how far ahead of the reference a state may be stamped and still be waited for.

    The stamp clock's bound on rule 1: a state stamped more than this after the
    newest reference when it arrives (``reference_buffer_s`` plus the configured
    ``state_time_offset_s``, which moves every state stamp on purpose) is an
    outlier stamp or a clock error. It is decided at the next reference instead
    of holding every state behind it (rule 3) until the reference reaches its
    stamp. The bound is the reference history kept: the states held behind such
    a state, up to that long, still find their references in the buffer, and a
    reference slower than that could not be interpolated anyway.
    """
    return abs(float(state_time_offset_s)) + float(reference_buffer_s)


def deadline(clock: Clock, t, recv, wait: float, newest=-math.inf, lead: float = math.inf):
    """Return the clock value after which a state stamped ``t``, received at ``recv``, expires.

    ``newest``: the newest reference stamp when it arrived (-inf: none in the
    current history); on the stamp clock a state more than ``lead``
    (:func:`lead_of`) ahead of it is due at once (-inf). Scalars or arrays
    alike (the streaming queue and the batch form share it).
    """
    if clock is Clock.RECEIVE:
        return recv + wait
    if isinstance(t, np.ndarray):
        with np.errstate(invalid="ignore"):
            ahead = (newest > -np.inf) & (t - newest > lead)
        return np.where(ahead, -np.inf, t + wait)
    return -math.inf if newest > -math.inf and t - newest > lead else t + wait


def is_ready(t: float, newest: float) -> bool:
    """Rule 1: the reference stream has passed stamp ``t`` (its newest stamp is ``newest``)."""
    return newest >= t


def is_expired(now: float, due: float) -> bool:
    """Rule 2: the wait of a state due at ``due`` has run out at clock ``now``."""
    return now > due


class HeldStates:
    """The states waiting for the reference (rules 1-3), in arrival order.

    Each entry is ``(fields, receive time, deadline)``. The queue only holds;
    the pipeline decides (it owns the reference buffer the decision needs).
    """

    __slots__ = ("clock", "lead", "queue", "wait")

    def __init__(self, wait: float, clock: Clock, lead: float = math.inf) -> None:
        self.wait = float(wait)
        self.lead = float(lead)
        self.clock = clock
        self.queue: deque[tuple[Fields, float, float]] = deque()

    def hold(self, f: Fields, recv: float, newest: float) -> None:
        """Queue a state; ``newest``: the newest reference stamp now (see :func:`deadline`)."""
        self.queue.append((f, recv, deadline(self.clock, f.t, recv, self.wait, newest,
                                             self.lead)))

    def __len__(self) -> int:
        return len(self.queue)

    def carry(self, entries: list[tuple[Fields, float, float]]) -> None:
        """Hold ``entries`` (fields, receive time, deadline) as the queue, in order.

        What the batch path leaves held after a chunk, as the streaming path would.
        """
        self.queue.clear()
        self.queue.extend(entries)


def release_positions(t: np.ndarray, arrival: np.ndarray, due: np.ndarray, T: np.ndarray,
                      ref_seq: np.ndarray, H: int, bad_seq: np.ndarray, seg_start: np.ndarray,
                      final: bool) -> tuple[np.ndarray, np.ndarray]:
    """Batch form of rules 1-4 on the stamp clock: where each held state is decided.

    Args:
        t: stamps of the states, in arrival (queue) order.
        arrival: each state's arrival position: it is in the queue from the
            position after its own message (``seq + 1``; carried states: the
            chunk's first position).
        due: each state's deadline (:func:`deadline`, stamp clock).
        T: stamps of the usable references, ascending: ``H`` carried from
            before the chunk, then the chunk's (arrival numbers ``ref_seq``).
        bad_seq: arrival numbers of the references that end the history.
        seg_start: for each state, the index (into ``T``) of the first reference
            of the history segment current at its arrival (after the last
            reference that ended the history).
        final: the log ends after this chunk (undecided states are decided at
            :data:`END`).

    Returns:
        Each state's release position ``p`` (decided after message ``p - 1``
        and before message ``p``; the references it may use are those that
        arrived before ``p``), non-decreasing (rule 3), -1 where the state is
        still held at the end of the chunk; and whether each one was held (not
        decided on arrival).
    """
    n_t = len(T)
    big = np.int64(END)
    ref_seq = ref_seq.astype(np.int64)

    def seq_of(idx: np.ndarray) -> np.ndarray:  # arrival number of reference idx, or END
        if not len(ref_seq):
            return np.full(len(idx), big)
        return np.where(idx < n_t, ref_seq[np.clip(idx - H, 0, len(ref_seq) - 1)], big)

    m_a = H + np.searchsorted(ref_seq, arrival, side="left")  # references at arrival
    j = np.searchsorted(T, t, side="left")  # the first reference at or after the stamp
    ready_now = (j < m_a) & (m_a > seg_start)
    # rule 1: after the first reference at or after the stamp that arrives after it
    ready = seq_of(np.maximum(j, m_a))
    p_ready = np.where(ready < big, ready + 1, big)
    # rule 2 (stamp clock): before the first reference stamped after the deadline
    p_exp = seq_of(np.maximum(np.searchsorted(T, due, side="right"), m_a))
    # rule 4: before the next reference that ends the history
    k = np.searchsorted(bad_seq, arrival, side="left")
    p_bad = (np.where(k < len(bad_seq), bad_seq[np.minimum(k, len(bad_seq) - 1)], big)
             if len(bad_seq) else np.full(len(t), big))
    own = np.where(ready_now, arrival, np.minimum(np.minimum(p_ready, p_exp), p_bad))
    pos = np.maximum.accumulate(own) if len(own) else own.astype(np.int64)
    pos = pos.astype(np.int64)
    # held: not ready on arrival, or an earlier state was still waiting then (rule 3)
    before = np.empty_like(pos)
    before[:1] = -1
    before[1:] = pos[:-1]
    held = ~ready_now | (before >= arrival)
    if not final:
        pos[pos == big] = -1
    return pos, held


__all__ = ["END", "Clock", "HeldStates", "deadline", "is_expired", "is_ready", "lead_of",
           "release_positions", "wait_of"]
