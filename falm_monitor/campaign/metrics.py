"""Detection metrics, each measured against the event it names.

Per detector and threshold, over the campaign's records
(:func:`falm_monitor.campaign.evaluate.evaluate_runs`):

* **Nominal flight** is every nominal and benign-fault run from start to end,
  and every harmful-fault run up to its fault's onset. An alarm rising there is
  a **false alarm**. ``fa_per_hour`` divides their count by the nominal flight
  time; ``fa_per_descent`` multiplies that rate by the mean nominal descent's
  duration (the same count, in descents).
* A **failed** run (truth, :func:`~.runs.label_of`) is **detected** when an alarm
  rises at or after its fault's onset (the start, for a failure without a
  fault) and before ``t_fail``. ``lead`` is ``t_fail - t_alarm`` of that first
  alarm, ``delay`` ``t_alarm - t_fault``. ``p_detect`` is the share of failed
  runs detected (also per fault kind).
* A harmful fault that did not lead to a failure is neither: its runs count
  for nominal flight before the onset only, and the share of them alarmed
  after the onset is reported as ``alarmed_harmless``.
* **ROC** (run level): ``p_detect`` against ``p_false_run``, the share of
  nominal and benign runs with any alarm. **AMOC**: mean lead time against
  ``fa_per_hour``.
* **Matched table**: for each false-alarm budget (per descent), the threshold
  with the highest ``p_detect`` (then the longest median lead, the fewest false
  alarms, the highest threshold) among those within the budget.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

BUDGETS = (0.01, 0.1)  # false alarms per nominal descent: 1 in 100, 1 in 10


@dataclass(frozen=True)
class Point:
    """One detector at one threshold, over the whole campaign."""

    threshold: float
    p_detect: float
    n_detected: int
    n_failed: int
    lead_median: float | None
    lead_p10: float | None
    lead_mean: float | None
    delay_median: float | None
    false_alarms: int
    fa_per_hour: float
    fa_per_descent: float
    p_false_run: float
    alarmed_harmless: float | None
    p_detect_by_kind: dict

    def as_dict(self) -> dict:
        return asdict(self)


def _q(x: list[float], q: float) -> float | None:
    return float(np.percentile(x, q)) if x else None


def point(records: list[dict], name: str, k: int, threshold: float) -> Point:
    """Return the metrics of detector ``name`` at its ``k``-th threshold (module docstring)."""
    fa, nominal_time, durations = 0, 0.0, []
    neg_runs, neg_alarmed = 0, 0
    leads, delays = [], []
    failed, detected = 0, 0
    by_kind: dict[str, list[int]] = {}
    harmless, harmless_alarmed = 0, 0
    for r in records:
        lab = r["label"]
        times = np.asarray(r["alarms"][name][k])
        start = lab.t_fault
        if lab.failed:
            failed += 1
            onset = start if start is not None else -math.inf
            hit = times[(times >= onset) & (times < lab.t_fail)]
            kind = by_kind.setdefault(r["kind"], [0, 0])
            kind[1] += 1
            if len(hit):
                detected += 1
                kind[0] += 1
                leads.append(lab.t_fail - float(hit[0]))
                if start is not None:
                    delays.append(float(hit[0]) - start)
        if start is None and not lab.failed:  # nominal and benign runs: all nominal flight
            neg_runs += 1
            neg_alarmed += bool(len(times))
            fa += len(times)
            nominal_time += lab.duration
            durations.append(lab.duration)
        elif start is not None:  # a harmful fault: nominal flight before its onset
            fa += int((times < start).sum())
            nominal_time += max(start, 0.0)
            if not lab.failed:
                harmless += 1
                harmless_alarmed += bool((times >= start).any())
    hours = nominal_time / 3600.0
    rate = fa / hours if hours > 0 else math.nan
    mean_descent = float(np.mean(durations)) if durations else math.nan
    return Point(
        threshold=float(threshold), p_detect=detected / failed if failed else math.nan,
        n_detected=detected, n_failed=failed, lead_median=_q(leads, 50),
        lead_p10=_q(leads, 10), lead_mean=float(np.mean(leads)) if leads else None,
        delay_median=_q(delays, 50), false_alarms=fa, fa_per_hour=rate,
        fa_per_descent=rate * mean_descent / 3600.0,
        p_false_run=neg_alarmed / neg_runs if neg_runs else math.nan,
        alarmed_harmless=harmless_alarmed / harmless if harmless else None,
        p_detect_by_kind={kk: v[0] / v[1] for kk, v in sorted(by_kind.items())})


def curves(records: list[dict], detectors) -> dict[str, list[Point]]:
    """Every detector's points over its threshold grid."""
    return {d.name: [point(records, d.name, k, th) for k, th in enumerate(d.grid)]
            for d in detectors}


def operating_point(points: list[Point], detector, value: float | None = None) -> Point | None:
    """Return the point of the shipped setting (or of ``value``), when on the grid."""
    value = detector.operating if value is None else value
    if value is None:
        return None
    k = int(np.argmin(np.abs(np.asarray(detector.grid) - value)))
    return points[k] if math.isclose(points[k].threshold, value, rel_tol=1e-9) else None


def matched(points: list[Point], budget: float) -> Point | None:
    """Return the best point within ``budget`` false alarms per descent (module docstring)."""
    ok = [p for p in points if p.fa_per_descent <= budget]
    if not ok:
        return None
    # ties: fewer false alarms, then the higher (more conservative) threshold
    return max(ok, key=lambda p: (p.p_detect if p.p_detect == p.p_detect else -1.0,
                                  p.lead_median or -math.inf, -p.fa_per_descent,
                                  p.threshold))
