"""Projected and data-constrained dynamics (Section "Data-Constrained and Projected").

For an observation or constraint map ``h(x) in R^k`` with Jacobian ``H (k, n)``:

* :func:`projection` -- ``Pi = I - H^T (H H^T)^{-1} H`` (``eq:projection``),
* :func:`injection` -- data-injection operator ``C = H^T (H H^T)^{-1}``
  (``thm:projected_bound``),
* :func:`projected_parameters` -- ``(alpha_proj, beta_proj, j_proj)`` from the
  effective drift ``Pi f + C (ybar - d_t h)`` and the diffusion fields given by
  the columns ``C^j`` (``eq:projected_mean_bound``, ``prop:data_variance``).

``H H^T`` must be invertible (the paper's regularity assumption): a rank-deficient
``H`` is refused with :class:`ProjectionError`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import (
    MeasureError,
    Region,
    VectorField,
    fa_measure_sup,
    jacobian,
    lipschitz_estimate,
    risk_index,
    transient_parameters,
)


class ProjectionError(MeasureError):
    """``H H^T`` is singular, or an observation map has the wrong shape."""


def _gram_solve(H: np.ndarray) -> np.ndarray:
    """Return ``(H H^T)^{-1} H`` for H of shape (..., k, n), refusing a singular Gram."""
    H = np.asarray(H, dtype=float)
    if H.ndim < 2:
        raise ProjectionError(f"H must have shape (..., k, n), got {H.shape}")
    if not np.all(np.isfinite(H)):
        raise ProjectionError("H contains NaN or infinite values")
    k, n = H.shape[-2:]
    if k > n:
        raise ProjectionError(f"H H^T is singular: H has more rows ({k}) than columns ({n})")
    G = H @ np.swapaxes(H, -1, -2)
    s = np.linalg.svd(H, compute_uv=False)
    rank_tol = s[..., :1] * max(k, n) * np.finfo(float).eps
    if np.any(s[..., -1:] <= rank_tol):
        raise ProjectionError(
            f"H H^T is singular (H has rank < {k}): the projection of eq:projection "
            "needs independent observation rows"
        )
    return np.linalg.solve(G, H)


def projection(H) -> np.ndarray:
    """``Pi = I - H^T (H H^T)^{-1} H`` (``eq:projection``), shape (..., n, n).

    An orthogonal projector onto the null space of H: ``Pi @ Pi = Pi`` and
    ``Pi @ H^T = 0``.
    """
    H = np.asarray(H, dtype=float)
    W = _gram_solve(H)
    n = H.shape[-1]
    return np.eye(n) - np.swapaxes(H, -1, -2) @ W


def injection(H) -> np.ndarray:
    """Data-injection operator ``C = H^T (H H^T)^{-1}`` (``thm:projected_bound``), (..., n, k).

    ``H C = I_k``: an observation increment enters the state through C.
    """
    W = _gram_solve(np.asarray(H, dtype=float))
    return np.swapaxes(W, -1, -2)  # (H H^T)^{-1} symmetric: ((G^{-1} H))^T = H^T G^{-1}


@dataclass(frozen=True)
class ProjectedModel:
    """A projected system: drift ``f``, observation map ``h`` and its data.

    ``h`` maps (..., n) -> (..., k); ``h_jac`` (optional) maps (..., n) ->
    (..., k, n), otherwise finite differences of ``h`` are used. ``ybar`` is the
    observation mean rate (k,) and ``dth`` the explicit time derivative of h, a
    callable (..., n) -> (..., k) or None for a time-invariant h.
    """

    f: VectorField
    h: Callable[[np.ndarray], np.ndarray]
    ybar: np.ndarray
    h_jac: Callable[[np.ndarray], np.ndarray] | None = None
    dth: Callable[[np.ndarray], np.ndarray] | None = None

    def H(self, x: np.ndarray) -> np.ndarray:
        if self.h_jac is not None:
            return np.asarray(self.h_jac(x), dtype=float)
        return jacobian(self.h, x)

    def effective_drift(self, x: np.ndarray) -> np.ndarray:
        """``Pi(x) f(x) + C(x) (ybar - d_t h(x))``: the drift of ``eq:projected_sde``."""
        x = np.asarray(x, dtype=float)
        H = self.H(x)
        Pi = projection(H)
        C = injection(H)
        ybar = np.asarray(self.ybar, dtype=float)
        rhs = ybar - (np.asarray(self.dth(x), dtype=float) if self.dth else 0.0)
        rhs = np.broadcast_to(rhs, x.shape[:-1] + (H.shape[-2],))
        fx = np.asarray(self.f(x), dtype=float)
        return np.einsum("...ij,...j->...i", Pi, fx) + np.einsum("...ij,...j->...i", C, rhs)

    def injection_column(self, j: int) -> VectorField:
        """Return the diffusion field ``x -> C^j(x)`` (j-th column of the injection operator)."""
        def col(x: np.ndarray) -> np.ndarray:
            return injection(self.H(np.asarray(x, dtype=float)))[..., :, j]
        return col


def projected_parameters(model: ProjectedModel, region: Region, amplitude: float,
                         p: float = 2, **search) -> tuple[float, float, float]:
    """``(alpha_proj, beta_proj, j_proj)`` of a projected model over a region.

    ``alpha_proj = mu_p(Pi f + C (ybar - d_t h)) + (C_p/2) sum_j L_{C^j}^2``
    (``eq:projected_mean_bound``), ``beta_proj = K_p^2 sum_j L_{C^j}^2``
    (``prop:data_variance``), ``j_proj = alpha_proj^2 / beta_proj``. The measure
    and the Lipschitz constants are estimates (:func:`fa_measure_sup`,
    :func:`lipschitz_estimate`); ``search`` passes samples/local/seed on. A
    constant H makes the columns constant, so ``beta_proj = 0`` and ``j_proj``
    is its limit (inf).
    """
    mu = fa_measure_sup(model.effective_drift, region, amplitude, p, **search).value
    k = int(np.asarray(model.ybar).reshape(-1).shape[0])
    ls = [lipschitz_estimate(model.injection_column(j), region, amplitude, p, **search).value
          for j in range(k)]
    alpha, beta = transient_parameters(mu, ls, p)
    return alpha, beta, float(risk_index(alpha, beta))
