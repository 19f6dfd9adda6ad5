"""What ``falm calibrate`` tells: its summary lines, and the page and figure it writes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .config import MonitorConfig
from .errors import warnings_as_notes
from .io.results.outputs import write_text_atomic


def summary_lines(r: dict) -> list[str]:
    cal, held = r["achieved"]["calibration"], r["achieved"]["held_out"]
    lines = [f"falm calibrate: {len(r['logs']['calibration'])} calibration and "
             f"{len(r['logs']['held_out'])} held-out logs, {r['samples']} samples, "
             f"{r['hours']:.2f} h of nominal data"]
    for c, s in r["components"].items():
        lo, hi = min(s["scale_per_log"]), max(s["scale_per_log"])
        lines.append(f"  {c}: scale {s['scale']:.4g} per element (logs {lo:.4g}-{hi:.4g}), "
                     f"correlation time {s['corr_s']:.3g} s")
    p = r["proposed"]
    cov = r.get("covariance")
    shown_w = ([round(w, 4) for w in p["weights"]] if cov is None else
               f"a {len(cov['S'])}x{len(cov['S'])} matrix W = S^(-1/2) (shrinkage "
               f"{cov['shrinkage']:.3g}, {cov['n_eff']:.0f} independent samples; whitened "
               f"||dX||^2 against chi-square: p = {cov['chi2_p']['calibration']:.3g})")
    lines.append(f"  proposed: weights {shown_w}, amplitude_floor "
                 f"{p['amplitude_floor']:g}, divergence_factor {p['divergence_factor']:g}, "
                 f"warning_floor {p['warning_floor']:g}, window_s "
                 f"{p['window_s']:g}, noise_corr_s {p['noise_corr_s']:g}, warning_sigma "
                 f"{p['warning_sigma']:g}")
    if p.get("phase_floors"):
        settle = (f"its own limit {p['phase_settle_limit']:g}" if p.get("phase_settle_limit")
                  else "silenced")
        lines.append(f"  by guidance phase: amplitude floors {p['phase_floors']} (the settling "
                     f"after a change left out; there the divergence limit is {settle})")
    need = 3.0 / r["target_false_warnings_per_hour"]
    if r["hours"] < need:
        lines.append(f"  too little nominal data to show {r['target_false_warnings_per_hour']:g}"
                     f" false warnings per hour: that takes {need:.3g} h without one")
    for name, a in (("calibration", cal), ("held-out", held)):
        if a is None:
            lines.append("  held-out: none (a single log, or --holdout 0): the rate is unchecked")
            continue
        lines.append(f"  {name}: {a['false_warnings']} false warnings in {a['hours']:.2f} h "
                     f"({a['per_hour']:.3g}/h; 95 % upper bound {a['per_hour_95_upper']:.3g}/h; "
                     f"target {r['target_false_warnings_per_hour']:g}/h); "
                     f"{a['limit_alarms']} above the divergence limit")
    return lines


@warnings_as_notes("calibration.png")
def write_page(folder: Path, r: dict, series: list[tuple], cfg: MonitorConfig,
               of: list[str]) -> None:
    """Write calibration.png (distributions, thresholds drawn) and calibration.html.

    ``series``: each calibration log's (alpha / alpha_se, where the warning could
    fire, ||dX||, dX) at the proposed configuration; ``of``: each element's component.
    """
    import html

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    zs, norms = [], []
    for z, el, norm, _ in series:
        zs.append(z[el])
        norms.append(norm[np.isfinite(norm)])
    norm = np.concatenate(norms)
    est = cfg.estimator
    ax[0].hist(norm, bins=np.geomspace(max(norm.min(), 1e-9), norm.max() * 1.5 + 1e-12, 80))
    ax[0].set_xscale("log")
    for x, lab in ((est.warning_floor, "warning_floor"), (est.amplitude_floor, "amplitude_floor"),
                   (math.exp(est.log_limit), "divergence limit")):
        ax[0].axvline(x, color="C3", ls="--")
        ax[0].text(x, ax[0].get_ylim()[1] * 0.9, lab, rotation=90, ha="right", va="top")
    ax[0].set(xlabel="nominal ||dX|| (proposed weights)", ylabel="samples")
    of = np.array(of)
    for c in r["components"]:
        scale = r["components"][c]["scale"]
        vals = np.concatenate([dx[:, of == c].ravel() for *_, dx in series]) / (scale or 1.0)
        vals = vals[np.isfinite(vals)]
        if len(vals) and vals.min() < vals.max():
            ax[1].hist(vals, bins=80, histtype="step", label=c)
    ax[1].set(xlabel="element error / its scale", ylabel="samples", yscale="log")
    ax[1].legend()
    z = np.concatenate(zs)
    z = z[np.isfinite(z)]
    ax[2].hist(z, bins=120)
    ax[2].axvline(est.warning_sigma, color="C3", ls="--")
    ax[2].text(est.warning_sigma, 1, " warning_sigma", rotation=90, va="bottom")
    ax[2].set(xlabel="alpha / alpha_se (where the warning could fire)", ylabel="samples",
              yscale="log")
    fig.tight_layout()
    fig.savefig(folder / "calibration.png", dpi=90)
    plt.close(fig)
    rows = "".join(f"<li>{html.escape(x)}</li>" for x in summary_lines(r))
    notes = "".join(f"<li>{html.escape(x)}</li>" for x in r["notes"]) or "<li>none</li>"
    write_text_atomic(folder / "calibration.html", (
        "<!doctype html><meta charset='utf-8'><title>falm calibrate</title>"
        "<h1>Calibration from nominal logs</h1><ul>" + rows + "</ul>"
        "<p>Thresholds drawn on the nominal distributions of the calibration logs.</p>"
        "<img src='calibration.png' alt='nominal distributions' style='max-width:100%'>"
        "<h2>Notes</h2><ul>" + notes + "</ul>"
        "<p>The proposals: <code>params.yaml</code>; every figure: "
        "<code>calibration.json</code>.</p>\n"))
