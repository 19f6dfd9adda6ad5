"""``falm calibrate`` on nominal bags with known error scales and correlation times.

The bags: a reference on a circle, the state off it by an Ornstein-Uhlenbeck error
per axis (position 0.2 m, velocity 0.05 m/s, correlation 1.5 s), 20 Hz, 400 s
each. The proposals are checked against that truth, the parameter file is loaded
by the replay and by the node unchanged, and the false-warning rates are
reported on calibration and held-out logs.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from bagtools import TS2, odometry, write_bag2
from scipy.signal import lfilter

from falm_monitor.cli import main
from falm_monitor.config import load_config
from falm_monitor.measure import nominal

ODOM = "nav_msgs/msg/Odometry"
RATE, DURATION, TAU = 20.0, 400.0, 1.5
SIGMA = {"position": 0.2, "velocity": 0.05}
ARGS = ["--state-topic", "/s", "--reference-topic", "/r", "--components", "position,velocity"]


def ou(rng, n: int, sigma: float, tau: float = TAU) -> np.ndarray:
    phi = math.exp(-1.0 / (RATE * tau))
    z = rng.normal(0.0, sigma * math.sqrt(1.0 - phi * phi), (n, 3))
    x0 = rng.normal(0.0, sigma, (1, 3))
    return lfilter([1.0], [1.0, -phi], z, axis=0, zi=phi * x0)[0]


def nominal_bag(path: Path, seed: int, grow: float = 0.0, scale: float = 1.0) -> Path:
    """A nominal log; ``grow``: its position error grows as exp(grow t) (a fault), ``scale``:
    its error that many times the others'."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + seed * 1000.0 + np.arange(int(DURATION * RATE)) / RATE
    a = 0.1 * (t - t[0])
    ref = np.stack([20 * np.cos(a), 20 * np.sin(a), np.full(len(t), 5.0)], axis=1)
    vel = np.stack([-2 * np.sin(a), 2 * np.cos(a), np.zeros(len(t))], axis=1)
    st = ref + scale * ou(rng, len(t), SIGMA["position"]) * np.exp(grow * (t - t[0]))[:, None]
    sv = vel + scale * ou(rng, len(t), SIGMA["velocity"])
    ns = np.round(t * 1e9).astype(np.int64)
    s = [(int(ns[k] + 2e6), odometry(TS2, t[k], st[k], vel=sv[k])) for k in range(len(t))]
    r = [(int(ns[k] + 1e6), odometry(TS2, t[k], ref[k], vel=vel[k])) for k in range(len(t))]
    return write_bag2(path, {"/s": (ODOM, s), "/r": (ODOM, r)})


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    logs = [nominal_bag(root / f"log{i}", i) for i in range(4)]
    out = root / "out"
    rc = main(["calibrate", *map(str, logs), *ARGS, "--out", str(out), "--quiet"])
    assert rc == 0
    return logs, out, json.loads((out / "calibration.json").read_text())


def test_scales_and_correlation_times_within_ten_percent_of_the_truth(calibrated):
    _, _, r = calibrated
    for comp, sigma in SIGMA.items():
        c = r["components"][comp]
        assert c["scale"] == pytest.approx(sigma, rel=0.1)
        assert c["corr_s"] == pytest.approx(TAU, rel=0.1)
    w = r["proposed"]["weights"]
    assert w[0] == pytest.approx(1 / SIGMA["position"], rel=0.1)
    assert w[1] == pytest.approx(1 / SIGMA["velocity"], rel=0.1)
    longest = max(r["components"][c]["corr_s"] for c in SIGMA)
    assert r["proposed"]["window_s"] == math.ceil(2 * max(4 * longest, 5.0)) / 2  # 6-6.5 s
    assert r["proposed"]["noise_corr_s"] == 0.0


def test_the_floor_holds_the_nominal_error_and_the_rates_are_reported(calibrated):
    logs, _, r = calibrated
    p = r["proposed"]
    # unit RMS per element, 6 elements: ||dX|| ~ sqrt(6); the floor above its 99.9 %
    assert p["amplitude_floor"] > r["figures"]["norm_p999"] > math.sqrt(6)
    assert p["warning_floor"] >= p["amplitude_floor"] / 4
    assert len(r["logs"]["held_out"]) == 1 and len(r["logs"]["calibration"]) == 3
    cal, held = r["achieved"]["calibration"], r["achieved"]["held_out"]
    assert cal["per_hour"] <= r["target_false_warnings_per_hour"]
    assert held["hours"] == pytest.approx(DURATION / 3600.0, rel=0.01)
    assert held["per_hour_95_upper"] == pytest.approx(
        nominal.poisson_upper(held["false_warnings"], held["hours"]))
    assert r["samples"] == 4 * int(DURATION * RATE)


def test_the_parameter_file_loads_in_the_replay_unchanged(calibrated, tmp_path, capsys):
    logs, out, r = calibrated
    cfg = load_config(out / "params.yaml")
    assert cfg.estimator.warning_sigma == r["proposed"]["warning_sigma"]
    assert list(cfg.weights) == pytest.approx(r["proposed"]["weights"])
    rc = main(["replay", str(logs[-1]), "--config", str(out / "params.yaml"), "--out",
               str(tmp_path / "o"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["config"]["warning_sigma"] == r["proposed"]["warning_sigma"]
    assert s["level_max"] == 0  # a nominal log: no warning at the calibrated levels
    assert (out / "calibration.png").stat().st_size > 10_000
    assert "warning_sigma" in (out / "calibration.html").read_text()
    doc = yaml.safe_load((out / "params.yaml").read_text())
    # the wildcard: the node reads it under any name and namespace
    assert set(doc) == {"/**"} and "ros__parameters" in doc["/**"]


def node_prints(params: Path, where: list[str], code: str) -> str:
    """Start the node on ``params`` in a child process, run ``code`` on it (``n``), and
    return what it printed (the node needs rclpy: skipped where there is none)."""
    pytest.importorskip("rclpy")
    full = ("import rclpy; from falm_monitor.ros.node import MonitorNode; rclpy.init(); "
            f"n = MonitorNode(cli_args=['--ros-args', *{where!r}, '--params-file', "
            f"{str(params)!r}]); {code}; n.destroy_node(); rclpy.shutdown()")
    p = subprocess.run([sys.executable, "-c", full], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


@pytest.mark.parametrize("where", [[], ["-r", "__ns:=/veh1", "-r", "__node:=falm_b"]],
                         ids=["default name", "namespaced and renamed"])
def test_the_parameter_file_starts_the_node_unchanged(calibrated, where):
    """In a child process (the node needs rclpy; skipped where there is none); under a
    namespace and another node name too."""
    _, out, r = calibrated
    out_ = node_prints(out / "params.yaml", where, "e = n.config.estimator; "
                       "print(e.warning_sigma, e.window_s, e.amplitude_floor)")
    got = [float(x) for x in out_.split()[-3:]]
    want = r["proposed"]
    assert got == [want["warning_sigma"], want["window_s"], want["amplitude_floor"]]


def test_bad_options_are_one_line(tmp_path, capsys):
    log = nominal_bag(tmp_path / "l", 9)
    for extra, words in ((["--holdout", "1.5"], "--holdout"),
                         (["--false-warnings", "0"], "--false-warnings")):
        rc = main(["calibrate", str(log), *ARGS, "--out", str(tmp_path / "o"), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and words in err and err.count("\n") == 1
    # the same log twice (by another path too) would validate on its own data
    other = tmp_path / "again"
    other.symlink_to(log)
    rc = main(["calibrate", str(log), str(other), *ARGS, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "is the same log as" in err and err.count("\n") == 1, err
    assert len(err) <= 200


def test_correlation_time_of_an_ar1_is_its_time_constant():
    rng = np.random.default_rng(3)
    for tau in (0.2, 1.0, 5.0):
        phi = math.exp(-0.01 / tau)
        x = lfilter([1.0], [1.0, -phi], rng.standard_normal((200_000, 2)), axis=0)
        t = np.arange(len(x)) * 0.01
        assert nominal.correlation_time(t, x) == pytest.approx(tau, rel=0.08)
    assert math.isnan(nominal.correlation_time(np.arange(10.0), np.ones(10)))


def test_warning_counts_count_runs_that_held():
    t = np.arange(10.0)
    z = np.array([0, 5, 5, 5, 0, 5, 0, 5, 5, 0], dtype=float)
    got = nominal.warning_counts(t, z, np.ones(10, bool), np.array([1.0, 6.0]), 1.0)
    assert got.tolist() == [2, 0]  # runs of 3 and 2 samples held >= 1 s; the single one not


def test_warning_counts_follow_the_machine_s_clear_time():
    """Two runs 2 s apart are one warning when clearing takes 3 s, two when it takes 1 s."""
    t = np.arange(12.0)
    z = np.array([0, 5, 5, 0, 0, 0, 5, 5, 0, 0, 0, 0], dtype=float)
    on = np.ones(12, bool)
    assert nominal.warning_counts(t, z, on, np.array([1.0]), 1.0, 3.0).tolist() == [1]
    assert nominal.warning_counts(t, z, on, np.array([1.0]), 1.0, 1.0).tolist() == [2]


def test_the_divergence_limit_goes_above_what_nominal_flight_holds_for_hold_s():
    """A plateau of 5 floors held 3 s is one alarm below 5 floors and none above; one of
    20 floors held 1 s (less than hold_s) is none; the limit is the margin above 5."""
    t = np.arange(0.0, 60.0, 0.1)
    norm = np.where((t >= 10) & (t < 13), 5.0, 1.0) + np.where((t >= 30) & (t < 31), 19.0, 0.0)
    counts = nominal.limit_counts([(t, norm)], 1.0, 2.0, 10.0)
    f = nominal.LIMIT_FACTORS
    assert (counts[f < 5.0] == 1).all() and (counts[f >= 5.0] == 0).all()
    first = f[f >= 5.0][0]
    assert nominal.choose_limit(counts, 0.0) == pytest.approx(nominal.LIMIT_MARGIN * first)
    assert nominal.choose_limit(counts, 1.0) == pytest.approx(nominal.LIMIT_MARGIN * f[0])
    assert math.isnan(nominal.choose_limit(np.ones(len(f)), 0.0))
    # two plateaus 5 s apart are one alarm when clearing takes 10 s, two when it takes 1 s
    twice = np.where(((t >= 10) & (t < 13)) | ((t >= 18) & (t < 21)), 5.0, 1.0)
    assert nominal.limit_counts([(t, twice)], 1.0, 2.0, 10.0)[0] == 1
    assert nominal.limit_counts([(t, twice)], 1.0, 2.0, 1.0)[0] == 2


def test_the_proposed_limit_leaves_nominal_logs_quiet_and_is_the_one_the_file_loads(calibrated):
    _, out, r = calibrated
    p = r["proposed"]
    assert p["divergence_factor"] > 1.0
    assert r["achieved"]["calibration"]["limit_alarms"] == 0
    assert r["achieved"]["held_out"]["limit_alarms"] == 0
    cfg = load_config(out / "params.yaml")
    assert cfg.estimator.divergence_factor == p["divergence_factor"]
    assert cfg.estimator.amplitude_limit == 0.0


def test_split_by_log_holds_out_at_least_one_and_a_zero_error_component_is_refused(
        calibrated, tmp_path, capsys):
    from falm_monitor.calibrate import split

    logs = [Path(f"/l{i}") for i in range(7)]
    cal, held = split(logs, 0.3)
    assert held == [2, 5] and sorted(cal + held) == list(range(7))
    assert split(logs[:2], 0.3) == ([0], [1]) and split(logs[:1], 0.3) == ([0], [])
    assert split(logs, 0.0) == (list(range(7)), [])
    bags, _, _ = calibrated
    rc = main(["calibrate", *map(str, bags[:2]), "--state-topic", "/s", "--reference-topic",
               "/r", "--components", "position,attitude", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "attitude: the nominal error is 0" in err and err.count("\n") == 1
    rc = main(["calibrate", *map(str, bags[:2]), "--state-topic", "/s", "--reference-topic",
               "/r", "--tolerance", "position=0.5,attitude=0.1", "--out", str(tmp_path / "t"),
               "--quiet"])
    assert rc == 0
    r = json.loads((tmp_path / "t" / "calibration.json").read_text())
    assert r["proposed"]["weights"] == [2.0, 10.0]  # the tolerances' weights, kept


def test_a_failed_rerun_leaves_no_older_params_file_looking_current(calibrated, tmp_path,
                                                                    capsys):
    """calibrate --overwrite that fails (a log that is not one) marks --out failed; the
    previous params.yaml is not left for the node to load as if it were this run's."""
    logs, out, _ = calibrated
    again = tmp_path / "again"
    shutil.copytree(out, again)
    assert (again / "params.yaml").is_file()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log at all")
    rc = main(["calibrate", str(logs[0]), str(junk), *ARGS, "--out", str(again),
               "--overwrite"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert not (again / "params.yaml").exists()
    assert json.loads((again / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize(("grow", "scale", "rule"), [(0.01, 1.0, "grows x"),
                                                      (0.0, 20.0, "the other logs' median")])
def test_a_log_that_is_not_nominal_is_refused_by_its_rule(calibrated, tmp_path, capsys, grow,
                                                          scale, rule):
    logs, _, _ = calibrated
    bad = nominal_bag(tmp_path / "bad", 9, grow=grow, scale=scale)
    rc = main(["calibrate", *map(str, logs[:3]), str(bad), *ARGS, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "bad is not nominal" in err and rule in err, err
    assert len(err.rstrip("\n")) <= 200  # the path cut in the middle



RHO = 0.9  # the position-velocity correlation of each axis in correlated_bag


def correlated_bag(path: Path, seed: int) -> Path:
    """A nominal log whose velocity error follows its position error (correlation 0.9)."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + seed * 1000.0 + np.arange(int(DURATION * RATE)) / RATE
    a = 0.1 * (t - t[0])
    ref = np.stack([20 * np.cos(a), 20 * np.sin(a), np.full(len(t), 5.0)], axis=1)
    vel = np.stack([-2 * np.sin(a), 2 * np.cos(a), np.zeros(len(t))], axis=1)
    # a short correlation time: 2000 independent samples in the 3 calibration logs, so the
    # covariance's sampling error (3 %) is well inside the 10 % asked of it
    e_p = ou(rng, len(t), 1.0, tau=0.3)
    e_o = ou(rng, len(t), 1.0, tau=0.3)
    st = ref + SIGMA["position"] * e_p
    sv = vel + SIGMA["velocity"] * (RHO * e_p + math.sqrt(1 - RHO ** 2) * e_o)
    ns = np.round(t * 1e9).astype(np.int64)
    s = [(int(ns[k] + 2e6), odometry(TS2, t[k], st[k], vel=sv[k])) for k in range(len(t))]
    r = [(int(ns[k] + 1e6), odometry(TS2, t[k], ref[k], vel=vel[k])) for k in range(len(t))]
    return write_bag2(path, {"/s": (ODOM, s), "/r": (ODOM, r)})


@pytest.fixture(scope="module")
def whitened(tmp_path_factory):
    root = tmp_path_factory.mktemp("white")
    logs = [correlated_bag(root / f"log{i}", 10 + i) for i in range(4)]
    out = root / "out"
    rc = main(["calibrate", *map(str, logs), *ARGS, "--whiten", "--out", str(out), "--quiet"])
    assert rc == 0
    return logs, out, json.loads((out / "calibration.json").read_text())


def test_whiten_recovers_the_nominal_covariance_within_ten_percent(whitened):
    _, _, r = whitened
    S = np.array(r["covariance"]["S"])
    sp, sv = SIGMA["position"], SIGMA["velocity"]
    true = np.zeros((6, 6))
    for i in range(3):
        true[i, i], true[3 + i, 3 + i] = sp ** 2, sv ** 2
        true[i, 3 + i] = true[3 + i, i] = RHO * sp * sv
    scale = np.sqrt(np.outer(np.diag(true), np.diag(true)))
    np.testing.assert_array_less(np.abs(S - true), 0.1 * scale + 1e-12)
    assert 0.0 <= r["covariance"]["shrinkage"] < 0.05  # plenty of data: barely shrunk
    W = np.array(r["proposed"]["weights"]).reshape(6, 6)
    np.testing.assert_allclose(W @ S @ W, np.eye(6), atol=1e-4)  # W = S^(-1/2)


def test_the_whitened_amplitude_is_chi_square_on_held_out_logs(whitened):
    """||W dX||^2 ~ chi-square(6) on the held-out log (samples a correlation time apart),
    by a goodness-of-fit test; and without whitening it is not (the correlation shows)."""
    from scipy.stats import chi2, kstest

    logs, out, r = whitened
    assert r["covariance"]["chi2_p"]["held_out"] > 0.01
    cfg = load_config(out / "params.yaml")
    from falm_monitor.calibrate import read_nominal
    from falm_monitor.config.weights import weigh

    held = read_nominal(Path(r["logs"]["held_out"][0]), cfg, frozenset({"state_topic"}))
    z2 = (weigh(cfg, held.dx[::12]) ** 2).sum(axis=1)  # 0.6 s apart
    assert kstest(z2, chi2(6).cdf).pvalue > 0.01
    diag = cfg.with_values(weights=[1 / SIGMA["position"], 1 / SIGMA["velocity"]])
    z2d = (weigh(diag, held.dx[::12]) ** 2).sum(axis=1)
    assert kstest(z2d, chi2(6).cdf).pvalue < 1e-3


def test_the_matrix_params_file_loads_in_the_replay_and_a_nominal_log_stays_quiet(
        whitened, tmp_path, capsys):
    logs, out, r = whitened
    cfg = load_config(out / "params.yaml")
    assert len(cfg.weights) == 36
    rc = main(["replay", str(logs[-1]), "--config", str(out / "params.yaml"), "--out",
               str(tmp_path / "o"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["config"]["weights"] == r["proposed"]["weights"] and s["level_max"] == 0


def test_the_matrix_params_file_starts_the_node_with_the_matrix(whitened):
    _, out, r = whitened
    lines = node_prints(out / "params.yaml", [], "print(list(n.config.weights)); "
                        "print(n.pipeline.params.perturbation.matrix is not None)"
                        ).strip().splitlines()
    assert eval(lines[-2]) == r["proposed"]["weights"] and lines[-1] == "True"


# -- amplitude floors by guidance phase (--phase-floors) -----------------------------------
LOUD = 4.0  # the terminal phase's nominal error, in braking's


def phased_bag(path: Path, seed: int, braking: float = 1.0,
               names: tuple[str, str] = ("braking", "terminal"), offset: float = 0.0) -> Path:
    """A nominal log in two guidance phases: 'braking' for 200 s at the module's error
    scales (times ``braking``), then 'terminal' with LOUD times them; a std_msgs/String
    /phase topic. ``names``: the two phases' texts; ``offset``: metres added to the
    state's x from 250 s (a divergence)."""
    rng = np.random.default_rng(100 + seed)
    n = int(DURATION * RATE)
    t = 1.7e9 + seed * 1000.0 + np.arange(n) / RATE
    loud = np.where(t - t[0] < 200.0, braking, LOUD)[:, None]
    ref = np.stack([0.5 * (t - t[0]), np.zeros(n), np.full(n, 5.0)], axis=1)
    vel = np.tile([0.5, 0.0, 0.0], (n, 1))
    st = ref + loud * ou(rng, n, SIGMA["position"])
    st[t - t[0] >= 250.0, 0] += offset
    sv = vel + loud * ou(rng, n, SIGMA["velocity"])
    ns = np.round(t * 1e9).astype(np.int64)
    String = TS2.types["std_msgs/msg/String"]
    return write_bag2(path, {
        "/s": (ODOM, [(int(ns[k] + 2e6), odometry(TS2, t[k], st[k], vel=sv[k]))
                      for k in range(n)]),
        "/r": (ODOM, [(int(ns[k] + 1e6), odometry(TS2, t[k], ref[k], vel=vel[k]))
                      for k in range(n)]),
        "/phase": ("std_msgs/msg/String", [(int(ns[0]), String(data=names[0])),
                                           (int(ns[4000]), String(data=names[1]))])})


@pytest.fixture(scope="module")
def phased(tmp_path_factory):
    root = tmp_path_factory.mktemp("phased")
    logs = [phased_bag(root / f"log{i}", i) for i in range(4)]
    out = root / "out"
    rc = main(["calibrate", *map(str, logs), *ARGS, "--set", "phase_topic=/phase",
               "--phase-floors", "--out", str(out), "--quiet"])
    assert rc == 0
    return logs, out, json.loads((out / "calibration.json").read_text())


def test_each_phase_gets_the_floor_of_its_own_nominal_error(phased):
    """The weighted error is a scaled chi(6) in each phase: weights 1 / the pooled scale
    make braking's sqrt(2 / (1 + LOUD^2)) chi(6) and terminal's LOUD times that; each
    floor is 1.25 times its 99.9th percentile (20 %: OU samples, a few hundred
    independent ones per phase), the whole-flight floor terminal's."""
    from scipy.stats import chi2

    _, _, r = phased
    p999 = math.sqrt(chi2.ppf(0.999, 6)) * math.sqrt(2.0 / (1.0 + LOUD ** 2))
    floors = {k: float(v) for k, v in (e.split("=") for e in
                                       r["proposed"]["phase_floors"].split(", "))}
    assert list(floors) == ["braking", "terminal"]
    assert floors["braking"] == pytest.approx(1.25 * p999, rel=0.2)
    assert floors["terminal"] == pytest.approx(1.25 * LOUD * p999, rel=0.2)
    assert floors["terminal"] / floors["braking"] == pytest.approx(LOUD, rel=0.15)
    assert r["proposed"]["amplitude_floor"] >= 0.9 * floors["terminal"]
    assert r["proposed"]["phase_settle_divergence"] is True
    # the settling after the change has a limit of its own, above the louder phase's floor
    assert r["proposed"]["phase_settle_limit"] > floors["terminal"]
    assert r["phases"]["braking"]["samples"] > 10_000
    assert r["achieved"]["held_out"]["limit_alarms"] == 0


def test_the_phase_floors_file_loads_and_a_braking_offset_alarms_only_by_phase(
        phased, tmp_path):
    """The written file loads in the replay; a held-out log stays quiet; the same log
    with braking's error raised to terminal's alarms with the floors by phase and not
    with the whole-flight floor."""
    logs, out, r = phased
    cfg = load_config(out / "params.yaml")
    assert cfg.estimator.floors_by_phase and cfg.phase_topic == "/phase"
    assert main(["replay", r["logs"]["held_out"][0], "--config", str(out / "params.yaml"),
                 "--out", str(tmp_path / "held"), "--quiet"]) == 0
    assert json.loads((tmp_path / "held" / "summary.json").read_text())["level_max"] == 0
    loud = phased_bag(tmp_path / "loud", 9, braking=LOUD)  # terminal's error all along
    assert main(["replay", str(loud), "--config", str(out / "params.yaml"), "--out",
                 str(tmp_path / "by_phase"), "--quiet"]) == 0
    s = json.loads((tmp_path / "by_phase" / "summary.json").read_text())
    assert s["alarm_intervals_since_start"] and all(
        a < 200.0 for a, _, _ in s["alarm_intervals_since_start"])
    assert main(["replay", str(loud), "--config", str(out / "params.yaml"), "--set",
                 "phase_floors=", "--out", str(tmp_path / "whole"), "--quiet"]) == 0
    assert json.loads((tmp_path / "whole" / "summary.json").read_text())["level_max"] < 2


def test_phase_floors_need_a_string_phase_topic(phased, tmp_path, capsys):
    logs, _, _ = phased
    rc = main(["calibrate", *map(str, logs[:2]), *ARGS, "--phase-floors", "--out",
               str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "set --set phase_topic=" in err
    assert len(err.strip()) <= 200


#: phase texts a log may carry that phase_floors cannot hold: YAML that would open a new
#: section (a floor of 1e5, no divergence limit), ESC/NUL/BEL, a blank at an end
HOSTILE = ["terminal\nfalm_monitor:\n  ros__parameters:\n    amplitude_floor: 100000.0\n"
           "    divergence_factor: .inf\n#",
           "\x1b]0;owned\x07\x1b[2J\x00terminal",
           " terminal"]


def test_phase_names_from_a_log_never_become_configuration(tmp_path):
    """Calibration logs whose second phase is named by hostile text: calibrate gives
    those phases no floor (each keeps amplitude_floor, a note says so, escaped), the
    file loads to exactly the values proposed, nothing raw reaches the terminal, and a
    replay with the file still alarms on a 1 km divergence in the hostile phase."""
    logs = [phased_bag(tmp_path / f"log{i}", i, names=("braking", name))
            for i, name in enumerate(HOSTILE)]
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "falm_monitor", "calibrate", *map(str, logs),
                        *ARGS, "--set", "phase_topic=/phase", "--phase-floors", "--holdout",
                        "0", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for stream in (r.stdout, r.stderr):
        assert not any(not (c.isprintable() or c == "\n") for c in stream), repr(stream[-500:])
    res = json.loads((out / "calibration.json").read_text())
    assert res["proposed"]["phase_floors"].split("=")[0] == "braking"
    assert sum("phase_floors cannot hold" in n for n in res["notes"]) == len(HOSTILE)
    text = (out / "params.yaml").read_text()
    body = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert body[0] == "/**:" and all(ln.startswith("  ") for ln in body[1:])
    assert yaml.safe_load(text).keys() == {"/**"}
    cfg = load_config(out / "params.yaml")
    assert {k: v for k, v in cfg.to_flat().items() if k in res["proposed"]} == res["proposed"]
    assert cfg.estimator.amplitude_floor < 1e3 and math.isfinite(cfg.estimator.divergence_factor)
    far = phased_bag(tmp_path / "far", 7, names=("braking", HOSTILE[0]), offset=1000.0)
    assert main(["replay", str(far), "--config", str(out / "params.yaml"), "--out",
                 str(tmp_path / "far_out"), "--quiet"]) == 0
    s = json.loads((tmp_path / "far_out" / "summary.json").read_text())
    assert s["level_max"] == 2 and any(a >= 250.0 for a, _, _ in s["alarm_intervals_since_start"])


@pytest.mark.parametrize("name", [*HOSTILE, "", "a=b", "x" * 65])
def test_phase_floors_refuse_a_name_outside_the_grammar_in_one_line(name):
    from falm_monitor.config import ConfigError
    from falm_monitor.config.phases import floor_text, name_problem, phase_floors

    assert name_problem(name) is not None
    with pytest.raises(ConfigError) as err:
        floor_text({name: 1.0})
    assert "\n" not in str(err.value) and len(str(err.value)) <= 200
    assert str(err.value).isprintable()
    if name == name.strip() and name and "=" not in name and "," not in name:
        with pytest.raises(ConfigError) as err:
            phase_floors(f"{name}=2.0")
        assert str(err.value).isprintable() and len(str(err.value)) <= 200
    assert name_problem("terminal") is None and phase_floors("terminal=2") == {"terminal": 2.0}
