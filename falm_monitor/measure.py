"""Finite-amplitude logarithmic measure and the analytic transient bounds.

The paper's theory (Sections "Logarithmic Norm in the Lipschitz Sense",
"Transient Growth", "Probabilistic Bounds", "Design Implications") as functions
over numpy arrays. Shapes: a state or perturbation is an array ``(..., n)``;
functions are vectorised over the leading axes. A vector field ``phi`` is a
callable mapping an array ``(..., n)`` to ``(..., n)`` (it is called with many
points at once).

Quantities and where they come from:

* :func:`matrix_measure` -- Dahlquist measure ``mu_p(A)`` (``thm:consistency``).
* :func:`fa_measure` -- pointwise finite-amplitude measure ``m_p(phi; x, dx)``,
  the one-sided limit of ``eq:lognorm_def`` (``eq:lognorm_first``).
* :func:`fa_measure_sup` -- an *estimate* of ``mu_p(phi)`` over a region,
  the supremum of ``m_p`` (``def:lognorm``), by sampling and local maximisation.
* :func:`lipschitz_estimate` -- an estimate of ``L_p(phi)``.
* :func:`log_norm_grad`, :func:`log_norm_hessian` -- ``eq:gradient_log_norm``,
  ``eq:hessian_matrix``; :func:`norm_constants` -- ``C_p`` (``lem:hessian_bound``)
  and ``K_p`` (``prop:variance``).
* :func:`transient_parameters` -- ``alpha`` (``eq:alpha``) and ``beta``
  (``eq:beta``); :func:`risk_index` (``eq:risk_metric``);
  :func:`chernoff_bound` (``eq:final_probability_bound``, sign rule of theory.md s.3).
* :func:`rank_designs` -- Section "Design Implications": order candidates by the
  Chernoff bound, ``alpha > 0`` worst.

Estimates from below: a supremum found by search can miss the true one, so
:func:`fa_measure_sup` and :func:`lipschitz_estimate` return lower estimates and
say so; their result carries the maximising pair so it can be checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import FalmError
from .estimator.rules import risk_batch

VectorField = Callable[[np.ndarray], np.ndarray]


class MeasureError(FalmError, ValueError):
    """Bad input to the analysis functions (shape, p, non-finite, zero perturbation)."""


# -- input checks ---------------------------------------------------------------------
def _check_p(p: float) -> float:
    try:
        p = float(p)
    except (TypeError, ValueError):
        raise MeasureError(f"p must be a number >= 1 or inf, got {p!r}") from None
    if not p >= 1.0:  # also refuses NaN
        raise MeasureError(f"p must be >= 1 (or inf), got {p!r}")
    return p


def _as_finite(name: str, a, ndim_min: int = 1) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise MeasureError(f"{name} must be an array of numbers") from None
    if arr.ndim < ndim_min:
        raise MeasureError(f"{name} must have at least {ndim_min} dimension(s), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasureError(f"{name} contains NaN or infinite values")
    return arr


def _square(A) -> np.ndarray:
    A = _as_finite("A", A, 2)
    if A.shape[-1] != A.shape[-2]:
        raise MeasureError(f"A must be square (..., n, n), got shape {A.shape}")
    return A


def vector_norm(x: np.ndarray, p: float) -> np.ndarray:
    """l_p norm over the last axis (scaled, so no overflow)."""
    p = _check_p(p)
    a = np.abs(np.asarray(x, dtype=float))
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
    A = _as_finite("A", A, 2)
    p = _check_p(p)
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
    p = _check_p(p)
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
    p = _check_p(p)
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
    dx = _as_finite("dx", dx)
    if np.any(np.all(dx == 0.0, axis=-1)):
        raise MeasureError("dx must be a non-zero perturbation (||dx|| > 0)")
    return dx


def log_norm_grad(dx, p: float = 2) -> np.ndarray:
    """Gradient of ``ln ||dx||_p`` (``eq:gradient_log_norm``), shape (..., n).

    ``g_i = dx_i |dx_i|^(p-2) / ||dx||_p^p``. Where the norm is not differentiable
    (p = 1 with zero components, p = inf with tied maxima) this returns one
    subgradient: zero on zero components (p = 1), the first maximal index (p = inf).
    """
    p = _check_p(p)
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
    p = _check_p(p)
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
    p = _check_p(p)
    if math.isinf(p) or p < 2.0:
        return math.inf, 1.0
    return p - 1.0, 1.0


# -- finite-amplitude measure ----------------------------------------------------------
def _phi_delta(phi: VectorField, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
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
    p = _check_p(p)
    dx = _check_dx(dx)
    dphi = _as_finite("dphi", dphi)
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
    p = _check_p(p)
    x = _as_finite("x", x)
    dx = _check_dx(dx)
    try:
        x, dx = np.broadcast_arrays(x, dx)
    except ValueError:
        raise MeasureError(f"x {x.shape} and dx {dx.shape} do not broadcast") from None
    return fa_measure_delta(dx, _phi_delta(phi, x, dx), p)


# -- regions and supremum estimates ---------------------------------------------------
@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lo <= x <= hi`` (shape (n,) each)."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = _as_finite("Box.lo", self.lo)
        hi = _as_finite("Box.hi", self.hi)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise MeasureError(f"Box bounds must be vectors of one shape, got {lo.shape}, "
                               f"{hi.shape}")
        if np.any(hi < lo):
            raise MeasureError("Box needs lo <= hi in every coordinate")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def dim(self) -> int:
        return len(self.lo)

    def sample(self, rng: np.random.Generator, m: int) -> np.ndarray:
        return self.lo + (self.hi - self.lo) * rng.random((m, self.dim))

    def clip(self, x: np.ndarray) -> np.ndarray:
        return np.clip(x, self.lo, self.hi)


Region = Box | np.ndarray


def _region(region: Region) -> tuple[Box | None, np.ndarray | None, int]:
    if isinstance(region, Box):
        return region, None, region.dim
    pts = _as_finite("region", region, 1)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or len(pts) == 0:
        raise MeasureError(f"a point-set region must have shape (m, n), got {pts.shape}")
    return None, pts, pts.shape[1]


@dataclass(frozen=True)
class SupResult:
    """A supremum estimate: ``value`` (a lower estimate of the supremum) at (x, dx)."""

    value: float
    x: np.ndarray
    dx: np.ndarray
    evaluations: int

    def __float__(self) -> float:
        return self.value


def _structured_directions(n: int, p: float, rng: np.random.Generator) -> np.ndarray:
    """Directions where l_1 / l_inf suprema sit: +-e_j and sign vectors (cube vertices)."""
    eye = np.eye(n)
    dirs = [eye, -eye]
    if n <= 8:
        signs = np.array(np.meshgrid(*([[-1.0, 1.0]] * n))).reshape(n, -1).T
    else:
        signs = rng.choice([-1.0, 1.0], size=(256, n))
    dirs.append(signs)
    d = np.concatenate(dirs)
    return d / vector_norm(d, p)[:, None]


def _sup_search(objective: Callable[[np.ndarray, np.ndarray], np.ndarray], region: Region,
                amplitude: float, p: float, samples: int, local: int, seed: int
                ) -> SupResult:
    box, pts, n = _region(region)
    amplitude = float(amplitude)
    if not (amplitude > 0 and math.isfinite(amplitude)):
        raise MeasureError(f"amplitude must be a positive finite number, got {amplitude!r}")
    rng = np.random.default_rng(seed)
    # random pairs: x in the region, dx in the l_p ball of radius `amplitude`
    xs = box.sample(rng, samples) if box is not None else pts[rng.integers(0, len(pts),
                                                                             samples)]
    u = rng.standard_normal((samples, n))
    sd = _structured_directions(n, p, rng)
    u[: len(sd)] = sd[: samples]
    u /= vector_norm(u, p)[:, None]
    radius = amplitude * rng.random(samples) ** (1.0 / n)
    radius[: len(sd)] = amplitude * rng.random(min(len(sd), samples))
    dxs = u * np.maximum(radius, 1e-3 * amplitude)[:, None]
    if box is not None:  # keep x + dx in the box (the definition's x, x + dx in U)
        dxs = box.clip(xs + dxs) - xs
        zero = np.all(dxs == 0, axis=1)
        dxs[zero] = u[zero] * 1e-3 * amplitude
    vals = objective(xs, dxs)
    evals = samples
    order = np.argsort(vals)[::-1]
    best_i = int(order[0])
    best = (float(vals[best_i]), xs[best_i], dxs[best_i])
    if local > 0:
        from scipy.optimize import minimize

        def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = z[:n]
            if box is not None:
                x = box.clip(x)
            d = z[n:]
            nd = float(vector_norm(d, p))
            if nd > amplitude:
                d = d * (amplitude / nd)
            if box is not None:
                d = box.clip(x + d) - x
            return x, d

        for i in order[:local]:
            x0, d0 = xs[i], dxs[i]
            fixed_x = pts is not None

            def f(z: np.ndarray, x0=x0, fixed_x=fixed_x) -> float:
                zz = np.concatenate([x0, z]) if fixed_x else z
                x, d = unpack(zz)
                if not np.any(d):
                    return 1e300
                return -float(objective(x[None], d[None])[0])

            z0 = d0 if fixed_x else np.concatenate([x0, d0])
            res = minimize(f, z0, method="Nelder-Mead",
                           options={"xatol": 1e-10, "fatol": 1e-13, "maxiter": 400 * len(z0)})
            evals += int(res.nfev)
            if -res.fun > best[0]:
                zz = np.concatenate([x0, res.x]) if fixed_x else res.x
                x, d = unpack(zz)
                best = (-float(res.fun), x, d)
    return SupResult(best[0], np.asarray(best[1]), np.asarray(best[2]), evals)


def fa_measure_sup(phi: VectorField, region: Region, amplitude: float, p: float = 2, *,
                   samples: int = 20000, local: int = 8, seed: int = 0) -> SupResult:
    """Estimate ``mu_p(phi)`` over a region with perturbations up to ``amplitude``.

    The supremum of :func:`fa_measure` over pairs ``(x, dx)`` with x in the region
    (a :class:`Box`, keeping ``x + dx`` inside it too, or an (m, n) point set),
    ``0 < ||dx||_p <= amplitude`` (``def:lognorm``). Random pairs (plus the
    coordinate and sign directions where l_1 / l_inf suprema lie), then
    Nelder-Mead from the ``local`` best. Seeded; a lower estimate of the supremum.
    """
    p = _check_p(p)
    return _sup_search(lambda x, d: fa_measure(phi, x, d, p), region, amplitude, p,
                       samples, local, seed)


def lipschitz_estimate(phi: VectorField, region: Region, amplitude: float, p: float = 2, *,
                       samples: int = 20000, local: int = 8, seed: int = 0) -> SupResult:
    """Estimate ``L_p(phi) = sup ||phi(x + dx) - phi(x)||_p / ||dx||_p`` (same search).

    The constant of ``eq:lognorm_subadd`` and ``eq:lognorm_bounds``, over pairs as
    in :func:`fa_measure_sup`; a lower estimate of the supremum.
    """
    p = _check_p(p)

    def ratio(x: np.ndarray, d: np.ndarray) -> np.ndarray:
        return vector_norm(_phi_delta(phi, x, d), p) / vector_norm(d, p)

    return _sup_search(ratio, region, amplitude, p, samples, local, seed)


def jacobian(phi: Callable[[np.ndarray], np.ndarray], x, *, step: float | None = None
             ) -> np.ndarray:
    """Jacobian of a map ``(..., n) -> (..., m)`` at ``x`` by central differences.

    Returns shape (..., m, n). ``step`` defaults to ``eps^(1/3) max(1, |x_j|)`` per
    coordinate (the step that balances truncation and rounding for central
    differences). Pass an analytic Jacobian instead where one is known (e.g.
    :class:`falm_monitor.projected.ProjectedModel` ``h_jac``).
    """
    x = _as_finite("x", x)
    n = x.shape[-1]
    h = step if step is not None else np.cbrt(np.finfo(float).eps) * np.maximum(1.0, np.abs(x))
    h = np.broadcast_to(np.asarray(h, dtype=float), x.shape)
    cols = []
    for j in range(n):
        e = np.zeros_like(x)
        e[..., j] = h[..., j]
        try:
            diff = np.asarray(phi(x + e), dtype=float) - np.asarray(phi(x - e), dtype=float)
        except Exception as err:  # the user's callable
            raise MeasureError(f"the map failed on arrays of shape {x.shape}: {err}") from None
        if diff.shape[:-1] != x.shape[:-1]:
            raise MeasureError(f"the map must keep the leading axes of {x.shape}, "
                               f"got {diff.shape}")
        cols.append(diff / (2.0 * h[..., j:j + 1]))
    return np.stack(cols, axis=-1)


# -- analytic transient parameters ---------------------------------------------------------
def transient_parameters(mu_f: float, lipschitz_b: Sequence[float] | float, p: float = 2
                         ) -> tuple[float, float]:
    """``(alpha, beta)`` of ``eq:alpha`` and ``eq:beta``.

    ``alpha = mu_p(f) + (C_p / 2) sum_j L_{b_j}^2`` and ``beta = K_p^2 sum_j L_{b_j}^2``
    with ``(C_p, K_p)`` of :func:`norm_constants` (p = 2: ``alpha = mu + sum L^2 / 2``,
    ``beta = sum L^2``). With diffusion and no finite ``C_p`` (p < 2, p = inf),
    alpha is inf: the bound does not exist in that norm.
    """
    c_p, k_p = norm_constants(p)
    mu_f = float(mu_f)
    if not math.isfinite(mu_f):
        raise MeasureError(f"mu_f must be finite, got {mu_f!r}")
    ls = np.atleast_1d(np.asarray(lipschitz_b, dtype=float))
    if ls.ndim != 1 or not np.all(np.isfinite(ls)) or np.any(ls < 0):
        raise MeasureError("lipschitz_b must be finite non-negative constants L_{b_j}")
    s2 = float(np.sum(ls * ls))
    alpha = mu_f + (0.5 * c_p * s2 if s2 > 0 else 0.0)
    return alpha, k_p * k_p * s2


def risk_index(alpha, beta) -> np.ndarray | float:
    """Transient-risk index ``J_risk = alpha^2 / beta`` (``eq:risk_metric``).

    Defined for ``beta > 0``; at ``beta = 0`` it is the limit (inf, or NaN when
    alpha = 0 too). Blind to the sign of alpha: large J with alpha > 0 is
    confident *growth* (theory.md section 3). Negative beta raises MeasureError.
    The same rule as the estimator's (:func:`falm_monitor.estimator.rules.risk_batch`)
    with no floor on beta.
    """
    a, b, _ = _risk_inputs(alpha, beta, 1.0)
    j = np.empty(a.shape)
    risk_batch(a, b, 0.0, 0.5, j, np.empty(a.shape))
    return float(j) if j.ndim == 0 else j


def chernoff_bound(alpha, beta, horizon) -> np.ndarray | float:
    """Chernoff bound on net amplification over ``horizon`` (``eq:final_probability_bound``).

    ``exp(-alpha^2 H / (2 beta)) = exp(-J_risk H / 2)`` for ``alpha <= 0``, and 1
    for ``alpha > 0``, where the bound says nothing (theory.md section 3). With
    ``beta = 0`` the increment is deterministic: 0 for alpha < 0, 1 for alpha = 0.
    The estimator's rule (:func:`falm_monitor.estimator.rules.risk_batch`) with no
    floor on beta.
    """
    a, b, h = _risk_inputs(alpha, beta, horizon)
    p = np.empty(a.shape)
    risk_batch(a, b, 0.0, 0.5 * h, np.empty(a.shape), p)
    return float(p) if p.ndim == 0 else p


def _risk_inputs(alpha, beta, horizon) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcast and check: no NaN, beta and horizon not negative."""
    a, b, h = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (alpha, beta,
                                                                          horizon)))
    if np.isnan(a).any() or np.isnan(b).any() or np.isnan(h).any():
        raise MeasureError("alpha, beta and horizon must not be NaN")
    if (b < 0).any() or (h < 0).any():
        raise MeasureError("beta and horizon must be >= 0")
    return a, b, h


# -- design ranking ----------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignRow:
    """One candidate in a :func:`rank_designs` table."""

    rank: int
    name: str
    alpha: float
    beta: float
    j_risk: float
    p_bound: float


def rank_designs(designs: Mapping[str, tuple[float, float]] | Iterable[tuple[str, float, float]],
                 horizon: float) -> list[DesignRow]:
    """Order candidate designs by transient risk (Section "Design Implications").

    ``designs`` maps a name to ``(alpha, beta)`` (or is a sequence of
    ``(name, alpha, beta)``). Ranked by the Chernoff bound over ``horizon``, lowest
    first; every ``alpha > 0`` design ranks below every contracting one (its bound
    is 1 whatever J_risk says), larger alpha worse; ties by larger J_risk.
    """
    items = list(designs.items()) if isinstance(designs, Mapping) else [
        (n, (a, b)) for n, a, b in designs]
    rows = []
    for name, (a, b) in items:
        a, b = float(a), float(b)
        rows.append((str(name), a, b, float(risk_index(a, b)), float(chernoff_bound(a, b,
                                                                                    horizon))))

    def key(r: tuple[str, float, float, float, float]) -> tuple:
        _, a, _, j, pb = r
        growing = a > 0
        jj = -j if math.isfinite(j) else -math.inf
        return (growing, a if growing else pb, jj)

    rows.sort(key=key)
    return [DesignRow(i + 1, *r) for i, r in enumerate(rows)]


def format_design_table(rows: Sequence[DesignRow]) -> str:
    """Return a plain-text table of :func:`rank_designs` rows."""
    head = f"{'rank':>4}  {'design':<20} {'alpha':>11} {'beta':>11} {'J_risk':>11} {'p_bound':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.rank:>4}  {r.name:<20} {r.alpha:>11.4g} {r.beta:>11.4g} "
                     f"{r.j_risk:>11.4g} {r.p_bound:>10.4g}")
    return "\n".join(lines)


def model_parameters(f: VectorField, diffusion: Sequence[VectorField], region: Region,
                     amplitude: float, p: float = 2, **search) -> dict[str, float]:
    """Analytic ``alpha``, ``beta``, ``J_risk`` of an Ito model over a region.

    ``mu_p(f)`` by :func:`fa_measure_sup` and each ``L_{b_j}`` by
    :func:`lipschitz_estimate` (both estimates), then :func:`transient_parameters`
    and :func:`risk_index`. ``search`` passes samples/local/seed on.
    """
    mu = fa_measure_sup(f, region, amplitude, p, **search).value
    ls = [lipschitz_estimate(b, region, amplitude, p, **search).value for b in diffusion]
    alpha, beta = transient_parameters(mu, ls, p)
    return {"mu_f": mu, "alpha": alpha, "beta": beta,
            "j_risk": float(risk_index(alpha, beta)), "lipschitz_b": ls}
