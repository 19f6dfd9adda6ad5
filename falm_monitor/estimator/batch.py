"""The batch path: the streaming step's rules over arrays, chunk by chunk.

:func:`update_batch` cuts the input into cache-sized chunks; :func:`_chunk` runs
one through the batch form of every rule in :mod:`.rules` (window sums from
:mod:`.sums`) and leaves the :class:`~.state.EstimatorState` as the streaming
step would have. Rare cases (faults, resets, duplicates, floors, windows still
filling) are found with one reduction each and handled on their rows only.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from . import alarm, noise, rules
from .lognorm import log_norm_batch
from .records import FLAG_NAMES, INDICATOR_NAMES, BatchResult, Cause
from .state import EstimatorState, Params, thresholds
from .sums import prefix_chunks, recompute, window_starts, window_sums

_BATCH_CHUNK = 1 << 16  # rows per vectorised chunk of update_batch
_SIGNIFICANT = Cause.SIGNIFICANT

# the window's stamps, log norms, and the slope and textbook variance its entries carry
_Hist = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _real(name: str, a) -> np.ndarray:
    """Return ``a`` as floats; ValueError in one line when it is not real numbers.

    A complex array is refused (the cast would drop its imaginary part), and so are
    text, None and integers beyond the float range in an object array: a usage
    error, where a bad *value* (NaN, inf) is data, counted and rejected by the step.
    """
    try:
        arr = np.asarray(a)
        if np.iscomplexobj(arr):
            raise TypeError
        return arr if arr.dtype == np.float64 else arr.astype(float)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be an array of real numbers (not complex, text or "
                         "an integer beyond the float range)") from None


def _check_shapes(t, dx, speed) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    t, dx, speed = (None if a is None else _real(name, a)
                    for name, a in (("t", t), ("dx", dx), ("speed", speed)))
    t = t.reshape(-1)
    if dx.ndim == 1 and len(t) == len(dx):
        dx = dx[:, None]
    if dx.ndim != 2 or dx.shape[0] != t.shape[0]:
        raise ValueError(f"dx must have shape (N, n) with N = len(t) = {len(t)}, got {dx.shape}")
    if speed is not None:
        speed = speed.reshape(-1)
        if speed.shape != t.shape:
            raise ValueError(f"speed must have shape ({len(t)},), got {speed.shape}")
    return t, dx, speed


def update_batch(s: EstimatorState, k: Params, t: np.ndarray, dx: np.ndarray,
                 speed: np.ndarray | None = None) -> BatchResult:
    """Process arrays at once; the same results as the streaming step on each row.

    See :meth:`~.streaming.TransientEstimator.update_batch`.
    """
    t, dx, speed = _check_shapes(t, dx, speed)
    N = len(t)
    cols: dict[str, np.ndarray] = {"t": t, "accepted": np.empty(N, dtype=bool)}
    for name in INDICATOR_NAMES:
        if name == "alpha_norm" and speed is None:
            # no speed, no information: a read-only NaN view, not N floats of memory
            cols[name] = np.broadcast_to(np.float64(np.nan), (N,))
        else:
            cols[name] = np.empty(N, dtype=bool if name in FLAG_NAMES else float)
    events: list = []
    # Chunks that fit in cache, each carrying the state to the next: faster than
    # whole-array passes, and the work memory is bounded by the chunk.
    step = max(_BATCH_CHUNK, 8 * len(s.win))
    hist = None
    for i in range(0, N, step):
        j = min(i + step, N)
        out = {n: v[i:j] for n, v in cols.items() if n != "t" and v.flags.writeable}
        hist = _chunk(s, k, t[i:j], dx[i:j], None if speed is None else speed[i:j], out,
                      events, hist)
    if hist is not None:  # the window as the streaming path keeps it
        s.win = deque(zip(hist[0].tolist(), hist[1].tolist(), [0.0] * len(hist[0]),
                          hist[2].tolist(), hist[3].tolist()))
        recompute(s)
    floor = np.full(N, thresholds(s, k).log_floor) if k.phase_alarm else None
    return BatchResult(cols, events, s.counters.copy(), floor)


def _fill_empty(s: EstimatorState, out: dict[str, np.ndarray]) -> None:
    """Fill the rows of a chunk without one accepted sample."""
    for name, col in out.items():
        if name == "alarm":
            col[:] = s.alarm.raised
        elif name in ("valid", "accepted"):
            col[:] = False
        else:
            col[:] = np.nan


def _candidates(s: EstimatorState, k: Params, t: np.ndarray, dx: np.ndarray,
                out: dict[str, np.ndarray]):
    """Rows with a finite stamp and dX (counted), their stamps and log norms.

    Returns (cand or None for all rows, tc, lv, n_ok).
    """
    cnt = s.counters
    lv = log_norm_batch(dx, k.p, out=out["log_norm"])
    # One reduction each finds out whether anything is non-finite (NaN propagates;
    # a finite sum that overflows only sends us to the exact test).
    if math.isfinite(np.add.reduce(t)) and not math.isnan(np.add.reduce(lv)):
        return None, t, lv, len(t)
    ok_t = np.isfinite(t)
    ok = ~np.isnan(lv)
    ok &= ok_t
    n_ok = int(ok.sum())
    cnt.nonfinite_t += len(t) - int(ok_t.sum())
    cnt.nonfinite_dx += int(ok_t.sum()) - n_ok
    cand = np.flatnonzero(ok)
    return cand, t[cand], lv[cand], n_ok


def _steps(tc: np.ndarray, t_prev: float | None) -> np.ndarray:
    """Stamp differences to the previous accepted stamp (NaN for the first ever)."""
    d = np.empty(len(tc))
    if len(tc):
        np.subtract(tc[1:], tc[:-1], out=d[1:])
        d[0] = tc[0] - t_prev if t_prev is not None else math.nan
    return d


def _segments(s: EstimatorState, tc: np.ndarray, lv: np.ndarray, reset: np.ndarray,
              hist: _Hist | None):
    """Join the carried window and the new rows into one series, cut at each reset.

    Returns (T, L, seg_starts, H, hist): H carried rows first (one segment), then
    the new rows; ``seg_starts`` are the first rows of the segments.
    """
    if hist is None and s.win:
        rows = np.array(s.win, dtype=float).reshape(-1, 5)
        hist = (rows[:, 0], rows[:, 1], rows[:, 3], rows[:, 4])
    H = 0 if hist is None or (len(reset) and reset[0] == 0) else len(hist[0])
    if H:
        T = np.concatenate([hist[0], tc])
        L = np.concatenate([hist[1], lv])
        seg_starts = np.concatenate([[0], H + reset]).astype(np.intp)
    else:  # no history: the first row starts a segment (first sample, or a reset)
        T, L = tc, lv
        seg_starts = reset.astype(np.intp)
        if not len(seg_starts) or seg_starts[0] != 0:
            seg_starts = np.concatenate([[0], seg_starts]).astype(np.intp)
    return T, L, seg_starts, H, hist


def _windows(s: EstimatorState, k: Params, T: np.ndarray, seg_starts: np.ndarray, H: int,
             M: int) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Window starts of the new rows, each row's segment start stamp, and those stamps."""
    seg_ends = np.append(seg_starts[1:], len(T))
    parts, t_r0, sizes = [], [], []
    for a, b in zip(seg_starts.tolist(), seg_ends.tolist()):
        first = max(H - a, 0)
        if b - a > first:
            parts.append(a + window_starts(T[a:b], k.window_s, first))
            t_r0.append(s.t_r if a == 0 and H else float(T[a]))
            sizes.append(b - a - first)
    starts = parts[0] if len(parts) == 1 else np.concatenate(parts)
    t_seg = np.float64(t_r0[0]) if len(t_r0) == 1 else np.repeat(t_r0, sizes)
    return starts, t_seg, t_r0


def _chunk(s: EstimatorState, k: Params, t: np.ndarray, dx: np.ndarray,
           sp: np.ndarray | None, out: dict[str, np.ndarray], events: list,
           hist: _Hist | None) -> _Hist | None:
    """One vectorised chunk (shapes checked by update_batch), written into ``out``.

    ``hist`` is the window (stamps, log norms) the previous chunk left, or None to
    take it from the state; returns the window this chunk leaves (None: no
    change). The caller stores it in the state after the last chunk: the
    running sums need recomputing once per call, not once per chunk.
    """
    N = len(t)
    cnt = s.counters
    cnt.received += N
    alarm_before = s.alarm.raised
    ndim = dx.shape[1]
    if (s.dim is not None and ndim != s.dim) or ndim == 0:
        n_ok = int(np.isfinite(t).sum())
        cnt.nonfinite_t += N - n_ok
        cnt.bad_length += n_ok
        _fill_empty(s, out)
        return hist
    cand, tc, lv, hist = _accepted(s, k, t, dx, out, hist)
    M = len(tc)
    if M == 0:
        _fill_empty(s, out)
        return hist
    if s.dim is None:
        s.dim = ndim
    d = _steps(tc, s.t_prev)
    reset, n_back, n_gap = rules.resets(d, k.max_gap)
    cnt.time_backwards += n_back
    cnt.gap += n_gap
    T, L, seg_starts, H, hist = _segments(s, tc, lv, reset, hist)
    direct = cand is None  # every row accepted: compute into the output columns
    # the columns computed in place (direct): the log norm already is (_candidates)
    into: set[str] = {"log_norm"} if direct else set()

    def dest(name: str) -> np.ndarray:
        if direct:
            into.add(name)
            return out[name]
        return np.empty(M)

    alpha_inst = dest("alpha_inst")
    np.subtract(lv[1:], lv[:-1], out=alpha_inst[1:])
    alpha_inst[0] = lv[0] - s.l_prev
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha_inst /= d
    alpha_inst[reset] = np.nan

    starts, t_seg, t_r0 = _windows(s, k, T, seg_starts, H, M)
    n, dxx, dxy, dyy, bnum, span = window_sums(T, L, seg_starts, starts, H)
    alpha, s2, beta, j_risk, p_bound = rules.indicators_batch(
        n, dxy, dxx, dyy, bnum, span, k.alpha_res, k.beta_min, k.half_h,
        (dest("alpha"), dest("alpha_se"), dest("beta"), dest("j_risk"), dest("p_bound")))
    valid, n_bad = rules.is_valid_batch(n, tc - t_seg, j_risk, alpha_inst, k.min_samples,
                                        k.window_s)
    cnt.nonfinite_indicator += n_bad
    alpha_se, ap, vp = _slope_se(s, k, hist if H else None, starts, reset, n, alpha, s2, dxx,
                                 beta, span, valid, tc)
    d[reset] = 0.0  # never valid; their steps may be NaN or negative
    freq = dest("instability_frequency")
    cumi = rules.accumulate_batch(s.cum, d, alpha, valid, freq, prefix_chunks)
    raised, warned = _alarms(s, k, tc, lv, valid, alpha, alpha_se, p_bound, events)

    # carry the state over as the streaming path would have left it
    st = int(starts[-1])
    hist = (T[st:].copy(), L[st:].copy(), ap[st:].copy(), vp[st:].copy())
    s.t_r = t_r0[-1]
    s.t_prev = float(tc[-1])
    s.l_prev = float(lv[-1])

    cols = {"cumulative_instability": cumi, "level": alarm.level_batch(raised, warned)}
    if not direct:
        cols.update({"log_norm": lv, "alpha_inst": alpha_inst, "alpha": alpha,
                     "alpha_se": alpha_se, "beta": beta, "j_risk": j_risk, "p_bound": p_bound,
                     "instability_frequency": freq})
    if "alpha_norm" in out:
        if sp is None:
            cols["alpha_norm"] = np.full(M, np.nan)
        else:
            cols["alpha_norm"], n_bad = rules.normalised_alpha_batch(
                alpha, sp if cand is None else sp[cand], k.v_min)
            cnt.nonfinite_speed += n_bad
    # a column of the table neither computed in place nor in cols would be left as
    # np.empty made it: say which, where the batch form is missing
    left = set(out) - into - set(cols) - {"alarm", "valid", "accepted"}
    if left:
        raise AssertionError(f"the batch form of indicator(s) {', '.join(sorted(left))} is not "
                             "written: estimator/batch.py _chunk puts each in cols (or "
                             "computes it into dest(name))")
    _write(out, cols, raised, valid, cand, N, alarm_before)
    return hist


def _accepted(s: EstimatorState, k: Params, t: np.ndarray, dx: np.ndarray,
              out: dict[str, np.ndarray], hist: _Hist | None):
    """Return the chunk's accepted rows and the window history to continue from.

    (candidate rows or None for all, stamps, log norms floored at ln eps,
    history: None after a phase change restarted the window). The acceptance
    rules in the streaming order: finite stamp and vector (:func:`_candidates`),
    a phase change at the first candidate, late stamps and min_dt duplicates
    (:func:`~.rules.accepted_stamps`); counted as they apply.
    """
    cnt = s.counters
    cand, tc, lv, n_ok = _candidates(s, k, t, dx, out)
    if s.phase_pending and len(tc):  # a guidance phase change starts at the first candidate
        s.phase_pending = False
        if s.new_phase(float(tc[0]), k.settle_s):
            hist = None
    keep, n_late = rules.accepted_stamps(tc, s.t_prev, k.min_dt, k.late)
    if keep is not None:
        cand = np.flatnonzero(keep) if cand is None else cand[keep]
        tc, lv = tc[keep], lv[keep]
    cnt.late_t += n_late
    cnt.duplicate_t += n_ok - len(tc) - n_late
    if not len(tc):
        return cand, tc, lv, hist
    cnt.accepted += len(tc)
    if lv.min() < k.log_eps:
        floored = lv < k.log_eps
        cnt.floored += int(floored.sum())
        lv[floored] = k.log_eps
    return cand, tc, lv, hist


def _slope_se(s: EstimatorState, k: Params, hist: _Hist | None, starts, reset, n, alpha, s2,
              dxx, beta, span, valid, tc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return alpha_se of the new rows and what the window entries carry.

    alpha_se by :mod:`.noise`, into the s2 array; the entries' slope and textbook
    variance for the carried rows, then the new ones. Each window is paired with the
    one ending just before its oldest row, as the streaming step does.
    """
    v = noise.window_variance_batch(s2, dxx, beta, k.beta_min)
    a_valid = np.where(valid, alpha, np.nan)
    M = len(tc)
    ap, vp = np.empty(M), np.empty(M)  # what each new row's window entry carries
    ap[1:], vp[1:] = a_valid[:-1], v[:-1]
    ap[0], vp[0] = s.a_last, s.v_last
    ap[reset], vp[reset] = np.nan, np.nan  # a window starts there
    if hist is not None:
        ap = np.concatenate([hist[2], ap])
        vp = np.concatenate([hist[3], vp])
    se, s.pool = noise.slope_se_rows(v, n, s2, dxx, beta, alpha, valid, ap[starts],
                                     vp[starts], tc, span, s.pool, k.noise)
    s.a_last, s.v_last = float(a_valid[-1]), float(v[-1])
    return se, ap, vp


def _alarms(s: EstimatorState, k: Params, tc: np.ndarray, lv: np.ndarray, valid: np.ndarray,
            alpha: np.ndarray, alpha_se: np.ndarray, p_bound: np.ndarray, events: list
            ) -> tuple[np.ndarray, np.ndarray]:
    """Run both alarm machines over the chunk's rows; return (alarm, warning) states.

    The transitions are appended to ``events`` in the streaming path's order: by
    row, on one row the alarm's transition first.
    """
    th = thresholds(s, k)
    quiet = tc < s.quiet_until if tc[0] < s.quiet_until else None
    code, clear_ok, warn = alarm.conditions_batch(lv, valid, alpha, alpha_se, p_bound, quiet,
                                                  th)
    ev_a: list = []
    ev_w: list = []
    rows_a: list[int] = []
    rows_w: list[int] = []
    raised = alarm.machine_batch(s.alarm, tc, code, clear_ok, th.hold_s, th.clear_s, ev_a,
                                 alarm.ALARM_KINDS, rows_a)
    evidence = alarm.warning_evidence_batch(lv, valid, alpha, alpha_se, th)
    warned = alarm.machine_batch(s.warning, tc, warn.astype(np.int8) * np.int8(_SIGNIFICANT),
                                 ~evidence, th.hold_s, th.warn_clear_s, ev_w,
                                 alarm.WARNING_KINDS,
                                 rows_w)
    merged = sorted([(r, 0, e) for r, e in zip(rows_a, ev_a)]
                    + [(r, 1, e) for r, e in zip(rows_w, ev_w)], key=lambda x: x[:2])
    events.extend(e for _, _, e in merged)
    return raised, warned


def _write(out: dict[str, np.ndarray], cols: dict[str, np.ndarray], alarm: np.ndarray,
           valid: np.ndarray, cand: np.ndarray | None, N: int, alarm_before: bool) -> None:
    """Write the accepted rows' columns into ``out``; rejected rows get NaN."""
    if cand is None:
        out["accepted"][:] = True
        for name, v in cols.items():
            out[name][:] = v
        out["alarm"][:] = alarm
        out["valid"][:] = valid
        return
    out["accepted"][:] = False
    out["accepted"][cand] = True
    for name, v in cols.items():
        col = out[name]
        col[:] = np.nan
        col[cand] = v
    # alarm of rejected rows: the state the alarm had then (forward fill)
    idx = np.searchsorted(cand, np.arange(N), side="right") - 1
    out["alarm"][:] = np.where(idx >= 0, alarm[np.maximum(idx, 0)], alarm_before)
    out["valid"][:] = False
    out["valid"][cand] = valid
