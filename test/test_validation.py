"""The Monte Carlo reproduction on small n: rates, escapes, jobs, table."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from falm_monitor.cli import main
from falm_monitor.measure import jacobian, matrix_measure
from falm_monitor.validation import (
    Study,
    aggregate,
    evaluate,
    fa_rate,
    initial_conditions,
    integrate_fixed,
    integrate_loop,
    jacobian_mu2,
    mc_field,
    mc_increment,
    run_study,
)


def test_increment_and_jacobian_measure_closed_forms():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (200, 2))
    d = rng.normal(size=(200, 2)) * 0.1
    np.testing.assert_allclose(mc_increment(x, d), mc_field(x + d) - mc_field(x), atol=1e-14)
    J = jacobian(mc_field, x)
    np.testing.assert_allclose(jacobian_mu2(x), matrix_measure(J), rtol=1e-7, atol=1e-8)


def test_fixed_step_agrees_with_a_tight_reference():
    x0 = initial_conditions(12, 3)
    dx0 = np.tile([1e-2, 0.0], (12, 1))
    fix = integrate_fixed(x0, dx0, 20.0, 0.01, 1, 10.0)
    ref = integrate_loop(x0, dx0, 20.0, 0.01, 10.0, rtol=1e-13, atol=1e-30)
    for j in range(12):
        end = min(ref.escape_t[j], fix.escape_t[j]) - 0.5
        m = ref.valid[j] & fix.valid[j] & (ref.t < end)
        a = np.log(np.linalg.norm(fix.dx[j][m], axis=1))
        b = np.log(np.linalg.norm(ref.dx[j][m], axis=1))
        assert np.max(np.abs(a - b)) < 1e-9
    # ||dx|| really decays to the atol region by t = 20 (why the paper's dx is noisy)
    calm = [j for j in range(12) if not math.isfinite(fix.escape_t[j])]
    final = [np.linalg.norm(fix.dx[j, -1]) for j in calm]
    assert min(final) < 1e-10 and max(final) < 1e-6


def test_proposed_equals_true_rate_up_to_differentiation_error():
    rows = evaluate(integrate_fixed(initial_conditions(20, 1), np.tile([1e-2, 0.0], (20, 1)),
                                    20.0, 0.01, 1, 10.0), "exact")
    for r in rows:
        assert r.rmse_fa < 1e-5 < r.rmse_jac
        assert r.rmse_fa < 1e-3 * r.rmse_jac


def test_escape_is_detected_and_truncated():
    # the lower-left corner near the saddle (-1, -1/3) escapes in finite time
    x0 = np.array([[-1.0, -0.9], [0.5, 0.5]])
    dx0 = np.tile([1e-2, 0.0], (2, 1))
    fix = integrate_fixed(x0, dx0, 20.0, 0.01, 1, 10.0)
    loop = integrate_loop(x0, dx0, 20.0, 0.01, 10.0)
    assert math.isfinite(fix.escape_t[0]) and not math.isfinite(fix.escape_t[1])
    assert 0.5 < fix.escape_t[0] < 6.0
    assert fix.escape_t[0] == pytest.approx(loop.escape_t[0], abs=0.02)
    rows = evaluate(fix, "exact")
    assert rows[0].escaped and rows[0].n_points < len(fix.t)
    agg_t = aggregate(rows, "truncate")
    agg_x = aggregate(rows, "exclude")
    assert agg_t["n_escaped"] == 1 and agg_t["n_compared"] == 2 and agg_x["n_compared"] == 1


@pytest.mark.slow
def test_results_do_not_depend_on_jobs(tmp_path):
    study = Study(n=30, seed=4)
    a = run_study(study, "exact", jobs=1)
    b = run_study(study, "exact", jobs=2)
    assert [r.__dict__ for r in a] == [r.__dict__ for r in b]
    p = run_study(Study(n=6, seed=4), "paper", jobs=2)
    q = run_study(Study(n=6, seed=4), "paper", jobs=1)
    assert [r.__dict__ for r in p] == [r.__dict__ for r in q]


@pytest.mark.slow
def test_cli_writes_table_json_csv_and_plots(tmp_path, capsys):
    rc = main(["validate-mc", "--n", "20", "--protocol", "both", "--out", str(tmp_path),
               "--plots", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "Median RMSE" in out and "Wilcoxon" in out and "paper Jac" in out
    res = json.loads((tmp_path / "mc_results.json").read_text())
    for proto in ("paper", "exact"):
        r = res["protocols"][proto]
        assert r["proposed_wins"] == 20 and r["jacobian_wins"] == 0
        # all realisations won: the two-sided Wilcoxon floor for n = 20
        assert r["wilcoxon_p"] == pytest.approx(1.9e-6, rel=0.05)
        for key in ("median_rmse", "mean_rmse", "mean_mae", "mean_max_error",
                    "median_spearman", "mean_spearman", "mean_pearson",
                    "mean_rmse_reduction_percent"):
            assert key in r
    assert res["protocols"]["paper"]["median_rmse"][1] > 10 * res["protocols"]["exact"][
        "median_rmse"][1]
    for name in ("mc_prediction", "mc_rmse", "mc_correlation", "mc_dominance"):
        assert (tmp_path / f"{name}.png").stat().st_size > 5000
    assert (tmp_path / "mc_realisations_paper.csv").read_text().count("\n") == 21
    assert main(["validate-mc", "--n", "1"]) == 2


def test_fa_rate_matches_the_library_measure():
    from falm_monitor.measure import fa_measure

    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (100, 2))
    d = rng.normal(size=(100, 2)) * 1e-3
    np.testing.assert_allclose(fa_rate(x, d), fa_measure(mc_field, x, d, 2), rtol=1e-9)


@pytest.mark.parametrize("extra", [
    ["--t-end", "inf"], ["--seed", "-1"], ["--dx0", "1e300"], ["--dx0", "20"],
    ["--n", "100000000"], ["--t-end", "1e6", "--dt", "1e-3"], ["--dt", "0"],
    ["--dx0", "nan"], ["--bound", "nan"], ["--jobs", "0"],
])
def test_bad_validate_mc_options_are_one_line(tmp_path, capsys, extra):
    """Values that would raise deep in the study (an infinite grid, a negative seed, a
    start beyond the escape bound) or ask for hours and gigabytes are refused first."""
    rc = main(["validate-mc", "--n", "4", "--quiet", "--out", str(tmp_path / "mc"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("falm: error: ") and err.count("\n") == 1, err
    assert len(err) <= 201 and not (tmp_path / "mc").exists()
