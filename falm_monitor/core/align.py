"""Alignment of an estimate to its ground truth before comparing (the evo convention).

An estimator's frame is arbitrary up to a rigid (SE(3)) or similarity (Sim(3))
transform against motion capture; comparing the two unaligned measures the frame
offset, not the estimate. ``align`` fits that transform to time-matched
positions and applies it to the state (the estimate):

* ``origin``: the first state pose onto the first reference pose (translation
  only when the state type has no orientation);
* ``se3``: Umeyama's closed form (SVD) on the matched positions, no scale;
* ``sim3``: the same with scale;
* with ``planar``: the same in the x-y plane, a rotation about z only.

Applied to the state: ``p' = s R p + t``, ``v' = s R v`` (for a velocity already
in the pose frame), ``q' = R q``; angular rates are body quantities and stay.
The fitted transform and its residual go into summary.json and the node's log.

How well the motion determines a fit (:func:`conditioning`): the spread of the
fitted positions (RMS distance from their centroid), the smallest singular value of
the cross-covariance against its largest, and the rotation's standard deviation,
``residual / (sqrt(n) s2)`` with ``s2`` the spread along the second principal
direction (a rotation by ``theta`` moves a point ``r`` away by ``r theta``; the
worst-determined axis is the one whose perpendicular plane holds the least spread).
A fit whose rotation is uncertain by more than :data:`MAX_ROTATION_SD_DEG` is
refused: a metre-scale error made by fitting noise (millimetres of motion) would
pass as the estimate's.

Reference: S. Umeyama, "Least-squares estimation of transformation parameters
between two point patterns", IEEE TPAMI 13(4), 1991.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..adapters.rotations import quat_mul, quat_rotate, rotate_batch
from ..errors import FalmError
from ..interfaces import AlignMode


class AlignmentError(FalmError):
    """The alignment cannot be fitted (too few pairs, degenerate geometry)."""


#: a fit whose rotation is less certain than this (1 sigma) is refused: the motion did
#: not determine it (millimetres of motion under millimetres of noise give tens of
#: degrees); below it the uncertainty is stated with the fit (a drifting estimate
#: fitted end to end is typically a few degrees)
MAX_ROTATION_SD_DEG = 5.0


@dataclass(frozen=True)
class Conditioning:
    """How well matched positions determine a rotation fit (module docstring)."""

    spread_m: float  # RMS distance of the fitted state positions from their centroid
    sv_ratio: float  # smallest singular value of the cross-covariance over its largest
    rotation_sd_deg: float  # the fitted rotation's standard deviation, worst axis

    @property
    def determined(self) -> bool:
        return self.rotation_sd_deg <= MAX_ROTATION_SD_DEG

    def describe(self) -> str:
        return (f"motion spread {self.spread_m:.3g} m, rotation +-{self.rotation_sd_deg:.2g} "
                "deg")


def conditioning(src: np.ndarray, dst: np.ndarray, residual_rms: float, planar: bool
                 ) -> Conditioning:
    """Return how well the (N, 3) positions ``src`` (fitted onto ``dst``) fix a rotation."""
    d = 2 if planar else 3
    xs = src[:, :d] - src[:, :d].mean(axis=0)
    xd = dst[:, :d] - dst[:, :d].mean(axis=0)
    n = len(xs)
    ev = np.sort(np.linalg.eigvalsh(xs.T @ xs / n))[::-1]  # principal spreads^2
    sv = np.linalg.svd(xd.T @ xs / n, compute_uv=False)
    s2 = math.sqrt(max(ev[0] + ev[1], 0.0)) if planar else math.sqrt(max(ev[1], 0.0))
    if residual_rms == 0.0:
        sd = 0.0
    else:
        sd = math.degrees(residual_rms / (math.sqrt(n) * s2)) if s2 > 0 else math.inf
    return Conditioning(float(math.sqrt(max(ev.sum(), 0.0))),
                        float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0, float(min(sd, 180.0)))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``dst ~ s R src + t`` for (N, d) point sets; returns (R, t, s).

    Raises:
        AlignmentError: fewer than ``d`` pairs, or points on a line (a rotation
            about it would be undetermined).
    """
    n, d = src.shape
    if n < d:
        raise AlignmentError(f"alignment needs at least {d} matched positions, got {n}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    sigma = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(sigma)
    if d > 1 and not D[d - 2] > 1e-12 * max(D[0], 1e-300):
        raise AlignmentError("the matched positions lie on a line or a point, so the "
                             "rotation is undetermined: use align origin, or a longer align_s")
    S = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1.0
    R = U @ S @ Vt
    var_s = (xs * xs).sum() / n
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


@dataclass(frozen=True)
class Alignment:
    """A fitted transform ``x -> s R x + t`` for the state, and how well it fits."""

    mode: str
    quat: tuple[float, float, float, float]  # R as a unit quaternion (x, y, z, w)
    translation: tuple[float, float, float]
    scale: float
    residual_rms: float  # of the matched positions after the fit [m]
    n_pairs: int
    conditioning: Conditioning | None = None  # of se3 and sim3 fits

    @property
    def identity(self) -> bool:
        return self.mode == AlignMode.NONE

    def as_dict(self) -> dict:
        out = {"mode": self.mode, "rotation_xyzw": list(self.quat),
               "translation": list(self.translation), "scale": self.scale,
               "residual_rms": self.residual_rms, "n_pairs": self.n_pairs}
        if self.conditioning is not None:
            c = self.conditioning
            out.update(spread_m=c.spread_m, sv_ratio=c.sv_ratio,
                       rotation_sd_deg=c.rotation_sd_deg)
        return out

    def describe(self) -> str:
        return "alignment " + describe_alignment(self.as_dict())

    # scalar form (the node, per message) and batch form (the replay)
    def apply(self, pos, vel, quat):
        """Apply to one state's position, velocity and orientation (each may be None)."""
        q, s, t = self.quat, self.scale, self.translation
        if pos is not None:
            r = quat_rotate(q, pos)
            pos = (s * r[0] + t[0], s * r[1] + t[1], s * r[2] + t[2])
        if vel is not None:
            r = quat_rotate(q, vel)
            vel = (s * r[0], s * r[1], s * r[2])
        if quat is not None:
            quat = quat_mul(q, quat)
        return pos, vel, quat

    def apply_batch(self, pos, vel, quat):
        """Row-wise :meth:`apply` of (N, 3), (N, 3) and (N, 4) arrays (each may be None)."""
        qs = None
        if pos is not None or vel is not None or quat is not None:
            n = len(next(a for a in (pos, vel, quat) if a is not None))
            qs = np.tile(self.quat, (n, 1))
        if pos is not None:
            pos = self.scale * rotate_batch(qs, pos) + np.asarray(self.translation)
        if vel is not None:
            vel = self.scale * rotate_batch(qs, vel)
        if quat is not None and len(quat):
            quat = (Rotation.from_quat(qs) * Rotation.from_quat(quat)).as_quat()
        return pos, vel, quat


NO_ALIGNMENT = Alignment("none", (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 1.0, 0.0, 0)


def describe_alignment(a: dict) -> str:
    """Return one line of an alignment (:meth:`Alignment.as_dict`): what it moved, how well."""
    ang = math.degrees(2.0 * math.acos(min(1.0, abs(a["rotation_xyzw"][3]))))
    t = ", ".join(f"{v:.4g}" for v in a["translation"])
    text = (f"{a['mode']}: rotation {ang:.3f} deg, translation ({t}) m, scale "
            f"{a['scale']:.6g}, residual {a['residual_rms']:.4g} m RMS over {a['n_pairs']} "
            "positions")
    if "spread_m" in a:  # how well the motion determined it (the ratio: summary.json)
        text += f" spanning {a['spread_m']:.3g} m (+-{a['rotation_sd_deg']:.2g} deg)"
    return text


def fit_alignment(mode: str, state_pos: np.ndarray, ref_pos: np.ndarray, *,
                  planar: bool = False, state_quat0=None, ref_quat0=None) -> Alignment:
    """Fit the transform of ``mode`` taking the state positions onto the reference ones.

    ``state_pos``, ``ref_pos``: (N, 3) time-matched positions (the fit window);
    ``state_quat0``, ``ref_quat0``: the first orientations, for ``origin``.

    Raises:
        AlignmentError: no pairs, or a degenerate fit (see :func:`umeyama`).
    """
    if mode == AlignMode.NONE:
        return NO_ALIGNMENT
    src, dst = np.asarray(state_pos, float), np.asarray(ref_pos, float)
    if not len(src):
        raise AlignmentError("alignment: no time-matched state and reference positions in "
                             "the fit window")
    if mode == "origin":
        if state_quat0 is not None and ref_quat0 is not None:
            sq = state_quat0
            q = quat_mul(ref_quat0, (-sq[0], -sq[1], -sq[2], sq[3]))
            if planar:  # about z only
                yaw = 2.0 * math.atan2(q[2], q[3])
                q = (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))
        else:
            q = (0.0, 0.0, 0.0, 1.0)
        r = quat_rotate(q, src[0])
        t = dst[0] - np.asarray(r)
        if planar:
            t[2] = 0.0
        al = Alignment(mode, tuple(q), tuple(float(v) for v in t), 1.0, 0.0, 1)
    else:
        scale = mode == "sim3"
        if planar:
            R2, t2, s = umeyama(src[:, :2], dst[:, :2], scale)
            yaw = math.atan2(R2[1, 0], R2[0, 0])
            q = (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))
            t = (float(t2[0]), float(t2[1]), 0.0)
        else:
            R, t3, s = umeyama(src, dst, scale)
            q = tuple(float(v) for v in Rotation.from_matrix(R).as_quat())
            t = tuple(float(v) for v in t3)
        al = Alignment(mode, q, t, float(s), 0.0, len(src))
    moved, _, _ = al.apply_batch(src, None, None)
    d = (moved - dst)[:, :2] if planar else moved - dst
    rms = float(np.sqrt((d * d).sum(axis=1).mean()))
    cond = None if mode == "origin" else conditioning(src, dst, rms, planar)
    if cond is not None and not cond.determined:
        raise AlignmentError(
            f"--align {mode} over these {len(src)} positions: the motion spans "
            f"{cond.spread_m:.2g} m against a {rms:.2g} m residual, so the rotation is "
            f"undetermined (+-{cond.rotation_sd_deg:.2g} deg); fit a window with more motion")
    return Alignment(al.mode, al.quat, al.translation, al.scale, rms, len(src), cond)


#: the fit windows tried when one is refused (s): the first that determines the fit is named
WINDOWS_S = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)


def window_that_fits(mode: str, t: np.ndarray, state_pos: np.ndarray, ref_pos: np.ndarray, *,
                     planar: bool = False, longer_than: float = 0.0
                     ) -> tuple[float, Alignment] | None:
    """Return the shortest fit window from the start that determines the fit, and the fit.

    The windows of :data:`WINDOWS_S` longer than ``longer_than``; None if none does.
    ``t``: the stamps of the matched positions. The window of the whole run is the last
    one tried (returned as 0: ``align_s`` 0).
    """
    span = float(t[-1] - t[0]) if len(t) else 0.0
    for w in [w for w in WINDOWS_S if longer_than < w < span] + [0.0]:
        keep = t <= t[0] + w if w > 0 else np.ones(len(t), dtype=bool)
        try:
            return w, fit_alignment(mode, state_pos[keep], ref_pos[keep], planar=planar)
        except AlignmentError:
            continue
    return None
