"""Run the pipeline end to end on an embedded default and print what it finds.

A synthetic perturbation stream: stationary tracking noise below the amplitude
floor, then a perturbation that diverges exponentially at a known rate. The
estimator must stay quiet on the first part and raise within hold + window of
the onset on the second.
"""

from __future__ import annotations

import argparse

import numpy as np

from .config import EstimatorConfig
from .estimator import TransientEstimator


def synthetic_stream(seed: int = 0, rate_hz: float = 100.0, t_onset: float = 20.0,
                     t_end: float = 30.0, growth: float = 0.8, noise: float = 0.2):
    """Return (t, dx) of the synthetic demo stream.

    6-D noise of std ``noise`` (dX units), then from ``t_onset`` a component
    growing as ``exp(growth (t - t_onset))``.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, t_end, 1.0 / rate_hz)
    dx = noise * rng.standard_normal((len(t), 6))
    grow = t >= t_onset
    dx[grow, 0] += 0.3 * np.exp(growth * (t[grow] - t_onset))
    return t, dx


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def run(args: argparse.Namespace) -> int:
    cfg = EstimatorConfig(window_s=1.0, amplitude_floor=1.0, alpha_threshold=0.2, hold_s=0.2)
    t, dx = synthetic_stream(seed=args.seed)
    est = TransientEstimator(cfg)
    print(f"{'t [s]':>7} {'||dX||':>9} {'alpha':>8} {'beta':>8} {'j_risk':>9} "
          f"{'p_bound':>8} alarm")
    for k, (tk, dk) in enumerate(zip(t, dx)):
        ind = est.update(tk, dk)
        for ev in est.pop_events():
            print(f"  -> alarm {ev.kind} at t = {ev.t:.2f} s (cause: {ev.cause})")
        if ind is not None and ind.valid and k % 200 == 0:
            print(f"{tk:7.2f} {np.exp(ind.log_norm):9.3g} {ind.alpha:8.3f} {ind.beta:8.3f} "
                  f"{ind.j_risk:9.3g} {ind.p_bound:8.3f} {'RAISED' if ind.alarm else '-'}")
    print(f"counters: {est.counters.as_dict()}")
    return 0
