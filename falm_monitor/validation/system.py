"""The Monte Carlo system (``eq:mc_system``) and its three integrators.

The vector field, its Jacobian measure and finite-amplitude rate; the exact
joint fixed-step RK8 (all realisations at once), the solve_ivp loop it is
benchmarked against, and the paper's protocol (separate RK45 solves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DX0 = (1e-2, 0.0)

#: Table tab:mc_results of the paper: metric -> (Jacobian, Proposed).
PAPER = {
    "median_rmse": (0.5977, 0.00310),
    "mean_rmse": (1.04e4, 3.292),
    "mean_mae": (234.518, 0.0791),
    "mean_max_error": (4.76e5, 153.635),
    "median_spearman": (-0.428, 0.762),
    "mean_spearman": (0.032, 0.769),
    "mean_pearson": (0.424, 0.990),
}
PAPER_REDUCTION = 99.97
PAPER_WILCOXON = 3.33e-165
LABELS = {
    "median_rmse": "Median RMSE",
    "mean_rmse": "Mean RMSE",
    "mean_mae": "Mean MAE",
    "mean_max_error": "Mean Maximum Error",
    "median_spearman": "Median Spearman Correlation",
    "mean_spearman": "Mean Spearman Correlation",
    "mean_pearson": "Mean Pearson Correlation",
}


# -- the system ------------------------------------------------------------------------
def mc_field(x: np.ndarray) -> np.ndarray:
    """``eq:mc_system`` on arrays (..., 2)."""
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([-x1 + 2.0 * x2 - x1 * x2, -2.0 * x2 + x1**3 - x1 * x1 * x2], axis=-1)


def mc_increment(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``f(x + d) - f(x)`` expanded: exact finite-amplitude increment, no cancellation."""
    x1, x2, d1, d2 = x[..., 0], x[..., 1], d[..., 0], d[..., 1]
    g1 = -d1 + 2.0 * d2 - (x1 * d2 + d1 * x2 + d1 * d2)
    g2 = (-2.0 * d2 + d1 * (3.0 * x1 * x1 + 3.0 * x1 * d1 + d1 * d1)
          - (x1 * x1 * d2 + 2.0 * x1 * d1 * x2 + 2.0 * x1 * d1 * d2 + d1 * d1 * x2
             + d1 * d1 * d2))
    return np.stack([g1, g2], axis=-1)


def jacobian_mu2(x: np.ndarray) -> np.ndarray:
    """``mu_2(J(x))`` of ``eq:mc_system`` in closed form (2x2 symmetric part)."""
    x1, x2 = x[..., 0], x[..., 1]
    a = -1.0 - x2
    b = 2.0 - x1
    c = 3.0 * x1 * x1 - 2.0 * x1 * x2
    d = -2.0 - x1 * x1
    return 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + 0.25 * (b + c) ** 2)


def fa_rate(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Finite-amplitude prediction ``m_2 = <dx, df> / ||dx||^2`` (``eq:lognorm_first``)."""
    g = mc_increment(x, dx)
    return np.einsum("...i,...i->...", dx, g) / np.einsum("...i,...i->...", dx, dx)


def _joint_rhs(z: np.ndarray) -> np.ndarray:
    """(x_n, dx) -> (f(x_n), f(x_n + dx) - f(x_n)) for z of shape (..., 4)."""
    return np.concatenate([mc_field(z[..., :2]), mc_increment(z[..., :2], z[..., 2:])], axis=-1)


# -- integration ----------------------------------------------------------------------------
@dataclass
class Trajectories:
    """Sampled trajectories of many realisations on one grid.

    ``xn``, ``dx``: (R, T, 2), NaN after an escape; ``t`` (T,); ``escape_t`` (R,)
    (inf for none); ``valid`` (R, T) marks grid points before the escape.
    """

    t: np.ndarray
    xn: np.ndarray
    dx: np.ndarray
    escape_t: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.t[None, :] < self.escape_t[:, None]


def _tableau():
    try:
        from scipy.integrate._ivp import dop853_coefficients as dc
    except ImportError as err:  # pragma: no cover - scipy has had it since 1.4
        raise RuntimeError("scipy's DOP853 coefficients are not available") from err
    s = dc.N_STAGES
    return dc.A[:s, :s], dc.B, dc.C[:s]


def _joint_rhs_cm(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`_joint_rhs` on component-major arrays (4, R), written into ``out``.

    Factored to few array operations (the fixed-step study is bound by their
    count): ``f2 = -2 x2 + x1^2 (x1 - x2)`` and, for the increment,
    ``g1 = -d1 + d2 (2 - x1 - d1) - d1 x2`` and
    ``g2 = d1 (3 x1^2 + d1 (3 x1 + d1) - (x2 + d2)(2 x1 + d1)) - d2 (2 + x1^2)``.
    """
    x1, x2, d1, d2 = z
    sq = x1 * x1
    two_m = 2.0 - x1
    out[0] = x2 * two_m - x1
    out[1] = sq * (x1 - x2) - 2.0 * x2
    out[2] = d2 * (two_m - d1) - d1 * x2 - d1
    out[3] = d1 * (3.0 * sq + d1 * (3.0 * x1 + d1) - (x2 + d2) * (x1 + x1 + d1)) \
        - d2 * (2.0 + sq)
    return out


def integrate_fixed(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, substeps: int,
                    bound: float) -> Trajectories:
    """All realisations at once: fixed-step 8th-order RK on the joint system.

    ``x0``, ``dx0`` (R, 2); output every ``dt`` on [0, t_end], ``substeps`` RK steps
    per output step. A realisation whose ``||x_n||`` or ``||x_n + dx||`` passes
    ``bound`` is stopped; its escape time is interpolated within the step. The
    work is element-wise per realisation, so a realisation's result does not
    depend on which others share the batch (``--jobs`` cannot change results).
    """
    A, B, C = _tableau()
    S = len(B)
    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    h = dt / substeps
    hA = [h * A[i, :i] for i in range(S)]
    hB = h * B
    z = np.ascontiguousarray(np.concatenate([x0, dx0], axis=1).T, dtype=float)  # (4, R)
    out = np.full((nt, 4, R), np.nan)
    out[0] = z
    alive = np.ones(R, dtype=bool)
    esc = np.full(R, np.inf)
    K = np.empty((S, 4, R))
    Kf = K.reshape(S, -1)
    stage = np.empty((4, R))

    def size(zz: np.ndarray) -> np.ndarray:
        n1 = zz[0] * zz[0] + zz[1] * zz[1]
        a, b = zz[0] + zz[2], zz[1] + zz[3]
        return np.sqrt(np.maximum(n1, a * a + b * b))

    prev_size = size(z)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, nt):
            for sub in range(substeps):
                _joint_rhs_cm(z, K[0])
                for i in range(1, S):
                    stage[...] = z
                    stage += (hA[i] @ Kf[:i]).reshape(4, R)
                    _joint_rhs_cm(stage, K[i])
                znew = z + (hB @ Kf).reshape(4, R)
                sz = size(znew)
                gone = alive & ~(sz <= bound)  # also NaN/inf
                if gone.any():
                    tk = t[k - 1] + sub * h
                    jump = np.where(np.isfinite(sz[gone]), sz[gone] - prev_size[gone], np.inf)
                    frac = np.clip((bound - prev_size[gone]) / jump, 0.0, 1.0)
                    esc[gone] = tk + h * np.nan_to_num(frac, nan=0.0)
                    alive &= ~gone
                    znew[:, ~alive] = 0.0  # frozen: keeps the arithmetic finite
                z = znew
                prev_size = sz  # frozen rows are already out of `alive`
            out[k] = z  # escaped rows: NaN from their escape on, set below
            if not alive.any():
                break
    gone_at = t[:, None] >= esc[None, :]  # (T, R): grid points at or after the escape
    out[np.broadcast_to(gone_at[:, None, :], out.shape)] = np.nan
    traj = out.transpose(2, 0, 1)  # (R, T, 4)
    return Trajectories(t, traj[:, :, :2], traj[:, :, 2:], esc)


def _escape_event(bound: float, joint: bool):
    def ev(_t, z):
        if joint:
            return bound - max(math.hypot(z[0], z[1]), math.hypot(z[0] + z[2], z[1] + z[3]))
        return bound - math.hypot(z[0], z[1])

    ev.terminal = True
    ev.direction = -1
    return ev


def integrate_loop(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, bound: float,
                   method: str = "DOP853", rtol: float = 1e-10, atol: float = 1e-12
                   ) -> Trajectories:
    """One ``solve_ivp`` per realisation on the joint system (the benchmark baseline)."""
    from scipy.integrate import solve_ivp

    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    out = np.full((R, nt, 4), np.nan)
    esc = np.full(R, np.inf)
    ev = _escape_event(bound, joint=True)
    for r in range(R):
        z0 = np.concatenate([x0[r], dx0[r]])
        sol = solve_ivp(lambda _t, z: _joint_rhs(z), (0.0, t_end), z0, method=method,
                        t_eval=t, rtol=rtol, atol=atol, events=ev)
        out[r, : sol.y.shape[1]] = sol.y.T
        if sol.t_events[0].size:
            esc[r] = float(sol.t_events[0][0])
    return Trajectories(t, out[:, :, :2], out[:, :, 2:], esc)


def integrate_paper(x0: np.ndarray, dx0: np.ndarray, t_end: float, dt: float, bound: float
                    ) -> Trajectories:
    """Integrate as the paper: nominal and perturbed apart, RK45, rtol 1e-10, atol 1e-12."""
    from scipy.integrate import solve_ivp

    R = len(x0)
    nt = int(round(t_end / dt)) + 1
    t = np.arange(nt) * dt
    xn = np.full((R, nt, 2), np.nan)
    xp = np.full((R, nt, 2), np.nan)
    esc = np.full(R, np.inf)
    ev = _escape_event(bound, joint=False)
    for r in range(R):
        for start, arr in ((x0[r], xn), (x0[r] + dx0[r], xp)):
            sol = solve_ivp(lambda _t, z: mc_field(z), (0.0, t_end), start, method="RK45",
                            t_eval=t, rtol=1e-10, atol=1e-12, events=ev)
            arr[r, : sol.y.shape[1]] = sol.y.T
            if sol.t_events[0].size:
                esc[r] = min(esc[r], float(sol.t_events[0][0]))
    return Trajectories(t, xn, xp - xn, esc)


