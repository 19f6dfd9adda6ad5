"""The alarm: its conditions and its two state machines, scalar and batch side by side.

Levels (:class:`~.records.Level`; ``doc/alarm.md`` draws the state machine):

* **ALARM** (2), ``falm/alarm`` true. Raised when, for ``hold_s``, either
  ``||dX||`` exceeds the divergence limit (``amplitude_limit``, or
  ``divergence_factor`` times the amplitude floor: cause AMPLITUDE), or the
  growth test of ``growth_condition`` holds above the amplitude floor (GROWTH,
  RISK). Cleared only when, for ``clear_s``, the perturbation is back within the
  floor *and* not growing: a perturbation that stays large keeps the alarm on,
  however slowly it grows.
* **WARNING** (1): the early warning, below the floor too: ``||dX||`` above
  ``warning_floor`` and ``alpha`` more than ``warning_sigma`` standard errors
  of its own window slope above 0 (cause SIGNIFICANT), for ``hold_s``. It holds
  while the evidence lasts, as the alarm does: cleared only once, for
  ``clear_s`` but at least ``window_s`` (the evidence is a window's slope), there
  has been no evidence of growth above the warning floor (``alpha`` not a standard
  error above 0, or ``||dX||`` at or below ``warning_floor``: :func:`warning_evidence`),
  so a steady drift whose slope test flickers keeps one warning until the alarm.
* **NOMINAL** (0) otherwise.

After a guidance phase change (the monitor's phase input) the alarm's conditions
are silent for ``phase_settle_s``: a gain step or a re-targeting makes a
transient that is not instability, so it neither alarms nor warns (the early
warning's own slope test still runs once the restarted window is valid). A
divergence or growth that outlasts the settling period raises the alarm
``hold_s`` after the period ends (the condition counts from there). With
``phase_settle_divergence`` false the divergence limit is not silenced: a limit
calibrated on nominal flight (``falm calibrate``) lies above the gates' nominal
transients, and a gate that takes the error beyond it is the fault showing.

Each machine is :func:`machine_step` per sample (the node) and
:func:`machine_batch` over runs (the replay); ``test/test_rules.py`` checks the
pair, and :func:`conditions` against :func:`conditions_batch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..interfaces import GrowthCondition
from .records import AlarmEvent, Cause, Level, Transition

_NONE, _AMPLITUDE, _GROWTH, _RISK, _SIGNIFICANT = (Cause.NONE, Cause.AMPLITUDE, Cause.GROWTH,
                                                   Cause.RISK, Cause.SIGNIFICANT)
_ALPHA, _P_BOUND = GrowthCondition.ALPHA, GrowthCondition.P_BOUND
_OR, _AND = GrowthCondition.ALPHA_OR_P_BOUND, GrowthCondition.ALPHA_AND_P_BOUND
ALARM_KINDS = (Transition.RAISED, Transition.CLEARED)
WARNING_KINDS = (Transition.WARNING, Transition.WARNING_CLEARED)
_NOMINAL, _WARN, _ALARM = int(Level.NOMINAL), int(Level.WARNING), int(Level.ALARM)


@dataclass(frozen=True, slots=True)
class AlarmThresholds:
    """What the conditions compare with (from the estimator's configuration)."""

    log_floor: float  # ln amplitude_floor (-inf: no floor)
    log_limit: float  # ln of the divergence limit (inf: none)
    alpha_threshold: float
    p_max: float
    mode: GrowthCondition
    hold_s: float
    clear_s: float
    log_warn: float = math.inf  # ln warning_floor (inf: no warning)
    warn_sigma: float = 0.0
    warn_clear_s: float = 1.0  # the warning's clear time (EstimatorConfig.warning_clear_s)
    settle_limit: bool = True  # the settling silences divergence too (phase_settle_divergence)
    log_settle_limit: float = math.inf  # ...but for this limit of its own (phase_settle_limit)


def conditions(lv: float, valid: bool, alpha: float, alpha_se: float, p_bound: float,
               quiet: bool, th: AlarmThresholds) -> tuple[Cause, bool, bool]:
    """Return (alarm cause, clear allowed, warning) of one sample (module docstring).

    The growth test of ``growth_condition``, on a valid window: GROWTH for
    ``alpha > alpha_threshold`` (with ``p_bound > p_max`` too in
    ALPHA_AND_P_BOUND), RISK for ``p_bound > p_max`` (P_BOUND, or
    ALPHA_OR_P_BOUND when alpha is not above its threshold); it is a cause above
    the amplitude floor, and divergence (``lv`` above the limit) is one anywhere.
    ``quiet``: within ``phase_settle_s`` of a phase change (no alarm cause but
    divergence when ``phase_settle_divergence`` is false, or beyond
    ``phase_settle_limit`` when it is true; the warning is its own slope test alone).
    """
    growing = _NONE
    if valid:
        mode = th.mode
        if mode is _ALPHA:
            growing = _GROWTH if alpha > th.alpha_threshold else _NONE
        elif mode is _AND:
            growing = _GROWTH if alpha > th.alpha_threshold and p_bound > th.p_max else _NONE
        elif mode is _OR and alpha > th.alpha_threshold:
            growing = _GROWTH
        elif p_bound > th.p_max:
            growing = _RISK
    above = lv > th.log_floor
    if lv > th.log_limit:
        cause = _AMPLITUDE
    elif growing and above:
        cause = growing
    else:
        cause = _NONE
    clear_ok = not cause and not growing and not above
    warn = (valid and lv > th.log_warn and alpha > 0.0
            and alpha > th.warn_sigma * alpha_se)
    if quiet:
        if th.settle_limit:  # silenced, but for the settling's own limit
            return (_AMPLITUDE if lv > th.log_settle_limit else _NONE), clear_ok, warn
        if cause is not _AMPLITUDE:
            return _NONE, clear_ok, warn
    return cause, clear_ok, warn


#: a raised warning's evidence: alpha at least this many standard errors above 0 (the
#: slope test raises it at warning_sigma; a flat error, z about N(0, 1), loses it soon)
EVIDENCE_SIGMA = 1.0


def warning_evidence(lv: float, valid: bool, alpha: float, alpha_se: float,
                     th: AlarmThresholds) -> bool:
    """Whether a raised warning's evidence lasts: growth above the warning floor.

    Growth: ``alpha > min(EVIDENCE_SIGMA, warning_sigma) * alpha_se`` (and above 0).
    The warning clears
    once this has been false for its clear time; the slope test that raises it
    (``alpha > warning_sigma * alpha_se``, warning_sigma >= 1) implies it.
    """
    # never stricter than the slope test itself: its condition must imply the evidence,
    # or a sample would raise and clear the warning at once
    return (valid and lv > th.log_warn and alpha > 0.0
            and alpha > min(EVIDENCE_SIGMA, th.warn_sigma) * alpha_se)


def warning_evidence_batch(lv: np.ndarray, valid: np.ndarray, alpha: np.ndarray,
                           alpha_se: np.ndarray, th: AlarmThresholds) -> np.ndarray:
    """Batch form of :func:`warning_evidence`."""
    if not th.log_warn < math.inf:
        return np.zeros(len(lv), dtype=bool)
    with np.errstate(invalid="ignore"):
        return (valid & (lv > th.log_warn) & (alpha > 0.0)
                & (alpha > min(EVIDENCE_SIGMA, th.warn_sigma) * alpha_se))


def conditions_batch(lv: np.ndarray, valid: np.ndarray, alpha: np.ndarray,
                     alpha_se: np.ndarray, p_bound: np.ndarray, quiet: np.ndarray | None,
                     th: AlarmThresholds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batch form of :func:`conditions`: cause codes (int8), clear mask, warning mask."""
    mode = th.mode
    none = np.zeros(len(lv), dtype=bool)
    g = alpha > th.alpha_threshold if mode is not _P_BOUND else none
    r = p_bound > th.p_max if mode is not _ALPHA else none
    growth = {_ALPHA: g, _P_BOUND: none, _OR: g, _AND: g & r}[mode] & valid
    risky = (r & ~growth if mode is _OR else r if mode is _P_BOUND else none) & valid
    above = lv > th.log_floor
    # priority written out: divergence, then growth, then risk
    code = np.select([lv > th.log_limit, growth & above, risky & above],
                     [np.int8(_AMPLITUDE), np.int8(_GROWTH), np.int8(_RISK)],
                     np.int8(_NONE)).astype(np.int8, copy=False)
    clear_ok = (code == 0) & ~growth & ~risky & ~above
    if th.log_warn < math.inf:
        with np.errstate(invalid="ignore"):
            warn = valid & (lv > th.log_warn) & (alpha > 0.0) & (alpha > th.warn_sigma * alpha_se)
    else:
        warn = none
    if quiet is not None and th.settle_limit and th.log_settle_limit < math.inf:
        # silenced, but for the settling's own limit
        settled = np.where(lv > th.log_settle_limit, np.int8(_AMPLITUDE), np.int8(_NONE))
        code = np.where(quiet, settled, code).astype(np.int8, copy=False)
    elif quiet is not None:
        muted = quiet if th.settle_limit else quiet & (code != _AMPLITUDE)
        code = np.where(muted, np.int8(_NONE), code).astype(np.int8, copy=False)
    return code, clear_ok, warn


# -- the state machines ----------------------------------------------------------------
@dataclass(slots=True)
class AlarmState:
    """State of one machine between samples."""

    raised: bool = False
    cause: Cause = Cause.NONE
    cond_since: float | None = None  # start of the current run of the raise condition
    clear_since: float | None = None  # start of the current run of the clear condition


def machine_step(al: AlarmState, cause: Cause, clear_ok: bool, t: float, hold_s: float,
                 clear_s: float, kinds: tuple = ALARM_KINDS) -> AlarmEvent | None:
    """Advance one machine by a sample; return the transition, if any.

    CLEAR -> RAISED when the raise condition (``cause``) has held on every sample
    for at least ``hold_s`` (a run's first sample counts from its own stamp);
    RAISED -> CLEAR when ``clear_ok`` has held on every sample for ``clear_s``; a
    sample with a cause never allows clearing (as in :func:`machine_batch`).
    """
    if al.raised:
        if not clear_ok or cause:
            al.clear_since = None
            return None
        if al.clear_since is None:
            al.clear_since = t
        if t - al.clear_since >= clear_s:
            al.raised = False
            al.clear_since = None
            return AlarmEvent(t, kinds[1], al.cause.label)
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
        return AlarmEvent(t, kinds[0], cause.label)
    return None


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return starts and ends (exclusive) of the runs of True in ``mask``."""
    e = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return e[::2], e[1::2]


def _first_qualifying(tc: np.ndarray, rs: np.ndarray, re: np.ndarray, start_t: np.ndarray,
                      thr: float) -> np.ndarray:
    """First row of each run ``rs[k]..re[k]-1`` with ``t - start_t[k] >= thr`` (-1: none).

    The float test is the streaming path's own; a search finds the candidate and
    the rows either side of it are checked with that test.
    """
    first = np.full(len(rs), -1, dtype=np.intp)
    if not len(rs):
        return first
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
    rows = np.concatenate([np.arange(a, b) for a, b in zip(rs, re)])
    ok_idx = rows[(tc[rows] - start_t[run_id]) >= thr]
    if len(ok_idx):
        rid = run_id[np.searchsorted(rows, ok_idx)]
        pos = np.flatnonzero(np.diff(rid, prepend=-1) != 0)
        first[rid[pos]] = ok_idx[pos]
    return first


def machine_batch(al: AlarmState, tc: np.ndarray, code: np.ndarray, clear_ok: np.ndarray,
                  hold_s: float, clear_s: float, events: list[AlarmEvent],
                  kinds: tuple = ALARM_KINDS, rows: list[int] | None = None) -> np.ndarray:
    """Batch form of :func:`machine_step` over rows with stamps ``tc``.

    Works on runs: a run of the raise condition (``code > 0``) raises at its
    first row ``hold_s`` after the run's start, a run of ``clear_ok`` clears at
    its first row ``clear_s`` after its start. A toggle happens on a row where
    the other condition is false (raising needs a cause, and clearing forbids
    one), so the run that matters after a toggle starts after it: only the
    qualifying rows are visited, in order. Appends the transitions to
    ``events`` (and their row numbers to ``rows``); returns the state of each
    row and leaves ``al`` as :func:`machine_step` would have.
    """
    M = len(tc)
    on = code > 0
    # clearing forbids a cause (the loop below relies on it: a row with both would
    # raise and clear for ever); a caller's masks are made to keep the rule
    clear_ok = np.asarray(clear_ok, dtype=bool) & ~on
    r_s, r_e = _runs(on)
    c_s, c_e = _runs(clear_ok)
    r_t, c_t = tc[r_s].copy(), tc[c_s].copy()
    # a run continuing from before this batch started when the state says
    if len(r_s) and r_s[0] == 0 and not al.raised and al.cond_since is not None:
        r_t[0] = al.cond_since
    if len(c_s) and c_s[0] == 0 and al.raised and al.clear_since is not None:
        c_t[0] = al.clear_since
    r_q = _first_qualifying(tc, r_s, r_e, r_t, hold_s)
    c_q = _first_qualifying(tc, c_s, c_e, c_t, clear_s)
    rq, cq = r_q[r_q >= 0], c_q[c_q >= 0]  # ascending (runs are ordered)
    state = np.empty(M, dtype=bool)
    raised, cause, pos = al.raised, al.cause, 0
    while True:
        qs = cq if raised else rq
        k = int(np.searchsorted(qs, pos, side="left"))
        if k == len(qs):
            break
        i = int(qs[k])
        state[pos:i] = raised
        raised = not raised
        if raised:
            cause = Cause(int(code[i]))
        events.append(AlarmEvent(float(tc[i]), kinds[0] if raised else kinds[1], cause.label))
        if rows is not None:
            rows.append(i)
        pos = i
    state[pos:] = raised
    # the pending timer after the last row: the open run of the condition that matters
    # in the final state (it started after the last toggle: see the docstring)
    al.raised, al.cause = raised, cause
    al.cond_since = al.clear_since = None
    if M:
        if raised and clear_ok[-1]:
            al.clear_since = float(c_t[-1])
        if not raised and on[-1]:
            al.cond_since = float(r_t[-1])
    return state


def level_batch(alarm: np.ndarray, warning: np.ndarray) -> np.ndarray:
    """Return ``falm/level`` of each row: ALARM, else WARNING, else NOMINAL (floats)."""
    return np.where(alarm, float(_ALARM), np.where(warning, float(_WARN), float(_NOMINAL)))


def level_of(alarm: bool, warning: bool) -> int:
    """Return ``falm/level`` of a sample: ALARM, else WARNING, else NOMINAL."""
    return _ALARM if alarm else (_WARN if warning else _NOMINAL)


def rises(t: np.ndarray, over: np.ndarray, hold_s: float, clear_s: float) -> np.ndarray:
    """Return the times the alarm machine raises, fed ``over`` as cause and ``~over`` as clear.

    A statistic's own alarm (a threshold held for ``hold_s``, cleared after ``clear_s``
    below it) by the estimator's machine: what the campaign's statistic detectors and
    the calibration of the divergence limit count.
    """
    t = np.asarray(t, dtype=float)
    if not len(t):
        return np.zeros(0)
    over = np.asarray(over, dtype=bool)
    events: list[AlarmEvent] = []
    machine_batch(AlarmState(), t, over.astype(np.int8), ~over, hold_s, clear_s, events)
    return np.array([e.t for e in events if e.kind == Transition.RAISED])
