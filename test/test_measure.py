"""The analysis library against closed forms and the paper's theorems."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from falm_monitor.measure import (
    Box,
    MeasureError,
    chernoff_bound,
    fa_measure,
    fa_measure_delta,
    fa_measure_sup,
    format_design_table,
    jacobian,
    lipschitz_estimate,
    log_norm_grad,
    log_norm_hessian,
    matrix_measure,
    matrix_measure_limit,
    matrix_norm,
    model_parameters,
    norm_constants,
    rank_designs,
    risk_index,
    transient_parameters,
    vector_norm,
)
from falm_monitor.measure.projected import (
    ProjectedModel,
    ProjectionError,
    injection,
    projected_parameters,
    projection,
)

BOX3 = Box(-np.ones(3), np.ones(3))


def mc_field(x):
    """The paper's Monte Carlo system eq:mc_system."""
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([-x1 + 2 * x2 - x1 * x2, -2 * x2 + x1**3 - x1**2 * x2], axis=-1)


def brute_matrix_measure(A, p):
    """Independent closed forms, written from the definitions by loops."""
    n = len(A)
    if p == 1:
        return max(A[j, j] + sum(abs(A[i, j]) for i in range(n) if i != j) for j in range(n))
    if p == math.inf:
        return max(A[i, i] + sum(abs(A[i, j]) for j in range(n) if j != i) for i in range(n))
    return max(np.linalg.eigvals((A + A.T) / 2).real)


@pytest.mark.parametrize("p", [1.0, 2.0, math.inf])
def test_matrix_measure_closed_forms(p):
    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(4, 4))
        assert matrix_measure(A, p) == pytest.approx(brute_matrix_measure(A, p), rel=1e-12)
    batch = rng.normal(size=(5, 3, 3))
    np.testing.assert_allclose(matrix_measure(batch, p),
                               [brute_matrix_measure(M, p) for M in batch], rtol=1e-12)


@pytest.mark.parametrize("p", [1.0, 2.0, math.inf, 3.0])
def test_matrix_measure_equals_its_limit_definition(p):
    rng = np.random.default_rng(1)
    for _ in range(3):
        A = rng.normal(size=(3, 3))
        assert matrix_measure_limit(A, p) == pytest.approx(float(matrix_measure(A, p)),
                                                           rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("p", [1.0, 2.0, math.inf, 3.0])
def test_consistency_sup_of_linear_field_is_matrix_measure(p):
    """thm:consistency: sup m_p(Ax) = mu_p(A); p = 3 against the limit definition."""
    rng = np.random.default_rng(2)
    for _ in range(3):
        A = rng.normal(size=(3, 3))
        got = fa_measure_sup(lambda x, A=A: x @ A.T, BOX3, 0.5, p, samples=4000, local=4)
        ref = matrix_measure_limit(A, p) if p == 3.0 else brute_matrix_measure(A, p)
        assert got.value == pytest.approx(float(ref), rel=1e-6, abs=1e-7)
        # the maximising pair is returned and reproduces the value
        assert float(fa_measure(lambda x, A=A: x @ A.T, got.x, got.dx, p)) == pytest.approx(
            got.value, rel=1e-12)


def test_induced_norm_closed_forms_and_general_p():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    assert matrix_norm(A, 1) == pytest.approx(np.linalg.norm(A, 1))
    assert matrix_norm(A, 2) == pytest.approx(np.linalg.norm(A, 2))
    assert matrix_norm(A, math.inf) == pytest.approx(np.linalg.norm(A, np.inf))
    # general p lies between the bounds of Riesz-Thorin interpolation (1/p = 1/2 + ...)
    n3 = float(matrix_norm(A, 3))
    x = rng.normal(size=(20000, 3))
    ratio = vector_norm(x @ A.T, 3) / vector_norm(x, 3)
    assert ratio.max() <= n3 * (1 + 1e-12)
    assert ratio.max() >= 0.98 * n3


@pytest.mark.parametrize("p", [1.0, 2.0, math.inf, 3.0, 1.5])
def test_pointwise_measure_is_the_one_sided_limit(p):
    """eq:lognorm_def by brute force: (||dx + h dphi|| - ||dx||) / (h ||dx||), h -> 0+."""
    rng = np.random.default_rng(4)
    dx = rng.normal(size=(200, 4))
    dphi = rng.normal(size=(200, 4))
    if p == 1.0:
        dx[:, 1] = 0.0  # zero components: the limit takes |dphi_i| there
    if math.isinf(p):
        dx[:, 2] = np.abs(dx[:, 0]) * np.sign(dx[:, 2])  # ties for the max
        dx[:, 0] = np.abs(dx[:, 0]) * 3.0
        dx[:, 2] = dx[:, 0] * np.sign(rng.normal(size=200))
    got = fa_measure_delta(dx, dphi, p)
    r = vector_norm(dx, p)
    h = 1e-7
    quot = (vector_norm(dx + h * dphi, p) - r) / (h * r)
    np.testing.assert_allclose(got, quot, rtol=1e-5, atol=1e-5)


def test_m2_equals_growth_rate_of_the_integrated_pair():
    """m_2 along a pair = d/dt ln||dx(t)|| at t = 0 of two integrated trajectories."""
    rng = np.random.default_rng(5)
    for _ in range(5):
        x0 = rng.uniform(-1, 1, 2)
        dx0 = rng.normal(size=2) * 0.3

        def rhs(_t, z):
            return np.concatenate([mc_field(z[:2]), mc_field(z[2:])])

        z0 = np.concatenate([x0, x0 + dx0])
        h = 5e-5
        fwd = solve_ivp(rhs, (0, 2 * h), z0, dense_output=True, rtol=1e-13, atol=1e-15,
                        method="DOP853")
        bwd = solve_ivp(rhs, (0, -2 * h), z0, dense_output=True, rtol=1e-13, atol=1e-15,
                        method="DOP853")

        def ln(t, fwd=fwd, bwd=bwd):
            z = fwd.sol(t) if t >= 0 else bwd.sol(t)
            return math.log(np.linalg.norm(z[2:] - z[:2]))

        # five-point central difference of ln||dx(t)|| at t = 0
        rate = (ln(-2 * h) - 8 * ln(-h) + 8 * ln(h) - ln(2 * h)) / (12 * h)
        assert float(fa_measure(mc_field, x0, dx0, 2)) == pytest.approx(rate, rel=1e-7)


@pytest.mark.slow
def test_homogeneity_subadditivity_and_lipschitz_bound_pointwise_and_sup():
    rng = np.random.default_rng(6)
    x = rng.uniform(-1, 1, (5000, 2))
    dx = rng.normal(size=(5000, 2)) * 0.2

    def phi2(z):
        return np.stack([np.sin(z[..., 1]), 0.5 * np.tanh(z[..., 0])], axis=-1)

    for p in (1.0, 2.0, math.inf, 3.0):
        m1 = fa_measure(mc_field, x, dx, p)
        # prop:homogeneity, pointwise: m_p(c phi) = c m_p(phi)
        np.testing.assert_allclose(fa_measure(lambda z: 2.5 * mc_field(z), x, dx, p), 2.5 * m1,
                                   rtol=1e-12, atol=1e-12)
        # eq:lognorm_subadd pointwise: m(phi1 + phi2) <= m(phi1) + ||dphi2|| / ||dx||
        both = fa_measure(lambda z: mc_field(z) + phi2(z), x, dx, p)
        lip2 = vector_norm(phi2(x + dx) - phi2(x), p) / vector_norm(dx, p)
        assert np.all(both <= m1 + lip2 + 1e-12)
        # eq:lognorm_bounds pointwise: m(phi) <= ||dphi|| / ||dx||
        lip1 = vector_norm(mc_field(x + dx) - mc_field(x), p) / vector_norm(dx, p)
        assert np.all(m1 <= lip1 + 1e-12)
    box = Box(-np.ones(2), np.ones(2))
    mu1 = fa_measure_sup(mc_field, box, 0.3, samples=6000, local=6).value
    mu_sum = fa_measure_sup(lambda z: mc_field(z) + phi2(z), box, 0.3, samples=6000,
                            local=6).value
    l2 = lipschitz_estimate(phi2, box, 0.3, samples=6000, local=6).value
    l1 = lipschitz_estimate(mc_field, box, 0.3, samples=6000, local=6).value
    assert mu_sum <= mu1 + l2 + 1e-9
    assert mu1 <= l1 + 1e-9
    assert fa_measure_sup(lambda z: 3.0 * mc_field(z), box, 0.3, samples=6000,
                          local=6).value == pytest.approx(3 * mu1, rel=1e-6)
    # the finite-amplitude measure exceeds the Jacobian one here (prop:finite_amplitude_dev.)
    assert l2 == pytest.approx(1.0, rel=1e-3)  # |d sin / dz| <= 1, attained at z1 = 0


def test_gradient_hessian_and_constants():
    rng = np.random.default_rng(7)
    dx = rng.normal(size=(50, 3))
    r = np.linalg.norm(dx, axis=1)
    np.testing.assert_allclose(log_norm_grad(dx, 2), dx / r[:, None] ** 2)
    H = log_norm_hessian(dx, 2)
    ref = np.eye(3) / r[:, None, None] ** 2 - 2 * dx[:, :, None] * dx[:, None, :] / r[:, None,
                                                                                       None] ** 4
    np.testing.assert_allclose(H, ref, atol=1e-12)
    # eigenvalues +-1/r^2: C_2 = K_2 = 1
    ev = np.linalg.eigvalsh(H) * r[:, None] ** 2
    np.testing.assert_allclose(np.sort(np.abs(ev), axis=1), 1.0, atol=1e-12)
    assert norm_constants(2) == (1.0, 1.0)
    # the gradient and Hessian are those of ln||dx||_p, by finite differences
    for p in (2.0, 3.0, 4.5):
        f = lambda z, p=p: np.log(vector_norm(z, p))[..., None] * np.ones(3)  # noqa: E731
        J = jacobian(f, dx[:5])[:, 0, :]
        np.testing.assert_allclose(log_norm_grad(dx[:5], p), J, rtol=1e-6, atol=1e-8)
        gJ = jacobian(lambda z, p=p: log_norm_grad(z, p), dx[:5])
        np.testing.assert_allclose(log_norm_hessian(dx[:5], p), gJ, rtol=1e-5, atol=1e-7)
    # C_p = p - 1 bounds v^T H v ||dx||_p^2 / ||v||_p^2 and is attained at (1,1), (1,-1)
    for p in (3.0, 4.0):
        c, k = norm_constants(p)
        v = rng.normal(size=(2000, 3))
        x = rng.normal(size=(2000, 3))
        q = np.einsum("ni,nij,nj->n", v, log_norm_hessian(x, p), v)
        q *= vector_norm(x, p) ** 2 / vector_norm(v, p) ** 2
        assert q.max() <= c + 1e-9
        tight = np.einsum("i,ij,j->", [1, -1.0], log_norm_hessian(np.array([1.0, 1.0]), p),
                          [1, -1.0]) * vector_norm(np.array([1.0, 1]), p) ** 2 / vector_norm(
            np.array([1.0, -1]), p) ** 2
        assert tight == pytest.approx(c)
        # K_p = 1: ||g||_q = 1/||x||_p exactly
        qd = p / (p - 1)
        np.testing.assert_allclose(vector_norm(log_norm_grad(x, p), qd) * vector_norm(x, p), 1)
    assert norm_constants(1.5)[0] == math.inf and norm_constants(math.inf)[0] == math.inf


def test_transient_parameters_risk_and_chernoff():
    a, b = transient_parameters(-1.0, [0.3, 0.4], p=2)
    assert a == pytest.approx(-1.0 + 0.5 * 0.25) and b == pytest.approx(0.25)
    a3, b3 = transient_parameters(-1.0, [0.3, 0.4], p=3)
    assert a3 == pytest.approx(-1.0 + 0.5 * 2 * 0.25) and b3 == pytest.approx(0.25)
    assert transient_parameters(-1.0, [], p=1) == (-1.0, 0.0)
    assert transient_parameters(-1.0, [0.1], p=1)[0] == math.inf
    assert risk_index(-0.5, 0.25) == pytest.approx(1.0)
    assert risk_index(0.5, 0.25) == pytest.approx(1.0)  # blind to the sign
    assert chernoff_bound(-0.5, 0.25, 2.0) == pytest.approx(math.exp(-1.0))
    assert chernoff_bound(0.5, 0.25, 2.0) == 1.0  # alpha > 0: no bound
    assert chernoff_bound(-0.5, 0.0, 2.0) == 0.0
    np.testing.assert_allclose(chernoff_bound([-1, 0, 1], [1, 1, 1], 1.0),
                               [math.exp(-0.5), 1.0, 1.0])
    with pytest.raises(MeasureError):
        risk_index(1.0, -1.0)


def test_rank_designs_puts_growth_last_whatever_j_risk():
    rows = rank_designs({"fast-growing": (0.9, 0.01),  # huge J_risk, but alpha > 0
                         "slow-growing": (0.01, 0.5),
                         "contracting": (-0.5, 0.1),
                         "noisy-contracting": (-0.5, 2.0)}, horizon=5.0)
    assert [r.name for r in rows] == ["contracting", "noisy-contracting", "slow-growing",
                                      "fast-growing"]
    assert rows[-1].j_risk > rows[0].j_risk  # the trap of theory.md s.3
    assert "fast-growing" in format_design_table(rows)


def test_projection_properties_and_singular_refused():
    rng = np.random.default_rng(8)
    H = rng.normal(size=(2, 5))
    Pi = projection(H)
    np.testing.assert_allclose(Pi @ Pi, Pi, atol=1e-12)
    np.testing.assert_allclose(Pi @ H.T, 0.0, atol=1e-12)
    np.testing.assert_allclose(H @ injection(H), np.eye(2), atol=1e-12)
    np.testing.assert_allclose(Pi, Pi.T, atol=1e-12)
    Hs = np.vstack([H[0], 2 * H[0]])
    with pytest.raises(ProjectionError, match="singular"):
        projection(Hs)
    with pytest.raises(ProjectionError, match="singular"):
        injection(rng.normal(size=(6, 5)))


def test_projected_parameters_linear_observation():
    """Constant H: C constant, so beta_proj = 0; alpha_proj = mu(Pi A) for f = A x."""
    A = np.array([[-1.0, 3.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -0.5]])
    H = np.array([[1.0, 0.0, 0.0]])
    model = ProjectedModel(f=lambda x: x @ A.T, h=lambda x: x[..., :1], ybar=np.zeros(1),
                           h_jac=lambda x: np.broadcast_to(H, x.shape[:-1] + H.shape))
    a, b, j = projected_parameters(model, BOX3, 0.5, samples=2000, local=2)
    Pi = projection(H)
    assert a == pytest.approx(float(matrix_measure(Pi @ A)), rel=1e-6)
    assert b == pytest.approx(0.0, abs=1e-9) and j == math.inf
    # a nonlinear observation: the injection columns vary, so beta_proj > 0
    model2 = ProjectedModel(f=lambda x: x @ A.T,
                            h=lambda x: (x[..., :1] + 0.5 * x[..., 1:2] ** 2),
                            ybar=np.zeros(1))
    a2, b2, j2 = projected_parameters(model2, BOX3, 0.5, samples=1000, local=1)
    assert b2 > 0 and j2 == pytest.approx(a2**2 / b2)


def test_model_parameters_p2_formula():
    box = Box(-np.ones(2), np.ones(2))
    out = model_parameters(mc_field, [lambda z: 0.2 * z, lambda z: 0.1 * np.sin(z)], box, 0.2,
                           samples=3000, local=3)
    ls = out["lipschitz_b"]
    assert ls[0] == pytest.approx(0.2, rel=1e-9) and ls[1] == pytest.approx(0.1, rel=1e-3)
    assert out["alpha"] == pytest.approx(out["mu_f"] + 0.5 * (ls[0] ** 2 + ls[1] ** 2))
    assert out["beta"] == pytest.approx(ls[0] ** 2 + ls[1] ** 2)


@pytest.mark.parametrize("call, match", [
    (lambda: matrix_measure(np.ones((2, 3))), "square"),
    (lambda: matrix_measure(np.eye(2), p=0.5), "p must be >= 1"),
    (lambda: fa_measure(mc_field, np.zeros(2), np.zeros(2)), "non-zero"),
    (lambda: fa_measure(mc_field, [np.nan, 0], [1.0, 0]), "NaN"),
    (lambda: fa_measure(mc_field, np.zeros(3), np.ones(2)), "broadcast"),
    (lambda: fa_measure(lambda z: z[..., :1], np.zeros(2), np.ones(2)), "same shape"),
    (lambda: fa_measure_sup(mc_field, Box(np.ones(2), np.zeros(2)), 0.1), "lo <= hi"),
    (lambda: fa_measure_sup(mc_field, Box(-np.ones(2), np.ones(2)), 0.0), "amplitude"),
    (lambda: log_norm_hessian(np.array([1.0, 0.0]), 1.5), "unbounded"),
])
def test_bad_input_is_a_clear_error(call, match):
    with pytest.raises(MeasureError, match=match):
        call()
