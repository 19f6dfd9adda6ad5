"""The frame rule: state and reference are compared in one frame, or not at all.

Position, velocity and attitude are world-referenced: a state in ``odom`` and a
reference in ``map`` differ by the map->odom offset, not by tracking error. So,
for those components (angular rates are body quantities and are compared as
they are; arrays have no frame):

* the same frame (after conversion, :mod:`falm_monitor.core.conversion`): as they are;
* different frames: the reference is transformed into the state's frame (or
  both into ``target_frame``) with TF (:class:`~falm_monitor.core.tf.TfBuffer`) at
  the state's stamp; a stamp TF cannot serve is counted ``no_transform``;
* different frames that nothing relates: ``frame_mismatch``, no sample; the
  replay refuses such a pairing before it starts (:func:`check_frames`), the
  node reports ERROR on /diagnostics;
* ``frame_policy: ignore`` compares them as they are (the user says the frames
  agree); ``align`` fits the state onto the reference first
  (:mod:`falm_monitor.core.align`), so their frames may differ by design.

A transform moves a position ``p' = R p + t``, rotates a velocity ``v' = R v``
(the transform's own motion is neglected: exact for static transforms, close
for slowly moving ones such as map->odom) and an orientation ``q' = R q``.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from ..adapters.fields import Fields
from ..adapters.rotations import quat_mul, quat_rotate
from ..config import MonitorConfig
from ..errors import FalmError, short
from ..interfaces import AlignMode, FramePolicy
from .align import AlignmentError, fit_alignment
from .tf import TfBuffer

WORLD_COMPONENTS = ("position", "velocity", "attitude")


class FrameError(FalmError):
    """State and reference are in different frames and nothing relates them."""


def _move(f: Fields, pose) -> None:
    (t, q) = pose
    if f.pos is not None:
        r = quat_rotate(q, f.pos)
        f.pos = (r[0] + t[0], r[1] + t[1], r[2] + t[2])
    if f.vel is not None:
        f.vel = quat_rotate(q, f.vel)
    if f.quat is not None:
        f.quat = quat_mul(q, f.quat)


def _move_batch(d: dict[str, np.ndarray], rows: np.ndarray, tr: np.ndarray, q: np.ndarray
                ) -> None:
    rot = Rotation.from_quat(q)
    if "pos" in d:
        d["pos"][rows] = rot.apply(d["pos"][rows]) + tr
    if "vel" in d:
        d["vel"][rows] = rot.apply(d["vel"][rows])
    if "quat" in d:
        d["quat"][rows] = (rot * Rotation.from_quat(d["quat"][rows])).as_quat()


class FrameRule:
    """The module's rule for one configuration, with the TF buffer it consults."""

    def __init__(self, config: MonitorConfig, tf: TfBuffer) -> None:
        self.tf = tf
        self.target = config.target_frame.lstrip("/")
        self.active = (config.frame_policy == FramePolicy.CHECK and config.align == AlignMode.NONE
                       and any(c in WORLD_COMPONENTS for c in config.components))

    def _why(self, target: str, source: str) -> str:
        return "no_transform" if self.tf.can_transform(target, source) else "frame_mismatch"

    def express(self, s: Fields, r: Fields) -> tuple[Fields, Fields] | str:
        """Return state and reference in one frame, or the counter name of the failure."""
        if not self.active:
            return s, r
        target = self.target or s.frame
        for f in (s, r):
            if f.frame != target:
                pose = self.tf.lookup(target, f.frame, s.t)
                if pose is None:
                    return self._why(target, f.frame)
                if f is r:  # the buffered reference is shared: move a copy
                    r = f = Fields(f.t, f.pos, f.vel, f.quat, f.rate, f.arr, target, f.child)
                _move(f, pose)
                f.frame = target
        return s, r

    def express_batch(self, st: dict[str, np.ndarray], rf: dict[str, np.ndarray],
                      seq: np.ndarray, names: list[str]) -> tuple[np.ndarray, Counter]:
        """Batch form of :meth:`express`, in place on the field arrays.

        ``st['frame']``/``rf['frame']`` are frame codes (``names``), ``seq`` each
        state's arrival number. Returns the mask of rows that could be expressed
        and the counts of the failures by counter name.
        """
        n = len(st["t"])
        fail = np.zeros(n, dtype=np.int8)  # 0 ok, 1 no_transform, 2 frame_mismatch
        if self.active and n:
            unknown = np.full(n, -1, dtype=np.int32)  # no frame ids given: '' for both
            s_code = st["frame"] if st.get("frame") is not None else unknown
            r_code = rf["frame"] if rf.get("frame") is not None else unknown
            tgt = (np.full(n, names.index(self.target) if self.target in names else -2)
                   if self.target else s_code)
            for d, code in ((st, s_code), (rf, r_code)):  # the state first, as in express
                diff = np.flatnonzero((code != tgt) & (fail == 0))
                if not len(diff):
                    continue
                pairs = np.unique(np.stack([tgt[diff], code[diff]], axis=1), axis=0)
                for tc, sc in pairs.tolist():
                    rows = diff[(tgt[diff] == tc) & (code[diff] == sc)]
                    target = self.target if tc == -2 else (names[tc] if tc >= 0 else "")
                    source = names[sc] if sc >= 0 else ""
                    tr, q, good = self.tf.lookup_batch(target, source, st["t"][rows],
                                                       seq[rows])
                    fail[rows[~good]] = 1 if self._why(target, source) == "no_transform" else 2
                    if good.any():
                        _move_batch(d, rows[good], tr[good], q[good])
        why = Counter({"no_transform": int((fail == 1).sum()),
                       "frame_mismatch": int((fail == 2).sum())})
        return fail == 0, +why


def check_frames(config: MonitorConfig, state_frame: str, ref_frame: str, tf: TfBuffer
                 ) -> None:
    """Refuse a pairing whose frames differ with nothing to relate them.

    ``tf`` holds the transforms known before the replay (/tf_static and the
    start of /tf).

    Raises:
        FrameError: one line naming both frames and the options.
    """
    rule = FrameRule(config, tf)
    if not rule.active:
        return
    target = rule.target or state_frame
    for frame in (state_frame, ref_frame):
        if frame != target and not tf.can_transform(target, frame):
            tail = (": no TF relates them: record /tf, --align se3 (--align-s N: fit the "
                    "first N s), or --frame-policy ignore")
            names = [config.state_topic, state_frame, config.reference_topic, ref_frame,
                     *([target] if rule.target else [])]
            # the line stays within 200 characters ('falm: error: ' included), whatever
            # the names: they share what the words leave
            words = len("falm: error: state  in frame '', reference  in ''") + len(tail) + (
                len(" (target '')") if rule.target else 0)
            st_t, st_f, rf_t, rf_f, *tg = [short(n, k) or "(empty)"
                                           for n, k in zip(names, shares(names, 200 - words))]
            raise FrameError(
                f"state {st_t} in frame '{st_f}', reference {rf_t} in '{rf_f}'"
                + (f" (target '{tg[0]}')" if tg else "") + tail)


def shares(names: list[str], budget: int, least: int = 8) -> list[int]:
    """Return how many characters each name may keep so that together they fit ``budget``.

    Short names keep all they have; the longer ones share what is left equally.
    """
    out = [0] * len(names)
    left, todo = budget, sorted(range(len(names)), key=lambda i: len(names[i]))
    for k, i in enumerate(todo):
        out[i] = max(least, min(len(names[i]) or 7, left // (len(todo) - k)))
        left -= out[i]
    return out


class OnlineAligner:
    """The node's alignment: fit over the first ``align_s`` of samples, then freeze."""

    def __init__(self, config: MonitorConfig) -> None:
        self.mode, self.window = config.align, float(config.align_s)
        self.planar = bool(config.planar)
        self.pairs: list[tuple[tuple, tuple]] = []
        self.q0: tuple | None = None
        self.t0: float | None = None
        self.alignment = None
        self.error: str | None = None

    @property
    def ready(self) -> bool:
        return self.alignment is not None

    def add(self, s: Fields, r: Fields) -> None:
        if self.t0 is None:
            self.t0 = s.t
            self.q0 = (s.quat, r.quat)
        if s.pos is not None and r.pos is not None:
            self.pairs.append((s.pos, r.pos))
        if s.t - self.t0 >= self.window:
            try:
                self.alignment = fit_alignment(
                    self.mode, np.array([p for p, _ in self.pairs]),
                    np.array([q for _, q in self.pairs]), planar=self.planar,
                    state_quat0=self.q0[0], ref_quat0=self.q0[1])
                self.error = None
            except AlignmentError as err:  # keep collecting; say why once
                self.error = str(err)
                self.window *= 1.5
