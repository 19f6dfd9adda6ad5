"""The early warning's standard error (estimator/noise.py) against exact sums and simulation.

* The AR(1) floor against the exact discrete variance of a least-squares slope
  (matrices, no approximation).
* The pool and the pair ratio: batch equals the scalar recursion on generated
  inputs with NaN, time going back and every horizon (0, finite, inf).
* The estimated standard error on null data (white jitter plus a wander of
  correlation 0.3-30 s, a 10 s window): alpha / alpha_se spreads about 1, where
  the textbook error and the window's own lag-1 fit claim several times too much.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from parity import contract
from props import examples

from falm_monitor.config import EstimatorConfig
from falm_monitor.estimator import estimate_batch, noise
from falm_monitor.measure.nominal import textbook_slopes

SETTINGS = settings(max_examples=examples(150), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def exact_inflation(n: int, phi: float) -> float:
    """Var(slope) over E[s2] / Sxx for an AR(1) of lag-1 coefficient phi, from matrices."""
    i = np.arange(n)
    r = phi ** np.abs(i[:, None] - i[None, :])
    x = i - i.mean()
    sxx = (x * x).sum()
    design = np.c_[np.ones(n), x]
    hat = design @ np.linalg.inv(design.T @ design) @ design.T
    var = x @ r @ x / sxx**2
    es2 = (n - np.trace(hat @ r)) / (n - 2)
    return var / (es2 / sxx)


@pytest.mark.parametrize("n,tol", [(30, 0.15), (100, 0.04), (300, 0.02)])
@pytest.mark.parametrize("tau", [0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1000.0, 1e5])
def test_ar1_floor_is_the_exact_discrete_inflation(n, tol, tau):
    """tau in samples (dt = 1): white-like to far longer than the window."""
    want = exact_inflation(n, math.exp(-1.0 / tau))
    assert noise.floor_inflation(n, n - 1.0, tau) == pytest.approx(want, rel=tol)


def test_inflation_limits():
    """White: 1 (q = 1; the table's 1 + O(1 / n)); a random walk: 1.5 (n - 1)."""
    assert noise.inflation(1.0, 1001) == pytest.approx(1.0, rel=1e-2)
    n = 1001
    assert noise.inflation(noise.Z_WALK / (n - 1), n) == pytest.approx(1.5 * (n - 1), rel=1e-2)
    assert noise.floor_inflation(5, 4.0, 0.0) == 1.0 and noise.floor_inflation(2, 1.0, 3.0) == 1.0


finite_or_nan = st.one_of(st.floats(-1e3, 1e3), st.just(0.0), st.just(math.nan),
                          st.just(math.inf))


@SETTINGS
@given(rows=st.lists(st.tuples(st.integers(0, 400), st.floats(0.0, 1e3), finite_or_nan,
                               finite_or_nan, st.floats(0.0, 50.0), finite_or_nan,
                               st.booleans(), st.one_of(st.floats(0.0, 2.0), st.just(-1.0)),
                               finite_or_nan),
                     min_size=1, max_size=40),
       corr_s=st.sampled_from([0.0, 0.05, 2.0, 1e6]), beta_min=st.sampled_from([0.0, 1e-9]),
       pool_s=st.sampled_from([0.0, 0.3, 120.0, math.inf]),
       carried=st.sampled_from([(math.nan,) * 3, (7.0, 0.5, 3.0), (7.0, 0.5, 1e4)]))
@example(rows=[(235, 385.6, 0.0, math.inf, 29.4, 0.0, True, -1.0, 0.0),  # a ratio of 1e308:
               (391, 1.1e-308, 1.0, math.inf, 6.6, 1.0, True, -1.0, 0.0),  # the batch pool
               (32, 600.4, math.inf, 1.0, 1e-290, 0.0, True, -1.0, math.inf)],  # overflowed
         corr_s=2.0, beta_min=1e-9, pool_s=0.3, carried=(7.0, 0.5, 3.0))
def test_rules_batch_equal_scalar(rows, corr_s, beta_min, pool_s, carried):
    """The standard error's rules, one sample at a time and over rows: NaN and inf in
    every input, stamps back and forth, every pool horizon, a carried pool.

    Each row is paired with the row before (the older window), as a window of one row's
    lag; ``a_old`` is NaN where the older window was not valid.
    """
    n, s2, dxx, beta, span, alpha, valid, dt, v_in = (np.array([r[j] for r in rows])
                                                      for j in range(9))
    n, s2, dxx, beta, span, alpha, v_in = (x.astype(float) for x in (n, s2, dxx, beta, span,
                                                                    alpha, v_in))
    s2 = np.abs(s2)
    valid = valid.astype(bool)
    t = 10.0 + np.cumsum(dt)
    k = noise.NoiseParams(beta_min=beta_min, pool_w0=0.1, pool_s=pool_s, corr_s=corr_s)
    # the scalar step, in order: each row's v and slope enter the next row's pair
    pool, a_old, v_old, want_se, want_v = carried, math.nan, float(v_in[0]), [], []
    for i in range(len(n)):
        se, v, pool = noise.slope_se_step(int(n[i]), float(s2[i]), float(dxx[i]),
                                          float(beta[i]), float(alpha[i]), bool(valid[i]),
                                          a_old, v_old, float(t[i]), float(span[i]), pool, k)
        want_se.append(se)
        want_v.append(v)
        a_old, v_old = (float(alpha[i]) if valid[i] else math.nan), v
    v = noise.window_variance_batch(s2, dxx, beta, beta_min)
    np.testing.assert_array_equal(v, want_v)
    ap = np.r_[math.nan, np.where(valid, alpha, np.nan)[:-1]]
    vp = np.r_[v_in[0], v[:-1]]
    se, end = noise.slope_se_rows(v, n, s2.copy(), dxx, beta, alpha, valid, ap, vp, t, span,
                                  carried, k)
    contract("slope_se_step").check(se, want_se)
    contract("pool_step").check(end, pool)
    fl = noise.floor_inflation_batch(n, span, corr_s)
    contract("floor_inflation").check(fl, [noise.floor_inflation(*r, corr_s)
                                           for r in zip(n.tolist(), span.tolist())])


@SETTINGS
@given(rows=st.lists(st.tuples(st.one_of(st.floats(0.0, 5.0), st.floats(-50.0, 0.0)),
                               st.floats(0.0, 1e3), st.booleans()), min_size=1, max_size=80),
       pool_s=st.sampled_from([0.0, 0.3, 120.0, math.inf]),
       carried=st.sampled_from([(math.nan,) * 3, (7.0, 0.5, 3.0), (7.0, 0.5, 1e4)]))
def test_pool_batch_equals_the_scalar_recursion(rows, pool_s, carried):
    """Steps forward and back (a restart), rows that do not update, a carried pool."""
    t = np.cumsum([r[0] for r in rows])
    x = np.array([r[1] for r in rows])
    upd = np.array([r[2] for r in rows])
    prior = np.full(len(t), 40.0)
    est, end = noise.pool_batch(t, x, upd, prior, 0.1, carried, pool_s)
    pool, want = carried, []
    for ti, xi, ui in zip(t.tolist(), x.tolist(), upd.tolist()):
        if ui:
            pool = noise.pool_step(pool, ti, xi, 40.0, 0.1, pool_s)
        want.append(pool[0])
    contract("pool_step").check(est, want)
    contract("pool_step").check(end, pool)


def test_pool_forgets_its_prior_and_follows_the_data():
    pool = (math.nan,) * 3
    for k in range(6000):  # 0.1 s steps, 600 s (5 horizons), every value 10
        pool = noise.pool_step(pool, 0.1 * k, 10.0, 400.0, 10.0 / 120.0, 120.0)
    assert pool[0] == pytest.approx(10.0, rel=0.05)
    assert noise.pool_step(pool, -1.0, 3.0, 400.0, 0.1, 120.0)[0] == 400.0  # time back


RATE = 30.0


def null_run(seed: int, tau: float, duration: float = 1500.0):
    """||dX|| of a working estimator: 0.5 m offset, 1 cm jitter, 2 cm wander of ``tau``."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / RATE)
    phi = math.exp(-1.0 / (RATE * tau))
    from scipy.signal import lfilter
    z = rng.normal(0.0, 0.02 * math.sqrt(1.0 - phi * phi), (len(t), 3))
    wander = lfilter([1.0], [1.0, -phi], z, axis=0)
    return t, np.array([0.5, 0.0, 0.0]) + wander + rng.normal(0.0, 0.01, z.shape)


@pytest.mark.parametrize("tau", [0.3, 2.0, 10.0, 30.0])
def test_estimated_error_matches_the_slopes_spread_on_null_data(tau):
    """After the pool's warm-up alpha / alpha_se spreads like a unit normal (0.8-1.25),
    where the textbook error of the same windows claims several times too much."""
    cfg = EstimatorConfig(window_s=10.0, amplitude_floor=1.0)
    t, dx = null_run(int(tau * 10), tau)
    res = estimate_batch(t, dx, cfg)
    late = (t > 300.0) & res["valid"]
    z = res["alpha"][late] / res["alpha_se"][late]
    assert 0.8 < np.std(z) < 1.25
    a, v = textbook_slopes(t, np.log(np.linalg.norm(dx, axis=1)), int(cfg.window_s * RATE))
    plain = a / np.sqrt(v)
    assert np.std(plain[t[299:] > 300.0]) > 2.5


def test_an_exact_line_enters_no_pair_so_rounding_cannot_set_the_pool():
    """A window floored flat at eps (beta 0 in one path, 4e-17 in the other) has a
    residual of rounding alone: dividing a pair by it pooled zeros on one path and
    nothing on the other, and alpha_se differed after the stretch. No pair now."""
    from falm_monitor.config import EstimatorConfig
    from falm_monitor.estimator import TransientEstimator, estimate_batch

    k = noise.NoiseParams(beta_min=1e-9, pool_w0=0.1, pool_s=2.0, corr_s=0.0)
    pool = (math.nan,) * 3
    for s2, beta in ((0.0, 0.0), (1e-30, 4e-17)):  # exact lines: no v, no pair
        se, v, after = noise.slope_se_step(50, s2, 1.0, beta, 0.3, True, 0.1, 0.5, 1.0, 1.0,
                                           pool, k)
        assert math.isnan(v) and after is pool and se == 0.0
    se, v, after = noise.slope_se_step(50, 2.0, 4.0, 1e-3, 0.3, True, 0.1, 0.5, 1.0, 1.0,
                                       pool, k)
    assert v == 0.5 and after[2] == 1.0 and se > 0.0  # a pair entered the pool
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.005, 0.03, 3000))
    lv = 0.3 * rng.standard_normal(len(t))
    flat = (t > t[1000]) & (t < t[1000] + 3.0)  # 3 s below eps: floored flat
    dx = np.exp(lv)[:, None] * np.array([[0.6, 0.8, 0.0]])
    dx[flat] = 1e-6
    cfg = EstimatorConfig(window_s=0.25, min_samples=4, eps=1e-3, noise_pool_s=2.0)
    est = TransientEstimator(cfg)
    rows = [est.update(float(a), b) for a, b in zip(t, dx)]
    batch = estimate_batch(t, dx, cfg)
    se = np.array([r.alpha_se for r in rows])
    b = batch["alpha_se"]
    ok = np.isfinite(se)
    np.testing.assert_array_equal(ok, np.isfinite(b))
    np.testing.assert_allclose(se[ok], b[ok], rtol=1e-9, atol=1e-12)

