"""The alarm on a slow drift (issue 19): levels, divergence, early warning, phase changes.

The drift replica: a visual-odometry estimate against motion capture, position
only, weight 1 (||dX|| in metres), growing exponentially from 0.1 m to 15 m over
150 s, with a filter's error on top (1 cm white jitter plus a 2 cm wander of
correlation time 2 s, per axis). The null runs have the same noise around a
constant 0.5 m offset: what a working estimator looks like.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from bagtools import TS2, pose_stamped, write_bag2

from falm_monitor.cli import main
from falm_monitor.config import EstimatorConfig
from falm_monitor.estimator import Cause, TransientEstimator, Transition, estimate_batch

RATE, T_DRIFT, TAU = 30.0, 150.0, 2.0
GROWTH = math.log(150.0) / T_DRIFT  # 0.1 m -> 15 m


def drift(seed: int, duration: float = T_DRIFT, growth: float = GROWTH, e0: float = 0.1):
    """Stamps (N,) and dX (N, 3) [m]: ``e0 exp(growth t)`` along a wandering direction."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / RATE)
    u = np.cumsum(rng.normal(0.0, 0.01, (len(t), 3)), axis=0) + np.array([1.0, 0.3, 0.1])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    phi = math.exp(-1.0 / (RATE * TAU))
    z = rng.normal(0.0, 0.02 * math.sqrt(1.0 - phi * phi), (len(t), 3))
    wander = np.zeros_like(z)
    for k in range(1, len(t)):
        wander[k] = phi * wander[k - 1] + z[k]
    return t, e0 * np.exp(growth * t)[:, None] * u + wander + rng.normal(0.0, 0.01, z.shape)


#: ||dX|| of 1 m is the tolerance; the window long enough to resolve 0.033/s growth
#: against a wander of 2 s correlation time, and the estimator told that time
CFG = EstimatorConfig(window_s=10.0, noise_corr_s=TAU, amplitude_floor=1.0, hold_s=0.2,
                      clear_s=1.0)
LIMIT = CFG.divergence_factor * CFG.amplitude_floor  # 3 m


def first(mask, t):
    i = np.flatnonzero(mask)
    return t[i[0]] if len(i) else math.inf


def held(mask: np.ndarray, t: np.ndarray, hold: float) -> np.ndarray:
    """Rows where ``mask`` has been true on every sample for at least ``hold`` seconds."""
    out = np.zeros(len(t), dtype=bool)
    since = None
    for i, m in enumerate(mask):
        since = (t[i] if since is None else since) if m else None
        out[i] = since is not None and t[i] - since >= hold
    return out


@pytest.fixture(scope="module")
def null_max():
    """Largest ||dX|| of the null runs, and that no null run warns or alarms."""
    top = 0.0
    for seed in range(6):
        t, dx = drift(500 + seed, duration=600.0, growth=0.0, e0=0.5)
        res = estimate_batch(t, dx, CFG)
        assert res["level"].max() == 0, f"null run {seed} warned or alarmed"
        top = max(top, float(np.linalg.norm(dx, axis=1).max()))
    return top


@pytest.mark.parametrize("seed", range(6))
def test_drift_divergence_alarm_stays_on_while_outside_the_limit(seed):
    t, dx = drift(600 + seed)
    res = estimate_batch(t, dx, CFG)
    level, norm = res["level"], np.linalg.norm(dx, axis=1)
    beyond = held(norm > LIMIT, t, CFG.hold_s)
    assert beyond.any()
    assert (level[beyond] == 2).all()  # on wherever ||dX|| has been beyond the limit
    raised = np.flatnonzero(level == 2)[0]
    assert (level[raised:] == 2).all()  # and never off again: the error never came back
    alarms = [e for e in res.events if e.kind in (Transition.RAISED, Transition.CLEARED)]
    assert [(e.kind, e.cause) for e in alarms] == [(Transition.RAISED, Cause.AMPLITUDE.label)]
    assert res["alarm"][-1] and norm[-1] > 10.0


@pytest.mark.parametrize("seed", range(6))
def test_drift_warning_leads_the_plain_threshold(seed, null_max):
    """The warning leads ||dX|| > floor by 15 s or more, and the zero-false-alarm
    threshold (the null runs' largest ||dX||) by more than 1 s; with no false warning
    on 3600 s of null runs (the fixture)."""
    t, dx = drift(600 + seed)
    res = estimate_batch(t, dx, CFG)
    norm = np.linalg.norm(dx, axis=1)
    t_warn = first(res["level"] >= 1, t)
    assert t_warn < first(norm > CFG.amplitude_floor, t) - 15.0
    assert t_warn < first(norm > null_max, t) - 1.0
    assert first(norm > CFG.warning_floor, t) <= t_warn  # never below the warning floor
    warn = [e for e in res.events if e.kind is Transition.WARNING]
    assert warn and warn[0].cause == Cause.SIGNIFICANT.label


def test_drift_streaming_equals_batch_levels():
    t, dx = drift(601)
    est = TransientEstimator(CFG)
    levels = [est.update(a, b).level for a, b in zip(t.tolist(), dx.tolist())]
    res = estimate_batch(t, dx, CFG)
    np.testing.assert_array_equal(levels, res["level"])
    assert est.pop_events() == res.events


def test_short_window_cannot_lead_a_slow_drift():
    """What the closing note states: a 2 s window (the default) cannot tell 0.033/s of
    growth from a wander of 2 s correlation; the warning then comes no earlier than
    the threshold would (and never on the null runs)."""
    cfg = dataclasses.replace(CFG, window_s=2.0)
    leads = []
    for seed in range(4):
        t, dx = drift(600 + seed)
        res = estimate_batch(t, dx, cfg)
        norm = np.linalg.norm(dx, axis=1)
        leads.append(first(norm > cfg.amplitude_floor, t) - first(res["level"] >= 1, t))
    assert np.median(leads) < 5.0


def test_without_the_correlation_time_the_warning_is_noise():
    """noise_corr_s 0: the window's own lag-1 correlation misses the wander, and the
    4-sigma warning fires on the null runs (why noise_corr_s exists)."""
    cfg = dataclasses.replace(CFG, noise_corr_s=0.0)
    t, dx = drift(500, duration=600.0, growth=0.0, e0=0.5)
    assert np.mean(estimate_batch(t, dx, cfg)["level"] >= 1) > 0.05


def test_drift_through_the_replay(tmp_path, capsys):
    """The issue's setup end to end: PoseStamped estimate against motion capture."""
    t, dx = drift(603)
    t = t + 1.7e9
    truth = np.stack([np.cos(0.1 * t), np.sin(0.1 * t), np.full(len(t), 1.0)], axis=1)
    est = truth + dx
    ns = np.round(t * 1e9).astype(np.int64)
    PS = "geometry_msgs/msg/PoseStamped"
    streams = {"/vo/pose": (PS, [(int(n + 2e6), pose_stamped(TS2, a, p)) for n, a, p
                                 in zip(ns, t, est)]),
               "/mocap/pose": (PS, [(int(n + 1e6), pose_stamped(TS2, a, p)) for n, a, p
                                    in zip(ns, t, truth)])}
    bag = write_bag2(tmp_path / "vo", streams)
    cfg = tmp_path / "vo.yaml"
    cfg.write_text("falm_monitor:\n  ros__parameters:\n    components: [position]\n"
                   "    window_s: 10.0\n    noise_corr_s: 2.0\n    hold_s: 0.2\n"
                   "    clear_s: 1.0\n    max_gap_s: 1.0\n")
    out = tmp_path / "out"
    rc = main(["replay", str(bag), "--config", str(cfg), "--state-topic", "/vo/pose",
               "--reference-topic", "/mocap/pose", "--out", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["level_max"] == 2 and s["alarm"] is True
    (a0, a1, cause), = s["alarm_intervals_since_start"]
    assert cause == "amplitude" and s["level_at_end"] == 2  # still on at the end: 15 m out
    assert a1 == pytest.approx(s["duration_s"])
    norm = np.linalg.norm(dx, axis=1)
    t_floor = t[np.flatnonzero(norm > 1.0)[0]] - s["t_start"]
    assert s["warning_intervals_since_start"][0][0] < t_floor - 15.0
