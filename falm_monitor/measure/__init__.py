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

Layout: :mod:`.core` (norms, matrix measure, derivatives, the pointwise
measure), :mod:`.sup` (suprema over regions), :mod:`.risk` (transient
parameters, risk index, Chernoff bound, design ranking).
"""

from .core import (
    MeasureError,
    VectorField,
    fa_measure,
    fa_measure_delta,
    log_norm_grad,
    log_norm_hessian,
    matrix_measure,
    matrix_measure_limit,
    matrix_norm,
    norm_constants,
    vector_norm,
)
from .risk import (
    DesignRow,
    chernoff_bound,
    format_design_table,
    model_parameters,
    rank_designs,
    risk_index,
    transient_parameters,
)
from .sup import Box, Region, SupResult, fa_measure_sup, jacobian, lipschitz_estimate

__all__ = ["Box", "DesignRow", "MeasureError", "Region", "SupResult", "VectorField",
           "chernoff_bound", "fa_measure", "fa_measure_delta", "fa_measure_sup",
           "format_design_table", "jacobian", "lipschitz_estimate", "log_norm_grad",
           "log_norm_hessian", "matrix_measure", "matrix_measure_limit", "matrix_norm",
           "model_parameters", "norm_constants", "rank_designs", "risk_index",
           "transient_parameters", "vector_norm"]
