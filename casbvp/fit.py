"""Parameters from measurements: multiple-shooting least squares by generalized Gauss-Newton.

Bock's method.  The measurement times lie on a uniform grid over ``[a, b]``; every grid point is a
shooting node whose state is an unknown, like the estimated parameters ``p``.  Continuity
``F_i(y_i, p) = y_{i+1}`` is an equality constraint and the weighted measurement residuals are the
objective:

    minimize  1/2 · Σ_j Σ_s (w_sj · (y_s(t_j) - d_sj))²   over  y_0 … y_K, p
    subject to  F_i(y_i, p) - y_{i+1} = 0,  i = 0 … K-1,   lo ≤ p ≤ hi.

Each Gauss-Newton step solves the linearized problem exactly.  With the segment sensitivities
``A_i = ∂F_i/∂y_i`` and ``B_i = ∂F_i/∂p`` (the flow maps' exact derivatives of the discrete
scheme), the linearized constraints ``Δy_{i+1} = A_i Δy_i + B_i Δp + c_i`` give every node's step
as ``Δy_i = G_i (Δy_0, Δp) + e_i`` (condensing: the null-space method, the constraints eliminated
exactly), and what remains is a small dense least-squares problem in ``(Δy_0, Δp)`` with the
bounds on ``Δp`` (bounded-variable least squares).  The nodes stay free -- each starts at the
data -- so long horizons and unstable motions do not derail the iteration as they do single
shooting; only the linear algebra is condensed.  A backtracking line search on the exact penalty
function ``1/2·|r|² + ρ·|c|_1`` and Levenberg-Marquardt damping when it fails globalize the steps.

The verdict is casbvp's own: converged only when the continuity defects are within ``tol``, the
remaining (projected) Gauss-Newton step is a negligible fraction of each standard error, the
estimate is determined (the reduced Jacobian ``J = ∂r/∂(y_0, p)`` has full rank in the estimated
parameters), and the integration error of the estimates -- estimated with the step halved and
quartered, checked against the method's order -- is small against their standard errors.

Statistics are those of the linearized constrained problem at the solution: the covariance
``s²·(JᵀJ)⁻¹`` of ``(y_0, p)`` (``s²`` the residual variance when no standard deviations are given,
1 when they are), standard errors, correlations, Student-t (or normal, with given sigmas) 95 %
confidence intervals, and the pointwise 95 % band of the fitted trajectory.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from enum import Enum
from pathlib import Path

import numpy as np

from .errors import InputError
from .models.ode import Model, _finite_float

FIT_INTEGRATORS = ("rk4", "rk8")
FIT_METHODS = ("gauss-newton", "ipopt")
# A grid of at most this many points carries the data (every grid point is a shooting node).
MAX_GRID = 200_000
# Singular values of the column-scaled reduced Jacobian below this fraction of the largest are
# taken as zero (the data do not determine that direction); far above rounding (1e-16 times the
# conditioning), far below any collinearity that real data can still resolve.
RANK_TOL = 1e-8
# Below this ratio the estimate is determined but nearly not: a warning.
NEAR_SINGULAR = 1e-5
# A parameter with this much weight in a null direction (scaled coordinates) is not identifiable.
NULL_WEIGHT = 1e-3
# Converged when every component of the remaining Gauss-Newton step is within this fraction of its
# standard error (or within XTOL relative to 1 + |value| where the standard error is smaller).
STEP_SE_FRACTION = 1e-3
XTOL = 1e-10
STRONG_CORRELATION = 0.99


class FitStatus(Enum):
    """Outcome of :func:`fit`; ``advice`` says what to try next."""

    CONVERGED = "converged"
    NOT_IDENTIFIABLE = "not_identifiable"
    ACCURACY_NOT_REACHED = "accuracy_not_reached"
    MAX_ITER = "max_iter"
    NOT_CONVERGED = "not_converged"
    TIME_LIMIT = "time_limit"
    NO_PROGRESS = "no_progress"
    NON_FINITE = "non_finite"

    @property
    def advice(self) -> str:
        return {
            "converged": "the optimality and continuity conditions hold and the estimate is determined by the data",
            "not_identifiable": "the data do not determine every estimated parameter: fix one of the parameters "
                                "named, or measure what separates them",
            "accuracy_not_reached": "the integration error of the estimates is not small against their standard "
                                    "errors: give a smaller step, or leave the step free",
            "max_iter": "the iteration did not converge within max_iter: raise max_iter, start nearer, or "
                        "tighten the bounds",
            "not_converged": "IPOPT's point does not meet casbvp's optimality and continuity conditions: raise "
                             "max_iter, or use method='gauss-newton' from it",
            "time_limit": "the time limit was reached first: what is kept is the last iterate, not an estimate; "
                          "allow more time, or start nearer",
            "no_progress": "no step decreased the merit function: start nearer, try method='ipopt' (its filter "
                           "line search), or check that the model can describe the data",
            "non_finite": "the trajectory is not finite at the start: start nearer or use a smaller step",
        }[self.value]


# -- input ------------------------------------------------------------------------------------------
class _Data:
    """Measurements read and checked: times ``t`` (J,), measured states, values and sigmas (s, J)."""

    def __init__(self, frame, t, states, index, values, sigma, where):
        self.frame, self.t, self.states, self.index = frame, t, states, index
        self.values, self.sigma, self.where = values, sigma, where


def _read_data(data, model: Model) -> _Data:
    import pandas as pd

    if isinstance(data, (str, os.PathLike)):
        path = Path(data)
        where = f"data file {str(path)!r}"
        if not path.is_file():
            raise InputError(f"{where}: no such file")
        try:
            frame = pd.read_csv(path)
        except (OSError, UnicodeDecodeError, ValueError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
            raise InputError(f"{where}: cannot read it as CSV ({str(err).splitlines()[0]})") from None
    elif isinstance(data, pd.DataFrame):
        frame, where = data, "data"
    else:
        raise InputError(f"`data` must be a pandas DataFrame or the path of a CSV file, got {type(data).__name__}")
    names = [str(c).strip() for c in frame.columns]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"{where}: column(s) {twice} given twice")
    if "t" not in names:
        raise InputError(f"{where}: needs a time column `t` (got columns {names})")
    if len(frame) < 2:
        raise InputError(f"{where}: needs at least two rows of measurements, got {len(frame)}")
    valid = list(model.states) + list(model.aliases)
    measured, sigmas = [], {}
    for name in names:
        if name == "t":
            continue
        target = name.removeprefix("sigma_")
        key = model.aliases.get(target, target)
        if key not in model.states:
            raise InputError(f"{where}: unknown column {name!r}; expected `t`, state columns "
                             f"({', '.join(valid)}) and optional `sigma_<state>` columns")
        if name.startswith("sigma_"):
            sigmas[key] = name
        else:
            if key in measured:
                raise InputError(f"{where}: state {key!r} is given twice (column {name!r} is an alias)")
            measured.append(key)
    if not measured:
        raise InputError(f"{where}: no measured state; expected columns among {', '.join(valid)}")
    columns = dict(zip(names, frame.columns))

    def numeric(name):
        raw = frame[columns[name]]
        values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if np.any(bad):
            row = int(np.argmax(bad))
            text = raw.iloc[row]
            what = "NaN (missing)" if pd.isna(text) or str(text).strip().lower() == "nan" else repr(text)
            if np.isinf(values[row]):
                what = str(values[row])
            raise InputError(f"{where}: column {name!r}, row {row + 1}: {what} is not a finite number; every "
                             f"value must be one (drop or fill the row)")
        return values

    t = numeric("t")
    step = np.diff(t)
    if np.any(step <= 0):
        row = int(np.argmax(step <= 0)) + 1
        raise InputError(f"{where}: times must be strictly increasing; row {row + 1} (t = {t[row]:g}) follows "
                         f"t = {t[row - 1]:g}")
    for key, column in sigmas.items():
        if key not in measured:
            raise InputError(f"{where}: column {column!r} gives the standard deviation of {key!r}, which is not "
                             f"measured")
    if sigmas and len(sigmas) != len(measured):
        missing = [s for s in measured if s not in sigmas]
        raise InputError(f"{where}: standard deviations are given for some states only; add sigma_ columns for "
                         f"{missing} or leave them all out")
    values = np.vstack([numeric(next(n for n in names if model.aliases.get(n, n) == s and not n.startswith("sigma_")))
                        for s in measured])
    sigma = None
    if sigmas:
        sigma = np.vstack([numeric(sigmas[s]) for s in measured])
        if np.any(sigma <= 0):
            s, row = np.argwhere(sigma <= 0)[0]
            raise InputError(f"{where}: column {sigmas[measured[s]]!r}, row {row + 1}: standard deviations must "
                             f"be positive, got {sigma[s, row]:g}")
    index = [model.state_index(s) for s in measured]
    return _Data(frame, t, measured, index, values, sigma, where)


def _uniform_grid(t: np.ndarray, a: float, b: float, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(grid, index of each data time in it): the coarsest uniform grid of [a, b] through every time."""
    points = np.unique(np.concatenate([[a], t, [b]]))
    smallest = float(np.min(np.diff(points)))
    offsets = (points - a)
    for divisions in range(1, 1001):
        spacing = smallest / divisions
        count = round((b - a) / spacing)
        if count > MAX_GRID:
            break
        spacing = (b - a) / count
        units = offsets / spacing
        if np.all(np.abs(units - np.round(units)) <= 1e-6):
            grid = np.linspace(a, b, count + 1)
            return grid, np.round((t - a) / spacing).astype(int)
    raise InputError(f"{where}: the times are not on a uniform grid of at most {MAX_GRID} points over "
                     f"[{a:g}, {b:g}] (every time must be a + k·dt for one dt); resample the measurements "
                     f"onto uniform times")


def _estimate_spec(estimate, model: Model, values: np.ndarray) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Names, lower and upper bounds of the estimated parameters (checked)."""
    if isinstance(estimate, str) or estimate is None:
        raise InputError(f"`estimate` must map parameter names to bounds (lo, hi) or None, got {estimate!r}")
    items = estimate.items() if isinstance(estimate, Mapping) else [(name, None) for name in estimate]
    names, lower, upper = [], [], []
    for name, bounds in items:
        if name not in model.param_names:
            raise InputError(f"cannot estimate {name!r}: the model has no such parameter; expected one of: "
                             f"{', '.join(model.param_names)}")
        if name in names:
            raise InputError(f"parameter {name!r} is named twice in `estimate`")
        if bounds is None:
            lo, hi = -math.inf, math.inf
        else:
            try:
                lo, hi = bounds
            except (TypeError, ValueError):
                raise InputError(f"bounds of {name!r} must be a pair (lo, hi), got {bounds!r}") from None
            lo = -math.inf if lo is None else _bound(lo, f"lower bound of {name!r}")
            hi = math.inf if hi is None else _bound(hi, f"upper bound of {name!r}")
            if not lo < hi:
                raise InputError(f"bounds of {name!r} must have lo < hi, got ({lo:g}, {hi:g})")
        if name in model.positive:
            lo = max(lo, 0.0)
        start = values[model.param_names.index(name)]
        if not lo <= start <= hi:
            raise InputError(f"the start value of {name!r}, {start:g}, is outside its bounds ({lo:g}, {hi:g}); "
                             f"give a start inside them (params={{{name!r}: ...}}, on the command line --param)")
        names.append(name)
        lower.append(lo)
        upper.append(hi)
    if not names:
        raise InputError("`estimate` must name at least one parameter")
    return names, np.array(lower), np.array(upper)


def _bound(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or math.isnan(value):
        raise InputError(f"{what} must be a number (or None / ±inf for none), got {value!r}")
    return float(value)


def _initial_spec(initial, model: Model) -> dict[int, float]:
    """Fixed components of y(a) by state index ({} for "free")."""
    if isinstance(initial, str):
        if initial != "free":
            raise InputError(f"`initial` must be 'free' or the known initial values, got {initial!r}")
        return {}
    if isinstance(initial, Mapping):
        return {model.state_index(k): _finite_float(v, f"initial value of {k!r}") for k, v in initial.items()}
    values = np.asarray(initial, dtype=object).reshape(-1)
    if values.size != model.n_states:
        raise InputError(f"`initial` must be 'free', a mapping state -> value, or {model.n_states} values, "
                         f"got {values.size}")
    return {i: _finite_float(v, f"initial value of {model.states[i]!r}") for i, v in enumerate(values)}


def _weights(weights, data: _Data, model: Model) -> np.ndarray:
    """Per measured state and time: 1/sigma, or the given relative weights (default 1)."""
    if data.sigma is not None:
        if weights is not None:
            raise InputError(f"{data.where} gives standard deviations; `weights` must then be left out")
        return 1.0 / data.sigma
    w = np.ones_like(data.values)
    if weights is None:
        return w
    if not isinstance(weights, Mapping):
        raise InputError(f"`weights` must map measured states to positive numbers, got {type(weights).__name__}")
    for name, value in weights.items():
        key = model.aliases.get(name, name)
        if key not in data.states:
            raise InputError(f"`weights` names {name!r}, which is not a measured state; measured: "
                             f"{', '.join(data.states)}")
        value = _finite_float(value, f"weight of {name!r}")
        if not value > 0:
            raise InputError(f"weight of {name!r} must be positive, got {value:g}")
        w[data.states.index(key)] = value
    return w


# -- the fit ----------------------------------------------------------------------------------------
def fit(model: Model, data, estimate, *, initial="free", weights=None, params=None, inputs=None, interval=None,
        integrator: str = "rk4", step: float | None = None, tol: float = 1e-9, integration_error: float = 0.01,
        max_iter: int = 50, method: str = "gauss-newton", guess: str | None = None, title: str | None = None,
        time_limit: float | None = None, verbose: int = 0) -> FitResult:
    """Estimate model parameters (and the initial state) from measurements.

    Parameters
    ----------
    model : Model
    data : pandas.DataFrame or path of a CSV file
        A time column ``t`` (s) plus any subset of the model's states (names or aliases), one row
        per measurement time, and optionally ``sigma_<state>`` columns: the standard deviation of
        each measurement (all measured states, or none).  The times must lie on a uniform grid of
        ``[a, b]`` (every time ``a + k·dt`` for one ``dt``; rows may be missing).
    estimate : mapping of str to (lo, hi) or None, or a sequence of names
        The parameters to estimate with their bounds (``None``, ``±inf``: none on that side).
    initial : "free", mapping or sequence
        ``"free"``: the initial state y(a) is estimated with the parameters.  Known initial values
        (a mapping state -> value for some states, the others free, or all n values) are held.
    weights : mapping of str to float, optional
        Relative weights per measured state when the data give no standard deviations (default 1
        each: ordinary least squares); the covariance is then scaled by the residual variance.
    params : mapping, optional
        Values of the fixed parameters, and the start of the estimated ones (default: the model's).
    inputs : mapping, optional
        Constant input values.
    interval : (float, float), optional
        ``(a, b)``; default: the first and last time of the data.
    integrator : {"rk4", "rk8"}
        Fixed-step flow map of the shooting segments.
    step : float, optional
        Fixed step in s (kept as given); by default chosen from the linearization and refined
        until the integration error of every estimate is within ``integration_error`` of its
        standard error.
    tol : float
        Largest scaled continuity defect ``|F_i(y_i) - y_{i+1}| / (1 + |y_{i+1}|)`` accepted.
    integration_error : float
        The largest estimated integration error of an estimate, as a fraction of its standard error
        (default 0.01; or 1e-8 relative to 1 + |value| where that is larger).
    max_iter : int
        Iterations (of Gauss-Newton, or of IPOPT) per step size.
    method : {"gauss-newton", "ipopt"}
        Generalized Gauss-Newton (default), or IPOPT on the same multiple-shooting problem (node
        states and parameters as variables, continuity as equality constraints, the bounds as
        bounds, exact Hessian by CasADi's AD); its result is verified by casbvp like Gauss-Newton's,
        without a step of Gauss-Newton, and the verdict is casbvp's.
    guess : None or "simulate"
        Where the nodes start: None (default) at the data (measured states interpolated to the grid,
        the velocity of a measured position by differentiating it smoothed, other states from a
        simulation at the start values); ``"simulate"``: every state from a simulation from the
        data's first point -- what single shooting starts from.
    title : str, optional
    time_limit : float, optional
        A wall-clock limit in seconds: no Gauss-Newton iteration or refinement starts after it (IPOPT
        gets what is left as its ``max_wall_time``); the last iterate is kept, with the status
        ``time_limit``.
    verbose : int
        > 0 prints one line per iteration on stderr.

    Returns
    -------
    FitResult
    """
    from ._time_limit import deadline_of, expired

    started = time.perf_counter()
    deadline = deadline_of(time_limit, start=started)
    if not isinstance(model, Model):
        raise InputError(f"`model` must be a casbvp Model, got {type(model).__name__}")
    if integrator not in FIT_INTEGRATORS:
        raise InputError(f"`integrator` must be one of {', '.join(FIT_INTEGRATORS)} (the fit integrates with a "
                         f"fixed step), got {integrator!r}")
    for name, value, low in (("tol", tol, 1e-15), ("integration_error", integration_error, 0.0)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low < value < 1):
            raise InputError(f"`{name}` must be a number in ({low:g}, 1), got {value!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise InputError(f"`max_iter` must be a positive integer, got {max_iter!r}")
    if method not in FIT_METHODS:
        raise InputError(f"`method` must be one of {', '.join(FIT_METHODS)}, got {method!r}")
    if guess not in (None, "simulate"):
        raise InputError(f"`guess` must be None (start at the data) or 'simulate', got {guess!r}")
    p_all = model.param_values(params)
    u = model.input_values(inputs)
    names, lower, upper = _estimate_spec(estimate, model, p_all)
    data = _read_data(data, model)
    if interval is None:
        a, b = float(data.t[0]), float(data.t[-1])
    else:
        try:
            a, b = (_finite_float(v, "`interval`") for v in interval)
        except (TypeError, ValueError):
            raise InputError(f"`interval` must be a pair (a, b), got {interval!r}") from None
        if not a < b:
            raise InputError(f"`interval` must have a < b, got ({a:g}, {b:g})")
        outside = (data.t < a - 1e-12 * max(1.0, abs(a))) | (data.t > b + 1e-12 * max(1.0, abs(b)))
        if np.any(outside):
            row = int(np.argmax(outside))
            raise InputError(f"{data.where}: times must lie in the interval [{a:g}, {b:g}]; row {row + 1} "
                             f"(t = {data.t[row]:g}) is outside")
    fixed = _initial_spec(initial, model)
    w = _weights(weights, data, model)
    grid, at = _uniform_grid(data.t, a, b, data.where)
    n, n_e = model.n_states, len(names)
    free0 = [i for i in range(n) if i not in fixed]
    n_z = len(free0) + n_e
    n_obs = data.values.size
    if n_obs <= n_z:
        raise InputError(f"{data.where}: {n_obs} measurements for {n_z} unknowns ({len(free0)} initial states, "
                         f"{n_e} parameters): need more measurements than unknowns")
    if step is not None and (isinstance(step, bool) or not isinstance(step, (int, float)) or not step > 0
                             or not math.isfinite(step)):
        raise InputError(f"`step` must be a positive number of seconds, got {step!r}")

    problem = _Problem(model, data, w, grid, at, names, lower, upper, p_all, u, fixed, integrator)
    Y = problem.start_nodes(guess)
    omega = problem.omega(Y)
    p = p_all[problem.param_index].copy()
    refinements, log, backends = [], [], []
    steps = None
    total_iterations = 0
    while True:
        flow, note = problem.flow(step, omega, steps)
        if method == "ipopt":
            Y, p, backend = _ipopt(problem, flow, Y, p, tol, max_iter, verbose, deadline)
            backends.append(backend)
            # casbvp's own check of IPOPT's point: the Gauss-Newton conditions, and no step taken.
            outcome = _gauss_newton(problem, flow, Y, p, tol, 0, log, verbose, None)
            if outcome["status"] is FitStatus.MAX_ITER:
                outcome["status"] = FitStatus.TIME_LIMIT if expired(deadline) else FitStatus.NOT_CONVERGED
        else:
            outcome = _gauss_newton(problem, flow, Y, p, tol, max_iter, log, verbose, deadline)
        total_iterations += outcome["iterations"]
        Y, p = outcome["Y"], outcome["p"]
        if outcome["status"] not in (FitStatus.CONVERGED, FitStatus.NOT_IDENTIFIABLE):
            check = None
            break
        check = _integration_check(problem, flow, outcome, integration_error)
        refinements.append({"step": flow.h, "steps_per_segment": flow.steps_per_segment,
                            "iterations": outcome["iterations"], "error_ratio": check["ratio"],
                            "trusted": check["trusted"]})
        if check["ok"] or step is not None or len(refinements) > _MAX_REFINEMENTS:
            break
        if expired(deadline):  # the integration error is reported as not reached
            break
        from .solvers.accuracy import TARGET

        factor = (max(check["ratio"], 1.0) / TARGET) ** (1.0 / check["order"]) if check["trusted"] else 2.0
        steps = flow.steps_per_segment * int(min(16, max(2, math.ceil(factor))))
    result = _result(problem, flow, outcome, check, note, refinements, log, total_iterations, step, tol, title,
                     time.perf_counter() - started)
    result.stats["method"] = method
    if backends:
        result.stats["backend"] = backends
        result.stats["iterations"] = sum(b["iterations"] for b in backends)
        result.message += f" (IPOPT: {backends[-1]['return_status']})"
    return result


_MAX_REFINEMENTS = 4


class _Problem:
    """What stays fixed through the iteration: data on the grid, weights, indices, bounds."""

    def __init__(self, model, data, w, grid, at, names, lower, upper, p_all, u, fixed, integrator):
        self.model, self.data, self.w, self.grid, self.at = model, data, w, grid, at
        self.names, self.lower, self.upper = names, lower, upper
        self.param_index = [model.param_names.index(k) for k in names]
        self.q_base = np.concatenate([p_all, u])
        self.fixed = fixed
        self.n = model.n_states
        self.free0 = [i for i in range(self.n) if i not in fixed]
        self.integrator = integrator
        self.obs = np.array(data.index)
        # Columns of the condensed sensitivities (y_0, p) that are unknowns: free initial states, parameters.
        self.columns = self.free0 + [self.n + k for k in range(len(names))]

    def q(self, p: np.ndarray) -> np.ndarray:
        q = self.q_base.copy()
        q[self.param_index] = p
        return q

    @property
    def labels(self) -> list[str]:
        """Names of the unknowns z = (free initial states, parameters)."""
        return [f"{self.model.states[i]}(a)" for i in self.free0] + list(self.names)

    # -- start ----------------------------------------------------------------------------------
    def start_nodes(self, guess) -> np.ndarray:
        model, data, grid = self.model, self.data, self.grid
        n, K = self.n, len(grid) - 1
        Y = np.zeros((n, K + 1))
        known = np.zeros(n, dtype=bool)
        for row, i in enumerate(data.index):
            Y[i] = np.interp(grid, data.t, data.values[row])
            known[i] = True
        omega = self.omega(None)
        for x, v in model.pairs:
            ix, iv = model.state_index(x), model.state_index(v)
            if known[ix] and not known[iv]:
                Y[iv] = _derivative(Y[ix], grid[1] - grid[0], omega)
                known[iv] = True
        for i, value in self.fixed.items():
            Y[i, 0] = value
        if guess == "simulate" or not np.all(known):
            from .solvers.shooting import simulate_nodes

            flow, _ = self.flow(None, self.omega(Y), None)
            simulated = simulate_nodes(flow, Y[:, 0], self.q(self.q_base[self.param_index]))
            rows = np.arange(n) if guess == "simulate" else np.flatnonzero(~known)
            Y[rows, 1:] = simulated[rows, 1:]
        return Y

    def omega(self, Y) -> float:
        """The fastest |eigenvalue| of the linearization over (a sample of) the start nodes."""
        p = self.q_base[: len(self.model.param_names)]
        u = self.q_base[len(self.model.param_names):]
        points = [np.zeros(self.n)] if Y is None else [Y[:, j] for j in np.linspace(0, Y.shape[1] - 1, 25).astype(int)]
        rates = [self.model.fastest_rate(self.grid[0], y, p, u)[0] for y in points]
        finite = [r for r in rates if math.isfinite(r)]
        return max(finite) if finite else 1.0

    def flow(self, step, omega, steps):
        """The flow map over the grid with sensitivities in the estimated parameters (cached on the
        model with solve's flows)."""
        from .integrators import make_flow
        from .solvers.shooting import _flow_for

        H = self.grid[1] - self.grid[0]
        if steps is not None:
            step = H / steps
        key = ("fit", self.integrator, self.grid.tobytes(), step, tuple(self.param_index), omega)
        flow, note, _, _, _ = _flow_for(self.model, key, lambda: make_flow(
            self.model, self.grid, self.integrator, step=step, sens_index=tuple(self.param_index), omega_max=omega),
            False)
        return flow, note

    # -- residuals --------------------------------------------------------------------------------
    def measurement_residual(self, Y) -> np.ndarray:
        """w · (model - data), (s, J)."""
        return self.w * (Y[self.obs][:, self.at] - self.data.values)

    def reduced_jacobian(self, G) -> np.ndarray:
        """∂r/∂z from the condensed node sensitivities G (K+1, n, n + n_e), rows as r.ravel()."""
        picked = G[self.at][:, self.obs][:, :, self.columns]  # (J, s, n_z)
        return (picked.transpose(1, 0, 2) * self.w[:, :, None]).reshape(-1, len(self.columns))


def _derivative(x: np.ndarray, dt: float, omega: float) -> np.ndarray:
    """d/dt of a noisy sampled signal by local cubics (Savitzky-Golay) over about an eighth of the
    fastest linearized period: their smoothing keeps the noise of difference quotients out."""
    span = (2 * math.pi / omega / 8) if omega > 0 else 10 * dt
    half = int(min((len(x) - 1) // 2, max(2, round(span / dt / 2))))
    if half < 2:
        return np.gradient(x, dt)
    offsets = np.arange(-half, half + 1, dtype=float)
    fit = np.linalg.pinv(np.vander(offsets, 4, increasing=True))  # cubic coefficients from a window
    out = np.empty_like(x)
    # Interior: the slope of the window's cubic at its centre, one convolution.
    out[half:-half] = np.convolve(x, fit[1][::-1], mode="valid") / dt
    # Ends: the slope of the first (last) window's cubic at the points it covers.
    for window, points in ((x[: 2 * half + 1], offsets[:half]), (x[-2 * half - 1:], offsets[-half:])):
        c = fit @ window
        slope = (c[1] + 2 * c[2] * points + 3 * c[3] * points**2) / dt
        if points[0] < 0:
            out[:half] = slope
        else:
            out[-half:] = slope
    return out


def _condense(S: np.ndarray, c: np.ndarray, n: int, offsets_only: bool = False):
    """Node sensitivities G_i = ∂y_i/∂(y_0, p) and offsets e_i of the linearized continuity
    constraints Δy_{i+1} = A_i Δy_i + B_i Δp + c_i (S: (n, n + n_e, K), c: (n, K)); with
    ``offsets_only`` the offsets alone (G is None)."""
    K = S.shape[2]
    blocks = np.ascontiguousarray(S.transpose(2, 0, 1))
    e = np.empty((K + 1, n))
    e[0] = 0.0
    if offsets_only:
        for i in range(K):
            e[i + 1] = blocks[i, :, :n] @ e[i] + c[:, i]
        return None, e
    G = np.empty((K + 1, n, S.shape[1]))
    G[0] = np.eye(n, S.shape[1])
    for i in range(K):
        A = blocks[i, :, :n]
        np.matmul(A, G[i], out=G[i + 1])
        G[i + 1, :, n:] += blocks[i, :, n:]
        e[i + 1] = A @ e[i] + c[:, i]
    return G, e


def _scaled_defects(end, Y) -> np.ndarray:
    """Continuity defects scaled by 1 + |y| of the node they land on, as solve's verification."""
    return np.abs(end - Y[:, 1:]) / (1.0 + np.abs(Y[:, 1:]))


class _Linear:
    """The linearized problem at one point: residuals, defects, condensed Jacobian, its SVD."""

    def __init__(self, problem, flow, Y, p):
        self.Y, self.p = Y, p
        q = problem.q(p)
        end, S = flow.sensitivities(Y[:, :-1], q)
        self.end, self.S = end, S
        self.c = end - Y[:, 1:]
        self.finite = bool(np.all(np.isfinite(self.c)) and np.all(np.isfinite(S)))
        self.r = problem.measurement_residual(Y)
        if not self.finite:
            return
        self.G, self.e = _condense(S, self.c, problem.n)
        self.J = problem.reduced_jacobian(self.G)
        e_obs = self.e[problem.at][:, problem.obs].T
        self.r_lin = (self.r + problem.w * e_obs).ravel()
        self.defect = float(np.max(_scaled_defects(end, Y))) if self.c.size else 0.0
        self.scale = np.linalg.norm(self.J, axis=0)
        self.scale[self.scale == 0] = 1.0
        U, sv, Vt = np.linalg.svd(self.J / self.scale, full_matrices=False)
        self.U, self.sv, self.Vt = U, sv, Vt
        self.growth = float(np.max(np.linalg.norm(self.G.reshape(self.G.shape[0], -1), axis=1)))


def _free_step(lin: _Linear, mu: float) -> np.ndarray:
    """The step z of min |r_lin + J z|² + mu·|D z|² without bounds (D: the column norms of J), by
    the scaled SVD; directions the data do not determine (singular values below RANK_TOL) get none."""
    keep = lin.sv > RANK_TOL * lin.sv[0]
    coeff = -(lin.U.T @ lin.r_lin)
    return (lin.Vt.T @ np.where(keep, lin.sv * coeff / (lin.sv**2 + mu), 0.0)) / lin.scale


def _bounded_step(lin: _Linear, problem: _Problem, mu: float) -> np.ndarray:
    """The step z of the condensed least-squares problem min |r_lin + J z|² + mu·|D z|² within the
    parameters' bounds: the free step when no bound binds, else bounded-variable least squares."""
    n0 = len(problem.free0)
    lo = np.concatenate([np.full(n0, -np.inf), problem.lower - lin.p])
    hi = np.concatenate([np.full(n0, np.inf), problem.upper - lin.p])
    sv = lin.sv
    z = _free_step(lin, mu)
    if np.all(z >= lo - 1e-15 * (1 + np.abs(lo))) and np.all(z <= hi + 1e-15 * (1 + np.abs(hi))):
        return np.clip(z, lo, hi)
    from scipy.optimize import lsq_linear

    A = lin.J / lin.scale
    # Damping keeps the bounded problem well posed where the data do not determine a direction.
    damping = math.sqrt(max(mu, (RANK_TOL * sv[0]) ** 2))
    A = np.vstack([A, damping * np.eye(A.shape[1])])
    rhs = np.concatenate([-lin.r_lin, np.zeros(A.shape[1])])
    # bvls needs lo < hi: a variable sitting at its bound on the one side keeps a sliver of the other.
    lo_s, hi_s = lo * lin.scale, hi * lin.scale
    pinned = hi_s - lo_s <= 0
    hi_s = np.where(pinned, lo_s + 1e-300, hi_s)
    solution = lsq_linear(A, rhs, bounds=(lo_s, hi_s), method="bvls")
    return np.clip(solution.x / lin.scale, lo, hi)


def _statistics(lin: _Linear, problem: _Problem, active: np.ndarray) -> dict:
    """Covariance of z (NaN where undetermined), from the scaled SVD of the reduced Jacobian with
    the columns of parameters held at a bound removed."""
    n_z = lin.J.shape[1]
    keep = np.flatnonzero(~active)
    scale = lin.scale[keep]
    if keep.size == n_z:
        sv, Vt = lin.sv, lin.Vt
    elif keep.size:
        _, sv, Vt = np.linalg.svd(lin.J[:, keep] / scale, full_matrices=False)
    else:
        sv, Vt = np.zeros(0), np.zeros((0, 0))
    rank_ok = sv > RANK_TOL * (sv[0] if sv.size else 1.0)
    rank = int(np.count_nonzero(rank_ok))
    null = Vt[~rank_ok]  # rows: null directions in scaled coordinates
    undetermined = np.zeros(n_z, dtype=bool)
    if null.size:
        undetermined[keep] = np.max(np.abs(null), axis=0) > NULL_WEIGHT
    inverse = (Vt[rank_ok].T / sv[rank_ok] ** 2) @ Vt[rank_ok]
    cov_scaled = np.zeros((n_z, n_z))
    cov_scaled[np.ix_(keep, keep)] = inverse / np.outer(scale, scale)
    n_obs = lin.r.size
    dof = n_obs - rank
    rss = float(np.sum(lin.r**2))
    variance = 1.0 if problem.data.sigma is not None else (rss / dof if dof > 0 else math.nan)
    cov = cov_scaled * variance
    cov[undetermined | active, :] = np.nan
    cov[:, undetermined | active] = np.nan
    ratio = float(sv[-1] / sv[0]) if sv.size and sv[0] > 0 else 0.0
    nulls = []
    labels = problem.labels
    for row in null:
        direction = np.zeros(n_z)
        direction[keep] = row / scale  # in the unknowns' own units
        involved = np.flatnonzero(np.abs(row) > NULL_WEIGHT)
        biggest = direction[keep[np.argmax(np.abs(row))]]
        nulls.append({labels[keep[k]]: float(direction[keep[k]] / biggest) for k in involved})
    return {"cov": cov, "rank": rank, "dof": dof, "rss": rss, "variance": variance, "ratio": ratio,
            "undetermined": undetermined, "null": nulls, "singular_values": sv}


# A parameter this close to a bound (relative to 1 + |bound|) sits at it: Gauss-Newton's bounded
# steps land on it exactly, IPOPT's interior points stop a little inside.
BOUND_MARGIN = 1e-8


def _at_bounds(problem: _Problem, p: np.ndarray, slack=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Which parameters sit at their lower and at their upper bound (within ``slack`` more)."""
    lower = np.where(np.isfinite(problem.lower), problem.lower, -np.inf)
    upper = np.where(np.isfinite(problem.upper), problem.upper, np.inf)
    with np.errstate(invalid="ignore"):
        at_lower = np.isfinite(lower) & (p <= lower + BOUND_MARGIN * (1 + np.abs(np.nan_to_num(lower))) + slack)
        at_upper = np.isfinite(upper) & (p >= upper - BOUND_MARGIN * (1 + np.abs(np.nan_to_num(upper))) - slack)
    return at_lower, at_upper


def _active_bounds(problem: _Problem, p: np.ndarray, lin: _Linear, z: np.ndarray, se: np.ndarray) -> np.ndarray:
    """Unknowns held at a bound: within the convergence test's resolution of it (a fraction of the
    standard error ``se`` they would have if free: an interior point stops a little inside), the
    bounded step z takes them onto it, and the gradient of the linearized problem at z points beyond
    it (a positive multiplier of the bound)."""
    n0 = len(problem.free0)
    active = np.zeros(n0 + len(p), dtype=bool)
    slack = np.where(np.isfinite(se[n0:]), STEP_SE_FRACTION * se[n0:], 0.0)
    at_lower, at_upper = _at_bounds(problem, p, slack)
    if not (np.any(at_lower) or np.any(at_upper)):
        return active
    gradient = (lin.J.T @ (lin.r_lin + lin.J @ z))[n0:]
    onto_lower, onto_upper = _at_bounds(problem, p + z[n0:])
    active[n0:] = (at_lower & onto_lower & (gradient > 0)) | (at_upper & onto_upper & (gradient < 0))
    return active


def _converged_step(z: np.ndarray, se: np.ndarray, values: np.ndarray) -> bool:
    limit = np.where(np.isfinite(se), STEP_SE_FRACTION * se, 0.0) + XTOL * (1 + np.abs(values))
    return bool(np.all(np.abs(z) <= limit))


def _gauss_newton(problem, flow, Y, p, tol, max_iter, log, verbose, deadline) -> dict:
    """Generalized Gauss-Newton from (Y, p) on this flow; the outcome at the last accepted point."""
    import sys

    from ._time_limit import expired

    Y, p = Y.copy(), p.copy()
    n0 = len(problem.free0)
    rho, mu = 0.0, 0.0
    status = FitStatus.MAX_ITER
    lin = _Linear(problem, flow, Y, p)
    if not lin.finite:
        return {"status": FitStatus.NON_FINITE, "Y": Y, "p": p, "lin": lin, "iterations": 0, "stats": None,
                "active": None, "z": None}
    iterations = 0
    for iteration in range(max_iter + 1):
        z = _bounded_step(lin, problem, 0.0)
        free = _statistics(lin, problem, np.zeros(lin.J.shape[1], dtype=bool))
        active = _active_bounds(problem, p, lin, z, np.sqrt(np.abs(np.diag(free["cov"]))))
        stats = free if not np.any(active) else _statistics(lin, problem, active)
        values = np.concatenate([Y[problem.free0, 0], p])
        se = np.sqrt(np.abs(np.diag(stats["cov"])))
        z_check = np.where(active | stats["undetermined"], 0.0, z)
        f = 0.5 * float(np.sum(lin.r**2))
        entry = {"iteration": iteration, "objective": f, "defect": lin.defect,
                 "step_over_se": float(np.nanmax(np.abs(z_check) / np.where(se > 0, se, np.nan), initial=0.0)),
                 "mu": mu}
        log.append(entry)
        if verbose:
            print(f"fit {iteration:3d}: objective {f:.6e}, defect {lin.defect:.1e}, step/se "
                  f"{entry['step_over_se']:.1e}, mu {mu:.1e}", file=sys.stderr)
        if lin.defect <= tol and _converged_step(z_check, se, values):
            status = FitStatus.NOT_IDENTIFIABLE if np.any(stats["undetermined"][n0:]) else FitStatus.CONVERGED
            break
        if iteration == max_iter:
            break
        if expired(deadline):
            status = FitStatus.TIME_LIMIT
            break
        h = float(np.sum(np.abs(lin.c)))
        accepted = False
        while mu <= 1e10:
            if mu > 0:
                z = _bounded_step(lin, problem, mu)
            model_value = 0.5 * float(np.sum((lin.r_lin + lin.J @ z) ** 2))
            if h > 0:
                rho = max(rho, 2.0 * (model_value - f) / h + 1e-12)
            predicted = f - model_value + rho * h
            dY = (lin.G[:, :, problem.columns] @ z) + lin.e  # (K+1, n)
            dY = dY.T
            dp = z[n0:]
            alpha = 1.0
            while alpha >= 1.0 / 64:
                Y_t, p_t = Y + alpha * dY, np.clip(p + alpha * dp, problem.lower, problem.upper)
                for i, value in problem.fixed.items():
                    Y_t[i, 0] = value
                end = flow.propagate(Y_t[:, :-1], problem.q(p_t))
                r_t = problem.measurement_residual(Y_t)
                phi_t = 0.5 * float(np.sum(r_t**2)) + rho * float(np.sum(np.abs(end - Y_t[:, 1:])))
                if math.isfinite(phi_t) and phi_t <= f + rho * h - 1e-4 * alpha * max(predicted, 0.0):
                    accepted = True
                    break
                alpha /= 2
            if accepted:
                break
            mu = max(4 * mu, 1e-4)
        if not accepted:
            status = FitStatus.NO_PROGRESS
            break
        entry["alpha"] = alpha
        mu = 0.0 if mu < 1e-3 else mu / 4
        Y, p = Y_t, p_t
        iterations += 1
        lin = _Linear(problem, flow, Y, p)
        if not lin.finite:
            status = FitStatus.NON_FINITE
            break
    return {"status": status, "Y": Y, "p": p, "lin": lin, "iterations": iterations, "stats": stats,
            "active": active, "z": z}


def _ipopt(problem, flow, Y, p, tol, max_iter, verbose, deadline):
    """IPOPT on the multiple-shooting problem: the node states and the parameters are the variables,
    continuity the equality constraints, 1/2·|r|² the objective; warm-started from (Y, p)."""
    import casadi as ca

    n, K, n_e = problem.n, len(problem.grid) - 1, len(p)
    w = ca.MX.sym("w", n * (K + 1) + n_e)
    Y_sym = ca.reshape(w[: n * (K + 1)], n, K + 1)
    p_sym = w[n * (K + 1):]
    q = ca.vertcat(*[p_sym[problem.param_index.index(i)] if i in problem.param_index else problem.q_base[i]
                     for i in range(len(problem.q_base))])
    end = flow.symbolic_flow_map(Y_sym[:, :-1], ca.DM(problem.grid[None, :-1]), q)
    at = problem.at.tolist()
    r = ca.vertcat(*[ca.DM(problem.w[s]) * (Y_sym[int(i), at].T - ca.DM(problem.data.values[s]))
                     for s, i in enumerate(problem.obs)])
    options = {"ipopt.print_level": 5 if verbose else 0, "print_time": False, "ipopt.sb": "yes",
               "ipopt.max_iter": int(max_iter), "ipopt.tol": 1e-10, "ipopt.constr_viol_tol": tol * 1e-2,
               "error_on_fail": False, "show_eval_warnings": False}
    if deadline is not None:
        from ._time_limit import left

        options["ipopt.max_wall_time"] = left(deadline)
    solver = ca.nlpsol("casbvp_fit_ipopt", "ipopt", {"x": w, "f": 0.5 * ca.sumsqr(r), "g": ca.vec(end - Y_sym[:, 1:])},
                       options)
    lbx, ubx = np.full(w.numel(), -np.inf), np.full(w.numel(), np.inf)
    for i, value in problem.fixed.items():
        lbx[i] = ubx[i] = value
    lbx[n * (K + 1):], ubx[n * (K + 1):] = problem.lower, problem.upper
    x0 = np.concatenate([Y.T.ravel(), p])
    out = solver(x0=np.clip(x0, lbx, ubx), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    x = np.array(out["x"]).reshape(-1)
    backend = {"return_status": str(stats.get("return_status", "unknown")), "iterations": int(stats.get("iter_count", 0))}
    return x[: n * (K + 1)].reshape(K + 1, n).T.copy(), np.clip(x[n * (K + 1):], problem.lower, problem.upper), backend


def _integration_check(problem, flow, outcome, fraction) -> dict:
    """Integration error of the estimates: the linearized change of z towards the solution with
    half the step and with a quarter of it; for order p the first is (1 - 2^-p) of the error and
    the second (1 - 4^-p), so their difference is 2^-p of the first."""
    from .integrators import refined
    from .solvers.accuracy import DEFAULT_ACCURACY, ORDER_SLACK, ORDERS

    lin, stats = outcome["lin"], outcome["stats"]
    order = ORDERS[flow.name]
    half = refined(flow)
    quarter = refined(half)
    q = problem.q(outcome["p"])
    keep = ~(outcome["active"] | stats["undetermined"])

    def change(finer):
        c = finer.propagate(lin.Y[:, :-1], q) - lin.Y[:, 1:]
        _, e = _condense(lin.S, c, problem.n, offsets_only=True)
        e_obs = (problem.w * e[problem.at][:, problem.obs].T).ravel()
        dz = np.zeros(lin.J.shape[1])
        if np.any(keep):
            dz[keep] = np.linalg.lstsq(lin.J[:, keep], -e_obs, rcond=None)[0]
        return dz

    dz_half, dz_quarter = change(half), change(quarter)
    values = np.concatenate([lin.Y[problem.free0, 0], outcome["p"]])
    se = np.sqrt(np.abs(np.diag(stats["cov"])))
    target = np.maximum(np.where(np.isfinite(se), fraction * se, 0.0), DEFAULT_ACCURACY * (1 + np.abs(values)))
    error = np.abs(dz_half) / (1 - 2.0**-order)
    ratio = float(np.max(np.where(keep, error / target, 0.0)))
    tail = float(np.max(np.where(keep, np.abs(dz_quarter - dz_half) / target, 0.0)))
    lead = float(np.max(np.where(keep, np.abs(dz_half) / target, 0.0)))
    # Trusted when the estimate behaves like the method's order, or when both changes are at the
    # level of rounding against the target.
    observed = lead / tail if tail > 0 else math.inf
    trusted = bool(lead <= 1e-3 or observed >= 2.0 ** (order - ORDER_SLACK))
    return {"ok": bool(trusted and ratio <= 1.0), "ratio": ratio, "trusted": trusted, "order": order,
            "error": dict(zip(problem.labels, error.tolist())), "observed_ratio": observed,
            "target": dict(zip(problem.labels, target.tolist()))}


# -- the result -------------------------------------------------------------------------------------
def _result(problem, flow, outcome, check, note, refinements, log, iterations, step, tol, title, wall):
    from scipy import special

    data = problem.data
    status = outcome["status"]
    lin = outcome["lin"]
    stats = outcome["stats"]
    Y, p = outcome["Y"], outcome["p"]
    labels = problem.labels
    n0 = len(problem.free0)
    warnings = []
    if status in (FitStatus.CONVERGED, FitStatus.NOT_IDENTIFIABLE) and check is not None and not check["ok"]:
        if status is FitStatus.CONVERGED:
            status = FitStatus.ACCURACY_NOT_REACHED
        why = "not trusted (it does not behave like the method's order)" if not check["trusted"] else \
            f"{check['ratio']:.2g} times the target"
        warnings.append(f"the integration error of the estimates is {why}" +
                        (f"; step {flow.h:.4g} s fixed by the caller" if step is not None else ""))
    if stats is None:
        lin_ok = False
        cov = np.full((len(labels),) * 2, np.nan)
        dof, rss, variance, ratio, nulls = 0, float(np.nansum(lin.r**2)), math.nan, math.nan, []
        undetermined = np.zeros(len(labels), dtype=bool)
        active = np.zeros(len(labels), dtype=bool)
    else:
        lin_ok = True
        cov, dof, rss, variance = stats["cov"], stats["dof"], stats["rss"], stats["variance"]
        ratio, nulls, undetermined, active = stats["ratio"], stats["null"], stats["undetermined"], outcome["active"]
    if status not in (FitStatus.CONVERGED, FitStatus.NOT_IDENTIFIABLE, FitStatus.ACCURACY_NOT_REACHED):
        # Not an optimum: the linearization there is no covariance of an estimate.
        cov = np.full_like(cov, np.nan)
    known_sigma = data.sigma is not None
    quantile = float(special.ndtri(0.975) if known_sigma else special.stdtrit(max(dof, 1), 0.975))
    values = np.concatenate([Y[problem.free0, 0], p])
    se = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    if lin_ok:
        for direction in nulls:
            if any(k in problem.names for k in direction):
                terms = ", ".join(f"{k} by {v:+.4g}·δ" for k, v in direction.items())
                warnings.append(f"not identifiable: changing {terms} leaves the fitted response unchanged "
                                f"(to first order); only a combination of {', '.join(direction)} is determined")
            else:
                warnings.append(f"the data do not determine the initial state(s) {', '.join(direction)}")
        if RANK_TOL <= ratio < NEAR_SINGULAR:
            warnings.append(f"nearly not identifiable: the reduced Jacobian's singular values span a ratio of "
                            f"{ratio:.1e} (see the correlations)")
        names = problem.names
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                value = corr[n0 + i, n0 + j]
                if math.isfinite(value) and abs(value) >= STRONG_CORRELATION:
                    warnings.append(f"{names[i]} and {names[j]} are strongly correlated ({value:+.4f}): the data "
                                    f"determine mainly a combination of them")
        for k, name in enumerate(names):
            if active[n0 + k]:
                side = "lower" if abs(p[k] - problem.lower[k]) < abs(p[k] - problem.upper[k]) else "upper"
                bound = problem.lower[k] if side == "lower" else problem.upper[k]
                warnings.append(f"{name} is held at its {side} bound {bound:g} (the data ask for a value beyond "
                                f"it): no confidence interval")
        if known_sigma and dof > 0:
            chi2 = rss / dof
            low, high = special.chdtri(dof, [0.9995, 0.0005]) / dof
            if not low <= chi2 <= high:
                warnings.append(f"the residuals do not match the given standard deviations: reduced chi² "
                                f"{chi2:.3g}, expected within [{low:.3g}, {high:.3g}] (99.9 %)")
        residual = lin.r / problem.w
        for s, name in enumerate(data.states):
            series = residual[s] - residual[s].mean()
            denominator = float(series @ series)
            # Residuals at the level of the integration error (data without noise) are smooth by nature.
            exact = math.sqrt(denominator / series.size) <= 1e-8 * float(np.max(np.abs(data.values[s])))
            if denominator > 0 and series.size > 10 and not exact:
                lag1 = float(series[1:] @ series[:-1]) / denominator
                if abs(lag1) > max(0.2, 4 / math.sqrt(series.size)):
                    warnings.append(f"the residuals of {name} are correlated in time (lag-1 autocorrelation "
                                    f"{lag1:.2f}): the model may not describe the data, or the noise is not white; "
                                    f"the confidence intervals assume independent errors")
    identified = [k for k in problem.names if not undetermined[labels.index(k)]]
    message = f"{status.value}: {status.advice}"
    if status is FitStatus.NOT_IDENTIFIABLE:
        undetermined_names = [k for k in problem.names if undetermined[labels.index(k)]]
        message += f" (not identifiable: {', '.join(undetermined_names)})"
    held = [k for i, k in enumerate(problem.names) if active[n0 + i]]
    if held:
        message += f" ({', '.join(held)} held at a bound, not by the data)"
    result_stats = {
        "iterations": iterations, "wall_time": wall, "log": log, "refinements": refinements,
        "integrator": flow.name, "step": flow.h, "steps_per_segment": flow.steps_per_segment,
        "segments": flow.n_segments, "step_note": note,
        "max_defect": lin.defect if lin_ok else math.nan, "tol": tol,
        "optimality": log[-1]["step_over_se"] if log else math.nan,
        "gradient": _gradient_cosine(lin, active) if lin_ok else math.nan,
        "conditioning": lin.growth if lin_ok else math.nan,
        "singular_value_ratio": ratio, "null_directions": nulls,
        "integration_error": None if check is None else check["error"],
        "integration_target": None if check is None else check["target"],
        "integration_trusted": None if check is None else check["trusted"],
        "dof": dof, "rss": rss, "residual_variance": variance, "sigma_given": known_sigma,
        "quantile": quantile, "n_measurements": int(lin.r.size), "n_unknowns": len(labels),
        "identified": identified,
    }
    return FitResult(problem=problem, flow=flow, Y=Y, p=p, values=values, se=se, cov=cov, corr=corr,
                     quantile=quantile, status=status, message=message, warnings=warnings, stats=result_stats,
                     lin=lin if lin_ok else None, title=title)


def _gradient_cosine(lin, active) -> float:
    """The projected gradient Jᵀr of the reduced problem, each component as the cosine between the
    residual and that column (scale-free), largest over the unknowns not held at a bound."""
    norm_r = float(np.linalg.norm(lin.r_lin))
    if norm_r == 0:
        return 0.0
    g = (lin.J.T @ lin.r_lin) / (np.linalg.norm(lin.J, axis=0) + 1e-300) / norm_r
    return float(np.max(np.where(active, 0.0, np.abs(g)), initial=0.0))


class FitResult:
    """Result of :func:`fit`.

    Attributes
    ----------
    success : bool
        ``status is FitStatus.CONVERGED``.
    status : FitStatus
    message : str
    warnings : list of str
        What a reader of the estimates must know: parameters not identifiable, strong correlations,
        bounds that hold a parameter, residuals inconsistent with the given sigmas or correlated in time.
    estimates, std_errors : dict
        Estimated parameters and their standard errors (NaN where undetermined or at a bound, and
        all NaN when the iteration stopped short of an optimum: the estimates are then its last iterate).
    ci : dict of (float, float)
        95 % confidence intervals (Student t with the residual's degrees of freedom; normal when the
        data give standard deviations).
    covariance, correlation : pandas.DataFrame
        Of the estimated parameters.
    initial_state : dict
        y(a) as fitted (free components estimated, fixed ones as given); ``initial_std_errors``.
    params : dict
        Every parameter of the model, the estimated ones at their estimates.
    trajectory : pandas.DataFrame
        The fitted states at the grid points (``t`` and one column per state).
    residuals : pandas.DataFrame
        ``t`` and, per measured state, data minus fit.
    stats : dict
        Iterations, log, the integration step and its error estimate, residual variance, degrees of
        freedom, the largest continuity defect, optimality (remaining step over standard error),
        the projected gradient (cosines), singular-value ratio and null directions, conditioning
        (the largest norm of the condensed sensitivities ∂y_i/∂(y_0, p)).
    """

    def __init__(self, *, problem, flow, Y, p, values, se, cov, corr, quantile, status, message, warnings, stats,
                 lin, title):
        import pandas as pd

        self.model = problem.model
        self._problem, self.flow, self._lin = problem, flow, lin
        self.t_nodes, self.y_nodes = problem.grid, Y
        self.q = problem.q(p)
        self.status, self.message, self.warnings, self.stats = status, message, warnings, stats
        self.success = status is FitStatus.CONVERGED
        self.title = title or f"{self.model.name}: fit of {', '.join(problem.names)}"
        labels = problem.labels
        n0 = len(problem.free0)
        self.names = list(problem.names)
        self.estimates = dict(zip(self.names, map(float, p)))
        self.std_errors = dict(zip(self.names, map(float, se[n0:])))
        self.ci = {k: (v - quantile * s, v + quantile * s) for k, v, s in zip(self.names, p, se[n0:])}
        self.bounds = {k: (float(lo), float(hi)) for k, lo, hi in zip(self.names, problem.lower, problem.upper)}
        self._cov_all, self._labels = cov, labels
        self.covariance = pd.DataFrame(cov[n0:, n0:], index=self.names, columns=self.names)
        self.correlation = pd.DataFrame(corr[n0:, n0:], index=self.names, columns=self.names)
        self.initial_state = dict(zip(self.model.states, map(float, Y[:, 0])))
        self.initial_std_errors = {s: (float(se[problem.free0.index(i)]) if i in problem.free0 else 0.0)
                                   for i, s in enumerate(self.model.states)}
        self.params = dict(zip(self.model.param_names, self.q[: len(self.model.param_names)].tolist()))
        self.data = problem.data.frame
        self.trajectory = pd.DataFrame(Y.T, columns=list(self.model.states))
        self.trajectory.insert(0, "t", problem.grid)
        fitted = Y[problem.obs][:, problem.at]
        self.residuals = pd.DataFrame((problem.data.values - fitted).T, columns=problem.data.states)
        self.residuals.insert(0, "t", problem.data.t)
        self.quantile = quantile

    def __call__(self, t) -> np.ndarray:
        """The fitted states at times t (n_states, len(t)), re-integrated from the nodes."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return self.flow.dense(self.y_nodes, self.q, t)

    def band(self) -> np.ndarray:
        """Standard error of each fitted state at the grid points (n_states, K+1), from the covariance
        of (y(a), p): the pointwise band of the fitted trajectory is ± quantile times it."""
        if self._lin is None:
            return np.full_like(self.y_nodes, np.nan)
        G = self._lin.G[:, :, self._problem.columns]
        cov = np.nan_to_num(self._cov_all, nan=0.0)
        return np.sqrt(np.maximum(np.einsum("kiz,zw,kiw->ik", G, cov, G), 0.0))

    def summary(self) -> dict:
        """JSON-ready summary: outcome, estimates with standard errors and intervals, correlations,
        initial state, residual statistics, integration and iteration statistics."""
        from .solution import _jsonable

        problem = self._problem
        estimates = {}
        for k in self.names:
            lo, hi = self.bounds[k]
            estimates[k] = {"value": self.estimates[k], "std_error": self.std_errors[k], "ci95": list(self.ci[k]),
                            "lower": lo, "upper": hi}
        residuals = {}
        sigma = None if problem.data.sigma is None else problem.data.sigma
        for s, name in enumerate(problem.data.states):
            values = self.residuals[name].to_numpy()
            residuals[name] = {"rms": float(np.sqrt(np.mean(values**2))), "max_abs": float(np.max(np.abs(values))),
                               "sigma": float(np.mean(sigma[s])) if sigma is not None else
                               float(math.sqrt(self.stats["residual_variance"]) / np.mean(problem.w[s]))
                               if math.isfinite(self.stats["residual_variance"]) else None}
        stats = {k: v for k, v in self.stats.items() if k != "log"}
        return _jsonable({
            "title": self.title, "success": self.success, "status": self.status.value, "message": self.message,
            "warnings": self.warnings, "estimates": estimates,
            "correlation": {k: dict(zip(self.names, self.correlation.loc[k].tolist())) for k in self.names},
            "initial_state": {s: {"value": v, "std_error": self.initial_std_errors[s],
                                  "fixed": problem.model.state_index(s) in problem.fixed}
                              for s, v in self.initial_state.items()},
            "residuals": residuals, "interval": [float(self.t_nodes[0]), float(self.t_nodes[-1])],
            "n_times": int(problem.data.t.size), "measured": list(problem.data.states),
            "iterations": self.stats["iterations"], "wall_time": self.stats["wall_time"], "stats": stats,
        })

    def plot(self, path=None, *, states=None):
        """The fit against the data with its 95 % band, and the residuals below, per measured state."""
        return plot_fit(self, path, states=states)

    def save(self, directory) -> dict:
        """Write ``trajectory.csv``, ``residuals.csv``, ``fit.png`` and, last, ``summary.json`` into
        ``directory`` (each renamed into place whole, the verdict only beside complete results)."""
        import contextlib

        from ._atomic import put_in_place
        from .solution import _write_csv, work_folder

        directory = Path(directory)
        paths = {}
        with work_folder(directory) as work:
            _write_csv(self.trajectory, work / "trajectory.csv")
            _write_csv(self.residuals, work / "residuals.csv")
            self.plot(work / "fit.png")
            summary = json.dumps(self.summary(), indent=2) + "\n"
            with contextlib.suppress(FileNotFoundError):
                (directory / "summary.json").unlink()
            put_in_place({directory / name: work / name for name in ("trajectory.csv", "residuals.csv", "fit.png")})
            paths.update({Path(name).stem: str(directory / name) for name in ("trajectory.csv", "residuals.csv", "fit.png")})
            (work / "summary.json").write_text(summary)
            put_in_place({directory / "summary.json": work / "summary.json"})
            paths["summary"] = str(directory / "summary.json")
        return paths

    def __repr__(self):
        parts = ", ".join(f"{k}={v:.6g}±{self.std_errors[k]:.2g}" for k, v in self.estimates.items())
        return f"FitResult(status={self.status.value}, {parts})"


# From this many grid points on, the fitted curve is drawn through the nodes themselves.
_PLOT_NODES_FROM = 1001


def plot_fit(result: FitResult, path=None, *, states=None):
    """Per measured state: the data, the fitted trajectory with its pointwise 95 % band, and the
    residuals (data minus fit) against ±1.96 standard deviations of the measurement."""
    from .plotting import _finish, _pyplot, _suptitle

    plt = _pyplot()
    problem = result._problem
    measured = list(problem.data.states) if states is None else list(states)
    fig = plt.figure(figsize=(10, 3.0 * len(measured) + 0.8))
    outer = fig.add_gridspec(len(measured), 1, hspace=0.28, left=0.08, right=0.8)
    t_data = problem.data.t
    if len(result.t_nodes) >= _PLOT_NODES_FROM:  # the nodes are a finer sample than the figure shows
        t_fit, fitted = result.t_nodes, result.y_nodes
    else:
        t_fit = np.linspace(result.t_nodes[0], result.t_nodes[-1], 2001)
        fitted = result(t_fit)
    half = result.quantile * result.band()
    variance = result.stats["residual_variance"]
    axes = []
    for k, name in enumerate(measured):
        s = problem.data.states.index(name)
        i = problem.model.state_index(name)
        inner = outer[k].subgridspec(2, 1, height_ratios=[3, 1.3], hspace=0.06)
        top = fig.add_subplot(inner[0])
        bottom = fig.add_subplot(inner[1], sharex=top)
        top.plot(t_data, problem.data.values[s], ".", ms=2.5, color="0.45", label="data")
        top.plot(t_fit, fitted[i], "-", lw=1.0, color="tab:blue", label="fit")
        if np.any(half[i] > 0):
            top.fill_between(result.t_nodes, result.y_nodes[i] - half[i], result.y_nodes[i] + half[i],
                             color="tab:blue", alpha=0.3, lw=0, label="95 % band of the fit")
        top.set_ylabel(problem.model.state_label(name))
        top.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
        residual = result.residuals[name].to_numpy()
        # The band is drawn again around zero here, where it is not hidden by the curve's own width.
        bottom.plot(t_data, residual, ".", ms=2.0, color="tab:red", alpha=0.6, label="data − fit")
        if np.any(half[i] > 0):
            bottom.fill_between(t_data, -half[i][problem.at], half[i][problem.at], color="tab:blue", alpha=0.35,
                                lw=0.8, edgecolor="tab:blue", zorder=3, label="95 % band of the fit")
        bottom.axhline(0.0, color="0.3", lw=0.6)
        sigma = problem.data.sigma[s] if problem.data.sigma is not None else \
            np.full(t_data.shape, math.sqrt(variance) / problem.w[s]) if math.isfinite(variance) else None
        if sigma is not None:
            bottom.plot(t_data, 1.96 * sigma, "--", color="0.4", lw=0.7, label="±1.96 σ")
            bottom.plot(t_data, -1.96 * sigma, "--", color="0.4", lw=0.7)
        bottom.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
        bottom.set_ylabel("residual", fontsize=8)
        top.tick_params(labelbottom=False)
        axes += [top, bottom]
    axes[-1].set_xlabel("t (s)")
    estimates = ", ".join(f"{k} = {v:.5g} ± {result.std_errors[k]:.2g}" for k, v in result.estimates.items())
    _suptitle(fig, f"{result.title}\n{result.status.value}: {estimates}", fontsize=9)
    return _finish(fig, path)


# -- command-line values ----------------------------------------------------------------------------
def estimate_from_text(items: list[str]) -> dict:
    """``--estimate`` values ``NAME`` (no bounds) or ``NAME=LO:HI`` (a side may be empty) as the
    ``estimate`` mapping of :func:`fit`."""
    out = {}
    for item in items:
        name, sep, bounds = item.partition("=")
        name = name.strip()
        if not sep:
            out[name] = None
            continue
        lo, colon, hi = bounds.partition(":")
        if not colon:
            raise InputError(f"--estimate must be NAME or NAME=LO:HI (e.g. 'beta[1]=0:1', 'c3[1]=0:'), got {item!r}")
        try:
            out[name] = (float(lo) if lo.strip() else -math.inf, float(hi) if hi.strip() else math.inf)
        except ValueError:
            raise InputError(f"--estimate {name}: bounds must be numbers LO:HI, got {bounds!r}") from None
    return out


def initial_from_text(text: str | None):
    """``--initial``: ``free`` or ``STATE=VALUE,...`` (the known initial values)."""
    if text is None or text.strip() == "free":
        return "free"
    return _named_numbers(text.split(","), lambda item: f"--initial must be 'free' or STATE=VALUE,... "
                                                        f"(e.g. x1=0.2,v1=0), got {text!r}")


def weights_from_text(items: list[str]) -> dict | None:
    """``--weight STATE=W`` values as the ``weights`` mapping of :func:`fit`."""
    if not items:
        return None
    return _named_numbers(items, lambda item: f"--weight must be STATE=W (e.g. x1=2), got {item!r}")


def _named_numbers(items, message) -> dict:
    """``NAME=NUMBER`` items as a mapping; an InputError with ``message(bad item)`` otherwise."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise InputError(message(item)) from None
    return out
