"""Telemetry figures and an HTML page for replay outputs: ``falm report DIR ...``.

The paper's six telemetry figures (``fig:perturb``, ``fig:alpha``, ``fig:alpha_norm``,
``fig:freq``, ``fig:cumulative``, ``fig:beta``) for one or several replayed runs
overlaid, alarm intervals shaded, and one self-contained ``report.html`` (figures
embedded) with the summary table. A run is a folder with ``indicators.csv`` and
``summary.json`` as ``falm replay`` writes them; a folder of such folders is
expanded. matplotlib (Agg) draws; no display needed.
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FalmError

FIGURES = [  # (file stem, column, y label, paper figure)
    ("perturbation", "log_norm", "ln ||dX||", "fig:perturb"),
    ("alpha", "alpha", "alpha(t) [1/s]", "fig:alpha"),
    ("alpha_norm", "alpha_norm", "alpha / |v_ref| [1/m]", "fig:alpha_norm"),
    ("instability_frequency", "instability_frequency", "fraction of time alpha > 0",
     "fig:freq"),
    ("cumulative_instability", "cumulative_instability", "integral of max(alpha, 0) dt",
     "fig:cumulative"),
    ("beta", "beta", "beta(t) [1/s]", "fig:beta"),
]


class ReportError(FalmError):
    """A folder is not a replay output."""


@dataclass
class Run:
    name: str
    path: Path
    data: dict[str, np.ndarray]
    summary: dict

    @property
    def t_rel(self) -> np.ndarray:
        t = self.data["t"]
        return t - t[0] if len(t) else t


def load_run(path: Path) -> Run:
    """Read one replay output folder.

    Raises:
        ReportError: not a replay output, a failed run, or a run with no valid sample
            (nothing to draw).
    """
    csv_path, js = path / "indicators.csv", path / "summary.json"
    marker = _failed(js)
    if marker is not None:
        raise ReportError(f"{path}: the replay failed ({marker}): nothing to draw")
    if not csv_path.exists() or not js.exists():
        raise ReportError(f"{path}: not a replay output (needs indicators.csv and "
                          "summary.json; run `falm replay` first)")
    with open(csv_path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ReportError(f"{csv_path}: empty file")
    head = rows[0]
    try:
        arr = np.array(rows[1:], dtype=float).reshape(-1, len(head))
    except ValueError:
        raise ReportError(f"{csv_path}: not a numeric indicators table") from None
    try:
        summary = json.loads(js.read_text())
    except json.JSONDecodeError as err:
        raise ReportError(f"{js}: invalid JSON ({err.msg})") from None
    data = {h: arr[:, i] for i, h in enumerate(head)}
    if not len(arr) or not (data.get("valid", np.ones(1)) > 0.5).any():
        raise ReportError(f"{path}: no valid sample in indicators.csv: nothing to draw")
    return Run(path.name, path, data, summary)


def _failed(js: Path) -> str | None:
    """Return the error of a failed run's marker summary.json, or None."""
    try:
        s = json.loads(js.read_text())
    except (OSError, ValueError):
        return None
    if isinstance(s, dict) and s.get("status") == "failed":
        return str(s.get("error", "no reason given"))[:200]
    return None


def find_runs(paths: list[Path]) -> list[Run]:
    """Load the runs in the given folders (a folder of replay outputs counts as several)."""
    runs = []
    for p in paths:
        if not p.is_dir():
            raise ReportError(f"{p}: no such folder")
        if (p / "indicators.csv").exists() or _failed(p / "summary.json") is not None:
            runs.append(load_run(p))
        else:
            subs = sorted(d for d in p.iterdir() if (d / "indicators.csv").exists())
            if not subs:
                raise ReportError(f"{p}: no replay output in it (indicators.csv)")
            runs += [load_run(d) for d in subs]
    return runs


def make_figures(runs: list[Run], out: Path, events: dict[str, dict] | None = None
                 ) -> dict[str, dict]:
    """Write the six figures; return {stem: {'path', 'series'}} (series = run names)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    made = {}
    for stem, col, ylabel, ref in FIGURES:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        series = []
        for k, run in enumerate(runs):
            t0 = run.data["t"][0] if len(run.data["t"]) else 0.0
            y = run.data.get(col)
            if y is None:
                continue
            valid = run.data.get("valid", np.ones_like(y)) > 0.5
            yy = np.where(valid | (col == "log_norm"), y, np.nan)
            (line,) = ax.plot(run.t_rel, yy, lw=1.2, color=f"C{k}", label=run.name)
            series.append(run.name)
            for a, b, _cause in run.summary.get("alarm_intervals", []):
                ax.axvspan(a - t0, b - t0, color=line.get_color(), alpha=0.15, lw=0)
            for name, te in (events or {}).get(run.name, {}).items():
                if te == te:  # not NaN
                    ax.axvline(te, color=line.get_color(), ls=":", lw=1)
                    ax.annotate(name, (te, 0.98), xycoords=("data", "axes fraction"),
                                rotation=90, va="top", ha="right", fontsize=7)
        if col in ("alpha", "alpha_norm"):
            ax.axhline(0.0, color="k", lw=0.6)
        ax.set(xlabel="t [s]", ylabel=ylabel, title=f"{ylabel} ({ref}); shaded: alarm")
        ax.legend(loc="best", fontsize=8)
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        made[stem] = {"path": path, "series": series}
    return made


SUMMARY_ROWS = [("alpha_max", "peak alpha [1/s]"), ("alpha_mean", "mean alpha [1/s]"),
                ("instability_frequency", "instability frequency"),
                ("cumulative_instability", "cumulative instability"),
                ("beta_max", "peak beta [1/s]"), ("j_risk_min", "min J_risk"),
                ("p_bound_max", "max p_bound"), ("alarm", "alarm"),
                ("n_samples", "samples"), ("duration_s", "duration [s]")]


def write_html(runs: list[Run], figures: dict[str, dict], out: Path, title: str,
               extra_html: str = "") -> Path:
    """One self-contained page: summary table and the figures embedded as PNG."""
    def cell(v) -> str:
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.4g}"
        return html.escape(str(v))

    head = "".join(f"<th>{html.escape(r.name)}</th>" for r in runs)
    body = "".join(
        f"<tr><td>{html.escape(label)}</td>"
        + "".join(f"<td>{cell(r.summary.get(key))}</td>" for r in runs) + "</tr>"
        for key, label in SUMMARY_ROWS)
    alarms = "".join(
        f"<li>{html.escape(r.name)}: " + (", ".join(
            f"{a - r.data['t'][0]:.1f}&ndash;{b - r.data['t'][0]:.1f} s ({html.escape(c)})"
            for a, b, c in r.summary.get("alarm_intervals", [])) or "none") + "</li>"
        for r in runs)
    imgs = "".join(
        f'<figure><img alt="{stem}" src="data:image/png;base64,'
        f'{base64.b64encode(Path(f["path"]).read_bytes()).decode()}"/></figure>'
        for stem, f in figures.items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:2em auto}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:4px 10px;text-align:right}}
td:first-child{{text-align:left}}img{{max-width:100%}}</style></head>
<body><h1>{html.escape(title)}</h1>{extra_html}
<h2>Summary</h2><table><tr><th>metric</th>{head}</tr>{body}</table>
<h2>Alarm intervals (from the start of each run)</h2><ul>{alarms}</ul>
<h2>Telemetry indicators</h2>{imgs}</body></html>
"""
    path = out / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def make_report(paths: list[Path], out: Path, title: str = "falm_monitor report",
                events: dict[str, dict] | None = None, extra_html: str = "") -> dict:
    runs = find_runs(paths)
    figs = make_figures(runs, out, events)
    page = write_html(runs, figs, out, title, extra_html)
    return {"runs": [r.name for r in runs], "figures": figs, "html": page}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                   help="replay output folders (or a folder of them)")
    p.add_argument("--out", type=Path, help="where to write (default: DIR/report)")
    p.add_argument("--title", default="falm_monitor report")


def run(args: argparse.Namespace) -> int:
    out = args.out or (args.dirs[0] / "report")
    res = make_report(list(args.dirs), out, args.title)
    for f in res["figures"].values():
        print(f"figure: {f['path']}")
    print(f"report: {res['html']}")
    return 0
