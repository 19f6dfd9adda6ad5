"""The window slope's standard error under correlated noise: what the early warning divides by.

A navigation error is not white: a filter's error wanders, correlated over its
time constant, on top of a white jitter. Counting a window's samples as
independent claims far more confidence in the window's slope than it has, and a
few-sigma test on it cries wolf. This module states the rule that replaces the
textbook ``v = s2 / dxx`` (the residual variance over the spread in time).

**The slopes' own spread (batch means).** ``alpha_se^2 = v f``, the inflation
``f`` measured on the data: two adjacent windows' slopes (the window's and the
one ending at its oldest sample) differ by ``d``; under no growth ``E[d^2] =
Var(alpha) + Var(alpha_old) = f (v + v_old)``, whatever the error's correlation
(adjacent windows' slopes are close to independent: exactly so for a random
walk). So ``r = d^2 / (v + v_old)`` is a one-pair estimate of ``f`` (the method
of batch means, for a slope), and a steady growth cancels in ``d``. A lag-1 fit
(an AR(1) coefficient from the window) reads jitter plus wander as nearly white
and fires on it: measured in ``doc/alarm.md``.

**Pooling.** One pair is a chi-square of one degree of freedom, so ``r`` is
averaged over the pairs of about ``noise_pool_s`` (an exponential average in
time, weight normalised, O(1) per sample): the pool. It starts at a random
walk's inflation, ``1.5 (n - 1)``, with the weight of one window's pairs, so the
first minutes are conservative rather than noisy; a monitor reset or time going
back before its last pair restarts it. ``f`` is at least 1 (never more confident
than the textbook).

**The floor** ``noise_corr_s``: ``f`` at least an AR(1) error of that correlation
time's, ``(2 - q) / q * H(z)`` (:func:`inflation`). With ``kappa = T / tau`` and
``M_j = int_0^1 s^j exp(-kappa s) ds``, the line absorbs the share ``c = 4 M0 -
8 M1 + 4 M3`` of the error's variance and the slope's variance is ``12 sigma^2 B /
T^2`` with ``B = 2 M0 - 6 M1 + 4 M3`` (both from ``C(s) = 1/12 - s/4 + s^3/6``,
the overlap of ``x - 1/2`` with itself shifted by ``s``); the window shows ``q =
beta dt / (2 s2)`` with ``z = (n - 1) q = kappa / (1 - c)``, and ``H = kappa B /
(2 (1 - c)^2)``: 1 for ``tau << T`` (the AR(1) long-run variance), 45/8 for ``tau
>> T`` (a random walk, ``f = 1.5 n``). ``test/test_noise.py`` checks both
against exact discrete sums and simulated slopes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammainc

Z_WALK = 7.5  # (n - 1) q of a random walk: the smallest the window admits
H_WALK = 45.0 / 8.0  # H at the random-walk limit
_N = 512  # intervals of the H table, uniform in sqrt(1 - Z_WALK / z)
#: a pair ratio above this enters the pool as this (an overflowed d^2 too): the pool's
#: batch form scales values by up to 1e13 within a block, and no real window comes near
R_MAX = 1e280


def _moments(kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``c`` and ``B`` of the module docstring at ``kappa = T / tau``."""
    m = [math.gamma(j + 1) * gammainc(j + 1, kappa) / kappa ** (j + 1) for j in (0, 1, 3)]
    return 4.0 * m[0] - 8.0 * m[1] + 4.0 * m[2], 2.0 * m[0] - 6.0 * m[1] + 4.0 * m[2]


def _tables() -> tuple[np.ndarray, ...]:
    """Tabulate H and z over [0, 1] grids, each with its steps.

    ``H`` on a uniform grid of ``sqrt(1 - 7.5 / z)``; ``z / (kappa + 7.5)`` on one
    of ``kappa / (kappa + 7.5)``.
    """
    kappa = np.logspace(-3.0, 6.0, 20000)
    c, b = _moments(kappa)
    z = kappa / (1.0 - c)
    h = kappa * b / (2.0 * (1.0 - c) ** 2)
    grid = np.linspace(0.0, 1.0, _N + 1)
    hg = np.interp(grid, np.sqrt(np.maximum(1.0 - Z_WALK / z, 0.0)), h)
    hg[0], hg[-1] = H_WALK, 1.0
    gg = np.interp(grid, kappa / (kappa + Z_WALK), z / (kappa + Z_WALK))
    gg[0], gg[-1] = 1.0, 1.0
    return hg, np.append(np.diff(hg), 0.0), gg, np.append(np.diff(gg), 0.0)


_HG, _DH, _GG, _DG = _tables()
_HL, _DL, _GL, _DGL = _HG.tolist(), _DH.tolist(), _GG.tolist(), _DG.tolist()


def z_of_corr(kappa: float) -> float:
    """Return the ``z = kappa / (1 - c)`` a window of ``kappa = T / tau`` shows (the table)."""
    if not kappa < math.inf:
        return math.inf
    x = kappa / (kappa + Z_WALK) * _N
    i = int(x)
    return (_GL[i] + (x - i) * _DGL[i]) * (kappa + Z_WALK)


def inflation(q: float, n: int) -> float:
    """``f(q)`` of the module docstring for ``q`` in ``[min(7.5 / (n - 1), 1), 1]``."""
    z = (n - 1) * q
    u = 1.0 - Z_WALK / z
    x = math.sqrt(u) * _N if u > 0.0 else 0.0
    i = int(x)
    h = _HL[i] + (x - i) * _DL[i]
    return (2.0 - q) / q * h


def inflation_batch(q: np.ndarray, n: np.ndarray) -> np.ndarray:
    """:func:`inflation` over arrays (the same operations: the same bits)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 1.0 - Z_WALK / ((n - 1.0) * q)
        x = np.sqrt(np.maximum(u, 0.0)) * _N
    x[~(u > 0.0)] = 0.0
    i = x.astype(np.intp)
    np.minimum(i, _N, out=i)
    h = _HG[i] + (x - i) * _DH[i]
    return (2.0 - q) / q * h


def pool_step(pool: tuple[float, float, float], t: float, x: float, prior: float,
              w0: float, pool_s: float) -> tuple[float, float, float]:
    """Return the pool ``(estimate, weight, t_last)`` after the value ``x`` at ``t``.

    An exponential average in time, normalised by its weight: each value enters
    with weight ``w = 1 - exp(-(t - t_last) / pool_s)`` and the old weight decays
    by ``1 - w``. The first value (``t_last`` NaN), or one before ``t_last``,
    restarts the pool at ``prior`` with weight ``w0`` first.
    """
    f, wt, tp = pool
    if not t >= tp:  # NaN (empty) or time went back
        f, wt, tp = prior, w0, t
    if not pool_s > 0.0:
        return x, 1.0, t
    w = -math.expm1(-(t - tp) / pool_s)
    if not w > 0.0:  # no time passed, or an infinite horizon
        return f, wt, t
    wt = wt - w * wt + w
    return f + w * (x - f) / wt, wt, t


def pool_batch(t: np.ndarray, x: np.ndarray, upd: np.ndarray, prior: np.ndarray, w0: float,
               pool: tuple[float, float, float], pool_s: float
               ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """:func:`pool_step` over the rows ``upd`` (``prior`` per row, used at restarts).

    Returns the estimate each row uses (the pool after that row; NaN before the
    first value) and the pool left at the end. Between restarts the recursion has
    the closed form ``num_k = E_k (num_b + sum w_j x_j / E_j)``, ``den_k`` the same
    with ``x = 1``, ``E_k = exp(-(t_k - t_b) / pool_s)``, estimate ``num / den``;
    evaluated in blocks of at most 30 ``pool_s`` so that ``1 / E`` stays below 1e13.
    """
    M = len(t)
    r = np.flatnonzero(upd)
    est = np.empty(M)
    if not len(r):
        est[:] = pool[0]
        return est, pool
    tv, xv = t[r], x[r]
    fv = np.empty(len(r))
    wv = np.full(len(r), math.nan)  # the pool's weight: only where a run or block ends
    back = np.flatnonzero(tv[1:] < tv[:-1]) + 1
    restart0 = not tv[0] >= pool[2]
    bounds = np.concatenate([[0], back, [len(r)]]).tolist()
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a == 0 and not restart0:  # continue the carried pool
            f0, wt0, t0 = pool
        else:  # restart at the prior
            f0, wt0, t0 = float(prior[r[a]]), w0, float(tv[a])
        _pool_run(tv[a:b], xv[a:b], f0, wt0, t0, pool_s, fv[a:b], wv[a:b])
    if len(r) == M:  # every row updated (the usual case)
        est = fv
    else:  # the pool after each row: forward fill from the rows that updated it
        idx = np.zeros(M, dtype=np.intp)
        idx[r] = np.arange(1, len(r) + 1)
        np.maximum.accumulate(idx, out=idx)
        np.copyto(est, fv[np.maximum(idx - 1, 0)])
        if idx[0] == 0:
            est[idx == 0] = pool[0]
    return est, (float(fv[-1]), float(wv[-1]), float(tv[-1]))


def _pool_run(tv, xv, f0, wt0, t0, pool_s, fv, wv) -> None:
    """Run the pool's recursion from ``(f0, wt0)`` at ``t0`` over rows ``tv`` (into fv, wv)."""
    if not pool_s > 0.0:  # every value replaces the pool
        fv[:] = xv
        wv[:] = 1.0
        return
    if pool_s == math.inf:  # the prior forever
        fv[:] = f0
        wv[:] = wt0
        return
    w = np.empty(len(tv))
    np.subtract(tv[1:], tv[:-1], out=w[1:])
    w[0] = tv[0] - t0
    np.negative(w, out=w)
    w /= pool_s
    np.expm1(w, out=w)
    np.negative(w, out=w)  # 1 - exp(-dt / pool_s)
    lo = 0
    num0, den0 = f0 * wt0, wt0
    while lo < len(tv):
        hi = max(int(np.searchsorted(tv, t0 + 30.0 * pool_s, side="right")), lo + 1)
        inv = np.exp((tv[lo:hi] - t0) / pool_s)  # 1 / E
        den = np.cumsum(w[lo:hi] * inv)
        den += den0
        num = np.cumsum(w[lo:hi] * xv[lo:hi] * inv)
        num += num0
        np.divide(num, den, out=fv[lo:hi])
        # the weight is needed where a block ends (the next block, the pool's end)
        wv[hi - 1] = den[-1] / inv[-1]
        num0, den0, t0 = float(num[-1] / inv[-1]), float(wv[hi - 1]), float(tv[hi - 1])
        lo = hi


def window_variance_batch(s2: np.ndarray, dxx: np.ndarray, beta: np.ndarray,
                          beta_min: float) -> np.ndarray:
    """Rule 1 of :func:`slope_se_step` over arrays."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v = s2 / dxx
    v[~((dxx > 0.0) & (beta > beta_min))] = np.nan
    return v


def pair_ratio_batch(alpha, v, a_old, v_old) -> np.ndarray:
    """Rule 3's pair ratio of :func:`slope_se_step` over arrays."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        den = v + v_old
        d = alpha - a_old
        r = d * d / den
    r[~((den > 0.0) & (den < math.inf))] = np.nan
    np.minimum(r, R_MAX, out=r)  # NaN stays NaN
    return r


def floor_inflation(n: float, span: float, corr_s: float) -> float:
    """``f`` of an AR(1) error of correlation time ``corr_s`` (0: none, 1).

    ``q = (1 - phi) / (1 - c)``: the per-sample ``1 - phi = 1 - exp(-dt / corr_s)``
    (exact for any ``dt``), the line's share ``1 - c = kappa / z`` from the table.
    """
    if not corr_s > 0.0 or n < 3:
        return 1.0
    top = n - 1.0
    kappa = span / corr_s
    z = top * -math.expm1(-kappa / top) * (z_of_corr(kappa) / kappa) if kappa > 0.0 else 0.0
    z = Z_WALK if not z > Z_WALK else z
    z = top if z > top else z  # n <= 8: white is all a short window can tell
    return inflation(z / top, n)


def floor_inflation_batch(n: np.ndarray, span: np.ndarray, corr_s: float) -> np.ndarray:
    """:func:`floor_inflation` over arrays."""
    f = np.ones(len(n))
    ok = n >= 3
    if not corr_s > 0.0 or not ok.any():
        return f
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        top = n - 1.0
        kappa = span / corr_s
        x = kappa / (kappa + Z_WALK) * _N
        i = np.clip(np.nan_to_num(x, nan=0.0), 0, _N).astype(np.intp)
        z = (_GG[i] + (x - i) * _DG[i]) * (kappa + Z_WALK)
        z[~(kappa < math.inf)] = math.inf
        z = top * -np.expm1(-kappa / top) * (z / kappa)
        z[~(kappa > 0.0)] = 0.0
        z[~(z > Z_WALK)] = Z_WALK
        np.minimum(z, top, out=z)
        f[ok] = inflation_batch(z[ok] / top[ok], n[ok])
    return f


def slope_se_batch(n: np.ndarray, s2: np.ndarray, dxx: np.ndarray, beta: np.ndarray,
                   beta_min: float, f: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rule 5 of :func:`slope_se_step` over arrays, into ``out`` (may be ``s2`` itself)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.divide(s2, dxx, out=out)
        out *= f
        np.sqrt(out, out=out)
    zero = beta <= beta_min  # NaN beta compares False, as the scalar
    if zero.any():
        out[zero] = 0.0
    bad = (n < 3) | ~(dxx > 0.0)
    if bad.any():
        out[bad] = np.nan
    return out


def inflation_of_batch(pooled: np.ndarray, prior: np.ndarray, floor: np.ndarray
                       ) -> np.ndarray:
    """Rule 4 of :func:`slope_se_step` over arrays (with the floor given)."""
    f = np.where(pooled == pooled, pooled, prior)
    np.maximum(f, floor, out=f)
    np.maximum(f, 1.0, out=f)
    return f


def walk_inflation_batch(n: np.ndarray) -> np.ndarray:
    """Rule 2 of :func:`slope_se_step` over arrays."""
    return np.maximum(1.5 * (n - 1.0), 1.0)


@dataclass(frozen=True, slots=True)
class NoiseParams:
    """The constants the standard error uses (from the estimator's configuration)."""

    beta_min: float  # a window with beta not above it is an exact line
    pool_w0: float  # the weight of the pool's prior: one window's worth
    pool_s: float  # noise_pool_s
    corr_s: float  # noise_corr_s (0: no floor)


def slope_se_step(n: int, s2: float, dxx: float, beta: float, alpha: float, valid: bool,
                  a_old: float, v_old: float, t: float, span: float,
                  pool: tuple[float, float, float], k: NoiseParams
                  ) -> tuple[float, float, tuple[float, float, float]]:
    """One window's ``alpha_se``, its textbook variance ``v`` and the pool after its pair.

    The rules of the module docstring, in order, each with its batch form (what
    :func:`slope_se_rows` applies over arrays):

    1. ``v = s2 / dxx``, NaN (the window enters no pair) with no spread in time or
       for an exact line (``beta`` not above ``beta_min``: its residual is rounding
       alone, of a size that differs between the streaming and the batch sums)
       (:func:`window_variance_batch`);
    2. the prior, a random walk's inflation ``1.5 (n - 1)``, at least 1
       (:func:`walk_inflation_batch`);
    3. a valid window paired with the one ending at its oldest sample (``a_old``,
       ``v_old``; ``a_old`` NaN when that one was not valid): ``r = (alpha -
       a_old)^2 / (v + v_old)`` when ``v + v_old`` is finite and positive, at
       most :data:`R_MAX` (:func:`pair_ratio_batch`), into the pool
       (:func:`pool_step`);
    4. ``f``: the pool's estimate (the prior while empty), at least the floor
       (:func:`floor_inflation`) and 1 (:func:`inflation_of_batch`);
    5. ``alpha_se = sqrt(s2 / dxx f)``; 0 for an exact line or ``s2`` 0; NaN for
       fewer than 3 samples, no spread in time or a NaN ``s2``
       (:func:`slope_se_batch`).

    One function because it is the streaming step's per-sample path (five calls
    cost about a tenth of an update).
    """
    beta_min = k.beta_min
    v = s2 / dxx if dxx > 0.0 and beta > beta_min else math.nan
    prior = 1.5 * (n - 1.0)
    if not prior > 1.0:
        prior = 1.0
    if valid:
        den = v + v_old
        if 0.0 < den < math.inf:
            d = alpha - a_old
            r = d * d / den
            if r == r:  # NaN: the older window had no valid slope
                pool = pool_step(pool, t, r if r < R_MAX else R_MAX, prior, k.pool_w0,
                                 k.pool_s)
    f = pool[0]
    if f != f:
        f = prior
    if k.corr_s > 0.0:
        fl = floor_inflation(n, span, k.corr_s)
        if fl > f:
            f = fl
    if n < 3 or not dxx > 0.0:
        return math.nan, v, pool
    if beta == beta and not beta > beta_min:
        return 0.0, v, pool
    return math.sqrt(s2 / dxx * (f if f > 1.0 else 1.0)), v, pool


def slope_se_rows(v: np.ndarray, n: np.ndarray, s2: np.ndarray, dxx: np.ndarray,
                  beta: np.ndarray, alpha: np.ndarray, valid: np.ndarray, a_old: np.ndarray,
                  v_old: np.ndarray, t: np.ndarray, span: np.ndarray,
                  pool: tuple[float, float, float], k: NoiseParams
                  ) -> tuple[np.ndarray, tuple[float, float, float]]:
    """:func:`slope_se_step` over rows in order: ``alpha_se`` (into ``s2``) and the pool.

    ``v`` is rule 1's, :func:`window_variance_batch`, which the caller computes
    first: a row's ``v_old`` is an earlier row's ``v``.
    """
    r = pair_ratio_batch(alpha, v, a_old, v_old)
    upd = valid & ~np.isnan(r)
    prior = walk_inflation_batch(n)
    est, pool = pool_batch(t, r, upd, prior, k.pool_w0, pool, k.pool_s)
    f = inflation_of_batch(est, prior, floor_inflation_batch(n, span, k.corr_s))
    return slope_se_batch(n, s2, dxx, beta, k.beta_min, f, s2), pool
