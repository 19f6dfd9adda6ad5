"""``falm campaign``: seeded descents with faults, every detector, ROC/AMOC and a table.

Writes into ``--out``: ``campaign.json`` (settings, counts, every detector's
curve, the matched table), ``runs.csv`` (one row per run: truth and each
detector at its 1-in-10 threshold), ``roc.png``, ``amoc.png`` and
``report.html``. The folder is written whole or not at all.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

from ..config import load_config
from ..errors import InputError
from ..io import procs
from ..io.results.outputs import RunOutput
from ..options import HelpFormatter
from ..sim import LANDING
from .detectors import default_detectors
from .evaluate import calibrate_warning, evaluate_runs, nominal_covariance, whitened_config
from .metrics import BUDGETS, curves, matched, operating_point
from .report import figures, write_html, write_json, write_runs_csv
from .runs import (
    DEFAULT_DRAWS,
    ONSET,
    draw_scenarios,
    nominal_flight_scenarios,
    training_scenarios,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.epilog = ("exit codes: 0 done; 2 bad usage or an output error (one line on stderr). "
                "The fault model and labels: falm_monitor/campaign/runs.py; the metrics: "
                "falm_monitor/campaign/metrics.py")
    p.add_argument("--n", type=int, default=300, help="number of simulated descents")
    p.add_argument("--seed", type=int, default=1, help="campaign seed (runs are reproducible)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="worker processes (results do not depend on it)")
    p.add_argument("--train", type=int, default=20,
                   help="nominal training runs for the chi-square baseline's covariance")
    p.add_argument("--calibrate", type=int, default=200, metavar="N",
                   help="runs of nominal flight (nominal and benign-transient draws, seeded "
                        "apart) the warning_sigma is calibrated on")
    p.add_argument("--batch", type=int, default=25,
                   help="runs simulated together (vectorised) per work unit")
    p.add_argument("--config", type=Path,
                   help="monitor configuration of the lander (default: config/demo.yaml)")
    p.add_argument("--out", type=Path, default=Path("falm-campaign"), help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier campaign in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no table")


def run_campaign(n: int, seed: int, config, jobs: int = 1, train: int = 20, batch: int = 25,
                 progress: bool = False, calibrate: int = 200) -> tuple[list[dict], list, dict]:
    """Simulate and evaluate a campaign; return (records, detectors, meta)."""
    wall = time.perf_counter()
    runs = draw_scenarios(n, seed)
    cov = nominal_covariance(training_scenarios(train, seed), config)
    stream = nominal_flight_scenarios(calibrate, seed)
    sigma_cal, cal = calibrate_warning(stream, config, jobs)
    whitened, phased, white = whitened_config(stream, config, jobs)
    chunks = [runs[i:i + batch] for i in range(0, len(runs), batch)]
    records: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs), unit="run", file=sys.stderr, desc="campaign")
    if jobs > 1 and len(chunks) > 1:
        ctx = procs.spawn_context()
        with procs.pool(min(jobs, len(chunks)), ctx) as pool:
            futs = [pool.submit(evaluate_runs, c, config, cov, None, sigma_cal, whitened,
                                 phased)
                    for c in chunks]
            for fut, c in zip(futs, chunks):
                records += fut.result()
                if bar is not None:
                    bar.update(len(c))
    else:
        for c in chunks:
            records += evaluate_runs(c, config, cov, None, sigma_cal, whitened, phased)
            if bar is not None:
                bar.update(len(c))
    if bar is not None:
        bar.close()
    records.sort(key=lambda r: r["run"])
    meta = {"n_runs": n, "seed": seed, "n_train": train,
            "runs_by_kind": dict(sorted(Counter(r["kind"] for r in records).items())),
            "outcomes": dict(sorted(Counter(r["label"].outcome for r in records).items())),
            "n_failed": sum(r["label"].failed for r in records),
            "landing": asdict(LANDING), "onset_s": list(ONSET),
            "draws": [{"name": d.name, "share": d.share, "harmful": d.harmful,
                       "ranges": d.ranges} for d in DEFAULT_DRAWS],
            "hold_s": config.estimator.hold_s, "clear_s": config.estimator.clear_s,
            "wall_s": time.perf_counter() - wall, "jobs": jobs}
    meta["warning_calibration"] = cal
    meta["whitening"] = white
    return records, default_detectors(config, cov, sigma_cal, whitened, phased), meta


def format_table(curves_, detectors) -> str:
    head = (f"{'detector':<38} {'budget':>7} {'threshold':>10} {'P(detect)':>10} "
            f"{'lead med':>9} {'lead p10':>9} {'delay med':>9} {'FA/desc':>8}")
    lines = [head, "-" * len(head)]

    def f(x, w):
        return f"{'-':>{w}}" if x is None or x != x else f"{x:>{w}.3g}"

    for d in detectors:
        for b in BUDGETS:
            p = matched(curves_[d.name], b)
            if p is None:
                lines.append(f"{d.label:<38} {'1/' + format(1 / b, '.0f'):>7}  not reached")
                continue
            lines.append(f"{d.label:<38} {'1/' + format(1 / b, '.0f'):>7} "
                         f"{f(p.threshold, 10)} {f(p.p_detect, 10)} {f(p.lead_median, 9)} "
                         f"{f(p.lead_p10, 9)} {f(p.delay_median, 9)} "
                         f"{f(p.fa_per_descent, 8)}")
        for mark, value in d.marks().items():
            op = operating_point(curves_[d.name], d, value)
            if op is not None:
                lines.append(f"{'  ' + mark + ' (' + format(value, 'g') + ')':<38} {'':>7} "
                             f"{f(op.threshold, 10)} {f(op.p_detect, 10)} "
                             f"{f(op.lead_median, 9)} {f(op.lead_p10, 9)} "
                             f"{f(op.delay_median, 9)} {f(op.fa_per_descent, 8)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..demo import demo_config_path

    if args.n < 1 or args.jobs < 1 or args.batch < 1 or args.train < 2 or args.calibrate < 1:
        raise InputError("--n, --jobs, --batch and --calibrate must be at least 1, --train at "
                         "least 2")
    config = load_config(args.config or demo_config_path())
    with RunOutput(args.out, args.overwrite) as out:
        records, dets, meta = run_campaign(args.n, args.seed, config, args.jobs, args.train,
                                           args.batch, progress=not args.quiet,
                                           calibrate=args.calibrate)
        cur = curves(records, dets)
        meta["config"] = str(args.config or demo_config_path())
        write_json(out.path / "campaign.json", meta, cur, dets)
        write_runs_csv(out.path / "runs.csv", records, cur, dets)
        figs = figures(out.path, cur, dets)
        write_html(out.path / "report.html", meta, cur, dets, figs)
        out.commit()
    if not args.quiet:
        print(f"{meta['n_runs']} runs ({meta['n_failed']} failed) in {meta['wall_s']:.0f} s; "
              f"by kind: {meta['runs_by_kind']}")
        print(format_table(cur, dets))
    print(f"campaign: {args.out}/campaign.json, runs.csv, roc.png, amoc.png, report.html")
    return 0
