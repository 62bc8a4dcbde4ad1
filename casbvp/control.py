"""Optimal control of self-excited vibration by multiple shooting and IPOPT, and its LQR baseline.

A control problem is a model with inputs, a horizon ``[a, b]``, conditions ``A·y(a) + B·y(b) = C``
(any number of rows: fixed initial values, terminal values, or mixed-time rows), bounds on the
inputs and states, and an objective:

* ``"quadratic"``: ``∫ (yᵀQy + uᵀRu) dt + y(b)ᵀ P y(b)``;
* ``"min-time"``: the shortest horizon (at most ``b - a``) that meets the conditions;
* ``"min-peak"``: the smallest ``max |u|``.

The input is piecewise constant or piecewise linear on a uniform grid of ``intervals``; on each
interval the model is integrated by ``substeps`` RK4 steps, the cost integrand by the same steps
(a quadrature state), so objective and constraints are exact functions of the grid values and
IPOPT gets exact derivatives by AD.

What is reported is checked twice: casbvp recomputes the continuity defects and condition rows from
the returned grid values (scaled as for every BVP: by ``1 + |y|``, rows by ``1 + |C|``), and then
re-simulates the model under the piecewise input with DOP853 (rtol 1e-11), independently of the
RK4 grid.  ``y_end`` and the cost reported first are the re-simulation's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import casadi as ca
import numpy as np

from ._time_limit import deadline_of, describe, expired, left
from .bc import LinearBC
from .errors import InputError, SolveError
from .models import Model
from .solution import Solution, Status, _json_float, _jsonable

OBJECTIVES = ("quadratic", "min-time", "min-peak")
INPUT_SHAPES = ("constant", "linear")
RESIMULATION_RTOL = 1e-11
RESIMULATION_ATOL = 1e-13
_IPOPT_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_IPOPT_TIME_LIMIT = "Maximum_WallTime_Exceeded"
# IPOPT iterations of an optimal-control solve by default: the bundled problems converge in tens to a
# few hundred; the cap (at most MAX_ITER, as every casbvp solve) comes from casbvp.solvers.
CONTROL_MAX_ITER = 1000


# -- the problem ------------------------------------------------------------------------------------
class ControlProblem:
    """An optimal-control problem on a model with inputs (validated on construction).

    Parameters
    ----------
    model : Model
        Must have at least one input (``chain(..., inputs=[1, 2])`` or ``Model(..., inputs=["u"])``).
    interval : (a, b)
        Horizon in s; for ``"min-time"`` the longest horizon allowed.
    initial, terminal : mapping of state name -> value, optional
        Fixed values at ``a`` and at ``b``.
    bc : LinearBC, optional
        Further mixed-time rows ``A·y(a) + B·y(b) = C`` (any number), stacked after the named values.
    umax : float or mapping of input name -> float, optional
        Symmetric bounds ``|u| <= umax``; ``bounds`` gives (lower, upper) pairs instead.
    Q, R : number, sequence (diagonal) or matrix, optional
        State and input weights of ``∫ (yᵀQy + uᵀRu) dt``; default identity.
    terminal_cost : None, "lqr", number, sequence or matrix
        ``P`` of the terminal cost ``y(b)ᵀ P y(b)``; ``"lqr"`` is the Riccati solution of the
        linearization at rest (the infinite-horizon cost to go of LQR).
    objective : {"quadratic", "min-time", "min-peak"}
    state_bounds : mapping of state name -> (lower, upper), optional
        Bounds at every grid point (``None`` for an open side).
    params : mapping, optional
        Model parameter overrides.
    """

    def __init__(self, model: Model, interval, *, initial=None, terminal=None, bc: LinearBC | None = None,
                 umax=None, bounds=None, Q=None, R=None, terminal_cost=None, objective: str = "quadratic",
                 state_bounds=None, params=None, title: str | None = None):
        if not isinstance(model, Model):
            raise InputError(f"`model` must be a casbvp Model, got {type(model).__name__}")
        if not model.inputs:
            raise InputError(f"the model {model.name!r} has no inputs: give it actuators "
                             "(chain(..., inputs=[1]) or Model(..., inputs=['u']))")
        self._given = dict(model=model, interval=interval, initial=initial, terminal=terminal, bc=bc, umax=umax,
                           bounds=bounds, Q=Q, R=R, terminal_cost=terminal_cost, objective=objective,
                           state_bounds=state_bounds, params=params, title=title)
        self.model = model
        try:
            a, b = (float(v) for v in interval)
        except (TypeError, ValueError):
            raise InputError(f"`interval` must be two numbers (a, b), got {interval!r}") from None
        if not (math.isfinite(a) and math.isfinite(b) and b > a):
            raise InputError(f"`interval` must satisfy a < b (finite), got ({a}, {b})")
        self.a, self.b = a, b
        self.params = dict(zip(model.param_names, model.param_values(params).tolist()))
        self.p = model.param_values(params)
        if objective not in OBJECTIVES:
            raise InputError(f"`objective` must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
        self.objective = objective
        n, m = model.n_states, len(model.inputs)
        self.initial = _named(model, initial, "initial")
        self.terminal = _named(model, terminal, "terminal")
        self.bc = _stack_conditions(model, self.initial, self.terminal, bc)
        self.lower, self.upper = _input_bounds(model, umax, bounds)
        self.state_lower, self.state_upper = _state_bounds(model, state_bounds)
        self.Q = _weight(Q, n, "Q", positive_definite=False)
        self.R = _weight(R, m, "R", positive_definite=objective == "quadratic")
        self.terminal_cost_spec = terminal_cost
        if terminal_cost is None:
            self.P = np.zeros((n, n))
        elif isinstance(terminal_cost, str):
            if terminal_cost != "lqr":
                raise InputError(f"`terminal_cost` must be 'lqr', a number, a diagonal or a matrix, got {terminal_cost!r}")
            self.P = linearization_lqr(self)["P"]
        else:
            self.P = _weight(terminal_cost, n, "terminal_cost", positive_definite=False)
        if objective == "min-time":
            if not np.all(np.isfinite(self.lower)) or not np.all(np.isfinite(self.upper)):
                raise InputError("a minimum-time problem needs finite bounds on every input (umax or bounds)")
            if not np.any(self.bc.B != 0):
                raise InputError("a minimum-time problem needs conditions at the end (terminal values or B rows)")
        self.title = title or f"{model.name}: optimal control over [{a:g}, {b:g}] s"

    @property
    def horizon(self) -> float:
        return self.b - self.a

    def replace(self, **changes) -> "ControlProblem":
        """A copy with some constructor arguments changed (``horizon=`` sets b = a + horizon;
        ``umax=`` or ``bounds=`` replaces whichever of the two was given)."""
        given = dict(self._given)
        if "horizon" in changes:
            horizon = changes.pop("horizon")
            given["interval"] = (self.a, self.a + float(horizon))
        if "umax" in changes:
            given["bounds"] = None
        if "bounds" in changes:
            given["umax"] = None
        given.update(changes)
        return ControlProblem(**given)

    def state_at_a(self) -> np.ndarray | None:
        """y(a) when the conditions fix every state at a, else None."""
        rows = self.bc.rows_at_a()
        if rows.size and np.linalg.matrix_rank(self.bc.A[rows]) == self.model.n_states:
            return np.linalg.lstsq(self.bc.A[rows], self.bc.C[rows], rcond=None)[0]
        return None

    def __repr__(self):
        return (f"ControlProblem({self.model.name!r}, interval=({self.a:g}, {self.b:g}), objective={self.objective!r}, "
                f"inputs={list(self.model.inputs)}, bounds={list(zip(self.lower.tolist(), self.upper.tolist()))})")


def _named(model, values, what):
    if values is None:
        return {}
    if not isinstance(values, Mapping):
        raise InputError(f"`{what}` must be a mapping of state name -> value, got {type(values).__name__}")
    out = {}
    for name, value in values.items():
        state = model.states[model.state_index(name)]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
            raise InputError(f"`{what}` value of {name!r} must be a finite number, got {value!r}")
        out[state] = float(value)
    return out


def _stack_conditions(model, initial, terminal, bc):
    n = model.n_states
    A_rows, B_rows, C = [], [], []
    for values, at_a in ((initial, True), (terminal, False)):
        for name, value in values.items():
            row = np.zeros(n)
            row[model.state_index(name)] = 1.0
            A_rows.append(row if at_a else np.zeros(n))
            B_rows.append(np.zeros(n) if at_a else row)
            C.append(value)
    if bc is not None:
        if not isinstance(bc, LinearBC):
            raise InputError(f"`bc` must be a LinearBC (A·y(a) + B·y(b) = C), got {type(bc).__name__}")
        bc.check_states(n)
        A_rows += list(bc.A)
        B_rows += list(bc.B)
        C += list(bc.C)
    if not C:
        raise InputError("a control problem needs conditions: `initial`, `terminal` or `bc` rows")
    if len(C) > 2 * n:
        raise InputError(f"at most {2 * n} independent conditions fit {n} states at two times, got {len(C)}")
    return LinearBC(np.array(A_rows), np.array(B_rows), np.array(C))


def _input_bounds(model, umax, bounds):
    m = len(model.inputs)
    lower, upper = -np.inf * np.ones(m), np.inf * np.ones(m)
    if umax is not None and bounds is not None:
        raise InputError("give either `umax` or `bounds`, not both")
    if umax is not None:
        values = umax if isinstance(umax, Mapping) else {name: umax for name in model.inputs}
        for name, value in values.items():
            i = _input_index(model, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not value >= 0:
                raise InputError(f"`umax` of {name!r} must be a non-negative number, got {value!r}")
            lower[i], upper[i] = -float(value), float(value)
    for name, pair in dict(bounds or {}).items():
        i = _input_index(model, name)
        lo, hi = _pair(pair, f"bounds of input {name!r}")
        lower[i], upper[i] = lo, hi
    return lower, upper


def _state_bounds(model, state_bounds):
    n = model.n_states
    lower, upper = -np.inf * np.ones(n), np.inf * np.ones(n)
    for name, pair in dict(state_bounds or {}).items():
        i = model.state_index(name)
        lower[i], upper[i] = _pair(pair, f"state_bounds of {name!r}")
    return lower, upper


def _pair(pair, what):
    try:
        lo, hi = pair
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a pair (lower, upper), got {pair!r}") from None
    lo = -math.inf if lo is None else float(lo)
    hi = math.inf if hi is None else float(hi)
    if math.isnan(lo) or math.isnan(hi) or lo > hi:
        raise InputError(f"{what} must satisfy lower <= upper, got ({lo}, {hi})")
    return lo, hi


def _input_index(model, name):
    if name not in model.inputs:
        raise InputError(f"unknown input {name!r}; expected one of: {', '.join(model.inputs)}")
    return model.inputs.index(name)


def _weight(value, size, name, *, positive_definite):
    if value is None:
        W = np.eye(size)
    else:
        try:
            W = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"`{name}` must be a number, a diagonal or a matrix, got {value!r}") from None
        if W.ndim == 0:
            W = float(W) * np.eye(size)
        elif W.ndim == 1:
            if W.size != size:
                raise InputError(f"`{name}` as a diagonal must have {size} entries, got {W.size}")
            W = np.diag(W)
        elif W.shape != (size, size):
            raise InputError(f"`{name}` must have shape ({size}, {size}), got {W.shape}")
    if not np.all(np.isfinite(W)):
        raise InputError(f"`{name}` must be finite")
    if not np.allclose(W, W.T, rtol=1e-12, atol=1e-14):
        raise InputError(f"`{name}` must be symmetric")
    smallest = float(np.min(np.linalg.eigvalsh(W))) if size else 0.0
    scale = max(1.0, float(np.max(np.abs(W)))) if size else 1.0
    if positive_definite and not smallest > 1e-12 * scale:
        raise InputError(f"`{name}` must be positive definite (smallest eigenvalue {smallest:g})")
    if smallest < -1e-12 * scale:
        raise InputError(f"`{name}` must be positive semidefinite (smallest eigenvalue {smallest:g})")
    return W


# -- the transcription ----------------------------------------------------------------------------------
def check_grid(intervals, substeps, control) -> None:
    """Refuse a grid that cannot be built, before any work."""
    if isinstance(intervals, bool) or not isinstance(intervals, (int, np.integer)) or intervals < 1:
        raise InputError(f"`intervals` must be a positive integer, got {intervals!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise InputError(f"`substeps` must be a positive integer, got {substeps!r}")
    # The same bounds as a BVP's shooting grid: every interval and RK4 substep is part of the NLP.
    from .integrators import MAX_TOTAL_STEPS
    from .solvers.shooting import MAX_SEGMENTS

    if intervals > MAX_SEGMENTS:
        raise InputError(f"`intervals` must be at most {MAX_SEGMENTS}, got {intervals}")
    if intervals * substeps > MAX_TOTAL_STEPS:
        raise InputError(f"`intervals` × `substeps` = {intervals * substeps:.3g} RK4 steps; at most "
                         f"{MAX_TOTAL_STEPS:.0e} are allowed")
    if control not in INPUT_SHAPES:
        raise InputError(f"`control` must be one of {', '.join(INPUT_SHAPES)}, got {control!r}")


class _Grid:
    """The multiple-shooting NLP of one problem on one grid."""

    def __init__(self, problem: ControlProblem, intervals: int, substeps: int, control: str):
        check_grid(intervals, substeps, control)
        self.problem, self.N, self.substeps, self.control = problem, int(intervals), int(substeps), control
        model = problem.model
        self.n, self.m = model.n_states, len(model.inputs)
        self.n_u = self.N if control == "constant" else self.N + 1
        self.interval = self._interval_function()
        self.mapped = self.interval.map(self.N)

    def _interval_function(self) -> ca.Function:
        """(y, u_start, u_end, t_start, h) -> (y_end, ∫ yᵀQy + uᵀRu over the interval): RK4 substeps."""
        model, problem = self.problem.model, self.problem
        n, m = self.n, self.m
        y0, u0, u1 = ca.SX.sym("y", n), ca.SX.sym("u0", m), ca.SX.sym("u1", m)
        t0, h = ca.SX.sym("t0"), ca.SX.sym("h")
        p = ca.DM(problem.p)
        Q, R = ca.DM(problem.Q), ca.DM(problem.R)
        linear = self.control == "linear"

        def u_at(s):  # s in [0, 1] across the interval
            return u0 + s * (u1 - u0) if linear else u0

        def augmented(s, y):
            u = u_at(s)
            f = model.rhs_function(t0 + s * h, y, p, u)
            return f, ca.bilin(Q, y, y) + ca.bilin(R, u, u)

        y, cost = y0, 0
        ds = 1.0 / self.substeps
        for k in range(self.substeps):
            s = k * ds
            k1, l1 = augmented(s, y)
            k2, l2 = augmented(s + ds / 2, y + h * ds / 2 * k1)
            k3, l3 = augmented(s + ds / 2, y + h * ds / 2 * k2)
            k4, l4 = augmented(s + ds, y + h * ds * k3)
            y = y + h * ds / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            cost = cost + h * ds / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
        return ca.Function("control_interval", [y0, u0, u1, t0, h], [y, cost])

    # layout of z: vec(Y) (n x N+1), vec(U) (m x n_u), [T], [peak]
    @property
    def size(self) -> int:
        return self.n * (self.N + 1) + self.m * self.n_u + (self.problem.objective == "min-time") \
            + (self.problem.objective == "min-peak")

    def split(self, z):
        n, m, N = self.n, self.m, self.N
        i = n * (N + 1)
        Y = ca.reshape(z[:i], n, N + 1) if isinstance(z, ca.MX) else np.reshape(z[:i], (n, N + 1), order="F")
        j = i + m * self.n_u
        U = ca.reshape(z[i:j], m, self.n_u) if isinstance(z, ca.MX) else np.reshape(z[i:j], (m, self.n_u), order="F")
        T = z[j] if self.problem.objective == "min-time" else self.problem.horizon
        return Y, U, T

    def u_ends(self, U):
        """(u at the start, u at the end) of every interval."""
        if self.control == "constant":
            return U, U
        return U[:, :-1], U[:, 1:]

    def evaluate(self, Y, U, T):
        """(interval end states, interval costs) for numbers or MX."""
        h = T / self.N
        starts = self.problem.a + h * np.arange(self.N)[None, :] if not isinstance(T, ca.MX) else \
            self.problem.a + h * ca.DM(np.arange(self.N)[None, :])
        u0, u1 = self.u_ends(U)
        end, cost = self.mapped(Y[:, :-1], u0, u1, starts, h)
        return end, cost

    def nlp(self):
        problem = self.problem
        z = ca.MX.sym("z", self.size)
        Y, U, T = self.split(z)
        end, cost = self.evaluate(Y, U, T)
        bc = problem.bc
        g = [ca.vec(end - Y[:, 1:]), ca.mtimes(ca.DM(bc.A), Y[:, 0]) + ca.mtimes(ca.DM(bc.B), Y[:, -1]) - ca.DM(bc.C)]
        lbg = [np.zeros(self.n * self.N + bc.n_rows)]
        ubg = [np.zeros(self.n * self.N + bc.n_rows)]
        if problem.objective == "quadratic":
            f = ca.sum2(cost) + ca.bilin(ca.DM(problem.P), Y[:, -1], Y[:, -1])
        elif problem.objective == "min-time":
            f = T
        else:
            peak = z[-1]
            g += [ca.vec(U) - peak, -ca.vec(U) - peak]
            lbg += [-np.inf * np.ones(2 * U.numel())]
            ubg += [np.zeros(2 * U.numel())]
            f = peak
        return {"x": z, "f": f, "g": ca.vertcat(*g)}, np.concatenate(lbg), np.concatenate(ubg)

    def variable_bounds(self):
        problem = self.problem
        lbx = np.concatenate([np.tile(problem.state_lower, self.N + 1), np.tile(problem.lower, self.n_u)])
        ubx = np.concatenate([np.tile(problem.state_upper, self.N + 1), np.tile(problem.upper, self.n_u)])
        if problem.objective == "min-time":
            lbx, ubx = np.append(lbx, 1e-6 * problem.horizon), np.append(ubx, problem.horizon)
        if problem.objective == "min-peak":
            top = float(np.max(np.maximum(np.abs(problem.lower), np.abs(problem.upper))))
            lbx, ubx = np.append(lbx, 0.0), np.append(ubx, top)
        return lbx, ubx

    def times(self, T) -> np.ndarray:
        return self.problem.a + np.linspace(0.0, T, self.N + 1)

    def pack(self, Y, U, T, peak=None) -> np.ndarray:
        parts = [np.asarray(Y, float).reshape(-1, order="F"), np.asarray(U, float).reshape(-1, order="F")]
        if self.problem.objective == "min-time":
            parts.append([T])
        if self.problem.objective == "min-peak":
            parts.append([np.max(np.abs(U)) if peak is None else peak])
        return np.concatenate(parts)


# -- solving ------------------------------------------------------------------------------------------------
def optimal_control(problem: ControlProblem, *, intervals: int = 200, substeps: int = 4, control: str = "constant",
                    guess=None, tol: float = 1e-9, terminal_tol: float = 1e-6, max_iter: int = CONTROL_MAX_ITER,
                    ipopt_options=None, verbose: bool = False, throw: bool = False,
                    time_limit: float | None = None, deadline: float | None = None) -> "ControlSolution":
    """Solve an optimal-control problem by multiple shooting and IPOPT.

    Parameters
    ----------
    problem : ControlProblem
    intervals : int
        Number of control intervals (the input grid and the shooting nodes).
    substeps : int
        RK4 steps per interval (state and cost).
    control : {"constant", "linear"}
        Piecewise constant input (one value per interval) or piecewise linear (values at the nodes).
    guess : ControlSolution, LQRBaseline or None
        Warm start: its states and input are sampled on this grid (states at the nodes, input at
        the interval starts or at the nodes).  Default: states linear between the known end values,
        input zero.
    tol : float
        casbvp's success tolerance on the recomputed, scaled defects and condition rows.
    terminal_tol : float
        Largest scaled condition row allowed for the re-simulated trajectory (y(a) from the solution,
        y(b) from DOP853 under the computed input).
    max_iter : int
        IPOPT's iteration limit (default 1000, at most 10 000).
    ipopt_options : mapping, optional
        Passed to IPOPT as ``ipopt.<key>``; reported with the result.
    time_limit : float, optional
        A wall-clock limit in seconds, IPOPT's ``max_wall_time`` (checked between its
        iterations): the status is then ``TIME_LIMIT`` and IPOPT's last point is kept.
        ``deadline``: the same as a ``time.perf_counter()`` value (the earlier applies), for a
        caller whose own limit covers this solve.

    Returns
    -------
    ControlSolution
        ``success`` only when IPOPT converged, casbvp's recomputed residuals are within ``tol`` and the
        re-simulation meets the conditions within ``terminal_tol``.
    """
    started = time.perf_counter()
    if not isinstance(problem, ControlProblem):
        raise InputError(f"`problem` must be a ControlProblem, got {type(problem).__name__}")
    for name, value in (("tol", tol), ("terminal_tol", terminal_tol)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise InputError(f"`{name}` must be a positive number, got {value!r}")
    from .solvers import check_max_iter

    max_iter = check_max_iter(max_iter)
    deadline = deadline_of(time_limit, deadline, started)
    grid = _Grid(problem, intervals, substeps, control)
    raw = _solve_nlp(grid, guess, tol, max_iter, ipopt_options, verbose, deadline)
    solution = _finish(grid, raw, tol, terminal_tol, started, time_limit)
    if throw and not solution.success:
        raise SolveError(solution)
    return solution


def _solve_nlp(grid: _Grid, guess, tol, max_iter, ipopt_options, verbose, deadline=None):
    nlp, lbg, ubg = grid.nlp()
    backend = {"tol": tol * 1e-1, "constr_viol_tol": tol * 1e-2, "max_iter": int(max_iter)}
    if deadline is not None:
        backend["max_wall_time"] = left(deadline)
    backend.update(dict(ipopt_options or {}))
    options = {"ipopt.print_level": 5 if verbose else 0, "print_time": False, "ipopt.sb": "yes",
               "error_on_fail": False, "show_eval_warnings": False}
    for key, value in backend.items():
        options[f"ipopt.{key}"] = value
    lbx, ubx = grid.variable_bounds()
    z0 = np.clip(_initial_point(grid, guess), lbx, ubx)
    duals = _duals_for(grid, guess, lbg.size)
    if duals is not None:
        # Same grid and objective: a primal-dual warm start, so IPOPT resumes near its last barrier
        # parameter instead of pushing the point back into the interior and starting over.
        for key, value in (("warm_start_init_point", "yes"), ("warm_start_bound_push", 1e-9),
                           ("warm_start_slack_bound_push", 1e-9), ("warm_start_mult_bound_push", 1e-9),
                           ("mu_init", 1e-8)):
            options.setdefault(f"ipopt.{key}", value)
    solver = ca.nlpsol("casbvp_control", "ipopt", nlp, options)
    started = time.perf_counter()
    arguments = dict(x0=z0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    if duals is not None:
        arguments.update(lam_x0=duals[0], lam_g0=duals[1])
    out = solver(**arguments)
    stats = solver.stats()
    return {"z": np.array(out["x"]).reshape(-1), "lam_x": np.array(out["lam_x"]).reshape(-1),
            "lam_g": np.array(out["lam_g"]).reshape(-1), "g": np.array(out["g"]).reshape(-1), "lbg": lbg, "ubg": ubg,
            "f": float(out["f"]), "return_status": str(stats.get("return_status", "unknown")),
            "iterations": int(stats.get("iter_count", 0)), "seconds": time.perf_counter() - started,
            "options": {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in backend.items()},
            "lbx": lbx, "ubx": ubx}


def _duals_for(grid: _Grid, guess, n_g: int):
    """The multipliers of a ControlSolution on the same grid, objective and bounds' layout, else None."""
    duals = getattr(guess, "_duals", None)
    if duals is None:
        return None
    other = guess.grid
    mine, theirs = grid.problem, other.problem
    same = (other.N == grid.N and other.control == grid.control and other.size == grid.size
            and theirs.objective == mine.objective and duals[1].size == n_g
            and all(np.array_equal(getattr(theirs, k), getattr(mine, k))
                    for k in ("lower", "upper", "state_lower", "state_upper", "Q", "R", "P", "p"))
            and all(np.array_equal(getattr(theirs.bc, k), getattr(mine.bc, k)) for k in ("A", "B", "C"))
            and (theirs.a, theirs.b) == (mine.a, mine.b))
    # Multipliers of another problem would start IPOPT near the wrong barrier path (measured: 111
    # iterations against 15 cold for a changed initial state); only the primal guess is used then.
    return duals if same else None


def _initial_point(grid: _Grid, guess) -> np.ndarray:
    problem = grid.problem
    if guess is None:
        ya = problem.bc.state_at_a(np.zeros(grid.n))
        yb = ya.copy()
        for name, value in problem.terminal.items():
            yb[problem.model.state_index(name)] = value
        Y = ya[:, None] + (yb - ya)[:, None] * np.linspace(0.0, 1.0, grid.N + 1)[None, :]
        return grid.pack(Y, np.zeros((grid.m, grid.n_u)), problem.horizon)
    if not (callable(guess) and hasattr(guess, "u")):
        raise InputError(f"`guess` must be a ControlSolution or an LQRBaseline, got {type(guess).__name__}")
    T = min(float(getattr(guess, "horizon", problem.horizon)), problem.horizon)
    t = grid.times(T)
    t_u = t[:-1] if grid.control == "constant" else t
    inside = np.clip(t, guess.a, guess.b)
    Y = np.asarray(guess(inside), dtype=float)
    U = np.asarray(guess.u(np.clip(t_u, guess.a, guess.b)), dtype=float)
    if Y.shape != (grid.n, grid.N + 1) or U.shape != (grid.m, t_u.size):
        raise InputError(f"`guess` gives {Y.shape[0]} state(s) and {U.shape[0] if U.ndim else 0} input(s); this "
                         f"problem's model has {grid.n} and {grid.m}")
    if not np.all(np.isfinite(Y)) or not np.all(np.isfinite(U)):
        raise InputError("`guess` does not give finite states and inputs on this problem's grid")
    return grid.pack(Y, U, T)


def _finish(grid: _Grid, raw: dict, tol: float, terminal_tol: float, started: float,
            time_limit: float | None = None) -> "ControlSolution":
    problem = grid.problem
    z = raw["z"]
    Y, U, T = grid.split(z)
    T = float(T)
    # IPOPT may relax bounds by ~1e-8; the reported input is the one that respects them exactly,
    # and the residuals below are recomputed with it.
    U = np.clip(U, problem.lower[:, None], problem.upper[:, None])
    residuals = _grid_residuals(grid, Y, U, T)
    backend_status = raw["return_status"]
    finite = bool(np.all(np.isfinite(z)))
    t_nodes = grid.times(T)
    resim = _resimulate(problem, grid, t_nodes, Y[:, 0], U) if finite else None
    multipliers = _multiplier_check(grid, raw, z)
    cost_nlp = raw["f"] if problem.objective == "quadratic" else _quadratic_cost(grid, Y, U, T)
    if not finite:
        status, detail = Status.NON_FINITE, "IPOPT returned NaN or Inf"
    elif backend_status == "Infeasible_Problem_Detected":
        status = Status.INFEASIBLE
        detail = (f"IPOPT: locally infeasible (constraint violation {residuals['max']:.2e} at its last point) with "
                  f"{_bounds_text(problem)} on {grid.N} intervals")
    elif backend_status == _IPOPT_TIME_LIMIT:
        status = Status.TIME_LIMIT
        detail = (f"IPOPT was stopped by {describe(time_limit)} after {raw['iterations']} iterations (scaled residual "
                  f"{residuals['max']:.2e})")
    elif backend_status not in _IPOPT_SUCCESS:
        status = Status.MAX_ITERATIONS if backend_status == "Maximum_Iterations_Exceeded" else Status.BACKEND_FAILED
        detail = f"IPOPT: {backend_status} (scaled residual {residuals['max']:.2e})"
    elif not residuals["max"] <= tol:
        status = Status.RESIDUAL_ABOVE_TOL
        detail = f"IPOPT: {backend_status}, but casbvp's recomputed residual is {residuals['max']:.2e} > tol {tol:g}"
    elif not resim["finite"]:
        status = Status.RESIMULATION_MISMATCH
        detail = (f"the DOP853 re-simulation under the computed input fails on the interval starting at t = "
                  f"{resim['failed_at']:g} s (the grid's RK4 solution does not carry over to the model)")
    elif not resim["conditions"] <= terminal_tol:
        status = Status.RESIMULATION_MISMATCH
        detail = (f"the DOP853 re-simulation misses the conditions by {resim['conditions']:.2e} > terminal_tol "
                  f"{terminal_tol:g} ({grid.N} intervals x {grid.substeps} RK4 substeps)")
    elif multipliers["wrong_sign"]:
        status = Status.NOT_CONVERGED
        detail = (f"IPOPT: {backend_status}, but {multipliers['wrong_sign']} active bound(s) have a multiplier of the "
                  "wrong sign: not a minimum")
    else:
        status = Status.SOLVED
        detail = (f"IPOPT: {backend_status}; residual {residuals['max']:.1e}, re-simulated conditions met to "
                  f"{resim['conditions']:.1e}")
    advice = _CONTROL_ADVICE.get(status, status.advice)
    message = f"{status.value}: {detail}. {advice}" if status is not Status.SOLVED else f"solved: {detail}"
    stats = {"iterations": raw["iterations"], "ipopt_status": backend_status, "ipopt_options": raw["options"],
             "time_limit": time_limit, "time_limit_reached": status is Status.TIME_LIMIT,
             "solve_seconds": raw["seconds"], "wall_time": time.perf_counter() - started, "intervals": grid.N,
             "substeps": grid.substeps, "control": grid.control, "step": T / grid.N / grid.substeps,
             "objective_value": raw["f"], "multipliers": multipliers}
    solution = ControlSolution(problem=problem, grid=grid, t_nodes=t_nodes, y_nodes=Y, u_nodes=U, horizon=T,
                               status=status, message=message, residuals=residuals, tol=tol, stats=stats,
                               cost_nlp=cost_nlp, resimulation=resim)
    solution._duals = (raw["lam_x"], raw["lam_g"])
    return solution


# The generic advice speaks of BVP methods and guesses; an optimal-control solve has its own levers.
_CONTROL_ADVICE = {
    Status.MAX_ITERATIONS: "IPOPT's iteration limit was reached: raise max_iter, warm-start from a nearby solution "
                           "(guess=), or relax the bounds",
    Status.BACKEND_FAILED: "IPOPT stopped without a solution: warm-start from a nearby solution (guess=), use more "
                           "intervals, or relax the bounds",
    Status.NOT_CONVERGED: "IPOPT's point fails the optimality check: warm-start from another guess or tighten IPOPT's "
                          "tolerance (ipopt_options)",
    Status.RESIDUAL_ABOVE_TOL: "IPOPT stopped, but casbvp's recomputed residual exceeds tol: tighten IPOPT's "
                               "constr_viol_tol (ipopt_options) or use more intervals",
    Status.NON_FINITE: "NaN or Inf appeared in IPOPT's iterates: bound the states (state_bounds) or give a guess",
    Status.TIME_LIMIT: "What is kept is IPOPT's last point, not a solution: allow more time (time_limit, "
                       "--time-limit) or warm-start from it (guess=)",
}


def _grid_residuals(grid: _Grid, Y, U, T) -> dict:
    problem = grid.problem
    end, _ = grid.evaluate(Y, U, T)
    end = np.array(end)
    continuity = np.max(np.abs(end - Y[:, 1:]) / (1.0 + np.abs(Y[:, 1:])), axis=0)
    bc = problem.bc
    rows = np.abs(bc.A @ Y[:, 0] + bc.B @ Y[:, -1] - bc.C) / bc.scale()
    state_violation = np.maximum(problem.state_lower[:, None] - Y, Y - problem.state_upper[:, None])
    state_violation = float(np.max(np.maximum(state_violation, 0.0) / (1.0 + np.abs(Y))))
    values = np.concatenate([continuity, rows, [state_violation]])
    worst = float(np.max(values)) if np.all(np.isfinite(values)) else math.inf
    return {"continuity": continuity, "conditions": rows, "state_bounds": state_violation, "max": worst}


def _quadratic_cost(grid, Y, U, T) -> float:
    _, cost = grid.evaluate(Y, U, T)
    P = grid.problem.P
    return float(np.sum(np.array(cost)) + Y[:, -1] @ P @ Y[:, -1])


def _bounds_text(problem) -> str:
    parts = []
    for name, lo, hi in zip(problem.model.inputs, problem.lower, problem.upper):
        parts.append(f"|{name}| <= {hi:g}" if lo == -hi else f"{lo:g} <= {name} <= {hi:g}")
    return ", ".join(parts)


def _multiplier_check(grid: _Grid, raw: dict, z: np.ndarray) -> dict:
    """Signs of the multipliers at active bounds and active inequality rows (CasADi: positive at an
    active upper bound, negative at an active lower one); a wrong sign means the point is not a KKT
    minimum, and the solve is then not reported as solved."""
    wrong, active = 0, 0
    for values, lam, lower, upper in ((z, raw["lam_x"], raw["lbx"], raw["ubx"]),
                                      (raw["g"], raw["lam_g"], raw["lbg"], raw["ubg"])):
        inequality = ~(lower == upper)
        scale = 1.0 + np.abs(values)
        at_upper = inequality & np.isfinite(upper) & (values >= upper - 1e-7 * scale)
        at_lower = inequality & np.isfinite(lower) & (values <= lower + 1e-7 * scale)
        size = max(1.0, float(np.max(np.abs(lam)))) if lam.size else 1.0
        wrong += int((at_upper & (lam < -1e-6 * size)).sum() + (at_lower & (lam > 1e-6 * size)).sum())
        active += int(at_upper.sum() + at_lower.sum())
        if values is z:
            u_slice = slice(grid.n * (grid.N + 1), grid.n * (grid.N + 1) + grid.m * grid.n_u)
            active_input = int(at_upper[u_slice].sum() + at_lower[u_slice].sum())
    return {"active": active, "active_input": active_input, "wrong_sign": wrong}


# -- re-simulation ------------------------------------------------------------------------------------------
def _numeric_rhs(model, p):
    function = model.rhs_function

    def rhs(t, y, u):
        return np.array(function(t, y, p, u)).reshape(-1)

    return rhs


def _resimulate(problem: ControlProblem, grid: _Grid, t_nodes, y0, U) -> dict:
    """DOP853 (rtol 1e-11) through the intervals one by one (the input is smooth on each), with the
    cost integrand as an extra state; dense output kept for evaluation at any t."""
    from scipy.integrate import solve_ivp

    model = problem.model
    rhs = _numeric_rhs(model, problem.p)
    Q, R, n = problem.Q, problem.R, grid.n
    u0, u1 = grid.u_ends(U)
    y = np.append(np.asarray(y0, float), 0.0)
    pieces, ends = [], [y[:n].copy()]
    finite = True
    for k in range(grid.N):
        ta, tb = t_nodes[k], t_nodes[k + 1]
        ua, ub = u0[:, k], u1[:, k]

        def augmented(t, x, ta=ta, tb=tb, ua=ua, ub=ub):
            u = ua + (t - ta) / (tb - ta) * (ub - ua)
            state = x[:n]
            return np.append(rhs(t, state, u), state @ Q @ state + u @ R @ u)

        result = solve_ivp(augmented, (ta, tb), y, method="DOP853", rtol=RESIMULATION_RTOL,
                           atol=RESIMULATION_ATOL, dense_output=True)
        if not result.success or not np.all(np.isfinite(result.y[:, -1])):
            finite = False
            break
        pieces.append(result.sol)
        y = result.y[:, -1]
        ends.append(y[:n].copy())
    nodes = np.array(ends).T
    if not finite:
        return {"finite": False, "y_end": np.full(n, np.nan), "cost": math.nan, "conditions": math.inf,
                "pieces": pieces, "t_nodes": t_nodes[: len(pieces) + 1], "failed_at": float(t_nodes[len(pieces)])}
    y_end = y[:n]
    cost = float(y[n] + y_end @ problem.P @ y_end)
    bc = problem.bc
    conditions = float(np.max(np.abs(bc.A @ y0 + bc.B @ y_end - bc.C) / bc.scale()))
    return {"finite": True, "y_end": y_end, "cost": cost, "conditions": conditions, "pieces": pieces,
            "t_nodes": t_nodes, "nodes": nodes}


class _NodeInterpolant:
    def __init__(self, t_nodes, y_nodes):
        self.t_nodes, self.y_nodes = np.asarray(t_nodes), np.asarray(y_nodes)

    def __call__(self, t):
        return np.array([np.interp(t, self.t_nodes, row) for row in self.y_nodes])


class _PiecewiseDense:
    def __init__(self, pieces, t_nodes, n):
        self.pieces, self.t_nodes, self.n = pieces, np.asarray(t_nodes), n

    def __call__(self, t):
        t = np.atleast_1d(t)
        index = np.clip(np.searchsorted(self.t_nodes, t, side="right") - 1, 0, len(self.pieces) - 1)
        out = np.empty((self.n, t.size))
        for k in np.unique(index):
            mask = index == k
            out[:, mask] = self.pieces[k](t[mask])[: self.n]
        return out


# -- the result ------------------------------------------------------------------------------------------
class ControlSolution(Solution):
    """Result of :func:`optimal_control`: states and input on the grid, and the re-simulation.

    ``sol(t)`` is the DOP853 re-simulation of the model under the computed input (so a plot shows
    what the input does to the nonlinear model; where the re-simulation failed, ``resimulated`` is
    False and ``sol(t)`` interpolates the grid's values); ``sol.u(t)`` is the input.

    Attributes
    ----------
    u_nodes : ndarray, shape (n_inputs, intervals) or (n_inputs, intervals + 1)
        The input's grid values (per interval when piecewise constant, at the nodes when linear).
    cost : float
        The objective ``∫ (yᵀQy + uᵀRu) dt + y(b)ᵀPy(b)`` of the re-simulated trajectory.
    cost_grid : float
        The same objective on the RK4 grid (what IPOPT minimized, for ``"quadratic"``).
    y_end : dict
        The re-simulated state at b, by state name.
    horizon : float
        b - a (the minimized time for ``"min-time"``).
    peak : float
        ``max |u|`` over the inputs.
    """

    def __init__(self, *, problem, grid, t_nodes, y_nodes, u_nodes, horizon, status, message, residuals, tol,
                 stats, cost_nlp, resimulation):
        self.problem = problem
        self.grid = grid
        self.u_nodes = np.asarray(u_nodes, dtype=float)
        self.horizon = float(horizon)
        self.resimulation = resimulation
        self.cost_grid = float(cost_nlp)
        resim_ok = resimulation is not None and resimulation["finite"]
        self.resimulated = resim_ok
        self.cost = resimulation["cost"] if resim_ok else math.nan
        # Where the re-simulation failed, plots and tables show the grid's own values (linear between
        # the nodes), and `resimulated` says so.
        interpolant = (_PiecewiseDense(resimulation["pieces"], t_nodes, grid.n) if resim_ok
                       else _NodeInterpolant(t_nodes, y_nodes))
        super().__init__(model=problem.model, flow=None, q=problem.p, t_nodes=t_nodes, y_nodes=y_nodes,
                         params=problem.params, unknowns={}, status=status, message=message,
                         method="ipopt-ocp", residuals=residuals, tol=tol, stats=stats, title=problem.title,
                         interpolant=interpolant)
        self.y_end = dict(zip(self.states, (resimulation["y_end"] if resim_ok else np.full(grid.n, np.nan)).tolist()))

    @property
    def peak(self) -> float:
        return float(np.max(np.abs(self.u_nodes))) if self.u_nodes.size else 0.0

    def u(self, t) -> np.ndarray:
        """Input values at times ``t``, shape (n_inputs, len(t)) (right-continuous at grid points)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        grid = self.grid
        h = self.horizon / grid.N
        position = np.clip((t - self.a) / h, 0.0, grid.N)
        k = np.minimum(np.floor(position).astype(int), grid.N - 1)
        if grid.control == "constant":
            return self.u_nodes[:, k]
        s = position - k
        return self.u_nodes[:, k] + s * (self.u_nodes[:, k + 1] - self.u_nodes[:, k])


    def control_grid(self) -> dict:
        grid = self.grid
        t = self.t_nodes[:-1] if grid.control == "constant" else self.t_nodes
        out = {"shape": grid.control, "t": [float(v) for v in t]}
        for name, row in zip(self.model.inputs, self.u_nodes):
            out[name] = [float(v) for v in row]
        return out

    def to_dataframe(self, t=None):
        frame = super().to_dataframe(t)
        values = self.u(frame["t"].to_numpy())
        for name, row in zip(self.model.inputs, values):
            frame[name] = row
        return frame

    def summary(self) -> dict:
        base = super().summary()
        resim = self.resimulation or {}
        base.update({
            "cost": _json_float(self.cost),
            "cost_grid": _json_float(self.cost_grid),
            "objective": self.problem.objective,
            "horizon": self.horizon,
            "peak_input": _json_float(self.peak),
            "y_end": {k: _json_float(v) for k, v in self.y_end.items()},
            "y_end_grid": dict(zip(self.states, map(_json_float, self.y_b))),
            "resimulated_conditions": _json_float(resim.get("conditions", math.nan)),
            "bounds": {name: [_json_float(lo), _json_float(hi)]
                       for name, lo, hi in zip(self.model.inputs, self.problem.lower, self.problem.upper)},
            "multipliers": _jsonable(self.stats.get("multipliers", {})),
            "control": self.control_grid(),
        })
        return base

    def plot(self, path=None, *, t=None):
        from .plotting import plot_control

        return plot_control(self, path, t=t)

    def _save_extra(self, work) -> None:
        from .plotting import plot_control_input

        plot_control_input(self, work / "control.png")

    def uncontrolled(self, t=None) -> tuple[np.ndarray, np.ndarray]:
        """(t, y) of the model from the same y(a) with the input at zero (DOP853), for comparison;
        the integration stops where the state exceeds 1e6 times its start."""
        from scipy.integrate import solve_ivp

        t = self.default_times() if t is None else np.asarray(t, dtype=float)
        rhs = _numeric_rhs(self.model, self.problem.p)
        zero = np.zeros(len(self.model.inputs))
        limit = 1e6 * max(1.0, float(np.max(np.abs(self.y_a))))

        def escape(_, y):
            return limit - float(np.max(np.abs(y)))

        escape.terminal = True
        result = solve_ivp(lambda s, y: rhs(s, y, zero), (t[0], t[-1]), self.y_a, method="DOP853", rtol=1e-10,
                           atol=1e-12, t_eval=t, events=escape)
        return result.t, result.y


# -- LQR baseline ------------------------------------------------------------------------------------------
def linearization_lqr(problem: ControlProblem) -> dict:
    """LQR of the linearization at rest (y = 0, u = 0): ``A``, ``B``, the Riccati solution ``P``
    (``scipy.linalg.solve_continuous_are``) and the gain ``K = R⁻¹BᵀP``."""
    from scipy.linalg import solve_continuous_are

    model = problem.model
    y, u, p = ca.SX.sym("y", model.n_states), ca.SX.sym("u", len(model.inputs)), ca.DM(problem.p)
    f = model.rhs_function(problem.a, y, p, u)
    jac = ca.Function("lin", [y, u], [f, ca.jacobian(f, y), ca.jacobian(f, u)])
    f0, A, B = (np.array(v) for v in jac(np.zeros(model.n_states), np.zeros(len(model.inputs))))
    if np.max(np.abs(f0)) > 1e-12:
        raise InputError("the model is not at rest at y = 0 with zero input (|f| = "
                         f"{np.max(np.abs(f0)):.2e}); the LQR baseline linearizes at rest")
    try:
        P = solve_continuous_are(A, B, problem.Q, problem.R)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise InputError(f"no stabilizing LQR for the linearization at rest ({err}): check that the inputs act "
                         "on the unstable modes and that Q weighs them") from None
    K = np.linalg.solve(problem.R, B.T @ P)
    return {"A": A, "B": B, "P": P, "K": K, "closed_loop": np.linalg.eigvals(A - B @ K)}


class LQRBaseline:
    """The saturated LQR feedback ``u = clip(-K y, bounds)`` applied to the nonlinear model.

    ``lqr(t)`` gives states, ``lqr.u(t)`` the input; ``cost`` is the problem's quadratic objective of
    this trajectory (integral and terminal cost, DOP853 rtol 1e-10).
    """

    def __init__(self, problem: ControlProblem):
        from scipy.integrate import solve_ivp

        y0 = problem.state_at_a()
        if y0 is None:
            raise InputError("the LQR baseline needs every state fixed at a (initial values)")
        self.problem = problem
        design = linearization_lqr(problem)
        self.K, self.P_riccati, self.closed_loop = design["K"], design["P"], design["closed_loop"]
        self.a, self.b, self.horizon = problem.a, problem.b, problem.horizon
        rhs = _numeric_rhs(problem.model, problem.p)
        n, Q, R = problem.model.n_states, problem.Q, problem.R

        def closed(t, x):
            state = x[:n]
            u = self.feedback(state)
            return np.append(rhs(t, state, u), state @ Q @ state + u @ R @ u)

        started = time.perf_counter()
        # The saturation makes the right-hand side only continuous: a tight tolerance still converges
        # (the kinks are crossed with small steps), at 1e-10 rather than the smooth case's 1e-11.
        result = solve_ivp(closed, (problem.a, problem.b), np.append(y0, 0.0), method="DOP853", rtol=1e-10,
                           atol=1e-13, dense_output=True)
        if not result.success or not np.all(np.isfinite(result.y[:, -1])):
            raise InputError(f"the saturated LQR trajectory could not be integrated: {result.message}")
        self.seconds = time.perf_counter() - started
        self._sol = result.sol
        self.y_end = result.y[:n, -1]
        self.cost = float(result.y[n, -1] + self.y_end @ problem.P @ self.y_end)
        self.y_a = y0

    def feedback(self, y) -> np.ndarray:
        return np.clip(-self.K @ y, self.problem.lower, self.problem.upper)

    def __call__(self, t) -> np.ndarray:
        return self._sol(np.atleast_1d(t))[: self.problem.model.n_states]

    def u(self, t) -> np.ndarray:
        y = self(t)
        return np.clip(-self.K @ y, self.problem.lower[:, None], self.problem.upper[:, None])

    def summary(self) -> dict:
        return {"cost": _json_float(self.cost), "gain": self.K.tolist(),
                "closed_loop_eigenvalues": [[float(v.real), float(v.imag)] for v in self.closed_loop],
                "y_end": dict(zip(self.problem.model.states, map(_json_float, self.y_end)))}


def lqr_comparison(problem: ControlProblem, *, intervals: int = 200, substeps: int = 4, **options) -> dict:
    """The optimal control against the saturated LQR in the same objective over the same horizon.

    Both get the terminal cost instead of terminal conditions (the problem's terminal cost, or the
    Riccati ``P`` when it has none); the optimal control is warm-started from the LQR trajectory.
    Returns ``{"lqr": LQRBaseline, "optimal": ControlSolution, "lqr_cost", "optimal_cost", "ratio"}``;
    both costs are of re-simulated trajectories of the nonlinear model.
    """
    terminal_cost = problem.terminal_cost_spec if problem.terminal_cost_spec is not None else "lqr"
    if problem.objective != "quadratic":
        raise InputError("the LQR comparison is made in the quadratic objective; the problem's is "
                         f"{problem.objective!r}")
    free_end = problem.replace(terminal=None, bc=_rows_without_b(problem), terminal_cost=terminal_cost)
    baseline = LQRBaseline(free_end)
    optimal = optimal_control(free_end, intervals=intervals, substeps=substeps, guess=baseline, **options)
    ratio = optimal.cost / baseline.cost if baseline.cost > 0 else math.nan
    return {"problem": free_end, "lqr": baseline, "optimal": optimal, "lqr_cost": baseline.cost,
            "optimal_cost": optimal.cost, "ratio": ratio}


def _rows_without_b(problem: ControlProblem):
    given = problem._given.get("bc")
    if given is None:
        return None
    keep = np.all(given.B == 0, axis=1)
    return LinearBC(given.A[keep], given.B[keep], given.C[keep]) if keep.any() else None


# -- the smallest working bound --------------------------------------------------------------------------------
def smallest_bound(problem: ControlProblem, *, low: float = 0.0, high: float | None = None, resolution: float = 1e-3,
                   intervals: int = 200, substeps: int = 4, control: str = "constant", double_grid: bool = True,
                   tol: float = 1e-9, max_iter: int = CONTROL_MAX_ITER, progress=None,
                   time_limit: float | None = None, deadline: float | None = None) -> dict:
    """Bisection on a common bound ``|u_i| <= U`` for the smallest U whose NLP is feasible on the grid.

    Feasible means: IPOPT converged and casbvp's recomputed residuals are within ``tol``.  ``high``
    (default: the problem's largest bound) must be feasible and ``low`` not; both are checked.  With
    ``double_grid`` the search is repeated on twice the intervals (same substeps), to show how the
    bound depends on the discretization.  Every probe is kept in ``probes``.  ``max_iter``: IPOPT's
    iterations per probe (at most 10 000).  ``time_limit`` (seconds): no probe starts after it, and a
    probe it stops counts neither way; the search then reports the bracket it has
    (``time_limit_reached``), no bound.  ``deadline``: the same as a ``time.perf_counter()`` value.
    """
    from .solvers import check_max_iter

    started = time.perf_counter()
    max_iter = check_max_iter(max_iter)
    deadline = deadline_of(time_limit, deadline, started)
    if not resolution > 0:
        raise InputError(f"`resolution` must be positive, got {resolution!r}")
    if high is None:
        finite = problem.upper[np.isfinite(problem.upper)]
        if not finite.size:
            raise InputError("give `high` (a feasible bound): the problem's inputs are unbounded")
        high = float(np.max(finite))
    if not (math.isfinite(low) and math.isfinite(high) and 0 <= low < high):
        raise InputError(f"the bisection bracket must be finite with 0 <= low < high, got ({low}, {high}); give the "
                         "inputs a finite bound (umax) or `high`")
    probes = []
    results = {}
    for N in ([intervals, 2 * intervals] if double_grid else [intervals]):
        if any(result.get("time_limit_reached") for result in results.values()):
            break
        grid_low, grid_high = low, high
        if N != intervals and "bound" in results.get(intervals, {}):
            first = results[intervals]
            grid_low = max(low, first["bound"] - 16 * resolution)
            grid_high = first["bound"] + 16 * resolution
        try:
            results[N] = _bisect(problem, grid_low, grid_high, resolution, N, substeps, control, tol, max_iter,
                                 probes, progress, fallback=(low, high), deadline=deadline)
        except _TimeUp:
            results[N] = _stopped_search(probes, N, time_limit)
    import pandas as pd

    out = {"intervals": intervals, "substeps": substeps, "resolution": resolution,
           "probes": pd.DataFrame(probes, columns=["intervals", "umax", "feasible", "status", "iterations", "seconds"])}
    first = results[intervals]
    out.update(first)
    if double_grid and 2 * intervals in results:
        second = results[2 * intervals]
        out["doubled"] = second
        if "bound" in first and "bound" in second:
            out["shift"] = second["bound"] - first["bound"]
    return out


class _TimeUp(Exception):
    """The search's time limit stopped it before a probe, or stopped a probe's IPOPT."""


def _stopped_search(probes, N, time_limit) -> dict:
    """What a search stopped by its time limit knows: the bracket its probes on ``N`` intervals give."""
    mine = [p for p in probes if p["intervals"] == N and p["status"] != _IPOPT_TIME_LIMIT]
    feasible = [p["umax"] for p in mine if p["feasible"]]
    below = [p["umax"] for p in mine if not p["feasible"] and (not feasible or p["umax"] < min(feasible))]
    known = []
    if feasible:
        known.append(f"feasible at umax = {min(feasible):.4f}")
    if below:
        known.append(f"infeasible at {max(below):.4f}")
    message = (f"stopped by {describe(time_limit)} after {len(mine)} finished probe(s) on {N} intervals, before the "
               "smallest working bound was found" + (f" ({', '.join(known)})" if known else ""))
    out = {"message": message, "time_limit_reached": True}
    if feasible:
        out["feasible_at"] = min(feasible)
    if below:
        out["infeasible_at"] = max(below)
    return out


def _bisect(problem, low, high, resolution, N, substeps, control, tol, max_iter, probes, progress, fallback,
            deadline=None):
    grid_cache = {}
    best = {}

    def feasible(bound):
        if expired(deadline):
            raise _TimeUp
        trial = problem.replace(umax=bound)
        grid = _Grid(trial, N, substeps, control)
        grid_cache["last"] = grid
        raw = _solve_nlp(grid, best.get("guess"), tol, max_iter, None, False, deadline)
        Y, U, T = grid.split(raw["z"])
        U = np.clip(U, trial.lower[:, None], trial.upper[:, None])
        ok = raw["return_status"] in _IPOPT_SUCCESS and _grid_residuals(grid, Y, U, float(T))["max"] <= tol
        cut = raw["return_status"] == _IPOPT_TIME_LIMIT  # neither feasible nor not: unfinished
        probes.append({"intervals": N, "umax": bound, "feasible": None if cut else ok, "status": raw["return_status"],
                       "iterations": raw["iterations"], "seconds": raw["seconds"]})
        if cut:
            raise _TimeUp
        if progress:
            progress(f"intervals {N}: umax {bound:.6g} {'feasible' if ok else 'not feasible'} ({raw['return_status']})")
        if ok:
            best["guess"] = _GridGuess(grid, Y, U, float(T), problem)
        return ok

    if not feasible(high):
        if (low, high) != fallback and feasible(fallback[1]):
            low, high = fallback[0], fallback[1]
        else:
            return {"message": f"not found: the upper end of the bracket, umax = {high:g}, is not feasible on {N} "
                               "intervals; give a larger `high`"}
    if feasible(low):
        if low != fallback[0]:  # the narrowed bracket was too narrow: widen to the given lower end
            if feasible(fallback[0]):
                return {"bound": fallback[0], "message": f"already feasible at the lower end umax = {fallback[0]:g}"}
            high, low = low, fallback[0]
        else:
            return {"bound": low, "message": f"already feasible at the lower end umax = {low:g}"}
    while high - low > resolution:
        middle = 0.5 * (low + high)
        if feasible(middle):
            high = middle
        else:
            low = middle
    return {"bound": high, "infeasible_below": low,
            "message": f"smallest working bound on {N} intervals x {substeps} RK4 substeps: {high:.4f} "
                       f"(infeasible at {low:.4f})"}


class _GridGuess:
    """A grid solution as a warm start for the next probe (states and input by interpolation)."""

    def __init__(self, grid, Y, U, T, problem):
        self.t = grid.times(T)
        self.Y, self.U, self.control = Y, U, grid.control
        self.a, self.b, self.horizon = self.t[0], self.t[-1], T

    def __call__(self, t):
        return np.array([np.interp(t, self.t, row) for row in self.Y])

    def u(self, t):
        t_u = self.t[:-1] if self.control == "constant" else self.t
        index = np.clip(np.searchsorted(t_u, t, side="right") - 1, 0, len(t_u) - 1)
        return self.U[:, index]


# -- passive design ----------------------------------------------------------------------------------------
DESIGN_OBJECTIVES = ("abscissa", "amplitude")


def smoothed_abscissa(A: np.ndarray, epsilon: float) -> tuple[float, np.ndarray]:
    """The smoothed spectral abscissa of Vanbiervliet, Vandereycken, Michiels, Vandewalle and Diehl
    (SIAM J. Optim. 20(1), 2009) and its gradient with respect to ``A``.

    It is the ``s > α(A)`` at which ``∫₀^∞ ‖exp((A - sI)t)‖_F² dt = trace X(s) = 1/ε``, with
    ``(A - sI)X + X(A - sI)ᵀ + I = 0``: a smooth upper bound of the spectral abscissa ``α`` that
    tends to it as ``ε → 0`` (about ``α + nε/2`` for a normal matrix).  Gradient:
    ``Y X / trace(Y X)`` with ``(A - sI)ᵀY + Y(A - sI) + I = 0``.
    """
    from scipy.linalg import solve_continuous_lyapunov
    from scipy.optimize import brentq

    n = A.shape[0]
    eye = np.eye(n)
    alpha = float(np.max(np.linalg.eigvals(A).real))
    scale = max(1.0, float(np.max(np.abs(A))))
    target = math.log(1.0 / epsilon)

    def log_trace(s):
        X = solve_continuous_lyapunov(A - s * eye, -eye)
        value = float(np.trace(X))
        return math.log(value) - target if value > 0 and math.isfinite(value) else math.inf

    low = alpha + 1e-12 * scale
    while not log_trace(low) > 0:  # trace X blows up at α; move closer until it is above 1/ε
        low = alpha + (low - alpha) * 1e-3
        if low - alpha < 1e-300:
            break
    step = max(epsilon * n, 1e-12 * scale)
    high = alpha + step
    while log_trace(high) > 0:
        step *= 4.0
        high = alpha + step
    s = brentq(log_trace, low, high, xtol=1e-14 * scale, rtol=1e-14, maxiter=200)
    shifted = A - s * eye
    X = solve_continuous_lyapunov(shifted, -eye)
    Y = solve_continuous_lyapunov(shifted.T, -eye)
    gradient = Y @ X / float(np.trace(Y @ X))
    return float(s), gradient


class DesignResult:
    """Result of :func:`passive_design` (see there)."""

    def __init__(self, **fields):
        self.__dict__.update(fields)

    def summary(self) -> dict:
        out = {"success": self.success, "message": self.message, "objective": self.objective,
               "values": self.values, "abscissa": _json_float(self.abscissa),
               "margin": None if self.margin is None else float(self.margin), "meets_margin": self.meets_margin,
               "eigenvalues": [[float(v.real), float(v.imag)] for v in self.eigenvalues],
               "baseline": {"values": self.baseline_values, "abscissa": _json_float(self.baseline_abscissa)},
               "smoothing": self.smoothing, "evaluations": self.evaluations,
               "time_limit_reached": getattr(self, "time_limit_reached", False)}
        if self.objective == "amplitude":
            out.update({"amplitude": self.amplitude, "baseline_amplitude": self.baseline_amplitude,
                        "quenched": self.quenched})
        if self.verification is not None:
            out["verification"] = {k: v for k, v in self.verification.items() if k not in ("t", "y")}
        return _jsonable(out)


def passive_design(model: Model, design: Mapping[str, tuple], *, params=None, objective: str = "abscissa",
                   margin: float | None = None, equilibrium_state=None, starts: int = 4, grid_points: int = 0,
                   verify: Mapping | None = None, orbit_start=None, amplitude_state: str | None = None,
                   max_evaluations: int = 80, progress=None, time_limit: float | None = None,
                   deadline: float | None = None) -> DesignResult:
    """Choose design parameters within bounds that minimize the spectral abscissa (the largest real part
    of the eigenvalues) of the equilibrium's linearization (``objective="abscissa"``), or the
    amplitude of the limit cycle (``objective="amplitude"``, see below).

    The spectral abscissa is not smooth (it has kinks where the rightmost eigenvalues change or
    coalesce, which is typically where its minimum is).  It is minimized in two stages: the smoothed
    spectral abscissa (:func:`smoothed_abscissa`) by L-BFGS-B with its exact gradient (chain rule
    with the Jacobian's parameter derivatives by AD), with ε reduced tenfold per stage from the
    spectral radius down to 1e-6 of it, each stage warm-started from the last, from the best
    ``starts`` points of a space-filling sample (Sobol) of the box; then the exact abscissa by
    bounded Nelder-Mead from that point, kept only if it improves.

    Parameters
    ----------
    design : mapping of parameter name -> (lower, upper)
        Parameters to choose (``"c[1]"``, ``"k[2]"``, ``"mu"``, ...) and their bounds.
    margin : float, optional
        Required largest real part (e.g. -0.01 1/s); ``meets_margin`` reports it.
    equilibrium_state : sequence, optional
        Where the equilibrium is sought (default the origin); it is re-found at every design point.
    verify : mapping, optional
        ``{"initial": {state: value}, "duration": seconds}``: simulate the nonlinear model with the
        optimum (DOP853, rtol 1e-10) and report whether the motion decays.  For the amplitude
        objective the default start is a point of the limit cycle at the given values.

    The amplitude objective
        Minimizes the largest amplitude of ``amplitude_state`` (default: the position with the largest
        amplitude) on the limit cycle reached from ``orbit_start`` (a state vector; default 0.1 in every
        state), each orbit solved by :func:`casbvp.periodic` from the previous one.  Where the motion
        decays instead (the limit cycle is quenched) the value is the spectral abscissa, which is
        negative: every quenched design beats every design that keeps a cycle, and among quenched
        ones the more stable wins, so the value is continuous through a supercritical Hopf point.
        Searched derivative-free (bounded Nelder-Mead from the best of a Sobol sample) within
        ``max_evaluations`` orbit solves (at most 10 000).  Success means the cycle was removed and
        the verification run from the original cycle decays.

    time_limit : float, optional
        A wall-clock limit in seconds: no start, stage or evaluation begins after it.  The best point
        found by then is reported, unverified, and the design fails (``time_limit_reached``).
        ``deadline``: the same as a ``time.perf_counter()`` value (the earlier applies).
    """
    from scipy.optimize import minimize

    from .errors import NotFoundError
    from .stability import equilibrium

    started = time.perf_counter()
    if objective not in DESIGN_OBJECTIVES:
        raise InputError(f"`objective` must be one of {', '.join(DESIGN_OBJECTIVES)}, got {objective!r}")
    deadline = deadline_of(time_limit, deadline, started)
    names, lower, upper = _design_box(model, design)
    base = dict(zip(model.param_names, model.param_values(params).tolist()))
    y_guess = None if equilibrium_state is None else np.asarray(equilibrium_state, dtype=float)
    index = [model.param_names.index(name) for name in names]
    y_sym, p_sym = ca.SX.sym("y", model.n_states), ca.SX.sym("p", len(model.param_names))
    u0 = ca.DM(np.zeros(len(model.inputs)))
    f = model.rhs_function(0.0, y_sym, p_sym, u0)
    J = ca.jacobian(f, y_sym)
    # The equilibrium moves with the parameters (unless it is the origin for every value, as in a
    # chain): dA/dp = ∂J/∂p + ∂J/∂y · dy*/dp with dy*/dp = -J⁻¹ ∂f/∂p.
    jacobians = ca.Function("design_jacobians", [y_sym, p_sym],
                            [J, ca.jacobian(ca.vec(J), p_sym), ca.jacobian(ca.vec(J), y_sym), ca.jacobian(f, p_sym)])
    evaluations = {"count": 0}
    n = model.n_states

    def values_of(x):
        out = dict(base)
        out.update(zip(names, map(float, x)))
        return out

    def equilibrium_at(x):
        return equilibrium(model, params=values_of(x), guess=y_guess).y

    def linearization(x):
        evaluations["count"] += 1
        values = values_of(x)
        y = equilibrium_at(x)
        p = np.array([values[k] for k in model.param_names])
        A, dJdp, dJdy, dfdp = (np.array(v) for v in jacobians(y, p))
        moving = -np.linalg.solve(A, dfdp[:, index]) if np.any(dfdp[:, index]) else np.zeros((n, len(index)))
        total = dJdp[:, index] + dJdy @ moving
        # columns are d vec(A) / d p_j in column-major order: back to matrices
        dA = [total[:, j].reshape(n, n, order="F") for j in range(len(index))]
        return A, dA

    def abscissa(x):
        try:
            A, _ = linearization(x)
            value = float(np.max(np.linalg.eigvals(A).real))
        except (np.linalg.LinAlgError, NotFoundError):
            return math.inf  # no equilibrium, or a singular linearization, at this design point
        return value if math.isfinite(value) else math.inf

    start_values = [base[k] for k in names]
    baseline = abscissa(np.clip(start_values, lower, upper))
    if verify:
        _check_verify(model, verify, required_initial=objective == "abscissa")
    if objective == "amplitude":
        return _amplitude_design(model, names, lower, upper, base, start_values, baseline, abscissa, values_of,
                                 equilibrium_at, orbit_start=orbit_start, amplitude_state=amplitude_state, margin=margin,
                                 starts=starts, max_evaluations=max_evaluations, verify=verify, progress=progress,
                                 deadline=deadline, time_limit=time_limit)
    count = max(16, grid_points) if grid_points else 32
    sample = np.vstack([np.clip(start_values, lower, upper), _box_sample(lower, upper, count)])
    scored = sorted(((abscissa(x), tuple(x)) for x in sample), key=lambda item: item[0])
    if not math.isfinite(scored[0][0]):
        raise NotFoundError("no design point of the box has an equilibrium with a finite linearization")
    A0, _ = linearization(np.array(scored[0][1]))
    radius = max(float(np.max(np.abs(np.linalg.eigvals(A0)))), 1e-12)
    epsilons = [radius * 10.0 ** -k for k in range(0, 7)]

    def smoothed(x, epsilon):
        try:
            A, dA = linearization(x)
            value, gradient = smoothed_abscissa(A, epsilon)
        except (np.linalg.LinAlgError, NotFoundError, ValueError):
            return math.inf, np.zeros(len(names))
        return value, np.array([float(np.sum(gradient * D)) for D in dA])

    best_x, best_value = np.array(scored[0][1], dtype=float), scored[0][0]
    stopped = False
    for rank, (_, x0) in enumerate(scored[: max(1, int(starts))]):
        x = np.array(x0, dtype=float)
        for epsilon in epsilons:
            stopped = stopped or expired(deadline)
            if stopped:
                break
            result = minimize(smoothed, x, args=(epsilon,), jac=True, method="L-BFGS-B",
                              bounds=list(zip(lower, upper)), options={"maxiter": 200, "ftol": 1e-15, "gtol": 1e-12})
            x = result.x
        value = abscissa(x)
        if progress:
            progress(f"start {rank + 1}: abscissa {value:.6g} at " + ", ".join(f"{n}={v:.6g}" for n, v in zip(names, x)))
        if value < best_value:
            best_x, best_value = x, value
        if stopped:
            break
    stopped = stopped or expired(deadline)
    polished = False
    if not stopped:
        polish = minimize(abscissa, best_x, method="Nelder-Mead", bounds=list(zip(lower, upper)),
                          options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 2000})
        polished = polish.fun < best_value
    if polished:
        best_x, best_value = np.clip(polish.x, lower, upper), float(polish.fun)
    A, _ = linearization(best_x)
    eigenvalues = np.linalg.eigvals(A)
    eigenvalues = eigenvalues[np.lexsort((-eigenvalues.imag, -eigenvalues.real))]
    values = dict(zip(names, map(float, best_x)))
    meets = None if margin is None else bool(best_value <= margin)
    verification = None
    if verify and not stopped:
        verification = _verify_decay(model, values_of(best_x), verify, equilibrium_at(best_x))
    success = bool(best_value < 0) if margin is None else bool(meets)
    if verification is not None:
        success = success and verification["decays"]
    parts = [f"largest real part {best_value:.6g} 1/s at " + ", ".join(f"{k} = {v:.6g}" for k, v in values.items()),
             f"(from {baseline:.6g} at the given values)"]
    if stopped:
        success = False
        parts.insert(0, f"stopped by {describe(time_limit)} before the search ended (best so far, not verified)")
    if margin is not None:
        parts.append(f"{'meets' if meets else 'misses'} the margin {margin:g}")
    if verification is not None:
        parts.append(verification["message"])
    return DesignResult(success=success, message="; ".join(parts), objective="abscissa", values=values,
                        all_params=values_of(best_x), abscissa=best_value, eigenvalues=eigenvalues, margin=margin,
                        meets_margin=meets, baseline_values=dict(zip(names, start_values)),
                        baseline_abscissa=baseline, names=names, lower=lower, upper=upper,
                        smoothing={"method": "smoothed spectral abscissa (Vanbiervliet et al. 2009), L-BFGS-B",
                                   "epsilons": epsilons, "polished_by_nelder_mead": bool(polished)},
                        evaluations=evaluations["count"], verification=verification, model=model,
                        abscissa_function=abscissa, base=base, time_limit_reached=stopped)


def _box_sample(lower, upper, count):
    """A scrambled Sobol sample of the box; a parameter whose bounds coincide stays at its value."""
    from scipy.stats import qmc

    import warnings

    with warnings.catch_warnings():  # a count that is no power of two only loosens the balance
        warnings.simplefilter("ignore", UserWarning)
        unit = qmc.Sobol(len(lower), scramble=True, seed=0).random(count)
    return lower + unit * (upper - lower)


def _check_verify(model, verify, *, required_initial: bool) -> None:
    if not isinstance(verify, Mapping):
        raise InputError(f"`verify` must be a mapping with `initial` and `duration`, got {type(verify).__name__}")
    duration = verify.get("duration", 1000.0)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not duration > 0:
        raise InputError(f"verification `duration` must be a positive number of seconds, got {duration!r}")
    initial = verify.get("initial")
    if initial is None:
        if required_initial:
            raise InputError("verification needs an `initial` state (a mapping of state name -> value)")
        return
    for name, value in dict(initial).items():
        model.state_index(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"verification initial value of {name!r} must be a finite number, got {value!r}")


def _amplitude_design(model, names, lower, upper, base, start_values, baseline, abscissa, values_of, equilibrium_at, *,
                      orbit_start, amplitude_state, margin, starts, max_evaluations, verify, progress, deadline=None,
                      time_limit=None):
    from scipy.optimize import minimize

    from .errors import NotFoundError
    from .periodic import periodic

    from .solvers import check_max_iter

    check_max_iter(max_evaluations, "max_evaluations")
    start = np.full(model.n_states, 0.1) if orbit_start is None else np.asarray(orbit_start, dtype=float).reshape(-1)
    if start.shape != (model.n_states,):
        raise InputError(f"`orbit_start` must have {model.n_states} entries (one per state), got {start.size}")
    positions = [x for x, _ in model.pairs] or list(model.states)
    if amplitude_state is not None:
        positions = [model.states[model.state_index(amplitude_state)]]
    x0 = np.clip(np.asarray(start_values, dtype=float), lower, upper)
    try:
        original = periodic(model, guess=start, params=values_of(x0))
    except NotFoundError as err:
        raise InputError(f"no limit cycle at the given design values to reduce: {err}") from None
    if not original.success:
        raise InputError(f"the limit cycle at the given design values was not solved: {original.message}")
    cycle_state = original.y_a
    last = {"orbit": original}
    history = []

    def cycle_amplitude(orbit):
        if orbit is None or not orbit.success:
            return None
        amplitude = float(max(orbit.amplitude[s] for s in positions))
        return amplitude if amplitude > 1e-6 else None  # an "orbit" shrunk onto the equilibrium is none

    def value(x):
        x = np.clip(np.asarray(x, dtype=float), lower, upper)
        for known_x, known_value, _ in history:
            if np.array_equal(known_x, x):
                return known_value
        if len(history) >= max_evaluations:
            return math.inf  # the budget is spent: the search keeps what it has
        if history and expired(deadline):  # the given values are always evaluated, as a baseline
            last["stopped"] = True
            return math.inf  # as the budget: the search keeps what it has
        params = values_of(x)
        # From the last orbit first (cheap, continuation-like); then by simulation from a point of
        # the original cycle, whose outcome also says whether the motion decays (quenched).
        kind, result = "failed", math.inf
        amplitude = cycle_amplitude(periodic(model, guess=last["orbit"], params=params, throw=False))
        if amplitude is None:
            try:
                orbit = periodic(model, guess=cycle_state, params=params, throw=False)
                amplitude = cycle_amplitude(orbit)
                if amplitude is not None:
                    last["orbit"] = orbit
            except NotFoundError as err:
                if "decays" in str(err):
                    kind, result = "quenched", min(abscissa(x), 0.0)
        if amplitude is not None:
            kind, result = "cycle", amplitude
        history.append((x, result, kind))
        if progress:
            progress(f"evaluation {len(history)}: {kind} {result:.6g} at "
                     + ", ".join(f"{n}={v:.6g}" for n, v in zip(names, x)))
        return result

    given = value(x0)
    sample = _box_sample(lower, upper, max(0, min(8, max_evaluations - 1 - 2 * max(1, starts))))
    scored = sorted([(given, tuple(x0))] + [(value(x), tuple(x)) for x in sample], key=lambda item: item[0])
    for _, point in scored[: max(1, int(starts))]:
        remaining = max_evaluations - len(history)
        if remaining <= 0 or last.get("stopped"):
            break
        minimize(value, np.array(point), method="Nelder-Mead", bounds=list(zip(lower, upper)),
                 options={"maxfev": remaining, "xatol": 1e-6, "fatol": 1e-9})
    best_x, best_value, best_kind = min(history, key=lambda item: item[1])
    values = dict(zip(names, map(float, best_x)))
    quenched = best_kind == "quenched"
    check = dict(verify or {})
    check.setdefault("initial", dict(zip(model.states, cycle_state.tolist())))
    check.setdefault("duration", 1000.0)
    y_eq = equilibrium_at(best_x)
    stopped = bool(last.get("stopped"))
    verification = None if stopped else _verify_decay(model, values_of(best_x), check, y_eq)
    A = abscissa(best_x)
    meets = None if margin is None else bool(A <= margin)
    success = not stopped and quenched and verification["decays"] and (meets is not False)
    if stopped:
        outcome = (f"stopped by {describe(time_limit)} after {len(history)} evaluations, before the search ended: best "
                   f"so far {best_kind} {best_value:.6g}, not verified")
    elif quenched and verification["decays"]:
        outcome = f"limit cycle removed (largest real part {A:.6g} 1/s)"
    elif quenched:
        outcome = "no limit cycle found from the original cycle's state, but the verification run does not decay"
    elif best_kind == "cycle":
        outcome = f"smallest limit-cycle amplitude {best_value:.6g} (from {given:.6g})"
    else:
        outcome = "no design point gave a solved limit cycle or a decaying motion"
    parts = [outcome + " at " + ", ".join(f"{k} = {v:.6g}" for k, v in values.items())]
    if verification is not None:
        parts.append(verification["message"])
    if margin is not None:
        parts.append(f"{'meets' if meets else 'misses'} the margin {margin:g}")
    p = model.param_values(values_of(best_x))
    eigenvalues = np.linalg.eigvals(model.jacobian(0.0, y_eq, p))
    eigenvalues = eigenvalues[np.lexsort((-eigenvalues.imag, -eigenvalues.real))]
    return DesignResult(success=bool(success), message="; ".join(parts), objective="amplitude", values=values,
                        all_params=values_of(best_x), abscissa=A, eigenvalues=eigenvalues, margin=margin,
                        meets_margin=meets, baseline_values=dict(zip(names, start_values)), baseline_abscissa=baseline,
                        names=names, lower=lower, upper=upper,
                        amplitude=best_value if best_kind == "cycle" else 0.0,
                        baseline_amplitude=given, quenched=quenched,
                        smoothing={"method": "derivative-free (Nelder-Mead) on the orbit amplitude; spectral abscissa "
                                             "where quenched", "evaluations": len(history)},
                        evaluations=len(history), verification=verification, model=model,
                        abscissa_function=abscissa, base=base, time_limit_reached=stopped,
                        history=[(dict(zip(names, map(float, x))), v, k) for x, v, k in history])


def _design_box(model, design):
    if not isinstance(design, Mapping) or not design:
        raise InputError("`design` must be a non-empty mapping of parameter name -> (lower, upper)")
    names, lower, upper = [], [], []
    for name, pair in design.items():
        if name not in model.param_names:
            raise InputError(f"unknown design parameter {name!r}; expected one of: {', '.join(model.param_names)}")
        lo, hi = _pair(pair, f"bounds of design parameter {name!r}")
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise InputError(f"bounds of design parameter {name!r} must be finite, got ({lo}, {hi})")
        if name in model.positive and not lo > 0:
            raise InputError(f"design parameter {name!r} must stay positive; its lower bound is {lo}")
        names.append(name)
        lower.append(lo)
        upper.append(hi)
    return names, np.array(lower), np.array(upper)


def _verify_decay(model, values, verify, y_eq=None) -> dict:
    """Simulate the nonlinear model with the design and judge decay towards the equilibrium ``y_eq``
    by the envelope of |y - y_eq| over the first and last tenths of the run and its fitted rate."""
    from scipy.integrate import solve_ivp

    duration = float(verify.get("duration", 1000.0))
    y_eq = np.zeros(model.n_states) if y_eq is None else np.asarray(y_eq, dtype=float)
    y0 = y_eq.copy()
    for name, value in dict(verify.get("initial") or {}).items():
        y0[model.state_index(name)] = float(value)
    if np.array_equal(y0, y_eq):
        raise InputError("the verification's initial state is the equilibrium itself: give a disturbed state")
    p = model.param_values({k: v for k, v in values.items() if k in model.param_names})
    rhs = _numeric_rhs(model, p)
    zero = np.zeros(len(model.inputs))
    t = np.linspace(0.0, duration, 20001)
    result = solve_ivp(lambda s, y: rhs(s, y, zero), (0.0, duration), y0, method="DOP853", rtol=1e-10, atol=1e-14,
                       t_eval=t)
    if not result.success:
        return {"decays": False, "message": f"verification simulation failed: {result.message}", "duration": duration}
    size = np.max(np.abs(result.y - y_eq[:, None]), axis=0)
    tenth = len(t) // 10
    early, late = float(np.max(size[:tenth])), float(np.max(size[-tenth:]))
    # Envelope of the distance over ten windows; below 1e-9 of the start the integration's own noise
    # (atol) sets it, so those windows stay out of the rate fit.  Beating modes make the window
    # peaks rise and fall: the verdict rests on the end against the start and on the fitted rate.
    windows = np.array_split(np.arange(len(t)), 10)
    peaks = np.array([np.max(size[w]) for w in windows])
    centers = np.array([t[w].mean() for w in windows])
    above = peaks > 1e-9 * early
    rate = float(np.polyfit(centers[above], np.log(peaks[above]), 1)[0]) if above.sum() >= 2 else math.nan
    decays = bool(late <= 0.5 * early and (not math.isfinite(rate) or rate < 0))
    verdict = "decays" if decays else "does not decay"
    return {"decays": decays, "duration": duration, "initial": dict(zip(model.states, y0.tolist())),
            "equilibrium": dict(zip(model.states, y_eq.tolist())),
            "early_peak": early, "late_peak": late, "ratio": late / early, "envelope_rate": rate,
            "message": f"a {duration:g} s simulation {verdict} (max |y - y_eq| {early:.3g} in the first tenth, "
                       f"{late:.3g} in the last; envelope rate {_rate_text(rate)})", "t": result.t, "y": result.y}


def _rate_text(rate: float) -> str:
    return f"{rate:.4g} 1/s" if math.isfinite(rate) else "n/a: below the noise floor within a tenth of the run"
