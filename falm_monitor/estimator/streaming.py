"""The streaming step: one sample in, its indicators out, O(1) work (theory.md s.4).

:func:`step` updates an :class:`~.state.EstimatorState` with one sample by the
rules of :mod:`.rules`; :class:`~.transient.TransientEstimator` holds a state and
its :class:`~.state.Params` and is what the pipeline and the node use.

Running sums: shifted to the origin ``(t0, l0)`` and updated in O(1) per sample;
recomputed afresh from the window (centred values, one pass) every
``max(2 n, 256)`` updates, so they cannot drift: amortised O(1), and rare enough
to stay out of the p99 latency. A spike's increment leaving the window would take
the digits of the increment sum with it, so that event recomputes at once (each
spike can cause it once).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .alarm import (
    ALARM_KINDS,
    WARNING_KINDS,
    conditions,
    level_of,
    machine_step,
    warning_evidence,
)
from .noise import slope_se_step
from .records import Cause, Indicators
from .rules import (
    BACKWARDS,
    DUPLICATE,
    GAP,
    LATE,
    NEXT,
    accumulate,
    indicators,
    is_valid,
    normalised_alpha,
    step_kind,
)
from .state import EstimatorState, Params, thresholds
from .sums import CANCEL, RECOMPUTE_MIN, recompute

_NONE, _SIGNIFICANT = Cause.NONE, Cause.SIGNIFICANT
_INF, _NINF, _NAN = math.inf, -math.inf, math.nan  # one global load each per sample
_new = tuple.__new__  # a record from the values in the table's order, with no Python frame

def _stamp(t) -> float | None:
    try:
        t = float(t)
    except (TypeError, ValueError, OverflowError):
        return None
    return t if math.isfinite(t) else None


def step(s: EstimatorState, k: Params, t: float, dx: Sequence[float],
         speed: float | None = None) -> Indicators | None:
    """Take one sample into ``s``; return its indicators, or None if it was rejected.

    Never raises on data: a stamp or an element that is not a finite real number,
    a wrong length or a duplicate stamp is counted in ``s.counters`` and rejected.

    One function on purpose (about 170 lines with this docstring): it is the node's
    per-message hot path, and each helper call costs a Python frame per sample (measured: a
    5-argument call is about 4 % of an update, and the window slide it once
    called is now inline for that reason). The rules it applies are each
    stated in :mod:`.rules`, :mod:`.noise` and :mod:`.alarm` and called from
    here; what stays inline is their sequencing and the running sums, kept in
    locals and stored once.
    """
    cnt = s.counters
    cnt.received += 1
    try:
        t = float(t)
    except (TypeError, ValueError, OverflowError):  # not a real number, or beyond float
        t = math.nan
    if not _NINF < t < _INF:
        cnt.nonfinite_t += 1
        return None
    if type(dx) is np.ndarray:  # Python floats: faster here, and no numpy warnings
        dx = dx.tolist()
    try:
        n = len(dx)
    except TypeError:
        cnt.bad_length += 1
        return None
    if n != s.dim and (s.dim is not None or n == 0):
        cnt.bad_length += 1
        return None
    lv = k.log_norm(dx)
    if lv is None:
        cnt.nonfinite_dx += 1
        return None
    if s.phase_pending:  # a guidance phase change: it starts at this sample
        s.phase_pending = False
        s.new_phase(t, k.settle_s)
    t_prev = s.t_prev
    d = None if t_prev is None else t - t_prev
    kind = step_kind(d, k.min_dt, k.max_gap, k.late)
    if kind is DUPLICATE:
        cnt.duplicate_t += 1
        return None
    if kind is LATE:
        cnt.late_t += 1
        return None
    if s.dim is None:
        s.dim = n
    cnt.accepted += 1
    if kind is BACKWARDS:
        cnt.time_backwards += 1
    elif kind is GAP:
        cnt.gap += 1
    if lv < k.log_eps:
        lv = k.log_eps
        cnt.floored += 1

    if kind is NEXT:
        y_inc = lv - s.l_prev
        r_inc = y_inc - s.c * d
        q = r_inc * r_inc / d
        sq = s.sq + q
        alpha_inst = y_inc / d
    else:  # a window starts here
        s.clear_window()
        s.t0, s.l0, s.t_r = t, lv, t
        q = sq = 0.0
        alpha_inst = _NAN
    # the window and its sums (in locals, stored once): append this sample, drop
    # those older than t - window_s
    win = s.win
    win.append((t, lv, q, s.a_last, s.v_last))
    t0, l0 = s.t0, s.l0
    x = t - t0
    y = lv - l0
    sx = s.sx + x
    sy = s.sy + y
    sxx = s.sxx + x * x
    sxy = s.sxy + x * y
    syy = s.syy + y * y
    cut = t - k.window_s
    lost = False
    if win[0][0] < cut:
        q_out = 0.0
        while win[0][0] < cut:
            e = win.popleft()
            xo = e[0] - t0
            yo = e[1] - l0
            sx -= xo
            sy -= yo
            sxx -= xo * xo
            sxy -= xo * yo
            syy -= yo * yo
            qo = win[0][2]
            sq -= qo
            if qo > q_out:
                q_out = qo
        # an outgoing increment that dwarfed the sum that remains (a spike left)
        # took the sum's digits with it: recompute
        lost = q_out > CANCEL * sq
    s.sx, s.sy, s.sxx, s.sxy, s.syy, s.sq = sx, sy, sxx, sxy, syy, sq
    s.t_prev = t
    s.l_prev = lv
    n = len(win)
    s.since += 1
    if lost or (s.since >= 2 * n and s.since >= RECOMPUTE_MIN):
        recompute(s)
        sx, sy, sxx, sxy, syy, sq = s.sx, s.sy, s.sxx, s.sxy, s.syy, s.sq

    if n >= 3:
        t_old, l_old = win[0][0], win[0][1]
        span = t - t_old
        s_r = (lv - l_old) - s.c * span
        bnum = sq - s_r * s_r / span
    else:
        bnum = span = _NAN
    dxx = sxx - sx * sx / n
    alpha, s2, beta, j_risk, p_bound = indicators(
        n, sxy - sx * sy / n, dxx, syy - sy * sy / n, bnum, span,
        k.alpha_res, k.beta_min, k.half_h)
    valid = is_valid(n, t - s.t_r, j_risk, alpha_inst, k.min_samples, k.window_s)
    if valid is not True:
        if valid is False:
            cnt.nonfinite_indicator += 1
        valid = False
    old = win[0]  # its entry carries the slope of the window just before this one
    alpha_se, v, s.pool = slope_se_step(n, s2, dxx, beta, alpha, valid, old[3], old[4], t,
                                        span, s.pool, k.noise)
    s.a_last = alpha if valid else _NAN
    s.v_last = v
    freq = accumulate(s.cum, d, alpha, valid)

    alpha_norm = _NAN
    if speed is not None:
        sp = _stamp(speed)  # the same test: a finite real number
        if sp is None:
            cnt.nonfinite_speed += 1
        else:
            alpha_norm = normalised_alpha(alpha, sp, k.v_min)

    th = thresholds(s, k)
    cause, clear_ok, warn = conditions(lv, valid, alpha, alpha_se, p_bound, t < s.quiet_until,
                                       th)
    # a machine at rest (not raised, no run of its condition) given no cause stays at
    # rest and says nothing (machine_step's first branches): the call is skipped then,
    # which is most samples (test_rules checks the shortcut against the call)
    al = s.alarm
    if cause or al.raised or al.cond_since is not None:
        ev = machine_step(al, cause, clear_ok, t, th.hold_s, th.clear_s, ALARM_KINDS)
        if ev is not None:
            s.events.append(ev)
    wm = s.warning
    if warn or wm.raised or wm.cond_since is not None:
        # raised by the slope test, held while its evidence lasts (alarm.warning_evidence)
        ev = machine_step(wm, _SIGNIFICANT if warn else _NONE,
                          not warning_evidence(lv, valid, alpha, alpha_se, th), t, th.hold_s,
                          th.warn_clear_s, WARNING_KINDS)
        if ev is not None:
            s.events.append(ev)
    raised = al.raised
    # the table's order (records.INDICATORS): a test checks the record's length
    return _new(Indicators, (t, lv, alpha_inst, alpha, alpha_se, alpha_norm, beta, j_risk,
                             p_bound, freq, s.cum.cum, level_of(raised, wm.raised), raised,
                             valid))
