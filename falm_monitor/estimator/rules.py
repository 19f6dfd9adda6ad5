"""The estimator's rules, each stated once, in scalar and batch form side by side.

The streaming step (:mod:`.streaming`) calls the scalar form of each rule on one
sample; the batch path (:mod:`.batch`) calls the batch form on arrays. Where a
rule needs a sequential scan (acceptance of close stamps, the alarm's run
timers) the batch form is the same rule evaluated with a loop over the rare rows
only. Every pair has a property test (``test/test_rules.py``) that applies the
scalar form row by row and compares.

Rules (theory.md section 4; the paper's labels in each docstring):

1. acceptance and reset of a sample's stamp: :func:`step_kind`;
2. the indicator formulas from the window sums: :func:`indicators`;
3. validity: :func:`is_valid`;
4. running totals: :func:`accumulate`;
5. the velocity-normalised alpha: :func:`normalised_alpha`;
6. the alarm condition and its cause: :func:`alarm_cause`;
7. the alarm state machine: :func:`alarm_step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from ..interfaces import GrowthCondition
from .records import AlarmEvent, Cause, Transition


# -- 1. acceptance and reset ---------------------------------------------------------------
class Step(IntEnum):
    """How a sample's stamp relates to the previous *accepted* stamp."""

    NEXT = 0  # accepted, continues the window
    FIRST = 1  # accepted, the first sample ever: starts a window
    BACKWARDS = 2  # accepted, stamp went back (bag loop, sim reset): resets the window
    GAP = 3  # accepted, pause longer than max_gap_s: resets the window
    DUPLICATE = 4  # rejected: closer than min_dt_s after the previous accepted stamp


# Members as module constants: an Enum attribute lookup costs about 100 ns on
# CPython 3.11, more than the rest of a rule, and the streaming step is per message.
NEXT, FIRST, BACKWARDS, GAP, DUPLICATE = (Step.NEXT, Step.FIRST, Step.BACKWARDS, Step.GAP,
                                          Step.DUPLICATE)
_NONE, _AMPLITUDE, _GROWTH, _RISK = Cause.NONE, Cause.AMPLITUDE, Cause.GROWTH, Cause.RISK
_ALPHA, _P_BOUND = GrowthCondition.ALPHA, GrowthCondition.P_BOUND
_OR, _AND = GrowthCondition.ALPHA_OR_P_BOUND, GrowthCondition.ALPHA_AND_P_BOUND
_RAISED, _CLEARED = Transition.RAISED, Transition.CLEARED


def step_kind(d: float | None, min_dt: float, max_gap: float) -> Step:
    """Classify a stamp ``d`` seconds after the previous accepted one (None: none yet).

    Backwards first, then duplicates (``0 <= d < min_dt``), then gaps
    (``d > max_gap``). A duplicate is compared with the previous *accepted*
    stamp, so in a run of close stamps every ``min_dt`` one is kept.
    """
    if d is None:
        return FIRST
    if d < 0.0:
        return BACKWARDS
    if d < min_dt:
        return DUPLICATE
    if d > max_gap:
        return GAP
    return NEXT


def accepted_stamps(t: np.ndarray, t_prev: float | None, min_dt: float) -> np.ndarray | None:
    """Batch form of the duplicate rule of :func:`step_kind` over finite stamps ``t``.

    Returns the mask of the stamps that are kept, or None when all are. A stamp
    whose step from the row before is at least ``min_dt`` is always kept: the
    previous accepted stamp is that row or, when that row was a duplicate, one
    at most ``min_dt`` before it and not after it. Only the other rows (steps
    below ``min_dt``, backwards included) need the previous accepted stamp, so
    only they are visited, in order.
    """
    n = len(t)
    if n == 0:
        return None
    d = np.empty(n)
    np.subtract(t[1:], t[:-1], out=d[1:])
    d[0] = t[0] - t_prev if t_prev is not None else math.inf
    if not d.min() < min_dt:
        return None
    close = np.flatnonzero(d < min_dt).tolist()
    tl = t.tolist()
    keep = bytearray(b"\x01") * n
    last = t_prev  # the previous accepted stamp, while a run of close rows lasts
    for i in close:
        if i > 0 and keep[i - 1]:
            last = tl[i - 1]
        step = tl[i] - last if last is not None else math.inf
        if 0.0 <= step < min_dt:
            keep[i] = 0
    return np.frombuffer(bytes(keep), dtype=bool)


def resets(d: np.ndarray, max_gap: float) -> tuple[np.ndarray, int, int]:
    """Batch form of the reset rule of :func:`step_kind` on accepted steps ``d``.

    ``d[0]`` is NaN for the first sample ever. Returns the rows that start a
    window, and the numbers of BACKWARDS and GAP steps among them.
    """
    if len(d) and d[0] != d[0]:  # first ever: starts a window, not counted
        rows = np.flatnonzero(~((d >= 0.0) & (d <= max_gap)))
        inner = d[rows[1:]]
    else:
        rows = np.flatnonzero((d < 0.0) | (d > max_gap))
        inner = d[rows]
    return rows, int((inner < 0.0).sum()), int((inner > max_gap).sum())


# -- 2. indicators from the window ---------------------------------------------------------
def indicators(n: int, dxy: float, dxx: float, bnum: float, resolution: float,
               beta_min: float, half_h: float) -> tuple[float, float, float, float]:
    """Return ``(alpha, beta, J_risk, p_bound)`` from centred window sums (the formulas).

    * ``alpha``: least-squares slope of ``l`` on ``t``, ``dxy / dxx`` with ``dxx =
      sum (x - mean)^2`` and ``dxy = sum (x - mean)(y - mean)`` over the window's
      ``n`` samples; the observable counterpart of ``eq:alpha``
      (``eq:mean_Y_new``). NaN for fewer than 2 samples; a slope below
      ``resolution`` in magnitude reads as 0 (rounding of a constant log norm).
    * ``beta``: ``b`` of ``Var(Y_i) = b dt_i`` over the window's increments
      (``eq:var_Y_new``): ``bnum = sum (Y_i - a dt_i)^2 / dt_i`` with ``a`` the
      window's mean rate, divided by ``m - 1 = n - 2`` for the ``m`` increments
      (unbiased for a Brownian log norm with drift); 0 when rounding makes it
      negative; NaN for fewer than 3 samples.
    * ``J_risk = alpha^2 / max(beta, beta_min)`` (``eq:risk_metric``); with a
      zero denominator its limit (inf, or NaN for alpha = 0).
    * ``p_bound = exp(-J_risk H / 2)`` with ``half_h = H / 2`` for ``alpha < 0``
      (``eq:final_probability_bound``), 1 for ``alpha >= 0``: the sign rule of
      theory.md section 3 (at alpha = 0 the bound is exp(0) = 1 anyway).

    NaN in, NaN out. The batch form is :func:`indicators_batch`; the analytic
    :func:`falm_monitor.measure.risk_index` and
    :func:`~falm_monitor.measure.chernoff_bound` are its :func:`risk_batch` with
    ``beta_min = 0``.
    """
    if n < 2 or not dxx > 0.0:
        alpha = math.nan
    else:
        alpha = dxy / dxx
        if -resolution < alpha < resolution:
            alpha = 0.0
    if n < 3:
        return alpha, math.nan, math.nan, math.nan
    beta = (bnum if not bnum < 0.0 else 0.0) / (n - 2)  # NaN stays NaN
    if beta != beta or alpha != alpha:
        return alpha, beta, math.nan, math.nan
    bf = beta if beta > beta_min else beta_min
    if bf > 0.0:
        j = alpha * alpha / bf
    else:
        j = math.inf if alpha != 0.0 else math.nan
    if alpha >= 0.0:
        return alpha, beta, j, 1.0
    return alpha, beta, j, math.exp(-j * half_h) if half_h > 0.0 else 1.0


def indicators_batch(n: np.ndarray, dxy: np.ndarray, dxx: np.ndarray, bnum: np.ndarray,
                     resolution: float, beta_min: float, half_h: float,
                     out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batch form of :func:`indicators` (into the four arrays of ``out``; bnum overwritten)."""
    alpha = slope_batch(n, dxy, dxx, resolution, out[0])
    beta = diffusion_batch(n, bnum, out[1])
    j, p = risk_batch(alpha, beta, beta_min, half_h, out[2], out[3])
    return alpha, beta, j, p


def slope_batch(n: np.ndarray, dxy: np.ndarray, dxx: np.ndarray, resolution: float,
                out: np.ndarray) -> np.ndarray:
    """Alpha of :func:`indicators` over arrays (into ``out``)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.divide(dxy, dxx, out=out)
    if int(n.min(initial=2)) < 2 or not dxx.min(initial=1.0) > 0.0:
        out[(n < 2) | ~(dxx > 0.0)] = np.nan
    tiny = np.abs(out) < resolution
    if tiny.any():
        out[tiny] = 0.0
    return out


def diffusion_batch(n: np.ndarray, bnum: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Beta of :func:`indicators` over arrays (into ``out``; ``bnum`` is overwritten)."""
    np.maximum(bnum, 0.0, out=bnum)
    nf = n - 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(bnum, nf, out=out)
    if int(n.min(initial=3)) < 3:
        out[n < 3] = np.nan
    return out


def risk_batch(alpha: np.ndarray, beta: np.ndarray, beta_min: float,
               half_h: float | np.ndarray, j_out: np.ndarray, p_out: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """J_risk and p_bound of :func:`indicators` over arrays (into ``j_out``, ``p_out``).

    ``half_h`` may be an array broadcasting against ``alpha`` (the analytic
    :func:`falm_monitor.measure.chernoff_bound` takes several horizons).
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.maximum(beta, beta_min, out=j_out)  # NaN stays NaN
        zero = j_out == 0.0
        np.divide(alpha * alpha, j_out, out=j_out)
        if zero.any():  # only where beta_min = 0 (the analytic functions)
            j_out[zero] = np.where(alpha[zero] != 0.0, np.inf, np.nan)
        if np.ndim(half_h) == 0 and half_h > 0.0:
            np.multiply(j_out, -half_h, out=p_out)
        else:
            p_out[...] = np.where(half_h > 0.0, j_out * -np.asarray(half_h), 0.0)
        np.exp(p_out, out=p_out)
        p_out[alpha >= 0.0] = 1.0
        bad = np.isnan(alpha) | np.isnan(beta)
        if bad.any():
            j_out[bad] = np.nan
            p_out[bad] = np.nan
    return j_out, p_out


# -- 3. validity --------------------------------------------------------------------------
def is_valid(n: int, elapsed: float, j_risk: float, alpha_inst: float, min_samples: int,
             window_s: float) -> bool | None:
    """Whether a sample's indicators are valid: the window is filled and they are finite.

    Filled: at least ``max(min_samples, 3)`` samples and ``window_s`` elapsed
    since the first stamp after the last reset (``elapsed``). Returns True
    (valid), False (filled, but an indicator overflowed: counted
    ``nonfinite_indicator``) or None (the window is still filling).
    """
    if n < min_samples or n < 3 or not elapsed >= window_s:
        return None
    return math.isfinite(j_risk) and math.isfinite(alpha_inst)


def is_valid_batch(n: np.ndarray, elapsed: np.ndarray, j_risk: np.ndarray,
                   alpha_inst: np.ndarray, min_samples: int, window_s: float
                   ) -> tuple[np.ndarray, int]:
    """Batch form of :func:`is_valid`; also the number of filled rows not finite."""
    filled = elapsed >= window_s
    if int(n.min(initial=3)) < max(min_samples, 3):
        filled &= n >= max(min_samples, 3)
    if math.isfinite(np.add.reduce(j_risk)) and math.isfinite(np.add.reduce(alpha_inst)):
        return filled, 0
    valid = filled & np.isfinite(j_risk) & np.isfinite(alpha_inst)
    return valid, int(filled.sum() - valid.sum())


# -- 4. running totals ----------------------------------------------------------------------
@dataclass(slots=True)
class Cumulative:
    """Valid time, valid time with alpha > 0, and the integral of max(alpha, 0)."""

    t_total: float = 0.0
    t_pos: float = 0.0
    cum: float = 0.0


def accumulate(c: Cumulative, d: float, alpha: float, valid: bool) -> float:
    """Add a valid sample's step ``d``; return the instability frequency so far.

    Frequency: the fraction of valid time with ``alpha > 0`` (0 before any);
    cumulative instability: ``sum max(alpha, 0) d`` over valid steps.
    """
    if valid:
        c.t_total += d
        if alpha > 0.0:
            c.t_pos += d
            c.cum += alpha * d
    return c.t_pos / c.t_total if c.t_total > 0.0 else 0.0


def accumulate_batch(c: Cumulative, d: np.ndarray, alpha: np.ndarray, valid: np.ndarray,
                     freq_out: np.ndarray, prefix) -> np.ndarray:
    """Batch form of :func:`accumulate`: frequency into ``freq_out``; returns the integral.

    ``d`` of invalid rows is ignored; ``prefix(a, width)`` is the in-place prefix
    sum of the batch (blocked, rounding of the streaming path's order).
    """
    M = len(d)
    Mp = -(-M // 8) * 8
    acc = np.zeros((3, Mp))
    dv = np.multiply(d, valid, out=acc[0, :M], where=valid)
    np.multiply(dv, alpha > 0.0, out=acc[1, :M])
    np.fmax(alpha, 0.0, out=acc[2, :M])  # fmax: NaN alpha counts 0
    acc[2, :M] *= dv
    acc[:, 0] += (c.t_total, c.t_pos, c.cum)
    prefix(acc, Mp)
    t_total, t_pos, cum = acc[:, :M]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(t_pos, t_total, out=freq_out)
    freq_out[:int(np.searchsorted(t_total, 0.0, side="right"))] = 0.0  # no valid time yet
    if M:
        c.t_total, c.t_pos, c.cum = float(t_total[-1]), float(t_pos[-1]), float(cum[-1])
    return cum


# -- 5. velocity-normalised alpha ----------------------------------------------------------
def normalised_alpha(alpha: float, speed: float, v_min: float) -> float:
    """``alpha / max(speed, v_min)`` (per metre travelled); NaN for a non-finite speed."""
    if not math.isfinite(speed):
        return math.nan
    return alpha / (speed if speed > v_min else v_min)


def normalised_alpha_batch(alpha: np.ndarray, speed: np.ndarray, v_min: float
                           ) -> tuple[np.ndarray, int]:
    """Batch form of :func:`normalised_alpha`; also the number of non-finite speeds."""
    out = np.full(len(alpha), np.nan)
    fin = np.isfinite(speed)
    with np.errstate(invalid="ignore"):
        np.divide(alpha, np.maximum(speed, v_min), out=out, where=fin)
    return out, len(alpha) - int(fin.sum())


# -- 6. the alarm condition -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class AlarmThresholds:
    """What the alarm condition compares with (from the estimator's configuration)."""

    log_floor: float  # ln amplitude_floor (-inf: no floor)
    log_limit: float  # ln amplitude_limit (inf: disabled)
    alpha_threshold: float
    p_max: float
    mode: GrowthCondition
    hold_s: float
    clear_s: float


def alarm_cause(lv: float, valid: bool, alpha: float, p_bound: float,
                th: AlarmThresholds) -> Cause:
    """Return the cause of the alarm condition on one sample (NONE: no condition).

    AMPLITUDE when ``ln||dX|| > ln amplitude_limit``; otherwise, for a valid
    sample above the amplitude floor, the growth test of ``growth_condition``:
    GROWTH for ``alpha > alpha_threshold`` (with ``p_bound > p_max`` too in
    ALPHA_AND_P_BOUND), RISK for ``p_bound > p_max`` (P_BOUND, or
    ALPHA_OR_P_BOUND when alpha is not above its threshold).
    """
    if lv > th.log_limit:
        return _AMPLITUDE
    if not (valid and lv > th.log_floor):
        return _NONE
    mode = th.mode
    g = alpha > th.alpha_threshold
    if mode is _ALPHA:
        return _GROWTH if g else _NONE
    r = p_bound > th.p_max
    if mode is _AND:
        return _GROWTH if g and r else _NONE
    if mode is _OR and g:
        return _GROWTH
    return _RISK if r else _NONE


def alarm_cause_batch(lv: np.ndarray, valid: np.ndarray, alpha: np.ndarray,
                      p_bound: np.ndarray, th: AlarmThresholds) -> np.ndarray:
    """Batch form of :func:`alarm_cause`: the :class:`Cause` codes as int8."""
    gate = valid & (lv > th.log_floor)
    mode = th.mode
    none = np.zeros(len(lv), dtype=bool)
    g = alpha > th.alpha_threshold if mode is not GrowthCondition.P_BOUND else none
    r = p_bound > th.p_max if mode is not GrowthCondition.ALPHA else none
    growth = {GrowthCondition.ALPHA: g, GrowthCondition.P_BOUND: none,
              GrowthCondition.ALPHA_OR_P_BOUND: g,
              GrowthCondition.ALPHA_AND_P_BOUND: g & r}[mode]
    risky = r if mode in (GrowthCondition.P_BOUND, GrowthCondition.ALPHA_OR_P_BOUND) else none
    # priority written out: amplitude, then growth, then risk
    return np.select([lv > th.log_limit, gate & growth, gate & risky],
                     [np.int8(Cause.AMPLITUDE), np.int8(Cause.GROWTH), np.int8(Cause.RISK)],
                     np.int8(Cause.NONE)).astype(np.int8, copy=False)


# -- 7. the alarm state machine -------------------------------------------------------------
@dataclass(slots=True)
class AlarmState:
    """State of the alarm machine between samples."""

    raised: bool = False
    cause: Cause = Cause.NONE
    cond_since: float | None = None  # start of the current run of the condition
    clear_since: float | None = None  # start of the current run without it


def alarm_step(al: AlarmState, cause: Cause, t: float, hold_s: float, clear_s: float
               ) -> AlarmEvent | None:
    """Advance the alarm by one sample with condition ``cause`` at stamp ``t``.

    CLEAR -> RAISED when the condition has held on every sample for at least
    ``hold_s`` (a run's first sample counts from its own stamp); RAISED -> CLEAR
    when it has been absent on every sample for ``clear_s``. Returns the
    transition, if any.
    """
    if al.raised:
        if cause:
            al.clear_since = None
            return None
        if al.clear_since is None:
            al.clear_since = t
        if t - al.clear_since >= clear_s:
            al.raised = False
            al.clear_since = None
            return AlarmEvent(t, _CLEARED, al.cause.label)
        return None
    if not cause:
        al.cond_since = None
        return None
    if al.cond_since is None:
        al.cond_since = t
    if t - al.cond_since >= hold_s:
        al.raised = True
        al.cause = cause
        al.cond_since = None
        return AlarmEvent(t, _RAISED, cause.label)
    return None


def _first_qualifying(tc: np.ndarray, rs: np.ndarray, re: np.ndarray, start_t: np.ndarray,
                      thr: np.ndarray) -> np.ndarray:
    """First row of each run ``rs[k]..re[k]-1`` with ``t - start_t[k] >= thr[k]`` (-1: none).

    The float test is the streaming path's own; a search finds the candidate and
    the rows either side of it are checked with that test.
    """
    first = np.full(len(rs), -1, dtype=np.intp)
    if len(tc) < 2 or bool((tc[1:] > tc[:-1]).all()):
        with np.errstate(invalid="ignore"):
            i = np.searchsorted(tc, start_t + thr, side="left")
        i = np.maximum(np.minimum(i, re - 1), rs)
        ok = (tc[i] - start_t) >= thr
        prev_i = np.maximum(i - 1, rs)
        back = (prev_i < i) & ((tc[prev_i] - start_t) >= thr)
        i = np.where(back, prev_i, i)
        nxt = np.minimum(i + 1, re - 1)
        fwd = ~ok & (nxt > i) & ((tc[nxt] - start_t) >= thr)
        i = np.where(fwd, nxt, i)
        ok = ok | fwd | back
        first[ok] = i[ok]
        return first
    run_id = np.repeat(np.arange(len(rs)), re - rs)
    ok_idx = np.flatnonzero((tc - start_t[run_id]) >= thr[run_id])
    if len(ok_idx):
        rid = run_id[ok_idx]  # non-decreasing: a run's first row is where rid changes
        pos = np.flatnonzero(np.diff(rid, prepend=-1) != 0)
        first[rid[pos]] = ok_idx[pos]
    return first


def alarm_batch(al: AlarmState, tc: np.ndarray, code: np.ndarray, hold_s: float,
                clear_s: float, events: list[AlarmEvent]) -> np.ndarray:
    """Batch form of :func:`alarm_step` over rows with stamps ``tc`` and cause codes.

    Works on runs of the condition (or of its absence): a run raises (clears) at
    its first row ``hold_s`` (``clear_s``) after the run's start; runs that never
    get there change nothing, so only qualifying runs are visited. Appends the
    transitions to ``events``; returns the alarm state of each row and leaves
    ``al`` as :func:`alarm_step` would have.
    """
    M = len(tc)
    on = code > 0
    change = np.flatnonzero(on[1:] != on[:-1]) + 1
    rs = np.concatenate([[0], change])
    re = np.append(change, M)
    run_on = on[rs]
    start_t = tc[rs].copy()
    # a run continuing from before this batch started when the state says
    if run_on[0] and not al.raised and al.cond_since is not None:
        start_t[0] = al.cond_since
    if not run_on[0] and al.raised and al.clear_since is not None:
        start_t[0] = al.clear_since
    thr = np.where(run_on, hold_s, clear_s)
    first_ok = _first_qualifying(tc, rs, re, start_t, thr)
    # A qualifying run toggles the state iff its kind differs from the state, which
    # is the kind of the last toggling run: so the toggles are where the kinds of
    # the qualifying runs change (the state before counts as a kind).
    qual = np.flatnonzero(first_ok >= 0)
    kind = run_on[qual]
    before = np.empty(len(kind), dtype=bool)
    before[:1] = al.raised
    before[1:] = kind[:-1]
    toggles = qual[kind != before]
    state = np.empty(M, dtype=bool)
    raised, cause = al.raised, al.cause
    since = 0  # the state is `raised` from row `since` on, until the next toggle
    for ri in toggles.tolist():
        i = int(first_ok[ri])
        state[since:i] = raised
        since, raised = i, not raised
        if raised:
            cause = Cause(int(code[i]))
        events.append(AlarmEvent(float(tc[i]), Transition.RAISED if raised
                                 else Transition.CLEARED, cause.label))
    state[since:] = raised
    last = len(rs) - 1
    toggled_in_last = bool(len(toggles)) and int(toggles[-1]) == last
    # the streaming state after the last row: which run timer is pending
    al.raised, al.cause = raised, cause
    last_on = bool(run_on[last])
    lr_start = float(start_t[last])
    if raised:
        al.cond_since = None
        al.clear_since = None if (last_on or toggled_in_last) else lr_start
    else:
        al.clear_since = None
        al.cond_since = None if (not last_on or toggled_in_last) else lr_start
    return state
