"""The estimator's explicit state and the constants derived from its configuration.

Both paths take an :class:`EstimatorState` and a :class:`Params` and leave the
state as the other path would have (filterpy's ``predict``/``update`` on ``(x, P)``
and ``batch_filter`` looping them are the model): the streaming step changes it
sample by sample, the batch path chunk by chunk, so the two can be mixed.

Window notation (the streaming running sums): each window sample is ``(t, l, q, a,
v)`` with ``q = (Y - c dt)^2 / dt`` of the increment ending at it (the oldest
sample's ``q`` is unused) and ``a, v`` the slope and textbook slope variance of
the window ending at the sample before it (:mod:`.noise` pairs the window's slope
with its oldest entry's); ``x = t - t0``, ``y = l - l0`` are centred on the origin
``(t0, l0)``; ``sx, sy, sxx, sxy, syy`` are sums of ``x, y, x^2, x y, y^2`` and ``sq`` the sum
of ``q`` over the window's increments, shifted by the rate ``c``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

from ..config import EstimatorConfig
from ..interfaces import GrowthCondition
from .alarm import AlarmState, AlarmThresholds
from .lognorm import log_norm_fn
from .noise import NoiseParams
from .records import AlarmEvent, Counters
from .rules import Cumulative


@dataclass(frozen=True, slots=True)
class Params:
    """Constants of one configuration, computed once (log-domain thresholds)."""

    config: EstimatorConfig
    p: float
    log_norm: object  # dx -> ln ||dx||_p (lognorm.log_norm_fn)
    window_s: float
    log_eps: float
    beta_min: float
    alpha_res: float
    half_h: float
    min_dt: float
    max_gap: float
    late: float  # late_tolerance_s
    min_samples: int
    v_min: float
    settle_s: float  # after a phase change nothing alarms this long
    noise: NoiseParams  # what alpha_se uses (noise.slope_se_step)
    alarm: AlarmThresholds
    #: the thresholds of each phase with a floor of its own (phase_floors): its floor and
    #: the divergence limit over it; other phases use ``alarm``
    phase_alarm: dict = field(default_factory=dict)

    @classmethod
    def of(cls, c: EstimatorConfig) -> Params:
        alarm = AlarmThresholds(
            log_floor=math.log(c.amplitude_floor) if c.amplitude_floor > 0 else -math.inf,
            log_limit=c.log_limit, alpha_threshold=float(c.alpha_threshold),
            p_max=float(c.p_max), mode=GrowthCondition(c.growth_condition),
            hold_s=float(c.hold_s), clear_s=float(c.clear_s),
            settle_limit=bool(c.phase_settle_divergence),
            log_settle_limit=(math.log(c.phase_settle_limit) if c.phase_settle_limit > 0
                              else math.inf),
            log_warn=(math.log(c.warning_floor) if c.warning_sigma > 0
                      and c.warning_floor > 0 else (-math.inf if c.warning_sigma > 0
                                                    else math.inf)),
            warn_sigma=float(c.warning_sigma), warn_clear_s=c.warning_clear_s)
        return cls(
            config=c, p=float(c.p), log_norm=log_norm_fn(float(c.p)), window_s=float(c.window_s),
            log_eps=math.log(c.eps), beta_min=float(c.beta_min),
            alpha_res=float(c.alpha_resolution), half_h=0.5 * float(c.horizon_s),
            min_dt=float(c.min_dt_s), max_gap=float(c.max_gap_s),
            late=float(c.late_tolerance_s),
            min_samples=int(c.min_samples), v_min=float(c.v_min),
            settle_s=float(c.phase_settle_s),
            noise=NoiseParams(
                beta_min=float(c.beta_min), corr_s=float(c.noise_corr_s),
                pool_s=float(c.noise_pool_s),
                pool_w0=(min(float(c.window_s) / c.noise_pool_s, 1.0) if c.noise_pool_s > 0
                         else 1.0)),
            alarm=alarm,
            phase_alarm={name: dataclasses.replace(alarm, log_floor=math.log(floor),
                                                   log_limit=c.log_limit_at(floor))
                         for name, floor in c.floors_by_phase.items()},
        )


@dataclass(slots=True)
class EstimatorState:
    """Everything the estimator carries from one sample to the next (module docstring)."""

    counters: Counters = field(default_factory=Counters)
    events: list[AlarmEvent] = field(default_factory=list)
    dim: int | None = None  # length of dX, fixed by the first accepted sample
    t_prev: float | None = None  # the previous accepted stamp
    l_prev: float = 0.0  # its log norm
    alarm: AlarmState = field(default_factory=AlarmState)
    warning: AlarmState = field(default_factory=AlarmState)
    quiet_until: float = -math.inf  # growth ignored before this stamp (a phase change)
    last_change: float = -math.inf  # the stamp of the last phase change (settling or not)
    phase_pending: bool = False  # a phase change arrived: the next sample takes it
    phase_name: str | None = None  # the guidance phase in force (its floor: phase_floors)
    cum: Cumulative = field(default_factory=Cumulative)
    win: deque = field(default_factory=deque)  # (t, l, q) of the window's samples
    c: float = 0.0  # shift rate of the increment sum
    t0: float = 0.0  # origin of the centred sums
    l0: float = 0.0
    sx: float = 0.0
    sy: float = 0.0
    sxx: float = 0.0
    sxy: float = 0.0
    syy: float = 0.0
    sq: float = 0.0
    t_r: float = 0.0  # first stamp since the last reset
    since: int = 0  # updates since the last exact recomputation
    # the noise pool (inflation, weight, stamp of its last pair) of noise.pool_step
    pool: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    a_last: float = math.nan  # the previous sample's slope (NaN: not valid) and its
    v_last: float = math.nan  # textbook variance, which the next window entry carries

    def clear_window(self) -> None:
        """Empty the window and its sums (a reset keeps the alarm and the totals)."""
        self.win = deque()
        self.c = self.t0 = self.l0 = 0.0
        self.sx = self.sy = self.sxx = self.sxy = self.syy = self.sq = 0.0
        self.t_r = 0.0
        self.since = 0
        self.a_last = self.v_last = math.nan

    def new_phase(self, t: float, settle_s: float) -> bool:
        """Start a guidance phase at ``t``: the window restarts, growth is quiet a while.

        A change within ``phase_settle_s`` of the change before it (phases changing
        faster than that: a storm) starts nothing: the window goes on and the settling
        in force ends when it would have, so a run of changes is quiet for at most
        ``phase_settle_s`` from its first and the alarm applies after it, however long
        the storm lasts. Counted (``phase_unsettled``); returns whether it restarted.
        """
        before, self.last_change = self.last_change, t
        if not starts_settling(t, before, settle_s):
            self.counters.phase_unsettled += 1
            return False
        self.clear_window()
        self.t_prev = None
        self.quiet_until = t + settle_s
        return True

    def reset(self) -> None:
        """Forget everything but the counters and the phase: window, indicators, alarm."""
        self.clear_window()
        self.t_prev = None
        self.cum = Cumulative()
        self.alarm = AlarmState()
        self.warning = AlarmState()
        self.quiet_until = self.last_change = -math.inf
        self.pool = (math.nan, math.nan, math.nan)


def starts_settling(t: float, before: float, settle_s: float) -> bool:
    """Return whether a phase change at ``t`` starts a settling.

    Not within ``settle_s`` of the change before it (at ``before``): the rule of
    :meth:`EstimatorState.new_phase` and of the calibration's settle mask.
    """
    return not t - before < settle_s


def thresholds(s: EstimatorState, k: Params) -> AlarmThresholds:
    """Return what the alarm compares with now: the phase's floor and limit, or the default.

    The one rule of ``phase_floors``, on both paths: a phase listed there has its own
    amplitude floor and divergence limit; any other phase, and no phase yet, the
    configuration's ``amplitude_floor``.
    """
    if k.phase_alarm:
        return k.phase_alarm.get(s.phase_name, k.alarm)
    return k.alarm
