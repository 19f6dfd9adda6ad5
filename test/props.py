"""How many examples a property test draws: its own count, or many more under ``make fuzz``.

``make test`` uses hypothesis's ``ci`` profile (derandomised: the same examples on
every run). ``make fuzz`` sets ``HYPOTHESIS_PROFILE=fuzz``: fresh random draws and
:data:`FUZZ_FACTOR` times each test's count, to look for failures the fixed set misses.
"""

from __future__ import annotations

import os

FUZZ = os.environ.get("HYPOTHESIS_PROFILE") == "fuzz"
FUZZ_FACTOR = int(os.environ.get("FALM_FUZZ_FACTOR", "25"))


def examples(n: int) -> int:
    """``n`` examples, or ``n * FUZZ_FACTOR`` under the fuzz profile."""
    return n * FUZZ_FACTOR if FUZZ else n
