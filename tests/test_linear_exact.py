"""Linear chains against their exact (matrix-exponential) solutions; observed order of RK4."""

import numpy as np
import pytest

import casbvp
from reference import exact_linear


def random_linear_problem(seed: int):
    """A random linear chain (N = 1..5, horizon 1-20 s) and a random rank-n condition pattern."""
    rng = np.random.default_rng(seed)
    n_dof = int(rng.integers(1, 6))
    n = 2 * n_dof
    model = casbvp.chain(rng.uniform(1, 100, n_dof), rng.uniform(10, 1000, n_dof), c=rng.uniform(0, 5, n_dof),
                         alpha=rng.uniform(0, 0.5, n_dof), beta=rng.uniform(0, 0.5, n_dof))
    horizon = float(rng.uniform(1, 20))
    # Each state is fixed at a, at b, or appears in a random mixed row; the whole is rank n.
    kind = rng.integers(0, 3, n)
    A = np.zeros((n, n))
    B = np.zeros((n, n))
    for j in range(n):
        if kind[j] == 0:
            A[j, j] = 1.0
        elif kind[j] == 1:
            B[j, j] = 1.0
        else:
            A[j] = rng.normal(size=n) * (rng.random(n) < 0.4)
            B[j] = rng.normal(size=n) * (rng.random(n) < 0.4)
            B[j, j] += 1.0
    C = rng.normal(scale=0.1, size=n)
    return model, horizon, A, B, C


def condensed_conditioning(model, A, B, horizon):
    import scipy.linalg

    J = model.jacobian(0.0, np.zeros(model.n_states), model.param_values())
    return np.linalg.cond(A + B @ scipy.linalg.expm(J * horizon))


def kept_problems(count: int):
    kept, seed = [], 0
    while len(kept) < count:
        model, horizon, A, B, C = random_linear_problem(seed)
        seed += 1
        try:
            bc = casbvp.LinearBC(A, B, C)
        except casbvp.InputError:
            continue  # a rank-deficient draw
        if condensed_conditioning(model, A, B, horizon) < 1e4:
            kept.append((seed - 1, model, horizon, bc))
    return kept


PROBLEMS = kept_problems(12)


@pytest.mark.parametrize("seed, model, horizon, bc", PROBLEMS, ids=[f"seed{p[0]}-N{p[1].n_states // 2}" for p in PROBLEMS])
def test_cvodes_nodes_equal_the_matrix_exponential(seed, model, horizon, bc):
    bvp = casbvp.BVP(model, (0.0, horizon), bc)
    # CVODES at the fixed 1e-12 reaches a few 1e-9 over these horizons: asked for 1e-6.
    sol = casbvp.solve(bvp, integrator="cvodes", rtol=1e-12, atol=1e-12, accuracy=1e-6)
    exact = exact_linear(model, model.param_values(), bc.A, bc.B, bc.C, 0.0, horizon)(sol.t_nodes)
    assert sol.success and sol.max_residual <= 1e-9
    # CVODES at rtol = atol = 1e-12 misses the exact flow over a segment by ~1e-10 (measured here
    # on the exact nodes); the shooting system amplifies such defects by at most `conditioning`.
    # That product bounds the node error, and casbvp's estimate must honour it.
    flow_error = np.max(np.abs(sol._flow.propagate(exact[:, :-1], sol._q) - exact[:, 1:]) / (1 + np.abs(exact[:, 1:])))
    scaled_error = np.max(np.abs(sol.y_nodes - exact) / (1 + np.abs(exact)))
    assert flow_error < 1e-9
    assert scaled_error <= 2 * sol.conditioning * flow_error + 1e-13
    # And relative to each state's largest value, as the project's error measure does.
    relative = np.max(np.abs(sol.y_nodes - exact) / np.abs(exact).max(axis=1, keepdims=True))
    assert relative < 2e-8


def test_rk4_converges_with_order_four():
    model = casbvp.chain([10.0, 10.0], [100.0, 100.0], c=[0.5, 0.2], alpha=[0.3, 0.3], beta=[0.3, 0.3])
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6, "v2": -0.8})
    bvp = casbvp.BVP(model, (0.0, 20.0), bc)
    exact = exact_linear(model, model.param_values(), bc.A, bc.B, bc.C, 0.0, 20.0)
    errors = []
    for step in (0.04, 0.02, 0.01):
        # A fixed step is kept as given; the discrete solution is what is studied here.
        sol = casbvp.solve(bvp, segments=20, step=step, throw=False)
        assert sol.discretely_solved and sol.stats["accuracy_limit"].startswith("`step` fixed")
        errors.append(np.max(np.abs(sol.y_nodes - exact(sol.t_nodes))))
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    # Global error of a 4th-order method scales as h^4: halving h divides it by 16.
    assert all(13.0 < r < 19.0 for r in ratios), ratios


def test_dense_output_is_reintegrated_not_interpolated():
    model = casbvp.chain([10.0, 10.0], [100.0, 100.0], alpha=[0.3, 0.3], beta=[0.3, 0.3])
    bc = casbvp.LinearBC.from_values(model, {"x1": 0.01, "x2": 0.02}, {"v1": -0.6113, "v2": -0.8557})
    bvp = casbvp.BVP(model, (0.0, 100.0), bc)
    sol = casbvp.solve(bvp, integrator="cvodes", rtol=1e-12, atol=1e-12, segments=50, accuracy=1e-7)
    exact = exact_linear(model, model.param_values(), bc.A, bc.B, bc.C, 0.0, 100.0)
    t = np.linspace(0.0, 100.0, 2001)
    scale = np.abs(exact(t)).max(axis=1, keepdims=True)
    # Between nodes 2 s apart (about 1.6 periods) an interpolant would be off by O(1).
    assert np.max(np.abs(sol(t) - exact(t)) / scale) < 1e-7  # CVODES-level accuracy over 100 s
    np.testing.assert_allclose(sol(sol.t_nodes), sol.y_nodes, rtol=0, atol=1e-9)


@pytest.mark.parametrize("options, order", [
    (dict(step=0.02), 4), (dict(step=0.01), 4), (dict(integrator="collocation", step=0.05), 6),
    (dict(integrator="rk8", step=0.1), 8),
])
def test_discretization_error_estimate_matches_the_true_error(options, order):
    # The correction with a flow of half the step captures the fraction 1 - 2^-p of the true error
    # for a method of order p (15/16 for RK4, 63/64 for 3-stage Gauss-Legendre); the one with twice
    # the step confirms the order, and the estimate is then corrected to the error itself.
    bvp = casbvp.load("table4-set1-fdv")
    bc = bvp.bc
    sol = casbvp.solve(bvp, segments=50, throw=False, **options)
    exact = exact_linear(bvp.model, bvp.param_vector, bc.A, bc.B, bc.C, 0.0, 100.0)(sol.t_nodes)
    true = np.max(np.abs(sol.y_nodes - exact).max(axis=1) / np.abs(sol.y_nodes).max(axis=1))
    assert sol.stats["error_trusted"] and sol.stats["observed_order"] == pytest.approx(order, abs=0.5)
    assert sol.error_estimate == pytest.approx(true, rel=0.02)
    # Every one of these fixed steps is too coarse for the default accuracy 1e-8: kept, and said so.
    assert true > 1e-8 and sol.status is casbvp.Status.ACCURACY_NOT_REACHED
    assert sol.summary()["error_estimate"] == sol.error_estimate


def test_cvodes_error_estimate_is_of_the_right_size():
    bvp = casbvp.load("table4-set1-fdv")
    bc = bvp.bc
    sol = casbvp.solve(bvp, segments=50, integrator="cvodes", rtol=1e-8, atol=1e-8, throw=False)
    assert sol.discretely_solved
    exact = exact_linear(bvp.model, bvp.param_vector, bc.A, bc.B, bc.C, 0.0, 100.0)(sol.t_nodes)
    true = np.max(np.abs(sol.y_nodes - exact).max(axis=1) / np.abs(sol.y_nodes).max(axis=1))
    # Tolerances / 100 give a reference ~100x closer; the estimate is then within 10% of the truth.
    assert sol.error_estimate == pytest.approx(true, rel=0.1)


def test_rk8_converges_at_order_8_and_compiles_to_the_same_numbers():
    # Halving the step of the eighth-order formula divides the error by about 2^8, against the
    # matrix exponential of a linear BVP over 100 s.
    bvp = casbvp.load("table4-set1-fdv")
    bc = bvp.bc
    exact = exact_linear(bvp.model, bvp.param_vector, bc.A, bc.B, bc.C, 0.0, 100.0)
    errors = []
    for step in (0.2, 0.1):
        sol = casbvp.solve(bvp, segments=50, integrator="rk8", step=step, fallback=None, throw=False)
        assert sol.discretely_solved
        errors.append(np.max(np.abs(sol.y_nodes - exact(sol.t_nodes)).max(axis=1) / np.abs(sol.y_nodes).max(axis=1)))
    assert 7.0 < np.log2(errors[0] / errors[1]) < 8.8, errors
    compiled = casbvp.solve(bvp, segments=50, integrator="rk8", step=0.1, fallback=None, jit=True, throw=False)
    np.testing.assert_allclose(compiled.y_nodes, sol.y_nodes, rtol=0, atol=1e-12)
    assert compiled.stats["integrator"] == "rk8"


def test_finite_time_growth_is_the_largest_singular_value_of_the_product():
    from casbvp.stability import finite_time_growth

    rng = np.random.default_rng(7)
    for M in (1, 5, 12, 13):  # odd counts: the pairwise products must keep the order S_{M-1} ... S_0
        blocks = rng.normal(size=(4, 4, M))
        product = np.eye(4)
        for i in range(M):
            product = blocks[:, :, i] @ product
        assert finite_time_growth(blocks) == pytest.approx(np.log10(np.linalg.norm(product, 2)), abs=1e-12)
    # Beyond double precision: diag(1e100, 1e-100) ten times has sigma_max = 1e1000.
    huge = np.repeat(np.diag([1e100, 1e-100])[:, :, None], 10, axis=2)
    assert finite_time_growth(huge) == pytest.approx(1000.0, abs=1e-9)


def test_solution_growth_matches_the_matrix_exponential():
    from scipy.linalg import expm

    bvp = casbvp.load("table4-set1-fdv")
    sol = casbvp.solve(bvp, segments=50, step=0.005, fallback=None, accuracy=1e-6)
    A = bvp.model.jacobian(0.0, np.zeros(4), bvp.param_vector)
    assert sol.stats["log10_growth"] == pytest.approx(np.log10(np.linalg.norm(expm(A * 100.0), 2)), abs=1e-6)


def test_rk8_stagewise_sensitivities_of_large_chains_equal_the_dense_ones(monkeypatch):
    # Above DENSE_STEP_JACOBIAN_MAX_STATES the eighth-order step propagates sensitivities stage by
    # stage with the model's sparse Jacobian; they must equal the whole step's dense Jacobian (and
    # finite differences), parameter column included.
    import casbvp.integrators as integrators

    N = 8
    model = casbvp.chain(m=[1.0] * N, k=[100.0] * N, k3=[100.0] * N, c=[0.02] * N, alpha=[0.01] * N,
                         beta=[0.01] * N)
    t = np.linspace(0.0, 2.0, 3)
    q = np.concatenate([model.param_values(), model.input_values()])
    Y0 = np.random.default_rng(0).normal(size=(2 * N, 2)) * 0.1
    column = (model.param_names.index("k[1]"),)
    stagewise = integrators.RK8Flow(model, t, 40, sens_index=column)
    end_s, S_s = stagewise.sensitivities(Y0, q)
    monkeypatch.setattr(integrators, "DENSE_STEP_JACOBIAN_MAX_STATES", 100)
    end_d, S_d = integrators.RK8Flow(model, t, 40, sens_index=column).sensitivities(Y0, q)
    np.testing.assert_allclose(end_s, end_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(S_s, S_d, rtol=0, atol=1e-12)
    eps = 1e-6
    plus, minus = Y0.copy(), Y0.copy()
    plus[0, 0] += eps
    minus[0, 0] -= eps
    numeric = (stagewise.propagate(plus, q)[:, 0] - stagewise.propagate(minus, q)[:, 0]) / (2 * eps)
    np.testing.assert_allclose(S_s[:, 0, 0], numeric, rtol=0, atol=1e-7)


def test_one_cvodes_run_through_many_times_is_the_exact_solution():
    """CvodesFlow.through (reproduce's long-time samples): y'' = -y from (1, 0) is cos t; at
    rtol 1e-10 over 10 s the global error stays near 1e-9."""
    from casbvp.integrators import CvodesFlow

    model = casbvp.Model(["y", "v"], {"y": "v", "v": "-y"})
    flow = CvodesFlow(model, np.linspace(0.0, 10.0, 3), rtol=1e-10, atol=1e-12)
    t = np.linspace(0.5, 10.0, 40)
    Y = flow.through([1.0, 0.0], 0.0, t, np.zeros(0))
    assert Y.shape == (2, 40)
    assert np.max(np.abs(Y[0] - np.cos(t))) <= 1e-8 and np.max(np.abs(Y[1] + np.sin(t))) <= 1e-8
