"""The whole pipeline on the embedded default: simulated lunar descents, end to end.

``falm demo [--out DIR]`` simulates three powered descents
(:mod:`falm_monitor.sim`), writes them as ROS 2 bags (mcap), replays each with
the shipped ``config/demo.yaml`` exactly as ``falm replay`` would, prints Table
``tab:lunar_metrics`` for failed vs successful with the paper's values beside
ours, checks the demo's claims and writes the six telemetry figures and an HTML
report. Each scenario isolates one mechanism:

* ``successful``: nominal dispersions; lands. Any alarm is false.
* ``biased``: a 3 % thrust shortfall and no fault; lands. Its tracking error at
  the guidance gate (a gain step with a 15 m error) is a transient, not an
  instability: the phase topic tells the monitor, and it must not alarm.
* ``failed``: the terminal fault alone (engine lag and an over-correcting gain
  from 690 s) and no bias; crashes. An alarm before the fault's onset is false;
  the lead time is stated from the onset and from the crash.

The exit status is 1 when a claim does not hold (the lines say which).

The simulator is not tuned to the paper's numbers (its telemetry is not public):
the table shows the same *kind* of separation, not the same values.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from .config import load_config
from .core.result import RunResult
from .errors import FalmError
from .options import HelpFormatter

#: Table tab:lunar_metrics of the paper: metric -> (failed, successful).
PAPER_LUNAR = {
    "alpha_max": ("Peak Growth Rate alpha_max", 0.1374, 7.4e-5),
    "alpha_mean": ("Mean Growth Rate", -0.00349, -0.00207),
    "instability_frequency": ("Instability Frequency", 0.1073, 0.0466),
    "cumulative_instability": ("Cumulative Instability", 1.5203, 0.00068),
    "beta_max": ("Peak Variability beta_max", 0.6559, 1e-6),
}
PAPER_NOTE = {"beta_max": "< 1e-6"}
EPOCH = 1.7e9  # the bags' clock: simulated time t is stamped EPOCH + t


def demo_config_path() -> Path:
    """Find the shipped demo configuration (source tree, pip prefix or ament share)."""
    here = Path(__file__).resolve().parent.parent / "config" / "demo.yaml"
    cands = [here, Path(sys.prefix) / "share" / "falm_monitor" / "config" / "demo.yaml"]
    try:
        from ament_index_python.packages import get_package_share_directory

        cands.append(Path(get_package_share_directory("falm_monitor")) / "config" /
                     "demo.yaml")
    except Exception:  # no ROS here, or the package is not in an ament index
        pass
    for c in cands:
        if c.exists():
            return c
    raise FalmError("config/demo.yaml not found; pass --config FILE")


def lunar_table(failed: RunResult, success: RunResult) -> str:
    head = (f"{'Metric':<30} {'paper failed':>13} {'ours failed':>12} "
            f"{'paper success':>14} {'ours success':>13}")
    lines = ["Table tab:lunar_metrics (simulated descents; the paper's flight-like telemetry "
             "is not public)", head, "-" * len(head)]
    for key, (label, pf, ps) in PAPER_LUNAR.items():
        ps_txt = PAPER_NOTE.get(key, f"{ps:.4g}")
        lines.append(f"{label:<30} {pf:>13.4g} {getattr(failed, key):>12.4g} {ps_txt:>14} "
                     f"{getattr(success, key):>13.4g}")
    return "\n".join(lines)


def lunar_table_html(failed: RunResult, success: RunResult) -> str:
    """Return the paper-comparison table of :func:`lunar_table`, for the report page."""
    rows = "".join(
        f"<tr><td>{label}</td><td>{pf:.4g}</td><td>{getattr(failed, key):.4g}</td>"
        f"<td>{PAPER_NOTE.get(key, format(ps, '.4g'))}</td>"
        f"<td>{getattr(success, key):.4g}</td></tr>"
        for key, (label, pf, ps) in PAPER_LUNAR.items())
    return ("<h2>Table tab:lunar_metrics</h2><p>The paper's values beside ours (simulated "
            "descents; the paper's flight-like telemetry is not public: the same kind of "
            "separation, not the same numbers).</p><table><tr><th>metric</th>"
            "<th>paper failed</th><th>ours failed</th><th>paper successful</th>"
            f"<th>ours successful</th></tr>{rows}</table>")


@dataclass(frozen=True)
class Claim:
    """One statement the demo makes, and whether it held."""

    text: str
    held: bool


def detection(summary: RunResult, onset: float | None, end: float) -> dict:
    """Alarm timing of a run against the event it names (times: simulated seconds).

    Alarms raised before ``onset`` (all of them without a fault) are false; the
    first alarm at or after it is the detection: its delay from the onset and
    its lead before ``end`` (the crash or the touchdown).
    """
    shift = summary.t_start - EPOCH  # 0: the log starts with the simulation
    raised = [a + shift for a, _, _ in summary.alarm_intervals_since_start]
    cut = math.inf if onset is None else onset
    false = [a for a in raised if a < cut]
    hits = [a for a in raised if a >= cut]
    first = hits[0] if hits else None
    return {"false_alarms": len(false), "first_false": false[0] if false else None,
            "detected_at": first,
            "delay_from_onset": None if first is None else first - onset,
            "lead_before_end": None if first is None else end - first}


def claims(results: dict) -> list[Claim]:
    """Return the demo's claims, each about the mechanism its scenario isolates."""
    (tel_s, s_s, d_s), (tel_b, s_b, d_b), (tel_f, s_f, d_f) = (
        results[k] for k in ("successful", "biased", "failed"))
    out = [Claim(f"successful descent {tel_s.outcome}, no alarm "
                 f"({d_s['false_alarms']} false)",
                 tel_s.outcome == "landed" and d_s["false_alarms"] == 0),
           Claim(f"biased descent (thrust -3 %, no fault) {tel_b.outcome}, no alarm at its "
                 f"gate transient ({d_b['false_alarms']} false; "
                 f"{len(s_b.warning_intervals_since_start)} warning(s))",
                 tel_b.outcome == "landed" and d_b["false_alarms"] == 0),
           Claim(f"failed descent {tel_f.outcome}; no alarm before the fault "
                 f"({d_f['false_alarms']} false)",
                 tel_f.outcome == "crashed" and d_f["false_alarms"] == 0)]
    if d_f["detected_at"] is not None:
        out.append(Claim(
            f"failed descent alarmed {d_f['delay_from_onset']:.1f} s after the fault's onset "
            f"({tel_f.events['fault']:.0f} s), {d_f['lead_before_end']:.1f} s before the crash "
            f"({tel_f.touchdown_speed:.1f} m/s at {tel_f.touchdown_t:.1f} s)",
            d_f["lead_before_end"] > 0.0))
    else:
        out.append(Claim("failed descent: the fault was never alarmed", False))
    return out


def warning_story(name: str, summary: RunResult, folder: Path, config) -> str:
    """Say, measured, whether a run warned and why (or why not) from its indicators.

    A run without a fault should not warn; a failed one should warn before its
    alarm. The figure is alpha / alpha_se where the warning could fire (valid,
    ||dX|| above ``warning_floor``): before the alarm for the failed run, over
    the whole run otherwise.
    """
    import numpy as np

    d = np.genfromtxt(folder / "indicators.csv", delimiter=",", names=True)
    est = config.estimator
    t = d["t"] - summary.t_start
    with np.errstate(divide="ignore", invalid="ignore"):
        z = d["alpha"] / d["alpha_se"]
    ok = (d["valid"] > 0) & (d["log_norm"] > math.log(est.warning_floor)) & np.isfinite(z)
    warns = summary.warning_intervals_since_start
    alarms = summary.alarm_intervals_since_start
    if name == "failed":
        t_alarm = alarms[0][0] if alarms else math.inf
        before = ok & (t < t_alarm)
        zmax = float(z[before].max()) if before.any() else math.nan
        if warns and warns[0][0] < t_alarm:
            return f"[ok] failed descent warned {t_alarm - warns[0][0]:.1f} s before its alarm"
        return (f"[--] failed descent: no warning before its alarm: its growth reached "
                f"{zmax:.1f} standard errors of its window slope before it (the warning needs "
                f"{est.warning_sigma:g})")
    if not warns:
        return f"[ok] {name} descent: no warning"
    said = []
    for a, _b in warns[:3]:  # the slope test raised each: what it saw before the raise
        near = ok & (t >= a - est.hold_s - 1e-9) & (t <= a + 1e-9)
        zmax = float(z[near].max()) if near.any() else math.nan
        norm = float(np.exp(d["log_norm"][near]).max()) if near.any() else math.nan
        said.append(f"at {a:.1f} s its error grew {zmax:.1f} standard errors (||dX|| up to "
                    f"{norm:.2f})")
    return f"[--] {name} descent warned: " + "; ".join(said)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.epilog = "exit codes: 0 every claim held; 1 a claim did not (named); 2 an error"
    p.add_argument("--out", type=Path, default=Path("falm-demo"),
                   help="output folder: bags/, replay/, report/")
    p.add_argument("--config", type=Path,
                   help="monitor configuration (default: the shipped config/demo.yaml)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                   help="rosbag2 storage of the bags the demo writes")


def run(args: argparse.Namespace) -> int:
    from .replay import replay_bag
    from .report import make_report
    from .sim import BIASED, FAILED, SUCCESS, T_GATE, simulate_many, write_bags

    cfg_path = args.config or demo_config_path()
    config = load_config(cfg_path)
    out: Path = args.out
    scenarios = (SUCCESS, BIASED, FAILED)
    results = {}
    for sc, tel in zip(scenarios, simulate_many(list(scenarios))):
        bag = write_bags(tel, out / "bags" / sc.name, storage=args.storage, epoch=EPOCH)
        summary = replay_bag(bag, config, out / "replay" / sc.name)
        onset = tel.events.get("fault")
        results[sc.name] = (tel, summary, detection(summary, onset, tel.touchdown_t))
        print(f"simulated {sc.name} descent: {tel.outcome} at t = {tel.touchdown_t:.1f} s, "
              f"{tel.touchdown_speed:.2f} m/s; bag {bag}")
    (_, s_s, _), (_, s_f, _) = results["successful"], results["failed"]
    print()
    print(lunar_table(s_f, s_s))
    beats = [k for k in PAPER_LUNAR if getattr(s_f, k) > getattr(s_s, k)]
    print(f"failed above successful on {len(beats)} of {len(PAPER_LUNAR)} metrics"
          + ("" if len(beats) == len(PAPER_LUNAR) else
             f" (not on: {', '.join(k for k in PAPER_LUNAR if k not in beats)})"))
    print()
    print("times below: seconds since each log's start (its first state message, "
          f"t_start = {EPOCH:.1f}), the simulator's clock; guidance gate (phase change) at "
          f"{T_GATE:.0f} s")
    for name, (_tel, s, _d) in results.items():
        iv = [f"{a:.1f}-{b:.1f} s ({c})" for a, b, c in s.alarm_intervals_since_start]
        wr = [f"{a:.1f}-{b:.1f} s" for a, b in s.warning_intervals_since_start]
        print(f"  {name:<11} alarm: {', '.join(iv) if iv else 'never raised'}; "
              f"warning: {', '.join(wr[:4]) + (' ...' if len(wr) > 4 else '') or 'none'}")
    checks = claims(results)
    print()
    for c in checks:
        print(f"  [{'ok' if c.held else 'FAILED'}] {c.text}")
    print("  the early warning (measured; not a claim the demo fails on):")
    for name, (_tel, s, _d) in results.items():
        print("    " + warning_story(name, s, out / "replay" / name, config))
    rel = {}  # the report's time base: seconds since each run's first sample
    for name, (tel, s, _d) in results.items():
        shift = EPOCH - s.t_start
        ev = {"gate": T_GATE + shift, "touchdown" if tel.outcome == "landed" else "crash":
              tel.touchdown_t + shift}
        if "fault" in tel.events:
            ev["fault"] = tel.events["fault"] + shift
        rel[name] = ev
    extra = (lunar_table_html(s_f, s_s) +
             "<p>Simulated powered lunar descents (falm_monitor.sim): state = navigation "
             "estimate, reference = guidance plan, phase = guidance phase. successful: "
             "nominal; biased: 3 % thrust shortfall, no fault, lands; failed: engine-lag "
             "fault with an over-correcting terminal gain from 690 s, no bias.</p><ul>"
             + "".join(f"<li>{'ok' if c.held else 'FAILED'}: {c.text}</li>" for c in checks)
             + "</ul>")
    rep = make_report([out / "replay" / n for n in ("failed", "biased", "successful")],
                      out / "report", "falm_monitor demo: simulated lunar descents", rel,
                      extra)
    print()
    print(f"outputs in {out}/: bags/ (ROS 2 bags), replay/ (indicators.csv, summary.json), "
          f"report/ (figures, {rep['html'].name})")
    print(f"open {rep['html']} in a browser")
    if not all(c.held for c in checks):
        print("the demo's claims did not all hold (FAILED above)", file=sys.stderr)
        return 1
    return 0
