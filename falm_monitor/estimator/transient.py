"""The estimator as an object: a state, its parameters, the streaming step and its batch twin.

:class:`TransientEstimator` is what the pipeline and the node use; it calls
:func:`.streaming.step` per sample and :func:`.batch.update_batch` on arrays,
which leave the state alike, so the two can be mixed (the replay feeds chunks).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..config import EstimatorConfig
from .batch import update_batch
from .records import AlarmEvent, BatchResult, Indicators
from .state import EstimatorState, Params
from .streaming import step


class TransientEstimator:
    """Streaming estimator of the empirical transient indicators (package docstring).

    ``update(t, dx, speed=None)`` costs O(1) per sample and returns an
    :class:`Indicators` for an accepted sample, or ``None`` for a rejected one
    (counted in :attr:`counters`). :meth:`update_batch` processes arrays with the
    vectorised twin and leaves the estimator in the state the streaming path
    would have reached, so the two can be mixed (the replay feeds chunks).

    The alarm and the warning are the state machines of :mod:`.alarm`. A window
    reset (time backwards, gap) does not clear the alarm by itself: the window
    must refill and show the perturbation back within the floor for ``clear_s``.
    """

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config if config is not None else EstimatorConfig()
        self.params = Params.of(self.config)
        self.state = EstimatorState()

    @property
    def counters(self):
        """The :class:`~.records.Counters` of every sample given so far."""
        return self.state.counters

    def update(self, t: float, dx: Sequence[float], speed: float | None = None
               ) -> Indicators | None:
        """Take one sample; return its indicators, or None if it was rejected.

        Args:
            t: time stamp in seconds.
            dx: the weighted perturbation vector (any sequence of real numbers).
            speed: optional reference speed in m/s for ``alpha_norm``.

        Never raises on bad data: every rejection is counted (:class:`Counters`).
        """
        return step(self.state, self.params, t, dx, speed)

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
        return update_batch(self.state, self.params, t, dx, speed)

    def reset(self) -> None:
        """Forget everything but the counters: window, cumulative indicators, alarm."""
        self.state.reset()

    def phase_change(self) -> None:
        """Take a guidance phase change, effective from the next sample.

        The window restarts there, and growth neither warns nor alarms for
        ``phase_settle_s``.
        """
        self.state.phase_pending = True

    def set_phase(self, name: str | None) -> None:
        """Name the guidance phase in force (its floor, ``phase_floors``), from the next sample.

        None: a phase with no name (an unreadable phase message): ``amplitude_floor``.
        """
        self.state.phase_name = name

    @property
    def alarm(self) -> bool:
        """Whether the alarm is raised now."""
        return self.state.alarm.raised

    @property
    def window_len(self) -> int:
        """Samples in the window now."""
        return len(self.state.win)

    def pop_events(self) -> list[AlarmEvent]:
        """Return the alarm transitions since the last call, oldest first."""
        ev, self.state.events = self.state.events, []
        return ev

    def running_sums(self) -> tuple[float, float, float, float, float]:
        """Return the running sums (Sx, Sy, Sxx, Sxy, Sq) in the shifted origin."""
        s = self.state
        return s.sx, s.sy, s.sxx, s.sxy, s.sq

    def exact_sums(self) -> tuple[float, float, float, float, float]:
        """Return the same sums recomputed exactly (``math.fsum``) from the window."""
        s = self.state
        xs = [e[0] - s.t0 for e in s.win]
        ys = [e[1] - s.l0 for e in s.win]
        qs = [e[2] for e in s.win]
        return (math.fsum(xs), math.fsum(ys), math.fsum(x * x for x in xs),
                math.fsum(x * y for x, y in zip(xs, ys)), math.fsum(qs[1:]))


def estimate_batch(t: np.ndarray, dx: np.ndarray, config: EstimatorConfig | None = None,
                   speed: np.ndarray | None = None) -> BatchResult:
    """Vectorised twin of :class:`TransientEstimator` over whole arrays.

    ``t`` shape (N,) in s, ``dx`` shape (N, n), ``speed`` shape (N,) in m/s or None.
    Returns a mapping from indicator name to an array of length N equal to the
    streaming results within 1e-9 relative (see :class:`BatchResult`).
    """
    return TransientEstimator(config).update_batch(t, dx, speed)
