"""The pipeline's records: what a run is given, and what it changes.

:class:`PipelineParams` and :class:`PipelineState`, as the estimator has ``Params``
and ``EstimatorState``.

The streaming functions of :mod:`falm_monitor.core.pipeline` and the batch ones of
:mod:`falm_monitor.core.pipeline_batch` / :mod:`falm_monitor.core.matching` are
functions of (state, params, input): they read the params, change the state
(its stages through their own methods: the reference buffer's, the held queue's,
the transform buffer's, the estimator's), and nothing else holds a run's state.
:func:`new_state` builds the state a run starts from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from ..adapters import CdrExtractor, FrameTable, Perturbation
from ..config import MonitorConfig
from ..estimator import TransientEstimator
from ..interfaces import AlignMode, TimeSource
from .align import NO_ALIGNMENT, Alignment
from .association import Clock, HeldStates, lead_of, wait_of
from .conversion import FIELD_OF, EnuOrigin, RoleSpec
from .frames import FrameRule
from .reference import ReferenceBuffer
from .tf import TfBuffer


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
    them); or is still ``held`` (waiting for the reference) when counted.

    How each sample was associated (:mod:`falm_monitor.core.association`):
    ``interpolated`` (the reference at its stamp, between two references or at
    one) or ``extrapolated``; ``held`` counts the states that had to wait for
    the reference, ``wait_expired`` those decided without a reference past
    their stamp (the wait ran out, the history or the log ended).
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
    interpolated: int = 0
    extrapolated: int = 0
    held: int = 0
    wait_expired: int = 0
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


@dataclass(frozen=True)
class PipelineParams:
    """What a run is given and never changes.

    ``specs``: each role's conversion rule; ``clock``: what the association's wait
    is measured on; ``wait_s``/``lead_s``: how long a state may wait for its
    reference, how far a state may run ahead; ``want``: the reference fields
    interpolated (the perturbation's, velocity always for alpha_norm's speed, the
    rotation for ``--align origin``); ``phase_header``: phase messages start with a
    Header (left out of the comparison); ``warnings``: what the configuration
    makes worth saying at the start.
    """

    config: MonitorConfig
    perturbation: Perturbation
    specs: dict
    clock: Clock
    wait_s: float
    lead_s: float
    want: frozenset
    phase_header: bool
    warnings: tuple[str, ...]

    @classmethod
    def of(cls, config: MonitorConfig, clock: Clock = Clock.RECEIVE,
           phase_header: bool = False) -> PipelineParams:
        c = config
        specs = {r: RoleSpec.of(c, r) for r in ("state", "reference")}
        warnings = tuple(f"{role} type {spec.msgtype} has no header: its samples are stamped "
                         "with receive time" for role, spec in specs.items()
                         if c.time_source == TimeSource.HEADER and not spec.use_header)
        want = frozenset(FIELD_OF[k] for k in c.components) | {"vel"}
        if c.align == AlignMode.ORIGIN:  # the first poses' rotation (core/align.py)
            want |= {"quat"}
        return cls(c, Perturbation(c), specs, Clock(clock),
                   wait_of(c.reference_wait_s, c.estimator.window_s),
                   lead_of(c.state_time_offset_s, c.reference_buffer_s), want, phase_header,
                   warnings)


@dataclass
class PipelineState:
    """What a run changes (:func:`new_state` builds it).

    The stages: ``references`` (the reference history), ``held`` (states waiting
    for their reference), ``tf`` and ``frames`` (the transforms, the frame rule
    over them), ``enu`` (the NavSatFix origin), ``estimator`` (the window and the
    alarm), ``counters`` (what happened to each message), ``frames_table`` (the
    frame-name codes of the arrays, shared by a replay's passes), ``extractors``
    (the node's CDR readers, over that table), ``alignment``/``aligner`` (a fitted
    transform, or the node's online fit). The clocks: ``t_state`` the newest state
    stamp (reference trimming), ``now`` the association's clock. Then the latency
    of the last and the slowest sample, the phase, and why the last state made no
    sample (``last_reason``, '' if it made one).
    """

    references: ReferenceBuffer
    held: HeldStates
    tf: TfBuffer
    frames: FrameRule
    enu: EnuOrigin
    estimator: TransientEstimator
    counters: PipelineCounters
    frames_table: FrameTable
    extractors: dict
    alignment: Alignment = NO_ALIGNMENT
    aligner: object = None
    t_state: float = -math.inf
    now: float = -math.inf
    latency_s: float = 0.0
    latency_max_s: float = 0.0
    sample_recv: list | None = None  # if a list: each released sample's receive time
    last_reason: str = ""
    last_stamp: dict = field(default_factory=lambda: {"state": None, "reference": None})
    phase: bytes | None = None  # the last phase message's payload
    phase_changes: int = 0
    phase_messages: int = 0


def new_state(params: PipelineParams, alignment: Alignment = NO_ALIGNMENT,
              frames: FrameTable | None = None, aligner=None) -> PipelineState:
    """Return the state a run starts from (``frames``: a table shared with earlier passes)."""
    c = params.config
    table = frames if frames is not None else FrameTable()
    tf = TfBuffer(c.tf_tolerance_s, c.tf_buffer_s)
    idx = params.perturbation.indices
    return PipelineState(
        references=ReferenceBuffer(c.reference_buffer_s),
        held=HeldStates(params.wait_s, params.clock, params.lead_s), tf=tf,
        frames=FrameRule(c, tf), enu=EnuOrigin(), estimator=TransientEstimator(c.estimator),
        counters=PipelineCounters(), frames_table=table,
        extractors={r: CdrExtractor(sp.msgtype, idx, sp.tf_child, table)
                    for r, sp in params.specs.items()},
        alignment=alignment, aligner=aligner)


__all__ = ["PipelineCounters", "PipelineParams", "PipelineState", "new_state"]
