"""Norms, matrix measure, the log norm's derivatives, the pointwise measure.

The classical ``mu_p(A)``, ``eq:gradient_log_norm`` and ``eq:hessian_matrix``,
the constants ``C_p`` and ``K_p``, and the finite-amplitude measure ``m_p(phi;
x, dx)`` (``eq:lognorm_first``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..errors import FalmError, short

VectorField = Callable[[np.ndarray], np.ndarray]


class MeasureError(FalmError, ValueError):
    """Bad input to the analysis functions (shape, p, non-finite, zero perturbation)."""


# -- input checks ---------------------------------------------------------------------
#: what converting a value that is not a real number raises: text, None, complex, an int
#: beyond the float range
NOT_REAL = (TypeError, ValueError, OverflowError)


def as_real(name: str, a) -> np.ndarray:
    """Return ``a`` as a float array; MeasureError naming it when it is not real numbers.

    Complex values are refused, not cast (numpy would drop the imaginary part).
    """
    try:
        arr = np.asarray(a)
        if np.iscomplexobj(arr):
            raise TypeError
        return arr if arr.dtype == np.float64 else arr.astype(float)
    except NOT_REAL:
        raise MeasureError(f"{name} must be real numbers, got {short(repr(a), 40)}") from None


def check_p(p: float) -> float:
    try:
        if isinstance(p, complex):
            raise TypeError
        p = float(p)
    except NOT_REAL:
        raise MeasureError(f"p must be a number >= 1 or inf, got {short(repr(p), 40)}") \
            from None
    if not p >= 1.0:  # also refuses NaN
        raise MeasureError(f"p must be >= 1 (or inf), got {p!r}")
    return p


def as_finite(name: str, a, ndim_min: int = 1) -> np.ndarray:
    arr = as_real(name, a)
    if arr.ndim < ndim_min:
        raise MeasureError(f"{name} must have at least {ndim_min} dimension(s), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasureError(f"{name} contains NaN or infinite values")
    return arr


def _square(A) -> np.ndarray:
    A = as_finite("A", A, 2)
    if A.shape[-1] != A.shape[-2]:
        raise MeasureError(f"A must be square (..., n, n), got shape {A.shape}")
    return A


def vector_norm(x: np.ndarray, p: float) -> np.ndarray:
    """l_p norm over the last axis (scaled, so no overflow)."""
    p = check_p(p)
    a = np.abs(as_real("x", x))
    if a.ndim < 1 or a.shape[-1] == 0:
        raise MeasureError(f"x must have at least one element on its last axis, got {a.shape}")
    m = a.max(axis=-1)
    if math.isinf(p):
        return m
    safe = np.where(m > 0, m, 1.0)
    s = a / safe[..., None]
    if p == 2.0:
        r = np.sqrt(np.einsum("...i,...i->...", s, s))
    elif p == 1.0:
        r = s.sum(axis=-1)
    else:
        r = (s**p).sum(axis=-1) ** (1.0 / p)
    return np.where(m > 0, m * r, 0.0)


# -- classical matrix measure -----------------------------------------------------------
def matrix_norm(A, p: float = 2) -> np.ndarray:
    """Induced matrix norm ``||A||_p`` (shape (..., n, n) -> (...)).

    Closed forms for p = 1 (largest column sum), 2 (largest singular value), inf
    (largest row sum); other p by maximising ``||A x||_p / ||x||_p`` from many
    starts (a lower estimate, exact to rounding for the small matrices of GNC models).
    """
    A = as_finite("A", A, 2)
    p = check_p(p)
    if p == 1.0:
        return np.abs(A).sum(axis=-2).max(axis=-1)
    if math.isinf(p):
        return np.abs(A).sum(axis=-1).max(axis=-1)
    if p == 2.0:
        return np.linalg.norm(A, ord=2, axis=(-2, -1))
    flat = A.reshape(-1, *A.shape[-2:])
    return np.array([_pnorm_power(M, p) for M in flat]).reshape(A.shape[:-2])


def _starts(n: int, extra: int, seed: int = 12345) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    eye = np.eye(n)
    cands = list(eye) + [np.ones(n)] + list(rng.standard_normal((extra, n)))
    if n <= 6:
        signs = np.array(np.meshgrid(*([[-1.0, 1.0]] * n))).reshape(n, -1).T
        cands += list(signs)
    return cands


def _maximise_homogeneous(fun: Callable[[np.ndarray], float], n: int, extra: int = 12) -> float:
    """Max of a degree-0 homogeneous function of x != 0: multi-start Nelder-Mead."""
    from scipy.optimize import minimize

    vals = []
    starts = _starts(n, extra)
    scored = sorted(starts, key=lambda x: -fun(x))
    for x0 in scored[:3]:
        res = minimize(lambda z: -fun(z) if np.any(z) else 1e300, x0, method="Nelder-Mead",
                       options={"xatol": 1e-12, "fatol": 1e-16, "maxiter": 1500 * n})
        vals.append(-float(res.fun))
    vals.extend(fun(x) for x in starts)
    return max(vals)


def _pnorm_power(M: np.ndarray, p: float) -> float:
    n = M.shape[1]
    inv = 1.0 / p

    def ratio(x: np.ndarray) -> float:  # lean: called thousands of times
        ax = np.abs(x)
        m = ax.max()
        y = np.abs(M @ x) / m
        return float((y**p).sum() ** inv / ((ax / m) ** p).sum() ** inv)

    return _maximise_homogeneous(ratio, n)


def matrix_measure(A, p: float = 2) -> np.ndarray:
    """Dahlquist logarithmic norm ``mu_p(A)`` (``thm:consistency``), shape (..., n, n) -> (...).

    p = 1: ``max_j (a_jj + sum_{i != j} |a_ij|)``; p = 2: ``lambda_max((A + A^T)/2)``;
    p = inf: ``max_i (a_ii + sum_{j != i} |a_ij|)``. Other p >= 1: the derivative
    at ``h = 0+`` of the limit ``(||I + h A||_p - 1) / h``, i.e. the largest
    ``g_p(x)^T A x`` over ``x != 0`` (``eq:lognorm_first``), maximised from many
    starts. :func:`matrix_measure_limit` evaluates the limit quotient itself.
    """
    A = _square(A)
    p = check_p(p)
    if p == 2.0:
        return np.linalg.eigvalsh(0.5 * (A + np.swapaxes(A, -1, -2)))[..., -1]
    diag = np.diagonal(A, axis1=-2, axis2=-1)
    absA = np.abs(A)
    if p == 1.0:
        return (diag + absA.sum(axis=-2) - np.abs(diag)).max(axis=-1)
    if math.isinf(p):
        return (diag + absA.sum(axis=-1) - np.abs(diag)).max(axis=-1)
    flat = A.reshape(-1, *A.shape[-2:])

    def first_order(x: np.ndarray, M: np.ndarray) -> float:  # g_p(x)^T M x, lean
        u = x / np.abs(x).max()
        w = np.abs(u) ** (p - 1.0) * np.sign(u)
        return float(w @ (M @ u) / (np.abs(u) ** p).sum())

    out = [_maximise_homogeneous(lambda x, M=M: first_order(x, M), M.shape[0]) for M in flat]
    return np.array(out).reshape(A.shape[:-2])


def matrix_measure_limit(A, p: float, h: float | None = None) -> np.ndarray:
    """``mu_p(A)`` straight from its limit definition (any p >= 1).

    ``(||I + h A||_p - 1)/h`` at ``h`` and ``h/2``, combined by Richardson
    extrapolation (error O(h^2)), with the induced norm of :func:`matrix_norm`;
    ``h`` defaults to ``1e-3 / ||A||_1``. Independent of :func:`matrix_measure`'s
    route for general p, so each checks the other.
    """
    A = _square(A)
    p = check_p(p)
    flat = A.reshape(-1, *A.shape[-2:])
    out = []
    for M in flat:
        scale = float(np.abs(M).sum(axis=0).max()) or 1.0
        hh = h if h is not None else 1e-3 / scale
        eye = np.eye(M.shape[0])
        q1 = (float(matrix_norm(eye + hh * M, p)) - 1.0) / hh
        q2 = (float(matrix_norm(eye + 0.5 * hh * M, p)) - 1.0) / (0.5 * hh)
        out.append(2.0 * q2 - q1)
    return np.array(out).reshape(A.shape[:-2])


# -- gradient, Hessian and constants -----------------------------------------------------
def _check_dx(dx) -> np.ndarray:
    dx = as_finite("dx", dx)
    if np.any(np.all(dx == 0.0, axis=-1)):
        raise MeasureError("dx must be a non-zero perturbation (||dx|| > 0)")
    return dx


def log_norm_grad(dx, p: float = 2) -> np.ndarray:
    """Gradient of ``ln ||dx||_p`` (``eq:gradient_log_norm``), shape (..., n).

    ``g_i = dx_i |dx_i|^(p-2) / ||dx||_p^p``. Where the norm is not differentiable
    (p = 1 with zero components, p = inf with tied maxima) this returns one
    subgradient: zero on zero components (p = 1), the first maximal index (p = inf).
    """
    p = check_p(p)
    dx = _check_dx(dx)
    r = vector_norm(dx, p)[..., None]
    if math.isinf(p):
        i = np.argmax(np.abs(dx), axis=-1)
        g = np.zeros_like(dx)
        np.put_along_axis(g, i[..., None], np.sign(np.take_along_axis(dx, i[..., None], -1)), -1)
        return g / r
    u = dx / r  # scaled: no overflow for large amplitudes
    return np.sign(u) * np.abs(u) ** (p - 1.0) / r


def log_norm_hessian(dx, p: float = 2) -> np.ndarray:
    """Hessian of ``ln ||dx||_p`` (``eq:hessian_matrix``), shape (..., n, n).

    ``(p - 1) diag(|dx|^(p-2)) / ||dx||_p^p - p g g^T`` where it exists: for
    p = 2 it is ``I/r^2 - 2 dx dx^T / r^4``. p = 1 and p = inf give the almost-
    everywhere Hessian ``-g g^T`` (the norm is piecewise linear); for 1 < p < 2 a
    zero component makes it unbounded and this raises MeasureError.
    """
    p = check_p(p)
    dx = _check_dx(dx)
    g = log_norm_grad(dx, p)
    outer = g[..., :, None] * g[..., None, :]
    if p == 1.0 or math.isinf(p):
        return -outer
    if p < 2.0 and np.any(dx == 0.0):
        raise MeasureError(f"the Hessian of ln||dx||_p is unbounded at zero components for p={p}")
    r = vector_norm(dx, p)[..., None]
    u = np.abs(dx / r)
    diag = (p - 1.0) * u ** (p - 2.0) / r**2
    return diag[..., :, None] * np.eye(dx.shape[-1]) - p * outer


def norm_constants(p: float = 2) -> tuple[float, float]:
    """``(C_p, K_p)`` of ``lem:hessian_bound`` and ``prop:variance`` in the l_p norm.

    With the Lipschitz constants ``L_b`` measured in l_p (``||db||_p <= L ||dx||_p``):

    * ``K_p = 1`` for every p: Hoelder gives ``(g^T db)^2 <= ||g||_q^2 ||db||_p^2``
      and ``||g||_q = 1 / ||dx||_p`` exactly (q = p/(p-1)).
    * ``C_p`` bounds ``v^T (grad^2 V) v <= C_p ||v||_p^2 / ||dx||_p^2``, the one
      side the mean bound uses. For p >= 2, Hoelder with exponents p/(p-2), p/2 on
      the diagonal term gives ``C_p = p - 1``, attained at dx = (1, 1), v = (1, -1)
      (so ``C_2 = 1``, theory.md). For 1 <= p < 2 and p = inf the norm is not C^2 on
      the coordinate planes (the Hessian is unbounded there, or Ito's formula
      needs a local-time term): no finite constant exists and ``C_p = inf``.
    """
    p = check_p(p)
    if math.isinf(p) or p < 2.0:
        return math.inf, 1.0
    return p - 1.0, 1.0


# -- finite-amplitude measure ----------------------------------------------------------
def phi_delta(phi: VectorField, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    try:
        f1 = np.asarray(phi(x + dx), dtype=float)
        f0 = np.asarray(phi(x), dtype=float)
    except MeasureError:
        raise
    except Exception as err:  # the user's callable: say which call failed
        raise MeasureError(f"phi failed on arrays of shape {x.shape}: {err}") from None
    if f1.shape != x.shape or f0.shape != x.shape:
        raise MeasureError(
            f"phi must map arrays (..., n) to the same shape; got {f0.shape} for {x.shape}"
        )
    return f1 - f0


def fa_measure_delta(dx, dphi, p: float = 2) -> np.ndarray:
    """Return ``m_p`` from a perturbation and its increment (``eq:lognorm_def``).

    The one-sided limit ``lim_{h->0+} (||dx + h dphi||_p - ||dx||_p) / (h ||dx||_p)``:

    * p = 2: ``<dx, dphi> / ||dx||^2``; 1 < p < inf: ``<g_p(dx), dphi>`` (``eq:lognorm_first``);
    * p = 1: ``(sum_{dx_i != 0} sign(dx_i) dphi_i + sum_{dx_i = 0} |dphi_i|) / ||dx||_1``;
    * p = inf: ``max over i with |dx_i| = ||dx||_inf of sign(dx_i) dphi_i / ||dx||_inf``.
    """
    p = check_p(p)
    dx = _check_dx(dx)
    dphi = as_finite("dphi", dphi)
    if dphi.shape != dx.shape:
        raise MeasureError(f"dphi shape {dphi.shape} differs from dx shape {dx.shape}")
    r = vector_norm(dx, p)
    if p == 2.0:
        u = dx / r[..., None]
        return np.einsum("...i,...i->...", u, dphi) / r
    if p == 1.0:
        s = np.where(dx != 0.0, np.sign(dx) * dphi, np.abs(dphi))
        return s.sum(axis=-1) / r
    if math.isinf(p):
        tie = np.abs(dx) == r[..., None]
        v = np.where(tie, np.sign(dx) * dphi, -np.inf)
        return v.max(axis=-1) / r
    return np.einsum("...i,...i->...", log_norm_grad(dx, p), dphi)


def fa_measure(phi: VectorField, x, dx, p: float = 2) -> np.ndarray:
    """Pointwise finite-amplitude measure ``m_p(phi; x, dx)`` (``eq:lognorm_def``).

    Args:
        phi: vector field, called on arrays (..., n).
        x: base points, shape (..., n).
        dx: finite perturbations, shape (..., n) (broadcast against x), non-zero.
        p: norm order, >= 1 or inf.

    Returns:
        ``m_p`` of each pair, shape (...): the exact one-sided limit of the
        definition with ``dphi = phi(x + dx) - phi(x)`` (see :func:`fa_measure_delta`).
        ``mu_p(phi)`` is its supremum over pairs (:func:`fa_measure_sup`).
    """
    p = check_p(p)
    x = as_finite("x", x)
    dx = _check_dx(dx)
    try:
        x, dx = np.broadcast_arrays(x, dx)
    except ValueError:
        raise MeasureError(f"x {x.shape} and dx {dx.shape} do not broadcast") from None
    return fa_measure_delta(dx, phi_delta(phi, x, dx), p)


