"""Reproduce the paper's Monte Carlo table (``tab:mc_results``): ``falm validate-mc``.

System ``eq:mc_system``: ``x1' = -x1 + 2 x2 - x1 x2``, ``x2' = -2 x2 + x1^3 - x1^2 x2``;
initial conditions uniform in [-1, 1]^2 (seeded), ``dx0 = 1e-2 [1, 0]``, t in [0, 20].
Per realisation the true growth rate ``d/dt ln(||dx|| / ||dx0||)`` (``eq:true_growth_mc``)
is compared with the Jacobian prediction ``mu_2(J(x_n(t)))`` and the
finite-amplitude prediction ``m_2(f; x_n(t), dx(t))`` on a uniform grid.

Two protocols (theory.md section 5):

* ``paper``: as the paper, nominal and perturbed trajectories integrated
  separately with an embedded Runge-Kutta 4(5) (scipy's RK45, the ode45 method)
  at rtol 1e-10, atol 1e-12, sampled on the grid; ``dx = x_p - x_n``; the true
  rate by numerical differentiation (``numpy.gradient``, MATLAB's ``gradient``).
  ``||dx||`` decays to about 1e-11, near atol, so the late ``dx`` -- and the true
  rate made from it -- carry integration noise: the "proposed" error of the paper.
* ``exact``: the pair integrated jointly as ``(x_n, dx)`` with the perturbation's
  own right-hand side ``f(x_n + dx) - f(x_n)`` expanded algebraically (no
  cancellation), all realisations at once with a fixed-step 8th-order Runge-Kutta
  (the DOP853 tableau) that keeps relative accuracy however small dx gets; true
  rate by 4th-order central differences. For p = 2 the finite-amplitude measure
  *is* the growth rate, and its remaining error is that of the differentiation.

Escape: about 5 % of the initial conditions leave to infinity in finite time
(near the saddle at (-1, -1/3)). A realisation escapes when ``||x_n||`` or
``||x_n + dx||`` exceeds ``bound`` (a terminal event in both protocols, so
nothing hangs); by default it enters the table truncated at the event (metrics
over the grid before it), with ``--escaped exclude`` it is left out; the count is
printed either way.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cli import HelpFormatter

DX0 = (1e-2, 0.0)

#: Table tab:mc_results of the paper: metric -> (Jacobian, Proposed).
PAPER = {
    "median_rmse": (0.5977, 0.00310),
    "mean_rmse": (1.04e4, 3.292),
    "mean_mae": (234.518, 0.0791),
    "mean_max_error": (4.76e5, 153.635),
    "median_spearman": (-0.428, 0.762),
    "mean_spearman": (0.032, 0.769),
    "mean_pearson": (0.424, 0.990),
}
PAPER_REDUCTION = 99.97
PAPER_WILCOXON = 3.33e-165
LABELS = {
    "median_rmse": "Median RMSE",
    "mean_rmse": "Mean RMSE",
    "mean_mae": "Mean MAE",
    "mean_max_error": "Mean Maximum Error",
    "median_spearman": "Median Spearman Correlation",
    "mean_spearman": "Mean Spearman Correlation",
    "mean_pearson": "Mean Pearson Correlation",
}


# -- the system ------------------------------------------------------------------------
def mc_field(x: np.ndarray) -> np.ndarray:
    """``eq:mc_system`` on arrays (..., 2)."""
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([-x1 + 2.0 * x2 - x1 * x2, -2.0 * x2 + x1**3 - x1 * x1 * x2], axis=-1)


def mc_increment(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``f(x + d) - f(x)`` expanded: exact finite-amplitude increment, no cancellation."""
    x1, x2, d1, d2 = x[..., 0], x[..., 1], d[..., 0], d[..., 1]
    g1 = -d1 + 2.0 * d2 - (x1 * d2 + d1 * x2 + d1 * d2)
    g2 = (-2.0 * d2 + d1 * (3.0 * x1 * x1 + 3.0 * x1 * d1 + d1 * d1)
          - (x1 * x1 * d2 + 2.0 * x1 * d1 * x2 + 2.0 * x1 * d1 * d2 + d1 * d1 * x2
             + d1 * d1 * d2))
    return np.stack([g1, g2], axis=-1)


def jacobian_mu2(x: np.ndarray) -> np.ndarray:
    """``mu_2(J(x))`` of ``eq:mc_system`` in closed form (2x2 symmetric part)."""
    x1, x2 = x[..., 0], x[..., 1]
    a = -1.0 - x2
    b = 2.0 - x1
    c = 3.0 * x1 * x1 - 2.0 * x1 * x2
    d = -2.0 - x1 * x1
    return 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + 0.25 * (b + c) ** 2)


def fa_rate(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Finite-amplitude prediction ``m_2 = <dx, df> / ||dx||^2`` (``eq:lognorm_first``)."""
    g = mc_increment(x, dx)
    return np.einsum("...i,...i->...", dx, g) / np.einsum("...i,...i->...", dx, dx)


def _joint_rhs(z: np.ndarray) -> np.ndarray:
    """(x_n, dx) -> (f(x_n), f(x_n + dx) - f(x_n)) for z of shape (..., 4)."""
    return np.concatenate([mc_field(z[..., :2]), mc_increment(z[..., :2], z[..., 2:])], axis=-1)


# -- integration ----------------------------------------------------------------------------
@dataclass
class Trajectories:
    """Sampled trajectories of many realisations on one grid.

    ``xn``, ``dx``: (R, T, 2), NaN after an escape; ``t`` (T,); ``escape_t`` (R,)
    (inf for none); ``valid`` (R, T) marks grid points before the escape.
    """

    t: np.ndarray
    xn: np.ndarray
    dx: np.ndarray
    escape_t: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.t[None, :] < self.escape_t[:, None]


def _tableau():
    try:
        from scipy.integrate._ivp import dop853_coefficients as dc
    except ImportError as err:  # pragma: no cover - scipy has had it since 1.4
        raise RuntimeError("scipy's DOP853 coefficients are not available") from err
    s = dc.N_STAGES
    return dc.A[:s, :s], dc.B, dc.C[:s]


def _joint_rhs_cm(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`_joint_rhs` on component-major arrays (4, R), written into ``out``.

    Factored to few array operations (the fixed-step study is bound by their
    count): ``f2 = -2 x2 + x1^2 (x1 - x2)`` and, for the increment,
    ``g1 = -d1 + d2 (2 - x1 - d1) - d1 x2`` and
    ``g2 = d1 (3 x1^2 + d1 (3 x1 + d1) - (x2 + d2)(2 x1 + d1)) - d2 (2 + x1^2)``.
    """
    x1, x2, d1, d2 = z
    sq = x1 * x1
    two_m = 2.0 - x1
    out[0] = x2 * two_m - x1
    out[1] = sq * (x1 - x2) - 2.0 * x2
    out[2] = d2 * (two_m - d1) - d1 * x2 - d1
    out[3] = d1 * (3.0 * sq + d1 * (3.0 * x1 + d1) - (x2 + d2) * (x1 + x1 + d1)) \
        - d2 * (2.0 + sq)
    return out


def integrate_fixed(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, substeps: int,
                    bound: float) -> Trajectories:
    """All realisations at once: fixed-step 8th-order RK on the joint system.

    ``x0``, ``dx0`` (R, 2); output every ``dt`` on [0, t_end], ``substeps`` RK steps
    per output step. A realisation whose ``||x_n||`` or ``||x_n + dx||`` passes
    ``bound`` is stopped; its escape time is interpolated within the step. The
    work is element-wise per realisation, so a realisation's result does not
    depend on which others share the batch (``--jobs`` cannot change results).
    """
    A, B, C = _tableau()
    S = len(B)
    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    h = dt / substeps
    hA = [h * A[i, :i] for i in range(S)]
    hB = h * B
    z = np.ascontiguousarray(np.concatenate([x0, dx0], axis=1).T, dtype=float)  # (4, R)
    out = np.full((nt, 4, R), np.nan)
    out[0] = z
    alive = np.ones(R, dtype=bool)
    esc = np.full(R, np.inf)
    K = np.empty((S, 4, R))
    Kf = K.reshape(S, -1)
    stage = np.empty((4, R))

    def size(zz: np.ndarray) -> np.ndarray:
        n1 = zz[0] * zz[0] + zz[1] * zz[1]
        a, b = zz[0] + zz[2], zz[1] + zz[3]
        return np.sqrt(np.maximum(n1, a * a + b * b))

    prev_size = size(z)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, nt):
            for sub in range(substeps):
                _joint_rhs_cm(z, K[0])
                for i in range(1, S):
                    stage[...] = z
                    stage += (hA[i] @ Kf[:i]).reshape(4, R)
                    _joint_rhs_cm(stage, K[i])
                znew = z + (hB @ Kf).reshape(4, R)
                sz = size(znew)
                gone = alive & ~(sz <= bound)  # also NaN/inf
                if gone.any():
                    tk = t[k - 1] + sub * h
                    jump = np.where(np.isfinite(sz[gone]), sz[gone] - prev_size[gone], np.inf)
                    frac = np.clip((bound - prev_size[gone]) / jump, 0.0, 1.0)
                    esc[gone] = tk + h * np.nan_to_num(frac, nan=0.0)
                    alive &= ~gone
                    znew[:, ~alive] = 0.0  # frozen: keeps the arithmetic finite
                z = znew
                prev_size = sz  # frozen rows are already out of `alive`
            out[k] = z  # escaped rows: NaN from their escape on, set below
            if not alive.any():
                break
    gone_at = t[:, None] >= esc[None, :]  # (T, R): grid points at or after the escape
    out[np.broadcast_to(gone_at[:, None, :], out.shape)] = np.nan
    traj = out.transpose(2, 0, 1)  # (R, T, 4)
    return Trajectories(t, traj[:, :, :2], traj[:, :, 2:], esc)


def _escape_event(bound: float, joint: bool):
    def ev(_t, z):
        if joint:
            return bound - max(math.hypot(z[0], z[1]), math.hypot(z[0] + z[2], z[1] + z[3]))
        return bound - math.hypot(z[0], z[1])

    ev.terminal = True
    ev.direction = -1
    return ev


def integrate_loop(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, bound: float,
                   method: str = "DOP853", rtol: float = 1e-10, atol: float = 1e-12
                   ) -> Trajectories:
    """One ``solve_ivp`` per realisation on the joint system (the benchmark baseline)."""
    from scipy.integrate import solve_ivp

    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    out = np.full((R, nt, 4), np.nan)
    esc = np.full(R, np.inf)
    ev = _escape_event(bound, joint=True)
    for r in range(R):
        z0 = np.concatenate([x0[r], dx0[r]])
        sol = solve_ivp(lambda _t, z: _joint_rhs(z), (0.0, t_end), z0, method=method,
                        t_eval=t, rtol=rtol, atol=atol, events=ev)
        out[r, : sol.y.shape[1]] = sol.y.T
        if sol.t_events[0].size:
            esc[r] = float(sol.t_events[0][0])
    return Trajectories(t, out[:, :, :2], out[:, :, 2:], esc)


def integrate_paper(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, bound: float
                    ) -> Trajectories:
    """Integrate as the paper: nominal and perturbed apart, RK45, rtol 1e-10, atol 1e-12."""
    from scipy.integrate import solve_ivp

    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    xn = np.full((R, nt, 2), np.nan)
    xp = np.full((R, nt, 2), np.nan)
    esc = np.full(R, np.inf)
    ev = _escape_event(bound, joint=False)
    for r in range(R):
        for start, arr in ((x0[r], xn), (x0[r] + dx0[r], xp)):
            sol = solve_ivp(lambda _t, z: mc_field(z), (0.0, t_end), start, method="RK45",
                            t_eval=t, rtol=1e-10, atol=1e-12, events=ev)
            arr[r, : sol.y.shape[1]] = sol.y.T
            if sol.t_events[0].size:
                esc[r] = min(esc[r], float(sol.t_events[0][0]))
    return Trajectories(t, xn, xp - xn, esc)


# -- rates and metrics -----------------------------------------------------------------------
def _diff4(y: np.ndarray, h: float) -> np.ndarray:
    """4th-order finite-difference derivative along the last axis (one-sided at ends)."""
    d = np.full_like(y, np.nan)
    n = y.shape[-1]
    if n < 5:
        return np.gradient(y, h, axis=-1) if n >= 2 else d
    d[..., 2:-2] = (y[..., :-4] - 8 * y[..., 1:-3] + 8 * y[..., 3:-1] - y[..., 4:]) / (12 * h)
    c = np.array([-25, 48, -36, 16, -3]) / (12 * h)
    d[..., 0] = y[..., :5] @ c
    d[..., 1] = (y[..., :5] @ np.array([-3, -10, 18, -6, 1])) / (12 * h)
    d[..., -1] = -(y[..., -1:-6:-1] @ c)
    d[..., -2] = -(y[..., -1:-6:-1] @ (np.array([-3, -10, 18, -6, 1]) / (12 * h))) * 1.0
    return d


@dataclass
class Realisation:
    """Per-realisation metrics of both predictions against the true rate."""

    index: int
    x0: tuple[float, float]
    escaped: bool
    escape_t: float
    n_points: int
    rmse_jac: float
    rmse_fa: float
    mae_jac: float
    mae_fa: float
    max_jac: float
    max_fa: float
    pearson_jac: float
    pearson_fa: float
    spearman_jac: float
    spearman_fa: float


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def _rank(a: np.ndarray) -> np.ndarray:
    from scipy.stats import rankdata

    return rankdata(a)


def _rows_corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Pearson correlation of (R, T) arrays (NaN for a constant row)."""
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (a * b).sum(axis=1) / den, np.nan)


def evaluate(tr: Trajectories, protocol: str, start_index: int = 0) -> list[Realisation]:
    """Compute the true rate, both predictions and their error metrics per realisation.

    Realisations that ran the whole grid are evaluated together (row-wise array
    operations); the rest (escaped ones) one by one on their truncated grid. A
    row's numbers depend on that row alone, whatever else is in the batch.
    """
    from scipy.stats import rankdata

    h = tr.t[1] - tr.t[0]
    R, T = tr.escape_t.shape[0], len(tr.t)
    finite = tr.valid & np.all(np.isfinite(tr.dx), axis=2)
    full = finite.all(axis=1)
    out: list[Realisation | None] = [None] * R
    idx = np.flatnonzero(full)
    if len(idx):
        xn, dx = tr.xn[idx], tr.dx[idx]
        lnorm = np.log(np.sqrt(np.einsum("rti,rti->rt", dx, dx)) / math.hypot(*DX0))
        true = np.gradient(lnorm, h, axis=1) if protocol == "paper" else _diff4(lnorm, h)
        jac = jacobian_mu2(xn)
        fa = fa_rate(xn, dx)
        ej, ef = jac - true, fa - true
        ok = np.isfinite(ej).all(axis=1) & np.isfinite(ef).all(axis=1)
        rt, rj, rf = rankdata(true, axis=1), rankdata(jac, axis=1), rankdata(fa, axis=1)
        stats = (np.sqrt(np.mean(ej**2, axis=1)), np.sqrt(np.mean(ef**2, axis=1)),
                 np.mean(np.abs(ej), axis=1), np.mean(np.abs(ef), axis=1),
                 np.max(np.abs(ej), axis=1), np.max(np.abs(ef), axis=1),
                 _rows_corr(jac, true), _rows_corr(fa, true),
                 _rows_corr(rj, rt), _rows_corr(rf, rt))
        for j, r in enumerate(idx):
            if not ok[j]:
                full[r] = False  # a non-finite rate somewhere: the careful path below
                continue
            out[r] = Realisation(start_index + int(r), (float(tr.xn[r, 0, 0]),
                                                        float(tr.xn[r, 0, 1])),
                                 False, math.inf, T, *(float(st[j]) for st in stats))
    for r in np.flatnonzero(~full):
        m = finite[r]
        npts = int(m.sum())
        lnorm = np.log(np.linalg.norm(tr.dx[r, :npts], axis=1) / math.hypot(*DX0))
        if protocol == "paper":
            true = np.gradient(lnorm, h) if npts >= 2 else np.full(npts, np.nan)
        else:
            true = _diff4(lnorm, h)
        xn, dx = tr.xn[r, :npts], tr.dx[r, :npts]
        jac = jacobian_mu2(xn)
        fa = fa_rate(xn, dx)
        ej, ef = jac - true, fa - true
        ok = np.isfinite(ej) & np.isfinite(ef)
        ej, ef, tt, jj, ff = ej[ok], ef[ok], true[ok], jac[ok], fa[ok]
        out[r] = Realisation(
            start_index + int(r), (float(tr.xn[r, 0, 0]), float(tr.xn[r, 0, 1])),
            bool(np.isfinite(tr.escape_t[r])), float(tr.escape_t[r]), int(ok.sum()),
            float(np.sqrt(np.mean(ej**2))), float(np.sqrt(np.mean(ef**2))),
            float(np.mean(np.abs(ej))), float(np.mean(np.abs(ef))),
            float(np.max(np.abs(ej))), float(np.max(np.abs(ef))),
            _corr(jj, tt), _corr(ff, tt),
            _corr(_rank(jj), _rank(tt)), _corr(_rank(ff), _rank(tt)),
        )
    return [r for r in out if r is not None]


def aggregate(rows: list[Realisation], escaped: str = "truncate") -> dict:
    """Return the rows of ``tab:mc_results`` and the counts (snake_case keys)."""
    from scipy.stats import wilcoxon

    used = [r for r in rows if not (escaped == "exclude" and r.escaped)]
    rj = np.array([r.rmse_jac for r in used])
    rf = np.array([r.rmse_fa for r in used])

    def agg(name: str, fn) -> list[float]:
        return [float(fn(np.array([getattr(r, f"{name}_jac") for r in used]))),
                float(fn(np.array([getattr(r, f"{name}_fa") for r in used])))]

    res = {
        "median_rmse": agg("rmse", np.median),
        "mean_rmse": agg("rmse", np.mean),
        "mean_mae": agg("mae", np.mean),
        "mean_max_error": agg("max", np.mean),
        "median_spearman": agg("spearman", np.nanmedian),
        "mean_spearman": agg("spearman", np.nanmean),
        "mean_pearson": agg("pearson", np.nanmean),
    }
    res["mean_rmse_reduction_percent"] = float(100.0 * (1.0 - rf.mean() / rj.mean()))
    res["wilcoxon_p"] = float(wilcoxon(rj, rf, alternative="two-sided").pvalue)
    res["proposed_wins"] = int(np.sum(rf < rj))
    res["jacobian_wins"] = int(np.sum(rj < rf))
    res["n_realisations"] = len(rows)
    res["n_compared"] = len(used)
    res["n_escaped"] = int(sum(r.escaped for r in rows))
    res["escaped_treatment"] = escaped
    return res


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
        with ProcessPoolExecutor(max_workers=jobs) as ex:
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
    true = np.gradient(lnorm, study.dt) if protocol == "paper" else _diff4(lnorm, study.dt)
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


def run(args: argparse.Namespace) -> int:
    from .errors import FalmError

    if args.n < 2 or args.jobs < 1 or not (args.dt > 0 and args.t_end > args.dt * 4):
        raise FalmError("need --n >= 2, --jobs >= 1 and --t-end of at least 4 --dt")
    if not (args.dx0 != 0 and math.isfinite(args.dx0) and args.bound > 1):
        raise FalmError("need a finite non-zero --dx0 and --bound > 1")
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
