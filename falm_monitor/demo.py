"""The whole pipeline on the embedded default: simulated lunar descents, end to end.

``falm demo [--out DIR]`` simulates a successful and a failed powered descent
(:mod:`falm_monitor.sim`), writes them as ROS 2 bags (mcap), replays both with
the shipped ``config/demo.yaml`` exactly as ``falm replay`` would, prints Table
``tab:lunar_metrics`` for failed vs successful with the paper's values beside
ours, states when the alarm rose against the simulated touchdown failure, and
writes the six telemetry figures and an HTML report.

The simulator is not tuned to the paper's numbers (its telemetry is not public):
the table shows the same *kind* of separation, not the same values.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import load_config
from .errors import FalmError

#: Table tab:lunar_metrics of the paper: metric -> (failed, successful).
PAPER_LUNAR = {
    "alpha_max": ("Peak Growth Rate alpha_max", 0.1374, 7.4e-5),
    "alpha_mean": ("Mean Growth Rate", -0.00349, -0.00207),
    "instability_frequency": ("Instability Frequency", 0.1073, 0.0466),
    "cumulative_instability": ("Cumulative Instability", 1.5203, 0.00068),
    "beta_max": ("Peak Variability beta_max", 0.6559, 1e-6),
}
PAPER_NOTE = {"beta_max": "< 1e-6"}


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


def lunar_table(failed: dict, success: dict) -> str:
    head = (f"{'Metric':<30} {'paper failed':>13} {'ours failed':>12} "
            f"{'paper success':>14} {'ours success':>13}")
    lines = ["Table tab:lunar_metrics (simulated descents; the paper's flight-like telemetry "
             "is not public)", head, "-" * len(head)]
    for key, (label, pf, ps) in PAPER_LUNAR.items():
        ps_txt = PAPER_NOTE.get(key, f"{ps:.4g}")
        lines.append(f"{label:<30} {pf:>13.4g} {failed[key]:>12.4g} {ps_txt:>14} "
                     f"{success[key]:>13.4g}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("falm-demo"),
                   help="output folder (default ./falm-demo)")
    p.add_argument("--config", type=Path, help="monitor configuration (default: demo.yaml)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")


def run(args: argparse.Namespace) -> int:
    from .replay import replay_bag
    from .report import make_report
    from .sim import FAILED, SUCCESS, simulate, write_bags

    cfg_path = args.config or demo_config_path()
    config = load_config(cfg_path)
    out: Path = args.out
    results = {}
    for sc in (SUCCESS, FAILED):
        tel = simulate(sc)
        bag = write_bags(tel, out / "bags" / sc.name, storage=args.storage)
        summary = replay_bag(bag, config, out / "replay" / sc.name)
        results[sc.name] = (tel, summary)
        print(f"simulated {sc.name} descent: {tel.outcome} at t = {tel.touchdown_t:.1f} s, "
              f"{tel.touchdown_speed:.2f} m/s; bag {bag}")
    (tel_f, s_f), (tel_s, s_s) = results["failed"], results["successful"]
    print()
    print(lunar_table(s_f, s_s))
    print()
    beats = [k for k in PAPER_LUNAR if s_f[k] > s_s[k]]
    print(f"failed above successful on {len(beats)} of {len(PAPER_LUNAR)} metrics"
          + ("" if len(beats) == len(PAPER_LUNAR) else
             f" (not on: {', '.join(k for k in PAPER_LUNAR if k not in beats)})"))
    epoch = s_f["t_start"]
    for name, (_tel, s) in results.items():
        t0 = s["t_start"]
        iv = [f"{a - t0:.1f}-{b - t0:.1f} s ({c})" for a, b, c in s["alarm_intervals"]]
        print(f"alarm, {name}: {', '.join(iv) if iv else 'never raised'}")
    if tel_f.outcome != "landed" and s_f["alarm_intervals"]:
        terminal = [a - epoch for a, _, _ in s_f["alarm_intervals"]
                    if a - epoch >= (tel_f.events.get("anomaly_end") or 0.0)]
        if terminal:
            lead = tel_f.touchdown_t - terminal[0]
            print(f"lead time: the terminal alarm rose at {terminal[0]:.1f} s, "
                  f"{lead:.1f} s before the failed touchdown ({tel_f.touchdown_speed:.1f} m/s "
                  f"at {tel_f.touchdown_t:.1f} s)")
    events = {
        "failed": {"anomaly": tel_f.events.get("anomaly_start", float("nan")),
                   "fault": tel_f.events.get("terminal_fault", float("nan")),
                   "crash": tel_f.touchdown_t},
        "successful": {"touchdown": tel_s.touchdown_t},
    }
    extra = ("<p>Simulated successful and failed powered lunar descents "
             "(falm_monitor.sim): state = navigation estimate, reference = guidance "
             "plan. Failed: thrust dispersion, a guidance-engine interaction at 290-318 s, "
             "and a terminal engine-lag fault with an over-correcting gain from 690 s.</p>")
    rep = make_report([out / "replay" / "failed", out / "replay" / "successful"],
                      out / "report", "falm_monitor demo: simulated lunar descents", events,
                      extra)
    print()
    print(f"outputs in {out}/: bags/ (ROS 2 bags), replay/ (indicators.csv, summary.json), "
          f"report/ (figures, {rep['html'].name})")
    print(f"open {rep['html']} in a browser")
    return 0
