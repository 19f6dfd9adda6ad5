"""Transient parameters, the risk index, the Chernoff bound, design ranking.

``eq:alpha``, ``eq:beta``, ``eq:risk_metric``, ``eq:final_probability_bound``
(with the sign rule) and Section "Design Implications".
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import short
from ..estimator.rules import risk_batch
from .core import NOT_REAL, MeasureError, VectorField, as_real, norm_constants
from .sup import Region, fa_measure_sup, lipschitz_estimate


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
    m = as_real("mu_f", mu_f)
    if m.ndim or not math.isfinite(float(m)):
        raise MeasureError(f"mu_f must be one finite number, got {short(repr(mu_f), 40)}")
    mu_f = float(m)
    ls = np.atleast_1d(as_real("lipschitz_b", lipschitz_b))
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
    try:
        a, b, h = np.broadcast_arrays(*(as_real(n, v) for n, v in (
            ("alpha", alpha), ("beta", beta), ("horizon", horizon))))
    except ValueError as err:
        if isinstance(err, MeasureError):
            raise
        raise MeasureError(f"alpha, beta and horizon do not broadcast together ({err})"
                           ) from None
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
    try:
        items = list(designs.items()) if isinstance(designs, Mapping) else [
            (n, (a, b)) for n, a, b in designs]
        items = [(name, a, b) for name, (a, b) in items]
    except NOT_REAL:
        raise MeasureError("designs must map each name to (alpha, beta), or be (name, alpha, "
                           "beta) rows") from None
    h = as_real("horizon", horizon)
    if h.ndim:
        raise MeasureError(f"horizon must be one number, got shape {h.shape}")
    rows = []
    for name, a, b in items:
        a, b = (float(v) if not v.ndim else math.nan for v in (
            as_real(f"{name}: alpha", a), as_real(f"{name}: beta", b)))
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
    try:
        rows = list(rows)
    except TypeError:
        raise MeasureError("rows must be rank_designs' DesignRow list") from None
    if not all(isinstance(r, DesignRow) for r in rows):
        raise MeasureError("rows must be rank_designs' DesignRow list")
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
