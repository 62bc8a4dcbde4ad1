"""Large chains are built, and built right (issue 15, item 6).

Building a 1000-mass chain, its named-value conditions and its BVP took minutes (a rank decision per
row of the conditions, a quadratic check of the model's symbols); the speed is measured by
benchmarks/bench_build.py. These tests check that what is built at that size is correct.
"""

import numpy as np
import pytest

import casbvp
from casbvp.bc import dependent_rows

N = 1000
KEYS = ("m", "k", "k3", "c", "c3", "alpha", "beta", "gamma")


def _chain_rhs(y, m, k, k3, c, c3, alpha, beta, gamma, u):
    """The chain's equations of motion written out directly in numpy (module docstring of
    casbvp/models/chain.py): element i joins mass i-1 (the ground for i = 1) to mass i."""
    x, v = y[0::2], y[1::2]
    dx = x - np.concatenate([[0.0], x[:-1]])
    dv = v - np.concatenate([[0.0], v[:-1]])
    e = k * dx + k3 * dx**3 + c * dv + c3 * dv * dx**2
    f = alpha * x + beta * v + gamma * x**2 * v
    acceleration = (f + u - e + np.concatenate([e[1:], [0.0]])) / m
    out = np.empty_like(y)
    out[0::2], out[1::2] = v, acceleration
    return out


@pytest.fixture(scope="module")
def large():
    rng = np.random.default_rng(15)
    values = {"m": rng.uniform(0.5, 2.0, N)}
    for key in KEYS[1:]:
        values[key] = rng.normal(size=N)
    actuated = [1, 17, 500, N]
    model = casbvp.chain(**{key: value.tolist() for key, value in values.items()}, inputs=actuated)
    return model, values, actuated, rng


def test_a_large_chain_has_its_states_parameters_and_equations(large):
    model, values, actuated, rng = large
    assert model.n_states == 2 * N
    assert model.states[:2] == ("x1", "v1") and model.states[-2:] == (f"x{N}", f"v{N}")
    assert model.param_names == tuple(f"{key}[{i}]" for key in KEYS for i in range(1, N + 1))
    assert model.inputs == tuple(f"u{i}" for i in actuated)
    assert model.state_index(f"v{N}") == 2 * N - 1 and model.state_index(f"y{2 * N}") == 2 * N - 1
    # The rhs at a random state, with parameters other than the defaults, against the direct formula.
    p = rng.normal(size=8 * N)
    p[:N] = rng.uniform(0.5, 2.0, N)  # in the order of KEYS: the masses first
    y = rng.normal(scale=0.5, size=2 * N)
    u_values = rng.normal(size=len(actuated))
    u = np.zeros(N)
    u[np.array(actuated) - 1] = u_values
    got = np.array(model.rhs_function(0.0, y, p, u_values)).ravel()
    expected = _chain_rhs(y, *p.reshape(8, N), u)
    # A few products and sums of O(1) numbers per entry: agreement to rounding of that size.
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    # The defaults are the values given.
    got = np.array(model.rhs_function(0.0, y, model.param_values(), u_values)).ravel()
    np.testing.assert_allclose(got, _chain_rhs(y, *(values[key] for key in KEYS), u),
                               rtol=1e-12, atol=1e-12)


def test_a_large_chain_has_the_banded_jacobian_of_a_chain(large):
    model, *_ = large
    import casadi as ca

    pattern = ca.jacobian(model.f, model.y).sparsity()
    rows, cols = (np.array(index) for index in pattern.get_triplet())
    # Mass i couples to itself and its neighbours only: no entry more than 3 off the diagonal.
    assert np.max(np.abs(rows - cols)) == 3
    assert {(0, 1), (1, 0), (1, 1), (1, 2), (1, 3)} <= set(zip(rows.tolist(), cols.tolist()))


def test_large_named_conditions_and_their_bvp(large):
    model, *_ = large
    at_a = {f"x{i}": 0.001 * i for i in range(1, N + 1)}
    at_b = {f"v{i}": -0.002 * i for i in range(1, N + 1)}
    bc = casbvp.LinearBC.from_values(model, at_a, at_b)
    bvp = casbvp.BVP(model, (0.0, 2.0), bc)
    ya, yb = np.arange(2 * N, dtype=float), -np.arange(2 * N, dtype=float) ** 2
    g = np.array(bvp._bc_function(ya, yb, bvp.param_vector)).ravel()
    expected = np.concatenate([ya[0::2] - [at_a[f"x{i}"] for i in range(1, N + 1)],
                               yb[1::2] - [at_b[f"v{i}"] for i in range(1, N + 1)]])
    np.testing.assert_allclose(g, expected, rtol=1e-15, atol=0)
    assert np.array_equal(bc.rows_at_a(), np.arange(N))
    start = bc.state_at_a(np.ones(2 * N))
    assert np.array_equal(start[0::2], [at_a[f"x{i}"] for i in range(1, N + 1)]) and np.all(start[1::2] == 1.0)


def test_large_dependent_conditions_are_refused_with_the_row(large):
    model, *_ = large
    n = 2 * N
    A, B = np.zeros((n, n)), np.zeros((n, n))
    A[np.arange(N), np.arange(0, n, 2)] = 1.0          # every position at a
    B[np.arange(N, n), np.arange(1, n, 2)] = 1.0       # every velocity at b
    B[N + 499, :] = 0.0                                # ... but row 1500 is x3(a) - 2 x700(a) + x1000(a)
    A[N + 499, [4, 1398, 1998]] = [1.0, -2.0, 1.0]
    with pytest.raises(casbvp.InputError, match=rf"row\(s\) {N + 500} of \[A B\] depend on the rows before them "
                                                rf"\(rank {n - 1}, expected {n}\)"):
        casbvp.LinearBC(A, B, np.zeros(n))
    # The same row a little away from that combination is independent: its distance 1e-4 to the span
    # of the rows before it is 500 times the tolerance (1e-10 times the 2000 columns of A).
    A[N + 499, 5] = 1e-4
    assert casbvp.LinearBC(A, B, np.zeros(n)).n_rows == n
    # Named values naming a state twice across the ends are fine: x1(a) and x1(b) are different unknowns.
    names = {f"x{i}": 0.0 for i in range(1, N + 1)}
    bc = casbvp.LinearBC.from_values(model, names, {**{f"v{i}": 0.0 for i in range(2, N + 1)}, "x1": 0.0})
    assert bc.n_rows == n


def test_dependent_rows_agrees_with_a_rank_decision_per_row():
    """The grouped Gram-Schmidt check against the definition (the rank of the rows so far, by SVD,
    with the same tolerance) on random sparse matrices with planted dependencies."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        r, n = rng.integers(1, 9, size=2)
        matrix = rng.normal(size=(r, n)) * (rng.random((r, n)) < rng.uniform(0.2, 1.0))
        if r > 2:
            i = rng.integers(1, r)
            matrix[i] = rng.normal(size=i) @ matrix[:i]
        if rng.random() < 0.2:
            matrix[rng.integers(r)] = 0.0
        tol = 1e-10 * max(1.0, np.max(np.abs(matrix))) * max(matrix.shape)
        expected, kept = [], []
        for i, row in enumerate(matrix):
            if np.linalg.matrix_rank(np.array(kept + [row]), tol=tol) <= len(kept):
                expected.append(i)
            else:
                kept.append(row)
        assert dependent_rows(matrix) == expected


# --- writing the results of many segments (issue 15, item 7) ------------------------------------------

@pytest.fixture(scope="module", params=[40, 3000], ids=["40-segments", "3000-segments"])
def saved(request, tmp_path_factory):
    """A solution of a bundled linear problem on few and on many segments (beyond 2000 the saved
    trajectory is the nodes alone), saved."""
    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), segments=request.param, fallback=None,
                       estimate_error=False)
    assert sol.discretely_solved
    out = tmp_path_factory.mktemp("saved")
    sol.save(out)
    return sol, out


def test_a_saved_trajectory_has_the_nodes_exactly(saved):
    import pandas as pd

    sol, out = saved
    # Read back as written: the writer's shortest round-trip text and a round-trip parser give the
    # stored doubles back, so the node times and node states are compared as the same numbers.
    frame = pd.read_csv(out / "trajectory.csv", float_precision="round_trip")
    assert list(frame.columns) == ["t", *sol.states]
    t = frame["t"].to_numpy()
    assert np.all(np.diff(t) > 0) and t.size >= 2001
    at_nodes = np.isin(t, sol.t_nodes)
    assert at_nodes.sum() == len(sol.t_nodes)
    np.testing.assert_array_equal(frame.loc[at_nodes, list(sol.states)].to_numpy().T, sol.y_nodes)
    if (~at_nodes).any():
        # Between the nodes: the solution re-integrated from the preceding node, as sol(t) gives it.
        inside = frame.loc[~at_nodes]
        np.testing.assert_allclose(inside[list(sol.states)].to_numpy().T, sol(inside["t"].to_numpy()),
                                   rtol=1e-13, atol=1e-15)


def test_figures_of_many_segments_are_written_from_the_thinned_trajectory(saved):
    from casbvp.plotting import plot_times

    sol, out = saved
    for name in ("xt.png", "phase.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 20_000
    t, y = plot_times(sol)
    full_t, full_y = sol._trajectory()
    if full_t.size > 4001 or len(sol.t_nodes) - 1 > 2000:  # thinned: saved points, with their values
        index = np.searchsorted(full_t, t)
        np.testing.assert_array_equal(full_t[index], t)
        np.testing.assert_array_equal(full_y[:, index], y)
        assert 2001 <= t.size <= full_t.size and t[0] == full_t[0] and t[-1] == full_t[-1]


def test_a_trajectory_of_its_own_is_saved_as_it_evaluates(tmp_path):
    """scipy's solution is its collocation interpolant, not a re-integration from the nodes: every
    saved row, the nodes' too, is that interpolant's value."""
    import pandas as pd

    sol = casbvp.solve(casbvp.load("table4-set1-fdv"), method="scipy", fallback=None, estimate_error=False,
                       throw=False)
    sol.save(tmp_path)
    frame = pd.read_csv(tmp_path / "trajectory.csv", float_precision="round_trip")
    np.testing.assert_array_equal(frame[list(sol.states)].to_numpy().T, sol(frame["t"].to_numpy()))
