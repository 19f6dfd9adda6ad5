"""Typed records of what the monitor has measured, filled by the core, read by every output.

The pipeline fills :class:`PipelineFigures` (:meth:`MonitorPipeline.figures
<falm_monitor.core.pipeline.MonitorPipeline.figures>`); the node adds what only it
measures of its inputs (:class:`InputFigures`) and of its own time, and the whole is
one :class:`DiagnosticsReport`, which :func:`falm_monitor.core.status.diagnostic_values`
formats and the node only publishes. The replay's summary.json reads the same
:class:`PipelineFigures`, so /diagnostics and the summary cannot count one thing two
ways. Records are frozen: an output formats them, it never changes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..estimator import Indicators


@dataclass(frozen=True)
class PipelineFigures:
    """What the pipeline has counted and decided so far.

    ``pipeline`` and ``estimator``: the counters since start (``as_dict``, reasons
    nested); ``unmatched``: the rejections the conversion and association made, by
    reason; ``clock``: the association's clock (``stamp`` or ``receive``) and
    ``wait_s`` its wait; ``held_now`` the states held for a reference now;
    ``latency_s``/``latency_max_s`` how long the last and the longest-held sample
    waited; ``phase_changes`` None without a phase input; ``alignment`` (its
    record) and ``alignment_text`` None without an alignment; ``tf`` the TF
    buffer's counters, None when no TF was seen.
    """

    alarm: bool
    pipeline: dict[str, Any]
    estimator: dict[str, int]
    unmatched: dict[str, int]
    clock: str
    wait_s: float
    held_now: int
    latency_s: float
    latency_max_s: float
    phase_changes: int | None
    alignment: dict[str, Any] | None
    alignment_text: str | None
    tf: dict[str, Any] | None


@dataclass(frozen=True)
class InputFigures:
    """What the node measured of one input.

    Seconds since its last message (None: never), messages it estimates lost from
    stamp gaps, stamp jumps, messages the middleware reported lost, QoS
    incompatibilities with its publishers.
    """

    age_s: float | None
    dropped_estimated: int
    stamp_jumps: int
    message_lost: int
    qos_incompatible: int


@dataclass(frozen=True)
class DiagnosticsReport:
    """One /diagnostics status of the monitor: its level and what it is made of.

    ``level``/``message``: the status (REP 107 levels, :mod:`falm_monitor.core.status`);
    ``last``: the last indicators (None before the first sample); ``figures``: the
    pipeline's, its counters the totals since start (a parameter change keeps
    them); ``inputs``: by role; ``busy_fraction``: the share of wall time spent in
    the input callbacks over the last period; ``last_rejection``: the reason of
    the last rejected state ('' none); ``executor``: the executor's name.
    """

    level: int
    message: str
    last: Indicators | None
    figures: PipelineFigures
    inputs: dict[str, InputFigures]
    busy_fraction: float
    last_rejection: str
    executor: str
