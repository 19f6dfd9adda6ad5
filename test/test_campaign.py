"""The detection campaign: labels from truth, each baseline on a case with a known
answer, the metrics' bookkeeping, determinism, and the arrays path == the bag path."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from falm_monitor.campaign.detectors import Falm, FalmWarning, Nis, cusum, jacobian_mu
from falm_monitor.campaign.evaluate import (
    EPOCH,
    calibrate_warning,
    evaluate_runs,
    run_data,
    telemetry_arrays,
)
from falm_monitor.campaign.metrics import matched, point
from falm_monitor.campaign.runs import (
    Label,
    Run,
    draw_scenarios,
    label_of,
    nominal_flight_scenarios,
)
from falm_monitor.cli import main
from falm_monitor.config import load_config
from falm_monitor.core.pipeline import MonitorPipeline
from falm_monitor.demo import demo_config_path
from falm_monitor.estimator.alarm import rises
from falm_monitor.sim import SUCCESS, Fault, dispersed, simulate_many

CFG = load_config(demo_config_path())


# -- labels from truth ------------------------------------------------------------------
@pytest.mark.slow
def test_labels_come_from_the_truth():
    forced = Run(0, "thrust_loss", True,
                 dispersed(SUCCESS, 5, faults=(Fault("thrust_loss", 300.0, 0.6),)))
    drift = Run(1, "accel_bias", True,
                dispersed(SUCCESS, 6, faults=(Fault("accel_bias", 100.0, 0.08),)))
    nominal = Run(2, "nominal", False, dispersed(SUCCESS, 7))
    tels = simulate_many([r.scenario for r in (forced, drift, nominal)])
    crash, miss, ok = (label_of(r, t) for r, t in zip((forced, drift, nominal), tels))
    assert crash.failed and crash.outcome == "crashed" and crash.t_fault == 300.0
    assert 300.0 < crash.t_fail < 740.0 and crash.t_fail == tels[0].touchdown_t
    assert tels[0].touchdown_speed > 3.0  # the truth's speed decided it
    assert miss.failed and miss.outcome == "missed" and tels[1].miss > 100.0
    assert not ok.failed and ok.t_fail is None and ok.t_fault is None


def test_draws_are_reproducible_and_cover_the_kinds():
    a, b = draw_scenarios(80, 3), draw_scenarios(80, 3)
    assert a == b
    assert draw_scenarios(80, 4) != a
    kinds = {r.kind for r in a}
    assert {"nominal", "benign_transient", "engine_lag", "thrust_loss", "accel_bias",
            "altimeter_dropout", "gain_overcorrection", "lag_and_gain"} <= kinds
    assert all(not r.harmful for r in a if r.kind in ("nominal", "benign_transient"))
    with pytest.raises(ValueError, match="at least one"):
        draw_scenarios(0, 1)


# -- baselines with known answers --------------------------------------------------------
def test_cusum_on_a_step_in_the_growth_rate():
    """ln||dX|| flat, then growing at mu from t0: S = (mu - nu)(t - t0), alarm at
    t0 + h / (mu - nu); with noise, the mean delay is the same within 10 %."""
    t = np.arange(0.0, 100.0, 0.1)
    t0, mu, nu, h = 40.0, 0.2, 0.05, 3.0
    lg = np.where(t > t0, mu * (t - t0), 0.0)
    s = cusum(t, lg, nu)
    np.testing.assert_allclose(s, np.maximum((mu - nu) * (t - t0), 0.0), atol=1e-9)
    up = rises(t, s > h, 0.0, 1.0)
    assert up[0] == pytest.approx(t0 + h / (mu - nu), abs=0.1 + 1e-9)
    rng = np.random.default_rng(0)
    delays = []
    for _ in range(200):
        noisy = lg + 0.01 * np.cumsum(rng.standard_normal(len(t)))
        r = rises(t, cusum(t, noisy, nu) > h, 0.0, 1.0)
        delays.append(r[r > t0][0] - t0 if (r > t0).any() else math.nan)
    assert np.nanmean(delays) == pytest.approx(h / (mu - nu), rel=0.1)


def test_nis_on_gaussian_noise_gives_the_nominal_false_alarm_rate():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T + 0.5 * np.eye(6)
    train = rng.multivariate_normal(np.zeros(6), cov, 20000)
    test = rng.multivariate_normal(np.zeros(6), cov, 100000)
    nis = Nis(Nis.fit(train))

    class Run_:  # the statistic only reads the perturbations
        p = dataclasses.make_dataclass("P", ["dx"])(test)

    d2 = nis.statistic(Run_)
    for p in (0.05, 0.01, 0.001):
        rate = np.mean(d2 > stats.chi2.ppf(1.0 - p, 6))
        sd = math.sqrt(p * (1 - p) / len(test))
        # sampling error of the test set, plus the covariance's own (20000 samples)
        assert abs(rate - p) < 4 * sd + 0.06 * p, (p, rate)


def _closed_loop(x, u_ff, w, tau, zeta, f_min, f_max, m):
    """The 9-state error dynamics with the real limiter, for finite differences."""
    e, v, a = x[:3], x[3:6], x[6:]
    u = m * (u_ff - w * w * e - 2 * zeta * w * v)
    n = np.linalg.norm(u)
    lim = u * (np.clip(n, f_min, f_max) / n)
    return np.concatenate([v, a, (lim / m - a) / tau])


@pytest.mark.parametrize("force", [3000.0, 8000.0, 300.0])  # inside, above, below limits
def test_jacobian_mu_equals_the_finite_difference_jacobian(force):
    m, w, tau, zeta, f_min, f_max = 1000.0, 0.6, 0.25, 0.8, 880.0, 4400.0
    u_ff = np.array([0.3, -0.2, 1.0])
    u_ff *= force / (m * np.linalg.norm(u_ff))
    x0 = np.zeros(9)
    J = np.empty((9, 9))
    for j in range(9):
        dx = np.zeros(9)
        dx[j] = 1e-6
        J[:, j] = (_closed_loop(x0 + dx, u_ff, w, tau, zeta, f_min, f_max, m)
                   - _closed_loop(x0 - dx, u_ff, w, tau, zeta, f_min, f_max, m)) / 2e-6
    wts = np.array([0.1] * 3 + [1.0] * 6)
    Jw = J * wts[:, None] / wts[None, :]
    want = np.linalg.eigvalsh(0.5 * (Jw + Jw.T))[-1]
    got = jacobian_mu(u=(m * u_ff)[None, :], w=np.array([w]), tau=tau, zeta=zeta,
                      f_min=f_min, f_max=f_max, weights=wts)
    assert got[0] == pytest.approx(want, rel=1e-6, abs=1e-6)


# -- metrics bookkeeping -----------------------------------------------------------------
def _rec(kind, label, times):
    return {"kind": kind, "label": label, "alarms": {"d": [np.array(times, dtype=float)]}}


def test_point_counts_what_its_docstring_says():
    recs = [
        _rec("nominal", Label("landed", False, None, None, 720.0), [100.0, 300.0]),  # 2 FA
        _rec("benign_transient", Label("landed", False, None, None, 720.0), []),
        # harmful, failed: one alarm before the onset (false), one detection
        _rec("engine_lag", Label("crashed", True, 700.0, 400.0, 700.0), [50.0, 450.0, 600.0]),
        # harmful, failed, alarm only after the failure: missed
        _rec("thrust_loss", Label("crashed", True, 500.0, 200.0, 500.0), [510.0]),
        # harmful, landed: alarm after the onset is neither false nor a detection
        _rec("gain_overcorrection", Label("landed", False, None, 360.0, 720.0), [400.0]),
    ]
    p = point(recs, "d", 0, 1.0)
    assert (p.n_failed, p.n_detected, p.p_detect) == (2, 1, 0.5)
    assert p.lead_median == 250.0 and p.delay_median == 50.0
    assert p.false_alarms == 3  # two in the nominal run, one before a fault's onset
    nominal_s = 720.0 + 720.0 + 400.0 + 200.0 + 360.0
    assert p.fa_per_hour == pytest.approx(3 / (nominal_s / 3600.0))
    assert p.fa_per_descent == pytest.approx(p.fa_per_hour * 720.0 / 3600.0)
    assert p.p_false_run == 0.5 and p.alarmed_harmless == 1.0
    assert p.p_detect_by_kind == {"engine_lag": 1.0, "thrust_loss": 0.0}
    assert matched([p], 0.001) is None and matched([p], 10.0) is p


# -- the pipeline path and determinism ----------------------------------------------------
@pytest.mark.slow
def test_arrays_path_equals_the_bag_replay(tmp_path):
    """The campaign feeds the pipeline what the replay reads from the demo's bags."""
    import parity

    from falm_monitor.replay import CSV_COLUMNS, replay_bag
    from falm_monitor.sim import write_bags

    sc = dispersed(SUCCESS, 31, faults=(Fault("engine_lag", 690.0, 1.5),
                                        Fault("gain_overcorrection", 690.0, 3.0)))
    tel = simulate_many([sc])[0]
    data = run_data(tel, CFG)
    bag = write_bags(tel, tmp_path / "bag", epoch=EPOCH)
    s = replay_bag(bag, CFG, tmp_path / "out")
    rows = np.loadtxt(tmp_path / "out" / "indicators.csv", delimiter=",", skiprows=1)
    acc = data.result["accepted"]
    np.testing.assert_array_equal(rows[:, 0], data.result["t"][acc])  # %.17g: exact
    for j, name in enumerate(CSV_COLUMNS[1:], start=1):  # 12 significant digits
        want = np.asarray(data.result[name][acc], dtype=float)
        np.testing.assert_array_equal(np.isfinite(rows[:, j]), np.isfinite(want), name)
        m = np.isfinite(want)
        assert parity.close(name, want[m], rows[m, j], 1e-10), name
    assert [a for a, _, _ in s.alarm_intervals] == list(Falm(0.05).alarms(data, 0.05))
    state, ref, phase = telemetry_arrays(tel, MonitorPipeline(CFG))
    assert len(phase) == s.phase_changes + 1  # the first only sets the phase


@pytest.mark.slow
def test_falm_at_its_operating_point_is_the_estimators_own_alarm():
    sc = dispersed(SUCCESS, 32, faults=(Fault("engine_lag", 690.0, 1.5),
                                        Fault("gain_overcorrection", 690.0, 3.0)))
    data = run_data(simulate_many([sc])[0], CFG)
    det = Falm(CFG.estimator.alpha_threshold)
    shortcut = det.alarms(data, det.operating)
    recomputed = Falm(None).alarms(data, det.operating)
    assert len(shortcut) and list(shortcut) == list(recomputed)


@pytest.mark.slow
def test_evaluation_does_not_depend_on_batching():
    runs = draw_scenarios(4, 9)
    cov = np.eye(6)
    whole = evaluate_runs(runs, CFG, cov)
    split = evaluate_runs(runs[:1], CFG, cov) + evaluate_runs(runs[1:], CFG, cov)
    for a, b in zip(whole, split):
        assert a["label"] == b["label"]
        for name in a["alarms"]:
            assert all(np.array_equal(x, y) for x, y in zip(a["alarms"][name],
                                                             b["alarms"][name])), name


@pytest.mark.slow
def test_campaign_command_end_to_end(tmp_path, capsys):
    out = tmp_path / "c"
    args = ["campaign", "--n", "6", "--train", "2", "--calibrate", "4", "--batch", "3",
            "--out", str(out)]
    assert main([*args, "--jobs", "2", "--quiet"]) == 0
    js = json.loads((out / "campaign.json").read_text())
    assert js["meta"]["n_runs"] == 6 and set(js["detectors"]) >= {
        "falm", "norm", "cusum", "nis", "mu_jacobian", "alpha_inst"}
    op = js["detectors"]["falm"]["operating_point"]
    assert op is not None and op["threshold"] == CFG.estimator.alpha_threshold
    with open(out / "runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["kind"] for r in rows} <= set(js["meta"]["runs_by_kind"])
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 2 and "matched false-alarm" in page
    # the same campaign in one process: the same numbers
    out2 = tmp_path / "c2"
    assert main([*args[:-1], str(out2), "--jobs", "1", "--quiet"]) == 0
    js2 = json.loads((out2 / "campaign.json").read_text())
    assert js2["detectors"] == js["detectors"] and js2["matched"] == js["matched"]
    assert main(["campaign", "--n", "0", "--out", str(tmp_path / "x")]) == 2
    assert "at least 1" in capsys.readouterr().err


def test_nominal_flight_runs_are_harmless_and_seeded_apart():
    runs = nominal_flight_scenarios(40, 1)
    kinds = {f.kind for sc in runs for f in sc.faults}
    assert kinds <= {"benign_transient"} and any(not sc.faults for sc in runs)
    scored = {r.scenario.seed for r in draw_scenarios(300, 1)}
    assert not scored & {sc.seed for sc in runs}


@pytest.mark.slow
def test_calibrated_warning_counts_what_the_warning_detector_counts():
    """The calibration's count at each sigma (slope test plus what does not depend on
    sigma) equals the level >= 1 rises of the detector scored in the campaign."""
    scen = nominal_flight_scenarios(5, 3)
    sigma, info = calibrate_warning(scen, CFG)
    assert info["n_runs"] == 5
    from falm_monitor.campaign.evaluate import _warning_counts
    from falm_monitor.measure import nominal

    counts = _warning_counts(scen, CFG)
    det = FalmWarning()
    data = [run_data(tel, CFG) for tel in simulate_many(scen)]
    for s in (3.0, 6.0, 12.0):
        want = sum(len(det.alarms(d, s)) for d in data)
        got = int(counts[int(np.flatnonzero(nominal.SIGMAS == s)[0])])
        assert got >= want  # a slope warning and an alarm can overlap: counted twice
        assert got - want <= 1
    if sigma is not None:
        assert sum(len(det.alarms(d, sigma)) for d in data) <= 0.01 * len(data)


@pytest.mark.slow
def test_the_whitened_falm_is_calibrated_on_the_nominal_stream_only():
    """calibrate --whiten's rule on the campaign's nominal-flight stream: W whitens that
    stream (W S W = I), the floor sits above the whitened error, and the scored runs'
    seeds are not in it."""
    from falm_monitor.campaign.detectors import FalmPhased, FalmWhitened, default_detectors
    from falm_monitor.campaign.evaluate import whitened_config
    from falm_monitor.config import weight_matrix

    stream = nominal_flight_scenarios(8, 3)
    cfg, phased, fig = whitened_config(stream, CFG)
    W = weight_matrix(cfg)
    S = np.array(fig["S"])
    assert W is not None and 0.0 <= fig["shrinkage"] <= 1.0
    np.testing.assert_allclose(W @ S @ W, np.eye(len(S)), atol=1e-3)
    assert cfg.estimator.amplitude_floor == fig["amplitude_floor"] > 0
    dets = default_detectors(CFG, np.eye(len(S)), None, cfg, phased)
    assert any(isinstance(d, FalmWhitened) for d in dets)
    assert any(isinstance(d, FalmPhased) for d in dets)
    # floors by phase: calibrate --phase-floors' rule on the same stream and W
    floors = phased.estimator.floors_by_phase
    assert set(floors) == {"braking", "terminal"}  # 'final' is too short for one
    assert floors["braking"] < cfg.estimator.amplitude_floor  # the gate no longer sets it
    assert phased.estimator.phase_settle_divergence and phased.weights == cfg.weights
    # the gates' settling has a limit of its own, above their nominal transient
    assert phased.estimator.phase_settle_limit > floors["terminal"]
    levels = fig["by_phase"]["phases"]
    assert all(floors[k] == pytest.approx(levels[k]["amplitude_floor"], rel=5e-3)
               for k in floors)
    scored = {r.scenario.seed for r in draw_scenarios(20, 3)}
    assert not scored & {sc.seed for sc in stream}
