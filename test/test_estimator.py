"""The streaming estimator against closed forms, its batch twin and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parity import tolerance
from props import examples

from falm_monitor.config import EstimatorConfig
from falm_monitor.estimator import (
    INDICATOR_NAMES,
    REJECT_REASONS,
    TransientEstimator,
    estimate_batch,
    log_norm_batch,
)

FLOAT_COLS = [n for n in INDICATOR_NAMES if n not in ("alarm", "valid")]


def run_stream(t, dx, cfg, speed=None):
    est = TransientEstimator(cfg)
    rows = []
    for k in range(len(t)):
        sp = None if speed is None else speed[k]
        rows.append(est.update(t[k], dx[k], sp))
    return est, rows


def assert_parity(rows, batch, rtol=1e-9, half_h=None):
    """Streaming rows equal the batch columns: exact for flags, rtol for floats.

    Floats compare with |a - b| <= rtol (|a| + scale), scale = the column's largest
    magnitude: values at the rounding floor of a column (alpha near 0) have no
    relative accuracy in either path. With ``half_h`` (H / 2 of the config),
    p_bound = exp(-J H / 2) may also differ by what the two J_risk imply.
    """
    acc = np.array([r is not None for r in rows])
    np.testing.assert_array_equal(acc, batch["accepted"])
    rr = [r for r in rows if r is not None]
    for name in ("alarm", "valid"):
        np.testing.assert_array_equal([getattr(r, name) for r in rr], batch[name][acc], name)
    for name in FLOAT_COLS:
        a = np.array([getattr(r, name) for r in rr], dtype=float)
        b = batch[name][acc]
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), name)
        m = np.isfinite(a)
        if not m.any():
            continue
        tol = tolerance(name, a[m], rtol)
        if name == "p_bound" and half_h is not None:
            j_s = np.array([r.j_risk for r in rr])[m]
            tol += a[m] * half_h * np.abs(j_s - batch["j_risk"][acc][m]) * (1 + 1e-6)
        np.testing.assert_array_less(np.abs(a[m] - b[m]), tol, err_msg=name)


# -- closed forms ----------------------------------------------------------------------
@pytest.mark.parametrize("p", [1.0, 2.0, math.inf, 3.0])
def test_linear_log_norm_irregular_sampling_gives_exact_slope(p):
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.001, 0.03, 3000))
    slope = 0.37
    direction = rng.normal(size=4)
    direction /= np.linalg.norm(direction, ord=p)
    dx = np.exp(-2.0 + slope * t)[:, None] * direction  # ||dx||_p = exp(-2 + slope t)
    est, rows = run_stream(t, dx, EstimatorConfig(window_s=1.5, p=p))
    valid = [r for r in rows if r.valid]
    assert len(valid) > 2000
    for r in valid:
        assert r.alpha == pytest.approx(slope, rel=1e-9)
        assert r.alpha_inst == pytest.approx(slope, rel=1e-6)
        assert r.beta == pytest.approx(0.0, abs=1e-9)
        assert r.p_bound == 1.0  # alpha > 0: the Chernoff bound says nothing
    # growth all the time: frequency 1 and cumulative = slope * valid time
    last = rows[-1]
    assert last.instability_frequency == 1.0
    t_valid = sum(b.t - a.t for a, b in zip(rows, rows[1:]) if b.valid)
    assert last.cumulative_instability == pytest.approx(slope * t_valid, rel=1e-9)


def test_decaying_log_norm_gives_chernoff_bound_formula():
    rng = np.random.default_rng(2)
    n = 4000
    dt = rng.uniform(0.005, 0.015, n)
    t = np.cumsum(dt)
    b, a = 0.04, -0.3
    y = a * dt + np.sqrt(b * dt) * rng.standard_normal(n)
    dx = np.exp(np.cumsum(y))[:, None] * np.array([[0.6, 0.8]])
    cfg = EstimatorConfig(window_s=5.0, horizon_s=2.0)
    est, rows = run_stream(t, dx, cfg)
    r = rows[-1]
    assert r.valid and r.alpha < 0
    assert r.j_risk == pytest.approx(r.alpha**2 / r.beta, rel=1e-12)
    assert r.p_bound == pytest.approx(math.exp(-r.alpha**2 * 2.0 / (2 * r.beta)), rel=1e-12)
    assert r.instability_frequency < 0.5


@pytest.mark.parametrize("irregular", [False, True])
def test_brownian_log_norm_beta_recovers_diffusion(irregular):
    rng = np.random.default_rng(3 + irregular)
    n = 12000
    dt = rng.uniform(0.002, 0.018, n) if irregular else np.full(n, 0.01)
    t = np.cumsum(dt)
    a, b = 0.05, 0.8
    y = a * dt + np.sqrt(b * dt) * rng.standard_normal(n)
    dx = np.exp(np.cumsum(y))[:, None] * np.array([[1.0, 0.0, 0.0]])
    cfg = EstimatorConfig(window_s=20.0, max_gap_s=1.0)  # about 2000 samples a window
    est, rows = run_stream(t, dx, cfg)
    # disjoint windows: each estimate is within 10 % of b
    ends = [k for k in range(len(t)) if rows[k].valid][::2000]
    assert len(ends) >= 4
    for k in ends:
        assert est.config.window_s / 0.01 >= 500
        assert rows[k].beta == pytest.approx(b, rel=0.10), (k, rows[k].beta)


def test_log_norm_of_enormous_and_tiny_vectors_is_exact():
    est = TransientEstimator(EstimatorConfig(eps=1e-300))
    r = est.update(0.0, [1e300, 1e300, 0.0])
    assert r.log_norm == pytest.approx(math.log(1e300) + 0.5 * math.log(2.0), rel=1e-14)
    r = est.update(0.01, [3e-200, 4e-200, 0.0])
    assert r.log_norm == pytest.approx(math.log(5e-200), rel=1e-13)
    assert est.counters.floored == 0
    # general p with Python floats: ** overflows; the sample is rescaled, not rejected
    e3 = TransientEstimator(EstimatorConfig(p=2.5))
    r = e3.update(0.0, [1e300, 2e300])
    assert r is not None and r.log_norm == pytest.approx(
        math.log(1e300) + math.log((1 + 2**2.5) ** (1 / 2.5)), rel=1e-13)
    x = np.array([[1e300, -1e300, 2e300], [3e-200, 4e-200, 0.0], [0.0, 0.0, 0.0]])
    for p in (1.0, 2.0, math.inf, 3.0):
        got = log_norm_batch(x, p)
        ref = [math.log(np.linalg.norm(row / 1e300, ord=p)) + math.log(1e300) for row in x[:1]]
        assert got[0] == pytest.approx(ref[0], rel=1e-13)
        assert got[1] == pytest.approx(math.log(np.linalg.norm(x[1] * 1e200, ord=p)) -
                                       200 * math.log(10), rel=1e-12)
        assert got[2] == -math.inf


# -- parity ------------------------------------------------------------------------------
def faulty_series(n, seed):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.004, 0.016, n))
    lg = 0.4 * np.sin(t / 3.0) + 0.05 * np.cumsum(rng.standard_normal(n))
    dx = np.exp(lg)[:, None] * rng.standard_normal((n, 6))
    dx[rng.integers(0, n, n // 200)] = np.nan
    dx[rng.integers(0, n, n // 300)] = 0.0
    t[rng.integers(0, n, n // 400)] = np.inf
    k = n // 2
    t[k:k + 4] = t[k - 1]  # duplicates
    t[k + 200:] -= 3.0  # time goes backwards once
    t[k + 2000:] += 5.0  # and a gap
    speed = rng.uniform(0.0, 20.0, n)
    speed[::777] = np.nan
    return t, dx, speed


@pytest.mark.parametrize("cfg", [
    EstimatorConfig(window_s=0.5, amplitude_floor=1.0, hold_s=0.1, clear_s=0.3),
    EstimatorConfig(window_s=2.0, p=1, growth_condition="alpha_or_p_bound", amplitude_limit=8.0),
    EstimatorConfig(window_s=0.2, p=math.inf, growth_condition="p_bound", hold_s=0.0),
])
def test_streaming_equals_batch_with_faults(cfg):
    t, dx, speed = faulty_series(30000, 5)
    est, rows = run_stream(t, dx, cfg, speed)
    batch = estimate_batch(t, dx, cfg, speed=speed)
    assert_parity(rows, batch)
    assert est.counters == batch.counters
    assert est.counters.time_backwards >= 1 and est.counters.gap >= 1
    assert est.pop_events() == batch.events
    assert len(batch.events) > 0


@pytest.mark.parametrize("fault", ["none", "backwards", "duplicate", "gap", "nan_t", "nan_dx",
                                   "zero_dx", "huge_dx"])
def test_streaming_equals_batch_with_one_fault(fault):
    """Each fault alone, on a clean series: the batch's fast path meets each slow path."""
    rng = np.random.default_rng(11)
    n = 5000
    t = np.cumsum(rng.uniform(0.008, 0.012, n))
    dx = np.exp(0.3 * t)[:, None] * (1.0 + 0.01 * rng.standard_normal((n, 3)))
    k = 2500
    if fault == "backwards":
        t[k:] -= 2.0
    elif fault == "duplicate":
        t[k] = t[k - 1]
    elif fault == "gap":
        t[k:] += 3.0
    elif fault == "nan_t":
        t[k] = np.nan
    elif fault == "nan_dx":
        dx[k, 1] = np.inf
    elif fault == "zero_dx":
        dx[k] = 0.0
    elif fault == "huge_dx":
        dx[k] = 1e300
    cfg = EstimatorConfig(window_s=1.0, hold_s=0.05, clear_s=0.1, max_gap_s=0.5)
    est, rows = run_stream(t, dx, cfg)
    batch = estimate_batch(t, dx, cfg)
    assert_parity(rows, batch)
    assert est.counters == batch.counters
    assert est.pop_events() == batch.events


def test_spike_leaving_the_window_leaves_exact_sums():
    """A 1e300 spike's increments dwarf the rest; once they leave, the sums are exact."""
    cfg = EstimatorConfig(window_s=1.0)
    est = TransientEstimator(cfg)
    rng = np.random.default_rng(3)
    for k in range(400):
        t = 0.01 * k
        v = 1e300 if k == 150 else math.exp(0.3 * t) * (1 + 0.01 * rng.standard_normal())
        est.update(t, [v, v])
        if k in (252, 253, 260, 300):  # the spike has just left, and a little later
            run = np.array(est.running_sums())
            exact = np.array(est.exact_sums())
            assert np.all(np.abs(run - exact) <= 1e-12 * np.abs(exact) + 1e-12), k


@pytest.mark.parametrize("faulty", [True, False])
def test_batch_leaves_its_inputs_untouched(faulty):
    t, dx, speed = faulty_series(3000, 8)
    if not faulty:  # every row accepted: the path that writes into the result columns
        rng = np.random.default_rng(8)
        t, dx, speed = np.arange(3000) * 0.01, rng.standard_normal((3000, 6)), np.full(3000, 5.0)
    copies = (t.copy(), dx.copy(), speed.copy())
    res = estimate_batch(t, dx, EstimatorConfig(window_s=0.5), speed=speed)
    for before, after in zip(copies, (t, dx, speed)):
        np.testing.assert_array_equal(before, after)
    assert np.isfinite(res["alpha_norm"]).any()
    assert res["accepted"].all() != faulty


def test_batch_in_chunks_continues_the_stream():
    t, dx, speed = faulty_series(20000, 6)
    cfg = EstimatorConfig(window_s=0.5, hold_s=0.05, clear_s=0.2)
    est, rows = run_stream(t, dx, cfg, speed)
    mixed = TransientEstimator(cfg)
    out = {n: [] for n in ("accepted", *INDICATOR_NAMES)}
    cuts = [0, 1, 777, 778, 5000, 12345, 20000]
    for a, b in zip(cuts, cuts[1:]):
        if a == 777:  # one sample through the streaming path in between
            r = mixed.update(t[a], dx[a], speed[a])
            out["accepted"].append(np.array([r is not None]))
            for n in INDICATOR_NAMES:
                out[n].append(np.array([getattr(r, n) if r else (np.nan if n not in
                                        ("alarm", "valid") else False)]))
            continue
        part = mixed.update_batch(t[a:b], dx[a:b], speed[a:b])
        for n in out:
            out[n].append(part[n])
    joined = {n: np.concatenate(v) for n, v in out.items()}
    joined["alarm"] = joined["alarm"].astype(bool)
    joined["valid"] = joined["valid"].astype(bool)
    joined["accepted"] = joined["accepted"].astype(bool)
    # the rejected streaming row at a cut carries no alarm; compare accepted rows only
    assert_parity(rows, joined)
    assert est.counters == mixed.counters


@pytest.mark.slow
def test_ten_million_updates_running_sums_exact_and_batch_parity():
    """10^7 streaming updates: sums equal exact recomputation, and batch parity holds."""
    n = 10_000_000
    rng = np.random.default_rng(7)
    t = np.arange(n) * 0.01 + 1.7e9  # epoch-like stamps: large offsets must not hurt
    lg = 0.02 * np.cumsum(rng.standard_normal(n)) * 0.1 + 0.5 * np.sin(np.arange(n) * 1e-4)
    dx = np.exp(lg)[:, None] * np.array([[0.6, 0.8]])
    cfg = EstimatorConfig(window_s=2.0)
    est = TransientEstimator(cfg)
    alpha = np.empty(n)
    beta = np.empty(n)
    upd = est.update
    dl = dx.tolist()
    tl = t.tolist()
    for k in range(n):
        r = upd(tl[k], dl[k])
        alpha[k] = r.alpha
        beta[k] = r.beta
    run = np.array(est.running_sums())
    exact = np.array(est.exact_sums())
    scale = np.array([est.window_len * cfg.window_s, est.window_len, est.window_len *
                      cfg.window_s**2, est.window_len * cfg.window_s, 1.0])
    assert np.all(np.abs(run - exact) <= 1e-9 * (np.abs(exact) + scale))
    b = estimate_batch(t, dx, cfg)
    for a_s, a_b in ((alpha, b["alpha"]), (beta, b["beta"])):
        m = np.isfinite(a_s)
        np.testing.assert_array_equal(m, np.isfinite(a_b))
        sc = np.max(np.abs(a_s[m]))
        assert np.all(np.abs(a_s[m] - a_b[m]) <= 1e-9 * (np.abs(a_s[m]) + sc))


# -- alarm ---------------------------------------------------------------------------------
def test_alarm_quiet_on_stationary_noise_and_gate_is_what_keeps_it_quiet():
    rng = np.random.default_rng(8)
    n = 100_000
    t = np.arange(n) * 0.01
    dx = 0.2 * rng.standard_normal((n, 6))  # ||dX|| about 0.5, below the floor of 1
    cfg = EstimatorConfig(window_s=1.0, amplitude_floor=1.0, alpha_threshold=0.05)
    est, rows = run_stream(t, dx, cfg)
    assert not any(r.alarm for r in rows)
    assert est.pop_events() == []
    # without the amplitude gate the same noise trips the growth test: the trap
    ungated = estimate_batch(t, dx, EstimatorConfig(window_s=1.0, amplitude_floor=0.0))
    assert ungated["alarm"].any()


@pytest.mark.parametrize("rate", [0.3, 1.0, 3.0])
def test_alarm_raised_on_divergence_within_hold_plus_window(rate):
    rng = np.random.default_rng(9)
    t = np.arange(0, 40, 0.01)
    onset = 25.0
    dx = 0.2 * rng.standard_normal((len(t), 6))
    g = t >= onset
    dx[g, 0] += 1.5 * np.exp(rate * (t[g] - onset))  # above the floor from the onset
    # the growth test alone (the divergence limit, on by default, would trip first at 3.0)
    cfg = EstimatorConfig(window_s=1.0, amplitude_floor=1.0, alpha_threshold=0.1, hold_s=0.3,
                          divergence_factor=0.0)
    est, rows = run_stream(t, dx, cfg)
    events = est.pop_events()
    raised = [e for e in events if e.kind == "raised"]
    assert raised, "no alarm on an exponentially diverging perturbation"
    assert onset <= raised[0].t <= onset + cfg.hold_s + cfg.window_s
    assert raised[0].cause == "growth"


def test_alarm_hysteresis_clear_and_amplitude_limit():
    t = np.arange(0, 25, 0.01)
    lg = np.where(t < 10, 0.5 * t, 5.0 - 0.5 * (t - 10))  # grow, then decay back by t = 20
    dx = np.exp(lg)[:, None]
    cfg = EstimatorConfig(window_s=0.5, amplitude_floor=1.0, hold_s=0.2, clear_s=1.0,
                          min_samples=5)
    est, rows = run_stream(t, dx, cfg)
    ev = [e for e in est.pop_events() if e.kind in ("raised", "cleared")]
    assert [e.kind for e in ev] == ["raised", "cleared"]
    assert ev[0].t == pytest.approx(0.5 + 0.2, abs=0.02)  # window fills, then hold
    # the alarm stays on while ||dX|| is beyond the floor, though alpha turned negative at
    # 10 s: it clears once the perturbation is back within the floor (20 s) for clear_s
    assert ev[1].t == pytest.approx(20.0 + cfg.clear_s, abs=0.02)
    assert all(r.alarm for r in rows if 1.0 < r.t < 20.0)
    cfg2 = EstimatorConfig(window_s=0.5, amplitude_floor=1.0, amplitude_limit=50.0,
                           alpha_threshold=100.0, hold_s=0.0)
    est2, rows2 = run_stream(t, dx, cfg2)
    ev2 = [e for e in est2.pop_events() if e.kind == "raised"]
    assert ev2[0].cause == "amplitude"
    assert ev2[0].t == pytest.approx(math.log(50.0) / 0.5, abs=0.011)


# -- bad input ---------------------------------------------------------------------------
def test_each_fault_has_its_counter():
    est = TransientEstimator(EstimatorConfig(max_gap_s=0.5))
    assert est.update(0.0, [1.0, 2.0]) is not None
    assert est.update(float("nan"), [1.0, 2.0]) is None
    assert est.update("x", [1.0, 2.0]) is None
    assert est.update(0.1, [1.0, float("inf")]) is None
    assert est.update(0.1, [1.0, "a"]) is None
    assert est.update(0.1, [1.0, 2.0, 3.0]) is None
    assert est.update(0.1, 5.0) is None
    assert est.update(0.0, [1.0, 2.0]) is None  # duplicate
    r = est.update(0.1, [0.0, 0.0])  # zero perturbation: floored, not rejected
    assert r is not None and r.log_norm == pytest.approx(math.log(est.config.eps))
    assert est.update(0.2, [1.0, 1.0], speed=float("nan")) is not None
    assert est.update(0.15, [1.0, 1.0]) is None  # late (within late_tolerance_s): dropped
    assert est.window_len == 3
    est.update(-0.5, [1.0, 1.0])  # further back than late_tolerance_s: reset
    assert est.window_len == 1
    est.update(2.0, [1.0, 1.0])  # gap: reset
    assert est.window_len == 1
    c = est.counters
    assert (c.nonfinite_t, c.nonfinite_dx, c.bad_length, c.duplicate_t) == (2, 2, 2, 1)
    assert (c.late_t, c.floored, c.nonfinite_speed, c.time_backwards, c.gap) == (1, 1, 1, 1, 1)
    assert c.received == c.accepted + c.rejected == 13


finite_or_not = st.one_of(
    st.floats(-1e6, 1e6), st.just(float("nan")), st.just(float("inf")), st.just(0.0),
    st.floats(-1e300, 1e300),
)


@settings(max_examples=examples(150), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steps=st.lists(
        st.tuples(
            st.one_of(st.floats(0.0, 0.05), st.just(0.0), st.floats(-1.0, 0.0),
                      st.just(float("nan")), st.floats(0.5, 3.0)),
            st.lists(finite_or_not, min_size=3, max_size=3),
        ),
        min_size=1, max_size=300,
    ),
    p=st.sampled_from([1.0, 2.0, math.inf, 2.5]),
)
def test_property_random_faults_never_crash_and_match_batch(steps, p):
    cfg = EstimatorConfig(window_s=0.3, min_samples=3, p=p, max_gap_s=0.4, hold_s=0.02)
    t = np.cumsum([s[0] if math.isfinite(s[0]) else 0.0 for s in steps])
    t = np.where([math.isfinite(s[0]) for s in steps], t, np.nan)
    dx = np.array([s[1] for s in steps], dtype=float)
    est, rows = run_stream(t, dx, cfg)
    for r in rows:
        if r is not None and r.valid:
            for name in FLOAT_COLS:
                if name != "alpha_norm":
                    assert math.isfinite(getattr(r, name)), name
    c = est.counters
    assert c.received == len(steps) == c.accepted + c.rejected
    assert c.accepted == sum(r is not None for r in rows)
    assert sum(getattr(c, k) for k in REJECT_REASONS) == c.rejected
    batch = estimate_batch(t, dx, cfg)
    assert batch.counters == c
    assert_parity(rows, batch)


@pytest.mark.parametrize("q,F,K", [(4, 65536, 4096), (1, 1024, 512), (3, 72, 72), (1, 8, 8),
                                   (5, 3 * 4096, 4096)])
def test_blocked_prefix_sums_equal_chunked_cumsum(q, F, K):
    """The batch's blocked prefix sums equal np.cumsum within each K-row chunk."""
    from falm_monitor.estimator.sums import prefix_chunks as _prefix_chunks

    a = np.random.default_rng(q + K).standard_normal((q, F))
    want = np.cumsum(a.reshape(q, -1, K), axis=2).reshape(q, F)
    _prefix_chunks(a, K)
    np.testing.assert_allclose(a, want, rtol=0, atol=1e-13 * K)


def test_dyadic_range_sums_equal_direct_sums_and_ignore_spikes_outside():
    from falm_monitor.estimator.sums import range_sums as _range_sums

    rng = np.random.default_rng(5)
    q = rng.random(1001)
    lo = rng.integers(0, 1001, 400)
    hi = np.minimum(lo + rng.integers(0, 300, 400), 1001)
    want = np.array([math.fsum(q[a:b]) for a, b in zip(lo, hi)])
    np.testing.assert_allclose(_range_sums(q, lo, hi), want, rtol=1e-14, atol=0)
    q[500] = 1e300  # outside every range below: no digit of theirs may be lost
    lo, hi = np.array([0, 501, 300]), np.array([500, 900, 500])
    want = np.array([math.fsum(q[a:b]) for a, b in zip(lo, hi)])
    np.testing.assert_allclose(_range_sums(q, lo, hi), want, rtol=1e-14, atol=0)


def test_streaming_equals_batch_on_glitchy_telemetry():
    """Glitches (dX 1e12 times for one sample) every 3 s: both paths keep their digits."""
    rng = np.random.default_rng(12)
    n = 20000
    t = np.arange(n) * 0.01
    dx = np.exp(0.001 * np.cumsum(rng.standard_normal(n)))[:, None] * (
        1 + 1e-4 * rng.standard_normal((n, 4)))
    dx[::300] *= 1e12
    cfg = EstimatorConfig(window_s=1.0)
    est, rows = run_stream(t, dx, cfg)
    batch = estimate_batch(t, dx, cfg)
    assert_parity(rows, batch)
    # between glitches, beta to 1e-9 of itself, not of the glitches' scale (alpha and
    # j_risk, near 0 here, are at their rounding floor: assert_parity covers them)
    calm = (np.arange(n) % 300 > 102) & (np.arange(n) > 300)
    a = np.array([r.beta for r in rows])[calm]
    np.testing.assert_allclose(batch["beta"][calm], a, rtol=1e-9, atol=0)


# -- parity on every rule -------------------------------------------------------------------
RULE_KINDS = ("regular", "close", "duplicate", "late", "backwards", "gap", "floor", "grow",
              "decay")
LATE_S = 0.04  # late_tolerance_s of the parity test


@st.composite
def rule_series(draw):
    """Stamps and dX whose every stretch hits one rule; each rule at least once."""
    kinds = ["regular", *draw(st.permutations(RULE_KINDS))]
    kinds += draw(st.lists(st.sampled_from(RULE_KINDS), max_size=6))
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    t, lg, out_t, out_l, zero = 100.0, 0.0, [], [], []
    for kind in kinds:
        m = int(rng.integers(5, 60))
        if kind == "close":  # steps below min_dt: every min_dt one is kept
            dts = rng.uniform(0.0005, 0.0024, m)
        elif kind == "duplicate":
            dts = np.zeros(m // 5 + 1)
        elif kind == "backwards":  # further back than LATE_S: a reset
            dts = np.concatenate([[-rng.uniform(0.05, 3.0)], rng.uniform(0.01, 0.03, m)])
        elif kind == "late":  # one stamp back by at most LATE_S, then on from before it
            # back by more than min_dt: after a 'close' stretch the last accepted stamp
            # is up to min_dt (2.5 ms) before the last one drawn, and a smaller step
            # back from that would be a duplicate, not late
            back = rng.uniform(0.004, LATE_S)
            dts = np.concatenate([[-back, back + 0.01], rng.uniform(0.01, 0.03, m)])
        elif kind == "gap":
            dts = np.concatenate([[rng.uniform(0.6, 3.0)], rng.uniform(0.01, 0.03, m)])
        else:
            dts = rng.uniform(0.004, 0.03, 3 * m)
        rate = {"grow": 2.0, "decay": -2.0}.get(kind, 0.0)
        if kind == "grow":  # above the floor, and growing for over window + hold
            lg = max(lg, math.log(1.5))
            dts = rng.uniform(0.004, 0.03, 60)
        for dt in dts:
            t += dt
            lg += rate * max(dt, 0.0) + 0.05 * rng.standard_normal()
            out_t.append(t)
            out_l.append(lg)
            zero.append(kind == "floor" and rng.random() < 0.5)
    t = np.array(out_t)
    direction = rng.standard_normal(3)
    dx = np.exp(np.array(out_l))[:, None] * direction / np.linalg.norm(direction)
    dx[np.array(zero)] = 0.0
    return t, dx, kinds


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.data_too_large])
@given(series=rule_series(), cut=st.floats(0.0, 1.0),
       mode=st.sampled_from(["alpha", "p_bound", "alpha_or_p_bound", "alpha_and_p_bound"]))
def test_property_parity_on_every_rule(series, cut, mode):
    """min_dt, duplicates, backwards, gaps, floors, amplitude gate, hold/clear: both paths."""
    t, dx, kinds = series
    cfg = EstimatorConfig(window_s=0.25, min_samples=4, min_dt_s=2.5e-3, max_gap_s=0.5,
                          eps=1e-3, amplitude_floor=1.2, alpha_threshold=0.5, hold_s=0.05,
                          clear_s=0.1, growth_condition=mode, p_max=0.6,
                          late_tolerance_s=LATE_S)
    est, rows = run_stream(t, dx, cfg)
    batch = estimate_batch(t, dx, cfg)
    # steep growth next to flat stretches puts alpha at its column's rounding floor
    # in places; p_bound is compared with what that implies for J_risk
    assert_parity(rows, batch, half_h=0.5 * cfg.horizon_s)
    assert est.counters == batch.counters
    assert est.pop_events() == batch.events
    c = est.counters
    # every rule was hit by this example
    assert c.duplicate_t > 0 and c.time_backwards > 0 and c.gap > 0 and c.floored > 0
    assert c.late_t > 0
    assert mode == "p_bound" or any(e.kind == "raised" for e in batch.events)
    # the same in two batches cut anywhere
    k = int(cut * len(t))
    two = TransientEstimator(cfg)
    a, b = two.update_batch(t[:k], dx[:k]), two.update_batch(t[k:], dx[k:])
    joined = {n: np.concatenate([a[n], b[n]]) for n in ("accepted", *INDICATOR_NAMES)}
    assert_parity(rows, joined, half_h=0.5 * cfg.horizon_s)
    assert a.events + b.events == batch.events
    assert two.counters == c


@pytest.mark.parametrize("t, dx, reason", [
    (0.0, [1j], "nonfinite_dx"), (0.0, [1.0, 2j], "nonfinite_dx"),
    (10**400, [1.0], "nonfinite_t"), (1j, [1.0], "nonfinite_t"),
    (0.0, [10**400], "nonfinite_dx"), (0.0, ["1.0"], "nonfinite_dx"),
    (0.0, [None], "nonfinite_dx"), (None, [1.0], "nonfinite_t"),
])
def test_update_never_raises_and_counts_every_reject(t, dx, reason):
    """The docstring's promise: bad input is a counted rejection, never an exception."""
    for p in (2.0, 1.0, math.inf, 3.0):
        est = TransientEstimator(EstimatorConfig(p=p))
        assert est.update(t, dx) is None
        c = est.counters
        assert getattr(c, reason) == 1
        assert c.received == c.accepted + c.rejected == 1
