"""Which SIMD kernels numpy chose on this CPU, and an environment that narrows them.

numpy compiles its ufunc loops for several CPU feature groups and picks the widest the
CPU has at import (``np.show_runtime()`` lists them); ``NPY_DISABLE_CPU_FEATURES``
turns dispatched groups off. Transcendental loops differ by an ulp between groups on
some inputs (AVX-512's against libm's), so a failure report names the path that ran.
"""

from __future__ import annotations

import os

import numpy as np

try:  # numpy >= 2
    from numpy._core import _multiarray_umath as _umath
except ImportError:  # numpy 1.26
    from numpy.core import _multiarray_umath as _umath


def dispatched() -> list[str]:
    """The dispatch targets this CPU has (beyond the baseline), in numpy's order."""
    feats = _umath.__cpu_features__
    return [f for f in _umath.__cpu_dispatch__ if feats.get(f)]


def simd_report() -> str:
    """One line: numpy's version, its baseline, what it dispatches here, what is off."""
    feats = _umath.__cpu_features__
    off = os.environ.get("NPY_DISABLE_CPU_FEATURES", "").replace(",", " ").split()
    absent = [f for f in _umath.__cpu_dispatch__ if not feats.get(f) and f not in off]
    return (f"numpy {np.__version__} SIMD: baseline {' '.join(_umath.__cpu_baseline__)}; "
            f"dispatched {' '.join(dispatched()) or 'nothing beyond it'}; not on this CPU "
            f"{' '.join(absent) or '-'}"
            + (f"; disabled by NPY_DISABLE_CPU_FEATURES: {' '.join(off)}" if off else ""))


def narrowed_env() -> dict[str, str] | None:
    """This environment with every dispatched target this CPU has turned off (numpy then
    runs its baseline loops), or None where there is nothing to turn off."""
    already = set(os.environ.get("NPY_DISABLE_CPU_FEATURES", "").replace(",", " ").split())
    extra = [f for f in dispatched() if f not in already]
    if not extra:
        return None
    env = dict(os.environ)
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(sorted(already) + extra)
    return env
