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

Each input is a function of (state, params, input) on the records of
:mod:`falm_monitor.core.pipeline_state` (:func:`on_state`, :func:`add_reference`,
...); :class:`MonitorPipeline` holds one run's pair and calls them, which is all
the node needs. Its vectorised twin, the replay's path, is
:mod:`falm_monitor.core.pipeline_batch`: the same rules on arrays of fields in
arrival order, on the stamp clock.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

from ..adapters import AdapterError, FrameTable, fields_from_msg
from ..adapters.cdr import ABSENT_FIELDS
from ..adapters.fields import Fields
from ..config import MonitorConfig
from ..estimator import Indicators
from .align import NO_ALIGNMENT, Alignment
from .association import Clock, is_expired, is_ready
from .conversion import convert
from .frames import FrameRule
from .phases import comparable, is_change, phase_name
from .pipeline_state import PipelineCounters, PipelineParams, PipelineState, new_state
from .reference import Loc, interpolate, locate
from .result import PipelineFigures
from .tf import TfBuffer

_LOC_COUNTER = {Loc.STALE: "stale_reference", Loc.BEYOND: "beyond_extrapolation"}

_NONE_RELEASED: tuple = ()  # what an input that released no sample returns (no allocation)

Released = list[Indicators] | tuple  # the indicators an input released, in arrival order


# -- inputs ------------------------------------------------------------------------------
def _convert(s: PipelineState, p: PipelineParams, msg, role: str, recv_t: float
             ) -> tuple[Fields | None, str]:
    spec = p.specs[role]
    try:
        f = fields_from_msg(msg, spec.msgtype, p.perturbation.indices, spec.tf_child)
    except (AdapterError, AttributeError, TypeError, ValueError):
        return None, "malformed"
    return convert(f, recv_t, spec, s.enu)


def _convert_raw(s: PipelineState, p: PipelineParams, raw, role: str, recv_t: float
                 ) -> tuple[Fields | None, str]:
    f = s.extractors[role].extract_one(raw)
    if f is None:
        return None, "malformed"
    if f is ABSENT_FIELDS:
        return None, "absent"
    s.last_stamp[role] = f.t
    return convert(f, recv_t, p.specs[role], s.enu)


def on_reference(s: PipelineState, p: PipelineParams, msg, recv_t: float) -> Released:
    """Convert and buffer one reference message received at ``recv_t`` (s).

    Returns the indicators of the held states it released (arrival order).
    """
    s.counters.n_reference += 1
    return add_reference(s, p, *_convert(s, p, msg, "reference", recv_t), recv_t=recv_t)


def on_reference_raw(s: PipelineState, p: PipelineParams, raw: bytes, recv_t: float
                     ) -> Released:
    """:func:`on_reference` for a CDR-serialised message (the node's raw subscription)."""
    s.counters.n_reference += 1
    return add_reference(s, p, *_convert_raw(s, p, raw, "reference", recv_t), recv_t=recv_t)


def add_reference(s: PipelineState, p: PipelineParams, f: Fields | None, reason: str = "",
                  recv_t: float | None = None) -> Released:
    """Buffer converted reference fields, or a rejection (``f`` None with its reason).

    ``recv_t`` is its receive time (the node's clock; None: the clock stays).
    Returns the indicators of the held states it released.
    """
    c = s.counters
    out: list = []
    if p.clock is Clock.RECEIVE and recv_t is not None:
        _advance(s, p, recv_t, out)
    if f is None:
        if reason == "absent":
            c.absent_reference += 1
            return out or _NONE_RELEASED
        c.bad_reference += 1
        c.count_reason("reference", reason)
        _release_all(s, p, out)  # rule 4: the history ends here
        s.references.reject()
        return out or _NONE_RELEASED
    buf = s.references
    if buf.times and f.t < buf.times[-1]:
        _release_all(s, p, out)  # rule 4: a loop ends the history
        if p.clock is Clock.STAMP:
            s.now = f.t  # the stamp clock starts over with the new history
    elif p.clock is Clock.STAMP:
        _advance(s, p, f.t, out)
    what = buf.add(f, s.t_state)
    if what:
        setattr(c, what, getattr(c, what) + 1)
    if s.held.queue:
        _release_ready(s, p, out)
    return out or _NONE_RELEASED


def on_phase(s: PipelineState, p: PipelineParams, payload: bytes) -> bool:
    """Take a message of the phase topic; return whether it changes the phase.

    A payload that differs from the last one is a guidance phase change (the
    first message only sets the phase); with ``phase_header`` the header (its
    stamp changes every message) is left out of the comparison. On a change
    the estimator restarts its window at the next sample and nothing alarms
    for ``phase_settle_s``.
    """
    s.phase_messages += 1
    payload = comparable(payload, p.phase_header)
    changed = is_change(s.phase, payload)
    set_phase(s, p, payload)
    if changed:
        s.phase_changes += 1
        s.estimator.phase_change()
    return changed


def set_phase(s: PipelineState, p: PipelineParams, payload: bytes) -> None:
    """Take ``payload`` as the phase in force (no change: the first message, or carried over).

    With ``phase_floors`` the estimator is told the phase's name (the String's text),
    which selects its amplitude floor from the next sample.
    """
    s.phase = payload
    if p.config.estimator.phase_floors:
        s.estimator.set_phase(phase_name(payload))


def on_transforms(s: PipelineState, transforms, static: bool = False) -> None:
    """Feed the transforms of one TFMessage (from /tf or /tf_static).

    ``transforms``: its (stamp, parent, child, translation, rotation) records, as
    :func:`~falm_monitor.adapters.tf_from_msg` (objects) and
    :func:`~falm_monitor.adapters.parse_tf_message` (CDR) read them; frame ids
    without a leading '/', as tf2 names them.
    """
    for stamp, parent, child, trans, rot in transforms:
        s.tf.add(parent.lstrip("/"), child.lstrip("/"), stamp, trans, rot, static)


def on_state(s: PipelineState, p: PipelineParams, msg, recv_t: float) -> Released:
    """Process one state message; return the indicators of the samples it released.

    Usually its own sample, once the reference has passed its stamp; nothing
    while it is held; every rejection is counted.
    """
    s.counters.n_state += 1
    return add_state(s, p, *_convert(s, p, msg, "state", recv_t), recv_t=recv_t)


def on_state_raw(s: PipelineState, p: PipelineParams, raw: bytes, recv_t: float) -> Released:
    """:func:`on_state` for a CDR-serialised message (the node's raw subscription)."""
    s.counters.n_state += 1
    return add_state(s, p, *_convert_raw(s, p, raw, "state", recv_t), recv_t=recv_t)


def add_state(s: PipelineState, p: PipelineParams, f: Fields | None, reason: str = "",
              recv_t: float = 0.0) -> Released:
    """Take converted state fields (or a rejection, ``f`` None with its reason)."""
    out: list = []
    if p.clock is Clock.RECEIVE:
        _advance(s, p, recv_t, out)
    if f is None:
        c = s.counters
        if reason == "absent":
            c.absent_state += 1
            s.last_reason = "absent_state"
        else:
            c.bad_state += 1
            c.count_reason("state", reason)
            s.last_reason = f"bad_state ({reason})"
        return out or _NONE_RELEASED
    if f.t > s.t_state:
        s.t_state = f.t
    q = s.held.queue
    if not q and is_ready(f.t, s.references.newest):  # the common case: no wait
        s.latency_s = 0.0
        ind = _decide(s, p, f)
        if ind is not None:
            out.append(ind)
            if s.sample_recv is not None:
                s.sample_recv.append(recv_t)
        return out or _NONE_RELEASED
    s.held.hold(f, recv_t, s.references.newest)
    s.counters.held += 1
    _release_ready(s, p, out)
    return out or _NONE_RELEASED


# -- the association (rules 1-4 of falm_monitor.core.association) -------------------------
def tick(s: PipelineState, p: PipelineParams, now: float) -> Released:
    """Advance the clock to ``now`` with no message (the node's timer): release expired."""
    out: list = []
    _advance(s, p, now, out)
    return out or _NONE_RELEASED


def flush(s: PipelineState, p: PipelineParams) -> Released:
    """Decide every held state with the references there are (the end of a log)."""
    out: list = []
    _release_all(s, p, out)
    return out or _NONE_RELEASED


def _advance(s: PipelineState, p: PipelineParams, now: float, out: list) -> None:
    """Move the clock to ``now``; release the head while it is ready or expired."""
    if now > s.now:
        s.now = now
    q = s.held.queue
    if not q:
        return
    newest = s.references.newest
    while q and (is_expired(s.now, q[0][2]) or is_ready(q[0][0].t, newest)):
        _release(s, p, q.popleft(), out)


def _release_ready(s: PipelineState, p: PipelineParams, out: list) -> None:
    q = s.held.queue
    newest = s.references.newest
    while q and is_ready(q[0][0].t, newest):
        _release(s, p, q.popleft(), out)


def _release_all(s: PipelineState, p: PipelineParams, out: list) -> None:
    q = s.held.queue
    while q:
        _release(s, p, q.popleft(), out)


def _release(s: PipelineState, p: PipelineParams, entry: tuple, out: list) -> None:
    f, recv, _ = entry
    lat = (s.now - recv) if p.clock is Clock.RECEIVE else (s.now - f.t)
    s.latency_s = lat = max(lat, 0.0)
    if lat > s.latency_max_s:
        s.latency_max_s = lat
    if not is_ready(f.t, s.references.newest):
        s.counters.wait_expired += 1
    ind = _decide(s, p, f)
    if ind is not None:
        out.append(ind)
        if s.sample_recv is not None:
            s.sample_recv.append(recv)


def reference_at(s: PipelineState, p: PipelineParams, t: float) -> tuple[Fields | None, Loc]:
    """Return the reference at ``t`` by the rules of :mod:`falm_monitor.core.reference`."""
    buf = s.references
    loc, i0, i1, u = locate(buf.times, t, p.config.reference_timeout_s,
                            p.config.max_extrapolation_s)
    if loc >= Loc.STALE:
        return None, loc
    rows = buf.rows
    return interpolate(rows[i0], rows[i1], u, t, p.want), loc


def _decide(s: PipelineState, p: PipelineParams, f: Fields) -> Indicators | None:
    """Compare a released state with its reference, feed the estimator (or count why)."""
    c = s.counters
    refs = s.references
    if f.t < refs.floor_t:  # back across a rejected reference: there is none
        r, loc = None, Loc.NONE
    else:
        r, loc = reference_at(s, p, f.t)
    if r is None:
        if loc is Loc.NONE:
            name = ("invalid_reference" if refs.broken or f.t < refs.floor_t
                    else "no_reference")
        else:
            name = _LOC_COUNTER[loc]
        return _unmatched(s, name)
    aligner = s.aligner
    if aligner is not None and not aligner.ready:
        aligner.add(f, r)
        if aligner.ready:
            s.alignment = aligner.alignment
        return _unmatched(s, "aligning")
    if not s.alignment.identity:
        f.pos, f.vel, f.quat = s.alignment.apply(f.pos, f.vel, f.quat)
    pair = s.frames.express(f, r)
    if isinstance(pair, str):
        return _unmatched(s, pair)
    s_f, r_f = pair
    if loc is Loc.BEFORE or loc is Loc.AFTER and f.t > refs.times[-1]:
        c.extrapolated += 1
    else:
        c.interpolated += 1
    dx = p.perturbation.vector(s_f, r_f)
    speed = None
    if r.vel is not None:
        v = r.vel
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    c.samples += 1
    s.last_reason = ""
    return s.estimator.update(f.t, dx, speed)


def _unmatched(s: PipelineState, name: str) -> None:
    setattr(s.counters, name, getattr(s.counters, name) + 1)
    s.last_reason = name
    return None


def figures(s: PipelineState, p: PipelineParams) -> PipelineFigures:
    """Return what the pipeline has counted and decided so far (a frozen record).

    The one place outputs read the pipeline: /diagnostics
    (:func:`~falm_monitor.core.status.diagnostic_values`) and summary.json.
    """
    tf = s.tf
    ident = s.alignment.identity
    return PipelineFigures(
        alarm=s.estimator.alarm, pipeline=s.counters.as_dict(),
        estimator=s.estimator.counters.as_dict(), unmatched=dict(s.counters.unmatched()),
        clock=p.clock.value, wait_s=p.wait_s, held_now=len(s.held),
        latency_s=s.latency_s, latency_max_s=s.latency_max_s,
        phase_changes=s.phase_changes if p.config.phase_topic else None,
        phase_floor=phase_floor_text(s, p),
        alignment=None if ident else s.alignment.as_dict(),
        alignment_text=None if ident else s.alignment.describe(),
        tf=tf.counters.as_dict() if tf.edges or tf.counters.received else None)


def phase_floor_text(s: PipelineState, p: PipelineParams) -> str | None:
    """Return the phase in force and its amplitude floor, as /diagnostics shows it.

    None without ``phase_floors``; a phase they do not list has ``amplitude_floor``.
    """
    est = p.config.estimator
    if not est.phase_floors:
        return None
    name = s.estimator.state.phase_name
    floors = est.floors_by_phase
    if name in floors:
        return f"{name} (amplitude floor {floors[name]:g})"
    what = ("none yet" if s.phase is None else "unnamed" if name is None
            else f"{name}, not in phase_floors")
    return f"{what} (amplitude_floor {est.amplitude_floor:g})"


@contextmanager
def receive_times(s: PipelineState):
    """Collect the receive time of each sample released inside the block (a list)."""
    s.sample_recv = recvs = []
    try:
        yield recvs
    finally:
        s.sample_recv = None


def reset(s: PipelineState, p: PipelineParams) -> Released:
    """Forget references, transforms and the window (time jumped: sim reset, bag loop).

    The held states are decided first, with the references before the jump
    (rule 4); their indicators are returned.
    """
    out = flush(s, p)
    s.references.reset()
    s.t_state = -math.inf
    s.now = -math.inf
    s.tf = TfBuffer(p.config.tf_tolerance_s, p.config.tf_buffer_s)
    s.frames = FrameRule(p.config, s.tf)
    s.estimator.reset()
    return out


class MonitorPipeline:
    """One run's pipeline: its :class:`PipelineParams` and :class:`PipelineState`.

    Each method is the module function of the same name on the two (module
    docstring); the node and the replay hold one of these.

    Args:
        config: the monitor configuration (topics' types, components, weights,
            frames, estimator parameters).
        alignment: a fitted transform applied to every state (the replay fits it
            beforehand; the node fits it online with ``aligner``,
            :class:`falm_monitor.core.frames.OnlineAligner`).
        clock: what the association's wait is measured on: the node's receive
            time (default) or, for the replay, the reference's stamps
            (:class:`~falm_monitor.core.association.Clock`).
        frames: the frame-name codes of the arrays it is given (the replay's passes
            over one log share the table their chunks were read with).
        phase_header: phase messages start with a Header (left out).
    """

    def __init__(self, config: MonitorConfig | None = None,
                 alignment: Alignment = NO_ALIGNMENT, clock: Clock = Clock.RECEIVE,
                 frames: FrameTable | None = None, phase_header: bool = False,
                 aligner=None) -> None:
        self.params = PipelineParams.of(config if config is not None else MonitorConfig(),
                                        clock, phase_header)
        self.state = new_state(self.params, alignment, frames, aligner)

    def on_reference(self, msg, recv_t: float) -> Released:
        return on_reference(self.state, self.params, msg, recv_t)

    def on_reference_raw(self, raw: bytes, recv_t: float) -> Released:
        return on_reference_raw(self.state, self.params, raw, recv_t)

    def add_reference(self, f: Fields | None, reason: str = "", recv_t: float | None = None
                      ) -> Released:
        return add_reference(self.state, self.params, f, reason, recv_t)

    def on_state(self, msg, recv_t: float) -> Released:
        return on_state(self.state, self.params, msg, recv_t)

    def on_state_raw(self, raw: bytes, recv_t: float) -> Released:
        return on_state_raw(self.state, self.params, raw, recv_t)

    def add_state(self, f: Fields | None, reason: str = "", recv_t: float = 0.0) -> Released:
        return add_state(self.state, self.params, f, reason, recv_t)

    def on_phase(self, payload: bytes) -> bool:
        return on_phase(self.state, self.params, payload)

    def set_phase(self, payload: bytes) -> None:
        set_phase(self.state, self.params, payload)

    def on_transforms(self, transforms, static: bool = False) -> None:
        on_transforms(self.state, transforms, static)

    def tick(self, now: float) -> Released:
        return tick(self.state, self.params, now)

    def flush(self) -> Released:
        return flush(self.state, self.params)

    def figures(self) -> PipelineFigures:
        return figures(self.state, self.params)

    def reset(self) -> Released:
        return reset(self.state, self.params)


__all__ = ["MonitorPipeline", "PipelineCounters", "PipelineParams", "PipelineState",
           "add_reference", "add_state", "figures", "flush", "new_state", "on_phase",
           "on_reference", "on_reference_raw", "on_state", "on_state_raw", "on_transforms",
           "receive_times", "reference_at", "reset", "set_phase", "tick"]
