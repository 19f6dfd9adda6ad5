"""How closely two paths must agree: the twins' equality contract and the parity tolerance.

Two forms of one rule (the node's scalar form on Python floats, the replay's batch form
on numpy arrays) agree in one of three ways, by what their operations are:

* ``exact``: both sides are IEEE-exact operations (+, -, *, /, sqrt, comparisons, the
  same sums in the same order, table look-ups): the same bits on every machine.
* ``ulps``: one transcendental call (atan2, exp, log, ...) by numpy on one side and by
  libm (``math``) on the other, on the same bits in. Neither is correctly rounded:
  numpy picks a SIMD kernel by CPU (on AVX-512, SVML-derived kernels that its own
  accuracy tests hold within 4 ulps for float64) and glibc's are within 1-2 ulps, so the
  two may differ in the last bits on some inputs and CPUs and not on others. Measured
  on an AMD EPYC with AVX-512 (numpy 2.4, 4e5 draws each): atan2, exp, expm1, acos 1 ulp
  apart; log, sin, cos identical; with the dispatch narrowed to the baseline
  (``NPY_DISABLE_CPU_FEATURES``) numpy calls libm and all are identical.
* ``parity``: the algorithms differ (scipy's Rotation against a closed form), or an ulp
  of a transcendental goes on through a recursion: ``rtol`` and ``atol``.

NaN lies where NaN lies and infinities are equal under every contract. :data:`TWINS`
names each pair's contract; ``test_twins`` finds every pair in the package and fails on
one without a contract or whose test does not check through it, and checks that
doc/architecture.md states the same contract for each.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: alpha_se is the square root of a residual sum of squares, a difference of large
#: sums: on a near-exact line half its digits go, so it also gets this absolute slack
#: (the standard error of a 1e-12 residual)
ALPHA_SE_ATOL = 1e-6

#: the most one transcendental call may differ between numpy's kernel and libm: numpy's
#: accuracy tests (test_umath_accuracy) allow its float64 SIMD kernels up to 4 ulps from
#: the correctly rounded value, glibc keeps its own within 1-2 ulps
TRANSCENDENTAL_ULPS = 4


def tolerance(name: str, a: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """``rtol (|a| + scale)`` with scale the column's largest magnitude (values at a
    column's rounding floor, alpha near 0, have no relative accuracy), plus
    :data:`ALPHA_SE_ATOL` for alpha_se."""
    scale = np.abs(a).max() if len(a) else 1.0
    return rtol * (np.abs(a) + scale) + (ALPHA_SE_ATOL if name == "alpha_se" else 1e-300)


def close(name: str, a: np.ndarray, b: np.ndarray, rtol: float = 1e-9) -> bool:
    """Whether the finite values ``a`` and ``b`` of column ``name`` agree."""
    return bool(np.all(np.abs(a - b) <= tolerance(name, a, rtol)))


class Kind(enum.Enum):
    EXACT = "exact"
    ULPS = "ulps"
    PARITY = "parity"


def ulp_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """How many doubles lie between ``a`` and ``b`` (finite, same shape), across zero too."""
    def ordered(x: np.ndarray) -> np.ndarray:
        i = np.ascontiguousarray(x, dtype=np.float64).view(np.int64)
        # negative doubles count down from -0.0: a monotone map onto the integers
        return np.where(i < 0, np.int64(-(2**63)) - i, i)
    ia, ib = ordered(a), ordered(b)
    # a difference of two int64s may not fit one: take it in floats once it is large
    d = np.abs(ia.astype(np.float64) - ib.astype(np.float64))
    small = d < 2.0**52
    d[small] = np.abs(ia[small] - ib[small]).astype(np.float64)
    return d


@dataclass(frozen=True)
class Contract:
    """How a twin pair's results must agree, and why."""

    kind: Kind
    why: str
    ulps: int = 0
    rtol: float = 0.0
    atol: float = 0.0

    def describe(self) -> str:
        """The contract as doc/architecture.md states it."""
        if self.kind is Kind.EXACT:
            return "exact"
        if self.kind is Kind.ULPS:
            return f"within {self.ulps} ulps"
        return f"rtol {self.rtol:g}, atol {self.atol:g}"

    def violations(self, got, want) -> list[str]:
        """What breaks the contract between ``got`` and ``want`` (empty: it holds)."""
        a = np.asarray(got, dtype=float)
        b = np.asarray(want, dtype=float)
        if a.shape != b.shape:
            return [f"shapes {a.shape} and {b.shape}"]
        out = []
        na, nb = np.isnan(a), np.isnan(b)
        if not np.array_equal(na, nb):
            out.append(f"NaN at {np.flatnonzero(na != nb)[:5].tolist()} on one side only")
        inf = np.isinf(a) | np.isinf(b)
        if np.any(inf & ~(na | nb) & (a != b)):
            out.append("an infinity on one side is not the other's")
        fin = np.isfinite(a) & np.isfinite(b)
        x, y = a[fin], b[fin]
        if self.kind is Kind.EXACT:
            bad = x != y
            if bad.any():
                out.append(f"not the same bits: {x[bad][:3].tolist()} vs {y[bad][:3].tolist()}")
        elif self.kind is Kind.ULPS:
            d = ulp_distance(x, y)
            if d.size and d.max() > self.ulps:
                k = int(np.argmax(d))
                out.append(f"{d[k]:.0f} ulps apart (contract {self.ulps}): {x[k]!r} vs {y[k]!r}")
        else:
            err = np.abs(x - y)
            lim = self.atol + self.rtol * np.abs(y)
            if np.any(err > lim):
                k = int(np.argmax(err - lim))
                out.append(f"|{x[k]!r} - {y[k]!r}| = {err[k]:.3g} > {lim[k]:.3g}")
        return out

    def holds(self, got, want) -> bool:
        return not self.violations(got, want)

    def check(self, got, want, what: str = "") -> None:
        """Fail, naming the pair's contract and the first break, unless it holds."""
        v = self.violations(got, want)
        assert not v, f"{what} ({self.describe()}: {self.why}): " + "; ".join(v)


def _exact(why: str) -> Contract:
    return Contract(Kind.EXACT, why)


def _ulps(why: str, n: int = TRANSCENDENTAL_ULPS) -> Contract:
    return Contract(Kind.ULPS, why, ulps=n)


def _parity(why: str, rtol: float, atol: float = 0.0) -> Contract:
    return Contract(Kind.PARITY, why, rtol=rtol, atol=atol)


#: every (module, scalar, batch) twin pair of the package and its contract
TWINS: dict[tuple[str, str, str], Contract] = {
    ("adapters/rotations.py", "attitude_error", "attitude_error_batch"): _parity(
        "scipy's Rotation.as_rotvec against 2 atan2(s, w) / s", 0.0, 1e-12),
    ("adapters/rotations.py", "quat_normalise", "quat_normalise_batch"): _exact(
        "squares, a sum in order, sqrt and a division"),
    ("adapters/rotations.py", "slerp", "slerp_batch"): _parity(
        "acos then sin of the angle's fractions: an ulp of each, then a normalisation",
        0.0, 1e-14),
    ("adapters/rotations.py", "yaw", "yaw_batch"): _ulps(
        "one atan2 of the same two products: numpy's kernel against libm's"),
    ("config/weights.py", "matvec", "matvec_batch"): _exact(
        "products summed in index order on both"),
    ("core/conversion.py", "convert", "convert_batch"): _parity(
        "the attitude error (scipy against the closed form), ENU and frame moves; relative "
        "to the vector's size", 1e-12, 1e-12),
    ("core/frames.py", "_move", "_move_batch"): _parity(
        "scipy's Rotation against the quaternion product", 1e-12, 1e-9),
    ("core/reference.py", "interpolate", "interpolate_batch"): _parity(
        "lerp exact, slerp's acos and sin", 1e-12, 1e-12),
    ("core/reference.py", "locate", "locate_batch"): _exact(
        "searchsorted against bisect, comparisons of the same stamps"),
    ("estimator/alarm.py", "conditions", "conditions_batch"): _exact(
        "comparisons of the same inputs with the same thresholds"),
    ("estimator/alarm.py", "level_of", "level_batch"): _exact("booleans to a level"),
    ("estimator/alarm.py", "machine_step", "machine_batch"): _exact(
        "the state machine over the same codes and stamps"),
    ("estimator/alarm.py", "warning_evidence", "warning_evidence_batch"): _exact(
        "comparisons and one product"),
    ("estimator/lognorm.py", "log_norm_fn", "log_norm_batch"): _ulps(
        "squares summed in index order (exact), then one log: numpy's kernel against libm's; "
        "the rescaled path adds a second log"),
    ("estimator/noise.py", "floor_inflation", "floor_inflation_batch"): _parity(
        "expm1 (an ulp apart) then a table's linear interpolation", 1e-12),
    ("estimator/noise.py", "inflation", "inflation_batch"): _exact(
        "sqrt, a table look-up and its linear interpolation"),
    ("estimator/noise.py", "pool_step", "pool_batch"): _parity(
        "expm1's weights through an exponential average's recursion", 1e-9, 1e-12),
    ("estimator/noise.py", "slope_se_step", "slope_se_batch"): _parity(
        "the pool's expm1 and the pooled spread's recursion", 1e-9),
    ("estimator/rules.py", "accumulate", "accumulate_batch"): _parity(
        "running totals: a scan against cumulative sums (another order)", 1e-12, 1e-15),
    ("estimator/rules.py", "indicators", "indicators_batch"): _parity(
        "p_bound is one exp of J_risk H / 2 (an ulp apart); the rest exact", 1e-13),
    ("estimator/rules.py", "is_valid", "is_valid_batch"): _exact("comparisons"),
    ("estimator/rules.py", "normalised_alpha", "normalised_alpha_batch"): _parity(
        "one division; numpy's reciprocal multiply", 1e-15),
}


def contract(scalar: str) -> Contract:
    """The contract of the twin pair whose scalar form is named ``scalar``."""
    found = [c for (_, s, _), c in TWINS.items() if s == scalar]
    assert len(found) == 1, f"no single twin pair of {scalar!r} in parity.TWINS"
    return found[0]
