"""Looking at a log before replaying it: stamp ranges, frames, lags, blank components.

:func:`probe` reads the start and the end of the state and reference topics (and the
TF tree) so that the replay can refuse in one line what cannot work (no overlap of
the stamps, frames nothing relates, a component one topic leaves 0) before it reads
the whole log, and say the ``--time-offset`` that would fix an offset clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...adapters import FrameTable
from ...config import MonitorConfig
from ...core.conversion import EnuOrigin, RoleSpec, convert_batch
from ...core.tf import TfBuffer
from ...errors import InputError
from ...interfaces import TimeSource
from .extract import Extraction
from .source import LogSource, Plan


@dataclass
class Probe:
    """Stamp ranges (after the time base and offset) and frames of both topics."""

    state_range: tuple[float, float] | None
    reference_range: tuple[float, float] | None
    state_frame: str | None
    reference_frame: str | None
    tf: TfBuffer
    reference_period: float | None = None
    #: per role, the receive-time lags (receive - header stamp, s) of the head's messages
    lags: dict = field(default_factory=dict)
    #: per role, compared components that are exactly 0 in every message of its start
    #: while the other topic's are not (a format that does not fill them)
    blank: dict = field(default_factory=dict)
    #: per role, the positions of the start and the end read (N, 3), for the planar check
    positions: dict = field(default_factory=dict)
    #: per role, (stamps as logged, positions) of the start read: the offset's refinement
    tracks: dict = field(default_factory=dict)


def _stamps_frames(src: LogSource, config: MonitorConfig, plan: Plan, ex: Extraction,
                   start_ns: int | None, limit: int) -> dict:
    """Return converted stamps and the first frame of each role, from a stretch of the log."""
    out: dict = {"state": ([], None, np.zeros(0)), "reference": ([], None, np.zeros(0))}
    zeros: dict[str, set] = {}
    frames = ex.frames
    arrays = ex.stretch(src.stretch(plan, start_ns, limit))
    for role, fa in arrays.items():
        spec = RoleSpec.of(config, role)
        good, _, _ = convert_batch(fa, spec, EnuOrigin(), frames)
        t = good.t[np.isfinite(good.t)]
        # the frame of the first readable message (a NaN payload still names its frame)
        readable = np.flatnonzero(fa.ok & (fa.present if fa.present is not None else True))
        fr = None
        if spec.navsat and len(good):
            fr = frames.names[int(good.frame[0])]
        elif len(readable) and fa.frame is not None:
            code = int(fa.frame[readable[0]])
            fr = frames.names[code] if code >= 0 else ""
        elif len(readable):
            fr = ""
        lag = np.zeros(0)
        if fa.recv is not None and len(readable):
            lag = (fa.recv - fa.t)[readable]
            lag = lag[np.isfinite(lag)]
        out[role] = (t, fr, lag)
        if good.pos is not None and len(good):
            fin = np.isfinite(good.pos).all(axis=1) & np.isfinite(good.t)
            out.setdefault("pos", {})[role] = good.pos[fin]
            # the stamps as logged (without the offset given), for the offset's refinement
            out.setdefault("track", {})[role] = (good.t[fin] - spec.offset, good.pos[fin])
        zeros[role] = {c for c, k in (("velocity", "vel"), ("angular_rate", "rate"))
                       if c in config.components and getattr(good, k) is not None
                       and len(good) >= 8 and not np.any(getattr(good, k))}
    out["zero"] = zeros
    return out


def probe(src: LogSource, config: MonitorConfig, plan: Plan, indices=(),
          limit: int = 64) -> Probe:
    """Look at the start and the end of both topics (module docstring)."""
    ex = Extraction(config, FrameTable(), indices)
    head = _stamps_frames(src, config, plan, ex, None, limit)
    tail = head
    if src.end_ns > src.start_ns:  # a log read apart in stretches: its end too
        span = 1_000_000_000
        while True:
            tail = _stamps_frames(src, config, plan, ex,
                                  max(src.end_ns - span, src.start_ns), limit)
            if all(len(tail[r][0]) for r in ("state", "reference")) or \
                    src.end_ns - span <= src.start_ns:
                break
            span *= 4

    def rng(role):
        ts = [a for a in (head[role][0], tail[role][0]) if len(a)]
        if not ts:
            return None
        allt = np.concatenate(ts)
        return float(allt.min()), float(allt.max())

    tf = ex.tf_buffer(src.tf_start(plan))
    ref_t = np.sort(head["reference"][0])
    period = float(np.median(np.diff(ref_t))) if len(ref_t) > 2 else None
    lags = {r: head[r][2] for r in ("state", "reference")} if src.receive_lags else {}
    z = head["zero"]
    # zero in every message of one topic's start, not of the other's: a format without it
    blank = {r: sorted(z.get(r, set()) - z.get(o, set()))
             for r, o in (("state", "reference"), ("reference", "state"))}
    pos = {}
    for r in ("state", "reference"):
        parts = [x["pos"][r] for x in (head, tail) if r in x.get("pos", {})]
        if parts:
            pos[r] = np.concatenate(parts if tail is not head else parts[:1])
    return Probe(rng("state"), rng("reference"), head["state"][1], head["reference"][1], tf,
                 period, lags, {r: v for r, v in blank.items() if v}, pos,
                 head.get("track", {}))


#: REP 103's suffix of camera frames: z forward, x right, y down
OPTICAL = "optical"


def check_planar(p: Probe, config: MonitorConfig) -> str:
    """Warn when ``--planar`` (x, y, heading) meets a frame whose z is not up.

    Planar compares x and y: in a camera's optical frame (REP 103: z forward, y down)
    that is across-track and height. Said when a frame is named so, or when a topic's
    start and end spread most along z (positions in its own frame; with
    ``--target-frame`` only the name is checked). Returns '' or the warning.
    """
    if not config.planar:
        return ""
    named = config.target_frame or next(
        (f for f in (p.state_frame, p.reference_frame) if f and OPTICAL in f), "")
    if OPTICAL in named:
        return (f"--planar compares x, y and heading, but frame '{named}' is a camera's "
                "optical frame (z forward, y down): give --target-frame with z up")
    if config.target_frame:
        return ""
    for role, xyz in p.positions.items():
        if len(xyz) < 3:
            continue
        sd = xyz.std(axis=0)
        if sd[2] > 1e-3 and sd[2] > max(sd[0], sd[1]):
            return (f"--planar compares x, y and heading, but the {role} spreads most along z "
                    f"(x {sd[0]:.3g}, y {sd[1]:.3g}, z {sd[2]:.3g} m): is z up in its frame? "
                    "(else --target-frame)")
    return ""


def check_blank(p: Probe, config: MonitorConfig, explicit: set[str]) -> str:
    """Refuse a compared component one topic does not fill (0 in all of its start).

    Compared as it is, a state without velocity against a moving reference reads as a
    velocity error the size of the motion: refused in one line naming the components
    to compare, unless the components were given (then returned as a warning).
    """
    if not p.blank:
        return ""
    role, comps = next(iter(p.blank.items()))
    rest = [c for c in config.components if c not in comps]
    what = (f"the {role}'s {', '.join(comps)} is 0 in every message of its start and the "
            "other topic's is not (a format that does not fill it?)")
    if "components" in explicit or not rest:
        return what + ": compared as given"
    raise InputError(f"{what}: compare --components {','.join(rest)}, or give --components "
                     "to compare it anyway")


def offset_estimate(p: Probe) -> tuple[float, float, str] | None:
    """Estimate the ``--time-offset`` that puts the state's stamps on the reference's clock.

    In a recording both topics' receive times share one clock, so the coarse offset
    is the difference of their median receive-time lags (receive - header stamp),
    its uncertainty the scatter of those lags (1.4826 MAD of each, combined); the
    motion refines it (:func:`refine_offset`). Returns (offset, uncertainty in s, how
    it was found), or None without lags for both.
    """
    ls, lr = p.lags.get("state"), p.lags.get("reference")
    if ls is None or lr is None or not len(ls) or not len(lr):
        return None
    ms, mr = float(np.median(ls)), float(np.median(lr))

    def mad(x, m):
        return 1.4826 * float(np.median(np.abs(x - m)))

    coarse, scatter = ms - mr, math.hypot(mad(ls, ms), mad(lr, mr))
    fine = refine_offset(p, coarse)
    return fine if fine is not None else (coarse, scatter, "receive lags")


#: how an offset was refined: jointly with a frame rotation, or with frames taken as
#: unrotated (the motion could not tell a time shift from a rotation)
BY_MOTION = "motion"
UNROTATED = "motion, no rotation"


def refine_offset(p: Probe, coarse: float, reach: float = 0.5, steps: int = 500
                  ) -> tuple[float, float, str] | None:
    """Refine a receive-lag offset by the motion: the shift that lays the tracks on each other.

    The lags' difference holds the two topics' latencies (an estimator's processing,
    a link's delay), not only the clocks' offset: tens of milliseconds the lags'
    scatter does not show. Within ``reach`` s of ``coarse``, the shift is the one
    whose state positions, after the rigid motion that fits them best (frames apart
    by a rotation and a translation, as an estimate's and its ground truth's are),
    lie closest to the reference's interpolated at the shifted stamps: the offset is
    estimated jointly with the rotation (a translation alone put it tens of
    milliseconds off under a rotated frame, well outside its stated interval). Where
    the motion cannot tell a time shift from a rotation (a circle, a line: the rigid
    cost is flat), the translation alone is fitted, said as an assumption
    (:data:`UNROTATED`). The uncertainty is the 90 % interval of the least-squares
    shift (:func:`_shift_interval`). None when the start does not move enough to tell.
    """
    s, r = p.tracks.get("state"), p.tracks.get("reference")
    if s is None or r is None or len(s[0]) < 8 or len(r[0]) < 8:
        return None
    order = np.argsort(r[0], kind="stable")
    tr, pr = r[0][order], r[1][order]
    ts, ps = s
    dt = np.diff(tr)
    step_ok = dt > 0
    if not step_ok.any():
        return None
    speed = float(np.median(np.linalg.norm(np.diff(pr, axis=0)[step_ok], axis=1)
                            / dt[step_ok]))
    if not speed > 1e-3 or not (np.ptp(pr, axis=0).max() > 0.05):
        return None
    grid = coarse + np.linspace(-reach, reach, steps + 1)
    rigid = np.full(len(grid), np.inf)
    moved = np.full(len(grid), np.inf)
    # one set of state samples for every shift (those the reference covers at all of
    # them): a set that changed with the shift would make the cost jump between shifts
    common = (ts + grid[0] >= tr[0]) & (ts + grid[-1] <= tr[-1])
    for k, off in enumerate(grid):
        t = ts + off
        inside = common if common.sum() >= 8 else (t >= tr[0]) & (t <= tr[-1])
        if inside.sum() < 8:
            continue
        q = np.stack([np.interp(t[inside], tr, pr[:, i]) for i in range(pr.shape[1])], 1)
        rigid[k] = rigid_residual(ps[inside], q)
        e = ps[inside] - q
        e -= e.mean(axis=0)
        moved[k] = float((e * e).sum(axis=1).mean())
    step = 2.0 * reach / steps
    n = int(common.sum()) if common.sum() >= 8 else int(len(ts))
    for cost, how in ((rigid, BY_MOTION), (moved, UNROTATED)):
        best = _sharp_minimum(cost)
        if best is not None:
            return float(grid[best]), _shift_interval(cost, best, step, n), how
    return None


#: the profile interval's chi-square(1) level: 95 % nominal, so that the stated
#: interval covers the offset in 90 % of logs (it assumes white residuals; a short,
#: nearly straight start makes the shift's tails heavier): 93 of 100 generated logs
#: with rotated frames and 0-100 ms latency (test_association)
CHI2_90 = 3.841


def _shift_interval(cost: np.ndarray, best: int, step: float, n: int) -> float:
    """Return the half-width of the shift's interval at the cost's minimum ``best``.

    The profile interval of least squares: the shifts whose residual sum exceeds the
    minimum's by at most ``CHI2_90 s^2`` (:data:`CHI2_90`), ``s^2`` the residual
    variance per coordinate (the minimum's squared residuals over the degrees of
    freedom left, three a sample less the rotation, translation and shift). Read off
    the cost itself, not a parabola: a shallow minimum (a time shift that a
    translation or a rotation nearly mimics over a short, straight stretch) gives a
    wide interval; half a grid step is added for the grid.
    """
    dof = max(3 * n - 7, 1)
    limit = cost[best] * (1.0 + CHI2_90 / dof)
    lo = hi = best
    while lo > 0 and cost[lo - 1] <= limit:
        lo -= 1
    while hi < len(cost) - 1 and cost[hi + 1] <= limit:
        hi += 1
    if lo == 0 or hi == len(cost) - 1:  # no bound inside the reach
        return math.inf
    return (max(best - lo, hi - best) + 0.5) * step


def _sharp_minimum(cost: np.ndarray) -> int | None:
    """Return the index of a cost's sharp minimum (inside the grid, well below its median).

    None when there is none: the motion does not tell.
    """
    best = int(np.argmin(cost))
    if not np.isfinite(cost[best]) or best in (0, len(cost) - 1):
        return None
    finite = cost[np.isfinite(cost)]
    return best if cost[best] < 0.25 * float(np.median(finite)) else None


def rigid_residual(a: np.ndarray, b: np.ndarray) -> float:
    """Return the mean squared distance of ``b`` from ``a`` after the best rigid motion.

    Umeyama's closed form without building the rotation: ``(|A|^2 + |B|^2 - 2 tr(S D))
    / n`` for the centred sets, ``D`` the singular values of their cross-covariance and
    ``S`` the reflection guard (:func:`~falm_monitor.core.align.umeyama`).
    """
    xa, xb = a - a.mean(axis=0), b - b.mean(axis=0)
    u, d, vt = np.linalg.svd(xb.T @ xa)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d = d.copy()
        d[-1] = -d[-1]
    res = (xa * xa).sum() + (xb * xb).sum() - 2.0 * d.sum()
    return float(max(res, 0.0) / len(a))


def check_overlap(p: Probe, config: MonitorConfig) -> None:
    """Refuse a pairing whose stamps never come near each other (one line, the fix).

    Nothing to compare when the first and last messages of a topic were all
    rejected: the replay then counts the rejections and says why.

    Raises:
        InputError: the two topics' stamp ranges do not overlap.
    """
    a, b = p.state_range, p.reference_range
    if a is None or b is None:  # the first and last were all rejected: the replay says why
        return
    slack = config.reference_timeout_s
    if a[0] <= b[1] + slack and b[0] <= a[1] + slack:
        return
    est = offset_estimate(p) if config.time_source == TimeSource.HEADER else None
    given = config.state_time_offset_s
    if est is not None:
        off, unc, how = est
        # the interval printed rounded up, never narrower than computed
        fix = (f"--time-offset {off:.3f} (+-{math.ceil(max(unc, 5e-4) * 1e3) / 1e3:.3f} s, {how}"
               + (f", not {given:g}" if given else "") + ")")
    else:
        fix = f"--time-offset {b[0] - a[0] + given:.3f} (first stamps' difference)"
    raise InputError(f"no overlap: state stamps {a[0]:.3f}..{a[1]:.3f} s, reference "
                     f"{b[0]:.3f}..{b[1]:.3f} s; {fix} or --time-base receive")


__all__ = ["Probe", "check_blank", "check_overlap", "offset_estimate", "probe",
           "refine_offset", "rigid_residual"]
