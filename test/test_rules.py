"""Each rule of the estimator: the scalar form row by row equals the batch form.

Hypothesis generates inputs that hit every branch of a rule (the ``note`` calls
and the final counts make sure the interesting cases were generated).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from parity import contract
from props import examples

from falm_monitor.estimator import alarm, rules
from falm_monitor.estimator.records import Cause
from falm_monitor.estimator.sums import prefix_chunks
from falm_monitor.interfaces import GrowthCondition

SETTINGS = settings(max_examples=examples(200), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
MIN_DT, MAX_GAP, LATE = 0.01, 0.5, 0.3
REJECTED = (rules.Step.DUPLICATE, rules.Step.LATE)
SEEN: set = set()

# steps that hit each branch of step_kind: duplicates (0 and below min_dt), normal,
# late (back by at most LATE), backwards (further back), gaps
steps = st.lists(st.one_of(st.just(0.0), st.floats(0.0, MIN_DT, exclude_max=True),
                           st.floats(MIN_DT, MAX_GAP), st.floats(-2.0, -1e-6),
                           st.just(-LATE), st.floats(-LATE, -1e-6),
                           st.floats(MAX_GAP, 3.0, exclude_min=True)),
                 min_size=1, max_size=120)


def sequential_steps(t, t_prev, late=LATE):
    """The scalar rule applied in order: kind of each stamp, and the kept stamps."""
    kinds, last = [], t_prev
    for x in t:
        k = rules.step_kind(None if last is None else x - last, MIN_DT, MAX_GAP, late)
        kinds.append(k)
        if k not in REJECTED:
            last = x
    return kinds


@SETTINGS
@given(d=steps, t_prev=st.one_of(st.none(), st.floats(-1.0, 1.0)),
       late=st.sampled_from([0.0, LATE]))
def test_step_rule_batch_equals_scalar(d, t_prev, late):
    t = np.cumsum(d) + 10.0
    kinds = sequential_steps(t.tolist(), t_prev, late)
    SEEN.update(kinds)
    keep, n_late = rules.accepted_stamps(t, t_prev, MIN_DT, late)
    want_keep = np.array([k not in REJECTED for k in kinds])
    np.testing.assert_array_equal(np.ones(len(t), bool) if keep is None else keep, want_keep)
    assert n_late == kinds.count(rules.Step.LATE)
    tk = t[want_keep]
    dd = np.empty(len(tk))
    dd[1:] = np.diff(tk)
    dd[0] = tk[0] - t_prev if t_prev is not None else np.nan
    rows, n_back, n_gap = rules.resets(dd, MAX_GAP)
    kept = [k for k in kinds if k not in REJECTED]
    starts = [i for i, k in enumerate(kept) if k in (rules.Step.FIRST, rules.Step.BACKWARDS,
                                                     rules.Step.GAP)]
    np.testing.assert_array_equal(rows, starts)
    assert n_back == kept.count(rules.Step.BACKWARDS)
    assert n_gap == kept.count(rules.Step.GAP)


def test_step_rule_generated_steps_hit_every_kind():
    """The property test above met every kind of step (runs after it)."""
    assert SEEN == set(rules.Step)


def test_one_late_stamp_is_dropped_not_a_reset_and_a_jump_back_still_resets():
    t = [0.0, 0.1, 0.2, 0.15, 0.3, 0.4, -5.0, -4.9]
    kinds = sequential_steps(t, None, late=0.1)
    S = rules.Step
    assert kinds == [S.FIRST, S.NEXT, S.NEXT, S.LATE, S.NEXT, S.NEXT, S.BACKWARDS, S.NEXT]
    # late_tolerance_s 0: every step back is a reset, as before the late rule
    assert sequential_steps(t, None, late=0.0)[3] is S.BACKWARDS


def test_step_rule_keeps_every_min_dt_in_a_run_of_close_stamps():
    """The reported bug: 1 ms stamps with min_dt 2.5 ms keep every third, not only the first."""
    t = np.arange(5000) * 1e-3
    keep, n_late = rules.accepted_stamps(t, None, 2.5e-3)
    assert keep.sum() == 1667 and n_late == 0
    np.testing.assert_array_equal(np.flatnonzero(keep), np.arange(0, 5000, 3))


maybe_nan = st.one_of(st.floats(-1.0, 1e3), st.just(0.0), st.just(math.nan))
sums = st.tuples(st.integers(0, 40), st.one_of(st.floats(-1e3, 1e3), st.just(math.nan)),
                 maybe_nan, maybe_nan, maybe_nan, st.floats(0.0, 5.0))


@SETTINGS
@given(rows=st.lists(sums, min_size=1, max_size=50), beta_min=st.sampled_from([0.0, 1e-9, 0.3]),
       half_h=st.sampled_from([0.0, 0.5, 5.0]), res=st.sampled_from([0.0, 1e-7, 0.5]))
def test_indicator_formulas_batch_equal_scalar(rows, beta_min, half_h, res):
    n = np.array([r[0] for r in rows])
    dxy, dxx, dyy, bnum, span = (np.array([r[j] for r in rows], dtype=float)
                                 for j in (1, 2, 3, 4, 5))
    want = np.array([rules.indicators(*r, res, beta_min, half_h) for r in rows])
    out = tuple(np.empty(len(rows)) for _ in range(5))
    got = np.array(rules.indicators_batch(n, dxy, dxx, dyy, bnum.copy(), span, res, beta_min,
                                          half_h, out)).T
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    contract("indicators").check(got, want)  # numpy's exp may differ from libm's


@SETTINGS
@given(rows=st.lists(st.tuples(st.integers(0, 20), st.floats(0.0, 3.0),
                               st.one_of(st.floats(-5, 5), st.just(math.inf), st.just(math.nan)),
                               st.one_of(st.floats(-5, 5), st.just(math.nan))),
                     min_size=1, max_size=60),
       min_samples=st.integers(3, 12))
def test_validity_batch_equals_scalar(rows, min_samples):
    n, el, j, ai = (np.array([r[i] for r in rows], dtype=float) for i in range(4))
    want = [rules.is_valid(*r, min_samples, 1.5) for r in rows]
    got, bad = rules.is_valid_batch(n.astype(int), el, j, ai, min_samples, 1.5)
    contract("is_valid").check(got, [w is True for w in want])
    assert bad == sum(w is False for w in want)


@SETTINGS
@given(rows=st.lists(st.tuples(st.floats(0.0, 0.1), st.one_of(st.floats(-3, 3), st.just(0.0),
                                                               st.just(math.nan)),
                               st.booleans()), min_size=1, max_size=80),
       before=st.tuples(st.floats(0, 10), st.floats(0, 1), st.floats(0, 5)))
def test_running_totals_batch_equal_scalar(rows, before):
    c0 = rules.Cumulative(before[0], min(before[0], before[1] * before[0]), before[2])
    cs = rules.Cumulative(c0.t_total, c0.t_pos, c0.cum)
    freq_s, cum_s = [], []
    for d, a, v in rows:
        freq_s.append(rules.accumulate(cs, d, a, v))
        cum_s.append(cs.cum)
    cb = rules.Cumulative(c0.t_total, c0.t_pos, c0.cum)
    d, a, v = (np.array([r[i] for r in rows]) for i in range(3))
    freq_b = np.empty(len(rows))
    cum_b = rules.accumulate_batch(cb, d, a, v.astype(bool), freq_b, prefix_chunks)
    contract("accumulate").check(freq_b, freq_s)
    contract("accumulate").check(cum_b, cum_s)
    assert (cb.t_total, cb.t_pos) == pytest.approx((cs.t_total, cs.t_pos), rel=1e-12)


@SETTINGS
@given(rows=st.lists(st.tuples(st.one_of(st.floats(-3, 3), st.just(math.nan)),
                               st.one_of(st.floats(0, 50), st.just(math.nan), st.just(math.inf))),
                     min_size=1, max_size=40))
def test_normalised_alpha_batch_equals_scalar(rows):
    a, sp = (np.array([r[i] for r in rows]) for i in range(2))
    want = np.array([rules.normalised_alpha(x, y, 0.5) for x, y in rows])
    got, bad = rules.normalised_alpha_batch(a, sp, 0.5)
    contract("normalised_alpha").check(got, want)
    assert bad == int((~np.isfinite(sp)).sum())


def thresholds(mode, limit=True, hold=0.1, clear=0.3):
    return alarm.AlarmThresholds(log_floor=0.0, log_limit=math.log(20.0) if limit else math.inf,
                                 alpha_threshold=0.1, p_max=0.5, mode=mode, hold_s=hold,
                                 clear_s=clear, log_warn=math.log(0.3), warn_sigma=2.0)


@SETTINGS
@given(rows=st.lists(st.tuples(st.floats(-2.0, 4.0), st.booleans(),
                               st.one_of(st.floats(-1, 1), st.just(math.nan)),
                               st.one_of(st.floats(0, 0.5), st.just(math.nan)),
                               st.one_of(st.floats(0, 1), st.just(math.nan)), st.booleans()),
                     min_size=1, max_size=60),
       mode=st.sampled_from(list(GrowthCondition)), limit=st.booleans())
def test_alarm_conditions_batch_equal_scalar_with_their_priority(rows, mode, limit):
    th = thresholds(mode, limit)
    want = [alarm.conditions(*r[:5], r[5], th) for r in rows]
    lv, v, a, se, p, q = (np.array([r[i] for r in rows]) for i in range(6))
    code, clear_ok, warn = alarm.conditions_batch(lv, v.astype(bool), a, se, p, q.astype(bool),
                                                  th)
    for got, k in ((code, 0), (clear_ok, 1), (warn, 2)):
        contract("conditions").check(got, [float(w[k]) for w in want])
    # a cause and clearing exclude each other: what machine_batch relies on
    assert not (clear_ok & (code > 0)).any()


@SETTINGS
@given(codes=st.lists(st.sampled_from([0, 0, 1, 2, 3]), min_size=1, max_size=150),
       clears=st.lists(st.booleans(), min_size=150, max_size=150),
       dt=st.lists(st.floats(0.001, 0.2), min_size=150, max_size=150),
       cut=st.integers(0, 150), hold=st.sampled_from([0.0, 0.05, 0.3]),
       clear=st.sampled_from([0.0, 0.1, 0.6]))
def test_alarm_machine_batch_equals_scalar_across_a_cut(codes, clears, dt, cut, hold, clear):
    """The state machine over runs equals the per-sample one, also when the batch is cut.

    The clear condition is drawn apart from the raise condition (it only excludes a
    cause), the hysteresis the alarm has.
    """
    t = np.cumsum(dt[:len(codes)])
    code = np.array(codes, dtype=np.int8)
    clear_ok = np.array(clears[:len(codes)]) & (code == 0)
    al = alarm.AlarmState()
    ev_s, state_s = [], []
    for ti, ci, ok in zip(t.tolist(), codes, clear_ok.tolist()):
        e = alarm.machine_step(al, Cause(ci), ok, ti, hold, clear)
        if e is not None:
            ev_s.append(e)
        state_s.append(al.raised)
    alb = alarm.AlarmState()
    ev_b: list = []
    parts = [alarm.machine_batch(alb, t[a:b], code[a:b], clear_ok[a:b], hold, clear, ev_b)
             for a, b in ((0, cut), (cut, len(t))) if b > a]
    contract("machine_step").check(np.concatenate(parts), state_s)
    assert ev_b == ev_s
    assert alb == al


@SETTINGS
@given(raised=st.booleans(), cond=st.sampled_from([None, 0.5, 2.0]),
       clear_since=st.sampled_from([None, 0.5]), cause=st.sampled_from(list(Cause)),
       clear_ok=st.booleans(), t=st.floats(0.0, 10.0), hold=st.sampled_from([0.0, 0.3]),
       clear=st.sampled_from([0.0, 0.6]))
def test_the_step_skips_only_calls_that_change_nothing(raised, cond, clear_since, cause,
                                                       clear_ok, t, hold, clear):
    """The streaming step calls machine_step only when the machine is raised, has a run
    of its condition, or gets a cause: every call it skips returns nothing and leaves
    the machine as it was (and a machine not raised never holds a clear run)."""
    al = alarm.AlarmState(raised=raised, cond_since=None if raised else cond,
                          clear_since=clear_since if raised else None)
    skipped = not (cause or al.raised or al.cond_since is not None)
    before = dataclasses.replace(al)
    ev = alarm.machine_step(al, cause, clear_ok, t, hold, clear)
    if skipped:
        assert ev is None and al == before


def test_a_row_with_a_cause_and_clear_allowed_never_clears_nor_loops():
    """The machines' rule: clearing forbids a cause. A caller's masks that break it (a
    sample both raising and clearing) keep the machine raised, on both paths, in bounded
    work (it raised and cleared for ever on one row)."""
    from falm_monitor.estimator.alarm import AlarmState, machine_batch, machine_step
    from falm_monitor.estimator.records import Cause

    t = np.arange(10.0)
    code = np.array([1, 1, 1, 1, 0, 0, 1, 1, 0, 0], dtype=np.int8)
    both = np.ones(10, dtype=bool)  # clear allowed on every row, causes included
    events: list = []
    state = machine_batch(AlarmState(), t, code, both, 1.0, 1.0, events)
    al, step_events, step_state = AlarmState(), [], []
    for ti, c, ok in zip(t.tolist(), code.tolist(), both.tolist()):
        ev = machine_step(al, Cause(int(c)), ok, ti, 1.0, 1.0)
        step_events += [ev] if ev is not None else []
        step_state.append(al.raised)
    assert len(events) <= len(t) and events == step_events
    np.testing.assert_array_equal(state, step_state)
