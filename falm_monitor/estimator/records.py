"""Records of the estimator: indicator names, per-sample indicators, counters, events.

One table (:data:`INDICATORS`) names every indicator with its kind and unit; the
CSV columns, the ``falm/indicators`` layout, the output bag and the status module
all read it. Modes and causes are enums (:class:`Cause`, :class:`Transition`,
:class:`~falm_monitor.interfaces.GrowthCondition`), so a rule compares members, not strings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from enum import Enum, IntEnum
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class IndicatorSpec:
    """One indicator: its name, whether it is a flag, its unit and meaning.

    ``kind``: the Python type of its value in :class:`Indicators` (bool for a flag).
    """

    name: str
    unit: str
    description: str
    flag: bool = False
    kind: type = float

    def __post_init__(self) -> None:
        if self.flag:
            object.__setattr__(self, "kind", bool)


#: Every indicator, in the order of CSV columns and of the indicators topic.
INDICATORS: tuple[IndicatorSpec, ...] = (
    IndicatorSpec("log_norm", "ln(dX units)", "ln max(||dX||_p, eps)"),
    IndicatorSpec("alpha_inst", "1/s", "finite difference of the log norm"),
    IndicatorSpec("alpha", "1/s", "least-squares slope of the log norm over the window"),
    IndicatorSpec("alpha_se", "1/s", "standard error of alpha (the early warning's yardstick)"),
    IndicatorSpec("alpha_norm", "1/m", "alpha / max(reference speed, v_min)"),
    IndicatorSpec("beta", "1/s", "diffusion variability of the log-norm increments"),
    IndicatorSpec("j_risk", "1/s", "alpha^2 / max(beta, beta_min) (eq:risk_metric)"),
    IndicatorSpec("p_bound", "", "Chernoff bound over horizon_s (eq:final_probability_bound)"),
    IndicatorSpec("instability_frequency", "", "fraction of valid time with alpha > 0"),
    IndicatorSpec("cumulative_instability", "", "integral of max(alpha, 0) dt"),
    IndicatorSpec("level", "", "0 nominal, 1 growth warning, 2 alarm (Level)", kind=int),
    IndicatorSpec("alarm", "", "the alarm is raised (level 2)", flag=True),
    IndicatorSpec("valid", "", "the window is filled and the indicators finite", flag=True),
)
INDICATOR_NAMES: tuple[str, ...] = tuple(s.name for s in INDICATORS)
#: The boolean indicators (flags); every other indicator is a float.
FLAG_NAMES: frozenset[str] = frozenset(s.name for s in INDICATORS if s.flag)
FLOAT_NAMES: tuple[str, ...] = tuple(s.name for s in INDICATORS if not s.flag)

#: Counters of :class:`Counters` that reject a sample (it makes no output).
REJECT_REASONS: tuple[str, ...] = ("nonfinite_t", "nonfinite_dx", "bad_length", "duplicate_t",
                                   "late_t")


class Cause(IntEnum):
    """What makes the alarm condition true on a sample; the value is its batch code.

    The priority when several hold is AMPLITUDE, then GROWTH, then RISK
    (:func:`falm_monitor.estimator.alarm.conditions`).
    """

    NONE = 0
    AMPLITUDE = 1  # ||dX|| above the divergence limit: diverged, whatever the growth
    GROWTH = 2  # alpha above alpha_threshold (above the amplitude floor)
    RISK = 3  # p_bound above p_max (above the amplitude floor)
    SIGNIFICANT = 4  # the early warning: alpha significantly positive (warning level only)

    @property
    def label(self) -> str:
        """The name used in events, summaries and logs ('' for NONE)."""
        return "" if self is Cause.NONE else self.name.lower()


class Transition(str, Enum):
    """Kind of an :class:`AlarmEvent` (compares equal to its value)."""

    RAISED = "raised"  # the alarm (level 2)
    CLEARED = "cleared"
    WARNING = "warning"  # the growth warning (level 1)
    WARNING_CLEARED = "warning_cleared"

    def __str__(self) -> str:
        return self.value


class Level(IntEnum):
    """How bad it is (``falm/level``; ``falm/alarm`` is ``level >= ALARM``)."""

    NOMINAL = 0
    WARNING = 1  # growth that is significant, not (yet) an alarm
    ALARM = 2  # growth above the amplitude floor, or divergence beyond the limit


#: the record of one sample, made from the table: ``t``, then each indicator in order
_IndicatorsRecord = NamedTuple("_IndicatorsRecord",
                               [("t", float), *((s.name, s.kind) for s in INDICATORS)])


class Indicators(_IndicatorsRecord):
    """The indicators of one accepted sample: ``t``, then :data:`INDICATORS` in order.

    A named tuple made from the table, so a field added there is a field here, in
    the CSV column's place. The hot path (``streaming.step``) builds it with
    ``tuple.__new__``, which checks no length: ``test/test_pipeline.py`` proves the
    record it builds has every field of the table, in order. ``alpha_norm`` is NaN
    when no speed was supplied; the others are finite whenever ``valid`` is true.
    Units: :data:`INDICATORS`.
    """

    __slots__ = ()

    def as_dict(self) -> dict[str, float | bool]:
        """``t`` and every indicator by name."""
        return dict(zip(self._fields, self))


@dataclass(frozen=True, slots=True)
class AlarmEvent:
    """A transition of the alarm at stamp ``t``.

    ``kind`` is a :class:`Transition` (equal to 'raised', 'cleared', 'warning' or
    'warning_cleared'); ``cause`` the label of the :class:`Cause` that raised it
    ('amplitude', 'growth', 'risk', 'significant'); a clearing event repeats the
    cause it ends.
    """

    t: float
    kind: Transition
    cause: str


@dataclass(slots=True)
class Counters:
    """What happened to the samples given to the estimator.

    ``received`` = ``accepted`` + the rejections (:data:`REJECT_REASONS`):

    * ``nonfinite_t``: time stamp NaN, infinite or not a real number;
    * ``nonfinite_dx``: an element of ``dx`` NaN, infinite or not a real number;
    * ``bad_length``: ``dx`` not of the length of the first accepted sample;
    * ``duplicate_t``: closer than ``min_dt_s`` after the previous accepted stamp;
    * ``late_t``: stamped before the previous accepted stamp, by at most
      ``late_tolerance_s`` (a message out of order).

    Counted on accepted samples: ``time_backwards`` and ``gap`` (the window was
    reset: a stamp further back than ``late_tolerance_s``, as after a bag loop
    or a simulation reset, or a pause longer than
    ``max_gap_s``), ``floored`` (``||dX|| < eps``, logged at ``ln eps``),
    ``nonfinite_speed`` (speed ignored, ``alpha_norm`` NaN),
    ``nonfinite_indicator`` (an indicator overflowed; the sample is not valid) and
    ``phase_unsettled`` (a guidance phase change within ``phase_settle_s`` of the one
    before it: it restarted nothing, so a storm of changes cannot keep the alarm quiet).
    """

    received: int = 0
    accepted: int = 0
    nonfinite_t: int = 0
    nonfinite_dx: int = 0
    bad_length: int = 0
    duplicate_t: int = 0
    late_t: int = 0
    time_backwards: int = 0
    gap: int = 0
    floored: int = 0
    nonfinite_speed: int = 0
    nonfinite_indicator: int = 0
    phase_unsettled: int = 0

    @property
    def rejected(self) -> int:
        """Samples that made no output."""
        return (self.nonfinite_t + self.nonfinite_dx + self.bad_length + self.duplicate_t
                + self.late_t)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def copy(self) -> Counters:
        return dataclasses.replace(self)


@dataclass(frozen=True)
class BatchResult(Mapping):
    """What the batch path returns: a read-only mapping of columns, events, counters.

    Keys: ``'t'``, ``'accepted'`` and each indicator name, arrays of shape (N,).
    Rows of rejected samples have ``accepted`` False, ``valid`` False and NaN
    indicators (``alarm`` holds the state it had). ``events`` lists the alarm
    transitions, oldest first; ``counters`` is a copy of the estimator's
    :class:`Counters` afterwards. Without a speed, ``alpha_norm`` is a read-only
    broadcast view of NaN (no memory); ``t`` is the input stamps themselves.
    """

    columns: dict[str, np.ndarray]
    events: list[AlarmEvent]
    counters: Counters
    #: ln of the amplitude floor in force at each row, with floors by phase (phase_floors;
    #: None: amplitude_floor on every row)
    log_floor: np.ndarray | None = None

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.columns)

    def __len__(self) -> int:
        return len(self.columns)
