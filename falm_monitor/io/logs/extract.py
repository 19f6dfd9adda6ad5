"""The adapter stage: a log's messages as stored, to the pipeline's field arrays.

A source (:mod:`.source`) yields what it stores, sorted by role; this stage reads
from it the fields the monitor compares, by the configuration: the roles' types
and TF child frames, the perturbation's elements and the frame-name codes the
pipeline shares (:class:`Extraction`, built once per replay). Each kind of raw
role has its decoder (:data:`DECODERS`): CDR bytes through the replay's own
layouts (:class:`~falm_monitor.adapters.CdrExtractor`), a ULog's columns by the
compared group (:data:`.ulog.PAIRS`). The transforms are parsed here too, so the
probe's start of the TF tree and the replay's chunks read them by one rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

from ...adapters import CdrExtractor, FrameTable, parse_tf_message
from ...config import MonitorConfig
from ...core.conversion import FieldArrays, TfArrays
from ...core.tf import TfBuffer
from ...errors import InputError
from .source import Chunk, RawChunk, RawMessages, RawRole, RawTf, UlogColumns
from .ulog import LOCAL_FRAME, PAIRS, group_of

ROLES = ("state", "reference")


class Extraction:
    """What the monitor reads of each role (module docstring).

    Args:
        config: the resolved configuration (the log's types,
            :func:`~.resolve.resolve`).
        frames: the frame-name codes the fields are read with (the pipeline's).
        indices: the perturbation's elements of an array-typed message.
    """

    def __init__(self, config: MonitorConfig, frames: FrameTable,
                 indices: Sequence[int] = ()) -> None:
        self.frames = frames
        self.tf_tolerance_s = config.tf_tolerance_s
        self._cdr = {r: CdrExtractor(getattr(config, f"{r}_type"), indices,
                                     getattr(config, f"{r}_tf_child"), frames) for r in ROLES}
        self._components = list(config.components)

    def fields(self, role: str, raw: RawRole) -> FieldArrays:
        """Return one role's fields from its raw messages."""
        return DECODERS[type(raw)](self, role, raw)

    def chunk(self, raw: RawChunk) -> Chunk:
        tf = tf_arrays(raw.tf) if raw.tf is not None and raw.tf.raws else None
        return Chunk(self.fields("state", raw.state), self.fields("reference", raw.reference),
                     tf, raw.n_read, raw.state_recv_ns, raw.phase)

    def chunks(self, raws: Iterable[RawChunk]) -> Iterator[Chunk]:
        """Yield the chunks of ``raws`` in their order (a storage error passes through).

        One chunk's bytes are alive at a time: each raw chunk is let go before the
        next is read (a ``for`` loop would hold it through the read).
        """
        it = iter(raws)
        while (raw := next(it, None)) is not None:
            ch = self.chunk(raw)
            del raw
            yield ch

    def stretch(self, raws: dict[str, RawRole]) -> dict[str, FieldArrays]:
        return {role: self.fields(role, raw) for role, raw in raws.items()}

    def tf_buffer(self, raw: RawTf) -> TfBuffer:
        """Return the transforms of ``raw`` in a buffer that forgets nothing."""
        tf = TfBuffer(self.tf_tolerance_s, math.inf)
        for msg, static in zip(raw.raws, raw.static):
            for stamp, parent, child, trans, rot in parse_tf_message(msg) or ():
                tf.add(parent.lstrip("/"), child.lstrip("/"), stamp, trans, rot, static)
        return tf


def _cdr_fields(ex: Extraction, role: str, raw: RawMessages) -> FieldArrays:
    return FieldArrays.from_extract(ex._cdr[role].extract(raw.raws), raw.seq, raw.recv_ns)


def _ulog_fields(ex: Extraction, role: str, raw: UlogColumns) -> FieldArrays:
    """Return a ULog topic's rows as the fields of an Odometry in PX4's local frame.

    Raises:
        InputError: the topic lacks a column the compared group needs.
    """
    k = ROLES.index(role)
    fields = {}
    for name, pair in PAIRS[group_of(ex._components)][2].items():
        missing = [c for c in pair[k] if c not in raw.data]
        if missing:
            raise InputError(f"ULog topic '{raw.topic}' has no field {', '.join(missing)} "
                             f"(needed for {name})")
        # the chunk's rows first, then float: a whole column converted per chunk would
        # make reading a long log quadratic
        fields[name] = np.stack([np.asarray(raw.data[c][raw.rows], dtype=float)
                                 for c in pair[k]], axis=1).reshape(len(raw), len(pair[k]))
    n = len(raw)
    return FieldArrays(seq=raw.seq, t=raw.t, ok=np.ones(n, bool), recv=raw.t.copy(),
                       frame=np.full(n, ex.frames.code(LOCAL_FRAME), np.int32), **fields)


#: a raw role's type -> the decoder that reads its fields
DECODERS: dict[type, Callable[[Extraction, str, RawRole], FieldArrays]] = {
    RawMessages: _cdr_fields, UlogColumns: _ulog_fields}


def tf_arrays(raw: RawTf) -> TfArrays:
    """Return a chunk's transforms, one row per transform, in arrival order."""
    rows_seq, t, par, chi, tr, q, st = [], [], [], [], [], [], []
    for msg, s, is_static in zip(raw.raws, raw.seq, raw.static):
        for stamp, parent, child, trans, rot in parse_tf_message(msg) or ():
            rows_seq.append(s)
            t.append(stamp)
            par.append(parent.lstrip("/"))
            chi.append(child.lstrip("/"))
            tr.append(trans)
            q.append(rot)
            st.append(is_static)
    if not rows_seq:
        return TfArrays.empty()
    return TfArrays(np.array(rows_seq, np.int64), np.array(t), par, chi, np.array(tr),
                    np.array(q), np.array(st, bool))


__all__ = ["DECODERS", "ROLES", "Extraction", "tf_arrays"]
