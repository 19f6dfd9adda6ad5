"""The fleet's own outputs: fleet.csv (and fleet.parquet), fleet.json, fleet.html.

One row per log, in sorted path order: ``rank`` (risk ranking of the replayed
logs by the sign rule, 1 the lowest risk; empty for a log that failed),
``log``, ``name`` (its folder under ``logs/``), ``status`` (ok, incomplete,
error), ``error``, ``attempts``, then every field of its summary.json,
flattened (``topics.state``, ``config.window_s``, ...; lists as JSON).
``fleet.csv`` is always written (floats to 17 significant digits: exact);
``fleet.parquet`` too when pyarrow is installed (the ``fleet`` extra), with the
same columns as text. Nothing here depends on the engine, the number of jobs
or the wall time, so a fleet's outputs are byte-identical however it ran
(JUnit's ``time`` is the one wall-clock figure, in junit.xml).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

from ..config.files import flatten
from ..core.result import RunResult
from ..errors import escaped
from ..io.results.outputs import write_text_atomic
from ..io.results.terminal import RANK_KEY, RANK_NOTE, rank_order
from .engine import Outcome

LEAD = ["rank", "log", "name", "status", "error", "attempts"]


def _valid(text: str) -> str:
    r"""Return text whose file-name bytes that are not UTF-8 are escaped ('\udcff').

    Python keeps such bytes as surrogates, which no table format can hold; escaped,
    the report still says which log it was.
    """
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return text.encode("utf-8", "backslashreplace").decode("ascii", "replace")


def _text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
    if isinstance(v, (list, tuple)):
        return json.dumps(v, separators=(",", ":"))
    return _valid(str(v))


def status_of(o: Outcome) -> str:
    if o.summary is None:
        return "error"
    return "ok" if o.summary.complete else "incomplete"


def ranks(outcomes: list[Outcome], horizon: float) -> dict[int, int]:
    """Rank of each replayed log (task index -> 1 = lowest risk)."""
    done = [o for o in outcomes if o.summary is not None]
    order = rank_order([o.summary for o in done], horizon)
    by_id = {id(o.summary): o.task.index for o in done}
    return {by_id[id(s)]: i for i, (s, _row) in enumerate(order, 1)}


def rows(outcomes: list[Outcome], names: dict[int, str], horizon: float
         ) -> tuple[list[str], list[list[str]]]:
    """Return the table's header and rows (module docstring), rows in task order."""
    rk = ranks(outcomes, horizon)
    flat = {o.task.index: flatten(o.summary.to_json()) if o.summary is not None else {}
            for o in outcomes}
    keys = sorted({k for f in flat.values() for k in f} - set(LEAD))
    head = LEAD + keys
    body = []
    for o in outcomes:
        lead = [_text(rk.get(o.task.index)), _valid(o.task.log), _valid(names[o.task.index]),
                status_of(o), _valid(o.error or ""), str(o.attempts)]
        f = flat[o.task.index]
        body.append(lead + [_text(f.get(k)) for k in keys])
    return head, body


def write_table(out: Path, head: list[str], body: list[list[str]]) -> list[Path]:
    """Write fleet.csv, and fleet.parquet when pyarrow is there; return the paths."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    w.writerows(body)
    write_text_atomic(out / "fleet.csv", buf.getvalue())
    made = [out / "fleet.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ModuleNotFoundError:  # not installed: fleet.csv is the table
        return made
    except ImportError as err:  # installed but unusable here (built for another numpy)
        why = escaped(" ".join(str(err).split()))[:160]
        print(f"falm: note: fleet.parquet not written: {why}", file=sys.stderr)
        return made
    table = pa.table({h: [r[i] for r in body] for i, h in enumerate(head)})
    tmp = out / ".fleet.parquet.part"
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(out / "fleet.parquet")
    return made + [out / "fleet.parquet"]


def write_json(out: Path, outcomes: list[Outcome], names: dict[int, str], horizon: float
               ) -> dict:
    rk = ranks(outcomes, horizon)
    st = [status_of(o) for o in outcomes]
    doc = {"n_logs": len(outcomes), "n_ok": st.count("ok"),
           "n_incomplete": st.count("incomplete"), "n_error": st.count("error"),
           "n_alarmed": sum(bool(o.summary and o.summary.alarm) for o in outcomes),
           "complete": st.count("ok") == len(outcomes),
           "ranking": RANK_KEY.format(h=horizon) + "; " + RANK_NOTE,
           "logs": [{"log": o.task.log, "name": names[o.task.index], "status": s,
                     "error": o.error, "attempts": o.attempts, "rank": rk.get(o.task.index)}
                    for o, s in zip(outcomes, st)]}
    write_text_atomic(out / "fleet.json", json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


def _hist(values: list[float], title: str, xlabel: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.0))
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v):
        ax.hist(v, bins=min(30, max(5, len(v) // 3)), color="C0")
    ax.set(title=title, xlabel=xlabel, ylabel="logs")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def alarm_share(s: RunResult) -> float | None:
    """Share of a log's samples' time span under alarm."""
    d = s.duration_s or 0.0
    if not d > 0:
        return None
    return sum(b - a for a, b, _c in s.alarm_intervals_since_start) / d


def write_html(out: Path, outcomes: list[Outcome], names: dict[int, str], horizon: float,
               link: str = "summary.json") -> Path:
    """Write the fleet page: counts, distributions, the worst logs first, failures."""
    rk = ranks(outcomes, horizon)
    done = [o for o in outcomes if o.summary is not None]
    imgs = [_hist([o.summary.alpha_max for o in done], "peak alpha", "alpha_max [1/s]"),
            _hist([o.summary.instability_frequency for o in done], "instability frequency",
                  "share of time with alpha > 0"),
            _hist([alarm_share(o.summary) for o in done], "alarm", "share of time alarmed")]
    worst = sorted(done, key=lambda o: -rk[o.task.index])

    def f(x):
        return "&ndash;" if x is None else (f"{x:.4g}" if isinstance(x, float) else str(x))

    table = "".join(
        f"<tr><td>{rk[o.task.index]}</td><td><a href=\"logs/{html.escape(names[o.task.index])}/"
        f"{link}\">{html.escape(o.task.log)}</a></td><td>{status_of(o)}</td>"
        f"<td>{'yes' if o.summary.alarm else 'no'}</td><td>{f(o.summary.alpha_max)}</td>"
        f"<td>{f(o.summary.alpha_mean)}</td><td>{f(o.summary.instability_frequency)}</td>"
        f"<td>{f(alarm_share(o.summary))}</td></tr>" for o in worst)
    errors = "".join(f"<li>{html.escape(o.task.log)} ({o.attempts} attempts): "
                     f"{html.escape(o.error or '')}</li>" for o in outcomes if o.summary is None)
    st = [status_of(o) for o in outcomes]
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>falm fleet</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:nth-child(2){{text-align:left}}img{{margin-right:1em}}</style></head><body>
<h1>Fleet replay</h1>
<p>{len(outcomes)} logs: {st.count('ok')} replayed, {st.count('incomplete')} incomplete (a
damaged log's readable prefix), {st.count('error')} failed;
{sum(bool(o.summary.alarm) for o in done)} raised the alarm.
{'' if st.count('ok') == len(outcomes) else '<b>The fleet is not complete: see the failures.</b>'}
</p>
<h2>Across the fleet</h2>
{''.join(f'<img alt="histogram" src="data:image/png;base64,{i}"/>' for i in imgs)}
<h2>Logs, riskiest first</h2>
<p>Ranked by transient risk, {html.escape(RANK_KEY.format(h=horizon))}.
{html.escape(RANK_NOTE)}</p>
<table><tr><th>rank</th><th>log</th><th>status</th><th>alarm</th><th>peak alpha</th>
<th>mean alpha</th><th>instability frequency</th><th>alarm share</th></tr>{table}</table>
<h2>Failures</h2><ul>{errors or '<li>none</li>'}</ul></body></html>
"""
    write_text_atomic(out / "fleet.html", page)
    return out / "fleet.html"
