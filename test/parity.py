"""How closely two paths' float columns must agree (the parity tests share it)."""

from __future__ import annotations

import numpy as np

#: alpha_se is the square root of a residual sum of squares, a difference of large
#: sums: on a near-exact line half its digits go, so it also gets this absolute slack
#: (the standard error of a 1e-12 residual)
ALPHA_SE_ATOL = 1e-6


def tolerance(name: str, a: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """``rtol (|a| + scale)`` with scale the column's largest magnitude (values at a
    column's rounding floor, alpha near 0, have no relative accuracy), plus
    :data:`ALPHA_SE_ATOL` for alpha_se."""
    scale = np.abs(a).max() if len(a) else 1.0
    return rtol * (np.abs(a) + scale) + (ALPHA_SE_ATOL if name == "alpha_se" else 1e-300)


def close(name: str, a: np.ndarray, b: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether the finite values ``a`` and ``b`` of column ``name`` agree."""
    return bool(np.all(np.abs(a - b) <= tolerance(name, a, rtol)))
