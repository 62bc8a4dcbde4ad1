"""Boundary conditions: linear mixed-time ``A·y(a) + B·y(b) = C`` and nonlinear ``g(ya, yb, p) = 0``."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import InputError
from .models.expr import parse_expression


def _matrix(value, name: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be a matrix of numbers, got {value!r}") from None
    if array.ndim == 1 and name == "C":
        return array
    if array.ndim != 2:
        raise InputError(f"`{name}` must be a 2-D matrix, got {array.ndim} dimension(s)")
    return array


def dependent_rows(matrix: np.ndarray) -> list[int]:
    """0-based indices of rows that are linear combinations of the rows before them.

    A row depends on the rows before it when its distance to their span is at most
    ``1e-10 * max(1, max|matrix|) * max(matrix.shape)``.
    """
    matrix = np.asarray(matrix, dtype=float)
    rows, cols = np.nonzero(matrix)
    return _dependent_rows(rows, cols, matrix[rows, cols], matrix.shape)


def _dependent_rows(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, shape) -> list[int]:
    """:func:`dependent_rows` of the matrix with these nonzeros.

    Rows that share no column cannot combine into one another, so the rows are split into groups
    linked through common columns and each group is checked on its own columns: the named values of
    a chain (one nonzero per row) are thousands of one-row groups, checked in linear time, where a
    rank decision per row of the whole matrix (an SVD each) was quartic in the rows.
    """
    n_rows, n_cols = shape
    if n_rows * n_cols == 0:
        return []
    tol = 1e-10 * max(1.0, float(np.max(np.abs(values))) if values.size else 1.0) * max(shape)
    group = _row_groups(rows, cols, n_rows)
    size = np.bincount(group, minlength=n_rows)[group]
    norm = np.sqrt(np.bincount(rows, values**2, minlength=n_rows))
    # A row alone in its group depends on the rows before it only when it is (nearly) zero.
    dependent = [int(i) for i in np.flatnonzero((size == 1) & (norm <= tol))]
    order = np.argsort(rows, kind="stable")
    start = np.searchsorted(rows[order], np.arange(n_rows + 1))
    members: dict[int, list[int]] = {}
    for i in np.flatnonzero(size > 1):
        members.setdefault(int(group[i]), []).append(int(i))
    for block_rows in members.values():
        entries = np.concatenate([order[start[i]:start[i + 1]] for i in block_rows])
        block_cols, local = np.unique(cols[entries], return_inverse=True)
        block = np.zeros((len(block_rows), block_cols.size))
        block[np.repeat(np.arange(len(block_rows)), [start[i + 1] - start[i] for i in block_rows]), local] = values[entries]
        dependent += [block_rows[i] for i in _dependent_in_order(block, tol)]
    return sorted(dependent)


def _row_groups(rows: np.ndarray, cols: np.ndarray, n_rows: int) -> np.ndarray:
    """For each row, a label shared by the rows it is linked to through common nonzero columns
    (union-find over the nonzeros; the label is the group's first row)."""
    parent = list(range(n_rows))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    first_row: dict[int, int] = {}  # column -> the first row seen in it
    for i, j in zip(rows.tolist(), cols.tolist()):
        a, b = root(i), root(first_row.setdefault(j, i))
        if a != b:
            parent[max(a, b)] = min(a, b)
    return np.array([root(i) for i in range(n_rows)], dtype=int)


def _dependent_in_order(block: np.ndarray, tol: float) -> list[int]:
    """Rows of ``block`` within ``tol`` of the span of the independent rows before them
    (Gram-Schmidt with one re-orthogonalisation; dependent rows never enter the basis, so their
    rounding cannot make a later row look dependent)."""
    basis = np.empty((0, block.shape[1]))
    dependent = []
    for i, row in enumerate(block):
        rest = row - (row @ basis.T) @ basis
        rest = rest - (rest @ basis.T) @ basis
        norm = float(np.linalg.norm(rest))
        if norm <= tol:
            dependent.append(i)
        else:
            basis = np.vstack([basis, rest / norm])
    return dependent


class LinearBC:
    """Mixed-time linear conditions ``A·y(a) + B·y(b) = C``.

    Parameters
    ----------
    A, B : array_like, shape (r, n)
        Coefficients of the states at ``a`` and at ``b``; usually r = n (one more row per unknown
        parameter of the BVP).
    C : array_like, shape (r,)
        Right-hand side.

    Notes
    -----
    The conditions are kept as the nonzeros of ``[A B]``: named values of a chain of 10 000 masses
    are 20 000 nonzeros, where dense ``A`` and ``B`` would take 3.2 GB each. ``A`` and ``B`` are
    made dense when they are read.
    """

    kind = "linear"

    def __init__(self, A, B, C):
        A = _matrix(A, "A")
        B = _matrix(B, "B")
        C = _matrix(C, "C")
        if C.ndim != 1:
            C = C.reshape(-1) if C.ndim == 2 and 1 in C.shape else C
        if C.ndim != 1:
            raise InputError(f"`C` must be a vector, got shape {C.shape}")
        if A.shape != B.shape:
            raise InputError(f"`B` must have the shape of `A` {A.shape}, got {B.shape}")
        if A.shape[0] != C.shape[0]:
            raise InputError(f"`C` must have {A.shape[0]} entries (one per row of `A`), got {C.shape[0]}")
        for name, array in (("A", A), ("B", B), ("C", C)):
            if not np.all(np.isfinite(array)):
                raise InputError(f"`{name}` must be finite, found NaN or Inf")
        rows_a, cols_a = np.nonzero(A)
        rows_b, cols_b = np.nonzero(B)
        self._init(A.shape, np.concatenate([rows_a, rows_b]), np.concatenate([cols_a, A.shape[1] + cols_b]),
                   np.concatenate([A[rows_a, cols_a], B[rows_b, cols_b]]), C)
        for array in (A, B):
            array.setflags(write=False)
        self.__dict__["A"], self.__dict__["B"] = A, B

    def _init(self, shape, rows, cols, values, C) -> None:
        """Keep the conditions given by the nonzeros of ``[A B]`` (``shape`` is A's), refused when
        a row depends on the rows before it."""
        dependent = _dependent_rows(rows, cols, values, (shape[0], 2 * shape[1]))
        if dependent:
            listed = ", ".join(str(i + 1) for i in dependent)
            raise InputError(
                f"conditions are rank-deficient: row(s) {listed} of [A B] depend on the rows before them "
                f"(rank {shape[0] - len(dependent)}, expected {shape[0]})"
            )
        self._shape = tuple(int(d) for d in shape)
        self._nonzeros = (rows.astype(int), cols.astype(int), values.astype(float))
        for array in (*self._nonzeros, C):
            array.setflags(write=False)
        self.C = C

    @classmethod
    def _from_nonzeros(cls, shape, rows, cols, values, C) -> "LinearBC":
        bc = cls.__new__(cls)
        bc._init(shape, np.asarray(rows, dtype=int), np.asarray(cols, dtype=int), np.asarray(values, dtype=float),
                 np.asarray(C, dtype=float))
        return bc

    def _dense(self, end: str) -> np.ndarray:
        """``A`` or ``B`` (``end``) as a read-only dense array, made once."""
        if end not in self.__dict__:
            r, n = self._shape
            rows, cols, values = self._nonzeros
            at = (cols < n) if end == "A" else (cols >= n)
            array = np.zeros((r, n))
            array[rows[at], cols[at] - (0 if end == "A" else n)] = values[at]
            array.setflags(write=False)
            self.__dict__[end] = array
        return self.__dict__[end]

    @property
    def A(self) -> np.ndarray:
        return self._dense("A")

    @property
    def B(self) -> np.ndarray:
        return self._dense("B")

    @property
    def n_rows(self) -> int:
        return self._shape[0]

    def check_states(self, n_states: int) -> None:
        if self._shape[1] != n_states:
            raise InputError(f"`A` must have shape ({self.n_rows}, {n_states}), got {self._shape}")

    def _sparse(self, end: str) -> ca.DM:
        r, n = self._shape
        rows, cols, values = self._nonzeros
        at = (cols < n) if end == "A" else (cols >= n)
        return ca.DM.triplet(rows[at].tolist(), (cols[at] - (0 if end == "A" else n)).tolist(), values[at].tolist(),
                             r, n)

    def residual(self, ya, yb, p, param_symbols) -> ca.SX:
        return ca.mtimes(self._sparse("A"), ya) + ca.mtimes(self._sparse("B"), yb) - ca.DM(self.C)

    def scale(self) -> np.ndarray:
        return 1.0 + np.abs(self.C)

    def rows_at_a(self) -> np.ndarray:
        """Indices of the rows that involve y(a) only (used to start a simulated guess)."""
        r, n = self._shape
        rows, cols, _ = self._nonzeros
        at_a = np.bincount(rows[cols < n], minlength=r) > 0
        at_b = np.bincount(rows[cols >= n], minlength=r) > 0
        return np.flatnonzero(at_a & ~at_b)

    def state_at_a(self, free: np.ndarray) -> np.ndarray:
        """The state closest to ``free`` that satisfies the rows involving y(a) only (the start of
        an IVP through the conditions at a)."""
        y0 = np.asarray(free, dtype=float).copy()
        selected = self.rows_at_a()
        if not selected.size:
            return y0
        rows, cols, values = self._nonzeros
        take = np.isin(rows, selected)
        rows, cols, values = rows[take], cols[take], values[take]
        if rows.size == selected.size and np.unique(cols).size == cols.size:
            # One state per row, each named once (named values): the closest state sets each of them.
            y0[cols] = self.C[rows] / values
            return y0
        A_a, C_a = self.A[selected], self.C[selected]
        return y0 + np.linalg.pinv(A_a) @ (C_a - A_a @ y0)

    @classmethod
    def from_values(cls, states: Sequence[str] | object, at_a: Mapping[str, float] | None = None,
                    at_b: Mapping[str, float] | None = None, *, extra_rows: int = 0) -> "LinearBC":
        """Conditions from named values, e.g. ``at_a={"x1": 0.01}, at_b={"v1": 0.7}``.

        ``states`` is a Model (aliases accepted) or a list of state names.  The number of values
        must equal the number of states (plus ``extra_rows`` when the BVP has unknown parameters).
        """
        index = _state_indexer(states)
        n = index.n
        at_a, at_b = dict(at_a or {}), dict(at_b or {})
        cols, rhs = [], []
        for end, values, offset in (("a", at_a, 0), ("b", at_b, n)):
            seen = {}
            for name, value in values.items():
                i = index(name)
                if i in seen:
                    raise InputError(f"state {index.states[i]!r} is given twice at t = {end} (as {seen[i]!r} and {name!r})")
                seen[i] = name
                if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                    raise InputError(f"value of {name!r} at t = {end} must be a number, got {value!r}")
                if not np.isfinite(value):
                    raise InputError(f"value of {name!r} at t = {end} must be finite, got {value}")
                cols.append(offset + i)
                rhs.append(float(value))
        expected = n + extra_rows
        if len(rhs) != expected:
            raise InputError(
                f"expected {expected} named condition(s) in all ({n} states"
                + (f" + {extra_rows} unknown parameter(s)" if extra_rows else "")
                + f"), got {len(rhs)} ({len(at_a)} at a, {len(at_b)} at b)"
            )
        # Rows come in the order: values at a, then values at b; each is one 1 in [A B].
        return cls._from_nonzeros((len(rhs), n), np.arange(len(rhs)), cols, np.ones(len(rhs)), rhs)

    @classmethod
    def periodic(cls, n_states: int) -> "LinearBC":
        """``y(a) = y(b)``: only meaningful together with a phase condition and an unknown period."""
        i = np.arange(n_states)
        return cls._from_nonzeros((n_states, n_states), np.concatenate([i, i]), np.concatenate([i, n_states + i]),
                                  np.concatenate([np.ones(n_states), -np.ones(n_states)]), np.zeros(n_states))

    def __repr__(self):
        return f"LinearBC(A={self.A.tolist()}, B={self.B.tolist()}, C={self.C.tolist()})"


class NonlinearBC:
    """General conditions ``g(ya, yb, p) = 0``.

    Parameters
    ----------
    g : callable or sequence of str
        ``g(ya, yb, p)`` returning CasADi expressions (``ya``, ``yb``, ``p`` indexable by name and
        position), or strings over ``<state>_a``, ``<state>_b`` and parameter names, e.g.
        ``["x_a - x_b", "v_a"]``.
    """

    kind = "nonlinear"

    def __init__(self, g: Callable | Sequence[str]):
        if isinstance(g, str):
            g = [g]
        if not callable(g):
            g = list(g)
            if not g or not all(isinstance(item, str) for item in g):
                raise InputError("`g` must be a callable or a non-empty list of string expressions")
        self.g = g
        self._n_rows = None if callable(g) else len(g)

    def check_states(self, n_states: int) -> None:
        return None

    def residual(self, ya, yb, p, names) -> ca.SX:
        from .models.ode import Symbols

        states, params = names
        if callable(self.g):
            out = self.g(Symbols(states, ya), Symbols(states, yb), Symbols(params, p))
            parts = list(out) if not isinstance(out, (ca.SX, ca.MX)) else [out[i] for i in range(out.numel())]
            return ca.vertcat(*[ca.SX(part) if not isinstance(part, ca.SX) else part for part in parts])
        symbols = {}
        for i, s in enumerate(states):
            symbols[f"{s}_a"] = ya[i]
            symbols[f"{s}_b"] = yb[i]
        for i, s in enumerate(params):
            if s in symbols:
                raise InputError(f"parameter {s!r} has the name of a boundary value of a state; rename it "
                                 "to use string conditions")
            symbols[s] = p[i]
        return ca.vertcat(*[parse_expression(text, symbols, where=f"bc.g[{j}]") for j, text in enumerate(self.g)])

    def scale(self, n_rows: int) -> np.ndarray:
        return np.ones(n_rows)

    def rows_at_a(self) -> np.ndarray:
        return np.array([], dtype=int)

    def __repr__(self):
        return f"NonlinearBC({self.g!r})"


class _state_indexer:
    def __init__(self, states):
        if hasattr(states, "state_index"):
            self.states = list(states.states)
            self._lookup = states.state_index
        else:
            self.states = list(states)
            positions = {s: i for i, s in enumerate(self.states)}

            def lookup(name):
                if name not in positions:
                    raise InputError(f"unknown state {name!r}; expected one of: {', '.join(self.states)}")
                return positions[name]

            self._lookup = lookup
        self.n = len(self.states)

    def __call__(self, name: str) -> int:
        return self._lookup(name)
