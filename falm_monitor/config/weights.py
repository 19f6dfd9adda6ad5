"""The weights of dX: the one rule that expands ``weights`` to what multiplies dX.

``weights`` holds one value (every element), one per component, one per element,
or n*n values: a full matrix W, row by row (:func:`weight_matrix`). dX = W (state -
reference) on every path (:class:`~falm_monitor.adapters.perturbation.Perturbation`).
With W = S^(-1/2) of the nominal error's covariance S, ||dX||^2 is the chi-square
statistic of the whitened error, and the logarithmic norm under ||W.|| is the one
of the transformed coordinates (mu_W(A) = mu(W A W^-1): doc/theory.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from ..interfaces import ARR, PLANAR_SIZES, REACH, SIZES
from .params import ConfigError


class MonitorConfig(Protocol):
    """What of a :class:`~.schema.MonitorConfig` the weights need (the schema imports us)."""

    components: Sequence[str]
    planar: bool
    array_indices: Sequence[int]
    weights: Sequence[float]
    estimator: Any


def element_sizes(config: MonitorConfig) -> list[int]:
    """Return the number of dX elements of each configured component."""
    sizes_of = PLANAR_SIZES if config.planar else SIZES
    return [len(config.array_indices) if c == ARR else sizes_of[c] for c in config.components]


#: a full weight matrix may be at most this ill-conditioned (sigma_max / sigma_min): beyond,
#: one direction of dX would be weighed a hundred million times another, and a covariance
#: that singular is a sign of too little nominal data (shrink it toward its diagonal)
MAX_CONDITION = 1e8


def weight_matrix(config: MonitorConfig) -> np.ndarray | None:
    """Return the full weight matrix W (n x n) ``weights`` gives, or None.

    ``weights`` with n*n values (n > 1 elements of dX) is W row by row: dX = W (state
    - reference), so ||dX|| is the whitened error when W = S^(-1/2) (or the inverse
    Cholesky factor) of the nominal error's covariance S. A diagonal W is the
    per-element form (None here, so both give the same bytes). Raises ConfigError
    when W is not finite, not symmetric positive definite nor triangular with a
    positive diagonal, or more ill-conditioned than :data:`MAX_CONDITION`.
    """
    n = sum(element_sizes(config))
    w = list(config.weights)
    if n < 2 or len(w) != n * n:
        return None
    W = np.array(w, dtype=float).reshape(n, n)
    name = f"parameter 'weights' ({n}x{n} matrix)"
    if not np.isfinite(W).all():
        raise ConfigError(f"{name}: not finite")
    off = W - np.diag(np.diag(W))
    if not off.any():
        return None
    scale = float(np.abs(W).max())
    if np.abs(W - W.T).max() <= 1e-12 * scale:
        if not np.linalg.eigvalsh(0.5 * (W + W.T)).min() > 0.0:
            raise ConfigError(f"{name}: symmetric but not positive definite; give S^(-1/2) "
                              "of a covariance S (falm calibrate proposes it)")
    elif not ((np.triu(W, 1) == 0).all() or (np.tril(W, -1) == 0).all()):
        raise ConfigError(f"{name}: neither symmetric positive definite nor triangular; "
                          "give S^(-1/2) or the inverse Cholesky factor of S")
    elif not (np.diag(W) > 0).all():
        raise ConfigError(f"{name}: a triangular factor needs a positive diagonal")
    sv = np.linalg.svd(W, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if not cond <= MAX_CONDITION:
        raise ConfigError(f"{name}: condition number {cond:.3g} over {MAX_CONDITION:g} (one "
                          "direction weighed far above another): shrink the covariance")
    return W


def element_weights(config: MonitorConfig) -> list[float]:
    """Return the weight of each element of dX, from ``weights`` (the one expansion rule).

    One value weighs every element, one per component weighs its elements, one per
    element, or n*n values a full matrix (:func:`weight_matrix`; its diagonal here).
    Raises ConfigError when the count fits none of them.
    """
    comps = list(config.components)
    sizes = element_sizes(config)
    dim = sum(sizes)
    w = [float(v) for v in config.weights]
    if len(w) == 1:
        return w * dim
    if len(w) == len(comps):
        return [wi for wi, n in zip(w, sizes) for _ in range(n)]
    if len(w) == dim:
        return w
    if dim > 1 and len(w) == dim * dim:
        return [w[i * dim + i] for i in range(dim)]
    raise ConfigError(f"parameter 'weights': {len(w)} values fit neither 1, the {len(comps)} "
                      f"components, the {dim} elements of dX nor a {dim}x{dim} matrix")


def reach_of(config: MonitorConfig) -> float:
    """Return the largest ||dX||_p any data could give: the weights times :data:`REACH`.

    With a full matrix, |W| times the reach of each element: a bound, by the triangle
    inequality, whatever p.
    """
    comps = list(config.components)
    bounds = [REACH[c] for c, n in zip(comps, element_sizes(config)) for _ in range(n)]
    W = weight_matrix(config)
    if W is None:
        v = [w * b for w, b in zip(element_weights(config), bounds)]
    else:
        v = (np.abs(W) @ np.array(bounds)).tolist()
    p = float(config.estimator.p)
    if math.isinf(p):
        return max(v)
    top = max(v)
    if top <= 0.0:
        return 0.0
    return top * sum((x / top) ** p for x in v) ** (1.0 / p)



# W x, each row summed in column order on both paths (not BLAS, whose order and fused
# multiply-adds differ): the node's dX and the replay's are then the same bits.
def matvec(W: tuple, x: list[float]) -> list[float]:
    """Return W x for one sample (W as a tuple of rows)."""
    out = []
    for row in W:
        acc = row[0] * x[0]
        for j in range(1, len(row)):
            acc += row[j] * x[j]
        out.append(acc)
    return out


def matvec_batch(W: tuple, X: np.ndarray) -> np.ndarray:
    """Return the rows of X (N, n) times W: :func:`matvec` on each, the same bits."""
    out = np.empty_like(X)
    for i, row in enumerate(W):
        acc = row[0] * X[:, 0]
        for j in range(1, len(row)):
            acc = acc + row[j] * X[:, j]
        out[:, i] = acc
    return out


def weigh(config: MonitorConfig, dx: np.ndarray) -> np.ndarray:
    """Return unweighted differences (N, n) weighted as the configuration says (W dx)."""
    W = weight_matrix(config)
    if W is None:
        return np.asarray(dx, dtype=float) * np.array(element_weights(config))
    return matvec_batch(tuple(tuple(float(v) for v in row) for row in W),
                        np.asarray(dx, dtype=float))


__all__ = ["MAX_CONDITION", "element_sizes", "element_weights", "matvec", "matvec_batch",
           "reach_of", "weigh", "weight_matrix"]
