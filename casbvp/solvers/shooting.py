"""Multiple-shooting transcription: unknowns, residual, sparse Jacobian, scaling and guesses.

Unknowns ``z = [y_0, y_1, ..., y_M, p_unknown]`` (node states, then unknown parameters).
Residual ``r = [F_0(y_0) - y_1, ..., F_{M-1}(y_{M-1}) - y_M, g(y_0, y_M, p)]``.
The Jacobian is block bidiagonal plus the condition rows; its pattern is fixed, only the values
of the sensitivity blocks change from one iteration to the next.
"""

from __future__ import annotations

import functools
import math
import time
from collections import OrderedDict

import numpy as np

from .._linear import all_finite, dense_for, factor
from .._time_limit import expired
from ..errors import InputError
from ..integrators import make_flow, step_count

MAX_DEFAULT_SEGMENTS = 2000
MAX_SEGMENTS = 100_000


def default_segments(bvp) -> int:
    """Segments from the horizon and the linearization at the origin.

    A segment spans at most one period of the fastest linearized mode and at most the time in
    which the fastest growing mode grows tenfold, so that a segment's sensitivity stays moderate.
    """
    omega, growth = bvp.horizon_rates()
    length = bvp.b - bvp.a
    limits = [length]
    if omega > 0:
        limits.append(2 * math.pi / omega)
    if growth > 0:
        limits.append(math.log(10.0) / growth)
    return int(min(MAX_DEFAULT_SEGMENTS, max(1, math.ceil(length / min(limits) - 1e-9))))


# Flow maps already built (and compiled) for a model, by everything they depend on: a repeated
# solve of the same problem -- other conditions, other parameter values, a sweep -- reuses them
# instead of rebuilding the CasADi graphs and reloading the library.  The cache lives on the model
# (a flow refers to its model, so a global weak-keyed map would keep every model alive): a model
# that is no longer used is collected with its flows.
_FLOWS_PER_MODEL = 8


def _flow_for(model, key, build, jit):
    """(flow, step note, jit note, why "auto" compiled nothing, compile report of this solve) from
    the cache or built anew."""
    from .._jit import FailedBefore, NotCached

    cache = model.__dict__.setdefault("_flow_cache", OrderedDict())
    if key in cache:
        cache.move_to_end(key)
        flow, note, jit_note, auto_note = cache[key]
        report = None
        if flow.compile_report is not None:
            report = {"compiled": False, "cached": True, "seconds": 0.0, "path": flow.compile_report["path"]}
        return flow, note, jit_note, auto_note, report
    flow, note = build()
    jit_note = auto_note = None
    if jit:
        # "auto" asks for compiled code only where it comes cheap: no note in the message, and a
        # build that failed in an earlier run is not paid for again (jit=True tries it every time).
        auto = isinstance(jit, str)
        try:
            flow.jit(build_missing=not auto or flow.cheap_to_compile(), retry_failed=not auto)
        except RuntimeError as err:
            if not auto:
                jit_note = f"jit not used: {err}"
            elif isinstance(err, FailedBefore):
                auto_note = f"flow map not compiled (interpreted instead): compiling it failed: {err}"
            elif not isinstance(err, NotCached):
                auto_note = f"flow map not compiled (interpreted instead): {err}"
    cache[key] = (flow, note, jit_note, auto_note)
    while len(cache) > _FLOWS_PER_MODEL:
        cache.popitem(last=False)
    return flow, note, jit_note, auto_note, flow.compile_report


@functools.lru_cache(maxsize=64)
def jacobian_layout(n: int, M: int, q: int, r: int) -> tuple[np.ndarray, ...]:
    """Row and column of every shooting-Jacobian entry, in the order `residual_and_jacobian`
    fills them, and the CSC layout they make: (rows, cols, the -1 entries, data order, indices,
    indptr) for n states, M segments, q unknown parameters and r condition rows.

    Computed once per shape (read-only arrays shared by every transcription of that shape): every
    Jacobian then only permutes its data into the layout, instead of sorting coordinates at every
    Newton iteration.  The layout is scipy's canonical CSC one (by column, rows ascending in each),
    worked out with numpy: a transcription that never forms a Jacobian (an IVP) does not import
    scipy.sparse, which costs about 0.2 s of a command's start.
    """
    segment = np.arange(M)[:, None, None]
    row_in, col_in = np.arange(n)[None, :, None], np.arange(n + q)[None, None, :]
    # Block i: rows of defect i, columns of node i (first n) and of the unknown parameters.
    block_cols = np.where(col_in < n, segment * n + col_in, n * (M + 1) + col_in - n)
    rows = [np.broadcast_to(segment * n + row_in, (M, n, n + q)).reshape(-1),
            np.arange(n * M),
            np.repeat(n * M + np.arange(r), n), np.repeat(n * M + np.arange(r), n), np.repeat(n * M + np.arange(r), q)]
    cols = [np.broadcast_to(block_cols, (M, n, n + q)).reshape(-1),
            n + np.arange(n * M),
            np.tile(np.arange(n), r), np.tile(n * M + np.arange(n), r), np.tile(n * (M + 1) + np.arange(q), r)]
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    size = n * (M + 1) + q
    order = np.lexsort((rows, cols))  # every (row, column) occurs once
    index_type = np.int32 if rows.size < 2**31 - 1 else np.int64  # scipy's choice
    indptr = np.zeros(size + 1, dtype=index_type)
    np.cumsum(np.bincount(cols, minlength=size), out=indptr[1:])
    layout = (rows, cols, -np.ones(n * M), order, rows[order].astype(index_type), indptr)
    for array in layout:
        array.setflags(write=False)
    return layout


class Transcription:
    """The multiple-shooting system of one BVP for one integrator and segment count."""

    def __init__(self, bvp, *, segments=None, integrator="rk4", step=None, rtol=None, atol=None, jit=False,
                 h_omega=None, dense=None):
        started = time.perf_counter()
        self.bvp = bvp
        model = bvp.model
        self.n = n = model.n_states
        if segments is None:
            segments = default_segments(bvp)
        if isinstance(segments, bool) or not isinstance(segments, (int, np.integer)) or segments < 1:
            raise InputError(f"`segments` must be a positive integer, got {segments!r}")
        if segments > MAX_SEGMENTS:
            raise InputError(f"`segments` must be at most {MAX_SEGMENTS}, got {segments}")
        self.M = M = int(segments)
        self.t_nodes = np.linspace(bvp.a, bvp.b, M + 1)
        self.unknown_index = bvp._unknown_index
        self.n_unknowns = len(self.unknown_index)
        self.q_base = np.concatenate([bvp.param_vector, bvp.input_vector])
        if integrator == "cvodes":
            omega = 1.0
        elif step is None:
            omega, _ = bvp.horizon_rates()
        else:
            try:  # only for the note on RK4's stability limit: a given step needs no linearization
                omega, _ = bvp.horizon_rates()
            except InputError:
                omega = 0.0
        h_omega = None if step is not None else h_omega  # a given step wins
        self.jit = jit = jit if jit == "auto" else bool(jit)
        # A given step does not depend on ω_max (only its note does): the flow is the same for every
        # parameter value, as a continuation's points need (their T·f changes ω_max at every one).
        key = (integrator, self.t_nodes.tobytes(), step, rtol, atol, self.unknown_index,
               omega if step is None else None, jit, h_omega)
        self.flow, self.step_note, self.jit_note, self.jit_auto_note, self.compile_report = _flow_for(
            model, key, lambda: make_flow(model, self.t_nodes, integrator, step=step, rtol=rtol, atol=atol,
                                          sens_index=self.unknown_index, omega_max=omega, h_omega=h_omega), jit)
        if step is not None and integrator != "cvodes":
            self.step_note = step_count(integrator, self.t_nodes, step=step, rtol=rtol, atol=atol, omega_max=omega)[2]
        self._bc = bvp.bc_derivatives()
        self._bc_values = bvp.bc_numeric()
        self.n_rows_bc = self._bc.size1_out(0)
        self.size = n * (M + 1) + self.n_unknowns
        # Dense Jacobians for a small system inside casbvp._linear.dense_below (see there); None:
        # as that says, False: sparse whatever it says (a continuation's families slice and border
        # sparse matrices).
        self.dense = dense_for(self.size) if dense is None else bool(dense)
        self._pattern()
        self.build_seconds = time.perf_counter() - started
        self.n_residual_evaluations = 0
        self.n_jacobian_evaluations = 0
        self._last_residual = None

    def at_values(self, values) -> "Transcription":
        """This transcription at other values of fixed parameters the step choice does not depend on
        (those of the conditions only, e.g. a reference orbit's phase plane): the flow map, the
        conditions' functions and the Jacobian's layout are shared."""
        import copy

        other = copy.copy(self)
        other.bvp = self.bvp.at_values(values)
        other.q_base = np.concatenate([other.bvp.param_vector, other.bvp.input_vector])
        other._last_residual = None
        return other

    @property
    def affine(self) -> bool:
        """Whether the shooting equations are affine (see BVP.affine); worked out when first asked."""
        return self.bvp.affine

    # -- packing --------------------------------------------------------------------------------
    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Y = z[: self.n * (self.M + 1)].reshape(self.M + 1, self.n).T
        return Y, z[self.n * (self.M + 1):]

    def pack(self, Y: np.ndarray, p_unknown: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(Y, dtype=float).T.reshape(-1), np.asarray(p_unknown, dtype=float)])

    def q_of(self, p_unknown: np.ndarray) -> np.ndarray:
        q = self.q_base.copy()
        q[list(self.unknown_index)] = p_unknown
        return q

    # -- residual and Jacobian ----------------------------------------------------------------
    def residual(self, z: np.ndarray) -> np.ndarray:
        # The last evaluation is kept: verifying the point a line search has just evaluated is the
        # same computation on the same input, and is not repeated.
        key = z.tobytes()
        if self._last_residual is not None and self._last_residual[0] == key:
            return self._last_residual[1].copy()
        r = self._residual(z)
        self._last_residual = (key, r)
        return r.copy()

    def _residual(self, z: np.ndarray) -> np.ndarray:
        self.n_residual_evaluations += 1
        Y, pu = self.unpack(z)
        q = self.q_of(pu)
        swept = _swept(self.flow, Y[:, :-1], q)
        end = self.flow.propagate(Y[:, :-1], q) if swept is None else swept[0]
        g = self._bc_values(Y[:, 0], Y[:, -1], q[: len(self.bvp.model.param_names)])[0].reshape(-1)
        return np.concatenate([(end - Y[:, 1:]).T.reshape(-1), g])

    def residual_and_jacobian(self, z: np.ndarray, flow=None):
        """Residual and Jacobian at z (sparse; dense where ``self.dense``); with ``flow``, those of
        another flow map on the same segments (not counted, not kept)."""
        other = flow is not None
        Y, pu = self.unpack(z)
        q = self.q_of(pu)
        swept = _swept(flow if other else self.flow, Y[:, :-1], q)
        if swept is None:
            if not other:
                self.n_residual_evaluations += 1
                self.n_jacobian_evaluations += 1
            swept = _sweep(flow if other else self.flow, Y[:, :-1], q)
        end, S = swept
        g, ga, gb, gp = self._bc_values(Y[:, 0], Y[:, -1], q[: len(self.bvp.model.param_names)])
        r = np.concatenate([(end - Y[:, 1:]).T.reshape(-1), g.reshape(-1)])
        data = np.concatenate([
            S.transpose(2, 0, 1).reshape(-1),      # segment blocks, row-major per segment
            self._minus_ones,
            ga.reshape(-1), gb.reshape(-1), gp.reshape(-1),
        ])
        if self.dense:
            J = np.zeros((self.size, self.size))
            J[self._rows, self._cols] = data
        else:
            from scipy.sparse import csc_matrix

            J = csc_matrix((data[self._csc_order], self._csc_indices, self._csc_indptr), shape=(self.size, self.size))
        if other:
            return r, J
        self._blocks_of = (J, S[:, : self.n, :])  # read back by segment_blocks without slicing J
        self._last_residual = (z.tobytes(), r)
        return r.copy(), J

    def _pattern(self):
        layout = jacobian_layout(self.n, self.M, self.n_unknowns, self.n_rows_bc)
        self._rows, self._cols, self._minus_ones, self._csc_order, self._csc_indices, self._csc_indptr = layout

    # -- scaling ------------------------------------------------------------------------------
    def weights(self, z: np.ndarray) -> np.ndarray:
        """Row weights: each defect by 1/(1+|y|) of the node it lands on, each condition by 1/(1+|C_j|)."""
        Y, _ = self.unpack(z)
        return np.concatenate([1.0 / (1.0 + np.abs(Y[:, 1:].T.reshape(-1))), 1.0 / self.bvp._bc_scale])

    def variable_scale(self, z: np.ndarray) -> np.ndarray:
        return 1.0 + np.abs(z)

    # -- guesses ------------------------------------------------------------------------------
    def initial(self, guess) -> np.ndarray:
        """Unknowns from a guess: None/"zeros", a number, a state vector, a (n, M+1) array, a callable
        of t, a previous Solution, "simulate" or ("simulate", free_values)."""
        bvp, n, t = self.bvp, self.n, self.t_nodes
        p_unknown = np.array([bvp.unknowns[name] for name in bvp.unknowns], dtype=float)
        if guess is None or (isinstance(guess, str) and guess == "zeros"):
            Y = np.zeros((n, self.M + 1))
        elif _simulated(guess):
            if isinstance(guess, tuple) and len(guess) != 2:
                raise InputError("a simulated guess is 'simulate' or ('simulate', free_values)")
            free = np.zeros(n) if isinstance(guess, str) else _vector(guess[1], n, "simulate guess")
            if not np.all(np.isfinite(free)):
                raise InputError("free values of the simulated guess must be finite")
            Y = self.simulated_guess(free, p_unknown)
        elif isinstance(guess, str):
            raise InputError(f"unknown guess {guess!r}; expected 'zeros', 'simulate', a number, an array, a callable or a Solution")
        elif hasattr(guess, "y_nodes") and callable(guess):
            nodes = getattr(guess, "t_nodes", None)
            if nodes is not None and np.shape(nodes) == t.shape and np.array_equal(nodes, t):
                # A solution on these very nodes (a refined step starts from the last one): its node
                # states, not a re-integration of every segment from them.
                Y = np.array(guess.y_nodes, dtype=float)
            else:
                Y = np.asarray(guess(t), dtype=float)
            known = getattr(guess, "params", {})
            p_unknown = np.array([known.get(name, bvp.unknowns[name]) for name in bvp.unknowns], dtype=float)
        elif callable(guess):
            values = np.asarray(guess(t), dtype=float)
            if values.shape == (n, t.size):
                Y = values
            else:
                Y = np.column_stack([_vector(guess(ti), n, "guess(t)") for ti in t])
        elif isinstance(guess, (dict, set)):
            raise InputError(f"guess must be 'zeros', 'simulate', a number, an array, a callable or a Solution, got {type(guess).__name__}")
        else:
            try:
                array = np.asarray(guess, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"guess must be 'zeros', 'simulate', a number, an array, a callable or a Solution, got {guess!r}") from None
            if array.ndim == 0:
                Y = np.full((n, self.M + 1), float(array))
            elif array.shape == (n,):
                Y = np.tile(array[:, None], (1, self.M + 1))
            elif array.shape == (n, self.M + 1):
                Y = array.copy()
            else:
                raise InputError(f"guess array must have shape ({n},) or ({n}, {self.M + 1}), got {array.shape}")
        if Y.shape != (n, self.M + 1):
            raise InputError(f"guess must give {n} states at {self.M + 1} nodes, got shape {Y.shape}")
        if not (np.all(np.isfinite(Y)) or _simulated(guess)) or not np.all(np.isfinite(p_unknown)):
            raise InputError("guess contains NaN or Inf values; expected finite numbers")
        return self.pack(Y, p_unknown)

    def simulated_guess(self, free: np.ndarray, p_unknown: np.ndarray) -> np.ndarray:
        """Node states of the IVP from y(a): the conditions at a, completed by ``free``."""
        from ..bc import LinearBC

        bc = self.bvp.bc
        y0 = bc.state_at_a(free) if isinstance(bc, LinearBC) else free.astype(float)
        return simulate_nodes(self.flow, y0, self.q_of(p_unknown))


def _simulated(guess) -> bool:
    return (isinstance(guess, str) and guess == "simulate") or (isinstance(guess, tuple) and bool(guess) and guess[0] == "simulate")


def simulate_nodes(flow, y0: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Node states of the IVP from ``y0`` with the flow map, segment after segment."""
    return simulate_nodes_until(flow, y0, q, None)[0]


def simulate_nodes_until(flow, y0: np.ndarray, q: np.ndarray, deadline: float | None) -> tuple[np.ndarray, int | None]:
    """:func:`simulate_nodes` that starts no segment past ``deadline`` (a ``time.perf_counter()``
    value): the node states (NaN from where it stopped) and the index of the first node not
    computed for the deadline (None when it was not reached)."""
    M, n = flow.n_segments, flow.n
    Y = np.empty((n, M + 1))
    Y[:, 0] = y0
    for i in range(M):
        if expired(deadline):
            Y[:, i + 1:] = np.nan
            return Y, i + 1
        Y[:, i + 1] = flow.propagate_one(Y[:, i], i, q)
        if not np.all(np.isfinite(Y[:, i + 1])):
            Y[:, i + 1:] = np.nan
            break
    return Y, None


def _vector(value, n: int, what: str) -> np.ndarray:
    array = np.asarray(value, dtype=float).reshape(-1)
    if array.shape != (n,):
        raise InputError(f"{what} must have {n} entries (one per state), got {array.size}")
    return array


def verify(tr: Transcription, z: np.ndarray) -> dict:
    """casbvp's own check of a candidate: scaled continuity defects and condition rows.

    Recomputed from the node states with the flow map of the integrator the solve used, whatever
    method produced them.
    """
    r = tr.residual(z)
    scaled = np.abs(r * tr.weights(z))
    n, M = tr.n, tr.M
    continuity = scaled[: n * M].reshape(M, n).max(axis=1) if M else np.zeros(0)
    conditions = scaled[n * M:]
    finite = bool(np.all(np.isfinite(scaled)))
    maximum = float(np.max(scaled)) if finite else math.inf
    return {"continuity": continuity, "conditions": conditions, "max": maximum, "finite": finite}


def factorize(tr: Transcription, z: np.ndarray, with_jacobian: bool = False):
    """LU factors of the shooting Jacobian at z, or None when it is singular (with the Jacobian
    itself, or None when not finite, if asked)."""
    _, J = tr.residual_and_jacobian(z)
    if not all_finite(J):
        return (None, None) if with_jacobian else None
    try:
        lu = factor(J)
    except RuntimeError:
        lu = None
    return (lu, J) if with_jacobian else lu


def _sweep_key(Y0: np.ndarray, q: np.ndarray) -> tuple[bytes, bytes]:
    return np.ascontiguousarray(Y0).tobytes(), np.ascontiguousarray(q).tobytes()


def _swept(flow, Y0: np.ndarray, q: np.ndarray):
    """(end states, sensitivities) of the flow's last sensitivity sweep if it started from these
    very node states and parameters, else None.  The sweep is kept on the flow, which the
    transcriptions of one discretization share: a continuation renews its phase condition (a new
    transcription, the same flow) between the corrector's last Jacobian at a point and the
    tangent, the error estimate and the multipliers there, which all need that same sweep."""
    last = flow.__dict__.get("_last_sweep")
    if last is not None and last[0] == _sweep_key(Y0, q):
        return last[1], last[2]
    return None


def _sweep(flow, Y0: np.ndarray, q: np.ndarray):
    end, S = flow.sensitivities(Y0, q)
    flow.__dict__["_last_sweep"] = (_sweep_key(Y0, q), end, S)
    return end, S


def forget_sweep(flow) -> None:
    """Drop the sweep the flow keeps (see _swept): a later solve from the same nodes computes it
    again, as a solve of any other problem would (the benchmarks time repeats that way)."""
    flow.__dict__.pop("_last_sweep", None)


def segment_blocks(tr: Transcription, J) -> np.ndarray:
    """The segments' state sensitivity matrices S_i, shape (n, n, M), read off the shooting Jacobian."""
    cached = getattr(tr, "_blocks_of", None)
    if cached is not None and cached[0] is J:
        return cached[1]
    n, M = tr.n, tr.M
    if isinstance(J, np.ndarray):
        return np.stack([J[i * n:(i + 1) * n, i * n:(i + 1) * n] for i in range(M)], axis=2)
    J = J.tocsr()
    return np.stack([J[i * n:(i + 1) * n, i * n:(i + 1) * n].toarray() for i in range(M)], axis=2)


def conditioning(tr: Transcription, z: np.ndarray, lu=None, J=None, scale=None) -> float:
    """Estimate of ||(W J D)^-1||_inf: how much a perturbation of the discrete equations -- of the
    conditions, or of the flow map over a segment -- is amplified into the relative error of the
    returned node states and unknowns.

    With ``scale`` (each state's largest |value| along the trajectory, see
    ``accuracy.state_scales``) the perturbations and errors are measured as the project measures
    errors: each state's relative to its own largest value, so a continuity row of state k is
    perturbed by up to its scale, a condition row by up to 1 + |C_j|, and unknowns relative to
    1 + |p|.  (Without it: the success test's weights, D = diag(1 + |z|), which call a
    near-singular problem whose solution is large well conditioned.)  Hager's estimator (as in
    LAPACK's xLACON, deterministic) from a few solves with the LU factors.
    """
    try:
        if lu is None:
            if J is None:
                _, J = tr.residual_and_jacobian(z)
            lu = factor(J)
        if scale is None:
            w = tr.weights(z)
            d = tr.variable_scale(z)
        else:
            _, pu = tr.unpack(z)
            node = np.tile(np.asarray(scale, dtype=float), tr.M + 1)
            d = np.concatenate([node, 1.0 + np.abs(pu)])
            w = 1.0 / np.concatenate([node[tr.n:], tr.bvp._bc_scale])
        # X = (W J D)^-1 = D^-1 J^-1 W^-1 and ||X||_inf = ||X^T||_1: estimate the 1-norm of X^T.
        # (Overflow on a blown-up solution is an infinite conditioning, said below, not a warning.)
        with np.errstate(all="ignore"):
            value = _hager_one_norm(lambda x: lu.solve(x / d, trans="T") / w, lambda x: lu.solve(x / w) / d, tr.size)
    except (RuntimeError, ValueError, np.linalg.LinAlgError):
        return math.inf
    return value if math.isfinite(value) else math.inf


def _hager_one_norm(apply, apply_transpose, size: int, iterations: int = 5) -> float:
    """Lower estimate of ||A||_1 from products with A and A^T (Hager 1984, Higham 1988)."""
    x = np.full(size, 1.0 / size)
    estimate = 0.0
    last = -1
    for _ in range(iterations):
        y = apply(x)
        estimate = float(np.sum(np.abs(y)))
        xi = np.where(y >= 0, 1.0, -1.0)
        g = apply_transpose(xi)
        j = int(np.argmax(np.abs(g)))
        if j == last or np.abs(g[j]) <= g @ x:
            break
        x = np.zeros(size)
        x[j] = 1.0
        last = j
    # Higham's safeguard: an alternating vector catches matrices the iteration underestimates.
    i = np.arange(size)
    alternating = np.where(i % 2, -1.0, 1.0) * (1.0 + i / max(size - 1, 1))
    return max(estimate, 2.0 * float(np.sum(np.abs(apply(alternating)))) / (3.0 * size))
