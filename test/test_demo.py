"""The lunar-descent simulator, the demo's claims, and the report."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from falm_monitor.cli import main
from falm_monitor.report import FIGURES, find_runs, make_report
from falm_monitor.sim import (
    BIASED,
    FAILED,
    G_MOON,
    SUCCESS,
    Vehicle,
    dispersed,
    plan,
    simulate,
    simulate_many,
    write_bags,
)


def test_plan_is_kinematically_consistent_and_feasible():
    t, R, V, A = plan()
    dt = t[1] - t[0]
    # positions integrate the velocities (trapezoid), velocities the accelerations
    np.testing.assert_allclose(np.diff(R, axis=0), 0.5 * (V[1:] + V[:-1]) * dt, atol=1e-6)
    acc = A + np.array([0.0, 0.0, -G_MOON])
    np.testing.assert_allclose(np.diff(V, axis=0), acc[:-1] * dt, atol=1e-9)
    veh = Vehicle()
    # the thrust acceleration never asks more than the engine gives at the start mass
    # (it burns mass, so the same force gives more acceleration later)
    assert np.linalg.norm(A, axis=1).max() * veh.mass0 <= veh.thrust_max * 3.0
    # it starts at 30 km, 1.69 km/s, and reaches the ground slowly
    assert R[0, 2] == 30_000.0 and V[0, 0] == 1690.0
    k = np.flatnonzero(R[:, 2] <= 0.0)[0]
    assert abs(V[k, 2]) < 2.0 and abs(V[k, 0]) < 0.5


@pytest.mark.slow
def test_energy_balance_of_the_flight():
    """Without dispersions the truth follows the plan; thrust work explains the energy."""
    quiet = dataclasses.replace(SUCCESS, thrust_noise=0.0, init_pos_sigma=0.0,
                                init_vel_sigma=0.0)
    tel = simulate(quiet)
    assert tel.outcome == "landed" and tel.touchdown_speed < 3.0
    e = 0.5 * np.sum(tel.truth_vel**2, axis=1) + G_MOON * tel.truth_pos[:, 2]
    assert e[-1] < 0.01 * e[0]  # braking removed the orbital energy
    assert np.all(np.diff(e) < 1.0)  # the engine only ever takes energy out here


@pytest.mark.slow
def test_reproducible_by_seed_and_seed_matters():
    a, b = simulate(FAILED), simulate(FAILED)
    np.testing.assert_array_equal(a.nav_pos, b.nav_pos)
    c = simulate(dataclasses.replace(FAILED, seed=99))
    assert not np.array_equal(a.nav_pos, c.nav_pos)


@pytest.mark.slow
def test_outcomes_of_the_scenarios():
    s, b, f = simulate_many([SUCCESS, BIASED, FAILED])
    assert s.outcome == "landed" and b.outcome == "landed" and f.outcome == "crashed"
    assert f.touchdown_t < s.touchdown_t
    assert f.touchdown_t > FAILED.faults[0].onset_s  # the fault came first


@pytest.mark.slow
def test_batched_runs_equal_single_runs():
    """A run's noise is its own: simulating it with others changes nothing."""
    alone = simulate(BIASED)
    together = simulate_many([SUCCESS, BIASED, FAILED])[1]
    np.testing.assert_array_equal(alone.nav_pos, together.nav_pos)
    assert alone.touchdown_t == together.touchdown_t


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--out", str(out)]) == 0
    return out


def test_demo_claims(demo_dir):
    import json

    fs = json.loads((demo_dir / "replay" / "failed" / "summary.json").read_text())
    ss = json.loads((demo_dir / "replay" / "successful" / "summary.json").read_text())
    bs = json.loads((demo_dir / "replay" / "biased" / "summary.json").read_text())
    for key in ("alpha_max", "alpha_mean", "instability_frequency", "cumulative_instability",
                "beta_max"):
        assert fs[key] > ss[key], key
    assert ss["alarm"] is False and bs["alarm"] is False and fs["alarm"] is True
    crash = simulate(FAILED).touchdown_t
    onset = FAILED.faults[0].onset_s
    raised = [a - 1.7e9 for a, _, _ in fs["alarm_intervals"]]
    assert raised[0] >= onset  # nothing before the fault
    assert raised[0] < crash - 10.0  # raised well before the failure
    assert bs["phase_changes"] == 2 and fs["phase_changes"] >= 1
    for name in ("failed", "successful", "biased"):
        assert (demo_dir / "bags" / name / "metadata.yaml").exists()


def test_the_warning_story_is_what_the_indicators_show(demo_dir):
    """The demo's measured account of each run's warnings, against the files it reads."""
    import json
    import math

    import numpy as np

    from falm_monitor.config import load_config
    from falm_monitor.core.result import RunResult
    from falm_monitor.demo import demo_config_path, warning_story

    cfg = load_config(demo_config_path())
    for name in ("successful", "biased", "failed"):
        folder = demo_dir / "replay" / name
        s = json.loads((folder / "summary.json").read_text())
        line = warning_story(name, RunResult.from_json(s), folder, cfg)
        warned = s["warning_intervals_since_start"]
        if name == "failed":
            d = np.genfromtxt(folder / "indicators.csv", delimiter=",", names=True)
            t = d["t"] - s["t_start"]
            ok = (d["valid"] > 0) & (d["log_norm"] > math.log(cfg.estimator.warning_floor))
            before = ok & (t < s["alarm_intervals_since_start"][0][0])
            zmax = np.nanmax(d["alpha"][before] / d["alpha_se"][before])
            early = warned and warned[0][0] < s["alarm_intervals_since_start"][0][0]
            assert line.startswith("[ok]") == bool(early)
            if not early:
                assert f"{zmax:.1f} standard errors" in line
        else:
            assert line.startswith("[ok]") == (not warned), line


def _replay(tel, tmp_path, name, **changes):
    from falm_monitor.config import load_config
    from falm_monitor.demo import demo_config_path
    from falm_monitor.replay import replay_bag

    cfg = load_config(demo_config_path())
    if changes:
        cfg = cfg.with_values(**changes)
    bag = write_bags(tel, tmp_path / "bags" / name)
    return replay_bag(bag, cfg, tmp_path / "out" / name)


@pytest.mark.slow
def test_the_phase_topic_is_what_keeps_the_biased_gate_transient_quiet(tmp_path):
    """Without the phase input the biased descent's gate transient alarms (a false
    alarm: it lands); with it, no alarm, and the fault-only descent still alarms."""
    b, f = simulate_many([BIASED, FAILED])
    blind = _replay(b, tmp_path, "blind", phase_topic="")
    assert blind.alarm and blind.phase_changes == 0
    first = blind.alarm_intervals[0][0] - 1.7e9
    assert 680.0 <= first < 690.0  # at the gate
    told = _replay(b, tmp_path, "told")
    assert not told.alarm and told.level_max == 0  # the settle period shows nothing
    fault = _replay(f, tmp_path, "fault")
    assert fault.alarm and fault.alarm_intervals[0][0] - 1.7e9 >= 690.0


@pytest.mark.slow
def test_claims_hold_on_other_seeds(tmp_path):
    """Nominal and biased descents never alarm, the fault-only one alarms after its
    onset and before its crash, on seeds the demo does not use."""
    seeds = (21, 22, 23, 24)
    scs = [dispersed(base, s) for s in seeds for base in (SUCCESS, BIASED, FAILED)]
    for sc, tel in zip(scs, simulate_many(scs)):
        s = _replay(tel, tmp_path, f"{sc.name}{sc.seed}")
        raised = [a - 1.7e9 for a, _, _ in s.alarm_intervals]
        if sc.faults:
            assert tel.outcome == "crashed", sc
            assert raised and raised[0] >= sc.faults[0].onset_s, (sc, raised)
            assert raised[0] < tel.touchdown_t - 10.0, (sc, raised)
        else:
            assert tel.outcome == "landed", sc
            assert not raised, (sc, raised)


def test_report_has_every_figure_and_series(demo_dir, tmp_path):
    res = make_report([demo_dir / "replay"], tmp_path / "rep")
    assert sorted(res["runs"]) == ["biased", "failed", "successful"]
    assert set(res["figures"]) == {stem for stem, *_ in FIGURES}
    for f in res["figures"].values():
        assert f["path"].stat().st_size > 10_000
        assert sorted(f["series"]) == ["biased", "failed", "successful"]
        assert f["caption"]
        assert f["shaded"] == ["alarm: failed"]  # each run's alarms, in its colour
    figs = res["figures"]
    assert figs["alpha"]["thresholds"] == ["alpha_threshold 0.05"]
    assert figs["perturbation"]["thresholds"] == [
        "amplitude floor 1", "divergence limit 3", "ln eps (eps 0.2): log norm floored"]
    page = res["html"].read_text()
    assert page.count("data:image/png;base64,") == 6 and "Summary" in page
    assert page.count("<figcaption>") == 6
    assert "<script" not in page  # self-contained, static
    assert main(["report", str(tmp_path / "nothing")]) == 2
    runs = find_runs([demo_dir / "replay" / "failed"])
    assert len(runs) == 1 and math.isfinite(runs[0].data["t"][0])
    # the demo's own page carries the paper comparison and the claims
    demo_page = (demo_dir / "report" / "report.html").read_text()
    assert "Table tab:lunar_metrics" in demo_page and "paper failed" in demo_page
    assert demo_page.count("<li>ok:") == 4
