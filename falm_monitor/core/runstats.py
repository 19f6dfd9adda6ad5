"""A replay's result, as the core fills it.

:class:`Stats` over the indicators, then one :class:`~falm_monitor.core.result.RunResult`
(:func:`run_result`).

summary.json, the terminal table, JUnit and the fleet report only format the record
(:mod:`falm_monitor.io.results`).

Time base: everything a person reads (terminal, JUnit, HTML, figures, the
demo) gives times in seconds since ``t_start``, the start of the log: the time
of its first state message in the monitor's time base (header stamps, or
receive times with ``time_source: receive``, plus ``state_time_offset_s``),
skipping a first stamp that its successor does not follow within ``max_gap_s``
(an outlier), and never later than the first sample.
``t_start`` is printed once; summary.json keeps ``t_start`` and ``t_end`` (the
last sample) as absolute stamps, ``alarm_intervals`` in absolute stamps (to
match other logs), ``*_since_start`` fields in the seconds of the rest, and
indicators.csv's ``t`` column is absolute (subtract ``t_start``).

Figures that carry information (theory.md section 3): ``p_bound`` is 1 whenever
alpha >= 0 and ``J_risk`` is blind to the sign of alpha, so their extremes over a
run say little. The summary gives them where they mean something, over the
*stable* valid samples (alpha < 0: the Chernoff bound of contraction), the
valid time spent growing (alpha > 0), above the amplitude floor too, and the
worst contiguous growing stretch with its growth factor exp(integral alpha).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import MonitorConfig
from ..estimator.records import REJECT_REASONS, Transition
from .result import PipelineFigures, RunResult


@dataclass
class Stats:
    """Running summary of a replay's samples, O(1) memory, fed chunk by chunk."""

    log_floor: float = -math.inf
    n: int = 0
    n_valid: int = 0
    alpha_max: float = -math.inf
    alpha_sum: float = 0.0
    beta_max: float = -math.inf
    beta_sum: float = 0.0
    j_risk_min: float = math.inf
    p_bound_max: float = -math.inf
    n_stable: int = 0
    j_stable_sum: float = 0.0
    p_stable_sum: float = 0.0
    time_growing: float = 0.0
    time_growing_above: float = 0.0
    freq: float = 0.0
    cum: float = 0.0
    t_first: float | None = None  # the first sample's stamp
    t_log: float | None = None  # the log's start (its first state message), if known
    t_last: float | None = None
    intervals: list = field(default_factory=list)
    open_interval: list | None = None
    warnings: list = field(default_factory=list)  # growth-warning intervals
    open_warning: list | None = None
    run: list | None = None  # current growing stretch: [start, last, integral]
    worst: list | None = None  # [start, end, integral]
    ref_steps: list = field(default_factory=list)  # a sample of reference periods
    n_jumps: int = 0  # times the samples' stamps went back
    t_last_event: float = -math.inf

    def add(self, res, events, log_floor: np.ndarray | None = None) -> None:
        """Take a chunk's accepted rows; ``log_floor``: the floor in force at each (by phase)."""
        t = res["t"]
        if not len(t):
            return
        self.n += len(t)
        v = np.asarray(res["valid"], dtype=bool)
        prev = self.t_last
        if self.t_first is None:
            self.t_first = float(t[0])
        self.t_last = float(t[-1])
        a = res["alpha"]
        if v.any():
            av, b, j, pb = a[v], res["beta"][v], res["j_risk"][v], res["p_bound"][v]
            self.n_valid += int(v.sum())
            self.alpha_max = max(self.alpha_max, float(av.max()))
            self.alpha_sum += float(av.sum())
            self.beta_max = max(self.beta_max, float(b.max()))
            self.beta_sum += float(b.sum())
            self.j_risk_min = min(self.j_risk_min, float(j.min()))
            self.p_bound_max = max(self.p_bound_max, float(pb.max()))
            stable = av < 0.0
            self.n_stable += int(stable.sum())
            self.j_stable_sum += float(j[stable].sum())
            self.p_stable_sum += float(pb[stable].sum())
        self._growth(t, a, v, res["log_norm"], prev,
                     self.log_floor if log_floor is None else log_floor)
        self.freq = float(res["instability_frequency"][-1])
        self.cum = float(res["cumulative_instability"][-1])
        segments = self._segments(t, prev)
        seg, last_ev = 0, self.t_last_event
        for ev in events:
            # the part of the log (between jumps back in time) this event is in: the
            # first from here that spans its stamp without going back from the last event
            while seg + 1 < len(segments) and not (
                    segments[seg][0] <= ev.t <= segments[seg][1] and ev.t >= last_ev):
                self._jump(segments[seg][1], segments[seg + 1][0])
                seg, last_ev = seg + 1, -math.inf
            last_ev = ev.t
            if ev.kind == Transition.RAISED:
                self.open_interval = [ev.t, None, ev.cause]
            elif ev.kind == Transition.CLEARED and self.open_interval is not None:
                self.open_interval[1] = ev.t
                self.intervals.append(self.open_interval)
                self.open_interval = None
            elif ev.kind == Transition.WARNING:
                self.open_warning = [ev.t, None]
            elif ev.kind == Transition.WARNING_CLEARED and self.open_warning is not None:
                self.open_warning[1] = ev.t
                self.warnings.append(self.open_warning)
                self.open_warning = None
        for k in range(seg, len(segments) - 1):
            self._jump(segments[k][1], segments[k + 1][0])
            last_ev = -math.inf
        self.t_last_event = last_ev

    def _segments(self, t: np.ndarray, prev: float | None) -> list[tuple[float, float]]:
        """Return the chunk's stretches between jumps back in time, as (first, last) stamps.

        The first continues the chunk before (it starts at -inf); it holds only
        ``prev`` when the chunk starts with a jump.
        """
        d = np.diff(t)
        cuts = np.flatnonzero(d < 0.0) + 1
        if prev is not None and t[0] < prev:
            cuts = np.concatenate([[0], cuts])
        bounds = [0, *cuts.tolist(), len(t)]
        out = []
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            if a == b:  # the chunk starts with a jump: the first stretch ended at prev
                out.append((-math.inf, float(prev)))
            else:
                out.append((-math.inf if k == 0 else float(t[a]), float(t[b - 1])))
        self.n_jumps += len(out) - 1
        return out

    def _jump(self, end: float, start: float) -> None:
        """Split the open intervals where time went back.

        A log recorded twice, split files that overlap: an interval still raised
        ends at the last stamp before the jump and goes on after it, so none
        ends before it starts.
        """
        if self.open_interval is not None:
            self.intervals.append([self.open_interval[0], end, self.open_interval[2]])
            self.open_interval = [start, None, self.open_interval[2]]
        if self.open_warning is not None:
            self.warnings.append([self.open_warning[0], end])
            self.open_warning = [start, None]

    def _growth(self, t, a, v, lv, prev: float | None, log_floor) -> None:
        """Add the valid time growing, and track the longest contiguous growing stretch."""
        d = np.empty(len(t))
        d[1:] = np.diff(t)
        d[0] = t[0] - prev if prev is not None else 0.0
        grow = v & (a > 0.0) & (d >= 0.0)  # a jump back in time ends a growing stretch
        np.maximum(d, 0.0, out=d)  # and is no time growing
        dg = np.where(grow, d, 0.0)
        self.time_growing += float(dg.sum())
        self.time_growing_above += float(dg[lv > log_floor].sum())
        edges = np.flatnonzero(np.diff(np.concatenate([[0], grow.astype(np.int8), [0]])))
        starts, ends = edges[::2], edges[1::2]  # runs [s, e) of growing rows
        if self.run is not None and not (len(starts) and starts[0] == 0):
            self._close_run()  # the open stretch ended with the last chunk
        for s, e in zip(starts.tolist(), ends.tolist()):
            integ = float((a[s:e] * d[s:e]).sum())
            if s == 0 and self.run is not None:  # continues from the last chunk
                self.run = [self.run[0], float(t[e - 1]), self.run[2] + integ]
            else:
                self._close_run()
                self.run = [float(t[s]), float(t[e - 1]), integ]
            if e < len(t):
                self._close_run()

    def _close_run(self) -> None:
        if self.run is None:
            return
        if self.worst is None or self.run[1] - self.run[0] > self.worst[1] - self.worst[0]:
            self.worst = list(self.run)
        self.run = None


def _num(x: float) -> float | None:
    return x if isinstance(x, float) and math.isfinite(x) else (x if isinstance(x, int)
                                                                  else None)


def _mean(total: float, n: int) -> float | None:
    return total / n if n else None


def run_result(log: Path, fig: PipelineFigures, config: MonitorConfig, stats: Stats,
               topics: dict, extra: dict) -> RunResult:
    """Return the result of one replay (summary.json's fields: the module docstring)."""
    s = stats
    s._close_run()
    intervals = list(s.intervals)
    if s.open_interval is not None:  # still raised at the end of the log
        intervals.append([s.open_interval[0], s.t_last, s.open_interval[2]])
    warns = list(s.warnings)
    if s.open_warning is not None:
        warns.append([s.open_warning[0], s.t_last])
    est, pc = fig.estimator, fig.pipeline
    rejected = dict(fig.unmatched)
    rejected.update({k: est[k] for k in REJECT_REASONS})
    events = {k: pc[k] for k in ("bad_reference", "absent_reference", "reference_duplicate",
                                 "reference_backwards", "extrapolated", "interpolated", "held",
                                 "wait_expired")}
    events.update({k: est[k] for k in ("time_backwards", "gap", "floored", "nonfinite_speed",
                                       "nonfinite_indicator", "phase_unsettled")})
    # the log's start, never after its first sample (times since start are >= 0 from there)
    t0 = s.t_log if s.t_log is not None and (s.t_first is None or s.t_log <= s.t_first) \
        else s.t_first
    dur = (s.t_last - s.t_first) if s.t_first is not None else 0.0
    worst = None
    if s.worst is not None:
        a, b, integ = s.worst
        worst = {"start_s": a - t0, "duration_s": b - a, "growth_factor": math.exp(min(integ,
                                                                                        700.0))}
    out = {
        "log": str(log),
        "warnings": [],
        "status": "ok",
        "complete": True,
        "alpha_max": _num(s.alpha_max),
        "alpha_mean": _mean(s.alpha_sum, s.n_valid),
        "beta_max": _num(s.beta_max),
        "beta_mean": _mean(s.beta_sum, s.n_valid),
        "j_risk_min": _num(s.j_risk_min),
        "p_bound_max": _num(s.p_bound_max),
        "j_risk_mean_stable": _mean(s.j_stable_sum, s.n_stable),
        "p_bound_mean_stable": _mean(s.p_stable_sum, s.n_stable),
        "stable_fraction": s.n_stable / s.n_valid if s.n_valid else None,
        "time_growing_s": s.time_growing,
        "time_growing_above_floor_s": s.time_growing_above,
        "worst_growing_stretch": worst,
        "instability_frequency": s.freq,
        "cumulative_instability": s.cum,
        "alarm": bool(intervals),
        "alarm_intervals": intervals,
        "alarm_intervals_since_start": [[a - t0, b - t0, c] for a, b, c in intervals],
        "warning_intervals_since_start": [[a - t0, b - t0] for a, b in warns],
        "level_max": 2 if intervals else (1 if warns else 0),
        # an interval still open at the end of the log ends at its last sample
        "level_at_end": 2 if s.open_interval is not None else (
            1 if s.open_warning is not None else 0),
        "time_base": "seconds since t_start, the log's first state message (indicators.csv "
                     "t is absolute: subtract t_start)",
        "first_sample_s": None if s.t_first is None else s.t_first - t0,
        "n_state": pc["n_state"],
        "n_reference": pc["n_reference"],
        "n_samples": s.n,
        "n_valid": s.n_valid,
        "n_rejected": rejected,
        "rejected_reasons": {"state": pc["bad_state_reasons"],
                             "reference": pc["bad_reference_reasons"]},
        "n_events": events,
        "association": {"rule": ASSOCIATION_RULE, "clock": fig.clock, "wait_s": fig.wait_s,
                        **{k: pc[k] for k in ("interpolated", "extrapolated", "held",
                                              "wait_expired")}},
        "duration_s": dur,
        "t_start": t0,
        "t_end": s.t_last,
        "time_jumps_back": s.n_jumps,
        "topics": topics,
        "config": config.to_flat(),
        "tf": fig.tf,
        "alignment": fig.alignment,
    }
    out.update(extra)
    return RunResult(**out)


ASSOCIATION_RULE = ("each state compared with the reference interpolated at its stamp once a "
                    "reference at or after it arrived, waiting at most wait_s on the clock, "
                    "then extrapolated within max_extrapolation_s or rejected")

__all__ = ["ASSOCIATION_RULE", "Stats", "run_result"]
