"""Errors of the two predictions per realisation, and the table's aggregates.

The Jacobian and the finite-amplitude predictions against the true growth rate,
and the rows of ``tab:mc_results``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .system import DX0, Trajectories, fa_rate, jacobian_mu2


# -- rates and metrics -----------------------------------------------------------------------
def diff4(y: np.ndarray, h: float) -> np.ndarray:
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
        true = np.gradient(lnorm, h, axis=1) if protocol == "paper" else diff4(lnorm, h)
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
            true = diff4(lnorm, h)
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


