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

from .config.phases import phase_floors
from .errors import FalmError, short, warnings_as_notes
from .options import HelpFormatter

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
    events: dict | None = None  # {label: seconds since t_start} drawn on its figures

    @property
    def t0(self) -> float:
        """The run's t_start (the time base of everything drawn), from its summary."""
        t = self.data["t"]
        start = self.summary.get("t_start")
        return float(start) if start is not None else (float(t[0]) if len(t) else 0.0)

    @property
    def t_rel(self) -> np.ndarray:
        return self.data["t"] - self.t0


def load_run(path: Path) -> Run:
    """Read one replay output folder.

    Raises:
        ReportError: not a replay output, a failed run, or a run with no valid sample
            (nothing to draw).
    """
    csv_path, js = path / "indicators.csv", path / "summary.json"
    marker = _failed(js)
    if marker is not None:
        raise ReportError(f"{short(str(path), 50)}: the replay failed ({short(marker, 100)}):"
                          " nothing to draw")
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


#: what to look for in each figure (the HTML's captions)
CAPTIONS = {
    "perturbation": "ln ||dX||: the weighted perturbation's size. Straight rising stretches "
                    "are exponential growth (slope = alpha). Dashed: the amplitude floor "
                    "(the growth test acts above it) and the divergence limit (alarms "
                    "whatever the growth); dotted: ln eps, where the log norm is floored "
                    "(a flat line there is a perturbation below resolution, not stability).",
    "alpha": "alpha(t), the window's least-squares growth rate of ln ||dX|| (eq:alpha). "
             "Dashed: alpha_threshold; the growth test raises the alarm when alpha stays "
             "above it for hold_s with ||dX|| above the floor.",
    "alpha_norm": "alpha divided by the reference speed: growth per metre travelled, to "
                  "compare runs flown at different speeds.",
    "instability_frequency": "Share of the valid time so far with alpha > 0 "
                             "(instability frequency); steady tracking hovers near 0.5.",
    "cumulative_instability": "Integral of max(alpha, 0) dt: the log of the growth "
                              "accumulated so far; a step is a growth episode, its height "
                              "the log of its growth factor.",
    "beta": "beta(t), the diffusion of the log-norm increments (eq:var_Y_new): noise in "
            "the growth; with alpha it sets J_risk = alpha^2 / beta and the Chernoff bound.",
}


def _thresholds(ax, col: str, runs: list[Run]) -> list:
    """Draw the configured thresholds that apply to a column; return their lines."""
    seen, drawn = set(), []
    for run in runs:
        c = run.summary.get("config") or {}
        lines = []
        if col == "alpha" and c.get("alpha_threshold") is not None:
            lines.append((c["alpha_threshold"], "--", f"alpha_threshold {c['alpha_threshold']:g}"))
        if col == "log_norm":
            floor = c.get("amplitude_floor") or 0.0
            limit = c.get("amplitude_limit") or (c.get("divergence_factor") or 0.0) * floor
            if floor > 0:
                lines.append((np.log(floor), "--", f"amplitude floor {floor:g}"))
            if limit > 0:
                lines.append((np.log(limit), "-.", f"divergence limit {limit:g}"))
            for name, f in phase_floors(c.get("phase_floors") or "").items():  # by phase
                lines.append((np.log(f), (0, (6, 2, 1, 2)), f"amplitude floor {f:g} in {name}"))
            if c.get("eps"):
                lines.append((np.log(c["eps"]), ":", f"ln eps (eps {c['eps']:g}): log norm "
                              "floored"))
        for y, ls, label in lines:
            if (round(y, 12), str(ls)) in seen:
                continue
            seen.add((round(y, 12), str(ls)))
            drawn.append(ax.axhline(y, color="0.35", ls=ls, lw=0.9, label=label))
    return drawn


def _events(ax, runs: list[Run]) -> list:
    """Mark the runs' events as vertical lines named in the legend (never overlapping).

    An event all runs share (same name, same time) is drawn once, in grey.
    """
    shared = None
    for run in runs:
        ev = set(run_events(run).items())
        shared = ev if shared is None else shared & ev
    shared = shared if len(runs) > 1 else set()
    styles = [":", "--", "-.", (0, (1, 3)), (0, (5, 2, 1, 2))]
    handles, kinds = [], {}
    for name, te in sorted(shared, key=lambda kv: kv[1]):
        ls = styles[kinds.setdefault(name, len(kinds)) % len(styles)]
        handles.append(ax.axvline(te, color="0.5", ls=ls, lw=1.1,
                                  label=f"{name} (every run) {te:.0f} s"))
    for k, run in enumerate(runs):
        for name, te in sorted(run_events(run).items(), key=lambda kv: kv[1]):
            if (name, te) in shared:
                continue
            ls = styles[kinds.setdefault(name, len(kinds)) % len(styles)]
            label = f"{name} ({run.name}) {te:.0f} s" if len(runs) > 1 else f"{name} {te:.0f} s"
            handles.append(ax.axvline(te, color=f"C{k}", ls=ls, lw=1.1, label=label))
    return handles


def run_events(run: Run) -> dict[str, float]:
    return {k: v for k, v in (run.events or {}).items() if v == v}


@warnings_as_notes("figures")
def make_figures(runs: list[Run], out: Path, events: dict[str, dict] | None = None
                 ) -> dict[str, dict]:
    """Write the six figures; return {stem: {'path', 'series', 'caption'}}.

    Every run in its own colour: its line, its alarm intervals (shaded, a legend
    entry of their own) and its events (vertical lines named in the legend);
    times in seconds since each run's t_start. ``events`` maps run names to
    {label: seconds since t_start}.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    for run in runs:
        run.events = (events or {}).get(run.name, {})
    out.mkdir(parents=True, exist_ok=True)
    made = {}
    for stem, col, ylabel, ref in FIGURES:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        series, handles = [], []
        for k, run in enumerate(runs):
            y = run.data.get(col)
            if y is None:
                continue
            color = f"C{k}"
            valid = run.data.get("valid", np.ones_like(y)) > 0.5
            yy = np.where(valid | (col == "log_norm"), y, np.nan)
            (line,) = ax.plot(run.t_rel, yy, lw=1.2, color=color, label=run.name)
            handles.append(line)
            series.append(run.name)
            shaded = False
            for a, b, _cause in run.summary.get("alarm_intervals_since_start", []):
                ax.axvspan(a, b, color=color, alpha=0.15, lw=0)
                shaded = True
            if shaded:
                handles.append(Patch(color=color, alpha=0.3, label=f"alarm: {run.name}"))
        handles += _events(ax, runs)
        if col in ("alpha", "alpha_norm"):
            ax.axhline(0.0, color="k", lw=0.6)
        limits = _thresholds(ax, col, runs)
        handles += limits
        ax.set(xlabel="t since t_start [s]", ylabel=ylabel, title=f"{ylabel} ({ref})")
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
        path = out / f"{stem}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        made[stem] = {"path": path, "series": series, "caption": CAPTIONS[stem],
                      "thresholds": [h.get_label() for h in limits],
                      "shaded": [h.get_label() for h in handles if isinstance(h, Patch)]}
    return made


#: the summary table (theory.md section 3: J_risk and p_bound where they mean something)
SUMMARY_ROWS = [("alpha_max", "peak alpha [1/s]"), ("alpha_mean", "mean alpha [1/s]"),
                ("instability_frequency", "instability frequency"),
                ("cumulative_instability", "cumulative instability"),
                ("beta_max", "peak beta [1/s]"),
                ("j_risk_mean_stable", "mean J_risk while contracting (alpha < 0)"),
                ("p_bound_mean_stable", "mean p_bound while contracting"),
                ("time_growing_above_floor_s", "time growing above the floor [s]"),
                ("worst_growing_stretch", "worst growing stretch"),
                ("level_max", "highest level (0 ok, 1 warning, 2 alarm)"),
                ("alarm", "alarm"), ("n_samples", "samples"),
                ("duration_s", "first to last sample [s]"), ("t_start", "t_start (absolute)")]


def write_html(runs: list[Run], figures: dict[str, dict], out: Path, title: str,
               extra_html: str = "") -> Path:
    """One self-contained page: summary table and the figures embedded as PNG."""
    def cell(v) -> str:
        if v is None:
            return "&ndash;"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, dict) and "growth_factor" in v:
            return (f"{v['start_s']:.1f} s for {v['duration_s']:.1f} s, "
                    f"x{v['growth_factor']:.3g}")
        if isinstance(v, float):
            return f"{v:.10g}" if abs(v) > 1e6 else f"{v:.4g}"
        return html.escape(str(v))

    head = "".join(f"<th>{html.escape(r.name)}</th>" for r in runs)
    body = "".join(
        f"<tr><td>{html.escape(label)}</td>"
        + "".join(f"<td>{cell(r.summary.get(key))}</td>" for r in runs) + "</tr>"
        for key, label in SUMMARY_ROWS)
    def intervals(r: Run) -> str:
        al = [f"{a:.1f}&ndash;{b:.1f} s ({html.escape(c)})"
              for a, b, c in r.summary.get("alarm_intervals_since_start", [])]
        wr = [f"{a:.1f}&ndash;{b:.1f} s"
              for a, b in r.summary.get("warning_intervals_since_start", [])]
        return (f"<li>{html.escape(r.name)}: alarm {', '.join(al) or 'never'}; warning "
                f"{', '.join(wr) or 'never'}</li>")

    alarms = "".join(intervals(r) for r in runs)
    imgs = "".join(
        f'<figure><img alt="{stem}" src="data:image/png;base64,'
        f'{base64.b64encode(Path(f["path"]).read_bytes()).decode()}"/>'
        f'<figcaption>{html.escape(f.get("caption", ""))}</figcaption></figure>'
        for stem, f in figures.items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:2em auto}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:4px 10px;text-align:right}}
td:first-child{{text-align:left}}img{{max-width:100%}}
figcaption{{font-size:90%;color:#444;margin-bottom:1.5em}}</style></head>
<body><h1>{html.escape(title)}</h1>{extra_html}
<h2>Summary</h2><table><tr><th>metric</th>{head}</tr>{body}</table>
<h2>Alarm and warning intervals (seconds since each run's t_start)</h2><ul>{alarms}</ul>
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
    p.formatter_class = HelpFormatter
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                   help="replay output folders (or a folder of them)")
    p.add_argument("--out", type=Path,
                   help="where to write the figures and report.html (default: DIR/report, "
                        "DIR the first folder given)")
    p.add_argument("--title", default="falm_monitor report", help="the page's title")


def run(args: argparse.Namespace) -> int:
    out = args.out or (args.dirs[0] / "report")
    res = make_report(list(args.dirs), out, args.title)
    for f in res["figures"].values():
        print(f"figure: {f['path']}")
    print(f"report: {res['html']}")
    return 0
