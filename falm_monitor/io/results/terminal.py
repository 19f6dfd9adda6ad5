"""What the terminal shows of a replay: one log's summary and the ranking of several.

The numbers come from the run's :class:`~falm_monitor.core.result.RunResult` (the
core fills it); this module only lays them out for a person, and says what each count
means where it could be misread.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ...core.align import describe_alignment
from ...core.result import RunResult

#: what a count means, where the name alone could be misread
MEANING = {
    "n_samples": "states paired with a reference (dX formed)",
    "n_valid": "samples with a filled window (alpha, beta, J_risk defined)",
    "j_risk_mean_stable": "mean of the per-sample J_risk over samples with alpha < 0",
}
#: intervals listed one per line up to this many; beyond, a summary and the longest few
INTERVALS_INLINE = 5
LONGEST = 3


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _intervals(kind: str, spans: list, key: str) -> list[str]:
    """Return the lines of alarm or warning intervals.

    Each one, or (many) a count, the total time, the longest few and where the rest are.
    """
    def one(span) -> str:
        a, b = span[0], span[1]
        cause = f"  ({span[2]})" if len(span) > 2 else ""
        return f"  {kind} {a:.3f} s .. {b:.3f} s{cause}"

    if len(spans) <= INTERVALS_INLINE:
        return [one(sp) for sp in spans]
    total = sum(sp[1] - sp[0] for sp in spans)
    longest = sorted(spans, key=lambda sp: sp[0] - sp[1])[:LONGEST]
    return ([f"  {kind} intervals: {len(spans)}, {total:.3f} s in all; the longest "
             f"{len(longest)}:"] + ["  " + one(sp) for sp in sorted(longest)]
            + [f"    (all {len(spans)}: summary.json {key}; per sample: indicators.csv level)"])


#: the n_rejected reasons the estimator gives a state already compared (records.Counters)
ESTIMATOR_REJECTIONS = ("nonfinite_t", "nonfinite_dx", "bad_length", "duplicate_t", "late_t")


def format_summary(s: RunResult) -> str:
    """Return a terminal table of one log's summary (times in seconds since t_start)."""
    keys = ["alpha_max", "alpha_mean", "beta_max", "j_risk_mean_stable", "p_bound_mean_stable",
            "time_growing_above_floor_s", "instability_frequency", "cumulative_instability",
            "level_max", "alarm", "first_sample_s", "n_state", "n_reference", "n_samples",
            "n_valid", "duration_s"]
    t0 = s.t_start
    lines = [f"{s.log}  ({s.topics['state']} vs {s.topics['reference']})",
             f"  {'t_start':<26} {t0!r} (times below: seconds since t_start)"]
    for k in keys:
        note = f"  ({MEANING[k]})" if k in MEANING else ""
        lines.append(f"  {k:<26} {_fmt(getattr(s, k))}{note}")
    if s.alignment:  # a result of the run, not a warning
        lines.append(f"  {'alignment':<26} {describe_alignment(s.alignment)}")
    w = s.worst_growing_stretch
    if w:
        lines.append(f"  {'worst growing stretch':<26} {w['start_s']:.3f} s, lasting "
                     f"{w['duration_s']:.3f} s, growth x{w['growth_factor']:.3g}")
    lines += _intervals("alarm", s.alarm_intervals_since_start, "alarm_intervals_since_start")
    lines += _intervals("warning", s.warning_intervals_since_start,
                        "warning_intervals_since_start")
    if s.level_at_end:
        lines.append(f"  still {'alarmed' if s.level_at_end == 2 else 'warning'} at the end "
                     "of the log")
    a = s.association
    if a:
        # the estimator may still drop a compared state (a duplicate or late stamp): the
        # counts then say so, and add up to the samples
        later = a["interpolated"] + a["extrapolated"] - s.n_samples
        why = ", ".join(f"{k}={v}" for k, v in s.n_rejected.items()
                        if v and k in ESTIMATOR_REJECTIONS)
        lines.append(f"  {'association':<26} {a['interpolated']} interpolated, "
                     f"{a['extrapolated']} extrapolated ({a['held']} held for the reference, "
                     f"wait <= {a['wait_s']:g} s on the {a['clock']} clock)"
                     + (f"; {later} of them then rejected ({why}): {s.n_samples} samples"
                        if later > 0 else ""))
    rej = {k: v for k, v in s.n_rejected.items() if v}
    if rej:
        lines.append("  no sample from: " + ", ".join(f"{k}={v}" for k, v in rej.items()))
    for role in ("state", "reference"):
        reasons = s.rejected_reasons.get(role, {})
        if reasons:
            lines.append(f"  rejected {role} messages: "
                         + ", ".join(f"{k}={v}" for k, v in reasons.items()))
    for w in s.warnings:
        lines.append(f"  warning: {w}")
    if not s.complete:
        lines.append(f"  INCOMPLETE: {(s.incomplete_reason or '')}")
    return "\n".join(lines)


def rank_order(summaries: Sequence[RunResult], horizon: float
               ) -> list[tuple[RunResult, object]]:
    """Order runs by transient risk, the sign rule (doc/theory.md) applied, lowest first.

    Alarmed runs last; then by the Chernoff bound of (mean alpha, mean beta) over
    ``horizon``, with every growing run (mean alpha > 0) below every contracting
    one (:func:`falm_monitor.measure.rank_designs`), so a large J_risk with
    growing alpha never reads as safe. Returns (summary, DesignRow) pairs; runs
    of the same name are told apart by their position.
    """
    from ...measure import rank_designs

    keyed = []
    for i, s in enumerate(summaries):
        a = s.alpha_mean if s.alpha_mean is not None else 0.0
        b = s.beta_mean if s.beta_mean is not None else 0.0
        keyed.append((f"{i:09d}", a, max(b, 1e-300)))
    rows = rank_designs(keyed, horizon)
    pairs = [(summaries[int(r.name)], r) for r in rows]
    pairs.sort(key=lambda p: bool(p[0].alarm))  # stable: alarmed runs last
    return pairs


RANK_KEY = ("key = (alarm raised, mean alpha > 0, Chernoff bound p_bound = exp(-J_risk H/2) "
            "over H = {h:g} s)")
RANK_NOTE = ("J_risk = alpha^2/beta ignores the sign: a large J_risk with alpha > 0 (sign +) "
             "is confident growth, so growing runs rank below every contracting one.")
#: the ranking's J_risk is not the per-log summary's: say so where both are printed
RANK_J_NOTE = ("J_risk and p_bound here are of the run's means (alpha_mean^2/beta_mean); "
               "a log's j_risk_mean_stable is the mean of the per-sample J_risk over its "
               "samples with alpha < 0: not the same number.")


def rank_runs(summaries: Sequence[RunResult], horizon: float) -> str:
    """Return the ranking of :func:`rank_order` as a terminal table."""
    head = (f"{'rank':>4}  {'log':<28} {'alarm':>5} {'sign':>4} {'alpha_mean':>11} "
            f"{'beta_mean':>10} {'J_risk':>9} {'p_bound':>8} {'alpha_max':>10}")
    lines = [f"runs ranked by transient risk, lowest first: {RANK_KEY.format(h=horizon)}",
             head, "-" * len(head)]
    for i, (s, r) in enumerate(rank_order(summaries, horizon), 1):
        sign = "+" if r.alpha > 0 else "-"
        lines.append(f"{i:>4}  {Path(s.log).name[:28]:<28} {_fmt(s.alarm):>5} "
                     f"{sign:>4} {r.alpha:>11.4g} {r.beta:>10.4g} {r.j_risk:>9.3g} "
                     f"{r.p_bound:>8.3g} {_fmt(s.alpha_max):>10}")
    lines += [RANK_NOTE, RANK_J_NOTE]
    return "\n".join(lines)
