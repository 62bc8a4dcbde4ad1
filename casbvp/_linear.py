"""How the shooting system's linear equations are solved: SciPy's sparse LU (SuperLU), or dense
numpy for a small system inside :func:`dense_below`.

SuperLU is the faster by far once loaded (a 332-unknown shooting Jacobian: 0.2-0.5 ms against
7-13 ms for numpy's dense inverse), but loading scipy.sparse.linalg costs 0.3 s: its vendored
array-API layer walks numpy's namespace, which imports numpy.f2py, numpy.testing and more.  A command
that solves one small problem and exits (``casbvp solve``) spends that 0.3 s for a few factorizations,
so it solves below a size densely; the Python API, which solves many, keeps SuperLU.
"""

from __future__ import annotations

import contextlib
import contextvars

import numpy as np

# Unknowns up to which transcriptions built inside `dense_below` are solved densely (none outside).
_DENSE_UP_TO = contextvars.ContextVar("casbvp_dense_up_to", default=0)

# The command line's limit: about six factorizations of a solve with its refinement, each a dense
# inverse (2N³ flops, 7 ms at 332 unknowns on a 2-core machine), stay below the 0.3 s of loading SuperLU.
CLI_DENSE_UP_TO = 400


@contextlib.contextmanager
def dense_below(size: int):
    """Transcriptions built inside this block with at most ``size`` unknowns solve densely."""
    token = _DENSE_UP_TO.set(int(size))
    try:
        yield
    finally:
        _DENSE_UP_TO.reset(token)


def dense_for(size: int) -> bool:
    return size <= _DENSE_UP_TO.get()


class DenseFactors:
    """What SciPy's sparse LU object gives the solvers (``solve(b, trans)``), for a dense matrix: its
    inverse, formed once (a conditioning estimate solves several times with the same matrix).  An
    exactly singular matrix raises RuntimeError here, where SuperLU's factorization raises it."""

    def __init__(self, J: np.ndarray):
        try:
            self._inverse = np.linalg.inv(J)
        except np.linalg.LinAlgError as err:
            raise RuntimeError(f"Factor is exactly singular ({err})") from None
        self.shape = J.shape

    def solve(self, b, trans: str = "N"):
        return (self._inverse.T if trans == "T" else self._inverse) @ np.asarray(b, dtype=float)


def factor(J):
    """LU factors of a shooting Jacobian, dense or sparse; RuntimeError where it is singular."""
    if isinstance(J, np.ndarray):
        return DenseFactors(J)
    from scipy.sparse.linalg import splu

    return splu(J.tocsc())


def all_finite(J) -> bool:
    """Whether every entry of a (dense or sparse) Jacobian is finite."""
    return bool(np.all(np.isfinite(J if isinstance(J, np.ndarray) else J.data)))
