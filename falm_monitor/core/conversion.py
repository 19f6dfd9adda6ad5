"""The conversion rule: a message's fields, checked and expressed for comparison.

Applied to every state and reference message, by the node one at a time
(:func:`convert`) and by the replay on arrays (:func:`convert_batch`):

1. the stamp: the header's (or the receive time, with ``time_source: receive``
   or a type without a header), plus ``state_time_offset_s`` for the state;
   not finite: rejected ('stamp');
2. a tf2_msgs/TFMessage without the configured child frame carries nothing
   for this topic: skipped, not rejected ('absent');
3. NavSatFix: no fix (status STATUS_NO_FIX, -1) is rejected ('no_fix'; Jazzy's
   STATUS_UNKNOWN, -2, "not set", is accepted: a finite fix is a position); a fix
   becomes East, North, Up about the first fix of either topic (frame ``enu``);
4. every element the comparison uses NaN, over every compared component (the
   quaternion counted for attitude), one or several: nothing is set (a setpoint in
   a mode that controls none of them, an estimator not yet started): rejected
   ('unset'), before the checks below would blame a component for it (a NaN
   among finite elements is that component's: rule 6);
5. the orientation, where it is needed (attitude compared, or an Odometry
   twist to rotate), must be a non-zero finite quaternion ('quaternion'); it is
   normalised;
6. every element the comparison uses must be finite, else the message is
   rejected with the component's name as the reason (a PX4 setpoint is NaN on
   an uncontrolled axis: the whole message is rejected, never a part of it,
   because dropping one component would change ||dX|| discontinuously);
7. an Odometry twist (REP 105: in the child frame) is rotated by the pose's
   orientation into the pose frame, unless ``twist_frame: header``; a twist
   so large that the rotation overflows (not finite) is rejected ('velocity').

Frame names lose a leading '/' (ROS 1 style). doc/frames.md says what each
type's fields mean.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from ..adapters.cdr import FrameTable
from ..adapters.fields import NAVSATFIX, ODOMETRY, Fields, frame_name
from ..adapters.geodesy import ENU_FRAME, geodetic_to_enu
from ..adapters.rotations import quat_normalise, quat_normalise_batch, quat_rotate, rotate_batch
from ..config import MonitorConfig
from ..interfaces import TYPES, AlignMode, TimeSource, TwistFrame

#: which Fields attribute carries each component
FIELD_OF = {"position": "pos", "velocity": "vel", "angular_rate": "rate", "array": "arr",
            "attitude": "quat"}
ABSENT = "absent"
UNSET = "unset"  # every compared element NaN (rule 4)
NO_FIX = -1  # sensor_msgs/NavSatStatus.STATUS_NO_FIX


@dataclass(frozen=True)
class RoleSpec:
    """How the conversion rule applies to one topic (state or reference)."""

    role: str
    msgtype: str
    use_header: bool  # header stamp (else receive time)
    offset: float  # added to every stamp
    needs_quat: bool
    checked: tuple[str, ...]  # components whose elements must be finite
    rotate_twist: bool
    navsat: bool
    tf_child: str
    #: the Fields attributes compared (rule 4: all NaN is 'unset'); none for NavSatFix
    unset_fields: tuple[str, ...] = ()

    @classmethod
    def of(cls, config: MonitorConfig, role: str) -> RoleSpec:
        msgtype = getattr(config, f"{role}_type")
        comps = list(config.components)
        info = TYPES[msgtype]
        rotate = (msgtype == ODOMETRY and config.twist_frame == TwistFrame.CHILD
                  and "velocity" in comps)
        compared = tuple(FIELD_OF[c] for c in comps)
        # origin alignment takes the first poses' rotation too (evo's), compared or not
        orient = config.align == AlignMode.ORIGIN and "attitude" in info.provides
        return cls(role=role, msgtype=msgtype,
                   use_header=config.time_source == TimeSource.HEADER and info.header,
                   offset=config.state_time_offset_s if role == "state" else 0.0,
                   needs_quat="attitude" in comps or rotate or orient,
                   checked=tuple(c for c in comps if c != "attitude"),
                   rotate_twist=rotate, navsat=msgtype == NAVSATFIX,
                   tf_child=getattr(config, f"{role}_tf_child"),
                   unset_fields=compared if msgtype != NAVSATFIX else ())


class EnuOrigin:
    """The geodetic origin of the local ENU frame: the first valid fix seen."""

    def __init__(self) -> None:
        self.lla: tuple[float, float, float] | None = None

    def claim(self, lla) -> None:
        if self.lla is None:
            self.lla = (float(lla[0]), float(lla[1]), float(lla[2]))

    def claim_first(self, candidates: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Batch form of :meth:`claim`: the valid fix of lowest arrival among (seq, lla)s."""
        if self.lla is not None:
            return
        best = None
        for seq, lla in candidates:
            if len(seq) and (best is None or seq[0] < best[0]):
                best = (int(seq[0]), lla[0])
        if best is not None:
            self.claim(best[1])


def _finite(v) -> bool:
    # one sum is finite only if every term is (inf - inf is NaN)
    acc = 0.0
    for x in v:
        acc += x
    return math.isfinite(acc) or all(math.isfinite(x) for x in v)


def _unset(f: Fields, names: tuple[str, ...]) -> bool:
    """Rule 4: every element of the compared fields NaN."""
    if not names:
        return False
    for name in names:
        v = getattr(f, name)
        # the node's per-message path: a set first element ends it at once, no generator
        if v is None or (v and v[0] == v[0]):
            return False
        for x in v:
            if x == x:  # not NaN
                return False
    return True


def convert(f: Fields | None, recv_t: float, spec: RoleSpec, origin: EnuOrigin
            ) -> tuple[Fields | None, str]:
    """Apply the conversion rule to one message's fields; return (fields, '') or (None, reason).

    ``f`` is None for a TFMessage without the configured child ('absent').
    """
    if f is None:
        return None, ABSENT
    t = f.t if (spec.use_header and f.t is not None) else float(recv_t)
    t += spec.offset
    if not math.isfinite(t):
        return None, "stamp"
    f.t = t
    f.frame, f.child = frame_name(f.frame), frame_name(f.child)
    if spec.navsat:
        if f.status == NO_FIX:
            return None, "no_fix"
        if not _finite(f.pos):
            return None, "position"
        origin.claim(f.pos)
        f.pos = tuple(geodetic_to_enu(np.array([f.pos]), np.array(origin.lla))[0].tolist())
        f.frame = ENU_FRAME
    if _unset(f, spec.unset_fields):
        return None, UNSET
    if spec.needs_quat:
        q = quat_normalise(f.quat) if f.quat is not None else None
        if q is None:
            return None, "quaternion"
        f.quat = q
    for comp in spec.checked:
        v = getattr(f, FIELD_OF[comp])
        if v is None or not _finite(v):
            return None, comp
    if spec.rotate_twist:
        f.vel = quat_rotate(f.quat, f.vel)
        if not _finite(f.vel):
            return None, "velocity"
    return f, ""


@dataclass
class FieldArrays:
    """Fields of many messages of one role, in arrival (bag) order.

    ``seq`` is each message's position in the arrival order (state, reference and
    TF share one numbering), ``t`` the header stamp (NaN without a header),
    ``recv`` the receive time in s, and ``pos``/``vel``/``quat``/``rate``/``arr``
    (N, k) arrays (absent ones None); ``ok`` marks messages that could be read,
    ``present`` (TFMessage) those that hold the configured child; ``frame`` and
    ``child`` are codes of the replay's frame table, ``status`` NavSatFix's.
    """

    seq: np.ndarray
    t: np.ndarray
    ok: np.ndarray
    pos: np.ndarray | None = None
    vel: np.ndarray | None = None
    quat: np.ndarray | None = None
    rate: np.ndarray | None = None
    arr: np.ndarray | None = None
    recv: np.ndarray | None = None
    frame: np.ndarray | None = None
    child: np.ndarray | None = None
    status: np.ndarray | None = None
    present: np.ndarray | None = None

    _ROWS = ("seq", "t", "ok", "pos", "vel", "quat", "rate", "arr", "recv", "frame", "child",
             "status", "present")

    def __len__(self) -> int:
        return len(self.seq)

    @classmethod
    def from_extract(cls, d: dict[str, np.ndarray], seq, recv_ns) -> FieldArrays:
        """Build from :meth:`CdrExtractor.extract`'s output, arrival numbers, receive ns."""
        r = np.asarray(recv_ns, dtype=np.int64)
        return cls(np.asarray(seq, dtype=np.int64), d["t"], d["ok"], d.get("pos"),
                   d.get("vel"), d.get("quat"), d.get("rate"), d.get("arr"), r * 1e-9,
                   d.get("frame"), d.get("child"), d.get("status"), d.get("present"))

    def take(self, idx: np.ndarray) -> FieldArrays:
        return FieldArrays(*(None if (a := getattr(self, k)) is None else a[idx]
                             for k in self._ROWS))

    def row(self, i: int, names: list[str]) -> tuple[Fields | None, float]:
        """One message as :class:`Fields` (frame names from ``names``) and its receive time."""
        if self.present is not None and not self.present[i]:
            return None, float(self.recv[i])

        def tup(a):
            return None if a is None else tuple(a[i].tolist())

        t = float(self.t[i])
        f = Fields(None if math.isnan(t) else t, tup(self.pos), tup(self.vel), tup(self.quat),
                   tup(self.rate), tup(self.arr),
                   frame=names[self.frame[i]] if self.frame is not None and self.frame[i] >= 0
                   else "",
                   child=names[self.child[i]] if self.child is not None and self.child[i] >= 0
                   else "",
                   status=int(self.status[i]) if self.status is not None else 0)
        return f, float(self.recv[i])


@dataclass
class TfArrays:
    """Transforms of many /tf and /tf_static messages, one row per transform.

    What a log reader yields for the transform topics, beside :class:`FieldArrays`.
    """

    seq: np.ndarray
    t: np.ndarray
    parent: list[str]
    child: list[str]
    trans: np.ndarray
    quat: np.ndarray
    static: np.ndarray

    @classmethod
    def empty(cls) -> TfArrays:
        return cls(np.zeros(0, np.int64), np.zeros(0), [], [], np.zeros((0, 3)),
                   np.zeros((0, 4)), np.zeros(0, bool))


def convert_batch(fa: FieldArrays, spec: RoleSpec, origin: EnuOrigin, frames: FrameTable
                  ) -> tuple[FieldArrays, np.ndarray, Counter]:
    """Batch form of :func:`convert`: the converted rows, their indices, the reasons.

    Rows that could not be read at all (``ok`` False) count as 'malformed'.
    ``frames`` is the replay's frame table (the ENU frame gets a code there).
    """
    n = len(fa)
    reasons: Counter = Counter()
    keep = fa.ok.copy()
    reasons["malformed"] = int(n - keep.sum())
    if fa.present is not None:
        absent = keep & ~fa.present
        reasons[ABSENT] = int(absent.sum())
        keep &= fa.present
    t = fa.t if spec.use_header else fa.recv
    t = t + spec.offset
    bad = keep & ~np.isfinite(t)
    reasons["stamp"] = int(bad.sum())
    keep &= ~bad
    out = replace(fa, t=t)
    if spec.navsat:
        for reason, m in (("no_fix", fa.status == NO_FIX),
                          ("position", ~np.isfinite(fa.pos).all(axis=1))):
            m = keep & m
            reasons[reason] += int(m.sum())
            keep &= ~m
        good = np.flatnonzero(keep)
        origin.claim_first([(fa.seq[good], fa.pos[good])])
        pos = np.full_like(fa.pos, np.nan)
        if len(good):
            pos[good] = geodetic_to_enu(fa.pos[good], np.array(origin.lla))
        out = replace(out, pos=pos, frame=np.full(n, frames.code(ENU_FRAME), np.int32))
    arrays = [getattr(fa, name) for name in spec.unset_fields]
    if arrays and all(a is not None for a in arrays):
        m = keep.copy()
        for a in arrays:
            m &= np.isnan(a).all(axis=1)
        reasons[UNSET] = int(m.sum())
        keep &= ~m
    if spec.needs_quat:
        # a non-finite element makes the norm non-finite: rejected, as by the scalar rule
        q, qok = quat_normalise_batch(fa.quat)
        m = keep & ~qok
        reasons["quaternion"] = int(m.sum())
        keep &= ~m
        out = replace(out, quat=q)
    for comp in spec.checked:
        a = getattr(fa, FIELD_OF[comp])
        m = keep & ~np.isfinite(a).all(axis=1)
        reasons[comp] += int(m.sum())  # += : NavSatFix counted 'position' above
        keep &= ~m
    good = np.flatnonzero(keep)
    out = out.take(good)
    if spec.rotate_twist and len(good):
        vel = rotate_batch(out.quat, out.vel)
        fin = np.isfinite(vel).all(axis=1)
        reasons["velocity"] += int((~fin).sum())
        good, vel = good[fin], vel[fin]
        out = replace(out.take(np.flatnonzero(fin)), vel=vel)
    return out, good, +reasons
