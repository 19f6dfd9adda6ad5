"""The log norm ``l = ln ||dX||_p`` of theory.md section 4, exact in the log domain.

The scalar path (:func:`log_norm_fn`) and the batch path (:func:`log_norm_batch`)
add the squares element by element in index order, so both see bit-identical
``ln ||dX||`` (beta is a small difference of sums of squared increments; a
different rounding in one path would show there). A norm that would overflow
or underflow is rescaled by the largest element; a value that is not a real
number rejects the sample.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

# The fast paths add element by element in index order, exactly as the batch path
# adds columns (log_norm_batch): both paths then see bit-identical ln||dX||, which
# matters because beta is a small difference of sums of squared increments.
# (Not math.hypot or sum(): different rounding, and sum() is compensated from 3.12.)
# One specialised function per p: the streaming step calls it once per message.
_log, _inf = math.log, math.inf
_NOT_REAL = (TypeError, ValueError, OverflowError)  # text, complex, an int beyond float


def _ln_l2(dx: Sequence[float]) -> float | None:
    s = 0.0
    try:
        for v in dx:
            s += v * v
    except _NOT_REAL:
        return None
    if type(s) is float and 1e-290 < s < _inf:  # a float in range: done
        return 0.5 * _log(s)
    return scaled_log_norm(dx, 2.0)  # ints, complex, extremes: the exact way


def _ln_l1(dx: Sequence[float]) -> float | None:
    s = 0.0
    try:
        for v in dx:
            s += v if v > 0.0 else -v  # not abs(): |1j| would make a complex real
    except _NOT_REAL:
        return None
    if type(s) is float and 1e-290 < s < _inf:
        return _log(s)
    return scaled_log_norm(dx, 1.0)


def _ln_linf(dx: Sequence[float]) -> float | None:
    try:
        s = sum(dx)  # max() passes over NaN (comparisons are false): look for one here
        if isinstance(s, complex):  # abs() would make it real
            return None
        m = max(map(abs, dx)) if s == s else math.nan
    except _NOT_REAL:
        return None
    if type(m) is float and 1e-290 < m < _inf:
        return _log(m)
    return scaled_log_norm(dx, math.inf)


def log_norm_fn(p: float) -> Callable[[Sequence[float]], float | None]:
    """Return the function ``dx -> ln ||dx||_p`` of one sample for this ``p``.

    It returns None for a vector that is not of finite real numbers, and -inf for
    an all-zero one (the caller floors it at ln eps).
    """
    if p == 2.0:
        return _ln_l2
    if p == 1.0:
        return _ln_l1
    if math.isinf(p):
        return _ln_linf
    inv = 1.0 / p

    def ln_lp(dx: Sequence[float]) -> float | None:
        s = 0.0
        try:
            for v in dx:
                s += (v if v > 0.0 else -v) ** p
            r = s**inv
        except OverflowError:  # too large for ** : the scaled path takes it
            r = _inf
        except _NOT_REAL:
            return None
        if 1e-290 < r < _inf:
            return _log(r)
        return scaled_log_norm(dx, p)

    return ln_lp


def scaled_log_norm(dx: Sequence[float], p: float) -> float | None:
    """Ln ||dx||_p by scaling with max |dx_i| (no overflow); None if not finite."""
    try:
        a = [abs(float(v)) for v in dx]
    except (TypeError, ValueError, OverflowError):  # complex, text, an int beyond float
        return None
    if not all(math.isfinite(v) for v in a):
        return None
    m = max(a) if a else 0.0
    if m == 0.0:
        return -math.inf
    s = [v / m for v in a]
    if p == 2.0:
        r = math.hypot(*s)
    elif p == 1.0:
        r = math.fsum(s)
    elif math.isinf(p):
        r = 1.0
    else:
        r = math.fsum(v**p for v in s) ** (1.0 / p)
    return math.log(m) + math.log(r)


def log_norm_batch(dx: np.ndarray, p: float, out: np.ndarray | None = None) -> np.ndarray:
    """Row-wise ln ||dx||_p of an (N, n) array, exact in the log domain.

    Rows whose norm would overflow or underflow are rescaled by their largest
    element; an all-zero row gives -inf. Rows with non-finite values give NaN.
    ``out``: optional float array of shape (N,) for the result.
    """
    dx = np.asarray(dx, dtype=float)
    ncol = dx.shape[1]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        if p == 2.0:  # column by column: the streaming path's order (see _norm_fn)
            sq = dx * dx  # one contiguous pass, then the columns in order
            r = np.empty(len(dx)) if out is None else out
            r[:] = sq[:, 0] if ncol else 0.0
            for j in range(1, ncol):
                r += sq[:, j]
        else:
            a = np.abs(dx)
            if math.isinf(p):
                r = a.max(axis=1) if ncol else np.zeros(len(a))
            else:
                col = (lambda j: a[:, j]) if p == 1.0 else (lambda j: a[:, j] ** p)
                r = col(0) if ncol else np.zeros(len(a))
                for j in range(1, ncol):
                    r = r + col(j)
                if p != 1.0:
                    r = r ** (1.0 / p)
        # rows outside (1e-290, inf), or NaN, take the scaled path below; two
        # reductions tell whether there are any
        fine = len(r) == 0 or (r.min() > 1e-290 and r.max() < math.inf)
        bad = np.zeros(0, dtype=bool) if fine else ~((r > 1e-290) & (r < math.inf))
        if out is None or r is out:
            out = np.log(r, out=r)
        else:
            out = np.log(r, out=out)
        if p == 2.0:
            out *= 0.5
    if bad.any():
        idx = np.flatnonzero(bad)
        sub = np.abs(dx[idx])
        with np.errstate(invalid="ignore"):
            m = sub.max(axis=1) if sub.shape[1] else np.zeros(len(sub))
        fine = np.isfinite(sub).all(axis=1)
        vals = np.full(len(idx), np.nan)
        pos = fine & (m > 0)
        zero = fine & (m == 0)
        vals[zero] = -np.inf
        if pos.any():
            s = sub[pos] / m[pos, None]
            if p == 2.0:
                r = np.sqrt(np.einsum("ij,ij->i", s, s))
            elif p == 1.0:
                r = s.sum(axis=1)
            elif math.isinf(p):
                r = np.ones(len(s))
            else:
                r = (s**p).sum(axis=1) ** (1.0 / p)
            vals[pos] = np.log(m[pos]) + np.log(r)
        out[idx] = vals
    return out

