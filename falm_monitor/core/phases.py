"""Guidance phases: what a phase message names, where it applies, when it changes.

The rules the streaming pipeline (:func:`~falm_monitor.core.pipeline.on_phase`),
the batch path (:func:`~falm_monitor.core.pipeline_batch.estimate`) and the
calibration (which floor each nominal sample was under) share:

* a payload that differs from the last one is a change (:func:`is_change`; the
  first message only sets the phase);
* a phase message applies from the first sample released after it
  (:func:`phase_starts`: a sample released at position ``p`` was decided before
  message ``p``);
* a phase is named by the text of its std_msgs/String payload (:func:`phase_name`);
* after a change nothing alarms for ``phase_settle_s`` from the change's first
  sample (:func:`settle_mask`); a change starts no
  settling of its own when it comes within ``phase_settle_s`` of the change before it
  (``estimator.state.starts_settling``): a storm of changes is quiet for at most
  ``phase_settle_s`` from its first.
"""

from __future__ import annotations

import numpy as np

from ..adapters.cdr import cdr_string, without_header
from ..estimator.state import starts_settling


def is_change(last: bytes | None, payload: bytes) -> bool:
    """Whether ``payload`` changes the phase after ``last`` (None: the first message)."""
    return last is not None and payload != last


def comparable(payload, header: bool) -> bytes:
    """Return the bytes a phase message is compared by: without its Header (``header``)."""
    return without_header(payload) if header else bytes(payload)


def phase_name(payload: bytes) -> str | None:
    """Return the text of a CDR std_msgs/String payload (None: not one)."""
    raw = bytes(payload)
    if len(raw) < 9 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    got = cdr_string(raw, 0, "<" if raw[1] == 1 else ">", len(raw))
    return None if got is None else got[0]


def phase_starts(seq: np.ndarray, phase_seq) -> np.ndarray:
    """Return the row of the first sample each phase message applies to.

    ``seq``: the samples' release positions (ascending); ``phase_seq``: the phase
    messages' arrival numbers.
    """
    return np.searchsorted(np.asarray(seq), np.asarray(phase_seq, dtype=np.int64), side="right")


def sample_phases(seq: np.ndarray, phase: list, header: bool = False
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Return each sample's phase name and the rows where a phase change starts.

    A name is None before the first message and for a payload that is not a String.
    ``seq``: the samples' release positions; ``phase``: the (arrival number, payload)
    of the phase messages, in arrival order.
    """
    names = np.full(len(seq), None, dtype=object)
    changes = []
    last = None
    for (_, raw), b in zip(phase, phase_starts(seq, [s for s, _ in phase]).tolist()):
        payload = comparable(raw, header)
        if is_change(last, payload) and b < len(seq):
            changes.append(b)
        names[b:] = phase_name(payload)
        last = payload
    return names, np.asarray(changes, dtype=np.intp)


def settle_mask(t: np.ndarray, changes: np.ndarray, settle_s: float) -> np.ndarray:
    """Return the samples within ``settle_s`` of a settling phase change's first sample.

    A change settles unless it comes within ``settle_s`` of the change before it
    (:func:`~falm_monitor.estimator.state.starts_settling`).
    """
    t = np.asarray(t, dtype=float)
    out = np.zeros(len(t), dtype=bool)
    before = -np.inf
    for b in np.asarray(changes).tolist():
        if starts_settling(float(t[b]), before, settle_s):
            out |= (t >= t[b]) & (t < t[b] + settle_s)
        before = float(t[b])
    return out
