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
  smaller than ``alpha_resolution`` reads as 0;
* ``alpha_se``: alpha's standard error over the window, inflated for correlated
  residuals by the slopes' own measured spread (:mod:`.noise`), what the early
  warning compares alpha with;
* ``beta``: estimate of ``b`` in ``Var(Y_i) = b dt_i`` for the increments
  ``Y_i = l_i - l_{i-1}`` in the window (``eq:var_Y_new``);
* ``alpha_norm`` ``alpha / max(speed, v_min)`` when a speed is supplied;
* ``j_risk`` ``alpha^2 / max(beta, beta_min)`` (``eq:risk_metric``);
* ``p_bound`` Chernoff bound ``exp(-alpha^2 H / (2 max(beta, beta_min)))`` over
  ``H = horizon_s`` for ``alpha <= 0`` and 1 for ``alpha > 0``
  (``eq:final_probability_bound`` and the sign rule of theory.md section 3);
* ``instability_frequency`` and ``cumulative_instability``;
* ``level`` (0 nominal, 1 warning, 2 alarm), ``alarm`` (level 2) and ``valid``:
  :mod:`.alarm` and ``doc/alarm.md``.

Window membership: sample ``i`` is in the window of sample ``k`` when
``t_i >= t_k - window_s`` (and no reset lies between them).

Layout: :mod:`.records` (names, records, enums), :mod:`.lognorm`, :mod:`.rules`
(every rule once, scalar and batch side by side), :mod:`.alarm` (the alarm's
conditions and state machines, likewise), :mod:`.state` (the explicit
state both paths take), :mod:`.streaming` (the O(1) step and
:class:`TransientEstimator`), :mod:`.sums` (the batch window sums) and
:mod:`.batch` (the batch path). Bad input is never an exception from
:meth:`TransientEstimator.update`: each fault has a counter (:class:`Counters`).
"""

from ..interfaces import GrowthCondition
from .batch import update_batch
from .lognorm import log_norm_batch, log_norm_fn
from .records import (
    FLAG_NAMES,
    FLOAT_NAMES,
    INDICATOR_NAMES,
    INDICATORS,
    REJECT_REASONS,
    AlarmEvent,
    BatchResult,
    Cause,
    Counters,
    Indicators,
    IndicatorSpec,
    Transition,
)
from .state import EstimatorState, Params
from .streaming import step
from .transient import TransientEstimator, estimate_batch

__all__ = [
    "FLAG_NAMES", "FLOAT_NAMES", "INDICATORS", "INDICATOR_NAMES", "REJECT_REASONS",
    "AlarmEvent", "BatchResult", "Cause", "Counters", "EstimatorState", "GrowthCondition",
    "IndicatorSpec", "Indicators", "Params", "TransientEstimator", "Transition",
    "estimate_batch", "log_norm_batch", "log_norm_fn", "step", "update_batch",
]
