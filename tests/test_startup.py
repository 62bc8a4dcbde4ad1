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
