"""Suprema over a region, and a finite-difference Jacobian.

``mu_p(phi)`` and ``L_p(phi)`` estimated by search, from below: the result
carries the maximising pair so it can be checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .core import (
    MeasureError,
    VectorField,
    as_finite,
    check_p,
    fa_measure,
    phi_delta,
    vector_norm,
)


# -- regions and supremum estimates ---------------------------------------------------
@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lo <= x <= hi`` (shape (n,) each)."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = as_finite("Box.lo", self.lo)
        hi = as_finite("Box.hi", self.hi)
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
    pts = as_finite("region", region, 1)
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
    p = check_p(p)
    return _sup_search(lambda x, d: fa_measure(phi, x, d, p), region, amplitude, p,
                       samples, local, seed)


def lipschitz_estimate(phi: VectorField, region: Region, amplitude: float, p: float = 2, *,
                       samples: int = 20000, local: int = 8, seed: int = 0) -> SupResult:
    """Estimate ``L_p(phi) = sup ||phi(x + dx) - phi(x)||_p / ||dx||_p`` (same search).

    The constant of ``eq:lognorm_subadd`` and ``eq:lognorm_bounds``, over pairs as
    in :func:`fa_measure_sup`; a lower estimate of the supremum.
    """
    p = check_p(p)

    def ratio(x: np.ndarray, d: np.ndarray) -> np.ndarray:
        return vector_norm(phi_delta(phi, x, d), p) / vector_norm(d, p)

    return _sup_search(ratio, region, amplitude, p, samples, local, seed)


def jacobian(phi: Callable[[np.ndarray], np.ndarray], x, *, step: float | None = None
             ) -> np.ndarray:
    """Jacobian of a map ``(..., n) -> (..., m)`` at ``x`` by central differences.

    Returns shape (..., m, n). ``step`` defaults to ``eps^(1/3) max(1, |x_j|)`` per
    coordinate (the step that balances truncation and rounding for central
    differences). Pass an analytic Jacobian instead where one is known (e.g.
    :class:`falm_monitor.measure.projected.ProjectedModel` ``h_jac``).
    """
    x = as_finite("x", x)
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


