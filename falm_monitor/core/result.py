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

from dataclasses import dataclass, fields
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
    waited; ``phase_changes`` None without a phase input; ``phase_floor`` the phase
    in force and the amplitude floor it has (None without ``phase_floors``);
    ``alignment`` (its record) and ``alignment_text`` None without an alignment;
    ``tf`` the TF buffer's counters, None when no TF was seen.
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
    phase_floor: str | None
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


@dataclass(frozen=True)
class RunResult:
    """One replay's result: summary.json's fields, typed (:func:`~.runstats.run_result`).

    summary.json is :meth:`to_json` (the keys are the fields, less :data:`NOT_WRITTEN`;
    the :data:`OPTIONAL` ones only when set); the terminal table, JUnit and the fleet
    report format the record; :meth:`from_json` reads a summary.json back. The
    meaning of each figure: :mod:`falm_monitor.core.runstats` and the README.
    """

    log: str
    status: str
    complete: bool
    alpha_max: float | None
    alpha_mean: float | None
    beta_max: float | None
    beta_mean: float | None
    j_risk_min: float | None
    p_bound_max: float | None
    j_risk_mean_stable: float | None
    p_bound_mean_stable: float | None
    stable_fraction: float | None
    time_growing_s: float
    time_growing_above_floor_s: float
    worst_growing_stretch: dict[str, float] | None
    instability_frequency: float
    cumulative_instability: float
    alarm: bool
    alarm_intervals: list
    alarm_intervals_since_start: list
    warning_intervals_since_start: list
    level_max: int
    level_at_end: int
    time_base: str
    first_sample_s: float | None
    n_state: int
    n_reference: int
    n_samples: int
    n_valid: int
    n_rejected: dict[str, int]
    rejected_reasons: dict[str, dict]
    n_events: dict[str, int]
    association: dict[str, Any]
    duration_s: float
    t_start: float | None
    t_end: float | None
    time_jumps_back: int
    topics: dict[str, Any]
    config: dict[str, Any]
    n_read: int
    n_claimed: int
    log_kind: str
    phase_changes: int
    warnings: list[str]
    tf: dict[str, Any] | None = None
    alignment: dict[str, Any] | None = None
    incomplete_reason: str | None = None
    wall_time_s: float | None = None
    worker_peak_rss_kb: int | None = None

    def to_json(self) -> dict[str, Any]:
        """Return summary.json's content (the same keys as a summary.json read back)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in NOT_WRITTEN
                and not (f.name in OPTIONAL and getattr(self, f.name) is None)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunResult:
        """Return the record of a summary.json's content (:meth:`to_json`)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


#: fields summary.json leaves out, what the process that ran it measured: they change from
#: run to run (JUnit has the wall time; the fleet's benchmark the worker's peak memory)
NOT_WRITTEN = frozenset({"wall_time_s", "worker_peak_rss_kb"})
#: fields summary.json holds only when set
OPTIONAL = frozenset({"tf", "alignment", "incomplete_reason"})
