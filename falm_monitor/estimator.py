"""Streaming transient estimator and its vectorised twin (theory.md section 4).

From a stream of weighted perturbation vectors ``dX(t_k)`` (already
``W (x_state - x_ref)``) it computes the empirical counterparts of the paper's
quantities over a sliding *time* window of ``window_s`` seconds:

* ``log_norm`` ``l_k = ln max(||dX_k||_p, eps)`` (log domain, no overflow);
* ``alpha_inst`` ``(l_k - l_{k-1}) / (t_k - t_{k-1})``, the paper's finite
  difference (Section "Experimental Validation", the alpha(t) item);
* ``alpha``: least-squares slope of ``l`` against ``t`` over the window, exact
  for an exactly linear log norm whatever the sampling; the observable
  counterpart of ``eq:alpha`` (``eq:mean_Y_new``: E[Y] <= alpha dt). A slope
  smaller than ``alpha_resolution`` reads as 0: a constant log norm (floored or
  fixed dX) has slope 0, and its rounding noise must not count as growth;
* ``beta``: estimate of ``b`` in ``Var(Y_i) = b dt_i`` for the increments
  ``Y_i = l_i - l_{i-1}`` in the window (``eq:var_Y_new``), the weighted
  least-squares variance ``(sum Y_i^2/dt_i - (sum Y_i)^2 / sum dt_i) / (m - 1)``
  over the ``m`` increments, unbiased for a Brownian log norm with drift;
* ``alpha_norm`` ``alpha / max(speed, v_min)`` when a speed is supplied;
* ``j_risk`` ``alpha^2 / max(beta, beta_min)`` (``eq:risk_metric``);
* ``p_bound`` Chernoff bound ``exp(-alpha^2 H / (2 max(beta, beta_min)))`` over
  ``H = horizon_s`` for ``alpha <= 0`` and 1 for ``alpha > 0``
  (``eq:final_probability_bound`` and the sign rule of theory.md section 3);
* ``instability_frequency`` (fraction of valid time with ``alpha > 0``) and
  ``cumulative_instability`` (integral of ``max(alpha, 0) dt``);
* ``alarm`` (see :class:`TransientEstimator`) and ``valid``.

Bad input is never an exception from :meth:`TransientEstimator.update`: each
fault has a counter in :attr:`TransientEstimator.counters` (see :class:`Counters`).

Window membership: sample ``i`` is in the window of sample ``k`` when
``t_i >= t_k - window_s`` (and no reset lies between them). The streaming path
keeps shifted running sums, updated in O(1) per sample and recomputed afresh from
the window (centred values, one pass) every ``max(2 n, 256)`` updates, so they
cannot drift: amortised O(1), and rare enough to stay out of the p99 latency. A
spike's increment leaving the window would take the digits of the increment sum
with it, so that event recomputes at once (each spike can cause it once).
The batch twin computes the same sums with chunked prefix sums whose origins move
with the chunk, so it keeps 1e-9 parity on series of any length (a global
``cumsum`` does not: its rounding grows with the series); windows whose prefix
difference has lost its digits to a spike are summed directly. The increment sum of
beta is kept shifted by a reference rate in both paths, so beta, a small
difference of sums, stays well conditioned.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields
from itertools import islice

import numpy as np

from .config import EstimatorConfig

#: Names of the indicators, in the order of CSV columns and the indicators topic.
INDICATOR_NAMES: tuple[str, ...] = (
    "log_norm",
    "alpha_inst",
    "alpha",
    "alpha_norm",
    "beta",
    "j_risk",
    "p_bound",
    "instability_frequency",
    "cumulative_instability",
    "alarm",
    "valid",
)

#: Counters of :class:`Counters` that reject a sample (it makes no output).
REJECT_REASONS: tuple[str, ...] = ("nonfinite_t", "nonfinite_dx", "bad_length", "duplicate_t")

_RECOMPUTE_MIN = 256  # recompute the running sums at most this often (and every 2n)
# a difference of sums whose terms exceed its value by this much is recomputed: its
# rounding (eps times the terms) would exceed 1e-12 of the value
_CANCEL = 1e4
_BATCH_CHUNK = 1 << 16  # rows per vectorised chunk of update_batch


@dataclass(slots=True)
class Indicators:
    """The indicators of one accepted sample (names: :data:`INDICATOR_NAMES`).

    ``alpha_norm`` is NaN when no speed was supplied; the others are finite
    whenever ``valid`` is true. Units: ``log_norm`` ln(dX units), ``alpha*`` 1/s
    (``alpha_norm`` 1/m), ``beta`` 1/s, ``j_risk`` 1/s, ``cumulative_instability``
    dimensionless, ``instability_frequency`` and ``p_bound`` in [0, 1].
    """

    t: float
    log_norm: float
    alpha_inst: float
    alpha: float
    alpha_norm: float
    beta: float
    j_risk: float
    p_bound: float
    instability_frequency: float
    cumulative_instability: float
    alarm: bool
    valid: bool

    def as_dict(self) -> dict[str, float | bool]:
        """``t`` and every indicator by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(slots=True)
class AlarmEvent:
    """A transition of the alarm: ``kind`` is 'raised' or 'cleared'.

    ``cause`` is the condition that raised it: 'amplitude' (``||dX||`` above
    ``amplitude_limit``), 'growth' (``alpha`` above ``alpha_threshold``) or 'risk'
    (``p_bound`` above ``p_max``); a 'cleared' event repeats the cause it ends.
    """

    t: float
    kind: str
    cause: str


@dataclass(slots=True)
class Counters:
    """What happened to the samples given to the estimator.

    ``received`` = ``accepted`` + the rejections (:data:`REJECT_REASONS`):

    * ``nonfinite_t``: time stamp NaN, infinite or not a number;
    * ``nonfinite_dx``: an element of ``dx`` NaN, infinite or not a number;
    * ``bad_length``: ``dx`` not of the length of the first accepted sample;
    * ``duplicate_t``: closer than ``min_dt_s`` after the previous accepted stamp.

    Counted on accepted samples: ``time_backwards`` and ``gap`` (the window was
    reset, as after a bag loop or a simulation reset, or a pause longer than
    ``max_gap_s``), ``floored`` (``||dX|| < eps``, logged at ``ln eps``),
    ``nonfinite_speed`` (speed ignored, ``alpha_norm`` NaN) and
    ``nonfinite_indicator`` (an indicator overflowed; the sample is not valid).
    """

    received: int = 0
    accepted: int = 0
    nonfinite_t: int = 0
    nonfinite_dx: int = 0
    bad_length: int = 0
    duplicate_t: int = 0
    time_backwards: int = 0
    gap: int = 0
    floored: int = 0
    nonfinite_speed: int = 0
    nonfinite_indicator: int = 0

    @property
    def rejected(self) -> int:
        """Samples that made no output."""
        return self.nonfinite_t + self.nonfinite_dx + self.bad_length + self.duplicate_t

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class BatchResult(dict):
    """Mapping from ``'t'``, ``'accepted'`` and each indicator name to arrays (N,).

    Rows of rejected samples have ``accepted`` False, ``valid`` False and NaN
    indicators (``alarm`` holds the state it had). ``events`` lists the alarm
    transitions; ``counters`` is the estimator's :class:`Counters` afterwards.
    Without a speed, ``alpha_norm`` is all NaN and stored as a read-only
    broadcast view (no memory); ``t`` is the input stamps themselves.
    """

    events: list[AlarmEvent]
    counters: Counters


# The fast norms add element by element in index order, exactly as the batch path
# adds columns (log_norm_batch): both paths then see bit-identical ln||dX||, which
# matters because beta is a small difference of sums of squared increments.
# (Not math.hypot or sum(): different rounding, and sum() is compensated from 3.12.)
def _sumsq(*x: float) -> float:
    s = 0.0
    for v in x:
        s += v * v
    return s


def _sumabs(*x: float) -> float:
    s = 0.0
    for v in x:
        s += abs(v)
    return s


def _norm_fn(p: float):
    """Return the fast norm function: ``||x||_p^e`` with e = 2 for p = 2, else 1.

    May overflow or underflow (the caller checks and rescales).
    """
    if p == 2.0:
        return _sumsq
    if p == 1.0:
        return _sumabs
    if math.isinf(p):
        return _norm_inf
    inv = 1.0 / p

    def norm_p(*x: float) -> float:
        s = 0.0
        try:
            for v in x:
                s += abs(float(v)) ** p
            return s**inv
        except OverflowError:  # too large for ** : the caller's scaled path takes it
            return math.inf

    return norm_p


def _norm_inf(*x: float) -> float:
    # max() passes over NaN (comparisons are false), so look for one via the sum
    s = sum(x)
    return max(map(abs, x)) if s == s else math.nan


def _scaled_log_norm(dx: Sequence[float], p: float) -> float | None:
    """Ln ||dx||_p by scaling with max |dx_i| (no overflow); None if not finite."""
    try:
        a = [abs(float(v)) for v in dx]
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in a):
        return None
    m = max(a) if a else 0.0
    if m == 0.0:
        return -math.inf
    s = [v / m for v in a]
    if p == 2.0:
        r = math.hypot(*s)
    elif p == 1.0:
        r = math.fsum(s)
    elif math.isinf(p):
        r = 1.0
    else:
        r = math.fsum(v**p for v in s) ** (1.0 / p)
    return math.log(m) + math.log(r)


def log_norm_batch(dx: np.ndarray, p: float, out: np.ndarray | None = None) -> np.ndarray:
    """Row-wise ln ||dx||_p of an (N, n) array, exact in the log domain.

    Rows whose norm would overflow or underflow are rescaled by their largest
    element; an all-zero row gives -inf. Rows with non-finite values give NaN.
    ``out``: optional float array of shape (N,) for the result.
    """
    dx = np.asarray(dx, dtype=float)
    ncol = dx.shape[1]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        if p == 2.0:  # column by column: the streaming path's order (see _norm_fn)
            sq = dx * dx  # one contiguous pass, then the columns in order
            r = np.empty(len(dx)) if out is None else out
            r[:] = sq[:, 0] if ncol else 0.0
            for j in range(1, ncol):
                r += sq[:, j]
        else:
            a = np.abs(dx)
            if math.isinf(p):
                r = a.max(axis=1) if ncol else np.zeros(len(a))
            else:
                col = (lambda j: a[:, j]) if p == 1.0 else (lambda j: a[:, j] ** p)
                r = col(0) if ncol else np.zeros(len(a))
                for j in range(1, ncol):
                    r = r + col(j)
                if p != 1.0:
                    r = r ** (1.0 / p)
        # rows outside (1e-290, inf), or NaN, take the scaled path below; two
        # reductions tell whether there are any
        fine = len(r) == 0 or (r.min() > 1e-290 and r.max() < math.inf)
        bad = np.zeros(0, dtype=bool) if fine else ~((r > 1e-290) & (r < math.inf))
        if out is None or r is out:
            out = np.log(r, out=r)
        else:
            out = np.log(r, out=out)
        if p == 2.0:
            out *= 0.5
    if bad.any():
        idx = np.flatnonzero(bad)
        sub = np.abs(dx[idx])
        with np.errstate(invalid="ignore"):
            m = sub.max(axis=1) if sub.shape[1] else np.zeros(len(sub))
        fine = np.isfinite(sub).all(axis=1)
        vals = np.full(len(idx), np.nan)
        pos = fine & (m > 0)
        zero = fine & (m == 0)
        vals[zero] = -np.inf
        if pos.any():
            s = sub[pos] / m[pos, None]
            if p == 2.0:
                r = np.sqrt(np.einsum("ij,ij->i", s, s))
            elif p == 1.0:
                r = s.sum(axis=1)
            elif math.isinf(p):
                r = np.ones(len(s))
            else:
                r = (s**p).sum(axis=1) ** (1.0 / p)
            vals[pos] = np.log(m[pos]) + np.log(r)
        out[idx] = vals
    return out


@dataclass(slots=True)
class _AlarmState:
    raised: bool = False
    cause: str = ""
    cond_since: float | None = None  # start of the current run of the condition
    clear_since: float | None = None  # start of the current run without it


@dataclass
class _Cumulative:
    t_total: float = 0.0
    t_pos: float = 0.0
    cum: float = 0.0


class TransientEstimator:
    """Streaming estimator of the empirical transient indicators (module docstring).

    ``update(t, dx, speed=None)`` costs O(1) per sample and returns an
    :class:`Indicators` for an accepted sample, or ``None`` for a rejected one
    (counted in :attr:`counters`). :meth:`update_batch` processes arrays with the
    vectorised twin and leaves the estimator in the state the streaming path
    would have reached, so the two can be mixed (the replay feeds chunks).

    Alarm state machine (transitions in :meth:`pop_events`):

    * condition on a sample: ``||dX|| > amplitude_limit`` (when enabled, cause
      'amplitude'), or: indicators valid, ``||dX|| > amplitude_floor`` and the
      growth test ``growth_condition`` (``alpha > alpha_threshold``: 'growth';
      ``p_bound > p_max``: 'risk');
    * CLEAR -> RAISED when the condition has held on every sample for at least
      ``hold_s`` (the run's first sample counts from its own stamp);
    * RAISED -> CLEAR when it has been absent on every sample for ``clear_s``.

    A window reset (time backwards, gap) does not clear the alarm by itself: the
    window must refill and show the condition gone for ``clear_s``.
    """

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        c = self.config
        self._p = float(c.p)
        self._norm = _norm_fn(self._p)
        self._w = float(c.window_s)
        self._log_eps = math.log(c.eps)
        self._log_floor = math.log(c.amplitude_floor) if c.amplitude_floor > 0 else -math.inf
        self._log_limit = math.log(c.amplitude_limit) if c.amplitude_limit > 0 else math.inf
        self._beta_min = float(c.beta_min)
        self._alpha_res = float(c.alpha_resolution)
        self._half_h = 0.5 * float(c.horizon_s)
        self.counters = Counters()
        self._events: list[AlarmEvent] = []
        self._dim: int | None = None
        self._alarm = _AlarmState()
        self._cum = _Cumulative()
        self._clear_window()
        self._t_prev: float | None = None
        self._l_prev = 0.0

    # -- state --------------------------------------------------------------------
    def _clear_window(self) -> None:
        # (t, l, q): q = (Y - c dt)^2 / dt of the increment ending at this sample,
        # with the shift rate c (see _recompute); the oldest sample's q is unused
        self._win: deque[tuple[float, float, float]] = deque()
        self._c = 0.0
        self._t0 = 0.0  # origin of the shifted sums
        self._l0 = 0.0
        self._sx = self._sy = self._sxx = self._sxy = self._sq = 0.0
        self._t_r = 0.0  # first stamp since the last reset
        self._since = 0  # updates since the last exact recomputation

    def reset(self) -> None:
        """Forget everything but the counters: window, cumulative indicators, alarm."""
        self._clear_window()
        self._t_prev = None
        self._cum = _Cumulative()
        self._alarm = _AlarmState()

    @property
    def alarm(self) -> bool:
        """Whether the alarm is raised now."""
        return self._alarm.raised

    @property
    def window_len(self) -> int:
        """Samples in the window now."""
        return len(self._win)

    def pop_events(self) -> list[AlarmEvent]:
        """Return the alarm transitions since the last call, oldest first."""
        ev, self._events = self._events, []
        return ev

    def running_sums(self) -> tuple[float, float, float, float, float]:
        """Return the running sums (Sx, Sy, Sxx, Sxy, Sq) in the shifted origin."""
        return self._sx, self._sy, self._sxx, self._sxy, self._sq

    def exact_sums(self) -> tuple[float, float, float, float, float]:
        """Return the same sums recomputed exactly (``math.fsum``) from the window."""
        t0, l0 = self._t0, self._l0
        win = self._win
        xs = [t - t0 for t, _, _ in win]
        ys = [lv - l0 for _, lv, _ in win]
        qs = [q for _, _, q in win]
        return (
            math.fsum(xs),
            math.fsum(ys),
            math.fsum(x * x for x in xs),
            math.fsum(x * y for x, y in zip(xs, ys)),
            math.fsum(qs[1:]),
        )

    def _recompute(self) -> None:
        """Re-centre and recompute the running sums exactly.

        The origin moves to the oldest sample, and the shift rate ``c`` of the
        increment sum ``sum (Y - c dt)^2 / dt`` to the window's mean rate: beta is
        the small difference of that sum and ``(sum Y - c T)^2 / T``, which stays
        well conditioned only while ``c`` is close to the rate itself.
        """
        win = self._win
        self._since = 0
        if not win:
            self._sx = self._sy = self._sxx = self._sxy = self._sq = 0.0
            return
        t0, l0, _ = win[0]
        self._t0, self._l0 = t0, l0
        span = win[-1][0] - t0
        c = (win[-1][1] - l0) / span if span > 0 else 0.0
        c = c if math.isfinite(c) else 0.0
        self._c = c
        # one pass of fresh sums over centred values: no drift survives it, and it
        # is cheap enough not to show in the node's per-message latency
        sx = sy = sxx = sxy = sq = 0.0
        rows = [win[0]]
        ta, la = t0, l0
        for tb, lb, _ in islice(win, 1, None):
            d = tb - ta
            r = (lb - la) - c * d
            q = r * r / d
            rows.append((tb, lb, q))
            x = tb - t0
            y = lb - l0
            sx += x
            sy += y
            sxx += x * x
            sxy += x * y
            sq += q
            ta, la = tb, lb
        self._win = deque(rows)
        self._sx, self._sy, self._sxx, self._sxy, self._sq = sx, sy, sxx, sxy, sq

    # -- streaming ----------------------------------------------------------------
    def update(self, t: float, dx: Sequence[float], speed: float | None = None
               ) -> Indicators | None:
        """Take one sample; return its indicators, or None if it was rejected.

        Args:
            t: time stamp in seconds.
            dx: the weighted perturbation vector (any sequence of floats).
            speed: optional reference speed in m/s for ``alpha_norm``.
        """
        cnt = self.counters
        cnt.received += 1
        try:
            t = float(t)
        except (TypeError, ValueError):
            cnt.nonfinite_t += 1
            return None
        if not math.isfinite(t):
            cnt.nonfinite_t += 1
            return None
        if type(dx) is np.ndarray:  # Python floats: faster here, and no numpy warnings
            dx = dx.tolist()
        try:
            n = len(dx)
        except TypeError:
            cnt.bad_length += 1
            return None
        if n != self._dim:
            if self._dim is not None or n == 0:
                cnt.bad_length += 1
                return None
        try:
            r = self._norm(*dx)
        except (TypeError, ValueError, OverflowError):
            cnt.nonfinite_dx += 1
            return None
        if 1e-290 < r < math.inf:
            lv = 0.5 * math.log(r) if self._p == 2.0 else math.log(r)
        else:
            lv = _scaled_log_norm(dx, self._p)
            if lv is None:
                cnt.nonfinite_dx += 1
                return None
        if self._dim is None:
            self._dim = n
        reset = False
        t_prev = self._t_prev
        if t_prev is None:
            reset = True
        else:
            d = t - t_prev
            if d < 0.0:
                reset = True
                cnt.time_backwards += 1
            elif d < self.config.min_dt_s:
                cnt.duplicate_t += 1
                return None
            elif d > self.config.max_gap_s:
                reset = True
                cnt.gap += 1
        cnt.accepted += 1
        if lv < self._log_eps:
            lv = self._log_eps
            cnt.floored += 1

        win = self._win
        if reset:
            self._clear_window()
            win = self._win
            self._t0, self._l0, self._t_r = t, lv, t
            q = 0.0
            alpha_inst = math.nan
        else:
            y_inc = lv - self._l_prev
            r_inc = y_inc - self._c * d
            q = r_inc * r_inc / d
            self._sq += q
            alpha_inst = y_inc / d
        win.append((t, lv, q))
        x = t - self._t0
        y = lv - self._l0
        self._sx += x
        self._sy += y
        self._sxx += x * x
        self._sxy += x * y
        cut = t - self._w
        lost = False
        if win[0][0] < cut:
            t0, l0 = self._t0, self._l0
            q_out = 0.0
            while win[0][0] < cut:
                to, lo, _ = win.popleft()
                xo = to - t0
                yo = lo - l0
                self._sx -= xo
                self._sy -= yo
                self._sxx -= xo * xo
                self._sxy -= xo * yo
                qo = win[0][2]
                self._sq -= qo
                if qo > q_out:
                    q_out = qo
            # an increment far larger than the rest (a spike) leaving the window
            # takes the digits of the increment sum with it: recompute now
            lost = q_out > _CANCEL * self._sq
        self._t_prev = t
        self._l_prev = lv
        n = len(win)
        self._since += 1
        if lost or (self._since >= 2 * n and self._since >= _RECOMPUTE_MIN):
            self._recompute()

        alpha = beta = j_risk = p_bound = math.nan
        valid = False
        if n >= 2:
            sx = self._sx
            dxx = self._sxx - sx * sx / n
            if dxx > 0.0:
                alpha = (self._sxy - sx * self._sy / n) / dxx
                if -self._alpha_res < alpha < self._alpha_res:
                    alpha = 0.0
            if n >= 3:
                t_old, l_old, _ = win[0]
                span = t - t_old
                s_r = (lv - l_old) - self._c * span
                beta = (self._sq - s_r * s_r / span) / (n - 2)
                if beta < 0.0:
                    beta = 0.0
                bf = beta if beta > self._beta_min else self._beta_min
                j_risk = alpha * alpha / bf
                p_bound = 1.0 if alpha > 0.0 else math.exp(-j_risk * self._half_h)
                if n >= self.config.min_samples and t - self._t_r >= self._w:
                    valid = math.isfinite(j_risk) and math.isfinite(alpha_inst)
                    if not valid:
                        cnt.nonfinite_indicator += 1

        cum = self._cum
        if valid:
            cum.t_total += d
            if alpha > 0.0:
                cum.t_pos += d
                cum.cum += alpha * d
        freq = cum.t_pos / cum.t_total if cum.t_total > 0.0 else 0.0

        alpha_norm = math.nan
        if speed is not None:
            try:
                sp = float(speed)
            except (TypeError, ValueError):
                sp = math.nan
            if math.isfinite(sp):
                alpha_norm = alpha / (sp if sp > self.config.v_min else self.config.v_min)
            else:
                cnt.nonfinite_speed += 1

        # alarm state machine
        if lv > self._log_limit:
            cause = "amplitude"
        elif valid and lv > self._log_floor:
            cause = self._growth_cause(alpha, p_bound)
        else:
            cause = ""
        al = self._alarm
        if al.raised:
            if cause:
                al.clear_since = None
            else:
                if al.clear_since is None:
                    al.clear_since = t
                if t - al.clear_since >= self.config.clear_s:
                    al.raised = False
                    al.clear_since = None
                    self._events.append(AlarmEvent(t, "cleared", al.cause))
        elif cause:
            if al.cond_since is None:
                al.cond_since = t
            if t - al.cond_since >= self.config.hold_s:
                al.raised = True
                al.cause = cause
                al.cond_since = None
                self._events.append(AlarmEvent(t, "raised", cause))
        else:
            al.cond_since = None

        return Indicators(t, lv, alpha_inst, alpha, alpha_norm, beta, j_risk, p_bound, freq,
                          cum.cum, al.raised, valid)

    def _growth_cause(self, alpha: float, p_bound: float) -> str:
        mode = self.config.growth_condition
        g = alpha > self.config.alpha_threshold
        r = p_bound > self.config.p_max
        if mode == "alpha":
            return "growth" if g else ""
        if mode == "p_bound":
            return "risk" if r else ""
        if mode == "alpha_or_p_bound":
            return "growth" if g else ("risk" if r else "")
        return "growth" if (g and r) else ""

    # -- vectorised twin ------------------------------------------------------------
    def update_batch(self, t: np.ndarray, dx: np.ndarray, speed: np.ndarray | None = None
                     ) -> BatchResult:
        """Process arrays at once; same results as :meth:`update` on each row.

        Args:
            t: shape (N,), seconds.
            dx: shape (N, n), the weighted perturbations.
            speed: shape (N,) or None, m/s.

        Returns:
            A :class:`BatchResult` of arrays of length N. The estimator's state
            afterwards is what N calls of :meth:`update` would have left; the
            alarm transitions are in ``result.events`` (not left for
            :meth:`pop_events`).

        Raises:
            ValueError: if the arrays' shapes do not fit (a usage error, not data).
        """
        t = np.asarray(t, dtype=float).reshape(-1)
        dx = np.asarray(dx, dtype=float)
        if dx.ndim == 1 and len(t) == len(dx):
            dx = dx[:, None]
        if dx.ndim != 2 or dx.shape[0] != t.shape[0]:
            raise ValueError(
                f"dx must have shape (N, n) with N = len(t) = {len(t)}, got {dx.shape}"
            )
        if speed is not None:
            speed = np.asarray(speed, dtype=float).reshape(-1)
            if speed.shape != t.shape:
                raise ValueError(f"speed must have shape ({len(t)},), got {speed.shape}")
        N = len(t)
        res = BatchResult()
        res.events = []
        res.counters = self.counters
        res["t"] = t
        res["accepted"] = np.empty(N, dtype=bool)
        for name in INDICATOR_NAMES:
            if name == "alpha_norm" and speed is None:
                # no speed, no information: a read-only NaN view, not N floats of memory
                res[name] = np.broadcast_to(np.float64(np.nan), (N,))
            else:
                res[name] = np.empty(N, dtype=bool if name in ("alarm", "valid") else float)
        # Chunks that fit in cache, each carrying the state to the next: faster than
        # whole-array passes, and the work memory is bounded by the chunk.
        step = max(_BATCH_CHUNK, 8 * len(self._win))
        hist = None
        for i in range(0, N, step):
            j = min(i + step, N)
            out = {k: v[i:j] for k, v in res.items() if k != "t" and v.flags.writeable}
            hist = _batch(self, t[i:j], dx[i:j], None if speed is None else speed[i:j],
                          out, res.events, hist)
        if hist is not None:  # the window as the streaming path keeps it
            self._win = deque(zip(hist[0].tolist(), hist[1].tolist(), [0.0] * len(hist[0])))
            self._recompute()
        return res


def estimate_batch(t: np.ndarray, dx: np.ndarray, config: EstimatorConfig | None = None,
                   speed: np.ndarray | None = None) -> BatchResult:
    """Vectorised twin of :class:`TransientEstimator` over whole arrays.

    ``t`` shape (N,) in s, ``dx`` shape (N, n), ``speed`` shape (N,) in m/s or None.
    Returns a mapping from indicator name to an array of length N equal to the
    streaming results within 1e-9 relative (see :class:`BatchResult`).
    """
    return TransientEstimator(config).update_batch(t, dx, speed)


# ---------------------------------------------------------------------------------
# The batch twin. It avoids what is slow in numpy: np.cumsum (a sequential loop,
# about ten times an elementwise add), np.where and boolean indexing over whole
# arrays, and fresh temporaries. Rare cases (faults, resets, short windows) are
# found with one reduction or a search and handled on their rows only.
_BLOCK = 8  # rows per block of the blocked prefix sums


def _prefix_chunks(a: np.ndarray, K: int) -> None:
    """In place: inclusive prefix sums within every K-row chunk of each row of ``a``.

    ``a`` is C-contiguous with shape (q, F), F a multiple of K, K of ``_BLOCK``.
    Blocks of ``_BLOCK`` rows are summed with vector adds across all blocks at once,
    then each block gets the sum of the blocks before it in its chunk (a cumsum
    over block totals only): about twice as fast as ``np.cumsum``, whose loop is
    sequential, with rounding of the same size.
    """
    B = _BLOCK
    v = a.reshape(-1, B)
    for j in range(1, B):
        np.add(v[:, j], v[:, j - 1], out=v[:, j])
    if K > B:
        before = np.zeros((a.size // K, K // B))  # exclusive prefix of block totals
        np.cumsum(v[:, B - 1].reshape(-1, K // B)[:, :-1], axis=1, out=before[:, 1:])
        # one contiguous add (a broadcast over blocks of 8 would loop 8 at a time)
        a += np.repeat(before.reshape(-1), B).reshape(a.shape)


def _chunkwise(op, a: np.ndarray, per_chunk: np.ndarray, K: int, out: np.ndarray) -> None:
    """``out = op(a, per_chunk[row // K])`` without building the per-row array."""
    n = len(a)
    full = n // K
    if full:
        op(a[:full * K].reshape(full, K), per_chunk[:full, None],
           out=out[:full * K].reshape(full, K))
    if full * K < n:
        op(a[full * K:], per_chunk[full], out=out[full * K:])


def _first_at_least(x: np.ndarray, x0: float, thr: float) -> int:
    """First index i of the non-decreasing ``x`` with the float test ``x[i] - x0 >= thr``.

    A search on ``x0 + thr`` lands within a row of the answer (rounding of the sum);
    the answer is then fixed with the exact test the streaming path makes.
    """
    n = len(x)
    i = int(np.searchsorted(x, x0 + thr, side="left"))
    while i > 0 and x[i - 1] - x0 >= thr:
        i -= 1
    while i < n and not (x[i] - x0 >= thr):
        i += 1
    return i


def _window_starts(seg: np.ndarray, w: float, first: int = 0) -> np.ndarray:
    """``searchsorted(seg, seg - w, 'left')[first:]`` for a strictly increasing ``seg``.

    Searches every 64th row, steps the rows between by one (exact for steady
    sampling), verifies every row and searches again only where the step guess
    was wrong: the same answer as a full search at a fraction of its cost.
    """
    cut = seg[first:] - w
    n = len(cut)
    if n < 256:
        return np.searchsorted(seg, cut, side="left")
    i = np.arange(n)
    s = np.repeat(np.searchsorted(seg, cut[::64], side="left"), 64)[:n]
    s += i & 63
    i += first
    np.minimum(s, i, out=s)
    # s[i] is right iff seg[s] >= cut > seg[s - 1]; at s = 0, seg[-1] (the largest
    # stamp) fails the second test and that row is searched again: harmless
    ok = seg.take(s) >= cut
    ok &= seg.take(s - 1) < cut
    if not ok.all():
        bad = np.flatnonzero(~ok)
        s[bad] = np.searchsorted(seg, cut[bad], side="left")
    return s


def _window_sums(T: np.ndarray, L: np.ndarray, seg_starts: np.ndarray, s: np.ndarray,
                 k0: int):
    """Centred window sums over rows s[j]..k0+j (inclusive) for each new row j.

    Prefix sums restart every ``K`` rows (K >= 16 times the longest window), so
    rounding stays proportional to a chunk, not to the series. With one segment
    a chunk's origin is its middle stamp and mean log norm; with several
    (``seg_starts``: first rows of the segments, ascending, starting with 0) a
    row's origin is the first row of its chunk or of its segment, whichever is
    later, so the short windows after a reset are as exact as the streaming
    path's. A window spans at most two chunks; the older part is shifted into
    the newer part's origin.

    The increment sum for beta, ``sum (Y - c dt)^2 / dt``, is shifted by the
    chunk's mean rate ``c``, for the conditioning the streaming path gets from
    its own shift (beta is a small difference of sums), and its prefix restarts
    every ``Kq >= 2`` windows' rows: a positive sum over a whole chunk would
    cost beta digits. A window's increments in the older chunk are converted to
    the newer rate with ``(Y - cb d)^2/d = (Y - ca d)^2/d + (ca - cb) (2 Y -
    (ca + cb) d)``. A segment's first row has no increment. Windows next to a
    spike are summed from dyadic block sums (:func:`_range_sums`).

    Returns (n, nf, dxx, dxy, bnum): window counts (int and float), centred
    ``sum (x - mean)^2`` and ``sum (x - mean)(y - mean)``, and ``bnum = sum over
    the window's increments of (Y - a dt)^2 / dt`` with a the window's mean rate.
    """
    N = len(T)
    n = np.arange(k0 + 1, N + 1)
    n -= s
    nmax = int(n.max(initial=1))
    # K >= 16 windows: few windows cross a chunk boundary, and the rounding of a
    # window sum (about 12 eps (K/n)^3 of its centred value) stays near 1e-11.
    K = 64
    while K < 16 * nmax and K < N:
        K *= 2
    if K >= N:  # one chunk: pad to a block only
        K = -(-N // _BLOCK) * _BLOCK
    nch = -(-N // K)
    F = nch * K
    starts = np.arange(nch) * K
    if len(seg_starts) == 1:  # one origin a chunk (below)
        oi = None
    else:
        seg0 = np.repeat(seg_starts, np.diff(np.append(seg_starts, N)))
        oi = np.maximum(np.repeat(starts, K)[:N], seg0)  # origin row of each row

    W = np.empty((4, F))  # X, Y, XX, XY; prefix sums in place
    W[:, N:] = 0.0
    X, Y = W[0, :N], W[1, :N]
    if oi is None:
        # the origin of a chunk: its middle stamp and its mean log norm, so that
        # the centred values are small (a glitch at its first row, say, would
        # otherwise offset every y of the chunk and cost Dxy digits)
        c_t = T[np.minimum(starts + K // 2, N - 1)]
        with np.errstate(invalid="ignore"):
            c_l = np.add.reduceat(L, starts) / np.diff(np.append(starts, N))
        _chunkwise(np.subtract, T, c_t, K, X)
        _chunkwise(np.subtract, L, c_l, K, Y)
    else:
        np.subtract(T, T.take(oi), out=X)
        np.subtract(L, L.take(oi), out=Y)
    np.multiply(X, X, out=W[2, :N])
    np.multiply(X, Y, out=W[3, :N])
    # increments ending at each row; a segment's first row has none
    dT = np.empty(N)
    dL = np.empty(N)
    np.subtract(T[1:], T[:-1], out=dT[1:])
    np.subtract(L[1:], L[:-1], out=dL[1:])
    dT[seg_starts] = 0.0
    dL[seg_starts] = 0.0
    Kq = 8
    while Kq < 2 * nmax and Kq < N:
        Kq *= 2
    sub = np.arange(0, N, Kq)
    Fq = len(sub) * Kq
    # Q's prefix restarts every sub-chunk, so that it stays of the size of a
    # window's sum (a positive sum over 16 windows would cost beta a digit); row 1
    # is row 0 minus its sub-chunk's total: the sum over the rows after r
    PQ = np.empty((2, Fq))
    PQ[0, N:] = 0.0
    Q = PQ[0, :N]
    with np.errstate(divide="ignore", invalid="ignore"):
        if oi is None:  # one segment: the chunk's end points tell its mean rate
            ends = np.minimum(starts + K, N) - 1
            rate = (L[ends] - L[starts]) / (T[ends] - T[starts])
        else:
            rate = np.add.reduceat(dL, starts) / np.add.reduceat(dT, starts)
    rate[~np.isfinite(rate)] = 0.0
    _increments_q(dT, dL, rate, K, seg_starts, Q)
    _prefix_chunks(W, K)
    _prefix_chunks(PQ[:1], Kq)
    P2 = PQ.reshape(2, -1, Kq)
    np.subtract(P2[0], P2[0, :, -1:], out=P2[1])

    # exclusive prefix at s (rows s..k); a prefix that starts at a chunk's first
    # row is 0
    G = np.take(W, s - 1, axis=1)
    lo = np.searchsorted(s, starts, side="left")
    hi = np.searchsorted(s, starts, side="right")
    for a, b in zip(lo.tolist(), hi.tolist()):
        if b > a:
            G[:, a:b] = 0.0
    # windows whose start lies in the chunk before their own: rows starts[c]..
    # of chunk c up to the first whose s reaches starts[c] (s is non-decreasing)
    ci = np.concatenate([np.arange(max(int(starts[c]) - k0, 0), int(lo[c]))
                         for c in range(1, nch)] or [np.zeros(0, dtype=np.intp)])
    ci = ci.astype(np.intp)
    if len(ci):
        Gc = G[:, ci]
    sums = np.subtract(W[:, k0:N], G, out=G)
    sx, sy, sxx, sxy = sums
    # increments s+1..k: the prefix at k less the one at s or, when s lies in the
    # sub-chunk before k's, plus the sum over the rows after s in that sub-chunk
    e = np.repeat(sub - 1, Kq)[k0:N]  # last row before the newest row's sub-chunk
    idx = np.multiply(s <= e, Fq, dtype=np.intp)
    idx += s
    sq = PQ.reshape(-1).take(idx)
    np.subtract(PQ[0, k0:N], sq, out=sq)
    # a spike's increment elsewhere in the sub-chunk of s makes the prefixes
    # large and their difference inexact: such windows are summed directly below
    # An increment that dwarfs a window's (a spike) elsewhere in the sub-chunk of
    # s makes the prefixes large and their difference inexact: such windows are
    # summed from dyadic block sums instead, which take no differences.
    tot = P2[0, :, -1]
    if tot.max() > _CANCEL * sq.min():
        lost = np.flatnonzero(tot.take(s // Kq) > _CANCEL * sq)
        if len(lost):
            q = _increments_q(dT, dL, rate, K, seg_starts, np.empty(N))
            sq[lost] = _range_sums(q, s[lost] + 1, lost + (k0 + 1))
    if len(ci):
        kc = ci + k0
        sc = s[ci]
        ck = kc // K
        cs = sc // K
        a_end = (cs + 1) * K - 1  # last row of the older chunk
        ax, ay, axx, axy = W[:, a_end] - Gc
        bx, by, bxx, bxy = W[:, kc]
        na = (a_end - sc + 1).astype(float)
        if oi is None:  # older origin in the newer one
            dt = c_t[cs] - c_t[ck]
            dl = c_l[cs] - c_l[ck]
        else:
            dt = T[oi[sc]] - T[starts[ck]]
            dl = L[oi[sc]] - L[starts[ck]]
        # rows of the older chunk in the newer origin: x' = x + dt, y' = y + dl
        sx[ci] = bx + ax + na * dt
        sy[ci] = by + ay + na * dl
        sxx[ci] = bxx + axx + 2.0 * dt * ax + na * dt * dt
        sxy[ci] = bxy + axy + dt * ay + dl * ax + na * dt * dl
        ca, cb = rate[cs], rate[ck]
        sy_a = L[a_end] - L[sc]
        sd_a = T[a_end] - T[sc]
        sq[ci] += (ca - cb) * (2.0 * sy_a - (ca + cb) * sd_a)
    nf = n.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dxx = sx * sx
        dxx /= nf
        np.subtract(sxx, dxx, out=dxx)
        dxy = sx * sy
        dxy /= nf
        np.subtract(sxy, dxy, out=dxy)
        span = T.take(s)
        np.subtract(T[k0:], span, out=span)
        s_r = L.take(s)
        np.subtract(L[k0:], s_r, out=s_r)
        c_k = np.repeat(rate, K)[k0:N]  # the shift rate of each newest row
        c_k *= span
        s_r -= c_k
        s_r *= s_r
        s_r /= span
        bnum = np.subtract(sq, s_r, out=s_r)
    # windows far shorter than a chunk (filling after a reset, sparse data): their
    # origin would be up to K rows away, so sum them directly about their newest row
    short = np.flatnonzero(n * 64 <= K) if int(n.min()) * 64 <= K else ()
    if len(short):
        ks, ns = short + k0, n[short]
        tk, lk = T[ks], L[ks]
        with np.errstate(divide="ignore", invalid="ignore"):
            a_rate = (lk - L[s[short]]) / (tk - T[s[short]])
        zx = np.zeros(len(short))
        zy, zxx, zxy, zq = zx.copy(), zx.copy(), zx.copy(), zx.copy()
        for j in range(1, int(ns.max())):
            m = j < ns
            idx = np.where(m, ks - j, ks)
            xj = np.where(m, T[idx] - tk, 0.0)
            yj = np.where(m, L[idx] - lk, 0.0)
            zx += xj
            zy += yj
            zxx += xj * xj
            zxy += xj * yj
            nxt = np.minimum(idx + 1, N - 1)  # the increment idx -> idx + 1
            dtj = T[nxt] - T[idx]
            with np.errstate(divide="ignore", invalid="ignore"):
                rj = (L[nxt] - L[idx]) - a_rate * dtj
                zq += np.where(m, rj * rj / np.where(m, dtj, 1.0), 0.0)
        nsf = ns.astype(float)
        with np.errstate(divide="ignore", invalid="ignore"):
            dxx[short] = zxx - zx * zx / nsf
            dxy[short] = zxy - zx * zy / nsf
        bnum[short] = zq
    return n, nf, dxx, dxy, bnum


def _increments_q(dT: np.ndarray, dL: np.ndarray, rate: np.ndarray, K: int,
                  seg_starts: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``(dL - c dt)^2 / dt`` of each row's increment, c = its chunk's rate (0: none)."""
    _chunkwise(np.multiply, dT, rate, K, out)
    np.subtract(dL, out, out=out)
    np.multiply(out, out, out=out)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(out, dT, out=out)
    out[seg_starts] = 0.0
    return out


def _range_sums(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``q[lo:hi].sum()`` for each pair, from dyadic block sums (a segment tree).

    Each range is the sum of at most two blocks a level, never a difference of
    prefix sums, so a huge value outside a range costs it nothing; O(log n) per
    range.
    """
    out = np.zeros(len(lo))
    lo = lo.copy()
    hi = hi.copy()
    level = q
    while True:
        act = lo < hi
        if not act.any():
            return out
        m = np.flatnonzero(act & (lo & 1).astype(bool))
        out[m] += level[lo[m]]
        lo[m] += 1
        m = np.flatnonzero(act & (hi & 1).astype(bool))
        hi[m] -= 1
        out[m] += level[hi[m]]
        lo >>= 1
        hi >>= 1
        if len(level) % 2:
            level = np.append(level, 0.0)
        level = level[0::2] + level[1::2]


def _steps(tc: np.ndarray, t_prev: float | None) -> np.ndarray:
    """Stamp differences to the previous accepted stamp (NaN for the first ever)."""
    d = np.empty(len(tc))
    if len(tc):
        np.subtract(tc[1:], tc[:-1], out=d[1:])
        d[0] = tc[0] - t_prev if t_prev is not None else math.nan
    return d


def _step_range(d: np.ndarray) -> tuple[float, float]:
    """Smallest and largest stamp step, ignoring a first-ever sample's NaN."""
    lo, hi = (float(d[1:].min()), float(d[1:].max())) if len(d) > 1 else (math.inf, -math.inf)
    if len(d) and not math.isnan(d[0]):
        lo, hi = min(lo, float(d[0])), max(hi, float(d[0]))
    return lo, hi


_Hist = tuple[np.ndarray, np.ndarray]


def _batch(est: TransientEstimator, t: np.ndarray, dx: np.ndarray, sp: np.ndarray | None,
           out: dict[str, np.ndarray], events: list[AlarmEvent], hist: _Hist | None
           ) -> _Hist | None:
    """One vectorised chunk (shapes checked by update_batch), written into ``out``.

    ``hist`` is the window (stamps, log norms) the previous chunk left, or None to
    take it from the estimator; returns the window this chunk leaves (None: no
    change). The caller stores it in the estimator after the last chunk: the
    running sums need recomputing once per call, not once per chunk.
    """
    c = est.config
    N = len(t)
    cnt = est.counters
    cnt.received += N
    alarm_before = est._alarm.raised
    ndim = dx.shape[1]
    if (est._dim is not None and ndim != est._dim) or ndim == 0:
        n_ok = int(np.isfinite(t).sum())
        cnt.nonfinite_t += N - n_ok
        cnt.bad_length += n_ok
        _finish_empty(est, out)
        return hist
    lv = log_norm_batch(dx, est._p, out=out["log_norm"])
    # One reduction each finds out whether anything is non-finite (NaN propagates;
    # a finite sum that overflows only sends us to the exact test).
    if math.isfinite(np.add.reduce(t)) and not math.isnan(np.add.reduce(lv)):
        cand = None  # every row is a candidate
        tc = t
        n_ok = N
    else:
        ok_t = np.isfinite(t)
        ok = ~np.isnan(lv)
        ok &= ok_t
        n_ok = int(ok.sum())
        cnt.nonfinite_t += N - int(ok_t.sum())
        cnt.nonfinite_dx += int(ok_t.sum()) - n_ok
        cand = np.flatnonzero(ok)
        tc = t[cand]
        lv = lv[cand]

    # duplicates: compared with the previous *accepted* stamp, so iterate until stable
    min_dt = c.min_dt_s
    t_prev0 = est._t_prev
    d = _steps(tc, t_prev0)
    d_lo, d_hi = _step_range(d)
    if d_lo < min_dt:
        while True:
            dup = d >= 0.0
            dup &= d < min_dt
            if not dup.any():
                break
            keep = ~dup
            cand = np.arange(N)[keep] if cand is None else cand[keep]
            tc, lv = tc[keep], lv[keep]
            d = _steps(tc, t_prev0)
        d_lo, d_hi = _step_range(d)
    M = len(tc)
    cnt.duplicate_t += n_ok - M
    direct = cand is None  # every row accepted: compute into the output columns

    def dest(name: str) -> np.ndarray:
        return out[name] if direct else np.empty(M)

    if M == 0:
        _finish_empty(est, out)
        return hist
    if est._dim is None:
        est._dim = ndim
    cnt.accepted += M
    if lv.min() < est._log_eps:
        floored = lv < est._log_eps
        cnt.floored += int(floored.sum())
        lv[floored] = est._log_eps
    if d_lo >= 0.0 and d_hi <= c.max_gap_s:
        reset = np.zeros(0, dtype=np.intp)
    else:
        reset = np.flatnonzero((d < 0.0) | (d > c.max_gap_s))
        cnt.time_backwards += int((d[reset] < 0.0).sum())
        cnt.gap += int((d[reset] > c.max_gap_s).sum())
    if t_prev0 is None and (not len(reset) or reset[0] != 0):
        reset = np.concatenate([[0], reset]).astype(np.intp)

    # combined arrays: the carried window first (one segment), then the new rows
    if hist is None and est._win:
        rows = np.array(est._win, dtype=float).reshape(-1, 3)
        hist = (rows[:, 0], rows[:, 1])
    H = 0 if hist is None or (len(reset) and reset[0] == 0) else len(hist[0])
    if H:
        T = np.concatenate([hist[0], tc])
        L = np.concatenate([hist[1], lv])
        seg_starts = np.concatenate([[0], H + reset]).astype(np.intp)
    else:  # no history: the first row starts a segment (t_prev None, or a reset)
        T, L = tc, lv
        seg_starts = reset.astype(np.intp)
        if not len(seg_starts) or seg_starts[0] != 0:
            seg_starts = np.concatenate([[0], seg_starts]).astype(np.intp)
    alpha_inst = dest("alpha_inst")
    np.subtract(lv[1:], lv[:-1], out=alpha_inst[1:])
    alpha_inst[0] = lv[0] - est._l_prev
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha_inst /= d
    alpha_inst[reset] = np.nan

    # window starts and the first stamp of each new row's segment
    w = est._w
    seg_ends = np.append(seg_starts[1:], len(T))
    parts = []
    t_r0 = []
    for a, b in zip(seg_starts.tolist(), seg_ends.tolist()):
        first = max(H - a, 0)
        if b - a > first:
            parts.append(a + _window_starts(T[a:b], w, first))
            t_r0.append(est._t_r if a == 0 and H else float(T[a]))
    s = parts[0] if len(parts) == 1 else np.concatenate(parts)
    n, nf, dxx, dxy, bnum = _window_sums(T, L, seg_starts, s, H)
    n_min = int(n.min())
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        alpha = np.divide(dxy, dxx, out=dest("alpha"))
        if n_min < 2 or not dxx.min() > 0.0:
            alpha[(n < 2) | ~(dxx > 0.0)] = np.nan
        tiny = np.abs(alpha) < est._alpha_res
        if tiny.any():
            alpha[tiny] = 0.0
        np.maximum(bnum, 0.0, out=bnum)
        nf -= 2.0
        beta = np.divide(bnum, nf, out=dest("beta"))
        if n_min < 3:
            beta[n < 3] = np.nan
        j_risk = np.maximum(beta, est._beta_min, out=dest("j_risk"))  # NaN stays NaN
        np.divide(alpha * alpha, j_risk, out=j_risk)
        p_bound = np.multiply(j_risk, -est._half_h, out=dest("p_bound"))
        np.exp(p_bound, out=p_bound)
        p_bound[alpha > 0.0] = 1.0
        if n_min < 3:
            p_bound[n < 3] = np.nan

    # valid: window filled (min_samples, and window_s since the segment's first
    # stamp; elapsed time grows within a segment) and finite indicators
    filled = np.zeros(M, dtype=bool)
    n_need = max(c.min_samples, 3)
    seg_new = [max(a - H, 0) for a in seg_starts.tolist()]
    seg_new_end = seg_new[1:] + [M]
    for a, b, tr in zip(seg_new, seg_new_end, t_r0):
        i0 = a + _first_at_least(tc[a:b], tr, w)
        filled[i0:b] = True
    if n_min < n_need:
        filled &= n >= n_need
    valid = filled
    if not (math.isfinite(np.add.reduce(j_risk)) and math.isfinite(np.add.reduce(alpha_inst))):
        valid = filled & np.isfinite(j_risk) & np.isfinite(alpha_inst)
        cnt.nonfinite_indicator += int(filled.sum() - valid.sum())

    # running totals carried from before (blocked prefix sums: rounding of the
    # order of the streaming path's, relative 1e-16 per step)
    cum = est._cum
    Mp = -(-M // _BLOCK) * _BLOCK
    acc = np.empty((3, Mp))
    acc[:, M:] = 0.0
    d[reset] = 0.0  # never valid; their steps may be NaN or negative
    dv = np.multiply(d, valid, out=acc[0, :M])  # time steps counted
    np.multiply(dv, alpha > 0.0, out=acc[1, :M])  # ... with alpha > 0
    np.fmax(alpha, 0.0, out=acc[2, :M])  # fmax: NaN alpha counts 0
    acc[2, :M] *= dv
    acc[:, 0] += (cum.t_total, cum.t_pos, cum.cum)
    _prefix_chunks(acc, Mp)
    t_total, t_pos, cumi = acc[:, :M]
    freq = dest("instability_frequency")
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(t_pos, t_total, out=freq)
    freq[:int(np.searchsorted(t_total, 0.0, side="right"))] = 0.0  # no valid time yet
    cum.t_total, cum.t_pos, cum.cum = float(t_total[-1]), float(t_pos[-1]), float(cumi[-1])

    # alarm condition codes: 0 none, 1 amplitude, 2 growth, 3 risk
    code = np.zeros(M, dtype=np.int8)
    gate = lv > est._log_floor
    gate &= valid
    mode = c.growth_condition
    if mode != "alpha":
        r = p_bound > c.p_max
        r &= gate
    if mode in ("p_bound", "alpha_or_p_bound"):
        code[r] = 3
    if mode != "p_bound":
        g = alpha > c.alpha_threshold
        g &= r if mode == "alpha_and_p_bound" else gate
        code[g] = 2
    if est._log_limit < math.inf:
        code[lv > est._log_limit] = 1
    alarm = _alarm_batch(est, tc, code, events)

    # carry the state over as the streaming path would have left it
    last_s = int(s[-1])
    hist = (T[last_s:].copy(), L[last_s:].copy())
    est._t_r = t_r0[-1]
    est._t_prev = float(tc[-1])
    est._l_prev = float(lv[-1])

    cols = {"cumulative_instability": cumi}
    if not direct:
        cols.update({"log_norm": lv, "alpha_inst": alpha_inst, "alpha": alpha, "beta": beta,
                     "j_risk": j_risk, "p_bound": p_bound, "instability_frequency": freq})
    if "alpha_norm" in out:
        alpha_norm = np.full(M, np.nan)
        if sp is not None:
            spc = sp if cand is None else sp[cand]
            fin = np.isfinite(spc)
            cnt.nonfinite_speed += M - int(fin.sum())
            with np.errstate(invalid="ignore"):
                np.divide(alpha, np.maximum(spc, c.v_min), out=alpha_norm, where=fin)
        cols["alpha_norm"] = alpha_norm
    if direct:
        out["accepted"][:] = True
        for name, v in cols.items():
            out[name][:] = v
        out["alarm"][:] = alarm
        out["valid"][:] = valid
        return hist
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
    return hist


def _finish_empty(est: TransientEstimator, out: dict[str, np.ndarray]) -> None:
    """Fill the rows of a chunk without one accepted sample."""
    for name, col in out.items():
        if name == "alarm":
            col[:] = est._alarm.raised
        elif name in ("valid", "accepted"):
            col[:] = False
        else:
            col[:] = np.nan


_CAUSES = ("", "amplitude", "growth", "risk")


def _alarm_batch(est: TransientEstimator, tc: np.ndarray, code: np.ndarray,
                 events: list[AlarmEvent]) -> np.ndarray:
    """Run the alarm state machine over runs of the condition (loops over events only).

    A run of samples with the condition (or without it) raises (or clears) at its
    first sample whose stamp is ``hold_s`` (``clear_s``) after the run's start;
    runs that never get there cannot change the state, so only the qualifying
    runs are visited, in order.
    """
    c = est.config
    al = est._alarm
    M = len(tc)
    on = code > 0
    change = np.flatnonzero(on[1:] != on[:-1]) + 1
    rs = np.concatenate([[0], change])
    re = np.append(change, M)
    run_on = on[rs]
    start_t = tc[rs].copy()
    # a run continuing from before this batch starts when the streaming state says
    if run_on[0] and not al.raised and al.cond_since is not None:
        start_t[0] = al.cond_since
    if not run_on[0] and al.raised and al.clear_since is not None:
        start_t[0] = al.clear_since
    thr = np.where(run_on, c.hold_s, c.clear_s)
    # first index in each run with t - start >= thr
    first_ok = np.full(len(rs), -1, dtype=np.intp)
    if M < 2 or bool((tc[1:] > tc[:-1]).all()):
        # time increases through the chunk: one searchsorted per run
        with np.errstate(invalid="ignore"):
            i = np.searchsorted(tc, start_t + thr, side="left")
        # the float test the streaming path makes, one row either side of i
        i = np.minimum(i, re - 1)
        i = np.maximum(i, rs)
        ok = (tc[i] - start_t) >= thr
        prev_i = np.maximum(i - 1, rs)
        back = (prev_i < i) & ((tc[prev_i] - start_t) >= thr)
        i = np.where(back, prev_i, i)
        nxt = np.minimum(i + 1, re - 1)
        fwd = ~ok & (nxt > i) & ((tc[nxt] - start_t) >= thr)
        i = np.where(fwd, nxt, i)
        ok = ok | fwd | back
        first_ok[ok] = i[ok]
    else:
        run_id = np.repeat(np.arange(len(rs)), re - rs)
        elapsed_ok = (tc - start_t[run_id]) >= thr[run_id]
        ok_idx = np.flatnonzero(elapsed_ok)
        if len(ok_idx):
            rid = run_id[ok_idx]
            # rid is non-decreasing: a run's first qualifying row is where rid changes
            pos = np.flatnonzero(np.diff(rid, prepend=-1) != 0)
            first_ok[rid[pos]] = ok_idx[pos]
    # A qualifying run toggles the state iff its kind differs from the state,
    # which is the kind of the last toggling run: so the toggles are where the
    # kinds of the qualifying runs change (the state before counts as a kind).
    qual = np.flatnonzero(first_ok >= 0)
    kind = run_on[qual]
    before = np.empty(len(kind), dtype=bool)
    before[:1] = al.raised
    before[1:] = kind[:-1]
    toggles = qual[kind != before]
    state = np.empty(M, dtype=bool)
    raised = al.raised
    cause = al.cause
    since = 0  # the state is `raised` from row `since` on, until the next toggle
    for ri in toggles.tolist():
        i = int(first_ok[ri])
        state[since:i] = raised
        since, raised = i, not raised
        if raised:
            cause = _CAUSES[int(code[i])]
        events.append(AlarmEvent(float(tc[i]), "raised" if raised else "cleared", cause))
    state[since:] = raised
    last = len(rs) - 1
    toggled_in_last = bool(len(toggles)) and int(toggles[-1]) == last
    # the streaming state after the last sample: which run-timer is pending
    al.raised = raised
    al.cause = cause
    last_on = bool(run_on[last])
    lr_start = float(start_t[last])
    if raised:
        al.cond_since = None
        al.clear_since = None if (last_on or toggled_in_last) else lr_start
    else:
        al.clear_since = None
        al.cond_since = None if (not last_on or toggled_in_last) else lr_start
    return state
