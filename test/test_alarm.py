"""The alarm on a slow drift: levels, divergence, early warning, phase changes.

The drift replica: a visual-odometry estimate against motion capture, position
only, weight 1 (||dX|| in metres), growing exponentially from 0.1 m to 15 m over
150 s, with a filter's error on top (1 cm white jitter plus a 2 cm wander of
correlation time ``TAU``, per axis). The null runs have the same noise around a
constant 0.5 m offset: what a working estimator looks like. The warning's
settings are the shipped defaults; the seeds here were not used to choose them
(those were 500-511 and 600-605).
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


def drift(seed: int, duration: float = T_DRIFT, growth: float = GROWTH, e0: float = 0.1,
          tau: float | None = None):
    """Stamps (N,) and dX (N, 3) [m]: ``e0 exp(growth t)`` along a wandering direction."""
    tau = TAU if tau is None else tau
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / RATE)
    u = np.cumsum(rng.normal(0.0, 0.01, (len(t), 3)), axis=0) + np.array([1.0, 0.3, 0.1])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    phi = math.exp(-1.0 / (RATE * tau))
    z = rng.normal(0.0, 0.02 * math.sqrt(1.0 - phi * phi), (len(t), 3))
    wander = np.zeros_like(z)
    for k in range(1, len(t)):
        wander[k] = phi * wander[k - 1] + z[k]
    return t, e0 * np.exp(growth * t)[:, None] * u + wander + rng.normal(0.0, 0.01, z.shape)


#: ||dX|| of 1 m is the tolerance; everything else shipped defaults
CFG = EstimatorConfig(amplitude_floor=1.0)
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


def false_warnings(tau: float, seeds=range(700, 706), duration: float = 1000.0):
    """Warnings raised on null runs (6000 s by default), and their largest ||dX||."""
    n, top = 0, 0.0
    for seed in seeds:
        t, dx = drift(seed, duration=duration, growth=0.0, e0=0.5, tau=tau)
        level = estimate_batch(t, dx, CFG)["level"]
        assert level.max() < 2, "a null run alarmed"
        on = level >= 1
        n += int(on[0]) + int((on[1:] & ~on[:-1]).sum())
        top = max(top, float(np.linalg.norm(dx, axis=1).max()))
    return n, top


@pytest.mark.parametrize("seed", range(6))
def test_drift_divergence_alarm_stays_on_while_outside_the_limit(seed):
    t, dx = drift(800 + seed)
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


@pytest.mark.parametrize("tau", [0.5, 1.0, 2.0, 5.0])
def test_drift_warning_leads_the_plain_threshold_at_the_shipped_defaults(tau):
    """With no tuning: the warning leads ||dX|| > 1 m by 10 s or more on every drift run,
    and no null run warns in 6000 s (the error's correlation time 0.5-5 s). (A threshold
    set at the null runs' largest ||dX||, 0.6 m, fires 2-4 s before it: what knowing
    the nominal error exactly is worth.)"""
    n_false, null_max = false_warnings(tau)
    assert n_false == 0 and null_max < 0.7
    leads = []
    for seed in range(800, 806):
        t, dx = drift(seed, tau=tau)
        res = estimate_batch(t, dx, CFG)
        norm = np.linalg.norm(dx, axis=1)
        t_warn = first(res["level"] >= 1, t)
        leads.append(first(norm > CFG.amplitude_floor, t) - t_warn)
        assert first(norm > CFG.warning_floor, t) <= t_warn  # never below the warning floor
        warn = [e for e in res.events if e.kind is Transition.WARNING]
        assert warn and warn[0].cause == Cause.SIGNIFICANT.label
    assert min(leads) >= 10.0, leads


@pytest.mark.parametrize("tau", [0.5, 2.0, 5.0])
def test_the_warning_holds_from_its_first_rise_until_the_alarm_takes_over(tau):
    """On a steady drift the slope test flickers as the noise wanders; the warning holds
    while its evidence lasts (growth above the warning floor), so it is on from its
    first rise to the alarm, one warning, on runs no setting was chosen on."""
    for seed in range(900, 910):
        t, dx = drift(seed, tau=tau)
        res = estimate_batch(t, dx, CFG)
        level = res["level"]
        rise, alarm = np.flatnonzero(level >= 1)[0], np.flatnonzero(level == 2)[0]
        assert (level[rise:alarm] >= 1).all(), (seed, int((level[rise:alarm] == 0).sum()))
        assert sum(e.kind is Transition.WARNING for e in res.events) == 1
        norm = np.linalg.norm(dx, axis=1)
        assert t[rise] < first(norm > CFG.amplitude_floor, t)  # before the tolerance


def test_the_warning_clears_once_its_evidence_is_gone_for_its_clear_time():
    """Growth that stops: the warning clears window_s (its clear time) after alpha is no
    longer above 0, not while the error keeps growing slowly."""
    t = np.arange(0.0, 120.0, 1.0 / RATE)
    amp = np.where(t < 60.0, 0.3 * np.exp(0.03 * t), 0.3 * math.exp(1.8))  # then flat
    rng = np.random.default_rng(5)
    dx = amp[:, None] * np.array([1.0, 0.0, 0.0]) + rng.normal(0.0, 0.01, (len(t), 3))
    cfg = dataclasses.replace(CFG, amplitude_floor=5.0)  # no alarm: the warning alone
    res = estimate_batch(t, dx, cfg)
    on = res["level"] >= 1
    assert on[np.searchsorted(t, 55.0)]  # warned during the growth
    cleared = [e for e in res.events if e.kind is Transition.WARNING_CLEARED]
    assert len(cleared) == 1 and cleared[0].t >= 60.0 + cfg.warning_clear_s
    assert cfg.warning_clear_s == max(cfg.clear_s, cfg.window_s)


def test_drift_streaming_equals_batch_levels():
    t, dx = drift(601)
    est = TransientEstimator(CFG)
    levels = [est.update(a, b).level for a, b in zip(t.tolist(), dx.tolist())]
    res = estimate_batch(t, dx, CFG)
    np.testing.assert_array_equal(levels, res["level"])
    assert est.pop_events() == res.events


def test_short_window_cannot_lead_a_slow_drift():
    """A 2 s window cannot tell 0.033/s of growth from a wander of 2 s correlation: the
    warning then comes no earlier than the threshold would (and never on the null runs)."""
    cfg = dataclasses.replace(CFG, window_s=2.0)
    leads = []
    for seed in range(4):
        t, dx = drift(800 + seed)
        res = estimate_batch(t, dx, cfg)
        norm = np.linalg.norm(dx, axis=1)
        leads.append(first(norm > cfg.amplitude_floor, t) - first(res["level"] >= 1, t))
    assert np.median(leads) < 5.0


def test_the_correlation_floor_only_makes_the_warning_more_conservative():
    """noise_corr_s states a correlation the data may not show: alpha_se can only grow."""
    t, dx = drift(801)
    se = estimate_batch(t, dx, CFG)["alpha_se"]
    se_floor = estimate_batch(t, dx, dataclasses.replace(CFG, noise_corr_s=30.0))["alpha_se"]
    ok = ~np.isnan(se)
    assert (se_floor[ok] >= se[ok] * (1 - 1e-12)).all() and (se_floor[ok] > se[ok]).mean() > 0.5


def test_drift_through_the_replay(tmp_path, capsys):
    """The issue's setup end to end: PoseStamped estimate against motion capture."""
    t, dx = drift(803)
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
                   "    max_gap_s: 1.0\n")  # the warning at its shipped defaults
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
    assert s["warning_intervals_since_start"][0][0] < t_floor - 10.0


def _through_a_phase_change(cfg: EstimatorConfig, t: np.ndarray, dx: np.ndarray, at: int):
    """Levels and events of the streaming and the batch path, a phase change before row ``at``."""
    est = TransientEstimator(cfg)
    levels = []
    for i, (a, b) in enumerate(zip(t.tolist(), dx.tolist())):
        if i == at:
            est.phase_change()
        levels.append(est.update(a, b).level)
    bat = TransientEstimator(cfg)
    parts = [bat.update_batch(t[:at], dx[:at])]
    bat.phase_change()
    parts.append(bat.update_batch(t[at:], dx[at:]))
    np.testing.assert_array_equal(levels, np.concatenate([p["level"] for p in parts]))
    assert est.pop_events() == parts[0].events + parts[1].events
    return np.asarray(levels), est


def _settle_series():
    """60 s at RATE, a phase change at 20 s, a quiet 0.5 m error and the same with 5 m
    for 3 s from the change (inside a 5 s settling period): (t, at, base, short)."""
    t = np.arange(0.0, 60.0, 1.0 / RATE)
    at = int(np.searchsorted(t, 20.0))
    rng = np.random.default_rng(5)
    base = np.array([0.5, 0.0, 0.0]) + rng.normal(0.0, 0.01, (len(t), 3))
    short = base.copy()
    short[(t >= 20.0) & (t < 23.0), 0] += 4.5
    return t, at, base, short


def test_a_phase_change_settles_with_no_level_and_what_outlasts_it_alarms_after_it():
    """Within phase_settle_s of a phase change an error beyond the divergence limit
    neither alarms nor warns (the transient is expected); one that outlasts the
    settling period alarms hold_s after it ends, on both paths."""
    cfg = dataclasses.replace(CFG, phase_settle_s=5.0)
    t, at, base, short = _settle_series()
    levels, _ = _through_a_phase_change(cfg, t, short, at)
    assert np.linalg.norm(short, axis=1).max() > LIMIT
    assert levels.max() == 0
    long = base.copy()
    long[t >= 20.0, 0] += 4.5  # stays beyond the limit
    levels, est = _through_a_phase_change(cfg, t, long, at)
    assert levels[t < 25.0].max() == 0  # nothing while it settles
    raised = first(levels == 2, t)
    assert 25.0 + cfg.hold_s - 1e-9 <= raised <= 25.0 + cfg.hold_s + 2.0 / RATE
    assert est.alarm


def test_with_phase_settle_divergence_off_only_the_divergence_limit_sees_through_the_settle():
    """phase_settle_divergence false: an error beyond the limit inside the settling
    period alarms hold_s after it crossed, on both paths; growth above the floor but
    within the limit is still silent there."""
    cfg = dataclasses.replace(CFG, phase_settle_s=5.0, phase_settle_divergence=False,
                              window_s=1.0)  # a window valid again within the settle
    t, at, base, short = _settle_series()
    levels, _ = _through_a_phase_change(cfg, t, short, at)
    raised = first(levels == 2, t)
    assert 20.0 + cfg.hold_s - 1e-9 <= raised <= 20.0 + cfg.hold_s + 2.0 / RATE
    inside = base.copy()
    lo = math.exp(0.5 * (math.log(cfg.amplitude_floor) + cfg.log_limit))  # floor < lo < limit
    grow = (t >= 20.0) & (t < 24.0)
    inside[grow, 0] = lo * np.exp(0.5 * (t[grow] - 24.0))  # growing, up to lo at 24 s
    levels, _ = _through_a_phase_change(cfg, t, inside, at)
    assert np.linalg.norm(inside[grow], axis=1).max() < math.exp(cfg.log_limit)
    assert levels[t < 25.0].max() < 2
    unsettled, _ = _through_a_phase_change(dataclasses.replace(cfg, phase_settle_s=0.0), t,
                                           inside, at)
    assert unsettled[t < 25.0].max() == 2  # the growth alarms where nothing settles


def test_a_settling_limit_of_its_own_sees_through_the_settle_what_outgrows_it():
    """phase_settle_limit: inside the settling period an error beyond it alarms hold_s
    after it crossed (the settle is not blind), one within it stays silent, on both
    paths; 0 silences the settle as before."""
    t, at, base, short = _settle_series()  # 5 m for 3 s from the change at 20 s
    cfg = dataclasses.replace(CFG, phase_settle_s=5.0, phase_settle_limit=4.0)
    levels, _ = _through_a_phase_change(cfg, t, short, at)
    raised = first(levels == 2, t)
    assert 20.0 + cfg.hold_s - 1e-9 <= raised <= 20.0 + cfg.hold_s + 2.0 / RATE
    within, _ = _through_a_phase_change(dataclasses.replace(cfg, phase_settle_limit=6.0), t,
                                        short, at)
    assert within.max() == 0  # 5 m stays within a settling limit of 6
    silent, _ = _through_a_phase_change(dataclasses.replace(cfg, phase_settle_limit=0.0), t,
                                        short, at)
    assert silent.max() == 0


def test_the_slope_test_still_warns_inside_a_long_settling_period():
    """The settle silences the alarm's conditions, not the early warning: a growth the
    slope test sees once the restarted window is valid warns before the period ends."""
    cfg = dataclasses.replace(CFG, phase_settle_s=60.0, window_s=5.0)
    t = np.arange(0.0, 64.0, 1.0 / RATE)
    at = int(np.searchsorted(t, 5.0))
    rng = np.random.default_rng(6)
    e = 0.2 * np.exp(np.clip(t - 10.0, 0.0, None) * 0.1)  # grows from 10 s, past 3 m at 37 s
    dx = np.c_[e, np.zeros_like(e), np.zeros_like(e)] + rng.normal(0.0, 0.005, (len(t), 3))
    levels, _ = _through_a_phase_change(cfg, t, dx, at)
    assert levels.max() == 1  # warned, never alarmed: the settle lasts to 65 s
    assert first(levels == 1, t) < first(np.linalg.norm(dx, axis=1) > LIMIT, t)
