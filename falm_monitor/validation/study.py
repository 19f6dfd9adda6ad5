"""The study (:func:`run_study`), its outputs, figures and ``falm validate-mc``."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import warnings_as_notes
from ..options import HelpFormatter
from .metrics import Realisation, aggregate, diff4, evaluate
from .system import (
    LABELS,
    PAPER,
    PAPER_REDUCTION,
    PAPER_WILCOXON,
    fa_rate,
    integrate_fixed,
    integrate_paper,
    jacobian_mu2,
)


# -- the study ----------------------------------------------------------------------------------
def initial_conditions(n: int, seed: int) -> np.ndarray:
    """Uniform in [-1, 1]^2, seeded (the same for any --jobs)."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, 2))


@dataclass(frozen=True)
class Study:
    n: int = 1000
    seed: int = 0
    dx0: float = 1e-2
    t_end: float = 20.0
    dt: float = 0.01
    substeps: int = 1
    bound: float = 10.0


def _run_chunk(args: tuple) -> list[Realisation]:
    protocol, study, start, x0 = args
    dx0 = np.tile([study.dx0, 0.0], (len(x0), 1))
    if protocol == "paper":
        tr = integrate_paper(x0, dx0, study.t_end, study.dt, study.bound)
    else:
        tr = integrate_fixed(x0, dx0, study.t_end, study.dt, study.substeps, study.bound)
    return evaluate(tr, protocol, start)


def run_study(study: Study, protocol: str, jobs: int = 1, progress: bool = False
              ) -> list[Realisation]:
    """All realisations of one protocol; identical results for any ``jobs``."""
    x0 = initial_conditions(study.n, study.seed)
    # the fixed-step integrator is bound by numpy call overhead: big batches pay
    size = 25 if protocol == "paper" else max(250, -(-study.n // jobs))
    chunks = [(protocol, study, i, x0[i:i + size]) for i in range(0, study.n, size)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=study.n, unit="real", desc=f"{protocol} protocol", file=sys.stderr,
                   leave=False)
    rows: list[Realisation] = []
    if jobs > 1:
        from ..io import procs

        # spawned, guarded and capped at the processors there are (--jobs 100000 starts 2)
        with procs.pool(jobs, procs.spawn_context()) as ex:
            for part in ex.map(_run_chunk, chunks):
                rows += part
                if bar:
                    bar.update(len(part))
    else:
        for c in chunks:
            part = _run_chunk(c)
            rows += part
            if bar:
                bar.update(len(part))
    if bar:
        bar.close()
    return rows


def format_table(results: dict[str, dict]) -> str:
    """Metric, paper Jacobian, ours Jacobian, paper proposed, ours proposed (per protocol)."""
    lines = []
    for protocol, res in results.items():
        lines.append(f"protocol: {protocol}  ({res['n_compared']} of {res['n_realisations']} "
                     f"realisations compared; {res['n_escaped']} escaped, "
                     f"{res['escaped_treatment']}d)")
        head = (f"{'Metric':<30} {'paper Jac':>11} {'ours Jac':>11} {'paper prop':>11} "
                f"{'ours prop':>11}")
        lines += [head, "-" * len(head)]
        for key, label in LABELS.items():
            pj, pp = PAPER[key]
            oj, op = res[key]
            lines.append(f"{label:<30} {pj:>11.4g} {oj:>11.4g} {pp:>11.4g} {op:>11.4g}")
        lines.append(f"{'Mean RMSE Reduction %':<30} {PAPER_REDUCTION:>11.4g} "
                     f"{res['mean_rmse_reduction_percent']:>11.4g}")
        lines.append(f"{'Wilcoxon p-value':<30} {PAPER_WILCOXON:>11.3g} "
                     f"{res['wilcoxon_p']:>11.3g}")
        lines.append(f"{'Wins (proposed / Jacobian)':<30} {'1000 / 0':>11} "
                     f"{res['proposed_wins']:>5} / {res['jacobian_wins']}")
        lines.append("")
    return "\n".join(lines)


def write_outputs(out: Path, results: dict[str, dict], rows: dict[str, list[Realisation]],
                  study: Study) -> None:
    out.mkdir(parents=True, exist_ok=True)
    payload = {"study": study.__dict__, "paper": {k: list(v) for k, v in PAPER.items()},
               "paper_mean_rmse_reduction_percent": PAPER_REDUCTION,
               "paper_wilcoxon_p": PAPER_WILCOXON, "protocols": results}
    (out / "mc_results.json").write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    for protocol, rr in rows.items():
        with open(out / f"mc_realisations_{protocol}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            fields = list(Realisation.__dataclass_fields__)
            w.writerow([f for f in fields if f != "x0"] + ["x0_1", "x0_2"])
            for r in rr:
                d = r.__dict__
                w.writerow([d[f] for f in fields if f != "x0"] + list(r.x0))


@warnings_as_notes("Monte Carlo figures")
def plots(out: Path, study: Study, rows: dict[str, list[Realisation]]) -> list[Path]:
    """Write the paper's four Monte Carlo figures as PNG (matplotlib, headless)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    protocol = "paper" if "paper" in rows else next(iter(rows))
    rr = rows[protocol]
    # a representative realisation: median proposed RMSE among non-escaped ones
    calm = sorted((r for r in rr if not r.escaped), key=lambda r: r.rmse_fa)
    rep = calm[len(calm) // 2] if calm else rr[0]
    x0 = np.array([rep.x0])
    dx0 = np.array([[study.dx0, 0.0]])
    tr = (integrate_paper(x0, dx0, study.t_end, study.dt, study.bound) if protocol == "paper"
          else integrate_fixed(x0, dx0, study.t_end, study.dt, study.substeps, study.bound))
    lnorm = np.log(np.linalg.norm(tr.dx[0], axis=1) / study.dx0)
    true = np.gradient(lnorm, study.dt) if protocol == "paper" else diff4(lnorm, study.dt)
    def save(fig, ax, name: str) -> None:
        ax.legend()
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(tr.t, true, "k", lw=2, label="observed growth rate")
    ax.plot(tr.t, fa_rate(tr.xn[0], tr.dx[0]), "C0--", label="finite-amplitude measure")
    ax.plot(tr.t, jacobian_mu2(tr.xn[0]), "C3:", label="Jacobian measure mu_2(J)")
    ax.set(xlabel="t [s]", ylabel="growth rate [1/s]",
           title=f"realisation {rep.index}, x0 = ({rep.x0[0]:.3f}, {rep.x0[1]:.3f})")
    save(fig, ax, "mc_prediction.png")
    rj = np.array([r.rmse_jac for r in rr])
    rf = np.array([r.rmse_fa for r in rr])
    fig, ax = plt.subplots(figsize=(7, 4))
    bins = np.logspace(np.log10(max(min(rf.min(), rj.min()), 1e-12)),
                       np.log10(max(rj.max(), rf.max())), 50)
    ax.hist(rj, bins=bins, alpha=0.6, label="Jacobian", color="C3")
    ax.hist(rf, bins=bins, alpha=0.6, label="finite-amplitude", color="C0")
    ax.set(xscale="log", xlabel="RMSE [1/s]", ylabel="realisations", title="RMSE distribution")
    save(fig, ax, "mc_rmse.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist([r.pearson_jac for r in rr if math.isfinite(r.pearson_jac)], bins=40, alpha=0.6,
            color="C3", label="Jacobian")
    ax.hist([r.pearson_fa for r in rr if math.isfinite(r.pearson_fa)], bins=40, alpha=0.6,
            color="C0", label="finite-amplitude")
    ax.set(xlabel="Pearson correlation with the observed rate", ylabel="realisations",
           title="correlation")
    save(fig, ax, "mc_correlation.png")
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.loglog(rj, rf, ".", ms=3)
    lim = [min(rj.min(), rf.min()), max(rj.max(), rf.max())]
    ax.plot(lim, lim, "k--", lw=1, label="equal error")
    ax.set(xlabel="Jacobian RMSE", ylabel="finite-amplitude RMSE",
           title="per-realisation dominance")
    save(fig, ax, "mc_dominance.png")
    return paths


# -- command line -------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.add_argument("--n", type=int, default=1000, help="realisations")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial conditions")
    p.add_argument("--protocol", choices=("paper", "exact", "both"), default="paper",
                   help="paper: separate RK45 solves as in the paper; exact: joint, accurate")
    p.add_argument("--dx0", type=float, default=1e-2, help="initial perturbation along x1")
    p.add_argument("--t-end", type=float, default=20.0, help="end time [s]")
    p.add_argument("--dt", type=float, default=0.01, help="output grid step [s]")
    p.add_argument("--bound", type=float, default=10.0,
                   help="escape bound on ||x|| (terminal event)")
    p.add_argument("--escaped", choices=("truncate", "exclude"), default="truncate",
                   help="escaped realisations: metrics up to the escape, or left out")
    p.add_argument("--jobs", type=int, default=1, help="processes (results do not depend on it)")
    p.add_argument("--out", type=Path, default=Path("falm-mc"), help="output folder")
    p.add_argument("--plots", action="store_true", help="write the four figures as PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


#: what one run may ask for: beyond these a typo becomes hours of work and gigabytes
MAX_STEPS = 1e7
MAX_REALISATIONS = 1_000_000
#: the smallest initial perturbation: the integrators' absolute tolerance (system.py)
MIN_DX0 = 1e-12


def run(args: argparse.Namespace) -> int:
    from ..errors import FalmError

    if args.n < 2 or args.jobs < 1 or not (args.dt > 0 and args.t_end > args.dt * 4):
        raise FalmError("need --n >= 2, --jobs >= 1 and --t-end of at least 4 --dt")
    if not (args.dx0 != 0 and math.isfinite(args.dx0) and 1 < args.bound < math.inf):
        raise FalmError("need a finite non-zero --dx0 and a finite --bound > 1")
    if abs(args.dx0) < MIN_DX0:  # below the integrators' atol: the difference is rounding
        raise FalmError(f"--dx0 {args.dx0:g}: below the integrators' absolute tolerance, the "
                        f"perturbation is rounding; give |--dx0| >= {MIN_DX0:g}")
    if not (math.isfinite(args.t_end) and args.t_end / args.dt <= MAX_STEPS):
        raise FalmError(f"--t-end {args.t_end:g} / --dt {args.dt:g}: at most {MAX_STEPS:g} "
                        "grid steps (a finite --t-end, a coarser --dt)")
    if args.seed < 0 or args.n > MAX_REALISATIONS:
        raise FalmError(f"need --seed >= 0 and --n <= {MAX_REALISATIONS}")
    if abs(args.dx0) >= args.bound:
        raise FalmError(f"--dx0 {args.dx0:g} starts beyond --bound {args.bound:g}: every "
                        "realisation would have escaped at t = 0; give a smaller --dx0")
    study = Study(n=args.n, seed=args.seed, dx0=args.dx0, t_end=args.t_end, dt=args.dt,
                  bound=args.bound)
    protocols = ["paper", "exact"] if args.protocol == "both" else [args.protocol]
    progress = not args.quiet and sys.stderr.isatty()
    rows = {p: run_study(study, p, args.jobs, progress) for p in protocols}
    results = {p: aggregate(rows[p], args.escaped) for p in protocols}
    print(format_table(results))
    write_outputs(args.out, results, rows, study)
    if args.plots:
        for path in plots(args.out, study, rows):
            print(f"figure: {path}")
    print(f"outputs: {args.out}/mc_results.json, per-realisation CSV")
    return 0
