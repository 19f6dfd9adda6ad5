"""The reference rules of falm_monitor.core.reference: scalar == batch, and against truth.

Hypothesis generates reference histories and state stamps that hit each rule
(inside, before, after, exactly at a stamp, stale, beyond the extrapolation
limit, a single reference, none); the message-level test drives the same rules
through the node's path and the replay's with rejected, duplicate and
backwards references among them.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from hypothesis import HealthCheck, example, given, note, settings
from hypothesis import strategies as st
from parity import contract
from props import examples
from test_pipeline import ENC, run_streaming, run_vectorised

from falm_monitor.adapters.fields import Fields
from falm_monitor.config import MonitorConfig
from falm_monitor.core.reference import Loc, interpolate, interpolate_batch, locate, locate_batch

SETTINGS = settings(max_examples=examples(300), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
TIMEOUT, MAX_EXTRAP = 0.3, 0.12


@st.composite
def histories(draw):
    """Ascending reference stamps, a window [lo, m) of them, and state stamps."""
    steps = draw(st.lists(st.one_of(st.floats(0.01, 0.1), st.floats(0.1, 0.6)),
                          min_size=0, max_size=12))
    T = 5.0 + np.cumsum([0.0, *steps]) if draw(st.booleans()) else np.zeros(0)
    n = len(T)
    lo = draw(st.integers(0, max(n - 1, 0)))
    m = draw(st.integers(lo, n))
    around = [float(x) for x in T]
    if m > lo:  # either side of the window the states see
        around += [float(T[lo] - d) for d in (0.05, 0.2, 0.5)]
        around += [float(T[m - 1] + d) for d in (0.05, 0.11, 0.2, 0.5)]
    ts = draw(st.lists(st.one_of(st.sampled_from(around) if around else st.just(5.0),
                                 st.floats(4.0, 12.0)), min_size=1, max_size=20))
    return T, lo, m, np.array(ts)


SEEN: Counter = Counter()  # what the generated inputs hit (checked by the last test)


# Generation meets every rule in practice; these make sure it does on every run (a
# rule the random draws happened to miss would otherwise go untested, and the check
# below would fail for the wrong reason).
_T3 = np.array([5.0, 5.1, 5.2])


@SETTINGS
@given(h=histories())
@example(h=(_T3, 0, 3, np.array([5.15, 5.05, 4.95, 4.7, 4.0, 5.25, 5.2])))  # every Loc
@example(h=(_T3, 0, 3, np.array([5.2 + 0.11, 5.0 - 0.11, 5.2 + 0.2, 5.0 - 0.5])))
@example(h=(_T3[:1], 0, 1, np.array([5.05, 5.0])))  # one reference
@example(h=(np.array([5.0, 5.5, 6.5]), 0, 3, np.array([6.0])))  # stale inside a gap
@example(h=(np.zeros(0), 0, 0, np.array([5.0])))  # none
def test_locate_batch_equals_scalar(h):
    T, lo, m, ts = h
    loc_b, j0, j1, u = locate_batch(T, np.full(len(ts), lo), np.full(len(ts), m), ts,
                                    TIMEOUT, MAX_EXTRAP)
    for k, t in enumerate(ts.tolist()):
        loc, i0, i1, uu = locate(T[lo:m].tolist(), t, TIMEOUT, MAX_EXTRAP)
        note(f"t={t} loc={loc!r}")
        SEEN[loc.name] += 1
        assert loc_b[k] == loc
        if loc < Loc.STALE:
            assert (j0[k] - lo, j1[k] - lo) == (i0, i1)
            contract("locate").check(u[k], uu, "u")


def test_locate_rules_one_by_one():
    T = [1.0, 1.1, 1.2]
    assert locate([], 1.0, TIMEOUT, MAX_EXTRAP)[0] is Loc.NONE
    assert locate(T, 1.15, TIMEOUT, MAX_EXTRAP) == (Loc.INSIDE, 1, 2, locate(T, 1.15, 1, 1)[3])
    assert locate(T, 1.2, TIMEOUT, MAX_EXTRAP) == (Loc.AFTER, 2, 2, 0.0)  # at the newest
    assert locate(T, 1.0, TIMEOUT, MAX_EXTRAP) == (Loc.INSIDE, 0, 1, 0.0)  # at the oldest
    loc, i0, i1, u = locate(T, 1.25, TIMEOUT, MAX_EXTRAP)
    assert (loc, i0, i1) == (Loc.AFTER, 1, 2) and math.isclose(u, 1.5)
    loc, i0, i1, u = locate(T, 0.95, TIMEOUT, MAX_EXTRAP)
    assert (loc, i0, i1) == (Loc.BEFORE, 0, 1) and math.isclose(u, -0.5)
    assert locate(T, 1.2 + MAX_EXTRAP * 1.01, TIMEOUT, MAX_EXTRAP)[0] is Loc.BEYOND
    assert locate(T, 1.0 - MAX_EXTRAP * 1.01, TIMEOUT, MAX_EXTRAP)[0] is Loc.BEYOND
    assert locate(T, 1.2 + TIMEOUT * 1.01, TIMEOUT, MAX_EXTRAP)[0] is Loc.STALE
    # one reference: nothing to extrapolate with; held, it would be off by speed x age
    assert locate([1.0], 1.05, TIMEOUT, MAX_EXTRAP)[0] is Loc.BEYOND
    assert locate([1.0], 0.95, TIMEOUT, MAX_EXTRAP)[0] is Loc.BEYOND
    assert locate([1.0], 1.0, TIMEOUT, MAX_EXTRAP) == (Loc.AFTER, 0, 0, 0.0)


def fields(rng, t):
    q = rng.normal(size=4)
    return Fields(t, tuple(rng.normal(size=3)), tuple(rng.normal(size=3)),
                  tuple(q / np.linalg.norm(q)), tuple(rng.normal(size=3)), None)


@SETTINGS
@given(u=st.lists(st.one_of(st.floats(-1.5, 2.5), st.just(0.0), st.just(1.0)), min_size=1,
                  max_size=10), seed=st.integers(0, 2**16))
def test_interpolate_batch_equals_scalar(u, seed):
    rng = np.random.default_rng(seed)
    rows = [fields(rng, float(k)) for k in range(4)]
    want = frozenset({"pos", "quat", "rate"})
    R = {k: np.array([getattr(f, k) for f in rows]) for k in ("pos", "vel", "quat", "rate")}
    j0 = rng.integers(0, 4, len(u))
    j1 = np.where(rng.random(len(u)) < 0.2, j0, rng.integers(0, 4, len(u)))
    got = interpolate_batch(R, j0, j1, np.array(u), want)
    for k, uu in enumerate(u):
        f = interpolate(rows[j0[k]], rows[j1[k]], uu, 0.0, want)
        for name in ("pos", "vel", "quat", "rate"):
            contract("interpolate").check(got[name][k], getattr(f, name), name)


def test_extrapolation_is_exact_on_a_linear_reference():
    """Before the oldest and after the newest: a constant-velocity reference is exact."""
    rows = [Fields(t, (3.0 * t, -2.0 * t, 1.0), (3.0, -2.0, 0.0), None, None, None)
            for t in (10.0, 10.1, 10.2)]
    times = [f.t for f in rows]
    for t in (9.95, 10.27):
        loc, i0, i1, u = locate(times, t, TIMEOUT, MAX_EXTRAP)
        assert loc in (Loc.BEFORE, Loc.AFTER)
        f = interpolate(rows[i0], rows[i1], u, t, frozenset({"pos"}))
        np.testing.assert_allclose(f.pos, (3.0 * t, -2.0 * t, 1.0), rtol=1e-12)


# -- the message level: the node's path == the replay's, the counters named ---------------
@st.composite
def message_streams(draw):
    """(role, receive time, raw) of a reference and a state on a moving vehicle.

    The reference has gaps (shorter and longer than the wait), duplicate stamps, a
    step back, NaN messages (rejected: they end the history) and arrives late (after
    the states it passes, or not); states land inside, before, after and beyond it.
    """
    msgs = []
    t = 10.0
    lag = draw(st.sampled_from([0.0, 0.3, 0.9]))  # the reference's transport lag
    for k in range(draw(st.integers(2, 40))):
        kind = draw(st.sampled_from(["ok"] * 6 + ["gap", "long", "dup", "back", "nan"]))
        t += ({"gap": 0.4, "long": 0.9, "back": -0.15}.get(kind, 0.0)
              + (0.0 if kind == "dup" else 0.05))
        pos = (float("nan"),) * 3 if kind == "nan" else (20.0 * t, 2.0 * t, 5.0)
        # arrival in the order published (a stamp may go back, the arrival does not)
        msgs.append(("ref", max(t, 10.0 + 0.05 * k) + lag + draw(st.floats(0.0, 0.02)),
                     ENC.encode(t, pos, (0, 0, 0, 1), (20.0, 2.0, 0.0), (0, 0, 0))))
    t_ref_end = t
    for _ in range(draw(st.integers(1, 60))):
        ts = draw(st.floats(9.8, t_ref_end + 0.4))
        msgs.append(("state", ts + draw(st.floats(-0.05, 0.1)),
                     ENC.encode(ts, (20.0 * ts + 0.1, 2.0 * ts, 5.0), (0, 0, 0, 1),
                                (20.0, 2.0, 0.0), (0, 0, 0))))
    msgs.sort(key=lambda m: m[1])
    return msgs


CFG = MonitorConfig(components=["position"], reference_timeout_s=TIMEOUT,
                    max_extrapolation_s=MAX_EXTRAP).with_values(window_s=0.5, min_samples=3)
#: what the message streams must hit (the association's rules among them: held states,
#: waits that ran out, interpolated and extrapolated samples)
RULES = ("no_reference", "invalid_reference", "stale_reference", "beyond_extrapolation",
         "extrapolated", "interpolated", "held", "wait_expired", "reference_duplicate",
         "reference_backwards", "bad_reference")


@settings(max_examples=examples(150), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msgs=message_streams(), chunk=st.sampled_from([3, 17, 1000]))
def test_reference_rules_node_path_equals_replay_path(msgs, chunk):
    pipe_s, rows = run_streaming(msgs, CFG)
    pipe_v, cols, events = run_vectorised(msgs, CFG, chunk=chunk)
    assert pipe_s.state.counters == pipe_v.state.counters
    c = pipe_s.state.counters
    note(str(c.as_dict()))
    for name in RULES:
        SEEN[name] += bool(getattr(c, name))
    assert len(rows) == len(cols["t"])
    np.testing.assert_array_equal([r.t for r in rows], cols["t"])
    # the truth: every sample's reference is the vehicle's, so ||dX|| is the 0.1 m offset
    np.testing.assert_allclose(np.exp(cols["log_norm"]), 0.1, rtol=1e-6)


def test_generated_inputs_hit_every_rule():
    """The property tests above were not vacuous: each rule was met (runs after them)."""
    for name in [loc.name for loc in Loc] + list(RULES):
        assert SEEN[name] > 0, name
