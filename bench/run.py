"""Benchmarks of falm_monitor: `make bench` prints every figure the issues ask for.

Each section prints lines ``name: value unit (target ...)``. Run one section with
``python bench/run.py estimator`` (several names allowed); default: all.
Timings are the best of a few repeats after a warm-up (first-touch page faults
in this VM would otherwise dominate the first pass).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

SECTIONS: dict[str, Callable[[], None]] = {}


def section(fn: Callable[[], None]) -> Callable[[], None]:
    SECTIONS[fn.__name__] = fn
    return fn


def report(name: str, value: float, unit: str, target: str = "") -> None:
    tgt = f"  (target {target})" if target else ""
    print(f"  {name}: {value:,.4g} {unit}{tgt}", flush=True)


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@section
def estimator() -> None:
    """Streaming updates/s, window-length ratio, batch samples/s."""
    from falm_monitor.config import EstimatorConfig
    from falm_monitor.estimator import TransientEstimator, estimate_batch

    print("estimator (issue 2)")
    rng = np.random.default_rng(0)
    n = 300_000
    t = (np.arange(n) * 0.01).tolist()
    dx = [tuple(r) for r in (0.3 * rng.standard_normal((n, 6))).tolist()]

    def stream(cfg: EstimatorConfig, count: int = n) -> float:
        est = TransientEstimator(cfg)
        upd = est.update
        t0 = time.perf_counter()
        for k in range(count):
            upd(t[k], dx[k])
        return (time.perf_counter() - t0) / count

    stream(EstimatorConfig(window_s=2.0), 20000)
    per = min(stream(EstimatorConfig(window_s=2.0)) for _ in range(3))
    report("streaming update, 6-D dx, 2 s window at 100 Hz", 1.0 / per, "updates/s",
           ">= 250,000")
    report("  time per update", per * 1e6, "us")
    small = min(stream(EstimatorConfig(window_s=0.1, min_samples=3)) for _ in range(3))
    large = min(stream(EstimatorConfig(window_s=100.0)) for _ in range(3))
    report("per-update time, window 10 000 samples / 10 samples", large / small, "",
           "<= 1.3")
    N = 10_000_000
    tb = np.arange(N) * 0.01
    dxb = 0.3 * rng.standard_normal((N, 6))
    cfg = EstimatorConfig(window_s=2.0)
    estimate_batch(tb[:200_000], dxb[:200_000], cfg)
    el = best_of(lambda: estimate_batch(tb, dxb, cfg), 3)
    report("batch estimate_batch, 10^7 samples of 6-D dx", N / el, "samples/s",
           ">= 10,000,000")


@section
def measure() -> None:
    """Pointwise finite-amplitude measure over 10^6 pairs of a 6-D field."""
    from falm_monitor.measure import fa_measure

    print("measure (issue 3)")
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))

    def field(x: np.ndarray) -> np.ndarray:  # 6-D nonlinear field: linear + cubic + sin
        return x @ A.T - 0.1 * x**3 + np.sin(np.roll(x, 1, axis=-1))

    n = 1_000_000
    x = rng.standard_normal((n, 6))
    dx = 0.1 * rng.standard_normal((n, 6))
    for p in (2.0, 1.0, float("inf"), 3.0):
        fa_measure(field, x[:1000], dx[:1000], p)
        el = best_of(lambda p=p: fa_measure(field, x, dx, p), 3)
        report(f"fa_measure p={p:g}, 10^6 pairs of a 6-D field", n / el, "pairs/s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sections", nargs="*", choices=[*SECTIONS, []], help="sections to run")
    args = ap.parse_args(argv)
    names = args.sections or list(SECTIONS)
    for name in names:
        SECTIONS[name]()
    _ = statistics  # kept for sections that report medians
    return 0


if __name__ == "__main__":
    sys.exit(main())
