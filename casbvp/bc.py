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
    """0-based indices of rows that are linear combinations of the rows before them."""
    dependent = []
    kept: list[np.ndarray] = []
    scale = max(1.0, float(np.max(np.abs(matrix)))) if matrix.size else 1.0
    for i, row in enumerate(matrix):
        trial = np.vstack(kept + [row]) if kept else row[None, :]
        rank = np.linalg.matrix_rank(trial, tol=1e-10 * scale * max(matrix.shape))
        if rank < len(trial):
            dependent.append(i)
        else:
            kept.append(row)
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
        dependent = dependent_rows(np.hstack([A, B]))
        if dependent:
            rows = ", ".join(str(i + 1) for i in dependent)
            raise InputError(
                f"conditions are rank-deficient: row(s) {rows} of [A B] depend on the rows before them "
                f"(rank {A.shape[0] - len(dependent)}, expected {A.shape[0]})"
            )
        self.A, self.B, self.C = A, B, C
        for array in (self.A, self.B, self.C):
            array.setflags(write=False)

    @property
    def n_rows(self) -> int:
        return self.A.shape[0]

    def check_states(self, n_states: int) -> None:
        if self.A.shape[1] != n_states:
            raise InputError(f"`A` must have shape ({self.n_rows}, {n_states}), got {self.A.shape}")

    def residual(self, ya, yb, p, param_symbols) -> ca.SX:
        return ca.mtimes(ca.DM(self.A), ya) + ca.mtimes(ca.DM(self.B), yb) - ca.DM(self.C)

    def scale(self) -> np.ndarray:
        return 1.0 + np.abs(self.C)

    def rows_at_a(self) -> np.ndarray:
        """Indices of the rows that involve y(a) only (used to start a simulated guess)."""
        return np.where(np.all(self.B == 0.0, axis=1) & np.any(self.A != 0.0, axis=1))[0]

    def state_at_a(self, free: np.ndarray) -> np.ndarray:
        """The state closest to ``free`` that satisfies the rows involving y(a) only (the start of
        an IVP through the conditions at a)."""
        y0 = np.asarray(free, dtype=float).copy()
        rows = self.rows_at_a()
        if rows.size:
            A_a, C_a = self.A[rows], self.C[rows]
            y0 = y0 + np.linalg.pinv(A_a) @ (C_a - A_a @ y0)
        return y0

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
        rows_a, rows_b, rhs = [], [], []
        for end, values, rows, other in (("a", at_a, rows_a, rows_b), ("b", at_b, rows_b, rows_a)):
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
                row = np.zeros(n)
                row[i] = 1.0
                rows.append(row)
                other.append(np.zeros(n))
                rhs.append(float(value))
        # Rows come in the order: values at a, then values at b.
        A = np.array(rows_a).reshape(-1, n)
        B = np.array(rows_b).reshape(-1, n)
        expected = n + extra_rows
        if len(rhs) != expected:
            raise InputError(
                f"expected {expected} named condition(s) in all ({n} states"
                + (f" + {extra_rows} unknown parameter(s)" if extra_rows else "")
                + f"), got {len(rhs)} ({len(at_a)} at a, {len(at_b)} at b)"
            )
        return cls(A, B, np.array(rhs))

    @classmethod
    def periodic(cls, n_states: int) -> "LinearBC":
        """``y(a) = y(b)``: only meaningful together with a phase condition and an unknown period."""
        eye = np.eye(n_states)
        return cls(eye, -eye, np.zeros(n_states))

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

            def lookup(name):
                if name not in self.states:
                    raise InputError(f"unknown state {name!r}; expected one of: {', '.join(self.states)}")
                return self.states.index(name)

            self._lookup = lookup
        self.n = len(self.states)

    def __call__(self, name: str) -> int:
        return self._lookup(name)
