"""The node's /diagnostics: a steady-clock timer, the report built, one status published.

The content is ROS-free (:class:`~falm_monitor.core.result.DiagnosticsReport`,
formatted by :func:`~falm_monitor.core.status.diagnostic_values`); this mixin only
gathers what the node measured of its inputs and publishes. On the steady clock, so
a node whose sim time stopped still reports, and goes STALE.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import replace

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType

from ..core.result import DiagnosticsReport, InputFigures
from ..core.status import STALE, diagnostic_values, loss_fraction, monitor_status
from .interfaces import sum_counts


class DiagnosticsMixin:
    """/diagnostics of the monitor node (a mixin of :class:`~.node._Monitor`)."""

    def _create_diagnostics(self) -> None:
        """/diagnostics from construction on, on the steady clock.

        A supervisor hears a lifecycle node that is not active (a heartbeat saying
        so), and a node whose sim time stopped still reports, and goes STALE.
        """
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_name = f"{self.get_fully_qualified_name()}: transient"
        self._diag_timer = self.create_timer(
            self.get_parameter("diagnostics_period_s").value, self._publish_diagnostics,
            clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _heartbeat(self) -> DiagnosticStatus:
        """Return the status of a node that is not monitoring (a lifecycle node not active)."""
        state = "unconfigured"
        with contextlib.suppress(AttributeError, IndexError, TypeError):
            state = self._state_machine.current_state[1]
        return DiagnosticStatus(level=bytes([STALE]), name=self._diag_name,
                                message=f"lifecycle state {state}: not monitoring",
                                hardware_id=self.get_fully_qualified_name(),
                                values=[KeyValue(key="lifecycle_state", value=state)])

    def executed_by(self, name: str) -> None:
        """Say which executor spins the node (its /diagnostics 'executor' value)."""
        self.executor_name = name

    def _publish_diagnostics(self) -> None:
        if not self._active or self.pipeline is None or self._rates is None:
            arr = DiagnosticArray(status=[self._heartbeat()])
            arr.header.stamp = self.get_clock().now().to_msg()
            self._diag_pub.publish(arr)
            return
        now = self._now_s()
        pipe = self.pipeline
        if pipe.state.held.queue:  # inputs silent: the held states whose wait ran out
            self._emit(pipe.tick(now))
        wall = time.perf_counter()
        ages = {k: None if v is None else wall - v for k, v in self._last_rx.items()}
        since_sample = (None if ages["state"] is None else
                        wall - (self._last_sample_rx if self._last_sample_rx is not None
                                else self._started))
        dropped = {k: self._rates[k].dropped for k in self._rates}
        reason = ("no_tf2_msgs" if self._no_tf2 and pipe.state.last_reason in
                  ("frame_mismatch", "no_transform") else pipe.state.last_reason)
        lost = {}
        for role, rate in self._rates.items():  # this period's share of messages lost
            # by the stamps' gaps (a queue overflowed here) or by the middleware's own
            # count (message_lost: lost before the queue), whichever saw more
            r0, d0, m0 = self._rate_marks.get(role, (0, 0, 0))
            m = self._lost.get(role, 0)
            lost[role] = loss_fraction(rate.received - r0, max(rate.dropped - d0, m - m0))
            self._rate_marks[role] = (rate.received, rate.dropped, m)
        busy = self._busy_s / max(wall - self._busy_since, 1e-9)
        self._busy_s, self._busy_since = 0.0, wall
        st = monitor_status(self.config, self._last, pipe.state.estimator.alarm, ages["state"],
                            ages["reference"], reason, pipe.state.aligner, since_sample, lost,
                            busy)
        fig = pipe.figures()  # the counters are totals since start, a parameter change kept
        totals = sum_counts(self._carried, self._counts(pipe))
        report = DiagnosticsReport(
            st.level, st.message, self._last,
            replace(fig, pipeline=totals["pipeline"], estimator=totals["estimator"]),
            {role: InputFigures(ages[role], dropped[role], self._rates[role].jumps,
                                self._lost[role], self._qos_incompatible[role])
             for role in ("state", "reference")},
            busy, reason, self.executor_name)
        status = DiagnosticStatus(level=bytes([report.level]), name=self._diag_name,
                                  message=report.message,
                                  hardware_id=self.get_fully_qualified_name())
        values = diagnostic_values(report)
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)


__all__ = ["DiagnosticsMixin"]
