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
and, in :mod:`.alarm`, the alarm's conditions and its state machines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


# -- 1. acceptance and reset ---------------------------------------------------------------
class Step(IntEnum):
    """How a sample's stamp relates to the previous *accepted* stamp."""

    NEXT = 0  # accepted, continues the window
    FIRST = 1  # accepted, the first sample ever: starts a window
    BACKWARDS = 2  # accepted, stamp went back further than late_s (bag loop, sim reset):
    #                resets the window
    GAP = 3  # accepted, pause longer than max_gap_s: resets the window
    DUPLICATE = 4  # rejected: closer than min_dt_s after the previous accepted stamp
    LATE = 5  # rejected: at most late_s before the previous accepted stamp (out of order)


# Members as module constants: an Enum attribute lookup costs about 100 ns on
# CPython 3.11, more than the rest of a rule, and the streaming step is per message.
NEXT, FIRST, BACKWARDS, GAP, DUPLICATE, LATE = (Step.NEXT, Step.FIRST, Step.BACKWARDS, Step.GAP,
                                                Step.DUPLICATE, Step.LATE)


def step_kind(d: float | None, min_dt: float, max_gap: float, late: float = 0.0) -> Step:
    """Classify a stamp ``d`` seconds after the previous accepted one (None: none yet).

    A stamp at most ``late`` (``late_tolerance_s``) before the previous accepted
    one is one message out of order: rejected as LATE, the window goes on. Only
    a step back further than that is a clock reset (BACKWARDS: a bag loop, a
    simulator reset), so one late message never empties the window; the price
    of the rule is bounded, at most ``late`` seconds of samples after a real
    reset that small. Then duplicates (``0 <= d < min_dt``), then gaps
    (``d > max_gap``). Both rejections compare with the previous *accepted*
    stamp, so in a run of close stamps every ``min_dt`` one is kept.
    """
    if d is None:
        return FIRST
    if d < 0.0:
        return LATE if d >= -late else BACKWARDS
    if d < min_dt:
        return DUPLICATE
    if d > max_gap:
        return GAP
    return NEXT


def accepted_stamps(t: np.ndarray, t_prev: float | None, min_dt: float, late: float = 0.0
                    ) -> tuple[np.ndarray | None, int]:
    """Batch form of the late and duplicate rules of :func:`step_kind` over finite stamps ``t``.

    Returns the mask of the stamps that are kept (None when all are) and the
    number of LATE ones among the rejected (the rest are duplicates). A row
    after a kept row is compared with that row, so where the step from the row
    before is at least ``min_dt`` the row is kept without a look; only rows with
    a smaller step (backwards included) and the rows right after a rejected one
    (whose previous accepted stamp is further back) are visited, in order.
    """
    n = len(t)
    if n == 0:
        return None, 0
    d = np.empty(n)
    np.subtract(t[1:], t[:-1], out=d[1:])
    d[0] = t[0] - t_prev if t_prev is not None else math.inf
    if not d.min() < min_dt:
        return None, 0
    close = np.flatnonzero(d < min_dt).tolist()
    tl = t.tolist()
    keep = bytearray(b"\x01") * n
    n_late = 0
    last = t_prev  # the previous accepted stamp
    c, i = 0, close[0]
    while True:
        if i > 0 and keep[i - 1]:
            last = tl[i - 1]
        step = tl[i] - last if last is not None else math.inf
        if -late <= step < min_dt:
            keep[i] = 0
            n_late += step < 0.0
            nxt = i + 1  # its successor compares with `last`, not with this row
        else:
            nxt = -1
        while c < len(close) and close[c] <= i:
            c += 1
        if nxt < 0 or (c < len(close) and close[c] == nxt):
            if c == len(close):
                break
            nxt = close[c]
        if nxt >= n:
            break
        i = nxt
    return np.frombuffer(bytes(keep), dtype=bool), n_late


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
def indicators(n: int, dxy: float, dxx: float, dyy: float, bnum: float, span: float,
               resolution: float, beta_min: float, half_h: float
               ) -> tuple[float, float, float, float, float]:
    """Return ``(alpha, s2, beta, J_risk, p_bound)`` from centred window sums.

    * ``alpha``: least-squares slope of ``l`` on ``t``, ``dxy / dxx`` with ``dxx =
      sum (x - mean)^2`` and ``dxy = sum (x - mean)(y - mean)`` over the window's
      ``n`` samples; the observable counterpart of ``eq:alpha``
      (``eq:mean_Y_new``). NaN for fewer than 2 samples; a slope below
      ``resolution`` in magnitude reads as 0 (rounding of a constant log norm).
    * ``s2``: the residual variance about that line, ``(dyy - dxy^2 / dxx) / (n -
      2)`` (``dyy = sum (y - mean)^2``; 0 when rounding makes it negative), from
      which :func:`.noise.slope_se_step` makes alpha's standard error. NaN for fewer
      than 3 samples or no spread in time.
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
        return alpha, math.nan, math.nan, math.nan, math.nan
    beta = (bnum if not bnum < 0.0 else 0.0) / (n - 2)  # NaN stays NaN
    s2 = math.nan
    if dxx > 0.0:
        res = dyy - dxy * dxy / dxx
        s2 = (res if not res < 0.0 else 0.0) / (n - 2)  # NaN stays NaN
    if beta != beta or alpha != alpha:
        return alpha, s2, beta, math.nan, math.nan
    bf = beta if beta > beta_min else beta_min
    if bf > 0.0:
        j = alpha * alpha / bf
    else:
        j = math.inf if alpha != 0.0 else math.nan
    if alpha >= 0.0:
        return alpha, s2, beta, j, 1.0
    return alpha, s2, beta, j, math.exp(-j * half_h) if half_h > 0.0 else 1.0


def indicators_batch(n: np.ndarray, dxy: np.ndarray, dxx: np.ndarray, dyy: np.ndarray,
                     bnum: np.ndarray, span: np.ndarray, resolution: float, beta_min: float,
                     half_h: float, out: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Batch form of :func:`indicators` (into the five arrays of ``out``; bnum overwritten)."""
    alpha = slope_batch(n, dxy, dxx, resolution, out[0])
    beta = diffusion_batch(n, bnum, out[2])
    s2 = out[1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        np.multiply(dxy, dxy, out=s2)
        s2 /= dxx
        np.subtract(dyy, s2, out=s2)
        np.maximum(s2, 0.0, out=s2)  # NaN stays NaN
        s2 /= n - 2.0
    bad = (n < 3) | ~(dxx > 0.0)
    if bad.any():
        s2[bad] = np.nan
    j, p = risk_batch(alpha, beta, beta_min, half_h, out[3], out[4])
    return alpha, s2, beta, j, p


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
