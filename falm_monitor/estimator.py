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
cannot drift: amortised O(1), and rare enough to stay out of the p99 latency.
The batch twin computes the same sums with chunked prefix sums whose origins move
with the chunk, so it keeps 1e-9 parity on series of any length (a global
``cumsum`` does not: its rounding grows with the series). The increment sum of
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


def log_norm_batch(dx: np.ndarray, p: float) -> np.ndarray:
    """Row-wise ln ||dx||_p of an (N, n) array, exact in the log domain.

    Rows whose norm would overflow or underflow are rescaled by their largest
    element; an all-zero row gives -inf. Rows with non-finite values give NaN.
    """
    dx = np.asarray(dx, dtype=float)
    ncol = dx.shape[1]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        if p == 2.0:  # column by column: the streaming path's order (see _norm_fn)
            s = dx[:, 0] * dx[:, 0] if ncol else np.zeros(len(dx))
            for j in range(1, ncol):
                s = s + dx[:, j] * dx[:, j]
            out = 0.5 * np.log(s)
            bad = ~(np.isfinite(out) & (s > 1e-290))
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
            out = np.log(r)
            bad = ~(np.isfinite(out) & (r > 1e-290))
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
        if win[0][0] < cut:
            t0, l0 = self._t0, self._l0
            while win[0][0] < cut:
                to, lo, _ = win.popleft()
                xo = to - t0
                yo = lo - l0
                self._sx -= xo
                self._sy -= yo
                self._sxx -= xo * xo
                self._sxy -= xo * yo
                self._sq -= win[0][2]
        self._t_prev = t
        self._l_prev = lv
        n = len(win)
        self._since += 1
        if self._since >= 2 * n and self._since >= _RECOMPUTE_MIN:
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
        # Chunks that fit in cache, each carrying the state to the next: faster than
        # whole-array passes, and memory stays bounded by the chunk, not the series.
        step = max(_BATCH_CHUNK, 8 * len(self._win))
        if len(t) <= step:
            return _batch(self, t, dx, speed)
        res = BatchResult()
        res.events = []
        res.counters = self.counters
        for i in range(0, len(t), step):
            part = _batch(self, t[i:i + step], dx[i:i + step],
                          None if speed is None else speed[i:i + step])
            if not res:
                for k, v in part.items():
                    res[k] = np.empty(len(t), dtype=v.dtype)
            for k, v in part.items():
                res[k][i:i + step] = v
            res.events.extend(part.events)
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
def _window_starts(seg: np.ndarray, w: float) -> np.ndarray:
    """``searchsorted(seg, seg - w, 'left')`` for a strictly increasing ``seg``.

    Searches every 64th row, steps the rows between by one (exact for steady
    sampling), verifies every row and searches again only where the step guess
    was wrong: the same answer as a full search at a fraction of its cost.
    """
    n = len(seg)
    cut = seg - w
    if n < 256:
        return np.searchsorted(seg, cut, side="left")
    j = np.arange(n)
    base = np.searchsorted(seg, cut[::64], side="left")
    s = np.minimum(np.repeat(base, 64)[:n] + (j & 63), j)
    ok = seg.take(s) >= cut
    below = s > 0
    ok[below] &= seg.take(s[below] - 1) < cut[below]
    if not ok.all():
        bad = np.flatnonzero(~ok)
        s[bad] = np.searchsorted(seg, cut[bad], side="left")
    return s


def _increment_sums(T: np.ndarray, L: np.ndarray, dT: np.ndarray, dL: np.ndarray,
                    inc: np.ndarray, s: np.ndarray, k: np.ndarray, nmax: int) -> np.ndarray:
    """``sum (Y_i - a dt_i)^2 / dt_i`` over the increments s+1..k of each window.

    ``a`` is the window's mean rate. The sum is kept as ``sum (Y - c dt)^2 / dt``
    with ``c`` the mean rate of a chunk of at least two windows (so ``c`` stays
    near the local rate and the final difference stays well conditioned, as in the
    streaming path) and converted to ``a`` at the end; a window spans at most two
    such chunks, whose rates are reconciled with
    ``(Y - cB d)^2/d = (Y - cA d)^2/d + 2 (cA - cB)(Y - cA d) + (cA - cB)^2 d``.
    """
    N = len(T)
    k0 = int(k[0]) if len(k) else N
    Kq = 4
    while Kq < 2 * nmax and Kq < N:
        Kq *= 2
    nq = -(-N // Kq)
    starts = np.arange(nq) * Kq
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = np.add.reduceat(dL, starts) / np.add.reduceat(dT, starts)
    rate = np.where(np.isfinite(rate), rate, 0.0)
    c_row = np.repeat(rate, Kq)[:N]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = dL - c_row * dT
        Q = np.where(inc, r * r / np.where(inc, dT, 1.0), 0.0)
    pad = nq * Kq - N
    buf = np.zeros((nq, Kq + 1))
    buf[:, 1:] = (np.concatenate([Q, np.zeros(pad)]) if pad else Q).reshape(nq, Kq)
    np.cumsum(buf[:, 1:], axis=1, out=buf[:, 1:])
    flat = buf.reshape(-1)
    ck = k // Kq
    cs = s // Kq
    # rows s+1..k of one chunk: incl[k] - incl[s]
    sq = flat[k + ck + 1] - flat[s + cs + 1]
    cross = np.flatnonzero(cs != ck)
    if len(cross):
        sc, kc = s[cross], k[cross]
        a_end = (cs[cross] + 1) * Kq - 1
        part_a = flat[a_end + cs[cross] + 1] - flat[sc + cs[cross] + 1]  # rows s+1..a_end
        part_b = flat[kc + ck[cross] + 1] - flat[ck[cross] * Kq + ck[cross]]
        ca, cb = rate[cs[cross]], rate[ck[cross]]
        dc = ca - cb
        sy_a = L[a_end] - L[sc]
        sd_a = T[a_end] - T[sc]
        sq[cross] = part_b + part_a + 2.0 * dc * (sy_a - ca * sd_a) + dc * dc * sd_a
    span = T[k0:] - T[s]  # k runs k0..N-1: slices, not gathers
    with np.errstate(divide="ignore", invalid="ignore"):
        s_r = (L[k0:] - L[s]) - c_row[k0:] * span
        return sq - s_r * s_r / span


def _window_sums(T: np.ndarray, L: np.ndarray, R: np.ndarray, s: np.ndarray, k0: int,
                 seg0: np.ndarray | None):
    """Centred window sums over rows s[j]..k0+j (inclusive) for each new row j.

    Prefix sums restart every ``K`` rows (K >= 16 times the longest window). A
    row's origin is the first row of its chunk or of its segment (``seg0``: index
    of the segment's first row; None: one segment), whichever is later, so
    rounding stays proportional to a chunk, not to the series, and the short
    windows after a reset are as exact as the streaming path's. The increment
    sum for beta is shifted by the chunk's mean rate ``c``,
    ``sum (Y - c dt)^2 / dt``, for the conditioning the streaming path gets from
    its own shift. A window spans at most two chunks; the older part is shifted
    into the newer part's origin and rate. ``R`` flags rows that start a segment
    (their increment is not one). Returns (n, dxx, dxy, bnum) with
    ``bnum = sum over the window's increments of (Y - a dt)^2 / dt``, a = mean rate.
    """
    N = len(T)
    k = np.arange(k0, N)
    n = k - s + 1
    # K >= 16 windows: few windows cross a chunk boundary, and the rounding of a
    # window sum (about 12 eps (K/n)^3 of its centred value) stays near 1e-11.
    K = 64
    while K < 16 * int(n.max(initial=1)) and K < N:
        K *= 2
    nch = -(-N // K)
    pad = nch * K - N
    starts = np.arange(nch) * K
    c_t = T[starts]
    c_l = L[starts]
    if seg0 is None:  # one segment: every row's origin is its chunk's first row
        o_t = np.repeat(c_t, K)[:N]
        o_l = np.repeat(c_l, K)[:N]
    else:
        oi = np.maximum(np.repeat(starts, K)[:N], seg0)  # origin row of each row
        o_t = T[oi]
        o_l = L[oi]
    # increments ending at each row (none at a segment's first row)
    dT = np.empty(N)
    dL = np.empty(N)
    dT[0] = dL[0] = 0.0
    np.subtract(T[1:], T[:-1], out=dT[1:])
    np.subtract(L[1:], L[:-1], out=dL[1:])
    inc = ~R
    inc[0] = False
    dT = np.where(inc, dT, 0.0)
    dL = np.where(inc, dL, 0.0)

    def pad2(a: np.ndarray) -> np.ndarray:
        if pad:
            a = np.concatenate([a, np.zeros(pad)])
        return a.reshape(nch, K)

    # one cumsum per quantity into rows with a leading zero: for row r of chunk c,
    # the exclusive prefix sits at flat index r + c and the inclusive one at r + c + 1
    buf = np.zeros((4, nch, K + 1))
    X = buf[0, :, 1:]
    X[...] = pad2(T - o_t)
    Y = buf[1, :, 1:]
    Y[...] = pad2(L - o_l)
    np.multiply(X, X, out=buf[2, :, 1:])
    np.multiply(X, Y, out=buf[3, :, 1:])
    np.cumsum(buf[:, :, 1:], axis=2, out=buf[:, :, 1:])
    flat = buf.reshape(4, -1)
    ck = k // K
    cs = s // K
    cross = cs != ck
    ex_s = s + cs
    in_k = k + ck + 1
    # same chunk: rows s..k = incl[k] - excl[s]; crossing windows are fixed below
    sums = np.take(flat, in_k, axis=1) - np.take(flat, ex_s, axis=1)
    sx, sy, sxx, sxy = sums
    if cross.any():
        ci = np.flatnonzero(cross)
        sc = s[ci]
        a_end = (cs[ci] + 1) * K - 1  # last row of the older chunk
        ax, ay, axx, axy = (np.take(flat, a_end + cs[ci] + 1, axis=1)
                            - np.take(flat, ex_s[ci], axis=1))
        bx, by, bxx, bxy = (np.take(flat, in_k[ci], axis=1)
                            - np.take(flat, ck[ci] * K + ck[ci], axis=1))
        na = (a_end - sc + 1).astype(float)
        dt = o_t[sc] - c_t[ck[ci]]  # older origin in the newer one
        dl = o_l[sc] - c_l[ck[ci]]
        # rows of the older chunk in the newer origin: x' = x + dt, y' = y + dl
        sx[ci] = bx + ax + na * dt
        sy[ci] = by + ay + na * dl
        sxx[ci] = bxx + axx + 2.0 * dt * ax + na * dt * dt
        sxy[ci] = bxy + axy + dt * ay + dl * ax + na * dt * dl
    nf = n.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dxx = sxx - sx * sx / nf
        dxy = sxy - sx * sy / nf
    bnum = _increment_sums(T, L, dT, dL, inc, s, k, int(n.max(initial=1)))
    # windows far shorter than a chunk (filling after a reset, sparse data): their
    # origin would be up to K rows away, so sum them directly about their newest row
    short = np.flatnonzero(n * 64 <= K)
    if len(short):
        ks, ns = k[short], n[short]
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
    return n, dxx, dxy, bnum


def _batch(est: TransientEstimator, t: np.ndarray, dx: np.ndarray, sp: np.ndarray | None
           ) -> BatchResult:
    """One vectorised chunk (shapes already checked by update_batch)."""
    c = est.config
    N = len(t)
    cnt = est.counters
    cnt.received += N
    alarm_before = est._alarm.raised
    res = BatchResult()
    res.events = []
    res.counters = cnt
    accepted = np.zeros(N, dtype=bool)

    ok_t = np.isfinite(t)
    cnt.nonfinite_t += int(N - ok_t.sum())
    ndim = dx.shape[1]
    if (est._dim is not None and ndim != est._dim) or ndim == 0:
        cnt.bad_length += int(ok_t.sum())
        cand = np.zeros(0, dtype=np.intp)
        lv_all = np.zeros(0)
    else:
        lv_all = log_norm_batch(dx, est._p)
        ok_dx = ~np.isnan(lv_all)
        cnt.nonfinite_dx += int((ok_t & ~ok_dx).sum())
        cand = np.flatnonzero(ok_t & ok_dx)

    # duplicates: compared with the previous *accepted* stamp, so iterate until stable
    tc = t[cand]
    min_dt = c.min_dt_s
    t_prev0 = est._t_prev
    while len(cand):
        prev = np.empty(len(tc))
        prev[1:] = tc[:-1]
        prev[0] = t_prev0 if t_prev0 is not None else np.nan
        d = tc - prev
        dup = (d >= 0.0) & (d < min_dt)
        if not dup.any():
            break
        keep = ~dup
        cand, tc = cand[keep], tc[keep]
    n_ok = int((ok_t & ~np.isnan(lv_all)).sum()) if len(lv_all) else 0
    cnt.duplicate_t += n_ok - len(cand)

    M = len(cand)
    if M == 0:
        _finish_empty(est, res, t, accepted)
        return res
    if est._dim is None:
        est._dim = ndim
    cnt.accepted += M
    accepted[cand] = True
    lv = lv_all[cand]
    floored = lv < est._log_eps
    cnt.floored += int(floored.sum())
    lv = np.where(floored, est._log_eps, lv)
    if t_prev0 is None:
        d = np.empty(M)
        d[0] = np.nan
        d[1:] = np.diff(tc)
    else:
        d = np.diff(tc, prepend=t_prev0)
    back = d < 0.0
    gap = d > c.max_gap_s
    reset = back | gap
    if t_prev0 is None:
        reset[0] = True
    cnt.time_backwards += int(back.sum())
    cnt.gap += int(gap.sum())

    # combined arrays: the carried window first (one segment), then the new rows
    H = len(est._win)
    if H and not reset[0]:
        hist = np.array(est._win, dtype=float).reshape(H, 3)
    else:
        hist = np.zeros((0, 3))
        H = 0
    T = np.concatenate([hist[:, 0], tc])
    L = np.concatenate([hist[:, 1], lv])
    l_prev = np.empty(M)
    l_prev[1:] = lv[:-1]
    l_prev[0] = est._l_prev
    with np.errstate(divide="ignore", invalid="ignore"):
        y_inc = lv - l_prev
        alpha_inst = np.where(reset, np.nan, y_inc / d)
    R = np.concatenate([np.zeros(H, dtype=bool), reset])
    if H:
        R[0] = True
    seg_starts = np.flatnonzero(R)
    seg_ends = np.append(seg_starts[1:], len(T))
    s = np.empty(len(T), dtype=np.intp)
    t_r = np.empty(len(T))
    w = est._w
    for a, b in zip(seg_starts, seg_ends):
        seg = T[a:b]
        s[a:b] = a + _window_starts(seg, w)
        t_r[a:b] = seg[0]
    if H:
        t_r[: seg_ends[0]] = est._t_r
    sk = s[H:]
    seg0 = None
    if len(seg_starts) > 1:
        seg0 = np.maximum.accumulate(np.where(R, np.arange(len(T)), 0))
    n, dxx, dxy, bnum = _window_sums(T, L, R, sk, H, seg0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        alpha = np.where((n >= 2) & (dxx > 0.0), dxy / dxx, np.nan)
        alpha[np.abs(alpha) < est._alpha_res] = 0.0
        beta = np.where(n >= 3, np.maximum(bnum, 0.0) / (n - 2), np.nan)
        bf = np.maximum(beta, est._beta_min)
        j_risk = alpha * alpha / bf
        p_bound = np.where(alpha > 0.0, 1.0, np.exp(-j_risk * est._half_h))
    p_bound = np.where(n >= 3, p_bound, np.nan)
    j_risk = np.where(n >= 3, j_risk, np.nan)
    filled = (n >= c.min_samples) & (n >= 3) & (tc - t_r[H:] >= w)
    finite = np.isfinite(j_risk) & np.isfinite(alpha_inst)
    valid = filled & finite
    cnt.nonfinite_indicator += int((filled & ~finite).sum())

    cum = est._cum
    dv = np.where(valid, d, 0.0)
    pos = valid & (alpha > 0.0)
    # running totals carried from before; the rounding order differs from the
    # streaming path's by one association only (relative 1e-16)
    t_total = np.cumsum(dv)
    t_total += cum.t_total
    dp = np.where(pos, d, 0.0)
    t_pos = np.cumsum(dp)
    t_pos += cum.t_pos
    dp = np.where(pos, alpha * d, 0.0)
    cumi = np.cumsum(dp)
    cumi += cum.cum
    with np.errstate(divide="ignore", invalid="ignore"):
        freq = np.where(t_total > 0.0, t_pos / t_total, 0.0)
    cum.t_total, cum.t_pos, cum.cum = float(t_total[-1]), float(t_pos[-1]), float(cumi[-1])

    alpha_norm = np.full(M, np.nan)
    if sp is not None:
        spc = sp[cand]
        fin = np.isfinite(spc)
        cnt.nonfinite_speed += int((~fin).sum())
        alpha_norm = np.where(fin, alpha / np.maximum(np.where(fin, spc, 1.0), c.v_min), np.nan)

    # alarm condition codes: 0 none, 1 amplitude, 2 growth, 3 risk
    code = np.zeros(M, dtype=np.int8)
    gate = valid & (lv > est._log_floor)
    g = alpha > c.alpha_threshold
    r = p_bound > c.p_max
    mode = c.growth_condition
    if mode == "alpha":
        code[gate & g] = 2
    elif mode == "p_bound":
        code[gate & r] = 3
    elif mode == "alpha_or_p_bound":
        code[gate & r] = 3
        code[gate & g] = 2
    else:
        code[gate & g & r] = 2
    code[lv > est._log_limit] = 1
    alarm = _alarm_batch(est, tc, code, res.events)

    # carry the state over as the streaming path would have left it
    last_s = int(s[-1])
    est._win = deque(zip(T[last_s:].tolist(), L[last_s:].tolist(), [0.0] * (len(T) - last_s)))
    est._t_r = float(t_r[-1])
    est._recompute()
    est._t_prev = float(tc[-1])
    est._l_prev = float(lv[-1])

    all_in = M == N

    def put(vals: np.ndarray) -> np.ndarray:
        if all_in:
            return vals
        col = np.full(N, np.nan)
        col[cand] = vals
        return col

    res["t"] = t
    res["accepted"] = accepted
    res["log_norm"] = put(lv)
    res["alpha_inst"] = put(alpha_inst)
    res["alpha"] = put(alpha)
    res["alpha_norm"] = put(alpha_norm)
    res["beta"] = put(beta)
    res["j_risk"] = put(j_risk)
    res["p_bound"] = put(p_bound)
    res["instability_frequency"] = put(freq)
    res["cumulative_instability"] = put(cumi)
    # alarm of rejected rows: the state the alarm had then (forward fill)
    if all_in:
        res["alarm"] = alarm
        res["valid"] = valid
    else:
        idx = np.searchsorted(cand, np.arange(N), side="right") - 1
        res["alarm"] = np.where(idx >= 0, alarm[np.maximum(idx, 0)], alarm_before)
        vcol = np.zeros(N, dtype=bool)
        vcol[cand] = valid
        res["valid"] = vcol
    return res


def _finish_empty(est, res, t, accepted) -> None:
    res["t"] = t
    res["accepted"] = accepted
    for name in INDICATOR_NAMES:
        if name == "alarm":
            res[name] = np.full(len(t), est._alarm.raised)
        elif name == "valid":
            res[name] = np.zeros(len(t), dtype=bool)
        else:
            res[name] = np.full(len(t), np.nan)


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
    toggles = np.zeros(M, dtype=np.int8)
    raised = al.raised
    cause = al.cause
    for ri in np.flatnonzero(first_ok >= 0):
        i = int(first_ok[ri])
        if run_on[ri] and not raised:
            raised = True
            cause = _CAUSES[int(code[i])]
            toggles[i] = 1
            events.append(AlarmEvent(float(tc[i]), "raised", cause))
        elif not run_on[ri] and raised:
            raised = False
            toggles[i] = -1
            events.append(AlarmEvent(float(tc[i]), "cleared", cause))
    state = (int(al.raised) + np.cumsum(toggles)) > 0
    # the streaming state after the last sample
    last = len(rs) - 1
    al.raised = raised
    al.cause = cause
    last_on = bool(run_on[last])
    # which run-timer is pending after the batch
    lr_start = float(start_t[last])
    toggled_in_last = bool((toggles[rs[last]:] != 0).any())
    if raised:
        al.cond_since = None
        al.clear_since = None if (last_on or toggled_in_last) else lr_start
    else:
        al.clear_since = None
        al.cond_since = None if (not last_on or toggled_in_last) else lr_start
    return state
