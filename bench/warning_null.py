"""False warnings on null data: the slope's standard error in three forms (doc/alarm.md).

Null runs: ||dX|| of a working estimator (0.5 m offset, 1 cm white jitter, a 2 cm
wander of correlation time tau per axis, 30 Hz), 24 x 1000 s per tau. A warning is
``alpha > 4 alpha_se`` held for 0.2 s above the 0.25 m warning floor, counted per
hour. The window is the shipped 10 s. Forms:

* textbook: ``alpha_se^2 = s2 / dxx`` (independent samples);
* fixed 1 s: an AR(1) error of 1 s correlation (``noise_corr_s: 1``, no pool);
* estimated: the shipped rule (the slopes' own spread, pooled over 300 s).

Run: ``.venv/bin/python bench/warning_null.py`` (about a minute).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from falm_monitor.config import EstimatorConfig
from falm_monitor.estimator import estimate_batch, noise
from falm_monitor.measure.nominal import textbook_slopes

RATE, DURATION, SEEDS = 30.0, 1000.0, range(900, 924)


def null_run(seed: int, tau: float):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, DURATION, 1.0 / RATE)
    phi = math.exp(-1.0 / (RATE * tau))
    z = rng.normal(0.0, 0.02 * math.sqrt(1.0 - phi * phi), (len(t), 3))
    dx = np.array([0.5, 0.0, 0.0]) + lfilter([1.0], [1.0, -phi], z, axis=0)
    return t, dx + rng.normal(0.0, 0.01, z.shape)


def episodes(on: np.ndarray, t: np.ndarray, hold: float) -> int:
    """Warnings: runs of ``on`` lasting at least ``hold``."""
    n, since = 0, None
    for ti, o in zip(t.tolist(), on.tolist()):
        if o:
            since = ti if since is None else since
            if ti - since >= hold and since is not None:
                n += 1
                since = math.inf  # counted; wait for the run to end
        else:
            since = None
    return n


def main() -> None:
    cfg = EstimatorConfig(amplitude_floor=1.0)
    n = int(cfg.window_s * RATE) + 1
    f_fixed = noise.floor_inflation(n, cfg.window_s, 1.0)
    print(f"window {cfg.window_s:g} s, {len(SEEDS)} x {DURATION:g} s per row; "
          "false warnings per hour")
    print("| correlation time | textbook | fixed 1 s | estimated (shipped) |")
    print("|---|---|---|---|")
    for tau in (0.1, 0.3, 1.0, 3.0, 10.0, 30.0):
        counts = {"textbook": 0, "fixed": 0, "estimated": 0}
        for seed in SEEDS:
            t, dx = null_run(seed, tau)
            res = estimate_batch(t, dx, cfg)
            counts["estimated"] += episodes(res["level"] >= 1, t, 0.0)
            norm = np.linalg.norm(dx, axis=1)
            a, v = textbook_slopes(t, np.log(norm), n)
            tt, above = t[n - 1:], norm[n - 1:] > cfg.warning_floor
            for name, f in (("textbook", 1.0), ("fixed", f_fixed)):
                on = (a > cfg.warning_sigma * np.sqrt(v * f)) & above
                counts[name] += episodes(on, tt, cfg.hold_s)
        hours = len(SEEDS) * DURATION / 3600.0
        print(f"| {tau:g} s | " + " | ".join(f"{counts[k] / hours:.1f}" for k in
                                               ("textbook", "fixed", "estimated")) + " |",
              flush=True)


if __name__ == "__main__":
    main()
