"""What nominal data say about the monitor's settings: error scales, correlation, warnings.

The analysis behind ``falm calibrate`` (ROS-free, arrays in, numbers out):

* :func:`rms` of each element of dX: the nominal error scale;
* :func:`correlation_time`: where the error's autocorrelation falls to 1/e;
* :func:`warning_counts`: how many warnings ``alpha > sigma alpha_se``, held for
  ``hold_s``, a series gives at each sigma of a grid (the choice of
  ``warning_sigma`` for a false-warning rate);
* :func:`limit_counts`, :func:`choose_limit`: the divergence limit for a
  false-alarm budget (the alarms ``||dX||`` held above a limit raises);
* :func:`phase_levels`, :func:`row_floors`, :func:`in_floors`: amplitude floors by
  guidance phase (``phase_floors``), each from its own phase's samples;
* :func:`poisson_upper`: the upper confidence bound of a rate from a count;
* :func:`shrunk_covariance`, :func:`whitening`, :func:`chi2_fit`: the full weight
  matrix W = S^(-1/2) of the nominal error's covariance, and how chi-square the
  whitened ||dX||^2 is.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from ..estimator.alarm import EVIDENCE_SIGMA, rises


def rms(dx: np.ndarray) -> np.ndarray:
    """Return the root mean square of each column of ``dx`` over its finite rows."""
    dx = np.asarray(dx, dtype=float)
    ok = np.isfinite(dx).all(axis=1)
    if not ok.any():
        return np.full(dx.shape[1], math.nan)
    return np.sqrt(np.mean(dx[ok] ** 2, axis=0))


def correlation_time(t: np.ndarray, x: np.ndarray) -> float:
    """Return the lag [s] at which the columns' mean autocorrelation first falls to 1/e.

    The columns are demeaned and taken at their median sampling step (the rows
    are the samples in time order; a log's small gaps do not matter at this
    precision); the autocorrelation comes from an FFT and is interpolated
    linearly between lags. NaN when fewer than 16 rows, no variance, or it never
    falls that far within a third of the record.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    x = x[:, None] if x.ndim == 1 else x
    ok = np.isfinite(t) & np.isfinite(x).all(axis=1)
    t, x = t[ok], x[ok]
    n = len(t)
    if n < 16:
        return math.nan
    step = float(np.median(np.diff(t)))
    if not step > 0.0:
        return math.nan
    x = x - x.mean(axis=0)
    var = (x * x).sum(axis=0)
    x = x[:, var > 0.0]
    if not x.shape[1]:
        return math.nan
    size = 1 << int(math.ceil(math.log2(2 * n)))
    spec = np.fft.rfft(x, size, axis=0)
    acf = np.fft.irfft(spec * np.conj(spec), size, axis=0)[: n // 3]
    acf = (acf / acf[0]).mean(axis=1)
    below = np.flatnonzero(acf < math.exp(-1.0))
    if not len(below):
        return math.nan
    k = int(below[0])
    a, b = acf[k - 1], acf[k]
    frac = (a - math.exp(-1.0)) / (a - b) if a != b else 0.0
    return (k - 1 + frac) * step


def warning_counts(t: np.ndarray, z: np.ndarray, eligible: np.ndarray, sigmas: np.ndarray,
                   hold_s: float, clear_s: float = 0.0) -> np.ndarray:
    """Count the warnings at each sigma, as the warning machine raises them.

    The condition is ``eligible & (z > sigma)`` (``z = alpha / alpha_se``). A run
    of it raises a warning once it has held for ``hold_s``; a raised warning
    clears only after its evidence (``eligible & (z > min(EVIDENCE_SIGMA, sigma))``: growth above
    the warning floor, :func:`~falm_monitor.estimator.alarm.warning_evidence`) has been
    absent for ``clear_s`` (measured on the samples), so a run before that raises
    nothing new.
    """
    t = np.asarray(t, dtype=float)
    z = np.where(eligible, np.asarray(z, dtype=float), -math.inf)
    out = np.zeros(len(sigmas), dtype=int)
    cache: dict[float, np.ndarray] = {}

    def clears_at(e: float) -> np.ndarray:
        """Return the samples where a clear completes (clear_s into no evidence)."""
        if e not in cache:
            with np.errstate(invalid="ignore"):
                gone = ~(z > e)
            edges = np.diff(np.concatenate([[0], gone.astype(np.int8), [0]]))
            g0, g1 = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
            out_c = []
            for a, b in zip(g0.tolist(), g1.tolist()):
                c = int(np.searchsorted(t[a:b + 1], t[a] + clear_s, side="left")) + a
                if c <= b:
                    out_c.append(c)
            cache[e] = np.asarray(out_c, dtype=np.int64)
        return cache[e]

    for i, s in enumerate(np.asarray(sigmas, dtype=float).tolist()):
        on = z > s
        if not on.any():
            continue
        edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        held = t[ends] - t[starts] >= hold_s
        clears_arr = clears_at(min(EVIDENCE_SIGMA, max(s, 0.0)))
        n, raised, last_end = 0, False, -1
        for a, b, h in zip(starts.tolist(), ends.tolist(), held.tolist()):
            # cleared if, between the runs, the evidence was gone for clear_s
            k = int(np.searchsorted(clears_arr, last_end, side="right"))
            if raised and k < len(clears_arr) and clears_arr[k] < a:
                raised = False
            if not raised and h:
                n += 1
                raised = True
            last_end = b
        out[i] = n
    return out


#: the sigma grid of the choice, and the margin added to the smallest that meets a target
SIGMAS = np.round(np.arange(2.0, 40.0001, 0.25), 2)
MARGIN = 0.5


def choose_sigma(counts: np.ndarray, allowed: float) -> float:
    """Return the warning_sigma for at most ``allowed`` warnings (counts on :data:`SIGMAS`).

    The smallest grid sigma whose count is within ``allowed``, plus :data:`MARGIN`
    (the smallest is chosen on the same data it is scored on: optimistic); NaN
    when none is.
    """
    met = np.flatnonzero(np.asarray(counts) <= allowed)
    return float(SIGMAS[met[0]]) + MARGIN if len(met) else math.nan


def poisson_upper(count: int, exposure: float, conf: float = 0.95) -> float:
    """Return the upper ``conf`` bound on a Poisson rate seen ``count`` times in ``exposure``."""
    if not exposure > 0.0:
        return math.inf
    return float(chi2.ppf(conf, 2 * count + 2)) / 2.0 / exposure


def textbook_slopes(t: np.ndarray, lv: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the slope and its textbook variance ``s2 / dxx`` of every ``n``-row window.

    Independent samples assumed: the baseline the warning's measured standard
    error is compared with (``bench/warning_null.py``, ``test/test_noise.py``).
    Centred once, then sliding sums; row ``k`` of the output is the window ending
    at row ``k + n - 1``.
    """
    tc, lc = t - t.mean(), lv - lv.mean()

    def w(a):
        c = np.concatenate([[0.0], np.cumsum(a)])
        return c[n:] - c[:-n]

    sx, sy = w(tc), w(lc)
    dxx, dxy, dyy = w(tc * tc) - sx * sx / n, w(tc * lc) - sx * sy / n, w(lc * lc) - sy * sy / n
    return dxy / dxx, (dyy - dxy * dxy / dxx) / (n - 2) / dxx


def quantile(x: np.ndarray, q: float) -> float:
    """Return the ``q`` quantile of the finite values of ``x`` (NaN when none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.quantile(x, q)) if len(x) else math.nan


def shrunk_covariance(dx: np.ndarray, n_eff: float) -> tuple[np.ndarray, float]:
    """Return the nominal error's covariance, shrunk toward its diagonal, and the shrinkage.

    ``dx`` (N, n): the nominal errors (unit weights), their second moment about 0 (a
    bias is error too). ``n_eff``: the independent samples they amount to (the
    duration over twice the correlation time: correlated samples inform less). The
    correlations are shrunk toward 0 by lambda = sum Var(r_ij) / sum r_ij^2 over i != j
    (Schaefer and Strimmer 2005, with Var(r) = (1 - r^2)^2 / n_eff), clipped to [0, 1]:
    few independent samples, or correlations that small, give the diagonal.
    """
    dx = np.asarray(dx, dtype=float)
    dx = dx[np.isfinite(dx).all(axis=1)]
    S = dx.T @ dx / max(len(dx), 1)
    d = np.sqrt(np.diag(S))
    if len(d) < 2 or not (d > 0).all():
        return np.diag(np.diag(S)), 1.0
    R = S / np.outer(d, d)
    off = ~np.eye(len(d), dtype=bool)
    r2 = R[off] ** 2
    num = float(((1.0 - r2) ** 2).sum()) / max(n_eff, 1.0)
    lam = 1.0 if not r2.sum() > 0 else min(1.0, max(0.0, num / float(r2.sum())))
    Rs = np.where(off, (1.0 - lam) * R, 1.0)
    return Rs * np.outer(d, d), lam


def whitening(S: np.ndarray) -> np.ndarray:
    """Return W = S^(-1/2), the symmetric inverse square root: W S W = I."""
    e, V = np.linalg.eigh(0.5 * (S + S.T))
    return (V / np.sqrt(e)) @ V.T


def chi2_fit(z2: np.ndarray, dof: int) -> float:
    """Return the Kolmogorov-Smirnov p-value of whitened ||dX||^2 against chi-square(dof)."""
    from scipy.stats import kstest

    z2 = np.asarray(z2, dtype=float)
    z2 = z2[np.isfinite(z2)]
    return float(kstest(z2, chi2(dof).cdf).pvalue) if len(z2) > 2 else math.nan


def whitening_of(dx: np.ndarray, seconds: float, corr_s: float) -> dict:
    """Return calibrate's full weight matrix of nominal errors ``dx`` (N, n), unweighted.

    The independent samples they amount to are ``seconds`` over twice ``corr_s``;
    S is :func:`shrunk_covariance` with them, W its :func:`whitening`. Returns S,
    the shrinkage, the independent samples and W.
    """
    n_eff = seconds / (2.0 * max(corr_s, 1e-3))
    S, lam = shrunk_covariance(dx, n_eff)
    return {"S": S, "shrinkage": lam, "n_eff": n_eff, "W": whitening(S)}


def proposed_levels(norms: np.ndarray) -> dict:
    """Return calibrate's levels from the nominal ``||dX||`` (at the proposed weights).

    ``amplitude_floor`` 1.25 times the 99.9th percentile, ``warning_floor`` the larger
    of a quarter of it and the median (both unrounded), and the two percentiles.
    """
    p999, p50 = quantile(norms, 0.999), quantile(norms, 0.5)
    floor = 1.25 * p999
    return {"norm_p999": p999, "norm_p50": p50, "amplitude_floor": floor,
            "warning_floor": max(floor / 4.0, p50)}


#: the divergence limit's grid, in amplitude floors, and the factor it is given beyond
#: the smallest that meets the budget (chosen on the data it is counted on: optimistic)
LIMIT_FACTORS = np.round(np.geomspace(1.05, 30.0, 120), 4)
LIMIT_MARGIN = 1.1


def limit_counts(series: list[tuple[np.ndarray, np.ndarray]], floor: float, hold_s: float,
                 clear_s: float) -> np.ndarray:
    """Count the alarms the divergence limit alone raises at each of :data:`LIMIT_FACTORS`.

    ``series``: each nominal run's (t, ||dX||) at the proposed weights. An alarm rises
    when ``||dX||`` has stayed above ``factor * floor`` for ``hold_s`` and clears after
    ``clear_s`` at or below it: the estimator's alarm machine (cause AMPLITUDE), so the
    growth test's alarms come on top of these.
    """
    out = np.zeros(len(LIMIT_FACTORS), dtype=int)
    for t, norm in series:
        norm = np.nan_to_num(np.asarray(norm, dtype=float), nan=-math.inf)
        peak = float(norm.max()) if len(norm) else -math.inf
        for i, f in enumerate(LIMIT_FACTORS.tolist()):
            if peak <= f * floor:  # the grid ascends: no crossing from here on
                break
            out[i] += len(rises(t, norm > f * floor, hold_s, clear_s))
    return out


def choose_limit(counts: np.ndarray, allowed: float) -> float:
    """Return the divergence factor for at most ``allowed`` alarms (counts on the grid).

    :data:`LIMIT_MARGIN` times the smallest :data:`LIMIT_FACTORS` point whose count is
    within ``allowed``; NaN when none is (the nominal error outgrows 30 floors).
    """
    met = np.flatnonzero(np.asarray(counts) <= allowed)
    return float(LIMIT_FACTORS[met[0]]) * LIMIT_MARGIN if len(met) else math.nan


#: a phase needs this many nominal samples (outside its settling) for a floor of its
#: own: a 99.9th percentile of fewer is the few largest samples
MIN_PHASE_SAMPLES = 2000


def phase_levels(norms: np.ndarray, names: np.ndarray, muted: np.ndarray) -> dict[str, dict]:
    """Return per named phase its samples and :func:`proposed_levels` (in order of appearance).

    ``norms``, ``names`` (a phase name or None per sample), ``muted`` (the samples
    within a settling period, left out: the alarm is silent there): arrays of one length.
    A phase with fewer than :data:`MIN_PHASE_SAMPLES` has ``amplitude_floor`` NaN.
    """
    out: dict[str, dict] = {}
    for name in dict.fromkeys(x for x in names.tolist() if x is not None):
        x = norms[(names == name) & ~muted]
        x = x[np.isfinite(x)]
        lv = (proposed_levels(x) if len(x) >= MIN_PHASE_SAMPLES else
              {"norm_p999": math.nan, "norm_p50": math.nan, "amplitude_floor": math.nan,
               "warning_floor": math.nan})
        out[name] = {"samples": int(len(x)), **lv}
    return out


def proposed_phase_floors(norms: np.ndarray, names: np.ndarray, muted: np.ndarray
                          ) -> tuple[dict[str, float], dict[str, dict]]:
    """Return calibrate's floor of each phase with enough samples (3 digits), and the figures.

    :func:`phase_levels` of each phase; the phases with too few samples are left out
    (``amplitude_floor`` applies to them).
    """
    levels = phase_levels(norms, names, muted)
    floors = {k: float(f"{v['amplitude_floor']:.3g}") for k, v in levels.items()
              if v["amplitude_floor"] == v["amplitude_floor"]}
    return floors, levels


def alarms_above(series: list[tuple[np.ndarray, np.ndarray]], level: float, hold_s: float,
                 clear_s: float) -> int:
    """Count the alarms ``x`` held above ``level`` for ``hold_s`` raises over the series."""
    return sum(len(rises(t, np.nan_to_num(x, nan=-math.inf) > level, hold_s, clear_s))
               for t, x in series)


def settle_limit(series: list[tuple[np.ndarray, np.ndarray, np.ndarray]], floor: float,
                 hold_s: float, clear_s: float, allowed: float) -> float:
    """Return the divergence limit of the settling after phase changes (``phase_settle_limit``).

    ``series``: each nominal run's (t, ||dX||, settling mask). The rule of the limit
    (:func:`limit_counts`, :func:`choose_limit`) over the settling samples alone, in
    ``floor`` units: the smallest limit they exceed for ``hold_s`` no more than
    ``allowed`` times, with the margin. NaN when none is (the transient outgrows 30
    floors).
    """
    counts = limit_counts([(t, np.where(m, n, -math.inf)) for t, n, m in series], floor,
                          hold_s, clear_s)
    return choose_limit(counts, allowed) * floor


def limits_by_phase(runs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                    floors: dict[str, float], default: float, hold_s: float, clear_s: float,
                    allowed: float, at_least: float = 0.0) -> tuple[float, float]:
    """Return the divergence factor and the settling's limit with floors by phase (3 digits).

    ``runs``: each nominal run's (t, ||dX||, phase name per sample, settling mask);
    ``floors`` by phase, ``default`` for the rest. The factor by :func:`choose_limit`
    over ``||dX||`` in units of the floor in force, the settling left out (at least
    ``at_least``); the settling's limit by :func:`settle_limit` with what the factor's
    alarms left of ``allowed`` (0: none meets it, the settling stays silenced). The
    factor is NaN when none meets the budget.
    """
    series = [(t, in_floors(n, row_floors(nm, floors, default), m)) for t, n, nm, m in runs]
    factor = choose_limit(limit_counts(series, 1.0, hold_s, clear_s), allowed)
    if factor != factor:
        return math.nan, 0.0
    factor = float(f"{max(factor, at_least):.3g}")
    left = allowed - alarms_above(series, factor, hold_s, clear_s)
    settle = settle_limit([(t, n, m) for t, n, _, m in runs], default, hold_s, clear_s, left)
    return factor, float(f"{settle:.3g}") if settle == settle else 0.0


def row_floors(names: np.ndarray, floors: dict[str, float], default: float) -> np.ndarray:
    """Return the amplitude floor in force at each sample: its phase's, or ``default``."""
    return np.array([floors.get(x, default) for x in names.tolist()], dtype=float)


def in_floors(norms: np.ndarray, floors: np.ndarray, muted: np.ndarray) -> np.ndarray:
    """Return ``||dX||`` in units of the floor in force, -inf where the alarm is muted.

    What :func:`limit_counts` takes with ``floor`` 1 when the floor changes by phase.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.asarray(norms, dtype=float) / floors
    out[np.asarray(muted, dtype=bool)] = -math.inf
    return out
