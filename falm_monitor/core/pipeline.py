"""The ROS-free monitor pipeline: state/reference messages in, indicators out.

The node and the replay both run this; neither holds math of its own.

Streaming (:class:`MonitorPipeline`, the node): ``on_reference`` converts and
buffers a reference; ``on_transforms`` feeds the transform buffer; ``on_state``
converts the state and holds it until the reference has passed its stamp (the
time-association rule, :mod:`falm_monitor.core.association`); a state that is
released finds its reference (:mod:`falm_monitor.core.reference`), both are
expressed in one frame (:mod:`falm_monitor.core.frames`), ``dX`` is formed
(:class:`~falm_monitor.adapters.Perturbation`) and fed to the
:class:`~falm_monitor.estimator.TransientEstimator`. Every input returns the
indicators of the samples it released (none, one, or several held ones at
once), in arrival order; :meth:`MonitorPipeline.tick` releases the states
whose wait ran out while no message came, :meth:`MonitorPipeline.flush`
decides every held one (the end of a log).

Its vectorised twin, the replay's path, is :mod:`falm_monitor.core.pipeline_batch`:
the same rules on arrays of fields in arrival order, on the stamp clock.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field, fields

from ..adapters import AdapterError, CdrExtractor, FrameTable, Perturbation, fields_from_msg
from ..adapters.cdr import ABSENT_FIELDS, without_header
from ..adapters.fields import Fields
from ..config import MonitorConfig
from ..estimator import Indicators, TransientEstimator
from ..interfaces import AlignMode, TimeSource
from .align import NO_ALIGNMENT, Alignment
from .association import Clock, HeldStates, is_expired, is_ready, lead_of, wait_of
from .conversion import (
    FIELD_OF,
    EnuOrigin,
    RoleSpec,
    convert,
)
from .frames import FrameRule
from .reference import Loc, ReferenceBuffer, interpolate, locate
from .result import PipelineFigures
from .tf import TfBuffer

_INSIDE, _BEFORE, _AFTER, _STALE, _BEYOND, _NONE = (Loc.INSIDE, Loc.BEFORE, Loc.AFTER,
                                                   Loc.STALE, Loc.BEYOND, Loc.NONE)


@dataclass
class PipelineCounters:
    """What happened to the messages (the estimator counts the samples it gets).

    Every state message is counted once in ``n_state`` and ends in exactly one
    of: ``samples`` (given to the estimator), ``bad_state`` (rejected by the
    conversion rule; reasons in ``bad_state_reasons``), ``absent_state`` (a
    TFMessage without the state's child frame), ``aligning`` (the node's
    alignment was still being fitted), ``no_reference``, ``invalid_reference``
    (none since a rejected reference), ``stale_reference``,
    ``beyond_extrapolation``, ``no_transform`` (TF could not relate the frames
    at that stamp) or ``frame_mismatch`` (different frames, nothing relates
    them); or is still ``held`` (waiting for the reference) when counted.

    How each sample was associated (:mod:`falm_monitor.core.association`):
    ``interpolated`` (the reference at its stamp, between two references or at
    one) or ``extrapolated``; ``held`` counts the states that had to wait for
    the reference, ``wait_expired`` those decided without a reference past
    their stamp (the wait ran out, the history or the log ended).
    """

    n_state: int = 0
    n_reference: int = 0
    samples: int = 0
    bad_state: int = 0
    absent_state: int = 0
    aligning: int = 0
    no_reference: int = 0
    invalid_reference: int = 0
    stale_reference: int = 0
    beyond_extrapolation: int = 0
    no_transform: int = 0
    frame_mismatch: int = 0
    interpolated: int = 0
    extrapolated: int = 0
    held: int = 0
    wait_expired: int = 0
    bad_reference: int = 0
    absent_reference: int = 0
    reference_duplicate: int = 0
    reference_backwards: int = 0
    bad_state_reasons: dict = field(default_factory=dict)
    bad_reference_reasons: dict = field(default_factory=dict)

    def as_dict(self) -> dict[str, int | dict]:
        return {f.name: (dict(getattr(self, f.name)) if isinstance(getattr(self, f.name), dict)
                         else getattr(self, f.name)) for f in fields(self)}

    def count_reason(self, role: str, reason: str, n: int = 1) -> None:
        d = self.bad_state_reasons if role == "state" else self.bad_reference_reasons
        d[reason] = d.get(reason, 0) + n

    def unmatched(self) -> dict[str, int]:
        """Return the state messages that made no sample, by reason."""
        keys = ("bad_state", "absent_state", "aligning", "no_reference", "invalid_reference",
                "stale_reference", "beyond_extrapolation", "no_transform", "frame_mismatch")
        return {k: getattr(self, k) for k in keys}


_LOC_COUNTER = {_STALE: "stale_reference", _BEYOND: "beyond_extrapolation"}


_NONE_RELEASED: tuple = ()  # what an input that released no sample returns (no allocation)


class MonitorPipeline:
    """Streaming pipeline of one monitor (see the module docstring for the rules).

    Args:
        config: the monitor configuration (topics' types, components, weights,
            frames, estimator parameters).
        alignment: a fitted transform applied to every state (the replay fits it
            beforehand; the node fits it online, :class:`falm_monitor.core.frames.OnlineAligner`).
        clock: what the association's wait is measured on: the node's receive
            time (default) or, for the replay, the reference's stamps
            (:class:`~falm_monitor.core.association.Clock`).
        frames: the frame-name codes of the arrays it is given (the replay's passes
            over one log share the table their chunks were read with).
    """

    def __init__(self, config: MonitorConfig | None = None,
                 alignment: Alignment = NO_ALIGNMENT, clock: Clock = Clock.RECEIVE,
                 frames: FrameTable | None = None, phase_header: bool = False,
                 aligner=None) -> None:
        self.config = c = config if config is not None else MonitorConfig()
        self.perturbation = Perturbation(c)
        self.estimator = TransientEstimator(c.estimator)
        self.counters = PipelineCounters()
        self.warnings: list[str] = []
        self.specs = {r: RoleSpec.of(c, r) for r in ("state", "reference")}
        self.references = ReferenceBuffer(c.reference_buffer_s)
        self.clock = Clock(clock)
        self.wait_s = wait_of(c.reference_wait_s, c.estimator.window_s)
        self.lead_s = lead_of(c.state_time_offset_s, c.reference_buffer_s)
        self.held = HeldStates(self.wait_s, self.clock, self.lead_s)
        self.t_state = -math.inf  # the newest state stamp so far (reference trimming)
        self.now = -math.inf  # the association's clock (the newest value seen)
        self.latency_s = 0.0  # how long the last sample was held (the clock's units)
        self.latency_max_s = 0.0
        self.sample_recv: list[float] | None = None  # if a list: each sample's receive time
        self.tf = TfBuffer(c.tf_tolerance_s, c.tf_buffer_s)
        self.frames_table = frames if frames is not None else FrameTable()
        self.enu = EnuOrigin()
        self.frames = FrameRule(c, self.tf)
        self.alignment = alignment
        self.aligner = aligner  # the node's OnlineAligner, when it fits one
        self.last_reason = ""  # why the last state made no sample ('' if it made one)
        self.last_stamp: dict[str, float | None] = {"state": None, "reference": None}
        self.phase: bytes | None = None  # the last phase message's payload
        self.phase_header = phase_header  # phase messages start with a Header (left out)
        self.phase_changes = 0
        self.phase_messages = 0
        # the node's raw subscriptions read CDR bytes with the replay's own layouts
        self.extractors = {r: CdrExtractor(sp.msgtype, self.perturbation.indices, sp.tf_child,
                                           self.frames_table) for r, sp in self.specs.items()}
        self._idx = self.perturbation.indices
        for role, spec in self.specs.items():
            if c.time_source == TimeSource.HEADER and not spec.use_header:
                self.warnings.append(f"{role} type {spec.msgtype} has no header: its samples "
                                     "are stamped with receive time")
        # which reference fields to interpolate: the perturbation's (velocity always,
        # for alpha_norm's speed)
        self.want = frozenset(FIELD_OF[k] for k in c.components) | {"vel"}
        if c.align == AlignMode.ORIGIN:  # the first poses' rotation (core/align.py)
            self.want |= {"quat"}

    # -- inputs ------------------------------------------------------------------------
    def _convert(self, msg, role: str, recv_t: float) -> tuple[Fields | None, str]:
        spec = self.specs[role]
        try:
            f = fields_from_msg(msg, spec.msgtype, self._idx, spec.tf_child)
        except (AdapterError, AttributeError, TypeError, ValueError):
            return None, "malformed"
        return convert(f, recv_t, spec, self.enu)

    def _convert_raw(self, raw, role: str, recv_t: float) -> tuple[Fields | None, str]:
        f = self.extractors[role].extract_one(raw)
        if f is None:
            return None, "malformed"
        if f is ABSENT_FIELDS:
            return None, "absent"
        self.last_stamp[role] = f.t
        return convert(f, recv_t, self.specs[role], self.enu)

    def on_reference(self, msg, recv_t: float) -> list[Indicators] | tuple:
        """Convert and buffer one reference message received at ``recv_t`` (s).

        Returns the indicators of the held states it released (arrival order).
        """
        self.counters.n_reference += 1
        return self.add_reference(*self._convert(msg, "reference", recv_t), recv_t=recv_t)

    def on_reference_raw(self, raw: bytes, recv_t: float) -> list[Indicators] | tuple:
        """:meth:`on_reference` for a CDR-serialised message (the node's raw subscription)."""
        self.counters.n_reference += 1
        return self.add_reference(*self._convert_raw(raw, "reference", recv_t), recv_t=recv_t)

    def add_reference(self, f: Fields | None, reason: str = "", recv_t: float | None = None
                      ) -> list[Indicators] | tuple:
        """Buffer converted reference fields, or a rejection (``f`` None with its reason).

        ``recv_t`` is its receive time (the node's clock; None: the clock stays).
        Returns the indicators of the held states it released.
        """
        c = self.counters
        out: list = []
        if self.clock is Clock.RECEIVE and recv_t is not None:
            self._advance(recv_t, out)
        if f is None:
            if reason == "absent":
                c.absent_reference += 1
                return out or _NONE_RELEASED
            c.bad_reference += 1
            c.count_reason("reference", reason)
            self._release_all(out)  # rule 4: the history ends here
            self.references.reject()
            return out or _NONE_RELEASED
        buf = self.references
        if buf.times and f.t < buf.times[-1]:
            self._release_all(out)  # rule 4: a loop ends the history
            if self.clock is Clock.STAMP:
                self.now = f.t  # the stamp clock starts over with the new history
        elif self.clock is Clock.STAMP:
            self._advance(f.t, out)
        what = buf.add(f, self.t_state)
        if what:
            setattr(c, what, getattr(c, what) + 1)
        if self.held.queue:
            self._release_ready(out)
        return out or _NONE_RELEASED

    def on_phase(self, payload: bytes) -> bool:
        """Take a message of the phase topic; return whether it changes the phase.

        A payload that differs from the last one is a guidance phase change (the
        first message only sets the phase); with ``phase_header`` the header (its
        stamp changes every message) is left out of the comparison. On a change
        the estimator restarts its window at the next sample and nothing alarms
        for ``phase_settle_s``.
        """
        self.phase_messages += 1
        payload = without_header(payload) if self.phase_header else bytes(payload)
        changed = self.phase is not None and payload != self.phase
        self.phase = payload
        if changed:
            self.phase_changes += 1
            self.estimator.phase_change()
        return changed

    def on_transforms(self, transforms, static: bool = False) -> None:
        """Feed the transforms of one TFMessage (from /tf or /tf_static).

        ``transforms``: its (stamp, parent, child, translation, rotation) records, as
        :func:`~falm_monitor.adapters.tf_from_msg` (objects) and
        :func:`~falm_monitor.adapters.parse_tf_message` (CDR) read them; frame ids
        without a leading '/', as tf2 names them.
        """
        for stamp, parent, child, trans, rot in transforms:
            self.tf.add(parent.lstrip("/"), child.lstrip("/"), stamp, trans, rot, static)

    def on_state(self, msg, recv_t: float) -> list[Indicators] | tuple:
        """Process one state message; return the indicators of the samples it released.

        Usually its own sample, once the reference has passed its stamp; nothing
        while it is held; every rejection is counted.
        """
        self.counters.n_state += 1
        return self.add_state(*self._convert(msg, "state", recv_t), recv_t=recv_t)

    def on_state_raw(self, raw: bytes, recv_t: float) -> list[Indicators] | tuple:
        """:meth:`on_state` for a CDR-serialised message (the node's raw subscription)."""
        self.counters.n_state += 1
        return self.add_state(*self._convert_raw(raw, "state", recv_t), recv_t=recv_t)

    def add_state(self, f: Fields | None, reason: str = "", recv_t: float = 0.0
                  ) -> list[Indicators] | tuple:
        """Take converted state fields (or a rejection, ``f`` None with its reason)."""
        out: list = []
        if self.clock is Clock.RECEIVE:
            self._advance(recv_t, out)
        if f is None:
            c = self.counters
            if reason == "absent":
                c.absent_state += 1
                self.last_reason = "absent_state"
            else:
                c.bad_state += 1
                c.count_reason("state", reason)
                self.last_reason = f"bad_state ({reason})"
            return out or _NONE_RELEASED
        if f.t > self.t_state:
            self.t_state = f.t
        q = self.held.queue
        if not q and is_ready(f.t, self.references.newest):  # the common case: no wait
            self.latency_s = 0.0
            ind = self._decide(f)
            if ind is not None:
                out.append(ind)
                if self.sample_recv is not None:
                    self.sample_recv.append(recv_t)
            return out or _NONE_RELEASED
        self.held.hold(f, recv_t, self.references.newest)
        self.counters.held += 1
        self._release_ready(out)
        return out or _NONE_RELEASED

    # -- the association (rules 1-4 of falm_monitor.core.association) ---------------------
    def tick(self, now: float) -> list[Indicators] | tuple:
        """Advance the clock to ``now`` with no message (the node's timer): release expired."""
        out: list = []
        self._advance(now, out)
        return out or _NONE_RELEASED

    def flush(self) -> list[Indicators] | tuple:
        """Decide every held state with the references there are (the end of a log)."""
        out: list = []
        self._release_all(out)
        return out or _NONE_RELEASED

    def _advance(self, now: float, out: list) -> None:
        """Move the clock to ``now``; release the head while it is ready or expired."""
        if now > self.now:
            self.now = now
        q = self.held.queue
        if not q:
            return
        newest = self.references.newest
        while q and (is_expired(self.now, q[0][2]) or is_ready(q[0][0].t, newest)):
            self._release(q.popleft(), out)

    def _release_ready(self, out: list) -> None:
        q = self.held.queue
        newest = self.references.newest
        while q and is_ready(q[0][0].t, newest):
            self._release(q.popleft(), out)

    def _release_all(self, out: list) -> None:
        q = self.held.queue
        while q:
            self._release(q.popleft(), out)

    def _release(self, entry: tuple, out: list) -> None:
        f, recv, _ = entry
        lat = (self.now - recv) if self.clock is Clock.RECEIVE else (self.now - f.t)
        self.latency_s = lat = max(lat, 0.0)
        if lat > self.latency_max_s:
            self.latency_max_s = lat
        if not is_ready(f.t, self.references.newest):
            self.counters.wait_expired += 1
        ind = self._decide(f)
        if ind is not None:
            out.append(ind)
            if self.sample_recv is not None:
                self.sample_recv.append(recv)

    def reference_at(self, t: float) -> tuple[Fields | None, Loc]:
        """Return the reference at ``t`` by the rules of :mod:`falm_monitor.core.reference`."""
        buf = self.references
        loc, i0, i1, u = locate(buf.times, t, self.config.reference_timeout_s,
                                self.config.max_extrapolation_s)
        if loc >= _STALE:
            return None, loc
        rows = buf.rows
        return interpolate(rows[i0], rows[i1], u, t, self.want), loc

    def _decide(self, f: Fields) -> Indicators | None:
        """Compare a released state with its reference, feed the estimator (or count why)."""
        c = self.counters
        if f.t < self.references.floor_t:  # back across a rejected reference: there is none
            r, loc = None, _NONE
        else:
            r, loc = self.reference_at(f.t)
        if r is None:
            if loc is _NONE:
                name = ("invalid_reference" if self.references.broken
                        or f.t < self.references.floor_t else "no_reference")
            else:
                name = _LOC_COUNTER[loc]
            return self._unmatched(name)
        if self.aligner is not None and not self.aligner.ready:
            self.aligner.add(f, r)
            if self.aligner.ready:
                self.alignment = self.aligner.alignment
            return self._unmatched("aligning")
        if not self.alignment.identity:
            f.pos, f.vel, f.quat = self.alignment.apply(f.pos, f.vel, f.quat)
        pair = self.frames.express(f, r)
        if isinstance(pair, str):
            return self._unmatched(pair)
        s_f, r_f = pair
        if loc is _BEFORE or loc is _AFTER and f.t > self.references.times[-1]:
            c.extrapolated += 1
        else:
            c.interpolated += 1
        dx = self.perturbation.vector(s_f, r_f)
        speed = None
        if r.vel is not None:
            v = r.vel
            speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        c.samples += 1
        self.last_reason = ""
        return self.estimator.update(f.t, dx, speed)

    def _unmatched(self, name: str) -> None:
        setattr(self.counters, name, getattr(self.counters, name) + 1)
        self.last_reason = name
        return None

    def saw_state(self, t: float) -> None:
        """Take ``t`` as a state stamp seen (the newest bounds the reference trimming)."""
        if t > self.t_state:
            self.t_state = t

    def clock_at(self, now: float) -> None:
        """Set the association's clock (the batch path: the newest reference stamp)."""
        self.now = now

    @contextmanager
    def receive_times(self):
        """Collect the receive time of each sample released inside the block (a list)."""
        self.sample_recv = recvs = []
        try:
            yield recvs
        finally:
            self.sample_recv = None

    def figures(self) -> PipelineFigures:
        """Return what the pipeline has counted and decided so far (a frozen record).

        The one place outputs read the pipeline: /diagnostics
        (:func:`~falm_monitor.core.status.diagnostic_values`) and summary.json.
        """
        tf = self.tf
        ident = self.alignment.identity
        return PipelineFigures(
            alarm=self.estimator.alarm, pipeline=self.counters.as_dict(),
            estimator=self.estimator.counters.as_dict(), unmatched=dict(self.counters.unmatched()),
            clock=self.clock.value, wait_s=self.wait_s, held_now=len(self.held),
            latency_s=self.latency_s, latency_max_s=self.latency_max_s,
            phase_changes=self.phase_changes if self.config.phase_topic else None,
            alignment=None if ident else self.alignment.as_dict(),
            alignment_text=None if ident else self.alignment.describe(),
            tf=tf.counters.as_dict() if tf.edges or tf.counters.received else None)

    def reset(self) -> list[Indicators] | tuple:
        """Forget references, transforms and the window (time jumped: sim reset, bag loop).

        The held states are decided first, with the references before the jump
        (rule 4); their indicators are returned.
        """
        out = self.flush()
        self.references.reset()
        self.t_state = -math.inf
        self.now = -math.inf
        self.tf = TfBuffer(self.config.tf_tolerance_s, self.config.tf_buffer_s)
        self.frames = FrameRule(self.config, self.tf)
        self.estimator.reset()
        return out


__all__ = ["MonitorPipeline", "PipelineCounters"]
