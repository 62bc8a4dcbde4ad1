"""What a command's start costs: which libraries `import casbvp` and an IVP load, and the Jacobian
layout worked out without scipy."""

import json
import subprocess
import sys

import numpy as np
import pytest

# Each costs 0.1 to 0.5 s of a start (scipy.sparse alone about 0.2 s): imported where they are used.
HEAVY = ("scipy", "pandas", "matplotlib", "pyarrow", "tqdm", "distributed")


def _loaded_after(code: str) -> list[str]:
    """The heavy top-level packages loaded in a fresh interpreter after running ``code``."""
    script = (f"import json, sys\n{code}\n"
              f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return json.loads(result.stdout.splitlines()[-1])


def test_import_casbvp_loads_no_heavy_library():
    assert _loaded_after("import casbvp, casbvp.cli") == []


def test_an_initial_value_problem_loads_no_scipy():
    # A transcription that forms no Jacobian needs no sparse matrix, and its layout comes from numpy.
    code = ("import casbvp\n"
            "model = casbvp.Model(['x', 'v'], {'x': 'v', 'v': '-x - 0.1*v'})\n"
            "assert casbvp.simulate(model, [1.0, 0.0], (0.0, 5.0), segments=5, step=0.01).success")
    assert _loaded_after(code) == []


@pytest.mark.parametrize("shape", [(4, 82, 0, 4), (2, 1, 1, 3), (3, 7, 2, 5), (1, 1, 0, 1), (6, 20, 1, 7)])
def test_jacobian_layout_is_scipy_canonical_csc(shape):
    from scipy.sparse import csc_matrix

    from casbvp.solvers.shooting import jacobian_layout

    n, M, q, r = shape
    rows, cols, minus_ones, order, indices, indptr = jacobian_layout(*shape)
    size = n * (M + 1) + q
    index = csc_matrix((np.arange(1, rows.size + 1), (rows, cols)), shape=(size, size))
    assert index.nnz == rows.size  # no entry twice
    np.testing.assert_array_equal(order, index.data - 1)
    np.testing.assert_array_equal(indices, index.indices)
    np.testing.assert_array_equal(indptr, index.indptr)
    assert indices.dtype == index.indices.dtype and indptr.dtype == index.indptr.dtype
    assert minus_ones.shape == (n * M,)


def test_the_command_line_solve_of_a_small_problem_loads_no_scipy():
    # Dense linear algebra below casbvp._linear.CLI_DENSE_UP_TO unknowns: SciPy's sparse LU alone
    # costs 0.3 s to load, more than the few dense factorizations of one solve.
    code = ("import contextlib, io\n"
            "from casbvp.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    assert main(['solve', 'table4-set1-fdv', '--json', '--no-jit']) == 0")
    assert _loaded_after(code) == []


@pytest.mark.parametrize("problem", ["table4-set1-fdv", "table4-set2-fv", "thesis/table10-set1-comb1-a"])
def test_dense_and_sparse_linear_algebra_give_the_same_solve(problem):
    """The same verdict, discretization, solution and estimates whether the shooting system is
    solved densely (the command line, small systems) or by SuperLU: they differ by rounding only."""
    import casbvp
    from casbvp._linear import dense_below

    bvp = casbvp.load(problem)
    sparse = casbvp.solve(bvp, throw=False)
    with dense_below(10_000):
        dense = casbvp.solve(bvp, throw=False)
    assert sparse.success and dense.status is sparse.status
    assert len(dense.t_nodes) == len(sparse.t_nodes)
    scale = np.abs(sparse.y_nodes).max(axis=1, keepdims=True)
    difference = np.max(np.abs(dense.y_nodes - sparse.y_nodes) / scale)
    if dense.stats["step"] == sparse.stats["step"]:
        # Both solve the same discrete equations to tol; their nodes agree to the conditioning
        # times the residual, far below the accuracy.
        assert difference <= 1e-10
    else:
        # A refined step is the ceiling of the steps per segment that the estimate asks for, made
        # even: an estimate a per mille apart can land on either side of a whole number (34.03 on
        # table4-set2-fv), giving the next even count.  Both are then solutions to the accuracy.
        assert abs(dense.stats["steps_per_segment"] - sparse.stats["steps_per_segment"]) == 2
        assert difference <= 2 * sparse.stats["accuracy"]
    # The estimate is a correction of about 1e-9 computed through rounding of about conditioning x
    # machine precision (1e-12 here): a per mille apart.
    assert dense.error_estimate == pytest.approx(sparse.error_estimate, rel=1e-2)
    # Hager's estimate takes the same path through the same numbers up to rounding.
    assert dense.conditioning == pytest.approx(sparse.conditioning, rel=1e-6)


# Slow (about 30 s).  By default the dense path through the fallback runs in tests/test_cli.py,
# whose `casbvp solve` commands solve small systems densely.
@pytest.mark.slow
def test_dense_linear_algebra_finds_a_fallback_solution_within_the_accuracy():
    """Through the fallback (whose continuation stays sparse) the discrete choices along the way
    may differ by rounding, but both answers are within the accuracy of the ODE's solution, so
    within twice of each other."""
    import casbvp
    from casbvp._linear import dense_below

    bvp = casbvp.load("table10-set1-comb3-d")
    sparse = casbvp.solve(bvp, throw=False)
    with dense_below(10_000):
        dense = casbvp.solve(bvp, throw=False)
    assert sparse.success and dense.success
    t = np.linspace(bvp.a, bvp.b, 2001)
    reference = sparse(t)
    scale = np.abs(reference).max(axis=1, keepdims=True)
    assert np.max(np.abs(dense(t) - reference) / scale) <= 2 * 1e-8
