"""The campaign's outputs: campaign.json, runs.csv, the curves (PNG) and report.html.

Times in the outputs are simulated seconds from powered-descent initiation (the
simulator's clock); lead times and delays are durations. Each figure carries
its operating points and budgets in its legend, and a caption in the page.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
from pathlib import Path

import numpy as np

from ..errors import warnings_as_notes
from ..io.results.outputs import write_text_atomic
from .metrics import BUDGETS, Point, matched, operating_point


def _num(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return _num(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def table_rows(curves: dict[str, list[Point]], detectors) -> list[dict]:
    """Return the matched-false-alarm table: one row per detector and budget."""
    rows = []
    for d in detectors:
        for b in BUDGETS:
            p = matched(curves[d.name], b)
            rows.append({"detector": d.name, "label": d.label, "budget_per_descent": b,
                         "point": None if p is None else p.as_dict()})
    return rows


def write_json(path: Path, meta: dict, curves, detectors) -> dict:
    out = {"meta": meta,
           "detectors": {d.name: {"label": d.label, "threshold_unit": d.unit,
                                  "operating": d.operating,
                                  "operating_point": (lambda p: None if p is None else
                                                      p.as_dict())(
                                      operating_point(curves[d.name], d)),
                                  "marks": {k: {"threshold": v, "point": (
                                      lambda p: None if p is None else p.as_dict())(
                                      operating_point(curves[d.name], d, v))}
                                      for k, v in d.marks().items()},
                                  "curve": [p.as_dict() for p in curves[d.name]]}
                         for d in detectors},
           "matched": table_rows(curves, detectors)}
    write_text_atomic(path, json.dumps(_clean(out), indent=1, allow_nan=False))
    return out


def write_runs_csv(path: Path, records: list[dict], curves, detectors) -> None:
    """One row per run: truth, and each detector at its 1-in-10 matched threshold."""
    picks = {}
    for d in detectors:
        p = matched(curves[d.name], BUDGETS[-1])
        picks[d.name] = None if p is None else int(np.argmin(np.abs(d.grid - p.threshold)))
    head = ["run", "kind", "seed", "faults", "outcome", "failed", "t_fault_s", "t_fail_s",
            "duration_s", "touchdown_speed_mps", "tilt_deg", "miss_m"]
    for d in detectors:
        head += [f"{d.name}_first_alarm_s", f"{d.name}_false_alarms"]
    rows = []
    for r in records:
        lab = r["label"]
        row = [r["run"], r["kind"], r["seed"],
               ";".join(f"{k}@{on:.1f}s:{m:.3g}" for k, on, m, _ in r["faults"]),
               lab.outcome, int(lab.failed), _fmt(lab.t_fault), _fmt(lab.t_fail),
               _fmt(lab.duration), _fmt(r["touchdown_speed"]), _fmt(r["tilt_deg"]),
               _fmt(r["miss_m"])]
        for d in detectors:
            k = picks[d.name]
            if k is None:
                row += ["", ""]
                continue
            times = np.asarray(r["alarms"][d.name][k])
            start = lab.t_fault if lab.t_fault is not None else (
                -math.inf if lab.failed else math.inf)
            after = times[times >= start]
            row += [_fmt(float(after[0])) if len(after) else "",
                    int((times < start).sum())]
        rows.append(row)
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def _fmt(x) -> str:
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.6g}"


@warnings_as_notes("campaign figures")
def figures(out: Path, curves, detectors) -> dict[str, Path]:
    """ROC and AMOC, every detector, operating points marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = {}
    specs = [("roc", "p_false_run", "p_detect",
              "share of nominal and benign runs with a false alarm",
              "share of failed runs detected before the failure",
              "ROC (run level)"),
             ("amoc", "fa_per_hour", "lead_mean",
              "false alarms per hour of nominal flight",
              "mean lead time before the failure [s]", "AMOC")]
    for stem, xk, yk, xl, yl, title in specs:
        fig, ax = plt.subplots(figsize=(10.5, 5))
        for i, d in enumerate(detectors):
            pts = curves[d.name]
            x = np.array([_nan(getattr(p, xk)) for p in pts])
            y = np.array([_nan(getattr(p, yk)) for p in pts])
            order = np.argsort(x, kind="stable")
            ax.plot(x[order], y[order], "-o", ms=2.5, lw=1.2, color=f"C{i}", label=d.label)
            for (mark, value), sym in zip(d.marks().items(), ("*", "P")):
                op = operating_point(pts, d, value)
                if op is not None:
                    ax.plot(_nan(getattr(op, xk)), _nan(getattr(op, yk)), sym, ms=14,
                            color=f"C{i}", mec="k", label=f"{d.label}: {mark} ({value:g})")
        # both false-alarm axes log-scaled near 0, where every useful point sits
        ax.set_xscale("symlog", linthresh=0.1 if stem == "amoc" else 0.01)
        for b in BUDGETS:
            # a budget per descent; per hour at the mean descent (~760 s)
            ax.axvline(b * 3600.0 / 760.0 if stem == "amoc" else b, color="0.5", ls=":", lw=1)
        ax.set(xlabel=xl, ylabel=yl, title=title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        made[stem] = path
    return made


def _nan(x):
    return math.nan if x is None else x


CAPTIONS = {
    "roc": "Run-level ROC: each point one threshold. x: share of nominal and benign-fault "
           "runs with any alarm; y: share of failed runs alarmed after the fault's onset and "
           "before the failure; x log-scaled above 0.01, dotted at 1 per 100 and per 10 runs. "
           "Stars: the shipped configuration (config/demo.yaml); plus: the warning_sigma "
           "calibrated on the nominal training runs.",
    "amoc": "AMOC: mean lead time before the failure (detected failed runs) against false "
            "alarms per hour of nominal flight (alarms before a fault's onset included). "
            "Dotted: 1 false alarm per 100 and per 10 descents. Stars: shipped; plus: "
            "calibrated.",
}


def write_html(path: Path, meta: dict, curves, detectors, figs: dict[str, Path]) -> Path:
    def f(x, d=3):
        return "&ndash;" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
            else f"{x:.{d}g}"

    rows = []
    for d in detectors:
        for b in BUDGETS:
            p = matched(curves[d.name], b)
            if p is None:
                rows.append(f"<tr><td>{html.escape(d.label)}</td><td>1/{1 / b:.0f}</td>"
                            "<td colspan=7>budget not reached on the grid</td></tr>")
                continue
            rows.append(
                f"<tr><td>{html.escape(d.label)}</td><td>1/{1 / b:.0f}</td>"
                f"<td>{f(p.threshold)}</td><td>{f(p.p_detect)} ({p.n_detected}/{p.n_failed})"
                f"</td><td>{f(p.lead_median)}</td><td>{f(p.lead_p10)}</td>"
                f"<td>{f(p.delay_median)}</td><td>{f(p.fa_per_descent)}</td>"
                f"<td>{f(p.fa_per_hour)}</td></tr>")
    kinds = sorted({k for d in detectors for p in curves[d.name] for k in p.p_detect_by_kind})
    kind_rows = []
    for d in detectors:
        p = matched(curves[d.name], BUDGETS[-1])
        cells = "".join(f"<td>{f(None if p is None else p.p_detect_by_kind.get(k))}</td>"
                        for k in kinds)
        kind_rows.append(f"<tr><td>{html.escape(d.label)}</td>{cells}</tr>")
    imgs = "".join(
        f'<figure><img alt="{s}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"/><figcaption>{html.escape(CAPTIONS[s])}'
        "</figcaption></figure>" for s, p in figs.items())
    counts = ", ".join(f"{k}: {v}" for k, v in meta["runs_by_kind"].items())
    outcomes = ", ".join(f"{k}: {v}" for k, v in meta["outcomes"].items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>falm campaign</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:first-child{{text-align:left}}img{{max-width:100%}}figcaption{{font-size:90%;color:#444}}
</style></head><body><h1>Detection campaign</h1>
<p>{meta['n_runs']} simulated descents (seed {meta['seed']}), {meta['n_failed']} failed.
Runs by kind: {html.escape(counts)}. Outcomes: {html.escape(outcomes)}.
Labels from the simulated truth (touchdown faster than {meta['landing']['max_speed']} m/s,
tilt over {meta['landing']['max_tilt_deg']} deg: crashed; over {meta['landing']['max_miss']}
m from the site: missed). Times: simulated seconds; lead = failure time &minus; alarm time;
delay = alarm time &minus; fault onset.</p>
<h2>At matched false-alarm rates</h2>
<p>Per detector, the threshold with the highest detection probability among those with at
most the budget of false alarms per nominal descent.</p>
<table><tr><th>detector</th><th>budget</th><th>threshold</th><th>P(detect)</th>
<th>lead median [s]</th><th>lead p10 [s]</th><th>delay median [s]</th>
<th>FA / descent</th><th>FA / hour</th></tr>{''.join(rows)}</table>
<h2>Detection by fault kind (budget 1 in 10)</h2>
<table><tr><th>detector</th>{''.join(f'<th>{html.escape(k)}</th>' for k in kinds)}</tr>
{''.join(kind_rows)}</table>
<h2>Curves</h2>{imgs}</body></html>
"""
    write_text_atomic(path, page)
    return path
