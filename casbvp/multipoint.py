"""Conditions at more than two times: ``Σ_k A_k·y(t_k) = C`` or ``g(y(t_0), …, y(t_K), p) = 0``.

A multipoint problem on [a, b] with interior times a < t_1 < … < t_{K-1} < b is solved as the
two-point problem of its K pieces stacked side by side (Ascher, Mattheij & Russell, *Numerical
Solution of BVPs for ODEs*, §1.1): piece k is ``y`` on [t_k, t_{k+1}], mapped onto the common
interval [0, L] with L the longest piece, ``z_k(s) = y(t_k + s·L_k/L)``, so that

    z_k' = (L_k/L)·f(t_k + s·L_k/L, z_k, p),         s in [0, L],

with continuity ``z_k(L) = z_{k+1}(0)`` and every condition on ``y(t_k) = z_k(0)`` (``y(b) =
z_{K-1}(L)``) two-point conditions of the stack.  Every interior time is then a shooting node,
and everything that holds for two-point problems -- every method, the error control and its
verdict, the conditioning, the fallback -- holds unchanged.  Time on the stack is real time on the
longest piece, so a step given in seconds is the longest piece's step and at most that elsewhere;
each piece gets the same number of segments.  The solution is returned on [a, b] in the model's
own states.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType

import casadi as ca
import numpy as np

from .bc import LinearBC, NonlinearBC, _dependent_rows, _matrix, _state_indexer
from .errors import InputError
from .models.expr import parse_expression
from .models.ode import Model, Symbols, _finite_float

_ENDS = ("a", "b")


def _time_key(value, what: str = "condition time"):
    """A condition time as given: "a", "b" or a finite number (TOML keys are strings: "12.5")."""
    if isinstance(value, str):
        text = value.strip()
        if text in _ENDS:
            return text
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"{what} {value!r} is not a number, \"a\" or \"b\"") from None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{what} must be a number, \"a\" or \"b\", got {value!r}")
    return _finite_float(value, what)


def _describe_time(key) -> str:
    return f"t = {key}" if isinstance(key, str) else f"t = {key:g}"


class MultipointBC:
    """Conditions on the states at several times.

    Three forms:

    * named values, ``MultipointBC({0.0: {"x1": 0.01, "x2": 0.02}, 12.5: {"x2": 0.0},
      "b": {"v1": 0.7}})`` -- times as numbers or ``"a"``/``"b"``, one row per value;
    * linear rows ``MultipointBC(times=[0, 12.5, 40], A=[A0, A1, A2], C=C)``: ``Σ_k A_k·y(t_k) = C``,
      each ``A_k`` of shape (r, n_states);
    * nonlinear ``MultipointBC(g=["x1(0) - 0.01", "x2(12.5)", "v1(b) - v1(a)", …])``: string
      expressions over ``state(time)`` and parameter names, or ``MultipointBC(times=[…],
      g=callable)`` with ``g(Y, p)`` returning the rows, ``Y[k]`` the states at ``times[k]``
      (indexable by name) and ``p`` the parameters.

    Used with ``casbvp.BVP(model, (a, b), bc)``: every time must lie in [a, b]; interior times
    become shooting nodes.  ``segments`` then counts the segments over [a, b], shared equally by
    the pieces between the times (rounded up).  With conditions only at a and b it is an ordinary two-point problem.
    """

    kind = "multipoint"

    def __init__(self, values: Mapping | None = None, *, times: Sequence | None = None, A=None, C=None,
                 g: Callable | Sequence[str] | None = None):
        forms = [values is not None, A is not None or C is not None, g is not None]
        if sum(forms) != 1:
            raise InputError("give the conditions one way: named values per time, `times` with `A` and `C`, or `g`")
        self._named = None
        self._blocks = None
        self._g = None
        if values is not None:
            if not isinstance(values, Mapping) or not values:
                raise InputError(f"named multipoint conditions must map times to {{state: value}} tables, got {values!r}")
            named = {}
            for key, table in values.items():
                time_key = _time_key(key)
                if not isinstance(table, Mapping):
                    raise InputError(f"conditions at {_describe_time(time_key)} must be a table of state = value, "
                                     f"got {table!r}")
                for state, value in table.items():
                    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                        raise InputError(f"value of {state!r} at {_describe_time(time_key)} must be a number, got {value!r}")
                    if not math.isfinite(value):
                        raise InputError(f"value of {state!r} at {_describe_time(time_key)} must be finite, got {value}")
                    named.setdefault(time_key, []).append((str(state), float(value)))
            self._named = named
            self.times = tuple(named)
        elif g is not None:
            if callable(g):
                if times is None:
                    raise InputError("a callable `g` needs `times`: the times whose states it receives, in order")
                self.times = tuple(_time_key(t) for t in times)
                self._g = g
            else:
                texts = [g] if isinstance(g, str) else list(g)
                if not texts or not all(isinstance(item, str) for item in texts):
                    raise InputError("`g` must be a callable or a non-empty list of string expressions")
                if times is not None:
                    raise InputError("string conditions name their times themselves (`x1(12.5)`); leave `times` out")
                self._g = texts
                self.times = None  # read from the expressions once the states are known
        else:
            if times is None or A is None or C is None:
                raise InputError("linear multipoint conditions need `times`, `A` (one matrix per time) and `C`")
            keys = tuple(_time_key(t) for t in times)
            if not isinstance(A, Sequence) or isinstance(A, np.ndarray) and A.ndim != 3:
                A = list(np.asarray(A, dtype=float)) if np.ndim(A) == 3 else A
            if not isinstance(A, (list, tuple)) and not (isinstance(A, np.ndarray) and A.ndim == 3):
                raise InputError("`A` must be a list of matrices, one per time")
            blocks = [_matrix(block, f"A[{k}]") for k, block in enumerate(A)]
            if len(blocks) != len(keys):
                raise InputError(f"`A` must have one matrix per time ({len(keys)}), got {len(blocks)}")
            C = np.asarray(_matrix(C, "C"), dtype=float).reshape(-1)
            for k, block in enumerate(blocks):
                if block.shape[0] != C.size:
                    raise InputError(f"`A[{k}]` must have {C.size} rows (one per entry of `C`), got {block.shape[0]}")
                if block.shape[1] != blocks[0].shape[1]:
                    raise InputError(f"`A[{k}]` must have {blocks[0].shape[1]} columns like `A[0]`, got {block.shape[1]}")
                if not np.all(np.isfinite(block)):
                    raise InputError(f"`A[{k}]` must be finite, found NaN or Inf")
            if not np.all(np.isfinite(C)):
                raise InputError("`C` must be finite, found NaN or Inf")
            self._blocks = (keys, blocks, C)
            self.times = keys

    @property
    def linear(self) -> bool:
        return self._g is None

    def _string_times(self, states: Sequence[str]) -> tuple:
        """The times the string expressions name, in order of appearance."""
        found = []
        for text in self._g:
            for _, when in _state_at_time(states).findall(text):
                key = _time_key(when, f"time in {text!r}")
                if key not in found:
                    found.append(key)
        if not found:
            raise InputError("multipoint string conditions must name states at times, e.g. `x1(12.5) - 0.01`")
        return tuple(found)

    def resolved(self, model: Model, a: float, b: float):
        """(sorted distinct times in [a, b], with a and b; the conditions as a function of the
        states at those times) -- or an InputError naming the condition that does not fit."""
        states = model.states
        raw = self._string_times(states) if isinstance(self._g, list) else self.times
        where = {}
        for key in raw:
            t = a if key == "a" else b if key == "b" else float(key)
            if not (a <= t <= b):
                raise InputError(f"condition time {t:g} is outside the interval [{a:g}, {b:g}]; expected a time in it")
            where[key] = t
        times = sorted({a, b, *where.values()})
        position = {key: times.index(t) for key, t in where.items()}
        return times, _Conditions(self, model, position, len(times), raw)

    def two_point(self, model: Model, a: float, b: float):
        """The ordinary LinearBC or NonlinearBC of conditions at a and b only."""
        times, conditions = self.resolved(model, a, b)
        if len(times) != 2:
            raise InputError(f"conditions at {len(times)} times are not two-point conditions")
        if conditions.linear:
            return LinearBC(conditions.A[0], conditions.A[1], conditions.C)
        return NonlinearBC(lambda ya, yb, p: conditions.residual([ya.vector, yb.vector], p.vector))

    def __repr__(self):
        if self._named is not None:
            return f"MultipointBC({ {k: dict(v) for k, v in self._named.items()} !r})"
        if self._blocks is not None:
            return f"MultipointBC(times={list(self._blocks[0])!r}, A=…, C={self._blocks[2].tolist()!r})"
        return f"MultipointBC(g={self._g!r})"


def _state_at_time(states: Sequence[str]) -> re.Pattern:
    names = sorted(states, key=len, reverse=True)
    alternatives = "|".join(re.escape(s) for s in names)
    return re.compile(rf"(?<![A-Za-z0-9_\]])({alternatives})\s*\(\s*([^()]*?)\s*\)")


class _Conditions:
    """The conditions over the states at the distinct times ``T_0 = a < … < T_K = b``: linear
    rows per time, or a residual function of the states at every time."""

    def __init__(self, bc: MultipointBC, model: Model, position: dict, n_times: int, raw):
        self.n_times = n_times
        n = model.n_states
        self.linear = bc.linear
        if bc._named is not None:
            index = _state_indexer(model)
            rows, C, seen, counts = [], [], {}, {}
            for key, pairs in bc._named.items():
                k = position[key]
                for state, value in pairs:
                    i = index(state)
                    earlier = seen.get((k, i))
                    if earlier is not None:
                        raise InputError(f"state {model.states[i]!r} is given twice at {_describe_time(key)}"
                                         + (f" (also as t = {earlier})" if earlier != key else "")
                                         + "; give each state at most once per time")
                    seen[(k, i)] = key
                    rows.append((k, i))
                    C.append(value)
                    counts[key] = counts.get(key, 0) + 1
            A = np.zeros((n_times, len(rows), n))
            for j, (k, i) in enumerate(rows):
                A[k, j, i] = 1.0
            self.A, self.C = A, np.array(C)
            self.counts = counts
        elif bc._blocks is not None:
            keys, blocks, C = bc._blocks
            if blocks[0].shape[1] != n:
                raise InputError(f"`A[0]` must have shape ({C.size}, {n}), got {blocks[0].shape}")
            A = np.zeros((n_times, C.size, n))
            for key, block in zip(keys, blocks):
                A[position[key]] += block  # a and 0.0 may be the same time
            self.A, self.C = A, C
            self.counts = {key: int(np.count_nonzero(np.any(block != 0, axis=1))) for key, block in zip(keys, blocks)}
        else:
            self.A = self.C = None
            self.counts = None
            self._function = _nonlinear_function(bc._g, model, position, n_times, raw)
        if self.linear:
            # Rows that depend on the others (the same state fixed twice at one time, say): a
            # problem the conditions do not determine, said in the user's own numbering.
            flat = np.concatenate(list(self.A), axis=1)
            r, c = np.nonzero(flat)
            dependent = _dependent_rows(r, c, flat[r, c], flat.shape)
            if dependent:
                listed = ", ".join(str(j + 1) for j in dependent)
                raise InputError(f"the multipoint conditions are rank-deficient: condition(s) {listed} depend on the "
                                 f"ones before them (rank {flat.shape[0] - len(dependent)}, expected {flat.shape[0]}); "
                                 "remove or change the dependent rows")

    @property
    def n_rows(self) -> int:
        if self.linear:
            return self.C.size
        return self._function.size1_out(0)

    def residual(self, Y: Sequence, p) -> ca.SX:
        """Rows over the states ``Y[k]`` at each distinct time (CasADi column vectors)."""
        if self.linear:
            out = -ca.DM(self.C)
            for k, block in enumerate(self.A):
                if np.any(block):
                    out = out + ca.mtimes(ca.DM(block), Y[k])
            return out
        return self._function(*Y, p)

    def describe_rows(self) -> str:
        if self.counts is None:
            return f"{self.n_rows} row(s) of g"
        return ", ".join(f"{count} at {_describe_time(key)}" for key, count in self.counts.items())


def _nonlinear_function(g, model: Model, position: dict, n_times: int, raw) -> ca.Function:
    n = model.n_states
    Y = [ca.SX.sym(f"y{k}", n) for k in range(n_times)]
    p = model.p
    if callable(g):
        given = [Symbols(model.states, Y[position[key]]) for key in raw]
        out = g(given, Symbols(model.param_names, p))
        parts = list(out) if not isinstance(out, (ca.SX, ca.MX, ca.DM)) else [out[i] for i in range(out.numel())]
        rows = ca.vertcat(*[ca.SX(part) if not isinstance(part, ca.SX) else part for part in parts])
    else:
        pattern = _state_at_time(model.states)
        rows = []
        for j, text in enumerate(g):
            symbols = {name: p[i] for i, name in enumerate(model.param_names)}

            def placeholder(match):
                key = _time_key(match.group(2), f"time in {text!r}")
                i = model.states.index(match.group(1))
                name = f"__y_{position[key]}_{i}"
                symbols[name] = Y[position[key]][i]
                return name

            bare = [state for state in model.states if re.search(rf"(?<![A-Za-z0-9_\]]){re.escape(state)}(?![A-Za-z0-9_\[(\s])",
                                                                 pattern.sub("", text))]
            if bare:
                raise InputError(f"bc.g[{j}] {text!r} names the state {bare[0]!r} without a time; multipoint conditions "
                                 f"name states at times, e.g. {bare[0]}(a), {bare[0]}(12.5) or {bare[0]}(b)")
            rows.append(parse_expression(pattern.sub(placeholder, text), symbols, where=f"bc.g[{j}]"))
        rows = ca.vertcat(*rows)
    return ca.Function("multipoint_g", [*Y, p], [rows])


class MultipointBVP:
    """A BVP with conditions at more than two times, solved as its pieces stacked (see the module).

    Built by ``casbvp.BVP(model, (a, b), MultipointBC(...), ...)``, with the same keywords; it
    reads like a BVP (``model``, ``a``, ``b``, ``bc``, ``params``, ``unknowns``, ``times`` …) and
    :func:`casbvp.solve` solves it.  ``stacked`` is the two-point problem that is solved.
    """

    def __init__(self, model: Model, interval, bc: MultipointBC, *, params=None, unknowns=None, inputs=None,
                 title=None, solver_options=None, source=None):
        from .problem import BVP

        if not isinstance(model, Model):
            raise InputError(f"`model` must be a casbvp Model, got {type(model).__name__}")
        try:
            a, b = interval
        except (TypeError, ValueError):
            raise InputError(f"`interval` must be a pair (a, b), got {interval!r}") from None
        a, b = _finite_float(a, "interval start `a`"), _finite_float(b, "interval end `b`")
        if not a < b:
            raise InputError(f"interval must have a < b, got a = {a}, b = {b}")
        times, conditions = bc.resolved(model, a, b)
        unknowns = dict(unknowns or {})
        expected = model.n_states + len(unknowns)
        if conditions.n_rows != expected:
            what = f"{model.n_states} states" + (f" + {len(unknowns)} unknown parameter(s)" if unknowns else "")
            raise InputError(f"the conditions must have {expected} rows ({what}), got {conditions.n_rows} "
                             f"({conditions.describe_rows()})")
        self.model, self.a, self.b, self.bc = model, a, b, bc
        self.times = tuple(times)
        self.title = title or f"{model.name} on [{a:g}, {b:g}], conditions at {len(times)} times"
        self.source = source
        self.solver_options = MappingProxyType(dict(solver_options or {}))
        lengths = np.diff(times)
        self.lengths = lengths
        self.span = float(lengths.max())
        stacked_model = _stacked_model(model, times, self.span)
        stacked_bc = _stacked_conditions(conditions, model, len(times) - 1)
        options = {k: v for k, v in self.solver_options.items() if k not in ("guess", "guess_file")}
        if "segments" in options:
            options["segments"] = self.per_piece(options["segments"])
        self.stacked = BVP(stacked_model, (0.0, self.span), stacked_bc, params=params, unknowns=unknowns,
                           inputs=inputs, title=self.title, solver_options=options, source=source)
        self.params = self.stacked.params
        self.unknowns = self.stacked.unknowns
        self.inputs = self.stacked.inputs

    @property
    def interval(self) -> tuple[float, float]:
        return (self.a, self.b)

    @property
    def n_states(self) -> int:
        return self.model.n_states

    @property
    def n_unknowns(self) -> int:
        return self.stacked.n_unknowns

    def per_piece(self, segments):
        """A segment count over [a, b] as each piece's share (rounded up); anything else as given,
        for the solve to judge."""
        if isinstance(segments, (int, np.integer)) and not isinstance(segments, bool) and segments > 0:
            return -(-int(segments) // (len(self.times) - 1))
        return segments

    @property
    def n_pieces(self) -> int:
        return len(self.times) - 1

    def replace(self, **changes):
        """A copy with some fields changed, as BVP.replace (a two-point ``bc`` gives a BVP)."""
        from .problem import replaced

        return replaced(self, changes)

    # -- between the pieces and [a, b] ---------------------------------------------------------
    def stacked_parameter(self, param):
        """A continuation parameter in the stack's names: a condition value ``x2(12.5)`` is the
        start value of its piece (``x2_piece2(a)``), ``v1(b)`` the last piece's end value; model
        parameters keep their names."""
        if not isinstance(param, str):
            return param
        match = _state_at_time(self.model.states).fullmatch(param.strip())
        if not match:
            return param
        key = _time_key(match.group(2), f"time of {param!r}")
        t = self.a if key == "a" else self.b if key == "b" else float(key)
        fixed = self._values_fixed_alone()
        i = self.model.states.index(match.group(1))
        k = self.times.index(t) if t in self.times else None
        if (k, i) not in fixed:
            listed = ", ".join(f"{self.model.states[i_]}({self._label(k_)})" for k_, i_ in sorted(fixed)) or "(none)"
            raise InputError(f"no condition fixes {param} alone; condition values that can be continued: {listed}")
        piece, end = (k, "a") if k < self.n_pieces else (k - 1, "b")
        return f"{self.stacked.model.states[piece * self.n_states + i]}({end})"

    def _label(self, k: int) -> str:
        return "a" if k == 0 else "b" if k == self.n_pieces else f"{self.times[k]:g}"

    def _values_fixed_alone(self) -> set:
        """(time index, state index) of every linear condition that fixes one state at one time."""
        conditions = self.bc.resolved(self.model, self.a, self.b)[1]
        if not conditions.linear:
            return set()
        A = conditions.A
        out = set()
        for j in range(A.shape[1]):
            k, i = np.nonzero(A[:, j, :])
            if k.size == 1:
                out.add((int(k[0]), int(i[0])))
        return out

    def states_at_times(self, Z: np.ndarray):
        """(label, states) at every condition time, read off the stack's node states ``Z``: a
        piece's start node, and the last piece's end for b."""
        n, K = self.n_states, self.n_pieces
        for k in range(len(self.times)):
            yield self._label(k), (Z[k * n:(k + 1) * n, 0] if k < K else Z[(K - 1) * n:, -1])

    def piece_of(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, self.n_pieces - 1)

    def stacked_guess(self, guess):
        """The stack's guess from one of the problem's own: None, "zeros" and numbers as they are;
        a state vector on every piece; a callable of t (a Solution, a trajectory CSV) read on each
        piece; "simulate" the IVP from the conditions at a, read the same way."""
        from .solvers.stored import StoredGuess

        if guess is None or isinstance(guess, (int, float, np.integer, np.floating)) and not isinstance(guess, bool):
            return guess
        if isinstance(guess, str) and guess == "zeros":
            return guess
        if (isinstance(guess, str) and guess == "simulate") or (isinstance(guess, tuple) and guess and guess[0] == "simulate"):
            return self._simulated(guess)
        stacked = getattr(guess, "stacked", None)
        if stacked is not None and getattr(getattr(guess, "bvp", None), "times", None) == self.times:
            return stacked  # this problem's own answer: the stack's nodes and unknowns as they are
        if callable(guess) or isinstance(guess, StoredGuess):
            return self._read_on_pieces(guess)
        try:
            array = np.asarray(guess, dtype=float) if not isinstance(guess, (dict, set, str)) else None
        except (TypeError, ValueError):
            array = None
        n, K = self.n_states, self.n_pieces
        if array is not None and array.shape == (n,):
            return np.tile(array, K)
        if array is not None and array.ndim == 2 and array.shape[0] == n and (array.shape[1] - 1) % K == 0 \
                and array.shape[1] > 1:
            # Node states as a Solution of this problem holds them (y_nodes): piece k's nodes are
            # k·M … (k+1)·M, the stack's own nodes, read back without re-integration.
            M = (array.shape[1] - 1) // K
            return np.vstack([array[:, k * M:(k + 1) * M + 1] for k in range(K)])
        what = f"an array of shape {array.shape}" if array is not None else repr(guess)[:80]
        raise InputError(f"a multipoint problem's guess must be 'zeros', 'simulate', a number, a state vector of "
                         f"{n} entries, node states of shape ({n}, K·M + 1) for K = {K} pieces, a callable of t "
                         f"or a Solution, got {what}")

    def state_at_a(self, free: np.ndarray) -> np.ndarray:
        """The state closest to ``free`` that meets the linear conditions on y(a) alone (the start
        of the IVP through them)."""
        y0 = np.asarray(free, dtype=float).copy()
        conditions = self.bc.resolved(self.model, self.a, self.b)[1]
        if not conditions.linear:
            return y0
        later = np.any(np.any(conditions.A[1:] != 0, axis=2), axis=0)
        rows = np.flatnonzero(np.any(conditions.A[0] != 0, axis=1) & ~later)
        if not rows.size:
            return y0
        at_a = conditions.A[0][rows]
        return LinearBC(at_a, np.zeros_like(at_a), conditions.C[rows]).state_at_a(y0)

    def _read_on_pieces(self, function):
        return _OnPieces(function, np.asarray(self.times[:-1]), self.lengths / self.span, self.n_states)

    def _simulated(self, guess):
        from .solvers import simulate

        free = np.zeros(self.n_states)
        if isinstance(guess, tuple):
            if len(guess) != 2:
                raise InputError("a simulated guess is 'simulate' or ('simulate', free_values)")
            free = np.asarray(guess[1], dtype=float).reshape(-1)
            if free.shape != (self.n_states,) or not np.all(np.isfinite(free)):
                raise InputError(f"free values of the simulated guess must be {self.n_states} finite numbers")
        y0 = self.state_at_a(free)
        run = simulate(self.model, y0, (self.a, self.b), params=dict(self.params), inputs=dict(self.inputs))
        if not run.success:
            return np.tile(y0, self.n_pieces)
        return self._read_on_pieces(run)

    def unstacked(self, solution):
        """The stack's Solution as one on [a, b] in the model's states (nodes of every piece)."""
        from .solution import Solution

        n, K = self.n_states, self.n_pieces
        s_nodes = np.asarray(solution.t_nodes, dtype=float)
        Z = np.asarray(solution.y_nodes, dtype=float)
        ratios = self.lengths / self.span
        t_parts, y_parts = [], []
        for k in range(K):
            t_k = self.times[k] + ratios[k] * s_nodes
            t_k[-1] = self.times[k + 1]
            block = Z[k * n:(k + 1) * n]
            # A piece's first node is the state at its start time, which the conditions read.
            keep = slice(0, None) if k == K - 1 else slice(0, -1)
            t_parts.append(t_k[keep])
            y_parts.append(block[:, keep])
        t_nodes, y_nodes = np.concatenate(t_parts), np.hstack(y_parts)
        starts = np.asarray(self.times[:-1])

        def interpolant(t):
            t = np.atleast_1d(np.asarray(t, dtype=float))
            out = np.empty((n, t.size))
            piece = self.piece_of(t)
            for k in np.unique(piece):
                at = piece == k
                s = np.clip((t[at] - starts[k]) / ratios[k], 0.0, self.span)
                out[:, at] = np.asarray(solution(s), dtype=float)[k * n:(k + 1) * n]
            return out

        stats = dict(solution.stats)
        stats["multipoint"] = {"times": list(self.times), "pieces": K, "stacked_states": K * n,
                               "segments_per_piece": stats.get("segments")}
        stats["segments"] = len(t_nodes) - 1
        result = Solution(model=self.model, flow=None, q=solution._q, t_nodes=t_nodes, y_nodes=y_nodes,
                          params=solution.params, unknowns=solution.unknowns, status=solution.status,
                          message=solution.message, method=solution.method, residuals=solution.residuals,
                          tol=solution.tol, stats=stats, conditioning=solution.conditioning, bvp=self,
                          title=self.title, interpolant=interpolant)
        result.stacked = solution
        return result

    def __repr__(self):
        return (f"BVP({self.title!r}, interval=({self.a}, {self.b}), bc={self.bc!r}, times={list(self.times)}, "
                f"unknowns={dict(self.unknowns)})")


class _OnPieces:
    """A guess over [a, b] read on the stack's pieces; a Solution's unknowns go with it (the
    transcription reads ``params`` from a guess with nodes)."""

    y_nodes = t_nodes = None

    def __init__(self, function, starts, ratios, n):
        self.function, self.starts, self.ratios, self.n = function, starts, ratios, n
        self.params = dict(getattr(function, "params", {}) or {})

    def __call__(self, s):
        s = np.atleast_1d(np.asarray(s, dtype=float))
        return np.vstack([np.asarray(self.function(start + ratio * s), dtype=float).reshape(self.n, s.size)
                          for start, ratio in zip(self.starts, self.ratios)])


def _stacked_name(state: str, piece: int) -> str:
    return f"{re.sub(r'[^A-Za-z0-9_]', '_', state).rstrip('_')}_piece{piece + 1}"


def _stacked_model(model: Model, times: Sequence[float], span: float) -> Model:
    """The stack's model, one per model and times: a sweep or continuation that changes only
    values reuses it, and with it the flow maps built and compiled for it (cached on the model)."""
    cache = model.__dict__.setdefault("_stacked_models", {})
    key = tuple(float(t) for t in times)
    if key not in cache:
        if len(cache) >= 8:
            cache.pop(next(iter(cache)))
        cache[key] = _build_stacked_model(model, times, span)
    return cache[key]


def _build_stacked_model(model: Model, times: Sequence[float], span: float) -> Model:
    n, K = model.n_states, len(times) - 1
    starts = np.asarray(times[:-1], dtype=float)
    ratios = np.diff(times) / span
    f = model.rhs_function

    def rhs(s, z, p, u):
        return ca.vertcat(*[ratios[k] * f(starts[k] + ratios[k] * s, z.vector[k * n:(k + 1) * n], p.vector, u.vector)
                            for k in range(K)])

    names = [_stacked_name(s, k) for k in range(K) for s in model.states]
    if len(set(names)) < len(names):  # x[1] beside x_1: numbered instead
        names = [f"y{i + 1}_piece{k + 1}" for k in range(K) for i in range(n)]
    units = {name: model.units[s] for name, s in zip(names, model.states * K) if s in model.units}
    units.update({key: value for key, value in model.units.items() if key in model.defaults})
    return Model(names, rhs, params=model.defaults, inputs=model.inputs, name=f"{model.name}_multipoint",
                 units=units, positive=model.positive)


def _stacked_conditions(conditions: _Conditions, model: Model, K: int):
    """Continuity between the pieces, then the conditions at the times, as two-point conditions
    of the stack: ``y(T_k) = z_k(0)`` for k < K and ``y(b) = z_{K-1}(L)``."""
    n = model.n_states
    N = n * K
    if conditions.linear:
        rows, cols, values = [], [], []
        for k in range(K - 1):  # z_k(L) - z_{k+1}(0) = 0
            for i in range(n):
                row = k * n + i
                rows += [row, row]
                cols += [N + k * n + i, (k + 1) * n + i]
                values += [1.0, -1.0]
        offset = n * (K - 1)
        for k, block in enumerate(conditions.A):
            r, c = np.nonzero(block)
            column = (k * n if k < K else N + (K - 1) * n) + c
            rows += (offset + r).tolist()
            cols += column.tolist()
            values += block[r, c].tolist()
        C = np.concatenate([np.zeros(n * (K - 1)), conditions.C])
        return LinearBC._from_nonzeros((C.size, N), rows, cols, values, C)

    def g(za, zb, p):
        za, zb = za.vector, zb.vector
        continuity = [zb[k * n:(k + 1) * n] - za[(k + 1) * n:(k + 2) * n] for k in range(K - 1)]
        Y = [za[k * n:(k + 1) * n] for k in range(K)] + [zb[(K - 1) * n:]]
        return ca.vertcat(*continuity, conditions.residual(Y, p.vector))

    return NonlinearBC(g)


def solve_multipoint(problem: MultipointBVP, *, guess=None, throw: bool = True, **options):
    """:func:`casbvp.solve` of a multipoint problem: its stack solved, the answer on [a, b]."""
    from .errors import SolveError
    from .solvers import solve
    from .solvers.stored import StoredGuess

    if guess is None:
        guess = problem.solver_options.get("guess")
        if guess is None and problem.solver_options.get("guess_file") is not None:
            guess = StoredGuess(problem.solver_options["guess_file"], problem.model)
    options["segments"] = problem.per_piece(options.get("segments"))  # over [a, b], as the Solution counts
    stacked = solve(problem.stacked, guess=problem.stacked_guess(guess), throw=False, **options)
    solution = problem.unstacked(stacked)
    if throw and not solution.success:
        raise SolveError(solution)
    return solution
