"""Parameter sweeps and stability maps: a local process pool by default, a Dask cluster on request.

A sweep is a grid of parameter values (a full factorial of axes, or a Latin hypercube), split into
chunks that are fixed by the grid alone, so the results do not depend on scheduling.  Each chunk
is one task: the worker builds the problem once from its *specification* (the problem file's
text, or an importable builder function) and caches it, evaluates its points, and returns rows;
CasADi objects never cross process or machine boundaries.  Every finished chunk is written at
once as one Parquet file of the output dataset (under a temporary name, then renamed), so an
interrupted sweep loses at most the chunks in flight, and ``resume`` skips the chunks on disk.

Classes (column ``stability``):

* ``what="stability"``: the equilibrium's eigenvalues -- ``stable`` (largest real part < 0),
  ``marginal`` (zero to rounding), ``unstable``; figure of merit ``max_real_eig``;
* ``what="simulate"``: the IVP from the problem's y(a) over its interval -- ``decays`` (the
  envelope of the last tenth is below a tenth of the first tenth's), ``grows`` (above ten times, or
  not finite), ``bounded`` otherwise; figure of merit ``log10_growth`` of the envelope;
* ``what="periodic"``: the limit cycle from a simulated guess, to ``accuracy`` like
  :func:`casbvp.periodic` -- ``stable_cycle`` / ``unstable_cycle`` / ``inconclusive_cycle`` (Floquet
  verdict), ``no_cycle`` (the motion decays, grows or never settles), ``accuracy_not_reached`` (an
  orbit of the discrete equations whose error is not shown within the accuracy); figures of merit
  ``amplitude_<state>``, ``period``, ``max_multiplier``, with ``error_estimate``, ``period_error``
  and ``worst_amplitude_error``;
* ``what="bvp"``: ``solved`` (casbvp's residual check *and* the estimated global error within
  ``accuracy``, as :func:`casbvp.solve` decides), ``accuracy_not_reached`` (the discrete equations
  hold, the accuracy is not shown; the message says what limits it), ``unsolved``;
  ``error_estimate``, ``max_residual`` and the states at a.

Solved points warm-start the next point of their chunk: first at the step the previous point ended
on (usually enough, and it skips the refinement from the default step), then at the step that try's
estimate asks for, then from its solution with the step free, then cold (``start``, ``solves``).

A point whose evaluation fails gets class ``failed`` with its status and message; the sweep goes on.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._atomic import write_atomically, write_text_atomically
from ._time_limit import deadline_of, expired, local, wall
from .errors import CasbvpError, InputError

WHATS = ("stability", "simulate", "periodic", "bvp")
# Points per task: cheap eigenvalue points in large chunks (the per-task overhead is a few ms),
# solves in small ones (so that two workers share 400 points evenly).
DEFAULT_CHUNK = {"stability": 500, "simulate": 8, "periodic": 4, "bvp": 4}
_FIELD = r"[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+\])?"
_NUMBER = r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"


# -- the grid -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """One swept parameter: its values, or (for a Latin hypercube) its range."""

    name: str
    values: tuple = ()
    low: float | None = None
    high: float | None = None
    log: bool = False


# The points, their task lists and the rows of results are held by the process that runs the
# sweep: about 380 MB per million points before any result (measured on a 2-D grid), so a sweep of
# 1e9 points would take hundreds of GB before evaluating the first.
MAX_POINTS = 2_000_000


def max_workers() -> int:
    """Local worker processes this machine can run at once: the cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _local_cluster_size(scheduler: str) -> int | None:
    """N of ``local:N`` (checked against the cores), or None for a scheduler's address."""
    match = re.fullmatch(r"local:(\d+)", scheduler)
    if match:
        n = int(match.group(1))
        if n < 1 or n > max_workers():
            raise InputError(f"--scheduler local:N needs 1 ≤ N ≤ {max_workers()} (the cores this machine has for "
                             f"it), got {scheduler!r}")
        return n
    if scheduler.startswith("local"):
        raise InputError(f"--scheduler must be local:N or a scheduler address, got {scheduler!r}")
    return None


def _check_points(count: int, what: str) -> None:
    if count > MAX_POINTS:
        raise InputError(f"{what} gives {count:.3g} points; a sweep may have at most {MAX_POINTS:,} "
                         "(split it into several sweeps)")


def parse_param(text: str, *, lhs: bool = False) -> Axis:
    """``name=lo:hi:n`` (n points, ends included), ``name=log:lo:hi:n``, ``name=v1,v2,v3``, or with
    ``lhs`` ``name=lo:hi`` / ``name=log:lo:hi`` (a range for the Latin hypercube)."""
    name, sep, body = text.partition("=")
    name, body = name.strip(), body.strip()
    if not sep or not re.fullmatch(_FIELD, name):
        raise InputError(f"--param must be NAME=SPEC (e.g. 'k[1]=10:1000:50'), got {text!r}")
    log = body.startswith("log:")
    if log:
        body = body[4:]
    parts = body.split(":")
    try:
        if lhs:
            if len(parts) != 2:
                raise ValueError
            low, high = (float(v) for v in parts)
            _check_range(name, low, high, log)
            return Axis(name, low=low, high=high, log=log)
        if len(parts) == 3:
            low, high, count = float(parts[0]), float(parts[1]), parts[2]
            if not re.fullmatch(r"\d+", count) or int(count) < 1:
                raise InputError(f"--param {name}: the number of points must be a positive integer, got {count!r}")
            count = int(count)
            _check_points(count, f"--param {name}")
            _check_range(name, low, high, log)
            values = np.geomspace(low, high, count) if log else np.linspace(low, high, count)
            return Axis(name, tuple(float(v) for v in values), low, high, log)
        if len(parts) == 1 and not log:
            values = tuple(float(v) for v in body.split(","))
            if not values or not all(math.isfinite(v) for v in values):
                raise ValueError
            if len(set(values)) != len(values):
                raise InputError(f"--param {name}: a value is listed twice")
            return Axis(name, values)
    except InputError:
        raise
    except ValueError:
        pass
    form = "lo:hi or log:lo:hi (with --lhs)" if lhs else "lo:hi:n, log:lo:hi:n or v1,v2,..."
    raise InputError(f"--param {name}: expected {form}, got {body!r}")


def _check_range(name, low, high, log):
    if not (math.isfinite(low) and math.isfinite(high)):
        raise InputError(f"--param {name}: the range must be finite")
    if log and not (low > 0 and high > 0):
        raise InputError(f"--param {name}: a log range needs positive ends, got {low:g}:{high:g}")


def grid_points(axes, lhs: int | None = None, seed: int = 0):
    """DataFrame with ``point`` (0, 1, ...) and one column per axis: the full factorial (the last
    axis fastest), or ``lhs`` points of a Latin hypercube (scipy.stats.qmc, fixed seed)."""
    import pandas as pd

    axes = list(axes)
    if not axes:
        raise InputError("a sweep needs at least one --param")
    names = [a.name for a in axes]
    if len(set(names)) != len(names):
        raise InputError(f"a parameter is swept twice: {names}")
    if lhs is not None:
        if isinstance(lhs, bool) or not isinstance(lhs, (int, np.integer)) or lhs < 1:
            raise InputError(f"--lhs must be a positive number of points, got {lhs!r}")
        _check_points(int(lhs), "--lhs")
        from scipy.stats import qmc

        unit = qmc.LatinHypercube(d=len(axes), seed=seed).random(int(lhs))
        columns = {}
        for j, axis in enumerate(axes):
            if axis.low is None:
                raise InputError(f"--param {axis.name}: with --lhs give a range lo:hi")
            if axis.log:
                columns[axis.name] = np.exp(np.log(axis.low) + unit[:, j] * (np.log(axis.high) - np.log(axis.low)))
            else:
                columns[axis.name] = axis.low + unit[:, j] * (axis.high - axis.low)
        frame = pd.DataFrame(columns)
    else:
        _check_points(math.prod(len(a.values) for a in axes), "the grid of " + " × ".join(
            f"{len(a.values)} {a.name}" for a in axes))
        mesh = np.meshgrid(*[np.asarray(a.values) for a in axes], indexing="ij")
        frame = pd.DataFrame({a.name: m.reshape(-1) for a, m in zip(axes, mesh)})
    frame.insert(0, "point", np.arange(len(frame)))
    return frame


# -- the problem specification shipped to workers ------------------------------------------------
def problem_spec(problem) -> dict:
    """What a worker needs to build the problem: a problem file's text, or an importable builder
    (``"package.module:function"`` or such a function) that returns a Model, BVP or System."""
    from .io import read_problem_text, resolve

    if callable(problem) and hasattr(problem, "__module__") and hasattr(problem, "__qualname__"):
        if "<" in problem.__qualname__ or problem.__module__ == "__main__":
            raise InputError("a builder function must be importable on the workers (defined at module level in "
                             f"an importable module), got {problem.__module__}.{problem.__qualname__}")
        return {"builder": _checked_builder(f"{problem.__module__}:{problem.__qualname__}")}
    if isinstance(problem, dict):
        return dict(problem)
    if isinstance(problem, (str, Path)):
        text = str(problem)
        if re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", text) and not Path(text).exists():
            return {"builder": _checked_builder(text)}
        path = resolve(problem)
        return {"toml": read_problem_text(path), "source": str(path)}
    raise InputError("`problem` must be a problem file, a bundled problem name or an importable builder function, "
                     f"got {type(problem).__name__}")


def _checked_builder(text: str) -> str:
    """``text`` ("module:function"), refused when the module is Python's own: a builder is imported
    and called, so ``os:system`` or ``this:x`` would run code that builds no problem."""
    import sys

    top = text.partition(":")[0].split(".")[0]
    if top in sys.stdlib_module_names or top in sys.builtin_module_names:
        raise InputError(f"the builder {text!r} names the standard-library module {top!r}; a builder is imported "
                         "and called to build the problem, so it must be a function of your own that returns a "
                         "Model, BVP or System")
    return text


_SYSTEMS: dict = {}


def _system(spec: dict):
    """The problem of a specification, built once per process."""
    key = json.dumps(spec, sort_keys=True)
    system = _SYSTEMS.get(key)
    if system is not None:
        return system
    from .io import System, parse_toml, system_from_dict
    from .models.ode import Model
    from .problem import BVP

    if "toml" in spec:
        system = system_from_dict(parse_toml(spec["toml"], spec.get("source") or "the problem"),
                                  source=spec.get("source"))
    elif "builder" in spec:
        import importlib
        import inspect

        module, _, name = _checked_builder(spec["builder"]).partition(":")
        try:
            function = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as err:
            raise InputError(f"cannot import the builder {spec['builder']!r}: {err}") from None
        if not callable(function):
            raise InputError(f"the builder {spec['builder']!r} is a {type(function).__name__}, not a function; "
                             "expected one that returns a Model, BVP or System")
        kwargs = spec.get("kwargs", {})
        try:
            inspect.signature(function).bind(**kwargs)
        except TypeError as err:  # the call itself would fail: say so, not a traceback
            raise InputError(f"the builder {spec['builder']!r} cannot be called with "
                             f"{'arguments ' + ', '.join(kwargs) if kwargs else 'no arguments'}: {err}") from None
        except ValueError:  # no signature to check (some compiled functions): the call will tell
            pass
        built = function(**kwargs)
        if isinstance(built, BVP):
            system = System(built.model, dict(built.params), dict(built.inputs), built.title, {}, built, None)
        elif isinstance(built, Model):
            system = System(built, dict(built.defaults), {}, built.name, {}, None, None)
        elif isinstance(built, System):
            system = built
        else:
            raise InputError(f"the builder {spec['builder']!r} returned a {type(built).__name__}; expected a Model, "
                             "BVP or System")
    else:
        raise InputError("a problem specification needs 'toml' or 'builder'")
    _SYSTEMS[key] = system
    return system


def check_params(system, names, what):
    missing = [name for name in names if name not in system.model.param_names]
    if missing:
        raise InputError(f"unknown parameter(s) {missing} to sweep; expected some of: {', '.join(system.model.param_names)}")
    if what == "bvp" and system.bvp is None:
        raise InputError("--what bvp needs a problem file with [interval] and [bc]")
    if what == "simulate" and system.bvp is None:
        raise InputError("--what simulate needs a problem file with [interval] (and [bc] for y(a))")


# -- evaluating a chunk (runs on the workers) ---------------------------------------------------------
def run_chunk(spec: dict, what: str, names: list, points: list, options: dict) -> list[dict]:
    """Rows for ``points`` = [(point id, [values in the order of names]), ...], every row with every
    column of ``what`` (NaN where a point has no value), so that all chunks share one schema; None,
    and nothing evaluated, when the sweep's time limit (``options["deadline"]``, wall clock) has passed."""
    if expired(local(options.get("deadline"))):
        return None
    system = _system(spec)
    evaluate = {"stability": _stability_rows, "simulate": _simulate_rows, "periodic": _periodic_rows,
                "bvp": _bvp_rows}[what]
    columns = result_columns(system, names, what)
    rows = evaluate(system, names, points, options)
    return [{c: row.get(c, "" if c in _TEXT else math.nan) for c in columns} for row in rows]


_TEXT = {"stability", "status", "message", "start"}
# How a bvp or periodic point was solved (column ``start``, counted in ``solves``).
_ERROR_COLUMNS = ["error_estimate", "step", "solves", "start", "seconds"]


def result_columns(system, names, what) -> list[str]:
    states = system.model.states
    merit = {"stability": ["max_real_eig", "frequency"],
             "simulate": ["log10_growth", "final_amplitude"],
             "periodic": ["period", *(f"amplitude_{s}" for s in states), "max_multiplier", "period_error",
                          "worst_amplitude_error", *_ERROR_COLUMNS],
             "bvp": ["max_residual", "iterations", *(f"{s}(a)" for s in states), *_ERROR_COLUMNS]}[what]
    return ["point", *names, "stability", *merit, "status", "message"]


def _params(system, names, values):
    params = dict(system.params)
    params.update(zip(names, (float(v) for v in values)))
    return params


def _failed(point, names, values, err, what_class="failed"):
    row = {"point": int(point), **dict(zip(names, map(float, values))), "stability": what_class,
           "status": "failed", "message": f"{type(err).__name__}: {err}"}
    return row


def _stability_rows(system, names, points, options):
    """Eigenvalues of the equilibria of a whole chunk at once: one mapped CasADi call for the
    right-hand sides at the origin and one for the Jacobians, then numpy's batched eigvals."""
    import casadi as ca

    from .stability import eigen_verdict, equilibrium

    model = system.model
    n, K = model.n_states, len(points)
    base = model.param_values(system.params)
    index = [model.param_names.index(name) for name in names]
    P = np.tile(base[:, None], (1, K))
    for j, (_, values) in enumerate(points):
        P[index, j] = values
    u = model.input_values(system.inputs)
    functions = model.__dict__.get("_sweep_batch")
    if functions is None:
        y, p = model.y, model.p
        f = model.rhs_function(0.0, y, p, ca.DM(u))
        functions = (ca.Function("sweep_f", [y, p], [f]), ca.Function("sweep_jac", [y, p], [ca.jacobian(f, y)]))
        model.__dict__["_sweep_batch"] = functions
    f_fun, jac_fun = functions
    Y = np.zeros((n, K))
    f0 = np.array(f_fun.map(K)(Y, P))
    rows, at_origin = [], np.all(np.abs(f0) <= 1e-14 * (1.0 + np.abs(f0).max()), axis=0)
    start = getattr(system, "equilibrium_guess", None)  # the file's [equilibrium] guess, else the origin
    for j in np.nonzero(~at_origin)[0]:
        try:  # the origin is not an equilibrium for these values: search from the guess
            Y[:, j] = equilibrium(model, params=_params(system, names, points[j][1]), inputs=system.inputs,
                                  guess=start).y
        except CasbvpError:
            Y[:, j] = np.nan
    # The mapped Jacobians sit side by side, (n, n·K): block k is point k.
    J = np.array(jac_fun.map(K)(np.nan_to_num(Y), P)).reshape(n, K, n).transpose(1, 0, 2)
    for j, (point, values) in enumerate(points):
        row = {"point": int(point), **dict(zip(names, map(float, values)))}
        if not np.all(np.isfinite(Y[:, j])):
            rows.append({**row, "stability": "failed", "max_real_eig": math.nan, "status": "no_equilibrium",
                         "message": "no equilibrium found from the origin"})
            continue
        if not np.all(np.isfinite(J[j])):
            rows.append({**row, "stability": "failed", "max_real_eig": math.nan, "status": "non_finite",
                         "message": "the Jacobian is not finite"})
            continue
        eig = np.linalg.eigvals(J[j])
        verdict = eigen_verdict(eig)
        pairs = eig[np.abs(eig.imag) > 1e-12]
        rows.append({**row, "stability": verdict.verdict, "max_real_eig": float(np.max(eig.real)),
                     "frequency": float(np.max(np.abs(pairs.imag))) if pairs.size else 0.0,
                     "status": "ok", "message": ""})
    return rows


def _initial_state(system):
    from .bc import LinearBC
    from .solvers.stored import StoredGuess

    bvp = system.bvp
    guess = system.periodic.get("guess")
    if isinstance(guess, StoredGuess):  # a trajectory: the simulation starts where it does
        guess = guess.values[:, 0]
    if isinstance(bvp.bc, LinearBC):
        return bvp.bc.state_at_a(np.asarray(guess if guess is not None else np.zeros(bvp.n_states), dtype=float))
    return np.asarray(guess if guess is not None else np.full(bvp.n_states, 0.1), dtype=float)


def _simulate_rows(system, names, points, options):
    from .solvers import simulate

    bvp = system.bvp
    y0 = _initial_state(system)
    settings = {k: v for k, v in bvp.solver_options.items() if k in ("integrator", "step", "rtol", "atol")}
    rows = []
    for point, values in points:
        row = {"point": int(point), **dict(zip(names, map(float, values)))}
        try:
            sol = simulate(bvp.model, y0, bvp.interval, params=_params(system, names, values), inputs=system.inputs,
                           segments=int(options.get("segments") or 200), **settings)
        except CasbvpError as err:
            rows.append({**row, **_failed(point, names, values, err)})
            continue
        t = np.linspace(bvp.a, bvp.b, 2001)
        Y = sol(t) if sol.success else None
        if Y is None or not np.all(np.isfinite(Y)):
            rows.append({**row, "stability": "grows", "log10_growth": math.inf, "status": "ok",
                         "message": "the trajectory is not finite (blows up)"})
            continue
        tenth = max(2, t.size // 10)
        start = float(np.max(np.abs(Y[:, :tenth])))
        end = float(np.max(np.abs(Y[:, -tenth:])))
        growth = math.log10(end / start) if start > 0 and end > 0 else (-math.inf if end == 0 else math.inf)
        kind = "decays" if growth < -1 else ("grows" if growth > 1 else "bounded")
        rows.append({**row, "stability": kind, "log10_growth": growth, "final_amplitude": end, "status": "ok",
                     "message": ""})
    return rows


def _discretization(solution, settings: dict | None = None) -> dict:
    """Segments and integrator of a solution with ``settings`` (a step, or CVODES tolerances; by
    default the ones it ended on), for a warm try at the next point; a step in seconds (an orbit's
    solve has it in time scaled by the period)."""
    stats = solution.stats
    if settings is None:
        keys = ("rtol", "atol") if stats["integrator"] == "cvodes" else ("step",)
        settings = {key: stats[key] for key in keys}
    settings = dict(settings)
    if "step" in settings:
        settings["step"] *= getattr(solution, "period", 1.0)
    return {"integrator": stats["integrator"], "segments": len(solution.t_nodes) - 1, **settings}


def _finer(solution, accuracy: float) -> dict | None:
    """The discretization that a trusted estimate short of the accuracy asks for, by the
    refinement's own rule; None where the estimate is not trusted (no solution, rounding) and only
    solve's whole refinement can say what limits it."""
    from .solvers.accuracy import refined_settings

    error = solution.stats.get("error_estimate")
    if not (solution.discretely_solved and solution.stats.get("error_trusted") and error is not None
            and math.isfinite(error)):
        return None
    settings = refined_settings(solution._flow, error, accuracy)
    return None if settings is None else _discretization(solution, settings)


def _fixes_discretization(options) -> bool:
    """Whether the problem's own settings fix the step or tolerances: then every try uses them."""
    return any(options.get(key) is not None for key in ("step", "rtol", "atol"))


def _solve_point(warm, cold, previous, reuse: bool, accuracy: float):
    """A point's solution from the chunk's previous one, by the cheapest route that is solved.

    1. ``warm(previous, settings)`` at the discretization the previous point ended on: a step that
       met the accuracy there usually meets it here, and the refinement from the default step (a
       solve whose answer the estimate discards) is skipped.  A step passed this way is fixed, so
       this try is kept only when it is solved;
    2. when its estimate is trusted but short of the accuracy, at the step that estimate asks for;
    3. ``warm(guess, {})``, the step free: solve's own refinement from the default step, whose
       verdict stands when its discrete equations hold (what limits it is then solve's to say; a
       cold solve would refine the same way, at twice the cost where the accuracy is out of reach);
    4. ``cold()``, as a single solve of the point would be (the problem's guess, the fallback),
       when the warm start does not even solve the discrete equations.

    Returns the first solved one, else the verdict of 3 or 4 (never of a fixed-step try: its
    limit would be a step the caller did not fix), and how: ``start`` (the route), ``solves`` (of
    every try's refinement) and ``seconds``.
    """
    started = time.perf_counter()
    tried = []

    def attempt(how, solution) -> bool:
        tried.append((how, solution))
        return solution.success

    done = False
    if previous is not None:
        guess = previous
        if reuse:
            first = warm(previous, _discretization(previous))
            done = attempt("previous_step", first)
            finer = None if done else _finer(first, accuracy)
            if finer is not None:
                done = attempt("refined_step", warm(first, finer))
            # Discrete equations that do not hold from the warm start: the cold solve is next.
            guess = first if first.discretely_solved else None
        if not done and guess is not None:
            done = attempt("previous_solution", warm(guess, {}))
    if not done and not (tried and tried[-1][1].discretely_solved):
        attempt("cold", cold())
    solves = sum(len(sol.stats.get("refinements") or (None,)) for _, sol in tried)
    start, solution = tried[-1]
    return solution, {"start": start, "solves": float(solves), "seconds": time.perf_counter() - started}


def _error_columns(solution, route: dict, period: float = 1.0) -> dict:
    step = solution.stats.get("step")
    estimate = solution.stats.get("error_estimate")
    return {"error_estimate": math.nan if estimate is None else float(estimate),
            "step": math.nan if step is None else float(step) * period, **route}


def _periodic_rows(system, names, points, options):
    from .errors import NotFoundError
    from .periodic import periodic

    settings = {k: v for k, v in system.periodic.items() if k not in ("guess", "accuracy")}
    accuracy = options["accuracy"]
    reuse = not _fixes_discretization(settings)
    start = system.periodic.get("guess")
    rows, previous = [], None
    for point, values in points:
        row = {"point": int(point), **dict(zip(names, map(float, values)))}
        params = _params(system, names, values)

        def warm(guess, discretization, params=params):
            return periodic(system.model, guess=guess, params=params, inputs=system.inputs, throw=False,
                            accuracy=accuracy, **{**settings, **discretization})

        def cold(params=params):
            return periodic(system.model, guess=start, params=params, inputs=system.inputs, throw=False,
                            accuracy=accuracy, **settings)

        try:
            orbit, route = _solve_point(warm, cold, previous, reuse, accuracy)
        except NotFoundError as err:
            rows.append({**row, "stability": "no_cycle", "period": math.nan, "max_multiplier": math.nan,
                         "status": "no_cycle", "message": str(err)})
            previous = None
            continue
        except CasbvpError as err:
            rows.append({**row, **_failed(point, names, values, err)})
            previous = None
            continue
        errors = {**_error_columns(orbit, route, orbit.period),
                  "period_error": math.nan if orbit.period_error is None else float(orbit.period_error),
                  "worst_amplitude_error": max((v for v in orbit.amplitude_error.values() if v is not None),
                                         default=math.nan)}
        if not orbit.success:
            # Period, amplitude and multipliers of an orbit whose accuracy is not shown are not reported.
            kind = "accuracy_not_reached" if orbit.discretely_solved else "failed"
            rows.append({**row, **errors, "stability": kind, "period": math.nan, "max_multiplier": math.nan,
                         "status": orbit.status.value, "message": orbit.message})
            previous = None
            continue
        others = [abs(v) for v in orbit.multipliers if v != orbit.trivial_multiplier]
        rows.append({**row, **errors, "stability": f"{orbit.stability}_cycle", "period": orbit.period,
                     **{f"amplitude_{k}": v for k, v in orbit.amplitude.items()},
                     "max_multiplier": float(max(others)) if others else math.nan,
                     "status": "ok", "message": ""})
        previous = orbit
    return rows


def _bvp_class(solution) -> str:
    if solution.success:
        return "solved"
    return "accuracy_not_reached" if solution.discretely_solved else "unsolved"


def _bvp_rows(system, names, points, options):
    from .solvers import solve

    bvp = system.bvp
    accuracy = options["accuracy"]
    fallback, budget = options.get("fallback", "auto"), options.get("fallback_budget")
    reuse = not _fixes_discretization(bvp.solver_options)
    rows, previous = [], None
    for point, values in points:
        row = {"point": int(point), **dict(zip(names, map(float, values)))}
        try:
            problem = bvp.replace(params={k: float(v) for k, v in zip(names, values)})

            def warm(guess, discretization, problem=problem):
                if discretization and not problem.unknowns:
                    guess = guess.y_nodes  # the same nodes: no re-integration of the previous trajectory
                return solve(problem, guess=guess, throw=False, fallback=None, accuracy=accuracy, **discretization)

            def cold(problem=problem):
                return solve(problem, throw=False, fallback=fallback, fallback_budget=budget, accuracy=accuracy)

            sol, route = _solve_point(warm, cold, previous, reuse, accuracy)
        except CasbvpError as err:
            rows.append({**row, **_failed(point, names, values, err)})
            previous = None
            continue
        rows.append({**row, "stability": _bvp_class(sol), "max_residual": sol.max_residual,
                     "iterations": float(sol.stats.get("iterations", 0)),
                     **{f"{s}(a)": float(v) for s, v in zip(bvp.model.states, sol.y_a)},
                     **_error_columns(sol, route),
                     "status": sol.status.value, "message": "" if sol.success else sol.message})
        # Only a solution shown to the accuracy is a start for the next point: the discrete solution
        # of a problem without one (RK4's v(a) ~ 1e5) would lead the warm start astray.
        previous = sol if sol.success else None
    return rows


# -- running a sweep ------------------------------------------------------------------------------
def sweep(problem, grid, what: str = "stability", *, lhs: int | None = None, seed: int = 0, out=None,
          resume: bool = False, workers: int | None = None, scheduler: str | None = None,
          chunk_size: int | None = None, progress: bool = True, accuracy: float | None = None,
          fallback: str | None = "auto", fallback_budget: float | None = None, time_limit: float | None = None):
    """Evaluate a problem over a parameter grid; one row per point.

    Parameters
    ----------
    problem : path, bundled name, importable builder (``"pkg.module:function"`` or the function)
    grid : mapping name -> values, or a list of :class:`Axis` / ``--param`` strings
    what : {"stability", "simulate", "periodic", "bvp"}
    lhs : int, optional
        A Latin hypercube of this many points over the axes' ranges instead of the full grid.
    out : path, optional
        Parquet dataset (a directory of one file per chunk), written as chunks finish.
    resume : bool
        Skip the chunks already in ``out`` (the sweep must be the same).
    workers : int, optional
        Local processes (default: the machine's cores; 1 runs in this process).
    scheduler : str, optional
        ``"local:N"`` starts a Dask LocalCluster with N workers; any other value is the address of
        a Dask scheduler (``tcp://host:8786``).
    chunk_size : int, optional
        Points per task (default by ``what``); fixed by the grid, never by the scheduling.
    accuracy : float, optional
        ``bvp`` and ``periodic``: every point is solved to this estimated global error, as
        :func:`casbvp.solve` and :func:`casbvp.periodic` decide it (default: the problem file's
        ``[solver]`` or ``[periodic]`` accuracy, else 1e-8); a point is ``solved`` (or a classified
        cycle) only when it is met.  Equilibria's eigenvalues and simulations take none.
    fallback, fallback_budget
        ``bvp``: :func:`casbvp.solve`'s fallback for a point the warm starts do not solve, bounded
        by work like solve's; ``fallback_budget`` adds a time limit in seconds per point.
    time_limit : float, optional
        A wall-clock limit in seconds: no chunk starts after it (the chunks running finish), and
        the sweep returns the points evaluated (``attrs["time_limit_reached"]``, ``attrs["points_left"]``);
        with ``out``, ``resume`` evaluates the rest.

    Returns
    -------
    pandas.DataFrame
        ``point``, one column per swept parameter, ``stability`` (the class), the figures of
        merit, ``status``, ``message``; for ``bvp`` and ``periodic`` also ``error_estimate``,
        ``step`` (s), ``solves``, ``seconds`` (the point's wall time) and ``start``
        (``previous_step``: solved at once at the step the previous point ended on;
        ``refined_step``: at the step that try's error estimate asked for; ``previous_solution``:
        from its solution, the step refined from the default; ``cold``: as a single solve would).
        Sorted by point.  ``attrs``: ``what``, ``params``, ``seconds``, ``points_per_second``,
        ``accuracy``, ``starts`` (points per start) and ``solves`` (in all).
    """
    import pandas as pd

    started = time.perf_counter()
    deadline = deadline_of(time_limit, None, started)
    if what not in WHATS:
        raise InputError(f"unknown --what {what!r}; expected one of: {', '.join(WHATS)}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise InputError(f"`workers` must be a positive integer, got {workers!r}")
    if workers is not None and workers > max_workers():
        raise InputError(f"`workers` must be at most {max_workers()} (the cores this machine has for it), got {workers}")
    if scheduler is not None:
        _local_cluster_size(scheduler)
    axes = _axes(grid, lhs)
    points = grid_points(axes, lhs=lhs, seed=seed)
    names = [a.name for a in axes]
    spec = problem_spec(problem)
    system = _system(spec)
    check_params(system, names, what)
    if chunk_size is None:
        chunk_size = DEFAULT_CHUNK[what]
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise InputError(f"`chunk_size` must be a positive integer, got {chunk_size!r}")
    if resume and out is None:
        raise InputError("`resume` needs `out`, the dataset to resume")
    options = _options(system, what, accuracy, fallback, fallback_budget)
    identity = _identity(spec, what, names, points, chunk_size, options)
    out = Path(out) if out is not None else None
    try:
        done = _prepare_out(out, identity, resume)
    except OSError as err:
        raise SweepWriteError(f"cannot write the sweep's description to {str(out)!r} ({err.strerror or err}); "
                              "nothing was evaluated") from err
    chunks = [(c, points.iloc[i:i + chunk_size]) for c, i in enumerate(range(0, len(points), chunk_size))]
    todo = [(c, [(int(i), [float(v) for v in row]) for i, row in zip(frame["point"], frame[names].to_numpy(float))])
            for c, frame in chunks if c not in done]
    results = {}
    # The limit is no part of what the sweep is (a resumed sweep may have another).
    tasks = options if deadline is None else {**options, "deadline": wall(deadline)}
    not_run = []

    def finished(chunk_id, rows):
        if rows is None:
            not_run.append(chunk_id)
            return
        frame = pd.DataFrame(rows)
        if out is not None:
            try:
                _write_part(out, chunk_id, frame)
            except OSError as err:
                complete = len(list(out.glob("part-*.parquet")))
                raise SweepWriteError(f"cannot write the results of chunk {chunk_id} to {str(out)!r} "
                                      f"({err.strerror or err}); the {complete} chunks in it are complete: make room "
                                      "and run the same sweep with --resume for the rest") from err
        else:
            results[chunk_id] = frame

    bar = _bar(progress, total=len(points), initial=sum(len(f) for c, f in chunks if c in done), what=what)
    try:
        if scheduler is not None:
            _run_dask(scheduler, spec, what, names, todo, tasks, finished, bar)
        else:
            _run_local(workers, spec, what, names, todo, tasks, finished, bar)
    finally:
        if bar is not None:
            bar.close()
    if out is not None and any(out.glob("part-*.parquet")):
        frame = pd.read_parquet(out)
    elif results:
        frame = pd.concat([results[c] for c in sorted(results)], ignore_index=True)
    else:  # nothing evaluated (the time limit passed before the first chunk)
        frame = pd.DataFrame(columns=result_columns(system, names, what))
    frame = frame.sort_values("point", kind="stable").reset_index(drop=True)
    seconds = time.perf_counter() - started
    left = sum(len(f) for c, f in chunks if c in not_run)
    frame.attrs.update(what=what, params=names, seconds=seconds, units=_units(system), time_limit=time_limit,
                       time_limit_reached=bool(not_run), points_left=left,
                       points_per_second=(len(points) - left - sum(len(f) for c, f in chunks if c in done))
                       / max(seconds, 1e-9),
                       accuracy=options.get("accuracy"))
    if "start" in frame:  # counted over the whole dataset, resumed chunks included
        frame.attrs.update(starts={k: int(v) for k, v in frame["start"].value_counts().items() if k},
                           solves=int(np.nansum(frame["solves"].to_numpy(float))))
    return frame


def _options(system, what, accuracy, fallback, fallback_budget) -> dict:
    """What the evaluation of a point depends on beyond the problem and the grid (and what a resumed
    sweep must share): the accuracy actually used, and the bvp fallback."""
    from .solvers import check_accuracy
    from .solvers.accuracy import DEFAULT_ACCURACY

    if what in ("stability", "simulate"):
        if accuracy is not None:
            why = ("the eigenvalues of an equilibrium have no discretization to refine" if what == "stability" else
                   "a simulation is classified by a factor of ten in its growth")
            raise InputError(f"`accuracy` applies to sweeps of bvp and periodic points; --what {what} takes none "
                             f"({why})")
        return {}
    if accuracy is None:
        own = system.bvp.solver_options if what == "bvp" else system.periodic
        accuracy = own.get("accuracy", DEFAULT_ACCURACY)
    options = {"accuracy": check_accuracy(accuracy)}
    if what == "bvp":
        if fallback not in ("auto", None):
            raise InputError(f"`fallback` must be 'auto' or None, got {fallback!r}")
        if fallback_budget is not None and (isinstance(fallback_budget, bool)
                                            or not isinstance(fallback_budget, (int, float))
                                            or not math.isfinite(fallback_budget) or fallback_budget < 0):
            raise InputError(f"`fallback_budget` must be None or a non-negative number of seconds, got "
                             f"{fallback_budget!r}")
        options.update(fallback=fallback, fallback_budget=None if fallback_budget is None else float(fallback_budget))
    return options


class SweepWriteError(CasbvpError):
    """The results could not be written (a full disk): what is in ``out`` is complete, and the same
    sweep with ``resume`` goes on from it."""


def _axes(grid, lhs):
    if isinstance(grid, dict):
        axes = []
        for name, values in grid.items():
            if lhs is not None:
                low, high = values
                axes.append(Axis(str(name), low=float(low), high=float(high)))
            else:
                values = tuple(float(v) for v in np.atleast_1d(values))
                if not values:
                    raise InputError(f"the grid of {name!r} is empty")
                axes.append(Axis(str(name), values))
        return axes
    out = []
    for item in grid:
        out.append(item if isinstance(item, Axis) else parse_param(str(item), lhs=lhs is not None))
    return out


def _identity(spec, what, names, points, chunk_size, options) -> dict:
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
    grid_digest = hashlib.sha256(np.ascontiguousarray(points[names].to_numpy(float)).tobytes()).hexdigest()
    return {"what": what, "params": names, "points": int(len(points)), "chunk_size": int(chunk_size),
            "problem": digest, "grid": grid_digest, "options": options}


def _prepare_out(out: Path | None, identity: dict, resume: bool) -> set:
    """The chunk ids already on disk (resume), after checking the sweep is the same one."""
    if out is None:
        return set()
    meta = out / "_sweep.json"
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} exists and is not a directory (a Parquet dataset is a directory)")
    if out.exists() and any(out.glob("part-*.parquet")):
        if not resume:
            raise InputError(f"--out {str(out)!r} already holds a sweep: give --resume to continue it, or another path")
        if not meta.exists():
            raise InputError(f"{str(out)!r} has result files but no _sweep.json: not a casbvp sweep to resume")
        saved = json.loads(meta.read_text())
        different = [k for k in identity if k != "options" and saved.get(k) != identity[k]]
        # Options by what this kind of sweep depends on: a stability map saved with the bvp
        # fallback's settings (which never applied to it) is the same sweep; a bvp sweep saved
        # without an accuracy (its points verified on the discrete equations only) is not.
        saved_options = saved.get("options") or {}
        different += [k for k, v in identity["options"].items() if saved_options.get(k) != v]
        if different:
            raise InputError(f"{str(out)!r} holds another sweep (different {', '.join(different)}): cannot resume it "
                             "with these settings")
        return {int(p.stem.split("-")[1]) for p in out.glob("part-*.parquet")}
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        write_text_atomically(meta, json.dumps(identity, indent=2) + "\n")
    except OSError:
        if created:  # nothing evaluated, nothing left behind
            out.rmdir()
        raise
    return set()


def _write_part(out: Path, chunk_id: int, frame) -> None:
    write_atomically({out / f"part-{chunk_id:06d}.parquet":
                      lambda partial: frame.to_parquet(partial, engine="pyarrow", index=False)})


def _bar(progress, total, initial, what):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="pt", desc=f"sweep ({what})", file=sys.stderr, smoothing=0.1,
                dynamic_ncols=True)


def _run_local(workers, spec, what, names, todo, options, finished, bar):
    if workers is None:
        workers = os.cpu_count() or 1
    if workers == 1 or len(todo) <= 1:
        for chunk_id, points in todo:
            finished(chunk_id, run_chunk(spec, what, names, points, options))
            if bar is not None:
                bar.update(len(points))
        return
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(max_workers=min(workers, len(todo)), initializer=_die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(run_chunk, spec, what, names, points, options): (chunk_id, len(points))
                   for chunk_id, points in todo}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    chunk_id, size = pending.pop(future)
                    finished(chunk_id, future.result())
                    if bar is not None:
                        bar.update(size)
        except BaseException:
            for future in pending:
                future.cancel()
            raise


# prctl(2) option: the signal this process gets when its parent dies.
_PR_SET_PDEATHSIG = 1


def _die_with_parent(sweep_pid: int) -> None:
    """Pool worker initializer: end this worker when the process that started it dies.

    A SIGKILLed sweep runs no cleanup, and its workers would finish their chunks and then wait for
    more for ever: each inherited the queues' ends too (fork), so none sees an end of file.  On Linux
    the kernel itself kills the worker when its parent dies (``PR_SET_PDEATHSIG``): nothing polls,
    and it acts at once even while the worker computes inside CasADi, where a watching thread would
    wait for the GIL.  The signal follows the thread that forked the worker, and the pool's workers
    are forked by the thread running the sweep, which shuts the pool down before it returns.
    Elsewhere a daemon thread polls the parent's pid.  The parent is the sweep itself (fork, spawn)
    or a fork server that exits with it; a sweep that died before this ran is caught by its pid.
    """
    parent = os.getppid()
    if parent != sweep_pid and not _alive(sweep_pid):
        os._exit(1)
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
            if os.getppid() != parent:  # it died before the call: no signal will come
                os._exit(1)
            return
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="casbvp-parent-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process has the pid now: ours is gone
        return False
    return True


def _run_dask(scheduler, spec, what, names, todo, options, finished, bar):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install 'casbvp[cluster]'") from None
    cluster = None
    n = _local_cluster_size(scheduler)
    if n is not None:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               host="127.0.0.1")
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as err:
            raise InputError(f"cannot reach the Dask scheduler at {scheduler!r}: {err}") from None
    try:
        futures = {client.submit(run_chunk, spec, what, names, points, options, pure=False,
                                 key=f"casbvp-chunk-{chunk_id}-{os.getpid()}-{time.time_ns()}"): (chunk_id, len(points))
                   for chunk_id, points in todo}
        for future in as_completed(futures):
            chunk_id, size = futures[future]
            finished(chunk_id, future.result())
            if bar is not None:
                bar.update(size)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# -- summaries and figures ---------------------------------------------------------------------------
def sweep_summary(frame):
    """Points per class (with the figure of merit's range), as a DataFrame."""
    import pandas as pd

    merit = _merit_column(frame)
    rows = []
    for name, group in frame.groupby("stability", sort=True):
        row = {"class": name, "points": int(len(group)), "share": len(group) / max(len(frame), 1)}
        if merit:
            values = group[merit].to_numpy(float)
            finite = values[np.isfinite(values)]
            row[f"{merit} min"] = float(finite.min()) if finite.size else math.nan
            row[f"{merit} max"] = float(finite.max()) if finite.size else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _merit_column(frame):
    for name in ("max_real_eig", "max_multiplier", "log10_growth", "error_estimate", "max_residual"):
        if name in frame:
            return name
    return None


def _units(system) -> dict:
    """Units of the swept parameters and of the result columns, for the map's axes: the model's
    own (a chain's), an eigenvalue's real part in 1/s and a period in s; a generic ODE's
    parameters stay without."""
    model = getattr(system, "model", system)
    units = dict(getattr(model, "units", {}))
    units.update({"max_real_eig": "1/s", "frequency": "rad/s", "period": "s"})
    units.update({f"amplitude_{s}": units[s] for s in getattr(model, "states", ()) if s in units})
    return units


def _label(frame, name) -> str:
    unit = frame.attrs.get("units", {}).get(name)
    return f"{name} ({unit})" if unit else name


def plot_map(frame, path=None, *, x=None, y=None, value=None, title=None):
    """Stability map: colour = the figure of merit over two swept parameters, the stability
    boundary as a contour (largest real part 0, multiplier modulus 1, growth 0), failed points
    marked; with one swept parameter, the figure of merit (and amplitude, period) against it."""
    from .plotting import _finish, _pyplot, _suptitle

    plt = _pyplot()
    params = list(frame.attrs.get("params") or [c for c in frame.columns if c not in _RESERVED][:2])
    x = x or params[0]
    value = value or _merit_column(frame)
    failed = frame["status"].astype(str).isin(["failed", "no_equilibrium", "non_finite"]) | \
        frame["stability"].isin(["failed", "unsolved"])
    marked = "failed or unsolved" if (frame["stability"] == "unsolved").any() else "failed"
    short = frame["stability"] == "accuracy_not_reached"
    accuracy = frame.attrs.get("accuracy")
    if len(params) < 2 or y is None and len(params) < 2:
        fig, ax = plt.subplots(figsize=(8, 4))
        order = frame.sort_values(x)
        columns = [c for c in frame.columns if c.startswith("amplitude_") and c not in _RESERVED][:2] or [value]
        for column in columns:
            ax.plot(order[x], order[column], "o-", ms=3, label=column)
        if columns == [value] and value in _ERROR_VALUES:  # errors span decades: against the accuracy
            ax.set_yscale("log")
            if accuracy:
                ax.axhline(accuracy, color="tab:red", ls="--", lw=1, label=f"accuracy {accuracy:g}")
        if "period" in frame:
            twin = ax.twinx()
            twin.plot(order[x], order["period"], "s--", ms=3, color="tab:gray", label="period")
            twin.set_ylabel("period (s)")
        # At the bottom of the axes, whatever their scale: a failed point has no value to place it at.
        if failed.any():
            ax.plot(frame.loc[failed, x], np.zeros(int(failed.sum())), "kx", clip_on=False,
                    transform=ax.get_xaxis_transform(), label=marked)
        if short.any():
            ax.plot(frame.loc[short, x], np.zeros(int(short.sum())), "ko", mfc="none", clip_on=False,
                    transform=ax.get_xaxis_transform(), label="accuracy not reached")
        ax.set_xlabel(_label(frame, x))
        if len(columns) == 1:
            ax.set_ylabel(_label(frame, columns[0]))
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        _suptitle(fig, title or f"{frame.attrs.get('what', 'sweep')}: {', '.join(columns)} against {x}", 10)
        fig.tight_layout()
        return _finish(fig, path)
    y = y or params[1]
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    level = {"max_real_eig": 0.0, "max_multiplier": 1.0, "log10_growth": 0.0}.get(value)
    data = frame[[x, y, value]].astype(float)
    label, boundary = _label(frame, value), "stability boundary"
    if value in _ERROR_VALUES:  # decades, centred on the accuracy: the solved region's boundary
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.log10(data[value].to_numpy())
        data[value] = np.where(np.isfinite(logs), logs, np.nan)
        label, boundary = f"log10 {value}", f"accuracy {accuracy:g}" if accuracy else ""
        level = math.log10(accuracy) if accuracy else None
        if level is not None:
            label += f" (white: the accuracy {accuracy:g})"
    xs, ys = np.unique(data[x]), np.unique(data[y])
    regular = len(xs) * len(ys) == len(data)
    values = data[value].to_numpy()
    finite = np.isfinite(values)
    from matplotlib.colors import TwoSlopeNorm

    norm = None
    if level is not None and finite.any() and values[finite].min() < level < values[finite].max():
        norm = TwoSlopeNorm(vcenter=level, vmin=values[finite].min(), vmax=values[finite].max())
    elif value in _ERROR_VALUES and level is not None and finite.any():
        # All within the accuracy (or all above): still blue below it and red above, never the
        # other way round.
        norm = TwoSlopeNorm(vcenter=level, vmin=min(values[finite].min(), level - 1.0),
                            vmax=max(values[finite].max(), level + 1.0))
    cmap = "coolwarm" if level is not None else "viridis"
    if regular:
        Z = data.pivot_table(index=y, columns=x, values=value).reindex(index=ys, columns=xs).to_numpy()
        mesh = ax.pcolormesh(xs, ys, Z, shading="nearest", cmap=cmap, norm=norm)
        if level is not None and np.isfinite(Z).any() and np.nanmin(Z) < level < np.nanmax(Z):
            contour = ax.contour(xs, ys, Z, levels=[level], colors="k", linewidths=1.6)
            ax.clabel(contour, fmt={level: boundary}, fontsize=8)
    else:
        mesh = ax.scatter(data[x], data[y], c=values, cmap=cmap, norm=norm, s=18)
        if level is not None and finite.sum() >= 3 and values[finite].min() < level < values[finite].max():
            ax.tricontour(data[x][finite], data[y][finite], values[finite], levels=[level], colors="k", linewidths=1.6)
    fig.colorbar(mesh, ax=ax, label=label)
    if failed.any():
        ax.plot(frame.loc[failed, x], frame.loc[failed, y], "kx", ms=6, label=marked)
    if short.any():
        ax.plot(frame.loc[short, x], frame.loc[short, y], "ko", mfc="none", ms=7, label="accuracy not reached")
    if failed.any() or short.any():
        ax.legend(fontsize=8, loc="upper right")
    ax.set_xlabel(_label(frame, x))
    ax.set_ylabel(_label(frame, y))
    _suptitle(fig, title or f"{frame.attrs.get('what', 'sweep')} map: {value}", 10)
    fig.tight_layout()
    return _finish(fig, path)


_ERROR_VALUES = ("error_estimate", "period_error", "worst_amplitude_error")
_RESERVED = {"point", "stability", "status", "message", "max_real_eig", "frequency", "period", "max_multiplier",
             "log10_growth", "final_amplitude", "max_residual", "iterations", "period_error", "worst_amplitude_error",
             *_ERROR_COLUMNS}
